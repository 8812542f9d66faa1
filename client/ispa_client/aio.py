"""asyncio client for ``ispa.pose.v1.PoseService`` (grpc.aio), same surface as the sync one.

Example
-------
>>> async with AsyncPoseClient("localhost:50051") as client:
...     async with client.session("chair") as s:
...         stream = s.align_stream("chair.jpg")
...         async for step in stream:
...             print(step.index, step.updated)
...         result = await stream.result()
...     s2 = await client.session("sofa")     # or await it, then close it yourself
...     await s2.close()
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncGenerator, AsyncIterator, Awaitable, Callable, Generator
from types import TracebackType
from typing import Any, TypeVar

import grpc
import grpc.aio

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client import _messages as m
from ispa_client._transport import (
    CHANNEL_OPTIONS,
    HEALTH_CHECK_METHOD,
    call_metadata,
    decode_health_response,
    encode_health_request,
    remaining_time,
)
from ispa_client.client import DEFAULT_TARGET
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


class AsyncPoseClient:
    """asyncio twin of :class:`ispa_client.PoseClient`; same parameters.

    Create it inside a running event loop (grpc.aio channels bind to the loop).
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
        if credentials is not None:
            self._channel = grpc.aio.secure_channel(target, credentials, options=CHANNEL_OPTIONS)
        else:
            self._channel = grpc.aio.insecure_channel(target, options=CHANNEL_OPTIONS)
        self._stub = pose_pb2_grpc.PoseServiceStub(self._channel)
        self._health = self._channel.unary_unary(
            HEALTH_CHECK_METHOD,
            request_serializer=encode_health_request,
            response_deserializer=decode_health_response,
        )

    async def close(self) -> None:
        """Close the channel."""
        await self._channel.close()

    async def __aenter__(self) -> AsyncPoseClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def health(self, service: str = "") -> ServingStatus:
        """Ask ``grpc.health.v1.Health/Check``; ``""`` is the whole server."""
        status: ServingStatus = await self._invoke(self._health, service)
        return status

    async def templates(self, category: str | None = None) -> list[Template]:
        """List the server's templates, optionally of one category."""
        resp = await self._invoke(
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
    ) -> _SessionOpener:
        """Open a session: ``async with client.session("chair") as s`` or ``await``."""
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
        return _SessionOpener(self, req)

    async def relative_viewpoint(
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
        """See :meth:`ispa_client.PoseClient.relative_viewpoint`."""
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
        return m.relative(await self._invoke(self._stub.EstimateRelativeViewpoint, req))

    async def _invoke(
        self,
        method: Callable[..., Awaitable[T]],
        request: Any,
        *,
        session_id: str | None = None,
        policy: RetryPolicy | None = None,
    ) -> T:
        policy = policy or self._retries
        deadline = time.monotonic() + self.timeout
        metadata = call_metadata(self._token, session_id)
        attempt = 0
        while True:
            attempt += 1
            remaining = remaining_time(deadline)
            try:
                return await method(request, timeout=remaining, metadata=metadata)
            except grpc.RpcError as exc:
                if not await self._backoff(policy, exc, attempt, deadline):
                    raise from_rpc_error(exc) from exc

    async def _backoff(
        self, policy: RetryPolicy, exc: grpc.RpcError, attempt: int, deadline: float
    ) -> bool:
        code = exc.code() if callable(getattr(exc, "code", None)) else None
        if not policy.should_retry(code, attempt):
            return False
        wait = policy.backoff(attempt)
        if time.monotonic() + wait >= deadline:
            return False
        await asyncio.sleep(wait)
        return True


class _SessionOpener:
    """Awaitable and async context manager returned by ``AsyncPoseClient.session``."""

    def __init__(self, client: AsyncPoseClient, request: pose_pb2.CreateSessionRequest):
        self._client = client
        self._request = request
        self._session: AsyncSession | None = None

    async def _open(self) -> AsyncSession:
        resp = await self._client._invoke(
            self._client._stub.CreateSession, self._request, policy=NO_RETRY
        )
        return AsyncSession(self._client, resp)

    def __await__(self) -> Generator[Any, None, AsyncSession]:
        return self._open().__await__()

    async def __aenter__(self) -> AsyncSession:
        self._session = await self._open()
        return self._session

    async def __aexit__(self, exc_type: type[BaseException] | None, *exc_info: object) -> None:
        if self._session is not None:
            await self._session.__aexit__(exc_type, *exc_info)


class AsyncSession:
    """asyncio twin of :class:`ispa_client.Session`."""

    def __init__(self, client: AsyncPoseClient, msg: pose_pb2.Session) -> None:
        self._client = client
        self.session_id: str = msg.session_id
        self.template_id: str = msg.template_id
        self.category: str = msg.category
        self.options: SessionOptions = m.session_options(msg.options)
        self.closed = False

    def __repr__(self) -> str:
        return f"AsyncSession({self.session_id!r}, template_id={self.template_id!r})"

    async def align(
        self,
        image: ImageLike,
        box: m.BoxLike | None = None,
        *,
        tau: m.TauLike | None = None,
        max_iterations: int | None = None,
        start: Viewpoint | None = None,
        return_silhouette: bool = False,
    ) -> AlignmentResult:
        """See :meth:`ispa_client.Session.align`."""
        req = m.align_request(
            self.session_id, image, box, tau, max_iterations, start, return_silhouette
        )
        resp = await self._client._invoke(self._client._stub.Align, req, session_id=self.session_id)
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
    ) -> AsyncAlignStream:
        """``async for step in stream``, then ``await stream.result()``."""
        req = m.align_request(
            self.session_id, image, box, tau, max_iterations, start, return_silhouette
        )
        return AsyncAlignStream(self._client, req, self.session_id)

    async def transfer_parts(
        self,
        image: ImageLike,
        box: m.BoxLike | None = None,
        *,
        viewpoint: Viewpoint | None = None,
    ) -> PartsResult:
        """See :meth:`ispa_client.Session.transfer_parts`."""
        req = m.parts_request(self.session_id, image, box, viewpoint)
        resp = await self._client._invoke(
            self._client._stub.TransferParts, req, session_id=self.session_id
        )
        return m.parts(resp)

    async def relative_viewpoint(
        self,
        frame: ImageLike,
        reference: ImageLike,
        *,
        frame_box: m.BoxLike | None = None,
        reference_box: m.BoxLike | None = None,
        tau: m.TauLike | None = None,
        max_iterations: int | None = None,
    ) -> RelativeViewpoint:
        """See :meth:`ispa_client.Session.relative_viewpoint`."""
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
        resp = await self._client._invoke(
            self._client._stub.EstimateRelativeViewpoint, req, session_id=self.session_id
        )
        return m.relative(resp)

    async def close(self) -> None:
        """Close the session on the server (idempotent)."""
        if self.closed:
            return
        req = pose_pb2.CloseSessionRequest(session_id=self.session_id)
        await self._client._invoke(self._client._stub.CloseSession, req, session_id=self.session_id)
        self.closed = True

    async def __aenter__(self) -> AsyncSession:
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, *exc_info: object) -> None:
        if exc_type is None:
            await self.close()
            return
        # Already failing: the session expires on its own; keep the original error.
        with contextlib.suppress(IspaError):
            await self.close()


class AsyncAlignStream:
    """asyncio twin of :class:`ispa_client.AlignStream`.

    ``async for step in stream`` yields :class:`AlignmentStep` s;
    ``await stream.result()`` returns the final :class:`AlignmentResult`,
    consuming any steps not yet iterated.
    """

    def __init__(
        self, client: AsyncPoseClient, request: pose_pb2.AlignRequest, session_id: str
    ) -> None:
        self._client = client
        self._request = request
        self._session_id = session_id
        self._call: Any = None
        self._result: AlignmentResult | None = None
        self._cancelled = False
        self._steps = self._run()

    def __aiter__(self) -> AsyncIterator[AlignmentStep]:
        return self._steps

    async def result(self) -> AlignmentResult:
        """The final result; drains remaining steps first."""
        async for _ in self._steps:
            pass
        if self._result is None:
            raise Cancelled("stream was cancelled before its result arrived")
        return self._result

    async def cancel(self) -> None:
        """Stop the server-side alignment; ``result()`` then raises Cancelled."""
        self._cancelled = True
        if self._call is not None:
            self._call.cancel()
        await self._steps.aclose()

    async def _run(self) -> AsyncGenerator[AlignmentStep, None]:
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
                async for msg in self._call:
                    received = True
                    event = msg.WhichOneof("event")
                    if event == "step":
                        yield m.step(msg.step)
                    elif event == "result":
                        self._result = m.alignment(msg.result)
            except grpc.RpcError as exc:
                if self._cancelled:
                    return
                if received or not await client._backoff(client._retries, exc, attempt, deadline):
                    raise from_rpc_error(exc) from exc
                continue
            if self._result is None:
                raise InternalError("AlignStream ended without a result")
            return
