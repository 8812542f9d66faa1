"""Export the trained networks to ONNX with a parity check (``ispa-export``).

Writes ``correspondence.onnx``, ``coarse.onnx``, ``disparity.onnx``, ``pose.onnx`` (the
four the server runs) and ``direct.onnx`` (the baseline, for ``ispa-eval --method
direct``) with named inputs/outputs and a dynamic batch axis, runs ``onnx.checker``,
compares onnxruntime with torch on random inputs (max abs diff must be < 1e-4) and
writes ``manifest.json`` with sha256, shapes, normalization, bins and template ids.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ispa_pose.geometry import AZIMUTH_BINS, ELEVATION_BINS, TILT_BINS
from ispa_pose.networks import TILT_CONVENTION, Manifest, sha256
from ispa_pose.preprocess import DISPARITY_SHIFT, INPUT_SIZE, disparity_side, grid_side
from ispa_pose.reliability import RELIABILITY_FILE, discard_stale
from ispa_pose.rendering import PYRENDER_MULTISAMPLE, TEMPLATE_MULTISAMPLE
from ispa_train import networks as N
from ispa_train.train import Heads

log = logging.getLogger(__name__)
PARITY_TOLERANCE = 1e-4


class _Coarse(nn.Module):
    def __init__(self, m: N.CoarseClassifier) -> None:
        super().__init__()
        self.m = m

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        az, el = self.m(features)
        return az, el


class _Direct(nn.Module):
    def __init__(self, m: N.DirectClassifier) -> None:
        super().__init__()
        self.m = m

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.m(features)


def specs(
    heads: Heads, input_size: int = INPUT_SIZE
) -> dict[str, tuple[nn.Module, dict[str, tuple[int, ...]], list[str]]]:
    """name → (module, input shapes without batch, output names), for a ``input_size``² input."""
    g, d = grid_side(input_size), N.DESCRIPTOR_DIM
    p = disparity_side(input_size)
    trunk = N.Trunk(pretrained=True, top=heads.trunk_top, name=heads.trunk)
    c = trunk.spec.channels
    return {
        "correspondence": (
            N.CorrespondenceNet(trunk, heads.descriptor),
            {"image": (3, input_size, input_size)},
            ["descriptors", "features"],
        ),
        "coarse": (
            _Coarse(heads.coarse),
            {"features": (c, g, g)},
            ["azimuth", "elevation"],
        ),
        "disparity": (
            heads.disparity,
            {"disparity": (2, p, p)},
            ["disparity_features"],
        ),
        "pose": (
            heads.pose,
            {
                "desc_a": (d, g, g),
                "desc_b": (d, g, g),
                "alpha_b": (1, g, g),
                "disparity_features": (32, g, g),
            },
            ["d_azimuth", "d_elevation", "d_tilt", "azimuth", "aligned"],
        ),
        "direct": (
            _Direct(heads.direct),
            {"features": (c, g, g)},
            ["azimuth", "elevation", "tilt"],
        ),
    }


def random_inputs(
    shapes: dict[str, tuple[int, ...]], batch: int, seed: int
) -> dict[str, np.ndarray]:
    """Plausible random feeds: unit-norm descriptors, α in [0, 1], small disparities."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, s in shapes.items():
        x = rng.normal(size=(batch, *s)).astype(np.float32)
        if k.startswith("desc"):
            x /= np.linalg.norm(x, axis=1, keepdims=True)
        elif k == "alpha_b":
            x = rng.uniform(size=(batch, *s)).astype(np.float32)
        elif k == "disparity":
            x *= 0.05
        elif k == "features" or k == "disparity_features":
            x = np.abs(x)
        out[k] = x
    return out


def export_one(
    name: str, module: nn.Module, shapes: dict[str, tuple[int, ...]], outputs: list[str], out: Path
) -> float:
    """Export one network, check it, and return the max abs torch-vs-onnxruntime difference."""
    import onnx
    import onnxruntime as ort

    module.eval()
    path = out / f"{name}.onnx"
    example = random_inputs(shapes, 2, 0)
    args = tuple(torch.from_numpy(v) for v in example.values())
    dyn = {k: {0: "batch"} for k in [*shapes, *outputs]}
    torch.onnx.export(
        module,
        args,
        str(path),
        input_names=list(shapes),
        output_names=outputs,
        dynamic_axes=dyn,
        opset_version=17,
        dynamo=False,
    )
    onnx.checker.check_model(onnx.load(str(path)))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    for batch, seed in ((1, 1), (3, 2)):
        feeds = random_inputs(shapes, batch, seed)
        with torch.no_grad():
            ref = module(*(torch.from_numpy(v) for v in feeds.values()))
        ref = ref if isinstance(ref, tuple) else (ref,)
        got = sess.run(outputs, feeds)
        for r, g in zip(ref, got, strict=True):
            worst = max(worst, float(np.max(np.abs(r.numpy() - g))))
    return worst


def export(
    checkpoint: Path | None, out: Path, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Export every network and write the manifest; returns the manifest."""
    heads = Heads()
    meta: dict[str, Any] = {"trained": False}
    tuned = False
    size = INPUT_SIZE
    template_ids: list[str] = []
    multisample = TEMPLATE_MULTISAMPLE
    if checkpoint is not None:
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)
        tuned = bool(state["config"].get("tune_trunk", False))
        size = int(state["config"].get("input_size", INPUT_SIZE))
        heads = Heads(
            tuned,
            size,
            str(state["config"].get("trunk", N.DEFAULT_TRUNK)),
            bool(state["config"].get("scorer_branch", False)),
        )
        heads.load_state_dict(state["heads"])
        if heads.trunk_top is not None:
            heads.trunk_top.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
        template_ids = list(state.get("template_ids", []))
        # Checkpoints from before the field trained on pyrender's own MSAA grid.
        multisample = int(state.get("template_multisample", PYRENDER_MULTISAMPLE))
        cfg = dict(state["config"])
        history = cfg.pop("history", [])
        meta = {
            "trained": True,
            "step": state["step"],
            "config": cfg,
            "final_validation": history[-1:],
        }
    heads.eval()
    spec = N.trunk_spec(heads.trunk)
    out.mkdir(parents=True, exist_ok=True)
    networks = {}
    for name, (module, shapes, outputs) in specs(heads, size).items():
        diff = export_one(name, module, shapes, outputs, out)
        if diff >= PARITY_TOLERANCE:
            raise RuntimeError(f"{name}: onnxruntime differs from torch by {diff:.2e}")
        log.info("%s: parity max abs diff %.2e", name, diff)
        networks[name] = {
            "file": f"{name}.onnx",
            "sha256": sha256(out / f"{name}.onnx"),
            "inputs": {k: ["batch", *v] for k, v in shapes.items()},
            "outputs": outputs,
            "parity_max_abs_diff": diff,
        }
    manifest = {
        "format": "ispa-models/1",
        "networks": {k: v for k, v in networks.items() if k != "direct"},
        "baselines": {"direct": networks["direct"]},
        "input_size": size,
        "normalization": "RGB, (x - 127) / 128, NCHW float32",
        "crop": "square around the object box, side = longer box side x 1.16",
        "disparity": {"size": disparity_side(size), "shift_deg": list(DISPARITY_SHIFT)},
        "bins": {
            "azimuth": {
                "n": AZIMUTH_BINS.n,
                "mu": AZIMUTH_BINS.mu,
                "range_deg": AZIMUTH_BINS.range_deg,
            },
            "elevation": {
                "n": ELEVATION_BINS.n,
                "mu": ELEVATION_BINS.mu,
                "range_deg": ELEVATION_BINS.range_deg,
            },
            "tilt": {"n": TILT_BINS.n, "mu": TILT_BINS.mu, "range_deg": TILT_BINS.range_deg},
            "coarse_azimuth": N.COARSE_AZIMUTH_BINS,
            "coarse_elevation_edges": list(N.COARSE_ELEVATION_EDGES),
        },
        "template_ids": template_ids,
        "template_frame": "+z up, front -y, box-centred, unit bounding-box diagonal",
        "viewpoint_convention": {
            "tilt": TILT_CONVENTION,
            "rotation": "R = Rz(tilt) Rx(elevation - 90) Rz(-azimuth), world to camera",
        },
        "template_render": {"multisample": multisample},
        "backbone": f"{spec.title} (ImageNet, PyPI {spec.weights}), cut at stride 16 "
        + f"({spec.channels} channels), "
        + (f"frozen but its last {N.TUNED_BLOCKS} block(s), fine-tuned" if tuned else "frozen"),
        "training": meta,
        **(extra or {}),
    }
    # The foreground network of part transfer does not depend on these networks: an
    # export over a folder that has one keeps it (the loop's settings are not kept: they
    # are measured for the networks, make sweep MODEL_CARD=1).
    old = out / "manifest.json"
    if old.exists():
        kept = {
            name: entry
            for name, entry in (json.loads(old.read_text()).get("extras") or {}).items()
            if (out / entry["file"]).exists()
        }
        if kept:
            manifest["extras"] = kept
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if discard_stale(out, Manifest(manifest).network_digests):
        log.info("removed %s: fitted for the networks this export replaced (make reliability "
                 "fits one for these)", out / RELIABILITY_FILE)  # fmt: skip
    return manifest


def main(argv: list[str] | None = None) -> None:
    """CLI of ``ispa-export``."""
    ap = argparse.ArgumentParser(prog="ispa-export", description=__doc__)
    ap.add_argument("--checkpoint", type=Path, default=Path("runs/train/checkpoint.pt"))
    ap.add_argument("--out", type=Path, default=Path("models"))
    ap.add_argument("--untrained", action="store_true", help="export randomly initialized heads")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    torch.manual_seed(0)
    export(None if a.untrained else a.checkpoint, a.out)


if __name__ == "__main__":
    main()
