"""The Keplerian orbital pushbroom (`factors.orbit`, 26 parameters) as a `Sensor`.

Parameters: the `factors.orbit.ORBIT_PARAMS` named by the option ``free``
(default all 26, in the given order), absolute values in the units of their
names (rad, m, 1, s, mm, and per second, per second squared of the time from
the frame-centre line); the others stay at the model's values. Prior mean:
the model as constructed. No IO parameters (the focal length ``f_mm`` is an
image parameter).

The ground point goes ENU -> ECEF (``p_ecef = R^T p_enu + origin``, R =
``frame.rotation``); the Jacobians are the model's own analytic ones
(`OrbitalPushbroom.project_jacobians_ecef`: implicit function theorem on the
line condition), so ``J_point = J_ecef @ R^T`` (pixels per metre) and
``J_params`` are the columns ``free`` of the 26. Points are imaged within
``margin_rows`` lines beyond the image's first and last rows (option, default
50, as `PushbroomSensor`); others fail with the model's per-point status
(1 outside the time range, 2 behind the sensor, 3 not converged), the codes
of `PROJECTION_STATUS`.

Default a-priori sigmas (`prior_sigmas(position_m=20.0, angle_rad=5e-5,
f_mm=0.1)`): `factors.orbit.default_sigmas` for this image, the duration
``n_rows * line_period_s`` and the radius the a-priori semi-major axis:
``position_m`` (m) ephemeris accuracy per axis, turned into the orbit
elements' angles over the radius and into the time since perigee over the
orbital speed; ``angle_rad`` (rad; 5e-5 = 10 arc seconds) attitude and view
angle; ``f_mm`` (mm) focal-length calibration; the k-th power coefficient of
each attitude and position polynomial gets sigma / (duration / 2)^k, i.e. it
alone moves its element by sigma at the image ends. The defaults are those of
`default_sigmas` (SPOT-like pre-adjustment accuracies); the keyword names are
shared with `PushbroomSensor` and `EphemerisSensor`.

Support file: `factors.orbit_io` JSON (``.orbit.json``), bit-for-bit exact.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..geodesy import LocalFrame
from ..orbit import (
    ORBIT_PARAMS,
    OrbitalPushbroom,
    OrbitError,
    default_sigmas,
    free_indices,
)
from ..orbit_io import read_orbit_json, write_orbit_json
from .base import SensorBase

__all__ = ["OrbitSensor", "ORBIT_PARAM_UNITS"]

ORBIT_PARAM_UNITS: tuple[str, ...] = (
    "rad", "rad", "rad", "m", "1", "s", "rad", "mm",
    *("rad", "rad s^-1", "rad s^-2") * 3,
    *("m", "m s^-1", "m s^-2") * 3,
)
"""Units of `ORBIT_PARAMS`, in order (the sensor style: "rad s^-1" for the ``_rad_s`` names)."""

_DEFAULT_KEYWORDS = {k: inspect.signature(default_sigmas).parameters[k].default
                     for k in ("position_m", "angle_rad", "f_mm")}  # 20 m, 5e-5 rad, 0.1 mm
_SOLVER_OPTIONS = ("tol_px", "max_iter", "n_scan")
_LOCALIZE_STATUS = {0: 0, 3: 3, 4: 5}  # ORBIT_STATUS 4 (the ray misses the height surface) -> 5


@dataclass(frozen=True, eq=False)
class OrbitSensor(SensorBase):
    """An `OrbitalPushbroom` bound to a local frame, with some of its 26 parameters free.

    Parameters
    ----------
    orbit : OrbitalPushbroom
        The a-priori model (the parameters not in ``free`` are held at its values).
    frame : LocalFrame
    free : sequence of str, optional
        `ORBIT_PARAMS` names that are parameters, in parameter order; default all 26.
    params : (k,) array_like, optional
        Their values, units of the names (default the model's).
    margin_rows : float
        Lines beyond rows -0.5 and n_rows - 0.5 where points are still
        imaged (the polynomials extrapolated), >= 0.
    solver_options : mapping, optional
        ``tol_px``, ``max_iter``, ``n_scan`` of the model's line-time solve
        (`OrbitalPushbroom.project_ecef`); default the model's defaults. Not
        a block-file option (not in ``OPTIONS``): the resection
        (`factors.orbit_factor.resect_orbit`) passes its own.
    """

    kind: ClassVar[str] = "orbit"
    OPTIONS: ClassVar[tuple] = ("free", "margin_rows")
    support_suffix: ClassVar[str] = ".orbit.json"
    sigma_keywords: ClassVar[dict] = _DEFAULT_KEYWORDS
    io_names: ClassVar[tuple] = ()

    orbit: OrbitalPushbroom
    frame: LocalFrame
    free: tuple = ORBIT_PARAMS
    params: np.ndarray = None
    io_params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margin_rows: float = 50.0
    solver_options: dict = None

    def __post_init__(self):
        self._require_wgs84("a Keplerian orbit model")
        if not isinstance(self.orbit, OrbitalPushbroom):
            raise TypeError(f"`orbit` must be an OrbitalPushbroom, got {type(self.orbit).__name__}")
        if not isinstance(self.frame, LocalFrame):
            raise TypeError(f"`frame` must be a LocalFrame, got {type(self.frame).__name__}")
        idx = free_indices([self.free] if isinstance(self.free, str) else self.free)
        object.__setattr__(self, "free", tuple(ORBIT_PARAMS[i] for i in idx))
        object.__setattr__(self, "_idx", idx)
        if self.params is None:
            p = self.orbit.params[idx].copy()
        else:
            p = np.array(self.params, dtype=float).reshape(-1)
            if p.shape != idx.shape:
                raise ValueError(f"`params` must have {idx.size} entries (one per `free` parameter), got {p.size}")
        object.__setattr__(self, "params", p)
        if not (float(self.margin_rows) >= 0 and np.isfinite(self.margin_rows)):
            raise ValueError(f"`margin_rows` must be a finite number >= 0, got {self.margin_rows!r}")
        object.__setattr__(self, "margin_rows", float(self.margin_rows))
        opts = dict(self.solver_options or {})
        bad = sorted(set(opts) - set(_SOLVER_OPTIONS))
        if bad:
            raise ValueError(f"unknown `solver_options` {bad}; expected some of {_SOLVER_OPTIONS}")
        object.__setattr__(self, "solver_options", opts)

    # ------------------------------------------------------------ construction
    @classmethod
    def from_model(cls, model, frame, *, free=None, margin_rows=50.0, **_):
        """The sensor of ``model`` (an `OrbitalPushbroom`) in ``frame``; options as the fields."""
        return cls(model, frame, ORBIT_PARAMS if free is None else free, margin_rows=margin_rows)

    @classmethod
    def read_support(cls, path):
        """(OrbitalPushbroom, None) from an orbit JSON (`factors.orbit_io.read_orbit_json`)."""
        return read_orbit_json(path), None

    @property
    def image_box(self) -> tuple:
        """(col_min, col_max, row_min, row_max): the outer pixel edges, pixels."""
        return (-0.5, self.orbit.n_cols - 0.5, -0.5, self.orbit.n_rows - 0.5)

    # ------------------------------------------------------------ parameters
    @property
    def param_names(self) -> tuple:
        return self.free

    @property
    def param_units(self) -> tuple:
        return tuple(ORBIT_PARAM_UNITS[i] for i in self._idx)

    @property
    def model(self) -> OrbitalPushbroom:
        """The model with the free parameters at ``params`` (the others as constructed)."""
        v = np.array(self.orbit.params, dtype=float)
        v[self._idx] = self.params
        return self.orbit.with_params(v)

    def prior_sigmas(self, **keywords) -> np.ndarray:
        """(k,) sigmas in the units of ``param_names``: `default_sigmas` of this image (module docstring).

        Keywords ``position_m`` (m), ``angle_rad`` (rad), ``f_mm`` (mm), each
        a finite number > 0.
        """
        kw = self._keywords(keywords)
        m = self.orbit
        s = default_sigmas(duration_s=m.n_rows * m.line_period_s, radius_m=float(m.params[3]),
                           **{k: float(v) for k, v in kw.items()})
        return s[self._idx]

    # ------------------------------------------------------------ projection
    def _project(self, p, jacobians):
        m = self.model
        G = self.frame.enu2ecef(p)

        opts = self.solver_options

        def solve():
            pr = m.project_ecef(G, margin_rows=self.margin_rows, full_output=True, **opts)
            return (np.asarray(pr.col, float).reshape(-1), np.asarray(pr.row, float).reshape(-1),
                    np.asarray(pr.status, np.int64).reshape(-1))

        def jac(sel):  # one line-time solve per call
            c, r, Jg, Jt = m.project_jacobians_ecef(G[sel], margin_rows=self.margin_rows, **opts)
            return (c, r, *self._ecef_chain(Jg, Jt))

        return self._project_by_status(p.shape[0], jacobians, solve, jac, OrbitError)

    def localize(self, col, row, h_m, **_):
        """Image points at heights ``h_m`` (m above the ellipsoid) to local points, by the model's own solve.

        Returns
        -------
        p_enu : (N, 3) ndarray
            Metres in ``frame``; NaN where ``status != 0``.
        status : (N,) ndarray of int
            `PROJECTION_STATUS` codes: 3 not converged, 5 the line of sight
            never reaches the height surface (the model's `ORBIT_STATUS` 4).
            Rows outside the image are extrapolated, not rejected.
        """
        c, r, h = (np.asarray(a, dtype=float).reshape(-1) for a in np.broadcast_arrays(col, row, h_m))
        P, st = self.model.localize_ecef(c, r, h, full_output=True)
        status = np.array([_LOCALIZE_STATUS.get(int(s), 3) for s in np.asarray(st).reshape(-1)], np.int64)
        ok = status == 0
        p = np.full((c.size, 3), np.nan)
        if ok.any():
            p[ok] = self.frame.ecef2enu(np.asarray(P, float).reshape(-1, 3)[ok])
        return p, status

    def write(self, path) -> Path:
        """The model at the current parameters as an orbit JSON (`factors.orbit_io.write_orbit_json`)."""
        write_orbit_json(self.model, path)
        return Path(path)
