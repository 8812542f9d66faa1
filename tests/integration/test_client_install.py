"""The client installs alone (no onnxruntime, pyrender, trimesh, torch) and talks to a real server.

Creates a fresh virtual environment, ``pip install``s ``client/`` (the ``ispa-client``
distribution: grpcio, protobuf, numpy, pillow only), checks that none of the server's,
the pose library's or the trainer's code or heavy dependencies came along, and runs
``ispa health``, ``ispa templates`` and ``ispa align`` from that environment against a
server started by the test.
"""

from __future__ import annotations

import json
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pytest
from conftest import running_server, test_settings

ROOT = Path(__file__).resolve().parents[2]
HEAVY = (
    "onnxruntime",
    "pyrender",
    "torch",
    "cv2",
    "trimesh",
    "ispa_pose",
    "ispa_server",
    "ispa_lab",
)


@pytest.fixture(scope="module")
def client_env(tmp_path_factory: pytest.TempPathFactory) -> Path:
    env = tmp_path_factory.mktemp("client-venv")
    venv.create(env, with_pip=True)
    py = env / "bin" / "python"
    proc = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", str(ROOT / "client")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return env


def test_client_install_has_no_heavy_dependencies(client_env: Path) -> None:
    py = client_env / "bin" / "python"
    code = (
        "import importlib.util, json, ispa_client; "
        f"print(json.dumps({{m: importlib.util.find_spec(m) is not None for m in {HEAVY!r}}}))"
    )
    out = subprocess.run([str(py), "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout)
    assert not any(found.values()), f"heavy packages installed with the client: {found}"


def test_client_only_cli_lists_templates(client_env: Path) -> None:
    with running_server(test_settings(max_sessions=2)) as srv:
        out = subprocess.run(
            [str(client_env / "bin" / "ispa"), "templates", "--json", "--server", srv.target],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert out.returncode == 0, out.stderr
    categories = {t["category"] for t in json.loads(out.stdout)}
    assert {"chair", "sofa", "diningtable", "bed"} <= categories, out.stdout
    assert sys.executable != str(client_env / "bin" / "python")


def test_client_only_cli_checks_health_and_aligns(client_env: Path, tmp_path: Path) -> None:
    """``ispa health`` and ``ispa align`` from the client-only environment: a render of
    the chair template is aligned near its viewpoint."""
    import cv2

    from ispa_pose.geometry import Viewpoint, geodesic_error_deg
    from ispa_pose.rendering import RendererUnavailable, TemplateRenderer
    from ispa_pose.templates import TemplateRegistry

    template = TemplateRegistry.load(ROOT / "templates").for_category("chair")
    try:
        r = TemplateRenderer(template, 256)
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    truth = Viewpoint(35.0, 15.0, 0.0, 2.6)
    with r:
        res = r.render(truth)
    a = res.alpha[..., None]
    photo = (res.rgb * a + np.array([200, 190, 170]) * (1 - a)).astype(np.uint8)
    path = tmp_path / "chair.png"
    cv2.imwrite(str(path), photo[..., ::-1])
    ispa = str(client_env / "bin" / "ispa")
    with running_server(test_settings(max_sessions=2)) as srv:
        health = subprocess.run([ispa, "--server", srv.target, "health"],
                                capture_output=True, text=True, timeout=60)  # fmt: skip
        out = subprocess.run([ispa, "align", str(path), "--category", "chair", "--json",
                              "--server", srv.target], capture_output=True, text=True,
                             timeout=120)  # fmt: skip
    assert health.returncode == 0 and "SERVING" in health.stdout, health.stdout + health.stderr
    assert out.returncode == 0, out.stderr
    v = json.loads(out.stdout)["viewpoint"]
    got = Viewpoint(v["azimuth"], v["elevation"], v["tilt"])
    assert geodesic_error_deg(got, truth) < 30.0, out.stdout


def test_client_only_simulation_says_what_to_install(client_env: Path, tmp_path: Path) -> None:
    """``ispa localize --simulate`` needs the lab (the renderer); with the client alone it
    fails with one line that says what to install."""
    ref = tmp_path / "ref.png"
    ref.write_bytes(b"not needed")
    out = subprocess.run(
        [str(client_env / "bin" / "ispa"), "localize", "--simulate", "--mesh", str(ref),
         "--reference", str(ref), "--category", "chair", "--server", "127.0.0.1:1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 1, out.stderr
    assert "install the lab" in out.stderr and "pip install" in out.stderr, out.stderr
