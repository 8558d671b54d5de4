"""Support files of the rigorous models: `FrameCamera` and `PushbroomCamera` as JSON.

A rigorous camera lives in a local east-north-up frame (`LocalFrame`) that
the caller owns, so its support file carries that frame too (optional: a
camera without one is returned with ``frame = None``).

Format (``"format": "sensorgraph-camera/1"``), all lengths in the units of
the model's fields (metres in the local frame, millimetres in the focal
plane, radians, seconds)::

    {"format": "sensorgraph-camera/1", "kind": "frame",
     "frame": {"lon_deg": -104.99, "lat_deg": 39.74, "h_m": 1600.0},
     "io": {"f_mm": 153.28, "x0_mm": 0.0, "y0_mm": 0.0, "pixel_size_mm": 0.025,
            "n_cols": 9280, "n_rows": 9280, "k1": 0.0, "k2": 0.0, "k3": 0.0,
            "p1": 0.0, "p2": 0.0, "distortion_direction": "ideal_to_observed"},
     "position_m": [0.0, 0.0, 3066.0], "opk_rad": [0.01, -0.015, 0.3]}

    {"format": "sensorgraph-camera/1", "kind": "pushbroom", "frame": {...},
     "io": {"f_mm": 10000.0, "y0_mm": 0.0, "pixel_size_mm": 0.0147, "n_cols": 2000,
            "x_offset_mm": 0.0, "curvature_per_mm": 0.0},
     "eo": {"elements": ["X_m", "Y_m", "Z_m", "omega_rad", "phi_rad", "kappa_rad"],
            "coeffs": [[X0, X1, X2], ..., [kappa0, kappa1, kappa2]]},
     "line_period_s": 0.000142857, "n_rows": 2000, "centre_row": 999.5}

The frame ``io.distortion_direction`` (`factors.frame.DISTORTION_DIRECTIONS`)
says where Brown's distortion is evaluated: ``"ideal_to_observed"``
(observed = ideal + d(ideal)) or ``"observed_to_ideal"`` (ideal = observed -
d(observed), the calibration-report convention). It is always written; a
file without it (written before the field existed) reads as
``"ideal_to_observed"``, the only convention of those files, so it gives the
same camera as before.

``coeffs`` row j is element j, column k the coefficient of t**k (metres or
radians per second**k; t in seconds from the centre line), as
`PolynomialEO.coeffs`. Floats are written with Python's shortest round-trip
``repr``, so reading a written file gives the camera back bit for bit.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .frame import DISTORTION_DIRECTIONS, IDEAL_TO_OBSERVED, FrameCamera, FrameIO
from .geodesy import LocalFrame, frame_from_dict
from .pushbroom import EO_ELEMENTS, LinearArrayIO, PolynomialEO, PushbroomCamera

__all__ = ["CAMERA_FORMAT", "camera_to_dict", "camera_from_dict", "write_camera", "read_camera"]

CAMERA_FORMAT = "sensorgraph-camera/1"
"""Value of the ``format`` field of a camera support file."""

_FRAME_IO_FIELDS = ("f_mm", "x0_mm", "y0_mm", "pixel_size_mm", "n_cols", "n_rows", "k1", "k2", "k3", "p1", "p2")
_PUSHBROOM_IO_FIELDS = ("f_mm", "y0_mm", "pixel_size_mm", "n_cols", "x_offset_mm", "curvature_per_mm")
_INT_FIELDS = {"n_cols", "n_rows"}
_DIRECTION_FIELD = "distortion_direction"  # frame io, a string; absent in older files


def _num(x):
    """A JSON-ready float (exact: json writes repr(float)) or int."""
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return int(x)
    return float(x)


def _frame_dict(frame: LocalFrame | None):
    if frame is None:
        return None
    if not isinstance(frame, LocalFrame):
        raise TypeError(f"`frame` must be a LocalFrame or None, got {type(frame).__name__}")
    return frame.to_dict()


def camera_to_dict(camera, frame: LocalFrame | None = None) -> dict:
    """A JSON-ready mapping of a rigorous camera (and its local frame).

    Parameters
    ----------
    camera : FrameCamera or PushbroomCamera
    frame : LocalFrame, optional
        The local ENU frame the camera is defined in.

    Returns
    -------
    dict
        See the module docstring for the layout.

    Raises
    ------
    TypeError
        ``camera`` is neither a `FrameCamera` nor a `PushbroomCamera`.
    """
    if isinstance(camera, FrameCamera):
        return {
            "format": CAMERA_FORMAT,
            "kind": "frame",
            "frame": _frame_dict(frame),
            "io": {**{f: _num(getattr(camera.io, f)) for f in _FRAME_IO_FIELDS},
                   _DIRECTION_FIELD: str(camera.io.distortion_direction)},
            "position_m": [float(x) for x in camera.position_m],
            "opk_rad": [float(x) for x in camera.opk_rad],
        }
    if isinstance(camera, PushbroomCamera):
        return {
            "format": CAMERA_FORMAT,
            "kind": "pushbroom",
            "frame": _frame_dict(frame),
            "io": {f: _num(getattr(camera.io, f)) for f in _PUSHBROOM_IO_FIELDS},
            "eo": {"elements": list(EO_ELEMENTS), "coeffs": [[float(x) for x in row] for row in camera.eo.coeffs]},
            "line_period_s": float(camera.line_period_s),
            "n_rows": int(camera.n_rows),
            "centre_row": float(camera.centre_row),
        }
    raise TypeError(f"`camera` must be a FrameCamera or a PushbroomCamera, got {type(camera).__name__}")


def _get(d, key, where):
    if not isinstance(d, dict):
        raise ValueError(f"`{where}` must be a JSON object, got {type(d).__name__}")
    if key not in d:
        raise ValueError(f"`{where}` lacks the field `{key}`")
    return d[key]


def _number(value, name, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"`{name}` must be a number, got {value!r}")
    if integer:
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"`{name}` must be an integer, got {value!r}")
        return int(value)
    if not math.isfinite(value):
        raise ValueError(f"`{name}` must be finite, got {value!r}")
    return float(value)


def _io_fields(d, fields, where, optional=()):
    io = _get(d, "io", where)
    extra = sorted(set(io) - set(fields) - set(optional)) if isinstance(io, dict) else []
    if extra:
        raise ValueError(f"`{where}.io` has unknown fields {extra}; expected {list(fields) + list(optional)}")
    return {f: _number(_get(io, f, f"{where}.io"), f"{where}.io.{f}", f in _INT_FIELDS) for f in fields}


def _distortion_direction(d, where):
    """The frame io's ``distortion_direction``; "ideal_to_observed" when absent (older files)."""
    value = d["io"].get(_DIRECTION_FIELD, IDEAL_TO_OBSERVED)
    if not isinstance(value, str) or value not in DISTORTION_DIRECTIONS:
        raise ValueError(
            f"`{where}.io.{_DIRECTION_FIELD}` must be one of {list(DISTORTION_DIRECTIONS)}, got {value!r}"
        )
    return value


def camera_from_dict(d: dict, where: str = "camera"):
    """The camera (and frame) of a mapping written by `camera_to_dict`.

    Parameters
    ----------
    d : dict
    where : str
        Name used in error messages (a file name, say).

    Returns
    -------
    camera : FrameCamera or PushbroomCamera
    frame : LocalFrame or None

    Raises
    ------
    ValueError
        Wrong ``format`` or ``kind``, a missing or unknown field, a value of
        the wrong type; the model's own validation errors (non-positive focal
        length, ...) pass through.
    """
    fmt = _get(d, "format", where)
    if fmt != CAMERA_FORMAT:
        raise ValueError(f"`{where}.format` must be {CAMERA_FORMAT!r}, got {fmt!r}")
    kind = _get(d, "kind", where)
    keys = {"frame": {"format", "kind", "frame", "io", "position_m", "opk_rad"},
            "pushbroom": {"format", "kind", "frame", "io", "eo", "line_period_s", "n_rows", "centre_row"}}.get(kind)
    extra = sorted(set(d) - keys) if keys is not None else []
    if extra:
        raise ValueError(f"`{where}` has unknown fields {extra}; a {kind} camera has {sorted(keys)}")
    fr = d.get("frame")
    frame = None
    if fr is not None:
        frame = frame_from_dict(fr, f"{where}.frame")
    if kind == "frame":
        fields = _io_fields(d, _FRAME_IO_FIELDS, where, optional=(_DIRECTION_FIELD,))
        io = FrameIO(**fields, distortion_direction=_distortion_direction(d, where))
        vec = {}
        for k in ("position_m", "opk_rad"):
            v = _get(d, k, where)
            if not isinstance(v, list) or len(v) != 3:
                raise ValueError(f"`{where}.{k}` must be a list of 3 numbers, got {v!r}")
            vec[k] = np.array([_number(x, f"{where}.{k}") for x in v])
        return FrameCamera(io, vec["position_m"], vec["opk_rad"]), frame
    if kind == "pushbroom":
        io = LinearArrayIO(**_io_fields(d, _PUSHBROOM_IO_FIELDS, where))
        eo = _get(d, "eo", where)
        elements = _get(eo, "elements", f"{where}.eo")
        if list(elements) != list(EO_ELEMENTS):
            raise ValueError(f"`{where}.eo.elements` must be {list(EO_ELEMENTS)}, got {elements!r}")
        rows = _get(eo, "coeffs", f"{where}.eo")
        if not isinstance(rows, list) or len(rows) != 6 or not all(isinstance(r, list) for r in rows):
            raise ValueError(f"`{where}.eo.coeffs` must be 6 lists (one per element), got {rows!r}")
        if len({len(r) for r in rows}) != 1:
            raise ValueError(f"`{where}.eo.coeffs` rows must have equal lengths, got {[len(r) for r in rows]}")
        coeffs = np.array([[_number(x, f"{where}.eo.coeffs") for x in r] for r in rows])
        centre = d.get("centre_row")
        return PushbroomCamera(
            io, PolynomialEO(coeffs),
            line_period_s=_number(_get(d, "line_period_s", where), f"{where}.line_period_s"),
            n_rows=_number(_get(d, "n_rows", where), f"{where}.n_rows", integer=True),
            centre_row=None if centre is None else _number(centre, f"{where}.centre_row"),
        ), frame
    raise ValueError(f"`{where}.kind` must be 'frame' or 'pushbroom', got {kind!r}")


def write_camera(camera, path, frame: LocalFrame | None = None) -> None:
    """Write a camera support file (JSON, `camera_to_dict`); reading it back is exact."""
    text = json.dumps(camera_to_dict(camera, frame), indent=1, allow_nan=False)
    Path(path).write_text(text + "\n", encoding="utf-8")


def read_camera(path):
    """Read a camera support file written by `write_camera`.

    Returns
    -------
    camera : FrameCamera or PushbroomCamera
    frame : LocalFrame or None

    Raises
    ------
    ValueError
        The file is not JSON or not a camera support file (see `camera_from_dict`).
    OSError
        The file cannot be read.
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8-sig"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not JSON ({exc})") from None
    return camera_from_dict(d, where=str(p.name))
