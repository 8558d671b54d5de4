"""The sensor interface: what every sensor model offers the estimation layer.

A *sensor* is one image's model bound to the local ENU frame of an
estimation, with its adjustable parameters exposed as one vector. Every
problem in `estimation` (block triangulation with its backends, resection,
refinement, identifiability) is written once against this interface; a new
sensor is a new module implementing it, not a new branch.

The contract (`Sensor`)
-----------------------
==================  ==========================================================
``kind``            short name, the block file's ``"sensor"`` value
``frame``           the `LocalFrame` of every ground point passed in or out
``param_names``     names of the image's own adjustable parameters, (k,);
``param_units``     and their units (strings such as "px", "m", "rad",
                    "m s^-1")
``params``          their current values, (k,) float; the a-priori model is
                    the sensor as constructed, its ``params`` the prior mean
``io_names``        parameters several images of one camera may share (an IO
                    group); () when the sensor has none
``io_params``       their current values
``sigma_keywords``  {keyword: default} of `prior_sigmas`
``with_params``     a new sensor at other parameter values (additive
                    parameterisation: an update is ``params + delta``)
``prior_sigmas``    default a-priori sigmas of ``params`` from the keywords,
                    (k,), ``inf`` = no prior for that parameter
``io_prior_sigmas`` default a-priori sigmas of some ``io_names``
``project``         N local points -> `SensorProjection` (col, row, status)
``project_jacobians`` the same with J_point (N, 2, 3) px/m, J_params
                    (N, 2, k) and J_io (N, 2, j), in one vectorised call;
                    both take ``guess`` (N, 2) pixels, optional, where the
                    answer is expected (closed-form sensors ignore it)
``uses_guess``      optional class attribute, True when the projection is
                    an iterative solve started at ``guess`` (the ephemeris
                    model): the block engine then passes each
                    observation's last projected pixel
``localize``        image points at ellipsoidal heights -> local points
``model``           the underlying model at the current parameters (None if
                    it cannot be written as one, e.g. an RPC compensation
                    that does not fold)
``write``           the model's support file
``image_box``       (col_min, col_max, row_min, row_max) pixels of the image
``height_range_m``  (h_min, h_max) the model is meant for, or None
==================  ==========================================================

Conventions: pixels (col, row) with (0, 0) the centre of the top-left pixel;
ground points (N, 3) east/north/up metres in ``frame``; heights in metres
above the ellipsoid; residual conventions are the caller's (predicted -
measured). A point a sensor cannot project (outside its time range or
domain, behind the camera, no convergence) gets a non-zero ``status`` and NaN
pixels and Jacobian rows; the sensor never raises for it.

`SensorBase` implements the parts that are the same for every sensor
(validation, ``with_params``, IO defaults, localisation at an ellipsoidal
height by iterating a plane localisation); the per-sensor modules fill in the
rest. Registering a kind (`register_sensor`) makes it readable from block
files.
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from ..geodesy import LocalFrame

__all__ = [
    "PROJECTION_STATUS",
    "SensorProjection",
    "Sensor",
    "SensorBase",
    "as_points",
    "partial_sigmas",
    "parameter_index",
]

PROJECTION_STATUS = {
    0: "ok",
    1: "outside the sensor's time range or domain",
    2: "behind the sensor",
    3: "not converged",
    4: "ray parallel to the height surface",
    5: "ray points away from the height surface",
}
"""Meaning of `SensorProjection.status` (and of localisation status) codes."""


@dataclass(frozen=True)
class SensorProjection:
    """Pixels of N ground points and, when asked, the Jacobians.

    Attributes
    ----------
    col, row : (N,) ndarray
        Pixels, (0, 0) the centre of the top-left pixel; NaN where
        ``status != 0``.
    status : (N,) ndarray of int
        0 = projected; otherwise a code of `PROJECTION_STATUS`.
    J_point : (N, 2, 3) ndarray or None
        d(col, row) / d p_enu, pixels per metre.
    J_params : (N, 2, k) ndarray or None
        d(col, row) / d params, pixels per unit of each parameter.
    J_io : (N, 2, j) ndarray or None
        d(col, row) / d io_params (j = len(io_names)).
    """

    col: np.ndarray
    row: np.ndarray
    status: np.ndarray
    J_point: np.ndarray | None = None
    J_params: np.ndarray | None = None
    J_io: np.ndarray | None = None

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: projected."""
        return self.status == 0

    @property
    def pixels(self) -> np.ndarray:
        """(N, 2) (col, row)."""
        return np.column_stack([self.col, self.row])


@runtime_checkable
class Sensor(Protocol):
    """The sensor interface (see the module docstring for the contract)."""

    kind: ClassVar[str]
    frame: LocalFrame
    param_names: tuple
    param_units: tuple
    params: np.ndarray
    io_names: tuple
    io_params: np.ndarray
    sigma_keywords: Mapping

    def with_params(self, params=None, io_params=None) -> "Sensor": ...

    def prior_sigmas(self, **keywords) -> np.ndarray: ...

    def io_prior_sigmas(self, names) -> np.ndarray: ...

    def project(self, p_enu, *, guess=None) -> SensorProjection: ...

    def project_jacobians(self, p_enu, *, guess=None) -> SensorProjection: ...

    def localize(self, col, row, h_m) -> tuple[np.ndarray, np.ndarray]: ...

    @property
    def model(self) -> Any: ...

    def write(self, path) -> Path: ...

    @property
    def image_box(self) -> tuple: ...


def as_points(p_enu) -> np.ndarray:
    """(N, 3) float array of local points (ValueError naming the shape otherwise)."""
    p = np.asarray(p_enu, dtype=float)
    if p.ndim == 1 and p.shape == (3,):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"`p_enu` must have shape (N, 3), got {p.shape}")
    return p


def partial_sigmas(names, sigmas, what: str) -> np.ndarray:
    """Validate a sigma vector: positive, or ``inf`` for no prior; one per name."""
    s = np.array(sigmas, dtype=float).reshape(-1)
    if s.shape != (len(names),):
        raise ValueError(f"{what} must have {len(names)} entries ({', '.join(names)}), got {s.size}")
    if not np.all(s > 0) or np.any(np.isnan(s)):
        raise ValueError(f"{what} must be positive (inf = no prior), got {s.tolist()}")
    return s


class SensorBase:
    """Shared behaviour of the sensor adapters (a mixin for frozen dataclasses).

    A subclass is a frozen dataclass with at least the fields ``frame``,
    ``params`` and ``io_params`` and the class attributes ``kind``,
    ``param_names``/``param_units`` (or properties), ``io_names``,
    ``sigma_keywords``; it implements ``_project(p, jacobians)``,
    ``_localize_plane(col, row, u_m)`` or ``localize``, ``prior_sigmas``,
    ``model`` and ``write``.
    """

    kind: ClassVar[str] = ""
    OPTIONS: ClassVar[tuple] = ()
    uses_guess: ClassVar[bool] = False  # True: `project` is an iterative solve started at ``guess``
    height_range_m = None
    io_names: tuple = ()
    sigma_keywords: Mapping = {}
    support_suffix: ClassVar[str] = ".json"

    def _require_wgs84(self, what: str) -> None:
        """ValueError unless the frame is on WGS84 (models defined on the Earth's ellipsoid)."""
        ell = getattr(self.frame, "ellipsoid", None)
        if ell is not None and not ell.is_wgs84:
            raise ValueError(f"{what} is defined on WGS84, but the frame is on {ell.label()} "
                             f"(a = {ell.a_m:.0f} m, b = {ell.b_m:.0f} m): one estimation cannot mix bodies")

    # ------------------------------------------------------------ parameters
    def with_params(self, params=None, io_params=None):
        """A copy at other parameter values (arrays of ``param_names`` / ``io_names`` length)."""
        changes = {}
        if params is not None:
            p = np.array(params, dtype=float).reshape(-1)
            if p.shape != (len(self.param_names),):
                raise ValueError(f"`params` of {self.kind} sensor must have {len(self.param_names)} entries, "
                                 f"got {p.size}")
            changes["params"] = p
        if io_params is not None:
            q = np.array(io_params, dtype=float).reshape(-1)
            if q.shape != (len(self.io_names),):
                raise ValueError(f"`io_params` of {self.kind} sensor must have {len(self.io_names)} entries, "
                                 f"got {q.size}")
            changes["io_params"] = q
        return dataclasses.replace(self, **changes) if changes else self

    def _keywords(self, keywords) -> dict:
        bad = sorted(set(keywords) - set(self.sigma_keywords))
        if bad:
            raise ValueError(f"unknown a-priori sigma keyword(s) {bad} for a {self.kind} sensor; "
                             f"expected {sorted(self.sigma_keywords)}")
        kw = dict(self.sigma_keywords)
        kw.update({k: v for k, v in keywords.items()})
        return kw

    def io_prior_sigmas(self, names) -> np.ndarray:
        """Default sigmas of the IO parameters ``names``; this sensor has none to share."""
        names = tuple(names)
        bad = [n for n in names if n not in self.io_names]
        if bad:
            raise ValueError(f"unknown IO parameter(s) {bad} of a {self.kind} sensor; choose from {self.io_names}")
        return np.zeros(0) if not names else self._io_sigma_table(names)

    def _io_sigma_table(self, names):  # pragma: no cover - sensors with io_names override
        raise ValueError(f"a {self.kind} sensor has no IO parameters")

    # ------------------------------------------------------------ projection
    def project(self, p_enu, *, guess=None) -> SensorProjection:
        """Pixels of local points (N, 3); failures by status, never raised.

        ``guess`` (N, 2) pixels, optional: where the answer is expected (the measurements, in an
        adjustment). Sensors whose projection is an iterative solve start it there (the ephemeris
        model: `EphemerisSensor.project`); the others, closed forms, ignore it. The answer does not
        depend on it (to the solver's tolerance).
        """
        return self._project(as_points(p_enu), False)

    def project_jacobians(self, p_enu, *, guess=None) -> SensorProjection:
        """Pixels and the Jacobians w.r.t. the point, ``params`` and ``io_params``; ``guess`` as
        `project`."""
        return self._project(as_points(p_enu), True)

    def _project_by_status(self, n, jacobians, solve, jac, errors):
        """The projection pattern of sensors whose model raises when any point fails.

        ``jac(sel)`` -> (col, row, J_point, J_params, J_io) of the points ``sel``
        (a slice or an index array), raising one of ``errors`` when one fails;
        ``solve()`` -> (col, row, status) of all N points, never raising. With
        Jacobians the whole batch is tried first (one solve in the common case);
        otherwise, or after a failure, the points are solved with their status
        and the Jacobians computed for those that projected.
        """
        if jacobians:
            try:
                c, r, *J = jac(slice(None))
                return SensorProjection(c, r, np.zeros(n, np.int64), *J)
            except errors:
                pass
        col, row, status = solve()
        status = np.where(np.isin(status, tuple(PROJECTION_STATUS)), status, 3).astype(np.int64)
        ok = status == 0
        col, row = np.where(ok, col, np.nan), np.where(ok, row, np.nan)
        if not jacobians:
            return SensorProjection(col, row, status)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            k, j = len(self.params), len(self.io_params)
            return SensorProjection(col, row, status, np.full((n, 2, 3), np.nan), np.full((n, 2, k), np.nan),
                                    np.full((n, 2, j), np.nan))
        c, r, *J = jac(idx)
        col[idx], row[idx] = c, r
        full = []
        for Jx in J:
            F = np.full((n,) + Jx.shape[1:], np.nan)
            F[idx] = Jx
            full.append(F)
        return SensorProjection(col, row, status, *full)

    def _ecef_chain(self, J_ecef, J_all):
        """For models that project ECEF points with a free subset ``self._idx`` of their parameters:
        (J_point (N, 2, 3) px/m in ENU, J_params (N, 2, k), J_io (N, 2, 0)); p_ecef = R' p_enu + o."""
        return J_ecef @ self.frame.rotation.T, J_all[:, :, self._idx], np.zeros((J_ecef.shape[0], 2, 0))

    # ------------------------------------------------------------ localisation
    def _local_from_geodetic(self, lon_deg, lat_deg, h_m, status):
        """(N, 3) local points of geodetic results, NaN where ``status != 0``; returns (p_enu, status)."""
        status = np.asarray(status, np.int64).reshape(-1)
        ok = status == 0
        p = np.full((status.size, 3), np.nan)
        if ok.any():
            p[ok] = self.frame.geodetic2enu(np.asarray(lon_deg, float).reshape(-1)[ok],
                                            np.asarray(lat_deg, float).reshape(-1)[ok],
                                            np.broadcast_to(np.asarray(h_m, float), status.shape)[ok])
        return p, status

    def localize(self, col, row, h_m, *, iterations: int = 4):
        """Image points to local points at heights ``h_m`` above the ellipsoid.

        Localises on the local plane U = h_m - frame.h_m, then corrects the
        plane height by the difference of the point's ellipsoidal height to
        ``h_m`` (earth curvature, about d^2 / 2R), ``iterations`` times
        (millimetres after two at 20 km from the origin).

        Returns
        -------
        p_enu : (N, 3) ndarray
            Metres in ``frame``; NaN where the ray fails.
        status : (N,) ndarray of int
            `PROJECTION_STATUS` codes (4 parallel, 5 away, ...).
        """
        c, r, h = (np.asarray(a, dtype=float).reshape(-1) for a in np.broadcast_arrays(col, row, h_m))
        u = h - self.frame.h_m
        p, status = self._localize_plane(c, r, u)
        for _ in range(int(iterations)):
            ok = status == 0
            if not ok.any():
                break
            _, _, hh = self.frame.enu2geodetic(p[ok])
            u = u.copy()
            u[ok] += h[ok] - hh
            p, status = self._localize_plane(c, r, u)
        return p, status


def parameter_index(names_all, chosen, what: str = "free") -> np.ndarray:
    """Indices of ``chosen`` (None: all; a sequence of names or of integer indices) into ``names_all``."""
    names_all = tuple(names_all)
    if chosen is None:
        return np.arange(len(names_all))
    if isinstance(chosen, str):
        raise TypeError(f"`{what}` must be a sequence of names from {names_all} or indices, got the string "
                        f"{chosen!r}")
    items = list(chosen)
    if all(isinstance(x, str) for x in items):
        bad = [x for x in items if x not in names_all]
        if bad:
            raise ValueError(f"`{what}` names unknown parameter(s) {bad}; choose from {names_all}")
        idx = np.array([names_all.index(x) for x in items], dtype=int)
    else:
        try:
            idx = np.array([operator.index(x) for x in items], dtype=int)
        except TypeError:
            raise TypeError(f"`{what}` must be names or integer indices, got {items!r}") from None
        if idx.size and (idx.min() < 0 or idx.max() >= len(names_all)):
            raise ValueError(f"`{what}` indices must be in [0, {len(names_all)}), got {idx.tolist()}")
    if len(set(idx.tolist())) != idx.size:
        raise ValueError(f"`{what}` must not repeat parameters, got {items}")
    return idx
