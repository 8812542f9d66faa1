"""The template's silhouette drawn in a photo's pixels (``AlignResponse.silhouette_png``).

The loop renders the template at the session's ``image_size`` (192² by default), while
the photo may be thousands of pixels wide.  :meth:`~ispa_pose.aligner.Aligner.silhouette`
therefore renders the template once more at about the photo's resolution (one render
pixel per photo pixel, up to 1024²; where the renderer cannot change size — OSMesa — the
session's frame is used).  The mask is then smoothed a little in render pixels and
resampled with cubic interpolation, so that the 0.5 level set -- the outline -- is a
smooth curve at the photo's own resolution rather than a staircase of render pixels.  The
blur is small enough for one-pixel-wide parts (chair legs at 192²) to survive the
threshold.
"""

from __future__ import annotations

import cv2
import numpy as np

SMOOTH_SIGMA_PX = 0.7
"""Gaussian σ applied to the render's mask before resampling, render pixels."""


def photo_silhouette(alpha: np.ndarray, to_photo: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A render's mask resampled into a photo, (H, W) uint8 0/255.

    Parameters
    ----------
    alpha : (h, w) float
        The render's coverage, 0..1.
    to_photo : (2, 3) float
        Affine map from render pixels to photo pixels.
    shape : (H, W)
        The photo's size.
    """
    h, w = shape
    soft = cv2.GaussianBlur(np.asarray(alpha, np.float32), (0, 0), SMOOTH_SIGMA_PX)
    mask = cv2.warpAffine(soft, np.asarray(to_photo, np.float64), (w, h), flags=cv2.INTER_CUBIC)
    return ((mask > 0.5) * 255).astype(np.uint8)
