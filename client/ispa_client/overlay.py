"""Pictures of an alignment and of transferred parts, drawn with pillow only.

The client cannot render the template (no renderer on this side), so the template
appears as the outline of ``AlignmentResult.silhouette_png``, which the server returns
when ``align(..., return_silhouette=True)``.

Pictures are made for eyes at any photo size: the photo is first brought to the written
size (longest side :data:`DEFAULT_MAX_SIDE` unless asked to keep full resolution), and
the caption, the box, the outline, the convergence plot and the legend are sized from
the picture (text about 3 % of its shorter side, the plot a third of its width), in
colours outlined in black so that they read on any background. :func:`save_picture`
writes JPEG when the name says so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ispa_client.types import AlignmentResult

if TYPE_CHECKING:
    from PIL import Image as PILImage
    from PIL import ImageDraw as PILImageDraw

DEFAULT_MAX_SIDE = 1600
"""Longest side of a written picture by default, pixels (a flag keeps full resolution)."""
TEXT_SHARE = 0.03
"""Text height as a share of the picture's shorter side."""
PLOT_SHARE = 0.34
"""Convergence plot width as a share of the picture's width."""

_SERIES = (("az", (255, 90, 90)), ("el", (90, 230, 90)), ("tilt", (110, 160, 255)))
_OUTLINE = (0, 255, 120)
_BOX = (255, 200, 0)
_TEXT = (255, 255, 255)
_STROKE = (0, 0, 0)
PART_COLOURS = (
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
)


@dataclass(frozen=True)
class Layout:
    """Where a picture's parts were drawn, pixels of the written picture."""

    width: int
    height: int
    text_px: int
    """Height of the caption's letters."""
    caption: tuple[int, int, int, int]
    """Box of the caption (x0, y0, x1, y1)."""
    plot: tuple[int, int, int, int] | None = None
    """Box of the convergence plot; None when there was nothing to plot."""
    legend: tuple[int, int, int, int] | None = None
    """Box of the parts' legend."""


def picture_size(
    width: int, height: int, max_side: int | None = DEFAULT_MAX_SIDE
) -> tuple[int, int]:
    """The written size of a ``width`` × ``height`` photo: scaled down so that its longest
    side is at most ``max_side`` (None or 0: full resolution); never scaled up."""
    if not max_side or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def outline_width(width: int, height: int) -> int:
    """Outline thickness for a ``width`` × ``height`` picture, pixels (odd, ≥ 3):
    about one pixel in 300 of the longer side."""
    return max(3, 2 * (max(width, height) // 600) + 1)


def text_px(width: int, height: int) -> int:
    """Letter height for a ``width`` × ``height`` picture (≥ 12 px)."""
    return max(12, round(TEXT_SHARE * min(width, height)))


def _font(px: int) -> Any:
    from PIL import ImageFont

    return ImageFont.load_default(size=px)


def draw_text(draw: PILImageDraw.ImageDraw, xy: tuple[float, float], text: str, px: int,
          fill: tuple[int, int, int] = _TEXT) -> tuple[int, int, int, int]:  # fmt: skip
    """Outlined text at ``xy`` (top-left); returns its box."""
    font = _font(px)
    stroke = max(1, px // 10)
    draw.text(xy, text, font=font, fill=fill, stroke_width=stroke, stroke_fill=_STROKE)
    x0, y0, x1, y1 = draw.textbbox(xy, text, font=font, stroke_width=stroke)
    return int(x0), int(y0), int(x1), int(y1)


def _resized(rgb: np.ndarray, size: tuple[int, int]) -> PILImage.Image:
    from PIL import Image

    canvas = Image.fromarray(np.ascontiguousarray(rgb), "RGB")
    if canvas.size != size:
        # reduce() by an integer factor first is several times faster on 12 MP photos.
        factor = max(1, min(canvas.size[0] // size[0], canvas.size[1] // size[1]))
        if factor > 1:
            canvas = canvas.reduce(factor)
        canvas = canvas.resize(size, Image.Resampling.BILINEAR)
    return canvas


def render_overlay(
    rgb: np.ndarray,
    result: AlignmentResult,
    box: Sequence[float] | None = None,
    *,
    max_side: int | None = DEFAULT_MAX_SIDE,
) -> PILImage.Image:
    """The photo with the box, the template's outline at the answer, the answer and the
    convergence plot, at :func:`picture_size`.

    Parameters
    ----------
    rgb : (h, w, 3) uint8
        The photo exactly as sent (its pixel frame is the silhouette's).
    result : AlignmentResult
    box : (x0, y0, x1, y1) float pixels of the photo, optional
    max_side : int, optional
        Longest side of the picture (None: the photo's full resolution).

    Returns
    -------
    PIL.Image.Image, RGB; ``image.info["layout"]`` is its :class:`Layout`.
    """
    from PIL import Image, ImageDraw, ImageFilter

    h0, w0 = rgb.shape[:2]
    size = picture_size(w0, h0, max_side)
    scale = size[0] / w0
    canvas = _resized(rgb, size)
    width, height = size
    mask = result.silhouette()
    if mask is not None and mask.shape == (h0, w0):
        # The server resamples the template's render smoothly into the photo's pixels; a
        # smooth resize to the picture and a threshold keep the outline a curve.
        mask_im = Image.fromarray(mask.astype(np.uint8) * 255, "L")
        if mask_im.size != size:
            mask_im = mask_im.resize(size, Image.Resampling.BILINEAR).point(
                lambda v: 255 if v >= 128 else 0
            )
        edge = mask_im.filter(ImageFilter.FIND_EDGES).filter(
            ImageFilter.MaxFilter(outline_width(width, height))
        )
        canvas.paste(Image.new("RGB", size, _OUTLINE), mask=edge)

    draw = ImageDraw.Draw(canvas)
    line = max(2, outline_width(width, height) - 1)
    if box is not None:
        x0, y0, x1, y1 = (float(v) * scale for v in box)
        draw.rectangle((x0, y0, x1 - 1, y1 - 1), outline=_STROKE, width=line + 2)
        draw.rectangle((x0, y0, x1 - 1, y1 - 1), outline=_BOX, width=line)

    px = text_px(width, height)
    v = result.viewpoint
    label = (
        f"az {v.azimuth:.1f}°  el {v.elevation:.1f}°  tilt {v.tilt:.1f}°   "
        f"score {result.score:.2f}  {result.iterations} it"
        f"{'' if result.converged else ' (not converged)'}"
    )
    if result.reliability is not None:
        label += f"  reliability {result.reliability:.2f}"
    margin = max(4, px // 3)
    caption = draw_text(draw, (margin, margin), label, px)
    plot = _plot(draw, result, width, height, px)
    canvas.info["layout"] = Layout(width, height, px, caption, plot)
    return canvas


def _plot(
    d: PILImageDraw.ImageDraw, result: AlignmentResult, width: int, height: int, px: int
) -> tuple[int, int, int, int] | None:
    """Azimuth, elevation and tilt against iteration, an inset at the bottom right."""
    # Iteration 0 is the coarse start; iteration i is the viewpoint after step i.
    points = [result.coarse] + [s.updated for s in result.trajectory]
    if len(points) < 2:
        return None
    pw = max(160, round(PLOT_SHARE * width))
    ph = max(100, round(pw * 0.55))
    pw, ph = min(pw, width), min(ph, height)
    margin = max(4, px // 3)
    left, top = width - pw - margin, height - ph - margin
    d.rectangle((left, top, left + pw, top + ph), fill=(0, 0, 0), outline=(220, 220, 220),
                width=max(1, px // 12))  # fmt: skip
    series = [
        [p.azimuth for p in points],
        [p.elevation for p in points],
        [p.tilt for p in points],
    ]
    lo = min(min(s) for s in series)
    hi = max(max(s) for s in series)
    span = hi - lo or 1.0
    n = len(points) - 1
    small = max(10, round(px * 0.8))
    inner = (left + small * 3, top + small * 2, left + pw - small, top + ph - small * 2)
    line = max(2, px // 6)
    for (_name, colour), values in zip(_SERIES, series, strict=True):
        xy = [
            (
                inner[0] + (inner[2] - inner[0]) * i / n,
                inner[3] - (inner[3] - inner[1]) * (val - lo) / span,
            )
            for i, val in enumerate(values)
        ]
        d.line(xy, fill=colour, width=line)
    x = left + small // 2
    for name, colour in _SERIES:
        x = draw_text(d, (x, top + small // 4), name, small, colour)[2] + small
    draw_text(d, (left + small // 4, inner[1] - small // 2), f"{hi:.0f}°", small)
    draw_text(d, (left + small // 4, inner[3] - small // 2), f"{lo:.0f}°", small)
    draw_text(d, (inner[0], inner[3] + small // 4), "start", small)
    last = f"it {n}"
    draw_text(d, (inner[2] - small * len(last) * 0.55, inner[3] + small // 4), last, small)
    return left, top, left + pw, top + ph


def render_parts_overlay(
    rgb: np.ndarray,
    labels: np.ndarray,
    names: Sequence[str],
    *,
    max_side: int | None = DEFAULT_MAX_SIDE,
) -> PILImage.Image:
    """The photo with each part tinted in its colour, outlined, and a legend, at
    :func:`picture_size`; ``image.info["layout"]`` is its :class:`Layout`."""
    from PIL import Image, ImageDraw

    h0, w0 = rgb.shape[:2]
    size = picture_size(w0, h0, max_side)
    width, height = size
    base = np.asarray(_resized(rgb, size), np.float32)
    lab = labels
    if lab.shape != (height, width):
        lab = np.asarray(
            Image.fromarray(labels.astype(np.uint8), "L").resize(size, Image.Resampling.NEAREST)
        )
    palette = np.array([(0, 0, 0), *(PART_COLOURS * 8)[: max(len(names), 1)]], np.float32)
    lab = np.clip(lab, 0, len(palette) - 1)
    on = (lab > 0)[..., None]
    mixed = np.where(on, 0.4 * base + 0.6 * palette[lab], base).astype(np.uint8)
    edge = np.zeros(lab.shape, bool)
    edge[:-1] |= lab[:-1] != lab[1:]
    edge[:, :-1] |= lab[:, :-1] != lab[:, 1:]
    edge_im = Image.fromarray(edge.astype(np.uint8) * 255, "L")
    from PIL import ImageFilter

    edge_im = edge_im.filter(ImageFilter.MaxFilter(max(1, outline_width(width, height) - 2)))
    canvas = Image.fromarray(mixed, "RGB")
    canvas.paste(Image.new("RGB", size, (255, 255, 255)), mask=edge_im)
    draw = ImageDraw.Draw(canvas)
    px = text_px(width, height)
    margin = max(4, px // 3)
    y = margin
    x1 = margin
    for i, name in enumerate(names):
        sw = (margin, y + px // 8, margin + px, y + px + px // 8)
        draw.rectangle(sw, fill=tuple(int(c) for c in palette[i + 1]), outline=_STROKE,
                       width=max(1, px // 10))  # fmt: skip
        bb = draw_text(draw, (margin + px + px // 2, y), name, px)
        x1 = max(x1, bb[2])
        y = bb[3] + px // 3
    legend = (margin, margin, x1, y)
    canvas.info["layout"] = Layout(width, height, px, legend, None, legend)
    return canvas


def save_picture(image: PILImage.Image, path: str | Path) -> Path:
    """Write ``image``: JPEG (quality 90) when the name ends in .jpg or .jpeg, else the
    format its suffix names (PNG for .png)."""
    p = Path(path)
    if p.suffix.lower() in (".jpg", ".jpeg"):
        image.convert("RGB").save(p, "JPEG", quality=90)
    else:
        image.save(p)
    return p
