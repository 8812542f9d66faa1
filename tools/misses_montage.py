"""One picture of typical misses from ``ispa-eval --misses DIR``'s pictures.

Takes the first miss of each of the instances missed most often (``--rows`` of them, most
misses first; the instance is the file name after ``<category>-<index>-``), stacks them and
writes ``OUT``. The model card's picture of typical held-out failures is made with::

    ispa-eval ... --seed 12 --misses build/misses-s12
    python tools/misses_montage.py build/misses-s12 docs/heldout-misses.png
"""

from __future__ import annotations

import argparse
import re
from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image


def montage(src: Path, rows: int) -> Image.Image:
    """The first picture of each of the ``rows`` most-missed instances, stacked."""
    by_instance: dict[str, list[Path]] = defaultdict(list)
    for p in sorted(src.glob("*.png")):
        m = re.match(r"[a-z]+-\d+-(.+)\.png$", p.name)
        if m:
            by_instance[m.group(1)].append(p)
    if not by_instance:
        raise SystemExit(f"no miss pictures in {src}")
    chosen = sorted(by_instance.items(), key=lambda kv: (-len(kv[1]), kv[0]))[:rows]
    images = [np.asarray(Image.open(paths[0]).convert("RGB")) for _, paths in chosen]
    width = max(i.shape[1] for i in images)
    padded = [
        np.pad(i, ((0, 0), (0, width - i.shape[1]), (0, 0)), constant_values=255) for i in images
    ]
    return Image.fromarray(np.concatenate(padded, axis=0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src", type=Path, help="the folder ispa-eval --misses wrote")
    ap.add_argument("out", type=Path)
    ap.add_argument("--rows", type=int, default=8)
    a = ap.parse_args()
    montage(a.src, a.rows).save(a.out)


if __name__ == "__main__":
    main()
