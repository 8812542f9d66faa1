"""Typed results of the ispa API.

Frames and units (the same as ``proto/ispa/pose/v1/pose.proto``):

* Object frame: +z up, the object's front faces −y (PASCAL3D+).
* Angles are degrees. Azimuth θ in (−180, 180], elevation φ in [−90, 90],
  tilt ψ in (−180, 180]. The camera sits at d·(cos φ sin θ, −cos φ cos θ, sin φ)
  looking at the origin; θ = 0, φ = 0 sees the object's front; tilt is the
  in-plane rotation of the camera about its optical axis.
* Distances are in units of the template's bounding-box diagonal.
* Image coordinates are pixels, x to the right, y down, origin at the top-left
  corner of the image.
"""

from __future__ import annotations

import enum
import io
from dataclasses import dataclass

import numpy as np

from ispa_client.angles import geodesic_error_deg


@dataclass(frozen=True)
class Viewpoint:
    """A camera viewpoint on the object.

    Examples
    --------
    >>> Viewpoint(azimuth=30.0, elevation=10.0, tilt=0.0)
    Viewpoint(azimuth=30.0, elevation=10.0, tilt=0.0, distance=0.0)
    """

    azimuth: float
    """θ in degrees, (−180, 180]; 0 looks at the front, 90 at the right side (+x)."""
    elevation: float
    """φ in degrees, [−90, 90]; positive is the camera above the object."""
    tilt: float
    """ψ in degrees, (−180, 180]; in-plane camera rotation about the optical axis."""
    distance: float = 0.0
    """Camera distance in bounding-box diagonals; 0 in requests = server default."""


@dataclass(frozen=True)
class ViewpointDelta:
    """A per-axis viewpoint difference in degrees, each in (−180, 180]."""

    azimuth: float
    elevation: float
    tilt: float


@dataclass(frozen=True)
class Timings:
    """Server-side wall-clock times of one request, milliseconds."""

    decode_ms: float
    features_ms: float
    coarse_ms: float
    render_ms: float
    inference_ms: float
    total_ms: float


@dataclass(frozen=True)
class StepTimings:
    """Server-side wall-clock times of one refinement iteration, milliseconds."""

    render_ms: float
    inference_ms: float
    total_ms: float


@dataclass(frozen=True)
class AlignmentStep:
    """One refinement iteration: render at ``rendered``, predict ``delta``."""

    index: int
    """0-based iteration index within its hypothesis."""
    rendered: Viewpoint
    """Viewpoint the template was rendered at: the previous estimate's azimuth, its
    elevation clipped to the trained range, tilt 0 (templates are rendered upright)."""
    delta: ViewpointDelta
    """The pose estimator's prediction, photo minus render, degrees (its tilt is the
    photo's tilt: the render has none)."""
    updated: Viewpoint
    """Viewpoint after the update, ``wrap(rendered + delta)``."""
    timings: StepTimings
    hypothesis: int = 0
    """0-based coarse hypothesis this step refines."""


@dataclass(frozen=True)
class HypothesisResult:
    """How one refined hypothesis ended (``AlignmentResult.hypotheses``)."""

    index: int
    """0-based hypothesis index, as in ``AlignmentStep.hypothesis``."""
    viewpoint: Viewpoint
    """Its final estimate."""
    score: float
    """Its alignment confidence in [0, 1]; the result is the hypothesis scored highest."""


@dataclass(frozen=True)
class AlignmentResult:
    """The outcome of one alignment."""

    viewpoint: Viewpoint
    """Final estimate."""
    trajectory: tuple[AlignmentStep, ...]
    """Iterations of the returned hypothesis, in order."""
    converged: bool
    """True when the last delta was below tau on every axis."""
    iterations: int
    coarse: Viewpoint
    """Where refinement started: the coarse classifier's estimate or the given start."""
    score: float
    """Alignment confidence in [0, 1]."""
    timings: Timings
    template_id: str = ""
    hypothesis: int = 0
    silhouette_png: bytes = b""
    """8-bit PNG mask of the template at ``viewpoint`` in the input image's pixel
    frame; empty unless requested with ``return_silhouette=True``."""
    guarded: bool = False
    """The consensus guard answered the direct classifier's estimate: ``viewpoint`` is then
    not the last step of ``trajectory``."""
    hypotheses: tuple[HypothesisResult, ...] = ()
    """How every hypothesis refined ended, in index order (one per start: the session's
    ``coarse_hypotheses``, twice as many with ``flip_hypotheses``); the runners-up are the
    alternatives the service weighed, e.g. a front/back turn."""
    reliability: float | None = None
    """The estimated probability in [0, 1] that ``viewpoint`` is right, i.e. within
    ``reliability_criterion_deg`` of the truth; calibrated across photos, unlike
    ``score``. None when the server's model set has no reliability model."""
    reliability_criterion_deg: float | None = None
    """What ``reliability`` counts as right, degrees (30 for the shipped models)."""

    def trusted(self, at_least: float) -> bool:
        """Whether ``reliability`` is known and at least ``at_least``: the answers a caller
        keeps when it would rather ask again (another photo, a person) than act on a wrong
        viewpoint."""
        return self.reliability is not None and self.reliability >= at_least

    def runner_up(self, apart_deg: float = 30.0) -> HypothesisResult | None:
        """The best-scored hypothesis that ended more than ``apart_deg`` (geodesic) from
        the answer: the alternative the service weighed, e.g. a front/back turn. None
        when every hypothesis ended near the answer (or there is one)."""
        others = [
            h
            for h in self.hypotheses
            if h.index != self.hypothesis
            and geodesic_error_deg(h.viewpoint, self.viewpoint) > apart_deg
        ]
        return max(others, key=lambda h: h.score) if others else None

    def silhouette(self) -> np.ndarray | None:
        """Decode ``silhouette_png``.

        Returns
        -------
        mask : (h, w) bool, or None when no silhouette was returned
        """
        if not self.silhouette_png:
            return None
        return decode_png_u8(self.silhouette_png) > 127


@dataclass(frozen=True)
class Template:
    """A 3D template model the server can align against."""

    id: str
    category: str
    part_names: tuple[str, ...]
    """``part_names[i - 1]`` is label value ``i`` in part label maps."""
    symmetry_order: int
    """Rotational symmetry about +z: 1 none, 2 = 180°, 4 = 90°, 0 = continuous."""
    licence: str
    description: str
    is_default: bool = False
    """True for the category's default template."""


@dataclass(frozen=True)
class SessionOptions:
    """Options in effect for a session."""

    image_size: int
    """Side of the square network input crop, pixels."""
    tau: tuple[float, float, float]
    """Default convergence tolerance (azimuth, elevation, tilt), degrees."""
    max_iterations: int
    coarse_hypotheses: int
    flip_hypotheses: bool = False
    """Each coarse hypothesis is also refined turned by 180° in azimuth."""
    consensus_guard_deg: float = 0.0
    """The consensus guard, degrees (0: off): where the coarse and the direct classifier
    agree within it and the refinement ends farther away, the answer is the direct
    classifier's estimate (``AlignmentResult.guarded``)."""
    max_jump_deg: float = 180.0
    """The largest azimuth turn of a refinement step after a hypothesis' first, degrees
    (180: off): a step that would turn farther ends the hypothesis where it stands."""
    mirror_average: bool = False
    """In every refinement step the pose network also compares the mirrored photo with the
    mirrored render and the two answers are averaged (~1.4× the latency)."""


@dataclass(frozen=True)
class RelativeViewpoint:
    """How a camera must move so that its view matches a reference image."""

    delta: ViewpointDelta
    """``reference - frame`` per axis, degrees, wrapped to (−180, 180]."""
    frame: Viewpoint
    """Viewpoint estimated for the current frame."""
    reference: Viewpoint
    """Viewpoint estimated for the reference image."""
    aligned: bool
    """True when ``|delta| < tau`` on every axis."""
    timings: Timings


@dataclass(frozen=True, eq=False)
class PartsResult:
    """Part labels transferred from the template to the image's pixels."""

    labels: np.ndarray
    """(h, w) uint8 label map in the input image's pixel frame: 0 background,
    ``i`` = ``part_names[i - 1]``."""
    part_names: tuple[str, ...]
    viewpoint: Viewpoint
    """Viewpoint the labels were transferred from."""
    timings: Timings
    label_png: bytes = b""
    """The label map as the server sent it (8-bit PNG), for saving unchanged."""


class ServingStatus(enum.IntEnum):
    """``grpc.health.v1`` serving status."""

    UNKNOWN = 0
    SERVING = 1
    NOT_SERVING = 2
    SERVICE_UNKNOWN = 3


def decode_png_u8(data: bytes) -> np.ndarray:
    """Decode an 8-bit single-channel PNG.

    Returns
    -------
    image : (h, w) uint8
    """
    from PIL import Image as PILImage

    with PILImage.open(io.BytesIO(data)) as im:
        # "P" keeps palette indices (label values); anything else becomes grey levels.
        plain = im if im.mode in ("L", "P") else im.convert("L")
        return np.asarray(plain, dtype=np.uint8).copy()
