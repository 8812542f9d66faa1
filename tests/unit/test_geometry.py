"""Properties of the viewpoint geometry shared by training and serving."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ispa_pose.geometry import (
    AZIMUTH_BINS,
    ELEVATION_BINS,
    TILT_BINS,
    MuLawBins,
    Viewpoint,
    acc_at,
    camera_center,
    camera_pose,
    geodesic_error_deg,
    med_err,
    rotation_matrix,
    symmetric_error_deg,
    viewpoint_from_rotation,
    wrap_angle,
)

# Derandomized so a run is reproducible; no example database so nothing is written.
PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=150)

# Geodesic errors go through arccos, which turns a 1e-16 rounding of the cosine into
# ~3e-6° near 0° and 180°; tolerances below sit well above that floor.
GEO_TOL = 1e-4

angle = st.floats(-180.0, 180.0, allow_nan=False)
wide_angle = st.floats(-1e4, 1e4, allow_nan=False)
elevation_any = st.floats(-90.0, 90.0, allow_nan=False)
elevation_regular = st.floats(-89.5, 89.5, allow_nan=False)
distance = st.floats(0.5, 10.0, allow_nan=False)
viewpoints = st.builds(Viewpoint, angle, elevation_any, angle, distance)
turns = st.integers(-3, 3)

ALL_BINS = pytest.mark.parametrize(
    "bins", [AZIMUTH_BINS, ELEVATION_BINS, TILT_BINS], ids=["azimuth", "elevation", "tilt"]
)


def angle_diff(a: float, b: float) -> float:
    """|a − b| on the circle, in degrees."""
    return abs(float(wrap_angle(a - b)))


# --- wrap_angle ---------------------------------------------------------------------------


@PROPERTY
@given(wide_angle)
@example(180.0)
@example(-180.0)
@example(540.0)
@example(-540.0)
@example(0.0)
@example(-0.0)
@example(math.nextafter(-180.0, -math.inf))
@example(math.nextafter(540.0, math.inf))
def test_wrap_angle_lands_in_half_open_interval(a: float) -> None:
    w = wrap_angle(a)
    assert isinstance(w, float)
    assert -180.0 < w <= 180.0
    # Same angle: differs from the input by a whole number of turns.
    turns_off = (a - w) / 360.0
    assert turns_off == pytest.approx(round(turns_off), abs=1e-9)


def test_wrap_angle_just_above_180_is_not_minus_180() -> None:
    # 180 + 1 ulp is the same direction as 180, which the interval (−180, 180] spells 180.
    assert wrap_angle(math.nextafter(180.0, math.inf)) > -180.0


def test_wrap_angle_fixed_points_and_boundaries() -> None:
    assert wrap_angle(180.0) == 180.0
    assert wrap_angle(-180.0) == 180.0
    assert wrap_angle(540.0) == 180.0
    assert wrap_angle(360.0) == 0.0
    assert wrap_angle(181.0) == pytest.approx(-179.0)
    assert wrap_angle(-181.0) == pytest.approx(179.0)
    assert wrap_angle(725.0) == pytest.approx(5.0)


def test_wrap_angle_array_keeps_shape() -> None:
    out = wrap_angle(np.array([[-540.0, 190.0], [0.0, 359.0]]))
    assert isinstance(out, np.ndarray)
    assert out.shape == (2, 2)
    np.testing.assert_allclose(out, [[180.0, -170.0], [0.0, -1.0]])


def test_wrap_around_at_180_179_and_minus_179_are_2_degrees_apart() -> None:
    assert angle_diff(179.0, -179.0) == pytest.approx(2.0)
    assert angle_diff(-179.0, 179.0) == pytest.approx(2.0)
    a = Viewpoint(179.0, 10.0, 0.0)
    b = Viewpoint(-179.0, 10.0, 0.0)
    assert geodesic_error_deg(a, b) == pytest.approx(2.0, abs=GEO_TOL)
    assert Viewpoint(179.0, 0.0).moved((2.0, 0.0, 0.0)).azimuth == pytest.approx(-179.0)


def test_viewpoint_wrapped_clips_elevation_and_keeps_distance() -> None:
    vp = Viewpoint(370.0, 120.0, -190.0, 3.5).wrapped()
    assert vp == Viewpoint(pytest.approx(10.0), 90.0, pytest.approx(170.0), 3.5)
    np.testing.assert_allclose(vp.angles(), [10.0, 90.0, 170.0])


# --- rotation matrices ----------------------------------------------------------------------


@PROPERTY
@given(viewpoints)
def test_rotation_is_orthonormal_with_det_one(vp: Viewpoint) -> None:
    r = rotation_matrix(vp)
    assert r.shape == (3, 3)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


@PROPERTY
@given(angle, elevation_regular, angle, distance)
@example(0.0, 0.0, 0.0, 2.2)
@example(180.0, 89.5, -180.0, 2.2)
@example(-180.0, -89.5, 180.0, 2.2)
def test_viewpoint_rotation_round_trip(az: float, el: float, tilt: float, d: float) -> None:
    back = viewpoint_from_rotation(rotation_matrix(Viewpoint(az, el, tilt, d)), distance=d)
    assert angle_diff(back.azimuth, az) < 1e-6
    assert back.elevation == pytest.approx(el, abs=1e-6)
    assert angle_diff(back.tilt, tilt) < 1e-6
    assert back.distance == d
    assert -180.0 < back.azimuth <= 180.0
    assert -180.0 < back.tilt <= 180.0


@PROPERTY
@given(viewpoints)
@example(Viewpoint(30.0, 90.0, 40.0))
@example(Viewpoint(30.0, -90.0, 40.0))
@example(Viewpoint(30.0, 90.0 - 1e-8, 40.0))
def test_viewpoint_from_rotation_reproduces_the_rotation_even_at_the_poles(vp: Viewpoint) -> None:
    # At |φ| = 90° θ and ψ are not separable, but the recovered viewpoint must still
    # describe the same camera rotation.
    r = rotation_matrix(vp)
    assert geodesic_error_deg(rotation_matrix(viewpoint_from_rotation(r)), r) < GEO_TOL


# --- geodesic error ----------------------------------------------------------------------


@PROPERTY
@given(viewpoints, viewpoints)
def test_geodesic_error_is_symmetric_and_bounded(a: Viewpoint, b: Viewpoint) -> None:
    e = geodesic_error_deg(a, b)
    assert 0.0 <= e <= 180.0
    assert e == pytest.approx(geodesic_error_deg(b, a), abs=GEO_TOL)


@PROPERTY
@given(viewpoints)
def test_geodesic_error_is_zero_on_itself(vp: Viewpoint) -> None:
    assert geodesic_error_deg(vp, vp) < GEO_TOL
    assert geodesic_error_deg(rotation_matrix(vp), vp) < GEO_TOL


@PROPERTY
@given(viewpoints, viewpoints, viewpoints)
def test_geodesic_error_triangle_inequality(a: Viewpoint, b: Viewpoint, c: Viewpoint) -> None:
    ab, bc, ac = geodesic_error_deg(a, b), geodesic_error_deg(b, c), geodesic_error_deg(a, c)
    assert ac <= ab + bc + GEO_TOL


@PROPERTY
@given(viewpoints, viewpoints, turns, turns)
def test_geodesic_error_invariant_to_whole_turns(
    a: Viewpoint, b: Viewpoint, k_az: int, k_tilt: int
) -> None:
    shifted = Viewpoint(a.azimuth + 360.0 * k_az, a.elevation, a.tilt + 360.0 * k_tilt)
    assert geodesic_error_deg(a, shifted) < GEO_TOL
    assert geodesic_error_deg(shifted, b) == pytest.approx(geodesic_error_deg(a, b), abs=GEO_TOL)


@PROPERTY
@given(viewpoints, angle)
def test_pure_azimuth_change_costs_exactly_its_angle(vp: Viewpoint, delta: float) -> None:
    # R = A·Rz(−θ), so R₁ᵀR₂ = Rz(θ₁ − θ₂) whatever φ and ψ are.
    other = Viewpoint(vp.azimuth + delta, vp.elevation, vp.tilt)
    assert geodesic_error_deg(vp, other) == pytest.approx(abs(delta), abs=GEO_TOL)


@PROPERTY
@given(angle, elevation_any, angle, angle)
def test_pure_tilt_change_costs_exactly_its_angle(
    az: float, el: float, tilt: float, delta: float
) -> None:
    a, b = Viewpoint(az, el, tilt), Viewpoint(az, el, tilt + delta)
    assert geodesic_error_deg(a, b) == pytest.approx(abs(delta), abs=GEO_TOL)


def test_pure_elevation_change_costs_exactly_its_angle() -> None:
    assert geodesic_error_deg(Viewpoint(40.0, 10.0), Viewpoint(40.0, 35.0)) == pytest.approx(25.0)
    assert geodesic_error_deg(Viewpoint(0.0, -20.0), Viewpoint(0.0, 20.0)) == pytest.approx(40.0)


# --- camera centre and pose ----------------------------------------------------------------


@PROPERTY
@given(viewpoints)
def test_camera_centre_is_the_pose_translation_at_the_given_distance(vp: Viewpoint) -> None:
    c = camera_center(vp)
    pose = camera_pose(vp)
    np.testing.assert_allclose(pose[:3, 3], c, atol=1e-12)
    np.testing.assert_array_equal(pose[3], [0.0, 0.0, 0.0, 1.0])
    assert np.linalg.norm(c) == pytest.approx(vp.distance, rel=1e-12)
    # The world-to-camera extrinsic [R | t] is the pose's inverse: t = −R·C, C = −Rᵀ·t.
    ext = np.linalg.inv(pose)
    np.testing.assert_allclose(ext[:3, :3], rotation_matrix(vp), atol=1e-12)
    np.testing.assert_allclose(-ext[:3, :3].T @ ext[:3, 3], c, atol=1e-9)


@PROPERTY
@given(viewpoints)
def test_camera_looks_at_the_origin(vp: Viewpoint) -> None:
    pose = camera_pose(vp)
    forward = -pose[:3, 2]  # OpenGL camera looks down its −z axis
    to_origin = -pose[:3, 3] / np.linalg.norm(pose[:3, 3])
    np.testing.assert_allclose(forward, to_origin, atol=1e-9)


@PROPERTY
@given(angle, st.floats(-89.0, 89.0), distance)
def test_camera_is_upright_without_tilt(az: float, el: float, d: float) -> None:
    pose = camera_pose(Viewpoint(az, el, 0.0, d))
    assert pose[2, 1] > 0.0  # camera up has a component along world +z
    assert pose[2, 0] == pytest.approx(0.0, abs=1e-12)  # camera right stays horizontal


def test_camera_centre_at_known_viewpoints() -> None:
    np.testing.assert_allclose(camera_center(Viewpoint(0.0, 0.0, 0.0, 2.0)), [0, -2, 0], atol=1e-12)
    np.testing.assert_allclose(camera_center(Viewpoint(0.0, 90.0, 0.0, 2.0)), [0, 0, 2], atol=1e-12)
    np.testing.assert_allclose(camera_center(Viewpoint(90.0, 0.0, 0.0, 2.0)), [2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(
        camera_center(Viewpoint(180.0, 0.0, 0.0, 2.0)), [0, 2, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        camera_center(Viewpoint(37.0, 90.0, 12.0, 3.0)), [0, 0, 3], atol=1e-12
    )


def test_front_view_axes() -> None:
    # θ = φ = ψ = 0: camera on −y looking at +y, image right = +x, image up = +z.
    pose = camera_pose(Viewpoint(0.0, 0.0, 0.0, 2.2))
    np.testing.assert_allclose(pose[:3, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 2], [0, -1, 0], atol=1e-12)


# --- μ-law bins ----------------------------------------------------------------------------


def test_reference_bin_configurations() -> None:
    assert (AZIMUTH_BINS.n, AZIMUTH_BINS.mu, AZIMUTH_BINS.range_deg) == (90, 20.0, 180.0)
    assert AZIMUTH_BINS.circular
    for b in (ELEVATION_BINS, TILT_BINS):
        assert (b.n, b.mu, b.range_deg, b.circular) == (20, 10.0, 45.0, False)


@ALL_BINS
@PROPERTY
@given(x=st.floats(-1.0, 1.0))
def test_compress_and_expand_are_inverse(bins: MuLawBins, x: float) -> None:
    delta = x * bins.range_deg
    assert float(bins.expand(bins.compress(delta))) == pytest.approx(delta, rel=1e-9, abs=1e-9)
    assert float(bins.compress(bins.expand(x))) == pytest.approx(x, rel=1e-9, abs=1e-12)
    assert -1.0 <= float(bins.compress(delta)) <= 1.0


@ALL_BINS
def test_compress_clips_and_is_odd(bins: MuLawBins) -> None:
    r = bins.range_deg
    assert float(bins.compress(3 * r)) == 1.0
    assert float(bins.compress(-3 * r)) == -1.0
    assert float(bins.compress(0.0)) == 0.0
    x = np.linspace(0, r, 17)
    np.testing.assert_allclose(bins.compress(-x), -bins.compress(x))


@ALL_BINS
@PROPERTY
@given(a=st.floats(-400.0, 400.0), b=st.floats(-400.0, 400.0))
def test_encode_is_monotone_and_in_range(bins: MuLawBins, a: float, b: float) -> None:
    lo, hi = sorted((a, b))
    i, j = int(bins.encode(lo)), int(bins.encode(hi))
    assert 0 <= i <= j < bins.n


@ALL_BINS
def test_encode_reaches_every_class_in_order(bins: MuLawBins) -> None:
    x = np.linspace(-bins.range_deg, bins.range_deg, 20001)
    idx = bins.encode(x)
    assert idx.dtype == np.int64
    assert np.all(np.diff(idx) >= 0)
    np.testing.assert_array_equal(np.unique(idx), np.arange(bins.n))


@ALL_BINS
@PROPERTY
@given(x=st.floats(-1.0, 1.0))
def test_decode_of_encode_is_within_half_a_bin(bins: MuLawBins, x: float) -> None:
    delta = x * bins.range_deg
    k = bins.encode(delta)
    back = bins.decode(k)
    # Classes are equal in μ-law space: width 2/n, so half a class is 1/n.
    assert abs(float(bins.compress(back)) - float(bins.compress(delta))) <= 1.0 / bins.n + 1e-12
    # ... and in degrees the centre lies inside the class the angle fell in.
    edges = bins.expand(np.linspace(-1.0, 1.0, bins.n + 1))
    assert edges[k] - 1e-9 <= delta <= edges[k + 1] + 1e-9
    assert edges[k] <= back <= edges[k + 1]
    assert int(bins.encode(back)) == int(k)


@ALL_BINS
def test_bins_are_finer_near_zero_than_near_the_range(bins: MuLawBins) -> None:
    widths = np.diff(bins.expand(np.linspace(-1.0, 1.0, bins.n + 1)))
    assert widths.sum() == pytest.approx(2 * bins.range_deg)
    np.testing.assert_allclose(widths, widths[::-1], rtol=1e-9)  # symmetric about 0
    outer_half = widths[bins.n // 2 :]
    assert np.all(np.diff(outer_half) > 0)  # grow monotonically away from 0
    assert widths[bins.n // 2] * 5 < widths[-1]
    centres = bins.centers_deg()
    assert centres.shape == (bins.n,)
    assert np.all(np.diff(centres) > 0)


@ALL_BINS
@PROPERTY
@given(x=st.floats(-1.0, 1.0))
def test_soft_labels_sum_to_one_and_peak_at_the_true_class(bins: MuLawBins, x: float) -> None:
    delta = x * bins.range_deg
    w = bins.soft_labels(delta)
    assert w.shape == (bins.n,)
    assert w.dtype == np.float32
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-5)
    assert np.all(w > 0)
    k = int(bins.encode(delta))
    assert int(np.argmax(w)) == k
    assert np.sum(w == w.max()) == 1


def test_soft_labels_batch_shape() -> None:
    w = ELEVATION_BINS.soft_labels(np.array([[-10.0, 0.0, 3.0]]))
    assert w.shape == (1, 3, ELEVATION_BINS.n)
    np.testing.assert_allclose(w.sum(axis=-1), 1.0, atol=1e-5)


@PROPERTY
@given(x=st.floats(-1.0, 1.0))
def test_azimuth_soft_labels_are_symmetric_around_the_true_class_on_the_circle(x: float) -> None:
    bins = AZIMUTH_BINS
    w = bins.soft_labels(x * bins.range_deg)
    k = int(bins.encode(x * bins.range_deg))
    n = bins.n
    for off in range(1, n // 2):
        assert w[(k + off) % n] == pytest.approx(w[(k - off) % n])


def test_azimuth_soft_labels_wrap_end_classes_are_neighbours() -> None:
    bins = AZIMUTH_BINS
    n = bins.n
    top = bins.soft_labels(179.9)
    assert int(np.argmax(top)) == n - 1
    assert top[0] == pytest.approx(top[n - 2])  # class 0 is one class away from n − 1
    assert top[0] > top[n - 3]
    bottom = bins.soft_labels(-179.9)
    assert int(np.argmax(bottom)) == 0
    assert bottom[n - 1] == pytest.approx(bottom[1])
    assert bottom[n - 1] > bottom[2]


def test_linear_soft_labels_do_not_wrap() -> None:
    bins = ELEVATION_BINS
    top = bins.soft_labels(44.9)
    assert int(np.argmax(top)) == bins.n - 1
    assert top[0] < top[bins.n - 3]  # class 0 is n − 1 classes away, not one
    assert top[0] == pytest.approx(top.min())


@ALL_BINS
def test_decode_probs_of_one_hot_is_the_class_centre(bins: MuLawBins) -> None:
    eye = np.eye(bins.n)
    np.testing.assert_allclose(bins.decode_probs(eye), bins.centers_deg(), atol=1e-12)
    np.testing.assert_allclose(bins.decode(np.arange(bins.n)), bins.centers_deg())
    batch = eye[[3, 7]].reshape(1, 2, bins.n)
    assert bins.decode_probs(batch).shape == (1, 2)


@ALL_BINS
def test_decode_probs_interpolates_between_neighbours(bins: MuLawBins) -> None:
    k = bins.n // 2 + 2
    p = np.zeros(bins.n)
    p[k], p[k + 1] = 0.6, 0.4
    out = float(bins.decode_probs(p))
    c = bins.centers_deg()
    assert c[k] < out < c[k + 1]


# --- metrics -------------------------------------------------------------------------------


def test_med_err_on_known_arrays() -> None:
    assert med_err([3.0, 1.0, 2.0]) == 2.0
    assert med_err([1.0, 2.0, 3.0, 100.0]) == 2.5
    assert med_err(np.array([7.5])) == 7.5
    assert math.isnan(med_err([]))


def test_acc_at_on_known_arrays() -> None:
    errors = [5.0, 10.0, 20.0, 30.0, 45.0, 90.0]
    assert acc_at(errors, 30.0) == pytest.approx(3 / 6)  # strictly below: 30 misses
    assert acc_at(errors, 30.0 + 1e-9) == pytest.approx(4 / 6)
    assert acc_at(errors, np.degrees(np.pi / 6)) == pytest.approx(3 / 6)
    assert acc_at(errors, np.degrees(np.pi / 12)) == pytest.approx(2 / 6)
    assert acc_at(errors, 0.0) == 0.0
    assert acc_at(errors, 1000.0) == 1.0
    assert math.isnan(acc_at([], 30.0))


# --- symmetric error -----------------------------------------------------------------------


@PROPERTY
@given(angle, st.floats(-80.0, 80.0), st.floats(-30.0, 30.0))
def test_two_fold_symmetry_forgives_a_half_turn(az: float, el: float, tilt: float) -> None:
    truth = Viewpoint(az, el, tilt)
    flipped = Viewpoint(az + 180.0, el, tilt)
    assert symmetric_error_deg(flipped, truth, 2) < GEO_TOL
    assert symmetric_error_deg(flipped, truth, 1) == pytest.approx(180.0, abs=GEO_TOL)
    assert symmetric_error_deg(flipped, truth, 4) < GEO_TOL
    quarter = Viewpoint(az + 90.0, el, tilt)
    assert symmetric_error_deg(quarter, truth, 2) == pytest.approx(90.0, abs=GEO_TOL)
    assert symmetric_error_deg(quarter, truth, 4) < GEO_TOL


@PROPERTY
@given(viewpoints, viewpoints)
def test_symmetric_error_never_exceeds_the_plain_error(a: Viewpoint, b: Viewpoint) -> None:
    plain = geodesic_error_deg(a, b)
    assert symmetric_error_deg(a, b, 1) == pytest.approx(plain, abs=GEO_TOL)
    for order in (0, 2, 4):
        assert symmetric_error_deg(a, b, order) <= plain + GEO_TOL


@PROPERTY
@given(angle, st.floats(-80.0, 80.0), angle)
def test_continuous_symmetry_forgives_any_azimuth(az: float, el: float, delta: float) -> None:
    truth = Viewpoint(az, el, 5.0)
    pred = Viewpoint(az + delta, el, 5.0)
    assert symmetric_error_deg(pred, truth, 0) <= 2.5 + GEO_TOL  # 72 steps of 5°


def test_coarse_bins_classes_and_centres_agree() -> None:
    from ispa_pose.geometry import COARSE_BINS

    b = COARSE_BINS
    np.testing.assert_allclose(b.elevation_centers, [-5, 5, 15, 25, 35, 45, 60])
    az, el = b.classes(np.array([-180.0, -157.6, 0.0, 179.9]), np.array([-20.0, 0.0, 49.9, 80.0]))
    assert az.tolist() == [0, 0, 8, 15]
    assert el.tolist() == [0, 1, 5, 6]  # outside the edges: the first or last band
    centres = np.array([b.azimuth_center(i) for i in range(b.azimuth_bins)])
    assert b.classes(centres, np.zeros(b.azimuth_bins))[0].tolist() == list(range(b.azimuth_bins))


def _pascal_project_3d(
    x3d: np.ndarray, az: float, el: float, theta: float, d: float, f: float
) -> np.ndarray:
    """PASCAL3D+'s ``project_3d.m`` transcribed (viewport 1, principal point 0), image y down."""
    a, e, th = np.radians([az, el, theta])
    c = d * np.array([np.cos(e) * np.sin(a), -np.cos(e) * np.cos(a), np.sin(e)])
    a, e = -a, -(np.pi / 2 - e)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    r = rx @ rz
    p = np.diag([f, f, -1.0]) @ np.hstack([r, -(r @ c)[:, None]])
    x = p @ np.vstack([x3d.T, np.ones(len(x3d))])
    x = x[:2] / x[2]
    r2d = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    x = (r2d @ x).T
    x[:, 1] *= -1
    return x


def _our_projection(x3d: np.ndarray, vp: Viewpoint, f: float) -> np.ndarray:
    """Pinhole projection with our world-to-camera rotation (OpenGL camera), image y down."""
    pose = camera_pose(vp)
    cam = (x3d - pose[:3, 3]) @ pose[:3, :3]
    z = -cam[:, 2]
    return np.stack([f * cam[:, 0] / z, -f * cam[:, 1] / z], axis=1)


@PROPERTY
@given(
    st.floats(-180, 180), st.floats(-30, 70), st.floats(-40, 40).filter(lambda t: abs(t) > 2),
    st.floats(2.0, 6.0),
)  # fmt: skip
def test_tilt_has_pascal3ds_sign(az: float, el: float, tilt: float, d: float) -> None:
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 3))
    ours = _our_projection(pts, Viewpoint(az, el, tilt, d), 100.0)
    assert np.allclose(ours, _pascal_project_3d(pts, az, el, tilt, d, 100.0), atol=1e-6)
    # The old convention, Rz(−ψ), is PASCAL3D+'s with the opposite tilt: not ours any more.
    assert not np.allclose(ours, _pascal_project_3d(pts, az, el, -tilt, d, 100.0), atol=1e-3)


def test_positive_tilt_turns_the_image_counter_clockwise() -> None:
    # A point to the right of the centre moves up (image y decreases) under a positive tilt.
    p = np.array([[0.3, 0.0, 0.0]])  # +x is to the right in the front view
    u0 = _our_projection(p, Viewpoint(0.0, 0.0, 0.0, 3.0), 100.0)[0]
    u1 = _our_projection(p, Viewpoint(0.0, 0.0, 20.0, 3.0), 100.0)[0]
    assert u0[0] > 0 and abs(u0[1]) < 1e-9
    assert u1[1] < -1.0  # up on screen


def test_distance_for_fov_keeps_the_apparent_size() -> None:
    from ispa_pose.geometry import YFOV_DEG, distance_for_fov

    assert distance_for_fov(3.0, YFOV_DEG) == 3.0
    d = distance_for_fov(3.0, 55.0)
    # A sphere of radius r at distance d spans 2·atan(r/d) of a frame of the lens's fov.
    r = 0.1
    span = lambda dist, fov: np.tan(np.arcsin(r / dist)) / np.tan(np.radians(fov) / 2)  # noqa: E731
    assert span(d, 55.0) == pytest.approx(span(3.0, YFOV_DEG), rel=0.01)
    assert d < 1.6


@ALL_BINS
def test_negated_probabilities_decode_to_the_negated_difference(bins: MuLawBins) -> None:
    np.testing.assert_allclose(bins.centers_deg(), -bins.centers_deg()[::-1], atol=1e-9)
    rng = np.random.default_rng(0)
    for peak in (bins.n // 2 - 3, bins.n // 2, bins.n // 2 + 1, 2):  # away from the ±r ends
        p = rng.uniform(0.0, 0.2, bins.n)
        p[peak] = 1.0
        assert float(bins.decode_probs(bins.negated(p))) == pytest.approx(
            -float(bins.decode_probs(p)), abs=1e-9
        )
