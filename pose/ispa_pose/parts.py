"""Rule-based part labels and keypoints for canonical furniture meshes.

The Sweet Home 3D models carry no part annotations, so parts are assigned per face
from its centroid in the canonical frame (+z up, front −y, unit diagonal) with simple,
category-specific rules.  The same rules label the templates (for part transfer) and
the held-out instances (as the ground truth the transfer is measured against), so the
measurement compares like with like.
"""

from __future__ import annotations

import numpy as np
import trimesh

PART_NAMES: dict[str, tuple[str, ...]] = {
    "chair": ("back", "seat", "legs", "arms"),
    "sofa": ("back", "seat", "base", "arms"),
    "diningtable": ("top", "legs"),
    "bed": ("headboard", "mattress", "frame"),
}
"""Part names per category; part i (1-based) in label images is ``PART_NAMES[c][i-1]``."""

CATEGORIES: tuple[str, ...] = tuple(PART_NAMES)
"""The object categories (templates, training, evaluation), in their reporting order."""


def seat_height(mesh: trimesh.Trimesh) -> float:
    """z of the largest upward-facing horizontal area in the lower 75% of the mesh."""
    lo, hi = mesh.bounds
    up = mesh.face_normals[:, 2] > 0.8
    z = mesh.triangles_center[:, 2]
    sel = up & (z < lo[2] + 0.75 * (hi[2] - lo[2])) & (z > lo[2] + 0.1 * (hi[2] - lo[2]))
    if not np.any(sel):
        return float(lo[2] + 0.45 * (hi[2] - lo[2]))
    bins = np.linspace(lo[2], hi[2], 41)
    hist, _ = np.histogram(z[sel], bins=bins, weights=mesh.area_faces[sel])
    k = int(np.argmax(hist))
    return float((bins[k] + bins[k + 1]) / 2)


def label_faces(mesh: trimesh.Trimesh, category: str) -> np.ndarray:
    """Part label (1-based index into ``PART_NAMES[category]``) for every face.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Canonical-frame mesh (all geometries concatenated in scene order).
    category : str
        One of ``PART_NAMES``.

    Returns
    -------
    (n_faces,) uint8
    """
    names = PART_NAMES[category]
    c = mesh.triangles_center
    lo, hi = mesh.bounds
    size = np.maximum(hi - lo, 1e-9)
    rel = (c - lo) / size  # 0..1 along x, y (0 = front), z (0 = floor)
    labels = np.zeros(len(c), dtype=np.uint8)

    def idx(name: str) -> int:
        return names.index(name) + 1

    if category in ("chair", "sofa"):
        zs = (seat_height(mesh) - lo[2]) / size[2]
        below = rel[:, 2] < zs - 0.04
        labels[:] = idx("seat")
        labels[below] = idx("legs" if category == "chair" else "base")
        above = rel[:, 2] > zs + 0.04
        back = above & (rel[:, 1] > 0.6)
        side = above & ~back & ((rel[:, 0] < 0.15) | (rel[:, 0] > 0.85))
        labels[back] = idx("back")
        labels[side] = idx("arms")
        # Tall thin parts behind the seat are the back even near the seat plane.
        labels[(rel[:, 1] > 0.8) & (rel[:, 2] > zs)] = idx("back")
    elif category == "diningtable":
        labels[:] = idx("legs")
        labels[rel[:, 2] > 0.85] = idx("top")
    elif category == "bed":
        labels[:] = idx("frame")
        labels[(rel[:, 2] > 0.25) & (rel[:, 1] < 0.85)] = idx("mattress")
        labels[(rel[:, 1] >= 0.85) & (rel[:, 2] > 0.25)] = idx("headboard")
    else:
        raise ValueError(f"no part rules for category {category!r}")
    return labels


def keypoints(mesh: trimesh.Trimesh, category: str) -> dict[str, list[float]]:
    """A few named surface points (the vertex nearest each box-derived anchor).

    Every category has ``front`` (the middle of the front face of the box, snapped to
    the surface) and ``back``; chairs and sofas add seat and back corners, tables the
    top corners, beds the head and foot corners.
    """
    lo, hi = mesh.bounds
    mid = (lo + hi) / 2
    anchors: dict[str, np.ndarray] = {
        "front": np.array([mid[0], lo[1], mid[2]]),
        "back": np.array([mid[0], hi[1], mid[2]]),
        "top": np.array([mid[0], mid[1], hi[2]]),
    }
    if category in ("chair", "sofa"):
        zs = seat_height(mesh)
        for sx, name in ((lo[0], "left"), (hi[0], "right")):
            anchors[f"seat_front_{name}"] = np.array([sx, lo[1], zs])
            anchors[f"back_top_{name}"] = np.array([sx, hi[1], hi[2]])
    elif category == "diningtable":
        for sx, nx in ((lo[0], "left"), (hi[0], "right")):
            for sy, ny in ((lo[1], "front"), (hi[1], "back")):
                anchors[f"top_{ny}_{nx}"] = np.array([sx, sy, hi[2]])
    elif category == "bed":
        for sx, nx in ((lo[0], "left"), (hi[0], "right")):
            anchors[f"head_{nx}"] = np.array([sx, hi[1], hi[2]])
            anchors[f"foot_{nx}"] = np.array([sx, lo[1], mid[2]])
    v = mesh.vertices
    out = {}
    for name, a in anchors.items():
        j = int(np.argmin(np.linalg.norm(v - a, axis=1)))
        out[name] = [round(float(x), 5) for x in v[j]]
    return out
