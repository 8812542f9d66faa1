"""Renderers in worker processes (``ISPA_RENDER_PROCESSES``): same answers, real isolation.

A server with two render workers must align exactly like one that renders in-process,
and a worker that dies (SIGKILL) or stops answering (SIGSTOP, past the render timeout)
must cost only the calls that were using it: they fail with a proper status, the
worker is replaced, their sessions are rebuilt on the next call, and sessions on the
other worker never notice.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator

import grpc
import numpy as np
import pytest
from conftest import REPO, RunningServer, running_server, test_settings

from ispa_client import IspaError, PoseClient, RetryPolicy, Session
from ispa_pose.geometry import Viewpoint
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import TemplateRegistry
from ispa_server.render_pool import RemoteRenderer, RenderPool

IMAGE = np.random.default_rng(3).integers(0, 256, (120, 160, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def pool_server() -> Iterator[RunningServer]:
    settings = test_settings(render_processes=2, render_timeout_s=2.0, metrics_port=None)
    with running_server(settings) as s:
        yield s


def _renderer(server: RunningServer, session_id: str) -> RemoteRenderer:
    with server.store.acquire(session_id) as session:
        r = session.renderer
    assert isinstance(r, RemoteRenderer)
    return r


def _worker_pid(server: RunningServer, session_id: str) -> int:
    pid = _renderer(server, session_id)._worker.pid
    assert pid is not None
    return pid


def test_pool_aligns_like_in_process_rendering(pool_server: RunningServer) -> None:
    with running_server(test_settings(metrics_port=None)) as plain:
        answers = []
        for server in (pool_server, plain):
            with PoseClient(server.target, timeout=60) as client:
                r = client.session("chair", max_iterations=3).align(IMAGE)
                answers.append((r.viewpoint.azimuth, r.viewpoint.elevation, r.viewpoint.tilt))
    np.testing.assert_allclose(answers[0], answers[1], atol=0.05)


def test_workers_render_templates_with_the_pools_multisample() -> None:
    template = TemplateRegistry.load(REPO / "templates").for_category("chair")
    vp = Viewpoint(35.0, 20.0, 0.0)
    local = {}
    for samples in (0, 4):
        with TemplateRenderer(template, 96, multisample=samples) as r:
            local[samples] = r.render(vp).rgb
    assert not np.array_equal(local[0], local[4])
    for samples in (0, 4):
        pool = RenderPool(REPO / "templates", 1, multisample=samples)
        try:
            remote = pool.renderer(template.id, 96)
            np.testing.assert_array_equal(remote.render(vp).rgb, local[samples])
            remote.close()
        finally:
            pool.close()


def test_sessions_spread_over_workers(pool_server: RunningServer) -> None:
    with PoseClient(pool_server.target, timeout=60) as client:
        sessions = [client.session("sofa", max_iterations=1) for _ in range(4)]
        for s in sessions:
            s.align(IMAGE)
        pids = {_worker_pid(pool_server, s.session_id) for s in sessions}
        for s in sessions:
            s.close()
    assert pids == set(pool_server.app._render_pool.pids)


def _two_sessions_on_two_workers(
    server: RunningServer, client: PoseClient, category: str
) -> tuple[Session, Session, int]:
    """Two aligned sessions, each on its own worker, and the first one's worker pid."""
    a, b = (client.session(category, max_iterations=1) for _ in range(2))
    a.align(IMAGE)
    b.align(IMAGE)
    pid_a = _worker_pid(server, a.session_id)
    assert pid_a != _worker_pid(server, b.session_id)
    return a, b, pid_a


def test_killed_worker_costs_its_calls_only(pool_server: RunningServer) -> None:
    with PoseClient(pool_server.target, timeout=60, retries=RetryPolicy(max_attempts=1)) as client:
        a, b, pid_a = _two_sessions_on_two_workers(pool_server, client, "chair")
        os.kill(pid_a, signal.SIGKILL)
        with pytest.raises(IspaError) as err:
            a.align(IMAGE)
        assert err.value.code is grpc.StatusCode.INTERNAL
        assert a.session_id not in pool_server.store  # dropped with its renderer
        assert b.align(IMAGE).iterations == 1  # the other worker never noticed
        assert a.align(IMAGE).iterations == 1  # rebuilt on the replacement worker
        assert _worker_pid(pool_server, a.session_id) != pid_a
        assert pid_a not in pool_server.app._render_pool.pids


def test_hung_worker_is_replaced_after_the_render_timeout(pool_server: RunningServer) -> None:
    with PoseClient(pool_server.target, timeout=60, retries=RetryPolicy(max_attempts=1)) as client:
        a, b, pid_a = _two_sessions_on_two_workers(pool_server, client, "bed")
        os.kill(pid_a, signal.SIGSTOP)  # a driver that stops answering
        try:
            t0 = time.monotonic()
            with pytest.raises(IspaError) as err:
                a.align(IMAGE)
            assert err.value.code is grpc.StatusCode.UNAVAILABLE
            assert time.monotonic() - t0 < 30
            assert b.align(IMAGE).iterations == 1
            assert a.align(IMAGE).iterations == 1  # rebuilt on a fresh worker
        finally:
            try:
                os.kill(pid_a, signal.SIGCONT)
            except ProcessLookupError:
                pass  # replaced: the pool killed it
        assert pid_a not in pool_server.app._render_pool.pids


def test_workers_exit_with_the_server() -> None:
    with running_server(test_settings(render_processes=1, metrics_port=None)) as s:
        pids = list(s.app._render_pool.pids)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_closed_pool_fails_renders_without_respawning() -> None:
    from conftest import TEMPLATES

    from ispa_pose.geometry import Viewpoint
    from ispa_pose.rendering import RenderFailed

    pool = RenderPool(TEMPLATES, 1, timeout_s=30)
    r = pool.renderer("chair-chair", 96)
    frame = r.render(Viewpoint(30, 10, 0))
    assert frame.rgb.shape == (96, 96, 3) and frame.alpha.max() == 1.0
    (pid,) = pool.pids
    pool.close()
    with pytest.raises(RenderFailed):
        r.render(Viewpoint(30, 10, 0))
    r.close()  # closing after the pool is harmless
    assert not _alive(pid) and pool.pids == [pid]  # nothing was started again
