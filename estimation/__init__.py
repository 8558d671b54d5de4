"""Estimation problems, solvers, covariances, reports and the command line.

Conventions are those of `factors`: lon/lat degrees (WGS84), heights in metres
above the WGS84 ellipsoid, (col, row) pixels with (0, 0) the centre of the
top-left pixel, covariances in m^2 in east/north/up axes (stated per result).
"""

from . import accuracy, degeneracy, fitting, identifiability, intersection, local_intersection, recovery
from .accuracy import LE90_FACTOR, ce90_empirical, ce90_predicted, le90_empirical, le90_predicted, rmse
from .degeneracy import (
    PriorDominated,
    RankDeficiencyError,
    UndeterminedDirection,
    describe_direction,
    prior_dominated_directions,
    undetermined_directions,
)
from .intersection import INTERSECTION_STATUS, IntersectionError, IntersectionResult, intersect
from .fitting import (
    ControlPoints,
    GroundToImage,
    RPCFitResult,
    RPCInverseFitResult,
    as_ground_to_image,
    fit_dlt_local,
    fit_inverse_rpc,
    fit_rpc,
    fit_rpc_to_gcps,
    lcurve_curvature,
    regenerate_rpc,
    min_control_points,
    tikhonov_solve,
    virtual_control_points,
)
from .identifiability import (
    PAPER_WORDS,
    VERDICTS,
    EnsembleRun,
    IdentifiabilityProblem,
    IdentifiabilityReport,
    MCMCResult,
    MultiStartResult,
    Thresholds,
    WeakDirection,
    analyse,
    check_moves,
    corner_plot,
    default_moves,
    frame_problem,
    laplace_covariance,
    multistart,
    parameter_unit,
    pushbroom_line_problem,
    pushbroom_problem,
    refine,
    resection_laplace,
    run_ensemble,
    sample_posterior,
    sensor_problem,
    weak_directions,
)
from .local_intersection import LocalIntersectionResult, intersect_local
from .recovery import (
    DLT_PARAMS,
    FRAME_SCENARIOS,
    PRIOR_RANK_REL_TOL,
    PUSHBROOM_SCENARIOS,
    FrameRecoveryResult,
    LineEOResult,
    PushbroomRecoveryResult,
    recover_frame,
    recover_pushbroom,
    resect_line_eo,
    rpc_control_points,
    rpc_frame,
)

# modules that build GTSAM graphs: loaded on first use
_LAZY = {name: "resection" for name in (
    "ResectionResult", "resect_frame", "PushbroomResectionResult", "resect_pushbroom", "pose_tangent_to_eo_jacobian")}
_LAZY.update({name: "sensor_resection" for name in ("SensorResectionResult", "resect_sensor")})
_LAZY.update({name: "dem" for name in ("DEM", "DEMSample", "DEMLocation", "LOCATE_STATUS", "read_dem",
                                       "locate_on_dem")})
_LAZY.update({name: "refinement" for name in (
    "BlockPoints", "BlockObservations", "CheckPointStats", "CompensationResult", "GroundPolynomialResult",
    "RefitResult", "MIN_GCPS", "DEFAULT_BIAS_SIGMA_M", "default_compensation_sigmas_px", "refine_compensation",
    "refine_ground_polynomial", "refine_refit", "ground_sample_distance_m")})
_LAZY.update({name: "solvers" for name in ("GNResult", "gauss_newton", "ConvergenceError")})
_LAZY.update({name: "report" for name in ("AccuracyReport", "accuracy_report", "error_ellipses", "write_report")})
_LAZY.update({name: "demo" for name in ("DEMO_DATA", "run_demo")})
_LAZY.update({name: "triangulation" for name in (
    "SENSORS", "BLOCK_FORMAT", "DEFAULT_PRIOR_SIGMAS", "BlockImage", "IOGroup", "Block", "read_block", "write_block",
    "image_prior_sigmas", "default_io_sigmas", "io_prior_sigmas", "BlockKeys", "build_graph", "ImageAdjustment",
    "IOAdjustment", "ObservationRecord", "TriangulationResult", "triangulate", "adjust_block")})
_LAZY.update({name: "block_backends" for name in (
    "BLOCK_BACKENDS", "BLOCK_COVARIANCES", "RPCBlockResult", "adjust_rpc_block", "linearize_rpc_observations",
    "initial_block_points")})
_LAZY.update({name: "distributed" for name in (
    "dask_client", "intersect_chunks", "intersect_files", "nees_trials", "map_tasks", "DaskPool")})
_LAZY.update({name: "blunders" for name in (
    "ROBUST_LOSSES", "DEFAULT_ROBUST_K", "TESTS", "REJECTION_SCHEMES", "ObservationTests", "RejectedObservation",
    "robust_estimator", "robust_sqrt_weights", "robust_cost", "redundancy_blocks", "observation_tests",
    "select_rejections")})
_LAZY.update({name: "nees" for name in ("NeesTests", "nees_tests")})
_LAZY.update({name: "variance_components" for name in ("VarianceComponent", "PriorConflict", "prior_conflict")})

__all__ = [*accuracy.__all__, *degeneracy.__all__, *fitting.__all__, *identifiability.__all__, *intersection.__all__,
           *local_intersection.__all__, *[n for n in recovery.__all__ if n not in fitting.__all__], *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
