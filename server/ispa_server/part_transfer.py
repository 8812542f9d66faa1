"""Part-segmentation transfer from the aligned template (section 5 of the paper).

After alignment, the template is rendered at the estimate with its part labels and
its correspondence descriptors F_b are computed.  Every photo pixel takes the label of
the template location whose descriptor correlates best with the photo's descriptor
there, searched in a window around the same position (the two images are aligned, so
a part can only have moved a little); labels are kept inside the object's silhouette
(GrabCut seeded by the box and the aligned render) and smoothed with superpixels
(median label per SLIC region).  The trivial baseline — pasting the aligned render's
labels — is returned alongside, so the value of the correlation step can be measured.

All of it happens in the 160² crop frame of the photo and is mapped back to the
photo's pixels at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ispa_server.aligner import Aligner, PhotoFeatures
from ispa_server.geometry import DEFAULT_DISTANCE, Viewpoint
from ispa_server.preprocess import (
    INPUT_SIZE,
    Box,
    mask_box,
    prepare_render,
    square_crop_matrix,
    warp,
)
from ispa_server.rendering import TemplateRenderer

MATCH_GRID = 40
"""Descriptors are upsampled to this grid for matching (4 px cells in the crop)."""


@dataclass(frozen=True)
class PartLabels:
    """Transferred part labels.

    Attributes
    ----------
    labels : (H, W) uint8
        0 background, i = part i (``part_names[i-1]``), in the photo's pixels.
    baseline : (H, W) uint8
        The aligned render's labels pasted as they are (no correlation, no silhouette).
    silhouette : (H, W) bool
        The object mask the labels were kept inside.
    """

    labels: np.ndarray
    baseline: np.ndarray
    silhouette: np.ndarray


def _upsample(desc: np.ndarray, size: int) -> np.ndarray:
    """(d, h, w) descriptors → (size², d), bilinear, re-normalized."""
    d = desc.shape[0]
    up = cv2.resize(desc.transpose(1, 2, 0), (size, size), interpolation=cv2.INTER_LINEAR)
    up = up.reshape(size * size, d)
    return up / np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-6)


def grabcut_silhouette(crop_rgb: np.ndarray, prior: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Object mask of a crop by GrabCut, seeded with the aligned render's mask.

    The render's eroded interior is probable foreground, its surroundings probable
    background and the crop border definite background.
    """
    mask = np.full(prior.shape, cv2.GC_PR_BGD, np.uint8)
    k = np.ones((5, 5), np.uint8)
    inner = cv2.erode(prior.astype(np.uint8), k, iterations=2) > 0
    near = cv2.dilate(prior.astype(np.uint8), k, iterations=3) > 0
    mask[near] = cv2.GC_PR_FGD
    mask[inner] = cv2.GC_FGD if inner.sum() > 50 else cv2.GC_PR_FGD
    border = 3
    mask[:border], mask[-border:], mask[:, :border], mask[:, -border:] = (cv2.GC_BGD,) * 4
    if not (mask == cv2.GC_PR_FGD).any() and not (mask == cv2.GC_FGD).any():
        return prior.astype(bool)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(crop_rgb, mask, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return prior.astype(bool)
    return (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)


def superpixel_median(
    labels: np.ndarray, rgb: np.ndarray, keep: np.ndarray, n: int = 150
) -> np.ndarray:
    """Replace labels by the median label of each SLIC superpixel inside ``keep``."""
    from skimage.segmentation import slic

    seg = slic(rgb, n_segments=n, compactness=10.0, start_label=0, mask=keep)
    out = labels.copy()
    for s in np.unique(seg[keep]):
        if s < 0:
            continue
        region = (seg == s) & keep
        vals = labels[region]
        vals = vals[vals > 0]
        if len(vals):
            out[region] = int(np.median(vals))
    out[~keep] = 0
    return out


def transfer_parts(
    aligner: Aligner,
    renderer: TemplateRenderer,
    rgb: np.ndarray,
    pf: PhotoFeatures,
    viewpoint: Viewpoint,
    *,
    window_px: float = 14.0,
    temperature: float = 0.05,
) -> PartLabels:
    """Transfer the template's part labels onto the photo.

    Parameters
    ----------
    aligner : Aligner
        For the correspondence network.
    renderer : TemplateRenderer
        The session's renderer (its template carries part labels).
    rgb : (H, W, 3) uint8
        The photo.
    pf : PhotoFeatures
        F_a and the crop of the photo (from :meth:`Aligner.photo_features`).
    viewpoint : Viewpoint
        The aligned viewpoint.
    window_px : float
        σ (crop pixels) of the spatial prior on where a photo pixel's match may lie.
    temperature : float
        Softmax temperature on descriptor cosine similarity.
    """
    # The loop's view (untilted, as in training) gives F_b; the tilted view gives the paste.
    flat = Viewpoint(viewpoint.azimuth, viewpoint.elevation, 0.0, DEFAULT_DISTANCE)
    r = renderer.render(flat, parts=True)
    prep = prepare_render(r.rgb, r.alpha, r.depth, flat)
    fb = aligner.runner.run("correspondence", {"image": prep.image[None]})["descriptors"][0]
    parts_b = warp(r.parts, prep.matrix, nearest=True)
    alpha_b = warp(r.alpha, prep.matrix, nearest=True) > 0.5

    tilted = renderer.render(
        Viewpoint(viewpoint.azimuth, viewpoint.elevation, viewpoint.tilt, DEFAULT_DISTANCE),
        parts=True,
    )
    tbox = mask_box(tilted.alpha) or Box(0, 0, tilted.alpha.shape[1], tilted.alpha.shape[0])
    m_t = square_crop_matrix(tbox)
    paste = warp(tilted.parts, m_t, nearest=True)
    paste_alpha = warp(tilted.alpha, m_t, nearest=True) > 0.5

    # Match photo pixels to template pixels on a MATCH_GRID² grid.
    g = MATCH_GRID
    cell = INPUT_SIZE / g
    da = _upsample(pf.descriptors[0], g)
    db = _upsample(fb, g)
    lab_b = cv2.resize(parts_b, (g, g), interpolation=cv2.INTER_NEAREST).reshape(-1)
    on_b = (
        cv2.resize(alpha_b.astype(np.uint8), (g, g), interpolation=cv2.INTER_NEAREST).reshape(-1)
        > 0
    )
    labels_crop = np.zeros((INPUT_SIZE, INPUT_SIZE), np.uint8)
    if on_b.any():
        yy, xx = np.mgrid[0:g, 0:g]
        pos = np.stack([xx.reshape(-1), yy.reshape(-1)], 1) * cell
        pos_b = pos[on_b]
        sim = da @ db[on_b].T  # (g², n_b)
        d2 = ((pos[:, None, :] - pos_b[None, :, :]) ** 2).sum(-1)
        logit = sim / temperature - d2 / (2 * window_px**2)
        best = np.argmax(logit, axis=1)
        grid_labels = lab_b[on_b][best].reshape(g, g).astype(np.uint8)
        labels_crop = cv2.resize(
            grid_labels, (INPUT_SIZE, INPUT_SIZE), interpolation=cv2.INTER_NEAREST
        )

    crop_rgb = warp(rgb, pf.matrix)
    sil = grabcut_silhouette(crop_rgb, paste_alpha | alpha_b)
    # Inside the silhouette but unmatched pixels fall back to the pasted label.
    labels_crop = np.where(labels_crop > 0, labels_crop, paste)
    labels_crop = superpixel_median(labels_crop, crop_rgb, sil)

    # Back to the photo's pixels.
    h, w = pf.shape
    inv = cv2.invertAffineTransform(pf.matrix)

    def to_photo(img: np.ndarray) -> np.ndarray:
        return cv2.warpAffine(img, inv, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)

    return PartLabels(
        labels=to_photo(labels_crop),
        baseline=to_photo(np.where(paste_alpha, paste, 0).astype(np.uint8)),
        silhouette=to_photo(sil.astype(np.uint8)) > 0,
    )
