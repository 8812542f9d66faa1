"""The reliability model: its signals, its file, and the lab's fit and measures."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ispa_lab import reliability as lab
from ispa_pose.geometry import Viewpoint
from ispa_pose.reliability import (
    FEATURES,
    Reliability,
    discard_stale,
    signals,
    support,
)

ROOT = Path(__file__).resolve().parents[2]
TEMPLATES = ROOT / "templates"
NETS = {"pose": "ab12", "direct": "cd34"}


def _peak(n: int, azimuth: float) -> np.ndarray:
    """n equal azimuth classes from −180° with all mass in the class holding ``azimuth``."""
    p = np.zeros(n)
    p[int((azimuth + 180.0) // (360.0 / n)) % n] = 1.0
    return p


def test_support_counts_the_classes_near_the_answer_modulo_symmetry() -> None:
    uniform = np.full(360, 1 / 360)
    assert support(uniform, 0.0, 1, 15.0) == pytest.approx(30 / 360)
    assert support(uniform, 0.0, 2, 15.0) == pytest.approx(60 / 360)  # both halves
    assert support(_peak(360, 100.0), 90.0, 1, 15.0) == 1.0
    assert support(_peak(360, 120.0), 90.0, 1, 15.0) == 0.0
    assert support(_peak(360, -80.0), 90.0, 2, 15.0) == 1.0  # 170° off: a half-turn + 10°
    sectors = _peak(16, 30.0)  # sector 9, centred at 33.75°
    assert support(sectors, 56.0, 1, 22.5) == 1.0 and support(sectors, 57.0, 1, 22.5) == 0.0
    assert support(np.full(16, 1 / 16), 11.25, 1, 22.5) == pytest.approx(3 / 16)  # on a centre
    assert support(np.full(16, 1 / 16), 0.0, 0, 22.5) == pytest.approx(1.0)  # continuous


def test_signals_clip_the_score() -> None:
    d, c = _peak(360, 40.0), _peak(16, 40.0)
    logit, ds, cs = signals(Viewpoint(45.0, 10.0, 0.0), 0.5, d, c, 1)
    assert logit == pytest.approx(0.0) and ds == 1.0 and cs == 1.0
    logit, ds, cs = signals(Viewpoint(-135.0, 10.0, 0.0), 1.0, d, c, 1)
    assert math.isfinite(logit) and logit > 9 and ds == 0.0 and cs == 0.0
    assert signals(Viewpoint(-135.0, 10.0, 0.0), 0.0, d, c, 2)[1:] == [1.0, 1.0]


def test_weights_one_and_zero_give_back_the_score() -> None:
    """σ(logit s) = s: the score signal enters the model as its logit."""
    m = Reliability((1.0, 0.0, 0.0), 0.0, 30.0, NETS)
    d, c = _peak(360, 170.0), _peak(16, 170.0)
    for s in (0.05, 0.3, 0.8):
        assert m(Viewpoint(10.0, 0.0, 0.0), s, d, c, 1) == pytest.approx(s)
    m = Reliability((0.0, -2.0, 1.0), 1.0, 30.0, NETS)
    assert m.probability([0.0, 1.0, 0.5]) == pytest.approx(1 / (1 + math.exp(0.5)))
    assert Reliability((0.0, 0.0, 0.0), -1000.0, 30.0, NETS).probability([0, 0, 0]) == 0.0


def test_the_file_round_trips_and_a_folder_without_it_has_none(tmp_path: Path) -> None:
    assert Reliability.load(tmp_path) is None
    m = Reliability((0.25, -2.0, 1.0), 1.5, 30.0, NETS, fitted_on="test")
    m.save(tmp_path)
    assert Reliability.load(tmp_path) == m


@pytest.mark.parametrize(
    "raw, what",
    [
        ([], "JSON object"),
        ({"features": ["score"], "weights": [1], "bias": 0, "criterion_deg": 30}, "features"),
        ({"features": list(FEATURES), "weights": [1], "bias": 0, "criterion_deg": 30}, "3 weights"),
        ({"features": list(FEATURES), "weights": [1, 1, "x"], "bias": 0, "criterion_deg": 30}, "numeric"),
        ({"features": list(FEATURES), "weights": [1, 1, 1], "criterion_deg": 30}, "numeric"),
        ({"features": list(FEATURES), "weights": [1, 1, float("nan")], "bias": 0, "criterion_deg": 30}, "finite"),
        ({"features": list(FEATURES), "weights": [1, 1, 1], "bias": 0, "criterion_deg": 0}, "criterion_deg"),
        ({"features": list(FEATURES), "weights": [1, 1, 1], "bias": 0, "criterion_deg": 30}, "networks"),
    ],
)  # fmt: skip
def test_a_malformed_file_is_refused_with_what_is_wrong(
    tmp_path: Path, raw: object, what: str
) -> None:
    (tmp_path / "reliability.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=what):
        Reliability.load(tmp_path)


def test_a_model_fitted_for_other_networks_is_refused() -> None:
    m = Reliability((1.0, -1.0, 1.0), 0.0, 30.0, NETS)
    m.check(dict(NETS))
    with pytest.raises(ValueError, match=r"fitted for other networks \(direct differ\)"):
        m.check({**NETS, "direct": "ee"})
    with pytest.raises(ValueError, match="coarse"):
        m.check({**NETS, "coarse": "ff"})


def test_a_file_that_is_not_json_is_refused(tmp_path: Path) -> None:
    (tmp_path / "reliability.json").write_text("{weights")
    with pytest.raises(ValueError, match="not JSON"):
        Reliability.load(tmp_path)


def test_the_fit_recovers_the_model_that_drew_the_answers() -> None:
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(0.0, 2.0, 20000), rng.uniform(0.0, 1.0, (20000, 2))])
    w_true, b_true = np.array([0.4, 3.0, -1.0]), -0.5
    p = 1 / (1 + np.exp(-(x @ w_true + b_true)))
    right = rng.uniform(size=len(p)) < p
    w, b = lab.fit(x, right, l2=0.0)
    assert np.allclose(w, w_true, atol=0.15) and b == pytest.approx(b_true, abs=0.15)


def test_auroc_counts_pairs_and_ties() -> None:
    rng = np.random.default_rng(1)
    conf = rng.integers(0, 5, 300).astype(float)
    right = rng.uniform(size=300) < 0.6
    pos, neg = conf[right], conf[~right]
    brute = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (
        len(pos) * len(neg)
    )
    assert lab.auroc(conf, right) == pytest.approx(brute)
    assert lab.auroc(conf, np.ones(300, bool)) is None


def test_calibration_error_and_kept_accuracy() -> None:
    rng = np.random.default_rng(2)
    p = rng.uniform(size=50000)
    honest = rng.uniform(size=p.size) < p
    assert lab.calibration_error(p, honest) < 0.01
    overconfident = rng.uniform(size=p.size) < 0.5
    assert lab.calibration_error(p, overconfident) > 0.2
    conf = np.array([0.9, 0.8, 0.7, 0.1])
    right = np.array([True, True, False, False])
    assert lab.kept_accuracy(conf, right, 0.5) == 1.0
    assert lab.kept_accuracy(conf, right, 0.75) == pytest.approx(2 / 3)


def _record(
    category: str, truth: float, final: float, k1: float, direct: float, scores, models="models"
) -> dict:
    """A record whose classifiers put all their mass at ``direct``."""

    def v(az: float) -> list[float]:
        return [az, 10.0, 0.0]

    return {"category": category, "truth": v(truth), "final": v(final), "final_k1": v(k1),
            "direct_azimuth_p": _peak(360, direct).tolist(),
            "coarse_azimuth_p": _peak(16, direct).tolist(),
            "scores": list(scores), "models": str(models)}  # fmt: skip


def test_records_give_the_k_and_the_single_hypothesis_answer(tmp_path: Path) -> None:
    recs = [
        _record("chair", 0.0, 10.0, 100.0, 5.0, (0.4, 0.9)),  # k right, k1 wrong
        _record("diningtable", 0.0, 175.0, 175.0, 0.0, (0.7,)),  # right modulo 180°
    ]
    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    rows = lab.read_rows([path], 30.0, lab.symmetries(TEMPLATES))
    assert rows.answers.tolist() == ["k", "k1", "k", "k1"]
    assert rows.right.tolist() == [True, False, True, True]
    assert rows.score.tolist() == [0.9, 0.4, 0.7, 0.7]
    assert rows.x[0][1] == 1.0 and rows.x[1][1] == 0.0  # the direct class backs k, not k1
    assert rows.x[2][1] == 1.0  # the table's answer modulo 180°
    path.write_text(json.dumps({**recs[0], "direct_azimuth_p": []}) + "\n")
    with pytest.raises(ValueError, match="azimuth probabilities"):
        lab.read_rows([path], 30.0, lab.symmetries(TEMPLATES))


def test_fit_and_report_from_the_command_line(tmp_path: Path, capsys) -> None:
    models = tmp_path / "models"
    models.mkdir()
    (models / "manifest.json").write_text((ROOT / "models" / "manifest.json").read_text())
    rng = np.random.default_rng(3)
    recs = []
    for _ in range(400):  # the classifiers back right answers, wrong ones less often
        right = rng.uniform() < 0.7
        err = rng.uniform(0, 20) if right else rng.uniform(40, 180)
        gap = rng.uniform(0, 10) if right or rng.uniform() < 0.3 else rng.uniform(30, 180)
        score = (rng.uniform(0.2, 0.9),)
        recs.append(_record("sofa", 0.0, err, err, err + gap, score, models=models))
    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    common = ["--models", str(models), "--templates", str(TEMPLATES)]
    lab.main(["fit", str(path), *common])
    model = Reliability.load(models)
    assert model is not None and model.weights[1] + model.weights[2] > 0  # backed: reliable
    assert "800 answers" in model.fitted_on
    manifest = json.loads((models / "manifest.json").read_text())
    assert model.networks["pose"] == manifest["networks"]["pose"]["sha256"]
    assert model.networks["direct"] == manifest["baselines"]["direct"]["sha256"]
    rep_path = tmp_path / "rep.json"
    lab.main(["report", str(path), "--json", str(rep_path), *common])
    rep = json.loads(rep_path.read_text())
    assert rep["k"]["pooled"]["auroc"] > 0.75 and rep["k"]["pooled"]["count"] == 400
    assert "| k | sofa | 400 |" in capsys.readouterr().out
    other = tmp_path / "other.jsonl"  # another model set's records cannot fit this one's
    other.write_text(json.dumps(_record("sofa", 0, 0, 0, 0, (0.5,), models=tmp_path)) + "\n")
    with pytest.raises(SystemExit):
        lab.main(["fit", str(other), *common])
    assert "another model set" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        lab.main(["report", str(path), "--models", str(tmp_path)])


def test_a_stale_or_malformed_file_is_discarded_and_a_current_one_kept(tmp_path: Path) -> None:
    assert not discard_stale(tmp_path, NETS)  # nothing there
    Reliability((1.0, 0.0, 0.0), 0.0, 30.0, NETS).save(tmp_path)
    assert not discard_stale(tmp_path, dict(NETS)) and Reliability.load(tmp_path) is not None
    assert discard_stale(tmp_path, {**NETS, "pose": "new"})
    assert Reliability.load(tmp_path) is None
    (tmp_path / "reliability.json").write_text("{")
    assert discard_stale(tmp_path, NETS) and Reliability.load(tmp_path) is None
