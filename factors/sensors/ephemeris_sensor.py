"""The DigitalGlobe ephemeris + quaternion model (`factors.ephemeris`) as a `Sensor`.

Parameters: the corrections named by the option ``free`` (default all 23 of
`factors.ephemeris.CORRECTION_NAMES`, in the given order), absolute values in
their units (mm, rad, m and their rates per second and per second squared of
the image-centre time Tc); the corrections not in ``free`` stay at the
model's values. Prior mean: the model as constructed (zero corrections for a
fresh ISD file). No IO parameters: the interior corrections belong to one
image's camera calibration and are image parameters here.

The ground point goes ENU -> ECEF (``p_ecef = R^T p_enu + origin``, R =
``frame.rotation``); the Jacobians are the model's own analytic ones
(`EphemerisModel.project_ecef_jacobians`, implicit function theorem), so
``J_point = J_ecef @ R^T`` (pixels per metre) and ``J_params`` are the columns
``free`` of the 23 (pixels per unit of each correction). Failed points
(outside the ephemeris/attitude time span: 1, behind the sensor: 2, no
convergence: 3) come from the model's per-point status (``full_output``);
the codes are those of `PROJECTION_STATUS`.

Default a-priori sigmas (`prior_sigmas(interior_mm=0.008, angle_rad=1e-5,
position_m=1.0)`): `factors.ephemeris.DEFAULT_SIGMAS`, whose rationale they
keep, with one keyword per physical group scaling its group:

==============  ===========================================================
``interior_mm`` the interior corrections' scale, mm (default 0.008, one
                WorldView-1 detector pitch, the calibration stability of a
                space camera): x0, x1, y0, y1 get it, f_mm ten times it
                (0.08 mm, 1e-5 of the principal distance)
``angle_rad``   the attitude offsets omega, phi, kappa, rad (default 1e-5,
                10 urad: star-tracker pointing knowledge, the ISD ERRBIAS of
                the test images); drifts get 0.1 of it per s, accelerations
                0.1 of it per s^2 (an order of magnitude below the offset
                over the ~1 s of an image)
``position_m``  the ECEF position offsets X, Y, Z, m (default 1 m, loose:
                the refined ephemeris is good to decimetres, and position
                and attitude offsets are nearly interchangeable for one
                image, 1 m ~ 1.6 urad); rates get 0.01 of it per s,
                accelerations 0.01 of it per s^2 (centimetres)
==============  ===========================================================

Every correction is ``DEFAULT_SIGMAS[name] * keyword / keyword default``, so
the defaults return `DEFAULT_SIGMAS` exactly; ``inf`` for a keyword leaves
its group without a prior. The names are shared with the other satellite
sensors (``position_m``, ``angle_rad`` of `PushbroomSensor` and
`OrbitSensor`), so one block-file setting loosens every kind alike.

Support files: read a DigitalGlobe ISD XML (`factors.dg_isd.read_dg_isd`) or
the package's ephemeris JSON (`factors.ephemeris.read_ephemeris_json`),
chosen by content (``<`` or ``{``); written as the JSON (all 23 corrections,
floats as repr: read back bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..ephemeris import (
    CORRECTION_NAMES,
    DEFAULT_SIGMAS,
    EphemerisError,
    EphemerisModel,
    read_ephemeris_json,
    write_ephemeris_json,
)
from ..geodesy import LocalFrame
from .base import SensorBase, SensorProjection, as_points

__all__ = ["EphemerisSensor", "EPHEMERIS_SIGMA_GROUPS", "ephemeris_correction_indices"]

_GROUP_REFERENCE = {"interior_mm": "x0_mm", "angle_rad": "omega_rad", "position_m": "X_m"}

EPHEMERIS_SIGMA_GROUPS: dict[str, str] = {
    n: ("interior_mm" if n.endswith("_mm") else "position_m" if n[0] in "XYZ" else "angle_rad")
    for n in CORRECTION_NAMES
}
"""Correction name -> the `EphemerisSensor.prior_sigmas` keyword that scales its sigma."""


def _unit(name: str) -> str:
    """The unit of a correction in the sensor style: "rad s^-1" for DEFAULT_SIGMAS' "rad/s"."""
    return DEFAULT_SIGMAS[name].unit.replace("/s^2", " s^-2").replace("/s", " s^-1")


def _positive_keyword(name: str, value) -> float:
    """A sigma keyword's value: a number > 0 (``inf`` allowed); ValueError naming the keyword otherwise."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if not x > 0:
        raise ValueError(f"a-priori sigma keyword `{name}` must be a number > 0 (inf = no prior), got {value!r}")
    return x


def ephemeris_correction_indices(free) -> np.ndarray:
    """Indices into `CORRECTION_NAMES` of the names ``free`` (None: all 23), in the given order.

    Raises
    ------
    ValueError
        For an unknown or repeated name, or an empty selection (the message
        names ``free``).
    """
    if free is None:
        return np.arange(len(CORRECTION_NAMES))
    names = [free] if isinstance(free, str) else list(free)
    unknown = [n for n in names if n not in CORRECTION_NAMES]
    if unknown:
        raise ValueError(f"`free` has unknown correction name(s) {unknown}; choose from {CORRECTION_NAMES}")
    if not names or len(set(names)) != len(names):
        raise ValueError(f"`free` must be a non-empty list of distinct correction names, got {names}")
    return np.array([CORRECTION_NAMES.index(n) for n in names], dtype=int)


@dataclass(frozen=True, eq=False)
class EphemerisSensor(SensorBase):
    """An `EphemerisModel` bound to a local frame, with some of its 23 corrections as parameters.

    Parameters
    ----------
    ephemeris : EphemerisModel
        The a-priori model: support data, effects, and the values of the
        corrections (those not in ``free`` are held there).
    frame : LocalFrame
    free : sequence of str, optional
        Correction names (`CORRECTION_NAMES`) that are parameters, in
        parameter order; default all 23.
    params : (k,) array_like, optional
        Their values, units of the names (default the model's).
    """

    kind: ClassVar[str] = "ephemeris"
    uses_guess: ClassVar[bool] = True
    OPTIONS: ClassVar[tuple] = ("free",)
    support_suffix: ClassVar[str] = ".ephemeris.json"
    sigma_keywords: ClassVar[dict] = {k: DEFAULT_SIGMAS[n].sigma for k, n in _GROUP_REFERENCE.items()}
    io_names: ClassVar[tuple] = ()

    ephemeris: EphemerisModel
    frame: LocalFrame
    free: tuple = CORRECTION_NAMES
    params: np.ndarray = None
    io_params: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        self._require_wgs84("a DigitalGlobe ephemeris model")
        if not isinstance(self.ephemeris, EphemerisModel):
            raise TypeError(f"`ephemeris` must be an EphemerisModel, got {type(self.ephemeris).__name__}")
        if not isinstance(self.frame, LocalFrame):
            raise TypeError(f"`frame` must be a LocalFrame, got {type(self.frame).__name__}")
        idx = ephemeris_correction_indices(self.free)  # a list, a tuple or one name
        object.__setattr__(self, "free", tuple(CORRECTION_NAMES[i] for i in idx))
        object.__setattr__(self, "_idx", idx)
        if self.params is None:
            p = self.ephemeris.corrections[idx].copy()
        else:
            p = np.array(self.params, dtype=float).reshape(-1)
            if p.shape != idx.shape:
                raise ValueError(f"`params` must have {idx.size} entries (one per `free` correction), got {p.size}")
        object.__setattr__(self, "params", p)

    # ------------------------------------------------------------ construction
    @classmethod
    def from_model(cls, model, frame, *, free=None, **_):
        """The sensor of ``model`` (an `EphemerisModel`) in ``frame``; ``free`` as the field."""
        return cls(model, frame, CORRECTION_NAMES if free is None else free)

    @classmethod
    def read_support(cls, path):
        """(EphemerisModel, None) from an ISD XML or an ephemeris JSON file, told apart by content."""
        with open(path, "rb") as fh:
            head = fh.read(256).lstrip(b"\xef\xbb\xbf \t\r\n")  # a UTF-8 BOM, white space
        if head.startswith(b"{"):
            return read_ephemeris_json(path), None
        from ..dg_isd import read_dg_isd

        return read_dg_isd(path), None

    @property
    def image_box(self) -> tuple:
        """(col_min, col_max, row_min, row_max): the outer pixel edges, pixels."""
        sd = self.ephemeris.support
        return (-0.5, sd.n_cols - 0.5, -0.5, sd.n_rows - 0.5)

    # ------------------------------------------------------------ parameters
    @property
    def param_names(self) -> tuple:
        return self.free

    @property
    def param_units(self) -> tuple:
        return tuple(_unit(n) for n in self.free)

    @property
    def model(self) -> EphemerisModel:
        """The model with the free corrections at ``params`` (the others as constructed)."""
        v = np.array(self.ephemeris.corrections, dtype=float)
        v[self._idx] = self.params
        return self.ephemeris.with_corrections(v)

    def prior_sigmas(self, **keywords) -> np.ndarray:
        """(k,) sigmas in the units of ``param_names``: `DEFAULT_SIGMAS` scaled per group (module docstring).

        Keywords ``interior_mm`` (mm), ``angle_rad`` (rad), ``position_m`` (m):
        positive, or ``inf`` for no prior on that group.
        """
        kw = self._keywords(keywords)
        ratio = {}
        for k, v in kw.items():
            ratio[k] = _positive_keyword(k, v) / self.sigma_keywords[k]
        return np.array([DEFAULT_SIGMAS[n].sigma * ratio[EPHEMERIS_SIGMA_GROUPS[n]] for n in self.free])

    # ------------------------------------------------------------ projection
    def project(self, p_enu, *, guess=None) -> SensorProjection:
        """Pixels of local points (N, 3); failures by status, never raised.

        ``guess`` (N, 2), optional: starting pixels of the model's Newton
        solve (default the image centre, 3-5 iterations); pixels within a
        fraction of a pixel of the answer (the measurements, or the last
        solution in an adjustment) need 1-2. The answer is the same to the
        solver's tolerance (1e-8 px).
        """
        return self._project(as_points(p_enu), False, guess)

    def project_jacobians(self, p_enu, *, guess=None) -> SensorProjection:
        """Pixels and the Jacobians w.r.t. the point, ``params`` and ``io_params``; ``guess`` as `project`."""
        return self._project(as_points(p_enu), True, guess)

    def _project(self, p, jacobians, guess=None):
        m = self.model
        G = self.frame.enu2ecef(p)
        g0 = None
        if guess is not None:
            g0 = np.asarray(guess, dtype=float)
            if g0.shape != (p.shape[0], 2) or not np.all(np.isfinite(g0)):
                raise ValueError(f"`guess` must be finite pixels of shape ({p.shape[0]}, 2), got {g0.shape}")
        solved = {}

        def solve():
            pr = m.project_ecef(G, full_output=True, guess=None if g0 is None else (g0[:, 0], g0[:, 1]))
            solved["col"] = np.asarray(pr.col, float).reshape(-1)
            solved["row"] = np.asarray(pr.row, float).reshape(-1)
            return solved["col"], solved["row"], np.asarray(pr.status, np.int64).reshape(-1)

        def jac(sel):  # after `solve`, from the converged pixels: one Newton step
            if solved:
                start = (solved["col"][sel], solved["row"][sel])
            else:
                start = None if g0 is None else (g0[sel, 0], g0[sel, 1])
            c, r, Jg, Jt = m.project_ecef_jacobians(G[sel], guess=start)
            return (c, r, *self._ecef_chain(Jg, Jt))

        return self._project_by_status(p.shape[0], jacobians, solve, jac, EphemerisError)

    def localize(self, col, row, h_m, **_):
        """Image points at heights ``h_m`` (m above the ellipsoid) to local points, by the model's own solve.

        Returns
        -------
        p_enu : (N, 3) ndarray
            Metres in ``frame``; NaN where ``status != 0``.
        status : (N,) ndarray of int
            `PROJECTION_STATUS` codes (1 line outside the samples, 2 below the
            horizon, 3 not converged).
        """
        c, r, h = (np.asarray(a, dtype=float).reshape(-1) for a in np.broadcast_arrays(col, row, h_m))
        res = self.model.localize(c, r, h, full_output=True)
        return self._local_from_geodetic(res.lon_deg, res.lat_deg, h, res.status)

    def write(self, path) -> Path:
        """The model at the current parameters as an ephemeris JSON (`write_ephemeris_json`)."""
        write_ephemeris_json(self.model, path)
        return Path(path)
