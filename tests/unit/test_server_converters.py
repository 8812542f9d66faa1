"""Proto ⇄ domain converters, settings, CLI flags and small pure helpers of the server."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from ispa.pose.v1 import pose_pb2
from ispa_pose.aligner import AlignResult, AlignStep, StepTimings, Timings
from ispa_pose.geometry import DEFAULT_DISTANCE, Viewpoint, relative_delta
from ispa_pose.loop_settings import LoopSettings
from ispa_server import converters as conv
from ispa_server.calls import request_id_from, token_matches
from ispa_server.core import Alignment, PoseCore
from ispa_server.errors import InvalidImage, InvalidRequest
from ispa_server.main import parse_args
from ispa_server.sessions import SessionOptions, default_options
from ispa_server.settings import ServerSettings

DEFAULTS = SessionOptions(192, (1.0, 1.0, 1.0), 5, 1, False, 0.0, 180.0, False)
NAN = float("nan")


def test_unset_tolerance_means_session_default_and_zeros_are_kept() -> None:
    assert conv.optional_tolerance(pose_pb2.AlignRequest()) is None
    req = pose_pb2.AlignRequest(tau=pose_pb2.Tolerance())
    assert conv.optional_tolerance(req) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("tau", [(NAN, 1, 1), (1, -0.1, 1), (1, 1, math.inf)])
def test_bad_tolerance(tau: tuple[float, float, float]) -> None:
    req = pose_pb2.AlignRequest(
        tau=pose_pb2.Tolerance(azimuth=tau[0], elevation=tau[1], tilt=tau[2])
    )
    with pytest.raises(InvalidRequest):
        conv.optional_tolerance(req)


@pytest.mark.parametrize(("n", "ok"), [(0, False), (1, True), (50, True), (51, False)])
def test_iteration_range(n: int, ok: bool) -> None:
    req = pose_pb2.AlignRequest(max_iterations=n)
    if ok:
        assert conv.optional_iterations(req) == n
    else:
        with pytest.raises(InvalidRequest):
            conv.optional_iterations(req)
    assert conv.optional_iterations(pose_pb2.AlignRequest()) is None


def test_start_viewpoint_is_wrapped_and_defaults_distance() -> None:
    v = conv.viewpoint_in(pose_pb2.Viewpoint(azimuth=190, elevation=10, tilt=-190))
    assert v == Viewpoint(-170.0, 10.0, 170.0, DEFAULT_DISTANCE)


@pytest.mark.parametrize(
    "vp",
    [
        pose_pb2.Viewpoint(elevation=91),
        pose_pb2.Viewpoint(azimuth=NAN),
        pose_pb2.Viewpoint(distance=-1),
    ],
)
def test_bad_start_viewpoint(vp: pose_pb2.Viewpoint) -> None:
    with pytest.raises(InvalidRequest):
        conv.viewpoint_in(vp)


def test_box_and_missing_image() -> None:
    assert conv.box(pose_pb2.AlignRequest(), "box") is None
    req = pose_pb2.AlignRequest(box=pose_pb2.Box(x0=1, y0=2, x1=3, y1=4))
    assert conv.box(req, "box") is not None
    with pytest.raises(InvalidRequest):
        conv.box(pose_pb2.AlignRequest(box=pose_pb2.Box(x0=NAN, x1=1, y1=1)), "box")
    with pytest.raises(InvalidImage):
        conv.image(pose_pb2.Image(), 1000)


def test_session_options_resolution() -> None:
    assert conv.session_options(pose_pb2.SessionOptions(), DEFAULTS) == DEFAULTS
    msg = pose_pb2.SessionOptions(image_size=128, max_iterations=3, coarse_hypotheses=2)
    msg.tau.CopyFrom(pose_pb2.Tolerance())
    o = conv.session_options(msg, DEFAULTS)
    assert o == SessionOptions(128, (0.0, 0.0, 0.0), 3, 2, False, 0.0, 180.0, False)
    out = conv.options_msg(o)
    assert out.HasField("image_size") and out.HasField("tau") and out.max_iterations == 3
    assert out.HasField("max_jump_deg") and out.max_jump_deg == 180.0
    o = conv.session_options(pose_pb2.SessionOptions(max_jump_deg=30.0), DEFAULTS)
    assert o.max_jump_deg == 30.0 and conv.options_msg(o).max_jump_deg == 30.0
    assert out.HasField("mirror_average") and not out.mirror_average
    o = conv.session_options(pose_pb2.SessionOptions(mirror_average=True), DEFAULTS)
    assert o.mirror_average and conv.options_msg(o).mirror_average
    on = dataclasses.replace(DEFAULTS, mirror_average=True)  # a server that defaults to on
    assert conv.session_options(pose_pb2.SessionOptions(), on).mirror_average
    assert not conv.session_options(
        pose_pb2.SessionOptions(mirror_average=False), on
    ).mirror_average
    for bad in (
        pose_pb2.SessionOptions(image_size=64),
        pose_pb2.SessionOptions(image_size=385),
        pose_pb2.SessionOptions(max_iterations=0),
        pose_pb2.SessionOptions(coarse_hypotheses=0),
        pose_pb2.SessionOptions(coarse_hypotheses=17),
        pose_pb2.SessionOptions(max_jump_deg=0.0),
        pose_pb2.SessionOptions(max_jump_deg=181.0),
    ):
        with pytest.raises(InvalidRequest):
            conv.session_options(bad, DEFAULTS)


def _result() -> AlignResult:
    vp0, vp1 = Viewpoint(10, 5, 0), Viewpoint(12, 6, 1)
    step = AlignStep(0, 0, vp0, (2.0, 1.0, 1.0), vp1, 0.7, StepTimings(3.0, 2.0, 1.0))
    return AlignResult(vp1, vp0, (step,), False, 1, 0.7, 0, Timings(1, 2, 3, 4, 5, 6))


def test_align_response() -> None:
    msg = conv.align_response(Alignment(_result(), "chair-chair"))
    assert msg.template_id == "chair-chair" and msg.iterations == 1
    assert msg.viewpoint.azimuth == 12 and msg.viewpoint.distance == DEFAULT_DISTANCE
    assert msg.trajectory[0].delta.azimuth == 2 and msg.trajectory[0].updated.tilt == 1
    t = msg.trajectory[0].timings
    assert (t.render_ms, t.inference_ms, t.total_ms) == (3.0, 3.0, 6.0)
    assert msg.silhouette_png == b"" and msg.timings.total_ms == 6
    assert msg.hypotheses == []  # a result without alternatives lists none


def test_align_response_lists_every_hypothesis_in_index_order() -> None:
    others = ((Viewpoint(-170, 8, 0), 0.4), (Viewpoint(12, 6, 1), 0.7), (Viewpoint(95, 9, 2), 0.2))
    r = dataclasses.replace(_result(), hypothesis=1, alternatives=others)
    msg = conv.align_response(Alignment(r, "chair-chair"))
    got = [(h.index, h.viewpoint.azimuth, h.viewpoint.tilt, h.score) for h in msg.hypotheses]
    assert got == [(0, -170, 0, 0.4), (1, 12, 1, 0.7), (2, 95, 2, 0.2)]
    assert msg.hypothesis == 1 and msg.hypotheses[msg.hypothesis].score == msg.score


@pytest.mark.parametrize(
    ("frame", "ref", "sym", "expected_az"),
    [
        (170.0, -170.0, 1, 20.0),
        (-170.0, 170.0, 1, -20.0),
        (0.0, 180.0, 1, 180.0),
        (0.0, 170.0, 2, -10.0),  # 180° symmetry: 170 ≡ -10
        (0.0, 90.0, 2, 90.0),
        (0.0, 100.0, 4, 10.0),
        (0.0, 123.0, 0, 0.0),  # continuous symmetry: azimuth is meaningless
    ],
)
def test_relative_delta(frame: float, ref: float, sym: int, expected_az: float) -> None:
    d = relative_delta(Viewpoint(frame, 10, 5), Viewpoint(ref, 20, -175), sym)
    assert d[0] == pytest.approx(expected_az)
    assert d[1] == pytest.approx(10.0) and d[2] == pytest.approx(180.0)


def test_settings_env_prefix_and_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ISPA_MAX_SESSIONS", "7")
    monkeypatch.setenv("ISPA_BATCHING", "false")
    s = ServerSettings()
    assert s.max_sessions == 7 and s.batching is False
    assert ServerSettings(max_sessions=3).max_sessions == 3  # the CLI passes flags this way
    with pytest.raises(ValueError):
        ServerSettings(tls_cert=Path("cert.pem"))
    with pytest.raises(ValueError):
        ServerSettings(default_image_size=50)
    monkeypatch.delenv("ISPA_DEFAULT_IMAGE_SIZE", raising=False)
    # Unset, the template render size follows the networks' input: 1.2x, as trained.
    measured = LoopSettings(max_iterations=3, tau_deg=(5.0,) * 3, hypotheses=2, max_jump_deg=30.0)
    assert default_options(ServerSettings(), measured).image_size == 192
    assert default_options(ServerSettings(), measured, input_size=224).image_size == 272
    assert default_options(ServerSettings(default_image_size=160), measured, 224).image_size == 160
    # Unset, every loop default is the model set's; each ISPA_DEFAULT_* overrides one field.
    for var in ("MAX_ITERATIONS", "TAU_DEG", "COARSE_HYPOTHESES", "MAX_JUMP_DEG", "MIRROR_AVERAGE"):
        monkeypatch.delenv(f"ISPA_DEFAULT_{var}", raising=False)
    assert default_options(ServerSettings(), measured).loop == measured
    monkeypatch.setenv("ISPA_DEFAULT_MAX_JUMP_DEG", "180")
    monkeypatch.setenv("ISPA_DEFAULT_TAU_DEG", "0.5")
    got = default_options(ServerSettings(), measured)
    assert (got.max_jump_deg, got.tau, got.max_iterations) == (180.0, (0.5,) * 3, 3)
    for bad in (0.0, 181.0):
        with pytest.raises(ValueError):
            ServerSettings(default_max_jump_deg=bad)
    monkeypatch.setenv("ISPA_DEFAULT_MIRROR_AVERAGE", "true")
    assert default_options(ServerSettings(), measured).mirror_average is True
    monkeypatch.setenv("ISPA_DEFAULT_COARSE_HYPOTHESES", "17")
    with pytest.raises(ValueError):
        ServerSettings()


def test_a_sessions_max_jump_reaches_its_alignments() -> None:
    core = PoseCore(None, None, None, DEFAULTS, None)  # type: ignore[arg-type]
    jump = dataclasses.replace(DEFAULTS, max_jump_deg=45.0)
    assert core._options(jump, None, None).max_jump_deg == 45.0
    assert core._options(DEFAULTS, None, None).max_jump_deg == DEFAULTS.max_jump_deg
    mirror = dataclasses.replace(DEFAULTS, mirror_average=True)
    assert core._options(mirror, None, None).mirror_average is True
    assert core._options(DEFAULTS, None, None).mirror_average is False


def test_every_setting_has_a_docstring() -> None:
    for name, field in ServerSettings.model_fields.items():
        assert field.description, f"setting {name} has no docstring"


def test_every_setting_is_in_the_docs() -> None:
    docs = (Path(__file__).resolve().parents[2] / "docs" / "server.md").read_text()
    for name in ServerSettings.model_fields:
        assert f"`ISPA_{name.upper()}`" in docs, name


def test_cli_flags_only_override_what_is_given() -> None:
    assert parse_args([]) == {}
    args = parse_args(["--port", "0", "--no-batching", "--max-delay-ms", "1.5", "--no-metrics"])
    assert args == {"port": 0, "batching": False, "max_delay_ms": 1.5, "metrics_port": None}
    s = ServerSettings(**args)
    assert s.port == 0 and not s.batching and s.metrics_port is None


def test_token_and_request_ids() -> None:
    assert token_matches("Bearer s3cret", "s3cret")
    assert token_matches("bearer s3cret", "s3cret")
    assert not token_matches("Bearer wrong", "s3cret")
    assert not token_matches("s3cret", "s3cret")
    assert not token_matches(None, "s3cret")
    assert request_id_from([("x-request-id", "abc-123")]) == "abc-123"
    generated = request_id_from([("x-request-id", "bad id\nwith newline")])
    assert generated != "bad id\nwith newline" and len(generated) == 16
