"""What the PoseService does, independent of the transport (no protobuf, no servicer).

:class:`PoseCore` holds the templates, the aligner and the session store and answers
the service's calls in domain types (:class:`Photo` and :class:`AlignOverrides` in,
:class:`Alignment`, :class:`RelativeResult` and :class:`PartTransfer` out);
:mod:`ispa_server.converters` maps them to and from ``ispa.pose.v1`` messages and
:mod:`ispa_server.servicer` adapts gRPC to it (how sessions behave across replicas is
described there).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ispa_pose.aligner import (
    Aligner,
    AlignmentCancelled,
    AlignOptions,
    AlignResult,
    AlignStep,
    Timings,
)
from ispa_pose.geometry import Viewpoint, relative_delta
from ispa_pose.part_transfer import transfer_parts
from ispa_pose.preprocess import Box
from ispa_pose.rendering import RenderFailed
from ispa_pose.templates import Template, TemplateRegistry, UnknownTemplate
from ispa_server.errors import InvalidRequest, UnknownSession
from ispa_server.metrics import ServerMetrics
from ispa_server.sessions import (
    Session,
    SessionOptions,
    SessionSpec,
    SessionStore,
    decode_session_id,
    encode_session_id,
)

SHARED_NONCE = "category-default-00000"
"""Nonce of the per-category sessions EstimateRelativeViewpoint uses without a session."""

log = logging.getLogger("ispa_server.core")

Tau = tuple[float, float, float]


@dataclass(frozen=True)
class Photo:
    """A decoded input image with its optional box.

    Attributes
    ----------
    rgb : (H, W, 3) uint8
    box : Box or None
        Object box in the image's pixels; None = the whole image.
    decode_ms : float
        Time spent decoding.
    """

    rgb: np.ndarray
    box: Box | None
    decode_ms: float


@dataclass(frozen=True)
class AlignOverrides:
    """Per-request alignment settings; None = the session's default."""

    tau: Tau | None = None
    max_iterations: int | None = None
    start: Viewpoint | None = None
    return_silhouette: bool = False


@dataclass(frozen=True)
class Alignment:
    """What the core returns for one Align call."""

    result: AlignResult
    template_id: str
    silhouette: np.ndarray | None = None
    reliability: float | None = None
    """P(the answer is right) by the model set's reliability model; None: it has none."""
    reliability_criterion_deg: float | None = None
    """What the reliability counts as right (degrees); None with ``reliability``."""


@dataclass(frozen=True)
class RelativeResult:
    """What the core returns for one EstimateRelativeViewpoint call."""

    delta: Tau
    frame: Viewpoint
    reference: Viewpoint
    aligned: bool
    timings: Timings


@dataclass(frozen=True)
class PartTransfer:
    """What the core returns for one TransferParts call.

    Attributes
    ----------
    labels : (H, W) uint8
        0 background, i = ``part_names[i-1]``, in the input image's pixels.
    part_names : tuple of str
    viewpoint : Viewpoint
        The viewpoint the labels were transferred from.
    timings : Timings
    """

    labels: np.ndarray
    part_names: tuple[str, ...]
    viewpoint: Viewpoint
    timings: Timings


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
    caller_scope : callable returning a context manager
        Entered around every call that runs the networks several times: the inference
        batcher's :meth:`~ispa_server.batching.BatchingRunner.caller` when there is one
        (so that it knows when every caller is waiting on it), a no-op otherwise.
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
        caller_scope: Callable[[], AbstractContextManager[object]] = nullcontext,
    ) -> None:
        self.lazy_sessions = lazy_sessions
        self.caller_scope = caller_scope
        self.registry = registry
        self.aligner = aligner
        self.store = store
        self.defaults = defaults
        self.metrics = metrics

    @contextmanager
    def _session(
        self, session_id: str, spec: SessionSpec, *, count_rebuild: bool = True
    ) -> Iterator[Session]:
        """Hold a session for one call (``spec``: its id decoded, once per call).

        The thread also enters :attr:`caller_scope` (it registers with the inference
        batcher, when there is one), and a renderer that fails
        takes its session with it: the session is dropped from the store (its renderer
        closed once no call uses it), so the next call with the id rebuilds a fresh one
        instead of reusing a broken OpenGL context.
        """
        with (
            self.store.acquire(session_id, spec=spec, count_rebuild=count_rebuild) as session,
            self.caller_scope(),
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
        photo: Photo,
        overrides: AlignOverrides,
        *,
        cancelled: Callable[[], bool],
        on_step: Callable[[AlignStep], None] | None = None,
    ) -> Alignment:
        """Align one photo in a session (rebuilding the session if this replica lacks it)."""
        t0 = time.perf_counter()
        spec, template = self._session_template(session_id)
        with self._session(session_id, spec) as session:
            opts = self._options(spec.options, overrides.tau, overrides.max_iterations)
            opts = replace(opts, start=overrides.start)
            pf = self.aligner.photo_features(photo.rgb, photo.box)
            result = self._run(session.renderer, pf, opts, cancelled, on_step)
            reliability = self.aligner.reliability(pf, result, template.symmetry)
            if reliability is not None:
                self.metrics.alignment_reliability.observe(reliability)
            silhouette = None
            if overrides.return_silhouette:
                silhouette = self.aligner.silhouette(session.renderer, result.viewpoint, pf)
        total_ms = (time.perf_counter() - t0) * 1000 + photo.decode_ms
        timings = for_request(result.timings, pf.ms, photo.decode_ms, total_ms)
        result = replace(result, timings=timings)
        model = self.aligner.reliability_model
        return Alignment(
            result=result,
            template_id=template.id,
            silhouette=silhouette,
            reliability=reliability,
            reliability_criterion_deg=None
            if reliability is None or model is None
            else model.criterion_deg,
        )

    def relative_viewpoint(
        self,
        session_id: str | None,
        category: str | None,
        frame: Photo,
        reference: Photo,
        tau: Tau | None,
        max_iterations: int | None,
        *,
        cancelled: Callable[[], bool],
    ) -> RelativeResult:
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
        with self._session(session_id, spec, count_rebuild=not shared) as session:
            for photo in (frame, reference):
                pf = self.aligner.photo_features(photo.rgb, photo.box)
                r = self._run(session.renderer, pf, opts, cancelled, None)
                total_ms = r.timings.total_ms + photo.decode_ms
                timings = for_request(r.timings, pf.ms, photo.decode_ms, total_ms)
                results.append(replace(r, timings=timings))
        vf, vr = results[0].viewpoint, results[1].viewpoint
        delta = relative_delta(vf, vr, template.symmetry)
        aligned = all(abs(d) < t for d, t in zip(delta, opts.tau, strict=True))
        decode_ms = frame.decode_ms + reference.decode_ms
        total_ms = (time.perf_counter() - t0) * 1000 + decode_ms
        timings = results[0].timings.merged(results[1].timings, total_ms=total_ms)
        return RelativeResult(delta, vf, vr, aligned, timings)

    def transfer_parts(
        self,
        session_id: str,
        photo: Photo,
        viewpoint: Viewpoint | None,
        *,
        cancelled: Callable[[], bool],
    ) -> PartTransfer:
        """Align (session defaults) unless ``viewpoint`` is given, then transfer part labels."""
        t0 = time.perf_counter()
        spec, template = self._session_template(session_id)
        with self._session(session_id, spec) as session:
            pf = self.aligner.photo_features(photo.rgb, photo.box)
            aligned = Timings()
            if viewpoint is None:
                opts = self._options(spec.options, None, None)
                result = self._run(session.renderer, pf, opts, cancelled, None)
                viewpoint, aligned = result.viewpoint, result.timings
            if cancelled():
                raise AlignmentCancelled()
            parts = transfer_parts(
                self.aligner, session.renderer, photo.rgb, pf, viewpoint, len(template.part_names)
            )
        timings = for_request(aligned, pf.ms, photo.decode_ms, 0.0).merged(
            Timings(render_ms=parts.render_ms, inference_ms=parts.inference_ms),
            total_ms=(time.perf_counter() - t0) * 1000 + photo.decode_ms,
        )
        return PartTransfer(parts.labels, template.part_names, viewpoint, timings)

    def _options(
        self, session: SessionOptions, tau: Tau | None, max_iterations: int | None
    ) -> AlignOptions:
        opts = AlignOptions.from_loop(session.loop)
        if tau is not None:
            opts = replace(opts, tau=tau)
        if max_iterations is not None:
            opts = replace(opts, max_iterations=max_iterations)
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


def for_request(t: Timings, photo_ms: float, decode_ms: float, total_ms: float) -> Timings:
    """An aligner's timings in the proto's meaning: features = the photo's, once.

    The aligner counts every correspondence run under ``features_ms``; a request reports
    the photo's own (``photo_ms``) there and the rest (the renders') as inference.
    """
    return replace(
        t,
        decode_ms=decode_ms,
        features_ms=photo_ms,
        inference_ms=max(t.features_ms - photo_ms, 0.0) + t.inference_ms,
        total_ms=total_ms,
    )
