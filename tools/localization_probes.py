"""Diagnostics behind the localization figures of docs/applications.md (issue #6).

Three questions about why a reference image's viewpoint estimate is wrong when it is,
each answered on held-out meshes over MATE's nature backgrounds (as ``ispa-eval``):

``hypotheses``  Would a better choice among CNN_G's starting points help?  Refines every
                one of the 16 coarse azimuths of each photo and reports the share within
                15° for the server's choice (top-1), for the pose head's most confident
                of the top k, and for an oracle that picks the best of the top k.
``at-truth``    Where does the loop go when started *at the true viewpoint* on photos
                that no start brings within 30° (from the ``hypotheses`` run's photos)?
                Prints the first predicted Δθ and the final error.
``pairs``       Can two photos be compared directly (the paper's drone: the reference in
                the template's slot of CNN_R, α and disparity from the template rendered
                at the slot image's estimated or known viewpoint)?  For pairs of different
                held-out instances (a) near alignment (|Δθ| ≤ 40°): error of the
                predicted move, photo-to-photo vs the template-mediated difference of two
                estimates; (b) the reference against a ring of camera frames of another
                instance at known viewpoints (what a camera that surveyed the object
                has): the consensus of the ring's estimates of the reference viewpoint vs
                the reference's own template-mediated estimate.

Usage::

    python tools/localization_probes.py hypotheses --count 25
    python tools/localization_probes.py at-truth --count 25
    python tools/localization_probes.py pairs --count 20 --ring 12
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh

from ispa_client.localization import fuse_estimates
from ispa_lab.evaluate import randomize_untextured
from ispa_lab.heldout import CATEGORIES, heldout_photos, split_meshes
from ispa_lab.localization import FRAME_SIZE, CameraSimulator
from ispa_pose.aligner import (
    AlignOptions,
)
from ispa_pose.geometry import (
    Viewpoint,
    relative_delta,
    symmetric_error_deg,
    wrap_angle,
)
from ispa_pose.meshes import to_scene
from ispa_pose.model_set import ModelSet
from ispa_pose.preprocess import Box, prepare_render, template_render_side
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import Template, TemplateRegistry
from ispa_train.synthesis import load_backgrounds, sample_viewpoint


class Probe:
    """Networks, templates and one template renderer per category."""

    def __init__(self, models: Path, templates: Path) -> None:
        self.models = ModelSet.load(models, threads=1)  # as the server
        self.al = self.models.aligner()
        self.registry = TemplateRegistry.load(templates)
        self.renderers: dict[str, TemplateRenderer] = {}

    def template(self, category: str) -> tuple[Template, TemplateRenderer]:
        t = self.registry.for_category(category)
        if category not in self.renderers:
            self.renderers[category] = self.models.template_renderer(
                t, template_render_side(self.models.manifest.input_size)
            )
        return t, self.renderers[category]

    def close(self) -> None:
        for r in self.renderers.values():
            r.close()

    def error(self, t: Template, est: Viewpoint, truth: Viewpoint) -> float:
        """Geodesic error, modulo the template's symmetry (as ``ispa-eval``)."""
        return float(symmetric_error_deg(est, truth, t.symmetry))

    def slot_b(self, renderer: TemplateRenderer, vp: Viewpoint) -> tuple[np.ndarray, np.ndarray]:
        """α and CNN_D features of the template rendered at ``vp`` (the template's slot)."""
        at, r = self.al.render_template(renderer, vp)
        prep = prepare_render(r.rgb, r.alpha, r.depth, at)
        d = self.models.networks.run("disparity", {"disparity": prep.disparity[None]})
        return prep.alpha[None], d["disparity_features"]


def gap(deg: float, period: float) -> float:
    """|deg| wrapped to [0, period/2]."""
    return abs((float(deg) + period / 2) % period - period / 2)


def hypotheses(p: Probe, a: argparse.Namespace) -> list[dict]:
    photos = heldout_photos(a.index, [a.backgrounds], a.count * len(CATEGORIES), a.seed)
    rows = []
    for ph in photos:
        t, tr = p.template(ph.category)
        pf = p.al.photo_features(ph.rgb, ph.box)
        res = p.al.align_features(tr, pf, AlignOptions(hypotheses=16))
        rows.append(
            {
                "category": ph.category,
                "photo": ph,
                "err": [p.error(t, v, ph.truth) for v, _ in res.alternatives],
                "conf": [c for _, c in res.alternatives],
            }
        )
    print(f"{'choice':10s}" + "".join(f"{c:>13s}" for c in (*CATEGORIES, "all")))
    picks = {"top1": lambda r: 0}
    for k in (2, 4, 16):
        picks[f"conf{k}"] = lambda r, k=k: int(np.argmax(r["conf"][:k]))
        picks[f"oracle{k}"] = lambda r, k=k: int(np.argmin(r["err"][:k]))
    for name, pick in picks.items():
        cells = []
        for cat in (*CATEGORIES, "all"):
            rs = [r for r in rows if cat in ("all", r["category"])]
            e = np.array([r["err"][pick(r)] for r in rs])
            cells.append(f"{np.mean(e < 15):5.2f} ({np.median(e):4.1f}°)")
        print(f"{name:10s}" + "".join(f"{c:>13s}" for c in cells))
    return rows


def at_truth(p: Probe, a: argparse.Namespace) -> None:
    rows = hypotheses(p, a)
    print("\nphotos no start brings within 30°, the loop started at their true viewpoint:")
    for r in rows:
        if min(r["err"]) < 30:
            continue
        ph = r["photo"]
        t, tr = p.template(ph.category)
        pf = p.al.photo_features(ph.rgb, ph.box)
        start = Viewpoint(ph.truth.azimuth, ph.truth.elevation, 0.0)
        res = p.al.align_features(tr, pf, AlignOptions(start=start))
        first = res.trajectory[0].delta[0]
        print(
            f"  {ph.category:12s} {ph.instance[:32]:32s} truth az {ph.truth.azimuth:6.1f}: "
            f"first Δθ {first:+6.1f}, final error {p.error(t, res.viewpoint, ph.truth):5.1f}°"
        )


def pairs(p: Probe, a: argparse.Namespace) -> None:
    rng = np.random.default_rng(a.seed)
    meshes = split_meshes(a.index, CATEGORIES)
    bgs = load_backgrounds([a.backgrounds])
    near: dict[str, list[tuple[float, float]]] = {}
    ring: dict[str, list[tuple[float, float]]] = {}
    first = to_scene(trimesh.load(str(meshes["chair"][0][1]), process=False))  # type: ignore[arg-type]
    with TemplateRenderer(first, FRAME_SIZE) as photo_r:

        def shoot(scene: trimesh.Scene, vp: Viewpoint, seed: int):  # type: ignore[no-untyped-def]
            photo_r.set_object(scene)
            rgb, box = CameraSimulator(photo_r, bgs, seed).frame(vp)
            return p.al.photo_features(rgb, Box(*box))

        for cat in CATEGORIES:
            t, tr = p.template(cat)
            period = 360.0 / t.symmetry if t.symmetry > 1 else 360.0
            scenes = [
                randomize_untextured(to_scene(trimesh.load(str(m), process=False)), rng)  # type: ignore[arg-type]
                for _, m in meshes[cat]
            ]
            opts = AlignOptions()
            for _ in range(a.count):
                ia, ib = rng.choice(len(scenes), 2, replace=False)
                v = sample_viewpoint(rng)
                vb = Viewpoint(v.azimuth, v.elevation, v.tilt, 3.0)
                fb = shoot(scenes[ib], vb, int(rng.integers(2**31)))
                eb = p.al.align_features(tr, fb, opts).viewpoint
                # (a) a frame of the other instance near the reference's viewpoint
                d = rng.uniform([-40, -10, -5], [40, 10, 5])
                va = replace(vb.moved(d), elevation=float(np.clip(vb.elevation + d[1], -10, 65)))
                fa = shoot(scenes[ia], va, int(rng.integers(2**31)))
                ea = p.al.align_features(tr, fa, opts).viewpoint
                truth = float(wrap_angle(vb.azimuth - va.azimuth))
                mediated = relative_delta(ea, eb, t.symmetry)[0]
                (direct, _, _), _ = p.al.cnn_r(
                    fa.descriptors, fb.descriptors, *p.slot_b(tr, eb)
                )  # v_a − v_b
                # Both modulo the template's symmetry (the service's contract).
                near.setdefault(cat, []).append(
                    (gap(mediated - truth, period), gap(-direct - truth, period))
                )
                # (b) a ring of frames of the other instance at known viewpoints
                start, seed = sample_viewpoint(rng), int(rng.integers(2**31))
                ests = []
                for k in range(a.ring):
                    vk = Viewpoint(start.azimuth + 360.0 * k / a.ring, start.elevation, 0.0, 3.0)
                    vk = vk.wrapped()
                    fk = shoot(scenes[ia], vk, seed)
                    dk, _ = p.al.cnn_r(fb.descriptors, fk.descriptors, *p.slot_b(tr, vk))
                    ests.append(
                        (float(wrap_angle(vk.azimuth + dk[0])), vk.elevation + dk[1], dk[2])
                    )
                fused, _ = fuse_estimates(ests, period)
                ring.setdefault(cat, []).append(
                    (p.error(t, eb, vb), p.error(t, Viewpoint(*fused), vb))
                )
    print("(a) near alignment, error of the predicted Δθ: median / share < 10°")
    print("    (b) reference viewpoint: share within 15°, template-mediated vs ring consensus")
    for cat in (*CATEGORIES, "all"):
        n = np.array([x for c, v in near.items() if cat in ("all", c) for x in v])
        r = np.array([x for c, v in ring.items() if cat in ("all", c) for x in v])
        print(
            f"{cat:12s} (a) mediated {np.median(n[:, 0]):5.1f}° / {np.mean(n[:, 0] < 10):.2f}"
            f"  photo-to-photo {np.median(n[:, 1]):5.1f}° / {np.mean(n[:, 1] < 10):.2f}"
            f"   (b) mediated {np.mean(r[:, 0] < 15):.2f}  ring {np.mean(r[:, 1] < 15):.2f}"
            f"  ring right where mediated wrong: {np.sum((r[:, 0] >= 15) & (r[:, 1] < 15))}"
            f" of {np.sum(r[:, 0] >= 15)}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("probe", choices=("hypotheses", "at-truth", "pairs"))
    ap.add_argument("--count", type=int, default=25, help="photos or pairs per category")
    ap.add_argument("--ring", type=int, default=12, help="pairs: camera frames in the ring")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    ap.add_argument("--backgrounds", type=Path, default=Path("/usr/share/backgrounds/mate/nature"))
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    a = ap.parse_args()
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    p = Probe(a.models, a.templates)
    try:
        {"hypotheses": hypotheses, "at-truth": at_truth, "pairs": pairs}[a.probe](p, a)
    finally:
        p.close()


if __name__ == "__main__":
    main()
