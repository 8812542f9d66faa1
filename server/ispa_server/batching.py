"""Cross-session batching of network calls (no grpc).

Each session runs its refinement loop on its own RPC thread and calls the networks
with a batch of one.  :class:`BatchingRunner` puts every call on a queue per network;
one worker thread per network takes the first waiting call, gathers more for at most
``max_delay_ms`` (or until ``max_batch`` rows), concatenates the feeds on axis 0, runs
the inner runner once and hands each caller its rows of the outputs.  N clients then
cost one onnxruntime run per network per step instead of N.  When a merged run raises,
its calls are run again one by one, so that only the caller whose input fails gets the
exception and the others their outputs.

Calls whose feeds differ in names, trailing shapes or dtypes are never mixed: they go
into separate runs.

Waiting only pays when another call can still arrive.  Request threads that are about
to call the networks several times (one alignment) say so with :meth:`BatchingRunner.caller`;
when every such caller is already blocked on some network's queue, no further call can
come before one of them is answered, so the worker runs its batch at once instead of
sleeping out ``max_delay_ms``.  A lone client then pays no batching delay at all
(measured: the 2 ms wait × ~17 network calls of an alignment was most of the gRPC
serving overhead), while concurrent clients still share runs.  Callers that never
register (tools, tests) keep the plain timed wait.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ispa_pose.networks import Runner

Outputs = dict[str, np.ndarray]


class RunnerClosed(RuntimeError):
    """The batching runner was closed while a call was waiting."""


@dataclass
class _Call:
    feeds: dict[str, np.ndarray]
    rows: int
    signature: tuple
    future: Future[Outputs] = field(default_factory=Future)


_WAKE = object()
"""Queue item that only makes a gathering worker re-check whether to stop waiting."""


def _signature(feeds: dict[str, np.ndarray]) -> tuple:
    return tuple(sorted((k, v.shape[1:], v.dtype.str) for k, v in feeds.items()))


class BatchingRunner:
    """A :class:`~ispa_pose.networks.Runner` that batches concurrent calls per network.

    Parameters
    ----------
    inner : Runner
        Runs the concatenated batches (a ``NetworkSet``, possibly instrumented).
    max_batch : int
        Most rows (summed over axis 0 of the gathered calls) in one inner run. A single
        call with more rows runs alone.
    max_delay_ms : float
        After the first call of a batch arrives, wait at most this long for more.
    on_batch : callable, optional
        ``on_batch(network, calls)`` after every inner run (for metrics and tests).
    """

    def __init__(
        self,
        inner: Runner,
        *,
        max_batch: int = 16,
        max_delay_ms: float = 2.0,
        on_batch: Callable[[str, int], None] | None = None,
    ) -> None:
        if max_batch < 1:
            raise ValueError("max_batch must be >= 1")
        if max_delay_ms < 0:
            raise ValueError("max_delay_ms must be >= 0")
        self.inner = inner
        self.max_batch = max_batch
        self.max_delay_s = max_delay_ms / 1000.0
        self._on_batch = on_batch
        self._lock = threading.Lock()
        self._queues: dict[str, queue.SimpleQueue[_Call | object | None]] = {}
        self._workers: list[threading.Thread] = []
        self._closed = False
        # Registered callers (threads inside caller()) and how many of them wait on a run.
        self._callers = 0
        self._blocked = 0
        # Queues whose worker is blocked waiting for batch-mates (only they need a wake-up).
        self._waiting: set[queue.SimpleQueue[_Call | object | None]] = set()
        self._local = threading.local()

    @contextmanager
    def caller(self) -> Iterator[None]:
        """Mark the current thread as one that will call the networks soon (re-entrant).

        Use it around a whole request (photo features, coarse classifier, the loop):
        between two network calls the thread is rendering, and a worker holding a
        batch waits for it; once every registered caller waits on a network, workers
        stop waiting.
        """
        depth = getattr(self._local, "depth", 0)
        self._local.depth = depth + 1
        if depth == 0:
            with self._lock:
                self._callers += 1
        try:
            yield
        finally:
            self._local.depth = depth
            if depth == 0:
                with self._lock:
                    self._callers -= 1
                self._wake_all()

    def _all_blocked(self) -> bool:
        return 0 < self._callers <= self._blocked

    def _wake_all(self) -> None:
        with self._lock:
            if self._all_blocked():
                self._wake_waiting_locked()

    def _wake_waiting_locked(self, but: object = None) -> None:
        """Nudge every worker now blocked waiting for batch-mates (except ``but``'s)."""
        for q in self._waiting:
            if q is not but:
                q.put(_WAKE)

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> Outputs:
        """Run network ``name`` on ``feeds`` (batch on axis 0), batched with other callers."""
        arrays = {k: np.asarray(v) for k, v in feeds.items()}
        rows = {v.shape[0] for v in arrays.values() if v.ndim > 0}
        if len(rows) != 1 or any(v.ndim == 0 for v in arrays.values()):
            raise ValueError(f"feeds of {name!r} must share one batch axis 0")
        call = _Call(arrays, rows.pop(), _signature(arrays))
        registered = getattr(self._local, "depth", 0) > 0
        self._submit(name, call, registered)
        try:
            return call.future.result()
        finally:
            if registered:
                with self._lock:
                    self._blocked -= 1

    def close(self) -> None:
        """Stop the workers; calls still queued fail with :class:`RunnerClosed`."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for q in self._queues.values():
                q.put(None)
            workers = list(self._workers)
        for w in workers:
            w.join(timeout=5.0)

    def _submit(self, name: str, call: _Call, registered: bool) -> None:
        # Under the lock, so that no call can land behind the stop marker unseen.
        with self._lock:
            if registered and not self._closed:
                self._blocked += 1
            if self._closed:
                raise RunnerClosed("the inference batcher is closed")
            q = self._queues.get(name)
            if q is None:
                q = queue.SimpleQueue()
                self._queues[name] = q
                worker = threading.Thread(
                    target=self._work, args=(name, q), name=f"batch-{name}", daemon=True
                )
                self._workers.append(worker)
                worker.start()
            q.put(call)
            if registered and self._all_blocked():
                # This was the last caller still free: workers waiting for it, stop.
                self._wake_waiting_locked(but=q)

    # --- worker ----------------------------------------------------------------------

    def _work(self, name: str, q: queue.SimpleQueue[_Call | object | None]) -> None:
        pending: list[_Call] = []
        stop = False
        while not stop or pending:
            if not pending:
                item = q.get()
                if item is None:
                    break
                if not isinstance(item, _Call):
                    continue  # a wake-up with nothing to run
                pending.append(item)
            stop = self._gather(q, pending) or stop
            batch = self._take(pending)
            self._execute(name, batch)
        # Fail whatever is still queued behind the stop marker.
        while True:
            try:
                item = q.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, _Call):
                item.future.set_exception(RunnerClosed("the inference batcher is closed"))

    def _gather(self, q: queue.SimpleQueue[_Call | object | None], pending: list[_Call]) -> bool:
        """Add calls to ``pending`` until the first call's batch is full, the delay ends
        or no registered caller is left that could still send one.

        Returns True when the stop marker was seen.
        """
        first = pending[0]
        deadline = time.monotonic() + self.max_delay_s
        while self._rows_like(pending, first) < self.max_batch:
            try:
                # Take whatever is already queued before deciding that nobody is coming.
                item = q.get_nowait()
            except queue.Empty:
                timeout = deadline - time.monotonic()
                with self._lock:
                    if timeout <= 0 or self._all_blocked():
                        return False
                    self._waiting.add(q)  # from now on a submit that blocks all wakes us
                try:
                    item = q.get(timeout=timeout)
                except queue.Empty:
                    return False
                finally:
                    with self._lock:
                        self._waiting.discard(q)
            if item is None:
                return True
            if isinstance(item, _Call):
                pending.append(item)
        return False

    @staticmethod
    def _rows_like(pending: list[_Call], first: _Call) -> int:
        return sum(c.rows for c in pending if c.signature == first.signature)

    def _take(self, pending: list[_Call]) -> list[_Call]:
        """Remove and return the next batch: calls like the first, up to max_batch rows."""
        first = pending[0]
        batch: list[_Call] = []
        rest: list[_Call] = []
        rows = 0
        for c in pending:
            if c.signature == first.signature and (not batch or rows + c.rows <= self.max_batch):
                batch.append(c)
                rows += c.rows
            else:
                rest.append(c)
        pending[:] = rest
        return batch

    def _execute(self, name: str, batch: list[_Call]) -> None:
        if len(batch) == 1:
            self._run_alone(name, batch[0])
            return
        try:
            feeds = {k: np.concatenate([c.feeds[k] for c in batch]) for k in batch[0].feeds}
            merged = self.inner.run(name, feeds)
            cuts = np.cumsum([c.rows for c in batch])[:-1]
            split = {k: np.split(v, cuts) for k, v in merged.items()}
            outs = [{k: parts[i] for k, parts in split.items()} for i in range(len(batch))]
        except Exception:
            self._report(name, len(batch))
            # One bad input must not fail its batch-mates: retry each call on its own.
            for c in batch:
                self._run_alone(name, c)
            return
        self._report(name, len(batch))
        for c, out in zip(batch, outs, strict=True):
            c.future.set_result(out)

    def _run_alone(self, name: str, call: _Call) -> None:
        try:
            out = self.inner.run(name, call.feeds)
        except BaseException as exc:  # the caller sees the inner failure
            call.future.set_exception(exc)
        else:
            call.future.set_result(out)
        finally:
            self._report(name, 1)

    def _report(self, name: str, calls: int) -> None:
        if self._on_batch is not None:
            self._on_batch(name, calls)
