"""The frame (central perspective) camera: interior and exterior orientation, projection, Jacobians, DLT.

Everything is in a local east-north-up frame in metres that the caller owns;
this module knows nothing of geodesy or GTSAM.

Conventions
-----------
===================  ==========================================================
local frame          east-north-up metres (X, Y, Z); points are (..., 3)
camera position      ``position_m`` = (Xs, Ys, Zs), local frame metres
attitude             ``opk_rad`` = (omega, phi, kappa) radians,
                     M = M_kappa M_phi M_omega (`factors.rotations`)
camera frame         p_cam = M (X - Xs), metres; x right, y up (in the
                     image), z towards the viewer: points in front of the
                     camera have p_cam z < 0. M.T is the rotation of a
                     ``gtsam.Pose3`` in these axes (``transformTo``); a GTSAM
                     camera (y down, z forward) needs M.T @ diag(1, -1, -1)
image mm             (x_mm, y_mm) in the focal plane, millimetres from the
                     image centre, x right, y up
pixels               (col, row), col right, row down; (0, 0) is the centre of
                     the top-left pixel; the image centre is at
                     ((n_cols - 1) / 2, (n_rows - 1) / 2)
collinearity         x_ideal - x0 = -f p_cam[0] / p_cam[2],
                     y_ideal - y0 = -f p_cam[1] / p_cam[2]
distortion           Brown's model (dx, dy) (see `distortion_mm`), in one of
                     two directions (`FrameIO.distortion_direction`):
                     "ideal_to_observed" (default): observed = ideal +
                     d(ideal); "observed_to_ideal" (calibration reports):
                     ideal = observed - d(observed)
IO vector            `IO_PARAMS` = (f_mm, x0_mm, y0_mm, k1, k2, k3, p1, p2)
EO vector            `EO_PARAMS` = (X_m, Y_m, Z_m, omega_rad, phi_rad,
                     kappa_rad)
===================  ==========================================================

Points behind the camera (p_cam z >= 0) are never given a number: projection
raises `CheiralityError`, which carries their flat indices. Image-to-ground
rays that do not meet the plane in front of the camera raise the same error.

References
----------
Wolf, P. R. and Dewitt, B. A., "Elements of Photogrammetry", 3rd ed., ch. 4
(image coordinates, distortion) and app. C/D (collinearity). Brown, D. C.
(1971), "Close-range camera calibration", Photogrammetric Engineering 37(8).
Abdel-Aziz, Y. I. and Karara, H. M. (1971), "Direct linear transformation
into object space coordinates in close-range photogrammetry". Di, K., Ma, R.
and Li, R. (2003), "Rational functions and potential for rigorous sensor model
recovery", PE&RS 69(1), eq. 12.
"""

from __future__ import annotations

import dataclasses
import operator
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .rotations import matrix_to_opk, opk_matrix_derivatives

__all__ = [
    "IO_PARAMS",
    "EO_PARAMS",
    "FrameIO",
    "FrameCamera",
    "DLTDecomposition",
    "DISTORTION_DIRECTIONS",
    "UNDISTORT_TOL_MM",
    "DISTORT_TOL_MM",
    "NEWTON_MAX_ITER",
    "CheiralityError",
    "UndistortionError",
    "distortion_mm",
    "project_camera",
]

IO_PARAMS: tuple[str, ...] = ("f_mm", "x0_mm", "y0_mm", "k1", "k2", "k3", "p1", "p2")
"""Interior orientation parameters in `FrameIO.vector` order (pixel size and image size are fixed)."""

EO_PARAMS: tuple[str, ...] = ("X_m", "Y_m", "Z_m", "omega_rad", "phi_rad", "kappa_rad")
"""Exterior orientation parameters in `FrameCamera.eo_vector` order."""

_DISTORTION = ("k1", "k2", "k3", "p1", "p2")

IDEAL_TO_OBSERVED = "ideal_to_observed"
OBSERVED_TO_IDEAL = "observed_to_ideal"
DISTORTION_DIRECTIONS: tuple[str, ...] = (IDEAL_TO_OBSERVED, OBSERVED_TO_IDEAL)
"""Values of `FrameIO.distortion_direction`: the point at which Brown's (dx, dy) is evaluated.

"ideal_to_observed": observed = ideal + d(ideal) (Wolf and Dewitt's forward
model; projection closed form, localisation by Newton). "observed_to_ideal":
ideal = observed - d(observed), the correction of a measured point as
calibration reports give it (localisation closed form, projection by Newton).
"""

UNDISTORT_TOL_MM = 1e-10
"""Default stopping tolerance of the observed -> ideal Newton inversion
(`FrameIO.undistort`, localisation, "ideal_to_observed"), image millimetres:
max(|x residual|, |y residual|) <= 1e-10 mm, 4e-9 of a 25 um pixel."""

DISTORT_TOL_MM = 1e-12
"""Default stopping tolerance of the ideal -> observed Newton inversion
(`FrameIO.distort` and projection, "observed_to_ideal"), image millimetres:
1e-12 mm, 4e-11 of a 25 um pixel, so that projections (used by adjustments
and finite differences) are exact to far below 1e-9 px; still 20 times the
rounding of a residual at the sensor corner (~5e-14 mm at 116 mm)."""

NEWTON_MAX_ITER = 20
"""Default maximum number of Newton steps of the distortion inversions (a
realistic lens needs two or three)."""


# --- errors --------------------------------------------------------------------
class CheiralityError(ValueError):
    """Points lie behind (or on) the camera plane, or rays do not reach a plane in front of the camera.

    Attributes
    ----------
    indices : ndarray of int
        Flat indices (C order over the broadcast input shape) of the points.
    """

    def __init__(self, message: str, indices: np.ndarray):
        super().__init__(message)
        self.indices = indices


class UndistortionError(RuntimeError):
    """A distortion inversion by Newton did not converge at some points.

    The inversion is observed -> ideal (localisation) for
    ``distortion_direction="ideal_to_observed"`` and ideal -> observed
    (projection) for ``"observed_to_ideal"``.

    Attributes
    ----------
    indices : ndarray of int
        Flat indices (C order over the broadcast input shape) of the points.
    residual_mm : ndarray of float
        Their last max(|x residual|, |y residual|) in image millimetres (NaN if
        the iteration broke down).
    """

    def __init__(self, message: str, indices: np.ndarray, residual_mm: np.ndarray):
        super().__init__(message)
        self.indices = indices
        self.residual_mm = residual_mm


# --- validation ------------------------------------------------------------------
def _finite_scalar(name: str, value, positive: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be a real number, got {value!r}") from exc
    if not np.isfinite(v):
        raise ValueError(f"`{name}` must be finite, got {v}")
    if positive and not v > 0.0:
        raise ValueError(f"`{name}` must be > 0, got {v}")
    return v


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool):
        raise TypeError(f"`{name}` must be a positive integer, got {value!r}")
    try:
        v = operator.index(value)
    except TypeError as exc:
        raise TypeError(f"`{name}` must be a positive integer, got {value!r}") from exc
    if v <= 0:
        raise ValueError(f"`{name}` must be a positive integer, got {v}")
    return v


def _as_vector(name: str, value, n: int) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be {n} real numbers, got {value!r}") from exc
    if a.shape != (n,):
        raise ValueError(f"`{name}` must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be finite, got {a.tolist()}")
    a.setflags(write=False)
    return a


def _as_points(name: str, value) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be real numbers of shape (..., 3), got {type(value).__name__}") from exc
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"`{name}` must have shape (..., 3), got {p.shape}")
    bad = ~np.all(np.isfinite(p), axis=-1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(
            f"`{name}` must be finite, got {idx.size} non-finite point(s), first flat indices {idx[:10].tolist()}"
        )
    return p


def _as_finite_arrays(names, values) -> list[np.ndarray]:
    arrays = []
    for name, value in zip(names, values):
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"`{name}` must be real numbers, got {type(value).__name__}") from exc
        if not np.all(np.isfinite(a)):
            idx = np.flatnonzero(~np.isfinite(a))
            raise ValueError(
                f"`{name}` must be finite, got {idx.size} non-finite value(s), first at flat index {idx[0]}"
            )
        arrays.append(a)
    try:
        return list(np.broadcast_arrays(*arrays))
    except ValueError:
        shapes = ", ".join(f"`{n}` {a.shape}" for n, a in zip(names, arrays))
        raise ValueError(f"inputs must broadcast together, got shapes {shapes}") from None


def _check_iteration(tol_mm: float, max_iter: int) -> None:
    if not (isinstance(tol_mm, (int, float, np.floating)) and tol_mm > 0):
        raise ValueError(f"`tol_mm` must be a positive number, got {tol_mm!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"`max_iter` must be an integer >= 1, got {max_iter!r}")


# --- distortion ------------------------------------------------------------------
def distortion_mm(io: FrameIO, xb_mm, yb_mm):
    """Brown's radial and decentering distortion (dx, dy) at image points.

    Parameters
    ----------
    io : FrameIO
        Supplies k1 (mm^-2), k2 (mm^-4), k3 (mm^-6), p1, p2 (mm^-1).
    xb_mm, yb_mm : array_like
        Image coordinates relative to the principal point, xb = x - x0, yb =
        y - y0, millimetres; broadcast to shape ``S``. They are the ideal
        (undistorted) point for ``io.distortion_direction ==
        "ideal_to_observed"`` and the observed (measured) point for
        ``"observed_to_ideal"``.

    Returns
    -------
    dx_mm, dy_mm : (*S) ndarray
        Distortion in millimetres: observed = ideal + (dx, dy) at the ideal
        point ("ideal_to_observed"), or ideal = observed - (dx, dy) at the
        observed point ("observed_to_ideal").

    Notes
    -----
    With r^2 = xb^2 + yb^2,

    .. math::

        dx = xb (k_1 r^2 + k_2 r^4 + k_3 r^6) + p_1 (r^2 + 2 xb^2) + 2 p_2 xb\\,yb,\\\\
        dy = yb (k_1 r^2 + k_2 r^4 + k_3 r^6) + 2 p_1 xb\\,yb + p_2 (r^2 + 2 yb^2).

    With "ideal_to_observed" the model maps ideal to observed coordinates
    (the "forward" convention of Brown 1971 as used in Wolf and Dewitt, sec.
    4-10) and `FrameIO.undistort` inverts it by Newton; with
    "observed_to_ideal" it is the correction of a measured point (as in most
    calibration reports) and `FrameIO.distort` inverts it by Newton. The
    same coefficients give different cameras in the two directions (they
    agree to first order in the distortion).
    """
    xb, yb = np.broadcast_arrays(np.asarray(xb_mm, dtype=float), np.asarray(yb_mm, dtype=float))
    return _distortion(io, xb, yb)


def _distortion(io, xb, yb):
    r2 = xb * xb + yb * yb
    radial = r2 * (io.k1 + r2 * (io.k2 + r2 * io.k3))
    dx = xb * radial + io.p1 * (r2 + 2.0 * xb * xb) + 2.0 * io.p2 * xb * yb
    dy = yb * radial + 2.0 * io.p1 * xb * yb + io.p2 * (r2 + 2.0 * yb * yb)
    return dx, dy


def _distortion_jacobian(io, xb, yb):
    """d(observed)/d(ideal) = I + d(dx, dy)/d(xb, yb), as four arrays (00, 01, 10, 11)."""
    r2 = xb * xb + yb * yb
    radial = r2 * (io.k1 + r2 * (io.k2 + r2 * io.k3))
    dradial = io.k1 + r2 * (2.0 * io.k2 + 3.0 * io.k3 * r2)  # d radial / d r^2
    cross = 2.0 * xb * yb * dradial
    d00 = 1.0 + radial + 2.0 * xb * xb * dradial + 6.0 * io.p1 * xb + 2.0 * io.p2 * yb
    d01 = cross + 2.0 * io.p1 * yb + 2.0 * io.p2 * xb
    d10 = cross + 2.0 * io.p1 * yb + 2.0 * io.p2 * xb
    d11 = 1.0 + radial + 2.0 * yb * yb * dradial + 2.0 * io.p1 * xb + 6.0 * io.p2 * yb
    return d00, d01, d10, d11


def _newton_distortion(io, ax, ay, xb, yb, sign: float, tol_mm: float, max_iter: int, what: str):
    """Solve b + sign d(b) = a for b by Newton, all points at once.

    ``ax``, ``ay`` (n,) are the targets and ``xb``, ``yb`` (n,) the start
    (overwritten), millimetres relative to the principal point; ``sign`` is
    +1 (b ideal, a observed: undistortion of "ideal_to_observed") or -1 (b
    observed, a ideal: projection of "observed_to_ideal"). The 2x2 Jacobian
    is I + sign dd/db (`_distortion_jacobian`). Returns (xb, yb); raises
    `UndistortionError` (``what`` names the inversion) where the residual
    max(|rx|, |ry|) is still above ``tol_mm`` after ``max_iter`` steps or
    the step broke down (NaN: a singular Jacobian).
    """
    with np.errstate(all="ignore"):
        for it in range(max_iter + 1):
            dx, dy = _distortion(io, xb, yb)
            if sign > 0:
                rx = xb + dx - ax
                ry = yb + dy - ay
            else:
                rx = xb - dx - ax
                ry = yb - dy - ay
            res = np.maximum(np.abs(rx), np.abs(ry))
            active = ~(res <= tol_mm)  # NaN counts as not converged
            if not active.any() or it == max_iter:
                break
            d00, d01, d10, d11 = _distortion_jacobian(io, xb[active], yb[active])
            if sign < 0:  # I - dd/db = 2 I - (I + dd/db)
                d00, d01, d10, d11 = 2.0 - d00, -d01, -d10, 2.0 - d11
            det = d00 * d11 - d01 * d10
            rxa, rya = rx[active], ry[active]
            xb[active] -= (d11 * rxa - d01 * rya) / det
            yb[active] -= (d00 * rya - d10 * rxa) / det
    if active.any():
        idx = np.flatnonzero(active)
        r = res[idx]
        raise UndistortionError(
            f"{what} did not reach `tol_mm`={tol_mm:g} mm in `max_iter`={max_iter} Newton steps at "
            f"{idx.size} point(s), first flat indices {idx[:10].tolist()}, residuals (mm) "
            f"{r[:10].tolist()}: the distortion is too strong or folds the image there",
            idx,
            r,
        )
    return xb, yb


# --- interior orientation --------------------------------------------------------
@dataclass(frozen=True)
class FrameIO:
    """Interior orientation of a frame camera: focal length, principal point, pixels, distortion.

    Parameters
    ----------
    f_mm : float
        Principal distance (calibrated focal length), millimetres, > 0.
    x0_mm, y0_mm : float
        Principal point in image millimetres relative to the image centre (x
        right, y up).
    pixel_size_mm : float
        Side of a (square) pixel, millimetres, > 0.
    n_cols, n_rows : int
        Image size in pixels, > 0.
    k1, k2, k3 : float
        Radial distortion coefficients, mm^-2, mm^-4, mm^-6 (default 0).
    p1, p2 : float
        Decentering distortion coefficients, mm^-1 (default 0).
    distortion_direction : {"ideal_to_observed", "observed_to_ideal"}
        Where Brown's (dx, dy) is evaluated (`DISTORTION_DIRECTIONS`):
        "ideal_to_observed" (default), observed = ideal + d(ideal);
        "observed_to_ideal", ideal = observed - d(observed), the correction
        of a measured point as calibration reports usually give it. Not an
        adjustable parameter: `vector` and `with_vector` leave it out (and
        keep it); it takes part in equality.

    Notes
    -----
    Image millimetres and pixels are related by x_mm = (col - cx) * pixel,
    y_mm = (cy - row) * pixel with cx = (n_cols - 1) / 2, cy = (n_rows - 1) / 2.
    Distortion: see `distortion_mm`. The closed-form direction of each
    convention is the one it is written in: projection (`distort`) for
    "ideal_to_observed", localisation (`undistort`) for "observed_to_ideal";
    the other one is solved by Newton.

    Raises
    ------
    ValueError, TypeError
        Non-finite or non-positive sizes, non-finite coefficients; ValueError
        for a ``distortion_direction`` not in `DISTORTION_DIRECTIONS`.
    """

    f_mm: float
    x0_mm: float
    y0_mm: float
    pixel_size_mm: float
    n_cols: int
    n_rows: int
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    distortion_direction: str = IDEAL_TO_OBSERVED

    def __post_init__(self):
        if not isinstance(self.distortion_direction, str) or self.distortion_direction not in DISTORTION_DIRECTIONS:
            raise ValueError(
                f"`distortion_direction` must be one of {DISTORTION_DIRECTIONS}, got {self.distortion_direction!r}"
            )
        object.__setattr__(self, "distortion_direction", str(self.distortion_direction))
        object.__setattr__(self, "f_mm", _finite_scalar("f_mm", self.f_mm, positive=True))
        object.__setattr__(self, "pixel_size_mm", _finite_scalar("pixel_size_mm", self.pixel_size_mm, positive=True))
        for name in ("x0_mm", "y0_mm", *_DISTORTION):
            object.__setattr__(self, name, _finite_scalar(name, getattr(self, name)))
        for name in ("n_cols", "n_rows"):
            object.__setattr__(self, name, _positive_int(name, getattr(self, name)))

    # ---------------------------------------------------------------- geometry
    @property
    def centre_col_px(self) -> float:
        """Column of the image centre, (n_cols - 1) / 2 pixels."""
        return 0.5 * (self.n_cols - 1)

    @property
    def centre_row_px(self) -> float:
        """Row of the image centre, (n_rows - 1) / 2 pixels."""
        return 0.5 * (self.n_rows - 1)

    @property
    def has_distortion(self) -> bool:
        """Whether any of k1, k2, k3, p1, p2 is non-zero."""
        return any(getattr(self, n) != 0.0 for n in _DISTORTION)

    def mm_to_px(self, x_mm, y_mm):
        """Image millimetres (from the image centre, x right, y up) to pixels (col, row).

        Returns
        -------
        col, row : ndarray
            col = cx + x_mm / pixel, row = cy - y_mm / pixel.
        """
        x, y = np.broadcast_arrays(np.asarray(x_mm, dtype=float), np.asarray(y_mm, dtype=float))
        return self.centre_col_px + x / self.pixel_size_mm, self.centre_row_px - y / self.pixel_size_mm

    def px_to_mm(self, col, row):
        """Pixels (col, row) to image millimetres (x_mm, y_mm) from the image centre, x right, y up."""
        c, r = np.broadcast_arrays(np.asarray(col, dtype=float), np.asarray(row, dtype=float))
        return (c - self.centre_col_px) * self.pixel_size_mm, (self.centre_row_px - r) * self.pixel_size_mm

    # -------------------------------------------------------------- parameters
    def vector(self) -> np.ndarray:
        """The (8,) IO vector in `IO_PARAMS` order (mm, mm, mm, mm^-2, mm^-4, mm^-6, mm^-1, mm^-1)."""
        return np.array([getattr(self, n) for n in IO_PARAMS], dtype=float)

    def with_vector(self, v) -> FrameIO:
        """A copy with the `IO_PARAMS` replaced by ``v`` (8,); pixel size, image size and direction kept."""
        v = _as_vector("v", v, len(IO_PARAMS))
        return dataclasses.replace(self, **{n: float(x) for n, x in zip(IO_PARAMS, v)})

    # -------------------------------------------------------------- distortion
    def distort(self, x_mm, y_mm, *, tol_mm: float = DISTORT_TOL_MM, max_iter: int = NEWTON_MAX_ITER):
        """Ideal (undistorted) image millimetres to observed image millimetres.

        Parameters
        ----------
        x_mm, y_mm : array_like
            Ideal image coordinates from the image centre (the principal point
            included), millimetres; broadcast to ``S``. Finite for
            "observed_to_ideal".
        tol_mm : float
            "observed_to_ideal" only: stop when max(|undistort(observed) -
            ideal|) <= tol_mm (image millimetres; default `DISTORT_TOL_MM`,
            1e-12 mm, 4e-11 of a 25 um pixel).
        max_iter : int
            "observed_to_ideal" only: maximum Newton steps (>= 1; default
            `NEWTON_MAX_ITER`, 20).

        Returns
        -------
        x_mm, y_mm : (*S) ndarray
            Observed image coordinates from the image centre, millimetres.
            "ideal_to_observed": observed = ideal + `distortion_mm` (x - x0,
            y - y0), closed form. "observed_to_ideal": the solution of
            observed - `distortion_mm` (observed - x0) = ideal.

        Raises
        ------
        UndistortionError
            "observed_to_ideal" only, at points where Newton did not converge
            (see `undistort` for the criterion).
        ValueError
            Non-finite coordinates ("observed_to_ideal"), or ``tol_mm`` /
            ``max_iter`` not positive.

        Notes
        -----
        For "observed_to_ideal", Newton's method on G(o) = o - d(o) - (ideal -
        x0) = 0 with o the observed point relative to the principal point,
        started at the first-order inverse o = b + d(b) (b = ideal - x0), with
        the analytic 2x2 Jacobian I - dd/do, all points at once.
        """
        _check_iteration(tol_mm, max_iter)
        if self.distortion_direction == IDEAL_TO_OBSERVED:
            x, y = np.broadcast_arrays(np.asarray(x_mm, dtype=float), np.asarray(y_mm, dtype=float))
            dx, dy = _distortion(self, x - self.x0_mm, y - self.y0_mm)
            return x + dx, y + dy
        x, y = _as_finite_arrays(("x_mm", "y_mm"), (x_mm, y_mm))
        if not self.has_distortion:
            return x.copy(), y.copy()
        shape = x.shape
        bx = x.reshape(-1) - self.x0_mm
        by = y.reshape(-1) - self.y0_mm
        dx, dy = _distortion(self, bx, by)
        ox, oy = _newton_distortion(self, bx, by, bx + dx, by + dy, -1.0, tol_mm, max_iter,
                                    "distortion (the observed_to_ideal model inverted)")
        return (ox + self.x0_mm).reshape(shape), (oy + self.y0_mm).reshape(shape)

    def undistort(self, x_mm, y_mm, *, tol_mm: float = UNDISTORT_TOL_MM, max_iter: int = NEWTON_MAX_ITER):
        """Observed image millimetres to ideal (undistorted) image millimetres; inverse of `distort`.

        Parameters
        ----------
        x_mm, y_mm : array_like
            Observed image coordinates from the image centre, millimetres,
            finite; broadcast to ``S``.
        tol_mm : float
            "ideal_to_observed" only: stop when max(|distort(ideal) -
            observed|) <= tol_mm (image millimetres; default
            `UNDISTORT_TOL_MM`, 1e-10 mm, 4e-9 of a 25 um pixel).
        max_iter : int
            "ideal_to_observed" only: maximum Newton steps (>= 1; default
            `NEWTON_MAX_ITER`). Newton converges quadratically; a realistic
            lens needs two or three.

        Returns
        -------
        x_mm, y_mm : (*S) ndarray
            Ideal image coordinates from the image centre, millimetres.
            "observed_to_ideal": ideal = observed - `distortion_mm` (x - x0,
            y - y0), closed form.

        Raises
        ------
        UndistortionError
            "ideal_to_observed" only, at points where the residual is still
            above ``tol_mm`` after ``max_iter`` steps or the Newton step broke
            down (a singular distortion Jacobian: the distortion folds the
            image there).

        Notes
        -----
        For "ideal_to_observed", Newton's method on F(b) = b + d(b) -
        (observed - x0) = 0 with b the ideal point relative to the principal
        point, started at b = observed - x0, with the analytic 2x2 Jacobian I
        + dd/db, all points at once.
        """
        _check_iteration(tol_mm, max_iter)
        x, y = _as_finite_arrays(("x_mm", "y_mm"), (x_mm, y_mm))
        if not self.has_distortion:
            return x.copy(), y.copy()
        if self.distortion_direction == OBSERVED_TO_IDEAL:
            dx, dy = _distortion(self, x - self.x0_mm, y - self.y0_mm)
            return x - dx, y - dy
        shape = x.shape
        ax = x.reshape(-1) - self.x0_mm
        ay = y.reshape(-1) - self.y0_mm
        xb, yb = _newton_distortion(self, ax, ay, ax.copy(), ay.copy(), 1.0, tol_mm, max_iter, "undistortion")
        return (xb + self.x0_mm).reshape(shape), (yb + self.y0_mm).reshape(shape)


# --- camera-frame projection -----------------------------------------------------
def _check_in_front(w: np.ndarray, name: str) -> None:
    bad = ~(w < 0.0)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise CheiralityError(
            f"{idx.size} of {w.size} point(s) lie behind or on the camera plane ({name} z >= 0; in front "
            f"means z < 0), first flat indices {idx[:10].tolist()}",
            idx,
        )


def _project(io: FrameIO, p_cam: np.ndarray, jacobians: bool, tol_mm: float = DISTORT_TOL_MM,
             max_iter: int = NEWTON_MAX_ITER):
    _check_iteration(tol_mm, max_iter)
    u, v, w = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
    _check_in_front(w, "p_cam")
    inv_w = 1.0 / w
    xb = -io.f_mm * u * inv_w
    yb = -io.f_mm * v * inv_w
    if io.distortion_direction == OBSERVED_TO_IDEAL and io.has_distortion:
        return _project_observed_to_ideal(io, xb, yb, inv_w, jacobians, tol_mm, max_iter)
    dx, dy = _distortion(io, xb, yb)
    col, row = io.mm_to_px(io.x0_mm + xb + dx, io.y0_mm + yb + dy)
    if not jacobians:
        return col, row
    s = 1.0 / io.pixel_size_mm
    D00, D01, D10, D11 = _distortion_jacobian(io, xb, yb)
    # observed mm -> px: d col = d x / pixel, d row = -d y / pixel
    P00, P01, P10, P11 = s * D00, s * D01, -s * D10, -s * D11
    # ideal mm wrt p_cam: xb = -f u / w, yb = -f v / w
    a = -io.f_mm * inv_w  # d xb / du = d yb / dv
    J_pcam = np.empty(w.shape + (2, 3))
    J_pcam[..., 0, 0] = P00 * a
    J_pcam[..., 0, 1] = P01 * a
    J_pcam[..., 0, 2] = -(P00 * xb + P01 * yb) * inv_w  # d xb / dw = -xb / w
    J_pcam[..., 1, 0] = P10 * a
    J_pcam[..., 1, 1] = P11 * a
    J_pcam[..., 1, 2] = -(P10 * xb + P11 * yb) * inv_w
    r2 = xb * xb + yb * yb
    r4 = r2 * r2
    J_io = np.empty(w.shape + (2, len(IO_PARAMS)))
    xf, yf = xb / io.f_mm, yb / io.f_mm  # d(xb, yb)/df
    J_io[..., 0, 0] = P00 * xf + P01 * yf
    J_io[..., 1, 0] = P10 * xf + P11 * yf
    J_io[..., 0, 1], J_io[..., 1, 1] = s, 0.0
    J_io[..., 0, 2], J_io[..., 1, 2] = 0.0, -s
    for j, rk in zip((3, 4, 5), (r2, r4, r4 * r2)):
        J_io[..., 0, j] = s * xb * rk
        J_io[..., 1, j] = -s * yb * rk
    J_io[..., 0, 6] = s * (r2 + 2.0 * xb * xb)
    J_io[..., 1, 6] = -s * 2.0 * xb * yb
    J_io[..., 0, 7] = s * 2.0 * xb * yb
    J_io[..., 1, 7] = -s * (r2 + 2.0 * yb * yb)
    return col, row, J_pcam, J_io


def _project_observed_to_ideal(io: FrameIO, xb, yb, inv_w, jacobians: bool, tol_mm: float, max_iter: int):
    """`_project` for "observed_to_ideal": ideal (xb, yb) -> observed o by Newton, Jacobians implicitly.

    o - d(o) = b with b = (xb, yb) relative to the principal point. By the
    implicit function theorem, do/db = A = (I - dd/do)^-1 and, for a
    distortion coefficient t, do/dt = A dd/dt (at o); f enters through b
    only (db/df = b / f), x0 and y0 shift the observed point as they do in
    the other direction.
    """
    shape = np.shape(xb)
    bx = np.asarray(xb, dtype=float).reshape(-1)
    by = np.asarray(yb, dtype=float).reshape(-1)
    dx, dy = _distortion(io, bx, by)
    ox, oy = _newton_distortion(io, bx, by, bx + dx, by + dy, -1.0, tol_mm, max_iter,
                                "projection (the observed_to_ideal distortion inverted)")
    ox, oy = ox.reshape(shape), oy.reshape(shape)
    col, row = io.mm_to_px(io.x0_mm + ox, io.y0_mm + oy)
    if not jacobians:
        return col, row
    s = 1.0 / io.pixel_size_mm
    D00, D01, D10, D11 = _distortion_jacobian(io, ox, oy)  # I + dd/do
    E00, E01, E10, E11 = 2.0 - D00, -D01, -D10, 2.0 - D11  # I - dd/do
    inv_det = 1.0 / (E00 * E11 - E01 * E10)
    A00, A01, A10, A11 = E11 * inv_det, -E01 * inv_det, -E10 * inv_det, E00 * inv_det
    # observed mm -> px: d col = d x / pixel, d row = -d y / pixel
    P00, P01, P10, P11 = s * A00, s * A01, -s * A10, -s * A11
    a = -io.f_mm * inv_w  # d xb / du = d yb / dv
    J_pcam = np.empty(shape + (2, 3))
    J_pcam[..., 0, 0] = P00 * a
    J_pcam[..., 0, 1] = P01 * a
    J_pcam[..., 0, 2] = -(P00 * xb + P01 * yb) * inv_w  # d xb / dw = -xb / w
    J_pcam[..., 1, 0] = P10 * a
    J_pcam[..., 1, 1] = P11 * a
    J_pcam[..., 1, 2] = -(P10 * xb + P11 * yb) * inv_w
    J_io = np.empty(shape + (2, len(IO_PARAMS)))
    xf, yf = xb / io.f_mm, yb / io.f_mm  # d(xb, yb)/df
    J_io[..., 0, 0] = P00 * xf + P01 * yf
    J_io[..., 1, 0] = P10 * xf + P11 * yf
    J_io[..., 0, 1], J_io[..., 1, 1] = s, 0.0
    J_io[..., 0, 2], J_io[..., 1, 2] = 0.0, -s
    r2 = ox * ox + oy * oy
    r4 = r2 * r2
    # dd/dt at the observed point, for t = k1, k2, k3, p1, p2
    grads = [(ox * rk, oy * rk) for rk in (r2, r4, r4 * r2)]
    grads += [(r2 + 2.0 * ox * ox, 2.0 * ox * oy), (2.0 * ox * oy, r2 + 2.0 * oy * oy)]
    for j, (gx, gy) in zip(range(3, 8), grads):
        J_io[..., 0, j] = P00 * gx + P01 * gy
        J_io[..., 1, j] = P10 * gx + P11 * gy
    return col, row, J_pcam, J_io


def project_camera(io: FrameIO, p_cam, *, tol_mm: float = DISTORT_TOL_MM, max_iter: int = NEWTON_MAX_ITER):
    """Camera-frame points to pixels, with Jacobians with respect to the point and the IO.

    Parameters
    ----------
    io : FrameIO
    p_cam : (..., 3) array_like
        Camera-frame (image space) coordinates p_cam = M (X - Xs), metres;
        points in front of the camera have p_cam[..., 2] < 0. GTSAM's
        ``Pose3.transformTo`` with world_R_camera = M.T gives exactly this.
    tol_mm, max_iter : float, int
        Newton tolerance (image millimetres) and step limit of the ideal ->
        observed inversion when ``io.distortion_direction ==
        "observed_to_ideal"`` (see `FrameIO.distort`; defaults
        `DISTORT_TOL_MM`, `NEWTON_MAX_ITER`); unused otherwise.

    Returns
    -------
    col, row : (...) ndarray
        Pixels, (0, 0) the centre of the top-left pixel.
    J_pcam : (..., 2, 3) ndarray
        d(col, row) / d p_cam, pixels per metre.
    J_io : (..., 2, 8) ndarray
        d(col, row) / d IO vector (`IO_PARAMS` order), pixels per unit of each
        parameter (px/mm, px/mm, px/mm, px mm^2, px mm^4, px mm^6, px mm, px mm).

    Raises
    ------
    CheiralityError
        If any point has p_cam z >= 0 (behind or on the camera plane); its
        ``indices`` are the flat indices over ``p_cam.shape[:-1]``. No number
        is returned for such points.
    UndistortionError
        "observed_to_ideal" only: the ideal -> observed Newton iteration did
        not converge at some points (flat ``indices`` as above).
    ValueError
        If ``p_cam`` is not (..., 3) or not finite, or ``tol_mm`` /
        ``max_iter`` are not positive.

    Notes
    -----
    xb = -f u / w, yb = -f v / w with (u, v, w) = p_cam (the ideal point);
    col = cx + x / pixel, row = cy - y / pixel of the observed point x, y.
    Hence J_pcam = S D dB/dp with S = diag(1, -1) / pixel and dB/dp = (-f /
    w) [[1, 0, -u / w], [0, 1, -v / w]].

    "ideal_to_observed": x = x0 + xb + dx(xb, yb) and likewise y
    (`distortion_mm`), D = I + d(dx, dy)/d(xb, yb), and d/d(k, p) = S times
    the derivative of (dx, dy) at the ideal point.

    "observed_to_ideal": the observed o (relative to the principal point)
    solves o - d(o) = (xb, yb) (Newton, `FrameIO.distort`); by the implicit
    function theorem D = (I - d(dx, dy)/d o)^-1 at o, and d/d(k, p) = S D
    times the derivative of (dx, dy) with respect to the coefficient at o;
    d/df = S D (xb, yb) / f; x0 and y0 as in the other direction.
    """
    if not isinstance(io, FrameIO):
        raise TypeError(f"`io` must be a FrameIO, got {type(io).__name__}")
    return _project(io, _as_points("p_cam", p_cam), jacobians=True, tol_mm=tol_mm, max_iter=max_iter)


# --- exterior orientation and the camera -----------------------------------------
@dataclass(frozen=True, eq=False)
class DLTDecomposition:
    """The exact decomposition of an 11-parameter DLT, before the square-pixel, no-skew projection.

    The DLT's projective matrix is proportional to K M [I | -Xs] with

    .. math::

        K = \\begin{bmatrix}-F_c & s & c_0\\\\ 0 & F_r & r_0\\\\ 0 & 0 & 1\\end{bmatrix}

    (pixels) acting on p_cam = M (X - Xs), M a proper rotation. A frame camera
    with square pixels and no skew has F_c = F_r = f / pixel and s = 0.

    Attributes
    ----------
    focal_col_px, focal_row_px : float
        F_c and F_r, the principal distance in pixels along columns and rows.
    skew_px : float
        s, pixels (col per unit of -p_cam y / p_cam z).
    principal_col_px, principal_row_px : float
        c0, r0: the principal point in pixels.
    image_R_local : (3, 3) ndarray
        M (local-frame vectors to camera frame).
    position_m : (3,) ndarray
        Projection centre Xs, local frame metres.
    aspect_residual : float
        F_r / F_c - 1 (0 for square pixels).
    skew_residual : float
        s / sqrt(F_c F_r) (0 without skew).
    """

    focal_col_px: float
    focal_row_px: float
    skew_px: float
    principal_col_px: float
    principal_row_px: float
    image_R_local: np.ndarray
    position_m: np.ndarray
    aspect_residual: float
    skew_residual: float


@dataclass(frozen=True, eq=False)
class FrameCamera:
    """A frame camera: interior orientation and pose in a local east-north-up frame.

    Parameters
    ----------
    io : FrameIO
        Interior orientation.
    position_m : (3,) array_like
        Projection centre (Xs, Ys, Zs), local ENU metres.
    opk_rad : (3,) array_like
        (omega, phi, kappa), radians, `factors.rotations` convention:
        p_cam = M (X - Xs), M = opk_matrix(omega, phi, kappa).

    Notes
    -----
    Collinearity: x - x0 = -f p_cam[0] / p_cam[2], y - y0 = -f p_cam[1] /
    p_cam[2] (ideal image mm), then distortion and pixels as in `FrameIO`.
    """

    io: FrameIO
    position_m: np.ndarray
    opk_rad: np.ndarray

    def __post_init__(self):
        if not isinstance(self.io, FrameIO):
            raise TypeError(f"`io` must be a FrameIO, got {type(self.io).__name__}")
        object.__setattr__(self, "position_m", _as_vector("position_m", self.position_m, 3))
        object.__setattr__(self, "opk_rad", _as_vector("opk_rad", self.opk_rad, 3))

    def __eq__(self, other):
        if not isinstance(other, FrameCamera):
            return NotImplemented
        return (
            self.io == other.io
            and np.array_equal(self.position_m, other.position_m)
            and np.array_equal(self.opk_rad, other.opk_rad)
        )

    __hash__ = None

    # ------------------------------------------------------------ orientation
    @cached_property
    def _rotations(self):
        mats = opk_matrix_derivatives(*self.opk_rad)
        for m in mats:
            m.setflags(write=False)
        return mats

    @property
    def image_R_local(self) -> np.ndarray:
        """M (3, 3): rotates local-frame vectors into the camera frame (x right, y up, z to the viewer).

        M.T is a ``gtsam.Pose3`` rotation in these axes; a GTSAM camera (y down, z forward)
        needs M.T @ diag(1, -1, -1)."""
        return self._rotations[0]

    def eo_vector(self) -> np.ndarray:
        """The (6,) EO vector in `EO_PARAMS` order (m, m, m, rad, rad, rad)."""
        return np.concatenate([self.position_m, self.opk_rad])

    def with_eo(self, v) -> FrameCamera:
        """A copy with the EO replaced by ``v`` (6,) in `EO_PARAMS` order."""
        v = _as_vector("v", v, len(EO_PARAMS))
        return FrameCamera(self.io, v[:3], v[3:])

    def local2camera(self, p_m) -> np.ndarray:
        """Camera-frame coordinates p_cam = M (p - Xs), metres, of local-frame points ``p_m`` (..., 3)."""
        p = _as_points("p_m", p_m)
        return (p - self.position_m) @ self.image_R_local.T

    # ------------------------------------------------------------- projection
    def project(self, p_m, *, tol_mm: float = DISTORT_TOL_MM, max_iter: int = NEWTON_MAX_ITER):
        """Ground (local frame) to image.

        Parameters
        ----------
        p_m : (..., 3) array_like
            Points in the local ENU frame, metres.
        tol_mm, max_iter : float, int
            Newton tolerance (image millimetres) and step limit for an IO with
            ``distortion_direction="observed_to_ideal"`` (see
            `FrameIO.distort`; defaults `DISTORT_TOL_MM`, `NEWTON_MAX_ITER`);
            unused otherwise.

        Returns
        -------
        col, row : (...) ndarray
            Pixels, (0, 0) the centre of the top-left pixel.

        Raises
        ------
        CheiralityError
            If any point is behind or on the camera plane (see `project_camera`).
        UndistortionError
            "observed_to_ideal" only: Newton did not converge at some points.
        ValueError
            If ``p_m`` is not (..., 3) or not finite.
        """
        if self._compiled_ok:
            fast = self._project_jacobians_compiled(_as_points("p_m", p_m), want=False)
            if fast is not None:
                return fast
        return _project(self.io, self.local2camera(p_m), jacobians=False, tol_mm=tol_mm, max_iter=max_iter)

    def project_jacobians(self, p_m, *, tol_mm: float = DISTORT_TOL_MM, max_iter: int = NEWTON_MAX_ITER):
        """Ground to image with the Jacobians with respect to the point, the EO and the IO.

        Parameters
        ----------
        p_m : (..., 3) array_like
            Points in the local ENU frame, metres.
        tol_mm, max_iter : float, int
            As `project`.

        Returns
        -------
        col, row : (...) ndarray
            Pixels.
        J_point : (..., 2, 3) ndarray
            d(col, row) / d p_m, pixels per metre.
        J_eo : (..., 2, 6) ndarray
            d(col, row) / d EO vector (`EO_PARAMS`): px/m for Xs, Ys, Zs and
            px/rad for omega, phi, kappa.
        J_io : (..., 2, 8) ndarray
            d(col, row) / d IO vector (`IO_PARAMS`), as in `project_camera`.

        Raises
        ------
        CheiralityError, UndistortionError, ValueError
            As `project`.

        Notes
        -----
        With J_c = d(col, row)/d p_cam (`project_camera`, both distortion
        directions) and d = p - Xs: J_point = J_c M, d/dXs = -J_c M, d/d angle
        = J_c (dM/d angle) d.
        """
        p = _as_points("p_m", p_m)
        if self._compiled_ok:
            fast = self._project_jacobians_compiled(p)
            if fast is not None:
                return fast
        return self._project_jacobians_numpy(p, tol_mm, max_iter)

    def _project_jacobians_numpy(self, p, tol_mm=DISTORT_TOL_MM, max_iter=NEWTON_MAX_ITER):
        """`project_jacobians` in whole-array numpy (both distortion directions; the reference)."""
        M, dMo, dMp, dMk = self._rotations
        d = p - self.position_m
        col, row, J_c, J_io = _project(self.io, d @ M.T, jacobians=True, tol_mm=tol_mm, max_iter=max_iter)
        J_point = J_c @ M
        dp_dangles = np.stack([d @ dMo.T, d @ dMp.T, d @ dMk.T], axis=-1)  # (..., 3, 3): d p_cam / d angle
        J_eo = np.concatenate([-J_point, J_c @ dp_dangles], axis=-1)
        return col, row, J_point, J_eo, J_io

    @property
    def _compiled_ok(self) -> bool:
        """The compiled kernel applies: "ideal_to_observed" distortion (or none)."""
        return self.io.distortion_direction != OBSERVED_TO_IDEAL or not self.io.has_distortion

    def _project_jacobians_compiled(self, p, want=True):
        """`project_jacobians` (``want``) or `project` by the compiled kernel (`factors._frame_kernels`),
        "ideal_to_observed" (or no distortion) only; None when a point is not in front (the numpy
        path then raises)."""
        shape = p.shape[:-1]
        px, J_point, J_eo, J_io, front = self._compiled_raw(p, want)
        if not front.all():
            return None
        if not want:
            return px[:, 0].reshape(shape), px[:, 1].reshape(shape)
        return (px[:, 0].reshape(shape), px[:, 1].reshape(shape), J_point.reshape(shape + (2, 3)),
                J_eo.reshape(shape + (2, 6)), J_io.reshape(shape + (2, len(IO_PARAMS))))

    def _compiled_raw(self, p, want):
        """The compiled kernel on points p (..., 3): pixels (n, 2), J_point (n, 2, 3), J_eo (n, 2, 6),
        J_io (n, 2, 8) (empty unless ``want``), in front (n,) bool; NaN where not in front."""
        from ._frame_kernels import project_jacobians_ideal_to_observed

        q = np.ascontiguousarray(p.reshape(-1, 3), dtype=float)
        n = q.shape[0]
        io = self.io
        M, dMo, dMp, dMk = self._rotations
        iov = np.array([io.f_mm, io.x0_mm, io.y0_mm, io.k1, io.k2, io.k3, io.p1, io.p2, io.pixel_size_mm,
                        io.centre_col_px, io.centre_row_px], float)
        px = np.empty((n, 2))
        m = n if want else 0
        J_point, J_eo, J_io = np.empty((m, 2, 3)), np.empty((m, 2, 6)), np.empty((m, 2, len(IO_PARAMS)))
        project_jacobians_ideal_to_observed(q, np.asarray(self.position_m, float), np.ascontiguousarray(M),
                                            np.ascontiguousarray(np.stack([dMo, dMp, dMk])), iov, want, px,
                                            J_point, J_eo, J_io)
        return px, J_point, J_eo, J_io, ~np.isnan(px[:, 0])

    # ----------------------------------------------------------- localisation
    def localize_ray(self, col, row, *, tol_mm: float = UNDISTORT_TOL_MM, max_iter: int = NEWTON_MAX_ITER):
        """Image points to rays in the local frame.

        Parameters
        ----------
        col, row : array_like
            Pixels, finite; broadcast to ``S``.
        tol_mm, max_iter
            Passed to `FrameIO.undistort` (its Newton iteration for
            "ideal_to_observed"; "observed_to_ideal" is closed form).

        Returns
        -------
        origin_m : (*S, 3) ndarray
            The projection centre Xs, local frame metres (repeated).
        direction : (*S, 3) ndarray
            Unit direction (local frame) of the ray towards the scene: the
            points origin + t direction, t > 0, project to (col, row).

        Raises
        ------
        UndistortionError
            If the distortion cannot be inverted at some points
            ("ideal_to_observed" only).

        Notes
        -----
        The ideal image point relative to the principal point, (xb, yb), has
        p_cam proportional to (xb, yb, -f) with a positive factor (in front:
        p_cam z < 0), so direction = M^T (xb, yb, -f) / |...|.
        """
        c, r = _as_finite_arrays(("col", "row"), (col, row))
        x, y = self.io.px_to_mm(c, r)
        x, y = self.io.undistort(x, y, tol_mm=tol_mm, max_iter=max_iter)
        v = np.stack([x - self.io.x0_mm, y - self.io.y0_mm, np.full(x.shape, -self.io.f_mm)], axis=-1)
        d = v @ self.image_R_local  # M^T v on row vectors
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.broadcast_to(self.position_m, d.shape).copy(), d

    def localize(self, col, row, z_m, *, parallel_tol: float = 1e-12, tol_mm: float = UNDISTORT_TOL_MM,
                 max_iter: int = NEWTON_MAX_ITER):
        """Image to ground on the horizontal plane Z = z_m of the local frame.

        Parameters
        ----------
        col, row : array_like
            Pixels, finite.
        z_m : array_like
            Height of the plane, local frame metres. All three broadcast to ``S``.
        parallel_tol : float
            A ray whose unit direction has |Z component| <= parallel_tol
            (dimensionless, the sine of its elevation) counts as parallel to
            the plane.
        tol_mm, max_iter
            Passed to `FrameIO.undistort`.

        Returns
        -------
        p_m : (*S, 3) ndarray
            Ground points, local ENU metres.

        Raises
        ------
        CheiralityError
            If a ray is parallel to the plane, points away from it, or starts
            on it (camera at Z = z_m): no point in front of the camera lies on
            the plane. ``indices`` are flat over ``S``.
        UndistortionError
            If the distortion cannot be inverted at some points
            ("ideal_to_observed" only).

        Notes
        -----
        Inverse collinearity: with (x, y) the ideal image point relative to the
        principal point and a_ij = M[i-1, j-1],

        .. math::

            X = X_s + (Z - Z_s) \\frac{a_{11} x + a_{21} y - a_{31} f}{a_{13} x + a_{23} y - a_{33} f},\\quad
            Y = Y_s + (Z - Z_s) \\frac{a_{12} x + a_{22} y - a_{32} f}{a_{13} x + a_{23} y - a_{33} f},

        i.e. X = Xs + t d with d = M^T (x, y, -f) and t = (Z - Zs) / d_Z > 0.
        """
        if not parallel_tol >= 0:
            raise ValueError(f"`parallel_tol` must be >= 0, got {parallel_tol!r}")
        c, r, z = _as_finite_arrays(("col", "row", "z_m"), (col, row, z_m))
        origin, d = self.localize_ray(c, r, tol_mm=tol_mm, max_iter=max_iter)
        dz = z - self.position_m[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = dz / d[..., 2]
        bad = (np.abs(d[..., 2]) <= parallel_tol) | ~(t > 0.0)
        if bad.any():
            idx = np.flatnonzero(bad)
            raise CheiralityError(
                f"{idx.size} of {bad.size} ray(s) do not meet the plane Z = `z_m` in front of the camera "
                f"(parallel to it within `parallel_tol`={parallel_tol:g}, pointing away from it, or the camera "
                f"is on it), first flat indices {idx[:10].tolist()}",
                idx,
            )
        p = origin + t[..., None] * d
        p[..., 2] = z  # exact on the plane
        return p

    # -------------------------------------------------------------------- DLT
    def to_dlt(self, *, min_origin_depth_m: float = 1e-6) -> np.ndarray:
        """The 11 DLT coefficients L1..L11 of this camera, in pixels and local frame metres.

        col = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1) and
        row = (L5 X + L6 Y + L7 Z + L8) / (L9 X + L10 Y + L11 Z + 1).

        Parameters
        ----------
        min_origin_depth_m : float
            The normalisation L12 = 1 divides by the signed distance (metres)
            of the local frame origin from the camera plane; below this in
            absolute value it raises.

        Returns
        -------
        L : (11,) ndarray
            L1..L4 in px/m (L4 px), L5..L8 likewise, L9..L11 in 1/m.

        Raises
        ------
        ValueError
            If the IO has distortion (the DLT cannot represent it), or the local
            origin lies (nearly) on the camera plane.

        Notes
        -----
        With F = f / pixel, c0 = cx + x0 / pixel and r0 = cy - y0 / pixel, the
        projective matrix is P = K M [I | -Xs], K = [[-F, 0, c0], [0, F, r0],
        [0, 0, 1]], and L = P.ravel()[:11] / P[2, 3] (Abdel-Aziz and Karara
        1971; Di, Ma and Li 2003, eq. 12, here in pixels).
        """
        io = self.io
        if io.has_distortion:
            coeffs = ", ".join(f"{n}={getattr(io, n):g}" for n in _DISTORTION)
            raise ValueError(f"`io` must have zero distortion for a DLT (it cannot represent it), got {coeffs}")
        K = self._pixel_matrix()
        KM = K @ self.image_R_local
        P = np.concatenate([KM, -(KM @ self.position_m)[:, None]], axis=1)
        if not abs(P[2, 3]) >= min_origin_depth_m:
            raise ValueError(
                f"the local frame origin lies {P[2, 3]:g} m from the camera plane, below "
                f"`min_origin_depth_m`={min_origin_depth_m:g}: the DLT normalisation L12 = 1 is undefined; "
                "use a local origin in the scene"
            )
        return P.reshape(-1)[:11] / P[2, 3]

    def _pixel_matrix(self) -> np.ndarray:
        io = self.io
        F = io.f_mm / io.pixel_size_mm
        c0 = io.centre_col_px + io.x0_mm / io.pixel_size_mm
        r0 = io.centre_row_px - io.y0_mm / io.pixel_size_mm
        return np.array([[-F, 0.0, c0], [0.0, F, r0], [0.0, 0.0, 1.0]])

    @classmethod
    def from_dlt(cls, L, pixel_size_mm: float, n_cols: int, n_rows: int, *, full_output: bool = False):
        """A frame camera (zero distortion) from 11 DLT coefficients in pixels and local frame metres.

        Parameters
        ----------
        L : (11,) array_like
            L1..L11 as in `to_dlt`.
        pixel_size_mm : float
            Pixel side, millimetres (the DLT fixes f / pixel only).
        n_cols, n_rows : int
            Image size, pixels (fixes the image centre, hence x0, y0).
        full_output : bool
            Also return the `DLTDecomposition`.

        Returns
        -------
        camera : FrameCamera
            The nearest square-pixel, no-skew camera: f = sqrt(F_c F_r) *
            pixel, the principal point and the pose of the exact decomposition.
        decomposition : DLTDecomposition
            Only with ``full_output``: the exact decomposition, whose
            ``aspect_residual`` and ``skew_residual`` are zero (to rounding)
            exactly when the DLT is a square-pixel, no-skew frame camera.

        Raises
        ------
        ValueError
            If ``L`` is not 11 finite numbers, or its 3x3 part is singular (no
            projection centre).

        Notes
        -----
        With A the left 3x3 of P = [[L1..L4], [L5..L8], [L9, L10, L11, 1]] and
        b its last column, Xs = -A^-1 b. A = lambda K M; since det M = +1 and
        det K = -F_c F_r < 0, sign(lambda) = -sign(det A) and |lambda| =
        |(L9, L10, L11)|. The rows of A / lambda are then decomposed bottom-up
        (an RQ decomposition by Gram-Schmidt): m3 = a3, r0 = a2.m3, F_r m2 = a2
        - r0 m3, c0 = a1.m3, s = a1.m2, -F_c m1 = a1 - s m2 - c0 m3. Angles
        from `factors.rotations.matrix_to_opk`.
        """
        L = _as_vector("L", L, 11)
        P = np.append(L, 1.0).reshape(3, 4)
        A, b = P[:, :3], P[:, 3]
        det = np.linalg.det(A)
        scale = np.prod(np.linalg.norm(A, axis=1))
        if not abs(det) > 1e-12 * scale:  # relative to Hadamard's bound |det A| <= prod |a_i|
            raise ValueError(f"`L` is degenerate: its 3x3 part is singular (det {det:g}, Hadamard bound {scale:g})")
        position = -np.linalg.solve(A, b)
        lam = -np.sign(det) * np.linalg.norm(A[2])
        q1, q2, m3 = A / lam
        r0 = q2 @ m3
        v2 = q2 - r0 * m3
        Fr = np.linalg.norm(v2)
        m2 = v2 / Fr
        c0 = q1 @ m3
        skew = q1 @ m2
        v1 = q1 - skew * m2 - c0 * m3
        Fc = np.linalg.norm(v1)
        m1 = -v1 / Fc
        M = np.stack([m1, m2, m3])
        F = np.sqrt(Fc * Fr)
        pixel = _finite_scalar("pixel_size_mm", pixel_size_mm, positive=True)
        n_cols = _positive_int("n_cols", n_cols)
        n_rows = _positive_int("n_rows", n_rows)
        io = FrameIO(
            f_mm=F * pixel,
            x0_mm=(c0 - 0.5 * (n_cols - 1)) * pixel,
            y0_mm=(0.5 * (n_rows - 1) - r0) * pixel,
            pixel_size_mm=pixel,
            n_cols=n_cols,
            n_rows=n_rows,
        )
        camera = cls(io, position, np.array(matrix_to_opk(M), dtype=float))
        if not full_output:
            return camera
        M.setflags(write=False)
        position.setflags(write=False)
        return camera, DLTDecomposition(
            focal_col_px=float(Fc),
            focal_row_px=float(Fr),
            skew_px=float(skew),
            principal_col_px=float(c0),
            principal_row_px=float(r0),
            image_R_local=M,
            position_m=position,
            aspect_residual=float(Fr / Fc - 1.0),
            skew_residual=float(skew / F),
        )
