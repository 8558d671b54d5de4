"""Scale-out on Dask: batch intersection, Monte Carlo NEES and independent runs as tasks.

Everything here runs on `dask.distributed` (an existing engine; nothing is
re-implemented): a `LocalCluster` on this machine by default, or any running
cluster given by its scheduler address.

What travels to the workers
---------------------------
RPC models travel as plain data, the GDAL ``RPC`` metadata dictionaries of
`factors.to_gdal_metadata` (``repr(float)`` strings, read back bit for bit by
`factors.read_rpc`), never as pickled GTSAM objects; a worker rebuilds each
set of models once and caches it. The approximate inverse of a vendor file
(`RPCModel.inverse`) is not carried: `intersect` does not use it.

Why futures (and not dask.bag or dask.delayed)
-----------------------------------------------
One `Client.submit` per chunk, collected with `as_completed`: a failing chunk
fails only its own future (a bag or a delayed graph computed as one
collection raises on the first error and drops the other chunks' results);
results are consumed and released as they arrive (bounded client memory,
progress per chunk); ``retries=`` and worker restrictions are per task.

Same numbers as the single-process path
---------------------------------------
Each chunk is solved by `estimation.intersect` (``solver="batch"``), whose
arithmetic is per point (the compiled Gauss-Newton kernel loops over points;
every numpy step is element-wise or reduces over a point's own images), so
splitting the points into chunks, and running with one thread instead of two,
leaves every per-point number unchanged: results are bit-identical to one
`intersect` call on all points (tested). This holds on one machine; workers
with a different CPU or numpy/numba build may differ in the last bits (SIMD
code paths of transcendental functions).

Threads (no oversubscription)
-----------------------------
The local cluster has ``threads_per_worker=1`` worker processes started with
``NUMBA_NUM_THREADS``, ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and
``MKL_NUM_THREADS`` set to 1 (`WORKER_ENV`) and without Dask's
``MALLOC_TRIM_THRESHOLD_`` (see `dask_client`: with it, the intersection
took about a third more CPU time, in page faults). Every task also calls
``numba.set_num_threads(threads)`` (``threads=1`` by default) before it
computes, because numba's setting is per calling thread and a worker on an
existing cluster may have been started without the environment. Dask's
nanny already sets the three BLAS/OpenMP variables to 1 on any cluster.

Also here
---------
`nees_trials` (Monte Carlo check of the covariances, one task per trial),
`map_tasks` (any function over a list of argument tuples, with independent
seeds: emcee chains, multi-start optimisations) and `DaskPool` (a ``pool=``
for emcee: a Dask client serves it through this small ``map`` adapter).

Failures
--------
A task that raises is re-run up to ``retries`` times (Dask ``retries=``). A
task whose worker dies is re-scheduled by the scheduler (up to its
``distributed.scheduler.allowed-failures``, 3 by default) independently of
``retries``: in-memory chunks are part of the task itself (held by the
scheduler until the task completes), file chunks are re-read, so a dead worker
loses nothing. A chunk that still fails is returned as a `ChunkFailure`
(chunk id, its point or byte range, the error and traceback) next to the
results of every other chunk.

Measurement files (Parquet or CSV)
----------------------------------
=========  ===================================================================
long       one row per observation: ``point_id, image, col_px, row_px``
           [, ``sigma_px``]; ``image`` is the 0-based index into ``models``.
           The rows of a point must be consecutive (e.g. sorted by point).
wide       one row per point: ``point_id, col_px_0, row_px_0, col_px_1,
           row_px_1, ...`` [, ``sigma_px_0, sigma_px_1, ...`` or one
           ``sigma_px``]; NaN (or empty in CSV) where a point is not seen.
=========  ===================================================================

The layout is told by the columns (``image`` present: long). ``point_id`` may
be integers or strings. CSV files have a header line, comma separators and no
quoted line breaks. Results (`RESULT_COLUMNS`, one row per point, in input
order) are written one file per chunk, ``part-000000.parquet`` ..., in the
output folder, which the workers must be able to write (a shared file system
on a real cluster).

Conventions: lon/lat degrees (WGS84), heights metres above the WGS84
ellipsoid, pixels (col, row) with (0, 0) the centre of the top-left pixel,
covariances m^2 in east/north/up axes at each point, times in seconds.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import os
import sys
import time
import traceback as _traceback
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "WORKER_ENV", "CHUNK_FAILED", "RESULT_COLUMNS", "ChunkFailure", "ChunkSpec", "Measurements",
    "ChunkedIntersection", "FileIntersection", "NEESResult", "TaskResults", "DaskPool",
    "dask_client", "add_cluster_arguments", "client_from_args", "models_to_data", "models_from_data",
    "intersect_chunks", "measurement_chunks", "read_measurements", "write_measurements",
    "results_table", "write_results", "read_results", "intersect_files", "nees_trial", "nees_trials",
    "map_tasks",
]

WORKER_ENV: dict[str, str] = {
    "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
}
"""Environment of the local cluster's worker processes: one compute thread each."""

CHUNK_FAILED = -1
"""`IntersectionResult.status` of the points of a chunk whose task failed (see `failed`)."""

RESULT_COLUMNS = (
    "point_id", "lon_deg", "lat_deg", "h_m", "cov_ee_m2", "cov_en_m2", "cov_eu_m2", "cov_nn_m2",
    "cov_nu_m2", "cov_uu_m2", "status", "n_obs", "iterations", "angle_deg", "chi2",
)
"""Columns of the result files: the estimate, the upper triangle of the a-priori
ENU covariance (m^2), the `estimation.INTERSECTION_STATUS` code, the number of
images, Gauss-Newton iterations, largest ray angle (deg) and chi2."""

_COV_TERMS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_INTERSECT_OPTIONS = ("tol_m", "max_iter", "min_angle_deg", "domain_margin")


# ------------------------------------------------------------------ records
@dataclass(frozen=True)
class ChunkFailure:
    """A chunk (or task) that failed after its retries.

    Attributes
    ----------
    chunk : int
        Chunk id (0-based, in input order) or, for `map_tasks`, the index of
        the argument tuple.
    start, stop : int
        What the chunk held: points ``[start, stop)`` for in-memory input,
        rows or bytes (``unit``) of ``source`` for files; -1 when not
        applicable.
    error : str
        ``repr`` of the exception (a `distributed.KilledWorker` when its
        worker died more often than the scheduler allows).
    traceback : str
    source : str or None
        The file of a file chunk.
    unit : str
        ``"points"``, ``"rows"``, ``"bytes"`` or ``"task"``.
    """

    chunk: int
    start: int
    stop: int
    error: str
    traceback: str = ""
    source: str | None = None
    unit: str = "points"


@dataclass(frozen=True)
class ChunkSpec:
    """One chunk of a measurement file: rows (Parquet) or bytes (CSV) ``[start, stop)``."""

    chunk: int
    source: str
    fmt: str  # "parquet" or "csv"
    layout: str  # "long" or "wide"
    start: int
    stop: int

    @property
    def unit(self) -> str:
        return "bytes" if self.fmt == "csv" else "rows"


@dataclass(frozen=True)
class Measurements:
    """Image measurements of N points in M images (the arrays `estimation.intersect` takes).

    Attributes
    ----------
    point_id : (N,) ndarray
        As read (integers or strings), in input order.
    col, row : (N, M) ndarray
        Pixels; NaN where a point is not seen in an image.
    sigma_px : (N, M) ndarray or None
        Per-observation standard deviation, pixels, if the file has one.
    """

    point_id: np.ndarray
    col: np.ndarray
    row: np.ndarray
    sigma_px: np.ndarray | None = None


@dataclass(frozen=True)
class ChunkedIntersection:
    """`intersect_chunks` output.

    Attributes
    ----------
    result : IntersectionResult
        All N points in input order. Points of failed chunks have NaN
        estimates and status `CHUNK_FAILED`; ``variance_factor`` is over the
        points with status 0, as in `estimation.intersect`.
    chunks : tuple of (start, stop)
        The point ranges, chunk id = position.
    failed : tuple of ChunkFailure
    seconds : float
        Wall time from the first submission to the last result.
    """

    result: object
    chunks: tuple
    failed: tuple
    seconds: float

    @property
    def complete(self) -> bool:
        """True when no chunk failed."""
        return not self.failed


@dataclass(frozen=True)
class FileIntersection:
    """`intersect_files` output.

    Attributes
    ----------
    out_dir : Path
    parts : tuple of Path
        Result files of the chunks that succeeded, in chunk order.
    chunks : tuple of ChunkSpec
    failed : tuple of ChunkFailure
    n_points, n_ok : int
        Points written and points with status 0.
    variance_factor : float
        sum(chi2) / sum(dof) over the points with status 0 and dof > 0 (summed
        per chunk, so it may differ from the single-process value in the last
        bits; per-point numbers do not).
    seconds : float
        Wall time of the job.
    task_seconds : dict of str to float
        Summed worker time spent reading, solving and writing.
    """

    out_dir: Path
    parts: tuple
    chunks: tuple
    failed: tuple
    n_points: int
    n_ok: int
    variance_factor: float
    seconds: float
    task_seconds: dict

    @property
    def complete(self) -> bool:
        return not self.failed


@dataclass(frozen=True)
class NEESResult:
    """`nees_trials` output.

    Attributes
    ----------
    nees : (T, n) ndarray
        Normalised estimation error squared e' C^-1 e of every point of every
        trial (e the ENU error in metres, C the a-priori covariance); NaN
        where the point failed or its trial's task failed.
    mean : float
        Mean over the finite values; chi2(3) has mean 3.
    ci95 : (float, float)
        The 95 % interval of that mean if the covariances are right:
        3 -+ 1.96 sqrt(6 / n_finite) (chi2(3) has variance 6; points are
        independent).
    seeds : tuple of numpy.random.SeedSequence
        The trial seeds (`nees_trial` with one of them reproduces its trial).
    failed : tuple of ChunkFailure
    """

    nees: np.ndarray
    mean: float
    ci95: tuple
    seeds: tuple
    failed: tuple

    @property
    def consistent(self) -> bool:
        """True when `mean` lies inside `ci95`."""
        return bool(self.ci95[0] <= self.mean <= self.ci95[1])


@dataclass(frozen=True)
class TaskResults:
    """`map_tasks` output: ``values[i]`` is ``fn(*args_list[i])``, None where it failed."""

    values: list
    failed: tuple
    seconds: float

    @property
    def complete(self) -> bool:
        return not self.failed


# ------------------------------------------------------------------ cluster
@contextlib.contextmanager
def dask_client(scheduler: str | None = None, *, n_workers: int = 2, threads_per_worker: int = 1,
                memory_limit="auto", malloc_trim_threshold: int | None = None, dashboard: bool = False,
                **cluster_kwargs):
    """A `distributed.Client` for the duration of a ``with`` block.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``"tcp://10.0.0.5:8786"``): connect to
        it and leave it running on exit. Default: start a `LocalCluster` of
        worker processes on the loopback interface and close it on exit.
    n_workers : int
        Worker processes of the local cluster.
    threads_per_worker : int
        Threads per local worker (1: one chunk at a time per process; numba
        and BLAS are limited to one thread by `WORKER_ENV`).
    memory_limit : str or int
        Per-worker memory limit of the local cluster (Dask's default
        ``"auto"``: the machine's memory divided among the workers).
    malloc_trim_threshold : int or None
        ``MALLOC_TRIM_THRESHOLD_`` of the local workers, bytes. Dask sets
        65536 so that freed memory returns to the system at once; that also
        turns off glibc's adaptive mmap threshold, so every numpy temporary
        above 128 kB is a fresh mmap: measured here, 11x the page faults and
        about 0.2 s more system time per 250,000 intersected points (the
        solve itself is about 0.45 s of CPU).
        None (default) leaves glibc's default (and any value already in this
        process's environment).
    dashboard : bool
        Serve the local cluster's dashboard (on a free port: ``client.dashboard_link``).
    **cluster_kwargs
        Passed to `LocalCluster`.

    Yields
    ------
    distributed.Client

    Notes
    -----
    The worker variables are set through Dask's
    ``distributed.nanny.pre-spawn-environ``, i.e. before each worker process
    starts (numba reads ``NUMBA_NUM_THREADS`` when first imported, which can
    happen before a later ``env=`` is applied: spawn re-imports the caller's
    ``__main__``). Dask's nanny writes them into this process's
    ``os.environ`` too; they are restored on exit.
    """
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        with Client(scheduler) as client:
            yield client
        return
    if int(n_workers) < 1:
        raise ValueError(f"`n_workers` must be >= 1, got {n_workers}")
    if int(threads_per_worker) < 1:
        raise ValueError(f"`threads_per_worker` must be >= 1, got {threads_per_worker}")
    key = "distributed.nanny.pre-spawn-environ"
    pre = {**dask.config.get(key), **WORKER_ENV, "MALLOC_TRIM_THRESHOLD_": malloc_trim_threshold}
    saved = {k: os.environ.get(k) for k in (*pre, "PYTHONHASHSEED")}
    # ":0": a free port for the scheduler's HTTP server (8787 may be taken by another cluster)
    sched = {"dashboard": bool(dashboard), **cluster_kwargs.pop("scheduler_kwargs", {})}
    try:
        with dask.config.set({key: pre}), LocalCluster(
            n_workers=int(n_workers), threads_per_worker=int(threads_per_worker), processes=True, host="127.0.0.1",
            dashboard_address=":0", scheduler_kwargs=sched, memory_limit=memory_limit, **cluster_kwargs,
        ) as cluster, Client(cluster) as client:
            yield client
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def _client_scope(client, scheduler, n_workers):
    if client is not None:
        if scheduler is not None:
            raise ValueError("give `client` or `scheduler`, not both")
        yield client
    else:
        with dask_client(scheduler, n_workers=n_workers) as c:
            yield c


def add_cluster_arguments(parser, *, chunk_default: int = 250_000):
    """Add ``--scheduler``, ``--workers`` and ``--chunk`` to an argparse parser (for CLIs and studies)."""
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="address of a running Dask scheduler (default: a local cluster on this machine)")
    parser.add_argument("--workers", type=int, default=2,
                        help="worker processes of the local cluster, one thread each (default 2)")
    parser.add_argument("--chunk", type=int, default=chunk_default,
                        help=f"points per task (default {chunk_default:,})")
    return parser


def client_from_args(args):
    """`dask_client` for the options of `add_cluster_arguments` (a context manager)."""
    return dask_client(args.scheduler, n_workers=args.workers)


@contextlib.contextmanager
def _pin_threads(threads: int | None):
    """numba at ``threads`` threads in this block (its setting is per calling thread); None: unchanged."""
    import numba

    if threads is None:
        yield
        return
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


# ------------------------------------------------------------------ models as data
def models_to_data(models) -> tuple:
    """Models as plain data: a tuple of GDAL ``RPC`` metadata dictionaries (str to str).

    `models_from_data` rebuilds them bit for bit (without `RPCModel.inverse`).
    """
    from factors import RPCModel, to_gdal_metadata

    if isinstance(models, RPCModel):
        raise TypeError("`models` must be a sequence of RPCModel (one per image), got a single RPCModel")
    models = tuple(models)
    if not models or not all(isinstance(m, RPCModel) for m in models):
        raise TypeError("`models` must be a non-empty sequence of RPCModel")
    return tuple(to_gdal_metadata(m) for m in models)


_MODEL_CACHE: dict = {}


def models_from_data(data) -> tuple:
    """RPC models from `models_to_data` output; cached per process (a worker parses them once)."""
    from factors import read_rpc

    key = tuple(tuple(sorted(d.items())) for d in data)
    models = _MODEL_CACHE.get(key)
    if models is None:
        if len(_MODEL_CACHE) >= 16:
            _MODEL_CACHE.clear()
        models = _MODEL_CACHE[key] = tuple(read_rpc(dict(d)) for d in data)
    return models


# ------------------------------------------------------------------ running futures
def _check_common(chunk_size=None, retries=0, threads=1):
    if chunk_size is not None and (not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1):
        raise ValueError(f"`chunk_size` must be a positive integer (points), got {chunk_size!r}")
    if not isinstance(retries, (int, np.integer)) or retries < 0:
        raise ValueError(f"`retries` must be an integer >= 0, got {retries!r}")
    if not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"`threads` must be an integer >= 1, got {threads!r}")


def _progress_printer(label):
    t0 = time.perf_counter()
    last = [-1.0]

    def report(done, total):
        now = time.perf_counter() - t0
        if done == total or now - last[0] >= 1.0:
            last[0] = now
            print(f"{label}: {done}/{total} tasks ({100 * done / max(total, 1):.0f} %), {now:.1f} s",
                  file=sys.stderr, flush=True)

    return report


def _progress_fn(progress, label):
    """Validate ``progress`` (before any task is sent): None, True (print to stderr) or a callable(done, total)."""
    if progress is True:
        return _progress_printer(label)
    if progress is not None and progress is not False and not callable(progress):
        raise TypeError(f"`progress` must be None, True or a callable(done, total), got {type(progress).__name__}")
    return progress or None


def _collect(futures: dict, progress):
    """Wait for ``futures`` ({future: chunk id}); return ({chunk id: value}, {chunk id: (error, traceback)}).

    Each result is fetched as it arrives and its future released (the worker frees it); an error, or a
    result that cannot be fetched, is recorded for its chunk and the loop goes on.
    """
    from distributed import as_completed

    values, errors = {}, {}
    total = len(futures)
    for done, fut in enumerate(as_completed(list(futures)), start=1):
        k = futures[fut]
        try:
            if fut.status == "error":
                exc, tb = fut.exception(), fut.traceback()
                errors[k] = (repr(exc), "".join(_traceback.format_tb(tb)) if tb is not None else "")
            else:
                # finished, or finished and then lost with a killed worker: the scheduler recomputes a lost
                # result, and result() waits for it (reading the status alone reported such a chunk as failed)
                values[k] = fut.result()
        except Exception as e:  # noqa: BLE001 -- a cancelled future, or its result lost: reported for the chunk
            errors[k] = (repr(e), _traceback.format_exc())
        fut.release()
        if progress is not None:
            progress(done, total)
    return values, errors


# ------------------------------------------------------------------ in-memory chunks
def _intersect_task(model_data, payload, options, threads):
    from estimation.intersection import intersect

    models = models_from_data(model_data)
    rest = {k: v for k, v in payload.items() if k not in ("col", "row")}  # the payload is reused on a retry
    with _pin_threads(threads):
        return intersect(models, payload["col"], payload["row"], solver="batch", allow_failures=True, **rest,
                         **options)


def _split_options(options):
    unknown = set(options) - set(_INTERSECT_OPTIONS)
    if unknown:
        raise TypeError(f"unknown intersection option(s) {sorted(unknown)}; expected some of {_INTERSECT_OPTIONS}")
    return dict(options)


def _chunk_bounds(n, chunk_size):
    edges = list(range(0, n, int(chunk_size))) + [n]
    return tuple(zip(edges[:-1], edges[1:])) if n else ()


def _assemble(parts: dict, bounds, N, M, seen_count):
    """One IntersectionResult over all points from per-chunk results; failed chunks filled."""
    from estimation.intersection import IntersectionResult

    def cat(name, fill, shape, dtype):
        out = []
        for k, (a, b) in enumerate(bounds):
            r = parts.get(k)
            out.append(getattr(r, name) if r is not None else np.full((b - a,) + shape, fill, dtype))
        return np.concatenate(out) if out else np.full((0,) + shape, fill, dtype)

    status = cat("status", CHUNK_FAILED, (), np.int64)
    chi2 = cat("chi2", np.nan, (), float)
    n_obs = np.concatenate([parts[k].n_obs if k in parts else seen_count[a:b]
                            for k, (a, b) in enumerate(bounds)]) if bounds else np.zeros(0, np.int64)
    dof = 2 * n_obs - 3
    good = (status == 0) & (dof > 0)
    # the expression of `intersect`, on the same arrays: the same variance factor
    vf = float(np.sum(chi2[good]) / np.sum(dof[good])) if good.any() else float("nan")
    return IntersectionResult(
        lon_deg=cat("lon_deg", np.nan, (), float), lat_deg=cat("lat_deg", np.nan, (), float),
        h_m=cat("h_m", np.nan, (), float), cov_enu_m2=cat("cov_enu_m2", np.nan, (3, 3), float),
        residuals_px=cat("residuals_px", np.nan, (M, 2), float), iterations=cat("iterations", 0, (), np.int64),
        converged=cat("converged", False, (), bool), status=status, n_obs=n_obs,
        angle_deg=cat("angle_deg", np.nan, (), float), chi2=chi2, dof=dof, variance_factor=vf, solver="batch",
    )


def intersect_chunks(models, col, row, *, sigma_px=None, cov_px2=None, h0_m=None, chunk_size: int = 250_000,
                     client=None, scheduler: str | None = None, n_workers: int = 2, retries: int = 1,
                     workers=None, progress=None, threads: int = 1, **options) -> ChunkedIntersection:
    """`estimation.intersect` (batch solver) over chunks of points, one Dask task per chunk.

    Parameters
    ----------
    models : sequence of M RPCModel
    col, row : (N, M) array_like
        Pixels, NaN where not seen (as for `estimation.intersect`).
    sigma_px : float, (M,) or (N, M) array_like, optional
        Pixels; an (N, M) array is split with the points.
    cov_px2 : (2, 2), (M, 2, 2) or (N, M, 2, 2) array_like, optional
        px^2, instead of ``sigma_px``.
    h0_m : float or (N,) array_like, optional
        Initial heights, metres.
    chunk_size : int
        Points per task (default 250,000: about 0.6 s of one core and 60 MB
        of results per task).
    client : distributed.Client, optional
        Use this client. Otherwise connect to ``scheduler`` or, by default,
        start a local cluster of ``n_workers`` processes for this call.
    retries : int
        Re-runs of a task that raised (Dask ``retries=``).
    workers : str or list of str, optional
        Restrict the tasks to these worker addresses (Dask ``workers=``).
    progress : None, True or callable(done, total)
        True prints a line per second to stderr.
    threads : int
        numba threads per task (1: no oversubscription with one thread per
        worker).
    **options
        ``tol_m``, ``max_iter``, ``min_angle_deg``, ``domain_margin`` of
        `estimation.intersect`. Failing points are always returned flagged
        (``allow_failures=True``).

    Returns
    -------
    ChunkedIntersection
        Per point bit-identical to ``intersect(models, col, row, ...)``.

    Raises
    ------
    TypeError, ValueError
        For malformed input (checked before any task is sent).
    """
    model_data = models_to_data(models)
    M = len(model_data)
    _check_common(chunk_size, retries, threads)
    options = _split_options(options)
    col = np.asarray(col, dtype=float)
    row = np.asarray(row, dtype=float)
    if col.ndim == 1:
        col, row = col[None, :], row[None, :]
    if col.shape != row.shape or col.ndim != 2 or col.shape[1] != M:
        raise ValueError(f"`col` and `row` must both have shape (N, {M}) for {M} models, got {col.shape} and "
                         f"{row.shape}")
    N = col.shape[0]
    per_point = {}
    if sigma_px is not None:
        s = np.asarray(sigma_px, dtype=float)
        per_point["sigma_px"] = (s, s.ndim == 2)
    if cov_px2 is not None:
        c = np.asarray(cov_px2, dtype=float)
        per_point["cov_px2"] = (c, c.ndim == 4)
    if h0_m is not None:
        h = np.asarray(h0_m, dtype=float)
        per_point["h0_m"] = (h, h.ndim == 1)
    for name, (a, split) in per_point.items():
        if split and a.shape[0] != N:
            raise ValueError(f"`{name}` has {a.shape[0]} rows, expected one per point ({N})")
    progress = _progress_fn(progress, "intersect_chunks")
    bounds = _chunk_bounds(N, chunk_size)
    seen_count = (~np.isnan(col) & ~np.isnan(row)).sum(axis=1)
    t0 = time.perf_counter()
    import dask

    with _client_scope(client, scheduler, n_workers) as cl:
        futures = {}
        # the chunk's arrays are embedded in its task on purpose (not scattered): the scheduler keeps them
        # until the task completes, so a task re-run after its worker died still has its data; Dask's
        # "large graph" warning (10 MB) would fire for every chunk of more than ~200,000 points
        with dask.config.set({"distributed.admin.large-graph-warning-threshold": "2GiB"}):
            for k, (a, b) in enumerate(bounds):
                payload = {"col": col[a:b].copy(), "row": row[a:b].copy()}
                for name, (arr, split) in per_point.items():
                    payload[name] = arr[a:b].copy() if split else arr
                fut = cl.submit(_intersect_task, model_data, payload, options, int(threads), retries=int(retries),
                                workers=workers, pure=False, key=f"intersect-chunk-{k}-{uuid.uuid4().hex[:8]}")
                futures[fut] = k
        values, errors = _collect(futures, progress)
    failed = tuple(ChunkFailure(k, bounds[k][0], bounds[k][1], *errors[k]) for k in sorted(errors))
    return ChunkedIntersection(_assemble(values, bounds, N, M, seen_count), bounds, failed,
                               time.perf_counter() - t0)


# ------------------------------------------------------------------ files: layout and chunks
def _fmt_of(path) -> str:
    s = str(path).lower()
    if s.endswith((".parquet", ".pq")):
        return "parquet"
    if s.endswith((".csv", ".txt")):
        return "csv"
    raise ValueError(f"`{path}`: unknown format; expected a .parquet or .csv file")


def _sources(sources) -> list[str]:
    if isinstance(sources, (str, os.PathLike)):
        s = str(sources)
        if os.path.isdir(s):
            files = sorted(glob.glob(os.path.join(s, "*.parquet")) + glob.glob(os.path.join(s, "*.csv")))
        elif any(ch in s for ch in "*?["):
            files = sorted(glob.glob(s))
        else:
            files = [s]
    else:
        files = [str(p) for p in sources]
    if not files:
        raise ValueError(f"`sources` matched no file: {sources!r}")
    for f in files:
        if not os.path.isfile(f):
            raise ValueError(f"`sources`: no such file {f!r}")
        _fmt_of(f)
    return files


def _layout(names, source) -> str:
    if "image" in names:
        need = ("point_id", "image", "col_px", "row_px")
        layout = "long"
    elif "col_px_0" in names:
        need = ("point_id", "col_px_0", "row_px_0")
        layout = "wide"
    else:
        raise ValueError(f"`{source}`: expected the long layout (point_id, image, col_px, row_px[, sigma_px]) "
                         f"or the wide one (point_id, col_px_0, row_px_0, ...); got columns {list(names)}")
    missing = [c for c in need if c not in names]
    if missing:
        raise ValueError(f"`{source}`: missing column(s) {missing} of the {layout} layout")
    return layout


def _csv_header(path) -> list[str]:
    with open(path, newline="", encoding="utf-8") as f:
        return next(csv.reader([f.readline()]), [])


def _csv_chunks(path, layout, rows_per_chunk):
    """Byte offsets of CSV chunks: each starts at a line start and, in the long layout, at a new point."""
    size = os.path.getsize(path)
    names = _csv_header(path)
    ipid = names.index("point_id")

    def pid(line):
        return next(csv.reader([line.decode("utf-8")]))[ipid]

    with open(path, "rb") as f:
        f.readline()
        data0 = f.tell()
        sample = [ln for ln in (f.readline() for _ in range(1000)) if ln.strip()]
        if not sample:
            return [(data0, size)]
        step = max(1, int(np.mean([len(ln) for ln in sample]) * rows_per_chunk))
        bounds = [data0]
        while bounds[-1] + step < size:
            f.seek(bounds[-1] + step - 1)
            f.readline()  # to the start of the next line at or after the target
            b = f.tell()
            if layout == "long" and b < size:
                first = f.readline()
                p0 = pid(first) if first.strip() else None
                while True:
                    b = f.tell()
                    line = f.readline()
                    if not line or (line.strip() and pid(line) != p0):
                        break
                b = min(b, size) if line else size
            if b >= size:
                break
            bounds.append(b)
    bounds.append(size)
    return list(zip(bounds[:-1], bounds[1:]))


def _parquet_chunks(path, layout, rows_per_chunk):
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(path)
    n = pf.metadata.num_rows
    if layout == "wide":
        edges = list(range(0, n, rows_per_chunk)) + [n]
    else:
        ids = pf.read(columns=["point_id"], use_threads=False)["point_id"].to_numpy(zero_copy_only=False)
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if n else np.zeros(0, np.int64)
        if n and np.unique(ids).size != starts.size:
            raise ValueError(f"`{path}`: the rows of each point_id must be consecutive (long layout)")
        edges = [0]
        while edges[-1] + rows_per_chunk < n:
            k = int(np.searchsorted(starts, edges[-1] + rows_per_chunk))
            if k >= starts.size:
                break
            edges.append(int(starts[k]))
        edges.append(n)
    return list(zip(edges[:-1], edges[1:])) if n else []


def measurement_chunks(sources, n_images: int, *, chunk_size: int = 250_000) -> list[ChunkSpec]:
    """Split measurement files into chunks of about ``chunk_size`` points.

    Parameters
    ----------
    sources : path, glob pattern, folder or list of paths
        Parquet (``.parquet``) or CSV (``.csv``) files, in the layouts of the
        module docstring; a folder means its ``*.parquet`` and ``*.csv``.
    n_images : int
        M, the number of models (a long-layout chunk holds about
        ``chunk_size * M`` rows).
    chunk_size : int
        Points per chunk (approximate for CSV, which is split by bytes at line
        and point boundaries).

    Returns
    -------
    list of ChunkSpec
        Chunk ids run over all files in order. No point is split between
        chunks.
    """
    import pyarrow.parquet as pq

    _check_common(chunk_size)
    specs = []
    for path in _sources(sources):
        fmt = _fmt_of(path)
        names = pq.ParquetFile(path).schema_arrow.names if fmt == "parquet" else _csv_header(path)
        layout = _layout(names, path)
        per = int(chunk_size) * (int(n_images) if layout == "long" else 1)
        ranges = _parquet_chunks(path, layout, per) if fmt == "parquet" else _csv_chunks(path, layout, per)
        for a, b in ranges:
            specs.append(ChunkSpec(len(specs), path, fmt, layout, int(a), int(b)))
    return specs


# ------------------------------------------------------------------ files: reading
def _read_table(path, fmt, start=None, stop=None):
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    if fmt == "parquet":
        pf = pq.ParquetFile(path)
        if start is None:
            return pf.read(use_threads=False)
        md = pf.metadata
        offs = np.cumsum([0] + [md.row_group(i).num_rows for i in range(md.num_row_groups)])
        groups = [i for i in range(md.num_row_groups) if offs[i] < stop and offs[i + 1] > start]
        if not groups:
            return pf.schema_arrow.empty_table()
        t = pf.read_row_groups(groups, use_threads=False)
        return t.slice(start - int(offs[groups[0]]), stop - start)
    names = _csv_header(path)
    types = {n: (pa.int64() if n == "image" else pa.float64()) for n in names if n != "point_id"}
    read = pcsv.ReadOptions(use_threads=False, column_names=names, skip_rows=1)
    conv = pcsv.ConvertOptions(column_types=types)
    if start is None:
        return pcsv.read_csv(path, read_options=read, convert_options=conv)
    with open(path, "rb") as f:
        f.seek(start)
        data = f.read(stop - start)
    read = pcsv.ReadOptions(use_threads=False, column_names=names)
    return pcsv.read_csv(pa.BufferReader(data), read_options=read, convert_options=conv)


def _f64(table, name):
    import pyarrow as pa

    a = table[name]
    if not pa.types.is_floating(a.type) and not pa.types.is_integer(a.type):
        raise ValueError(f"column `{name}` must be numeric, got {a.type}")
    return np.asarray(a.cast(pa.float64()).to_numpy(), dtype=float)


def _table_to_measurements(table, n_images, source) -> Measurements:
    names = table.column_names
    layout = _layout(names, source)
    M = int(n_images)
    if layout == "wide":
        missing = [c for m in range(M) for c in (f"col_px_{m}", f"row_px_{m}") if c not in names]
        if missing or f"col_px_{M}" in names:
            raise ValueError(f"`{source}`: the wide layout needs col_px_m, row_px_m for m = 0 .. {M - 1} "
                             f"(one per model); missing {missing}" + (", extra images" if not missing else ""))
        pid = table["point_id"].to_numpy(zero_copy_only=False)
        col = np.column_stack([_f64(table, f"col_px_{m}") for m in range(M)]).reshape(-1, M)
        row = np.column_stack([_f64(table, f"row_px_{m}") for m in range(M)]).reshape(-1, M)
        if all(f"sigma_px_{m}" in names for m in range(M)):
            sig = np.column_stack([_f64(table, f"sigma_px_{m}") for m in range(M)]).reshape(-1, M)
        elif "sigma_px" in names:
            sig = np.repeat(_f64(table, "sigma_px")[:, None], M, axis=1)
        else:
            sig = None
        return Measurements(pid, np.ascontiguousarray(col), np.ascontiguousarray(row), sig)
    ids = table["point_id"].to_numpy(zero_copy_only=False)
    if table["image"].null_count:
        raise ValueError(f"`{source}`: column `image` has empty values")
    image = table["image"].to_numpy(zero_copy_only=False).astype(np.int64)
    if image.size and (image.min() < 0 or image.max() >= M):
        raise ValueError(f"`{source}`: column `image` must index the {M} models (0 .. {M - 1}), got values "
                         f"{image.min()} .. {image.max()}")
    new = np.r_[True, ids[1:] != ids[:-1]] if ids.size else np.zeros(0, bool)
    starts = np.flatnonzero(new)
    if ids.size and np.unique(ids).size != starts.size:
        raise ValueError(f"`{source}`: the rows of each point_id must be consecutive (long layout)")
    pidx = np.cumsum(new) - 1
    N = starts.size
    flat = pidx * M + image
    if np.unique(flat).size != flat.size:
        raise ValueError(f"`{source}`: a point has two rows for the same image")
    col = np.full((N, M), np.nan)
    row = np.full((N, M), np.nan)
    col[pidx, image] = _f64(table, "col_px")
    row[pidx, image] = _f64(table, "row_px")
    sig = None
    if "sigma_px" in names:
        sig = np.full((N, M), np.nan)
        sig[pidx, image] = _f64(table, "sigma_px")
    return Measurements(ids[starts], col, row, sig)


def read_measurements(source, n_images: int, *, start: int | None = None, stop: int | None = None) -> Measurements:
    """Read a measurement file (Parquet or CSV, long or wide layout; see the module docstring).

    Parameters
    ----------
    source : path
    n_images : int
        M, the number of models; wide files must have exactly M images and
        long files image indices below M.
    start, stop : int, optional
        Only rows (Parquet) or bytes (CSV, ``start`` at a line start)
        ``[start, stop)``, as in a `ChunkSpec`.

    Returns
    -------
    Measurements

    Raises
    ------
    ValueError
        For a missing column, an image index out of range, a point whose rows
        are not consecutive or that has two rows for one image.
    """
    if (start is None) != (stop is None):
        raise ValueError("give both `start` and `stop`, or neither")
    path = str(source)
    return _table_to_measurements(_read_table(path, _fmt_of(path), start, stop), n_images, path)


def write_measurements(path, point_id, col, row, *, sigma_px=None, layout: str = "wide",
                       row_group_size: int | None = None) -> Path:
    """Write measurements in the long or wide layout (Parquet or CSV by the suffix of ``path``).

    Parameters
    ----------
    path : path
    point_id : (N,) array_like
    col, row : (N, M) array_like
        Pixels, NaN where not seen (long: no row is written there).
    sigma_px : (N, M) array_like, optional
        Pixels.
    layout : {"wide", "long"}
    row_group_size : int, optional
        Parquet rows per row group (pyarrow's default otherwise).
    """
    import pyarrow as pa

    col = np.asarray(col, float)
    row = np.asarray(row, float)
    if col.ndim != 2 or col.shape != row.shape:
        raise ValueError(f"`col` and `row` must both have shape (N, M), got {col.shape} and {row.shape}")
    N, M = col.shape
    pid = np.asarray(point_id)
    if pid.shape != (N,):
        raise ValueError(f"`point_id` must have shape ({N},), got {pid.shape}")
    sig = None if sigma_px is None else np.broadcast_to(np.asarray(sigma_px, float), (N, M))
    if layout == "wide":
        cols = {"point_id": pid}
        for m in range(M):
            cols[f"col_px_{m}"] = col[:, m]
            cols[f"row_px_{m}"] = row[:, m]
        if sig is not None:
            for m in range(M):
                cols[f"sigma_px_{m}"] = np.ascontiguousarray(sig[:, m])
    elif layout == "long":
        seen = ~np.isnan(col) & ~np.isnan(row)
        i, m = np.nonzero(seen)  # row-major: the rows of each point are consecutive
        cols = {"point_id": pid[i], "image": m.astype(np.int64), "col_px": col[i, m], "row_px": row[i, m]}
        if sig is not None:
            cols["sigma_px"] = sig[i, m]
    else:
        raise ValueError(f"`layout` must be 'wide' or 'long', got {layout!r}")
    _write_table(pa.table(cols), path, row_group_size)
    return Path(path)


# ------------------------------------------------------------------ files: results
def results_table(point_id, result):
    """The `RESULT_COLUMNS` of an `IntersectionResult` as a `pyarrow.Table`."""
    import pyarrow as pa

    cols = {"point_id": np.asarray(point_id), "lon_deg": result.lon_deg, "lat_deg": result.lat_deg,
            "h_m": result.h_m}
    for name, (i, j) in zip(RESULT_COLUMNS[4:10], _COV_TERMS):
        cols[name] = np.ascontiguousarray(result.cov_enu_m2[:, i, j])
    cols.update(status=result.status, n_obs=result.n_obs, iterations=result.iterations,
                angle_deg=result.angle_deg, chi2=result.chi2)
    return pa.table(cols)


def _write_table(table, path, row_group_size=None):
    """Write atomically (a temporary file renamed): a task killed mid-write leaves no partial file."""
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    path = str(path)
    fmt = _fmt_of(path)
    tmp = f"{path}.tmp-{uuid.uuid4().hex}"
    try:
        if fmt == "parquet":
            # no dictionary encoding: pyarrow tries it on every column first, which for float columns of
            # distinct values costs 4x the rest of the write (measured: 0.17 s vs 0.045 s per 250,000 results)
            pq.write_table(table, tmp, row_group_size=row_group_size, use_dictionary=False)
        else:
            pcsv.write_csv(table, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_results(path, point_id, result) -> Path:
    """Write an `IntersectionResult` as `RESULT_COLUMNS` (Parquet or CSV by the suffix)."""
    _write_table(results_table(point_id, result), path)
    return Path(path)


def read_results(out) -> dict:
    """Columns (`RESULT_COLUMNS` -> ndarray) of a result file, or of a folder's parts in chunk order."""
    import pyarrow as pa

    p = str(out)
    files = sorted(glob.glob(os.path.join(p, "part-*.parquet")) + glob.glob(os.path.join(p, "part-*.csv"))) \
        if os.path.isdir(p) else [p]
    if not files:
        raise ValueError(f"`out`: no part-*.parquet or part-*.csv in {p!r}")
    tables = []
    for f in files:
        t = _read_table(f, _fmt_of(f))
        if _fmt_of(f) == "csv":  # CSV reads every column as float (see _read_table): restore the integers
            t = t.cast(pa.schema([(n, pa.int64() if n in ("status", "n_obs", "iterations") else t.schema.field(n).type)
                                  for n in t.column_names]))
        tables.append(t)
    t = pa.concat_tables(tables)
    return {n: t[n].to_numpy(zero_copy_only=False) for n in t.column_names}


def _file_task(model_data, spec: ChunkSpec, out_path, sigma_px, options, threads):
    from estimation.intersection import intersect

    models = models_from_data(model_data)
    t0 = time.perf_counter()
    meas = read_measurements(spec.source, len(models), start=spec.start, stop=spec.stop)
    t1 = time.perf_counter()
    sig = meas.sigma_px if meas.sigma_px is not None else sigma_px
    with _pin_threads(threads):
        r = intersect(models, meas.col, meas.row, sigma_px=sig, solver="batch", allow_failures=True, **options)
    t2 = time.perf_counter()
    write_results(out_path, meas.point_id, r)
    t3 = time.perf_counter()
    ok = (r.status == 0) & (r.dof > 0)
    return {"path": str(out_path), "n_points": int(r.status.size), "n_ok": int(np.sum(r.status == 0)),
            "chi2_sum": float(np.sum(r.chi2[ok])), "dof_sum": int(np.sum(r.dof[ok])),
            "read_s": t1 - t0, "solve_s": t2 - t1, "write_s": t3 - t2}


def intersect_files(models, sources, out_dir, *, sigma_px=None, chunk_size: int = 250_000, out_format: str = "parquet",
                    client=None, scheduler: str | None = None, n_workers: int = 2, retries: int = 1, workers=None,
                    progress=None, threads: int = 1, **options) -> FileIntersection:
    """Intersect the points of measurement files, one Dask task per chunk, results written by the workers.

    Each task reads its chunk (only its rows or bytes), runs
    `estimation.intersect` (batch solver) and writes
    ``out_dir/part-<chunk>.<out_format>``; only file names and a few numbers
    travel through the scheduler.

    Parameters
    ----------
    models : sequence of M RPCModel
        ``image`` m (long layout) or ``col_px_m`` (wide) is ``models[m]``.
    sources : path, glob pattern, folder or list of paths
        See `measurement_chunks`.
    out_dir : path
        Created if needed; existing ``part-*`` files are removed first. Must
        be writable by the workers.
    sigma_px : float or (M,) array_like, optional
        Pixels, for files without a sigma column (default 1 px).
    chunk_size : int
        Points per task.
    out_format : {"parquet", "csv"}
    client, scheduler, n_workers, retries, workers, progress, threads, **options
        As for `intersect_chunks`.

    Returns
    -------
    FileIntersection
        `read_results` (out_dir) gives the columns; per point they are
        bit-identical to `intersect` on `read_measurements` of the whole file.
    """
    model_data = models_to_data(models)
    _check_common(chunk_size, retries, threads)
    options = _split_options(options)
    if out_format not in ("parquet", "csv"):
        raise ValueError(f"`out_format` must be 'parquet' or 'csv', got {out_format!r}")
    progress = _progress_fn(progress, "intersect_files")
    specs = measurement_chunks(sources, len(model_data), chunk_size=chunk_size)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for old in list(out.glob("part-*.parquet")) + list(out.glob("part-*.csv")):
        old.unlink()
    t0 = time.perf_counter()
    with _client_scope(client, scheduler, n_workers) as cl:
        futures = {}
        for s in specs:
            path = out / f"part-{s.chunk:06d}.{out_format}"
            fut = cl.submit(_file_task, model_data, s, str(path), sigma_px, options, int(threads),
                            retries=int(retries), workers=workers, pure=False,
                            key=f"intersect-file-chunk-{s.chunk}-{uuid.uuid4().hex[:8]}")
            futures[fut] = s.chunk
        values, errors = _collect(futures, progress)
    failed = tuple(ChunkFailure(k, specs[k].start, specs[k].stop, *errors[k], source=specs[k].source,
                                unit=specs[k].unit) for k in sorted(errors))
    done = [values[k] for k in sorted(values)]
    chi2 = sum(v["chi2_sum"] for v in done)
    dof = sum(v["dof_sum"] for v in done)
    return FileIntersection(
        out_dir=out, parts=tuple(Path(v["path"]) for v in done), chunks=tuple(specs), failed=failed,
        n_points=sum(v["n_points"] for v in done), n_ok=sum(v["n_ok"] for v in done),
        variance_factor=chi2 / dof if dof else float("nan"), seconds=time.perf_counter() - t0,
        task_seconds={k: sum(v[f"{k}_s"] for v in done) for k in ("read", "solve", "write")},
    )


# ------------------------------------------------------------------ Monte Carlo NEES
def nees_trial(models, n_points: int, sigma_px: float, seed, *, threads: int | None = None,
               **options) -> np.ndarray:
    """One NEES trial: simulate, intersect, NEES of every point.

    Draws ``n_points`` ground points over the models' common footprint
    (`studies.scenes.rpc_scene`) and Gaussian image noise of ``sigma_px``
    pixels from ``numpy.random.default_rng(seed)``, intersects them with
    ``sigma_px`` as the stated noise and returns e' C^-1 e per point, e the
    error (estimate - truth) in metres east/north/up at the truth and C the
    a-priori covariance (m^2); NaN where a point failed.

    Parameters
    ----------
    models : sequence of RPCModel, or their `models_to_data`
    n_points : int
    sigma_px : float
        Pixels.
    seed : int or numpy.random.SeedSequence
    threads : int, optional
        numba threads for this call (default: unchanged; `nees_trials` gives 1).
    **options
        Of `estimation.intersect` (``tol_m`` ...).

    Returns
    -------
    (n_points,) ndarray
    """
    from estimation.intersection import intersect
    from estimation.simulate import rpc_scene
    from factors import metres_per_degree

    if models and isinstance(next(iter(models)), dict):
        models = models_from_data(models)
    rng = np.random.default_rng(seed)
    with _pin_threads(threads):
        sc = rpc_scene(models, int(n_points), rng)
        col, row = sc.noisy(float(sigma_px), rng)
        r = intersect(models, col, row, sigma_px=float(sigma_px), allow_failures=True, **options)
    m_lon, m_lat = metres_per_degree(sc.lat_deg, sc.h_m)
    e = np.stack([(r.lon_deg - sc.lon_deg) * m_lon, (r.lat_deg - sc.lat_deg) * m_lat, r.h_m - sc.h_m], axis=-1)
    out = np.full(e.shape[0], np.nan)
    ok = r.ok
    out[ok] = np.einsum("ni,ni->n", e[ok], np.linalg.solve(r.cov_enu_m2[ok], e[ok][..., None])[..., 0])
    return out


def nees_trials(models, *, n_trials: int, n_points: int, sigma_px: float = 0.5, seed: int = 0, client=None,
                scheduler: str | None = None, n_workers: int = 2, retries: int = 1, progress=None, threads: int = 1,
                **options) -> NEESResult:
    """Monte Carlo validation of the intersection covariances: `nees_trial` x ``n_trials`` as Dask tasks.

    Trial t uses ``SeedSequence(seed).spawn(n_trials)[t]``: the numbers do not
    depend on the cluster or on which worker ran which trial.

    Parameters
    ----------
    models : sequence of RPCModel
    n_trials, n_points : int
        Tasks, and points per task.
    sigma_px : float
        Image noise simulated and stated, pixels.
    seed : int
    client, scheduler, n_workers, retries, progress, threads, **options
        As for `intersect_chunks`.

    Returns
    -------
    NEESResult

    Notes
    -----
    With the right covariance, e' C^-1 e of a linear-Gaussian estimate is
    chi2 with 3 degrees of freedom (mean 3, variance 6); the intersection is
    nonlinear but nearly linear over sub-pixel noise.
    """
    model_data = models_to_data(models)
    _check_common(None, retries, threads)
    if int(n_trials) < 1 or int(n_points) < 1:
        raise ValueError(f"`n_trials` and `n_points` must be >= 1, got {n_trials} and {n_points}")
    if not (sigma_px > 0 and np.isfinite(sigma_px)):
        raise ValueError(f"`sigma_px` must be a positive number of pixels, got {sigma_px}")
    options = _split_options(options)
    progress = _progress_fn(progress, "nees_trials")
    seeds = tuple(np.random.SeedSequence(seed).spawn(int(n_trials)))
    with _client_scope(client, scheduler, n_workers) as cl:
        futures = {cl.submit(nees_trial, model_data, int(n_points), float(sigma_px), s, threads=int(threads),
                             retries=int(retries), pure=False, **options): t for t, s in enumerate(seeds)}
        values, errors = _collect(futures, progress)
    nees = np.full((int(n_trials), int(n_points)), np.nan)
    for t, v in values.items():
        nees[t] = v
    fin = nees[np.isfinite(nees)]
    mean = float(fin.mean()) if fin.size else float("nan")
    half = 1.96 * np.sqrt(6.0 / max(fin.size, 1))
    failed = tuple(ChunkFailure(t, -1, -1, *errors[t], unit="task") for t in sorted(errors))
    return NEESResult(nees, mean, (3.0 - half, 3.0 + half), seeds, failed)


# ------------------------------------------------------------------ generic tasks
def _call(fn, args, kwargs, seed, rng_kw, threads):
    if seed is not None:
        kwargs = {**kwargs, rng_kw: np.random.default_rng(seed)}
    with _pin_threads(threads):
        return fn(*args, **kwargs)


def map_tasks(fn: Callable, args_list: Sequence, *, kwargs: dict | None = None, seed=None, rng_kw: str = "rng",
              client=None, scheduler: str | None = None, n_workers: int = 2, retries: int = 1, workers=None,
              progress=None, threads: int = 1) -> TaskResults:
    """Run ``fn(*args, **kwargs)`` for every ``args`` in ``args_list`` as independent Dask tasks.

    For independent MCMC chains (one ``emcee.EnsembleSampler`` per task),
    multi-start optimisations, or any embarrassingly parallel study.

    Parameters
    ----------
    fn : callable
        Importable on the workers (a module-level function of an installed
        module; cloudpickle sends lambdas and ``__main__`` functions by value).
    args_list : sequence of tuple
        One tuple of positional arguments per task.
    kwargs : dict, optional
        Keyword arguments for every call.
    seed : int or numpy.random.SeedSequence, optional
        If given, task i also gets ``rng=numpy.random.default_rng(child_i)``
        (keyword ``rng_kw``) with ``child_i = SeedSequence(seed).spawn(n)[i]``:
        independent streams, reproducible whatever the scheduling.
    rng_kw : str
    client, scheduler, n_workers, retries, workers, progress, threads
        As for `intersect_chunks`.

    Returns
    -------
    TaskResults
        ``values`` in the order of ``args_list``; failures (after
        ``retries``) as `ChunkFailure` with ``chunk`` the index.
    """
    if not callable(fn):
        raise TypeError(f"`fn` must be callable, got {type(fn).__name__}")
    args_list = list(args_list)
    bad = [i for i, a in enumerate(args_list) if not isinstance(a, (tuple, list))]
    if bad:
        raise TypeError(f"`args_list` items must be tuples of positional arguments; item {bad[0]} is "
                        f"{type(args_list[bad[0]]).__name__}")
    _check_common(None, retries, threads)
    kwargs = dict(kwargs or {})
    if seed is not None and rng_kw in kwargs:
        raise ValueError(f"`kwargs` already has `{rng_kw}`; drop it or `seed`")
    progress = _progress_fn(progress, "map_tasks")
    seeds = np.random.SeedSequence(seed).spawn(len(args_list)) if seed is not None else [None] * len(args_list)
    t0 = time.perf_counter()
    with _client_scope(client, scheduler, n_workers) as cl:
        futures = {cl.submit(_call, fn, tuple(a), kwargs, s, rng_kw, int(threads), retries=int(retries),
                             workers=workers, pure=False): i for i, (a, s) in enumerate(zip(args_list, seeds))}
        values, errors = _collect(futures, progress)
    failed = tuple(ChunkFailure(i, -1, -1, *errors[i], unit="task") for i in sorted(errors))
    return TaskResults([values.get(i) for i in range(len(args_list))], failed, time.perf_counter() - t0)


def _apply_batch(fn, items):
    return [fn(x) for x in items]


class DaskPool:
    """A ``pool`` for `emcee.EnsembleSampler` (or anything calling ``pool.map(fn, iterable)``) on a Dask client.

    emcee only calls ``pool.map(log_prob, walkers)`` and needs the values in
    order. A `distributed.Client` cannot be passed as is (``Client.map``
    returns futures); ``client.get_executor()`` can (its ``map`` yields
    values) but sends one task per walker. This adapter sends ``batches``
    tasks per call (default: one per worker thread), each evaluating a slice
    of the walkers, which keeps the scheduler's per-task cost (about a
    millisecond) off every walker. Parallelism inside one chain pays only
    when a log-probability costs well over a millisecond; for cheap ones run
    independent chains with `map_tasks`, or ``vectorize=True`` in emcee.

    Parameters
    ----------
    client : distributed.Client
    batches : int, optional
        Tasks per ``map`` call; default: the cluster's worker threads when
        first used.
    """

    def __init__(self, client, batches: int | None = None):
        if batches is not None and int(batches) < 1:
            raise ValueError(f"`batches` must be >= 1, got {batches}")
        self.client = client
        self.batches = batches

    def map(self, fn, iterable) -> list:
        items = list(iterable)
        if not items:
            return []
        if self.batches is None:  # asked once: a scheduler round trip per call would cost more than the batching saves
            self.batches = max(1, sum(self.client.nthreads().values()))
        n = self.batches
        parts = [p for p in np.array_split(np.arange(len(items)), min(n, len(items))) if p.size]
        futs = [self.client.submit(_apply_batch, fn, [items[i] for i in p], pure=False) for p in parts]
        return [v for part in self.client.gather(futs) for v in part]
