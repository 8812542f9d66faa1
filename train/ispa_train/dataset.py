"""Training data: cached trunk features of synthetic photos and of a template view grid.

The trunk (EfficientNet-Lite0 to stride 16, or Lite2 with ``--trunk lite2``) is frozen,
so its features are computed once and cached; training pairs (I_a, I_b, Δ) are then
drawn on the fly by pairing a cached photo of a *training instance* with the cached
template view nearest to the photo's viewpoint plus a perturbation Δ.  This is what
makes training fit in the CPU budget (render ~10–25 ms + trunk ~20 ms per image, versus
~1 ms per pair for the heads).

Cache layout (one ``.npz`` per category under ``--cache``):

* ``photo_feats`` (N, C, 10, 10) float16 (C: the trunk's channels, 112 for Lite0),
  ``photo_vp`` (N, 3) float32 (az, el, tilt), ``photo_nocs`` (N, 3, 10, 10),
  ``photo_mask`` (N, 1, 10, 10), ``photo_instance`` (N,) int, ``photo_yfov`` (N,) the
  lens of each photo (absent: all 30°, caches made before ``--photo-fov``) and
  ``instances`` (names; a few are kept for validation);
* ``grid_feats`` (V, C, 10, 10) float16, ``grid_vp`` (V, 3), ``grid_alpha`` (V, 1, 10, 10),
  ``grid_disp`` (V, 2, 40, 40) float16, ``grid_nocs``, ``grid_mask`` and
  ``grid_multisample`` (the MSAA samples of the grid renders; absent = 4, the caches
  made before it was recorded).  A cache whose grid was rendered with other samples
  than :data:`~ispa_pose.rendering.TEMPLATE_MULTISAMPLE` gets its grid rebuilt;
* ``feature_blocks``: how many trunk blocks the features went through (absent = all
  the trunk's, :data:`~ispa_train.networks.TRUNKS`).  ``--below-tuned`` caches the
  activations below the block that ``ispa-train --tune-trunk`` fine-tunes;
* ``input_size``: the network input side (absent = 160, the shipped networks'); with
  ``--input-size 224`` the maps above are 14×14 (disparity 56×56) and the template grid
  is rendered larger in proportion (:func:`~ispa_pose.preprocess.template_render_side`);
  the photos are rendered at :data:`PHOTO_RENDER_SIZE` whatever the input, like the
  evaluation's;
* ``trunk``: the ImageNet trunk the features come from (absent = ``lite0``, the shipped
  networks'; ``--trunk lite2``: 120 channels instead of 112, see
  :data:`~ispa_train.networks.TRUNKS`).
"""

from __future__ import annotations

import argparse
import logging
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ispa_pose.geometry import Viewpoint, distance_for_fov
from ispa_pose.meshes import to_scene
from ispa_pose.preprocess import INPUT_SIZE, normalize, prepare_render, template_render_side
from ispa_pose.rendering import PYRENDER_MULTISAMPLE, TEMPLATE_MULTISAMPLE, TemplateRenderer
from ispa_pose.templates import Template, TemplateRegistry
from ispa_train.importer import read_index
from ispa_train.networks import DEFAULT_TRUNK, TRUNKS, TUNED_BLOCKS, Trunk, trunk_spec
from ispa_train.synthesis import Augment, load_backgrounds, nocs_grid, synthesize

log = logging.getLogger(__name__)

GRID_AZ_STEP = 2.5
GRID_ELEVATIONS = tuple(float(e) for e in range(-10, 70, 5))  # 16 values
PHOTO_RENDER_SIZE = 256
SHAPE_SCALE_SIGMA = 0.15
"""Width, depth and height are scaled independently by exp(N(0, σ)), clipped to [0.7, 1.4]."""


@dataclass(frozen=True)
class PhotoRecipe:
    """How the training photos of a cache are drawn, beyond the viewpoint prior.

    Attributes
    ----------
    photos : dict
        Photos per category.
    distances : (float, float)
        Each photo's camera distance is uniform in this range (equal ends: fixed).
    shape_variants : int
        Photos of one instance are split over this many copies, all but the first
        scaled anisotropically (:func:`scaled_variant`).
    jpeg, truncation : float
        Probabilities of a JPEG round trip and of a truncated crop box
        (:class:`~ispa_train.synthesis.Augment`).
    """

    photos: Mapping[str, int]
    distances: tuple[float, float]
    shape_variants: int
    jpeg: float
    truncation: float


RECIPES = {
    "shipped": PhotoRecipe(
        photos={"chair": 6000, "sofa": 6000, "diningtable": 6000, "bed": 3000},
        distances=(3.0, 3.0), shape_variants=1, jpeg=0.0, truncation=0.0,
    ),
    "varied": PhotoRecipe(
        photos={"chair": 8000, "sofa": 8000, "diningtable": 6000, "bed": 6000},
        distances=(2.4, 3.8), shape_variants=4, jpeg=0.5, truncation=0.15,
    ),
}  # fmt: skip
"""``shipped``: the photos the shipped networks were trained on (session 3). ``varied``:
session 5's additions (more photos, distances, scaled shapes, JPEG, truncation), which
measured worse on their own (docs/experiments/sessions.md, session 8, candidate G)."""
DEFAULT_RECIPE = "shipped"
DEFAULT_INDEX = Path("data/sweethome3d/index.json")
"""The meshes of the shipped set; others (``data/generated``) are added with ``--index``."""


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


def input_size(cache: Mapping[str, Any]) -> int:
    """Network input side a cache was made for (160 when not recorded)."""
    return int(cache.get("input_size", INPUT_SIZE))


def trunk_name(cache: Mapping[str, Any]) -> str:
    """The trunk (a :data:`~ispa_train.networks.TRUNKS` key) a cache's features come from
    (``lite0`` when not recorded)."""
    return str(cache.get("trunk", DEFAULT_TRUNK))


def grid_viewpoints() -> list[Viewpoint]:
    """The template view grid: 2.5° azimuth × 5° elevation (144 × 16 = 2,304 views)."""
    azs = np.arange(-180.0 + GRID_AZ_STEP, 180.0 + 1e-9, GRID_AZ_STEP)
    return [Viewpoint(float(a), e, 0.0) for e in GRID_ELEVATIONS for a in azs]


@dataclass
class CacheConfig:
    """What to cache for one category.

    ``backgrounds`` and ``textures`` add photo folders to the built-in training
    backgrounds and enable texture painting (training only: see :class:`Augment`);
    ``shape_variants`` scaled copies of every instance share its photos.
    """

    category: str
    photos: int
    seed: int
    batch: int = 64
    backgrounds: tuple[Path, ...] = ()
    textures: tuple[Path, ...] = ()
    shape_variants: int = RECIPES[DEFAULT_RECIPE].shape_variants
    distances: tuple[float, float] = RECIPES[DEFAULT_RECIPE].distances
    jpeg: float = RECIPES[DEFAULT_RECIPE].jpeg
    truncation: float = RECIPES[DEFAULT_RECIPE].truncation
    feature_blocks: int | None = None
    """Trunk blocks the features go through; None = all of the trunk's (its stride-16 output)."""
    input_size: int = INPUT_SIZE
    trunk: str = DEFAULT_TRUNK
    photo_fov: tuple[float, float] | None = None
    """Draw each photo's field of view uniformly in this range (degrees), the camera
    moved so the object keeps its size (:func:`~ispa_pose.geometry.distance_for_fov`);
    None = the templates' :data:`~ispa_pose.geometry.YFOV_DEG`."""


def scaled_variant(scene: Any, rng: np.random.Generator) -> Any:
    """Scale width (x), depth (y) and height (z) independently, then re-normalize."""
    from ispa_pose.meshes import normalize_scene

    s = np.clip(np.exp(rng.normal(0.0, SHAPE_SCALE_SIGMA, 3)), 0.7, 1.4)
    t = np.diag([*s, 1.0])
    for g in scene.geometry.values():
        g.apply_transform(t)
    return normalize_scene(scene)


class TrunkRunner:
    """Batched frozen-trunk inference through onnxruntime.

    onnxruntime runs the trunk about 5× faster than torch on this CPU (measured:
    ~37 ms vs ~5 ms per 160² image on one thread), and it is the same runtime the
    server uses, so the cached features are what serving computes.
    """

    def __init__(
        self,
        threads: int = 1,
        blocks: int | None = None,
        size: int = INPUT_SIZE,
        trunk_name: str = DEFAULT_TRUNK,
    ) -> None:
        import tempfile

        import onnxruntime as ort

        self.blocks = trunk_spec(trunk_name).blocks if blocks is None else blocks
        self.size = size
        self.trunk_name = trunk_name
        trunk = Trunk(pretrained=True, blocks=self.blocks, name=trunk_name).eval()
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "trunk.onnx"
            x = torch.zeros(1, 3, size, size)
            torch.onnx.export(
                trunk, (x,), str(path), input_names=["image"], output_names=["features"],
                dynamic_axes={"image": {0: "batch"}, "features": {0: "batch"}},
                opset_version=17, dynamo=False,
            )  # fmt: skip
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        x = np.stack(images).astype(np.float32)
        return self.session.run(None, {"image": x})[0].astype(np.float16)


def build_grid(
    template: Template, trunk: TrunkRunner, batch: int = 64, size: int = INPUT_SIZE
) -> dict[str, np.ndarray]:
    """Render and featurize the template at every grid view, for a ``size``² input."""
    r = TemplateRenderer(template, template_render_side(size), multisample=TEMPLATE_MULTISAMPLE)
    gvps = grid_viewpoints()
    feats, alpha, disp, nocs, mask, pending = [], [], [], [], [], []
    for vp in tqdm(gvps, desc=f"{template.category} grid", unit="view", mininterval=5):
        res = r.render(vp)
        prep = prepare_render(res.rgb, res.alpha, res.depth, vp, size)
        n, m = nocs_grid(res.depth, vp, prep.matrix, crop_size=size)
        pending.append(prep.image)
        alpha.append(prep.alpha)
        disp.append(prep.disparity.astype(np.float16))
        nocs.append(n)
        mask.append(m)
        if len(pending) == batch:
            feats.append(trunk(pending))
            pending = []
    if pending:
        feats.append(trunk(pending))
    r.close()
    return {
        "grid_feats": np.concatenate(feats),
        "grid_vp": np.stack([v.angles() for v in gvps]).astype(np.float32),
        "grid_alpha": np.stack(alpha).astype(np.float16),
        "grid_disp": np.stack(disp),
        "grid_nocs": np.stack(nocs).astype(np.float16),
        "grid_mask": np.stack(mask).astype(np.float16),
        "template_id": np.asarray(template.id),
        "grid_multisample": np.asarray(r.multisample),
        "feature_blocks": np.asarray(trunk.blocks),
        "input_size": np.asarray(size),
        "trunk": np.asarray(trunk.trunk_name),
    }


def grid_multisample(cache: Mapping[str, Any]) -> int:
    """MSAA samples a cache's template grid was rendered with (4 when not recorded)."""
    return int(cache.get("grid_multisample", PYRENDER_MULTISAMPLE))


def feature_blocks(cache: Mapping[str, Any]) -> int:
    """Trunk blocks a cache's features went through (all of them when not recorded)."""
    return int(cache.get("feature_blocks", TRUNKS[trunk_name(cache)].blocks))


def training_entries(index_paths: Sequence[Path], category: str) -> list[tuple[Path, Any]]:
    """(mesh path, index entry) of every training instance of a category, over all indexes."""
    out = []
    for index_path in index_paths:
        for e in read_index(index_path):
            if e.category == category and e.split == "train":
                out.append((index_path.parent / e.path, e))
    return out


def build_photos(
    cfg: CacheConfig, index_paths: Sequence[Path], template: Template, trunk: TrunkRunner
) -> dict[str, np.ndarray]:
    """Synthetic photos of the category's training instances, featurized."""
    import trimesh

    rng = np.random.default_rng(cfg.seed)
    entries = training_entries(index_paths, cfg.category)
    if not entries:
        raise RuntimeError(f"no training instances for {cfg.category}")
    backgrounds = load_backgrounds([*default_backgrounds(), *cfg.backgrounds])
    augment = Augment(
        textures=load_backgrounds(cfg.textures) if cfg.textures else (),
        jpeg=cfg.jpeg,
        truncation=cfg.truncation,
    )
    r = TemplateRenderer(template, PHOTO_RENDER_SIZE)
    variants = max(1, cfg.shape_variants)
    per = int(np.ceil(cfg.photos / len(entries) / variants)) * variants
    feats, vps, nocs, mask, inst, fovs, pending = [], [], [], [], [], [], []
    bar = tqdm(total=per * len(entries), desc=f"{cfg.category} photos", unit="img", mininterval=5)
    for i, (path, _e) in enumerate(entries):
        for k in range(per):
            if k % (per // variants) == 0:
                scene = to_scene(trimesh.load(str(path), process=False))
                r.set_object(scene if k == 0 else scaled_variant(scene, rng))
            vp = synthesize_vp(rng, cfg.distances)
            if cfg.photo_fov is not None:
                fov = float(rng.uniform(*cfg.photo_fov))
                r.set_yfov(fov)
                vp = Viewpoint(
                    vp.azimuth, vp.elevation, vp.tilt, distance_for_fov(vp.distance, fov)
                )
            ph = synthesize(rng, r, backgrounds, vp, augment=augment, size=cfg.input_size)
            pending.append(normalize(ph.crop))
            vps.append(ph.viewpoint.angles().astype(np.float32))
            nocs.append(ph.nocs)
            mask.append(ph.mask)
            inst.append(i)
            fovs.append(r.yfov_deg)
            if len(pending) == cfg.batch:
                feats.append(trunk(pending))
                pending = []
            bar.update()
    if pending:
        feats.append(trunk(pending))
    bar.close()
    r.close()
    return {
        "photo_feats": np.concatenate(feats),
        "photo_vp": np.stack(vps),
        "photo_nocs": np.stack(nocs).astype(np.float16),
        "photo_mask": np.stack(mask).astype(np.float16),
        "photo_instance": np.asarray(inst),
        "photo_yfov": np.asarray(fovs, dtype=np.float32),
        "instances": np.asarray([e.id for _, e in entries]),
        "seed": np.asarray(cfg.seed),
        "input_size": np.asarray(cfg.input_size),
        "trunk": np.asarray(cfg.trunk),
    }


def build_category(
    cfg: CacheConfig,
    index_path: Sequence[Path],
    templates: TemplateRegistry,
    out: Path,
    grid_only: bool = False,
) -> Path:
    """Render, augment and featurize one category; write ``out/<category>.npz``.

    With ``grid_only`` the photos of an existing cache are kept and only the template
    grid is recomputed (after a template or renderer change).
    """
    trunk = TrunkRunner(blocks=cfg.feature_blocks, size=cfg.input_size, trunk_name=cfg.trunk)
    template = templates.for_category(cfg.category)
    path = out / f"{cfg.category}.npz"
    if grid_only:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if not k.startswith("grid_")}
        if input_size(arrays) != cfg.input_size:
            raise ValueError(f"{path}: photos made for a {input_size(arrays)}² input")
        if trunk_name(arrays) != cfg.trunk:
            raise ValueError(f"{path}: photo features from the {trunk_name(arrays)} trunk")
        if feature_blocks(arrays) != trunk.blocks:
            raise ValueError(f"{path}: photo features from {feature_blocks(arrays)} trunk blocks")
    else:
        arrays = build_photos(cfg, index_path, template, trunk)
    arrays.update(build_grid(template, trunk, cfg.batch, cfg.input_size))
    out.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return path


def synthesize_vp(
    rng: np.random.Generator, distances: tuple[float, float] = RECIPES[DEFAULT_RECIPE].distances
) -> Viewpoint:
    """A training-photo viewpoint at a random distance in ``distances``."""
    from ispa_train.synthesis import sample_viewpoint

    v = sample_viewpoint(rng)
    lo, hi = distances
    d = lo if lo == hi else float(rng.uniform(lo, hi))
    return Viewpoint(v.azimuth, v.elevation, v.tilt, d)


def _given(value: Any, default: Any) -> Any:
    """A command-line override, or the recipe's value where the option was not given."""
    return default if value is None else value


def main(argv: list[str] | None = None) -> None:
    """``python -m ispa_train.dataset --category chair --photos 6000``."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--category", action="append", required=True)
    ap.add_argument(
        "--recipe", choices=sorted(RECIPES), default=DEFAULT_RECIPE,
        help=f"photo recipe (default {DEFAULT_RECIPE}; see PhotoRecipe); the options "
        "below override its parts",
    )  # fmt: skip
    ap.add_argument("--photos", type=int, default=None, help="per category (default: the recipe's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--index", type=Path, action="append", default=None,
        help=f"dataset index (repeatable; default: {DEFAULT_INDEX}, the shipped set's meshes)",
    )  # fmt: skip
    ap.add_argument(
        "--backgrounds", type=Path, action="append", default=[],
        help="extra background photo folder for training photos (repeatable)",
    )  # fmt: skip
    ap.add_argument(
        "--textures", type=Path, action="append", default=[],
        help="surface texture photo folder painted over objects (repeatable)",
    )  # fmt: skip
    ap.add_argument("--shape-variants", type=int, default=None, help="default: the recipe's")
    ap.add_argument(
        "--distances", type=float, nargs=2, metavar=("MIN", "MAX"), default=None,
        help="camera distance range of the photos (default: the recipe's)",
    )  # fmt: skip
    ap.add_argument("--jpeg", type=float, default=None, help="JPEG probability (default: recipe's)")
    ap.add_argument(
        "--truncation", type=float, default=None,
        help="truncated-crop probability (default: the recipe's)",
    )  # fmt: skip
    ap.add_argument(
        "--photo-fov", type=float, nargs=2, metavar=("MIN", "MAX"), default=None,
        help="draw each photo's field of view in this range (degrees; default: the "
        "templates' 30°); the camera moves closer for a wider lens",
    )  # fmt: skip
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--cache", type=Path, default=Path("data/cache/features"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--input-size", type=int, default=INPUT_SIZE,
        help=f"network input side, a multiple of 16 (default {INPUT_SIZE}, the shipped networks')",
    )  # fmt: skip
    ap.add_argument(
        "--trunk", choices=sorted(TRUNKS), default=DEFAULT_TRUNK,
        help=f"ImageNet trunk of the features (default {DEFAULT_TRUNK}, the shipped networks')",
    )  # fmt: skip
    ap.add_argument("--grid-only", action="store_true", help="recompute the template grid only")
    ap.add_argument(
        "--below-tuned", action="store_true",
        help="cache the activations below the trunk block that ispa-train --tune-trunk tunes",
    )  # fmt: skip
    args = ap.parse_args(argv)
    if args.input_size % 16 or args.input_size < 64:
        ap.error("--input-size must be a multiple of 16, at least 64")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    torch.set_num_threads(args.threads)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    reg = TemplateRegistry.load(args.templates)
    if args.index is None:
        args.index = [DEFAULT_INDEX]
    full = TRUNKS[args.trunk].blocks
    blocks = full - TUNED_BLOCKS if args.below_tuned else full
    recipe = RECIPES[args.recipe]
    for c in args.category:
        path = args.cache / f"{c}.npz"
        grid_only = args.grid_only
        if path.exists() and not grid_only:
            with np.load(path) as z:
                stale = grid_multisample(z) != TEMPLATE_MULTISAMPLE
                if trunk_name(z) != args.trunk:
                    raise SystemExit(
                        f"{path}: features from the {trunk_name(z)} trunk, asked for "
                        f"{args.trunk}; use another --cache folder"
                    )
                if feature_blocks(z) != blocks:
                    raise SystemExit(
                        f"{path}: features from {feature_blocks(z)} trunk blocks, asked for "
                        f"{blocks}; use another --cache folder"
                    )
                if input_size(z) != args.input_size:
                    raise SystemExit(
                        f"{path}: made for a {input_size(z)}² input, asked for "
                        f"{args.input_size}²; use another --cache folder"
                    )
            if not stale:
                log.info("cached: %s", c)
                continue
            log.info("%s: grid rendered with other MSAA samples; rebuilding the grid", c)
            grid_only = True
        cfg = CacheConfig(
            category=c,
            photos=args.photos or recipe.photos.get(c, 6000),
            seed=args.seed * 1000 + zlib.crc32(c.encode()) % 1000,
            backgrounds=tuple(args.backgrounds),
            textures=tuple(args.textures),
            shape_variants=_given(args.shape_variants, recipe.shape_variants),
            distances=tuple(_given(args.distances, recipe.distances)),
            jpeg=_given(args.jpeg, recipe.jpeg),
            truncation=_given(args.truncation, recipe.truncation),
            feature_blocks=blocks,
            input_size=args.input_size,
            trunk=args.trunk,
            photo_fov=tuple(args.photo_fov) if args.photo_fov else None,
        )
        p = build_category(cfg, args.index, reg, args.cache, grid_only)
        log.info("wrote %s", p)


if __name__ == "__main__":
    main()
