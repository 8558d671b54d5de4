"""NEES tests of check points that share the adjustment's errors.

The errors e_i (3,) of n check points, estimated - known, with predicted
covariances C_ii, are not independent when the points share estimated
parameters (the image corrections of a block): their joint covariance C
(3n x 3n) has cross blocks C_ij = G_i Sigma G_j'. Two consequences:

- the joint NEES e' C^-1 e is chi-square(3n) when the covariances are right,
  whatever the correlation: the test to use when C is known;
- the sum of the per-point NEES, S = sum_i e_i' C_ii^-1 e_i, is chi-square(3n)
  only for independent points. In general S = e' D e with D = blockdiag(C_ii^-1),
  E[S] = tr(D C) = 3n, Var[S] = 2 tr(D C D C) = 2 sum_ij tr(C_ii^-1 C_ij C_jj^-1 C_ji),
  larger than 2 x 3n when the points are correlated. Its distribution is taken
  as g chi-square(h) with the same two moments (Satterthwaite 1946:
  g = tr(DCDC) / 3n, h = (3n)^2 / tr(DCDC)); with strongly correlated points
  the mean NEES of a correct adjustment wanders far beyond the independent
  band, and treating the points as independent calls it wrong.

Conventions: errors metres, east/north/up at each point; covariances m^2 in
the same axes; the joint covariance in the order of the points, each point's
three axes together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = ["NeesTests", "nees_tests"]


@dataclass(frozen=True)
class NeesTests:
    """NEES statistics of n check points.

    Attributes
    ----------
    n : int
    mean_nees : float
        Mean of the per-point NEES e_i' C_ii^-1 e_i (3 when the covariances are right).
    mean_nees_band_95 : (float, float)
        The central 95 % interval of ``mean_nees`` for right covariances (module docstring).
    mean_nees_p_value : float
        Two-sided p-value of ``mean_nees``.
    joint_nees : float
        e' C^-1 e with the joint covariance; NaN without one.
    joint_nees_dof : int
        3n (0 without a joint covariance).
    joint_nees_p_value : float
        Two-sided chi-square(3n) p-value of ``joint_nees``; NaN without a joint covariance.
    basis : str
        "joint covariance" or "independent points (no joint covariance given)": what the
        mean-NEES band and p-value assume.
    """

    n: int
    mean_nees: float
    mean_nees_band_95: tuple
    mean_nees_p_value: float
    joint_nees: float
    joint_nees_dof: int
    joint_nees_p_value: float
    basis: str


def _two_sided(F: float) -> float:
    return float(2.0 * min(F, 1.0 - F))


def nees_tests(errors_enu_m, cov_enu_m2, joint_cov_m2=None) -> NeesTests:
    """Mean-NEES and joint-NEES tests of check points (module docstring).

    Parameters
    ----------
    errors_enu_m : (n, 3) array_like
        Estimated - known, metres, east/north/up at each point.
    cov_enu_m2 : (n, 3, 3) array_like
        Each point's predicted covariance, m^2.
    joint_cov_m2 : (3n, 3n) array_like, optional
        The joint covariance (its diagonal blocks equal to ``cov_enu_m2``). Without it the
        points are taken as independent (and the result says so).

    Returns
    -------
    NeesTests
    """
    e = np.asarray(errors_enu_m, float).reshape(-1, 3)
    C = np.asarray(cov_enu_m2, float)
    n = e.shape[0]
    if C.shape != (n, 3, 3):
        raise ValueError(f"`cov_enu_m2` must be ({n}, 3, 3) to match `errors_enu_m`, got {C.shape}")
    if n == 0:
        nan = float("nan")
        return NeesTests(0, nan, (nan, nan), nan, nan, 0, nan, "no check points")
    Ci = np.linalg.inv(0.5 * (C + np.swapaxes(C, -1, -2)))
    per = np.einsum("ni,nij,nj->n", e, Ci, e)
    S, k = float(per.sum()), 3 * n
    if joint_cov_m2 is None:
        g, h, basis = 1.0, float(k), "independent points (no joint covariance given)"
        jn, jdof, jp = float("nan"), 0, float("nan")
    else:
        J = np.asarray(joint_cov_m2, float)
        if J.shape != (k, k):
            raise ValueError(f"`joint_cov_m2` must be ({k}, {k}) for {n} points, got {J.shape}")
        J = 0.5 * (J + J.T)
        D = np.zeros((k, k))
        for i in range(n):
            D[3 * i:3 * i + 3, 3 * i:3 * i + 3] = Ci[i]
        DC = D @ J
        t2 = float(np.sum(DC * DC.T))  # tr(DC DC)
        g, h, basis = t2 / k, k * k / t2, "joint covariance"
        ev = e.ravel()
        jn = float(ev @ np.linalg.solve(J, ev))
        jdof = k
        jp = _two_sided(stats.chi2.cdf(jn, k))
    lo, hi = (g * stats.chi2.ppf(q, h) / n for q in (0.025, 0.975))
    return NeesTests(n, S / n, (float(lo), float(hi)), _two_sided(stats.chi2.cdf(S / g, h)), jn, jdof, jp, basis)
