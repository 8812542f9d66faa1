"""Paired in-process latency of Align with two model sets, the same photos and options.

As ``tools/bench_align_option.py`` (40 template renders at random views, ten per
category; A's served loop settings otherwise), but each photo is aligned by both model
sets in alternating order, at k = 1 and at ``--hypotheses``. Prints the medians and their paired ratio (B ÷ A);
``--json`` keeps every timing. Used for the retrained scorer (docs/experiments/sessions.md,
session 18)::

    python tools/bench_model_sets.py models build/models-scorer --json build/latency-scorer.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from ispa_pose.aligner import AlignOptions  # noqa: E402
from ispa_pose.geometry import Viewpoint  # noqa: E402
from ispa_pose.model_set import ModelSet  # noqa: E402
from ispa_pose.templates import TemplateRegistry  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("a", type=Path, help="model set A (e.g. models)")
    ap.add_argument("b", type=Path, help="model set B")
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--per-category", type=int, default=10)
    ap.add_argument("--hypotheses", type=int, default=2)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    sets = {"A": ModelSet.load(a.a, threads=1), "B": ModelSet.load(a.b, threads=1)}
    aligners = {k: m.aligner() for k, m in sets.items()}
    options = {
        k: AlignOptions.from_loop(sets["A"].loop.with_overrides(hypotheses=k))
        for k in (1, a.hypotheses)
    }
    ms: dict[str, list[float]] = {f"{s}k{k}": [] for s in sets for k in options}
    rng = np.random.default_rng(0)
    registry = TemplateRegistry.load(a.templates)
    for category in ("chair", "sofa", "bed", "diningtable"):
        template = registry.for_category(category)
        with sets["A"].template_renderer(template, 192) as renderer:
            for i in range(a.per_category):
                vp = Viewpoint(float(rng.uniform(-180, 180)), float(rng.uniform(0, 40)), 0.0)
                photo = renderer.render(vp).rgb
                for k, opts in options.items():
                    for s in ("A", "B") if i % 2 else ("B", "A"):
                        t0 = time.perf_counter()
                        aligners[s].align(renderer, photo, options=opts)
                        ms[f"{s}k{k}"].append((time.perf_counter() - t0) * 1000)
    out: dict[str, object] = {"a": str(a.a), "b": str(a.b), "ms": ms}
    for k in options:
        pa, pb = (float(np.median(ms[f"{s}k{k}"])) for s in ("A", "B"))
        paired = float(np.median(np.array(ms[f"Bk{k}"]) / np.array(ms[f"Ak{k}"])))
        print(
            f"k = {k}: Align p50 A {pa:.1f} ms, B {pb:.1f} ms; median paired ratio B/A {paired:.3f}"
        )
        out[f"k{k}"] = {"p50_a_ms": pa, "p50_b_ms": pb, "median_paired_ratio": paired}
    if a.json:
        a.json.write_text(json.dumps(out))


if __name__ == "__main__":
    main()
