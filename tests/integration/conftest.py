"""Shared fixtures of the integration tests: real servers on free ports, real channels.

``running_server(settings)`` is the reusable piece: it starts an :class:`IspaServer`
in-process (port 0, metrics on a free port, the repo's ``models/`` and
``templates/``), waits until it is SERVING and stops it afterwards::

    with running_server(test_settings(max_sessions=2)) as server:
        with PoseClient(server.target) as client:
            ...

The ``server`` fixture is one such server for the whole test session; tests that
need other settings (tiny TTL, auth, drain) start their own. ``ISPA_TEST_MODELS_DIR``
points every test server at another model set (e.g. a fresh export) without touching
``models/``.
"""

from __future__ import annotations

import json
import os
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from ispa.pose.v1 import pose_pb2_grpc
from ispa_server.app import IspaServer
from ispa_server.sessions import SessionStore
from ispa_server.settings import ServerSettings

REPO = Path(__file__).resolve().parents[2]
MODELS = Path(os.environ.get("ISPA_TEST_MODELS_DIR") or REPO / "models")
"""The model set under test: the repo's, or a candidate set named by $ISPA_TEST_MODELS_DIR."""
TEMPLATES = REPO / "templates"


def png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 pixels as PNG file bytes."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def test_settings(**overrides: Any) -> ServerSettings:
    """Settings for an in-process test server: loopback, free ports, the repo's models."""
    base: dict[str, Any] = {
        "host": "127.0.0.1",
        "port": 0,
        "metrics_host": "127.0.0.1",
        "metrics_port": 0,
        "models_dir": MODELS,
        "templates_dir": TEMPLATES,
        "max_sessions": 24,
        "max_workers": 24,
        "grace_period_s": 5.0,
        "log_level": "WARNING",
        "inference_threads": 1,
    }
    base.update(overrides)
    return ServerSettings(**base)


test_settings.__test__ = False  # type: ignore[attr-defined]  # not a test for pytest


@dataclass
class RunningServer:
    """A started server and how to reach it."""

    app: IspaServer

    @property
    def target(self) -> str:
        """``host:port`` of the gRPC endpoint."""
        return f"127.0.0.1:{self.app.port}"

    @property
    def metrics_url(self) -> str:
        """URL of the Prometheus endpoint."""
        return f"http://127.0.0.1:{self.app.metrics_port}/metrics"

    @property
    def store(self) -> SessionStore:
        """The loaded server's session store."""
        assert self.app.core is not None, "server is not loaded"
        return self.app.core.store

    def scrape(self) -> str:
        """The metrics endpoint's text."""
        with urllib.request.urlopen(self.metrics_url, timeout=10) as resp:
            return resp.read().decode("utf-8")

    def sample(self, name: str, **labels: str) -> float:
        """Current value of one series from the (in-process) registry; 0 when absent."""
        value = self.app.registry.get_sample_value(name, labels or None)
        return float(value) if value is not None else 0.0


@contextmanager
def running_server(settings: ServerSettings, *, load: bool = True) -> Iterator[RunningServer]:
    """Start a server with ``settings``, yield it, always stop it (grace 1 s)."""
    app = IspaServer(settings)
    try:
        app.start(load=load)
        yield RunningServer(app)
    finally:
        app.stop(grace=1.0)


@pytest.fixture(scope="session")
def server() -> Iterator[RunningServer]:
    """One shared server (repo models and templates, batching on) for the session."""
    if not (MODELS / "manifest.json").is_file():
        pytest.skip("models/manifest.json is missing")
    with running_server(test_settings()) as s:
        yield s


@pytest.fixture(scope="session")
def channel(server: RunningServer) -> Iterator[grpc.Channel]:
    """A plaintext channel to the shared server."""
    ch = grpc.insecure_channel(
        server.target,
        options=[
            ("grpc.max_receive_message_length", 64 << 20),
            ("grpc.max_send_message_length", 64 << 20),
        ],
    )
    grpc.channel_ready_future(ch).result(timeout=10)
    yield ch
    ch.close()


@pytest.fixture(scope="session")
def stub(channel: grpc.Channel) -> pose_pb2_grpc.PoseServiceStub:
    """Raw PoseService stub on the shared channel."""
    return pose_pb2_grpc.PoseServiceStub(channel)


def manifest_trained() -> bool:
    """True when models/manifest.json says the networks were trained."""
    try:
        doc = json.loads((MODELS / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(doc.get("training", {}).get("trained", False))


# --- held-out photos --------------------------------------------------------------------


@dataclass(frozen=True)
class HeldOutPhoto:
    """A synthetic photo of a held-out (test split) mesh with its ground truth."""

    instance: str
    category: str
    rgb: np.ndarray  # (H, W, 3) uint8
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 pixels
    azimuth: float
    elevation: float
    tilt: float


def _heldout_index() -> tuple[Path, list[dict[str, Any]]]:
    root = REPO / "data" / "sweethome3d"
    if not (root / "index.json").is_file():
        from ispa_train.importer import import_sweethome3d

        import_sweethome3d(root, REPO / "data" / "cache")
    doc = json.loads((root / "index.json").read_text())
    return root, [e for e in doc["entries"] if e["split"] == "test"]


def _backgrounds() -> list[np.ndarray]:
    import skimage

    from ispa_train.synthesis import load_backgrounds

    return load_backgrounds([Path(skimage.__file__).parent / "data"])


def render_heldout(
    category: str, azimuth: float, elevation: float, tilt: float, seed: int, index: int = 0
) -> HeldOutPhoto:
    """Render a test-split mesh of ``category`` at a viewpoint, composited over a photo."""
    import trimesh

    from ispa_pose.geometry import Viewpoint
    from ispa_pose.meshes import to_scene
    from ispa_pose.rendering import TemplateRenderer
    from ispa_train.synthesis import synthesize

    root, entries = _heldout_index()
    entry = [e for e in entries if e["category"] == category][index]
    scene = to_scene(trimesh.load(str(root / entry["path"])))  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    with TemplateRenderer(scene, 256) as renderer:
        photo = synthesize(
            rng,
            renderer,
            _backgrounds(),
            Viewpoint(azimuth, elevation, tilt, 3.0),
            occlusion=0.0,
        )
    b = photo.box
    box = (max(0.0, b.x0), max(0.0, b.y0), min(256.0, b.x1), min(256.0, b.y1))
    return HeldOutPhoto(entry["id"], category, photo.full, box, azimuth, elevation, tilt)


@pytest.fixture(scope="session")
def heldout_chair() -> HeldOutPhoto:
    """A held-out chair at azimuth 35°, elevation 15°, tilt 0°."""
    return render_heldout("chair", 35.0, 15.0, 0.0, seed=3)
