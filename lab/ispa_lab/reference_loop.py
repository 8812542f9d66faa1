"""A refinement loop shaped like the authors' released iSPA-Net pipeline (a baseline).

``ispa-bench`` compares our :class:`~ispa_pose.aligner.Aligner` with this loop on the
same photos, networks and renderer, so the comparison isolates four choices of ours.
Where the released pipeline and ours differ, this loop does what theirs does:

==========================  ===================================  ==============================
                            this loop (theirs)                   ours (``Aligner``)
==========================  ===================================  ==============================
iterations                  always ``n`` (10), no stopping test  until every |Δ| < τ, at most n
F_a (photo descriptors)     recomputed every iteration           once per request
start                       random viewpoint                     CNN_G's coarse estimate
disparity input of CNN_D    I_b' rendered at +(10°, 10°) and     exact, from I_b's depth
                            Farneback optical flow I_b → I_b'    (:func:`disparity_map`)
==========================  ===================================  ==============================

Everything else — the networks, the crops, the pose-head decoding and the update rule —
is the same as ours. The flow is resampled to the layout and scale of
:func:`~ispa_pose.preprocess.disparity_map`: (2, 40, 40), displacement in crop pixels
divided by the crop size, zero off the object of I_b.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from ispa_pose.aligner import Aligner, Timings
from ispa_pose.geometry import Viewpoint
from ispa_pose.preprocess import (
    DISPARITY_SHIFT,
    DISPARITY_SIZE,
    INPUT_SIZE,
    Box,
    cell_mask,
    disparity_side,
    grid_side,
    mask_box,
    normalize,
    prepare_photo,
    square_crop_matrix,
    warp,
)
from ispa_pose.rendering import TemplateRenderer

REFERENCE_ITERATIONS = 10
"""The released pipeline's fixed iteration count."""
START_ELEVATION_RANGE = (-5.0, 45.0)
"""Random starts draw elevation uniformly here (azimuth uniformly on the circle), degrees."""


def flow_disparity(
    rgb_b: np.ndarray,
    rgb_b2: np.ndarray,
    alpha_b: np.ndarray,
    matrix: np.ndarray,
    out_size: int = DISPARITY_SIZE,
    crop_size: int = INPUT_SIZE,
) -> np.ndarray:
    """CNN_D's input from dense optical flow between a render and its shifted twin.

    Parameters
    ----------
    rgb_b, rgb_b2 : (S, S, 3) uint8
        I_b and I_b' (rendered at the viewpoint shifted by ``DISPARITY_SHIFT``).
    alpha_b : (S, S) float32
        I_b's object mask; flow off the object is zeroed, as the exact map is.
    matrix : (2, 3) float
        I_b's crop matrix (render pixels → crop pixels).
    out_size, crop_size : int
        Side of the output map and of the networks' input crop.

    Returns
    -------
    (2, out_size, out_size) float32
        (dx, dy) in crop pixels divided by the crop size, like
        :func:`~ispa_pose.preprocess.disparity_map`.
    """
    g1 = cv2.cvtColor(rgb_b, cv2.COLOR_RGB2GRAY)
    g2 = cv2.cvtColor(rgb_b2, cv2.COLOR_RGB2GRAY)
    flow = cv2.calcOpticalFlowFarneback(
        g1, g2, None, pyr_scale=0.5, levels=3, winsize=15, iterations=3, poly_n=5,
        poly_sigma=1.2, flags=0,
    )  # fmt: skip
    flow = (flow * (alpha_b[..., None] > 0) * (matrix[0, 0] / crop_size)).astype(np.float32)
    crop = warp(flow, matrix, crop_size, nearest=True)
    return cv2.resize(crop, (out_size, out_size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)


@dataclass(frozen=True)
class ReferenceResult:
    """Outcome of one reference alignment.

    Attributes
    ----------
    viewpoint : Viewpoint
        Final estimate.
    start : Viewpoint
        The random starting viewpoint.
    iterations : int
        Always the loop's fixed count.
    timings : Timings
        ``render_ms`` covers both renders per iteration, ``features_ms`` the photo and
        render crops, optical flow and correspondence network, ``inference_ms`` CNN_D
        and the pose head.
    """

    viewpoint: Viewpoint
    start: Viewpoint
    iterations: int
    timings: Timings


class ReferenceLoop:
    """The released pipeline's loop (see the module docstring), on our networks.

    Parameters
    ----------
    aligner : Aligner
        Provides the network runner and the pose head's bins.
    iterations : int
        Fixed number of iterations.
    """

    def __init__(self, aligner: Aligner, iterations: int = REFERENCE_ITERATIONS) -> None:
        self.aligner = aligner
        self.iterations = iterations

    def random_start(self, rng: np.random.Generator) -> Viewpoint:
        """A random starting viewpoint (azimuth uniform, elevation in START_ELEVATION_RANGE)."""
        return Viewpoint(
            float(rng.uniform(-180.0, 180.0)), float(rng.uniform(*START_ELEVATION_RANGE)), 0.0
        )

    def align(
        self,
        renderer: TemplateRenderer,
        rgb: np.ndarray,
        box: Box | None,
        rng: np.random.Generator,
    ) -> ReferenceResult:
        """Align a photo: ``iterations`` steps from a random start, nothing cached."""
        t_start = time.perf_counter()
        a = self.aligner
        start = self.random_start(rng)
        vp = start
        render_ms = features_ms = inference_ms = 0.0
        for _ in range(self.iterations):
            t0 = time.perf_counter()
            at, r = a.render_template(renderer, vp)
            r2 = renderer.render(at.moved(DISPARITY_SHIFT))
            t1 = time.perf_counter()
            s = a.input_size
            x_a, _ = prepare_photo(rgb, box, s)
            fa = a.siamese(x_a)
            b = mask_box(r.alpha) or Box(0, 0, r.alpha.shape[1], r.alpha.shape[0])
            m = square_crop_matrix(b, s)
            image_b = normalize(warp(r.rgb, m, s))
            alpha_b = cell_mask(warp(r.alpha, m, s), grid_side(s))[None]
            disparity = flow_disparity(r.rgb, r2.rgb, r.alpha, m, disparity_side(s), s)
            fb = a.siamese(image_b)
            t2 = time.perf_counter()
            d_feat = a.cnn_d(disparity)
            delta, _ = a.cnn_r(fa["descriptors"], fb["descriptors"], alpha_b[None], d_feat)
            t3 = time.perf_counter()
            vp = Viewpoint(
                at.azimuth + delta[0], at.elevation + delta[1], at.tilt + delta[2]
            ).wrapped()
            render_ms += (t1 - t0) * 1000
            features_ms += (t2 - t1) * 1000
            inference_ms += (t3 - t2) * 1000
        total = (time.perf_counter() - t_start) * 1000
        return ReferenceResult(
            viewpoint=vp,
            start=start,
            iterations=self.iterations,
            timings=Timings(
                features_ms=features_ms,
                render_ms=render_ms,
                inference_ms=inference_ms,
                total_ms=total,
            ),
        )
