"""GTSAM factors and a resection for the 26-parameter orbital pushbroom (`factors.orbit`).

Variables
---------
Sensor
    A ``Vector`` z (k,) of *scaled corrections* to a nominal model's
    parameters: the parameters named by ``free`` (a subset of
    `factors.orbit.ORBIT_PARAMS`, default all 26, in that order) are
    ``theta = theta_0 + scales * z``, the others stay at their nominal
    values. ``scales`` defaults to `DEFAULT_SIGMAS`, so that z is in units of
    the a-priori sigmas: well scaled (every entry O(1)) whatever the physical
    units (radians, metres, seconds, millimetres). Tangent = z itself.
Ground
    A ``gtsam.Point3`` of east, north, up metres in a `LocalFrame`, tangent =
    the 3-vector; or a fixed point.

Factors
-------
`orbit_factor`
    one observation: residual (2,) = predicted - measured (col, row), pixels;
    ``H[0]`` (2, k) pixels per unit of z, ``H[1]`` (2, 3) pixels per metre.
`orbit_control_factor`
    all fixed control points of one image in one factor (vectorised):
    residual (2 N,) ordered (col_0, row_0, col_1, ...), ``H[0]`` (2 N, k).
`orbit_prior_factor`
    zero-mean prior on z with `DEFAULT_SIGMAS` (or given) sigmas.

`DEFAULT_SIGMAS`, `default_sigmas` and `free_indices` are defined in
`factors.orbit` (pure numpy, shared with `factors.sensors.OrbitSensor`) and
re-exported here.

`resect_orbit` adjusts one image's parameters to control points, with priors,
rank reporting and covariances. (It is an estimation problem and would sit
naturally in `estimation`; it lives here for now.) Two paths give one answer
(DESIGN.md, "One answer from two paths"):

``path="batch"`` (default)
    every evaluation one batched projection of all points with their
    Jacobians (`factors.sensors.OrbitSensor.project_jacobians`); control
    points with covariances (``points_cov_m2``) are variables eliminated
    per point (3 x 3 blocks, the Schur complement onto the k parameters), so
    the solve costs N small inversions and one k x k Cholesky; the iteration
    is `factors.ephemeris_factor.gauss_newton_arrays` (the rules of
    `estimation.solvers.gauss_newton`, but steps too small for the error test
    to judge are taken without it) and the covariance the inverse reduced
    normal matrix.
``path="graph"``
    the GTSAM graph: one `orbit_control_factor` for fixed points, or one
    `orbit_factor` (CustomFactor) and one ``PriorFactorPoint3`` per point
    with covariances, `estimation.solvers.gauss_newton` and
    ``gtsam.Marginals``. Measured: 219 s for 200 points with covariances
    (GTSAM copies the Values into every callback), against a fraction of a
    second in batch. The tests check that both agree (1e-6 relative).

The projections round at ~1e-10 px, and near the optimum that hides a
step's decrease from the error test: the graph path stops wherever the
halvings fail, on some scenes 1e-6-2e-6 posterior sigmas short of the
Gauss-Newton fixed point, which the batch path reaches (see
`factors.ephemeris_factor.gauss_newton_arrays`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from .custom import guarded_factor
from .geodesy import LocalFrame
from .ground_factors import noise_model
from .orbit import DEFAULT_SIGMAS, ORBIT_PARAMS, OrbitalPushbroom, default_sigmas, free_indices

__all__ = [
    "DEFAULT_SIGMAS",
    "default_sigmas",
    "free_indices",
    "corrected_model",
    "orbit_factor",
    "orbit_control_factor",
    "orbit_prior_factor",
    "OrbitResectionResult",
    "RESECTION_PATHS",
    "resect_orbit",
]


def _scales(scales, idx) -> np.ndarray:
    s = DEFAULT_SIGMAS if scales is None else np.asarray(scales, float)
    if s.shape != (len(ORBIT_PARAMS),) or not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError(f"`scales` must be {len(ORBIT_PARAMS)} positive finite numbers, got shape {s.shape}")
    return s[idx]


def corrected_model(model0: OrbitalPushbroom, z, free=None, scales=None) -> OrbitalPushbroom:
    """``model0`` with the scaled corrections ``z`` applied: theta[free] += scales[free] * z."""
    idx = free_indices(free)
    z = np.asarray(z, float)
    if z.shape != idx.shape:
        raise ValueError(f"`z` must have shape {idx.shape}, got {z.shape}")
    v = model0.params.copy()
    v[idx] += _scales(scales, idx) * z
    return model0.with_params(v)


def _measurement(name, value, shape):
    m = np.asarray(value, dtype=float)
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ValueError(f"`{name}` must be finite pixels of shape {shape}, got {m.shape}")
    return m


def orbit_factor(model0: OrbitalPushbroom, frame: LocalFrame, key: int, col_row_px, noise=1.0, *,
                 point_key: int | None = None, point_enu_m=None, free=None, scales=None,
                 **project_options) -> gtsam.CustomFactor:
    """One image observation of a ground point by the orbital pushbroom.

    Parameters
    ----------
    model0 : OrbitalPushbroom
        Nominal model: the corrections are applied to its parameters.
    frame : LocalFrame
        Frame of the ground point (ENU metres).
    key : int
        Vector variable z (k,): scaled corrections of the ``free`` parameters.
    col_row_px : (2,) array_like
        Measured (col, row), pixels.
    noise : float, (2,), (2, 2) or gtsam noise model
        Pixels.
    point_key : int, optional
        Ground point variable (Point3, ENU metres in ``frame``); or
    point_enu_m : (3,) array_like, optional
        a fixed ground point. Exactly one of the two.
    free : sequence of str, optional
        Names from `ORBIT_PARAMS` held by z, in its order; default all 26.
    scales : (26,) array_like, optional
        Physical size of one unit of z per parameter; default `DEFAULT_SIGMAS`.
    **project_options
        Passed to `OrbitalPushbroom.project_ecef` (e.g. ``margin_rows``).

    Returns
    -------
    gtsam.CustomFactor
        Keys (key, [point_key]). Residual = predicted - measured (pixels),
        unwhitened; ``H[0] = d(col, row)/d theta[free] * scales[free]`` (2, k),
        ``H[1] = d(col, row)/d p_ecef @ R^T`` (2, 3) pixels per metre (R the
        frame's ECEF -> ENU rotation). The line time is solved anew at every
        evaluation, and its dependence on every parameter is in the
        Jacobians (implicit function theorem, `OrbitalPushbroom.project_jacobians_ecef`).

    Raises
    ------
    ValueError
        For a bad measurement, both or neither of ``point_key`` and
        ``point_enu_m``, or bad ``free`` / ``scales``.
    """
    if not isinstance(model0, OrbitalPushbroom):
        raise TypeError(f"`model0` must be an OrbitalPushbroom, got {type(model0).__name__}")
    meas = _measurement("col_row_px", col_row_px, (2,))
    if (point_key is None) == (point_enu_m is None):
        raise ValueError("give exactly one of `point_key` (a ground variable) or `point_enu_m` (a fixed point)")
    fixed = None if point_enu_m is None else frame.enu2ecef(_measurement("point_enu_m", point_enu_m, (3,)))
    idx = free_indices(free)
    sc = _scales(scales, idx)
    nm = noise_model(noise, 2, "noise")
    keys, dims = [key], [idx.size]
    if point_key is not None:
        keys.append(point_key)
        dims.append(3)
    R = np.asarray(frame.rotation)
    o = np.asarray(frame.origin_ecef)
    project_options.pop("full_output", None)

    def error(values, want):
        m = corrected_model(model0, values.atVector(key), free, scales)
        G = fixed if point_key is None else np.asarray(values.atPoint3(point_key), float) @ R + o
        if not want:
            c, r = m.project_ecef(G[None], **project_options)
            return np.array([c[0], r[0]]) - meas, None
        c, r, Jg, Jp = m.project_jacobians_ecef(G[None], **project_options)
        H = [Jp[0][:, idx] * sc]
        if point_key is not None:
            H.append(Jg[0] @ R.T)
        return np.array([c[0], r[0]]) - meas, H

    return guarded_factor(nm, keys, dims, error, name="orbit_factor")


def orbit_control_factor(model0: OrbitalPushbroom, frame: LocalFrame, key: int, points_enu_m, col_row_px,
                         noise=1.0, *, free=None, scales=None, **project_options) -> gtsam.CustomFactor:
    """All fixed control points of one image in one (vectorised) factor.

    Parameters
    ----------
    model0, frame, key, free, scales, project_options
        As `orbit_factor`.
    points_enu_m : (N, 3) array_like
        Fixed ground points, ENU metres in ``frame``.
    col_row_px : (N, 2) array_like
        Their measured (col, row), pixels.
    noise : float, (N,) or (2 N,) array_like, or gtsam noise model of dim 2 N
        Pixel sigma: one for all, one per point, or one per coordinate in
        residual order.

    Returns
    -------
    gtsam.CustomFactor
        Residual (2 N,) = predicted - measured, ordered (col_0, row_0, col_1,
        row_1, ...); ``H[0]`` (2 N, k). Equivalent to N `orbit_factor` with
        fixed points, at the cost of one.
    """
    if not isinstance(model0, OrbitalPushbroom):
        raise TypeError(f"`model0` must be an OrbitalPushbroom, got {type(model0).__name__}")
    P = np.asarray(points_enu_m, float)
    if P.ndim != 2 or P.shape[1] != 3 or not np.all(np.isfinite(P)):
        raise ValueError(f"`points_enu_m` must be finite metres of shape (N, 3), got {P.shape}")
    N = P.shape[0]
    meas = _measurement("col_row_px", col_row_px, (N, 2)).reshape(-1)
    if not isinstance(noise, gtsam.noiseModel.Base):
        s = np.asarray(noise, float)
        if s.shape == (N,):  # one sigma per point -> per coordinate
            s = np.repeat(s, 2)
        noise = s if s.ndim else float(s)
    nm = noise_model(noise, 2 * N, "noise")
    G = frame.enu2ecef(P)
    idx = free_indices(free)
    sc = _scales(scales, idx)
    project_options.pop("full_output", None)

    def error(values, want):
        m = corrected_model(model0, values.atVector(key), free, scales)
        if not want:
            c, r = m.project_ecef(G, **project_options)
            return np.column_stack([c, r]).reshape(-1) - meas, None
        c, r, _, Jp = m.project_jacobians_ecef(G, **project_options)
        return np.column_stack([c, r]).reshape(-1) - meas, [(Jp[:, :, idx] * sc).reshape(2 * N, idx.size)]

    return guarded_factor(nm, [key], [idx.size], error, name="orbit_control_factor")


def orbit_prior_factor(key: int, free=None, sigmas=None, scales=None) -> gtsam.PriorFactorVector:
    """Zero-mean prior on the scaled corrections z of ``free``: sigma_z = sigmas / scales.

    ``sigmas`` (26,) default `DEFAULT_SIGMAS` (physical units, `ORBIT_PARAMS`
    order); with the default ``scales`` too, z has unit sigmas.
    """
    idx = free_indices(free)
    s = DEFAULT_SIGMAS if sigmas is None else np.asarray(sigmas, float)
    if s.shape != (len(ORBIT_PARAMS),) or not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError(f"`sigmas` must be {len(ORBIT_PARAMS)} positive finite numbers, got shape {s.shape}")
    sigma_z = s[idx] / _scales(scales, idx)
    return gtsam.PriorFactorVector(key, np.zeros(idx.size), gtsam.noiseModel.Diagonal.Sigmas(sigma_z))


# ----------------------------------------------------------------- resection
@dataclass(frozen=True)
class OrbitResectionResult:
    """Outcome of `resect_orbit`.

    Attributes
    ----------
    model : OrbitalPushbroom
        The nominal model with the estimated corrections applied.
    free : tuple of str
        The estimated parameters, in the order of ``correction`` and ``cov``.
    correction : (k,) ndarray
        Estimated theta - theta_0 of ``free``, in their `ORBIT_PARAMS` units.
    cov : (k, k) ndarray
        Covariance of ``correction`` (units of the names, squared), from
        `gtsam.Marginals` with the given pixel sigmas (a priori).
    z : (k,) ndarray
        The scaled corrections (units of ``scales``).
    cov_z : (k, k) ndarray
        Their covariance.
    points_enu_m : (N, 3) ndarray
        Ground points: estimated if they were variables, else as given.
    residuals_px : (N, 2) ndarray
        Predicted - measured (col, row).
    variance_factor : float
        chi2 / dof (dof = 2 N with priors, 2 N - k without); NaN for dof <= 0.
    iterations : int
    converged : bool
    """

    model: OrbitalPushbroom
    free: tuple
    correction: np.ndarray
    cov: np.ndarray
    z: np.ndarray
    cov_z: np.ndarray
    points_enu_m: np.ndarray
    residuals_px: np.ndarray
    variance_factor: float
    iterations: int
    converged: bool

    @property
    def sigmas(self) -> np.ndarray:
        """(k,) a-priori standard deviations of ``correction``."""
        return np.sqrt(np.diag(self.cov))

    @property
    def correlation(self) -> np.ndarray:
        """(k, k) correlation matrix of the estimated parameters."""
        s = np.sqrt(np.diag(self.cov_z))
        return self.cov_z / np.outer(s, s)


SENSOR_KEY = gtsam.symbol("o", 0)

RESECTION_PATHS: tuple[str, ...] = ("batch", "graph")
"""The implementations of `resect_orbit` (module docstring)."""


def _information(graph, values, keys, n):
    """Information of the first n tangent dims (the variables ``keys``): the Schur complement of the rest."""
    ordering = gtsam.Ordering()
    rest = [k for k in values.keys() if k not in keys]
    for k in list(keys) + rest:
        ordering.push_back(k)
    H, _ = graph.linearize(values).hessian(ordering)
    A = H[:n, :n]
    if H.shape[0] > n:
        B = H[:n, n:]
        A = A - B @ np.linalg.solve(H[n:, n:], B.T)
    return 0.5 * (A + A.T)


def resect_orbit(
    model0: OrbitalPushbroom,
    frame: LocalFrame,
    points_enu_m,
    col_row_px,
    *,
    sigma_px=1.0,
    free: Sequence[str] | None = None,
    prior_sigmas=DEFAULT_SIGMAS,
    points_cov_m2=None,
    scales=None,
    rank_rel_tol: float = 1e-4,
    max_iter: int = 50,
    path: str = "batch",
    **project_options,
) -> OrbitResectionResult:
    """Adjust an orbital pushbroom's parameters to ground control points.

    Parameters
    ----------
    model0 : OrbitalPushbroom
        Nominal model (initial values, and the prior mean).
    frame : LocalFrame
        Frame of the points.
    points_enu_m : (N, 3) array_like
        Control points, ENU metres in ``frame``.
    col_row_px : (N, 2) array_like
        Their measured pixels.
    sigma_px : float or (N,) array_like
        Pixel sigma per coordinate (of each point).
    free : sequence of str, optional
        Parameters to estimate (`ORBIT_PARAMS` names); default all 26.
    prior_sigmas : (26,) array_like or None
        A-priori sigmas about ``model0`` (physical units); default
        `DEFAULT_SIGMAS`. None: no priors; then the control alone must
        determine ``free`` and the rank is checked.
    points_cov_m2 : (N, 3, 3) or (3, 3) array_like, optional
        Covariances of the control points (ENU axes of ``frame``, m^2); the
        points then become variables with these priors. Default: fixed, exact.
    scales : (26,) array_like, optional
        Units of the scaled correction variable; default `DEFAULT_SIGMAS`.
    rank_rel_tol : float
        Without priors: the information of the free parameters (the points
        eliminated), Jacobi-scaled to unit diagonal, must have no eigenvalue
        below ``rank_rel_tol`` x its largest. For two parameters the scaled
        eigenvalues are 1 +- rho, so the default 1e-4 rejects correlations
        |rho| > (1 - tol) / (1 + tol) = 0.9998: such combinations are not
        estimated, only guessed from the noise.
    max_iter : int
        Gauss-Newton iteration cap (`estimation.solvers.gauss_newton`).
    path : {"batch", "graph"}
        "batch" (default): batched projections and a per-point Schur
        elimination; "graph": GTSAM CustomFactors and Marginals (module
        docstring). The same answer to ~1e-9 relative.
    **project_options
        Passed to `OrbitalPushbroom.project_ecef` (e.g. ``margin_rows``).

    Returns
    -------
    OrbitResectionResult

    Raises
    ------
    estimation.degeneracy.RankDeficiencyError
        Without priors, when some combination of the free parameters is
        (nearly) undetermined; its ``directions`` name the combinations, e.g.
        the across-track position against the view angle, which a narrow field
        of view (3.5 deg here) cannot separate.
    ValueError
        For bad input.
    """
    P = np.asarray(points_enu_m, float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"`points_enu_m` must have shape (N, 3), got {P.shape}")
    N = P.shape[0]
    meas = _measurement("col_row_px", col_row_px, (N, 2))
    sig = np.broadcast_to(np.asarray(sigma_px, float), (N,))
    if not np.all(np.isfinite(sig) & (sig > 0)):
        raise ValueError("`sigma_px` must be positive and finite")
    if path not in RESECTION_PATHS:
        raise ValueError(f"`path` must be one of {RESECTION_PATHS}, got {path!r}")
    idx = free_indices(free)
    names = tuple(ORBIT_PARAMS[i] for i in idx)
    sc = _scales(scales, idx)
    C = None if points_cov_m2 is None else np.broadcast_to(np.asarray(points_cov_m2, float), (N, 3, 3))
    run = _resect_graph if path == "graph" else _resect_batch
    z, cov_z, Pe, resid, err, its, conv = run(model0, frame, P, meas, sig, idx, names, sc, prior_sigmas, C, scales,
                                              rank_rel_tol, max_iter, project_options)
    k = idx.size
    model = corrected_model(model0, z, names, scales)
    dof = 2 * N if prior_sigmas is not None else 2 * N - k
    vf = 2.0 * err / dof if dof > 0 else float("nan")
    D = np.diag(sc)
    return OrbitResectionResult(model, names, sc * z, D @ cov_z @ D, z, cov_z, Pe, resid, float(vf), its, conv)


def _rank_error(A, names, rank_rel_tol):
    from .degeneracy import RankDeficiencyError, undetermined_directions

    dirs = undetermined_directions(A, names, rel_tol=rank_rel_tol)  # Jacobi-scaled
    if dirs:
        raise RankDeficiencyError(
            "the control does not determine the orbital parameters: (nearly) undetermined combination(s) "
            + "; ".join(f"[{d.description}] (relative eigenvalue {d.relative:.1e})" for d in dirs)
            + " (Jacobi-scaled: each parameter in units of its own information). Add priors (prior_sigmas) or "
            "free fewer parameters.",
            dirs,
        )


def _indeterminate(A, names, who):
    from .degeneracy import RankDeficiencyError, undetermined_directions

    d = undetermined_directions(A, names, rel_tol=1.0)[0]
    return RankDeficiencyError(
        f"{who} found the system indeterminate; the weakest combination is [{d.description}] "
        f"(relative eigenvalue {d.relative:.1e}). Add priors (prior_sigmas) or free fewer parameters.", [d])


def _resect_graph(model0, frame, P, meas, sig, idx, names, sc, prior_sigmas, C, scales, rank_rel_tol, max_iter,
                  project_options):
    """The GTSAM path: returns (z, cov_z, points, residuals, error, iterations, converged)."""
    from .graph_solvers import gauss_newton

    N = P.shape[0]
    k = idx.size
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insert(SENSOR_KEY, np.zeros(k))
    if prior_sigmas is not None:
        graph.add(orbit_prior_factor(SENSOR_KEY, names, prior_sigmas, scales))
    point_keys = []
    if C is None:
        graph.add(orbit_control_factor(model0, frame, SENSOR_KEY, P, meas, sig, free=names, scales=scales,
                                       **project_options))
    else:
        for i in range(N):
            pk = gtsam.symbol("g", i)
            point_keys.append(pk)
            values.insert(pk, P[i])
            graph.add(gtsam.PriorFactorPoint3(pk, P[i], noise_model(C[i], 3, f"points_cov_m2[{i}]")))
            graph.add(orbit_factor(model0, frame, SENSOR_KEY, meas[i], float(sig[i]), point_key=pk, free=names,
                                   scales=scales, **project_options))
    if prior_sigmas is None:
        _rank_error(_information(graph, values, [SENSOR_KEY], k), names, rank_rel_tol)
    try:
        res = gauss_newton(graph, values, max_iter=max_iter, raise_on_failure=False)
        est = res.values
        keys = gtsam.KeyVector([SENSOR_KEY])
        cov_z = gtsam.Marginals(graph, est).jointMarginalCovariance(keys).fullMatrix()
    except RuntimeError as exc:  # GTSAM's IndeterminantLinearSystemException
        raise _indeterminate(_information(graph, values, [SENSOR_KEY], k), names, "GTSAM") from exc
    z = np.asarray(est.atVector(SENSOR_KEY), float)
    model = corrected_model(model0, z, names, scales)
    Pe = np.array([est.atPoint3(pk) for pk in point_keys]) if point_keys else P.copy()
    c, r = model.project_ecef(frame.enu2ecef(Pe), **project_options)
    resid = np.column_stack([c, r]) - meas
    return z, np.asarray(cov_z, float), Pe, resid, float(graph.error(est)), res.iterations, res.converged


def _spd_solve(S, g=None, *, inverse=False):
    """Jacobi-scaled Cholesky solve of S x = g and/or S^-1 (LinAlgError if S is not positive definite)."""
    from scipy.linalg import cho_factor, cho_solve

    d = np.sqrt(np.diag(S))
    if not np.all(np.isfinite(d) & (d > 0)):
        raise np.linalg.LinAlgError("the reduced normal matrix has a zero or non-finite diagonal")
    c = cho_factor(S / np.outer(d, d), lower=False, check_finite=False)
    diag = np.abs(np.diag(c[0]))
    if diag.min() <= 1e-7 * diag.max():  # scaled condition number above 1e14
        raise np.linalg.LinAlgError("the reduced normal matrix is (numerically) singular")
    out = []
    if g is not None:
        out.append(cho_solve(c, g / d, check_finite=False) / d)
    if inverse:
        Si = cho_solve(c, np.eye(d.size), check_finite=False) / np.outer(d, d)
        out.append(0.5 * (Si + Si.T))
    return out[0] if len(out) == 1 else tuple(out)


def _point_information(C):
    """(N, 3, 3) inverses of the control-point covariances, checked as `noise_model` checks one."""
    if not np.all(np.isfinite(C)):
        i = int(np.flatnonzero(~np.all(np.isfinite(C.reshape(-1, 9)), axis=1))[0])
        raise ValueError(f"`points_cov_m2[{i}]` must be finite, got {C[i]!r}")
    asym = ~np.all(np.isclose(C, np.swapaxes(C, -1, -2), rtol=1e-12, atol=0).reshape(-1, 9), axis=1)
    if asym.any():
        raise ValueError(f"`points_cov_m2[{int(np.flatnonzero(asym)[0])}]` covariance must be symmetric")
    ev = np.linalg.eigvalsh(C)
    bad = ~np.all(ev > 0, axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"`points_cov_m2[{i}]` covariance must be positive definite, eigenvalues {ev[i]}")
    Ci = np.linalg.inv(C)
    return 0.5 * (Ci + np.swapaxes(Ci, -1, -2))


def _resect_batch(model0, frame, P, meas, sig, idx, names, sc, prior_sigmas, C, scales, rank_rel_tol, max_iter,
                  project_options):
    """The batch path (module docstring): returns as `_resect_graph`."""
    from .ephemeris_factor import RESIDUAL_FLOOR_PX, gauss_newton_arrays, whitened_solve
    from .orbit import OrbitError
    from .sensors.orbit_sensor import OrbitSensor

    N = P.shape[0]
    k = idx.size
    opts = dict(project_options)
    opts.pop("full_output", None)
    margin = opts.pop("margin_rows", 0.0)
    theta0 = model0.params[idx]
    sensor = OrbitSensor(model0, frame, names, margin_rows=margin, solver_options=opts)
    wz = None
    if prior_sigmas is not None:
        s = np.asarray(prior_sigmas, float)
        if s.shape != (len(ORBIT_PARAMS),) or not np.all(np.isfinite(s) & (s > 0)):
            raise ValueError(f"`sigmas` must be {len(ORBIT_PARAMS)} positive finite numbers, got shape {s.shape}")
        wz = sc / s[idx]  # 1 / sigma_z, as orbit_prior_factor
    w = 1.0 / sig
    Ci = None if C is None else _point_information(C)

    def split(x):
        return x[:k], (P if Ci is None else x[k:].reshape(N, 3))

    def project(x, jac):
        z, Pe = split(x)
        sn = sensor.with_params(theta0 + sc * z)
        pr = sn.project_jacobians(Pe) if jac else sn.project(Pe)
        if not pr.ok.all():
            bad = np.flatnonzero(~pr.ok)
            raise OrbitError(f"{bad.size} of {N} point(s) not imaged at the current parameters; first indices "
                             f"{bad[:10].tolist()}", bad, pr.status[bad])
        return pr, z, Pe

    def error(x):
        pr, z, Pe = project(x, False)
        r = (pr.pixels - meas) * w[:, None]
        e = 0.5 * float(np.sum(r * r))
        if wz is not None:
            e += 0.5 * float(np.sum((z * wz) ** 2))
        if Ci is not None:
            d = Pe - P
            e += 0.5 * float(np.einsum("ni,nij,nj->", d, Ci, d))
        return e

    def system(x):
        """The linearised system at x: the whitened rows (fixed points) or the reduced normal equations."""
        pr, z, Pe = project(x, True)
        r = (pr.pixels - meas) * w[:, None]  # (N, 2) whitened residuals
        Jz = pr.J_params * (sc * w[:, None, None])  # (N, 2, k) per unit of z
        if Ci is None:
            A = Jz.reshape(2 * N, k)
            b = -r.reshape(-1)
            if wz is not None:
                A = np.vstack([A, np.diag(wz)])
                b = np.concatenate([b, -z * wz])
            return pr, A, b
        Jp = pr.J_point * w[:, None, None]  # (N, 2, 3) per metre
        Jz2 = Jz.reshape(2 * N, k)
        Hzz = Jz2.T @ Jz2
        gz = -Jz2.T @ r.reshape(-1)
        if wz is not None:
            Hzz = Hzz + np.diag(wz * wz)
            gz = gz - z * wz * wz
        JzT = np.swapaxes(Jz, 1, 2)
        Hzp = JzT @ Jp  # (N, k, 3)
        Hpp = np.swapaxes(Jp, 1, 2) @ Jp + Ci  # (N, 3, 3)
        gp = -np.einsum("nri,nr->ni", Jp, r) - np.einsum("nij,nj->ni", Ci, Pe - P)
        Hinv = np.linalg.inv(Hpp)
        T = Hzp @ Hinv  # (N, k, 3)
        S = Hzz - np.einsum("nka,nla->kl", T, Hzp)
        g = gz - np.einsum("nka,na->k", T, gp)
        return pr, 0.5 * (S + S.T), g, Hzp, Hinv, gp, gz

    def information(x):  # of the parameters, the points eliminated (as `_information` of the graph)
        out = system(x)
        return out[1].T @ out[1] if Ci is None else out[1]

    x0 = np.zeros(k) if Ci is None else np.concatenate([np.zeros(k), P.reshape(-1)])
    if prior_sigmas is None:
        _rank_error(information(x0), names, rank_rel_tol)

    def step(x):
        """The Gauss-Newton step, its predicted decrease 0.5 delta' g (g = A' b of the whole system) and the
        rounding bound of `gauss_newton_arrays`."""
        out = system(x)
        noise = RESIDUAL_FLOOR_PX * float(np.sum(np.abs(out[0].pixels - meas) * (w * w)[:, None]))
        if Ci is None:
            A, b = out[1], out[2]
            dz = whitened_solve(A, b)
            return dz, 0.5 * float(dz @ (A.T @ b)), noise
        _, S, g, Hzp, Hinv, gp, gz = out
        dz = _spd_solve(S, g)
        dp = np.einsum("nij,nj->ni", Hinv, gp - np.einsum("nka,k->na", Hzp, dz))
        return np.concatenate([dz, dp.reshape(-1)]), 0.5 * float(dz @ gz + np.sum(dp * gp)), noise

    try:
        res = gauss_newton_arrays(error, step, x0, max_iter=max_iter, raise_on_failure=False)
        out = system(res.x)
        if Ci is None:
            _, cov_z = whitened_solve(out[1], out[2], covariance=True)
        else:
            cov_z = _spd_solve(out[1], inverse=True)
    except np.linalg.LinAlgError as exc:
        raise _indeterminate(information(x0), names, "the Cholesky factorisation") from exc
    z, Pe = split(res.x)
    pr = out[0]
    return z.copy(), cov_z, np.array(Pe, float), pr.pixels - meas, res.error, res.iterations, res.converged
