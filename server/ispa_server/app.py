"""Building, starting and stopping one server replica.

Life of a replica (:class:`IspaServer`)::

    start()   bind the gRPC port (and the metrics port); health NOT_SERVING,
              PoseService calls UNAVAILABLE
    load()    templates, ONNX models (sha256-checked), one renderer warm-up;
              then health SERVING
    stop()    health NOT_SERVING and new calls UNAVAILABLE, wait drain_delay_s,
              server.stop(grace_period_s) lets in-flight calls finish (they are
              cancelled after the grace period), then renderers and the batcher close

Health is reported for ``""`` and ``"ispa.pose.v1.PoseService"``. Reflection lists
the PoseService, health and reflection services.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable
from contextlib import nullcontext
from types import FrameType
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import CollectorRegistry, start_http_server

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_pose.model_set import ModelSet
from ispa_pose.networks import Runner
from ispa_pose.rendering import WatchedRenderer
from ispa_pose.templates import TemplateRegistry
from ispa_server.batching import BatchingRunner
from ispa_server.calls import CallContextInterceptor
from ispa_server.core import PoseCore
from ispa_server.heap import trim_heap
from ispa_server.images import configure_pillow
from ispa_server.metrics import InstrumentedRunner, ServerMetrics
from ispa_server.render_pool import RenderPool
from ispa_server.servicer import PoseServicer
from ispa_server.sessions import (
    Closeable,
    SessionSpec,
    SessionStore,
    StoreEvents,
    default_options,
)
from ispa_server.settings import ServerSettings

SERVICE_NAME = pose_pb2.DESCRIPTOR.services_by_name["PoseService"].full_name
HEALTH_NAMES = ("", SERVICE_NAME)

log = logging.getLogger("ispa_server.app")


class IspaServer:
    """One replica: gRPC server, health, reflection, metrics endpoint, sessions.

    Parameters
    ----------
    settings : ServerSettings
    registry : CollectorRegistry, optional
        Where the metrics live (a fresh registry when None; never the global one).

    Example
    -------
    >>> with IspaServer(ServerSettings(port=0, metrics_port=None)) as server:
    ...     print(server.port)
    """

    def __init__(self, settings: ServerSettings, registry: CollectorRegistry | None = None):
        self.settings = settings
        self.registry = registry if registry is not None else CollectorRegistry()
        self.metrics = ServerMetrics(self.registry)
        self.health = health.HealthServicer(experimental_non_blocking=True)
        self.servicer = PoseServicer(settings.max_image_pixels)
        self.port: int | None = None
        self.metrics_port: int | None = None
        self.core: PoseCore | None = None
        self._server: grpc.Server | None = None
        self._metrics_httpd: Any = None
        self._batcher: BatchingRunner | None = None
        self._render_pool: RenderPool | None = None
        self._stop_lock = threading.Lock()
        self._stopped = threading.Event()
        self._sweeper: threading.Thread | None = None
        self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)

    # --- life cycle --------------------------------------------------------------------

    def start(self, *, load: bool = True) -> IspaServer:
        """Bind and start serving (health NOT_SERVING); then :meth:`load` unless told not to."""
        s = self.settings
        options = [
            ("grpc.max_receive_message_length", s.max_message_bytes),
            ("grpc.max_send_message_length", s.max_message_bytes),
            ("grpc.so_reuseport", 0),
        ]
        token = s.token.get_secret_value() if s.token is not None else None
        server = grpc.server(
            _executor(s.max_workers),
            interceptors=[self.metrics.interceptor(), CallContextInterceptor(token)],
            options=options,
            maximum_concurrent_rpcs=s.max_concurrent_rpcs,
        )
        pose_pb2_grpc.add_PoseServiceServicer_to_server(self.servicer, server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server
        )
        address = f"{s.host}:{s.port}"
        if s.tls_cert is not None and s.tls_key is not None:
            creds = grpc.ssl_server_credentials([(s.tls_key.read_bytes(), s.tls_cert.read_bytes())])
            self.port = server.add_secure_port(address, creds)
        else:
            self.port = server.add_insecure_port(address)
        if not self.port:
            raise OSError(f"cannot bind gRPC port {address}")
        server.start()
        self._server = server
        if s.metrics_port is not None:
            self._metrics_httpd, _ = start_http_server(
                s.metrics_port, addr=s.metrics_host, registry=self.registry
            )
            self.metrics_port = int(self._metrics_httpd.server_port)
        log.info(
            "listening",
            extra={"port": self.port, "metrics_port": self.metrics_port, "tls": s.tls},
        )
        if load:
            self.load()
        return self

    def load(self) -> None:
        """Load templates and models, warm a renderer, then report SERVING.

        Raises ``ModelSetError``, ``RendererUnavailable`` or ``OSError`` when the replica
        cannot serve; health then stays NOT_SERVING.
        """
        s = self.settings
        t0 = time.perf_counter()
        configure_pillow(s.max_image_pixels)
        registry = TemplateRegistry.load(s.templates_dir)
        if not registry.templates:
            raise OSError(f"no templates in {s.templates_dir}")
        models = ModelSet.load(s.models_dir, threads=s.inference_threads, verify=s.verify_models)
        runner: Runner = InstrumentedRunner(models.networks, self.metrics)
        if s.batching:
            self._batcher = BatchingRunner(
                runner, max_batch=s.max_batch, max_delay_ms=s.max_delay_ms
            )
            runner = self._batcher
        aligner = models.aligner(runner)
        defaults = default_options(s, models.loop, models.manifest.input_size)
        # Templates are rendered exactly as the networks saw them in training.
        msaa = models.template_multisample
        build: Callable[[SessionSpec], Closeable]
        if s.render_workers > 0:
            pool = RenderPool(
                s.templates_dir, s.render_workers, timeout_s=s.render_timeout_s, multisample=msaa
            )
            self._render_pool = pool
            # One warm-up per worker proves that offscreen OpenGL works there.
            warmup_s = pool.warm_up(registry.templates[0].id, defaults.image_size)

            def build(spec: SessionSpec) -> Closeable:
                template = registry.get(spec.template_id)  # UnknownTemplate before any work
                return pool.renderer(template.id, spec.options.image_size)

        else:
            # One warm-up proves that offscreen OpenGL works before we claim to be SERVING.
            probe = models.template_renderer(registry.templates[0], defaults.image_size)
            warmup_s = probe.warmup_seconds
            probe.close()

            def build(spec: SessionSpec) -> Closeable:
                template = registry.get(spec.template_id)
                r = models.template_renderer(template, spec.options.image_size)
                if s.render_timeout_s is None:
                    return r
                return WatchedRenderer(r, s.render_timeout_s)

        m = self.metrics
        store = SessionStore(
            build,
            max_sessions=s.max_sessions,
            ttl_s=s.session_ttl_s,
            events=StoreEvents(
                on_evict=lambda reason: m.evictions.labels(reason).inc(),
                on_rebuild=m.rebuilds.inc,
                on_size=m.active_sessions.set,
            ),
        )
        self.core = PoseCore(
            registry,
            aligner,
            store,
            defaults,
            self.metrics,
            lazy_sessions=s.lazy_sessions,
            caller_scope=self._batcher.caller if self._batcher is not None else nullcontext,
        )
        self.servicer.attach(self.core)
        self._sweeper = threading.Thread(target=self._sweep, name="session-sweeper", daemon=True)
        self._sweeper.start()
        self._set_health(health_pb2.HealthCheckResponse.SERVING)
        log.info(
            "ready",
            extra={
                "templates": len(registry.templates),
                "models": str(s.models_dir),
                "batching": s.batching,
                "render_processes": s.render_workers,
                "template_multisample": msaa,
                "renderer_warmup_ms": round(warmup_s * 1000, 1),
                "load_ms": round((time.perf_counter() - t0) * 1000, 1),
            },
        )

    def stop(self, grace: float | None = None) -> None:
        """Drain and stop (idempotent; safe from a signal-handling thread).

        Parameters
        ----------
        grace : float, optional
            Seconds in-flight calls may still run; ``grace_period_s`` when None.
        """
        with self._stop_lock:
            if self._stopped.is_set():
                return
            grace = self.settings.grace_period_s if grace is None else grace
            log.info("draining", extra={"grace_s": grace})
            self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
            self.servicer.drain()
            if self.settings.drain_delay_s > 0:
                time.sleep(self.settings.drain_delay_s)
            if self._server is not None:
                self._server.stop(grace).wait()
            self._stopped.set()
            if self.core is not None:
                self.core.store.close_all()
            if self._batcher is not None:
                self._batcher.close()
            if self._render_pool is not None:
                self._render_pool.close()
            if self._metrics_httpd is not None:
                self._metrics_httpd.shutdown()
                self._metrics_httpd.server_close()
            log.info("stopped")

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the server has stopped; False on timeout."""
        return self._stopped.wait(timeout)

    def __enter__(self) -> IspaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- helpers -----------------------------------------------------------------------

    def _set_health(self, status: Any) -> None:
        for name in HEALTH_NAMES:
            self.health.set(name, status)

    def _sweep(self) -> None:
        """Expire idle sessions every ``period``; give memory back once sessions went away.

        Checked every second at most: closing many sessions (CloseSession, LRU, TTL,
        failures) leaves their freed memory in glibc's arenas until :func:`trim_heap`.
        """
        period = max(0.05, min(self.settings.session_ttl_s / 2, 30.0))
        tick = min(period, 1.0)
        next_sweep = time.monotonic() + period
        held = 0
        while not self._stopped.wait(tick):
            core = self.core
            if core is None:
                continue
            try:
                if time.monotonic() >= next_sweep:
                    core.store.sweep()
                    next_sweep = time.monotonic() + period
                now = len(core.store)
                if now < held:  # sessions went away (TTL, LRU, close, failure)
                    trim_heap()
                held = now
            except Exception:
                log.exception("session sweep failed")


def _executor(workers: int) -> Any:
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="rpc")


def install_signal_handlers(server: IspaServer) -> None:
    """Drain ``server`` on SIGTERM and SIGINT (from the main thread only)."""

    def handle(signum: int, frame: FrameType | None) -> None:
        log.info("signal received", extra={"signal": signal.Signals(signum).name})
        threading.Thread(target=server.stop, name="drain", daemon=False).start()

    signal.signal(signal.SIGTERM, handle)
    signal.signal(signal.SIGINT, handle)
