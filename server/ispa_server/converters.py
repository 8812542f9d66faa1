"""Conversion between ``ispa.pose.v1`` messages and the core's domain types.

The domain types (:class:`~ispa_server.core.Photo`, :class:`~ispa_server.core.Alignment`,
...) live in :mod:`ispa_server.core`, which knows nothing of protobuf; this module is
the only place that maps between the two.

Inbound converters validate as they go and raise the domain errors of
:mod:`ispa_server.errors` (never status codes); outbound ones are total.  Unset
optional fields come back as None so that the core can apply session defaults
(``Tolerance`` absent = session default, present with zeros = run every iteration).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict

import numpy as np

from ispa.pose.v1 import pose_pb2
from ispa_pose.aligner import AlignStep, Timings
from ispa_pose.geometry import DEFAULT_DISTANCE, Viewpoint
from ispa_pose.limits import MAX_ITERATIONS_RANGE
from ispa_pose.preprocess import Box
from ispa_pose.templates import Template
from ispa_server.core import Alignment, AlignOverrides, PartTransfer, Photo, RelativeResult, Tau
from ispa_server.errors import InvalidImage, InvalidRequest
from ispa_server.images import decode_encoded, encode_png_u8, from_raw
from ispa_server.sessions import SessionOptions, option_problems

# --- inbound ---------------------------------------------------------------------------


def image(msg: pose_pb2.Image, max_pixels: int, what: str = "image") -> np.ndarray:
    """``Image`` → (H, W, 3) uint8 RGB."""
    source = msg.WhichOneof("source")
    if source == "encoded":
        return decode_encoded(msg.encoded, max_pixels)
    if source == "raw":
        return from_raw(msg.raw.rgb, msg.raw.width, msg.raw.height, max_pixels)
    raise InvalidImage(f"{what} is required (set encoded or raw)")


def box(parent: object, field: str) -> Box | None:
    """The ``Box`` in ``parent.field`` when set (finite values; bounds are checked later)."""
    if not parent.HasField(field):  # type: ignore[attr-defined]
        return None
    m = getattr(parent, field)
    values = (m.x0, m.y0, m.x1, m.y1)
    if not all(math.isfinite(v) for v in values):
        raise InvalidRequest(f"{field} coordinates must be finite")
    return Box(*(float(v) for v in values))


def photo(
    msg: pose_pb2.Image, parent: object, box_field: str, max_pixels: int, what: str = "image"
) -> Photo:
    """Decode ``msg`` and read its box from ``parent.box_field``, timing the decode."""
    t0 = time.perf_counter()
    rgb = image(msg, max_pixels, what)
    b = box(parent, box_field)
    return Photo(rgb, b, (time.perf_counter() - t0) * 1000)


def tolerance(msg: pose_pb2.Tolerance) -> Tau:
    """``Tolerance`` → (τθ, τφ, τψ) degrees, each finite and ≥ 0."""
    values = (float(msg.azimuth), float(msg.elevation), float(msg.tilt))
    if not all(math.isfinite(v) and v >= 0 for v in values):
        raise InvalidRequest(f"tau must be finite and >= 0 on every axis, got {values}")
    return values


def optional_tolerance(parent: object, field: str = "tau") -> Tau | None:
    """``parent.tau`` when the message is present, else None (the session default)."""
    if not parent.HasField(field):  # type: ignore[attr-defined]
        return None
    return tolerance(getattr(parent, field))


def optional_iterations(parent: object, field: str = "max_iterations") -> int | None:
    """``parent.max_iterations`` when set (within :data:`MAX_ITERATIONS_RANGE`), else None."""
    if not parent.HasField(field):  # type: ignore[attr-defined]
        return None
    n = int(getattr(parent, field))
    lo, hi = MAX_ITERATIONS_RANGE
    if not lo <= n <= hi:
        raise InvalidRequest(f"max_iterations must be in {lo}..{hi}, got {n}")
    return n


def viewpoint_in(msg: pose_pb2.Viewpoint, what: str = "start") -> Viewpoint:
    """A request ``Viewpoint`` → domain; azimuth/tilt wrapped, distance 0 = default."""
    values = (msg.azimuth, msg.elevation, msg.tilt, msg.distance)
    if not all(math.isfinite(v) for v in values):
        raise InvalidRequest(f"{what} viewpoint must be finite")
    if not -90.0 <= msg.elevation <= 90.0:
        raise InvalidRequest(f"{what} elevation must be in [-90, 90], got {msg.elevation}")
    if msg.distance < 0:
        raise InvalidRequest(f"{what} distance must be >= 0, got {msg.distance}")
    distance = msg.distance or DEFAULT_DISTANCE
    return Viewpoint(msg.azimuth, msg.elevation, msg.tilt, distance).wrapped()


def align_overrides(req: pose_pb2.AlignRequest) -> AlignOverrides:
    """The per-request settings of an ``AlignRequest``."""
    return AlignOverrides(
        tau=optional_tolerance(req),
        max_iterations=optional_iterations(req),
        start=viewpoint_in(req.start) if req.HasField("start") else None,
        return_silhouette=bool(req.return_silhouette),
    )


def session_options(msg: pose_pb2.SessionOptions, defaults: SessionOptions) -> SessionOptions:
    """CreateSession options over the server defaults, validated."""
    o = SessionOptions(
        image_size=int(msg.image_size) if msg.HasField("image_size") else defaults.image_size,
        tau=tolerance(msg.tau) if msg.HasField("tau") else defaults.tau,
        max_iterations=int(msg.max_iterations)
        if msg.HasField("max_iterations")
        else defaults.max_iterations,
        coarse_hypotheses=int(msg.coarse_hypotheses)
        if msg.HasField("coarse_hypotheses")
        else defaults.coarse_hypotheses,
        flip_hypotheses=bool(msg.flip_hypotheses)
        if msg.HasField("flip_hypotheses")
        else defaults.flip_hypotheses,
        consensus_guard_deg=float(msg.consensus_guard_deg)
        if msg.HasField("consensus_guard_deg")
        else defaults.consensus_guard_deg,
        max_jump_deg=float(msg.max_jump_deg)
        if msg.HasField("max_jump_deg")
        else defaults.max_jump_deg,
        mirror_average=bool(msg.mirror_average)
        if msg.HasField("mirror_average")
        else defaults.mirror_average,
    )
    problems = option_problems(o)
    if problems:
        raise InvalidRequest("invalid session options: " + "; ".join(problems))
    return o


# --- outbound --------------------------------------------------------------------------


def viewpoint_msg(v: Viewpoint) -> pose_pb2.Viewpoint:
    """Domain → ``Viewpoint`` (distance always > 0)."""
    return pose_pb2.Viewpoint(
        azimuth=float(v.azimuth),
        elevation=float(v.elevation),
        tilt=float(v.tilt),
        distance=float(v.distance) if v.distance > 0 else DEFAULT_DISTANCE,
    )


def delta_msg(d: tuple[float, float, float]) -> pose_pb2.ViewpointDelta:
    """(Δθ, Δφ, Δψ) degrees → ``ViewpointDelta``."""
    return pose_pb2.ViewpointDelta(azimuth=float(d[0]), elevation=float(d[1]), tilt=float(d[2]))


def timings_msg(t: Timings) -> pose_pb2.Timings:
    """Request timings (already in the proto's meaning, see the core) → ``Timings``.

    The dataclass and the message have the same fields, by name.
    """
    return pose_pb2.Timings(**asdict(t))


def step_msg(s: AlignStep) -> pose_pb2.AlignmentStep:
    """``AlignStep`` → ``AlignmentStep``; the step's two network stages are summed."""
    t = s.timings
    inference = t.features_ms + t.inference_ms
    return pose_pb2.AlignmentStep(
        index=s.index,
        rendered=viewpoint_msg(s.rendered),
        delta=delta_msg(s.delta),
        updated=viewpoint_msg(s.updated),
        timings=pose_pb2.StepTimings(
            render_ms=t.render_ms, inference_ms=inference, total_ms=t.render_ms + inference
        ),
        hypothesis=s.hypothesis,
    )


def align_response(a: Alignment) -> pose_pb2.AlignResponse:
    """``Alignment`` → ``AlignResponse`` (silhouette encoded as an 8-bit PNG)."""
    r = a.result
    return pose_pb2.AlignResponse(
        viewpoint=viewpoint_msg(r.viewpoint),
        trajectory=[step_msg(s) for s in r.trajectory],
        converged=r.converged,
        iterations=r.iterations,
        coarse=viewpoint_msg(r.coarse),
        score=float(r.score),
        timings=timings_msg(r.timings),
        silhouette_png=encode_png_u8(a.silhouette) if a.silhouette is not None else b"",
        template_id=a.template_id,
        hypothesis=r.hypothesis,
        guarded=r.guarded,
        hypotheses=[
            pose_pb2.HypothesisResult(index=i, viewpoint=viewpoint_msg(v), score=float(c))
            for i, (v, c) in enumerate(r.alternatives)
        ],
        reliability=a.reliability,
        reliability_criterion_deg=a.reliability_criterion_deg,
    )


def options_msg(o: SessionOptions) -> pose_pb2.SessionOptions:
    """Resolved options → ``SessionOptions`` with every field set."""
    return pose_pb2.SessionOptions(
        image_size=o.image_size,
        tau=pose_pb2.Tolerance(azimuth=o.tau[0], elevation=o.tau[1], tilt=o.tau[2]),
        max_iterations=o.max_iterations,
        coarse_hypotheses=o.coarse_hypotheses,
        flip_hypotheses=o.flip_hypotheses,
        consensus_guard_deg=o.consensus_guard_deg,
        max_jump_deg=o.max_jump_deg,
        mirror_average=o.mirror_average,
    )


def session_msg(session_id: str, template: Template, options: SessionOptions) -> pose_pb2.Session:
    """An open session → ``Session``."""
    return pose_pb2.Session(
        session_id=session_id,
        template_id=template.id,
        options=options_msg(options),
        category=template.category,
    )


def template_msg(t: Template, is_default: bool) -> pose_pb2.Template:
    """Registry template → ``Template``."""
    return pose_pb2.Template(
        id=t.id,
        category=t.category,
        part_names=list(t.part_names),
        symmetry_order=t.symmetry,
        licence=t.licence,
        description=t.source,
        is_default=is_default,
    )


def relative_response(r: RelativeResult) -> pose_pb2.EstimateRelativeViewpointResponse:
    """``RelativeResult`` → ``EstimateRelativeViewpointResponse``."""
    return pose_pb2.EstimateRelativeViewpointResponse(
        delta=delta_msg(r.delta),
        frame_viewpoint=viewpoint_msg(r.frame),
        reference_viewpoint=viewpoint_msg(r.reference),
        aligned=r.aligned,
        timings=timings_msg(r.timings),
    )


def parts_response(p: PartTransfer) -> pose_pb2.TransferPartsResponse:
    """``PartTransfer`` → ``TransferPartsResponse`` (labels as an 8-bit greyscale PNG)."""
    return pose_pb2.TransferPartsResponse(
        label_png=encode_png_u8(p.labels),
        part_names=list(p.part_names),
        viewpoint=viewpoint_msg(p.viewpoint),
        timings=timings_msg(p.timings),
    )
