"""Python SDK for the ispa viewpoint service (``ispa.pose.v1.PoseService``).

>>> from ispa_client import PoseClient
>>> with PoseClient("localhost:50051") as client, client.session("chair") as s:
...     result = s.align("chair.jpg")

Angles are degrees, the object frame is PASCAL3D+ (+z up, front facing −y);
see :mod:`ispa_client.types`. Errors are :class:`IspaError` subclasses; see
:mod:`ispa_client.errors`. This package needs only grpcio, protobuf, numpy and
pillow.
"""

from ispa_client.aio import AsyncAlignStream, AsyncPoseClient, AsyncSession
from ispa_client.client import AlignStream, PoseClient, Session
from ispa_client.errors import (
    Cancelled,
    DeadlineExceeded,
    FailedPrecondition,
    InternalError,
    InvalidArgument,
    IspaError,
    NotFound,
    PermissionDenied,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
    Unimplemented,
)
from ispa_client.retry import RetryPolicy
from ispa_client.types import (
    AlignmentResult,
    AlignmentStep,
    HypothesisResult,
    PartsResult,
    RelativeViewpoint,
    ServingStatus,
    SessionOptions,
    StepTimings,
    Template,
    Timings,
    Viewpoint,
    ViewpointDelta,
)

__version__ = "0.1.0"

__all__ = [
    "AlignStream",
    "AlignmentResult",
    "AlignmentStep",
    "AsyncAlignStream",
    "AsyncPoseClient",
    "AsyncSession",
    "Cancelled",
    "DeadlineExceeded",
    "FailedPrecondition",
    "HypothesisResult",
    "InternalError",
    "InvalidArgument",
    "IspaError",
    "NotFound",
    "PartsResult",
    "PermissionDenied",
    "PoseClient",
    "RelativeViewpoint",
    "ResourceExhausted",
    "RetryPolicy",
    "ServingStatus",
    "Session",
    "SessionOptions",
    "StepTimings",
    "Template",
    "Timings",
    "Unauthenticated",
    "Unavailable",
    "Unimplemented",
    "Viewpoint",
    "ViewpointDelta",
    "__version__",
]
