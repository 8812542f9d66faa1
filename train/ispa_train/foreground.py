"""The foreground network: which pixels of the photo's crop are the object.

Part transfer keeps its labels inside the object's mask. GrabCut seeded by the aligned
render alone cannot cut it well where the instance's shape differs from the template's
(its render then overlaps the object by an IoU of ~0.5 on unseen chairs) and the
background's colours resemble the object's. This small encoder-decoder sees the photo's
crop and the aligned render's alpha (a 4-channel 128² input) and answers a mask logit per
pixel; ``ispa_pose.part_transfer`` refines its answer with GrabCut at a working
resolution and resamples it smoothly into the photo.

Trained on synthetic photos with exact masks: the training split's meshes, painted with
textures or random colours, over indoor room photos, the prior rendered from the
template at a viewpoint off the truth by about the loop's error. Three steps, each
resumable (``make foreground``)::

    python -m ispa_train.foreground data --out data/cache/foreground-0.npz --seed 0 ...
    python -m ispa_train.foreground train data/cache/foreground-*.npz --run runs/foreground
    python -m ispa_train.foreground export runs/foreground --models models
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ispa_pose.part_transfer import FOREGROUND_SIDE, foreground_input

log = logging.getLogger("ispa.foreground")

SIDE = FOREGROUND_SIDE
"""Input and output side of the network, pixels (the networks' 160² crop, resized)."""
CROP = 160
PRIOR_NOISE_DEG = (12.0, 5.0, 3.0)
"""σ of the prior's viewpoint error (azimuth, elevation, tilt): about the loop's."""
FILE = "foreground.onnx"


def _setup_paths(paths: list[str]) -> list[Path]:
    return [Path(p) for p in paths]


def make_data(a: argparse.Namespace) -> None:
    """Synthesize ``a.count`` samples into ``a.out`` (npz: rgb, prior, mask), resumable
    in chunks of 250 (``a.out`` gets ``.partN`` files until it is complete)."""
    import os

    import trimesh

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from ispa_pose.geometry import Viewpoint
    from ispa_pose.meshes import to_scene
    from ispa_pose.preprocess import Box, mask_box, square_crop_matrix, warp
    from ispa_pose.rendering import TemplateRenderer
    from ispa_pose.templates import TemplateRegistry
    from ispa_train.importer import read_index
    from ispa_train.synthesis import Augment, load_backgrounds, sample_viewpoint, synthesize

    out = Path(a.out)
    if out.exists():
        log.info("%s exists", out)
        return
    rng_meshes = np.random.default_rng(a.seed)
    entries = [e for e in read_index(a.index) if e.split == "train"]
    by_cat: dict[str, list[Any]] = {}
    for e in entries:
        scene = to_scene(trimesh.load(str(a.index.parent / e.path), process=False))  # type: ignore[arg-type]
        for g in scene.geometry.values():
            vis = g.visual
            if isinstance(vis, trimesh.visual.ColorVisuals) and not vis.defined:
                g.visual = trimesh.visual.ColorVisuals(
                    g, face_colors=[*rng_meshes.integers(40, 230, 3), 255]
                )
        by_cat.setdefault(e.category, []).append(scene)
    cats = sorted(by_cat)
    backgrounds = load_backgrounds(a.backgrounds)
    textures = load_backgrounds(a.textures) if a.textures else []
    augment = Augment(textures=textures, texture=0.5 if textures else 0.0)
    registry = TemplateRegistry.load(a.templates)
    chunk = 250
    parts: list[Path] = []
    first = cats[0]
    with TemplateRenderer(by_cat[first][0], 256) as pr:
        templates = {c: TemplateRenderer(registry.for_category(c), 192) for c in cats}
        try:
            for start in range(0, a.count, chunk):
                part = out.with_name(f"{out.name}.part{start // chunk}.npz")
                parts.append(part)
                if part.exists():
                    continue
                rng = np.random.default_rng([a.seed, start])
                rgbs, priors, masks = [], [], []
                for _ in range(min(chunk, a.count - start)):
                    cat = cats[int(rng.integers(len(cats)))]
                    pr.set_object(by_cat[cat][int(rng.integers(len(by_cat[cat])))])
                    v = sample_viewpoint(rng)
                    vp = Viewpoint(v.azimuth, v.elevation, v.tilt, 3.0)
                    photo = synthesize(rng, pr, backgrounds, vp, occlusion=0.1, augment=augment)
                    alpha = pr.render(vp).alpha
                    m = square_crop_matrix(photo.box, CROP)
                    crop = warp(photo.full, m, CROP)
                    gt = warp(alpha, m, CROP)
                    noise = rng.normal(0.0, 1.0, 3) * np.array(PRIOR_NOISE_DEG)
                    off = Viewpoint(vp.azimuth + noise[0], vp.elevation + noise[1],
                                    vp.tilt + noise[2], 2.2).wrapped()  # fmt: skip
                    r = templates[cat].render(off)
                    tbox = mask_box(r.alpha) or Box(0, 0, r.alpha.shape[1], r.alpha.shape[0])
                    prior = warp(r.alpha, square_crop_matrix(tbox, CROP), CROP)
                    rgbs.append(cv2.resize(crop, (SIDE, SIDE), interpolation=cv2.INTER_AREA))
                    priors.append(cv2.resize(prior, (SIDE, SIDE), interpolation=cv2.INTER_AREA))
                    masks.append(cv2.resize(gt, (SIDE, SIDE), interpolation=cv2.INTER_AREA))
                np.savez(
                    part,
                    rgb=np.stack(rgbs),
                    prior=(np.stack(priors) * 255).astype(np.uint8),
                    mask=(np.stack(masks) * 255).astype(np.uint8),
                )
                log.info("%s: %d samples", part, start + len(rgbs))
        finally:
            for t in templates.values():
                t.close()
    data = [np.load(p) for p in parts]
    arrays = {k: np.concatenate([d[k] for d in data]) for k in ("rgb", "prior", "mask")}
    np.savez(out, rgb=arrays["rgb"], prior=arrays["prior"], mask=arrays["mask"])
    for p in parts:
        p.unlink()
    log.info("wrote %s", out)


def network() -> Any:
    """The encoder-decoder (torch): 4 → 1 channels at 128², three scales, ~120 k weights."""
    import torch
    from torch import nn

    def block(i: int, o: int) -> nn.Module:
        return nn.Sequential(
            nn.Conv2d(i, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
            nn.Conv2d(o, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
        )  # fmt: skip

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.e1, self.e2, self.e3 = block(4, 16), block(16, 32), block(32, 48)
            self.mid = block(48, 64)
            self.d3, self.d2, self.d1 = block(64 + 48, 48), block(48 + 32, 32), block(32 + 16, 16)
            self.head = nn.Conv2d(16, 1, 1)
            self.pool = nn.MaxPool2d(2)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            up = nn.functional.interpolate
            e1 = self.e1(x)
            e2 = self.e2(self.pool(e1))
            e3 = self.e3(self.pool(e2))
            m = self.mid(self.pool(e3))
            d3 = self.d3(torch.cat([up(m, scale_factor=2.0), e3], 1))
            d2 = self.d2(torch.cat([up(d3, scale_factor=2.0), e2], 1))
            d1 = self.d1(torch.cat([up(d2, scale_factor=2.0), e1], 1))
            return self.head(d1)

    return Net()


def train(a: argparse.Namespace) -> None:
    """Train (resumable: ``a.run/checkpoint.pt`` every 200 steps)."""
    import torch

    torch.set_num_threads(a.threads)
    data = [np.load(p) for p in a.data]
    rgb = np.concatenate([d["rgb"] for d in data])
    prior = np.concatenate([d["prior"] for d in data]).astype(np.float32) / 255
    mask = np.concatenate([d["mask"] for d in data]).astype(np.float32) / 255
    n = len(rgb)
    held = np.arange(n) % 20 == 0  # 5 % kept aside to watch
    log.info("%d samples (%d held aside)", n, held.sum())
    run = Path(a.run)
    run.mkdir(parents=True, exist_ok=True)
    net = network()
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=a.lr, total_steps=a.steps)
    step = 0
    ck = run / "checkpoint.pt"
    if ck.exists():
        state = torch.load(ck, weights_only=False)
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        step = state["step"]
        log.info("resumed at step %d", step)
    rng = np.random.default_rng(step)
    train_idx = np.flatnonzero(~held)
    logf = (run / "log.jsonl").open("a")
    t0 = time.perf_counter()
    net.train()
    while step < a.steps:
        idx = rng.choice(train_idx, a.batch, replace=False)
        r, p, m = rgb[idx], prior[idx], mask[idx]
        flip = rng.random(a.batch) < 0.5  # left/right flips of photo, prior and mask alike
        r[flip], p[flip], m[flip] = r[flip][:, :, ::-1], p[flip][:, :, ::-1], m[flip][:, :, ::-1]
        if rng.random() < 0.3:  # sometimes no useful prior: the photo must carry it
            p = p * 0.0
        x = torch.from_numpy(foreground_input(r, p))
        y = torch.from_numpy(np.ascontiguousarray(m[:, None]))
        logit = net(x)
        prob = torch.sigmoid(logit)
        bce = torch.nn.functional.binary_cross_entropy_with_logits(logit, y)
        inter = (prob * y).sum((1, 2, 3))
        dice = 1 - (2 * inter + 1) / (prob.sum((1, 2, 3)) + y.sum((1, 2, 3)) + 1)
        loss = bce + dice.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        if step % 50 == 0:
            rec = {
                "step": step,
                "loss": round(float(loss.detach()), 4),
                "s": round(time.perf_counter() - t0),
            }
            logf.write(json.dumps(rec) + "\n")
            logf.flush()
            log.info("%s", rec)
        if step % 200 == 0 or step == a.steps:
            torch.save({"net": net.state_dict(), "opt": opt.state_dict(),
                        "sched": sched.state_dict(), "step": step}, ck)  # fmt: skip
    net.eval()
    with torch.no_grad():
        hi = np.flatnonzero(held)
        ious = []
        for i in range(0, len(hi), 64):
            j = hi[i : i + 64]
            pr = (
                torch.sigmoid(net(torch.from_numpy(foreground_input(rgb[j], prior[j])))).numpy()[
                    :, 0
                ]
                > 0.5
            )
            gt = mask[j] > 0.5
            ious += list((pr & gt).sum((1, 2)) / np.maximum((pr | gt).sum((1, 2)), 1))
    log.info("held-aside median IoU at %d²: %.3f", SIDE, float(np.median(ious)))
    (run / "held.json").write_text(
        json.dumps({"median_iou": float(np.median(ious)), "n": len(ious)})
    )


def export(a: argparse.Namespace) -> None:
    """Export the run's network to ``a.models/foreground.onnx`` (parity-checked against
    torch) and name it in the manifest's ``extras``."""
    import torch

    from ispa_pose.networks import sha256

    net = network()
    net.load_state_dict(torch.load(Path(a.run) / "checkpoint.pt", weights_only=False)["net"])
    net.eval()
    path = Path(a.models) / FILE
    x = torch.from_numpy(
        np.random.default_rng(0).normal(0, 1, (2, 4, SIDE, SIDE)).astype(np.float32)
    )
    torch.onnx.export(net, (x,), str(path), input_names=["image"], output_names=["logit"],
                      dynamic_axes={"image": {0: "batch"}, "logit": {0: "batch"}},
                      opset_version=17, dynamo=False)  # fmt: skip
    import onnxruntime as ort

    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        None, {"image": x.numpy()}
    )[0]
    with torch.no_grad():
        want = net(x).numpy()
    diff = float(np.abs(got - want).max())
    if diff > 1e-3:
        raise RuntimeError(f"foreground.onnx differs from torch by {diff:.2e}")
    mpath = Path(a.models) / "manifest.json"
    manifest = json.loads(mpath.read_text())
    extras = manifest.setdefault("extras", {})
    extras["foreground"] = {
        "file": FILE,
        "sha256": sha256(path),
        "inputs": {"image": ["batch", 4, SIDE, SIDE]},
        "outputs": ["logit"],
        "parity_max_abs_diff": diff,
        "input": "photo crop (x-127)/128 RGB + the aligned render's alpha, 128x128",
    }
    mpath.write_text(json.dumps(manifest, indent=1))
    log.info("wrote %s (parity %.1e) and its manifest entry", path, diff)


def main(argv: list[str] | None = None) -> None:
    """CLI: data, train, export."""
    ap = argparse.ArgumentParser(prog="python -m ispa_train.foreground", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("data")
    d.add_argument("--out", required=True)
    d.add_argument("--count", type=int, default=3000)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    d.add_argument("--templates", type=Path, default=Path("templates"))
    d.add_argument("--backgrounds", action="append", required=True)
    d.add_argument("--textures", action="append", default=[])
    t = sub.add_parser("train")
    t.add_argument("data", nargs="+")
    t.add_argument("--run", default="runs/foreground")
    t.add_argument("--steps", type=int, default=1500)
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--lr", type=float, default=3e-3)
    t.add_argument("--threads", type=int, default=2)
    e = sub.add_parser("export")
    e.add_argument("run")
    e.add_argument("--models", default="models")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    {"data": make_data, "train": train, "export": export}[a.cmd](a)


if __name__ == "__main__":
    main()
