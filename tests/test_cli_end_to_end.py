"""The command line end to end, as a user runs it (subprocess), on the bundled data."""

from __future__ import annotations

import json
import subprocess
import sys

from .conftest import rpc_path


def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "estimation.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_demo_runs_and_names_its_report(tmp_path):
    out = tmp_path / "demo"
    p = _run("demo", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert str((out / "report.html").resolve()) in p.stdout
    rep = json.loads((out / "report.json").read_text())
    # the simulated ~10 m bias is repaired to the image-noise level horizontally
    s = rep["check_points"]["summary"]
    assert max(s["rmse_e_m"], s["rmse_n_m"]) < 1.0
    assert rep["gcp_rms_px_after"] < rep["gcp_rms_px_before"] / 5


def test_malformed_gcp_file_fails_cleanly_and_writes_nothing(tmp_path):
    bad = tmp_path / "gcps.csv"
    bad.write_text("id,lon_deg,lat_deg,h_m,col_px_0,row_px_0\nA,5.5,forty-three,100,1,2\n")
    out = tmp_path / "out"
    p = _run("refine", str(rpc_path("s2p_phr1a_calanques1_RPC.XML")), "--gcps", str(bad), "--out", str(out))
    assert p.returncode == 2
    assert "gcps.csv: line 2" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


def test_every_subcommand_has_complete_help():
    for cmd in (["rpc", "info"], ["rpc", "check"], ["rpc", "project"], ["rpc", "localize"], ["rpc", "convert"],
                ["intersect"], ["refine"], ["triangulate"], ["fit-rpc"], ["demo"], ["study"]):
        p = _run(*cmd, "--help")
        assert p.returncode == 0 and "usage:" in p.stdout, cmd


def test_the_bundled_example_block_runs_and_its_check_points_agree(tmp_path):
    """`sensorgraph triangulate studies/data/example_block/block.json`: exit 0, every image
    adjusted, and the 8 check points (their coordinates are the simulation's truth) within
    their covariances: joint NEES p-value above 0.001."""
    from studies.make_example_block import OUT

    p = _run("triangulate", str(OUT / "block.json"), "--out", str(tmp_path / "tri"))
    assert p.returncode == 0, p.stderr
    rep = json.loads((tmp_path / "tri" / "report.json").read_text())
    assert {e["image"] for e in rep["refined_models"]} == {"wv1_a", "wv1_b", "spot", "rpc_1", "rpc_2", "air"}
    s = rep["check_points"]["summary"]
    assert s["n"] == 8 and s["joint_nees_p_value"] > 1e-3, s
