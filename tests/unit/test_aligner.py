"""The refinement loop with a fake renderer and a fake network runner.

The fake pose head is a perfect oracle: it knows the true viewpoint of the photo and
the viewpoint the fake renderer last rendered, and puts its logits on the μ-law bin of
the true correction.  The loop must then walk to the truth and stop below τ.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from ispa_pose.aligner import (
    COARSE_AZIMUTH_BINS,
    RENDER_ELEVATION_RANGE,
    Aligner,
    AlignmentCancelled,
    AlignOptions,
    AlignStep,
    InvalidInput,
)
from ispa_pose.geometry import (
    AZIMUTH_BINS,
    DEFAULT_DISTANCE,
    ELEVATION_BINS,
    TILT_BINS,
    Viewpoint,
    wrap_angle,
)
from ispa_pose.preprocess import Box, mask_box
from ispa_pose.rendering import RenderResult

RENDER = 64


def disc(h: int, w: int, cx: float, cy: float, r: float) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return (((x + 0.5 - cx) ** 2 + (y + 0.5 - cy) ** 2) <= r * r).astype(np.float32)


@dataclass
class FakeRenderer:
    """Renders a flat disc whatever the viewpoint, and remembers the viewpoints."""

    size: int = RENDER
    rendered: list[Viewpoint] = field(default_factory=list)

    def render(self, vp: Viewpoint, *, parts: bool = False) -> RenderResult:
        self.rendered.append(vp)
        alpha = disc(self.size, self.size, 32, 30, 14)
        rgb = np.where(alpha[..., None] > 0, 200, 128).astype(np.uint8).repeat(3, axis=2)
        return RenderResult(rgb=rgb, alpha=alpha, depth=alpha * 2.0)


def logits(n: int, index: int, height: float = 50.0) -> np.ndarray:
    x = np.zeros((1, n), np.float32)
    x[0, index] = height
    return x


@dataclass
class OracleRunner:
    """Fake networks; the pose head answers the true correction from the last render."""

    renderer: FakeRenderer
    truth: Viewpoint
    coarse_order: tuple[int, ...] = (5,)
    confusion: Callable[[float], float] | None = None
    calls: list[str] = field(default_factory=list)

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self.calls.append(name)
        for v in feeds.values():
            assert v.dtype == np.float32 and v.shape[0] == 1
        if name == "correspondence":
            assert feeds["image"].shape == (1, 3, 160, 160)
            return {
                "descriptors": np.zeros((1, 64, 10, 10), np.float32),
                "features": np.zeros((1, 112, 10, 10), np.float32),
            }
        if name == "direct":
            return {
                "azimuth": logits(360, int(np.floor(self.truth.azimuth + 180)) % 360),
                "elevation": logits(90, int(np.floor(self.truth.elevation + 10))),
                "tilt": logits(60, int(np.floor(self.truth.tilt + 30))),
            }
        if name == "coarse":
            az = np.zeros((1, COARSE_AZIMUTH_BINS), np.float32)
            for rank, i in enumerate(self.coarse_order):
                az[0, i] = 10.0 - rank
            return {"azimuth": az, "elevation": logits(7, 2)}
        if name == "disparity":
            assert feeds["disparity"].shape == (1, 2, 40, 40)
            return {"disparity_features": np.zeros((1, 32, 10, 10), np.float32)}
        assert name == "pose"
        assert feeds["desc_a"].shape == feeds["desc_b"].shape == (1, 64, 10, 10)
        assert feeds["alpha_b"].shape == (1, 1, 10, 10)
        at = self.renderer.rendered[-1]
        d_az = float(wrap_angle(self.truth.azimuth - at.azimuth))
        d_el = self.truth.elevation - at.elevation
        height = 50.0 if self.confusion is None else self.confusion(d_az)
        return {
            "d_azimuth": logits(AZIMUTH_BINS.n, int(AZIMUTH_BINS.encode(d_az)), height),
            "d_elevation": logits(ELEVATION_BINS.n, int(ELEVATION_BINS.encode(d_el))),
            "d_tilt": logits(TILT_BINS.n, int(TILT_BINS.encode(self.truth.tilt))),
            "azimuth": np.zeros((1, 36), np.float32),
        }


def as_rendered(v: Viewpoint) -> Viewpoint:
    """How the loop renders the template for estimate ``v``."""
    el = float(np.clip(v.elevation, *RENDER_ELEVATION_RANGE))
    return Viewpoint(v.azimuth, el, 0.0, DEFAULT_DISTANCE)


def assert_updated_is_rendered_plus_delta(s: AlignStep) -> None:
    """A step's update is its render moved by its Δ, on all three axes."""
    u, r, d = s.updated, s.rendered, s.delta
    assert u.azimuth == pytest.approx(float(wrap_angle(r.azimuth + d[0])), abs=1e-6)
    assert u.elevation == pytest.approx(r.elevation + d[1], abs=1e-6)
    assert u.tilt == pytest.approx(float(wrap_angle(r.tilt + d[2])), abs=1e-6)


# The loop these tests were written for: τ 1°, one hypothesis, every step taken (the
# served defaults are the model set's measured point, which other tests check).
Classic = functools.partial(AlignOptions, tau=(1.0, 1.0, 1.0), hypotheses=1, max_jump_deg=180.0)

PHOTO = np.full((90, 120, 3), 90, np.uint8)
TRUTH = Viewpoint(37.0, 12.0, 4.0)


def setup(truth: Viewpoint = TRUTH, **kw: object) -> tuple[Aligner, FakeRenderer, OracleRunner]:
    r = FakeRenderer()
    runner = OracleRunner(r, truth, **kw)  # type: ignore[arg-type]
    return Aligner(runner), r, runner


def az_gap(a: Viewpoint, b: Viewpoint) -> float:
    return abs(float(wrap_angle(a.azimuth - b.azimuth)))


# -- the loop ---------------------------------------------------------------------------


def test_loop_converges_to_the_truth_and_stops_below_tau() -> None:
    aligner, r, _ = setup()
    res = aligner.align(r, PHOTO, options=Classic(max_iterations=10))  # type: ignore[arg-type]
    assert res.converged
    assert 2 <= res.iterations < 10
    assert len(res.trajectory) == res.iterations == len(r.rendered)
    assert az_gap(res.viewpoint, TRUTH) < 1.0
    assert abs(res.viewpoint.elevation - TRUTH.elevation) < 1.2
    assert abs(res.viewpoint.tilt - TRUTH.tilt) < 2.5  # one tilt bin around 4°
    prev, last = res.trajectory[-2:]
    assert all(abs(d) < 1.0 for d in last.moved(prev.updated))  # the estimate stood still
    assert all(abs(d) < 1.0 for d in last.delta[:2])
    assert all(abs(d) >= 1.0 for d in res.trajectory[0].delta[:2])
    # Renders are untilted, at the template distance.
    assert all(v.tilt == 0.0 and v.distance == DEFAULT_DISTANCE for v in r.rendered)
    assert res.score > 0.99 and res.hypothesis == 0
    t = res.timings
    assert min(t.features_ms, t.coarse_ms, t.render_ms, t.inference_ms) >= 0
    assert t.total_ms >= t.render_ms + t.inference_ms


def test_max_azimuth_step_clips_every_iterations_azimuth_change() -> None:
    truth = Viewpoint(150.0, 12.0, 4.0)
    start = Viewpoint(10.0, 12.0, 0.0)
    aligner, r, _ = setup(truth)
    opts = Classic(start=start, max_iterations=10, max_azimuth_step=30.0)
    res = aligner.align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    moves = [s.delta[0] for s in res.trajectory]
    # 140° to go at ≤ 30° a step: four clipped steps, then the rest, then convergence.
    assert moves[:4] == [30.0] * 4
    assert abs(moves[4]) < 30.0
    assert res.converged and az_gap(res.viewpoint, truth) < 1.0
    for s in res.trajectory:
        assert_updated_is_rendered_plus_delta(s)
    # Unclipped, the oracle jumps there in one step.
    aligner, r, _ = setup(truth)
    res = aligner.align(r, PHOTO, options=Classic(start=start, max_iterations=10))  # type: ignore[arg-type]
    assert abs(res.trajectory[0].delta[0]) > 100.0


@dataclass
class SwingsAfter:
    """Wraps a runner: after ``after`` pose-head calls CNN_R answers Δθ = ``swing`` every
    time, as it swings on shapes it never saw."""

    inner: OracleRunner
    after: int
    swing: float = 90.0
    pose_calls: int = 0

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.inner.run(name, feeds)
        if name == "pose":
            self.pose_calls += 1
            if self.pose_calls > self.after:
                out["d_azimuth"] = logits(
                    AZIMUTH_BINS.n, int(AZIMUTH_BINS.encode(self.swing)), 50.0
                )
        return out


def test_max_jump_ends_a_hypothesis_before_a_later_swing() -> None:
    start = Viewpoint(TRUTH.azimuth + 120.0, TRUTH.elevation, 0.0).wrapped()

    def align(**kw: object):  # type: ignore[no-untyped-def]
        r = FakeRenderer()
        runner = SwingsAfter(OracleRunner(r, TRUTH), after=2)
        steps: list[AlignStep] = []
        opts = Classic(start=start, tau=(0.0,) * 3, max_iterations=5, **kw)  # type: ignore[arg-type]
        return Aligner(runner).align(r, PHOTO, options=opts, on_step=steps.append), steps, r  # type: ignore[arg-type]

    # The first step may turn by anything (120° here); the oracle then stands at the truth
    # (a 0° step); the third step would swing by 90° and ends the hypothesis instead.
    res, streamed, r = align(max_jump_deg=45.0)
    assert abs(res.trajectory[0].moved(start)[0]) > 100.0
    assert res.iterations == len(res.trajectory) == len(streamed) == 2
    assert len(r.rendered) == 3  # the swing was computed, then dropped
    assert not res.converged and az_gap(res.viewpoint, TRUTH) < 1.0
    # Off (180°): every swing is taken.
    res, streamed, _ = align(max_jump_deg=180.0)
    assert res.iterations == len(streamed) == 5 and az_gap(res.viewpoint, TRUTH) > 80.0


def test_tau_zero_runs_exactly_max_iterations() -> None:
    aligner, r, _ = setup()
    res = aligner.align(r, PHOTO, options=Classic(tau=(0.0, 0.0, 0.0), max_iterations=7))  # type: ignore[arg-type]
    assert not res.converged
    assert res.iterations == len(res.trajectory) == len(r.rendered) == 7
    assert [s.index for s in res.trajectory] == list(range(7))


def test_on_step_sees_every_step_in_order_and_steps_chain() -> None:
    aligner, r, _ = setup()
    seen: list[AlignStep] = []
    start = Viewpoint(-20.0, 30.0, 0.0)
    res = aligner.align(
        r,  # type: ignore[arg-type]
        PHOTO,
        options=Classic(tau=(0.0, 0.0, 0.0), max_iterations=4, start=start),
        on_step=seen.append,
    )
    assert tuple(seen) == res.trajectory
    assert [s.index for s in seen] == [0, 1, 2, 3]
    assert seen[0].rendered == as_rendered(start)
    assert r.rendered == [s.rendered for s in seen]  # what was rendered, as it was
    for a, b in zip(seen, seen[1:], strict=False):
        assert b.rendered == as_rendered(a.updated)
    for a in seen:
        assert_updated_is_rendered_plus_delta(a)
    assert res.viewpoint == seen[-1].updated


def test_cancelled_stops_before_the_next_iteration() -> None:
    aligner, r, _ = setup()
    polls: list[int] = []
    seen: list[AlignStep] = []

    def cancelled() -> bool:
        polls.append(len(seen))
        return len(polls) == 3

    with pytest.raises(AlignmentCancelled):
        aligner.align(
            r,  # type: ignore[arg-type]
            PHOTO,
            options=Classic(tau=(0.0, 0.0, 0.0), max_iterations=10),
            on_step=seen.append,
            cancelled=cancelled,
        )
    assert polls == [0, 1, 2]  # polled before each iteration
    assert len(seen) == len(r.rendered) == 2


def test_start_skips_the_coarse_classifier() -> None:
    aligner, r, runner = setup()
    start = Viewpoint(200.0, 25.0, 3.0)
    res = aligner.align(r, PHOTO, options=Classic(start=start, hypotheses=3))  # type: ignore[arg-type]
    assert "coarse" not in runner.calls
    assert res.coarse == start.wrapped()
    assert res.trajectory[0].rendered == as_rendered(start.wrapped())
    assert res.timings.coarse_ms == 0.0
    assert len(res.alternatives) == 1


def test_coarse_gives_the_top_k_bin_centres_by_probability() -> None:
    aligner, r, _ = setup(coarse_order=(3, 12, 0))
    pf = aligner.photo_features(PHOTO)
    top = aligner.coarse(pf, 3)
    assert [v.azimuth for v, _ in top] == pytest.approx([-101.25, 101.25, -168.75])
    probs = [p for _, p in top]
    assert probs == sorted(probs, reverse=True) and 0 < sum(probs) <= 1
    assert all(v.elevation == pytest.approx(15.0, abs=1e-3) and v.tilt == 0 for v, _ in top)


def test_hypotheses_keep_the_most_confident_and_report_every_one() -> None:
    # Coarse ranks bin 7 (−11.25°) first; the truth is 1° from bin 3's centre.
    truth = Viewpoint(-100.25, 15.0, 0.0)
    aligner, r, _ = setup(truth, coarse_order=(7, 3, 12))
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=1, hypotheses=3)
    res = aligner.align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    assert len(res.alternatives) == 3
    assert res.hypothesis == 1
    assert res.coarse.azimuth == pytest.approx(-101.25)
    assert res.viewpoint == res.alternatives[1][0]
    assert res.score == res.alternatives[1][1] == max(s for _, s in res.alternatives)
    assert res.alternatives[0][1] < 0.01 and res.score > 0.99
    assert {s.hypothesis for s in res.trajectory} == {1}
    assert len(r.rendered) == 3  # one iteration per hypothesis


def test_the_winner_is_the_best_score_whatever_the_dynamics() -> None:
    # A head that is less sure the farther the render is from the photo.
    aligner, r, _ = setup(
        Viewpoint(150.0, 20.0, 0.0),
        coarse_order=(0, 4, 8, 15),
        confusion=lambda d: 12.0 - abs(d) / 15.0,
    )
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=2, hypotheses=4)
    res = aligner.align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    scores = [s for _, s in res.alternatives]
    assert len(scores) == 4
    assert res.hypothesis == int(np.argmax(scores))
    assert res.score == max(scores)
    assert res.viewpoint == res.alternatives[res.hypothesis][0]


def test_renders_are_clipped_to_the_trained_elevations() -> None:
    aligner, r, _ = setup(Viewpoint(0.0, 30.0, 0.0))
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=1, start=Viewpoint(0.0, 80.0, 0.0))
    aligner.align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    assert r.rendered[0].elevation == RENDER_ELEVATION_RANGE[1]


def test_elevation_correction_is_relative_to_the_rendered_elevation() -> None:
    # The estimate starts at 80°, rendered at 65°; the photo is one elevation-bin
    # centre (−30.05°) below the render, at 34.95°.  A perfect head answers exactly
    # that Δφ, so one iteration must land on the photo (it lands at 80 − 30.05).
    below = float(ELEVATION_BINS.centers_deg()[1])
    truth = Viewpoint(0.0, RENDER_ELEVATION_RANGE[1] + below, 0.0)
    aligner, r, _ = setup(truth)
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=1, start=Viewpoint(0.0, 80.0, 0.0))
    res = aligner.align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    assert res.trajectory[0].rendered.elevation == RENDER_ELEVATION_RANGE[1]
    assert res.trajectory[0].delta[1] == pytest.approx(below, abs=1e-3)
    assert res.viewpoint.elevation == pytest.approx(truth.elevation, abs=0.1)


def test_tilt_delta_is_the_photos_tilt_and_convergence_is_the_estimate_standing_still() -> None:
    # Templates are rendered untilted, so every step's Δψ is the photo's whole tilt;
    # the loop still converges once the estimate stops moving (tilt included).
    truth = Viewpoint(10.0, 20.0, float(TILT_BINS.centers_deg()[TILT_BINS.n // 2 + 3]))
    assert abs(truth.tilt) > 2.0
    aligner, r, _ = setup(truth)
    opts = Classic(tau=(1.0, 1.0, 1.0), max_iterations=6, start=Viewpoint(10.0, 20.0, 0.0))
    res = aligner.align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    assert all(s.delta[2] == pytest.approx(truth.tilt, abs=1e-3) for s in res.trajectory)
    assert all(s.rendered.tilt == 0.0 for s in res.trajectory)
    assert res.converged and res.iterations == 2  # tilt moved in step 1, stood in step 2
    assert res.viewpoint.tilt == pytest.approx(truth.tilt, abs=1e-3)
    first, second = res.trajectory
    assert first.moved(Viewpoint(10.0, 20.0, 0.0))[2] == pytest.approx(truth.tilt, abs=1e-3)
    moved = second.moved(first.updated)
    assert moved[2] == pytest.approx(0.0, abs=1e-3) and all(abs(d) < 1.0 for d in moved)


def test_the_loop_names_the_papers_networks() -> None:
    import inspect

    src = inspect.getsource(Aligner.step)
    assert "self.siamese(" in src and "self.cnn_d(" in src and "self.cnn_r(" in src
    assert "self.cnn_g(" in inspect.getsource(Aligner.coarse)
    # Only the named wrappers (the paper's networks and the direct baseline) call the runner.
    runs = [
        name
        for name, member in inspect.getmembers(Aligner, inspect.isfunction)
        if "self.runner.run(" in inspect.getsource(member)
    ]
    assert sorted(runs) == ["cnn_d", "cnn_g", "cnn_r", "direct_classifier", "siamese"]
    assert inspect.getsource(Aligner).count("self.runner.run(") == len(runs)


@dataclass
class MirrorAwareRunner(OracleRunner):
    """The oracle, told apart by the photo's sides: on the mirrored photo the truth is
    mirrored too, and the head's confidence there is ``mirror_height``."""

    mirror_height: float = 50.0
    photo_height: float = 50.0
    flipped: bool = False
    photos: list[np.ndarray] = field(default_factory=list)

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if name == "correspondence":
            img = feeds["image"][0, 0]
            left, right = img[:, :80].mean(), img[:, 80:].mean()
            if abs(left - right) > 0.2:  # the photo (renders are symmetric discs)
                self.flipped = bool(left > right)
                self.photos.append(feeds["image"][0])
        out = OracleRunner.run(self, name, feeds)
        if name == "pose":
            truth = self.truth.mirrored() if self.flipped else self.truth
            at = self.renderer.rendered[-1]
            d_az = float(wrap_angle(truth.azimuth - at.azimuth))
            h = self.mirror_height if self.flipped else self.photo_height
            out["d_azimuth"] = logits(AZIMUTH_BINS.n, int(AZIMUTH_BINS.encode(d_az)), h)
            out["d_tilt"] = logits(TILT_BINS.n, int(TILT_BINS.encode(truth.tilt)))
        return out


SIDED = np.concatenate(
    [np.full((90, 60, 3), 40, np.uint8), np.full((90, 60, 3), 220, np.uint8)], axis=1
)


@pytest.mark.parametrize("mirror_wins", [True, False])
def test_mirror_aligns_the_mirrored_photo_too_and_keeps_the_more_confident(
    mirror_wins: bool,
) -> None:
    r = FakeRenderer()
    # A head that is sure of itself only on one of the two images.
    low, high = 0.5, 50.0
    runner = MirrorAwareRunner(
        r, TRUTH, mirror_height=high if mirror_wins else low,
        photo_height=low if mirror_wins else high,
    )  # fmt: skip
    seen: list[AlignStep] = []
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=3, mirror=True)
    res = Aligner(runner).align(r, SIDED, box=Box(0, 0, 100, 90), options=opts, on_step=seen.append)  # type: ignore[arg-type]
    assert runner.calls.count("coarse") == 2 and len(r.rendered) == 6
    assert len(res.alternatives) == 2 and len(seen) == 6
    # Both runs walk to the truth, the mirrored one in the mirrored photo's frame, and
    # come back mirrored: every reported viewpoint is in the photo's frame.
    for v, _ in res.alternatives:
        assert az_gap(v, TRUTH) < 1.0 and abs(v.tilt - TRUTH.tilt) < 2.5
    assert res.hypothesis == (1 if mirror_wins else 0)
    assert res.score == max(c for _, c in res.alternatives) > 0.99
    assert {s.hypothesis for s in res.trajectory} == {res.hypothesis}
    assert [s.hypothesis for s in seen] == [0, 0, 0, 1, 1, 1]
    for a, b in zip(res.trajectory, res.trajectory[1:], strict=False):
        assert b.rendered == as_rendered(a.updated)
    for a in res.trajectory:
        assert_updated_is_rendered_plus_delta(a)
    assert res.viewpoint == res.trajectory[-1].updated
    # The relayed steps are the winner's, as returned (mirrored back exactly once).
    assert (seen[3:] if mirror_wins else seen[:3]) == list(res.trajectory)
    # Timings add up over both runs.
    t = res.timings
    assert t.render_ms == pytest.approx(sum(s.timings.render_ms for s in seen))
    assert t.total_ms >= t.render_ms + t.inference_ms


def test_mirror_of_a_start_is_mirrored_and_the_mirrored_run_sees_the_mirrored_crop() -> None:
    r = FakeRenderer()
    runner = MirrorAwareRunner(r, TRUTH)
    start = Viewpoint(50.0, 10.0, 3.0)
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=1, start=start, mirror=True)
    sided = SIDED.copy()
    sided[20:30, 15:25] = 0  # a mark inside the box, off its centre
    Aligner(runner).align(r, sided, box=Box(10, 5, 70, 80), options=opts)  # type: ignore[arg-type]
    assert "coarse" not in runner.calls
    assert [v.azimuth for v in r.rendered] == pytest.approx([50.0, -50.0])
    # The mirrored run sees the same object crop, mirrored.
    first, second = runner.photos
    np.testing.assert_array_equal(second, first[:, :, ::-1])
    # The mirrored features map photo pixels to the mirrored crop's pixels.
    aligner = Aligner(runner)
    pf = aligner.photo_features(sided, Box(10, 5, 70, 80))
    pfm = aligner.mirrored_features(pf)
    for x, y in [(10.0, 5.0), (40.0, 42.5), (69.0, 79.0)]:
        u, v = pf.matrix @ [x, y, 1.0]
        assert pfm.matrix @ [x, y, 1.0] == pytest.approx([159.0 - u, v])
    assert pfm.shape == pf.shape
    # Features that do not keep their crop cannot be mirrored.
    pf = aligner.photo_features(sided)
    pf.crop = None
    with pytest.raises(ValueError, match="crop"):
        aligner.align_features(r, pf, opts)  # type: ignore[arg-type]
    assert Viewpoint(30.0, 5.0, -7.0).mirrored() == Viewpoint(-30.0, 5.0, 7.0)


# -- options and inputs -----------------------------------------------------------------


@pytest.mark.parametrize(
    "opts",
    [
        Classic(tau=(math.nan, 1.0, 1.0)),
        Classic(tau=(1.0, -0.1, 1.0)),
        Classic(tau=(1.0, 1.0, math.inf)),
        Classic(tau=(1.0, 1.0)),  # type: ignore[arg-type]
        Classic(max_iterations=0),
        Classic(max_iterations=51),
        Classic(hypotheses=0),
        Classic(hypotheses=COARSE_AZIMUTH_BINS + 1),
        Classic(start=Viewpoint(math.nan, 0.0, 0.0)),
        Classic(max_azimuth_step=0.0),
        Classic(max_azimuth_step=180.5),
        Classic(max_azimuth_step=math.nan),
        Classic(guard_deg=-1.0),
        Classic(guard_deg=180.5),
        Classic(guard_deg=math.nan),
        Classic(max_jump_deg=0.0),
        Classic(max_jump_deg=181.0),
        Classic(max_jump_deg=math.nan),
    ],
)
def test_validate_rejects_out_of_range_options(opts: AlignOptions) -> None:
    with pytest.raises(InvalidInput):
        opts.validate()
    aligner, r, _ = setup()
    with pytest.raises(InvalidInput):
        aligner.align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    assert r.rendered == []


@pytest.mark.parametrize(
    "opts",
    [
        Classic(),
        Classic(tau=(0.0, 0.0, 0.0), max_iterations=1),
        Classic(max_iterations=50, hypotheses=COARSE_AZIMUTH_BINS),
        Classic(start=Viewpoint(540.0, 10.0, 0.0)),
        Classic(max_azimuth_step=0.5),
        Classic(max_azimuth_step=180.0),
        Classic(guard_deg=0.0),
        Classic(guard_deg=180.0),
        Classic(max_jump_deg=0.5),
        Classic(max_jump_deg=180.0),
    ],
)
def test_validate_accepts_the_limits(opts: AlignOptions) -> None:
    opts.validate()


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((0, 0, 3), np.uint8),
        np.zeros((0, 10, 3), np.uint8),
        np.zeros((20, 20), np.uint8),
        np.zeros((20, 20, 1), np.uint8),
        np.zeros((20, 20, 4), np.uint8),
        np.zeros((20, 20, 3), np.float32),
    ],
)
def test_photo_features_rejects_images_that_are_not_rgb(image: np.ndarray) -> None:
    aligner, _, runner = setup()
    with pytest.raises(InvalidInput):
        aligner.photo_features(image)
    assert runner.calls == []


@pytest.mark.parametrize(
    "box",
    [
        Box(-1, 0, 50, 50),
        Box(0, 0, 121, 50),
        Box(0, 0, 50, 91),
        Box(130, 0, 140, 10),
        Box(50, 10, 40, 60),  # inverted
        Box(10, 60, 40, 50),
        Box(10, 10, 10, 50),  # empty
        Box(math.nan, 0, 10, 10),
        Box(0, 0, math.inf, 10),
    ],
)
def test_photo_features_rejects_bad_boxes(box: Box) -> None:
    aligner, _, runner = setup()
    with pytest.raises(InvalidInput):
        aligner.photo_features(PHOTO, box)
    assert runner.calls == []


def test_photo_features_accepts_the_whole_image_as_a_box() -> None:
    aligner, _, _ = setup()
    pf = aligner.photo_features(PHOTO, Box(0, 0, 120, 90))
    assert pf.shape == (90, 120)
    assert pf.descriptors.shape == (1, 64, 10, 10) and pf.features.shape == (1, 112, 10, 10)


def test_silhouette_is_drawn_in_the_photos_frame() -> None:
    aligner, r, _ = setup()
    truth = disc(90, 120, 70, 45, 21)
    photo = np.where(truth[..., None] > 0, 200, 90).astype(np.uint8).repeat(3, axis=2)
    pf = aligner.photo_features(photo, mask_box(truth))
    sil = aligner.silhouette(r, TRUTH, pf)  # type: ignore[arg-type]
    assert sil.shape == (90, 120) and sil.dtype == np.uint8
    assert set(np.unique(sil)) <= {0, 255}
    on, want = sil > 0, truth > 0
    iou = (on & want).sum() / (on | want).sum()
    assert iou > 0.9
    assert r.rendered[-1].distance == DEFAULT_DISTANCE


# -- flipped starts and the trained scorer ------------------------------------------------


@dataclass
class FlipConfusedRunner(OracleRunner):
    """A pose head fooled by front/back (it answers "aligned" from the far side) and a
    trained ``aligned`` output that is not: high only within 15° of the truth."""

    scorer: bool = True

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = super().run(name, feeds)
        if name != "pose":
            return out
        at = self.renderer.rendered[-1]
        gap = float(wrap_angle(self.truth.azimuth - at.azimuth))
        if abs(gap) > 90:  # the far side looks like the near one to CNN_R's Δ heads
            out["d_azimuth"] = logits(AZIMUTH_BINS.n, int(AZIMUTH_BINS.encode(0.0)))
        if self.scorer:
            out["aligned"] = np.array([[8.0 if abs(gap) < 15 else -8.0]], np.float32)
        return out


def test_flip_refines_the_180_degree_turn_and_the_scorer_picks_it() -> None:
    r = FakeRenderer()
    # CNN_G's only guess is the back: class 1 (−146.25°), 180° from the truth's 37°.
    runner = FlipConfusedRunner(r, TRUTH, coarse_order=(1,))
    aligner = Aligner(runner)
    plain = aligner.align(r, PHOTO, options=Classic(max_iterations=6))  # type: ignore[arg-type]
    assert az_gap(plain.viewpoint, TRUTH) > 150  # stuck on the far side
    assert plain.score < 0.01  # ... and the scorer says so
    res = aligner.align(r, PHOTO, options=Classic(max_iterations=6, flip=True))  # type: ignore[arg-type]
    assert len(res.alternatives) == 2 and res.hypothesis == 1
    assert az_gap(res.viewpoint, TRUTH) < 1.0 and res.score > 0.99
    assert res.coarse.azimuth == pytest.approx(-146.25 + 180.0)
    # A given start is flipped too.
    start = Viewpoint(-140.0, 10.0, 0.0)
    res = aligner.align(r, PHOTO, options=Classic(max_iterations=6, flip=True, start=start))  # type: ignore[arg-type]
    assert [s.hypothesis for s in res.trajectory] == [1] * res.iterations
    assert az_gap(res.viewpoint, TRUTH) < 1.0


def test_without_a_scorer_output_the_delta_mass_decides() -> None:
    r = FakeRenderer()
    runner = FlipConfusedRunner(r, TRUTH, coarse_order=(1,), scorer=False)
    res = Aligner(runner).align(r, PHOTO, options=Classic(max_iterations=6, flip=True))  # type: ignore[arg-type]
    # Both ends look aligned to the Δ heads: the ±5° mass ties and the first hypothesis stays.
    assert res.hypothesis == 0 and res.score > 0.99
    assert az_gap(res.viewpoint, TRUTH) > 150


def test_tilt_sign_of_old_model_sets_is_corrected() -> None:
    from ispa_pose.networks import TILT_CONVENTION, Manifest

    assert Manifest({}).tilt_sign == -1.0  # exported before the switch to PASCAL3D+'s sign
    assert Manifest({"viewpoint_convention": {"tilt": TILT_CONVENTION}}).tilt_sign == 1.0
    r = FakeRenderer()
    opts = Classic(max_iterations=10)
    new = Aligner(OracleRunner(r, TRUTH)).align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    r2 = FakeRenderer()
    old = Aligner(OracleRunner(r2, TRUTH), tilt_sign=-1.0).align(r2, PHOTO, options=opts)  # type: ignore[arg-type]
    assert new.viewpoint.tilt == pytest.approx(-old.viewpoint.tilt)
    assert new.viewpoint.azimuth == pytest.approx(old.viewpoint.azimuth)


def test_direct_start_adds_the_direct_classifiers_estimate_as_a_hypothesis() -> None:
    r = FakeRenderer()
    runner = OracleRunner(r, TRUTH, coarse_order=(0,))  # CNN_G: the far side of the circle
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=1, hypotheses=1, direct_start=True)
    res = Aligner(runner, direct=True).align(r, PHOTO, options=opts)  # type: ignore[arg-type]
    assert runner.calls.count("direct") == 1 and len(res.alternatives) == 2
    # The second start is the direct estimate, 1° classes decoded to their centres.
    assert (
        az_gap(r.rendered[1], TRUTH) < 1.0 and abs(r.rendered[1].elevation - TRUTH.elevation) < 1.0
    )
    # Without the network, or without the option, nothing changes.
    for aligner, o in ((Aligner(runner), opts), (Aligner(runner, direct=True), Classic())):
        runner.calls.clear()
        res = aligner.align(r, PHOTO, options=o)  # type: ignore[arg-type]
        assert "direct" not in runner.calls and len(res.alternatives) == 1
    with pytest.raises(InvalidInput, match="no direct classifier"):
        Aligner(runner).direct(Aligner(runner).photo_features(PHOTO))


@dataclass
class DirectAt:
    """Wraps a runner: the direct classifier answers ``at`` (the loop's oracle another)."""

    inner: OracleRunner
    at: Viewpoint

    @property
    def calls(self) -> list[str]:
        return self.inner.calls

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if name == "direct":
            self.inner.calls.append(name)
            return OracleRunner(self.inner.renderer, self.at).run(name, feeds)
        return self.inner.run(name, feeds)


def coarse_bin(azimuth: float) -> int:
    """Index of CNN_G's azimuth bin whose centre is nearest ``azimuth``."""
    from ispa_pose.geometry import COARSE_BINS

    gaps = [abs(float(wrap_angle(COARSE_BINS.azimuth_center(i) - azimuth))) for i in range(16)]
    return int(np.argmin(gaps))


def test_guard_answers_the_direct_estimate_where_cnn_g_agrees_and_the_loop_walks_away() -> None:
    """The consensus guard (AlignOptions.guard_deg): CNN_G and the direct classifier see
    the view at TRUTH; CNN_R walks to a view 150° away. With the guard the answer is the
    direct estimate (and says so); without it, or where CNN_G disagrees, the loop's."""
    away = Viewpoint(TRUTH.azimuth + 150.0, TRUTH.elevation, TRUTH.tilt).wrapped()
    opts = Classic(tau=(0.0, 0.0, 0.0), max_iterations=3, hypotheses=1, guard_deg=45.0)

    def align(cnn_g_at: float, walks_to: Viewpoint, o: AlignOptions = opts):  # type: ignore[no-untyped-def]
        r = FakeRenderer()
        runner = DirectAt(OracleRunner(r, walks_to, coarse_order=(coarse_bin(cnn_g_at),)), TRUTH)
        return Aligner(runner, direct=True).align(r, PHOTO, options=o), runner  # type: ignore[arg-type]

    res, runner = align(TRUTH.azimuth, away)
    assert res.guarded and az_gap(res.viewpoint, TRUTH) < 1.0
    assert abs(res.viewpoint.elevation - TRUTH.elevation) < 1.0
    assert az_gap(res.trajectory[-1].updated, away) < 1.0  # the loop's own answer is kept
    # CNN_G disagrees with the direct classifier: the loop's answer stands.
    res, _ = align(TRUTH.azimuth + 90.0, away)
    assert not res.guarded and az_gap(res.viewpoint, away) < 1.0
    # The loop ends at the direct estimate: nothing to guard.
    res, _ = align(TRUTH.azimuth, TRUTH)
    assert not res.guarded and az_gap(res.viewpoint, TRUTH) < 1.0
    # Off by default (the direct classifier is not even run), and ignored with a start.
    for o in (Classic(tau=(0.0,) * 3, max_iterations=3), replace(opts, start=away)):
        res, runner = align(TRUTH.azimuth, away, o)
        assert not res.guarded and "direct" not in runner.calls
        assert az_gap(res.viewpoint, away) < 1.0


def test_decode_direct_takes_the_centre_of_the_most_likely_classes() -> None:
    from ispa_pose.aligner import decode_direct

    az = np.full((1, 360), -20.0, np.float32)
    az[0, [0, 359]] = 5.0  # equal mass at -179.5 and 179.5: the mode straddles ±180
    el = logits(90, 30)
    tilt = logits(60, 25)
    v = decode_direct(az, el, tilt)
    assert abs(abs(v.azimuth) - 180.0) < 1.0
    assert v.elevation == pytest.approx(20.5, abs=1e-3) and v.tilt == pytest.approx(-4.5, abs=1e-3)


@dataclass
class PairedRunner:
    """Networks for ``mirror_average``: CNN_R answers ``answers[row]`` (Δθ, Δψ, height of
    the Δθ logit) for each row of its batch, and every batch is recorded."""

    answers: tuple[tuple[float, float, float], ...]
    batches: dict[str, list[dict[str, np.ndarray]]] = field(default_factory=dict)

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self.batches.setdefault(name, []).append(feeds)
        n = next(iter(feeds.values())).shape[0]
        if name == "correspondence":
            img = feeds["image"]
            # Descriptors that tell an image from its mirror: the mean of its left half.
            desc = np.broadcast_to(
                img[:, :1, :, :80].mean((1, 2, 3))[:, None, None, None], (n, 64, 10, 10)
            )
            return {"descriptors": desc.astype(np.float32), "features": np.zeros((n, 112, 10, 10), np.float32)}  # fmt: skip
        if name == "coarse":
            return {"azimuth": logits(COARSE_AZIMUTH_BINS, 2), "elevation": logits(7, 2)}
        if name == "disparity":
            return {"disparity_features": np.zeros((n, 32, 10, 10), np.float32)}
        assert name == "pose" and n == len(self.answers)
        rows = [
            (logits(AZIMUTH_BINS.n, int(AZIMUTH_BINS.encode(az)), h), logits(TILT_BINS.n, int(TILT_BINS.encode(t))))
            for az, t, h in self.answers
        ]  # fmt: skip
        return {
            "d_azimuth": np.concatenate([a for a, _ in rows]),
            "d_elevation": np.concatenate([logits(ELEVATION_BINS.n, 10)] * n),
            "d_tilt": np.concatenate([t for _, t in rows]),
            "azimuth": np.zeros((n, 36), np.float32),
            "aligned": np.array([[2.0], [0.0]][:n], np.float32),
        }


@dataclass
class SidedRenderer(FakeRenderer):
    """A disc with a dark mark on its left: its mirror is told apart."""

    def render(self, vp: Viewpoint, *, parts: bool = False) -> RenderResult:
        r = FakeRenderer.render(self, vp, parts=parts)
        rgb = r.rgb.copy()
        rgb[20:40, 20:28] = 10
        return replace(r, rgb=rgb)


@pytest.mark.parametrize(
    ("mirrored_answer", "want_az", "want_tilt"),
    [
        ((-20.0, -4.0, 50.0), 20.0, 4.0),  # consistent: the mirror says the mirrored Δ
        ((30.0, 4.0, 80.0), -30.0, -4.0),  # the mirror is surer, turned back it decides
    ],
)
def test_mirror_average_runs_cnn_r_on_the_mirrored_pair_in_one_batch(
    mirrored_answer: tuple[float, float, float], want_az: float, want_tilt: float
) -> None:
    r = SidedRenderer()
    runner = PairedRunner(answers=((20.0, 4.0, 60.0), mirrored_answer))
    opts = Classic(
        tau=(0.0,) * 3, max_iterations=2, start=Viewpoint(10, 15, 0), mirror_average=True
    )
    res = Aligner(runner).align(r, SIDED, box=Box(0, 0, 100, 90), options=opts)  # type: ignore[arg-type]
    assert len(r.rendered) == 2  # one render per iteration: the mirrored one is flipped
    first = res.trajectory[0]
    assert first.delta[0] == pytest.approx(want_az, abs=1.5)
    assert first.delta[2] == pytest.approx(want_tilt, abs=1.0)
    assert first.confidence == pytest.approx(1 / (1 + math.exp(-1.0)))  # the mean logit
    pose = runner.batches["pose"][0]
    # Row 1 is the mirrored photo against the flipped render.
    photo, mirror = pose["desc_a"][:, 0, 0, 0]
    render, flipped = pose["desc_b"][:, 0, 0, 0]
    assert photo != mirror and render != flipped
    # The photo and its mirror come first, one at a time; then each render with its mirror.
    renders = runner.batches["correspondence"][2]["image"]
    assert [len(b["image"]) for b in runner.batches["correspondence"]] == [1, 1, 2, 2]
    mark = renders[:, 0].mean(1).argmin(1)  # the column of the render's dark mark
    assert mark[0] < 80 < mark[1] and abs(mark[0] + mark[1] - 159) <= 16  # then mirrored
    # Without the option: one pair per batch, the photo's answer alone.
    runner1 = PairedRunner(answers=((20.0, 4.0, 60.0),))
    plain = Aligner(runner1).align(
        r, SIDED, box=Box(0, 0, 100, 90), options=replace(opts, mirror_average=False)
    )  # type: ignore[arg-type]
    assert plain.trajectory[0].delta[0] == pytest.approx(20.0, abs=1.5)


@dataclass
class SidedCoarseRunner(OracleRunner):
    """The oracle whose CNN_G tells the photo from its mirror: the trunk features are −1
    where the image is darker on its left (the photo), +1 where darker on its right (its
    mirror), 0 for the renders (symmetric discs); CNN_G puts logits ``photo`` or
    ``mirror`` on sectors by them."""

    photo: dict[int, float] = field(default_factory=dict)
    mirror: dict[int, float] = field(default_factory=dict)

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = OracleRunner.run(self, name, feeds)
        if name == "correspondence":
            img = feeds["image"][0, 0]
            side = float(np.sign(np.round(img[:, 80:].mean() - img[:, :80].mean(), 1)))
            out["features"] = np.full((1, 112, 10, 10), -side, np.float32)
        if name == "coarse":
            side = float(feeds["features"][0, 0, 0, 0])
            assert side != 0, "CNN_G sees photos only"
            az = np.zeros((1, COARSE_AZIMUTH_BINS), np.float32)
            for i, h in (self.photo if side < 0 else self.mirror).items():
                az[0, i] = h
            out["azimuth"] = az
        return out


def test_mirror_coarse_averages_cnn_gs_sectors_with_the_mirrored_photos_turned_back() -> None:
    # The photo's CNN_G prefers sector 2 (−123.75°) a little over sector 9 (+33.75°); on
    # the mirrored photo it is sure of sector 6 (−33.75°), which is sector 9 turned back.
    r = FakeRenderer()
    runner = SidedCoarseRunner(r, TRUTH, photo={2: 3.0, 9: 2.5}, mirror={6: 6.0, 13: 1.0})
    aligner = Aligner(runner)  # type: ignore[arg-type]
    pf = aligner.photo_features(SIDED)
    plain = aligner.coarse(pf, 2)
    assert [v.azimuth for v, _ in plain] == pytest.approx([-123.75, 33.75])
    both = aligner.coarse(pf, 2, aligner.mirrored_features(pf))
    assert [v.azimuth for v, _ in both] == pytest.approx([33.75, -123.75])
    photo_p = np.exp(np.array([3.0 if i == 2 else 2.5 if i == 9 else 0.0 for i in range(16)]))
    mirror_p = np.exp(np.array([6.0 if i == 6 else 1.0 if i == 13 else 0.0 for i in range(16)]))
    want = (photo_p / photo_p.sum() + (mirror_p / mirror_p.sum())[::-1]) / 2
    assert [q for _, q in both] == pytest.approx([want[9], want[2]])
    # Through align: the start is the averaged top sector; without the option the photo's.
    opts = Classic(max_iterations=1, mirror_coarse=True)
    res = aligner.align(r, SIDED, options=opts)  # type: ignore[arg-type]
    assert res.coarse.azimuth == pytest.approx(33.75)
    off = aligner.align(r, SIDED, options=replace(opts, mirror_coarse=False))  # type: ignore[arg-type]
    assert off.coarse.azimuth == pytest.approx(-123.75)
    # A given start skips CNN_G, and the mirrored photo with it.
    runner.calls.clear()
    aligner.align(r, SIDED, options=replace(opts, start=Viewpoint(10, 15, 0)))  # type: ignore[arg-type]
    assert "coarse" not in runner.calls and runner.calls.count("correspondence") == 2


@dataclass
class ReflectionConfusedRunner(OracleRunner):
    """A pose head fooled by the front-to-back reflection θ → 180° − θ (it answers
    "aligned" at the reflected view, as on unseen side views) and a scorer that is not."""

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = super().run(name, feeds)
        if name != "pose":
            return out
        at = self.renderer.rendered[-1]
        reflected = float(wrap_angle(180.0 - self.truth.azimuth))
        if abs(float(wrap_angle(reflected - at.azimuth))) < 20:  # near the reflected view
            d = float(wrap_angle(reflected - at.azimuth))
            out["d_azimuth"] = logits(AZIMUTH_BINS.n, int(AZIMUTH_BINS.encode(d)))
        gap = float(wrap_angle(self.truth.azimuth - at.azimuth))
        out["aligned"] = np.array([[8.0 if abs(gap) < 15 else -8.0]], np.float32)
        return out


def test_reflect_refines_the_front_to_back_reflection_of_every_start() -> None:
    r = FakeRenderer()
    truth = Viewpoint(70.0, 12.0, 4.0)  # a side view; its reflection is 110°
    # CNN_G's guess is class 12 (101.25°), near the reflection: the loop walks to 110°.
    runner = ReflectionConfusedRunner(r, truth, coarse_order=(12,))
    aligner = Aligner(runner)  # type: ignore[arg-type]
    plain = aligner.align(r, PHOTO, options=Classic(max_iterations=6))  # type: ignore[arg-type]
    assert abs(plain.viewpoint.azimuth - 110.0) < 1.0
    res = aligner.align(r, PHOTO, options=Classic(max_iterations=6, reflect=True))  # type: ignore[arg-type]
    assert len(res.alternatives) == 2 and res.hypothesis == 1
    assert res.coarse.azimuth == pytest.approx(180.0 - 101.25)
    assert az_gap(res.viewpoint, truth) < 1.0
    # With flip too: the starts, their turns, then the reflections of both.
    steps: list[AlignStep] = []
    both = aligner.align(
        r,
        PHOTO,
        options=Classic(max_iterations=2, flip=True, reflect=True),
        on_step=steps.append,
    )  # type: ignore[arg-type]
    assert len(both.alternatives) == 4
    first = {s.hypothesis: s.rendered.azimuth for s in reversed(steps)}
    assert [first[h] for h in range(4)] == pytest.approx([101.25, -78.75, 78.75, -101.25])
