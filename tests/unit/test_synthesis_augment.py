"""Training-only appearance randomization (synthesis.Augment and its pieces)."""

from __future__ import annotations

import numpy as np
import pytest

from ispa_pose.preprocess import Box
from ispa_train.synthesis import Augment, jpeg_roundtrip, texture_object, truncate_box


def _object(size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    rgb = np.full((size, size, 3), 30, np.uint8)
    alpha = np.zeros((size, size), np.float32)
    alpha[16:48, 16:48] = 1.0
    shade = np.linspace(80, 200, 32).astype(np.uint8)
    rgb[16:48, 16:48] = shade[None, :, None]
    return rgb, alpha


def test_texture_paints_only_the_object_and_keeps_its_shading() -> None:
    rgb, alpha = _object()
    stripes = np.zeros((64, 64, 3), np.uint8)
    stripes[:, ::4] = (200, 40, 40)
    stripes[:, 1::4] = (200, 40, 40)
    out = texture_object(np.random.default_rng(0), rgb, alpha, [stripes])
    assert np.array_equal(out[alpha == 0], rgb[alpha == 0])
    inside = out[16:48, 16:48].astype(float)
    assert not np.array_equal(out[16:48, 16:48], rgb[16:48, 16:48])
    # Shading survives: the object's right half (lit brighter) stays brighter on average.
    assert inside[:, 16:].mean() > inside[:, :16].mean()
    # Without an object or without textures nothing changes.
    assert np.array_equal(texture_object(np.random.default_rng(0), rgb, alpha * 0, [stripes]), rgb)
    assert np.array_equal(texture_object(np.random.default_rng(0), rgb, alpha, []), rgb)


def test_truncate_box_cuts_one_side_by_10_to_30_percent() -> None:
    rng = np.random.default_rng(1)
    box = Box(10.0, 20.0, 110.0, 220.0)
    sides = set()
    for _ in range(200):
        t = truncate_box(rng, box)
        moved = [t.x0 != box.x0, t.x1 != box.x1, t.y0 != box.y0, t.y1 != box.y1]
        assert sum(moved) == 1
        sides.add(moved.index(True))
        kept = min(t.width / box.width, t.height / box.height)
        assert 0.7 - 1e-9 <= kept <= 0.9 + 1e-9
    assert sides == {0, 1, 2, 3}


def test_jpeg_roundtrip_keeps_shape_and_changes_pixels() -> None:
    img = np.random.default_rng(2).integers(0, 256, (48, 48, 3), dtype=np.uint8)
    out = jpeg_roundtrip(np.random.default_rng(3), img)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert not np.array_equal(out, img)
    assert np.abs(out.astype(int) - img.astype(int)).mean() < 80


def test_augment_defaults_are_training_only_probabilities() -> None:
    a = Augment()
    assert a.textures == () and 0 < a.texture < 1 and 0 < a.jpeg < 1 and 0 < a.truncation < 1


def test_synthesize_without_augment_draws_the_same_photo_as_before(tmp_path) -> None:
    """augment=None must not consume random numbers: the held-out protocol stays the same."""
    trimesh = pytest.importorskip("trimesh")
    from ispa_pose.rendering import RendererUnavailable, TemplateRenderer
    from ispa_train.synthesis import synthesize

    scene = trimesh.Scene(trimesh.creation.box(extents=(0.5, 0.4, 0.7)))
    try:
        r = TemplateRenderer(scene, 96)
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    bg = [np.random.default_rng(5).integers(0, 256, (80, 80, 3), dtype=np.uint8)]
    try:
        a = synthesize(np.random.default_rng(9), r, bg)
        b = synthesize(np.random.default_rng(9), r, bg, augment=None)
        c = synthesize(
            np.random.default_rng(9), r, bg, augment=Augment(textures=bg, texture=1.0, jpeg=1.0)
        )
    finally:
        r.close()
    assert np.array_equal(a.crop, b.crop) and a.viewpoint == b.viewpoint
    assert not np.array_equal(a.crop, c.crop)
