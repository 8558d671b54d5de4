"""usgscsm cameras in adjustments (studies.csm_adjustment, studies.csm_scenes): the CTX stereo
pair on Mars adjusted with calibrated covariances, the combinations a few GCPs leave
undetermined, and the command line on a CSM block with usgscsm states written back.

Truths: simulations with known parameters (NEES in its chi-square band), the geometry of a
line scanner (in-track position against pitch: both move the ground by metres per metre in
usgscsm's units), usgscsm's own conventions (states loaded by test_csm_state.py).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimation.cli import main
from estimation.triangulation import read_block, write_block
from factors.csm import read_csm
from factors.sensors.csm_sensor import LINE_SCAN_PARAMS
from studies.csm_adjustment import identifiability, monte_carlo
from studies.csm_scenes import ctx_stereo_pair, simulate_csm_block


def test_the_second_view_looks_at_the_first_ones_centre():
    """Both image centres see the same ground point, and their rays meet there at the angle the
    two sensor positions subtend (0.15 rad: CTX looks 28 degrees off nadir, so the 60 km
    baseline is 53 km across the ray and the second view's slant range is longer)."""
    first, second, frame = ctx_stereo_pair()
    assert second.params[1] == 60e3
    L, S = first.n_lines / 2.0, first.n_samples / 2.0
    g1 = np.array(first.image_to_ground_ecef(L, S, 0.0))
    g2 = np.array(second.image_to_ground_ecef(L, S, 0.0))
    assert np.linalg.norm(g1 - g2) < 0.1 * first.gsd_m
    p1, d1 = first.image_to_remote_imaging_locus(L, S)
    p2, d2 = second.image_to_remote_imaging_locus(L, S)
    assert np.linalg.norm(p2 - p1) == pytest.approx(60e3, rel=1e-9)
    angle = np.arccos(np.clip(d1 @ d2, -1, 1))
    u1, u2 = (g1 - p1) / np.linalg.norm(g1 - p1), (g1 - p2) / np.linalg.norm(g1 - p2)
    assert angle == pytest.approx(np.arccos(u1 @ u2), rel=1e-5) and angle > 0.1


def test_adjusted_csm_cameras_have_calibrated_covariances():
    """20 trials (the study's 100: ``pytest -m slow``): mean NEES of the 32 parameters in its
    99 % band; the check points' NEES per dof near 1."""
    r = monte_carlo(20, seed=3)
    assert r.calibrated, (r.mean, r.band)
    assert 0.7 < r.check_nees_mean < 1.4


@pytest.mark.slow
def test_adjusted_csm_cameras_have_calibrated_covariances_over_100_trials():
    r = monte_carlo(100, seed=0)
    assert r.calibrated, (r.mean, r.band)
    assert 0.85 < r.check_nees_mean < 1.15


def test_a_handful_of_gcps_cannot_separate_in_track_position_from_pitch():
    """Five GCPs (10 observations) and 16 parameters: the weakest direction is null and pairs
    the phi (pitch) bias with the in-track position bias at about -1 m per m (both displace the
    ground by their value, usgscsm scaling angles by the flying height)."""
    weak = identifiability(n_gcp=5)
    w = weak[0]
    assert w.relative_eigenvalue < 1e-12 and not np.isfinite(w.sd_pivot)
    names = ("phi_bias", "it_pos_bias")
    assert w.pivot in names
    other = names[1 - names.index(w.pivot)]
    ratio = w.step[LINE_SCAN_PARAMS.index(other)]
    assert ratio == pytest.approx(-1.0, abs=0.1), w.description
    # the rest of the direction is smaller (the pair carries it)
    rest = np.delete(np.abs(w.step), [LINE_SCAN_PARAMS.index(n) for n in names])
    assert rest.max() < 0.5, w.description


def test_the_command_line_adjusts_a_csm_block_and_writes_usgscsm_states(tmp_path):
    first, second, frame = ctx_stereo_pair()
    sc = simulate_csm_block(np.random.default_rng(5), [first, second], frame, n_tie=60)
    written = write_block(sc.block, tmp_path / "ctx.json")
    assert (tmp_path / "ctx0.csm_state.json").is_file() and len(written) == 3
    back = read_block(tmp_path / "ctx.json")
    assert back.frame == frame and back.frame.ellipsoid.name == "Mars"
    out = tmp_path / "out"
    assert main(["triangulate", str(tmp_path / "ctx.json"), "--out", str(out), "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert "Mars ellipsoid" in rep["vertical_datum"]["outputs"]
    assert not (out / "points.geojson").exists()  # GeoJSON is WGS84 (RFC 7946)
    adj = read_csm(out / "models" / "ctx0.csm_state.json")
    est = {p["image"]: p for p in rep["parameters"]}["ctx0"]
    assert adj.params[0] == pytest.approx(est["it_pos_bias"]["value"], abs=1e-9)
    # the state carries the posterior sd of each free parameter
    cov = np.array(adj.state["m_covariance"], float).reshape(16, 16)
    assert np.sqrt(cov[0, 0]) == pytest.approx(est["it_pos_bias"]["sd"], rel=1e-9)
    # RPCs are WGS84 models: regenerating them for Mars is refused before any work
    assert main(["triangulate", str(tmp_path / "ctx.json"), "--out", str(tmp_path / "o2"), "--write-rpc"]) == 2
    assert not (tmp_path / "o2").exists()


def test_a_block_mixing_bodies_is_refused_naming_the_image():
    from estimation.triangulation import Block, BlockImage
    from factors import read_rpc
    from tests.conftest import rpc_path

    first, second, frame = ctx_stereo_pair()
    sc = simulate_csm_block(np.random.default_rng(0), [first, second], frame, n_tie=10)
    rpc = read_rpc(rpc_path("s2p_phr1a_calanques1_RPC.XML"))
    images = sc.block.images[:1] + (BlockImage("pleiades", "rpc", rpc),)
    with pytest.raises(ValueError, match="image 'pleiades': an RPC is defined on WGS84, but the frame is on Mars"):
        Block(images, sc.block.points, sc.block.observations, frame=frame)
