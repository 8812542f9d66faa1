"""Crops, disparity maps and synthetic photos (preprocess.py, synthesis.py).

Geometry is checked on a synthetic depth map (a fronto-parallel disc 0.4 in front of
the object centre); synthetic photos use one real renderer of the chair template.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from ispa_pose.geometry import Viewpoint, backproject, project
from ispa_pose.limits import DEFAULT_IMAGE_SIZE
from ispa_pose.preprocess import (
    BOX_MARGIN,
    DISPARITY_SIZE,
    GRID,
    INPUT_SIZE,
    Box,
    disparity_map,
    disparity_side,
    grid_side,
    mask_box,
    normalize,
    prepare_photo,
    prepare_render,
    square_crop_matrix,
    template_render_side,
    warp,
)
from ispa_train.synthesis import jitter_box, nocs_grid, sample_viewpoint, synthesize

REPO = Path(__file__).resolve().parents[2]
SIZE = 96
FRONT = Viewpoint(0.0, 0.0, 0.0)


def apply(m: np.ndarray, x: float, y: float) -> np.ndarray:
    return m @ np.array([x, y, 1.0])


def plane(size: int = SIZE, r: float = 20.0, depth: float = 1.8) -> tuple[np.ndarray, np.ndarray]:
    """(alpha, depth) of a disc at constant depth, centred in the render."""
    y, x = np.mgrid[0:size, 0:size]
    alpha = (((x + 0.5 - size / 2) ** 2 + (y + 0.5 - size / 2) ** 2) <= r * r).astype(np.float32)
    return alpha, alpha * np.float32(depth)


# -- crops ------------------------------------------------------------------------------


@pytest.mark.parametrize("box", [Box(10, 20, 50, 40), Box(100, 5, 120, 95), Box(0, 0, 7, 7)])
def test_crop_matrix_centres_the_box_and_keeps_aspect(box: Box) -> None:
    m = square_crop_matrix(box)
    cx, cy = (box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2
    assert apply(m, cx, cy) == pytest.approx([INPUT_SIZE / 2, INPUT_SIZE / 2])
    assert m[0, 0] == m[1, 1] > 0 and m[0, 1] == m[1, 0] == 0
    # The longer side fills the crop less the margin on both ends; the box lies inside.
    longer = max(box.width, box.height) * m[0, 0]
    assert longer == pytest.approx(INPUT_SIZE / (1 + 2 * BOX_MARGIN))
    for x, y in ((box.x0, box.y0), (box.x1, box.y1)):
        px, py = apply(m, x, y)
        assert 0 < px < INPUT_SIZE and 0 < py < INPUT_SIZE


def test_mask_box_is_tight_and_none_when_empty() -> None:
    mask = np.zeros((30, 40), np.float32)
    assert mask_box(mask) is None
    mask[5:9, 12:20] = 1
    assert mask_box(mask) == Box(12, 5, 20, 9)


def test_warp_fills_the_border_and_keeps_masks_binary_with_nearest() -> None:
    mask = np.zeros((50, 50), np.float32)
    mask[10:40, 20:30] = 1
    m = square_crop_matrix(Box(0, 0, 200, 200))  # shrinks: most of the crop is outside
    out = warp(mask, m, nearest=True)
    assert out.shape == (INPUT_SIZE, INPUT_SIZE)
    assert set(np.unique(out)) <= {0.0, 1.0} and out.sum() > 0
    rgb = np.full((50, 50, 3), 7, np.uint8)
    assert tuple(warp(rgb, m, border=(1, 2, 3))[-1, -1]) == (1, 2, 3)


def test_normalize_scales_to_about_unit_range_channels_first() -> None:
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 255
    x = normalize(rgb)
    assert x.shape == (3, 4, 5) and x.dtype == np.float32
    assert x[0].max() == pytest.approx(1.0) and x[1].min() == pytest.approx(-127 / 128)


def test_prepare_photo_defaults_to_the_whole_image() -> None:
    rgb = np.zeros((60, 90, 3), np.uint8)
    x, m = prepare_photo(rgb, None)
    assert x.shape == (3, INPUT_SIZE, INPUT_SIZE)
    assert apply(m, 45, 30) == pytest.approx([INPUT_SIZE / 2] * 2)
    assert np.allclose(m, square_crop_matrix(Box(0, 0, 90, 60)))


# -- disparity --------------------------------------------------------------------------


def direct_flow(depth: np.ndarray, vp: Viewpoint, shift: tuple[float, float, float]) -> np.ndarray:
    """Mean pixel displacement of the object's points, projected directly in both views."""
    pts, _ = backproject(depth, vp)
    return (project(pts, vp.moved(shift), SIZE) - project(pts, vp, SIZE)).mean(axis=0)


def coverage(alpha: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Object share of every disparity cell, sampled like disparity_map samples the flow."""
    crop = warp(alpha, m, nearest=True)
    return cv2.resize(crop, (DISPARITY_SIZE,) * 2, interpolation=cv2.INTER_AREA)


def test_disparity_is_zero_on_the_background_and_not_on_the_object() -> None:
    alpha, depth = plane()
    m = square_crop_matrix(mask_box(alpha))  # type: ignore[arg-type]
    d = disparity_map(depth, FRONT, m)
    assert d.shape == (2, DISPARITY_SIZE, DISPARITY_SIZE) and d.dtype == np.float32
    cov = coverage(alpha, m)
    assert (cov == 0).any() and (cov == 1).any()
    assert np.all(d[:, cov == 0] == 0)
    assert np.all(np.abs(d[:, cov == 1]).sum(axis=0) > 0)


def test_no_shift_no_disparity() -> None:
    alpha, depth = plane()
    m = square_crop_matrix(mask_box(alpha))  # type: ignore[arg-type]
    assert np.abs(disparity_map(depth, FRONT, m, shift=(0.0, 0.0, 0.0))).max() < 1e-4


@pytest.mark.parametrize(
    ("shift", "axis", "sign"),
    [
        # Camera moves right: points nearer than the centre move left in the image.
        ((10.0, 0.0, 0.0), 0, -1.0),
        # Camera moves up: nearer points move down (image y points down).
        ((0.0, 10.0, 0.0), 1, +1.0),
    ],
)
def test_disparity_sign_and_size_match_a_direct_projection(
    shift: tuple[float, float, float], axis: int, sign: float
) -> None:
    alpha, depth = plane()
    m = square_crop_matrix(mask_box(alpha))  # type: ignore[arg-type]
    want = direct_flow(depth, FRONT, shift)
    assert np.sign(want[axis]) == sign
    d = disparity_map(depth, FRONT, m, shift=shift)
    inside = coverage(alpha, m) == 1
    got = d[axis][inside].mean()
    # In crop pixels over the crop size.
    assert got == pytest.approx(want[axis] * m[0, 0] / INPUT_SIZE, rel=0.05)
    # The other axis hardly moves.
    assert abs(d[1 - axis][inside].mean()) < 0.2 * abs(got)


def test_prepare_render_shapes() -> None:
    alpha, depth = plane()
    rgb = np.where(alpha[..., None] > 0, 200, 128).astype(np.uint8).repeat(3, axis=2)
    p = prepare_render(rgb, alpha, depth, FRONT)
    assert p.image.shape == (3, INPUT_SIZE, INPUT_SIZE) and p.image.dtype == np.float32
    assert p.alpha.shape == (1, GRID, GRID)
    assert p.alpha.min() >= 0 and p.alpha.max() <= 1 and p.alpha[0, 5, 5] == pytest.approx(1)
    assert p.alpha[0, 0, 0] == 0
    assert p.disparity.shape == (2, DISPARITY_SIZE, DISPARITY_SIZE)
    assert p.matrix.shape == (2, 3)
    assert np.allclose(p.matrix, square_crop_matrix(mask_box(alpha)))  # type: ignore[arg-type]
    # An empty render is framed whole instead of failing.
    empty = prepare_render(rgb, np.zeros_like(alpha), np.zeros_like(depth), FRONT)
    assert np.allclose(empty.matrix, square_crop_matrix(Box(0, 0, SIZE, SIZE)))
    assert np.all(empty.disparity == 0) and np.all(empty.alpha == 0)


def test_prepare_render_and_photo_for_a_larger_input() -> None:
    alpha, depth = plane()
    rgb = np.where(alpha[..., None] > 0, 200, 128).astype(np.uint8).repeat(3, axis=2)
    p = prepare_render(rgb, alpha, depth, FRONT, 224)
    assert p.image.shape == (3, 224, 224)
    assert p.alpha.shape == (1, 14, 14) and p.disparity.shape == (2, 56, 56)
    assert np.allclose(p.matrix, square_crop_matrix(mask_box(alpha), 224))  # type: ignore[arg-type]
    small = prepare_render(rgb, alpha, depth, FRONT)
    # The same object fraction of the crop, and disparities relative to the crop size:
    assert p.alpha.mean() == pytest.approx(small.alpha.mean(), abs=0.02)
    on, on_small = p.disparity[0] != 0, small.disparity[0] != 0
    assert on_small.any()
    assert p.disparity[0][on].mean() == pytest.approx(small.disparity[0][on_small].mean(), rel=0.05)
    x, m = prepare_photo(rgb, None, 224)
    assert x.shape == (3, 224, 224) and m[0, 0] == pytest.approx(224 / (SIZE * 1.16))


def test_sides_that_go_with_an_input() -> None:
    assert (grid_side(160), disparity_side(160), template_render_side(160)) == (10, 40, 192)
    assert (grid_side(224), disparity_side(224), template_render_side(224)) == (14, 56, 272)
    assert (GRID, DISPARITY_SIZE) == (grid_side(INPUT_SIZE), disparity_side(INPUT_SIZE))
    # The server's default render size for the shipped networks is the one they trained at.
    assert template_render_side(INPUT_SIZE) == DEFAULT_IMAGE_SIZE


def test_nocs_grid_of_a_plane() -> None:
    alpha, depth = plane()
    m = square_crop_matrix(mask_box(alpha))  # type: ignore[arg-type]
    nocs, mask = nocs_grid(depth, FRONT, m)
    assert nocs.shape == (3, GRID, GRID) and mask.shape == (1, GRID, GRID)
    on = mask[0] > 0
    assert on.any() and not on.all()
    # The disc lies in the plane y = −0.4 (0.4 in front of the origin, towards the camera).
    assert np.allclose(nocs[1][on], -0.4, atol=1e-4)
    assert np.all(nocs[:, ~on] == 0)


# -- synthetic photos -------------------------------------------------------------------


def test_sample_viewpoint_ranges() -> None:
    rng = np.random.default_rng(0)
    vps = np.stack([sample_viewpoint(rng).angles() for _ in range(500)])
    assert np.all((vps[:, 0] >= -180) & (vps[:, 0] < 180))
    assert np.all((vps[:, 1] >= -10) & (vps[:, 1] <= 60))
    assert np.all(np.abs(vps[:, 2]) <= 15)
    assert vps[:, 0].std() > 80  # azimuth uniform


def test_jitter_box_stays_within_a_few_percent() -> None:
    rng = np.random.default_rng(1)
    box = Box(40, 30, 140, 80)
    a = 0.07
    for _ in range(300):
        j = jitter_box(rng, box, a)
        assert abs((j.x0 + j.x1) / 2 - 90) <= a * box.width + 1e-9
        assert abs((j.y0 + j.y1) / 2 - 55) <= a * box.height + 1e-9
        assert (1 - a) * box.width <= j.width <= (1 + a) * box.width
        assert (1 - a) * box.height <= j.height <= (1 + a) * box.height
    assert jitter_box(rng, box, 0.0) == box


@pytest.fixture(scope="module")
def chair_renderer() -> Iterator[object]:
    from ispa_pose.rendering import RendererUnavailable, TemplateRenderer
    from ispa_pose.templates import TemplateRegistry

    try:
        r = TemplateRenderer(TemplateRegistry.load(REPO / "templates").for_category("chair"), SIZE)
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    yield r
    r.close()


BACKGROUNDS = [np.random.default_rng(2).integers(0, 256, (80, 100, 3), dtype=np.uint8)]


def test_synthesize_is_deterministic_for_a_seed(chair_renderer: object) -> None:
    a = synthesize(np.random.default_rng(5), chair_renderer, BACKGROUNDS)  # type: ignore[arg-type]
    b = synthesize(np.random.default_rng(5), chair_renderer, BACKGROUNDS)  # type: ignore[arg-type]
    assert a.crop.shape == (INPUT_SIZE, INPUT_SIZE, 3) and a.crop.dtype == np.uint8
    assert a.full.shape == (SIZE, SIZE, 3)
    assert np.array_equal(a.crop, b.crop) and np.array_equal(a.full, b.full)
    assert a.box == b.box and a.viewpoint == b.viewpoint
    assert np.array_equal(a.nocs, b.nocs) and np.array_equal(a.mask, b.mask)
    c = synthesize(np.random.default_rng(6), chair_renderer, BACKGROUNDS)  # type: ignore[arg-type]
    assert not np.array_equal(a.crop, c.crop)


def test_nocs_lie_on_the_object_inside_the_unit_box(chair_renderer: object) -> None:
    rng = np.random.default_rng(8)
    for _ in range(3):
        vp = Viewpoint(*sample_viewpoint(rng).angles()[:2], 0.0)
        ph = synthesize(rng, chair_renderer, BACKGROUNDS, vp, occlusion=0.0)  # type: ignore[arg-type]
        on = ph.mask[0] > 0
        assert on.sum() >= 10
        pts = ph.nocs[:, on].T
        # Templates are box-centred with a unit bounding-box diagonal.
        assert np.all(np.abs(pts) <= 0.5 + 1e-3)
        assert np.all(np.linalg.norm(pts, axis=1) <= 0.5 + 1e-3)
        assert np.all(ph.nocs[:, ~on] == 0)
        # Each point projects back onto its grid cell's centre in the crop.
        m = square_crop_matrix(ph.box)
        px = project(pts, vp, SIZE)
        crop = px @ m[:, :2].T + m[:, 2]
        cell = INPUT_SIZE // GRID
        ii, jj = np.nonzero(on)
        centres = np.stack([jj * cell + cell // 2, ii * cell + cell // 2], axis=1)
        assert np.abs(crop - centres).max() <= m[0, 0] + 1.0
