"""Active viewpoint localization, camera side (section 5 of the paper).

A camera looks at an object; a reference image shows *another* instance of the same
category from the viewpoint the camera should reach.  Every step the camera sends its
current frame, the service answers how the camera must move (Δazimuth, Δelevation,
Δtilt = reference − frame, both estimated against the category's template, so both in
the shared canonical frame), and the camera moves by the answer.  The episode ends when
every component of the answer is below τ (the camera is where it should be) or after
``max_steps`` answers.  Optionally the camera first *surveys* the object, taking frames
all around it before heading for the reference (``survey`` in :func:`run_episode`).

A :class:`Camera` takes the frames (a real one, or the lab's simulator,
``ispa_lab.localization.CameraSimulator``, which renders a mesh as a synthetic photo).
Who answers is a :class:`Localizer`: :class:`ServiceLocalizer` asks a running server
through this SDK (what ``ispa localize`` uses); the lab's ``CoreLocalizer`` runs the
server's aligner in-process (its measurements: no transport, same numbers).

Both estimate the reference's viewpoint once per episode and cache it (the reference
does not change), and compute the move exactly as ``EstimateRelativeViewpoint`` does
(:func:`ispa_client.angles.relative_delta`, azimuth modulo 360°/n for templates with
n-fold symmetry).  Every frame is aligned from scratch (coarse classifier first), like
the reference, so that the two are estimated alike; ``warm_start=True`` starts a frame's
alignment from where the camera should now be instead (not measured with the final
models; in a small trace on an earlier checkpoint a wrong prediction was refined
locally instead of being caught by the classifier).

The camera does not have to move by each answer as it is: a :class:`Controller` also
knows the camera's own motion and fuses the estimates of all frames so far.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ispa_client.angles import (
    Move,
    geodesic_error_deg,
    relative_delta,
    symmetric_error_deg,
    wrap_angle,
    wrap_period,
)
from ispa_client.types import Viewpoint

if TYPE_CHECKING:
    from ispa_client.client import Session as ClientSession

BoxTuple = tuple[float, float, float, float]
"""An object box (x0, y0, x1, y1) in a frame's pixels."""

ELEVATION_LIMITS = (-10.0, 65.0)
"""The simulated camera stays within these elevations, degrees: the templates are only
rendered there (``ispa_pose.aligner.RENDER_ELEVATION_RANGE``), so the service
cannot tell elevations outside, and without a limit an underestimated high elevation
sends the camera ever higher."""
DEFAULT_TAU = 5.0
"""Stop tolerance on every axis, degrees (chosen by measurement, docs/applications.md)."""
DEFAULT_STEPS = 8
"""Most moves per episode (after the survey)."""
DEFAULT_SURVEY = 12
"""Frames the simulated camera takes around the object, 30° apart, before heading for the
reference (:func:`run_episode`; chosen by measurement, docs/applications.md)."""


def survey_frames(text: str) -> int:
    """``--survey``'s argparse type (the CLI's and the lab's): 0 (no survey) or at least 2
    frames (a circle needs two)."""
    import argparse

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError("expected a whole number") from None
    if not (n == 0 or n >= 2):
        raise argparse.ArgumentTypeError("expected 0 (no survey) or at least 2 frames")
    return n


INLIER_DEG = 25.0
"""Two azimuth estimates within this many degrees agree (:func:`fuse_estimates`)."""


class Camera(Protocol):
    """Takes the frames of an episode (a real camera, or the lab's simulator)."""

    def frame(self, camera: Viewpoint) -> tuple[np.ndarray, BoxTuple]:
        """The frame taken from viewpoint ``camera`` and the object's box in it.

        A real camera ignores ``camera`` (it is wherever it has moved to); a simulated
        one renders from there.
        """
        ...


@dataclass(frozen=True)
class Answer:
    """What the service said about one frame.

    Attributes
    ----------
    move : (3,) float
        (Δθ, Δφ, Δψ) degrees: reference − frame.
    frame : Viewpoint
        Estimated viewpoint of the frame.
    reference : Viewpoint
        Estimated viewpoint of the reference (cached for the episode).
    """

    move: Move
    frame: Viewpoint
    reference: Viewpoint


class Localizer(Protocol):
    """Answers "how must the camera move?" for one frame of an episode."""

    def __call__(self, frame: np.ndarray, box: BoxTuple, predicted: Viewpoint | None) -> Answer:
        """``predicted`` is where the camera should be after the last move (None at first)."""
        ...


class ServiceLocalizer:
    """A running server, through the SDK, in one session.

    The first frame goes through ``EstimateRelativeViewpoint`` (which aligns both images
    and returns the reference's viewpoint, cached from then on); later frames are aligned
    with ``Align`` (warm-started) and compared with the cached reference, so the reference
    is not re-aligned every step. ``cache_reference=False`` sends every frame through
    ``EstimateRelativeViewpoint`` instead (stateless, twice the work).

    Parameters
    ----------
    session : ispa_client.Session
        An open session on the category's template.
    reference : bytes or (H, W, 3) uint8
        The reference image (encoded file bytes or RGB pixels).
    reference_box : (x0, y0, x1, y1) or None
    symmetry : int
        The template's symmetry order (``Template.symmetry_order``).
    """

    def __init__(
        self,
        session: ClientSession,
        reference: bytes | np.ndarray,
        reference_box: tuple[float, float, float, float] | None,
        symmetry: int,
        *,
        cache_reference: bool = True,
        warm_start: bool = False,
    ) -> None:
        self.session = session
        self.reference_image = reference
        self.reference_box = reference_box
        self.symmetry = symmetry
        self.cache_reference = cache_reference
        self.warm_start = warm_start
        self.reference: Viewpoint | None = None
        self.calls = 0

    def __call__(self, frame: np.ndarray, box: BoxTuple, predicted: Viewpoint | None) -> Answer:
        """Ask the server about one frame."""
        fbox = (float(box[0]), float(box[1]), float(box[2]), float(box[3]))
        self.calls += 1
        if self.reference is None or not self.cache_reference:
            rel = self.session.relative_viewpoint(
                frame, self.reference_image, frame_box=fbox, reference_box=self.reference_box
            )
            self.reference = _from_client(rel.reference)
            d = rel.delta
            return Answer((d.azimuth, d.elevation, d.tilt), _from_client(rel.frame), self.reference)
        start = None
        if self.warm_start and predicted is not None:
            start = Viewpoint(predicted.azimuth, predicted.elevation, predicted.tilt)
        est = _from_client(self.session.align(frame, fbox, start=start).viewpoint)
        return Answer(relative_delta(est, self.reference, self.symmetry), est, self.reference)


def _from_client(v: Viewpoint) -> Viewpoint:
    return Viewpoint(v.azimuth, v.elevation, v.tilt, v.distance)


def move_camera(camera: Viewpoint, move: Move) -> Viewpoint:
    """The camera after moving by (Δθ, Δφ, Δψ): angles wrapped, elevation limited."""
    lo, hi = ELEVATION_LIMITS
    return Viewpoint(
        float(wrap_angle(camera.azimuth + move[0])),
        float(np.clip(camera.elevation + move[1], lo, hi)),
        float(wrap_angle(camera.tilt + move[2])),
        camera.distance,
    )


@dataclass(frozen=True)
class Step:
    """One step of an episode: the frame the camera took and what it did next.

    Attributes
    ----------
    camera : Viewpoint
        True viewpoint of the camera when it took the frame.
    answer : Answer
    move : (3,) float
        The move the controller chose (= ``answer.move`` unless it overruled the frame's
        estimate).
    error_deg : float
        Geodesic error between ``camera`` and the reference's true viewpoint.
    moved : bool
        False on the last step of a converged episode (the camera stayed).
    surveying : bool
        True for the survey's frames but its last (``move`` is the circle's, not the
        controller's).
    """

    camera: Viewpoint
    answer: Answer
    move: Move
    error_deg: float
    moved: bool
    surveying: bool = False


@dataclass
class Episode:
    """One localization episode.

    Attributes
    ----------
    reference : Viewpoint
        True viewpoint of the reference image (of another instance), or the service's
        estimate of it when the truth is unknown.
    start, final : Viewpoint
        True camera viewpoints at the start and at the end.
    steps : list of Step
        One per answer; ``len(steps)`` is the episode's step count.
    converged : bool
        True when the last answer was within τ on every axis.
    error_deg : float
        Geodesic error between ``final`` and ``reference``.
    symmetric_error_deg : float
        The same, modulo the template's symmetry about +z.
    frames : list of (H, W, 3) uint8
        The camera's frames, one per step plus the final view (when kept).
    """

    reference: Viewpoint
    start: Viewpoint
    final: Viewpoint
    steps: list[Step]
    converged: bool
    error_deg: float
    symmetric_error_deg: float
    frames: list[np.ndarray] = field(default_factory=list)


def fuse_estimates(
    starts: Sequence[Move], period: float = 360.0, inlier_deg: float = INLIER_DEG
) -> tuple[Move, np.ndarray]:
    """Robust consensus of several estimates of one viewpoint.

    The estimate whose azimuth has the most others within ``inlier_deg`` (ties: the
    latest) and those others are the inliers; the result is their mean azimuth (modulo
    ``period``) and their median elevation and tilt.

    Parameters
    ----------
    starts : (n, 3) float
        (θ, φ, ψ) estimates, degrees, oldest first.
    period : float
        Azimuth period, 360°/n for a template with n-fold symmetry.

    Returns
    -------
    fused : (3,) float
    inliers : (n,) bool
    """
    a = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
    d = wrap_period(a[:, 0][None, :] - a[:, 0][:, None], period)  # d[i, j] = a_j − a_i
    support = (np.abs(d) < inlier_deg).sum(axis=1)
    best = int(len(a) - 1 - np.argmax(support[::-1]))  # most support, latest on ties
    inl = np.abs(d[best]) < inlier_deg
    az = float(wrap_angle(a[best, 0] + d[best, inl].mean()))
    return (az, float(np.median(a[inl, 1])), float(np.median(a[inl, 2]))), inl


CONTROLLERS = ("latest", "gated", "fused")


@dataclass
class Controller:
    """Turns the service's per-frame answers into camera moves.

    The camera knows how it has moved since the episode began (its odometry), so every
    frame's estimate is also an estimate of where the camera started.  Modes:

    ``latest``
        Move by the latest answer as it is (exactly what ``EstimateRelativeViewpoint``
        says; no memory).
    ``gated``
        As ``latest``, unless the latest estimate disagrees in azimuth with a consensus
        of the earlier ones (moved by the odometry; see :func:`fuse_estimates`): then
        the consensus stands in for it.  Rejects the occasional front/back flip of a
        single image while keeping, near the goal, the frame-vs-reference comparison
        whose shared biases cancel.
    ``fused`` (the default: it measured best, ``docs/applications.md``)
        Always the consensus of every frame (averages noise too, but mixes in frames
        seen far from the reference's viewpoint).

    Parameters
    ----------
    mode : str
        One of :data:`CONTROLLERS`.
    symmetry : int
        Template symmetry order (azimuths compared modulo 360°/n).
    """

    mode: str = "fused"
    symmetry: int = 1
    starts: list[Move] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.mode not in CONTROLLERS:
            raise ValueError(f"mode must be one of {CONTROLLERS}, got {self.mode!r}")

    def move(self, answer: Answer, odometry: Move) -> Move:
        """The move to make after ``answer``, the camera having moved ``odometry`` so far."""
        f = answer.frame
        self.starts.append(
            (
                float(wrap_angle(f.azimuth - odometry[0])),
                f.elevation - odometry[1],
                float(wrap_angle(f.tilt - odometry[2])),
            )
        )
        if self.mode == "latest" or len(self.starts) == 1:
            return answer.move
        period = 360.0 / self.symmetry if self.symmetry > 1 else 360.0
        fused, inliers = fuse_estimates(self.starts, period)
        if self.mode == "gated" and inliers[-1]:
            return answer.move
        here = Viewpoint(
            float(wrap_angle(fused[0] + odometry[0])),
            fused[1] + odometry[1],
            float(wrap_angle(fused[2] + odometry[2])),
        )
        return relative_delta(here, answer.reference, self.symmetry)


def run_episode(
    camera: Camera,
    localizer: Localizer,
    start: Viewpoint,
    reference: Viewpoint | None,
    *,
    tau: float | Move = DEFAULT_TAU,
    max_steps: int = DEFAULT_STEPS,
    symmetry: int = 1,
    controller: str = "fused",
    survey: int = 0,
    keep_frames: bool = False,
) -> Episode:
    """Move the camera by the controller's moves until within ``tau`` or ``max_steps``.

    Parameters
    ----------
    camera : Camera
    localizer : Localizer
    start : Viewpoint
        The camera's true starting viewpoint.
    reference : Viewpoint or None
        The reference image's true viewpoint (only used to score the episode); None
        when it is unknown: the episode is then scored against the service's estimate
        of it (the distance still left to go by the service's account).
    tau : float or (3,) float
        Stop when |move| < tau degrees on every axis (one value, or one per axis).
    max_steps : int
        At most this many answers (and moves) after the survey: an episode takes at most
        ``max_steps + survey − 1`` answers (``max_steps`` without a survey).
    symmetry : int
        Template symmetry order (for the controller and
        :attr:`Episode.symmetric_error_deg`).
    controller : str
        :class:`Controller` mode.
    survey : int
        Before heading for the reference, circle the object: take ``survey`` frames
        ``360°/survey`` apart in azimuth (at the starting elevation), so that the
        controller's consensus of where the camera started rests on views from all
        sides, not on the first one or two (0 = no survey).  The survey's frames are
        steps like any other (they count towards the step count), its moves are the
        circle's (:attr:`Step.surveying`); the last survey frame's move is the
        controller's.  Survey frames are never warm-started from the previous frame's
        estimate: each is estimated from scratch, so that one confused frame cannot carry
        its confusion around the circle.
    keep_frames : bool
        Keep every frame (and the final view) for a strip picture.
    """
    if survey < 0 or survey == 1:
        raise ValueError(f"survey must be 0 or at least 2 frames, got {survey}")
    if survey and max_steps < 1:
        raise ValueError("a survey needs max_steps >= 1 (the move after it)")
    taus = (tau, tau, tau) if isinstance(tau, int | float) else tuple(tau)
    ctl = Controller(controller, symmetry)
    pos = start
    predicted: Viewpoint | None = None
    steps: list[Step] = []
    frames: list[np.ndarray] = []
    converged = False
    for index in range(max_steps + max(survey - 1, 0)):
        rgb, box = camera.frame(pos)
        if keep_frames:
            frames.append(rgb)
        surveying = index < survey - 1
        ans = localizer(rgb, box, None if index < survey else predicted)
        odometry = (
            float(wrap_angle(pos.azimuth - start.azimuth)),
            pos.elevation - start.elevation,
            float(wrap_angle(pos.tilt - start.tilt)),
        )
        move = ctl.move(ans, odometry)
        if surveying:
            move = (360.0 / survey, 0.0, 0.0)
        goal = reference or ans.reference
        err = geodesic_error_deg(pos, goal)
        if not surveying and all(abs(d) < t for d, t in zip(move, taus, strict=True)):
            steps.append(Step(pos, ans, move, err, moved=False))
            converged = True
            break
        steps.append(Step(pos, ans, move, err, moved=True, surveying=surveying))
        new = move_camera(pos, move)
        # Where the camera should now be by its own account (used to warm-start).
        predicted = move_camera(ans.frame, _displacement(pos, new))
        pos = new
    if keep_frames and (not steps or steps[-1].moved):
        frames.append(camera.frame(pos)[0])
    goal = reference or (steps[-1].answer.reference if steps else start)
    return Episode(
        reference=goal,
        start=start,
        final=pos,
        steps=steps,
        converged=converged,
        error_deg=geodesic_error_deg(pos, goal),
        symmetric_error_deg=symmetric_error_deg(pos, goal, symmetry),
        frames=frames,
    )


def _displacement(a: Viewpoint, b: Viewpoint) -> Move:
    return (
        float(wrap_angle(b.azimuth - a.azimuth)),
        b.elevation - a.elevation,
        float(wrap_angle(b.tilt - a.tilt)),
    )
