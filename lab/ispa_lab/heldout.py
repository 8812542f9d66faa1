"""Held-out test photos for benchmarks: synthetic renders of meshes never trained on.

The photos are drawn exactly as ``ispa-eval`` draws them (:mod:`ispa_lab.evaluate`):
a test-split mesh of the dataset index, a PASCAL3D+-like viewpoint, random light and
colours, composited over a background photo, with a jittered object box. The box is
clipped to the image so that the server accepts it.

Example
-------
>>> photos = heldout_photos(Path("data/sweethome3d/index.json"),
...                         [Path("/usr/share/backgrounds/mate/nature")], count=8, seed=7)
>>> photos[0].category, photos[0].truth
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from ispa_lab.evaluate import PHOTO_DISTANCE, PHOTO_SIZE, randomize_untextured
from ispa_pose.geometry import Viewpoint
from ispa_pose.meshes import to_scene
from ispa_pose.parts import CATEGORIES
from ispa_pose.preprocess import Box
from ispa_pose.rendering import TemplateRenderer
from ispa_train.importer import read_index
from ispa_train.synthesis import load_backgrounds, sample_viewpoint, synthesize


@dataclass(frozen=True)
class HeldOutPhoto:
    """One synthetic photo of a held-out mesh.

    Attributes
    ----------
    instance, category : str
        Dataset id of the mesh and its category.
    rgb : (H, W, 3) uint8
        The photo.
    box : Box
        Object box in the photo's pixels (inside the image).
    truth : Viewpoint
        The viewpoint it was rendered at.
    png : bytes
        The photo encoded as PNG (what a client would send).
    """

    instance: str
    category: str
    rgb: np.ndarray
    box: Box
    truth: Viewpoint
    png: bytes

    @property
    def box_tuple(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) pixels."""
        b = self.box
        return (b.x0, b.y0, b.x1, b.y1)


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 → PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG")
    return buf.getvalue()


def split_meshes(index: Path, categories: Sequence[str]) -> dict[str, list[tuple[str, Path]]]:
    """Test-split mesh ids and paths of an ``index.json``, by category."""
    out: dict[str, list[tuple[str, Path]]] = {c: [] for c in categories}
    for e in read_index(index):
        if e.split == "test" and e.category in out:
            out[e.category].append((e.id, index.parent / e.path))
    return {c: v for c, v in out.items() if v}


def heldout_photos(
    index: Path,
    backgrounds: Sequence[Path],
    count: int,
    seed: int = 7,
    categories: Sequence[str] = CATEGORIES,
) -> list[HeldOutPhoto]:
    """``count`` photos cycling over ``categories`` and, within each, over its test meshes.

    Deterministic for a given seed.
    """
    rng = np.random.default_rng(seed)
    meshes = split_meshes(index, categories)
    if not meshes:
        raise FileNotFoundError(f"no test-split meshes of {list(categories)} in {index}")
    cats = [c for c in categories if c in meshes]
    bgs = load_backgrounds(list(backgrounds))
    scenes: dict[Path, trimesh.Scene] = {}
    out: list[HeldOutPhoto] = []
    renderer: TemplateRenderer | None = None
    try:
        for i in range(count):
            cat = cats[i % len(cats)]
            name, path = meshes[cat][(i // len(cats)) % len(meshes[cat])]
            if path not in scenes:
                scene = to_scene(trimesh.load(str(path), process=False))  # type: ignore[arg-type]
                scenes[path] = randomize_untextured(scene, rng)
            if renderer is None:
                renderer = TemplateRenderer(scenes[path], PHOTO_SIZE)
            else:
                renderer.set_object(scenes[path])
            v = sample_viewpoint(rng)
            truth = Viewpoint(v.azimuth, v.elevation, v.tilt, PHOTO_DISTANCE)
            photo = synthesize(rng, renderer, bgs, truth)
            b = photo.box
            s = float(PHOTO_SIZE)
            box = Box(max(0.0, b.x0), max(0.0, b.y0), min(s, b.x1), min(s, b.y1))
            out.append(HeldOutPhoto(name, cat, photo.full, box, truth, encode_png(photo.full)))
    finally:
        if renderer is not None:
            renderer.close()
    return out
