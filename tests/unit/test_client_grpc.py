"""The client SDK and CLI against a real gRPC server on 127.0.0.1:0 with a fake PoseService."""

from __future__ import annotations

import asyncio
import io
import json
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterator

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from PIL import Image

import ispa_client
from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client import (
    AsyncPoseClient,
    PoseClient,
    RetryPolicy,
    ServingStatus,
    Viewpoint,
)
from ispa_client.cli import main as cli_main

FAST_RETRY = RetryPolicy(max_attempts=4, initial_backoff=0.01, max_backoff=0.02)
NO_RETRY = RetryPolicy(max_attempts=1)
PARTS = ["seat", "back", "legs"]


# --- the fake server -------------------------------------------------------------


def _png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array, "L").save(buf, format="PNG")
    return buf.getvalue()


def _image_size(image: pose_pb2.Image) -> tuple[int, int]:
    if image.WhichOneof("source") == "raw":
        return image.raw.width, image.raw.height
    with Image.open(io.BytesIO(image.encoded)) as im:
        return im.size


def _vp(az: float, el: float, tilt: float = 0.0) -> pose_pb2.Viewpoint:
    return pose_pb2.Viewpoint(azimuth=az, elevation=el, tilt=tilt, distance=2.2)


class FakePose(pose_pb2_grpc.PoseServiceServicer):
    """Deterministic answers; `failures[method]` is a queue of codes to abort with first."""

    def __init__(self) -> None:
        self.calls: dict[str, int] = defaultdict(int)
        self.failures: dict[str, list[grpc.StatusCode]] = defaultdict(list)
        self.metadata: dict[str, dict[str, str]] = {}
        self.requests: dict[str, object] = {}
        self.fail_stream_after_first = False
        self.delay = 0.0
        self.lock = threading.Lock()

    def reset(self) -> None:
        self.calls.clear()
        self.failures.clear()
        self.metadata.clear()
        self.requests.clear()
        self.fail_stream_after_first = False
        self.delay = 0.0

    def _enter(self, name: str, request: object, context: grpc.ServicerContext) -> None:
        with self.lock:
            self.calls[name] += 1
            self.metadata[name] = dict(context.invocation_metadata())
            self.requests[name] = request
            code = self.failures[name].pop(0) if self.failures[name] else None
        if self.delay:
            time.sleep(self.delay)
        if code is not None:
            context.abort(code, f"injected {code.name}")

    def _check_session(self, session_id: str, context: grpc.ServicerContext) -> None:
        header = dict(context.invocation_metadata()).get("x-ispa-session")
        if header != session_id:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "x-ispa-session header mismatch")

    def ListTemplates(self, request, context):
        self._enter("ListTemplates", request, context)
        templates = [
            pose_pb2.Template(
                id="chair-0001",
                category="chair",
                part_names=PARTS,
                symmetry_order=1,
                licence="CC-BY-4.0",
                description="a chair",
                is_default=True,
            ),
            pose_pb2.Template(
                id="diningtable-0001",
                category="diningtable",
                part_names=["top", "legs"],
                symmetry_order=2,
                licence="CC0-1.0",
                description="a table",
                is_default=True,
            ),
        ]
        return pose_pb2.ListTemplatesResponse(
            templates=[
                t for t in templates if not request.category or t.category == request.category
            ]
        )

    def CreateSession(self, request, context):
        self._enter("CreateSession", request, context)
        target = request.category or request.template_id.split("-")[0]
        if target not in ("chair", "diningtable"):
            context.abort(grpc.StatusCode.NOT_FOUND, f"unknown category {target!r}")
        o = request.options
        options = pose_pb2.SessionOptions(
            image_size=o.image_size if o.HasField("image_size") else 160,
            tau=o.tau if o.HasField("tau") else pose_pb2.Tolerance(azimuth=1, elevation=1, tilt=1),
            max_iterations=o.max_iterations if o.HasField("max_iterations") else 5,
            coarse_hypotheses=o.coarse_hypotheses if o.HasField("coarse_hypotheses") else 1,
        )
        return pose_pb2.Session(
            session_id=f"v1.{target}-0001.abc",
            template_id=f"{target}-0001",
            options=options,
            category=target,
        )

    def CloseSession(self, request, context):
        self._enter("CloseSession", request, context)
        self._check_session(request.session_id, context)
        return pose_pb2.CloseSessionResponse()

    def _steps(self, request: pose_pb2.AlignRequest) -> list[pose_pb2.AlignmentStep]:
        n = request.max_iterations if request.HasField("max_iterations") else 3
        v = request.start if request.HasField("start") else _vp(20.0, 5.0)
        steps = []
        for i in range(n):
            d = pose_pb2.ViewpointDelta(azimuth=4.0 / (i + 1), elevation=1.0 / (i + 1), tilt=0.1)
            after = _vp(v.azimuth + d.azimuth, v.elevation + d.elevation, v.tilt + d.tilt)
            steps.append(
                pose_pb2.AlignmentStep(
                    index=i,
                    rendered=v,
                    delta=d,
                    updated=after,
                    timings=pose_pb2.StepTimings(render_ms=2.0, inference_ms=3.0, total_ms=5.5),
                )
            )
            v = after
        return steps

    def _result(self, request: pose_pb2.AlignRequest) -> pose_pb2.AlignResponse:
        steps = self._steps(request)
        resp = pose_pb2.AlignResponse(
            viewpoint=steps[-1].updated,
            trajectory=steps,
            converged=True,
            iterations=len(steps),
            coarse=steps[0].rendered,
            score=0.8,
            timings=pose_pb2.Timings(
                decode_ms=1, features_ms=2, coarse_ms=3, render_ms=6, inference_ms=9, total_ms=22
            ),
            template_id="chair-0001",
            hypotheses=[
                pose_pb2.HypothesisResult(index=0, viewpoint=steps[-1].updated, score=0.8),
                pose_pb2.HypothesisResult(index=1, viewpoint=_vp(-150.0, 12.0, 0.0), score=0.3),
            ],
        )
        if request.return_silhouette:
            w, h = _image_size(request.image)
            mask = np.zeros((h, w), np.uint8)
            mask[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = 255
            resp.silhouette_png = _png(mask)
        return resp

    def Align(self, request, context):
        self._enter("Align", request, context)
        self._check_session(request.session_id, context)
        return self._result(request)

    def AlignStream(self, request, context):
        self._enter("AlignStream", request, context)
        self._check_session(request.session_id, context)
        result = self._result(request)
        for i, step in enumerate(result.trajectory):
            yield pose_pb2.AlignStreamResponse(step=step)
            if i == 0 and self.fail_stream_after_first:
                context.abort(grpc.StatusCode.UNAVAILABLE, "replica draining")
        yield pose_pb2.AlignStreamResponse(result=result)

    def EstimateRelativeViewpoint(self, request, context):
        self._enter("EstimateRelativeViewpoint", request, context)
        if request.WhichOneof("target") == "session_id":
            self._check_session(request.session_id, context)
        return pose_pb2.EstimateRelativeViewpointResponse(
            delta=pose_pb2.ViewpointDelta(azimuth=-30.0, elevation=5.0, tilt=0.0),
            frame_viewpoint=_vp(40.0, 10.0),
            reference_viewpoint=_vp(10.0, 15.0),
            aligned=False,
            timings=pose_pb2.Timings(total_ms=40),
        )

    def TransferParts(self, request, context):
        self._enter("TransferParts", request, context)
        self._check_session(request.session_id, context)
        w, h = _image_size(request.image)
        labels = np.zeros((h, w), np.uint8)
        labels[: h // 2, :] = 2
        labels[h // 2 :, : w // 2] = 1
        return pose_pb2.TransferPartsResponse(
            label_png=_png(labels),
            part_names=PARTS,
            viewpoint=_vp(20.0, 5.0),
            timings=pose_pb2.Timings(total_ms=30),
        )


@pytest.fixture(scope="module")
def server() -> Iterator[tuple[str, FakePose]]:
    from concurrent.futures import ThreadPoolExecutor

    fake = FakePose()
    srv = grpc.server(ThreadPoolExecutor(max_workers=4))
    pose_pb2_grpc.add_PoseServiceServicer_to_server(fake, srv)
    health_servicer = health.HealthServicer()
    health_servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    health_servicer.set("ispa.pose.v1.PoseService", health_pb2.HealthCheckResponse.NOT_SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, srv)
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    yield f"127.0.0.1:{port}", fake
    srv.stop(None)


@pytest.fixture()
def target(server: tuple[str, FakePose]) -> str:
    server[1].reset()
    return server[0]


@pytest.fixture()
def fake(server: tuple[str, FakePose]) -> FakePose:
    return server[1]


@pytest.fixture()
def rgb() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)


@pytest.fixture()
def png_path(tmp_path, rgb) -> str:
    path = tmp_path / "chair.png"
    Image.fromarray(rgb).save(path)
    return str(path)


# --- sync SDK --------------------------------------------------------------------


def test_templates_and_health(target: str) -> None:
    with PoseClient(target) as client:
        templates = client.templates()
        assert [t.id for t in templates] == ["chair-0001", "diningtable-0001"]
        assert templates[0].part_names == tuple(PARTS) and templates[0].is_default
        assert [t.id for t in client.templates("diningtable")] == ["diningtable-0001"]
        assert client.health() is ServingStatus.SERVING
        assert client.health("ispa.pose.v1.PoseService") is ServingStatus.NOT_SERVING
        with pytest.raises(ispa_client.NotFound):
            client.health("no.such.Service")


def test_session_align_sends_header_token_and_options(target: str, fake: FakePose, rgb) -> None:
    with PoseClient(target, token="s3cret") as client:
        with client.session("chair", image_size=128, tau=0.5, max_iterations=7) as s:
            assert s.session_id == "v1.chair-0001.abc" and s.template_id == "chair-0001"
            assert s.options.image_size == 128 and s.options.tau == (0.5, 0.5, 0.5)
            assert s.options.max_iterations == 7 and s.options.coarse_hypotheses == 1
            result = s.align(
                rgb,
                box=(1, 2, 60, 40),
                tau=(1, 2, 3),
                max_iterations=4,
                start=Viewpoint(10.0, 5.0, 0.0),
            )
        assert fake.calls["CloseSession"] == 1
    md = fake.metadata["Align"]
    assert md["authorization"] == "Bearer s3cret"
    assert md["x-ispa-session"] == s.session_id
    assert md["x-ispa-session"] == fake.metadata["CloseSession"]["x-ispa-session"]
    req = fake.requests["Align"]
    assert req.image.raw.width == 64 and req.image.raw.height == 48
    assert req.image.raw.rgb == rgb.tobytes()
    assert (req.box.x0, req.box.y0, req.box.x1, req.box.y1) == (1, 2, 60, 40)
    assert (req.tau.azimuth, req.tau.elevation, req.tau.tilt) == (1, 2, 3)
    assert req.max_iterations == 4 and req.start.azimuth == 10.0
    assert result.iterations == 4 and len(result.trajectory) == 4 and result.converged
    assert result.coarse.azimuth == 10.0
    assert result.viewpoint == result.trajectory[-1].updated
    assert result.timings.total_ms == 22 and result.silhouette() is None


def test_align_unset_options_are_not_sent(target: str, fake: FakePose, png_path: str) -> None:
    with PoseClient(target) as client, client.session("chair") as s:
        s.align(png_path)
    req = fake.requests["Align"]
    assert not req.HasField("box") and not req.HasField("tau")
    assert not req.HasField("max_iterations") and not req.HasField("start")
    with open(png_path, "rb") as f:
        assert req.image.encoded == f.read()  # paths are sent as-is, undecoded
    opts = fake.requests["CreateSession"].options
    assert not opts.HasField("image_size") and not opts.HasField("tau")


def test_align_stream_yields_steps_then_result_equal_to_align(target: str, rgb) -> None:
    with PoseClient(target) as client, client.session("chair") as s:
        stream = s.align_stream(rgb, max_iterations=3)
        steps = list(stream)
        result = stream.result()
        assert [st.index for st in steps] == [0, 1, 2]
        assert result == s.align(rgb, max_iterations=3)
        assert result.trajectory == tuple(steps)
        # result() on an untouched stream drains it.
        assert s.align_stream(rgb, max_iterations=3).result() == result


def test_silhouette_transfer_parts_and_relative(target: str, rgb, png_path: str) -> None:
    with PoseClient(target) as client:
        with client.session("chair") as s:
            result = s.align(rgb, return_silhouette=True)
            mask = result.silhouette()
            assert mask is not None and mask.shape == (48, 64) and mask.dtype == bool
            parts = s.transfer_parts(png_path, box=(0, 0, 64, 48))
            assert parts.labels.shape == (48, 64) and parts.labels.dtype == np.uint8
            assert set(np.unique(parts.labels)) == {0, 1, 2}
            assert parts.part_names == tuple(PARTS)
            rel_s = s.relative_viewpoint(rgb, png_path)
        rel = client.relative_viewpoint(rgb, png_path, category="chair", frame_box=(0, 0, 10, 10))
        assert rel == rel_s
        assert rel.delta.azimuth == -30.0 and not rel.aligned
        assert rel.frame.azimuth == 40.0 and rel.reference.azimuth == 10.0


# --- errors and retries ------------------------------------------------------------

CODES = [
    (grpc.StatusCode.INVALID_ARGUMENT, ispa_client.InvalidArgument),
    (grpc.StatusCode.OUT_OF_RANGE, ispa_client.InvalidArgument),
    (grpc.StatusCode.NOT_FOUND, ispa_client.NotFound),
    (grpc.StatusCode.FAILED_PRECONDITION, ispa_client.FailedPrecondition),
    (grpc.StatusCode.RESOURCE_EXHAUSTED, ispa_client.ResourceExhausted),
    (grpc.StatusCode.UNAUTHENTICATED, ispa_client.Unauthenticated),
    (grpc.StatusCode.PERMISSION_DENIED, ispa_client.PermissionDenied),
    (grpc.StatusCode.UNAVAILABLE, ispa_client.Unavailable),
    (grpc.StatusCode.DEADLINE_EXCEEDED, ispa_client.DeadlineExceeded),
    (grpc.StatusCode.CANCELLED, ispa_client.Cancelled),
    (grpc.StatusCode.UNIMPLEMENTED, ispa_client.Unimplemented),
    (grpc.StatusCode.INTERNAL, ispa_client.InternalError),
    (grpc.StatusCode.UNKNOWN, ispa_client.InternalError),
    (grpc.StatusCode.DATA_LOSS, ispa_client.InternalError),
    (grpc.StatusCode.ABORTED, ispa_client.InternalError),
]


def test_every_status_code_maps_to_its_exception(target: str, fake: FakePose) -> None:
    with PoseClient(target, retries=NO_RETRY) as client:
        for code, exc_type in CODES:
            fake.failures["ListTemplates"] = [code]
            with pytest.raises(exc_type) as info:
                client.templates()
            assert info.value.code == code, code
            assert isinstance(info.value, ispa_client.IspaError)
            assert isinstance(info.value.__cause__, grpc.RpcError)
            assert f"injected {code.name}" in str(info.value)


def test_real_deadline_and_unknown_category(target: str, fake: FakePose) -> None:
    with PoseClient(target, timeout=0.2) as client:
        with pytest.raises(ispa_client.NotFound):
            client.session("lamp")
        fake.delay = 0.5
        with pytest.raises(ispa_client.DeadlineExceeded):
            client.templates()


def test_retry_on_unavailable_for_idempotent_calls(target: str, fake: FakePose, rgb) -> None:
    with PoseClient(target, retries=FAST_RETRY) as client, client.session("chair") as s:
        fake.failures["Align"] = [grpc.StatusCode.UNAVAILABLE] * 2
        assert s.align(rgb).iterations == 3
        assert fake.calls["Align"] == 3

        fake.failures["Align"] = [grpc.StatusCode.INVALID_ARGUMENT]
        with pytest.raises(ispa_client.InvalidArgument):
            s.align(rgb)
        assert fake.calls["Align"] == 4  # not retried

        fake.failures["Align"] = [grpc.StatusCode.UNAVAILABLE] * 4
        with pytest.raises(ispa_client.Unavailable):
            s.align(rgb)
        assert fake.calls["Align"] == 8  # max_attempts = 4

        fake.failures["AlignStream"] = [grpc.StatusCode.UNAVAILABLE] * 2
        assert s.align_stream(rgb).result().iterations == 3
        assert fake.calls["AlignStream"] == 3

        fake.failures["CloseSession"] = [grpc.StatusCode.UNAVAILABLE]
    assert fake.calls["CloseSession"] == 2  # idempotent: retried


def test_no_retry_for_create_session_or_a_started_stream(target: str, fake: FakePose, rgb) -> None:
    with PoseClient(target, retries=FAST_RETRY) as client:
        fake.failures["CreateSession"] = [grpc.StatusCode.UNAVAILABLE]
        with pytest.raises(ispa_client.Unavailable):
            client.session("chair")
        assert fake.calls["CreateSession"] == 1
        with client.session("chair") as s:
            fake.fail_stream_after_first = True
            stream = s.align_stream(rgb)
            with pytest.raises(ispa_client.Unavailable):
                list(stream)
            assert fake.calls["AlignStream"] == 1


def test_local_validation_raises_invalid_argument(target: str, fake: FakePose) -> None:
    with PoseClient(target) as client, client.session("chair") as s:
        with pytest.raises(ispa_client.InvalidArgument):
            s.align(np.zeros((4, 4), np.uint8))
        with pytest.raises(ispa_client.InvalidArgument):
            s.align(b"png", box=(5, 5, 1, 1))
        with pytest.raises(ispa_client.InvalidArgument):
            s.align(b"png", tau=(1, 2))
    assert fake.calls["Align"] == 0


# --- asyncio SDK ---------------------------------------------------------------------


def test_async_client_same_surface(target: str, fake: FakePose, rgb, png_path: str) -> None:
    async def run() -> None:
        async with AsyncPoseClient(target, token="t", retries=FAST_RETRY) as client:
            assert await client.health() is ServingStatus.SERVING
            assert [t.id for t in await client.templates("chair")] == ["chair-0001"]
            async with client.session("chair", max_iterations=4) as s:
                assert s.options.max_iterations == 4
                fake.failures["Align"] = [grpc.StatusCode.UNAVAILABLE] * 2
                result = await s.align(rgb, box=(0, 0, 10, 10))
                assert fake.calls["Align"] == 3
                stream = s.align_stream(rgb)
                steps = [st async for st in stream]
                assert await stream.result() == result
                assert tuple(steps) == result.trajectory
                parts = await s.transfer_parts(png_path)
                assert parts.labels.shape == (48, 64)
                rel = await s.relative_viewpoint(rgb, rgb)
                assert rel.delta.azimuth == -30.0
            assert fake.calls["CloseSession"] == 1
            assert fake.metadata["Align"]["x-ispa-session"] == s.session_id
            assert fake.metadata["Align"]["authorization"] == "Bearer t"
            rel2 = await client.relative_viewpoint(png_path, rgb, category="chair")
            assert rel2 == rel
            s2 = await client.session("diningtable")
            await s2.close()
            with pytest.raises(ispa_client.NotFound):
                await client.session("lamp")
            fake.failures["ListTemplates"] = [grpc.StatusCode.INVALID_ARGUMENT]
            with pytest.raises(ispa_client.InvalidArgument):
                await client.templates()
            assert fake.calls["ListTemplates"] == 2

    asyncio.run(run())


# --- CLI -------------------------------------------------------------------------------


def _cli_json(capsys, *argv: str) -> object:
    assert cli_main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_json_outputs_parse(target: str, capsys, png_path: str, tmp_path) -> None:
    assert _cli_json(capsys, "--server", target, "health", "--json") == {"status": "SERVING"}
    templates = _cli_json(capsys, "templates", "--server", target, "--json")
    assert templates[0]["id"] == "chair-0001" and templates[0]["part_names"] == PARTS

    out = _cli_json(
        capsys,
        "align",
        png_path,
        "--category",
        "chair",
        "--server",
        target,
        "--box",
        "0,0,64,48",
        "--tau",
        "1,1,2",
        "--max-iterations",
        "2",
        "--json",
    )
    assert out["iterations"] == 2 and len(out["trajectory"]) == 2
    assert [(h["index"], h["score"]) for h in out["hypotheses"]] == [(0, 0.8), (1, 0.3)]
    assert out["hypotheses"][1]["viewpoint"]["azimuth"] == -150.0
    assert set(out["viewpoint"]) == {"azimuth", "elevation", "tilt", "distance"}
    assert "silhouette_png" not in out

    rel = _cli_json(
        capsys, "localize", png_path, png_path, "--category", "chair", "--server", target, "--json"
    )
    assert rel["delta"]["azimuth"] == -30.0 and rel["aligned"] is False

    labels = tmp_path / "labels.png"
    parts = _cli_json(
        capsys,
        "parts",
        png_path,
        "--category",
        "chair",
        "--out",
        str(labels),
        "--server",
        target,
        "--json",
    )
    assert parts["part_names"] == PARTS and sum(parts["pixels"].values()) > 0
    with Image.open(labels) as im:
        assert im.size == (64, 48) and im.mode == "L"


def test_cli_human_output_and_overlay(target: str, capsys, png_path: str, tmp_path) -> None:
    overlay = tmp_path / "overlay.png"
    args = ["align", png_path, "--category", "chair", "--server", target]
    assert cli_main([*args, "--overlay", str(overlay)]) == 0
    out = capsys.readouterr().out
    assert "final" in out and "converged after 3 iterations" in out
    assert (
        "runner-up: hypothesis 1, az -150.0 el 12.0 tilt 0.0, score 0.30 (of 2 hypotheses)" in out
    )
    with Image.open(overlay) as im:
        assert im.size == (64, 48) and im.mode == "RGB"
    assert cli_main(["templates", "--server", target]) == 0
    assert "chair-0001 *" in capsys.readouterr().out


def test_cli_progress_lines_on_a_tty(target: str, capsys, png_path: str, monkeypatch) -> None:
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert cli_main(["align", png_path, "--category", "chair", "--server", target]) == 0
    captured = capsys.readouterr()
    assert [line.split()[:2] for line in captured.err.splitlines()] == [
        ["it", "1"],
        ["it", "2"],
        ["it", "3"],
    ]
    assert "converged after 3 iterations" in captured.out


def test_cli_exit_codes(target: str, capsys, png_path: str, monkeypatch) -> None:
    monkeypatch.setenv("ISPA_SERVER", target)
    assert cli_main(["align", png_path, "--category", "lamp"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("ispa: error: NOT_FOUND") and err.count("\n") == 1
    assert cli_main(["align", "/no/such.png", "--category", "chair"]) == 1
    assert capsys.readouterr().err.startswith("ispa: error:")
    with pytest.raises(SystemExit) as info:
        cli_main(["align", png_path, "--category", "chair", "--box", "1,2"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        cli_main(["align", png_path])  # neither --category nor --template-id
    assert info.value.code == 2


def test_session_exit_keeps_the_original_error(target: str, fake: FakePose) -> None:
    with PoseClient(target, retries=NO_RETRY) as client:
        with pytest.raises(ZeroDivisionError):
            with client.session("chair"):
                fake.failures["CloseSession"] = [grpc.StatusCode.INTERNAL]
                1 / 0  # noqa: B018
        assert fake.calls["CloseSession"] == 1


def test_cli_simulation_is_the_labs_plugin(monkeypatch, capsys, tmp_path) -> None:
    """``localize --simulate`` finds the lab's simulator by entry point, never by import."""
    from ispa_client import cli

    plugin = cli._load_simulator()
    assert plugin.__module__ == "ispa_lab.localization"
    assert plugin.__name__ == "simulate_with_service"
    # Without the lab installed: one line saying which extra to install, exit 1.
    monkeypatch.setattr("importlib.metadata.entry_points", lambda **kw: [])
    ref = tmp_path / "ref.png"
    ref.write_bytes(b"not read")
    argv = ["localize", "--simulate", "--mesh", "m.obj", "--reference", str(ref),
            "--category", "chair", "--server", "127.0.0.1:1"]  # fmt: skip
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install -e '.[lab]'" in err[0]


def test_cli_align_passes_hypotheses_and_flip_as_session_options(
    target: str, fake: FakePose, png_path: str
) -> None:
    args = ["align", png_path, "--category", "chair", "--server", target]
    assert cli_main([*args, "--hypotheses", "3", "--flip"]) == 0
    o = fake.requests["CreateSession"].options
    assert o.coarse_hypotheses == 3 and o.HasField("flip_hypotheses") and o.flip_hypotheses
    assert cli_main([*args, "--no-flip"]) == 0
    o = fake.requests["CreateSession"].options
    assert not o.HasField("coarse_hypotheses") and o.HasField("flip_hypotheses")
    assert not o.flip_hypotheses
    assert cli_main(args) == 0  # neither: the server's defaults
    o = fake.requests["CreateSession"].options
    assert not o.HasField("coarse_hypotheses") and not o.HasField("flip_hypotheses")
    assert not o.HasField("consensus_guard_deg")
    assert cli_main([*args, "--guard", "45"]) == 0
    o = fake.requests["CreateSession"].options
    assert o.HasField("consensus_guard_deg") and o.consensus_guard_deg == 45.0
    assert not o.HasField("max_jump_deg")
    assert cli_main([*args, "--max-jump", "30"]) == 0
    o = fake.requests["CreateSession"].options
    assert o.HasField("max_jump_deg") and o.max_jump_deg == 30.0
    assert not o.HasField("mirror_average")
    assert cli_main([*args, "--mirror-average"]) == 0
    o = fake.requests["CreateSession"].options
    assert o.HasField("mirror_average") and o.mirror_average
    assert cli_main([*args, "--no-mirror-average"]) == 0
    o = fake.requests["CreateSession"].options
    assert o.HasField("mirror_average") and not o.mirror_average
    with pytest.raises(SystemExit):
        cli_main([*args, "--hypotheses", "0"])
