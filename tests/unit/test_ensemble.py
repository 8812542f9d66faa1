"""ispa-ensemble: several model sets as one, checked against the members run one by one.

Two untrained exports with different head seeds (same ImageNet trunk) are the members;
the expectations below are computed from each member's own NetworkSet, not from the
ensemble module.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
import onnx  # noqa: E402
import torch  # noqa: E402

from ispa_pose.aligner import softmax  # noqa: E402
from ispa_pose.model_set import ModelSet  # noqa: E402
from ispa_pose.networks import NetworkSet  # noqa: E402
from ispa_train import ensemble as X  # noqa: E402
from ispa_train import onnx_export as E  # noqa: E402

pytestmark = [
    pytest.mark.filterwarnings("ignore:Constant folding:UserWarning"),
    pytest.mark.filterwarnings("ignore:You are using the legacy TorchScript:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:The feature will be removed:DeprecationWarning"),
]


@pytest.fixture(scope="module")
def members(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    out = []
    for seed in (0, 1):
        d = tmp_path_factory.mktemp(f"member{seed}")
        torch.manual_seed(seed)
        E.export(None, d)
        out.append(d)
    return out[0], out[1]


@pytest.fixture(scope="module")
def combined(members: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ensemble")
    X.ensemble(list(members), out)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _photo_inputs(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    image = rng.standard_normal((1, 3, 160, 160)).astype(np.float32)
    disparity = rng.standard_normal((1, 2, 40, 40)).astype(np.float32)
    return image, disparity


def test_the_ensemble_is_a_model_set_the_server_loads(
    combined: Path, members: tuple[Path, Path]
) -> None:
    ms = ModelSet.load(combined, threads=1)  # sha256 of every file checked
    member = NetworkSet(members[0], threads=1)
    assert ms.networks.names == member.names
    m = json.loads((combined / "manifest.json").read_text())
    assert [e["source"] for e in m["ensemble"]["members"]] == [str(p) for p in members]
    assert m["bins"] == member.manifest.raw["bins"]
    for e in [*m["networks"].values(), *m["baselines"].values()]:
        assert 0 <= e["parity_max_abs_diff"] < X.PARITY_TOLERANCE
    assert ms.manifest.tilt_sign == 1.0


def test_features_are_the_members_side_by_side_and_classifiers_their_mean(
    combined: Path, members: tuple[Path, Path]
) -> None:
    ens = NetworkSet(combined, threads=1)
    nets = [NetworkSet(p, threads=1) for p in members]
    image, disparity = _photo_inputs()
    outs = [n.run("correspondence", {"image": image}) for n in nets]
    got = ens.run("correspondence", {"image": image})
    for key in ("descriptors", "features"):
        want = np.concatenate([o[key] for o in outs], axis=1)
        np.testing.assert_allclose(got[key], want, atol=1e-4)
    # The two heads differ, or this test could not tell a mean from one member.
    assert np.abs(outs[0]["descriptors"] - outs[1]["descriptors"]).max() > 1e-2

    coarse = [n.run("coarse", {"features": o["features"]}) for n, o in zip(nets, outs, strict=True)]
    ec = ens.run("coarse", {"features": got["features"]})
    for key in ("azimuth", "elevation"):
        mean = np.mean([softmax(c[key]) for c in coarse], axis=0)
        np.testing.assert_allclose(softmax(ec[key]), mean, atol=1e-5)

    d = [n.run("disparity", {"disparity": disparity})["disparity_features"] for n in nets]
    ed = ens.run("disparity", {"disparity": disparity})["disparity_features"]
    np.testing.assert_allclose(ed, np.concatenate(d, axis=1), atol=1e-5)

    alpha = np.ones((1, 1, 10, 10), np.float32)
    pose = [
        n.run("pose", {"desc_a": o["descriptors"], "desc_b": o["descriptors"][:, ::-1].copy(),
                       "alpha_b": alpha, "disparity_features": f})
        for n, o, f in zip(nets, outs, d, strict=True)
    ]  # fmt: skip
    ep = ens.run("pose", {"desc_a": got["descriptors"],
                          "desc_b": np.concatenate([o["descriptors"][:, ::-1] for o in outs], axis=1),
                          "alpha_b": alpha, "disparity_features": ed})  # fmt: skip
    for key in ("d_azimuth", "d_elevation", "d_tilt", "azimuth"):
        mean = np.mean([softmax(p[key]) for p in pose], axis=0)
        np.testing.assert_allclose(softmax(ep[key]), mean, atol=1e-5)
    np.testing.assert_allclose(
        ep["aligned"], np.mean([p["aligned"] for p in pose], axis=0), atol=1e-5
    )


def test_the_shared_trunk_is_computed_once(combined: Path, members: tuple[Path, Path]) -> None:
    def convs(path: Path, under: str = "") -> int:
        nodes = onnx.load(str(path / "correspondence.onnx")).graph.node
        return sum(n.op_type == "Conv" and n.name.startswith(under) for n in nodes)

    trunk = convs(members[0], "/trunk/")  # the frozen ImageNet layers, the same in both
    assert 0 < trunk < convs(members[0])
    assert convs(combined) == 2 * convs(members[0]) - trunk


def test_a_member_with_the_old_tilt_sign_is_converted(
    members: tuple[Path, Path], tmp_path: Path
) -> None:
    old = _copy(members[0], tmp_path / "old")
    m = json.loads((old / "manifest.json").read_text())
    del m["viewpoint_convention"]
    (old / "manifest.json").write_text(json.dumps(m))
    X.ensemble([old, old], tmp_path / "ens")
    ms_old, ms_ens = ModelSet.load(old, threads=1), ModelSet.load(tmp_path / "ens", threads=1)
    assert ms_old.manifest.tilt_sign == -1.0 and ms_ens.manifest.tilt_sign == 1.0
    a_old, a_ens = ms_old.aligner(), ms_ens.aligner()
    image, disparity = _photo_inputs(5)
    o, e = a_old.siamese(image[0]), a_ens.siamese(image[0])
    alpha = np.ones((1, 1, 10, 10), np.float32)
    rng = np.random.default_rng(1)
    desc_b = rng.standard_normal(o["descriptors"].shape).astype(np.float32)
    delta_old, conf_old = a_old.cnn_r(o["descriptors"], desc_b, alpha, a_old.cnn_d(disparity[0]))
    delta_ens, conf_ens = a_ens.cnn_r(
        e["descriptors"], np.concatenate([desc_b, desc_b], 1), alpha, a_ens.cnn_d(disparity[0])
    )
    np.testing.assert_allclose(delta_ens, delta_old, atol=1e-3)
    assert abs(delta_old[2]) > 0.01  # a tilt to get wrong
    assert conf_ens == pytest.approx(conf_old, abs=1e-5)
    # The direct classifier's tilt classes (−30° … 30°) are reversed too.
    d_old = ms_old.networks.run("direct", {"features": o["features"]})["tilt"]
    d_ens = ms_ens.networks.run("direct", {"features": e["features"]})["tilt"]
    np.testing.assert_allclose(softmax(d_ens), softmax(d_old)[:, ::-1], atol=1e-5)


def test_the_scorer_is_the_mean_of_the_members_that_have_one(
    members: tuple[Path, Path], tmp_path: Path
) -> None:
    bare = _copy(members[1], tmp_path / "bare")
    model = onnx.load(str(bare / "pose.onnx"))
    (keep,) = [i for i, o in enumerate(model.graph.output) if o.name == "aligned"]
    del model.graph.output[keep]
    onnx.save(model, str(bare / "pose.onnx"))
    m = json.loads((bare / "manifest.json").read_text())
    m["networks"]["pose"]["outputs"].remove("aligned")
    m["networks"]["pose"]["sha256"] = X.sha256(bare / "pose.onnx")
    (bare / "manifest.json").write_text(json.dumps(m))
    X.ensemble([bare, members[0]], tmp_path / "ens")
    ens, with_scorer = NetworkSet(tmp_path / "ens", threads=1), NetworkSet(members[0], threads=1)
    rng = np.random.default_rng(2)
    desc = rng.standard_normal((1, 64, 10, 10)).astype(np.float32)
    feats = rng.standard_normal((1, 32, 10, 10)).astype(np.float32)
    alpha = np.ones((1, 1, 10, 10), np.float32)
    got = ens.run("pose", {"desc_a": np.concatenate([desc, desc], 1), "desc_b": np.concatenate([desc, desc], 1),
                           "alpha_b": alpha, "disparity_features": np.concatenate([feats, feats], 1)})  # fmt: skip
    want = with_scorer.run(
        "pose", {"desc_a": desc, "desc_b": desc, "alpha_b": alpha, "disparity_features": feats}
    )
    np.testing.assert_allclose(got["aligned"], want["aligned"], atol=1e-5)


def test_members_that_cannot_be_combined_are_refused(
    members: tuple[Path, Path], tmp_path: Path
) -> None:
    with pytest.raises(X.EnsembleError, match="at least two"):
        X.ensemble([members[0]], tmp_path / "one")
    other = _copy(members[1], tmp_path / "other")
    m = json.loads((other / "manifest.json").read_text())
    m["bins"]["azimuth"]["n"] = 60
    (other / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(X.EnsembleError, match="bins"):
        X.ensemble([members[0], other], tmp_path / "ens")
    assert not (tmp_path / "ens").exists()


def test_an_ensemble_written_over_a_model_set_drops_its_stale_reliability(
    members: tuple[Path, Path], tmp_path: Path
) -> None:
    """The folder's reliability.json was fitted for the networks the ensemble replaces: it
    goes (the server would refuse it), and the new set loads without one."""
    from ispa_pose.reliability import RELIABILITY_FILE, Reliability

    out = _copy(members[0], tmp_path / "out")
    digests = NetworkSet(out, threads=1).manifest.network_digests
    Reliability((1.0, 0.0, 0.0), 0.0, 30.0, digests).save(out)
    assert ModelSet.load(out, threads=1).reliability is not None
    X.ensemble(list(members), out)
    assert not (out / RELIABILITY_FILE).exists()
    assert ModelSet.load(out, threads=1).reliability is None
