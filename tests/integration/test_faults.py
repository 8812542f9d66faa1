"""Faults: failing and hanging renderers, failing inference, clients that vanish,
SIGTERM under load, kill -9 and restart.

For each fault the affected call must get a proper status (never a hang, never a
leaked detail), its session must be rebuilt or cleanly ended, other sessions must be
unaffected, and on SIGTERM no in-flight call may be lost.

In-process faults are injected through the server's public building blocks: the
loaded core's ``store`` is replaced by a :class:`SessionStore` whose factory wraps
each real renderer in a :class:`FaultyRenderer`, and ``core.aligner.runner`` (the
batching layer) or the batcher's ``inner`` runner is wrapped by a runner that raises
on demand. Process faults use ``ispa-server`` subprocesses
(:class:`ispa_lab.loadgen.ServerProcess`).
"""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import grpc
import numpy as np
import pytest
from conftest import (
    MODELS,
    TEMPLATES,
    HeldOutPhoto,
    RunningServer,
    png,
    running_server,
    test_settings,
)

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_lab.loadgen import ServerProcess, free_port, open_channel
from ispa_pose.rendering import TemplateRenderer, WatchedRenderer
from ispa_server.calls import SESSION_HEADER, request_id_var
from ispa_server.sessions import SessionSpec, SessionStore

C: TypeAlias = grpc.StatusCode
FAULTY_SIZE = 100
"""Sessions created with this image_size get renderers the tests can break."""


IMAGE = pose_pb2.Image(
    encoded=png(np.random.default_rng(5).integers(0, 256, (96, 128, 3), dtype=np.uint8))
)
BLACK = pose_pb2.Image(encoded=png(np.zeros((96, 128, 3), np.uint8)))


def create(stub: pose_pb2_grpc.PoseServiceStub, image_size: int | None = None) -> str:
    opts = pose_pb2.SessionOptions(max_iterations=2)
    if image_size is not None:
        opts.image_size = image_size
    req = pose_pb2.CreateSessionRequest(category="chair", options=opts)
    return stub.CreateSession(req, timeout=60).session_id


def align(
    stub: pose_pb2_grpc.PoseServiceStub,
    sid: str,
    *,
    iterations: int = 2,
    image: pose_pb2.Image = IMAGE,
    timeout: float = 60.0,
    request_id: str | None = None,
) -> pose_pb2.AlignResponse:
    md: list[tuple[str, str]] = [(SESSION_HEADER, sid)]
    if request_id:
        md.append(("x-request-id", request_id))
    req = pose_pb2.AlignRequest(
        session_id=sid, image=image, max_iterations=iterations, tau=pose_pb2.Tolerance()
    )
    return stub.Align(req, metadata=md, timeout=timeout)


def code_of(fn: Callable[[], Any]) -> C:
    try:
        fn()
    except grpc.RpcError as exc:
        return exc.code()
    return C.OK


def wait_for(predicate: Callable[[], bool], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


# --- in-process fault injection -------------------------------------------------------


class FaultyRenderer:
    """A real renderer whose frames can be made to fail or to block.

    ``broken`` makes every render raise; ``hang`` (an Event) makes renders block until
    it is cleared (at most ``hang_cap_s``) — a GPU or driver that stopped answering.
    """

    def __init__(self, inner: TemplateRenderer, hang_cap_s: float = 30.0) -> None:
        self.inner = inner
        self.broken = False
        self.hang = threading.Event()
        self.hanging = threading.Event()
        self.released = threading.Event()
        self.hang_cap_s = hang_cap_s

    def render(self, *args: Any, **kw: Any) -> Any:
        if self.broken:
            raise RuntimeError("injected: OpenGL context lost (secret /dev/dri detail)")
        if self.hang.is_set():
            self.hanging.set()
            self.released.wait(self.hang_cap_s)
        return self.inner.render(*args, **kw)

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


@dataclass
class Injector:
    """The renderers a server built since :func:`inject_renderers`, by session size."""

    built: list[tuple[SessionSpec, FaultyRenderer]] = field(default_factory=list)
    fail_builds: bool = False
    render_timeout_s: float = 30.0
    """Watchdog of the renderers built from now on (as the server's ``render_timeout_s``)."""

    def latest(self, size: int = FAULTY_SIZE) -> FaultyRenderer:
        return [r for s, r in self.built if s.options.image_size == size][-1]


@pytest.fixture(scope="module")
def fault_server() -> Iterator[RunningServer]:
    with running_server(test_settings(metrics_port=None, max_delay_ms=2.0)) as s:
        yield s


@pytest.fixture()
def injector(fault_server: RunningServer) -> Iterator[Injector]:
    """Swap the server's session store for one whose renderers can fail."""
    core = fault_server.app.core
    assert core is not None
    inj = Injector()

    def factory(spec: SessionSpec) -> WatchedRenderer:
        if inj.fail_builds and spec.options.image_size == FAULTY_SIZE:
            raise RuntimeError("injected: cannot create an OpenGL context")
        r = FaultyRenderer(
            TemplateRenderer(core.registry.get(spec.template_id), spec.options.image_size)
        )
        inj.built.append((spec, r))
        # As the server's own factory does (ISPA_RENDER_TIMEOUT_S), around the fault.
        return WatchedRenderer(r, inj.render_timeout_s)

    old = core.store
    core.store = SessionStore(factory, max_sessions=16, ttl_s=600.0)
    try:
        yield inj
    finally:
        for _, r in inj.built:
            r.released.set()
        core.store.close_all()
        core.store = old


@pytest.fixture()
def stub(fault_server: RunningServer) -> Iterator[pose_pb2_grpc.PoseServiceStub]:
    with open_channel(fault_server.target) as ch:
        yield pose_pb2_grpc.PoseServiceStub(ch)


def busy_neighbour(
    stub: pose_pb2_grpc.PoseServiceStub, sid: str, stop: threading.Event
) -> tuple[threading.Thread, list[C]]:
    """A healthy session aligning in a loop until ``stop``; returns its status codes."""
    codes: list[C] = []

    def loop() -> None:
        while not stop.is_set():
            codes.append(code_of(lambda: align(stub, sid, iterations=1)))

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t, codes


def test_failing_renderer_is_internal_and_spares_other_sessions(
    fault_server: RunningServer, injector: Injector, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    healthy = create(stub)
    victim = create(stub, FAULTY_SIZE)
    stop = threading.Event()
    t, codes = busy_neighbour(stub, healthy, stop)
    try:
        injector.latest().broken = True
        with pytest.raises(grpc.RpcError) as err:
            align(stub, victim)
        assert err.value.code() is C.INTERNAL
        assert "secret" not in err.value.details()
        assert "request id" in err.value.details()
        time.sleep(0.3)
    finally:
        stop.set()
        t.join(30)
    assert codes and set(codes) == {C.OK}, codes
    # The failed call took its session out of the store (and left nothing busy).
    assert victim not in fault_server.store
    assert healthy in fault_server.store


def test_session_whose_renderer_failed_is_rebuilt(
    fault_server: RunningServer, injector: Injector, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    victim = create(stub, FAULTY_SIZE)
    broken = injector.latest()
    broken.broken = True
    assert code_of(lambda: align(stub, victim)) is C.INTERNAL
    # The next call must not reuse the broken renderer: it rebuilds the session.
    assert align(stub, victim).iterations == 2
    assert injector.latest() is not broken and broken.inner.closed
    assert victim in fault_server.store


def test_failing_renderer_factory_leaves_no_session_behind(
    fault_server: RunningServer, injector: Injector, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    healthy = create(stub)
    injector.fail_builds = True
    before = len(fault_server.store)
    code = code_of(lambda: create(stub, FAULTY_SIZE))
    assert code in (C.INTERNAL, C.UNAVAILABLE), code
    assert len(fault_server.store) == before
    assert align(stub, healthy).iterations == 2
    injector.fail_builds = False
    sid = create(stub, FAULTY_SIZE)
    assert align(stub, sid).iterations == 2


def test_hanging_renderer_times_out_the_call_and_spares_other_sessions(
    fault_server: RunningServer, injector: Injector, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    healthy = create(stub)
    victim = create(stub, FAULTY_SIZE)
    r = injector.latest()
    r.hang.set()
    stop = threading.Event()
    t, codes = busy_neighbour(stub, healthy, stop)
    try:
        t0 = time.monotonic()
        assert code_of(lambda: align(stub, victim, timeout=1.5)) is C.DEADLINE_EXCEEDED
        assert time.monotonic() - t0 < 5
        assert r.hanging.is_set()
        time.sleep(0.5)  # the neighbour keeps aligning while the victim's render hangs
    finally:
        stop.set()
        t.join(30)
    assert codes and set(codes) == {C.OK}, codes
    cancelled = fault_server.sample("ispa_alignments_cancelled_total")
    r.hang.clear()
    r.released.set()  # the driver answers again: the loop notices its caller left
    assert wait_for(lambda: fault_server.sample("ispa_alignments_cancelled_total") > cancelled)
    r.released.clear()
    assert align(stub, victim).iterations == 2  # the session is usable again


def test_render_watchdog_fails_the_call_and_drops_the_session(
    fault_server: RunningServer, injector: Injector, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    injector.render_timeout_s = 1.0
    victim = create(stub, FAULTY_SIZE)
    stuck = injector.latest()
    stuck.hang.set()
    t0 = time.monotonic()
    with pytest.raises(grpc.RpcError) as err:
        align(stub, victim, timeout=30)
    # UNAVAILABLE within about the watchdog's second, long before the client's deadline.
    assert err.value.code() is C.UNAVAILABLE, err.value
    assert "took longer" in err.value.details()
    assert time.monotonic() - t0 < 10
    assert victim not in fault_server.store
    # A retry rebuilds the session with a fresh renderer while the old frame still hangs.
    assert align(stub, victim).iterations == 2
    assert injector.latest() is not stuck and not stuck.inner.closed
    stuck.released.set()  # the driver finally answers: the stuck renderer is closed
    assert wait_for(lambda: stuck.inner.closed)


class PoisonRunner:
    """Raises in the pose head for calls whose request id starts with ``poison``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if name == "pose" and request_id_var.get().startswith("poison"):
            raise RuntimeError("injected: onnxruntime failed (secret model path)")
        return self.inner.run(name, feeds)


def test_inference_error_is_internal_and_spares_other_sessions(
    fault_server: RunningServer, injector: Injector, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    core = fault_server.app.core
    assert core is not None
    healthy = create(stub)
    victim = create(stub)
    original = core.aligner.runner
    core.aligner.runner = PoisonRunner(original)
    stop = threading.Event()
    t, codes = busy_neighbour(stub, healthy, stop)
    try:
        for i in range(3):
            with pytest.raises(grpc.RpcError) as err:
                align(stub, victim, request_id=f"poison-{i}")
            assert err.value.code() is C.INTERNAL
            assert "secret" not in err.value.details() and f"poison-{i}" in err.value.details()
        assert align(stub, victim).iterations == 2  # the same session, a clean request
    finally:
        stop.set()
        t.join(30)
        core.aligner.runner = original
    assert codes and set(codes) == {C.OK}, codes


class BlackImageFails:
    """Below the batcher: an onnxruntime run fails when any row of ``image`` is constant."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        x = feeds.get("image")
        if x is not None and any(float(r.min()) == float(r.max()) for r in x):
            raise RuntimeError("injected: onnxruntime rejected a batch")
        return self.inner.run(name, feeds)


def test_inference_error_does_not_fail_the_calls_batched_with_it() -> None:
    # A long batching window puts both first network calls into one batch.
    settings = test_settings(metrics_port=None, max_batch=2, max_delay_ms=1000.0)
    with running_server(settings) as s, open_channel(s.target) as ch:
        core = s.app.core
        assert core is not None
        batcher = core.aligner.runner
        batcher.inner = BlackImageFails(batcher.inner)  # type: ignore[attr-defined]
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        good, bad = create(stub), create(stub)
        barrier = threading.Barrier(2)
        codes: dict[str, C] = {}

        def call(name: str, sid: str, image: pose_pb2.Image) -> None:
            barrier.wait(30)
            codes[name] = code_of(lambda: align(stub, sid, iterations=1, image=image))

        threads = [
            threading.Thread(target=call, args=("good", good, IMAGE)),
            threading.Thread(target=call, args=("bad", bad, BLACK)),
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert codes["bad"] is C.INTERNAL
        assert codes["good"] is C.OK, codes


def test_client_that_disappears_mid_stream_frees_its_session(
    fault_server: RunningServer, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    """The client process is killed (no cancel is sent: its TCP connection just dies)."""
    sid = create(stub)
    cancelled = fault_server.sample("ispa_alignments_cancelled_total")
    after_cancel = fault_server.sample("ispa_iterations_after_cancel_total")
    script = textwrap.dedent(
        f"""
        import sys, grpc
        from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
        ch = grpc.insecure_channel({fault_server.target!r})
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        img = pose_pb2.Image(encoded=bytes.fromhex({IMAGE.encoded.hex()!r}))
        req = pose_pb2.AlignRequest(session_id={sid!r}, image=img, max_iterations=50,
                                    tau=pose_pb2.Tolerance())
        for msg in stub.AlignStream(req, metadata=(({SESSION_HEADER!r}, {sid!r}),), timeout=120):
            print("step", flush=True)
        """
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "step"  # the stream is in flight
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert wait_for(lambda: fault_server.sample("ispa_alignments_cancelled_total") > cancelled), (
        "the server did not notice that the client vanished"
    )
    assert fault_server.sample("ispa_iterations_after_cancel_total") - after_cancel <= 1
    assert align(stub, sid).iterations == 2  # the session is free for the next call


# --- process faults ---------------------------------------------------------------------


def server_args(*extra: str) -> list[str]:
    return ["--models-dir", str(MODELS), "--templates-dir", str(TEMPLATES), *extra]


@dataclass
class StreamOutcome:
    started_before_signal: bool
    code: C
    result: bool
    started: bool = True  # a step arrived


def test_sigterm_under_load_loses_no_in_flight_call(heldout_chair: HeldOutPhoto) -> None:
    image = pose_pb2.Image(encoded=png(heldout_chair.rgb))
    with ServerProcess(server_args("--grace-period", "60", "--metrics-port", "0")) as srv:
        ch = open_channel(srv.target)
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        sids = [create(stub) for _ in range(8)]
        signalled = threading.Event()
        outcomes: list[StreamOutcome] = []
        lock = threading.Lock()

        def client(sid: str) -> None:
            req = pose_pb2.AlignRequest(
                session_id=sid, image=image, max_iterations=6, tau=pose_pb2.Tolerance()
            )
            while True:
                before = False
                got_result = False
                got_step = False
                code = C.OK
                try:
                    stream = stub.AlignStream(req, metadata=((SESSION_HEADER, sid),), timeout=120)
                    for msg in stream:
                        if msg.HasField("step") and msg.step.index == 0:
                            before = not signalled.is_set()
                        got_result = got_result or msg.HasField("result")
                        got_step = got_step or msg.HasField("step")
                except grpc.RpcError as exc:
                    code = exc.code()
                with lock:
                    outcomes.append(StreamOutcome(before, code, got_result, got_step))
                if code is not C.OK:
                    return

        threads = [threading.Thread(target=client, args=(sid,), daemon=True) for sid in sids]
        for t in threads:
            t.start()
        time.sleep(4.0)  # every client has a stream in flight
        signalled.set()
        rc = srv.terminate(timeout=90)
        for t in threads:
            t.join(30)
        ch.close()
        msgs = [d.get("msg") for d in srv.log_lines()]
    assert rc == 0
    assert "draining" in msgs and msgs[-1] == "stopped"
    in_flight = [o for o in outcomes if o.started_before_signal]
    assert len(in_flight) >= len(sids), outcomes  # each client had at least one
    lost = [o for o in in_flight if not (o.code is C.OK and o.result)]
    assert not lost, lost
    # A call made after the signal is refused (UNAVAILABLE) — or, when it reaches grpcio
    # in the instant its server starts shutting down, before a handler picked it up,
    # cancelled (grpc/grpc#41785; docs/deployment.md): never one that had started.
    late = [o for o in outcomes if not o.started_before_signal]
    assert {o.code for o in late} <= {C.OK, C.UNAVAILABLE, C.CANCELLED}, outcomes
    assert all(o.result for o in late if o.code is C.OK)
    assert not any(o.started for o in late if o.code is C.CANCELLED), outcomes
    print(f"SIGTERM under load: {len(in_flight)} in-flight streams all finished")


def retry_unavailable(fn: Callable[[], Any], timeout: float = 120.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return fn()
        except grpc.RpcError as exc:
            if exc.code() is not C.UNAVAILABLE or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_kill9_and_restart_clients_continue_their_sessions() -> None:
    port = free_port()
    args = server_args("--metrics-port", "0")
    first = ServerProcess(args, port=port).start()
    try:
        ch = open_channel(f"127.0.0.1:{port}")
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        sids = [create(stub) for _ in range(4)]
        before = {sid: align(stub, sid).viewpoint for sid in sids}
        in_flight: dict[str, Any] = {}

        def stream() -> None:
            req = pose_pb2.AlignRequest(
                session_id=sids[0], image=IMAGE, max_iterations=50, tau=pose_pb2.Tolerance()
            )
            try:
                for _ in stub.AlignStream(req, metadata=((SESSION_HEADER, sids[0]),), timeout=120):
                    in_flight["started"] = True
                in_flight["code"] = C.OK
            except grpc.RpcError as exc:
                in_flight["code"] = exc.code()

        t = threading.Thread(target=stream, daemon=True)
        t.start()
        assert wait_for(lambda: in_flight.get("started", False), 30)
        first.kill()  # SIGKILL: no drain, nothing saved
        t.join(30)
        assert in_flight["code"] is C.UNAVAILABLE, in_flight
        with ServerProcess(args, port=port) as second:
            after = {
                sid: retry_unavailable(functools.partial(align, stub, sid)).viewpoint
                for sid in sids
            }
            assert second.sample("ispa_session_rebuilds_total") == len(sids)
            assert second.sample("ispa_active_sessions") == len(sids)
        ch.close()
    finally:
        first.kill()
        first.__exit__()
    # Same session, same photo, same options: the rebuilt sessions give the same answers.
    for sid in sids:
        assert (after[sid].azimuth, after[sid].elevation) == pytest.approx(
            (before[sid].azimuth, before[sid].elevation), abs=1e-2
        )
