"""Training data: cached trunk features of synthetic photos and of a template view grid.

The trunk (EfficientNet-Lite0 to stride 16) is frozen, so its features are computed
once and cached; training pairs (I_a, I_b, Δ) are then drawn on the fly by pairing a
cached photo of a *training instance* with the cached template view nearest to the
photo's viewpoint plus a perturbation Δ.  This is what makes training fit in the CPU
budget (render ~10–25 ms + trunk ~20 ms per image, versus ~1 ms per pair for the heads).

Cache layout (one ``.npz`` per category under ``--cache``):

* ``photo_feats`` (N, 112, 10, 10) float16, ``photo_vp`` (N, 3) float32 (az, el, tilt),
  ``photo_nocs`` (N, 3, 10, 10), ``photo_mask`` (N, 1, 10, 10), ``photo_instance`` (N,) int
  and ``instances`` (names; a few are kept for validation);
* ``grid_feats`` (V, 112, 10, 10) float16, ``grid_vp`` (V, 3), ``grid_alpha`` (V, 1, 10, 10),
  ``grid_disp`` (V, 2, 40, 40) float16, ``grid_nocs``, ``grid_mask``.
"""

from __future__ import annotations

import argparse
import logging
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ispa_export.importer import read_index
from ispa_export.networks import Trunk
from ispa_server.geometry import Viewpoint
from ispa_server.meshes import to_scene
from ispa_server.preprocess import normalize, prepare_render
from ispa_server.rendering import TemplateRenderer
from ispa_server.synthesis import load_backgrounds, nocs_grid, synthesize
from ispa_server.templates import TemplateRegistry

log = logging.getLogger(__name__)

GRID_AZ_STEP = 2.5
GRID_ELEVATIONS = tuple(float(e) for e in range(-10, 70, 5))  # 16 values
PHOTO_RENDER_SIZE = 256
PHOTO_DISTANCE = 3.0
TEMPLATE_RENDER_SIZE = 192


def default_backgrounds() -> list[Path]:
    """Training backgrounds: scikit-image's photos plus MATE's desktop/abstract sets.

    MATE's ``nature`` set is never used here; it is kept for evaluation.
    """
    import skimage

    skd = Path(skimage.__file__).parent / "data"
    names = [
        "astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "color.png",
        "grass.png", "gravel.png", "hubble_deep_field.jpg", "motorcycle_left.png", "rocket.jpg",
        "page.png", "text.png", "moon.png", "retina.jpg", "coins.png", "horse.png",
    ]  # fmt: skip
    out = [skd / n for n in names if (skd / n).exists()]
    for sub in ("desktop", "abstract"):
        d = Path("/usr/share/backgrounds/mate") / sub
        if d.is_dir():
            out.append(d)
    return out


def grid_viewpoints() -> list[Viewpoint]:
    """The template view grid: 2.5° azimuth × 5° elevation (144 × 16 = 2,304 views)."""
    azs = np.arange(-180.0 + GRID_AZ_STEP, 180.0 + 1e-9, GRID_AZ_STEP)
    return [Viewpoint(float(a), e, 0.0) for e in GRID_ELEVATIONS for a in azs]


@dataclass
class CacheConfig:
    """What to cache for one category."""

    category: str
    photos: int
    seed: int
    batch: int = 64


class TrunkRunner:
    """Batched frozen-trunk inference."""

    def __init__(self) -> None:
        self.trunk = Trunk(pretrained=True).eval()

    @torch.no_grad()
    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        x = torch.from_numpy(np.stack(images))
        return self.trunk(x).numpy().astype(np.float16)


def build_category(
    cfg: CacheConfig, index_path: Path, templates: TemplateRegistry, out: Path
) -> Path:
    """Render, augment and featurize one category; write ``out/<category>.npz``."""
    rng = np.random.default_rng(cfg.seed)
    trunk = TrunkRunner()
    template = templates.for_category(cfg.category)
    entries = [
        e for e in read_index(index_path) if e.category == cfg.category and e.split == "train"
    ]
    if not entries:
        raise RuntimeError(f"no training instances for {cfg.category}")
    backgrounds = load_backgrounds(default_backgrounds())

    # Template view grid.
    r = TemplateRenderer(template, TEMPLATE_RENDER_SIZE)
    gvps = grid_viewpoints()
    g_feats, g_alpha, g_disp, g_nocs, g_mask, batch = [], [], [], [], [], []
    for vp in tqdm(gvps, desc=f"{cfg.category} grid", unit="view", mininterval=5):
        res = r.render(vp)
        prep = prepare_render(res.rgb, res.alpha, res.depth, vp)
        nocs, mask = nocs_grid(res.depth, vp, prep.matrix)
        batch.append(prep.image)
        g_alpha.append(prep.alpha)
        g_disp.append(prep.disparity.astype(np.float16))
        g_nocs.append(nocs)
        g_mask.append(mask)
        if len(batch) == cfg.batch:
            g_feats.append(trunk(batch))
            batch = []
    if batch:
        g_feats.append(trunk(batch))
    r.close()

    # Synthetic photos of training instances.
    r = TemplateRenderer(template, PHOTO_RENDER_SIZE)
    per = int(np.ceil(cfg.photos / len(entries)))
    p_feats, p_vp, p_nocs, p_mask, p_inst, batch = [], [], [], [], [], []
    bar = tqdm(total=per * len(entries), desc=f"{cfg.category} photos", unit="img", mininterval=5)
    for i, e in enumerate(entries):
        import trimesh

        scene = to_scene(trimesh.load(str(index_path.parent / e.path), process=False))
        r.set_object(scene)
        for _ in range(per):
            vp0 = synthesize_vp(rng)
            ph = synthesize(rng, r, backgrounds, vp0)
            batch.append(normalize(ph.crop))
            p_vp.append(ph.viewpoint.angles().astype(np.float32))
            p_nocs.append(ph.nocs)
            p_mask.append(ph.mask)
            p_inst.append(i)
            if len(batch) == cfg.batch:
                p_feats.append(trunk(batch))
                batch = []
            bar.update()
    if batch:
        p_feats.append(trunk(batch))
    bar.close()
    r.close()
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{cfg.category}.npz"
    np.savez(
        path,
        photo_feats=np.concatenate(p_feats),
        photo_vp=np.stack(p_vp),
        photo_nocs=np.stack(p_nocs).astype(np.float16),
        photo_mask=np.stack(p_mask).astype(np.float16),
        photo_instance=np.asarray(p_inst),
        instances=np.asarray([e.id for e in entries]),
        grid_feats=np.concatenate(g_feats),
        grid_vp=np.stack([v.angles() for v in gvps]).astype(np.float32),
        grid_alpha=np.stack(g_alpha).astype(np.float16),
        grid_disp=np.stack(g_disp),
        grid_nocs=np.stack(g_nocs).astype(np.float16),
        grid_mask=np.stack(g_mask).astype(np.float16),
        template_id=np.asarray(template.id),
        seed=np.asarray(cfg.seed),
    )
    return path


def synthesize_vp(rng: np.random.Generator) -> Viewpoint:
    """A training-photo viewpoint at the photo distance."""
    from ispa_server.synthesis import sample_viewpoint

    v = sample_viewpoint(rng)
    return Viewpoint(v.azimuth, v.elevation, v.tilt, PHOTO_DISTANCE)


def main(argv: list[str] | None = None) -> None:
    """``python -m ispa_export.dataset --category chair --photos 6000``."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--category", action="append", required=True)
    ap.add_argument("--photos", type=int, default=6000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--cache", type=Path, default=Path("data/cache/features"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    torch.set_num_threads(args.threads)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    reg = TemplateRegistry.load(args.templates)
    for c in args.category:
        if (args.cache / f"{c}.npz").exists():
            log.info("cached: %s", c)
            continue
        cfg = CacheConfig(category=c, photos=args.photos, seed=args.seed * 1000 + zlib.crc32(c.encode()) % 1000)
        p = build_category(cfg, args.index, reg, args.cache)
        log.info("wrote %s", p)


if __name__ == "__main__":
    main()
