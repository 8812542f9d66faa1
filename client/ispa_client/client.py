"""Synchronous client for ``ispa.pose.v1.PoseService``.

Example
-------
>>> from ispa_client import PoseClient
>>> with PoseClient("localhost:50051") as client:
...     with client.session("chair", max_iterations=8) as s:
...         result = s.align("chair.jpg", box=(40, 30, 300, 280))
...     result.viewpoint
Viewpoint(azimuth=31.2, elevation=9.8, tilt=-0.4, distance=2.2)

Streaming the refinement (the final result is returned by ``stream.result()``,
which also drains any steps not yet iterated):

>>> with client.session("chair") as s:
...     stream = s.align_stream("chair.jpg")
...     for step in stream:
...         print(step.index, step.updated)
...     result = stream.result()
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Generator, Iterator
from types import TracebackType
from typing import Any, TypeVar

import grpc

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client import _messages as m
from ispa_client._transport import (
    HEALTH_CHECK_METHOD,
    call_metadata,
    decode_health_response,
    encode_health_request,
    remaining_time,
    secure_or_insecure,
)
from ispa_client.errors import Cancelled, InternalError, IspaError, from_rpc_error
from ispa_client.images import ImageLike
from ispa_client.retry import NO_RETRY, RetryPolicy
from ispa_client.types import (
    AlignmentResult,
    AlignmentStep,
    PartsResult,
    RelativeViewpoint,
    ServingStatus,
    SessionOptions,
    Template,
    Viewpoint,
)

T = TypeVar("T")

DEFAULT_TARGET = "localhost:50051"


class PoseClient:
    """A connection to an ispa server.

    Parameters
    ----------
    target : str
        ``host:port`` of the server (or a load balancer in front of replicas).
    timeout : float
        Deadline in seconds for every call, retries included.
    token : str, optional
        Sent as ``authorization: Bearer <token>`` metadata on every call.
    credentials : grpc.ChannelCredentials, optional
        TLS credentials (``grpc.ssl_channel_credentials()``); plaintext if None.
    retries : RetryPolicy
        Retry policy for UNAVAILABLE on idempotent calls.
    """

    def __init__(
        self,
        target: str = DEFAULT_TARGET,
        *,
        timeout: float = 30.0,
        token: str | None = None,
        credentials: grpc.ChannelCredentials | None = None,
        retries: RetryPolicy | None = None,
    ) -> None:
        self.target = target
        self.timeout = timeout
        self._token = token
        self._retries = retries if retries is not None else RetryPolicy()
        self._channel = secure_or_insecure(target, credentials)
        self._stub = pose_pb2_grpc.PoseServiceStub(self._channel)
        self._health = self._channel.unary_unary(
            HEALTH_CHECK_METHOD,
            request_serializer=encode_health_request,
            response_deserializer=decode_health_response,
        )

    # --- lifecycle -------------------------------------------------------------

    def close(self) -> None:
        """Close the channel; the client cannot be used afterwards."""
        self._channel.close()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- calls -----------------------------------------------------------------

    def health(self, service: str = "") -> ServingStatus:
        """Ask ``grpc.health.v1.Health/Check``; ``""`` is the whole server."""
        status: ServingStatus = self._invoke(self._health, service)
        return status

    def templates(self, category: str | None = None) -> list[Template]:
        """List the server's templates, optionally of one category."""
        resp = self._invoke(
            self._stub.ListTemplates, pose_pb2.ListTemplatesRequest(category=category or "")
        )
        return [m.template(t) for t in resp.templates]

    def session(
        self,
        category: str | None = None,
        *,
        template_id: str | None = None,
        image_size: int | None = None,
        tau: m.TauLike | None = None,
        max_iterations: int | None = None,
        coarse_hypotheses: int | None = None,
        flip_hypotheses: bool | None = None,
        consensus_guard_deg: float | None = None,
        max_jump_deg: float | None = None,
        mirror_average: bool | None = None,
    ) -> Session:
        """Open a session on a category's default template or on ``template_id``.

        Unset options take the server's defaults. Use the session as a context
        manager to close it on exit. Never retried (each call makes a session).
        """
        options = m.session_options_msg(
            image_size,
            tau,
            max_iterations,
            coarse_hypotheses,
            flip_hypotheses,
            consensus_guard_deg,
            max_jump_deg,
            mirror_average,
        )
        req = m.create_session_request(category, template_id, options)
        resp = self._invoke(self._stub.CreateSession, req, policy=NO_RETRY)
        return Session(self, resp)

    def relative_viewpoint(
        self,
        frame: ImageLike,
        reference: ImageLike,
        *,
        category: str,
        frame_box: m.BoxLike | None = None,
        reference_box: m.BoxLike | None = None,
        tau: m.TauLike | None = None,
        max_iterations: int | None = None,
    ) -> RelativeViewpoint:
        """How the camera that took ``frame`` must move to see the object as in ``reference``.

        Uses the category's default template without opening a session; see
        :meth:`Session.relative_viewpoint` to use a session's template and options.
        """
        req = m.relative_request(
            frame,
            reference,
            session_id=None,
            category=category,
            frame_box=frame_box,
            reference_box=reference_box,
            tau=tau,
            max_iterations=max_iterations,
        )
        return m.relative(self._invoke(self._stub.EstimateRelativeViewpoint, req))

    # --- plumbing --------------------------------------------------------------

    def _invoke(
        self,
        method: Callable[..., T],
        request: Any,
        *,
        session_id: str | None = None,
        policy: RetryPolicy | None = None,
    ) -> T:
        """One unary call with deadline, metadata and retries; errors mapped."""
        policy = policy or self._retries
        deadline = time.monotonic() + self.timeout
        metadata = call_metadata(self._token, session_id)
        attempt = 0
        while True:
            attempt += 1
            remaining = remaining_time(deadline)
            try:
                return method(request, timeout=remaining, metadata=metadata)
            except grpc.RpcError as exc:
                if not self._backoff(policy, exc, attempt, deadline):
                    raise from_rpc_error(exc) from exc

    def _backoff(
        self, policy: RetryPolicy, exc: grpc.RpcError, attempt: int, deadline: float
    ) -> bool:
        """Sleep before a retry and return True, or return False to give up."""
        code = exc.code() if callable(getattr(exc, "code", None)) else None
        if not policy.should_retry(code, attempt):
            return False
        wait = policy.backoff(attempt)
        if time.monotonic() + wait >= deadline:
            return False
        time.sleep(wait)
        return True


class Session:
    """An open session bound to one template. Close it, or use it in ``with``.

    Attributes
    ----------
    session_id : str
        Opaque id; sent in requests and in the ``x-ispa-session`` header.
    template_id, category : str
    options : SessionOptions
        The defaults in effect (server-resolved).
    """

    def __init__(self, client: PoseClient, msg: pose_pb2.Session) -> None:
        self._client = client
        self.session_id: str = msg.session_id
        self.template_id: str = msg.template_id
        self.category: str = msg.category
        self.options: SessionOptions = m.session_options(msg.options)
        self.closed = False

    def __repr__(self) -> str:
        return f"Session({self.session_id!r}, template_id={self.template_id!r})"

    def align(
        self,
        image: ImageLike,
        box: m.BoxLike | None = None,
        *,
        tau: m.TauLike | None = None,
        max_iterations: int | None = None,
        start: Viewpoint | None = None,
        return_silhouette: bool = False,
    ) -> AlignmentResult:
        """Estimate the viewpoint of the object in ``image``.

        Parameters
        ----------
        image : path, encoded bytes, (h, w, 3) uint8 array or PIL image
        box : (x0, y0, x1, y1) float pixels, optional
            The object's box (x right, y down, origin top-left); None = whole image.
        tau : float or (3,) float degrees, optional
            Stop when |delta| < tau on every axis; None = session default.
        max_iterations : int, optional
            1..50; None = session default.
        start : Viewpoint, optional
            Refine from here instead of running the coarse classifier.
        return_silhouette : bool
            Also return the template's mask at the final viewpoint.
        """
        req = m.align_request(
            self.session_id, image, box, tau, max_iterations, start, return_silhouette
        )
        resp = self._client._invoke(self._client._stub.Align, req, session_id=self.session_id)
        return m.alignment(resp)

    def align_stream(
        self,
        image: ImageLike,
        box: m.BoxLike | None = None,
        *,
        tau: m.TauLike | None = None,
        max_iterations: int | None = None,
        start: Viewpoint | None = None,
        return_silhouette: bool = False,
    ) -> AlignStream:
        """Like :meth:`align`, but iterate over the steps as the server makes them.

        Returns an :class:`AlignStream`: iterate it for :class:`AlignmentStep` s,
        then call ``stream.result()`` for the final :class:`AlignmentResult`.
        """
        req = m.align_request(
            self.session_id, image, box, tau, max_iterations, start, return_silhouette
        )
        return AlignStream(self._client, req, self.session_id)

    def transfer_parts(
        self,
        image: ImageLike,
        box: m.BoxLike | None = None,
        *,
        viewpoint: Viewpoint | None = None,
    ) -> PartsResult:
        """Transfer the template's part labels onto ``image``.

        ``viewpoint`` skips the server-side alignment; None aligns first.
        """
        req = m.parts_request(self.session_id, image, box, viewpoint)
        resp = self._client._invoke(
            self._client._stub.TransferParts, req, session_id=self.session_id
        )
        return m.parts(resp)

    def relative_viewpoint(
        self,
        frame: ImageLike,
        reference: ImageLike,
        *,
        frame_box: m.BoxLike | None = None,
        reference_box: m.BoxLike | None = None,
        tau: m.TauLike | None = None,
        max_iterations: int | None = None,
    ) -> RelativeViewpoint:
        """Like :meth:`PoseClient.relative_viewpoint`, with this session's template."""
        req = m.relative_request(
            frame,
            reference,
            session_id=self.session_id,
            category=None,
            frame_box=frame_box,
            reference_box=reference_box,
            tau=tau,
            max_iterations=max_iterations,
        )
        resp = self._client._invoke(
            self._client._stub.EstimateRelativeViewpoint, req, session_id=self.session_id
        )
        return m.relative(resp)

    def close(self) -> None:
        """Close the session on the server (idempotent; retried on UNAVAILABLE)."""
        if self.closed:
            return
        req = pose_pb2.CloseSessionRequest(session_id=self.session_id)
        self._client._invoke(self._client._stub.CloseSession, req, session_id=self.session_id)
        self.closed = True

    def __enter__(self) -> Session:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
            return
        # Already failing: the session expires on its own; keep the original error.
        with contextlib.suppress(IspaError):
            self.close()


class AlignStream:
    """The steps of one streamed alignment, then its result.

    Iterating yields :class:`AlignmentStep` as the server reports them (for
    every coarse hypothesis). :meth:`result` returns the final
    :class:`AlignmentResult` (equal to what ``Session.align`` returns),
    consuming any steps not yet iterated. The call is retried on UNAVAILABLE
    only until its first message has arrived.
    """

    def __init__(self, client: PoseClient, request: pose_pb2.AlignRequest, session_id: str):
        self._client = client
        self._request = request
        self._session_id = session_id
        self._call: Any = None
        self._result: AlignmentResult | None = None
        self._cancelled = False
        self._steps = self._run()

    def __iter__(self) -> Iterator[AlignmentStep]:
        return self

    def __next__(self) -> AlignmentStep:
        return next(self._steps)

    def result(self) -> AlignmentResult:
        """The final result; drains remaining steps first."""
        for _ in self._steps:
            pass
        if self._result is None:
            raise Cancelled("stream was cancelled before its result arrived")
        return self._result

    def cancel(self) -> None:
        """Stop the server-side alignment; ``result()`` then raises Cancelled."""
        self._cancelled = True
        if self._call is not None:
            self._call.cancel()
        self._steps.close()

    def __enter__(self) -> AlignStream:
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._result is None:
            self.cancel()

    def _run(self) -> Generator[AlignmentStep, None, None]:
        client = self._client
        deadline = time.monotonic() + client.timeout
        metadata = call_metadata(client._token, self._session_id)
        attempt = 0
        while True:
            attempt += 1
            received = False
            self._call = client._stub.AlignStream(
                self._request, timeout=remaining_time(deadline), metadata=metadata
            )
            try:
                for msg in self._call:
                    received = True
                    event = msg.WhichOneof("event")
                    if event == "step":
                        yield m.step(msg.step)
                    elif event == "result":
                        self._result = m.alignment(msg.result)
            except grpc.RpcError as exc:
                if self._cancelled:
                    return
                if received or not client._backoff(client._retries, exc, attempt, deadline):
                    raise from_rpc_error(exc) from exc
                continue
            if self._result is None:
                raise InternalError("AlignStream ended without a result")
            return
