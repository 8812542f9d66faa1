"""Combine exported model sets into one ensemble set (``ispa-ensemble``; onnx only, no torch).

An ensemble set has the same five files, names and inputs as any model set, so the
server runs it unchanged; inside each file every member runs on the same inputs:

==================  ===========================================================
``correspondence``  every member's ``descriptors`` and ``features``, concatenated
                    along channels (M × 64 and the members' trunk channels)
``coarse``          each member on its slice of ``features``; the outputs are the
                    log of the members' mean probabilities (the server's softmax
                    gives the mean back)
``direct``          likewise
``disparity``       every member's ``disparity_features``, concatenated
``pose``            each member on its slices of ``desc_a``, ``desc_b`` and
                    ``disparity_features`` (``alpha_b`` is shared); Δ and azimuth
                    heads as ``coarse``; ``aligned`` = the mean logit of the members
                    that have the scorer
==================  ===========================================================

Members trained with the old tilt sign (no ``viewpoint_convention`` in their manifest)
have their tilt heads' bins reversed, which negates the tilt (``MuLawBins.negated``: the
bins are symmetric about 0), so the ensemble answers in PASCAL3D+'s convention throughout.

Nodes that compute the same thing in two members (the frozen ImageNet trunk: the same
operators on byte-identical weights) are computed once: initializers are shared by
content, and a node whose operator, attributes and inputs equal an earlier one's is
replaced by it (common-subexpression elimination, done here rather than left to
onnxruntime's optimizer because it only merges initializers that share a name). With a
frozen trunk the ensemble's added cost is the members' heads only (members with different
trunks, e.g. Lite0 and Lite2, run both).

Every file is checked against the members run separately in onnxruntime on random
inputs (max abs diff < 1e-4), as ``ispa-export`` checks ONNX against torch.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from ispa_pose.networks import NETWORK_NAMES, TILT_CONVENTION, Manifest, sha256
from ispa_pose.reliability import RELIABILITY_FILE, discard_stale

log = logging.getLogger(__name__)
PARITY_TOLERANCE = 1e-4

CONCATENATED = {"correspondence": ("descriptors", "features"), "disparity": ("disparity_features",)}
"""Per-pixel outputs: the members' channels side by side, split again downstream."""
SLICED = {
    "coarse": ("features",),
    "direct": ("features",),
    "pose": ("desc_a", "desc_b", "disparity_features"),
}
"""Inputs each member reads its own channel slice of (the others are shared)."""
AVERAGED = {
    "coarse": ("azimuth", "elevation"),
    "direct": ("azimuth", "elevation", "tilt"),
    "pose": ("d_azimuth", "d_elevation", "d_tilt", "azimuth"),
}
"""Classifier logits: log of the members' mean softmax."""
TILT_HEADS = {"direct": "tilt", "pose": "d_tilt"}
"""Tilt logits, reversed for members with the old tilt sign."""
SCORER = ("pose", "aligned")
"""CNN_R's aligned/not-aligned logit: the mean over the members that have it."""


class EnsembleError(ValueError):
    """The members cannot be combined (different bins, input sizes, templates, ...)."""


@dataclass(frozen=True)
class Member:
    """One model set folder and its manifest."""

    root: Path
    manifest: Manifest

    @classmethod
    def load(cls, root: Path) -> Member:
        return cls(root, Manifest(json.loads((root / "manifest.json").read_text())))

    def entry(self, name: str) -> dict[str, Any] | None:
        raw = self.manifest.raw
        return (raw.get("networks") or {}).get(name) or (raw.get("baselines") or {}).get(name)

    def model(self, name: str) -> onnx.ModelProto:
        entry = self.entry(name)
        assert entry is not None
        return onnx.load(str(self.root / entry["file"]))


def _check_compatible(members: list[Member]) -> None:
    first = members[0].manifest.raw
    keys = (
        "input_size",
        "bins",
        "disparity",
        "template_ids",
        "normalization",
        "crop",
        "template_render",
    )
    for key in keys:
        for m in members[1:]:
            if m.manifest.raw.get(key) != first.get(key):
                raise EnsembleError(f"{m.root}: manifest '{key}' differs from {members[0].root}'s")


SHARE_TOLERANCE = 1e-5
"""Initializers closer than this (absolute and relative) are shared: two exports of the
same frozen trunk fold its batch norms into its convolutions with float rounding that
differs by ~1e-6."""


def _same_tensor(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if not np.issubdtype(a.dtype, np.floating):
        return bool(np.array_equal(a, b))
    return bool(np.allclose(a, b, rtol=SHARE_TOLERANCE, atol=SHARE_TOLERANCE))


class _Builder:
    """One ensemble graph: members' nodes renamed, shared by content where identical."""

    def __init__(self, opsets: list[onnx.OperatorSetIdProto]) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[TensorProto] = []
        self.opsets = opsets
        self._by_shape: dict[tuple[int, tuple[int, ...]], list[tuple[np.ndarray, str]]] = {}
        self._by_node: dict[tuple[Any, ...], list[str]] = {}
        self._n = 0

    def fresh(self, hint: str) -> str:
        self._n += 1
        return f"ens/{hint}_{self._n}"

    def constant(self, hint: str, value: np.ndarray) -> str:
        return self.add_initializer(numpy_helper.from_array(value, self.fresh(hint)))

    def add_initializer(self, t: TensorProto) -> str:
        """Add ``t`` unless an equal one (within :data:`SHARE_TOLERANCE`) exists; returns
        the name to use."""
        arr = numpy_helper.to_array(t)
        same_shape = self._by_shape.setdefault((t.data_type, tuple(t.dims)), [])
        for other, name in same_shape:
            if _same_tensor(arr, other):
                return name
        same_shape.append((arr, t.name))
        self.initializers.append(t)
        return t.name

    def node(self, op: str, inputs: list[str], n_out: int = 1, **attrs: Any) -> list[str]:
        outs = [self.fresh(op.lower()) for _ in range(n_out)]
        self.add_node(helper.make_node(op, inputs, outs, **attrs))
        return outs

    def add_node(self, node: onnx.NodeProto) -> dict[str, str]:
        """Append ``node`` unless an identical one exists; returns {output: name to use}."""
        attrs = tuple(sorted(a.SerializeToString() for a in node.attribute))
        key = (node.domain, node.op_type, tuple(node.input), attrs, len(node.output))
        if key in self._by_node:
            return dict(zip(node.output, self._by_node[key], strict=True))
        self._by_node[key] = list(node.output)
        self.nodes.append(node)
        return {o: o for o in node.output}

    def add_member(
        self, model: onnx.ModelProto, prefix: str, feeds: dict[str, str]
    ) -> dict[str, str]:
        """Add one member's graph reading ``feeds`` (its input name → tensor); returns
        its output name → tensor."""
        g = model.graph
        names: dict[str, str] = dict(feeds)
        names[""] = ""  # optional inputs left out
        for t in g.initializer:
            t2 = copy.deepcopy(t)
            t2.name = f"{prefix}/{t.name}"
            names[t.name] = self.add_initializer(t2)
        for node in g.node:
            if any(
                a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
                for a in node.attribute
            ):
                raise EnsembleError(f"{node.op_type} with a subgraph is not supported")
            n2 = copy.deepcopy(node)
            n2.name = f"{prefix}/{node.name}"
            del n2.input[:]
            n2.input.extend(names[i] for i in node.input)
            del n2.output[:]
            n2.output.extend(f"{prefix}/{o}" for o in node.output)
            alias = self.add_node(n2)
            for o in node.output:
                names[o] = alias[f"{prefix}/{o}"]
        return {o.name: names[o.name] for o in g.output}

    def model(
        self, inputs: list[onnx.ValueInfoProto], outputs: dict[str, tuple[str, int]]
    ) -> onnx.ModelProto:
        """The graph with ``outputs`` (ensemble name → (tensor, rank)) as its outputs."""
        out_infos = []
        for name, (tensor, rank) in outputs.items():
            self.nodes.append(helper.make_node("Identity", [tensor], [name]))  # never merged
            shape = ["batch", *([None] * (rank - 1))]
            out_infos.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shape))
        graph = helper.make_graph(self.nodes, "ispa-ensemble", inputs, out_infos, self.initializers)
        m = helper.make_model(graph, opset_imports=self.opsets, producer_name="ispa-ensemble")
        onnx.checker.check_model(m)
        return m


def _channels(model: onnx.ModelProto, name: str) -> int:
    for vi in model.graph.input:
        if vi.name == name:
            c = int(vi.type.tensor_type.shape.dim[1].dim_value)
            if c <= 0:
                raise EnsembleError(f"input {name} has no fixed channel count")
            return c
    raise EnsembleError(f"no input {name}")


def combine(name: str, members: list[Member]) -> onnx.ModelProto:
    """The ensemble file for network ``name`` (see the module docstring)."""
    models = [m.model(name) for m in members]
    opsets = {(o.domain, o.version) for mdl in models for o in mdl.opset_import}
    if len({d for d, _ in opsets}) != len(opsets):
        raise EnsembleError(f"{name}: members use different opset versions {sorted(opsets)}")
    b = _Builder(list(models[0].opset_import))
    inputs = []
    for vi in models[0].graph.input:
        vi2 = copy.deepcopy(vi)
        if vi.name in SLICED.get(name, ()):
            dim = vi2.type.tensor_type.shape.dim[1]
            dim.dim_value = sum(_channels(mdl, vi.name) for mdl in models)
        inputs.append(vi2)
    member_outputs = []
    offsets = dict.fromkeys(SLICED.get(name, ()), 0)
    for i, (member, mdl) in enumerate(zip(members, models, strict=True)):
        feeds = {}
        for vi in mdl.graph.input:
            if vi.name in offsets:
                c = _channels(mdl, vi.name)
                lo = offsets[vi.name]
                (feeds[vi.name],) = b.node(
                    "Slice",
                    [
                        vi.name,
                        b.constant("starts", np.array([lo], np.int64)),
                        b.constant("ends", np.array([lo + c], np.int64)),
                        b.constant("axes", np.array([1], np.int64)),
                    ],
                )
                offsets[vi.name] = lo + c
            else:
                feeds[vi.name] = vi.name
        outs = b.add_member(mdl, f"m{i}", feeds)
        tilt = TILT_HEADS.get(name)
        if tilt in outs and member.manifest.tilt_sign < 0:
            (outs[tilt],) = b.node(
                "Slice",
                [
                    outs[tilt],
                    b.constant("starts", np.array([-1], np.int64)),
                    b.constant("ends", np.array([np.iinfo(np.int64).min], np.int64)),
                    b.constant("axes", np.array([1], np.int64)),
                    b.constant("steps", np.array([-1], np.int64)),
                ],
            )
        member_outputs.append(outs)
    outputs: dict[str, str] = {}
    for out in CONCATENATED.get(name, ()):
        (outputs[out],) = b.node("Concat", [o[out] for o in member_outputs], axis=1)
    for out in AVERAGED.get(name, ()):
        probs = [b.node("Softmax", [o[out]], axis=1)[0] for o in member_outputs]
        (total,) = b.node("Sum", probs)
        (mean,) = b.node("Mul", [total, b.constant("inv_m", np.array(1 / len(probs), np.float32))])
        (outputs[out],) = b.node("Log", [mean])
    if name == SCORER[0]:
        scores = [o[SCORER[1]] for o in member_outputs if SCORER[1] in o]
        if scores:
            (total,) = b.node("Sum", scores)
            inv = b.constant("inv_m", np.array(1 / len(scores), np.float32))
            (outputs[SCORER[1]],) = b.node("Mul", [total, inv])
    ranks = {o.name: len(o.type.tensor_type.shape.dim) for mdl in models for o in mdl.graph.output}
    return b.model(inputs, {k: (v, ranks[k]) for k, v in outputs.items()})


def _expected(
    name: str, members: list[Member], feeds: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """What the ensemble file must output: the members run one by one, combined in numpy."""
    import onnxruntime as ort

    results = []
    offsets = dict.fromkeys(SLICED.get(name, ()), 0)
    for member in members:
        mdl = member.model(name)
        sess = ort.InferenceSession(mdl.SerializeToString(), providers=["CPUExecutionProvider"])
        f = {}
        for vi in mdl.graph.input:
            x = feeds[vi.name]
            if vi.name in offsets:
                c = _channels(mdl, vi.name)
                x = x[:, offsets[vi.name] : offsets[vi.name] + c]
                offsets[vi.name] += c
            f[vi.name] = x
        outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, f), strict=True))
        tilt = TILT_HEADS.get(name)
        if tilt in outs and member.manifest.tilt_sign < 0:
            outs[tilt] = outs[tilt][:, ::-1]
        results.append(outs)
    expected = {}
    for out in CONCATENATED.get(name, ()):
        expected[out] = np.concatenate([r[out] for r in results], axis=1)
    for out in AVERAGED.get(name, ()):
        p = [np.exp(r[out] - r[out].max(1, keepdims=True)) for r in results]
        expected[out] = np.log(np.mean([q / q.sum(1, keepdims=True) for q in p], axis=0))
    scores = [r[SCORER[1]] for r in results if SCORER[1] in r]
    if name == SCORER[0] and scores:
        expected[SCORER[1]] = np.mean(scores, axis=0)
    return expected


def parity(name: str, path: Path, members: list[Member], batch: int = 2, seed: int = 0) -> float:
    """Max abs difference between the ensemble file and its members on random inputs."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    feeds = {}
    for i in sess.get_inputs():
        shape = [batch, *(int(d) for d in i.shape[1:])]
        feeds[i.name] = rng.standard_normal(shape).astype(np.float32)
    if "alpha_b" in feeds:
        feeds["alpha_b"] = (feeds["alpha_b"] > 0).astype(np.float32)
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds), strict=True))
    want = _expected(name, members, feeds)
    if set(got) != set(want):
        raise EnsembleError(f"{name}: outputs {sorted(got)} instead of {sorted(want)}")
    return max(float(np.max(np.abs(got[k] - want[k]))) for k in want)


def ensemble(roots: list[Path], out: Path) -> dict[str, Any]:
    """Write the ensemble of the model sets in ``roots`` to ``out``; returns its manifest."""
    if len(roots) < 2:
        raise EnsembleError("an ensemble needs at least two model sets")
    members = [Member.load(r) for r in roots]
    _check_compatible(members)
    names = list(NETWORK_NAMES)
    if all(m.entry("direct") is not None for m in members):
        names.append("direct")
    out.mkdir(parents=True, exist_ok=True)
    entries = {}
    for name in names:
        model = combine(name, members)
        path = out / f"{name}.onnx"
        onnx.save(model, str(path))
        diff = parity(name, path, members)
        if diff >= PARITY_TOLERANCE:
            raise RuntimeError(f"{name}: the ensemble differs from its members by {diff:.2e}")
        log.info("%s: %d nodes, parity max abs diff %.2e", name, len(model.graph.node), diff)
        entries[name] = {
            "file": path.name,
            "sha256": sha256(path),
            "inputs": {
                i.name: [
                    "batch",
                    *(d.dim_value or d.dim_param for d in i.type.tensor_type.shape.dim[1:]),
                ]
                for i in model.graph.input
            },
            "outputs": [o.name for o in model.graph.output],
            "parity_max_abs_diff": diff,
        }
    manifest = copy.deepcopy(members[0].manifest.raw)
    manifest["networks"] = {k: v for k, v in entries.items() if k != "direct"}
    manifest["baselines"] = {"direct": entries["direct"]} if "direct" in entries else {}
    manifest["viewpoint_convention"] = {
        "tilt": TILT_CONVENTION,
        "rotation": "R = Rz(tilt) Rx(elevation - 90) Rz(-azimuth), world to camera",
    }
    # Extras (the foreground network of part transfer) are not ensembled: the first
    # member's files come along as they are.
    for entry in (manifest.get("extras") or {}).values():
        shutil.copyfile(members[0].root / entry["file"], out / entry["file"])
    # The loop's served settings (LoopSettings) were measured for the members: kept when they
    # all agree, else dropped (the library's defaults) until make sweep measures the ensemble.
    loops = [m.manifest.raw.get("loop") for m in members]
    if any(loop != loops[0] for loop in loops):
        manifest.pop("loop", None)
    manifest["backbone"] = " | ".join(str(m.manifest.raw.get("backbone")) for m in members)
    manifest["training"] = {
        "trained": all(m.manifest.raw.get("training", {}).get("trained", False) for m in members),
        "ensemble": [m.manifest.raw.get("training", {}) for m in members],
    }
    manifest["ensemble"] = {
        "members": [
            {
                "source": str(m.root),
                "pose_sha256": (m.entry("pose") or {}).get("sha256"),
                "tilt_converted": m.manifest.tilt_sign < 0,
            }
            for m in members
        ],
        "combination": "mean probabilities of every classifier; mean logit of the scorer",
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if discard_stale(out, Manifest(manifest).network_digests):
        log.info("removed %s: fitted for the networks this export replaced (make reliability "
                 "fits one for these)", out / RELIABILITY_FILE)  # fmt: skip
    return manifest


def main(argv: list[str] | None = None) -> None:
    """CLI of ``ispa-ensemble``."""
    ap = argparse.ArgumentParser(prog="ispa-ensemble", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("members", type=Path, nargs="+", help="model set folders (two or more)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    ensemble(a.members, a.out)


if __name__ == "__main__":
    main()
