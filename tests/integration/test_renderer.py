"""The offscreen template renderer on the four shipped templates (real OpenGL, CPU Mesa is fine).

Writes a contact sheet per template to ``build/contact_sheets/<template_id>.png``
(RGB row over a colourised part-label row, 8 azimuths) for a human to look at.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy import ndimage
from scipy.spatial import cKDTree

from ispa_lab import bench_render
from ispa_pose.geometry import Viewpoint, backproject, camera_pose, distance_for_fov, project
from ispa_pose.meshes import merged_mesh
from ispa_pose.parts import CATEGORIES
from ispa_pose.rendering import (
    PHOTO_MULTISAMPLE,
    TEMPLATE_BACKGROUND,
    TEMPLATE_MULTISAMPLE,
    RenderResult,
    TemplateRenderer,
)
from ispa_pose.templates import Template, TemplateRegistry

REPO = Path(__file__).resolve().parents[2]
SIZE = 128
AZIMUTHS = tuple(range(0, 360, 45))
SHEET_ELEVATION = 20.0
PALETTE = np.array(
    [[0, 0, 0], [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48]],
    dtype=np.uint8,
)
"""Part colours: 0 background, then parts 1, 2, ... in registry order."""


@pytest.fixture(scope="module")
def registry() -> TemplateRegistry:
    return TemplateRegistry.load(REPO / "templates")


@pytest.fixture(scope="module")
def renderers(registry: TemplateRegistry) -> Iterator[dict[str, TemplateRenderer]]:
    """One renderer per template, all alive together for the whole module."""
    out = {t.category: TemplateRenderer(t, SIZE) for t in registry.templates}
    yield out
    for r in out.values():
        r.close()


@pytest.fixture(scope="module")
def sweeps(
    renderers: dict[str, TemplateRenderer],
) -> dict[str, list[tuple[Viewpoint, RenderResult]]]:
    """8 azimuths at 20° elevation per category, with part images."""
    return {
        c: [
            (vp, r.render(vp, parts=True))
            for vp in (Viewpoint(a, SHEET_ELEVATION) for a in AZIMUTHS)
        ]
        for c, r in renderers.items()
    }


@pytest.fixture(params=CATEGORIES)
def category(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def test_identical_viewpoints_give_identical_pixels(
    renderers: dict[str, TemplateRenderer], category: str
) -> None:
    r = renderers[category]
    vp = Viewpoint(-37.5, 12.0, 4.0)
    a = r.render(vp, parts=True)
    r.render(Viewpoint(120.0, 35.0, -8.0))  # something else in between
    b = r.render(vp, parts=True)
    assert a.rgb.shape == (SIZE, SIZE, 3) and a.rgb.dtype == np.uint8
    assert a.depth.shape == (SIZE, SIZE) and a.depth.dtype == np.float32
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert a.parts is not None and b.parts is not None
    np.testing.assert_array_equal(a.parts, b.parts)


def test_front_keypoint_faces_the_camera_at_azimuth_zero(
    registry: TemplateRegistry, renderers: dict[str, TemplateRenderer], category: str
) -> None:
    template = registry.for_category(category)
    front = np.array(template.keypoints["front"], dtype=np.float64)

    def keypoint_depth(vp: Viewpoint) -> float:
        pose = camera_pose(vp)
        return float(-((front - pose[:3, 3]) @ pose[:3, :3])[2])

    v0, v180 = Viewpoint(0.0, 10.0), Viewpoint(180.0, 10.0)
    assert keypoint_depth(v0) < keypoint_depth(v180)
    # Seen from the front, the front keypoint is on the visible surface: the depth
    # buffer at (or right next to) its projection equals its own depth.
    depth = renderers[category].render(v0).depth
    u, v = project(front[None], v0, SIZE)[0]
    iu, iv = int(u), int(v)
    patch = depth[iv - 1 : iv + 2, iu - 1 : iu + 2]
    assert np.min(np.abs(patch - keypoint_depth(v0))) < 0.01


def test_alpha_matches_depth_and_the_object_fits_the_frame(
    sweeps: dict[str, list[tuple[Viewpoint, RenderResult]]], category: str
) -> None:
    for vp, res in sweeps[category]:
        obj = res.depth > 0
        np.testing.assert_array_equal(res.alpha, obj.astype(np.float32))
        assert set(np.unique(res.alpha)) <= {0.0, 1.0}
        assert 0.02 < obj.mean() < 0.8, vp
        # The unit-diagonal object at the default distance fits inside the frame.
        borders = (obj[0].any(), obj[-1].any(), obj[:, 0].any(), obj[:, -1].any())
        assert not any(borders), (vp, borders)
        assert res.rgb[obj].max() > 0


def test_rgb_shows_nothing_that_alpha_misses(
    sweeps: dict[str, list[tuple[Viewpoint, RenderResult]]], category: str
) -> None:
    # Colour outside the object mask may only be the anti-aliased rim of the mask;
    # anything further out is geometry that alpha, depth and parts do not know about
    # (and that compositing with alpha over a background would silently drop).
    stray = {}
    for vp, res in sweeps[category]:
        rim = ndimage.binary_dilation(res.alpha > 0)
        n = int((np.any(res.rgb != TEMPLATE_BACKGROUND, axis=-1) & ~rim).sum())
        if n:
            stray[vp.azimuth] = f"{n} px ({n / res.alpha.sum():.1%} of the mask)"
    assert not stray, f"coloured pixels beyond the alpha rim, by azimuth: {stray}"


def test_no_object_pixel_renders_pure_black(
    registry: TemplateRegistry,
    sweeps: dict[str, list[tuple[Viewpoint, RenderResult]]],
    category: str,
) -> None:
    # With ambient light every lit surface of a non-black material has some colour; pure
    # black object pixels are geometry the RGB image loses against the black background
    # (e.g. a textured material whose base colour factor is 0).
    names = registry.for_category(category).part_names
    black: dict[str, float] = {}
    for part in range(1, len(names) + 1):
        pix = np.concatenate(
            [res.rgb[res.parts == part] for _, res in sweeps[category] if res.parts is not None]
        )
        share = float(np.mean(pix.max(axis=-1) == 0)) if len(pix) else 0.0
        if share > 0.005:
            black[names[part - 1]] = round(share, 3)
    assert not black, f"share of pure-black pixels by part: {black}"


def test_depth_of_object_pixels_lies_within_half_a_diagonal_of_the_distance(
    sweeps: dict[str, list[tuple[Viewpoint, RenderResult]]], category: str
) -> None:
    for vp, res in sweeps[category]:
        d = res.depth[res.depth > 0]
        # Every point of a unit-diagonal, box-centred object is within 0.5 of the origin.
        assert d.min() >= vp.distance - 0.5 - 1e-3, vp
        assert d.max() <= vp.distance + 0.5 + 1e-3, vp


def test_silhouette_matches_projected_vertices(
    registry: TemplateRegistry,
    sweeps: dict[str, list[tuple[Viewpoint, RenderResult]]],
    category: str,
) -> None:
    # project() and the renderer must agree on the camera (pose, intrinsics, y down):
    # the silhouette's box is the box of the projected vertices, to a pixel.
    vertices = merged_mesh(registry.for_category(category).load_scene()).vertices
    for vp, res in sweeps[category]:
        ys, xs = np.nonzero(res.alpha)
        uv = project(vertices, vp, SIZE)
        rendered = np.array([xs.min(), xs.max() + 1, ys.min(), ys.max() + 1], dtype=np.float64)
        projected = np.array([uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()])
        np.testing.assert_allclose(rendered, projected, atol=1.5, err_msg=str(vp))


def test_part_images_label_valid_parts_and_every_part_shows_up(
    registry: TemplateRegistry,
    sweeps: dict[str, list[tuple[Viewpoint, RenderResult]]],
    category: str,
) -> None:
    n_parts = len(registry.for_category(category).part_names)
    seen: set[int] = set()
    for vp, res in sweeps[category]:
        assert res.parts is not None
        assert res.parts.dtype == np.uint8 and res.parts.shape == (SIZE, SIZE)
        assert res.parts.max() <= n_parts, vp
        np.testing.assert_array_equal(res.parts == 0, res.alpha == 0)
        seen |= set(np.unique(res.parts[res.alpha > 0]).tolist())
    assert seen == set(range(1, n_parts + 1))


def test_backproject_then_project_returns_the_pixel_centres(
    registry: TemplateRegistry, renderers: dict[str, TemplateRenderer]
) -> None:
    vp = Viewpoint(33.0, 21.0, 7.0)
    res = renderers["chair"].render(vp)
    points, mask = backproject(res.depth, vp)
    assert points.shape == (int(mask.sum()), 3)
    np.testing.assert_array_equal(mask, res.depth > 0)
    ys, xs = np.nonzero(mask)
    np.testing.assert_allclose(project(points, vp, SIZE), np.stack([xs, ys], 1) + 0.5, atol=1e-6)
    # The points lie on the object: inside its box and close to its faces.
    scene = registry.for_category("chair").load_scene()
    lo, hi = scene.bounds
    assert np.all(points >= lo - 0.01) and np.all(points <= hi + 0.01)
    surface, _ = trimesh.sample.sample_surface(merged_mesh(scene), 200_000, seed=0)
    dist, _ = cKDTree(surface).query(points)
    assert np.median(dist) < 3e-3
    assert np.percentile(dist, 99) < 0.01


def _reference(r: TemplateRenderer, vps: list[Viewpoint]) -> list[RenderResult]:
    return [r.render(vp) for vp in vps]


def _same(a: RenderResult, b: RenderResult) -> bool:
    return bool(np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth))


def test_two_renderers_alive_at_once_render_correctly(
    registry: TemplateRegistry, renderers: dict[str, TemplateRenderer]
) -> None:
    vps = [Viewpoint(a, 15.0) for a in (0.0, 90.0, 200.0)]
    chair_ref = _reference(renderers["chair"], vps)
    sofa_ref = _reference(renderers["sofa"], vps)
    a = TemplateRenderer(registry.for_category("chair"), SIZE)
    b = TemplateRenderer(registry.for_category("sofa"), SIZE)
    try:
        for i, vp in enumerate(vps):  # interleaved on purpose
            assert _same(a.render(vp), chair_ref[i])
            assert _same(b.render(vp), sofa_ref[i])
        assert not _same(a.render(vps[0]), b.render(vps[0]))
    finally:
        a.close()
        b.close()


def test_one_renderer_from_two_threads_in_turn(renderers: dict[str, TemplateRenderer]) -> None:
    r = renderers["sofa"]
    vps = [Viewpoint(float(a), 10.0 + a / 36.0, 0.0) for a in range(0, 360, 30)]
    ref = _reference(r, vps)

    def job(vp: Viewpoint) -> tuple[int, RenderResult]:
        return threading.get_ident(), r.render(vp)

    # Strictly in turn: frame i on thread i % 2, each frame done before the next starts,
    # so the context must be released by one thread and taken up by the other.
    pools = [ThreadPoolExecutor(max_workers=1) for _ in range(2)]
    try:
        turns = [pools[i % 2].submit(job, vp).result(timeout=60) for i, vp in enumerate(vps)]
    finally:
        for p in pools:
            p.shutdown()
    assert len({ident for ident, _ in turns}) == 2
    # Both workers of one pool racing for the renderer (its lock serialises them).
    with ThreadPoolExecutor(max_workers=2) as pool:
        raced = [f.result(timeout=60) for f in [pool.submit(job, vp) for vp in vps]]
    for vp, (_, a), (_, b), c in zip(vps, turns, raced, ref, strict=True):
        assert _same(a, c), vp
        assert _same(b, c), vp


def test_closing_one_renderer_leaves_the_others_working(
    registry: TemplateRegistry, renderers: dict[str, TemplateRenderer]
) -> None:
    vp = Viewpoint(60.0, 25.0, 0.0)
    ref = {c: r.render(vp) for c, r in renderers.items()}
    extra = TemplateRenderer(registry.for_category("diningtable"), SIZE)
    assert _same(extra.render(vp), ref["diningtable"])
    extra.close()
    assert extra.closed
    extra.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        extra.render(vp)
    # pyrender's own EGL teardown calls eglTerminate on the shared display, which would
    # break every other renderer in the process; ours must not.
    for c, r in renderers.items():
        assert _same(r.render(vp), ref[c]), c
    with TemplateRenderer(registry.for_category("bed"), SIZE) as again:
        assert _same(again.render(vp), ref["bed"])
    assert again.closed
    assert _same(renderers["bed"].render(vp), ref["bed"])


def test_write_contact_sheets(
    registry: TemplateRegistry, sweeps: dict[str, list[tuple[Viewpoint, RenderResult]]]
) -> None:
    out_dir = REPO / "build" / "contact_sheets"
    out_dir.mkdir(parents=True, exist_ok=True)
    for category, sweep in sweeps.items():
        template: Template = registry.for_category(category)
        rgb_row = np.concatenate([res.rgb for _, res in sweep], axis=1)
        part_row = np.concatenate([PALETTE[res.parts] for _, res in sweep], axis=1)
        sheet = np.concatenate([rgb_row, part_row], axis=0)
        path = out_dir / f"{template.id}.png"
        Image.fromarray(sheet).save(path)
        with Image.open(path) as img:
            assert img.size == (SIZE * len(AZIMUTHS), 2 * SIZE)


def test_multisample_changes_only_edges_and_defaults_by_what_is_rendered(
    registry: TemplateRegistry,
) -> None:
    template = registry.for_category("chair")
    vp = Viewpoint(35.0, 20.0, 0.0)
    frames = {}
    for samples in (4, 0):
        with TemplateRenderer(template, SIZE, multisample=samples) as r:
            assert r.multisample == samples
            frames[samples] = r.render(vp)
    a, b = frames[4], frames[0]
    # The silhouette moves by at most a sample offset (the resolved depth is one sample).
    assert (a.alpha != b.alpha).sum() < 0.05 * a.alpha.sum()
    changed = np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max(axis=2) > 8
    assert changed.any()  # the sample count reached the framebuffer
    # ... and changed only pixels near a silhouette or crease, a small share of the object.
    assert changed.sum() < 0.15 * a.alpha.sum()
    with TemplateRenderer(template, 32) as t, TemplateRenderer(template.load_scene(), 32) as p:
        assert (t.multisample, p.multisample) == (TEMPLATE_MULTISAMPLE, PHOTO_MULTISAMPLE)


def test_bench_render_cli_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench" / "render.json"
    argv = ["--templates", str(REPO / "templates"), "--template", "diningtable-table"]
    sizes = ["--sizes", "32", "48", "--multisample", "4", "0"]
    rc = bench_render.main([*argv, *sizes, "--frames", "3", "--json", str(out)])
    assert rc == 0
    assert "diningtable-table" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["platform"] in ("egl", "osmesa")
    assert [(r["size"], r["multisample"]) for r in doc["results"]] == [
        (32, 4), (32, 0), (48, 4), (48, 0)
    ]  # fmt: skip
    for r in doc["results"]:
        assert r["frames"] == 3
        assert 0 < r["min_ms"] <= r["median_ms"] <= r["p90_ms"] <= r["max_ms"]
        assert r["create_ms"] > 0 and r["warmup_ms"] > 0


def test_bench_viewpoints_are_deterministic_and_pascal_like() -> None:
    a, b = bench_render.bench_viewpoints(50, seed=3), bench_render.bench_viewpoints(50, seed=3)
    assert a == b
    assert len({vp.azimuth for vp in a}) == 50
    assert all(0.0 <= vp.elevation <= 40.0 and abs(vp.tilt) <= 10.0 for vp in a)


def _coplanar_scene(colors: list[tuple[int, int, int]]) -> trimesh.Scene:
    """Identical unit boxes, one per colour, added in that order (every face coplanar)."""
    scene = trimesh.Scene()
    for i, c in enumerate(colors):
        box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
        box.visual.face_colors = [*c, 255]
        scene.add_geometry(box, geom_name=f"box{i:02d}")
    return scene


def test_meshes_are_drawn_in_the_order_they_were_added() -> None:
    # pyrender orders equally distant meshes by a set of nodes (memory addresses, so
    # different in every process); coplanar faces then came out differently between
    # runs. The renderer draws them in insertion order: the first added wins every tie.
    red, green = (255, 0, 0), (0, 255, 0)
    for first, second in [(red, green), (green, red)]:
        with TemplateRenderer(_coplanar_scene([first, second]), 64, warmup=False) as r:
            centre = r.render(Viewpoint(20.0, 15.0, 0.0, 3.0)).rgb[28:36, 28:36]
            lead = int(np.argmax(first))
            assert (centre[..., lead] > centre[..., 1 - lead]).all()
    # With many meshes, a set's order is almost surely not the insertion order.
    colors = [(i * 8, 255 - i * 8, 0) for i in range(30)]
    with TemplateRenderer(_coplanar_scene(colors), 32, warmup=False) as r:
        inner = r._renderer._renderer
        assert inner._sorted_mesh_nodes(r._scene) == r._object.nodes


@pytest.mark.parametrize("samples", [TEMPLATE_MULTISAMPLE, PHOTO_MULTISAMPLE])
def test_one_frame_at_another_size_is_the_same_picture_and_leaves_the_renderer_as_it_was(
    registry: TemplateRegistry, samples: int
) -> None:
    template = registry.for_category("chair")
    vp = Viewpoint(35.0, 20.0, 0.0)
    with (
        TemplateRenderer(template, SIZE, multisample=samples) as r,
        TemplateRenderer(template, SIZE * 4, multisample=samples) as big_r,
    ):
        if not r.resizable:  # OSMesa: the silhouette then keeps the session's size
            with pytest.raises(ValueError, match="another size"):
                r.render(vp, size=SIZE * 4)
            return
        before = r.render(vp)
        big = r.render(vp, size=SIZE * 4)
        after = r.render(vp)
        native = big_r.render(vp)
    assert big.alpha.shape == (SIZE * 4, SIZE * 4) and big.rgb.shape == (SIZE * 4, SIZE * 4, 3)
    # Exactly the frame a renderer of that size draws, MSAA samples included ...
    assert np.array_equal(big.alpha, native.alpha) and np.array_equal(big.rgb, native.rgb)
    # ... the same picture as at the renderer's own size, at 4x the resolution ...
    small = big.alpha.reshape(SIZE, 4, SIZE, 4).mean(axis=(1, 3)) > 0.5
    assert (small != (before.alpha > 0.5)).sum() < 0.05 * before.alpha.sum()
    # ... and the next frame is the renderer's own again, pixel for pixel.
    assert np.array_equal(after.rgb, before.rgb) and np.array_equal(after.depth, before.depth)


def test_a_wider_lens_keeps_projection_and_backprojection_consistent(
    registry: TemplateRegistry,
) -> None:
    """A photo renderer with a phone-like 55° lens: project() and backproject() given the
    same field of view agree with its pixels, and distance_for_fov keeps the object's size."""
    template = registry.for_category("chair")
    vertices = merged_mesh(template.load_scene()).vertices
    wide = TemplateRenderer(template, SIZE, yfov_deg=55.0)
    narrow = TemplateRenderer(template, SIZE)
    try:
        vp = Viewpoint(33.0, 21.0, 7.0, 3.0)
        close = Viewpoint(33.0, 21.0, 7.0, distance_for_fov(3.0, 55.0))
        assert close.distance < 2.0
        res = wide.render(close)
        ys, xs = np.nonzero(res.alpha)
        uv = project(vertices, close, SIZE, 55.0)
        np.testing.assert_allclose(
            [xs.min(), xs.max() + 1, ys.min(), ys.max() + 1],
            [uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()],
            atol=1.5,
        )
        # Projected with the templates' lens instead, the box would be off by far more.
        uv30 = project(vertices, close, SIZE)
        assert abs((uv30[:, 0].max() - uv30[:, 0].min()) - (xs.max() + 1 - xs.min())) > 10
        points, mask = backproject(res.depth, close, 55.0)
        np.testing.assert_allclose(
            project(points, close, SIZE, 55.0), np.stack(np.nonzero(mask)[::-1], 1) + 0.5,
            atol=1e-6,
        )  # fmt: skip
        lo, hi = template.load_scene().bounds
        assert np.all(points >= lo - 0.01) and np.all(points <= hi + 0.01)
        # Same apparent size as the narrow lens from farther away (within perspective).
        area_wide, area_narrow = res.alpha.sum(), narrow.render(vp).alpha.sum()
        assert 0.8 < area_wide / area_narrow < 1.25
    finally:
        wide.close()
        narrow.close()


def test_a_probe_that_runs_out_of_time_says_so_and_not_that_a_library_is_missing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A busy machine's slow probe gets a hint to wait longer; a broken platform gets the packages."""
    from ispa_pose import rendering

    monkeypatch.setattr(rendering, "_PLATFORM", None)  # probe again, restored afterwards
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    monkeypatch.setenv(rendering.PROBE_TIMEOUT_ENV, "0.001")  # no interpreter starts that fast
    with pytest.raises(rendering.RendererUnavailable) as slow:
        rendering.select_platform()
    assert "did not finish within 0.001 s" in str(slow.value)
    assert rendering.PROBE_TIMEOUT_ENV in str(slow.value) and "Install" not in str(slow.value)
    assert rendering._PLATFORM is None  # nothing chosen: the next call probes again

    monkeypatch.setenv(rendering.PROBE_TIMEOUT_ENV, "120")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "no-such-platform")
    with pytest.raises(rendering.RendererUnavailable) as broken:
        rendering.select_platform()
    assert "Install libegl1" in str(broken.value)

    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    assert rendering.select_platform() == "egl"


@pytest.mark.parametrize("raw", ["0", "-5", "soon", "nan", "inf"])
def test_a_probe_timeout_that_is_not_a_positive_number_is_refused(
    raw: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ispa_pose import rendering

    monkeypatch.setenv(rendering.PROBE_TIMEOUT_ENV, raw)
    with pytest.raises(ValueError, match=rendering.PROBE_TIMEOUT_ENV):
        rendering.probe_timeout_s()
    monkeypatch.delenv(rendering.PROBE_TIMEOUT_ENV)
    assert rendering.probe_timeout_s() == rendering.DEFAULT_PROBE_TIMEOUT_S
