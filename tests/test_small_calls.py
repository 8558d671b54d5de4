"""Serial and parallel compilations of the numba kernels (issue 15): same numbers, right dispatch.

Each kernel of `factors._rpc_kernels` and `estimation._intersection_kernels`
is one loop body compiled with ``parallel=True`` and serially
(`SizeDispatch`); calls below a size threshold run the serial one. Here
both compilations run on the same random inputs at sizes around the
thresholds and must agree bit for bit (the points are independent and
fastmath is off), including the status codes; the model methods give the
same results whichever path they take. No timings: the speed is measured
by ``studies.bench_rpc``.
"""

from __future__ import annotations

import numba
import numpy as np
import pytest

from estimation import _intersection_kernels as _ik
from estimation.intersection import _initial_guess, _prepare, _Sub
from factors import _rpc_kernels as _k
from factors import metres_per_degree, read_rpc
from studies.scenes import rpc_scene

from .conftest import rpc_path

RPC_KERNELS = ("project_kernel", "project_jacobian_kernel", "localize_first_step_kernel", "localize_kernel")


@pytest.fixture(scope="module")
def model():
    return read_rpc(rpc_path("s2p_phr1a_calanques1_RPC.XML"))


def _sizes(threshold):
    return (1, 3, threshold - 1, threshold, threshold + 5)


def _kernel_inputs(name, m, n, rng):
    """Arguments (inputs and fresh outputs) of kernel ``name`` for n random points.

    Points reach 1.5 scales beyond the model's box (denominators and
    localisation then fail at some), and a few inputs are NaN.
    """
    u = rng.uniform(-1.5, 1.5, (3, n))
    nan = rng.random(n) < 0.01
    u[0, nan] = np.nan
    if name in ("project_kernel", "project_jacobian_kernel"):
        lon = m.long_off + m.long_scale * u[0]
        lat = m.lat_off + m.lat_scale * u[1]
        h = m.height_off + m.height_scale * u[2]
        outs = [np.empty(n), np.empty(n)]
        if name == "project_jacobian_kernel":
            outs.append(np.empty((n, 2, 3)))
        outs.append(np.empty(n, np.bool_))
        return (lon, lat, h, m._offs, m._coef, 1e-10, *outs)
    col = m.samp_off + m.samp_scale * u[0]
    row = m.line_off + m.line_scale * u[1]
    h = m.height_off + m.height_scale * u[2]
    if name == "localize_first_step_kernel":
        return (col, row, h, m._offs, m._coef, m._guess, np.empty(n), np.empty(n), np.empty(n))
    # starts 1e-9 to 1 normalised units off and a cap of 2 iterations: converged, capped and
    # non-finite points (status 0, 1, 4)
    off = 10.0 ** rng.uniform(-9, 0, (2, n)) * rng.standard_normal((2, n))
    L0 = u[0] + off[0]
    P0 = u[1] + off[1]
    outs = [np.empty(n), np.empty(n), np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64)]
    return (col, row, h, m._offs, m._coef, L0, P0, 1e-8, 2, 3, *outs)


def _run(fn, args):
    """Call ``fn`` on copies of the outputs of ``args``; return those outputs."""
    args = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
    fn(*args)
    return [a for a in args if isinstance(a, np.ndarray)]


@pytest.mark.parametrize("name", RPC_KERNELS)
def test_serial_and_parallel_rpc_kernels_agree_bitwise(model, name):
    d = getattr(_k, name)
    assert isinstance(d, _k.SizeDispatch)
    rng = np.random.default_rng(150)
    for n in _sizes(d.serial_below):
        args = _kernel_inputs(name, model, n, rng)
        a = _run(d.serial, args)
        b = _run(d.parallel, args)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y, err_msg=f"{name}, {n} points")
    if name == "localize_kernel":
        # the random inputs exercised every exit of the iteration
        assert set(np.unique(a[-1]).tolist()) >= {0, 1, 4}


@pytest.fixture(scope="module")
def stereo_step_inputs():
    """Inputs of `gn_step_kernel` for 2,100 noisy two-image points, at their first guess."""
    models = [read_rpc(rpc_path(f"s2p_phr1a_calanques{i}_RPC.XML")) for i in (1, 3)]
    rng = np.random.default_rng(151)
    scene = rpc_scene(models, 2100, rng)
    col, row = scene.noisy(0.5, rng)
    col[::50, 1] = np.nan  # some points seen once: singular normal matrices
    row[::50, 1] = np.nan
    p = _prepare(models, col, row, 0.5, None)
    idx = np.arange(col.shape[0])
    lon, lat, h, _ = _initial_guess(p, None, idx)
    return _Sub.of(p, idx), lon, lat, h


@pytest.mark.parametrize("details", [False, True])
def test_serial_and_parallel_gn_step_agree_bitwise(stereo_step_inputs, details):
    sub, lon, lat, h = stereo_step_inputs
    d = _ik.gn_step_kernel
    M = sub.col.shape[1]
    assert d.serial_below % M == 0
    for n in (1, 2, d.serial_below // M - 1, d.serial_below // M, d.serial_below // M + 1):
        m_lon, m_lat = metres_per_degree(lat[:n], h[:n])
        active = np.ones(n, bool)
        active[1::7] = False
        shape = (n, M) if details else (1, 1)
        outs = [np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan), np.full(n, np.nan), np.zeros(n, bool),
                np.full(shape + (2,), np.nan), np.full(shape + (3,), np.nan)]
        args = (lon[:n], lat[:n], h[:n], sub.col[:n], sub.row[:n], sub.seen[:n], sub.W[:n], sub.offs, sub.coef,
                m_lon, m_lat, active, details, *outs)
        a = _run(d.serial, args)
        b = _run(d.parallel, args)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y, err_msg=f"{n} points")
    assert not a[-3].all()  # some singular (seen once) or inactive points were met


def test_dispatch_by_size_and_thread_count(monkeypatch):
    """Below the threshold, or with one numba thread, the serial compilation runs."""
    d = _k.project_kernel
    calls = []
    monkeypatch.setattr(d, "serial", lambda *a: calls.append("serial"))
    monkeypatch.setattr(d, "parallel", lambda *a: calls.append("parallel"))
    monkeypatch.setattr(d, "serial_below", 10)
    saved = numba.get_num_threads()
    try:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        d(np.zeros(9))
        d(np.zeros(10))
        numba.set_num_threads(1)
        d(np.zeros(10))
    finally:
        numba.set_num_threads(saved)
    expected = ["serial", "parallel" if numba.config.NUMBA_NUM_THREADS > 1 else "serial", "serial"]
    assert calls == expected


def test_gn_step_threshold_counts_observations(monkeypatch):
    d = _ik.gn_step_kernel
    calls = []
    monkeypatch.setattr(d, "serial", lambda *a: calls.append("serial"))
    monkeypatch.setattr(d, "parallel", lambda *a: calls.append("parallel"))
    monkeypatch.setattr(d, "serial_below", 12)
    monkeypatch.setattr(numba, "get_num_threads", lambda: 2)
    lon = np.zeros(4)
    d(lon, lon, lon, np.zeros((4, 2)))  # 8 observations
    d(lon, lon, lon, np.zeros((4, 3)))  # 12 observations
    assert calls == ["serial", "parallel"]


def test_the_two_compilations_have_their_own_cache_entries():
    """numba's disk cache keys on the function's name, not on ``parallel``: the names must differ."""
    names = set()
    for d in [getattr(_k, n) for n in RPC_KERNELS] + [_ik.gn_step_kernel]:
        names |= {d.serial.py_func.__qualname__, d.parallel.py_func.__qualname__}
        assert d.serial.targetoptions.get("parallel") in (None, False)
        assert d.parallel.targetoptions["parallel"]
    assert len(names) == 2 * (len(RPC_KERNELS) + 1)


@pytest.mark.parametrize("path", ["serial", "parallel"])
def test_model_methods_are_the_same_on_either_path(load_rpc, monkeypatch, path):
    """RPCModel.project / project_jacobian / localize forced onto one path equal the default
    result, status codes of failing points included (GDAL #6162 model: statuses 5 and 4)."""
    m = load_rpc("gdal_transformer11_rpc.json")
    col = np.array([100.0, -0.5, 200.0, np.nan])
    row = np.array([100.0, -0.5, 300.0, 5.0])
    h = np.array([1110.0, 4000.0, 1120.0, 1110.0])
    ref = m.localize(col, row, h, full_output=True)
    lon, lat = ref.lon_deg[[0, 2]], ref.lat_deg[[0, 2]]
    ref_p = m.project_jacobian(lon, lat, h[[0, 2]])
    for name in RPC_KERNELS:
        d = getattr(_k, name)
        monkeypatch.setattr(d, "serial_below", 0 if path == "parallel" else 2**62)
    if path == "parallel":
        monkeypatch.setattr(numba, "get_num_threads", lambda: 2)
    r = m.localize(col, row, h, full_output=True)
    for f in ("lon_deg", "lat_deg", "converged", "residual_px", "iterations", "status"):
        np.testing.assert_array_equal(getattr(r, f), getattr(ref, f), err_msg=f)
    assert r.status.tolist() == [0, 5, 0, 4]
    for x, y in zip(m.project_jacobian(lon, lat, h[[0, 2]]), ref_p):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(m.project(lon, lat, h[[0, 2]]), ref_p[:2])
