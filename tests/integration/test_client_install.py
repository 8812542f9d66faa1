"""The client installs alone (no onnxruntime, pyrender, torch) and talks to a real server.

Creates a fresh virtual environment, ``pip install``s the project *without extras*
(grpcio, protobuf, numpy, pillow only), checks that none of the server's or trainer's
heavy dependencies came along, and runs ``ispa templates`` from that environment
against a server started by the shared fixture.
"""

from __future__ import annotations

import json
import subprocess
import sys
import venv
from pathlib import Path

import pytest
from conftest import running_server, test_settings

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("onnxruntime", "pyrender", "torch", "cv2", "trimesh")


@pytest.fixture(scope="module")
def client_env(tmp_path_factory: pytest.TempPathFactory) -> Path:
    env = tmp_path_factory.mktemp("client-venv")
    venv.create(env, with_pip=True)
    py = env / "bin" / "python"
    proc = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", str(ROOT)],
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
