"""Can a view scorer tell a photo's true view from its 90°, 180° and 270° turns? (issue #15, item 4)

On ``ispa-eval``'s protocol (the same photos, any ``ispa-eval`` options), every photo is
aligned as usual and, besides, the template is rendered at the photo's true viewpoint and
at that viewpoint turned by 90°, 180° and 270° in azimuth (tables: 90° only, their
template being 180°-symmetric) and each render is scored three ways:

``cnn_r``        CNN_R's own confidence on the pair (what the loop ranks hypotheses by: its
                 trained ``aligned`` output, or the probability mass of Δθ within ±5°);
``correlation``  training-free: the α-weighted mean over the 10×10 cells of the dot product
                 of the photo's and the render's L2-normalized descriptors at the same cell
                 (the normalized correlation at zero displacement);
``trunk``        training-free: cosine of the photo's mean trunk feature and the render's
                 α-weighted mean trunk feature.

Prints, per category and pooled, how often the true view scores highest among its turns
(chance: 1/4, tables 1/2) and how often it beats its 180° turn. Usage::

    python tools/scorer_probe.py --index data/sweethome3d/index.json --split test \\
        --backgrounds /usr/share/backgrounds/mate/nature --count 50 --seed 7
"""

from __future__ import annotations

import sys
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

import ispa_lab.evaluate as evaluate
from ispa_pose.geometry import Viewpoint
from ispa_pose.preprocess import Box, prepare_render
from ispa_pose.rendering import TemplateRenderer

SCORERS = ("cnn_r", "correlation", "trunk")
TURNS = {"diningtable": (0.0, 90.0)}
DEFAULT_TURNS = (0.0, 90.0, 180.0, 270.0)


@dataclass
class ProbedEvaluation(evaluate.Evaluation):
    """:class:`~ispa_lab.evaluate.Evaluation` that also scores each photo's true view and
    its turns; ``scores[category]`` holds one {scorer: [score per turn]} per photo."""

    scores: dict[str, list[dict[str, list[float]]]] = field(default_factory=dict)

    def score(self, tr: TemplateRenderer, desc_a: np.ndarray, feat_a: np.ndarray,
              vp: Viewpoint) -> dict[str, float]:  # fmt: skip
        """The three scores of the template rendered at ``vp`` against the photo."""
        al = self.aligner
        rendered, r = al.render_template(tr, vp)
        prep = prepare_render(r.rgb, r.alpha, r.depth, rendered)
        fb = al.siamese(prep.image)
        _, conf = al.cnn_r(desc_a, fb["descriptors"], prep.alpha[None], al.cnn_d(prep.disparity))
        a = prep.alpha[0]
        w = max(float(a.sum()), 1e-6)
        corr = float((a * (desc_a[0] * fb["descriptors"][0]).sum(0)).sum() / w)
        ga = feat_a[0].reshape(feat_a.shape[1], -1).mean(1)
        gb = (fb["features"][0] * a).reshape(ga.shape[0], -1).sum(1) / w
        cos = float(ga @ gb / (np.linalg.norm(ga) * np.linalg.norm(gb) + 1e-9))
        return {"cnn_r": conf, "correlation": corr, "trunk": cos}

    def evaluate_one(self, tr: TemplateRenderer, category: str, name: str, truth: Viewpoint,
                     rgb: np.ndarray, box: Box | None) -> evaluate.Outcome:  # fmt: skip
        out = super().evaluate_one(tr, category, name, truth, rgb, box)
        pf = self.aligner.photo_features(rgb, box)
        per_turn = [
            self.score(
                tr,
                pf.descriptors,
                pf.features,
                Viewpoint(truth.azimuth + t, truth.elevation, 0.0).wrapped(),
            )  # fmt: skip
            for t in TURNS.get(category, DEFAULT_TURNS)
        ]
        self.scores.setdefault(category, []).append({s: [x[s] for x in per_turn] for s in SCORERS})
        return out


def summary(scores: dict[str, list[dict[str, list[float]]]]) -> str:
    """Per category: truth best of its turns, truth above its 180° turn, per scorer."""
    lines = ["| category | n | " + " | ".join(f"{s}: best · > 180°" for s in SCORERS) + " |"]
    lines.append("|---|---|" + "---|" * len(SCORERS))
    pooled: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0, 0])
    for cat, photos in sorted(scores.items()):
        cells = []
        for s in SCORERS:
            best = sum(int(np.argmax(p[s]) == 0) for p in photos)
            has_flip = len(photos[0][s]) == 4
            flip = sum(int(p[s][0] > p[s][2]) for p in photos) if has_flip else 0
            pooled[s][0] += best
            pooled[s][1] += len(photos)
            pooled[s][2] += flip
            pooled[s][3] += len(photos) if has_flip else 0
            cells.append(
                f"{best}/{len(photos)} · " + (f"{flip}/{len(photos)}" if has_flip else "—")
            )
        lines.append(f"| {cat} | {len(photos)} | " + " | ".join(cells) + " |")
    n = next(iter(pooled.values()))[1] if pooled else 0
    cells = [f"{pooled[s][0]}/{pooled[s][1]} · {pooled[s][2]}/{pooled[s][3]}" for s in SCORERS]
    lines.append(f"| pooled | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, list[dict[str, list[float]]]]:
    """Run ``ispa-eval``'s main with :class:`ProbedEvaluation`, print the summary and
    return the scores."""
    made: list[ProbedEvaluation] = []

    def factory(**kw: object) -> ProbedEvaluation:
        made.append(ProbedEvaluation(**kw))  # type: ignore[arg-type]
        return made[-1]

    evaluate.main(argv, evaluation=factory)
    print(summary(made[0].scores))
    return made[0].scores


if __name__ == "__main__":
    main(sys.argv[1:])
