"""The overlay's silhouette at the photo's resolution: smooth at any photo size.

The server renders the template at the session's image_size and resamples its mask into
the photo (``ispa_pose.silhouette``); the client traces that mask's outline on the
photo (``ispa_client.overlay``).  On a photo ten or twenty times the render's size a
plainly resampled binary mask is a staircase of render pixels; these tests fail on it.
"""

from __future__ import annotations

import dataclasses
import io

import cv2
import numpy as np
import pytest
from PIL import Image

from ispa_client.overlay import _OUTLINE, outline_width, render_overlay
from ispa_client.types import AlignmentResult, Timings, Viewpoint
from ispa_pose.silhouette import photo_silhouette

RENDER = 64
SCALE = 20.0
RADIUS = 24.0  # render pixels


def _disc(shape: tuple[int, int], cx: float, cy: float, r: float) -> np.ndarray:
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    return ((x - cx) ** 2 + (y - cy) ** 2) < r * r


def _outline_length(mask: np.ndarray) -> float:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(contours, key=len)
    return float(cv2.arcLength(cv2.approxPolyDP(c, 1.0, True), True))


def _large_silhouette() -> tuple[np.ndarray, np.ndarray]:
    c = RENDER / 2 - 0.5  # pixel centres at integer coordinates, as OpenCV's warps
    alpha = _disc((RENDER, RENDER), c, c, RADIUS).astype(np.float32)
    to_photo = np.array([[SCALE, 0.0, 0.0], [0.0, SCALE, 0.0]])
    side = int(RENDER * SCALE)
    sil = photo_silhouette(alpha, to_photo, (side, side)) > 0
    ideal = _disc((side, side), c * SCALE, c * SCALE, RADIUS * SCALE)
    return sil, ideal


def test_silhouette_on_a_large_photo_is_a_smooth_curve() -> None:
    sil, ideal = _large_silhouette()
    assert (sil & ideal).sum() / (sil | ideal).sum() > 0.97
    # A staircase of 20-pixel steps is ~6% longer than the circle (25% if not
    # interpolated at all); a smooth outline is within 3%.
    assert _outline_length(sil) / (2 * np.pi * RADIUS * SCALE) < 1.03


def test_thin_parts_survive_the_smoothing() -> None:
    alpha = np.zeros((RENDER, RENDER), np.float32)
    alpha[10:50, 30] = 1.0  # a one-pixel-wide leg
    sil = photo_silhouette(alpha, np.array([[4.0, 0, 0], [0, 4.0, 0]]), (RENDER * 4, RENDER * 4))
    assert sil[40 * 4 // 2 + 40, :].any()


def _result(mask: np.ndarray) -> AlignmentResult:
    buf = io.BytesIO()
    Image.fromarray(mask.astype(np.uint8) * 255, "L").save(buf, format="PNG")
    v = Viewpoint(10.0, 5.0, 0.0, 2.2)
    return AlignmentResult(
        viewpoint=v, trajectory=(), converged=True, iterations=1, coarse=v, score=0.9,
        timings=Timings(0, 0, 0, 0, 0, 0), silhouette_png=buf.getvalue(),
    )  # fmt: skip


@pytest.mark.parametrize("size", [(480, 640), (1800, 2400)])
def test_overlay_outline_follows_the_mask_at_the_photos_resolution(size: tuple[int, int]) -> None:
    h, w = size
    mask = _disc(size, w / 2, h / 2, h / 3)
    photo = np.full((h, w, 3), 40, np.uint8)
    out = np.asarray(render_overlay(photo, _result(mask), max_side=None))
    assert out.shape == (h, w, 3)
    drawn = np.all(out == _OUTLINE, axis=-1)
    # Along the row through the centre, the outline crosses the right edge of the disc
    # once, as thick as outline_width says (which grows with the photo).
    row = drawn[h // 2, w // 2 :]
    k = outline_width(w, h)
    assert k >= (7 if w > 2000 else 3)
    assert k - 1 <= row.sum() <= k + 1
    # Every outline pixel lies within the outline's width of the disc's boundary.
    y, x = np.nonzero(drawn[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4])
    dist = np.hypot(x + w // 4 - w / 2, y + h // 4 - h / 2) - h / 3
    assert np.abs(dist).max() <= k


class _DiscRenderer:
    """A renderer of a disc filling half its frame, at any size it is asked for."""

    def __init__(self, size: int, resizable: bool) -> None:
        self.size, self.resizable, self.sizes = size, resizable, []

    def render(self, vp: object, *, parts: bool = False, size: int | None = None) -> object:
        from ispa_pose.rendering import RenderResult

        n = size or self.size
        self.sizes.append(n)
        c = n / 2 - 0.5
        alpha = _disc((n, n), c, c, n / 4).astype(np.float32)
        rgb = np.repeat((alpha[..., None] * 200).astype(np.uint8), 3, axis=2)
        return RenderResult(rgb=rgb, alpha=alpha, depth=alpha * 2.0)


@pytest.mark.parametrize("resizable", [True, False])
def test_the_silhouette_of_a_large_photo_is_rendered_again_at_its_resolution(
    resizable: bool,
) -> None:
    from ispa_pose.aligner import OUTLINE_MAX_RENDER, Aligner, PhotoFeatures
    from ispa_pose.geometry import Viewpoint
    from ispa_pose.preprocess import Box, square_crop_matrix

    side = 1600
    pf = PhotoFeatures(
        descriptors=np.zeros((1, 64, 10, 10), np.float32),
        features=np.zeros((1, 112, 10, 10), np.float32),
        matrix=square_crop_matrix(Box(0, 0, side, side)),
        shape=(side, side),
    )
    r = _DiscRenderer(RENDER, resizable)
    sil = Aligner(runner=None).silhouette(r, Viewpoint(0.0, 20.0, 0.0), pf) > 0  # type: ignore[arg-type]
    assert sil.shape == (side, side)
    if not resizable:
        assert r.sizes == [RENDER]  # the session's frame, resampled
        return
    # About one render pixel per photo pixel: the disc fills the crop, 1.16 x the photo.
    assert r.sizes[0] == RENDER and RENDER * 8 < r.sizes[1] <= OUTLINE_MAX_RENDER
    ys, xs = np.nonzero(sil)
    radius = (xs.max() - xs.min() + 1) / 2
    ideal = _disc((side, side), xs.mean(), ys.mean(), radius)
    assert (sil & ideal).sum() / (sil | ideal).sum() > 0.99
    assert _outline_length(sil) / (2 * np.pi * radius) < 1.02


def _stepped(mask: np.ndarray) -> AlignmentResult:
    from ispa_client.types import AlignmentStep, StepTimings, ViewpointDelta

    r = _result(mask)
    views = [Viewpoint(10.0 + 8 * i, 5.0 + i, 0.5 * i, 2.2) for i in range(4)]
    steps = tuple(
        AlignmentStep(
            index=i,
            rendered=views[i],
            delta=ViewpointDelta(8.0, 1.0, 0.5),
            updated=views[i + 1],
            timings=StepTimings(0, 0, 0),
        )  # fmt: skip
        for i in range(3)
    )
    return dataclasses.replace(r, trajectory=steps, iterations=3, coarse=views[0])


def _drawn(out: np.ndarray, box: tuple[int, int, int, int], colour: tuple[int, int, int]) -> int:
    x0, y0, x1, y1 = box
    return int(np.all(out[y0:y1, x0:x1] == colour, axis=-1).sum())


def test_a_phone_photo_overlay_is_readable_small_and_quick(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A 4000 x 3000 photo: the written picture is 1600 px wide, its caption at least 2.5 %
    of the shorter side high and its plot a third of the width, both drawn where the
    layout says; as JPEG it is well under 2 MB, and drawing takes well under a second."""
    import time

    from ispa_client.overlay import _SERIES, _TEXT, save_picture

    h, w = 3000, 4000
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)  # busy, like a real photo
    result = _stepped(_disc((h, w), w / 2, h / 2, h / 3))
    t0 = time.perf_counter()
    img = render_overlay(photo, result, (800, 400, 3200, 2700))
    path = save_picture(img, tmp_path / "overlay.jpg")
    elapsed = time.perf_counter() - t0
    layout = img.info["layout"]
    assert img.size == (1600, 1200) == (layout.width, layout.height)
    assert layout.text_px >= 0.025 * 1200
    x0, y0, x1, y1 = layout.caption
    assert y1 - y0 >= 0.025 * 1200 and x1 - x0 > 8 * layout.text_px
    out = np.asarray(img)
    assert _drawn(out, layout.caption, _TEXT) > 20 * layout.text_px  # letters, not a gap
    assert layout.plot is not None
    px0, py0, px1, py1 = layout.plot
    assert px1 - px0 >= 0.30 * 1600 and py1 - py0 >= 0.15 * 1200
    for _name, colour in _SERIES:
        assert _drawn(out, layout.plot, colour) > 100
    with Image.open(path) as back:
        assert back.format == "JPEG" and back.size == (1600, 1200)
    assert path.stat().st_size < 2_000_000
    assert elapsed < 2.0, elapsed  # < 1 s on the development machine; slack for CI
    full = render_overlay(photo, result, max_side=None)
    assert full.size == (w, h) and full.info["layout"].text_px >= 0.025 * h


def test_the_parts_overlay_has_a_legend_sized_with_the_photo() -> None:
    from ispa_client.overlay import render_parts_overlay

    h, w = 3000, 4000
    labels = np.zeros((h, w), np.uint8)
    labels[1000:2000, 1000:2000] = 1
    labels[2000:2600, 1000:2000] = 2
    img = render_parts_overlay(np.full((h, w, 3), 120, np.uint8), labels, ["seat", "legs"])
    layout = img.info["layout"]
    assert img.size == (1600, 1200) and layout.legend is not None
    x0, y0, x1, y1 = layout.legend
    assert y1 - y0 >= 2 * 0.025 * 1200 and x1 - x0 >= 2 * layout.text_px
