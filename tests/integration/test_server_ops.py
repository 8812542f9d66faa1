"""Operations: health across start and drain, SIGTERM, cancellation, deadlines, reflection."""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from conftest import MODELS, REPO, TEMPLATES, RunningServer, png, running_server, test_settings
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpcurl import find_grpcurl, grpcurl

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_lab.loadgen import server_command
from ispa_server.calls import SESSION_HEADER

SERVICE = "ispa.pose.v1.PoseService"
SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


IMAGE = pose_pb2.Image(
    encoded=png(np.random.default_rng(2).integers(0, 256, (96, 128, 3), dtype=np.uint8))
)


def health_of(channel: grpc.Channel) -> tuple[int, int]:
    stub = health_pb2_grpc.HealthStub(channel)
    return tuple(  # type: ignore[return-value]
        stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=5).status
        for name in ("", SERVICE)
    )


def long_stream(stub: pose_pb2_grpc.PoseServiceStub, sid: str, iterations: int = 50):
    req = pose_pb2.AlignRequest(
        session_id=sid, image=IMAGE, max_iterations=iterations, tau=pose_pb2.Tolerance()
    )
    return stub.AlignStream(req, metadata=((SESSION_HEADER, sid),), timeout=60)


def new_session(stub: pose_pb2_grpc.PoseServiceStub) -> str:
    return stub.CreateSession(
        pose_pb2.CreateSessionRequest(category="chair"), timeout=30
    ).session_id


def test_health_not_serving_then_serving_then_not_serving_while_draining() -> None:
    settings = test_settings(drain_delay_s=1.0, grace_period_s=10.0, metrics_port=None)
    with running_server(settings, load=False) as s:
        with grpc.insecure_channel(s.target) as ch:
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            assert health_of(ch) == (NOT_SERVING, NOT_SERVING)
            with pytest.raises(grpc.RpcError) as err:
                stub.ListTemplates(pose_pb2.ListTemplatesRequest(), timeout=5)
            assert err.value.code() is grpc.StatusCode.UNAVAILABLE

            s.app.load()
            assert health_of(ch) == (SERVING, SERVING)

            sid = new_session(stub)
            stream = long_stream(stub, sid, iterations=6)
            first = next(stream)  # a call is in flight
            stopper = threading.Thread(target=s.app.stop)  # grace_period_s from settings
            stopper.start()
            time.sleep(0.2)
            assert health_of(ch) == (NOT_SERVING, NOT_SERVING)  # during the drain delay
            with pytest.raises(grpc.RpcError) as err:
                stub.ListTemplates(pose_pb2.ListTemplatesRequest(), timeout=5)
            assert err.value.code() is grpc.StatusCode.UNAVAILABLE
            rest = list(stream)  # the in-flight call finishes normally
            stopper.join(15)
            assert not stopper.is_alive()
    assert first.step.index == 0 and rest[-1].result.iterations == 6
    assert len(s.store) == 0  # renderers closed after the drain


def test_cancelled_stream_stops_the_server_loop(
    server: RunningServer, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    sid = new_session(stub)
    cancelled_before = server.sample("ispa_alignments_cancelled_total")
    iterations_before = server.sample("ispa_iterations_total")
    after_before = server.sample("ispa_iterations_after_cancel_total")
    stream = long_stream(stub, sid, iterations=50)
    next(stream)
    stream.cancel()
    deadline = time.monotonic() + 10
    while server.sample("ispa_alignments_cancelled_total") == cancelled_before:
        assert time.monotonic() < deadline, "the server loop did not notice the cancellation"
        time.sleep(0.02)
    ran = server.sample("ispa_iterations_total") - iterations_before
    time.sleep(0.5)  # nothing keeps running for the caller who left
    assert server.sample("ispa_iterations_total") - iterations_before == ran
    assert ran <= 3, f"{ran} of 50 iterations ran"
    assert server.sample("ispa_iterations_after_cancel_total") - after_before <= 1
    print(f"cancelled after the first step: {ran:.0f} of 50 iterations ran on the server")


def test_deadline_stops_a_unary_alignment(
    server: RunningServer, stub: pose_pb2_grpc.PoseServiceStub
) -> None:
    sid = new_session(stub)
    cancelled_before = server.sample("ispa_alignments_cancelled_total")
    iterations_before = server.sample("ispa_iterations_total")
    req = pose_pb2.AlignRequest(
        session_id=sid, image=IMAGE, max_iterations=50, tau=pose_pb2.Tolerance()
    )
    with pytest.raises(grpc.RpcError) as err:
        stub.Align(req, metadata=((SESSION_HEADER, sid),), timeout=0.4)
    assert err.value.code() is grpc.StatusCode.DEADLINE_EXCEEDED
    deadline = time.monotonic() + 10
    while server.sample("ispa_alignments_cancelled_total") == cancelled_before:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert server.sample("ispa_iterations_total") - iterations_before < 50


def test_reflection_lists_the_services(server: RunningServer) -> None:
    binary = find_grpcurl()
    if binary is None:
        pytest.skip("no grpcurl (see tests/integration/grpcurl.py)")
    listed = grpcurl(binary, "-plaintext", server.target, "list").split()
    assert {SERVICE, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"} <= set(
        listed
    )
    described = grpcurl(binary, "-plaintext", server.target, "describe", SERVICE)
    assert "rpc Align" in described and "rpc AlignStream" in described


def test_grpcurl_align_from_the_shell(server: RunningServer) -> None:
    """The docs/server.md example: CreateSession, then Align with a base64 image."""
    binary = find_grpcurl()
    if binary is None:
        pytest.skip("no grpcurl (see tests/integration/grpcurl.py)")
    created = json.loads(
        grpcurl(
            binary,
            "-plaintext",
            server.target,
            f"{SERVICE}/CreateSession",
            data={"category": "chair", "options": {"max_iterations": 2}},
        )
    )
    sid = created["session_id"]  # grpcurl prints the proto field names
    request = {
        "session_id": sid,
        "image": {"encoded": base64.b64encode(IMAGE.encoded).decode()},
        "box": {"x0": 10, "y0": 5, "x1": 120, "y1": 90},
        "max_iterations": 2,
    }
    resp = json.loads(
        grpcurl(
            binary,
            "-plaintext",
            "-H",
            f"x-ispa-session: {sid}",
            server.target,
            f"{SERVICE}/Align",
            data=request,
        )
    )
    assert 1 <= resp["iterations"] <= 2 and resp["viewpoint"]["distance"] > 0
    assert resp["template_id"].startswith("chair")


def test_sigterm_drains_and_exits_cleanly(tmp_path: Path) -> None:
    """``ispa-server`` as a process: JSON logs, SERVING, then SIGTERM → exit 0."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(str(REPO / p) for p in ("server", "client", "export")),
        "ISPA_MAX_SESSIONS": "2",
    }
    cmd = server_command(
        0,
        "--no-metrics",
        "--models-dir",
        str(MODELS),
        "--templates-dir",
        str(TEMPLATES),
        "--grace-period",
        "2",
        "--inference-threads",
        "1",
    )
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    lines: list[dict] = []
    try:
        assert proc.stderr is not None
        port = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            doc = json.loads(line)  # every log line is one JSON object
            lines.append(doc)
            if doc["msg"] == "listening":
                port = doc["port"]
            if doc["msg"] == "ready":
                break
        assert port and lines[-1]["msg"] == "ready", lines
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            assert health_of(ch) == (SERVING, SERVING)
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            _, call = stub.ListTemplates.with_call(
                pose_pb2.ListTemplatesRequest(), metadata=(("x-request-id", "sigterm-test"),)
            )
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=30)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    tail = [json.loads(x) for x in out.splitlines() if x.strip()]
    assert proc.returncode == 0, tail
    msgs = [d["msg"] for d in lines + tail]
    assert "draining" in msgs and msgs[-1] == "stopped"
    calls = [d for d in lines + tail if d.get("request_id") == "sigterm-test"]
    assert calls and calls[0]["method"].endswith("/ListTemplates") and calls[0]["code"] == "OK"
