"""The benchmark's building blocks: the reference loop's optical-flow disparity and loop.

``ispa-bench`` compares our loop with one shaped like the authors' released pipeline;
that comparison is only fair if the flow-based disparity has the same layout and
scale as our exact one, which is checked here on real renders.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import skimage
from conftest import MODELS, TEMPLATES, HeldOutPhoto, _heldout_index

from ispa_lab import bench
from ispa_lab.reference_loop import ReferenceLoop, flow_disparity
from ispa_pose.geometry import Viewpoint
from ispa_pose.model_set import ModelSet
from ispa_pose.preprocess import DISPARITY_SHIFT, DISPARITY_SIZE, prepare_render
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import TemplateRegistry


@pytest.fixture(scope="module")
def renderer() -> Iterator[TemplateRenderer]:
    registry = TemplateRegistry.load(TEMPLATES)
    with TemplateRenderer(registry.for_category("chair"), 192) as r:
        yield r


@pytest.mark.parametrize(
    "vp", [Viewpoint(30.0, 15.0), Viewpoint(-120.0, 35.0), Viewpoint(170.0, 5.0)]
)
def test_flow_disparity_has_the_exact_maps_layout_and_scale(
    renderer: TemplateRenderer, vp: Viewpoint
) -> None:
    a = renderer.render(vp)
    b = renderer.render(vp.moved(DISPARITY_SHIFT))
    prep = prepare_render(a.rgb, a.alpha, a.depth, vp)
    flow = flow_disparity(a.rgb, b.rgb, a.alpha, prep.matrix)
    exact = prep.disparity
    assert flow.shape == exact.shape == (2, DISPARITY_SIZE, DISPARITY_SIZE)
    assert flow.dtype == np.float32
    on = np.abs(exact).sum(0) > 0
    assert on.mean() > 0.1 and np.all(np.isfinite(flow))
    assert np.all(flow[:, ~on] == 0)  # zero off the object, as the exact map is
    # Same units: mean |displacement| agrees within a factor of three, and the two
    # fields point the same way on the object.
    ratio = np.abs(flow[:, on]).mean() / np.abs(exact[:, on]).mean()
    assert 1 / 3 < ratio < 3, ratio
    corr = np.corrcoef(flow[:, on].ravel(), exact[:, on].ravel())[0, 1]
    assert corr > 0.1, corr  # flow on flat-shaded renders is noisy, but not unrelated


def test_reference_loop_runs_its_fixed_iterations(
    renderer: TemplateRenderer, heldout_chair: HeldOutPhoto
) -> None:
    aligner = ModelSet.load(MODELS, threads=1).aligner()
    loop = ReferenceLoop(aligner, iterations=3)
    res = loop.align(renderer, heldout_chair.rgb, None, np.random.default_rng(0))
    again = loop.align(renderer, heldout_chair.rgb, None, np.random.default_rng(0))
    assert res.iterations == 3 and res.start == again.start
    assert res.viewpoint == again.viewpoint  # deterministic for a seed
    assert res.timings.render_ms > 0 and res.timings.total_ms >= res.timings.render_ms


def _bench_args(tmp_path: Path) -> list[str]:
    root, _ = _heldout_index()  # imports the dataset when it is not there yet
    backgrounds = Path(skimage.__file__).parent / "data"
    return ["--index", str(root / "index.json"), "--backgrounds", str(backgrounds),
            "--json", str(tmp_path / "bench.json")]  # fmt: skip


def test_quick_bench_latency_section_reports_its_headline_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``ispa-bench --quick`` end to end for its latency section (~30 s; all of it: slow)."""
    assert bench.main(["--quick", "--only", "latency", *_bench_args(tmp_path)]) == 0
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["environment"]["quick"] and report["align_ms_p50"] > 0
    assert report["serving_overhead_ratio"] > 0
    assert "align_ms_p50" in capsys.readouterr().out


@pytest.mark.slow
def test_quick_bench_runs_every_section(tmp_path: Path) -> None:
    """The whole ``ispa-bench --quick`` (about 4 minutes on two busy cores)."""
    assert bench.main(["--quick", *_bench_args(tmp_path)]) == 0
    report = json.loads((tmp_path / "bench.json").read_text())
    assert {
        "throughput_1",
        "reference_speedup",
        "rss_mb_per_session",
        "soak_rss_growth_ratio",
    } <= set(report)


def test_bench_without_the_dataset_says_which_target_to_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        bench.main(["--quick", "--index", str(tmp_path / "missing.json")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("not found: run 'make data' first (or give --index)")
