"""The aligner's loop on the cache's template grid: where the networks' own hypotheses end.

For the scorer (``ispa-train --scorer-mined``): at test time it chooses among the views
the loop ended at from CNN_G's starts, so its hard negatives are best taken from those
views rather than from random turns.  :func:`refine_on_grid` replays the server's loop
(:mod:`ispa_pose.aligner`: CNN_G's top-k starts, CNN_R's decoded Δ, the first step
free and later steps that turn the azimuth by more than ``max_jump`` refused, a stop
within τ) with every render replaced by the nearest cached grid view (2.5° azimuth, 5°
elevation), so it runs on cached features at training time.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ispa_pose.geometry import (
    AZIMUTH_BINS,
    COARSE_BINS,
    ELEVATION_BINS,
    Viewpoint,
    symmetric_error_deg,
    wrap_angle,
)

WRONG_DEG = 30.0
"""A hypothesis this far from the photo's view (modulo the template's symmetry) is wrong:
the threshold of the evaluation's Acc π/6."""


@torch.no_grad()
def refine_on_grid(
    heads: Any,
    cat: dict[str, Any],
    photos: np.ndarray,
    hypotheses: int,
    iterations: int = 5,
    max_jump: float = 45.0,
    tau: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine CNN_G's top ``hypotheses`` starts of each photo on the cached grid.

    Parameters
    ----------
    heads : ispa_train.train.Heads
        Run in evaluation mode; its mode is restored.
    cat : dict
        One category of :class:`ispa_train.train.PairSource` (photo and grid arrays).
    photos : (n,) int
        Indices into the category's photos.

    Returns
    -------
    last : (n, hypotheses) int
        Grid index of the last view each hypothesis rendered (the one the server scores).
    logit : (n, hypotheses) float
        The scorer's logit there (``aligned``).
    """
    from ispa_train.train import GRID_EL, grid_index  # train imports this module

    was = heads.training
    heads.eval()
    n, k = len(photos), hypotheses
    fa, _ = heads.features(
        cat["photo_feats"][photos].float(), cat["photo_feats"][photos[:1]].float()
    )
    c_az, c_el = heads.coarse(fa)
    p_az = torch.softmax(c_az, 1).numpy()
    p_el = torch.softmax(c_el, 1).numpy()
    order = np.argsort(-p_az, axis=1, kind="stable")[:, :k]
    az = np.asarray(
        wrap_angle(-180.0 + COARSE_BINS.azimuth_width * (order + 0.5)), dtype=np.float64
    )
    el = np.repeat((p_el @ COARSE_BINS.elevation_centers)[:, None], k, axis=1)
    desc_a = heads.descriptor(fa)
    last = np.zeros((n, k), dtype=int)
    logit = np.zeros((n, k))
    active = np.ones((n, k), dtype=bool)
    for it in range(iterations):
        rows, cols = np.nonzero(active)
        if len(rows) == 0:
            break
        g = grid_index(az[rows, cols], np.clip(el[rows, cols], GRID_EL[0], GRID_EL[-1]))
        fb = heads.features(cat["grid_feats"][g].float(), cat["grid_feats"][g].float())[1]
        out = heads.pose(
            desc_a[rows],
            heads.descriptor(fb),
            cat["grid_alpha"][g].float(),
            heads.disparity(cat["grid_disp"][g].float()),
        )
        d_az = AZIMUTH_BINS.decode_probs(torch.softmax(out[0], 1).numpy())
        d_el = ELEVATION_BINS.decode_probs(torch.softmax(out[1], 1).numpy())
        new_az = np.asarray(wrap_angle(cat["grid_vp"][g, 0] + d_az))
        new_el = cat["grid_vp"][g, 1] + d_el
        moved_az = np.abs(np.asarray(wrap_angle(new_az - az[rows, cols])))
        moved_el = np.abs(new_el - el[rows, cols])
        refused = moved_az > max_jump if it > 0 else np.zeros(len(rows), dtype=bool)
        ok = ~refused
        r, c = rows[ok], cols[ok]
        last[r, c] = g[ok]
        logit[r, c] = out[4].reshape(-1).numpy()[ok]
        az[r, c], el[r, c] = new_az[ok], new_el[ok]
        active[rows[refused], cols[refused]] = False
        done = ok & (moved_az < tau) & (moved_el < tau)
        active[rows[done], cols[done]] = False
    heads.train(was)
    return last, logit


def wrong_views(
    cat: dict[str, Any], photos: np.ndarray, views: np.ndarray, symmetry: int
) -> np.ndarray:
    """(n, m) bool: grid view ``views[i, j]`` is more than :data:`WRONG_DEG` from photo
    ``photos[i]``'s view, modulo the template's ``symmetry`` (tilt left out: the grid's
    views are untilted)."""
    va = cat["photo_vp"][photos]
    out = np.zeros(views.shape, dtype=bool)
    for i, j in np.ndindex(views.shape):
        v = cat["grid_vp"][views[i, j]]
        truth = Viewpoint(float(va[i, 0]), float(va[i, 1]), 0.0)
        out[i, j] = (
            symmetric_error_deg(Viewpoint(float(v[0]), float(v[1]), 0.0), truth, symmetry)
            > WRONG_DEG
        )
    return out


def distinct_views(grid_vp: np.ndarray, views: np.ndarray, apart: float = 10.0) -> list[int]:
    """``views`` (grid indices) in order, each one left out that lies within ``apart``
    degrees of azimuth and elevation of one kept before it (the same end of the loop)."""
    kept: list[int] = []
    for x in views:
        az, el = grid_vp[x, 0], grid_vp[x, 1]
        if all(
            abs(float(wrap_angle(az - grid_vp[y, 0]))) > apart or abs(el - grid_vp[y, 1]) > apart
            for y in kept
        ):
            kept.append(int(x))
    return kept
