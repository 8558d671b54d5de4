"""The Denver-style mixed-sensor block (`studies.mixed_block`): the scene against its own truth, then
the block engine on it.

Six images of five sensor models over the footprint of the real WorldView-1
image: the real ephemeris/attitude support data (``wv1_a``), the same turned
by 90 deg about the vertical (``wv1_b``), a Keplerian SPOT-like image, two
RPCs fitted to IKONOS-like pushbrooms and an aerial frame. Every parameter
error is drawn from the a-priori sigmas the adjustment uses, so the check
points' NEES and the parameters' NEES per sensor kind are chi-square.

The scene tests need no adjustment: the observations are the true
projections plus the stated noise (the RPC truth cross-checked with the
fitted RPC itself, the ephemeris truth with the raw `EphemerisModel`), every
point is fixed by its rays, every ray of a blunder candidate is checked by
the others, and the two WorldView passes converge by more than 20 deg.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from studies import mixed_block as mb

SEED = 3


def _chi2_band(dof, p=1e-3):
    """Two-sided (1 - p) interval of chi2(dof)."""
    return stats.chi2.ppf(p / 2, dof), stats.chi2.isf(p / 2, dof)


@pytest.fixture(scope="module")
def scene():
    return mb.make_mixed_block(SEED)


# ------------------------------------------------------------------ the scene alone
def test_observations_are_true_projections_plus_noise(scene):
    """Good observations: truth projection + N(0, 0.5 px) (RMS within 10 %, none beyond 5 sigma);
    blunders 5-50 px (up to the noise), one per point at most, only in tie points with >= 3 rays."""
    b = scene.block
    o = b.observations
    d = np.zeros((o.point.size, 2))
    for m, im in enumerate(b.images):
        k = o.image == m
        pr = scene.truth_sensors[im.id].project(scene.truth_enu[o.point[k]])
        assert pr.ok.all()
        d[k] = np.column_stack([o.col[k] - pr.col, o.row[k] - pr.row])
    good = ~scene.blunder
    sigma = o.sigma_px[0]
    assert np.all(np.abs(d[good]) < 5 * sigma)
    assert abs(np.sqrt(np.mean(d[good] ** 2)) / sigma - 1) < 0.1
    size = np.linalg.norm(d[scene.blunder], axis=1)
    assert size.min() > 5 - 4 * sigma and size.max() < 50 + 4 * sigma
    n_rays = np.bincount(o.point, minlength=len(b.points.ids))
    bp = o.point[scene.blunder]
    assert np.unique(bp).size == bp.size
    assert np.all(b.points.role[bp] == "tie") and np.all(n_rays[bp] >= 3)
    assert scene.blunder.sum() == round(0.07 * o.point.size)


def test_truth_against_the_raw_models(scene):
    """Independent of the sensor adapters: the RPC truth is the fitted RPC itself (the vendor model
    plus its true shift reproduces it), the ephemeris truth the raw model with the true corrections;
    only the free parameters differ from the nominal."""
    from factors.ephemeris import CORRECTION_NAMES

    b = scene.block
    fr = b.frame
    models = mb.mixed_models()
    P = scene.truth_enu[:50]
    lon, lat, h = fr.enu2geodetic(P)
    for m, im in enumerate(b.images):
        true = scene.truth_sensors[im.id]
        pr = true.project(P)
        kind, raw, _ = models[im.id]
        assert im.sensor == kind == scene.kinds[im.id]
        if kind == "rpc":
            c, r = raw.project(lon, lat, h)
            np.testing.assert_allclose(np.c_[pr.col, pr.row], np.c_[c, r], atol=1e-6)
        elif kind == "ephemeris":
            v = np.zeros(len(CORRECTION_NAMES))
            for n, x in zip(true.param_names, scene.truth_params[im.id]):
                v[CORRECTION_NAMES.index(n)] = x
            c, r = raw.with_corrections(v).project(lon, lat, h)
            np.testing.assert_allclose(np.c_[pr.col, pr.row], np.c_[c, r], atol=1e-6)
        nominal = im.make_sensor(fr)
        assert tuple(nominal.param_names) == tuple(true.param_names)
        free = mb.ORBIT_FREE if kind == "orbit" else mb.EPHEMERIS_FREE if kind == "ephemeris" else true.param_names
        assert set(true.param_names) == set(free)
        np.testing.assert_array_equal(scene.truth_params[im.id], true.params)
        assert np.all(true.params != nominal.params)  # rpc: nominal shift 0, truth the drawn shift


def test_every_point_is_determined_and_every_candidate_ray_checked(scene):
    """Criteria (1) and (2) of the study at the true geometry; GCPs in every image that sees them;
    all points inside the WorldView-1 image; check points with 3-5 rays, tie points with 2-5."""
    b = scene.block
    o = b.observations
    sigma = o.sigma_px[0]
    role = b.points.role
    A = {im.id: scene.truth_sensors[im.id].project_jacobians(scene.truth_enu).J_point / sigma for im in b.images}
    ids = [im.id for im in b.images]
    pa = scene.truth_sensors["wv1_a"].project(scene.truth_enu)  # every point inside the real image
    n_cols, n_rows = scene.image_sizes["wv1_a"]
    assert pa.ok.all() and np.all((pa.col > 0) & (pa.col < n_cols - 1) & (pa.row > 0) & (pa.row < n_rows - 1))
    for i in range(len(role)):
        ims = o.image[o.point == i]
        Ai = np.stack([A[ids[m]][i] for m in ims])
        U = np.einsum("mki,mkj->ij", Ai, Ai)
        assert np.linalg.eigvalsh(U)[0] > mb.MAX_POINT_SIGMA_M**-2
        if role[i] == "check":
            assert 3 <= ims.size <= 5
        elif role[i] == "tie":
            assert 2 <= ims.size <= 5
            if ims.size >= 3:
                Ui = np.linalg.inv(U)
                for a in Ai:
                    R = np.eye(2) - a @ Ui @ a.T
                    assert np.linalg.eigvalsh(R)[0] >= mb.MIN_RAY_REDUNDANCY - 1e-12
    gcp = np.flatnonzero(role == "gcp")
    assert gcp.size == 8 and np.all(b.points.cov_enu_m2[gcp] == np.eye(3) * 0.3**2)
    assert (role == "check").sum() == 15 and (role == "tie").sum() == 300
    assert np.all(np.isnan(b.points.lon_deg[role == "tie"]))


def test_stereo_geometry_and_footprints(scene):
    """wv1_b converges with wv1_a by 35 deg (> 20 deg at every common point, from the lines of sight
    of the two sensors); the SPOT and both RPC images contain the whole WorldView-1 footprint; the
    aerial frame sees part of it; every image has observations."""
    b = scene.block
    o = b.observations
    fr = b.frame
    ts = scene.truth_sensors
    both = np.intersect1d(o.point[o.image == 0], o.point[o.image == 1])
    assert both.size >= 50
    conv = mb.convergence_deg(ts["wv1_a"], ts["wv1_b"], scene.truth_enu[both])
    assert conv.min() > 20 and abs(np.median(conv) - 35) < 2
    # the WV1 footprint corners (inset by 1 %) at the frame height
    s = mb.mixed_models()["wv1_a"][1].support
    c = np.array([0.01, 0.99, 0.99, 0.01]) * (s.n_cols - 1)
    r = np.array([0.01, 0.01, 0.99, 0.99]) * (s.n_rows - 1)
    corners, st = ts["wv1_a"].localize(c, r, np.full(4, mb.FRAME_H_M))
    assert np.all(st == 0)
    for name in ("spot", "rpc_1", "rpc_2"):
        pr = ts[name].project(corners)
        n_cols, n_rows = scene.image_sizes[name]
        assert pr.ok.all() and np.all((pr.col > 0) & (pr.col < n_cols - 1) & (pr.row > 0) & (pr.row < n_rows - 1))
    per_image = np.bincount(o.image, minlength=len(b.images))
    assert np.all(per_image >= 30), per_image
    assert per_image[-1] < 0.5 * len(b.points.ids)  # the aerial frame covers only part of the area
    assert fr.lat_deg == pytest.approx(50.95, abs=0.01)


# ------------------------------------------------------------------ the block engine
@pytest.fixture(scope="module")
def adjusted(scene):
    from estimation.triangulation import triangulate

    return triangulate(scene.block)


def test_block_finds_the_blunders_and_is_consistent(scene, adjusted):
    """One seed: >= 95 % of the blunders found, <= 1 % of the good observations rejected, the joint
    check-point NEES inside the two-sided 99.99 % band of chi2(45) (mean 0.4-1.9 per dof), the
    adjustment converged and clean."""
    res = adjusted
    r = mb.evaluate(scene, res)
    assert r["found"] >= 0.95 * r["blunders"], r
    assert r["false_alarms"] <= 0.01 * r["good"], r
    assert r["check_n"] == 15 and r["check_nees_dof"] == 45
    lo, hi = _chi2_band(r["check_nees_dof"], 1e-4)
    assert lo < r["check_nees"] < hi, r
    assert res.converged and res.clean
    assert set(r["param_nees"]) == {"ephemeris", "orbit", "rpc", "frame"}
    assert {im.id: im.param_names for im in res.images}["spot"] == mb.ORBIT_FREE


@pytest.mark.slow
def test_many_seeds_detection_and_nees():
    """20 seeds: pooled detection >= 98 %, false rejections <= 0.5 %, the summed check-point NEES
    chi2(900) and the summed parameter NEES of each sensor kind chi2(its dof) (two-sided 99.9 %
    bands), every adjustment converged."""
    from estimation.triangulation import triangulate

    rows = []
    for seed in range(100, 120):
        sc = mb.make_mixed_block(seed)
        res = triangulate(sc.block)
        assert res.converged, seed
        rows.append(mb.evaluate(sc, res))
    s = mb.summary(rows)
    assert s["found_rate"] >= 0.98 and s["false_rate"] <= 0.005, s
    # points whose blunder could not be located go whole: fewer than one in ten blunders' points
    assert s["unlocatable_points"] <= 0.1 * s["blunders"], s
    lo, hi = _chi2_band(s["check_nees"]["dof"])
    assert lo < s["check_nees"]["sum"] < hi, s["check_nees"]
    # every check point estimated but those rejected whole (a blunder that could not be located)
    assert s["check_nees"]["dof"] == 3 * sum(r["check_n"] for r in rows) >= 0.95 * 20 * 45
    for kind, v in s["param_nees"].items():
        lo, hi = _chi2_band(v["dof"])
        assert lo < v["sum"] < hi, (kind, v)


# ------------------------------------------------------------------ one answer from two backends
FOLD_ATOL_PX = 1e-6  # a shift folded into the RPC's offsets: exact up to rounding of the offsets
RPC_OF_EPHEMERIS_RMS_PX = 0.2  # regenerated cubic of the real WV1 model (twice the vendor cubic's 0.09 px RMS)
RPC_OF_SMOOTH_MODEL_PX = 0.01  # regenerated cubic of a smooth simulated model (orbit, frame), max over points
AGREE_REL = 1e-6  # Schur vs GTSAM: estimates in units of their sd, covariances relative to the largest entry


@pytest.fixture(scope="module")
def plain_pair(scene):
    """The block without blunder handling (one plain adjustment) by both linear-system backends."""
    from estimation.triangulation import triangulate

    kw = dict(robust=None, snooping_alpha=None)
    return triangulate(scene.block, backend="gtsam", **kw), triangulate(scene.block, backend="schur", **kw)


def test_schur_backend_equals_gtsam_for_every_sensor_kind(plain_pair):
    """Per image (one of each kind: ephemeris x2, orbit, rpc x2, frame): estimates within 1e-6 sd,
    the image's covariance block within 1e-6 of its largest entry; every point's 3 x 3 covariance too."""
    g, s = plain_pair
    kinds = set()
    for a, b in zip(g.images, s.images):
        kinds.add(a.sensor)
        sd = a.sigmas
        np.testing.assert_array_less(np.abs(b.values - a.values), AGREE_REL * sd, err_msg=a.id)
        np.testing.assert_allclose(b.cov, a.cov, rtol=0, atol=AGREE_REL * np.abs(a.cov).max(), err_msg=a.id)
    assert kinds == {"ephemeris", "orbit", "rpc", "frame"}
    np.testing.assert_allclose(s.cov_params, g.cov_params, rtol=0, atol=AGREE_REL * np.abs(g.cov_params).max())
    ok = np.isfinite(g.points_cov_enu_m2).all(axis=(1, 2)) & (np.abs(g.points_cov_enu_m2).sum(axis=(1, 2)) > 0)
    C = g.points_cov_enu_m2[ok]
    rel = np.abs(s.points_cov_enu_m2[ok] - C).max(axis=(1, 2)) / np.abs(C).max(axis=(1, 2))
    assert rel.max() < AGREE_REL, (rel.max(), np.array(g.point_ids)[ok][rel.argmax()])


# ------------------------------------------------------------------ the block file and the command line
def test_block_file_and_command_line_with_ephemeris_and_orbit(scene, tmp_path, capsys):
    """The block with ephemeris and orbit images written as a block file (support files beside it)
    reads back bit for bit; ``sensorgraph triangulate`` on it writes the adjusted models in their
    support formats (read back: the adjusted parameters bit for bit), RPCs regenerated from the
    adjusted rigorous models (``--write-rpc``: to 0.01 px for the smooth simulated models, to the
    vendor cubic's accuracy for the real WorldView-1 attitude), and a report listing
    every image's corrections with sigmas and the combinations left to the priors."""
    import json

    from estimation.cli import main
    from estimation.triangulation import read_block, write_block
    from factors import read_rpc
    from factors.sensors import read_sensor

    path = tmp_path / "block.json"
    write_block(scene.block, path)
    back = read_block(path)
    for a, b in zip(scene.block.sensors, back.sensors):
        assert type(a) is type(b) and a.param_names == b.param_names
        np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(back.observations.col, scene.block.observations.col)
    d = json.loads(path.read_text())
    assert {e["sensor"] for e in d["images"]} == {"ephemeris", "orbit", "rpc", "frame"}
    assert d["format"] == "sensorgraph-block/2"
    out = tmp_path / "out"
    # one plain adjustment (the blunder handling is tested above): the command line's path is the point
    # (the scene holds blunders: a plain adjustment without tests is flagged, exit 1, for its variance factor)
    rc = main(["triangulate", str(path), "--out", str(out), "--write-rpc", "--robust", "none", "--no-snooping"])
    assert rc == (1 if scene.blunder.any() else 0) and (rc == 0 or "residuals are" in capsys.readouterr().err)
    md = (out / "report.md").read_text()
    assert "## Adjusted parameters" in md and "## Combinations determined by the priors" in md
    rep = json.loads((out / "report.json").read_text())
    params = {p["image"]: p for p in rep["parameters"]}
    assert set(params) == {im.id for im in scene.block.images}
    weak = next(s for s in rep["sections"] if s["title"].startswith("Combinations"))
    assert any(r["image"] in ("wv1_a", "wv1_b", "spot") for r in weak["rows"])
    models = rep["models_written"]
    how = {e["image"]: e for e in rep["refined_models"]}
    assert set(how) == set(models)
    for im, sn in zip(scene.block.images, scene.block.sensors):
        written = models[im.id] if isinstance(models[im.id], list) else [models[im.id]]
        adj, _ = read_sensor(im.sensor, written[0], frame=scene.block.frame, **im.options())
        values = np.array([params[im.id][n]["value"] for n in sn.param_names])
        if im.sensor == "rpc":  # the compensation is folded into the written RPC: the same projection
            P = scene.truth_enu[:50]
            np.testing.assert_allclose(adj.project(P).pixels, sn.with_params(values).project(P).pixels,
                                       rtol=0, atol=FOLD_ATOL_PX)
            assert how[im.id]["how"] == "correction folded exactly" and how[im.id]["refit_rms_px"] == 0
            continue
        assert how[im.id]["how"] == "adjusted model"
        np.testing.assert_array_equal(adj.params, values)
        if im.sensor in ("ephemeris", "orbit", "frame"):
            assert written[1].endswith("_rpc.txt")
            rpc = read_rpc(written[1])
            P = scene.truth_enu[:50]
            lon, lat, h = scene.block.frame.enu2geodetic(P)
            pr = adj.project(P)
            c0, c1, r0, r1 = adj.image_box  # the RPC is fitted over the image only
            ok = pr.ok & (pr.col >= c0) & (pr.col <= c1) & (pr.row >= r0) & (pr.row <= r1)
            assert ok.sum() >= 10, im.id
            c, r = rpc.project(lon[ok], lat[ok], h[ok])
            e = np.hypot(c - pr.col[ok], r - pr.row[ok])
            # the reported fit RMS (its own check grid) agrees with the error at independent points
            reported = how[im.id]["regenerated_rpc_rms_px"]
            assert 0.3 * reported < np.sqrt(np.mean(e**2)) < 3 * reported + 1e-9, (im.id, reported)
            if im.sensor == "ephemeris":
                # the real WorldView-1 attitude has kinks a cubic cannot follow: the vendor's own cubic
                # RPC reproduces this ephemeris model to 0.09 px RMS (0.12 px max) over its image
                assert np.sqrt(np.mean(e**2)) < RPC_OF_EPHEMERIS_RMS_PX, (im.id, np.sqrt(np.mean(e**2)))
            else:
                assert e.max() < RPC_OF_SMOOTH_MODEL_PX, (im.id, e.max())
