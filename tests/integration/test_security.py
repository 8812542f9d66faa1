"""Security: bearer-token auth, TLS, template ids confined to the store, size limits.

* With ``token`` set, every PoseService method (and reflection) answers
  UNAUTHENTICATED without the right ``authorization: Bearer`` header; health needs
  none; the token never reaches the log.
* With ``tls_cert``/``tls_key`` the server speaks TLS only (a self-signed certificate
  made here with the ``openssl`` CLI); plaintext clients and clients trusting another
  CA cannot connect.
* No template id or session id can make the server open a file outside the template
  store (checked with an audit hook on ``open``).
* Message and image size limits are enforced before any decoding.
"""

from __future__ import annotations

import functools
import json
import logging
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeAlias

import grpc
import numpy as np
import pytest
from conftest import TEMPLATES, RunningServer, png, running_server, test_settings
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client import PoseClient, Unauthenticated
from ispa_lab.loadgen import open_channel, rss_mb
from ispa_pose.templates import TemplateRegistry
from ispa_server.calls import SESSION_HEADER
from ispa_server.sessions import SessionOptions, SessionSpec, encode_session_id

C: TypeAlias = grpc.StatusCode
TOKEN = "s3cret-token-9f2c"


IMAGE = np.random.default_rng(4).integers(0, 256, (48, 64, 3), dtype=np.uint8)
IMAGE_MSG = pose_pb2.Image(encoded=png(IMAGE))


def code_of(fn: Callable[[], Any]) -> C:
    try:
        r = fn()
        if hasattr(r, "__iter__") and not hasattr(r, "SerializeToString"):
            list(r)
    except grpc.RpcError as exc:
        return exc.code()
    return C.OK


def every_method(stub: pose_pb2_grpc.PoseServiceStub, sid: str) -> dict[str, Callable]:
    """One call per PoseService method, each taking the call's metadata."""
    align = pose_pb2.AlignRequest(session_id=sid, image=IMAGE_MSG, max_iterations=1)
    return {
        "ListTemplates": lambda md: stub.ListTemplates(
            pose_pb2.ListTemplatesRequest(), metadata=md, timeout=30
        ),
        "CreateSession": lambda md: stub.CreateSession(
            pose_pb2.CreateSessionRequest(category="chair"), metadata=md, timeout=60
        ),
        "CloseSession": lambda md: stub.CloseSession(
            pose_pb2.CloseSessionRequest(session_id=encode_session_id(_spec())),
            metadata=md,
            timeout=30,
        ),
        "Align": lambda md: stub.Align(align, metadata=md, timeout=60),
        "AlignStream": lambda md: stub.AlignStream(align, metadata=md, timeout=60),
        "EstimateRelativeViewpoint": lambda md: stub.EstimateRelativeViewpoint(
            pose_pb2.EstimateRelativeViewpointRequest(
                category="chair", frame=IMAGE_MSG, reference=IMAGE_MSG, max_iterations=1
            ),
            metadata=md,
            timeout=60,
        ),
        "TransferParts": lambda md: stub.TransferParts(
            pose_pb2.TransferPartsRequest(session_id=sid, image=IMAGE_MSG), metadata=md, timeout=30
        ),
    }


def _spec(template: str = "chair-chair") -> SessionSpec:
    return SessionSpec(
        template, SessionOptions(96, (1.0, 1.0, 1.0), 1, 1, False, 0.0, 180.0, False)
    )


# --- bearer token ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def token_server() -> Iterator[RunningServer]:
    with running_server(test_settings(token=TOKEN, metrics_port=None, log_level="DEBUG")) as s:
        yield s


def test_every_method_needs_the_bearer_token(
    token_server: RunningServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="ispa_server")
    good = (("authorization", f"Bearer {TOKEN}"),)
    with open_channel(token_server.target) as ch:
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        sid = stub.CreateSession(
            pose_pb2.CreateSessionRequest(
                category="chair", options=pose_pb2.SessionOptions(max_iterations=1)
            ),
            metadata=good,
            timeout=60,
        ).session_id
        wrong = [
            (),
            (("authorization", "Bearer"),),
            (("authorization", "Bearer wrong"),),
            (("authorization", f"Bearer {TOKEN}x"),),
            (("authorization", f"Bearer {TOKEN[:-1]}"),),
            (("authorization", f"Basic {TOKEN}"),),
            (("authorization", TOKEN),),
            (("x-token", TOKEN),),
        ]
        for name, fn in every_method(stub, sid).items():
            for md in wrong:
                assert code_of(functools.partial(fn, md)) is C.UNAUTHENTICATED, (name, md)
            code = code_of(functools.partial(fn, good))
            # TransferParts may be unimplemented or refuse this image; never for auth.
            ok = (C.OK,) if name != "TransferParts" else (C.OK, C.UNIMPLEMENTED, C.INVALID_ARGUMENT)
            assert code in ok, (name, code)
        lower = (("authorization", f"bearer {TOKEN}"),)
        assert (
            code_of(lambda: stub.ListTemplates(pose_pb2.ListTemplatesRequest(), metadata=lower))
            is C.OK
        )
        # Health needs no token, so that probes work.
        health = health_pb2_grpc.HealthStub(ch)
        status = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status
        assert status == health_pb2.HealthCheckResponse.SERVING
    logged = [json.dumps({k: str(v) for k, v in vars(r).items()}) for r in caplog.records]
    assert logged and not any(TOKEN in line for line in logged)
    refused = [r for r in caplog.records if getattr(r, "code", None) == "UNAUTHENTICATED"]
    assert len(refused) >= 7 * 8  # every refusal is logged (without the token)


def test_sdk_with_token_aligns_and_without_is_refused(token_server: RunningServer) -> None:
    with PoseClient(token_server.target, token=TOKEN, timeout=60) as client:
        with client.session("chair", max_iterations=1) as s:
            assert s.align(IMAGE).iterations == 1
    with PoseClient(token_server.target, timeout=30) as client:
        with pytest.raises(Unauthenticated):
            client.templates()


# --- TLS ---------------------------------------------------------------------------------


def self_signed(folder: Path, name: str) -> tuple[Path, Path]:
    """A self-signed certificate for localhost/127.0.0.1 (openssl CLI) and its key."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("the openssl command is not installed")
    cert, key = folder / f"{name}.pem", folder / f"{name}.key"
    subprocess.run(
        [
            openssl,
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-days",
            "2",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1",
            "-keyout",
            str(key),
            "-out",
            str(cert),
        ],
        check=True,
        capture_output=True,
    )
    return cert, key


def test_tls_with_token(tmp_path: Path) -> None:
    cert, key = self_signed(tmp_path, "server")
    other, _ = self_signed(tmp_path, "other")
    settings = test_settings(tls_cert=cert, tls_key=key, token=TOKEN, metrics_port=None)
    with running_server(settings) as s:
        creds = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        with PoseClient(s.target, credentials=creds, token=TOKEN, timeout=60) as client:
            with client.session("chair", max_iterations=1) as sess:
                assert sess.align(IMAGE).iterations == 1
        good = (("authorization", f"Bearer {TOKEN}"),)
        req = pose_pb2.ListTemplatesRequest()
        with open_channel(s.target, creds) as ch:
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            assert code_of(lambda: stub.ListTemplates(req, timeout=10)) is C.UNAUTHENTICATED
            assert code_of(lambda: stub.ListTemplates(req, metadata=good, timeout=10)) is C.OK
        # A plaintext client cannot talk to the TLS port.
        with open_channel(s.target) as ch:
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            assert (
                code_of(lambda: stub.ListTemplates(req, metadata=good, timeout=5)) is C.UNAVAILABLE
            )
        # A client that trusts another CA refuses the server's certificate.
        wrong_ca = grpc.ssl_channel_credentials(root_certificates=other.read_bytes())
        with open_channel(s.target, wrong_ca) as ch:
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            assert (
                code_of(lambda: stub.ListTemplates(req, metadata=good, timeout=5)) is C.UNAVAILABLE
            )


# --- template ids never leave the store ---------------------------------------------------


class OpenWatch:
    """Records files opened by this process while armed (a ``sys.addaudithook`` hook)."""

    _instance: OpenWatch | None = None

    def __init__(self) -> None:
        self.armed = False
        self.opened: list[str] = []
        self._lock = threading.Lock()

    @classmethod
    def get(cls) -> OpenWatch:
        # Audit hooks cannot be removed: install one per process and reuse it.
        if cls._instance is None:
            cls._instance = cls()
            sys.addaudithook(cls._instance._hook)
        return cls._instance

    def _hook(self, event: str, args: tuple) -> None:
        if self.armed and event == "open" and args and isinstance(args[0], (str, bytes, Path)):
            with self._lock:
                self.opened.append(str(args[0]))


TRAVERSALS = [
    "../templates",
    "..",
    "../../etc/passwd",
    "/etc/passwd",
    "chair-chair/../../etc/passwd",
    "chair-chair/mesh.glb",
    "chair-chair\x00",
    "..%2f..%2fetc%2fpasswd",
    "CHAIR-CHAIR",
    "chair-chair/",
    "~root",
    "\\..\\..\\windows",
    "a" * 65,
    "",
]


def test_template_ids_never_name_a_path_outside_the_store() -> None:
    # Renderers in the server process, so that the audit hook sees every file they open.
    # (Render workers only ever get template ids the server's registry has resolved, and
    # resolve them with the same registry code.)
    with (
        running_server(test_settings(render_processes=0, metrics_port=None)) as server,
        open_channel(server.target) as ch,
    ):
        _check_template_ids(ch)


def _check_template_ids(ch: grpc.Channel) -> None:
    watch = OpenWatch.get()
    store_root = str(TEMPLATES.resolve())
    stub = pose_pb2_grpc.PoseServiceStub(ch)

    @settings(
        max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck)
    )
    @given(
        st.one_of(
            st.sampled_from(TRAVERSALS),
            st.text(alphabet="./\\abcdehilprt-_0~%\x00", max_size=40),
            st.text(max_size=80),
        )
    )
    def one(tid: str) -> None:
        watch.armed = True
        try:
            create = code_of(
                lambda: stub.CreateSession(
                    pose_pb2.CreateSessionRequest(template_id=tid), timeout=30
                )
            )
            try:
                sid = encode_session_id(_spec(tid))
            except ValueError:
                sid = "v1.x.y"
            align = code_of(
                lambda: stub.Align(
                    pose_pb2.AlignRequest(session_id=sid, image=IMAGE_MSG, max_iterations=1),
                    timeout=30,
                )
            )
        finally:
            watch.armed = False
        assert create in (C.NOT_FOUND, C.INVALID_ARGUMENT), (tid, create)
        assert align in (C.NOT_FOUND, C.INVALID_ARGUMENT), (tid, align)

    one()
    outside = [p for p in watch.opened if not str(Path(p).resolve()).startswith(store_root)]
    assert not outside, outside[:10]
    # The watch does see opens: a valid template id reads its mesh from the store.
    watch.armed = True
    try:
        sid = stub.CreateSession(
            pose_pb2.CreateSessionRequest(template_id="chair-chair"), timeout=60
        ).session_id
    finally:
        watch.armed = False
    stub.CloseSession(pose_pb2.CloseSessionRequest(session_id=sid), timeout=30)
    assert any(str(Path(p).resolve()).startswith(store_root) for p in watch.opened)


def test_registry_refuses_templates_outside_the_store(tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    store = tmp_path / "store"
    store.mkdir()
    shutil.copytree(TEMPLATES / "chair-chair", outside / "chair-chair")
    (store / "evil").symlink_to(outside / "chair-chair", target_is_directory=True)
    entry = json.loads((TEMPLATES / "registry.json").read_text())["templates"][0]
    for bad_id in ("evil", "../outside/chair-chair"):
        doc = {"templates": [{**entry, "id": bad_id}]}
        (store / "registry.json").write_text(json.dumps(doc))
        with pytest.raises(ValueError):
            TemplateRegistry.load(store)


# --- size limits ---------------------------------------------------------------------------


def test_message_and_image_size_limits() -> None:
    settings = test_settings(
        metrics_port=None, max_message_bytes=256 * 1024, max_image_pixels=64 * 64
    )
    with running_server(settings) as s, open_channel(s.target) as ch:
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        sid = stub.CreateSession(
            pose_pb2.CreateSessionRequest(
                category="chair", options=pose_pb2.SessionOptions(max_iterations=1)
            ),
            timeout=60,
        ).session_id
        md = ((SESSION_HEADER, sid),)

        def align(image: pose_pb2.Image) -> C:
            req = pose_pb2.AlignRequest(session_id=sid, image=image)
            return code_of(lambda: stub.Align(req, metadata=md, timeout=30))

        noise = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
        big = pose_pb2.Image(encoded=png(noise))  # ~360 KB: over the message limit
        assert len(big.encoded) > 256 * 1024
        assert align(big) is C.RESOURCE_EXHAUSTED
        one_too_many = np.full((64, 65, 3), 90, np.uint8)  # 4160 > 64·64 pixels
        assert align(pose_pb2.Image(encoded=png(one_too_many))) is C.INVALID_ARGUMENT
        raw = pose_pb2.RawImage(rgb=bytes(65 * 64 * 3), width=65, height=64)
        assert align(pose_pb2.Image(raw=raw)) is C.INVALID_ARGUMENT
        ok = pose_pb2.Image(encoded=png(np.zeros((64, 64, 3), np.uint8) + 90))
        assert align(ok) is C.OK
        # A header that claims 10^10 pixels is refused at once, without allocating them.
        import struct
        import zlib

        def chunk(kind: bytes, body: bytes) -> bytes:
            return (
                struct.pack(">I", len(body))
                + kind
                + body
                + struct.pack(">I", zlib.crc32(kind + body))
            )

        bomb = (
            b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0))
            + chunk(b"IEND", b"")
        )
        before, t0 = rss_mb(), time.perf_counter()
        assert align(pose_pb2.Image(encoded=bomb)) is C.INVALID_ARGUMENT
        assert time.perf_counter() - t0 < 2.0 and rss_mb() - before < 32
        # The server answered every one of these and is still serving.
        assert align(ok) is C.OK
