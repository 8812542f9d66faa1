"""``ispa-bench-render``: how long the template renderer takes, per template and size.

For every template and image size it measures, on one process and one reused
renderer, the three costs a session pays:

* creation (mesh load, OpenGL context, scene upload: what opening a session costs),
* warm-up (the first frame, which compiles shaders),
* steady-state frames (median and 90th percentile over viewpoints drawn like
  PASCAL3D+: azimuth uniform, elevation 0–40°, tilt ±10°).

The one-off cost of choosing the OpenGL platform (a probe subprocess) and importing
pyrender is reported once, apart from the per-renderer numbers.

``--multisample 4 0`` repeats every row per MSAA sample count (templates are served
single-sampled, :data:`~ispa_pose.rendering.TEMPLATE_MULTISAMPLE`; pyrender's own
default is 4×).

``--parallel N`` measures instead whether renderers draw in parallel: frames per
second of one renderer, of N renderers in N threads of one process, and of N renderers
in N processes, trials interleaved (what bounds the server's concurrency gain: Mesa's
llvmpipe draws one frame at a time per process; docs/performance.md).

Example::

    ispa-bench-render --templates templates --sizes 128 224 --frames 100 --json bench.json
    ispa-bench-render --sizes 192 --multisample 4 0
    LP_NUM_THREADS=1 ispa-bench-render --parallel 2 --sizes 192
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ispa_pose.geometry import Viewpoint
from ispa_pose.rendering import TEMPLATE_MULTISAMPLE, TemplateRenderer, select_platform
from ispa_pose.templates import Template, TemplateRegistry, UnknownTemplate

DEFAULT_SIZES = (128, 224)
DEFAULT_FRAMES = 60


@dataclass(frozen=True)
class RenderBench:
    """Timings of one renderer (one template at one size).

    Attributes
    ----------
    template_id, category : str
        What was rendered.
    faces : int
        Triangles in the template mesh.
    size : int
        Images are ``size``×``size`` pixels.
    multisample : int
        MSAA samples (0 = off).
    parts : bool
        Whether each frame also computed the part-label image.
    frames : int
        Number of timed frames.
    create_ms : float
        Constructing the renderer without warm-up, in milliseconds.
    warmup_ms : float
        The first frame, in milliseconds.
    median_ms, p90_ms, min_ms, max_ms : float
        Per-frame render time over the timed frames, in milliseconds.
    """

    template_id: str
    category: str
    faces: int
    size: int
    multisample: int
    parts: bool
    frames: int
    create_ms: float
    warmup_ms: float
    median_ms: float
    p90_ms: float
    min_ms: float
    max_ms: float


@dataclass(frozen=True)
class BenchReport:
    """Everything one ``ispa-bench-render`` run measured.

    Attributes
    ----------
    platform : str
        OpenGL platform in use (``egl`` or ``osmesa``).
    setup_ms : float
        Choosing the platform and importing pyrender, once per process, in milliseconds.
    seed : int
        Seed of the viewpoint sequence.
    cpu_count : int
        Logical CPUs of the machine (rendering here may be Mesa on the CPU).
    results : list of RenderBench
        One entry per template and size.
    """

    platform: str
    setup_ms: float
    seed: int
    cpu_count: int
    results: list[RenderBench]


def bench_viewpoints(n: int, seed: int = 0) -> list[Viewpoint]:
    """``n`` viewpoints drawn like PASCAL3D+ (azimuth uniform, elevation 0–40°, tilt ±10°)."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-180.0, 180.0, n)
    el = rng.uniform(0.0, 40.0, n)
    tilt = rng.uniform(-10.0, 10.0, n)
    return [Viewpoint(float(a), float(e), float(t)) for a, e, t in zip(az, el, tilt, strict=True)]


def bench_template(
    template: Template,
    size: int,
    frames: int,
    *,
    parts: bool = False,
    seed: int = 0,
    multisample: int = TEMPLATE_MULTISAMPLE,
) -> RenderBench:
    """Time creation, warm-up and ``frames`` frames of one renderer.

    Parameters
    ----------
    template : Template
        Template to render.
    size : int
        Image side in pixels.
    frames : int
        Number of timed frames (at least 1), each at a different viewpoint.
    parts : bool
        Also compute the part-label image in every frame.
    seed : int
        Seed of the viewpoint sequence (the same for every template and size).
    multisample : int
        MSAA samples of the renderer.
    """
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    t0 = time.perf_counter()
    renderer = TemplateRenderer(template, size, warmup=False, multisample=multisample)
    create = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        renderer.render(Viewpoint(30.0, 15.0, 0.0), parts=parts)
        warmup = time.perf_counter() - t0
        times = np.empty(frames)
        for i, vp in enumerate(bench_viewpoints(frames, seed)):
            t0 = time.perf_counter()
            renderer.render(vp, parts=parts)
            times[i] = time.perf_counter() - t0
    finally:
        renderer.close()
    ms = times * 1e3
    return RenderBench(
        template_id=template.id,
        category=template.category,
        faces=int(len(template.face_parts())),
        size=int(size),
        multisample=int(multisample),
        parts=parts,
        frames=frames,
        create_ms=create * 1e3,
        warmup_ms=warmup * 1e3,
        median_ms=float(np.median(ms)),
        p90_ms=float(np.percentile(ms, 90)),
        min_ms=float(ms.min()),
        max_ms=float(ms.max()),
    )


def run_bench(
    templates: Sequence[Template],
    sizes: Sequence[int] = DEFAULT_SIZES,
    frames: int = DEFAULT_FRAMES,
    *,
    parts: bool = False,
    seed: int = 0,
    multisample: Sequence[int] = (TEMPLATE_MULTISAMPLE,),
) -> BenchReport:
    """Benchmark every template at every size and MSAA count; see :func:`bench_template`."""
    t0 = time.perf_counter()
    platform = select_platform()
    import pyrender  # noqa: F401  (its import cost belongs to setup, not to the first renderer)

    setup = time.perf_counter() - t0
    results = [
        bench_template(t, s, frames, parts=parts, seed=seed, multisample=m)
        for t in templates
        for s in sizes
        for m in multisample
    ]
    return BenchReport(
        platform=platform,
        setup_ms=setup * 1e3,
        seed=seed,
        cpu_count=os.cpu_count() or 0,
        results=results,
    )


def _render_frames(template: Template, size: int, frames: int, start: Any = None) -> float:
    """Seconds for ``frames`` frames of a fresh, warmed renderer (after ``start`` is set)."""
    r = TemplateRenderer(template, size)
    try:
        vps = bench_viewpoints(frames)
        if start is not None:
            start.wait()
        t0 = time.perf_counter()
        for vp in vps:
            r.render(vp)
        return time.perf_counter() - t0
    finally:
        r.close()


def _process_worker(
    store: str, template_id: str, size: int, frames: int, start: Any, out: Any
) -> None:
    select_platform()
    template = TemplateRegistry.load(Path(store)).get(template_id)
    out.put(_render_frames(template, size, frames, start))


def bench_parallel(
    store: Path, template: Template, size: int, frames: int, workers: int, trials: int = 3
) -> dict[str, Any]:
    """Frames/s of 1 renderer, of ``workers`` renderers in threads, and in processes.

    Each trial starts every renderer (and waits for its warm-up) before a common start
    signal; the wall time is the slowest renderer's. Medians over ``trials``, the three
    modes interleaved trial by trial.
    """
    import multiprocessing as mp
    import threading
    from concurrent.futures import ThreadPoolExecutor

    select_platform()
    ctx = mp.get_context("spawn")
    rates: dict[str, list[float]] = {"one": [], "threads": [], "processes": []}
    for _ in range(trials):
        rates["one"].append(frames / _render_frames(template, size, frames))
        start = threading.Barrier(workers)
        with ThreadPoolExecutor(workers) as pool:
            futures = [
                pool.submit(_render_frames, template, size, frames, start) for _ in range(workers)
            ]
            walls = [f.result() for f in futures]
        rates["threads"].append(workers * frames / max(walls))
        pstart, out = ctx.Barrier(workers), ctx.Queue()
        procs = [
            ctx.Process(
                target=_process_worker, args=(str(store), template.id, size, frames, pstart, out)
            )
            for _ in range(workers)
        ]
        for p in procs:
            p.start()
        pwalls = [out.get(timeout=300) for _ in procs]
        for p in procs:
            p.join()
        rates["processes"].append(workers * frames / max(pwalls))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    return {
        "template_id": template.id,
        "size": size,
        "frames": frames,
        "workers": workers,
        "trials": trials,
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "frames_per_s": {k: round(v, 1) for k, v in med.items()},
        "threads_speedup": round(med["threads"] / med["one"], 3),
        "processes_speedup": round(med["processes"] / med["one"], 3),
        "all_trials": {k: [round(x, 1) for x in v] for k, v in rates.items()},
    }


def format_report(report: BenchReport) -> str:
    """A fixed-width text table of a report, one line per template and size."""
    lines = [
        f"platform {report.platform}, setup {report.setup_ms:.0f} ms (once per process), "
        f"{report.cpu_count} CPUs, seed {report.seed}",
        f"{'template':<22}{'faces':>7}{'size':>6}{'msaa':>6}{'parts':>6}{'frames':>7}"
        f"{'create':>9}{'warmup':>9}{'median':>9}{'p90':>9}   (ms)",
    ]
    for r in report.results:
        lines.append(
            f"{r.template_id:<22}{r.faces:>7}{r.size:>6}{r.multisample:>6}"
            f"{'yes' if r.parts else 'no':>6}"
            f"{r.frames:>7}{r.create_ms:>9.1f}{r.warmup_ms:>9.1f}{r.median_ms:>9.2f}"
            f"{r.p90_ms:>9.2f}"
        )
    return "\n".join(lines) + "\n"


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    """CLI entry point of ``ispa-bench-render``; returns the exit status."""
    ap = argparse.ArgumentParser(
        prog="ispa-bench-render",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--templates", type=Path, default=Path("templates"), help="template store folder"
    )
    ap.add_argument(
        "--template",
        action="append",
        dest="template_ids",
        metavar="ID",
        help="benchmark only this template id (repeatable; default: all)",
    )
    ap.add_argument(
        "--sizes",
        type=_positive_int,
        nargs="+",
        default=list(DEFAULT_SIZES),
        help="image sides in pixels (default: %(default)s)",
    )
    ap.add_argument(
        "--frames",
        type=_positive_int,
        default=DEFAULT_FRAMES,
        help="timed frames per template and size (default: %(default)s)",
    )
    ap.add_argument("--parts", action="store_true", help="also compute part-label images")
    ap.add_argument(
        "--multisample",
        type=int,
        nargs="+",
        default=[TEMPLATE_MULTISAMPLE],
        metavar="N",
        help="MSAA sample counts to measure (default: the served %(default)s)",
    )
    ap.add_argument(
        "--parallel",
        type=_positive_int,
        metavar="N",
        help="measure 1 renderer vs N in threads vs N in processes instead (first size)",
    )
    ap.add_argument("--seed", type=int, default=0, help="viewpoint sequence seed")
    ap.add_argument("--json", type=Path, metavar="OUT", help="also write the report as JSON")
    args = ap.parse_args(argv)

    registry = TemplateRegistry.load(args.templates)
    if args.template_ids:
        try:
            templates = [registry.get(t) for t in args.template_ids]
        except UnknownTemplate as exc:
            ap.error(f"{exc}; known: {', '.join(t.id for t in registry.templates)}")
    else:
        templates = list(registry.templates)
    if args.parallel:
        par = bench_parallel(
            args.templates, templates[0], args.sizes[0], args.frames, args.parallel
        )
        sys.stdout.write(json.dumps(par, indent=1) + "\n")
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(par, indent=1) + "\n")
        return 0
    report = run_bench(
        templates,
        args.sizes,
        args.frames,
        parts=args.parts,
        seed=args.seed,
        multisample=args.multisample,
    )
    sys.stdout.write(format_report(report))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(asdict(report), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
