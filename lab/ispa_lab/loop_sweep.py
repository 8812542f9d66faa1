"""The loop's settings swept by replay: iterations × τ × hypotheses from one run.

``ispa-eval --all-steps --records R.jsonl`` at the sweep's largest point (the most
iterations, the smallest τ, the most hypotheses) keeps every step of every hypothesis.
The loop is deterministic and each setting only cuts it shorter, so every smaller point
is a replay of those steps:

- hypothesis h of a run with k hypotheses is hypothesis h of the larger run (CNN_G's
  top-k is a prefix of its top-K), and its steps are a prefix of the larger run's steps:
  it stops after ``n`` steps, or after the first step that moved the estimate less than
  τ on every axis (for τ ≥ the run's τ that step comes no later), or where the larger run
  dropped a step for the jump rule (that rule does not depend on n, τ or k);
- the answer is the hypothesis whose last step the pose head scored highest (the first
  of equals), as :meth:`ispa_pose.aligner.Aligner._refine` chooses.

So one run per photo set gives every point's MedErr, Acc π/6 and gross errors, and an
estimate of its in-process Align time (the photo's features + CNN_G + the replayed steps'
measured render, features and inference times); ``tests/unit/test_loop_sweep.py`` checks
the replay against real runs at smaller settings. Usage::

    python -m ispa_lab.loop_sweep NAME=R.jsonl ... --json build/sweep.json --plot build/sweep.png
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ispa_lab.evaluate import replace_section
from ispa_pose.geometry import Viewpoint, symmetric_error_deg, wrap_angle
from ispa_pose.loop_settings import LoopSettings

log = logging.getLogger("ispa.loop_sweep")

ITERATIONS = (1, 2, 3, 5, 10)
TAUS = (1.0, 3.0, 5.0)
HYPOTHESES = (1, 2, 4)
GROSS_DEG = 90.0


@dataclass(frozen=True)
class Point:
    """One setting of the loop: at most ``iterations`` steps, stop below ``tau`` degrees,
    ``hypotheses`` starts from CNN_G's top-k."""

    iterations: int
    tau: float
    hypotheses: int

    def label(self) -> str:
        """Short name, e.g. ``n5 τ1 k2``."""
        return f"n{self.iterations} τ{self.tau:g} k{self.hypotheses}"


@dataclass(frozen=True)
class Replayed:
    """One photo's answer at one :class:`Point`."""

    viewpoint: Viewpoint
    ms: float
    """Estimated in-process Align time: features + CNN_G + the steps taken."""
    steps: int
    """Steps taken over all hypotheses."""


def _vp(a: Sequence[float]) -> Viewpoint:
    return Viewpoint(float(a[0]), float(a[1]), float(a[2]))


def replay(record: dict[str, Any], point: Point, run_tau: float) -> Replayed:
    """The answer ``record`` (an ``--all-steps`` record) would have had at ``point``.

    Raises ``ValueError`` when the record cannot answer for ``point``: too few
    hypotheses or a smaller τ than the run's (``run_tau``).
    """
    if point.tau < run_tau:
        raise ValueError(f"τ {point.tau} is below the run's {run_tau}: cannot replay")
    starts = record["starts"]
    if point.hypotheses > len(starts) and len(starts) != 1:
        raise ValueError(f"the run refined {len(starts)} hypotheses, not {point.hypotheses}")
    by_h: dict[int, list[dict[str, Any]]] = {}
    for s in record["steps"]:
        by_h.setdefault(int(s["hypothesis"]), []).append(s)
    best: tuple[float, Viewpoint] | None = None
    ms, taken = float(record["features_ms"]), 0
    for h in range(min(point.hypotheses, len(starts))):
        estimate = _vp(starts[h])
        last: dict[str, Any] | None = None
        for s in sorted(by_h.get(h, []), key=lambda x: x["index"])[: point.iterations]:
            u = _vp(s["updated"])
            moved = (
                wrap_angle(u.azimuth - estimate.azimuth),
                u.elevation - estimate.elevation,
                wrap_angle(u.tilt - estimate.tilt),
            )
            ms += float(s["ms"])
            taken += 1
            last, estimate = s, u
            if all(abs(float(x)) < point.tau for x in moved):
                break
        if last is None:
            continue
        score = float(last["confidence"])
        if best is None or score > best[0]:  # the first of equals, as ranked by CNN_G
            best = (score, _vp(last["updated"]))
    if best is None:
        raise ValueError(f"record {record.get('mesh')!r} has no steps")
    return Replayed(best[1], ms, taken)


def _metrics(errors: np.ndarray, ms: np.ndarray) -> dict[str, float]:
    return {
        "count": int(len(errors)),
        "med_err_deg": round(float(np.median(errors)), 2),
        "acc_pi_6": round(float(np.mean(errors < 30.0)), 4),
        "gross": round(float(np.mean(errors > GROSS_DEG)), 4),
        "align_ms_p50": round(float(np.median(ms)), 1),
    }


def sweep(
    records: Iterable[dict[str, Any]],
    symmetries: dict[str, int],
    points: Iterable[Point],
    run_tau: float = 1.0,
) -> dict[str, Any]:
    """Every point's figures on one set of records, pooled and per category.

    ``symmetries``: each category's template symmetry order (errors are taken modulo it,
    as ``make eval``'s headline "modulo symmetry"); a category missing from it counts 1.
    """
    recs = list(records)
    out: dict[str, Any] = {}
    for p in points:
        errs, ms, cats = [], [], []
        for r in recs:
            a = replay(r, p, run_tau)
            truth = _vp(r["truth"])
            errs.append(symmetric_error_deg(a.viewpoint, truth, symmetries.get(r["category"], 1)))
            ms.append(a.ms)
            cats.append(r["category"])
        e, t, c = np.asarray(errs), np.asarray(ms), np.asarray(cats)
        row = {"pooled": _metrics(e, t)}
        for cat in sorted(set(cats)):
            row[cat] = _metrics(e[c == cat], t[c == cat])
        out[p.label()] = {"point": p.__dict__, **row}
    return out


def grid(
    iterations: Sequence[int] = ITERATIONS,
    taus: Sequence[float] = TAUS,
    hypotheses: Sequence[int] = HYPOTHESES,
) -> list[Point]:
    """Every combination of the three axes."""
    return [Point(n, t, k) for n, t, k in itertools.product(iterations, taus, hypotheses)]


def read_records(path: Path) -> list[dict[str, Any]]:
    """An ``ispa-eval --all-steps --records`` file's records."""
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if recs and "steps" not in recs[0]:
        raise ValueError(f"{path} was not written with --all-steps")
    return recs


def choose(
    table: dict[str, dict[str, Any]],
    sets: Sequence[str],
    budget_ms: float,
) -> str:
    """The most accurate point within the latency budget.

    Accuracy is the mean over ``sets`` of Acc π/6, then (ties) the lower mean MedErr, then
    the faster; latency is the largest of the sets' p50 in-process Align times.
    """

    def key(label: str) -> tuple[float, float, float]:
        rows = [table[s][label]["pooled"] for s in sets]
        return (
            -float(np.mean([r["acc_pi_6"] for r in rows])),
            float(np.mean([r["med_err_deg"] for r in rows])),
            max(r["align_ms_p50"] for r in rows),
        )

    within = [
        label
        for label in table[sets[0]]
        if max(table[s][label]["pooled"]["align_ms_p50"] for s in sets) <= budget_ms
    ]
    if not within:
        raise ValueError(f"no point is within {budget_ms:.0f} ms")
    return min(within, key=key)


def plot(table: dict[str, dict[str, Any]], path: Path, tau: float = 1.0) -> None:
    """MedErr and Acc π/6 against iterations, one line per set and hypothesis count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for (name, rows), colour in zip(
        table.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False
    ):
        for k, style in zip(HYPOTHESES, ("-", "--", ":"), strict=True):
            pts = [Point(n, tau, k).label() for n in ITERATIONS]
            if not all(p in rows for p in pts):
                continue
            xs = list(ITERATIONS)
            axes[0].plot(
                xs,
                [rows[p]["pooled"]["med_err_deg"] for p in pts],
                style,
                color=colour,
                label=f"{name} k={k}",
            )
            axes[1].plot(xs, [rows[p]["pooled"]["acc_pi_6"] for p in pts], style, color=colour)
            axes[2].plot(xs, [rows[p]["pooled"]["align_ms_p50"] for p in pts], style, color=colour)
    for ax, title in zip(
        axes, ("MedErr (°, modulo symmetry)", "Acc π/6", "Align p50, in-process (ms)"), strict=True
    ):
        ax.set_xlabel("max iterations")
        ax.set_xticks(list(ITERATIONS))
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"the loop's settings replayed (τ = {tau:g}°)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(
    table: dict[str, dict[str, Any]], points: Sequence[Point], timed: Sequence[str] | None = None
) -> str:
    """One row per point: each set's MedErr / Acc π/6 / gross, and the slowest p50 of the
    ``timed`` sets (default: every set)."""
    names = list(table)
    timed = list(timed or names)
    head = "| setting | " + " | ".join(names) + " | Align p50 (in-process) |"
    rows = [head, "|" + "---|" * (len(names) + 2)]
    for p in points:
        cells = []
        for n in names:
            r = table[n][p.label()]["pooled"]
            cells.append(
                f"{r['med_err_deg']:.1f}° / {r['acc_pi_6']:.2f} / {100 * r['gross']:.0f} %"
            )
        ms = max(table[n][p.label()]["pooled"]["align_ms_p50"] for n in timed)
        rows.append(f"| {p.label()} | " + " | ".join(cells) + f" | {ms:.0f} ms |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    """CLI: replay ``NAME=RECORDS.jsonl`` files over the grid, choose, write JSON/plot."""
    ap = argparse.ArgumentParser(prog="python -m ispa_lab.loop_sweep", description=__doc__)
    ap.add_argument(
        "sets", nargs="+", metavar="NAME=RECORDS[,RECORDS...]",
        help="ispa-eval --all-steps records (several files pooled into one set)",
    )  # fmt: skip
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--run-tau", type=float, default=1.0, help="the τ the records were run at")
    ap.add_argument(
        "--choose-on",
        action="append",
        default=[],
        metavar="NAME",
        help="sets the choice is made on (default: every set)",
    )
    ap.add_argument(
        "--budget-ms",
        type=float,
        default=None,
        help="latency budget for the choice (in-process p50)",
    )
    ap.add_argument(
        "--budget-vs", metavar="POINT", default=None,
        help="instead of --budget-ms: --budget-ratio times this point's p50 in the same runs "
        "(a label such as 'n5 τ1 k1': the settings served before)",
    )  # fmt: skip
    ap.add_argument("--budget-ratio", type=float, default=1.3)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plot", type=Path)
    ap.add_argument(
        "--model-card", type=Path,
        help="write the table, the plot's link and the choice into the model card "
        "(between <!-- sweep:begin --> and <!-- sweep:end -->)",
    )  # fmt: skip
    ap.add_argument(
        "--write-manifest", type=Path, metavar="MANIFEST",
        help="write the chosen point into MANIFEST's loop block (the model set's served "
        "settings; needs --budget-ms); the block's other fields are kept",
    )  # fmt: skip
    a = ap.parse_args(argv)
    if a.write_manifest and a.budget_ms is None and a.budget_vs is None:
        ap.error("--write-manifest needs --budget-ms or --budget-vs")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from ispa_pose.templates import TemplateRegistry

    reg = TemplateRegistry.load(a.templates)
    symmetries = {c: reg.for_category(c).symmetry for c in reg.categories}
    points = grid()
    table: dict[str, dict[str, Any]] = {}
    for spec in a.sets:
        name, sep, path = spec.partition("=")
        if not sep:
            ap.error(f"expected NAME=RECORDS, not {spec!r}")
        recs = [r for part in path.split(",") for r in read_records(Path(part))]
        table[name] = sweep(recs, symmetries, points, a.run_tau)
    doc: dict[str, Any] = {"sets": table}
    if a.budget_vs is not None:
        sets = a.choose_on or list(table)
        base = max(table[s][a.budget_vs]["pooled"]["align_ms_p50"] for s in sets)
        a.budget_ms = a.budget_ratio * base
        doc["budget_vs"] = {"point": a.budget_vs, "ratio": a.budget_ratio, "ms": base}
    if a.budget_ms is not None:
        doc["chosen"] = choose(table, a.choose_on or list(table), a.budget_ms)
        doc["budget_ms"] = a.budget_ms
        doc["chosen_on"] = a.choose_on or list(table)
    print(markdown(table, points, doc.get("chosen_on")))  # noqa: T201 - the CLI's output
    if "chosen" in doc:
        on = ", ".join(doc["chosen_on"])
        print(f"\nchosen: {doc['chosen']} (budget {a.budget_ms:.0f} ms on {on})")  # noqa: T201
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(doc, indent=1))
    if a.plot:
        chosen_tau = (
            table[next(iter(table))][doc["chosen"]]["point"]["tau"] if "chosen" in doc else 1.0
        )
        plot(table, a.plot, tau=chosen_tau)
    if a.model_card:
        rel = None if a.plot is None else os.path.relpath(a.plot, a.model_card.parent)
        replace_section(a.model_card, "sweep", model_card_section(doc, points, rel))
    if a.write_manifest:
        write_manifest(a.write_manifest, Point(**table[next(iter(table))][doc["chosen"]]["point"]))


def model_card_section(doc: dict[str, Any], points: Sequence[Point], plot: str | None) -> str:
    """The model card's sweep section: how it was made, the choice, the table, the plot."""
    table = doc["sets"]
    names = ", ".join(f"`{n}`" for n in table)
    out = [
        f"Produced by `make sweep` (`python -m ispa_lab.loop_sweep`) on {names}: each cell is "
        "MedErr (modulo symmetry) / Acc π/6 / gross > 90°; the last column is the slowest "
        "set's median in-process Align time among those the choice is made on (features, "
        "CNN_G and the steps taken, as timed in the runs, two at a time on 2 cores; the "
        "same loop through gRPC adds ~10 %).",
    ]
    if "chosen" in doc:
        chosen_on = ", ".join(f"`{n}`" for n in doc["chosen_on"])
        out.append(
            f"\n**Chosen: {doc['chosen']}**, the most accurate point (mean Acc π/6 over "
            f"{chosen_on}, then the lower mean MedErr, then the faster) within "
            f"{doc['budget_ms']:.0f} ms"
            + (
                f" ({doc['budget_vs']['ratio']:g}× the {doc['budget_vs']['ms']:.0f} ms of "
                f"{doc['budget_vs']['point']}, the settings served before, in the same runs)."
                if "budget_vs" in doc
                else "."
            )
        )
    out.append("\n" + markdown(table, points, doc.get("chosen_on")))
    if plot is not None:
        out.append(f"\n![the loop's settings swept]({plot})")
    return "\n".join(out)


def write_manifest(path: Path, point: Point) -> LoopSettings:
    """Set ``point``'s iterations, τ and hypotheses in the manifest's ``loop`` block
    (its other settings kept); returns the block's settings."""
    manifest = json.loads(path.read_text())
    loop = LoopSettings.from_manifest(manifest.get("loop")).with_overrides(
        max_iterations=point.iterations, tau_deg=point.tau, hypotheses=point.hypotheses
    )
    manifest["loop"] = loop.to_manifest()
    path.write_text(json.dumps(manifest, indent=1))
    log.info("%s: loop %s", path, loop.label())
    return loop


if __name__ == "__main__":
    main()
