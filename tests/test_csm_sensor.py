"""usgscsm cameras as `Sensor`s on their own bodies (factors.sensors.CSMSensor) and the
ellipsoid as a property of the frame (factors.geodesy.Ellipsoid).

Truths: the closed-form ellipsoid formulas (Torge and Mueller), the camera's own usgscsm
projection (checked against usgscsm in test_csm.py), re-solved central differences with other
steps for the Jacobians.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from factors import LocalFrame, read_rpc
from factors.csm import read_csm
from factors.geodesy import WGS84, Ellipsoid, ecef2geodetic, frame_from_dict, geodetic2ecef, metres_per_degree
from factors.sensors import CSMSensor, RPCSensor, make_sensor
from tests.conftest import rpc_path

DATA = Path(__file__).parent / "data" / "csm"
NAMES = ("constVelocityLineScan", "orbitalLineScan", "flippedOrbitalLineScan", "ctxLineScan", "toughLroNacLineScan",
         "simpleFramerISD", "orbitalFramer", "jitterFramer", "dawnfc_radtan")
MARS = Ellipsoid(3396190.0, 3376200.0, "Mars")
# simpleFramerISD's transverse distortion (x_d = y, y_d = x: both focal-plane axes from one)
# is not inverted by usgscsm's undistortion: its imageToGround then groundToImage returns the
# input sample as both line and sample (asserted below), so that camera has no round trip
SWAPPED = "simpleFramerISD"


# ------------------------------------------------------------------ the ellipsoid
def _closed_form(lon_deg, lat_deg, h, a, b):
    lam, phi = np.radians(lon_deg), np.radians(lat_deg)
    e2 = 1 - (b / a) ** 2
    n = a / np.sqrt(1 - e2 * np.sin(phi) ** 2)
    return np.stack([(n + h) * np.cos(phi) * np.cos(lam), (n + h) * np.cos(phi) * np.sin(lam),
                     (n * (1 - e2) + h) * np.sin(phi)], -1)


@pytest.mark.parametrize("ell", [MARS, Ellipsoid(1737400.0, 1737400.0, "Moon"), Ellipsoid(289000.0, 229000.0)])
def test_geodetic_on_another_body_is_the_closed_form(ell):
    rng = np.random.default_rng(3)
    lon, lat, h = rng.uniform(-180, 180, 200), rng.uniform(-90, 90, 200), rng.uniform(-8000, 20000, 200)
    p = geodetic2ecef(lon, lat, h, ell)
    assert np.abs(p - _closed_form(lon, lat, h, ell.a_m, ell.b_m)).max() < 1e-6
    lo, la, hh = ecef2geodetic(p, ell)
    assert np.abs(la - lat).max() < 1e-10 and np.abs(hh - h).max() < 1e-6
    assert np.abs(((lo - lon + 180) % 360) - 180).max() < 1e-10
    assert np.allclose(geodetic2ecef(0.0, 90.0, 0.0, ell), [0, 0, ell.b_m], atol=1e-6)
    # local scales: the derivative of the closed form
    d = 1e-6
    dp = (_closed_form(10.0, 30.0 + d, 0.0, ell.a_m, ell.b_m) - _closed_form(10.0, 30.0 - d, 0.0, ell.a_m, ell.b_m))
    assert metres_per_degree(30.0, 0.0, ell)[1] == pytest.approx(np.linalg.norm(dp) / (2 * d), rel=1e-8)


def test_a_frame_on_mars_is_consistent_and_round_trips_through_json():
    fr = LocalFrame(77.3, 17.9, -1500.0, MARS)
    p = fr.geodetic2enu(77.31, 17.88, -1400.0)
    lon, lat, h = fr.enu2geodetic(p)
    assert (float(lon), float(lat), float(h)) == pytest.approx((77.31, 17.88, -1400.0), abs=1e-9)
    assert np.allclose(fr.origin_ecef, _closed_form(77.3, 17.9, -1500.0, MARS.a_m, MARS.b_m), atol=1e-6)
    _, J = fr.geodetic2enu_jacobian(77.31, 17.88, -1400.0)
    d = 1e-5
    num = (fr.geodetic2enu(77.31, 17.88 + d, -1400.0) - fr.geodetic2enu(77.31, 17.88 - d, -1400.0)) / (2 * d)
    assert np.abs(J[:, 1] - num).max() < 1e-3  # m/deg, ~59 km/deg on Mars
    back = frame_from_dict(fr.to_dict())
    assert back == fr and back.ellipsoid.name == "Mars"
    assert "ellipsoid" not in LocalFrame(1.0, 2.0, 3.0).to_dict()
    assert LocalFrame(1.0, 2.0, 3.0) == LocalFrame(1.0, 2.0, 3.0, WGS84)
    assert fr != LocalFrame(77.3, 17.9, -1500.0)


@pytest.mark.parametrize("bad, words", [
    ({"lon_deg": 1, "lat_deg": 2}, "lacks `h_m`"),
    ({"lon_deg": 1, "lat_deg": 2, "h_m": 0, "body": "Mars"}, "unknown field(s) ['body']"),
    ({"lon_deg": 1, "lat_deg": 2, "h_m": True}, "h_m` must be a finite number"),
    ({"lon_deg": 1, "lat_deg": 2, "h_m": 0, "ellipsoid": {"a_m": 1.0}}, "lacks `b_m`"),
    ({"lon_deg": 1, "lat_deg": 2, "h_m": 0, "ellipsoid": {"a_m": 1.0, "b_m": 2.0}}, "exceeds the equatorial"),
    ({"lon_deg": 1, "lat_deg": 2, "h_m": 0, "ellipsoid": {"a_m": -1.0, "b_m": 2.0}}, "a_m` of an ellipsoid"),
])
def test_bad_frames_are_refused_by_field(bad, words):
    with pytest.raises(ValueError, match=None) as exc:
        frame_from_dict(bad, "block.frame")
    assert words in str(exc.value) and "block.frame" in str(exc.value)


# ------------------------------------------------------------------ the sensor
@pytest.fixture(scope="module", params=NAMES)
def sensor(request):
    cam = read_csm(DATA / f"{request.param}.json")
    return request.param, CSMSensor(cam, CSMSensor.default_frame(cam))


def _image_points(s, n=300, seed=1):
    """Random pixels and heights whose rays meet the surface (usgscsm's synthetic test ISDs
    look past their sphere near the corners: those get status 5, checked here against
    usgscsm's own miss flag)."""
    rng = np.random.default_rng(seed)
    c0, c1, r0, r1 = s.image_box
    lo, hi = s.height_range_m
    c, r, h = rng.uniform(c0 + 1, c1 - 1, n), rng.uniform(r0 + 1, r1 - 1, n), rng.uniform(lo, hi, n)
    _, st = s.localize(c, r, h)
    missed = s.camera.image_to_ground_ecef(r + 0.5, c + 0.5, h, full_output=True)[3]
    # (the localisation's height, corrected to a geodetic one, differs from h by millimetres:
    # a ray grazing the surface may miss at one and not the other)
    assert np.mean((st == 5) == missed) > 0.95 and set(st.tolist()) <= {0, 5}
    keep = st == 0
    assert keep.mean() > 0.3
    return c[keep], r[keep], h[keep]


def test_localize_then_project_round_trips(sensor):
    """Pixels to ground at a geodetic height and back: the pixel within 1e-6 px, the height
    within 1e-5 m (usgscsm's own (a + h, b + h) surface corrected to the geodetic height).
    usgscsm's rolling-shutter jitter is constant within a line, so a round trip may land in
    the neighbouring line's bin: there (jitterFramer only) the tolerance is the jitter's size."""
    name, s = sensor
    c, r, h = _image_points(s)
    if name == SWAPPED:
        x, y, z = s.camera.image_to_ground_ecef(r + 0.5, c + 0.5, h)
        line, sample = s.camera.ground_to_image_ecef(x, y, z)
        assert np.allclose(line, c + 0.5, atol=1e-9) and np.allclose(sample, c + 0.5, atol=1e-9)
        return
    p, st = s.localize(c, r, h)
    assert (st == 0).all(), name
    _, _, hh = s.frame.enu2geodetic(p)
    assert np.abs(hh - h).max() < 1e-5, name
    pr = s.project(p)
    assert (pr.status == 0).all(), name
    err = np.hypot(pr.col - c, pr.row - r)
    tol = 0.1 if name == "jitterFramer" else 1e-6
    assert err.max() < tol, (name, err.max())


def test_pixels_are_usgscsm_pixels_shifted_to_centres(sensor):
    """(col, row) = (sample - 0.5, line - 0.5) of usgscsm's groundToImage of the same point."""
    name, s = sensor
    c, r, h = _image_points(s, 50, seed=2)
    p, _ = s.localize(c, r, h)
    G = s.frame.enu2ecef(p)
    line, sample = s.camera.ground_to_image_ecef(G[:, 0], G[:, 1], G[:, 2])[:2]
    pr = s.project(p)
    assert np.abs(pr.col - (sample - 0.5)).max() < 1e-9 and np.abs(pr.row - (line - 0.5)).max() < 1e-9


def _resolved_jacobians(s, p, h_rot=3e-7):
    """Central differences of the full (re-solved) projection, other steps than the sensor's
    (0.3 and 0.37 of its steps, which are a hundredth of the ground sample distance)."""
    h_point, h_param = 0.3 * s._step_m, 0.37 * s._step_m
    k = len(s.params)
    Jp, Jq = np.zeros((len(p), 2, 3)), np.zeros((len(p), 2, k))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h_point
        a, b = s.project(p + d), s.project(p - d)
        Jp[:, :, j] = np.column_stack([a.col - b.col, a.row - b.row]) / (2 * h_point)
    for j in range(k):
        hq = h_rot if s.param_units[j] == "rad" else h_param
        d = np.zeros(k)
        d[j] = hq
        a, b = s.with_params(s.params + d).project(p), s.with_params(s.params - d).project(p)
        Jq[:, :, j] = np.column_stack([a.col - b.col, a.row - b.row]) / (2 * hq)
    return Jp, Jq


def test_jacobians_match_resolved_differences(sensor):
    """J_point and J_params against re-solved differences: 95 % of the points within 1e-5 of
    the largest entry, all within 2e-3 (usgscsm's 8-point Lagrange interpolation switches its
    window at every sample, a kink the two step sizes straddle differently). jitterFramer: the
    re-solved projection jumps where a step crosses a line (the jitter is constant within a
    line), so there only the 95 %."""
    name, s = sensor
    if name == SWAPPED:
        pytest.skip("usgscsm's image-to-ground does not invert this camera's projection (SWAPPED)")
    c, r, h = _image_points(s, 200, seed=4)
    p, _ = s.localize(c, r, h)
    pr = s.project_jacobians(p)
    assert (pr.status == 0).all()
    Jp, Jq = _resolved_jacobians(s, p)
    ep = np.abs(Jp - pr.J_point).max(axis=(1, 2)) / np.abs(pr.J_point).max()
    scale = np.abs(pr.J_params).max(axis=(0, 1))
    live = scale > 0
    eq = (np.abs(Jq - pr.J_params)[:, :, live] / scale[live]).max(axis=(1, 2))
    for e in (ep, eq):
        assert np.quantile(e, 0.95) < 1e-5, (name, np.quantile(e, 0.95))
        assert e.max() < 2e-3 or name == "jitterFramer", (name, e.max())
    # the focal bias and every other usgscsm parameter moves the image of a line scanner
    assert live.all() if s.is_line_scanner else live[:6].all()


def test_a_point_behind_the_camera_or_outside_the_time_range_gets_a_status():
    cam = read_csm(DATA / "ctxLineScan.json")
    s = CSMSensor(cam, CSMSensor.default_frame(cam))
    p, _ = s.localize(np.array([2500.0]), np.array([3000.0]), np.array([0.0]))
    G = s.frame.enu2ecef(p)[0]
    P, _ = cam._sensor(cam.image_time(np.array([3000.5])))
    behind = s.frame.ecef2enu(P[0] + (P[0] - G))  # mirrored through the sensor
    far = p[0] + np.array([0.0, 400e3, 0.0])  # 400 km north: beyond the image's ephemeris
    pr = s.project_jacobians(np.vstack([p[0], behind, far]))
    assert pr.status.tolist()[0] == 0 and pr.status[1] in (2, 3) and pr.status[2] in (1, 3)
    assert np.isnan(pr.J_params[1:]).all() and np.isfinite(pr.J_params[0]).all()


def test_one_estimation_cannot_mix_bodies():
    ctx = read_csm(DATA / "ctxLineScan.json")
    with pytest.raises(ValueError, match="camera is on Mars .* frame on WGS84"):
        CSMSensor(ctx, LocalFrame(77.3, 17.9, 0.0))
    rpc = read_rpc(rpc_path("s2p_phr1a_calanques1_RPC.XML"))
    with pytest.raises(ValueError, match="an RPC is defined on WGS84, but the frame is on Mars"):
        make_sensor("rpc", rpc, LocalFrame(5.5, 43.3, 0.0, MARS))
    assert isinstance(make_sensor("rpc", rpc, LocalFrame(5.5, 43.3, 0.0)), RPCSensor)


def test_default_prior_sigmas_follow_the_keywords():
    cam = read_csm(DATA / "ctxLineScan.json")
    s = CSMSensor(cam, CSMSensor.default_frame(cam))
    sig = s.prior_sigmas(position_m=50.0, focal_m=0.02)
    assert sig.shape == (16,) and (sig[:3] == 50.0).all() and sig[15] == 0.02 and sig[6] == 100.0
    with pytest.raises(ValueError, match="unknown a-priori sigma keyword"):
        s.prior_sigmas(angle_rad=1.0)
    fr = read_csm(DATA / "dawnfc_radtan.json")
    assert CSMSensor(fr, CSMSensor.default_frame(fr)).prior_sigmas().tolist() == [100.0] * 3 + [1e-3] * 3


# ------------------------------------------------------------------ in the estimation layer
@pytest.mark.parametrize("isd, free", [("dawnfc_radtan", None),
                                       ("ctxLineScan", ("it_pos_bias", "ct_pos_bias", "omega_bias", "kappa_bias"))])
def test_resection_recovers_a_csm_camera_within_its_covariance(isd, free):
    """`estimation.resect_sensor` (GTSAM) on a usgscsm camera of Vesta or Mars, trials with
    the truth drawn from the prior and 15 GCPs at 0.3 px (25 trials); the NEES of the free parameters
    averages its dof within the 99 % band."""
    from scipy import stats

    from estimation.sensor_resection import resect_sensor

    cam = read_csm(DATA / f"{isd}.json")
    nominal = CSMSensor(cam, CSMSensor.default_frame(cam), free=free)
    rng = np.random.default_rng(11)
    sig = nominal.prior_sigmas()
    nees = []
    for _ in range(25):
        truth = nominal.with_params(nominal.params + sig * rng.standard_normal(sig.size))
        c, r, h = _image_points(truth, 30, seed=int(rng.integers(1 << 30)))
        c, r, h = c[:15], r[:15], h[:15]
        p, st = truth.localize(c, r, h)
        assert (st == 0).all()
        res = resect_sensor(nominal, p, c + 0.3 * rng.standard_normal(c.size), r + 0.3 * rng.standard_normal(c.size),
                            sigma_px=0.3)
        e = res.params - truth.params
        nees.append(e @ np.linalg.solve(res.cov, e))
    lo, hi = stats.chi2.ppf([0.005, 0.995], 25 * sig.size) / 25
    assert lo <= np.mean(nees) <= hi, (np.mean(nees), lo, hi)


def test_dem_positioning_refuses_a_camera_of_another_body():
    """DEMs are read as the Earth's (WGS84/EGM96 heights): a Mars camera is refused by name
    rather than intersected with a DEM whose coordinates mean something else."""
    from estimation.dem import DEM, locate_on_dem

    cam = read_csm(DATA / "ctxLineScan.json")
    s = CSMSensor(cam, CSMSensor.default_frame(cam))
    from affine import Affine

    dem = DEM(np.zeros((4, 4)), Affine(0.01, 0, 77.2, 0, -0.01, 17.9), "EPSG:4326")
    with pytest.raises(ValueError, match="the sensor is on Mars"):
        locate_on_dem(s, [100.0], [100.0], dem, dem_sigma_m=1.0)
