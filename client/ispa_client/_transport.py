"""Channel construction, call metadata and the dependency-free health codec.

Shared by the sync and the asyncio clients.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import grpc

from ispa_client.errors import DeadlineExceeded, InternalError
from ispa_client.types import ServingStatus

SESSION_HEADER = "x-ispa-session"
"""Metadata header carrying the session id; load balancers hash on it."""

HEALTH_CHECK_METHOD = "/grpc.health.v1.Health/Check"
SERVICE_NAME = "ispa.pose.v1.PoseService"

USER_AGENT = "ispa-client/0.1"

# Label maps and silhouettes come back as PNGs the size of the input image; the
# 4 MiB gRPC default is too small for large photos.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

CHANNEL_OPTIONS: Sequence[tuple[str, object]] = (
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.primary_user_agent", USER_AGENT),
)

Metadata = tuple[tuple[str, str], ...]


def call_metadata(token: str | None, session_id: str | None = None) -> Metadata:
    """Metadata for one call: bearer token and session routing header when given."""
    md: list[tuple[str, str]] = []
    if token:
        md.append(("authorization", f"Bearer {token}"))
    if session_id:
        md.append((SESSION_HEADER, session_id))
    return tuple(md)


# grpc.health.v1 messages, hand-encoded so the client needs no extra package:
#   HealthCheckRequest  { string service = 1; }
#   HealthCheckResponse { ServingStatus status = 1; }


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def encode_health_request(service: str) -> bytes:
    """Serialize ``HealthCheckRequest{service}``."""
    data = service.encode("utf-8")
    return b"\x0a" + _varint(len(data)) + data if data else b""


def decode_health_response(data: bytes) -> ServingStatus:
    """Parse ``HealthCheckResponse``, skipping unknown fields."""
    pos = 0
    status = 0

    def read_varint() -> int:
        nonlocal pos
        shift = value = 0
        while True:
            if pos >= len(data):
                raise InternalError("truncated health response")
            b = data[pos]
            pos += 1
            value |= (b & 0x7F) << shift
            if not b & 0x80:
                return value
            shift += 7

    while pos < len(data):
        key = read_varint()
        field, wire = key >> 3, key & 7
        if wire == 0:
            value = read_varint()
            if field == 1:
                status = value
        elif wire == 1:
            pos += 8
        elif wire == 2:
            length = read_varint()  # read first: read_varint advances pos itself
            pos += length
        elif wire == 5:
            pos += 4
        else:
            raise InternalError(f"unsupported wire type {wire} in health response")
    try:
        return ServingStatus(status)
    except ValueError:
        return ServingStatus.UNKNOWN


def secure_or_insecure(target: str, credentials: grpc.ChannelCredentials | None) -> grpc.Channel:
    """A sync channel: TLS when ``credentials`` are given, plaintext otherwise."""
    if credentials is not None:
        return grpc.secure_channel(target, credentials, options=CHANNEL_OPTIONS)
    return grpc.insecure_channel(target, options=CHANNEL_OPTIONS)


def remaining_time(deadline: float) -> float:
    """Seconds left until ``deadline`` (a ``time.monotonic()`` value), for a call's timeout."""
    remaining = deadline - time.monotonic()
    if remaining <= 0:
        raise DeadlineExceeded("client timeout expired before the call could be made")
    return remaining
