"""Every error case returns its status code, and the server keeps serving afterwards."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from typing import Any

import grpc
import numpy as np
import pytest
from conftest import RunningServer, png, running_server, test_settings

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_server.calls import SESSION_HEADER
from ispa_server.sessions import SessionOptions, SessionSpec, encode_session_id

C = grpc.StatusCode
W, H = 64, 48


def huge_png_header(width: int = 100_000, height: int = 100_000) -> bytes:
    """A valid PNG header claiming a huge image, with no pixel data behind it."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + body))
        return struct.pack(">I", len(body)) + kind + body + crc

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


GOOD_IMAGE = pose_pb2.Image(encoded=png(np.full((H, W, 3), 120, np.uint8)))


@pytest.fixture(scope="module")
def session_id(stub: pose_pb2_grpc.PoseServiceStub) -> str:
    opts = pose_pb2.SessionOptions(max_iterations=1)
    req = pose_pb2.CreateSessionRequest(category="chair", options=opts)
    return stub.CreateSession(req, timeout=30).session_id


def align(sid: str, **fields: Any) -> Callable[[pose_pb2_grpc.PoseServiceStub], Any]:
    fields.setdefault("image", GOOD_IMAGE)

    def call(stub: pose_pb2_grpc.PoseServiceStub) -> Any:
        return stub.Align(
            pose_pb2.AlignRequest(session_id=sid, **fields),
            metadata=((SESSION_HEADER, sid),),
            timeout=30,
        )

    return call


def tau(a: float, e: float = 1.0, t: float = 1.0) -> pose_pb2.Tolerance:
    return pose_pb2.Tolerance(azimuth=a, elevation=e, tilt=t)


def box(x0: float, y0: float, x1: float, y1: float) -> pose_pb2.Box:
    return pose_pb2.Box(x0=x0, y0=y0, x1=x1, y1=y1)


def raw(nbytes: int, w: int = W, h: int = H) -> pose_pb2.Image:
    return pose_pb2.Image(raw=pose_pb2.RawImage(rgb=b"\x00" * nbytes, width=w, height=h))


UNKNOWN_TEMPLATE_ID = encode_session_id(
    SessionSpec(
        "lamp-nowhere", SessionOptions(192, (1.0, 1.0, 1.0), 5, 1, False, 0.0, 180.0, False)
    )
)

CASES: dict[str, tuple[Callable[[str], Callable], grpc.StatusCode]] = {
    "undecodable image": (
        lambda s: align(s, image=pose_pb2.Image(encoded=b"GIF89a junk")),
        C.INVALID_ARGUMENT,
    ),
    "empty encoded image": (
        lambda s: align(s, image=pose_pb2.Image(encoded=b"")),
        C.INVALID_ARGUMENT,
    ),
    "no image": (lambda s: align(s, image=pose_pb2.Image()), C.INVALID_ARGUMENT),
    "oversized image (header only)": (
        lambda s: align(s, image=pose_pb2.Image(encoded=huge_png_header())),
        C.INVALID_ARGUMENT,
    ),
    "raw: too few bytes": (lambda s: align(s, image=raw(W * H * 3 - 1)), C.INVALID_ARGUMENT),
    "raw: too many bytes": (lambda s: align(s, image=raw(W * H * 3 + 3)), C.INVALID_ARGUMENT),
    "raw: zero size": (lambda s: align(s, image=raw(0, 0, 0)), C.INVALID_ARGUMENT),
    "raw: oversized": (lambda s: align(s, image=raw(3, 100_000, 100_000)), C.INVALID_ARGUMENT),
    "box outside the image": (lambda s: align(s, box=box(10, 10, W + 5, 20)), C.INVALID_ARGUMENT),
    "box negative": (lambda s: align(s, box=box(-1, 0, 10, 10)), C.INVALID_ARGUMENT),
    "box empty": (lambda s: align(s, box=box(10, 10, 10, 20)), C.INVALID_ARGUMENT),
    "box NaN": (lambda s: align(s, box=box(float("nan"), 0, 10, 10)), C.INVALID_ARGUMENT),
    "tau NaN": (lambda s: align(s, tau=tau(float("nan"))), C.INVALID_ARGUMENT),
    "tau negative": (lambda s: align(s, tau=tau(1.0, -0.5)), C.INVALID_ARGUMENT),
    "iterations 0": (lambda s: align(s, max_iterations=0), C.INVALID_ARGUMENT),
    "iterations 51": (lambda s: align(s, max_iterations=51), C.INVALID_ARGUMENT),
    "start elevation 95": (
        lambda s: align(s, start=pose_pb2.Viewpoint(elevation=95.0)),
        C.INVALID_ARGUMENT,
    ),
    "malformed session id": (lambda s: align("v1.nope.nope"), C.INVALID_ARGUMENT),
    "header differs from field": (
        lambda s: (
            lambda stub: stub.Align(
                pose_pb2.AlignRequest(session_id=s, image=GOOD_IMAGE),
                metadata=((SESSION_HEADER, s[:-1] + ("A" if s[-1] != "A" else "B")),),
                timeout=30,
            )
        ),
        C.INVALID_ARGUMENT,
    ),
    "no session id": (
        lambda s: lambda stub: stub.Align(pose_pb2.AlignRequest(image=GOOD_IMAGE), timeout=30),
        C.INVALID_ARGUMENT,
    ),
    "session options out of range": (
        lambda s: (
            lambda stub: stub.CreateSession(
                pose_pb2.CreateSessionRequest(
                    category="chair", options=pose_pb2.SessionOptions(image_size=4000)
                ),
                timeout=30,
            )
        ),
        C.INVALID_ARGUMENT,
    ),
    "no session target": (
        lambda s: lambda stub: stub.CreateSession(pose_pb2.CreateSessionRequest(), timeout=30),
        C.INVALID_ARGUMENT,
    ),
    "unknown category": (
        lambda s: (
            lambda stub: stub.CreateSession(
                pose_pb2.CreateSessionRequest(category="lamp"), timeout=30
            )
        ),
        C.NOT_FOUND,
    ),
    "unknown template id": (
        lambda s: (
            lambda stub: stub.CreateSession(
                pose_pb2.CreateSessionRequest(template_id="chair-nope"), timeout=30
            )
        ),
        C.NOT_FOUND,
    ),
    "session naming an unknown template": (lambda s: align(UNKNOWN_TEMPLATE_ID), C.NOT_FOUND),
    "relative: unknown category": (
        lambda s: (
            lambda stub: stub.EstimateRelativeViewpoint(
                pose_pb2.EstimateRelativeViewpointRequest(
                    category="lamp", frame=GOOD_IMAGE, reference=GOOD_IMAGE
                ),
                timeout=30,
            )
        ),
        C.NOT_FOUND,
    ),
    "relative: reference missing": (
        lambda s: (
            lambda stub: stub.EstimateRelativeViewpoint(
                pose_pb2.EstimateRelativeViewpointRequest(category="chair", frame=GOOD_IMAGE),
                timeout=30,
            )
        ),
        C.INVALID_ARGUMENT,
    ),
    "close: malformed id": (
        lambda s: (
            lambda stub: stub.CloseSession(
                pose_pb2.CloseSessionRequest(session_id="garbage"), timeout=30
            )
        ),
        C.INVALID_ARGUMENT,
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_error_case_returns_its_code(
    case: str, stub: pose_pb2_grpc.PoseServiceStub, session_id: str
) -> None:
    make, code = CASES[case]
    with pytest.raises(grpc.RpcError) as err:
        make(session_id)(stub)
    assert err.value.code() is code, err.value.details()
    assert err.value.details()
    # Every failure still carries the request id in the trailing metadata.
    trailers = dict(err.value.trailing_metadata() or ())
    assert trailers.get("x-request-id")


def test_closing_an_unknown_session_is_ok(stub: pose_pb2_grpc.PoseServiceStub) -> None:
    sid = encode_session_id(
        SessionSpec("chair-chair", SessionOptions(192, (1.0,) * 3, 5, 1, False, 0.0, 180.0, False))
    )
    stub.CloseSession(pose_pb2.CloseSessionRequest(session_id=sid), timeout=30)
    stub.CloseSession(pose_pb2.CloseSessionRequest(session_id=sid), timeout=30)


def test_unexpected_errors_are_internal_with_a_generic_message(
    server: RunningServer,
    stub: pose_pb2_grpc.PoseServiceStub,
    session_id: str,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    core = server.app.core
    assert core is not None

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("secret detail: /srv/models/pose.onnx exploded")

    monkeypatch.setattr(core.aligner, "photo_features", broken)
    with pytest.raises(grpc.RpcError) as err:
        align(session_id)(stub)
    monkeypatch.undo()
    assert err.value.code() is C.INTERNAL
    assert "secret" not in err.value.details() and "internal error" in err.value.details()
    rid = dict(err.value.trailing_metadata())["x-request-id"]
    assert rid in err.value.details()
    # The server keeps serving.
    assert align(session_id)(stub).iterations == 1


def test_server_keeps_serving_after_every_error(
    stub: pose_pb2_grpc.PoseServiceStub, session_id: str
) -> None:
    for make, _ in CASES.values():
        with pytest.raises(grpc.RpcError):
            make(session_id)(stub)
    assert align(session_id)(stub).iterations == 1
    assert stub.ListTemplates(pose_pb2.ListTemplatesRequest(), timeout=10).templates


def test_request_id_is_echoed(stub: pose_pb2_grpc.PoseServiceStub) -> None:
    _, call = stub.ListTemplates.with_call(
        pose_pb2.ListTemplatesRequest(), metadata=(("x-request-id", "req-42"),), timeout=10
    )
    assert dict(call.trailing_metadata())["x-request-id"] == "req-42"
    _, call = stub.ListTemplates.with_call(pose_pb2.ListTemplatesRequest(), timeout=10)
    assert len(dict(call.trailing_metadata())["x-request-id"]) == 16


def test_session_cap_is_resource_exhausted_while_every_session_is_busy() -> None:
    with running_server(test_settings(max_sessions=1, metrics_port=None)) as s:
        with grpc.insecure_channel(s.target) as ch:
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            busy = stub.CreateSession(
                pose_pb2.CreateSessionRequest(category="chair"), timeout=30
            ).session_id
            # A second session evicts the idle first one (LRU), so the cap alone is no error.
            second = stub.CreateSession(
                pose_pb2.CreateSessionRequest(category="chair"), timeout=30
            ).session_id
            assert s.sample("ispa_session_evictions_total", reason="lru") == 1
            stream = stub.AlignStream(
                pose_pb2.AlignRequest(
                    session_id=second, image=GOOD_IMAGE, max_iterations=50, tau=tau(0, 0, 0)
                ),
                metadata=((SESSION_HEADER, second),),
                timeout=60,
            )
            next(stream)  # the session is now busy
            with pytest.raises(grpc.RpcError) as err:
                stub.CreateSession(pose_pb2.CreateSessionRequest(category="chair"), timeout=30)
            assert err.value.code() is C.RESOURCE_EXHAUSTED
            with pytest.raises(grpc.RpcError) as err:  # rebuilding needs a slot too
                align(busy)(stub)
            assert err.value.code() is C.RESOURCE_EXHAUSTED
            stream.cancel()


def test_token_auth_and_not_ready_without_loading() -> None:
    """UNAUTHENTICATED without the token; health needs none; UNAVAILABLE before load."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    settings = test_settings(token="s3cret", metrics_port=None)
    with running_server(settings, load=False) as s:
        with grpc.insecure_channel(s.target) as ch:
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            req = pose_pb2.ListTemplatesRequest()
            for md in ((), (("authorization", "Bearer wrong"),)):
                with pytest.raises(grpc.RpcError) as err:
                    stub.ListTemplates(req, metadata=md, timeout=10)
                assert err.value.code() is C.UNAUTHENTICATED
            with pytest.raises(grpc.RpcError) as err:
                stub.ListTemplates(req, metadata=(("authorization", "Bearer s3cret"),), timeout=10)
            assert err.value.code() is C.UNAVAILABLE
            health = health_pb2_grpc.HealthStub(ch)
            status = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status
            assert status == health_pb2.HealthCheckResponse.NOT_SERVING


def test_load_shedding_is_resource_exhausted() -> None:
    """Past max_concurrent_rpcs, calls are refused at once instead of queueing."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    settings = test_settings(max_concurrent_rpcs=1, metrics_port=None)
    with running_server(settings, load=False) as s:
        with grpc.insecure_channel(s.target) as ch:
            watch = health_pb2_grpc.HealthStub(ch).Watch(
                health_pb2.HealthCheckRequest(service=""), timeout=30
            )
            next(watch)  # a call that stays in flight
            with pytest.raises(grpc.RpcError) as err:
                pose_pb2_grpc.PoseServiceStub(ch).ListTemplates(
                    pose_pb2.ListTemplatesRequest(), timeout=10
                )
            assert err.value.code() is C.RESOURCE_EXHAUSTED
            watch.cancel()


@pytest.mark.parametrize("method", ["Align", "AlignStream", "CreateSession"])
def test_request_bytes_that_are_not_a_message_are_invalid_argument(
    channel: grpc.Channel, method: str
) -> None:
    path = f"/ispa.pose.v1.PoseService/{method}"
    with pytest.raises(grpc.RpcError) as err:
        if method == "AlignStream":
            list(channel.unary_stream(path)(b"\xff\xff\xff\xff", timeout=10))
        else:
            channel.unary_unary(path)(b"\xff\xff\xff\xff", timeout=10)
    assert err.value.code() is C.INVALID_ARGUMENT
