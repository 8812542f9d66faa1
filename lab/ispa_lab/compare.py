"""Paired comparison of two evaluations of the same photos, with bootstrap intervals.

``ispa-eval --records`` writes one JSON line per photo. Two runs of the same protocol
(same source, seed and count; e.g. two model sets, or two options) see the same photos
in the same order, so their difference can be judged photo by photo::

    python -m ispa_lab.compare build/a.jsonl build/b.jsonl --labels shipped candidate

For every category and pooled over all photos it prints Acc π/6, MedErr and the gross
error rate (all modulo the template's symmetry, as the protocol's bars are stated) of
both runs, the difference B − A, and a 95 % interval of that difference from a paired
bootstrap that resamples *instances* (meshes; each real photo is its own) within each
category: with six held-out meshes a category's figures hang on a few hard instances,
and resampling photos alone would claim more certainty than the data gives.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ispa_lab.evaluate import GROSS_DEG
from ispa_pose.geometry import acc_at, med_err

Statistic = Callable[[np.ndarray], float]
STATISTICS: dict[str, Statistic] = {  # as ispa-eval's report counts them
    "acc_pi_6": lambda e: acc_at(e, 30.0),
    "med_err_deg": med_err,
    "gross_error_rate": lambda e: float(np.mean(e > GROSS_DEG)),
}


@dataclass(frozen=True)
class Paired:
    """The two runs' errors on the same photos, with each photo's category and instance."""

    category: np.ndarray
    instance: np.ndarray
    a: np.ndarray
    b: np.ndarray


def read_records(path: Path) -> list[dict[str, Any]]:
    """The records of one ``ispa-eval --records`` file."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


ERRORS = {"template": "symmetric_error_deg", "instance": "instance_symmetric_error_deg"}
"""``--errors``: modulo the template's symmetry (the protocol's), or modulo each
photographed instance's own too (what no estimator can tell apart)."""


def pair(
    a: list[dict[str, Any]], b: list[dict[str, Any]], field: str = ERRORS["template"]
) -> Paired:
    """Line up two runs; raise ValueError unless they saw the same photos, KeyError when
    a record has no ``field``."""
    if len(a) != len(b):
        raise ValueError(f"the runs have {len(a)} and {len(b)} photos: not the same protocol")
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        same = x["category"] == y["category"] and x["mesh"] == y["mesh"]
        if not same or not np.allclose(x["truth"], y["truth"], atol=1e-3):
            raise ValueError(f"photo {i} differs between the runs: not the same protocol")
    return Paired(
        category=np.array([x["category"] for x in a]),
        instance=np.array([f"{x['category']}/{x['mesh']}" for x in a]),
        a=np.array([x[field] for x in a], dtype=np.float64),
        b=np.array([y[field] for y in b], dtype=np.float64),
    )


def bootstrap_indices(members: dict[str, list[np.ndarray]], rng: np.random.Generator) -> np.ndarray:
    """Photo indices of one resample: per category (``members``: the photo indices of each
    of its instances), as many instances as it has, drawn with replacement."""
    out = []
    for insts in members.values():
        out += [insts[i] for i in rng.integers(len(insts), size=len(insts))]
    return np.concatenate(out)


def compare(p: Paired, resamples: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Per category and pooled: both runs' statistics, B − A and its 95 % interval."""
    rng = np.random.default_rng(seed)
    groups = {str(c): p.category == c for c in np.unique(p.category)}
    groups["pooled"] = np.ones(len(p.a), dtype=bool)
    members = {
        c: [np.flatnonzero(p.instance == i) for i in np.unique(p.instance[p.category == c])]
        for c in np.unique(p.category)
    }
    draws = [bootstrap_indices(members, rng) for _ in range(resamples)]
    report: dict[str, Any] = {}
    for g, sel in groups.items():
        entry: dict[str, Any] = {"count": int(sel.sum())}
        for name, f in STATISTICS.items():
            diffs = []
            for idx in draws:
                idx = idx[sel[idx]]
                diffs.append(f(p.b[idx]) - f(p.a[idx]))
            lo, hi = np.percentile(diffs, [2.5, 97.5])
            entry[name] = {
                "a": round(f(p.a[sel]), 4),
                "b": round(f(p.b[sel]), 4),
                "b_minus_a": round(f(p.b[sel]) - f(p.a[sel]), 4),
                "ci95": [round(float(lo), 4), round(float(hi), 4)],
            }
        report[g] = entry
    report["config"] = {"resamples": resamples, "seed": seed, "unit": "instance within category"}
    return report


def table(report: dict[str, Any], labels: tuple[str, str]) -> str:
    """Markdown table of :func:`compare`'s report."""
    a, b = labels
    rows = [
        f"| group | n | Acc π/6 {a} → {b} (Δ, 95 % CI) | MedErr {a} → {b} (Δ, 95 % CI) "
        f"| gross {a} → {b} (Δ, 95 % CI) |",
        "|---|---|---|---|---|",
    ]
    for g, e in report.items():
        if g == "config":
            continue
        cells = []
        for name, unit, scale in (
            ("acc_pi_6", "", 1.0),
            ("med_err_deg", "°", 1.0),
            ("gross_error_rate", " %", 100.0),
        ):
            s = e[name]
            lo, hi = (scale * x for x in s["ci95"])
            cells.append(
                f"{scale * s['a']:.2f}{unit} → {scale * s['b']:.2f}{unit} "
                f"({scale * s['b_minus_a']:+.2f}, [{lo:+.2f}, {hi:+.2f}])"
            )
        rows.append(f"| {g} | {e['count']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    """CLI: ``python -m ispa_lab.compare A.jsonl B.jsonl``."""
    ap = argparse.ArgumentParser(prog="ispa-compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path, help="records of the reference run (ispa-eval --records)")
    ap.add_argument("b", type=Path, help="records of the run compared with it")
    ap.add_argument("--labels", nargs=2, default=("A", "B"), metavar=("A", "B"))
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--errors", choices=sorted(ERRORS), default="template",
        help="errors modulo the template's symmetry (default) or each instance's own too",
    )  # fmt: skip
    args = ap.parse_args(argv)
    try:
        p = pair(read_records(args.a), read_records(args.b), ERRORS[args.errors])
    except KeyError as exc:
        ap.error(f"a record has no {exc}: made by an older ispa-eval; run it again")
    except (OSError, ValueError) as exc:
        ap.error(str(exc))
    rep = compare(p, args.resamples, args.seed)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rep, indent=1))
    sys.stdout.write(table(rep, tuple(args.labels)) + "\n")


if __name__ == "__main__":
    main()
