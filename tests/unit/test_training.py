"""Training on a tiny synthetic feature cache: pairs, labels, schedule, checkpoints, resume.

The cache has the exact layout :func:`ispa_train.dataset.build_category` writes (the
grid has all 2,304 views since pairs index it by its layout), with small random
float16 features.  Codes planted in the features tell which photo, which grid view
and which category a sampled pair came from.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torch")
import torch  # noqa: E402

from ispa_pose.geometry import (  # noqa: E402
    AZIMUTH_BINS,
    ELEVATION_BINS,
    TILT_BINS,
    Viewpoint,
    geodesic_error_deg,
    wrap_angle,
)
from ispa_train import dataset as D  # noqa: E402
from ispa_train import networks as N  # noqa: E402
from ispa_train import train as T  # noqa: E402

PHOTOS = 40
INSTANCES = 4
N_AZ, N_EL = len(T.GRID_AZ), len(T.GRID_EL)
CATS = ("chair", "sofa")


def random_features(
    rng: np.random.Generator, n: int, s: int = 10, channels: int = 112
) -> np.ndarray:
    """(n, C, s, s) float16, non-negative like the trunk's; 64 distinct maps, repeated."""
    block = np.abs(rng.standard_normal((64, channels, s, s), np.float32)).astype(np.float16)
    return np.resize(block, (n, channels, s, s))


def write_cache(
    root: Path, category: int, name: str, size: int | None = None, trunk: str | None = None
) -> None:
    """One category's npz with every key build_photos + build_grid write (``size``: the
    input side recorded, ``trunk`` the trunk; None = not recorded, as in caches made
    before they were: 160², Lite0)."""
    rng = np.random.default_rng(category)
    s, d = (size or 160) // 16, (size or 160) // 4
    c = N.TRUNKS[trunk or N.DEFAULT_TRUNK].channels
    g = D.grid_viewpoints()
    views = len(g)
    photo_feats = random_features(rng, PHOTOS, s, c)
    photo_feats[:, 0, 0, 0] = np.arange(PHOTOS)  # which photo
    photo_feats[:, 1, 0, 0] = category
    grid_feats = random_features(rng, views, s, c)
    grid_feats[:, 0, 0, 0] = np.tile(np.arange(N_AZ), N_EL)  # azimuth index of the view
    grid_feats[:, 1, 0, 0] = np.repeat(np.arange(N_EL), N_AZ)  # elevation index
    grid_feats[:, 2, 0, 0] = category
    vps = np.stack([D.synthesize_vp(rng).angles() for _ in range(PHOTOS)]).astype(np.float32)
    arrays: dict[str, Any] = {
        "photo_feats": photo_feats,
        "photo_vp": vps,
        "photo_nocs": (rng.random((PHOTOS, 3, s, s)) - 0.5).astype(np.float16),
        "photo_mask": (rng.random((PHOTOS, 1, s, s)) > 0.4).astype(np.float16),
        "photo_instance": np.repeat(np.arange(INSTANCES), PHOTOS // INSTANCES),
        "instances": np.asarray([f"{name}/i{k}" for k in range(INSTANCES)]),
        "seed": np.asarray(category),
        "grid_feats": grid_feats,
        "grid_vp": np.stack([v.angles() for v in g]).astype(np.float32),
        "grid_alpha": (rng.random((views, 1, s, s)) > 0.3).astype(np.float16),
        "grid_disp": np.resize(
            (0.02 * rng.standard_normal((64, 2, d, d))).astype(np.float16), (views, 2, d, d)
        ),
        "grid_nocs": (rng.random((views, 3, s, s)) - 0.5).astype(np.float16),
        "grid_mask": (rng.random((views, 1, s, s)) > 0.4).astype(np.float16),
        "template_id": np.asarray(f"{name}-template"),
    }
    if size is not None:
        arrays["input_size"] = np.asarray(size)
    if trunk is not None:
        arrays["trunk"] = np.asarray(trunk)
        arrays["feature_blocks"] = np.asarray(N.TRUNKS[trunk].blocks)
    np.savez(root / f"{name}.npz", **arrays)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cache")
    for i, c in enumerate(CATS):
        write_cache(root, i, c)
    return root


@pytest.fixture(scope="module")
def source(cache: Path) -> T.PairSource:
    return T.PairSource(T.TrainConfig(categories=CATS, cache=str(cache)))


def config(cache: Path, out: Path, **kw: object) -> T.TrainConfig:
    base: dict[str, object] = {
        "categories": ("chair",),
        "cache": str(cache),
        "out": str(out),
        "batch": 4,
        "warmup": 100,  # the lr of the first steps does not depend on the total
        "val_every": 1000,
        "threads": 1,
    }
    base.update(kw)
    return T.TrainConfig(**base)  # type: ignore[arg-type]


# -- the grid ---------------------------------------------------------------------------


def test_grid_viewpoints_match_the_layout_training_assumes() -> None:
    g = D.grid_viewpoints()
    assert len(g) == 2304 == N_AZ * N_EL
    ang = np.stack([v.angles() for v in g])
    assert np.all((ang[:, 0] > -180) & (ang[:, 0] <= 180))
    assert np.all(ang[:, 2] == 0)
    assert len({(round(a, 6), round(e, 6)) for a, e, _ in ang}) == len(g)
    # train.PairSource indexes the grid as elevation-major, azimuth-minor.
    for ie in (0, 7, N_EL - 1):
        for ia in (0, 71, N_AZ - 1):
            assert ang[ie * N_AZ + ia, 0] == pytest.approx(T.GRID_AZ[ia])
            assert ang[ie * N_AZ + ia, 1] == pytest.approx(T.GRID_EL[ie])
    assert np.allclose(np.diff(np.sort(np.unique(ang[:, 0]))), D.GRID_AZ_STEP)
    assert tuple(np.unique(ang[:, 1])) == D.GRID_ELEVATIONS


# -- pairs ------------------------------------------------------------------------------


def decode(b: dict[str, torch.Tensor]) -> tuple[np.ndarray, ...]:
    photo = b["fa"][:, 0, 0, 0].round().long().numpy()
    cat_a = b["fa"][:, 1, 0, 0].round().long().numpy()
    ia = b["fb"][:, 0, 0, 0].round().long().numpy()
    ie = b["fb"][:, 1, 0, 0].round().long().numpy()
    cat_b = b["fb"][:, 2, 0, 0].round().long().numpy()
    return photo, cat_a, ia, ie, cat_b


def test_pairs_carry_consistent_labels(source: T.PairSource) -> None:
    b = source.sample(np.random.default_rng(1), 64)
    photo, cat_a, ia, ie, cat_b = decode(b)
    assert set(cat_a) == {0, 1}  # both categories drawn
    assert np.array_equal(cat_a, cat_b)  # a pair never mixes categories
    for k in range(64):
        cat = source.cats[cat_a[k]]
        va = cat["photo_vp"][photo[k]]
        vb = cat["grid_vp"][ie[k] * N_AZ + ia[k]]
        assert np.allclose(b["va"][k].numpy(), va, atol=1e-4)
        d = b["delta"][k].numpy()
        assert d[0] == pytest.approx(wrap_angle(va[0] - vb[0]), abs=1e-3)
        assert d[1] == pytest.approx(va[1] - vb[1], abs=1e-3)
        assert d[2] == pytest.approx(va[2], abs=1e-3)  # templates are untilted
        # The other tensors come from the same photo and grid view.
        g = ie[k] * N_AZ + ia[k]
        assert torch.equal(b["alpha_b"][k], cat["grid_alpha"][g].float())
        assert torch.equal(b["disp_b"][k], cat["grid_disp"][g].float())
        assert torch.equal(b["nocs_a"][k], cat["photo_nocs"][photo[k]].float())
        assert torch.equal(b["mask_b"][k], cat["grid_mask"][g].float())
    assert (b["delta"][:, 0].abs() <= 180).all()
    for v in b.values():
        assert v.dtype == torch.float32 and len(v) == 64


def test_the_grid_view_is_the_nearest_to_the_perturbed_viewpoint(cache: Path) -> None:
    src = T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache), hard_negatives=0.0))
    cat = src.cats[0]
    b = src.sample(np.random.default_rng(7), 48)
    # Replay the draws of sample() to recover the perturbation Δ it used.
    rng = np.random.default_rng(7)
    rng.integers(1, size=48)
    a = cat["train_idx"][rng.integers(len(cat["train_idx"]), size=48)]
    d_az = AZIMUTH_BINS.expand(rng.uniform(-1, 1, 48))
    d_el = ELEVATION_BINS.expand(rng.uniform(-1, 1, 48))
    photo, _, ia, ie, _ = decode(b)
    assert np.array_equal(photo, a)
    va = cat["photo_vp"][a]
    want_az = va[:, 0] - d_az
    want_el = np.clip(va[:, 1] - d_el, T.GRID_EL[0], T.GRID_EL[-1])
    grid = cat["grid_vp"]
    for k in range(48):
        gap_az = np.abs(np.asarray(wrap_angle(grid[:, 0] - want_az[k])))
        gap_el = np.abs(grid[:, 1] - want_el[k])
        nearest = int(np.argmin(gap_az + 1000 * gap_el))  # nearest elevation row first
        assert ie[k] * N_AZ + ia[k] == nearest
        assert gap_az[nearest] <= 1.25 + 1e-6 and gap_el[nearest] <= 2.5 + 1e-6


def test_hard_negatives_turn_the_template_and_are_labelled_not_aligned(cache: Path) -> None:
    src = T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache), hard_negatives=1.0))
    b = src.sample(np.random.default_rng(3), 64)
    d = b["delta"].numpy()
    off = np.min([np.abs(np.asarray(wrap_angle(d[:, 0] - t))) for t in (180.0, 90.0, -90.0)], 0)
    assert np.all(off <= 10.0 + 1.25 + 1e-4)
    assert {int(round(x / 90.0)) % 4 for x in d[:, 0]} == {1, 2, 3}  # all three turns occur
    lab = T.labels(b, 3.0, 15.0)
    assert lab["aligned"].shape == (64, 1) and float(lab["aligned"].sum()) == 0.0
    # The same photos at their own azimuth: aligned unless elevation/tilt say otherwise.
    same = src.sample(np.random.default_rng(3), 64, fixed_daz=0.0)
    near = T.labels(same, 3.0, 15.0)["aligned"].numpy().ravel()
    gap = [
        geodesic_error_deg(Viewpoint(*x), Viewpoint(*y))
        for x, y in zip(same["va"].numpy(), same["vb"].numpy(), strict=True)
    ]
    assert np.array_equal(near, (np.array(gap) < 15.0).astype(np.float32))
    assert near.mean() > 0.5
    turned = src.sample(np.random.default_rng(3), 64, fixed_daz=180.0)
    assert np.allclose(np.abs(turned["delta"][:, 0].numpy()), 180.0, atol=1.25 + 1e-4)


def test_the_local_recipe_draws_small_deltas_and_keeps_hard_negatives_for_the_scorer(
    cache: Path,
) -> None:
    cfg = T.TrainConfig(categories=("chair",), cache=str(cache), pose_max_delta=60.0)
    b = T.PairSource(cfg).sample(np.random.default_rng(4), 512)
    d = np.abs(b["delta"][:, 0].numpy())
    w = b["pose_w"].numpy()
    assert set(np.unique(w)) == {0.0, 1.0}
    assert abs(float((w == 0).mean()) - cfg.hard_negatives) < 0.06
    # CNN_R's pairs: within ±60° (+ the grid's half step); still mostly small.
    assert d[w == 1].max() <= 60.0 + 1.25 + 1e-4 and np.median(d[w == 1]) < 20.0
    assert d[w == 0].min() >= 80.0 - 1.25 - 1e-4  # the hard negatives turned 90° or 180°
    with pytest.raises(ValueError, match="pose_max_delta"):
        T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache), pose_max_delta=-5.0))
    wide = T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache)))
    b = wide.sample(np.random.default_rng(4), 512)
    assert "pose_w" not in b and np.abs(b["delta"][:, 0].numpy()).max() > 120.0


def test_the_local_recipe_leaves_hard_negatives_out_of_cnn_rs_loss(cache: Path) -> None:
    cfg = T.TrainConfig(categories=("chair",), cache=str(cache), pose_max_delta=60.0)
    b = T.PairSource(cfg).sample(np.random.default_rng(5), 32)
    torch.manual_seed(0)
    heads = T.Heads().eval()
    lab = T.labels(b, cfg.sigma_delta, cfg.aligned_deg)
    pose = T.forward(heads, b, lab, cfg)[1]["pose"]
    # Scrambling the Δ labels of the hard negatives changes nothing ...
    hard = b["pose_w"] == 0
    assert hard.any() and (~hard).any()
    scrambled = {k: v.clone() for k, v in lab.items()}
    for k in ("d_az", "d_el", "d_tilt"):
        scrambled[k][hard] = scrambled[k][hard].flip(1)
    assert torch.allclose(T.forward(heads, b, scrambled, cfg)[1]["pose"], pose)
    # ... those of CNN_R's pairs do.
    for k in ("d_az", "d_el", "d_tilt"):
        scrambled[k][~hard] = scrambled[k][~hard].flip(1)
    assert not torch.allclose(T.forward(heads, b, scrambled, cfg)[1]["pose"], pose)


def test_validation_split_holds_only_the_last_instances(source: T.PairSource) -> None:
    inst = np.repeat(np.arange(INSTANCES), PHOTOS // INSTANCES)
    rng = np.random.default_rng(3)
    val_photos = decode(source.sample(rng, 200, "val"))[0]
    train_photos = decode(source.sample(rng, 200, "train"))[0]
    assert set(inst[val_photos]) == {2, 3}
    assert set(inst[train_photos]) == {0, 1}
    for cat in source.cats:
        assert set(inst[cat["val_idx"]]) == {2, 3}
        assert len(cat["train_idx"]) + len(cat["val_idx"]) == PHOTOS


def test_val_instances_setting_moves_the_split(cache: Path) -> None:
    src = T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache), val_instances=1))
    inst = np.repeat(np.arange(INSTANCES), PHOTOS // INSTANCES)
    assert set(inst[src.cats[0]["val_idx"]]) == {3}
    assert set(inst[src.cats[0]["train_idx"]]) == {0, 1, 2}
    assert src.cats[0]["template_id"] == "chair-template"


def test_source_weights_set_how_often_each_instances_photos_are_drawn(cache: Path) -> None:
    inst = np.repeat(np.arange(INSTANCES), PHOTOS // INSTANCES)
    cfg = T.TrainConfig(
        categories=("chair",), cache=str(cache), val_instances=1,
        source_weights=(("chair/i1", 3.0), ("chair/", 0.5)),
    )  # fmt: skip
    src = T.PairSource(cfg)
    photos = decode(src.sample(np.random.default_rng(0), 6000, "train"))[0]
    share = np.bincount(inst[photos], minlength=INSTANCES) / len(photos)
    # Training instances 0, 1, 2 at weights 0.5, 3 (the first matching prefix), 0.5.
    assert share == pytest.approx([0.125, 0.75, 0.125, 0.0], abs=0.03)
    val = decode(src.sample(np.random.default_rng(0), 200, "val"))[0]
    assert set(inst[val]) == {3}  # validation is not reweighted
    uniform = T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache), val_instances=1))
    assert uniform.cats[0]["train_p"] is None
    with pytest.raises(ValueError, match="no photo"):
        T.PairSource(
            T.TrainConfig(categories=("chair",), cache=str(cache), source_weights=(("", 0.0),))
        )


def test_caches_are_pooled_by_instance_name_and_validate_on_the_last_new_ones(
    cache: Path, tmp_path: Path
) -> None:
    # A second cache of chairs: two instances the first one has, two new ones.
    write_cache(tmp_path, 0, "chair")
    with np.load(tmp_path / "chair.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["instances"] = np.asarray(["chair/i2", "chair/i3", "extra/i0", "extra/i1"])
    arrays["photo_feats"][:, 0, 0, 0] += PHOTOS  # photos PHOTOS.. of the pool
    np.savez(tmp_path / "chair.npz", **arrays)
    cfg = T.TrainConfig(categories=("chair",), cache=str(cache), more_caches=(str(tmp_path),))
    src = T.PairSource(cfg)
    cat = src.cats[0]
    per = PHOTOS // INSTANCES
    pooled = T.load_category([str(cache), str(tmp_path)], "chair", N.TRUNK_BLOCKS)
    assert list(pooled["instances"]) == [
        "chair/i0", "chair/i1", "chair/i2", "chair/i3", "extra/i0", "extra/i1"
    ]  # fmt: skip
    expected = np.concatenate([np.repeat(np.arange(4), per), np.repeat([2, 3, 4, 5], per)])
    assert np.array_equal(pooled["photo_instance"], expected)
    # Caches made before the lens was recorded were all rendered at 30°.
    assert pooled["photo_yfov"].shape == (2 * PHOTOS,) and np.all(pooled["photo_yfov"] == 30.0)
    # The validation instances are the last new ones: extra/i0 and extra/i1.
    assert set(expected[cat["val_idx"]]) == {4, 5}
    assert set(expected[cat["train_idx"]]) == {0, 1, 2, 3}
    photos = decode(src.sample(np.random.default_rng(0), 2000, "train"))[0]
    assert photos.max() >= PHOTOS  # the second cache's chair/i2, i3 photos are drawn
    assert set(expected[photos]) == {0, 1, 2, 3}
    # Another template's grid cannot be pooled.
    arrays["template_id"] = np.asarray("other-template")
    np.savez(tmp_path / "chair.npz", **arrays)
    with pytest.raises(ValueError, match="other-template"):
        T.PairSource(cfg)


def test_cli_cache_is_repeatable(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[T.TrainConfig] = []
    monkeypatch.setattr(T, "train", seen.append)
    T.main(["--cache", "a", "--cache", "b", "--cache", "c"])
    T.main([])
    assert (seen[0].cache, seen[0].more_caches) == ("a", ("b", "c"))
    assert (seen[1].cache, *seen[1].more_caches) == T.SHIPPED_CACHES  # the shipped set's
    assert seen[1].source_weights == T.SHIPPED_SOURCE_WEIGHTS


def test_a_missing_cache_says_how_to_make_it(cache: Path, tmp_path: Path) -> None:
    cfg = T.TrainConfig(
        categories=("chair",), cache=str(cache), more_caches=(str(tmp_path / "none"),)
    )
    with pytest.raises(FileNotFoundError, match="make cache-generated"):
        T.PairSource(cfg)


def test_a_cache_without_grid_multisample_was_rendered_with_4x_msaa(cache: Path) -> None:
    with np.load(cache / "chair.npz") as z:
        assert D.grid_multisample(z) == 4
    assert D.grid_multisample({"grid_multisample": np.asarray(0)}) == 0
    assert T.PairSource(T.TrainConfig(categories=CATS, cache=str(cache))).grid_multisample == 4


def test_grids_rendered_differently_cannot_be_trained_together(tmp_path: Path) -> None:
    write_cache(tmp_path, 0, "chair")
    write_cache(tmp_path, 1, "sofa")
    with np.load(tmp_path / "sofa.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(tmp_path / "sofa.npz", **arrays, grid_multisample=np.asarray(0))
    with pytest.raises(ValueError, match="MSAA"):
        T.PairSource(T.TrainConfig(categories=("chair", "sofa"), cache=str(tmp_path)))


# -- labels -----------------------------------------------------------------------------


def test_labels_are_distributions_peaking_at_the_true_class() -> None:
    va = np.array(
        [[0.0, 15.0, 0.0], [179.0, -10.0, -12.0], [-179.5, 59.9, 14.0], [95.0, 35.0, 3.0]]
    )
    delta = np.array(
        [[0.0, 0.0, 0.0], [-170.0, 30.0, -12.0], [12.0, -41.0, 14.0], [-2.0, 4.0, 3.0]]
    )
    b = {
        "va": torch.tensor(va, dtype=torch.float32),
        "delta": torch.tensor(delta, dtype=torch.float32),
    }
    lab = T.labels(b, 3.0)
    assert lab.pop("aligned").shape == (4, 1)
    sizes = {
        "d_az": AZIMUTH_BINS.n,
        "d_el": ELEVATION_BINS.n,
        "d_tilt": TILT_BINS.n,
        "aux": N.AUX_AZIMUTH_BINS,
        "c_az": N.COARSE_AZIMUTH_BINS,
        "c_el": len(N.COARSE_ELEVATION_EDGES) - 1,
        "x_az": N.DIRECT_AZIMUTH_BINS,
        "x_el": N.DIRECT_ELEVATION_BINS,
        "x_tilt": N.DIRECT_TILT_BINS,
    }
    assert set(lab) == set(sizes)
    for k, n in sizes.items():
        assert lab[k].shape == (4, n), k
        assert torch.allclose(lab[k].sum(1), torch.ones(4), atol=1e-5), k
    peak = {k: v.argmax(1).tolist() for k, v in lab.items()}
    assert peak["d_az"] == AZIMUTH_BINS.encode(delta[:, 0]).tolist()
    assert peak["d_el"] == ELEVATION_BINS.encode(delta[:, 1]).tolist()
    assert peak["d_tilt"] == TILT_BINS.encode(delta[:, 2]).tolist()
    assert peak["aux"] == [18, 35, 0, 27]  # 10° classes from −180°
    assert peak["c_az"] == [8, 15, 0, 12]  # 22.5° classes from −180°
    assert peak["c_el"] == [2, 0, 6, 4]  # edges −10, 0, 10, …, 50, 70
    assert peak["x_az"] == [180, 359, 0, 275]
    assert peak["x_el"] == [25, 0, 69, 45]
    assert peak["x_tilt"] == [30, 18, 44, 33]


def test_delta_labels_decode_back_to_the_delta() -> None:
    d = np.array([-150.0, -20.0, -4.0, -0.5, 0.5, 3.0, 30.0, 170.0])
    lab = AZIMUTH_BINS.soft_labels(d, 3.0)
    back = AZIMUTH_BINS.decode(lab.argmax(1))
    # μ-law bins: fine near 0, coarse far away.
    assert np.all(np.abs(back - d) <= np.maximum(0.6, 0.12 * np.abs(d)))


# -- schedule ---------------------------------------------------------------------------


def test_lr_warms_up_linearly_then_decays_to_two_percent() -> None:
    cfg = T.TrainConfig(lr=1e-3, warmup=10, steps=110)
    assert T.lr_at(0, cfg) == pytest.approx(1e-4)
    assert T.lr_at(4, cfg) == pytest.approx(5e-4)
    assert T.lr_at(9, cfg) == pytest.approx(1e-3)
    assert T.lr_at(10, cfg) == pytest.approx(1e-3)
    assert T.lr_at(60, cfg) == pytest.approx(1e-3 * (0.02 + 0.98 * 0.5))
    assert T.lr_at(110, cfg) == pytest.approx(2e-5)
    assert T.lr_at(500, cfg) == pytest.approx(2e-5)
    decay = [T.lr_at(s, cfg) for s in range(10, 111)]
    assert all(x >= y for x, y in zip(decay, decay[1:], strict=False))
    warm = [T.lr_at(s, cfg) for s in range(10)]
    assert all(x < y for x, y in zip(warm, warm[1:], strict=False))


# -- the loop ---------------------------------------------------------------------------


def weights(ckpt: Path) -> dict[str, torch.Tensor]:
    return torch.load(ckpt, map_location="cpu", weights_only=False)["heads"]


def quick_validate(heads: T.Heads, src: T.PairSource, cfg: T.TrainConfig) -> dict[str, float]:
    """Stands in for validate() (8 batches of 128: seconds) where its numbers do not matter."""
    return {"val_daz_med": 0.0}


class SmallBatches:
    """A PairSource whose batches are cut to 8 pairs (validate() asks for 8 × 128)."""

    def __init__(self, src: T.PairSource) -> None:
        self.src = src
        self.cats = src.cats  # the choice replay (validate_choice) reads them directly
        self.splits: list[str] = []

    def sample(self, rng: np.random.Generator, batch: int, split: str = "train", **kw: Any) -> dict:
        self.splits.append(split)
        return self.src.sample(rng, 8, split, **kw)

    group_splits: list[str]

    def sample_groups(
        self, rng: np.random.Generator, groups: int, split: str = "train", **kw: Any
    ) -> dict:
        self.group_splits = [*getattr(self, "group_splits", []), split]
        return self.src.sample_groups(rng, 4, split, **kw)


def test_validate_reports_finite_pair_metrics(source: T.PairSource) -> None:
    torch.manual_seed(0)
    heads = T.Heads()
    small = SmallBatches(source)
    v = T.validate(heads, small, T.TrainConfig())  # type: ignore[arg-type]
    assert small.splits and set(small.splits) == {"val"}
    assert set(v) == {
        "val_daz_med", "val_daz_med_small", "val_coarse_acc", "val_direct_az_med",
        "val_scorer_acc", "val_scorer_beats_flip", "val_scorer_beats_quarter",
        "val_scorer_top1_of_8", "val_choice_k2", "val_choice_k8", "val_oracle_k2",
        "val_oracle_k8",
    }  # fmt: skip
    assert 0 <= v["val_daz_med"] <= 180 and 0 <= v["val_direct_az_med"] <= 180
    assert v["val_choice_k2"] <= v["val_oracle_k2"] <= v["val_oracle_k8"]
    assert 0 <= v["val_coarse_acc"] <= 1
    assert all(0 <= v[k] <= 1 for k in v if k.startswith("val_scorer"))
    assert small.group_splits == ["val"]
    assert heads.training  # back in training mode


def test_train_checkpoints_resumes_and_is_deterministic(
    cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    saved: list[int] = []
    real_save = torch.save

    def spy(obj: object, f: object, *a: object, **kw: object) -> None:
        if isinstance(obj, dict) and "step" in obj:
            saved.append(obj["step"])
        real_save(obj, f, *a, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(torch, "save", spy)
    monkeypatch.setattr(T, "validate", quick_validate)  # it touches no RNG: same weights
    run = tmp_path / "a"
    ckpt = T.train(config(cache, run, steps=6, ckpt_every=3))
    assert ckpt == run / "checkpoint.pt" and ckpt.exists()
    assert saved[:2] == [3, 6] and set(saved) == {3, 6}
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["step"] == 6
    assert state["template_ids"] == ["chair-template"]
    assert state["template_multisample"] == 4  # the test cache predates the field
    assert state["config"]["steps"] == 6
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [6]
    for k in ("loss", "pose", "contrastive", "coarse", "direct", "val_daz_med", "minutes"):
        assert np.isfinite(log[0][k]), k
    after6 = weights(ckpt)

    # Resume to 8 steps: continues from 6, appends to the log, keeps the history.
    saved.clear()
    T.train(config(cache, run, steps=8, ckpt_every=3))
    assert saved and min(saved) > 6 and saved[-1] == 8
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["step"] == 8
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [6, 8]
    assert [r["step"] for r in state["config"]["history"]] == [6, 8]
    resumed8 = weights(ckpt)
    assert any(not torch.equal(resumed8[k], after6[k]) for k in after6)

    # A fresh run of 8 steps with the same seed lands on exactly the same weights:
    # training is deterministic and resuming loses nothing (model, optimizer, both RNGs).
    fresh8 = weights(T.train(config(cache, tmp_path / "b", steps=8, ckpt_every=100)))
    assert fresh8.keys() == resumed8.keys()
    for k in fresh8:
        assert torch.equal(fresh8[k], resumed8[k]), k


def test_another_seed_gives_other_weights(
    cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(T, "validate", quick_validate)
    a = weights(T.train(config(cache, tmp_path / "a", steps=2, seed=1)))
    b = weights(T.train(config(cache, tmp_path / "b", steps=2, seed=2)))
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_synthesize_vp_spans_the_photo_distances() -> None:
    rng = np.random.default_rng(0)
    lo, hi = D.RECIPES["varied"].distances
    d = np.array([D.synthesize_vp(rng, (lo, hi)).distance for _ in range(200)])
    assert d.min() >= lo and d.max() <= hi and d.max() - d.min() > 0.8 * (hi - lo)
    fixed = {D.synthesize_vp(rng, D.RECIPES["shipped"].distances).distance for _ in range(20)}
    assert fixed == {3.0}


def run_dataset_cli(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, *args: str) -> list[Any]:
    """``python -m ispa_train.dataset ARGS`` up to the point it would render: the
    configurations it hands to :func:`~ispa_train.dataset.build_category`."""
    cfgs: list[Any] = []
    monkeypatch.setattr(D, "build_category", lambda cfg, *a, **k: cfgs.append(cfg) or tmp_path)
    templates = Path(__file__).resolve().parents[2] / "templates"
    D.main(["--templates", str(templates), "--cache", str(tmp_path), *args])
    return cfgs


def test_dataset_recipes_and_their_overrides(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    shipped, varied = D.RECIPES["shipped"], D.RECIPES["varied"]
    assert shipped != varied
    (bed,) = run_dataset_cli(monkeypatch, tmp_path, "--category", "bed", "--recipe", "shipped")
    assert bed.photos == shipped.photos["bed"] and bed.shape_variants == shipped.shape_variants
    assert (bed.distances, bed.jpeg, bed.truncation) == (
        shipped.distances, shipped.jpeg, shipped.truncation,
    )  # fmt: skip
    (chair,) = run_dataset_cli(monkeypatch, tmp_path, "--category", "chair", "--recipe", "varied")
    assert chair.photos == varied.photos["chair"] and chair.shape_variants == varied.shape_variants
    assert (chair.distances, chair.jpeg, chair.truncation) == (
        varied.distances, varied.jpeg, varied.truncation,
    )  # fmt: skip
    (over,) = run_dataset_cli(
        monkeypatch, tmp_path, "--category", "sofa", "--recipe", "shipped", "--jpeg", "0.3",
        "--truncation", "0.1", "--distances", "2", "3", "--shape-variants", "2", "--photos", "7",
    )  # fmt: skip
    assert (over.photos, over.shape_variants, over.distances, over.jpeg, over.truncation) == (
        7, 2, (2.0, 3.0), 0.3, 0.1,
    )  # fmt: skip
    (default,) = run_dataset_cli(monkeypatch, tmp_path, "--category", "sofa")
    recipe = D.RECIPES[D.DEFAULT_RECIPE]
    assert (default.photos, default.distances) == (recipe.photos["sofa"], recipe.distances)


def test_a_category_with_one_instance_can_be_validated(tmp_path: Path) -> None:
    write_cache(tmp_path, 0, "chair")
    with np.load(tmp_path / "chair.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["photo_instance"] = np.zeros(PHOTOS, dtype=np.int64)
    np.savez(tmp_path / "chair.npz", **arrays)
    src = T.PairSource(T.TrainConfig(categories=("chair",), cache=str(tmp_path)))
    assert len(src.cats[0]["train_idx"]) == PHOTOS  # the one instance stays for training
    v = T.validate(T.Heads(), SmallBatches(src), T.TrainConfig())  # type: ignore[arg-type]
    assert np.isfinite(v["val_daz_med"])


def below_tuned_cache(root: Path) -> Path:
    """The test cache recorded as holding activations below the trunk's tuned block."""
    root.mkdir(parents=True, exist_ok=True)
    write_cache(root, 0, "chair")
    with np.load(root / "chair.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["feature_blocks"] = np.asarray(N.TRUNK_BLOCKS - N.TUNED_BLOCKS)
    np.savez(root / "chair.npz", **arrays)
    return root


def test_tuning_the_trunk_needs_a_cache_from_below_its_tuned_block(
    cache: Path, tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match="--below-tuned"):
        T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache), tune_trunk=True))
    below = below_tuned_cache(tmp_path / "below")
    with pytest.raises(ValueError, match="11"):
        T.PairSource(T.TrainConfig(categories=("chair",), cache=str(below)))
    T.PairSource(T.TrainConfig(categories=("chair",), cache=str(below), tune_trunk=True))


def test_tuning_the_trunk_trains_its_last_block_through_the_photo_branch_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(T, "validate", quick_validate)
    below = below_tuned_cache(tmp_path / "below")
    cfg = config(below, tmp_path / "run", steps=3, tune_trunk=True, warmup=1)
    heads = T.Heads(tune_trunk=True)
    start = {k: v.clone() for k, v in heads.trunk_top.state_dict().items()}  # type: ignore[union-attr]
    heads.train()
    bns = [m for m in heads.trunk_top.modules() if isinstance(m, torch.nn.BatchNorm2d)]  # type: ignore[union-attr]
    assert bns and not any(m.training for m in bns)  # ImageNet statistics stay
    assert heads.descriptor.training
    src = T.PairSource(cfg)
    b = src.sample(np.random.default_rng(0), 4)
    fa, fb = heads.features(b["fa"], b["fb"])
    assert fa.shape == fb.shape == (4, N.TRUNK_CHANNELS, 10, 10)
    assert fa.requires_grad and not fb.requires_grad

    state = torch.load(T.train(cfg), map_location="cpu", weights_only=False)
    assert state["config"]["tune_trunk"] is True
    tuned = {
        k[len("trunk_top.") :]: v for k, v in state["heads"].items() if k.startswith("trunk_top.")
    }
    assert tuned.keys() == start.keys()
    moved = [k for k in tuned if k.endswith("weight") and not torch.equal(tuned[k], start[k])]
    assert moved  # the block trained
    stats = [k for k in tuned if k.endswith(("running_mean", "running_var"))]
    assert stats and all(torch.equal(tuned[k], start[k]) for k in stats)
    # The tuned block trains at trunk_lr_scale x the heads' rate.
    lrs = sorted(g["lr"] for g in state["opt"]["param_groups"])
    assert lrs[0] == pytest.approx(lrs[1] * cfg.trunk_lr_scale)


def test_a_zero_trunk_rate_keeps_imagenets_block_on_a_below_tuned_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(T, "validate", quick_validate)
    below = below_tuned_cache(tmp_path / "below")
    cfg = config(below, tmp_path / "run", steps=3, tune_trunk=True, warmup=1, trunk_lr_scale=0.0)
    torch.manual_seed(cfg.seed)  # train() initializes the heads after the same seeding
    start = T.Heads(tune_trunk=True).state_dict()
    state = torch.load(T.train(cfg), map_location="cpu", weights_only=False)
    top = [k for k in state["heads"] if k.startswith("trunk_top.")]
    assert top and all(torch.equal(state["heads"][k], start[k]) for k in top)
    heads = [k for k in state["heads"] if k.startswith("pose.") and k.endswith("weight")]
    assert any(not torch.equal(state["heads"][k], start[k]) for k in heads)


def test_cli_trunk_rate_and_hard_negatives(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[T.TrainConfig] = []
    monkeypatch.setattr(T, "train", seen.append)
    T.main(["--tune-trunk", "--trunk-lr-scale", "0", "--hard-negatives", "0.1"])
    T.main([])
    T.main(["--pose-max-delta", "60"])
    T.main(["--scorer-branch", "--scorer-groups", "4"])
    assert (seen[0].trunk_lr_scale, seen[0].hard_negatives) == (0.0, 0.1)
    d = T.TrainConfig()
    assert (seen[1].trunk_lr_scale, seen[1].hard_negatives) == (d.trunk_lr_scale, d.hard_negatives)
    assert seen[1].pose_max_delta is None and seen[2].pose_max_delta == 60.0
    assert (seen[1].scorer_branch, seen[1].scorer_groups) == (False, 0)
    assert (seen[3].scorer_branch, seen[3].scorer_groups) == (True, 4)


# -- the cache builder ------------------------------------------------------------------


@pytest.mark.parametrize("size", [160, 224])
def test_build_photos_on_one_tiny_mesh(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, size: int
) -> None:
    import trimesh

    from ispa_pose.rendering import RendererUnavailable
    from ispa_pose.templates import TemplateRegistry

    ext = np.array([0.6, 0.5, 0.4])
    trimesh.creation.box(extents=ext / np.linalg.norm(ext)).export(tmp_path / "box.ply")
    entry = {"category": "chair", "path": "box.ply", "source": "test", "licence": "CC0-1.0"}
    index = {
        "entries": [
            {**entry, "id": "t/box", "split": "train"},
            {**entry, "id": "t/held-out", "split": "test"},
            {**entry, "id": "t/sofa", "category": "sofa", "split": "train"},
        ]
    }
    (tmp_path / "index.json").write_text(json.dumps(index))
    bg = tmp_path / "bg.png"
    cv2 = pytest.importorskip("cv2")
    cv2.imwrite(str(bg), np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))
    monkeypatch.setattr(D, "default_backgrounds", lambda: [bg])
    batches: list[np.ndarray] = []

    def trunk(images: list[np.ndarray]) -> np.ndarray:
        x = np.stack(images)
        batches.append(x)
        return np.ones((len(x), 112, size // 16, size // 16), np.float16)

    g = size // 16
    registry = TemplateRegistry.load(Path(__file__).resolve().parents[2] / "templates")
    cfg = D.CacheConfig(
        category="chair", photos=4, seed=3, batch=3, shape_variants=1, input_size=size
    )
    try:
        out = D.build_photos(cfg, [tmp_path / "index.json"], registry.for_category("chair"), trunk)  # type: ignore[arg-type]
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    assert [len(b) for b in batches] == [3, 1]
    assert batches[0].shape[1:] == (3, size, size) and batches[0].dtype == np.float32
    assert out["photo_feats"].shape == (4, 112, g, g) and out["photo_feats"].dtype == np.float16
    assert out["photo_vp"].shape == (4, 3) and out["photo_vp"].dtype == np.float32
    assert out["photo_nocs"].shape == (4, 3, g, g) and out["photo_nocs"].dtype == np.float16
    assert out["photo_mask"].shape == (4, 1, g, g)
    assert D.input_size(out) == size
    assert out["photo_mask"].sum() > 0  # the box is seen
    on = out["photo_mask"][:, 0] > 0
    assert np.all(
        np.abs(out["photo_nocs"].transpose(0, 2, 3, 1)[on]) <= ext / np.linalg.norm(ext) / 2 + 1e-2
    )
    assert out["photo_instance"].tolist() == [0, 0, 0, 0]
    assert out["instances"].tolist() == ["t/box"]  # neither the test split nor the sofa
    assert int(out["seed"]) == 3
    # The keys PairSource reads from the photo half of a cache.
    assert {"photo_feats", "photo_vp", "photo_nocs", "photo_mask", "photo_instance"} <= set(out)
    with pytest.raises(RuntimeError, match="no training instances"):
        D.build_photos(
            D.CacheConfig(category="bed", photos=4, seed=0),
            [tmp_path / "index.json"],
            registry.for_category("bed"),
            trunk,  # type: ignore[arg-type]
        )


def test_coarse_labels_and_the_aligners_coarse_decoding_agree() -> None:
    from ispa_pose.aligner import Aligner

    class LabelRunner:
        """Returns the training label of one photo as the coarse head's logits."""

        lab: dict[str, torch.Tensor] = {}

        def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            assert name == "coarse"
            return {
                "azimuth": np.log(self.lab["c_az"].numpy() + 1e-12),
                "elevation": np.log(self.lab["c_el"].numpy() + 1e-12),
            }

    runner = LabelRunner()
    aligner = Aligner(runner)  # type: ignore[arg-type]
    pf = type("PF", (), {"features": np.zeros((1, 112, 10, 10), np.float32)})()
    for az in (-179.0, -100.0, -11.0, 0.0, 11.3, 95.0, 179.9):
        for el in (-8.0, 15.0, 33.0, 58.0):
            va = torch.tensor([[az, el, 0.0]])
            runner.lab = T.labels({"va": va, "delta": torch.zeros(1, 3)}, 3.0)
            (vp, p), *_ = aligner.coarse(pf, 1)  # type: ignore[arg-type]
            assert abs(float(wrap_angle(vp.azimuth - az))) <= 11.25 + 1e-6
            assert abs(vp.elevation - el) < 10.0


def test_training_entries_span_every_index_and_only_the_training_split(tmp_path: Path) -> None:
    for name, ids in (("a", ["x", "y"]), ("b", ["z"])):
        (tmp_path / name).mkdir()
        entries = [
            {"id": i, "category": "chair", "split": "train", "path": f"meshes/{i}.glb",
             "source": "s", "licence": "l"}
            for i in ids
        ] + [{"id": f"{name}-test", "category": "chair", "split": "test", "path": "t.glb",
              "source": "s", "licence": "l"}]  # fmt: skip
        (tmp_path / name / "index.json").write_text(json.dumps({"entries": entries}))
    got = D.training_entries(
        [tmp_path / "a" / "index.json", tmp_path / "b" / "index.json"], "chair"
    )
    assert [e.id for _, e in got] == ["x", "y", "z"]
    assert got[2][0] == tmp_path / "b" / "meshes" / "z.glb"
    assert D.training_entries([tmp_path / "a" / "index.json"], "sofa") == []


def test_scaled_variant_changes_proportions_and_stays_unit_diagonal() -> None:
    import trimesh

    rng = np.random.default_rng(4)
    ratios = []
    for _ in range(20):
        scene = trimesh.Scene(trimesh.creation.box(extents=(0.6, 0.5, 0.8)))
        lo, hi = D.scaled_variant(scene, rng).bounds
        ext = hi - lo
        assert np.linalg.norm(ext) == pytest.approx(1.0)
        assert np.allclose((lo + hi) / 2, 0.0, atol=1e-9)
        ratios.append(ext / ext[2])
    r = np.array(ratios)
    base = np.array([0.6, 0.5, 0.8]) / 0.8
    assert np.abs(r - base).max() > 0.05  # proportions do change
    assert np.all(r[:, :2] / base[:2] >= 0.7 / 1.4 - 1e-9) and np.all(
        r[:, :2] / base[:2] <= 1.4 / 0.7 + 1e-9
    )


# -- another input size ------------------------------------------------------------------


def test_a_224_cache_trains_exports_and_serves_224_crops(tmp_path: Path) -> None:
    """Input size flows from the cache through the checkpoint and the manifest to the
    server's aligner: 14×14 descriptor maps, 56×56 disparity, 224² crops."""
    from ispa_pose.model_set import ModelSet
    from ispa_train import onnx_export as E

    root = tmp_path / "cache"
    root.mkdir()
    write_cache(root, 0, "chair", size=224)
    ckpt = T.train(config(root, tmp_path / "run", steps=2, val_every=2))
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["config"]["input_size"] == 224
    assert state["heads"]["pose.inception.b1.0.weight"].shape[1] == 14 * 14
    manifest = E.export(ckpt, tmp_path / "models")
    assert manifest["input_size"] == 224 and manifest["disparity"]["size"] == 56
    assert manifest["networks"]["correspondence"]["inputs"]["image"] == ["batch", 3, 224, 224]
    assert manifest["networks"]["pose"]["inputs"]["alpha_b"] == ["batch", 1, 14, 14]
    models = ModelSet.load(tmp_path / "models", threads=1)
    aligner = models.aligner()
    assert aligner.input_size == 224
    rgb = np.random.default_rng(0).integers(0, 256, (120, 90, 3), dtype=np.uint8)
    pf = aligner.photo_features(rgb)
    assert pf.descriptors.shape == (1, 64, 14, 14) and pf.features.shape == (1, 112, 14, 14)
    assert pf.matrix[0, 0] == pytest.approx(224 / (120 * 1.16))  # the crop maps to 224²


def test_caches_of_different_input_sizes_cannot_be_pooled(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    write_cache(a, 0, "chair")  # predates the field: 160
    write_cache(b, 0, "chair", size=224)
    assert T.caches_input_size([str(a)], ("chair",)) == 160
    assert T.caches_input_size([str(b)], ("chair",)) == 224
    with pytest.raises(ValueError, match="different input sizes"):
        T.caches_input_size([str(a), str(b)], ("chair",))


def test_dataset_refuses_to_add_another_input_size_to_a_cache(tmp_path: Path) -> None:
    write_cache(tmp_path, 0, "chair")  # a 160² cache (size not recorded)
    templates = Path(__file__).resolve().parents[2] / "templates"
    args = ["--category", "chair", "--cache", str(tmp_path), "--templates", str(templates)]
    with pytest.raises(SystemExit, match="made for a 160² input, asked for 224²"):
        D.main([*args, "--input-size", "224"])
    with pytest.raises(SystemExit):  # argparse: not a multiple of 16
        D.main([*args, "--input-size", "200"])


def test_a_lite2_cache_trains_exports_and_serves_120_channel_features(tmp_path: Path) -> None:
    """The trunk flows from the cache through the checkpoint and the manifest to the
    server: the exported correspondence network is Lite2's, its features 120 channels."""
    from ispa_pose.model_set import ModelSet
    from ispa_train import onnx_export as E

    root = tmp_path / "cache"
    root.mkdir()
    write_cache(root, 0, "chair", trunk="lite2")
    ckpt = T.train(config(root, tmp_path / "run", steps=2, val_every=2))
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["config"]["trunk"] == "lite2"
    assert state["heads"]["coarse.body.0.0.weight"].shape[1] == 120
    manifest = E.export(ckpt, tmp_path / "models")
    assert manifest["networks"]["coarse"]["inputs"]["features"] == ["batch", 120, 10, 10]
    assert manifest["backbone"].startswith("EfficientNet-Lite2 (ImageNet")
    models = ModelSet.load(tmp_path / "models", threads=1)
    rgb = np.random.default_rng(0).integers(0, 256, (120, 90, 3), dtype=np.uint8)
    pf = models.aligner().photo_features(rgb)
    assert pf.features.shape == (1, 120, 10, 10)
    # The exported trunk computes what the dataset's cached Lite2 features are.
    x = np.random.default_rng(1).normal(size=(3, 160, 160)).astype(np.float32)
    cached = D.TrunkRunner(trunk_name="lite2")([x]).astype(np.float32)
    import onnxruntime as ort

    sess = ort.InferenceSession(str(tmp_path / "models" / "correspondence.onnx"))
    served = sess.run(["features"], {"image": x[None]})[0]
    np.testing.assert_allclose(served, cached, atol=0.05, rtol=0.01)  # float16 in the cache


def test_caches_of_different_trunks_cannot_be_pooled(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    write_cache(a, 0, "chair")  # predates the field: Lite0
    write_cache(b, 0, "chair", trunk="lite2")
    assert T.caches_trunk([str(a)], ("chair",)) == "lite0"
    assert T.caches_trunk([str(b)], ("chair",)) == "lite2"
    with pytest.raises(ValueError, match="different trunks"):
        T.caches_trunk([str(a), str(b)], ("chair",))


def test_dataset_refuses_to_add_another_trunk_to_a_cache(tmp_path: Path) -> None:
    write_cache(tmp_path, 0, "chair")  # a Lite0 cache (trunk not recorded)
    templates = Path(__file__).resolve().parents[2] / "templates"
    args = ["--category", "chair", "--cache", str(tmp_path), "--templates", str(templates)]
    with pytest.raises(SystemExit, match="from the lite0 trunk, asked for lite2"):
        D.main([*args, "--trunk", "lite2"])


def test_a_lite2_cache_below_its_tuned_block_tunes_lite2s_last_block(tmp_path: Path) -> None:
    """--tune-trunk on Lite2 features: the cache holds 14 of its 15 blocks, the tuned block
    is Lite2's last (120 → 120 channels), and the export puts it on top of Lite2's 14."""
    from ispa_train import onnx_export as E

    root = tmp_path / "below"
    root.mkdir()
    write_cache(root, 0, "chair", trunk="lite2")
    with np.load(root / "chair.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["feature_blocks"] = np.asarray(N.TRUNKS["lite2"].blocks - N.TUNED_BLOCKS)  # 14
    np.savez(root / "chair.npz", **arrays)
    with pytest.raises(ValueError, match="14 trunk blocks"):  # not for the untuned heads
        T.PairSource(T.TrainConfig(categories=("chair",), cache=str(root), trunk="lite2"))
    ckpt = T.train(config(root, tmp_path / "run", steps=2, val_every=2, tune_trunk=True))
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["config"]["trunk"] == "lite2"
    assert state["heads"]["trunk_top.0._project_conv.weight"].shape[0] == 120
    heads = T.Heads(True, trunk="lite2")
    heads.load_state_dict(state["heads"])
    trunk = E.specs(heads)["correspondence"][0].trunk  # type: ignore[union-attr]
    assert len(trunk.blocks) == 15 and trunk.blocks[-1] is heads.trunk_top[0]  # type: ignore[index]


def test_resuming_a_checkpoint_of_another_trunk_is_refused(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    write_cache(a, 0, "chair")
    write_cache(b, 0, "chair", trunk="lite2")
    T.train(config(a, tmp_path / "run", steps=1, val_every=1))
    with pytest.raises(
        ValueError, match="trained on lite0 features at 160², the caches hold lite2"
    ):
        T.train(config(b, tmp_path / "run", steps=2, val_every=2))


def test_scorer_groups_hold_one_aligned_view_then_turned_ones(cache: Path) -> None:
    src = T.PairSource(T.TrainConfig(categories=("chair",), cache=str(cache)))
    g = src.sample_groups(np.random.default_rng(6), 64)
    k = T.SCORER_CANDIDATES
    assert g["fa"].shape[0] == g["fb"].shape[0] == 64 * k
    d = np.abs(g["delta_az"].numpy().reshape(64, k))
    half_step = 1.25 + 1e-4  # the grid's azimuth step is 2.5°
    assert d[:, 0].max() <= 7.5 + half_step
    assert d[:, 1:].min() >= 25.0 - half_step
    # Every group is one photo (the same features K times), and the turns cover 90° and 180°.
    fa = g["fa"].reshape(64, k, -1)
    assert torch.equal(fa[:, :1].expand_as(fa), fa)
    assert (np.abs(d[:, 1:] - 180) < 15 + half_step).mean() > 0.2
    assert (np.abs(d[:, 1:] - 90) < 15 + half_step).mean() > 0.2


def test_a_scorer_branch_trained_listwise_exports_and_ranks_like_torch(
    cache: Path, tmp_path: Path
) -> None:
    """--scorer-branch --scorer-groups: the scorer is its own branch (CNN_R's Δ outputs do
    not depend on it), the listwise loss trains it, and pose.onnx's ``aligned`` is it."""
    import onnxruntime as ort

    from ispa_train import onnx_export as E

    cfg = config(cache, tmp_path / "run", steps=2, val_every=2, scorer_branch=True, scorer_groups=2)
    before = T.Heads(scorer_branch=True).state_dict()
    ckpt = T.train(cfg)
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["config"]["scorer_branch"] and state["config"]["scorer_groups"] == 2
    assert "pose.aligned.weight" not in state["heads"]  # no linear scorer on CNN_R's feature
    branch = [k for k in state["heads"] if k.startswith("pose.aligned.")]
    assert branch and all(not torch.equal(state["heads"][k], before[k]) for k in branch[-2:])
    assert 0 <= state["config"]["history"][-1]["val_scorer_top1_of_8"] <= 1
    # One step with and without the groups (the same pairs, the same dropout: the groups
    # are drawn after them): the listwise loss is what moves the branch differently.
    one = {
        n: torch.load(
            T.train(config(cache, tmp_path / n, steps=1, val_every=1, scorer_branch=True, **kw)),
            map_location="cpu",
            weights_only=False,
        )["heads"]
        for n, kw in (("with", {"scorer_groups": 2}), ("without", {}))
    }
    assert any(not torch.equal(one["with"][k], one["without"][k]) for k in branch)
    assert torch.equal(
        one["with"]["coarse.heads.0.weight"], one["without"]["coarse.heads.0.weight"]
    )
    heads = T.Heads(scorer_branch=True)
    heads.load_state_dict(state["heads"])
    heads.eval()
    src = T.PairSource(cfg)
    g = src.sample_groups(np.random.default_rng(0), 2)
    with torch.no_grad():
        want = T.scorer_group_logits(heads, g).numpy()
        # CNN_R's Δ logits do not move when only the branch's last layer changes.
        da, db = heads.descriptor(g["fa"]), heads.descriptor(g["fb"])
        inputs = (da, db, g["alpha_b"], heads.disparity(g["disp_b"]))
        az = heads.pose(*inputs)[0]
        heads.pose.aligned[-1].bias += 1.0  # type: ignore[index]
        az2, *_, aligned2 = heads.pose(*inputs)
        heads.pose.aligned[-1].bias -= 1.0  # type: ignore[index]
    assert torch.equal(az, az2) and np.allclose(aligned2.numpy().ravel(), want.ravel() + 1.0)
    E.export(ckpt, tmp_path / "models")
    sess = ort.InferenceSession(str(tmp_path / "models" / "pose.onnx"))
    feeds = dict(zip([i.name for i in sess.get_inputs()], (x.numpy() for x in inputs), strict=True))
    got = sess.run(["aligned"], feeds)[0].reshape(2, T.SCORER_CANDIDATES)
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_resuming_without_the_scorer_branch_it_was_trained_with_is_refused(
    cache: Path, tmp_path: Path
) -> None:
    T.train(config(cache, tmp_path / "run", steps=1, val_every=1, scorer_branch=True))
    with pytest.raises(ValueError, match="scorer branch"):
        T.train(config(cache, tmp_path / "run", steps=2, val_every=2))


# -- the loop on the grid, mined scorer groups, a model set trained further ----------------


class GridHeads(torch.nn.Module):
    """Stand-in heads whose loop on the test cache's grid is known in advance.

    CNN_G ranks the 16 sectors from ``first_sector`` on; CNN_R reads the rendered view's
    azimuth index from the planted codes and predicts Δ = ``goal(photo) − rendered``, or
    ``step`` degrees every time where ``step`` is set; the scorer's logit is minus the
    rendered view's azimuth distance from ``liked(photo)``.
    """

    def __init__(self, photo_vp: np.ndarray, turn: float = 0.0, step: float | None = None):
        super().__init__()
        self.photo_vp, self.turn, self.step = photo_vp, turn, step
        self.first_sector = 0

    def features(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return a, b

    def descriptor(self, f: torch.Tensor) -> torch.Tensor:
        return f[:, :2, :1, :1].clone()  # the codes: photo index / azimuth index

    def disparity(self, d: torch.Tensor) -> torch.Tensor:
        return d

    def coarse(self, fa: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        az = -((torch.arange(16) - self.first_sector) % 16).float().expand(len(fa), 16)
        return az.clone(), torch.zeros(len(fa), 7)

    def pose(
        self, da: torch.Tensor, db: torch.Tensor, *_: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        photo = da[:, 0, 0, 0].long().numpy()
        rendered = T.GRID_AZ[db[:, 0, 0, 0].long().numpy()]
        goal = np.asarray(wrap_angle(self.photo_vp[photo, 0] + self.turn))
        d = (
            np.asarray(wrap_angle(goal - rendered))
            if self.step is None
            else np.full(len(photo), self.step)
        )
        logits = torch.from_numpy(np.log(AZIMUTH_BINS.soft_labels(d, 1.0) + 1e-9))
        liked = -np.abs(np.asarray(wrap_angle(goal - rendered)))
        zeros = torch.zeros(len(photo), ELEVATION_BINS.n)
        zeros[:, ELEVATION_BINS.n // 2] = 10.0  # Δφ ≈ 0
        return logits, zeros, zeros, zeros, torch.from_numpy(liked).float()[:, None]


def category_source(cache: Path, category: str = "chair") -> T.PairSource:
    return T.PairSource(T.TrainConfig(categories=(category,), cache=str(cache)))


def test_the_loop_on_the_grid_ends_where_cnn_r_leads_every_start(cache: Path) -> None:
    from ispa_train.mining import refine_on_grid

    cat = category_source(cache).cats[0]
    photos = np.arange(12)
    heads = GridHeads(cat["photo_vp"], turn=90.0)
    last, logit = refine_on_grid(heads, cat, photos, 4)
    want = np.asarray(wrap_angle(cat["photo_vp"][photos, 0] + 90.0))
    got = cat["grid_vp"][last, 0]
    assert last.shape == (12, 4)
    # Every start is led to the goal (within a grid step: Δ's bins and the grid's
    # snapping): the first step is free, the later ones are small.
    assert np.abs(np.asarray(wrap_angle(got - want[:, None]))).max() <= 2.5 + 1e-4
    assert np.allclose(logit, -np.abs(np.asarray(wrap_angle(want[:, None] - got))))


def test_the_loop_on_the_grid_refuses_a_later_step_beyond_max_jump(cache: Path) -> None:
    from ispa_train.mining import refine_on_grid

    cat = category_source(cache).cats[0]
    heads = GridHeads(cat["photo_vp"], step=60.0)  # 60° every time: the second is refused
    last, _ = refine_on_grid(heads, cat, np.arange(5), 3, max_jump=45.0)
    starts = -180.0 + 22.5 * (np.arange(3) + 0.5)  # CNN_G's top three sectors' centres
    np.testing.assert_allclose(
        cat["grid_vp"][last[0], 0], T.GRID_AZ[T.grid_index(starts, 0.0) % N_AZ]
    )
    last, _ = refine_on_grid(heads, cat, np.arange(5), 3, iterations=2, max_jump=90.0)
    first = cat["grid_vp"][T.grid_index(starts, 0.0), 0]  # the views the starts rendered
    turned = np.asarray(wrap_angle(cat["grid_vp"][last[0], 0] - first))
    assert np.abs(turned - 60.0).max() <= 2.5 + 1e-4  # the second view, 60° on


def test_mined_groups_take_the_loops_wrong_ends_as_negatives(cache: Path) -> None:
    src = category_source(cache)
    cat = src.cats[0]
    heads = GridHeads(cat["photo_vp"], turn=90.0)  # every start ends 90° off
    g = src.sample_groups(np.random.default_rng(3), 16, mined_by=heads)
    k = T.SCORER_CANDIDATES
    d = np.asarray(g["delta_az"].numpy().reshape(16, k))
    mined = g["mined"].numpy().reshape(16, k).astype(bool)
    assert not mined[:, 0].any() and (mined.sum(1) == 1).all()  # one distinct wrong end
    assert np.abs(np.asarray(wrap_angle(d[mined] + 90.0))).max() <= 2.5 + 1e-4
    assert np.abs(d[:, 0]).max() <= 7.5 + 1.25 + 1e-4  # the aligned view stays first
    # Where the loop ends right, nothing is mined and the turned views stay.
    g = src.sample_groups(np.random.default_rng(3), 16, mined_by=GridHeads(cat["photo_vp"]))
    assert not g["mined"].numpy().any()


def test_scorer_groups_never_hold_a_turn_the_templates_symmetry_makes_aligned(
    tmp_path: Path,
) -> None:
    write_cache(tmp_path, 0, "diningtable")
    src = category_source(tmp_path, "diningtable")
    g = src.sample_groups(np.random.default_rng(5), 64)
    d = np.abs(np.asarray(wrap_angle(g["delta_az"].numpy().reshape(64, -1))))[:, 1:]
    assert (np.minimum(d, 180.0 - d) >= 25.0 - 1.25 - 1e-4).all()
    # A chair keeps its half-turns (its template has no symmetry).
    write_cache(tmp_path, 0, "chair")
    d = np.abs(
        category_source(tmp_path).sample_groups(np.random.default_rng(5), 64)["delta_az"].numpy()
    )
    assert (np.abs(d - 180.0) < 15.0).mean() > 0.1


def test_validation_replays_the_choice_among_refined_hypotheses(cache: Path) -> None:
    src = category_source(cache)
    cat = src.cats[0]
    right = T.validate_choice(GridHeads(cat["photo_vp"]), src, per_category=8)  # type: ignore[arg-type]
    assert right == {
        "val_choice_k2": 1.0,
        "val_choice_k8": 1.0,
        "val_oracle_k2": 1.0,
        "val_oracle_k8": 1.0,
    }
    wrong = T.validate_choice(GridHeads(cat["photo_vp"], turn=90.0), src, per_category=8)  # type: ignore[arg-type]
    assert wrong["val_oracle_k8"] == 0.0 and wrong["val_choice_k8"] == 0.0


@pytest.fixture(scope="module")
def model_set(cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny trained set (2 steps on the test cache), exported as the server loads it."""
    from ispa_train import onnx_export as E

    root = tmp_path_factory.mktemp("set")
    ckpt = T.train(config(cache, root / "run", steps=2, val_every=2))
    E.export(ckpt, root / "models")
    return root / "models"


def test_a_model_set_loads_back_into_heads_that_reproduce_its_networks(model_set: Path) -> None:
    import onnxruntime as ort

    from ispa_train.onnx_import import heads_from_model_set

    heads = heads_from_model_set(model_set)
    heads.eval()
    rng = np.random.default_rng(1)
    x = {
        "desc_a": rng.standard_normal((3, N.DESCRIPTOR_DIM, 10, 10)).astype(np.float32),
        "desc_b": rng.standard_normal((3, N.DESCRIPTOR_DIM, 10, 10)).astype(np.float32),
        "alpha_b": (rng.random((3, 1, 10, 10)) > 0.5).astype(np.float32),
        "disparity_features": rng.standard_normal((3, 32, 10, 10)).astype(np.float32),
    }
    got = ort.InferenceSession(str(model_set / "pose.onnx")).run(None, x)
    with torch.no_grad():
        want = heads.pose(*(torch.from_numpy(v) for v in x.values()))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-4)
    feats = np.abs(rng.standard_normal((2, 112, 10, 10))).astype(np.float32)
    got = ort.InferenceSession(str(model_set / "coarse.onnx")).run(None, {"features": feats})
    with torch.no_grad():
        want = heads.coarse(torch.from_numpy(feats))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-4)


def test_loading_a_model_set_checks_what_it_loaded(
    model_set: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ispa_train import onnx_import as I

    real = I._load_part
    monkeypatch.setattr(  # CNN_D left at its random initialization
        I,
        "_load_part",
        lambda m, mod, pre, skip: (
            None if mod.__class__.__name__ == "DisparityNet" else real(m, mod, pre, skip)
        ),
    )
    with pytest.raises(ValueError, match="disparity.onnx's disparity_features differs"):
        I.heads_from_model_set(model_set)


def assert_only_these_outputs_changed(
    before: Path, after: Path, networks: tuple[str, ...], changed: Callable[[str, str], bool]
) -> None:
    """Run both model sets' ``networks`` on the same random inputs: the outputs for which
    ``changed(network, output)`` differ (beyond 1e-3), every other output is equal (1e-4)."""
    import onnxruntime as ort

    rng = np.random.default_rng(2)
    for name in networks:
        a = ort.InferenceSession(str(before / f"{name}.onnx"))
        b = ort.InferenceSession(str(after / f"{name}.onnx"))
        feeds = {
            i.name: np.abs(rng.standard_normal([2, *i.shape[1:]])).astype(np.float32)
            for i in a.get_inputs()
        }
        outs = [o.name for o in a.get_outputs()]
        for o, x, y in zip(outs, a.run(None, feeds), b.run(outs, feeds), strict=True):
            if changed(name, o):
                assert not np.allclose(x, y, atol=1e-3), f"{name}.{o} did not change"
            else:
                np.testing.assert_allclose(x, y, atol=1e-4, err_msg=f"{name}.{o}")


def test_a_model_sets_scorer_retrained_alone_leaves_every_other_output(
    cache: Path, model_set: Path, tmp_path: Path
) -> None:
    """--init-from --scorer-only --scorer-branch --scorer-groups --scorer-mined: only the
    scorer changes; the exported Δ, CNN_G and CNN_D outputs are the model set's."""

    from ispa_train import onnx_export as E

    cfg = config(
        cache, tmp_path / "run", steps=2, val_every=2, init_from=str(model_set),
        scorer_only=True, scorer_branch=True, scorer_groups=2, scorer_mined=True,
    )  # fmt: skip
    ckpt = T.train(cfg)
    E.export(ckpt, tmp_path / "models")
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["config"]["init_from"] == str(model_set) and state["config"]["scorer_only"]
    assert 0 <= state["config"]["history"][-1]["val_choice_k8"] <= 1
    assert_only_these_outputs_changed(
        model_set, tmp_path / "models", ("pose", "coarse", "disparity", "correspondence"),
        changed=lambda name, output: output == "aligned",  # a new scorer
    )  # fmt: skip


def test_cli_scorer_retraining_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[T.TrainConfig] = []
    monkeypatch.setattr(T, "train", seen.append)
    T.main(["--init-from", "models", "--scorer-only", "--scorer-mined", "--scorer-groups", "4"])
    c = seen[0]
    assert (c.init_from, c.scorer_only, c.scorer_mined, c.scorer_groups) == (
        "models",
        True,
        True,
        4,
    )
    T.main([])
    assert (seen[1].init_from, seen[1].scorer_only, seen[1].scorer_mined) == (None, False, False)


def test_a_set_with_a_scorer_branch_loads_only_with_its_branch(cache: Path, tmp_path: Path) -> None:
    from ispa_train import onnx_export as E
    from ispa_train.onnx_import import heads_from_model_set

    ckpt = T.train(config(cache, tmp_path / "run", steps=1, val_every=1, scorer_branch=True))
    E.export(ckpt, tmp_path / "models")
    with pytest.raises(ValueError, match="scorer is a branch of its own"):
        heads_from_model_set(tmp_path / "models")
    heads = heads_from_model_set(tmp_path / "models", scorer_branch=True)  # the branch loads too
    want = torch.load(ckpt, map_location="cpu", weights_only=False)["heads"]
    assert torch.equal(heads.state_dict()["pose.aligned.6.weight"], want["pose.aligned.6.weight"])


def test_a_model_sets_cnn_g_retrained_alone_leaves_every_other_output(
    cache: Path, model_set: Path, tmp_path: Path
) -> None:
    """--init-from --coarse-only --classifier-shift --classifier-dropout: only CNN_G
    changes; the exported pose, direct, CNN_D and descriptor outputs are the model set's."""

    from ispa_train import onnx_export as E

    cfg = config(
        cache, tmp_path / "run", steps=3, val_every=3, init_from=str(model_set),
        coarse_only=True, classifier_shift=1, classifier_dropout=0.3, lr=1e-2, warmup=1,
    )  # fmt: skip
    ckpt = T.train(cfg)
    E.export(ckpt, tmp_path / "models")
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert state["config"]["coarse_only"] and state["config"]["classifier_shift"] == 1
    assert not any(k.startswith("only.") or k.startswith("_only") for k in state["heads"])
    assert_only_these_outputs_changed(
        model_set, tmp_path / "models", ("pose", "coarse", "direct", "disparity", "correspondence"),
        changed=lambda name, output: name == "coarse",  # a new CNN_G
    )  # fmt: skip


def test_classifier_input_rolls_whole_cells_and_is_the_identity_when_off() -> None:
    fa = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).reshape(2, 3, 4, 4)
    assert T.classifier_input(fa, T.TrainConfig()) is fa  # the shipped recipe: untouched
    torch.manual_seed(0)
    seen = set()
    for _ in range(40):
        out = T.classifier_input(fa, T.TrainConfig(classifier_shift=1))
        shifts = [
            (dy, dx)
            for dy in (-1, 0, 1)
            for dx in (-1, 0, 1)
            if torch.equal(out, torch.roll(fa, (dy, dx), (2, 3)))
        ]
        assert len(shifts) == 1  # one roll of the whole batch, by whole cells within ±1
        seen.add(shifts[0])
    assert len(seen) == 9  # every roll within ±1 is drawn
    dropped = T.classifier_input(torch.ones(64, 16, 2, 2), T.TrainConfig(classifier_dropout=0.5))
    per_channel = dropped.amax((2, 3))
    assert set(per_channel.unique().tolist()) == {0.0, 2.0}  # whole channels, rescaled


def test_cli_cnn_g_retraining_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[T.TrainConfig] = []
    monkeypatch.setattr(T, "train", seen.append)
    T.main(["--init-from", "models", "--coarse-only", "--classifier-shift", "1",
            "--classifier-dropout", "0.3"])  # fmt: skip
    c = seen[0]
    assert (c.coarse_only, c.classifier_shift, c.classifier_dropout) == (True, 1, 0.3)
    T.main([])
    assert (seen[1].coarse_only, seen[1].classifier_shift, seen[1].classifier_dropout) == (
        False, 0, 0.0,
    )  # fmt: skip
