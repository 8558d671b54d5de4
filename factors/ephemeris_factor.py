"""GTSAM factor on the 23 corrections of an `EphemerisModel`, and a small adjustment driver.

Variables
---------
corrections
    ``gtsam`` Vector of the corrections named by ``free`` (default all 23,
    `factors.ephemeris.CORRECTION_NAMES` order and units), absolute values:
    the model's own corrections are used only for the parameters not in
    ``free``. Tangent = the vector itself.
ground point
    ``gtsam.Point3`` of east, north, up metres in a `LocalFrame`, tangent the
    same 3-vector (as `factors.ground_factors`); or a fixed point.

Factor
------
`ephemeris_factor`: residual (2,) = projected - measured (col, row), pixels;
Jacobians (2, k) pixels per unit of each correction and (2, 3) pixels per
metre, analytic (`EphemerisModel.project_ecef_jacobians`, implicit function
theorem), checked by `factors.custom.guarded_factor`.

`adjust_corrections` estimates the corrections from ground control points
(fixed ground points), with an optional prior from `DEFAULT_SIGMAS`. Without
a prior it first checks which combinations the data determine and raises
`estimation.degeneracy.RankDeficiencyError` naming the others. Two paths
give one answer (DESIGN.md, "One answer from two paths"):

``path="batch"`` (default)
    All observations in one batched call per evaluation
    (`factors.sensors.EphemerisSensor.project_jacobians`: the compiled
    projection and its analytic Jacobians w.r.t. the corrections, Newton
    started from the last solution), the whitened system [J / sigma_px;
    diag(1 / prior sigmas)] solved with its columns scaled to unit norm
    (`whitened_solve`: Cholesky of the normal equations, QR when they are
    ill-conditioned), the covariance its inverse normal matrix at the
    solution; the iteration is `gauss_newton_arrays`, the same
    Gauss-Newton with step halving and stopping rules as
    `estimation.solvers.gauss_newton`, except that steps too small for the
    error test to judge (their predicted decrease below the rounding of the
    error) are taken without it.
``path="graph"``
    One `ephemeris_factor` (a GTSAM CustomFactor) per control point and the
    prior factor, `estimation.solvers.gauss_newton` and ``gtsam.Marginals``.
    Measured (issue 15, numpy projection in the callbacks): 2.4 ms per factor
    linearisation, 161 s for 2,000 control points; `studies.bench_satellite`
    times both paths (the batch path: about 0.1 s). The tests check that both
    give the same corrections and covariance (1e-6 relative).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import gtsam
import numpy as np

from .custom import check_observation, guarded_factor
from .ephemeris import CORRECTION_NAMES, N_CORRECTIONS, EphemerisModel, default_sigma_vector
from .geodesy import LocalFrame
from .ground_factors import noise_model

__all__ = [
    "correction_indices",
    "ephemeris_factor_error",
    "ephemeris_factor",
    "correction_prior_factor",
    "CorrectionAdjustment",
    "ADJUST_PATHS",
    "adjust_corrections",
    "GNArrays",
    "gauss_newton_arrays",
    "RESIDUAL_FLOOR_PX",
    "whitened_solve",
]


def correction_indices(free: Sequence[str] | None) -> np.ndarray:
    """Indices into `CORRECTION_NAMES` of the names in ``free`` (None: all 23), in the given order.

    Raises
    ------
    ValueError
        For an unknown or repeated name, or an empty selection.
    """
    if free is None:
        return np.arange(N_CORRECTIONS)
    names = list(free)
    unknown = [n for n in names if n not in CORRECTION_NAMES]
    if unknown:
        raise ValueError(f"`free` has unknown correction name(s) {unknown}; expected names from CORRECTION_NAMES")
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"`free` must be a non-empty list of distinct names, got {names}")
    return np.array([CORRECTION_NAMES.index(n) for n in names])


def _full_vector(model: EphemerisModel, idx: np.ndarray, values_free) -> np.ndarray:
    v = np.array(model.corrections, dtype=float)
    v[idx] = np.asarray(values_free, float)
    return v


def ephemeris_factor_error(model: EphemerisModel, frame: LocalFrame, corrections_free, p_enu, col_row_px,
                           want_jacobians: bool = True, *, free_idx=None):
    """Residual and Jacobians of one image observation.

    Parameters
    ----------
    model : EphemerisModel
    frame : LocalFrame
        The frame of ``p_enu``.
    corrections_free : (k,) array
        Values of the corrections ``free_idx`` (default all 23).
    p_enu : (3,) array
        Ground point, ENU metres in ``frame``.
    col_row_px : (2,) array
        Measured pixels.
    want_jacobians : bool
    free_idx : (k,) int array, optional
        `correction_indices` of the variable; default all.

    Returns
    -------
    residual : (2,) ndarray
        Projected - measured, pixels.
    J_corr : (2, k) ndarray or None
        Pixels per unit of each free correction.
    J_enu : (2, 3) ndarray or None
        Pixels per metre of ``p_enu``: ``J_ecef @ frame.rotation`` since
        ``p_ecef = frame.rotation.T @ p_enu + origin``.
    """
    idx = np.arange(N_CORRECTIONS) if free_idx is None else np.asarray(free_idx)
    m = model.with_corrections(_full_vector(model, idx, corrections_free))
    p_ecef = frame.enu2ecef(np.asarray(p_enu, float))
    meas = np.asarray(col_row_px, float)
    if not want_jacobians:
        c, r = m.project_ecef(p_ecef, guess=(meas[0], meas[1]))
        return np.array([float(c), float(r)]) - meas, None, None
    c, r, J_g, J_t = m.project_ecef_jacobians(p_ecef, guess=(meas[0], meas[1]))
    return np.array([float(c), float(r)]) - meas, J_t[:, idx], J_g @ frame.rotation.T


def ephemeris_factor(
    model: EphemerisModel,
    frame: LocalFrame,
    corr_key: int,
    col_row_px,
    noise=1.0,
    *,
    point_key: int | None = None,
    point_m=None,
    free: Sequence[str] | None = None,
) -> gtsam.CustomFactor:
    """An image observation through the ephemeris model with adjustable corrections.

    Parameters
    ----------
    model : EphemerisModel
        Support data, effects, and the values of the corrections not in ``free``.
    frame : LocalFrame
        Local ENU frame of the ground point.
    corr_key : int
        Vector variable holding the ``free`` corrections (absolute values,
        `CORRECTION_NAMES` units).
    col_row_px : (2,) array_like
        Measured (col, row), pixels, (0, 0) the centre of the top-left pixel.
    noise : float, (2,), (2, 2) or gtsam noise model
        Pixels.
    point_key : int, optional
        Ground point variable (Point3, ENU metres in ``frame``); or
    point_m : (3,) array_like, optional
        a fixed ground point, ENU metres in ``frame``. Exactly one.
    free : sequence of str, optional
        Names of the corrections in the variable, in its order; default all 23.

    Returns
    -------
    gtsam.CustomFactor
        Keys (corr, [point]); residual = projected - measured, pixels.
        Projection starts from the measured pixel, so Newton takes 2-3 steps.
    """
    if not isinstance(model, EphemerisModel):
        raise TypeError(f"`model` must be an EphemerisModel, got {type(model).__name__}")
    if not isinstance(frame, LocalFrame):
        raise TypeError(f"`frame` must be a LocalFrame, got {type(frame).__name__}")
    meas, fixed = check_observation(col_row_px, point_key, point_m)
    idx = correction_indices(free)
    nm = noise_model(noise, 2, "noise")
    keys, dims = [corr_key], [idx.size]
    if point_key is not None:
        keys.append(point_key)
        dims.append(3)

    def error(values, want):
        v = np.asarray(values.atVector(corr_key), float)
        if v.shape != (idx.size,):
            raise ValueError(f"variable {corr_key} must be a Vector of {idx.size} corrections, got shape {v.shape}")
        p = np.asarray(values.atPoint3(point_key), float) if point_key is not None else fixed
        r, J_c, J_p = ephemeris_factor_error(model, frame, v, p, meas, want, free_idx=idx)
        if not want:
            return r, None
        return r, ([J_c, J_p] if point_key is not None else [J_c])

    return guarded_factor(nm, keys, dims, error, name="ephemeris_factor")


def _prior_sigma_vector(idx, sigmas) -> np.ndarray:
    s = default_sigma_vector()[idx] if sigmas is None else np.asarray(sigmas, float)
    if s.shape != (idx.size,) or not np.all(np.isfinite(s)) or not np.all(s > 0):
        raise ValueError(f"`sigmas` must be {idx.size} positive finite numbers, got {s!r}")
    return s


def correction_prior_factor(key: int, free: Sequence[str] | None = None, sigmas=None, mean=None):
    """A Gaussian prior on the correction variable: ``gtsam.PriorFactorVector``.

    Parameters
    ----------
    key : int
    free : sequence of str, optional
        The variable's corrections (default all 23).
    sigmas : (k,) array_like, optional
        A-priori sigmas in the names' units; default `DEFAULT_SIGMAS`.
    mean : (k,) array_like, optional
        Prior mean; default zeros (the vendor support data taken as right).
    """
    idx = correction_indices(free)
    s = _prior_sigma_vector(idx, sigmas)
    mu = np.zeros(idx.size) if mean is None else np.asarray(mean, float)
    if mu.shape != (idx.size,) or not np.all(np.isfinite(mu)):
        raise ValueError(f"`mean` must be {idx.size} finite numbers, got {mu!r}")
    return gtsam.PriorFactorVector(int(key), mu, gtsam.noiseModel.Diagonal.Sigmas(s))


@dataclass(frozen=True)
class CorrectionAdjustment:
    """Outcome of `adjust_corrections`.

    Attributes
    ----------
    model : EphemerisModel
        The adjusted model (all 23 corrections set).
    corrections : (k,) ndarray
        Estimates of the free corrections, in ``names`` order and units.
    covariance : (k, k) ndarray
        Their marginal covariance (units of the names, squared), from
        ``gtsam.Marginals`` at the solution.
    names : tuple of str
        The free corrections, the row order of ``covariance``.
    residuals_px : (n, 2) ndarray
        Projected - measured at the solution, pixels.
    iterations : int
    converged : bool
    error : float
        Final graph error, 0.5 x sum of squared whitened residuals.
    message : str
    """

    model: EphemerisModel
    corrections: np.ndarray
    covariance: np.ndarray
    names: tuple[str, ...]
    residuals_px: np.ndarray
    iterations: int
    converged: bool
    error: float
    message: str


def _check_determined(model, p_ecef, col_row, sigma_px, idx, max_sigma_ratio):
    """Raise RankDeficiencyError for combinations determined worse than max_sigma_ratio x their DEFAULT sigma."""
    from .degeneracy import RankDeficiencyError, undetermined_directions

    _, _, _, J_t = model.project_ecef_jacobians(p_ecef, guess=(col_row[:, 0], col_row[:, 1]))
    J = J_t[:, :, idx].reshape(-1, idx.size) / sigma_px
    info = J.T @ J
    scales = default_sigma_vector()[idx]
    top = float(np.linalg.eigvalsh(scales[:, None] * info * scales[None, :])[-1])
    threshold = 1.0 / max_sigma_ratio**2  # information of one a-priori sigma, scaled, is 1
    names = [CORRECTION_NAMES[i] for i in idx]
    dirs = undetermined_directions(info, names, rel_tol=threshold / max(top, np.finfo(float).tiny), scales=scales)
    if dirs:
        def ratio(d):
            return f"sigma {1 / np.sqrt(d.eigenvalue):.3g} x a-priori" if d.eigenvalue > 0 else "unbounded"

        listing = "; ".join(f"[{d.description}] ({ratio(d)})" for d in dirs[:6])
        raise RankDeficiencyError(
            f"the {col_row.shape[0]} observations do not determine {len(dirs)} combination(s) of the corrections "
            f"to within {max_sigma_ratio:g} x their DEFAULT_SIGMAS (in those units): {listing}"
            f"{' ...' if len(dirs) > 6 else ''}. Add a prior (prior_sigmas) or free fewer corrections.",
            dirs,
        )


ADJUST_PATHS: tuple[str, ...] = ("batch", "graph")
"""The implementations of `adjust_corrections` (module docstring)."""


class GNArrays(NamedTuple):
    """Outcome of `gauss_newton_arrays`: estimate, iterations, final error, convergence flag."""

    x: np.ndarray
    iterations: int
    error: float
    converged: bool


def gauss_newton_arrays(
    error: Callable[[np.ndarray], float],
    step: Callable[[np.ndarray], np.ndarray | tuple[np.ndarray, float]],
    x0,
    *,
    rel_tol: float = 1e-12,
    abs_tol: float = 1e-14,
    max_iter: int = 50,
    max_halvings: int = 20,
    raise_on_failure: bool = True,
) -> GNArrays:
    """`estimation.solvers.gauss_newton` on a flat state vector, without a factor graph.

    The same iteration, option for option: the Gauss-Newton step ``step(x)``
    (the minimiser of the linearised whitened system at x, additive update),
    halved while it does not reduce ``error`` (0.5 x the sum of squared
    whitened residuals), converged when the error falls below ``abs_tol`` or
    decreases by at most ``rel_tol`` x error, or when no halving reduces it.

    Two differences, both at the float64 floor of the residuals, where the
    error test cannot tell a step's decrease from the rounding of the two
    errors it compares (~1e-9 px per residual for these projections):
    ``step`` may return ``(delta, predicted)`` or ``(delta, predicted,
    noise)``, with ``predicted`` the decrease of the linearised error
    (``0.5 delta' A' b``) and ``noise`` a bound on the rounding of one error
    evaluation. A step whose predicted decrease is at most ``rel_tol`` x
    error is one the rule above would end on if it were accepted: it is taken
    without the test and the iteration ends, converged. A step predicted to
    decrease the error by less than ``noise`` is taken without the test too
    (it is a Gauss-Newton step at the end of the quadratic convergence), as
    long as such steps keep shrinking (each predicted below half the last);
    otherwise the halvings decide. So the result is the Gauss-Newton fixed
    point, not wherever the rounding stopped the halvings, and the last
    iterations cost one evaluation each instead of up to ``max_halvings + 1``.

    Raises
    ------
    factors.errors.ConvergenceError
        When ``max_iter`` is reached and ``raise_on_failure`` (also ``estimation.solvers.ConvergenceError``).
    """
    x = np.array(x0, dtype=float)
    err = float(error(x))
    tiny = np.finfo(float).tiny
    last_blind = np.inf
    for it in range(1, int(max_iter) + 1):
        delta = step(x)
        if isinstance(delta, tuple):
            delta, predicted, *noise = delta
            if predicted <= rel_tol * max(err, tiny):
                x = x + delta
                return GNArrays(x, it, float(error(x)), True)
            if noise and predicted <= noise[0] and predicted <= 0.5 * last_blind:
                last_blind = predicted
                x = x + delta
                err = float(error(x))
                if err <= abs_tol:
                    return GNArrays(x, it, err, True)
                continue
        scale = 1.0
        for _ in range(int(max_halvings) + 1):
            trial = x + (delta if scale == 1.0 else scale * delta)
            new_err = float(error(trial))
            if new_err <= err:
                break
            scale *= 0.5
        else:
            return GNArrays(x, it, err, True)  # no decrease: at the minimum within float precision
        decrease = err - new_err
        x, err = trial, new_err
        if err <= abs_tol or decrease <= rel_tol * max(err, tiny):
            return GNArrays(x, it, err, True)
    if raise_on_failure:
        from .errors import ConvergenceError

        raise ConvergenceError(f"Gauss-Newton did not converge in {max_iter} iterations (error {err:.6g})",
                               int(max_iter), err)
    return GNArrays(x, int(max_iter), err, False)


RESIDUAL_FLOOR_PX = 1e-8
"""Bound on the rounding of one projected pixel in the batch adjustments (the projections' Newton
tolerance; their float64 floor is 1e-10-2e-9 px): the ``noise`` of `gauss_newton_arrays` is this times
the whitened residuals' sum over their sigmas."""


def whitened_solve(A, b, *, covariance: bool = False):
    """Least-squares step of a whitened linear system ``A dx ~ b`` and, optionally, (A^T A)^-1.

    The columns are scaled to unit norm (Jacobi), then the scaled normal
    equations are solved by Cholesky when they are well conditioned (LAPACK's
    estimate of their condition number below 1e8: relative errors below
    ~1e-8, and 0.5 ms for 4,000 x 23 instead of 7 ms), else the scaled
    system by QR (``numpy.linalg.qr``), as GTSAM eliminates it. The scaling
    makes the columns comparable whatever their units (pixels per metre, per
    radian, per millimetre).

    Raises
    ------
    numpy.linalg.LinAlgError
        For a (numerically) rank-deficient system.
    """
    from scipy.linalg import cho_factor, cho_solve, lapack, solve_triangular

    A = np.asarray(A, float)
    b = np.asarray(b, float)
    d = np.sqrt(np.einsum("ij,ij->j", A, A))
    if not np.all(np.isfinite(d)) or np.any(d == 0):
        raise np.linalg.LinAlgError("the linear system has a zero or non-finite column")
    As = A / d
    k = A.shape[1]
    N = As.T @ As
    try:
        c = cho_factor(N, lower=False, check_finite=False)
        rcond, info = lapack.dpocon(c[0], np.abs(N).sum(axis=0).max())
        good = info == 0 and rcond > 1e-8
    except np.linalg.LinAlgError:
        good = False
    if good:
        dx = cho_solve(c, As.T @ b, check_finite=False) / d
        if not covariance:
            return dx
        C = cho_solve(c, np.eye(k), check_finite=False)
    else:
        Q, R = np.linalg.qr(As)
        diag = np.abs(np.diag(R))
        if diag.min() <= diag.max() * (k * np.finfo(float).eps):
            raise np.linalg.LinAlgError("the linear system is (numerically) rank deficient")
        dx = solve_triangular(R, Q.T @ b) / d
        if not covariance:
            return dx
        Ri = solve_triangular(R, np.eye(k))
        C = Ri @ Ri.T
    C = C / np.outer(d, d)
    return dx, 0.5 * (C + C.T)


def adjust_corrections(
    model: EphemerisModel,
    frame: LocalFrame,
    points_enu,
    col_row_px,
    sigma_px: float = 1.0,
    *,
    free: Sequence[str] | None = None,
    prior_sigmas="default",
    max_sigma_ratio: float = 10.0,
    path: str = "batch",
    **gn_options,
) -> CorrectionAdjustment:
    """Estimate the corrections of one image from ground control points.

    Parameters
    ----------
    model : EphemerisModel
        Starting corrections (the free ones) and fixed values (the others).
    frame : LocalFrame
    points_enu : (n, 3) array_like
        Control points, ENU metres in ``frame``, held fixed.
    col_row_px : (n, 2) array_like
        Their measured pixels.
    sigma_px : float
        Measurement sigma, pixels (isotropic).
    free : sequence of str, optional
        Corrections to estimate (default all 23).
    prior_sigmas : "default", None or (k,) array_like
        Prior on the free corrections (mean 0): `DEFAULT_SIGMAS`, none, or
        these sigmas.
    max_sigma_ratio : float
        Without a prior, combinations of the free corrections whose sigma
        from the data alone exceeds this multiple of their `DEFAULT_SIGMAS`
        (the information matrix analysed in those units) are reported as
        undetermined.
    path : {"batch", "graph"}
        "batch" (default): one batched projection with Jacobians per
        iteration and a dense solve; "graph": one GTSAM CustomFactor per
        point, GTSAM's elimination and Marginals (module docstring). Same
        answer to ~1e-9 relative.
    **gn_options
        Gauss-Newton options (``rel_tol``, ``abs_tol``, ``max_iter``,
        ``max_halvings``, ``raise_on_failure``) of
        `estimation.solvers.gauss_newton` / `gauss_newton_arrays`.

    Returns
    -------
    CorrectionAdjustment

    Raises
    ------
    estimation.degeneracy.RankDeficiencyError
        Without a prior, when some combination is undetermined in the above
        sense; its ``directions`` name the combinations.
    ValueError
        For inputs of the wrong shape or an unknown ``path``.
    factors.ephemeris.EphemerisError
        (batch path) When a control point cannot be projected.
    """
    p = np.asarray(points_enu, dtype=float)
    z = np.asarray(col_row_px, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or z.shape != (p.shape[0], 2):
        raise ValueError(f"`points_enu` must be (n, 3) and `col_row_px` (n, 2), got {p.shape} and {z.shape}")
    if not (np.isfinite(sigma_px) and sigma_px > 0):
        raise ValueError(f"`sigma_px` must be a positive number of pixels, got {sigma_px}")
    if path not in ADJUST_PATHS:
        raise ValueError(f"`path` must be one of {ADJUST_PATHS}, got {path!r}")
    idx = correction_indices(free)
    names = tuple(CORRECTION_NAMES[i] for i in idx)
    p_ecef = frame.enu2ecef(p)
    if prior_sigmas is None:
        _check_determined(model, p_ecef, z, float(sigma_px), idx, float(max_sigma_ratio))
    sig = None
    if prior_sigmas is not None:
        sig = None if isinstance(prior_sigmas, str) and prior_sigmas == "default" else prior_sigmas
    if path == "graph":
        est, cov, resid, its, conv, err = _adjust_graph(model, frame, p, z, p_ecef, float(sigma_px), idx, names,
                                                        prior_sigmas is not None, sig, gn_options)
    else:
        est, cov, resid, its, conv, err = _adjust_batch(model, frame, p, z, float(sigma_px), idx, names,
                                                        prior_sigmas is not None, sig, gn_options)
    adjusted = model.with_corrections(_full_vector(model, idx, est))
    msg = (f"{'converged' if conv else 'not converged'} in {its} iteration(s); "
           f"rms residual {np.sqrt(np.mean(resid**2)):.3g} px over {p.shape[0]} points")
    return CorrectionAdjustment(adjusted, est, cov, names, resid, its, conv, err, msg)


def _adjust_graph(model, frame, p, z, p_ecef, sigma_px, idx, names, with_prior, sig, gn_options):
    """The GTSAM path: one CustomFactor per control point, gauss_newton and Marginals."""
    from .graph_solvers import gauss_newton

    key = gtsam.symbol("c", 0)
    graph = gtsam.NonlinearFactorGraph()
    for pt, meas in zip(p, z):
        graph.add(ephemeris_factor(model, frame, key, meas, sigma_px, point_m=pt, free=names))
    if with_prior:
        graph.add(correction_prior_factor(key, names, sig))
    values = gtsam.Values()
    values.insert(key, np.array(model.corrections[idx], dtype=float))
    res = gauss_newton(graph, values, **gn_options)
    est = np.asarray(res.values.atVector(key), float)
    cov = np.asarray(gtsam.Marginals(graph, res.values).marginalCovariance(key), float)
    adjusted = model.with_corrections(_full_vector(model, idx, est))
    c, r = adjusted.project_ecef(p_ecef, guess=(z[:, 0], z[:, 1]))
    resid = np.stack([c, r], -1) - z
    return est, cov, resid, res.iterations, res.converged, res.error


def _adjust_batch(model, frame, p, z, sigma_px, idx, names, with_prior, sig, gn_options):
    """The batch path: `EphemerisSensor` projections of all points at once, `gauss_newton_arrays`."""
    from .ephemeris import EphemerisError
    from .sensors.ephemeris_sensor import EphemerisSensor

    sensor = EphemerisSensor(model, frame, names)
    k = idx.size
    w = 1.0 / sigma_px
    prior_w = None
    if with_prior:
        prior_w = 1.0 / _prior_sigma_vector(idx, sig)

    start = {"px": z}  # Newton starts from the measurements, then from the last solution (1-2 steps)

    def project(x, jac):
        s = sensor.with_params(x)
        pr = s.project_jacobians(p, guess=start["px"]) if jac else s.project(p, guess=start["px"])
        if not pr.ok.all():
            bad = np.flatnonzero(~pr.ok)
            raise EphemerisError(f"{bad.size} of {p.shape[0]} control point(s) not projected at the current "
                                 f"corrections; first indices {bad[:10].tolist()}", bad, pr.status[bad])
        start["px"] = pr.pixels
        return pr

    def error(x):
        r = (project(x, False).pixels - z) * w
        e = 0.5 * float(np.sum(r * r))
        if prior_w is not None:
            e += 0.5 * float(np.sum((x * prior_w) ** 2))
        return e

    def system(x):
        pr = project(x, True)
        A = pr.J_params.reshape(-1, k) * w
        b = -(pr.pixels - z).reshape(-1) * w
        if prior_w is not None:
            A = np.vstack([A, np.diag(prior_w)])
            b = np.concatenate([b, -x * prior_w])
        return A, b, pr

    def step(x):
        A, b, _ = system(x)
        dx = whitened_solve(A, b)
        n = 2 * p.shape[0]
        return dx, 0.5 * float(dx @ (A.T @ b)), RESIDUAL_FLOOR_PX * w * float(np.abs(b[:n]).sum())

    res = gauss_newton_arrays(error, step, model.corrections[idx], **gn_options)
    A, b, pr = system(res.x)
    _, cov = whitened_solve(A, b, covariance=True)
    return res.x, cov, pr.pixels - z, res.iterations, res.converged, res.error
