"""The server's domain errors and the one table that maps them to gRPC status codes.

The exceptions carry no transport codes; only :data:`STATUS_TABLE` knows them::

    ServerError                     base of the errors below
    ├── InvalidRequest              INVALID_ARGUMENT: malformed field, option out of range
    │   ├── InvalidImage            undecodable, empty, wrong raw byte count
    │   ├── ImageTooLarge           more pixels than the server's limit
    │   └── InvalidSessionId        not a session id this server could have issued
    ├── UnknownSession              NOT_FOUND: the id names a template the server lacks
    ├── SessionLimitReached         RESOURCE_EXHAUSTED: cap reached, nothing idle to evict
    ├── NotReady                    UNAVAILABLE: still loading, or draining
    ├── AuthenticationFailed        UNAUTHENTICATED: missing or wrong bearer token
    └── NotImplementedYet           UNIMPLEMENTED

    aligner.InvalidInput            INVALID_ARGUMENT (box outside the image, bad tau, ...)
    templates.UnknownTemplate       NOT_FOUND
    aligner.AlignmentCancelled      CANCELLED (the caller left; nobody reads the status)
    rendering.RenderTimedOut        UNAVAILABLE (the session was dropped; a retry rebuilds it)
    anything else                   INTERNAL with a generic message; details only in the log
"""

from __future__ import annotations

from dataclasses import dataclass

import grpc

from ispa_pose.aligner import AlignmentCancelled, InvalidInput
from ispa_pose.rendering import RenderTimedOut
from ispa_pose.templates import UnknownTemplate


class ServerError(Exception):
    """Base of the server's own domain errors; the message is safe to show to clients."""


class InvalidRequest(ServerError, ValueError):
    """A request field is malformed or out of range."""


class InvalidImage(InvalidRequest):
    """The image cannot be decoded, is empty, or its raw bytes do not match its size."""


class ImageTooLarge(InvalidRequest):
    """The image has more pixels than ``max_image_pixels``."""


class InvalidSessionId(InvalidRequest):
    """The string is not a well-formed session id."""


class UnknownSession(ServerError, LookupError):
    """The session id is well formed but cannot be served here (its template is unknown)."""


class SessionLimitReached(ServerError):
    """Every session slot is taken by a session with a call in flight."""


class NotReady(ServerError):
    """The replica is still loading its models, or it is draining."""


class AuthenticationFailed(ServerError):
    """The bearer token is missing or wrong."""


class NotImplementedYet(ServerError, NotImplementedError):
    """The RPC exists in the API but this server does not implement it yet."""


STATUS_TABLE: tuple[tuple[type[BaseException], grpc.StatusCode], ...] = (
    (InvalidRequest, grpc.StatusCode.INVALID_ARGUMENT),
    (InvalidInput, grpc.StatusCode.INVALID_ARGUMENT),
    (UnknownSession, grpc.StatusCode.NOT_FOUND),
    (UnknownTemplate, grpc.StatusCode.NOT_FOUND),
    (SessionLimitReached, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (NotReady, grpc.StatusCode.UNAVAILABLE),
    (AuthenticationFailed, grpc.StatusCode.UNAUTHENTICATED),
    (NotImplementedYet, grpc.StatusCode.UNIMPLEMENTED),
    (AlignmentCancelled, grpc.StatusCode.CANCELLED),
    (RenderTimedOut, grpc.StatusCode.UNAVAILABLE),
)
"""Domain exception type → status code, first match wins (subclasses before bases)."""

INTERNAL_MESSAGE = "internal error"
"""What clients see for unexpected failures; the details go to the log only."""


@dataclass(frozen=True)
class Status:
    """What one failed call returns: a code, a client-safe message, and whether it was expected."""

    code: grpc.StatusCode
    message: str
    expected: bool


def status_for(exc: BaseException, request_id: str = "") -> Status:
    """Map an exception raised while serving a call to the status the client gets.

    Domain errors keep their message (it was written for clients); anything else becomes
    INTERNAL with a generic message that names the request id for the log.
    """
    for kind, code in STATUS_TABLE:
        if isinstance(exc, kind):
            return Status(code, _client_message(exc), expected=True)
    suffix = f" (request id {request_id})" if request_id else ""
    return Status(grpc.StatusCode.INTERNAL, INTERNAL_MESSAGE + suffix, expected=False)


def _client_message(exc: BaseException) -> str:
    # LookupError's str() of a KeyError-like exception is quoted; keep messages plain and short.
    text = str(exc.args[0]) if len(exc.args) == 1 else str(exc)
    return (text or type(exc).__name__)[:500]
