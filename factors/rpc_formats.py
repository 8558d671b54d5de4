"""Reading and writing RPC (RPC00B) camera models in vendor and GDAL formats.

Every reader returns a `factors.rpc.RPCModel` in the RPC00B conventions of
`factors.rpc`: image offsets in pixels with (0, 0) at the centre of the
top-left pixel, ground offsets in degrees (WGS84), heights in metres above
the WGS84 ellipsoid, coefficients in RPC00B term order.

Formats read by `read_rpc` (detected from the content, not the file name)
-------------------------------------------------------------------------
====================  =======================================================
``_rpc.txt``          IKONOS / GeoEye / OrbView / SkySat: ``KEY: value [unit]``
                      lines, ``LINE_NUM_COEFF_1`` .. ``_20``; optional
                      ``ERR_BIAS`` / ``ERR_RAND``. Units (pixels, degrees,
                      meters) may follow the number.
``.RPB``              DigitalGlobe ODL-like text: ``lineOffset = 812;``,
                      ``lineNumCoef = ( ... );`` inside ``BEGIN_GROUP = IMAGE``.
ISD XML               DigitalGlobe ``<isd>`` document, its ``RPB/IMAGE``
                      section (``LINEOFFSET``, ``LINENUMCOEFList`` ...).
DIMAP v2              Pleiades 1A/1B, SPOT-6/7 ``RPC_*.XML``: ``Inverse_Model``
                      is the ground-to-image RPC; ``Direct_Model`` (tags named
                      SAMP_*/LINE_* but holding the longitude/latitude
                      polynomials) becomes `RPCInverse`. The file's image
                      offsets are 1-based; 1 pixel is subtracted from
                      LINE_OFF and SAMP_OFF (for both models).
DIMAP v3              Pleiades Neo: ``GroundtoImage_Values`` (the RPC) and
                      ``ImagetoGround_Values`` (LON_*/LAT_*, the inverse);
                      0-based, used as is.
ALOS ``RPC-*.txt``    One fixed-width record: LINE_OFF(6) SAMP_OFF(5)
                      LAT_OFF(8) LONG_OFF(9) HEIGHT_OFF(5) LINE_SCALE(6)
                      SAMP_SCALE(5) LAT_SCALE(8) LONG_SCALE(9)
                      HEIGHT_SCALE(5), then 80 coefficients of 12 characters
                      (line num, line den, samp num, samp den): 1026
                      characters.
GDAL VRT              ``<VRTDataset>`` with ``<Metadata domain="RPC">`` MDI
                      items.
JSON                  A GDAL ``RPC`` metadata dictionary (string or number
                      values, coefficients as a space-separated string or a
                      list), possibly wrapped under an ``"RPC"`` key; or the
                      SatNeRF / rpcm style ``{"rpc": {"row_offset", ...,
                      "row_num": [20], ...}}`` (row = line, col = samp, lon
                      = long, alt = height).
orthority YAML        ``rpc_param.yaml`` of orthority (leftfield-geospatial):
                      a mapping of image file names to ``{im_size: [width,
                      height], rpc: {line_off: ..., line_num_coeff: [20],
                      ..., err_bias, err_rand}}`` (optional ``cam_type:
                      rpc``); GeoTIFF/GDAL RPC tag names in lower case and
                      the same 0-based pixel convention, used as is. A file
                      of several images needs ``image=`` to pick one. Read
                      with PyYAML (imported on first use), safe loader, with
                      duplicated keys refused.
mapping               The same dictionaries passed directly (``source`` is
                      then ``"<mapping>"``), the parsed orthority YAML
                      mapping included.
``rasterio.rpc.RPC``  Or any object with its attribute names.
====================  =======================================================

Writers: `write_rpc_txt`, `write_rpb`, `to_gdal_metadata`, `to_rasterio`.
Floats are written as ``repr(float(x))``, the shortest string that reads back
to the same double, so ``read_rpc(written) == model`` bit for bit. None of
these formats carries the approximate inverse (`RPCModel.inverse`): the
writers drop it (``read_rpc`` of their output gives
``dataclasses.replace(model, inverse=None)``).

ERR_BIAS / ERR_RAND
-------------------
RPC00B error estimates in metres. A negative value (vendors write -1) means
"unknown" and is read as None. Writers omit the field for None and refuse a
negative value (it would read back as None). DIMAP ``ERR_BIAS_*`` tags are
fitting residuals of the vendor, not RPC00B errors, and are not read.

Errors
------
Malformed input raises `RPCFormatError` (a ValueError) naming the file and
the offending field: missing or duplicated keys and coefficients, a wrong
number of coefficients, non-numbers, zero scales, NaN or infinite values,
empty files, unknown formats, unreadable XML, JSON or YAML, RPC00A term
order.
A malformed file never yields a model. Only a path that cannot be opened
raises `OSError` instead.
"""

from __future__ import annotations

import json
import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from typing import Any

import numpy as np

from .rpc import RPCInverse, RPCModel

__all__ = [
    "RPCFormatError",
    "read_rpc",
    "write_rpc_txt",
    "write_rpb",
    "to_gdal_metadata",
    "to_rasterio",
]


class RPCFormatError(ValueError):
    """An RPC file or mapping is malformed, unsupported or not representable.

    Attributes
    ----------
    source : str
        The file path, ``"<mapping>"`` or ``"<rasterio RPC>"`` for in-memory
        input, or ``"<model>"`` when a writer refuses a model.
    field : str or None
        The offending field, spelled as in the input (``"LINE_NUM_COEFF_7"``,
        ``"lineScale"``, ``"row_num"`` ...), or None when the error is not
        about one field.
    """

    def __init__(self, message: str, source: str = "<mapping>", field: str | None = None):
        self.source = source
        self.field = field
        self.reason = message
        where = f"{source}: field {field!r}: " if field is not None else f"{source}: "
        super().__init__(where + message)

    def __reduce__(self):
        return (type(self), (self.reason, self.source, self.field))


# --------------------------------------------------------------------------
# naming of the fields in each format, in RPCModel field order

_SCALAR_FIELDS = (
    "line_off", "samp_off", "lat_off", "long_off", "height_off",
    "line_scale", "samp_scale", "lat_scale", "long_scale", "height_scale",
)
_COEFF_FIELDS = ("line_num_coeff", "line_den_coeff", "samp_num_coeff", "samp_den_coeff")
_SCALE_FIELDS = frozenset(f for f in _SCALAR_FIELDS if f.endswith("_scale"))
_ERR_FIELDS = ("err_bias", "err_rand")

# GDAL metadata domain / _rpc.txt / DIMAP names
_GDAL_NAMES = {f: f.upper() for f in _SCALAR_FIELDS + _COEFF_FIELDS + _ERR_FIELDS}
# DigitalGlobe RPB names
_RPB_NAMES = {
    "line_off": "lineOffset", "samp_off": "sampOffset", "lat_off": "latOffset",
    "long_off": "longOffset", "height_off": "heightOffset",
    "line_scale": "lineScale", "samp_scale": "sampScale", "lat_scale": "latScale",
    "long_scale": "longScale", "height_scale": "heightScale",
    "line_num_coeff": "lineNumCoef", "line_den_coeff": "lineDenCoef",
    "samp_num_coeff": "sampNumCoef", "samp_den_coeff": "sampDenCoef",
    "err_bias": "errBias", "err_rand": "errRand",
}
# DigitalGlobe ISD XML names (RPB/IMAGE)
_ISD_NAMES = {f: n.upper() for f, n in _RPB_NAMES.items()}
# SatNeRF / rpcm JSON names
_SATNERF_NAMES = {
    "line_off": "row_offset", "samp_off": "col_offset", "lat_off": "lat_offset",
    "long_off": "lon_offset", "height_off": "alt_offset",
    "line_scale": "row_scale", "samp_scale": "col_scale", "lat_scale": "lat_scale",
    "long_scale": "lon_scale", "height_scale": "alt_scale",
    "line_num_coeff": "row_num", "line_den_coeff": "row_den",
    "samp_num_coeff": "col_num", "samp_den_coeff": "col_den",
}
# keys GDAL may add to its RPC metadata domain that carry no model information
_GDAL_IGNORED = frozenset({"MIN_LONG", "MIN_LAT", "MAX_LONG", "MAX_LAT"})

# ALOS fixed-width record
_ALOS_WIDTHS = (
    ("line_off", 6), ("samp_off", 5), ("lat_off", 8), ("long_off", 9), ("height_off", 5),
    ("line_scale", 6), ("samp_scale", 5), ("lat_scale", 8), ("long_scale", 9),
    ("height_scale", 5),
)
_ALOS_COEFF_WIDTH = 12
_ALOS_LENGTH = sum(w for _, w in _ALOS_WIDTHS) + 80 * _ALOS_COEFF_WIDTH  # 1026

# units allowed after a number in _rpc.txt files, by field kind
_UNITS = {
    "pixel": frozenset({"pixel", "pixels", "px"}),
    "degree": frozenset({"degree", "degrees", "deg"}),
    "meter": frozenset({"meter", "meters", "metre", "metres", "m"}),
}

_NUMBER_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z", re.ASCII)
_NONFINITE_RE = re.compile(r"[+-]?(?:nan|inf|infinity)\Z", re.IGNORECASE)


def _unit_kind(field: str) -> str:
    if field.startswith(("line", "samp")):
        return "pixel"
    if field.startswith(("lat", "long")):
        return "degree"
    return "meter"  # height_*, err_*


# --------------------------------------------------------------------------
# number parsing


class _Ctx:
    """Parsing context: the source label, and error/number helpers."""

    def __init__(self, source: str, image: str | None = None):
        self.source = source
        self.image = image  # the entry asked of a multi-image orthority YAML file
        self.image_used = False  # set by the reader that honoured ``image``

    def error(self, message: str, field: str | None = None) -> RPCFormatError:
        return RPCFormatError(message, source=self.source, field=field)

    def number(self, value: Any, field: str) -> float:
        """A finite float from a string or a number; RPCFormatError otherwise."""
        if isinstance(value, (bool, np.bool_)):
            raise self.error(f"expected a number, got the boolean {value!r}", field)
        if isinstance(value, (int, float, np.integer, np.floating)):
            try:
                v = float(value)
            except OverflowError:
                raise self.error(f"number {value!r} overflows a double", field) from None
        elif isinstance(value, (str, bytes)):
            text = value.decode("latin-1") if isinstance(value, bytes) else value
            text = text.strip()
            if not text:
                raise self.error("empty value, expected a number", field)
            if _NONFINITE_RE.match(text):
                raise self.error(f"value {text!r} is not finite (NaN or infinity)", field)
            if not _NUMBER_RE.match(text):
                raise self.error(f"value {_short(text)!r} is not a number", field)
            v = float(text)
        elif value is None:
            raise self.error("missing value (null), expected a number", field)
        else:
            raise self.error(f"expected a number, got {type(value).__name__}", field)
        if not math.isfinite(v):
            raise self.error(f"value {_short(str(value))!r} is not finite (NaN, infinity or overflow)", field)
        return v

    def coefficients(self, value: Any, field: str) -> np.ndarray:
        """20 finite floats from a whitespace-separated string or a sequence."""
        if isinstance(value, (str, bytes)):
            text = value.decode("latin-1") if isinstance(value, bytes) else value
            items: list[Any] = text.split()
        elif isinstance(value, np.ndarray):
            if value.ndim != 1:
                raise self.error(f"expected 20 coefficients, got an array of shape {value.shape}", field)
            items = list(value)
        elif isinstance(value, (list, tuple)):
            items = list(value)
        elif value is None:
            raise self.error("missing value (null), expected 20 coefficients", field)
        else:
            raise self.error(f"expected 20 coefficients, got {type(value).__name__}", field)
        if len(items) != 20:
            raise self.error(f"expected 20 coefficients, got {len(items)}", field)
        return np.array([self.number(x, f"{field}[{i + 1}]") for i, x in enumerate(items)], dtype=float)

    def error_estimate(self, value: Any, field: str) -> float | None:
        """ERR_BIAS / ERR_RAND: negative means unknown (None)."""
        v = self.number(value, field)
        return None if v < 0 else v


def _short(text: str, n: int = 40) -> str:
    return text if len(text) <= n else text[:n] + "..."


# the smallest and largest meaningful magnitudes of the normalisation scales: half an image of at least
# one pixel, a ground box of at least a centimetre (1e-7 deg), at most the globe; heights at least 1 mm
_SCALE_LIMITS = {"samp_scale": (0.5, None, "pixels"), "line_scale": (0.5, None, "pixels"),
                 "lat_scale": (1e-7, 90.0, "degrees"), "long_scale": (1e-7, 180.0, "degrees"),
                 "height_scale": (1e-3, None, "metres")}


def _check_scales(ctx: _Ctx, values: dict, names: Mapping[str, str], fields) -> None:
    """Zero or degenerate normalisation scales are refused, naming the field. A negative scale is
    kept: real files have them (SkySat's and GDAL's test files carry a negative LAT_SCALE), and the
    normalisation (x - OFF) / SCALE is then a reflection the coefficients were fitted with."""
    for f in fields:
        v = values[f]
        lo, hi, unit = _SCALE_LIMITS[f]
        if v == 0.0:
            raise ctx.error("scale is zero", names.get(f, f))
        if abs(v) < lo or (hi is not None and abs(v) > hi):
            raise ctx.error(f"scale {v:g} {unit}: its magnitude is outside {lo:g}..{hi if hi is not None else 'inf'} "
                            f"{unit}", names.get(f, f))


def _build(ctx: _Ctx, values: dict, names: Mapping[str, str], inverse: RPCInverse | None = None) -> RPCModel:
    """RPCModel from parsed values, with file-named errors.

    ``values`` maps RPCModel field names to floats/arrays (err_* may be None
    or absent); ``names`` maps field names to the names used by the format.
    """
    _check_scales(ctx, values, names, _SCALE_FIELDS)
    try:
        return RPCModel(
            **{f: values[f] for f in _SCALAR_FIELDS + _COEFF_FIELDS},
            err_bias=values.get("err_bias"),
            err_rand=values.get("err_rand"),
            inverse=inverse,
        )
    except (ValueError, TypeError) as exc:  # defensive: inputs were validated above
        raise ctx.error(f"invalid RPC model: {exc}") from exc


def _build_inverse(ctx: _Ctx, values: dict, names: Mapping[str, str]) -> RPCInverse:
    _check_scales(ctx, values, names, ("samp_scale", "line_scale", "long_scale", "lat_scale", "height_scale"))
    try:
        return RPCInverse(**values)
    except (ValueError, TypeError) as exc:  # defensive
        raise ctx.error(f"invalid inverse (image-to-ground) model: {exc}") from exc


# --------------------------------------------------------------------------
# public reader


def read_rpc(source, *, image: str | os.PathLike | None = None) -> RPCModel:
    """Read an RPC00B camera model from a file, a mapping or a rasterio RPC.

    Parameters
    ----------
    source : str, os.PathLike, Mapping or rasterio.rpc.RPC
        A path to any file format listed in the module docstring (detected
        from the content); a GDAL ``RPC`` metadata mapping (``LINE_OFF``,
        ``LINE_NUM_COEFF`` as a space-separated string or a list of 20 ...),
        possibly wrapped under an ``"RPC"`` key, a SatNeRF-style mapping
        (``{"rpc": {"row_offset": ...}}`` or the inner dictionary) or an
        orthority one (``{"img.tif": {"im_size": ..., "rpc": {...}}}``); or
        a ``rasterio.rpc.RPC`` (any object with its attribute names). An
        `RPCModel` is returned unchanged.
    image : str or os.PathLike, optional
        The image whose model to read from an orthority RPC YAML file (or
        mapping) that holds several: its key, or a path whose base name is
        the key. Not needed for a file of one image; refused (ValueError)
        for the other formats, which hold one model.

    Returns
    -------
    RPCModel
        Offsets and scales in pixels (0-based, (0, 0) = centre of the
        top-left pixel), degrees and metres above the WGS84 ellipsoid;
        ``err_bias``/``err_rand`` in metres or None; ``inverse`` set from a
        DIMAP direct model, None otherwise.

    Raises
    ------
    RPCFormatError
        For any malformed, ambiguous or unsupported content (see the module
        docstring), an orthority file of several images without ``image``,
        or an ``image`` it does not hold. Its ``source`` and ``field``
        attributes locate the fault.
    OSError
        If the path cannot be opened or read.
    ValueError
        If ``image`` is given for a source that is not an orthority RPC file
        or mapping.
    ImportError
        If an orthority YAML file is read without PyYAML installed.
    """
    if image is not None:
        if not isinstance(image, (str, os.PathLike)):
            raise TypeError(f"`image` must be a str or a path, got {type(image).__name__}")
        image = os.fspath(image)
        if isinstance(image, bytes):
            image = os.fsdecode(image)
    if isinstance(source, RPCModel):
        model, ctx = source, _Ctx("<model>", image)
    elif isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if isinstance(path, bytes):
            path = os.fsdecode(path)
        with open(path, "rb") as fh:
            data = fh.read()
        ctx = _Ctx(path, image)
        model = _read_bytes(data, ctx)
    elif isinstance(source, Mapping):
        ctx = _Ctx("<mapping>", image)
        model = _read_mapping(source, ctx)
    elif all(hasattr(source, f) for f in _SCALAR_FIELDS + _COEFF_FIELDS):
        ctx = _Ctx("<rasterio RPC>", image)
        model = _read_object(source, ctx)
    else:
        raise TypeError(
            "`source` must be a path, a mapping or a rasterio.rpc.RPC, "
            f"got {type(source).__name__}"
        )
    if image is not None and not ctx.image_used:
        raise ValueError(
            f"`image` ({image!r}) selects an entry of an orthority RPC file, but {ctx.source} "
            "holds a single model in another format"
        )
    return model


def _decode(data: bytes) -> str:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    return text.replace("\r\n", "\n").replace("\r", "\n")


_TXT_LINE_RE = re.compile(r"[ \t]*([A-Za-z_][A-Za-z0-9_]*)[ \t]*:")
_RPB_LINE_RE = re.compile(r"[ \t]*([A-Za-z_][A-Za-z0-9_]*)[ \t]*=")
_ALOS_START_RE = re.compile(r"[ \t]*[0-9+\-.]")


def _read_bytes(data: bytes, ctx: _Ctx) -> RPCModel:
    text = _decode(data)
    stripped = text.strip()
    if not stripped:
        raise ctx.error("empty file")
    first = stripped[0]
    if first == "<":
        return _read_xml(stripped, ctx)
    if first in "{[":
        return _read_json(stripped, ctx)
    if _looks_like_yaml(stripped):
        return _read_yaml(text, ctx)
    first_line = stripped.split("\n", 1)[0]
    if _RPB_LINE_RE.match(first_line):
        return _read_rpb(text, ctx)
    if _TXT_LINE_RE.match(first_line):
        return _read_txt(text, ctx)
    lines = [ln for ln in stripped.split("\n") if ln.strip()]
    if len(lines) == 1 and _ALOS_START_RE.match(lines[0]):
        return _read_alos(lines[0], ctx)
    raise ctx.error(
        "unknown format: not an _rpc.txt, RPB, ALOS, DIMAP, ISD, VRT, JSON or orthority YAML RPC file"
    )


# --------------------------------------------------------------------------
# _rpc.txt


def _txt_keys() -> dict[str, tuple[str, int | None]]:
    keys: dict[str, tuple[str, int | None]] = {}
    for f in _SCALAR_FIELDS + _ERR_FIELDS:
        keys[_GDAL_NAMES[f]] = (f, None)
    for f in _COEFF_FIELDS:
        for i in range(1, 21):
            keys[f"{_GDAL_NAMES[f]}_{i}"] = (f, i)
    return keys


_TXT_KEYS = _txt_keys()
_TXT_ENTRY_RE = re.compile(r"[ \t]*([A-Za-z_][A-Za-z0-9_]*)[ \t]*:[ \t]*(\S+)(?:[ \t]+(\S+))?[ \t]*\Z")
_TXT_COEFF_RE = re.compile(r"((?:LINE|SAMP)_(?:NUM|DEN)_COEFF)_(\d+)\Z")


def _read_txt(text: str, ctx: _Ctx) -> RPCModel:
    raw: dict[str, tuple[str, str | None, int]] = {}
    for lineno, line in enumerate(text.split("\n"), 1):
        if not line.strip():
            continue
        m = _TXT_ENTRY_RE.match(line)
        if m is None:
            km = _TXT_LINE_RE.match(line)
            raise ctx.error(
                f"line {lineno}: expected 'KEY: value [unit]', got {_short(line.strip())!r}",
                km.group(1) if km else None,
            )
        key, value, unit = m.groups()
        if key not in _TXT_KEYS:
            cm = _TXT_COEFF_RE.match(key)
            if cm:
                raise ctx.error(
                    f"line {lineno}: coefficient index {int(cm.group(2))} is outside 1..20 "
                    "(wrong coefficient count)", key)
            raise ctx.error(f"line {lineno}: unknown key", key)
        if key in raw:
            raise ctx.error(f"line {lineno}: duplicated key (first on line {raw[key][2]})", key)
        raw[key] = (value, unit, lineno)

    values: dict[str, Any] = {}
    coeffs = {f: [None] * 20 for f in _COEFF_FIELDS}
    for key, (field, idx) in _TXT_KEYS.items():
        if key not in raw:
            if field in _ERR_FIELDS:
                continue
            raise ctx.error("missing", key)
        value, unit, lineno = raw[key]
        if unit is not None and unit.lower() not in _UNITS[_unit_kind(field)]:
            raise ctx.error(f"line {lineno}: unexpected text or unit {unit!r} after the value", key)
        if idx is None:
            if field in _ERR_FIELDS:
                values[field] = ctx.error_estimate(value, key)
            else:
                values[field] = ctx.number(value, key)
        else:
            coeffs[field][idx - 1] = ctx.number(value, key)
    for f in _COEFF_FIELDS:
        values[f] = np.array(coeffs[f], dtype=float)
    return _build(ctx, values, _GDAL_NAMES)


# --------------------------------------------------------------------------
# DigitalGlobe RPB (ODL-like)

_RPB_TOKEN_RE = re.compile(
    r"""(?P<ws>[ \t\n]+)|(?P<str>"[^"\n]*")|(?P<punct>[=;(),])|(?P<word>[^\s=;(),"]+)"""
)


def _rpb_tokens(text: str, ctx: _Ctx):
    pos, line = 0, 1
    out = []
    while pos < len(text):
        m = _RPB_TOKEN_RE.match(text, pos)
        if m is None:
            raise ctx.error(f"line {line}: unexpected character {text[pos]!r}")
        kind = m.lastgroup
        tok = m.group()
        if kind != "ws":
            out.append((kind, tok, line))
        line += tok.count("\n")
        pos = m.end()
    return out


def _read_rpb(text: str, ctx: _Ctx) -> RPCModel:
    toks = _rpb_tokens(text, ctx)
    n = len(toks)
    i = 0
    groups: list[str] = []
    entries: dict[str, tuple[Any, int]] = {}
    ended = False

    def expect(kind, value=None):
        nonlocal i
        if i >= n:
            raise ctx.error("unexpected end of file (truncated?)")
        k, t, ln = toks[i]
        if k != kind or (value is not None and t != value):
            raise ctx.error(f"line {ln}: expected {value or kind!r}, got {t!r}")
        i += 1
        return t, ln

    while i < n:
        kind, tok, ln = toks[i]
        if kind != "word":
            raise ctx.error(f"line {ln}: expected a keyword, got {tok!r}")
        i += 1
        if tok == "END":
            if i < n and toks[i][1] == ";":
                i += 1
            if i < n:
                raise ctx.error(f"line {toks[i][2]}: text after END")
            ended = True
            break
        expect("punct", "=")
        if tok in ("BEGIN_GROUP", "END_GROUP"):
            name, _ = expect("word")
            if i < n and toks[i][1] == ";":
                i += 1
            if tok == "BEGIN_GROUP":
                groups.append(name)
            else:
                if not groups or groups[-1] != name:
                    raise ctx.error(f"line {ln}: END_GROUP = {name} does not close an open group")
                groups.pop()
            continue
        key = ".".join(groups + [tok])
        if i >= n:
            raise ctx.error("unexpected end of file (truncated?)", tok)
        k, t, vln = toks[i]
        if t == "(":
            i += 1
            items = []
            while True:
                if i >= n:
                    raise ctx.error("unexpected end of file inside a list (truncated?)", tok)
                k, t, vln = toks[i]
                if k != "word":
                    raise ctx.error(f"line {vln}: expected a number in the list, got {t!r}", tok)
                items.append(t)
                i += 1
                if i >= n:
                    raise ctx.error("unexpected end of file inside a list (truncated?)", tok)
                k, t, vln = toks[i]
                i += 1
                if t == ")":
                    break
                if t != ",":
                    raise ctx.error(f"line {vln}: expected ',' or ')' in the list, got {t!r}", tok)
            value: Any = items
        elif k in ("word", "str"):
            value = t
            i += 1
        else:
            raise ctx.error(f"line {vln}: expected a value, got {t!r}", tok)
        expect("punct", ";")
        if key in entries:
            raise ctx.error(f"line {ln}: duplicated key (first on line {entries[key][1]})", tok)
        entries[key] = (value, ln)
    if groups:
        raise ctx.error(f"group {groups[-1]} is not closed (truncated?)")
    if not ended:
        raise ctx.error("missing the final END; (truncated?)")

    spec = entries.get("SpecId")
    if spec is not None and str(spec[0]).strip('"') != "RPC00B":
        raise ctx.error(f"unsupported specification {spec[0]} (only RPC00B term order is read)", "SpecId")
    known = {f"IMAGE.{n}" for n in _RPB_NAMES.values()}
    for key, (_, ln) in entries.items():
        if key.startswith("IMAGE.") and key not in known:
            raise ctx.error(f"line {ln}: unknown key in group IMAGE", key.split(".")[-1])
    values: dict[str, Any] = {}
    for f, name in _RPB_NAMES.items():
        key = f"IMAGE.{name}"
        if key not in entries:
            if f in _ERR_FIELDS:
                continue
            raise ctx.error("missing (in group IMAGE)", name)
        value, _ = entries[key]
        if f in _COEFF_FIELDS:
            if not isinstance(value, list):
                raise ctx.error("expected a parenthesised list of 20 coefficients", name)
            values[f] = ctx.coefficients(value, name)
        else:
            if isinstance(value, list):
                raise ctx.error("expected one number, got a list", name)
            values[f] = ctx.error_estimate(value, name) if f in _ERR_FIELDS else ctx.number(value, name)
    return _build(ctx, values, _RPB_NAMES)


# --------------------------------------------------------------------------
# ALOS fixed width


def _read_alos(line: str, ctx: _Ctx) -> RPCModel:
    line = line.strip()
    if len(line) != _ALOS_LENGTH:
        raise ctx.error(
            f"ALOS fixed-width RPC record must have {_ALOS_LENGTH} characters, got {len(line)}"
        )
    values: dict[str, Any] = {}
    pos = 0
    for f, w in _ALOS_WIDTHS:
        values[f] = ctx.number(line[pos:pos + w], _GDAL_NAMES[f])
        pos += w
    for f in _COEFF_FIELDS:
        c = []
        for j in range(20):
            c.append(ctx.number(line[pos:pos + _ALOS_COEFF_WIDTH], f"{_GDAL_NAMES[f]}_{j + 1}"))
            pos += _ALOS_COEFF_WIDTH
        values[f] = np.array(c)
    return _build(ctx, values, _GDAL_NAMES)


# --------------------------------------------------------------------------
# XML: DIMAP v2/v3, DigitalGlobe ISD, GDAL VRT


def _local(tag) -> str:
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _read_xml(text: str, ctx: _Ctx) -> RPCModel:
    if re.search(r"<!ENTITY", text):
        raise ctx.error("XML entity declarations are not accepted")
    try:
        root = ET.fromstring(text)
    except (ET.ParseError, ValueError, UnicodeError) as exc:
        raise ctx.error(f"unreadable XML: {exc}") from None
    tag = _local(root.tag)
    if tag == "Dimap_Document":
        return _read_dimap(root, ctx)
    if tag == "isd":
        return _read_isd(root, ctx)
    if tag == "VRTDataset":
        return _read_vrt(root, ctx)
    raise ctx.error(
        f"unknown format: XML root element <{tag}> is not Dimap_Document, isd or VRTDataset"
    )


def _unique(ctx: _Ctx, root, name: str, required: bool = True):
    found = [e for e in root.iter() if _local(e.tag) == name]
    if len(found) > 1:
        raise ctx.error(f"element <{name}> appears {len(found)} times", name)
    if not found:
        if required:
            raise ctx.error(f"element <{name}> is missing", name)
        return None
    return found[0]


def _children_once(ctx: _Ctx, parent) -> dict[str, Any]:
    """Direct children by local name; duplicates raise."""
    out: dict[str, Any] = {}
    for e in parent:
        name = _local(e.tag)
        if not name:
            continue
        if name in out:
            raise ctx.error(f"duplicated element in <{_local(parent.tag)}>", name)
        out[name] = e
    return out


_DIMAP_COEFF_RE = re.compile(r"(SAMP|LINE|LON|LAT)_(NUM|DEN)_COEFF_(\d+)\Z")


def _dimap_polys(ctx: _Ctx, elem, prefixes: tuple[str, str]) -> dict[str, np.ndarray]:
    """The four 20-coefficient polynomials (prefix in prefixes x NUM/DEN) of a model element."""
    got: dict[str, list] = {f"{p}_{k}": [None] * 20 for p in prefixes for k in ("NUM", "DEN")}
    for name, e in _children_once(ctx, elem).items():
        m = _DIMAP_COEFF_RE.match(name)
        if m is None:
            continue  # ERR_BIAS_* and other non-polynomial tags
        block = f"{m.group(1)}_{m.group(2)}"
        idx = int(m.group(3))
        if block not in got:
            raise ctx.error(f"unexpected coefficient in <{_local(elem.tag)}>", name)
        if not 1 <= idx <= 20:
            raise ctx.error("coefficient index outside 1..20 (wrong coefficient count)", name)
        got[block][idx - 1] = ctx.number(e.text or "", name)
    out = {}
    for block, vals in got.items():
        for j, v in enumerate(vals):
            if v is None:
                raise ctx.error(f"missing in <{_local(elem.tag)}>", f"{block}_COEFF_{j + 1}")
        out[block] = np.array(vals, dtype=float)
    return out


def _read_dimap(root, ctx: _Ctx) -> RPCModel:
    inv_v2 = _unique(ctx, root, "Inverse_Model", required=False)
    dir_v2 = _unique(ctx, root, "Direct_Model", required=False)
    g2i_v3 = _unique(ctx, root, "GroundtoImage_Values", required=False)
    i2g_v3 = _unique(ctx, root, "ImagetoGround_Values", required=False)
    if (inv_v2 is not None or dir_v2 is not None) and (g2i_v3 is not None or i2g_v3 is not None):
        raise ctx.error("DIMAP file mixes v2 (Inverse_Model) and v3 (GroundtoImage_Values) layouts")
    if inv_v2 is not None:
        version, forward, backward, one_based = 2, inv_v2, dir_v2, True
    elif g2i_v3 is not None:
        version, forward, backward, one_based = 3, g2i_v3, i2g_v3, False
    else:
        raise ctx.error(
            "DIMAP file without a ground-to-image RPC (no Inverse_Model nor GroundtoImage_Values)",
            "Inverse_Model",
        )
    # the declared version, if any, must agree with the layout (it decides
    # the pixel convention)
    fmt = _unique(ctx, root, "METADATA_FORMAT", required=False)
    declared = fmt.get("version") if fmt is not None else None
    if declared is None:
        declared = root.get("version")
    if declared is not None:
        major = declared.strip().split(".")[0]
        if major not in ("2", "3") or int(major) != version:
            raise ctx.error(
                f"DIMAP version {declared!r} does not match the v{version} RPC layout",
                "METADATA_FORMAT",
            )
    resource = _unique(ctx, root, "RESOURCE_ID", required=False)
    if resource is not None and (resource.text or "").strip() not in ("RPC00B", ""):
        raise ctx.error(
            f"unsupported RPC specification {(resource.text or '').strip()!r} (only RPC00B)",
            "RESOURCE_ID",
        )

    validity = _unique(ctx, root, "RFM_Validity")
    kids = _children_once(ctx, validity)
    values: dict[str, Any] = {}
    for f in _SCALAR_FIELDS:
        name = _GDAL_NAMES[f]
        if name not in kids:
            raise ctx.error("missing in <RFM_Validity>", name)
        values[f] = ctx.number(kids[name].text or "", name)
    shift = 1.0 if one_based else 0.0
    values["line_off"] -= shift
    values["samp_off"] -= shift

    polys = _dimap_polys(ctx, forward, ("SAMP", "LINE"))
    values["line_num_coeff"] = polys["LINE_NUM"]
    values["line_den_coeff"] = polys["LINE_DEN"]
    values["samp_num_coeff"] = polys["SAMP_NUM"]
    values["samp_den_coeff"] = polys["SAMP_DEN"]

    inverse = None
    if backward is not None:
        if version == 2:
            # v2 Direct_Model: SAMP_* are the longitude, LINE_* the latitude polynomials
            p = _dimap_polys(ctx, backward, ("SAMP", "LINE"))
            lon_num, lon_den, lat_num, lat_den = p["SAMP_NUM"], p["SAMP_DEN"], p["LINE_NUM"], p["LINE_DEN"]
        else:
            p = _dimap_polys(ctx, backward, ("LON", "LAT"))
            lon_num, lon_den, lat_num, lat_den = p["LON_NUM"], p["LON_DEN"], p["LAT_NUM"], p["LAT_DEN"]
        inverse = _build_inverse(
            ctx,
            dict(
                samp_off=values["samp_off"], samp_scale=values["samp_scale"],
                line_off=values["line_off"], line_scale=values["line_scale"],
                long_off=values["long_off"], long_scale=values["long_scale"],
                lat_off=values["lat_off"], lat_scale=values["lat_scale"],
                height_off=values["height_off"], height_scale=values["height_scale"],
                lon_num_coeff=lon_num, lon_den_coeff=lon_den,
                lat_num_coeff=lat_num, lat_den_coeff=lat_den,
            ),
            _GDAL_NAMES,
        )
    return _build(ctx, values, _GDAL_NAMES, inverse=inverse)


def _read_isd(root, ctx: _Ctx) -> RPCModel:
    rpbs = [e for e in root if _local(e.tag) == "RPB"]
    if not rpbs:
        raise ctx.error("DigitalGlobe ISD file without an <RPB> section", "RPB")
    if len(rpbs) > 1:
        raise ctx.error(f"<RPB> appears {len(rpbs)} times", "RPB")
    rpb = _children_once(ctx, rpbs[0])
    if "SPECID" in rpb and (rpb["SPECID"].text or "").strip() != "RPC00B":
        raise ctx.error(
            f"unsupported specification {(rpb['SPECID'].text or '').strip()!r} (only RPC00B)", "SPECID"
        )
    if "IMAGE" not in rpb:
        raise ctx.error("missing <IMAGE> in <RPB>", "IMAGE")
    image = _children_once(ctx, rpb["IMAGE"])
    values: dict[str, Any] = {}
    for f, name in _ISD_NAMES.items():
        if f in _COEFF_FIELDS:
            lst = image.get(name + "List")
            if lst is None:
                raise ctx.error("missing in <RPB><IMAGE>", name + "List")
            items = [e for e in lst if _local(e.tag)]
            if any(_local(e.tag) != name for e in items) or not items:
                raise ctx.error(f"<{name}List> must hold <{name}> elements", name + "List")
            text = " ".join((e.text or "") for e in items)
            values[f] = ctx.coefficients(text, name)
        else:
            if name not in image:
                if f in _ERR_FIELDS:
                    continue
                raise ctx.error("missing in <RPB><IMAGE>", name)
            txt = image[name].text or ""
            values[f] = ctx.error_estimate(txt, name) if f in _ERR_FIELDS else ctx.number(txt, name)
    return _build(ctx, values, _ISD_NAMES)


def _read_vrt(root, ctx: _Ctx) -> RPCModel:
    domains = [e for e in root if _local(e.tag) == "Metadata" and e.get("domain") == "RPC"]
    if not domains:
        raise ctx.error('VRT without a <Metadata domain="RPC">', "Metadata")
    if len(domains) > 1:
        raise ctx.error(f'<Metadata domain="RPC"> appears {len(domains)} times', "Metadata")
    md: dict[str, str] = {}
    for e in domains[0]:
        if _local(e.tag) != "MDI":
            raise ctx.error(f"unexpected element <{_local(e.tag)}> in the RPC metadata", _local(e.tag))
        key = e.get("key")
        if key is None:
            raise ctx.error("<MDI> without a key attribute", "MDI")
        if key in md:
            raise ctx.error("duplicated key", key)
        md[key] = e.text or ""
    return _read_gdal_dict(md, ctx)


# --------------------------------------------------------------------------
# JSON and mappings


class _DuplicateKey(Exception):
    def __init__(self, key):
        self.key = key


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _read_json(text: str, ctx: _Ctx) -> RPCModel:
    try:
        obj = json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise ctx.error("duplicated JSON key", str(exc.key)) from None
    except (ValueError, RecursionError) as exc:
        raise ctx.error(f"unreadable JSON: {exc}") from None
    if not isinstance(obj, Mapping):
        raise ctx.error(f"JSON top level must be an object, got {type(obj).__name__}")
    return _read_mapping(obj, ctx)


def _read_mapping(obj: Mapping, ctx: _Ctx) -> RPCModel:
    has_gdal = "LINE_OFF" in obj
    has_sat = "row_offset" in obj
    wrapped = [k for k in ("RPC", "rpc") if k in obj]
    if has_gdal + has_sat + len(wrapped) > 1:
        raise ctx.error("ambiguous mapping: more than one of LINE_OFF, row_offset, 'RPC', 'rpc'")
    if has_gdal:
        return _read_gdal_dict(obj, ctx)
    if has_sat:
        return _read_satnerf(obj, ctx)
    if wrapped:
        key = wrapped[0]
        inner = obj[key]
        if not isinstance(inner, Mapping):
            raise ctx.error(f"expected an object, got {type(inner).__name__}", key)
        if "LINE_OFF" in inner and "row_offset" not in inner:
            return _read_gdal_dict(inner, ctx)
        if "row_offset" in inner and "LINE_OFF" not in inner:
            return _read_satnerf(inner, ctx)
        raise ctx.error(
            "the wrapped object is neither a GDAL RPC dictionary (LINE_OFF ...) "
            "nor a SatNeRF one (row_offset ...)", key,
        )
    if obj and all(isinstance(v, Mapping) and "rpc" in v for v in obj.values()):
        return _read_orthority(obj, ctx)
    raise ctx.error("no RPC found: expected GDAL RPC keys (LINE_OFF ...), 'RPC', or 'rpc'")


def _read_gdal_dict(md: Mapping, ctx: _Ctx) -> RPCModel:
    allowed = set(_GDAL_NAMES.values()) | _GDAL_IGNORED
    for key in md:
        if key not in allowed:
            raise ctx.error("unknown key in the GDAL RPC metadata", str(key))
    values: dict[str, Any] = {}
    for f, name in _GDAL_NAMES.items():
        if name not in md:
            if f in _ERR_FIELDS:
                continue
            raise ctx.error("missing", name)
        v = md[name]
        if f in _COEFF_FIELDS:
            values[f] = ctx.coefficients(v, name)
        elif f in _ERR_FIELDS:
            values[f] = ctx.error_estimate(_first_token(v, _unit_kind(f), ctx, name), name)
        else:
            # GDAL tolerates a trailing unit (copied from _rpc.txt files)
            values[f] = ctx.number(_first_token(v, _unit_kind(f), ctx, name), name)
    # the informative ground box (not used by the model) must still be a place
    for name, limit in (("MIN_LAT", 90.0), ("MAX_LAT", 90.0), ("MIN_LONG", 360.0), ("MAX_LONG", 360.0)):
        if name in md:
            v = ctx.number(_first_token(md[name], "degree", ctx, name), name)
            if abs(v) > limit:
                raise ctx.error(f"{v:g} degrees is beyond +-{limit:g}", name)
    return _build(ctx, values, _GDAL_NAMES)


def _first_token(v, kind: str | None = None, ctx: _Ctx | None = None, name: str | None = None):
    """A string value of the GDAL RPC domain without its unit, if any."""
    if not isinstance(v, str):
        return v
    parts = v.split()
    if len(parts) == 2 and kind is not None and parts[1].lower() in _UNITS[kind]:
        return parts[0]
    if len(parts) > 1 and ctx is not None:
        raise ctx.error(f"value {_short(v)!r} is not one number", name)
    return v


def _read_satnerf(d: Mapping, ctx: _Ctx) -> RPCModel:
    allowed = set(_SATNERF_NAMES.values())
    for key in d:
        if key not in allowed:
            raise ctx.error("unknown key in the SatNeRF RPC object", str(key))
    values: dict[str, Any] = {}
    for f, name in _SATNERF_NAMES.items():
        if name not in d:
            raise ctx.error("missing", name)
        if f in _COEFF_FIELDS:
            values[f] = ctx.coefficients(d[name], name)
        else:
            values[f] = ctx.number(d[name], name)
    return _build(ctx, values, _SATNERF_NAMES)


# --------------------------------------------------------------------------
# orthority YAML (rpc_param.yaml)

# the GeoTIFF RPC tag names in lower case, which are the RPCModel field names
_ORTHORITY_NAMES = {f: f for f in _SCALAR_FIELDS + _COEFF_FIELDS + _ERR_FIELDS}
_ORTHORITY_ENTRY_KEYS = ("im_size", "rpc", "cam_type")
_YAML_DIRECTIVE_RE = re.compile(r"(?:%YAML|---)(?:[ \t]|\Z)")
# a block-mapping key with nothing after its colon (a nested block follows),
# or with a flow mapping after it: plain, single- or double-quoted
_YAML_KEY_RE = re.compile(
    r"""(?P<key>'[^'\n]*'|"[^"\n]*"|[^\s#'"\[\]{},:&*!|>%@`-][^\n#]*?|-[^\s#][^\n#]*?)"""
    r"""[ \t]*:[ \t]*(?:\{.*|\#.*)?\Z"""
)


def _looks_like_yaml(stripped: str) -> bool:
    """Whether text (not XML nor JSON) is an orthority YAML RPC file.

    Its first line that is not a comment is a YAML directive (``%YAML``,
    ``---``) or an image key opening a nested mapping (``img.tif:`` alone,
    or followed by ``{``). No line of the other text formats has this form:
    ``_rpc.txt`` lines carry a value after the colon (a bare ``LINE_OFF:``
    stays an ``_rpc.txt`` line with a missing value), ``.RPB`` lines use
    ``=``, and ALOS is one line of digits.
    """
    for line in stripped.split("\n"):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if _YAML_DIRECTIVE_RE.match(s):
            return True
        m = _YAML_KEY_RE.match(s)
        if m is None:
            return False
        key = m.group("key").strip()
        return ": " not in key and key not in _TXT_KEYS and _TXT_COEFF_RE.match(key) is None
    return False


class _YamlDuplicateKey(Exception):
    def __init__(self, key, line: int):
        self.key = key
        self.line = line


_YAML_LOADER = None


def _yaml_loader():
    """PyYAML's SafeLoader refusing duplicated mapping keys (PyYAML imported on first use)."""
    global _YAML_LOADER
    if _YAML_LOADER is None:
        try:
            import yaml  # lazy: only orthority files need it
        except ImportError as exc:  # pragma: no cover - pyyaml is a dependency
            raise ImportError("reading an orthority RPC YAML file needs PyYAML (`pip install pyyaml`)") from exc

        class _UniqueKeyLoader(yaml.SafeLoader):
            def construct_mapping(self, node, deep=False):
                if isinstance(node, yaml.MappingNode):
                    seen = set()
                    for key_node, _ in node.value:
                        if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
                            continue  # merges may override; unhashable keys fail in SafeLoader itself
                        key = self.construct_object(key_node, deep=True)
                        try:
                            if key in seen:
                                raise _YamlDuplicateKey(key, key_node.start_mark.line + 1)
                            seen.add(key)
                        except TypeError:  # unhashable: SafeLoader raises its own error
                            continue
                return super().construct_mapping(node, deep=deep)

        _YAML_LOADER = (yaml, _UniqueKeyLoader)
    return _YAML_LOADER


def _read_yaml(text: str, ctx: _Ctx) -> RPCModel:
    yaml, loader = _yaml_loader()
    try:
        obj = yaml.load(text, Loader=loader)  # yaml.safe_load, duplicated keys refused
    except _YamlDuplicateKey as exc:
        raise ctx.error(f"line {exc.line}: duplicated YAML key", str(exc.key)) from None
    except yaml.YAMLError as exc:
        raise ctx.error(f"unreadable YAML: {' '.join(str(exc).split())}") from None
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        # e.g. an impossible date 2001-02-30 reaching the timestamp constructor
        raise ctx.error(f"unreadable YAML: {type(exc).__name__}: {exc}") from None
    if obj is None:
        raise ctx.error("empty YAML document")
    if not isinstance(obj, Mapping):
        raise ctx.error(
            f"YAML top level must be a mapping of image file names to RPC parameters, got {type(obj).__name__}"
        )
    return _read_orthority(obj, ctx)


def _read_orthority(obj: Mapping, ctx: _Ctx) -> RPCModel:
    """The RPC of one image of an orthority mapping ``{image: {im_size, rpc}}``."""
    if not obj:
        raise ctx.error("no image in the orthority RPC mapping")
    keys = list(obj)
    if ctx.image is None:
        if len(keys) > 1:
            shown = ", ".join(repr(str(k)) for k in keys[:5]) + (", ..." if len(keys) > 5 else "")
            raise ctx.error(f"the orthority RPC file holds {len(keys)} images ({shown}): pass `image` to choose one")
        key = keys[0]
    else:
        ctx.image_used = True
        matches = [k for k in keys if str(k) == ctx.image]
        if not matches:
            base = os.path.basename(ctx.image)
            matches = [k for k in keys if str(k) == base]
        if not matches:
            raise ctx.error(f"image not found; the file holds {[str(k) for k in keys][:10]}", ctx.image)
        key = matches[0]
    name = str(key)
    entry = obj[key]
    if not isinstance(entry, Mapping):
        raise ctx.error(f"expected a mapping with 'im_size' and 'rpc', got {type(entry).__name__}", name)
    for k in entry:
        if k not in _ORTHORITY_ENTRY_KEYS:
            raise ctx.error(f"unknown key in the entry of image {name!r}", str(k))
    if "cam_type" in entry and entry["cam_type"] != "rpc":
        raise ctx.error(f"image {name!r}: camera type {entry['cam_type']!r} is not 'rpc'", "cam_type")
    if "im_size" not in entry:
        raise ctx.error(f"missing in the entry of image {name!r}", "im_size")
    size = entry["im_size"]
    if not isinstance(size, (list, tuple)) or len(size) != 2:
        raise ctx.error(f"image {name!r}: expected [width, height] in pixels, got {_short(repr(size))}", "im_size")
    for i, v in enumerate(size):
        if not ctx.number(v, f"im_size[{i + 1}]") > 0:
            raise ctx.error(f"image {name!r}: image size must be positive, got {v!r}", f"im_size[{i + 1}]")
    if "rpc" not in entry:
        raise ctx.error(f"missing in the entry of image {name!r}", "rpc")
    rpc = entry["rpc"]
    if not isinstance(rpc, Mapping):
        raise ctx.error(f"image {name!r}: expected a mapping of RPC parameters, got {type(rpc).__name__}", "rpc")
    for k in rpc:
        if k not in _ORTHORITY_NAMES:
            raise ctx.error(f"unknown key in the 'rpc' of image {name!r}", str(k))
    values: dict[str, Any] = {}
    for f in _SCALAR_FIELDS + _COEFF_FIELDS + _ERR_FIELDS:
        if f not in rpc:
            if f in _ERR_FIELDS:
                continue
            raise ctx.error(f"missing in the 'rpc' of image {name!r}", f)
        v = rpc[f]
        if f in _COEFF_FIELDS:
            if not isinstance(v, (list, tuple)):
                raise ctx.error(f"expected a sequence of 20 coefficients, got {type(v).__name__}", f)
            values[f] = ctx.coefficients(v, f)
        elif f in _ERR_FIELDS:
            values[f] = ctx.error_estimate(v, f)
        else:
            values[f] = ctx.number(v, f)
    return _build(ctx, values, _ORTHORITY_NAMES)


def _read_object(obj, ctx: _Ctx) -> RPCModel:
    values: dict[str, Any] = {}
    for f in _SCALAR_FIELDS:
        values[f] = ctx.number(getattr(obj, f), f)
    for f in _COEFF_FIELDS:
        c = getattr(obj, f)
        if isinstance(c, (str, bytes, np.ndarray, list, tuple)):
            values[f] = ctx.coefficients(c, f)
        else:
            try:
                values[f] = ctx.coefficients(list(c), f)
            except TypeError:
                raise ctx.error("expected a sequence of 20 coefficients", f) from None
    for f in _ERR_FIELDS:
        v = getattr(obj, f, None)
        values[f] = None if v is None else ctx.error_estimate(v, f)
    return _build(ctx, values, {f: f for f in _SCALAR_FIELDS + _COEFF_FIELDS})


# --------------------------------------------------------------------------
# writers


def _fmt(x) -> str:
    return repr(float(x))


def _check_writable(model: RPCModel) -> None:
    if not isinstance(model, RPCModel):
        raise TypeError(f"`model` must be an RPCModel, got {type(model).__name__}")
    for f in _ERR_FIELDS:
        v = getattr(model, f)
        if v is not None and v < 0:
            raise RPCFormatError(
                f"negative value {v!r} cannot be written: negative ERR_BIAS/ERR_RAND "
                "mean 'unknown' and would read back as None",
                source="<model>", field=f,
            )


def to_gdal_metadata(model: RPCModel) -> dict[str, str]:
    """The GDAL ``RPC`` metadata domain of a model.

    Parameters
    ----------
    model : RPCModel

    Returns
    -------
    dict of str to str
        ``LINE_OFF``, ``SAMP_OFF`` (pixels, 0-based), ``LAT_OFF``,
        ``LONG_OFF`` (degrees), ``HEIGHT_OFF`` (metres), the five scales, the
        four ``*_COEFF`` as 20 space-separated numbers, and ``ERR_BIAS`` /
        ``ERR_RAND`` (metres) when known. Numbers are ``repr(float)``, so
        `read_rpc` of the dictionary gives the model back bit for bit.

    Raises
    ------
    RPCFormatError
        If ``err_bias`` or ``err_rand`` is negative (it would read as
        unknown).

    Notes
    -----
    The approximate inverse (``model.inverse``) is not part of the GDAL RPC
    metadata and is dropped.
    """
    _check_writable(model)
    md: dict[str, str] = {}
    for f in _SCALAR_FIELDS:
        md[_GDAL_NAMES[f]] = _fmt(getattr(model, f))
    for f in _COEFF_FIELDS:
        md[_GDAL_NAMES[f]] = " ".join(_fmt(c) for c in getattr(model, f))
    for f in _ERR_FIELDS:
        v = getattr(model, f)
        if v is not None:
            md[_GDAL_NAMES[f]] = _fmt(v)
    return md


def to_rasterio(model: RPCModel):
    """The model as a ``rasterio.rpc.RPC`` (rasterio is imported here).

    Parameters
    ----------
    model : RPCModel

    Returns
    -------
    rasterio.rpc.RPC
        Python floats and lists of 20 floats, in the units of `RPCModel`;
        ``err_bias``/``err_rand`` None when unknown.

    Raises
    ------
    RPCFormatError
        If ``err_bias`` or ``err_rand`` is negative.
    ImportError
        If rasterio is not installed.

    Notes
    -----
    The approximate inverse (``model.inverse``) has no rasterio counterpart
    and is dropped. Beware that ``rasterio.rpc.RPC.to_gdal`` omits an error
    estimate equal to 0.0.
    """
    _check_writable(model)
    from rasterio.rpc import RPC  # lazy: rasterio is optional

    kw = {f: float(getattr(model, f)) for f in _SCALAR_FIELDS}
    kw.update({f: [float(c) for c in getattr(model, f)] for f in _COEFF_FIELDS})
    for f in _ERR_FIELDS:
        v = getattr(model, f)
        kw[f] = None if v is None else float(v)
    return RPC(**kw)


def write_rpc_txt(model: RPCModel, path) -> None:
    """Write an ``_rpc.txt`` file (IKONOS / GDAL ``KEY: value`` style).

    Parameters
    ----------
    model : RPCModel
    path : str or os.PathLike
        Destination; GDAL finds it beside ``img.tif`` when named
        ``img_rpc.txt``.

    Notes
    -----
    Lines ``LINE_OFF: 812.0`` ... ``SAMP_DEN_COEFF_20: ...`` without units
    (pixels, degrees, metres; image offsets 0-based), then ``ERR_BIAS`` and
    ``ERR_RAND`` (metres) when known. Numbers are ``repr(float)``: reading
    the file gives the model back bit for bit. The approximate inverse
    (``model.inverse``) is not carried by this format and is dropped.

    Raises
    ------
    RPCFormatError
        If ``err_bias`` or ``err_rand`` is negative.
    """
    _check_writable(model)
    lines = [f"{_GDAL_NAMES[f]}: {_fmt(getattr(model, f))}" for f in _SCALAR_FIELDS]
    for f in _COEFF_FIELDS:
        for i, c in enumerate(getattr(model, f), 1):
            lines.append(f"{_GDAL_NAMES[f]}_{i}: {_fmt(c)}")
    for f in _ERR_FIELDS:
        v = getattr(model, f)
        if v is not None:
            lines.append(f"{_GDAL_NAMES[f]}: {_fmt(v)}")
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write("\n".join(lines) + "\n")


def write_rpb(model: RPCModel, path) -> None:
    """Write a DigitalGlobe ``.RPB`` file.

    Parameters
    ----------
    model : RPCModel
    path : str or os.PathLike
        Destination; GDAL finds it beside ``img.tif`` when named ``img.RPB``.

    Notes
    -----
    ``SpecId = "RPC00B";`` then the ``IMAGE`` group: ``errBias``/``errRand``
    (metres, only when known), ``lineOffset`` ... ``heightScale`` (pixels,
    0-based; degrees; metres) and the four coefficient lists. Numbers are
    ``repr(float)`` (full precision, not the 7 digits of vendor files), so
    reading the file gives the model back bit for bit. The approximate
    inverse (``model.inverse``) is not carried by this format and is dropped.

    Raises
    ------
    RPCFormatError
        If ``err_bias`` or ``err_rand`` is negative.
    """
    _check_writable(model)
    out = ['SpecId = "RPC00B";', "BEGIN_GROUP = IMAGE"]
    for f in _ERR_FIELDS:
        v = getattr(model, f)
        if v is not None:
            out.append(f"\t{_RPB_NAMES[f]} = {_fmt(v)};")
    for f in _SCALAR_FIELDS:
        out.append(f"\t{_RPB_NAMES[f]} = {_fmt(getattr(model, f))};")
    for f in _COEFF_FIELDS:
        items = ",\n".join(f"\t\t\t{_fmt(c)}" for c in getattr(model, f))
        out.append(f"\t{_RPB_NAMES[f]} = (\n{items});")
    out += ["END_GROUP = IMAGE", "END;"]
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write("\n".join(out) + "\n")
