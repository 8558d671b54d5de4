"""Read a DigitalGlobe (Maxar) ISD XML file into an `EphemerisModel`.

The ISD ("Image Support Data") XML of a Basic/Stereo 1B product carries, under
``<isd>``, the sections used here:

=========  =====================================================================
IMD        NUMROWS, NUMCOLUMNS, BANDID; IMAGE/TLCTIME and TLCLISTList (rows and
           seconds after TLCTIME: the line-time table), FIRSTLINETIME and
           AVGLINERATE (lines/s; used when there is no TLC table, and to check it)
EPH        STARTTIME, NUMPOINTS, TIMEINTERVAL (s), EPHEMLISTList/EPHEMLIST:
           index (1-based; time = STARTTIME + (index - 1) TIMEINTERVAL), X, Y,
           Z (m), VX, VY, VZ (m/s) in ECEF, then 6 covariance terms (ignored)
ATT        the same timing, ATTLISTList/ATTLIST: index, q1, q2, q3, q4
           (vector, scalar; spacecraft body to ECEF), then 10 covariance terms
GEO        PRINCIPAL_DISTANCE/PD (mm); DETECTOR_MOUNTING/BAND_<BANDID>/
           DETECTOR_ARRAY: DETORIGINX, DETORIGINY, DETPITCH (mm), DETROTANGLE;
           CAMERA_ATTITUDE QCS1..QCS4 (camera to body); PERSPECTIVE_CENTER
           CX, CY, CZ; OPTICAL_DISTORTION POLYORDER
=========  =====================================================================

Supported: one detector array, DETROTANGLE = 0, a zero perspective-centre
offset and no optical distortion (POLYORDER <= 0), as in the WorldView-1
files; anything else raises `ISDFormatError` rather than being guessed (the
conventions of those fields could not be checked against vendor data). The
time origin of the model (``epoch_utc``) is the image-centre line, row
(NUMROWS - 1) / 2, so that the corrections' time Tc is the model time.

References
----------
DigitalGlobe (2014), "DigitalGlobe Core Imagery Products Guide", and the ISD
documentation (IMD, EPH, ATT, GEO file descriptions).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import numpy as np

from .ephemeris import EphemerisModel, SupportData

__all__ = ["ISDFormatError", "read_dg_isd"]

_NS = np.timedelta64(1, "ns")


class ISDFormatError(ValueError):
    """A DigitalGlobe ISD file is malformed or uses an unsupported feature.

    Attributes
    ----------
    source : str
        The file path.
    section : str or None
        The ISD section ("IMD", "EPH", "ATT", "GEO"), None for the document.
    field : str or None
        The offending element path inside the section (e.g. "IMAGE/AVGLINERATE").
    """

    def __init__(self, message: str, source: str, section: str | None = None, field: str | None = None):
        self.source = source
        self.section = section
        self.field = field
        self.reason = message
        where = "/".join(x for x in (section, field) if x)
        super().__init__(f"{source}: {where}: {message}" if where else f"{source}: {message}")

    def __reduce__(self):
        return (type(self), (self.reason, self.source, self.section, self.field))


class _Section:
    def __init__(self, elem, name, source):
        self.elem, self.name, self.source = elem, name, source

    def error(self, message, field=None):
        return ISDFormatError(message, self.source, self.name, field)

    def find(self, path):
        e = self.elem.find(path)
        if e is None:
            raise self.error("missing element", path)
        return e

    def text(self, path):
        t = (self.find(path).text or "").strip()
        if not t:
            raise self.error("empty element", path)
        return t

    def number(self, path, *, positive=False):
        t = self.text(path)
        try:
            v = float(t)
        except ValueError:
            raise self.error(f"must be a number, got {t!r}", path) from None
        if not np.isfinite(v) or (positive and v <= 0):
            raise self.error(f"must be a {'positive ' if positive else ''}finite number, got {t!r}", path)
        return v

    def integer(self, path):
        t = self.text(path)
        try:
            v = int(t)
        except ValueError:
            raise self.error(f"must be an integer, got {t!r}", path) from None
        if v < 1:
            raise self.error(f"must be >= 1, got {v}", path)
        return v

    def time(self, path):
        t = self.text(path)
        try:
            return np.datetime64(t.rstrip("Z"), "ns")
        except ValueError:
            raise self.error(f"must be an ISO 8601 UTC time, got {t!r}", path) from None

    def rows(self, path, n_values):
        elems = self.elem.findall(path)
        out = np.empty((len(elems), n_values))
        for i, e in enumerate(elems):
            parts = (e.text or "").split()
            if len(parts) != n_values:
                raise self.error(f"entry {i} must have {n_values} numbers, got {len(parts)}", path)
            try:
                out[i] = [float(p) for p in parts]
            except ValueError:
                raise self.error(f"entry {i} must be numbers, got {e.text.strip()!r}", path) from None
            if not np.all(np.isfinite(out[i])):
                raise self.error(f"entry {i} must be finite, got {e.text.strip()!r}", path)
        return out


def _seconds(a, b) -> float:
    """(a - b) in seconds for datetime64[ns] values (exact integer nanoseconds first)."""
    return float((a - b) / _NS) * 1e-9


def _samples(sec: _Section, list_path: str, n_values: int):
    start = sec.time("STARTTIME")
    n = sec.integer("NUMPOINTS")
    dt = sec.number("TIMEINTERVAL", positive=True)
    data = sec.rows(list_path, n_values)
    if data.shape[0] != n:
        raise sec.error(f"NUMPOINTS is {n} but there are {data.shape[0]} entries", list_path)
    if data.shape[0] < 2:
        raise sec.error("needs at least 2 entries", list_path)
    idx = data[:, 0]
    if np.any(idx != np.round(idx)) or np.any(np.diff(idx) <= 0):
        raise sec.error("entry indices (first number) must be increasing integers", list_path)
    return start, (idx - 1.0) * dt, data[:, 1:]


def read_dg_isd(path, **model_options) -> EphemerisModel:
    """Build an `EphemerisModel` (zero corrections) from a DigitalGlobe ISD XML file.

    Parameters
    ----------
    path : str or os.PathLike
        The ISD XML (root ``<isd>`` with IMD, EPH, ATT and GEO sections).
    **model_options
        Passed to `EphemerisModel` (``aberration``, ``light_time``,
        ``refraction``, ``eph_nodes``, ``att_nodes``).

    Returns
    -------
    EphemerisModel
        Times in seconds from the image-centre line (``support.epoch_utc``),
        ``support.source`` the path.

    Raises
    ------
    ISDFormatError
        For a malformed file or unsupported feature; its ``section`` and
        ``field`` attributes locate the fault.
    OSError
        If the file cannot be read.
    """
    source = os.fspath(path)
    with open(source, "rb") as fh:
        data = fh.read()
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise ISDFormatError(f"not well-formed XML ({exc})", source) from None
    if root.tag != "isd":
        raise ISDFormatError(f"root element must be <isd>, got <{root.tag}>", source)
    secs = {}
    for name in ("IMD", "EPH", "ATT", "GEO"):
        e = root.find(name)
        if e is None:
            raise ISDFormatError("missing section", source, name)
        secs[name] = _Section(e, name, source)
    imd, eph, att, geo = secs["IMD"], secs["EPH"], secs["ATT"], secs["GEO"]

    # --- IMD: size and line timing -------------------------------------------
    n_rows, n_cols = imd.integer("NUMROWS"), imd.integer("NUMCOLUMNS")
    band = imd.text("BANDID")
    rate = imd.number("IMAGE/AVGLINERATE", positive=True)
    first = imd.time("IMAGE/FIRSTLINETIME")
    if imd.elem.find("IMAGE/TLCLISTList/TLCLIST") is not None:
        base = imd.time("IMAGE/TLCTIME")
        tlc = imd.rows("IMAGE/TLCLISTList/TLCLIST", 2)
        if tlc.shape[0] < 2 or np.any(np.diff(tlc[:, 0]) <= 0) or np.any(np.diff(tlc[:, 1]) <= 0):
            raise imd.error("needs >= 2 entries with increasing rows and times", "IMAGE/TLCLISTList")
        tlc_row, tlc_t = tlc[:, 0], tlc[:, 1]
        t_first = float(np.interp(0.0, tlc_row, tlc_t)) if tlc_row[0] <= 0 else tlc_t[0] - tlc_row[0] / rate
        if abs(_seconds(first, base) - t_first) > 1.0 / rate:
            raise imd.error(
                f"FIRSTLINETIME is {_seconds(first, base):.9f} s after TLCTIME but the TLC table puts line 0 "
                f"at {t_first:.9f} s (more than one line apart)", "IMAGE/FIRSTLINETIME")
    else:
        base = first
        tlc_row = np.array([0.0, n_rows - 1.0])
        tlc_t = tlc_row / rate

    # time origin: the centre line, rounded to the nanosecond
    row_c = (n_rows - 1) / 2.0
    k = int(np.clip(np.searchsorted(tlc_row, row_c, side="right") - 1, 0, tlc_row.size - 2))
    t_c = tlc_t[k] + (tlc_t[k + 1] - tlc_t[k]) / (tlc_row[k + 1] - tlc_row[k]) * (row_c - tlc_row[k])
    epoch = base + np.timedelta64(int(round(t_c * 1e9)), "ns")
    shift = _seconds(epoch, base)

    # --- EPH and ATT -------------------------------------------------------------
    e_start, e_rel, e_vals = _samples(eph, "EPHEMLISTList/EPHEMLIST", 13)
    a_start, a_rel, a_vals = _samples(att, "ATTLISTList/ATTLIST", 15)
    q = a_vals[:, :4]
    bad = np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-6
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise att.error(f"entry {i} is not a unit quaternion (norm {float(np.linalg.norm(q[i])):.9g})",
                        "ATTLISTList/ATTLIST")

    # --- GEO -------------------------------------------------------------------------
    pd = geo.number("PRINCIPAL_DISTANCE/PD", positive=True)
    order_e = geo.elem.find("OPTICAL_DISTORTION/POLYORDER")
    if order_e is not None and int(float(geo.text("OPTICAL_DISTORTION/POLYORDER"))) > 0:
        raise geo.error("optical distortion polynomials (POLYORDER > 0) are not supported",
                        "OPTICAL_DISTORTION/POLYORDER")
    if geo.elem.find("PERSPECTIVE_CENTER") is not None:
        for c in ("CX", "CY", "CZ"):
            if geo.number(f"PERSPECTIVE_CENTER/{c}") != 0.0:
                raise geo.error("a non-zero perspective centre offset is not supported", f"PERSPECTIVE_CENTER/{c}")
    if geo.elem.find("CAMERA_ATTITUDE") is not None:
        cam_q = np.array([geo.number(f"CAMERA_ATTITUDE/QCS{i}") for i in range(1, 5)])
        if abs(np.linalg.norm(cam_q) - 1.0) > 1e-6:
            raise geo.error(f"QCS1..QCS4 must be a unit quaternion, norm {float(np.linalg.norm(cam_q)):.9g}",
                            "CAMERA_ATTITUDE")
    else:
        cam_q = np.array([0.0, 0.0, 0.0, 1.0])
    band_path = f"DETECTOR_MOUNTING/BAND_{band}"
    arrays = geo.elem.findall(f"{band_path}/DETECTOR_ARRAY")
    if len(arrays) != 1:
        raise geo.error(f"expected one DETECTOR_ARRAY for band {band!r}, found {len(arrays)}", band_path)
    arr = _Section(arrays[0], "GEO", source)
    arr_path = f"{band_path}/DETECTOR_ARRAY/"

    def det(name, **kw):
        try:
            return arr.number(name, **kw)
        except ISDFormatError as exc:
            raise geo.error(exc.reason, arr_path + name) from None

    if det("DETROTANGLE") != 0.0:
        raise geo.error("a rotated detector array (DETROTANGLE != 0) is not supported", arr_path + "DETROTANGLE")

    support = SupportData(
        epoch_utc=np.datetime_as_string(epoch, unit="ns") + "Z",
        n_rows=n_rows,
        n_cols=n_cols,
        tlc_row=tlc_row,
        tlc_t_s=tlc_t - shift,
        eph_t_s=_seconds(e_start, epoch) + e_rel,
        eph_p_ecef_m=e_vals[:, 0:3],
        eph_v_ecef_m_s=e_vals[:, 3:6],
        att_t_s=_seconds(a_start, epoch) + a_rel,
        att_q=q,
        principal_distance_mm=pd,
        det_origin_x_mm=det("DETORIGINX"),
        det_origin_y_mm=det("DETORIGINY"),
        det_pitch_mm=det("DETPITCH", positive=True),
        cam_q=cam_q,
        source=source,
    )
    return EphemerisModel(support, **model_options)
