"""Benchmark: pushbroom projection with Jacobians, compiled kernels against the numpy reference path.

Question: what does one image's projection with all Jacobians (point, the 18
quadratic EO coefficients, the 4 IO parameters) cost, for the ~3,000 points of
one image of a 50-image, 50,000-point block and for all 150,000 observations
at once, compiled (`factors._pushbroom_kernels`) against the vectorised numpy
implementation it replaced (``PushbroomCamera._reference_project_jacobians``),
in the same process on the same points?

Setup: the IKONOS-like camera of the block studies (`studies.scenes.
ikonos_like_pushbroom`, 25 deg forward, quadratic EO, 680 km, 1 m pixels,
10,000 x 10,000) with a curved, offset detector line, and points localised
from random pixels over the image at heights 0-1,000 m, so that every point is
imaged (the Newton path; the fallback is timed separately on points beyond the
first and last lines with a margin of 50 rows, the block's default). BLAS is
pinned to one thread (threadpoolctl), numba to one thread; batches of
`factors.pushbroom.PARALLEL_MIN_POINTS` or more run the threaded kernel, so the
large batch is also timed with two numba threads where numba has them. The
machine's load average is printed before and after. Times are the best of
``--repeat`` runs (ten times as many for the small batches). The largest
differences of the two paths are reported too. With some points not imaged
(the fallback case) the reference with Jacobians is the previous
`PushbroomSensor` path, which solved the batch three times (whole batch,
error, by status, Jacobians of the imaged points); the compiled one solves
once.

Run: ``python -m studies.bench_pushbroom [--out DIR]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
from .study_args import count, count0, seed

_CPU = {}  # the best CPU seconds (time.process_time, all threads) of the last `_best` call


def _best(fn, repeat):
    """Best wall-clock seconds of ``repeat`` calls and the last output; the best CPU seconds go to ``_CPU``
    (on a loaded machine the wall clock of long calls includes time slices lost to other processes)."""
    best = cpu = np.inf
    out = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    _CPU["last"] = cpu
    return best, out


def camera():
    """The block studies' IKONOS-like pushbroom (25 deg forward), with a curved detector line off the axis."""
    from studies.scenes import ikonos_like_pushbroom

    cam = ikonos_like_pushbroom(25.0)
    return dataclasses.replace(cam, io=dataclasses.replace(cam.io, y0_mm=0.02, x_offset_mm=0.3,
                                                           curvature_per_mm=2e-5))


def points(cam, n, seed, *, beyond_rows=0.0):
    """n local points imaged at random pixels (heights 0-1000 m); ``beyond_rows`` > 0: rows up to that far
    outside the first and last lines instead."""
    rng = np.random.default_rng(seed)
    col = rng.uniform(-0.5, cam.io.n_cols - 0.5, n)
    if beyond_rows > 0:
        side = rng.random(n) < 0.5
        row = np.where(side, rng.uniform(-0.5 - beyond_rows, -0.5, n),
                       rng.uniform(cam.n_rows - 0.5, cam.n_rows - 0.5 + beyond_rows, n))
    else:
        row = rng.uniform(-0.5, cam.n_rows - 0.5, n)
    return cam.localize(col, row, rng.uniform(0.0, 1000.0, n))


def _previous_by_status(cam, X, opt):
    """The previous `PushbroomSensor` path for a batch where some points are not imaged: Jacobians of the
    whole batch tried (one solve, then the error), the batch solved again with its status, and the
    Jacobians of the imaged points (a third solve). Returns the last call's outputs."""
    from factors.pushbroom import PushbroomError

    try:
        return cam._reference_project_jacobians(X, **opt)
    except PushbroomError:
        pass
    ok = cam._reference_project(X, full_output=True, **opt).status == 0
    return cam._reference_project_jacobians(X[ok], **opt)


def _differences(new, ref):
    """Largest pixel difference and largest Jacobian difference relative to its column's largest entry."""
    px = max(float(np.max(np.abs(new[0] - ref[0]))), float(np.max(np.abs(new[1] - ref[1]))))
    rel = 0.0
    for a, b in zip(new[2:], ref[2:]):
        scale = np.abs(b).max(axis=0, keepdims=True)
        rel = max(rel, float(np.max(np.abs(a - b) / np.where(scale > 0, scale, 1.0))))
    return px, rel


def _time_case(cam, tag, X, opt, rep):
    """Both paths on one point set: seconds and CPU seconds, and their largest differences."""
    res = {}
    full = {"full_output": True} if tag == "fallback" else {}

    def timed(key, fn):
        res[key + "_s"], out = _best(fn, rep)
        res[key + "_cpu_s"] = _CPU["last"]
        return out

    out_new = timed(f"{tag}_jac_new", lambda: cam.project_jacobians(X, **full, **opt))
    timed(f"{tag}_project_new", lambda: cam.project(X, **full, **opt))
    ref_proj = timed(f"{tag}_project_ref", lambda: cam._reference_project(X, full_output=True, **opt))
    if tag == "fallback":
        ok = ref_proj.status == 0
        res["fallback_imaged"] = float(ok.mean())
        out_ref = timed("fallback_jac_ref", lambda: _previous_by_status(cam, X, opt))
        out_new = (out_new.col[ok], out_new.row[ok], out_new.J_point[ok], out_new.J_eo[ok], out_new.J_io[ok],
                   out_new.J_line_period[ok])
    else:
        out_ref = timed(f"{tag}_jac_ref", lambda: cam._reference_project_jacobians(X, **opt))
    res[f"{tag}_max_diff_px"], res[f"{tag}_max_diff_jac_rel"] = _differences(out_new, out_ref)
    return res


def run(n_image=3000, n_block=150_000, n_fallback=3000, repeat=3, seed=0, margin_rows=50.0):
    """Time both paths; returns a dict of seconds, points/s, ratios, differences and the load."""
    import numba
    from threadpoolctl import threadpool_limits

    from factors.pushbroom import PARALLEL_MIN_POINTS

    cam = camera()
    res = {"n_image": n_image, "n_block": n_block, "n_fallback": n_fallback, "repeat": repeat,
           "parallel_min_points": PARALLEL_MIN_POINTS, "load_before": list(os.getloadavg())}
    X_block = points(cam, n_block, seed)
    X_image = X_block[:n_image]
    X_fb = points(cam, n_fallback, seed + 1, beyond_rows=2 * margin_rows)
    cam.project_jacobians(X_image[:10])  # compile (or load the cache)
    saved = numba.get_num_threads()
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            numba.set_num_threads(1)
            cases = [("image", X_image, {}), ("block", X_block, {}), ("fallback", X_fb, {"margin_rows": margin_rows})]
            for tag, X, opt in cases:
                rep = repeat if X.shape[0] >= PARALLEL_MIN_POINTS else 10 * repeat  # small batches: noisier
                res.update(_time_case(cam, tag, X, opt, rep))
            if numba.config.NUMBA_NUM_THREADS >= 2:
                numba.set_num_threads(2)
                res["block_jac_new_2t_s"], _ = _best(lambda: cam.project_jacobians(X_block), repeat)
                res["block_jac_new_2t_cpu_s"] = _CPU["last"]
    finally:
        numba.set_num_threads(saved)
    res["load_after"] = list(os.getloadavg())
    for tag in ("image", "block", "fallback"):
        for task in ("jac", "project"):
            res[f"{tag}_{task}_ratio"] = res[f"{tag}_{task}_ref_s"] / res[f"{tag}_{task}_new_s"]
    return res


def format_table(res) -> str:
    def load(v):
        return ", ".join(f"{x:.2f}" for x in v)

    lines = [
        (f"Pushbroom projection (IKONOS-like, quadratic EO: 18 EO + 4 IO parameters), best of {res['repeat']}; "
         f"BLAS and numba pinned to 1 thread; load average (1, 5, 15 min) before {load(res['load_before'])}, "
         f"after {load(res['load_after'])}"),
        ("| points | task | numpy reference s (CPU s) | compiled s (CPU s) | compiled points/s | ratio (CPU) | "
         "max diff px | max diff Jacobian (rel. to column) |"),
        "|---|---|---|---|---|---|---|---|",
    ]
    names = {"image": f"{res['n_image']:,} (one image)", "block": f"{res['n_block']:,} (the block)",
             "fallback": f"{res['n_fallback']:,} up to 100 rows beyond the first/last lines, margin 50 rows "
                         f"({100 * res.get('fallback_imaged', 0):.0f} % imaged; reference with Jacobians: the "
                         f"previous sensor path by status, three solves)"}
    for tag in ("image", "block", "fallback"):
        n = res[f"n_{tag}"]
        for task, label in (("jac", "project + Jacobians"), ("project", "project")):
            diff = (f"{res[f'{tag}_max_diff_px']:.1e} | {res[f'{tag}_max_diff_jac_rel']:.1e}" if task == "jac"
                    else " | ")
            ref, new = f"{tag}_{task}_ref", f"{tag}_{task}_new"
            lines.append(f"| {names[tag]} | {label} | {res[ref + '_s']:.4f} ({res[ref + '_cpu_s']:.4f}) | "
                         f"{res[new + '_s']:.4f} ({res[new + '_cpu_s']:.4f}) | {n / res[new + '_s']:,.0f} | "
                         f"{res[f'{tag}_{task}_ratio']:.1f}x ({res[ref + '_cpu_s'] / res[new + '_cpu_s']:.1f}x) | "
                         f"{diff} |")
    if "block_jac_new_2t_s" in res:
        lines.append(f"| {names['block']} | project + Jacobians, 2 numba threads (threaded kernel) | | "
                     f"{res['block_jac_new_2t_s']:.4f} ({res['block_jac_new_2t_cpu_s']:.4f}) | "
                     f"{res['n_block'] / res['block_jac_new_2t_s']:,.0f} | "
                     f"{res['block_jac_ref_s'] / res['block_jac_new_2t_s']:.1f}x | | |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-image", type=count, default=3000, help="points of one image (default 3000)")
    p.add_argument("--n-block", type=count, default=150_000, help="observations of the block (default 150000)")
    p.add_argument("--n-fallback", type=count0, default=3000, help="points beyond the lines (default 3000)")
    p.add_argument("--repeat", type=count, default=3, help="timing repeats, best taken (default 3)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--out", help="folder for bench_pushbroom.json and bench_pushbroom.md")
    a = p.parse_args(argv)
    print(f"seed {a.seed}")
    res = run(a.n_image, a.n_block, a.n_fallback, a.repeat, a.seed)
    table = format_table(res)
    print(table)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_pushbroom.json").write_text(json.dumps(res, indent=1))
        (out / "bench_pushbroom.md").write_text(table + "\n")
    return res


if __name__ == "__main__":
    main()
