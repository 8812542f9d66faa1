"""What kind of wrong view each miss is (``ispa-eval`` records).

A miss is an answer more than 30° from the truth (geodesic, modulo the template's symmetry).
Each miss is named by the simple transformation of the true azimuth θ that its azimuth is
nearest to (within 30°, modulo the template's symmetry), else by its azimuth error:

* ``turn`` θ + 180° (front and back swapped, the side swapped too);
* ``mirror`` −θ (left and right swapped: the other side, the same end nearer);
* ``reflection`` 180° − θ (the same side seen, front and back swapped: at an oblique or
  side view, the object turned towards the camera or away from it);
* ``other 60–120°`` / ``other`` for the rest (a table's mirror and reflection coincide
  modulo 180°; they count as ``mirror``).

Session 23 (docs/experiments/sessions.md)::

    python tools/miss_kinds.py k2-sh3d24.jsonl k2-nf11.jsonl
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from collections.abc import Iterable

from ispa_pose.geometry import Viewpoint, symmetric_error_deg, wrap_angle
from ispa_train.make_templates import SYMMETRY

MISS_DEG = 30.0
KINDS = ("turn", "mirror", "reflection", "other 60–120°", "other")


def azimuth_gap(a: float, b: float, symmetry: int) -> float:
    """|a − b| in degrees, modulo a ``symmetry``-fold turn."""
    period = 360.0 / symmetry
    d = abs(float(wrap_angle(a - b))) % period
    return min(d, period - d)


def kind(answer: Viewpoint, truth: Viewpoint, symmetry: int) -> str:
    """The kind of a miss (see the module docstring)."""
    t = truth.azimuth
    candidates = {"mirror": -t, "reflection": 180.0 - t, "turn": t + 180.0}
    if symmetry % 2 == 0:  # modulo 180° the reflection is the mirror, the turn no miss
        del candidates["reflection"], candidates["turn"]
    gaps = {k: azimuth_gap(answer.azimuth, v, symmetry) for k, v in candidates.items()}
    best = min(gaps, key=lambda k: (gaps[k], list(candidates).index(k)))
    if gaps[best] < MISS_DEG:
        return best
    err = azimuth_gap(answer.azimuth, t, symmetry)
    return "other 60–120°" if 60.0 <= err <= 120.0 else "other"


def count(records: Iterable[dict]) -> dict[str, Counter[str]]:
    """Per category (and ``all``): photos, misses and the misses of every kind."""
    out: dict[str, Counter[str]] = {}
    for r in records:
        sym = SYMMETRY[r["category"]]
        truth, final = Viewpoint(*r["truth"]), Viewpoint(*r["final"])
        for group in (r["category"], "all"):
            c = out.setdefault(group, Counter())
            c["photos"] += 1
            if symmetric_error_deg(final, truth, sym) > MISS_DEG:
                c["misses"] += 1
                c[kind(final, truth, sym)] += 1
    return out


def table(counts: dict[str, Counter[str]]) -> str:
    """A Markdown table of :func:`count`'s figures, ``all`` last."""
    rows = ["| category | photos | misses | " + " | ".join(KINDS) + " |"]
    rows.append("|---" * (3 + len(KINDS)) + "|")
    for g in sorted(counts, key=lambda g: (g == "all", g)):
        c = counts[g]
        rows.append(
            f"| {g} | {c['photos']} | {c['misses']} | "
            + " | ".join(str(c[k]) for k in KINDS)
            + " |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("records", nargs="+", help="ispa-eval --records files, pooled")
    records = []
    for path in ap.parse_args().records:
        with open(path) as f:
            records += [json.loads(line) for line in f if line.strip()]
    print(table(count(records)))


if __name__ == "__main__":
    main()
