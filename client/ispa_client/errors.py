"""Exceptions raised by the ispa client.

Every failure of a call surfaces as one ``IspaError`` subclass, chosen from the
gRPC status code (the original ``grpc.RpcError`` is chained as ``__cause__``)::

    IspaError                      any failure; .code is the grpc.StatusCode or None
    ├── InvalidArgument            INVALID_ARGUMENT, OUT_OF_RANGE; also bad local
    │                              input (image array shape/dtype, box, tau)
    ├── NotFound                   NOT_FOUND: unknown category / template / service
    ├── FailedPrecondition         FAILED_PRECONDITION
    ├── ResourceExhausted          RESOURCE_EXHAUSTED: session cap, load shedding
    ├── Unauthenticated            UNAUTHENTICATED: missing or bad token
    ├── PermissionDenied           PERMISSION_DENIED
    ├── Unavailable                UNAVAILABLE: retried on idempotent calls first
    ├── DeadlineExceeded           DEADLINE_EXCEEDED: the client timeout expired
    ├── Cancelled                  CANCELLED
    ├── Unimplemented              UNIMPLEMENTED: server older than this client
    └── InternalError              INTERNAL, UNKNOWN, DATA_LOSS and anything else

Example
-------
>>> try:
...     client.session("lamp")
... except NotFound as exc:
...     print("no such category:", exc.details)
"""

from __future__ import annotations

import grpc

__all__ = [
    "Cancelled",
    "DeadlineExceeded",
    "FailedPrecondition",
    "InternalError",
    "InvalidArgument",
    "IspaError",
    "NotFound",
    "PermissionDenied",
    "ResourceExhausted",
    "Unauthenticated",
    "Unavailable",
    "Unimplemented",
    "from_rpc_error",
]


class IspaError(Exception):
    """Base class of every error raised by the client.

    Attributes
    ----------
    code : grpc.StatusCode or None
        The status the server (or the gRPC runtime) returned; None for errors
        detected locally before any call was made.
    details : str
        The status message.
    """

    def __init__(self, details: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(details)
        self.details = details
        self.code = code

    def __str__(self) -> str:
        if self.code is None:
            return self.details
        return f"{self.code.name}: {self.details}"


class InvalidArgument(IspaError):
    """The request was malformed (bad image, box, tau, iteration count …)."""


class NotFound(IspaError):
    """An unknown category, template id or health service name."""


class FailedPrecondition(IspaError):
    """The server is not in a state to serve the call (e.g. no models loaded)."""


class ResourceExhausted(IspaError):
    """The server's session cap is reached or it is shedding load."""


class Unauthenticated(IspaError):
    """The bearer token is missing or invalid."""


class PermissionDenied(IspaError):
    """The token is valid but not allowed to make this call."""


class Unavailable(IspaError):
    """The server could not be reached or is draining; retried when idempotent."""


class DeadlineExceeded(IspaError):
    """The call's deadline (the client's ``timeout``) expired."""


class Cancelled(IspaError):
    """The call was cancelled."""


class Unimplemented(IspaError):
    """The server does not implement this RPC (an older server version)."""


class InternalError(IspaError):
    """The server failed; details are in its logs."""


_BY_CODE: dict[grpc.StatusCode, type[IspaError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.OUT_OF_RANGE: InvalidArgument,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
    grpc.StatusCode.CANCELLED: Cancelled,
    grpc.StatusCode.UNIMPLEMENTED: Unimplemented,
}


def error_class(code: grpc.StatusCode) -> type[IspaError]:
    """Return the exception class for a status code (``InternalError`` if unmapped)."""
    return _BY_CODE.get(code, InternalError)


def from_rpc_error(exc: grpc.RpcError) -> IspaError:
    """Convert a ``grpc.RpcError`` (sync or aio) into the matching ``IspaError``.

    Use as ``raise from_rpc_error(exc) from exc``.
    """
    code_fn = getattr(exc, "code", None)
    details_fn = getattr(exc, "details", None)
    code = code_fn() if callable(code_fn) else grpc.StatusCode.UNKNOWN
    if not isinstance(code, grpc.StatusCode):
        code = grpc.StatusCode.UNKNOWN
    details = details_fn() if callable(details_fn) else None
    return error_class(code)(details or code.name.lower(), code)
