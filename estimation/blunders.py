"""Blunder detection: a robust loss to reach the basin, then Baarda's data snooping.

Two stages, as in the multi-sensor triangulation of de Venecia et al. (2006):

1. **Robust loss** (`robust_estimator`): the image observations get an
   M-estimator (``gtsam.noiseModel.mEstimator`` Huber or Cauchy, threshold
   ``k`` in sigmas of the whitened residual norm), so that gross errors do
   not drag the iteration away from the basin of the correct solution. Huber
   is convex (one minimum); Cauchy down-weights large residuals further but
   can have local minima, so it is the second choice when the start is poor.
2. **Data snooping** (Baarda 1968): plain least squares on the remaining
   observations, then each observation's standardised residual is tested;
   the worst significant ones are removed and the block re-adjusted, until
   no test is significant.

Statistics (whitened quantities: the residual v of observation i divided by
its sigma, and the Jacobian A whitened likewise):

.. math::

    Q_{vv} = \\Sigma - J \\Sigma_x J^T \\;\\Rightarrow\\;
    R_i = I_2 - A_i \\Sigma_x A_i^T ,\\qquad r_i = \\operatorname{tr} R_i ,

with :math:`\\Sigma_x = (A^T A)^{-1}` the covariance of the parameters
(priors included). :math:`R_i` (2 x 2) is the whitened covariance of the
residuals of observation i, its trace the redundancy number r_i (0: the
observation is not checked by the others; 1: fully checked; the r_i of
all observations and priors sum to the degrees of freedom).

``test="chi2"`` (default): the 2-D observation is tested as a whole,

.. math::

    T_i = v_i^T R_i^{+} v_i \\sim \\chi^2(d_i),

with the pseudo-inverse over the d_i eigenvalues of R_i above ``rank_rtol``
(a tie point seen twice checks only the across-epipolar component: d_i = 1).
``test="w"``: Baarda's w-test per coordinate, :math:`w_{ik} = v_{ik} /
\\sqrt{R_{i,kk}} \\sim N(0, 1)`, the observation's statistic the larger
:math:`|w_{ik}|` and its p-value two-sided per coordinate (so the
observation-level false-alarm rate is about twice ``alpha``).

Rejection per round (`select_rejections`): ``"per-point"`` (default) removes,
in every ground point, the observation with the smallest p-value if it is
below ``alpha``. A blunder in one ray of a point inflates the residuals of
the other rays of that point (which are correlated with it) but hardly
those of other points, so points are tested in parallel; within a point only
the worst goes, as in classic snooping. ``"worst"`` removes the single worst
observation of the whole block per round (classic Baarda, one adjustment per
blunder).

References
----------
Baarda, W. (1968), "A testing procedure for use in geodetic networks",
Netherlands Geodetic Commission, Publications on Geodesy 2(5). Foerstner, W.
and Wrobel, B. (2016), "Photogrammetric Computer Vision", sec. 4.6 (robust
estimation, redundancy numbers, data snooping). de Venecia, K. J., Paderes,
F. and Walker, A. S. (2006), "Rigorous sensor modeling and triangulation for
OrbView-3", ASPRS annual conference.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ROBUST_LOSSES",
    "DEFAULT_ROBUST_K",
    "TESTS",
    "REJECTION_SCHEMES",
    "LOCATE_MARGIN",
    "ambiguous_points",
    "detectable_noncentrality",
    "external_reliability",
    "ObservationTests",
    "RejectedObservation",
    "robust_estimator",
    "robust_sqrt_weights",
    "robust_cost",
    "redundancy_blocks",
    "observation_tests",
    "select_rejections",
]

ROBUST_LOSSES = ("huber", "cauchy")
"""M-estimators offered for the first stage."""

DEFAULT_ROBUST_K = {"huber": 1.345, "cauchy": 2.3849}
"""Thresholds (sigmas) giving 95 % efficiency on Gaussian data (Huber 1964;
Holland and Welsch 1977)."""

TESTS = ("chi2", "w")
"""Observation tests: the 2-D chi-square of the observation, or Baarda's w per coordinate."""

REJECTION_SCHEMES = ("per-point", "worst")
"""How many observations one snooping round may remove (see the module docstring)."""


def robust_estimator(name: str, k: float | None = None):
    """A ``gtsam.noiseModel.mEstimator`` for ``name`` with threshold ``k`` (sigmas).

    Parameters
    ----------
    name : {"huber", "cauchy"}
    k : float, optional
        Threshold in sigmas of the whitened residual norm (> 0); default
        `DEFAULT_ROBUST_K`.

    Raises
    ------
    ValueError
        Unknown ``name`` or ``k`` not positive and finite.
    """
    import gtsam

    if name not in ROBUST_LOSSES:
        raise ValueError(f"`robust` must be one of {ROBUST_LOSSES} or None, got {name!r}")
    k = DEFAULT_ROBUST_K[name] if k is None else k
    if not (isinstance(k, (int, float, np.floating)) and np.isfinite(k) and k > 0):
        raise ValueError(f"`robust_k` must be a positive number of sigmas, got {k!r}")
    est = gtsam.noiseModel.mEstimator
    out = (est.Huber if name == "huber" else est.Cauchy).Create(float(k))
    _KNOWN_ESTIMATORS[id(out)] = (out, name, float(k))
    return out


_KNOWN_ESTIMATORS: dict = {}
"""id -> (estimator, name, k) of the estimators made by `robust_estimator`: their loss and weight
are evaluated in numpy (GTSAM's formulas) instead of one C++ call per observation."""


def _known(estimator):
    e = _KNOWN_ESTIMATORS.get(id(estimator))
    return e[1:] if e is not None and e[0] is estimator else None


def robust_sqrt_weights(estimator, norms) -> np.ndarray:
    """sqrt(weight(|e|)) per observation, the factor GTSAM's ``Robust`` noise applies to A and b.

    Parameters
    ----------
    estimator : gtsam mEstimator or None
        None gives weights of one (plain least squares).
    norms : (n,) array_like
        Whitened residual norms (sigmas).
    """
    e = np.asarray(norms, float)
    if estimator is None:
        return np.ones_like(e)
    known = _known(estimator)
    if known is not None:  # GTSAM's Huber and Cauchy weights, vectorised
        name, k = known
        a = np.abs(e)
        if name == "huber":
            return np.sqrt(np.where(a <= k, 1.0, k / np.where(a > 0, a, 1.0)))
        return np.sqrt(k * k / (k * k + e * e))
    return np.sqrt(np.array([estimator.weight(float(x)) for x in e.ravel()]).reshape(e.shape))


def robust_cost(estimator, norms) -> float:
    """Sum of rho(|e|) (GTSAM's robust factor error; 0.5 |e|^2 without an estimator)."""
    e = np.asarray(norms, float)
    if estimator is None:
        return float(0.5 * np.sum(e**2))
    known = _known(estimator)
    if known is not None:  # GTSAM's Huber and Cauchy losses, vectorised
        name, k = known
        a = np.abs(e)
        if name == "huber":
            return float(np.sum(np.where(a <= k, 0.5 * e * e, k * a - 0.5 * k * k)))
        return float(np.sum(0.5 * k * k * np.log1p(e * e / (k * k))))
    return float(sum(estimator.loss(float(x)) for x in e.ravel()))


def redundancy_blocks(A, cov) -> np.ndarray:
    """Whitened residual covariances R_i = I - A_i Sigma_i A_i^T of 2-D observations.

    Parameters
    ----------
    A : (n, 2, d) array_like
        Whitened Jacobian of each observation with respect to the d
        parameters it involves.
    cov : (n, d, d) array_like
        Joint covariance of those parameters (their units squared).

    Returns
    -------
    (n, 2, 2) ndarray
        Symmetric; eigenvalues in [0, 1] for a consistent covariance.
    """
    A = np.asarray(A, float)
    C = np.asarray(cov, float)
    if A.ndim != 3 or A.shape[1] != 2 or C.shape != (A.shape[0], A.shape[2], A.shape[2]):
        raise ValueError(f"`A` must be (n, 2, d) and `cov` (n, d, d), got {A.shape} and {C.shape}")
    R = np.eye(2) - A @ C @ np.swapaxes(A, -1, -2)
    return 0.5 * (R + np.swapaxes(R, -1, -2))


@dataclass(frozen=True)
class ObservationTests:
    """Test statistics of 2-D observations (see the module docstring).

    Attributes
    ----------
    statistic : (n,) ndarray
        T_i (chi2) or max_k |w_ik| (w).
    dof : (n,) ndarray of int
        Degrees of freedom of T_i (rank of R_i; 0: untestable); 1 for "w"
        where a coordinate is testable.
    p_value : (n,) ndarray
        P(statistic at least this large | no blunder); 1 where untestable.
    log_p : (n,) ndarray
        Its natural logarithm, computed directly (``logsf``): finite where
        ``p_value`` underflows to 0 (T > about 1400), so that gross errors
        still rank.
    redundancy : (n,) ndarray
        r_i = trace(R_i).
    w : (n, 2) ndarray
        Baarda's w per coordinate (0 where R_kk is below ``rank_rtol``).
    test : str
    """

    statistic: np.ndarray
    dof: np.ndarray
    p_value: np.ndarray
    log_p: np.ndarray
    redundancy: np.ndarray
    w: np.ndarray
    test: str


def observation_tests(v_w, R, *, test: str = "chi2", rank_rtol: float = 1e-8) -> ObservationTests:
    """Standardised residual tests of 2-D observations.

    Parameters
    ----------
    v_w : (n, 2) array_like
        Whitened residuals (residual / sigma), dimensionless.
    R : (n, 2, 2) array_like
        Whitened residual covariances (`redundancy_blocks`).
    test : {"chi2", "w"}
    rank_rtol : float
        Eigenvalues (chi2) or diagonal entries (w) of R_i at or below this
        (dimensionless: R_i's eigenvalues lie in [0, 1]) count as zero: that
        direction of the observation is not checked by the others.

    Returns
    -------
    ObservationTests
    """
    from scipy.stats import norm

    if test not in TESTS:
        raise ValueError(f"`test` must be one of {TESTS}, got {test!r}")
    v = np.asarray(v_w, float)
    R = np.asarray(R, float)
    if v.ndim != 2 or v.shape[1] != 2 or R.shape != (v.shape[0], 2, 2):
        raise ValueError(f"`v_w` must be (n, 2) and `R` (n, 2, 2), got {v.shape} and {R.shape}")
    red = np.trace(R, axis1=1, axis2=2)
    diag = np.diagonal(R, axis1=1, axis2=2)
    ok = diag > rank_rtol
    w = np.where(ok, v / np.sqrt(np.where(ok, diag, 1.0)), 0.0)
    if test == "chi2":
        lam, proj = _eig2_components(R, v)
        keep = lam > rank_rtol
        stat = np.sum(np.where(keep, proj**2 / np.where(keep, lam, 1.0), 0.0), axis=1)
        dof = keep.sum(axis=1)
        logp = np.where(dof > 0, _chi2_logsf(stat, np.maximum(dof, 1)), 0.0)
    else:
        stat = np.max(np.abs(w), axis=1)
        dof = ok.any(axis=1).astype(int)
        logp = np.where(dof > 0, np.log(2.0) + norm.logsf(stat), 0.0)
    return ObservationTests(stat, dof.astype(int), np.exp(logp), logp, red, w, test)


def _eig2_components(R, v):
    """Eigenvalues (n, 2), ascending, of symmetric 2 x 2 matrices R (n, 2, 2) (lower triangle, as
    ``numpy.linalg.eigh``) and the components (n, 2) of v (n, 2) along their eigenvectors, in
    closed form: the rotation by theta = atan2(2 r10, r00 - r11) / 2 diagonalises R, the larger
    eigenvalue along (cos theta, sin theta). A batched ``eigh`` costs ~1 us per matrix."""
    lam, U = _eig2(R)
    return lam, np.einsum("nij,ni->nj", U, v)


def detectable_noncentrality(alpha: float, dof: int, power: float = 0.8) -> float:
    """The noncentrality lambda_0 at which a chi-square(dof) test at level ``alpha`` detects a
    blunder with probability ``power`` (Baarda's delta_0^2: 17.07 for dof 1, alpha 0.001, power 0.8)."""
    return _detectable_noncentrality(float(alpha), int(dof), float(power))


@functools.lru_cache(maxsize=64)
def _detectable_noncentrality(alpha, dof, power):  # a root search of ~1 ms: once per setting
    from scipy.optimize import brentq
    from scipy.stats import chi2, ncx2

    crit = chi2.isf(alpha, dof)
    return float(brentq(lambda lam: ncx2.sf(crit, dof, lam) - power, 1e-6, 1e4, xtol=1e-10))


def external_reliability(R, H, dof, *, alpha: float = 0.001, power: float = 0.8, rank_rtol: float = 1e-8):
    """The largest shift of an estimate, in its own NEES, that a blunder in one 2-D observation
    can cause while its test misses it (Baarda's external reliability).

    A whitened blunder b in the observation moves its residuals by R b (R its redundancy
    block, `redundancy_blocks`) and the estimate by B b, whose NEES is b' H b with
    H = B' C^-1 B (C the estimate's covariance). The test has noncentrality b' R b; blunders
    with b' R b <= lambda_0 (`detectable_noncentrality`) go undetected with probability
    1 - ``power`` or more. The largest b' H b among them is lambda_0 times the largest
    generalised eigenvalue of (H, R); infinite when a direction the test cannot see at all
    (an eigenvalue of R at or below ``rank_rtol``) moves the estimate.

    Parameters
    ----------
    R, H : (n, 2, 2) array_like
        Redundancy blocks and NEES-shift matrices (dimensionless, whitened units).
    dof : (n,) array_like of int
        Degrees of freedom of each observation's test (1 or 2; 0: untestable, infinite).
    alpha, power : float

    Returns
    -------
    (n,) ndarray
        NEES units: compare with a chi-square quantile of the estimate's dimension.
    """
    R = np.asarray(R, float)
    H = np.asarray(H, float)
    dof = np.asarray(dof, int)
    lam, U = _eig2(R)
    Hp = np.swapaxes(U, 1, 2) @ H @ U  # H in R's eigenvectors
    keep = lam > rank_rtol
    d = np.sqrt(np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0))
    M = d[:, :, None] * Hp * d[:, None, :]
    mid = 0.5 * (M[:, 0, 0] + M[:, 1, 1])
    mu = mid + np.hypot(0.5 * (M[:, 0, 0] - M[:, 1, 1]), M[:, 0, 1])
    scale = np.maximum(np.abs(np.trace(H, axis1=1, axis2=2)), 1.0)
    blind = np.any(~keep & (np.diagonal(Hp, axis1=1, axis2=2) > 1e-9 * scale[:, None]), axis=1) | (dof <= 0)
    lam0 = np.zeros(dof.shape)
    for k in np.unique(dof[dof > 0]):
        lam0[dof == k] = detectable_noncentrality(alpha, int(k), power)
    return np.where(blind, np.inf, lam0 * mu)


def _eig2(R):
    """Eigenvalues (n, 2), ascending, and eigenvectors (n, 2, 2) (columns) of symmetric 2 x 2
    matrices (lower triangle), in closed form (`_eig2_components`)."""
    a, b, c = R[:, 0, 0], R[:, 1, 0], R[:, 1, 1]
    mid = 0.5 * (a + c)
    rad = np.hypot(0.5 * (a - c), b)
    th = 0.5 * np.arctan2(2.0 * b, a - c)
    ct, st = np.cos(th), np.sin(th)
    lam = np.stack([mid - rad, mid + rad], axis=1)
    U = np.empty(R.shape)
    U[:, 0, 0], U[:, 1, 0] = -st, ct  # the smaller eigenvalue's vector
    U[:, 0, 1], U[:, 1, 1] = ct, st
    return lam, U


def _chi2_logsf(x, dof):
    """log P(chi2(dof) >= x) without underflow (scipy's ``chi2.logsf`` is -inf beyond x ~ 1500):
    exact for dof 1 (log 2 + log Phi_c(sqrt x)) and 2 (-x / 2); else scipy, with the leading
    asymptotic term -x/2 + (dof/2 - 1) log(x/2) - lgamma(dof/2) where that underflows."""
    from scipy.special import gammaln
    from scipy.stats import chi2, norm

    x = np.asarray(x, float)
    k = np.broadcast_to(np.asarray(dof, float), x.shape)
    out = np.where(k == 2, -0.5 * x, 0.0)
    one = k == 1
    out = np.where(one, np.log(2.0) + norm.logsf(np.sqrt(np.maximum(x, 0.0))), out)
    other = ~one & (k != 2)
    if other.any():
        lo = chi2.logsf(x[other], k[other])
        asym = -0.5 * x[other] + (0.5 * k[other] - 1.0) * np.log(0.5 * x[other]) - gammaln(0.5 * k[other])
        out[other] = np.where(np.isfinite(lo), lo, asym)
    return out


def select_rejections(log_p, groups, alpha: float, *, scheme: str = "per-point", candidates=None) -> np.ndarray:
    """Observations to remove in one snooping round.

    Parameters
    ----------
    log_p : (n,) array_like
        Natural logarithms of the p-values (`ObservationTests.log_p`): the
        ranking must not lose gross errors whose p-value underflows.
    groups : (n,) array_like of int
        Ground point of each observation.
    alpha : float
        Significance level of each test, in (0, 1).
    scheme : {"per-point", "worst"}
    candidates : (n,) bool array_like, optional
        Observations that may be removed (default all).

    Returns
    -------
    ndarray of int
        Indices, sorted. Empty when no candidate's p-value is below ``alpha``.
        Within a point the smallest p-value goes.
    """
    if scheme not in REJECTION_SCHEMES:
        raise ValueError(f"`scheme` must be one of {REJECTION_SCHEMES}, got {scheme!r}")
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"`alpha` must be in (0, 1), got {alpha!r}")
    p = np.asarray(log_p, float)
    g = np.asarray(groups)
    cand = np.ones(p.shape, bool) if candidates is None else np.asarray(candidates, bool)
    sig = np.flatnonzero(cand & (p < np.log(alpha)))
    if sig.size == 0:
        return sig
    if scheme == "worst":
        return sig[[int(np.argmin(p[sig]))]]
    order = sig[np.lexsort((p[sig], g[sig]))]  # by point, then p-value ascending
    first = np.r_[True, g[order][1:] != g[order][:-1]]
    return np.sort(order[first])


LOCATE_MARGIN = 13.8
"""How much more a rejected ray's test statistic must explain than any other ray of its point,
2 ln(likelihood ratio) = 2 ln 1000 (`ambiguous_points`)."""


def ambiguous_points(sel, statistic, dof, groups, test: str = "chi2", margin: float = LOCATE_MARGIN):
    """Points whose blunder is detected but cannot be located among their rays.

    A ray's chi-square statistic T_k is the decrease of v'Pv when that ray alone gets a
    free (2-D) blunder (``w``: w_k^2): T_k is the evidence for "the blunder is in ray k".
    The ray a snooping round rejects (``sel``) is located when its T exceeds every other
    ray's of the same point by ``margin`` (2 ln of a likelihood ratio; default 1000); when
    another ray explains the misfit almost as well (along-track stereo in the line direction,
    whose rays' tests correlate at about 0.99; any point of two rays, whose tests are equal)
    the choice between them would be noise.

    Parameters
    ----------
    sel : (s,) array_like of int
        Selected observations (indices into the tested ones, `select_rejections`).
    statistic, dof : (n,) array_like
        `ObservationTests.statistic` and ``dof`` of the tested observations.
    groups : (n,) array_like of int
        Ground point of each tested observation.
    test : {"chi2", "w"}
    margin : float
        Dimensionless (units of v'Pv).

    Returns
    -------
    ndarray of int
        The points (values of ``groups``) of the ambiguous selections, sorted.
    """
    T = np.asarray(statistic, float)
    T = T**2 if test == "w" else T
    g = np.asarray(groups)
    sel = np.asarray(sel, int)
    idx = np.flatnonzero(np.asarray(dof) > 0)
    if sel.size == 0 or idx.size == 0:
        return np.zeros(0, g.dtype if g.size else int)
    order = idx[np.lexsort((-T[idx], g[idx]))]  # by point, then statistic descending
    gs = g[order]
    start = np.flatnonzero(np.r_[True, gs[1:] != gs[:-1]])
    end = np.r_[start[1:], order.size]
    best = order[start]
    second = np.where(start + 1 < end, T[order[np.minimum(start + 1, order.size - 1)]], -np.inf)
    k = np.searchsorted(gs[start], g[sel])
    rival = np.where(best[k] == sel, second[k], T[best[k]])  # the best other ray of the point
    return np.unique(g[sel][rival >= T[sel] - float(margin)])


@dataclass(frozen=True)
class RejectedObservation:
    """An image observation removed as a blunder.

    Attributes
    ----------
    index : int
        Row in the block's observations.
    point_id, image_id : str
    col_px, row_px : float
        The measurement.
    residual_px : (2,) ndarray
        Predicted - measured (col, row) at the adjustment where it was
        rejected, pixels.
    statistic : float
        Its test value then (T or max |w|, see `observation_tests`).
    dof : int
    p_value : float
    redundancy : float
    round : int
        Adjustment (round) after which it was rejected, from 1.
    stage : str
        "robust": tested at the robust solution (screening of gross
        errors); "plain": at the plain least-squares solution.
    located : bool
        False when the point's blunder could not be told from its other rays
        (`ambiguous_points`): every ray of the point was rejected with it.
    """

    index: int
    point_id: str
    image_id: str
    col_px: float
    row_px: float
    residual_px: np.ndarray
    statistic: float
    dof: int
    p_value: float
    redundancy: float
    round: int
    stage: str = "plain"
    located: bool = True
