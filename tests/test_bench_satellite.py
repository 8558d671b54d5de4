"""The satellite benchmark (issue 15): a small smoke run in the default suite, the full run under `-m bench`.

The smoke run times nothing it asserts on: it checks that the table and the files are written and that
the new and old paths agree (the cross-checks proper are in test_ephemeris.py and test_orbit.py).
"""

from __future__ import annotations

import json

import pytest

pytest.importorskip("threadpoolctl")

from studies import bench_satellite  # noqa: E402


def test_bench_satellite_smoke(tmp_path, capsys):
    res = bench_satellite.main(["--n-gcp", "60", "--n-graph", "10", "--n-graph-numpy", "4", "--n-project", "200",
                                "--n-orbit", "10", "--n-orbit-graph", "4", "--repeat", "1", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "bench_satellite.json").read_text())
    assert saved["n_gcp"] == 60 and saved["n_orbit_graph"] == 4
    table = (tmp_path / "bench_satellite.md").read_text()
    assert table.startswith("Satellite rigorous models") and "load average" in table
    assert "adjust_corrections" in capsys.readouterr().out
    # one answer from two paths
    assert res["adjust_max_diff_sigmas"] < 1e-6 and res["adjust_max_cov_rel_diff"] < 1e-6
    assert res["adjust_max_diff_sigmas_vs_original"] < 1e-6
    assert res["project_max_diff_px"] < 1e-7
    assert res["orbit_fixed_max_diff_sigmas"] < 1e-6 and res["orbit_cov_max_diff_sigmas"] < 1e-6


@pytest.mark.bench
def test_bench_satellite_targets():
    """Issue 15 targets, one thread: 2,000-GCP adjustment <= 1 s; projection >= 5x faster per point.

    Wall-clock targets: they need the machine not overloaded (the table prints the load average)."""
    res = bench_satellite.main([])
    assert res["adjust_batch_s"] <= 1.0
    assert res["project_speedup"] >= 5.0
    assert res["orbit_cov_speedup_lower_bound"] > 1.0
    assert res["adjust_max_diff_sigmas"] < 1e-6 and res["orbit_fixed_max_diff_sigmas"] < 1e-6
