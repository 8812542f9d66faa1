"""The template registry: one 3D template mesh per category.

A template store is a folder with ``registry.json`` and one sub-folder per template
holding ``mesh.glb`` (canonical frame: +z up, front −y, box-centred, unit diagonal) and
``parts.npy`` (uint8 part label per face, geometries in file order).  Adding a
template is adding its folder plus one registry entry.  Template ids are checked
against a strict pattern and looked up in the registry, so an id can never name a
path outside the store.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh

from ispa_pose.meshes import to_scene

ID_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")


class UnknownTemplate(LookupError):
    """No template has this id, or no template serves this category."""


@dataclass(frozen=True)
class Template:
    """A template mesh with its annotations.

    Attributes
    ----------
    id : str
        Registry id, e.g. ``"chair-blendswap-cc0"``.
    category : str
        ``chair``, ``sofa``, ``diningtable`` or ``bed``.
    root : Path
        The template's folder.
    part_names : tuple of str
        Part i (1-based) in label images is ``part_names[i-1]``.
    keypoints : dict of str to (3,) float
        Named surface points in the canonical frame.
    symmetry : int
        Rotational symmetry about +z: 1 none, 2 for 180°, 4 for 90°, 0 continuous.
    licence, source : str
        Where the mesh comes from and under which licence.
    """

    id: str
    category: str
    root: Path
    part_names: tuple[str, ...]
    keypoints: dict[str, tuple[float, float, float]]
    symmetry: int
    licence: str
    source: str
    frame: str = "+z up, front -y, box-centred, unit bounding-box diagonal"

    @property
    def mesh_path(self) -> Path:
        """Path of ``mesh.glb``."""
        return self.root / "mesh.glb"

    def load_scene(self) -> trimesh.Scene:
        """The template's geometries (materials kept), in the canonical frame."""
        return to_scene(trimesh.load(str(self.mesh_path), process=False))

    def face_parts(self) -> np.ndarray:
        """(n_faces,) uint8 part labels, geometries in file order."""
        return np.load(self.root / "parts.npy")


@dataclass(frozen=True)
class TemplateRegistry:
    """All templates of a store, by id and by category."""

    root: Path
    templates: tuple[Template, ...]

    @classmethod
    def load(cls, root: str | Path) -> TemplateRegistry:
        """Read ``registry.json`` from a template store."""
        root = Path(root)
        doc = json.loads((root / "registry.json").read_text())
        out = []
        for e in doc["templates"]:
            if not ID_PATTERN.fullmatch(e["id"]):
                raise ValueError(f"bad template id in registry: {e['id']!r}")
            folder = (root / e["id"]).resolve()
            if root.resolve() not in folder.parents:
                raise ValueError(f"template {e['id']!r} lies outside the store")
            out.append(
                Template(
                    id=e["id"],
                    category=e["category"],
                    root=folder,
                    part_names=tuple(e["part_names"]),
                    keypoints={k: tuple(v) for k, v in e["keypoints"].items()},
                    symmetry=int(e["symmetry"]),
                    licence=e["licence"],
                    source=e["source"],
                )
            )
        return cls(root=root, templates=tuple(out))

    @cached_property
    def _by_id(self) -> dict[str, Template]:
        return {t.id: t for t in self.templates}

    def get(self, template_id: str) -> Template:
        """The template with this id; :class:`UnknownTemplate` otherwise."""
        if not isinstance(template_id, str) or not ID_PATTERN.fullmatch(template_id):
            raise UnknownTemplate(f"no template with id {str(template_id)[:80]!r}")
        try:
            return self._by_id[template_id]
        except KeyError:
            raise UnknownTemplate(f"no template with id {template_id!r}") from None

    def for_category(self, category: str) -> Template:
        """The (first) template of a category; :class:`UnknownTemplate` otherwise."""
        for t in self.templates:
            if t.category == category:
                return t
        raise UnknownTemplate(f"no template for category {str(category)[:80]!r}")

    @property
    def categories(self) -> tuple[str, ...]:
        """Categories served, in registry order."""
        return tuple(dict.fromkeys(t.category for t in self.templates))
