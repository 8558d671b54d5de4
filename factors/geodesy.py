"""Geodetic, body-fixed (ECEF) and local east-north-up (ENU) coordinates, with Jacobians.

Estimation happens in a local ENU frame in metres about a scene origin
(`LocalFrame`); results are reported in (lon, lat, h). The ellipsoid is a
property of the frame (`Ellipsoid`, `WGS84` by default): Mars, the Moon or
Vesta from a camera's radii (`Ellipsoid.from_radii`), the same formulas.

Conventions
-----------
=============  ===============================================================
ellipsoid      WGS84 unless a frame says otherwise: a = 6378137.0 m,
               1/f = 298.257223563 (NIMA TR8350.2); other bodies by their
               semi-axes (a, a, b), e.g. Mars 3396190 / 3376200 m (IAU)
geodetic       (lon_deg, lat_deg, h_m): longitude (positive east) and
               geodetic (ellipsoid-normal; for other bodies planetographic-
               like, but east-positive) latitude in degrees, height in
               metres above the ellipsoid (not the geoid); lon out of the
               inverse in (-180, 180], lat in [-90, 90]
ECEF           p_ecef (..., 3) metres, body-centred body-fixed (EPSG:4978
               for the Earth): +X towards (lon 0, lat 0), +Y towards
               (lon 90, lat 0), +Z towards the north pole
ENU            p_enu (..., 3) metres about an origin: east, north, up (along
               the ellipsoid normal at the origin); right-handed
rotation       R (..., 3, 3) has rows e, n, u (unit vectors in ECEF), so
               p_enu = R @ (p_ecef - origin_ecef)
Jacobians      J (..., 3, 3), J[..., i, j] = d out_i / d in_j, with in and
               out in the units of the names above (metres per degree for
               d p_enu / d lon_deg, degrees per metre for the inverse)
shapes         inputs broadcast together; "..." is the broadcast shape
=============  ===============================================================

Geodetic <-> ECEF goes through pyproj (PROJ's ``cart`` conversion). The closed
forms below are kept for the Jacobians, for `metres_per_degree` and for one
Newton step that polishes PROJ's inverse (see `ecef2geodetic`):

.. math::

    N(\\varphi) = \\frac{a}{\\sqrt{1 - e^2 \\sin^2\\varphi}},\\qquad
    M(\\varphi) = \\frac{a (1 - e^2)}{(1 - e^2 \\sin^2\\varphi)^{3/2}},

    X = (N + h)\\cos\\varphi\\cos\\lambda,\\quad
    Y = (N + h)\\cos\\varphi\\sin\\lambda,\\quad
    Z = (N (1 - e^2) + h)\\sin\\varphi,

    \\frac{\\partial p}{\\partial \\lambda} = (N + h)\\cos\\varphi\\,\\hat e,\\quad
    \\frac{\\partial p}{\\partial \\varphi} = (M + h)\\,\\hat n,\\quad
    \\frac{\\partial p}{\\partial h} = \\hat u,

with :math:`\\hat e, \\hat n, \\hat u` the ENU unit vectors at the point
(the rows of `enu_rotation`). Since they are orthonormal,
:math:`d p_{enu} / d(\\lambda, \\varphi, h) = R_0 R_p^T S` with
:math:`S = \\mathrm{diag}((N + h)\\cos\\varphi, M + h, 1)` (per radian), and
its inverse is :math:`S^{-1} R_p R_0^T` in closed form.

References
----------
NIMA TR8350.2 (3rd ed., 2000), "Department of Defense World Geodetic System
1984", Table 3.1 (defining parameters) and Table 3.3 (derived constants).
Torge, W. and Mueller, J. (2012), "Geodesy", 4th ed., de Gruyter: ellipsoidal
coordinates and radii of curvature. PROJ documentation, "Geocentric
conversion (cart)" and "Topocentric conversion".
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = [
    "Ellipsoid",
    "WGS84",
    "WGS84_A_M",
    "WGS84_INV_F",
    "WGS84_F",
    "WGS84_B_M",
    "WGS84_E2",
    "WGS84_GM_M3_S2",
    "WGS84_OMEGA_E_RAD_S",
    "SPEED_OF_LIGHT_M_S",
    "geodetic2ecef",
    "ecef2geodetic",
    "enu_rotation",
    "metres_per_degree",
    "LocalFrame",
    "frame_from_dict",
]

# --- WGS84 ellipsoid: the one place these constants live. -------------------
WGS84_A_M: float = 6378137.0
"""Semi-major axis a, metres (NIMA TR8350.2, Table 3.1)."""

WGS84_INV_F: float = 298.257223563
"""Inverse flattening 1/f, dimensionless (NIMA TR8350.2, Table 3.1)."""

WGS84_F: float = 1.0 / WGS84_INV_F
"""Flattening f = (a - b) / a."""

WGS84_B_M: float = WGS84_A_M * (1.0 - WGS84_F)
"""Semi-minor axis b = a (1 - f) = 6356752.3142 m (TR8350.2, Table 3.3)."""

WGS84_E2: float = WGS84_F * (2.0 - WGS84_F)
"""First eccentricity squared e^2 = f (2 - f) = 6.69437999014e-3 (TR8350.2, Table 3.3)."""

WGS84_GM_M3_S2: float = 3.986004418e14
"""Earth's gravitational constant GM (atmosphere included), m^3/s^2 (NIMA TR8350.2, Table 3.1)."""

WGS84_OMEGA_E_RAD_S: float = 7.292115e-5
"""Angular velocity of the Earth omega_E, rad/s (WGS84 defining parameter, NIMA TR8350.2, Table 3.1)."""

SPEED_OF_LIGHT_M_S: float = 299_792_458.0
"""Speed of light in vacuum, m/s (exact by the SI definition of the metre)."""

_DEG = np.pi / 180.0  # radians per degree



@dataclass(frozen=True)
class Ellipsoid:
    """A body's reference ellipsoid of revolution, semi-axes (a, a, b).

    Parameters
    ----------
    a_m : float
        Equatorial semi-axis a, metres (> 0).
    b_m : float
        Polar semi-axis b, metres (0 < b <= a: oblate or a sphere).
    name : str
        A label for messages ("WGS84", "Mars", the ISD's body); not compared:
        two ellipsoids are equal when their axes are.
    """

    a_m: float
    b_m: float
    name: str = dataclasses.field(default="", compare=False)

    def __post_init__(self):
        for k in ("a_m", "b_m"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"`{k}` of an ellipsoid must be a finite number of metres > 0, got {v!r}")
            object.__setattr__(self, k, float(v))
        if self.b_m > self.a_m:
            raise ValueError(f"the polar semi-axis b_m {self.b_m} m exceeds the equatorial a_m {self.a_m} m: "
                             "only oblate ellipsoids and spheres are supported")
        object.__setattr__(self, "name", str(self.name))

    @property
    def e2(self) -> float:
        """First eccentricity squared, e^2 = 1 - (b / a)^2 (dimensionless; WGS84's f (2 - f) to the bit)."""
        return WGS84_E2 if self.is_wgs84 else 1.0 - (self.b_m / self.a_m) ** 2

    @property
    def is_wgs84(self) -> bool:
        """True for the WGS84 axes (to 1 micrometre)."""
        return abs(self.a_m - WGS84_A_M) < 1e-6 and abs(self.b_m - WGS84_B_M) < 1e-6

    def label(self) -> str:
        """The name, or the axes when it has none (for messages)."""
        return self.name or f"a = {self.a_m:.3f} m, b = {self.b_m:.3f} m"

    @classmethod
    def from_radii(cls, a_m, b_m, name: str = "") -> "Ellipsoid":
        """The ellipsoid of semi-axes (a_m, a_m, b_m) metres; `WGS84` itself when they are WGS84's."""
        e = cls(a_m, b_m, name)
        return WGS84 if e.is_wgs84 and not name else e

    def to_dict(self) -> dict:
        """{"name", "a_m", "b_m"} (JSON-ready)."""
        return {"name": self.name, "a_m": self.a_m, "b_m": self.b_m}

    @classmethod
    def from_dict(cls, d, where: str = "ellipsoid") -> "Ellipsoid":
        """Inverse of `to_dict` (ValueError naming ``where`` and the field)."""
        if not isinstance(d, dict):
            raise ValueError(f"`{where}` must be a JSON object with a_m and b_m, got {type(d).__name__}")
        bad = sorted(set(d) - {"name", "a_m", "b_m"})
        if bad:
            raise ValueError(f"`{where}` has unknown field(s) {bad}; expected name, a_m, b_m")
        for k in ("a_m", "b_m"):
            if k not in d:
                raise ValueError(f"`{where}` lacks `{k}` (metres)")
        try:
            e = cls(d["a_m"], d["b_m"], d.get("name", ""))
        except ValueError as exc:
            raise ValueError(f"`{where}`: {exc}") from None
        known = _BODY_RADII_M.get(e.name.strip().lower())
        if known is not None and (abs(e.a_m - known[0]) > 0.01 * known[0] or abs(e.b_m - known[1]) > 0.01 * known[0]):
            raise ValueError(f"`{where}`: named {e.name!r}, whose radii are about a = {known[0]:.0f} m, "
                             f"b = {known[1]:.0f} m, but gives a = {e.a_m:.0f} m, b = {e.b_m:.0f} m")
        return e


WGS84 = Ellipsoid(WGS84_A_M, WGS84_B_M, "WGS84")
"""The WGS84 ellipsoid (NIMA TR8350.2), every frame's default."""

_BODY_RADII_M = {"wgs84": (WGS84_A_M, WGS84_B_M), "earth": (WGS84_A_M, WGS84_B_M),
                 "mars": (3396190.0, 3376200.0), "moon": (1737400.0, 1737400.0)}
# names an ellipsoid read from a file may carry, with their bodies' radii (IAU 2015 for Mars and the
# Moon): a name that contradicts the radii by more than 1 % is refused (a Mars frame labelled Earth)


def _polish_min_h(ell: Ellipsoid) -> float:
    # Heights below which the Newton polish of `ecef2geodetic` is skipped: there
    # M + h can approach 0 (points near the body's centre, where geodetic
    # coordinates are ill-conditioned anyway). M >= a (1 - e^2).
    return -0.5 * ell.a_m


# --- validation --------------------------------------------------------------
def _as_finite(name: str, value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be real numbers, got {type(value).__name__}") from exc
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(
            f"`{name}` must be finite, got {idx.size} non-finite value(s), "
            f"first {arr.flat[idx[0]]} at flat index {idx[0]}"
        )
    return arr


def _check_lat(name: str, lat_deg: np.ndarray) -> None:
    out = np.abs(lat_deg) > 90.0
    if out.any():
        i = np.flatnonzero(out)[0]
        raise ValueError(f"`{name}` must lie in [-90, 90] degrees, got {lat_deg.flat[i]} at flat index {i}")


def _ellipsoid(ellipsoid) -> Ellipsoid:
    if not isinstance(ellipsoid, Ellipsoid):
        raise TypeError(f"`ellipsoid` must be an Ellipsoid, got {type(ellipsoid).__name__}")
    return ellipsoid


def _geodetic_inputs(lon_deg, lat_deg, h_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lon = _as_finite("lon_deg", lon_deg)
    lat = _as_finite("lat_deg", lat_deg)
    h = _as_finite("h_m", h_m)
    _check_lat("lat_deg", lat)
    try:
        return tuple(np.broadcast_arrays(lon, lat, h))
    except ValueError:
        raise ValueError(
            f"`lon_deg`, `lat_deg` and `h_m` must broadcast together, got shapes "
            f"{lon.shape}, {lat.shape}, {h.shape}"
        ) from None


def _points(name: str, p) -> np.ndarray:
    try:
        arr = np.asarray(p, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be an array of shape (..., 3), got {type(p).__name__}") from exc
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"`{name}` must have shape (..., 3), got {arr.shape}")
    return _as_finite(name, arr)


# --- closed forms (radians, metres) -----------------------------------------
def _radii(sin_phi: np.ndarray, ell: Ellipsoid = None) -> tuple[np.ndarray, np.ndarray]:
    """Prime-vertical radius N and meridian radius M, metres."""
    ell = WGS84 if ell is None else ell
    e2 = ell.e2
    w2 = 1.0 - e2 * sin_phi**2
    n = ell.a_m / np.sqrt(w2)
    return n, n * (1.0 - e2) / w2


def _scales(phi: np.ndarray, h: np.ndarray, ell: Ellipsoid = None) -> np.ndarray:
    """(..., 3): |d p / d lon_deg| m/deg, |d p / d lat_deg| m/deg, |d p / d h_m| = 1."""
    n, m = _radii(np.sin(phi), ell)
    return np.stack(
        [(n + h) * np.cos(phi) * _DEG, (m + h) * _DEG, np.ones_like(phi)], axis=-1
    )


def _enu_rotation_rad(lam: np.ndarray, phi: np.ndarray) -> np.ndarray:
    sl, cl, sp, cp = np.sin(lam), np.cos(lam), np.sin(phi), np.cos(phi)
    east = np.stack([-sl, cl, np.zeros_like(sl)], axis=-1)
    north = np.stack([-sp * cl, -sp * sl, cp], axis=-1)
    up = np.stack([cp * cl, cp * sl, sp], axis=-1)
    return np.stack([east, north, up], axis=-2)


# --- pyproj ------------------------------------------------------------------
@functools.lru_cache(maxsize=16)
def _transformer(a_m: float, b_m: float):
    """(lon, lat, h) <-> (X, Y, Z) on the ellipsoid (a, a, b), built on first use: EPSG:4979 ->
    EPSG:4978 for WGS84, PROJ's ``longlat`` -> ``geocent`` on the axes otherwise.

    pyproj >= 3.1 Transformers are thread-safe, so one per ellipsoid is shared.
    """
    import pyproj

    if Ellipsoid(a_m, b_m).is_wgs84:
        return pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    axes = f"+a={a_m!r} +b={b_m!r} +no_defs +type=crs"
    return pyproj.Transformer.from_crs(pyproj.CRS(f"+proj=longlat {axes}"),
                                       pyproj.CRS(f"+proj=geocent {axes} +units=m"), always_xy=True)


def _geodetic_ecef_transformer(ell: Ellipsoid = None):
    ell = WGS84 if ell is None else ell
    return _transformer(ell.a_m, ell.b_m)


def _geodetic2ecef(lon: np.ndarray, lat: np.ndarray, h: np.ndarray, ell: Ellipsoid = None) -> np.ndarray:
    x, y, z = _geodetic_ecef_transformer(ell).transform(
        lon.ravel(), lat.ravel(), h.ravel(), errcheck=True
    )
    return np.stack([x, y, z], axis=-1).reshape(lon.shape + (3,))


def _ecef2geodetic(p: np.ndarray, ell: Ellipsoid = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ell = WGS84 if ell is None else ell
    shape = p.shape[:-1]
    flat = p.reshape(-1, 3)
    x, y, z = flat[:, 0], flat[:, 1], flat[:, 2]
    lon, lat, h = _geodetic_ecef_transformer(ell).transform(
        x, y, z, direction="INVERSE", errcheck=True
    )
    lon, lat, h = (np.asarray(v, dtype=np.float64) for v in (lon, lat, h))
    # Newton steps on (lat, h) in the meridian plane, with the closed-form
    # forward model and its orthogonal Jacobian (d rho, d z) = (M + h) n d phi
    # + u d h. Longitude from PROJ is atan2(Y, X) and needs no polish. One step
    # on WGS84 (float64 rounding after it); up to six on other bodies (PROJ's
    # single step is 3 m off on Vesta's e^2 = 0.37 ellipsoid; two steps bring
    # it to nanometres).
    rho = np.hypot(x, y)
    ok = h > _polish_min_h(ell)
    for _ in range(1 if ell.is_wgs84 else 6):
        phi = lat * _DEG
        sp, cp = np.sin(phi), np.cos(phi)
        n, m = _radii(sp, ell)
        d_rho = rho - (n + h) * cp
        d_z = z - (n * (1.0 - ell.e2) + h) * sp
        d_phi = np.where(ok, (cp * d_z - sp * d_rho) / np.where(ok, m + h, 1.0), 0.0)
        d_h = np.where(ok, cp * d_rho + sp * d_z, 0.0)
        lat = np.clip(lat + d_phi / _DEG, -90.0, 90.0)
        h = h + d_h
        if not ell.is_wgs84 and np.all(np.abs(d_h) < 1e-9 * ell.a_m):
            break
    return lon.reshape(shape), lat.reshape(shape), h.reshape(shape)


# --- public functions -------------------------------------------------------
def geodetic2ecef(lon_deg, lat_deg, h_m, ellipsoid: Ellipsoid = WGS84) -> np.ndarray:
    """Geodetic coordinates to ECEF (body-fixed).

    Parameters
    ----------
    lon_deg, lat_deg : array_like
        Longitude and geodetic latitude, degrees; |lat_deg| <= 90.
    h_m : array_like
        Height above the ellipsoid, metres. The three broadcast to a
        shape (...).
    ellipsoid : Ellipsoid
        Default `WGS84`.

    Returns
    -------
    p_ecef : ndarray, shape (..., 3)
        ECEF (X, Y, Z), metres.

    Raises
    ------
    ValueError
        If an input is not finite, a latitude is outside [-90, 90] degrees,
        or the inputs do not broadcast.

    Notes
    -----
    Computed by pyproj (EPSG:4979 -> EPSG:4978); it agrees with the closed
    form in the module docstring to float64 rounding (~1 nm at the Earth's
    radius).
    """
    return _geodetic2ecef(*_geodetic_inputs(lon_deg, lat_deg, h_m), _ellipsoid(ellipsoid))


def ecef2geodetic(p_ecef, ellipsoid: Ellipsoid = WGS84) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF (body-fixed) to geodetic coordinates.

    Parameters
    ----------
    p_ecef : array_like, shape (..., 3)
        ECEF (X, Y, Z), metres.
    ellipsoid : Ellipsoid
        Default `WGS84`.

    Returns
    -------
    lon_deg : ndarray, shape (...)
        Longitude in (-180, 180] degrees (0 on the polar axis).
    lat_deg : ndarray, shape (...)
        Geodetic latitude in [-90, 90] degrees.
    h_m : ndarray, shape (...)
        Height above the ellipsoid, metres.

    Raises
    ------
    ValueError
        If `p_ecef` does not have last dimension 3 or is not finite.

    Notes
    -----
    pyproj (EPSG:4978 -> EPSG:4979) gives the solution; PROJ's ``cart``
    inverse is a single non-iterative step whose error grows with height
    (measured with PROJ 9.5: ~1e-6 m in h at 10 km, ~1e-4 m at 100 km). One
    Newton step on (lat, h) with the closed-form forward model then brings
    the round trip with `geodetic2ecef` to float64 rounding (nanometres) at
    any height above -a/2 (closer to the Earth's centre the step is skipped
    and PROJ's value returned).
    """
    return _ecef2geodetic(_points("p_ecef", p_ecef), _ellipsoid(ellipsoid))


def enu_rotation(lon_deg, lat_deg) -> np.ndarray:
    """Rotation from ECEF to the local east-north-up axes at (lon, lat).

    Parameters
    ----------
    lon_deg, lat_deg : array_like
        Longitude and geodetic latitude, degrees; broadcast to (...).

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
        Rows are the east, north and up unit vectors expressed in ECEF, so
        ``p_enu = R @ (p_ecef - origin_ecef)`` and ``R.T`` maps back. At the
        poles east is (-sin lon, cos lon, 0), i.e. set by `lon_deg`.

    Raises
    ------
    ValueError
        If an input is not finite, a latitude is outside [-90, 90] degrees,
        or the inputs do not broadcast.
    """
    lon, lat, _ = _geodetic_inputs(lon_deg, lat_deg, 0.0)
    return _enu_rotation_rad(lon * _DEG, lat * _DEG)


def metres_per_degree(lat_deg, h_m=0.0, ellipsoid: Ellipsoid = WGS84) -> tuple[np.ndarray, np.ndarray]:
    """Length of one degree of longitude and of latitude at a latitude.

    Parameters
    ----------
    lat_deg : array_like
        Geodetic latitude, degrees.
    h_m : array_like, default 0.0
        Height above the ellipsoid, metres (0: on the ellipsoid).
        Broadcasts with `lat_deg` to (...).
    ellipsoid : Ellipsoid
        Default `WGS84`.

    Returns
    -------
    m_per_deg_lon : ndarray, shape (...)
        (N + h) cos(lat) pi / 180, metres per degree of longitude.
    m_per_deg_lat : ndarray, shape (...)
        (M + h) pi / 180, metres per degree of latitude (M the meridian
        radius of curvature).

    Raises
    ------
    ValueError
        If an input is not finite or a latitude is outside [-90, 90] degrees.

    Notes
    -----
    These are the local scales (derivatives), not arc lengths over a finite
    degree. At the equator on the ellipsoid, 2 pi a / 360 = 111319.49 m per
    degree of longitude and 110574.27 m per degree of latitude.
    """
    _, lat, h = _geodetic_inputs(0.0, lat_deg, h_m)
    s = _scales(lat * _DEG, h, _ellipsoid(ellipsoid))
    return s[..., 0], s[..., 1]


# --- the local frame ---------------------------------------------------------
@dataclass(frozen=True)
class LocalFrame:
    """A local east-north-up frame in metres about an origin on a body's ellipsoid.

    Parameters
    ----------
    lon_deg, lat_deg : float
        Origin longitude and geodetic latitude, degrees; |lat_deg| <= 90.
    h_m : float
        Origin height above the ellipsoid, metres.
    ellipsoid : Ellipsoid
        The body's ellipsoid, default `WGS84`: every geodetic coordinate in
        and out of the frame refers to it.

    Raises
    ------
    ValueError
        If a field is not a finite scalar or |lat_deg| > 90.

    Notes
    -----
    ``p_enu = R @ (p_ecef - origin_ecef)`` with ``R = enu_rotation(lon_deg,
    lat_deg)`` (`rotation`). Up is the ellipsoid normal at the origin, so the
    frame is the tangent plane there: points far away sit below the E-N
    plane (about -d^2 / (2 R) metres at distance d).
    """

    lon_deg: float
    lat_deg: float
    h_m: float
    ellipsoid: Ellipsoid = WGS84

    def __post_init__(self):
        for name in ("lon_deg", "lat_deg", "h_m"):
            v = _as_finite(name, getattr(self, name))
            if v.ndim != 0:
                raise ValueError(f"`{name}` must be a scalar, got shape {v.shape}")
            object.__setattr__(self, name, float(v))
        _check_lat("lat_deg", np.asarray(self.lat_deg))
        _ellipsoid(self.ellipsoid)

    def __repr__(self) -> str:
        body = "" if self.ellipsoid.is_wgs84 else f", ellipsoid={self.ellipsoid.label()}"
        return f"LocalFrame(lon_deg={self.lon_deg}, lat_deg={self.lat_deg}, h_m={self.h_m}{body})"

    def to_dict(self) -> dict:
        """{"lon_deg", "lat_deg", "h_m"} and, off WGS84, "ellipsoid" (JSON-ready)."""
        d = {"lon_deg": self.lon_deg, "lat_deg": self.lat_deg, "h_m": self.h_m}
        if not self.ellipsoid.is_wgs84:
            d["ellipsoid"] = self.ellipsoid.to_dict()
        return d

    @cached_property
    def origin_ecef(self) -> np.ndarray:
        """(3,) ECEF of the origin, metres (read-only)."""
        p = _geodetic2ecef(*(np.asarray(v) for v in (self.lon_deg, self.lat_deg, self.h_m)), self.ellipsoid)
        p.setflags(write=False)
        return p

    @cached_property
    def rotation(self) -> np.ndarray:
        """(3, 3) ECEF -> ENU rotation at the origin, rows e, n, u (read-only)."""
        r = _enu_rotation_rad(np.asarray(self.lon_deg * _DEG), np.asarray(self.lat_deg * _DEG))
        r.setflags(write=False)
        return r

    def ecef2enu(self, p_ecef) -> np.ndarray:
        """ECEF (..., 3) metres to ENU (..., 3) metres about the origin."""
        return self._ecef2enu(_points("p_ecef", p_ecef))

    def enu2ecef(self, p_enu) -> np.ndarray:
        """ENU (..., 3) metres about the origin to ECEF (..., 3) metres."""
        return self._enu2ecef(_points("p_enu", p_enu))

    def geodetic2enu(self, lon_deg, lat_deg, h_m) -> np.ndarray:
        """Geodetic to ENU.

        Parameters
        ----------
        lon_deg, lat_deg : array_like
            Longitude and geodetic latitude, degrees.
        h_m : array_like
            Height above the frame's ellipsoid, metres. Broadcast to (...).

        Returns
        -------
        p_enu : ndarray, shape (..., 3)
            East, north, up about the origin, metres.
        """
        return self._ecef2enu(_geodetic2ecef(*_geodetic_inputs(lon_deg, lat_deg, h_m), self.ellipsoid))

    def enu2geodetic(self, p_enu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ENU to geodetic.

        Parameters
        ----------
        p_enu : array_like, shape (..., 3)
            East, north, up about the origin, metres.

        Returns
        -------
        lon_deg, lat_deg, h_m : ndarray, shape (...)
            Longitude in (-180, 180] and geodetic latitude, degrees; height
            above the frame's ellipsoid, metres.
        """
        return _ecef2geodetic(self._enu2ecef(_points("p_enu", p_enu)), self.ellipsoid)

    def geodetic2enu_jacobian(self, lon_deg, lat_deg, h_m) -> tuple[np.ndarray, np.ndarray]:
        """ENU position and its Jacobian with respect to (lon_deg, lat_deg, h_m).

        Parameters
        ----------
        lon_deg, lat_deg : array_like
            Longitude and geodetic latitude, degrees.
        h_m : array_like
            Height above the frame's ellipsoid, metres. Broadcast to (...).

        Returns
        -------
        p_enu : ndarray, shape (..., 3)
            East, north, up about the origin, metres.
        J : ndarray, shape (..., 3, 3)
            ``J[..., i, j] = d p_enu[i] / d (lon_deg, lat_deg, h_m)[j]``:
            columns in metres per degree, metres per degree, metres per
            metre.

        Notes
        -----
        ``J = R_0 R_p^T diag((N + h) cos(lat) pi / 180, (M + h) pi / 180, 1)``
        with R_0, R_p the ENU rotations at the origin and at the point,
        analytic; see the module docstring. At a pole the longitude column
        vanishes (to ~1e-11 m/deg).
        """
        lon, lat, h = _geodetic_inputs(lon_deg, lat_deg, h_m)
        p_enu = self._ecef2enu(_geodetic2ecef(lon, lat, h, self.ellipsoid))
        lam, phi = lon * _DEG, lat * _DEG
        r_p = _enu_rotation_rad(lam, phi)
        jac = (self.rotation @ np.swapaxes(r_p, -1, -2)) * _scales(phi, h, self.ellipsoid)[..., None, :]
        return p_enu, jac

    def enu2geodetic_jacobian(self, p_enu) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Geodetic coordinates and their Jacobian with respect to p_enu.

        Parameters
        ----------
        p_enu : array_like, shape (..., 3)
            East, north, up about the origin, metres.

        Returns
        -------
        lon_deg, lat_deg, h_m : ndarray, shape (...)
            As `enu2geodetic`.
        J : ndarray, shape (..., 3, 3)
            ``J[..., i, j] = d (lon_deg, lat_deg, h_m)[i] / d p_enu[j]``:
            rows in degrees per metre, degrees per metre, metres per metre;
            the inverse of `geodetic2enu_jacobian` at the same point.

        Notes
        -----
        ``J = diag(1 / S) R_p R_0^T`` in closed form (no matrix inverse).
        Longitude is singular at the poles: there the first row is huge
        (~1e11 deg/m) rather than infinite, since cos(radians(90)) ~ 6e-17.
        """
        lon, lat, h = _ecef2geodetic(self._enu2ecef(_points("p_enu", p_enu)), self.ellipsoid)
        lam, phi = lon * _DEG, lat * _DEG
        r_p = _enu_rotation_rad(lam, phi)
        jac = (r_p @ self.rotation.T) / _scales(phi, h, self.ellipsoid)[..., :, None]
        return lon, lat, h, jac

    @classmethod
    def from_dict(cls, d, where: str = "frame") -> "LocalFrame":
        """Inverse of `to_dict`; ValueError naming ``where`` and the field (see `frame_from_dict`)."""
        return frame_from_dict(d, where)

    # Unvalidated kernels shared by the methods above.
    def _ecef2enu(self, p_ecef: np.ndarray) -> np.ndarray:
        return (p_ecef - self.origin_ecef) @ self.rotation.T

    def _enu2ecef(self, p_enu: np.ndarray) -> np.ndarray:
        return p_enu @ self.rotation + self.origin_ecef


def frame_from_dict(d, where: str = "frame") -> LocalFrame:
    """A `LocalFrame` from its JSON form {"lon_deg", "lat_deg", "h_m"[, "ellipsoid"]}.

    Raises
    ------
    ValueError
        Not an object, a missing, unknown or non-numeric field, a latitude
        beyond 90 degrees, a bad ellipsoid; the message names ``where`` and
        the field.
    """
    if not isinstance(d, dict):
        raise ValueError(f"`{where}` must be a JSON object with lon_deg, lat_deg, h_m, got {type(d).__name__}")
    bad = sorted(set(d) - {"lon_deg", "lat_deg", "h_m", "ellipsoid"})
    if bad:
        raise ValueError(f"`{where}` has unknown field(s) {bad}; expected lon_deg, lat_deg, h_m and optionally "
                         "ellipsoid")
    vals = []
    for k in ("lon_deg", "lat_deg", "h_m"):
        if k not in d:
            raise ValueError(f"`{where}` lacks `{k}`")
        v = d[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ValueError(f"`{where}.{k}` must be a finite number, got {v!r}")
        vals.append(float(v))
    ell = WGS84 if d.get("ellipsoid") is None else Ellipsoid.from_dict(d["ellipsoid"], f"{where}.ellipsoid")
    try:
        return LocalFrame(*vals, ell)
    except ValueError as exc:
        raise ValueError(f"`{where}`: {exc}") from None
