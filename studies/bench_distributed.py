"""Benchmark: batch intersection of ten million stereo points on Dask, 1 worker versus 2.

Question: on this 2-core machine, how much faster do two Dask workers
intersect 10,000,000 two-ray points than one (target >= 1.7x), and what does
Dask cost compared with the single-process batch solver on the same points
and the same number of threads (target under 15 %)?

Setup: the Pleiades-1A calanques images 1 and 3, points over their common
footprint (`studies.scenes.rpc_scene`), 0.5 px Gaussian noise. The
measurements are generated on the workers, one seeded task per chunk
(``SeedSequence(seed).spawn(n_chunks)``), and written as Parquet parts in the
wide layout (``meas/part-*.parquet``, ``--chunk`` points each); this is not
timed. Then, each timed from the call to its last result:

* Dask on a local cluster of ``--workers`` (2) worker processes
  (``threads_per_worker=1``, numba and BLAS at one thread):
  `estimation.distributed.intersect_files`, one task per part: read,
  `estimation.intersect`, write ``part-*.parquet`` results; once with the
  tasks restricted to one worker (Dask ``workers=``; the other idles), once
  on all workers.
* single process, numba and BLAS pinned to one thread (the thread count of
  one worker), in this process: (a) "one call": read every part,
  `estimation.intersect` on all points at once, write the same result parts;
  (b) "chunk loop": the task body of (Dask) run part after part, no Dask.

Speed-up = Dask 1 worker / Dask 2 workers (wall time), shown next to the
machine's ceiling (`machine_scaling`: two plain processes, no Dask, solving
chunks at the same time versus one process solving them all); other jobs on
the machine lower both. Dask overhead = Dask 1 worker / single process - 1,
against the faster of (a) and (b), in wall time and in CPU seconds (user +
system of every worker process and of this process, which hosts the client,
the scheduler and the nannies, versus the single process's own): CPU time
still means something when other jobs share the cores, wall time does not.
Workers and this process are warmed up (imports, numba's cached kernels)
before timing. The results of Dask (2 workers), (a) and (b) are compared bit
for bit.

With ``--scheduler ADDRESS`` the same runs use that cluster's workers;
``--workdir`` must then be a folder every worker and this process can read
and write.

Run: ``python -m studies.bench_distributed [--n N] [--chunk C] [--scheduler ADDR] [--out DIR]``
or ``pytest -m bench -s tests/test_bench_distributed.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from .study_args import count, positive, seed

RPC_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc"
PAIR = ("s2p_phr1a_calanques1_RPC.XML", "s2p_phr1a_calanques3_RPC.XML")


def _generate_part(model_data, path, start, stop, sigma_px, seed):
    """Worker task: points ``[start, stop)`` (their own seed), noisy measurements written in the wide layout."""
    from estimation.distributed import models_from_data, write_measurements
    from studies.scenes import rpc_scene

    models = models_from_data(model_data)
    rng = np.random.default_rng(seed)
    sc = rpc_scene(models, stop - start, rng)
    col, row = sc.noisy(sigma_px, rng)
    write_measurements(path, np.arange(start, stop, dtype=np.int64), col, row, layout="wide")
    return stop - start


def _warm_up(model_data, part, scratch):
    """Read, intersect and write 100 points of ``part`` once: imports and numba's cached kernels loaded
    (run on every worker, and in this process, before timing)."""
    from estimation.distributed import ChunkSpec, _file_task

    _file_task(model_data, ChunkSpec(0, str(part), "parquet", "wide", 0, 100), str(scratch), 1.0, {}, 1)
    os.remove(scratch)
    return True


def _plain_solve(barrier, queue, n_points, repeats):
    """Machine ceiling, no Dask: this process solves ``repeats`` times ``n_points`` points, one thread, timed
    from a barrier shared with the other processes."""
    import numba
    from threadpoolctl import threadpool_limits

    from estimation import intersect
    from factors import read_rpc
    from studies.scenes import rpc_scene

    numba.set_num_threads(1)
    models = [read_rpc(RPC_DIR / f) for f in PAIR]
    rng = np.random.default_rng(0)
    sc = rpc_scene(models, n_points, rng)
    col, row = sc.noisy(0.5, rng)
    intersect(models, col[:10], row[:10])
    with threadpool_limits(limits=1):
        barrier.wait()
        t0 = time.perf_counter()
        for _ in range(repeats):
            intersect(models, col, row, sigma_px=0.5, allow_failures=True)
        queue.put(time.perf_counter() - t0)


def machine_scaling(n_procs=2, n_points=250_000, repeats=4) -> float:
    """Speed-up of ``n_procs`` plain processes over one on the same total work (no Dask): the ceiling here.

    One process solves ``n_procs * repeats`` chunks; then ``n_procs`` processes solve ``repeats`` each,
    started together. Other jobs on the machine lower it; on ``n_procs`` free cores it is close to n_procs.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    times = {}
    for k, reps in ((1, n_procs * repeats), (n_procs, repeats)):
        barrier, queue = ctx.Barrier(k), ctx.Queue()
        procs = [ctx.Process(target=_plain_solve, args=(barrier, queue, n_points, reps)) for _ in range(k)]
        for p in procs:
            p.start()
        times[k] = max(queue.get() for _ in procs)
        for p in procs:
            p.join()
    return times[1] / times[n_procs]


def _cpu_s() -> float:
    """CPU seconds (user + system, all threads) of this process so far."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _same_results(dir_a, dir_b) -> bool:
    from estimation.distributed import read_results

    a, b = read_results(dir_a), read_results(dir_b)
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def _single_process(models, meas_dir, out_dir, sigma_px, chunk, mode):
    """The single-process baselines, numba and BLAS at one thread. Returns seconds and a breakdown."""
    import numba
    from threadpoolctl import threadpool_limits

    from estimation import intersect
    from estimation.distributed import (_file_task, _write_table, measurement_chunks, models_to_data,
                                        read_measurements, results_table)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            t0 = time.perf_counter()
            specs = measurement_chunks(meas_dir, len(models), chunk_size=chunk)
            if mode == "loop":
                data = models_to_data(models)
                parts = [_file_task(data, s, str(out_dir / f"part-{s.chunk:06d}.parquet"), sigma_px, {}, 1)
                         for s in specs]
                t = time.perf_counter() - t0
                return t, {k: sum(p[f"{k}_s"] for p in parts) for k in ("read", "solve", "write")}
            ms = [read_measurements(s.source, len(models), start=s.start, stop=s.stop) for s in specs]
            pid = np.concatenate([m.point_id for m in ms])
            col = np.concatenate([m.col for m in ms])
            row = np.concatenate([m.row for m in ms])
            sizes = [m.point_id.size for m in ms]
            del ms
            t1 = time.perf_counter()
            r = intersect(models, col, row, sigma_px=sigma_px, allow_failures=True)
            t2 = time.perf_counter()
            table = results_table(pid, r)
            del r
            offs = np.cumsum([0] + sizes)
            for s, a, b in zip(specs, offs[:-1], offs[1:]):
                _write_table(table.slice(int(a), int(b - a)), out_dir / f"part-{s.chunk:06d}.parquet")
            t3 = time.perf_counter()
            return t3 - t0, {"read": t1 - t0, "solve": t2 - t1, "write": t3 - t2}
    finally:
        numba.set_num_threads(before)


def run(n=10_000_000, chunk=250_000, sigma_px=0.5, seed=0, scheduler=None, workdir=None, workers=2):
    """Generate, then time Dask (1 and ``workers`` workers) and the single-process baselines; returns a dict."""
    from estimation.distributed import dask_client, intersect_files, map_tasks, models_to_data
    from factors import read_rpc
    from studies import bench_distributed as this  # tasks by reference, also when run as __main__

    models = [read_rpc(RPC_DIR / f) for f in PAIR]
    data = models_to_data(models)
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="bench_distributed_"))
    meas = work / "meas"
    if meas.exists():
        shutil.rmtree(meas)
    meas.mkdir(parents=True)
    edges = list(range(0, n, chunk)) + [n]
    seeds = np.random.SeedSequence(seed).spawn(len(edges) - 1)
    res = {"n": n, "chunk": chunk, "n_chunks": len(edges) - 1, "sigma_px": sigma_px, "seed": seed,
           "images": list(PAIR), "scheduler": scheduler, "cpu_count": os.cpu_count(),
           "load_average_before": os.getloadavg()}
    try:
        runs = {}
        with dask_client(scheduler, n_workers=workers) as client:
            client.wait_for_workers(1 if scheduler else workers, timeout=120)
            addrs = sorted(client.scheduler_info()["workers"])
            many = f"{len(addrs)} workers"
            t0 = time.perf_counter()
            args = [(data, str(meas / f"part-{j:06d}.parquet"), a, b, sigma_px, s)
                    for j, (a, b, s) in enumerate(zip(edges[:-1], edges[1:], seeds))]
            gen = map_tasks(this._generate_part, args, client=client)
            if gen.failed:
                raise RuntimeError(f"generation failed: {gen.failed[0].error}")
            res["generate_s"] = time.perf_counter() - t0
            for j, w in enumerate(addrs):  # each worker its own scratch file
                client.run(this._warm_up, data, meas / "part-000000.parquet", str(work / f"warm-{j}.parquet"),
                           workers=[w])
            for label, restrict, out in (("1 worker", [addrs[0]], "out_dask_1"), (many, None, "out_dask_all")):
                cpu0, here0, t0 = client.run(this._cpu_s), _cpu_s(), time.perf_counter()
                job = intersect_files(models, meas, work / out, sigma_px=sigma_px, chunk_size=chunk, client=client,
                                      workers=restrict)
                wall = time.perf_counter() - t0
                cpu1, here1 = client.run(this._cpu_s), _cpu_s()
                # every worker process, and this one (client, and the local cluster's scheduler and nannies)
                cpu = sum(cpu1[w] - cpu0[w] for w in cpu0 if w in cpu1) + (here1 - here0 if scheduler is None else 0.0)
                if job.failed:
                    raise RuntimeError(f"chunk {job.failed[0].chunk} failed: {job.failed[0].error}")
                runs[label] = {"seconds": wall, "cpu_s": cpu, "workers": len(restrict or addrs),
                               "task_seconds": job.task_seconds, "n_points": job.n_points}
        _warm_up(data, meas / "part-000000.parquet", str(work / "warm-here.parquet"))
        for mode in ("one call", "loop"):
            here0 = _cpu_s()
            t, parts = _single_process(models, meas, work / f"out_single_{mode.replace(' ', '_')}", sigma_px, chunk,
                                       "loop" if mode == "loop" else "one")
            runs[f"single process, {mode}"] = {"seconds": t, "cpu_s": _cpu_s() - here0, "workers": 0,
                                               "task_seconds": parts, "n_points": n}
        res["runs"] = runs
        one = "1 worker"
        base = min(runs["single process, one call"]["seconds"], runs["single process, loop"]["seconds"])
        res["many"] = many
        res["speedup"] = runs[one]["seconds"] / runs[many]["seconds"]
        res["overhead_vs_single"] = runs[one]["seconds"] / base - 1.0
        res["overhead_vs_one_call"] = runs[one]["seconds"] / runs["single process, one call"]["seconds"] - 1.0
        cpu_base = min(runs["single process, one call"]["cpu_s"], runs["single process, loop"]["cpu_s"])
        res["overhead_cpu"] = runs[one]["cpu_s"] / cpu_base - 1.0
        res["overhead_vs_loop"] = runs[one]["seconds"] / runs["single process, loop"]["seconds"] - 1.0
        res["machine_scaling"] = (machine_scaling(len(addrs), min(chunk, n), max(1, min(4, res["n_chunks"] // 2)))
                                  if scheduler is None else None)
        res["identical"] = bool(_same_results(work / "out_dask_all", work / "out_single_one_call")
                                and _same_results(work / "out_single_loop", work / "out_single_one_call"))
        res["load_average_after"] = os.getloadavg()
    finally:
        if not workdir:
            shutil.rmtree(work, ignore_errors=True)
    return res


def format_table(res) -> str:
    runs = res["runs"]
    base = runs["single process, one call"]["seconds"]
    lines = [
        f"Batch intersection of {res['n']:,} two-ray points ({res['images'][0]} + {res['images'][1]}, "
        f"sigma {res['sigma_px']} px), {res['n_chunks']} Parquet parts of {res['chunk']:,} points; "
        "read + intersect + write; one thread per worker and in the single process",
        "",
        "| run | worker processes | seconds | points per second | vs single process (one call) | "
        "CPU s, all processes | read / solve / write, summed s |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, r in runs.items():
        ts = r["task_seconds"]
        lines.append(f"| {label} | {r['workers'] or '-'} | {r['seconds']:.2f} | {res['n'] / r['seconds']:,.0f} | "
                     f"{base / r['seconds']:.2f}x | {r['cpu_s']:.1f} | "
                     f"{ts['read']:.1f} / {ts['solve']:.1f} / {ts['write']:.1f} |")
    ceiling = res["machine_scaling"]
    summary = [
        f"Speed-up, {res['many']} vs 1: **{res['speedup']:.2f}x** (target >= 1.7 for 2)",
        f"ceiling without Dask ({res['many']} as plain processes vs 1, same solve): {ceiling:.2f}x"
        if ceiling is not None else "ceiling not measured (external cluster)",
        f"Dask overhead, 1 worker vs the faster single-process run: **{100 * res['overhead_vs_single']:+.1f} %** "
        f"(target < 15 %; vs one call {100 * res['overhead_vs_one_call']:+.1f} %, "
        f"vs chunk loop {100 * res['overhead_vs_loop']:+.1f} %)",
        f"in CPU seconds (less sensitive to other load on the machine): {100 * res['overhead_cpu']:+.1f} %",
        f"results bit-identical: {res['identical']}",
        f"load average before/after: {res['load_average_before'][0]:.2f} / {res['load_average_after'][0]:.2f} "
        f"on {res['cpu_count']} cores.",
    ]
    lines += ["", "; ".join(summary)]
    return "\n".join(lines)


def main(argv=None):
    from estimation.distributed import add_cluster_arguments

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=count, default=None, help="points (default 10,000,000; 200,000 with --quick)")
    add_cluster_arguments(p, chunk_default=250_000)
    p.add_argument("--quick", action="store_true", help="a small run (200,000 points in chunks of 25,000)")
    p.add_argument("--sigma-px", type=positive, default=0.5, help="measurement noise, pixels (default 0.5)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--workdir", help="folder for the measurement and result files (default: a temporary one, "
                                     "removed); must be shared by all workers with --scheduler")
    p.add_argument("--out", help="folder for bench_distributed.json and .md")
    a = p.parse_args(argv)
    n = a.n if a.n is not None else (200_000 if a.quick else 10_000_000)
    given = sys.argv[1:] if argv is None else list(argv)
    chunk = 25_000 if a.quick and not any(x.startswith("--chunk") for x in given) else a.chunk
    if n < 1 or chunk < 1:
        p.error(f"`--n` and `--chunk` must be >= 1, got {n} and {chunk}")
    print(f"seed {a.seed}")
    if a.workers < 2 and a.scheduler is None:
        p.error(f"`--workers` must be >= 2 (it is compared with 1), got {a.workers}")
    res = run(n, chunk, a.sigma_px, a.seed, a.scheduler, a.workdir, a.workers)
    table = format_table(res)
    print(table)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_distributed.json").write_text(json.dumps(res, indent=1))
        (out / "bench_distributed.md").write_text(table + "\n")
    return res


if __name__ == "__main__":
    main()
