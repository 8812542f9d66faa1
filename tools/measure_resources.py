"""Measure one replica's memory and CPU, to size Kubernetes requests (docker/k8s/ispa.yaml).

Starts ``ispa-server`` as a subprocess on free loopback ports and reads its
``/proc/<pid>`` counters:

* RSS when it reports SERVING (models loaded, one renderer warmed), then after 1, 8,
  16 and 32 sessions (one warmed renderer each, default image size);
* CPU seconds (user + system, all threads) per CreateSession and per Align with the
  default options and with ``max_iterations=1``, on a rendered 256×256 photo;
* peak RSS (VmHWM) after 4 concurrent Aligns of a 1024×1024 photo.

Usage (from the repository root, with the server's dependencies installed)::

    python tools/measure_resources.py [--sessions 1,8,16,32] [--aligns 20] [--json out.json]

``ISPA_*`` variables in the environment reach the server (e.g. ``ISPA_INFERENCE_THREADS``);
``ISPA_RENDER_PROCESSES`` defaults to 0 here, as in the Kubernetes manifest.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proc:
    """Counters of one process from /proc."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self._tick = os.sysconf("SC_CLK_TCK")

    def status_kib(self, key: str) -> int:
        """A ``VmRSS``/``VmHWM`` style field of /proc/<pid>/status, KiB."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
        raise KeyError(key)

    def rss_mib(self) -> float:
        """Resident set size now, MiB."""
        return self.status_kib("VmRSS") / 1024

    def peak_mib(self) -> float:
        """Peak resident set size, MiB."""
        return self.status_kib("VmHWM") / 1024

    def cpu_s(self) -> float:
        """User + system CPU seconds of all threads so far."""
        fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / self._tick


def _photo(size: int):  # -> (size, size, 3) uint8
    from ispa_pose.geometry import Viewpoint
    from ispa_pose.rendering import TemplateRenderer
    from ispa_pose.templates import TemplateRegistry

    template = TemplateRegistry.load(REPO / "templates").for_category("chair")
    with TemplateRenderer(template, size, background=(128, 128, 128)) as r:
        return r.render(Viewpoint(30.0, 10.0, 0.0)).rgb


def measure(session_counts: list[int], aligns: int) -> dict[str, object]:
    """Run the measurements; returns the numbers (also printed)."""
    from ispa_client import PoseClient, RetryPolicy, ServingStatus

    port, mport = _free_port(), _free_port()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(REPO / "server"), str(REPO / "client"), env.get("PYTHONPATH", "")]
    )
    env.setdefault("ISPA_MAX_SESSIONS", str(max(session_counts) + 4))
    # As docker/k8s/ispa.yaml: renderers in the server process, so that /proc/<pid>
    # counts everything (render worker processes would hold the sessions' memory).
    env.setdefault("ISPA_RENDER_PROCESSES", "0")
    cmd = [
        sys.executable, "-m", "ispa_server.main", "--host", "127.0.0.1", "--port", str(port),
        "--metrics-port", str(mport), "--models-dir", str(REPO / "models"),
        "--templates-dir", str(REPO / "templates"), "--log-level", "WARNING",
    ]  # fmt: skip
    server = subprocess.Popen(cmd, env=env)
    proc = Proc(server.pid)
    out: dict[str, object] = {"env": {k: v for k, v in env.items() if k.startswith("ISPA_")}}
    try:
        t0 = time.perf_counter()
        with PoseClient(f"127.0.0.1:{port}", timeout=120, retries=RetryPolicy(8, 0.2, 1.0)) as c:
            while True:
                try:
                    if c.health() is ServingStatus.SERVING:
                        break
                except Exception:
                    pass
                if server.poll() is not None:
                    raise RuntimeError(f"ispa-server exited {server.returncode}")
                time.sleep(0.2)
            out["start_to_serving_s"] = round(time.perf_counter() - t0, 2)
            out["cpu_to_serving_s"] = round(proc.cpu_s(), 2)
            out["rss_serving_mib"] = round(proc.rss_mib(), 1)
            photo = _photo(256)

            sessions = []
            rss_by_sessions: dict[int, float] = {}
            create_cpu: list[float] = []
            for n in range(1, max(session_counts) + 1):
                c0 = proc.cpu_s()
                sessions.append(c.session("chair"))
                create_cpu.append(proc.cpu_s() - c0)
                if n in session_counts:
                    time.sleep(0.5)
                    rss_by_sessions[n] = round(proc.rss_mib(), 1)
            out["rss_mib_by_sessions"] = rss_by_sessions
            out["cpu_per_create_session_s"] = round(sum(create_cpu) / len(create_cpu), 3)
            counts = sorted(rss_by_sessions)
            if len(counts) >= 2:
                lo, hi = counts[0], counts[-1]
                per = (rss_by_sessions[hi] - rss_by_sessions[lo]) / (hi - lo)
                out["rss_mib_per_session"] = round(per, 1)

            for label, kwargs in (("default", {}), ("max_iterations_1", {"max_iterations": 1})):
                sessions[0].align(photo, **kwargs)  # first call pays lazy set-up
                c0, w0 = proc.cpu_s(), time.perf_counter()
                iterations = 0
                for i in range(aligns):
                    iterations += sessions[i % len(sessions)].align(photo, **kwargs).iterations
                cpu = (proc.cpu_s() - c0) / aligns
                out[f"align_{label}"] = {
                    "cpu_s": round(cpu, 3),
                    "wall_s": round((time.perf_counter() - w0) / aligns, 3),
                    "iterations": round(iterations / aligns, 2),
                }
            out["rss_after_aligns_mib"] = round(proc.rss_mib(), 1)

            big = _photo(1024)
            with ThreadPoolExecutor(4) as pool:
                list(pool.map(lambda s: s.align(big), sessions[:4]))
            out["rss_peak_after_4x1024px_mib"] = round(proc.peak_mib(), 1)
    finally:
        server.terminate()
        server.wait(timeout=30)
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; prints the measurements as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", default="1,8,16,32", help="session counts to sample RSS at")
    parser.add_argument("--aligns", type=int, default=20, help="Aligns to average CPU over")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args(argv)
    counts = sorted({int(x) for x in args.sessions.split(",")})
    result = measure(counts, args.aligns)
    text = json.dumps(result, indent=2)
    sys.stdout.write(text + "\n")
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
