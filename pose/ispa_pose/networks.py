"""The exported networks, run with onnxruntime (never torch).

A model set is a folder with ``manifest.json`` and four ONNX files (shapes of the shipped
160² networks; a set made for another ``input_size`` S has S² images, (S/16)² maps and an
(S/4)² disparity):

==================  =========================================  ==========================
name                inputs (batch axis 0)                      outputs
==================  =========================================  ==========================
``correspondence``  ``image`` (N, 3, 160, 160)                 ``descriptors`` (N, 64, 10, 10),
                                                               ``features`` (N, C, 10, 10)
``coarse``          ``features``                               ``azimuth`` (N, 16), ``elevation`` (N, 7)
``disparity``       ``disparity`` (N, 2, 40, 40)               ``disparity_features`` (N, 32, 10, 10)
``pose``            ``desc_a``, ``desc_b``, ``alpha_b``         ``d_azimuth``, ``d_elevation``,
                    (N, 1, 10, 10), ``disparity_features``     ``d_tilt``, ``azimuth`` (logits)
==================  =========================================  ==========================

:meth:`NetworkSet.load` refuses a set whose files do not match the manifest's sha256.
Everything that runs networks goes through the :class:`Runner` protocol so that the
server can put a batching layer in front of a :class:`NetworkSet`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ispa_pose.geometry import AZIMUTH_BINS, ELEVATION_BINS, TILT_BINS, MuLawBins
from ispa_pose.preprocess import INPUT_SIZE
from ispa_pose.rendering import PYRENDER_MULTISAMPLE

NETWORK_NAMES = ("correspondence", "coarse", "disparity", "pose")


class ModelSetError(RuntimeError):
    """The model folder is missing files or its files do not match the manifest."""


class Runner(Protocol):
    """Anything that runs a named network on a batch of feeds."""

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run network ``name``; every feed and output has the batch on axis 0."""
        ...


TILT_CONVENTION = "pascal3d"
"""What ``manifest.json``'s ``viewpoint_convention.tilt`` says for networks trained with
PASCAL3D+'s tilt sign (a positive tilt turns the object counter-clockwise on screen)."""


@dataclass(frozen=True)
class Manifest:
    """The parts of ``manifest.json`` the serving code relies on."""

    raw: dict[str, Any]

    @property
    def input_size(self) -> int:
        """Side of the network input in pixels (160, the shipped networks', when absent)."""
        return int(self.raw.get("input_size", INPUT_SIZE))

    @property
    def template_ids(self) -> list[str]:
        """Templates the networks were trained with."""
        return list(self.raw["template_ids"])

    @property
    def template_multisample(self) -> int:
        """MSAA samples of the template renders the networks were trained against.

        Templates must be served rendered the same way.  Model sets exported before
        the field was recorded were trained on pyrender's fixed 4× MSAA.
        """
        return int(self.raw.get("template_render", {}).get("multisample", PYRENDER_MULTISAMPLE))

    @property
    def tilt_sign(self) -> float:
        """+1 for networks trained with PASCAL3D+'s tilt sign (``R = Rz(ψ)···``), −1 for
        model sets exported before the switch (``viewpoint_convention`` absent), whose
        CNN_R answers tilts with the opposite sign; the aligner corrects them."""
        conv = self.raw.get("viewpoint_convention") or {}
        return 1.0 if conv.get("tilt") == TILT_CONVENTION else -1.0

    @property
    def network_digests(self) -> dict[str, str]:
        """sha256 of every network the manifest lists, baselines included, by name."""
        entries = {**self.raw.get("networks", {}), **(self.raw.get("baselines") or {})}
        return {name: str(e["sha256"]) for name, e in sorted(entries.items())}

    @property
    def bins(self) -> dict[str, dict[str, Any]]:
        """μ-law bin settings per head: {"azimuth": {"n", "mu", "range_deg"}, ...}."""
        return dict(self.raw["bins"])

    @property
    def pose_bins(self) -> tuple[MuLawBins, MuLawBins, MuLawBins]:
        """The pose head's μ-law bins as declared (the reference defaults where absent)."""
        spec = self.raw.get("bins") or {}

        def one(key: str, default: MuLawBins) -> MuLawBins:
            b = spec.get(key)
            if not b:
                return default
            return MuLawBins(
                n=int(b["n"]),
                mu=float(b["mu"]),
                range_deg=float(b["range_deg"]),
                circular=default.circular,
            )

        return (
            one("azimuth", AZIMUTH_BINS),
            one("elevation", ELEVATION_BINS),
            one("tilt", TILT_BINS),
        )


def sha256(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class NetworkSet:
    """The four ONNX networks of a model folder, in onnxruntime sessions.

    The manifest's ``baselines`` (the direct classifier, ``direct``) are loaded too when
    it names them: the aligner can start from the direct classifier's estimate
    (:attr:`~ispa_pose.aligner.AlignOptions.direct_start`); so are its ``extras`` (the
    foreground network of part transfer, ``foreground``), which the reliability model's
    digests do not cover.

    Parameters
    ----------
    root : Path
        Folder with ``manifest.json`` and the ONNX files it names.
    threads : int, optional
        Intra-op threads per session (onnxruntime's default when None).
    verify : bool
        Check every file's sha256 against the manifest.
    """

    def __init__(
        self, root: str | Path, *, threads: int | None = None, verify: bool = True
    ) -> None:
        import onnxruntime as ort

        self.root = Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.exists():
            raise ModelSetError(f"no manifest.json in {self.root}")
        try:
            self.manifest = Manifest(json.loads(mpath.read_text()))
            files = dict(self.manifest.raw["networks"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelSetError(f"malformed manifest.json in {self.root}: {exc}") from exc
        missing = [n for n in NETWORK_NAMES if n not in files]
        if missing:
            raise ModelSetError(f"manifest lacks networks {missing}")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
        self._sessions: dict[str, Any] = {}
        baselines = dict(self.manifest.raw.get("baselines") or {})
        # Extras serve other uses than the viewpoint (the foreground network of part
        # transfer); like baselines they are checked and loaded when named.
        extras = dict(self.manifest.raw.get("extras") or {})
        optional = {**baselines, **extras}
        for name in (*NETWORK_NAMES, *sorted(optional)):
            entry = files[name] if name in files else optional[name]
            path = self.root / entry["file"]
            if not path.exists():
                raise ModelSetError(f"missing model file {path}")
            if verify and sha256(path) != entry["sha256"]:
                raise ModelSetError(f"{path.name} does not match the manifest's sha256")
            self._sessions[name] = ort.InferenceSession(
                str(path), opts, providers=["CPUExecutionProvider"]
            )

    @property
    def names(self) -> frozenset[str]:
        """Every network loaded: the four the loop runs and the manifest's baselines."""
        return frozenset(self._sessions)

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run one network; returns outputs by name."""
        sess = self._sessions[name]
        outs = sess.run(None, {k: np.ascontiguousarray(v, np.float32) for k, v in feeds.items()})
        return {o.name: v for o, v in zip(sess.get_outputs(), outs, strict=True)}
