"""Evaluation arithmetic: metrics, the JSON report, the model-card table and its markers.

Outcomes are made by hand with pure azimuth errors, whose geodesic error is exactly
the azimuth difference whatever the elevation.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ispa_lab.evaluate import (
    GROSS_DEG,
    Evaluation,
    Outcome,
    combined_symmetry,
    metrics,
    model_card_table,
    write_model_card,
)
from ispa_pose.aligner import AlignOptions
from ispa_pose.geometry import Viewpoint
from ispa_pose.preprocess import Box


def test_metrics_on_known_errors() -> None:
    m = metrics([0.0, 10.0, 20.0, 30.0, 40.0])
    assert m == {"med_err_deg": 20.0, "acc_pi_6": 0.6, "acc_pi_8": 0.6, "acc_pi_12": 0.4}
    # Thresholds are strict: an error of exactly 15° is not within π/12.
    assert metrics([15.0, 22.5, 30.0])["acc_pi_12"] == 0.0
    assert metrics(np.array([1.0, 2.0]))["med_err_deg"] == 1.5
    assert metrics([14.9, 100.0, 100.0, 100.0]) == {
        "med_err_deg": 100.0,
        "acc_pi_6": 0.25,
        "acc_pi_8": 0.25,
        "acc_pi_12": 0.25,
    }


def test_metrics_of_nothing_are_nan() -> None:
    assert all(math.isnan(v) for v in metrics([]).values())


@dataclass
class FakeTemplate:
    symmetry: int


class FakeRegistry:
    def __init__(self, symmetry: dict[str, int]) -> None:
        self.symmetry = symmetry

    def for_category(self, category: str) -> FakeTemplate:
        return FakeTemplate(self.symmetry[category])


def off(truth: Viewpoint, err: float) -> Viewpoint:
    return Viewpoint(truth.azimuth + err, truth.elevation, truth.tilt).wrapped()


def outcome(
    category: str,
    err_final: float,
    *,
    err_coarse: float = 50.0,
    err_first: float = 20.0,
    err_k1: float | None = None,
    err_direct: float | None = None,
    iterations: int = 3,
    ms: float = 10.0,
    err_others: tuple[float, ...] = (),
) -> Outcome:
    truth = Viewpoint(30.0, 15.0, 2.0)
    per = [
        off(truth, err_first + (err_final - err_first) * (i + 1) / iterations)
        for i in range(iterations)
    ]
    return Outcome(
        category=category,
        mesh=f"{category}-mesh",
        truth=truth,
        coarse=off(truth, err_coarse),
        first=off(truth, err_first),
        final=off(truth, err_final),
        final_k1=off(truth, err_final if err_k1 is None else err_k1),
        per_iteration=per,
        iterations=iterations,
        direct=None if err_direct is None else off(truth, err_direct),
        ms=ms,
        hypotheses=[off(truth, err_final), *(off(truth, e) for e in err_others)],
    )


def evaluation(outcomes: list[Outcome], symmetry: dict[str, int]) -> Evaluation:
    return Evaluation(
        models=None,  # type: ignore[arg-type]  # report() runs nothing
        templates=FakeRegistry(symmetry),  # type: ignore[arg-type]
        backgrounds=[],
        options=AlignOptions(),
        outcomes=outcomes,
    )


@pytest.fixture
def report() -> dict:
    outs = [
        outcome("chair", 5.0, err_direct=10.0, iterations=2, ms=10.0),
        outcome("chair", 10.0, err_direct=20.0, iterations=4, ms=30.0),
        outcome(
            "chair",
            120.0,
            err_k1=150.0,
            err_direct=170.0,
            iterations=3,
            ms=20.0,
            err_others=(3.0, 60.0),
        ),
        outcome("diningtable", 180.0, err_k1=180.0, err_direct=4.0, iterations=1),
        outcome("diningtable", 2.0, err_k1=100.0, err_direct=6.0, iterations=1),
    ]
    return evaluation(outs, {"chair": 1, "diningtable": 2}).report(max_iterations=4)


def test_report_per_category(report: dict) -> None:
    assert list(report) == ["chair", "diningtable", "mean"]
    c = report["chair"]
    assert c["count"] == 3
    assert c["final"] == metrics([5.0, 10.0, 120.0])
    assert c["coarse"] == metrics([50.0] * 3)
    assert c["first"] == metrics([20.0] * 3)
    assert c["final_k1"] == metrics([5.0, 10.0, 150.0])
    # The scorer chose the 120° hypothesis over one 3° off: a perfect scorer would not.
    assert c["oracle_hypothesis"] == metrics([5.0, 10.0, 3.0])
    assert c["direct"] == metrics([10.0, 20.0, 170.0])
    assert c["gross_error_rate"] == round(1 / 3, 4)
    assert c["gross_error_rate_k1"] == round(1 / 3, 4)
    assert c["direct_gross_error_rate"] == round(1 / 3, 4)
    assert c["mean_iterations"] == 3.0
    assert c["ms_per_alignment_median"] == 20.0
    assert c["meshes"] == ["chair-mesh"]
    assert c["by_mesh"] == {
        "chair-mesh": {
            "count": 3,
            **metrics([5.0, 10.0, 120.0]),
            "gross_error_rate": round(1 / 3, 4),
        }
    }
    assert c["symmetric"]["symmetry"] == 1
    assert c["symmetric"]["final"] == c["final"]
    assert len(c["med_err_by_iteration"]) == 4
    # Shorter runs keep their last estimate: the final curve value is the final MedErr.
    assert c["med_err_by_iteration"][-1] == pytest.approx(c["final"]["med_err_deg"], abs=1e-3)


def test_report_forgives_the_tables_half_turn(report: dict) -> None:
    t = report["diningtable"]
    assert t["final"]["med_err_deg"] == pytest.approx(91.0)
    assert t["gross_error_rate"] == 0.5
    assert t["gross_error_rate_k1"] == 1.0
    assert t["symmetric"]["symmetry"] == 2
    assert t["symmetric"]["final"]["med_err_deg"] == pytest.approx(1.0, abs=1e-6)
    assert t["symmetric"]["final"]["acc_pi_12"] == 1.0
    # The half-turn is no gross error modulo the symmetry; the chair's 120° still is.
    assert t["symmetric"]["gross_error_rate"] == 0.0
    # The best hypothesis modulo the half-turn too: the 180° answer counts as right there.
    assert t["oracle_hypothesis"] == metrics([180.0, 2.0])
    assert t["symmetric"]["oracle_hypothesis"] == metrics([0.0, 2.0])
    assert t["by_mesh"]["diningtable-mesh"]["med_err_deg"] == pytest.approx(1.0, abs=1e-6)
    assert report["chair"]["symmetric"]["gross_error_rate"] == round(1 / 3, 4)


def test_pooled_best_hypothesis_is_modulo_each_templates_symmetry() -> None:
    outs = [
        outcome("chair", 120.0, err_others=(3.0,)),
        outcome("chair", 170.0, err_others=(100.0,)),
        outcome("diningtable", 178.0, err_others=(90.0,)),
    ]
    p = evaluation(outs, {"chair": 1, "diningtable": 2}).pooled()
    assert p["oracle_hypothesis"] == metrics([3.0, 100.0, 90.0])
    # Only the table's half-turn is forgiven; the chair's 170° stays an error.
    assert p["symmetric"]["oracle_hypothesis"] == metrics([3.0, 100.0, 2.0])


def test_report_mean_averages_the_categories(report: dict) -> None:
    mean = report["mean"]
    for key in ("coarse", "first", "final", "final_k1", "direct"):
        for m in ("med_err_deg", "acc_pi_6"):
            want = (report["chair"][key][m] + report["diningtable"][key][m]) / 2
            assert mean[key][m] == pytest.approx(want, abs=1e-4), (key, m)
    assert mean["gross_error_rate"] == pytest.approx((1 / 3 + 0.5) / 2, abs=1e-4)
    assert mean["mean_iterations"] == pytest.approx(2.0)
    # The protocol's bars for a symmetric category apply modulo its symmetry.
    for m in ("med_err_deg", "acc_pi_6"):
        want = (
            report["chair"]["symmetric"]["final"][m]
            + report["diningtable"]["symmetric"]["final"][m]
        ) / 2
        assert mean["symmetric"]["final"][m] == pytest.approx(want, abs=1e-4), m
    assert mean["symmetric"]["final"]["acc_pi_6"] > mean["final"]["acc_pi_6"]
    assert mean["symmetric"]["gross_error_rate"] == pytest.approx((1 / 3 + 0.0) / 2, abs=1e-4)


def test_report_without_the_baseline_has_no_direct_entries() -> None:
    rep = evaluation([outcome("chair", 5.0), outcome("chair", 95.0)], {"chair": 1}).report(3)
    assert "direct" not in rep["chair"] and "direct" not in rep["mean"]
    assert rep["chair"]["gross_error_rate"] == 0.5 and GROSS_DEG == 90.0
    table = model_card_table(rep)
    assert "nan" in table.splitlines()[2]  # the direct columns are empty


def test_model_card_table_has_a_row_per_category_and_the_mean(report: dict) -> None:
    report = {**report, "config": {"seed": 7}}  # the CLI adds it; it is not a category
    lines = model_card_table(report).splitlines()
    assert len(lines) == 2 + 3
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    assert [r[0] for r in rows] == ["chair", "diningtable", "mean"]
    assert all(len(r) == len(header) for r in rows)
    chair, _, mean = rows
    assert chair[1] == "3" and mean[1] == "5"
    assert chair[4] == "**10.0°**"
    assert chair[8] == "33.3% → 33.3%"
    table, mean_sym = rows[1][9], mean[9]
    assert table == "1.0° · 1.00 · 0.0%"
    assert mean_sym.startswith(f"{report['mean']['symmetric']['final']['med_err_deg']:.1f}° · ")
    assert chair[10] == "0.67 · 33.3%"  # no symmetric instance: as modulo the template


def test_report_forgives_an_instances_own_symmetry() -> None:
    stool = outcome("chair", 178.0)
    stool.instance_symmetry = 2
    stool.mesh = "stool"
    outs = [stool, outcome("chair", 178.0), outcome("chair", 5.0)]
    rep = evaluation(outs, {"chair": 1}).report(3)
    c = rep["chair"]
    assert c["symmetric"]["gross_error_rate"] == round(2 / 3, 4)
    assert c["instance_symmetric"]["gross_error_rate"] == round(1 / 3, 4)
    assert c["instance_symmetric"]["final"] == metrics([2.0, 178.0, 5.0])
    assert c["instance_symmetric"]["symmetric_instances"] == {"stool": 2}
    assert rep["mean"]["instance_symmetric"]["final"]["acc_pi_6"] == round(2 / 3, 4)
    r = evaluation(outs, {"chair": 1}).records()
    assert r[0]["instance_symmetry"] == 2 and r[1]["instance_symmetry"] == 1
    assert r[0]["instance_symmetric_error_deg"] == pytest.approx(2.0, abs=1e-3)
    assert r[0]["symmetric_error_deg"] == pytest.approx(178.0, abs=1e-3)
    assert r[1]["instance_symmetric_error_deg"] == pytest.approx(178.0, abs=1e-3)


def test_combined_symmetry() -> None:
    assert combined_symmetry(1, 1) == 1
    assert combined_symmetry(2, 1) == combined_symmetry(1, 2) == 2
    assert combined_symmetry(2, 4) == 4
    assert combined_symmetry(0, 2) == combined_symmetry(2, 0) == 0


def test_records_are_json_lines_of_every_estimate() -> None:
    o = outcome("chair", 120.0, iterations=3, err_others=(3.0,))
    o.confidences = [0.2, 0.5, 0.9]
    o.scores = [0.9, 0.4]
    r = json.loads(json.dumps(o.record()))
    assert r["category"] == "chair" and r["mesh"] == "chair-mesh"
    assert r["truth"] == [30.0, 15.0, 2.0]
    assert len(r["per_iteration"]) == 3 == len(r["confidences"])
    assert r["per_iteration"][-1] == r["final"]
    assert len(r["hypotheses"]) == 2 == len(r["scores"])
    assert r["error_deg"] == pytest.approx(120.0, abs=1e-3)
    assert r["direct"] is None
    assert r["box"] is None and r["photo_size"] is None  # the whole photo, size not given
    o.box, o.photo_size = Box(10.0, 20.0, 110.0, 70.0), (160, 120)
    r = json.loads(json.dumps(o.record()))
    assert r["box"] == [10.0, 20.0, 110.0, 70.0] and r["photo_size"] == [160, 120]
    # Through the evaluation, errors modulo the template's symmetry come with it.
    t = outcome("diningtable", 178.0, err_direct=5.0)
    rs = evaluation([o, t], {"chair": 1, "diningtable": 2}).records()
    assert rs[0]["symmetric_error_deg"] == pytest.approx(120.0, abs=1e-3)
    assert rs[1]["error_deg"] == pytest.approx(178.0, abs=1e-3)
    assert rs[1]["symmetric_error_deg"] == pytest.approx(2.0, abs=1e-3)
    assert rs[1]["direct_symmetric_error_deg"] == pytest.approx(5.0, abs=1e-3)


def test_write_model_card_replaces_only_between_the_markers(report: dict, tmp_path: Path) -> None:
    card = tmp_path / "MODEL_CARD.md"
    card.write_text(
        "# ispa models\n\nIntro kept.\n\n<!-- eval:begin -->\nold table\n<!-- eval:end -->\n\n"
        "## Limitations\nKept too.\n"
    )
    write_model_card(card, report, "make eval")
    text = card.read_text()
    assert text.startswith("# ispa models\n\nIntro kept.\n\n<!-- eval:begin -->\n")
    assert text.endswith("<!-- eval:end -->\n\n## Limitations\nKept too.\n")
    assert "old table" not in text
    assert "Produced by `make eval`." in text
    assert model_card_table(report) in text
    # Writing again gives the same file.
    write_model_card(card, report, "make eval")
    assert card.read_text() == text


def test_write_model_card_creates_or_appends_the_section(report: dict, tmp_path: Path) -> None:
    new = tmp_path / "new.md"
    write_model_card(new, report, "ispa-eval")
    assert new.read_text().startswith("# Model card\n\n<!-- eval:begin -->")
    assert model_card_table(report) in new.read_text()
    plain = tmp_path / "plain.md"
    plain.write_text("# Card\nNo markers yet.\n")
    write_model_card(plain, report, "ispa-eval")
    text = plain.read_text()
    assert text.startswith("# Card\nNo markers yet.\n")
    assert text.count("<!-- eval:begin -->") == text.count("<!-- eval:end -->") == 1
