"""Image preparation shared by training and serving.

Both the photo I_a and every template render I_b go through the same square crop
around the object's box, so the networks always see objects framed alike:
:func:`square_crop_matrix` builds the affine map once and :func:`warp` applies it to
images, masks and depth.  The disparity input of CNN_D (the paper's stereo pair
I_b, I_b' at +10° azimuth and elevation) is computed exactly from the template
render's depth by :func:`disparity_map` instead of by optical flow, since we render
the template and know its geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ispa_pose.geometry import Viewpoint, backproject, project

INPUT_SIZE = 160
"""Network input side in pixels of the shipped networks (stride-16 descriptor maps are
10×10); a model set may use another (its manifest's ``input_size``, a multiple of 16)."""
GRID = INPUT_SIZE // 16
"""Side of the descriptor grid."""
DISPARITY_SIZE = 40
"""Side of the disparity map fed to CNN_D."""
DISPARITY_SHIFT = (10.0, 10.0, 0.0)
"""Viewpoint offset of the virtual second view I_b' (degrees), as in the paper."""
BOX_MARGIN = 0.08
"""Context kept around the object box on each side, as a fraction of its longer side."""


def grid_side(input_size: int) -> int:
    """Side of the stride-16 descriptor grid of a ``input_size``² network input."""
    return input_size // 16


def disparity_side(input_size: int) -> int:
    """Side of CNN_D's disparity map for a ``input_size``² network input (a quarter)."""
    return input_size // 4


def template_render_side(input_size: int) -> int:
    """Template render side that goes with a network input: 1.2× it, a multiple of 16
    (192 for 160, as the shipped networks were trained; 272 for 224), so the object's
    crop is enlarged about as much whatever the input."""
    return int(round(1.2 * input_size / 16)) * 16


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in pixels: x right, y down, origin at the image's top-left corner."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def width(self) -> float:
        """x1 − x0."""
        return self.x1 - self.x0

    @property
    def height(self) -> float:
        """y1 − y0."""
        return self.y1 - self.y0


def mask_box(mask: np.ndarray) -> Box | None:
    """Tight box of the non-zero pixels of a (H, W) mask, or None if it is empty."""
    ys, xs = np.nonzero(mask > 0)
    if len(xs) == 0:
        return None
    return Box(float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def square_crop_matrix(box: Box, size: int = INPUT_SIZE, margin: float = BOX_MARGIN) -> np.ndarray:
    """(2, 3) affine map from image pixels to a ``size``² crop centred on the box.

    The crop is square with side ``max(w, h)·(1 + 2·margin)``; aspect is preserved.
    """
    side = max(box.width, box.height, 1.0) * (1.0 + 2.0 * margin)
    s = size / side
    cx, cy = (box.x0 + box.x1) / 2.0, (box.y0 + box.y1) / 2.0
    return np.array([[s, 0.0, size / 2.0 - s * cx], [0.0, s, size / 2.0 - s * cy]])


def warp(
    image: np.ndarray,
    matrix: np.ndarray,
    size: int = INPUT_SIZE,
    *,
    nearest: bool = False,
    border: int | tuple[int, ...] = 0,
) -> np.ndarray:
    """Apply a crop matrix to an image, mask or depth map (border filled with ``border``)."""
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    if not nearest and matrix[0, 0] > 1.0:
        interp = cv2.INTER_LINEAR
    return cv2.warpAffine(
        image,
        matrix,
        (size, size),
        flags=interp,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border,
    )


def normalize(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB → (3, H, W) float32 scaled as EfficientNet-Lite expects, (x−127)/128."""
    return ((rgb.astype(np.float32) - 127.0) / 128.0).transpose(2, 0, 1)


def cell_mask(alpha: np.ndarray, grid: int = GRID) -> np.ndarray:
    """Area-downsample a (S, S) alpha crop to the (grid, grid) descriptor grid, float32 in [0, 1]."""
    return cv2.resize(alpha.astype(np.float32), (grid, grid), interpolation=cv2.INTER_AREA)


def disparity_map(
    depth: np.ndarray,
    vp: Viewpoint,
    matrix: np.ndarray,
    out_size: int = DISPARITY_SIZE,
    shift: tuple[float, float, float] = DISPARITY_SHIFT,
    crop_size: int = INPUT_SIZE,
) -> np.ndarray:
    """Exact disparity between a render and its virtual neighbour view, in the crop frame.

    Every object pixel of the render at ``vp`` is lifted to 3D with its depth and
    projected into the view ``vp + shift``; the pixel displacement, expressed in crop
    pixels divided by the crop size, is the disparity.

    Parameters
    ----------
    depth : (S, S) float32
        Depth of the full (uncropped) render.
    vp : Viewpoint
        The render's viewpoint.
    matrix : (2, 3) float
        The crop matrix (from :func:`square_crop_matrix` on the render's alpha box).
    out_size : int
        Side of the output map.
    crop_size : int
        Side of the network input the matrix maps to.

    Returns
    -------
    (2, out_size, out_size) float32
        (dx, dy) per output cell, 0 on the background.
    """
    size = depth.shape[0]
    points, mask = backproject(depth, vp)
    flow = np.zeros((size, size, 2), dtype=np.float32)
    if len(points):
        v, u = np.nonzero(mask)
        p1 = project(points, vp.moved(shift), size)
        # Displacement in full-render pixels, scaled into crop pixels, relative to crop size.
        d = p1 - np.stack([u + 0.5, v + 0.5], axis=1)
        flow[v, u] = (d * matrix[0, 0] / crop_size).astype(np.float32)
    crop = warp(flow, matrix, crop_size, nearest=True)
    return cv2.resize(crop, (out_size, out_size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)


@dataclass
class PreparedRender:
    """A template render cropped and prepared for the networks.

    Attributes
    ----------
    image : (3, S, S) float32
        Normalized crop.
    alpha : (1, G, G) float32
        α on the descriptor grid.
    disparity : (2, D, D) float32
        CNN_D input.
    matrix : (2, 3) float
        Crop matrix from render pixels to crop pixels.
    """

    image: np.ndarray
    alpha: np.ndarray
    disparity: np.ndarray
    matrix: np.ndarray


def prepare_render(
    rgb: np.ndarray,
    alpha: np.ndarray,
    depth: np.ndarray,
    vp: Viewpoint,
    size: int = INPUT_SIZE,
) -> PreparedRender:
    """Crop a template render to its own object box and build all network inputs
    (for a ``size``² network input)."""
    box = mask_box(alpha) or Box(0, 0, alpha.shape[1], alpha.shape[0])
    m = square_crop_matrix(box, size)
    rgb_c = warp(rgb, m, size)
    alpha_c = warp(alpha, m, size)
    return PreparedRender(
        image=normalize(rgb_c),
        alpha=cell_mask(alpha_c, grid_side(size))[None],
        disparity=disparity_map(depth, vp, m, disparity_side(size), crop_size=size),
        matrix=m,
    )


def prepare_photo(
    rgb: np.ndarray, box: Box | None, size: int = INPUT_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Crop a photo to the object box (whole image if None); return (3, S, S) input and matrix."""
    h, w = rgb.shape[:2]
    b = box or Box(0.0, 0.0, float(w), float(h))
    m = square_crop_matrix(b, size)
    return normalize(warp(rgb, m, size)), m
