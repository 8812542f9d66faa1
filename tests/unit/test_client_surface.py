"""Pure parts of the client: public surface, minimal imports, codecs, retry policy, images."""

from __future__ import annotations

import inspect
import os
import random
import subprocess
import sys

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2
from PIL import Image

import ispa_client
from ispa_client import _transport, aio, client, errors, retry, types
from ispa_client.images import load_rgb, to_proto_image


def test_all_names_exist_and_no_public_class_is_missing() -> None:
    assert len(ispa_client.__all__) == len(set(ispa_client.__all__))
    for name in ispa_client.__all__:
        assert hasattr(ispa_client, name), name
    for module in (types, errors, client, aio, retry):
        for name, obj in vars(module).items():
            if (
                inspect.isclass(obj)
                and obj.__module__ == module.__name__
                and not name.startswith("_")
            ):
                assert name in ispa_client.__all__, f"{module.__name__}.{name} not exported"


def test_import_needs_no_heavy_dependencies() -> None:
    code = (
        "import sys; import ispa_client, ispa_client.cli, ispa_client.overlay, "
        "ispa_client.localization; "
        "heavy = ('onnxruntime', 'pyrender', 'torch', 'cv2', 'ispa_server', 'ispa_train', "
        "'ispa_lab'); "
        "assert not any(m in sys.modules for m in heavy), [m for m in heavy if m in sys.modules]"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=60)


@pytest.mark.parametrize(
    ("module", "absent"),
    [
        ("ispa_server.app", ("ispa_client", "ispa_train", "ispa_lab", "matplotlib", "torch")),
        ("ispa_train.synthesis", ("torch", "ispa_lab", "matplotlib")),
        (  # the lab extra is the server's plus matplotlib: no torch
            "ispa_lab.evaluate, ispa_lab.bench, ispa_lab.bench_render, ispa_lab.loadgen, "
            "ispa_lab.applications_eval, ispa_lab.localization, ispa_lab.reference_loop",
            ("torch", "onnx"),
        ),
    ],
)
def test_serving_and_synthesis_import_light(module: str, absent: tuple[str, ...]) -> None:
    """What the import contracts (make lint) promise, checked at run time too."""
    code = (
        f"import sys, {module}; absent = {absent!r}; "
        "found = sorted(m for m in sys.modules if m.split('.')[0] in absent); "
        "assert not found, found"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)


def test_health_codec_matches_protobuf() -> None:
    for service in ("", "ispa.pose.v1.PoseService", "x" * 300):
        expected = health_pb2.HealthCheckRequest(service=service).SerializeToString()
        assert _transport.encode_health_request(service) == expected
    for status in (0, 1, 2, 3):
        wire = health_pb2.HealthCheckResponse(status=status).SerializeToString()
        assert _transport.decode_health_response(wire) == types.ServingStatus(status)
    # Unknown fields (a newer server) are skipped.
    assert (
        _transport.decode_health_response(b"\x12\x02hi\x08\x01\x18\x05")
        is types.ServingStatus.SERVING
    )


def test_retry_policy_rules_and_backoff_bounds() -> None:
    p = retry.RetryPolicy(max_attempts=3, initial_backoff=0.1, max_backoff=0.25, multiplier=2)
    assert p.should_retry(grpc.StatusCode.UNAVAILABLE, 1)
    assert p.should_retry(grpc.StatusCode.UNAVAILABLE, 2)
    assert not p.should_retry(grpc.StatusCode.UNAVAILABLE, 3)
    for code in (
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        None,
    ):
        assert not p.should_retry(code, 1)
    rng = random.Random(0)
    for n, cap in ((1, 0.1), (2, 0.2), (3, 0.25), (9, 0.25)):
        waits = [p.backoff(n, rng) for _ in range(200)]
        assert 0 <= min(waits) and max(waits) <= cap and max(waits) > cap / 2
    with pytest.raises(ValueError):
        retry.RetryPolicy(max_attempts=0)


def test_metadata() -> None:
    assert _transport.call_metadata(None) == ()
    assert _transport.call_metadata("tok", "sid") == (
        ("authorization", "Bearer tok"),
        ("x-ispa-session", "sid"),
    )


def test_images_to_proto(tmp_path) -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = to_proto_image(rgb[:, ::-1])  # non-contiguous views are made contiguous
    assert (msg.raw.width, msg.raw.height) == (3, 2)
    assert msg.raw.rgb == np.ascontiguousarray(rgb[:, ::-1]).tobytes()
    assert to_proto_image(Image.fromarray(rgb)).raw.rgb == rgb.tobytes()
    path = tmp_path / "a.png"
    Image.fromarray(rgb).save(path)
    assert to_proto_image(path).encoded == path.read_bytes()
    assert to_proto_image(str(path)).encoded == path.read_bytes()
    assert to_proto_image(b"\x89PNG...").encoded == b"\x89PNG..."
    assert np.array_equal(load_rgb(path), rgb)
    for bad in (
        np.zeros((2, 3), np.uint8),
        np.zeros((2, 3, 3), np.float32),
        np.zeros((0, 3, 3), np.uint8),
        b"",
        42,
    ):
        with pytest.raises(ispa_client.InvalidArgument):
            to_proto_image(bad)  # type: ignore[arg-type]


def test_error_class_fallback_and_str() -> None:
    assert errors.error_class(grpc.StatusCode.ALREADY_EXISTS) is errors.InternalError
    e = errors.InvalidArgument("bad box")
    assert str(e) == "bad box" and e.code is None
    assert str(errors.NotFound("x", grpc.StatusCode.NOT_FOUND)) == "NOT_FOUND: x"


def test_runner_up_is_the_best_scored_hypothesis_that_ended_elsewhere() -> None:
    vp = types.Viewpoint

    def result(*hyps: tuple[float, float], answer: int = 0) -> types.AlignmentResult:
        hs = tuple(
            types.HypothesisResult(index=i, viewpoint=vp(az, 10.0, 0.0), score=sc)
            for i, (az, sc) in enumerate(hyps)
        )
        t = types.Timings(0, 0, 0, 0, 0, 0)
        return types.AlignmentResult(
            viewpoint=hs[answer].viewpoint, trajectory=(), converged=True, iterations=1,
            coarse=hs[answer].viewpoint, score=hs[answer].score, timings=t,
            hypothesis=answer, hypotheses=hs,
        )  # fmt: skip

    # The turned hypothesis at -150° is the runner-up, not the better-scored one that
    # ended 5° from the answer.
    r = result((30.0, 0.9), (35.0, 0.8), (-150.0, 0.4))
    assert r.runner_up() == r.hypotheses[2]
    assert r.runner_up(apart_deg=0.0) == r.hypotheses[1]
    assert result((30.0, 0.9), (32.0, 0.5)).runner_up() is None  # they agree
    assert result((30.0, 0.9)).runner_up() is None
    assert result((-150.0, 0.4), (30.0, 0.9), answer=1).runner_up().index == 0
