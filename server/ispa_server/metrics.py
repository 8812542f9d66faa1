"""Prometheus metrics: the series, the server interceptor, an instrumented runner.

Every series lives in a :class:`~prometheus_client.CollectorRegistry` passed in by the
caller (never the global one), so tests and several servers in one process do not share
counters.  Series (all prefixed ``ispa_``):

=====================================  =========  ==========================================
name                                   type       labels / meaning
=====================================  =========  ==========================================
``requests_total``                     counter    grpc_service, grpc_method, grpc_code
``request_duration_seconds``           histogram  grpc_service, grpc_method, grpc_code
``alignment_iterations``               histogram  iterations of each finished alignment
``alignment_reliability``              histogram  AlignResponse.reliability of each alignment
                                                  (a drop: photos unlike what the networks know)
``iterations_total``                   counter    refinement iterations run (all hypotheses)
``iterations_after_cancel_total``      counter    iterations that finished after the caller left
``alignments_cancelled_total``         counter    alignments stopped because the caller left
``render_seconds``                     histogram  one template render in the loop
``inference_seconds``                  histogram  network: one onnxruntime run
``inference_batch_size``               histogram  network: rows in one onnxruntime run
``active_sessions``                    gauge      sessions held by this replica
``session_evictions_total``            counter    reason: ``lru``, ``ttl``, ``failed``
``session_rebuilds_total``             counter    sessions rebuilt from their id
=====================================  =========  ==========================================
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import grpc
import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from ispa_pose.networks import Runner

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)
ITERATION_BUCKETS = (1, 2, 3, 4, 5, 6, 8, 10, 15, 20, 30, 50)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)
RELIABILITY_BUCKETS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


class ServerMetrics:
    """All of the server's series, registered in ``registry``."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        rpc = ["grpc_service", "grpc_method", "grpc_code"]
        self.requests = Counter(
            "ispa_requests", "RPCs handled, by method and status code.", rpc, registry=registry
        )
        self.request_seconds = Histogram(
            "ispa_request_duration_seconds",
            "Wall time of RPCs on the server, by method and status code.",
            rpc,
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.alignment_iterations = Histogram(
            "ispa_alignment_iterations",
            "Refinement iterations of each finished alignment (returned hypothesis).",
            buckets=ITERATION_BUCKETS,
            registry=registry,
        )
        self.alignment_reliability = Histogram(
            "ispa_alignment_reliability",
            "Estimated probability that an alignment's answer is right (AlignResponse.reliability;"
            " only model sets with a reliability model).",
            buckets=RELIABILITY_BUCKETS,
            registry=registry,
        )
        self.iterations = Counter(
            "ispa_iterations", "Refinement iterations run, all hypotheses.", registry=registry
        )
        self.iterations_after_cancel = Counter(
            "ispa_iterations_after_cancel",
            "Iterations that completed after the caller had cancelled or timed out.",
            registry=registry,
        )
        self.alignments_cancelled = Counter(
            "ispa_alignments_cancelled",
            "Alignments stopped early because the caller went away.",
            registry=registry,
        )
        self.render_seconds = Histogram(
            "ispa_render_seconds",
            "One template render inside the refinement loop.",
            buckets=STAGE_BUCKETS,
            registry=registry,
        )
        self.inference_seconds = Histogram(
            "ispa_inference_seconds",
            "One onnxruntime run, by network.",
            ["network"],
            buckets=STAGE_BUCKETS,
            registry=registry,
        )
        self.batch_size = Histogram(
            "ispa_inference_batch_size",
            "Rows (batch axis 0) of one onnxruntime run, by network.",
            ["network"],
            buckets=BATCH_BUCKETS,
            registry=registry,
        )
        self.active_sessions = Gauge(
            "ispa_active_sessions", "Sessions held by this replica.", registry=registry
        )
        self.evictions = Counter(
            "ispa_session_evictions",
            "Sessions closed by the server, by reason (lru, ttl, failed renderer).",
            ["reason"],
            registry=registry,
        )
        self.rebuilds = Counter(
            "ispa_session_rebuilds",
            "Sessions rebuilt from their id (expired, evicted or on another replica).",
            registry=registry,
        )

    def interceptor(self) -> MetricsInterceptor:
        """A server interceptor that counts and times every RPC."""
        return MetricsInterceptor(self)


class InstrumentedRunner:
    """A :class:`~ispa_pose.networks.Runner` that times every run and records its batch size."""

    def __init__(self, inner: Runner, metrics: ServerMetrics) -> None:
        self.inner = inner
        self._metrics = metrics

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run ``inner.run`` and record its duration and rows."""
        rows = next(iter(feeds.values())).shape[0] if feeds else 0
        t0 = time.perf_counter()
        try:
            return self.inner.run(name, feeds)
        finally:
            self._metrics.inference_seconds.labels(name).observe(time.perf_counter() - t0)
            self._metrics.batch_size.labels(name).observe(rows)


def split_method(full_method: str) -> tuple[str, str]:
    """``/pkg.Service/Method`` → (``pkg.Service``, ``Method``)."""
    _, _, rest = full_method.partition("/")
    service, _, method = rest.partition("/")
    return service or "unknown", method or full_method


class HandlerInterceptor(grpc.ServerInterceptor):
    """A server interceptor that wraps the handler of every known method (:meth:`wrap`);
    calls to unknown methods pass through untouched (grpc answers UNIMPLEMENTED)."""

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        return self.wrap(handler, handler_call_details)

    def wrap(
        self, handler: grpc.RpcMethodHandler, handler_call_details: grpc.HandlerCallDetails
    ) -> grpc.RpcMethodHandler:
        """The handler to serve the call with instead of ``handler``."""
        raise NotImplementedError


class MetricsInterceptor(HandlerInterceptor):
    """Counts and times every RPC by service, method and final status code."""

    def __init__(self, metrics: ServerMetrics) -> None:
        self._metrics = metrics

    def wrap(
        self, handler: grpc.RpcMethodHandler, handler_call_details: grpc.HandlerCallDetails
    ) -> grpc.RpcMethodHandler:
        """Wrap the method's handler so that it records its outcome."""
        service, method = split_method(handler_call_details.method)

        def record(start: float, code: grpc.StatusCode) -> None:
            labels = (service, method, code.name)
            self._metrics.requests.labels(*labels).inc()
            self._metrics.request_seconds.labels(*labels).observe(time.perf_counter() - start)

        unary, stream = status_observers(
            lambda _context: time.perf_counter(), record, inactive_is_cancelled=True
        )
        return wrap_handler(handler, unary, stream)


def final_code(context: grpc.ServicerContext, default: grpc.StatusCode) -> grpc.StatusCode:
    """The status a handler left on its context (``default`` when it set none)."""
    code = context.code() if hasattr(context, "code") else None
    return code if isinstance(code, grpc.StatusCode) else default


def status_observers(
    begin: Callable[[grpc.ServicerContext], Any],
    end: Callable[[Any, grpc.StatusCode], None],
    *,
    check: Callable[[Any, grpc.ServicerContext], None] | None = None,
    inactive_is_cancelled: bool = False,
) -> tuple[Callable, Callable]:
    """(unary, stream) behaviour wrappers for :func:`wrap_handler` that see every call end.

    Each runs ``state = begin(context)``, then ``check(request, context)`` (which may
    abort) and the behaviour, and finally ``end(state, code)`` with the call's final
    status code however it ended: the code the handler set, OK, UNKNOWN for an exception,
    CANCELLED for a stream the client dropped (and, with ``inactive_is_cancelled``, for
    one that finished after its client had gone).  ``begin`` may abort; ``end`` then
    does not run.
    """

    def unary(behavior: Callable) -> Callable:
        def wrapped(request: Any, context: grpc.ServicerContext) -> Any:
            state = begin(context)
            code = grpc.StatusCode.UNKNOWN
            try:
                if check is not None:
                    check(request, context)
                response = behavior(request, context)
                code = final_code(context, grpc.StatusCode.OK)
                return response
            except BaseException:
                code = final_code(context, grpc.StatusCode.UNKNOWN)
                raise
            finally:
                end(state, code)

        return wrapped

    def stream(behavior: Callable) -> Callable:
        def wrapped(request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
            state = begin(context)
            code = grpc.StatusCode.UNKNOWN
            try:
                if check is not None:
                    check(request, context)
                yield from behavior(request, context)
                code = final_code(context, grpc.StatusCode.OK)
            except GeneratorExit:
                code = grpc.StatusCode.CANCELLED
                raise
            except BaseException:
                code = final_code(context, grpc.StatusCode.UNKNOWN)
                raise
            finally:
                if inactive_is_cancelled and code is grpc.StatusCode.OK and not context.is_active():
                    code = grpc.StatusCode.CANCELLED
                end(state, code)

        return wrapped

    return unary, stream


def wrap_handler(
    handler: grpc.RpcMethodHandler,
    unary_response: Callable[[Callable], Callable],
    stream_response: Callable[[Callable], Callable],
) -> grpc.RpcMethodHandler:
    """Rebuild ``handler`` with its behaviour wrapped.

    ``unary_response(behavior)`` wraps behaviours returning one message,
    ``stream_response(behavior)`` those returning an iterator of messages.
    """
    kw = {
        "request_deserializer": handler.request_deserializer,
        "response_serializer": handler.response_serializer,
    }
    if handler.unary_unary is not None:
        return grpc.unary_unary_rpc_method_handler(unary_response(handler.unary_unary), **kw)
    if handler.unary_stream is not None:
        return grpc.unary_stream_rpc_method_handler(stream_response(handler.unary_stream), **kw)
    if handler.stream_unary is not None:
        return grpc.stream_unary_rpc_method_handler(unary_response(handler.stream_unary), **kw)
    if handler.stream_stream is not None:
        return grpc.stream_stream_rpc_method_handler(stream_response(handler.stream_stream), **kw)
    return handler
