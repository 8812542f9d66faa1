"""Measurements of the two applications of section 5 (onnxruntime only, in-process).

Both run the server's own :class:`~ispa_pose.aligner.Aligner` with the server's
default session options (the template rendered at the default ``image_size``) on
held-out meshes (the dataset index's test split) over background photos not used in
training; no gRPC is involved, so the figures are the service's without transport::

    python -m ispa_lab.applications_eval localize --episodes 50 --json build/localize.json
    python -m ispa_lab.applications_eval parts --images 50 --json build/parts.json

``localize``: per category, ``--episodes`` episodes of :mod:`ispa_client.localization` (simulated by :mod:`ispa_lab.localization`).
Each pairs two *different* test instances: the reference image shows one of them at a
PASCAL3D+-like viewpoint, the camera looks at the other and starts at an independent
such viewpoint.  Reported: the median final error (geodesic, camera's final viewpoint
vs the reference's true viewpoint, both in the canonical frame), the share within 15°,
the median number of steps, and the same error modulo the template's symmetry.

``parts``: per category, ``--images`` photos of test instances whose true labels come
from their own faces (:func:`ispa_pose.parts.label_faces`); labels are transferred
after the method's own alignment and compared with the truth as IoU per part
(intersections and unions summed over the images), side by side with pasting the
aligned render's labels.  ``--tune`` instead scores a grid of
:class:`~ispa_pose.part_transfer.TransferSettings` on *train*-split meshes (never the
reported ones), aligning each photo once.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ispa_client import Viewpoint as ClientViewpoint
from ispa_client.localization import (
    CONTROLLERS,
    DEFAULT_STEPS,
    DEFAULT_SURVEY,
    DEFAULT_TAU,
    run_episode,
    survey_frames,
)
from ispa_lab.evaluate import (
    PHOTO_DISTANCE,
    PHOTO_SIZE,
    appearance_symmetry,
    box_mask,
    mask_scores,
    mask_summary,
    randomize_untextured,
)
from ispa_lab.localization import (
    CameraSimulator,
    CoreLocalizer,
    clip_box,
    strip_image,
    to_client,
    to_server,
)
from ispa_pose.aligner import Aligner, AlignOptions
from ispa_pose.geometry import Viewpoint, geodesic_error_deg
from ispa_pose.limits import DEFAULT_INFERENCE_THREADS
from ispa_pose.meshes import merged_mesh, to_scene
from ispa_pose.model_set import ModelSet
from ispa_pose.part_transfer import DEFAULT_SETTINGS, TransferSettings, transfer_parts
from ispa_pose.parts import CATEGORIES, label_faces
from ispa_pose.preprocess import template_render_side
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import TemplateRegistry
from ispa_train.importer import read_index
from ispa_train.synthesis import load_backgrounds, sample_viewpoint, synthesize

log = logging.getLogger("ispa_lab.applications_eval")


SUCCESS_DEG = 15.0


@dataclass
class Setup:
    """What both measurements share."""

    models: ModelSet
    registry: TemplateRegistry
    options: AlignOptions
    image_size: int
    backgrounds: list[np.ndarray]
    index: Path
    trained: bool

    def __post_init__(self) -> None:
        self.aligner: Aligner = self.models.aligner()

    def meshes(self, category: str, split: str, rng: np.random.Generator) -> list[Any]:
        """(id, scene) of one category's meshes of a split, untextured ones coloured."""
        out = []
        for e in read_index(self.index):
            if e.split == split and e.category == category:
                loaded = trimesh.load(str(self.index.parent / e.path), process=False)
                scene = to_scene(loaded)  # type: ignore[arg-type]
                out.append((e.id, randomize_untextured(scene, rng)))
        return out


def load_setup(a: argparse.Namespace) -> Setup:
    """Networks, templates, options and backgrounds from the command line."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    # One onnxruntime thread per network unless told otherwise, as the server (onnxruntime's
    # default of one per core also made more estimates vary from run to run).
    threads = a.threads if a.threads is not None else DEFAULT_INFERENCE_THREADS
    models = ModelSet.load(a.models, threads=threads or None)
    loop = models.loop.with_overrides(
        max_iterations=a.max_iterations or None,
        hypotheses=a.hypotheses or None,
        guard_deg=a.guard,
        max_jump_deg=a.max_jump,
    )
    options = AlignOptions.from_loop(loop)
    return Setup(
        models=models,
        registry=TemplateRegistry.load(a.templates),
        options=options,
        image_size=template_render_side(models.manifest.input_size),
        backgrounds=load_backgrounds(a.backgrounds),
        index=a.index,
        trained=bool(models.manifest.raw.get("training", {}).get("trained", False)),
    )


def instance_error_deg(final: Viewpoint, reference: Viewpoint, orders: Sequence[int]) -> float:
    """Geodesic error forgiving the two instances' own symmetries about +z.

    A view of an n-fold symmetric object is the same picture every 360°/n of azimuth,
    so the camera's final view (of one instance) matches the reference (of the other)
    up to any azimuth offset a − b, a and b multiples of the two instances' periods.
    """
    offsets = {
        round(360.0 * i / n - 360.0 * j / m, 6)
        for n, m in [tuple(max(1, o) for o in orders)]
        for i in range(n)
        for j in range(m)
    }
    return min(geodesic_error_deg(final.moved((d, 0.0, 0.0)), reference) for d in sorted(offsets))


def _vp(v: Viewpoint | ClientViewpoint) -> list[float]:
    return [round(float(x), 2) for x in (v.azimuth, v.elevation, v.tilt)]


def _photo_viewpoint(rng: np.random.Generator) -> Viewpoint:
    v = sample_viewpoint(rng)
    return Viewpoint(v.azimuth, v.elevation, v.tilt, PHOTO_DISTANCE)


# --- localization ----------------------------------------------------------------------


def category_seed(seed: int, category: str) -> int:
    """The seed of one category's episodes or images: the same whether or not the other
    categories are measured in the same run (``--category``)."""
    order = list(CATEGORIES)
    return seed * 100 + (order.index(category) if category in order else len(order))


def strategy_label(controller: str, survey: int) -> str:
    """How a localization strategy is named in reports: ``fused``, ``fused/survey8``."""
    return controller if survey == 0 else f"{controller}/survey{survey}"


def localize_category(
    setup: Setup,
    category: str,
    episodes: int,
    seed: int,
    *,
    tau: float,
    max_steps: int,
    controllers: Sequence[str] = ("fused",),
    surveys: Sequence[int] = (0,),
    warm_start: bool = False,
    mirror: str = "none",
    strips: Path | None = None,
    n_strips: int = 0,
) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes of one category with each controller (same episodes).

    One record per episode, controller and survey size; the reference is aligned once
    per episode.
    """
    rng = np.random.default_rng(seed)
    meshes = setup.meshes(category, "test", rng)
    if len(meshes) < 2:
        raise ValueError(f"{category}: need two test instances, found {len(meshes)}")
    template = setup.registry.for_category(category)
    out: list[dict[str, Any]] = []
    with (
        setup.models.template_renderer(template, setup.image_size) as tr,
        TemplateRenderer(meshes[0][1], PHOTO_SIZE) as ref_r,
        TemplateRenderer(meshes[0][1], PHOTO_SIZE) as cam_r,
    ):
        orders = []  # each instance's symmetry as photos show it (evaluate.appearance_symmetry)
        for _, scene in meshes:
            ref_r.set_object(scene)
            orders.append(appearance_symmetry(ref_r))
        for e in range(episodes):
            i = e % len(meshes)
            j = (i + 1 + int(rng.integers(len(meshes) - 1))) % len(meshes)
            reference, start = _photo_viewpoint(rng), _photo_viewpoint(rng)
            ref_seed, cam_seed = (int(x) for x in rng.integers(0, 2**31, 2))
            ref_r.set_object(meshes[j][1])
            ref_rgb, ref_box = CameraSimulator(ref_r, setup.backgrounds, ref_seed).frame(reference)
            cam_r.set_object(meshes[i][1])
            camera = CameraSimulator(cam_r, setup.backgrounds, cam_seed)
            t0 = time.perf_counter()
            frame_opts = replace(setup.options, mirror=mirror == "all")
            loc = CoreLocalizer(
                setup.aligner, tr, ref_rgb, ref_box, frame_opts, template.symmetry,
                warm_start=warm_start,
                reference_options=replace(setup.options, mirror=mirror != "none"),
            )  # fmt: skip
            ref_s = time.perf_counter() - t0
            for mode, survey in ((m, n) for m in controllers for n in surveys):
                label = strategy_label(mode, survey)
                t0 = time.perf_counter()
                loc.alignments = 0
                keep = strips is not None and e < n_strips
                ep = run_episode(
                    camera, loc, to_client(start), to_client(reference), tau=tau, max_steps=max_steps,
                    symmetry=template.symmetry, controller=mode, survey=survey,
                    keep_frames=keep,
                )  # fmt: skip
                if keep and strips is not None:
                    from PIL import Image

                    strips.mkdir(parents=True, exist_ok=True)
                    name = f"{category}-{e:03d}-{label.replace('/', '-')}.png"
                    Image.fromarray(strip_image(ref_rgb, ep)).save(strips / name)
                final = to_server(ep.final)
                out.append(
                    {
                        "category": category,
                        "controller": label,
                        "survey": survey,
                        "camera_mesh": meshes[i][0],
                        "reference_mesh": meshes[j][0],
                        "reference": _vp(reference),
                        "reference_estimate": _vp(loc.reference),
                        "reference_estimate_error_deg": round(
                            geodesic_error_deg(to_server(loc.reference), reference), 2
                        ),
                        "start": _vp(start),
                        "final": _vp(final),
                        "start_error_deg": round(geodesic_error_deg(start, reference), 2),
                        "error_by_step_deg": [round(s.error_deg, 2) for s in ep.steps],
                        "frame_estimate_error_deg": [
                            round(
                                geodesic_error_deg(to_server(s.answer.frame), to_server(s.camera)),
                                2,
                            )
                            for s in ep.steps
                        ],
                        "overruled": [
                            s.move != s.answer.move and not s.surveying for s in ep.steps
                        ],
                        "final_error_deg": round(ep.error_deg, 2),
                        "symmetric_final_error_deg": round(ep.symmetric_error_deg, 2),
                        "instance_symmetry": [orders[i], orders[j]],
                        "instance_final_error_deg": round(
                            instance_error_deg(final, reference, (orders[i], orders[j])), 2
                        ),
                        "steps": len(ep.steps),
                        "converged": ep.converged,
                        "alignments": loc.alignments + 1,
                        "seconds": round(time.perf_counter() - t0 + ref_s, 2),
                    }
                )
    return out


def localization_summary(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Median final error, success rate, steps (and the symmetric figures) of episodes."""
    err = np.array([r["final_error_deg"] for r in records])
    sym = np.array([r["symmetric_final_error_deg"] for r in records])
    inst = np.array([r["instance_final_error_deg"] for r in records])
    steps = np.array([r["steps"] for r in records])
    ref = np.array([r["reference_estimate_error_deg"] for r in records])
    return {
        "episodes": len(records),
        "median_final_error_deg": round(float(np.median(err)), 2),
        "within_15deg": round(float(np.mean(err <= SUCCESS_DEG)), 3),
        "median_symmetric_final_error_deg": round(float(np.median(sym)), 2),
        "symmetric_within_15deg": round(float(np.mean(sym <= SUCCESS_DEG)), 3),
        "median_instance_final_error_deg": round(float(np.median(inst)), 2),
        "instance_within_15deg": round(float(np.mean(inst <= SUCCESS_DEG)), 3),
        "median_steps": float(np.median(steps)),
        "mean_steps": round(float(np.mean(steps)), 2),
        "converged": round(float(np.mean([r["converged"] for r in records])), 3),
        "median_start_error_deg": round(
            float(np.median([r["start_error_deg"] for r in records])), 2
        ),
        "median_reference_estimate_error_deg": round(float(np.median(ref)), 2),
        "reference_estimate_within_15deg": round(float(np.mean(ref <= SUCCESS_DEG)), 3),
        "seconds": round(float(sum(r["seconds"] for r in records)), 1),
    }


# --- part transfer ---------------------------------------------------------------------


def iou_counts(pred: np.ndarray, truth: np.ndarray, n_labels: int) -> np.ndarray:
    """(2, n_labels) int: per label, |pred ∩ truth| and |pred ∪ truth| in pixels."""
    p, t = pred.ravel().astype(np.int64), truth.ravel().astype(np.int64)
    inter = np.bincount(p[p == t], minlength=n_labels)[:n_labels]
    cp = np.bincount(p, minlength=n_labels)[:n_labels]
    ct = np.bincount(t, minlength=n_labels)[:n_labels]
    return np.stack([inter, cp + ct - inter])


@dataclass
class PartsScore:
    """IoU accumulators of one method on one category."""

    counts: np.ndarray  # (2, n_labels) summed over images
    per_image_miou: list[float]

    @classmethod
    def empty(cls, n_labels: int) -> PartsScore:
        """No images yet."""
        return cls(np.zeros((2, n_labels), np.int64), [])

    def add(self, pred: np.ndarray, truth: np.ndarray) -> None:
        """Count one image."""
        c = iou_counts(pred, truth, self.counts.shape[1])
        self.counts += c
        present = c[1, 1:] > 0
        if present.any():
            self.per_image_miou.append(float((c[0, 1:][present] / c[1, 1:][present]).mean()))

    def report(self, names: Sequence[str]) -> dict[str, Any]:
        """IoU per part (and background), their mean over parts, per-image mean mIoU."""
        iou = self.counts[0] / np.maximum(self.counts[1], 1)
        return {
            "iou": {n: round(float(iou[i + 1]), 4) for i, n in enumerate(names)},
            "background_iou": round(float(iou[0]), 4),
            "miou": round(float(iou[1:].mean()), 4),
            "per_image_miou": round(float(np.mean(self.per_image_miou or [0.0])), 4),
        }


def parts_category(
    setup: Setup,
    category: str,
    images: int,
    seed: int,
    candidates: Sequence[TransferSettings],
    *,
    split: str = "test",
    with_truth: bool = False,
) -> dict[str, Any]:
    """Transfer labels onto ``images`` photos of one category with every candidate.

    Each photo is aligned once (the method's own alignment); every candidate and the
    paste baseline reuse it. With ``with_truth`` the default settings are also run from
    the true viewpoint (a diagnostic that separates alignment error from transfer error).
    """
    rng = np.random.default_rng(seed)
    meshes = [
        (name, scene, label_faces(merged_mesh(scene), category))
        for name, scene in setup.meshes(category, split, rng)
    ]
    if not meshes:
        raise ValueError(f"{category}: no {split}-split meshes")
    template = setup.registry.for_category(category)
    names = template.part_names
    n_labels = len(names) + 1
    scores = {i: PartsScore.empty(n_labels) for i in range(len(candidates))}
    paste = PartsScore.empty(n_labels)
    truth_scores = {"transfer": PartsScore.empty(n_labels), "paste": PartsScore.empty(n_labels)}
    align_err: list[float] = []
    fg: dict[str, list[tuple[float, float, float]]] = {"transfer": [], "box": []}
    t0 = time.perf_counter()
    with (
        setup.models.template_renderer(template, setup.image_size) as tr,
        TemplateRenderer(meshes[0][1], PHOTO_SIZE) as pr,
    ):
        for k in range(images):
            _, scene, fparts = meshes[k % len(meshes)]
            pr.set_object(scene, face_parts=fparts)
            vp = _photo_viewpoint(rng)
            photo = synthesize(rng, pr, setup.backgrounds, vp, occlusion=0.0)
            gt = pr.render(vp, parts=True).parts
            assert gt is not None
            box = clip_box(photo.box, photo.full.shape)
            pf = setup.aligner.photo_features(photo.full, box)
            est = setup.aligner.align_features(tr, pf, setup.options).viewpoint
            align_err.append(geodesic_error_deg(est, vp))
            for i, s in enumerate(candidates):
                out = transfer_parts(setup.aligner, tr, photo.full, pf, est, len(names), s)
                scores[i].add(out.labels, gt)
                if i == 0:
                    paste.add(out.baseline, gt)
                    fg["transfer"].append(mask_scores(out.labels > 0, gt > 0))
                    fg["box"].append(mask_scores(box_mask(box, gt.shape), gt > 0))
            if with_truth:
                out = transfer_parts(setup.aligner, tr, photo.full, pf, vp, len(names))
                truth_scores["transfer"].add(out.labels, gt)
                truth_scores["paste"].add(out.baseline, gt)
    rep: dict[str, Any] = {
        "images": images,
        "split": split,
        "part_names": list(names),
        "median_alignment_error_deg": round(float(np.median(align_err)), 2),
        "transfer": [
            {"settings": asdict(s), **scores[i].report(names)} for i, s in enumerate(candidates)
        ],
        "paste_baseline": paste.report(names),
        "foreground": {k: mask_summary(v) for k, v in fg.items()},
        "foreground_iou": {k: [round(x[0], 4) for x in v] for k, v in fg.items()},
        "seconds": round(time.perf_counter() - t0, 1),
    }
    if with_truth:
        rep["from_true_viewpoint"] = {k: v.report(names) for k, v in truth_scores.items()}
    return rep


TUNING_GRID: dict[str, Sequence[Any]] = {
    "window_px": (8.0, 14.0, 24.0),
    "temperature": (0.02, 0.05, 0.1, float("inf")),
    "silhouette": ("object", "net", "grabcut", "render"),
    "superpixels": (0, 150, 300),
    "vote": ("mass", "median"),
    "fit_box": (False, True),
}


def tuning_candidates(grid: dict[str, Sequence[Any]]) -> list[TransferSettings]:
    """One-at-a-time variations of the defaults (the defaults first)."""
    out = [DEFAULT_SETTINGS]
    for name, values in grid.items():
        for v in values:
            s = replace(DEFAULT_SETTINGS, **{name: v})
            if s not in out:
                out.append(s)
    return out


# --- command line ----------------------------------------------------------------------


def markdown_localization(rep: dict[str, Any]) -> str:
    """Markdown table of a localization report."""
    rows = [
        "| category | episodes | median final error | within 15° | median steps | "
        "mod template symmetry: median / within 15° | mod instance symmetry: median / within "
        "15° | reference alone: median error / within 15° |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c, r in [*rep["categories"].items(), ("all", rep["all"])]:
        rows.append(
            f"| {c} | {r['episodes']} | {r['median_final_error_deg']:.1f}° | "
            f"{100 * r['within_15deg']:.0f}% | {r['median_steps']:.0f} | "
            f"{r['median_symmetric_final_error_deg']:.1f}° / {100 * r['symmetric_within_15deg']:.0f}% | "
            f"{r['median_instance_final_error_deg']:.1f}° / {100 * r['instance_within_15deg']:.0f}% | "
            f"{r['median_reference_estimate_error_deg']:.1f}° / "
            f"{100 * r['reference_estimate_within_15deg']:.0f}% |"
        )
    return "\n".join(rows)


def markdown_parts(rep: dict[str, Any]) -> str:
    """Markdown table of a parts report (transfer with the first settings vs paste)."""
    rows = ["| category | part | transfer IoU | paste IoU |", "|---|---|---|---|"]
    for c, r in rep["categories"].items():
        t, p = r["transfer"][0], r["paste_baseline"]
        for n in r["part_names"]:
            rows.append(f"| {c} | {n} | {t['iou'][n]:.3f} | {p['iou'][n]:.3f} |")
        rows.append(f"| {c} | **mean** | **{t['miou']:.3f}** | **{p['miou']:.3f}** |")
    rows += [
        "",
        "| category | object mask: median IoU / precision / recall | the box as the mask |",
        "|---|---|---|",
    ]
    for c, r in rep["categories"].items():
        cells = [
            f"{f['median_iou']:.3f} / {f['median_precision']:.3f} / {f['median_recall']:.3f}"
            for f in (r["foreground"]["transfer"], r["foreground"]["box"])
        ]
        rows.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    common.add_argument(
        "--backgrounds", type=Path, action="append", default=None,
        help="background photo folder (default /usr/share/backgrounds/mate/nature)",
    )  # fmt: skip
    common.add_argument("--models", type=Path, default=Path("models"))
    common.add_argument("--templates", type=Path, default=Path("templates"))
    common.add_argument("--category", action="append", help="repeatable; default all four")
    common.add_argument("--seed", type=int, default=11)
    common.add_argument(
        "--threads", type=int, default=None,
        help="onnxruntime threads per network (default: the server's ISPA_INFERENCE_THREADS, "
        "1; 0 = one per core)",
    )  # fmt: skip
    common.add_argument(
        "--max-iterations", type=int, default=None, help="default: the model set's, as served"
    )
    common.add_argument(
        "--hypotheses", type=int, default=None, help="default: the model set's, as served"
    )
    common.add_argument(
        "--guard", type=float, default=None, metavar="DEG",
        help="the consensus guard (AlignOptions.guard_deg; 0 = off); default: the model set's, as served",
    )  # fmt: skip
    common.add_argument(
        "--max-jump", type=float, default=None, metavar="DEG",
        help="AlignOptions.max_jump_deg (180 = off); default: the model set's, as served",
    )  # fmt: skip
    common.add_argument("--json", type=Path)
    ap = argparse.ArgumentParser(prog="python -m ispa_lab.applications_eval")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("localize", parents=[common], help="active viewpoint localization")
    p.add_argument("--episodes", type=int, default=50, help="per category")
    p.add_argument("--tau", type=float, default=DEFAULT_TAU, help="stop when |move| < tau (deg)")
    p.add_argument("--max-steps", type=int, default=DEFAULT_STEPS)
    p.add_argument("--controller", action="append", choices=CONTROLLERS, help="default fused")
    p.add_argument(
        "--survey", action="append", type=survey_frames,
        help="frames taken around the object before heading for the reference "
        f"(repeatable, each run on the same episodes; default {DEFAULT_SURVEY}, 0 = none)",
    )  # fmt: skip
    p.add_argument(
        "--mirror", choices=("none", "reference", "all"), default="none",
        help="also align the mirrored image (AlignOptions.mirror): of the reference only, "
        "or of the reference and every frame",
    )  # fmt: skip
    p.add_argument("--warm", action="store_true", help="warm-start frames from the prediction")
    p.add_argument("--strips", type=Path, help="folder for strip pictures of the first episodes")
    p.add_argument("--n-strips", type=int, default=2, help="strips per category")
    p = sub.add_parser("parts", parents=[common], help="part-segmentation transfer")
    p.add_argument("--images", type=int, default=50, help="per category")
    p.add_argument("--tune", action="store_true", help="score a settings grid on train meshes")
    p.add_argument("--with-truth", action="store_true", help="also transfer from the true view")
    p.add_argument(
        "--silhouette", choices=("object", "net", "grabcut", "render"), default=None,
        help="how the object's mask is cut (TransferSettings.silhouette; default: the "
        "default settings')",
    )  # fmt: skip
    return ap


def main(argv: list[str] | None = None) -> None:
    """Run one measurement and print its table."""
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    a.backgrounds = a.backgrounds or [Path("/usr/share/backgrounds/mate/nature")]
    setup = load_setup(a)
    cats = a.category or list(CATEGORIES)
    config = {
        "seed": a.seed,
        "backgrounds": [str(b) for b in a.backgrounds],
        "index": str(a.index),
        "align_options": {
            "tau_deg": list(setup.options.tau),
            "max_iterations": setup.options.max_iterations,
            "hypotheses": setup.options.hypotheses,
            "consensus_guard_deg": setup.options.guard_deg,
            "max_jump_deg": setup.options.max_jump_deg,
            "template_image_size": setup.image_size,
        },
        "models_trained": setup.trained,
    }
    rep: dict[str, Any] = {"command": a.command, "config": config, "categories": {}}
    if a.command == "localize":
        controllers = list(dict.fromkeys(a.controller or ["fused"]))
        surveys = list(dict.fromkeys(a.survey)) if a.survey is not None else [DEFAULT_SURVEY]
        modes = [strategy_label(m, n) for m in controllers for n in surveys]
        config.update(
            episodes=a.episodes, tau_deg=a.tau, max_steps=a.max_steps, warm_start=a.warm,
            controllers=modes, mirror=a.mirror, reference_aligned="once per episode (cached)",
        )  # fmt: skip
        records: list[dict[str, Any]] = []
        for c in cats:
            records += localize_category(
                setup, c, a.episodes, category_seed(a.seed, c), tau=a.tau, max_steps=a.max_steps,
                controllers=controllers, surveys=surveys, warm_start=a.warm, mirror=a.mirror,
                strips=a.strips, n_strips=a.n_strips,
            )  # fmt: skip
        rep["controllers"] = {}
        for mode in modes:
            mine = [r for r in records if r["controller"] == mode]
            rep["controllers"][mode] = {
                "categories": {
                    c: localization_summary([r for r in mine if r["category"] == c]) for c in cats
                },
                "all": localization_summary(mine),
            }
        # The first controller is the headline.
        rep["categories"] = rep["controllers"][modes[0]]["categories"]
        rep["all"] = rep["controllers"][modes[0]]["all"]
        rep["episodes"] = records
        table = "\n\n".join(
            f"controller {m}:\n" + markdown_localization(rep["controllers"][m]) for m in modes
        )
    else:
        first = DEFAULT_SETTINGS
        if a.silhouette:
            first = replace(first, silhouette=a.silhouette)
        candidates = tuning_candidates(TUNING_GRID) if a.tune else [first]
        split = "train" if a.tune else "test"
        config.update(images=a.images, split=split)
        for c in cats:
            rep["categories"][c] = parts_category(
                setup, c, a.images, category_seed(a.seed, c), candidates, split=split,
                with_truth=a.with_truth,
            )  # fmt: skip
            log.info("%s: %.0f s", c, rep["categories"][c]["seconds"])
        if a.tune:
            rep["tuning"] = tuning_table(rep, candidates)
        rep["foreground"] = {
            k: round(
                float(
                    np.median(
                        [x for c in rep["categories"].values() for x in c["foreground_iou"][k]]
                    )
                ),
                4,
            )  # fmt: skip
            for k in ("transfer", "box")
        }
        table = markdown_parts(rep)
        table += (
            f"\n\nall categories: object mask median IoU {rep['foreground']['transfer']:.3f}, "
            f"the box {rep['foreground']['box']:.3f}"
        )
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rep, indent=1))
    log.info("\n%s", table)
    if a.command == "parts" and a.tune:
        log.info("\n%s", "\n".join(rep["tuning"]))


def tuning_table(rep: dict[str, Any], candidates: Sequence[TransferSettings]) -> list[str]:
    """One line per candidate: mean over categories of mIoU (paste baseline last)."""
    cats = list(rep["categories"].values())
    lines = []
    for i, s in enumerate(candidates):
        m = float(np.mean([c["transfer"][i]["miou"] for c in cats]))
        per = " ".join(f"{c['transfer'][i]['miou']:.3f}" for c in cats)
        lines.append(f"{m:.4f}  [{per}]  {asdict(s)}")
    p = float(np.mean([c["paste_baseline"]["miou"] for c in cats]))
    lines.append(f"{p:.4f}  paste baseline")
    return lines


if __name__ == "__main__":
    main()
