"""Bringing meshes from the wild into the canonical frame (+z up, front −y, unit diagonal)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import trimesh

from ispa_pose.meshes import (
    axis_vector,
    frame_rotation,
    load_canonical,
    merged_mesh,
    normalize_scene,
    to_scene,
)

SIGNED_AXES = ["+x", "-x", "+y", "-y", "+z", "-z"]
PERPENDICULAR_PAIRS = [
    (u, f) for u, f in itertools.product(SIGNED_AXES, SIGNED_AXES) if u[1] != f[1]
]


def test_axis_vector_parses_signed_axes() -> None:
    np.testing.assert_array_equal(axis_vector("z"), [0, 0, 1])
    np.testing.assert_array_equal(axis_vector("+Y"), [0, 1, 0])
    np.testing.assert_array_equal(axis_vector(" -x "), [-1, 0, 0])
    for bad in ("w", "", "xy", "+-"):
        with pytest.raises(ValueError):
            axis_vector(bad)


@pytest.mark.parametrize(("up", "front"), PERPENDICULAR_PAIRS)
def test_frame_rotation_is_proper_and_maps_up_and_front(up: str, front: str) -> None:
    r = frame_rotation(up, front)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r @ axis_vector(up), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(r @ axis_vector(front), [0, -1, 0], atol=1e-12)


def test_frame_rotation_canonical_is_identity_and_sweet_home_is_known() -> None:
    np.testing.assert_allclose(frame_rotation("z", "-y"), np.eye(3), atol=1e-12)
    # Sweet Home 3D: y up, front +z  →  x stays, y becomes z, z becomes −y.
    r = frame_rotation("y", "+z")
    np.testing.assert_allclose(r @ [1, 0, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(r @ [0, 0, 1], [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize(
    ("up", "front"), [("z", "z"), ("z", "-z"), ("y", "+y"), ("-x", "x"), ("+y", "-y")]
)
def test_frame_rotation_rejects_parallel_axes(up: str, front: str) -> None:
    with pytest.raises(ValueError, match="perpendicular"):
        frame_rotation(up, front)


# --- load_canonical -------------------------------------------------------------------------

# A made-up piece of furniture in a y-up, front +z frame, in centimetres far from the
# origin: a body, a cylinder "leg" and a small marker box on the front, whose winding
# is flipped (inside out), as exported meshes sometimes are.
SCALE = 37.0
OFFSET = np.array([120.0, -45.0, 300.0])
BODY = (2.0, 1.0, 0.6)  # x, y (up), z (front) extents before scaling


def _parts() -> list[trimesh.Trimesh]:
    body = trimesh.creation.box(extents=BODY)
    leg = trimesh.creation.cylinder(radius=0.1, height=0.8, sections=16)
    leg.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    leg.apply_translation((0.8, -0.5, 0.0))  # sticks out below the body along −y (down)
    marker = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    marker.apply_translation((0.0, 0.0, 0.4))  # sticks out of the front face (+z)
    marker.invert()
    out = []
    for p in (body, leg, marker):
        p.apply_scale(SCALE)
        p.apply_translation(OFFSET)
        out.append(p)
    return out


def _write(tmp_path: Path, ext: str) -> tuple[Path, int]:
    parts = _parts()
    path = tmp_path / f"thing.{ext}"
    if ext == "glb":
        data = trimesh.Scene(parts).export(file_type="glb")  # keeps the parts apart
    else:
        data = trimesh.util.concatenate(parts).export(file_type=ext)
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path, sum(len(p.faces) for p in parts)


@pytest.mark.parametrize("ext", ["obj", "ply", "off", "glb"])
def test_load_canonical_gives_unit_diagonal_centred_canonical_output(
    tmp_path: Path, ext: str
) -> None:
    path, n_faces = _write(tmp_path, ext)
    scene = load_canonical(path, up="y", front="+z")
    assert isinstance(scene, trimesh.Scene)
    if ext == "glb":
        assert len(scene.geometry) == 3
    lo, hi = scene.bounds
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-6)
    mesh = merged_mesh(scene)
    assert len(mesh.faces) == n_faces  # nothing dropped, flipped part included
    # Source extents: x = 2, y (up) = 1 + leg overhang 0.4, z (front) = 0.6 + marker 0.2.
    src = np.array([BODY[0], BODY[1] + 0.4, BODY[2] + 0.2])
    expected = np.array([src[0], src[2], src[1]]) / np.linalg.norm(src)  # x, front→−y, up→z
    np.testing.assert_allclose(hi - lo, expected, atol=1e-6)
    # The front marker ends up on −y, the leg at the bottom (−z) on +x.
    centroids = mesh.triangles_center
    front_most = centroids[np.argmin(centroids[:, 1])]
    assert abs(front_most[0]) < 0.1
    low = centroids[centroids[:, 2] < lo[2] + 0.05]
    assert len(low) and np.all(low[:, 0] > 0.2)


def test_load_canonical_keeps_canonical_files_as_they_are_up_to_scale(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(3.0, 2.0, 1.0))
    box.apply_translation((5.0, 5.0, 5.0))
    path = tmp_path / "box.ply"
    path.write_bytes(box.export(file_type="ply"))
    scene = load_canonical(path)  # default frame: z up, front −y
    lo, hi = scene.bounds
    np.testing.assert_allclose(hi - lo, np.array([3.0, 2.0, 1.0]) / np.sqrt(14.0), atol=1e-9)
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-9)


def test_load_canonical_rejects_files_without_triangles(tmp_path: Path) -> None:
    path = tmp_path / "points.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError):
        load_canonical(path)


def test_normalize_scene_rejects_degenerate_boxes() -> None:
    point = trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=[[0, 1, 2]], process=False)
    with pytest.raises(ValueError, match="degenerate"):
        normalize_scene(trimesh.Scene(point))


def test_to_scene_flattens_transforms() -> None:
    box = trimesh.creation.box()
    scene = trimesh.Scene()
    scene.add_geometry(box, transform=trimesh.transformations.translation_matrix((10, 0, 0)))
    flat = to_scene(scene)
    np.testing.assert_allclose(flat.bounds, [[9.5, -0.5, -0.5], [10.5, 0.5, 0.5]])
