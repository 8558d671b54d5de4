"""The intersection benchmark: a smoke run in the default suite, the full run under `-m bench`."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("threadpoolctl")

from studies import bench_intersection  # noqa: E402


def test_bench_intersection_smoke(tmp_path, monkeypatch):
    from estimation import intersection

    monkeypatch.setattr(intersection, "CHUNK_POINTS", 1024)  # several chunks inside the one call
    res = bench_intersection.main(["--n", "3000", "--n-sub", "5", "--n-large", "5000", "--loop-chunk", "2000",
                                   "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "bench_intersection.json").read_text())
    assert saved["n"] == 3000
    # the three solvers found the same points (least_squares at its default tolerances)
    assert res["gtsam_max_diff_m"] < 1e-6
    assert res["lsq_max_diff_m"] < 1e-3
    # one call in chunks, one pass and the loop gave the same numbers
    assert saved["chunking"]["identical"] and saved["chunking"]["chunk_points"] == 1024
    assert "results identical: True" in (tmp_path / "bench_intersection.md").read_text()


@pytest.mark.bench
def test_bench_intersection_targets():
    """Issue targets: 1e6 two-ray points with covariances in < 10 s, >= 100x faster per point than least_squares."""
    res = bench_intersection.main([])
    assert res["batch_s"] < 10.0
    assert res["ratio_vs_lsq"] >= 100.0


@pytest.mark.bench
def test_bench_intersection_chunking_target():
    """Issue 15: one call on 10 million points no slower than a loop over 250,000-point slices (10 % noise)."""
    res = bench_intersection.main(["--n-sub", "20", "--n-large", "10000000"])["chunking"]
    assert res["identical"]
    assert res["loop_over_one_call"] >= 0.9
