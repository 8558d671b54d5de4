"""Variance components and prior-data conflict tests: leverages against the dense normal
equations, Helmert estimates against simulations with known sigmas, the conflict statistic
against its chi-square law, and the refinement's reweighting (QuickBird, simulated blocks)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from scipy import stats

from estimation.graph_redundancy import factor_leverages
from estimation.refinement import ground_sample_distance_m, refine_compensation
from estimation.variance_components import MIN_FACTOR, MIN_REDUNDANCY, estimate, prior_conflict
from factors import LocalFrame, gcp_prior_factor, read_rpc
from factors.sensor_factors import sensor_factor, sensor_prior_factor
from factors.sensors import RPCSensor
from studies.scenes import biased_rpc, rpc_block

from .conftest import rpc_path
from .test_refinement import TRI, _qb


def _arrow_graph(rng):
    """A tri-stereo refinement graph: shift corrections with priors, 3 GCPs with 3x3 covariances,
    4 fixed GCPs (camera-only rows) and 5 tie points, at a perturbed linearisation point."""
    models = [read_rpc(rpc_path(n)) for n in TRI]
    frame = LocalFrame(models[0].long_off, models[0].lat_off, models[0].height_off)
    pts, obs = rpc_block(models, rng, n_gcp=7, n_check=0, n_tie=5, sigma_px=0.5, gcp_sigma_m=0.3)
    sensors = [RPCSensor(m, frame, "shift") for m in models]
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    ck = [gtsam.symbol("a", m) for m in range(3)]
    for m in range(3):
        values.insert(ck[m], rng.normal(0, 0.3, 2))
        graph.add(sensor_prior_factor(ck[m], np.zeros(2), [2.0, 3.0]))
    pk = {}
    for i in range(len(pts.ids)):
        p = frame.geodetic2enu(pts.lon_deg[i], pts.lat_deg[i], pts.h_m[i]) + rng.normal(0, 0.5, 3)
        if i < 4 and pts.role[i] == "gcp":
            pk[i] = None
            continue
        pk[i] = gtsam.symbol("p", i)
        values.insert(pk[i], p)
        if pts.role[i] == "gcp":
            graph.add(gcp_prior_factor(pk[i], frame, lon_deg=pts.lon_deg[i], lat_deg=pts.lat_deg[i], h_m=pts.h_m[i],
                                       cov_enu_m2=pts.cov_enu_m2[i]))
    for p, m, c, r, s in zip(obs.point, obs.image, obs.col, obs.row, obs.sigma_px):
        if pk[p] is None:
            P = frame.geodetic2enu(pts.lon_deg[p], pts.lat_deg[p], pts.h_m[p])
            graph.add(sensor_factor(sensors[m], ck[m], [c, r], s, point_m=P))
        else:
            graph.add(sensor_factor(sensors[m], ck[m], [c, r], s, point_key=pk[p]))
    return graph, values, ck


def test_leverages_match_the_dense_normal_equations():
    """Per-factor leverage sums from the arrow elimination equal diag(J (J'J)^-1 J') of the
    dense whitened Jacobian GTSAM linearises (row blocks in factor order), and they add up
    to the number of unknowns; the whitened squared residuals are |b|^2 per factor."""
    graph, values, ck = _arrow_graph(np.random.default_rng(3))
    h, rows, wss = factor_leverages(graph, values, ck)
    J, b = graph.linearize(values).jacobian()
    H = J @ np.linalg.solve(J.T @ J, J.T)
    edges = np.concatenate([[0], np.cumsum(rows)])
    assert edges[-1] == J.shape[0]
    dense = np.array([np.trace(H[a:e, a:e]) for a, e in zip(edges[:-1], edges[1:])])
    np.testing.assert_allclose(h, dense, rtol=1e-9, atol=1e-12)
    assert h.sum() == pytest.approx(J.shape[1], rel=1e-10)
    np.testing.assert_allclose(wss, [np.sum(b[a:e] ** 2) for a, e in zip(edges[:-1], edges[1:])], rtol=1e-9)


def _two_group_regression(rng, n=(60, 40), true_sigma=(0.5, 2.0)):
    """y = X beta + e in two groups of rows with sigmas ``true_sigma``, all assumed to be 1."""
    X = [rng.normal(size=(k, 4)) for k in n]
    y = [Xi @ np.array([1.0, -2.0, 0.5, 3.0]) + s * rng.standard_normal(k) for Xi, k, s in zip(X, n, true_sigma)]

    def solve(scales, previous):
        A = np.vstack([Xi / np.sqrt(s) for Xi, s in zip(X, scales)])
        z = np.concatenate([yi / np.sqrt(s) for yi, s in zip(y, scales)])
        beta = np.linalg.lstsq(A, z, rcond=None)[0]
        Ninv = np.linalg.inv(A.T @ A)
        wss, r = [], []
        for Xi, yi, s in zip(X, y, scales):
            v = (Xi @ beta - yi) / np.sqrt(s)
            wss.append(v @ v)
            r.append(len(yi) - np.trace(Ninv @ (Xi.T @ Xi) / s))
        return beta, np.array(wss), np.array(r), np.array(n)

    return solve


def test_helmert_recovers_known_sigmas_and_its_sd_is_calibrated():
    """Simulated regressions whose two groups have sigmas 0.5 and 2 (assumed 1): the iterated
    factors are unbiased for 0.25 and 4 within their Monte Carlo error, and the reported sd
    matches their scatter (z-scores with unit variance within 25 %, 300 trials)."""
    rng = np.random.default_rng(11)
    f, z = [], []
    for _ in range(300):
        _, _, comps = estimate(_two_group_regression(rng), ["a", "b"], mode="always", tol=1e-8)
        assert all(c.applied for c in comps)
        f.append([c.factor for c in comps])
        z.append([(c.factor - t) / c.sd for c, t in zip(comps, (0.25, 4.0))])
    f, z = np.array(f), np.array(z)
    se = f.std(axis=0) / np.sqrt(len(f))
    assert np.all(np.abs(f.mean(axis=0) - [0.25, 4.0]) < 4 * se), (f.mean(axis=0), se)
    assert np.all(np.abs(z.std(axis=0) - 1.0) < 0.25), z.std(axis=0)


def test_right_sigmas_are_kept_and_wrong_ones_reweighted():
    """With the right sigmas ("test" mode) the a-priori weights are kept in all but about
    ALPHA of the groups; with sigma 0.5 assumed 1 in one group, that group is reweighted."""
    rng = np.random.default_rng(12)
    kept = 0
    for _ in range(100):
        state, first, comps = estimate(_two_group_regression(rng, true_sigma=(1.0, 1.0)), ["a", "b"])
        kept += sum(not c.applied for c in comps)
        if not any(c.applied for c in comps):
            assert state is first
    assert kept >= 194  # 200 groups, ~2 expected reweighted at ALPHA = 0.01
    _, _, comps = estimate(_two_group_regression(rng, true_sigma=(0.5, 1.0)), ["a", "b"])
    assert comps[0].applied and not comps[1].applied
    assert abs(comps[0].sigma_scale - 0.5) < 3 * 0.5 * 0.5 * comps[0].sd / comps[0].factor


def test_exact_measurements_are_not_reweighted_to_zero():
    """A group whose rows fit exactly (sigma 1e-12, assumed 1: measurements computed from the
    model) keeps its assumed weights in every mode but off, with a note; reweighting would
    report covariances 1e24 times too small. A group 1/200 of its assumed sigma (above
    MIN_FACTOR) is still reweighted to that."""
    rng = np.random.default_rng(14)
    for mode in ("test", "always"):
        state, first, comps = estimate(_two_group_regression(rng, true_sigma=(1e-12, 1.0)), ["a", "b"], mode=mode)
        assert not comps[0].applied and "implausibly well" in comps[0].note, comps[0]
        assert comps[1].applied == (mode == "always") and abs(comps[1].sigma_scale - 1) < 0.3
    assert (5e-3) ** 2 > MIN_FACTOR
    _, _, comps = estimate(_two_group_regression(rng, true_sigma=(5e-3, 1.0)), ["a", "b"])
    assert comps[0].applied and abs(comps[0].sigma_scale - 5e-3) < 5e-3 * 4 * np.sqrt(2 / comps[0].redundancy)


def test_too_few_degrees_of_freedom_are_not_reweighted():
    rng = np.random.default_rng(13)
    _, _, comps = estimate(_two_group_regression(rng, n=(4, 40), true_sigma=(5.0, 1.0)), ["a", "b"],
                           mode="always")
    assert comps[0].redundancy < MIN_REDUNDANCY and not comps[0].applied
    assert "not estimable" in comps[0].note
    with pytest.raises(ValueError, match="one of test, always, off"):
        estimate(_two_group_regression(rng), ["a", "b"], mode="maybe")


def test_prior_conflict_statistic_is_chi_square_under_the_null():
    """Linear Gaussian model x ~ N(0, P), y = H x + e with 3 parameters of which the data
    inform 2: the statistic has 2 degrees of freedom and follows chi2(2) over 4000 draws
    (Kolmogorov-Smirnov p > 0.001); a prior 4x too small is flagged."""
    rng = np.random.default_rng(14)
    P = np.diag([4.0, 1.0, 9.0])
    H = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    R = 0.25 * np.eye(4)
    Cpost = np.linalg.inv(np.linalg.inv(P) + H.T @ np.linalg.inv(R) @ H)
    K = Cpost @ H.T @ np.linalg.inv(R)
    t = []
    for _ in range(4000):
        x = rng.multivariate_normal(np.zeros(3), P)
        y = H @ x + rng.multivariate_normal(np.zeros(4), R)
        res = prior_conflict("g", K @ y, np.zeros(3), P, Cpost)
        t.append(res.statistic)
    assert res.dof == 2
    assert stats.kstest(t, stats.chi2(2).cdf).pvalue > 1e-3
    flagged = 0
    for _ in range(200):
        x = rng.multivariate_normal(np.zeros(3), 16 * P)
        y = H @ x + rng.multivariate_normal(np.zeros(4), R)
        flagged += prior_conflict("g", K @ y, np.zeros(3), P, Cpost).conflict
    assert flagged > 100


# ------------------------------------------------------------------ refinement
def test_quickbird_default_priors_reach_the_no_prior_answer():
    """The real QuickBird crop, 5 surveyed GCPs, default priors (ERR_BIAS) and the implicit
    1 px measurement sigma: the data say the sigma is about 0.1 px, so the measurement group
    is reweighted and the shift reaches the no-prior answer (within 0.01 px; GCP RMS <= 0.11 px),
    where without reweighting the prior pulls it about 8 % short."""
    m, pts, obs = _qb()
    free = refine_compensation([m], pts, obs, form="shift", prior_sigmas_px=None, leave_one_out=False)
    off = refine_compensation([m], pts, obs, form="shift", variance_components="off", leave_one_out=False)
    r = refine_compensation([m], pts, obs, form="shift", leave_one_out=False)
    assert np.max(np.abs(r.params_px - free.params_px)) < 0.01
    assert np.max(np.abs(off.params_px - free.params_px)) > 0.1  # the problem this solves
    assert r.gcp_rms_px_after <= 0.11
    img = r.variance_components[0]
    assert img.group == "image measurements" and img.applied and 0.05 < img.sigma_scale < 0.15
    assert img.redundancy == pytest.approx(8.0, abs=0.01)  # 10 rows - 2 shifts, the prior adds ~0
    assert r.covariance_basis.startswith("a-posteriori") and "image measurements" in r.covariance_basis
    assert any("image measurements: variance factor" in w for w in r.warnings)
    # the a-posteriori sd: the shift's sd is the estimated sigma over sqrt(5) GCPs
    np.testing.assert_allclose(r.sigma_px[0], img.sigma_scale / np.sqrt(5), rtol=0.02)
    np.testing.assert_allclose(np.sqrt(np.diag(r.cov_params_a_priori)), off.sigma_px[0], rtol=1e-6)


def _sim_block(rng, assumed=1.0, n_tie=40, n_gcp=6, bias_scale=1.0):
    truth = [read_rpc(rpc_path(n)) for n in TRI]
    gsd = ground_sample_distance_m(truth[0])
    pts, obs = rpc_block(truth, rng, n_gcp=n_gcp, n_check=15, n_tie=n_tie, sigma_px=0.5)
    obs = dataclasses.replace(obs, sigma_px=obs.sigma_px * assumed)
    vendor = [biased_rpc(m, s) for m, s in zip(truth, rng.normal(0.0, bias_scale * 10.0 / gsd, (3, 2)))]
    return vendor, pts, obs


def test_right_prior_and_sigma_leave_the_answer_unchanged():
    """Prior and measurement sigma both right (biases drawn from the prior, 0.5 px noise as
    stated): over 6 seeds the factors lie within 4 sd of 1, at most one of the 18 prior tests
    rejects (0.18 expected at ALPHA = 0.01), and where no group is reweighted the answer is the
    one without variance components."""
    rng = np.random.default_rng(21)
    reweighted = conflicts = 0
    for _ in range(6):
        vendor, pts, obs = _sim_block(rng)
        r = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False)
        for c in r.variance_components:
            assert abs(c.factor - 1.0) < 4 * c.sd, c
        conflicts += sum(t.conflict for t in r.prior_conflicts)
        if any(c.applied for c in r.variance_components):
            reweighted += 1
            continue
        off = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False, variance_components="off")
        np.testing.assert_array_equal(r.params_px, off.params_px)
        assert r.covariance_basis.startswith("a-priori")
    assert reweighted <= 1 and conflicts <= 1


@pytest.mark.parametrize("assumed", [0.3, 3.0])
@pytest.mark.parametrize("trials", [2, pytest.param(30, marks=pytest.mark.slow)])
def test_reweighted_covariances_are_calibrated(assumed, trials):
    """Measurement sigmas assumed 0.3x and 3x the true 0.5 px: the images' measurement group is
    reweighted to the true sigma (within 4 sd) and the check points' joint NEES (their cross-covariances
    through the shared corrections), summed over trials, is inside its two-sided 99.8 %
    chi-square band; with the assumed sigmas (mode "off") it is far outside."""
    rng = np.random.default_rng(int(22 + 10 * assumed))
    total, dof, total_off = 0.0, 0, 0.0
    for _ in range(trials):
        vendor, pts, obs = _sim_block(rng, assumed=assumed)
        r = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False)
        c = r.variance_components[0]
        assert c.group == "image measurements" and c.applied and abs(c.factor - assumed**-2) < 4 * c.sd, c
        t = r.check.tests()
        total += t.joint_nees
        dof += t.joint_nees_dof
        off = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False, variance_components="off")
        total_off += off.check.tests().joint_nees
    lo, hi = stats.chi2.ppf([0.001, 0.999], dof)
    assert lo < total < hi, (total, dof)
    assert not lo < total_off < hi


def test_prior_conflict_and_weak_datum_are_warned():
    """Biases drawn at 6x the prior sigma: a prior-data conflict is reported for the images;
    a block without GCPs says its datum is weak."""
    rng = np.random.default_rng(23)
    vendor, pts, obs = _sim_block(rng, bias_scale=6.0)
    r = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False)
    assert any(t.conflict for t in r.prior_conflicts)
    assert any(w.startswith("prior-data conflict: image") for w in r.warnings)
    vendor, pts, obs = _sim_block(rng, n_gcp=0)
    r = refine_compensation(vendor, pts, obs, form="shift", leave_one_out=False)
    assert any(w.startswith("weak datum: no ground control") for w in r.warnings)
