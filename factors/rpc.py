"""The rational polynomial camera (RPC, also RFM): model, orders, Jacobians.

Conventions
-----------
=================  ==========================================================
ground             longitude, latitude in degrees (WGS84), height in metres
                   above the WGS84 ellipsoid; tuples are (lon, lat, h)
image              (col, row) in pixels, col = sample (right), row = line
                   (down); (0, 0) is the centre of the top-left pixel (RPC00B)
normalisation      L = (lon - long_off) / long_scale, P = (lat - lat_off) /
                   lat_scale, H = (h - height_off) / height_scale, and the same
                   for col (samp_*) and row (line_*)
term order         RPC00B: 1 L P H LP LH PH L^2 P^2 H^2 PLH L^3 LP^2 LH^2
                   L^2P P^3 PH^2 L^2H P^2H H^3  (see `TERM_NAMES`)
coefficient vector (80,) = [line_num(20), line_den(20), samp_num(20),
                   samp_den(20)], the order of the RPC00B tag
=================  ==========================================================

The model is

.. math::

    row = line\\_off + line\\_scale \\frac{N_l(L, P, H)}{D_l(L, P, H)},\\qquad
    col = samp\\_off + samp\\_scale \\frac{N_s(L, P, H)}{D_s(L, P, H)}.

Orders 1 and 2 and the common-denominator forms (including the DLT: first
order, common denominator) are the same class with zeroed terms; see
`RPCModel.order`, `RPCModel.same_denominator` and `free_coefficient_mask`.

References
----------
NGA, STDI-0002 Appendix E (RPC00B). Tao, C. V. and Hu, Y. (2001), "A
comprehensive study of the rational function model for photogrammetric
processing", PE&RS 67(12). Di, K., Ma, R. and Li, R. (2003), "Rational
functions and potential for rigorous sensor model recovery", PE&RS 69(1).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from . import _rpc_kernels as _k

__all__ = [
    "TERM_NAMES",
    "TERM_DEGREES",
    "COEFFICIENT_BLOCKS",
    "LOCALIZE_STATUS",
    "RPCModel",
    "RPCInverse",
    "LocalizeResult",
    "LocalizationError",
    "DenominatorError",
    "rpc_terms",
    "rpc_terms_gradient",
    "free_coefficient_mask",
    "n_terms",
]

TERM_NAMES: tuple[str, ...] = (
    "1", "L", "P", "H", "L*P", "L*H", "P*H", "L^2", "P^2", "H^2",
    "P*L*H", "L^3", "L*P^2", "L*H^2", "L^2*P", "P^3", "P*H^2", "L^2*H",
    "P^2*H", "H^3",
)
"""The 20 RPC00B monomials in specification order."""

TERM_DEGREES: tuple[int, ...] = (0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3)
"""Total degree of each term of `TERM_NAMES`."""

COEFFICIENT_BLOCKS: tuple[str, ...] = (
    "line_num_coeff", "line_den_coeff", "samp_num_coeff", "samp_den_coeff",
)
"""Field names of the four polynomials, in coefficient-vector order."""

OFFSET_FIELDS: tuple[str, ...] = (
    "line_off", "samp_off", "lat_off", "long_off", "height_off",
    "line_scale", "samp_scale", "lat_scale", "long_scale", "height_scale",
)

LOCALIZE_STATUS: dict[int, str] = {
    0: "converged",
    1: "iteration cap reached",
    2: "singular Jacobian",
    3: "line search failed: no step reduced the residual",
    4: "non-finite value",
    5: "solution outside the ground domain (see `domain_margin`)",
}
"""Meaning of the per-point status codes returned by `RPCModel.localize`."""

_ORDER_TERMS = {0: 1, 1: 4, 2: 10, 3: 20}


def n_terms(order: int) -> int:
    """Number of monomials of an RPC polynomial of total degree `order` (0-3)."""
    if order not in _ORDER_TERMS:
        raise ValueError(f"`order` must be 0, 1, 2 or 3, got {order!r}")
    return _ORDER_TERMS[order]


def free_coefficient_mask(order: int = 3, same_denominator: bool = False) -> np.ndarray:
    """Which of the 80 coefficients are free parameters of an RPC form.

    Parameters
    ----------
    order : {1, 2, 3}
        Total degree of numerators and denominators.
    same_denominator : bool
        If True the samp denominator is tied to the line denominator, and only
        the line denominator's coefficients are marked free.

    Returns
    -------
    mask : (80,) bool
        In coefficient-vector order. The constant terms of the denominators are
        never free (fixed at 1), so the full cubic has 78 free coefficients,
        the common-denominator cubic 59 and the DLT (order 1, same
        denominator) 11.
    """
    k = n_terms(order)
    m = np.zeros((4, 20), bool)
    m[0, :k] = True
    m[1, 1:k] = True
    m[2, :k] = True
    if not same_denominator:
        m[3, 1:k] = True
    return m.reshape(80)


def _normalise_terms_input(L, P, H):
    L, P, H = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (L, P, H)))
    return L, P, H


def rpc_terms(L, P, H) -> np.ndarray:
    """The 20 RPC00B monomials at normalised coordinates.

    Parameters
    ----------
    L, P, H : array_like
        Normalised longitude, latitude and height (dimensionless), broadcast
        together to shape ``S``.

    Returns
    -------
    terms : (*S, 20) ndarray
        Monomials in `TERM_NAMES` order; a polynomial is ``terms @ coeffs``.
    """
    L, P, H = _normalise_terms_input(L, P, H)
    t = np.empty(L.shape + (20,))
    t[..., 0] = 1.0
    t[..., 1] = L
    t[..., 2] = P
    t[..., 3] = H
    t[..., 4] = L * P
    t[..., 5] = L * H
    t[..., 6] = P * H
    t[..., 7] = L * L
    t[..., 8] = P * P
    t[..., 9] = H * H
    t[..., 10] = P * L * H
    t[..., 11] = L * L * L
    t[..., 12] = L * P * P
    t[..., 13] = L * H * H
    t[..., 14] = L * L * P
    t[..., 15] = P * P * P
    t[..., 16] = P * H * H
    t[..., 17] = L * L * H
    t[..., 18] = P * P * H
    t[..., 19] = H * H * H
    return t


def rpc_terms_gradient(L, P, H) -> np.ndarray:
    """Derivatives of the 20 monomials with respect to (L, P, H).

    Returns
    -------
    dterms : (*S, 20, 3) ndarray
        ``dterms[..., k, j]`` is d term_k / d (L, P, H)[j].
    """
    L, P, H = _normalise_terms_input(L, P, H)
    g = np.zeros(L.shape + (20, 3))
    one = 1.0
    # d/dL
    g[..., 1, 0] = one
    g[..., 4, 0] = P
    g[..., 5, 0] = H
    g[..., 7, 0] = 2 * L
    g[..., 10, 0] = P * H
    g[..., 11, 0] = 3 * L * L
    g[..., 12, 0] = P * P
    g[..., 13, 0] = H * H
    g[..., 14, 0] = 2 * L * P
    g[..., 17, 0] = 2 * L * H
    # d/dP
    g[..., 2, 1] = one
    g[..., 4, 1] = L
    g[..., 6, 1] = H
    g[..., 8, 1] = 2 * P
    g[..., 10, 1] = L * H
    g[..., 12, 1] = 2 * L * P
    g[..., 14, 1] = L * L
    g[..., 15, 1] = 3 * P * P
    g[..., 16, 1] = H * H
    g[..., 18, 1] = 2 * P * H
    # d/dH
    g[..., 3, 2] = one
    g[..., 5, 2] = L
    g[..., 6, 2] = P
    g[..., 9, 2] = 2 * H
    g[..., 10, 2] = P * L
    g[..., 13, 2] = 2 * L * H
    g[..., 16, 2] = 2 * P * H
    g[..., 17, 2] = L * L
    g[..., 18, 2] = P * P
    g[..., 19, 2] = 3 * H * H
    return g


class DenominatorError(ValueError):
    """A denominator of the RPC is (near) zero at some points.

    Attributes
    ----------
    indices : ndarray of int
        Flat indices (C order over the broadcast input shape) of the points.
    """

    def __init__(self, message: str, indices: np.ndarray):
        super().__init__(message)
        self.indices = indices


class LocalizationError(RuntimeError):
    """Image-to-ground iteration did not converge at some points.

    Attributes
    ----------
    indices : ndarray of int
        Flat indices (C order over the broadcast input shape) of the points.
    residual_px : ndarray of float
        Their last max(|dcol|, |drow|) in pixels.
    status : ndarray of int
        Their status codes (see `LOCALIZE_STATUS`).
    """

    def __init__(self, message, indices, residual_px, status):
        super().__init__(message)
        self.indices = indices
        self.residual_px = residual_px
        self.status = status


@dataclass(frozen=True)
class LocalizeResult:
    """Per-point outcome of `RPCModel.localize` with ``full_output=True``.

    Attributes
    ----------
    lon_deg, lat_deg : ndarray
        The solution (input shape); NaN where not converged.
    converged : ndarray of bool
        True where the residual is at most the tolerance.
    residual_px : ndarray
        Final max(|dcol|, |drow|) in pixels.
    iterations : ndarray of int
        Newton iterations used.
    status : ndarray of int
        Codes of `LOCALIZE_STATUS`.
    """

    lon_deg: np.ndarray
    lat_deg: np.ndarray
    converged: np.ndarray
    residual_px: np.ndarray
    iterations: np.ndarray
    status: np.ndarray


def _as_coeffs(name: str, value) -> np.ndarray:
    try:
        a = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be 20 numbers, got {value!r}") from exc
    if a.shape != (20,):
        raise ValueError(f"`{name}` must have 20 coefficients, got {a.size}")
    if not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.isfinite(a)) + 1
        raise ValueError(f"`{name}` has non-finite coefficients at positions {bad.tolist()} (1-based)")
    a.setflags(write=False)
    return a


def _finite_scalar(name: str, value, nonzero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be a number, got {value!r}") from exc
    if not np.isfinite(v):
        raise ValueError(f"`{name}` must be finite, got {v}")
    if nonzero and v == 0.0:
        raise ValueError(f"`{name}` must be non-zero")
    return v


@dataclass(frozen=True, eq=False)
class RPCInverse:
    """An approximate image-to-ground rational polynomial (DIMAP ``Direct_Model``).

    lon = long_off + long_scale * Nlon / Dlon and lat likewise, evaluated at the
    normalised image coordinates with col in the role of L, row in the role of P
    and the normalised height in the role of H, in RPC00B term order. Such
    polynomials are fitted by the vendor and differ from the exact inverse of
    the projection by centimetres; `RPCModel.localize` does not use them.

    Parameters
    ----------
    samp_off, samp_scale, line_off, line_scale : float
        Image normalisation (pixels, RPC00B convention: 0-based).
    long_off, long_scale, lat_off, lat_scale : float
        Ground normalisation (degrees).
    height_off, height_scale : float
        Height normalisation (metres above the WGS84 ellipsoid).
    lon_num_coeff, lon_den_coeff, lat_num_coeff, lat_den_coeff : (20,) array
    """

    samp_off: float
    samp_scale: float
    line_off: float
    line_scale: float
    long_off: float
    long_scale: float
    lat_off: float
    lat_scale: float
    height_off: float
    height_scale: float
    lon_num_coeff: np.ndarray
    lon_den_coeff: np.ndarray
    lat_num_coeff: np.ndarray
    lat_den_coeff: np.ndarray

    def __post_init__(self):
        for name in ("samp_off", "line_off", "long_off", "lat_off", "height_off"):
            object.__setattr__(self, name, _finite_scalar(name, getattr(self, name)))
        for name in ("samp_scale", "line_scale", "long_scale", "lat_scale", "height_scale"):
            object.__setattr__(self, name, _finite_scalar(name, getattr(self, name), nonzero=True))
        for name in ("lon_num_coeff", "lon_den_coeff", "lat_num_coeff", "lat_den_coeff"):
            object.__setattr__(self, name, _as_coeffs(name, getattr(self, name)))

    def __eq__(self, other):
        if not isinstance(other, RPCInverse):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None

    def localize(self, col, row, h_m):
        """Approximate (lon_deg, lat_deg) of image points at heights ``h_m``.

        Parameters
        ----------
        col, row : array_like
            Pixels, RPC00B convention.
        h_m : array_like
            Metres above the WGS84 ellipsoid. All three broadcast together.

        Returns
        -------
        lon_deg, lat_deg : ndarray
        """
        c, r, h = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (col, row, h_m)))
        t = rpc_terms(
            (c - self.samp_off) / self.samp_scale,
            (r - self.line_off) / self.line_scale,
            (h - self.height_off) / self.height_scale,
        )
        lon = self.long_off + self.long_scale * (t @ self.lon_num_coeff) / (t @ self.lon_den_coeff)
        lat = self.lat_off + self.lat_scale * (t @ self.lat_num_coeff) / (t @ self.lat_den_coeff)
        return lon, lat


def _fields_equal(a, b) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def _flat_inputs(*arrays):
    """The broadcast shape and flat contiguous float64 copies/views of ``arrays``.

    Inputs of one shape (a single point, or arrays of equal shape: the common
    cases) skip `np.broadcast_arrays`, about half the cost of a one-point
    `RPCModel.project` call.
    """
    a = [np.asarray(x, dtype=np.float64) for x in arrays]
    shape = a[0].shape
    if any(x.shape != shape for x in a[1:]):
        a = np.broadcast_arrays(*a)
        shape = a[0].shape
    return shape, [np.ascontiguousarray(x).reshape(-1) for x in a]


@dataclass(frozen=True, eq=False)
class RPCModel:
    """A rational polynomial camera: ground (lon, lat, h) to image (col, row).

    Parameters
    ----------
    line_off, samp_off : float
        Image offsets in pixels (RPC00B: (0, 0) is the centre of the top-left
        pixel).
    lat_off, long_off : float
        Ground offsets in degrees.
    height_off : float
        Height offset in metres above the WGS84 ellipsoid.
    line_scale, samp_scale, lat_scale, long_scale, height_scale : float
        Scales in the same units; non-zero, and of either sign (some vendor
        files carry negative latitude scales).
    line_num_coeff, line_den_coeff, samp_num_coeff, samp_den_coeff : (20,) array
        Polynomial coefficients in RPC00B term order (`TERM_NAMES`).
    err_bias, err_rand : float or None
        RPC00B ERR_BIAS and ERR_RAND, metres (RMS horizontal error), if known.
    inverse : RPCInverse or None
        A vendor-supplied approximate image-to-ground model, if any.

    Notes
    -----
    Instances are immutable (coefficient arrays are read-only) and compare
    equal when every field is bit-for-bit equal. The 80-vector view of the
    coefficients is `coefficients`; `with_coefficients` builds a new model
    from one.
    """

    line_off: float
    samp_off: float
    lat_off: float
    long_off: float
    height_off: float
    line_scale: float
    samp_scale: float
    lat_scale: float
    long_scale: float
    height_scale: float
    line_num_coeff: np.ndarray
    line_den_coeff: np.ndarray
    samp_num_coeff: np.ndarray
    samp_den_coeff: np.ndarray
    err_bias: float | None = None
    err_rand: float | None = None
    inverse: RPCInverse | None = field(default=None)

    def __post_init__(self):
        for name in OFFSET_FIELDS[:5]:
            object.__setattr__(self, name, _finite_scalar(name, getattr(self, name)))
        for name in OFFSET_FIELDS[5:]:
            object.__setattr__(self, name, _finite_scalar(name, getattr(self, name), nonzero=True))
        for name in COEFFICIENT_BLOCKS:
            object.__setattr__(self, name, _as_coeffs(name, getattr(self, name)))
        for name in ("samp_off", "line_off", "samp_scale", "line_scale"):
            if not abs(getattr(self, name)) <= 1e8:
                raise ValueError(f"`{name}` must be a number of pixels below 1e8 in magnitude, got {getattr(self, name)}")
        for name in ("height_off", "height_scale"):
            if not abs(getattr(self, name)) <= 1e5:
                raise ValueError(f"`{name}` must be a height in metres below 1e5 in magnitude, got {getattr(self, name)}")
        if not -90.0 <= self.lat_off <= 90.0:
            raise ValueError(f"`lat_off` must be a latitude in [-90, 90] degrees, got {self.lat_off}")
        if not -180.0 <= self.long_off <= 360.0:
            raise ValueError(f"`long_off` must be a longitude in [-180, 360] degrees, got {self.long_off}")
        for name in ("line_den_coeff", "samp_den_coeff"):
            if not np.any(getattr(self, name) != 0.0):
                raise ValueError(f"`{name}` is all zero: the RPC has no denominator (a DLT or polynomial model has "
                                 "a constant 1)")
            if getattr(self, name)[0] == 0.0:
                raise ValueError(f"`{name}` has a constant term of 0: the denominator vanishes at the model's "
                                 "centre (RPC00B denominators have a constant 1)")
        for name in ("err_bias", "err_rand"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _finite_scalar(name, v))
        if self.inverse is not None and not isinstance(self.inverse, RPCInverse):
            raise TypeError(f"`inverse` must be an RPCInverse or None, got {type(self.inverse).__name__}")

    def __eq__(self, other):
        if not isinstance(other, RPCModel):
            return NotImplemented
        return _fields_equal(self, other)

    __hash__ = None

    def __repr__(self) -> str:
        return (
            f"RPCModel(order={self.order}, same_denominator={self.same_denominator}, "
            f"lon={self.long_off:.6f}±{abs(self.long_scale):.6f} deg, "
            f"lat={self.lat_off:.6f}±{abs(self.lat_scale):.6f} deg, "
            f"h={self.height_off:.1f}±{abs(self.height_scale):.1f} m, "
            f"col={self.samp_off:.2f}±{abs(self.samp_scale):.2f} px, "
            f"row={self.line_off:.2f}±{abs(self.line_scale):.2f} px)"
        )

    # ------------------------------------------------------------------ views
    @cached_property
    def _offs(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in OFFSET_FIELDS], dtype=np.float64)

    @cached_property
    def _coef(self) -> np.ndarray:
        return np.ascontiguousarray(np.stack([getattr(self, n) for n in COEFFICIENT_BLOCKS]))

    @property
    def coefficients(self) -> np.ndarray:
        """(80,) copy of the coefficients: line_num, line_den, samp_num, samp_den."""
        return self._coef.reshape(80).copy()

    def with_coefficients(self, coefficients) -> "RPCModel":
        """A new model with the same normalisation and new (80,) coefficients.

        The approximate inverse, if any, is dropped (it no longer matches).
        """
        c = np.asarray(coefficients, dtype=float)
        if c.shape != (80,):
            raise ValueError(f"`coefficients` must have shape (80,), got {c.shape}")
        blocks = dict(zip(COEFFICIENT_BLOCKS, c.reshape(4, 20)))
        return dataclasses.replace(self, inverse=None, **blocks)

    @property
    def order(self) -> int:
        """Highest total degree with a non-zero coefficient in any polynomial (0-3)."""
        nz = np.any(self._coef != 0.0, axis=0)
        deg = [d for d, used in zip(TERM_DEGREES, nz) if used]
        return max(deg) if deg else 0

    @property
    def same_denominator(self) -> bool:
        """True when the line and samp denominators are identical."""
        return bool(np.array_equal(self.line_den_coeff, self.samp_den_coeff))

    @property
    def is_dlt(self) -> bool:
        """True for a first-order, common-denominator model (the 11-parameter DLT)."""
        return self.order <= 1 and self.same_denominator

    # ----------------------------------------------------- normalisation
    def normalise_ground(self, lon_deg, lat_deg, h_m):
        """(L, P, H), the normalised ground coordinates (dimensionless)."""
        return (
            (np.asarray(lon_deg, float) - self.long_off) / self.long_scale,
            (np.asarray(lat_deg, float) - self.lat_off) / self.lat_scale,
            (np.asarray(h_m, float) - self.height_off) / self.height_scale,
        )

    def normalise_image(self, col, row):
        """Normalised (col, row), dimensionless."""
        return (
            (np.asarray(col, float) - self.samp_off) / self.samp_scale,
            (np.asarray(row, float) - self.line_off) / self.line_scale,
        )

    def in_domain(self, lon_deg, lat_deg, h_m, margin: float = 0.1) -> np.ndarray:
        """Whether ground points lie in the normalised box the RPC was fitted on.

        Parameters
        ----------
        lon_deg, lat_deg, h_m : array_like
            Degrees, degrees, metres above the WGS84 ellipsoid; broadcast.
        margin : float
            Allowed excess beyond the unit box, as a fraction of each scale:
            a point passes when |L|, |P|, |H| <= 1 + margin.

        Returns
        -------
        inside : ndarray of bool
        """
        if not margin >= 0:
            raise ValueError(f"`margin` must be >= 0, got {margin}")
        L, P, H = self.normalise_ground(lon_deg, lat_deg, h_m)
        lim = 1.0 + margin
        return (np.abs(L) <= lim) & (np.abs(P) <= lim) & (np.abs(H) <= lim)

    def in_image_domain(self, col, row, margin: float = 0.1) -> np.ndarray:
        """Whether image points lie in the normalised image box (|cn|, |rn| <= 1 + margin)."""
        if not margin >= 0:
            raise ValueError(f"`margin` must be >= 0, got {margin}")
        cn, rn = self.normalise_image(col, row)
        lim = 1.0 + margin
        return (np.abs(cn) <= lim) & (np.abs(rn) <= lim)

    # ------------------------------------------------------------ projection
    def _check_den(self, bad: np.ndarray, den_tol: float):
        if bad.any():
            idx = np.flatnonzero(bad)
            raise DenominatorError(
                f"the RPC's denominator is (nearly) zero (below {den_tol:g}) or not finite at "
                f"{idx.size} point(s), first indices {idx[:10].tolist()}: these points are far outside "
                "the model's ground domain, or the input is not finite",
                idx,
            )

    def project(self, lon_deg, lat_deg, h_m, *, den_tol: float = 1e-10):
        """Ground to image.

        Parameters
        ----------
        lon_deg, lat_deg : array_like
            WGS84 longitude and latitude, degrees.
        h_m : array_like
            Height above the WGS84 ellipsoid, metres. The three broadcast
            together to shape ``S``.
        den_tol : float
            A denominator with absolute value below this (dimensionless, the
            denominators are 1 at the centre for vendor RPCs) raises.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels, RPC00B convention ((0, 0) = centre of the top-left pixel).

        Raises
        ------
        DenominatorError
            Where a denominator is below ``den_tol`` or an input is not finite.
        """
        shape, (lon, lat, h) = _flat_inputs(lon_deg, lat_deg, h_m)
        col = np.empty_like(lon)
        row = np.empty_like(lon)
        bad = np.empty(lon.shape, np.bool_)
        _k.project_kernel(lon, lat, h, self._offs, self._coef, den_tol, col, row, bad)
        self._check_den(bad, den_tol)
        return col.reshape(shape), row.reshape(shape)

    def project_jacobian(self, lon_deg, lat_deg, h_m, *, den_tol: float = 1e-10):
        """Ground to image and its Jacobian with respect to the ground point.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels.
        jac : (*S, 2, 3) ndarray
            d(col, row) / d(lon_deg, lat_deg, h_m): rows col, row; columns in
            pixels per degree, pixels per degree, pixels per metre.

        Raises
        ------
        DenominatorError
            As `project`.
        """
        shape, (lon, lat, h) = _flat_inputs(lon_deg, lat_deg, h_m)
        col = np.empty_like(lon)
        row = np.empty_like(lon)
        jac = np.empty(lon.shape + (2, 3))
        bad = np.empty(lon.shape, np.bool_)
        _k.project_jacobian_kernel(lon, lat, h, self._offs, self._coef, den_tol, col, row, jac, bad)
        self._check_den(bad, den_tol)
        return col.reshape(shape), row.reshape(shape), jac.reshape(shape + (2, 3))

    def coefficient_jacobian(self, lon_deg, lat_deg, h_m) -> np.ndarray:
        """Jacobian of (col, row) with respect to the 80 coefficients.

        Returns
        -------
        jac : (*S, 2, 80) ndarray
            Row 0 is col, row 1 is row; columns in coefficient-vector order
            (line_num, line_den, samp_num, samp_den), pixels per unit
            coefficient. The line rows are zero in the samp blocks and vice
            versa. For a common-denominator form, add the line_den and samp_den
            blocks to get the derivative with respect to the shared one.
        """
        t = rpc_terms(*self.normalise_ground(lon_deg, lat_deg, h_m))
        c = self._coef
        nl, dl, ns, ds = (t @ c[i] for i in range(4))
        jac = np.zeros(t.shape[:-1] + (2, 80))
        jac[..., 1, 0:20] = (self.line_scale / dl)[..., None] * t
        jac[..., 1, 20:40] = (-self.line_scale * nl / dl**2)[..., None] * t
        jac[..., 0, 40:60] = (self.samp_scale / ds)[..., None] * t
        jac[..., 0, 60:80] = (-self.samp_scale * ns / ds**2)[..., None] * t
        return jac

    # ---------------------------------------------------------- localisation
    @cached_property
    def _affine_init(self) -> np.ndarray:
        """(2, 4) affine approximation of the inverse: [L, P] = A @ [1, cn, rn, H].

        Fitted by least squares to ground points that project into (and a
        little beyond) the image box, over the model's height range. The
        region is found in passes: a linearisation at the centre maps the
        image box to a first ground region; the affine fit on it maps the box
        again. This matters for RPCs whose ground box is far larger than the
        image footprint (LAT_SCALE = LONG_SCALE = 1 in some files).
        """
        lon0, lat0, h0 = self.long_off, self.lat_off, self.height_off
        c0, r0, J = self.project_jacobian(lon0, lat0, h0)
        # Jacobian in normalised units: d(cn, rn) / d(L, P, H)
        Jn = J * np.array([self.long_scale, self.lat_scale, self.height_scale])
        Jn = Jn / np.array([[self.samp_scale], [self.line_scale]])
        cn0, rn0 = self.normalise_image(c0, r0)
        Minv = np.linalg.inv(Jn[:, :2])
        A = np.zeros((2, 4))
        A[:, 1:3] = Minv
        A[:, 0] = -Minv @ np.array([cn0, rn0])
        A[:, 3] = -Minv @ Jn[:, 2]
        u = np.linspace(-1.2, 1.2, 9)
        Hs = np.linspace(-1.0, 1.0, 5)
        cn, rn, H = (x.ravel() for x in np.meshgrid(u, u, Hs, indexing="ij"))
        for _ in range(3):
            pairs = self._ground_image_pairs(A, cn, rn, H)
            if pairs is None:
                break
            LP, Y = pairs
            sol, *_ = np.linalg.lstsq(Y[:, :4], LP, rcond=None)
            if not np.all(np.isfinite(sol)):
                break
            A = sol.T
        return np.ascontiguousarray(A)

    def _ground_image_pairs(self, A, cn, rn, H):
        """Exact (L, P) <-> (cn, rn, H) pairs near the image box, by projecting
        the ground points that the affine map ``A`` assigns to (cn, rn, H).

        Returns ``(LP (n, 2), terms (n, 20))`` with the RPC00B monomials of
        (cn, rn, H) as computed by projection, or None if projection fails.
        """
        X = np.stack([np.ones(cn.size), cn, rn, H], axis=1)
        LP = X @ A.T
        lon = self.long_off + self.long_scale * LP[:, 0]
        lat = self.lat_off + self.lat_scale * LP[:, 1]
        h = self.height_off + self.height_scale * H
        try:
            c, r = self.project(lon, lat, h)
        except DenominatorError:
            return None
        ci, ri = self.normalise_image(c, r)
        if not (np.all(np.isfinite(ci)) and np.all(np.isfinite(ri))):
            return None
        return LP, rpc_terms(ci, ri, H)

    @cached_property
    def _guess(self) -> np.ndarray:
        """(4, 20) first guess for `localize`: rows 0-1 a cubic, rows 2-3 the affine.

        Rows 0 and 1 give L and P as RPC00B cubics of (cn, rn, H) (cn in the
        role of L, rn of P), fitted by least squares to exact ground/image
        pairs over the image box and height range widened by 20 %; the kernel
        uses them inside that box (typical first-guess error well below a
        pixel, so Newton needs one or two steps) and the affine map of
        `_affine_init` outside it.
        """
        A = self._affine_init
        g = np.zeros((4, 20))
        g[2:, :4] = A
        g[:2, :4] = A
        u = np.linspace(-1.2, 1.2, 13)
        Hs = np.linspace(-1.2, 1.2, 7)
        cn, rn, H = (x.ravel() for x in np.meshgrid(u, u, Hs, indexing="ij"))
        pairs = self._ground_image_pairs(A, cn, rn, H)
        if pairs is not None:
            LP, T = pairs
            sol, *_ = np.linalg.lstsq(T, LP, rcond=None)
            if np.all(np.isfinite(sol)):
                g[:2] = sol.T
        return np.ascontiguousarray(g)

    def localize(
        self,
        col,
        row,
        h_m,
        *,
        tol_px: float = 1e-8,
        max_iter: int = 50,
        max_halvings: int = 30,
        domain_margin: float | None = 1.0,
        full_output: bool = False,
    ):
        """Image to ground at given heights.

        Solves project(lon, lat, h) = (col, row) for (lon, lat) by a damped
        Newton iteration in normalised ground coordinates with the analytic
        2x2 Jacobian, from a first guess fitted to the model once (a cubic of
        the normalised image coordinates inside the image box widened by 20 %,
        an affine approximation of the inverse outside it). A step is accepted
        when it reduces max(|dcol|, |drow|); otherwise it is halved.

        Parameters
        ----------
        col, row : array_like
            Pixels, RPC00B convention ((0, 0) = centre of the top-left pixel).
        h_m : array_like
            Heights above the WGS84 ellipsoid, metres. The three broadcast to
            shape ``S``.
        tol_px : float
            Convergence when max(|dcol|, |drow|) <= tol_px, pixels. Below about
            1e-10 px the float64 evaluation floor is reached for typical
            satellite RPCs (rows of 10^4 px) and points would be reported as
            not converged.
        max_iter : int
            Cap on Newton iterations per point.
        max_halvings : int
            Cap on step halvings within one iteration.
        domain_margin : float or None
            A converged solution whose normalised longitude or latitude exceeds
            1 + domain_margin in absolute value is reported as failed (status
            5): far outside the box the RPC was fitted on, a root of the
            polynomials is not a physical answer (e.g. GDAL ticket #6162 at
            200 height scales above the offset). None disables the check.
            Heights are not checked: use `in_domain` for that.
        full_output : bool
            If False (default), raise `LocalizationError` when any point fails
            and return (lon_deg, lat_deg). If True, return a `LocalizeResult`
            with per-point flags instead of raising; failed points have NaN
            coordinates.

        Returns
        -------
        lon_deg, lat_deg : (*S) ndarray
            Or a `LocalizeResult` when ``full_output``.

        Raises
        ------
        LocalizationError
            When ``full_output`` is False and any point does not converge,
            listing the failing indices, residuals and reasons.
        """
        if not (tol_px > 0 and np.isfinite(tol_px)):
            raise ValueError(f"`tol_px` must be a positive number of pixels, got {tol_px}")
        if int(max_iter) < 1 or int(max_halvings) < 0:
            raise ValueError(
                f"`max_iter` must be >= 1 and `max_halvings` >= 0, got {max_iter}, {max_halvings}"
            )
        shape, (c, r, h) = _flat_inputs(col, row, h_m)
        # one vectorised guess-and-step for all points, then the damped
        # iteration for those still above tolerance (a few, typically none)
        L = np.empty_like(c)
        P = np.empty_like(c)
        res = np.empty_like(c)
        _k.localize_first_step_kernel(c, r, h, self._offs, self._coef, self._guess, L, P, res)
        lon = self.long_off + self.long_scale * L
        lat = self.lat_off + self.lat_scale * P
        its = np.ones(c.shape, np.int64)
        st = np.zeros(c.shape, np.int64)
        todo = np.flatnonzero(~(res <= tol_px))
        if todo.size:
            ct, rt, ht = c[todo], r[todo], h[todo]
            lo, la, rs_ = (np.empty(todo.size) for _ in range(3))
            it_, s_ = (np.empty(todo.size, np.int64) for _ in range(2))
            _k.localize_kernel(
                ct, rt, ht, self._offs, self._coef, L[todo], P[todo], float(tol_px),
                int(max_iter) - 1, int(max_halvings), lo, la, rs_, it_, s_,
            )
            lon[todo], lat[todo], res[todo], its[todo], st[todo] = lo, la, rs_, it_ + 1, s_
        if domain_margin is not None:
            if not domain_margin >= 0:
                raise ValueError(f"`domain_margin` must be >= 0 or None, got {domain_margin}")
            lim = 1.0 + domain_margin
            outside = (np.abs((lon - self.long_off) / self.long_scale) > lim) | (
                np.abs((lat - self.lat_off) / self.lat_scale) > lim
            )
            st[(st == 0) & outside] = 5
        ok = st == 0
        if full_output:
            lon[~ok] = np.nan
            lat[~ok] = np.nan
            return LocalizeResult(
                lon.reshape(shape), lat.reshape(shape), ok.reshape(shape),
                res.reshape(shape), its.reshape(shape), st.reshape(shape),
            )
        if not ok.all():
            idx = np.flatnonzero(~ok)
            codes, counts = np.unique(st[idx], return_counts=True)
            why = ", ".join(f"{n} {LOCALIZE_STATUS[int(k)]}" for k, n in zip(codes, counts))
            raise LocalizationError(
                f"localisation did not converge to {tol_px:g} px at {idx.size} of "
                f"{c.size} point(s) ({why}); first flat indices {idx[:10].tolist()}, "
                f"residuals {np.round(res[idx[:10]], 6).tolist()} px. Pass "
                "full_output=True for per-point flags.",
                idx, res[idx], st[idx],
            )
        return lon.reshape(shape), lat.reshape(shape)
