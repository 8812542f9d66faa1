"""Retry policy: exponential backoff with full jitter, UNAVAILABLE only.

Only idempotent calls are retried, and only when the server answered
UNAVAILABLE (a replica starting, draining or unreachable): ListTemplates,
CloseSession, Align, AlignStream (only before its first message arrives),
EstimateRelativeViewpoint, TransferParts and health checks. CreateSession is
never retried, because a retry after a lost response would leak a session.
The client's ``timeout`` bounds the whole call, retries and waits included.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

import grpc


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently to retry UNAVAILABLE on idempotent calls.

    The wait before retry ``n`` (1-based) is drawn uniformly from
    ``[0, min(max_backoff, initial_backoff * multiplier ** (n - 1))]``
    ("full jitter"), and never extends past the call's deadline.

    Examples
    --------
    >>> RetryPolicy()                     # up to 4 attempts, 0.1 s, 0.2 s, 0.4 s caps
    >>> RetryPolicy(max_attempts=1)       # never retry
    >>> PoseClient("ispa:50051", retries=RetryPolicy(max_attempts=6, max_backoff=2.0))
    """

    max_attempts: int = 4
    """Attempts in total, the first included (1 disables retries)."""
    initial_backoff: float = 0.1
    """Cap of the first wait, seconds."""
    max_backoff: float = 5.0
    """Largest cap of any wait, seconds."""
    multiplier: float = 2.0
    """Growth of the cap from one retry to the next."""

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be >= 1")
        if self.initial_backoff < 0 or self.max_backoff < 0 or self.multiplier < 1:
            raise ValueError("backoffs must be >= 0 and multiplier >= 1")

    def backoff(self, retry: int, rng: random.Random | None = None) -> float:
        """Seconds to wait before retry number ``retry`` (1-based)."""
        cap = min(self.max_backoff, self.initial_backoff * self.multiplier ** (retry - 1))
        return (rng or random).uniform(0.0, cap)

    def should_retry(self, code: grpc.StatusCode | None, attempt: int) -> bool:
        """Whether attempt number ``attempt`` (1-based) that failed with ``code`` is retried."""
        return code == grpc.StatusCode.UNAVAILABLE and attempt < self.max_attempts


NO_RETRY = RetryPolicy(max_attempts=1)
"""A policy that never retries (used for CreateSession)."""
