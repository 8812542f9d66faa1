"""``ispa-bench``: where an alignment's time goes, what serving costs, how it scales.

Sections (``--only`` picks some; all by default), each measured side by side in one
run because timings on a small shared machine are noisy — every comparison is a ratio
of medians taken in the same run:

``latency``
    One client, loopback gRPC to an ``ispa-server`` subprocess (default settings)
    against the same loop in-process (decode + :meth:`Aligner.align`, same networks,
    same render size), alternating call by call, at 1, 3, 5 and 10 iterations (τ = 0,
    so every iteration runs). Gives Align p50/p95, ``serving_overhead_ratio`` (gRPC
    median ÷ in-process median at 5 iterations, batching on as served, and with
    ``--no-batching``) and the per-iteration breakdown: decode, render, crop, exact
    disparity map, correspondence network on I_b, CNN_D, pose head, the rest of the
    loop, and the Python/gRPC overhead.
``throughput``
    Alignments/s (5 iterations, τ = 0) with 1, 2, 4, 8 and 16 concurrent clients, one
    channel and session each, with the defaults (batching on, render worker processes),
    batching off, and every renderer in the server process; ``concurrency_gain`` = 8 ÷ 1
    clients with the defaults. Medians over trials. The throughput is the closed-loop
    estimate of :attr:`LoadResult.throughput`; the CPU seconds the server and the
    clients spend per alignment give ``concurrency_gain_bound``, what two cores allow.
``reference``
    :class:`~ispa_lab.reference_loop.ReferenceLoop` (the released pipeline's shape)
    against ours with default settings on the same held-out photos:
    ``reference_speedup`` (median time per alignment, theirs ÷ ours) and both MedErr.
``memory``
    RSS of a server subprocess before and after opening 100 sessions, at the default
    render size (192) and at 96: ``rss_mb_per_session``.
``soak``
    16 clients for a bounded time; ``soak_rss_growth_ratio`` = server RSS at the end
    ÷ RSS after the warm-up, both under load.

Held-out photos are :func:`~ispa_lab.heldout.heldout_photos` of the test split
over background photos never used in training.

Example::

    ispa-bench --quick --json build/bench-quick.json
    ispa-bench --only latency throughput --json build/bench.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ispa_client._transport import SESSION_HEADER
from ispa_client.images import load_rgb
from ispa_lab.heldout import HeldOutPhoto, heldout_photos
from ispa_lab.loadgen import (
    ServerProcess,
    align_request,
    cpu_seconds,
    open_channel,
    run_clients,
    soak,
    tree_cpu_seconds,
)
from ispa_lab.reference_loop import ReferenceLoop
from ispa_pose.aligner import AlignOptions
from ispa_pose.geometry import geodesic_error_deg, med_err
from ispa_pose.limits import DEFAULT_IMAGE_SIZE, DEFAULT_INFERENCE_THREADS
from ispa_pose.loop_settings import LoopSettings
from ispa_pose.model_set import ModelSet
from ispa_pose.networks import Runner
from ispa_pose.preprocess import (
    Box,
    cell_mask,
    disparity_map,
    mask_box,
    normalize,
    square_crop_matrix,
    template_render_side,
    warp,
)
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import TemplateRegistry

log = logging.getLogger("ispa_lab.bench")

SECTIONS = ("latency", "throughput", "reference", "memory", "soak")
PHOTO_SECTIONS = ("latency", "throughput", "reference", "soak")
"""The sections that align held-out photos (they need the dataset index)."""
ITERATION_COUNTS = (1, 3, 5, 10)
SERVED = "served"
"""The latency row at the served settings (the session's own: the model set's LoopSettings)."""
CLIENT_COUNTS = (1, 2, 4, 8, 16)
DEFAULT_SIZE = DEFAULT_IMAGE_SIZE
SMALL_SIZE = 96


@dataclass(frozen=True)
class Sizes:
    """How much each section measures (``--quick`` or the full run)."""

    latency_trials: int
    throughput_s: float
    throughput_trials: int
    reference_photos: int
    sessions: int
    soak_clients: int
    soak_warmup_s: float
    soak_s: float


QUICK = Sizes(
    latency_trials=6,
    throughput_s=2.0,
    throughput_trials=1,
    reference_photos=8,
    sessions=100,
    soak_clients=8,
    soak_warmup_s=5.0,
    soak_s=15.0,
)
FULL = Sizes(
    latency_trials=20,
    throughput_s=8.0,
    throughput_trials=3,
    reference_photos=40,
    sessions=100,
    soak_clients=16,
    soak_warmup_s=20.0,
    soak_s=120.0,
)


@dataclass(frozen=True)
class BenchConfig:
    """Where the inputs are and how much to measure."""

    models: Path
    templates: Path
    index: Path
    backgrounds: tuple[Path, ...]
    sizes: Sizes
    seed: int = 7
    category: str = "chair"


# --- timing wrappers --------------------------------------------------------------------


class TimedRunner:
    """A :class:`Runner` that records ``(network, milliseconds)`` for every run."""

    def __init__(self, inner: Runner) -> None:
        self.inner = inner
        self.log: list[tuple[str, float]] = []

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run ``name`` on the inner runner and record how long it took."""
        t0 = time.perf_counter()
        out = self.inner.run(name, feeds)
        self.log.append((name, (time.perf_counter() - t0) * 1000))
        return out


def _stats(ms: Sequence[float]) -> dict[str, float]:
    a = np.asarray(ms, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "p50_ms": round(float(np.median(a)), 2),
        "p95_ms": round(float(np.percentile(a, 95)), 2),
        "mean_ms": round(float(a.mean()), 2),
    }


def _median(xs: Sequence[float]) -> float:
    return float(np.median(np.asarray(xs, dtype=np.float64))) if len(xs) else float("nan")


SERVER_THREADS: int = DEFAULT_INFERENCE_THREADS
"""onnxruntime threads of the in-process loops: the server's default, so both sides of a
comparison run the networks alike."""


def served_image_size(models: ModelSet) -> int:
    """Template render size the server gives sessions that choose none, for these models
    (192 for the shipped 160² networks)."""
    return template_render_side(models.manifest.input_size)


def session_options(loop: LoopSettings, size: int) -> Any:
    """``pose_pb2.SessionOptions`` asking for ``loop`` at ``size``² renders."""
    from ispa.pose.v1 import pose_pb2

    t = loop.tau_deg
    return pose_pb2.SessionOptions(
        image_size=size,
        tau=pose_pb2.Tolerance(azimuth=t[0], elevation=t[1], tilt=t[2]),
        max_iterations=loop.max_iterations,
        coarse_hypotheses=loop.hypotheses,
        flip_hypotheses=loop.flip,
        consensus_guard_deg=loop.guard_deg,
        max_jump_deg=loop.max_jump_deg,
        mirror_average=loop.mirror_average,
    )


def _server_args(cfg: BenchConfig, *extra: str) -> list[str]:
    return [
        "--models-dir",
        str(cfg.models),
        "--templates-dir",
        str(cfg.templates),
        "--metrics-port",
        "0",
        *extra,
    ]


# --- latency, overhead and the stage breakdown ------------------------------------------


SETTLE_S = 0.05
"""Pause before every timed call so that the other path's onnxruntime threads, which
spin for a while after a run, are idle again (both paths share the two cores)."""


def _grpc_align_ms(stub: Any, req: Any, md: tuple, cpu: list[float], pid: int) -> float:
    time.sleep(SETTLE_S)
    c0 = tree_cpu_seconds(pid) + cpu_seconds()
    t0 = time.perf_counter()
    stub.Align(req, metadata=md, timeout=300)
    ms = (time.perf_counter() - t0) * 1000
    cpu.append(tree_cpu_seconds(pid) + cpu_seconds() - c0)
    return ms


def bench_latency(cfg: BenchConfig, photos: list[HeldOutPhoto]) -> dict[str, Any]:
    """gRPC vs in-process Align latency per iteration count, and the stage breakdown."""
    from ispa.pose.v1 import pose_pb2, pose_pb2_grpc

    trials = cfg.sizes.latency_trials
    registry = TemplateRegistry.load(cfg.templates)
    template = registry.for_category(cfg.category)
    models = ModelSet.load(cfg.models, threads=SERVER_THREADS)
    timed = TimedRunner(models.networks)
    aligner = models.aligner(timed)
    size = served_image_size(models)
    renderer = models.template_renderer(template, size)
    loop = models.loop  # as a session that chooses nothing gets it
    chairs = [p for p in photos if p.category == cfg.category] or photos

    inproc_cpu: list[float] = []

    def inproc(photo: HeldOutPhoto, n: int | str) -> tuple[float, Any, list]:
        timed.log.clear()
        time.sleep(SETTLE_S)
        c0 = cpu_seconds()
        t0 = time.perf_counter()
        rgb = load_rgb(photo.png)  # the photo's pixels, as the server decodes a PNG
        t1 = time.perf_counter()
        res = aligner.align(
            renderer,
            rgb,
            photo.box,
            AlignOptions.from_loop(
                loop if n == SERVED else one.with_overrides(tau_deg=0.0, max_iterations=int(n))
            ),
        )
        t2 = time.perf_counter()
        inproc_cpu.append(cpu_seconds() - c0)
        return (t2 - t0) * 1000, (res, (t1 - t0) * 1000), list(timed.log)

    # The fixed iteration counts run one hypothesis (the per-iteration cost, comparable
    # across model sets and settings); "served" runs the served settings as they are.
    one = loop.with_overrides(hypotheses=1)
    out: dict[str, Any] = {
        "iterations": {},
        "trials": trials,
        "image_size": size,
        "served_loop": loop.to_manifest(),
    }
    breakdown_runs: list[tuple[Any, float, list]] = []
    try:
        for batching in (True, False):
            flag = "--batching" if batching else "--no-batching"
            with ServerProcess(_server_args(cfg, flag)) as srv:
                ch = open_channel(srv.target)
                stub = pose_pb2_grpc.PoseServiceStub(ch)
                sids = {
                    name: stub.CreateSession(
                        pose_pb2.CreateSessionRequest(
                            category=cfg.category, options=session_options(settings, size)
                        ),
                        timeout=120,
                    ).session_id
                    for name, settings in (("served", loop), ("k1", one))
                }
                # "served": the session's own settings, as a user gets them (the headline);
                # then fixed iteration counts with τ 0 (every iteration run) and k = 1.
                counts: tuple[int | str, ...] = (SERVED, *ITERATION_COUNTS) if batching else (5,)
                for n in counts:
                    reqs = []
                    for p in chairs:
                        if n == SERVED:
                            r = align_request(p.png, p.box_tuple)
                        else:
                            r = align_request(p.png, p.box_tuple, max_iterations=int(n), tau=0.0)
                        sid = sids["served" if n == SERVED else "k1"]
                        r.session_id = sid
                        reqs.append(r)
                    md = ((SESSION_HEADER, sid),)
                    g_cpu: list[float] = []
                    _grpc_align_ms(stub, reqs[0], md, g_cpu, srv.pid)  # warm both paths
                    inproc(chairs[0], n)
                    g_cpu.clear()
                    inproc_cpu.clear()
                    g_ms: list[float] = []
                    i_ms: list[float] = []
                    for t in range(trials):
                        k = t % len(chairs)
                        if t % 2 == 0:
                            g_ms.append(_grpc_align_ms(stub, reqs[k], md, g_cpu, srv.pid))
                            ms, res, nets = inproc(chairs[k], n)
                        else:
                            ms, res, nets = inproc(chairs[k], n)
                            g_ms.append(_grpc_align_ms(stub, reqs[k], md, g_cpu, srv.pid))
                        i_ms.append(ms)
                        if batching and n == 5:
                            breakdown_runs.append((res[0], res[1], nets))
                    key = f"{n}" if batching else f"{n}_no_batching"
                    # Neighbouring calls see the same background load, so the median of
                    # the per-pair ratios is steadier than the ratio of the medians.
                    paired = [g / i for g, i in zip(g_ms, i_ms, strict=True)]
                    out["iterations"][key] = {
                        "grpc": _stats(g_ms),
                        "in_process": _stats(i_ms),
                        "ratio_of_medians": round(_median(g_ms) / _median(i_ms), 4),
                        "median_paired_ratio": round(_median(paired), 4),
                        # CPU seconds (server + client vs in-process): the work serving
                        # adds, whatever else the machine is running.
                        "cpu_ratio": round(sum(g_cpu) / max(sum(inproc_cpu), 1e-9), 4),
                    }
                    log.info("latency n=%s: %s", key, out["iterations"][key])
                ch.close()
        out["breakdown_per_iteration"] = _breakdown(breakdown_runs, renderer, out)
    finally:
        renderer.close()
    return out


def _breakdown(runs: list[tuple[Any, float, list]], renderer: TemplateRenderer, lat: dict) -> dict:
    """Per-iteration medians from the in-process runs at 5 iterations."""
    render, corr_b, disp_net, pose, rest, prep = [], [], [], [], [], []
    decode, photo_f, coarse = [], [], []
    for res, decode_ms, nets in runs:
        decode.append(decode_ms)
        photo_f.append(res.timings.features_ms)
        coarse.append(res.timings.coarse_ms)
        # Network log: F_a, CNN_G, then (correspondence, disparity, pose) per iteration.
        per_it = [nets[2 + 3 * i : 5 + 3 * i] for i in range(res.iterations)]
        for step, calls in zip(res.trajectory, per_it, strict=True):
            names = [c[0] for c in calls]
            assert names == ["correspondence", "disparity", "pose"], names
            t = step.timings
            render.append(t.render_ms)
            corr_b.append(calls[0][1])
            prep.append(t.features_ms - calls[0][1])
            disp_net.append(calls[1][1])
            pose.append(calls[2][1])
            rest.append(t.inference_ms - calls[1][1] - calls[2][1])
    crop_ms, dmap_ms = _prep_split(renderer)
    prep_med = _median(prep)
    share = dmap_ms / max(crop_ms + dmap_ms, 1e-9)
    five = lat["iterations"]["5"]
    overhead = five["grpc"]["p50_ms"] - five["in_process"]["p50_ms"]
    return {
        "render_ms": round(_median(render), 2),
        "crop_ms": round(prep_med * (1 - share), 2),
        "disparity_map_ms": round(prep_med * share, 2),
        "correspondence_ms": round(_median(corr_b), 2),
        "disparity_net_ms": round(_median(disp_net), 2),
        "pose_head_ms": round(_median(pose), 2),
        "loop_rest_ms": round(_median(rest), 2),
        "grpc_overhead_ms": round(overhead / 5, 2),
        "per_request": {
            "decode_ms": round(_median(decode), 2),
            "photo_features_ms": round(_median(photo_f), 2),
            "coarse_ms": round(_median(coarse), 2),
            "grpc_overhead_ms": round(overhead, 2),
        },
        "note": "medians of in-process runs at 5 iterations (tau 0); crop vs exact disparity "
        "map split by a separate timing of the two on fresh renders; grpc_overhead is "
        "(gRPC p50 - in-process p50) / 5",
    }


def _prep_split(renderer: TemplateRenderer, frames: int = 20) -> tuple[float, float]:
    """Median ms of (crop + normalize + α grid) and of the exact disparity map."""
    from ispa_lab.bench_render import bench_viewpoints

    crop, dmap = [], []
    for vp in bench_viewpoints(frames, seed=1):
        r = renderer.render(vp)
        t0 = time.perf_counter()
        b = mask_box(r.alpha) or Box(0, 0, r.alpha.shape[1], r.alpha.shape[0])
        m = square_crop_matrix(b)
        normalize(warp(r.rgb, m))
        cell_mask(warp(r.alpha, m))
        t1 = time.perf_counter()
        disparity_map(r.depth, vp, m)
        t2 = time.perf_counter()
        crop.append((t1 - t0) * 1000)
        dmap.append((t2 - t1) * 1000)
    return _median(crop), _median(dmap)


# --- throughput -------------------------------------------------------------------------


def bench_throughput(cfg: BenchConfig, photos: list[HeldOutPhoto]) -> dict[str, Any]:
    """Alignments/s at 1..16 concurrent clients, batching on and off (medians over trials)."""
    s = cfg.sizes
    photo = next(p for p in photos if p.category == cfg.category)
    req = align_request(photo.png, photo.box_tuple, max_iterations=5, tau=0.0)
    out: dict[str, Any] = {
        "max_iterations": 5,
        "seconds_per_level": s.throughput_s,
        "trials": s.throughput_trials,
    }
    modes = {
        "batching": ["--batching"],
        "no_batching": ["--no-batching"],
        # The same defaults with every renderer in the server process (no render workers).
        "in_process_renderers": ["--batching", "--render-processes", "0"],
    }
    for key, flags in modes.items():
        runs: dict[int, list[dict]] = {c: [] for c in CLIENT_COUNTS}
        with ServerProcess(_server_args(cfg, *flags)) as srv:
            run_clients(srv.target, req, clients=2, calls_per_client=2)  # warm the server
            for _ in range(s.throughput_trials):
                for c in CLIENT_COUNTS:
                    cpu0, mine0 = tree_cpu_seconds(srv.pid), cpu_seconds()
                    r = run_clients(srv.target, req, clients=c, duration_s=s.throughput_s)
                    cpu, mine = tree_cpu_seconds(srv.pid) - cpu0, cpu_seconds() - mine0
                    summary = r.summary()
                    # CPU time per alignment barely depends on what else runs on the
                    # machine, unlike wall time; it bounds the throughput two cores allow.
                    n = max(len(r.ok), 1)
                    summary["server_cpu_s_per_alignment"] = round(cpu / n, 4)
                    summary["client_cpu_s_per_alignment"] = round(mine / n, 4)
                    runs[c].append(summary)
                    log.info("throughput %s clients=%d: %s", key, c, summary)
        out[key] = {
            str(c): {
                "throughput_per_s": round(_median([r["throughput_per_s"] for r in rs]), 3),
                "p50_ms": round(_median([r["p50_ms"] for r in rs]), 1),
                "p99_ms": round(_median([r["p99_ms"] for r in rs]), 1),
                "errors": sum(sum(r["errors"].values()) for r in rs),
                "server_cpu_s_per_alignment": round(
                    _median([r["server_cpu_s_per_alignment"] for r in rs]), 4
                ),
                "client_cpu_s_per_alignment": round(
                    _median([r["client_cpu_s_per_alignment"] for r in rs]), 4
                ),
            }
            for c, rs in runs.items()
        }
    return out


# --- reference loop vs ours -------------------------------------------------------------


def bench_reference(cfg: BenchConfig, photos: list[HeldOutPhoto]) -> dict[str, Any]:
    """Time and MedErr of the reference loop and of ours on the same held-out photos."""
    registry = TemplateRegistry.load(cfg.templates)
    models = ModelSet.load(cfg.models, threads=SERVER_THREADS)
    aligner = models.aligner()
    reference = ReferenceLoop(aligner)
    loop = models.loop  # as a session that chooses nothing gets it
    size = served_image_size(models)
    rng = np.random.default_rng(cfg.seed)
    renderers: dict[str, TemplateRenderer] = {}
    ours_ms, ref_ms, ours_err, ref_err, iters = [], [], [], [], []
    try:
        for i, p in enumerate(photos):
            if p.category not in renderers:
                renderers[p.category] = models.template_renderer(
                    registry.for_category(p.category), size
                )
            r = renderers[p.category]
            if i == 0:  # warm both paths once
                aligner.align(r, p.rgb, p.box, AlignOptions.from_loop(loop))
                reference.align(r, p.rgb, p.box, np.random.default_rng(0))

            def ours(p: HeldOutPhoto = p, r: TemplateRenderer = r) -> None:
                t0 = time.perf_counter()
                res = aligner.align(r, p.rgb, p.box, AlignOptions.from_loop(loop))
                ours_ms.append((time.perf_counter() - t0) * 1000)
                ours_err.append(geodesic_error_deg(res.viewpoint, p.truth))
                iters.append(res.iterations)

            def theirs(p: HeldOutPhoto = p, r: TemplateRenderer = r) -> None:
                t0 = time.perf_counter()
                res = reference.align(r, p.rgb, p.box, rng)
                ref_ms.append((time.perf_counter() - t0) * 1000)
                ref_err.append(geodesic_error_deg(res.viewpoint, p.truth))

            for f in (ours, theirs) if i % 2 == 0 else (theirs, ours):
                f()
    finally:
        for r in renderers.values():
            r.close()
    return {
        "photos": len(photos),
        "categories": sorted({p.category for p in photos}),
        "image_size": size,
        "ours": {
            **_stats(ours_ms),
            "med_err_deg": round(med_err(ours_err), 2),
            "mean_iterations": round(float(np.mean(iters)), 2),
            "options": "tau 1 deg, at most 5 iterations, CNN_G start, 1 hypothesis",
        },
        "reference": {
            **_stats(ref_ms),
            "med_err_deg": round(med_err(ref_err), 2),
            "iterations": reference.iterations,
        },
        "speedup_of_medians": round(_median(ref_ms) / _median(ours_ms), 3),
        "speedup_of_means": round(float(np.mean(ref_ms) / np.mean(ours_ms)), 3),
    }


# --- memory -------------------------------------------------------------------------------


TRIM_WAIT_S = 1.5
"""After closing sessions, wait this long: the server gives freed memory back to the OS
(``malloc_trim``) within a second of seeing sessions go away."""


def bench_memory(cfg: BenchConfig) -> dict[str, Any]:
    """Server RSS per open session at the default and the small render size."""
    from ispa.pose.v1 import pose_pb2, pose_pb2_grpc

    n = cfg.sizes.sessions
    out: dict[str, Any] = {"sessions": n}
    for size in (DEFAULT_SIZE, SMALL_SIZE):
        args = _server_args(cfg, "--max-sessions", str(n + 8))
        with ServerProcess(args) as srv:
            ch = open_channel(srv.target)
            stub = pose_pb2_grpc.PoseServiceStub(ch)
            create = pose_pb2.CreateSessionRequest(
                category=cfg.category, options=pose_pb2.SessionOptions(image_size=size)
            )

            def close(sid: str, stub: Any = stub) -> None:
                stub.CloseSession(pose_pb2.CloseSessionRequest(session_id=sid), timeout=30)

            close(stub.CreateSession(create, timeout=120).session_id)  # lazy one-offs
            time.sleep(0.5)
            base = srv.rss_mb()
            sids = [stub.CreateSession(create, timeout=120).session_id for _ in range(n)]
            time.sleep(0.5)
            full = srv.rss_mb()
            for sid in sids:
                close(sid)
            time.sleep(TRIM_WAIT_S)
            after = srv.rss_mb()
            # A second cycle tells retention (freed memory reused) from a leak (growth).
            sids = [stub.CreateSession(create, timeout=120).session_id for _ in range(n)]
            time.sleep(0.5)
            full2 = srv.rss_mb()
            for sid in sids:
                close(sid)
            time.sleep(TRIM_WAIT_S)
            after2 = srv.rss_mb()
            ch.close()
        out[str(size)] = {
            "rss_before_mb": round(base, 1),
            "rss_with_sessions_mb": round(full, 1),
            "rss_after_close_mb": round(after, 1),
            "rss_with_sessions_again_mb": round(full2, 1),
            "rss_after_close_again_mb": round(after2, 1),
            "mb_per_session": round((full - base) / n, 3),
            "mb_per_session_second_cycle": round((full2 - after) / n, 3),
            # Growth of the peak from one cycle to the next: ~0 unless something leaks.
            "peak_growth_mb_per_session": round((full2 - full) / n, 3),
        }
        log.info("memory size=%d: %s", size, out[str(size)])
    return out


# --- soak ---------------------------------------------------------------------------------


def bench_soak(cfg: BenchConfig, photos: list[HeldOutPhoto]) -> dict[str, Any]:
    """RSS of a server under steady load: after warm-up vs at the end (both under load)."""
    s = cfg.sizes
    photo = next(p for p in photos if p.category == cfg.category)
    req = align_request(photo.png, photo.box_tuple, max_iterations=3, tau=0.0)
    with ServerProcess(_server_args(cfg)) as srv:
        res = soak(
            srv.pid,
            srv.target,
            req,
            clients=s.soak_clients,
            warmup_s=s.soak_warmup_s,
            duration_s=s.soak_s,
            sample_every_s=2.0,
        )
    return {"clients": s.soak_clients, "soak_s": s.soak_s, "max_iterations": 3, **res.summary()}


# --- driver -------------------------------------------------------------------------------


def run(cfg: BenchConfig, sections: Sequence[str]) -> dict[str, Any]:
    """Run the chosen sections and return the report (flat headline keys + details)."""
    from ispa_pose.rendering import select_platform

    manifest = json.loads((cfg.models / "manifest.json").read_text())
    report: dict[str, Any] = {
        "environment": {
            "cpu_count": os.cpu_count(),
            "opengl_platform": select_platform(),
            "models_trained": bool(manifest.get("training", {}).get("trained", False)),
            "models_pose_sha256": str(manifest["networks"]["pose"]["sha256"])[:16],
            "quick": cfg.sizes == QUICK,
            "sizes": asdict(cfg.sizes),
        }
    }
    need_photos = any(x in sections for x in PHOTO_SECTIONS)
    photos: list[HeldOutPhoto] = []
    if need_photos:
        count = max(cfg.sizes.reference_photos, 8)
        photos = heldout_photos(cfg.index, cfg.backgrounds, count, cfg.seed)
    t_all = time.perf_counter()
    if "latency" in sections:
        lat = bench_latency(cfg, photos)
        report["latency"] = lat
        five = lat["iterations"]["5"]
        served = lat["iterations"][SERVED]
        report["align_ms_p50"] = served["grpc"]["p50_ms"]
        report["align_ms_p95"] = served["grpc"]["p95_ms"]
        report["align_ms_p50_5_iterations"] = five["grpc"]["p50_ms"]
        report["serving_overhead_ratio"] = five["ratio_of_medians"]
        report["serving_overhead_ratio_paired"] = five["median_paired_ratio"]
        report["serving_cpu_ratio"] = five["cpu_ratio"]
        nb5 = lat["iterations"]["5_no_batching"]
        report["serving_overhead_ratio_no_batching"] = nb5["ratio_of_medians"]
        report["serving_overhead_ratio_no_batching_paired"] = nb5["median_paired_ratio"]
    if "throughput" in sections:
        tp = bench_throughput(cfg, photos)
        report["throughput"] = tp
        for c in CLIENT_COUNTS:
            report[f"throughput_{c}"] = tp["batching"][str(c)]["throughput_per_s"]
        report["concurrency_gain"] = round(report["throughput_8"] / report["throughput_1"], 3)
        for mode in ("no_batching", "in_process_renderers"):
            m = tp[mode]
            report[f"concurrency_gain_{mode}"] = round(
                m["8"]["throughput_per_s"] / m["1"]["throughput_per_s"], 3
            )
        report["throughput_8_in_process_renderers"] = tp["in_process_renderers"]["8"][
            "throughput_per_s"
        ]
        # Two cores can at most run 2 / (CPU seconds per alignment) alignments a second.
        b = tp["batching"]
        cpu1 = b["1"]["server_cpu_s_per_alignment"] + b["1"]["client_cpu_s_per_alignment"]
        cpu8 = b["8"]["server_cpu_s_per_alignment"] + b["8"]["client_cpu_s_per_alignment"]
        cores = os.cpu_count() or 1
        report["cores_busy_with_1_client"] = round(cpu1 * report["throughput_1"], 3)
        report["concurrency_gain_bound"] = round(
            (cores / cpu8) / report["throughput_1"] if cpu8 > 0 else float("nan"), 3
        )
    if "reference" in sections:
        ref = bench_reference(cfg, photos[: cfg.sizes.reference_photos])
        report["reference"] = ref
        report["reference_speedup"] = ref["speedup_of_medians"]
        report["reference_med_err_deg"] = ref["reference"]["med_err_deg"]
        report["ours_med_err_deg"] = ref["ours"]["med_err_deg"]
    if "memory" in sections:
        mem = bench_memory(cfg)
        report["memory"] = mem
        report["rss_mb_per_session"] = mem[str(DEFAULT_SIZE)]["mb_per_session"]
        report["rss_mb_per_session_96"] = mem[str(SMALL_SIZE)]["mb_per_session"]
    if "soak" in sections:
        soak = bench_soak(cfg, photos)
        report["soak"] = soak
        report["soak_rss_growth_ratio"] = soak["growth_ratio"]
    report["environment"]["bench_s"] = round(time.perf_counter() - t_all, 1)
    return report


HEADLINE = (
    "align_ms_p50",
    "align_ms_p95",
    "align_ms_p50_5_iterations",
    "serving_overhead_ratio",
    "serving_overhead_ratio_paired",
    "serving_cpu_ratio",
    "serving_overhead_ratio_no_batching",
    "serving_overhead_ratio_no_batching_paired",
    "throughput_1",
    "throughput_8",
    "concurrency_gain",
    "concurrency_gain_no_batching",
    "concurrency_gain_in_process_renderers",
    "throughput_8_in_process_renderers",
    "cores_busy_with_1_client",
    "concurrency_gain_bound",
    "reference_speedup",
    "reference_med_err_deg",
    "ours_med_err_deg",
    "rss_mb_per_session",
    "rss_mb_per_session_96",
    "soak_rss_growth_ratio",
)


def format_report(report: dict[str, Any]) -> str:
    """The headline figures, one per line."""
    lines = [f"models trained: {report['environment']['models_trained']}"]
    for k in HEADLINE:
        if k in report:
            lines.append(f"{k:<38}{report[k]}")
    b = report.get("latency", {}).get("breakdown_per_iteration")
    if b:
        lines.append(
            "per iteration (ms): "
            + ", ".join(f"{k}={v}" for k, v in b.items() if k.endswith("_ms"))
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """CLI entry point of ``ispa-bench``; returns the exit status."""
    ap = argparse.ArgumentParser(
        prog="ispa-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="CI-sized run (about 2 minutes)")
    ap.add_argument("--json", type=Path, metavar="OUT", help="write the report as JSON")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--templates", type=Path, default=Path("templates"))
    ap.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    ap.add_argument(
        "--backgrounds",
        type=Path,
        action="append",
        help="background photos (default /usr/share/backgrounds/mate/nature)",
    )
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    sections = a.only or SECTIONS
    if not a.index.is_file() and set(sections) & set(PHOTO_SECTIONS):
        ap.error(f"{a.index} not found: run 'make data' first (or give --index)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    cfg = BenchConfig(
        models=a.models,
        templates=a.templates,
        index=a.index,
        backgrounds=tuple(a.backgrounds or [Path("/usr/share/backgrounds/mate/nature")]),
        sizes=QUICK if a.quick else FULL,
        seed=a.seed,
    )
    report = run(cfg, sections)
    report["environment"]["command"] = " ".join(["ispa-bench", *(argv or sys.argv[1:])])
    report["environment"]["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    sys.stdout.write(format_report(report))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
