"""A model set's ONNX networks loaded back into the torch heads (``ispa-train --init-from``).

So a shipped set can be trained further without its training checkpoint, e.g. only its
scorer (``ispa-train --init-from models --scorer-only``).  The exported graphs fold each
batch norm into the convolution before it (``torch.onnx``'s evaluation-mode fusion), so
a folded convolution is loaded as that convolution's weights plus a batch norm that
adds the folded bias and nothing else (unit scale, zero mean, unit variance).  Linear
layers keep their names in the graphs and are loaded by name; convolutions, whose
folded weights are renamed, in the graph's order, which is the modules' (every shape is
checked).  :func:`heads_from_model_set` then compares the torch heads with onnxruntime
on ``ispa-export``'s random inputs (:func:`~ispa_train.onnx_export.random_inputs`), and refuses a set it does not reproduce.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper
from torch import nn

from ispa_pose.preprocess import INPUT_SIZE
from ispa_train import networks as N
from ispa_train.onnx_export import PARITY_TOLERANCE, random_inputs, specs
from ispa_train.train import Heads

# (ONNX file, the Heads attribute it holds, the prefix torch.onnx gave its parameters).
# correspondence.onnx also holds the trunk, ImageNet's and frozen: only the head is read.
_PARTS = (
    ("correspondence", "descriptor", "head."),
    ("disparity", "disparity", ""),
    ("pose", "pose", ""),
    ("coarse", "coarse", "m."),
    ("direct", "direct", "m."),
)


def _layers(module: nn.Module) -> list[tuple[str, nn.Module]]:
    """Convolutions and linear layers in registration order (the graph's order)."""
    return [(n, m) for n, m in module.named_modules() if isinstance(m, nn.Conv2d | nn.Linear)]


def _load_part(model: onnx.ModelProto, module: nn.Module, prefix: str, skip: str | None) -> None:
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    convs = [
        [inits[x] for x in n.input[1:] if x in inits]
        for n in model.graph.node
        if n.op_type == "Conv"
    ]
    layers = [(n, m) for n, m in _layers(module) if skip is None or not n.startswith(skip)]
    torch_convs = [(n, m) for n, m in layers if isinstance(m, nn.Conv2d)]
    convs = convs[len(convs) - len(torch_convs) :]  # the trunk's come first (correspondence)
    bns = {n: m for n, m in module.named_modules() if isinstance(m, nn.BatchNorm2d)}
    with torch.no_grad():
        for (name, conv), params in zip(torch_convs, convs, strict=True):
            w = torch.from_numpy(params[0].copy())
            if w.shape != conv.weight.shape:
                raise ValueError(
                    f"{prefix}{name}: graph weight {tuple(w.shape)}, torch {tuple(conv.weight.shape)}"
                )
            conv.weight.copy_(w)
            bias = torch.from_numpy(params[1].copy()) if len(params) > 1 else None
            if conv.bias is not None:
                conv.bias.copy_(bias if bias is not None else torch.zeros_like(conv.bias))
                continue
            # A folded conv + batch norm: the norm after it (the next sibling) adds the bias.
            parent, _, idx = name.rpartition(".")
            bn = bns.get(f"{parent}.{int(idx) + 1}" if parent else str(int(idx) + 1))
            if bn is None:
                raise ValueError(f"{prefix}{name}: no batch norm after a bias-free convolution")
            bn.weight.fill_(1.0)
            bn.bias.copy_(bias if bias is not None else torch.zeros_like(bn.bias))
            assert bn.running_mean is not None and bn.running_var is not None
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        for name, lin in layers:
            if not isinstance(lin, nn.Linear):
                continue
            for p in ("weight", "bias"):
                key = f"{prefix}{name}.{p}"
                if key not in inits:
                    raise ValueError(f"{key} is not in the graph")
                getattr(lin, p).copy_(torch.from_numpy(inits[key].copy()))


def heads_from_model_set(models: str | Path, scorer_branch: bool = False) -> Heads:
    """The torch heads of the ONNX model set in ``models`` (a folder with manifest.json).

    With ``scorer_branch`` the scorer is a new branch (:class:`~ispa_train.networks.
    PoseEstimator`), freshly initialized, where the set's scorer was a linear layer.
    Raises ValueError where the set cannot be loaded, or where the loaded heads do not
    reproduce its networks within ``ispa-export``'s parity tolerance.
    """
    folder = Path(models)
    manifest = json.loads((folder / "manifest.json").read_text())
    cfg = manifest.get("training", {}).get("config", {})
    size = int(manifest.get("input_size", INPUT_SIZE))
    trunk = str(cfg.get("trunk", N.DEFAULT_TRUNK))
    if cfg.get("tune_trunk"):
        raise ValueError(f"{folder}: a tuned trunk cannot be loaded back (only frozen-trunk sets)")
    was_branch = bool(cfg.get("scorer_branch", False))
    if was_branch and not scorer_branch:
        raise ValueError(f"{folder}'s scorer is a branch of its own: load it with scorer_branch")
    heads = Heads(False, size, trunk, scorer_branch)
    new_scorer = scorer_branch and not was_branch
    for file, attr, prefix in _PARTS:
        path = folder / f"{file}.onnx"
        if not path.is_file():
            raise ValueError(f"{path} is missing")
        skip = "aligned" if attr == "pose" and new_scorer else None
        _load_part(onnx.load(str(path)), getattr(heads, attr), prefix, skip)
    _check_parity(heads, folder, size, new_scorer)
    return heads


def _check_parity(heads: Heads, folder: Path, size: int, new_scorer: bool) -> None:
    heads.eval()
    for name, (module, shapes, outputs) in specs(heads, size).items():
        sess = ort.InferenceSession(
            str(folder / f"{name}.onnx"), providers=["CPUExecutionProvider"]
        )
        feeds = random_inputs(shapes, 2, 0)
        got = sess.run(None, feeds)
        module.eval()
        with torch.no_grad():
            want = module(*(torch.from_numpy(v) for v in feeds.values()))
        want = want if isinstance(want, tuple) else (want,)
        for out, g, w in zip(outputs, got, want, strict=True):
            if new_scorer and name == "pose" and out == "aligned":
                continue
            diff = float(np.abs(g - w.numpy()).max())
            if diff > PARITY_TOLERANCE:
                raise ValueError(
                    f"{folder / name}.onnx's {out} differs from the loaded heads by {diff:.2g}"
                )
