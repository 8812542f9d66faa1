"""The servicer's count of running calls, which a drain waits on."""

from __future__ import annotations

import threading
import time

from ispa_server.servicer import CallCounter


def test_wait_idle_times_out_while_a_call_runs_and_returns_when_it_ends() -> None:
    calls = CallCounter()
    assert calls.wait_idle(0.0) and calls.running == 0
    release = threading.Event()

    def call() -> None:
        with calls:
            release.wait(10)

    worker = threading.Thread(target=call)
    worker.start()
    deadline = time.monotonic() + 5
    while calls.running == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert calls.running == 1
    t0 = time.monotonic()
    assert not calls.wait_idle(0.2)
    assert time.monotonic() - t0 >= 0.19
    threading.Timer(0.2, release.set).start()
    assert calls.wait_idle(10)
    worker.join(5)
    assert calls.running == 0


def test_a_call_that_raises_still_counts_as_ended() -> None:
    calls = CallCounter()
    try:
        with calls:
            raise ValueError("boom")
    except ValueError:
        pass
    assert calls.running == 0 and calls.wait_idle(0.0)
