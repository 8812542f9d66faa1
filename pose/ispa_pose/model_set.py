"""One owner for a model set: the manifest, its networks, and what follows from them.

Two facts of a model set must reach every place that serves or measures it, or the
numbers drift apart: the pose head's μ-law bins (an aligner built with the reference
defaults decodes a differently binned model wrongly) and the MSAA of the template
renders the networks were trained against (``template_multisample``).  A
:class:`ModelSet` hands out both: :meth:`ModelSet.aligner` and
:meth:`ModelSet.template_renderer`; nothing else passes them by hand.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ispa_pose.aligner import Aligner
from ispa_pose.geometry import MuLawBins
from ispa_pose.loop_settings import InvalidLoopSettings, LoopSettings
from ispa_pose.networks import Manifest, ModelSetError, NetworkSet, Runner
from ispa_pose.reliability import RELIABILITY_FILE, Reliability
from ispa_pose.rendering import TemplateRenderer

if TYPE_CHECKING:
    from ispa_pose.templates import Template


@dataclass
class ModelSet:
    """A loaded model folder.

    Attributes
    ----------
    networks : NetworkSet
        The four ONNX networks (sha256-checked against the manifest when loaded).
    """

    networks: NetworkSet
    reliability: Reliability | None = None
    """The folder's ``reliability.json`` (None: it has none); see ``ispa_pose.reliability``."""

    @classmethod
    def load(cls, root: str | Path, *, threads: int | None = None, verify: bool = True) -> ModelSet:
        """Load ``root`` (``manifest.json`` + ONNX files, and ``reliability.json`` when
        there); see :class:`NetworkSet`.  A malformed ``reliability.json``, or one fitted
        for other networks, raises ``ModelSetError`` as a bad network file does."""
        networks = NetworkSet(root, threads=threads, verify=verify)
        try:
            LoopSettings.from_manifest(networks.manifest.raw.get("loop"))
            reliability = Reliability.load(root)
            if reliability is not None:
                path = str(Path(root) / RELIABILITY_FILE)
                reliability.check(networks.manifest.network_digests, path)
        except (ValueError, InvalidLoopSettings) as exc:
            raise ModelSetError(str(exc)) from exc
        return cls(networks, reliability)

    @property
    def loop(self) -> LoopSettings:
        """The loop settings this model set serves by default: its manifest's ``loop``
        block (the point it was measured best at) over :class:`LoopSettings`' defaults."""
        return LoopSettings.from_manifest(self.manifest.raw.get("loop"))

    @property
    def manifest(self) -> Manifest:
        """The folder's manifest."""
        return self.networks.manifest

    @property
    def bins(self) -> tuple[MuLawBins, MuLawBins, MuLawBins]:
        """Azimuth, elevation and tilt bins of the pose head, as the manifest declares."""
        return self.manifest.pose_bins

    @property
    def template_multisample(self) -> int:
        """MSAA samples of the template renders (as in training)."""
        return self.manifest.template_multisample

    def aligner(self, runner: Runner | None = None) -> Aligner:
        """An aligner with the manifest's bins.

        Parameters
        ----------
        runner : Runner, optional
            What runs the networks (a batching or instrumented layer in front of
            :attr:`networks`); the networks themselves when None.
        """
        return Aligner(
            runner if runner is not None else self.networks,
            self.bins,
            tilt_sign=self.manifest.tilt_sign,
            direct="direct" in self.networks.names,
            input_size=self.manifest.input_size,
            reliability=self.reliability,
            foreground="foreground" in self.networks.names,
        )

    def template_renderer(
        self, template: Template, size: int, *, warmup: bool = True, multisample: int | None = None
    ) -> TemplateRenderer:
        """A renderer of ``template`` at ``size``², rendered as the networks saw it.

        ``multisample`` overrides the manifest's MSAA, for experiments only
        (``ispa-eval --template-multisample``); None = as trained.
        """
        samples = self.template_multisample if multisample is None else multisample
        return TemplateRenderer(template, size, warmup=warmup, multisample=samples)
