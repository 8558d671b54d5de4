"""Benchmark: bundle adjustment of a large RPC block with affine compensation, with all covariances.

Question: how long do `estimation.block_backends.adjust_rpc_block` (Schur
backend) and its covariances take on a block of 50 images and 50,000 tie
points seen in 3 images each (150,000 observations) with 200 GCPs, how much
memory do they need, and how do they compare with `scipy.optimize.least_squares`
(method "trf", tr_solver "lsmr", analytic sparse Jacobian) on the same problem?

Block (truth known, `simulate_block`): the three Pleiades-1A calanques
tri-stereo RPCs, translated on the ground (their longitude/latitude offsets
moved) onto a grid of ``--n-images`` footprints along the image axes,
overlapping by 60 % in both directions; image m uses calanques model ``(ix +
iy) mod 3`` at grid cell (ix, iy), so every point is seen from three
different directions. Vendor models are the truth
shifted by a pointing bias (`studies.scenes.biased_rpc`); the true camera is
the vendor model plus an affine compensation drawn from the parameter priors
(shift sigma 5 px, the four affine terms 0.5 px at the image edge), which is
what the adjustment estimates. Tie points and GCPs are drawn at random places
of random images (heights uniform over the models' height range) and measured in three images of
different base models, with Gaussian noise of 0.5 px; GCPs have 0.3 m sigma
per axis and their surveyed coordinates are perturbed accordingly.

Timed, in this process, with BLAS pinned to one thread (threadpoolctl) and
numba's RPC kernels to ``--numba-threads`` (default 1): the first estimates of
the tie points (`initial_block_points`), the adjustment (time per iteration,
iterations), all covariances (the joint covariance of all image parameters
and every point's 3x3), peak memory (the resident set's high-water mark during
first estimates, adjustment and covariances, reset through
/proc/self/clear_refs where the kernel allows, else the process maximum; and
the tracemalloc peak of a second, traced run), then least_squares from the
same first estimates with settings that reach the same optimum (`LSQ_TIGHT`;
its cost difference at the end, its largest parameter and point differences
in posterior sigmas, and its time over the Schur total, which also includes
the first estimates and the covariances least_squares does not give), and
the GTSAM backend (parameters' covariance only). ``--lsq-default`` adds
least_squares at scipy's default tolerances (it then stops short, after
minutes on the full block).

Run: ``python -m studies.bench_triangulation [--out DIR]`` or ``pytest -m bench -s``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from .study_args import count, positive, seed

RPC_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc"
BASE_MODELS = ("s2p_phr1a_calanques1_RPC.XML", "s2p_phr1a_calanques2_RPC.XML", "s2p_phr1a_calanques3_RPC.XML")
AFFINE_SIGMAS_PX = (5.0, 0.5, 0.5, 5.0, 0.5, 0.5)
"""Prior (and simulation) sigmas of (a0, a1, a2, b0, b1, b2), pixels."""


@dataclass(frozen=True)
class SimulatedBlock:
    """A simulated RPC block with its truth.

    Attributes
    ----------
    truth_models : list of RPCModel
        The translated calanques models (before the pointing bias).
    models : list of RPCModel
        Vendor models (`biased_rpc` of the truth by the shift part of `params_true_px`).
    params_true_px : (M, 6) ndarray
        The affine compensation (a0, a1, a2, b0, b1, b2) that turns each vendor
        model into the true camera, pixels.
    prior_sigmas_px : (M, 6) ndarray
        The sigmas `params_true_px` were drawn with (use them as priors).
    points : BlockPoints
        GCPs first (perturbed surveyed coordinates, covariance ``gcp_sigma_m``^2 I),
        then tie points.
    obs : BlockObservations
    lon_deg, lat_deg, h_m : (N,) ndarray
        True coordinates of every point.
    base : (M,) int ndarray
        Which calanques model each image is.
    """

    truth_models: list
    models: list
    params_true_px: np.ndarray
    prior_sigmas_px: np.ndarray
    points: object
    obs: object
    lon_deg: np.ndarray
    lat_deg: np.ndarray
    h_m: np.ndarray
    base: np.ndarray


@functools.lru_cache(maxsize=1)
def base_models():
    """The three calanques RPCs (immutable models, read once)."""
    from factors import read_rpc

    return [read_rpc(RPC_DIR / f) for f in BASE_MODELS]


def simulate_block(n_images: int, n_points: int, n_gcp: int, rng: np.random.Generator, *, sigma_px: float = 0.5,
                   gcp_sigma_m: float = 0.3, step_frac: float = 0.4, n_views: int = 3,
                   param_sigmas_px=AFFINE_SIGMAS_PX, box_frac: float = 0.9, noise: bool = True) -> SimulatedBlock:
    """A block of translated calanques RPC images (see the module docstring).

    Parameters
    ----------
    n_images : int
        Images, on a grid of ceil(sqrt(2 n)) columns (east) by as many rows
        (north) as needed.
    n_points, n_gcp : int
        Tie points and GCPs, each measured in ``n_views`` images of different
        base models.
    rng : numpy.random.Generator
    sigma_px : float
        Image noise, pixels.
    gcp_sigma_m : float
        GCP sigma per axis, metres; the surveyed coordinates are perturbed by
        it (0: exact GCPs, all-zero covariance).
    step_frac : float
        Grid step as a fraction of a footprint's width and height (0: all
        images over the same ground, the tri-stereo case).
    n_views : int
        Images per point, at most min(3, n_images).
    param_sigmas_px : (6,) array_like
        Sigmas of the true affine compensation, pixels.
    box_frac : float
        Observations only inside this fraction of each image's half-size.
    noise : bool
        False: exact image coordinates and surveyed GCP coordinates (the
        stated sigmas are kept as weights).
    """
    from estimation.refinement import BlockObservations, BlockPoints
    from factors import compensated_project, metres_per_degree
    from studies.scenes import biased_rpc

    if n_images < 1 or n_points < 0 or n_gcp < 0:
        raise ValueError(f"need n_images >= 1 and non-negative counts, got {n_images}, {n_points}, {n_gcp}")
    n_base = min(3, n_images)
    if not 2 <= n_views <= n_base:
        raise ValueError(f"`n_views` must be in [2, {n_base}], got {n_views}")
    base = base_models()
    nx = math.ceil(math.sqrt(2 * n_images))
    M = n_images
    ix, iy = np.arange(M) % nx, np.arange(M) // nx
    cls = (ix + iy) % 3 if step_frac > 0 else np.arange(M) % 3
    sig = np.broadcast_to(np.asarray(param_sigmas_px, float), (M, 6)).copy()
    params = sig * rng.standard_normal((M, 6))
    # the grid follows the image axes: ground displacement of a step along columns and rows
    b0 = base[0]
    lon_c, lat_c = b0.localize(b0.samp_off + np.array([-1.0, 1.0, 0.0, 0.0]) * abs(b0.samp_scale),
                               b0.line_off + np.array([0.0, 0.0, -1.0, 1.0]) * abs(b0.line_scale), b0.height_off)
    d_col = np.array([lon_c[1] - lon_c[0], lat_c[1] - lat_c[0]])  # degrees across the image width
    d_row = np.array([lon_c[3] - lon_c[2], lat_c[3] - lat_c[2]])
    truth, vendor = [], []
    for m in range(M):
        b = base[int(cls[m])]
        d = step_frac * (ix[m] * d_col + iy[m] * d_row)
        t = dataclasses.replace(b, long_off=b.long_off + d[0], lat_off=b.lat_off + d[1], inverse=None)
        truth.append(t)
        vendor.append(biased_rpc(t, (params[m, 0], params[m, 3])))
    need = n_points + n_gcp
    got = {k: [] for k in ("lon", "lat", "h", "img", "col", "row")}
    have = 0
    for _ in range(200):
        c = max(2 * (need - have), 256)
        # candidates: a random place in a random image, at a random height
        src = rng.integers(0, M, c)
        cn, rn = rng.uniform(-box_frac, box_frac, (2, c))
        h = b0.height_off + 0.8 * abs(b0.height_scale) * rng.uniform(-1, 1, c)
        lon, lat = np.empty(c), np.empty(c)
        for m in range(M):
            s = src == m
            t = truth[m]
            lon[s], lat[s] = t.localize(t.samp_off + cn[s] * abs(t.samp_scale), t.line_off + rn[s] * abs(t.line_scale),
                                        h[s])
        C = np.full((c, M), np.nan)
        R = np.full((c, M), np.nan)
        vis = np.zeros((c, M), bool)
        for m in range(M):
            t = truth[m]
            near = ((np.abs(lon - t.long_off) < 1.2 * abs(t.long_scale))
                    & (np.abs(lat - t.lat_off) < 1.2 * abs(t.lat_scale)))
            if near.any():
                C[near, m], R[near, m] = compensated_project(vendor[m], params[m], "affine", lon[near], lat[near],
                                                             h[near])
                vis[near, m] = (np.abs(C[near, m] - t.samp_off) <= box_frac * abs(t.samp_scale)) & (
                    np.abs(R[near, m] - t.line_off) <= box_frac * abs(t.line_scale))
        # one random visible image of each base model, then n_views of those base models at random
        score = rng.random((c, M))
        pick = np.full((c, n_base), -1)
        for b in range(n_base):
            sc = np.where(vis & (cls == b)[None, :], score, -1.0)
            j = np.argmax(sc, axis=1)
            pick[:, b] = np.where(sc[np.arange(c), j] >= 0, j, -1)
        ok = np.all(pick >= 0, axis=1)
        if n_views < n_base:
            keep = np.argsort(rng.random((c, n_base)), axis=1)[:, :n_views]
            pick = np.take_along_axis(pick, keep, axis=1)
        pick = np.sort(pick, axis=1)
        ii = np.flatnonzero(ok)
        got["lon"].append(lon[ii])
        got["lat"].append(lat[ii])
        got["h"].append(h[ii])
        got["img"].append(pick[ii])
        got["col"].append(np.take_along_axis(C[ii], pick[ii], axis=1))
        got["row"].append(np.take_along_axis(R[ii], pick[ii], axis=1))
        have += ii.size
        if have >= need:
            break
    else:
        raise RuntimeError("the images have (almost) no common footprint")
    cat = {k: np.concatenate(v)[:need] for k, v in got.items()}
    N = need
    role = np.array(["gcp"] * n_gcp + ["tie"] * n_points, dtype=object)
    lon_s, lat_s, h_s = cat["lon"].copy(), cat["lat"].copy(), cat["h"].copy()
    cov = np.zeros((N, 3, 3))
    if not gcp_sigma_m >= 0:
        raise ValueError(f"`gcp_sigma_m` must be >= 0, got {gcp_sigma_m}")
    if n_gcp and gcp_sigma_m > 0:
        m_lon, m_lat = metres_per_degree(lat_s[:n_gcp], h_s[:n_gcp])
        d = gcp_sigma_m * rng.standard_normal((n_gcp, 3)) * float(noise)
        lon_s[:n_gcp] += d[:, 0] / m_lon
        lat_s[:n_gcp] += d[:, 1] / m_lat
        h_s[:n_gcp] += d[:, 2]
        cov[:n_gcp] = np.eye(3) * gcp_sigma_m**2
    ids = tuple([f"g{i}" for i in range(n_gcp)] + [f"t{i}" for i in range(n_points)])
    pts = BlockPoints(ids, lon_s, lat_s, h_s, role, cov)
    s_noise = sigma_px * float(noise)
    col = cat["col"] + s_noise * rng.standard_normal(cat["col"].shape)
    row = cat["row"] + s_noise * rng.standard_normal(cat["row"].shape)
    obs = BlockObservations(np.repeat(np.arange(N), n_views), cat["img"].ravel(), col.ravel(), row.ravel(),
                            np.full(N * n_views, float(sigma_px)))
    return SimulatedBlock(truth, vendor, params, sig, pts, obs, cat["lon"], cat["lat"], cat["h"], np.asarray(cls))


# ------------------------------------------------------------------ least_squares
def least_squares_block(models, points, obs, *, form: str, prior_sigmas_px, frame, initial_points_enu_m,
                        tr_solver: str = "lsmr", **lsq_kwargs):
    """The block adjustment as one `scipy.optimize.least_squares` problem with an analytic sparse Jacobian.

    Unknowns x = (every GCP and tie point's ENU metres in ``frame``, point-major;
    then the (M, k) parameters, image-major), starting from
    ``initial_points_enu_m`` (GCPs from their surveyed position) and zero
    parameters. Residuals: whitened observations (2 per observation), the
    finite parameter priors, and the GCP priors whitened by the Cholesky
    factor of their information in the frame's axes. The Jacobian comes from
    `estimation.block_backends.linearize_rpc_observations` (assembled as CSR
    with a fixed pattern); ``fun`` and ``jac`` share one linearisation per x.
    GCPs must have a covariance (no exact GCPs); check points are left out.
    ``tr_solver="exact"`` (small blocks) hands scipy the dense Jacobian;
    other keywords go to `scipy.optimize.least_squares`.

    Returns
    -------
    dict
        ``points_enu_m`` (n, 3) (rows: `point_index`), ``point_index``,
        ``params_px`` (M, k), ``cost`` (0.5 sum of squares, as
        `RPCBlockResult.cost`), ``seconds``, ``nfev``, ``njev``, ``status``,
        ``message``, and ``jac`` (the CSR Jacobian at the solution).
    """
    import scipy.sparse
    from scipy.optimize import least_squares

    from estimation.block_backends import linearize_rpc_observations
    from factors import compensation_indices
    from factors.ground_factors import cov_local_to_frame

    models = list(models)
    M, k = len(models), compensation_indices(form).size
    sig = np.broadcast_to(np.asarray(prior_sigmas_px, float), (M, k))
    wa = np.where(np.isfinite(sig), 1.0 / sig, 0.0).ravel()
    pri = np.flatnonzero(wa)
    role = points.role
    pidx = np.flatnonzero(role != "check")
    n = pidx.size
    row_of = np.full(len(role), -1)
    row_of[pidx] = np.arange(n)
    used = np.flatnonzero(row_of[obs.point] >= 0)
    po, im = row_of[obs.point[used]], obs.image[used]
    col, rowpx, w = obs.col[used], obs.row[used], 1.0 / obs.sigma_px[used]
    K = po.size
    g = np.flatnonzero(role[pidx] == "gcp")
    C = points.cov_enu_m2[pidx[g]]
    if np.any(np.all(C.reshape(-1, 9) == 0, axis=1)):
        raise ValueError("least_squares_block needs a covariance for every GCP (no exact GCPs)")
    x_gcp = frame.geodetic2enu(points.lon_deg[pidx[g]], points.lat_deg[pidx[g]], points.h_m[pidx[g]])
    Cf = cov_local_to_frame(frame, points.lon_deg[pidx[g]], points.lat_deg[pidx[g]], C)
    Lt = np.swapaxes(np.linalg.cholesky(np.linalg.inv(0.5 * (Cf + np.swapaxes(Cf, -1, -2)))), -1, -2)
    P0 = np.asarray(initial_points_enu_m, float)[pidx].copy()
    P0[g] = x_gcp
    x0 = np.concatenate([P0.ravel(), np.zeros(M * k)])
    # CSR pattern: observation rows (3 point + k parameter columns), prior rows (1), GCP rows (3)
    nc = 3 + k
    obs_cols = np.concatenate([3 * po[:, None] + np.arange(3), 3 * n + k * im[:, None] + np.arange(k)], axis=1)
    obs_cols = np.repeat(obs_cols[:, None, :], 2, axis=1).reshape(-1)
    pri_cols = 3 * n + pri
    gcp_cols = np.repeat((3 * g[:, None] + np.arange(3))[:, None, :], 3, axis=1).reshape(-1)
    indices = np.concatenate([obs_cols, pri_cols, gcp_cols])
    nrow = 2 * K + pri.size + 3 * g.size
    indptr = np.concatenate([np.arange(0, 2 * K * nc + 1, nc),
                             2 * K * nc + np.arange(1, pri.size + 1),
                             2 * K * nc + pri.size + np.arange(3, 9 * g.size + 1, 3)])
    cache = {}

    def lin(x):
        key = x.tobytes()
        if cache.get("key") != key:
            P = x[:3 * n].reshape(n, 3)
            a = x[3 * n:].reshape(M, k)
            res, Jp, Ja = linearize_rpc_observations(models, form, frame, P, a, po, im, col, rowpx)
            f = np.concatenate([(res * w[:, None]).ravel(), (wa * x[3 * n:])[pri],
                                np.einsum("gij,gj->gi", Lt, P[g] - x_gcp).ravel()])
            Jobs = np.concatenate([Jp, Ja], axis=2) * w[:, None, None]  # (K, 2, 3 + k)
            data = np.concatenate([Jobs.ravel(), wa[pri], Lt.ravel()])
            cache.update(key=key, f=f, J=scipy.sparse.csr_matrix((data, indices, indptr), shape=(nrow, x.size)))
        return cache

    t0 = time.perf_counter()
    dense = tr_solver == "exact"
    sol = least_squares(lambda x: lin(x)["f"], x0, jac=lambda x: lin(x)["J"].toarray() if dense else lin(x)["J"],
                        method="trf", tr_solver=tr_solver, **lsq_kwargs)
    seconds = time.perf_counter() - t0
    return {"points_enu_m": sol.x[:3 * n].reshape(n, 3), "point_index": pidx, "params_px": sol.x[3 * n:].reshape(M, k),
            "cost": float(sol.cost), "seconds": seconds, "nfev": int(sol.nfev), "njev": int(sol.njev or 0),
            "status": int(sol.status), "message": str(sol.message), "jac": sol.jac}


# ------------------------------------------------------------------ benchmark
def _rss_reset() -> bool:
    """Reset the resident-set high-water mark (Linux >= 4.0); False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _rss_peak_mb() -> float:
    """Peak resident set of this process, MB (VmHWM; else getrusage's ru_maxrss)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


LSQ_TIGHT = {"ftol": 1e-12, "xtol": 1e-12, "gtol": 1e-12,
             "tr_options": {"regularize": False, "atol": 1e-10, "btol": 1e-10}}
"""least_squares settings that reach the Gauss-Newton optimum (tight outer tolerances, LSMR solved to 1e-10,
no extra regularisation of the trust-region subproblem); at scipy's defaults it stops short (see `--lsq-default`)."""


def run(n_images=50, n_points=50_000, n_gcp=200, sigma_px=0.5, seed=0, lsq=True, lsq_default=False, gtsam=True,
        lsq_max_nfev=60, numba_threads=1):
    """Simulate the block, time the Schur backend and least_squares (and GTSAM); return a dict of numbers.

    ``numba_threads`` (None: numba's default) is set for the whole run: the
    linearisation calls the compiled RPC kernel once per image (3,000
    observations), where a parallel launch costs more than it saves, and far
    more on a loaded 2-core machine (measured: 50 calls of 3,000 points took
    0.37 s with 2 threads and 0.009 s with 1 while other jobs ran).
    """
    import numba
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    blk = simulate_block(n_images, n_points, n_gcp, rng, sigma_px=sigma_px)
    M = n_images
    res = {"n_images": M, "n_points": n_points, "n_gcp": n_gcp, "n_obs": int(blk.obs.point.size),
           "sigma_px": sigma_px, "seed": seed, "form": "affine", "base_models": list(BASE_MODELS),
           "simulate_s": time.perf_counter() - t0}
    kw = {"form": "affine", "prior_sigmas_px": blk.prior_sigmas_px}
    old_threads = numba.get_num_threads()
    if numba_threads is not None:
        numba.set_num_threads(int(numba_threads))
    res["numba_threads"] = numba.get_num_threads()
    try:
        _timed_runs(res, blk, kw, seed, sigma_px, lsq, lsq_default, gtsam, lsq_max_nfev, threadpool_limits)
    finally:
        numba.set_num_threads(old_threads)
    return res


def _timed_runs(res, blk, kw, seed, sigma_px, lsq, lsq_default, gtsam, lsq_max_nfev, threadpool_limits):
    from estimation.block_backends import adjust_rpc_block, initial_block_points

    M = res["n_images"]
    with threadpool_limits(limits=1, user_api="blas"):
        # warm-up (numba kernels compiled, caches filled) on a few points
        small = simulate_block(min(M, 4), 60, 10, np.random.default_rng(seed + 1), sigma_px=sigma_px)
        adjust_rpc_block(small.models, small.points, small.obs, form="affine", prior_sigmas_px=small.prior_sigmas_px)
        reset = _rss_reset()  # else the peak below is the process maximum so far
        rss_before = _rss_now_mb()
        t0 = time.perf_counter()
        P0 = initial_block_points(blk.models, blk.points, blk.obs)
        t_init = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = adjust_rpc_block(blk.models, blk.points, blk.obs, initial_points_enu_m=P0, covariances="all", **kw)
        t_adj = time.perf_counter() - t0
        peak_mb = _rss_peak_mb()
        res.update(init_s=t_init, adjust_s=t_adj - r.covariance_s, covariance_s=r.covariance_s,
                   total_s=t_init + t_adj, iterations=r.iterations, converged=r.converged, message=r.message,
                   iteration_s=list(r.iteration_s), s_per_iteration=float(np.mean(r.iteration_s)),
                   cost=r.cost, variance_factor=r.variance_factor, rss_before_mb=rss_before, rss_peak_mb=peak_mb,
                   rss_peak_is_process_max=not reset)
        tracemalloc.start()
        adjust_rpc_block(blk.models, blk.points, blk.obs, initial_points_enu_m=P0, covariances="all", **kw)
        res["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        sa = np.sqrt(np.diag(r.cov_params_px2)).reshape(r.params_px.shape)
        sp = np.sqrt(np.einsum("nii->ni", r.cov_points_enu_m2))
        runs = []
        if lsq:
            runs.append(("lsq", dict(LSQ_TIGHT, max_nfev=lsq_max_nfev)))
        if lsq_default:
            runs.append(("lsq_default", {}))
        for name, opts in runs:
            lr = least_squares_block(blk.models, blk.points, blk.obs, frame=r.frame, initial_points_enu_m=P0,
                                     **kw, **opts)
            res.update({f"{name}_s": lr["seconds"], f"{name}_nfev": lr["nfev"], f"{name}_njev": lr["njev"],
                        f"{name}_status": lr["status"], f"{name}_cost_diff": lr["cost"] - r.cost,
                        f"{name}_max_param_diff_sigma": float(np.abs((lr["params_px"] - r.params_px) / sa).max()),
                        f"{name}_max_point_diff_sigma": float(np.abs((lr["points_enu_m"] - r.points_enu_m) / sp).max()),
                        f"{name}_ratio": lr["seconds"] / res["total_s"]})
        if gtsam:
            t0 = time.perf_counter()
            g = adjust_rpc_block(blk.models, blk.points, blk.obs, initial_points_enu_m=P0, covariances="params",
                                 backend="gtsam", **kw)
            res.update(gtsam_s=time.perf_counter() - t0, gtsam_s_per_iteration=float(np.mean(g.iteration_s)),
                       gtsam_covariance_s=g.covariance_s, gtsam_iterations=g.iterations,
                       gtsam_max_param_diff_rel=float(np.abs(g.params_px - r.params_px).max()
                                                      / np.abs(r.params_px).max()),
                       gtsam_cov_params_diff_rel=float(np.abs(g.cov_params_px2 - r.cov_params_px2).max()
                                                       / np.abs(r.cov_params_px2).max()))
    # accuracy against the truth
    d = (r.params_px - blk.params_true_px).reshape(-1)
    res["param_nees"] = float(d @ np.linalg.solve(r.cov_params_px2, d))
    res["param_nees_dof"] = int(d.size)
    truth = r.frame.geodetic2enu(blk.lon_deg, blk.lat_deg, blk.h_m)[r.point_index]
    e = r.points_enu_m - truth
    res["point_nees_mean"] = float(np.mean(np.einsum("ni,nij,nj->n", e, np.linalg.inv(r.cov_points_enu_m2), e)))
    res["point_rmse_enu_m"] = np.sqrt(np.mean(e**2, axis=0)).tolist()
    res["point_sigma_enu_m_median"] = np.median(sp, axis=0).tolist()
    return res


def _rss_now_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def format_table(res) -> str:
    M, n, K = res["n_images"], res["n_points"], res["n_obs"]
    lines = [
        f"RPC block adjustment, affine compensation: {M} images (translated calanques tri-stereo), {n:,} tie points "
        f"+ {res['n_gcp']} GCPs, {K:,} observations, sigma {res['sigma_px']} px, seed {res['seed']}; BLAS 1 thread, "
        f"numba {res['numba_threads']} thread(s)",
        "",
        "| step | seconds |",
        "|---|---|",
        f"| first estimates of the tie points | {res['init_s']:.2f} |",
        f"| Schur adjustment: {res['iterations']} iterations ({res['s_per_iteration']:.2f} s each: "
        f"{', '.join(f'{t:.2f}' for t in res['iteration_s'])}) | {res['adjust_s']:.2f} |",
        f"| all covariances (joint {M * 6}x{M * 6} parameters + {n + res['n_gcp']:,} point 3x3) | "
        f"{res['covariance_s']:.2f} |",
        f"| **total** | **{res['total_s']:.2f}** |",
        "",
        f"Peak resident memory {res['rss_peak_mb']:.0f} MB "
        f"({'process maximum' if res['rss_peak_is_process_max'] else 'during the adjustment'}; "
        f"{res['rss_before_mb']:.0f} MB before), tracemalloc peak {res['tracemalloc_peak_mb']:.0f} MB. "
        f"Converged: {res['converged']} ({res['message']}); variance factor {res['variance_factor']:.4f}.",
        f"Against the truth: parameter NEES {res['param_nees']:.1f} (chi2({res['param_nees_dof']})), point NEES mean "
        f"{res['point_nees_mean']:.3f} (3), point RMSE E/N/U "
        f"{', '.join(f'{v:.3f}' for v in res['point_rmse_enu_m'])} m "
        f"(median sigma {', '.join(f'{v:.3f}' for v in res['point_sigma_enu_m_median'])} m).",
    ]
    rows = []
    for name, label in (("lsq", "least_squares trf/lsmr, tight (reaches the optimum)"),
                        ("lsq_default", "least_squares trf/lsmr, default tolerances")):
        if f"{name}_s" in res:
            rows.append(f"| {label} | {res[f'{name}_s']:.1f} | {res[f'{name}_nfev']} | {res[f'{name}_ratio']:.1f}x | "
                        f"{res[f'{name}_cost_diff']:.2e} | {res[f'{name}_max_param_diff_sigma']:.1e} | "
                        f"{res[f'{name}_max_point_diff_sigma']:.1e} |")
    if "gtsam_s" in res:
        rows.append(f"| GTSAM backend (parameter covariance only) | {res['gtsam_s']:.1f} | {res['gtsam_iterations']} | "
                    f"{res['gtsam_s'] / res['total_s']:.1f}x | - | rel {res['gtsam_max_param_diff_rel']:.1e} | "
                    f"cov rel {res['gtsam_cov_params_diff_rel']:.1e} |")
    if rows:
        lines += ["", "| baseline (same process) | seconds | evaluations / iterations | Schur total is faster by | "
                      "cost - Schur cost | max parameter difference (sigmas) | max point difference (sigmas) |",
                  "|---|---|---|---|---|---|---|"] + rows
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-images", type=count, default=50, help="images (default 50)")
    p.add_argument("--n-points", type=count, default=50_000, help="tie points, 3 observations each (default 50,000)")
    p.add_argument("--n-gcp", type=count, default=200, help="GCPs, sigma 0.3 m per axis (default 200)")
    p.add_argument("--sigma-px", type=positive, default=0.5, help="image noise, pixels (default 0.5)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--quick", action="store_true", help="a small block (6 images, 2,000 points, 30 GCPs)")
    p.add_argument("--no-lsq", action="store_true", help="skip scipy least_squares")
    p.add_argument("--lsq-default", action="store_true",
                   help="also run least_squares at its default tolerances (minutes on the full block)")
    p.add_argument("--no-gtsam", action="store_true", help="skip the GTSAM backend")
    p.add_argument("--numba-threads", type=count, default=1,
                   help="numba threads for the compiled RPC kernels during the run (default 1; 0 = numba's default)")
    p.add_argument("--out", help="folder for bench_triangulation.json and .md")
    a = p.parse_args(argv)
    if a.quick:
        a.n_images, a.n_points, a.n_gcp = 6, 2000, 30
    print(f"seed {a.seed}")
    res = run(a.n_images, a.n_points, a.n_gcp, a.sigma_px, a.seed, lsq=not a.no_lsq, lsq_default=a.lsq_default,
              gtsam=not a.no_gtsam, numba_threads=a.numba_threads or None)
    table = format_table(res)
    print(table)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_triangulation.json").write_text(json.dumps(res, indent=1))
        (out / "bench_triangulation.md").write_text(table + "\n")
    return res


if __name__ == "__main__":
    main()
