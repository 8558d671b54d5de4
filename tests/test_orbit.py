"""Keplerian orbital pushbroom (26 parameters): Kepler's laws, closed-form ground track and GSD, round trips,
Jacobians (model and factors), recovery from control, calibrated covariances, degeneracy reporting.

Scenes: SPOT-like (`studies.orbit_scenes`): 6,000 x 13 um detectors, f = 1,082 mm, 1.5 ms lines,
a = 7,200 km (~830 km up), i = 98.7 deg, descending over the Alps (45.2 N, 5.7 E) with up to 2 km
of relief; view angles from -27 to +27 deg.
"""

from __future__ import annotations

import functools
import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq
from scipy.stats import chi2

from estimation.degeneracy import RankDeficiencyError
from factors.geodesy import WGS84_A_M, WGS84_B_M, LocalFrame, ecef2geodetic, geodetic2ecef
from factors.orbit import (
    ORBIT_PARAMS,
    WGS84_GM_M3_S2,
    WGS84_OMEGA_E_RAD_S,
    OrbitalPushbroom,
    OrbitError,
    solve_kepler,
)
from factors.orbit_factor import (
    DEFAULT_SIGMAS,
    corrected_model,
    default_sigmas,
    free_indices,
    orbit_control_factor,
    orbit_factor,
    orbit_prior_factor,
    resect_orbit,
)
from studies.orbit_scenes import SPOT_LIKE, draw_from_prior, orbit_scene, spot_like_camera, stereo_pair

# float64 floor at 830 km: ECEF coordinates ~7e6 m round to ~1e-9 m, i.e. ~1e-15 rad
# seen from the satellite, ~1e-10 px with 1.2e-5 rad pixels. The round-trip
# tolerances leave two to three orders of magnitude above that floor.
ATOL_PX = 1e-6  # pixels
ATOL_M = 1e-6  # 1 micrometre
RTOL_CLOSED_FORM = 1e-8  # closed forms neglect O(pixel angle^2) ~ 1e-10 terms
RTOL_KEPLER = 1e-8  # central differences of the position (1e-3 s steps): ~1e-10 relative
# finite differences of (col, row) in units of the a-priori sigmas: steps of
# FD_STEP_SIGMA sigmas; each projection carries ~1e-10 px of rounding, so the
# noise is ~1e-8 px per sigma, far below FD_ATOL_PX_PER_SIGMA
FD_STEP_SIGMA = 1e-2
FD_ATOL_PX_PER_SIGMA = 1e-6
FD_RTOL = 1e-6
ATOL_SIGMA = 1e-6  # noise-free recovery, in units of the a-priori sigmas

KEY = gtsam.symbol("o", 0)
PT = gtsam.symbol("g", 0)
LON, LAT = 5.7, 45.2


@pytest.fixture(scope="module")
def scene():
    return orbit_scene(np.random.default_rng(20240501), 24, (20.0,))


@pytest.fixture(scope="module")
def rich_model(scene):
    """The scene's model with every parameter moved by 3 sigma (non-zero attitude, refinements, rates)."""
    rng = np.random.default_rng(5)
    return scene.models[0].with_params(scene.models[0].params + 3.0 * DEFAULT_SIGMAS * rng.standard_normal(26))


def _circular_nadir(**kw):
    """Circular orbit, nadir view, no attitude or refinements; at the ascending node (u = 0) at t = 0
    unless argp_rad or t_perigee_s say otherwise."""
    values = dict(Omega_rad=0.4, i_rad=math.radians(98.7), a_m=SPOT_LIKE["a_m"], e=0.0, f_mm=SPOT_LIKE["f_mm"])
    values.update(kw)
    return OrbitalPushbroom.from_elements(pixel_size_mm=SPOT_LIKE["pixel_size_mm"], n_cols=SPOT_LIKE["n_cols"],
                                          n_rows=SPOT_LIKE["n_rows"], line_period_s=SPOT_LIKE["line_period_s"],
                                          **values)


# ------------------------------------------------------------------ Kepler
@pytest.mark.parametrize("e", [0.0, 0.0011, 0.3, 0.9])
def test_solve_kepler_against_brentq(e):
    M = np.linspace(-7.0, 13.0, 41)
    E = solve_kepler(M, e)
    ref = [brentq(lambda x, m=m: x - e * math.sin(x) - m, m - 1.0, m + 1.0, xtol=1e-15) for m in M]
    np.testing.assert_allclose(E, ref, rtol=0, atol=1e-13)


@pytest.mark.parametrize("e", [0.0011, 0.1])
def test_orbit_obeys_keplers_laws(e):
    m = _circular_nadir(e=e, argp_rad=0.7, t_perigee_s=1234.0)
    a = m.params[3]
    n = math.sqrt(WGS84_GM_M3_S2 / a**3)
    period = 2 * math.pi / n
    t = np.linspace(-4.5, 4.5, 7)
    h = 1e-3
    r = m.inertial_position_m(t)
    v = (m.inertial_position_m(t + h) - m.inertial_position_m(t - h)) / (2 * h)
    rn = np.linalg.norm(r, axis=-1)
    # vis-viva and the constant angular momentum sqrt(GM a (1 - e^2))
    np.testing.assert_allclose(np.sum(v * v, -1), WGS84_GM_M3_S2 * (2 / rn - 1 / a), rtol=RTOL_KEPLER)
    np.testing.assert_allclose(np.linalg.norm(np.cross(r, v), axis=-1), math.sqrt(WGS84_GM_M3_S2 * a * (1 - e * e)),
                               rtol=RTOL_KEPLER)
    # third law: one period later the satellite is back (inertially)
    np.testing.assert_allclose(m.inertial_position_m(t + period), r, rtol=0, atol=1e-6)
    # perigee radius a (1 - e), at t = -t_perigee_s
    assert np.linalg.norm(m.inertial_position_m(np.array(-1234.0))) == pytest.approx(a * (1 - e), rel=1e-14)


# ------------------------------------------------------------ closed forms
def test_circular_nadir_ground_track_is_the_spherical_trigonometry_track():
    m = _circular_nadir(argp_rad=0.3, t_perigee_s=800.0)
    Om, inc, argp, a = m.params[:4]
    n = math.sqrt(WGS84_GM_M3_S2 / a**3)
    rows = np.array([0.0, 1000.0, 2999.5, 5999.0])
    t = m.row_to_t_s(rows)
    u = argp + n * (800.0 + t)
    lat_c = np.arcsin(np.sin(inc) * np.sin(u))  # geocentric latitude of the sub-satellite point
    lon = Om - WGS84_OMEGA_E_RAD_S * t + np.arctan2(np.cos(inc) * np.sin(u), np.cos(u))
    g = np.stack([np.cos(lat_c) * np.cos(lon), np.cos(lat_c) * np.sin(lon), np.sin(lat_c)], -1)
    rho = 1.0 / np.sqrt(np.cos(lat_c) ** 2 / WGS84_A_M**2 + np.sin(lat_c) ** 2 / WGS84_B_M**2)
    P = m.localize_ecef(np.full(rows.shape, m.centre_col), rows, 0.0)
    np.testing.assert_allclose(P, rho[:, None] * g, rtol=0, atol=ATOL_M)


def test_circular_nadir_gsd_at_the_equator():
    """GSD across track = H pixel / f; along track = ground speed x line time, with the Earth's rotation."""
    m = _circular_nadir()  # u = 0 at t = 0: over the equator, where the ellipsoid normal is radial
    a, inc, f = m.params[3], m.params[1], m.params[7]
    pix, T = m.pixel_size_mm, m.line_period_s
    c0, r0 = m.centre_col, m.centre_row
    P = m.localize_ecef([c0 - 0.5, c0 + 0.5, c0, c0], [r0, r0, r0 - 0.5, r0 + 0.5], 0.0)
    across = np.linalg.norm(P[1] - P[0])
    along = np.linalg.norm(P[3] - P[2])
    assert across == pytest.approx((a - WGS84_A_M) * pix / f, rel=RTOL_CLOSED_FORM)
    assert 9.8 < across < 10.0  # the SPOT-like 10 m (822 km above the equator)
    # nadir velocity (east, north) = A (n cos i - omega_E, n sin i) at the equator crossing
    n = math.sqrt(WGS84_GM_M3_S2 / a**3)
    v = WGS84_A_M * math.hypot(n * math.cos(inc) - WGS84_OMEGA_E_RAD_S, n * math.sin(inc))
    assert along == pytest.approx(v * T, rel=RTOL_CLOSED_FORM)
    # and the frame-centre line sees the equator at longitude Omega
    lon, lat, _ = ecef2geodetic(m.localize_ecef(c0, r0, 0.0))
    assert (float(lon), float(lat)) == pytest.approx((math.degrees(m.params[0]), 0.0), abs=1e-12)


def test_view_angle_tilts_towards_the_orbit_normal():
    m = _circular_nadir(view_rad=math.radians(20.0))
    S, d = m.line_of_sight_ecef(m.centre_col, m.centre_row)
    radial = S / np.linalg.norm(S)
    Om, inc = m.params[0], m.params[1]
    normal = np.array([math.sin(inc) * math.sin(Om), -math.sin(inc) * math.cos(Om), math.cos(inc)])
    assert float(-d @ radial) == pytest.approx(math.cos(math.radians(20.0)), abs=1e-12)
    assert float(d @ normal) == pytest.approx(math.sin(math.radians(20.0)), abs=1e-12)


# ------------------------------------------------------------- round trips
@pytest.mark.parametrize("view_deg", [-27.0, 0.0, 27.0])
def test_round_trips(view_deg):
    rng = np.random.default_rng(3)
    m0 = spot_like_camera(view_deg, LON, LAT, 300.0)
    m = m0.with_params(m0.params + 3.0 * DEFAULT_SIGMAS * rng.standard_normal(26))
    c, r, h = np.meshgrid([0.0, 1500.3, 2999.5, 5999.0], [0.0, 2000.7, 5999.0], [-200.0, 1000.0, 4000.0],
                          indexing="ij")
    P = m.localize_ecef(c, r, h)
    np.testing.assert_allclose(ecef2geodetic(P)[2], h, rtol=0, atol=ATOL_M)
    cc, rr = m.project_ecef(P, margin_rows=1.0)
    np.testing.assert_allclose(cc, c, rtol=0, atol=ATOL_PX)
    np.testing.assert_allclose(rr, r, rtol=0, atol=ATOL_PX)
    lon, lat, hh = ecef2geodetic(P)
    cg, rg = m.project(lon, lat, hh, margin_rows=1.0)
    np.testing.assert_allclose(np.stack([cg, rg]), np.stack([c, r]), rtol=0, atol=ATOL_PX)
    lon2, lat2 = m.localize(cg, rg, hh)
    np.testing.assert_allclose(geodetic2ecef(lon2, lat2, hh), P, rtol=0, atol=ATOL_M)


@functools.lru_cache(maxsize=None)
def _aimed(view_deg):
    return spot_like_camera(view_deg, LON, LAT, 300.0)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from([-27.0, -10.0, 0.0, 15.0, 27.0]), st.floats(0.0, 5999.0), st.floats(0.0, 5999.0),
       st.floats(-400.0, 8000.0))
def test_round_trip_property(view_deg, col, row, h_m):
    m = _aimed(view_deg)
    P = m.localize_ecef(col, row, h_m)
    c, r = m.project_ecef(P[None], margin_rows=1.0)
    assert abs(c[0] - col) < ATOL_PX and abs(r[0] - row) < ATOL_PX


def test_project_enu_matches_ecef(scene):
    m = scene.models[0]
    np.testing.assert_array_equal(np.stack(m.project_enu(scene.frame, scene.points_enu_m)),
                                  np.stack(m.project_ecef(scene.points_ecef)))


def test_fallback_agrees_with_newton(rich_model, scene):
    G = scene.points_ecef
    c, r = rich_model.project_ecef(G, margin_rows=50.0)
    out = rich_model.project_ecef(G, max_iter=1, margin_rows=50.0, full_output=True)  # Newton cut short
    assert np.all(out.status == 0) and np.all(out.iterations > 1)
    np.testing.assert_allclose(out.col, c, rtol=0, atol=ATOL_PX)
    np.testing.assert_allclose(out.row, r, rtol=0, atol=ATOL_PX)


def test_failure_status_and_error(scene):
    m = scene.models[0]
    S = m.satellite_position_ecef(np.array(0.0))
    G = np.stack([scene.points_ecef[0],
                  m.localize_ecef(m.centre_col, 20 * m.n_rows, 0.0),  # long after the image
                  S * 1.01])  # above the satellite: behind the sensor
    out = m.project_ecef(G, full_output=True)
    assert out.status.tolist() == [0, 1, 2]
    assert np.isnan(out.col[1:]).all() and np.isfinite(out.col[0])
    with pytest.raises(OrbitError, match="2 of 3") as ei:
        m.project_ecef(G)
    assert ei.value.indices.tolist() == [1, 2] and ei.value.status.tolist() == [1, 2]
    P, st = m.localize_ecef([m.centre_col, 1e6], [m.centre_row, m.centre_row], 0.0, full_output=True)
    assert st.tolist() == [0, 4] and np.isnan(P[1]).all()
    with pytest.raises(OrbitError, match="misses"):
        m.localize_ecef(1e6, m.centre_row, 0.0)


def test_input_validation(scene):
    m = scene.models[0]
    bad = m.params.copy()
    with pytest.raises(ValueError, match="`params` must have shape"):
        m.with_params(bad[:5])
    bad[4] = 1.0
    with pytest.raises(ValueError, match="e must lie"):
        m.with_params(bad)
    with pytest.raises(ValueError, match="`p_ecef` has non-finite"):
        m.project_ecef([[np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match="`tol_px`"):
        m.project_ecef(scene.points_ecef, tol_px=0.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        m.with_values(roll_rad=1.0)
    with pytest.raises(ValueError, match="`e` must lie"):
        solve_kepler(0.0, -0.1)
    with pytest.raises(ValueError, match="`view_deg`"):
        spot_like_camera(30.0, LON, LAT)
    with pytest.raises(ValueError, match="`free`"):
        free_indices(["view_rad", "view_rad"])
    with pytest.raises(ValueError, match="exactly one of `point_key`"):
        orbit_factor(m, scene.frame, KEY, [1.0, 2.0])


# -------------------------------------------------------- model Jacobians
def test_parameter_jacobian_against_central_differences(rich_model, scene):
    G = scene.points_ecef
    _, _, _, Jp = rich_model.project_jacobians_ecef(G, margin_rows=5.0)
    for j, name in enumerate(ORBIT_PARAMS):
        h = FD_STEP_SIGMA * DEFAULT_SIGMAS[j]
        d = np.zeros(26)
        d[j] = h
        cp, rp = rich_model.with_params(rich_model.params + d).project_ecef(G, margin_rows=5.0)
        cm, rm = rich_model.with_params(rich_model.params - d).project_ecef(G, margin_rows=5.0)
        fd = np.stack([cp - cm, rp - rm], -1) / (2 * FD_STEP_SIGMA)  # px per sigma
        np.testing.assert_allclose(Jp[:, :, j] * DEFAULT_SIGMAS[j], fd, rtol=FD_RTOL, atol=FD_ATOL_PX_PER_SIGMA,
                                   err_msg=name)


def test_ground_jacobians_against_central_differences(rich_model, scene):
    G = scene.points_ecef[:6]
    _, _, Jg, _ = rich_model.project_jacobians_ecef(G)
    fd = np.empty_like(Jg)
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1.0  # metre
        cp, rp = rich_model.project_ecef(G + d)
        cm, rm = rich_model.project_ecef(G - d)
        fd[:, :, k] = np.stack([cp - cm, rp - rm], -1) / 2.0
    np.testing.assert_allclose(Jg, fd, rtol=FD_RTOL, atol=1e-9)
    lon, lat, h = ecef2geodetic(G)
    _, _, Jl, _ = rich_model.project_jacobians(lon, lat, h)
    steps = (1e-6, 1e-6, 1.0)  # deg, deg, m
    for k, s in enumerate(steps):
        args_p = [lon, lat, h]
        args_m = [lon, lat, h]
        args_p[k] = args_p[k] + s
        args_m[k] = args_m[k] - s
        cp, rp = rich_model.project(*args_p)
        cm, rm = rich_model.project(*args_m)
        np.testing.assert_allclose(Jl[:, :, k], np.stack([cp - cm, rp - rm], -1) / (2 * s), rtol=1e-6, atol=1e-7)


def test_view_angle_and_cross_track_position_are_nearly_the_same_motion(scene):
    """The narrow field (3.5 deg) cannot tell a tilt of the view by eps from a shift of the satellite by
    -eps D / cos(view) across track (D the slant range): the image barely changes (geometry, no adjustment)."""
    m = scene.models[0]
    G = scene.points_ecef
    c0, r0 = m.project_ecef(G)
    D = np.linalg.norm(m.satellite_position_ecef(np.array(0.0)) - scene.frame.origin_ecef)
    eps = 5e-5
    psi = m.params[6]
    c1, r1 = m.with_values(view_rad=psi + eps).project_ecef(G)
    c2, r2 = m.with_values(view_rad=psi + eps, dy0_m=-eps * D / math.cos(psi)).project_ecef(G)
    tilt = np.hypot(c1 - c0, r1 - r0)
    both = np.hypot(c2 - c0, r2 - r0)
    assert tilt.min() > 3.0  # pixels
    assert both.max() < 0.05 * tilt.min()


# ---------------------------------------------------------------- factors
def _values(z, point=None):
    v = gtsam.Values()
    v.insert(KEY, np.asarray(z, float))
    if point is not None:
        v.insert(PT, np.asarray(point, float))
    return v


def _check_factor(factor, z, point=None):
    """The linearised (whitened) Jacobians equal gtsam's numerical derivatives of the whitened error."""
    vals = _values(z, point)
    lin = factor.linearize(vals)
    A = lin.jacobian()[0]
    k = np.asarray(z).size

    def err_z(zz):
        return factor.whitenedError(_values(zz, point))

    Jz = numericalDerivative11(err_z, np.asarray(z, float), FD_STEP_SIGMA)
    np.testing.assert_allclose(A[:, :k], Jz, rtol=FD_RTOL, atol=FD_ATOL_PX_PER_SIGMA)
    if point is not None:
        Jp = numericalDerivative11(lambda p: factor.whitenedError(_values(z, p)), np.asarray(point, float), 1.0)
        np.testing.assert_allclose(A[:, k:k + 3], Jp, rtol=FD_RTOL, atol=1e-9)


@pytest.mark.parametrize("free", [None, ("view_rad", "f_mm", "dy0_m", "pitch1_rad_s")])
def test_orbit_factor_jacobians_and_zero_residual(scene, free):
    m0 = scene.models[0]
    i = 3
    P = scene.points_enu_m[i]
    meas = np.array([scene.col[i, 0], scene.row[i, 0]])
    k = free_indices(free).size
    f_var = orbit_factor(m0, scene.frame, KEY, meas, 1.0, point_key=PT, free=free)
    f_fix = orbit_factor(m0, scene.frame, KEY, meas, 1.0, point_enu_m=P, free=free)
    assert f_var.error(_values(np.zeros(k), P)) < 1e-18
    assert f_fix.error(_values(np.zeros(k))) < 1e-18
    z = np.random.default_rng(2).standard_normal(k)
    _check_factor(f_var, z, P + [30.0, -20.0, 10.0])
    _check_factor(f_fix, z)


def test_control_factor_equals_stacked_point_factors(scene):
    m0 = scene.models[0]
    P = scene.points_enu_m[:5]
    meas = np.column_stack([scene.col[:5, 0], scene.row[:5, 0]]) + 0.3
    sig = np.array([0.5, 1.0, 2.0, 1.0, 0.7])
    fc = orbit_control_factor(m0, scene.frame, KEY, P, meas, sig)
    z = np.random.default_rng(4).standard_normal(26)
    vals = _values(z)
    Ac, bc = fc.linearize(vals).jacobian()
    rows = [orbit_factor(m0, scene.frame, KEY, meas[i], sig[i], point_enu_m=P[i]).linearize(vals).jacobian()
            for i in range(5)]
    np.testing.assert_allclose(Ac, np.vstack([a for a, _ in rows]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(bc, np.concatenate([b for _, b in rows]), rtol=1e-12, atol=1e-12)
    _check_factor(fc, z)


def test_no_jacobian_work_when_not_requested(scene, monkeypatch):
    m0 = scene.models[0]
    calls = []
    orig = OrbitalPushbroom.project_jacobians_ecef
    monkeypatch.setattr(OrbitalPushbroom, "project_jacobians_ecef",
                        lambda self, *a, **k: calls.append(1) or orig(self, *a, **k))
    meas = [scene.col[0, 0], scene.row[0, 0]]
    orbit_factor(m0, scene.frame, KEY, meas, point_enu_m=scene.points_enu_m[0]).error(_values(np.zeros(26)))
    orbit_control_factor(m0, scene.frame, KEY, scene.points_enu_m[:2],
                         np.column_stack([scene.col[:2, 0], scene.row[:2, 0]])).error(_values(np.zeros(26)))
    assert calls == []


def test_default_sigmas_and_prior():
    s = default_sigmas()
    np.testing.assert_array_equal(s, DEFAULT_SIGMAS)
    assert s.shape == (26,) and np.all(s > 0)
    assert s[ORBIT_PARAMS.index("dz2_m_s2")] * 4.5**2 == pytest.approx(20.0)  # 20 m at the image ends
    assert s[ORBIT_PARAMS.index("Omega_rad")] * 7.2e6 == pytest.approx(20.0)
    g = gtsam.NonlinearFactorGraph()
    g.add(orbit_prior_factor(KEY))
    cov = gtsam.Marginals(g, _values(np.zeros(26))).marginalCovariance(KEY)
    np.testing.assert_allclose(cov, np.eye(26), atol=1e-12)  # z is in units of DEFAULT_SIGMAS


# -------------------------------------------------------------- recovery
DETERMINABLE = ("roll0_rad", "pitch0_rad", "yaw0_rad", "roll1_rad_s", "pitch1_rad_s", "f_mm")


def test_noise_free_recovery_without_priors(scene):
    """Attitude (constants, rates) and focal length are determined by control alone: recovered exactly."""
    rng = np.random.default_rng(11)
    m0 = scene.models[0]
    idx = free_indices(DETERMINABLE)
    d = np.zeros(26)
    d[idx] = 3.0 * DEFAULT_SIGMAS[idx] * rng.standard_normal(idx.size)
    truth = m0.with_params(m0.params + d)
    c, r = truth.project_ecef(scene.points_ecef)
    res = resect_orbit(m0, scene.frame, scene.points_enu_m, np.column_stack([c, r]), prior_sigmas=None,
                       free=DETERMINABLE)
    assert res.converged
    np.testing.assert_allclose(res.correction / DEFAULT_SIGMAS[idx], d[idx] / DEFAULT_SIGMAS[idx], rtol=0,
                               atol=ATOL_SIGMA)
    assert np.abs(res.residuals_px).max() < ATOL_PX
    # the same with the control points as variables (1 m priors): the exact solution keeps them in place
    res2 = resect_orbit(m0, scene.frame, scene.points_enu_m[:8], np.column_stack([c, r])[:8], prior_sigmas=None,
                        free=DETERMINABLE, points_cov_m2=np.eye(3))
    np.testing.assert_allclose(res2.correction / DEFAULT_SIGMAS[idx], d[idx] / DEFAULT_SIGMAS[idx], rtol=0,
                               atol=ATOL_SIGMA)
    np.testing.assert_allclose(res2.points_enu_m, scene.points_enu_m[:8], rtol=0, atol=1e-6)


N_TRIALS = 30
SIGMA_PX = 0.5


def test_covariance_is_calibrated_nees(scene):
    """Truth drawn from the prior, noisy pixels, all 26 parameters adjusted with priors: the normalised
    estimation error squared (NEES) of the 26-vector averages 26. The sum over N_TRIALS independent trials
    is chi2 with 26 N_TRIALS dof for a linear-Gaussian problem (here nearly so: the prior errors are tens
    of metres); the bounds are its two-sided 99.9 % interval."""
    rng = np.random.default_rng(20240502)
    m0 = scene.models[0]
    n = len(scene.points_enu_m)
    nees = []
    for _ in range(N_TRIALS):
        truth = draw_from_prior(m0, DEFAULT_SIGMAS, rng)
        c, r = truth.project_ecef(scene.points_ecef)
        meas = np.column_stack([c, r]) + SIGMA_PX * rng.standard_normal((n, 2))
        res = resect_orbit(m0, scene.frame, scene.points_enu_m, meas, sigma_px=SIGMA_PX)
        assert res.converged
        e = res.z - (truth.params - m0.params) / DEFAULT_SIGMAS
        nees.append(float(e @ np.linalg.solve(res.cov_z, e)))
    dof = 26 * N_TRIALS
    lo, hi = chi2.ppf([0.0005, 0.9995], dof)
    assert lo < sum(nees) < hi, (np.mean(nees), lo / N_TRIALS, hi / N_TRIALS)


def test_without_priors_the_view_position_degeneracy_is_reported(scene):
    m0 = scene.models[0]
    meas = np.column_stack([scene.col[:, 0], scene.row[:, 0]])
    with pytest.raises(RankDeficiencyError, match="view_rad") as ei:
        resect_orbit(m0, scene.frame, scene.points_enu_m, meas, prior_sigmas=None)
    assert len(ei.value.directions) >= 7  # roll0 = view, and the orbit elements vs the refinements
    # the two alone: one combination, tilt against across-track shift, with opposite signs (see the
    # geometric test above: dy0 = -eps D / cos(view))
    with pytest.raises(RankDeficiencyError) as ei:
        resect_orbit(m0, scene.frame, scene.points_enu_m, meas, prior_sigmas=None, free=("view_rad", "dy0_m"))
    (d,) = ei.value.directions
    assert "view_rad" in d.description and "dy0_m" in d.description
    assert d.vector[0] * d.vector[1] < 0
    rho = (1 - d.relative) / (1 + d.relative)  # Jacobi-scaled 2x2: eigenvalues 1 -+ |rho|
    assert rho > 0.9998
    # with priors the same data give an answer, and its correlation says the same
    res = resect_orbit(m0, scene.frame, scene.points_enu_m, meas, free=("view_rad", "dy0_m"))
    assert res.correlation[0, 1] < -0.9


# ------------------------------------------------------------------ scene
def test_stereo_pair_scene():
    sc = stereo_pair(np.random.default_rng(8), 12, (-20.0, 25.0))
    assert sc.col.shape == (12, 2)
    for j, m in enumerate(sc.models):
        assert math.degrees(m.params[6]) == pytest.approx((-20.0, 25.0)[j])
        c, r = m.project_ecef(geodetic2ecef(LON, LAT, 300.0)[None])  # aimed at the scene centre
        assert (c[0], r[0]) == pytest.approx((m.centre_col, m.centre_row), abs=1e-8)
        assert np.all((sc.col[:, j] > 0) & (sc.col[:, j] < m.n_cols - 1))
        assert np.all((sc.row[:, j] > 0) & (sc.row[:, j] < m.n_rows - 1))
    # both lines of sight of each point pass through it
    for j, m in enumerate(sc.models):
        S, d = m.line_of_sight_ecef(sc.col[:, j], sc.row[:, j])
        v = sc.points_ecef - S
        miss = np.linalg.norm(v - np.sum(v * d, -1, keepdims=True) * d, axis=-1)
        assert miss.max() < ATOL_M * 10  # 10 um at ~900 km
    assert isinstance(sc.frame, LocalFrame)


def test_study_main_smoke(tmp_path, capsys):
    from studies.orbit_scenes import main

    out = main(["--seed", "1", "--n-points", "4", "--out", str(tmp_path)])
    assert (tmp_path / "orbit_scene.json").exists()
    assert 0.7 < out["base_to_height"] < 0.9
    assert all(9.5 < im["altitude_gsd_m"] < 10.5 for im in out["images"])
    assert "seed 1" in capsys.readouterr().out


def test_corrected_model_applies_scaled_corrections(scene):
    m0 = scene.models[0]
    m = corrected_model(m0, [2.0, -1.0], ("f_mm", "dz0_m"))
    assert m.named()["f_mm"] == pytest.approx(m0.named()["f_mm"] + 2 * DEFAULT_SIGMAS[7])
    assert m.named()["dz0_m"] == pytest.approx(-20.0)


# --------------------------------------------------- batch resection = the GTSAM graph (issue 15)
# Both paths run estimation.solvers.gauss_newton's iteration on the same residuals; the graph path
# eliminates CustomFactors in GTSAM (one per point when the points have covariances), the batch path
# solves the stacked rows (fixed points) or the Schur complement of the 3 x 3 point blocks in numpy.
# The last accepted step is decided at the float64 floor of the projections (~1e-10 px per residual):
# on this scene the answers agree to ~1e-10 of the posterior sigmas.
PATH_RTOL = 1e-6  # the brief's bound for adjusted parameters and covariances, relative


def _assert_same_resection(a, b):
    sd = np.sqrt(np.diag(b.cov_z))
    assert a.free == b.free
    assert np.all(np.abs(a.z - b.z) <= PATH_RTOL * sd)
    assert np.abs(a.correction - b.correction).max() <= PATH_RTOL * np.abs(b.correction).max()
    np.testing.assert_allclose(a.cov_z, b.cov_z, rtol=PATH_RTOL, atol=PATH_RTOL * np.abs(b.cov_z).max())
    np.testing.assert_allclose(a.cov, b.cov, rtol=PATH_RTOL, atol=PATH_RTOL * np.abs(b.cov).max())
    np.testing.assert_allclose(a.points_enu_m, b.points_enu_m, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.residuals_px, b.residuals_px, rtol=0, atol=1e-6)
    assert a.variance_factor == pytest.approx(b.variance_factor, rel=PATH_RTOL)
    assert np.all(np.abs(a.model.params - b.model.params)[free_indices(a.free)] <= PATH_RTOL * np.sqrt(np.diag(b.cov)))
    assert a.converged and b.converged


@pytest.mark.parametrize("case", ["priors", "priors_points_cov", "no_priors", "no_priors_points_cov",
                                  "subset_options"])
def test_batch_resection_equals_the_graph_path(scene, case):
    rng = np.random.default_rng(20240503)
    m0 = scene.models[0]
    n = 10
    truth = draw_from_prior(m0, DEFAULT_SIGMAS, rng)
    c, r = truth.project_ecef(scene.points_ecef[:n])
    meas = np.column_stack([c, r]) + SIGMA_PX * rng.standard_normal((n, 2))
    P = scene.points_enu_m[:n] + rng.normal(0.0, 1.0, (n, 3)) * ("points_cov" in case)
    cov = np.diag([1.0, 2.0, 4.0]) if "points_cov" in case else None
    kw = {"points_cov_m2": cov}
    if case.startswith("no_priors"):
        kw.update(prior_sigmas=None, free=DETERMINABLE)
        truth = m0.with_params(np.where(np.isin(np.arange(26), free_indices(DETERMINABLE)), truth.params,
                                        m0.params))
        c, r = truth.project_ecef(scene.points_ecef[:n])
        meas = np.column_stack([c, r]) + SIGMA_PX * rng.standard_normal((n, 2))
    if case == "subset_options":
        kw.update(free=("view_rad", "f_mm", "dy0_m", "pitch1_rad_s", "a_m"), margin_rows=20.0, tol_px=1e-9,
                  scales=2.0 * DEFAULT_SIGMAS, sigma_px=np.linspace(0.4, 0.8, n))
    else:
        kw.update(sigma_px=SIGMA_PX)
    a = resect_orbit(m0, scene.frame, P, meas, **kw)
    b = resect_orbit(m0, scene.frame, P, meas, path="graph", **kw)
    _assert_same_resection(a, b)


def test_batch_resection_errors(scene):
    m0 = scene.models[0]
    meas = np.column_stack([scene.col[:6, 0], scene.row[:6, 0]])
    P = scene.points_enu_m[:6]
    with pytest.raises(ValueError, match="path"):
        resect_orbit(m0, scene.frame, P, meas, path="fast")
    bad = np.broadcast_to(np.eye(3), (6, 3, 3)).copy()
    bad[4, 2, 2] = -1.0
    with pytest.raises(ValueError, match=r"points_cov_m2\[4\]"):
        resect_orbit(m0, scene.frame, P, meas, points_cov_m2=bad)
    bad[4] = [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    with pytest.raises(ValueError, match="symmetric"):
        resect_orbit(m0, scene.frame, P, meas, points_cov_m2=bad)
    far = P.copy()
    far[3] += [0.0, 200_000.0, 0.0]  # 200 km north: no line of the image sees it
    with pytest.raises(OrbitError) as info:
        resect_orbit(m0, scene.frame, far, meas)
    assert 3 in info.value.indices.tolist()
    # the graph path's rank report and the batch path's name the same combination
    with pytest.raises(RankDeficiencyError) as e1:
        resect_orbit(m0, scene.frame, P, meas, prior_sigmas=None, free=("view_rad", "dy0_m"))
    with pytest.raises(RankDeficiencyError) as e2:
        resect_orbit(m0, scene.frame, P, meas, prior_sigmas=None, free=("view_rad", "dy0_m"), path="graph")
    assert [d.description for d in e1.value.directions] == [d.description for d in e2.value.directions]


def test_orbit_sensor_solver_options(scene):
    from factors.sensors import OrbitSensor

    m = scene.models[0]
    s = OrbitSensor(m, scene.frame, solver_options={"tol_px": 1e-10, "n_scan": 8})
    p = scene.points_enu_m[:5]
    a = s.project_jacobians(p)
    c, r = m.project_ecef(scene.points_ecef[:5], margin_rows=50.0, tol_px=1e-10)
    np.testing.assert_allclose(a.col, c, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.row, r, rtol=0, atol=1e-9)
    assert s.with_params(s.params).solver_options == {"tol_px": 1e-10, "n_scan": 8}
    with pytest.raises(ValueError, match="solver_options"):
        OrbitSensor(m, scene.frame, solver_options={"margin_rows": 3.0})
