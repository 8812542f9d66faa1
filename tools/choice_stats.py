"""How often the scorer picked the right hypothesis where the choice mattered (``ispa-eval`` records).

For each records file (``ispa-eval --records``): the photos whose hypotheses are split (at least one
within 30° of the truth and at least one beyond, modulo the template's symmetry), how many of
those the scorer's pick got right, and for every wrong pick its category, azimuth turn from the
truth and error. Session 18 (docs/experiments/sessions.md)::

    python tools/choice_stats.py k2-sh3d16.jsonl ks-sh3d16.jsonl
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ispa_pose.geometry import Viewpoint, symmetric_error_deg, wrap_angle
from ispa_train.make_templates import SYMMETRY


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("records", nargs="+")
    for path in ap.parse_args().records:
        photos = right = 0
        wrong: list[tuple[str, int, int]] = []
        with open(path) as f:
            for line in f:
                r = json.loads(line)
                truth = Viewpoint(*r["truth"])
                errors = [
                    symmetric_error_deg(Viewpoint(*h), truth, SYMMETRY[r["category"]])
                    for h in r["hypotheses"]
                ]
                ok = [e < 30.0 for e in errors]
                photos += 1
                if any(ok) and not all(ok):
                    pick = int(np.argmax(r["scores"]))
                    if ok[pick]:
                        right += 1
                    else:
                        turn = float(wrap_angle(r["hypotheses"][pick][0] - r["truth"][0]))
                        wrong.append((r["category"], round(turn), round(errors[pick])))
        split = right + len(wrong)
        print(
            f"{path}: {photos} photos, {split} split, the scorer right on {right}, wrong on {len(wrong)}"
        )
        for c, turn, err in sorted(wrong):
            print(f"  {c}: picked a view turned {turn:+d}° ({err}° off)")


if __name__ == "__main__":
    main()
