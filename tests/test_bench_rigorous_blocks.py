"""The rigorous-block simulators (`studies.rigorous_blocks`) against independent truths, a smoke run of
their benchmark (`studies.bench_rigorous_blocks`), and the full benchmark under ``-m bench``.

Independent references: GTSAM's own pinhole camera (``PinholeCameraCal3_S2``
and ``GenericProjectionFactorCal3_S2``) for the frame block; for every kind
the true sensors' projections, the noise statistics (chi-square of the
residuals at the truth with the stated sigma) and the ray counts.
Statistical bands are two-sided at 99.9 % (seeded: a failure is a bug, not
bad luck, one time in a thousand).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from studies import rigorous_blocks as rb

gtsam = pytest.importorskip("gtsam")

ATOL_PX = 1e-6  # GTSAM's camera and the package's FrameSensor: the same pixel to a micro-pixel
SEED = 7
P_BAND = 1e-3


def _band(dof, p=P_BAND):
    """Two-sided (1 - p) interval of chi2(dof)."""
    return stats.chi2.ppf(p / 2, dof), stats.chi2.isf(p / 2, dof)


@pytest.fixture(scope="module")
def frame_sim():
    return rb.simulate_frame_block(6, 400, 20, SEED, n_check=10)


@pytest.fixture(scope="module")
def pushbroom_sim():
    return rb.simulate_pushbroom_block(4, 300, 20, SEED, n_check=10)


@pytest.fixture(scope="module")
def ephemeris_sim():
    return rb.simulate_ephemeris_block(3, 150, 10, SEED, n_check=5)


@pytest.fixture(params=["frame", "pushbroom", "ephemeris"])
def sim(request):
    return request.getfixturevalue(f"{request.param}_sim")


# ------------------------------------------------------------------ GTSAM's camera
def test_gtsam_camera_equals_frame_sensor(frame_sim):
    """Every observation: GTSAM's PinholeCameraCal3_S2 with the converted pose (true EO, and nominal EO
    against the block's own sensors) projects the true point to the package's pixel within 1e-6 px."""
    s = frame_sim
    o = s.block.observations
    K = gtsam.Cal3_S2(*(float(x) for x in s.calibration))
    for m, (true, nominal) in enumerate(zip(s.truth_sensors, s.block.sensors)):
        k = np.flatnonzero(o.image == m)
        P = s.truth_enu_m[o.point[k]]
        for T, sensor in ((s.world_T_camera_true[m], true), (s.world_T_camera_nominal[m], nominal)):
            cam = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(T), K)
            uv = np.array([cam.project(p) for p in P])
            np.testing.assert_allclose(uv, sensor.project(P).pixels, rtol=0, atol=ATOL_PX)


def test_world_T_camera_axes():
    """Closed form: omega = phi = kappa = 0 looks straight down with image x east: GTSAM's camera x is east,
    y (image down) south, z (forward) down; the principal point is the image centre."""
    T = rb.world_T_camera([[1.0, 2.0, 3.0]], [[0.0, 0.0, 0.0]])[0]
    np.testing.assert_array_equal(T[:3, :3], np.diag([1.0, -1.0, -1.0]))
    np.testing.assert_array_equal(T[:3, 3], [1.0, 2.0, 3.0])
    from factors.frame import FrameIO

    io = FrameIO(f_mm=120.0, x0_mm=0.024, y0_mm=-0.012, pixel_size_mm=0.012, n_cols=8000, n_rows=6000)
    np.testing.assert_allclose(rb.cal3_s2_parameters(io), [1e4, 1e4, 0.0, 3999.5 + 2.0, 2999.5 + 1.0], rtol=1e-15)
    with pytest.raises(ValueError, match="distortion"):
        rb.cal3_s2_parameters(FrameIO(f_mm=120.0, x0_mm=0.0, y0_mm=0.0, pixel_size_mm=0.012, n_cols=10, n_rows=10,
                                      k1=1e-5))


def test_gtsam_factors_at_the_truth_see_only_the_noise(frame_sim):
    """GTSAM's projection factors of the benchmark graph, at the true poses and points: their summed error
    is half the sum of the squared whitened noise (the observations minus the true pixels), to 1e-9."""
    from studies.bench_rigorous_blocks import gtsam_frame_graph

    s = frame_sim
    graph, _, pose_keys, point_keys, _ = gtsam_frame_graph(s)
    v = gtsam.Values()
    for m, k in enumerate(pose_keys):
        v.insert(k, gtsam.Pose3(s.world_T_camera_true[m]))
    for i, k in enumerate(point_keys):
        v.insert(k, s.truth_enu_m[i])
    o = s.block.observations
    err = sum(graph.at(j).error(v) for j in range(o.point.size))
    d = (np.column_stack([o.col, o.row]) - s.true_pixels) / o.sigma_px[:, None]
    assert err == pytest.approx(0.5 * np.sum(d**2), rel=1e-9)


# ------------------------------------------------------------------ the simulated data
def test_observations_are_true_projections_plus_noise(sim):
    """The true sensors project the true points onto ``true_pixels``; observations minus them are
    N(0, sigma_px^2): their whitened sum of squares is chi2(2K); no residual beyond 5 sigma."""
    o = sim.block.observations
    for m, sensor in enumerate(sim.truth_sensors):
        k = np.flatnonzero(o.image == m)
        pr = sensor.project(sim.truth_enu_m[o.point[k]])
        assert pr.ok.all()
        np.testing.assert_allclose(pr.pixels, sim.true_pixels[k], rtol=0, atol=ATOL_PX)
    d = (np.column_stack([o.col, o.row]) - sim.true_pixels) / sim.sigma_px
    assert not sim.blunder.any()
    lo, hi = _band(d.size)
    assert lo < np.sum(d**2) < hi
    assert np.abs(d).max() < 5.0
    np.testing.assert_array_equal(o.sigma_px, sim.sigma_px)


def test_every_point_in_exactly_three_images(sim):
    """Three observations per point, of three different images, inside each image by the border;
    pushbroom and ephemeris: one image of each view direction ((ix + iy) mod 3 of the grid)."""
    b = sim.block
    o = b.observations
    N = len(b.points.ids)
    np.testing.assert_array_equal(np.bincount(o.point, minlength=N), 3)
    np.testing.assert_array_equal(o.point, np.repeat(np.arange(N), 3))  # point-major
    imgs = np.sort(o.image.reshape(N, 3), axis=1)
    assert np.all(np.diff(imgs, axis=1) > 0)
    for m, sensor in enumerate(sim.truth_sensors):
        c0, c1, r0, r1 = sensor.image_box
        k = o.image == m
        col, row = sim.true_pixels[k].T
        bc, br = rb.BORDER_FRACTION * (c1 - c0), rb.BORDER_FRACTION * (r1 - r0)
        assert np.all((col >= c0 + bc) & (col <= c1 - bc) & (row >= r0 + br) & (row <= r1 - br))
    if sim.kind != "frame":
        ix, iy, _ = rb.grid_offsets(len(b.images), 1.0, 1.0)
        cls = ((ix + iy) % 3)[imgs]
        np.testing.assert_array_equal(np.sort(cls, axis=1), np.tile([0, 1, 2], (N, 1)))


def test_truth_is_the_nominal_plus_a_prior_draw(sim):
    """True minus nominal parameters, in prior sigmas: chi2(M k); the nominal are the block's sensors'
    ``params`` and the priors its images' ``prior_sigmas``; the truth differs in every parameter."""
    b = sim.block
    np.testing.assert_array_equal(sim.nominal_params, np.array([s.params for s in b.sensors]))
    np.testing.assert_array_equal(sim.prior_sigmas, np.array([im.prior_sigmas for im in b.images]))
    np.testing.assert_array_equal(sim.truth_params, np.array([s.params for s in sim.truth_sensors]))
    assert tuple(b.sensors[0].param_names) == sim.param_names
    z = (sim.truth_params - sim.nominal_params) / sim.prior_sigmas
    lo, hi = _band(z.size)
    assert lo < np.sum(z**2) < hi
    assert np.all(z != 0)
    k = {"frame": 6, "pushbroom": 18, "ephemeris": len(rb.EPHEMERIS_FREE)}[sim.kind]
    assert sim.truth_params.shape == (len(b.images), k)
    if sim.kind == "ephemeris":
        assert sim.param_names == rb.EPHEMERIS_FREE


def test_points_roles_and_survey(sim):
    """GCPs first (surveyed: truth + N(0, 0.3 m) per axis, covariance 0.09 I), then check points (exact
    truth), then tie points (unknown); the geodetic truth is the ENU truth in the block's frame."""
    b = sim.block
    p = b.points
    fr = b.frame
    role = p.role
    g, c, t = role == "gcp", role == "check", role == "tie"
    assert list(role[: g.sum()]) == ["gcp"] * int(g.sum()) and t[-1]
    np.testing.assert_allclose(fr.geodetic2enu(sim.lon_deg, sim.lat_deg, sim.h_m), sim.truth_enu_m, atol=1e-6)
    e = fr.geodetic2enu(p.lon_deg[g], p.lat_deg[g], p.h_m[g]) - sim.truth_enu_m[g]
    lo, hi = _band(e.size)
    assert lo < np.sum(e**2) / rb.GCP_SIGMA_M**2 < hi
    np.testing.assert_array_equal(p.cov_enu_m2[g], np.broadcast_to(np.eye(3) * rb.GCP_SIGMA_M**2, (g.sum(), 3, 3)))
    np.testing.assert_allclose(fr.geodetic2enu(p.lon_deg[c], p.lat_deg[c], p.h_m[c]), sim.truth_enu_m[c], atol=1e-6)
    assert np.all(np.isnan(p.lon_deg[t]))


def test_blunders_one_per_tie_point():
    """blunder_rate 5 %: round(0.05 K) blunders of 5-50 px (beyond the noise), in tie points, at most one
    per point; every other observation is the truth plus noise."""
    s = rb.simulate_frame_block(4, 300, 10, SEED, blunder_rate=0.05)
    o = s.block.observations
    assert s.blunder.sum() == round(0.05 * o.point.size)
    bp = o.point[s.blunder]
    assert np.unique(bp).size == bp.size and np.all(s.block.points.role[bp] == "tie")
    size = np.hypot(o.col - s.true_pixels[:, 0], o.row - s.true_pixels[:, 1])
    assert size[s.blunder].min() > 5 - 5 * s.sigma_px and size[s.blunder].max() < 50 + 5 * s.sigma_px
    assert size[~s.blunder].max() < 5 * np.sqrt(2) * s.sigma_px


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_images"):
        rb.simulate_frame_block(2, 10, 0)
    with pytest.raises(ValueError, match="blunder_rate"):
        rb.simulate_frame_block(3, 10, 0, blunder_rate=1.5)


# ------------------------------------------------------------------ the benchmark
def test_bench_smoke(tmp_path):
    """A tiny frame block through every run of the benchmark: the table and JSON written, the adjustments
    converged, GTSAM's own bundle adjustment at the same optimum (up to the priors' parameterisation,
    opk vs the Pose3 tangent: second order), the camera check passed."""
    pytest.importorskip("threadpoolctl")
    from studies import bench_rigorous_blocks as bench

    out = bench.main(["--kinds", "frame", "--frame-size", "3,60,6", "--n-check", "3", "--marginal-points", "20",
                      "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "bench_rigorous_blocks.json").read_text())
    r = saved["blocks"][0]
    assert r["kind"] == "frame" and r["n_obs"] == 3 * 69
    assert "| frame |" in (tmp_path / "bench_rigorous_blocks.md").read_text()
    assert r["schur_default"]["converged"] and r["schur_plain"]["converged"]
    assert r["camera_check_px"] < bench.CAMERA_ATOL_PX
    nat = r["gtsam_native"]
    assert nat["max_point_diff_sigma"] < 1e-2 and nat["max_centre_diff_sigma"] < 1e-2
    assert nat["marginals_points_extrapolated"]
    assert r["engine_gtsam"]["n_points"] == 60
    assert out["blocks"][0]["schur_plain_accuracy"]["param_nees_dof"] == 18


@pytest.mark.bench
def test_bench_rigorous_blocks_full(tmp_path):
    """The full benchmark (frame and pushbroom 50 images x 50,000 points, ephemeris 10 x 20,000): every
    adjustment converged, the image-parameter and check-point NEES inside their 99.9 % chi-square bands,
    GTSAM's own bundle adjustment at the same optimum. Times are printed, not asserted."""
    from studies import bench_rigorous_blocks as bench

    out = bench.main(["--out", str(tmp_path)])
    for r in out["blocks"]:
        for run in ("schur_default", "schur_plain"):
            assert r[run]["converged"], (r["kind"], run)
            a = r[f"{run}_accuracy"]
            lo, hi = _band(a["param_nees_dof"])
            assert lo < a["param_nees"] < hi, (r["kind"], run, a)
            lo, hi = _band(a["check_nees_dof"])
            assert lo < a["check_nees"] < hi, (r["kind"], run, a)
        if "gtsam_native" in r:
            assert r["gtsam_native"]["max_point_diff_sigma"] < 1e-2


@pytest.mark.slow
@pytest.mark.parametrize("kind,size", [("frame", (8, 2000, 40)), ("pushbroom", (6, 2000, 40)),
                                       ("ephemeris", (3, 2000, 40))])
def test_schur_equals_gtsam_on_2000_points(kind, size):
    """Issue 15's agreement target: on a 2,000-point block of each rigorous kind, the Schur backend
    (pairs of rays, compiled kernels) and the GTSAM backend (JacobianFactors eliminated by GTSAM,
    gtsam.Marginals) give the same estimates within 1e-6 of their sd and the same covariances
    within 1e-6 of the largest entry (image parameters jointly, every point's 3 x 3)."""
    from estimation import triangulate
    from studies import rigorous_blocks as rb

    n_img, n_pts, n_gcp = size
    blk = getattr(rb, f"simulate_{kind}_block")(n_img, n_pts, n_gcp, seed=3, n_check=10).block
    kw = dict(robust=None, snooping_alpha=None)
    g, s = triangulate(blk, backend="gtsam", **kw), triangulate(blk, backend="schur", **kw)
    sd = np.sqrt(np.diag(g.cov_params))
    np.testing.assert_array_less(np.abs(s.params - g.params), 1e-6 * sd)
    np.testing.assert_allclose(s.cov_params, g.cov_params, rtol=0, atol=1e-6 * np.abs(g.cov_params).max())
    ok = np.isfinite(g.points_cov_enu_m2).all(axis=(1, 2)) & (np.abs(g.points_cov_enu_m2).sum(axis=(1, 2)) > 0)
    C = g.points_cov_enu_m2[ok]
    rel = np.abs(s.points_cov_enu_m2[ok] - C).max(axis=(1, 2)) / np.abs(C).max(axis=(1, 2))
    assert rel.max() < 1e-6, rel.max()
    d = np.abs(s.points_enu_m[ok] - g.points_enu_m[ok]) / np.sqrt(np.diagonal(g.points_cov_enu_m2[ok], axis1=1, axis2=2))
    assert np.nanmax(d) < 1e-6, np.nanmax(d)
