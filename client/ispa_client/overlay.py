"""A diagnostic picture of one alignment, drawn with pillow only.

The client cannot render the template (no renderer on this side), so the
template appears as the outline of ``AlignmentResult.silhouette_png``, which
the server returns when ``align(..., return_silhouette=True)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from ispa_client.types import AlignmentResult

if TYPE_CHECKING:
    from PIL import Image as PILImage
    from PIL import ImageDraw as PILImageDraw

_SERIES = (("az", (230, 60, 60)), ("el", (60, 200, 60)), ("tilt", (70, 120, 255)))
_OUTLINE = (0, 255, 120)
_BOX = (255, 200, 0)


def outline_width(width: int, height: int) -> int:
    """Silhouette outline thickness for a ``width`` × ``height`` photo, pixels (odd, ≥ 3).

    3 px up to ~1200 px photos, then about one pixel in 400 of the longer side.
    """
    return max(3, 2 * (max(width, height) // 800) + 1)


def render_overlay(
    rgb: np.ndarray, result: AlignmentResult, box: Sequence[float] | None = None
) -> PILImage.Image:
    """Draw the photo, box, silhouette outline, final viewpoint and a convergence plot.

    Parameters
    ----------
    rgb : (h, w, 3) uint8
        The photo exactly as sent (its pixel frame is the silhouette's).
    result : AlignmentResult
    box : (x0, y0, x1, y1) float pixels, optional

    Returns
    -------
    PIL.Image.Image, RGB, (w, h)
    """
    from PIL import Image, ImageDraw, ImageFilter

    canvas = Image.fromarray(rgb, "RGB")
    width, height = canvas.size
    mask = result.silhouette()
    if mask is not None and mask.shape == (height, width):
        # The outline is traced on the mask at the photo's own resolution (the server
        # resamples the template's render smoothly into the photo's pixels), then
        # thickened in proportion to the photo so that it reads the same at any size.
        mask_im = Image.fromarray(mask.astype(np.uint8) * 255, "L")
        width_px = outline_width(width, height)
        edge = mask_im.filter(ImageFilter.FIND_EDGES).filter(ImageFilter.MaxFilter(width_px))
        canvas.paste(Image.new("RGB", canvas.size, _OUTLINE), mask=edge)

    draw = ImageDraw.Draw(canvas)
    if box is not None:
        x0, y0, x1, y1 = (float(v) for v in box)
        draw.rectangle((x0, y0, x1 - 1, y1 - 1), outline=_BOX, width=2)

    v = result.viewpoint
    label = (
        f"az {v.azimuth:.1f}  el {v.elevation:.1f}  tilt {v.tilt:.1f} deg   "
        f"score {result.score:.2f}  it {result.iterations}"
        f"{'' if result.converged else ' (not converged)'}"
    )
    text_box = draw.textbbox((4, 4), label)
    draw.rectangle((0, 0, text_box[2] + 4, text_box[3] + 4), fill=(0, 0, 0))
    draw.text((4, 4), label, fill=(255, 255, 255))
    _plot(draw, result, width, height)
    return canvas


def _plot(d: PILImageDraw.ImageDraw, result: AlignmentResult, width: int, height: int) -> None:
    """Azimuth, elevation and tilt against iteration, bottom-right inset."""
    # Iteration 0 is the coarse start; iteration i is the viewpoint after step i.
    points = [result.coarse] + [s.updated for s in result.trajectory]
    if len(points) < 2:
        return
    pw, ph = max(80, min(240, width // 2)), max(50, min(120, height // 3))
    left, top = width - pw - 4, height - ph - 4
    d.rectangle((left, top, left + pw, top + ph), fill=(0, 0, 0), outline=(200, 200, 200))
    series = [
        [p.azimuth for p in points],
        [p.elevation for p in points],
        [p.tilt for p in points],
    ]
    lo = min(min(s) for s in series)
    hi = max(max(s) for s in series)
    span = hi - lo or 1.0
    n = len(points) - 1
    for (_name, colour), values in zip(_SERIES, series, strict=True):
        xy = [
            (left + 4 + (pw - 8) * i / n, top + ph - 4 - (ph - 8) * (val - lo) / span)
            for i, val in enumerate(values)
        ]
        d.line(xy, fill=colour, width=2)
    x = left + 4
    for name, colour in _SERIES:
        d.text((x, top + 2), name, fill=colour)
        x += 8 * len(name) + 8
