"""Benchmark: the block engine on large rigorous-model blocks, against GTSAM's own C++ bundle adjustment.

Question: how long does `estimation.triangulate` (``backend="schur"``) take on
large blocks of rigorous sensor models, with its default blunder handling and
all covariances, and without blunder handling; how much memory does it need;
are its estimates and covariances right (NEES against the truth); and how
does it compare with GTSAM's own C++ factors on the same frame block, and
with the engine's GTSAM backend (``backend="gtsam"``)?

Blocks (`studies.rigorous_blocks`, truth known, every point seen in exactly
three images, image noise 0.5 px, GCPs 0.3 m per axis, no blunders unless
``--blunder-rate``):

=============  ============================================================
frame          50 aerial frame images (pinhole without distortion, EO
               adjusted: 6 per image), 50,000 tie points, 200 GCPs
pushbroom      50 IKONOS-like pushbrooms (quadratic EO: 18 per image),
               50,000 tie points, 200 GCPs
ephemeris      10 WorldView-1-like images (9 of the 23 corrections),
               20,000 tie points, 100 GCPs
=============  ============================================================

plus ``--n-check`` (50) check points each (known, not used: their joint NEES
is the engine's ``check_nees_joint``).

Timed, in this process, with BLAS pinned to one thread (threadpoolctl) and
numba to one thread, the machine's load average (os.getloadavg) printed
before and after each block, after a warm-up on a tiny block of the same
kind (numba kernels compiled, caches filled):

1. ``triangulate(block, backend="schur")`` with the default settings (Huber
   stage, data snooping at alpha 0.001; first estimates of the points and
   every covariance are computed inside the call): the whole call, its
   iterations, rounds and rejections, the peak resident set (VmHWM, reset
   through /proc/self/clear_refs before the call where the kernel allows:
   `studies.bench_triangulation`'s helpers).
2. The same with ``robust=None, snooping_alpha=None`` (one plain
   adjustment), and its "adjustment alone" (`ADJUSTMENT_PHASES` of
   ``TriangulationResult.timings_s``: setup, first estimates, rank check and
   the Gauss-Newton iterations; not the tests, covariances and statistics),
   the counterpart of GTSAM's LM time. Accuracy from this run: the joint NEES of all image
   parameters (``cov_params``) against the true parameters, chi2(M k); the
   joint NEES of the check points; the joint NEES of `NEES_POINTS` tie points
   (their joint covariance from ``joint_covariance``); the mean per-point
   NEES of all points (3 for a right covariance, but it wanders with the
   errors common to all points).
3. Frame block only, GTSAM's own C++ factors: ``GenericProjectionFactorCal3_S2``
   on Pose3/Point3 (the package's EO converted by
   `studies.rigorous_blocks.world_T_camera`: camera y and z flipped; checked
   on three observations per image to project to the true pixels within
   `CAMERA_ATOL_PX` before anything is timed), ``PriorFactorPose3`` (the EO
   priors carried to the Pose3 tangent: J diag(sigma^2) J' with J the
   numerical Jacobian of Logmap(T0^-1 T(eo)) at the prior), ``PriorFactorPoint3``
   for the GCPs, first estimates of the points by the mid-point of their
   three rays from the nominal poses, and ``LevenbergMarquardtOptimizer``
   with points eliminated first (``Ordering.ColamdConstrainedLast`` on the
   poses) at tight tolerances (`LM_RELATIVE_TOL`). Timed: building the
   graph (Python loop, reported apart), the optimisation, then
   ``gtsam.Marginals`` (its factorisation, the joint covariance of all
   poses, and per-point ``marginalCovariance`` on `--marginal-points` points,
   extrapolated to all points and said so). Its solution is compared with
   run 2 (largest point and camera-centre differences in posterior sigmas).
4. ``triangulate(block, backend="gtsam")`` with the default settings. A
   block of more than `PILOT_MIN_POINTS` points is first run as a pilot of a
   tenth of its points (same images, GCPs, check points); when the full
   block's predicted time (`PILOT_GROWTH`, 28 times the pilot: it grows
   faster than the points) exceeds ``--engine-gtsam-max-s`` (180 s) only the
   pilot is reported, and the table says so.

Run: ``python -m studies.bench_rigorous_blocks [--quick] [--kinds frame,pushbroom,ephemeris] [--out DIR]``
or ``pytest -m bench -s tests/test_bench_rigorous_blocks.py``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time
from pathlib import Path

import numpy as np
from .study_args import count, positive, seed

__all__ = [
    "CAMERA_ATOL_PX",
    "FULL_SIZES",
    "LM_RELATIVE_TOL",
    "NEES_POINTS",
    "QUICK_SIZES",
    "check_gtsam_camera",
    "format_table",
    "gtsam_frame_graph",
    "gtsam_native_frame",
    "main",
    "midpoint_points",
    "pose_prior_covariance",
    "run",
    "run_block",
    "simulate",
]

FULL_SIZES = {"frame": (50, 50_000, 200), "pushbroom": (50, 50_000, 200), "ephemeris": (10, 20_000, 100)}
"""(images, tie points, GCPs) of the full blocks."""

QUICK_SIZES = {"frame": (10, 2_000, 30), "pushbroom": (5, 2_000, 30), "ephemeris": (3, 1_000, 30)}
"""(images, tie points, GCPs) of ``--quick``: about 45 s in all on the loaded 2-core machine (load 4)."""

CAMERA_ATOL_PX = 1e-6
"""GTSAM's PinholeCameraCal3_S2 and the package's true FrameSensor must project to the same pixel to this, px."""

ADJUSTMENT_PHASES = ("setup", "initial_points", "rank_check", "adjustment")
"""The phases of `triangulate` (`TriangulationResult.timings_s`) that make "the adjustment alone", the
counterpart of GTSAM's graph, first estimates and LM: everything before the tests, covariances and
statistics (which the GTSAM LM time does not include)."""

LM_RELATIVE_TOL = 1e-10
"""Relative (and absolute) error decrease at which GTSAM's Levenberg-Marquardt stops (its default 1e-5 stops
while the steps still move points by a fair fraction of a sigma on a 150,000-observation block)."""

NEES_POINTS = 100
"""Tie points in the joint point NEES (their 3 n x 3 n joint covariance)."""

PILOT_MIN_POINTS = 5_000
"""Blocks with more tie points run the engine's GTSAM backend as a pilot of a tenth of them first."""

PILOT_GROWTH = 10**1.45
"""Predicted time of the full block over the pilot's (a tenth of the points): the engine's GTSAM backend
grew 26-27 times for ten times the points (frame 9.0 -> 238 s, ephemeris 7.3 -> 200 s, 2026-12-16)."""

SIMULATORS = {"frame": "simulate_frame_block", "pushbroom": "simulate_pushbroom_block",
              "ephemeris": "simulate_ephemeris_block"}


def simulate(kind: str, n_images: int, n_points: int, n_gcp: int, *, seed: int = 0, n_check: int = 0,
             sigma_px: float = 0.5, blunder_rate: float = 0.0):
    """The `studies.rigorous_blocks` block of ``kind`` ("frame", "pushbroom", "ephemeris")."""
    from studies import rigorous_blocks as rb

    if kind not in SIMULATORS:
        raise ValueError(f"`kind` must be one of {tuple(SIMULATORS)}, got {kind!r}")
    return getattr(rb, SIMULATORS[kind])(n_images, n_points, n_gcp, seed, sigma_px, blunder_rate, n_check=n_check)


# ------------------------------------------------------------------ GTSAM's own bundle adjustment
def _gtsam():
    import gtsam

    return gtsam


def _cal3_s2(sim):
    gtsam = _gtsam()
    fx, fy, s, u0, v0 = (float(x) for x in sim.calibration)
    return gtsam.Cal3_S2(fx, fy, s, u0, v0)


def check_gtsam_camera(sim, n_per_image: int = 3) -> float:
    """Largest pixel difference between GTSAM's camera and the true `FrameSensor` on some observations.

    For ``n_per_image`` observations of every image: the true point projected
    by ``gtsam.PinholeCameraCal3_S2(Pose3(world_T_camera_true), Cal3_S2)``
    against ``sim.true_pixels`` (the true sensor's projection), pixels.
    """
    gtsam = _gtsam()
    K = _cal3_s2(sim)
    o = sim.block.observations
    worst = 0.0
    for m in range(len(sim.block.images)):
        cam = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(sim.world_T_camera_true[m]), K)
        for k in np.flatnonzero(o.image == m)[:n_per_image]:
            uv = cam.project(sim.truth_enu_m[o.point[k]])
            worst = max(worst, float(np.abs(np.asarray(uv) - sim.true_pixels[k]).max()))
    return worst


def pose_prior_covariance(eo, sigmas, *, step=1e-6) -> np.ndarray:
    """The EO prior of one frame image carried to GTSAM's Pose3 tangent (rotation first, body frame).

    Parameters
    ----------
    eo : (6,) array_like
        Prior mean (X_m, Y_m, Z_m, omega_rad, phi_rad, kappa_rad).
    sigmas : (6,) array_like
        Prior sigmas, same units.
    step : float
        Central-difference step, metres and radians.

    Returns
    -------
    (6, 6) ndarray
        J diag(sigmas^2) J', J = d Logmap(T0^-1 T(eo)) / d eo at the prior (numerical).
    """
    from studies.rigorous_blocks import world_T_camera

    gtsam = _gtsam()
    eo = np.asarray(eo, float)
    T0inv = gtsam.Pose3(world_T_camera(eo[:3], eo[3:])[0]).inverse()
    J = np.empty((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = step
        lp = gtsam.Pose3.Logmap(T0inv.compose(gtsam.Pose3(world_T_camera((eo + d)[:3], (eo + d)[3:])[0])))
        lm = gtsam.Pose3.Logmap(T0inv.compose(gtsam.Pose3(world_T_camera((eo - d)[:3], (eo - d)[3:])[0])))
        J[:, j] = (lp - lm) / (2 * step)
    return J @ np.diag(np.asarray(sigmas, float) ** 2) @ J.T


def midpoint_points(sim) -> np.ndarray:
    """(N, 3) first estimates of every point: the least-squares mid-point of its rays from the nominal poses.

    Rays from GTSAM's camera model (K^-1 (u, v, 1) turned by the nominal
    world_R_camera), independent of the package's sensors; GCPs at their
    surveyed coordinates.
    """
    o = sim.block.observations
    fx, fy, s, u0, v0 = sim.calibration
    T = sim.world_T_camera_nominal[o.image]
    x = (o.col - u0 - s * (o.row - v0) / fy) / fx
    y = (o.row - v0) / fy
    d = np.einsum("kij,kj->ki", T[:, :3, :3], np.column_stack([x, y, np.ones_like(x)]))
    d /= np.linalg.norm(d, axis=1)[:, None]
    Q = np.eye(3) - d[:, :, None] * d[:, None, :]
    N = len(sim.block.points.ids)
    A = np.zeros((N, 3, 3))
    b = np.zeros((N, 3))
    np.add.at(A, o.point, Q)
    np.add.at(b, o.point, np.einsum("kij,kj->ki", Q, T[:, :3, 3]))
    P = np.linalg.solve(A, b[:, :, None])[:, :, 0]
    pts = sim.block.points
    g = np.flatnonzero(pts.role == "gcp")
    if g.size:
        P[g] = sim.block.frame.geodetic2enu(pts.lon_deg[g], pts.lat_deg[g], pts.h_m[g])
    return P


def gtsam_frame_graph(sim):
    """GTSAM's own graph of a frame block: projection factors, pose priors, GCP priors; and first values.

    Returns
    -------
    graph : gtsam.NonlinearFactorGraph
    values : gtsam.Values
        Nominal poses; points from `midpoint_points`.
    pose_keys, point_keys : list of int
    seconds : dict
        ``"graph_s"`` (building the factors, a Python loop) and ``"init_s"``
        (first estimates of the points and the Values).
    """
    gtsam = _gtsam()
    t0 = time.perf_counter()
    b = sim.block
    o = b.observations
    pts = b.points
    M, N = len(b.images), len(pts.ids)
    pose_keys = [gtsam.symbol("x", m) for m in range(M)]
    point_keys = [gtsam.symbol("l", i) for i in range(N)]
    K = _cal3_s2(sim)
    graph = gtsam.NonlinearFactorGraph()
    noise = {}
    uv = np.column_stack([o.col, o.row])
    for k in range(o.point.size):
        s = float(o.sigma_px[k])
        if s not in noise:
            noise[s] = gtsam.noiseModel.Isotropic.Sigma(2, s)
        graph.add(gtsam.GenericProjectionFactorCal3_S2(uv[k], noise[s], pose_keys[o.image[k]],
                                                       point_keys[o.point[k]], K))
    for m in range(M):
        cov = pose_prior_covariance(sim.nominal_params[m], sim.prior_sigmas[m])
        graph.add(gtsam.PriorFactorPose3(pose_keys[m], gtsam.Pose3(sim.world_T_camera_nominal[m]),
                                         gtsam.noiseModel.Gaussian.Covariance(cov)))
    g = np.flatnonzero(pts.role == "gcp")
    if g.size:
        P_g = b.frame.geodetic2enu(pts.lon_deg[g], pts.lat_deg[g], pts.h_m[g])
        for j, i in enumerate(g):
            C = pts.cov_enu_m2[i]  # isotropic in the point's ENU axes: the same in the frame's axes
            if not np.any(C):
                raise ValueError("the GTSAM baseline needs a covariance for every GCP (no exact GCPs)")
            graph.add(gtsam.PriorFactorPoint3(point_keys[i], P_g[j], gtsam.noiseModel.Gaussian.Covariance(C)))
    graph_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    P0 = midpoint_points(sim)
    values = gtsam.Values()
    for m in range(M):
        values.insert(pose_keys[m], gtsam.Pose3(sim.world_T_camera_nominal[m]))
    for i in range(N):
        values.insert(point_keys[i], P0[i])
    return graph, values, pose_keys, point_keys, {"graph_s": graph_s, "init_s": time.perf_counter() - t0}


def gtsam_native_frame(sim, *, marginal_points: int = 2000, rel_tol: float = LM_RELATIVE_TOL,
                       max_iterations: int = 100, rng=None) -> dict:
    """GTSAM's own bundle adjustment of a frame block, timed (see the module docstring, step 3).

    Parameters
    ----------
    sim : studies.rigorous_blocks.RigorousBlock
        A frame block.
    marginal_points : int
        Points whose ``marginalCovariance`` is timed (all if fewer); the time
        is extrapolated to every point.
    rel_tol : float
        Levenberg-Marquardt's relative and absolute error decrease thresholds.
    max_iterations : int
    rng : numpy.random.Generator, optional
        Picks the timed points (default seeded 0).

    Returns
    -------
    dict
        Seconds (``graph_s``, ``init_s``, ``lm_s``, ``marginals_factor_s``,
        ``marginals_poses_s``, ``marginals_points_s`` (all points,
        extrapolated when ``marginals_points_extrapolated``)), ``lm_s`` +
        marginals as ``lm_marginals_s``, ``iterations``, ``error_initial``,
        ``error_final``, and the solution: ``points_enu_m`` (N, 3),
        ``centres_m`` (M, 3), ``world_T_camera`` (M, 4, 4), ``cov_poses``
        (6 M, 6 M).
    """
    gtsam = _gtsam()
    rng = np.random.default_rng(0) if rng is None else rng
    graph, values, pose_keys, point_keys, sec = gtsam_frame_graph(sim)
    t0 = time.perf_counter()
    ordering = gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(graph, pose_keys)
    params = gtsam.LevenbergMarquardtParams()
    params.setOrdering(ordering)
    params.setRelativeErrorTol(rel_tol)
    params.setAbsoluteErrorTol(rel_tol)
    params.setMaxIterations(int(max_iterations))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    lm_s = time.perf_counter() - t0
    out = dict(sec, lm_s=lm_s, iterations=int(opt.iterations()), error_initial=float(graph.error(values)),
               error_final=float(graph.error(result)))
    t0 = time.perf_counter()
    marg = gtsam.Marginals(graph, result)
    out["marginals_factor_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cov_poses = marg.jointMarginalCovariance(pose_keys).fullMatrix()
    out["marginals_poses_s"] = time.perf_counter() - t0
    N = len(point_keys)
    n_sub = min(int(marginal_points), N)
    sub = rng.choice(N, n_sub, replace=False) if n_sub < N else np.arange(N)
    t0 = time.perf_counter()
    for i in sub:
        marg.marginalCovariance(point_keys[i])
    t_sub = time.perf_counter() - t0
    out["marginals_points_timed"] = int(n_sub)
    out["marginals_points_extrapolated"] = bool(n_sub < N)
    out["marginals_points_s"] = t_sub * N / max(n_sub, 1)
    out["marginals_s"] = out["marginals_factor_s"] + out["marginals_poses_s"] + out["marginals_points_s"]
    out["lm_marginals_s"] = lm_s + out["marginals_s"]
    out["points_enu_m"] = np.array([result.atPoint3(k) for k in point_keys])
    T = np.array([result.atPose3(k).matrix() for k in pose_keys])
    out["world_T_camera"] = T
    out["centres_m"] = T[:, :3, 3]
    out["cov_poses"] = cov_poses
    return out


# ------------------------------------------------------------------ accuracy
def _param_truth(res, sim):
    """The true values in the order of ``res.param_names`` (matched by ``<image id>.<name>``)."""
    t = {f"{im.id}.{n}": v for im, row in zip(sim.block.images, sim.truth_params)
         for n, v in zip(sim.param_names, row)}
    return np.array([t[n] for n in res.param_names])


def _errors_point_axes(res, sim, idx):
    """Adjusted - true of the points ``idx``, metres in each point's own ENU axes (those of its covariance)."""
    from factors import enu_rotation

    e = res.points_enu_m[idx] - sim.truth_enu_m[idx]
    R = enu_rotation(sim.lon_deg[idx], sim.lat_deg[idx]) @ res.frame.rotation.T
    return np.einsum("nij,nj->ni", R, e)


def accuracy(res, sim, *, n_joint: int = NEES_POINTS, rng=None) -> dict:
    """NEES of the image parameters, check points and tie points of a result against the truth."""
    rng = np.random.default_rng(0) if rng is None else rng
    d = res.params - _param_truth(res, sim)
    out = {"param_nees": float(d @ np.linalg.solve(res.cov_params, d)), "param_nees_dof": int(d.size)}
    if res.check is not None and res.check_nees_dof:
        out.update(check_nees=float(res.check_nees_joint), check_nees_dof=int(res.check_nees_dof))
    ok = np.isfinite(res.points_enu_m).all(axis=1)
    idx = np.flatnonzero(ok)
    e = _errors_point_axes(res, sim, idx)
    C = res.points_cov_enu_m2[idx]
    out["point_nees_mean"] = float(np.mean(np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)))
    out["point_rmse_enu_m"] = np.sqrt(np.mean(e**2, axis=0)).tolist()
    out["point_sigma_enu_m_median"] = np.median(np.sqrt(np.einsum("nii->ni", C)), axis=0).tolist()
    tie = np.flatnonzero(ok & (np.asarray(res.point_role) == "tie"))
    pick = np.sort(rng.choice(tie, min(n_joint, tie.size), replace=False))
    if pick.size:
        _, Cj = res.joint_covariance(point_ids=tuple(res.point_ids[i] for i in pick))
        ej = _errors_point_axes(res, sim, pick).ravel()
        out.update(tie_joint_nees=float(ej @ np.linalg.solve(Cj, ej)), tie_joint_nees_dof=int(ej.size))
    return out


# ------------------------------------------------------------------ the timed runs
def _load():
    return [round(x, 2) for x in os.getloadavg()]


def _timed_triangulate(block, **kw):
    from estimation.triangulation import triangulate
    from studies.bench_triangulation import _rss_now_mb, _rss_peak_mb, _rss_reset

    gc.collect()  # the previous runs' garbage is not this run's time
    reset = _rss_reset()
    before = _rss_now_mb()
    load = _load()
    t0 = time.perf_counter()
    res = triangulate(block, **kw)
    sec = time.perf_counter() - t0
    return res, {"s": sec, "load_before": load, "load_after": _load(), "rss_peak_mb": _rss_peak_mb(),
                 "rss_before_mb": before, "rss_peak_is_process_max": not reset, "iterations": int(res.iterations),
                 "rounds": int(res.rounds), "rejected": len(res.rejected),
                 "phases_s": {k: float(v) for k, v in res.timings_s.items()},
                 "adjustment_alone_s": float(sum(res.timings_s[k] for k in ADJUSTMENT_PHASES)),
                 "converged": bool(res.converged), "variance_factor": float(res.variance_factor)}


def _subset(sim, keep_tie):
    """The block of ``sim`` with only the tie points ``keep_tie`` (indices into the points) besides the
    GCPs and check points, and their observations (for a pilot run)."""
    import dataclasses

    from estimation.refinement import BlockObservations, BlockPoints

    b = sim.block
    p = b.points
    keep = np.flatnonzero(p.role != "tie")
    keep = np.sort(np.r_[keep, keep_tie])
    new = np.full(len(p.ids), -1)
    new[keep] = np.arange(keep.size)
    o = b.observations
    ko = np.flatnonzero(new[o.point] >= 0)
    pts = BlockPoints(tuple(p.ids[i] for i in keep), p.lon_deg[keep], p.lat_deg[keep], p.h_m[keep], p.role[keep],
                      p.cov_enu_m2[keep])
    obs = BlockObservations(new[o.point[ko]], o.image[ko], o.col[ko], o.row[ko], o.sigma_px[ko])
    return dataclasses.replace(b, points=pts, observations=obs)


def run_block(kind, n_images, n_points, n_gcp, *, seed=0, n_check=50, sigma_px=0.5, blunder_rate=0.0,
              native=True, engine_gtsam=True, engine_gtsam_max_s=180.0, marginal_points=2000, log=print) -> dict:
    """Simulate one block and time every run on it (module docstring); a dict of numbers."""
    res = {"kind": kind, "n_images": n_images, "n_points": n_points, "n_gcp": n_gcp, "n_check": n_check,
           "sigma_px": sigma_px, "blunder_rate": blunder_rate, "seed": seed, "load_before": _load()}
    log(f"[{kind}] load average {res['load_before']}; simulating {n_images} images, {n_points:,} tie points")
    sim = simulate(kind, n_images, n_points, n_gcp, seed=seed, n_check=n_check, sigma_px=sigma_px,
                   blunder_rate=blunder_rate)
    b = sim.block
    res.update(simulate_s=sim.build_s, n_obs=int(b.observations.point.size), params_per_image=len(sim.param_names))
    # warm-up: the same kind, tiny
    t0 = time.perf_counter()
    w = simulate(kind, 3, 40, 6, seed=seed + 1)
    from estimation.triangulation import triangulate

    triangulate(w.block, backend="schur", robust=None, snooping_alpha=None)
    res["warmup_s"] = time.perf_counter() - t0
    log(f"[{kind}] built in {sim.build_s:.1f} s ({res['n_obs']:,} observations); warm-up {res['warmup_s']:.1f} s")
    r_def, res["schur_default"] = _timed_triangulate(b, backend="schur")
    log(f"[{kind}] schur, default settings: {res['schur_default']['s']:.1f} s")
    res["schur_default_accuracy"] = accuracy(r_def, sim)
    del r_def
    r_plain, res["schur_plain"] = _timed_triangulate(b, backend="schur", robust=None, snooping_alpha=None)
    log(f"[{kind}] schur, plain: {res['schur_plain']['s']:.1f} s")
    res["schur_plain_accuracy"] = accuracy(r_plain, sim)
    if native and kind == "frame":
        res["camera_check_px"] = check_gtsam_camera(sim)
        if not res["camera_check_px"] <= CAMERA_ATOL_PX:
            raise RuntimeError(f"GTSAM's camera and the FrameSensor differ by {res['camera_check_px']:.3g} px "
                               f"(more than {CAMERA_ATOL_PX} px): the pose conversion is wrong")
        from studies.bench_triangulation import _rss_peak_mb, _rss_reset

        gc.collect()
        reset = _rss_reset()
        load = _load()
        g = gtsam_native_frame(sim, marginal_points=marginal_points)
        nat = {k: v for k, v in g.items() if not isinstance(v, np.ndarray)}
        nat["load_before"], nat["load_after"] = load, _load()
        nat["rss_peak_mb"] = _rss_peak_mb()
        nat["rss_peak_is_process_max"] = not reset
        # against the plain adjustment: points and camera centres in posterior sigmas
        sp = np.sqrt(np.einsum("nii->ni", r_plain.points_cov_enu_m2))
        nat["max_point_diff_sigma"] = float(np.nanmax(np.abs(g["points_enu_m"] - r_plain.points_enu_m) / sp))
        X = np.array([im.values[:3] for im in r_plain.images])
        sX = np.array([im.sigmas[:3] for im in r_plain.images])
        nat["max_centre_diff_sigma"] = float(np.max(np.abs(g["centres_m"] - X) / sX))
        res["gtsam_native"] = nat
        log(f"[{kind}] GTSAM native: LM {nat['lm_s']:.1f} s ({nat['iterations']} iterations), marginals "
            f"{nat['marginals_s']:.1f} s{' (points extrapolated)' if nat['marginals_points_extrapolated'] else ''}")
    del r_plain
    if engine_gtsam:
        eg = {}
        blk, size = b, n_points
        if n_points > PILOT_MIN_POINTS:
            rng = np.random.default_rng(seed)
            tie = np.flatnonzero(b.points.role == "tie")
            pilot = _subset(sim, np.sort(rng.choice(tie, n_points // 10, replace=False)))
            _, pr = _timed_triangulate(pilot, backend="gtsam")
            eg["pilot"] = dict(pr, n_points=n_points // 10)
            log(f"[{kind}] engine gtsam backend, pilot of {n_points // 10:,} points: {pr['s']:.1f} s")
            if PILOT_GROWTH * pr["s"] > engine_gtsam_max_s:
                blk, size = None, n_points // 10
                eg.update(pr)
                eg["note"] = (f"run on {size:,} tie points only: the full block's predicted time "
                              f"({PILOT_GROWTH:.0f} x the pilot, {PILOT_GROWTH * pr['s']:.0f} s) exceeds "
                              f"{engine_gtsam_max_s:.0f} s")
        if blk is not None:
            _, full = _timed_triangulate(blk, backend="gtsam")
            eg.update(full)
        eg["n_points"] = size
        res["engine_gtsam"] = eg
        log(f"[{kind}] engine gtsam backend on {size:,} points: {eg['s']:.1f} s")
    res["load_after"] = _load()
    return res


def run(kinds=("frame", "pushbroom", "ephemeris"), sizes=None, *, seed=0, n_check=50, sigma_px=0.5,
        blunder_rate=0.0, native=True, engine_gtsam=True, engine_gtsam_max_s=180.0, marginal_points=2000,
        log=print) -> dict:
    """Every block of ``kinds`` at ``sizes`` (kind -> (images, tie points, GCPs); default `FULL_SIZES`),
    with BLAS and numba on one thread; {"blocks": [run_block dicts], ...}."""
    import numba
    from threadpoolctl import threadpool_limits

    sizes = dict(FULL_SIZES, **(sizes or {}))
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    out = {"seed": seed, "cpu_count": os.cpu_count(), "numba_threads": 1, "blas_threads": 1, "blocks": []}
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            for kind in kinds:
                M, n, g = sizes[kind]
                out["blocks"].append(run_block(kind, M, n, g, seed=seed, n_check=n_check, sigma_px=sigma_px,
                                               blunder_rate=blunder_rate, native=native, engine_gtsam=engine_gtsam,
                                               engine_gtsam_max_s=engine_gtsam_max_s,
                                               marginal_points=marginal_points, log=log))
    finally:
        numba.set_num_threads(old)
    return out


# ------------------------------------------------------------------ the table
def _f(x, fmt="{:.1f}"):
    return "-" if x is None else fmt.format(x)


def _ratios(d, p, nat):
    if not nat:
        return "-"
    return (f"{d['s'] / nat['lm_marginals_s']:.2f}, {p['s'] / nat['lm_marginals_s']:.2f}; "
            f"{p['adjustment_alone_s'] / nat['lm_s']:.2f}")


def format_table(out) -> str:
    """Markdown: one row per block (times, ratios, memory), then accuracy and the GTSAM comparison."""
    lines = [(f"Rigorous-model blocks, seed {out['seed']}; BLAS 1 thread, numba 1 thread, {out['cpu_count']} cores; "
             "load averages (1, 5, 15 min) before / after each block in the last column."), "",
             ("| block | images x params | tie pts + GCP + check | obs | schur default s (it / rounds / rejected) | "
             "schur plain s (it; adjustment alone) | peak RSS MB default / plain | GTSAM native LM s | "
             "GTSAM LM + marginals s | schur default, plain / GTSAM LM+marg; plain adjustment alone / LM | "
             "engine gtsam backend s | load |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    notes = []
    for r in out["blocks"]:
        d, p = r["schur_default"], r["schur_plain"]
        nat = r.get("gtsam_native")
        eg = r.get("engine_gtsam")
        eg_cell = "-"
        if eg:
            eg_cell = f"{eg['s']:.1f} ({eg['n_points']:,} pts)"
            if "note" in eg:
                notes.append(f"{r['kind']}: engine gtsam backend {eg['note']}.")
            elif "pilot" in eg:
                eg_cell += f"; pilot {eg['pilot']['s']:.1f} at {eg['pilot']['n_points']:,}"
        lines.append(
            f"| {r['kind']} | {r['n_images']} x {r['params_per_image']} | {r['n_points']:,} + {r['n_gcp']} + "
            f"{r['n_check']} | {r['n_obs']:,} | {d['s']:.1f} ({d['iterations']} / {d['rounds']} / {d['rejected']}) | "
            f"{p['s']:.1f} ({p['iterations']}; {p['adjustment_alone_s']:.1f}) | {d['rss_peak_mb']:.0f} / "
            f"{p['rss_peak_mb']:.0f} | "
            f"{_f(nat and nat['lm_s'])} | {_f(nat and nat['lm_marginals_s'])} | "
            f"{_ratios(d, p, nat)} | {eg_cell} | "
            f"{r['load_before'][0]:.1f} / {r['load_after'][0]:.1f} |")
        if nat:
            notes.append(
                f"frame, GTSAM native: graph build {nat['graph_s']:.1f} s and first estimates {nat['init_s']:.1f} s "
                f"(not in the LM time), LM {nat['iterations']} iterations (error {nat['error_initial']:.4g} -> "
                f"{nat['error_final']:.6g}); marginals: factorisation {nat['marginals_factor_s']:.1f} s, joint pose "
                f"covariance {nat['marginals_poses_s']:.1f} s, point covariances {nat['marginals_points_s']:.1f} s"
                + (f" (extrapolated from {nat['marginals_points_timed']:,} points)"
                   if nat["marginals_points_extrapolated"] else "")
                + f"; peak RSS {nat['rss_peak_mb']:.0f} MB; camera check {r['camera_check_px']:.1e} px; "
                f"its solution vs schur plain: points within {nat['max_point_diff_sigma']:.1e} sigma, camera "
                f"centres within {nat['max_centre_diff_sigma']:.1e} sigma.")
    lines += ["", ("| block | run | param NEES / dof | check NEES / dof | tie joint NEES / dof | point NEES mean (3) | "
                  "point RMSE E, N, U m | median sigma E, N, U m | variance factor |"),
              "|---|---|---|---|---|---|---|---|---|"]
    for r in out["blocks"]:
        for run_name in ("schur_default", "schur_plain"):
            a = r[f"{run_name}_accuracy"]
            chk = f"{a['check_nees']:.1f} / {a['check_nees_dof']}" if "check_nees" in a else "-"
            tj = f"{a['tie_joint_nees']:.1f} / {a['tie_joint_nees_dof']}" if "tie_joint_nees" in a else "-"
            lines.append(f"| {r['kind']} | {run_name.split('_')[1]} | {a['param_nees']:.1f} / {a['param_nees_dof']} | "
                         f"{chk} | {tj} | {a['point_nees_mean']:.2f} | "
                         f"{', '.join(f'{v:.3f}' for v in a['point_rmse_enu_m'])} | "
                         f"{', '.join(f'{v:.3f}' for v in a['point_sigma_enu_m_median'])} | "
                         f"{r[run_name]['variance_factor']:.4f} |")
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines)


def _size(text):
    parts = [int(x.replace("_", "")) for x in text.split(",")]
    if len(parts) != 3 or min(parts) < 0:
        raise argparse.ArgumentTypeError(f"expected IMAGES,POINTS,GCPS, got {text!r}")
    return tuple(parts)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help=f"small blocks {QUICK_SIZES} (images, tie points, GCPs)")
    p.add_argument("--kinds", default="frame,pushbroom,ephemeris", help="blocks to run, comma-separated")
    for k in SIMULATORS:
        p.add_argument(f"--{k}-size", type=_size, default=None, metavar="M,N,G",
                       help=f"{k} block: images, tie points, GCPs (default {FULL_SIZES[k]})")
    p.add_argument("--n-check", type=count, default=None, help="check points per block (default 50; quick 20)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--sigma-px", type=positive, default=0.5, help="image noise, pixels (default 0.5)")
    p.add_argument("--blunder-rate", type=float, default=0.0,
                   help="blunders as a fraction of the observations (default 0; GTSAM's native LM is not robust)")
    p.add_argument("--marginal-points", type=count, default=2000,
                   help="points whose GTSAM marginalCovariance is timed and extrapolated (default 2000)")
    p.add_argument("--engine-gtsam-max-s", type=float, default=180.0,
                   help="run the engine's GTSAM backend on the full block only if its time predicted from a "
                        "pilot on a tenth of the points is below this, seconds (default 180)")
    p.add_argument("--no-native", action="store_true", help="skip GTSAM's own factors (frame)")
    p.add_argument("--no-engine-gtsam", action="store_true", help="skip triangulate(backend='gtsam')")
    p.add_argument("--out", help="folder for bench_rigorous_blocks.json and .md")
    a = p.parse_args(argv)
    kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in SIMULATORS]
    if bad:
        p.error(f"--kinds: unknown {bad}; choose from {tuple(SIMULATORS)}")
    sizes = dict(QUICK_SIZES if a.quick else FULL_SIZES)
    for k in SIMULATORS:
        if getattr(a, f"{k}_size") is not None:
            sizes[k] = getattr(a, f"{k}_size")
    n_check = a.n_check if a.n_check is not None else (20 if a.quick else 50)
    print(f"seed {a.seed}; load average {_load()} on {os.cpu_count()} cores")
    out = run(kinds, sizes, seed=a.seed, n_check=n_check, sigma_px=a.sigma_px, blunder_rate=a.blunder_rate,
              native=not a.no_native, engine_gtsam=not a.no_engine_gtsam, engine_gtsam_max_s=a.engine_gtsam_max_s,
              marginal_points=a.marginal_points)
    table = format_table(out)
    print(table)
    if a.out:
        d = Path(a.out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "bench_rigorous_blocks.json").write_text(json.dumps(out, indent=1))
        (d / "bench_rigorous_blocks.md").write_text(table + "\n")
    return out


if __name__ == "__main__":
    main()
