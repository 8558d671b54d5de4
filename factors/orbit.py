"""Keplerian orbital pushbroom model (after Kratky 1989; Srinivas et al. 2007): 26 parameters.

A linear array behind a lens of focal length f rides a Keplerian orbit and is
tilted across track by a view angle (SPOT's steerable mirror). The sensor
position and attitude follow from the nominal orbit elements in continuous
time; small attitude and position refinements are polynomials in time. Pure
numpy: no GTSAM is needed to project a point.

Conventions
-----------
===============  ============================================================
time             t in seconds from the frame-centre line:
                 ``t = (row - centre_row) * line_period_s``
image            (col, row) pixels, (0, 0) the centre of the top-left pixel;
                 row = line (time), col = detector:
                 ``y_mm = (col - (n_cols - 1) / 2) * pixel_size_mm``
image space      x along track, y across track (to the left of the flight),
                 z up (towards the viewer, away from the Earth); mm. The
                 detector line is x = 0, the principal point is the array's
                 middle: image point (0, y, -f) is detector y
ground           ECEF metres (EPSG:4978) or WGS84 (lon_deg, lat_deg, h_m)
inertial frame   the ECEF axes frozen at the frame-centre epoch (t = 0):
                 ``p_ecef(t) = R3(omega_E t) p_inertial(t)``, so every
                 element is Earth-fixed at t = 0 and the Earth's rotation is
                 the node's apparent drift ``Omega(t) = Omega - omega_E t``
rotations        passive (frame) rotations as in `factors.rotations`:
                 ``R1(a) = [[1, 0, 0], [0, c, s], [0, -s, c]]``,
                 ``R3(a) = [[c, s, 0], [-s, c, 0], [0, 0, 1]]``
angles           radians; degrees only at boundaries, in names (``*_deg``)
===============  ============================================================

The model
---------
Orbit (Keplerian): mean motion :math:`n = \\sqrt{GM / a^3}`, mean anomaly
:math:`M(t) = n (\\tau + t)` with :math:`\\tau` the time since perigee passage
at the frame centre, Kepler's equation :math:`E - e \\sin E = M`, true anomaly
:math:`\\nu`, radius :math:`r = a (1 - e \\cos E)` and travelled angle
(argument of latitude) :math:`u = \\omega + \\nu`.

Sensor (nominal) axes in ECEF: :math:`M_s = P\\,R_3(u) R_1(i) R_3(\\Omega - \\omega_E t)`.
:math:`R_3(u) R_1(i) R_3(\\Omega)` has rows (radial, along-track, orbit
normal) in the inertial frame; the fixed axis permutation
``P = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]`` makes them (along-track, orbit
normal, radial) = image (x, y, z). These are the three rotations that Kratky
and Srinivas write :math:`M_{sensor} = M_3(u) M_2(i) M_1(\\Omega)`, with axes
named for their roles (about the orbit normal by the travelled angle, about
the nodal line by the inclination, about the pole by the node); here they are
the classical Z-X-Z sequence about the ECEF axes.

Projection centre: :math:`S = M_s^T q`, :math:`q(t) = (d_x(t), d_y(t), r(t) + d_z(t))`,
i.e. the Keplerian position plus refinements along track, across track and
radially (metres, each a quadratic in t).

Rotation: :math:`M = M_{view} M_{attitude} M_s`, with
:math:`M_{view} = R_1(\\psi)` (across-track view angle: a positive angle
tilts the line of sight towards +y, the left of the flight) and
:math:`M_{attitude} = R_3(\\text{yaw}) R_2(\\text{pitch}) R_1(\\text{roll})`
= `factors.rotations.opk_matrix` (roll, pitch, yaw), each angle a quadratic
in t. With :math:`p = M (G - S)` for a ground point G (ECEF),

.. math::

    x = -f \\frac{p_0}{p_2},\\qquad y = -f \\frac{p_1}{p_2},

the point is imaged at the time t* of the line condition x(t*) = 0, on row
``centre_row + t* / line_period_s`` and col
``(n_cols - 1) / 2 + y(t*) / pixel_size_mm``.

The 26 parameters (`ORBIT_PARAMS`, vector order)
-----------------------------------------------
== ===================  =======  ==============================================
 0 ``Omega_rad``         rad      right ascension of the ascending node from
                                  the ECEF X axis at t = 0 (the longitude of
                                  the node at the frame-centre epoch)
 1 ``i_rad``             rad      inclination
 2 ``argp_rad``          rad      argument of perigee
 3 ``a_m``               m        semi-major axis
 4 ``e``                 1        eccentricity, 0 <= e < 1
 5 ``t_perigee_s``       s        time since perigee passage at the
                                  frame-centre line (tau)
 6 ``view_rad``          rad      across-track view angle psi
 7 ``f_mm``              mm       focal length
 8 ``roll0_rad`` ...     rad,     roll(t) = roll0 + roll1 t + roll2 t^2
10 ``roll2_rad_s2``      rad/s,
                         rad/s^2
11 ``pitch0_rad`` ...             pitch(t), the same form
14 ``yaw0_rad`` ...               yaw(t), the same form
17 ``dx0_m`` ...         m, m/s,  along-track position refinement
19 ``dx2_m_s2``          m/s^2    dx(t) = dx0 + dx1 t + dx2 t^2
20 ``dy0_m`` ...                  across-track (orbit normal) refinement
23 ``dz0_m`` ...                  radial refinement
== ===================  =======  ==============================================

Srinivas et al.'s own Table 1 could not be consulted; these 26 are a
reconstruction from the model's description: 6 orbit elements + view angle +
focal length + 3 attitude angles x 3 coefficients + 3 position refinements
x 3 coefficients. The set is deliberately redundant (e.g. roll0 and the view
angle are the same rotation when pitch = yaw = 0, and a near-circular orbit
hardly separates argp from t_perigee_s): it is meant to be adjusted with
a-priori weights (`DEFAULT_SIGMAS`, `default_sigmas`).

Not modelled: orbit perturbations (J2 nodal regression is ~2e-7 rad/s, i.e.
metres over a scene; the position refinements absorb it), precession,
nutation and polar motion (the inertial frame is only the ECEF frame frozen at
t = 0), light time and aberration, detector-line offsets and lens distortion.

References
----------
Kratky, V. (1989), "On-line aspects of stereophotogrammetric processing of
SPOT images", PE&RS 55(3): 311-316 (orbit-based rigorous SPOT model).
Srinivas et al. (2007): the orbital parameter model with 26 parameters (its
Table 1 was not available here; see "The 26 parameters" above).
Vallado, D. A. (2013), "Fundamentals of Astrodynamics and Applications",
4th ed.: Kepler's equation, anomalies and their partial derivatives.
NIMA TR8350.2 (3rd ed., 2000), Table 3.1: GM and omega_E of WGS84.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .geodesy import WGS84_A_M, WGS84_B_M, ecef2geodetic, enu_rotation, geodetic2ecef, metres_per_degree
from .pushbroom import PushbroomError
from .line_time import solve_line_time

__all__ = [
    "WGS84_GM_M3_S2",
    "WGS84_OMEGA_E_RAD_S",
    "ORBIT_PARAMS",
    "ORBIT_STATUS",
    "OrbitError",
    "OrbitProjection",
    "OrbitalPushbroom",
    "solve_kepler",
    "DEFAULT_SIGMAS",
    "default_sigmas",
    "free_indices",
]

# physical constants live in factors.geodesy (WGS84, NIMA TR8350.2)
from .geodesy import WGS84_GM_M3_S2, WGS84_OMEGA_E_RAD_S  # noqa: E402

ORBIT_PARAMS: tuple[str, ...] = (
    "Omega_rad", "i_rad", "argp_rad", "a_m", "e", "t_perigee_s",
    "view_rad", "f_mm",
    "roll0_rad", "roll1_rad_s", "roll2_rad_s2",
    "pitch0_rad", "pitch1_rad_s", "pitch2_rad_s2",
    "yaw0_rad", "yaw1_rad_s", "yaw2_rad_s2",
    "dx0_m", "dx1_m_s", "dx2_m_s2",
    "dy0_m", "dy1_m_s", "dy2_m_s2",
    "dz0_m", "dz1_m_s", "dz2_m_s2",
)
"""The 26 parameters in vector order (see the module docstring for meanings and units)."""

N_PARAMS = len(ORBIT_PARAMS)
_ATT = slice(8, 17)  # (roll, pitch, yaw) x (t^0, t^1, t^2)
_POS = slice(17, 26)  # (dx, dy, dz) x (t^0, t^1, t^2)

ORBIT_STATUS: dict[int, str] = {
    0: "ok",
    1: "outside the image's time range: no line sees the point",
    2: "behind the sensor",
    3: "solver did not converge",
    4: "the line of sight misses the height surface",
}
"""Per-point status codes of `OrbitalPushbroom.project_ecef` and `.localize_ecef`."""

# image (x, y, z) = (along track, orbit normal, radial) = rows 1, 2, 0 of R3(u) R1(i) R3(Omega)
_P = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


class OrbitError(PushbroomError):
    """Some points could not be projected or localised (codes of `ORBIT_STATUS`).

    Attributes
    ----------
    indices : ndarray of int
        Flat indices (C order over the broadcast input shape) of the points.
    status : ndarray of int
        Their status codes.
    """


@dataclass(frozen=True)
class OrbitProjection:
    """Per-point outcome of `OrbitalPushbroom.project_ecef` with ``full_output=True``.

    Attributes
    ----------
    col, row : ndarray
        Pixels (input shape); NaN where ``status != 0``.
    t_s : ndarray
        Time of imaging t*, seconds from the frame-centre line; NaN where failed.
    status : ndarray of int
        `ORBIT_STATUS` codes 0-3.
    iterations : ndarray of int
        Newton iterations, plus those of the bracketing fallback.
    """

    col: np.ndarray
    row: np.ndarray
    t_s: np.ndarray
    status: np.ndarray
    iterations: np.ndarray


# --- small helpers -------------------------------------------------------------
def _rot1(a):
    """R1(a) and dR1/da, shapes a.shape + (3, 3)."""
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    dR = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1] = c
    R[..., 1, 2] = s
    R[..., 2, 1] = -s
    R[..., 2, 2] = c
    dR[..., 1, 1] = -s
    dR[..., 1, 2] = c
    dR[..., 2, 1] = -c
    dR[..., 2, 2] = -s
    return R, dR


def _rot3(a):
    """R3(a) and dR3/da, shapes a.shape + (3, 3)."""
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    dR = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = s
    R[..., 1, 0] = -s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    dR[..., 0, 0] = -s
    dR[..., 0, 1] = c
    dR[..., 1, 0] = -c
    dR[..., 1, 1] = -s
    return R, dR


def _opk_derivatives(o, p, k):
    """`factors.rotations.opk_matrix_derivatives` for (N,) angles, the same products in the same order,
    with the matrices filled in place (numpy's stacking of 36 small arrays cost more than the products)."""
    co, so, cp, sp, ck, sk = np.cos(o), np.sin(o), np.cos(p), np.sin(p), np.cos(k), np.sin(k)
    n = o.shape
    Mo, Mp, Mk, dMo, dMp, dMk = (np.zeros(n + (3, 3)) for _ in range(6))
    Mo[..., 0, 0] = 1.0
    Mo[..., 1, 1], Mo[..., 1, 2], Mo[..., 2, 1], Mo[..., 2, 2] = co, so, -so, co
    Mp[..., 0, 0], Mp[..., 0, 2], Mp[..., 1, 1], Mp[..., 2, 0], Mp[..., 2, 2] = cp, -sp, 1.0, sp, cp
    Mk[..., 0, 0], Mk[..., 0, 1], Mk[..., 1, 0], Mk[..., 1, 1], Mk[..., 2, 2] = ck, sk, -sk, ck, 1.0
    dMo[..., 1, 1], dMo[..., 1, 2], dMo[..., 2, 1], dMo[..., 2, 2] = -so, co, -co, -so
    dMp[..., 0, 0], dMp[..., 0, 2], dMp[..., 2, 0], dMp[..., 2, 2] = -sp, -cp, cp, -sp
    dMk[..., 0, 0], dMk[..., 0, 1], dMk[..., 1, 0], dMk[..., 1, 1] = -sk, ck, -ck, -sk
    KP = Mk @ Mp
    return KP @ Mo, KP @ dMo, Mk @ dMp @ Mo, dMk @ Mp @ Mo


def _mv(A, v):
    """Batched matrix-vector product (..., 3, 3) x (..., 3)."""
    return np.einsum("...ij,...j->...i", A, v)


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


def _points(name, value) -> np.ndarray:
    p = np.asarray(value, dtype=float)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"`{name}` must have shape (..., 3), got {p.shape}")
    bad = ~np.all(np.isfinite(p.reshape(-1, 3)), axis=1)
    if bad.any():
        raise ValueError(f"`{name}` has non-finite points at flat indices {np.flatnonzero(bad)[:10].tolist()}")
    return p


def solve_kepler(mean_anomaly_rad, e, *, tol_rad: float = 1e-15, max_iter: int = 30) -> np.ndarray:
    """Eccentric anomaly E of Kepler's equation E - e sin E = M, vectorised Newton.

    Parameters
    ----------
    mean_anomaly_rad : array_like
        Mean anomaly M, radians (any real value; not reduced).
    e : float
        Eccentricity, 0 <= e < 1.
    tol_rad : float
        Stop when every Newton step is at most ``tol_rad`` x max(1, |E|), radians.
    max_iter : int
        Iteration cap; for e < 0.9 Newton from E0 = M + e sin M needs < 10.

    Returns
    -------
    E : ndarray
        Eccentric anomaly, radians, same shape as M (E - M is in [-e, e]).

    Raises
    ------
    ValueError
        If ``e`` is outside [0, 1).
    """
    if not (0.0 <= e < 1.0):
        raise ValueError(f"`e` must lie in [0, 1), got {e}")
    M = np.asarray(mean_anomaly_rad, dtype=float)
    E = M + e * np.sin(M)
    for _ in range(int(max_iter)):
        step = (E - e * np.sin(E) - M) / (1.0 - e * np.cos(E))
        E = E - step
        if np.all(np.abs(step) <= tol_rad * np.maximum(1.0, np.abs(E))):
            break
    return E


# --- a-priori sigmas and parameter selection (pure numpy; used by orbit_factor and the sensor adapter)
def default_sigmas(*, duration_s: float = 9.0, radius_m: float = 7.2e6, position_m: float = 20.0,
                   angle_rad: float = 5e-5, f_mm: float = 0.1) -> np.ndarray:
    """A-priori sigmas of the 26 parameters (`ORBIT_PARAMS` order and units).

    Parameters
    ----------
    duration_s : float
        Image duration, s (SPOT-like: 6,000 lines x 1.5 ms = 9 s).
    radius_m : float
        Orbit radius, m, turning position sigmas into angles.
    position_m : float
        Ephemeris accuracy per axis, m.
    angle_rad : float
        Attitude (and view angle) accuracy, rad (5e-5 rad = 10 arc seconds,
        ~45 m on the ground from 900 km).
    f_mm : float
        Focal-length calibration accuracy, mm.

    Returns
    -------
    sigmas : (26,) ndarray
        ============================  ==========================================
        Omega_rad, i_rad, argp_rad    position_m / radius_m (the node, the
                                      plane's tilt and the perigee each move
                                      the satellite by ~position_m)
        a_m                           position_m
        e                             position_m / radius_m (a de ~ dr)
        t_perigee_s                   position_m / v, v = sqrt(GM / radius_m)
        view_rad                      angle_rad
        f_mm                          f_mm
        roll, pitch, yaw k = 0, 1, 2  angle_rad / (duration_s / 2)^k
        dx, dy, dz k = 0, 1, 2        position_m / (duration_s / 2)^k
        ============================  ==========================================

        The k-th coefficient of a polynomial alone moves its element by the
        base sigma at the image ends (t = +-duration_s / 2).
    """
    half = 0.5 * float(duration_s)
    if not half > 0:
        raise ValueError(f"`duration_s` must be > 0, got {duration_s}")
    for name, v in (("radius_m", radius_m), ("position_m", position_m), ("angle_rad", angle_rad), ("f_mm", f_mm)):
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"`{name}` must be a finite number > 0, got {v}")
    ang = position_m / radius_m
    v = math.sqrt(WGS84_GM_M3_S2 / radius_m)
    powers = half ** -np.arange(3.0)
    return np.concatenate([
        [ang, ang, ang, position_m, ang, position_m / v, angle_rad, f_mm],
        np.tile(angle_rad * powers, 3),
        np.tile(position_m * powers, 3),
    ])


DEFAULT_SIGMAS: np.ndarray = default_sigmas()
"""A-priori sigmas for a SPOT-like image (`default_sigmas` defaults): 20 m ephemeris, 5e-5 rad
attitude and view angle, 0.1 mm focal length, over a 9 s image; (26,) in `ORBIT_PARAMS` order and units."""
DEFAULT_SIGMAS.setflags(write=False)


def free_indices(free=None) -> np.ndarray:
    """Indices into `ORBIT_PARAMS` of the names ``free`` (default: all 26, in order).

    Raises
    ------
    ValueError
        For unknown or repeated names.
    """
    if free is None:
        return np.arange(len(ORBIT_PARAMS))
    names = tuple(free)
    unknown = [n for n in names if n not in ORBIT_PARAMS]
    if unknown or len(set(names)) != len(names) or not names:
        raise ValueError(f"`free` must be distinct names from ORBIT_PARAMS, got {names}")
    return np.array([ORBIT_PARAMS.index(n) for n in names], dtype=int)


# --- the sensor frame at time t ------------------------------------------------
@dataclass(frozen=True)
class _Frame:
    """Orbit, sensor axes and their time derivatives at times t (N,)."""

    t: np.ndarray
    B: np.ndarray  # (N, 3) powers 1, t, t^2
    M_mean: np.ndarray  # mean anomaly (N,)
    r: np.ndarray  # orbit radius (N,), m
    nu: np.ndarray  # true anomaly (N,)
    dnu_dM: np.ndarray
    dr_dM: np.ndarray
    Ms: np.ndarray  # (N, 3, 3) ECEF -> nominal sensor axes
    Ms_u: np.ndarray  # dMs/du
    Ms_O: np.ndarray  # dMs/dOmega
    Ms_dot: np.ndarray
    q: np.ndarray  # (N, 3) projection centre in nominal sensor axes, m
    q_dot: np.ndarray
    V: np.ndarray  # (3, 3) view rotation
    Ma: np.ndarray  # (N, 3, 3) attitude rotation
    dMa: tuple  # d/droll, d/dpitch, d/dyaw
    A: np.ndarray  # (N, 3, 3) = V Ma
    A_dot: np.ndarray


@dataclass(frozen=True, eq=False)
class OrbitalPushbroom:
    """A pushbroom sensor on a Keplerian orbit: the 26-parameter model (module docstring).

    Parameters
    ----------
    params : (26,) array_like
        Values of `ORBIT_PARAMS`, in their units (rad, m, 1, s, mm, ...).
    pixel_size_mm : float
        Detector pitch, mm (> 0).
    n_cols : int
        Number of detectors.
    n_rows : int
        Number of lines.
    line_period_s : float
        Time between lines, s (> 0).
    centre_row : float or None
        The line exposed at t = 0; None for ``(n_rows - 1) / 2``.

    Raises
    ------
    ValueError
        For non-finite parameters, e outside [0, 1), a_m or f_mm <= 0, or bad
        sizes.
    """

    params: np.ndarray
    pixel_size_mm: float
    n_cols: int
    n_rows: int
    line_period_s: float
    centre_row: float | None = None

    def __post_init__(self):
        p = np.array(self.params, dtype=float)
        if p.shape != (N_PARAMS,):
            raise ValueError(f"`params` must have shape ({N_PARAMS},), got {p.shape}")
        if not np.all(np.isfinite(p)):
            bad = [ORBIT_PARAMS[i] for i in np.flatnonzero(~np.isfinite(p))]
            raise ValueError(f"`params` has non-finite entries: {bad}")
        if not (0.0 <= p[4] < 1.0):
            raise ValueError(f"`params` e must lie in [0, 1), got {p[4]}")
        if not p[3] > 0:
            raise ValueError(f"`params` a_m must be > 0, got {p[3]}")
        if not p[7] > 0:
            raise ValueError(f"`params` f_mm must be > 0, got {p[7]}")
        p.setflags(write=False)
        object.__setattr__(self, "params", p)
        object.__setattr__(self, "pixel_size_mm", _finite("pixel_size_mm", self.pixel_size_mm, positive=True))
        object.__setattr__(self, "line_period_s", _finite("line_period_s", self.line_period_s, positive=True))
        object.__setattr__(self, "n_cols", _count("n_cols", self.n_cols))
        object.__setattr__(self, "n_rows", _count("n_rows", self.n_rows))
        c = 0.5 * (self.n_rows - 1) if self.centre_row is None else _finite("centre_row", self.centre_row)
        object.__setattr__(self, "centre_row", float(c))

    # ---- construction and parameter access -------------------------------
    @classmethod
    def from_elements(cls, *, pixel_size_mm, n_cols, n_rows, line_period_s, centre_row=None, **values):
        """A model from named parameters (`ORBIT_PARAMS` names; missing ones are 0).

        Raises
        ------
        ValueError
            For a name not in `ORBIT_PARAMS`.
        """
        unknown = sorted(set(values) - set(ORBIT_PARAMS))
        if unknown:
            raise ValueError(f"unknown parameter name(s) {unknown}; expected names from ORBIT_PARAMS")
        v = np.array([float(values.get(n, 0.0)) for n in ORBIT_PARAMS])
        return cls(v, pixel_size_mm, n_cols, n_rows, line_period_s, centre_row)

    def named(self) -> dict[str, float]:
        """The parameters as a dict name -> value (units in the names)."""
        return dict(zip(ORBIT_PARAMS, self.params.tolist()))

    def with_params(self, params) -> "OrbitalPushbroom":
        """A copy with the (26,) parameter vector replaced."""
        return dataclasses.replace(self, params=np.asarray(params, float))

    def with_values(self, **values) -> "OrbitalPushbroom":
        """A copy with some parameters (by `ORBIT_PARAMS` name) replaced."""
        unknown = sorted(set(values) - set(ORBIT_PARAMS))
        if unknown:
            raise ValueError(f"unknown parameter name(s) {unknown}; expected names from ORBIT_PARAMS")
        v = self.params.copy()
        for k, x in values.items():
            v[ORBIT_PARAMS.index(k)] = float(x)
        return self.with_params(v)

    # ---- timing -----------------------------------------------------------
    @property
    def centre_col(self) -> float:
        """Col of the middle of the array (y_mm = 0), pixels."""
        return 0.5 * (self.n_cols - 1)

    def row_to_t_s(self, row):
        """Time (s from the frame-centre line) of line ``row`` (pixels)."""
        return (np.asarray(row, dtype=float) - self.centre_row) * self.line_period_s

    def t_s_to_row(self, t_s):
        """Line (pixels) exposed at time ``t_s`` (s from the frame-centre line)."""
        return self.centre_row + np.asarray(t_s, dtype=float) / self.line_period_s

    @property
    def mean_motion_rad_s(self) -> float:
        """n = sqrt(GM / a^3), rad/s."""
        return math.sqrt(WGS84_GM_M3_S2 / self.params[3] ** 3)

    # ---- the sensor frame ---------------------------------------------------
    def _frame(self, t) -> _Frame:
        th = self.params
        Om, inc, argp, a, e, tau, psi = th[:7]
        t = np.asarray(t, float)
        n = math.sqrt(WGS84_GM_M3_S2 / a**3)
        Mm = n * (tau + t)
        E = solve_kepler(Mm, e)
        cE, sE = np.cos(E), np.sin(E)
        r = a * (1.0 - e * cE)
        eta = math.sqrt(1.0 - e * e)
        nu = 2.0 * np.arctan2(math.sqrt(1.0 + e) * np.sin(0.5 * E), math.sqrt(1.0 - e) * np.cos(0.5 * E))
        dnu_dM = a * a * eta / r**2
        dr_dM = a * a * e * sE / r
        R3u, dR3u = _rot3(argp + nu)
        R1i = _rot1(inc)[0]
        R3O, dR3O = _rot3(Om - WGS84_OMEGA_E_RAD_S * t)
        Ms = _P @ R3u @ R1i @ R3O
        Ms_u = _P @ dR3u @ R1i @ R3O
        Ms_O = _P @ R3u @ R1i @ dR3O
        Ms_dot = Ms_u * (n * dnu_dM)[:, None, None] - WGS84_OMEGA_E_RAD_S * Ms_O
        o, z = np.ones_like(t), np.zeros_like(t)
        B = np.stack([o, t, t * t], -1)
        Bd = np.stack([z, o, 2.0 * t], -1)
        att_c = th[_ATT].reshape(3, 3)
        pos_c = th[_POS].reshape(3, 3)
        att, att_d = B @ att_c.T, Bd @ att_c.T
        q = B @ pos_c.T
        q[:, 2] += r
        q_dot = Bd @ pos_c.T
        q_dot[:, 2] += n * dr_dM
        Ma, dMr, dMp, dMy = _opk_derivatives(att[:, 0], att[:, 1], att[:, 2])
        V = _rot1(psi)[0]
        A = V @ Ma
        A_dot = V @ (dMr * att_d[:, 0, None, None] + dMp * att_d[:, 1, None, None] + dMy * att_d[:, 2, None, None])
        return _Frame(t, B, Mm, r, nu, dnu_dM, dr_dM, Ms, Ms_u, Ms_O, Ms_dot, q, q_dot, V, Ma, (dMr, dMp, dMy),
                      A, A_dot)

    def satellite_position_ecef(self, t_s) -> np.ndarray:
        """Projection centre S(t), ECEF metres, shape ``t_s.shape + (3,)``."""
        t = np.asarray(t_s, float)
        fr = self._frame(t.reshape(-1))
        return np.einsum("nji,nj->ni", fr.Ms, fr.q).reshape(t.shape + (3,))

    def rotation_ecef(self, t_s) -> np.ndarray:
        """Object-to-image rotation M(t) = M_view M_attitude M_s from ECEF axes, shape ``t_s.shape + (3, 3)``."""
        t = np.asarray(t_s, float)
        fr = self._frame(t.reshape(-1))
        return (fr.A @ fr.Ms).reshape(t.shape + (3, 3))

    def inertial_position_m(self, t_s) -> np.ndarray:
        """Keplerian position (no refinements) in the inertial frame of t = 0, metres, ``t_s.shape + (3,)``.

        ``R3(Omega)^T R1(i)^T R3(u)^T (r, 0, 0)``: the textbook orbit, for
        checks against Kepler's laws.
        """
        t = np.asarray(t_s, float).reshape(-1)
        fr = self._frame(t)
        # undo the Earth's rotation: p_inertial = R3(omega_E t)^T p_ecef
        R = _rot3(WGS84_OMEGA_E_RAD_S * t)[0]
        rad = fr.Ms[:, 2, :] * fr.r[:, None]  # radial unit vector (ECEF) x r
        return np.einsum("nji,nj->ni", R, rad).reshape(np.shape(t_s) + (3,))

    # ---- the line condition -------------------------------------------------
    def _image(self, fr: _Frame, G):
        """x, y (mm) and their time derivatives for ECEF points G (N, 3) at the frame's times."""
        f = self.params[7]
        w = _mv(fr.Ms, G) - fr.q
        p = _mv(fr.A, w)
        w_dot = _mv(fr.Ms_dot, G) - fr.q_dot
        p_dot = _mv(fr.A_dot, w) + _mv(fr.A, w_dot)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = -f * p[:, 0] / p[:, 2]
            y = -f * p[:, 1] / p[:, 2]
            x_dot = -f * (p_dot[:, 0] * p[:, 2] - p[:, 0] * p_dot[:, 2]) / p[:, 2] ** 2
            y_dot = -f * (p_dot[:, 1] * p[:, 2] - p[:, 1] * p_dot[:, 2]) / p[:, 2] ** 2
        return w, p, x, y, x_dot, y_dot

    def _x_p2(self, t, G):
        fr = self._frame(t)
        _, p, x, _, _, _ = self._image(fr, G)
        return x, p[:, 2]

    def _solve_time(self, G, tol_px, max_iter, margin_rows, n_scan):
        """t* (N,), status (N,), iterations (N,) for ECEF points G (N, 3)."""
        if not (tol_px > 0 and math.isfinite(tol_px)):
            raise ValueError(f"`tol_px` must be a positive number of lines, got {tol_px}")
        if int(max_iter) < 1:
            raise ValueError(f"`max_iter` must be >= 1, got {max_iter}")
        if not (margin_rows >= 0 and math.isfinite(margin_rows)):
            raise ValueError(f"`margin_rows` must be a finite number >= 0, got {margin_rows}")
        if int(n_scan) < 1:
            raise ValueError(f"`n_scan` must be >= 1, got {n_scan}")
        T = self.line_period_s
        lo = float(self.row_to_t_s(-0.5 - margin_rows))
        hi = float(self.row_to_t_s(self.n_rows - 0.5 + margin_rows))
        tol_t = tol_px * T

        def rate(tt, GG):
            _, _, x, _, x_dot, _ = self._image(self._frame(tt), GG)
            return x, x_dot

        return solve_line_time(rate, self._x_p2, G, lo, hi, tol_t, max_iter, n_scan)

    def _raise_failed(self, status, verb):
        idx = np.flatnonzero(status != 0)
        codes, counts = np.unique(status[idx], return_counts=True)
        why = "; ".join(f"{c} {ORBIT_STATUS[int(s)]}" for s, c in zip(codes, counts))
        raise OrbitError(
            f"{idx.size} of {status.size} point(s) not {verb} ({why}); first flat indices {idx[:10].tolist()}. "
            "Pass full_output=True for per-point status.",
            idx,
            status[idx],
        )

    # ---- ground to image ------------------------------------------------------
    def project_ecef(self, p_ecef, *, tol_px: float = 1e-8, max_iter: int = 20, margin_rows: float = 0.0,
                     n_scan: int = 32, full_output: bool = False):
        """Ground (ECEF) to image, solving the line time.

        Newton on the line condition x(t) = 0 from the frame centre (analytic
        dx/dt through the orbit, the Earth's rotation and the polynomials),
        all points at once. Points where Newton does not converge, leaves the
        time window or lands behind the sensor go to a fallback: x and the
        depth p_2 are scanned at ``n_scan + 1`` times across the window and
        the first sign change in front of the sensor is refined by bracketed
        Newton (bisection whenever a step leaves the bracket).

        Parameters
        ----------
        p_ecef : (..., 3) array_like
            Ground points, ECEF metres; shape ``S + (3,)``.
        tol_px : float
            Converged when the last time step is at most ``tol_px`` lines (the
            step is applied; Newton is quadratic, so the result sits at the
            float64 floor, ~1e-10 px here).
        max_iter : int
            Cap on Newton iterations (and, plus the bisections needed, on the
            fallback's).
        margin_rows : float
            Lines beyond rows -0.5 and n_rows - 0.5 where a point is still
            accepted (the polynomials extrapolated), >= 0.
        n_scan : int
            Intervals of the fallback's scan.
        full_output : bool
            Return an `OrbitProjection` instead of raising for failed points.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels; or an `OrbitProjection`.

        Raises
        ------
        ValueError
            For a bad ``p_ecef`` or solver option.
        OrbitError
            (not ``full_output``) when some points are not imaged, with their
            flat indices and `ORBIT_STATUS` codes.
        """
        G = _points("p_ecef", p_ecef)
        shape = G.shape[:-1]
        G = G.reshape(-1, 3)
        t, status, its = self._solve_time(G, tol_px, max_iter, margin_rows, n_scan)
        ok = status == 0
        col = np.full(t.shape, np.nan)
        if ok.any():
            y = self._image(self._frame(t[ok]), G[ok])[3]
            col[ok] = self.centre_col + y / self.pixel_size_mm
        row = self.t_s_to_row(t)
        if full_output:
            return OrbitProjection(col.reshape(shape), row.reshape(shape), t.reshape(shape), status.reshape(shape),
                                   its.reshape(shape))
        if not ok.all():
            self._raise_failed(status, "imaged")
        return col.reshape(shape), row.reshape(shape)

    def project(self, lon_deg, lat_deg, h_m, **options):
        """Ground (lon_deg, lat_deg degrees WGS84, h_m metres above the ellipsoid) to (col, row) pixels.

        ``options`` are those of `project_ecef`; the inputs broadcast to ``S``.
        """
        return self.project_ecef(geodetic2ecef(lon_deg, lat_deg, h_m), **options)

    def project_enu(self, frame, p_enu, **options):
        """Ground points ``p_enu`` (..., 3), ENU metres in the `LocalFrame` ``frame``, to (col, row) pixels.

        ``options`` are those of `project_ecef`. (Image to ENU:
        ``frame.ecef2enu(model.localize_ecef(col, row, h_m))``.)
        """
        return self.project_ecef(frame.enu2ecef(p_enu), **options)

    def project_jacobians_ecef(self, p_ecef, *, tol_px: float = 1e-8, max_iter: int = 20, margin_rows: float = 0.0,
                               n_scan: int = 32):
        """Ground (ECEF) to image and the Jacobians of (col, row).

        Parameters
        ----------
        p_ecef : (..., 3) array_like
            ECEF metres, shape ``S + (3,)``.
        tol_px, max_iter, margin_rows, n_scan
            As `project_ecef`.

        Returns
        -------
        col, row : (*S) ndarray
            Pixels.
        J_ground : (*S, 2, 3) ndarray
            d(col, row)/d p_ecef, pixels per metre (row 0 col, row 1 row).
        J_params : (*S, 2, 26) ndarray
            d(col, row)/d(params) in `ORBIT_PARAMS` order, pixels per unit of
            each parameter.

        Raises
        ------
        OrbitError
            When some points are not imaged.

        Notes
        -----
        With the line condition x(t, theta) = 0 and its root t*, the implicit
        function theorem gives

        .. math::

            \\frac{dt^*}{d\\theta} = -\\frac{\\partial x/\\partial\\theta}{\\dot x},\\qquad
            \\frac{dy^*}{d\\theta} = \\frac{\\partial y}{\\partial\\theta} + \\dot y\\,\\frac{dt^*}{d\\theta},

        ``d row = dt*/T`` and ``d col = dy*/pixel_size_mm``. The partials of
        p = A (M_s G - q) are closed forms: dp/dG = A M_s; the node, the
        inclination and the travelled angle enter through dM_s; a, e and tau
        through u = argp + nu(M, e) and r(M, e) with (Vallado 2013)

        .. math::

            \\frac{\\partial \\nu}{\\partial M} = \\frac{a^2\\sqrt{1-e^2}}{r^2},\\;
            \\frac{\\partial r}{\\partial M} = \\frac{a^2 e \\sin E}{r},\\;
            \\frac{\\partial \\nu}{\\partial e}\\Big|_M = \\frac{\\sin\\nu\\,(2 + e\\cos\\nu)}{1-e^2},\\;
            \\frac{\\partial r}{\\partial e}\\Big|_M = -a\\cos\\nu,

        and :math:`\\partial M/\\partial a = -3M/(2a)`, :math:`\\partial M/\\partial\\tau = n`;
        the view angle and attitude through dA; the position refinements as
        -A e_j t^k.
        """
        G = _points("p_ecef", p_ecef)
        shape = G.shape[:-1]
        G = G.reshape(-1, 3)
        t, status, _ = self._solve_time(G, tol_px, max_iter, margin_rows, n_scan)
        if not (status == 0).all():
            self._raise_failed(status, "imaged")
        fr = self._frame(t)
        w, p, x, y, x_dot, y_dot = self._image(fr, G)
        J_ground, J_params = self._jacobians(fr, G, w, p, x, y, x_dot, y_dot)
        col = self.centre_col + y / self.pixel_size_mm
        row = self.t_s_to_row(t)
        return (col.reshape(shape), row.reshape(shape), J_ground.reshape(shape + (2, 3)),
                J_params.reshape(shape + (2, N_PARAMS)))

    def project_jacobians(self, lon_deg, lat_deg, h_m, **options):
        """`project_jacobians_ecef` for geodetic input.

        Returns
        -------
        col, row : (*S) ndarray
        J_ground : (*S, 2, 3) ndarray
            d(col, row)/d(lon_deg, lat_deg, h_m): pixels per degree, per
            degree, per metre.
        J_params : (*S, 2, 26) ndarray
        """
        lon, lat, h = np.broadcast_arrays(*(np.asarray(v, float) for v in (lon_deg, lat_deg, h_m)))
        col, row, Je, Jp = self.project_jacobians_ecef(geodetic2ecef(lon, lat, h), **options)
        m_lon, m_lat = metres_per_degree(lat, h)
        scale = np.stack([m_lon, m_lat, np.ones_like(m_lon)], -1)[..., None, :]
        D = np.swapaxes(enu_rotation(lon, lat), -1, -2) * scale  # d p_ecef / d(lon_deg, lat_deg, h_m)
        return col, row, Je @ D, Jp

    def _jacobians(self, fr, G, w, p, x, y, x_dot, y_dot):
        th = self.params
        a, e, f = th[3], th[4], th[7]
        n = self.mean_motion_rad_s
        N = G.shape[0]
        A = fr.A
        # dp/dtheta, (N, 3, 26)
        dp = np.zeros((N, 3, N_PARAMS))
        Msu_G = _mv(fr.Ms_u, G)
        e3 = np.array([0.0, 0.0, 1.0])
        i_mat = _P @ _rot3(th[2] + fr.nu)[0] @ _rot1(th[1])[1] @ _rot3(th[0] - WGS84_OMEGA_E_RAD_S * fr.t)[0]
        dp[:, :, 0] = _mv(A, _mv(fr.Ms_O, G))
        dp[:, :, 1] = _mv(A, _mv(i_mat, G))
        dp[:, :, 2] = _mv(A, Msu_G)
        dM_da = -1.5 * fr.M_mean / a
        eta2 = 1.0 - e * e
        cnu, snu = np.cos(fr.nu), np.sin(fr.nu)
        dnu_de = snu * (2.0 + e * cnu) / eta2
        dr_de = -a * cnu
        dr_da = fr.r / a + fr.dr_dM * dM_da

        def orbit_col(du, dr):
            return _mv(A, Msu_G * du[:, None] - dr[:, None] * e3)

        dp[:, :, 3] = orbit_col(fr.dnu_dM * dM_da, dr_da)
        dp[:, :, 4] = orbit_col(dnu_de, dr_de)
        dp[:, :, 5] = orbit_col(fr.dnu_dM * n, fr.dr_dM * n)
        dV = _rot1(th[6])[1]
        dp[:, :, 6] = _mv(dV @ fr.Ma, w)
        for j, dMj in enumerate(fr.dMa):  # roll, pitch, yaw
            v = _mv(fr.V @ dMj, w)
            dp[:, :, 8 + 3 * j: 11 + 3 * j] = v[:, :, None] * fr.B[:, None, :]
        for j in range(3):  # dx, dy, dz
            dp[:, :, 17 + 3 * j: 20 + 3 * j] = -A[:, :, j, None] * fr.B[:, None, :]
        dp_dG = A @ fr.Ms
        p0, p1, p2 = p[:, 0, None], p[:, 1, None], p[:, 2, None]

        def chain(dpx):
            x_th = -f * (dpx[:, 0] * p2 - p0 * dpx[:, 2]) / p2**2
            y_th = -f * (dpx[:, 1] * p2 - p1 * dpx[:, 2]) / p2**2
            return x_th, y_th

        x_th, y_th = chain(dp)
        x_th[:, 7] += x / f  # explicit focal-length terms
        y_th[:, 7] += y / f
        x_G, y_G = chain(dp_dG)

        def implicit(x_th, y_th):
            dt = -x_th / x_dot[:, None]
            dy = y_th + y_dot[:, None] * dt
            return np.stack([dy / self.pixel_size_mm, dt / self.line_period_s], axis=1)

        return implicit(x_G, y_G), implicit(x_th, y_th)

    # ---- image to ground --------------------------------------------------
    def line_of_sight_ecef(self, col, row):
        """The line of sight of image points.

        Parameters
        ----------
        col, row : array_like
            Pixels, broadcast to ``S``.

        Returns
        -------
        origin_ecef : (*S, 3) ndarray
            Projection centre at the line's time, ECEF metres.
        direction_ecef : (*S, 3) ndarray
            Unit vector towards the scene: ``M^T (0, y_mm, -f)`` normalised.
        """
        c, r = np.broadcast_arrays(np.asarray(col, float), np.asarray(row, float))
        for name, v in (("col", c), ("row", r)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"`{name}` has non-finite values at flat indices "
                                 f"{np.flatnonzero(~np.isfinite(v))[:10].tolist()}")
        shape = c.shape
        fr = self._frame(self.row_to_t_s(r).reshape(-1))
        y = ((c.reshape(-1) - self.centre_col) * self.pixel_size_mm)
        v = np.stack([np.zeros_like(y), y, np.full_like(y, -self.params[7])], -1)
        d = np.einsum("nji,nj->ni", fr.A @ fr.Ms, v)
        S = np.einsum("nji,nj->ni", fr.Ms, fr.q)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return S.reshape(shape + (3,)), d.reshape(shape + (3,))

    def localize_ecef(self, col, row, h_m, *, tol_m: float = 1e-7, max_iter: int = 10, full_output: bool = False):
        """Image to ground: the point of the line of sight at height ``h_m`` above the WGS84 ellipsoid.

        Parameters
        ----------
        col, row : array_like
            Pixels.
        h_m : array_like
            Height above the ellipsoid, metres. The three broadcast to ``S``.
        tol_m : float
            Converged when the height misfit is at most ``tol_m`` metres
            (the last Newton step is still applied). Heights computed from
            ECEF coordinates of ~6.4e6 m carry ~1e-9 m of rounding, so much
            tighter tolerances cannot be met.
        max_iter : int
            Newton iterations on the range along the ray (3 suffice).
        full_output : bool
            Return ``(p_ecef, status)`` instead of raising for failed rays.

        Returns
        -------
        p_ecef : (*S, 3) ndarray
            ECEF metres (NaN where failed); with ``full_output`` also the
            `ORBIT_STATUS` codes (0, 3 or 4).

        Raises
        ------
        OrbitError
            (not ``full_output``) for rays that miss the surface or did not converge.

        Notes
        -----
        First the ray meets the ellipsoid with semi-axes (a + h, b + h) (a
        quadratic, nearest root in front); then Newton on the range s along
        the ray, ``s -= (h(s) - h) / (u . d)`` with u the ellipsoid normal at
        the current point (dh/ds = u . d exactly). Rows and columns outside
        the image are not rejected (the polynomials are extrapolated).
        """
        c, r, h = np.broadcast_arrays(*(np.asarray(v, float) for v in (col, row, h_m)))
        if not np.all(np.isfinite(h)):
            bad = np.flatnonzero(~np.isfinite(h))[:10].tolist()
            raise ValueError(f"`h_m` has non-finite values at flat indices {bad}")
        shape = c.shape
        S, d = self.line_of_sight_ecef(c, r)
        S, d, hf = S.reshape(-1, 3), d.reshape(-1, 3), h.reshape(-1)
        ax, bz = WGS84_A_M + hf, WGS84_B_M + hf
        w = np.stack([1.0 / ax, 1.0 / ax, 1.0 / bz], -1)
        Sw, dw = S * w, d * w
        qa = np.sum(dw * dw, -1)
        qb = 2.0 * np.sum(Sw * dw, -1)
        qc = np.sum(Sw * Sw, -1) - 1.0
        disc = qb * qb - 4.0 * qa * qc
        hit = disc >= 0
        with np.errstate(invalid="ignore"):
            s = (-qb - np.sqrt(np.where(hit, disc, 0.0))) / (2.0 * qa)
        hit &= s > 0
        status = np.where(hit, 3, 4).astype(np.int64)
        act = np.flatnonzero(hit)
        for _ in range(int(max_iter)):
            if act.size == 0:
                break
            X = S[act] + s[act, None] * d[act]
            lon, lat, hh = ecef2geodetic(X)
            up = enu_rotation(lon, lat)[..., 2, :]
            ds = (hh - hf[act]) / np.sum(up * d[act], -1)
            s[act] -= ds
            done = np.abs(hh - hf[act]) <= tol_m
            status[act[done]] = 0
            act = act[~done]
        P = S + s[:, None] * d
        P[status != 0] = np.nan
        if full_output:
            return P.reshape(shape + (3,)), status.reshape(shape)
        if np.any(status != 0):
            self._raise_failed(status, "localised")
        return P.reshape(shape + (3,))

    def localize(self, col, row, h_m, **options):
        """Image to ground: (lon_deg, lat_deg) of (col, row) pixels at height ``h_m`` (m above WGS84).

        ``options`` are those of `localize_ecef` (not ``full_output``).
        """
        options.pop("full_output", None)
        lon, lat, _ = ecef2geodetic(self.localize_ecef(col, row, h_m, **options))
        return lon, lat
