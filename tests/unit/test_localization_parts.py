"""Pure parts of the applications: the localization episode loop, the service localizer's
caching, the camera's moves, and the label-transfer voting and IoU arithmetic."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from ispa_client import Viewpoint
from ispa_client.angles import geodesic_error_deg, relative_delta, wrap_angle
from ispa_client.localization import (
    Answer,
    BoxTuple,
    Controller,
    ServiceLocalizer,
    fuse_estimates,
    move_camera,
    run_episode,
)
from ispa_lab.applications_eval import (
    CATEGORIES,
    PartsScore,
    build_parser,
    category_seed,
    instance_error_deg,
    iou_counts,
    strategy_label,
    tuning_candidates,
)
from ispa_pose.part_transfer import (
    DEFAULT_SETTINGS,
    TransferSettings,
    grabcut_silhouette,
    label_probabilities,
    region_median,
    region_vote,
)
from ispa_pose.preprocess import INPUT_SIZE


class FakeCamera:
    """Remembers where it is; its frames are blank."""

    def __init__(self) -> None:
        self.at: Viewpoint | None = None

    def frame(self, camera: Viewpoint) -> tuple[np.ndarray, BoxTuple]:
        self.at = camera
        return np.zeros((8, 8, 3), np.uint8), (0, 0, 8, 8)


def moved(v: Viewpoint, d_azimuth: float) -> Viewpoint:
    return Viewpoint(wrap_angle(v.azimuth + d_azimuth), v.elevation, v.tilt, v.distance)


class OracleLocalizer:
    """Knows the camera's true viewpoint, adds a fixed bias to its estimate."""

    def __init__(self, camera: FakeCamera, reference: Viewpoint, bias: float = 0.0) -> None:
        self.camera, self.reference, self.bias = camera, reference, bias

    def __call__(self, frame: np.ndarray, box: BoxTuple, predicted: Viewpoint | None) -> Answer:
        assert self.camera.at is not None
        est = moved(self.camera.at, self.bias)
        return Answer(relative_delta(est, self.reference, 1), est, self.reference)


def test_episode_with_an_exact_answer_moves_once_then_stays() -> None:
    cam = FakeCamera()
    ref = Viewpoint(-120.0, 30.0, 5.0, 3.0)
    start = Viewpoint(100.0, 5.0, -3.0, 3.0)
    ep = run_episode(cam, OracleLocalizer(cam, ref), start, ref, tau=1.0, max_steps=5)  # type: ignore[arg-type]
    assert [s.moved for s in ep.steps] == [True, False] and ep.converged
    assert ep.steps[0].camera == start
    assert ep.steps[0].error_deg == pytest.approx(geodesic_error_deg(start, ref))
    assert ep.error_deg == pytest.approx(0.0, abs=1e-4)


def test_episode_stops_after_max_steps_and_reports_the_final_error() -> None:
    cam = FakeCamera()
    ref = Viewpoint(10.0, 20.0, 0.0, 3.0)

    def stubborn(frame: np.ndarray, box: BoxTuple, predicted: Viewpoint | None) -> Answer:
        return Answer((10.0, 0.0, 0.0), Viewpoint(0, 0, 0), ref)  # always "10° more"

    ep = run_episode(
        cam, stubborn, Viewpoint(90.0, 20.0, 0.0, 3.0), ref, tau=1.0, max_steps=3,  # type: ignore[arg-type]
        controller="latest",
    )  # fmt: skip
    assert len(ep.steps) == 3 and not ep.converged and all(s.moved for s in ep.steps)
    assert ep.final.azimuth == pytest.approx(120.0)
    assert ep.error_deg == pytest.approx(geodesic_error_deg(ep.final, ref))
    assert ep.symmetric_error_deg == pytest.approx(ep.error_deg)
    # A constant bias in the frame's estimate is a constant offset at the end.
    loc = OracleLocalizer(cam, ref, bias=-5.0)
    ep = run_episode(cam, loc, Viewpoint(90.0, 20.0, 0.0, 3.0), ref, tau=1.0, max_steps=3)  # type: ignore[arg-type]
    assert len(ep.steps) == 2 and ep.final.azimuth == pytest.approx(15.0)


def test_episode_without_the_truth_is_scored_against_the_estimate() -> None:
    cam = FakeCamera()
    ref = Viewpoint(10.0, 20.0, 0.0, 3.0)
    ep = run_episode(cam, OracleLocalizer(cam, ref), Viewpoint(50, 20, 0, 3), None, tau=1.0)  # type: ignore[arg-type]
    assert ep.reference == ref and ep.error_deg == pytest.approx(0.0, abs=1e-4)


def test_per_axis_tau() -> None:
    cam = FakeCamera()
    ref = Viewpoint(10.0, 20.0, 0.0, 3.0)
    loc = OracleLocalizer(cam, ref, bias=-5.0)  # answers are always 5° off in azimuth
    ep = run_episode(cam, loc, ref, ref, tau=(6.0, 1.0, 1.0), max_steps=3)  # type: ignore[arg-type]
    assert len(ep.steps) == 1 and ep.converged and ep.final == ref


def test_survey_circles_the_object_and_outvotes_a_flipped_frame() -> None:
    cam = FakeCamera()
    ref = Viewpoint(-120.0, 30.0, 0.0, 3.0)
    start = Viewpoint(100.0, 5.0, 0.0, 3.0)
    oracle = OracleLocalizer(cam, ref)
    calls = []

    def flipped_first(frame: np.ndarray, box: BoxTuple, predicted: Viewpoint | None) -> Answer:
        calls.append(cam.at)
        if len(calls) == 1:  # a front/back confusion on the very first frame
            assert cam.at is not None
            est = moved(cam.at, 180.0)
            return Answer(relative_delta(est, ref, 1), est, ref)
        return oracle(frame, box, predicted)

    predictions: list[Viewpoint | None] = []

    def remember(frame: np.ndarray, box: BoxTuple, predicted: Viewpoint | None) -> Answer:
        predictions.append(predicted)
        return flipped_first(frame, box, predicted)

    ep = run_episode(cam, remember, start, ref, tau=1.0, max_steps=3, survey=4)  # type: ignore[arg-type]
    azimuths = [s.camera.azimuth for s in ep.steps[:4]]
    assert [s.surveying for s in ep.steps] == [True, True, True, False, False]
    # Survey frames are estimated from scratch; the first frame after it may warm-start.
    assert predictions[:4] == [None] * 4 and predictions[4] is not None
    assert azimuths == pytest.approx([100.0, -170.0, -80.0, 10.0])
    assert all(s.camera.elevation == 5.0 for s in ep.steps[:4])
    # Three of four survey frames agree on where the camera started: the flip is outvoted.
    assert len(ep.steps) == 5 and ep.converged and ep.error_deg == pytest.approx(0.0, abs=1e-4)
    # Without the survey the fused controller follows the flipped first answer.
    calls.clear()
    ep = run_episode(cam, flipped_first, start, ref, tau=1.0, max_steps=1)  # type: ignore[arg-type]
    assert ep.error_deg == pytest.approx(180.0, abs=1e-3)
    with pytest.raises(ValueError, match="survey"):
        run_episode(cam, oracle, start, ref, survey=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_steps"):
        run_episode(cam, oracle, start, ref, survey=4, max_steps=0)  # type: ignore[arg-type]


def test_category_seeds_and_strategy_labels() -> None:
    # A category's episodes are the same whether or not the others run beside it.
    assert [category_seed(11, c) for c in CATEGORIES] == [1100, 1101, 1102, 1103]
    assert strategy_label("fused", 0) == "fused"
    assert strategy_label("gated", 12) == "gated/survey12"
    a = build_parser().parse_args(["localize", "--survey", "0", "--survey", "12"])
    assert a.survey == [0, 12] and a.mirror == "none" and a.threads is None
    with pytest.raises(SystemExit):
        build_parser().parse_args(["localize", "--survey", "1"])


def test_move_camera_wraps_and_limits_elevation() -> None:
    v = move_camera(Viewpoint(170.0, 80.0, 175.0, 3.0), (20.0, 30.0, 10.0))
    assert v.azimuth == pytest.approx(-170.0) and v.elevation == 65.0
    assert v.tilt == pytest.approx(-175.0) and v.distance == 3.0


def test_fuse_estimates_takes_the_largest_agreeing_group() -> None:
    fused, inl = fuse_estimates([(170.0, 10, 0), (-175.0, 14, 2), (10.0, 30, 5), (178.0, 12, -2)])
    assert inl.tolist() == [True, True, False, True]
    assert fused[0] == pytest.approx(wrap(np.mean([170.0, 185.0, 178.0])))
    assert fused[1:] == (12.0, 0.0)
    # Two that disagree: the latest wins; with a 180° period, a flip is no disagreement.
    assert fuse_estimates([(0.0, 0, 0), (90.0, 0, 0)])[0][0] == 90.0
    assert fuse_estimates([(0.0, 0, 0), (179.0, 0, 0)], period=180.0)[1].all()


def wrap(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


def test_gated_controller_overrules_a_flipped_frame_only() -> None:
    ref = Viewpoint(0.0, 20.0, 0.0)

    def answer(est: Viewpoint) -> Answer:
        return Answer(relative_delta(est, ref, 1), est, ref)

    for mode in ("gated", "latest", "fused"):
        c = Controller(mode)
        # The camera has not moved; three frames say 40°, the fourth says -140° (a flip).
        for _ in range(3):
            m = c.move(answer(Viewpoint(40.0, 20.0, 0.0)), (0.0, 0.0, 0.0))
            assert m == pytest.approx((-40.0, 0.0, 0.0))
        m = c.move(answer(Viewpoint(-140.0, 20.0, 0.0)), (0.0, 0.0, 0.0))
        expected = (140.0, 0.0, 0.0) if mode == "latest" else (-40.0, 0.0, 0.0)
        assert m == pytest.approx(expected), mode
    # Odometry: after moving +30° the consensus predicts 70°; an agreeing frame is taken as is.
    c = Controller("gated")
    c.move(answer(Viewpoint(40.0, 20.0, 0.0)), (0.0, 0.0, 0.0))
    c.move(answer(Viewpoint(40.0, 20.0, 0.0)), (0.0, 0.0, 0.0))
    assert c.move(answer(Viewpoint(75.0, 20.0, 0.0)), (30.0, 0.0, 0.0)) == pytest.approx(
        (-75.0, 0.0, 0.0)
    )
    with pytest.raises(ValueError):
        Controller("nope")


def _client_vp(az: float, el: float, tilt: float) -> SimpleNamespace:
    return SimpleNamespace(azimuth=az, elevation=el, tilt=tilt, distance=2.2)


class FakeSession:
    """Records what a ServiceLocalizer asks."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, object]] = []

    def relative_viewpoint(self, frame, reference, *, frame_box, reference_box):  # type: ignore[no-untyped-def]
        self.calls.append(("relative", reference_box))
        return SimpleNamespace(
            delta=SimpleNamespace(azimuth=-50.0, elevation=5.0, tilt=1.0),
            frame=_client_vp(60.0, 15.0, -1.0),
            reference=_client_vp(10.0, 20.0, 0.0),
        )

    def align(self, image, box, *, start):  # type: ignore[no-untyped-def]
        self.calls.append(("align", start))
        return SimpleNamespace(viewpoint=_client_vp(12.0, 19.0, 0.5))


def test_service_localizer_caches_the_reference_and_warm_starts() -> None:
    s = FakeSession()
    loc = ServiceLocalizer(s, b"png", (1, 2, 3, 4), symmetry=1, warm_start=True)  # type: ignore[arg-type]
    a = loc(np.zeros((4, 4, 3), np.uint8), (0, 0, 4, 4), None)
    assert a.move == (-50.0, 5.0, 1.0) and a.reference == Viewpoint(10.0, 20.0, 0.0, 2.2)
    b = loc(np.zeros((4, 4, 3), np.uint8), (0, 0, 4, 4), Viewpoint(10.0, 20.0, 0.0))
    assert [c[0] for c in s.calls] == ["relative", "align"] and loc.calls == 2
    start = s.calls[1][1]
    assert (start.azimuth, start.elevation, start.tilt) == (10.0, 20.0, 0.0)  # type: ignore[attr-defined]
    assert b.move == pytest.approx((-2.0, 1.0, -0.5)) and b.reference == a.reference

    stateless = ServiceLocalizer(FakeSession(), b"png", None, 1, cache_reference=False)  # type: ignore[arg-type]
    for _ in range(2):
        stateless(np.zeros((4, 4, 3), np.uint8), (0, 0, 4, 4), Viewpoint(0, 0, 0))
    assert [c[0] for c in stateless.session.calls] == ["relative", "relative"]  # type: ignore[attr-defined]


# --- part transfer arithmetic ----------------------------------------------------------


def test_iou_counts_and_scores() -> None:
    truth = np.array([[0, 1, 1], [2, 2, 0]], np.uint8)
    pred = np.array([[0, 1, 2], [2, 2, 2]], np.uint8)
    c = iou_counts(pred, truth, 3)
    assert c[0].tolist() == [1, 1, 2] and c[1].tolist() == [2, 2, 4]
    score = PartsScore.empty(3)
    score.add(pred, truth)
    rep = score.report(["a", "b"])
    assert rep["iou"] == {"a": 0.5, "b": 0.5} and rep["miou"] == 0.5
    assert rep["background_iou"] == 0.5 and rep["per_image_miou"] == 0.5


def test_region_vote_takes_the_part_with_most_mass() -> None:
    probs = np.zeros((2, 2, 3), np.float32)
    probs[..., 1] = [[0.9, 0.2], [0.2, 0.2]]
    probs[..., 2] = [[0.1, 0.8], [0.8, 0.8]]
    seg = np.array([[0, 0], [0, -1]])
    out = region_vote(probs, seg)
    # Region 0 holds 1.3 of part 1 and 1.7 of part 2: part 2; -1 stays background.
    assert out.tolist() == [[2, 2], [2, 0]]
    # The paper's median of per-pixel labels for comparison.
    assert region_median(np.array([[1, 2], [3, 0]], np.uint8), np.zeros((2, 2), int)).max() == 2


def test_label_probabilities_without_descriptors_follow_the_nearest_render_label() -> None:
    parts = np.zeros((INPUT_SIZE, INPUT_SIZE), np.uint8)
    parts[40:120, 40:80] = 1
    parts[40:120, 80:120] = 2
    desc = np.ones((4, 10, 10), np.float32)
    s = TransferSettings(window_px=6.0, temperature=float("inf"))
    p = label_probabilities(desc, desc, parts, 3, s)
    assert p.shape == (INPUT_SIZE, INPUT_SIZE, 3)
    assert np.allclose(p.sum(-1), 1.0, atol=1e-4) and np.allclose(p[..., 0], 0.0)
    assert p[80, 20, 1] > 0.99 and p[80, 150, 2] > 0.99  # far left / right of the render
    empty = label_probabilities(desc, desc, np.zeros_like(parts), 3, s)
    assert not empty.any()


def test_tuning_candidates_start_with_the_defaults_and_are_unique() -> None:
    c = tuning_candidates({"window_px": (4.0, DEFAULT_SETTINGS.window_px), "vote": ("median",)})
    assert c[0] == DEFAULT_SETTINGS and len(c) == len(set(c)) == 3


def test_grabcut_silhouette_is_deterministic_and_stays_in_the_box() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (INPUT_SIZE, INPUT_SIZE, 3), dtype=np.uint8)
    img[40:120, 50:110] = (200, 30, 30)
    prior = np.zeros((INPUT_SIZE, INPUT_SIZE), bool)
    prior[45:115, 55:105] = True
    box = np.zeros_like(prior)
    box[30:130, 40:120] = True
    a, b = grabcut_silhouette(img, prior, box), grabcut_silhouette(img, prior, box)
    assert (a == b).all() and a[45:115, 55:105].mean() > 0.9 and not a[~box].any()
    # Nothing to seed: the prior comes back as it is.
    empty = np.zeros_like(prior)
    assert not grabcut_silhouette(img, empty).any()


def test_instance_error_forgives_either_instances_turns() -> None:
    from ispa_pose.geometry import Viewpoint as V

    ref = V(30.0, 15.0, 0.0)
    assert instance_error_deg(V(210.0, 15.0, 0.0), ref, (1, 1)) == pytest.approx(180.0)
    assert instance_error_deg(V(210.0, 15.0, 0.0), ref, (2, 1)) == pytest.approx(0.0, abs=1e-6)
    assert instance_error_deg(V(120.0, 15.0, 0.0), ref, (1, 2)) == pytest.approx(90.0)
    assert instance_error_deg(V(120.0, 15.0, 0.0), ref, (4, 1)) == pytest.approx(0.0, abs=1e-6)
    assert instance_error_deg(V(35.0, 15.0, 0.0), ref, (2, 2)) == pytest.approx(5.0, abs=1e-6)
