"""The server's one settings class.

Values come, highest priority first, from keyword arguments (the CLI passes its flags
that way), ``ISPA_*`` environment variables, then the defaults below.  Nothing is read
at import time: build a :class:`ServerSettings` and pass it in.

Example
-------
>>> ServerSettings(port=0, max_sessions=4).max_sessions
4
>>> # ISPA_MAX_SESSIONS=8 ispa-server --port 50051
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from ispa_pose.limits import (
    DEFAULT_INFERENCE_THREADS,
    DEFAULT_MAX_IMAGE_PIXELS,
    IMAGE_SIZE_RANGE,
    MAX_HYPOTHESES,
    MAX_ITERATIONS_RANGE,
    MAX_TAU_DEG,
)
from ispa_pose.loop_settings import LoopSettings


class ServerSettings(BaseSettings):
    """Everything an ``ispa-server`` replica can be configured with (env prefix ``ISPA_``)."""

    model_config = SettingsConfigDict(
        env_prefix="ISPA_", extra="forbid", frozen=True, use_attribute_docstrings=True
    )

    host: str = "[::]"
    """Address the gRPC server binds to."""
    port: int = Field(default=50051, ge=0, le=65535)
    """gRPC port; 0 picks a free port (reported by the server after start)."""
    metrics_port: int | None = Field(default=9464, ge=0, le=65535)
    """Port of the Prometheus ``/metrics`` HTTP endpoint; 0 picks a free port; unset disables it."""
    metrics_host: str = "0.0.0.0"
    """Address the metrics endpoint binds to."""

    models_dir: Path = Path("models")
    """Folder with ``manifest.json`` and the four ONNX networks."""
    templates_dir: Path = Path("templates")
    """Template store (``registry.json`` plus one folder per template)."""
    verify_models: bool = True
    """Check every ONNX file's sha256 against the manifest at start-up."""
    inference_threads: int = Field(default=DEFAULT_INFERENCE_THREADS, ge=0)
    """onnxruntime intra-op threads per network; 0: onnxruntime's default (one per core).
    One thread measured best: the same single-client latency at half the CPU per Align,
    because onnxruntime's threads spin between the small per-iteration runs."""

    max_sessions: int = Field(default=32, ge=1)
    """Most sessions (each owning a warmed renderer) held at once; least recently used idle
    sessions are evicted past it, and RESOURCE_EXHAUSTED is returned when none is idle."""
    session_ttl_s: float = Field(default=600.0, gt=0)
    """A session unused for this many seconds is closed (a later call rebuilds it from its id)."""
    lazy_sessions: bool = False
    """CreateSession only checks the template and options and returns the id; the first
    call with it builds the renderer on whichever replica the balancer routes it to. Set
    it behind a session-hashing balancer: CreateSession carries no session header yet and
    lands on any replica, so an eagerly built session is usually built where its calls
    will never go (and holds a slot there until LRU or TTL)."""
    max_workers: int = Field(default=16, ge=1)
    """Threads serving RPCs (at most this many calls run at once; more wait in a queue)."""
    max_concurrent_rpcs: int | None = Field(default=None, ge=1)
    """Calls accepted at once (running plus queued); beyond it RESOURCE_EXHAUSTED (load
    shedding). Unlimited when unset."""

    batching: bool = True
    """Batch concurrent network calls from different sessions into one onnxruntime run."""
    max_batch: int = Field(default=16, ge=1)
    """Largest batch (rows on axis 0) the batcher sends to one network run."""
    max_delay_ms: float = Field(default=0.0, ge=0)
    """How long the batcher waits for more calls after the first one of a batch, milliseconds.

    0 (the default): never wait; a run takes every call that queued while the previous
    run of that network was busy.  Waiting measured slower on 2 cores once template
    renders got cheap (docs/performance.md, runs 11–13)."""

    render_processes: int | None = Field(default=None, ge=0, le=64)
    """Worker processes that host the sessions' renderers; 0: render in the server
    process; unset: one per core this process may run on (at most 4), or 0 on a single
    core. llvmpipe draws one frame at a time per process, so concurrent sessions only
    render in parallel from separate processes (docs/performance.md)."""
    render_timeout_s: float | None = Field(default=10.0, gt=0)
    """Longest a template frame may take before its call fails (UNAVAILABLE) and the
    session is dropped, so a hung driver costs one call instead of a thread and a session
    for ever; a normal frame takes 5-100 ms. Unset: frames render on the RPC thread,
    without a watchdog."""

    max_message_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)
    """Largest gRPC message received or sent, bytes."""
    max_image_pixels: int = Field(default=DEFAULT_MAX_IMAGE_PIXELS, ge=1)
    """Largest image accepted (width·height, pixels), checked before decoding."""

    grace_period_s: float = Field(default=10.0, ge=0)
    """On SIGTERM, how long in-flight calls may run before they are cancelled, seconds."""
    drain_delay_s: float = Field(default=0.0, ge=0)
    """On SIGTERM, how long to keep answering (health NOT_SERVING, new calls UNAVAILABLE) before
    the listener stops, so load balancers notice; seconds."""

    token: SecretStr | None = None
    """When set, every call except health checks needs ``authorization: Bearer <token>``."""
    tls_cert: Path | None = None
    """PEM certificate chain; with ``tls_key`` the server speaks TLS only."""
    tls_key: Path | None = None
    """PEM private key for ``tls_cert``."""

    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    """Level of the JSON-lines log written to stderr."""

    default_image_size: int | None = Field(
        default=None, ge=IMAGE_SIZE_RANGE[0], le=IMAGE_SIZE_RANGE[1]
    )
    """Template render size of sessions that do not choose one, pixels; unset: the size the
    networks were trained against (:data:`~ispa_pose.limits.DEFAULT_IMAGE_SIZE` = 192 for
    the shipped 160² networks, 1.2× the input side for others)."""
    # The loop's defaults are the model set's (ispa_pose.loop_settings.LoopSettings, its
    # manifest's measured point); each variable below, when set, overrides one field.
    default_max_iterations: int | None = Field(
        default=None, ge=MAX_ITERATIONS_RANGE[0], le=MAX_ITERATIONS_RANGE[1]
    )
    """Refinement iterations of sessions that do not choose a number (unset: the model set's)."""
    default_tau_deg: float | None = Field(default=None, ge=0, le=MAX_TAU_DEG)
    """Convergence tolerance on every axis for sessions that do not choose one, degrees
    (unset: the model set's)."""
    default_coarse_hypotheses: int | None = Field(default=None, ge=1, le=MAX_HYPOTHESES)
    """Coarse hypotheses refined by sessions that do not choose a number (unset: the model set's)."""
    default_flip_hypotheses: bool | None = None
    """Whether sessions that do not choose also refine each hypothesis turned by 180°
    (unset: the model set's)."""
    default_consensus_guard_deg: float | None = Field(default=None, ge=0, le=180)
    """The consensus guard of sessions that do not choose one, degrees (0: off; unset: the
    model set's)."""
    default_max_jump_deg: float | None = Field(default=None, gt=0, le=180)
    """The largest azimuth turn of a refinement step after a hypothesis' first, for
    sessions that do not choose one, degrees (180: off; unset: the model set's)."""
    default_mirror_average: bool | None = None
    """Whether sessions that do not choose run CNN_R's left/right self-ensemble in every
    step (~1.4× the latency; unset: the model set's)."""

    def loop(self, model_set: LoopSettings) -> LoopSettings:
        """The loop settings of sessions that choose none: ``model_set``'s (the model
        set's :attr:`~ispa_pose.model_set.ModelSet.loop`) with these overrides."""
        return model_set.with_overrides(
            max_iterations=self.default_max_iterations,
            tau_deg=self.default_tau_deg,
            hypotheses=self.default_coarse_hypotheses,
            flip=self.default_flip_hypotheses,
            guard_deg=self.default_consensus_guard_deg,
            max_jump_deg=self.default_max_jump_deg,
            mirror_average=self.default_mirror_average,
        )

    @model_validator(mode="after")
    def _tls_pair(self) -> ServerSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key must be given together")
        return self

    @property
    def render_workers(self) -> int:
        """``render_processes`` with "unset" resolved for this machine."""
        if self.render_processes is not None:
            return self.render_processes
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        return 0 if cores < 2 else min(cores, 4)

    @property
    def tls(self) -> bool:
        """True when the server listens with TLS."""
        return self.tls_cert is not None
