"""Rigorous pushbroom model from ephemeris and attitude quaternions, in ECEF, with 23 corrections.

The physical model of a DigitalGlobe (Maxar) Basic/Stereo 1B image: the sensor
position and velocity are interpolated from the ephemeris (EPH) samples, the
attitude from the quaternion (ATT) samples, the line time from the time-line
table (TLC), and the imaging ray of a detector comes from the camera geometry
(GEO). The de Venecia, Paderes and Walker (2006) adjustable form adds 23
corrections; velocity aberration, the light time and atmospheric refraction
are applied to the ray. `factors.dg_isd.read_dg_isd` builds it from an ISD
XML file.

Conventions
-----------
==============  ==============================================================
ground          ECEF (WGS84, EPSG:4978) metres inside; (lon_deg, lat_deg, h_m)
                at the boundary, heights above the WGS84 ellipsoid
image           (col, row) pixels, (0, 0) the centre of the top-left pixel
                (the RPC00B convention); col = detector index, row = line
time            t seconds from `SupportData.epoch_utc` (UTC);
                ``t(row)`` piecewise linear through the TLC table;
                ``Tc = t(row) - t(centre_row)`` with centre_row =
                (n_rows - 1) / 2 is the time of the corrections' polynomials
quaternion      (q1, q2, q3, q4) = (vector, scalar), unit; `quaternion_matrix`
                R(q) maps spacecraft-body vectors to ECEF, ``v_ecef = R v_body``
                (verified against the vendor RPC: the transpose points the
                camera away from the Earth). The camera quaternion (GEO QCS)
                maps camera to body the same way
camera frame    mm; the imaging vector (sensor towards the ground) of detector
                ``col`` is ``a = (DETORIGINX, DETORIGINY - col * DETPITCH, PD)``:
                +z the boresight, y decreasing with col (verified against the
                vendor RPC to 0.03 px)
S               normalised sample ``(col - (n_cols - 1) / 2) / (n_cols / 2)``,
                -1 and +1 at the outer edges of the array
corrections     `CORRECTION_NAMES`: 5 interior (mm), 18 exterior (rad, m and
                their rates per second and per second squared of Tc)
==============  ==============================================================

The model
---------
Image to ground (de Venecia et al. 2006, eq. 1), before the secondary effects:

.. math::

    G = O(t) + A_\\Delta(T_c) + k\\, M_\\Delta(T_c)\\, M(t)\\, (a + a_\\Delta),

with O the ephemeris position, M = R(q(t)) R(q_cam) the camera-to-ECEF
rotation, a the imaging vector above and

.. math::

    a_\\Delta = (x_0 + x_1 S,\\; y_0 + y_1 S,\\; \\Delta f),\\quad
    A_\\Delta = \\sum_{i=0}^{2} (X_i, Y_i, Z_i) T_c^i,\\quad
    M_\\Delta = R_x(\\omega) R_y(\\varphi) R_z(\\kappa),\\;
    \\omega = \\sum_i \\omega_i T_c^i \\text{ (same for } \\varphi, \\kappa),

M_Delta an active rotation about the ECEF axes (``opk_matrix(omega, phi,
kappa).T`` of `factors.rotations`). k > 0 puts G at the requested height.

Secondary effects (each a switch of `EphemerisModel`, on by default):

* **velocity aberration** (``aberration``): the camera sees the apparent
  direction ``u_app ~ u + V / c`` of the true (geometric) direction u, V the
  ephemeris (ECEF) velocity. |V| / c = 2.5e-5 rad: about 16 m on the ground
  from 600-700 km (25-27 px along track for WV01).
* **light time** (``light_time``): the Earth turns during the ~2 ms light
  travel. In an inertial frame aligned with ECEF at reception both terms are
  the relative velocity ``V + Omega x (O - G)`` (first order in 1/c; light
  time and aberration as in the Explanatory Supplement to the Astronomical
  Almanac, 1992, ch. 3); the
  second term is 30-40 m/s, 6-9 cm on the ground, 0.1-0.15 px across track.
  It removes a 0.1 px mean offset in col in both WV01 test images.
* **refraction** (``refraction``): a flat, horizontally stratified
  atmosphere with (n - 1) proportional to density (Gladstone-Dale) in
  hydrostatic equilibrium bends the ray so that it meets the ground closer
  to the nadir than the straight vacuum ray, by

  .. math::

      D = \\tan z \\sec^2 z \\int_h^\\infty (n - 1)\\, dh'
        = K_0 \\frac{P(h)}{P_0} \\tan z \\sec^2 z,\\qquad
      K_0 = \\frac{(n_0 - 1) R_{air} T_0}{g_0} = 2.33\\ \\text{m},

  z the zenith angle of the satellite at the ground point and P(h) the ISA
  pressure: Snell's law to first order in n - 1 (the physics of Noerdlinger
  1999), independent of the temperature profile, and checked against a
  numerical ray trace in the tests.
  About 1.2-1.3 m (2.1-2.2 px) at the 24-25 deg off-nadir of the WV01
  images; accurate to a few per cent below ~45 deg of zenith angle.

The model is *defined* by its ground-to-image condition, which is explicit in
the ground point G: with ``G' = G - K(h) w / cos^3 z`` (w the horizontal
component of the unit vector from G to the sensor, |w| = sin z), the vacuum
ray ``u = (G' - O') / |G' - O'|`` from the corrected position O' = O + A_Delta,
the apparent direction ``w_app = u + beta``, ``beta = (V + Omega x (O' - G)) /
c`` and ``c = (M_Delta M)^T w_app`` in the camera frame,

.. math::

    F(\\text{col}, \\text{row}; G, \\theta) =
    \\left(a'_z \\frac{c_x}{c_z} - a'_x,\\; a'_z \\frac{c_y}{c_z} - a'_y\\right) = 0
    \\quad\\text{(mm in the focal plane)},\\qquad a' = a + a_\\Delta.

`EphemerisModel.project` solves F = 0 for (col, row) by Newton's method with
the analytic 2x2 Jacobian (row enters through t: O, V, q and the correction
polynomials); `EphemerisModel.localize` solves it for (lon, lat) at the given
height, from the closed-form first guess of the image-to-ground chain (the
ray meets the ellipsoid of semi-axes a + h, b + h, the effects inverted to
first order). The Jacobians follow from the implicit function theorem,
``d(col, row)/dx = -[F_col F_row]^{-1} F_x``, with every partial of F
analytic (no numerical differences anywhere).

Interpolation: Lagrange polynomials over ``eph_nodes`` (default 8) ephemeris
samples around t for the position and, separately, the velocity, each
relative to the window's first sample (to keep the rounding at 1e-13 m);
the quaternion components over ``att_nodes`` (default 4) samples (signs
aligned to the window's first sample), then normalised through
``R(p) / |p|^2`` (a rotation for any p != 0).

Two implementations (``engine`` of `EphemerisModel.project` and its
Jacobians): ``"compiled"`` (default), the numba kernels of
`factors._ephemeris_kernels`, one point at a time in scalar code, 2-10 us
per point; and ``"numpy"``, the vectorised `EphemerisModel._evaluate`, which
stays the definition of F and its partials (30-150 us per point, most of it
in temporaries). The tests hold them to 1e-9 relative (pixels) and 1e-9 of
each Jacobian column's scale. `localize` runs the numpy code.

References
----------
de Venecia, K. J., Paderes, F. and Walker, A. S. (2006), "Rigorous sensor
modeling and triangulation for OrbView-3", ASPRS annual conference, Reno:
eq. 1 and the 23 adjustable parameters.
DigitalGlobe (2014), "DigitalGlobe Core Imagery Products Guide", and the ISD
(Image Support Data) documentation: IMD, EPH, ATT, GEO semantics.
Noerdlinger, P. D. (1999), "Atmospheric refraction effects in Earth remote
sensing", ISPRS J. Photogramm. Remote Sens. 54: 360-373.
Seidelmann, P. K. (ed.) (1992), "Explanatory Supplement to the Astronomical
Almanac", University Science Books, ch. 3 (light time and aberration).
Edlen, B. (1966), "The refractive index of air", Metrologia 2: 71-80.
ISO 2533:1975 / U.S. Standard Atmosphere 1976 (ISA troposphere).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np

from .geodesy import WGS84_A_M, WGS84_B_M, WGS84_E2, ecef2geodetic
from .rotations import opk_matrix_derivatives

__all__ = [
    "SPEED_OF_LIGHT_M_S",
    "WGS84_OMEGA_RAD_S",
    "REFRACTION_K0_M",
    "CORRECTION_NAMES",
    "N_CORRECTIONS",
    "PriorSigma",
    "DEFAULT_SIGMAS",
    "default_sigma_vector",
    "EPHEMERIS_STATUS",
    "EphemerisError",
    "EphemerisProjection",
    "EphemerisLocalization",
    "SupportData",
    "EphemerisModel",
    "quaternion_matrix",
    "refraction_displacement_m",
    "write_ephemeris_json",
    "read_ephemeris_json",
]

# physical constants live in factors.geodesy
from .geodesy import SPEED_OF_LIGHT_M_S  # noqa: E402
from .geodesy import WGS84_OMEGA_E_RAD_S as WGS84_OMEGA_RAD_S  # noqa: E402

ISA_P0_PA: float = 101_325.0
"""ISA sea-level pressure, Pa (ISO 2533:1975)."""

ISA_T0_K: float = 288.15
"""ISA sea-level temperature, K (ISO 2533:1975)."""

ISA_LAPSE_K_M: float = 0.0065
"""ISA tropospheric temperature lapse rate, K/m (ISO 2533:1975)."""

ISA_G0_M_S2: float = 9.80665
"""Standard gravity, m/s^2 (ISO 2533:1975; CGPM 1901)."""

ISA_R_AIR_J_KG_K: float = 287.05287
"""Specific gas constant of dry air, J/(kg K) (ISO 2533:1975)."""

ISA_EXPONENT: float = ISA_G0_M_S2 / (ISA_R_AIR_J_KG_K * ISA_LAPSE_K_M)
"""Exponent of the ISA pressure law P = P0 (1 - L h / T0)^(g0 / (R L)) = 5.25588."""

AIR_REFRACTIVITY_STD: float = 2.7631e-4
"""(n - 1) of standard air (15 C, 101325 Pa) at 650 nm, the middle of the
WorldView-1 panchromatic band (400-900 nm), from Edlen's (1966) dispersion
formula 1e8 (n - 1) = 8342.13 + 2406030 / (130 - s^2) + 15997 / (38.9 - s^2),
s = 1 / 0.65 um^-1. Over the band it varies by about +-1 % (+-0.02 px)."""

REFRACTION_K0_M: float = AIR_REFRACTIVITY_STD * ISA_R_AIR_J_KG_K * ISA_T0_K / ISA_G0_M_S2
"""Integral of (n - 1) over the whole atmosphere above sea level, metres
(= (n0 - 1) P0 / (rho0 g0), Gladstone-Dale and hydrostatic equilibrium):
2.3305 m. The refraction displacement is this times (P(h)/P0) tan z sec^2 z."""

_OMEGA_VEC = np.array([0.0, 0.0, WGS84_OMEGA_RAD_S])
_OMEGA_CROSS = np.array([[0.0, -WGS84_OMEGA_RAD_S, 0.0], [WGS84_OMEGA_RAD_S, 0.0, 0.0], [0.0, 0.0, 0.0]])
_DEG = math.pi / 180.0

# --- the 23 corrections -----------------------------------------------------
_INTERIOR = ("x0_mm", "x1_mm", "y0_mm", "y1_mm", "f_mm")
_EXTERIOR = tuple(
    f"{name}{suffix}"
    for name, unit in (("omega", "rad"), ("phi", "rad"), ("kappa", "rad"), ("X", "m"), ("Y", "m"), ("Z", "m"))
    for suffix in (f"_{unit}", f"_rate_{unit}_s", f"_acc_{unit}_s2")
)
CORRECTION_NAMES: tuple[str, ...] = _INTERIOR + _EXTERIOR
"""The 23 corrections in vector order: x0, x1, y0, y1, f (mm; x1 and y1 multiply
the normalised sample S), then for omega, phi, kappa (rad) and X, Y, Z (ECEF m)
the offset, rate (per s of Tc) and acceleration (per s^2 of Tc)."""

N_CORRECTIONS: int = len(CORRECTION_NAMES)


class PriorSigma(NamedTuple):
    """A default a-priori standard deviation: value, unit and what it is."""

    sigma: float
    unit: str
    description: str


_PITCH_MM = 0.008  # WorldView-1 detector pitch, used only to express the sigmas below
DEFAULT_SIGMAS: dict[str, PriorSigma] = {
    "x0_mm": PriorSigma(_PITCH_MM, "mm", "along-track principal point offset: 1 detector pitch"),
    "x1_mm": PriorSigma(_PITCH_MM, "mm", "along-track offset growing to the array ends (array rotation): 1 pitch"),
    "y0_mm": PriorSigma(_PITCH_MM, "mm", "across-track principal point offset: 1 detector pitch"),
    "y1_mm": PriorSigma(_PITCH_MM, "mm", "across-track scale error at the array ends: 1 pitch"),
    "f_mm": PriorSigma(0.08, "mm", "principal distance: 1e-5 of PD, 0.18 px at the array ends"),
    **{
        name: sigma
        for a, ax in (("omega", "X"), ("phi", "Y"), ("kappa", "Z"))
        for name, sigma in (
            (f"{a}_rad", PriorSigma(1e-5, "rad", f"attitude offset about ECEF {ax}: 10 urad, ~6 m on the ground")),
            (f"{a}_rate_rad_s", PriorSigma(1e-6, "rad/s", f"attitude drift about ECEF {ax}: 1 urad/s")),
            (f"{a}_acc_rad_s2", PriorSigma(1e-6, "rad/s^2", f"attitude acceleration about ECEF {ax}: 1 urad/s^2")),
        )
    },
    **{
        name: sigma
        for c in "XYZ"
        for name, sigma in (
            (f"{c}_m", PriorSigma(1.0, "m", f"ECEF {c} position offset: 1 m")),
            (f"{c}_rate_m_s", PriorSigma(0.01, "m/s", f"ECEF {c} velocity error: 1 cm/s")),
            (f"{c}_acc_m_s2", PriorSigma(0.01, "m/s^2", f"ECEF {c} acceleration error: 1 cm/s^2")),
        )
    },
}
"""Default a-priori sigma of each correction (keys `CORRECTION_NAMES`).

Why these values: the interior terms are bounded by the geometric
calibration of a space camera, stable to about a detector (0.008 mm, 1 px)
and 1e-5 in focal length. The attitude offsets are the pointing knowledge of
the star trackers, 5-20 urad for the WorldView satellites (the ISD ERRBIAS of
the two test images, 3.3 m and 15 m, is 5-25 urad at 600-700 km; the ATT
covariances give 0.6-18 urad); over the ~1 s of an image the drifts and
accelerations are an order of magnitude below that. The refined ("R")
ephemeris is good to decimetres; 1 m per axis is deliberately loose because
position and attitude offsets are nearly interchangeable for one image
(1 m of position ~ 1.6 urad of attitude), so it mainly conditions the
problem. Rates and accelerations of the orbit error over one second are
centimetres. Reorder with `default_sigma_vector`.
"""


def default_sigma_vector() -> np.ndarray:
    """(23,) array of `DEFAULT_SIGMAS` in `CORRECTION_NAMES` order (units of the names)."""
    return np.array([DEFAULT_SIGMAS[n].sigma for n in CORRECTION_NAMES])


# --- per-point status --------------------------------------------------------
EPHEMERIS_STATUS: dict[int, str] = {
    0: "ok",
    1: "line time outside the ephemeris or attitude samples",
    2: "point behind the sensor or satellite below the horizon",
    3: "did not converge (iteration cap or non-finite values)",
}
"""Meaning of the per-point status codes of `EphemerisModel.project` and `.localize`."""


class EphemerisError(RuntimeError):
    """Some points could not be projected or localised.

    Attributes
    ----------
    indices : ndarray of int
        Flat indices (C order over the broadcast input shape) of the points.
    status : ndarray of int
        Their status codes (`EPHEMERIS_STATUS`).
    """

    def __init__(self, message, indices, status):
        super().__init__(message)
        self.indices = indices
        self.status = status


@dataclass(frozen=True)
class EphemerisProjection:
    """Per-point outcome of `EphemerisModel.project` with ``full_output=True``.

    Attributes
    ----------
    col, row : ndarray
        Pixels (input shape); NaN where ``status != 0``.
    status : ndarray of int
        Codes of `EPHEMERIS_STATUS`.
    iterations : ndarray of int
        Newton iterations used.
    """

    col: np.ndarray
    row: np.ndarray
    status: np.ndarray
    iterations: np.ndarray


@dataclass(frozen=True)
class EphemerisLocalization:
    """Per-point outcome of `EphemerisModel.localize` with ``full_output=True``.

    Attributes
    ----------
    lon_deg, lat_deg : ndarray
        Degrees (input shape); NaN where ``status != 0``.
    status : ndarray of int
        Codes of `EPHEMERIS_STATUS`.
    iterations : ndarray of int
        Newton iterations used.
    """

    lon_deg: np.ndarray
    lat_deg: np.ndarray
    status: np.ndarray
    iterations: np.ndarray


# --- small closed forms -------------------------------------------------------
def _quat_quadratic(p: np.ndarray) -> np.ndarray:
    """The homogeneous quadratic form Q(p) with R(p) = Q(p) / |p|^2, p = (x, y, z, w)."""
    x, y, z, w = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    out = np.empty(p.shape[:-1] + (3, 3))
    out[..., 0, 0] = w * w + x * x - y * y - z * z
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = w * w - x * x + y * y - z * z
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = w * w - x * x - y * y + z * z
    return out


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of quaternions in the DigitalGlobe order (q1, q2, q3, q4) = (vector, scalar).

    Parameters
    ----------
    q : (..., 4) array_like
        Quaternions (x, y, z, w); need not be exactly unit (the matrix is
        ``Q(q) / |q|^2``, a rotation for any q != 0).

    Returns
    -------
    R : (..., 3, 3) ndarray
        The active rotation by angle ``2 acos(w / |q|)`` about ``(x, y, z)``
        (right-handed): for an ATT quaternion it maps spacecraft-body vectors
        to ECEF, ``v_ecef = R @ v_body``.

    Raises
    ------
    ValueError
        If the last dimension is not 4, or a quaternion is zero or not finite.
    """
    p = np.asarray(q, dtype=float)
    if p.ndim == 0 or p.shape[-1] != 4:
        raise ValueError(f"`q` must have shape (..., 4), got {p.shape}")
    n2 = np.sum(p * p, axis=-1)
    if not np.all(np.isfinite(n2)) or np.any(n2 == 0):
        raise ValueError("`q` must be finite and non-zero")
    return _quat_quadratic(p) / n2[..., None, None]


def _isa_pressure_ratio(h_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P(h) / P0 of the ISA troposphere and its derivative per metre (0 above 44 km)."""
    base = 1.0 - ISA_LAPSE_K_M * h_m / ISA_T0_K
    pos = base > 0
    b = np.where(pos, base, 1.0)
    ratio = np.where(pos, b**ISA_EXPONENT, 0.0)
    dratio = np.where(pos, -ISA_EXPONENT * ISA_LAPSE_K_M / ISA_T0_K * b ** (ISA_EXPONENT - 1.0), 0.0)
    return ratio, dratio


def refraction_displacement_m(zenith_rad, h_m) -> np.ndarray:
    """Ground displacement of the refracted ray towards the nadir, metres (see the module docstring).

    Parameters
    ----------
    zenith_rad : array_like
        Zenith angle of the line of sight at the ground point, radians, in [0, pi/2).
    h_m : array_like
        Height of the ground point above the ellipsoid, metres (the ISA
        troposphere law; valid below 11 km).

    Returns
    -------
    ndarray
        ``REFRACTION_K0_M * P(h) / P0 * tan z / cos^2 z``.
    """
    z = np.asarray(zenith_rad, float)
    ratio, _ = _isa_pressure_ratio(np.asarray(h_m, float))
    return REFRACTION_K0_M * ratio * np.tan(z) / np.cos(z) ** 2


def _lagrange(t: np.ndarray, nodes: np.ndarray, n: int):
    """Lagrange weights over the n nodes around each t, and their time derivatives.

    Returns idx (P, n) node indices, w (P, n), dw (P, n) per second.
    """
    big = nodes.size
    j = np.searchsorted(nodes, t, side="right") - 1
    i0 = np.clip(j - (n // 2 - 1), 0, big - n)
    idx = i0[:, None] + np.arange(n)
    tn = nodes[idx]
    eye = np.eye(n, dtype=bool)
    den = np.where(eye, 1.0, tn[:, :, None] - tn[:, None, :])  # t_j - t_k
    r = np.where(eye, 1.0, (t[:, None, None] - tn[:, None, :]) / den)  # (P, j, k)
    w = r.prod(axis=2)
    ones = np.ones(r.shape[:2] + (1,))
    pre = np.concatenate([ones, np.cumprod(r, axis=2)[:, :, :-1]], axis=2)
    suf = np.concatenate([np.cumprod(r[:, :, ::-1], axis=2)[:, :, ::-1][:, :, 1:], ones], axis=2)
    dw = np.where(eye, 0.0, pre * suf / den).sum(axis=2)
    return idx, w, dw


class _Ground(NamedTuple):
    """ECEF point with its local geometry (all (P, ...) arrays)."""

    p: np.ndarray  # (P, 3) ECEF m
    east: np.ndarray  # (P, 3)
    north: np.ndarray  # (P, 3)
    up: np.ndarray  # (P, 3) ellipsoid normal
    n_h: np.ndarray  # (P,) N + h, m
    m_h: np.ndarray  # (P,) M + h, m
    cos_lat: np.ndarray  # (P,)
    h: np.ndarray  # (P,) m


def _ground(lon_rad: np.ndarray, lat_rad: np.ndarray, h_m: np.ndarray) -> _Ground:
    """Closed-form geodetic -> ECEF with the ENU axes and radii of curvature (geodesy module docstring)."""
    sl, cl, sp, cp = np.sin(lon_rad), np.cos(lon_rad), np.sin(lat_rad), np.cos(lat_rad)
    w2 = 1.0 - WGS84_E2 * sp * sp
    n = WGS84_A_M / np.sqrt(w2)
    m = n * (1.0 - WGS84_E2) / w2
    p = np.stack([(n + h_m) * cp * cl, (n + h_m) * cp * sl, (n * (1.0 - WGS84_E2) + h_m) * sp], -1)
    east = np.stack([-sl, cl, np.zeros_like(sl)], -1)
    north = np.stack([-sp * cl, -sp * sl, cp], -1)
    up = np.stack([cp * cl, cp * sl, sp], -1)
    return _Ground(p, east, north, up, n + h_m, m + h_m, cp, h_m)


def _outer(a, b):
    return a[..., :, None] * b[..., None, :]


def _unit_rows(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --- support data ------------------------------------------------------------
def _array(name, value, shape_tail, *, min_rows=1):
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be an array of numbers, got {type(value).__name__}") from exc
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != tuple(shape_tail) or a.shape[0] < min_rows:
        want = "(n" + "".join(f", {d}" for d in shape_tail) + ")"
        raise ValueError(f"`{name}` must have shape {want} with n >= {min_rows}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be finite")
    a.setflags(write=False)
    return a


def _increasing(name, t):
    if np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ValueError(f"`{name}` must be strictly increasing, got {t[i]} then {t[i + 1]} at index {i}")


def _positive(name, v):
    try:
        x = float(v)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be a number, got {type(v).__name__}") from exc
    if not (np.isfinite(x) and x > 0):
        raise ValueError(f"`{name}` must be a positive finite number, got {v!r}")
    return x


def _finite(name, v):
    try:
        x = float(v)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"`{name}` must be a number, got {type(v).__name__}") from exc
    if not np.isfinite(x):
        raise ValueError(f"`{name}` must be finite, got {v!r}")
    return x


@dataclass(frozen=True, eq=False)
class SupportData:
    """The vendor's support data of one image: timing, ephemeris, attitude and camera.

    Parameters
    ----------
    epoch_utc : str
        ISO 8601 UTC time of t = 0 (`read_dg_isd`: the centre line's time).
    n_rows, n_cols : int
        Image size, pixels.
    tlc_row : (k,) array
        Rows of the time-line table (k >= 2, increasing), pixels.
    tlc_t_s : (k,) array
        Their times, seconds from ``epoch_utc`` (increasing); t(row) is
        piecewise linear through them, extrapolated from the end segments.
    eph_t_s : (n,) array
        Ephemeris sample times, seconds from ``epoch_utc``.
    eph_p_ecef_m, eph_v_ecef_m_s : (n, 3) arrays
        Sensor position (m) and velocity (m/s) in ECEF (WGS84).
    att_t_s : (m,) array
        Attitude sample times, seconds from ``epoch_utc``.
    att_q : (m, 4) array
        Quaternions (q1, q2, q3, q4) = (vector, scalar), body to ECEF
        (`quaternion_matrix`); unit to 1e-6.
    principal_distance_mm, det_origin_x_mm, det_origin_y_mm, det_pitch_mm : float
        GEO PD, DETORIGINX, DETORIGINY, DETPITCH, millimetres (see the module
        conventions for the imaging vector).
    cam_q : (4,) array
        GEO camera attitude (QCS1..QCS4), camera to body; identity by default.
    source : str
        Provenance (the ISD path), not used in the computations.

    Raises
    ------
    ValueError, TypeError
        For wrong shapes, non-finite or non-increasing values, non-unit
        quaternions or too few samples.
    """

    epoch_utc: str
    n_rows: int
    n_cols: int
    tlc_row: np.ndarray
    tlc_t_s: np.ndarray
    eph_t_s: np.ndarray
    eph_p_ecef_m: np.ndarray
    eph_v_ecef_m_s: np.ndarray
    att_t_s: np.ndarray
    att_q: np.ndarray
    principal_distance_mm: float
    det_origin_x_mm: float
    det_origin_y_mm: float
    det_pitch_mm: float
    cam_q: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    source: str = ""

    def __post_init__(self):
        if not isinstance(self.epoch_utc, str):
            raise TypeError(f"`epoch_utc` must be an ISO 8601 string, got {type(self.epoch_utc).__name__}")
        try:
            np.datetime64(self.epoch_utc.rstrip("Z"), "ns")
        except ValueError as exc:
            raise ValueError(f"`epoch_utc` must be an ISO 8601 UTC time, got {self.epoch_utc!r}") from exc
        for name in ("n_rows", "n_cols"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"`{name}` must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        set_ = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731
        set_("tlc_row", _array("tlc_row", self.tlc_row, (), min_rows=2))
        set_("tlc_t_s", _array("tlc_t_s", self.tlc_t_s, (), min_rows=2))
        if self.tlc_row.shape != self.tlc_t_s.shape:
            raise ValueError(
                f"`tlc_row` and `tlc_t_s` must have the same length, got {self.tlc_row.size} and {self.tlc_t_s.size}"
            )
        _increasing("tlc_row", self.tlc_row)
        _increasing("tlc_t_s", self.tlc_t_s)
        set_("eph_t_s", _array("eph_t_s", self.eph_t_s, (), min_rows=2))
        _increasing("eph_t_s", self.eph_t_s)
        n = self.eph_t_s.size
        for name in ("eph_p_ecef_m", "eph_v_ecef_m_s"):
            a = _array(name, getattr(self, name), (3,))
            if a.shape[0] != n:
                raise ValueError(f"`{name}` must have one row per `eph_t_s` sample: expected {n}, actual {a.shape[0]}")
            set_(name, a)
        set_("att_t_s", _array("att_t_s", self.att_t_s, (), min_rows=2))
        _increasing("att_t_s", self.att_t_s)
        q = _array("att_q", self.att_q, (4,))
        if q.shape[0] != self.att_t_s.size:
            raise ValueError(
                f"`att_q` must have one row per `att_t_s` sample: expected {self.att_t_s.size}, actual {q.shape[0]}"
            )
        bad = np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-6
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"`att_q` must be unit quaternions (to 1e-6), row {i} has norm "
                             f"{float(np.linalg.norm(q[i])):.9g}")
        set_("att_q", q)
        cq = np.array(self.cam_q, dtype=float)
        if cq.shape != (4,) or not np.all(np.isfinite(cq)) or abs(np.linalg.norm(cq) - 1.0) > 1e-6:
            raise ValueError(f"`cam_q` must be a finite unit quaternion (4,), got {cq!r}")
        cq.setflags(write=False)
        set_("cam_q", cq)
        set_("principal_distance_mm", _positive("principal_distance_mm", self.principal_distance_mm))
        set_("det_pitch_mm", _positive("det_pitch_mm", self.det_pitch_mm))
        set_("det_origin_x_mm", _finite("det_origin_x_mm", self.det_origin_x_mm))
        set_("det_origin_y_mm", _finite("det_origin_y_mm", self.det_origin_y_mm))
        if not isinstance(self.source, str):
            raise TypeError(f"`source` must be a string, got {type(self.source).__name__}")

    def __eq__(self, other):
        if not isinstance(other, SupportData):
            return NotImplemented
        for f in dataclasses.fields(self):
            x, y = getattr(self, f.name), getattr(other, f.name)
            if isinstance(x, np.ndarray):
                if not np.array_equal(x, y):
                    return False
            elif x != y:
                return False
        return True

    __hash__ = None

    @property
    def centre_row(self) -> float:
        """(n_rows - 1) / 2: the row of the image-centre line (Tc = 0), pixels."""
        return (self.n_rows - 1) / 2.0

    @property
    def centre_col(self) -> float:
        """(n_cols - 1) / 2: the middle of the detector array, pixels."""
        return (self.n_cols - 1) / 2.0

    @cached_property
    def _cam_matrix(self) -> np.ndarray:
        return quaternion_matrix(self.cam_q)

    @cached_property
    def _kernel_tables(self) -> tuple:
        """(tlc_row, tlc_t_s, eph_t_s, eph_p, eph_v, att_t_s, att_q, cam) for `factors._ephemeris_kernels`."""
        return tuple(np.array(a, dtype=np.float64, order="C") for a in (
            self.tlc_row, self.tlc_t_s, self.eph_t_s, self.eph_p_ecef_m, self.eph_v_ecef_m_s, self.att_t_s,
            self.att_q, self._cam_matrix))

    @cached_property
    def t_centre_s(self) -> float:
        """Time of the centre line, seconds from ``epoch_utc``."""
        return float(self.line_time_s(np.array([self.centre_row]))[0][0])

    @cached_property
    def time_range_s(self) -> tuple[float, float]:
        """Interval covered by both the ephemeris and the attitude samples, seconds from ``epoch_utc``."""
        return (max(self.eph_t_s[0], self.att_t_s[0]), min(self.eph_t_s[-1], self.att_t_s[-1]))

    def line_time_s(self, row) -> tuple[np.ndarray, np.ndarray]:
        """Line time t(row), seconds from ``epoch_utc``, and dt/drow, seconds per line.

        Parameters
        ----------
        row : array_like
            Rows, pixels.
        """
        r = np.asarray(row, float)
        k = self.tlc_row.size
        seg = np.clip(np.searchsorted(self.tlc_row, r, side="right") - 1, 0, k - 2)
        slope = (self.tlc_t_s[seg + 1] - self.tlc_t_s[seg]) / (self.tlc_row[seg + 1] - self.tlc_row[seg])
        return self.tlc_t_s[seg] + slope * (r - self.tlc_row[seg]), slope

    def row_of_time(self, t_s) -> np.ndarray:
        """Inverse of `line_time_s`: the row imaged at time t_s (seconds from ``epoch_utc``)."""
        t = np.asarray(t_s, float)
        k = self.tlc_t_s.size
        seg = np.clip(np.searchsorted(self.tlc_t_s, t, side="right") - 1, 0, k - 2)
        slope = (self.tlc_row[seg + 1] - self.tlc_row[seg]) / (self.tlc_t_s[seg + 1] - self.tlc_t_s[seg])
        return self.tlc_row[seg] + slope * (t - self.tlc_t_s[seg])

    def interpolate(self, t_s, *, eph_nodes: int = 8, att_nodes: int = 4):
        """Sensor state at times t_s (seconds from ``epoch_utc``), with time derivatives.

        Returns
        -------
        p, dp, v, dv : (P, 3) ndarrays
            Position (m), its derivative (m/s), velocity (m/s) and its
            derivative (m/s^2), ECEF; Lagrange interpolation (module docstring).
        R, dR : (P, 3, 3) ndarrays
            Body-to-ECEF rotation and its derivative per second.
        """
        t = np.atleast_1d(np.asarray(t_s, float))
        idx, w, dw = _lagrange(t, self.eph_t_s, eph_nodes)
        out = []
        for table in (self.eph_p_ecef_m, self.eph_v_ecef_m_s):
            vals = table[idx]
            ref = vals[:, 0, :]
            rel = vals - ref[:, None, :]
            out.append(ref + np.einsum("pn,pnk->pk", w, rel))
            out.append(np.einsum("pn,pnk->pk", dw, rel))
        idx, w, dw = _lagrange(t, self.att_t_s, att_nodes)
        qs = self.att_q[idx]
        qs = qs * np.where(np.sum(qs * qs[:, :1, :], axis=-1) < 0, -1.0, 1.0)[..., None]
        p = np.einsum("pn,pnk->pk", w, qs)
        pd = np.einsum("pn,pnk->pk", dw, qs)
        n2 = np.sum(p * p, axis=-1)[:, None, None]
        Q = _quat_quadratic(p)
        dQ = 0.5 * (_quat_quadratic(p + pd) - _quat_quadratic(p - pd))  # exact: Q is quadratic
        R = Q / n2
        dR = dQ / n2 - Q * (2.0 * np.sum(p * pd, axis=-1)[:, None, None]) / n2**2
        return out[0], out[1], out[2], out[3], R, dR


# --- the model ----------------------------------------------------------------
class _Eval(NamedTuple):
    F: np.ndarray  # (P, 2) mm
    ok: np.ndarray  # (P,) geometry valid
    F_col: np.ndarray | None = None  # (P, 2) mm/px
    F_row: np.ndarray | None = None  # (P, 2) mm/px
    F_G: np.ndarray | None = None  # (P, 2, 3) mm/m
    F_th: np.ndarray | None = None  # (P, 2, 23)


# The local geometry of the last batch of ECEF points (`EphemerisModel._ground_from_ecef`) and its packed
# form for the kernels: an adjustment projects the same control points at every evaluation, and their
# geodetic coordinates, ENU axes and radii cost about half as much as a compiled Newton iteration.
# One entry (bytes of the points, _Ground, packed or None), read-only arrays.
_ECEF_MEMO: list = [None]
_ECEF_MEMO_MAX_POINTS = 200_000


def _flat(*arrays):
    b = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    return b[0].shape, [np.ascontiguousarray(x).reshape(-1) for x in b]


def _check_finite(names, arrays):
    for name, a in zip(names, arrays):
        if not np.all(np.isfinite(a)):
            i = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ValueError(f"`{name}` must be finite, got {a[i]} at flat index {i}")


ENGINES: tuple[str, ...] = ("compiled", "numpy")
"""Implementations of `EphemerisModel.project` and its Jacobians: the numba kernels (default) and the
vectorised numpy reference."""


def _engine(engine):
    if engine not in ENGINES:
        raise ValueError(f"`engine` must be one of {ENGINES}, got {engine!r}")
    return engine


def _check_solver(tol_px, max_iter):
    if not (np.isfinite(tol_px) and tol_px > 0):
        raise ValueError(f"`tol_px` must be a positive number of pixels, got {tol_px}")
    if int(max_iter) < 1:
        raise ValueError(f"`max_iter` must be >= 1, got {max_iter}")


@dataclass(frozen=True, eq=False)
class EphemerisModel:
    """Ephemeris + quaternion pushbroom model with the 23 de Venecia corrections.

    Parameters
    ----------
    support : SupportData
        The vendor support data.
    corrections : (23,) array_like, optional
        `CORRECTION_NAMES` order and units; zeros by default.
    aberration, light_time, refraction : bool
        The secondary effects of the module docstring (all on by default).
    eph_nodes, att_nodes : int
        Lagrange interpolation nodes for the ephemeris (default 8) and the
        attitude quaternions (default 4); 2 <= nodes <= number of samples.

    Notes
    -----
    Immutable; `with_corrections` and `with_effects` return modified copies
    sharing the support data. Models compare equal when all fields are
    bit-for-bit equal.
    """

    support: SupportData
    corrections: np.ndarray | None = None
    aberration: bool = True
    light_time: bool = True
    refraction: bool = True
    eph_nodes: int = 8
    att_nodes: int = 4

    def __post_init__(self):
        if not isinstance(self.support, SupportData):
            raise TypeError(f"`support` must be a SupportData, got {type(self.support).__name__}")
        c = np.zeros(N_CORRECTIONS) if self.corrections is None else np.array(self.corrections, dtype=float)
        if c.shape != (N_CORRECTIONS,):
            raise ValueError(f"`corrections` must have shape ({N_CORRECTIONS},), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("`corrections` must be finite")
        c.setflags(write=False)
        object.__setattr__(self, "corrections", c)
        for name in ("aberration", "light_time", "refraction"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"`{name}` must be a bool, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        for name, table in (("eph_nodes", self.support.eph_t_s), ("att_nodes", self.support.att_t_s)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 2 <= v <= table.size:
                raise ValueError(f"`{name}` must be an integer in [2, {table.size}], got {v!r}")
            object.__setattr__(self, name, int(v))

    def __eq__(self, other):
        if not isinstance(other, EphemerisModel):
            return NotImplemented
        return (
            self.support == other.support
            and np.array_equal(self.corrections, other.corrections)
            and (self.aberration, self.light_time, self.refraction, self.eph_nodes, self.att_nodes)
            == (other.aberration, other.light_time, other.refraction, other.eph_nodes, other.att_nodes)
        )

    __hash__ = None

    def with_corrections(self, corrections) -> "EphemerisModel":
        """A copy with the given (23,) corrections (`CORRECTION_NAMES` order)."""
        return dataclasses.replace(self, corrections=corrections)

    def with_effects(self, **switches) -> "EphemerisModel":
        """A copy with some of ``aberration``, ``light_time``, ``refraction`` changed."""
        unknown = set(switches) - {"aberration", "light_time", "refraction"}
        if unknown:
            raise ValueError(f"unknown effect(s) {sorted(unknown)}; expected aberration, light_time, refraction")
        return dataclasses.replace(self, **switches)

    @property
    def correction_dict(self) -> dict[str, float]:
        """The corrections by name (`CORRECTION_NAMES`)."""
        return dict(zip(CORRECTION_NAMES, self.corrections.tolist()))

    # ---- the condition F = 0 and its partials ---------------------------------
    def _evaluate(self, col, row, g: _Ground, jac: str | None) -> _Eval:
        sd = self.support
        th = self.corrections
        t, t_row = sd.line_time_s(row)
        tc = t - sd.t_centre_s
        O, dO, V, dV, Rb, dRb = sd.interpolate(t, eph_nodes=self.eph_nodes, att_nodes=self.att_nodes)
        M = Rb @ sd._cam_matrix
        dM = dRb @ sd._cam_matrix
        one, zero = np.ones_like(tc), np.zeros_like(tc)
        pw = np.stack([one, tc, tc * tc], -1)  # (P, 3) powers of Tc
        dpw = np.stack([zero, one, 2 * tc], -1)
        ang = pw @ th[5:14].reshape(3, 3).T  # (P, 3): omega, phi, kappa
        dang = dpw @ th[5:14].reshape(3, 3).T
        Mo, dMo, dMp, dMk = opk_matrix_derivatives(ang[:, 0], ang[:, 1], ang[:, 2])
        D = np.swapaxes(Mo, -1, -2)  # active rotation about the ECEF axes
        dD = [np.swapaxes(x, -1, -2) for x in (dMo, dMp, dMk)]
        R = D @ M
        Op = O + pw @ th[14:23].reshape(3, 3).T
        dOp = dO + dpw @ th[14:23].reshape(3, 3).T
        G = g.p
        ok = np.ones(tc.shape, bool)
        if self.refraction:
            d = G - Op
            L = np.linalg.norm(d, axis=-1)
            s = -d / L[:, None]
            cz = np.sum(g.up * s, axis=-1)
            ok &= cz > 0
            czs = np.where(cz > 0, cz, 1.0)
            wv = s - czs[:, None] * g.up
            Q = wv / czs[:, None] ** 3
            ratio, dratio = _isa_pressure_ratio(g.h)
            K, dK = REFRACTION_K0_M * ratio, REFRACTION_K0_M * dratio
            Gp = G - K[:, None] * Q
        else:
            Gp = G
        gv = Gp - Op
        rho = np.linalg.norm(gv, axis=-1)
        u = gv / rho[:, None]
        wa = u.copy()
        if self.aberration:
            wa += V / SPEED_OF_LIGHT_M_S
        if self.light_time:
            wa += np.cross(_OMEGA_VEC, Op - G) / SPEED_OF_LIGHT_M_S
        cv = np.einsum("pji,pj->pi", R, wa)  # R^T wa, camera frame
        ok &= cv[:, 2] > 0
        c2 = np.where(cv[:, 2] > 0, cv[:, 2], 1.0)
        S = (col - sd.centre_col) / (0.5 * sd.n_cols)
        ax = sd.det_origin_x_mm + th[0] + th[1] * S
        ay = sd.det_origin_y_mm - col * sd.det_pitch_mm + th[2] + th[3] * S
        az = sd.principal_distance_mm + th[4]
        rx, ry = cv[:, 0] / c2, cv[:, 1] / c2
        F = np.stack([az * rx - ax, az * ry - ay], -1)
        ok &= np.all(np.isfinite(F), axis=-1)
        if jac is None:
            return _Eval(F, ok)
        P = tc.size
        dF_dc = np.zeros((P, 2, 3))
        dF_dc[:, 0, 0] = az / c2
        dF_dc[:, 0, 2] = -az * rx / c2
        dF_dc[:, 1, 1] = az / c2
        dF_dc[:, 1, 2] = -az * ry / c2
        eye = np.eye(3)
        Pu = (eye - _outer(u, u)) / rho[:, None, None]
        want_G = jac != "cr"
        if self.refraction:
            Ps = (eye - _outer(s, s)) / L[:, None, None]
            c3, c4 = czs[:, None, None] ** 3, czs[:, None, None] ** 4
            Kc = K[:, None, None]
            QsPs = ((eye - _outer(g.up, g.up)) / c3 - 3.0 * _outer(wv, g.up) / c4) @ Ps
            dwa_dO = Pu @ (-Kc * QsPs - eye)
            if want_G:
                Qn = -(_outer(g.up, s) + czs[:, None, None] * eye) / c3 - 3.0 * _outer(wv, s) / c4
                dn_dG = _outer(g.east, g.east) / g.n_h[:, None, None] + _outer(g.north, g.north) / g.m_h[:, None, None]
                dGp_dG = eye - dK[:, None, None] * _outer(Q, g.up) + Kc * QsPs - Kc * (Qn @ dn_dG)
                dwa_dG = Pu @ dGp_dG
        else:
            dwa_dO = -Pu
            if want_G:
                dwa_dG = Pu
        if self.light_time:
            dwa_dO = dwa_dO + _OMEGA_CROSS / SPEED_OF_LIGHT_M_S
            if want_G:
                dwa_dG = dwa_dG - _OMEGA_CROSS / SPEED_OF_LIGHT_M_S
        RT = np.swapaxes(R, -1, -2)
        F_G = dF_dc @ RT @ dwa_dG if want_G else None
        dwa_dt = np.einsum("pij,pj->pi", dwa_dO, dOp)
        if self.aberration:
            dwa_dt += dV / SPEED_OF_LIGHT_M_S
        dD_dt = sum(dD[i] * dang[:, i, None, None] for i in range(3))
        dR = dD_dt @ M + D @ dM
        dc_dt = np.einsum("pji,pj->pi", dR, wa) + np.einsum("pij,pj->pi", RT, dwa_dt)
        F_row = np.einsum("pij,pj->pi", dF_dc, dc_dt) * t_row[:, None]
        dF_da = np.zeros((P, 2, 3))
        dF_da[:, 0, 0] = -1.0
        dF_da[:, 1, 1] = -1.0
        dF_da[:, 0, 2] = rx
        dF_da[:, 1, 2] = ry
        da_dcol = np.array([th[1], th[3] - sd.det_pitch_mm * 0.5 * sd.n_cols, 0.0]) / (0.5 * sd.n_cols)
        F_col = dF_da @ da_dcol
        if jac in ("cr", "G"):
            return _Eval(F, ok, F_col, F_row, F_G)
        F_th = np.empty((P, 2, N_CORRECTIONS))
        F_th[:, :, 0] = dF_da[:, :, 0]
        F_th[:, :, 1] = dF_da[:, :, 0] * S[:, None]
        F_th[:, :, 2] = dF_da[:, :, 1]
        F_th[:, :, 3] = dF_da[:, :, 1] * S[:, None]
        F_th[:, :, 4] = dF_da[:, :, 2]
        MT = np.swapaxes(M, -1, -2)
        for i in range(3):
            dc = np.einsum("pij,pkj,pk->pi", MT, dD[i], wa)  # M^T dD^T wa
            Fa = np.einsum("pij,pj->pi", dF_dc, dc)
            F_th[:, :, 5 + 3 * i: 8 + 3 * i] = Fa[:, :, None] * pw[:, None, :]
        F_O = dF_dc @ RT @ dwa_dO  # (P, 2, 3)
        for j in range(3):
            F_th[:, :, 14 + 3 * j: 17 + 3 * j] = F_O[:, :, j, None] * pw[:, None, :]
        return _Eval(F, ok, F_col, F_row, F_G, F_th)

    def _time_ok(self, row):
        t, _ = self.support.line_time_s(row)
        lo, hi = self.support.time_range_s
        return (t >= lo) & (t <= hi)

    # ---- ground to image ------------------------------------------------------
    @cached_property
    def _kernel_model(self) -> tuple:
        """(tab, fl): the packed model of `factors._ephemeris_kernels` (its module docstring)."""
        from ._ephemeris_kernels import pack_model

        sd = self.support
        lo, hi = sd.time_range_s
        sc = [sd.t_centre_s, sd.centre_col, float(sd.n_cols), sd.det_origin_x_mm, sd.det_origin_y_mm,
              sd.det_pitch_mm, sd.principal_distance_mm, lo, hi]
        return pack_model(sc, self.corrections, sd._kernel_tables, self.eph_nodes, self.att_nodes,
                          self.aberration, self.light_time, self.refraction)

    @staticmethod
    def _ground_args(g: _Ground) -> np.ndarray:
        from ._ephemeris_kernels import pack_ground

        memo = _ECEF_MEMO[0]
        if memo is not None and memo[1] is g:
            if memo[2] is None:
                packed = pack_ground(g.p, g.up, g.east, g.north, g.n_h, g.m_h, g.h)
                packed.setflags(write=False)
                _ECEF_MEMO[0] = (memo[0], g, packed)
                return packed
            return memo[2]
        return pack_ground(g.p, g.up, g.east, g.north, g.n_h, g.m_h, g.h)

    def _project_ground(self, g: _Ground, guess, tol_px, max_iter, engine: str = "compiled"):
        sd = self.support
        P = g.h.size
        if guess is None:
            col = np.full(P, sd.centre_col)
            row = np.full(P, sd.centre_row)
        else:
            col, row = (np.array(x, float) for x in guess)
        if _engine(engine) == "compiled":
            from . import _ephemeris_kernels as _k

            status = np.empty(P, np.int64)
            its = np.empty(P, np.int64)
            if P:
                _k.project_kernel(col, row, self._ground_args(g), *self._kernel_model, float(tol_px),
                                  int(max_iter), status, its)
            return col, row, status, its
        status = np.full(P, 3, np.int64)
        its = np.zeros(P, np.int64)
        todo = np.arange(P)
        for it in range(1, int(max_iter) + 1):
            sub = _Ground(*(a[todo] for a in g))
            e = self._evaluate(col[todo], row[todo], sub, "cr")
            J = np.stack([e.F_col, e.F_row], -1)  # (p, 2, 2)
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            good = e.ok & np.isfinite(det) & (det != 0)
            dets = np.where(good, det, 1.0)
            dc = -(J[:, 1, 1] * e.F[:, 0] - J[:, 0, 1] * e.F[:, 1]) / dets
            dr = -(-J[:, 1, 0] * e.F[:, 0] + J[:, 0, 0] * e.F[:, 1]) / dets
            col[todo] += np.where(good, dc, 0.0)
            row[todo] += np.where(good, dr, 0.0)
            its[todo] = it
            done = good & (np.maximum(np.abs(dc), np.abs(dr)) <= tol_px)
            status[todo[~e.ok]] = 2
            status[todo[done]] = 0
            # a step to a line outside the samples (the polynomials would be extrapolated): stop there
            away = good & ~done & ~self._time_ok(row[todo])
            status[todo[away]] = 1
            todo = todo[good & ~done & ~away]
            if todo.size == 0:
                break
        st_ok = status == 0
        status[st_ok & ~self._time_ok(row)] = 1
        return col, row, status, its

    def _finish(self, shape, a, b, status, its, full_output, kind):
        ok = status == 0
        a = np.where(ok, a, np.nan)
        b = np.where(ok, b, np.nan)
        if full_output:
            rec = EphemerisProjection if kind == "projected" else EphemerisLocalization
            return rec(a.reshape(shape), b.reshape(shape), status.reshape(shape), its.reshape(shape))
        if not ok.all():
            idx = np.flatnonzero(~ok)
            codes, counts = np.unique(status[idx], return_counts=True)
            why = "; ".join(f"{n} {EPHEMERIS_STATUS[int(k)]}" for k, n in zip(codes, counts))
            raise EphemerisError(
                f"{idx.size} of {status.size} point(s) not {kind} ({why}); first flat indices "
                f"{idx[:10].tolist()}. Pass full_output=True for per-point status.",
                idx,
                status[idx],
            )
        return a.reshape(shape), b.reshape(shape)

    def _ground_from_geodetic(self, lon, lat, h):
        _check_finite(("lon_deg", "lat_deg", "h_m"), (lon, lat, h))
        if np.any(np.abs(lat) > 90):
            i = int(np.flatnonzero(np.abs(lat) > 90)[0])
            raise ValueError(f"`lat_deg` must lie in [-90, 90] degrees, got {lat[i]} at flat index {i}")
        return _ground(lon * _DEG, lat * _DEG, h)

    def _ground_from_ecef(self, p_ecef):
        p = np.asarray(p_ecef, dtype=float)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"`p_ecef` must have shape (..., 3), got {p.shape}")
        shape = p.shape[:-1]
        flat = p.reshape(-1, 3)
        _check_finite(("p_ecef",), (flat.ravel(),))
        small = flat.shape[0] <= _ECEF_MEMO_MAX_POINTS
        key = flat.tobytes() if small else None
        memo = _ECEF_MEMO[0]
        if small and memo is not None and memo[0] == key:
            return shape, memo[1]
        lon, lat, h = ecef2geodetic(flat)
        g = _ground(np.radians(lon), np.radians(lat), h)._replace(p=flat.copy())
        if small:
            for a in g:
                a.setflags(write=False)
            _ECEF_MEMO[0] = (key, g, None)
        return shape, g

    def _guess_input(self, guess, shape):
        if guess is None:
            return None
        c, r = guess
        return [np.broadcast_to(np.asarray(x, float), shape).reshape(-1) for x in (c, r)]

    def project(self, lon_deg, lat_deg, h_m, *, tol_px: float = 1e-8, max_iter: int = 20,
                guess=None, full_output: bool = False, engine: str = "compiled"):
        """Ground to image.

        Solves F(col, row) = 0 (module docstring) for the line and the sample
        together by Newton's method with the analytic 2x2 Jacobian, all points
        at once (the joint step converges like solving for the line time and
        then the sample, in fewer evaluations). A point whose iterate leaves
        the time span of the samples is reported (status 1) rather than
        extrapolated.

        Parameters
        ----------
        lon_deg, lat_deg : array_like
            WGS84 longitude and geodetic latitude, degrees.
        h_m : array_like
            Height above the WGS84 ellipsoid, metres. The three broadcast to
            shape ``S``.
        tol_px : float
            Newton on (col, row) stops when both steps are at most this,
            pixels (the step is applied; convergence is quadratic).
        max_iter : int
            Cap on Newton iterations.
        guess : (col, row) of array_like, optional
            Starting pixels (broadcast to ``S``); default the image centre,
            from which points inside the image converge in 3-5 iterations.
        full_output : bool
            If True return an `EphemerisProjection` (per-point status mask)
            instead of raising for failed points.
        engine : {"compiled", "numpy"}
            "compiled" (default): the numba kernels of
            `factors._ephemeris_kernels`, one point at a time in scalar code;
            "numpy": the vectorised reference `_evaluate`, 5-20x slower per
            point. They agree to ~1e-10 px.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels, (0, 0) the centre of the top-left pixel.

        Raises
        ------
        ValueError
            For non-finite inputs, |lat| > 90 or bad solver options.
        EphemerisError
            When ``full_output`` is False and some points fail (their flat
            indices and `EPHEMERIS_STATUS` codes).
        """
        _check_solver(tol_px, max_iter)
        shape, (lon, lat, h) = _flat(lon_deg, lat_deg, h_m)
        g = self._ground_from_geodetic(lon, lat, h)
        col, row, st, its = self._project_ground(g, self._guess_input(guess, shape), tol_px, max_iter, engine)
        return self._finish(shape, col, row, st, its, full_output, "projected")

    def project_ecef(self, p_ecef, *, tol_px: float = 1e-8, max_iter: int = 20, guess=None,
                     full_output: bool = False, engine: str = "compiled"):
        """Ground to image for ECEF points ``p_ecef`` (..., 3) metres; otherwise as `project`."""
        _check_solver(tol_px, max_iter)
        shape, g = self._ground_from_ecef(p_ecef)
        col, row, st, its = self._project_ground(g, self._guess_input(guess, shape), tol_px, max_iter, engine)
        return self._finish(shape, col, row, st, its, full_output, "projected")

    def _jacobians(self, shape, g, guess, tol_px, max_iter, engine="compiled"):
        col, row, st, _ = self._project_ground(g, guess, tol_px, max_iter, engine)
        if not np.all(st == 0):
            self._finish(shape, col, row, st, np.zeros_like(st), False, "projected")
        if engine == "compiled":
            from . import _ephemeris_kernels as _k

            P = col.size
            J_G = np.empty((P, 2, 3))
            J_th = np.empty((P, 2, N_CORRECTIONS))
            if P:
                _k.jacobian_kernel(col, row, self._ground_args(g), *self._kernel_model, J_G, J_th)
            return col, row, J_G, J_th
        e = self._evaluate(col, row, g, "all")
        J = np.stack([e.F_col, e.F_row], -1)
        Jinv = np.linalg.inv(J)
        return col, row, -Jinv @ e.F_G, -Jinv @ e.F_th

    def project_jacobians(self, lon_deg, lat_deg, h_m, *, tol_px: float = 1e-8, max_iter: int = 20, guess=None,
                          engine: str = "compiled"):
        """Ground to image with the Jacobians w.r.t. the ground point and the 23 corrections.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels.
        jac_ground : (*S, 2, 3) ndarray
            d(col, row) / d(lon_deg, lat_deg, h_m): pixels per degree, per
            degree, per metre.
        jac_corrections : (*S, 2, 23) ndarray
            d(col, row) / d(corrections), pixels per unit of `CORRECTION_NAMES`.

        Raises
        ------
        EphemerisError
            If any point fails (as `project`).

        Notes
        -----
        Implicit function theorem on F(col, row; G, theta) = 0 (module
        docstring), every partial analytic. ``engine`` as `project`.
        """
        _check_solver(tol_px, max_iter)
        shape, (lon, lat, h) = _flat(lon_deg, lat_deg, h_m)
        g = self._ground_from_geodetic(lon, lat, h)
        col, row, J_G, J_th = self._jacobians(shape, g, self._guess_input(guess, shape), tol_px, max_iter,
                                              _engine(engine))
        dG = np.stack(
            [g.east * (g.n_h * g.cos_lat * _DEG)[:, None], g.north * (g.m_h * _DEG)[:, None], g.up], -1
        )  # (P, 3, 3) d p_ecef / d (lon_deg, lat_deg, h_m)
        return (col.reshape(shape), row.reshape(shape), (J_G @ dG).reshape(shape + (2, 3)),
                J_th.reshape(shape + (2, N_CORRECTIONS)))

    def project_ecef_jacobians(self, p_ecef, *, tol_px: float = 1e-8, max_iter: int = 20, guess=None,
                               engine: str = "compiled"):
        """As `project_jacobians` for ECEF points; ``jac_ground`` is d(col, row)/d p_ecef, pixels per metre."""
        _check_solver(tol_px, max_iter)
        shape, g = self._ground_from_ecef(p_ecef)
        col, row, J_G, J_th = self._jacobians(shape, g, self._guess_input(guess, shape), tol_px, max_iter,
                                              _engine(engine))
        return (col.reshape(shape), row.reshape(shape), J_G.reshape(shape + (2, 3)),
                J_th.reshape(shape + (2, N_CORRECTIONS)))

    # ---- image to ground -------------------------------------------------------
    def _ray_guess(self, col, row, h):
        """Closed-form image-to-ground chain (module docstring), effects inverted to first order."""
        sd = self.support
        th = self.corrections
        t, _ = sd.line_time_s(row)
        tc = t - sd.t_centre_s
        O, _, V, _, Rb, _ = sd.interpolate(t, eph_nodes=self.eph_nodes, att_nodes=self.att_nodes)
        pw = np.stack([np.ones_like(tc), tc, tc * tc], -1)
        ang = pw @ th[5:14].reshape(3, 3).T
        D = np.swapaxes(opk_matrix_derivatives(ang[:, 0], ang[:, 1], ang[:, 2])[0], -1, -2)
        R = D @ Rb @ sd._cam_matrix
        Op = O + pw @ th[14:23].reshape(3, 3).T
        S = (col - sd.centre_col) / (0.5 * sd.n_cols)
        a = np.stack(
            [sd.det_origin_x_mm + th[0] + th[1] * S,
             sd.det_origin_y_mm - col * sd.det_pitch_mm + th[2] + th[3] * S,
             np.full_like(S, sd.principal_distance_mm + th[4])], -1)
        u_app = _unit_rows(np.einsum("pij,pj->pi", R, a))
        inv_a2 = 1.0 / (WGS84_A_M + h) ** 2
        inv_b2 = 1.0 / (WGS84_B_M + h) ** 2
        wgt = np.stack([inv_a2, inv_a2, inv_b2], -1)

        def hit(u):
            qa = np.sum(u * u * wgt, -1)
            qb = 2.0 * np.sum(Op * u * wgt, -1)
            qc = np.sum(Op * Op * wgt, -1) - 1.0
            disc = qb * qb - 4 * qa * qc
            k = (-qb - np.sqrt(np.where(disc >= 0, disc, np.nan))) / (2 * qa)
            return Op + k[:, None] * u

        u = u_app
        G = hit(u)
        if self.aberration or self.light_time:
            beta = np.zeros_like(u)
            if self.aberration:
                beta += V / SPEED_OF_LIGHT_M_S
            if self.light_time:
                beta += np.cross(_OMEGA_VEC, Op - G) / SPEED_OF_LIGHT_M_S
            u = _unit_rows(u_app - beta)
            G = hit(u)
        if self.refraction:
            norm = np.stack([G[:, 0] * inv_a2, G[:, 1] * inv_a2, G[:, 2] * inv_b2], -1)
            up = _unit_rows(norm)  # normal of the (a + h, b + h) ellipsoid: to ~1e-6 rad the geodetic one
            s = -u
            cz = np.sum(up * s, -1)
            ratio, _ = _isa_pressure_ratio(h)
            G = G + (REFRACTION_K0_M * ratio / cz**3)[:, None] * (s - cz[:, None] * up)
        return G

    def localize(self, col, row, h_m, *, tol_px: float = 1e-8, max_iter: int = 20, full_output: bool = False):
        """Image to ground at given heights.

        Solves F(col, row; G(lon, lat, h)) = 0 for (lon, lat) by Newton's
        method with the analytic 2x2 Jacobian ``F_G [dG/dlon, dG/dlat]``, from
        the closed-form first guess (ray and the ellipsoid of semi-axes
        a + h, b + h; aberration, light time and refraction inverted to first
        order; about a millimetre off), so that `project` inverts it exactly.

        Parameters
        ----------
        col, row : array_like
            Pixels, (0, 0) the centre of the top-left pixel.
        h_m : array_like
            Heights above the WGS84 ellipsoid, metres. The three broadcast to
            shape ``S``.
        tol_px : float
            Converged when the image residual max(|F|) / pitch is at most
            this, pixels.
        max_iter : int
            Cap on Newton iterations.
        full_output : bool
            If True return an `EphemerisLocalization` (per-point status)
            instead of raising for failed points.

        Returns
        -------
        lon_deg, lat_deg : (*S) ndarray
            Degrees.

        Raises
        ------
        ValueError
            For non-finite inputs or bad solver options.
        EphemerisError
            When ``full_output`` is False and some points fail.
        """
        _check_solver(tol_px, max_iter)
        shape, (c, r, h) = _flat(col, row, h_m)
        _check_finite(("col", "row", "h_m"), (c, r, h))
        P = c.size
        status = np.full(P, 3, np.int64)
        its = np.zeros(P, np.int64)
        in_time = self._time_ok(r)
        status[~in_time] = 1
        G0 = np.full((P, 3), np.nan)
        with np.errstate(invalid="ignore"):
            if in_time.any():
                G0[in_time] = self._ray_guess(c[in_time], r[in_time], h[in_time])
        good0 = np.all(np.isfinite(G0), axis=-1)
        status[in_time & ~good0] = 2
        lon = np.full(P, np.nan)
        lat = np.full(P, np.nan)
        if good0.any():
            lo, la, _ = ecef2geodetic(G0[good0])
            lon[good0], lat[good0] = np.radians(lo), np.radians(la)
        todo = np.flatnonzero(good0)
        pitch = self.support.det_pitch_mm
        for it in range(1, int(max_iter) + 1):
            g = _ground(lon[todo], lat[todo], h[todo])
            e = self._evaluate(c[todo], r[todo], g, "G")
            res = np.max(np.abs(e.F), axis=-1) / pitch
            done = e.ok & (res <= tol_px)
            status[todo[~e.ok]] = 2
            status[todo[done]] = 0
            its[todo] = it
            step = e.ok & ~done
            if not step.any():
                break
            sel = todo[step]
            dG = np.stack([g.east[step] * (g.n_h[step] * g.cos_lat[step])[:, None],
                           g.north[step] * g.m_h[step][:, None]], -1)  # (p, 3, 2) per radian
            J = e.F_G[step] @ dG
            try:
                d = np.linalg.solve(J, -e.F[step][..., None])[..., 0]
            except np.linalg.LinAlgError:
                status[sel] = 3
                break
            lon[sel] += d[:, 0]
            lat[sel] += d[:, 1]
            todo = sel
        status[(status == 0) & ~self._time_ok(r)] = 1
        return self._finish(shape, np.degrees(lon), np.degrees(lat), status, its, full_output, "localized")


# --- JSON support file ----------------------------------------------------------
_JSON_FORMAT = "sensorgraph-ephemeris/1"

_SUPPORT_ARRAYS = ("tlc_row", "tlc_t_s", "eph_t_s", "eph_p_ecef_m", "eph_v_ecef_m_s", "att_t_s", "att_q", "cam_q")
_SUPPORT_SCALARS = ("epoch_utc", "n_rows", "n_cols", "principal_distance_mm", "det_origin_x_mm",
                    "det_origin_y_mm", "det_pitch_mm", "source")


def write_ephemeris_json(model: EphemerisModel, path) -> None:
    """Write the adjusted model (corrections, effects, full support data) to a JSON file.

    Parameters
    ----------
    model : EphemerisModel
    path : str or os.PathLike

    Notes
    -----
    Floats are written with Python's shortest round-tripping repr, so
    `read_ephemeris_json` returns a model equal bit for bit. Layout:
    ``{"format": "sensorgraph-ephemeris/1", "corrections": {name: value}, "effects":
    {aberration, light_time, refraction}, "interpolation": {eph_nodes,
    att_nodes}, "support": {SupportData fields}}``; ``support.source`` names
    the ISD file the data came from.
    """
    import json

    if not isinstance(model, EphemerisModel):
        raise TypeError(f"`model` must be an EphemerisModel, got {type(model).__name__}")
    sd = model.support
    doc = {
        "format": _JSON_FORMAT,
        "corrections": model.correction_dict,
        "correction_units": {n: DEFAULT_SIGMAS[n].unit for n in CORRECTION_NAMES},
        "effects": {"aberration": model.aberration, "light_time": model.light_time, "refraction": model.refraction},
        "interpolation": {"eph_nodes": model.eph_nodes, "att_nodes": model.att_nodes},
        "support": {
            **{k: getattr(sd, k) for k in _SUPPORT_SCALARS},
            **{k: getattr(sd, k).tolist() for k in _SUPPORT_ARRAYS},
        },
    }
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, allow_nan=False)


def read_ephemeris_json(path) -> EphemerisModel:
    """Read a model written by `write_ephemeris_json`.

    Raises
    ------
    ValueError
        If the file is not such a document, or a key is missing or invalid
        (the message names it).
    OSError
        If the file cannot be read.
    """
    import json

    with open(path, encoding="utf-8-sig") as fh:
        try:
            doc = json.load(fh)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != _JSON_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else doc
        raise ValueError(f"{path}: key 'format' must be {_JSON_FORMAT!r}, got {got!r}")

    def get(d, key, where):
        if not isinstance(d, dict) or key not in d:
            raise ValueError(f"{path}: missing key {where}{key!r}")
        return d[key]

    corr = get(doc, "corrections", "")
    vec = [get(corr, n, "corrections.") for n in CORRECTION_NAMES]
    extra = set(corr) - set(CORRECTION_NAMES)
    if extra:
        raise ValueError(f"{path}: unknown key(s) in 'corrections': {sorted(extra)}")
    sup = get(doc, "support", "")
    kwargs = {k: get(sup, k, "support.") for k in _SUPPORT_SCALARS + _SUPPORT_ARRAYS}
    eff = get(doc, "effects", "")
    itp = get(doc, "interpolation", "")
    try:
        support = SupportData(**kwargs)
        return EphemerisModel(
            support, vec,
            aberration=get(eff, "aberration", "effects."), light_time=get(eff, "light_time", "effects."),
            refraction=get(eff, "refraction", "effects."),
            eph_nodes=get(itp, "eph_nodes", "interpolation."), att_nodes=get(itp, "att_nodes", "interpolation."),
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from exc
