"""``ispa.pose.v1.PoseService``: the thin gRPC servicer in front of the core.

:class:`~ispa_server.core.PoseCore` (:mod:`ispa_server.core`) is transport-free:
sessions, alignment, relative viewpoints, metrics. :class:`PoseServicer` methods only convert the request, call the core and convert the
result; every exception leaves through :func:`ispa_server.errors.status_for` and
``context.abort`` (unexpected ones as INTERNAL with a generic message, logged in full).

Sessions and replicas
---------------------
A session id encodes its template and options (:mod:`ispa_server.sessions`). A call
with a valid id whose session is not in this replica's store — it expired, was
evicted, was closed, or was created by another replica — transparently rebuilds the
session (one renderer warm-up) instead of failing. CloseSession drops the session
from this replica (idempotent: unknown ids succeed); a later call with the same id
would rebuild it. An id naming a template this server lacks is NOT_FOUND.
EstimateRelativeViewpoint by category uses one shared session per category
(default options), so repeated calls do not pay a renderer warm-up each.
"""

from __future__ import annotations

import contextvars
import functools
import logging
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import grpc

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_pose.aligner import AlignmentCancelled, AlignStep
from ispa_server import converters as conv
from ispa_server.calls import SESSION_HEADER, metadata_value, request_id_var
from ispa_server.core import AlignOverrides, Photo, PoseCore
from ispa_server.errors import InvalidRequest, NotReady, status_for

log = logging.getLogger("ispa_server.servicer")
T = TypeVar("T")


# --- the gRPC servicer ----------------------------------------------------------------


def _abort(context: grpc.ServicerContext, exc: BaseException) -> None:
    status = status_for(exc, request_id_var.get())
    if not status.expected:
        log.error("unexpected error", exc_info=exc)
    elif isinstance(exc, AlignmentCancelled):
        log.info("alignment cancelled: the caller left")
    context.abort(status.code, status.message)


def _unary(method: Callable[..., T]) -> Callable[..., T]:
    @functools.wraps(method)
    def wrapped(self: PoseServicer, request: Any, context: grpc.ServicerContext) -> T:
        try:
            return method(self, request, context)
        except Exception as exc:
            _abort(context, exc)
            raise  # unreachable: abort raises

    return wrapped


class PoseServicer(pose_pb2_grpc.PoseServiceServicer):
    """Thin adapter from gRPC to :class:`PoseCore` (convert in, call, convert out).

    Until :meth:`attach` gives it a core every call is UNAVAILABLE ("starting"); after
    :meth:`drain` every new call is UNAVAILABLE ("draining").
    """

    def __init__(self, max_image_pixels: int) -> None:
        self.max_image_pixels = max_image_pixels
        self._core: PoseCore | None = None
        self._draining = False

    def attach(self, core: PoseCore) -> None:
        """Start serving with ``core``."""
        self._core = core

    def drain(self) -> None:
        """Refuse new calls from now on (in-flight ones continue)."""
        self._draining = True

    @property
    def core(self) -> PoseCore:
        """The core, or :class:`NotReady` while starting or draining."""
        if self._draining:
            raise NotReady("server is draining; retry on another replica")
        if self._core is None:
            raise NotReady("server is starting; models are not loaded yet")
        return self._core

    # --- RPCs ----------------------------------------------------------------------------

    @_unary
    def ListTemplates(self, request: pose_pb2.ListTemplatesRequest, context: Any) -> Any:
        """Templates, ordered by category then id."""
        items = self.core.templates(request.category)
        return pose_pb2.ListTemplatesResponse(templates=[conv.template_msg(t, d) for t, d in items])

    @_unary
    def CreateSession(self, request: pose_pb2.CreateSessionRequest, context: Any) -> Any:
        """Open a session on a category's default template or on a template id."""
        core = self.core
        target = request.WhichOneof("target")
        template = core.resolve_template(
            request.category if target == "category" else None,
            request.template_id if target == "template_id" else None,
        )
        options = conv.session_options(request.options, core.defaults)
        session_id = core.create_session(template, options)
        return conv.session_msg(session_id, template, options)

    @_unary
    def CloseSession(self, request: pose_pb2.CloseSessionRequest, context: Any) -> Any:
        """Drop a session; idempotent."""
        self.core.close_session(_session_id(request.session_id, context))
        return pose_pb2.CloseSessionResponse()

    @_unary
    def Align(self, request: pose_pb2.AlignRequest, context: Any) -> Any:
        """Align one photo; stops early when the caller cancels or its deadline passes."""
        core = self.core
        session_id = _session_id(request.session_id, context)
        photo = conv.photo(request.image, request, "box", self.max_image_pixels)
        overrides = conv.align_overrides(request)
        result = core.align(session_id, photo, overrides, cancelled=_gone(context))
        return conv.align_response(result)

    def AlignStream(
        self, request: pose_pb2.AlignRequest, context: Any
    ) -> Iterator[pose_pb2.AlignStreamResponse]:
        """Align one photo, streaming every step, then the final result."""
        try:
            core = self.core
            session_id = _session_id(request.session_id, context)
            photo = conv.photo(request.image, request, "box", self.max_image_pixels)
            overrides = conv.align_overrides(request)
        except Exception as exc:
            _abort(context, exc)
            return
        yield from _stream_alignment(core, session_id, photo, overrides, context)

    @_unary
    def EstimateRelativeViewpoint(
        self, request: pose_pb2.EstimateRelativeViewpointRequest, context: Any
    ) -> Any:
        """How the camera must move so that ``frame`` looks like ``reference``."""
        core = self.core
        target = request.WhichOneof("target")
        session_id = category = None
        if target == "session_id" or (target is None and metadata_value(context, SESSION_HEADER)):
            session_id = _session_id(request.session_id, context)
        elif target == "category":
            category = request.category
        px = self.max_image_pixels
        frame = conv.photo(request.frame, request, "frame_box", px, "frame")
        reference = conv.photo(request.reference, request, "reference_box", px, "reference")
        result = core.relative_viewpoint(
            session_id,
            category,
            frame,
            reference,
            conv.optional_tolerance(request),
            conv.optional_iterations(request),
            cancelled=_gone(context),
        )
        return conv.relative_response(result)

    @_unary
    def TransferParts(self, request: pose_pb2.TransferPartsRequest, context: Any) -> Any:
        """Align (unless a viewpoint is given), then transfer the template's part labels."""
        core = self.core
        session_id = _session_id(request.session_id, context)
        photo = conv.photo(request.image, request, "box", self.max_image_pixels)
        vp = (
            conv.viewpoint_in(request.viewpoint, "viewpoint")
            if request.HasField("viewpoint")
            else None
        )
        result = core.transfer_parts(session_id, photo, vp, cancelled=_gone(context))
        return conv.parts_response(result)


def _session_id(field_value: str, context: grpc.ServicerContext) -> str:
    """The session id from the request field and/or the ``x-ispa-session`` header."""
    header = metadata_value(context, SESSION_HEADER)
    if header and field_value and header != field_value:
        raise InvalidRequest(f"session_id and the {SESSION_HEADER} header differ")
    session_id = field_value or header
    if not session_id:
        raise InvalidRequest("session_id is required")
    return session_id


def _gone(context: grpc.ServicerContext) -> Callable[[], bool]:
    """True once the caller cancelled or its deadline passed."""
    return lambda: not context.is_active()


_DONE = object()


def _stream_alignment(
    core: PoseCore,
    session_id: str,
    photo: Photo,
    overrides: AlignOverrides,
    context: grpc.ServicerContext,
) -> Iterator[pose_pb2.AlignStreamResponse]:
    """Run the loop on a helper thread and yield its steps as they arrive.

    The aligner reports steps through a callback, so it runs on its own thread while
    this generator (on the RPC thread) forwards them. When the caller leaves, the
    loop's ``cancelled`` check sees it before the next iteration.
    """
    events: queue.SimpleQueue[Any] = queue.SimpleQueue()
    left = threading.Event()

    def cancelled() -> bool:
        return left.is_set() or not context.is_active()

    def work() -> None:
        try:
            result = core.align(
                session_id, photo, overrides, cancelled=cancelled, on_step=events.put
            )
            events.put((_DONE, result))
        except BaseException as exc:
            events.put(exc)

    worker = threading.Thread(
        target=contextvars.copy_context().run, args=(work,), name="align-stream", daemon=True
    )
    worker.start()
    try:
        while True:
            item = events.get()
            if isinstance(item, AlignStep):
                yield pose_pb2.AlignStreamResponse(step=conv.step_msg(item))
            elif isinstance(item, tuple) and item[0] is _DONE:
                yield pose_pb2.AlignStreamResponse(result=conv.align_response(item[1]))
                return
            else:
                _abort(context, item)
                return
    finally:
        left.set()
