"""Hostile input: generated requests (hypothesis) against a real server.

Every request is answered with a result or a status other than INTERNAL/UNKNOWN, the
server stays up (health SERVING, a valid alignment still works) and its memory stays
bounded. Requests mix random and truncated bytes, corrupt PNG/JPEG/WebP, images that
declare huge dimensions (decompression bombs), 1-pixel, greyscale, 16-bit, palette
and alpha images, boxes outside the image or inverted, NaN/inf/negative parameters,
huge strings, forged session ids, unknown fields, and request bytes that are truncated
or not a protobuf message at all. (ispa.pose.v1 has no enum fields, so there are no
unknown enum values to send.) Most fail validation before the
loop; requests that could be valid ask for one iteration.

Quick run: ~1,000 requests (CI). ``make test-full``: 10,000.
"""

from __future__ import annotations

import io
import math
import struct
import zlib
from collections.abc import Iterator
from typing import Any, TypeAlias

import grpc
import numpy as np
import pytest
from conftest import MODELS, TEMPLATES
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st
from PIL import Image

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_lab.loadgen import ServerProcess, open_channel
from ispa_server.calls import SESSION_HEADER
from ispa_server.sessions import SessionOptions, SessionSpec, encode_session_id

C: TypeAlias = grpc.StatusCode
FORBIDDEN = {C.INTERNAL, C.UNKNOWN, C.DEADLINE_EXCEEDED, C.UNAVAILABLE}
MAX_PIXELS = 1 << 20
"""The fuzzed server's image limit (1 Mpixel), so that bombs just past it stay cheap."""


# --- image builders ----------------------------------------------------------------------


def encode(im: Image.Image, fmt: str, **kw: Any) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format=fmt, **kw)
    return buf.getvalue()


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png_bomb(width: int, height: int, depth: int = 8, colour: int = 2) -> bytes:
    """A PNG whose header declares ``width``×``height`` with a tiny, too-short IDAT."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 1024, 9)
    return (
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")
    )


def png_zero_bomb(side: int) -> bytes:
    """A real, fully valid PNG of ``side``² zeros: a few KB that decode to side²·3 bytes."""
    row = b"\x00" + b"\x00" * (side * 3)
    idat = zlib.compress(row * side, 9)
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")
    )


def jpeg_with_size(width: int, height: int) -> bytes:
    """A tiny JPEG whose SOF0 header is patched to claim ``width``×``height``."""
    data = bytearray(encode(Image.new("RGB", (8, 8), (90, 40, 20)), "JPEG"))
    i = data.find(b"\xff\xc0")
    struct.pack_into(">HH", data, i + 5, height & 0xFFFF, width & 0xFFFF)
    return bytes(data)


def webp_with_canvas(width: int, height: int) -> bytes:
    """A WebP whose VP8X chunk claims a ``width``×``height`` canvas over a tiny bitstream."""
    tiny = encode(Image.new("RGB", (4, 4), (10, 200, 30)), "WEBP", lossless=True)
    body = tiny[12:]  # the VP8L chunk
    vp8x = (
        struct.pack("<I", 0)
        + (width - 1).to_bytes(3, "little")
        + (height - 1).to_bytes(3, "little")
    )
    payload = b"WEBP" + b"VP8X" + struct.pack("<I", 10) + vp8x + body
    return b"RIFF" + struct.pack("<I", len(payload)) + payload


sides = st.integers(1, 48)


@st.composite
def small_images(draw: st.DrawFn) -> Image.Image:
    w, h = draw(sides), draw(sides)
    mode = draw(st.sampled_from(["RGB", "RGBA", "L", "LA", "P", "I;16", "1", "CMYK", "I"]))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    if mode == "I;16":
        return Image.fromarray(rng.integers(0, 65536, (h, w), dtype=np.uint16))
    if mode == "I":
        return Image.fromarray(rng.integers(0, 65536, (h, w), dtype=np.int32))
    base = Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    if mode == "P":
        im = base.convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
        im.info["transparency"] = 0
        return im
    return base.convert(mode)


@st.composite
def encoded_images(draw: st.DrawFn) -> bytes:
    im = draw(small_images())
    fmt = draw(st.sampled_from(["PNG", "JPEG", "WEBP", "GIF", "BMP", "TIFF"]))
    try:
        if fmt == "JPEG" and im.mode not in ("RGB", "L", "CMYK"):
            im = im.convert("RGB")
        if fmt == "WEBP" and im.mode not in ("RGB", "RGBA"):
            im = im.convert("RGBA" if "A" in im.mode or im.mode == "P" else "RGB")
        data = encode(im, fmt)
    except (OSError, ValueError, KeyError, TypeError):
        data = encode(im.convert("RGB"), "PNG")
    damage = draw(st.sampled_from(["none", "none", "truncate", "flip", "splice"]))
    if damage == "truncate" and len(data) > 1:
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif damage == "flip":
        b = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] ^= 1 << draw(st.integers(0, 7))
        data = bytes(b)
    elif damage == "splice":
        i = draw(st.integers(0, len(data)))
        data = data[:i] + draw(st.binary(max_size=64)) + data[i:]
    return data


huge_dims = st.sampled_from([0, 1, 1025, 4096, 65535, 1 << 20, (1 << 31) - 1])

bombs = st.one_of(
    st.builds(png_bomb, huge_dims, huge_dims, st.sampled_from([8, 16]), st.sampled_from([0, 2, 6])),
    st.builds(png_zero_bomb, st.sampled_from([1024, 1025, 2048])),
    st.builds(jpeg_with_size, st.sampled_from([1, 4096, 65535]), st.sampled_from([1, 4096, 65535])),
    st.builds(webp_with_canvas, st.sampled_from([1, 4096, 16384]), st.sampled_from([1, 16384])),
)


@st.composite
def raw_images(draw: st.DrawFn) -> pose_pb2.Image:
    w = draw(st.one_of(sides, st.sampled_from([0, 1 << 16, (1 << 32) - 1])))
    h = draw(st.one_of(sides, st.sampled_from([0, (1 << 32) - 1])))
    exact = w * h * 3 if w * h <= 48 * 48 else 0
    n = draw(st.one_of(st.just(exact), st.integers(0, 4096)))
    return pose_pb2.Image(raw=pose_pb2.RawImage(rgb=b"\x7f" * n, width=w, height=h))


images = st.one_of(
    encoded_images().map(lambda d: pose_pb2.Image(encoded=d)),
    encoded_images().map(lambda d: pose_pb2.Image(encoded=d)),
    bombs.map(lambda d: pose_pb2.Image(encoded=d)),
    st.binary(max_size=4096).map(lambda d: pose_pb2.Image(encoded=d)),
    raw_images(),
    st.just(pose_pb2.Image()),
)

weird_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, 1e38, -1e-38]),
)
coords = st.one_of(st.floats(-10.0, 70.0, width=32), weird_floats)


@st.composite
def boxes(draw: st.DrawFn) -> pose_pb2.Box | None:
    kind = draw(st.sampled_from(["none", "inside", "any"]))
    if kind == "none":
        return None
    if kind == "inside":
        x0, y0 = draw(st.floats(0, 4, width=32)), draw(st.floats(0, 4, width=32))
        return pose_pb2.Box(x0=x0, y0=y0, x1=x0 + draw(st.floats(-2, 8, width=32)), y1=y0 + 6)
    return pose_pb2.Box(x0=draw(coords), y0=draw(coords), x1=draw(coords), y1=draw(coords))


angles = st.one_of(st.floats(-720, 720), st.floats(allow_nan=True, allow_infinity=True))


@st.composite
def tolerances(draw: st.DrawFn) -> pose_pb2.Tolerance | None:
    if draw(st.booleans()):
        return None
    t = st.one_of(st.floats(0, 20), st.floats(allow_nan=True, allow_infinity=True))
    return pose_pb2.Tolerance(azimuth=draw(t), elevation=draw(t), tilt=draw(t))


iterations = st.sampled_from([None, 1, 1, 1, 0, 51, 1000, (1 << 32) - 1])
huge_text = st.one_of(
    st.text(max_size=64),
    st.sampled_from(["a" * 100_000, "../" * 1000, "\x00" * 10, "\U0010ffff" * 1000, "chair\n"]),
)


def forged_session_ids(valid: str) -> st.SearchStrategy[str]:
    good_spec = SessionSpec(
        "chair-chair", SessionOptions(96, (0.0, 0.0, 0.0), 1, 1, False, 0.0, 180.0, False)
    )
    bad_specs = [
        SessionSpec(
            "../../etc/passwd", SessionOptions(96, (0.0, 0.0, 0.0), 1, 1, False, 0.0, 180.0, False)
        ),
        SessionSpec(
            "chair-chair", SessionOptions(96, (math.inf, 0.0, 0.0), 1, 1, False, 0.0, 180.0, False)
        ),
        SessionSpec(
            "chair-chair", SessionOptions(10_000, (0.0, 0.0, 0.0), 1, 1, False, 0.0, 180.0, False)
        ),
        SessionSpec(
            "chair-chair", SessionOptions(96, (0.0, 0.0, 0.0), 10**9, 1, False, 0.0, 180.0, False)
        ),
    ]
    forged: list[str] = []
    for spec in bad_specs:
        try:
            forged.append(encode_session_id(spec))
        except (ValueError, TypeError):
            pass
    return st.one_of(
        st.just(valid),
        st.just(valid),
        st.sampled_from(forged or [valid]),
        st.just(encode_session_id(good_spec)[:-1] + "!"),
        st.just(valid[:-3]),
        st.just(valid + "x"),
        huge_text,
    )


@st.composite
def align_requests(draw: st.DrawFn, valid_sid: str) -> tuple[str, Any, tuple]:
    req = pose_pb2.AlignRequest(
        session_id=draw(forged_session_ids(valid_sid)),
        image=draw(images),
        return_silhouette=draw(st.booleans()),
    )
    b = draw(boxes())
    if b is not None:
        req.box.CopyFrom(b)
    t = draw(tolerances())
    if t is not None:
        req.tau.CopyFrom(t)
    n = draw(iterations)
    if n is not None:  # unset: the session's default, which is 1 for the valid session
        req.max_iterations = n
    if draw(st.booleans()):
        req.start.CopyFrom(
            pose_pb2.Viewpoint(
                azimuth=draw(angles),
                elevation=draw(st.one_of(st.floats(-100, 100), angles)),
                tilt=draw(angles),
                distance=draw(st.one_of(st.floats(-5, 5), angles)),
            )
        )
    md: list[tuple[str, str]] = []
    header = draw(st.sampled_from(["same", "none", "other"]))
    printable = all(32 < ord(c) < 127 for c in req.session_id)
    if header == "same" and printable and 0 < len(req.session_id) < 4096:
        md.append((SESSION_HEADER, req.session_id))
    elif header == "other":
        md.append((SESSION_HEADER, "v1.other.session"))
    if draw(st.booleans()):
        md.append(
            (
                "x-request-id",
                draw(st.text(st.characters(min_codepoint=33, max_codepoint=126), max_size=300)),
            )
        )
    method = draw(st.sampled_from(["Align", "Align", "AlignStream"]))
    return method, req, tuple(md)


@st.composite
def other_requests(draw: st.DrawFn, valid_sid: str) -> tuple[str, Any, tuple]:
    kind = draw(st.sampled_from(["create", "close", "list", "relative", "parts"]))
    if kind == "create":
        opts = pose_pb2.SessionOptions()
        for f, v in (
            ("image_size", st.sampled_from([0, 95, 385, (1 << 32) - 1])),
            ("max_iterations", st.sampled_from([0, 51, (1 << 32) - 1])),
            ("coarse_hypotheses", st.sampled_from([0, 17, (1 << 32) - 1])),
        ):
            if draw(st.booleans()):
                setattr(opts, f, draw(v))
        if draw(st.booleans()):
            opts.tau.CopyFrom(draw(tolerances()) or pose_pb2.Tolerance(azimuth=-1.0))
        req = pose_pb2.CreateSessionRequest(options=opts)
        if draw(st.booleans()):
            req.category = draw(st.one_of(huge_text, st.just("chair")))
        else:
            req.template_id = draw(st.one_of(huge_text, st.just("chair-chair")))
        if not opts.ListFields():  # keep real sessions rare: always one bad option
            opts.image_size = 0
        return "CreateSession", req, ()
    if kind == "close":
        sid = draw(st.one_of(huge_text, forged_session_ids(valid_sid)))
        return "CloseSession", pose_pb2.CloseSessionRequest(session_id=sid), ()
    if kind == "list":
        return "ListTemplates", pose_pb2.ListTemplatesRequest(category=draw(huge_text)), ()
    if kind == "parts":
        req = pose_pb2.TransferPartsRequest(session_id=draw(forged_session_ids(valid_sid)))
        req.image.CopyFrom(draw(images))
        return "TransferParts", req, ()
    req = pose_pb2.EstimateRelativeViewpointRequest(
        frame=draw(images), reference=draw(images), max_iterations=draw(st.sampled_from([1, 0, 99]))
    )
    if draw(st.booleans()):
        req.category = draw(st.one_of(huge_text, st.just("chair")))
    else:
        req.session_id = draw(forged_session_ids(valid_sid))
    for f in ("frame_box", "reference_box"):
        b = draw(boxes())
        if b is not None:
            getattr(req, f).CopyFrom(b)
    return "EstimateRelativeViewpoint", req, ()


def with_unknown_fields(msg: Any, extra: bytes) -> bytes:
    """The message's bytes followed by fields this schema does not know."""
    return msg.SerializeToString() + extra


unknown_fields = st.sampled_from(
    [
        b"",
        b"",
        b"\xf8\x07\x01",  # field 127, varint
        b"\x82\x7f\x03abc",  # field 2032, bytes
        b"\xa5\x06\x00\x00\x80\x7f",  # field 100, fixed32 (+inf)
        b"\x10\x05",  # field 2 (a message) sent as a varint
    ]
)


@st.composite
def wire_payloads(draw: st.DrawFn, msg: Any) -> bytes:
    """Mostly the message (plus unknown fields); sometimes truncated or random bytes."""
    data = with_unknown_fields(msg, draw(unknown_fields))
    kind = draw(st.sampled_from(["message"] * 6 + ["truncated", "random"]))
    if kind == "truncated" and data:
        return data[: draw(st.integers(0, len(data) - 1))]
    if kind == "random":
        return draw(st.binary(max_size=512))
    return data


# --- the test ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hostile_server() -> Iterator[ServerProcess]:
    """An ``ispa-server`` process, so that its memory is measured apart from the fuzzer's."""
    args = [
        "--models-dir",
        str(MODELS),
        "--templates-dir",
        str(TEMPLATES),
        "--max-image-pixels",
        str(MAX_PIXELS),
        "--max-sessions",
        "8",
        "--inference-threads",
        "1",
        "--no-metrics",
    ]
    with ServerProcess(args, log_level="ERROR") as s:
        yield s


def call(ch: grpc.Channel, method: str, payload: bytes, md: tuple) -> C:
    """Send serialized ``payload`` to ``method``; the status it ends with."""
    path = f"/ispa.pose.v1.PoseService/{method}"
    try:
        if method == "AlignStream":
            for _ in ch.unary_stream(path)(payload, metadata=md, timeout=60):
                pass
        else:
            ch.unary_unary(path)(payload, metadata=md, timeout=60)
    except grpc.RpcError as exc:
        return exc.code()
    return C.OK


def fuzz(server: ServerProcess, examples: int, seed_value: int) -> dict[str, int]:
    """Send ``examples`` generated requests; returns the count of each status."""
    codes: dict[str, int] = {}
    bad: list[str] = []
    with open_channel(server.target) as ch:
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        opts = pose_pb2.SessionOptions(max_iterations=1, image_size=96)
        valid = stub.CreateSession(
            pose_pb2.CreateSessionRequest(category="chair", options=opts), timeout=60
        ).session_id

        @settings(
            max_examples=examples,
            deadline=None,
            database=None,
            derandomize=False,
            phases=[Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        @given(
            st.one_of(align_requests(valid), align_requests(valid), other_requests(valid)),
            st.data(),
        )
        def one(item: tuple[str, Any, tuple], data: st.DataObject) -> None:
            method, msg, md = item
            code = call(ch, method, data.draw(wire_payloads(msg)), md)
            codes[code.name] = codes.get(code.name, 0) + 1
            if code in FORBIDDEN:
                bad.append(f"{method} -> {code.name}: {str(msg)[:300]!r} md={md!r}")

        try:
            seed(seed_value)(one)()
        finally:
            stub.CloseSession(pose_pb2.CloseSessionRequest(session_id=valid), timeout=30)
        assert not bad, bad[:5]
    return codes


def assert_still_serving(server: ServerProcess) -> None:
    with open_channel(server.target) as ch:
        h = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=10)
        assert h.status == health_pb2.HealthCheckResponse.SERVING
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        opts = pose_pb2.SessionOptions(max_iterations=1)
        sid = stub.CreateSession(
            pose_pb2.CreateSessionRequest(category="chair", options=opts), timeout=60
        ).session_id
        img = encode(Image.new("RGB", (64, 48), (120, 100, 80)), "PNG")
        r = stub.Align(
            pose_pb2.AlignRequest(session_id=sid, image=pose_pb2.Image(encoded=img)), timeout=60
        )
        assert r.iterations == 1


@pytest.mark.parametrize(
    "examples",
    [pytest.param(1000, id="quick"), pytest.param(10_000, id="full", marks=pytest.mark.slow)],
)
def test_generated_hostile_requests_never_crash_or_leak(
    hostile_server: ServerProcess, examples: int
) -> None:
    fuzz(hostile_server, 500, seed_value=1)  # reach the allocator's plateau before measuring
    before = hostile_server.rss_mb()
    codes = fuzz(hostile_server, examples, seed_value=2)
    after = hostile_server.rss_mb()
    print(f"{examples} hostile requests: {codes}; server RSS {before:.0f} -> {after:.0f} MiB")
    assert sum(codes.values()) >= examples
    assert codes.get("OK", 0) > 0 and codes.get("INVALID_ARGUMENT", 0) > examples // 3
    assert_still_serving(hostile_server)
    assert hostile_server.proc is not None and hostile_server.proc.poll() is None
    # The allocator plateaus (observed 430–560 MiB); a leak would grow with the count.
    assert after - before < 150, f"server RSS grew {after - before:.0f} MiB"


def test_decompression_bombs_are_rejected_from_the_header(hostile_server: ServerProcess) -> None:
    """Huge declared sizes are refused before decoding: fast and without allocation."""
    import time

    with open_channel(hostile_server.target) as ch:
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        sid = stub.CreateSession(
            pose_pb2.CreateSessionRequest(
                category="chair", options=pose_pb2.SessionOptions(max_iterations=1)
            ),
            timeout=60,
        ).session_id
        for data in (
            png_bomb(100_000, 100_000),
            png_bomb((1 << 31) - 1, 2, 16, 6),
            png_zero_bomb(2048),
            jpeg_with_size(65535, 65535),
            webp_with_canvas(16384, 16384),
        ):
            before = hostile_server.rss_mb()
            t0 = time.perf_counter()
            with pytest.raises(grpc.RpcError) as err:
                stub.Align(
                    pose_pb2.AlignRequest(session_id=sid, image=pose_pb2.Image(encoded=data)),
                    metadata=((SESSION_HEADER, sid),),
                    timeout=30,
                )
            assert err.value.code() is C.INVALID_ARGUMENT, err.value.details()
            assert time.perf_counter() - t0 < 2.0
            assert hostile_server.rss_mb() - before < 64


def test_undecodable_request_bytes_are_invalid_argument(hostile_server: ServerProcess) -> None:
    with open_channel(hostile_server.target) as ch:
        for payload in (b"\xff\xff\xff\xff", b"\x0a\x05ab", b"\x12\xff\xff\xff\xff\x0f"):
            for method in ("Align", "CreateSession", "AlignStream"):
                code = call(ch, method, payload, ())
                assert code is C.INVALID_ARGUMENT, (method, payload, code)
