"""Build the committed template store from the imported Sweet Home 3D templates.

``python -m ispa_train.make_templates --index data/sweethome3d/index.json --out templates``
copies each category's template mesh (the split's ``template`` entries, all CC0),
labels its faces with :mod:`ispa_pose.parts`, picks keypoints, and writes
``registry.json``.  Run once; the output is committed.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import trimesh

from ispa_pose.meshes import merged_mesh, to_scene
from ispa_pose.parts import PART_NAMES, keypoints, label_faces
from ispa_train.importer import read_index

SYMMETRY = {"chair": 1, "sofa": 1, "diningtable": 2, "bed": 1}
"""Rotational symmetry about +z of each shipped template (the table is rectangular)."""


def main(argv: list[str] | None = None) -> None:
    """Entry point."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    ap.add_argument("--out", type=Path, default=Path("templates"))
    args = ap.parse_args(argv)
    entries = [e for e in read_index(args.index) if e.split == "template"]
    registry = []
    for e in sorted(entries, key=lambda e: list(PART_NAMES).index(e.category)):
        tid = f"{e.category}-{e.id.split('/')[1].lower()}"
        folder = args.out / tid
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.index.parent / e.path, folder / "mesh.glb")
        mesh = merged_mesh(to_scene(trimesh.load(str(folder / "mesh.glb"), process=False)))
        np.save(folder / "parts.npy", label_faces(mesh, e.category))
        registry.append(
            {
                "id": tid,
                "category": e.category,
                "part_names": list(PART_NAMES[e.category]),
                "keypoints": keypoints(mesh, e.category),
                "symmetry": SYMMETRY[e.category],
                "licence": e.licence,
                "source": e.source,
            }
        )
    doc = {
        "frame": "+z up, object front facing -y, box-centred, unit bounding-box diagonal",
        "templates": registry,
    }
    (args.out / "registry.json").write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
