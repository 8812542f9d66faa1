"""Conversion between Python arguments / result dataclasses and ispa.pose.v1 messages.

Shared by the sync and the asyncio clients so that both build identical requests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields

from ispa.pose.v1 import pose_pb2
from ispa_client.errors import InternalError, InvalidArgument
from ispa_client.images import ImageLike, to_proto_image
from ispa_client.types import (
    AlignmentResult,
    AlignmentStep,
    HypothesisResult,
    PartsResult,
    RelativeViewpoint,
    SessionOptions,
    StepTimings,
    Template,
    Timings,
    Viewpoint,
    ViewpointDelta,
    decode_png_u8,
)

BoxLike = Sequence[float]
"""(x0, y0, x1, y1) in pixels, x right, y down, origin at the image's top-left corner."""

TauLike = float | Sequence[float]
"""One tolerance for all three axes, or (azimuth, elevation, tilt), degrees."""


# --- arguments -> messages -------------------------------------------------------


def box_msg(box: BoxLike | None) -> pose_pb2.Box | None:
    """(x0, y0, x1, y1) pixels -> Box; None stays None (whole image)."""
    if box is None:
        return None
    values = [float(v) for v in box]
    if len(values) != 4:
        raise InvalidArgument(f"box must be (x0, y0, x1, y1), got {len(values)} values")
    x0, y0, x1, y1 = values
    if not (x1 > x0 and y1 > y0):
        raise InvalidArgument(f"box must have x1 > x0 and y1 > y0, got {tuple(values)}")
    return pose_pb2.Box(x0=x0, y0=y0, x1=x1, y1=y1)


def tau_msg(tau: TauLike | None) -> pose_pb2.Tolerance | None:
    """Degrees (scalar or 3 values) -> Tolerance; None = server/session default."""
    if tau is None:
        return None
    values = [float(tau)] * 3 if isinstance(tau, (int, float)) else [float(v) for v in tau]
    if len(values) != 3 or any(v < 0 for v in values):
        raise InvalidArgument(f"tau must be one or three angles >= 0 (degrees), got {tau!r}")
    return pose_pb2.Tolerance(azimuth=values[0], elevation=values[1], tilt=values[2])


def viewpoint_msg(v: Viewpoint | None) -> pose_pb2.Viewpoint | None:
    """Viewpoint -> message; None stays None."""
    if v is None:
        return None
    return pose_pb2.Viewpoint(
        azimuth=v.azimuth, elevation=v.elevation, tilt=v.tilt, distance=v.distance
    )


def session_options_msg(
    image_size: int | None,
    tau: TauLike | None,
    max_iterations: int | None,
    coarse_hypotheses: int | None,
    flip_hypotheses: bool | None = None,
    consensus_guard_deg: float | None = None,
    max_jump_deg: float | None = None,
    mirror_average: bool | None = None,
) -> pose_pb2.SessionOptions:
    """Session defaults; every None is left unset so the server picks its default."""
    msg = pose_pb2.SessionOptions()
    if image_size is not None:
        msg.image_size = image_size
    tau_m = tau_msg(tau)
    if tau_m is not None:
        msg.tau.CopyFrom(tau_m)
    if max_iterations is not None:
        msg.max_iterations = max_iterations
    if coarse_hypotheses is not None:
        msg.coarse_hypotheses = coarse_hypotheses
    if flip_hypotheses is not None:
        msg.flip_hypotheses = flip_hypotheses
    if consensus_guard_deg is not None:
        msg.consensus_guard_deg = consensus_guard_deg
    if max_jump_deg is not None:
        msg.max_jump_deg = max_jump_deg
    if mirror_average is not None:
        msg.mirror_average = mirror_average
    return msg


def create_session_request(
    category: str | None,
    template_id: str | None,
    options: pose_pb2.SessionOptions,
) -> pose_pb2.CreateSessionRequest:
    """Exactly one of ``category`` and ``template_id``."""
    if (category is None) == (template_id is None):
        raise InvalidArgument("give exactly one of category and template_id")
    if category is not None:
        return pose_pb2.CreateSessionRequest(category=category, options=options)
    return pose_pb2.CreateSessionRequest(template_id=template_id, options=options)


def align_request(
    session_id: str,
    image: ImageLike,
    box: BoxLike | None,
    tau: TauLike | None,
    max_iterations: int | None,
    start: Viewpoint | None,
    return_silhouette: bool,
) -> pose_pb2.AlignRequest:
    """Build an AlignRequest; unset optionals take the session defaults."""
    req = pose_pb2.AlignRequest(
        session_id=session_id,
        image=to_proto_image(image),
        return_silhouette=return_silhouette,
    )
    _set_optional(req, box=box_msg(box), tau=tau_msg(tau), start=viewpoint_msg(start))
    if max_iterations is not None:
        req.max_iterations = max_iterations
    return req


def relative_request(
    frame: ImageLike,
    reference: ImageLike,
    *,
    session_id: str | None,
    category: str | None,
    frame_box: BoxLike | None,
    reference_box: BoxLike | None,
    tau: TauLike | None,
    max_iterations: int | None,
) -> pose_pb2.EstimateRelativeViewpointRequest:
    """Exactly one of ``session_id`` and ``category``."""
    if (session_id is None) == (category is None):
        raise InvalidArgument("give exactly one of session and category")
    req = pose_pb2.EstimateRelativeViewpointRequest(
        frame=to_proto_image(frame), reference=to_proto_image(reference)
    )
    if session_id is not None:
        req.session_id = session_id
    else:
        req.category = category or ""
    _set_optional(
        req, frame_box=box_msg(frame_box), reference_box=box_msg(reference_box), tau=tau_msg(tau)
    )
    if max_iterations is not None:
        req.max_iterations = max_iterations
    return req


def parts_request(
    session_id: str, image: ImageLike, box: BoxLike | None, viewpoint: Viewpoint | None
) -> pose_pb2.TransferPartsRequest:
    """Build a TransferPartsRequest; viewpoint None = align first on the server."""
    req = pose_pb2.TransferPartsRequest(session_id=session_id, image=to_proto_image(image))
    _set_optional(req, box=box_msg(box), viewpoint=viewpoint_msg(viewpoint))
    return req


def _set_optional(msg: object, **fields: object) -> None:
    for name, value in fields.items():
        if value is not None:
            getattr(msg, name).CopyFrom(value)


# --- messages -> results -----------------------------------------------------------


def viewpoint(m: pose_pb2.Viewpoint) -> Viewpoint:
    """Message -> Viewpoint."""
    return Viewpoint(azimuth=m.azimuth, elevation=m.elevation, tilt=m.tilt, distance=m.distance)


def delta(m: pose_pb2.ViewpointDelta) -> ViewpointDelta:
    """Message -> ViewpointDelta."""
    return ViewpointDelta(azimuth=m.azimuth, elevation=m.elevation, tilt=m.tilt)


def timings(m: pose_pb2.Timings) -> Timings:
    """Message -> Timings (the same fields, by name)."""
    return Timings(**{f.name: getattr(m, f.name) for f in fields(Timings)})


def step(m: pose_pb2.AlignmentStep) -> AlignmentStep:
    """Message -> AlignmentStep."""
    t = m.timings
    return AlignmentStep(
        index=m.index,
        rendered=viewpoint(m.rendered),
        delta=delta(m.delta),
        updated=viewpoint(m.updated),
        timings=StepTimings(
            render_ms=t.render_ms, inference_ms=t.inference_ms, total_ms=t.total_ms
        ),
        hypothesis=m.hypothesis,
    )


def alignment(m: pose_pb2.AlignResponse) -> AlignmentResult:
    """Message -> AlignmentResult."""
    return AlignmentResult(
        viewpoint=viewpoint(m.viewpoint),
        trajectory=tuple(step(s) for s in m.trajectory),
        converged=m.converged,
        iterations=m.iterations,
        coarse=viewpoint(m.coarse),
        score=m.score,
        timings=timings(m.timings),
        template_id=m.template_id,
        hypothesis=m.hypothesis,
        silhouette_png=m.silhouette_png,
        guarded=m.guarded,
        hypotheses=tuple(
            HypothesisResult(index=h.index, viewpoint=viewpoint(h.viewpoint), score=h.score)
            for h in m.hypotheses
        ),
        reliability=m.reliability if m.HasField("reliability") else None,
        reliability_criterion_deg=m.reliability_criterion_deg
        if m.HasField("reliability_criterion_deg")
        else None,
    )


def template(m: pose_pb2.Template) -> Template:
    """Message -> Template."""
    return Template(
        id=m.id,
        category=m.category,
        part_names=tuple(m.part_names),
        symmetry_order=m.symmetry_order,
        licence=m.licence,
        description=m.description,
        is_default=m.is_default,
    )


def session_options(m: pose_pb2.SessionOptions) -> SessionOptions:
    """Message (as returned by CreateSession, every field set) -> SessionOptions."""
    return SessionOptions(
        image_size=m.image_size,
        tau=(m.tau.azimuth, m.tau.elevation, m.tau.tilt),
        max_iterations=m.max_iterations,
        coarse_hypotheses=m.coarse_hypotheses,
        flip_hypotheses=m.flip_hypotheses,
        consensus_guard_deg=m.consensus_guard_deg,
        max_jump_deg=m.max_jump_deg if m.HasField("max_jump_deg") else 180.0,
        mirror_average=m.mirror_average,
    )


def relative(m: pose_pb2.EstimateRelativeViewpointResponse) -> RelativeViewpoint:
    """Message -> RelativeViewpoint."""
    return RelativeViewpoint(
        delta=delta(m.delta),
        frame=viewpoint(m.frame_viewpoint),
        reference=viewpoint(m.reference_viewpoint),
        aligned=m.aligned,
        timings=timings(m.timings),
    )


def parts(m: pose_pb2.TransferPartsResponse) -> PartsResult:
    """Message -> PartsResult, decoding the label PNG to an (h, w) uint8 array."""
    try:
        labels = decode_png_u8(m.label_png)
    except Exception as exc:  # a corrupt PNG from the server is a server fault
        raise InternalError(f"server sent an undecodable label map: {exc}") from exc
    return PartsResult(
        labels=labels,
        part_names=tuple(m.part_names),
        viewpoint=viewpoint(m.viewpoint),
        timings=timings(m.timings),
        label_png=m.label_png,
    )
