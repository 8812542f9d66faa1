"""A picture of every mesh of a dataset index, each seen from its front-right.

Each tile renders one mesh at azimuth 30°, elevation 20° (the camera sits in front of
the object and to its right, so a wrong front axis shows at a glance) and names its
category, split and id. The model card's picture of the non-free catalogs' shapes is
made with::

    python tools/index_montage.py data/sweethome3d-nonfree/index.json docs/nonfree-shapes.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import trimesh
from PIL import Image, ImageDraw

from ispa_pose.geometry import Viewpoint
from ispa_pose.meshes import to_scene
from ispa_pose.rendering import TemplateRenderer

TILE = 160


def tiles(index: Path, split: str | None) -> list[Image.Image]:
    """One labelled render per index entry (of ``split``, or all)."""
    out = []
    for e in json.loads(index.read_text())["entries"]:
        if split is not None and e["split"] != split:
            continue
        scene = to_scene(trimesh.load(str(index.parent / e["path"]), process=False))
        with TemplateRenderer(scene, size=TILE, background=(255, 255, 255), warmup=False) as r:
            tile = Image.fromarray(r.render(Viewpoint(30.0, 20.0, 0.0, 2.0)).rgb)
        ImageDraw.Draw(tile).text(
            (3, 2), f"{e['category']} {e['split']}\n{e['id'].split('/')[-1][:22]}", fill=(200, 0, 0)
        )
        out.append(tile)
    if not out:
        raise SystemExit(f"no entries in {index}" + (f" with split {split}" if split else ""))
    return out


def sheet(images: list[Image.Image], columns: int) -> Image.Image:
    """``images`` in rows of ``columns``."""
    rows = -(-len(images) // columns)
    out = Image.new("RGB", (columns * TILE, rows * TILE), "white")
    for i, im in enumerate(images):
        out.paste(im, ((i % columns) * TILE, (i // columns) * TILE))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("index", type=Path, help="an index.json of ispa-import")
    ap.add_argument("out", type=Path, help="PNG to write")
    ap.add_argument("--split", default=None, help="only this split (default: every entry)")
    ap.add_argument("--columns", type=int, default=8)
    a = ap.parse_args()
    sheet(tiles(a.index, a.split), a.columns).save(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
