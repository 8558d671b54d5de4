"""The RPC benchmark: a quick smoke run in the default suite, the full run under `-m bench`."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("rasterio")
pytest.importorskip("threadpoolctl")

from studies import bench_rpc  # noqa: E402


def test_bench_rpc_smoke(tmp_path):
    res = bench_rpc.main(["--n-project", "2000", "--n-localize", "2000", "--repeat", "1", "--single-calls", "20",
                          "--single-blocks", "2", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "bench_rpc.json").read_text())
    assert saved["n_project"] == 2000
    md = (tmp_path / "bench_rpc.md").read_text()
    assert md.startswith("RPC ") and "One point per call" in md
    # single-point costs, ours and the all-parallel baseline, with one thread (and two where numba has them)
    for task in ("project", "project_jacobian", "localize"):
        assert saved[f"single_{task}_us_1t"] > 0 and saved[f"single_{task}_parallel_us_1t"] > 0
    assert len(saved["single_load_before"]) == 3
    # GDAL solved the same points and agrees with our solution (its 0.1 px threshold: within 1 m)
    assert res["gdal_localize_1e-7px_solved"] == 1.0
    assert res["gdal_localize_1e-7px_max_err_m"] < 1e-5


def test_parallel_kernels_baseline_is_restored():
    from factors import _rpc_kernels as k

    before = k.project_kernel
    with bench_rpc.parallel_kernels():
        assert k.project_kernel is before.parallel
    assert k.project_kernel is before


@pytest.mark.bench
def test_bench_rpc_targets():
    """Issue targets, single-threaded: projection >= 5x GDAL, localisation to 1e-7 px >= 2x GDAL at 0.1 px;
    issue 15: one point projected in at most 50 us with any numba thread count."""
    res = bench_rpc.main([])
    assert res["project_ratio_vs_gdal_1t"] >= 5.0
    assert res["localize_ratio_vs_gdal_0.1px_1t"] >= 2.0
    for k in [k for k in res if k.startswith("single_project_us_")]:
        assert res[k] <= 50.0, k
