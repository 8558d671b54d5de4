"""Benchmark: the satellite rigorous models' fast paths against the old ones (issue 15).

Questions: how long do the 23 corrections of a DigitalGlobe ephemeris model
take to estimate from 2,000 ground control points (`adjust_corrections`),
how much faster is the compiled projection than the numpy one, and how long
does the Keplerian orbit resection (`resect_orbit`) take, each new against
old in the same process?

Setup
-----
* Ephemeris: the WorldView-1 ISD ``rpcm_wv01_2017.xml`` (tests/data/rpc),
  true corrections drawn from `DEFAULT_SIGMAS` (seeded), control points at
  uniform pixels over the image and heights in [-200, 600] m, localised
  through the true model, pixels with 0.5 px noise; the adjustment starts
  from zero corrections with the default prior. New: ``path="batch"`` (one
  batched projection with Jacobians per evaluation, numpy solve); old:
  ``path="graph"`` (one GTSAM CustomFactor per control point), timed as it
  stands (its callbacks project with the compiled kernels) and as it was
  (``engine="numpy"`` inside the callbacks). The graph path is run with
  ``--n-graph`` points (``--n-graph-numpy`` as it was) and extrapolated
  linearly to ``--n-gcp`` (its cost is per factor); both paths are also compared on the same ``--n-graph`` points
  (largest difference of the corrections in posterior sigmas, of the
  covariances relative).
* Projection: ``--n-project`` points over the image, `EphemerisModel.project`
  (default start, the image centre) with ``engine="compiled"`` (numba,
  serial: one thread) against ``engine="numpy"``, and the same for
  `project_jacobians`.
* Orbit: the SPOT-like scene of `studies.orbit_scenes` (20 deg view),
  ``--n-orbit`` control points, truth drawn from the prior, 0.5 px noise,
  all 26 parameters with priors; fixed points (both paths at the same size)
  and points with 1 m^2 covariances (new at ``--n-orbit`` points, old at
  ``--n-orbit-graph`` points, extrapolated linearly; a lower bound, since
  GTSAM's copy of the Values into every callback makes the graph path grow
  as points squared).

BLAS is pinned to one thread (threadpoolctl) and numba runs one thread.
Times are wall-clock seconds, best of ``--repeat``, with the CPU time of the
same run; the machine's load average is printed before and after (the
numbers are only comparable at similar load).

Run: ``python -m studies.bench_satellite [--out DIR]`` or ``pytest -m bench -s``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import time
from pathlib import Path

import numpy as np
from .study_args import count, seed

ISD = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc" / "rpcm_wv01_2017.xml"


def _timed(fn, repeat):
    """(best wall seconds, CPU seconds of that run, result)."""
    best = (np.inf, np.inf)
    out = None
    for _ in range(max(1, int(repeat))):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        w, c = time.perf_counter() - w0, time.process_time() - c0
        if w < best[0]:
            best = (w, c)
    return best[0], best[1], out


def _load():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        return [float("nan")] * 3


@contextlib.contextmanager
def _numpy_projection():
    """`EphemerisModel.project_ecef` and `project_ecef_jacobians` default to ``engine="numpy"`` inside: the
    graph path exactly as it was before the compiled kernels (its callbacks project through these)."""
    from factors.ephemeris import EphemerisModel

    saved = EphemerisModel.project_ecef, EphemerisModel.project_ecef_jacobians
    EphemerisModel.project_ecef = functools.partialmethod(saved[0], engine="numpy")
    EphemerisModel.project_ecef_jacobians = functools.partialmethod(saved[1], engine="numpy")
    try:
        yield
    finally:
        EphemerisModel.project_ecef, EphemerisModel.project_ecef_jacobians = saved


def _ephemeris_scene(n, seed):
    from factors.dg_isd import read_dg_isd
    from factors.ephemeris import default_sigma_vector
    from factors.geodesy import LocalFrame

    model = read_dg_isd(ISD)
    sd = model.support
    lon, lat = model.localize(sd.centre_col, sd.centre_row, 80.0)
    frame = LocalFrame(float(lon), float(lat), 80.0)
    rng = np.random.default_rng(seed)
    truth = model.with_corrections(rng.normal(0.0, default_sigma_vector()))
    c = rng.uniform(0.0, sd.n_cols - 1.0, n)
    r = rng.uniform(0.0, sd.n_rows - 1.0, n)
    h = rng.uniform(-200.0, 600.0, n)
    lo, la = truth.localize(c, r, h)
    pts = frame.geodetic2enu(lo, la, h)
    z = np.column_stack([c, r]) + rng.normal(0.0, 0.5, (n, 2))
    return model, truth, frame, pts, z, (lo, la, h)


def _agreement(new_x, old_x, old_cov, new_cov):
    sd = np.sqrt(np.diag(old_cov))
    return (float(np.max(np.abs(new_x - old_x) / sd)),
            float(np.max(np.abs(new_cov - old_cov)) / np.abs(old_cov).max()))


def run(n_gcp=2000, n_graph=200, n_project=2000, n_orbit=200, n_orbit_graph=16, repeat=3, seed=0, n_graph_numpy=50):
    """Time both paths of each task; returns a dict of seconds, ratios and agreements."""
    import numba
    from threadpoolctl import threadpool_limits

    from factors.ephemeris_factor import adjust_corrections
    from factors.orbit_factor import DEFAULT_SIGMAS, resect_orbit
    from studies.orbit_scenes import draw_from_prior, orbit_scene

    res = {"n_gcp": n_gcp, "n_graph": n_graph, "n_graph_numpy": n_graph_numpy, "n_project": n_project,
           "n_orbit": n_orbit,
           "n_orbit_graph": n_orbit_graph, "repeat": repeat, "seed": seed, "cpus": os.cpu_count(),
           "load_before": _load()}
    saved = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        with threadpool_limits(limits=1, user_api="blas"):
            model, truth, frame, pts, z, (lo, la, h) = _ephemeris_scene(
                max(n_gcp, n_project, n_graph, n_graph_numpy), seed)
            truth.project(lo[:4], la[:4], h[:4])  # compile (or load the cache) outside the timings
            truth.project_jacobians(lo[:4], la[:4], h[:4])
            # --- adjust_corrections
            w, c, new = _timed(lambda: adjust_corrections(model, frame, pts[:n_gcp], z[:n_gcp], 0.5), repeat)
            res.update(adjust_batch_s=w, adjust_batch_cpu_s=c, adjust_batch_iterations=new.iterations)
            w, c, old = _timed(lambda: adjust_corrections(model, frame, pts[:n_graph], z[:n_graph], 0.5,
                                                          path="graph"), 1)
            res.update(adjust_graph_s_at_n_graph=w, adjust_graph_cpu_s_at_n_graph=c,
                       adjust_graph_s_extrapolated=w * n_gcp / n_graph, adjust_graph_iterations=old.iterations)
            Q = slice(0, n_graph_numpy)
            with _numpy_projection():
                w, c, older = _timed(lambda: adjust_corrections(model, frame, pts[Q], z[Q], 0.5, path="graph"), 1)
            res.update(adjust_graph_numpy_s_at_n=w, adjust_graph_numpy_s_extrapolated=w * n_gcp / n_graph_numpy,
                       adjust_speedup_vs_original=w * n_gcp / n_graph_numpy / res["adjust_batch_s"])
            small_q = adjust_corrections(model, frame, pts[Q], z[Q], 0.5)
            res["adjust_max_diff_sigmas_vs_original"] = _agreement(small_q.corrections, older.corrections,
                                                                   older.covariance, small_q.covariance)[0]
            small = adjust_corrections(model, frame, pts[:n_graph], z[:n_graph], 0.5)
            res["adjust_speedup"] = res["adjust_graph_s_extrapolated"] / res["adjust_batch_s"]
            d_x, d_cov = _agreement(small.corrections, old.corrections, old.covariance, small.covariance)
            res.update(adjust_max_diff_sigmas=d_x, adjust_max_cov_rel_diff=d_cov)
            # --- projection per point
            P = slice(0, n_project)
            for eng in ("compiled", "numpy"):
                w, c, _ = _timed(lambda e=eng: truth.project(lo[P], la[P], h[P], engine=e), repeat)
                res[f"project_{eng}_us"] = 1e6 * w / n_project
                res[f"project_{eng}_cpu_us"] = 1e6 * c / n_project
                w, c, _ = _timed(lambda e=eng: truth.project_jacobians(lo[P], la[P], h[P], engine=e), repeat)
                res[f"project_jacobians_{eng}_us"] = 1e6 * w / n_project
            a = truth.project(lo[P], la[P], h[P])
            b = truth.project(lo[P], la[P], h[P], engine="numpy")
            res["project_max_diff_px"] = float(max(np.abs(a[0] - b[0]).max(), np.abs(a[1] - b[1]).max()))
            res["project_speedup"] = res["project_numpy_us"] / res["project_compiled_us"]
            res["project_jacobians_speedup"] = res["project_jacobians_numpy_us"] / res["project_jacobians_compiled_us"]
            # --- orbit resection
            rng = np.random.default_rng(seed + 1)
            sc = orbit_scene(rng, max(n_orbit, n_orbit_graph), (20.0,))
            m0 = sc.models[0]
            otruth = draw_from_prior(m0, DEFAULT_SIGMAS, rng)
            oc, orow = otruth.project_ecef(sc.points_ecef)
            om = np.column_stack([oc, orow]) + 0.5 * rng.standard_normal((oc.size, 2))
            N = slice(0, n_orbit)
            w, c, onew = _timed(lambda: resect_orbit(m0, sc.frame, sc.points_enu_m[N], om[N], sigma_px=0.5), repeat)
            res.update(orbit_fixed_batch_s=w, orbit_fixed_batch_cpu_s=c)
            w, c, oold = _timed(lambda: resect_orbit(m0, sc.frame, sc.points_enu_m[N], om[N], sigma_px=0.5,
                                                     path="graph"), 1)
            res.update(orbit_fixed_graph_s=w, orbit_fixed_graph_cpu_s=c,
                       orbit_fixed_speedup=w / res["orbit_fixed_batch_s"])
            res["orbit_fixed_max_diff_sigmas"], res["orbit_fixed_max_cov_rel_diff"] = _agreement(
                onew.z, oold.z, oold.cov_z, onew.cov_z)
            cov = np.eye(3)
            w, c, _ = _timed(lambda: resect_orbit(m0, sc.frame, sc.points_enu_m[N], om[N], sigma_px=0.5,
                                                  points_cov_m2=cov), repeat)
            res.update(orbit_cov_batch_s=w, orbit_cov_batch_cpu_s=c)
            G = slice(0, n_orbit_graph)
            w, c, gold = _timed(lambda: resect_orbit(m0, sc.frame, sc.points_enu_m[G], om[G], sigma_px=0.5,
                                                     points_cov_m2=cov, path="graph"), 1)
            res.update(orbit_cov_graph_s_at_n_graph=w, orbit_cov_graph_cpu_s_at_n_graph=c,
                       orbit_cov_graph_s_extrapolated=w * n_orbit / n_orbit_graph)
            res["orbit_cov_speedup_lower_bound"] = res["orbit_cov_graph_s_extrapolated"] / res["orbit_cov_batch_s"]
            gnew = resect_orbit(m0, sc.frame, sc.points_enu_m[G], om[G], sigma_px=0.5, points_cov_m2=cov)
            res["orbit_cov_max_diff_sigmas"], res["orbit_cov_max_cov_rel_diff"] = _agreement(
                gnew.z, gold.z, gold.cov_z, gnew.cov_z)
    finally:
        numba.set_num_threads(saved)
    res["load_after"] = _load()
    return res


def format_table(res) -> str:
    r = res
    lines = [
        f"Satellite rigorous models, new vs old in one process (BLAS and numba one thread; wall seconds, best of "
        f"{r['repeat']}, CPU seconds in brackets; {r['cpus']} CPUs, load average {r['load_before']} before, "
        f"{r['load_after']} after)",
        "| task | new | old | speed-up | agreement |",
        "|---|---|---|---|---|",
        f"| ephemeris `adjust_corrections`, {r['n_gcp']:,} GCPs, 23 corrections | batch {r['adjust_batch_s']:.3f} s "
        f"({r['adjust_batch_cpu_s']:.3f}), {r['adjust_batch_iterations']} it. | graph "
        f"{r['adjust_graph_s_extrapolated']:.1f} s (measured {r['adjust_graph_s_at_n_graph']:.2f} s at "
        f"{r['n_graph']:,} GCPs, x {r['n_gcp'] / r['n_graph']:.3g} linearly) | {r['adjust_speedup']:.0f}x | "
        f"at {r['n_graph']:,} GCPs: corrections {r['adjust_max_diff_sigmas']:.1e} sigma, covariance "
        f"{r['adjust_max_cov_rel_diff']:.1e} rel. |",
        f"| the same, old path as it was (numpy projection in the callbacks) | | graph "
        f"{r['adjust_graph_numpy_s_extrapolated']:.1f} s (measured {r['adjust_graph_numpy_s_at_n']:.2f} s at "
        f"{r['n_graph_numpy']:,} GCPs, x {r['n_gcp'] / r['n_graph_numpy']:.3g} linearly) | "
        f"{r['adjust_speedup_vs_original']:.0f}x | at {r['n_graph_numpy']:,} GCPs: corrections "
        f"{r['adjust_max_diff_sigmas_vs_original']:.1e} sigma |",
        f"| ephemeris `project`, per point ({r['n_project']:,} points) | compiled {r['project_compiled_us']:.2f} us "
        f"({r['project_compiled_cpu_us']:.2f}) | numpy {r['project_numpy_us']:.2f} us "
        f"({r['project_numpy_cpu_us']:.2f}) | {r['project_speedup']:.1f}x | max {r['project_max_diff_px']:.1e} px |",
        f"| ephemeris `project_jacobians`, per point | compiled {r['project_jacobians_compiled_us']:.2f} us | numpy "
        f"{r['project_jacobians_numpy_us']:.2f} us | {r['project_jacobians_speedup']:.1f}x | |",
        f"| orbit `resect_orbit`, {r['n_orbit']:,} fixed points, 26 parameters | batch "
        f"{r['orbit_fixed_batch_s']:.3f} s "
        f"({r['orbit_fixed_batch_cpu_s']:.3f}) | graph {r['orbit_fixed_graph_s']:.3f} s "
        f"({r['orbit_fixed_graph_cpu_s']:.3f}) | {r['orbit_fixed_speedup']:.1f}x | "
        f"{r['orbit_fixed_max_diff_sigmas']:.1e} sigma, cov {r['orbit_fixed_max_cov_rel_diff']:.1e} rel. |",
        f"| orbit `resect_orbit`, {r['n_orbit']:,} points with covariances | batch {r['orbit_cov_batch_s']:.3f} s "
        f"({r['orbit_cov_batch_cpu_s']:.3f}) | graph > {r['orbit_cov_graph_s_extrapolated']:.1f} s (measured "
        f"{r['orbit_cov_graph_s_at_n_graph']:.2f} s at {r['n_orbit_graph']} points, x "
        f"{r['n_orbit'] / r['n_orbit_graph']:.3g} linearly: a lower bound) | > "
        f"{r['orbit_cov_speedup_lower_bound']:.0f}x | at {r['n_orbit_graph']} points: "
        f"{r['orbit_cov_max_diff_sigmas']:.1e} sigma, cov {r['orbit_cov_max_cov_rel_diff']:.1e} rel. |",
    ]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-gcp", type=count, default=2000, help="GCPs of the batch adjustment (default 2000)")
    p.add_argument("--n-graph", type=count, default=200, help="GCPs of the timed graph adjustment (default 200)")
    p.add_argument("--n-graph-numpy", type=count, default=50,
                   help="GCPs of the timed graph adjustment with the numpy projection (default 50)")
    p.add_argument("--n-project", type=count, default=2000, help="points projected (default 2000)")
    p.add_argument("--n-orbit", type=count, default=200, help="orbit control points (default 200)")
    p.add_argument("--n-orbit-graph", type=count, default=16,
                   help="orbit points with covariances of the timed graph resection (default 16)")
    p.add_argument("--repeat", type=count, default=3, help="timing repeats of the new paths, best taken (default 3)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--out", help="folder for bench_satellite.json and bench_satellite.md")
    a = p.parse_args(argv)
    print(f"seed {a.seed}")
    res = run(a.n_gcp, a.n_graph, a.n_project, a.n_orbit, a.n_orbit_graph, a.repeat, a.seed, a.n_graph_numpy)
    table = format_table(res)
    print(table)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_satellite.json").write_text(json.dumps(res, indent=1))
        (out / "bench_satellite.md").write_text(table + "\n")
    return res


if __name__ == "__main__":
    main()
