"""BatchingRunner with a fake inner runner."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from ispa_server.batching import BatchingRunner, RunnerClosed


class FakeInner:
    """Doubles ``x`` and sums it per row; records every batch size it ran."""

    def __init__(self, delay: float = 0.0, fail: bool = False) -> None:
        self.batches: list[tuple[str, int]] = []
        self.delay = delay
        self.fail = fail
        self.lock = threading.Lock()

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        x = feeds["x"]
        with self.lock:
            self.batches.append((name, x.shape[0]))
        if self.delay:
            time.sleep(self.delay)
        if self.fail:
            raise RuntimeError("inner failed")
        return {"double": x * 2, "sum": x.reshape(len(x), -1).sum(axis=1)}


def test_single_call_passes_through() -> None:
    inner = FakeInner()
    runner = BatchingRunner(inner, max_batch=8, max_delay_ms=0)
    x = np.arange(6, dtype=np.float32).reshape(1, 2, 3)
    out = runner.run("net", {"x": x})
    np.testing.assert_array_equal(out["double"], x * 2)
    assert out["sum"].shape == (1,)
    assert inner.batches == [("net", 1)]
    runner.close()


def test_without_a_delay_calls_that_queue_during_a_run_share_the_next() -> None:
    inner = FakeInner(delay=0.5)  # the first run is busy while the others arrive
    runner = BatchingRunner(inner, max_batch=16, max_delay_ms=0)
    first = threading.Thread(target=runner.run, args=("net", {"x": np.zeros((1, 4), np.float32)}))
    first.start()
    time.sleep(0.05)  # the first call is running alone: nothing was waited for
    assert inner.batches == [("net", 1)]
    xs = [np.full((1, 4), i, dtype=np.float32) for i in range(5)]
    with ThreadPoolExecutor(5) as pool:
        outs = list(pool.map(lambda x: runner.run("net", {"x": x}), xs))
    first.join()
    for i, out in enumerate(outs):
        np.testing.assert_array_equal(out["double"], np.full((1, 4), 2 * i))
    assert inner.batches == [("net", 1), ("net", 5)]  # the five queued behind it, together
    runner.close()


def test_concurrent_calls_are_batched_and_split_back() -> None:
    inner = FakeInner(delay=0.02)
    runner = BatchingRunner(inner, max_batch=16, max_delay_ms=20)
    n = 12
    xs = [np.full((1, 4), i, dtype=np.float32) for i in range(n)]
    with ThreadPoolExecutor(n) as pool:
        outs = list(pool.map(lambda x: runner.run("net", {"x": x}), xs))
    for i, out in enumerate(outs):
        np.testing.assert_array_equal(out["double"], np.full((1, 4), 2 * i))
        np.testing.assert_array_equal(out["sum"], [4 * i])
    sizes = [b for _, b in inner.batches]
    assert sum(sizes) == n
    assert max(sizes) > 1, sizes  # at least some calls shared a run
    runner.close()


def test_max_batch_caps_rows_per_run() -> None:
    inner = FakeInner(delay=0.05)
    runner = BatchingRunner(inner, max_batch=3, max_delay_ms=50)
    with ThreadPoolExecutor(9) as pool:
        list(pool.map(lambda i: runner.run("net", {"x": np.zeros((1, 2))}), range(9)))
    assert all(b <= 3 for _, b in inner.batches) and sum(b for _, b in inner.batches) == 9
    runner.close()


def test_networks_are_never_mixed() -> None:
    inner = FakeInner(delay=0.01)
    runner = BatchingRunner(inner, max_batch=16, max_delay_ms=20)
    names = ["a", "b"] * 4
    with ThreadPoolExecutor(8) as pool:
        list(pool.map(lambda name: runner.run(name, {"x": np.zeros((1, 2))}), names))
    assert sum(b for n, b in inner.batches if n == "a") == 4
    assert sum(b for n, b in inner.batches if n == "b") == 4
    runner.close()


def test_different_shapes_run_separately() -> None:
    inner = FakeInner(delay=0.01)
    runner = BatchingRunner(inner, max_batch=16, max_delay_ms=30)
    shapes = [(1, 2), (1, 3)] * 3
    with ThreadPoolExecutor(6) as pool:
        outs = list(pool.map(lambda s: runner.run("net", {"x": np.ones(s)}), shapes))
    for s, out in zip(shapes, outs, strict=True):
        assert out["double"].shape == s
    runner.close()


def test_multi_row_calls_keep_their_rows() -> None:
    inner = FakeInner(delay=0.02)
    runner = BatchingRunner(inner, max_batch=16, max_delay_ms=20)
    xs = [np.full((k, 2), k, dtype=np.float32) for k in (1, 2, 3)]
    with ThreadPoolExecutor(3) as pool:
        outs = list(pool.map(lambda x: runner.run("net", {"x": x}), xs))
    for x, out in zip(xs, outs, strict=True):
        np.testing.assert_array_equal(out["double"], x * 2)
    runner.close()


def test_inner_exception_reaches_every_caller_of_the_batch() -> None:
    inner = FakeInner(delay=0.02, fail=True)
    runner = BatchingRunner(inner, max_batch=8, max_delay_ms=20)

    def call(_: int) -> str:
        try:
            runner.run("net", {"x": np.zeros((1, 1))})
        except RuntimeError as exc:
            return str(exc)
        return "no error"

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(call, range(4)))
    assert results == ["inner failed"] * 4
    # The worker survives a failing batch.
    inner.fail = False
    assert runner.run("net", {"x": np.ones((1, 1))})["double"][0, 0] == 2
    runner.close()


def test_bad_feeds_are_rejected_in_the_caller() -> None:
    runner = BatchingRunner(FakeInner(), max_batch=4, max_delay_ms=0)
    with pytest.raises(ValueError):
        runner.run("net", {"x": np.zeros((1, 2)), "y": np.zeros((2, 2))})
    runner.close()


def test_closed_runner_refuses_calls() -> None:
    runner = BatchingRunner(FakeInner(), max_batch=4, max_delay_ms=0)
    runner.run("net", {"x": np.zeros((1, 1))})
    runner.close()
    runner.close()  # idempotent
    with pytest.raises(RunnerClosed):
        runner.run("net", {"x": np.zeros((1, 1))})


def test_on_batch_reports_calls_per_run() -> None:
    seen: list[tuple[str, int]] = []
    runner = BatchingRunner(
        FakeInner(delay=0.02),
        max_batch=8,
        max_delay_ms=20,
        on_batch=lambda n, k: seen.append((n, k)),
    )
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda i: runner.run("net", {"x": np.zeros((1, 1))}), range(4)))
    assert sum(k for _, k in seen) == 4
    runner.close()


def test_invalid_configuration() -> None:
    with pytest.raises(ValueError):
        BatchingRunner(FakeInner(), max_batch=0)
    with pytest.raises(ValueError):
        BatchingRunner(FakeInner(), max_delay_ms=-1)


class FailsOnNegative(FakeInner):
    """Rejects any run that contains a negative value (like onnxruntime on a bad input)."""

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if (feeds["x"] < 0).any():
            with self.lock:
                self.batches.append((name, feeds["x"].shape[0]))
            raise RuntimeError("bad input")
        return super().run(name, feeds)


def test_a_failing_call_does_not_fail_its_batch_mates() -> None:
    inner = FailsOnNegative(delay=0.02)
    runner = BatchingRunner(inner, max_batch=8, max_delay_ms=50)
    values = [1.0, 2.0, -1.0, 3.0]

    def call(v: float) -> object:
        try:
            return float(runner.run("net", {"x": np.full((1, 1), v)})["double"][0, 0])
        except RuntimeError as exc:
            return str(exc)

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(call, values))
    assert results == [2.0, 4.0, "bad input", 6.0]
    assert any(b > 1 for _, b in inner.batches)  # the merged run happened and failed
    runner.close()


def _timed_call(runner: BatchingRunner, name: str = "net") -> float:
    t0 = time.perf_counter()
    runner.run(name, {"x": np.zeros((1, 2), dtype=np.float32)})
    return time.perf_counter() - t0


def test_a_lone_registered_caller_does_not_wait_for_batch_mates() -> None:
    runner = BatchingRunner(FakeInner(), max_batch=8, max_delay_ms=300)
    try:
        assert _timed_call(runner) >= 0.25  # unregistered: the plain timed wait
        with runner.caller(), runner.caller():  # re-entrant: still one caller
            times = [_timed_call(runner, name) for name in ("a", "b", "a")]
        assert max(times) < 0.15, times
    finally:
        runner.close()


def test_a_registered_caller_that_is_busy_elsewhere_is_waited_for() -> None:
    inner = FakeInner()
    runner = BatchingRunner(inner, max_batch=8, max_delay_ms=2000)
    ready, go = threading.Event(), threading.Event()
    late: list[float] = []

    def renderer_thread() -> None:
        with runner.caller():
            ready.set()
            go.wait(5)  # "rendering" while the other caller's call waits in the queue
            late.append(_timed_call(runner))

    t = threading.Thread(target=renderer_thread)
    t.start()
    try:
        ready.wait(5)
        with runner.caller():
            threading.Timer(0.2, go.set).start()
            first = _timed_call(runner)
        t.join(5)
        # The first call waited for the second (not for the whole 2 s delay) and the two
        # ran as one batch of 2.
        assert 0.15 < first < 1.5, first
        assert inner.batches == [("net", 2)]
        assert late and late[0] < 1.0
    finally:
        go.set()
        runner.close()


def test_the_last_free_caller_blocking_on_another_network_wakes_the_worker() -> None:
    inner = FakeInner(delay=0.05)
    runner = BatchingRunner(inner, max_batch=8, max_delay_ms=2000)
    entered = threading.Barrier(2)
    times: dict[str, float] = {}

    def worker(name: str, pause: float) -> None:
        with runner.caller():
            entered.wait(5)
            time.sleep(pause)
            times[name] = _timed_call(runner, name)

    threads = [
        threading.Thread(target=worker, args=("a", 0.0)),
        threading.Thread(target=worker, args=("b", 0.2)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    runner.close()
    # "a" waited until "b" blocked on network b, then ran without the 2 s delay.
    assert times["a"] < 1.0 and times["b"] < 1.0, times
