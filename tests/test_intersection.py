"""Space intersection: real Pleiades geometry with simulated measurements, covariance
calibration (NEES), a closed-form two-ray case, degenerate input, and GTSAM = batch."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from estimation import INTERSECTION_STATUS, IntersectionError, intersect
from factors import RPCModel, metres_per_degree, read_rpc
from studies.scenes import rpc_scene

from .conftest import rpc_path

ATOL_M = 1e-6  # metres: noise-free recovery
AGREE_M = 1e-6  # metres: batch vs GTSAM estimates
AGREE_M2 = 1e-9  # m^2: batch vs GTSAM covariances
SIGMA_PX = 0.5

TRI = [f"s2p_phr1a_calanques{i}_RPC.XML" for i in (1, 2, 3)]
PAIR = [f"s2p_phr1b_reunion_pair{i}_RPC.xml" for i in (1, 2)]
PAIR_CROP = (0.0, 1023.0, 0.0, 1023.0)  # the s2p crop RPCs model 1024 x 1024 crops


def _models(names):
    return [read_rpc(rpc_path(n)) for n in names]


def _errors_enu_m(res, scene):
    m_lon, m_lat = metres_per_degree(scene.lat_deg, scene.h_m)
    return np.stack([(res.lon_deg - scene.lon_deg) * m_lon, (res.lat_deg - scene.lat_deg) * m_lat, res.h_m - scene.h_m], -1)


@pytest.mark.parametrize("names, box", [(TRI, None), (PAIR, PAIR_CROP)], ids=["tri-stereo", "pair"])
def test_noise_free_points_are_recovered(names, box):
    models = _models(names)
    scene = rpc_scene(models, 500, np.random.default_rng(20), image_box=box)
    res = intersect(models, scene.col, scene.row, sigma_px=SIGMA_PX)
    e = _errors_enu_m(res, scene)
    assert np.abs(e).max() < ATOL_M
    assert np.nanmax(np.abs(res.residuals_px)) < 1e-6
    assert res.converged.all() and (res.status == 0).all()


@pytest.mark.parametrize("names, box", [(TRI, None), (PAIR, PAIR_CROP)], ids=["tri-stereo", "pair"])
def test_covariance_is_calibrated(names, box):
    """Over 4000 points the mean NEES lies in the 99 % band of its chi2(3) mean, and
    each axis' standardised error has a standard deviation within 5 % of 1.

    Band: the mean of n chi2(3) draws has sd sqrt(6/n); 99 % two-sided is
    +-2.576 sd (+-0.10 at n = 4000). The 5 % band on a standard deviation is
    about 3 sd of its sampling error (1/sqrt(2n) = 1.1 %).
    """
    models = _models(names)
    rng = np.random.default_rng(21)
    scene = rpc_scene(models, 4000, rng, image_box=box)
    col, row = scene.noisy(SIGMA_PX, rng)
    res = intersect(models, col, row, sigma_px=SIGMA_PX)
    e = _errors_enu_m(res, scene)
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(res.cov_enu_m2), e)
    n = nees.size
    half = stats.norm.ppf(0.995) * np.sqrt(6.0 / n)
    assert abs(nees.mean() - 3.0) < half, nees.mean()
    z = e / res.sigma_enu_m
    assert np.all(np.abs(z.std(axis=0) - 1.0) < 0.05), z.std(axis=0)
    # the a-posteriori variance factor estimates (sigma_true / sigma_given)^2 = 1
    dof = res.dof.sum()
    assert abs(res.variance_factor - 1.0) < stats.norm.ppf(0.995) * np.sqrt(2.0 / dof)


def test_gtsam_and_batch_give_one_answer():
    models = _models(TRI)
    rng = np.random.default_rng(22)
    scene = rpc_scene(models, 60, rng)
    col, row = scene.noisy(SIGMA_PX, rng)
    col[5, 1] = row[5, 1] = np.nan  # a point seen in two of the three images
    sig = np.array([0.4, 0.5, 0.7])
    rb = intersect(models, col, row, sigma_px=sig)
    rg = intersect(models, col, row, sigma_px=sig, solver="gtsam")
    m_lon, m_lat = metres_per_degree(rb.lat_deg, rb.h_m)
    d = np.stack([(rb.lon_deg - rg.lon_deg) * m_lon, (rb.lat_deg - rg.lat_deg) * m_lat, rb.h_m - rg.h_m], -1)
    assert np.abs(d).max() < AGREE_M
    assert np.abs(rb.cov_enu_m2 - rg.cov_enu_m2).max() < AGREE_M2
    np.testing.assert_allclose(rb.residuals_px, rg.residuals_px, atol=1e-5)
    assert rb.n_obs[5] == 2 and rb.dof[5] == 1


def _affine_camera(theta_deg, gsd_m, lon0=7.0, lat0=45.0, h0=500.0):
    """A first-order RPC: col = (E cos t - U sin t)/g, row = N/g at (lon0, lat0, h0).

    Its ray (the direction along which col and row do not change) is (sin t, 0, cos t)."""
    m_lon, m_lat = metres_per_degree(lat0, h0)
    t = np.radians(theta_deg)
    ls, ps, hs, cs, rs = 0.01, 0.01, 100.0, 1000.0, 1000.0  # normalisation scales
    z = np.zeros(20)
    sn, ln, d = z.copy(), z.copy(), z.copy()
    sn[1] = np.cos(t) / gsd_m * m_lon * ls / cs  # d col / d L
    sn[3] = -np.sin(t) / gsd_m * hs / cs  # d col / d H
    ln[2] = 1.0 / gsd_m * m_lat * ps / rs  # d row / d P
    d[0] = 1.0
    return RPCModel(
        line_off=5000.0, samp_off=5000.0, lat_off=lat0, long_off=lon0, height_off=h0,
        line_scale=rs, samp_scale=cs, lat_scale=ps, long_scale=ls, height_scale=hs,
        line_num_coeff=ln, line_den_coeff=d, samp_num_coeff=sn, samp_den_coeff=d,
    )


@pytest.mark.parametrize("theta_deg", [5.0, 20.0, 35.0])
def test_two_ray_covariance_closed_form(theta_deg):
    """Two affine cameras at +-theta: sigma_E = g s / (sqrt 2 cos t), sigma_N = g s / sqrt 2,
    sigma_U = g s / (sqrt 2 sin t), no correlation."""
    g, s = 0.7, 0.5
    cams = [_affine_camera(theta_deg, g), _affine_camera(-theta_deg, g)]
    res = intersect(cams, [[5000.0, 5000.0]], [[5000.0, 5000.0]], sigma_px=s)
    t = np.radians(theta_deg)
    expected = np.diag([(g * s) ** 2 / (2 * np.cos(t) ** 2), (g * s) ** 2 / 2, (g * s) ** 2 / (2 * np.sin(t) ** 2)])
    np.testing.assert_allclose(res.cov_enu_m2[0], expected, rtol=1e-6, atol=1e-12)
    assert res.angle_deg[0] == pytest.approx(2 * theta_deg, abs=1e-6)
    assert (res.lon_deg[0], res.lat_deg[0], res.h_m[0]) == pytest.approx((7.0, 45.0, 500.0), abs=1e-9)


# ---------------------------------------------------------------- degenerate
def test_degenerate_input_is_reported_per_point():
    models = _models(TRI)
    scene = rpc_scene(models, 6, np.random.default_rng(23))
    col, row = scene.col.copy(), scene.row.copy()
    col[0, 1:] = row[0, 1:] = np.nan  # seen once
    col[1, 2] = np.inf  # infinite measurement
    row[2, 0] = np.nan  # col without row
    with pytest.raises(IntersectionError) as exc:
        intersect(models, col, row)
    assert exc.value.indices.tolist() == [0, 1, 2]
    assert exc.value.status.tolist() == [2, 4, 4]
    res = intersect(models, col, row, allow_failures=True)
    assert res.status.tolist() == [2, 4, 4, 0, 0, 0]
    assert np.isnan(res.lon_deg[:3]).all() and np.isfinite(res.lon_deg[3:]).all()
    assert set(INTERSECTION_STATUS) >= set(res.status.tolist())


def test_near_parallel_rays_are_refused():
    cams = [_affine_camera(0.3, 0.7), _affine_camera(-0.3, 0.7)]
    res = intersect(cams, [[5000.0, 5000.0]], [[5000.0, 5000.0]], allow_failures=True)
    assert res.status[0] == 3 and res.angle_deg[0] == pytest.approx(0.6, abs=1e-6)
    ok = intersect(cams, [[5000.0, 5000.0]], [[5000.0, 5000.0]], min_angle_deg=0.5)
    assert ok.sigma_enu_m[0, 2] > 30.0  # the height is poorly determined, as the covariance says


def test_points_outside_the_domain_are_refused():
    cams = [_affine_camera(20.0, 0.7), _affine_camera(-20.0, 0.7)]
    # 0.03 deg east of the centre: 3 longitude scales (0.01 deg) out of the models' box
    (c0, r0), (c1, r1) = cams[0].project(7.03, 45.0, 500.0), cams[1].project(7.03, 45.0, 500.0)
    res = intersect(cams, [[c0, c1]], [[r0, r1]], allow_failures=True)
    assert res.status[0] == 5
    inside = intersect(cams, [[c0, c1]], [[r0, r1]], domain_margin=None)
    assert inside.lon_deg[0] == pytest.approx(7.03, abs=1e-9)


def test_bad_arguments():
    models = _models(TRI)
    with pytest.raises(TypeError, match="sequence of RPCModel"):
        intersect(models[0], [[1.0]], [[1.0]])
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        intersect(models, np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="sigma_px"):
        intersect(models, np.zeros((1, 3)), np.zeros((1, 3)), sigma_px=0.0)
    with pytest.raises(ValueError, match="solver"):
        intersect(models, np.zeros((1, 3)), np.zeros((1, 3)), solver="lm")


# ---------------------------------------------------------------- chunking
def _assert_same_result(a, b):
    for f in ("lon_deg", "lat_deg", "h_m", "cov_enu_m2", "residuals_px", "iterations", "converged", "status",
              "n_obs", "angle_deg", "chi2", "dof"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.variance_factor == b.variance_factor or (np.isnan(a.variance_factor) and np.isnan(b.variance_factor))


@pytest.mark.parametrize("weights", ["sigma", "cov"])
def test_chunked_equals_one_pass(weights):
    """Chunks of 37 points give bit for bit the result of one pass over 300 points, failures included."""
    models = _models(TRI)
    rng = np.random.default_rng(24)
    scene = rpc_scene(models, 300, rng)
    col, row = scene.noisy(SIGMA_PX, rng)
    col[3, 1:] = row[3, 1:] = np.nan  # seen once (status 2), in the first chunk
    col[100, 2] = np.inf  # status 4, in the third
    col[299, 0] = np.nan  # col without row, in the last (a chunk of 4 points)
    h0 = scene.h_m + rng.normal(0.0, 50.0, scene.h_m.size)
    if weights == "sigma":
        kw = dict(sigma_px=rng.uniform(0.3, 0.8, col.shape))
    else:
        A = rng.normal(0.0, 0.3, col.shape + (2, 2))
        kw = dict(cov_px2=A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(2))
    one = intersect(models, col, row, h0_m=h0, allow_failures=True, chunk_points=col.shape[0], **kw)
    chunked = intersect(models, col, row, h0_m=h0, allow_failures=True, chunk_points=37, **kw)
    _assert_same_result(chunked, one)
    assert one.status[[3, 100, 299]].tolist() == [2, 4, 4] and (np.delete(one.status, [3, 100, 299]) == 0).all()
    # the error path: the same failing points reported, with the full result attached
    with pytest.raises(IntersectionError) as e1:
        intersect(models, col, row, h0_m=h0, chunk_points=col.shape[0], **kw)
    with pytest.raises(IntersectionError) as e2:
        intersect(models, col, row, h0_m=h0, chunk_points=37, **kw)
    assert str(e1.value) == str(e2.value)
    assert e2.value.indices.tolist() == [3, 100, 299] and e2.value.status.tolist() == [2, 4, 4]
    _assert_same_result(e2.value.result, one)


def test_chunking_options_and_input_errors():
    models = _models(TRI)
    z = np.zeros((5, 3))
    with pytest.raises(ValueError, match="chunk_points"):
        intersect(models, z, z, chunk_points=0)
    # input errors are those of one pass, whatever the chunk size
    for chunk in (2, 5):
        with pytest.raises(ValueError, match="not both"):
            intersect(models, z, z, sigma_px=1.0, cov_px2=np.eye(2), chunk_points=chunk)
        with pytest.raises(ValueError, match="sigma_px"):
            intersect(models, z, z, sigma_px=np.r_[1.0, 1.0, -1.0], chunk_points=chunk)
        with pytest.raises(ValueError, match="cov_px2"):
            intersect(models, z, z, cov_px2=-np.eye(2), chunk_points=chunk)
