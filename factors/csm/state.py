"""usgscsm model states: what usgscsm's ``getModelState`` writes and ``constructModelFromState``
(hence ASP's ``.json`` cameras) loads.

Layout, as usgscsm writes it: the model name on the first line, then the state as JSON
indented by two spaces with keys sorted, no final newline (line scanner 49 keys, frame 41;
``SOURCES.md`` of the test data lists them). `read_state` turns a state into the package's
model (`CSMLineScanner`, `CSMFrame`) and keeps the state it read; `model_state` writes one:

- from a model read from a state, every field as read, the parameters (and, when given, their
  covariance) replaced; numbers left unchanged keep their text, so a state read and written
  is the same bytes, and a changed double is written at full precision (Python's shortest
  round-trip form), so it reads back bit for bit;
- from a model read from an ISD, the fields usgscsm's ``constructStateFromIsd`` and
  ``updateState`` would fill, from the model (the resampled position and quaternion grids,
  the scale constants, the reference point at the image centre); the Sun's position, which
  only the illumination direction uses, at the position grid times.

The covariance: usgscsm's ``m_covariance`` (line scanner, 16 x 16, its parameters' units) and
``m_currentParameterCovariance`` (frame, 7 x 7). Given one, `model_state` writes it; otherwise
the state's own, or usgscsm's defaults for a new state (line scanner: ``updateState``'s gsd^2,
gsd^2 / 2 for rates and velocities, gsd^2 / 4 for accelerations; frame: identity).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .distortion import Distortion
from .frame import FRAME, CSMFrame
from .isd import CSMFormatError
from .linescan import LINE_SCANNER, CSMLineScanner

__all__ = ["DISTORTION_TYPES", "read_state", "parse_state", "model_state", "write_state"]

DISTORTION_TYPES = {"radial": 0, "transverse": 1, "lrolrocnac": 4, "radtan": 7}
"""usgscsm's ``DistortionType`` values (its enum RADIAL, TRANSVERSE, KAGUYALISM, DAWNFC,
LROLROCNAC, CAHVOR, LUNARORBITER, RADTAN, KPLOSHADOWCAM) of the models this package reads."""
_TYPE_NAMES = {v: k for k, v in DISTORTION_TYPES.items()}


class _Num(float):
    """A JSON number that remembers its text (so an unchanged number is written as read)."""

    text: str

    def __new__(cls, text):
        obj = super().__new__(cls, text)
        obj.text = text
        return obj


def _dump(v, pad: str = "") -> str:
    """nlohmann::json's ``dump(2)`` of a parsed value."""
    inner = pad + "  "
    if isinstance(v, dict):
        if not v:
            return "{}"
        return "{\n" + ",\n".join(f"{inner}{json.dumps(k, ensure_ascii=False)}: {_dump(x, inner)}"
                                  for k, x in v.items()) + "\n" + pad + "}"
    if isinstance(v, (list, tuple)):
        if not len(v):
            return "[]"
        return "[\n" + ",\n".join(inner + _dump(x, inner) for x in v) + "\n" + pad + "]"
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, _Num):
        return v.text
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            raise ValueError(f"a usgscsm state cannot hold {float(v)}")
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    raise TypeError(f"cannot write {type(v).__name__} into a usgscsm state")


# ------------------------------------------------------------------ reading
def parse_state(text: str, where: str = "state"):
    """The model of a usgscsm state string (`read_state`)."""
    name, sep, body = text.partition("\n")
    name = name.strip()
    if not sep or name not in (LINE_SCANNER, FRAME):
        raise CSMFormatError(f"{where}: a usgscsm model state starts with the model name "
                             f"({LINE_SCANNER} or {FRAME}) on its first line, got {name[:60]!r}", where)
    try:
        d = json.loads(body, parse_float=_Num)
    except json.JSONDecodeError as exc:
        raise CSMFormatError(f"{where}: the state after line 1 is not JSON ({exc})", where) from None
    if not isinstance(d, dict):
        raise CSMFormatError(f"{where}: the state is a JSON object, got {type(d).__name__}", where)
    for key, v in d.items():
        vals = v if isinstance(v, list) else [v]
        bad = [i for i, x in enumerate(vals) if isinstance(x, float) and not np.isfinite(x)]
        if bad:
            at = f"[{bad[0]}]" if isinstance(v, list) else ""
            raise CSMFormatError(f"{where}: `{key}{at}`: not a finite number ({vals[bad[0]]})", where, key)
    try:
        return _line_scanner(d) if name == LINE_SCANNER else _frame(d)
    except KeyError as exc:
        raise CSMFormatError(f"{where}: `{exc.args[0]}`: missing from the {name} state", where,
                             str(exc.args[0])) from None
    except (TypeError, ValueError) as exc:
        raise CSMFormatError(f"{where}: {exc}", where) from None


def read_state(path):
    """Read a usgscsm model state file (what usgscsm's ``getModelState`` writes, ASP's cameras).

    Returns
    -------
    CSMLineScanner or CSMFrame
        With ``state`` the state read (`model_state` writes it back).

    Raises
    ------
    CSMFormatError
        Naming the file and the field.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CSMFormatError(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})", str(p)) from None
    return parse_state(text, str(p))


def _arr(d, key, shape=(-1,)):
    return np.asarray([float(x) for x in d[key]], float).reshape(shape)


def _distortion(d, focal):
    t = int(d["m_distortionType"])
    if t not in _TYPE_NAMES:
        raise ValueError(f"`m_distortionType` {t} is a usgscsm distortion this package does not implement "
                         f"(supported: {DISTORTION_TYPES})")
    kind = _TYPE_NAMES[t]
    c = [float(x) for x in d["m_opticalDistCoeffs"]]
    n = {"radial": 3, "lrolrocnac": 1, "radtan": 5, "transverse": 20}[kind]
    return Distortion(kind, tuple(c + [0.0] * (n - len(c)))[:n], float(focal))


def _common(d):
    focal = float(d["m_focalLength"])
    return dict(
        n_lines=int(d["m_nLines"]), n_samples=int(d["m_nSamples"]), focal_mm=focal,
        focal2pixel_lines=_arr(d, "m_iTransL", (3,)), focal2pixel_samples=_arr(d, "m_iTransS", (3,)),
        starting_detector=np.array([float(d["m_startingDetectorLine"]), float(d["m_startingDetectorSample"])]),
        summing=np.array([float(d["m_detectorLineSumming"]), float(d["m_detectorSampleSumming"])]),
        distortion=_distortion(d, focal), semi_major_m=float(d["m_majorAxis"]), semi_minor_m=float(d["m_minorAxis"]),
        height_range_m=(float(d["m_minElevation"]), float(d["m_maxElevation"])),
        image_identifier=str(d.get("m_imageIdentifier", "")), sensor_name=str(d.get("m_sensorName", "")),
        state=d)


def _line_scanner(d):
    tc = float(d["m_centerEphemerisTime"])
    rate = np.column_stack([_arr(d, "m_intTimeLines"), _arr(d, "m_intTimeStartTimes"), _arr(d, "m_intTimes")])
    m = CSMLineScanner(
        **_common(d), line_scan_rate=rate, center_time=tc,
        detector_center=np.array([float(d["m_detectorLineOrigin"]), float(d["m_detectorSampleOrigin"])]),
        t0_ephem=float(d["m_t0Ephem"]), dt_ephem=float(d["m_dtEphem"]), positions_m=_arr(d, "m_positions", (-1, 3)),
        velocities_mps=_arr(d, "m_velocities", (-1, 3)), t0_quat=float(d["m_t0Quat"]), dt_quat=float(d["m_dtQuat"]),
        quaternions_xyzw=_arr(d, "m_quaternions", (-1, 4)), params=_arr(d, "m_currentParameterValue", (16,)),
        gsd_m=float(d["m_gsd"]), flying_height_m=float(d["m_flyingHeight"]), half_swath_m=float(d["m_halfSwath"]),
        half_time_s=float(d["m_halfTime"]), platform_name=str(d.get("m_platformIdentifier", "")),
        starting_time=float(d.get("m_startingEphemerisTime", np.nan)),
        sun_positions_m=_arr(d, "m_sunPosition", (-1, 3)), sun_velocities_mps=_arr(d, "m_sunVelocity", (-1, 3)))
    if m.gsd_m == 1.0 and m.flying_height_m == 1000.0:  # usgscsm computes them on loading such a state
        m = dataclasses.replace(m, params=np.zeros(16))._with_scales().with_params(m.params)
    return dataclasses.replace(m, _guess=dataclasses.replace(m, params=np.zeros(16))._fit_guess())


def _frame(d):
    return CSMFrame(
        **_common(d), center_time=float(d["m_ephemerisTime"]), detector_center=_arr(d, "m_ccdCenter", (2,)),
        params=_arr(d, "m_currentParameterValue", (7,)), velocity_mps=_arr(d, "m_spacecraftVelocity", (3,)),
        jitter_line=_arr(d, "m_lineJitter"), jitter_sample=_arr(d, "m_sampleJitter"), line_times=_arr(d, "m_lineTimes"),
        platform_name=str(d.get("m_platformName", "")), sun_position_m=_arr(d, "m_sunPosition", (3,)),
        focal_epsilon_mm=float(d.get("m_focalLengthEpsilon", 0.0)))


# ------------------------------------------------------------------ writing
def _floats(a) -> list:
    return [float(x) for x in np.asarray(a, float).ravel()]


def _new_line_scanner_state(m: CSMLineScanner) -> dict:
    ref = np.array(dataclasses.replace(m, params=np.zeros(16)).image_to_ground_ecef(m.n_lines / 2.0,
                                                                                   m.n_samples / 2.0, 0.0), float)
    g2 = m.gsd_m**2
    cov = np.diag([g2] * 3 + [g2 / 2] * 3 + [g2] * 3 + [g2 / 2] * 3 + [g2 / 4] * 3 + [g2])
    c = m.distortion.coefficients
    return {
        "m_centerEphemerisTime": m.center_time, "m_covariance": _floats(cov),
        "m_currentParameterValue": _floats(m.params), "m_detectorLineOrigin": float(m.detector_center[0]),
        "m_detectorLineSumming": float(m.summing[0]), "m_detectorSampleOrigin": float(m.detector_center[1]),
        "m_detectorSampleSumming": float(m.summing[1]), "m_distortionType": DISTORTION_TYPES[m.distortion.kind],
        "m_dtEphem": m.dt_ephem, "m_dtQuat": m.dt_quat, "m_flyingHeight": m.flying_height_m,
        "m_focalLength": m.focal_mm, "m_gsd": m.gsd_m, "m_halfSwath": m.half_swath_m, "m_halfTime": m.half_time_s,
        "m_iTransL": _floats(m.focal2pixel_lines), "m_iTransS": _floats(m.focal2pixel_samples), "m_ikCode": 0,
        "m_imageIdentifier": m.image_identifier, "m_intTimeLines": _floats(m.line_scan_rate[:, 0]),
        "m_intTimeStartTimes": _floats(m.line_scan_rate[:, 1]), "m_intTimes": _floats(m.line_scan_rate[:, 2]),
        "m_majorAxis": m.semi_major_m, "m_maxElevation": float(m.height_range_m[1]),
        "m_minElevation": float(m.height_range_m[0]), "m_minorAxis": m.semi_minor_m, "m_modelName": LINE_SCANNER,
        "m_nLines": int(m.n_lines), "m_nSamples": int(m.n_samples), "m_numPositions": int(m.positions_m.size),
        "m_numQuaternions": int(m.quaternions_xyzw.size), "m_opticalDistCoeffs": _floats(c),
        "m_parameterType": [2] * 16, "m_platformFlag": 1, "m_platformIdentifier": m.platform_name,
        "m_positions": _floats(m.positions_m), "m_quaternions": _floats(m.quaternions_xyzw),
        "m_referencePointXyz": _floats(ref), "m_sensorIdentifier": m.sensor_name, "m_sensorName": m.sensor_name,
        "m_startingDetectorLine": float(m.starting_detector[0]),
        "m_startingDetectorSample": float(m.starting_detector[1]),
        "m_startingEphemerisTime": (m.starting_time if np.isfinite(m.starting_time)
                                    else m.center_time + float(m.line_scan_rate[0, 1])),
        "m_sunPosition": _floats(m.sun_positions_m), "m_sunVelocity": _floats(m.sun_velocities_mps),
        "m_t0Ephem": m.t0_ephem, "m_t0Quat": m.t0_quat, "m_velocities": _floats(m.velocities_mps),
        "m_zDirection": 1.0,
    }


def _new_frame_state(m: CSMFrame) -> dict:
    L, S = m.focal2pixel_lines, m.focal2pixel_samples
    det = L[1] * S[2] - L[2] * S[1]
    tx1, tx2 = L[1] / det, -S[1] / det
    ty1, ty2 = -L[2] / det, S[2] / det
    nominal = dataclasses.replace(m, line_times=np.zeros(0))  # usgscsm's reference point is jitter-free
    ref = np.array(nominal.image_to_ground_ecef(m.n_lines / 2.0, m.n_samples / 2.0, 0.0), float)
    c = list(m.distortion.coefficients)  # transverse: the 10 x then the 10 y, as usgscsm keeps them
    return {
        "m_boresight": [0.0, 0.0, 0.0], "m_ccdCenter": _floats(m.detector_center), "m_collectionIdentifier": "",
        "m_currentParameterCovariance": _floats(np.eye(7)), "m_currentParameterValue": _floats(m.params),
        "m_detectorLineSumming": float(m.summing[0]), "m_detectorSampleSumming": float(m.summing[1]),
        "m_distortionType": DISTORTION_TYPES[m.distortion.kind], "m_ephemerisTime": m.center_time,
        "m_focalLength": m.focal_mm, "m_focalLengthEpsilon": m.focal_epsilon_mm,
        "m_iTransL": _floats(L), "m_iTransS": _floats(S), "m_ifov": 0.0, "m_imageIdentifier": m.image_identifier,
        "m_instrumentID": "", "m_lineJitter": _floats(m.jitter_line), "m_lineTimes": _floats(m.line_times),
        "m_majorAxis": m.semi_major_m, "m_maxElevation": float(m.height_range_m[1]),
        "m_minElevation": float(m.height_range_m[0]), "m_minorAxis": m.semi_minor_m, "m_modelName": FRAME,
        "m_nLines": int(m.n_lines), "m_nSamples": int(m.n_samples), "m_opticalDistCoeffs": _floats(c),
        "m_originalHalfLines": 0.0, "m_originalHalfSamples": 0.0, "m_pixelPitch": 0.0,
        "m_platformName": m.platform_name, "m_referencePointXyz": _floats(ref),
        "m_sampleJitter": _floats(m.jitter_sample), "m_sensorName": m.sensor_name, "m_spacecraftName": "",
        "m_spacecraftVelocity": _floats(m.velocity_mps), "m_startingDetectorLine": float(m.starting_detector[0]),
        "m_startingDetectorSample": float(m.starting_detector[1]), "m_sunPosition": _floats(m.sun_position_m),
        "m_targetName": "", "m_transX": [-(tx1 * L[0] + tx2 * S[0]), tx1, tx2],
        "m_transY": [-(ty1 * L[0] + ty2 * S[0]), ty1, ty2],
    }


def _replace_numbers(old, values) -> list:
    """``values`` as a list, keeping the text of those equal to the old entries (bit for bit)."""
    return [o if isinstance(o, float) and float(o) == v else v for o, v in zip(old, values)] \
        if len(old) == len(values) else list(values)


def model_state(model, covariance=None) -> str:
    """The usgscsm model state of a camera (module docstring), as a string.

    Parameters
    ----------
    model : CSMLineScanner or CSMFrame
    covariance : (16, 16) or (7, 7) array_like, optional
        The parameters' covariance in usgscsm's units (line scanner m^2; frame position m^2
        and quaternion components); default the state's own (or usgscsm's defaults).
    """
    if isinstance(model, CSMLineScanner):
        state = dict(model.state) if model.state is not None else _new_line_scanner_state(model)
        cov_key, k = "m_covariance", 16
    elif isinstance(model, CSMFrame):
        state = dict(model.state) if model.state is not None else _new_frame_state(model)
        cov_key, k = "m_currentParameterCovariance", 7
    else:
        raise TypeError(f"`model` must be a CSMLineScanner or CSMFrame, got {type(model).__name__}")
    state["m_currentParameterValue"] = _replace_numbers(state["m_currentParameterValue"], _floats(model.params))
    if covariance is not None:
        C = np.asarray(covariance, float)
        if C.shape != (k, k) or not np.isfinite(C).all():
            raise ValueError(f"`covariance` must be a finite ({k}, {k}) array, got shape {C.shape}")
        state[cov_key] = _replace_numbers(state[cov_key], _floats(0.5 * (C + C.T)))
    return model.model_name + "\n" + _dump(dict(sorted(state.items())))


def write_state(model, path, covariance=None) -> Path:
    """Write `model_state` to ``path`` (written to a temporary name, then renamed); returns the path."""
    p = Path(path)
    text = model_state(model, covariance)
    tmp = p.with_name(p.name + ".part")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(p)
    return p
