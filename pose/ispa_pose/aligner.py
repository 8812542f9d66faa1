"""The refinement loop (pure core: numpy + the network runner + a renderer, no grpc).

One alignment of a photo I_a against a session's template, with the paper's networks
(each run through the model set's ONNX file named in brackets):

1. crop I_a to its box and compute F_a once (the Siamese correspondence network,
   ``correspondence``);
2. start from the caller's viewpoint, or from the top-k hypotheses of CNN_G
   (``coarse``) and, with ``direct_start``, also from the direct classifier's estimate
   (``direct``, the RenderForCNN-style baseline on the same trunk features);
3. per iteration (:meth:`Aligner.step`): render the template at the current (θ, φ)
   with tilt 0 — exactly as in training, where template views were never tilted — and
   the elevation clipped to the trained range (the only place it is clipped); crop it
   to its own box, compute F_b, the exact disparity map and CNN_D (``disparity``); then
   CNN_R (``pose``) predicts Δ = v_a − v_rendered: Δθ, Δφ and Δψ, which is the photo's
   tilt since the render has none; the estimate becomes v_rendered + Δ;
4. stop when the estimate moved less than τ on every axis in one iteration, or after
   n iterations;
5. with several hypotheses (the top-k of CNN_G, the direct estimate, and with
   ``flip`` each one's 180° turn too), keep the one whose last render CNN_R scores as most likely aligned with
   the photo: its trained aligned/not-aligned output where the model set has one
   (``aligned``), else the probability mass of Δθ within ±5°;
6. with ``mirror``, run 1–5 also on the horizontally mirrored photo, mirror its result
   back ((θ, φ, ψ) → (−θ, φ, −ψ): the templates are symmetric about their left-right
   plane) and keep the more confident of the two;
7. with ``guard_deg``, answer the direct classifier's estimate instead where it and
   CNN_G's most likely view agree within ``guard_deg`` and the loop ended farther than
   that from it: CNN_R walked away from two estimators that agree (on shapes unlike the
   template it walks away even from the true view; docs/experiments/sessions.md, session 9).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ispa_pose.geometry import (
    AZIMUTH_BINS,
    COARSE_BINS,
    DEFAULT_DISTANCE,
    ELEVATION_BINS,
    TILT_BINS,
    MuLawBins,
    Viewpoint,
    geodesic_error_deg,
    wrap_angle,
)
from ispa_pose.limits import MAX_HYPOTHESES, MAX_ITERATIONS_RANGE
from ispa_pose.loop_settings import LoopSettings
from ispa_pose.networks import Runner
from ispa_pose.preprocess import (
    INPUT_SIZE,
    Box,
    mask_box,
    prepare_photo,
    prepare_render,
    square_crop_matrix,
)
from ispa_pose.reliability import Reliability
from ispa_pose.rendering import RenderResult, TemplateRenderer, render_or_fail
from ispa_pose.silhouette import photo_silhouette

COARSE_AZIMUTH_BINS = COARSE_BINS.azimuth_bins
RENDER_ELEVATION_RANGE = (-10.0, 65.0)
"""Elevations the template was rendered at in training; renders are clipped to it."""
ALIGNED_WINDOW_DEG = 5.0
OUTLINE_MAX_RENDER = 1024
"""Largest render the silhouette of a large photo is drawn from, pixels per side."""


def decode_direct(azimuth: np.ndarray, elevation: np.ndarray, tilt: np.ndarray) -> Viewpoint:
    """The direct classifier's (1, n) logits of 1° classes → a viewpoint.

    Each angle is the probability-weighted centre of the five classes around the most
    likely one (wrapping around for azimuth): sub-degree, and not pulled between two
    distant modes as a full expectation would be.
    """

    def centre(logits: np.ndarray, lo: float, circular: bool) -> float:
        p = softmax(np.asarray(logits, np.float64)[0])
        i = int(np.argmax(p))
        n = len(p)
        idx = np.arange(i - 2, i + 3)
        valid = idx if circular else idx[(idx >= 0) & (idx < n)]
        w = p[valid % n]
        return lo + float((w * (valid + 0.5)).sum() / w.sum())

    return Viewpoint(
        centre(azimuth, -180.0, True), centre(elevation, -10.0, False), centre(tilt, -30.0, False)
    ).wrapped()


class AlignmentCancelled(Exception):
    """The caller went away; the loop stopped before finishing."""


class InvalidInput(ValueError):
    """The photo, box or options cannot be aligned (empty image, box outside it, ...)."""


def softmax(x: np.ndarray) -> np.ndarray:
    """Softmax over the last axis."""
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


_LOOP = LoopSettings()
"""The library's loop defaults (a model set's own are :attr:`ModelSet.loop`)."""


@dataclass(frozen=True)
class AlignOptions:
    """How to run one alignment.

    Attributes
    ----------
    tau : (3,) float
        Stop when |Δθ|, |Δφ| and |Δψ| (degrees) are all below these.
    max_iterations : int
        At most this many render-and-compare iterations per hypothesis.
    start : Viewpoint, optional
        Start here instead of from the coarse classifier.
    hypotheses : int
        Refine from the top-k coarse azimuths and keep the best.
    mirror : bool
        Also align the horizontally mirrored photo and keep the more confident result
        (twice the work; a front/back or left/right confusion of the photo is often not
        made on its mirror image).
    flip : bool
        Also refine every starting viewpoint turned by 180° in azimuth (numbered after
        the others) and keep the best scored: front/back confusions of CNN_G are the
        commonest gross error (twice the work).
    reflect : bool
        Also refine every starting viewpoint reflected about the object's left-right
        axis, θ → 180° − θ (numbered after the others, and after their ``flip`` turns):
        the view from the same side with front and back swapped, the chairs' commonest
        wrong end on shapes the networks never saw (twice the work).
    direct_start : bool
        Also refine from the direct classifier's estimate (1° classes of azimuth,
        elevation and tilt; numbered after CNN_G's hypotheses), where the model set has
        that network; ignored with ``start``.
    max_azimuth_step : float
        A trust region: the largest azimuth change one iteration may make (degrees);
        CNN_R's Δθ is clipped to ±this. 180 leaves it unclipped.
    guard_deg : float
        The consensus guard (step 7 of the module docstring), in degrees; 0 turns it
        off. Needs a model set with the direct classifier (ignored without one) and is
        ignored with ``start``.
    max_jump_deg : float
        After a hypothesis' first iteration, an iteration that would turn the azimuth by
        more than this ends the hypothesis where it stands (the step is dropped: not in
        the trajectory, not streamed). CNN_R on unseen shapes often swings by ~90° from
        one iteration to the next; 180 leaves every step in.
    mirror_average : bool
        In every iteration CNN_R also compares the mirrored photo with the mirrored
        render (the render flipped: the template at −θ, the templates being symmetric
        about their left-right plane, so no second render) and the two Δ distributions
        are averaged, the mirrored one turned back (Δθ, Δψ negated): a left/right
        self-ensemble of CNN_R in one batch of two.
    mirror_coarse : bool
        CNN_G also classifies the mirrored photo, and its azimuth and elevation
        probabilities are averaged with the photo's, the mirrored azimuths turned back
        (θ → −θ): a left/right self-ensemble of the starts (one more trunk run);
        ignored with ``start``.
    """

    tau: tuple[float, float, float] = _LOOP.tau_deg
    max_iterations: int = _LOOP.max_iterations
    start: Viewpoint | None = None
    hypotheses: int = _LOOP.hypotheses
    mirror: bool = False
    flip: bool = _LOOP.flip
    reflect: bool = False
    direct_start: bool = False
    max_azimuth_step: float = 180.0
    guard_deg: float = _LOOP.guard_deg
    max_jump_deg: float = _LOOP.max_jump_deg
    mirror_average: bool = _LOOP.mirror_average
    mirror_coarse: bool = False

    @classmethod
    def from_loop(cls, loop: LoopSettings, **call: Any) -> AlignOptions:
        """One call's options: ``loop``'s settings plus what only the call knows
        (``start``, ``mirror`` and the lab's experiment switches)."""
        return cls(
            tau=loop.tau_deg,
            max_iterations=loop.max_iterations,
            hypotheses=loop.hypotheses,
            flip=loop.flip,
            guard_deg=loop.guard_deg,
            max_jump_deg=loop.max_jump_deg,
            mirror_average=loop.mirror_average,
            **call,
        )

    @property
    def loop(self) -> LoopSettings:
        """The loop settings these options run with."""
        return LoopSettings(
            max_iterations=self.max_iterations,
            tau_deg=tuple(float(t) for t in self.tau),  # type: ignore[arg-type]
            hypotheses=self.hypotheses,
            flip=self.flip,
            guard_deg=float(self.guard_deg),
            max_jump_deg=float(self.max_jump_deg),
            mirror_average=self.mirror_average,
        )

    def validate(self) -> None:
        """Raise :class:`InvalidInput` on out-of-range options."""
        if len(self.tau) != 3 or not all(np.isfinite(t) and t >= 0 for t in self.tau):
            raise InvalidInput("tau must be three finite non-negative angles in degrees")
        lo, hi = MAX_ITERATIONS_RANGE
        if not lo <= self.max_iterations <= hi:
            raise InvalidInput(f"max_iterations must be in {lo}..{hi}")
        if not 1 <= self.hypotheses <= MAX_HYPOTHESES:
            raise InvalidInput(f"hypotheses must be in 1..{MAX_HYPOTHESES}")
        if not (np.isfinite(self.max_azimuth_step) and 0 < self.max_azimuth_step <= 180):
            raise InvalidInput("max_azimuth_step must be in (0, 180] degrees")
        if not (np.isfinite(self.guard_deg) and 0 <= self.guard_deg <= 180):
            raise InvalidInput("guard_deg must be in [0, 180] degrees")
        if not (np.isfinite(self.max_jump_deg) and 0 < self.max_jump_deg <= 180):
            raise InvalidInput("max_jump_deg must be in (0, 180] degrees")
        if self.start is not None and not all(np.isfinite(self.start.angles())):
            raise InvalidInput("start viewpoint must be finite")


@dataclass(frozen=True)
class StepTimings:
    """Milliseconds spent in one iteration."""

    render_ms: float
    features_ms: float
    inference_ms: float


@dataclass(frozen=True)
class AlignStep:
    """One iteration of the loop.

    Attributes
    ----------
    index : int
        0-based iteration within its hypothesis.
    hypothesis : int
        Which starting hypothesis (0 = the most likely coarse azimuth).
    rendered : Viewpoint
        The viewpoint the template was actually rendered at: the estimate's azimuth, its
        elevation clipped to :data:`RENDER_ELEVATION_RANGE`, tilt 0, the template distance.
    delta : (3,) float
        CNN_R's Δ = v_a − v_rendered (Δθ, Δφ, Δψ) in degrees, Δθ clipped to the
        options' ``max_azimuth_step``; Δψ is the photo's tilt, the render having none.
    updated : Viewpoint
        The estimate after this iteration: ``wrap(rendered + delta)`` at the estimate's
        distance.
    confidence : float
        CNN_R's confidence that the render is aligned with the photo (its ``aligned``
        output where the model set has one, else the Δθ mass within ±5°).
    timings : StepTimings
    """

    index: int
    hypothesis: int
    rendered: Viewpoint
    delta: tuple[float, float, float]
    updated: Viewpoint
    confidence: float
    timings: StepTimings

    def moved(self, estimate: Viewpoint) -> tuple[float, float, float]:
        """How far this step moved ``estimate`` (the viewpoint it started from), per axis."""
        u = self.updated
        return (
            float(wrap_angle(u.azimuth - estimate.azimuth)),
            u.elevation - estimate.elevation,
            float(wrap_angle(u.tilt - estimate.tilt)),
        )


@dataclass(frozen=True)
class Hypothesis:
    """One refined starting viewpoint: where it started, its steps, how it ended."""

    index: int
    start: Viewpoint
    steps: tuple[AlignStep, ...]
    converged: bool

    @property
    def viewpoint(self) -> Viewpoint:
        """The final estimate."""
        return self.steps[-1].updated

    @property
    def score(self) -> float:
        """CNN_R's confidence at the last render (hypotheses are ranked by it)."""
        return self.steps[-1].confidence


@dataclass(frozen=True)
class Timings:
    """Milliseconds per stage of one alignment (decode is filled in by the caller)."""

    decode_ms: float = 0.0
    features_ms: float = 0.0
    coarse_ms: float = 0.0
    render_ms: float = 0.0
    inference_ms: float = 0.0
    total_ms: float = 0.0

    def merged(self, *others: Timings, total_ms: float | None = None) -> Timings:
        """Stage-by-stage sums of these timings and ``others`` (the parts of one request).

        ``total_ms`` replaces the summed total when given: the parts of a request may
        overlap or leave gaps, so its wall-clock total is measured, not added up.
        """
        parts = (self, *others)
        return Timings(
            decode_ms=sum(t.decode_ms for t in parts),
            features_ms=sum(t.features_ms for t in parts),
            coarse_ms=sum(t.coarse_ms for t in parts),
            render_ms=sum(t.render_ms for t in parts),
            inference_ms=sum(t.inference_ms for t in parts),
            total_ms=sum(t.total_ms for t in parts) if total_ms is None else total_ms,
        )


@dataclass(frozen=True)
class AlignResult:
    """Outcome of one alignment.

    Attributes
    ----------
    viewpoint : Viewpoint
        Final estimate.
    coarse : Viewpoint
        Starting point of the winning hypothesis (CNN_G's or the caller's).
    trajectory : tuple of AlignStep
        The winning hypothesis's iterations, in order.
    converged : bool
        True if the loop stopped because every |Δ| fell below τ.
    iterations : int
        Iterations of the winning hypothesis.
    score : float
        The pose head's confidence at the last rendered viewpoint, in [0, 1] (see
        :class:`AlignStep`); hypotheses are ranked by it.
    hypothesis : int
        Index of the winning hypothesis.
    timings : Timings
    alternatives : tuple of (Viewpoint, float)
        Final estimate and score of every hypothesis, in hypothesis order (index 0 is
        what a single-hypothesis alignment would have returned).
    guarded : bool
        True when the consensus guard answered the direct estimate (``viewpoint``) in
        place of the loop's (the last step of ``trajectory``).
    """

    viewpoint: Viewpoint
    coarse: Viewpoint
    trajectory: tuple[AlignStep, ...]
    converged: bool
    iterations: int
    score: float
    hypothesis: int
    timings: Timings
    alternatives: tuple[tuple[Viewpoint, float], ...] = ()
    guarded: bool = False


@dataclass
class PhotoFeatures:
    """F_a and friends, computed once per request."""

    descriptors: np.ndarray  # (1, 64, 10, 10)
    features: np.ndarray  # (1, C, 10, 10): C the trunk's channels (Lite0 112, Lite2 120)
    matrix: np.ndarray  # (2, 3) photo pixels → crop pixels
    shape: tuple[int, int]  # photo (H, W)
    ms: float = 0.0
    crop: np.ndarray | None = None  # (3, S, S) network input, kept for the mirrored run


@dataclass
class _Clock:
    render: float = 0.0
    inference: float = 0.0
    features: float = 0.0
    coarse: float = 0.0
    per_step: list[StepTimings] = field(default_factory=list)


class Aligner:
    """Runs the iSPA-Net refinement loop.

    Parameters
    ----------
    runner : Runner
        Runs the four networks (a :class:`~ispa_pose.networks.NetworkSet`, or a
        batching layer in front of one).
    bins : (3,) MuLawBins
        Azimuth, elevation and tilt bins of the pose head (from the manifest).
    tilt_sign : float
        +1, or −1 for model sets trained with the old, opposite tilt sign (the
        manifest's :attr:`~ispa_pose.networks.Manifest.tilt_sign`).
    direct : bool
        Whether the runner has the direct classifier (``direct``), for
        :attr:`AlignOptions.direct_start`.
    input_size : int
        Side of the networks' input crops (the manifest's
        :attr:`~ispa_pose.networks.Manifest.input_size`).
    reliability : Reliability, optional
        The model set's reliability model (:meth:`reliability`); None: it has none.
    """

    def __init__(
        self,
        runner: Runner,
        bins: tuple[MuLawBins, MuLawBins, MuLawBins] = (AZIMUTH_BINS, ELEVATION_BINS, TILT_BINS),
        *,
        tilt_sign: float = 1.0,
        direct: bool = False,
        input_size: int = INPUT_SIZE,
        reliability: Reliability | None = None,
        foreground: bool = False,
    ) -> None:
        self.runner = runner
        self.reliability_model = reliability
        self.input_size = input_size
        self.tilt_sign = tilt_sign
        self.has_direct = direct
        self.has_foreground = foreground
        """The model set has the foreground network (``ispa_train.foreground``)."""
        self.az_bins, self.el_bins, self.tilt_bins = bins
        centers = self.az_bins.centers_deg()
        self._aligned = np.abs(centers) < ALIGNED_WINDOW_DEG

    # -- stages ---------------------------------------------------------------------
    def photo_features(self, rgb: np.ndarray, box: Box | None = None) -> PhotoFeatures:
        """Crop the photo to ``box`` (whole image if None) and compute F_a."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or min(rgb.shape[:2]) < 1:
            raise InvalidInput("image must be a non-empty H×W×3 uint8 RGB array")
        h, w = rgb.shape[:2]
        if box is not None:
            vals = (box.x0, box.y0, box.x1, box.y1)
            if not all(np.isfinite(vals)):
                raise InvalidInput("box coordinates must be finite")
            if box.x1 <= box.x0 or box.y1 <= box.y0:
                raise InvalidInput("box must have x1 > x0 and y1 > y0")
            if box.x0 < 0 or box.y0 < 0 or box.x1 > w or box.y1 > h:
                raise InvalidInput(f"box {vals} lies outside the {w}×{h} image")
        t0 = time.perf_counter()
        x, m = prepare_photo(rgb, box, self.input_size)
        out = self.siamese(x)
        return PhotoFeatures(
            descriptors=out["descriptors"],
            features=out["features"],
            matrix=m,
            shape=(h, w),
            ms=(time.perf_counter() - t0) * 1000,
            crop=x,
        )

    def coarse(
        self, pf: PhotoFeatures, k: int = 1, mirrored: PhotoFeatures | None = None
    ) -> list[tuple[Viewpoint, float]]:
        """CNN_G's top-k starting viewpoints with their probabilities.

        With ``mirrored`` (the mirrored photo's features, :meth:`mirrored_features`) the
        probabilities are the mean of the photo's and the mirrored photo's, whose
        azimuth sectors are turned back (sector i of the mirror is sector n − 1 − i: the
        sectors are symmetric about 0°) (:attr:`AlignOptions.mirror_coarse`)."""
        out = self.cnn_g(pf.features)
        p_az = softmax(out["azimuth"][0])
        p_el = softmax(out["elevation"][0])
        if mirrored is not None:
            m = self.cnn_g(mirrored.features)
            p_az = (p_az + softmax(m["azimuth"][0])[::-1]) / 2
            p_el = (p_el + softmax(m["elevation"][0])) / 2
        el = float(p_el @ COARSE_BINS.elevation_centers)
        order = np.argsort(-p_az)[:k]
        return [(Viewpoint(COARSE_BINS.azimuth_center(i), el, 0.0), float(p_az[i])) for i in order]

    def direct(self, pf: PhotoFeatures) -> Viewpoint:
        """The direct classifier's absolute viewpoint from I_a's trunk features."""
        if not self.has_direct:
            raise InvalidInput("this model set has no direct classifier")
        out = self.direct_classifier(pf.features)
        return decode_direct(out["azimuth"], out["elevation"], out["tilt"])

    def reliability(self, pf: PhotoFeatures, result: AlignResult, symmetry: int) -> float | None:
        """The estimated probability that ``result`` is right (``ispa_pose.reliability``).

        None when the model set has no reliability model or no direct classifier.
        ``symmetry`` is the aligned template's rotational symmetry about +z.
        """
        if self.reliability_model is None or not self.has_direct:
            return None
        direct_p, coarse_p = self.azimuth_probabilities(pf)
        return self.reliability_model(result.viewpoint, result.score, direct_p, coarse_p, symmetry)

    def azimuth_probabilities(self, pf: PhotoFeatures) -> tuple[np.ndarray, np.ndarray]:
        """The direct classifier's azimuth probabilities (360 1° classes from −180°) and
        CNN_G's (its sectors from −180°) for the photo; the reliability model's inputs."""
        if not self.has_direct:
            raise InvalidInput("this model set has no direct classifier")
        direct = self.direct_classifier(pf.features)["azimuth"][0]
        coarse = self.cnn_g(pf.features)["azimuth"][0]
        return softmax(np.asarray(direct, np.float64)), softmax(np.asarray(coarse, np.float64))

    # -- the networks, by the paper's names ------------------------------------------
    def siamese(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """The Siamese correspondence network on one network input (3, S, S) or a batch
        (N, 3, S, S): descriptors F and trunk features (``correspondence``)."""
        return self.runner.run(
            "correspondence", {"image": image[None] if image.ndim == 3 else image}
        )

    def cnn_g(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """CNN_G, the coarse viewpoint classifier, on I_a's trunk features (``coarse``)."""
        return self.runner.run("coarse", {"features": features})

    def direct_classifier(self, features: np.ndarray) -> dict[str, np.ndarray]:
        """The direct classifier (the RenderForCNN-style baseline) on I_a's trunk features
        (``direct``): azimuth, elevation and tilt logits over 1° classes."""
        return self.runner.run("direct", {"features": features})

    def cnn_d(self, disparity: np.ndarray) -> np.ndarray:
        """CNN_D on the template's (2, 40, 40) disparity map or a batch of them (``disparity``)."""
        x = disparity[None] if disparity.ndim == 3 else disparity
        return self.runner.run("disparity", {"disparity": x})["disparity_features"]

    def cnn_r(
        self,
        desc_a: np.ndarray,
        desc_b: np.ndarray,
        alpha_b: np.ndarray,
        disparity_features: np.ndarray,
        *,
        mirrored: bool = False,
    ) -> tuple[np.ndarray, float]:
        """CNN_R, the pose estimator, on one pair (``pose``).

        Returns the decoded Δ = v_a − v_b (Δθ, Δφ, Δψ) in degrees and the confidence
        that the two are aligned: the sigmoid of CNN_R's ``aligned`` output (trained to
        tell views within 15° from others, 90° and 180° turns included), or for model
        sets without it the probability mass of Δθ within ±5°.
        """
        out = self.runner.run(
            "pose",
            {
                "desc_a": desc_a,
                "desc_b": desc_b,
                "alpha_b": alpha_b,
                "disparity_features": disparity_features,
            },
        )
        p_az, p_el, p_tilt = (softmax(out[k]) for k in ("d_azimuth", "d_elevation", "d_tilt"))
        logit = out["aligned"].reshape(len(p_az)) if "aligned" in out else None
        if mirrored:  # rows [the pair, the mirrored pair]: turn the second back and average
            assert len(p_az) == 2, "mirrored: a batch of the pair and its mirror"
            p_az = (p_az[0] + self.az_bins.negated(p_az[1]))[None] / 2
            p_el = (p_el[0] + p_el[1])[None] / 2
            p_tilt = (p_tilt[0] + self.tilt_bins.negated(p_tilt[1]))[None] / 2
            logit = None if logit is None else logit.mean(keepdims=True)
        delta = np.array(
            [
                float(self.az_bins.decode_probs(p_az[0])),
                float(self.el_bins.decode_probs(p_el[0])),
                self.tilt_sign * float(self.tilt_bins.decode_probs(p_tilt[0])),
            ]
        )
        if logit is not None:
            return delta, float(1.0 / (1.0 + np.exp(-float(logit[0]))))
        return delta, float(p_az[0][self._aligned].sum())

    # -- one iteration ----------------------------------------------------------------
    def step(
        self,
        renderer: TemplateRenderer,
        pf: PhotoFeatures,
        estimate: Viewpoint,
        *,
        index: int = 0,
        hypothesis: int = 0,
        max_azimuth_step: float = 180.0,
        mirrored: PhotoFeatures | None = None,
    ) -> AlignStep:
        """One render-and-compare from ``estimate`` (step 3 of the module docstring);
        CNN_R's Δθ is clipped to ±``max_azimuth_step``. With ``mirrored`` (the mirrored
        photo's features) CNN_R also sees the mirrored pair (:attr:`AlignOptions.mirror_average`)."""
        t0 = time.perf_counter()
        rendered, r = self.render_template(renderer, estimate)
        t1 = time.perf_counter()
        prep = prepare_render(r.rgb, r.alpha, r.depth, rendered, self.input_size)
        if mirrored is None:
            image, disparity, alpha = prep.image, prep.disparity, prep.alpha[None]
            desc_a = pf.descriptors
        else:  # the mirrored pair in the same calls: the render flipped, no second render
            rgb, a, depth = (np.ascontiguousarray(x[:, ::-1]) for x in (r.rgb, r.alpha, r.depth))
            m = prepare_render(rgb, a, depth, rendered.mirrored(), self.input_size)
            image, disparity = (
                np.stack([prep.image, m.image]),
                np.stack([prep.disparity, m.disparity]),
            )
            alpha = np.stack([prep.alpha, m.alpha])
            desc_a = np.concatenate([pf.descriptors, mirrored.descriptors])
        fb = self.siamese(image)
        t2 = time.perf_counter()
        d_feat = self.cnn_d(disparity)
        delta, conf = self.cnn_r(
            desc_a, fb["descriptors"], alpha, d_feat, mirrored=mirrored is not None
        )
        delta[0] = np.clip(delta[0], -max_azimuth_step, max_azimuth_step)
        t3 = time.perf_counter()
        updated = Viewpoint(
            rendered.azimuth + delta[0],
            rendered.elevation + delta[1],
            rendered.tilt + delta[2],
            estimate.distance,
        ).wrapped()
        timings = StepTimings(
            render_ms=(t1 - t0) * 1000, features_ms=(t2 - t1) * 1000, inference_ms=(t3 - t2) * 1000
        )
        d = (float(delta[0]), float(delta[1]), float(delta[2]))
        return AlignStep(index, hypothesis, rendered, d, updated, conf, timings)

    def render_template(
        self, renderer: TemplateRenderer, vp: Viewpoint
    ) -> tuple[Viewpoint, RenderResult]:
        """The template as CNN_R sees it at ``vp``: untilted, at the template distance,
        elevation clipped to the trained range; returns (viewpoint rendered, render)."""
        lo, hi = RENDER_ELEVATION_RANGE
        at = Viewpoint(vp.azimuth, float(np.clip(vp.elevation, lo, hi)), 0.0, DEFAULT_DISTANCE)
        return at, render_or_fail(renderer, at)

    # -- the loop -------------------------------------------------------------------
    def align(
        self,
        renderer: TemplateRenderer,
        rgb: np.ndarray,
        box: Box | None = None,
        options: AlignOptions | None = None,
        *,
        on_step: Callable[[AlignStep], None] | None = None,
        cancelled: Callable[[], bool] | None = None,
    ) -> AlignResult:
        """Align a photo against the renderer's template.

        Parameters
        ----------
        renderer : TemplateRenderer
            The session's renderer (used by one thread at a time).
        rgb : (H, W, 3) uint8
            The photo.
        box : Box, optional
            Object box in the photo's pixels; the whole photo when None.
        options : AlignOptions
        on_step : callable, optional
            Called with every :class:`AlignStep` as soon as it is computed.
        cancelled : callable, optional
            Polled before every iteration; when it returns True the loop stops with
            :class:`AlignmentCancelled`.
        """
        opts = options or AlignOptions()
        opts.validate()
        t_start = time.perf_counter()
        pf = self.photo_features(rgb, box)
        return self.align_features(
            renderer, pf, opts, on_step=on_step, cancelled=cancelled, t_start=t_start
        )

    def align_features(
        self,
        renderer: TemplateRenderer,
        pf: PhotoFeatures,
        opts: AlignOptions,
        *,
        on_step: Callable[[AlignStep], None] | None = None,
        cancelled: Callable[[], bool] | None = None,
        t_start: float | None = None,
    ) -> AlignResult:
        """:meth:`align` on precomputed photo features."""
        if (opts.mirror or opts.mirror_average or opts.mirror_coarse) and pf.crop is None:
            raise ValueError("mirror needs photo features that keep their crop")
        t_start = t_start if t_start is not None else time.perf_counter()
        result = self._refine(renderer, pf, opts, on_step, cancelled, t_start)
        if opts.mirror:
            result = self._with_mirror(renderer, pf, opts, result, on_step, cancelled, t_start)
        return self._guarded(pf, opts, result)

    def _guarded(self, pf: PhotoFeatures, opts: AlignOptions, result: AlignResult) -> AlignResult:
        """Step 7 of the module docstring: the direct estimate where CNN_G agrees with it
        and the loop's answer does not."""
        if opts.guard_deg <= 0 or opts.start is not None or not self.has_direct:
            return result
        direct = self.direct(pf)
        top = self.coarse(pf, 1)[0][0]
        agree = geodesic_error_deg(top, direct) < opts.guard_deg
        if agree and geodesic_error_deg(result.viewpoint, direct) > opts.guard_deg:
            return replace(result, viewpoint=direct, guarded=True)
        return result

    def mirrored_features(self, pf: PhotoFeatures) -> PhotoFeatures:
        """F_a of the horizontally mirrored crop (the crop of the mirrored photo)."""
        if pf.crop is None:
            raise ValueError("these photo features do not keep their crop")
        t0 = time.perf_counter()
        crop = np.ascontiguousarray(pf.crop[:, :, ::-1])
        out = self.siamese(crop)
        size = crop.shape[2]
        flip = np.array([[-1.0, 0.0, size - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        return PhotoFeatures(
            descriptors=out["descriptors"],
            features=out["features"],
            matrix=(flip @ np.vstack([pf.matrix, [0, 0, 1]]))[:2],
            shape=pf.shape,
            ms=(time.perf_counter() - t0) * 1000,
            crop=crop,
        )

    def _with_mirror(
        self,
        renderer: TemplateRenderer,
        pf: PhotoFeatures,
        opts: AlignOptions,
        result: AlignResult,
        on_step: Callable[[AlignStep], None] | None,
        cancelled: Callable[[], bool] | None,
        t_start: float,
    ) -> AlignResult:
        """Align the mirrored photo too; keep whichever result the pose head trusts more.

        The mirrored run's hypotheses are numbered after the photo's (k … 2k−1) and its
        steps and viewpoints are mirrored back into the photo's frame.
        """
        k = len(result.alternatives)

        def back(s: AlignStep) -> AlignStep:
            d = s.delta
            return replace(
                s, hypothesis=s.hypothesis + k, rendered=s.rendered.mirrored(),
                delta=(-d[0], d[1], -d[2]), updated=s.updated.mirrored(),
            )  # fmt: skip

        relay = None if on_step is None else (lambda s: on_step(back(s)))
        pfm = self.mirrored_features(pf)
        start = opts.start.mirrored() if opts.start is not None else None
        m = self._refine(renderer, pfm, replace(opts, start=start), relay, cancelled, t_start)
        alternatives = result.alternatives + tuple((v.mirrored(), c) for v, c in m.alternatives)
        timings = result.timings.merged(m.timings, total_ms=(time.perf_counter() - t_start) * 1000)
        if result.score >= m.score:
            return replace(result, timings=timings, alternatives=alternatives)
        return replace(
            m,
            viewpoint=m.viewpoint.mirrored(),
            coarse=m.coarse.mirrored(),
            trajectory=tuple(back(s) for s in m.trajectory),
            hypothesis=m.hypothesis + k,
            timings=timings,
            alternatives=alternatives,
        )

    def _refine(
        self,
        renderer: TemplateRenderer,
        pf: PhotoFeatures,
        opts: AlignOptions,
        on_step: Callable[[AlignStep], None] | None,
        cancelled: Callable[[], bool] | None,
        t_start: float,
    ) -> AlignResult:
        """Steps 2–5 of the module docstring: every hypothesis refined, the best kept."""
        clock = _Clock(features=pf.ms)
        coarse_mirror = opts.mirror_coarse and opts.start is None
        mirrored = None  # the mirrored photo's features, computed once for CNN_G and CNN_R
        if opts.mirror_average or coarse_mirror:
            mirrored = self.mirrored_features(pf)
            clock.features += mirrored.ms
        if opts.start is not None:
            starts = [opts.start.wrapped()]
        else:
            t0 = time.perf_counter()
            ranked = self.coarse(pf, opts.hypotheses, mirrored if coarse_mirror else None)
            starts = [v for v, _ in ranked]
            if opts.direct_start and self.has_direct:
                starts.append(self.direct(pf))
            clock.coarse = (time.perf_counter() - t0) * 1000
        if opts.flip:
            starts += [replace(v, azimuth=v.azimuth + 180.0).wrapped() for v in starts]
        if opts.reflect:
            starts += [replace(v, azimuth=180.0 - v.azimuth).wrapped() for v in starts]
        pair_mirror = mirrored if opts.mirror_average else None
        refined = [
            self._hypothesis(renderer, pf, opts, h, start, on_step, cancelled, clock, pair_mirror)
            for h, start in enumerate(starts)
        ]
        best = max(refined, key=lambda x: x.score)  # the first of equals, as ranked by CNN_G
        return AlignResult(
            viewpoint=best.viewpoint,
            coarse=best.start,
            trajectory=best.steps,
            converged=best.converged,
            iterations=len(best.steps),
            score=best.score,
            hypothesis=best.index,
            timings=Timings(
                features_ms=clock.features,
                coarse_ms=clock.coarse,
                render_ms=clock.render,
                inference_ms=clock.inference,
                total_ms=(time.perf_counter() - t_start) * 1000,
            ),
            alternatives=tuple((x.viewpoint, x.score) for x in refined),
        )

    def _hypothesis(
        self,
        renderer: TemplateRenderer,
        pf: PhotoFeatures,
        opts: AlignOptions,
        index: int,
        start: Viewpoint,
        on_step: Callable[[AlignStep], None] | None,
        cancelled: Callable[[], bool] | None,
        clock: _Clock,
        mirrored: PhotoFeatures | None = None,
    ) -> Hypothesis:
        """Steps 3–4 of the module docstring from one starting viewpoint."""
        estimate = start
        steps: list[AlignStep] = []
        for i in range(opts.max_iterations):
            if cancelled is not None and cancelled():
                raise AlignmentCancelled()
            s = self.step(
                renderer, pf, estimate, index=i, hypothesis=index,
                max_azimuth_step=opts.max_azimuth_step, mirrored=mirrored,
            )  # fmt: skip
            clock.render += s.timings.render_ms
            clock.features += s.timings.features_ms
            clock.inference += s.timings.inference_ms
            moved = s.moved(estimate)
            if steps and abs(moved[0]) > opts.max_jump_deg:
                return Hypothesis(index, start, tuple(steps), converged=False)
            steps.append(s)
            if on_step is not None:
                on_step(s)
            estimate = s.updated
            if all(abs(x) < t for x, t in zip(moved, opts.tau, strict=True)):
                return Hypothesis(index, start, tuple(steps), converged=True)
        return Hypothesis(index, start, tuple(steps), converged=False)

    # -- pictures -------------------------------------------------------------------
    def silhouette(
        self, renderer: TemplateRenderer, vp: Viewpoint, pf: PhotoFeatures
    ) -> np.ndarray:
        """The template's mask at ``vp`` drawn in the photo's pixel frame, (H, W) uint8 0/255.

        The render is cropped to its own box as in the loop, and that crop is mapped
        back through the inverse of the photo's crop.  The template is rendered again at
        about the photo's resolution for this (one render pixel per photo pixel, at most
        :data:`OUTLINE_MAX_RENDER`²), where the renderer can change size; the mask is
        then resampled smoothly (:func:`~ispa_pose.silhouette.photo_silhouette`).
        """
        at = Viewpoint(vp.azimuth, vp.elevation, vp.tilt, DEFAULT_DISTANCE)
        r = render_or_fail(renderer, at)
        to_photo = self._render_to_photo(r.alpha, pf)
        scale = float(np.sqrt(abs(np.linalg.det(to_photo[:, :2]))))  # photo px per render px
        size = min(OUTLINE_MAX_RENDER, int(np.ceil(r.alpha.shape[0] * scale)))
        if size > r.alpha.shape[0] and getattr(renderer, "resizable", False):
            r = render_or_fail(renderer, at, size=size)
            to_photo = self._render_to_photo(r.alpha, pf)
        return photo_silhouette(r.alpha, to_photo, pf.shape)

    def _render_to_photo(self, alpha: np.ndarray, pf: PhotoFeatures) -> np.ndarray:
        """(2, 3) map from a render's pixels to the photo's, through the loop's crops."""
        b = mask_box(alpha) or Box(0, 0, alpha.shape[1], alpha.shape[0])
        m_b = np.vstack([square_crop_matrix(b, self.input_size), [0, 0, 1]])
        m_a = np.vstack([pf.matrix, [0, 0, 1]])
        return (np.linalg.inv(m_a) @ m_b)[:2]
