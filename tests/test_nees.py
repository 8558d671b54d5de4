"""NEES tests of correlated check points (`estimation.nees`) against simulation.

Truth: check-point errors drawn from a known joint covariance built as an adjustment makes it
(a shared parameter error seen by every point, plus each point's own noise), so a correct
covariance is known exactly; the tests' p-values must then be uniform: about 5 % below 0.05.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from estimation.nees import nees_tests


def _shared_error_covariance(n, rng, shared_m=1.0, own_m=0.2):
    """Joint (3n, 3n) covariance of n points whose errors are B_i theta + own noise."""
    B = rng.standard_normal((3 * n, 6)) * shared_m / np.sqrt(6.0)
    return B @ B.T + own_m**2 * np.eye(3 * n)


def _blocks(J, n):
    return np.array([J[3 * i:3 * i + 3, 3 * i:3 * i + 3] for i in range(n)])


def _binomial_band(trials, p=0.05, z=3.3):
    s = np.sqrt(p * (1 - p) / trials)
    return p - z * s, p + z * s


def test_correlated_points_calibrated_with_joint_covariance():
    """Strongly correlated check points (shared error 5x their own): with the joint covariance the
    mean-NEES and joint-NEES p-values fall below 0.05 in 5 % of the trials (within 3.3 binomial
    sigmas), the mean NEES has mean 3 and the variance 2 tr(DCDC) / n^2; assuming independence
    instead rejects a correct adjustment far more often."""
    rng = np.random.default_rng(11)
    n, trials = 12, 3000
    J = _shared_error_covariance(n, rng)
    C = _blocks(J, n)
    L = np.linalg.cholesky(J)
    p_mean, p_joint, p_indep, means = [], [], [], []
    for _ in range(trials):
        e = (L @ rng.standard_normal(3 * n)).reshape(n, 3)
        t = nees_tests(e, C, J)
        ti = nees_tests(e, C)
        p_mean.append(t.mean_nees_p_value)
        p_joint.append(t.joint_nees_p_value)
        p_indep.append(ti.mean_nees_p_value)
        means.append(t.mean_nees)
    lo, hi = _binomial_band(trials)
    for p in (p_mean, p_joint):
        assert lo <= np.mean(np.asarray(p) < 0.05) <= hi
    assert np.mean(np.asarray(p_indep) < 0.05) > 2 * hi  # the independent band is wrong here
    D = np.zeros_like(J)
    for i in range(n):
        D[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.linalg.inv(C[i])
    var = 2 * np.trace(D @ J @ D @ J) / n**2
    m = np.asarray(means)
    assert abs(m.mean() - 3.0) < 4 * np.sqrt(var / trials)
    assert abs(m.var() / var - 1.0) < 0.15
    band = t.mean_nees_band_95
    assert lo <= np.mean((m < band[0]) | (m > band[1])) <= hi


def test_independent_points_reduce_to_chi_square():
    """Without correlations the tests are the exact chi-square(3n) ones, with or without the joint
    covariance; the joint NEES then equals the sum of the per-point NEES."""
    rng = np.random.default_rng(2)
    n = 7
    C = np.array([np.diag(rng.uniform(0.1, 2.0, 3)) for _ in range(n)])
    J = np.zeros((3 * n, 3 * n))
    for i in range(n):
        J[3 * i:3 * i + 3, 3 * i:3 * i + 3] = C[i]
    e = rng.standard_normal((n, 3)) * np.sqrt(np.diagonal(C, axis1=1, axis2=2))
    S = float(sum(e[i] @ np.linalg.solve(C[i], e[i]) for i in range(n)))
    F = stats.chi2.cdf(S, 3 * n)
    for t in (nees_tests(e, C), nees_tests(e, C, J)):
        np.testing.assert_allclose(t.mean_nees, S / n, rtol=1e-12)
        np.testing.assert_allclose(t.mean_nees_p_value, 2 * min(F, 1 - F), rtol=1e-9)
        np.testing.assert_allclose(t.mean_nees_band_95, np.array(stats.chi2.ppf([0.025, 0.975], 3 * n)) / n,
                                   rtol=1e-9)
    t = nees_tests(e, C, J)
    np.testing.assert_allclose(t.joint_nees, S, rtol=1e-12)
    assert t.joint_nees_dof == 3 * n and t.basis == "joint covariance"
    assert np.isnan(nees_tests(e, C).joint_nees)
