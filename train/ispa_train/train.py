"""Train the iSPA-Net heads on cached features (``ispa-train`` / ``make train``).

Frozen: the EfficientNet-Lite0 trunk (ImageNet weights; Lite2 for caches made with
``dataset --trunk lite2``), all of it by default; with
``--tune-trunk`` its last block is trained too (at ``trunk_lr_scale`` × the rate, its
batch norms kept at their ImageNet statistics, gradients through the photo branch only:
the template branch runs the same weights without a graph), on a cache made with
``python -m ispa_train.dataset --below-tuned``.  Trained, jointly, from pairs drawn
on the fly from the feature cache of :mod:`ispa_train.dataset`:

* the descriptor head of the Siamese correspondence network (contrastive loss, eq. 1,
  with correspondences from canonical object coordinates, plus the pose loss through
  the correlation layer);
* CNN_D and CNN_R (geometric-structure-aware soft-label cross-entropy on the μ-law
  bins: L_az + 0.5·L_el + 0.5·L_tilt + 0.5·L_aux) and CNN_R's aligned/not-aligned
  output (binary cross-entropy; aligned = geodesic distance between the two views below
  ``aligned_deg``), with a share of hard-negative pairs whose I_b is turned 90° or 180°
  from the photo;
* CNN_G (16 azimuth + 7 elevation classes) and, as the baseline, the direct
  classifier (360/90/60 one-degree classes) on the same photo features.

One shared network set serves all categories (the paper's iSPA-Net_S): the template
features tell the heads which category they look at.  A pair: photo a of a training
instance at v_a; Δ drawn through the inverse μ-law so small differences are common;
the template view nearest to v_a − Δ on the cached grid is I_b; the label is the
correction v_a − v_b (tilt: ψ_a, since template views are untilted).  With
``--pose-max-delta DEG`` CNN_R is trained as a local refiner: Δ's azimuth stays within
±DEG and the hard negatives train the scorer only.  With ``--init-from MODELS
--scorer-only`` a model set's networks are loaded back (:mod:`ispa_train.onnx_import`)
and only its scorer trains; ``--scorer-mined`` takes the scorer groups' negatives from
where the networks' own loop ends wrong (:mod:`ispa_train.mining`).

Checkpoints every ``--ckpt-every`` steps to ``<out>/checkpoint.pt`` and resumes from
it; validation on held-back training instances every ``--val-every`` steps; a JSON-lines
log in ``<out>/log.jsonl``.  Deterministic for a seed (given the same cache and the
same number of torch threads).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Callable, Hashable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ispa_pose.geometry import (
    AZIMUTH_BINS,
    COARSE_BINS,
    ELEVATION_BINS,
    TILT_BINS,
    YFOV_DEG,
    Viewpoint,
    geodesic_error_deg,
    soft_class_labels,
    wrap_angle,
)
from ispa_pose.parts import CATEGORIES
from ispa_pose.preprocess import INPUT_SIZE, grid_side
from ispa_train import networks as N
from ispa_train.dataset import feature_blocks, grid_multisample, input_size, trunk_name
from ispa_train.make_templates import SYMMETRY
from ispa_train.mining import distinct_views, refine_on_grid, wrong_views

log = logging.getLogger(__name__)

SHIPPED_CACHES = ("data/cache/features", "data/cache/features-generated")
"""What ``ispa-train`` trains on by default: the shipped set's two caches (``make cache``:
Sweet Home 3D's training split; ``make cache-generated``: the Infinigen furniture)."""
SHIPPED_SOURCE_WEIGHTS: tuple[tuple[str, float], ...] = ()
"""``ispa-train``'s default ``--source-weight``s: the shipped set's."""

GRID_AZ = np.arange(-177.5, 180.0 + 1e-9, 2.5)
GRID_EL = np.arange(-10.0, 70.0, 5.0)
SCORER_CANDIDATES = 8
"""Template views per photo in a listwise scorer group (``scorer_groups``)."""


def grid_index(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Index of the cached grid view nearest to each (azimuth, elevation) in degrees."""
    ia = np.round((np.asarray(wrap_angle(az)) - GRID_AZ[0]) / 2.5).astype(int) % len(GRID_AZ)
    ie = np.clip(np.round((el - GRID_EL[0]) / 5.0).astype(int), 0, len(GRID_EL) - 1)
    return ie * len(GRID_AZ) + ia


@dataclass
class TrainConfig:
    """Training settings (all recorded in the checkpoint and the model card)."""

    categories: tuple[str, ...] = CATEGORIES
    cache: str = "data/cache/features"
    more_caches: tuple[str, ...] = ()
    """Further cache folders pooled with ``cache``, category by category (see
    :func:`load_category`); e.g. one cache per mesh source, each rendered once."""
    out: str = "runs/train"
    steps: int = 8000
    horizon: int | None = None
    anneal_from: int | None = None
    batch: int = 96
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 300
    contrastive_weight: float = 0.5
    feature_dropout: float = 0.1
    val_instances: int = 2
    val_every: int = 1000
    ckpt_every: int = 500
    seed: int = 0
    threads: int = 2
    sigma_delta: float = 3.0
    hard_negatives: float = 0.2
    """Share of pairs whose template view is turned ±90° or 180° (± 10°) from the photo."""
    pose_max_delta: float | None = None
    """CNN_R as a local refiner: the azimuth difference of its pairs is drawn within ±this
    many degrees (the inverse μ-law truncated there) and the hard negatives train the
    scorer only.  ``None``: Δ over ±180° and every pair trains CNN_R (the shipped recipe)."""
    aligned_weight: float = 0.5
    aligned_deg: float = 15.0
    scorer_branch: bool = False
    """The scorer as a branch of its own on the fused correlation instead of a linear layer
    on CNN_R's feature (:class:`~ispa_train.networks.PoseEstimator`)."""
    scorer_groups: int = 0
    """Per step, this many training photos each with :data:`SCORER_CANDIDATES` template
    views (one aligned, the others turned beyond 25°, by ±90° or by 180°), the scorer
    trained to pick the aligned one (softmax over the group, weight ``aligned_weight``):
    the choice the aligner asks of it among its hypotheses.  0: none (the shipped recipe)."""
    scorer_mined: bool = False
    """The scorer groups' turned views give way to the views where the networks' own loop
    ended wrong on the photo (:mod:`ispa_train.mining`): the choice the scorer faces."""
    init_from: str | None = None
    """A model-set folder (ONNX + manifest, e.g. ``models``) the heads start from instead of
    random weights (:mod:`ispa_train.onnx_import`); a fresh run only."""
    scorer_only: bool = False
    """Train the scorer alone; every other head stays as it starts (with ``init_from``: as
    the model set has it), its batch norms and dropout in evaluation mode."""
    coarse_only: bool = False
    """Train CNN_G alone, likewise (only its loss is computed: a step costs a fraction of
    the full one)."""
    classifier_shift: int = 0
    """Per batch, the trunk features that CNN_G and the direct classifier see are rolled
    by a random whole number of cells in −N…N along x and along y (0: off, the shipped
    recipe): a regularizer against learning each training instance's layout."""
    classifier_dropout: float = 0.0
    """Channel dropout (``dropout2d``) on CNN_G's and the direct classifier's input, on top
    of ``feature_dropout`` (0: off, the shipped recipe)."""
    tune_trunk: bool = False
    """Fine-tune the trunk's last block (the cache must hold the activations below it)."""
    input_size: int = INPUT_SIZE
    """Network input side; :func:`train` takes it from the caches (``dataset --input-size``)."""
    trunk: str = N.DEFAULT_TRUNK
    """ImageNet trunk (:data:`~ispa_train.networks.TRUNKS`); :func:`train` takes it from the
    caches (``dataset --trunk``)."""
    trunk_lr_scale: float = 0.3
    source_weights: tuple[tuple[str, float], ...] = ()
    """(instance-name prefix, weight) pairs: a training photo of an instance whose name
    starts with the prefix is drawn that much more (or less) often than one of weight 1
    (e.g. ``("generated/", 0.2)``); the first matching prefix counts."""
    history: list[dict[str, float]] = field(default_factory=list)


class Heads(nn.Module):
    """Everything that trains: descriptor head, CNN_D, CNN_R, CNN_G and the baseline.

    With ``tune_trunk``, also ``trunk_top``: the trunk's last block, from ImageNet.
    ``trunk`` names the trunk whose features the heads take (its channels size them).
    """

    def __init__(
        self,
        tune_trunk: bool = False,
        input_size: int = INPUT_SIZE,
        trunk: str = N.DEFAULT_TRUNK,
        scorer_branch: bool = False,
    ) -> None:
        super().__init__()
        grid = grid_side(input_size)
        channels = N.trunk_spec(trunk).channels
        self.trunk = trunk
        self.trunk_top = N.trunk_top(name=trunk) if tune_trunk else None
        self.descriptor = N.DescriptorHead(channels)
        self.disparity = N.DisparityNet()
        self.pose = N.PoseEstimator(
            AZIMUTH_BINS.n, ELEVATION_BINS.n, TILT_BINS.n, grid=grid, scorer_branch=scorer_branch
        )
        self.coarse = N.CoarseClassifier(grid, channels)
        self.direct = N.DirectClassifier(grid, channels)
        if self.trunk_top is not None:
            # Depthwise convolutions run ~1.6× faster channels-last on this CPU (measured).
            self.trunk_top.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # accepted at run time, absent from the stubs

    def freeze_all_but(self, module: nn.Module) -> None:
        """Only ``module`` (one of the heads' parts) trains; the rest keeps its weights and
        stays in evaluation mode (batch-norm statistics, dropout) whatever :meth:`train`
        says."""
        object.__setattr__(self, "_only", module)  # not a submodule: no second state-dict entry
        for p in self.parameters():
            p.requires_grad_(False)
        for p in module.parameters():
            p.requires_grad_(True)
        self.train(self.training)

    def freeze_all_but_scorer(self) -> None:
        """Only the scorer (``pose.aligned``) trains (:meth:`freeze_all_but`)."""
        self.freeze_all_but(self.pose.aligned)

    def train(self, mode: bool = True) -> Heads:
        """As :meth:`nn.Module.train`, but the tuned block's batch norms stay frozen."""
        super().train(mode)
        only = self.__dict__.get("_only")
        if only is not None:
            super().train(False)
            only.train(mode)
            self.training = mode
        if self.trunk_top is not None:
            for m in self.trunk_top.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def features(self, photo: torch.Tensor, template: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Trunk features of both branches: cached ones, or the tuned block on top of them."""
        if self.trunk_top is None:
            return photo, template
        cl = torch.channels_last
        fa = self.trunk_top(photo.contiguous(memory_format=cl)).contiguous()
        with torch.no_grad():
            fb = self.trunk_top(template.contiguous(memory_format=cl)).contiguous()
        return fa, fb


def source_probabilities(
    names: list[str], photo_instance: np.ndarray, weights: tuple[tuple[str, float], ...]
) -> np.ndarray | None:
    """Sampling probability of each photo (of instance ``names[photo_instance[i]]``) under
    ``weights`` (see :attr:`TrainConfig.source_weights`); None = uniform."""
    if not weights:
        return None

    def weight(name: str) -> float:
        return next((w for prefix, w in weights if name.startswith(prefix)), 1.0)

    w = np.array([weight(n) for n in names], dtype=np.float64)[photo_instance]
    if not (np.isfinite(w).all() and (w >= 0).all() and w.sum() > 0):
        raise ValueError(f"source weights {weights} leave no photo to draw")
    return w / w.sum()


PHOTO_KEYS = ("photo_feats", "photo_vp", "photo_nocs", "photo_mask")


def _caches_agree(
    caches: list[str], categories: tuple[str, ...], read: Callable[[Any], Hashable], what: str
) -> Any:
    """``read(cache)`` of every category's cache in ``caches``, which must all agree
    (ValueError naming ``what`` otherwise); None when no cache exists yet."""
    values = {}
    for folder in caches:
        for c in categories:
            path = Path(folder) / f"{c}.npz"
            if path.is_file():
                with np.load(path) as z:
                    values[str(path)] = read(z)
    if len(set(values.values())) > 1:
        raise ValueError(f"caches made for different {what}: {values}")
    return next(iter(values.values()), None)


def caches_input_size(caches: list[str], categories: tuple[str, ...]) -> int:
    """The network input side every category's cache in ``caches`` was made for.

    Raises ValueError when they differ (160² and 224² features cannot be pooled).
    """
    size = _caches_agree(caches, categories, input_size, "input sizes")
    return INPUT_SIZE if size is None else int(size)


def caches_trunk(caches: list[str], categories: tuple[str, ...]) -> str:
    """The trunk every category's cache in ``caches`` was featurized with.

    Raises ValueError when they differ (Lite0 and Lite2 features cannot be pooled).
    """
    name = _caches_agree(caches, categories, trunk_name, "trunks")
    return N.DEFAULT_TRUNK if name is None else str(name)


def load_category(
    caches: list[str], category: str, blocks: int, tune_trunk: bool = False
) -> dict[str, np.ndarray]:
    """One category's cache arrays, pooled over cache folders.

    The template grid comes from the first folder; every folder's grid must be of the
    same template with the same MSAA samples.  Photos are concatenated and instances
    pooled by name (an instance cached in two folders is one instance, so it cannot be
    both trained and validated on); the order of first appearance is kept, so the
    validation instances are the last new ones of the last folder.
    """
    out: dict[str, np.ndarray] = {}
    ids: dict[str, int] = {}
    photos: dict[str, list[np.ndarray]] = {
        k: [] for k in (*PHOTO_KEYS, "photo_instance", "photo_yfov")
    }
    for folder in caches:
        path = Path(folder) / f"{category}.npz"
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} is missing: render it with python -m ispa_train.dataset --cache {folder} "
                "(make cache, make cache-generated) or leave the folder out (--cache)"
            )
        with np.load(path) as z:
            if feature_blocks(z) != blocks:
                raise ValueError(
                    f"{path} holds features from {feature_blocks(z)} trunk blocks; "
                    f"{'--tune-trunk needs' if tune_trunk else 'training needs'} {blocks} "
                    f"(python -m ispa_train.dataset {'--below-tuned ' if tune_trunk else ''}"
                    "--cache <another folder>)"
                )
            if not out:
                out = {k: z[k] for k in z.files if not k.startswith("photo_")}
                out["grid_multisample"] = np.asarray(grid_multisample(z))
            elif str(z["template_id"]) != str(out["template_id"]) or grid_multisample(z) != int(
                out["grid_multisample"]
            ):
                raise ValueError(
                    f"{path}: template grid of {z['template_id']} ({grid_multisample(z)}× MSAA), "
                    f"but {caches[0]} has {out['template_id']} ({out['grid_multisample']}× MSAA)"
                )
            remap = np.asarray([ids.setdefault(str(n), len(ids)) for n in z["instances"]])
            photos["photo_instance"].append(remap[z["photo_instance"]])
            for k in PHOTO_KEYS:
                photos[k].append(z[k])
            n = len(z["photo_vp"])
            photos["photo_yfov"].append(
                z["photo_yfov"] if "photo_yfov" in z.files else np.full(n, YFOV_DEG, np.float32)
            )
    out.update({k: np.concatenate(v) for k, v in photos.items()})
    out["instances"] = np.asarray(list(ids))
    return out


class PairSource:
    """In-memory feature cache and the pair sampler."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.hard_negatives = cfg.hard_negatives
        if cfg.pose_max_delta is not None and not 0 < cfg.pose_max_delta <= 180:
            raise ValueError(
                f"pose_max_delta must be in (0, 180] degrees, not {cfg.pose_max_delta}"
            )
        self.pose_max_delta = cfg.pose_max_delta
        self.cats: list[dict[str, Any]] = []
        want = N.trunk_spec(cfg.trunk).blocks - (N.TUNED_BLOCKS if cfg.tune_trunk else 0)
        for c in cfg.categories:
            z = load_category([cfg.cache, *cfg.more_caches], c, want, cfg.tune_trunk)
            inst = z["photo_instance"]
            n_inst = int(inst.max()) + 1
            val_ids = set(range(n_inst - min(cfg.val_instances, n_inst - 1), n_inst))
            is_val = np.isin(inst, list(val_ids))
            if not is_val.any():
                # A single training instance: validate on it rather than on nothing.
                is_val = np.ones_like(is_val)
            train_idx = np.nonzero(~is_val | (n_inst == 1))[0]
            names = [str(x) for x in z["instances"]]
            self.cats.append(
                {
                    "name": c,
                    "train_p": source_probabilities(names, inst[train_idx], cfg.source_weights),
                    "photo_feats": torch.from_numpy(z["photo_feats"]),
                    "photo_vp": z["photo_vp"].astype(np.float64),
                    "photo_nocs": torch.from_numpy(z["photo_nocs"]),
                    "photo_mask": torch.from_numpy(z["photo_mask"]),
                    "train_idx": train_idx,
                    "val_idx": np.nonzero(is_val)[0],
                    "grid_feats": torch.from_numpy(z["grid_feats"]),
                    "grid_vp": z["grid_vp"].astype(np.float64),
                    "grid_alpha": torch.from_numpy(z["grid_alpha"]),
                    "grid_disp": torch.from_numpy(z["grid_disp"]),
                    "grid_nocs": torch.from_numpy(z["grid_nocs"]),
                    "grid_mask": torch.from_numpy(z["grid_mask"]),
                    "template_id": str(z["template_id"]),
                    "grid_multisample": grid_multisample(z),
                    "symmetry": SYMMETRY.get(c, 1),
                }
            )
        samples = {c["grid_multisample"] for c in self.cats}
        if len(samples) != 1:
            raise ValueError(f"template grids rendered with different MSAA samples: {samples}")
        self.grid_multisample = samples.pop()
        """MSAA samples of the template renders trained on (recorded in the manifest)."""

    def sample(
        self,
        rng: np.random.Generator,
        batch: int,
        split: str = "train",
        fixed_daz: float | None = None,
    ) -> dict[str, torch.Tensor]:
        """A batch of pairs with all labels.

        With ``fixed_daz`` every template view is the grid view nearest to the photo's
        viewpoint turned by that azimuth, at the photo's elevation (no hard negatives):
        two calls with equally seeded generators pair the same photos.  With the
        config's ``pose_max_delta`` the batch also holds ``pose_w``: 1 for the pairs that
        train CNN_R, 0 for the hard negatives (they train the scorer only).
        """
        ci = rng.integers(len(self.cats), size=batch)
        parts: dict[str, list[torch.Tensor]] = {}
        for c in np.unique(ci):
            cat = self.cats[c]
            n = int((ci == c).sum())
            a = _draw_photos(rng, cat, n, split)
            va = cat["photo_vp"][a]
            u = rng.uniform(-1, 1, n)
            if self.pose_max_delta is not None:
                u = u * float(AZIMUTH_BINS.compress(self.pose_max_delta))
            d_az = AZIMUTH_BINS.expand(u)
            d_el = ELEVATION_BINS.expand(rng.uniform(-1, 1, n))
            hard = np.zeros(n, dtype=bool)
            if fixed_daz is not None:
                d_az, d_el = np.full(n, -fixed_daz), np.zeros(n)
            elif self.hard_negatives > 0:
                hard = rng.random(n) < self.hard_negatives
                turn = rng.choice([180.0, 90.0, -90.0], size=n) + rng.uniform(-10, 10, n)
                d_az = np.where(hard, wrap_angle(turn), d_az)
                d_el = np.where(hard, rng.uniform(-5, 5, n), d_el)
            az_b = np.asarray(wrap_angle(va[:, 0] - d_az))
            el_b = np.clip(va[:, 1] - d_el, GRID_EL[0], GRID_EL[-1])
            g = grid_index(az_b, el_b)
            vb = cat["grid_vp"][g]
            delta = np.stack(
                [np.asarray(wrap_angle(va[:, 0] - vb[:, 0])), va[:, 1] - vb[:, 1], va[:, 2]], 1
            )
            t = {
                "fa": cat["photo_feats"][a],
                "fb": cat["grid_feats"][g],
                "alpha_b": cat["grid_alpha"][g],
                "disp_b": cat["grid_disp"][g],
                "nocs_a": cat["photo_nocs"][a],
                "nocs_b": cat["grid_nocs"][g],
                "mask_a": cat["photo_mask"][a],
                "mask_b": cat["grid_mask"][g],
                "delta": torch.from_numpy(delta),
                "va": torch.from_numpy(va),
                "vb": torch.from_numpy(vb),
            }
            if self.pose_max_delta is not None:
                t["pose_w"] = torch.from_numpy((~hard).astype(np.float32))
            _append(parts, t)
        return _stack(parts)

    def sample_groups(
        self,
        rng: np.random.Generator,
        groups: int,
        split: str = "train",
        mined_by: Heads | None = None,
    ) -> dict[str, torch.Tensor]:
        """``groups`` photos × :data:`SCORER_CANDIDATES` template views, group-major.

        The first view of each group is within ±7.5° azimuth and ±5° elevation of the
        photo; of the others, half are turned 25–180° either way, a quarter 180° ± 15° and
        a quarter ±90° ± 15° (elevation ± 10°); a turn the template's symmetry makes
        aligned (a table's half-turn) is turned 90° further.  With ``mined_by``, the
        turned views give way to the views where those heads' own loop ended wrong
        (:func:`~ispa_train.mining.refine_on_grid` from CNN_G's top
        :data:`SCORER_CANDIDATES` starts; each wrong end once, ends within 10° of each
        other counting as one, in CNN_G's order).
        Keys: ``fa``, ``fb``, ``alpha_b``, ``disp_b`` (the scorer's inputs), ``delta_az``
        (photo minus view azimuth) and ``mined`` (1 for a view the loop ended at).
        """
        k = SCORER_CANDIDATES
        ci = rng.integers(len(self.cats), size=groups)
        parts: dict[str, list[torch.Tensor]] = {}
        for c in np.unique(ci):
            cat = self.cats[c]
            n = int((ci == c).sum())
            a = _draw_photos(rng, cat, n, split)
            va = cat["photo_vp"][a]
            d_az = np.empty((n, k))
            d_el = rng.uniform(-10, 10, (n, k))
            d_az[:, 0] = rng.uniform(-7.5, 7.5, n)
            d_el[:, 0] = rng.uniform(-5, 5, n)
            side = np.where(rng.random((n, k - 1)) < 0.5, -1.0, 1.0)
            kind = rng.random((n, k - 1))
            d_az[:, 1:] = np.where(
                kind < 0.5,
                side * rng.uniform(25, 180, (n, k - 1)),
                np.where(kind < 0.75, 180.0, side * 90.0) + rng.uniform(-15, 15, (n, k - 1)),
            )
            el_b = np.clip(va[:, 1:2] - d_el, GRID_EL[0], GRID_EL[-1])
            g = grid_index(va[:, :1] - d_az, el_b)
            if cat["symmetry"] != 1:
                same = ~wrong_views(cat, a, g[:, 1:], cat["symmetry"])
                d_az[:, 1:] = np.where(same, d_az[:, 1:] + 90.0, d_az[:, 1:])
                g = grid_index(va[:, :1] - d_az, el_b)
            mined = np.zeros((n, k), dtype=bool)
            if mined_by is not None:
                last, _ = refine_on_grid(mined_by, cat, a, k)
                wrong = wrong_views(cat, a, last, cat["symmetry"])
                for i in range(n):
                    ends = distinct_views(cat["grid_vp"], last[i][wrong[i]])[: k - 1]
                    g[i, 1 : 1 + len(ends)] = ends
                    mined[i, 1 : 1 + len(ends)] = True
            aa, gg = np.repeat(a, k), g.ravel()
            _append(
                parts,
                {
                    "fa": cat["photo_feats"][aa],
                    "fb": cat["grid_feats"][gg],
                    "alpha_b": cat["grid_alpha"][gg],
                    "disp_b": cat["grid_disp"][gg],
                    "delta_az": torch.from_numpy(
                        np.asarray(wrap_angle(np.repeat(va[:, 0], k) - cat["grid_vp"][gg, 0]))
                    ),
                    "mined": torch.from_numpy(mined.ravel()),
                },
            )
        return _stack(parts)


def _draw_photos(rng: np.random.Generator, cat: dict[str, Any], n: int, split: str) -> np.ndarray:
    """``n`` photo indices of one category's ``split``; training photos with the source weights."""
    pool = cat[f"{split}_idx"]
    p = cat["train_p"] if split == "train" else None
    return pool[rng.integers(len(pool), size=n)] if p is None else rng.choice(pool, n, p=p)


def _append(parts: dict[str, list[torch.Tensor]], t: dict[str, torch.Tensor]) -> None:
    for key, v in t.items():
        parts.setdefault(key, []).append(v)


def _stack(parts: dict[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """One category's pieces after another, as float tensors (the batch's order)."""
    return {key: torch.cat(v).float() for key, v in parts.items()}


def labels(
    b: dict[str, torch.Tensor], sigma: float, aligned_deg: float = 15.0
) -> dict[str, torch.Tensor]:
    """Soft labels of every head for a batch (``aligned``: 1 where the views are close)."""
    d = b["delta"].numpy()
    va = b["va"].numpy()
    vb = np.stack([va[:, 0] - d[:, 0], va[:, 1] - d[:, 1], np.zeros(len(d))], 1)  # untilted
    close = [
        geodesic_error_deg(Viewpoint(*x), Viewpoint(*y)) < aligned_deg
        for x, y in zip(va, vb, strict=True)
    ]
    az_a = np.asarray(wrap_angle(va[:, 0]))
    c_az, c_el = COARSE_BINS.classes(az_a, va[:, 1])
    lab = {
        "d_az": AZIMUTH_BINS.soft_labels(d[:, 0], sigma),
        "d_el": ELEVATION_BINS.soft_labels(d[:, 1], sigma),
        "d_tilt": TILT_BINS.soft_labels(d[:, 2], sigma),
        "aux": soft_class_labels(
            np.floor((az_a + 180) / 10).astype(int) % N.AUX_AZIMUTH_BINS,
            N.AUX_AZIMUTH_BINS,
            1.0,
            True,
        ),
        "c_az": soft_class_labels(c_az, COARSE_BINS.azimuth_bins, 0.5, True),
        "c_el": soft_class_labels(c_el, COARSE_BINS.elevation_bins, 0.5),
        "x_az": soft_class_labels(
            np.floor(az_a + 180).astype(int) % N.DIRECT_AZIMUTH_BINS,
            N.DIRECT_AZIMUTH_BINS,
            3.0,
            True,
        ),
        "x_el": soft_class_labels(
            np.clip(np.floor(va[:, 1] + 10).astype(int), 0, N.DIRECT_ELEVATION_BINS - 1),
            N.DIRECT_ELEVATION_BINS,
            3.0,
        ),
        "x_tilt": soft_class_labels(
            np.clip(np.floor(va[:, 2] + 30).astype(int), 0, N.DIRECT_TILT_BINS - 1),
            N.DIRECT_TILT_BINS,
            3.0,
        ),
    }
    lab["aligned"] = np.asarray(close, dtype=np.float32)[:, None]
    return {k: torch.from_numpy(v) for k, v in lab.items()}


def forward(
    heads: Heads, b: dict[str, torch.Tensor], lab: dict[str, torch.Tensor], cfg: TrainConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """All losses for a batch; returns (total, parts)."""
    fa, fb = heads.features(b["fa"], b["fb"])
    frozen = cfg.scorer_only or cfg.coarse_only
    if heads.training and cfg.feature_dropout > 0 and not frozen:
        drop = nn.functional.dropout2d
        fa, fb = drop(fa, cfg.feature_dropout), drop(fb, cfg.feature_dropout)
    fg = classifier_input(fa, cfg) if heads.training else fa
    ce = N.soft_cross_entropy
    c_az, c_el = heads.coarse(fg)
    coarse = ce(c_az, lab["c_az"]) + 0.5 * ce(c_el, lab["c_el"])
    if cfg.coarse_only and heads.training:  # the rest is frozen: its losses would not move it
        zero = torch.zeros(())
        return coarse, {
            "pose": zero, "contrastive": zero, "coarse": coarse, "direct": zero,
            "scorer": zero, "c_az": c_az,
        }  # fmt: skip
    da, db = heads.descriptor(fa), heads.descriptor(fb)
    dfeat = heads.disparity(b["disp_b"])
    az, el, tilt, aux, aligned = heads.pose(da, db, b["alpha_b"], dfeat)
    w = b.get("pose_w")
    # The local recipe (``pose_max_delta``) leaves the hard negatives out of CNN_R's Δ
    # losses; its absolute-azimuth output and the scorer learn from every pair.
    ce_r = ce if w is None else partial(ce, weight=w)
    pose = ce_r(az, lab["d_az"]) + 0.5 * ce_r(el, lab["d_el"]) + 0.5 * ce_r(tilt, lab["d_tilt"])
    pose = pose + 0.5 * ce(aux, lab["aux"])
    scorer = nn.functional.binary_cross_entropy_with_logits(aligned, lab["aligned"].float())
    k = max(1, len(da) // 4)  # a quarter of the batch is plenty of location pairs
    con = N.contrastive_loss(
        da[:k], db[:k], b["nocs_a"][:k], b["nocs_b"][:k], b["mask_a"][:k], b["mask_b"][:k]
    )
    x_az, x_el, x_tilt = heads.direct(fg)
    direct = ce(x_az, lab["x_az"]) + 0.5 * ce(x_el, lab["x_el"]) + 0.5 * ce(x_tilt, lab["x_tilt"])
    total = pose + cfg.contrastive_weight * con + coarse + direct + cfg.aligned_weight * scorer
    outs = {"az": az, "el": el, "tilt": tilt, "c_az": c_az, "x_az": x_az, "aligned": aligned}
    return total, {
        "pose": pose, "contrastive": con, "coarse": coarse, "direct": direct, "scorer": scorer,
        **outs,
    }  # fmt: skip


def classifier_input(fa: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """The photo features CNN_G and the direct classifier train on: rolled by a random
    number of cells within ±``classifier_shift`` along each axis (one draw per batch, from
    torch's generator, so a resumed run draws on), then ``classifier_dropout``."""
    if cfg.classifier_shift > 0:
        n = cfg.classifier_shift
        dy, dx = (int(v) for v in torch.randint(-n, n + 1, (2,)))
        fa = torch.roll(fa, (dy, dx), (2, 3))
    if cfg.classifier_dropout > 0:
        fa = nn.functional.dropout2d(fa, cfg.classifier_dropout)
    return fa


def scorer_group_logits(heads: Heads, g: dict[str, torch.Tensor]) -> torch.Tensor:
    """The scorer's logits of a :meth:`PairSource.sample_groups` batch, (groups, K)."""
    fa, fb = heads.features(g["fa"], g["fb"])
    da, db = heads.descriptor(fa), heads.descriptor(fb)
    aligned = heads.pose(da, db, g["alpha_b"], heads.disparity(g["disp_b"]))[4]
    return aligned.reshape(-1, SCORER_CANDIDATES)


def listwise_scorer_loss(heads: Heads, g: dict[str, torch.Tensor]) -> torch.Tensor:
    """Cross-entropy of picking each group's aligned view (its first) by the scorer."""
    logits = scorer_group_logits(heads, g)
    return nn.functional.cross_entropy(logits, torch.zeros(len(logits), dtype=torch.long))


@torch.no_grad()
def validate(heads: Heads, src: PairSource, cfg: TrainConfig) -> dict[str, float]:
    """Pair-level validation on held-back training instances (fixed pairs)."""
    heads.eval()
    rng = np.random.default_rng(12345)
    errs, small, coarse_ok, direct_err = [], [], [], []
    for _ in range(8):
        b = src.sample(rng, 128, "val")
        lab = labels(b, cfg.sigma_delta)
        _, o = forward(heads, b, lab, cfg)
        p = torch.softmax(o["az"], 1).numpy()
        pred = AZIMUTH_BINS.decode_probs(p)
        true = b["delta"][:, 0].numpy()
        e = np.abs(np.asarray(wrap_angle(pred - true)))
        if "pose_w" in b:  # the pairs CNN_R is trained for
            keep = b["pose_w"].numpy() > 0
            e, true = e[keep], true[keep]
        errs.append(e)
        small.append(e[np.abs(true) < 20])
        az_a = np.asarray(wrap_angle(b["va"][:, 0].numpy()))
        c = o["c_az"].argmax(1).numpy()
        coarse_ok.append(np.abs(np.asarray(wrap_angle(-180 + 22.5 * (c + 0.5) - az_a))) < 22.5)
        x = o["x_az"].argmax(1).numpy()
        direct_err.append(np.abs(np.asarray(wrap_angle(-180 + x + 0.5 - az_a))))
    # Scorer: aligned/not-aligned accuracy, and how often the view at the photo's azimuth
    # outscores the same photo's view turned by 180° (a front/back flip) and by 90°.
    agree, flip_ok, quarter_ok = [], [], []
    for i in range(4):
        b = src.sample(np.random.default_rng(777 + i), 128, "val")
        lab = labels(b, cfg.sigma_delta, cfg.aligned_deg)
        _, o = forward(heads, b, lab, cfg)
        agree.append(((o["aligned"] > 0).float() == lab["aligned"]).numpy().ravel())
        s = {}
        for d in (0.0, 180.0, 90.0):
            bb = src.sample(np.random.default_rng(999 + i), 128, "val", fixed_daz=d)
            s[d] = forward(heads, bb, labels(bb, cfg.sigma_delta), cfg)[1]["aligned"].numpy()
        flip_ok.append((s[0.0] > s[180.0]).ravel())
        quarter_ok.append((s[0.0] > s[90.0]).ravel())
    groups = src.sample_groups(np.random.default_rng(4242), 128, "val")
    top1 = float((scorer_group_logits(heads, groups).argmax(1) == 0).float().mean())
    choice = validate_choice(heads, src)
    heads.train()
    return {
        **choice,
        "val_scorer_top1_of_8": top1,
        "val_scorer_acc": float(np.mean(np.concatenate(agree))),
        "val_scorer_beats_flip": float(np.mean(np.concatenate(flip_ok))),
        "val_scorer_beats_quarter": float(np.mean(np.concatenate(quarter_ok))),
        "val_daz_med": float(np.median(np.concatenate(errs))),
        "val_daz_med_small": float(np.median(np.concatenate(small))),
        "val_coarse_acc": float(np.mean(np.concatenate(coarse_ok))),
        "val_direct_az_med": float(np.median(np.concatenate(direct_err))),
    }


@torch.no_grad()
def validate_choice(heads: Heads, src: PairSource, per_category: int = 32) -> dict[str, float]:
    """The loop's choice on held-back photos, replayed on the grid (:mod:`~ispa_train.mining`).

    ``val_choice_kK``: the share of photos where the hypothesis the scorer ranks first
    among CNN_G's top K, each refined, ends within 30° (modulo the template's symmetry);
    ``val_oracle_kK``: where any of them does.  K = 2 (the server's default) and 8.
    """
    rng = np.random.default_rng(2468)
    right: dict[int, list[np.ndarray]] = {2: [], 8: []}
    oracle: dict[int, list[np.ndarray]] = {2: [], 8: []}
    for cat in src.cats:
        pool = cat["val_idx"]
        a = pool[rng.integers(len(pool), size=per_category)]
        last, logit = refine_on_grid(heads, cat, a, 8)
        ok = ~wrong_views(cat, a, last, cat["symmetry"])
        for k in (2, 8):
            pick = logit[:, :k].argmax(1)
            right[k].append(np.asarray(ok[np.arange(len(a)), pick]))
            oracle[k].append(np.asarray(ok[:, :k].any(1)))
    return {
        f"val_{name}_k{k}": float(np.mean(np.concatenate(d[k])))
        for name, d in (("choice", right), ("oracle", oracle))
        for k in (2, 8)
    }


def _cosine(step: int, cfg: TrainConfig, horizon: int) -> float:
    t = (step - cfg.warmup) / max(1, horizon - cfg.warmup)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up, cosine decay to 2% of the peak over ``horizon`` steps.

    With ``anneal_from`` set, the cosine is cut there and the rate falls linearly to 2%
    of the peak at ``steps`` (the committed run: cosine planned over 8,000 steps, cut
    at 5,000 because the shared CPU ran slower than planned, annealed to 5,600).
    """
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    horizon = cfg.horizon or cfg.steps
    if cfg.anneal_from is None or step < cfg.anneal_from:
        return _cosine(step, cfg, horizon)
    start = _cosine(cfg.anneal_from, cfg, horizon)
    t = (step - cfg.anneal_from) / max(1, cfg.steps - cfg.anneal_from)
    return start + (0.02 * cfg.lr - start) * min(1.0, t)


def train(cfg: TrainConfig) -> Path:
    """Train (or resume) and return the checkpoint path."""
    torch.set_num_threads(cfg.threads)
    # Subnormal floats (Adam's second moments of tiny gradients during the warm-up) make
    # the CPU's arithmetic ~10x slower: a run measured 0.3 steps/s for its first 200+
    # steps without this and 4.2 steps/s with it (docs/experiments/sessions.md, session 10).
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"
    cfg.input_size = caches_input_size([cfg.cache, *cfg.more_caches], cfg.categories)
    cfg.trunk = caches_trunk([cfg.cache, *cfg.more_caches], cfg.categories)
    if cfg.init_from is not None and not ckpt.exists():
        from ispa_train.onnx_import import heads_from_model_set  # imports this module

        if cfg.tune_trunk:
            raise ValueError("--init-from loads frozen-trunk model sets: leave out --tune-trunk")
        heads = heads_from_model_set(cfg.init_from, cfg.scorer_branch)
        if (heads.trunk, heads.pose.inception.b1[0].in_channels) != (
            cfg.trunk,
            grid_side(cfg.input_size) ** 2,
        ):
            raise ValueError(
                f"{cfg.init_from} was trained on {heads.trunk} features of another size than "
                f"the caches' ({cfg.trunk} at {cfg.input_size}²)"
            )
        log.info("heads start from the model set in %s", cfg.init_from)
    else:
        heads = Heads(cfg.tune_trunk, cfg.input_size, cfg.trunk, cfg.scorer_branch)
    if cfg.scorer_only and cfg.coarse_only:
        raise ValueError("train the scorer alone or CNN_G alone, not both")
    if cfg.scorer_only:
        heads.freeze_all_but_scorer()
    if cfg.coarse_only:
        heads.freeze_all_but(heads.coarse)
    top = set(heads.trunk_top.parameters()) if heads.trunk_top is not None else set()
    trainable = [p for p in heads.parameters() if p.requires_grad and p not in top]
    groups = [{"params": trainable, "lr_scale": 1.0}]
    if top:
        groups.append({"params": list(top), "lr_scale": cfg.trunk_lr_scale})
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    step = 0
    if ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        was = state["config"].get("trunk", N.DEFAULT_TRUNK)
        if was != cfg.trunk or state["config"].get("input_size", INPUT_SIZE) != cfg.input_size:
            raise ValueError(
                f"{ckpt} was trained on {was} features at "
                f"{state['config'].get('input_size', INPUT_SIZE)}², the caches hold {cfg.trunk} "
                f"at {cfg.input_size}²: train into another --out"
            )
        if state["config"].get("scorer_branch", False) != cfg.scorer_branch:
            raise ValueError(
                f"{ckpt} has {'a' if cfg.scorer_branch else 'no'} scorer branch where this run "
                f"has {'none' if cfg.scorer_branch else 'one'}: train into another --out"
            )
        heads.load_state_dict(state["heads"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        step = state["step"]
        cfg.history = state["config"].get("history", [])
        log.info("resumed from %s at step %d", ckpt, step)
    src = PairSource(cfg)
    template_ids = [c["template_id"] for c in src.cats]
    logf = open(out / "log.jsonl", "a")

    def save() -> None:
        tmp = ckpt.with_suffix(".tmp")
        torch.save(
            {
                "heads": heads.state_dict(),
                "opt": opt.state_dict(),
                "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "step": step,
                "config": asdict(cfg),
                "template_ids": template_ids,
                "template_multisample": src.grid_multisample,
            },
            tmp,
        )
        tmp.replace(ckpt)

    heads.train()
    bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", mininterval=10)
    t0 = time.perf_counter()
    while step < cfg.steps:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg) * g["lr_scale"]
        b = src.sample(rng, cfg.batch)
        lab = labels(b, cfg.sigma_delta, cfg.aligned_deg)
        loss, parts = forward(heads, b, lab, cfg)
        if cfg.scorer_groups > 0:
            mined_by = heads if cfg.scorer_mined else None
            g = src.sample_groups(rng, cfg.scorer_groups, mined_by=mined_by)
            listwise = listwise_scorer_loss(heads, g)
            loss = loss + cfg.aligned_weight * listwise
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update()
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}", pose=f"{parts['pose'].item():.3f}")
        if step % cfg.val_every == 0 or step == cfg.steps:
            v = validate(heads, src, cfg)
            rec = {
                "step": step,
                "loss": loss.item(),
                "minutes": (time.perf_counter() - t0) / 60,
                **v,
            }
            rec.update(
                {
                    k: float(parts[k].item())
                    for k in ("pose", "contrastive", "coarse", "direct", "scorer")
                }
            )
            cfg.history.append(rec)
            logf.write(json.dumps(rec) + "\n")
            logf.flush()
            log.info("step %d %s", step, json.dumps(v))
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save()
    bar.close()
    logf.close()
    save()
    return ckpt


def main(argv: list[str] | None = None) -> None:
    """CLI of ``ispa-train``."""
    ap = argparse.ArgumentParser(prog="ispa-train", description=__doc__)
    d = TrainConfig()
    ap.add_argument(
        "--cache", action="append", default=None,
        help="feature cache folder (repeatable: pooled; default: the shipped set's, "
        + " ".join(SHIPPED_CACHES) + ")",
    )  # fmt: skip
    ap.add_argument("--out", default=d.out)
    ap.add_argument("--steps", type=int, default=d.steps)
    # The defaults reproduce the committed models' run (see lr_at).
    ap.add_argument("--horizon", type=int, default=0, help="cosine horizon (0: --steps)")
    ap.add_argument("--anneal-from", type=int, default=0, help="cut the cosine here (0: never)")
    ap.add_argument("--batch", type=int, default=d.batch)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--threads", type=int, default=d.threads)
    ap.add_argument("--categories", default=",".join(d.categories))
    ap.add_argument("--val-every", type=int, default=d.val_every)
    ap.add_argument("--ckpt-every", type=int, default=d.ckpt_every)
    ap.add_argument(
        "--tune-trunk", action="store_true",
        help="fine-tune the trunk's last block (cache made with dataset --below-tuned)",
    )  # fmt: skip
    ap.add_argument(
        "--trunk-lr-scale", type=float, default=d.trunk_lr_scale,
        help="the tuned block's learning rate relative to the heads' (0: it stays ImageNet's, "
        "so a --below-tuned cache trains the frozen-trunk recipe)",
    )  # fmt: skip
    ap.add_argument(
        "--hard-negatives", type=float, default=d.hard_negatives,
        help="share of pairs whose template view is turned ±90° or 180°",
    )  # fmt: skip
    ap.add_argument(
        "--pose-max-delta", type=float, default=0.0, metavar="DEG",
        help="train CNN_R as a local refiner: pair azimuth differences within ±DEG, hard "
        "negatives for the scorer only (0: ±180°, the shipped recipe)",
    )  # fmt: skip
    ap.add_argument(
        "--scorer-branch", action="store_true",
        help="the scorer as a branch of its own instead of a linear layer on CNN_R's feature",
    )  # fmt: skip
    ap.add_argument(
        "--scorer-groups", type=int, default=d.scorer_groups, metavar="N",
        help=f"per step, N photos x {SCORER_CANDIDATES} views train the scorer to pick the "
        "aligned one (0: none)",
    )  # fmt: skip
    ap.add_argument(
        "--scorer-mined", action="store_true",
        help="the scorer groups' negatives are where the networks' own loop ends wrong",
    )  # fmt: skip
    ap.add_argument(
        "--init-from", default=None, metavar="MODELS",
        help="start the heads from this model set's ONNX networks (e.g. models)",
    )  # fmt: skip
    ap.add_argument(
        "--scorer-only", action="store_true",
        help="train the scorer alone (with --init-from: a shipped set's scorer retrained)",
    )  # fmt: skip
    ap.add_argument(
        "--coarse-only", action="store_true",
        help="train CNN_G alone (with --init-from: a shipped set's CNN_G retrained)",
    )  # fmt: skip
    ap.add_argument(
        "--classifier-shift", type=int, default=d.classifier_shift, metavar="N",
        help="roll CNN_G's and the direct classifier's input features by up to N cells per "
        "batch (0: off)",
    )  # fmt: skip
    ap.add_argument(
        "--classifier-dropout", type=float, default=d.classifier_dropout, metavar="P",
        help="channel dropout on CNN_G's and the direct classifier's input (0: off)",
    )  # fmt: skip
    ap.add_argument(
        "--source-weight", action="append", default=None, metavar="PREFIX=W",
        help="draw training photos of instances named PREFIX… W times as often (repeatable; "
        "default: the shipped set's, "
        + (" ".join(f"{p}={w:g}" for p, w in SHIPPED_SOURCE_WEIGHTS) or "none")
        + ")",
    )  # fmt: skip
    a = ap.parse_args(argv)
    try:
        weights = (
            SHIPPED_SOURCE_WEIGHTS
            if a.source_weight is None
            else tuple((p, float(w)) for p, w in (x.rsplit("=", 1) for x in a.source_weight))
        )
    except ValueError:
        ap.error("--source-weight takes PREFIX=WEIGHT")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    cfg = TrainConfig(
        categories=tuple(a.categories.split(",")),
        cache=(a.cache or SHIPPED_CACHES)[0],
        more_caches=tuple((a.cache or SHIPPED_CACHES)[1:]),
        out=a.out,
        steps=a.steps,
        horizon=a.horizon or None,
        anneal_from=a.anneal_from or None,
        batch=a.batch,
        lr=a.lr,
        seed=a.seed,
        threads=a.threads,
        val_every=a.val_every,
        ckpt_every=a.ckpt_every,
        tune_trunk=a.tune_trunk,
        trunk_lr_scale=a.trunk_lr_scale,
        hard_negatives=a.hard_negatives,
        pose_max_delta=a.pose_max_delta or None,
        scorer_branch=a.scorer_branch,
        scorer_groups=a.scorer_groups,
        scorer_mined=a.scorer_mined,
        init_from=a.init_from,
        scorer_only=a.scorer_only,
        coarse_only=a.coarse_only,
        classifier_shift=a.classifier_shift,
        classifier_dropout=a.classifier_dropout,
        source_weights=weights,
    )
    train(cfg)


if __name__ == "__main__":
    main()
