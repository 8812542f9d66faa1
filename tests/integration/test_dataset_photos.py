"""Training photos through ``ispa_train.dataset.build_photos`` with real rendering and
the real (ImageNet) trunk, on the committed chair template as the one training instance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import TEMPLATES
from scipy.spatial import cKDTree

pytest.importorskip("torch")

from ispa_pose.meshes import merged_mesh  # noqa: E402
from ispa_pose.rendering import RendererUnavailable, TemplateRenderer  # noqa: E402
from ispa_pose.templates import TemplateRegistry  # noqa: E402
from ispa_train import dataset as D  # noqa: E402


@pytest.fixture(scope="module")
def index(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("index")
    (root / "chair.glb").write_bytes((TEMPLATES / "chair-chair" / "mesh.glb").read_bytes())
    entry = {"id": "test/chair", "category": "chair", "split": "train", "path": "chair.glb",
             "source": "the committed template", "licence": "CC0-1.0"}  # fmt: skip
    (root / "index.json").write_text(json.dumps({"entries": [entry]}))
    return root / "index.json"


def test_photo_fov_draws_a_lens_per_photo_and_keeps_the_object_framed(index: Path) -> None:
    template = TemplateRegistry.load(TEMPLATES).for_category("chair")
    try:
        TemplateRenderer(template, 32).close()
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    trunk = D.TrunkRunner()
    base = D.CacheConfig(category="chair", photos=8, seed=3, batch=4, shape_variants=1)
    wide = D.CacheConfig(**{**base.__dict__, "photo_fov": (45.0, 60.0)})
    narrow_photos = D.build_photos(base, [index], template, trunk)
    wide_photos = D.build_photos(wide, [index], template, trunk)
    assert np.all(narrow_photos["photo_yfov"] == 30.0)
    fov = wide_photos["photo_yfov"]
    assert fov.shape == (8,) and np.all((fov >= 45.0) & (fov <= 60.0)) and np.ptp(fov) > 1.0
    # Closer through a wider lens, the object fills the crop about as much.
    cover_n = narrow_photos["photo_mask"].astype(np.float32).mean()
    cover_w = wide_photos["photo_mask"].astype(np.float32).mean()
    assert 0.6 < cover_w / cover_n < 1.6
    # Object coordinates back-projected with each photo's own lens lie on the object's
    # surface (with the templates' 30° lens they would not).
    nocs = wide_photos["photo_nocs"].astype(np.float32).transpose(0, 2, 3, 1)
    on = wide_photos["photo_mask"][:, 0].astype(bool)
    assert on.sum() > 50
    surface, _ = trimesh.sample.sample_surface(merged_mesh(template.load_scene()), 100_000, seed=0)
    dist, _ = cKDTree(surface).query(nocs[on])
    assert np.median(dist) < 0.005, np.median(dist)
