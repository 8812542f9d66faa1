"""The committed template store: registry, ids, meshes, parts and keypoints."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ispa_pose.meshes import merged_mesh
from ispa_pose.parts import CATEGORIES, PART_NAMES
from ispa_pose.templates import Template, TemplateRegistry, UnknownTemplate

TEMPLATES = Path(__file__).resolve().parents[2] / "templates"
SYMMETRY = {"chair": 1, "sofa": 1, "diningtable": 2, "bed": 1}
"""The shipped templates: only the rectangular table looks the same after a half turn."""


@pytest.fixture(scope="module")
def registry() -> TemplateRegistry:
    return TemplateRegistry.load(TEMPLATES)


@pytest.fixture(scope="module", params=CATEGORIES)
def template(request: pytest.FixtureRequest, registry: TemplateRegistry) -> Template:
    return registry.for_category(request.param)


def test_registry_serves_the_four_categories(registry: TemplateRegistry) -> None:
    assert set(registry.categories) == set(CATEGORIES)
    assert len(registry.templates) == len(CATEGORIES)
    assert len({t.id for t in registry.templates}) == len(registry.templates)


def test_ids_resolve_to_their_template(registry: TemplateRegistry) -> None:
    for t in registry.templates:
        assert registry.get(t.id) is t
        assert registry.for_category(t.category).id == t.id
        assert t.root == (TEMPLATES / t.id).resolve()
        assert t.mesh_path.is_file()


@pytest.mark.parametrize(
    "bad",
    [
        "../x",
        "/etc/passwd",
        "a/b",
        "..",
        "",
        "chair-chair/../sofa-sofa2",
        "CHAIR-CHAIR",
        "chair-chair ",
        "no-such-template",
        "x" * 200,
        "chair\x00",
        "chair-chair\n",
    ],
)
def test_unknown_and_path_like_ids_raise_unknown_template(
    registry: TemplateRegistry, bad: str
) -> None:
    with pytest.raises(UnknownTemplate):
        registry.get(bad)


def test_unknown_template_is_a_lookup_error(registry: TemplateRegistry) -> None:
    with pytest.raises(LookupError):
        registry.get("nope")
    with pytest.raises(UnknownTemplate):
        registry.for_category("aeroplane")


def test_non_string_id_raises_unknown_template(registry: TemplateRegistry) -> None:
    # get() checks isinstance(template_id, str) itself, so a non-string must end in
    # UnknownTemplate too, not in a TypeError from building the message.
    with pytest.raises(UnknownTemplate):
        registry.get(None)  # type: ignore[arg-type]


def test_registry_rejects_ids_that_escape_the_store(tmp_path: Path) -> None:
    doc = json.loads((TEMPLATES / "registry.json").read_text())
    doc["templates"] = doc["templates"][:1]
    doc["templates"][0]["id"] = "../outside"
    (tmp_path / "registry.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="bad template id"):
        TemplateRegistry.load(tmp_path)


def test_adding_a_template_is_a_folder_plus_an_entry(tmp_path: Path) -> None:
    doc = json.loads((TEMPLATES / "registry.json").read_text())
    src = doc["templates"][0]
    shutil.copytree(TEMPLATES / src["id"], tmp_path / "chair-copy")
    doc["templates"] = [src, {**src, "id": "chair-copy"}]
    shutil.copytree(TEMPLATES / src["id"], tmp_path / src["id"])
    (tmp_path / "registry.json").write_text(json.dumps(doc))
    reg = TemplateRegistry.load(tmp_path)
    assert reg.get("chair-copy").category == "chair"
    assert reg.for_category("chair").id == src["id"]  # the first one wins
    assert reg.categories == ("chair",)


def test_part_labels_cover_every_face(template: Template) -> None:
    parts = template.face_parts()
    mesh = merged_mesh(template.load_scene())
    assert parts.dtype == np.uint8
    assert parts.shape == (len(mesh.faces),)
    assert template.part_names == PART_NAMES[template.category]
    assert parts.min() >= 1
    assert parts.max() <= len(template.part_names)
    # Every named part labels some faces.
    np.testing.assert_array_equal(np.unique(parts), np.arange(1, len(template.part_names) + 1))


def test_template_is_in_the_canonical_frame(template: Template) -> None:
    scene = template.load_scene()
    lo, hi = scene.bounds
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-5)
    assert np.all(hi - lo > 0.05)  # a real 3D object, not a flat card
    assert "+z up" in template.frame and "front -y" in template.frame


def test_symmetry(template: Template) -> None:
    assert template.symmetry in (0, 1, 2, 4)
    assert template.symmetry == SYMMETRY[template.category]


def test_keypoints_lie_on_the_mesh_and_front_faces_minus_y(template: Template) -> None:
    kp = template.keypoints
    assert {"front", "back", "top"} <= set(kp)
    front, back, top = (np.array(kp[k]) for k in ("front", "back", "top"))
    assert front[1] < 0.0
    assert back[1] > front[1]
    assert top[2] > front[2]
    mesh = merged_mesh(template.load_scene())
    lo, hi = mesh.bounds
    for name, p in kp.items():
        p = np.asarray(p)
        assert p.shape == (3,), name
        assert np.all(p >= lo - 1e-4) and np.all(p <= hi + 1e-4), name
        # Keypoints are snapped to vertices (rounded to 5 decimals).
        assert np.min(np.linalg.norm(mesh.vertices - p, axis=1)) < 1e-4, name


def test_licence_and_source_are_recorded(template: Template) -> None:
    assert template.licence
    assert template.source
