"""Per-call plumbing: request ids, bearer-token auth, and JSON-lines logs.

Every call gets a request id: the client's ``x-request-id`` metadata when it is a
sane token (at most 128 characters of ``[A-Za-z0-9._:-]``), else a new random one.
The id is echoed in the trailing metadata and attached to every log line written
while the call runs (through a :class:`contextvars.ContextVar`).
"""

from __future__ import annotations

import contextvars
import hmac
import json
import logging
import re
import secrets
import sys
import time
from typing import Any

import grpc

from ispa_server.metrics import HandlerInterceptor, split_method, status_observers, wrap_handler

REQUEST_ID_HEADER = "x-request-id"
SESSION_HEADER = "x-ispa-session"
"""Metadata key carrying the session id (load balancers hash it; the client SDK sends it
with every call of a session, ``ispa_client._transport.SESSION_HEADER``)."""
HEALTH_SERVICE = "grpc.health.v1.Health"
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")

request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("request_id", default="")
"""The id of the call being served on this thread ("" outside calls)."""

log = logging.getLogger("ispa_server.calls")


def new_request_id() -> str:
    """A random 16-hex-digit request id."""
    return secrets.token_hex(8)


def request_id_from(metadata: Any) -> str:
    """The client's ``x-request-id`` if it is well formed, else a new id."""
    for key, value in metadata or ():
        if key == REQUEST_ID_HEADER and isinstance(value, str) and _REQUEST_ID.match(value):
            return value
    return new_request_id()


def metadata_value(context: grpc.ServicerContext, key: str) -> str | None:
    """The first value of metadata ``key`` sent by the client, or None."""
    for k, v in context.invocation_metadata() or ():
        if k == key:
            return v if isinstance(v, str) else v.decode("utf-8", "replace")
    return None


def token_matches(header: str | None, token: str) -> bool:
    """True when ``header`` is ``Bearer <token>`` (constant-time comparison)."""
    if not header:
        return False
    scheme, _, given = header.partition(" ")
    if scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(given.strip().encode(), token.encode())


class CallContextInterceptor(HandlerInterceptor):
    """Assigns request ids, checks the bearer token, and logs one line per call.

    Parameters
    ----------
    token : str, optional
        When set, every call except ``grpc.health.v1.Health`` must carry
        ``authorization: Bearer <token>``; others fail with UNAUTHENTICATED.
    """

    def __init__(self, token: str | None = None) -> None:
        self._token = token or None

    def wrap(
        self, handler: grpc.RpcMethodHandler, handler_call_details: grpc.HandlerCallDetails
    ) -> grpc.RpcMethodHandler:
        """Wrap the handler with the request id, auth check and access log."""
        full = handler_call_details.method
        service, _ = split_method(full)
        needs_token = self._token is not None and service != HEALTH_SERVICE
        metadata = handler_call_details.invocation_metadata
        token = self._token

        def begin(context: grpc.ServicerContext) -> tuple[contextvars.Token[str], float]:
            rid = request_id_from(metadata)
            context.set_trailing_metadata(((REQUEST_ID_HEADER, rid),))
            reset = request_id_var.set(rid)
            if needs_token:
                auth = next((v for k, v in metadata or () if k == "authorization"), None)
                if not token_matches(auth, token or ""):
                    _log_call(full, grpc.StatusCode.UNAUTHENTICATED, 0.0)
                    _reset(reset)
                    context.abort(
                        grpc.StatusCode.UNAUTHENTICATED, "missing or invalid bearer token"
                    )
            return reset, time.perf_counter()

        def end(state: tuple[contextvars.Token[str], float], code: grpc.StatusCode) -> None:
            reset, start = state
            _log_call(full, code, time.perf_counter() - start)
            _reset(reset)

        unary, stream = status_observers(begin, end, check=_refuse_undecodable)
        wrapped = wrap_handler(handler, unary, stream)
        if handler.request_streaming or handler.request_deserializer is None:
            return wrapped
        return _with_tolerant_deserializer(wrapped)


class Undecodable:
    """Stands in for a request whose bytes are not a valid message of its type."""

    def __init__(self, error: Exception) -> None:
        self.error = error


def _refuse_undecodable(request: Any, context: grpc.ServicerContext) -> None:
    if isinstance(request, Undecodable):
        context.abort(
            grpc.StatusCode.INVALID_ARGUMENT, "request bytes are not a valid protobuf message"
        )


def _with_tolerant_deserializer(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    """Make a parse failure reach the behaviour (as :class:`Undecodable`), not grpcio.

    grpcio answers INTERNAL ("Exception deserializing request!") when the deserializer
    raises; malformed bytes are the client's fault, so the behaviour turns them into
    INVALID_ARGUMENT instead.
    """
    parse = handler.request_deserializer

    def tolerant(data: bytes) -> Any:
        try:
            return parse(data)
        except Exception as exc:
            return Undecodable(exc)

    kw = {"request_deserializer": tolerant, "response_serializer": handler.response_serializer}
    if handler.unary_unary is not None:
        return grpc.unary_unary_rpc_method_handler(handler.unary_unary, **kw)
    return grpc.unary_stream_rpc_method_handler(handler.unary_stream, **kw)


def _reset(token: contextvars.Token[str]) -> None:
    try:
        request_id_var.reset(token)
    except ValueError:  # a stream generator finalized on another thread
        pass


def _log_call(method: str, code: grpc.StatusCode, seconds: float) -> None:
    if code is grpc.StatusCode.INTERNAL:
        level = logging.WARNING
    elif method.startswith(f"/{HEALTH_SERVICE}/"):
        level = logging.DEBUG  # probes every few seconds would drown the log
    else:
        level = logging.INFO
    log.log(
        level,
        "call finished",
        extra={"method": method, "code": code.name, "duration_ms": round(seconds * 1000, 2)},
    )


# --- logs -----------------------------------------------------------------------------

_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message, request id, extras."""

    def format(self, record: logging.LogRecord) -> str:
        """Serialize ``record`` (extra fields passed with ``extra=`` are kept)."""
        doc: dict[str, Any] = {
            "ts": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        rid = getattr(record, "request_id", None) or request_id_var.get()
        if rid:
            doc["request_id"] = rid
        for key, value in vars(record).items():
            if key not in _STANDARD and key not in doc and key != "request_id":
                doc[key] = (
                    value if isinstance(value, (str, int, float, bool, type(None))) else str(value)
                )
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, ensure_ascii=False)


def configure_logging(level: str, stream: Any = None) -> logging.Handler:
    """Send the ``ispa_server`` loggers to ``stream`` (stderr) as JSON lines at ``level``.

    Returns the handler so callers (tests) can remove it again.
    """
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter())
    logger = logging.getLogger("ispa_server")
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
    return handler
