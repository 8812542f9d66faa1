"""Compare ways of spending more compute on one photo's alignment (issue #6 evidence).

The localization bar (final error within 15° in 80 % of episodes) is bounded by how
often a single image's estimate is within 15° (the reference image is estimated once).
This script measures, on the held-out photos the bench uses
(:func:`ispa_lab.heldout.heldout_photos`: held-out meshes drawn as ``ispa-eval`` draws
them, MATE nature backgrounds, seed 7), whether cheap test-time strategies raise that share:

``base``        the server's loop: CNN_G top-1 start, 5 iterations, τ 1°
``k2``          two CNN_G hypotheses, the more confident kept
``flip``        the loop on the mirrored photo, mirrored back ((θ, φ, ψ) → (−θ, φ, −ψ))
``pick_bf``     base or flip, whichever the pose head is more confident about
                (``AlignOptions(mirror=True)``)
``avg_bf``      their circular mean when they agree within 20°, else ``pick_bf``
``direct``      the direct classifier alone
``dstart``      the loop started from the direct classifier instead of CNN_G
``pick4``       the most confident of base, flip, dstart and dstart-on-the-mirror

Usage::

    python tools/compare_strategies.py --count 25 --json build/strategies.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ispa_lab.heldout import CATEGORIES, heldout_photos
from ispa_pose.aligner import Aligner, AlignOptions, AlignResult
from ispa_pose.geometry import Viewpoint, geodesic_error_deg, symmetric_error_deg, wrap_angle
from ispa_pose.model_set import ModelSet
from ispa_pose.preprocess import Box, template_render_side
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import TemplateRegistry


def circular_mean(a: float, b: float) -> float:
    """Mean of two angles, degrees."""
    x = np.deg2rad([a, b])
    return float(np.rad2deg(np.arctan2(np.sin(x).mean(), np.cos(x).mean())))


def strategies(
    al: Aligner, tr: TemplateRenderer, photo: np.ndarray, box: Box
) -> dict[str, Viewpoint]:
    """Every strategy's estimate for one photo."""
    opts = AlignOptions(tau=(1.0, 1.0, 1.0), max_iterations=5)
    pf = al.photo_features(photo, box)
    pff = al.mirrored_features(pf)
    runs: dict[str, tuple[Viewpoint, float]] = {}

    def keep(name: str, r: AlignResult, mirror: bool = False) -> None:
        runs[name] = (r.viewpoint.mirrored() if mirror else r.viewpoint, r.score)

    keep("base", al.align_features(tr, pf, opts))
    keep("k2", al.align_features(tr, pf, replace(opts, hypotheses=2)))
    keep("flip", al.align_features(tr, pff, opts), mirror=True)
    d = al.direct(pf)
    keep("dstart", al.align_features(tr, pf, replace(opts, start=d)))
    keep(
        "dstart_flip",
        al.align_features(tr, pff, replace(opts, start=al.direct(pff))),
        mirror=True,
    )
    out = {k: v for k, (v, _) in runs.items()}
    out["direct"] = d
    (b, bs), (f, fs) = runs["base"], runs["flip"]
    out["pick_bf"] = b if bs >= fs else f  # what AlignOptions(mirror=True) returns
    if abs(float(wrap_angle(b.azimuth - f.azimuth))) < 20:
        out["avg_bf"] = Viewpoint(
            circular_mean(b.azimuth, f.azimuth),
            (b.elevation + f.elevation) / 2,
            (b.tilt + f.tilt) / 2,
        )
    else:
        out["avg_bf"] = out["pick_bf"]
    out["pick4"] = max(
        (runs[k] for k in ("base", "flip", "dstart", "dstart_flip")), key=lambda z: z[1]
    )[0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--count", type=int, default=25, help="photos per category")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    ap.add_argument("--backgrounds", type=Path, default=Path("/usr/share/backgrounds/mate/nature"))
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    models = ModelSet.load(a.models)
    al = models.aligner()
    registry = TemplateRegistry.load(a.templates)
    t0 = time.perf_counter()
    photos = heldout_photos(a.index, [a.backgrounds], a.count * len(CATEGORIES), a.seed)
    print(f"{len(photos)} held-out photos in {time.perf_counter() - t0:.0f} s", flush=True)
    errors: dict[str, dict[str, list[float]]] = {}
    renderers: dict[str, TemplateRenderer] = {}
    try:
        for p in photos:
            template = registry.for_category(p.category)
            if p.category not in renderers:
                renderers[p.category] = models.template_renderer(
                    template, template_render_side(models.manifest.input_size)
                )
            tr = renderers[p.category]
            for name, est in strategies(al, tr, p.rgb, p.box).items():
                if template.symmetry > 1:
                    e = symmetric_error_deg(est, p.truth, template.symmetry)
                else:
                    e = geodesic_error_deg(est, p.truth)
                errors.setdefault(name, {}).setdefault(p.category, []).append(float(e))
    finally:
        for r in renderers.values():
            r.close()
    report: dict[str, dict[str, dict[str, float]]] = {}
    print(f"{'strategy':12s} {'category':12s} {'MedErr':>7s} {'<15°':>6s} {'<30°':>6s}")
    for name, per_cat in errors.items():
        per_cat = {**per_cat, "all": [x for v in per_cat.values() for x in v]}
        for cat, v in per_cat.items():
            arr = np.array(v)
            row = {
                "med_err_deg": round(float(np.median(arr)), 2),
                "within_15deg": round(float(np.mean(arr < 15)), 3),
                "within_30deg": round(float(np.mean(arr < 30)), 3),
                "n": len(arr),
            }
            report.setdefault(name, {})[cat] = row
            print(
                f"{name:12s} {cat:12s} {row['med_err_deg']:7.1f} {row['within_15deg']:6.2f} {row['within_30deg']:6.2f}"
            )
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(
            json.dumps(
                {"config": vars(a) | {"json": str(a.json)}, "report": report}, indent=1, default=str
            )
        )


if __name__ == "__main__":
    main()
