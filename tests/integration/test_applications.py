"""The two applications over a real server: part transfer and active localization.

Small on purpose (one or two held-out images, one or two iterations per alignment):
these pin the contracts — label maps in the image's pixel frame with the template's
part names, the camera moving by exactly the service's answers, the CLI's pictures.
Accuracy is measured by ``python -m ispa_lab.applications_eval`` (docs/applications.md).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest
import skimage
import trimesh
from conftest import MODELS, RunningServer, _backgrounds, _heldout_index, png
from PIL import Image

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client import PoseClient, Viewpoint
from ispa_client.angles import geodesic_error_deg, relative_delta
from ispa_client.cli import main as cli_main
from ispa_client.localization import ServiceLocalizer, move_camera, run_episode
from ispa_lab.applications_eval import build_parser, load_setup
from ispa_lab.localization import CameraSimulator
from ispa_pose.geometry import Viewpoint as ServerViewpoint
from ispa_pose.meshes import merged_mesh, to_scene
from ispa_pose.model_set import ModelSet
from ispa_pose.parts import label_faces
from ispa_pose.preprocess import BOX_MARGIN
from ispa_pose.rendering import TemplateRenderer
from ispa_server.sessions import default_options
from ispa_server.settings import ServerSettings
from ispa_train.synthesis import synthesize

SKIMAGE_DATA = Path(skimage.__file__).parent / "data"
"""Background photos of the tests (the same as conftest's)."""


@dataclass(frozen=True)
class PartsPhoto:
    """A held-out photo with its true part labels."""

    rgb: np.ndarray
    box: tuple[float, float, float, float]
    truth: ServerViewpoint
    parts: np.ndarray  # (H, W) uint8, 0 = background
    mesh: Path


def heldout_with_parts(category: str, vp: ServerViewpoint, seed: int, index: int = 0) -> PartsPhoto:
    """A test-split mesh rendered as a photo, with labels from its own faces."""
    root, entries = _heldout_index()
    entry = [e for e in entries if e["category"] == category][index]
    path = root / entry["path"]
    scene = to_scene(trimesh.load(str(path), process=False))  # type: ignore[arg-type]
    with TemplateRenderer(scene, 256) as r:
        r.set_object(scene, face_parts=label_faces(merged_mesh(scene), category))
        photo = synthesize(np.random.default_rng(seed), r, _backgrounds(), vp, occlusion=0.0)
        parts = r.render(vp, parts=True).parts
    assert parts is not None
    b = photo.box
    box = (max(0.0, b.x0), max(0.0, b.y0), min(256.0, b.x1), min(256.0, b.y1))
    return PartsPhoto(photo.full, box, vp, parts, path)


@pytest.fixture(scope="module")
def chair_parts() -> PartsPhoto:
    return heldout_with_parts("chair", ServerViewpoint(35.0, 15.0, 0.0, 3.0), seed=3)


# --- part transfer ---------------------------------------------------------------------


def test_transfer_parts_labels_the_object_in_the_image_frame(
    server: RunningServer, chair_parts: PartsPhoto
) -> None:
    p = chair_parts
    h, w = p.rgb.shape[:2]
    with PoseClient(server.target, timeout=60) as client:
        names = next(t for t in client.templates("chair") if t.is_default).part_names
        with client.session("chair", max_iterations=2) as s:
            aligned = s.transfer_parts(p.rgb, p.box)
            given = s.transfer_parts(
                p.rgb, p.box, viewpoint=Viewpoint(p.truth.azimuth, p.truth.elevation, 0.0)
            )
    for r in (aligned, given):
        assert r.labels.shape == (h, w) and r.labels.dtype == np.uint8
        assert r.part_names == names
        assert 0 < int((r.labels > 0).sum()) and int(r.labels.max()) <= len(names)
        # Labels only inside the box's square crop (with its margin), nowhere else.
        x0, y0, x1, y1 = p.box
        half = max(x1 - x0, y1 - y0) * (1 + 2 * BOX_MARGIN) / 2 + 1
        ys, xs = np.nonzero(r.labels)
        assert abs(xs - (x0 + x1) / 2).max() <= half and abs(ys - (y0 + y1) / 2).max() <= half
        assert r.timings.total_ms > 0 and r.timings.render_ms > 0
        with Image.open(io.BytesIO(r.label_png)) as im:
            assert im.mode == "L" and im.size == (w, h)
    assert given.viewpoint.azimuth == pytest.approx(p.truth.azimuth)
    assert given.viewpoint.elevation == pytest.approx(p.truth.elevation)
    assert aligned.timings.coarse_ms > 0 and given.timings.coarse_ms == 0
    # From the true viewpoint the silhouette covers the object: foreground IoU.
    fg, truth = given.labels > 0, p.parts > 0
    assert (fg & truth).sum() / (fg | truth).sum() > 0.5


def test_transferred_parts_stay_on_the_object(server: RunningServer) -> None:
    """Over busy background photos, the pixels TransferParts labels lie on the object: on
    twelve held-out photos (three per category) the labelled mask overlaps the true object
    by a median IoU of at least 0.75, and beats the box taken as the mask by 0.2."""
    ious, boxes = [], []
    cases = [(c, i) for c in ("chair", "sofa", "diningtable", "bed") for i in range(3)]
    with PoseClient(server.target, timeout=60) as client:
        for k, (category, index) in enumerate(cases):
            vp = ServerViewpoint((35.0, -50.0, 140.0)[index], 15.0, 0.0, 3.0)
            p = heldout_with_parts(category, vp, seed=3 + k, index=index)
            with client.session(category) as s:
                r = s.transfer_parts(p.rgb, p.box)
            fg, truth = r.labels > 0, p.parts > 0
            ious.append((fg & truth).sum() / max((fg | truth).sum(), 1))
            bm = np.zeros_like(truth)
            x0, y0, x1, y1 = (round(v) for v in p.box)
            bm[y0:y1, x0:x1] = True
            boxes.append((bm & truth).sum() / max((bm | truth).sum(), 1))
    assert np.median(ious) >= 0.75, ious
    assert np.median(ious) >= np.median(boxes) + 0.2, (ious, boxes)


def test_transfer_parts_status_codes(stub: pose_pb2_grpc.PoseServiceStub) -> None:
    sid = stub.CreateSession(
        pose_pb2.CreateSessionRequest(
            category="chair", options=pose_pb2.SessionOptions(max_iterations=1)
        ),
        timeout=60,
    ).session_id
    img = pose_pb2.Image(encoded=png(np.full((48, 64, 3), 120, np.uint8)))
    cases = [
        (pose_pb2.TransferPartsRequest(session_id=sid, image=pose_pb2.Image(encoded=b"nope")),
         grpc.StatusCode.INVALID_ARGUMENT),
        (pose_pb2.TransferPartsRequest(session_id=sid, image=img,
                                       viewpoint=pose_pb2.Viewpoint(elevation=95.0)),
         grpc.StatusCode.INVALID_ARGUMENT),
        (pose_pb2.TransferPartsRequest(session_id=sid, image=img,
                                       box=pose_pb2.Box(x0=10, y0=10, x1=200, y1=20)),
         grpc.StatusCode.INVALID_ARGUMENT),
        (pose_pb2.TransferPartsRequest(image=img), grpc.StatusCode.INVALID_ARGUMENT),
    ]  # fmt: skip
    for req, code in cases:
        with pytest.raises(grpc.RpcError) as err:
            stub.TransferParts(req, timeout=30)
        assert err.value.code() is code, req
    # A featureless image still gets an answer (labels may be anywhere in its box).
    r = stub.TransferParts(pose_pb2.TransferPartsRequest(session_id=sid, image=img), timeout=30)
    assert list(r.part_names) == ["back", "seat", "legs", "arms"] and r.label_png


# --- active viewpoint localization -----------------------------------------------------


def test_simulated_camera_moves_by_the_service_answers(server: RunningServer) -> None:
    """Two steps of an episode against the real server, every number checked."""
    ref = heldout_with_parts("chair", ServerViewpoint(-40.0, 20.0, 0.0, 3.0), seed=5, index=1)
    root, entries = _heldout_index()
    cam_entry = [e for e in entries if e["category"] == "chair"][0]
    scene = to_scene(trimesh.load(str(root / cam_entry["path"]), process=False))  # type: ignore[arg-type]
    start = Viewpoint(60.0, 10.0, 0.0, 3.0)
    with (
        PoseClient(server.target, timeout=60) as client,
        client.session("chair", max_iterations=2) as s,
        TemplateRenderer(scene, 256) as r,
    ):
        symmetry = next(t for t in client.templates("chair") if t.is_default).symmetry_order
        loc = ServiceLocalizer(s, png(ref.rgb), ref.box, symmetry)
        camera = CameraSimulator(r, _backgrounds(), seed=1)
        ep = run_episode(
            camera, loc, start, ref.truth, tau=0.0, max_steps=2, controller="latest",
            keep_frames=True,
        )  # fmt: skip
        # Step 0 went through EstimateRelativeViewpoint: the same request gives the same answer.
        frame0, box0 = camera.frame(start)
        rel = s.relative_viewpoint(
            frame0, png(ref.rgb), frame_box=box0,
            reference_box=ref.box,
        )  # fmt: skip
    assert len(ep.steps) == 2 and not ep.converged and loc.calls == 2
    first = ep.steps[0].answer
    assert first.move == pytest.approx((rel.delta.azimuth, rel.delta.elevation, rel.delta.tilt))
    pos = start
    for st in ep.steps:
        a = st.answer
        assert st.camera == pos and st.moved and st.move == a.move
        assert a.reference == first.reference  # estimated once, cached
        assert a.move == pytest.approx(relative_delta(a.frame, a.reference, symmetry), abs=1e-6)
        pos = move_camera(pos, a.move)
    assert ep.final == pos and len(ep.frames) == 3  # one per step plus the final view
    assert ep.steps[0].error_deg == pytest.approx(geodesic_error_deg(start, ref.truth))
    assert ep.error_deg == pytest.approx(geodesic_error_deg(pos, ref.truth))


def test_cli_localize_simulate_writes_a_strip_and_parts_an_overlay(
    server: RunningServer,
    chair_parts: PartsPhoto,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    ref = tmp_path / "reference.png"
    ref.write_bytes(png(heldout_with_parts("chair", ServerViewpoint(-30, 20, 0, 3.0), 7, 2).rgb))
    strip = tmp_path / "strip.png"
    argv = ["localize", "--simulate", "--mesh", str(chair_parts.mesh), "--reference", str(ref),
            "--category", "chair", "--steps", "1", "--start", "50,10,0", "--strip", str(strip),
            "--backgrounds", str(SKIMAGE_DATA), "--server", server.target, "--survey", "0",
            "--json"]  # fmt: skip
    assert cli_main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["steps"]) == 1 and out["calls"] == 1
    assert out["start"] == {"azimuth": 50.0, "elevation": 10.0, "tilt": 0.0}
    with Image.open(strip) as im:
        n = 1 + len(out["steps"]) + (0 if out["converged"] else 1)
        # 240-px tiles with two caption lines under them, each a tenth of a tile high.
        assert im.size[0] == 240 * n and im.size[1] >= 240 + 2 * 24 and im.mode == "RGB"

    assert cli_main(argv[:-1]) == 0  # the same run, human-readable
    text = capsys.readouterr().out
    assert "STEP" in text and "after 1 steps" in text and f"wrote {strip}" in text

    # A survey of 3 frames: the camera circles by 120° twice, then makes its one move.
    survey = argv[:-3] + ["--survey", "3", "--json"]
    assert cli_main(survey) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["calls"] == len(out["steps"]) == 3
    cams = [s["camera"]["azimuth"] for s in out["steps"]]
    assert cams == pytest.approx([50.0, 170.0, -70.0])
    assert [s["move"]["azimuth"] for s in out["steps"][:2]] == pytest.approx([120.0, 120.0])
    with pytest.raises(SystemExit):
        cli_main(argv[:-3] + ["--survey", "1"])
    assert "at least 2 frames" in capsys.readouterr().err

    assert (
        cli_main(["localize", "--simulate", "--category", "chair", "--server", server.target]) == 2
    )

    labels, overlay = tmp_path / "labels.png", tmp_path / "overlay.png"
    img = tmp_path / "chair.png"
    img.write_bytes(png(chair_parts.rgb))
    argv = ["parts", str(img), "--category", "chair", "--box", ",".join(map(str, chair_parts.box)),
            "--out", str(labels), "--overlay", str(overlay), "--server", server.target]  # fmt: skip
    assert cli_main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    with Image.open(labels) as a, Image.open(overlay) as b:
        assert a.mode == "L" and b.mode == "RGB" and a.size == b.size == (256, 256)


def test_applications_eval_aligns_with_the_servers_defaults(tmp_path: Path) -> None:
    """``make eval-apps`` measures what the service answers: the model set's loop settings,
    the consensus guard included, unless the command line says otherwise."""
    Image.fromarray(np.full((64, 64, 3), 90, np.uint8)).save(tmp_path / "bg.png")
    served = ModelSet.load(MODELS, verify=False).loop
    a = build_parser().parse_args(["parts", "--backgrounds", str(tmp_path)])
    assert load_setup(a).options.loop == served
    assert default_options(ServerSettings(metrics_port=None), served).loop == served
    a = build_parser().parse_args(
        ["parts", "--backgrounds", str(tmp_path), "--guard", "45", "--max-jump", "30"]
    )
    o = load_setup(a).options
    assert (o.guard_deg, o.max_jump_deg) == (45.0, 30.0)
