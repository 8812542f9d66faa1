"""ispa_lab.compare: paired figures of two evaluations and instance-bootstrap intervals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ispa_lab.compare import compare, main, pair, read_records


def record(category: str, mesh: str, err: float, truth: float = 10.0) -> dict:
    return {
        "category": category,
        "mesh": mesh,
        "truth": [truth, 15.0, 0.0],
        "symmetric_error_deg": err,
    }


def run(errors: dict[tuple[str, str], list[float]]) -> list[dict]:
    return [
        record(c, m, e, truth=float(i)) for (c, m), es in errors.items() for i, e in enumerate(es)
    ]


BASE = {
    ("chair", "a"): [5.0, 6.0, 7.0, 8.0],
    ("chair", "b"): [10.0, 12.0, 100.0, 120.0],
    ("chair", "c"): [4.0, 40.0, 3.0, 2.0],
    ("sofa", "d"): [5.0, 5.0, 5.0, 5.0],
    ("sofa", "e"): [150.0, 9.0, 9.0, 9.0],
}


def test_the_same_run_differs_by_nothing() -> None:
    rep = compare(pair(run(BASE), run(BASE)), resamples=200)
    for g in ("chair", "sofa", "pooled"):
        for s in ("acc_pi_6", "med_err_deg", "gross_error_rate"):
            assert rep[g][s]["b_minus_a"] == 0.0 and rep[g][s]["ci95"] == [0.0, 0.0]
    assert rep["chair"]["count"] == 12 and rep["pooled"]["count"] == 20


def test_a_fix_on_one_instance_shows_in_its_category_and_the_pool() -> None:
    better = dict(BASE)
    better[("chair", "b")] = [10.0, 12.0, 10.0, 12.0]  # the two gross errors fixed
    rep = compare(pair(run(BASE), run(better)), resamples=500)
    chair = rep["chair"]
    assert chair["acc_pi_6"]["a"] == pytest.approx(9 / 12, abs=1e-4)
    assert chair["acc_pi_6"]["b"] == pytest.approx(11 / 12, abs=1e-4)
    assert chair["gross_error_rate"]["b_minus_a"] == pytest.approx(-2 / 12, abs=1e-4)
    lo, hi = chair["acc_pi_6"]["ci95"]
    # Resampling instances: some draws leave instance b out (Δ 0), none make it worse.
    assert lo == 0.0 and hi > 2 / 12
    assert rep["sofa"]["acc_pi_6"]["b_minus_a"] == 0.0
    assert rep["pooled"]["acc_pi_6"]["b_minus_a"] == pytest.approx(2 / 20, abs=1e-4)


def test_runs_of_other_photos_are_refused() -> None:
    a = run(BASE)
    with pytest.raises(ValueError, match="photos"):
        pair(a, a[:-1])
    moved = [dict(r) for r in a]
    moved[3]["truth"] = [99.0, 15.0, 0.0]
    with pytest.raises(ValueError, match="photo 3"):
        pair(a, moved)


def test_cli_prints_the_table_and_writes_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fa, fb = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    better = dict(BASE)
    better[("sofa", "e")] = [9.0, 9.0, 9.0, 9.0]
    fa.write_text("".join(json.dumps(r) + "\n" for r in run(BASE)))
    fb.write_text("".join(json.dumps(r) + "\n" for r in run(better)))
    assert len(read_records(fa)) == 20
    main(
        [
            str(fa),
            str(fb),
            "--labels",
            "old",
            "new",
            "--resamples",
            "100",
            "--json",
            str(tmp_path / "c.json"),
        ]
    )
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| group | n | Acc π/6 old → new")
    sofa = next(line for line in out if line.startswith("| sofa |"))
    assert "0.88 → 1.00 (+0.12" in sofa
    rep = json.loads((tmp_path / "c.json").read_text())
    assert rep["sofa"]["gross_error_rate"]["b_minus_a"] == pytest.approx(-1 / 8, abs=1e-4)
    assert np.isclose(
        rep["pooled"]["med_err_deg"]["a"], np.median([e for es in BASE.values() for e in es])
    )
    with pytest.raises(SystemExit):
        main([str(fa), str(tmp_path / "missing.jsonl")])


def test_errors_modulo_the_instances_symmetry_are_a_choice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = run(BASE), run(BASE)
    for r in a:
        r["instance_symmetric_error_deg"] = r["symmetric_error_deg"]
    for r in b:  # the 150° miss on sofa e is a half-turn of a 2-fold symmetric instance
        r["instance_symmetric_error_deg"] = min(r["symmetric_error_deg"], 30.0 - 1.0)
    assert pair(a, b).b.max() == 150.0
    assert pair(a, b, "instance_symmetric_error_deg").b.max() == 29.0
    fa, fb = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    fa.write_text("".join(json.dumps(r) + "\n" for r in a))
    fb.write_text("".join(json.dumps(r) + "\n" for r in b))
    main([str(fa), str(fb), "--resamples", "50", "--errors", "instance"])
    pooled = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("| pooled |"))
    assert "→ 1.00" in pooled.split("|")[3]
    old = tmp_path / "old.jsonl"
    old.write_text("".join(json.dumps(r) + "\n" for r in run(BASE)))
    with pytest.raises(SystemExit):
        main([str(old), str(fb), "--errors", "instance"])
    assert "older ispa-eval" in capsys.readouterr().err
