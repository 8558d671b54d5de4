"""Pushbroom (linear array) camera with polynomial exterior orientation.

A linear array of ``n_cols`` detectors is swept over the scene; line ``row``
is exposed at time ``t(row)`` and the exterior orientation (EO: projection
centre and omega-phi-kappa attitude) is a polynomial in time. Everything is in
a local east-north-up frame in metres owned by the caller: this module knows
nothing of geodesy or GTSAM.

Conventions
-----------
=================  ==========================================================
object space       local east-north-up (ENU) frame, metres; points (..., 3)
time               t in seconds from the centre line:
                   ``t = (row - centre_row) * line_period_s``
image              (col, row) pixels; row = line (time), col = detector index;
                   (0, 0) is the centre of the top-left pixel
image space        x along track (the flight direction), y across track, z
                   towards the viewer (`factors.rotations`); millimetres
detector y         ``y_mm = (col - (n_cols - 1) / 2) * pixel_size_mm``: y
                   increases with col, 0 at the middle of the array
detector x         ``x_det(y) = x_offset_mm + curvature_per_mm * y**2`` (mm),
                   the along-track position of the detector at y
rotation           ``p_img = M (X - Xs)``, ``M = opk_matrix(omega, phi,
                   kappa)``; angles in radians
EO elements        (X_m, Y_m, Z_m, omega_rad, phi_rad, kappa_rad), each
                   ``e(t) = sum_k coeffs[:, k] t**k``; coefficient k of an
                   element in metres (radians) per second**k
EO vector          ``coeffs.ravel()``: element-major, then power
                   (X_m*t^0, X_m*t^1, ..., kappa_rad*t^(K-1)); 6K entries
IO vector          `IO_PARAMS` = (f_mm, y0_mm, x_offset_mm, curvature_per_mm)
=================  ==========================================================

The model (Di, Ma and Li 2003; Poli 2005): with the EO at time t,

.. math::

    p = M(t) (X - X_s(t)),\\quad
    x(t) = -f \\frac{p_0}{p_2},\\quad y(t) = y_0 - f \\frac{p_1}{p_2},

a ground point X is imaged on the line exposed at the time t* where the
along-track coordinate reaches the detector line (the *line condition*)

.. math::

    g(t^*) = x(t^*) - x_{det}(y(t^*)) = 0,

and then ``row = centre_row + t* / line_period_s`` and
``col = (n_cols - 1) / 2 + y(t*) / pixel_size_mm``. The detector y is the
across-track image coordinate y itself (the principal point sits at y0 on the
array), so the ray of detector y is ``(x_det(y), y - y0, -f)`` in image space.

References
----------
Di, K., Ma, R. and Li, R. (2003), "Rational functions and potential for
rigorous sensor model recovery", PE&RS 69(1): collinearity with polynomial EO,
the 18 exterior parameters (quadratic in time) of the satellite pushbroom.
de Venecia, K. J., Paderes, F. and Walker, A. S. (2006), "Rigorous sensor
modeling and triangulation for OrbView-3", ASPRS annual conference.
Poli, D. (2005), "Modelling of spaceborne linear array sensors", PhD thesis,
ETH Zurich, ch. 4 (the time of imaging of a ground point from the along-track
collinearity condition).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numba
import numpy as np

from . import _pushbroom_kernels as _k
from .line_time import solve_line_time
from .rotations import opk_matrix, opk_matrix_derivatives

__all__ = [
    "IO_PARAMS",
    "EO_ELEMENTS",
    "PUSHBROOM_STATUS",
    "LinearArrayIO",
    "PolynomialEO",
    "PushbroomCamera",
    "PushbroomProjection",
    "PushbroomJacobians",
    "PushbroomLocalization",
    "PushbroomError",
]

IO_PARAMS: tuple[str, ...] = ("f_mm", "y0_mm", "x_offset_mm", "curvature_per_mm")
"""Interior orientation parameters, in IO-vector order (mm, mm, mm, 1/mm)."""

EO_ELEMENTS: tuple[str, ...] = ("X_m", "Y_m", "Z_m", "omega_rad", "phi_rad", "kappa_rad")
"""The six exterior orientation elements, in EO-vector order."""

PUSHBROOM_STATUS: dict[int, str] = {
    0: "ok",
    1: "outside the image's time range: no line sees the point",
    2: "behind the sensor",
    3: "time solver did not converge (non-finite values)",
    4: "ray parallel to the plane",
    5: "ray points away from the plane",
}
"""Meaning of the per-point status codes of `PushbroomCamera.project` and `.localize`."""


PARALLEL_MIN_POINTS = 20_000
"""Batches of at least this many points run the compiled projection on all numba threads (when there
are more than one); smaller ones run serially: a parallel launch costs milliseconds on a loaded machine."""


class PushbroomError(RuntimeError):
    """Some points could not be projected or localised.

    Attributes
    ----------
    indices : ndarray of int
        Flat indices (C order over the broadcast input shape) of the points.
    status : ndarray of int
        Their status codes (`PUSHBROOM_STATUS`).
    """

    def __init__(self, message, indices, status):
        super().__init__(message)
        self.indices = indices
        self.status = status


@dataclass(frozen=True)
class PushbroomProjection:
    """Per-point outcome of `PushbroomCamera.project` with ``full_output=True``.

    Attributes
    ----------
    col, row : ndarray
        Pixels (input shape); NaN where ``status != 0``.
    t_s : ndarray
        Time of imaging t*, seconds from the centre line; NaN where failed.
    status : ndarray of int
        Codes of `PUSHBROOM_STATUS` (0, 1, 2 or 3).
    iterations : ndarray of int
        Newton iterations, plus safeguarded-Newton iterations of the fallback.
    """

    col: np.ndarray
    row: np.ndarray
    t_s: np.ndarray
    status: np.ndarray
    iterations: np.ndarray


@dataclass(frozen=True)
class PushbroomJacobians:
    """Per-point outcome of `PushbroomCamera.project_jacobians` with ``full_output=True``.

    Attributes
    ----------
    col, row, t_s, status, iterations : ndarray
        As `PushbroomProjection` (input shape ``S``).
    J_point, J_eo, J_io, J_line_period : ndarray
        As the Jacobians returned by `PushbroomCamera.project_jacobians`
        (``S + (2, 3)``, ``S + (2, 6K)``, ``S + (2, 4)``, ``S + (2,)``); NaN
        where ``status != 0``.
    """

    col: np.ndarray
    row: np.ndarray
    t_s: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    J_point: np.ndarray
    J_eo: np.ndarray
    J_io: np.ndarray
    J_line_period: np.ndarray


@dataclass(frozen=True)
class PushbroomLocalization:
    """Per-point outcome of `PushbroomCamera.localize` with ``full_output=True``.

    Attributes
    ----------
    p_m : (..., 3) ndarray
        Local-frame point, metres; NaN where ``status != 0``.
    status : ndarray of int
        Codes of `PUSHBROOM_STATUS` (0, 4 or 5).
    """

    p_m: np.ndarray
    status: np.ndarray


def _finite(name, value, *, positive=False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise ValueError(f"`{name}` must be finite, got {v}")
    if positive and not v > 0:
        raise ValueError(f"`{name}` must be > 0, got {v}")
    return v


def _count(name, value) -> int:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be an integer, got {value!r}") from exc
    if isinstance(value, bool) or not v.is_integer() or v < 1:
        raise ValueError(f"`{name}` must be an integer >= 1, got {value!r}")
    return int(value)


def _as_vector(name, value, n) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.shape != (n,):
        raise ValueError(f"`{name}` must have shape ({n},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"`{name}` has non-finite entries at {np.flatnonzero(~np.isfinite(v)).tolist()}")
    return v


def _as_points(name, value) -> np.ndarray:
    p = np.asarray(value, dtype=float)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"`{name}` must have shape (..., 3), got {p.shape}")
    if np.isfinite(p).all():
        return p
    bad = ~np.all(np.isfinite(p.reshape(-1, 3)), axis=1)
    if bad.any():
        raise ValueError(f"`{name}` has non-finite points at flat indices {np.flatnonzero(bad)[:10].tolist()}")
    return p


@dataclass(frozen=True)
class LinearArrayIO:
    """Interior orientation of a linear array.

    Parameters
    ----------
    f_mm : float
        Focal length, mm (> 0).
    y0_mm : float
        Principal point across the array (detector y of the principal point), mm.
    pixel_size_mm : float
        Detector pitch, mm (> 0).
    n_cols : int
        Number of detectors.
    x_offset_mm : float
        Along-track offset of the detector line from the principal point, mm.
    curvature_per_mm : float
        Curvature of the detector line, 1/mm:
        ``x_det(y) = x_offset_mm + curvature_per_mm * y**2``.

    Notes
    -----
    Detector ``col`` sits at ``y_mm = (col - (n_cols - 1) / 2) * pixel_size_mm``
    (y increases with col) and ``x_det(y_mm)`` along track.
    """

    f_mm: float
    y0_mm: float
    pixel_size_mm: float
    n_cols: int
    x_offset_mm: float = 0.0
    curvature_per_mm: float = 0.0

    def __post_init__(self):
        for name in ("f_mm", "pixel_size_mm"):
            object.__setattr__(self, name, _finite(name, getattr(self, name), positive=True))
        for name in ("y0_mm", "x_offset_mm", "curvature_per_mm"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        object.__setattr__(self, "n_cols", _count("n_cols", self.n_cols))

    @property
    def centre_col(self) -> float:
        """Col of the middle of the array (y_mm = 0), pixels."""
        return 0.5 * (self.n_cols - 1)

    def col_to_y_mm(self, col):
        """Detector y in mm of (fractional) column ``col``."""
        return (np.asarray(col, dtype=float) - self.centre_col) * self.pixel_size_mm

    def y_mm_to_col(self, y_mm):
        """Column (pixels) of detector y ``y_mm`` (mm)."""
        return self.centre_col + np.asarray(y_mm, dtype=float) / self.pixel_size_mm

    def x_det_mm(self, y_mm):
        """Along-track position x_det(y) of the detector line, mm."""
        y = np.asarray(y_mm, dtype=float)
        return self.x_offset_mm + self.curvature_per_mm * y * y

    def vector(self) -> np.ndarray:
        """The IO vector (4,) in `IO_PARAMS` order."""
        return np.array([getattr(self, n) for n in IO_PARAMS])

    def with_vector(self, v) -> "LinearArrayIO":
        """A copy with the `IO_PARAMS` set from ``v`` (4,)."""
        v = _as_vector("v", v, len(IO_PARAMS))
        return dataclasses.replace(self, **dict(zip(IO_PARAMS, v.tolist())))


@dataclass(frozen=True, eq=False)
class PolynomialEO:
    """Exterior orientation as polynomials in time.

    Parameters
    ----------
    coeffs : (6, K) array_like
        Row j is element `EO_ELEMENTS` [j]; column k the coefficient of t**k
        (metres or radians per second**k), t in seconds from the centre line.
        K = order + 1 >= 1.

    Notes
    -----
    ``e_j(t) = sum_k coeffs[j, k] t**k``. The EO vector is ``coeffs.ravel()``
    (element-major, then power); `parameter_names` names its entries.
    """

    coeffs: np.ndarray

    def __post_init__(self):
        c = np.array(self.coeffs, dtype=float)
        if c.ndim != 2 or c.shape[0] != 6 or c.shape[1] < 1:
            raise ValueError(f"`coeffs` must have shape (6, K) with K >= 1, got {c.shape}")
        if not np.all(np.isfinite(c)):
            bad = np.argwhere(~np.isfinite(c))
            raise ValueError(f"`coeffs` has non-finite entries at (element, power) {bad[:10].tolist()}")
        c.setflags(write=False)
        object.__setattr__(self, "coeffs", c)

    @classmethod
    def from_state(
        cls,
        position_m,
        opk_rad,
        velocity_m_s=(0.0, 0.0, 0.0),
        opk_rate_rad_s=(0.0, 0.0, 0.0),
        acceleration_m_s2=(0.0, 0.0, 0.0),
        opk_acceleration_rad_s2=(0.0, 0.0, 0.0),
        *,
        order: int = 2,
    ) -> "PolynomialEO":
        """EO from the state at t = 0 (quadratic by default: 18 parameters).

        Parameters
        ----------
        position_m : (3,) array_like
            Projection centre at t = 0, local frame, metres.
        opk_rad : (3,) array_like
            (omega, phi, kappa) at t = 0, radians.
        velocity_m_s, opk_rate_rad_s : (3,) array_like
            First time derivatives at t = 0 (m/s, rad/s).
        acceleration_m_s2, opk_acceleration_rad_s2 : (3,) array_like
            Second time derivatives at t = 0 (m/s^2, rad/s^2); the t**2
            coefficient is half of them.
        order : int
            Polynomial order (K = order + 1); higher coefficients are zero.

        Raises
        ------
        ValueError
            If a non-zero derivative does not fit in the order.
        """
        order = int(order)
        if order < 0:
            raise ValueError(f"`order` must be >= 0, got {order}")
        terms = [
            (np.r_[_as_vector("position_m", position_m, 3), _as_vector("opk_rad", opk_rad, 3)], 1.0),
            (np.r_[_as_vector("velocity_m_s", velocity_m_s, 3), _as_vector("opk_rate_rad_s", opk_rate_rad_s, 3)], 1.0),
            (
                np.r_[
                    _as_vector("acceleration_m_s2", acceleration_m_s2, 3),
                    _as_vector("opk_acceleration_rad_s2", opk_acceleration_rad_s2, 3),
                ],
                0.5,
            ),
        ]
        c = np.zeros((6, order + 1))
        for k, (v, scale) in enumerate(terms):
            if k <= order:
                c[:, k] = scale * v
            elif np.any(v != 0):
                raise ValueError(f"derivatives of order {k} are non-zero but `order` is {order}")
        return cls(c)

    @property
    def n_terms(self) -> int:
        """K, the number of coefficients per element."""
        return self.coeffs.shape[1]

    @property
    def order(self) -> int:
        """Polynomial order K - 1."""
        return self.n_terms - 1

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Names of the EO vector entries, e.g. ``"Y_m*t^1"`` (m/s)."""
        return tuple(f"{e}*t^{k}" for e in EO_ELEMENTS for k in range(self.n_terms))

    def vector(self) -> np.ndarray:
        """The EO vector (6K,), ``coeffs.ravel()``."""
        return self.coeffs.ravel().copy()

    def with_vector(self, v) -> "PolynomialEO":
        """A copy with coefficients from the EO vector ``v`` (6K,)."""
        return PolynomialEO(_as_vector("v", v, self.coeffs.size).reshape(self.coeffs.shape))

    def basis(self, t_s, nu: int = 0) -> np.ndarray:
        """d^nu/dt^nu of the powers (1, t, ..., t^(K-1)), shape (..., K)."""
        t = np.asarray(t_s, dtype=float)[..., None]
        k = np.arange(self.n_terms)
        fall = np.ones(self.n_terms)
        for i in range(int(nu)):
            fall = fall * (k - i)
        pw = np.maximum(k - int(nu), 0)
        return np.where(k >= nu, fall * t**pw, 0.0)

    def elements(self, t_s, nu: int = 0) -> np.ndarray:
        """The six elements (or their nu-th time derivatives) at ``t_s``, shape (..., 6)."""
        return self.basis(t_s, nu) @ self.coeffs.T

    def at(self, t_s):
        """Projection centre (..., 3) in metres and (omega, phi, kappa) (..., 3) in radians at ``t_s`` (s)."""
        e = self.elements(t_s)
        return e[..., :3], e[..., 3:]

    def rates(self, t_s):
        """Velocity (..., 3) in m/s and (omega, phi, kappa) rates (..., 3) in rad/s at ``t_s`` (s)."""
        e = self.elements(t_s, 1)
        return e[..., :3], e[..., 3:]

    def accelerations(self, t_s):
        """Acceleration (..., 3) in m/s^2 and angular accelerations (..., 3) in rad/s^2 at ``t_s`` (s)."""
        e = self.elements(t_s, 2)
        return e[..., :3], e[..., 3:]


@dataclass(frozen=True)
class _LineState:
    """Collinearity at time t for N points (flat)."""

    B: np.ndarray  # (N, K) powers of t
    M: np.ndarray  # (N, 3, 3)
    dM: tuple  # 3 x (N, 3, 3): dM/domega, dM/dphi, dM/dkappa
    d: np.ndarray  # (N, 3) X - Xs, m
    p: np.ndarray  # (N, 3) image-space vector, m
    x: np.ndarray  # (N,) mm
    y: np.ndarray  # (N,) mm (detector y)
    xdot: np.ndarray  # (N,) mm/s
    ydot: np.ndarray  # (N,) mm/s
    g: np.ndarray  # (N,) line condition, mm
    gdot: np.ndarray  # (N,) mm/s


@dataclass(frozen=True, eq=False)
class PushbroomCamera:
    """A pushbroom camera: linear-array IO, polynomial EO and line timing.

    Parameters
    ----------
    io : LinearArrayIO
    eo : PolynomialEO
    line_period_s : float
        Time between lines, seconds (> 0).
    n_rows : int
        Number of lines of the image.
    centre_row : float or None
        The line exposed at t = 0, pixels; None (default) for ``(n_rows - 1) / 2``.

    Notes
    -----
    ``t(row) = (row - centre_row) * line_period_s``. The image covers the
    times of rows -0.5 to n_rows - 0.5 (`time_range_s`); `project` reports
    points imaged outside it (widened by ``margin_rows``).

    Image x must point along the flight for the line condition to pick a
    time: for a platform flying north (+Y) take kappa near +90 deg (image x
    north, y west) or -90 deg flying south. With kappa = 0 and a northward
    flight, x does not change with time and `project` reports every point as
    seen by no line.
    """

    io: LinearArrayIO
    eo: PolynomialEO
    line_period_s: float
    n_rows: int
    centre_row: float | None = None

    def __post_init__(self):
        if not isinstance(self.io, LinearArrayIO):
            raise TypeError(f"`io` must be a LinearArrayIO, got {type(self.io).__name__}")
        if not isinstance(self.eo, PolynomialEO):
            raise TypeError(f"`eo` must be a PolynomialEO, got {type(self.eo).__name__}")
        object.__setattr__(self, "line_period_s", _finite("line_period_s", self.line_period_s, positive=True))
        object.__setattr__(self, "n_rows", _count("n_rows", self.n_rows))
        c = 0.5 * (self.n_rows - 1) if self.centre_row is None else _finite("centre_row", self.centre_row)
        object.__setattr__(self, "centre_row", float(c))

    # ---- timing ----------------------------------------------------------
    def row_to_t_s(self, row):
        """Time (s from the centre line) of line ``row`` (pixels)."""
        return (np.asarray(row, dtype=float) - self.centre_row) * self.line_period_s

    def t_s_to_row(self, t_s):
        """Line (pixels) exposed at time ``t_s`` (s from the centre line)."""
        return self.centre_row + np.asarray(t_s, dtype=float) / self.line_period_s

    @property
    def time_range_s(self) -> tuple[float, float]:
        """Times of the outer edges of the first and last line (rows -0.5, n_rows - 0.5), s."""
        return float(self.row_to_t_s(-0.5)), float(self.row_to_t_s(self.n_rows - 0.5))

    # ---- parameter vectors ------------------------------------------------
    def with_eo_vector(self, v) -> "PushbroomCamera":
        """A copy with the EO vector (6K,) replaced."""
        return dataclasses.replace(self, eo=self.eo.with_vector(v))

    def with_io_vector(self, v) -> "PushbroomCamera":
        """A copy with the IO vector (4,) (`IO_PARAMS`) replaced."""
        return dataclasses.replace(self, io=self.io.with_vector(v))

    # ---- the line condition -----------------------------------------------
    def _state(self, t, X) -> _LineState:
        """Collinearity and the line condition at times t (N,) for points X (N, 3)."""
        io, C = self.io, self.eo.coeffs
        B = self.eo.basis(t)
        E = B @ C.T
        Ed = self.eo.basis(t, 1) @ C.T
        M, dMo, dMp, dMk = opk_matrix_derivatives(E[:, 3], E[:, 4], E[:, 5])
        d = X - E[:, :3]
        p = np.einsum("nij,nj->ni", M, d)
        Mdot = dMo * Ed[:, 3, None, None] + dMp * Ed[:, 4, None, None] + dMk * Ed[:, 5, None, None]
        pdot = np.einsum("nij,nj->ni", Mdot, d) - np.einsum("nij,nj->ni", M, Ed[:, :3])
        f = io.f_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            x = -f * p[:, 0] / p[:, 2]
            y = io.y0_mm - f * p[:, 1] / p[:, 2]
            xdot = -f * (pdot[:, 0] * p[:, 2] - p[:, 0] * pdot[:, 2]) / p[:, 2] ** 2
            ydot = -f * (pdot[:, 1] * p[:, 2] - p[:, 1] * pdot[:, 2]) / p[:, 2] ** 2
        c = io.curvature_per_mm
        g = x - (io.x_offset_mm + c * y * y)
        gdot = xdot - 2.0 * c * y * ydot
        return _LineState(B, M, (dMo, dMp, dMk), d, p, x, y, xdot, ydot, g, gdot)

    def _g_p2(self, t, X):
        """Line condition g (mm) and p_img[2] (m) only, for the bracketing scan."""
        io, C = self.io, self.eo.coeffs
        E = self.eo.basis(t) @ C.T
        M = opk_matrix(E[:, 3], E[:, 4], E[:, 5])
        p = np.einsum("nij,nj->ni", M, X - E[:, :3])
        with np.errstate(divide="ignore", invalid="ignore"):
            x = -io.f_mm * p[:, 0] / p[:, 2]
            y = io.y0_mm - io.f_mm * p[:, 1] / p[:, 2]
        return x - io.x_det_mm(y), p[:, 2]

    def _window(self, tol_px, max_iter, margin_rows, n_scan):
        """Validated solver options: (lo, hi, tol_t) seconds."""
        if not (tol_px > 0 and np.isfinite(tol_px)):
            raise ValueError(f"`tol_px` must be a positive number of lines, got {tol_px}")
        if int(max_iter) < 1:
            raise ValueError(f"`max_iter` must be >= 1, got {max_iter}")
        if not (margin_rows >= 0 and np.isfinite(margin_rows)):
            raise ValueError(f"`margin_rows` must be a finite number >= 0, got {margin_rows}")
        if int(n_scan) < 1:
            raise ValueError(f"`n_scan` must be >= 1, got {n_scan}")
        lo = float(self.row_to_t_s(-0.5 - margin_rows))
        hi = float(self.row_to_t_s(self.n_rows - 0.5 + margin_rows))
        return lo, hi, tol_px * self.line_period_s

    def _solve_time(self, X, tol_px, max_iter, margin_rows, n_scan):
        """t* (N,), status (N,), iterations (N,) for points X (N, 3): the numpy reference solve."""
        lo, hi, tol_t = self._window(tol_px, max_iter, margin_rows, n_scan)

        def rate(tt, XX):
            st = self._state(tt, XX)
            return st.g, st.gdot

        return solve_line_time(rate, self._g_p2, X, lo, hi, tol_t, max_iter, n_scan)

    def _solve(self, p_m, tol_px, max_iter, margin_rows, n_scan):
        X = _as_points("p_m", p_m)
        shape = X.shape[:-1]
        Xf = X.reshape(-1, 3)
        t, status, its = self._solve_time(Xf, tol_px, max_iter, margin_rows, n_scan)
        return shape, Xf, t, status, its

    def _compiled(self, p_m, tol_px, max_iter, margin_rows, n_scan, jac):
        """The compiled path (`factors._pushbroom_kernels`) for points ``p_m`` (..., 3).

        Returns (shape, col, row, t, status, iterations, J_point, J_eo, J_io), flat (N, ...), with NaN
        where ``status != 0``; the Jacobians are None unless ``jac``.
        """
        X = np.ascontiguousarray(_as_points("p_m", p_m), dtype=float)
        shape = X.shape[:-1]
        X = X.reshape(-1, 3)
        lo, hi, tol_t = self._window(tol_px, max_iter, margin_rows, n_scan)
        ts = np.linspace(lo, hi, int(n_scan) + 1)
        # the reference's bisection budget, from the widest scan interval
        n_bisect = int(np.ceil(np.log2(max(float(np.max(np.diff(ts))), tol_t) / tol_t))) + 1
        io = self.io
        cam = np.array([io.f_mm, io.y0_mm, io.x_offset_mm, io.curvature_per_mm, io.pixel_size_mm, io.centre_col,
                        self.centre_row, self.line_period_s])
        C = np.ascontiguousarray(self.eo.coeffs, dtype=float)
        n, n_eo = X.shape[0], C.size
        col, row, t = np.empty(n), np.empty(n), np.empty(n)
        status, its = np.empty(n, np.int64), np.empty(n, np.int64)
        m = n if jac else 0
        J_point, J_eo, J_io = np.empty((m, 2, 3)), np.empty((m, 2, n_eo)), np.empty((m, 2, 4))
        parallel = n >= PARALLEL_MIN_POINTS and numba.get_num_threads() > 1
        kernel = _k.project_kernel_parallel if parallel else _k.project_kernel
        kernel(X, C, cam, lo, hi, tol_t, int(max_iter), ts, n_bisect, bool(jac), col, row, t, status, its,
               J_point, J_eo, J_io)
        if not jac:
            J_point = J_eo = J_io = None
        return shape, col, row, t, status, its, J_point, J_eo, J_io

    @staticmethod
    def _raise_failed(status, verb):
        idx = np.flatnonzero(status != 0)
        codes, counts = np.unique(status[idx], return_counts=True)
        why = "; ".join(f"{c} {PUSHBROOM_STATUS[int(k)]}" for k, c in zip(codes, counts))
        raise PushbroomError(
            f"{idx.size} of {status.size} point(s) not {verb} ({why}); first flat indices "
            f"{idx[:10].tolist()}. Pass full_output=True for per-point status.",
            idx,
            status[idx],
        )

    # ---- ground to image ---------------------------------------------------
    def project(
        self,
        p_m,
        *,
        tol_px: float = 1e-9,
        max_iter: int = 20,
        margin_rows: float = 0.0,
        n_scan: int = 32,
        full_output: bool = False,
    ):
        """Ground to image.

        Solves the line condition g(t*) = 0 for the time of imaging by Newton's
        method on t from the centre line (analytic dg/dt through the EO
        polynomials), all points at once. Points where Newton does not
        converge, runs out of the time window or lands behind the sensor go
        to a fallback: g and the depth p_img[2] are scanned at ``n_scan + 1``
        times over the window, and the first sign change of g in front of the
        sensor is refined by safeguarded Newton (bisection whenever a Newton
        step leaves the bracket). This is `factors.line_time.solve_line_time`
        run compiled point by point (`factors._pushbroom_kernels`);
        ``_reference_project`` is the vectorised numpy path.

        Parameters
        ----------
        p_m : (..., 3) array_like
            Points in the local ENU frame, metres; shape ``S + (3,)``.
        tol_px : float
            Convergence when the last time step is at most ``tol_px`` lines
            (pixels of row), or the fallback bracket is that narrow. The step
            is applied, so with Newton's quadratic convergence the result is
            accurate to the float64 floor (about 2e-10 px for a satellite at
            700 km with 1 m pixels); tolerances near that floor send points to
            the (slower) fallback.
        max_iter : int
            Cap on Newton iterations (and, plus the bisections needed to reach
            ``tol_px``, on the fallback's iterations).
        margin_rows : float
            Lines beyond the image's outer line edges (rows -0.5 and
            n_rows - 0.5) where a point is still accepted (the EO polynomial
            extrapolated), pixels >= 0.
        n_scan : int
            Intervals of the fallback's scan of the time window.
        full_output : bool
            If False, raise `PushbroomError` when any point is not imaged and
            return (col, row). If True return a `PushbroomProjection`.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels, (0, 0) = centre of the top-left pixel. Or a
            `PushbroomProjection` when ``full_output``. Columns outside
            [-0.5, n_cols - 0.5] (beyond the ends of the array) are returned
            as they are: the across-track coordinate is a closed form.

        Raises
        ------
        ValueError
            If ``p_m`` is not (..., 3) or has non-finite points, or a solver
            option is out of range.
        PushbroomError
            When ``full_output`` is False and some points are not imaged
            (status 1 outside the time range, 2 behind the sensor, 3 not
            converged), with their flat indices.
        """
        shape, col, row, t, status, its, *_ = self._compiled(p_m, tol_px, max_iter, margin_rows, n_scan, False)
        if full_output:
            return PushbroomProjection(
                col.reshape(shape), row.reshape(shape), t.reshape(shape), status.reshape(shape), its.reshape(shape)
            )
        if not (status == 0).all():
            self._raise_failed(status, "imaged")
        return col.reshape(shape), row.reshape(shape)

    def project_jacobians(
        self,
        p_m,
        *,
        tol_px: float = 1e-9,
        max_iter: int = 20,
        margin_rows: float = 0.0,
        n_scan: int = 32,
        full_output: bool = False,
    ):
        """Ground to image and the Jacobians of (col, row).

        Parameters
        ----------
        p_m : (..., 3) array_like
            Points in the local ENU frame, metres; shape ``S + (3,)``.
        tol_px, max_iter, margin_rows, n_scan
            As `project`.
        full_output : bool
            If False, raise `PushbroomError` when any point is not imaged. If
            True return a `PushbroomJacobians` (status per point, NaN pixels
            and Jacobian rows where it is not 0), in the same single solve.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels.
        J_point : (*S, 2, 3) ndarray
            d(col, row)/d(X, Y, Z), pixels per metre; row 0 col, row 1 row.
        J_eo : (*S, 2, 6K) ndarray
            d(col, row)/d(EO vector) (`PolynomialEO.parameter_names` order),
            pixels per (m s^-k) or per (rad s^-k).
        J_io : (*S, 2, 4) ndarray
            d(col, row)/d(`IO_PARAMS`): pixels per mm, per mm, per mm and
            pixels per (1/mm).
        J_line_period : (*S, 2) ndarray
            d(col, row)/d(line_period_s) with the EO (a function of time) held
            fixed: (0, -t*/T^2), pixels per second.

        Raises
        ------
        PushbroomError
            As `project` (full_output False).

        Notes
        -----
        The solve and the Jacobians run compiled, one point per loop body
        (`factors._pushbroom_kernels`), serially below `PARALLEL_MIN_POINTS`
        points; ``_reference_project_jacobians`` is the vectorised numpy
        version they are tested against.

        With g(t, theta) = x - x_det(y) the line condition and t* its root,
        the implicit function theorem gives

        .. math::

            \\frac{dt^*}{d\\theta} = -\\frac{\\partial g/\\partial\\theta}{\\partial g/\\partial t},\\quad
            \\frac{dy^*}{d\\theta} = \\frac{\\partial y}{\\partial\\theta} + \\dot y\\,\\frac{dt^*}{d\\theta},

        and ``d row = dt*/T``, ``d col = dy*/pixel_size_mm``. The partials go
        through p = M(t)(X - Xs(t)): dp/dX = M, dp/dXs = -M,
        dp/d(omega, phi, kappa) = dM (X - Xs), each EO coefficient of power k
        scaled by t*^k.
        """
        shape, col, row, t, status, its, J_point, J_eo, J_io = self._compiled(
            p_m, tol_px, max_iter, margin_rows, n_scan, True
        )
        if not full_output and not (status == 0).all():
            self._raise_failed(status, "imaged")
        J_T = np.stack([np.where(status == 0, 0.0, np.nan), -t / self.line_period_s**2], axis=-1)
        n_eo = self.eo.coeffs.size
        out = (
            col.reshape(shape),
            row.reshape(shape),
            J_point.reshape(shape + (2, 3)),
            J_eo.reshape(shape + (2, n_eo)),
            J_io.reshape(shape + (2, 4)),
            J_T.reshape(shape + (2,)),
        )
        if full_output:
            return PushbroomJacobians(*out[:2], t.reshape(shape), status.reshape(shape), its.reshape(shape), *out[2:])
        return out

    # ---- the numpy reference path (the implementation before the compiled kernels) ----------
    def _reference_project(self, p_m, *, tol_px=1e-9, max_iter=20, margin_rows=0.0, n_scan=32, full_output=False):
        """`project` by the vectorised numpy solve (`factors.line_time.solve_line_time`): the tests' and
        benchmark's reference for the compiled path."""
        shape, X, t, status, its = self._solve(p_m, tol_px, max_iter, margin_rows, n_scan)
        ok = status == 0
        col = np.full(t.shape, np.nan)
        if ok.any():
            s = self._state(t[ok], X[ok])
            col[ok] = self.io.y_mm_to_col(s.y)
        row = self.t_s_to_row(t)
        if full_output:
            return PushbroomProjection(
                col.reshape(shape), row.reshape(shape), t.reshape(shape), status.reshape(shape), its.reshape(shape)
            )
        if not ok.all():
            self._raise_failed(status, "imaged")
        return col.reshape(shape), row.reshape(shape)

    def _reference_project_jacobians(self, p_m, *, tol_px=1e-9, max_iter=20, margin_rows=0.0, n_scan=32):
        """`project_jacobians` in vectorised numpy (the reference for the compiled path)."""
        shape, X, t, status, _ = self._solve(p_m, tol_px, max_iter, margin_rows, n_scan)
        if not (status == 0).all():
            self._raise_failed(status, "imaged")
        io = self.io
        s = self._state(t, X)
        f, c = io.f_mm, io.curvature_per_mm
        p0, p1, p2 = s.p[:, 0], s.p[:, 1], s.p[:, 2]
        z = np.zeros_like(p2)
        # d(x, y)/dp, mm per m
        dx_dp = -f * np.stack([1.0 / p2, z, -p0 / p2**2], axis=-1)
        dy_dp = -f * np.stack([z, 1.0 / p2, -p1 / p2**2], axis=-1)
        dg_dp = dx_dp - 2.0 * c * s.y[:, None] * dy_dp

        # dp/d(element) at t*, (N, 3, 6)
        dp_de = np.concatenate(
            [-s.M] + [np.einsum("nij,nj->ni", dM, s.d)[:, :, None] for dM in s.dM], axis=2
        )
        K = self.eo.n_terms
        dp_deo = (dp_de[:, :, :, None] * s.B[:, None, None, :]).reshape(X.shape[0], 3, 6 * K)

        def chain(g_theta, y_theta):
            dt = -g_theta / s.gdot[:, None]
            dy = y_theta + s.ydot[:, None] * dt
            return np.stack([dy / io.pixel_size_mm, dt / self.line_period_s], axis=1)

        J_point = chain(np.einsum("ni,nij->nj", dg_dp, s.M), np.einsum("ni,nij->nj", dy_dp, s.M))
        J_eo = chain(np.einsum("ni,nij->nj", dg_dp, dp_deo), np.einsum("ni,nij->nj", dy_dp, dp_deo))
        # IO partials: x_f = x/f, y_f = (y - y0)/f; y_y0 = 1; g_xoff = -1; g_c = -y^2
        x_f, y_f = s.x / f, (s.y - io.y0_mm) / f
        one = np.ones_like(p2)
        y_io = np.stack([y_f, one, z, z], axis=-1)
        x_io = np.stack([x_f, z, z, z], axis=-1)
        xdet_io = np.stack([z, z, one, s.y**2], axis=-1)  # explicit d x_det / d theta
        g_io = x_io - 2.0 * c * s.y[:, None] * y_io - xdet_io
        J_io = chain(g_io, y_io)
        J_T = np.stack([z, -t / self.line_period_s**2], axis=-1)

        col = io.y_mm_to_col(s.y)
        row = self.t_s_to_row(t)
        return (
            col.reshape(shape),
            row.reshape(shape),
            J_point.reshape(shape + (2, 3)),
            J_eo.reshape(shape + (2, 6 * K)),
            J_io.reshape(shape + (2, 4)),
            J_T.reshape(shape + (2,)),
        )

    # ---- image to ground ---------------------------------------------------
    def localize_ray(self, col, row):
        """The line of sight of image points.

        Parameters
        ----------
        col, row : array_like
            Pixels, broadcast to shape ``S``.

        Returns
        -------
        origin_m : (*S, 3) ndarray
            Projection centre at the line's time, local frame, metres.
        direction : (*S, 3) ndarray
            Unit vector from the centre towards the scene, local frame:
            ``M(t)^T (x_det(y), y - y0, -f)`` normalised.

        Raises
        ------
        ValueError
            If ``col`` or ``row`` is not finite.
        """
        c, r = np.broadcast_arrays(np.asarray(col, dtype=float), np.asarray(row, dtype=float))
        for name, a in (("col", c), ("row", r)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"`{name}` has non-finite values at flat indices "
                                 f"{np.flatnonzero(~np.isfinite(a))[:10].tolist()}")
        io = self.io
        origin, opk = self.eo.at(self.row_to_t_s(r))
        M = opk_matrix(opk[..., 0], opk[..., 1], opk[..., 2])
        y = io.col_to_y_mm(c)
        v = np.stack([io.x_det_mm(y), y - io.y0_mm, np.full(y.shape, -io.f_mm)], axis=-1)
        d = np.einsum("...ji,...j->...i", M, v)
        return origin, d / np.linalg.norm(d, axis=-1, keepdims=True)

    def localize(self, col, row, z_m, *, parallel_tol: float = 1e-9, full_output: bool = False):
        """Image to ground on the horizontal plane Z = z_m of the local frame.

        Parameters
        ----------
        col, row : array_like
            Pixels, (0, 0) = centre of the top-left pixel.
        z_m : array_like
            Height of the plane in the local frame, metres. The three
            broadcast to shape ``S``.
        parallel_tol : float
            A ray whose unit direction has ``|d_z|`` at most this
            (dimensionless: the sine of its angle to the plane) is reported
            as parallel.
        full_output : bool
            If False, raise `PushbroomError` for failed points; if True return
            a `PushbroomLocalization`.

        Returns
        -------
        p_m : (*S, 3) ndarray
            Local-frame point, metres. Or a `PushbroomLocalization`.

        Raises
        ------
        PushbroomError
            When ``full_output`` is False and some rays are parallel to
            (status 4) or point away from (status 5) the plane.

        Notes
        -----
        ``X = Xs(t) + s d`` with ``s = (z - Zs(t)) / d_z``; s > 0 is required
        (the point in front of the sensor). Rows and columns outside the
        image are not rejected: the EO polynomial is extrapolated.
        """
        c, r, zz = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (col, row, z_m)))
        if not np.all(np.isfinite(zz)):
            bad = np.flatnonzero(~np.isfinite(zz))[:10].tolist()
            raise ValueError(f"`z_m` has non-finite values at flat indices {bad}")
        origin, d = self.localize_ray(c, r)
        dz = d[..., 2]
        parallel = np.abs(dz) <= parallel_tol
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(parallel, np.nan, (zz - origin[..., 2]) / np.where(parallel, 1.0, dz))
        away = ~parallel & ~(s > 0)
        status = np.where(parallel, 4, np.where(away, 5, 0)).astype(np.int64)
        p = origin + s[..., None] * d
        p[..., 2] = np.where(status == 0, zz, np.nan)  # exactly on the plane
        p[status != 0] = np.nan
        if full_output:
            return PushbroomLocalization(p, status)
        if np.any(status != 0):
            self._raise_failed(status.reshape(-1), "localised")
        return p
