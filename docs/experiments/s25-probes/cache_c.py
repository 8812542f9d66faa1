"""Probe (outside the product): the shipped recipe's training photos (the same seeds as
`make cache` / `make cache-generated`), Lite0 activations after block 8 (80x10x10), photos only.
Usage: cache_c.py INDEX OUT_PREFIX CAT [CAT...]"""
import sys, os, zlib, logging
from pathlib import Path
import numpy as np, torch
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
from ispa_export.dataset import CacheConfig, TrunkRunner, build_photos, RECIPES, DEFAULT_RECIPE
from ispa_server.templates import TemplateRegistry
logging.basicConfig(level=logging.INFO)
torch.set_num_threads(1)
index, prefix, cats = Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
reg = TemplateRegistry.load(Path("templates"))
recipe = RECIPES[DEFAULT_RECIPE]
for c in cats:
    out = Path(f"{prefix}-{c}.npz")
    if out.exists():
        continue
    cfg = CacheConfig(category=c, photos=recipe.photos.get(c, 6000), seed=zlib.crc32(c.encode()) % 1000,
                      shape_variants=recipe.shape_variants, distances=tuple(recipe.distances),
                      jpeg=recipe.jpeg, truncation=recipe.truncation, feature_blocks=8)
    trunk = TrunkRunner(blocks=8)
    arrays = build_photos(cfg, [index], reg.for_category(c), trunk)
    keep = {k: arrays[k] for k in ("photo_feats", "photo_vp", "photo_instance", "instances")}
    np.savez(str(out) + ".tmp.npz", **keep); os.replace(str(out) + ".tmp.npz", out)
    print("wrote", out, keep["photo_feats"].shape, flush=True)
os._exit(0)
