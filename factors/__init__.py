"""Sensor models (pure numpy, hot loops compiled with numba) and the GTSAM factors built on them.

Conventions
-----------
=============  ===============================================================
ground         (lon, lat, h): degrees (WGS84), metres above the WGS84 ellipsoid;
               another body's ellipsoid where a frame says so (`Ellipsoid`:
               usgscsm cameras of Mars, the Moon, Vesta, `factors.csm`)
image          (col, row) pixels; col = sample (right), row = line (down);
               (0, 0) is the centre of the top-left pixel (RPC00B); image mm
               (frame, pushbroom): x right / along track, y up / across
local frame    east-north-up metres about an origin (`LocalFrame`)
angles         radians inside the math; degrees only at the boundary, named
               ``*_deg``
=============  ===============================================================
"""

from . import compensation, dg_isd, ephemeris, frame, geodesy, orbit, pushbroom, rotations, rpc, rpc_formats
from .compensation import (
    COMPENSATION_FORMS,
    COMPENSATION_NAMES,
    DEFAULT_BIAS_SIGMA_M,
    compensated_project,
    compensated_project_jacobian,
    compensation_basis,
    compensation_indices,
    default_compensation_sigmas_px,
    fold_compensation,
    full_compensation_vector,
    ground_sample_distance_m,
)
from .frame import EO_PARAMS as FRAME_EO_PARAMS
from .frame import IO_PARAMS as FRAME_IO_PARAMS
from .frame import CheiralityError, DLTDecomposition, FrameCamera, FrameIO, UndistortionError, project_camera
from .dg_isd import ISDFormatError, read_dg_isd
from .ephemeris import CORRECTION_NAMES as EPHEMERIS_CORRECTION_NAMES
from .ephemeris import DEFAULT_SIGMAS as EPHEMERIS_DEFAULT_SIGMAS
from .ephemeris import N_CORRECTIONS as N_EPHEMERIS_CORRECTIONS
from .ephemeris import (
    EPHEMERIS_STATUS,
    EphemerisError,
    EphemerisLocalization,
    EphemerisModel,
    EphemerisProjection,
    PriorSigma,
    SupportData,
    quaternion_matrix,
    read_ephemeris_json,
    refraction_displacement_m,
    write_ephemeris_json,
)
from .ephemeris import default_sigma_vector as ephemeris_default_sigmas
from .geodesy import (
    WGS84,
    Ellipsoid,
    SPEED_OF_LIGHT_M_S,
    WGS84_A_M,
    WGS84_B_M,
    WGS84_E2,
    WGS84_F,
    WGS84_GM_M3_S2,
    WGS84_INV_F,
    WGS84_OMEGA_E_RAD_S,
    LocalFrame,
    frame_from_dict,
    ecef2geodetic,
    enu_rotation,
    geodetic2ecef,
    metres_per_degree,
)
from . import geoid
from .geoid import (
    GEOID_SOURCES,
    VERTICAL_DATUMS,
    ellipsoidal_to_orthometric,
    from_ellipsoidal,
    geoid_undulation_m,
    orthometric_to_ellipsoidal,
    to_ellipsoidal,
)
from .orbit import (
    ORBIT_PARAMS,
    ORBIT_STATUS,
    OrbitalPushbroom,
    OrbitError,
    OrbitProjection,
    solve_kepler,
)
from .orbit_io import read_orbit_json, write_orbit_json
from .pushbroom import EO_ELEMENTS as PUSHBROOM_EO_ELEMENTS
from .pushbroom import IO_PARAMS as PUSHBROOM_IO_PARAMS
from .pushbroom import (
    PUSHBROOM_STATUS,
    LinearArrayIO,
    PolynomialEO,
    PushbroomCamera,
    PushbroomError,
    PushbroomLocalization,
    PushbroomProjection,
)
from .rotations import matrix_to_opk, opk_matrix, opk_matrix_derivatives
from .support_files import CAMERA_FORMAT, camera_from_dict, camera_to_dict, read_camera, write_camera
from .rpc import (
    COEFFICIENT_BLOCKS,
    LOCALIZE_STATUS,
    TERM_DEGREES,
    TERM_NAMES,
    DenominatorError,
    LocalizationError,
    LocalizeResult,
    RPCInverse,
    RPCModel,
    free_coefficient_mask,
    n_terms,
    rpc_terms,
    rpc_terms_gradient,
)
from .rpc_formats import (
    RPCFormatError,
    read_rpc,
    to_gdal_metadata,
    to_rasterio,
    write_rpb,
    write_rpc_txt,
)
from .sensors import (
    SENSOR_KINDS,
    EphemerisSensor,
    FrameSensor,
    OrbitSensor,
    PushbroomSensor,
    RPCSensor,
    Sensor,
    SensorBase,
    SensorProjection,
    make_sensor,
    read_sensor,
    register_sensor,
)

# GTSAM factors are loaded on first use, so that the sensor models import
# without gtsam (about 0.3 s).
_LAZY = {
    "guarded_factor": "custom",
    "check_block": "custom",
    "check_observation": "custom",
    "noise_model": "ground_factors",
    "rpc_factor": "ground_factors",
    "rpc_factor_error": "ground_factors",
    "compensated_rpc_factor": "ground_factors",
    "gcp_prior_factor": "ground_factors",
    "cov_local_to_frame": "ground_factors",
    "frame_factor": "camera_factors",
    "pushbroom_factor": "camera_factors",
    "pose_from_opk": "camera_factors",
    "opk_from_pose": "camera_factors",
    "pose_prior_factor": "camera_factors",
    "vector_prior_factor": "camera_factors",
    "DEFAULT_FRAME_EO_SIGMAS": "camera_factors",
    "default_pushbroom_eo_sigmas": "camera_factors",
    "orbit_factor": "orbit_factor",
    "orbit_control_factor": "orbit_factor",
    "orbit_prior_factor": "orbit_factor",
    "corrected_model": "orbit_factor",
    "resect_orbit": "orbit_factor",
    "ephemeris_factor": "ephemeris_factor",
    "ephemeris_factor_error": "ephemeris_factor",
    "correction_prior_factor": "ephemeris_factor",
    "correction_indices": "ephemeris_factor",
    "adjust_corrections": "ephemeris_factor",
    "CorrectionAdjustment": "ephemeris_factor",
    "OrbitResectionResult": "orbit_factor",
}
_RENAMED = {"ORBIT_DEFAULT_SIGMAS": ("orbit", "DEFAULT_SIGMAS"),  # pure numpy since the sensor interface
            "orbit_default_sigmas": ("orbit", "default_sigmas"),
            "orbit_free_indices": ("orbit", "free_indices")}
_ORBIT = ["ORBIT_PARAMS", "ORBIT_STATUS", "OrbitalPushbroom", "OrbitError", "OrbitProjection", "solve_kepler",
          "read_orbit_json", "write_orbit_json"]
_SENSORS = ["Sensor", "SensorProjection", "SensorBase", "RPCSensor", "FrameSensor", "PushbroomSensor",
            "EphemerisSensor", "OrbitSensor", "SENSOR_KINDS", "register_sensor", "make_sensor", "read_sensor"]
_EPHEMERIS = ["ISDFormatError", "read_dg_isd", "EPHEMERIS_CORRECTION_NAMES", "EPHEMERIS_DEFAULT_SIGMAS",
              "N_EPHEMERIS_CORRECTIONS", "EPHEMERIS_STATUS", "EphemerisError", "EphemerisLocalization",
              "EphemerisModel", "EphemerisProjection", "PriorSigma", "SupportData", "quaternion_matrix",
              "read_ephemeris_json", "refraction_displacement_m", "write_ephemeris_json", "ephemeris_default_sigmas"]

_FRAME = ["FRAME_EO_PARAMS", "FRAME_IO_PARAMS", "CheiralityError", "DLTDecomposition", "FrameCamera", "FrameIO",
          "UndistortionError", "project_camera"]
_PUSHBROOM = ["PUSHBROOM_EO_ELEMENTS", "PUSHBROOM_IO_PARAMS", "PUSHBROOM_STATUS", "LinearArrayIO", "PolynomialEO",
              "PushbroomCamera", "PushbroomError", "PushbroomLocalization", "PushbroomProjection"]

__all__ = [*compensation.__all__, *geodesy.__all__, *rotations.__all__, *_FRAME, *_PUSHBROOM, *rpc.__all__, *rpc_formats.__all__, *_ORBIT, *_EPHEMERIS, *_SENSORS, "CAMERA_FORMAT", "camera_from_dict",
           "camera_to_dict", "read_camera", "write_camera", *_LAZY,
           *_RENAMED]
__all__ += geoid.__all__  # EGM96 undulations and vertical datums (factors.geoid)

from . import csm  # noqa: E402  usgscsm cameras (factors.csm)
from .csm import CSMFormatError, CSMFrame, CSMLineScanner, read_csm  # noqa: E402

__all__ += ["CSMFormatError", "CSMFrame", "CSMLineScanner", "read_csm"]


def __getattr__(name):
    import importlib

    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    if name in _RENAMED:
        mod, attr = _RENAMED[name]
        return getattr(importlib.import_module(f".{mod}", __name__), attr)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
