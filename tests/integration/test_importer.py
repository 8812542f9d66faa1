"""The mesh importers: Debian's Sweet Home 3D furniture and any folder of meshes.

The Sweet Home 3D datasets are imported once per session into ``data/sweethome3d`` and
``data/sweethome3d-nonfree`` (the Makefile's locations, with their ``data/cache``), or
reused when a previous run left their ``index.json`` there.  A fresh import downloads
the ``sweethome3d-furniture`` Debian package with ``apt-get download`` (~120 MB) and
``sweethome3d-furniture-nonfree`` (~39 MB; through a private apt configuration where
the machine's sources lack Debian's non-free area, as CI's do).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh

from ispa_pose.meshes import merged_mesh, to_scene
from ispa_train.importer import (
    LIBRARIES,
    IndexEntry,
    import_folder,
    import_sweethome3d,
    load_split,
    parse_catalog,
    read_index,
)

REPO = Path(__file__).resolve().parents[2]
MIN_COUNTS = {
    "chair": {"train": 20, "test": 5},
    "sofa": {"train": 20, "test": 5},
    "diningtable": {"train": 20, "test": 5},
    "bed": {"train": 8, "test": 4},
}


FOLDERS = {"free": "sweethome3d", "nonfree": "sweethome3d-nonfree"}


def _imported(library: str) -> tuple[Path, list[IndexEntry]]:
    out = REPO / "data" / FOLDERS[library]
    if not (out / "index.json").is_file():
        import_sweethome3d(out, REPO / "data" / "cache", LIBRARIES[library])
    return out, read_index(out / "index.json")


@pytest.fixture(scope="session")
def sweethome3d() -> tuple[Path, list[IndexEntry]]:
    """The imported free dataset: (folder, index entries)."""
    return _imported("free")


@pytest.fixture(scope="session")
def nonfree() -> tuple[Path, list[IndexEntry]]:
    """The imported non-free dataset: (folder, index entries)."""
    return _imported("nonfree")


@pytest.fixture(scope="session", params=sorted(FOLDERS))
def library(request: pytest.FixtureRequest) -> tuple[Path, list[IndexEntry]]:
    """Each imported dataset in turn."""
    return _imported(request.param)


@pytest.fixture(scope="session")
def scenes(library: tuple[Path, list[IndexEntry]]) -> dict[str, trimesh.Scene]:
    """Every mesh of ``library``, loaded, by index id."""
    root, entries = library
    return {e.id: to_scene(trimesh.load(str(root / e.path), process=False)) for e in entries}


def test_index_has_enough_instances_per_category_and_split(
    sweethome3d: tuple[Path, list[IndexEntry]],
) -> None:
    _, entries = sweethome3d
    counts = Counter((e.category, e.split) for e in entries)
    for category, need in MIN_COUNTS.items():
        for split, n in need.items():
            assert counts[category, split] >= n, (category, split, counts[category, split])
        assert counts[category, "template"] == 1, category
    assert {e.category for e in entries} == set(MIN_COUNTS)
    assert {e.split for e in entries} == {"template", "train", "test"}


def test_no_instance_is_in_two_splits(sweethome3d: tuple[Path, list[IndexEntry]]) -> None:
    _, entries = sweethome3d
    ids = [e.id for e in entries]
    assert len(ids) == len(set(ids))
    paths = [e.path for e in entries]
    assert len(paths) == len(set(paths))
    by_split: dict[str, set[str]] = {}
    for e in entries:
        by_split.setdefault(e.split, set()).add(e.id)
    splits = list(by_split.values())
    for i, a in enumerate(splits):
        for b in splits[i + 1 :]:
            assert not a & b


def test_index_follows_the_committed_split(sweethome3d: tuple[Path, list[IndexEntry]]) -> None:
    _, entries = sweethome3d
    split = load_split()
    assert {e.id for e in entries} == set(split)
    for e in entries:
        assert (e.category, e.split) == (split[e.id]["category"], split[e.id]["split"]), e.id
        assert e.licence and e.licence != "see debian/copyright", e.id
        assert e.source.startswith("Debian sweethome3d-furniture"), e.id


def test_shipped_templates_come_from_the_template_split(
    sweethome3d: tuple[Path, list[IndexEntry]],
) -> None:
    _, entries = sweethome3d
    registry = json.loads((REPO / "templates" / "registry.json").read_text())
    template_sources = {(e.category, e.source) for e in entries if e.split == "template"}
    for t in registry["templates"]:
        assert (t["category"], t["source"]) in template_sources, t["id"]


def test_every_mesh_is_canonical(
    library: tuple[Path, list[IndexEntry]], scenes: dict[str, trimesh.Scene]
) -> None:
    root, entries = library
    bad = {}
    for e in entries:
        assert (root / e.path).is_file(), e.path
        lo, hi = scenes[e.id].bounds
        diag = float(np.linalg.norm(hi - lo))
        centre = (lo + hi) / 2
        if abs(diag - 1.0) > 1e-3 or np.abs(centre).max() > 1e-3 or not hi[2] - lo[2] > 0.01:
            bad[e.id] = (round(diag, 5), np.round(centre, 5).tolist(), round(hi[2] - lo[2], 4))
    assert not bad, bad


def test_backs_of_seats_and_beds_face_plus_y(
    library: tuple[Path, list[IndexEntry]], scenes: dict[str, trimesh.Scene]
) -> None:
    # The tall part of a chair, sofa or bed (backrest, headboard) is behind it: the upper
    # 30% of the surface must not sit towards −y, where the front is.  A wrong front axis
    # on import would put it there.
    _, entries = library
    back_y = {}
    for e in entries:
        if e.category not in ("chair", "sofa", "bed"):
            continue
        mesh = merged_mesh(scenes[e.id])
        lo, hi = mesh.bounds
        c, area = mesh.triangles_center, mesh.area_faces
        upper = c[:, 2] > lo[2] + 0.7 * (hi[2] - lo[2])
        back_y[e.id] = float(np.average(c[upper, 1], weights=area[upper]))
    assert min(back_y.values()) > -0.02, {k: v for k, v in back_y.items() if v <= -0.02}
    assert np.mean([v > 0.02 for v in back_y.values()]) > 0.8


def test_textured_materials_are_not_multiplied_to_black(
    library: tuple[Path, list[IndexEntry]], scenes: dict[str, trimesh.Scene]
) -> None:
    # Blender's MTL export writes "Kd 0 0 0" next to "map_Kd"; Sweet Home 3D shows the
    # texture, but a glTF baseColorFactor of 0 multiplies it to black.
    _, entries = library
    black = []
    for e in entries:
        for name, g in scenes[e.id].geometry.items():
            mat = getattr(g.visual, "material", None)
            factor = getattr(mat, "baseColorFactor", None)
            textured = getattr(mat, "baseColorTexture", None) is not None
            if textured and factor is not None and np.max(factor[:3]) == 0:
                black.append(f"{e.id} ({e.split}): {name}, {len(g.faces)} faces")
    assert not black, black


def test_nonfree_index_follows_its_split_with_held_out_shapes_of_every_category(
    nonfree: tuple[Path, list[IndexEntry]],
) -> None:
    _, entries = nonfree
    split = load_split(LIBRARIES["nonfree"])
    assert {e.id for e in entries} == set(split)
    shapes: Counter[tuple[str, str]] = Counter()
    for e in entries:
        assert (e.category, e.split) == (split[e.id]["category"], split[e.id]["split"]), e.id
        assert e.licence.startswith("Free-Art-1.3"), e.id
        assert e.source.startswith("Debian sweethome3d-furniture-nonfree: "), e.id
        if "shape" not in split[e.id]:
            shapes[e.category, e.split] += 1
    assert {e.split for e in entries} == {"train", "test"}  # templates stay the free package's
    for category in MIN_COUNTS:
        assert shapes[category, "train"] >= 4 and shapes[category, "test"] >= 3, (category, shapes)


def _geometry_key(scene: trimesh.Scene) -> tuple[int, tuple[float, ...]]:
    mesh = merged_mesh(scene)
    return len(mesh.faces), tuple(np.round(mesh.extents, 3))


def test_nonfree_colour_variants_are_their_shapes_and_no_shape_is_on_both_sides(
    nonfree: tuple[Path, list[IndexEntry]],
) -> None:
    # A colour variant ("shape" in the split) repeats another entry's geometry and must be
    # in its split; a variant the split does not name would leak a held-out shape.
    root, entries = nonfree
    split = load_split(LIBRARIES["nonfree"])
    by_id = {e.id: e for e in entries}
    geometry = {
        e.id: _geometry_key(to_scene(trimesh.load(str(root / e.path), process=False)))
        for e in entries
    }
    for key, info in split.items():
        if "shape" in info:
            assert info["shape"] in split, key
            assert by_id[key].split == by_id[info["shape"]].split, key
    for key in split:
        if "shape" in split[key] and split[key]["category"] == by_id[split[key]["shape"]].category:
            assert geometry[key][0] == geometry[split[key]["shape"]][0], key
    train = {geometry[e.id] for e in entries if e.split == "train"}
    leaked = [e.id for e in entries if e.split == "test" and geometry[e.id] in train]
    assert not leaked, leaked


def test_parse_catalog_reads_entries_and_skips_non_obj_models() -> None:
    text = "\n".join(
        [
            "# comment",
            "id#1=x",
            "name#1=Chair",
            "model#1=/a/chair.obj",
            "width#1=45",
            "depth#1=50",
            "height#1=90",
            "modelRotation#1=1 0 0 0 0 1 0 -1 0",
            "name#2=Lamp",
            "model#2=/a/lamp.3ds",
            "name#3=Stool",
            "model#3=/a/stool.OBJ",
        ]
    )
    entries = parse_catalog("Cat", text)
    assert [e.name for e in entries] == ["Chair", "Stool"]
    chair = entries[0]
    assert (chair.model, chair.key) == ("a/chair.obj", "Cat/chair")
    assert (chair.width, chair.depth, chair.height) == (45.0, 50.0, 90.0)
    assert chair.model_rotation == (1, 0, 0, 0, 0, 1, 0, -1, 0)
    assert entries[1].model_rotation is None
    assert entries[1].width == 0.0


# --- import_folder -------------------------------------------------------------------------


def _y_up_front_z_mesh(width: float, height: float, depth: float) -> trimesh.Trimesh:
    """A body with a marker box on its front (+z) and a leg below it (−y), in centimetres."""
    body = trimesh.creation.box(extents=(width, height, depth))
    marker = trimesh.creation.box(extents=(0.1 * width, 0.1 * height, 0.2 * depth))
    marker.apply_translation((0.0, 0.0, 0.6 * depth))
    leg = trimesh.creation.box(extents=(0.1 * width, 0.5 * height, 0.1 * depth))
    leg.apply_translation((0.4 * width, -0.75 * height, 0.0))
    mesh = trimesh.util.concatenate([body, marker, leg])
    mesh.apply_translation((250.0, 80.0, -40.0))
    return mesh


def test_import_folder_converts_y_up_front_z_meshes(tmp_path: Path) -> None:
    src = tmp_path / "src"
    (src / "sub").mkdir(parents=True)
    a = _y_up_front_z_mesh(40.0, 90.0, 50.0)
    b = _y_up_front_z_mesh(120.0, 30.0, 60.0)
    (src / "tall.obj").write_text(a.export(file_type="obj"))
    (src / "sub" / "wide.ply").write_bytes(b.export(file_type="ply"))
    out = tmp_path / "out"
    entries = import_folder(src, out, "chair", up="y", front="+z")
    assert sorted(e.id for e in entries) == ["sub__wide.ply", "tall.obj"]
    assert read_index(out / "index.json") == entries
    for e, mesh in zip(sorted(entries, key=lambda e: e.id), (b, a), strict=True):
        assert (e.category, e.split, e.licence) == ("chair", "test", "user supplied")
        loaded = merged_mesh(to_scene(trimesh.load(str(out / e.path), process=False)))
        lo, hi = loaded.bounds
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-5)
        # Source (x, y up, z front) extents become (x, z→depth along y, y→height along z).
        ext = mesh.extents
        np.testing.assert_allclose(
            hi - lo, np.array([ext[0], ext[2], ext[1]]) / np.linalg.norm(ext), atol=1e-5
        )
        c = loaded.triangles_center
        assert abs(c[np.argmin(c[:, 1]), 0]) < 0.05  # the front marker is the −y extreme
        bottom = c[c[:, 2] < lo[2] + 1e-3]
        assert len(bottom) and np.all(bottom[:, 0] > 0)  # the leg is on the floor, at +x


def test_import_folder_keeps_meshes_with_the_same_name_apart(tmp_path: Path) -> None:
    # rglob finds both; writing both to meshes/chair.glb would lose one of them.
    src = tmp_path / "src"
    for i, sub in enumerate(("a", "b")):
        (src / sub).mkdir(parents=True)
        mesh = trimesh.creation.box(extents=(1.0 + i, 1.0, 1.0))
        (src / sub / "chair.obj").write_text(mesh.export(file_type="obj"))
    entries = import_folder(src, tmp_path / "out", "chair", up="z", front="-y")
    assert len(entries) == 2
    assert len({e.id for e in entries}) == 2
    assert len({e.path for e in entries}) == 2
