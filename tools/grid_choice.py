"""Where a model set's loop ends on cached training photos, replayed on the template grid.

Loads the set's ONNX networks into the torch heads (``ispa_train.onnx_import``), replays the
server's loop from CNN_G's top 8 starts on the cache's grid (``ispa_train.mining``) for 96
photos per category and split, and prints the share of photos whose scorer's pick among the
top k ends within 30° (modulo the template's symmetry) against the best of the k (an oracle),
for k = 1, 2, 4, 8, and the distinct wrong ends per photo (the negatives ``ispa-train
--scorer-mined`` finds). Session 18 (docs/experiments/sessions.md)::

    python tools/grid_choice.py --cache data/cache/features-scorer --models models
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from ispa_train import train as T
from ispa_train.mining import distinct_views, refine_on_grid, wrong_views
from ispa_train.onnx_import import heads_from_model_set


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--cache", action="append", required=True, help="cache folder (repeatable: pooled)"
    )
    ap.add_argument("--models", default="models")
    ap.add_argument("--categories", default=",".join(T.CATEGORIES))
    ap.add_argument("--photos", type=int, default=96, help="per category and split")
    a = ap.parse_args()
    torch.set_num_threads(1)
    heads = heads_from_model_set(a.models)
    cfg = T.TrainConfig(
        categories=tuple(a.categories.split(",")), cache=a.cache[0], more_caches=tuple(a.cache[1:])
    )
    src = T.PairSource(cfg)
    rng = np.random.default_rng(1)
    for split in ("val", "train"):
        for cat in src.cats:
            pool = cat[f"{split}_idx"]
            photos = pool[rng.integers(len(pool), size=a.photos)]
            last, logit = refine_on_grid(heads, cat, photos, 8)
            ok = ~wrong_views(cat, photos, last, cat["symmetry"])
            rows = np.arange(len(photos))
            figures = "  ".join(
                f"k={k} {ok[rows, logit[:, :k].argmax(1)].mean():.2f}/{ok[:, :k].any(1).mean():.2f}"
                for k in (1, 2, 4, 8)
            )
            ends = np.mean([len(distinct_views(cat["grid_vp"], last[i][~ok[i]])) for i in rows])
            print(
                f"{split} {cat['name']}: pick/oracle {figures}; distinct wrong ends per photo {ends:.2f}"
            )


if __name__ == "__main__":
    main()
