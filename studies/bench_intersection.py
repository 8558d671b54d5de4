"""Benchmark: space intersection of a million stereo points with covariances.

Question: how long does `estimation.intersect` (batch solver) take for
1,000,000 two-ray points with full covariances, and how does it compare per
point with (a) the package's GTSAM path and (b) `scipy.optimize.least_squares`
run point by point?

Setup: the Pleiades-1A calanques images 1 and 3 (same pass, about 13 degrees
of convergence), points drawn over their common footprint (`studies.scenes`),
Gaussian noise of 0.5 px. The batch solver runs on all ``--n`` points; GTSAM
and least_squares on ``--n-sub`` of them, and their time per point is scaled.
least_squares solves each point from the same first guess, with the analytic
Jacobian, default tolerances, and its covariance from the returned Jacobian
(inv(J'J)). BLAS is pinned to one thread (threadpoolctl); the compiled RPC
kernels use numba's threads (2 on this machine).

Chunking (issue 15, ``--n-large N``): `intersect` on N points in one call,
which works through them in chunks of `estimation.intersection.CHUNK_POINTS`,
against the previous behaviour (one pass over all points,
``chunk_points=N``) and against a Python loop of one-pass calls on
``--loop-chunk``-point slices (the workaround the issue measured: one pass on
10 million points was 1.8x slower than the loop over 250,000-point chunks),
in turn, ``--large-repeat`` times, the best of each kept.
The N points repeat the ``--n`` simulated points (tiling keeps the scene
build short; every point is still solved). The three results must be
identical. Wall and process CPU (user, system) seconds and the load average
are recorded: on a shared machine the wall time varies with the other jobs.

Run: ``python -m studies.bench_intersection [--out DIR] [--n-large 10000000]`` or ``pytest -m bench -s``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np
from .study_args import count, count0, positive, seed

RPC_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc"
PAIR = ("s2p_phr1a_calanques1_RPC.XML", "s2p_phr1a_calanques3_RPC.XML")


def _lsq_point_by_point(models, col, row, sigma_px, lon0, lat0, h0):
    """scipy least_squares on each point: unknowns are metres east/north/up of the first guess."""
    from scipy.optimize import least_squares

    from factors import metres_per_degree

    out = np.empty((col.shape[0], 3))
    covs = np.empty((col.shape[0], 3, 3))
    for i in range(col.shape[0]):
        m_lon, m_lat = metres_per_degree(lat0[i], h0[i])
        scale = np.array([1.0 / m_lon, 1.0 / m_lat, 1.0])

        def geo(x, i=i, scale=scale):
            return lon0[i] + x[0] * scale[0], lat0[i] + x[1] * scale[1], h0[i] + x[2]

        def fun(x, i=i):
            lo, la, hh = geo(x)
            r = []
            for m, model in enumerate(models):
                c, rr = model.project(lo, la, hh)
                r += [(c - col[i, m]) / sigma_px, (rr - row[i, m]) / sigma_px]
            return np.array(r)

        def jac(x, scale=scale):
            lo, la, hh = geo(x)
            return np.concatenate([model.project_jacobian(lo, la, hh)[2] * scale for model in models]) / sigma_px

        sol = least_squares(fun, np.zeros(3), jac=jac, method="trf")
        out[i] = geo(sol.x)
        covs[i] = np.linalg.inv(sol.jac.T @ sol.jac)
    return out, covs


def run(n=1_000_000, n_sub=300, sigma_px=0.5, seed=0):
    """Time the three paths; returns a dict of seconds, per-point times and ratios."""
    from threadpoolctl import threadpool_limits

    from estimation import intersect
    from estimation.intersection import _initial_guess, _prepare
    from factors import metres_per_degree, read_rpc
    from studies.scenes import rpc_scene

    models = [read_rpc(RPC_DIR / f) for f in PAIR]
    rng = np.random.default_rng(seed)
    scene = rpc_scene(models, n, rng)
    col, row = scene.noisy(sigma_px, rng)
    intersect(models, col[:10], row[:10], sigma_px=sigma_px)  # compile and warm up
    res = {"n": n, "n_sub": n_sub, "sigma_px": sigma_px, "images": list(PAIR)}
    with threadpool_limits(limits=1, user_api="blas"):
        t0 = time.perf_counter()
        rb = intersect(models, col, row, sigma_px=sigma_px)
        res["batch_s"] = time.perf_counter() - t0
        sub = slice(0, n_sub)
        t0 = time.perf_counter()
        rg = intersect(models, col[sub], row[sub], sigma_px=sigma_px, solver="gtsam")
        res["gtsam_sub_s"] = time.perf_counter() - t0
        p = _prepare(models, col[sub], row[sub], sigma_px, None)
        lon0, lat0, h0, _ = _initial_guess(p, None, np.arange(n_sub))
        t0 = time.perf_counter()
        x_lsq, _ = _lsq_point_by_point(models, col[sub], row[sub], sigma_px, lon0, lat0, h0)
        res["lsq_sub_s"] = time.perf_counter() - t0
    m_lon, m_lat = metres_per_degree(scene.lat_deg, scene.h_m)
    e = np.stack([(rb.lon_deg - scene.lon_deg) * m_lon, (rb.lat_deg - scene.lat_deg) * m_lat, rb.h_m - scene.h_m], -1)
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(rb.cov_enu_m2), e)
    d_lsq = np.stack([(x_lsq[:, 0] - rb.lon_deg[sub]) * m_lon[sub], (x_lsq[:, 1] - rb.lat_deg[sub]) * m_lat[sub],
                      x_lsq[:, 2] - rb.h_m[sub]], -1)
    d_g = np.stack([(rg.lon_deg - rb.lon_deg[sub]) * m_lon[sub], (rg.lat_deg - rb.lat_deg[sub]) * m_lat[sub],
                    rg.h_m - rb.h_m[sub]], -1)
    res.update(
        batch_us_per_point=1e6 * res["batch_s"] / n,
        gtsam_us_per_point=1e6 * res["gtsam_sub_s"] / n_sub,
        lsq_us_per_point=1e6 * res["lsq_sub_s"] / n_sub,
        nees_mean=float(nees.mean()),
        sigma_enu_m_median=np.median(rb.sigma_enu_m, axis=0).tolist(),
        max_iterations=int(rb.iterations.max()),
        gtsam_max_diff_m=float(np.abs(d_g).max()),
        lsq_max_diff_m=float(np.abs(d_lsq).max()),
    )
    res["ratio_vs_gtsam"] = res["gtsam_us_per_point"] / res["batch_us_per_point"]
    res["ratio_vs_lsq"] = res["lsq_us_per_point"] / res["batch_us_per_point"]
    return res


def _timed(fn):
    """(result, wall s, user s, system s) of ``fn()``; CPU times of this process, all threads."""
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    return out, wall, r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime


def run_chunking(n_large=10_000_000, n=1_000_000, loop_chunk=250_000, sigma_px=0.5, seed=0, repeat=1):
    """One `intersect` call on ``n_large`` points (chunked inside) vs one unchunked pass vs a loop.

    The loop calls `intersect` on ``loop_chunk``-point slices, each in one pass
    (``chunk_points=loop_chunk``), as the issue measured it. The three run in
    turn ``repeat`` times; the best of each is kept.

    Returns a dict with ``{one_call,unchunked,loop}_{wall,user,sys}_s`` (the
    fastest repeat by wall time), the ratios ``unchunked_over_one_call`` and
    ``loop_over_one_call`` (wall), the load averages, and ``identical``
    (estimates, covariances and status bit for bit equal).
    """
    from threadpoolctl import threadpool_limits

    from estimation import intersect
    from estimation.intersection import CHUNK_POINTS
    from factors import read_rpc
    from studies.scenes import rpc_scene

    models = [read_rpc(RPC_DIR / f) for f in PAIR]
    rng = np.random.default_rng(seed)
    scene = rpc_scene(models, min(n, n_large), rng)
    col, row = scene.noisy(sigma_px, rng)
    reps = -(-n_large // col.shape[0])
    col, row = np.tile(col, (reps, 1))[:n_large], np.tile(row, (reps, 1))[:n_large]
    intersect(models, col[:10], row[:10], sigma_px=sigma_px)  # compile and warm up
    res = {"n_large": n_large, "n_distinct": int(min(n, n_large)), "chunk_points": CHUNK_POINTS,
           "loop_chunk": loop_chunk, "repeat": repeat, "load_before": list(os.getloadavg())}
    fields = ("lon_deg", "lat_deg", "h_m", "cov_enu_m2", "status")
    ways = {
        "one_call": lambda: intersect(models, col, row, sigma_px=sigma_px),
        "unchunked": lambda: intersect(models, col, row, sigma_px=sigma_px, chunk_points=n_large),
        "loop": lambda: [
            intersect(models, col[a:a + loop_chunk], row[a:a + loop_chunk], sigma_px=sigma_px,
                      chunk_points=loop_chunk)
            for a in range(0, n_large, loop_chunk)
        ],
    }
    ref = None
    same = True
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(repeat):
            for way, fn in ways.items():
                r, *t = _timed(fn)
                got = {f: np.concatenate([getattr(q, f) for q in r]) if way == "loop" else getattr(r, f)
                       for f in fields}
                del r
                if ref is None:
                    ref = got
                else:
                    same &= all(np.array_equal(got[f], ref[f], equal_nan=True) for f in fields)
                del got
                if t[0] < res.get(f"{way}_wall_s", np.inf):
                    res.update(zip((f"{way}_wall_s", f"{way}_user_s", f"{way}_sys_s"), t))
    res["load_after"] = list(os.getloadavg())
    res["identical"] = bool(same)
    res["unchunked_over_one_call"] = res["unchunked_wall_s"] / res["one_call_wall_s"]
    res["loop_over_one_call"] = res["loop_wall_s"] / res["one_call_wall_s"]
    return res


def format_chunking(res) -> str:
    la, lb = res["load_before"], res["load_after"]
    rows = [
        ("one call (chunks of {:,} inside)".format(res["chunk_points"]), "one_call"),
        ("one call, one pass (previous behaviour)", "unchunked"),
        ("loop of one-pass calls on {:,}-point slices".format(res["loop_chunk"]), "loop"),
    ]
    lines = [
        f"Intersection of {res['n_large']:,} two-ray points ({res['n_distinct']:,} distinct, tiled), "
        f"best of {res['repeat']}; "
        f"load average {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} before, {lb[0]:.2f} / {lb[1]:.2f} / {lb[2]:.2f} "
        f"after; results identical: {res['identical']}",
        "| how | wall s | user s | system s | wall / one call |",
        "|---|---|---|---|---|",
    ]
    for label, k in rows:
        lines.append(f"| {label} | {res[f'{k}_wall_s']:.1f} | {res[f'{k}_user_s']:.1f} | {res[f'{k}_sys_s']:.1f} | "
                     f"{res[f'{k}_wall_s'] / res['one_call_wall_s']:.2f} |")
    return "\n".join(lines)


def format_table(res) -> str:
    return "\n".join([
        f"Intersection of {res['n']:,} two-ray points with covariances ({res['images'][0]} + {res['images'][1]}, "
        f"sigma {res['sigma_px']} px); GTSAM and least_squares on {res['n_sub']} points, scaled; BLAS 1 thread",
        "| solver | seconds (points) | microseconds per point | batch is faster by | max difference from batch |",
        "|---|---|---|---|---|",
        f"| batch Gauss-Newton | {res['batch_s']:.2f} ({res['n']:,}) | {res['batch_us_per_point']:.2f} | 1 | 0 |",
        f"| GTSAM graph + Marginals | {res['gtsam_sub_s']:.2f} ({res['n_sub']}) | {res['gtsam_us_per_point']:.1f} | "
        f"{res['ratio_vs_gtsam']:.0f}x | {res['gtsam_max_diff_m']:.1e} m |",
        f"| scipy least_squares per point | {res['lsq_sub_s']:.2f} ({res['n_sub']}) | {res['lsq_us_per_point']:.1f} | "
        f"{res['ratio_vs_lsq']:.0f}x | {res['lsq_max_diff_m']:.1e} m |",
        f"NEES mean {res['nees_mean']:.3f} (chi2(3): 3), median sigmas E/N/U "
        f"{', '.join(f'{s:.3f}' for s in res['sigma_enu_m_median'])} m, max iterations {res['max_iterations']}",
    ])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=count, default=1_000_000, help="points for the batch solver (default 1e6)")
    p.add_argument("--n-sub", type=count, default=300, help="points for GTSAM and least_squares (default 300)")
    p.add_argument("--sigma-px", type=positive, default=0.5, help="measurement noise, pixels (default 0.5)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--n-large", type=count0, default=0,
                   help="also time one call on this many points against one pass and a loop (default 0: skip)")
    p.add_argument("--loop-chunk", type=count, default=250_000, help="slice size of the loop (default 250,000)")
    p.add_argument("--large-repeat", type=count, default=1, help="repeats of the --n-large timings, best kept (default 1)")
    p.add_argument("--out", help="folder for bench_intersection.json and .md")
    a = p.parse_args(argv)
    print(f"seed {a.seed}")
    res = run(a.n, a.n_sub, a.sigma_px, a.seed)
    table = format_table(res)
    if a.n_large:
        res["chunking"] = run_chunking(a.n_large, a.n, a.loop_chunk, a.sigma_px, a.seed, a.large_repeat)
        table += "\n\n" + format_chunking(res["chunking"])
    print(table)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_intersection.json").write_text(json.dumps(res, indent=1))
        (out / "bench_intersection.md").write_text(table + "\n")
    return res


if __name__ == "__main__":
    main()
