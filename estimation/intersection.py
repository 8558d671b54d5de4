"""Space intersection: ground points from their image coordinates in two or more RPC images.

For each point i seen in images m (Di, Ma and Li 2003, "space intersection
using upward RF"), minimise

.. math::

    \\chi^2_i = \\sum_m r_{im}^T W_{im} r_{im},\\qquad
    r_{im} = \\mathrm{RPC}_m(\\mathrm{lon}_i, \\mathrm{lat}_i, h_i) - (col, row)_{im},

with :math:`W_{im}` the inverse of the 2x2 measurement covariance (px^2), by
Gauss-Newton in a local metric frame, from initial heights at the models'
mean height offset and initial lon/lat from localising each observation at that
height. The covariance of each point is :math:`(\\sum_m J_{im}^T W_{im}
J_{im})^{-1}` at the solution, J in pixels per metre of the point's local
east/north/up axes: the a-priori covariance, exact for a linear model and
calibrated when the pixel sigmas are right (the a-posteriori variance factor
tells). Two solvers give one answer:

``solver="batch"``
    vectorised Gauss-Newton over all points at once (numpy + the compiled RPC
    kernels), for millions of independent points, taken in chunks of
    `CHUNK_POINTS` (the same numbers, faster on millions of points);
``solver="gtsam"``
    one GTSAM factor graph (`factors.rpc_factor` on Point3 variables in a
    scene ENU frame), linearised and eliminated by GTSAM each iteration and
    `gtsam.Marginals` for the covariances: the reference, and the path later
    problems extend with shared parameters. Use it for hundreds of points,
    not millions.

Conventions: lon/lat in degrees (WGS84), h in metres above the WGS84
ellipsoid, image (col, row) pixels with (0, 0) the centre of the top-left
pixel, covariances in m^2 in the east/north/up axes at each point.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from factors import RPCModel, enu_rotation, metres_per_degree

from . import _intersection_kernels as _kern

__all__ = ["IntersectionResult", "IntersectionError", "INTERSECTION_STATUS", "intersect"]

INTERSECTION_STATUS: dict[int, str] = {
    0: "ok",
    1: "not converged within `max_iter`",
    2: "seen in fewer than two images",
    3: "intersection angle below `min_angle_deg`",
    4: "non-finite measurement (col or row infinite, or only one of them NaN)",
    5: "outside the domain of an observing RPC (see `domain_margin`)",
    6: "no first guess: localisation failed in every observing image",
    7: "singular normal matrix",
}
"""Meaning of `IntersectionResult.status`."""


class IntersectionError(RuntimeError):
    """Some points could not be intersected (raised unless ``allow_failures``).

    Attributes
    ----------
    indices : ndarray of int
        The failing points.
    status : ndarray of int
        Their codes (see `INTERSECTION_STATUS`).
    result : IntersectionResult
        The full result, failed points NaN.
    """

    def __init__(self, message, indices, status, result):
        super().__init__(message)
        self.indices = indices
        self.status = status
        self.result = result


@dataclass(frozen=True)
class IntersectionResult:
    """Intersected ground points with covariances.

    Attributes
    ----------
    lon_deg, lat_deg, h_m : (N,) ndarray
        Estimates: degrees (WGS84), metres above the WGS84 ellipsoid. NaN
        where ``status != 0``.
    cov_enu_m2 : (N, 3, 3) ndarray
        A-priori covariance (from the given pixel sigmas) in m^2, rows and
        columns east, north, up at each point. Multiply by
        `variance_factor` for the a-posteriori covariance.
    residuals_px : (N, M, 2) ndarray
        Projected - measured (col, row), pixels; NaN where not seen or failed.
    iterations : (N,) ndarray of int
        Gauss-Newton iterations (the batch solver counts per point, the
        GTSAM solver globally).
    converged : (N,) ndarray of bool
    status : (N,) ndarray of int
        `INTERSECTION_STATUS` codes, 0 = ok.
    n_obs : (N,) ndarray of int
        Images each point is seen in.
    angle_deg : (N,) ndarray
        Largest intersection angle between two of the point's rays, degrees.
    chi2 : (N,) ndarray
        Sum of whitened squared residuals.
    dof : (N,) ndarray of int
        2 n_obs - 3.
    variance_factor : float
        sum(chi2) / sum(dof) over points with status 0 and dof > 0 (expected
        1 when the pixel sigmas are right); NaN when there is no redundancy.
    solver : str
    frame : str
        Description of the covariance axes.
    outside_domain : (N, M) ndarray of bool or None
        Where the point's estimate lies outside that observing image's RPC ground box
        (``domain_margin``): the images behind status 5.
    """

    lon_deg: np.ndarray
    lat_deg: np.ndarray
    h_m: np.ndarray
    cov_enu_m2: np.ndarray
    residuals_px: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    status: np.ndarray
    n_obs: np.ndarray
    angle_deg: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    variance_factor: float
    solver: str
    frame: str = "east, north, up at each point (m, m^2)"
    outside_domain: np.ndarray | None = None

    @property
    def sigma_enu_m(self) -> np.ndarray:
        """(N, 3) a-priori standard deviations along east, north, up, metres."""
        return np.sqrt(np.diagonal(self.cov_enu_m2, axis1=-2, axis2=-1))

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool, status == 0."""
        return self.status == 0

    @property
    def p_value(self) -> np.ndarray:
        """(N,) chi-square test of each point's residuals against the given pixel sigmas:
        P(chi2(dof) >= chi2). Small values: a blunder, a wrong model or image order, or sigmas
        too small. NaN where the point failed or has no redundancy (dof 0: seen twice gives
        dof 1)."""
        from scipy.stats import chi2 as _chi2

        ok = self.ok & (self.dof > 0)
        out = np.full(self.chi2.shape, np.nan)
        out[ok] = _chi2.sf(self.chi2[ok], self.dof[ok])
        return out


# --------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class _Problem:
    models: tuple[RPCModel, ...]
    col: np.ndarray  # (N, M)
    row: np.ndarray
    seen: np.ndarray  # (N, M) bool
    W: np.ndarray  # (N, M, 2, 2) weights, 1/px^2
    status: np.ndarray  # (N,) int, pre-solve failures


def _inputs(models, col, row):
    """Checked models (tuple) and (N, M) float views of ``col``, ``row``, px."""
    if isinstance(models, RPCModel):
        raise TypeError("`models` must be a sequence of RPCModel (one per image), got a single RPCModel")
    models = tuple(models)
    if not models or not all(isinstance(m, RPCModel) for m in models):
        raise TypeError("`models` must be a non-empty sequence of RPCModel")
    M = len(models)
    col = np.asarray(col, dtype=float)
    row = np.asarray(row, dtype=float)
    if col.ndim == 1:
        col, row = col[None, :], row[None, :] if row.ndim == 1 else row
    if col.shape != row.shape or col.ndim != 2 or col.shape[1] != M:
        raise ValueError(f"`col` and `row` must both have shape (N, {M}) for {M} models, got {col.shape} and {row.shape}")
    return models, col, row


def _prepare(models, col, row, sigma_px, cov_px2) -> _Problem:
    models, col, row = _inputs(models, col, row)
    N, M = col.shape
    nan_c, nan_r = np.isnan(col), np.isnan(row)
    seen = ~nan_c & ~nan_r
    bad_meas = (nan_c ^ nan_r) | np.isinf(col) | np.isinf(row)
    seen &= ~bad_meas
    if cov_px2 is not None:
        if sigma_px is not None:
            raise ValueError("give `sigma_px` or `cov_px2`, not both")
        C = np.broadcast_to(np.asarray(cov_px2, dtype=float), (N, M, 2, 2))
        det = C[..., 0, 0] * C[..., 1, 1] - C[..., 0, 1] * C[..., 1, 0]
        okc = (C[..., 0, 0] > 0) & (det > 0) & np.isfinite(det) & np.isclose(C[..., 0, 1], C[..., 1, 0])
        if not np.all(okc[seen]):
            raise ValueError("`cov_px2` must be symmetric positive definite (px^2) for every seen observation")
        W = np.zeros((N, M, 2, 2))
        W[seen] = np.linalg.inv(C[seen])
    else:
        s = np.broadcast_to(np.asarray(1.0 if sigma_px is None else sigma_px, dtype=float), (N, M))
        if not np.all((s[seen] > 0) & np.isfinite(s[seen])):
            raise ValueError("`sigma_px` must be positive and finite (pixels) for every seen observation")
        W = np.zeros((N, M, 2, 2))
        inv = np.where(seen, 1.0 / np.where(seen, s, 1.0) ** 2, 0.0)
        W[..., 0, 0] = inv
        W[..., 1, 1] = inv
    status = np.zeros(N, np.int64)
    status[seen.sum(axis=1) < 2] = 2
    status[bad_meas.any(axis=1)] = 4
    return _Problem(models, col, row, seen, W, status)


def _initial_guess(p: _Problem, h0_m, idx):
    """Initial (lon, lat, h) for points ``idx``: h0, and the mean of the
    observations localised at h0 (Di et al. use first-order polynomials; the
    exact localisation is as cheap here)."""
    n = idx.size
    if h0_m is None:
        h0 = np.full(n, np.mean([m.height_off for m in p.models]))
    else:
        h0 = np.broadcast_to(np.asarray(h0_m, dtype=float), (p.col.shape[0],))[idx].copy()
    x = np.zeros(n)
    y = np.zeros(n)
    z = np.zeros(n)
    cnt = np.zeros(n)
    for m, model in enumerate(p.models):
        s = np.flatnonzero(p.seen[idx, m])
        if s.size == 0:
            continue
        # no domain check here: the guess is only a start, the domain is checked at the solution
        r = model.localize(p.col[idx[s], m], p.row[idx[s], m], h0[s], domain_margin=None, full_output=True)
        ok = r.converged
        # average unit vectors so that longitudes near +-180 average correctly
        lo, la = np.radians(r.lon_deg[ok]), np.radians(r.lat_deg[ok])
        x[s[ok]] += np.cos(la) * np.cos(lo)
        y[s[ok]] += np.cos(la) * np.sin(lo)
        z[s[ok]] += np.sin(la)
        cnt[s[ok]] += 1
    lon = np.degrees(np.arctan2(y, x))
    lat = np.degrees(np.arctan2(z, np.hypot(x, y)))
    return lon, lat, h0, cnt > 0


def _packed(models):
    """Models packed for the compiled kernels: offs (M, 10), coef (4 M, 20)."""
    offs = np.ascontiguousarray(np.stack([m._offs for m in models]))
    coef = np.ascontiguousarray(np.concatenate([m._coef for m in models]))
    return offs, coef


@dataclass
class _Sub:
    """The points being solved, gathered once: contiguous arrays for the kernel."""

    col: np.ndarray
    row: np.ndarray
    seen: np.ndarray
    W: np.ndarray
    offs: np.ndarray
    coef: np.ndarray

    @classmethod
    def of(cls, p: _Problem, idx):
        offs, coef = _packed(p.models)
        c = lambda a: np.ascontiguousarray(a[idx])  # noqa: E731
        return cls(c(p.col), c(p.row), c(p.seen), c(p.W), offs, coef)


def _gn_step(sub: _Sub, lon, lat, h, active, want_details=False):
    """One compiled Gauss-Newton assembly at (lon, lat, h) for the active points.

    Returns dx (n, 3) metres E/N/U, cov (n, 3, 3) m^2, chi2 (n,), ok (n,), and
    when ``want_details`` residuals (n, M, 2) px and ray directions (n, M, 3).
    """
    n, M = sub.col.shape
    m_lon, m_lat = metres_per_degree(lat, h)
    dx = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    chi2 = np.full(n, np.nan)
    ok = np.zeros(n, bool)
    shape = (n, M) if want_details else (1, 1)
    resid = np.full(shape + (2,), np.nan)
    rays = np.full(shape + (3,), np.nan)
    _kern.gn_step_kernel(
        lon, lat, h, sub.col, sub.row, sub.seen, sub.W, sub.offs, sub.coef,
        np.ascontiguousarray(m_lon, dtype=float), np.ascontiguousarray(m_lat, dtype=float),
        np.ascontiguousarray(active), bool(want_details), dx, cov, chi2, ok, resid, rays,
    )
    return dx, cov, chi2, ok, resid, rays, m_lon, m_lat


def _ray_angles_deg(rays, seen):
    """Largest pairwise angle (deg) between the rays (n, M, 3) of each point."""
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    M = seen.shape[1]
    best = np.zeros(seen.shape[0])
    for i in range(M):
        for j in range(i + 1, M):
            both = seen[:, i] & seen[:, j]
            cosang = np.abs(np.sum(d[:, i] * d[:, j], axis=-1))
            ang = np.degrees(np.arccos(np.clip(cosang, 0.0, 1.0)))
            best = np.where(both & (ang > best), ang, best)
    return best


# --------------------------------------------------------------------- solvers
def _solve_batch(sub: _Sub, lon, lat, h, tol_m, max_iter):
    n = lon.size
    iters = np.zeros(n, np.int64)
    conv = np.zeros(n, bool)
    sing = np.zeros(n, bool)
    active = np.ones(n, bool)
    for _ in range(max_iter):
        if not active.any():
            break
        dx, _, _, ok, _, _, m_lon, m_lat = _gn_step(sub, lon, lat, h, active)
        sing |= active & ~ok
        step = active & ok
        lon[step] += dx[step, 0] / m_lon[step]
        lat[step] += dx[step, 1] / m_lat[step]
        h[step] += dx[step, 2]
        iters[step] += 1
        done = step & (np.max(np.abs(np.where(step[:, None], dx, 0.0)), axis=1) <= tol_m)
        conv |= done
        active = step & ~done
    return lon, lat, h, iters, conv, sing


def _solve_gtsam(p: _Problem, idx, lon, lat, h, tol_m, max_iter):
    import gtsam

    from factors import LocalFrame, rpc_factor

    # the frame's origin at the first point (a mean longitude would fail across +-180 deg)
    frame = LocalFrame(float(lon[0]), float(lat[0]), float(np.mean(h)))
    P0 = frame.geodetic2enu(lon, lat, h)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    keys = [gtsam.symbol("p", i) for i in range(idx.size)]
    for k, i in enumerate(idx):
        values.insert(keys[k], P0[k])
        for m, model in enumerate(p.models):
            if p.seen[i, m]:
                cov = np.linalg.inv(p.W[i, m])
                graph.add(rpc_factor(model, frame, keys[k], [p.col[i, m], p.row[i, m]], cov))
    it = 0
    conv = False
    for it in range(1, max_iter + 1):
        # Gauss-Newton driven from Python: linearize on our own Values (GTSAM's
        # optimizers would copy the Values into every Python callback)
        try:
            delta = graph.linearize(values).optimize()
        except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException
            raise ValueError(
                f"GTSAM could not eliminate the intersection graph ({exc}); a point's normal matrix is "
                "singular: solver='batch' reports which (status 7)"
            ) from exc
        values = values.retract(delta)
        step = max(np.max(np.abs(delta.at(k))) for k in keys)
        if step <= tol_m:
            conv = True
            break
    P = np.array([values.atPoint3(k) for k in keys])
    lon, lat, h = frame.enu2geodetic(P)
    marg = gtsam.Marginals(graph, values)
    cov_frame = np.array([marg.marginalCovariance(k) for k in keys])
    # frame axes -> each point's own ENU axes: R = R_point @ R_frame^T
    R = enu_rotation(lon, lat) @ frame.rotation.T
    cov = R @ cov_frame @ np.swapaxes(R, -1, -2)
    n = idx.size
    return lon, lat, h, np.full(n, it), np.full(n, conv), np.zeros(n, bool), cov


def _solve_points(p: _Problem, h0_m, solver, tol_m, max_iter, min_angle_deg, domain_margin):
    """Intersect the points of one problem (all of them, or one chunk).

    Returns a dict of per-point arrays: ``lon, lat, h`` (NaN only where no
    estimate was made), ``cov`` (n, 3, 3), ``residuals`` (n, M, 2),
    ``iterations``, ``converged``, ``status``, ``angle``, ``chi2``, ``n_obs``, ``outside``
    (n, M) (the point's estimate is outside that observing image's RPC domain); failed
    points are not yet blanked (see `intersect`). Every point is computed
    independently of the others, so splitting a problem into chunks does
    not change any number.
    """
    N, M = p.col.shape
    status = p.status.copy()
    lon = np.full(N, np.nan)
    lat = np.full(N, np.nan)
    h = np.full(N, np.nan)
    iters = np.zeros(N, np.int64)
    conv = np.zeros(N, bool)
    cov = np.full((N, 3, 3), np.nan)
    outside = np.zeros((N, M), bool)

    idx = np.flatnonzero(status == 0)
    lo, la, hh, has_guess = _initial_guess(p, h0_m, idx)
    status[idx[~has_guess]] = 6
    keep = has_guess
    idx, lo, la, hh = idx[keep], lo[keep], la[keep], hh[keep]
    if idx.size:
        if solver == "batch":
            lo, la, hh, it, cv, sing = _solve_batch(_Sub.of(p, idx), lo, la, hh, tol_m, max_iter)
            cov_i = None
        else:
            lo, la, hh, it, cv, sing, cov_i = _solve_gtsam(p, idx, lo, la, hh, tol_m, max_iter)
        status[idx[sing]] = 7
        status[idx[~cv & ~sing]] = 1
        lon[idx], lat[idx], h[idx], iters[idx], conv[idx] = lo, la, hh, it, cv

    # final residuals, chi2, covariance (batch) and ray angles at the estimates
    residuals = np.full((N, M, 2), np.nan)
    chi2 = np.full(N, np.nan)
    angle = np.full(N, np.nan)
    fin = idx[conv[idx]] if idx.size else idx
    if fin.size:
        sub = _Sub.of(p, fin)
        _, C, c2, okc, res, rays, _, _ = _gn_step(
            sub, lon[fin].copy(), lat[fin].copy(), h[fin].copy(), np.ones(fin.size, bool), want_details=True
        )
        residuals[fin] = res
        chi2[fin] = c2
        angle[fin] = _ray_angles_deg(rays, sub.seen)
        if solver == "batch":
            cov[fin] = C
            status[fin[~okc]] = 7
        else:
            cov[fin] = cov_i[conv[idx]]
        status[fin[(angle[fin] < min_angle_deg) & (status[fin] == 0)]] = 3
        if domain_margin is not None:
            inside = np.ones(fin.size, bool)
            for m, model in enumerate(p.models):
                s = p.seen[fin, m]
                ins = model.in_domain(lon[fin[s]], lat[fin[s]], h[fin[s]], margin=domain_margin)
                outside[fin[s][~ins], m] = True
                inside[s] &= ins
            status[fin[~inside & (status[fin] == 0)]] = 5
    return dict(lon=lon, lat=lat, h=h, cov=cov, residuals=residuals, iterations=iters, converged=conv,
                status=status, angle=angle, chi2=chi2, n_obs=p.seen.sum(axis=1), outside=outside)


CHUNK_POINTS = 262_144
"""Points per chunk of the batch solver (`intersect`, ``chunk_points``).

One pass over millions of points allocates its working arrays afresh in
every Gauss-Newton iteration (the 3x3 covariances alone are 72 bytes a
point, 720 MB at 10 million), and the operating system maps and zeroes each
new page on first touch: the issue measured one call on 10 million points
1.8x slower than a loop over 250,000-point slices. In chunks, the arrays of
an iteration stay below glibc's 32 MB ceiling for serving allocations from
its heap (the covariances of 262,144 points take 19 MB), so after the first
chunk their memory is reused instead of mapped and faulted in again.
Smaller chunks pay more for their own overhead (a dozen kernel launches and
a few hundred numpy calls each). Measured on this 2-core machine, shared
(load average 3-5), 4 million two-image points, wall s (user, system CPU s):

=========================  ==========================================
one pass                   54.9 (27.6, 6.5), 61.5 (24.9, 7.5)
chunks of 65,536           69.5 (28.2, 0.1)
chunks of 131,072          49.5 (23.4, 0.3), 57.5 (25.6, 0.1)
chunks of 262,144          50.4 (20.7, 0.3)
loop of one-pass calls     52.8 (23.5, 0.1)
on 250,000-point slices
=========================  ==========================================

and at 2 million points, system time 2.3-3.9 s in one pass against
0.1-0.7 s in chunks of 65,536-262,144. ``studies.bench_intersection
--n-large`` times one call against one pass and against the loop.
"""


def intersect(
    models: Sequence[RPCModel],
    col,
    row,
    *,
    sigma_px=None,
    cov_px2=None,
    solver: str = "batch",
    h0_m=None,
    tol_m: float = 1e-7,
    max_iter: int = 20,
    min_angle_deg: float = 1.0,
    domain_margin: float | None = 0.1,
    allow_failures: bool = False,
    chunk_points: int | None = None,
) -> IntersectionResult:
    """Intersect ground points seen in two or more RPC images.

    Parameters
    ----------
    models : sequence of M RPCModel
        One model per image.
    col, row : (N, M) array_like
        Image coordinates of N points in the M images, pixels, (0, 0) = centre
        of the top-left pixel; NaN (in both) where a point is not seen. A 1-D
        (M,) pair is one point.
    sigma_px : float, (M,) or (N, M) array_like, optional
        Standard deviation of each coordinate, pixels (default 1 px).
    cov_px2 : (2, 2), (M, 2, 2) or (N, M, 2, 2) array_like, optional
        Full (col, row) covariance, px^2, instead of ``sigma_px``.
    solver : {"batch", "gtsam"}
        See the module docstring; both give the same numbers.
    h0_m : float or (N,) array_like, optional
        Initial heights, metres above the ellipsoid (default: the mean of the
        models' height offsets).
    tol_m : float
        Convergence when every component of the Gauss-Newton step is at most
        this, metres (default 1e-7 m; the remaining error is then far below
        it, Gauss-Newton converging quadratically on these problems). Below
        about 1e-8 m the GTSAM path, which goes through ECEF, meets the float64
        floor of Earth-sized coordinates.
    max_iter : int
        Iteration cap.
    min_angle_deg : float
        Points whose largest intersection angle is below this (degrees) are
        refused (status 3): their height is unstable.
    domain_margin : float or None
        Points outside the normalised box of an observing RPC by more than
        this fraction of its scales are refused (status 5); None disables.
    allow_failures : bool
        If False (default), raise `IntersectionError` when any point fails;
        if True, return them with NaN estimates and their status codes.
    chunk_points : int, optional
        The batch solver works through the points in chunks of this many
        (default `CHUNK_POINTS`): the working arrays of one chunk stay small,
        which is faster on millions of points than one pass over all of them.
        Points are independent, so the result is the same for any chunk
        size. The GTSAM solver takes all points at once.

    Returns
    -------
    IntersectionResult

    Raises
    ------
    IntersectionError
        When points fail and ``allow_failures`` is False.
    TypeError, ValueError
        For malformed input (shapes, sigmas, covariances, options).
    """
    if solver not in ("batch", "gtsam"):
        raise ValueError(f"`solver` must be 'batch' or 'gtsam', got {solver!r}")
    if not (tol_m > 0 and np.isfinite(tol_m)):
        raise ValueError(f"`tol_m` must be a positive number of metres, got {tol_m}")
    if int(max_iter) < 1:
        raise ValueError(f"`max_iter` must be >= 1, got {max_iter}")
    if not min_angle_deg >= 0:
        raise ValueError(f"`min_angle_deg` must be >= 0, got {min_angle_deg}")
    chunk = CHUNK_POINTS if chunk_points is None else int(chunk_points)
    if chunk < 1:
        raise ValueError(f"`chunk_points` must be >= 1, got {chunk_points}")
    models, col, row = _inputs(models, col, row)
    N, M = col.shape
    opts = (solver, float(tol_m), int(max_iter), min_angle_deg, domain_margin)
    if solver == "gtsam" or N <= chunk:
        out = _solve_points(_prepare(models, col, row, sigma_px, cov_px2), h0_m, *opts)
    else:
        # the per-point inputs as (N, ...) views, sliced per chunk; shape errors as unchunked
        if cov_px2 is not None:
            if sigma_px is not None:
                raise ValueError("give `sigma_px` or `cov_px2`, not both")
            cov_px2 = np.broadcast_to(np.asarray(cov_px2, dtype=float), (N, M, 2, 2))
        elif sigma_px is not None:
            sigma_px = np.broadcast_to(np.asarray(sigma_px, dtype=float), (N, M))
        out = dict(
            lon=np.empty(N), lat=np.empty(N), h=np.empty(N), cov=np.empty((N, 3, 3)),
            residuals=np.empty((N, M, 2)), iterations=np.empty(N, np.int64), converged=np.empty(N, bool),
            status=np.empty(N, np.int64), angle=np.empty(N), chi2=np.empty(N), n_obs=np.empty(N, np.int64),
            outside=np.empty((N, M), bool),
        )
        for a in range(0, N, chunk):
            b = min(a + chunk, N)
            p = _prepare(
                models, col[a:b], row[a:b], None if sigma_px is None else sigma_px[a:b],
                None if cov_px2 is None else cov_px2[a:b],
            )
            h0 = None if h0_m is None else np.broadcast_to(np.asarray(h0_m, dtype=float), (N,))[a:b]
            part = _solve_points(p, h0, *opts)
            for k, v in part.items():
                out[k][a:b] = v
    lon, lat, h, cov, residuals = out["lon"], out["lat"], out["h"], out["cov"], out["residuals"]
    status, chi2 = out["status"], out["chi2"]

    n_obs = out["n_obs"]
    dof = 2 * n_obs - 3
    bad = status != 0
    lon[bad] = lat[bad] = h[bad] = np.nan
    cov[bad] = np.nan
    residuals[bad] = np.nan
    good = ~bad & (dof > 0)
    vf = float(np.sum(chi2[good]) / np.sum(dof[good])) if good.any() else float("nan")
    result = IntersectionResult(
        lon_deg=lon, lat_deg=lat, h_m=h, cov_enu_m2=cov, residuals_px=residuals, iterations=out["iterations"],
        converged=out["converged"], status=status, n_obs=n_obs, angle_deg=out["angle"], chi2=chi2, dof=dof,
        variance_factor=vf, solver=solver, outside_domain=out["outside"],
    )
    if bad.any() and not allow_failures:
        ib = np.flatnonzero(bad)
        codes, counts = np.unique(status[ib], return_counts=True)
        why = "; ".join(f"{c} x {INTERSECTION_STATUS[int(k)]}" for k, c in zip(codes, counts))
        raise IntersectionError(
            f"{ib.size} of {N} point(s) could not be intersected ({why}); first indices "
            f"{ib[:10].tolist()}. Pass allow_failures=True to get them flagged with NaN.",
            ib, status[ib], result,
        )
    return result
