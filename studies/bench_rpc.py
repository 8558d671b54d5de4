"""Benchmark: RPC projection and localisation throughput against GDAL.

Question: how many points per second do `RPCModel.project` and
`RPCModel.localize` handle, compared with GDAL's RPC transformer (through
rasterio) run in the same process on the same points? And what does one call
on a single point cost (issue 15: at most 50 us with any numba thread count)?

Setup: a real vendor RPC (default: the Pleiades-1A calanques scene), N ground
points uniform over the model's image box and height range (localised once to
get ground truth), projection of ``--n-project`` points and localisation of
``--n-localize`` points. Ours localises to 1e-7 px; GDAL runs at its default
0.1 px threshold (and, for reference, at 1e-7 px). BLAS is pinned to one
thread (threadpoolctl); our compiled kernels are timed with 1 and with 2 numba
threads, GDAL is single-threaded. Times are the best of ``--repeat`` runs.

Single-point calls: `RPCModel.project`, `project_jacobian` and `localize` on
one point, microseconds per call (each call timed; median and mean over
``--single-blocks`` blocks of up to ``--single-calls`` calls, a block
stopping after 0.2 s), with 1 and 2 numba threads. The kernels run serially below a size threshold
(`factors._rpc_kernels.SizeDispatch`); the baseline is the previous
behaviour, the same methods with the ``parallel=True`` kernels called
directly, in the same process. The machine's load average is recorded:
parallel launches cost far more on a loaded machine.

Run: ``python -m studies.bench_rpc [--out DIR]`` or ``pytest -m bench -s``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np
from .study_args import count, seed

DEFAULT_RPC = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc" / "s2p_phr1a_calanques1_RPC.XML"


def _best(fn, repeat):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


KERNELS = ("project_kernel", "project_jacobian_kernel", "localize_first_step_kernel", "localize_kernel")


@contextmanager
def parallel_kernels():
    """The previous behaviour: every RPC kernel call goes to its ``parallel=True`` compilation."""
    from factors import _rpc_kernels as k

    saved = {name: getattr(k, name) for name in KERNELS}
    try:
        for name, d in saved.items():
            setattr(k, name, d.parallel)
        yield
    finally:
        for name, d in saved.items():
            setattr(k, name, d)


def _block(fn, calls, budget_s, out):
    """Time up to ``calls`` calls of ``fn()`` one by one (stop after ``budget_s``); append to ``out``."""
    clock = time.perf_counter
    t_block = clock()
    for _ in range(calls):
        t0 = clock()
        fn()
        t1 = clock()
        out.append(t1 - t0)
        if t1 - t_block > budget_s:
            break


def _per_call_us(entries, calls, blocks, budget_s=0.2):
    """Median and mean time per call of each ``(fn, context)`` in ``entries``, microseconds.

    Each call of ``fn()`` is timed on its own, inside ``context()`` (a
    context manager factory, or None). The entries take turns, one block of
    up to ``calls`` calls each (a block stops after ``budget_s``), ``blocks``
    times, so that a change of machine load hits them alike. The median is
    the cost of a call; the mean adds the calls that the scheduler
    interrupted (most of the difference on a loaded machine) and, for
    parallel kernels, the launches that waited for a thread.
    """
    times = [[] for _ in entries]
    for _ in range(blocks):
        for (fn, context), out in zip(entries, times):
            with context() if context is not None else nullcontext():
                fn()  # warm up
                _block(fn, calls, budget_s, out)
    return [(1e6 * float(np.median(t)), 1e6 * float(np.mean(t))) for t in times]


def run_single(m, calls=2000, blocks=5):
    """Cost of one-point calls (us) with 1 and 2 numba threads, ours and the all-parallel baseline.

    Returns a dict with the median per-call times ``single_{task}_us_{t}t`` (ours) and
    ``single_{task}_parallel_us_{t}t`` (baseline), the means ``..._mean_us_{t}t``, the
    ratios ``single_{task}_speedup_{t}t`` (medians) and ``single_{task}_mean_speedup_{t}t``
    (means) for tasks project, project_jacobian, localize; and the load averages before
    and after.
    """
    import os

    import numba

    lon, lat = m.localize(m.samp_off, m.line_off, m.height_off)
    h = m.height_off
    tasks = {
        "project": lambda: m.project(lon, lat, h),
        "project_jacobian": lambda: m.project_jacobian(lon, lat, h),
        "localize": lambda: m.localize(m.samp_off, m.line_off, h),
    }

    res = {"single_calls": calls, "single_blocks": blocks, "single_load_before": list(os.getloadavg())}
    saved = numba.get_num_threads()
    try:
        for threads in sorted({1, min(2, numba.config.NUMBA_NUM_THREADS)}):
            numba.set_num_threads(threads)
            for task, fn in tasks.items():
                (med, mean), (pmed, pmean) = _per_call_us([(fn, None), (fn, parallel_kernels)], calls, blocks)
                res[f"single_{task}_us_{threads}t"] = med
                res[f"single_{task}_mean_us_{threads}t"] = mean
                res[f"single_{task}_parallel_us_{threads}t"] = pmed
                res[f"single_{task}_parallel_mean_us_{threads}t"] = pmean
                res[f"single_{task}_speedup_{threads}t"] = pmed / med
                res[f"single_{task}_mean_speedup_{threads}t"] = pmean / mean
    finally:
        numba.set_num_threads(saved)
    res["single_load_after"] = list(os.getloadavg())
    return res


def run(rpc_path=DEFAULT_RPC, n_project=1_000_000, n_localize=100_000, repeat=3, seed=0, single_calls=2000,
        single_blocks=5):
    """Time both implementations; returns a dict of seconds, points/s and ratios (and `run_single`'s)."""
    import numba
    from rasterio.transform import RPCTransformer
    from threadpoolctl import threadpool_limits

    from factors import read_rpc, to_rasterio

    m = read_rpc(rpc_path)
    rng = np.random.default_rng(seed)
    n = max(n_project, n_localize)
    col = m.samp_off + m.samp_scale * rng.uniform(-1, 1, n)
    row = m.line_off + m.line_scale * rng.uniform(-1, 1, n)
    h = m.height_off + m.height_scale * rng.uniform(-1, 1, n)
    m.localize(col[:10], row[:10], h[:10])  # compile
    lon, lat = m.localize(col, row, h, tol_px=1e-7)
    lon_p, lat_p, h_p = lon[:n_project], lat[:n_project], h[:n_project]
    c_l, r_l, h_l = col[:n_localize], row[:n_localize], h[:n_localize]
    res = {"rpc": Path(rpc_path).name, "n_project": n_project, "n_localize": n_localize, "repeat": repeat}
    rp = to_rasterio(m)
    with threadpool_limits(limits=1, user_api="blas"):
        with RPCTransformer(rp) as tr:
            res["gdal_project_s"], _ = _best(lambda: tr.rowcol(lon_p, lat_p, h_p, op=np.positive), repeat)
        for thr, tag in ((0.1, "0.1px"), (1e-7, "1e-7px")):
            with RPCTransformer(rp, RPC_PIXEL_ERROR_THRESHOLD=thr, RPC_MAX_ITERATIONS=100) as tr:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t, (x, y) = _best(lambda: tr.xy(r_l + 0.5, c_l + 0.5, h_l, offset="ul"), repeat)
            x, y = np.asarray(x, float), np.asarray(y, float)
            ok = np.isfinite(x) & np.isfinite(y)
            err_m = 111_320.0 * np.hypot((x - lon[:n_localize]) * np.cos(np.radians(y)), y - lat[:n_localize])
            res[f"gdal_localize_{tag}_s"] = t
            res[f"gdal_localize_{tag}_solved"] = float(ok.mean())
            res[f"gdal_localize_{tag}_max_err_m"] = float(err_m[ok].max()) if ok.any() else float("nan")
        saved = numba.get_num_threads()
        try:
            for threads in sorted({1, min(2, numba.config.NUMBA_NUM_THREADS)}):
                numba.set_num_threads(threads)
                res[f"ours_project_s_{threads}t"], _ = _best(lambda: m.project(lon_p, lat_p, h_p), repeat)
                res[f"ours_localize_1e-7px_s_{threads}t"], _ = _best(
                    lambda: m.localize(c_l, r_l, h_l, tol_px=1e-7), repeat
                )
        finally:
            numba.set_num_threads(saved)
        res.update(run_single(m, single_calls, single_blocks))
    for k in [k for k in res if k.startswith("ours_")]:
        threads = k.rsplit("_", 1)[1]
        if "project" in k:
            res[f"project_ratio_vs_gdal_{threads}"] = res["gdal_project_s"] / res[k]
        else:
            res[f"localize_ratio_vs_gdal_0.1px_{threads}"] = res["gdal_localize_0.1px_s"] / res[k]
            res[f"localize_ratio_vs_gdal_1e-7px_{threads}"] = res["gdal_localize_1e-7px_s"] / res[k]
    return res


def format_table(res) -> str:
    lines = [
        f"RPC {res['rpc']}: projection of {res['n_project']:,} points, localisation of {res['n_localize']:,} points "
        f"(best of {res['repeat']}; BLAS pinned to 1 thread)",
        "| task | implementation | seconds | points/s | ratio vs GDAL |",
        "|---|---|---|---|---|",
    ]
    npj, nl = res["n_project"], res["n_localize"]
    lines.append(f"| project | GDAL (rasterio) | {res['gdal_project_s']:.4f} | {npj / res['gdal_project_s']:,.0f} | 1 |")
    for k in sorted(k for k in res if k.startswith("ours_project_s_")):
        t = k.rsplit("_", 1)[1]
        lines.append(f"| project | sensorgraph, {t[:-1]} thread(s) | {res[k]:.4f} | {npj / res[k]:,.0f} | "
                     f"{res[f'project_ratio_vs_gdal_{t}']:.1f}x |")
    for tag, ratio in (("0.1px", "1"), ("1e-7px", "")):
        lines.append(
            f"| localise | GDAL, {tag[:-2]} px threshold (solved {100 * res[f'gdal_localize_{tag}_solved']:.1f} %, "
            f"max error {res[f'gdal_localize_{tag}_max_err_m']:.2e} m) | {res[f'gdal_localize_{tag}_s']:.4f} | "
            f"{nl / res[f'gdal_localize_{tag}_s']:,.0f} | {ratio} |"
        )
    for k in sorted(k for k in res if k.startswith("ours_localize")):
        t = k.rsplit("_", 1)[1]
        lines.append(f"| localise | sensorgraph 1e-7 px, {t[:-1]} thread(s) | {res[k]:.4f} | {nl / res[k]:,.0f} | "
                     f"{res[f'localize_ratio_vs_gdal_0.1px_{t}']:.1f}x (vs 0.1 px), "
                     f"{res[f'localize_ratio_vs_gdal_1e-7px_{t}']:.1f}x (vs 1e-7 px) |")
    if "single_load_before" in res:
        lines += format_single(res).split("\n")
    return "\n".join(lines)


def format_single(res) -> str:
    """The single-point table of `run_single`'s results."""
    la, lb = res["single_load_before"], res["single_load_after"]
    lines = [
        "",
        f"One point per call, microseconds per call, median (mean) over {res['single_blocks']} blocks of up to "
        f"{res['single_calls']} calls; load average {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} before, "
        f"{lb[0]:.2f} / {lb[1]:.2f} / {lb[2]:.2f} after",
        "| call | numba threads | serial below threshold | parallel kernels (previous) | speed-up, medians (means) |",
        "|---|---|---|---|---|",
    ]
    for task in ("project", "project_jacobian", "localize"):
        for k in sorted(k for k in res if k.startswith(f"single_{task}_us_")):
            t = k.rsplit("_", 1)[1]
            lines.append(f"| {task} | {t[:-1]} | {res[k]:.1f} ({res[f'single_{task}_mean_us_{t}']:.1f}) | "
                         f"{res[f'single_{task}_parallel_us_{t}']:.1f} ({res[f'single_{task}_parallel_mean_us_{t}']:.1f})"
                         f" | {res[f'single_{task}_speedup_{t}']:.1f}x ({res[f'single_{task}_mean_speedup_{t}']:.1f}x) |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rpc", default=str(DEFAULT_RPC), help="RPC file to benchmark")
    p.add_argument("--n-project", type=count, default=1_000_000, help="points projected (default 1e6)")
    p.add_argument("--n-localize", type=count, default=100_000, help="points localised (default 1e5)")
    p.add_argument("--repeat", type=count, default=3, help="timing repeats, best taken (default 3)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--single-calls", type=count, default=2000, help="single-point calls per block (default 2000)")
    p.add_argument("--single-blocks", type=count, default=5, help="blocks of single-point calls, median taken (default 5)")
    p.add_argument("--out", help="folder for bench_rpc.json and bench_rpc.md")
    a = p.parse_args(argv)
    print(f"seed {a.seed}")
    res = run(a.rpc, a.n_project, a.n_localize, a.repeat, a.seed, a.single_calls, a.single_blocks)
    table = format_table(res)
    print(table)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_rpc.json").write_text(json.dumps(res, indent=1))
        (out / "bench_rpc.md").write_text(table + "\n")
    return res


if __name__ == "__main__":
    main()
