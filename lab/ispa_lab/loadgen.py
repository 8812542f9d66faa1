"""Driving a server for benchmarks and load tests: subprocess replicas, clients, RSS.

Used by ``ispa-bench`` and the load/fault tests; it talks to the server only through
gRPC (raw ``ispa.pose.v1`` stubs) and ``/proc``, never through the server's internals.

* :class:`ServerProcess` runs ``python -m ispa_server.main`` on loopback, waits for
  its ``ready`` log line and reads its resident memory from ``/proc``.
* :func:`run_clients` runs ``n`` concurrent clients, one channel and one session
  each, aligning the same request over and over for a fixed time or call count, and
  returns every call's latency and status (:class:`LoadResult`).

Example
-------
>>> with ServerProcess(["--max-sessions", "64"]) as srv:
...     res = run_clients(srv.target, png_bytes, clients=8, duration_s=10.0)
...     print(res.throughput, res.percentile(99), srv.rss_mb())
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client._transport import SESSION_HEADER

CHANNEL_OPTIONS = (
    ("grpc.max_receive_message_length", 64 << 20),
    ("grpc.max_send_message_length", 64 << 20),
)


def rss_mb(pid: int | None = None) -> float:
    """Resident set size of a process (this one when None), MiB, from ``/proc/<pid>/status``."""
    path = f"/proc/{pid if pid is not None else 'self'}/status"
    with open(path) as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise OSError(f"no VmRSS in {path}")


def children(pid: int) -> list[int]:
    """Direct child processes of ``pid`` (from ``/proc/*/stat``)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(entry))
    return out


def cpu_seconds(pid: int | None = None) -> float:
    """User + system CPU time a process (this one when None) has used, seconds."""
    with open(f"/proc/{pid if pid is not None else 'self'}/stat") as f:
        # Fields after the parenthesised command name; utime and stime are 14 and 15.
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _tree_sum(pid: int, measure: Callable[[int], float]) -> float:
    """``measure`` summed over a process and its live descendants (exited ones skipped)."""
    total = 0.0
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            total += measure(p)
        except OSError:
            continue  # exited meanwhile
        todo += children(p)
    return total


def tree_rss_mb(pid: int) -> float:
    """RSS of a process and all its descendants (render workers included), MiB."""
    return _tree_sum(pid, rss_mb)


def tree_cpu_seconds(pid: int) -> float:
    """CPU seconds of a process and its live descendants (render workers included)."""
    return _tree_sum(pid, cpu_seconds)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def server_command(port: int, *args: str) -> list[str]:
    """The command line of an ``ispa-server`` child on 127.0.0.1:``port``, in this Python."""
    return [
        sys.executable,
        "-m",
        "ispa_server.main",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        *args,
    ]


def _pythonpath() -> str:
    """PYTHONPATH that lets a child import the server, the pose library and the ispa stubs
    from where this process finds them (found, not imported: the lab never imports the
    server)."""
    roots = []
    for name in ("ispa_server", "ispa_pose", "ispa"):
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            raise RuntimeError(f"{name} is not installed: pip install -e . (make venv)")
        roots.append(str(Path(next(iter(spec.submodule_search_locations))).resolve().parent))
    old = os.environ.get("PYTHONPATH")
    return os.pathsep.join(dict.fromkeys([*roots, *([old] if old else [])]))


class ServerProcess:
    """An ``ispa-server`` subprocess listening on 127.0.0.1.

    Parameters
    ----------
    args : sequence of str
        Extra command-line flags (``--no-batching``, ``--max-sessions 128``, ...).
    port : int
        gRPC port; 0 picks a free one (read back from the ``listening`` log line).
        Give a fixed port to restart a replica where its clients expect it.
    env : dict, optional
        Extra environment variables (``ISPA_*`` settings).
    log_level : str
        The server's log level; its JSON lines go to a temporary file (:attr:`log_path`).
    """

    def __init__(
        self,
        args: Sequence[str] = (),
        *,
        port: int = 0,
        env: dict[str, str] | None = None,
        log_level: str = "INFO",
    ) -> None:
        self.args = list(args)
        self.requested_port = port
        self.env = dict(env or {})
        self.log_level = log_level
        self.port: int | None = None
        self.metrics_port: int | None = None
        self.proc: subprocess.Popen[bytes] | None = None
        self._dir = tempfile.TemporaryDirectory(prefix="ispa-server-")
        self.log_path = Path(self._dir.name) / "server.log"

    @property
    def target(self) -> str:
        """``127.0.0.1:port`` of the gRPC endpoint."""
        return f"127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        """Process id of the running server."""
        assert self.proc is not None, "server not started"
        return self.proc.pid

    def start(self, timeout: float = 180.0) -> ServerProcess:
        """Spawn the server and wait until its health check says SERVING.

        Ports are chosen here (free ones unless given), so readiness does not depend on
        the log level. Raises if the process dies or is not ready within ``timeout``.
        """
        self.port = self.requested_port or free_port()
        args = list(self.args)
        if "--no-metrics" in args:
            self.metrics_port = None
        elif "--metrics-port" in args:
            i = args.index("--metrics-port") + 1
            if args[i] == "0":
                args[i] = str(free_port())
            self.metrics_port = int(args[i])
        else:
            self.metrics_port = free_port()
            args += ["--metrics-port", str(self.metrics_port)]
        cmd = server_command(self.port, "--log-level", self.log_level, *args)
        env = {**os.environ, "PYTHONPATH": _pythonpath(), **self.env}
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        log = open(self.log_path, "wb")  # noqa: SIM115  (owned by the child; closed below)
        try:
            self.proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=log)
        finally:
            log.close()
        deadline = time.monotonic() + timeout
        with grpc.insecure_channel(self.target) as ch:
            check = ch.unary_unary(
                "/grpc.health.v1.Health/Check",
                request_serializer=lambda _: b"",
                response_deserializer=lambda b: b,
            )
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(
                        f"server exited with {self.proc.returncode}:\n{self.log_text()[-4000:]}"
                    )
                try:
                    # HealthCheckResponse with status SERVING (1) serializes to 08 01.
                    if check(None, timeout=1.0) == b"\x08\x01":
                        return self
                except grpc.RpcError:
                    pass
                time.sleep(0.1)
        self.kill()
        raise TimeoutError(f"server not ready after {timeout:.0f} s:\n{self.log_text()[-4000:]}")

    def log_text(self) -> str:
        """Everything the server wrote to stdout and stderr so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def log_lines(self) -> list[dict]:
        """The JSON log lines so far (lines that are not JSON are skipped)."""
        out = []
        for line in self.log_text().splitlines():
            try:
                doc = json.loads(line)
            except ValueError:
                continue
            if isinstance(doc, dict):
                out.append(doc)
        return out

    def rss_mb(self) -> float:
        """The server's resident memory with its render workers' (if any), MiB."""
        return tree_rss_mb(self.pid)

    def metrics_text(self) -> str:
        """The Prometheus endpoint's text (needs a metrics port)."""
        import urllib.request

        if self.metrics_port is None:
            raise RuntimeError("server runs without a metrics port")
        url = f"http://127.0.0.1:{self.metrics_port}/metrics"
        with urllib.request.urlopen(url, timeout=10) as resp:
            return resp.read().decode("utf-8")

    def sample(self, name: str) -> float:
        """Sum of every sample of series ``name`` (all label sets) from the metrics endpoint."""
        total = 0.0
        for line in self.metrics_text().splitlines():
            if line.startswith(name) and line[len(name) : len(name) + 1] in ("{", " "):
                total += float(line.rsplit(" ", 1)[1])
        return total

    def terminate(self, timeout: float = 60.0) -> int:
        """SIGTERM, then wait; returns the exit status (SIGKILL after ``timeout``)."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return int(self.proc.returncode)

    def kill(self) -> None:
        """SIGKILL (no drain) and reap."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        try:
            if self.proc is not None and self.proc.poll() is None:
                self.terminate(timeout=30.0)
        finally:
            self._dir.cleanup()


# --- clients --------------------------------------------------------------------------


@dataclass(frozen=True)
class CallRecord:
    """One finished call: when it started (monotonic s), how long it took, its status name."""

    client: int
    start: float
    latency_s: float
    code: str


@dataclass
class LoadResult:
    """What :func:`run_clients` measured.

    Attributes
    ----------
    clients : int
    calls : list of CallRecord
        Every timed call (warm-up calls excluded), in completion order.
    wall_s : float
        From the moment all clients started timing until the last timed call ended.
    """

    clients: int
    calls: list[CallRecord] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def ok(self) -> list[CallRecord]:
        """The successful calls."""
        return [c for c in self.calls if c.code == "OK"]

    @property
    def errors(self) -> dict[str, int]:
        """Failed calls by status name."""
        return dict(Counter(c.code for c in self.calls if c.code != "OK"))

    @property
    def throughput(self) -> float:
        """Successful calls per second, summed over the clients (closed-loop estimate).

        Every client calls back to back, so client ``i`` completes calls at the rate
        ``n_i / Σ latency_i``; the server's throughput is the sum of those rates. Unlike
        completions ÷ wall time, this does not depend on where the measurement window
        cuts the last calls, which matters when a call takes seconds under load.
        """
        per_client: dict[int, list[float]] = {}
        for c in self.ok:
            per_client.setdefault(c.client, []).append(c.latency_s)
        return sum(len(v) / sum(v) for v in per_client.values() if sum(v) > 0)

    @property
    def wall_throughput(self) -> float:
        """Successful calls per second of wall time (first start to last end)."""
        return len(self.ok) / self.wall_s if self.wall_s > 0 else 0.0

    def percentile(self, q: float) -> float:
        """Latency percentile ``q`` (0–100) of the successful calls, milliseconds."""
        lat = [c.latency_s for c in self.ok]
        return float(np.percentile(lat, q) * 1000) if lat else float("nan")

    def summary(self) -> dict[str, float | int | dict[str, int]]:
        """Counts, throughput and p50/p95/p99 latency as plain numbers."""
        return {
            "clients": self.clients,
            "calls": len(self.calls),
            "errors": self.errors,
            "wall_s": round(self.wall_s, 3),
            "throughput_per_s": round(self.throughput, 3),
            "wall_throughput_per_s": round(self.wall_throughput, 3),
            "p50_ms": round(self.percentile(50), 1),
            "p95_ms": round(self.percentile(95), 1),
            "p99_ms": round(self.percentile(99), 1),
        }


def align_request(
    image: bytes,
    box: tuple[float, float, float, float] | None = None,
    *,
    max_iterations: int | None = None,
    tau: float | None = None,
) -> pose_pb2.AlignRequest:
    """An AlignRequest without its session id (set per client)."""
    req = pose_pb2.AlignRequest(image=pose_pb2.Image(encoded=image))
    if box is not None:
        req.box.CopyFrom(pose_pb2.Box(x0=box[0], y0=box[1], x1=box[2], y1=box[3]))
    if max_iterations is not None:
        req.max_iterations = max_iterations
    if tau is not None:
        req.tau.CopyFrom(pose_pb2.Tolerance(azimuth=tau, elevation=tau, tilt=tau))
    return req


def open_channel(
    target: str, credentials: grpc.ChannelCredentials | None = None, **kw: str
) -> grpc.Channel:
    """A channel with 64 MiB message limits (TLS when ``credentials`` are given)."""
    options = [*CHANNEL_OPTIONS, *kw.items()]
    if credentials is not None:
        return grpc.secure_channel(target, credentials, options=options)
    return grpc.insecure_channel(target, options=options)


def run_clients(
    target: str,
    request: pose_pb2.AlignRequest,
    *,
    clients: int,
    duration_s: float | None = None,
    calls_per_client: int | None = None,
    category: str = "chair",
    session_options: pose_pb2.SessionOptions | None = None,
    warmup_calls: int = 1,
    timeout_s: float = 120.0,
    metadata: Sequence[tuple[str, str]] = (),
    credentials: grpc.ChannelCredentials | None = None,
    on_call: Callable[[CallRecord], None] | None = None,
) -> LoadResult:
    """Run ``clients`` concurrent clients, each on its own channel and session.

    Every client creates a session, makes ``warmup_calls`` untimed calls, waits for
    the others, then calls ``Align`` back to back until ``duration_s`` has passed (a
    call started before the end still counts) or it made ``calls_per_client`` calls;
    finally it closes its session. A client whose session cannot be created records
    that failure as a call.

    Returns
    -------
    LoadResult
    """
    if (duration_s is None) == (calls_per_client is None):
        raise ValueError("give exactly one of duration_s and calls_per_client")
    result = LoadResult(clients=clients)
    lock = threading.Lock()
    t_begin = [0.0]
    # The action runs once, before any waiting thread is released: every client sees it.
    barrier = threading.Barrier(
        clients + 1, action=lambda: t_begin.__setitem__(0, time.monotonic())
    )
    ends: list[float] = []

    def record(rec: CallRecord) -> None:
        with lock:
            result.calls.append(rec)
        if on_call is not None:
            on_call(rec)

    def client(i: int) -> None:
        ch = open_channel(target, credentials)
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        sid = ""
        try:
            try:
                create = pose_pb2.CreateSessionRequest(category=category)
                if session_options is not None:
                    create.options.CopyFrom(session_options)
                sid = stub.CreateSession(
                    create, metadata=tuple(metadata), timeout=timeout_s
                ).session_id
                req = pose_pb2.AlignRequest()
                req.CopyFrom(request)
                req.session_id = sid
                md = (*metadata, (SESSION_HEADER, sid))
                for _ in range(warmup_calls):
                    stub.Align(req, metadata=md, timeout=timeout_s)
            except grpc.RpcError as exc:
                record(CallRecord(i, time.monotonic(), 0.0, exc.code().name))
                barrier.wait()
                return
            except BaseException:
                barrier.abort()
                raise
            barrier.wait()
            n = 0
            while True:
                t0 = time.monotonic()
                if duration_s is not None and t0 - t_begin[0] >= duration_s:
                    break
                if calls_per_client is not None and n >= calls_per_client:
                    break
                try:
                    stub.Align(req, metadata=md, timeout=timeout_s)
                    code = "OK"
                except grpc.RpcError as exc:
                    code = exc.code().name
                t1 = time.monotonic()
                record(CallRecord(i, t0, t1 - t0, code))
                n += 1
            with lock:
                ends.append(time.monotonic())
        finally:
            if sid:
                try:
                    stub.CloseSession(
                        pose_pb2.CloseSessionRequest(session_id=sid),
                        metadata=tuple(metadata),
                        timeout=30,
                    )
                except grpc.RpcError:
                    pass
            ch.close()

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    for t in threads:
        t.join()
    result.wall_s = (max(ends) if ends else time.monotonic()) - t_begin[0]
    return result


@dataclass
class SoakResult:
    """A bounded soak: the load, and the server's RSS sampled while it ran.

    Attributes
    ----------
    load : LoadResult
    samples : list of (float, float)
        (seconds since the clients started, RSS MiB), taken every ``sample_every_s``
        while the clients were running.
    warmup_s : float
    """

    load: LoadResult
    samples: list[tuple[float, float]]
    warmup_s: float

    @property
    def rss_after_warmup_mb(self) -> float:
        """The first RSS sample taken after the warm-up."""
        return next((m for t, m in self.samples if t >= self.warmup_s), self.samples[-1][1])

    @property
    def rss_end_mb(self) -> float:
        """The last RSS sample taken under load."""
        return self.samples[-1][1]

    @property
    def growth_ratio(self) -> float:
        """RSS at the end ÷ RSS after the warm-up (both under load)."""
        return self.rss_end_mb / self.rss_after_warmup_mb

    def summary(self) -> dict[str, object]:
        """RSS figures and the load summary as plain values."""
        return {
            "warmup_s": self.warmup_s,
            "rss_after_warmup_mb": round(self.rss_after_warmup_mb, 1),
            "rss_end_mb": round(self.rss_end_mb, 1),
            "rss_max_mb": round(max(m for _, m in self.samples), 1),
            "growth_ratio": round(self.growth_ratio, 4),
            "load": self.load.summary(),
        }


def soak(
    server_pid: int,
    target: str,
    request: pose_pb2.AlignRequest,
    *,
    clients: int,
    warmup_s: float,
    duration_s: float,
    sample_every_s: float = 1.0,
    **kw: object,
) -> SoakResult:
    """Run ``clients`` for ``warmup_s + duration_s`` seconds, sampling the server's RSS.

    Extra keyword arguments go to :func:`run_clients`.
    """
    holder: dict[str, LoadResult] = {}
    samples: list[tuple[float, float]] = []
    total = warmup_s + duration_s

    def load() -> None:
        holder["result"] = run_clients(
            target,
            request,
            clients=clients,
            duration_s=total,
            **kw,  # type: ignore[arg-type]
        )

    worker = threading.Thread(target=load, name="soak-clients", daemon=True)
    t0 = time.monotonic()
    worker.start()
    while worker.is_alive():
        t = time.monotonic() - t0
        if t <= total:  # after that the clients are finishing and closing sessions
            samples.append((t, tree_rss_mb(server_pid)))
        worker.join(timeout=sample_every_s)
    if "result" not in holder:
        raise RuntimeError("the soak's clients failed")
    return SoakResult(load=holder["result"], samples=samples, warmup_s=warmup_s)
