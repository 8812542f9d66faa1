"""Viewpoint geometry shared by training and serving (pure numpy).

Conventions (PASCAL3D+, see DESIGN.md):

* Object frame: +z up, the object's front faces −y.
* A viewpoint is (azimuth θ, elevation φ, tilt ψ) in degrees plus a distance d.
  The camera centre is ``d·(cos φ sin θ, −cos φ cos θ, sin φ)``, looking at the
  origin; θ = 0, φ = 0 sees the front.  Tilt is the in-plane rotation.
* The world-to-camera rotation is ``R = Rz(ψ)·Rx(−(90°−φ))·Rz(−θ)``, PASCAL3D+'s
  ``project_3d.m``: a positive tilt turns the object counter-clockwise on screen.
  The camera frame is OpenGL's: x right, y up, the camera looks down −z.
* Azimuth and tilt are wrapped to (−180, 180].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_DISTANCE = 2.2
"""Camera distance in template units (templates are scaled to a unit bounding-box diagonal)."""


def wrap_angle(deg: float | np.ndarray) -> np.ndarray | float:
    """Wrap angles in degrees to (−180, 180].

    Parameters
    ----------
    deg : float or (n,) float
        Angles in degrees.

    Returns
    -------
    float or (n,) float
        The same angles in (−180, 180].
    """
    a = np.asarray(deg, dtype=np.float64)
    w = 180.0 - np.mod(180.0 - a, 360.0)
    # Rounding can land just past the open end (wrap_angle(180 + 3e-14) → −180).
    w = np.where(w <= -180.0, w + 360.0, w)
    if np.ndim(w) == 0:
        return float(w)
    return w


@dataclass(frozen=True)
class Viewpoint:
    """A camera viewpoint on an object in the PASCAL3D+ convention.

    Attributes
    ----------
    azimuth : float
        θ in degrees, (−180, 180]; 0 sees the object's front (camera on −y).
    elevation : float
        φ in degrees, [−90, 90]; positive looks down on the object.
    tilt : float
        ψ in degrees, (−180, 180]; in-plane rotation of the camera.
    distance : float
        Camera distance from the origin in template units.
    """

    azimuth: float
    elevation: float
    tilt: float = 0.0
    distance: float = DEFAULT_DISTANCE

    def wrapped(self) -> Viewpoint:
        """Return this viewpoint with azimuth and tilt wrapped and elevation clipped."""
        return Viewpoint(
            float(wrap_angle(self.azimuth)),
            float(np.clip(self.elevation, -90.0, 90.0)),
            float(wrap_angle(self.tilt)),
            self.distance,
        )

    def mirrored(self) -> Viewpoint:
        """The viewpoint whose view is this one's mirror image, for an object symmetric
        about its left-right plane (x = 0): (θ, φ, ψ) → (−θ, φ, −ψ)."""
        return Viewpoint(
            float(wrap_angle(-self.azimuth)), self.elevation, float(wrap_angle(-self.tilt)),
            self.distance,
        ).wrapped()  # fmt: skip

    def moved(self, delta: Sequence[float]) -> Viewpoint:
        """Return ``self + delta`` (Δθ, Δφ, Δψ in degrees), wrapped."""
        return Viewpoint(
            self.azimuth + float(delta[0]),
            self.elevation + float(delta[1]),
            self.tilt + float(delta[2]),
            self.distance,
        ).wrapped()

    def angles(self) -> np.ndarray:
        """(3,) float64 array of (azimuth, elevation, tilt) in degrees."""
        return np.array([self.azimuth, self.elevation, self.tilt], dtype=np.float64)


def _rz(rad: float) -> np.ndarray:
    c, s = np.cos(rad), np.sin(rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(rad: float) -> np.ndarray:
    c, s = np.cos(rad), np.sin(rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_matrix(vp: Viewpoint) -> np.ndarray:
    """World-to-camera rotation of a viewpoint.

    Returns
    -------
    (3, 3) float64
        ``R = Rz(ψ)·Rx(−(90°−φ))·Rz(−θ)``: PASCAL3D+'s convention, a positive tilt
        turns the object counter-clockwise on screen.
    """
    th, ph, ps = np.deg2rad([vp.azimuth, vp.elevation, vp.tilt])
    return _rz(ps) @ _rx(-(np.pi / 2 - ph)) @ _rz(-th)


def viewpoint_from_rotation(rot: np.ndarray, distance: float = DEFAULT_DISTANCE) -> Viewpoint:
    """Invert :func:`rotation_matrix`.

    Parameters
    ----------
    rot : (3, 3) float
        World-to-camera rotation.
    distance : float
        Distance to attach to the result.

    Returns
    -------
    Viewpoint
        With azimuth and tilt in (−180, 180].  At elevation ±90° azimuth and tilt
        are not separable; all of the in-plane angle is then put into the azimuth.
    """
    r = np.asarray(rot, dtype=np.float64)
    # The camera's viewing axis in world coordinates is the third row of R (the
    # camera looks down −z, so the camera sits along +row 3).
    c = r[2]
    elevation = np.degrees(np.arcsin(np.clip(c[2], -1.0, 1.0)))
    if np.hypot(c[0], c[1]) < 1e-9:
        # Gimbal lock: R = Rz(ψ)·Rx(0 or π)·Rz(−θ) depends on θ ± ψ only.
        tilt = 0.0
        azimuth = np.degrees(np.arctan2(r[0, 1], r[0, 0]))
    else:
        azimuth = np.degrees(np.arctan2(c[0], -c[1]))
        # Row 3 of R fixes θ and φ; the first column of R·baseᵀ = Rz(ψ) gives ψ.
        base = _rx(-(np.pi / 2 - np.radians(elevation))) @ _rz(-np.radians(azimuth))
        rz = r @ base.T
        tilt = np.degrees(np.arctan2(rz[1, 0], rz[0, 0]))
    return Viewpoint(azimuth, elevation, tilt, distance).wrapped()


YFOV_DEG = 30.0
"""Vertical field of view: a unit-diagonal object at distance 2.2 fills ~85% of the frame.
Templates are always rendered so; synthetic photos may take another (a phone's is ~50°)."""


def distance_for_fov(distance: float, yfov_deg: float) -> float:
    """The distance at which an object looks as large under ``yfov_deg`` as it does at
    ``distance`` under :data:`YFOV_DEG` (a wider lens, closer: stronger perspective)."""
    return distance * np.tan(np.radians(YFOV_DEG) / 2.0) / np.tan(np.radians(yfov_deg) / 2.0)


def camera_center(vp: Viewpoint) -> np.ndarray:
    """Camera centre in object coordinates, (3,) float64: d·(cos φ sin θ, −cos φ cos θ, sin φ)."""
    th, ph = np.deg2rad([vp.azimuth, vp.elevation])
    return vp.distance * np.array([np.cos(ph) * np.sin(th), -np.cos(ph) * np.cos(th), np.sin(ph)])


def camera_pose(vp: Viewpoint) -> np.ndarray:
    """Camera-to-world 4×4 pose (OpenGL camera axes), as pyrender expects.

    Returns
    -------
    (4, 4) float64
        ``[[Rᵀ, C], [0, 1]]`` with R from :func:`rotation_matrix` and C from
        :func:`camera_center`.
    """
    pose = np.eye(4)
    pose[:3, :3] = rotation_matrix(vp).T
    pose[:3, 3] = camera_center(vp)
    return pose


def intrinsics(size: int, yfov_deg: float = YFOV_DEG) -> np.ndarray:
    """(3, 3) pinhole intrinsics of a square ``size``² render (pixels, y down)."""
    f = size / 2.0 / np.tan(np.radians(yfov_deg) / 2.0)
    return np.array([[f, 0.0, size / 2.0], [0.0, f, size / 2.0], [0.0, 0.0, 1.0]])


def backproject(
    depth: np.ndarray, vp: Viewpoint, yfov_deg: float = YFOV_DEG
) -> tuple[np.ndarray, np.ndarray]:
    """Object-frame 3D points of the pixels with depth > 0 (a render with field of view
    ``yfov_deg``).

    Returns
    -------
    points : (n, 3) float64
    mask : (H, W) bool
        Which pixels the points belong to (row-major order).
    """
    h, w = depth.shape
    k = intrinsics(w, yfov_deg)
    mask = depth > 0
    v, u = np.nonzero(mask)
    z = depth[mask].astype(np.float64)
    # Pixel centres; camera frame is OpenGL's (y up, looking down −z).
    x = (u + 0.5 - k[0, 2]) / k[0, 0] * z
    y = -(v + 0.5 - k[1, 2]) / k[1, 1] * z
    cam = np.stack([x, y, -z], axis=1)
    pose = camera_pose(vp)
    return cam @ pose[:3, :3].T + pose[:3, 3], mask


def project(points: np.ndarray, vp: Viewpoint, size: int, yfov_deg: float = YFOV_DEG) -> np.ndarray:
    """Project (n, 3) object-frame points to (n, 2) pixel coordinates (x right, y down)."""
    pose = camera_pose(vp)
    cam = (np.asarray(points, dtype=np.float64) - pose[:3, 3]) @ pose[:3, :3]
    k = intrinsics(size, yfov_deg)
    z = -cam[:, 2]
    u = k[0, 0] * cam[:, 0] / z + k[0, 2]
    v = -k[1, 1] * cam[:, 1] / z + k[1, 2]
    return np.stack([u, v], axis=1)


def geodesic_error_deg(a: Viewpoint | np.ndarray, b: Viewpoint | np.ndarray) -> float:
    """Geodesic distance ‖log(R₁ᵀR₂)‖_F/√2 between two rotations, in degrees.

    Parameters
    ----------
    a, b : Viewpoint or (3, 3) float
        Viewpoints (anything with azimuth, elevation and tilt, such as the client's
        ``Viewpoint``) or world-to-camera rotations.
    """
    ra = np.asarray(a, dtype=np.float64) if isinstance(a, np.ndarray) else rotation_matrix(a)
    rb = np.asarray(b, dtype=np.float64) if isinstance(b, np.ndarray) else rotation_matrix(b)
    cos = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def symmetric_error_deg(pred: Viewpoint, truth: Viewpoint, symmetry: int) -> float:
    """Geodesic error that forgives the template's rotational symmetry about +z.

    Parameters
    ----------
    symmetry : int
        Order of the symmetry about the vertical axis: 1 none, 2 for 180°, 4 for 90°;
        0 means continuous (a round table), approximated by 72 steps of 5°.
    """
    order = 72 if symmetry == 0 else max(1, int(symmetry))
    return min(
        geodesic_error_deg(
            pred, Viewpoint(truth.azimuth + 360.0 * k / order, truth.elevation, truth.tilt)
        )
        for k in range(order)
    )


def med_err(errors_deg: Sequence[float] | np.ndarray) -> float:
    """Median of geodesic errors in degrees (MedErr)."""
    e = np.asarray(errors_deg, dtype=np.float64)
    return float(np.median(e)) if e.size else float("nan")


def acc_at(errors_deg: Sequence[float] | np.ndarray, threshold_deg: float) -> float:
    """Share of errors strictly below a threshold in degrees (Acc_θ of Tulsiani & Malik)."""
    e = np.asarray(errors_deg, dtype=np.float64)
    return float(np.mean(e < threshold_deg)) if e.size else float("nan")


@dataclass(frozen=True)
class MuLawBins:
    """μ-law quantization of an angle difference into ``n`` classes.

    ``Bin(Δ) = sign(Δ)·ln(1+μ|Δ|/r)/ln(1+μ)`` maps Δ ∈ [−r, r] to [−1, 1], which is
    cut into ``n`` equal classes: fine bins near 0, coarse bins near ±r.

    Attributes
    ----------
    n : int
        Number of classes.
    mu : float
        μ of the μ-law curve.
    range_deg : float
        r, the largest |Δ| in degrees.
    circular : bool
        True when −r and r are the same angle (azimuth over ±180°), so the two
        end classes are neighbours in the soft labels.
    """

    n: int
    mu: float
    range_deg: float
    circular: bool = False

    def compress(self, delta_deg: np.ndarray | float) -> np.ndarray:
        """Δ in degrees → μ-law value in [−1, 1]."""
        x = np.clip(np.asarray(delta_deg, dtype=np.float64) / self.range_deg, -1.0, 1.0)
        return np.sign(x) * np.log1p(self.mu * np.abs(x)) / np.log1p(self.mu)

    def expand(self, b: np.ndarray | float) -> np.ndarray:
        """μ-law value in [−1, 1] → Δ in degrees (the inverse of :meth:`compress`)."""
        b = np.asarray(b, dtype=np.float64)
        return np.sign(b) * ((1.0 + self.mu) ** np.abs(b) - 1.0) / self.mu * self.range_deg

    def encode(self, delta_deg: np.ndarray | float) -> np.ndarray:
        """Δ in degrees → class index, int64 in [0, n)."""
        b = self.compress(delta_deg)
        idx = np.floor((b + 1.0) / 2.0 * self.n).astype(np.int64)
        return np.clip(idx, 0, self.n - 1)

    def centers_deg(self) -> np.ndarray:
        """(n,) float64: the angle difference each class stands for, in degrees."""
        b = (np.arange(self.n) + 0.5) / self.n * 2.0 - 1.0
        return self.expand(b)

    def negated(self, probs: np.ndarray) -> np.ndarray:
        """Probabilities over the classes of Δ → those of −Δ: the classes are symmetric
        about 0 (equal classes of [−1, 1] through an odd curve), so this reverses them."""
        return probs[..., ::-1]

    def decode(self, index: np.ndarray | int) -> np.ndarray:
        """Class index → Δ in degrees (the class centre)."""
        return self.centers_deg()[np.asarray(index, dtype=np.int64)]

    def decode_probs(self, probs: np.ndarray) -> np.ndarray:
        """Class probabilities → Δ in degrees.

        Takes the most likely class and averages the μ-law value over it and its two
        neighbours, weighted by their probabilities, for sub-bin resolution.

        Parameters
        ----------
        probs : (..., n) float
            Probabilities (or any non-negative scores) over the classes.

        Returns
        -------
        (...) float64
        """
        p = np.asarray(probs, dtype=np.float64)
        best = np.argmax(p, axis=-1)
        b_centers = (np.arange(self.n) + 0.5) / self.n * 2.0 - 1.0
        num = np.zeros(best.shape)
        den = np.zeros(best.shape)
        for off in (-1, 0, 1):
            j = best + off
            valid = (j >= 0) & (j < self.n)
            jj = np.clip(j, 0, self.n - 1)
            w = np.where(valid, np.take_along_axis(p, jj[..., None], axis=-1)[..., 0], 0.0)
            num += w * b_centers[jj]
            den += w
        b = np.where(den > 0, num / np.maximum(den, 1e-12), b_centers[best])
        return self.expand(b)

    def soft_labels(self, delta_deg: np.ndarray | float, sigma: float = 3.0) -> np.ndarray:
        """Geometric-structure-aware soft labels (Su et al. 2015).

        The true class gets the largest weight and neighbours ``k`` classes away get
        ``exp(−k/σ)``; weights sum to 1.

        Returns
        -------
        (..., n) float32
        """
        return soft_class_labels(self.encode(delta_deg), self.n, sigma, self.circular)


def soft_class_labels(
    index: np.ndarray | int, n: int, sigma: float, circular: bool = False
) -> np.ndarray:
    """Soft labels ``exp(−k/σ)`` around class ``index`` (k = class distance), normalized.

    Parameters
    ----------
    index : int or (...) int
        True classes.
    n : int
        Number of classes.
    sigma : float
        Decay in classes.
    circular : bool
        Class 0 and class n−1 are neighbours (angles that wrap).

    Returns
    -------
    (..., n) float32
    """
    k = np.arange(n)
    dist = np.abs(k - np.asarray(index)[..., None])
    if circular:
        dist = np.minimum(dist, n - dist)
    w = np.exp(-dist / sigma)
    return (w / w.sum(axis=-1, keepdims=True)).astype(np.float32)


AZIMUTH_BINS = MuLawBins(n=90, mu=20.0, range_deg=180.0, circular=True)
"""Reference code: 90 μ-law classes (μ = 20) over Δθ ∈ ±180°."""
ELEVATION_BINS = MuLawBins(n=20, mu=10.0, range_deg=45.0)
"""Reference code: 20 μ-law classes (μ = 10) over Δφ ∈ ±45°."""
TILT_BINS = MuLawBins(n=20, mu=10.0, range_deg=45.0)
"""Reference code: 20 μ-law classes (μ = 10) over Δψ ∈ ±45°."""


def relative_delta(
    frame: Viewpoint, reference: Viewpoint, symmetry: int
) -> tuple[float, float, float]:
    """reference − frame per axis, wrapped; azimuth modulo 360°/n for symmetric templates."""
    d_az = float(wrap_angle(reference.azimuth - frame.azimuth))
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
        float(wrap_angle(reference.tilt - frame.tilt)),
    )


@dataclass(frozen=True)
class CoarseBins:
    """CNN_G's classes: equal azimuth sectors from −180° and elevation bands.

    One definition for the training labels (:meth:`classes`) and the aligner's
    starting viewpoints (:meth:`azimuth_center`, :attr:`elevation_centers`).

    Attributes
    ----------
    azimuth_bins : int
        Sectors of 360°/n each, the first starting at −180°.
    elevation_edges : tuple of float
        Band edges in degrees; elevations outside fall in the first or last band.
    """

    azimuth_bins: int = 16
    elevation_edges: tuple[float, ...] = (-10.0, 0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 70.0)

    @property
    def elevation_bins(self) -> int:
        """Number of elevation bands."""
        return len(self.elevation_edges) - 1

    @property
    def azimuth_width(self) -> float:
        """Width of one azimuth sector, degrees."""
        return 360.0 / self.azimuth_bins

    @property
    def elevation_centers(self) -> np.ndarray:
        """(elevation_bins,) band centres, degrees."""
        e = np.asarray(self.elevation_edges, dtype=np.float64)
        return (e[:-1] + e[1:]) / 2

    def classes(self, az: np.ndarray, el: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth class, elevation class) of viewpoints, int arrays."""
        a = np.floor((np.asarray(az) + 180.0) / self.azimuth_width).astype(int) % self.azimuth_bins
        e = np.searchsorted(self.elevation_edges, np.asarray(el), side="right") - 1
        return a, np.clip(e, 0, self.elevation_bins - 1)

    def azimuth_center(self, i: int) -> float:
        """Centre of azimuth sector ``i`` in [−180°, 180°)."""
        return float(wrap_angle(-180.0 + self.azimuth_width * (i + 0.5)))


COARSE_BINS = CoarseBins()
"""CNN_G's 16 azimuth sectors of 22.5° and 7 elevation bands."""
