"""``ispa.pose.v1.PoseService``: the core it calls, and the thin gRPC servicer.

:class:`PoseCore` is transport-free: sessions, alignment, relative viewpoints, metrics.
:class:`PoseServicer` methods only convert the request, call the core and convert the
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
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from typing import Any, TypeVar

import grpc

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_server import converters as conv
from ispa_server.aligner import Aligner, AlignmentCancelled, AlignOptions, AlignResult, AlignStep
from ispa_server.aligner import Timings as AlignTimings
from ispa_server.calls import metadata_value, request_id_var
from ispa_server.errors import (
    InvalidRequest,
    NotReady,
    UnknownSession,
    status_for,
)
from ispa_server.geometry import Viewpoint, relative_delta
from ispa_server.metrics import ServerMetrics
from ispa_server.part_transfer import transfer_parts
from ispa_server.rendering import RenderFailed
from ispa_server.sessions import (
    Session,
    SessionOptions,
    SessionSpec,
    SessionStore,
    decode_session_id,
    encode_session_id,
)
from ispa_server.templates import Template, TemplateRegistry, UnknownTemplate

SESSION_HEADER = "x-ispa-session"
SHARED_NONCE = "category-default-00000"
"""Nonce of the per-category sessions EstimateRelativeViewpoint uses without a session."""

log = logging.getLogger("ispa_server.servicer")
T = TypeVar("T")


class PoseCore:
    """What the PoseService does, independent of gRPC.

    Parameters
    ----------
    registry : TemplateRegistry
    aligner : Aligner
    store : SessionStore
        Its factory builds a warmed renderer for a :class:`SessionSpec`.
    defaults : SessionOptions
        Options of sessions that do not choose their own.
    metrics : ServerMetrics
    lazy_sessions : bool
        CreateSession returns the id without building the session (the first call builds
        it; see ``ServerSettings.lazy_sessions``).
    """

    def __init__(
        self,
        registry: TemplateRegistry,
        aligner: Aligner,
        store: SessionStore,
        defaults: SessionOptions,
        metrics: ServerMetrics,
        *,
        lazy_sessions: bool = False,
    ) -> None:
        self.lazy_sessions = lazy_sessions
        self.registry = registry
        self.aligner = aligner
        self.store = store
        self.defaults = defaults
        self.metrics = metrics

    @contextmanager
    def _session(self, session_id: str, *, count_rebuild: bool = True) -> Iterator[Session]:
        """Hold a session for one call.

        The thread also registers with the inference batcher, when there is one (see
        :meth:`ispa_server.batching.BatchingRunner.caller`), and a renderer that fails
        takes its session with it: the session is dropped from the store (its renderer
        closed once no call uses it), so the next call with the id rebuilds a fresh one
        instead of reusing a broken OpenGL context.
        """
        caller = getattr(self.aligner.runner, "caller", None)
        with (
            self.store.acquire(session_id, count_rebuild=count_rebuild) as session,
            caller() if caller is not None else nullcontext(),
        ):
            try:
                yield session
            except RenderFailed:
                log.warning("renderer of session %s failed; dropping the session", session_id)
                self.store.discard(session)
                raise

    # --- templates and sessions --------------------------------------------------------

    def templates(self, category: str = "") -> list[tuple[Template, bool]]:
        """Templates (of ``category`` when given) with their is-default flag, sorted."""
        defaults = {c: self.registry.for_category(c).id for c in self.registry.categories}
        return [
            (t, defaults[t.category] == t.id)
            for t in sorted(self.registry.templates, key=lambda t: (t.category, t.id))
            if not category or t.category == category
        ]

    def resolve_template(self, category: str | None, template_id: str | None) -> Template:
        """The template named by exactly one of a category and a template id."""
        if category:
            return self.registry.for_category(category)
        if template_id:
            return self.registry.get(template_id)
        raise InvalidRequest("set exactly one of category and template_id")

    def create_session(self, template: Template, options: SessionOptions) -> str:
        """Open a session (warming its renderer, unless sessions are lazy) and return its id."""
        spec = SessionSpec(template.id, options)
        if self.lazy_sessions:
            return encode_session_id(spec)
        return self.store.create(spec)

    def close_session(self, session_id: str) -> None:
        """Drop a session from this replica; unknown (well-formed) ids are fine."""
        decode_session_id(session_id)
        self.store.close(session_id)

    def _session_template(self, session_id: str) -> tuple[SessionSpec, Template]:
        spec = decode_session_id(session_id)
        try:
            return spec, self.registry.get(spec.template_id)
        except UnknownTemplate:
            raise UnknownSession(
                f"session names template {spec.template_id!r}, which this server does not have"
            ) from None

    # --- alignment ---------------------------------------------------------------------

    def align(
        self,
        session_id: str,
        photo: conv.Photo,
        overrides: conv.AlignOverrides,
        *,
        cancelled: Callable[[], bool],
        on_step: Callable[[AlignStep], None] | None = None,
    ) -> conv.Alignment:
        """Align one photo in a session (rebuilding the session if this replica lacks it)."""
        t0 = time.perf_counter()
        spec, template = self._session_template(session_id)
        with self._session(session_id) as session:
            opts = self._options(spec.options, overrides.tau, overrides.max_iterations)
            opts = replace(opts, start=overrides.start)
            pf = self.aligner.photo_features(photo.rgb, photo.box)
            result = self._run(session.renderer, pf, opts, cancelled, on_step)
            silhouette = None
            if overrides.return_silhouette:
                silhouette = self.aligner.silhouette(session.renderer, result.viewpoint, pf)
        total_ms = (time.perf_counter() - t0) * 1000 + photo.decode_ms
        result = replace(result, timings=_request_timings(result, pf.ms, photo.decode_ms, total_ms))
        return conv.Alignment(result=result, template_id=template.id, silhouette=silhouette)

    def relative_viewpoint(
        self,
        session_id: str | None,
        category: str | None,
        frame: conv.Photo,
        reference: conv.Photo,
        tau: conv.Tau | None,
        max_iterations: int | None,
        *,
        cancelled: Callable[[], bool],
    ) -> conv.RelativeResult:
        """Align both images against one template and return reference − frame."""
        t0 = time.perf_counter()
        shared = not session_id
        if session_id:
            spec, template = self._session_template(session_id)
        elif category:
            template = self.registry.for_category(category)
            spec = SessionSpec(template.id, self.defaults)
            session_id = encode_session_id(spec, SHARED_NONCE)
        else:
            raise InvalidRequest("set exactly one of session_id and category")
        opts = self._options(spec.options, tau, max_iterations)
        results: list[AlignResult] = []
        with self._session(session_id, count_rebuild=not shared) as session:
            for photo in (frame, reference):
                pf = self.aligner.photo_features(photo.rgb, photo.box)
                r = self._run(session.renderer, pf, opts, cancelled, None)
                total_ms = r.timings.total_ms + photo.decode_ms
                timings = _request_timings(r, pf.ms, photo.decode_ms, total_ms)
                results.append(replace(r, timings=timings))
        vf, vr = results[0].viewpoint, results[1].viewpoint
        delta = relative_delta(vf, vr, template.symmetry)
        aligned = all(abs(d) < t for d, t in zip(delta, opts.tau, strict=True))
        timings = _sum_timings(results[0].timings, results[1].timings, t0)
        return conv.RelativeResult(delta, vf, vr, aligned, timings)

    def transfer_parts(
        self,
        session_id: str,
        photo: conv.Photo,
        viewpoint: Viewpoint | None,
        *,
        cancelled: Callable[[], bool],
    ) -> conv.PartTransfer:
        """Align (session defaults) unless ``viewpoint`` is given, then transfer part labels."""
        t0 = time.perf_counter()
        spec, template = self._session_template(session_id)
        with self._session(session_id) as session:
            pf = self.aligner.photo_features(photo.rgb, photo.box)
            t = AlignTimings()
            if viewpoint is None:
                opts = self._options(spec.options, None, None)
                aligned = self._run(session.renderer, pf, opts, cancelled, None)
                viewpoint, t = aligned.viewpoint, aligned.timings
            if cancelled():
                raise AlignmentCancelled()
            parts = transfer_parts(
                self.aligner, session.renderer, photo.rgb, pf, viewpoint, len(template.part_names)
            )
        timings = AlignTimings(
            decode_ms=photo.decode_ms,
            features_ms=pf.ms,
            coarse_ms=t.coarse_ms,
            render_ms=t.render_ms + parts.render_ms,
            inference_ms=max(t.features_ms - pf.ms, 0.0) + t.inference_ms + parts.inference_ms,
            total_ms=(time.perf_counter() - t0) * 1000 + photo.decode_ms,
        )
        return conv.PartTransfer(parts.labels, template.part_names, viewpoint, timings)

    def _options(
        self, session: SessionOptions, tau: conv.Tau | None, max_iterations: int | None
    ) -> AlignOptions:
        opts = AlignOptions(
            tau=tau if tau is not None else session.tau,
            max_iterations=max_iterations if max_iterations is not None else session.max_iterations,
            hypotheses=session.coarse_hypotheses,
        )
        opts.validate()
        return opts

    def _run(
        self,
        renderer: Any,
        pf: Any,
        opts: AlignOptions,
        cancelled: Callable[[], bool],
        on_step: Callable[[AlignStep], None] | None,
    ) -> AlignResult:
        m = self.metrics

        def step(s: AlignStep) -> None:
            m.iterations.inc()
            m.render_seconds.observe(s.timings.render_ms / 1000.0)
            if cancelled():
                m.iterations_after_cancel.inc()
            if on_step is not None:
                on_step(s)

        try:
            result = self.aligner.align_features(
                renderer, pf, opts, on_step=step, cancelled=cancelled
            )
        except AlignmentCancelled:
            m.alignments_cancelled.inc()
            raise
        m.alignment_iterations.observe(result.iterations)
        return result


def _request_timings(
    r: AlignResult, photo_ms: float, decode_ms: float, total_ms: float
) -> AlignTimings:
    """The aligner's timings in the proto's meaning (features = the photo's, once)."""
    t = r.timings
    return AlignTimings(
        decode_ms=decode_ms,
        features_ms=photo_ms,
        coarse_ms=t.coarse_ms,
        render_ms=t.render_ms,
        inference_ms=max(t.features_ms - photo_ms, 0.0) + t.inference_ms,
        total_ms=total_ms,
    )


def _sum_timings(a: AlignTimings, b: AlignTimings, t0: float) -> AlignTimings:
    return AlignTimings(
        decode_ms=a.decode_ms + b.decode_ms,
        features_ms=a.features_ms + b.features_ms,
        coarse_ms=a.coarse_ms + b.coarse_ms,
        render_ms=a.render_ms + b.render_ms,
        inference_ms=a.inference_ms + b.inference_ms,
        total_ms=(time.perf_counter() - t0) * 1000 + a.decode_ms + b.decode_ms,
    )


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
    photo: conv.Photo,
    overrides: conv.AlignOverrides,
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
