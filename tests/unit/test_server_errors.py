"""The domain error → status code table."""

from __future__ import annotations

import grpc
import pytest

from ispa_pose.aligner import AlignmentCancelled, InvalidInput
from ispa_pose.templates import UnknownTemplate
from ispa_server import errors
from ispa_server.errors import status_for

C = grpc.StatusCode


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (errors.InvalidRequest("tau must be >= 0"), C.INVALID_ARGUMENT),
        (errors.InvalidImage("cannot decode"), C.INVALID_ARGUMENT),
        (errors.ImageTooLarge("too many pixels"), C.INVALID_ARGUMENT),
        (errors.InvalidSessionId("malformed"), C.INVALID_ARGUMENT),
        (InvalidInput("box outside the image"), C.INVALID_ARGUMENT),
        (UnknownTemplate("no template for category 'lamp'"), C.NOT_FOUND),
        (errors.UnknownSession("session names template 'x'"), C.NOT_FOUND),
        (errors.SessionLimitReached("all busy"), C.RESOURCE_EXHAUSTED),
        (errors.NotReady("starting"), C.UNAVAILABLE),
        (errors.AuthenticationFailed("bad token"), C.UNAUTHENTICATED),
        (errors.NotImplementedYet("later"), C.UNIMPLEMENTED),
        (AlignmentCancelled(), C.CANCELLED),
    ],
)
def test_domain_errors_keep_their_message(exc: Exception, code: grpc.StatusCode) -> None:
    status = status_for(exc)
    assert status.code is code and status.expected
    if exc.args:
        assert status.message == exc.args[0]


def test_lookup_messages_are_not_quoted() -> None:
    # str(KeyError-like) adds quotes; clients should see the plain message.
    assert (
        status_for(UnknownTemplate("no template with id 'x'")).message == "no template with id 'x'"
    )


@pytest.mark.parametrize(
    "exc",
    [RuntimeError("secret path /srv/models"), KeyError("k"), ZeroDivisionError(), ValueError("v")],
)
def test_anything_else_is_internal_without_details(exc: Exception) -> None:
    status = status_for(exc, request_id="abc123")
    assert status.code is C.INTERNAL and not status.expected
    assert status.message == "internal error (request id abc123)"
    assert "secret" not in status.message


def test_table_has_no_shadowed_entries() -> None:
    kinds = [k for k, _ in errors.STATUS_TABLE]
    for i, k in enumerate(kinds):
        for earlier in kinds[:i]:
            assert not issubclass(k, earlier), f"{k} is shadowed by {earlier}"


def test_domain_errors_carry_no_codes() -> None:
    for name in dir(errors):
        obj = getattr(errors, name)
        if isinstance(obj, type) and issubclass(obj, errors.ServerError):
            assert not any(isinstance(v, grpc.StatusCode) for v in vars(obj).values())
