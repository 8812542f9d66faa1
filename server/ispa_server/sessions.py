"""Sessions: self-describing ids, and the store of warmed renderers (no grpc).

Session ids
-----------
``v1.<payload>.<nonce>`` where ``payload`` is unpadded base64url of the canonical JSON
``{"o": {"h": k, "i": n, "s": size, "t": [τθ, τφ, τψ]}, "t": template_id}`` and
``nonce`` 16 random bytes (22 base64url characters).  Everything a replica needs to
rebuild the session is in the id, so a restart or a re-route costs one renderer warm-up,
not a client error.  Decoding is strict: the id must re-encode to exactly the same
string, every option must be in range, and no other keys are allowed.  Ids are not
signed: a client can forge one, but it could equally ask CreateSession for the same
session, so nothing is gained.

The store
---------
:class:`SessionStore` maps ids to sessions, each owning one renderer.  A session with a
call in flight is never evicted or expired.  Past ``max_sessions`` the least recently
used idle session is evicted; when every session is busy,
:class:`~ispa_server.errors.SessionLimitReached`.  Sessions idle for longer than the TTL
are closed by :meth:`SessionStore.sweep`.  :meth:`SessionStore.acquire` of a valid id
that is not in the store rebuilds the session transparently.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

from ispa_pose.limits import IMAGE_SIZE_RANGE, MAX_HYPOTHESES, MAX_ITERATIONS_RANGE, MAX_TAU_DEG
from ispa_pose.loop_settings import LoopSettings
from ispa_pose.preprocess import INPUT_SIZE, template_render_side
from ispa_server.errors import InvalidSessionId, SessionLimitReached
from ispa_server.settings import ServerSettings

ID_VERSION = "v1"
MAX_ID_LENGTH = 512
_B64 = re.compile(r"^[A-Za-z0-9_-]+$")
_NONCE = re.compile(r"^[A-Za-z0-9_-]{22}$")
_TEMPLATE_ID = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class SessionOptions:
    """Options in effect for a session (every field resolved).

    Attributes
    ----------
    image_size : int
        Side of the template renders, pixels.
    tau : (3,) float
        Default convergence tolerance (azimuth, elevation, tilt), degrees.
    max_iterations : int
        Default maximum refinement iterations.
    coarse_hypotheses : int
        Coarse hypotheses refined per alignment.
    flip_hypotheses : bool
        Also refine each hypothesis turned by 180° in azimuth.
    consensus_guard_deg : float
        The consensus guard (:attr:`~ispa_pose.aligner.AlignOptions.guard_deg`), degrees;
        0 is off.
    max_jump_deg : float
        The largest azimuth turn of a step after a hypothesis' first
        (:attr:`~ispa_pose.aligner.AlignOptions.max_jump_deg`), degrees; 180 is off.
    mirror_average : bool
        CNN_R's left/right self-ensemble in every step
        (:attr:`~ispa_pose.aligner.AlignOptions.mirror_average`).
    """

    image_size: int
    tau: tuple[float, float, float]
    max_iterations: int
    coarse_hypotheses: int
    flip_hypotheses: bool
    consensus_guard_deg: float
    max_jump_deg: float
    mirror_average: bool

    @classmethod
    def from_loop(cls, loop: LoopSettings, image_size: int) -> SessionOptions:
        """A session rendering at ``image_size`` that runs the loop with ``loop``."""
        return cls(
            image_size=image_size,
            tau=loop.tau_deg,
            max_iterations=loop.max_iterations,
            coarse_hypotheses=loop.hypotheses,
            flip_hypotheses=loop.flip,
            consensus_guard_deg=loop.guard_deg,
            max_jump_deg=loop.max_jump_deg,
            mirror_average=loop.mirror_average,
        )

    @property
    def loop(self) -> LoopSettings:
        """The loop settings this session runs with (raises ``InvalidLoopSettings`` when
        out of range: check :func:`option_problems` first)."""
        return LoopSettings(
            max_iterations=self.max_iterations,
            tau_deg=self.tau,
            hypotheses=self.coarse_hypotheses,
            flip=self.flip_hypotheses,
            guard_deg=self.consensus_guard_deg,
            max_jump_deg=self.max_jump_deg,
            mirror_average=self.mirror_average,
        )


def option_problems(o: SessionOptions) -> list[str]:
    """Human-readable reasons why ``o`` is out of range (empty when valid)."""
    out = []
    lo, hi = IMAGE_SIZE_RANGE
    if not (isinstance(o.image_size, int) and lo <= o.image_size <= hi):
        out.append(f"image_size must be in {lo}..{hi}")
    lo, hi = MAX_ITERATIONS_RANGE
    if not (isinstance(o.max_iterations, int) and lo <= o.max_iterations <= hi):
        out.append(f"max_iterations must be in {lo}..{hi}")
    if not (isinstance(o.coarse_hypotheses, int) and 1 <= o.coarse_hypotheses <= MAX_HYPOTHESES):
        out.append(f"coarse_hypotheses must be in 1..{MAX_HYPOTHESES}")
    if len(o.tau) != 3 or not all(
        isinstance(t, float) and math.isfinite(t) and 0.0 <= t <= MAX_TAU_DEG for t in o.tau
    ):
        out.append(f"tau must be three finite angles in 0..{MAX_TAU_DEG:g} degrees")
    g = o.consensus_guard_deg
    if not (isinstance(g, float) and math.isfinite(g) and 0.0 <= g <= 180.0):
        out.append("consensus_guard_deg must be a finite angle in 0..180 degrees")
    j = o.max_jump_deg
    if not (isinstance(j, float) and math.isfinite(j) and 0.0 < j <= 180.0):
        out.append("max_jump_deg must be a finite angle in (0, 180] degrees")
    return out


def default_options(
    settings: ServerSettings, loop: LoopSettings, input_size: int = INPUT_SIZE
) -> SessionOptions:
    """Session options for sessions that choose none: the model set's ``loop`` settings
    with the server's ``ISPA_DEFAULT_*`` overrides, for networks with a ``input_size``²
    input (the manifest's)."""
    image_size = settings.default_image_size
    if image_size is None:  # as trained: DEFAULT_IMAGE_SIZE for the shipped 160² networks
        image_size = template_render_side(input_size)
    return SessionOptions.from_loop(settings.loop(loop), image_size)


@dataclass(frozen=True)
class SessionSpec:
    """What a session is: its template and options (everything its id encodes)."""

    template_id: str
    options: SessionOptions


def _b64encode(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


def _b64decode(text: str) -> bytes:
    if not _B64.match(text) or len(text) % 4 == 1:
        raise InvalidSessionId("malformed session id")
    try:
        return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))
    except (binascii.Error, ValueError) as exc:
        raise InvalidSessionId("malformed session id") from exc


def _payload(spec: SessionSpec) -> str:
    o = spec.options
    opts: dict[str, Any] = {
        "h": o.coarse_hypotheses,
        "i": o.max_iterations,
        "s": o.image_size,
        "t": [float(t) for t in o.tau],
    }
    if o.flip_hypotheses:  # absent = off, so ids minted before the option stay valid
        opts["f"] = True
    if o.consensus_guard_deg:  # likewise
        opts["g"] = float(o.consensus_guard_deg)
    if o.max_jump_deg != 180.0:  # likewise: absent = off
        opts["j"] = float(o.max_jump_deg)
    if o.mirror_average:  # likewise
        opts["m"] = True
    doc = {"o": opts, "t": spec.template_id}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return _b64encode(text.encode("utf-8"))


def new_nonce() -> str:
    """16 random bytes, base64url (22 characters)."""
    return _b64encode(secrets.token_bytes(16))


def encode_session_id(spec: SessionSpec, nonce: str | None = None) -> str:
    """The self-describing id of a session (a fresh random nonce unless one is given)."""
    nonce = new_nonce() if nonce is None else nonce
    if not _NONCE.match(nonce):
        raise ValueError("nonce must be 22 base64url characters")
    return f"{ID_VERSION}.{_payload(spec)}.{nonce}"


def decode_session_id(session_id: str) -> SessionSpec:
    """Parse and strictly validate a session id.

    Raises
    ------
    InvalidSessionId
        Anything but an id :func:`encode_session_id` could have produced with valid
        options. Whether the template exists is not checked here.
    """
    if not isinstance(session_id, str) or not session_id:
        raise InvalidSessionId("session id is empty")
    if len(session_id) > MAX_ID_LENGTH:
        raise InvalidSessionId("malformed session id (too long)")
    parts = session_id.split(".")
    if len(parts) != 3 or parts[0] != ID_VERSION:
        raise InvalidSessionId("malformed session id (expected v1.<payload>.<nonce>)")
    _, payload, nonce = parts
    if not _NONCE.match(nonce):
        raise InvalidSessionId("malformed session id (bad nonce)")
    try:
        doc = json.loads(_b64decode(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InvalidSessionId("malformed session id (bad payload)") from exc
    spec = _spec_from_doc(doc)
    if _payload(spec) != payload:
        raise InvalidSessionId("malformed session id (not in canonical form)")
    return spec


def _spec_from_doc(doc: Any) -> SessionSpec:
    bad = InvalidSessionId("malformed session id (bad payload)")
    if not isinstance(doc, dict) or set(doc) != {"o", "t"}:
        raise bad
    o, tid = doc["o"], doc["t"]
    if not isinstance(tid, str) or not _TEMPLATE_ID.match(tid):
        raise bad
    if not isinstance(o, dict) or not {"h", "i", "s", "t"} <= set(o) <= {
        "f",
        "g",
        "h",
        "i",
        "j",
        "m",
        "s",
        "t",
    }:
        raise bad
    if o.get("f", True) is not True:  # present only when on
        raise bad
    if not isinstance(o.get("g", 1.0), float) or o.get("g") == 0.0:  # present only when on
        raise bad
    if not isinstance(o.get("j", 1.0), float) or o.get("j") == 180.0:  # present only when on
        raise bad
    if o.get("m", True) is not True:  # present only when on
        raise bad
    ints = [o["h"], o["i"], o["s"]]
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in ints):
        raise bad
    tau = o["t"]
    if not isinstance(tau, list) or not all(isinstance(t, float) for t in tau):
        raise bad
    options = SessionOptions(
        image_size=o["s"],
        tau=tuple(tau),
        max_iterations=o["i"],
        coarse_hypotheses=o["h"],
        flip_hypotheses="f" in o,
        consensus_guard_deg=o.get("g", 0.0),
        max_jump_deg=o.get("j", 180.0),
        mirror_average="m" in o,
    )  # type: ignore[arg-type]
    problems = option_problems(options)
    if problems:
        raise InvalidSessionId("malformed session id (" + "; ".join(problems) + ")")
    return SessionSpec(template_id=tid, options=options)


# --- the store ------------------------------------------------------------------------


class Closeable(Protocol):
    """What a session owns: something with ``close()`` (a TemplateRenderer)."""

    def close(self) -> None:
        """Release the resource."""
        ...


@dataclass
class Session:
    """One live session.

    Attributes
    ----------
    session_id : str
    spec : SessionSpec
    renderer : object
        Built by the store's factory (a warmed ``TemplateRenderer`` in the server).
    """

    session_id: str
    spec: SessionSpec
    renderer: Any = None
    in_flight: int = 0
    last_used: float = 0.0
    closed: bool = False
    _ready: threading.Event = field(default_factory=threading.Event, repr=False)
    _error: BaseException | None = field(default=None, repr=False)


@dataclass(frozen=True)
class StoreEvents:
    """Callbacks the store reports to (metrics); each is optional."""

    on_evict: Callable[[str], None] | None = None
    """Called with the reason, ``"lru"``, ``"ttl"`` or ``"failed"``, for every session
    evicted."""
    on_rebuild: Callable[[], None] | None = None
    """Called when a valid id missing from the store is rebuilt."""
    on_size: Callable[[int], None] | None = None
    """Called with the number of sessions after every change."""


class SessionStore:
    """Sessions by id, each owning a resource built by ``factory`` (thread-safe).

    Parameters
    ----------
    factory : callable
        ``factory(spec) -> renderer``; may be slow (a renderer warm-up) and is called
        without the store's lock held. It may raise (e.g. ``UnknownTemplate``).
    max_sessions : int
        Cap on sessions held (building ones included).
    ttl_s : float
        Idle time after which :meth:`sweep` closes a session.
    clock : callable
        Monotonic seconds (injectable for tests).
    events : StoreEvents
    """

    def __init__(
        self,
        factory: Callable[[SessionSpec], Closeable],
        *,
        max_sessions: int,
        ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
        events: StoreEvents | None = None,
    ) -> None:
        self._factory = factory
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self._clock = clock
        self._events = events or StoreEvents()
        self._lock = threading.Lock()
        self._sessions: OrderedDict[str, Session] = OrderedDict()  # least recently used first
        self._closed = False

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    def __contains__(self, session_id: object) -> bool:
        with self._lock:
            return session_id in self._sessions

    def create(self, spec: SessionSpec) -> str:
        """Open a new session (building its renderer now) and return its id."""
        session_id = encode_session_id(spec)
        with self._use(session_id, spec, rebuilt=None):
            pass
        return session_id

    def acquire(
        self, session_id: str, *, spec: SessionSpec | None = None, count_rebuild: bool = True
    ) -> AbstractContextManager[Session]:
        """Use a session for one call, rebuilding it from its id when it is not here.

        While the ``with`` block runs the session counts as busy: it is neither evicted
        nor expired. Raises :class:`InvalidSessionId` for a malformed id and
        :class:`SessionLimitReached` when a new session is needed and no slot is free;
        whatever the factory raises (``UnknownTemplate``) passes through. A rebuild is
        reported to ``events.on_rebuild`` unless ``count_rebuild`` is False (for
        server-made sessions that nobody created). ``spec``: the id already decoded by the
        caller (:func:`decode_session_id`; decoded here when None).
        """
        if spec is None:
            spec = decode_session_id(session_id)
        rebuilt = self._events.on_rebuild if count_rebuild else None
        return self._use(session_id, spec, rebuilt=rebuilt)

    @contextmanager
    def _use(
        self, session_id: str, spec: SessionSpec, rebuilt: Callable[[], None] | None
    ) -> Iterator[Session]:
        session, build = self._checkout(session_id, spec)
        try:
            if build:
                self._build(session)
                if rebuilt is not None:
                    rebuilt()
            else:
                session._ready.wait()
                if session._error is not None:
                    raise session._error
            yield session
        finally:
            self._checkin(session)

    def _checkout(self, session_id: str, spec: SessionSpec) -> tuple[Session, bool]:
        doomed: list[Session] = []
        try:
            with self._lock:
                if self._closed:
                    raise RuntimeError("session store is closed")
                now = self._clock()
                doomed += self._expired_locked(now)
                existing = self._sessions.get(session_id)
                if existing is not None:
                    existing.in_flight += 1
                    existing.last_used = now
                    self._sessions.move_to_end(session_id)
                    return existing, False
                if len(self._sessions) >= self.max_sessions:
                    victim = next((s for s in self._sessions.values() if s.in_flight == 0), None)
                    if victim is None:
                        raise SessionLimitReached(
                            f"all {self.max_sessions} sessions are busy; retry later"
                        )
                    self._drop_locked(victim, "lru")
                    doomed.append(victim)
                session = Session(session_id, spec, in_flight=1, last_used=now)
                self._sessions[session_id] = session
                self._report_size_locked()
                return session, True
        finally:
            _close_all(doomed)

    def _build(self, session: Session) -> None:
        try:
            session.renderer = self._factory(session.spec)
        except BaseException as exc:
            session._error = exc
            with self._lock:
                if self._sessions.get(session.session_id) is session:
                    del self._sessions[session.session_id]
                    self._report_size_locked()
            raise
        finally:
            session._ready.set()

    def _checkin(self, session: Session) -> None:
        release = False
        with self._lock:
            session.in_flight -= 1
            session.last_used = self._clock()
            release = session.closed and session.in_flight == 0
        if release:
            _close_all([session])

    def close(self, session_id: str) -> bool:
        """Close a session now (or as soon as its in-flight calls end); False if absent."""
        with self._lock:
            session = self._sessions.get(session_id)
            if session is None:
                return False
            self._drop_locked(session, None)
            idle = session.in_flight == 0
        if idle:
            _close_all([session])
        return True

    def discard(self, session: Session) -> bool:
        """Drop this session object (one whose resource failed) from the store.

        Unlike :meth:`close` it names the object, not the id, so a call that saw an
        old session fail cannot drop the fresh one another call has rebuilt under the
        same id.  The resource is closed once no call uses it; the next call with the
        id rebuilds the session.  Reported to ``events.on_evict`` as ``"failed"``.
        Returns False when the session was no longer in the store.
        """
        with self._lock:
            if self._sessions.get(session.session_id) is not session:
                return False
            self._drop_locked(session, "failed")
            idle = session.in_flight == 0
        if idle:
            _close_all([session])
        return True

    def sweep(self) -> int:
        """Close every idle session past its TTL; returns how many were closed."""
        with self._lock:
            doomed = self._expired_locked(self._clock())
        _close_all(doomed)
        return len(doomed)

    def close_all(self) -> None:
        """Close every session and refuse new ones (server shutdown)."""
        with self._lock:
            self._closed = True
            doomed = list(self._sessions.values())
            for s in doomed:
                s.closed = True
            self._sessions.clear()
            self._report_size_locked()
        _close_all([s for s in doomed if s.in_flight == 0])

    def _expired_locked(self, now: float) -> list[Session]:
        expired = [
            s
            for s in self._sessions.values()
            if s.in_flight == 0 and now - s.last_used > self.ttl_s
        ]
        for s in expired:
            self._drop_locked(s, "ttl")
        return expired

    def _drop_locked(self, session: Session, reason: str | None) -> None:
        del self._sessions[session.session_id]
        session.closed = True
        if reason is not None and self._events.on_evict is not None:
            self._events.on_evict(reason)
        self._report_size_locked()

    def _report_size_locked(self) -> None:
        if self._events.on_size is not None:
            self._events.on_size(len(self._sessions))


def _close_all(sessions: list[Session]) -> None:
    for s in sessions:
        # A session still building closes its renderer in _checkin once the build ends.
        if s.renderer is not None:
            s.renderer.close()
