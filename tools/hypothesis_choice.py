"""Session 22's exploratory measurements around the reliability (docs/experiments/sessions.md).

``signals RECORDS...``: for candidate signal sets, a logistic model fitted on all records
files but one and its AUROC ("within 30°") on the one left out, per file::

    python tools/hypothesis_choice.py signals nf100.jsonl nf101.jsonl nfplain102.jsonl sh3d322.jsonl

``edges OUT.json -- ISPA-EVAL ARGS``: ``ispa-eval`` (give it ``--records``) that also scores
every refined hypothesis by edges, an input that does not share the networks' trunk: the
truncated chamfer distance (≤ 10 px at 160²) between the template render at the
hypothesis (outline, and shading edges inside it), cropped to its own box, and the Canny
edges of the photo's crop, and back::

    python tools/hypothesis_choice.py edges sh3d322-edges.json -- --hypotheses 4 --flip --count 50 \\
      --seed 322 --index data/sweethome3d/index.json --split test \\
      --backgrounds /usr/share/backgrounds/mate/nature --max-jump 45 --records sh3d322.jsonl

``choose RECORDS [--edges OUT.json]``: on records of k hypotheses (``--hypotheses 4 --flip``:
eight), the accuracy of k = 1, of the best-scored of the first two (``make eval``), of the
best-scored, the most reliable (``models/reliability.json``) and the best by edges of all
of them, of the best of them (the oracle), and of escalation: hypothesis 0 unless its
reliability is below t, else the most reliable.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ispa_lab import evaluate as E
from ispa_lab.reliability import auroc, fit
from ispa_pose.geometry import DEFAULT_DISTANCE, Viewpoint, relative_delta, symmetric_error_deg
from ispa_pose.preprocess import Box, mask_box, square_crop_matrix, warp
from ispa_pose.reliability import Reliability, signals
from ispa_pose.templates import TemplateRegistry

SIDE = 160
TRUNCATE_PX = 10.0


def _sym() -> dict[str, int]:
    reg = TemplateRegistry.load("templates")
    return {c: reg.for_category(c).symmetry for c in reg.categories}


def _read(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# -- signals ---------------------------------------------------------------------------
def _candidates(r: dict[str, Any], s: int) -> dict[str, float]:
    v = Viewpoint(*r["final"])
    logit, dsup, csup = signals(
        v, max(r["scores"]), r["direct_azimuth_p"], r["coarse_azimuth_p"], s
    )
    gap = abs(relative_delta(v, Viewpoint(*r["direct"]), s)[0])
    return {"score": logit, "direct_gap": min(gap, 90.0) / 90.0, "direct_support": dsup,
            "coarse_support": csup}  # fmt: skip


SETS = (
    ("score",),
    ("direct_gap",),
    ("direct_support",),
    ("score", "direct_gap"),
    ("score", "direct_support"),
    ("score", "direct_support", "coarse_support"),
)


def cmd_signals(paths: list[Path]) -> None:
    sym = _sym()
    files = []
    for p in paths:
        rs = _read(p)
        feats = [_candidates(r, sym[r["category"]]) for r in rs]
        right = np.array([r["symmetric_error_deg"] <= 30.0 for r in rs])
        files.append((feats, right))
    for names in SETS:
        scores = []
        for i, (feats, right) in enumerate(files):
            xs = [
                np.array([[f[n] for n in names] for f in fs])
                for j, (fs, _) in enumerate(files)
                if j != i
            ]
            ys = [rt for j, (_, rt) in enumerate(files) if j != i]
            w, b = fit(np.vstack(xs), np.concatenate(ys))
            x = np.array([[f[n] for n in names] for f in feats])
            scores.append(auroc(x @ w + b, right))
        print(f"{' + '.join(names):45s} " + " ".join(f"{a:.2f}" for a in scores))


# -- edges -----------------------------------------------------------------------------
def _edges(gray: np.ndarray) -> np.ndarray:
    v = float(np.median(gray))
    return cv2.Canny(gray, int(max(0, 0.66 * v)), int(min(255, 1.33 * v))) > 0


def edge_scores(
    tr: Any, rgb: np.ndarray, box: Box | None, hypotheses: list[Viewpoint]
) -> list[float]:
    """Per hypothesis: mean truncated distance, model edges → photo edges plus photo
    edges → model edges (pixels of a 160² crop; lower is a better fit)."""
    h, w = rgb.shape[:2]
    crop = warp(rgb, square_crop_matrix(box or Box(0.0, 0.0, float(w), float(h)), SIDE), SIDE)
    photo = _edges(cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY))
    to_photo = np.minimum(
        cv2.distanceTransform((~photo).astype(np.uint8), cv2.DIST_L2, 3), TRUNCATE_PX
    )
    out = []
    for v in hypotheses:
        r = tr.render(Viewpoint(v.azimuth, v.elevation, v.tilt, DEFAULT_DISTANCE))
        m = square_crop_matrix(
            mask_box(r.alpha > 0.5) or Box(0, 0, r.alpha.shape[1], r.alpha.shape[0]), SIDE
        )
        inside = warp(r.alpha.astype(np.float32), m, SIDE) > 0.5
        outline = (
            cv2.morphologyEx(inside.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
            > 0
        )
        model = outline | (_edges(cv2.cvtColor(warp(r.rgb, m, SIDE), cv2.COLOR_RGB2GRAY)) & inside)
        to_model = np.minimum(
            cv2.distanceTransform((~model).astype(np.uint8), cv2.DIST_L2, 3), TRUNCATE_PX
        )
        fwd = float(to_photo[model].mean()) if model.any() else TRUNCATE_PX
        bwd = float(to_model[photo].mean()) if photo.any() else TRUNCATE_PX
        out.append(fwd + bwd)
    return out


def cmd_edges(out: Path, args: list[str]) -> None:
    scores: list[list[float]] = []

    class WithEdges(E.Evaluation):
        def evaluate_one(self, tr, category, name, truth, rgb, box):  # type: ignore[no-untyped-def]
            o = super().evaluate_one(tr, category, name, truth, rgb, box)
            scores.append(edge_scores(tr, rgb, box, o.hypotheses))
            return o

    E.main(args, evaluation=WithEdges)
    out.write_text(json.dumps(scores))


# -- choose ----------------------------------------------------------------------------
def cmd_choose(path: Path, edges: Path | None) -> None:
    sym = _sym()
    model = Reliability.load("models")
    if model is None:
        raise SystemExit("models/ has no reliability.json")
    rs = _read(path)
    right, score, rel = [], [], []
    for r in rs:
        s, truth = sym[r["category"]], Viewpoint(*r["truth"])
        hyps = [Viewpoint(*h) for h in r["hypotheses"]]
        right.append([symmetric_error_deg(h, truth, s) <= 30.0 for h in hyps])
        score.append(r["scores"])
        rel.append([model(h, sc, r["direct_azimuth_p"], r["coarse_azimuth_p"], s)
                    for h, sc in zip(hyps, r["scores"], strict=True)])  # fmt: skip
    ok, sc, rl = np.array(right), np.array(score), np.array(rel)
    i = np.arange(len(rs))
    print(f"{path.name}: {len(rs)} photos, {ok.shape[1]} hypotheses each")
    print(
        f"  k = 1 {ok[:, 0].mean():.3f}; best-scored of the first two {ok[i, sc[:, :2].argmax(1)].mean():.3f}"
    )
    print(f"  of all: best-scored {ok[i, sc.argmax(1)].mean():.3f}, most reliable "
          f"{ok[i, rl.argmax(1)].mean():.3f}, oracle {ok.any(1).mean():.3f}")  # fmt: skip
    if edges is not None:
        ed = np.array(json.loads(edges.read_text()))
        logit = np.log(np.clip(sc, 1e-4, 1 - 1e-4) / (1 - np.clip(sc, 1e-4, 1 - 1e-4)))
        picks = {"edges": ok[i, ed.argmin(1)].mean()}
        for lam in (0.25, 0.5, 1.0, 2.0):
            picks[f"score logit − {lam:g}·edges"] = ok[i, (logit - lam * ed).argmax(1)].mean()
        print("  " + ", ".join(f"{k} {v:.3f}" for k, v in picks.items()))
    for t in (0.5, 0.6, 0.7, 0.8, 0.9):
        esc = rl[:, 0] < t
        pick = np.where(esc, rl.argmax(1), 0)
        print(f"  escalate below {t}: {esc.mean():.0%} of the photos, {ok[i, pick].mean():.3f}")


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "edges":
        rest = sys.argv[3:]
        cmd_edges(Path(sys.argv[2]), rest[1:] if rest[:1] == ["--"] else rest)
        return
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("signals")
    s.add_argument("records", type=Path, nargs="+")
    c = sub.add_parser("choose")
    c.add_argument("records", type=Path)
    c.add_argument("--edges", type=Path)
    sub.add_parser("edges", help="OUT.json -- ispa-eval args")
    a = ap.parse_args()
    if a.command == "signals":
        cmd_signals(a.records)
    else:
        cmd_choose(a.records, a.edges)


if __name__ == "__main__":
    main()
