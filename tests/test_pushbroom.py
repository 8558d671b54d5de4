"""Pushbroom camera: closed forms, an independent line-by-line reference, round trips, finite differences.

Scenes (local ENU frame, metres; every camera flies north, kappa near +90 deg
so that image x points along track):

* IKONOS-like: 680 km above the scene origin, 7 km/s north with a curving
  (-7 m/s^2 vertical) orbit, f = 10 m, 14.7 um pixels (0.9996 m GSD at nadir),
  10,000 x 10,000 pixels, 1/7000 s lines; omega = +25 deg (forward looking)
  and -25 deg (backward looking), 3 deg roll, angular rates of 1e-4 rad/s.
* The same satellite looking straight down (quadratic EO, 18 parameters).
* A strongly pitched (omega = 50 deg) satellite view.
* Airborne (ADS40-like): 3 km, 70 m/s, f = 62.5 mm, 6.5 um pixels (0.31 m
  GSD), 12,000 detectors, 8,000 lines, cubic EO (K = 4), centre_row off the
  middle of the image.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from factors.pushbroom import (
    EO_ELEMENTS,
    IO_PARAMS,
    LinearArrayIO,
    PolynomialEO,
    PushbroomCamera,
    PushbroomError,
)
from factors.rotations import opk_matrix

# float64 floor of the satellite geometry: a 1 m pixel seen from 750 km is
# 1.5 urad, and rounding the 1e5-1e6 m coordinates (ulp ~1e-10 m) gives ~2e-10 px
ATOL_PX = 1e-9  # pixels
ATOL_M = 1e-6  # 1 micrometre
# finite differences: each projection carries ~2e-10 px of rounding; a central
# difference with step h then has noise ~FD_NOISE_PX / h (with margin), plus a
# truncation error relative to the derivative
FD_NOISE_PX = 1e-8  # pixels
FD_RTOL = 1e-6  # relative truncation of central differences at the steps below

H_SAT_M = 680e3
V_SAT_M_S = 7000.0
EPS_T = 4 * np.finfo(float).eps  # brentq's smallest relative tolerance


def satellite(pitch_deg, *, roll_deg=3.0, rates=True, io=None):
    """IKONOS-like camera pitched by omega = pitch_deg looking at the scene origin at t = 0."""
    om = np.radians(pitch_deg)
    io = io or LinearArrayIO(
        f_mm=10_000.0, y0_mm=0.02, pixel_size_mm=0.0147, n_cols=10_000, x_offset_mm=0.3, curvature_per_mm=2e-5
    )
    r = 1.0 if rates else 0.0
    eo = PolynomialEO.from_state(
        position_m=[300.0, -H_SAT_M * np.tan(om), H_SAT_M],
        opk_rad=[om, np.radians(roll_deg), np.pi / 2 + 0.01],
        velocity_m_s=[5.0, V_SAT_M_S, -20.0],
        opk_rate_rad_s=r * np.array([1e-4, -3e-4, 2e-4]),
        acceleration_m_s2=[0.0, -0.5, -7.0],  # -v^2 / (R + h): the orbit curves down
        opk_acceleration_rad_s2=r * np.array([1e-5, -1e-5, 1e-5]),
    )
    return PushbroomCamera(io, eo, line_period_s=1.0 / 7000.0, n_rows=10_000)


def airborne():
    """Cubic EO, 3 km, 70 m/s, 14 deg forward, with drift and attitude wobble."""
    om = 0.24
    coeffs = [
        [120.0, 0.8, -0.02, 3e-4],
        [-3000.0 * np.tan(om), 70.0, 0.05, -1e-3],
        [3000.0, 0.3, -0.01, 2e-4],
        [om, 2e-3, -1e-4, 3e-6],
        [0.01, -1.5e-3, 8e-5, -2e-6],
        [np.pi / 2 + 0.02, 1e-3, -5e-5, 1e-6],
    ]
    io = LinearArrayIO(
        f_mm=62.5, y0_mm=-0.01, pixel_size_mm=0.0065, n_cols=12_000, x_offset_mm=-0.5, curvature_per_mm=1e-4
    )
    gsd_m = 3000.0 * io.pixel_size_mm / io.f_mm
    return PushbroomCamera(io, PolynomialEO(coeffs), line_period_s=gsd_m / 70.0, n_rows=8000, centre_row=3000.0)


SCENES = {
    "forward": lambda: satellite(25.0),
    "backward": lambda: satellite(-25.0),
    "nadir_quadratic": lambda: satellite(0.0, roll_deg=0.0),
    "pitched_50deg": lambda: satellite(50.0),
    "airborne_cubic": airborne,
}
Z_RANGE_M = {"airborne_cubic": (-50.0, 100.0)}
DEFAULT_Z_RANGE_M = (-200.0, 1500.0)


@pytest.fixture(scope="module", params=sorted(SCENES))
def scene(request):
    return request.param, SCENES[request.param]()


# ---- the independent reference: one point, one time, straightforward code --


def ref_eo(cam, t):
    """Six EO elements at scalar t by numpy's own polynomial evaluation."""
    return np.array([np.polynomial.polynomial.polyval(t, c) for c in cam.eo.coeffs])


def ref_xy(cam, X, t):
    """Ideal image coordinates (mm) and depth p_img[2] (m) of X at time t."""
    e = ref_eo(cam, t)
    p = opk_matrix(*e[3:]) @ (np.asarray(X) - e[:3])
    x = -cam.io.f_mm * p[0] / p[2]
    y = cam.io.y0_mm - cam.io.f_mm * p[1] / p[2]
    return x, y, p[2]


def ref_project(cam, X):
    """(col, row) of one point: brentq on the line condition over the image's lines."""
    io = cam.io

    def g(t):
        x, y, _ = ref_xy(cam, X, t)
        return x - (io.x_offset_mm + io.curvature_per_mm * y**2)

    t_lo = (-0.5 - cam.centre_row) * cam.line_period_s
    t_hi = (cam.n_rows - 0.5 - cam.centre_row) * cam.line_period_s
    t = brentq(g, t_lo, t_hi, xtol=1e-16, rtol=EPS_T, maxiter=500)
    _, y, _ = ref_xy(cam, X, t)
    return (io.n_cols - 1) / 2 + y / io.pixel_size_mm, cam.centre_row + t / cam.line_period_s


def ref_localize(cam, col, row, z):
    """Ground point of one pixel on the plane Z = z: the detector's ray at the line's time."""
    io = cam.io
    t = (row - cam.centre_row) * cam.line_period_s
    e = ref_eo(cam, t)
    y = (col - (io.n_cols - 1) / 2) * io.pixel_size_mm
    v = np.array([io.x_offset_mm + io.curvature_per_mm * y**2, y - io.y0_mm, -io.f_mm])
    d = opk_matrix(*e[3:]).T @ v
    return e[:3] + (z - e[2]) / d[2] * d


def pixels_and_heights(cam, name, n, seed, frac=1.0):
    rng = np.random.default_rng(seed)
    half_c, half_r = frac * (cam.io.n_cols - 1) / 2, frac * (cam.n_rows - 1) / 2
    col = (cam.io.n_cols - 1) / 2 + rng.uniform(-half_c, half_c, n)
    row = (cam.n_rows - 1) / 2 + rng.uniform(-half_r, half_r, n)
    z = rng.uniform(*Z_RANGE_M.get(name, DEFAULT_Z_RANGE_M), n)
    return col, row, z


def ref_points(cam, col, row, z):
    return np.array([ref_localize(cam, c, r, h) for c, r, h in zip(col, row, z)])


# ---- closed form ----------------------------------------------------------


def test_straight_down_constant_attitude_closed_form():
    """kappa = 90 deg, no rates: p = (dY, -dX, dZ), so x = f dY / (H - Z) and y = y0 - f dX / (H - Z).

    The line condition x = x_det(y) with y independent of t puts the centre at
    Ys(t*) = Y - x_det(y) (H - Z) / f, a quadratic in t*.
    """
    io = LinearArrayIO(f_mm=10_000.0, y0_mm=0.05, pixel_size_mm=0.0147, n_cols=10_000,
                       x_offset_mm=0.4, curvature_per_mm=3e-5)
    y0_m, v, a = -1000.0, V_SAT_M_S, -0.8
    eo = PolynomialEO.from_state([250.0, y0_m, H_SAT_M], [0.0, 0.0, np.pi / 2], [0.0, v, 0.0],
                                 acceleration_m_s2=[0.0, a, 0.0])
    cam = PushbroomCamera(io, eo, 1.0 / 7000.0, 10_000)
    rng = np.random.default_rng(3)
    X = np.c_[rng.uniform(-4000, 4000, 50), rng.uniform(-4000, 2000, 50), rng.uniform(-300, 900, 50)]
    depth = H_SAT_M - X[:, 2]
    y = io.y0_mm - io.f_mm * (X[:, 0] - 250.0) / depth
    dy_m = X[:, 1] - (io.x_offset_mm + io.curvature_per_mm * y**2) * depth / io.f_mm - y0_m
    t = 2 * dy_m / (v + np.sqrt(v**2 + 2 * a * dy_m))  # root of y0 + v t + a t^2 / 2 = Y_target
    col, row = cam.project(X)
    np.testing.assert_allclose(col, (io.n_cols - 1) / 2 + y / io.pixel_size_mm, rtol=0, atol=ATOL_PX)
    np.testing.assert_allclose(row, cam.centre_row + t / cam.line_period_s, rtol=0, atol=ATOL_PX)


def test_principal_point_and_pixel_convention():
    """A nadir camera over a point: the principal point is imaged at col = (n - 1)/2 + y0/pixel, row = centre_row."""
    io = LinearArrayIO(f_mm=100.0, y0_mm=0.013, pixel_size_mm=0.01, n_cols=1001)
    eo = PolynomialEO.from_state([0.0, 0.0, 1000.0], [0.0, 0.0, np.pi / 2], [0.0, 50.0, 0.0])
    cam = PushbroomCamera(io, eo, 0.002, 2000, centre_row=700.0)
    col, row = cam.project([[0.0, 0.0, 0.0], [-10.0, 0.0, 0.0]])
    # y increases with col; kappa = 90 deg turns image y to -east (y = -f dX / (H - Z))
    np.testing.assert_allclose(col, [500.0 + 1.3, 500.0 + 1.3 + 100.0], atol=ATOL_PX)
    np.testing.assert_allclose(row, [700.0, 700.0], atol=ATOL_PX)


# ---- the line-by-line reference -------------------------------------------


def test_project_matches_line_by_line_reference(scene):
    name, cam = scene
    col, row, z = pixels_and_heights(cam, name, 25, seed=1)
    X = ref_points(cam, col, row, z)
    # off the pixels the points were built from, too: shift them in the plane
    X[1::2, :2] += np.random.default_rng(2).uniform(-30, 30, (X[1::2].shape[0], 2))
    ref = np.array([ref_project(cam, x) for x in X])
    got = np.stack(cam.project(X), axis=-1)
    np.testing.assert_allclose(got, ref, rtol=0, atol=ATOL_PX)
    # and the unshifted ones land on the pixel they came from
    np.testing.assert_allclose(got[0::2], np.c_[col, row][0::2], rtol=0, atol=ATOL_PX)


def test_localize_matches_reference_rays(scene):
    name, cam = scene
    col, row, z = pixels_and_heights(cam, name, 25, seed=4)
    np.testing.assert_allclose(cam.localize(col, row, z), ref_points(cam, col, row, z), rtol=0, atol=ATOL_M)


def test_fallback_alone_reproduces_the_reference(scene):
    """max_iter = 1: no point converges by Newton, all go through the scan and safeguarded Newton."""
    name, cam = scene
    col, row, z = pixels_and_heights(cam, name, 20, seed=5)
    X = ref_points(cam, col, row, z)
    res = cam.project(X, max_iter=1, full_output=True)
    assert np.all(res.status == 0)
    np.testing.assert_allclose(np.c_[res.col, res.row], np.c_[col, row], rtol=0, atol=ATOL_PX)


# ---- round trips ----------------------------------------------------------


def test_round_trips(scene):
    name, cam = scene
    col, row, z = pixels_and_heights(cam, name, 2000, seed=6)
    p = cam.localize(col, row, z)
    c2, r2 = cam.project(p)
    np.testing.assert_allclose(c2, col, rtol=0, atol=ATOL_PX)
    np.testing.assert_allclose(r2, row, rtol=0, atol=ATOL_PX)
    np.testing.assert_allclose(cam.localize(c2, r2, p[:, 2]), p, rtol=0, atol=ATOL_M)


@settings(max_examples=60, deadline=None)
@given(
    u=st.floats(-0.5, 0.5),
    v=st.floats(-0.5, 0.5),
    z=st.floats(-500.0, 3000.0),
    pitch=st.floats(-40.0, 40.0),
)
def test_round_trip_property(u, v, z, pitch):
    cam = satellite(pitch)
    col = (cam.io.n_cols - 1) * (0.5 + u)
    row = (cam.n_rows - 1) * (0.5 + v)
    c2, r2 = cam.project(cam.localize(col, row, z))
    assert abs(c2 - col) <= ATOL_PX and abs(r2 - row) <= ATOL_PX


def test_localize_ray_is_unit_and_passes_through_the_point(scene):
    name, cam = scene
    col, row, z = pixels_and_heights(cam, name, 50, seed=7)
    origin, d = cam.localize_ray(col, row)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=0, atol=1e-15)
    p = ref_points(cam, col, row, z)
    along = np.einsum("ni,ni->n", p - origin, d)
    np.testing.assert_allclose(origin + along[:, None] * d, p, rtol=0, atol=ATOL_M)
    assert np.all(along > 0)


def test_shapes_broadcast():
    cam = satellite(25.0)
    col, row, z = pixels_and_heights(cam, "forward", 12, seed=8)
    p = cam.localize(col.reshape(3, 4), row.reshape(3, 4), z.reshape(3, 4))
    assert p.shape == (3, 4, 3)
    c, r = cam.project(p)
    assert c.shape == r.shape == (3, 4)
    out = cam.project_jacobians(p)
    assert [o.shape for o in out] == [(3, 4), (3, 4), (3, 4, 2, 3), (3, 4, 2, 18), (3, 4, 2, 4), (3, 4, 2)]
    assert cam.localize(10.0, 20.0, 0.0).shape == (3,)


# ---- Jacobians against central finite differences -------------------------


def central_difference(fun, v, steps):
    """d fun / d v, fun(v) -> (col, row) each (N,); returns (N, 2, len(v))."""
    cols = []
    for j, h in enumerate(steps):
        e = np.zeros_like(v)
        e[j] = h
        plus, minus = np.stack(fun(v + e), -1), np.stack(fun(v - e), -1)
        cols.append((plus - minus) / (2 * h))
    return np.stack(cols, axis=-1)


def assert_jacobian(J, J_fd, steps):
    atol = FD_NOISE_PX / np.asarray(steps)  # per column, pixels per unit parameter
    err = np.abs(J - J_fd)
    bound = atol + FD_RTOL * np.abs(J_fd).max(axis=(0, 1))
    bad_columns = np.unique(np.nonzero(err > bound)[2])
    assert np.all(err <= bound), f"worst ratio {np.max(err / bound):.3g} at columns {bad_columns}"


def jacobian_points(cam, name):
    col, row, z = pixels_and_heights(cam, name, 12, seed=9, frac=0.95)
    return ref_points(cam, col, row, z)


def test_point_jacobian(scene):
    name, cam = scene
    X = jacobian_points(cam, name)
    _, _, J, _, _, _ = cam.project_jacobians(X)
    step_m = nadir_gsd_m(cam)  # a pixel on the ground
    J_fd = np.stack(
        [np.stack(central_difference(lambda v: cam.project(v.reshape(1, 3)), x, [step_m] * 3)[0]) for x in X]
    )
    assert_jacobian(J, J_fd, [step_m] * 3)


def nadir_gsd_m(cam):
    """Ground size of a pixel straight below the t = 0 position, metres (from the camera's constants)."""
    return cam.eo.coeffs[2, 0] * cam.io.pixel_size_mm / cam.io.f_mm


def eo_steps(cam):
    """Per EO coefficient: move the element by a tenth of a pixel (on the ground, or in angle) at the farthest line.

    Larger steps meet the curvature of t*(theta): a step of the along-track
    position moves t* by GSD / v, and for the airborne scene's 22 s lever arm
    a 1 m step already costs 3e-6 of relative truncation.
    """
    tau_s = max(abs(t) for t in cam.time_range_s)
    ifov_rad = cam.io.pixel_size_mm / cam.io.f_mm
    base = np.repeat(0.1 * np.array([nadir_gsd_m(cam)] * 3 + [ifov_rad] * 3), cam.eo.n_terms)
    power = np.tile(np.arange(cam.eo.n_terms), 6)
    return base / tau_s**power


def test_eo_jacobian(scene):
    name, cam = scene
    X = jacobian_points(cam, name)
    _, _, _, J, _, _ = cam.project_jacobians(X)
    steps = eo_steps(cam)
    J_fd = central_difference(lambda v: cam.with_eo_vector(v).project(X), cam.eo.vector(), steps)
    assert_jacobian(J, J_fd, steps)


def test_io_jacobian(scene):
    name, cam = scene
    X = jacobian_points(cam, name)
    _, _, _, _, J, _ = cam.project_jacobians(X)
    y_max_mm = cam.io.n_cols * cam.io.pixel_size_mm / 2
    # ~0.1 px at the array ends for f; ~0.1 px anywhere for the others
    steps = [1e-5 * cam.io.f_mm, 1e-3, 1e-3, 1e-3 / y_max_mm**2]
    J_fd = central_difference(lambda v: cam.with_io_vector(v).project(X), cam.io.vector(), steps)
    assert_jacobian(J, J_fd, steps)


def test_line_period_jacobian(scene):
    name, cam = scene
    X = jacobian_points(cam, name)
    _, _, _, _, _, J = cam.project_jacobians(X)
    step_s = 1e-7 * cam.line_period_s  # moves the farthest line by ~5e-4 px

    def fun(v):
        return dataclasses.replace(cam, line_period_s=float(v[0])).project(X)

    J_fd = central_difference(fun, np.array([cam.line_period_s]), [step_s])[..., 0]
    np.testing.assert_allclose(J, J_fd, rtol=FD_RTOL, atol=FD_NOISE_PX / step_s)


@pytest.mark.parametrize("max_iter", [20, 1], ids=["newton", "fallback"])
def test_jacobians_beyond_the_lines_in_the_margin(scene, max_iter):
    """Points up to 40 lines beyond the first and last lines (EO extrapolated, margin 50 rows), solved by
    Newton or, with max_iter = 1, by the fallback: all three Jacobians against central differences."""
    name, cam = scene
    opts = {"margin_rows": 50.0, "max_iter": max_iter}
    rng = np.random.default_rng(12)
    row = np.r_[rng.uniform(-40.0, -1.0, 4), rng.uniform(cam.n_rows, cam.n_rows + 40.0, 4)]
    col = rng.uniform(0.05, 0.95, 8) * cam.io.n_cols
    z = rng.uniform(*Z_RANGE_M.get(name, DEFAULT_Z_RANGE_M), 8)
    X = ref_points(cam, col, row, z)
    res = cam.project(X, full_output=True, **opts)
    assert np.all(res.status == 0) and (max_iter > 1 or np.all(res.iterations > 1))
    np.testing.assert_allclose(res.row, row, rtol=0, atol=3 * ATOL_PX)
    _, _, J_p, J_eo, J_io, _ = cam.project_jacobians(X, **opts)
    step_m = nadir_gsd_m(cam)
    J_fd = np.stack([central_difference(lambda v: cam.project(v.reshape(1, 3), **opts), x, [step_m] * 3)[0]
                     for x in X])
    assert_jacobian(J_p, J_fd, [step_m] * 3)
    steps = eo_steps(cam)
    assert_jacobian(J_eo, central_difference(lambda v: cam.with_eo_vector(v).project(X, **opts), cam.eo.vector(),
                                             steps), steps)
    y_max_mm = cam.io.n_cols * cam.io.pixel_size_mm / 2
    steps = [1e-5 * cam.io.f_mm, 1e-3, 1e-3, 1e-3 / y_max_mm**2]
    assert_jacobian(J_io, central_difference(lambda v: cam.with_io_vector(v).project(X, **opts), cam.io.vector(),
                                             steps), steps)


def test_jacobian_values_match_project():
    cam = airborne()
    X = jacobian_points(cam, "airborne_cubic")
    c, r, *_ = cam.project_jacobians(X)
    c2, r2 = cam.project(X)
    np.testing.assert_array_equal(c, c2)
    np.testing.assert_array_equal(r, r2)


# ---- hard cases for the time solver ---------------------------------------


def test_first_and_last_lines(scene):
    name, cam = scene
    n_c, n_r = cam.io.n_cols, cam.n_rows
    col = np.array([0.0, n_c - 1.0, 0.3 * n_c, -0.49, n_c - 0.51])
    row = np.array([0.0, n_r - 1.0, -0.49, n_r - 0.51, 0.2])
    z = np.array([0.0, 100.0, -50.0, 50.0, 0.0])
    X = ref_points(cam, col, row, z)
    got = np.stack(cam.project(X), axis=-1)
    np.testing.assert_allclose(got, np.c_[col, row], rtol=0, atol=ATOL_PX)


def test_points_outside_the_time_range_are_reported(scene):
    name, cam = scene
    row = np.array([500.0, -20.0, 700.0, cam.n_rows + 20.0])
    col = np.full(4, 0.5 * cam.io.n_cols)
    X = ref_points(cam, col, row, np.zeros(4))
    with pytest.raises(PushbroomError, match="outside the image's time range") as info:
        cam.project(X)
    np.testing.assert_array_equal(info.value.indices, [1, 3])
    np.testing.assert_array_equal(info.value.status, [1, 1])
    res = cam.project(X, full_output=True)
    np.testing.assert_array_equal(res.status, [0, 1, 0, 1])
    assert np.all(np.isnan(res.row[[1, 3]])) and np.all(np.isnan(res.col[[1, 3]]))
    np.testing.assert_allclose(res.row[[0, 2]], row[[0, 2]], rtol=0, atol=ATOL_PX)
    # a margin of 30 lines lets them in, where the EO polynomial is extrapolated
    got = np.stack(cam.project(X, margin_rows=30.0), axis=-1)
    np.testing.assert_allclose(got, np.c_[col, row], rtol=0, atol=ATOL_PX)


def test_points_behind_the_sensor_are_reported(scene):
    name, cam = scene
    col, row, z = pixels_and_heights(cam, name, 3, seed=10)
    X = ref_points(cam, col, row, z)
    t = (row[1] - cam.centre_row) * cam.line_period_s
    centre = ref_eo(cam, t)[:3]
    X[1] = 2 * centre - X[1]  # the mirror image through the projection centre: same line, p_img[2] > 0
    X[2] = ref_eo(cam, 0.0)[:3] + [0.0, 0.0, 1000.0]  # straight above the sensor
    with pytest.raises(PushbroomError, match="behind the sensor") as info:
        cam.project(X)
    np.testing.assert_array_equal(info.value.indices, [1, 2])
    res = cam.project(X, full_output=True)
    np.testing.assert_array_equal(res.status, [0, 2, 2])
    with pytest.raises(PushbroomError):
        cam.project_jacobians(X)


def test_flight_across_image_x_is_reported():
    """kappa = 0 flying north: image x is east, constant in time, so no line condition; reported, not guessed."""
    io = LinearArrayIO(f_mm=100.0, y0_mm=0.0, pixel_size_mm=0.01, n_cols=1001)
    cam = PushbroomCamera(io, PolynomialEO.from_state([0, 0, 1000.0], [0, 0, 0], [0, 50.0, 0]), 0.002, 2000)
    res = cam.project([[5.0, 3.0, 0.0], [-7.0, 100.0, 20.0]], full_output=True)
    np.testing.assert_array_equal(res.status, [1, 1])


def test_localize_reports_rays_away_from_and_parallel_to_the_plane():
    cam = satellite(25.0)
    with pytest.raises(PushbroomError, match="ray points away from the plane") as info:
        cam.localize([10.0, 20.0], [30.0, 40.0], [0.0, 2 * H_SAT_M])
    np.testing.assert_array_equal(info.value.indices, [1])
    # a horizontal boresight (omega = 90 deg): the principal point's ray is parallel to Z = const
    io = LinearArrayIO(f_mm=100.0, y0_mm=0.0, pixel_size_mm=0.01, n_cols=101)
    side = PushbroomCamera(io, PolynomialEO.from_state([0, 0, 1000.0], [np.pi / 2, 0, np.pi / 2]), 0.01, 100)
    res = side.localize([50.0, 50.0, 50.0], [10.0, 10.0, 10.0], [0.0, 0.0, 0.0], full_output=True)
    np.testing.assert_array_equal(res.status, [4, 4, 4])
    assert np.all(np.isnan(res.p_m))


# ---- the EO polynomials ---------------------------------------------------


def test_eo_evaluation_and_rates_against_numpy_and_finite_differences():
    eo = airborne().eo
    t = np.linspace(-13.0, 22.0, 9)
    pos, opk = eo.at(t)
    ref = np.array([np.polynomial.polynomial.polyval(t, c) for c in eo.coeffs]).T
    np.testing.assert_allclose(np.c_[pos, opk], ref, rtol=1e-14, atol=1e-12)
    h = 1e-4  # s; truncation of the cubic's central difference ~ h^2 |c3| ~ 1e-11
    for fun, deriv in ((eo.at, eo.rates), (eo.rates, eo.accelerations)):
        fd = (np.concatenate(fun(t + h), -1) - np.concatenate(fun(t - h), -1)) / (2 * h)
        np.testing.assert_allclose(np.concatenate(deriv(t), -1), fd, rtol=1e-8, atol=1e-9)


def test_from_state_and_vectors():
    eo = PolynomialEO.from_state([1, 2, 3], [0.1, 0.2, 0.3], [4, 5, 6], [0.01, 0.02, 0.03], [2, 4, 6], [0.2, 0.4, 0.6])
    assert eo.coeffs.shape == (6, 3) and eo.order == 2
    np.testing.assert_array_equal(eo.coeffs[:, 2], [1, 2, 3, 0.1, 0.2, 0.3])  # half the accelerations
    names = eo.parameter_names
    assert len(names) == 18 and names[:4] == ("X_m*t^0", "X_m*t^1", "X_m*t^2", "Y_m*t^0")
    assert names[-1] == f"{EO_ELEMENTS[-1]}*t^2"
    v = eo.vector()
    np.testing.assert_array_equal(eo.with_vector(v).coeffs, eo.coeffs)
    np.testing.assert_array_equal(v.reshape(6, 3), eo.coeffs)
    assert PolynomialEO.from_state([0, 0, 0], [0, 0, 0], order=3).coeffs.shape == (6, 4)
    io = satellite(0.0).io
    assert IO_PARAMS == ("f_mm", "y0_mm", "x_offset_mm", "curvature_per_mm")
    assert io.with_vector(io.vector() + 1).f_mm == io.f_mm + 1


# ---- bad input ------------------------------------------------------------


def test_bad_input_raises_naming_the_argument():
    cam = satellite(25.0)
    for T in (0.0, -1e-4, np.nan):
        with pytest.raises(ValueError, match="`line_period_s`"):
            dataclasses.replace(cam, line_period_s=T)
    with pytest.raises(ValueError, match="`n_rows`"):
        dataclasses.replace(cam, n_rows=0)
    for shape in ((5, 3), (6,), (6, 0)):
        with pytest.raises(ValueError, match=r"`coeffs` must have shape \(6, K\)"):
            PolynomialEO(np.zeros(shape))
    c = cam.eo.coeffs.copy()
    c[4, 1] = np.nan
    with pytest.raises(ValueError, match="`coeffs` has non-finite"):
        PolynomialEO(c)
    with pytest.raises(ValueError, match="`f_mm` must be > 0"):
        dataclasses.replace(cam.io, f_mm=0.0)
    with pytest.raises(ValueError, match="`pixel_size_mm`"):
        dataclasses.replace(cam.io, pixel_size_mm=-1.0)
    with pytest.raises(ValueError, match="`y0_mm` must be finite"):
        dataclasses.replace(cam.io, y0_mm=np.inf)
    with pytest.raises(ValueError, match="`n_cols`"):
        dataclasses.replace(cam.io, n_cols=2.5)
    with pytest.raises(ValueError, match=r"`v` must have shape \(4,\)"):
        cam.io.with_vector([1.0, 2.0])
    with pytest.raises(ValueError, match=r"`v` must have shape \(18,\)"):
        cam.with_eo_vector(np.zeros(12))
    with pytest.raises(ValueError, match="order 2 are non-zero"):
        PolynomialEO.from_state([0, 0, 0], [0, 0, 0], acceleration_m_s2=[0, 0, 1], order=1)
    with pytest.raises(TypeError, match="`eo`"):
        PushbroomCamera(cam.io, cam.eo.coeffs, 1e-4, 100)
    with pytest.raises(ValueError, match=r"`p_m` has non-finite points at flat indices \[1\]"):
        cam.project([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"`p_m` must have shape \(..., 3\)"):
        cam.project([[0.0, 0.0]])
    with pytest.raises(ValueError, match="`tol_px`"):
        cam.project([0.0, 0.0, 0.0], tol_px=0.0)
    with pytest.raises(ValueError, match="`row` has non-finite"):
        cam.localize(1.0, np.nan, 0.0)
