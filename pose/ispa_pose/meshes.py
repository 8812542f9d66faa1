"""Loading meshes from the wild into the canonical object frame.

The canonical frame is +z up with the object's front facing −y, centred on the
bounding-box centre and scaled so that the bounding-box diagonal is 1.  Meshes come in
any format trimesh reads (OBJ, PLY, GLB, OFF, ...), any scale, any origin, with several
parts; :func:`load_canonical` flattens them into one :class:`trimesh.Scene` of
geometries that keep their materials.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

AXES = {"x": 0, "y": 1, "z": 2}


def axis_vector(spec: str) -> np.ndarray:
    """Parse an axis like ``"z"``, ``"+y"`` or ``"-x"`` into a (3,) unit vector."""
    s = spec.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in AXES:
        raise ValueError(f"axis must be one of x, y, z with an optional sign, got {spec!r}")
    v = np.zeros(3)
    v[AXES[name]] = sign
    return v


def frame_rotation(up: str, front: str) -> np.ndarray:
    """Rotation taking a mesh whose up/front axes are given into the canonical frame.

    Parameters
    ----------
    up, front : str
        Axes of the source frame, e.g. ``up="y", front="+z"`` for Sweet Home 3D.

    Returns
    -------
    (3, 3) float64
        Proper rotation R with ``R @ up = +z`` and ``R @ front = −y``.
    """
    u, f = axis_vector(up), axis_vector(front)
    if abs(float(u @ f)) > 1e-9:
        raise ValueError(f"up {up!r} and front {front!r} must be perpendicular")
    # Rows of R are the source-frame vectors that become canonical x, y, z.
    back = -f  # becomes +y
    right = np.cross(back, u)  # x = y × z
    return np.stack([right, back, u])


def to_scene(loaded: object) -> trimesh.Scene:
    """Flatten whatever ``trimesh.load`` returned into a scene with transforms applied."""
    if isinstance(loaded, trimesh.Trimesh):
        return trimesh.Scene(loaded)
    if isinstance(loaded, trimesh.Scene):
        dumped = loaded.dump(concatenate=False) if loaded.graph.nodes_geometry else []
        meshes = [g for g in dumped if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not meshes:
            raise ValueError("mesh file holds no triangles")
        return trimesh.Scene(meshes)
    raise ValueError(f"unsupported geometry type {type(loaded).__name__}")


def normalize_scene(scene: trimesh.Scene, rotation: np.ndarray | None = None) -> trimesh.Scene:
    """Rotate into the canonical frame, centre on the box centre, scale the diagonal to 1."""
    t = np.eye(4)
    if rotation is not None:
        t[:3, :3] = rotation
    for g in scene.geometry.values():
        g.apply_transform(t)
    lo, hi = scene.bounds
    diag = float(np.linalg.norm(hi - lo))
    if not np.isfinite(diag) or diag <= 0:
        raise ValueError("mesh has an empty or degenerate bounding box")
    s = np.eye(4)
    s[:3, :3] *= 1.0 / diag
    s[:3, 3] = -(lo + hi) / 2.0 / diag
    for g in scene.geometry.values():
        g.apply_transform(s)
    return scene


def load_canonical(path: str | Path, up: str = "z", front: str = "-y") -> trimesh.Scene:
    """Load a mesh file and bring it into the canonical frame.

    Parameters
    ----------
    path : str or Path
        OBJ, PLY, GLB/GLTF, OFF, STL, ... file.
    up, front : str
        The file's up and front axes (canonical files: ``"z"``, ``"-y"``).

    Returns
    -------
    trimesh.Scene
        Geometries in the canonical frame, box-centred, unit bounding-box diagonal.
    """
    loaded = trimesh.load(str(path), process=False)
    return normalize_scene(to_scene(loaded), frame_rotation(up, front))


def merged_mesh(scene: trimesh.Scene) -> trimesh.Trimesh:
    """All geometries of a scene as one mesh (materials dropped)."""
    parts = [trimesh.Trimesh(g.vertices, g.faces, process=False) for g in scene.geometry.values()]
    merged = trimesh.util.concatenate(parts)
    assert isinstance(merged, trimesh.Trimesh)
    return merged
