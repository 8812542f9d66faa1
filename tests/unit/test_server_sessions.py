"""Session id codec and SessionStore (fake renderers, injected clock)."""

from __future__ import annotations

import base64
import dataclasses
import json
import threading
from dataclasses import dataclass
from typing import Any

import pytest

from ispa_server.errors import InvalidSessionId, SessionLimitReached
from ispa_server.sessions import (
    SessionOptions,
    SessionSpec,
    SessionStore,
    StoreEvents,
    decode_session_id,
    encode_session_id,
    option_problems,
)

OPTS = SessionOptions(
    image_size=192, tau=(1.0, 0.5, 0.0), max_iterations=5, coarse_hypotheses=1,
    flip_hypotheses=False, consensus_guard_deg=0.0, max_jump_deg=180.0, mirror_average=False,
)  # fmt: skip
SPEC = SessionSpec("chair-chair", OPTS)


def _b64(doc: object) -> str:
    raw = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).rstrip(b"=").decode()


# --- codec ---------------------------------------------------------------------------


def test_round_trip_and_unique_nonces() -> None:
    a, b = encode_session_id(SPEC), encode_session_id(SPEC)
    assert a != b
    assert decode_session_id(a) == SPEC == decode_session_id(b)
    assert a.startswith("v1.") and len(a.split(".")) == 3


@dataclass(frozen=True)
class OptionalOption:
    """A session option the id carries only when it is on (ids minted before it existed
    carry nothing and must still mean off)."""

    field: str
    key: str  # its key in the id's payload
    on: object  # a value that is on
    off: object  # what an id without the key means
    bad_payloads: tuple[object, ...]  # values the key must never carry
    problems: tuple[object, ...] = ()  # values option_problems must refuse
    fine: tuple[object, ...] = ()  # and values it must accept


OPTIONAL_OPTIONS = [
    OptionalOption("flip_hypotheses", "f", True, False, bad_payloads=(False,)),
    OptionalOption("mirror_average", "m", True, False, bad_payloads=(False, 1)),
    # Present only when on, a float in (0, 180].
    OptionalOption(
        "consensus_guard_deg", "g", 45.0, 0.0,
        bad_payloads=(0.0, 200.0, "45", True),
        problems=(-1.0, 180.5, float("nan")), fine=(180.0,),
    ),
    # Present only when on, a float in (0, 180).
    OptionalOption(
        "max_jump_deg", "j", 45.0, 180.0,
        bad_payloads=(180.0, 0.0, 200.0, "45", True),
        problems=(0.0, -1.0, 180.5, float("nan"), 45), fine=(0.5,),
    ),
]  # fmt: skip


@pytest.mark.parametrize("opt", OPTIONAL_OPTIONS, ids=lambda o: o.field)
def test_optional_options_round_trip_and_old_ids_mean_off(opt: OptionalOption) -> None:
    on = SessionSpec("chair-chair", dataclasses.replace(OPTS, **{opt.field: opt.on}))
    assert decode_session_id(encode_session_id(on)) == on
    plain = encode_session_id(SPEC)
    payload = json.loads(base64.urlsafe_b64decode(plain.split(".")[1] + "=="))
    assert opt.key not in payload["o"]  # ids without the option are the ids minted before it
    assert getattr(decode_session_id(plain).options, opt.field) == opt.off
    for value in opt.bad_payloads:
        bad = dict(payload, o=dict(payload["o"], **{opt.key: value}))
        with pytest.raises(InvalidSessionId):
            decode_session_id(f"v1.{_b64(bad)}.{plain.split('.')[2]}")
    for value in opt.problems:
        assert option_problems(dataclasses.replace(OPTS, **{opt.field: value}))
    for value in opt.fine:
        assert not option_problems(dataclasses.replace(OPTS, **{opt.field: value}))


def test_fixed_nonce_is_deterministic() -> None:
    nonce = "category-default-00000"
    assert encode_session_id(SPEC, nonce) == encode_session_id(SPEC, nonce)
    with pytest.raises(ValueError):
        encode_session_id(SPEC, "short")


def test_ids_are_url_and_header_safe() -> None:
    sid = encode_session_id(SessionSpec("sofa-sofa2", OPTS))
    assert all(c.isalnum() or c in "._-" for c in sid)


GOOD_DOC: dict[str, Any] = {
    "o": {"h": 1, "i": 5, "s": 192, "t": [1.0, 0.5, 0.0]},
    "t": "chair-chair",
}
NONCE = "A" * 22


@pytest.mark.parametrize(
    "session_id",
    [
        "",
        "v1",
        "v2." + _b64(GOOD_DOC) + "." + NONCE,
        "v1." + _b64(GOOD_DOC),
        "v1." + _b64(GOOD_DOC) + "." + NONCE + ".x",
        "v1." + _b64(GOOD_DOC) + ".short",
        "v1." + _b64(GOOD_DOC) + "." + "!" * 22,
        "v1.%%%." + NONCE,
        "v1." + base64.urlsafe_b64encode(b"\xff\xfe").decode().rstrip("=") + "." + NONCE,
        "v1." + _b64([1, 2]) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "x": 1}) + "." + NONCE,
        "v1." + _b64({"o": GOOD_DOC["o"]}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "t": "../etc"}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "t": 7}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "s": 4000}}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "i": 0}}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "i": 5.0}}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "h": True}}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "t": [1.0, 1.0]}}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "t": [-1.0, 1.0, 1.0]}}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "t": [1, 1, 1]}}) + "." + NONCE,
        "v1." + _b64({**GOOD_DOC, "o": {**GOOD_DOC["o"], "z": 1}}) + "." + NONCE,
        # Same content, not canonical (spaces in the JSON).
        "v1."
        + base64.urlsafe_b64encode(json.dumps(GOOD_DOC).encode()).decode().rstrip("=")
        + "."
        + NONCE,
        "v1." + "A" * 600 + "." + NONCE,
    ],
)
def test_decode_rejects_malformed(session_id: str) -> None:
    with pytest.raises(InvalidSessionId):
        decode_session_id(session_id)


def test_decode_accepts_the_canonical_form() -> None:
    spec = decode_session_id("v1." + _b64(GOOD_DOC) + "." + NONCE)
    assert spec == SessionSpec("chair-chair", OPTS)


def test_nan_tau_cannot_be_encoded() -> None:
    with pytest.raises(ValueError):
        encode_session_id(
            SessionSpec("chair-chair", dataclasses.replace(OPTS, tau=(float("nan"),) * 3))
        )


# --- store ---------------------------------------------------------------------------


class FakeRenderer:
    def __init__(self, spec: SessionSpec) -> None:
        self.spec = spec
        self.closed = False

    def close(self) -> None:
        self.closed = True


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Recorder:
    def __init__(self) -> None:
        self.evictions: list[str] = []
        self.rebuilds = 0
        self.size = 0

    def events(self) -> StoreEvents:
        def rebuilt() -> None:
            self.rebuilds += 1

        def size(n: int) -> None:
            self.size = n

        return StoreEvents(on_evict=self.evictions.append, on_rebuild=rebuilt, on_size=size)


def make_store(cap: int = 2, ttl: float = 10.0):
    clock, rec, built = Clock(), Recorder(), []

    def factory(spec: SessionSpec) -> FakeRenderer:
        r = FakeRenderer(spec)
        built.append(r)
        return r

    store = SessionStore(factory, max_sessions=cap, ttl_s=ttl, clock=clock, events=rec.events())
    return store, clock, rec, built


def test_create_builds_once_and_acquire_reuses() -> None:
    store, _, rec, built = make_store()
    sid = store.create(SPEC)
    with store.acquire(sid) as s1:
        pass
    with store.acquire(sid) as s2:
        pass
    assert s1 is s2 and len(built) == 1 and rec.rebuilds == 0 and rec.size == 1


def test_unknown_valid_id_is_rebuilt_and_counted() -> None:
    store, _, rec, built = make_store()
    sid = encode_session_id(SPEC)  # made "elsewhere"
    with store.acquire(sid) as s:
        assert s.renderer.spec == SPEC
    assert rec.rebuilds == 1 and len(built) == 1
    with store.acquire(sid, count_rebuild=False):
        pass
    assert rec.rebuilds == 1


def test_lru_evicts_the_least_recently_used_idle_session() -> None:
    store, clock, rec, built = make_store(cap=2)
    a = store.create(SPEC)
    clock.t = 1
    b = store.create(SPEC)
    clock.t = 2
    with store.acquire(a):  # a is now more recent than b
        pass
    clock.t = 3
    c = store.create(SPEC)
    assert rec.evictions == ["lru"]
    assert a in store and c in store and b not in store
    assert built[1].closed and not built[0].closed


def test_busy_sessions_are_not_evicted_and_cap_is_resource_exhausted() -> None:
    store, _, rec, _ = make_store(cap=2)
    a, b = store.create(SPEC), store.create(SPEC)
    with store.acquire(a), store.acquire(b):
        with pytest.raises(SessionLimitReached):
            store.create(SPEC)
        with pytest.raises(SessionLimitReached):
            with store.acquire(encode_session_id(SPEC)):
                pass
    assert rec.evictions == [] and len(store) == 2
    store.create(SPEC)  # both idle again: one is evicted
    assert rec.evictions == ["lru"]


def test_ttl_expires_idle_sessions_only() -> None:
    store, clock, rec, built = make_store(cap=4, ttl=10)
    a, b = store.create(SPEC), store.create(SPEC)
    clock.t = 5
    with store.acquire(b):
        clock.t = 20
        assert store.sweep() == 1  # a expired; b is busy
    assert a not in store and b in store and built[0].closed
    assert rec.evictions == ["ttl"]
    clock.t = 29  # b was released at t=20
    assert store.sweep() == 0
    clock.t = 31
    assert store.sweep() == 1 and len(store) == 0


def test_close_is_idempotent_and_deferred_while_busy() -> None:
    store, _, _, built = make_store()
    sid = store.create(SPEC)
    with store.acquire(sid):
        assert store.close(sid) is True
        assert not built[0].closed  # still in use
    assert built[0].closed
    assert store.close(sid) is False
    with store.acquire(sid):  # closed sessions can be rebuilt from the id
        pass
    assert len(built) == 2


def test_discard_drops_that_session_only_and_closes_it_when_idle() -> None:
    store, _, rec, built = make_store()
    sid = store.create(SPEC)
    with store.acquire(sid) as old:
        with store.acquire(sid) as same:
            assert same is old
            assert store.discard(old) is True
        assert not built[0].closed  # another call still holds it
    assert built[0].closed and sid not in store and rec.evictions == ["failed"]
    with store.acquire(sid) as fresh:  # the id rebuilds a new session
        assert fresh is not old
    assert len(built) == 2
    # A stale object cannot drop the fresh session rebuilt under the same id.
    assert store.discard(old) is False
    assert sid in store and not built[1].closed


def test_factory_failure_frees_the_slot() -> None:
    def factory(spec: SessionSpec) -> FakeRenderer:
        raise LookupError("no such template")

    store = SessionStore(factory, max_sessions=1, ttl_s=10)
    for _ in range(3):
        with pytest.raises(LookupError):
            store.create(SPEC)
    assert len(store) == 0


def test_concurrent_acquires_of_a_missing_id_build_once() -> None:
    gate = threading.Event()
    built: list[FakeRenderer] = []

    def factory(spec: SessionSpec) -> FakeRenderer:
        gate.wait(5)
        r = FakeRenderer(spec)
        built.append(r)
        return r

    store = SessionStore(factory, max_sessions=4, ttl_s=10)
    sid = encode_session_id(SPEC)
    seen: list[object] = []

    def use() -> None:
        with store.acquire(sid) as s:
            seen.append(s.renderer)

    threads = [threading.Thread(target=use) for _ in range(4)]
    for t in threads:
        t.start()
    gate.set()
    for t in threads:
        t.join(5)
    assert len(built) == 1 and len(seen) == 4 and all(r is built[0] for r in seen)


def test_close_all_closes_everything_and_refuses_new_sessions() -> None:
    store, _, rec, built = make_store(cap=3)
    store.create(SPEC)
    store.create(SPEC)
    store.close_all()
    assert all(r.closed for r in built) and rec.size == 0
    with pytest.raises(RuntimeError):
        store.create(SPEC)


def test_trim_heap_is_available_on_glibc() -> None:
    import platform

    from ispa_server.heap import trim_heap

    expected = platform.libc_ver()[0] == "glibc"
    assert trim_heap() is expected
    assert trim_heap() is expected  # cached handle
