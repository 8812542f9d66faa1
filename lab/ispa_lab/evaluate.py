"""Held-out evaluation with the serving loop (``ispa-eval``; onnxruntime only, no torch).

Renders meshes never seen in training at PASCAL3D+-like viewpoints, lit and textured at
random, composited over background photos not used in training, cropped to the object
box with jitter, and runs exactly the server's :class:`~ispa_pose.aligner.Aligner`.
Reports per category the coarse classifier alone, the first iteration and the final
estimate (MedErr, Acc_π/6, Acc_π/8, Acc_π/12), mean iterations, the share of gross
errors (> 90°) with one and with k hypotheses, the symmetry-aware figures, and the
direct-classification baseline on the same photos.

Two sources of meshes, and real photos::

    ispa-eval --index data/sweethome3d/index.json --split test ...
    ispa-eval --meshes DIR --category chair --up z --front=-y ...
    ispa-eval --photos DIR          # DIR/labels.json: {file: {category, azimuth, ...}}

With ``--photos`` the photos are the user's: ``labels.json`` maps a file name to
``{"category", "azimuth", "elevation", "tilt", "box": [x0, y0, x1, y1]}`` (degrees in
PASCAL3D+'s convention; ``tilt`` and ``box`` optional, no box = the whole photo; keys
starting with ``_`` are ignored). The report and table are the synthetic evaluation's;
``--misses DIR`` writes a picture of every photo whose final error exceeds 30°.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ispa_lab.reliability import sentence as reliability_sentence
from ispa_lab.reliability import summary as reliability_summary
from ispa_pose.aligner import Aligner, AlignOptions, AlignStep
from ispa_pose.geometry import (
    YFOV_DEG,
    Viewpoint,
    acc_at,
    distance_for_fov,
    geodesic_error_deg,
    med_err,
    symmetric_error_deg,
)
from ispa_pose.limits import DEFAULT_IMAGE_SIZE
from ispa_pose.meshes import load_canonical, to_scene
from ispa_pose.model_set import ModelSet
from ispa_pose.preprocess import Box, template_render_side
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import TemplateRegistry
from ispa_train.synthesis import load_backgrounds, sample_viewpoint, synthesize

log = logging.getLogger(__name__)

PHOTO_SIZE = 256
PHOTO_DISTANCE = 3.0
TEMPLATE_SIZE = DEFAULT_IMAGE_SIZE
"""Template render side for the shipped networks' 160² input (the server's default); an
evaluation renders at :func:`~ispa_pose.preprocess.template_render_side` of its models'
input (:attr:`Evaluation.template_size`), which is this for 160²."""
GROSS_DEG = 90.0


def metrics(errors: list[float] | np.ndarray) -> dict[str, float]:
    """MedErr and Acc_π/6, Acc_π/8, Acc_π/12 of geodesic errors in degrees."""
    e = np.asarray(errors, dtype=np.float64)
    return {
        "med_err_deg": round(med_err(e), 3),
        "acc_pi_6": round(acc_at(e, 30.0), 4),
        "acc_pi_8": round(acc_at(e, 22.5), 4),
        "acc_pi_12": round(acc_at(e, 15.0), 4),
    }


def randomize_untextured(scene: trimesh.Scene, rng: np.random.Generator) -> trimesh.Scene:
    """Give geometries without texture or colours a random flat colour (meshes from the wild)."""
    for g in scene.geometry.values():
        vis = g.visual
        if isinstance(vis, trimesh.visual.ColorVisuals) and not vis.defined:
            g.visual = trimesh.visual.ColorVisuals(g, face_colors=[*rng.integers(40, 230, 3), 255])
    return scene


SYMMETRY_IOU = 0.95
SYMMETRY_COLOUR = 0.03
"""A turn is a symmetry of an instance's appearance when its renders, turned, overlap
their unturned silhouettes by this IoU and differ by at most this mean colour (0–1)."""


def appearance_symmetry(renderer: TemplateRenderer) -> int:
    """Order of the symmetry about +z (4, 2 or 1) of how the renderer's object *looks*.

    The object is rendered at 16 views (elevations 10° and 30°, every 45° of azimuth)
    and again turned by 90° and by 180°: a turn whose renders match (silhouette IoU ≥
    :data:`SYMMETRY_IOU`, mean colour difference inside the silhouettes ≤
    :data:`SYMMETRY_COLOUR`) is one no photo can tell apart.  Renders, not geometry: a
    bed whose headboard is a little taller than its footboard, or whose pillows lie at
    one end, has a nearly symmetric surface, but a photo tells its ends apart.
    """

    views = [Viewpoint(float(az), el, 0.0) for el in (10.0, 30.0) for az in range(0, 360, 45)]
    base = [renderer.render(v) for v in views]

    def matches(turn: float) -> bool:
        ious, diffs = [], []
        for v, a in zip(views, base, strict=True):
            b = renderer.render(v.moved((turn, 0.0, 0.0)))
            ma, mb = a.alpha > 0.5, b.alpha > 0.5
            union = ma | mb
            ious.append((ma & mb).sum() / max(1, union.sum()))
            diff = np.abs(a.rgb.astype(np.float32) - b.rgb.astype(np.float32)).mean(-1)
            diffs.append(float(diff[union].mean()) / 255.0 if union.any() else 0.0)
        return bool(np.mean(ious) >= SYMMETRY_IOU and np.mean(diffs) <= SYMMETRY_COLOUR)

    if not matches(180.0):
        return 1
    return 4 if matches(90.0) else 2


def combined_symmetry(template: int, instance: int) -> int:
    """Symmetry order of a photo of an instance (``instance``: :func:`appearance_symmetry`)
    judged against a template of symmetry ``template`` (0 = continuous wins)."""
    return 0 if 0 in (template, instance) else math.lcm(max(1, template), max(1, instance))


@dataclass
class Outcome:
    """One evaluated photo."""

    category: str
    mesh: str
    truth: Viewpoint
    coarse: Viewpoint
    first: Viewpoint
    final: Viewpoint
    final_k1: Viewpoint
    per_iteration: list[Viewpoint]
    iterations: int
    direct: Viewpoint | None = None
    ms: float = 0.0
    hypotheses: list[Viewpoint] = field(default_factory=list)
    """The final estimate of every hypothesis refined (the winner among them)."""
    confidences: list[float] = field(default_factory=list)
    """CNN_R's confidence at every step of the winner (``per_iteration``'s)."""
    scores: list[float] = field(default_factory=list)
    """The scorer's score of every hypothesis (``hypotheses``'s)."""
    instance_symmetry: int = 1
    """The photographed instance's own symmetry order about +z (real photos: 1)."""
    start: Viewpoint | None = None
    """Where the winning hypothesis started (CNN_G's azimuth, the direct estimate, or the
    truth with ``--start-at-truth``)."""
    guarded: bool = False
    """The consensus guard (``--guard``) answered the direct estimate instead of the loop's."""
    box: Box | None = None
    """The box the photo was aligned in (None: the whole photo)."""
    photo_size: tuple[int, int] | None = None
    """The photo's (width, height) in pixels."""
    models: str | None = None
    """Folder of the model set that aligned the photo (``--models`` or the category's
    ``--category-models``)."""
    reliability: float | None = None
    """The model set's reliability of ``final`` (``ispa_pose.reliability``; None: none)."""
    coarse_azimuth_p: list[float] = field(default_factory=list)
    """CNN_G's azimuth probabilities (its sectors from −180°; with the direct baseline),
    the reliability model's inputs with ``direct_azimuth_p`` (``python -m ispa_lab.reliability``)."""
    direct_azimuth_p: list[float] = field(default_factory=list)
    """The direct classifier's azimuth probabilities (360 1° classes from −180°)."""
    all_steps: list[AlignStep] = field(default_factory=list)
    """Every step of every hypothesis, in the order computed (``--all-steps``)."""
    starts: list[Viewpoint] = field(default_factory=list)
    """Every hypothesis' starting viewpoint, in hypothesis order (``--all-steps``)."""
    features_ms: float = 0.0
    """Time of the photo's features and CNN_G (the per-request part of the loop's cost)."""

    def instance_error_deg(self, symmetry: int = 1) -> float:
        """Final error modulo the template's ``symmetry`` and the instance's own."""
        return symmetric_error_deg(
            self.final, self.truth, combined_symmetry(symmetry, self.instance_symmetry)
        )

    def record(self, symmetry: int = 1) -> dict[str, Any]:
        """This outcome as one JSON-able record (``ispa-eval --records``); ``symmetry``
        is the template's (for ``symmetric_error_deg``)."""

        def vp(v: Viewpoint | None) -> list[float] | None:
            return None if v is None else [round(float(x), 3) for x in v.angles()]

        return {
            "category": self.category,
            "mesh": self.mesh,
            "truth": vp(self.truth),
            "coarse": vp(self.coarse),
            "start": vp(self.start),
            "final": vp(self.final),
            "final_k1": vp(self.final_k1),
            "per_iteration": [vp(v) for v in self.per_iteration],
            "confidences": [round(float(c), 5) for c in self.confidences],
            "hypotheses": [vp(v) for v in self.hypotheses],
            "scores": [round(float(c), 5) for c in self.scores],
            "direct": vp(self.direct),
            "error_deg": round(geodesic_error_deg(self.final, self.truth), 3),
            "symmetric_error_deg": round(symmetric_error_deg(self.final, self.truth, symmetry), 3),
            "direct_symmetric_error_deg": None
            if self.direct is None
            else round(symmetric_error_deg(self.direct, self.truth, symmetry), 3),
            "instance_symmetry": self.instance_symmetry,
            "instance_symmetric_error_deg": round(self.instance_error_deg(symmetry), 3),
            "guarded": self.guarded,
            "models": self.models,
            "reliability": None if self.reliability is None else round(self.reliability, 5),
            "coarse_azimuth_p": [round(float(p), 4) for p in self.coarse_azimuth_p],
            "direct_azimuth_p": [round(float(p), 4) for p in self.direct_azimuth_p],
            "box": None
            if self.box is None
            else [round(float(x), 1) for x in (self.box.x0, self.box.y0, self.box.x1, self.box.y1)],
            "photo_size": None if self.photo_size is None else list(self.photo_size),
            **(
                {
                    "starts": [vp(v) for v in self.starts],
                    "features_ms": round(self.features_ms, 3),
                    "steps": [
                        {
                            "hypothesis": st.hypothesis,
                            "index": st.index,
                            "updated": vp(st.updated),
                            "confidence": round(float(st.confidence), 6),
                            "ms": round(
                                st.timings.render_ms
                                + st.timings.features_ms
                                + st.timings.inference_ms,
                                3,
                            ),
                        }
                        for st in self.all_steps
                    ],
                }
                if self.all_steps
                else {}
            ),
        }


def best_hypothesis_error(o: Outcome, symmetry: int = 1) -> float:
    """Error of the hypothesis closest to the truth (the final estimate when none recorded),
    modulo the template's ``symmetry`` (1: none; see ``symmetric_error_deg``)."""
    return min(symmetric_error_deg(v, o.truth, symmetry) for v in (o.hypotheses or [o.final]))


MISS_DEG = 30.0
NOT_CATEGORIES = ("mean", "config", "pooled", "parts_foreground")
"""Report keys that are not categories."""


@dataclass(frozen=True)
class LabelledPhoto:
    """A real photo with its labelled viewpoint."""

    name: str
    category: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    truth: Viewpoint
    box: Box | None
    mask: np.ndarray | None = None
    """(H, W) bool: the object's pixels (``labels.json``'s ``mask``, a PNG), or None."""


def mask_scores(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """IoU, precision and recall of a predicted object mask against the true one."""
    inter = float(np.logical_and(pred, truth).sum())
    union = float(np.logical_or(pred, truth).sum())
    p, t = float(pred.sum()), float(truth.sum())
    return (inter / union if union else 1.0, inter / p if p else 0.0, inter / t if t else 1.0)


def box_mask(box: Box | None, shape: tuple[int, ...]) -> np.ndarray:
    """The box as an object mask (the whole photo without one)."""
    m = np.zeros(shape[:2], bool)
    if box is None:
        m[:] = True
        return m
    x0, y0, x1, y1 = (round(float(v)) for v in (box.x0, box.y0, box.x1, box.y1))
    m[max(0, y0) : max(0, y1), max(0, x0) : max(0, x1)] = True
    return m


def mask_summary(scores: Sequence[tuple[float, float, float]]) -> dict[str, float]:
    """Medians of IoU, precision and recall over images."""
    a = np.asarray(scores, np.float64).reshape(-1, 3)
    med = np.median(a, axis=0) if len(a) else np.full(3, np.nan)
    return {
        "count": len(a),
        "median_iou": round(float(med[0]), 4),
        "median_precision": round(float(med[1]), 4),
        "median_recall": round(float(med[2]), 4),
    }


def read_labelled_photos(folder: Path, categories: list[str] | None = None) -> list[LabelledPhoto]:
    """Read ``folder/labels.json`` and its photos (see the module docstring for the format).

    Raises
    ------
    ValueError
        On a label without category/azimuth/elevation, a malformed box or a missing photo.
    """
    import cv2

    labels = json.loads((folder / "labels.json").read_text())
    out = []
    for name, lab in sorted(labels.items()):
        if name.startswith("_"):
            continue
        if not isinstance(lab, dict) or not {"category", "azimuth", "elevation"} <= set(lab):
            raise ValueError(f"{name}: a label needs category, azimuth and elevation")
        if categories and lab["category"] not in categories:
            continue
        img = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{name}: not found or not an image in {folder}")
        box = None
        if lab.get("box") is not None:
            b = [float(x) for x in lab["box"]]
            if len(b) != 4 or b[2] <= b[0] or b[3] <= b[1]:
                raise ValueError(f"{name}: box must be [x0, y0, x1, y1] with x1 > x0, y1 > y0")
            box = Box(*b)
        truth = Viewpoint(
            float(lab["azimuth"]), float(lab["elevation"]), float(lab.get("tilt", 0.0))
        ).wrapped()
        mask = None
        if lab.get("mask") is not None:
            m = cv2.imread(str(folder / str(lab["mask"])), cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != img.shape[:2]:
                raise ValueError(f"{name}: mask must be an image of the photo's size")
            mask = m > 127
        out.append(
            LabelledPhoto(
                name,
                str(lab["category"]),
                cv2.cvtColor(img, cv2.COLOR_BGR2RGB),
                truth,
                box,
                mask,
            )  # fmt: skip
        )
    if not out:
        raise ValueError(f"no labelled photos in {folder / 'labels.json'}")
    return out


def write_miss(path: Path, ph: LabelledPhoto, out: Outcome, tr: TemplateRenderer) -> None:
    """The photo beside the template at the labelled and at the estimated viewpoint."""
    import cv2

    h = 240
    img = ph.image
    if ph.box is not None:
        b = ph.box
        img = img[max(int(b.y0), 0) : int(b.y1), max(int(b.x0), 0) : int(b.x1)]
    img = cv2.resize(img, (max(1, round(img.shape[1] * h / img.shape[0])), h))
    panels = [img]
    for vp, label in ((out.truth, "label"), (out.final, "estimate")):
        r = tr.render(vp)
        panel = cv2.resize(r.rgb, (h, h))
        text = f"{label} {vp.azimuth:.0f}/{vp.elevation:.0f}/{vp.tilt:.0f}"
        cv2.putText(panel, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(panel)
    err = geodesic_error_deg(out.final, out.truth)
    strip = np.hstack(panels)
    cv2.putText(
        strip,
        f"{ph.name}: {err:.0f} deg off",
        (6, h - 8),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (255, 255, 0),
        1,
        cv2.LINE_AA,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), strip[..., ::-1])


@dataclass
class Evaluation:
    """Runs the protocol over a set of meshes per category."""

    models: ModelSet
    templates: TemplateRegistry
    backgrounds: list[np.ndarray]
    options: AlignOptions
    direct: bool = False
    """Also run the direct-classification baseline (the model set's ``direct``)."""
    template_multisample: int | None = None
    """Override of the manifest's template MSAA (``--template-multisample``); None = as trained."""
    photo_fov_deg: float = YFOV_DEG
    """Field of view of the synthetic photos (``--photo-fov``); the camera moves closer
    for a wider one so the object keeps its size (:func:`distance_for_fov`)."""
    start_at_truth: bool = False
    """Start the loop at each photo's true viewpoint (``--start-at-truth``), a diagnostic:
    how far CNN_R walks away from a perfect start is the loop's floor on these shapes."""
    category_models: dict[str, ModelSet] = field(default_factory=dict)
    """Per-category model sets (``--category-models C=DIR``): photos of C are aligned by
    that set instead of ``models`` (per-category networks, the paper's iSPA-Net, against
    one shared set, its iSPA-Net_S)."""
    parts: bool = False
    """Transfer the template's parts onto every photo that has a ``mask`` (``--parts``)
    and score the labelled pixels as the object's mask (:attr:`parts_scores`)."""
    parts_scores: list[dict[str, Any]] = field(default_factory=list)
    all_steps: bool = False
    """Keep every step of every hypothesis in the outcomes (``--all-steps``): what
    ``ispa_lab.loop_sweep`` needs to replay the loop at fewer iterations, a larger τ or
    fewer hypotheses."""
    outcomes: list[Outcome] = field(default_factory=list)

    def __post_init__(self) -> None:
        for c, m in self.category_models.items():
            if c not in self.templates.categories:
                raise ValueError(f"no template of category {c!r} for its model set")
            for what in ("input_size", "template_multisample"):
                if getattr(m.manifest, what) != getattr(self.models.manifest, what):
                    raise ValueError(
                        f"{c}'s model set has another {what} than --models "
                        f"({getattr(m.manifest, what)} against {getattr(self.models.manifest, what)})"
                    )
        self._aligners = {c: m.aligner() for c, m in self.category_models.items()}

    @functools.cached_property
    def aligner(self) -> Aligner:
        """The server's aligner with the models' bins."""
        return self.models.aligner()

    def models_for(self, category: str) -> ModelSet:
        """The model set that aligns photos of ``category``."""
        return self.category_models.get(category, self.models)

    def aligner_for(self, category: str) -> Aligner:
        """:attr:`aligner`, or the aligner of the category's own model set."""
        return self._aligners[category] if category in self._aligners else self.aligner

    @property
    def template_size(self) -> int:
        """Side the template is rendered at, as the networks were trained."""
        return template_render_side(self.models.manifest.input_size)

    def evaluate_one(
        self,
        tr: TemplateRenderer,
        category: str,
        name: str,
        truth: Viewpoint,
        rgb: np.ndarray,
        box: Box | None,
    ) -> Outcome:
        """Align one photo as the server does, record and return its :class:`Outcome`."""
        t0 = time.perf_counter()
        aligner = self.aligner_for(category)
        pf = aligner.photo_features(rgb, box)
        opts = self.options
        if self.start_at_truth:
            opts = replace(opts, start=Viewpoint(truth.azimuth, truth.elevation, truth.tilt))
        kept: list[AlignStep] = []
        res = aligner.align_features(tr, pf, opts, on_step=kept.append if self.all_steps else None)
        ms = (time.perf_counter() - t0) * 1000
        steps = res.trajectory
        # The k = 1 answer is hypothesis 0; its first step is not kept when
        # another hypothesis wins, so "first" is taken from the winner.
        out = Outcome(
            category=category,
            mesh=name,
            truth=truth,
            coarse=aligner.coarse(pf, 1)[0][0],
            first=steps[0].updated,
            final=res.viewpoint,
            final_k1=res.alternatives[0][0] if res.alternatives else res.viewpoint,
            per_iteration=[s.updated for s in steps],
            iterations=res.iterations,
            ms=ms,
            hypotheses=[v for v, _ in res.alternatives] or [res.viewpoint],
            confidences=[s.confidence for s in steps],
            scores=[c for _, c in res.alternatives] or [res.score],
            start=res.coarse,
            guarded=res.guarded,
            box=box,
            photo_size=(int(rgb.shape[1]), int(rgb.shape[0])),
            models=str(self.models_for(category).networks.root),
            all_steps=kept,
            features_ms=res.timings.features_ms
            - sum(st.timings.features_ms for st in kept)
            + res.timings.coarse_ms,
        )
        if self.all_steps:
            out.starts = (
                [opts.start.wrapped()]
                if opts.start is not None
                else [v for v, _ in aligner.coarse(pf, opts.hypotheses)]
            )
        if self.direct:
            out.direct = aligner.direct(pf)
            direct_p, coarse_p = aligner.azimuth_probabilities(pf)
            out.direct_azimuth_p, out.coarse_azimuth_p = direct_p.tolist(), coarse_p.tolist()
            out.reliability = aligner.reliability(
                pf, res, self.templates.for_category(category).symmetry
            )
        self.outcomes.append(out)
        return out

    def run_category(
        self,
        category: str,
        meshes: list[tuple[str, trimesh.Scene]],
        count: int,
        seed: int,
        misses: Path | None = None,
    ) -> None:
        """Evaluate ``count`` photos of ``meshes`` (cycled) for one category; with
        ``misses``, picture every photo more than 30° off (modulo the template's symmetry)."""
        rng = np.random.default_rng(seed)
        template = self.templates.for_category(category)
        tr = self.models_for(category).template_renderer(
            template, self.template_size, multisample=self.template_multisample
        )
        pr = TemplateRenderer(meshes[0][1], PHOTO_SIZE, yfov_deg=self.photo_fov_deg)
        distance = distance_for_fov(PHOTO_DISTANCE, self.photo_fov_deg)
        try:
            orders = {}
            for name, scene in meshes:
                pr.set_object(scene)
                orders[name] = appearance_symmetry(pr)
            for i in range(count):
                name, scene = meshes[i % len(meshes)]
                pr.set_object(scene)
                v = sample_viewpoint(rng)
                truth = Viewpoint(v.azimuth, v.elevation, v.tilt, distance)
                photo = synthesize(rng, pr, self.backgrounds, truth)
                out = self.evaluate_one(tr, category, name, truth, photo.full, photo.box)
                out.instance_symmetry = orders[name]
                if (
                    misses is not None
                    and symmetric_error_deg(out.final, truth, template.symmetry) > MISS_DEG
                ):
                    stem = f"{category}-{i:03d}-{name.replace('/', '_')}"
                    ph = LabelledPhoto(stem, category, photo.full, truth, photo.box)
                    write_miss(misses / f"{stem}.png", ph, out, tr)
        finally:
            tr.close()
            pr.close()

    def run_photos(self, photos: list[LabelledPhoto], misses: Path | None = None) -> None:
        """Evaluate labelled real photos (one template renderer per category)."""
        by_cat: dict[str, list[LabelledPhoto]] = {}
        for ph in photos:
            by_cat.setdefault(ph.category, []).append(ph)
        for category, group in sorted(by_cat.items()):
            template = self.templates.for_category(category)
            tr = self.models_for(category).template_renderer(
                template, self.template_size, multisample=self.template_multisample
            )
            try:
                for ph in group:
                    out = self.evaluate_one(tr, category, ph.name, ph.truth, ph.image, ph.box)
                    if misses is not None and geodesic_error_deg(out.final, out.truth) > MISS_DEG:
                        write_miss(misses / f"{Path(ph.name).stem}.png", ph, out, tr)
                    if self.parts and ph.mask is not None:
                        self.score_parts(tr, ph, out.final)
            finally:
                tr.close()

    def score_parts(self, tr: TemplateRenderer, ph: LabelledPhoto, viewpoint: Viewpoint) -> None:
        """Transfer parts at ``viewpoint`` and score the labelled pixels against the mask."""
        from ispa_pose.part_transfer import transfer_parts

        assert ph.mask is not None
        aligner = self.aligner_for(ph.category)
        pf = aligner.photo_features(ph.image, ph.box)
        n = len(self.templates.for_category(ph.category).part_names)
        got = transfer_parts(aligner, tr, ph.image, pf, viewpoint, n)
        iou, precision, recall = mask_scores(got.labels > 0, ph.mask)
        self.parts_scores.append({
            "photo": ph.name, "category": ph.category, "iou": round(iou, 4),
            "precision": round(precision, 4), "recall": round(recall, 4),
            "box_iou": round(mask_scores(box_mask(ph.box, ph.mask.shape), ph.mask)[0], 4),
        })  # fmt: skip

    def parts_report(self) -> dict[str, Any] | None:
        """The object mask's medians over the photos with a mask, and the box's."""
        if not self.parts_scores:
            return None
        rows = self.parts_scores
        summary = mask_summary([(r["iou"], r["precision"], r["recall"]) for r in rows])
        summary["box_median_iou"] = round(float(np.median([r["box_iou"] for r in rows])), 4)
        return {**summary, "photos": rows}

    def report(self, max_iterations: int) -> dict[str, Any]:
        """The JSON report: per category and averaged over categories."""
        rep: dict[str, Any] = {}
        cats = list(dict.fromkeys(o.category for o in self.outcomes))
        for c in cats:
            os_ = [o for o in self.outcomes if o.category == c]
            sym = self.templates.for_category(c).symmetry

            def err(vs: list[Viewpoint], os_: list[Outcome] = os_) -> np.ndarray:
                return np.array(
                    [geodesic_error_deg(v, o.truth) for v, o in zip(vs, os_, strict=True)]
                )

            def serr(vs: list[Viewpoint], os_: list[Outcome] = os_, sym: int = sym) -> np.ndarray:
                return np.array(
                    [symmetric_error_deg(v, o.truth, sym) for v, o in zip(vs, os_, strict=True)]
                )

            ifinal = np.array([o.instance_error_deg(sym) for o in os_])

            final = err([o.final for o in os_])
            k1 = err([o.final_k1 for o in os_])
            curve = []
            for i in range(max_iterations):
                curve.append(
                    med_err(err([o.per_iteration[min(i, len(o.per_iteration) - 1)] for o in os_]))
                )
            entry: dict[str, Any] = {
                "count": len(os_),
                "coarse": metrics(err([o.coarse for o in os_])),
                "first": metrics(err([o.first for o in os_])),
                "final": metrics(final),
                "mean_iterations": round(float(np.mean([o.iterations for o in os_])), 3),
                "gross_error_rate": round(float(np.mean(final > GROSS_DEG)), 4),
                "final_k1": metrics(k1),
                "gross_error_rate_k1": round(float(np.mean(k1 > GROSS_DEG)), 4),
                # Errors modulo the template's symmetry (tables: 180°), the figures the
                # protocol's bars apply to for a symmetric category.
                "symmetric": {
                    "symmetry": sym,
                    "coarse": metrics(serr([o.coarse for o in os_])),
                    "final": metrics(sfinal := serr([o.final for o in os_])),
                    "gross_error_rate": round(float(np.mean(sfinal > GROSS_DEG)), 4),
                    "oracle_hypothesis": metrics([best_hypothesis_error(o, sym) for o in os_]),
                },
                # Errors modulo the photographed instance's own symmetry too (a cradle
                # looks the same from either end): what no photo can tell apart.
                "instance_symmetric": {
                    "final": metrics(ifinal),
                    "gross_error_rate": round(float(np.mean(ifinal > GROSS_DEG)), 4),
                    "symmetric_instances": {
                        o.mesh: o.instance_symmetry for o in os_ if o.instance_symmetry != 1
                    },
                },
                # The best of the hypotheses, as if the scorer always chose right: what a
                # better scorer could gain over "final" with these proposals.
                "oracle_hypothesis": metrics([best_hypothesis_error(o) for o in os_]),
                "med_err_by_iteration": [round(x, 3) for x in curve],
                "ms_per_alignment_median": round(float(np.median([o.ms for o in os_])), 1),
                "meshes": sorted({o.mesh for o in os_}),
                # Per instance, modulo symmetry: a few hard instances can make a
                # category's figures; this says which.
                "by_mesh": {
                    m: {
                        "count": int(sel.sum()),
                        **metrics(sfinal[sel]),
                        "gross_error_rate": round(float(np.mean(sfinal[sel] > GROSS_DEG)), 4),
                    }
                    for m in sorted({o.mesh for o in os_})
                    if (sel := np.array([o.mesh == m for o in os_])).any()
                },
            }
            if all(o.direct is not None for o in os_):
                d = err([o.direct for o in os_ if o.direct is not None])
                entry["direct"] = metrics(d)
                entry["direct_gross_error_rate"] = round(float(np.mean(d > GROSS_DEG)), 4)
            rep[c] = entry
        keys = ["coarse", "first", "final", "final_k1"] + (
            ["direct"] if "direct" in rep.get(cats[0], {}) else []
        )
        mean: dict[str, Any] = {
            k: {m: round(float(np.mean([rep[c][k][m] for c in cats])), 4) for m in rep[cats[0]][k]}
            for k in keys
        }
        mean["gross_error_rate"] = round(
            float(np.mean([rep[c]["gross_error_rate"] for c in cats])), 4
        )
        mean["gross_error_rate_k1"] = round(
            float(np.mean([rep[c]["gross_error_rate_k1"] for c in cats])), 4
        )
        mean["mean_iterations"] = round(
            float(np.mean([rep[c]["mean_iterations"] for c in cats])), 3
        )
        for block in ("symmetric", "instance_symmetric"):
            mean[block] = {
                "final": {
                    m: round(float(np.mean([rep[c][block]["final"][m] for c in cats])), 4)
                    for m in rep[cats[0]][block]["final"]
                },
                "gross_error_rate": round(
                    float(np.mean([rep[c][block]["gross_error_rate"] for c in cats])), 4
                ),
            }
        rep["mean"] = mean
        return rep

    def records(self) -> list[dict[str, Any]]:
        """Every outcome as a record (:meth:`Outcome.record`), in evaluation order."""
        sym = self.symmetries()
        return [o.record(sym[o.category]) for o in self.outcomes]

    def symmetries(self) -> dict[str, int]:
        """Each evaluated category's template symmetry (see ``symmetric_error_deg``)."""
        return {
            c: self.templates.for_category(c).symmetry for c in {o.category for o in self.outcomes}
        }

    def pooled(self) -> dict[str, Any]:
        """Final (and direct) metrics over every photo, not averaged per category."""
        final = [geodesic_error_deg(o.final, o.truth) for o in self.outcomes]
        out: dict[str, Any] = {"count": len(final), "final": metrics(final)}
        sym = self.symmetries()
        out["symmetric"] = {
            "final": metrics(
                [symmetric_error_deg(o.final, o.truth, sym[o.category]) for o in self.outcomes]
            ),
            "oracle_hypothesis": metrics(
                [best_hypothesis_error(o, sym[o.category]) for o in self.outcomes]
            ),
        }
        out["oracle_hypothesis"] = metrics([best_hypothesis_error(o) for o in self.outcomes])
        guarded = [float(o.guarded) for o in self.outcomes]
        out["guarded_share"] = round(float(np.mean(guarded)), 4) if guarded else 0.0
        if self.outcomes and all(o.direct is not None for o in self.outcomes):
            out["direct"] = metrics(
                [geodesic_error_deg(o.direct, o.truth) for o in self.outcomes if o.direct]
            )
        rel = [o.reliability for o in self.outcomes]
        model = self.models.reliability if self.outcomes and None not in rel else None
        if model is not None:
            right = np.array(
                [symmetric_error_deg(o.final, o.truth, sym[o.category]) <= model.criterion_deg
                 for o in self.outcomes]
            )  # fmt: skip
            score = np.array([max(o.scores) for o in self.outcomes])
            out["reliability"] = reliability_summary(np.asarray(rel, np.float64), score, right)
        return out

    def accuracy_curve(self, category: str) -> tuple[np.ndarray, np.ndarray]:
        """Acc_θ for θ in 0..90° of the final estimates of one category."""
        os_ = [o for o in self.outcomes if o.category == category]
        e = np.array([geodesic_error_deg(o.final, o.truth) for o in os_])
        th = np.linspace(0, 90, 91)
        return th, np.array([acc_at(e, t) for t in th])


def plot(ev: Evaluation, rep: dict[str, Any], path: Path) -> None:
    """Acc_θ vs θ and MedErr vs iteration (the paper's figures) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cats = [c for c in rep if c not in NOT_CATEGORIES]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for c in cats:
        th, acc = ev.accuracy_curve(c)
        a1.plot(th, acc, label=c)
        curve = rep[c]["med_err_by_iteration"]
        a2.plot(range(1, len(curve) + 1), curve, marker="o", label=c)
    a1.set(xlabel="θ (degrees)", ylabel="Acc_θ", title="Accuracy vs threshold (final)", ylim=(0, 1))
    a2.set(xlabel="iteration", ylabel="MedErr (degrees)", title="MedErr vs iteration")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def model_card_table(rep: dict[str, Any]) -> str:
    """Markdown table of a report."""
    cats = [c for c in rep if c not in NOT_CATEGORIES]
    rows = [
        "| category | n | coarse MedErr | iter-1 MedErr | final MedErr | final Acc π/6 | Acc π/8 | Acc π/12 | gross >90° (k=1 → k) | symmetric MedErr · Acc π/6 · gross | mod instance symmetry Acc π/6 · gross | direct MedErr | direct Acc π/6 | mean iters |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in [*cats, "mean"]:
        r = rep[c]
        n = r.get("count", sum(rep[x]["count"] for x in cats))
        sy = r.get("symmetric")
        sym = (
            f"{sy['final']['med_err_deg']:.1f}° · {sy['final']['acc_pi_6']:.2f} · "
            f"{100 * sy['gross_error_rate']:.1f}%"
            if sy and "gross_error_rate" in sy
            else "—"
        )
        isy = r.get("instance_symmetric")
        inst = (
            f"{isy['final']['acc_pi_6']:.2f} · {100 * isy['gross_error_rate']:.1f}%" if isy else "—"
        )
        d = r.get("direct", {})
        rows.append(
            f"| {c} | {n} | {r['coarse']['med_err_deg']:.1f}° | {r['first']['med_err_deg']:.1f}° | "
            f"**{r['final']['med_err_deg']:.1f}°** | {r['final']['acc_pi_6']:.2f} | {r['final']['acc_pi_8']:.2f} | "
            f"{r['final']['acc_pi_12']:.2f} | {100 * r['gross_error_rate_k1']:.1f}% → {100 * r['gross_error_rate']:.1f}% | "
            f"{sym} | {inst} | "
            f"{d.get('med_err_deg', float('nan')):.1f}° | {d.get('acc_pi_6', float('nan')):.2f} | {r['mean_iterations']:.2f} |"
        )
    rel = rep.get("pooled", {}).get("reliability")
    if rel:
        rows += ["", reliability_sentence(rel)]
    return "\n".join(rows)


def write_model_card(path: Path, rep: dict[str, Any], command: str) -> None:
    """Replace the evaluation section of the model card (between markers) with the table."""
    replace_section(path, "eval", f"Produced by `{command}`.\n\n{model_card_table(rep)}")


def replace_section(path: Path, key: str, body: str) -> None:
    """Put ``body`` between the ``<!-- key:begin -->`` and ``<!-- key:end -->`` markers of
    ``path`` (appended with the markers where it has none; created where missing)."""
    begin, end = f"<!-- {key}:begin -->", f"<!-- {key}:end -->"
    text = path.read_text() if path.exists() else f"# Model card\n\n{begin}\n{end}\n"
    if begin not in text or end not in text.split(begin, 1)[1]:
        text = text.replace(begin, "") + f"\n{begin}\n{end}\n"
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(head + begin + f"\n{body}\n" + end + tail)


def make_evaluation(
    evaluation: Callable[..., Evaluation],
    a: argparse.Namespace,
    models: ModelSet,
    category_models: dict[str, ModelSet],
    opts: AlignOptions,
) -> Evaluation:
    """The CLI's :class:`Evaluation` (``evaluation`` is the class or a factory of one)."""
    return evaluation(
        models=models,
        templates=TemplateRegistry.load(a.templates),
        backgrounds=load_backgrounds(a.backgrounds) if a.photos is None else [],
        options=opts,
        direct=a.method in ("direct", "both"),
        template_multisample=a.template_multisample,
        photo_fov_deg=a.photo_fov,
        start_at_truth=a.start_at_truth,
        all_steps=a.all_steps,
        parts=a.parts,
        **({"category_models": category_models} if category_models else {}),
    )


def main(argv: list[str] | None = None, evaluation: Callable[..., Evaluation] = Evaluation) -> None:
    """CLI of ``ispa-eval``."""
    ap = argparse.ArgumentParser(prog="ispa-eval", description=__doc__)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--index", type=Path, help="dataset index.json (uses --split)")
    src.add_argument("--meshes", type=Path, help="folder of OBJ/PLY/GLB/OFF meshes of one category")
    src.add_argument("--photos", type=Path, help="folder of real photos with labels.json")
    ap.add_argument(
        "--misses",
        type=Path,
        help="write a picture of every miss (> 30°, modulo symmetry) here (the photo, the "
        "template at the truth and at the estimate)",
    )
    ap.add_argument("--split", default="test")
    ap.add_argument(
        "--category", action="append", help="category (repeatable; required with --meshes)"
    )
    ap.add_argument("--up", default="z")
    ap.add_argument("--front", default="-y")
    ap.add_argument("--backgrounds", type=Path, action="append", help="required unless --photos")
    ap.add_argument("--count", type=int, default=50, help="photos per category")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument(
        "--category-models",
        action="append",
        default=[],
        metavar="CATEGORY=DIR",
        help="align the photos of CATEGORY with the model set in DIR instead of --models "
        "(repeatable: per-category networks)",
    )
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    # The loop's settings: the model set's (ModelSet.loop, what the server serves) unless given.
    served = "default: the model set's, as served"
    ap.add_argument("--max-iterations", type=int, help=served)
    ap.add_argument(
        "--tau", type=float, metavar="DEG", help=f"stop tolerance on every axis ({served})"
    )
    ap.add_argument("--hypotheses", type=int, help=f"CNN_G's top-k starts ({served})")
    ap.add_argument(
        "--flip", action=argparse.BooleanOptionalAction,
        help=f"also refine each start turned by 180° (AlignOptions.flip; {served})",
    )  # fmt: skip
    ap.add_argument(
        "--reflect", action="store_true",
        help="also refine each start reflected front-to-back, θ → 180° − θ (AlignOptions.reflect)",
    )  # fmt: skip
    ap.add_argument(
        "--direct-start",
        action="store_true",
        help="also refine from the direct classifier's estimate (AlignOptions.direct_start)",
    )
    ap.add_argument(
        "--mirror", action="store_true",
        help="also align the horizontally mirrored photo, keep the more confident result "
        "(AlignOptions.mirror; twice the work)",
    )  # fmt: skip
    ap.add_argument(
        "--mirror-average", action=argparse.BooleanOptionalAction,
        help="CNN_R also compares the mirrored photo with the mirrored render in every "
        f"iteration and the two are averaged (AlignOptions.mirror_average; {served})",
    )  # fmt: skip
    ap.add_argument(
        "--mirror-coarse", action="store_true",
        help="CNN_G's probabilities averaged with the mirrored photo's, turned back "
        "(AlignOptions.mirror_coarse)",
    )  # fmt: skip
    ap.add_argument(
        "--guard", type=float, metavar="DEG",
        help="the consensus guard: answer the direct estimate where it and CNN_G agree "
        f"within DEG and the loop ends farther from it (AlignOptions.guard_deg; 0: off; {served})",
    )  # fmt: skip
    ap.add_argument(
        "--max-azimuth-step", type=float, default=AlignOptions.max_azimuth_step,
        help="clip every iteration's azimuth change to ± this (AlignOptions.max_azimuth_step)",
    )  # fmt: skip
    ap.add_argument(
        "--max-jump", type=float, metavar="DEG",
        help="end a hypothesis before a later iteration that turns the azimuth by more than "
        f"this (AlignOptions.max_jump_deg; 180: off; {served})",
    )  # fmt: skip
    ap.add_argument(
        "--photo-fov", type=float, default=YFOV_DEG,
        help="vertical field of view of the synthetic photos, degrees (a phone's: ~50); the "
        "camera moves closer so the object keeps its size",
    )  # fmt: skip
    ap.add_argument(
        "--start-at-truth", action="store_true",
        help="diagnostic: start the loop at each photo's true viewpoint (how far CNN_R "
        "walks away from a perfect start)",
    )  # fmt: skip
    ap.add_argument("--method", choices=["ispa", "direct", "both"], default="both")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument(
        "--template-multisample", type=int, default=None,
        help="MSAA samples of template renders (default: the models' manifest)",
    )  # fmt: skip
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--records", type=Path,
        help="also write every photo's outcome (truth, estimates per iteration, "
        "hypotheses, scores) as JSON lines",
    )  # fmt: skip
    ap.add_argument(
        "--parts", action="store_true",
        help="with --photos: transfer the template's parts onto every photo whose label has "
        "a mask (a PNG of the object, the photo's size) and report the labelled pixels' IoU, "
        "precision and recall as the object's mask, beside the box's",
    )  # fmt: skip
    ap.add_argument(
        "--all-steps", action="store_true",
        help="with --records, also write every step of every hypothesis (for ispa_lab.loop_sweep)",
    )  # fmt: skip
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--model-card", type=Path)
    a = ap.parse_args(argv)
    if a.photos is None and not a.backgrounds:
        ap.error("--backgrounds is required with --index or --meshes")
    if a.photos is not None:
        try:
            photos = read_labelled_photos(a.photos, a.category)
        except (OSError, ValueError) as exc:
            ap.error(str(exc))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    models = ModelSet.load(a.models, threads=a.threads)
    category_models: dict[str, ModelSet] = {}
    for spec in a.category_models:
        cat, sep, folder = spec.partition("=")
        if not sep or not cat or not folder:
            ap.error(f"--category-models takes CATEGORY=DIR, not {spec!r}")
        if cat in category_models:
            ap.error(f"--category-models names {cat} twice")
        category_models[cat] = ModelSet.load(folder, threads=a.threads)
    if a.template_multisample is None:  # render templates as the networks saw them
        a.template_multisample = models.template_multisample
    try:
        loop = models.loop.with_overrides(
            max_iterations=a.max_iterations,
            tau_deg=a.tau,
            hypotheses=a.hypotheses,
            flip=a.flip,
            guard_deg=a.guard,
            max_jump_deg=a.max_jump,
            mirror_average=a.mirror_average,
        )
    except ValueError as exc:
        ap.error(str(exc))
    a.max_iterations, a.tau, a.hypotheses = loop.max_iterations, loop.tau_deg[0], loop.hypotheses
    a.flip, a.guard, a.max_jump = loop.flip, loop.guard_deg, loop.max_jump_deg
    a.mirror_average = loop.mirror_average
    opts = AlignOptions.from_loop(
        loop,
        reflect=a.reflect,
        direct_start=a.direct_start,
        max_azimuth_step=a.max_azimuth_step,
        mirror=a.mirror,
        mirror_coarse=a.mirror_coarse,
    )
    try:
        ev = make_evaluation(evaluation, a, models, category_models, opts)
    except ValueError as exc:
        ap.error(str(exc))
    rng = np.random.default_rng(a.seed)
    groups: dict[str, list[tuple[str, trimesh.Scene]]] = {}
    if a.photos is not None:
        ev.run_photos(photos, a.misses)
    elif a.index is not None:
        from ispa_train.importer import read_index  # the one reader of index.json

        for e in read_index(a.index):
            if e.split == a.split and (not a.category or e.category in a.category):
                scene = to_scene(trimesh.load(str(a.index.parent / e.path), process=False))
                groups.setdefault(e.category, []).append((e.id, randomize_untextured(scene, rng)))
    else:
        if not a.category or len(a.category) != 1:
            ap.error("--meshes needs exactly one --category")
        exts = {".obj", ".ply", ".glb", ".gltf", ".off", ".stl"}
        for p in sorted(x for x in a.meshes.rglob("*") if x.suffix.lower() in exts):
            scene = load_canonical(p, up=a.up, front=a.front)
            groups.setdefault(a.category[0], []).append((p.name, randomize_untextured(scene, rng)))
    if not groups and a.photos is None:
        ap.error("no meshes found")
    for k, (cat, meshes) in enumerate(sorted(groups.items())):
        t0 = time.perf_counter()
        ev.run_category(cat, meshes, a.count, a.seed * 100 + k, a.misses)
        log.info("%s: %d photos in %.0f s", cat, a.count, time.perf_counter() - t0)
    rep = ev.report(a.max_iterations)
    rep["pooled"] = ev.pooled()
    parts = ev.parts_report()
    if parts is not None:
        rep["parts_foreground"] = parts
        log.info(
            "object mask of the transferred parts on %d photos: median IoU %.3f (precision "
            "%.3f, recall %.3f); the box as the mask %.3f", parts["count"], parts["median_iou"],
            parts["median_precision"], parts["median_recall"], parts["box_median_iou"],
        )  # fmt: skip
    if a.method == "direct":
        for r in rep.values():
            if "direct" in r:
                r["coarse"] = r["first"] = r["final"] = r["direct"]
    rep["config"] = {
        "seed": a.seed,
        "count_per_category": a.count,
        "max_iterations": a.max_iterations,
        "tau_deg": a.tau,
        "hypotheses": a.hypotheses,
        "flip": a.flip,
        "reflect": a.reflect,
        "direct_start": a.direct_start,
        "max_azimuth_step": a.max_azimuth_step,
        "max_jump_deg": a.max_jump,
        "mirror": a.mirror,
        "mirror_average": a.mirror_average,
        "mirror_coarse": a.mirror_coarse,
        "guard_deg": a.guard,
        "photo_fov_deg": a.photo_fov,
        "start_at_truth": a.start_at_truth,
        "backgrounds": [str(b) for b in a.backgrounds or []],
        "source": str(a.index or a.meshes or a.photos),
        "split": a.split,
        "template_multisample": a.template_multisample,
    }
    text = json.dumps(rep, indent=1)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(text)
    if a.records:
        a.records.parent.mkdir(parents=True, exist_ok=True)
        a.records.write_text("".join(json.dumps(r) + "\n" for r in ev.records()))
    if a.plot:
        plot(ev, rep, a.plot)
    if a.model_card and a.photos is None:
        cmd = "make eval"
        write_model_card(a.model_card, rep, cmd)
    p = rep["pooled"]
    log.info(
        "\n%s\npooled over %d photos: final MedErr %.1f°, Acc π/6 %.2f (modulo symmetry %.1f°, "
        "%.2f; best hypothesis %.2f)%s",
        model_card_table(rep), p["count"], p["final"]["med_err_deg"], p["final"]["acc_pi_6"],
        p["symmetric"]["final"]["med_err_deg"], p["symmetric"]["final"]["acc_pi_6"],
        p["symmetric"]["oracle_hypothesis"]["acc_pi_6"],
        f"; direct MedErr {p['direct']['med_err_deg']:.1f}°, Acc π/6 {p['direct']['acc_pi_6']:.2f}"
        if "direct" in p else "",
    )  # fmt: skip


if __name__ == "__main__":
    main()
