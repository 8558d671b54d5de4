"""Refining RPCs with ground control: a real QuickBird image with surveyed GCPs, simulated
Pleiades blocks with known truth, exact folding, the ground polynomial, and the factor."""

from __future__ import annotations

import dataclasses
import json

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from estimation.refinement import (
    MIN_GCPS,
    BlockObservations,
    BlockPoints,
    ground_sample_distance_m,
    refine_compensation,
    refine_ground_polynomial,
)
from factors import LocalFrame, compensated_project, compensated_rpc_factor, fold_compensation, read_rpc
from studies.scenes import biased_rpc, rpc_block

from .conftest import rpc_path

TRI = [f"s2p_phr1a_calanques{i}_RPC.XML" for i in (1, 2, 3)]


def _qb():
    m = read_rpc(rpc_path("orthority_qb02_basic1b_geotiff_rpc.json"))
    g = json.loads(rpc_path("orthority_qb02_basic1b_gcps.geojson").read_text())
    ll = np.array([f["geometry"]["coordinates"] for f in g["features"]])
    ji = np.array([f["properties"]["ji"] for f in g["features"]])
    n = len(ll)
    pts = BlockPoints(tuple(f["properties"]["id"] for f in g["features"]), ll[:, 0], ll[:, 1], ll[:, 2],
                      np.array(["gcp"] * n, dtype=object), np.zeros((n, 3, 3)))
    return m, pts, BlockObservations(np.arange(n), np.zeros(n, int), ji[:, 0], ji[:, 1], np.ones(n))


def test_quickbird_shift_with_surveyed_gcps():
    """orthority's QuickBird Basic-1B crop and its five surveyed GCPs (ji = [col, row]):
    the bias is about (-3.0, -2.1) px; a shift brings the GCP residuals from about
    3.6 px RMS to about 0.1 px RMS (values published with the data)."""
    m, pts, obs = _qb()
    res = refine_compensation([m], pts, obs, form="shift", prior_sigmas_px=None)
    assert 3.5 < res.gcp_rms_px_before < 3.75
    assert res.gcp_rms_px_after < 0.15
    np.testing.assert_allclose(res.params_px[0], [-3.0, -2.1], atol=0.1)
    assert res.loo_rms_px is not None and res.gcp_rms_px_after < res.loo_rms_px < 0.3
    # one GCP's worth of information per coordinate: sigma = 1 px / sqrt(5) with the assumed
    # 1 px (the reported sigma_px uses the estimated one: tests/test_variance_components.py)
    np.testing.assert_allclose(np.sqrt(np.diag(res.cov_params_a_priori)), [5**-0.5, 5**-0.5], rtol=1e-6)


def test_too_few_gcps_name_the_minimum():
    m, pts, obs = _qb()
    with pytest.raises(ValueError, match="at least 3 per image"):
        refine_compensation([m], pts, obs.subset(obs.point < 2), form="affine", prior_sigmas_px=None)
    with pytest.raises(ValueError, match="at least 4"):
        refine_ground_polynomial([m, m], pts, obs.subset(obs.point < 3), order=1)
    assert MIN_GCPS["refit"] == 39


@pytest.mark.parametrize("n_gcp", [0, 1, 4])
@pytest.mark.parametrize("trials, band", [(8, 0.8), pytest.param(100, 0.3, marks=pytest.mark.slow)])
def test_simulated_block_check_points_are_calibrated(n_gcp, trials, band):
    """Pleiades tri-stereo as truth, each image shifted by a bias drawn from the prior
    (10 m / GSD pixels): with GCPs the check points reach the image-noise level and,
    over 25 trials, the mean NEES of the check points is 3 within 0.5 (their errors
    share each trial's correction error, so the band is wider than for independent
    points); with none the prior predicts the (metre-level) error honestly. Bands:
    0.8 for the 8 trials of the default run, 0.3 for the 100 trials under
    `-m slow` (doubled without GCPs, where one bias draw per image and trial
    dominates the scatter)."""
    truth = [read_rpc(rpc_path(n)) for n in TRI]
    rng = np.random.default_rng(70 + n_gcp)
    gsd = ground_sample_distance_m(truth[0])
    nees, err = [], []
    for _ in range(trials):
        pts, obs = rpc_block(truth, rng, n_gcp=n_gcp, n_check=15, n_tie=8, sigma_px=0.5)
        vendor = [biased_rpc(m, s) for m, s in zip(truth, rng.normal(0.0, 10.0 / gsd, (3, 2)))]
        res = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False)
        nees.append(res.check.nees)
        err.append(res.check.errors_enu_m)
    nees = np.concatenate(nees)
    err = np.concatenate(err)
    assert abs(nees.mean() - 3.0) < (band if n_gcp else 2 * band), nees.mean()
    if n_gcp:
        assert np.sqrt(np.mean(err[:, :2] ** 2)) < 0.6  # metres: 0.5 px at 0.5 m GSD is 0.25 m per ray


def test_shift_fold_is_exact_and_affine_fold_needs_a_common_denominator():
    m = read_rpc(rpc_path(TRI[0]))
    lon, lat = m.localize([1000.0, 20000.0], [500.0, 30000.0], [100.0, 900.0])
    h = np.array([100.0, 900.0])
    p = np.array([3.2, -1.5])
    folded = fold_compensation(m, p, "shift")
    np.testing.assert_allclose(folded.project(lon, lat, h), compensated_project(m, p, "shift", lon, lat, h), atol=1e-9)
    assert fold_compensation(m, [1.0, 0.5, 0.0, -1.0], "shift-drift") is None  # a2 on separate denominators
    alos = read_rpc(rpc_path("gdal_alos_RPC.txt"))
    assert alos.same_denominator
    q = np.array([1.0, 0.3, -0.4, -2.0, 0.2, 0.5])
    lon, lat = alos.localize(alos.samp_off + 100.0, alos.line_off - 50.0, alos.height_off)
    np.testing.assert_allclose(fold_compensation(alos, q, "affine").project(lon, lat, alos.height_off),
                               compensated_project(alos, q, "affine", lon, lat, alos.height_off), atol=1e-9)


def test_compensated_factor_jacobians():
    m = read_rpc(rpc_path(TRI[1]))
    frame = LocalFrame(m.long_off, m.lat_off, m.height_off)
    lon, lat = m.localize(m.samp_off + 3000.0, m.line_off - 2000.0, 400.0)
    X = frame.geodetic2enu(lon, lat, 400.0)
    A, P = gtsam.symbol("a", 0), gtsam.symbol("p", 0)
    a0 = np.array([1.0, 0.2, -0.3, -0.5, 0.1, 0.4])
    f = compensated_rpc_factor(m, frame, A, [10000.0, 8000.0], 1.0, form="affine", point_key=P)

    def err(a=a0, x=X):
        v = gtsam.Values()
        v.insert(A, a)
        v.insert(P, x)
        return f.unwhitenedError(v)

    v = gtsam.Values()
    v.insert(A, a0)
    v.insert(P, X)
    J = f.linearize(v).jacobian()[0]
    Ja = numericalDerivative11(lambda a: err(a=a), a0, 1e-4)
    Jx = numericalDerivative11(lambda x: err(x=x), X, 1e-2)  # cm steps: see test_ground_factors
    np.testing.assert_allclose(J[:, :6], Ja, atol=1e-7)
    np.testing.assert_allclose(J[:, 6:], Jx, atol=1e-6 * np.abs(Jx).max())


def test_ground_polynomial_removes_a_translation():
    """Vendor models shifted in image space put derived points metres off; a first-order
    ground polynomial from 6 GCPs brings check points back to the noise level, and a
    second-order one needs 10 GCPs."""
    truth = [read_rpc(rpc_path(n)) for n in TRI]
    rng = np.random.default_rng(80)
    pts, obs = rpc_block(truth, rng, n_gcp=6, n_check=30, n_tie=0, sigma_px=0.3)
    vendor = [biased_rpc(m, s) for m, s in zip(truth, [(8.0, -5.0), (7.0, -6.0), (9.0, -4.0)])]
    res = refine_ground_polynomial(vendor, pts, obs, order=1)
    assert np.sqrt(np.mean(res.check.errors_enu_m[:, :2] ** 2)) < 0.5
    assert 1.5 < res.check.nees.mean() < 4.5
    with pytest.raises(ValueError, match="at least 10"):
        refine_ground_polynomial(vendor, pts, obs, order=2)


def test_refit_with_39_or_more_gcps():
    """Method 1 of Di et al.: re-fit the coefficients (vendor as prior) to 45 GCPs per image.
    The GCP residuals drop to the noise level and check points are repaired, with
    predicted covariances that cover the errors."""
    from estimation.refinement import refine_refit

    truth = [read_rpc(rpc_path(n)) for n in (TRI[0], TRI[2])]
    rng = np.random.default_rng(90)
    pts, obs = rpc_block(truth, rng, n_gcp=45, n_check=30, n_tie=0, sigma_px=0.3)
    vendor = [biased_rpc(m, s) for m, s in zip(truth, [(6.0, -4.0), (-5.0, 3.0)])]
    res = refine_refit(vendor, pts, obs)
    assert res.gcp_rms_px_before > 5.0 and res.gcp_rms_px_after < 0.6
    assert np.sqrt(np.mean(res.check.errors_enu_m[:, :2] ** 2)) < 1.5
    assert 0.5 < res.check.nees.mean() < 5.0
    with pytest.raises(ValueError, match="needs at least 39"):
        refine_refit(vendor, pts, obs.subset(obs.point >= 10))


def test_non_foldable_correction_is_refitted_and_its_error_reported():
    """shift-drift on separate denominators is not an RPC of the same order: the refined
    model is a cubic re-fitted over a grid, reproducing the compensated model to well
    under a thousandth of a pixel."""
    from estimation.refinement import refit_compensated

    m = read_rpc(rpc_path(TRI[0]))
    p = np.array([2.0, 0.8, -1.5, -0.6])
    refit, rms = refit_compensated(m, p, "shift-drift")
    assert rms < 1e-3
    rng = np.random.default_rng(91)
    col = m.samp_off + 0.9 * m.samp_scale * rng.uniform(-1, 1, 200)
    row = m.line_off + 0.9 * m.line_scale * rng.uniform(-1, 1, 200)
    h = m.height_off + m.height_scale * rng.uniform(-1, 1, 200)
    lon, lat = m.localize(col, row, h)
    c1, r1 = refit.project(lon, lat, h)
    c2, r2 = compensated_project(m, p, "shift-drift", lon, lat, h)
    assert np.max(np.hypot(c1 - c2, r1 - r2)) < 5e-3


def test_bad_block_input_names_the_point_and_image():
    """A GCP covariance that is singular or indefinite, and a point measured twice in one image,
    are refused with the point's id (and the observations' indices), not a Cholesky traceback."""
    C = np.zeros((3, 3, 3))
    C[1] = np.diag([0.04, 0.04, 0.0])  # horizontal control only: singular, not exact
    with pytest.raises(ValueError, match=r"point 'G2' \(gcp\): `cov_enu_m2` is singular"):
        BlockPoints(("G1", "G2", "C1"), [0, 0, 0], [0, 0, 0], [0, 0, 0], ["gcp", "gcp", "check"], C)
    C[1] = np.diag([0.04, 0.04, 0.09])
    C[2] = [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]  # eigenvalues -1, 1, 3
    with pytest.raises(ValueError, match=r"point 'C1' \(check\): .* not positive semi-definite .*-1\.0"):
        BlockPoints(("G1", "G2", "C1"), [0, 0, 0], [0, 0, 0], [0, 0, 0], ["gcp", "gcp", "check"], C)
    C[2] = np.eye(3)
    BlockPoints(("G1", "G2", "C1"), [0, 0, 0], [0, 0, 0], [0, 0, 0], ["gcp", "gcp", "check"], C)
    with pytest.raises(ValueError, match=r"point 2 is measured twice in image 1 \(observations 1 and 3\)"):
        BlockObservations([0, 2, 1, 2], [1, 1, 1, 1], [1.0, 2, 3, 4], [1.0, 2, 3, 4], 0.5)


def test_closed_form_leave_one_out_matches_the_shift_average_and_the_re_solves():
    """One image, exact GCPs, shift, no priors: the shift without GCP g is the mean residual of
    the others, so g's leave-one-out residual is r_g - mean(r_others) (a closed form nobody here
    wrote down in code). On the tri-stereo block with tie points and affine corrections the
    closed form (one small solve per GCP) equals one full re-adjustment per GCP."""
    from studies.scenes import rpc_block

    truth = read_rpc(rpc_path("s2p_phr1a_calanques1_RPC.XML"))
    rng = np.random.default_rng(8)
    pts, obs = rpc_block([truth], rng, n_gcp=7, n_check=0, n_tie=0, sigma_px=0.5)
    vendor = biased_rpc(truth, np.array([3.0, -2.0]))
    r = refine_compensation([vendor], pts, obs, form="shift", prior_sigmas_px=None, leave_one_out=True)
    res0 = r.gcp_residuals_before_px  # residuals with no correction: the shift moves all of them alike
    n = len(res0)
    loo = np.array([res0[g] - (res0.sum(axis=0) - res0[g]) / (n - 1) for g in range(n)])
    assert r.loo_rms_px == pytest.approx(float(np.sqrt(np.mean(np.sum(loo**2, axis=1)))), rel=1e-9)
    # tri-stereo, tie points, GCPs with covariances, affine: closed form against the re-solves
    tri = [read_rpc(rpc_path(f"s2p_phr1a_calanques{i}_RPC.XML")) for i in (1, 2, 3)]
    pts, obs = rpc_block(tri, rng, n_gcp=6, n_check=4, n_tie=30, sigma_px=0.5)
    vendor = [biased_rpc(m, s) for m, s in zip(tri, rng.normal(0.0, 10.0, (3, 2)))]
    a = refine_compensation(vendor, pts, obs, form="affine", leave_one_out="closed-form")
    b = refine_compensation(vendor, pts, obs, form="affine", leave_one_out="resolve")
    assert a.loo_rms_px > a.gcp_rms_px_after
    assert a.loo_rms_px == pytest.approx(b.loo_rms_px, rel=1e-5)


def test_gcp_test_closed_form_single_image_shift():
    """One image, exact GCPs, shift, no priors, sigma as stated: GCP g's prediction from the others
    is r_g - mean(r_others) with covariance sigma^2 (1 + 1/(n-1)) I, so its test statistic is
    |r_g - mean(r_others)|^2 / (sigma^2 (1 + 1/(n-1))) (r: the residuals without correction)."""
    from studies.scenes import rpc_block

    truth = read_rpc(rpc_path("s2p_phr1a_calanques1_RPC.XML"))
    rng = np.random.default_rng(9)
    pts, obs = rpc_block([truth], rng, n_gcp=7, n_check=0, n_tie=0, sigma_px=0.5)
    r = refine_compensation([biased_rpc(truth, np.array([3.0, -2.0]))], pts, obs, form="shift",
                            prior_sigmas_px=None, variance_components="off", snooping_alpha=None)
    res0, n = r.gcp_residuals_before_px, 7
    for g, t in enumerate(r.gcp_tests):
        d = res0[g] - (res0.sum(axis=0) - res0[g]) / (n - 1)
        assert t.dof == 2 and t.statistic == pytest.approx(d @ d / (0.25 * (1 + 1 / (n - 1))), rel=1e-8)
        np.testing.assert_allclose(t.residuals_px[0], r.gcp_residuals_after_px[g], atol=1e-9)


def _tri_gcp_block(rng, n_gcp=6, n_tie=30):
    from studies.scenes import rpc_block

    tri = [read_rpc(rpc_path(f"s2p_phr1a_calanques{i}_RPC.XML")) for i in (1, 2, 3)]
    pts, obs = rpc_block(tri, rng, n_gcp=n_gcp, n_check=5, n_tie=n_tie, sigma_px=0.5)
    vendor = [biased_rpc(m, s) for m, s in zip(tri, rng.normal(0.0, 10.0, (3, 2)))]
    return vendor, pts, obs


def test_gcp_tests_follow_their_chi_square_when_nothing_is_wrong():
    """12 tri-stereo blocks, 6 GCPs each (with survey covariances), 0.5 px noise as stated: the
    sum of the 72 GCP statistics is inside its two-sided 99.8 % chi-square band and at most one
    GCP is rejected at alpha = 0.001 (0.07 expected)."""
    from scipy import stats

    rng = np.random.default_rng(40)
    total = dof = rejected = 0
    for _ in range(12):
        vendor, pts, obs = _tri_gcp_block(rng)
        r = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False)
        total += sum(t.statistic for t in r.gcp_tests if not t.rejected)
        dof += sum(t.dof for t in r.gcp_tests if not t.rejected)
        rejected += sum(t.rejected for t in r.gcp_tests)
    lo, hi = stats.chi2.ppf([0.001, 0.999], dof)
    assert lo < total < hi, (total, dof)
    assert rejected <= 1


def test_a_gcp_blunder_is_rejected_and_the_answer_is_the_one_without_it():
    """A 40 px blunder on one GCP's column in one image: that GCP is rejected (named in the
    warnings and its test), and the corrections equal those of the block without it; with two
    GCPs the blunder is flagged, not located."""
    rng = np.random.default_rng(41)
    vendor, pts, obs = _tri_gcp_block(rng)
    g = int(np.flatnonzero(pts.role == "gcp")[2])
    k = int(np.flatnonzero((obs.point == g) & (obs.image == 1))[0])
    col = obs.col.copy()
    col[k] += 40.0
    bad = dataclasses.replace(obs, col=col)
    r = refine_compensation(vendor, pts, bad, form="shift")
    assert [t.id for t in r.gcp_tests if t.rejected] == [pts.ids[g]]
    assert any(f"GCP {pts.ids[g]!r} rejected" in w for w in r.warnings)
    t = next(t for t in r.gcp_tests if t.id == pts.ids[g])
    assert t.p_value < 1e-10 and abs(t.residuals_px[list(t.images).index(1), 0] + 40.0) < 3.0
    keep = bad.point != g
    role = pts.role.copy()
    role[g] = "check"
    without = refine_compensation(vendor, dataclasses.replace(pts, role=role), bad.subset(keep), form="shift",
                                  snooping_alpha=None)
    np.testing.assert_allclose(r.params_px, without.params_px, atol=1e-6)
    # two GCPs: detected, not located
    two = np.flatnonzero(pts.role == "gcp")[:2]
    role = pts.role.copy()
    role[np.setdiff1d(np.flatnonzero(pts.role == "gcp"), two)] = "check"
    k = int(np.flatnonzero((obs.point == two[0]) & (obs.image == 1))[0])
    col = obs.col.copy()
    col[k] += 40.0
    r2 = refine_compensation(vendor, dataclasses.replace(pts, role=role), dataclasses.replace(obs, col=col),
                             form="shift")
    assert not any(t.rejected for t in r2.gcp_tests)
    assert any("detected but not located" in w for w in r2.warnings)
