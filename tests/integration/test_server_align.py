"""Align, AlignStream, relative viewpoints and sessions against a real server."""

from __future__ import annotations

import io
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pytest
from conftest import HeldOutPhoto, RunningServer, manifest_trained, png
from PIL import Image

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client import PoseClient, Viewpoint
from ispa_client.errors import InvalidArgument
from ispa_pose.aligner import RENDER_ELEVATION_RANGE
from ispa_pose.geometry import Viewpoint as ServerViewpoint
from ispa_pose.geometry import symmetric_error_deg, wrap_angle
from ispa_pose.model_set import ModelSet
from ispa_pose.templates import TemplateRegistry
from ispa_server.calls import SESSION_HEADER


def create(stub: pose_pb2_grpc.PoseServiceStub, category: str = "chair", **options) -> str:
    opts = pose_pb2.SessionOptions(**options)
    return stub.CreateSession(
        pose_pb2.CreateSessionRequest(category=category, options=opts), timeout=30
    ).session_id


def align_request(session_id: str, photo: HeldOutPhoto, **kw) -> pose_pb2.AlignRequest:
    x0, y0, x1, y1 = photo.box
    return pose_pb2.AlignRequest(
        session_id=session_id,
        image=pose_pb2.Image(encoded=png(photo.rgb)),
        box=pose_pb2.Box(x0=x0, y0=y0, x1=x1, y1=y1),
        **kw,
    )


def without_timings(msg: pose_pb2.AlignResponse) -> pose_pb2.AlignResponse:
    """A copy with the wall-clock fields cleared (they differ between any two runs)."""
    out = pose_pb2.AlignResponse()
    out.CopyFrom(msg)
    out.ClearField("timings")
    for step in out.trajectory:
        step.ClearField("timings")
    return out


def test_list_templates(server: RunningServer) -> None:
    registry = TemplateRegistry.load(server.app.settings.templates_dir)
    with PoseClient(server.target) as client:
        templates = client.templates()
        chairs = client.templates("chair")
    assert [t.id for t in templates] == sorted(
        (t.id for t in registry.templates), key=lambda i: (registry.get(i).category, i)
    )
    assert {t.category for t in chairs} == {"chair"}
    assert sum(t.is_default for t in templates) == len(registry.categories)
    chair = registry.for_category("chair")
    assert chairs[0].part_names == chair.part_names and chairs[0].licence == chair.licence


def test_create_session_reports_resolved_options(server: RunningServer) -> None:
    with PoseClient(server.target) as client:
        with client.session("sofa", max_iterations=3) as s:
            assert s.category == "sofa" and s.template_id.startswith("sofa")
            assert s.options.max_iterations == 3
            assert server.app.settings.default_image_size is None  # from the models:
            assert s.options.image_size == 192  # what the shipped 160² networks trained on
            # Unset options are the model set's measured loop settings.
            served = ModelSet.load(server.app.settings.models_dir, verify=False).loop
            assert s.options.tau == served.tau_deg
            assert s.options.coarse_hypotheses == served.hypotheses
            assert s.options.max_jump_deg == served.max_jump_deg
            assert s.session_id.startswith("v1.")


def test_align_heldout_instance_within_30_degrees(
    server: RunningServer, heldout_chair: HeldOutPhoto
) -> None:
    """The accuracy check; with an untrained model set it is reported as xfail."""
    with PoseClient(server.target, timeout=60) as client:
        with client.session("chair", coarse_hypotheses=3, max_iterations=5) as s:
            symmetry = next(t.symmetry_order for t in client.templates("chair") if t.is_default)
            result = s.align(heldout_chair.rgb, box=heldout_chair.box)
    truth = ServerViewpoint(heldout_chair.azimuth, heldout_chair.elevation, heldout_chair.tilt)
    v = result.viewpoint
    err = symmetric_error_deg(ServerViewpoint(v.azimuth, v.elevation, v.tilt), truth, symmetry)
    print(f"held-out {heldout_chair.instance}: error {err:.1f} deg, estimate {v}")
    assert result.iterations >= 1 and len(result.trajectory) == result.iterations
    assert result.template_id.startswith("chair")
    if err >= 30.0 and not manifest_trained():
        pytest.xfail(f"models/ is untrained: geodesic error {err:.1f} deg")
    assert err < 30.0


def test_consensus_guard_session_option_reaches_the_loop(
    server: RunningServer, heldout_chair: HeldOutPhoto
) -> None:
    """A session's consensus_guard_deg is in effect (the server's default: off) and its
    Align answers what the loop with AlignOptions.guard_deg answers: at 180° the guard
    fires whenever the loop ends more than 180° from the direct estimate, i.e. never; at a
    tiny angle it fires only where CNN_G, the direct classifier and the loop all differ."""
    with PoseClient(server.target, timeout=60) as client:
        with client.session("chair") as plain:
            assert plain.options.consensus_guard_deg == 0.0
            base = plain.align(heldout_chair.rgb, box=heldout_chair.box)
        assert base.guarded is False
        with client.session("chair", consensus_guard_deg=180.0) as s:
            assert s.options.consensus_guard_deg == 180.0
            r = s.align(heldout_chair.rgb, box=heldout_chair.box)
        assert r.guarded is False and r.viewpoint == base.viewpoint
        with client.session("chair", consensus_guard_deg=0.5) as s:
            r = s.align(heldout_chair.rgb, box=heldout_chair.box)
        last = r.trajectory[-1].updated
        assert r.guarded == (r.viewpoint != last)
        with pytest.raises(InvalidArgument, match="consensus_guard_deg"):
            client.session("chair", consensus_guard_deg=181.0)


def test_max_jump_session_option_bounds_every_later_step(
    server: RunningServer, heldout_chair: HeldOutPhoto
) -> None:
    """A session's max_jump_deg is in effect (unset: the model set's): after each
    hypothesis' first step no step in the trajectory turns the azimuth farther than it,
    and with it off (180) the same photo's trajectory has such a step (else the test says
    so)."""

    def turns(r: Any) -> list[float]:
        out, prev = [], {}
        for st in r.trajectory:
            if st.hypothesis in prev:
                out.append(abs(wrap_angle(st.updated.azimuth - prev[st.hypothesis])))
            prev[st.hypothesis] = st.updated.azimuth
        return out

    with PoseClient(server.target, timeout=60) as client:
        with client.session("chair") as plain:
            served = ModelSet.load(server.app.settings.models_dir, verify=False).loop
            assert plain.options.max_jump_deg == served.max_jump_deg
        with client.session("chair", max_iterations=8, tau=0.0, max_jump_deg=180.0) as off:
            assert off.options.max_jump_deg == 180.0
            base = off.align(heldout_chair.rgb, box=heldout_chair.box)
        free = turns(base)
        assert free and max(free) > 0.5, f"no later step turns > 0.5 deg: {free}"
        with client.session("chair", max_iterations=8, tau=0.0, max_jump_deg=0.5) as s:
            assert s.options.max_jump_deg == 0.5
            r = s.align(heldout_chair.rgb, box=heldout_chair.box)
        assert all(t <= 0.5 + 1e-3 for t in turns(r))
        assert len(r.trajectory) < len(base.trajectory)
        with pytest.raises(InvalidArgument, match="max_jump_deg"):
            client.session("chair", max_jump_deg=0.0)


def test_mirror_average_session_option_reaches_the_loop(
    server: RunningServer, heldout_chair: HeldOutPhoto
) -> None:
    """A session's mirror_average is in effect (the server's default: off): its Align
    answers, step for step, what the in-process loop answers with
    AlignOptions.mirror_average on the same photo, and differs from a plain session's."""
    from conftest import MODELS, TEMPLATES

    from ispa_pose.aligner import AlignOptions
    from ispa_pose.model_set import ModelSet
    from ispa_pose.preprocess import Box

    with PoseClient(server.target, timeout=60) as client:
        with client.session("chair") as plain:
            assert plain.options.mirror_average is False
            base = plain.align(heldout_chair.rgb, box=heldout_chair.box)
        with client.session("chair", mirror_average=True) as s:
            o = s.options
            assert o.mirror_average is True
            got = s.align(heldout_chair.rgb, box=heldout_chair.box)
    models = ModelSet.load(MODELS, threads=1)
    template = TemplateRegistry.load(TEMPLATES).for_category("chair")
    opts = AlignOptions(
        tau=o.tau, max_iterations=o.max_iterations, hypotheses=o.coarse_hypotheses,
        guard_deg=o.consensus_guard_deg, max_jump_deg=o.max_jump_deg, mirror_average=True,
    )  # fmt: skip
    with models.template_renderer(template, o.image_size) as renderer:
        want = models.aligner().align(renderer, heldout_chair.rgb, Box(*heldout_chair.box), opts)
    assert got.iterations == len(want.trajectory)
    for a, b in zip(got.trajectory, want.trajectory, strict=True):
        assert abs(wrap_angle(a.updated.azimuth - b.updated.azimuth)) < 0.05
        assert abs(a.updated.elevation - b.updated.elevation) < 0.05
    first = (got.trajectory[0].delta, base.trajectory[0].delta)
    assert first[0] != first[1]  # the mirrored pair changed CNN_R's answer


def test_flip_hypotheses_session_refines_each_start_and_its_turn(
    server: RunningServer, heldout_chair: HeldOutPhoto
) -> None:
    with PoseClient(server.target, timeout=60) as client:
        with client.session(
            "chair", coarse_hypotheses=2, flip_hypotheses=True, max_iterations=3
        ) as s:
            assert s.options.flip_hypotheses is True and s.options.coarse_hypotheses == 2
            steps = list(s.align_stream(heldout_chair.rgb, box=heldout_chair.box))
            r = s.align(heldout_chair.rgb, box=heldout_chair.box)
        with client.session("chair") as plain:
            assert plain.options.flip_hypotheses is False  # the server's default
    assert {st.hypothesis for st in steps} == {0, 1, 2, 3}
    starts = {st.hypothesis: st.rendered.azimuth for st in steps if st.index == 0}
    for h in (0, 1):  # hypotheses 2 and 3 are 0 and 1 turned by 180°
        gap = (starts[h + 2] - starts[h]) % 360.0
        assert gap == pytest.approx(180.0, abs=1e-6)
    # The response lists how all four ended; the answer is the best scored of them, and
    # each hypothesis ends where its own steps in the stream ended.
    assert [h.index for h in r.hypotheses] == [0, 1, 2, 3]
    best = max(r.hypotheses, key=lambda h: h.score)
    assert r.hypothesis == best.index and r.score == pytest.approx(best.score)
    assert r.viewpoint.azimuth == pytest.approx(best.viewpoint.azimuth, abs=1e-6)
    last = {st.hypothesis: st.updated for st in steps}
    for h in r.hypotheses:
        assert h.viewpoint.azimuth == pytest.approx(last[h.index].azimuth, abs=1e-6)
    alt = r.runner_up(apart_deg=0.0)  # every other hypothesis counts
    assert alt is not None and alt.index != r.hypothesis and alt.score <= r.score


def test_stream_yields_every_iteration_then_the_unary_result(
    stub: pose_pb2_grpc.PoseServiceStub, heldout_chair: HeldOutPhoto
) -> None:
    sid = create(stub, coarse_hypotheses=1)  # one hypothesis: its steps are the trajectory
    md = ((SESSION_HEADER, sid),)
    tau = pose_pb2.Tolerance()  # zeros: never converged, every iteration runs
    req = align_request(sid, heldout_chair, tau=tau, max_iterations=4)
    unary = stub.Align(req, metadata=md, timeout=60)
    messages = list(stub.AlignStream(req, metadata=md, timeout=60))
    steps = [m.step for m in messages[:-1]]
    assert all(m.WhichOneof("event") == "step" for m in messages[:-1])
    assert messages[-1].WhichOneof("event") == "result"
    result = messages[-1].result
    assert [s.index for s in steps] == [0, 1, 2, 3]
    assert result.iterations == 4 and not result.converged
    for a, b in zip(steps, result.trajectory, strict=True):
        assert without_timings(pose_pb2.AlignResponse(trajectory=[a])) == without_timings(
            pose_pb2.AlignResponse(trajectory=[b])
        )
    for prev, nxt in zip(steps, steps[1:], strict=False):
        # The next render is at the updated estimate, untilted, elevation clipped.
        assert nxt.rendered.azimuth == pytest.approx(prev.updated.azimuth)
        lo, hi = RENDER_ELEVATION_RANGE
        assert nxt.rendered.elevation == pytest.approx(min(max(prev.updated.elevation, lo), hi))
        assert nxt.rendered.tilt == 0.0
    for st in steps:  # updated = wrap(rendered + delta), tilt included
        assert st.updated.tilt == pytest.approx(wrap_angle(st.rendered.tilt + st.delta.tilt))
    assert without_timings(result) == without_timings(unary)
    assert unary.timings.total_ms > 0 and unary.timings.render_ms > 0
    stub.CloseSession(pose_pb2.CloseSessionRequest(session_id=sid), metadata=md, timeout=10)


def test_start_viewpoint_skips_the_coarse_classifier(
    stub: pose_pb2_grpc.PoseServiceStub, heldout_chair: HeldOutPhoto
) -> None:
    sid = create(stub)
    start = pose_pb2.Viewpoint(azimuth=200.0, elevation=10.0)  # wrapped to -160
    resp = stub.Align(
        align_request(sid, heldout_chair, start=start, max_iterations=1, return_silhouette=True),
        metadata=((SESSION_HEADER, sid),),
        timeout=60,
    )
    assert resp.coarse.azimuth == pytest.approx(-160.0) and resp.coarse.distance > 0
    assert resp.trajectory[0].rendered.azimuth == pytest.approx(-160.0)
    assert resp.timings.coarse_ms == 0.0
    with Image.open(io.BytesIO(resp.silhouette_png)) as mask:
        assert mask.mode == "L" and mask.size == (256, 256)


def test_raw_image_and_header_only_session(
    stub: pose_pb2_grpc.PoseServiceStub, heldout_chair: HeldOutPhoto
) -> None:
    sid = create(stub, max_iterations=1)
    h, w, _ = heldout_chair.rgb.shape
    raw = pose_pb2.RawImage(rgb=heldout_chair.rgb.tobytes(), width=w, height=h)
    resp = stub.Align(
        pose_pb2.AlignRequest(image=pose_pb2.Image(raw=raw)),  # session only in the header
        metadata=((SESSION_HEADER, sid),),
        timeout=60,
    )
    assert resp.iterations == 1


def test_relative_viewpoint(server: RunningServer) -> None:
    from conftest import render_heldout

    frame = render_heldout("chair", 20.0, 10.0, 0.0, seed=5)
    reference = render_heldout("chair", 60.0, 20.0, 0.0, seed=6)
    with PoseClient(server.target, timeout=60) as client:
        by_category = client.relative_viewpoint(
            frame.rgb,
            reference.rgb,
            category="chair",
            frame_box=frame.box,
            reference_box=reference.box,
            max_iterations=2,
        )
        with client.session("chair", max_iterations=2) as s:
            in_session = s.relative_viewpoint(
                frame.rgb, reference.rgb, frame_box=frame.box, reference_box=reference.box
            )
            same = s.relative_viewpoint(frame.rgb, frame.rgb, tau=1.0)
    for r in (by_category, in_session):
        d_az = (r.reference.azimuth - r.frame.azimuth + 180.0) % 360.0 - 180.0
        assert r.delta.azimuth == pytest.approx(d_az, abs=1e-6)
        assert r.delta.elevation == pytest.approx(r.reference.elevation - r.frame.elevation)
        assert -180.0 < r.delta.tilt <= 180.0
        assert r.timings.total_ms > 0
    # Same session, same image twice: identical estimates, so aligned under any tau > 0.
    assert same.delta.azimuth == 0 and same.aligned
    assert by_category.frame == in_session.frame  # same template, same defaults


def test_sixteen_concurrent_clients_on_sixteen_sessions(
    server: RunningServer, heldout_chair: HeldOutPhoto
) -> None:
    nets = ("correspondence", "coarse", "disparity", "pose")

    def counts() -> tuple[float, float]:
        runs = sum(server.sample("ispa_inference_batch_size_count", network=n) for n in nets)
        rows = sum(server.sample("ispa_inference_batch_size_sum", network=n) for n in nets)
        return runs, rows

    runs_before, rows_before = counts()
    barrier = threading.Barrier(16)

    def one(i: int) -> tuple[int, float]:
        with PoseClient(server.target, timeout=120) as client:
            with client.session("chair", max_iterations=2, tau=0.0, coarse_hypotheses=1) as s:
                barrier.wait(60)  # every session exists; now align all at once
                t0 = time.perf_counter()
                r = s.align(heldout_chair.rgb, box=heldout_chair.box)
                return r.iterations, time.perf_counter() - t0

    t0 = time.perf_counter()
    with ThreadPoolExecutor(16) as pool:
        results = list(pool.map(one, range(16)))
    wall = time.perf_counter() - t0
    assert [n for n, _ in results] == [2] * 16
    runs_after, rows_after = counts()
    runs, rows = runs_after - runs_before, rows_after - rows_before
    print(
        f"16 clients x 2 iterations: wall {wall:.2f} s, per-call "
        f"{np.median([t for _, t in results]):.2f} s median; {runs:.0f} network runs "
        f"for {rows:.0f} rows (mean batch {rows / max(runs, 1):.2f})"
    )
    # F_a, CNN_G, 3 networks per iteration, then CNN_G again for the answer's reliability
    assert rows == 16 * (1 + 1 + 2 * 3 + 1)
    assert runs < rows  # the batcher merged calls from different sessions


def test_client_viewpoint_type_round_trip(server: RunningServer, heldout_chair) -> None:
    with PoseClient(server.target, timeout=60) as client:
        with client.session("chair", max_iterations=1) as s:
            r = s.align(heldout_chair.rgb, start=Viewpoint(10.0, 5.0, 0.0))
    assert r.coarse.azimuth == pytest.approx(10.0) and r.coarse.distance > 0


def test_an_ensemble_model_set_is_served_unchanged(
    server: RunningServer, heldout_chair: HeldOutPhoto, tmp_path
) -> None:
    """`ispa-ensemble` output runs in the server as any model set does (M × 64 descriptor
    channels through the batching layer, sessions, gRPC): the ensemble of the shipped set
    with itself averages equal probabilities, so it must answer what the shipped set
    answers, step for step."""
    pytest.importorskip("onnx")
    from conftest import MODELS, running_server, test_settings

    from ispa_train.ensemble import ensemble

    manifest = ensemble([MODELS, MODELS], tmp_path / "ensemble")
    assert len(manifest["ensemble"]["members"]) == 2
    with PoseClient(server.target, timeout=60) as client:
        with client.session("chair", max_iterations=5) as s:
            want = s.align(heldout_chair.rgb, box=heldout_chair.box)
    with running_server(test_settings(models_dir=tmp_path / "ensemble")) as ens:
        with PoseClient(ens.target, timeout=60) as client:
            with client.session("chair", max_iterations=5) as s:
                got = s.align(heldout_chair.rgb, box=heldout_chair.box)
    assert got.iterations == want.iterations
    for a, b in zip(got.trajectory, want.trajectory, strict=True):
        for x, y in zip(
            (a.updated.azimuth, a.updated.elevation, a.updated.tilt),
            (b.updated.azimuth, b.updated.elevation, b.updated.tilt),
            strict=True,
        ):
            assert abs(wrap_angle(x - y)) < 0.05


def _models_with(tmp_path, reliability: dict[str, Any] | None):
    """The shipped model set's files linked into ``tmp_path``, with ``reliability`` as its
    reliability.json (None: without one)."""
    from conftest import MODELS

    from ispa_pose.reliability import RELIABILITY_FILE

    out = tmp_path / "models"
    out.mkdir(parents=True)
    for f in MODELS.iterdir():
        if f.is_file() and f.name != RELIABILITY_FILE:
            (out / f.name).symlink_to(f.resolve())
    if reliability is not None:
        (out / RELIABILITY_FILE).write_text(json.dumps(reliability))
    return out


def test_align_answers_the_model_sets_reliability(
    server: RunningServer, heldout_chair: HeldOutPhoto, tmp_path, capsys
) -> None:
    """The shipped set's reliability is a probability with its criterion, in the SDK and
    the CLI. A set whose model gives the score weight 1 and nothing else must answer the
    score itself (σ(logit s) = s: the signal reaches the model as the server scored it),
    and a set without the file leaves the field unset."""
    from conftest import running_server, test_settings

    from ispa_client.cli import main as cli_main
    from ispa_pose.reliability import FEATURES, Reliability

    shipped = Reliability.load(server.app.settings.models_dir)
    assert shipped is not None, "the shipped model set carries reliability.json"
    observed = server.sample("ispa_alignment_reliability_count")
    with PoseClient(server.target, timeout=60) as client:
        with client.session("chair", max_iterations=5) as s:
            r = s.align(heldout_chair.rgb, box=heldout_chair.box)
    assert r.reliability is not None and 0.0 <= r.reliability <= 1.0
    assert server.sample("ispa_alignment_reliability_count") == observed + 1
    assert r.reliability_criterion_deg == shipped.criterion_deg
    assert r.trusted(r.reliability) and not r.trusted(r.reliability + 1e-6)

    score_only = {"features": list(FEATURES), "weights": [1.0, 0.0, 0.0], "bias": 0.0,
                  "criterion_deg": 20.0, "networks": shipped.networks}  # fmt: skip
    for spec in (score_only, None):
        models = _models_with(tmp_path / str(spec is None), spec)
        with running_server(test_settings(models_dir=models)) as other:
            with PoseClient(other.target, timeout=60) as client:
                with client.session("chair", max_iterations=5) as s:
                    got = s.align(heldout_chair.rgb, box=heldout_chair.box)
            if spec is None:
                assert got.reliability is None and got.reliability_criterion_deg is None
                assert not got.trusted(0.0)
            else:
                assert got.reliability == pytest.approx(got.score, abs=1e-9)
                assert got.reliability_criterion_deg == 20.0
                photo = tmp_path / "chair.png"
                Image.fromarray(heldout_chair.rgb).save(photo)
                x0, y0, x1, y1 = heldout_chair.box
                capsys.readouterr()
                assert cli_main(["align", str(photo), "--category", "chair", "--server", other.target,
                                 "--box", f"{x0},{y0},{x1},{y1}", "--max-iterations", "5"]) == 0  # fmt: skip
                assert "within 20° of the truth" in capsys.readouterr().out


def test_a_malformed_reliability_file_stops_the_server_from_loading_it(tmp_path) -> None:
    from conftest import running_server, test_settings

    from ispa_pose.networks import ModelSetError
    from ispa_pose.reliability import FEATURES

    bad = {"features": ["score"], "weights": [1.0], "bias": 0.0}
    other = {"features": list(FEATURES), "weights": [1.0, 0.0, 0.0], "bias": 0.0,
             "criterion_deg": 30.0, "networks": {"pose": "0" * 64}}  # fmt: skip
    for spec, what in ((bad, "features must be"), (other, "was fitted for other networks")):
        models = _models_with(tmp_path / what.split()[0], spec)
        with pytest.raises(ModelSetError, match=f"reliability.json:? {what}"):
            with running_server(test_settings(models_dir=models)):
                pass


def test_a_calls_session_id_is_decoded_once(
    server: RunningServer, heldout_chair: HeldOutPhoto, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Align, TransferParts: one strict decode of the session id per call."""
    import ispa_server.core as core_mod
    import ispa_server.sessions as sessions_mod

    real = sessions_mod.decode_session_id
    calls: list[str] = []

    def counting(session_id: str) -> Any:
        calls.append(session_id)
        return real(session_id)

    monkeypatch.setattr(core_mod, "decode_session_id", counting)
    monkeypatch.setattr(sessions_mod, "decode_session_id", counting)
    with PoseClient(server.target, timeout=60) as client, client.session("chair") as s:
        calls.clear()
        s.align(heldout_chair.rgb, box=heldout_chair.box, max_iterations=1)
        assert len(calls) == 1
        calls.clear()
        s.transfer_parts(heldout_chair.rgb, box=heldout_chair.box)
        assert len(calls) == 1
