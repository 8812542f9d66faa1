"""The client keeps its own copies of a few server facts (it may not import the server):
they must agree with the server's, value for value."""

from __future__ import annotations

import numpy as np
import pytest

from ispa_client import _transport
from ispa_client import angles as client
from ispa_client import localization as loc
from ispa_client.types import Viewpoint as ClientViewpoint
from ispa_pose import geometry as server
from ispa_pose.aligner import RENDER_ELEVATION_RANGE
from ispa_server import calls


def test_session_header() -> None:
    assert _transport.SESSION_HEADER == calls.SESSION_HEADER == "x-ispa-session"


def test_the_simulated_camera_stays_where_templates_are_rendered() -> None:
    assert loc.ELEVATION_LIMITS == RENDER_ELEVATION_RANGE


def _viewpoints(n: int, seed: int) -> list[tuple[float, float, float]]:
    rng = np.random.default_rng(seed)
    out = [(180.0, 0.0, -180.0), (-180.0, 90.0, 180.0), (0.0, -90.0, 0.0), (540.0, 10.0, -190.0)]
    out += [
        (float(a), float(e), float(t))
        for a, e, t in zip(
            rng.uniform(-400, 400, n), rng.uniform(-90, 90, n), rng.uniform(-200, 200, n),
            strict=True,
        )
    ]  # fmt: skip
    return out


@pytest.mark.parametrize("deg", [-540.0, -180.0, -179.9, 0.0, 180.0, 180.0 + 3e-14, 725.5])
def test_wrap_angle(deg: float) -> None:
    assert client.wrap_angle(deg) == server.wrap_angle(deg)


@pytest.mark.parametrize("symmetry", [0, 1, 2, 4])
def test_relative_delta_and_errors(symmetry: int) -> None:
    pts = _viewpoints(40, seed=symmetry)
    for a, b in zip(pts, pts[1:] + pts[:1], strict=True):
        ca, cb = ClientViewpoint(*a), ClientViewpoint(*b)
        sa, sb = server.Viewpoint(*a), server.Viewpoint(*b)
        assert client.relative_delta(ca, cb, symmetry) == pytest.approx(
            server.relative_delta(sa, sb, symmetry), abs=1e-9
        )
        assert client.geodesic_error_deg(ca, cb) == pytest.approx(
            server.geodesic_error_deg(sa, sb), abs=1e-6
        )
        assert client.symmetric_error_deg(ca, cb, symmetry) == pytest.approx(
            server.symmetric_error_deg(sa, sb, symmetry), abs=1e-6
        )
