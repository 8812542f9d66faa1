"""Fit and measure the reliability model (``ispa_pose.reliability``) from ``ispa-eval`` records.

::

    python -m ispa_lab.reliability fit A.jsonl B.jsonl ... [--models models]
    python -m ispa_lab.reliability report C.jsonl ... [--models models] [--json OUT]

``fit`` writes the model set's ``reliability.json`` (with the sha256 of the networks it
was fitted for: the server refuses it beside other networks); the records must be that
model set's (their ``models`` field).

Each record (``ispa-eval --records``) gives two answers: the k-hypothesis answer the
evaluation ran (``final``, with the best of ``scores``) and the single-hypothesis one
the server answers by default (``final_k1``, hypothesis 0's score); both become rows,
with "right" meaning within the criterion of the truth modulo the template's symmetry
(``symmetric_error_deg``, the protocol's Acc π/6 for the default 30°). The records must
have the two classifiers' azimuth probabilities (``ispa-eval`` records them unless
``--method ispa``).

``fit`` minimizes the mean log-loss of a logistic model (with a small L2 penalty on the
weights) with SciPy's L-BFGS: three weights and a bias need no more than that, and the
server applies them without any fitting library. ``report`` prints, per category and
pooled, what a caller gets from the model: how well it ranks right above wrong answers
(AUROC), whether its probabilities are honest (Brier score, expected calibration error),
and the accuracy of the answers it keeps at a given coverage (the most reliable 80 %,
50 %) or threshold — beside the same figures for the pose head's raw ``score``, the
confidence the service answered before.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import rankdata

from ispa_pose.geometry import Viewpoint, symmetric_error_deg
from ispa_pose.networks import Manifest
from ispa_pose.reliability import FEATURES, RELIABILITY_FILE, Reliability, signals
from ispa_pose.templates import TemplateRegistry

DEFAULT_CRITERION_DEG = 30.0
COVERAGES = (0.8, 0.5)
THRESHOLDS = (0.5, 0.8)
L2 = 1e-3


@dataclass(frozen=True)
class Rows:
    """Answers with their signals, whether each was right and its category."""

    x: np.ndarray  # (n, len(FEATURES))
    right: np.ndarray  # (n,) bool
    score: np.ndarray  # (n,) the pose head's score of the answer
    category: np.ndarray  # (n,) str
    answers: np.ndarray  # (n,) "k" or "k1"


def symmetries(templates: Path) -> dict[str, int]:
    """Each category's template symmetry about +z, as ``ispa-eval --templates`` had it
    (records keep the category, not the template)."""
    reg = TemplateRegistry.load(templates)
    return {c: reg.for_category(c).symmetry for c in reg.categories}


def read_rows(paths: list[Path], criterion_deg: float, sym: dict[str, int]) -> Rows:
    """The two answers of every record in ``paths`` (see the module docstring); ``sym``
    is :func:`symmetries`."""
    x, right, score, cat, ans = [], [], [], [], []
    for path in paths:
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            r = json.loads(line)
            if r["category"] not in sym:
                raise ValueError(f"{path}: no template of category {r['category']!r}")
            if not r.get("direct_azimuth_p") or not r.get("coarse_azimuth_p"):
                raise ValueError(
                    f"{path}: a record without the classifiers' azimuth probabilities "
                    "(made with --method ispa, or by an ispa-eval older than reliability.json)"
                )
            s = sym[r["category"]]
            truth = Viewpoint(*r["truth"])
            direct_p, coarse_p = r["direct_azimuth_p"], r["coarse_azimuth_p"]
            scores = r["scores"]
            answers = {
                "k": (Viewpoint(*r["final"]), max(scores)),
                "k1": (Viewpoint(*r["final_k1"]), scores[0]),
            }
            for name, (v, sc) in answers.items():
                x.append(signals(v, sc, direct_p, coarse_p, s))
                right.append(symmetric_error_deg(v, truth, s) <= criterion_deg)
                score.append(sc)
                cat.append(r["category"])
                ans.append(name)
    if not x:
        raise ValueError("no records")
    return Rows(
        np.asarray(x, np.float64),
        np.asarray(right, bool),
        np.asarray(score, np.float64),
        np.asarray(cat),
        np.asarray(ans),
    )


def manifest_of(models: Path) -> Manifest:
    """The manifest of the model folder ``models``."""
    return Manifest(json.loads((models / "manifest.json").read_text()))


def check_models(paths: list[Path], models: Path) -> None:
    """Refuse records that another model set than ``models`` answered."""
    want = models.resolve()
    for path in paths:
        for line in path.read_text().splitlines():
            if line.strip() and Path(json.loads(line).get("models") or "?").resolve() != want:
                raise ValueError(f"{path}: records of another model set than {models}")


def fit(x: np.ndarray, right: np.ndarray, l2: float = L2) -> tuple[np.ndarray, float]:
    """Logistic regression: weights and bias minimizing mean log-loss + l2·|w|²."""
    y = right.astype(np.float64)
    xb = np.hstack([x, np.ones((len(x), 1))])

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = xb @ w
        # log(1 + e^z) − y·z, stably; its gradient is (σ(z) − y)·x
        nll = np.logaddexp(0.0, z) - y * z
        p = 0.5 * (1.0 + np.tanh(0.5 * z))
        pen = l2 * float(np.sum(w[:-1] ** 2))
        grad = xb.T @ (p - y) / len(y)
        grad[:-1] += 2.0 * l2 * w[:-1]
        return float(nll.mean()) + pen, grad

    res = minimize(loss, np.zeros(xb.shape[1]), jac=True, method="L-BFGS-B")
    if not res.success:
        raise RuntimeError(f"the fit did not converge: {res.message}")
    return res.x[:-1], float(res.x[-1])


def auroc(conf: np.ndarray, right: np.ndarray) -> float | None:
    """P(a right answer has a higher confidence than a wrong one); None without both."""
    n1, n0 = int(right.sum()), int((~right).sum())
    if n1 == 0 or n0 == 0:
        return None
    ranks = rankdata(conf)
    return float((ranks[right].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def calibration_error(p: np.ndarray, right: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error: |mean p − accuracy| over equal-width bins, weighted."""
    idx = np.minimum((p * bins).astype(int), bins - 1)
    err = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            err += m.mean() * abs(p[m].mean() - right[m].mean())
    return float(err)


def kept_accuracy(conf: np.ndarray, right: np.ndarray, coverage: float) -> float:
    """Accuracy of the ``coverage`` share of answers with the highest confidence."""
    n = max(1, int(round(coverage * len(conf))))
    order = np.argsort(-conf, kind="stable")
    return float(right[order[:n]].mean())


def summary(p: np.ndarray, score: np.ndarray, right: np.ndarray) -> dict[str, Any]:
    """What the reliability ``p`` (and, beside it, the raw ``score``) tells a caller."""

    def r4(v: float | None) -> float | None:
        return None if v is None else round(v, 4)

    out: dict[str, Any] = {
        "count": int(len(p)),
        "accuracy": r4(float(right.mean())),
        "mean_reliability": r4(float(p.mean())),
        "auroc": r4(auroc(p, right)),
        "auroc_score": r4(auroc(score, right)),
        "brier": r4(float(np.mean((p - right) ** 2))),
        "calibration_error": r4(calibration_error(p, right)),
    }
    for c in COVERAGES:
        out[f"kept_{int(c * 100)}_accuracy"] = r4(kept_accuracy(p, right, c))
        out[f"kept_{int(c * 100)}_accuracy_score"] = r4(kept_accuracy(score, right, c))
    for t in THRESHOLDS:
        m = p >= t
        out[f"at_least_{t:g}"] = {
            "share": r4(float(m.mean())),
            "accuracy": r4(float(right[m].mean())) if m.any() else None,
        }
    return out


def report(rows: Rows, model: Reliability) -> dict[str, Any]:
    """:func:`summary` per answer kind ("k", "k1"), pooled and per category."""
    p = np.array([model.probability(list(v)) for v in rows.x])
    out: dict[str, Any] = {}
    for kind in ("k", "k1"):
        m = rows.answers == kind
        rep = {"pooled": summary(p[m], rows.score[m], rows.right[m])}
        for c in sorted(set(rows.category[m])):
            mc = m & (rows.category == c)
            rep[str(c)] = summary(p[mc], rows.score[mc], rows.right[mc])
        out[kind] = rep
    return out


def table(rep: dict[str, Any]) -> str:
    """The report as Markdown, one row per (answers, category)."""
    head = (
        "| answers | category | n | right | mean rel. | AUROC (score) | Brier | ECE "
        "| kept 80 % (by score) | kept 50 % (by score) | rel. ≥ 0.8: share · right |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for kind, cats in rep.items():
        for c, s in cats.items():
            hi = s["at_least_0.8"]
            lines.append(
                f"| {kind} | {c} | {s['count']} | {s['accuracy']:.2f} | {s['mean_reliability']:.2f} "
                f"| {_f(s['auroc'])} ({_f(s['auroc_score'])}) | {s['brier']:.3f} "
                f"| {s['calibration_error']:.3f} "
                f"| {s['kept_80_accuracy']:.2f} ({s['kept_80_accuracy_score']:.2f}) "
                f"| {s['kept_50_accuracy']:.2f} ({s['kept_50_accuracy_score']:.2f}) "
                f"| {hi['share']:.2f} · {_f(hi['accuracy'])} |"
            )
    return head + "\n".join(lines) + "\n"


def sentence(s: dict[str, Any]) -> str:
    """One :func:`summary` in words (the model card's line under ``make eval``'s table)."""
    hi = s["at_least_0.8"]
    return (
        f"Reliability (`AlignResponse.reliability`) over these {s['count']} answers, "
        f"{s['accuracy']:.2f} right: AUROC {_f(s['auroc'])} (the pose head's score: "
        f"{_f(s['auroc_score'])}), Brier {s['brier']:.3f}, calibration error "
        f"{s['calibration_error']:.3f}; the most reliable half is {s['kept_50_accuracy']:.2f} right "
        f"(by score {s['kept_50_accuracy_score']:.2f}); reliability ≥ 0.8 on "
        f"{100 * hi['share']:.0f} % of the answers, {_f(hi['accuracy'])} of them right."
    )


def _f(v: float | None) -> str:
    return "—" if v is None else f"{v:.2f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m ispa_lab.reliability", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="fit the model on records of shapes the networks never saw")
    f.add_argument("records", type=Path, nargs="+")
    f.add_argument("--criterion", type=float, default=DEFAULT_CRITERION_DEG, help="degrees")
    f.add_argument("--l2", type=float, default=L2)
    r = sub.add_parser("report", help="how the model ranks and calibrates on other records")
    r.add_argument("records", type=Path, nargs="+")
    r.add_argument("--json", type=Path)
    for p in (f, r):
        p.add_argument("--models", type=Path, default=Path("models"),
                       help=f"the model set (its {RELIABILITY_FILE} is written or read)")  # fmt: skip
        p.add_argument("--templates", type=Path, default=Path("templates"),
                       help="the templates the records were aligned against (their symmetry)")  # fmt: skip
    a = ap.parse_args(argv)
    try:
        if a.command == "fit":
            check_models(a.records, a.models)
            rows = read_rows(a.records, a.criterion, symmetries(a.templates))
            w, b = fit(rows.x, rows.right, a.l2)
            names = ", ".join(p.name for p in a.records)
            model = Reliability(
                tuple(float(v) for v in w), b, a.criterion, manifest_of(a.models).network_digests,
                fitted_on=f"{len(rows.right)} answers ({int(rows.right.sum())} right) "
                f"of {len(rows.right) // 2} photos: {names}",
            )  # fmt: skip
            out = model.save(a.models)
            terms = ", ".join(f"{n} {v:+.3f}" for n, v in zip(FEATURES, w, strict=True))
            sys.stdout.write(f"wrote {out}: {terms}, bias {b:+.3f}\n")
            sys.stdout.write(table(report(rows, model)))
        else:
            loaded = Reliability.load(a.models)
            if loaded is None:
                raise ValueError(f"{a.models} has no {RELIABILITY_FILE} (fit one first)")
            loaded.check(manifest_of(a.models).network_digests, str(a.models / RELIABILITY_FILE))
            rows = read_rows(a.records, loaded.criterion_deg, symmetries(a.templates))
            rep = report(rows, loaded)
            sys.stdout.write(table(rep))
            if a.json:
                a.json.write_text(json.dumps(rep, indent=1) + "\n")
    except (OSError, ValueError, KeyError) as e:
        sys.stderr.write(f"error: {e}\n")
        raise SystemExit(2) from e


if __name__ == "__main__":
    main()
