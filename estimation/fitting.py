"""Generating rational polynomial cameras: terrain-independent and terrain-dependent fitting.

Conventions
-----------
=================  ==========================================================
ground             (lon, lat, h): degrees (WGS84), metres above the WGS84
                   ellipsoid
image              (col, row) pixels, (0, 0) the centre of the top-left pixel
image box          (col_min, col_max, row_min, row_max) pixels, inclusive;
                   ``image_size=(n_cols, n_rows)`` means (0, n_cols - 1, 0,
                   n_rows - 1)
normalisation      offsets = mean of the control points, scales = largest
                   absolute deviation from it (Tao and Hu 2001), for lon, lat,
                   h, col and row alike
coefficients       RPC00B term order (`factors.rpc.TERM_NAMES`); denominators'
                   constant term fixed to 1
=================  ==========================================================

Terrain-independent fitting (`fit_rpc`, `fit_inverse_rpc`) builds a 3-D grid
of *virtual control points* from a sensor: an image grid is localised on
several constant-height layers (the sensor's own image-to-ground, see
`as_ground_to_image`), and every ground point is projected back with the
sensor, so that each (lon, lat, h) <-> (col, row) pair is exact to the
sensor's projection accuracy whatever the accuracy of the localisation.
Terrain-dependent fitting (`fit_rpc_to_gcps`) uses given control points.
`fit_dlt_local` is the 11-parameter DLT in local Cartesian metres, exact for
a distortion-free frame camera (which in lon/lat/h needs the cubic RPC).

The solution is linear least squares on the normalised problem. For the row
(likewise col), with N and D the numerator and denominator polynomials,

.. math::

    r_n = \\frac{N(L, P, H)}{D(L, P, H)} \\;\\Rightarrow\\;
    N(L, P, H) - r_n \\,(D(L, P, H) - 1) = r_n,

linear in the coefficients (``method="direct"``, Tao and Hu 2001). Its
residual is D times the true residual, so ``method="iterative"`` re-weights
every equation by 1 / D from the previous iterate (weight matrix W = diag(1 /
D^2), Tao and Hu 2001) until the fitted functions stop changing.
Tikhonov regularisation minimises |A x - b|^2 + lambda |x|^2 on the
column-scaled design (see `tikhonov_solve`), lambda by generalised
cross-validation or the L-curve, as Tao and Hu (2001) recommend for the
ill-conditioned third-order forms.

References
----------
Tao, C. V. and Hu, Y. (2001), "A comprehensive study of the rational function
model for photogrammetric processing", PE&RS 67(12), 1347-1357. Di, K., Ma,
R. and Li, R. (2003), "Rational functions and potential for rigorous sensor
model recovery", PE&RS 69(1), 33-41. Hansen, P. C. (1992), "Analysis of
discrete ill-posed problems by means of the L-curve", SIAM Review 34(4).
Golub, G. H., Heath, M. and Wahba, G. (1979), "Generalized cross-validation
as a method for choosing a good ridge parameter", Technometrics 21(2).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from factors.rpc import TERM_NAMES, DenominatorError, RPCInverse, RPCModel, n_terms, rpc_terms

from .recovery import fit_dlt_local  # one DLT solver, beside the frame recovery that uses it
from .degeneracy import RankDeficiencyError, UndeterminedDirection, describe_direction

__all__ = [
    "GroundToImage",
    "as_ground_to_image",
    "ControlPoints",
    "virtual_control_points",
    "RPCFitResult",
    "RPCInverseFitResult",
    "fit_rpc",
    "fit_rpc_to_gcps",
    "fit_inverse_rpc",
    "fit_dlt_local",
    "min_control_points",
    "tikhonov_solve",
    "lcurve_curvature",
    "regenerate_rpc",
]

_METHODS = ("direct", "iterative")
_REG_RULES = ("gcv", "lcurve")


# ----------------------------------------------------------------- validation
def _positive_int(name, value, minimum=1) -> int:
    try:
        v = int(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be an integer, got {value!r}") from exc
    if v != value or v < minimum:
        raise ValueError(f"`{name}` must be an integer >= {minimum}, got {value!r}")
    return v


def _order(order) -> int:
    if order not in (1, 2, 3):
        raise ValueError(f"`order` must be 1, 2 or 3, got {order!r}")
    return int(order)


def _method(method) -> str:
    if method not in _METHODS:
        raise ValueError(f"`method` must be one of {_METHODS}, got {method!r}")
    return method


def _regularization(reg):
    if reg is None or reg in _REG_RULES:
        return reg
    try:
        v = float(reg)
    except (TypeError, ValueError):
        raise ValueError(f"`regularization` must be None, 'gcv', 'lcurve' or a number >= 0, got {reg!r}") from None
    if not (v >= 0 and np.isfinite(v)):
        raise ValueError(f"`regularization` must be None, 'gcv', 'lcurve' or a number >= 0, got {reg!r}")
    return v


def _range(name, value) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a pair (min, max) of numbers, got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"`{name}` must be finite with min <= max, got {value!r}")
    return lo, hi


def _box(image_size, image_box) -> tuple[float, float, float, float] | None:
    if image_size is not None and image_box is not None:
        raise ValueError("give `image_size` or `image_box`, not both")
    if image_size is not None:
        try:
            n_cols, n_rows = image_size
        except (TypeError, ValueError):
            raise ValueError(f"`image_size` must be (n_cols, n_rows), got {image_size!r}") from None
        n_cols, n_rows = _positive_int("image_size[0]", n_cols), _positive_int("image_size[1]", n_rows)
        return 0.0, float(n_cols - 1), 0.0, float(n_rows - 1)
    if image_box is not None:
        try:
            c0, c1, r0, r1 = (float(v) for v in image_box)
        except (TypeError, ValueError):
            raise ValueError(f"`image_box` must be (col_min, col_max, row_min, row_max) pixels, "
                             f"got {image_box!r}") from None
        if not (np.isfinite([c0, c1, r0, r1]).all() and c0 < c1 and r0 < r1):
            raise ValueError(f"`image_box` must be finite with col_min < col_max and row_min < row_max, "
                             f"got {image_box!r}")
        return c0, c1, r0, r1
    return None


def _grid_shape(grid) -> tuple[int, int]:
    if np.ndim(grid) == 0:
        n = _positive_int("grid", grid, 2)
        return n, n
    try:
        a, b = grid
    except (TypeError, ValueError):
        raise ValueError(f"`grid` must be an int or (n_cols_grid, n_rows_grid), got {grid!r}") from None
    return _positive_int("grid[0]", a, 2), _positive_int("grid[1]", b, 2)


def _flat(name, value) -> np.ndarray:
    a = np.asarray(value, dtype=float).reshape(-1)
    if not np.all(np.isfinite(a)):
        idx = np.flatnonzero(~np.isfinite(a))
        raise ValueError(f"`{name}` must be finite, got {idx.size} non-finite value(s), first at index {idx[0]}")
    return a


# ------------------------------------------------------------------- adapter
@dataclass(frozen=True, eq=False)
class GroundToImage:
    """A sensor seen as ground-to-image and image-to-ground functions, for fitting.

    Parameters
    ----------
    project : callable
        ``project(lon_deg, lat_deg, h_m) -> (col, row)``: degrees (WGS84),
        metres above the WGS84 ellipsoid, arrays of one shape ``S``; pixels of
        shape ``S``. The truth the RPC is fitted to.
    localize : callable
        ``localize(col, row, h_m) -> (lon_deg, lat_deg)``: the ground point
        at ellipsoid height ``h_m`` seen at (col, row). Only used to place the
        virtual control points; its accuracy does not limit the fit (every
        point is projected back with ``project``).
    image_box : tuple of 4 floats or None
        Default (col_min, col_max, row_min, row_max) of the fitting grid,
        pixels.
    h_range_m : tuple of 2 floats or None
        Default (h_min, h_max) of the elevation layers, metres above the
        ellipsoid.
    source : str
        How ground-to-image and image-to-ground are computed (reported).

    Calling the adapter is ``project``.
    """

    project: Callable
    localize: Callable
    image_box: tuple | None = None
    h_range_m: tuple | None = None
    source: str = ""

    def __call__(self, lon_deg, lat_deg, h_m):
        return self.project(lon_deg, lat_deg, h_m)


def _newton_localize(project, col, row, h, lon0, lat0, *, tol_px, max_iter, step_deg):
    """(lon, lat) with project(lon, lat, h) = (col, row): Newton with central-difference Jacobians.

    All points at once from the single guess (lon0, lat0) degrees; steps that
    increase max(|dcol|, |drow|) are halved (up to 30 times). Returns lon,
    lat and the final residual (pixels).
    """
    lon = np.full(col.shape, float(lon0))
    lat = np.full(col.shape, float(lat0))

    def resid(lo, la):
        c, r = project(lo, la, h)
        return np.stack([np.asarray(c, float) - col, np.asarray(r, float) - row], axis=-1)

    f = resid(lon, lat)
    err = np.max(np.abs(f), axis=-1)
    for _ in range(max_iter):
        todo = ~(err <= tol_px)
        if not todo.any():
            break
        J = np.empty(col.shape + (2, 2))
        J[..., 0] = (resid(lon + step_deg, lat) - resid(lon - step_deg, lat)) / (2 * step_deg)
        J[..., 1] = (resid(lon, lat + step_deg) - resid(lon, lat - step_deg)) / (2 * step_deg)
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        det = np.where(det == 0, np.inf, det)
        dlon = -(J[..., 1, 1] * f[..., 0] - J[..., 0, 1] * f[..., 1]) / det
        dlat = -(-J[..., 1, 0] * f[..., 0] + J[..., 0, 0] * f[..., 1]) / det
        t = np.where(todo, 1.0, 0.0)
        for _h in range(30):
            f_new = resid(lon + t * dlon, lat + t * dlat)
            e_new = np.max(np.abs(f_new), axis=-1)
            worse = todo & ~(e_new < err)
            if not worse.any():
                break
            t = np.where(worse, 0.5 * t, t)
        lon, lat, f = lon + t * dlon, lat + t * dlat, f_new
        err = np.max(np.abs(f), axis=-1)
    return lon, lat, err


def as_ground_to_image(
    sensor,
    frame=None,
    *,
    image_size=None,
    image_box=None,
    h_range_m=None,
    localize: Callable | None = None,
    ground_guess_deg=None,
    height_tol_m: float = 1e-6,
    newton_tol_px: float = 1e-6,
    max_iter: int = 30,
    newton_step_deg: float = 1e-6,
) -> GroundToImage:
    """Wrap a sensor as the `GroundToImage` that the fitting functions need.

    Three kinds of sensor are accepted:

    * an `RPCModel`: ``project`` is `RPCModel.project`, image-to-ground is
      `RPCModel.localize`; the default image box is samp_off +- samp_scale,
      line_off +- line_scale and the default height range height_off +-
      height_scale.
    * a rigorous camera in a local ENU frame (anything with ``project(p_m)``
      and ``localize(col, row, z_m)``, such as `factors.FrameCamera` and
      `factors.PushbroomCamera`) together with its `factors.LocalFrame`
      ``frame``: ground to image is ``camera.project(frame.geodetic2enu(lon,
      lat, h))``; image to ground is ``camera.localize`` on the local plane
      Z = z, with z corrected by the height error until the ellipsoid height
      is within ``height_tol_m`` (the plane Z = const is not a surface of
      constant ellipsoid height: it drops below it by about d^2 / (2 R) at
      distance d). Default image box: the full image (``io.n_cols``, the
      camera's ``n_rows`` or ``io.n_rows``); no default height range.
    * any callable ``f(lon_deg, lat_deg, h_m) -> (col, row)``: image to
      ground is ``localize`` if given, else a Newton iteration on ``f`` with
      central-difference Jacobians from ``ground_guess_deg``. ``image_size``
      or ``image_box`` and ``h_range_m`` must then be given to the fitting
      functions (here or there).

    Parameters
    ----------
    sensor : RPCModel, camera or callable
    frame : factors.LocalFrame, optional
        Required with a camera.
    image_size, image_box : optional
        Default fitting box (see the module conventions), overriding the
        sensor's.
    h_range_m : (2,) optional
        Default (h_min, h_max), metres above the ellipsoid.
    localize : callable, optional
        For a callable sensor: ``(col, row, h_m) -> (lon_deg, lat_deg)``.
    ground_guess_deg : (2,) optional
        For a callable sensor without ``localize``: (lon, lat) degrees near
        the scene, the Newton start for every point.
    height_tol_m : float
        Camera: ellipsoid-height tolerance of the plane correction, metres.
    newton_tol_px : float
        Callable: Newton stops when max(|dcol|, |drow|) <= this, pixels.
    max_iter : int
        Cap on the height corrections (camera) or Newton iterations (callable).
    newton_step_deg : float
        Callable: central-difference step, degrees (1e-6 deg ~ 0.1 m).

    Returns
    -------
    GroundToImage

    Raises
    ------
    TypeError
        If ``sensor`` is none of the three kinds, or a camera comes without a
        ``frame``.
    ValueError
        If the Newton localisation of a callable does not converge, or a
        camera's height correction does not.
    """
    box = _box(image_size, image_box)
    hr = None if h_range_m is None else _range("h_range_m", h_range_m)
    if isinstance(sensor, GroundToImage):
        return GroundToImage(sensor.project, sensor.localize, box or sensor.image_box,
                             hr or sensor.h_range_m, sensor.source)
    if isinstance(sensor, RPCModel):
        m = sensor
        default_box = (m.samp_off - abs(m.samp_scale), m.samp_off + abs(m.samp_scale),
                       m.line_off - abs(m.line_scale), m.line_off + abs(m.line_scale))
        default_h = (m.height_off - abs(m.height_scale), m.height_off + abs(m.height_scale))
        return GroundToImage(m.project, m.localize, box or default_box, hr or default_h,
                             "RPCModel.project; image to ground by RPCModel.localize (Newton, 1e-8 px)")
    if hasattr(sensor, "project") and hasattr(sensor, "localize") and not callable(sensor):
        if frame is None or not hasattr(frame, "geodetic2enu"):
            raise TypeError(f"a camera ({type(sensor).__name__}) needs its `frame` (a factors.LocalFrame), "
                            f"got {type(frame).__name__}")
        cam = sensor
        if box is None:
            io = getattr(cam, "io", None)
            n_cols = getattr(io, "n_cols", None)
            n_rows = getattr(cam, "n_rows", None) or getattr(io, "n_rows", None)
            if n_cols is not None and n_rows is not None:
                box = _box((n_cols, n_rows), None)
        tol = float(height_tol_m)

        def project(lon_deg, lat_deg, h_m):
            return cam.project(frame.geodetic2enu(lon_deg, lat_deg, h_m))

        def localize_cam(col, row, h_m):
            col, row, h_m = np.broadcast_arrays(*(np.asarray(a, float) for a in (col, row, h_m)))
            z = h_m - frame.h_m
            for _ in range(max_iter):
                lon, lat, h = frame.enu2geodetic(cam.localize(col, row, z))
                dh = h_m - h
                if np.max(np.abs(dh), initial=0.0) <= tol:
                    return lon, lat
                z = z + dh
            raise ValueError(f"height correction of `{type(cam).__name__}.localize` did not reach "
                             f"`height_tol_m`={tol:g} m in `max_iter`={max_iter} steps")

        return GroundToImage(project, localize_cam, box, hr,
                             f"{type(cam).__name__}.project after LocalFrame.geodetic2enu; image to ground by "
                             f"{type(cam).__name__}.localize on the local plane Z, corrected to ellipsoid height")
    if callable(sensor):
        fn = sensor
        if localize is not None:
            return GroundToImage(fn, localize, box, hr, "callable; image to ground by the given `localize`")
        if ground_guess_deg is None:
            raise TypeError("a callable sensor needs `localize` or `ground_guess_deg` (lon, lat) for the "
                            "Newton localisation")
        lon0, lat0 = (float(v) for v in ground_guess_deg)

        def localize_newton(col, row, h_m):
            col, row, h_m = np.broadcast_arrays(*(np.asarray(a, float) for a in (col, row, h_m)))
            lon, lat, err = _newton_localize(fn, col, row, h_m, lon0, lat0, tol_px=newton_tol_px,
                                             max_iter=max_iter, step_deg=newton_step_deg)
            if not np.all(err <= newton_tol_px):
                bad = np.flatnonzero(~(err <= newton_tol_px))
                raise ValueError(f"Newton localisation of the callable sensor did not converge to "
                                 f"`newton_tol_px`={newton_tol_px:g} px at {bad.size} point(s); "
                                 f"first flat indices {bad[:10].tolist()}")
            return lon, lat

        return GroundToImage(fn, localize_newton, box, hr,
                             "callable; image to ground by Newton with central-difference Jacobians")
    raise TypeError(f"`sensor` must be an RPCModel, a camera with a LocalFrame, a GroundToImage or a callable "
                    f"(lon_deg, lat_deg, h_m) -> (col, row), got {type(sensor).__name__}")


# ------------------------------------------------------------ control points
@dataclass(frozen=True)
class ControlPoints:
    """Ground/image correspondences, all (N,) arrays.

    Attributes
    ----------
    lon_deg, lat_deg : ndarray
        Degrees (WGS84).
    h_m : ndarray
        Metres above the WGS84 ellipsoid.
    col, row : ndarray
        Pixels, the sensor's projection of the ground point.
    """

    lon_deg: np.ndarray
    lat_deg: np.ndarray
    h_m: np.ndarray
    col: np.ndarray
    row: np.ndarray

    @property
    def n(self) -> int:
        return int(self.lon_deg.size)


def virtual_control_points(adapter: GroundToImage, image_box, heights_m, grid, *, cell_centred=False) -> ControlPoints:
    """The 3-D grid of virtual control points: an image grid localised on height layers.

    Parameters
    ----------
    adapter : GroundToImage
    image_box : (4,) floats
        (col_min, col_max, row_min, row_max), pixels.
    heights_m : (K,) array_like
        Layer heights, metres above the ellipsoid.
    grid : (2,) ints
        (n_cols_grid, n_rows_grid).
    cell_centred : bool
        False: nodes from edge to edge of the box (``linspace`` including the
        ends); True: the centres of n equal cells ((i + 0.5) / n of the box),
        which fall between the nodes of a fitting grid (for check points).

    Returns
    -------
    ControlPoints
        N = n_cols_grid * n_rows_grid * K points, layer-major. (col, row) is
        ``adapter.project`` of the localised ground point, so the pairs are
        exact to the projection's accuracy.
    """
    c0, c1, r0, r1 = image_box
    nc, nr = grid
    if cell_centred:
        uc, ur = (np.arange(nc) + 0.5) / nc, (np.arange(nr) + 0.5) / nr
    else:
        uc, ur = np.linspace(0.0, 1.0, nc), np.linspace(0.0, 1.0, nr)
    hs = np.asarray(heights_m, float).reshape(-1)
    H, R, C = np.meshgrid(hs, r0 + (r1 - r0) * ur, c0 + (c1 - c0) * uc, indexing="ij")
    col, row, h = C.ravel(), R.ravel(), H.ravel()
    lon, lat = adapter.localize(col, row, h)
    lon, lat = np.asarray(lon, float).reshape(-1), np.asarray(lat, float).reshape(-1)
    c, r = adapter.project(lon, lat, h)
    return ControlPoints(lon, lat, h, np.asarray(c, float).reshape(-1), np.asarray(r, float).reshape(-1))


def _normalisation(values) -> tuple[float, float]:
    """(offset, scale): the mean and the largest absolute deviation (the value and 1 if all are equal)."""
    values = np.asarray(values, float)
    if np.ptp(values) == 0:
        return float(values[0]), 1.0  # all equal: exactly zero normalised values
    off = float(np.mean(values))
    return off, float(np.max(np.abs(values - off)))


def _layers(h_range, n_layers) -> np.ndarray:
    lo, hi = h_range
    return np.array([0.5 * (lo + hi)]) if n_layers == 1 else np.linspace(lo, hi, n_layers)


def _check_layers(h_range, n_layers, n_check) -> np.ndarray:
    lo, hi = h_range
    if n_check is None:
        if n_layers == 1:
            return np.array([0.5 * (lo + hi)])
        n_check = n_layers - 1  # mid-way between the fitting layers
    return lo + (hi - lo) * (np.arange(n_check) + 0.5) / n_check


# ------------------------------------------------------------------- solver
def tikhonov_solve(A, b, regularization=None, *, rank_rtol: float = 1e-14, n_lambda: int = 241):
    """Least squares with optional Tikhonov regularisation on the column-scaled design.

    Minimises ``|A x - b|^2 + lambda |S x|^2`` with S = diag(column norms of
    A) (columns of zero norm: 1): in the scaled unknowns y = S x this is the
    standard form ``|A S^-1 y - b|^2 + lambda |y|^2``, solved through the SVD
    A S^-1 = U diag(s) V^T: y = V diag(s / (s^2 + lambda)) U^T b.

    Parameters
    ----------
    A : (m, n) array_like
        Design matrix (dimensionless in the normalised RPC problem).
    b : (m,) array_like
    regularization : None, "gcv", "lcurve" or float
        None: no regularisation; singular values at most ``rank_rtol`` x the
        largest are dropped (minimum-norm solution). A float: lambda itself
        (>= 0, in units of the squared singular values of A S^-1, whose
        largest is at most n). "gcv": lambda minimising the generalised
        cross-validation function G = |r|^2 / (m - sum f_i)^2, f_i = s_i^2 /
        (s_i^2 + lambda) (Golub, Heath and Wahba 1979), on a log grid then by
        bounded scalar minimisation. "lcurve": lambda at the maximum curvature
        of the L-curve (log |r|, log |y|) over the log grid (Hansen 1992;
        exact curvature from `lcurve_curvature`), among points preceded (at
        smaller lambda) by a steep branch of slope <= -1; when no such
        corner of curvature >= 0.1 per e-fold exists (consistent data: the
        solution norm does not grow as lambda falls), lambda = 0.
    rank_rtol : float
        Relative singular-value tolerance (dimensionless) for the rank and for
        dropping directions without regularisation.
    n_lambda : int
        Points of the log grid, which spans s_max^2 x [1e-24, 1].

    Returns
    -------
    x : (n,) ndarray
    info : dict
        ``lambda`` (float, 0 without regularisation), ``condition_number``
        (of the scaled normal matrix, (s_max / s_min)^2, inf if singular),
        ``rank`` (int), ``singular_values`` (n,), ``null_vectors`` (n, n -
        rank) in the scaled unknowns, ``column_scale`` (n,).
    """
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    reg = _regularization(regularization)
    norms = np.linalg.norm(A, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    As = A / scale
    U, s, Vt = scipy.linalg.svd(As, full_matrices=False, lapack_driver="gesdd")
    smax = s[0] if s.size else 0.0
    keep = s > rank_rtol * smax
    rank = int(keep.sum())
    beta = U.T @ b
    r_perp = b - U @ beta  # the part of b outside the range (direct, no cancellation in |b|^2 - |beta|^2)
    b_perp2 = float(r_perp @ r_perp) + float(np.sum(beta[~keep] ** 2))
    if reg is None or rank == 0:
        lam = 0.0
        y = Vt[keep].T @ (beta[keep] / s[keep])
    else:
        if isinstance(reg, float):
            lam = reg
        else:
            lam = _choose_lambda(s[keep], beta[keep], b_perp2, A.shape[0], reg, n_lambda)
        filt = s / (s**2 + lam) if lam > 0 else np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
        y = Vt.T @ (filt * beta)
    smin = s[-1] if s.size else 0.0
    cond = float((smax / smin) ** 2) if smin > 0 else float("inf")
    return y / scale, {
        "lambda": float(lam), "condition_number": cond, "rank": rank, "singular_values": s,
        "null_vectors": Vt[~keep].T, "column_scale": scale,
    }


def _choose_lambda(s, beta, b_perp2, m, rule, n_lambda):
    from scipy.optimize import minimize_scalar

    smax2 = float(s[0] ** 2)
    t_grid = np.linspace(-24.0, 0.0, n_lambda) + np.log10(smax2)
    s2 = s**2

    def parts(t):
        lam = 10.0 ** np.asarray(t, float)[..., None]
        f = s2 / (s2 + lam)
        r2 = np.sum(((1 - f) * beta) ** 2, axis=-1) + b_perp2
        y2 = np.sum((f * beta / s) ** 2, axis=-1)
        return f, r2, y2

    if rule == "gcv":
        def gcv(t):
            f, r2, _ = parts(t)
            return r2 / (m - np.sum(f, axis=-1)) ** 2

        g = gcv(t_grid)
        i = int(np.argmin(g))
        lo, hi = t_grid[max(i - 1, 0)], t_grid[min(i + 1, t_grid.size - 1)]
        res = minimize_scalar(lambda t: float(gcv(t)), bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-3})
        t_best = res.x if res.fun <= g[i] else t_grid[i]
        return float(10.0**t_best)
    kappa, slope = lcurve_curvature(s, beta, b_perp2, 10.0**t_grid)
    kappa[[0, -1]] = -np.inf  # no corner at the ends of the range
    # an L-shaped corner needs a steep branch at smaller lambda (slope <= -1: the solution norm grows
    # faster than the residual falls); without one, maxima of the curvature are bends of the flat branch
    steep_before = np.maximum.accumulate(slope <= -1.0)
    kappa[~np.concatenate([[False], steep_before[:-1]])] = -np.inf
    i = int(np.argmax(kappa))
    if not kappa[i] >= _LCURVE_MIN_CURVATURE:
        return 0.0  # no corner (consistent data: the solution norm does not grow as lambda falls)
    return float(10.0 ** t_grid[i])


_LCURVE_MIN_CURVATURE = 0.1
"""Smallest L-curve curvature (per unit of natural log) that counts as a corner: a radius of curvature
of at most 10 e-folds (4.3 decades) of the norms."""


def lcurve_curvature(s, beta, b_perp2, lam):
    """Signed curvature of the Tikhonov L-curve (log |r|, log |y|) at ridge parameters ``lam``.

    Parameters
    ----------
    s : (n,) array_like
        Singular values of the (column-scaled) design, all > 0.
    beta : (n,) array_like
        U^T b, the data in the left singular vectors.
    b_perp2 : float
        |b|^2 - |beta|^2, the part of the data outside the range of the design.
    lam : (K,) array_like
        Ridge parameters lambda > 0 (units of s^2).

    Returns
    -------
    kappa : (K,) ndarray
        Curvature per unit of natural log; positive where the curve turns
        from its steep (small lambda) to its flat (large lambda) branch.
    slope : (K,) ndarray
        d log|y| / d log|r| (negative; <= -1 on a steep branch).

    Notes
    -----
    With u = ln lambda, f_i = s_i^2 / (s_i^2 + lambda) (so df_i/du = -f_i
    (1 - f_i)), eta = |y|^2 = sum f_i^2 beta_i^2 / s_i^2 and rho = |r|^2 =
    sum (1 - f_i)^2 beta_i^2 + b_perp2, all derivatives are sums over the
    singular values (exact, no finite differences); with X = ln(rho) / 2,
    Y = ln(eta) / 2, kappa = (X' Y'' - X'' Y') / (X'^2 + Y'^2)^(3/2)
    (Hansen 1992, in our parametrisation).
    """
    s = np.asarray(s, float)
    lam = np.asarray(lam, float)[:, None]
    s2 = s**2
    f = s2 / (s2 + lam)
    g = 1.0 - f
    df = -f * g  # d f / d ln(lambda)
    b2 = np.asarray(beta, float) ** 2
    c = b2 / s2
    eta = np.sum(f**2 * c, axis=1)
    eta1 = np.sum(2 * f * df * c, axis=1)
    eta2 = np.sum((2 * df**2 - 2 * f * df * (1 - 2 * f)) * c, axis=1)
    rho = np.sum(g**2 * b2, axis=1) + b_perp2
    rho1 = np.sum(-2 * g * df * b2, axis=1)
    rho2 = np.sum((2 * df**2 + 2 * g * df * (1 - 2 * f)) * b2, axis=1)
    tiny = np.finfo(float).tiny
    eta, rho = np.maximum(eta, tiny), np.maximum(rho, tiny)
    X1, Y1 = rho1 / (2 * rho), eta1 / (2 * eta)
    X2 = rho2 / (2 * rho) - rho1**2 / (2 * rho**2)
    Y2 = eta2 / (2 * eta) - eta1**2 / (2 * eta**2)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = (X1 * Y2 - X2 * Y1) / (X1**2 + Y1**2) ** 1.5
        slope = Y1 / X1
    return np.where(np.isfinite(kappa), kappa, -np.inf), np.where(np.isfinite(slope), slope, 0.0)


_NULL_SHARE = 0.1
"""A coefficient is named undetermined when its share of the null space (the diagonal of the projector
onto it, between 0 and 1) is at least this: 1 for a term whose column vanishes (height terms on a flat
plane), 1/2 for each of two equal columns (H and H^3 on three layers, where H^3 = H)."""


@dataclass(frozen=True)
class _Solution:
    coeffs: np.ndarray           # (4, 20): [num0, den0, num1, den1]
    systems: tuple
    lambdas: tuple
    conditions: tuple
    iterations: int
    converged: bool
    undetermined: tuple          # names "row numerator H", ...
    directions: tuple
    description: str = ""        # the undetermined terms grouped by polynomial


def _unknown_names(out_names, k, same_den):
    t = TERM_NAMES[:k]
    if same_den:
        return ([(f"{out_names[0]} numerator", n) for n in t] + [(f"{out_names[1]} numerator", n) for n in t]
                + [("common denominator", n) for n in t[1:]])
    return [[(f"{o} numerator", n) for n in t] + [(f"{o} denominator", n) for n in t[1:]] for o in out_names]


def _describe_terms(pairs) -> str:
    groups: dict[str, list[str]] = {}
    for poly, term in pairs:
        groups.setdefault(poly, []).append(term)
    return "; ".join(f"{p}: {', '.join(ts)}" for p, ts in groups.items())


def _fit_rational(T, y, *, order, same_den, method, regularization, rank_rtol, iter_tol, max_iter,
                  on_rank_deficient, out_names, context):
    """Solve the linearised rational fit: T (N, 20) monomials, y (N, 2) normalised targets."""
    k = n_terms(order)
    N = T.shape[0]
    Tk, Td = T[:, :k], T[:, 1:k]
    if same_den:
        A = np.zeros((2 * N, 3 * k - 1))
        A[:N, :k], A[N:, k:2 * k] = Tk, Tk
        A[:N, 2 * k:], A[N:, 2 * k:] = -y[:, :1] * Td, -y[:, 1:] * Td
        systems = [(A, np.concatenate([y[:, 0], y[:, 1]]))]
        names = [_unknown_names(out_names, k, True)]
        sys_names = (f"{out_names[0]}+{out_names[1]}",)
    else:
        systems = [(np.hstack([Tk, -y[:, j:j + 1] * Td]), y[:, j]) for j in range(2)]
        names = _unknown_names(out_names, k, False)
        sys_names = tuple(out_names)

    def unpack(xs):
        c = np.zeros((4, 20))
        if same_den:
            x = xs[0]
            c[0, :k], c[2, :k] = x[:k], x[k:2 * k]
            c[1, 0] = c[3, 0] = 1.0
            c[1, 1:k] = c[3, 1:k] = x[2 * k:]
        else:
            for j, x in enumerate(xs):
                c[2 * j, :k] = x[:k]
                c[2 * j + 1, 0] = 1.0
                c[2 * j + 1, 1:k] = x[k:]
        return c

    xs, infos = [], []
    undetermined, directions = [], []
    for (A, b), nm in zip(systems, names):
        x, info = tikhonov_solve(A, b, regularization, rank_rtol=rank_rtol)
        xs.append(x)
        infos.append(info)
        V = info["null_vectors"]
        if V.shape[1]:
            weight = np.sum(V**2, axis=1)  # diagonal of the projector on the null space
            sel = np.flatnonzero(weight >= _NULL_SHARE)
            if sel.size == 0:
                sel = np.argsort(-weight)[:3]
            undetermined += [nm[i] for i in sel]
            labels = [f"{p} [{t}]" for p, t in nm]
            s = info["singular_values"]
            for j in range(V.shape[1]):
                sv = s[info["rank"] + j]
                directions.append(UndeterminedDirection(float(sv**2), float((sv / s[0]) ** 2), V[:, j],
                                                        describe_direction(V[:, j], labels)))
    if undetermined and on_rank_deficient == "raise":
        ranks = ", ".join(f"`{n}` {i['rank']} of {i['singular_values'].size}" for n, i in zip(sys_names, infos))
        raise RankDeficiencyError(
            f"the control points do not determine the {'order-%d ' % order}RPC: design matrix rank {ranks} "
            f"(relative singular-value tolerance {rank_rtol:g}). Undetermined terms: "
            f"{_describe_terms(undetermined)}. {context}",
            directions,
        )
    iterations, converged = 1, True
    if method == "iterative":
        converged = False

        def values(c):  # the fitted rational functions at the control points, normalised
            return np.stack([(T @ c[0]) / (T @ c[1]), (T @ c[2]) / (T @ c[3])])

        c = unpack(xs)
        v_old = values(c)
        for it in range(max_iter):
            new_xs, new_infos = [], []
            for j, (A, b) in enumerate(systems):
                D = T @ (c[1] if same_den else c[2 * j + 1])
                w = 1.0 / (np.concatenate([D, D]) if same_den else D)
                x, info = tikhonov_solve(A * w[:, None], b * w, regularization, rank_rtol=rank_rtol)
                new_xs.append(x)
                new_infos.append(info)
            xs, infos = new_xs, new_infos
            c = unpack(xs)
            v_new = values(c)
            iterations = it + 2
            change = float(np.max(np.abs(v_new - v_old)))
            v_old = v_new
            if change <= iter_tol:
                converged = True
                break
    return _Solution(unpack(xs), sys_names, tuple(i["lambda"] for i in infos),
                     tuple(i["condition_number"] for i in infos), iterations, converged,
                     tuple(f"{p} {t}" for p, t in undetermined), tuple(directions), _describe_terms(undetermined))


# ------------------------------------------------------------------- results
@dataclass(frozen=True)
class RPCFitResult:
    """Outcome of `fit_rpc` or `fit_rpc_to_gcps`.

    Attributes
    ----------
    model : RPCModel
        The fitted model (offsets and scales from the control points).
    order : int
        1, 2 or 3 (after lowering, if any).
    same_denominator : bool
    method : str
        "direct" or "iterative".
    n_points, n_check : int
        Control points used and check points (0 without any).
    rms_fit_px, max_fit_px : float
        RMS and largest of the image error sqrt(dcol^2 + drow^2), pixels, of
        the fitted model on the control points (inf if a denominator vanishes
        there).
    rms_check_px, max_check_px : float
        The same on the independent check points (NaN without any).
    rms_check_col_px, rms_check_row_px : float
        Per-axis RMS on the check points, pixels.
    systems : tuple of str
        The least-squares systems solved: ("row", "col") with separate
        denominators, ("row+col",) with a common one.
    condition_number : tuple of float
        Per system, of the normal matrix of the column-scaled design (last
        iterate for "iterative"); inf when singular.
    regularization_weight : tuple of float
        Per system, the Tikhonov lambda used (0.0 without regularisation).
    iterations : int
        Least-squares solutions per system (1 for "direct").
    converged : bool
        "iterative": the last re-weighting changed the fitted model by at
        most ``iter_tol`` (see `fit_rpc`).
    rank_deficient : bool
        True when the design was rank deficient and ``on_rank_deficient`` was
        "flag" (the model then holds a minimum-norm solution).
    undetermined_terms : tuple of str
        E.g. ("row numerator H", "row numerator L*H", ...).
    order_lowered_from : int or None
        The requested order when it was lowered for lack of points.
    message : str
    """

    model: RPCModel
    order: int
    same_denominator: bool
    method: str
    n_points: int
    n_check: int
    rms_fit_px: float
    max_fit_px: float
    rms_check_px: float
    max_check_px: float
    rms_check_col_px: float
    rms_check_row_px: float
    systems: tuple
    condition_number: tuple
    regularization_weight: tuple
    iterations: int
    converged: bool
    rank_deficient: bool = False
    undetermined_terms: tuple = ()
    order_lowered_from: int | None = None
    message: str = ""


@dataclass(frozen=True)
class RPCInverseFitResult:
    """Outcome of `fit_inverse_rpc` with ``full_output=True``.

    Attributes
    ----------
    inverse : RPCInverse
    order, same_denominator, method, n_points, n_check, systems,
    condition_number, regularization_weight, iterations, converged
        As in `RPCFitResult` (systems ("lon", "lat") or ("lon+lat",)).
    rms_fit_m, max_fit_m, rms_check_m, max_check_m : float
        Horizontal ground error sqrt(dE^2 + dN^2), metres (degree
        differences times `factors.metres_per_degree` at each point), RMS and
        largest, on the control and on the check points.
    """

    inverse: RPCInverse
    order: int
    same_denominator: bool
    method: str
    n_points: int
    n_check: int
    rms_fit_m: float
    max_fit_m: float
    rms_check_m: float
    max_check_m: float
    systems: tuple
    condition_number: tuple
    regularization_weight: tuple
    iterations: int
    converged: bool
    message: str = ""


def _image_errors(model: RPCModel, pts: ControlPoints | None):
    if pts is None or pts.n == 0:
        nan = float("nan")
        return nan, nan, nan, nan
    try:
        c, r = model.project(pts.lon_deg, pts.lat_deg, pts.h_m)
    except DenominatorError:
        inf = float("inf")
        return inf, inf, inf, inf
    dc, dr = c - pts.col, r - pts.row
    e = np.hypot(dc, dr)
    return (float(np.sqrt(np.mean(e**2))), float(np.max(e)), float(np.sqrt(np.mean(dc**2))),
            float(np.sqrt(np.mean(dr**2))))


def _model_from(sol: _Solution, norm) -> RPCModel:
    (lo, ls), (la, las), (ho, hs), (co, cs), (ro, rs) = norm
    c = sol.coeffs
    return RPCModel(
        line_off=ro, samp_off=co, lat_off=la, long_off=lo, height_off=ho,
        line_scale=rs, samp_scale=cs, lat_scale=las, long_scale=ls, height_scale=hs,
        line_num_coeff=c[0], line_den_coeff=c[1], samp_num_coeff=c[2], samp_den_coeff=c[3],
    )


def _fit_to_points(pts: ControlPoints, check: ControlPoints | None, *, order, same_denominator, method,
                   regularization, rank_rtol, iter_tol, max_iter, on_rank_deficient, context,
                   order_lowered_from=None, message=""):
    norm = [_normalisation(v) for v in (pts.lon_deg, pts.lat_deg, pts.h_m, pts.col, pts.row)]
    (lo, ls), (la, las), (ho, hs), (co, cs), (ro, rs) = norm
    T = rpc_terms((pts.lon_deg - lo) / ls, (pts.lat_deg - la) / las, (pts.h_m - ho) / hs)
    y = np.stack([(pts.row - ro) / rs, (pts.col - co) / cs], axis=1)
    sol = _fit_rational(T, y, order=order, same_den=same_denominator, method=method,
                        regularization=regularization, rank_rtol=rank_rtol, iter_tol=iter_tol, max_iter=max_iter,
                        on_rank_deficient=on_rank_deficient, out_names=("row", "col"), context=context)
    model = _model_from(sol, norm)
    rms_f, max_f, _, _ = _image_errors(model, pts)
    rms_c, max_c, rms_cc, rms_cr = _image_errors(model, check)
    msgs = [message] if message else []
    if sol.undetermined:
        msgs.append(f"rank deficient, minimum-norm solution; undetermined terms: {sol.description}")
    if method == "iterative" and not sol.converged:
        msgs.append(f"iterative solution not converged to `iter_tol`={iter_tol:g} in {max_iter} iterations")
    return RPCFitResult(
        model=model, order=order, same_denominator=bool(same_denominator), method=method, n_points=pts.n,
        n_check=0 if check is None else check.n, rms_fit_px=rms_f, max_fit_px=max_f, rms_check_px=rms_c,
        max_check_px=max_c, rms_check_col_px=rms_cc, rms_check_row_px=rms_cr, systems=sol.systems,
        condition_number=sol.conditions, regularization_weight=sol.lambdas, iterations=sol.iterations,
        converged=sol.converged, rank_deficient=bool(sol.undetermined), undetermined_terms=sol.undetermined,
        order_lowered_from=order_lowered_from, message="; ".join(msgs) or "ok",
    )


def _common_options(order, method, regularization, on_rank_deficient, iter_tol, max_iter):
    if on_rank_deficient not in ("raise", "flag"):
        raise ValueError(f"`on_rank_deficient` must be 'raise' or 'flag', got {on_rank_deficient!r}")
    if not (iter_tol > 0):
        raise ValueError(f"`iter_tol` must be > 0, got {iter_tol!r}")
    return _order(order), _method(method), _regularization(regularization), _positive_int("max_iter", max_iter)


def _grids(sensor, frame, image_size, image_box, h_range_m, n_layers, grid, check_grid):
    adapter = as_ground_to_image(sensor, frame, image_size=image_size, image_box=image_box, h_range_m=h_range_m)
    if adapter.image_box is None:
        raise ValueError("`image_size` or `image_box` is needed: the sensor does not say its image size")
    if adapter.h_range_m is None:
        raise ValueError("`h_range_m` (h_min, h_max) metres is needed: the sensor does not say its height range")
    n_layers = _positive_int("n_layers", n_layers)
    shape = _grid_shape(grid)
    pts = virtual_control_points(adapter, adapter.image_box, _layers(adapter.h_range_m, n_layers), shape)
    if check_grid is False:
        return adapter, pts, None
    if check_grid is None:
        check_shape, n_check_h = (shape[0] - 1, shape[1] - 1), None
    else:
        try:
            n_xy, n_check_h = check_grid
        except (TypeError, ValueError):
            raise ValueError(f"`check_grid` must be None, False or (n_xy, n_heights), got {check_grid!r}") from None
        check_shape = (_positive_int("check_grid[0]", n_xy),) * 2
        n_check_h = _positive_int("check_grid[1]", n_check_h)
    heights = _check_layers(adapter.h_range_m, n_layers, n_check_h)
    check = virtual_control_points(adapter, adapter.image_box, heights, check_shape, cell_centred=True)
    return adapter, pts, check


_FLAT_HINT = ("With a single elevation layer (all heights equal) the height terms are undetermined: use "
              "`n_layers` >= 2 (Tao and Hu 2001 use several layers over the terrain's height range).")


# -------------------------------------------------------------- public API
def fit_rpc(
    sensor,
    frame=None,
    *,
    image_size=None,
    image_box=None,
    h_range_m=None,
    n_layers: int = 5,
    grid=10,
    order: int = 3,
    same_denominator: bool = False,
    method: str = "direct",
    regularization=None,
    check_grid=None,
    rank_rtol: float = 1e-14,
    on_rank_deficient: str = "raise",
    iter_tol: float = 1e-12,
    max_iter: int = 20,
) -> RPCFitResult:
    """Terrain-independent RPC fitting to a sensor on a 3-D grid of virtual control points.

    Parameters
    ----------
    sensor : RPCModel, camera (with ``frame``), GroundToImage or callable
        See `as_ground_to_image`.
    frame : factors.LocalFrame, optional
        The local ENU frame of a rigorous camera.
    image_size : (n_cols, n_rows), optional
        Image size, pixels; the grid spans (0, n_cols - 1) x (0, n_rows - 1).
    image_box : (col_min, col_max, row_min, row_max), optional
        Pixels; instead of ``image_size``. Default: the sensor's (see
        `as_ground_to_image`).
    h_range_m : (h_min, h_max), optional
        Metres above the ellipsoid, spanned by the layers; default: the
        sensor's.
    n_layers : int
        Elevation layers, equally spaced over ``h_range_m`` (1: the mid
        height, a degenerate flat plane).
    grid : int or (n_cols_grid, n_rows_grid)
        Image grid per layer, nodes from edge to edge of the box (>= 2).
    order : {1, 2, 3}
    same_denominator : bool
        Common denominator for row and col (then one joint system). The DLT
        is ``order=1, same_denominator=True``.
    method : {"direct", "iterative"}
        See the module docstring.
    regularization : None, "gcv", "lcurve" or float
        Tikhonov lambda or its rule, see `tikhonov_solve`.
    check_grid : None, False or (n_xy, n_heights)
        Independent check points, localised and projected like the control
        points, at the centres of an n_xy x n_xy division of the box and at
        n_heights heights at the centres of equal divisions of the height
        range. None (default): (grid - 1) cells, i.e. mid-way between the
        fitting nodes, at heights mid-way between the layers. False: none.
    rank_rtol : float
        Relative singular-value tolerance of the rank test on the
        column-scaled design (dimensionless). The default 1e-14 flags exact
        dependencies (zero columns, as on a flat plane, give singular values
        of 0, and rounding leaves about 1e-16) and passes the
        ill-conditioned but determined cubic forms (smallest relative
        singular values down to about 2e-12 for the sensors of the tests).
    on_rank_deficient : {"raise", "flag"}
        Raise `RankDeficiencyError` naming the undetermined terms, or return
        a result with ``rank_deficient=True`` holding the minimum-norm fit.
    iter_tol : float
        "iterative": stop when the coefficients stop changing in effect: the
        fitted rational functions at the control points change by at most
        this between iterates (normalised image units; 1e-12 is 1e-8 px for
        an image scale of 10^4 px). The coefficients themselves are not
        compared: along the ill-conditioned directions of the cubic forms
        they wander at the 1e-6 level without changing the model.
    max_iter : int
        "iterative": cap on re-weighted solutions.

    Returns
    -------
    RPCFitResult

    Raises
    ------
    RankDeficiencyError
        (a ValueError) When the control points do not determine the form,
        e.g. a single elevation layer, listing the terms per polynomial
        (`factors.rpc.TERM_NAMES`) and carrying the null directions.
    ValueError
        For invalid options, or a sensor without image size or height range
        and none given.

    Notes
    -----
    Tao and Hu (2001), section "Terrain-independent computation": the grid
    of image points is intersected with the elevation layers by the sensor's
    image-to-ground; the RPC's normalisation comes from the grid.
    """
    order, method, regularization, max_iter = _common_options(order, method, regularization, on_rank_deficient,
                                                              iter_tol, max_iter)
    adapter, pts, check = _grids(sensor, frame, image_size, image_box, h_range_m, n_layers, grid, check_grid)
    return _fit_to_points(pts, check, order=order, same_denominator=same_denominator, method=method,
                          regularization=regularization, rank_rtol=rank_rtol, iter_tol=iter_tol,
                          max_iter=max_iter, on_rank_deficient=on_rank_deficient,
                          context=_FLAT_HINT if np.ptp(pts.h_m) == 0 else "",
                          message=f"virtual control points: {adapter.source}")


def min_control_points(order: int = 3, same_denominator: bool = False) -> int:
    """Fewest control points that can determine an RPC form.

    Each point gives one equation per image coordinate. With separate
    denominators each coordinate is its own system of n_terms + n_terms - 1
    unknowns (39 for the cubic, 19 quadratic, 7 linear); with a common
    denominator the joint system has 3 n_terms - 1 unknowns and two
    equations per point, so ceil((3 n_terms - 1) / 2) points (30, 15, 6; 6
    for the 11-parameter DLT).
    """
    k = n_terms(_order(order))
    return (3 * k) // 2 if same_denominator else 2 * k - 1


def fit_rpc_to_gcps(
    lon_deg,
    lat_deg,
    h_m,
    col,
    row,
    *,
    order: int = 3,
    same_denominator: bool = False,
    method: str = "direct",
    regularization=None,
    lower_order_if_needed: bool = False,
    check=None,
    rank_rtol: float = 1e-14,
    on_rank_deficient: str = "raise",
    iter_tol: float = 1e-12,
    max_iter: int = 20,
) -> RPCFitResult:
    """Terrain-dependent RPC fitting to ground control points.

    Parameters
    ----------
    lon_deg, lat_deg : (N,) array_like
        Degrees (WGS84).
    h_m : (N,) array_like
        Metres above the WGS84 ellipsoid.
    col, row : (N,) array_like
        Measured image coordinates, pixels.
    order, same_denominator, method, regularization, rank_rtol,
    on_rank_deficient, iter_tol, max_iter
        As in `fit_rpc`.
    lower_order_if_needed : bool
        With fewer points than `min_control_points` for ``order``, use the
        highest order that they determine (same denominator form) instead of
        raising; the result's ``order_lowered_from`` and ``message`` say so.
    check : tuple of 5 arrays, optional
        Independent check points (lon_deg, lat_deg, h_m, col, row).

    Returns
    -------
    RPCFitResult

    Raises
    ------
    ValueError
        Fewer points than the minimum for the form (naming it), or fewer than
        the first-order minimum with ``lower_order_if_needed``; inputs of
        different lengths or not finite.
    RankDeficiencyError
        As `fit_rpc` (e.g. all points at one height).
    """
    order, method, regularization, max_iter = _common_options(order, method, regularization, on_rank_deficient,
                                                              iter_tol, max_iter)
    arrs = [_flat(n, v) for n, v in zip(("lon_deg", "lat_deg", "h_m", "col", "row"), (lon_deg, lat_deg, h_m, col, row))]
    n = arrs[0].size
    if any(a.size != n for a in arrs):
        raise ValueError(f"`lon_deg`, `lat_deg`, `h_m`, `col`, `row` must have the same length, got "
                         f"{[a.size for a in arrs]}")
    pts = ControlPoints(*arrs)
    chk = None
    if check is not None:
        c = [_flat(f"check[{i}]", v) for i, v in enumerate(check)]
        if len(c) != 5 or any(a.size != c[0].size for a in c):
            raise ValueError("`check` must be 5 arrays of one length (lon_deg, lat_deg, h_m, col, row)")
        chk = ControlPoints(*c)
    need = min_control_points(order, same_denominator)
    lowered, message = None, ""
    if n < need:
        form = f"order {order} with {'a common denominator' if same_denominator else 'separate denominators'}"
        if not lower_order_if_needed:
            raise ValueError(f"`lon_deg` etc. hold {n} control points; an RPC of {form} needs at least {need} "
                             f"(one per free coefficient per image coordinate); pass lower_order_if_needed=True "
                             f"to fit a lower order")
        fits = [o for o in range(order - 1, 0, -1) if min_control_points(o, same_denominator) <= n]
        if not fits:
            raise ValueError(f"`lon_deg` etc. hold {n} control points; even first order needs "
                             f"{min_control_points(1, same_denominator)}")
        lowered, order = order, fits[0]
        message = (f"order lowered from {lowered} to {order}: {n} control points, {form} needs {need}")
    return _fit_to_points(pts, chk, order=order, same_denominator=same_denominator, method=method,
                          regularization=regularization, rank_rtol=rank_rtol, iter_tol=iter_tol,
                          max_iter=max_iter, on_rank_deficient=on_rank_deficient,
                          context=_FLAT_HINT if np.ptp(pts.h_m) == 0 else "",
                          order_lowered_from=lowered, message=message)


def _ground_error_m(inv: RPCInverse, pts: ControlPoints | None):
    from factors.geodesy import metres_per_degree

    if pts is None or pts.n == 0:
        return float("nan"), float("nan")
    lon, lat = inv.localize(pts.col, pts.row, pts.h_m)
    mx, my = metres_per_degree(pts.lat_deg, pts.h_m)
    e = np.hypot((lon - pts.lon_deg) * mx, (lat - pts.lat_deg) * my)
    if not np.all(np.isfinite(e)):
        return float("inf"), float("inf")
    return float(np.sqrt(np.mean(e**2))), float(np.max(e))


def fit_inverse_rpc(
    sensor,
    frame=None,
    *,
    image_size=None,
    image_box=None,
    h_range_m=None,
    n_layers: int = 5,
    grid=10,
    order: int = 3,
    same_denominator: bool = False,
    method: str = "direct",
    regularization=None,
    check_grid=None,
    rank_rtol: float = 1e-14,
    on_rank_deficient: str = "raise",
    iter_tol: float = 1e-12,
    max_iter: int = 20,
    full_output: bool = False,
):
    """Fit the downward rational function: image and height to ground (`RPCInverse`).

    lon = long_off + long_scale Nlon(c, r, H) / Dlon(c, r, H) and lat
    likewise, with the normalised col c in the role of L, the normalised row
    r in the role of P and the normalised height H (Di, Ma and Li 2003, eq.
    7), fitted on the same virtual control points as `fit_rpc` and by the
    same linearised least squares, with lon and lat as the targets.

    Parameters
    ----------
    sensor, frame, image_size, image_box, h_range_m, n_layers, grid, order,
    same_denominator, method, regularization, check_grid, rank_rtol,
    on_rank_deficient, iter_tol, max_iter
        As in `fit_rpc` (``on_rank_deficient="flag"`` only reports through
        the full output's message).
    full_output : bool
        Return an `RPCInverseFitResult` (errors in metres) instead of the
        `RPCInverse`.

    Returns
    -------
    RPCInverse or RPCInverseFitResult

    Raises
    ------
    RankDeficiencyError, ValueError
        As `fit_rpc`.
    """
    order, method, regularization, max_iter = _common_options(order, method, regularization, on_rank_deficient,
                                                              iter_tol, max_iter)
    adapter, pts, check = _grids(sensor, frame, image_size, image_box, h_range_m, n_layers, grid, check_grid)
    norm = [_normalisation(v) for v in (pts.lon_deg, pts.lat_deg, pts.h_m, pts.col, pts.row)]
    (lo, ls), (la, las), (ho, hs), (co, cs), (ro, rs) = norm
    T = rpc_terms((pts.col - co) / cs, (pts.row - ro) / rs, (pts.h_m - ho) / hs)
    y = np.stack([(pts.lon_deg - lo) / ls, (pts.lat_deg - la) / las], axis=1)
    sol = _fit_rational(T, y, order=order, same_den=same_denominator, method=method, regularization=regularization,
                        rank_rtol=rank_rtol, iter_tol=iter_tol, max_iter=max_iter,
                        on_rank_deficient=on_rank_deficient, out_names=("lon", "lat"),
                        context="(Terms in L, P, H mean normalised col, row, height here.) "
                        + (_FLAT_HINT if np.ptp(pts.h_m) == 0 else ""))
    c = sol.coeffs
    inv = RPCInverse(samp_off=co, samp_scale=cs, line_off=ro, line_scale=rs, long_off=lo, long_scale=ls,
                     lat_off=la, lat_scale=las, height_off=ho, height_scale=hs, lon_num_coeff=c[0],
                     lon_den_coeff=c[1], lat_num_coeff=c[2], lat_den_coeff=c[3])
    if not full_output:
        return inv
    rms_f, max_f = _ground_error_m(inv, pts)
    rms_c, max_c = _ground_error_m(inv, check)
    msgs = [f"virtual control points: {adapter.source}"]
    if sol.undetermined:
        msgs.append(f"rank deficient, minimum-norm solution; undetermined terms: {sol.description}")
    return RPCInverseFitResult(
        inverse=inv, order=order, same_denominator=bool(same_denominator), method=method, n_points=pts.n,
        n_check=0 if check is None else check.n, rms_fit_m=rms_f, max_fit_m=max_f, rms_check_m=rms_c,
        max_check_m=max_c, systems=sol.systems,
        condition_number=sol.conditions, regularization_weight=sol.lambdas, iterations=sol.iterations,
        converged=sol.converged, message="; ".join(msgs),
    )




def regenerate_rpc(sensor, *, h_range_m=None, n_layers: int = 7, grid: int = 15, order: int = 3):
    """A vendor-style RPC fitted to any `factors.sensors.Sensor` (Tao and Hu, terrain-independent).

    For GDAL users of an adjusted rigorous model, and for RPC compensations
    that do not fold exactly into the RPC.

    Parameters
    ----------
    sensor : Sensor
        At the parameters to reproduce.
    h_range_m : (h_min, h_max), optional
        Metres above the ellipsoid spanned by the layers; default the sensor's
        ``height_range_m`` (required when it has none).
    n_layers, grid, order
        Elevation layers, image grid per layer, RPC order (`fit_rpc`).

    Returns
    -------
    model : RPCModel
    rms_check_px : float
        RMS on the check grid midway between the fit's nodes, pixels.
    """
    hr = h_range_m if h_range_m is not None else getattr(sensor, "height_range_m", None)
    if hr is None:
        raise ValueError(f"`h_range_m` is required for a {sensor.kind} sensor (it has no height range of its own)")
    frame = sensor.frame

    def project(lon, lat, h):
        shape = np.shape(lon)
        pr = sensor.project(frame.geodetic2enu(np.ravel(lon), np.ravel(lat), np.ravel(h)).reshape(-1, 3))
        return pr.col.reshape(shape), pr.row.reshape(shape)

    def localize(col, row, h):
        shape = np.shape(col)
        p, status = sensor.localize(np.ravel(col), np.ravel(row), np.broadcast_to(h, shape).ravel())
        if np.any(status != 0):
            raise ValueError(f"the {sensor.kind} sensor cannot localise {int(np.sum(status != 0))} grid node(s)")
        lon, lat, _ = frame.enu2geodetic(p)
        return lon.reshape(shape), lat.reshape(shape)

    g2i = as_ground_to_image(project, localize=localize, image_box=tuple(sensor.image_box),
                             h_range_m=tuple(float(x) for x in hr))
    fit = fit_rpc(g2i, n_layers=n_layers, grid=grid, order=order)
    return fit.model, float(fit.rms_check_px)
