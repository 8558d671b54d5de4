"""Reading usgscsm image support data (ISD, the ALE JSON format) with errors that name the field.

An ISD is one JSON object. The values are read as usgscsm reads them (its ALE accessors):
positions in km and velocities in km/s whatever their ``unit`` key says, radii in km,
``reference_height`` in metres (its ``unit`` ignored too), quaternions ``[w, x, y, z]``
(scalar first), times in ephemeris seconds (TDB past J2000). `read_isd` returns the parsed
object; `IsdFields` fetches typed values from it, and every problem is a `CSMFormatError`
naming the file and the field (``instrument_pointing.quaternions[3]``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CSMFormatError", "IsdFields", "read_isd"]


class CSMFormatError(ValueError):
    """An ISD or model-state file that cannot be read; the message names the file and field.

    Attributes
    ----------
    path : str or None
    field : str or None
        Dotted name of the offending key (``radii.semimajor``), when there is one.
    """

    def __init__(self, message: str, path=None, field=None):
        super().__init__(message)
        self.path = None if path is None else str(path)
        self.field = field


def read_isd(path) -> tuple[dict, str]:
    """The ISD object of a JSON file, and the file's name for messages.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    (dict, str)

    Raises
    ------
    CSMFormatError
        Unreadable file, not UTF-8, not JSON (with line and column), not an object.
    """
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise CSMFormatError(f"{p}: cannot read: {exc.strerror or exc}", p) from None
    except UnicodeDecodeError as exc:
        raise CSMFormatError(f"{p}: not UTF-8 text (byte {exc.start}): not an ISD JSON file", p) from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CSMFormatError(f"{p}: line {exc.lineno}, column {exc.colno}: not JSON ({exc.msg})", p) from None
    if not isinstance(obj, dict):
        raise CSMFormatError(f"{p}: an ISD is a JSON object, got {type(obj).__name__}", p)
    return obj, str(p)


@dataclass(frozen=True)
class IsdFields:
    """Typed access to an ISD object; errors name ``path`` and the dotted field.

    Parameters
    ----------
    obj : dict
    path : str
        The file, for messages.
    """

    obj: dict
    path: str

    def error(self, field: str, why: str) -> CSMFormatError:
        return CSMFormatError(f"{self.path}: `{field}`: {why}", self.path, field)

    def has(self, field: str) -> bool:
        try:
            self._get(field)
        except KeyError:
            return False
        return True

    def _get(self, field: str):
        v = self.obj
        for part in field.split("."):
            if not isinstance(v, dict) or part not in v:
                raise KeyError(field)
            v = v[part]
        return v

    def raw(self, field: str, default=None, *, required: bool = True):
        try:
            return self._get(field)
        except KeyError:
            if required and default is None:
                raise self.error(field, "missing") from None
            return default

    def number(self, field: str, default=None, *, positive: bool = False) -> float:
        v = self.raw(field, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise self.error(field, f"must be a finite number, got {v!r}")
        if positive and not v > 0:
            raise self.error(field, f"must be > 0, got {v!r}")
        return float(v)

    def integer(self, field: str, default=None, *, minimum: int | None = None) -> int:
        v = self.number(field, default)
        if v != int(v):
            raise self.error(field, f"must be a whole number, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.error(field, f"must be >= {minimum}, got {int(v)}")
        return int(v)

    def array(self, field: str, shape: tuple, default=None) -> np.ndarray:
        """A numeric array; ``shape`` may hold -1 for any length (at least 1)."""
        v = self.raw(field, default)
        try:
            a = np.array(v, dtype=float)
        except (TypeError, ValueError):
            raise self.error(field, f"must be an array of numbers of shape {_shape_words(shape)}") from None
        if a.ndim != len(shape) or any(s != -1 and s != n for s, n in zip(shape, a.shape)) or a.size == 0:
            raise self.error(field, f"must have shape {_shape_words(shape)}, got {a.shape}")
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            raise self.error(f"{field}[{']['.join(str(i) for i in bad[0])}]", "not a finite number")
        return a


def _shape_words(shape) -> str:
    return "(" + ", ".join("n" if s == -1 else str(s) for s in shape) + ")"
