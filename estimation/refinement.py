"""Refining vendor RPCs with ground control: image-space compensation (block), and ground
polynomial correction, with covariances and check-point statistics.

Method 1 (`refine_compensation`): per image an affine correction in pixels
(`factors.compensation`: shift, shift-drift or affine), estimated in one GTSAM
block adjustment over all images with GCPs (3x3 priors, or exact), tie points
(unknown ground points) and a-priori sigmas on the corrections, so that a block
with few or no GCPs is still solvable (Grodecki and Dial 2003; Fraser and
Hanley 2003). Check points are left out of the adjustment, intersected with the
refined models and compared with their known coordinates; their predicted
covariance includes the uncertainty of the corrections.

Method 3 (`refine_ground_polynomial`): intersect with the vendor RPCs, then fit
a first- or second-order polynomial correction of the derived local ENU
coordinates to the GCPs (Di, Ma and Li 2003, method 2, eq. 11).

Conventions: lon/lat degrees (WGS84), h metres above the ellipsoid, pixels
with (0, 0) the centre of the top-left pixel; estimation in a local ENU frame;
covariances in m^2 in each point's east/north/up axes. RMS values of image
residuals are the root mean square of the 2-D residual length.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np
from scipy.stats import f as _f_dist

from factors import (
    COMPENSATION_NAMES,
    LocalFrame,
    RPCModel,
    compensated_project,
    compensated_project_jacobian,
    compensation_indices,
    enu_rotation,
    fold_compensation,
    full_compensation_vector,
    metres_per_degree,
)

from factors.compensation import DEFAULT_BIAS_SIGMA_M, default_compensation_sigmas_px, ground_sample_distance_m

from . import variance_components as _vce
from .accuracy import ce90_empirical, ce90_predicted, le90_empirical, le90_predicted, rmse
from .degeneracy import RankDeficiencyError, undetermined_directions
from .graph_redundancy import factor_leverages
from .solvers import gauss_newton, marginal_information
from .variance_components import group_redundancy, prior_conflict

__all__ = [
    "BlockPoints",
    "BlockObservations",
    "CheckPointStats",
    "CompensationResult",
    "GCPTest",
    "GroundPolynomialResult",
    "MIN_GCPS",
    "DEFAULT_BIAS_SIGMA_M",
    "default_compensation_sigmas_px",
    "refine_compensation",
    "refit_compensated",
    "refine_ground_polynomial",
    "RefitResult",
    "refine_refit",
    "ground_sample_distance_m",
]

MIN_GCPS = {"shift": 1, "shift-drift": 2, "affine": 3, "ground-poly1": 4, "ground-poly2": 10, "refit": 39}
"""Fewest GCPs each method needs when no a-priori sigmas constrain it (per image for
the compensation forms; 39 = free coefficients per coordinate of the full cubic)."""




@dataclass(frozen=True)
class BlockPoints:
    """Ground points of a block.

    Attributes
    ----------
    ids : tuple of str
    lon_deg, lat_deg, h_m : (N,) ndarray
        Known coordinates (GCPs and check points); ignored (may be NaN) for tie points.
    role : (N,) ndarray of str
        "gcp", "check" or "tie".
    cov_enu_m2 : (N, 3, 3) ndarray
        GCP covariance in the point's east/north/up axes, m^2; all zeros =
        exact. Ignored for other roles.
    """

    ids: tuple
    lon_deg: np.ndarray
    lat_deg: np.ndarray
    h_m: np.ndarray
    role: np.ndarray
    cov_enu_m2: np.ndarray

    def __post_init__(self):
        n = len(self.ids)
        for name in ("lon_deg", "lat_deg", "h_m"):
            a = np.asarray(getattr(self, name), float)
            if a.shape != (n,):
                raise ValueError(f"`{name}` must have shape ({n},), got {a.shape}")
            object.__setattr__(self, name, a)
        role = np.asarray(self.role, dtype=object)
        if role.shape != (n,):
            raise ValueError(f"`role` must have one entry per point ({n}), got shape {role.shape}")
        bad = [i for i, r in enumerate(role) if r not in ("gcp", "check", "tie")]
        if bad:
            raise ValueError(f"point {self.ids[bad[0]]!r}: `role` must be 'gcp', 'check' or 'tie', got "
                             f"{role[bad[0]]!r} ({len(bad)} point(s) like it)")
        object.__setattr__(self, "role", role)
        C = np.broadcast_to(np.asarray(self.cov_enu_m2, float), (n, 3, 3)).copy()
        problem = point_covariance_problem(self.ids, role, C)
        if problem:
            raise ValueError(problem[1])
        object.__setattr__(self, "cov_enu_m2", C)
        known = role != "tie"
        for name in ("lon_deg", "lat_deg", "h_m"):
            if not np.all(np.isfinite(getattr(self, name)[known])):
                raise ValueError(f"`{name}` must be finite for GCPs and check points")


def point_covariance_problem(ids, role, C):
    """The first point whose ENU covariance (m^2) cannot be used, as (index, message), or None.

    Unusable: not finite, not symmetric, not positive semi-definite, (a GCP) singular but
    not all zero (all zero means exact), or (a GCP or check point) a sigma above
    `MAX_CONTROL_SIGMA_M`: such a point does not control or check anything (a GCP with a
    1000 km sigma is a tie point, and a check point's NEES would pass whatever its error)."""
    C = np.asarray(C, float)

    def bad(i, why):
        return int(i), f"point {ids[i]!r} ({role[i]}): `cov_enu_m2` {why}: {np.round(C[i], 6).tolist()} m^2"

    nonfinite = np.flatnonzero(~np.isfinite(C).all(axis=(1, 2)))
    if nonfinite.size:
        return bad(nonfinite[0], "is not finite")
    scale = np.maximum(np.abs(C).max(axis=(1, 2)), np.finfo(float).tiny)
    asym = np.flatnonzero(np.abs(C - np.swapaxes(C, 1, 2)).max(axis=(1, 2)) > 1e-9 * scale)
    if asym.size:
        return bad(asym[0], "is not symmetric")
    ev = np.linalg.eigvalsh(0.5 * (C + np.swapaxes(C, 1, 2)))
    neg = np.flatnonzero(ev[:, 0] < -1e-12 * scale)
    if neg.size:
        return bad(neg[0], f"is not positive semi-definite (eigenvalues {np.round(ev[neg[0]], 6).tolist()} m^2)")
    zero = np.all(C == 0, axis=(1, 2))
    sing = np.flatnonzero((np.asarray(role) == "gcp") & ~zero & (ev[:, 0] <= 1e-12 * scale))
    if sing.size:
        return bad(sing[0], f"is singular (eigenvalues {np.round(ev[sing[0]], 6).tolist()} m^2): a GCP is "
                            "either exact (all zero) or has a positive-definite covariance")
    control = np.isin(np.asarray(role), ("gcp", "check"))
    loose = np.flatnonzero(control & (ev[:, -1] > MAX_CONTROL_SIGMA_M**2))
    if loose.size:
        i = loose[0]
        return int(i), (f"point {ids[i]!r} ({role[i]}): a coordinate sigma of {np.sqrt(ev[i, -1]):.3g} m, above "
                        f"{MAX_CONTROL_SIGMA_M:g} m: a point known that poorly controls or checks nothing; give it "
                        "role tie (or its real accuracy)")
    return None


MAX_CONTROL_SIGMA_M = 1e4  # a GCP or check point sigma above this (metres) is a typo or a tie point


@dataclass(frozen=True)
class BlockObservations:
    """Image measurements: one row per (point, image).

    Attributes
    ----------
    point, image : (K,) int
        Indices into the block's points and models.
    col, row : (K,) float
        Pixels, (0, 0) = centre of the top-left pixel.
    sigma_px : (K,) float
    """

    point: np.ndarray
    image: np.ndarray
    col: np.ndarray
    row: np.ndarray
    sigma_px: np.ndarray

    def __post_init__(self):
        k = np.asarray(self.point).shape
        for name, dt in (("point", int), ("image", int), ("col", float), ("row", float), ("sigma_px", float)):
            a = np.broadcast_to(np.asarray(getattr(self, name), dt), k).copy()
            object.__setattr__(self, name, a)
        if not (np.all(np.isfinite(self.col)) and np.all(np.isfinite(self.row))):
            raise ValueError("`col` and `row` must be finite")
        if not np.all(self.sigma_px > 0):
            raise ValueError("`sigma_px` must be > 0")
        if k[0] > 1:
            order = np.lexsort((self.image, self.point))
            dup = np.flatnonzero((np.diff(self.point[order]) == 0) & (np.diff(self.image[order]) == 0))
            if dup.size:
                a, b = sorted(order[dup[0]:dup[0] + 2])
                raise ValueError(f"point {self.point[a]} is measured twice in image {self.image[a]} "
                                 f"(observations {a} and {b})")

    def subset(self, mask) -> "BlockObservations":
        m = np.asarray(mask, bool)
        return BlockObservations(self.point[m], self.image[m], self.col[m], self.row[m], self.sigma_px[m])


@dataclass(frozen=True)
class CheckPointStats:
    """Check points: errors of the refined intersection against their known coordinates.

    Attributes
    ----------
    ids : tuple of str
    errors_enu_m : (n, 3) ndarray
        Estimated - known, east/north/up at each point, metres.
    cov_enu_m2 : (n, 3, 3) ndarray
        Predicted covariance (image noise and correction uncertainty), m^2.
    rmse_enu_m : (3,) ndarray
    ce90_m, le90_m : float
        Empirical (percentiles of the errors).
    ce90_pred_m, le90_pred_m : float
        Predicted: the mean over check points of each point's CE90 / LE90.
    nees : (n,) ndarray
        e' C^-1 e; chi-square(3) when the covariance is right.
    joint_cov_enu_m2 : (3n, 3n) ndarray or None
        The joint covariance of the points' errors (each point's own axes, in ``ids``
        order): the points share the estimated parameters, so their errors correlate.
        None where the producer does not compute it. `tests` uses it.
    """

    ids: tuple
    errors_enu_m: np.ndarray
    cov_enu_m2: np.ndarray
    rmse_enu_m: np.ndarray
    ce90_m: float
    le90_m: float
    ce90_pred_m: float
    le90_pred_m: float
    nees: np.ndarray
    joint_cov_enu_m2: np.ndarray | None = None

    def tests(self):
        """Mean-NEES and joint-NEES tests with the points' correlations (`estimation.nees.nees_tests`)."""
        from .nees import nees_tests

        return nees_tests(self.errors_enu_m, self.cov_enu_m2, self.joint_cov_enu_m2)


@dataclass(frozen=True)
class GCPTest:
    """The outlier test of one GCP against the corrections estimated from the others.

    Attributes
    ----------
    id : str
    statistic : float
        T = d' S^-1 d of its measurements predicted at its surveyed coordinates
        (`_LinearizedBlock.deleted_test`), whitened with the final weights; chi2(dof)
        when it fits and the weights are right.
    dof : int
        Its measurement rows (2 per image).
    p_value : float
        Of the externally studentised test: (T / dof) / s2 ~ F(dof, r - dof), s2 the
        variance factor of the rest of the block (sum of squares minus T over the rest of
        the redundancy r), so neither a wrong sigma scale nor the blunder itself (through
        the estimated variance components) hides it. NaN: not testable.
    residuals_px : (n, 2) ndarray
        Projected - measured (col, row) in each image it is measured in, pixels, with the
        final corrections (for a rejected GCP: the corrections without it).
    images : (n,) ndarray of int
    rejected : bool
        Left out of the adjustment as a blunder.
    """

    id: str
    statistic: float
    dof: int
    p_value: float
    residuals_px: np.ndarray
    images: np.ndarray
    rejected: bool = False

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {"id": self.id, "statistic": self.statistic, "dof": self.dof, "p_value": self.p_value,
                "rejected": self.rejected, "images": self.images.tolist(),
                "residuals_px": np.round(self.residuals_px, 6).tolist()}


@dataclass(frozen=True)
class CompensationResult:
    """Outcome of `refine_compensation`.

    Attributes
    ----------
    form : str
    params_px : (M, k) ndarray
        Estimated corrections per image (pixels), in `factors.compensation` order.
    sigma_px : (M, k) ndarray
        Their standard deviations after adjustment (from `cov_params`; see
        `covariance_basis`).
    cov_params : (M k, M k) ndarray
        Joint covariance of all corrections (image-major).
    models : list of RPCModel or None
        The refined models written as plain RPCs: an exact fold where
        possible (`fold_compensation`), else a cubic re-fitted to the
        compensated model over a 3-D grid (``refit=True``; its check-grid
        error in `refit_rms_px`), else None.
    gcp_residuals_before_px, gcp_residuals_after_px : (n_obs, 2) ndarray
        Residuals (projected - measured) of the GCP observations at the
        surveyed coordinates, vendor and refined models.
    gcp_rms_px_before, gcp_rms_px_after : float
    loo_rms_px : float or None
        Leave-one-out: each GCP left out of the adjustment in turn and its
        residuals with the refined models (NaN when only one GCP).
    check : CheckPointStats or None
    tie_points_lon_lat_h : (n_tie, 3) ndarray
    variance_factor : float
        A-posteriori variance factor of the adjustment with the assumed sigmas (1 when
        they are right; per group in `variance_components`).
    iterations : int
    frame : LocalFrame
    param_names : tuple of str
    refit_rms_px : (M,) ndarray
        Check-grid RMS (pixels) of the re-fitted RPC against the compensated
        model; 0 for an exact fold, NaN where no model was written.
    dof : int
        Degrees of freedom of `variance_factor` (observations and prior rows
        minus unknowns).
    variance_components : tuple of VarianceComponent
        Per observation group (rows > 0), the estimated variance factor, its sd and
        whether the group was reweighted.
    cov_params_a_priori : (M k, M k) ndarray
        The corrections' covariance with the assumed sigmas (equal to `cov_params` when
        no group was reweighted).
    covariance_basis : str
        Which sigmas `cov_params`, `sigma_px`, the check points and the leave-one-out
        numbers use: "a-priori: ..." or "a-posteriori: ..." naming the estimated groups.
    prior_sigma_px : (M, k) ndarray or None
        The a-priori sigmas of the corrections used (after reweighting), pixels.
    prior_conflicts : tuple of PriorConflict
        Per image, its corrections against their prior (empty without priors).
    warnings : tuple of str
        One line each: weak datum, contradicted sigmas, prior-data conflict, rejected GCPs.
    gcp_tests : tuple of GCPTest
        Every GCP's outlier test against the others (the rejected ones included, flagged).
    """

    form: str
    params_px: np.ndarray
    sigma_px: np.ndarray
    cov_params: np.ndarray
    models: list
    gcp_residuals_before_px: np.ndarray
    gcp_residuals_after_px: np.ndarray
    gcp_rms_px_before: float
    gcp_rms_px_after: float
    loo_rms_px: float | None
    check: CheckPointStats | None
    tie_points_lon_lat_h: np.ndarray
    variance_factor: float
    iterations: int
    frame: LocalFrame
    param_names: tuple = field(default=())
    refit_rms_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dof: int = 0
    variance_components: tuple = ()
    cov_params_a_priori: np.ndarray | None = None
    covariance_basis: str = "a-priori"
    prior_sigma_px: np.ndarray | None = None
    prior_conflicts: tuple = ()
    warnings: tuple = ()
    gcp_tests: tuple = ()


def _rms(res):
    return float(np.sqrt(np.mean(np.sum(res**2, axis=-1)))) if len(res) else float("nan")


def _frame_for(models):
    m = models[0]
    return LocalFrame(m.long_off, m.lat_off, m.height_off)


def _initial_tie_points(models, points, obs, idx):
    """Intersection with the vendor models for points ``idx`` (tie and check points)."""
    from .intersection import intersect

    M = len(models)
    col = np.full((idx.size, M), np.nan)
    row = np.full((idx.size, M), np.nan)
    sig = np.ones((idx.size, M))
    where = {p: k for k, p in enumerate(idx)}
    for p, m, c, r, s in zip(obs.point, obs.image, obs.col, obs.row, obs.sigma_px):
        if p in where:
            col[where[p], m], row[where[p], m], sig[where[p], m] = c, r, s
    res = intersect(models, col, row, sigma_px=sig, allow_failures=True, min_angle_deg=0.0, domain_margin=None)
    return res


def _solve_block(models, points, obs, form, sigmas, frame, use_points, group_stats=False, start=None):
    """One block adjustment; returns (params (M, k), cov (Mk, Mk), tie estimates, vf, iterations)
    and, with ``group_stats``, per group (image m's measurements, GCP coordinates, priors) the
    whitened squared residuals, redundancy and rows (`estimation.graph_redundancy`), and the
    solution's gtsam.Values, which ``start`` takes back as the first estimate of the same block
    with other weights."""
    from factors import gcp_prior_factor
    from factors.sensor_factors import sensor_factor, sensor_prior_factor
    from factors.sensors import RPCSensor

    M = len(models)
    k = compensation_indices(form).size
    sensors = [RPCSensor(m, frame, form) for m in models]  # the sensor interface, compensation from 0
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    ckeys = [gtsam.symbol("a", m) for m in range(M)]
    fgroup = []  # group of each factor: image m's measurements = m, GCP coordinates = M, priors = M + 1
    fpoint = []  # the block point of each factor (-1: a correction prior)
    for m in range(M):
        values.insert(ckeys[m], np.zeros(k))
        if sigmas is not None:
            graph.add(sensor_prior_factor(ckeys[m], np.zeros(k), sigmas[m]))
            fgroup.append(M + 1)
            fpoint.append(-1)
    role = points.role
    use = np.asarray(use_points, bool)
    gcp = np.flatnonzero(use & (role == "gcp"))
    tie = np.flatnonzero(use & (role == "tie"))
    pkey = {}
    fixed = {}
    for i in gcp:
        p = frame.geodetic2enu(points.lon_deg[i], points.lat_deg[i], points.h_m[i])
        C = points.cov_enu_m2[i]
        if np.all(C == 0):
            fixed[i] = p
        else:
            pkey[i] = gtsam.symbol("g", int(i))
            values.insert(pkey[i], p)
            graph.add(gcp_prior_factor(pkey[i], frame, lon_deg=points.lon_deg[i], lat_deg=points.lat_deg[i],
                                       h_m=points.h_m[i], cov_enu_m2=C))
            fgroup.append(M)
            fpoint.append(int(i))
    tie_est = np.zeros((0, 3))
    if tie.size and start is not None:
        for i in tie:
            pkey[i] = gtsam.symbol("t", int(i))
    elif tie.size:
        ti = _initial_tie_points(models, points, obs, tie)
        bad = ~ti.ok
        if bad.any():
            raise ValueError(f"tie points {[points.ids[i] for i in tie[bad]]} cannot be intersected with the vendor "
                             f"models (need >= 2 images; status {ti.status[bad].tolist()})")
        P0 = frame.geodetic2enu(ti.lon_deg, ti.lat_deg, ti.h_m)
        for j, i in enumerate(tie):
            pkey[i] = gtsam.symbol("t", int(i))
            values.insert(pkey[i], P0[j])
    n_obs = 0
    for p, m, c, r, s in zip(obs.point, obs.image, obs.col, obs.row, obs.sigma_px):
        if p in pkey:
            graph.add(sensor_factor(sensors[m], ckeys[m], [c, r], s, point_key=pkey[p]))
        elif p in fixed:
            graph.add(sensor_factor(sensors[m], ckeys[m], [c, r], s, point_m=fixed[p]))
        else:
            continue
        n_obs += 1
        fgroup.append(m)
        fpoint.append(int(p))
    names = [f"image{m}.{COMPENSATION_NAMES[j]}" for m in range(M) for j in compensation_indices(form)]
    if start is not None:
        values = start
    try:
        sol = gauss_newton(graph, values)
        marg = gtsam.Marginals(graph, sol.values)
        cov = marg.jointMarginalCovariance(gtsam.KeyVector(ckeys)).fullMatrix()
    except RuntimeError as exc:  # indeterminant system
        A = marginal_information(graph, values, ckeys, M * k)
        dirs = undetermined_directions(A, names, rel_tol=1e-10) or undetermined_directions(A, names, rel_tol=1.0)[:1]
        raise RankDeficiencyError(
            "the block does not determine the corrections: "
            + "; ".join(f"[{d.description}]" for d in dirs)
            + f". Add GCPs (form {form!r} needs {MIN_GCPS[form]} per image without priors) or give a-priori sigmas.",
            dirs,
        ) from exc
    params = np.array([sol.values.atVector(ck) for ck in ckeys])
    if tie.size:
        tie_est = np.column_stack(frame.enu2geodetic(np.array([sol.values.atPoint3(pkey[i]) for i in tie])))
    n_par = M * k + 3 * tie.size + 3 * len([i for i in gcp if i in pkey])
    n_meas = 2 * n_obs + (M * k if sigmas is not None else 0) + 3 * len([i for i in gcp if i in pkey])
    dof = n_meas - n_par
    vf = 2.0 * sol.error / dof if dof > 0 else float("nan")
    out = (params, cov, tie, tie_est, (vf, dof), sol.iterations)
    if not group_stats:
        return out
    h, rows, wss = factor_leverages(graph, sol.values, ckeys)
    g = np.asarray(fgroup, int)
    G = M + 2
    linear = _LinearizedBlock(graph, sol.values, ckeys, np.asarray(fpoint, int), cov)
    return out + ((np.bincount(g, wss, G), group_redundancy(h, rows, g, G), np.bincount(g, rows, G)), sol.values,
                  linear)


@dataclass(frozen=True)
class _LinearizedBlock:
    """A solved compensation block kept for closed-form deletions: its graph and solution, the
    correction keys, the block point of each factor (-1 for a correction prior) and the
    corrections' covariance (the inverse of their information with every point eliminated)."""

    graph: object
    values: object
    ckeys: list
    factor_point: np.ndarray
    cov: np.ndarray

    @cached_property
    def information(self) -> np.ndarray:
        """The corrections' information (inverse of ``cov``), once for all deletions."""
        return np.linalg.inv(self.cov)

    def _deletion(self, i: int):
        """Point ``i``'s factors linearised at the solution, and the corrections' step and
        covariance had they been left out: (delta (M k,), C_rest (M k, M k), obs rows'
        Jacobians wrt the corrections A (r, M k) and the point B (r, 3) or None, their whitened
        residuals e (r,), the point's whitened prior Jacobian Lp (3, 3) and residual ep (3,)
        or None); None where the rest does not determine the corrections."""
        M = len(self.ckeys)
        k = self.cov.shape[0] // M
        n_a = M * k
        col = {key: m * k for m, key in enumerate(self.ckeys)}
        A_rows, B_rows, e_rows, Lp, ep = [], [], [], None, None
        for f in np.flatnonzero(self.factor_point == i):
            jf = self.graph.at(int(f)).linearize(self.values)
            J, b = jf.jacobian()
            keys = list(jf.keys())
            if not any(key in col for key in keys):  # the point's coordinate prior
                Lp, ep = J, -b
                continue
            Ar = np.zeros((J.shape[0], n_a))
            Br = None
            c0 = 0
            for key in keys:
                if key in col:
                    Ar[:, col[key]:col[key] + k] = J[:, c0:c0 + k]
                    c0 += k
                else:
                    Br = J[:, c0:c0 + 3]
                    c0 += 3
            A_rows.append(Ar)
            B_rows.append(Br)
            e_rows.append(-b)  # gtsam: error = |J dx - b|^2, b = -(whitened residual)
        A, e = np.vstack(A_rows), np.concatenate(e_rows)
        B = None if B_rows[0] is None else np.vstack(B_rows)
        # the point's contribution to the corrections' information and gradient, its own coordinates
        # eliminated (they appear in no other factor)
        Naa, ga = A.T @ A, A.T @ e
        if B is not None:
            Hxx, Hax, gx = B.T @ B + Lp.T @ Lp, A.T @ B, B.T @ e + Lp.T @ ep
            Naa = Naa - Hax @ np.linalg.solve(Hxx, Hax.T)
            ga = ga - Hax @ np.linalg.solve(Hxx, gx)
        N_rest = self.information - Naa
        N_rest = 0.5 * (N_rest + N_rest.T)
        ev = np.linalg.eigvalsh(N_rest)
        if not ev[0] > 1e-10 * ev[-1]:
            return None
        C_rest = np.linalg.inv(N_rest)
        return C_rest @ ga, C_rest, A, B, e, Lp, ep

    def without_point(self, i: int):
        """The corrections (M, k) had point ``i`` (its measurements and coordinate prior) been left
        out: one Gauss-Newton step from the solution with its contribution removed from the
        corrections' information and gradient (points eliminated, exact for a linear model).
        None where the rest does not determine the corrections."""
        d = self._deletion(i)
        if d is None:
            return None
        a = np.array([self.values.atVector(key) for key in self.ckeys])
        return a + d[0].reshape(a.shape)

    def deleted_test(self, i: int):
        """The outlier test of point ``i`` (a GCP) against the corrections of the others:
        its measurements predicted at its surveyed coordinates with the corrections estimated
        without it, T = d' S^-1 d with S = I + A C_rest A' + B Lambda^-1 B' (whitened: the
        measurement noise, the other GCPs' corrections, its own survey error). T ~ chi2(dof),
        dof = its measurement rows, when it fits (independent of its own noise: a blunder
        cannot hide in the fit). Returns (T, dof) or None (undetermined without it)."""
        d = self._deletion(i)
        if d is None:
            return None
        delta, C_rest, A, B, e, Lp, ep = d
        r = e + A @ delta  # at the corrections without it ...
        S = np.eye(e.size) + A @ C_rest @ A.T
        if B is not None:  # ... and at its surveyed coordinates, with their covariance
            r = r - B @ np.linalg.solve(Lp, ep)
            S = S + B @ np.linalg.solve(Lp.T @ Lp, B.T)
        return float(r @ np.linalg.solve(S, r)), int(e.size)


def _gcp_residuals(models, points, obs, params, form):
    sel = points.role[obs.point] == "gcp"
    res = np.zeros((int(sel.sum()), 2))
    o = obs.subset(sel)
    for m, model in enumerate(models):
        s = o.image == m
        if not s.any():
            continue
        i = o.point[s]
        c, r = compensated_project(model, params[m], form, points.lon_deg[i], points.lat_deg[i], points.h_m[i])
        res[s] = np.stack([c - o.col[s], r - o.row[s]], -1)
    return res, o


def _check_points(models, points, obs, params, cov_params, form, max_iter=20, tol_m=1e-8):
    """Check points for the compensation method (see `_evaluate_check_points`)."""
    k = params.shape[1]

    def lin(m, lon, lat, h):
        c, r, Jg, Bp = compensated_project_jacobian(models[m], params[m], form, lon, lat, h)
        return c, r, Jg, Bp

    return _evaluate_check_points(models, points, obs, lin, [k] * len(models), cov_params, max_iter, tol_m)


def _evaluate_check_points(models, points, obs, lin, n_params, cov_params, max_iter=20, tol_m=1e-8):
    """Intersect the check points with refined models and predict their covariance.

    ``lin(m, lon, lat, h) -> (col, row, J_ground (k, 2, 3), B (k, 2, n_params[m]))``
    linearises image m's refined model at ground points; B is the derivative
    with respect to that image's refinement parameters, whose joint
    covariance is ``cov_params`` (image-major). The covariance of each check
    point is N^-1 + G Sigma G' with G = -N^-1 J' W B: image noise plus the
    propagated parameter uncertainty.
    """
    idx = np.flatnonzero(points.role == "check")
    if idx.size == 0:
        return None
    init = _initial_tie_points(models, points, obs, idx)
    ok = init.ok
    idx = idx[ok]
    lon, lat, h = init.lon_deg[ok].copy(), init.lat_deg[ok].copy(), init.h_m[ok].copy()
    n = idx.size
    if n == 0:  # none is seen in two images: none can be intersected (the caller says so)
        return None
    pos = {p: j for j, p in enumerate(idx)}
    o = obs.subset(np.array([p in pos for p in obs.point]))
    j_of = np.array([pos[p] for p in o.point], int)
    offs = np.concatenate([[0], np.cumsum(n_params)])

    def normal(lon, lat, h, want_b=False):
        A = np.zeros((n, 3, 3))
        b = np.zeros((n, 3))
        JWB = np.zeros((n, 3, offs[-1])) if want_b else None
        m_lon, m_lat = metres_per_degree(lat, h)
        for m in range(len(models)):
            s = o.image == m
            if not s.any():
                continue
            j = j_of[s]
            c, r, Jg, Bp = lin(m, lon[j], lat[j], h[j])
            Jm = Jg / np.stack([m_lon[j], m_lat[j], np.ones(j.size)], -1)[:, None, :]
            e = np.stack([c - o.col[s], r - o.row[s]], -1)
            w = 1.0 / o.sigma_px[s] ** 2
            JtW = w[:, None, None] * np.swapaxes(Jm, -1, -2)
            np.add.at(A, j, JtW @ Jm)
            np.add.at(b, j, np.einsum("kij,kj->ki", JtW, e))
            if want_b:
                contrib = np.zeros((j.size, 3, offs[-1]))
                contrib[:, :, offs[m]:offs[m + 1]] = JtW @ Bp
                np.add.at(JWB, j, contrib)
        return A, b, JWB, m_lon, m_lat

    for _ in range(max_iter):
        A, b, _, m_lon, m_lat = normal(lon, lat, h)
        dx = -np.linalg.solve(A, b[..., None])[..., 0]
        lon += dx[:, 0] / m_lon
        lat += dx[:, 1] / m_lat
        h += dx[:, 2]
        if np.abs(dx).max() <= tol_m:
            break
    N, _, JWB, _, _ = normal(lon, lat, h, want_b=True)
    Ninv = np.linalg.inv(N)
    G = -Ninv @ JWB
    cov = Ninv + G @ cov_params @ np.swapaxes(G, -1, -2)
    Gs = G.reshape(-1, G.shape[-1])  # (3n, k): the points' errors share the parameters' errors
    joint = Gs @ cov_params @ Gs.T
    for i in range(len(idx)):
        joint[3 * i:3 * i + 3, 3 * i:3 * i + 3] += Ninv[i]
    m_lon, m_lat = metres_per_degree(points.lat_deg[idx], points.h_m[idx])
    err = np.stack([(lon - points.lon_deg[idx]) * m_lon, (lat - points.lat_deg[idx]) * m_lat, h - points.h_m[idx]], -1)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    return CheckPointStats(
        ids=tuple(points.ids[i] for i in idx), errors_enu_m=err, cov_enu_m2=cov, rmse_enu_m=rmse(err, axis=0),
        ce90_m=ce90_empirical(err[:, 0], err[:, 1]), le90_m=le90_empirical(err[:, 2]),
        ce90_pred_m=float(np.mean(ce90_predicted(cov[:, :2, :2]))),
        le90_pred_m=float(np.mean(le90_predicted(cov[:, 2, 2]))), nees=nees, joint_cov_enu_m2=joint,
    )


def _uncompensate(model, params, form, col, row):
    """The RPC pixels (col, row) whose compensated image is the given (col', row'): the
    affine correction is linear in the RPC's normalised coordinates, so this is a 2x2 solve."""
    a0, a1, a2, b0, b1, b2 = full_compensation_vector(params, form)
    S, Lsc = model.samp_scale, model.line_scale
    # col' = col + a0 + a1 (col - so)/S + a2 (row - lo)/L  (and likewise row')
    A = np.array([[1 + a1 / S, a2 / Lsc], [b1 / S, 1 + b2 / Lsc]])
    rhs = np.stack([np.asarray(col, float) - a0 + a1 * model.samp_off / S + a2 * model.line_off / Lsc,
                    np.asarray(row, float) - b0 + b1 * model.samp_off / S + b2 * model.line_off / Lsc], -1)
    x = rhs @ np.linalg.inv(A).T
    return x[..., 0], x[..., 1]


def refit_compensated(model: RPCModel, params, form: str, *, n_layers: int = 7, grid: int = 15):
    """A plain cubic RPC re-fitted to a compensated model over a 3-D grid (Tao and Hu).

    Returns (RPCModel, check-grid RMS in pixels). The grid spans the model's
    image box and height range; ``n_layers`` elevation layers of ``grid`` x
    ``grid`` points.
    """
    from .fitting import as_ground_to_image, fit_rpc

    def project(lon, lat, h):
        return compensated_project(model, params, form, lon, lat, h)

    def localize(col, row, h):
        c, r = _uncompensate(model, params, form, col, row)
        return model.localize(c, r, h)

    box = (model.samp_off - abs(model.samp_scale), model.samp_off + abs(model.samp_scale),
           model.line_off - abs(model.line_scale), model.line_off + abs(model.line_scale))
    hr = (model.height_off - abs(model.height_scale), model.height_off + abs(model.height_scale))

    sensor = as_ground_to_image(project, localize=localize, image_box=box, h_range_m=hr)
    fit = fit_rpc(sensor, n_layers=n_layers, grid=grid, order=3)
    return dataclasses.replace(fit.model, err_bias=model.err_bias, err_rand=model.err_rand), float(fit.rms_check_px)


def _compensation_solve(models, points, obs, form, sig, frame, variance_components):
    """The block adjusted with variance components (`estimation.variance_components.estimate`):
    returns (final state, first state, components, scaled, use) with ``scaled(scales)`` the
    inputs with each group's assumed covariance times its scale and ``use`` the points taken
    into the adjustment."""
    M = len(models)
    use = (points.role != "check") & np.isin(np.arange(len(points.ids)), obs.point)  # unobserved points add nothing
    # the images' measurements pooled: images that share their tie points separate their sigmas
    # poorly (per-image factors on tri-stereo blocks scattered 4 sd beyond their reported sd)
    groups = ["image measurements", "GCP coordinates", "correction priors"]

    def scaled(scales):  # the inputs with group g's assumed covariance times scales[g]
        o = dataclasses.replace(obs, sigma_px=obs.sigma_px * np.sqrt(scales[0]))
        pt = dataclasses.replace(points, cov_enu_m2=points.cov_enu_m2 * scales[1])
        return o, pt, (None if sig is None else sig * np.sqrt(scales[2]))

    def solve(scales, previous=None):  # warm-started from the previous weights' solution
        o, pt, s = scaled(scales)
        out = _solve_block(models, pt, o, form, s, frame, use, group_stats=True,
                           start=None if previous is None else previous[0][7])
        return (out, *(np.array([a[:M].sum(), a[M], a[M + 1]]) for a in out[6]))

    state, first, comps = _vce.estimate(solve, groups, mode=variance_components, report_only=[2])
    return state, first, comps, scaled, use


def refine_compensation(
    models: Sequence[RPCModel],
    points: BlockPoints,
    obs: BlockObservations,
    *,
    form: str = "shift",
    prior_sigmas_px="default",
    bias_sigma_m: float | None = None,
    leave_one_out: bool = True,
    refit: bool = True,
    variance_components: str = "test",
    snooping_alpha: float | None = 0.001,
) -> CompensationResult:
    """Image-space bias compensation of a block of RPC images, with GCPs, tie and check points.

    Parameters
    ----------
    models : sequence of M RPCModel
    points : BlockPoints
    obs : BlockObservations
    form : {"shift", "shift-drift", "affine"}
    prior_sigmas_px : "default", None, or (M, k) / (k,) array_like
        A-priori sigmas of the corrections (pixels). "default" uses
        `default_compensation_sigmas_px` (ERR_BIAS or `DEFAULT_BIAS_SIGMA_M`);
        None means no priors (then every image needs `MIN_GCPS[form]` GCPs).
    bias_sigma_m : float, optional
        Overrides ERR_BIAS for the default priors, metres.
    leave_one_out : bool or {"closed-form", "resolve"}
        Also compute the leave-one-out GCP residuals (pixels): each GCP predicted from the
        corrections of the others. True or "closed-form": from the solved block, each GCP's
        contribution removed from the corrections' information and gradient (one small solve
        per GCP, exact for a linear model; the tie points' linearisation is kept). "resolve":
        one full adjustment per GCP (the cross-check; seconds per GCP on large blocks).
    refit : bool
        Where the correction cannot be folded into the RPC exactly, re-fit a
        cubic to the compensated model (`refit_compensated`).
    variance_components : {"test", "always", "off"}
        Variance component estimation over the groups "image measurements" (all images
        pooled), "GCP coordinates" and "correction priors" (`estimation.variance_components`): every
        group's factor is estimated and reported; with "test" the weights of a group are
        re-estimated (Helmert iteration) where the data contradict its assumed sigma,
        with "always" wherever it has the degrees of freedom, with "off" never. The
        priors are never reweighted: each image's corrections are tested against them
        (`prior_conflicts`, a warning where they conflict). The leave-one-out and
        check-point numbers use the final weights.
    snooping_alpha : float or None
        GCP screening: each GCP is tested against the corrections of the others
        (`GCPTest`: its measurements predicted at its surveyed coordinates, an F test
        against the variance factor of the rest);
        while the worst has p < ``snooping_alpha`` and is 1000 times less likely than the
        next, it is left out and the block re-adjusted (at most half the GCPs; with two
        GCPs, or two equally bad, it is flagged, not located). None: no screening (the
        tests are still reported).

    Returns
    -------
    CompensationResult

    Raises
    ------
    ValueError
        Too few GCPs for the form without priors (naming the minimum), bad input.
    RankDeficiencyError
        The block leaves a combination of corrections undetermined.
    """
    models = list(models)
    M = len(models)
    idx = compensation_indices(form)
    k = idx.size
    if np.any((obs.image < 0) | (obs.image >= M)) or np.any((obs.point < 0) | (obs.point >= len(points.ids))):
        raise ValueError("observation indices out of range of the points or models")
    if isinstance(prior_sigmas_px, str):
        if prior_sigmas_px != "default":
            raise ValueError(f"`prior_sigmas_px` must be 'default', None or an array, got {prior_sigmas_px!r}")
        sig = np.array([default_compensation_sigmas_px(m, form, bias_sigma_m) for m in models])
    elif prior_sigmas_px is None:
        sig = None
        gcp_obs = points.role[obs.point] == "gcp"
        for m in range(M):
            n = len(set(obs.point[gcp_obs & (obs.image == m)].tolist()))
            if n < MIN_GCPS[form]:
                raise ValueError(f"image {m} has {n} GCP(s); form {form!r} without a-priori sigmas needs at least "
                                 f"{MIN_GCPS[form]} per image")
    else:
        sig = np.broadcast_to(np.asarray(prior_sigmas_px, float), (M, k)).copy()
    if variance_components not in _vce.MODES:
        raise ValueError(f"`variance_components` must be one of {', '.join(_vce.MODES)}, got {variance_components!r}")
    if snooping_alpha is not None and not 0.0 < snooping_alpha < 1.0:
        raise ValueError(f"`snooping_alpha` must be in (0, 1) or None, got {snooping_alpha!r}")
    frame = _frame_for(models)
    all_gcps = np.flatnonzero(points.role == "gcp")
    points_all, obs_all = points, obs
    rejected, tests, screening = [], {}, []
    while True:
        # rejected GCPs leave the block: unobserved points without a role in it
        role = points_all.role.copy()
        role[rejected] = "tie"
        points = dataclasses.replace(points_all, role=role)
        obs = obs_all.subset(~np.isin(obs_all.point, rejected))
        state, first, comps, scaled, use = _compensation_solve(models, points, obs, form, sig, frame,
                                                               variance_components)
        linear = state[0][8]
        vf_f, dof_f = state[0][4]
        sse = vf_f * dof_f  # whitened sum of squares with the final weights
        active = [int(g) for g in all_gcps if g not in rejected]
        for g in active:
            t = linear.deleted_test(g)
            if t is None or dof_f - t[1] < 1:
                tests[g] = (np.nan if t is None else t[0], 0 if t is None else t[1], np.nan)
                continue
            # externally studentised: the scale from the rest of the block (sum of squares without the
            # GCP = total - its statistic), so a blunder inflates neither its own test nor the
            # estimated sigma it is judged by (variance components estimated with it in)
            s2 = max(sse - t[0], 0.0) / (dof_f - t[1])
            tests[g] = (t[0], t[1], float(_f_dist.sf(t[0] / t[1] / max(s2, 1e-300), t[1], dof_f - t[1])))
        if snooping_alpha is None:
            break
        cand = sorted((tests[g][2], g) for g in active if np.isfinite(tests[g][2]))
        if not cand or cand[0][0] >= snooping_alpha:
            break
        p0, worst = cand[0]
        ids = [points_all.ids[g] for _, g in cand if _ < snooping_alpha]
        if len(active) <= 2 or (len(cand) > 1 and np.log(max(cand[1][0], 1e-300)) - np.log(max(p0, 1e-300))
                                < np.log(1000.0)):
            screening.append(f"GCP blunder detected but not located: {', '.join(map(repr, ids[:5]))} fail their "
                             f"test against the others (p = {p0:.2g}) and cannot be told apart; check their "
                             "coordinates and measurements")
            break
        if len(rejected) + 1 > len(all_gcps) // 2:
            screening.append(f"more than half the GCPs fail their test against the others ({', '.join(map(repr, ids[:5]))}"
                             "): a wrong model, image order, coordinate system or datum rather than blunders")
            break
        rejected.append(worst)
        screening.append(f"GCP {points_all.ids[worst]!r} rejected as a blunder: its measurements are "
                         f"{tests[worst][0]:.1f} against the corrections of the others (chi2({tests[worst][1]}), "
                         f"p = {p0:.2g} < {snooping_alpha:g}); left out of the adjustment")
    params, cov, tie, tie_est, _, iters, _, _, linear = state[0]
    cov_apriori = first[0][1]
    vf, dof = first[0][4]
    scales = np.array([c.factor if c.applied else 1.0 for c in comps])
    obs_w, points_w, sig_w = scaled(scales)  # the weights the final numbers use
    comps = tuple(c for c in comps if c.n_rows > 0)
    applied = [c.group for c in comps if c.applied]
    contradicted = [c.group for c in comps if not c.applied and np.isfinite(c.p_value) and c.p_value < _vce.ALPHA]
    basis = ("a-posteriori: the sigmas of " + ", ".join(applied) + " were estimated (variance components)"
             if applied else "a-priori: the assumed sigmas")
    basis += ("; the data contradict the assumed sigmas of " + ", ".join(contradicted) + " (not reweighted)"
              if contradicted else "" if applied else " (the data did not contradict them)")
    conflicts = ()
    if sig is not None:
        conflicts = tuple(prior_conflict(f"image {m} corrections", params[m], np.zeros(k), np.diag(sig_w[m] ** 2),
                                         cov[m * k:(m + 1) * k, m * k:(m + 1) * k]) for m in range(M))
    warnings = _compensation_warnings(points, obs, use, comps, conflicts, M) + tuple(screening)
    gcp_tests = _gcp_tests(models, points_all, obs_all, params, form, all_gcps, tests, rejected)
    zero = np.zeros((M, k))
    before, _ = _gcp_residuals(models, points, obs, zero, form)
    after, _ = _gcp_residuals(models, points, obs, params, form)
    loo = None
    if leave_one_out not in (True, False, "closed-form", "resolve"):
        raise ValueError(f"`leave_one_out` must be True, False, 'closed-form' or 'resolve', got {leave_one_out!r}")
    if leave_one_out:
        gcps = np.flatnonzero(points.role == "gcp")
        if gcps.size >= 2 or (gcps.size >= 1 and sig is not None):
            res = []
            for g in gcps:
                if leave_one_out == "resolve":
                    use_g = use.copy()
                    use_g[g] = False
                    keep = obs.point != g
                    try:
                        p_g, *_ = _solve_block(models, points_w, obs_w.subset(keep), form, sig_w, frame, use_g)
                    except (RankDeficiencyError, ValueError):
                        continue
                else:
                    p_g = linear.without_point(int(g))
                    if p_g is None:
                        continue
                one = obs.subset(obs.point == g)
                for m, c, r in zip(one.image, one.col, one.row):
                    cc, rr = compensated_project(models[m], p_g[m], form, points.lon_deg[g], points.lat_deg[g],
                                                 points.h_m[g])
                    res.append([cc - c, rr - r])
            loo = _rms(np.array(res)) if res else float("nan")
    check = _check_points(models, points, obs_w, params, cov, form)
    folded, refit_rms = [], []
    for i, m in enumerate(models):
        f = fold_compensation(m, params[i], form)
        err = 0.0
        if f is None and refit:
            f, err = refit_compensated(m, params[i], form)
        folded.append(f)
        refit_rms.append(err if f is not None else float("nan"))
    return CompensationResult(
        form=form, params_px=params, sigma_px=np.sqrt(np.diag(cov)).reshape(M, k), cov_params=cov, models=folded,
        gcp_residuals_before_px=before, gcp_residuals_after_px=after, gcp_rms_px_before=_rms(before),
        gcp_rms_px_after=_rms(after), loo_rms_px=loo, check=check, tie_points_lon_lat_h=tie_est,
        variance_factor=vf, iterations=iters, frame=frame, param_names=tuple(COMPENSATION_NAMES[j] for j in idx),
        refit_rms_px=np.array(refit_rms), dof=int(dof), variance_components=comps, cov_params_a_priori=cov_apriori,
        covariance_basis=basis, prior_sigma_px=sig_w, prior_conflicts=conflicts, warnings=warnings,
        gcp_tests=gcp_tests,
    )


def _gcp_tests(models, points, obs, params, form, gcps, tests, rejected) -> tuple:
    """`GCPTest` per GCP: its test (from the round it was last tested in) and its residuals with
    the final corrections."""
    out = []
    for g in gcps:
        sel = obs.point == g
        res = np.zeros((int(sel.sum()), 2))
        for j, (m, c, r) in enumerate(zip(obs.image[sel], obs.col[sel], obs.row[sel])):
            cc, rr = compensated_project(models[m], params[m], form, points.lon_deg[g], points.lat_deg[g],
                                         points.h_m[g])
            res[j] = float(cc) - c, float(rr) - r
        T, dof, p = tests.get(int(g), (np.nan, 0, np.nan))
        out.append(GCPTest(points.ids[g], float(T), int(dof), float(p), res, obs.image[sel].copy(),
                           bool(g in rejected)))
    return tuple(out)


def _compensation_warnings(points, obs, use, comps, conflicts, M) -> tuple:
    """The warnings a user must see with a compensation result (weak datum, sigmas the data
    contradict, priors the data contradict), one line each."""
    out = []
    gcp_obs = (points.role[obs.point] == "gcp") & use[obs.point]
    if not gcp_obs.any():
        out.append("weak datum: no ground control; the corrections, and so the absolute position of every point, "
                   "rest on the a-priori sigmas alone")
    else:
        bare = [m for m in range(M) if not np.any(gcp_obs & (obs.image == m))]
        if bare:
            out.append(f"weak datum: image(s) {bare} measure no GCP; their corrections rest on tie points and the "
                       "a-priori sigmas")
    for c in comps:
        if np.isfinite(c.p_value) and c.p_value < _vce.ALPHA:
            use_ = ("the covariances use the estimated sigmas" if c.applied else
                    "not reweighted (" + c.note.split(";")[0] + "); the covariances use the assumed sigmas")
            out.append(f"{c.group}: variance factor {c.factor:.3g} +- {c.sd:.2g} (sigmas {c.sigma_scale:.3g} x the "
                       f"assumed; p = {c.p_value:.2g}): {use_}")
    for t in conflicts:
        if t.conflict:
            out.append(f"prior-data conflict: {t.group} are {t.statistic:.1f} against their prior (chi2({t.dof}), "
                       f"p = {t.p_value:.2g}); the a-priori sigmas look too small for this data")
    return tuple(out)


# ------------------------------------------------------------ ground polynomial
@dataclass(frozen=True)
class GroundPolynomialResult:
    """Outcome of `refine_ground_polynomial`.

    Attributes
    ----------
    order : int
    coefficients : (3, n_terms) ndarray
        Correction of east, north, up (metres) as polynomials of the
        normalised derived coordinates (see `ground_poly_terms`).
    cov_coefficients : (3 n_terms, 3 n_terms) ndarray
    origin_m, scale_m : (3,) ndarrays
        Normalisation of the derived local coordinates.
    gcp_residuals_m : (n_gcp, 3) ndarray
        Corrected - known at the GCPs, local ENU metres.
    check : CheckPointStats or None
    frame : LocalFrame
    variance_factor : float
    """

    order: int
    coefficients: np.ndarray
    cov_coefficients: np.ndarray
    origin_m: np.ndarray
    scale_m: np.ndarray
    gcp_residuals_m: np.ndarray
    check: CheckPointStats | None
    frame: LocalFrame
    variance_factor: float

    def correct(self, p_m, cov_m2=None):
        """Apply the correction to derived points (n, 3) in the frame; optionally propagate covariances."""
        return _apply_ground_poly(self, np.asarray(p_m, float), cov_m2)


def ground_poly_terms(u, order: int):
    """Monomials of normalised coordinates u (n, 3): order 1: 1, x, y, z; order 2 adds
    x^2, y^2, z^2, xy, xz, yz (10 terms, Di et al. eq. 11). Returns (n, t) and d/du (n, t, 3)."""
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    one, zero = np.ones_like(x), np.zeros_like(x)
    T = [one, x, y, z]
    D = [[zero, zero, zero], [one, zero, zero], [zero, one, zero], [zero, zero, one]]
    if order == 2:
        T += [x * x, y * y, z * z, x * y, x * z, y * z]
        D += [[2 * x, zero, zero], [zero, 2 * y, zero], [zero, zero, 2 * z], [y, x, zero], [z, zero, x], [zero, z, y]]
    elif order != 1:
        raise ValueError(f"`order` must be 1 or 2, got {order}")
    return np.stack(T, -1), np.stack([np.stack(d, -1) for d in D], 1)


def _apply_ground_poly(res, P, cov=None):
    u = (P - res.origin_m) / res.scale_m
    T, dT = ground_poly_terms(u, res.order)
    corr = T @ res.coefficients.T
    out = P + corr
    if cov is None:
        return out
    # d out / d P = I + C dT / scale ; parameter part: block-diagonal T
    J = np.eye(3) + np.einsum("at,ntj->naj", res.coefficients, dT) / res.scale_m
    nt = T.shape[1]
    Tp = np.zeros((P.shape[0], 3, 3 * nt))
    for a in range(3):
        Tp[:, a, a * nt:(a + 1) * nt] = T
    C = J @ np.asarray(cov, float) @ np.swapaxes(J, -1, -2) + Tp @ res.cov_coefficients @ np.swapaxes(Tp, -1, -2)
    return out, C


def refine_ground_polynomial(models, points: BlockPoints, obs: BlockObservations, *, order: int = 1):
    """Polynomial correction of ground coordinates derived with the vendor RPCs (Di et al. method 2).

    All GCPs and check points are intersected with the vendor models; the
    correction (east, north, up each a polynomial of the normalised derived
    coordinates, order 1: 4 terms, order 2: 10) is fitted to the GCPs by
    weighted least squares solved as a GTSAM linear system (one
    JacobianFactor per GCP with the combined covariance of the GCP and its
    intersection), and applied to the check points with full propagation.

    Raises
    ------
    ValueError
        Fewer GCPs than `MIN_GCPS` ("ground-poly1": 4, "ground-poly2": 10).
    """
    from .intersection import intersect

    models = list(models)
    key = f"ground-poly{order}"
    if order not in (1, 2):
        raise ValueError(f"`order` must be 1 or 2, got {order}")
    n_seen = np.bincount(obs.point, minlength=len(points.ids))
    gcps = np.flatnonzero((points.role == "gcp") & (n_seen >= 2))
    if gcps.size < MIN_GCPS[key]:
        raise ValueError(f"{gcps.size} GCP(s) seen in two or more images; an order-{order} ground polynomial "
                         f"needs at least {MIN_GCPS[key]}")
    frame = _frame_for(models)
    M = len(models)
    known = np.flatnonzero(points.role != "tie")
    col = np.full((known.size, M), np.nan)
    row = np.full((known.size, M), np.nan)
    sig = np.ones((known.size, M))
    where = {p: j for j, p in enumerate(known)}
    for p, m, c, r, s in zip(obs.point, obs.image, obs.col, obs.row, obs.sigma_px):
        if p in where:
            col[where[p], m], row[where[p], m], sig[where[p], m] = c, r, s
    it = intersect(models, col, row, sigma_px=sig, allow_failures=True, min_angle_deg=0.0, domain_margin=None)
    ok = it.ok
    P = np.full((known.size, 3), np.nan)
    P[ok] = frame.geodetic2enu(it.lon_deg[ok], it.lat_deg[ok], it.h_m[ok])
    from factors.ground_factors import cov_local_to_frame

    Cd = np.full((known.size, 3, 3), np.nan)
    Cd[ok] = cov_local_to_frame(frame, it.lon_deg[ok], it.lat_deg[ok], it.cov_enu_m2[ok])
    truth = frame.geodetic2enu(points.lon_deg[known], points.lat_deg[known], points.h_m[known])
    Ct = cov_local_to_frame(frame, points.lon_deg[known], points.lat_deg[known], points.cov_enu_m2[known])
    is_gcp = (points.role[known] == "gcp") & ok
    if is_gcp.sum() < MIN_GCPS[key]:
        raise ValueError(f"only {is_gcp.sum()} GCP(s) could be intersected; order {order} needs at least "
                         f"{MIN_GCPS[key]}")
    g = np.flatnonzero(is_gcp)
    origin = P[g].mean(axis=0)
    scale = np.maximum(np.abs(P[g] - origin).max(axis=0), 1.0)
    T, _ = ground_poly_terms((P[g] - origin) / scale, order)
    nt = T.shape[1]
    gfg = gtsam.GaussianFactorGraph()
    ckey = gtsam.symbol("q", 0)
    for j, i in enumerate(g):
        A = np.zeros((3, 3 * nt))
        for a in range(3):
            A[a, a * nt:(a + 1) * nt] = T[j]
        # whiten by the combined covariance (GTSAM's JacobianFactor takes diagonal noise only)
        Wh = np.linalg.inv(np.linalg.cholesky(Cd[i] + Ct[i]))
        gfg.add(gtsam.JacobianFactor(ckey, Wh @ A, Wh @ (truth[i] - P[i]), gtsam.noiseModel.Unit.Create(3)))
    try:
        H, eta = gfg.hessian()
        cov_c = np.linalg.inv(H)
        coef = gfg.optimize().at(ckey)
    except (RuntimeError, np.linalg.LinAlgError) as exc:
        raise RankDeficiencyError(f"the GCPs do not determine the order-{order} ground polynomial "
                                  "(coplanar or collinear GCPs?)", []) from exc
    res = GroundPolynomialResult(order, np.asarray(coef).reshape(3, nt), cov_c, origin, scale, np.zeros((0, 3)),
                                 None, frame, float("nan"))
    corrected = _apply_ground_poly(res, P[g])
    gres = corrected - truth[g]
    chi2 = sum(float(e @ np.linalg.solve(Cd[i] + Ct[i], e)) for e, i in zip(gres, g))
    dof = 3 * g.size - 3 * nt
    chk = np.flatnonzero((points.role[known] == "check") & ok)
    check = None
    if chk.size:
        Pc, Cc = _apply_ground_poly(res, P[chk], Cd[chk])
        lon, lat, h = frame.enu2geodetic(Pc)
        R = enu_rotation(lon, lat) @ frame.rotation.T  # frame axes -> point axes
        d = np.einsum("nij,nj->ni", R, Pc - truth[chk])
        C = R @ Cc @ np.swapaxes(R, -1, -2)
        nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(C), d)
        check = CheckPointStats(
            tuple(points.ids[known[i]] for i in chk), d, C, rmse(d, axis=0), ce90_empirical(d[:, 0], d[:, 1]),
            le90_empirical(d[:, 2]), float(np.mean(ce90_predicted(C[:, :2, :2]))),
            float(np.mean(le90_predicted(C[:, 2, 2]))), nees)
    return GroundPolynomialResult(order, res.coefficients, cov_c, origin, scale, gres, check, frame,
                                  chi2 / dof if dof > 0 else float("nan"))


# ------------------------------------------------------------------- refit
@dataclass(frozen=True)
class RefitResult:
    """Outcome of `refine_refit`.

    Attributes
    ----------
    models : list of RPCModel
        Re-fitted models (vendor coefficients plus the estimated corrections).
    corrections : list of (80,) ndarray
        Coefficient corrections (coefficient-vector order; fixed terms 0).
    cov_corrections : (sum p_m, sum p_m) ndarray
        Joint covariance of the free corrections (image-major).
    gcp_rms_px_before, gcp_rms_px_after : float
    check : CheckPointStats or None
    coefficient_sigma : float
        The prior sigma used (dimensionless, normalised coefficient units).
    """

    models: list
    corrections: list
    cov_corrections: np.ndarray
    gcp_rms_px_before: float
    gcp_rms_px_after: float
    check: CheckPointStats | None
    coefficient_sigma: float


def _batched_refit_factor(model, c0, mask, key, frame, P, meas, sigma):
    """All observations of fixed ground points in one image as one factor on the
    image's coefficient corrections: residual (2 n,) px, Jacobian (2 n, n_free)."""
    from factors import guarded_factor

    lon, lat, h = frame.enu2geodetic(P)
    n = P.shape[0]
    w = np.repeat(1.0 / np.asarray(sigma, float), 2)
    nm = gtsam.noiseModel.Diagonal.Sigmas(1.0 / w)
    target = np.asarray(meas, float).reshape(-1)

    def error(values, want):
        c = c0.copy()
        c[mask] += values.atVector(key)
        mm = model.with_coefficients(c)
        cc, rr = mm.project(lon, lat, h)
        r = np.column_stack([cc, rr]).reshape(-1) - target
        if not want:
            return r, None
        return r, [mm.coefficient_jacobian(lon, lat, h)[..., mask].reshape(2 * n, -1)]

    return guarded_factor(nm, [key], [int(mask.sum())], error, name="refit_batch_factor")


def refine_refit(
    models: Sequence[RPCModel],
    points: BlockPoints,
    obs: BlockObservations,
    *,
    order: int = 3,
    same_denominator: bool = False,
    prior_sigma_px: float | None = None,
    min_gcps: bool = True,
) -> RefitResult:
    """Re-fit each image's RPC coefficients to GCPs (Di, Ma and Li 2003, method 1).

    Unknowns per image: corrections to the free coefficients of the form
    (`factors.free_coefficient_mask`), with the vendor coefficients as initial
    values and a zero-mean prior of sigma ``prior_sigma_px / scale`` on each
    (a coefficient change dc moves the image by about scale * dc pixels at the
    edge of the normalised box): Tikhonov regularisation towards the vendor
    model. GCPs are fixed (exact) or variables with their covariance. Solved
    by Gauss-Newton in GTSAM; covariances from Marginals.

    Raises
    ------
    ValueError
        Fewer than 39 GCPs for the full cubic (or the form's count of free
        coefficients per coordinate) in an image, when ``min_gcps``.
    """
    from factors import free_coefficient_mask, gcp_prior_factor, guarded_factor, noise_model, vector_prior_factor

    models = list(models)
    M = len(models)
    mask = free_coefficient_mask(order, same_denominator)
    n_free = int(mask.sum())
    per_coord = n_free // 2 if not same_denominator else int(mask[40:60].sum() + mask[20:40].sum())
    gcp_obs = points.role[obs.point] == "gcp"
    for m in range(M):
        n = len(set(obs.point[gcp_obs & (obs.image == m)].tolist()))
        if min_gcps and n < per_coord:
            raise ValueError(f"image {m} has {n} GCP(s); re-fitting order {order} "
                             f"({'common' if same_denominator else 'separate'} denominators) needs at least "
                             f"{per_coord} (one per free coefficient of a coordinate)")
    frame = _frame_for(models)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    keys = [gtsam.symbol("r", m) for m in range(M)]
    sig_c = []
    for m, model in enumerate(models):
        s_px = prior_sigma_px if prior_sigma_px is not None else default_compensation_sigmas_px(model, "shift")[0]
        sc = np.repeat([model.line_scale, model.line_scale, model.samp_scale, model.samp_scale], 20)[mask]
        sig_c.append(s_px / np.abs(sc))
        values.insert(keys[m], np.zeros(n_free))
        graph.add(vector_prior_factor(keys[m], np.zeros(n_free), sig_c[m]))
    gcp = np.flatnonzero(points.role == "gcp")
    pkey, fixed = {}, {}
    for i in gcp:
        p = frame.geodetic2enu(points.lon_deg[i], points.lat_deg[i], points.h_m[i])
        if np.all(points.cov_enu_m2[i] == 0):
            fixed[i] = p
        else:
            pkey[i] = gtsam.symbol("g", int(i))
            values.insert(pkey[i], p)
            graph.add(gcp_prior_factor(pkey[i], frame, lon_deg=points.lon_deg[i], lat_deg=points.lat_deg[i],
                                       h_m=points.h_m[i], cov_enu_m2=points.cov_enu_m2[i]))
    c0 = [m.coefficients for m in models]

    def make(m, meas, s, pk, pf):
        model = models[m]
        kk = [keys[m]] + ([pk] if pk is not None else [])
        dims = [n_free] + ([3] if pk is not None else [])

        def error(values, want):
            c = c0[m].copy()
            c[mask] += values.atVector(keys[m])
            mm = model.with_coefficients(c)
            X = values.atPoint3(pk) if pk is not None else pf
            if not want:
                lon, lat, h = frame.enu2geodetic(X)
                cc, rr = mm.project(lon, lat, h)
                return np.array([float(cc), float(rr)]) - meas, None
            lon, lat, h, Jg = frame.enu2geodetic_jacobian(X)
            cc, rr, Jr = mm.project_jacobian(lon, lat, h)
            Jc = mm.coefficient_jacobian(lon, lat, h)[:, mask]
            H = [Jc] + ([Jr @ Jg] if pk is not None else [])
            return np.array([float(cc), float(rr)]) - meas, H

        return guarded_factor(noise_model(s, 2), kk, dims, error, name="refit_factor")

    # exact GCPs: one batched factor per image (all its observations at once);
    # GCPs with a covariance: one factor per observation with the point as a variable
    for m in range(M):
        sel = np.array([(p in fixed) and im == m for p, im in zip(obs.point, obs.image)], bool)
        if sel.any():
            graph.add(_batched_refit_factor(models[m], c0[m], mask, keys[m], frame,
                                            np.array([fixed[p] for p in obs.point[sel]]),
                                            np.column_stack([obs.col[sel], obs.row[sel]]), obs.sigma_px[sel]))
    for p, m, c, r, s in zip(obs.point, obs.image, obs.col, obs.row, obs.sigma_px):
        if p in pkey:
            graph.add(make(m, np.array([c, r]), s, pkey[p], None))
    sol = gauss_newton(graph, values)
    cov = gtsam.Marginals(graph, sol.values).jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
    corr, new = [], []
    for m, model in enumerate(models):
        d = np.zeros(80)
        d[mask] = sol.values.atVector(keys[m])
        corr.append(d)
        new.append(model.with_coefficients(c0[m] + d))
    before, _ = _gcp_residuals(models, points, obs, np.zeros((M, 2)), "shift")
    after, _ = _gcp_residuals(new, points, obs, np.zeros((M, 2)), "shift")

    def lin(m, lon, lat, h):
        c, r, Jg = new[m].project_jacobian(lon, lat, h)
        return c, r, Jg, new[m].coefficient_jacobian(lon, lat, h)[..., mask]

    check = _evaluate_check_points(new, points, obs, lin, [n_free] * M, cov)
    return RefitResult(new, corr, cov, _rms(before), _rms(after), check, float(np.median(sig_c[0])))
