"""Support file of the Keplerian orbital pushbroom (`factors.orbit.OrbitalPushbroom`) as JSON.

The model lives in ECEF, so the file carries no local frame. Format
(``"format": "sensorgraph-orbit/1"``), every value in the unit its name
carries (`factors.orbit.ORBIT_PARAMS`: rad, m, 1, s, mm, and rates per
second and per second squared of the time from the frame-centre line)::

    {"format": "sensorgraph-orbit/1",
     "params": {"Omega_rad": 1.93, "i_rad": 1.722, "argp_rad": 1.5708,
                "a_m": 7200000.0, "e": 0.0011, "t_perigee_s": 5935.1,
                "view_rad": 0.349, "f_mm": 1082.0, "roll0_rad": 0.0, ...,
                "dz2_m_s2": 0.0},
     "pixel_size_mm": 0.013, "n_cols": 6000, "n_rows": 6000,
     "line_period_s": 0.0015, "centre_row": 2999.5}

``params`` holds all 26 names, no others. Floats are written with Python's
shortest round-trip ``repr`` (what `json` does), so `read_orbit_json` returns
a model equal bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .orbit import ORBIT_PARAMS, OrbitalPushbroom
from .support_files import _number as _support_number

__all__ = ["ORBIT_FORMAT", "orbit_to_dict", "orbit_from_dict", "write_orbit_json", "read_orbit_json"]

ORBIT_FORMAT = "sensorgraph-orbit/1"
"""Value of the ``format`` field of an orbit support file."""

_SCALARS = ("pixel_size_mm", "n_cols", "n_rows", "line_period_s", "centre_row")
_INTEGERS = {"n_cols", "n_rows"}


def orbit_to_dict(model: OrbitalPushbroom) -> dict:
    """A JSON-ready mapping of ``model`` (layout in the module docstring).

    Raises
    ------
    TypeError
        If ``model`` is not an `OrbitalPushbroom`.
    """
    if not isinstance(model, OrbitalPushbroom):
        raise TypeError(f"`model` must be an OrbitalPushbroom, got {type(model).__name__}")
    return {
        "format": ORBIT_FORMAT,
        "params": {n: float(v) for n, v in zip(ORBIT_PARAMS, model.params)},
        "pixel_size_mm": float(model.pixel_size_mm),
        "n_cols": int(model.n_cols),
        "n_rows": int(model.n_rows),
        "line_period_s": float(model.line_period_s),
        "centre_row": float(model.centre_row),
    }


def _get(d, key, where, field):
    if not isinstance(d, dict):
        raise ValueError(f"{where}: `{field or 'document'}` must be a JSON object, got {type(d).__name__}")
    if key not in d:
        raise ValueError(f"{where}: missing field `{field + '.' if field else ''}{key}`")
    return d[key]


def _number(value, where, field, integer=False):
    """`factors.support_files._number` (the camera files' check), its message prefixed by the file."""
    try:
        return _support_number(value, field, integer)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


WGS84_POLAR_RADIUS_M = 6_356_752.314  # b of WGS84: no orbit's perigee lies below it


def orbit_from_dict(d: dict, where: str = "orbit") -> OrbitalPushbroom:
    """The model of a mapping written by `orbit_to_dict`.

    Parameters
    ----------
    d : dict
    where : str
        Named in error messages (the file, say).

    Raises
    ------
    ValueError
        Wrong ``format``, a missing or unknown field, a value of the wrong
        type; the model's own validation (e outside [0, 1), a_m <= 0, ...)
        prefixed with ``where``.
    """
    fmt = _get(d, "format", where, "")
    if fmt != ORBIT_FORMAT:
        raise ValueError(f"{where}: `format` must be {ORBIT_FORMAT!r}, got {fmt!r}")
    extra = sorted(set(d) - {"format", "params", *_SCALARS})
    if extra:
        raise ValueError(f"{where}: unknown field(s) {extra}")
    params = _get(d, "params", where, "")
    vec = np.array([_number(_get(params, n, where, "params"), where, f"params.{n}") for n in ORBIT_PARAMS])
    unknown = sorted(set(params) - set(ORBIT_PARAMS))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {['params.' + n for n in unknown]}; "
                         "expected the names of ORBIT_PARAMS")
    kw = {k: _number(_get(d, k, where, ""), where, k, k in _INTEGERS) for k in _SCALARS}
    a, e = vec[ORBIT_PARAMS.index("a_m")], vec[ORBIT_PARAMS.index("e")]
    if np.isfinite(a) and np.isfinite(e) and 0 <= e < 1 and a * (1.0 - e) <= WGS84_POLAR_RADIUS_M:
        raise ValueError(f"{where}: `params.a_m` {a:g} m with e {e:g} puts the perigee inside the Earth (polar "
                         f"radius {WGS84_POLAR_RADIUS_M:.0f} m): a semi-major axis in metres from the Earth's centre")
    try:
        return OrbitalPushbroom(vec, **kw)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from exc


def write_orbit_json(model: OrbitalPushbroom, path) -> None:
    """Write ``model`` as an orbit support file (JSON, `orbit_to_dict`); reading it back is exact.

    Parameters
    ----------
    model : OrbitalPushbroom
    path : str or os.PathLike
    """
    text = json.dumps(orbit_to_dict(model), indent=1, allow_nan=False)
    Path(path).write_text(text + "\n", encoding="utf-8")


def read_orbit_json(path) -> OrbitalPushbroom:
    """Read an orbit support file written by `write_orbit_json`.

    Raises
    ------
    ValueError
        The file is not JSON or not an orbit support file; the message names
        the file and the field.
    OSError
        The file cannot be read.
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8-sig"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not JSON ({exc})") from None
    return orbit_from_dict(d, where=str(p))
