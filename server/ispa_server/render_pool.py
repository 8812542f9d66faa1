"""Template renderers in worker processes (``ISPA_RENDER_PROCESSES``).

Mesa's llvmpipe draws one frame at a time per process, however many OpenGL contexts
and threads ask (measured with ``ispa-bench-render --parallel 2``: two renderers in two
threads 0.99× the frames/s of one, in two processes 2.0×, with ``LP_NUM_THREADS=1``).
The render is ~85 % of a refinement iteration, so concurrent sessions in one server
process queue on the rasterizer.  A :class:`RenderPool` runs N worker processes; every
session's renderer lives in one of them (the least loaded when it is built), and the
session holds a :class:`RemoteRenderer` that forwards ``render`` over a pipe.

Each worker answers one request at a time (it could not draw two frames at once
anyway), so a per-worker lock serializes its pipe.  A frame comes back as RGB (uint8)
and depth (float32), ~260 KB at 192², pickled through the pipe.

Failures stay local to a worker.  A frame that does not come back within the render
timeout, or a worker that dies (a driver crash), gets the worker killed and replaced
by a fresh process; the renderers it held raise :class:`RenderFailed` (the waiting call
:class:`RenderTimedOut`), so their sessions are dropped and rebuilt on their next call
— a hung driver is really recovered, not just abandoned on a thread.

Workers are ``python -m ispa_server.render_pool`` subprocesses talking over a socket
pair (``multiprocessing.connection.Connection``), not ``multiprocessing`` children, so
that nothing re-imports the server's ``__main__``.  They ignore SIGINT and SIGTERM (the
server drains first, then closes the pool) and exit when their socket closes, so they
never outlive the server (also after kill -9).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from ispa_pose.geometry import Viewpoint
from ispa_pose.rendering import RenderFailed, RenderResult, RenderTimedOut

log = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0
"""Longest a worker may take to start and load the template store."""
CREATE_TIMEOUT_S = 60.0
"""Longest building and warming one renderer may take."""


def _serve(conn: Connection, templates_dir: str, multisample: int | None = None) -> None:
    """The worker process: build, render and close renderers on request until EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from ispa_pose.rendering import TemplateRenderer, select_platform
    from ispa_pose.templates import TemplateRegistry
    from ispa_server.heap import trim_heap

    select_platform()  # PYOPENGL_PLATFORM was chosen by the parent and inherited
    registry = TemplateRegistry.load(Path(templates_dir))
    renderers: dict[int, TemplateRenderer] = {}
    next_id = 0
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        op = msg[0]
        try:
            if op == "create":
                _, template_id, size = msg
                r = TemplateRenderer(registry.get(template_id), size, multisample=multisample)
                next_id += 1
                renderers[next_id] = r
                conn.send(("ok", next_id, r.warmup_seconds))
            elif op == "render":
                _, rid, angles, parts = msg
                res = renderers[rid].render(Viewpoint(*angles), parts=parts)
                conn.send(("ok", res.rgb, res.depth, res.parts))
            elif op == "close":
                if msg[1] in renderers:
                    renderers.pop(msg[1]).close()
                    trim_heap()  # the closed scene and context sit in glibc's arenas
                conn.send(("ok",))
            elif op == "stop":
                break
            else:
                conn.send(("error", f"unknown request {op!r}"))
        except Exception as exc:  # reported to the caller, the worker keeps serving
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
    for r in renderers.values():
        r.close()


class _Worker:
    """One worker process and the connection to it (replaced by :meth:`restart`)."""

    def __init__(
        self, index: int, templates_dir: Path, lp_threads: int | None, multisample: int | None
    ) -> None:
        self.index = index
        self._templates_dir = str(templates_dir)
        self._lp_threads = lp_threads
        self._multisample = multisample
        self.lock = threading.Lock()
        self.generation = 0
        self.renderers = 0
        self.proc: subprocess.Popen[bytes] | None = None
        self.conn: Connection | None = None
        self.stopped = False

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def launch(self) -> None:
        """Start the process (does not wait for it; see :meth:`await_ready`)."""
        parent, child = socket.socketpair()
        cmd = [
            sys.executable, "-m", "ispa_server.render_pool",
            "--fd", str(child.fileno()), "--templates", self._templates_dir,
        ]  # fmt: skip
        if self._lp_threads is not None:
            cmd += ["--lp-threads", str(self._lp_threads)]
        if self._multisample is not None:
            cmd += ["--multisample", str(self._multisample)]
        try:
            self.proc = subprocess.Popen(cmd, pass_fds=[child.fileno()], stdin=subprocess.DEVNULL)
        finally:
            child.close()
        self.conn = Connection(parent.detach())

    def await_ready(self) -> None:
        """Wait for the worker's hello; :class:`RenderFailed` if it does not come."""
        assert self.conn is not None
        try:
            if self.conn.poll(START_TIMEOUT_S):
                self.conn.recv()  # ("ready", pid)
                return
        except (EOFError, OSError):
            pass
        self._kill()
        raise RenderFailed(f"render worker {self.index} failed to start")

    def _kill(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait(timeout=10)

    def restart(self, reason: str) -> None:
        """Replace the process (lock held); every renderer it held is gone."""
        log.warning(
            "restarting render worker",
            extra={"worker": self.index, "reason": reason, "renderers": self.renderers},
        )
        self._kill()
        self.generation += 1
        self.renderers = 0
        self.launch()
        self.await_ready()

    def call(self, msg: tuple, timeout: float | None, generation: int | None = None) -> tuple:
        """Send one request and wait for its answer.

        Raises :class:`RenderTimedOut` (the worker is restarted) when no answer comes in
        ``timeout`` seconds, :class:`RenderFailed` when the worker died (restarted too),
        when ``generation`` is given and the worker was restarted since, or when the
        worker reports an error.
        """
        with self.lock:
            if self.stopped:
                raise RenderFailed("the render pool is closed")
            if generation is not None and generation != self.generation:
                raise RenderFailed("the render worker holding this renderer was restarted")
            assert self.conn is not None
            try:
                self.conn.send(msg)
                if not self.conn.poll(timeout):
                    self.restart("a request timed out")
                    raise RenderTimedOut(f"a frame took longer than {timeout:g} s")
                reply: tuple = self.conn.recv()
            except (EOFError, OSError) as exc:
                self.restart(f"the worker died ({type(exc).__name__})")
                raise RenderFailed("the render worker died") from None
        if reply[0] == "error":
            raise RenderFailed(f"render worker: {reply[1]}")
        return reply

    def stop(self) -> None:
        with self.lock:
            self.stopped = True
            if self.conn is not None:
                try:
                    self.conn.send(("stop",))
                except OSError:
                    pass
            if self.proc is not None:
                try:
                    self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
            self._kill()


class RemoteRenderer:
    """A session's renderer living in a :class:`RenderPool` worker.

    Has what the aligner and the session store use of a
    :class:`~ispa_pose.rendering.TemplateRenderer`: ``render``, ``close``, ``closed``,
    ``size`` and ``warmup_seconds``.
    """

    def __init__(self, pool: RenderPool, worker: _Worker, rid: int, size: int, warmup_s: float):
        self._pool = pool
        self._worker = worker
        self._rid = rid
        self._generation = worker.generation
        self.size = size
        self.warmup_seconds = warmup_s
        self._closed = False

    def render(self, vp: Viewpoint, *, parts: bool = False) -> RenderResult:
        """Render in the worker (see :meth:`TemplateRenderer.render`)."""
        if self._closed:
            raise RuntimeError("renderer is closed")
        angles = (vp.azimuth, vp.elevation, vp.tilt, vp.distance)
        _, rgb, depth, part_image = self._worker.call(
            ("render", self._rid, angles, parts), self._pool.timeout_s, self._generation
        )
        out = RenderResult(rgb=rgb, alpha=(depth > 0).astype(np.float32), depth=depth)
        out.parts = part_image
        return out

    def close(self) -> None:
        """Free the renderer in its worker (nothing to do if the worker was restarted)."""
        if self._closed:
            return
        self._closed = True
        self._pool._released(self._worker, self._generation)
        try:
            self._worker.call(("close", self._rid), CREATE_TIMEOUT_S, self._generation)
        except RenderFailed:
            pass

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed


class RenderPool:
    """N render worker processes hosting the sessions' renderers.

    Parameters
    ----------
    templates_dir : Path
        The template store; each worker loads it.
    processes : int
        Number of workers (one per core is the point).
    timeout_s : float or None
        Longest a frame may take before its worker is restarted (None: wait for ever).
    lp_threads : int or None
        ``LP_NUM_THREADS`` for the workers' llvmpipe unless the environment sets it
        (1: one rasterizer thread per worker, so N workers use N cores).
    multisample : int or None
        MSAA samples of the template renders (None: the renderer's default); the
        server passes its models' ``template_render.multisample``.
    """

    def __init__(
        self,
        templates_dir: Path,
        processes: int,
        *,
        timeout_s: float | None = 10.0,
        lp_threads: int | None = None,
        multisample: int | None = None,
    ) -> None:
        if processes < 1:
            raise ValueError("processes must be >= 1")
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._workers = [
            _Worker(i, templates_dir, lp_threads, multisample) for i in range(processes)
        ]
        try:
            for w in self._workers:  # start them all, then wait: they load in parallel
                w.launch()
            for w in self._workers:
                w.await_ready()
        except BaseException:
            self.close()
            raise

    def renderer(self, template_id: str, size: int) -> RemoteRenderer:
        """Build and warm a renderer in the least loaded worker."""
        with self._lock:
            worker = min(self._workers, key=lambda w: w.renderers)
            worker.renderers += 1
        t0 = time.perf_counter()
        try:
            _, rid, warmup_s = worker.call(("create", template_id, size), CREATE_TIMEOUT_S)
        except BaseException:
            with self._lock:
                worker.renderers = max(0, worker.renderers - 1)
            raise
        log.debug("remote renderer built in %.0f ms", (time.perf_counter() - t0) * 1000)
        return RemoteRenderer(self, worker, rid, size, warmup_s)

    def warm_up(self, template_id: str, size: int) -> float:
        """Build and close one renderer in every worker (compiles their shaders)."""
        worst = 0.0
        for w in self._workers:
            _, rid, warmup_s = w.call(("create", template_id, size), CREATE_TIMEOUT_S)
            w.call(("close", rid), CREATE_TIMEOUT_S)
            worst = max(worst, float(warmup_s))
        return worst

    def _released(self, worker: _Worker, generation: int) -> None:
        with self._lock:
            if worker.generation == generation:
                worker.renderers = max(0, worker.renderers - 1)

    @property
    def pids(self) -> list[int]:
        """Process ids of the workers (for memory accounting and tests)."""
        return [p for p in (w.pid for w in self._workers) if p is not None]

    def close(self) -> None:
        """Stop every worker."""
        for w in self._workers:
            w.stop()


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of a worker process (started by :class:`RenderPool`, not by users)."""
    ap = argparse.ArgumentParser(prog="python -m ispa_server.render_pool")
    ap.add_argument("--fd", type=int, required=True, help="connected socket to the server")
    ap.add_argument("--templates", required=True)
    ap.add_argument("--lp-threads", type=int)
    ap.add_argument("--multisample", type=int, help="MSAA samples of template renders")
    a = ap.parse_args(argv)
    if a.lp_threads is not None:  # before Mesa loads; the environment wins if it sets one
        os.environ.setdefault("LP_NUM_THREADS", str(a.lp_threads))
    _serve(Connection(a.fd), a.templates, a.multisample)


if __name__ == "__main__":
    main()
