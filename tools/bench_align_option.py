"""Paired in-process latency of Align with one boolean AlignOptions field off and on.

Photos are template renders at random views (40: ten per category); each photo is aligned
with both settings, in alternating order, at the model set's served loop settings
otherwise. Prints the medians and their ratio; ``--json`` keeps every
timing. Used for ``mirror_average`` (docs/experiments/sessions.md, session 13):
``ispa-bench`` times the server's default options only::

    python tools/bench_align_option.py mirror_average --json build/latency-mirror-average.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from ispa_pose.aligner import AlignOptions  # noqa: E402
from ispa_pose.geometry import Viewpoint  # noqa: E402
from ispa_pose.model_set import ModelSet  # noqa: E402
from ispa_pose.templates import TemplateRegistry  # noqa: E402


def main() -> None:
    flags = [f.name for f in fields(AlignOptions) if f.type in (bool, "bool")]
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("option", choices=flags)
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--per-category", type=int, default=10)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    models = ModelSet.load(a.models, threads=1)
    aligner = models.aligner()
    variants = {
        "off": AlignOptions.from_loop(models.loop),
        "on": AlignOptions.from_loop(models.loop, **{a.option: True}),
    }
    ms: dict[str, list[float]] = {"off": [], "on": []}
    iters: dict[str, list[int]] = {"off": [], "on": []}
    rng = np.random.default_rng(0)
    registry = TemplateRegistry.load(a.templates)
    for category in ("chair", "sofa", "bed", "diningtable"):
        with models.template_renderer(registry.for_category(category), 192) as renderer:
            for i in range(a.per_category):
                vp = Viewpoint(float(rng.uniform(-180, 180)), float(rng.uniform(0, 40)), 0.0)
                photo = renderer.render(vp).rgb
                for name in ("off", "on") if i % 2 else ("on", "off"):
                    t0 = time.perf_counter()
                    result = aligner.align(renderer, photo, options=variants[name])
                    ms[name].append((time.perf_counter() - t0) * 1000)
                    iters[name].append(result.iterations)
    p50 = {k: float(np.median(v)) for k, v in ms.items()}
    paired = float(np.median(np.array(ms["on"]) / np.array(ms["off"])))
    for k in ("off", "on"):
        print(f"{a.option} {k}: Align p50 {p50[k]:.1f} ms, mean iterations {np.mean(iters[k]):.2f}")
    print(f"ratio of medians {p50['on'] / p50['off']:.3f}, median paired ratio {paired:.3f}")
    if a.json:
        a.json.write_text(json.dumps({"option": a.option, "ms": ms, "iterations": iters, "p50_ms": p50,
                                      "ratio_of_medians": p50["on"] / p50["off"], "median_paired_ratio": paired}))  # fmt: skip


if __name__ == "__main__":
    main()
