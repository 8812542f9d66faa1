"""What ``AlignResponse.reliability`` costs an Align: in-process, paired, per photo.

Photos are template renders at random views (40: ten per category), aligned at the
model set's served loop settings; each alignment is timed, then the
reliability of its answer (the direct classifier's and CNN_G's azimuth probabilities and
the logistic model, ``Aligner.reliability``). Prints the medians and the median paired
ratio (Align + reliability) / Align::

    python tools/bench_reliability.py [--models models] [--json build/latency-reliability.json]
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
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--per-category", type=int, default=10)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    models = ModelSet.load(a.models, threads=1)
    if models.reliability is None:
        ap.error(f"{a.models} has no reliability.json (make reliability)")
    aligner = models.aligner()
    opts = AlignOptions.from_loop(models.loop)
    align_ms: list[float] = []
    reliability_ms: list[float] = []
    rng = np.random.default_rng(0)
    registry = TemplateRegistry.load(a.templates)
    for category in ("chair", "sofa", "bed", "diningtable"):
        template = registry.for_category(category)
        with models.template_renderer(template, 192) as renderer:
            for _ in range(a.per_category):
                vp = Viewpoint(float(rng.uniform(-180, 180)), float(rng.uniform(0, 40)), 0.0)
                photo = renderer.render(vp).rgb
                t0 = time.perf_counter()
                pf = aligner.photo_features(photo)
                result = aligner.align_features(renderer, pf, opts)
                t1 = time.perf_counter()
                aligner.reliability(pf, result, template.symmetry)
                t2 = time.perf_counter()
                align_ms.append((t1 - t0) * 1000)
                reliability_ms.append((t2 - t1) * 1000)
    al, rel = np.array(align_ms), np.array(reliability_ms)
    paired = float(np.median((al + rel) / al))
    print(f"Align p50 {np.median(al):.1f} ms; reliability p50 {np.median(rel):.2f} ms")
    print(f"median paired ratio (Align + reliability) / Align {paired:.3f}")
    if a.json:
        a.json.write_text(json.dumps({"align_ms": align_ms, "reliability_ms": reliability_ms,
                                      "median_paired_ratio": paired}))  # fmt: skip


if __name__ == "__main__":
    main()
