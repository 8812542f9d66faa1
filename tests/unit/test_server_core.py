"""The transport-free core: timing arithmetic and the injected caller scope."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from types import SimpleNamespace

from ispa_pose.aligner import Timings
from ispa_server.core import PoseCore, for_request
from ispa_server.sessions import SessionOptions


def test_merged_sums_every_stage_and_measures_the_total() -> None:
    a, b = Timings(1, 2, 3, 4, 5, 6), Timings(10, 20, 30, 40, 50, 60)
    assert a.merged(b) == Timings(11, 22, 33, 44, 55, 66)
    assert a.merged(b, Timings(render_ms=0.5), total_ms=99.0) == Timings(11, 22, 33, 44.5, 55, 99)
    assert a.merged() == a


def test_for_request_reports_the_photo_features_once() -> None:
    # The aligner counted 7 ms of correspondence runs, 3 of them the photo's.
    t = for_request(Timings(0, 7, 1, 4, 5, 20), photo_ms=3.0, decode_ms=2.0, total_ms=22.0)
    assert t == Timings(2.0, 3.0, 1, 4, 5 + 4.0, 22.0)
    # Never negative, even if the photo's own run was timed longer than the total.
    assert for_request(Timings(features_ms=1.0), 3.0, 0.0, 0.0).inference_ms == 0.0


class FakeStore:
    def __init__(self, log: list[str]) -> None:
        self.log = log

    @contextmanager
    def acquire(
        self, session_id: str, *, spec: object = None, count_rebuild: bool = True
    ) -> Iterator[object]:
        self.log.append(f"acquire {spec}")
        yield SimpleNamespace(renderer=None)
        self.log.append("release")


def test_calls_run_inside_the_injected_caller_scope() -> None:
    log: list[str] = []

    @contextmanager
    def scope() -> Iterator[None]:
        log.append("enter")
        yield
        log.append("exit")

    core = PoseCore(
        None,  # type: ignore[arg-type]
        SimpleNamespace(),  # type: ignore[arg-type]  # no runner to reach into
        FakeStore(log),  # type: ignore[arg-type]
        SessionOptions(160, (1.0, 1.0, 1.0), 5, 1, False, 0.0, 180.0, False),
        None,  # type: ignore[arg-type]
        caller_scope=scope,
    )
    with core._session("sid", "spec"):  # type: ignore[arg-type]  # handed on as decoded
        log.append("work")
    assert log == ["acquire spec", "enter", "work", "exit", "release"]
