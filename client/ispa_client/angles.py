"""The little angle arithmetic a camera needs, without the server.

The client may not import ``ispa_server`` (its install is grpc + numpy), so the few
viewpoint functions the camera-side localization uses (:mod:`ispa_client.localization`)
live here, in the server's convention (``ispa_pose.geometry``, the PASCAL3D+ frame):
world-to-camera ``R = Rz(ψ)·Rx(φ − 90°)·Rz(−θ)``.  ``tests/unit/test_client_surface.py``
checks that every function here agrees with its server twin.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

Move = tuple[float, float, float]
"""(Δθ, Δφ, Δψ) degrees."""


class Angles(Protocol):
    """Anything with azimuth, elevation and tilt in degrees (client or server Viewpoint)."""

    @property
    def azimuth(self) -> float: ...
    @property
    def elevation(self) -> float: ...
    @property
    def tilt(self) -> float: ...


def wrap_angle(deg: float) -> float:
    """An angle in degrees wrapped to (−180, 180]."""
    w = 180.0 - float(np.mod(180.0 - float(deg), 360.0))
    return w + 360.0 if w <= -180.0 else w


def wrap_period(deg: np.ndarray | float, period: float) -> np.ndarray:
    """Angles wrapped to [−period/2, period/2)."""
    return (np.asarray(deg, dtype=np.float64) + period / 2) % period - period / 2


def relative_delta(frame: Angles, reference: Angles, symmetry: int) -> Move:
    """reference − frame per axis, wrapped; azimuth modulo 360°/n for symmetric templates."""
    d_az = wrap_angle(reference.azimuth - frame.azimuth)
    if symmetry == 0:
        d_az = 0.0
    elif symmetry > 1:
        period = 360.0 / symmetry
        d_az = d_az - period * round(d_az / period)
        if d_az <= -period / 2:
            d_az += period
    return (
        d_az,
        float(reference.elevation - frame.elevation),
        wrap_angle(reference.tilt - frame.tilt),
    )


def _rotation(azimuth: float, elevation: float, tilt: float) -> np.ndarray:
    th, ph, ps = np.deg2rad([azimuth, elevation, tilt])

    def rz(a: float) -> np.ndarray:
        return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1.0]])

    c, s = np.cos(ph - np.pi / 2), np.sin(ph - np.pi / 2)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return rz(ps) @ rx @ rz(-th)


def geodesic_error_deg(a: Angles, b: Angles) -> float:
    """Geodesic distance between the two viewpoints' rotations, degrees."""
    ra = _rotation(a.azimuth, a.elevation, a.tilt)
    rb = _rotation(b.azimuth, b.elevation, b.tilt)
    cos = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def symmetric_error_deg(pred: Angles, truth: Angles, symmetry: int) -> float:
    """Geodesic error modulo the template's n-fold symmetry about +z (0 = continuous)."""
    order = 72 if symmetry == 0 else max(1, int(symmetry))
    ra = _rotation(pred.azimuth, pred.elevation, pred.tilt)
    best = 180.0
    for k in range(order):
        rb = _rotation(truth.azimuth + 360.0 * k / order, truth.elevation, truth.tilt)
        cos = (np.trace(ra.T @ rb) - 1.0) / 2.0
        best = min(best, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
    return best
