"""Multi-sensor block triangulation (RPC + pushbroom + frame) against simulated truth, an
independent least-squares solver, the CustomFactor graph, and file round trips.

The simulated block follows the Denver experiment of de Venecia et al. (2006):
two RPC images (cubic RPCs fitted to IKONOS-like pushbroom cameras looking
+-25 deg along track, shifted by a bias), two pushbroom images of a second
satellite on another orbit (quadratic EO perturbed from the support data),
two aerial frame images sharing one camera (EO and IO perturbed); tie points
with 2-5 rays, GCPs with a 3 x 3 covariance, 12 check points. Every
perturbation of the truth is drawn from the a-priori sigmas the adjustment
uses, so the predicted covariances are the right error covariances and the
check points' NEES is chi-square. Image noise is Gaussian with
``SIGMA_PX``; blunders are 5-50 px in a random direction.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy import stats

from estimation.degeneracy import RankDeficiencyError
from estimation.fitting import fit_rpc
from estimation.refinement import BlockObservations, BlockPoints
from estimation.triangulation import (
    Block,
    adjust_block,
    BlockImage,
    IOGroup,
    build_graph,
    image_prior_sigmas,
    io_prior_sigmas,
    read_block,
    triangulate,
    write_block,
)
from factors import FrameCamera, LinearArrayIO, LocalFrame, PolynomialEO, PushbroomCamera, RPCModel, read_rpc
from factors.support_files import camera_from_dict, camera_to_dict, read_camera, write_camera
from studies.scenes import aerial_frame_camera, biased_rpc, ground_points, ikonos_like_pushbroom, terrain

FRAME = LocalFrame(-104.99, 39.74, 1600.0)  # Denver, about the scene's mean height
SIGMA_PX = 0.5  # image noise of every measurement, pixels
N_SAT_PX = 2000  # satellite images scaled down from 10,000 to 2,000 lines and detectors
H_RANGE_M = (1300.0, 2000.0)  # heights spanned by the fitted RPCs, metres above the ellipsoid
EXTENT_M = 650.0  # points within +-650 m of the origin: inside every footprint after the EO errors
RELIEF_M = 300.0
MAX_POINT_SIGMA_M = 3.0  # rays of a tie point must fix it to 3 m (largest sigma, image noise alone)


# ----------------------------------------------------------------- the scene
def _satellite(pitch_deg, roll_deg, *, altitude_m=680e3, speed_m_s=7000.0):
    """A pushbroom on a north-bound orbit looking pitch (along track) and roll (across track),
    its position moved so that the centre pixel at t = 0 sees the scene origin."""
    io = LinearArrayIO(f_mm=10_000.0, y0_mm=0.0, pixel_size_mm=0.0147, n_cols=N_SAT_PX)

    def cam(x, y):
        eo = PolynomialEO.from_state(position_m=[x, y, altitude_m],
                                     opk_rad=[np.radians(pitch_deg), np.radians(roll_deg), np.pi / 2],
                                     velocity_m_s=[0.0, speed_m_s, 0.0],
                                     acceleration_m_s2=[0.0, 0.0, -speed_m_s**2 / (6371e3 + altitude_m)])
        return PushbroomCamera(io, eo, line_period_s=1.0 / speed_m_s, n_rows=N_SAT_PX)

    c = cam(0.0, 0.0)
    hit = c.localize(io.centre_col, c.centre_row, 0.0)
    return cam(-hit[0], -hit[1])


@dataclasses.dataclass
class Scene:
    block: Block
    truth_enu: np.ndarray  # (N, 3) true ground points in FRAME
    blunder: np.ndarray  # (K,) bool: observation carries a gross error
    truth_params: dict  # image id -> true value of its adjustable parameters (reported parameterisation)


_RPC_CACHE = {}


def _true_rpcs():
    """Cubic RPCs of the IKONOS-like cameras at +-25 deg (fit error ~1e-9 px, negligible)."""
    if not _RPC_CACHE:
        for pitch in (25.0, -25.0):
            cam = ikonos_like_pushbroom(pitch, n_rows=N_SAT_PX, n_cols=N_SAT_PX)
            fit = fit_rpc(cam, FRAME, h_range_m=H_RANGE_M)
            assert fit.rms_check_px < 1e-6
            _RPC_CACHE[pitch] = fit.model
    return _RPC_CACHE[25.0], _RPC_CACHE[-25.0]


def make_scene(seed, *, n_tie=200, n_gcp=8, n_check=12, blunder_rate=0.0, gcp_sigma_m=0.3):
    rng = np.random.default_rng(seed)
    truth_params = {}
    images_nominal, images_true = [], []
    # --- two RPC images: vendor RPC = true RPC off by a shift drawn from its prior
    for name, true in zip(("ik_fwd", "ik_aft"), _true_rpcs()):
        im = BlockImage(name, "rpc", true, form="shift")
        s = image_prior_sigmas(Block((im,), *_empty_points_obs(), frame=FRAME), 0)
        shift = s * rng.standard_normal(2)
        images_nominal.append(BlockImage(name, "rpc", biased_rpc(true, shift), form="shift"))
        images_true.append(true)
        truth_params[name] = shift
    # --- two pushbroom images of a second satellite (another orbit, across-track roll)
    for name, pitch in (("sat2_a", 12.0), ("sat2_b", -12.0)):
        nominal = _satellite(pitch, 18.0)
        im = BlockImage(name, "pushbroom", nominal)
        s = image_prior_sigmas(Block((im,), *_empty_points_obs(), frame=FRAME), 0)
        true = nominal.with_eo_vector(nominal.eo.vector() + s * rng.standard_normal(s.size))
        images_nominal.append(im)
        images_true.append(true)
        truth_params[name] = true.eo.vector()
    # --- two aerial frame images of one camera: shared IO (f, x0, y0) adjusted
    group = IOGroup("rc30", ("f_mm", "x0_mm", "y0_mm"))
    frames = [aerial_frame_camera((x, 0.0, 3066.0 - 0.0), (0.01, -0.015, 0.3)) for x in (-500.0, 500.0)]
    fims = [BlockImage(n, "frame", c, io_group="rc30") for n, c in zip(("air_1", "air_2"), frames)]
    tmp = Block(tuple(fims), *_empty_points_obs(), io_groups=(group,), frame=FRAME)
    s_io = io_prior_sigmas(tmp, "rc30")
    io_true = frames[0].io.with_vector(np.r_[frames[0].io.vector()[:3] + s_io * rng.standard_normal(3),
                                             frames[0].io.vector()[3:]])
    for j, (im, cam) in enumerate(zip(fims, frames)):
        s = image_prior_sigmas(tmp, j)  # X, Y, Z (m), omega, phi, kappa (rad)
        eo = cam.eo_vector() + s * rng.standard_normal(6)
        pos, opk = eo[:3], eo[3:]
        images_nominal.append(im)
        images_true.append(FrameCamera(io_true, pos, opk))
        truth_params[im.id] = np.r_[pos, opk]
    truth_params["rc30"] = io_true.vector()[:3]
    # --- ground points on a DEM; which images see them
    dem = terrain(rng, EXTENT_M, RELIEF_M)
    n = n_gcp + n_check + n_tie
    P = ground_points(rng, n, EXTENT_M, dem=dem)
    role = np.array(["gcp"] * n_gcp + ["check"] * n_check + ["tie"] * n_tie, dtype=object)
    M = len(images_true)
    n_rays = np.where(role == "gcp", M, np.where(role == "check", rng.integers(3, 6, n), rng.integers(2, 6, n)))
    # rays: random subsets of the images, redrawn until they fix the point to MAX_POINT_SIGMA_M (a
    # pair of nearly parallel rays, e.g. the roll-18 deg satellite and the frame camera looking the
    # same way, would leave it undetermined: triangulation software does not accept such tie points)
    Jt = np.stack([_ground_jacobian(t, P) for t in images_true], axis=1) / SIGMA_PX  # (n, M, 2, 3)
    seen = []
    for i, k in enumerate(n_rays):
        for _ in range(1000):
            ims = np.sort(rng.choice(M, k, replace=False))
            U = np.einsum("mki,mkj->ij", Jt[i, ims], Jt[i, ims])
            if np.linalg.eigvalsh(U)[0] > MAX_POINT_SIGMA_M**-2:
                break
        seen.append(ims)
    col, row = np.zeros((n, M)), np.zeros((n, M))
    for m, t in enumerate(images_true):
        col[:, m], row[:, m] = _project(t, P)
    pt = np.concatenate([np.full(len(ims), i) for i, ims in enumerate(seen)])
    img = np.concatenate(seen)
    col, row = col[pt, img], row[pt, img]
    col = col + SIGMA_PX * rng.standard_normal(pt.size)
    row = row + SIGMA_PX * rng.standard_normal(pt.size)
    # --- blunders: tie points with >= 3 rays, at most one per point (see test_blunders...)
    blunder = np.zeros(pt.size, bool)
    if blunder_rate > 0:
        cand_pts = np.flatnonzero((role == "tie") & (n_rays >= 3))
        n_bl = int(round(blunder_rate * pt.size))
        for i in rng.choice(cand_pts, min(n_bl, cand_pts.size), replace=False):
            k = rng.choice(np.flatnonzero(pt == i))
            blunder[k] = True
            size = rng.uniform(5.0, 50.0)
            ang = rng.uniform(0, 2 * np.pi)
            col[k] += size * np.cos(ang)
            row[k] += size * np.sin(ang)
    # --- GCP coordinates surveyed with their stated covariance
    cov = np.zeros((n, 3, 3))
    lon, lat, h = FRAME.enu2geodetic(P)
    glon, glat, gh = lon.copy(), lat.copy(), h.copy()
    g = role == "gcp"
    if g.any():
        from factors import metres_per_degree

        d = gcp_sigma_m * rng.standard_normal((int(g.sum()), 3))
        m_lon, m_lat = metres_per_degree(lat[g], h[g])
        glon[g] += d[:, 0] / m_lon
        glat[g] += d[:, 1] / m_lat
        gh[g] += d[:, 2]
        cov[g] = np.eye(3) * gcp_sigma_m**2
    tie = role == "tie"
    glon[tie] = glat[tie] = gh[tie] = np.nan
    points = BlockPoints(tuple(f"{r[0]}{i}" for i, r in enumerate(role)), glon, glat, gh, role, cov)
    obs = BlockObservations(pt, img, col, row, np.full(pt.size, SIGMA_PX))
    block = Block(tuple(images_nominal), points, obs, io_groups=(group,), frame=FRAME)
    return Scene(block, P, blunder, truth_params)


def _project(model, P):
    """(col, row) of local-frame points P (n, 3) in a true model."""
    if isinstance(model, RPCModel):
        return model.project(*FRAME.enu2geodetic(P))
    return model.project(P)


def _ground_jacobian(model, P, step_m=0.01):
    """d(col, row) / d P (n, 2, 3), central differences of 1 cm."""
    J = np.zeros((P.shape[0], 2, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = step_m
        a, b = np.stack(_project(model, P + d), -1), np.stack(_project(model, P - d), -1)
        J[:, :, j] = (a - b) / (2 * step_m)
    return J


def _empty_points_obs():
    pts = BlockPoints((), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, dtype=object), np.zeros((0, 3, 3)))
    return pts, BlockObservations(np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros(0), np.zeros(0))



# ------------------------------------------------------------- helpers on results
def _chi2_band(dof, p=1e-3):
    """Two-sided (1 - p) interval of chi2(dof)."""
    return stats.chi2.ppf(p / 2, dof), stats.chi2.isf(p / 2, dof)


def _param_errors(sc, res):
    """Adjusted - true image and IO parameters, in the result's parameterisation and order."""
    e = []
    for im in res.images:
        e.append(im.values - sc.truth_params[im.id])
    for g in res.io_groups:
        e.append(g.values - sc.truth_params[g.name])
    return np.concatenate(e)


def _detection(sc, res):
    """(blunders found, blunders, good observations rejected as located blunders, good observations).
    The rays rejected with a point whose blunder could not be located (``located=False``) are not
    claimed to be blunders: `_check_unlocatable` accounts for them."""
    rej = np.array([r.index for r in res.rejected], int)
    located = np.array([r.index for r in res.rejected if r.located], int)
    found = np.isin(np.flatnonzero(sc.blunder), rej)
    false = int((~sc.blunder[located]).sum())
    return int(found.sum()), int(sc.blunder.sum()), false, int((~sc.blunder).sum())


def _check_unlocatable(sc, res, max_points):
    """Points rejected whole are named, all their rays rejected unlocated, each with a significant
    test among them, at most ``max_points`` of them; located rejections are significant."""
    pts = {}
    for r in res.rejected:
        if r.located:
            assert r.p_value < 0.001
        else:
            pts.setdefault(r.point_id, []).append(r)
    assert set(pts) == set(res.unlocatable_points)
    assert len(pts) <= max_points, (len(pts), max_points)
    o = sc.block.observations
    for pid, rays in pts.items():
        p = sc.block.points.ids.index(pid)
        assert sorted(r.index for r in rays) == sorted(np.flatnonzero(o.point == p).tolist())
        assert min(r.p_value for r in rays) < 0.001
        assert pid in res.message


# ------------------------------------------------------------------ the block with blunders
@pytest.fixture(scope="module")
def blundered():
    sc = make_scene(1, blunder_rate=0.10)
    return sc, triangulate(sc.block)


def test_blunders_are_found_without_rejecting_good_observations(blundered):
    """10 % gross errors of 5-50 px, each in a tie point with >= 3 rays: at least 95 % found,
    at most 1 % of the good observations rejected. (One blunder per point, in points with three
    or more rays: in a point seen twice only the across-epipolar part of a blunder shows and both
    rays carry the same test value, so which ray is wrong cannot be decided.)"""
    sc, res = blundered
    found, n_bl, false, n_good = _detection(sc, res)
    assert n_bl >= 80
    assert found >= 0.95 * n_bl, (found, n_bl)
    assert false <= 0.01 * n_good, (false, n_good)
    assert res.clean and res.converged
    _check_unlocatable(sc, res, max_points=int(0.1 * n_bl))
    for r in res.rejected:  # every rejection is listed (located ones with a significant test)
        assert r.statistic > 0 and r.dof in (1, 2) and r.stage in ("robust", "plain")
        assert res.observations.status[r.index] == "rejected"


def test_residuals_and_variance_factor_at_the_noise_level(blundered):
    """Used residuals: E[sum v^2] = sigma^2 sum r_i (redundancy numbers), so the RMS per
    coordinate is sigma sqrt(sum r_i / (2 n)); the sum of squares is about chi2(sum r_i), giving
    a 4-sigma band of 4 sqrt(2 / sum r_i) on the ratio. The variance factor passes its test."""
    _, res = blundered
    used = res.observations.status == "used"
    r_sum = np.nansum(res.observations.redundancy[used])
    expected = SIGMA_PX**2 * r_sum / (2 * used.sum())
    ratio = res.residual_rms_px**2 / expected
    assert abs(ratio - 1) < 4 * np.sqrt(2 / r_sum), ratio
    assert res.chi2_p_value > 1e-3
    lo, hi = _chi2_band(res.dof)
    assert lo < res.variance_factor * res.dof < hi


def test_check_points_and_parameters_consistent_with_covariance(blundered):
    """Truth drawn from the priors: the joint NEES of the 12 check points is chi2(36) and that
    of all 55 image and IO parameters chi2(55) (two-sided 99.9 % bands)."""
    sc, res = blundered
    assert res.check is not None and len(res.check.ids) == 12
    lo, hi = _chi2_band(res.check_nees_dof)
    assert lo < res.check_nees_joint < hi
    e = _param_errors(sc, res)
    nees = e @ np.linalg.solve(res.cov_params, e)
    lo, hi = _chi2_band(e.size)
    assert lo < nees < hi, nees
    # check-point errors: estimated - known in the point's ENU axes, against the truth
    chk = [res.point_ids.index(i) for i in res.check.ids]
    truth = sc.block.frame.enu2geodetic(sc.truth_enu[chk])
    m = res.points_lon_lat_h[chk]
    np.testing.assert_allclose(res.check.errors_enu_m[:, 2], m[:, 2] - truth[2], atol=1e-6)


def test_adjusted_models_written_back(blundered, tmp_path):
    """RPC images get the shift folded in exactly; rigorous images their adjusted cameras; the
    written files read back to the same models, and they reproduce the adjusted projections."""
    sc, res = blundered
    paths = res.write_models(tmp_path)
    assert set(paths) == {im.id for im in sc.block.images}
    b = sc.block
    P = res.points_enu_m
    for m, im in enumerate(res.images):
        if im.sensor == "rpc":
            back = read_rpc(paths[im.id])
            assert back == im.model and im.refit_rms_px == 0.0
            lon, lat, h = b.frame.enu2geodetic(P[:20])
            from factors import compensated_project

            c0, r0 = compensated_project(b.images[m].model, im.values, "shift", lon, lat, h)
            c1, r1 = back.project(lon, lat, h)
            np.testing.assert_allclose(np.r_[c1, r1], np.r_[c0, r0], atol=1e-9)  # pixels: an exact fold
        else:
            cam, fr = read_camera(paths[im.id])
            assert fr == b.frame and camera_to_dict(cam) == camera_to_dict(im.model)
    # joint covariance queries agree with the marginals in the record
    names, C = res.joint_covariance(point_ids=res.check.ids[:2], image_ids=("air_1",), io_groups=("rc30",))
    i0 = res.point_ids.index(res.check.ids[0])
    np.testing.assert_allclose(C[:3, :3], res.points_cov_enu_m2[i0], rtol=1e-9, atol=1e-15)
    j = res.param_names.index("air_1.X_m")
    np.testing.assert_allclose(C[6:12, 6:12], res.cov_params[j:j + 6, j:j + 6], rtol=1e-9, atol=1e-18)
    assert names[6] == "air_1.X_m" and names[-1] == "rc30.y0_mm"


@pytest.mark.parametrize("seeds", [(2, 3, 4)])
def test_nees_over_seeds(seeds):
    """Over a few seeds (with blunders), the summed joint check-point NEES is chi2(36 x seeds)
    and the summed parameter NEES chi2(55 x seeds); the RMSE per axis of the check points is
    within the same band of the predicted variance."""
    nees_c, nees_p, dof_c, dof_p = 0.0, 0.0, 0, 0
    for seed in seeds:
        sc = make_scene(seed, blunder_rate=0.10)
        res = triangulate(sc.block)
        found, n_bl, false, n_good = _detection(sc, res)
        assert found >= 0.95 * n_bl and false <= 0.01 * n_good, (seed, found, n_bl, false)
        nees_c += res.check_nees_joint
        dof_c += res.check_nees_dof
        e = _param_errors(sc, res)
        nees_p += e @ np.linalg.solve(res.cov_params, e)
        dof_p += e.size
    for x, d in ((nees_c, dof_c), (nees_p, dof_p)):
        lo, hi = _chi2_band(d)
        assert lo < x < hi, (x, d)


@pytest.mark.slow
def test_many_seeds_detection_and_nees():
    """20 seeds: pooled detection >= 95 %, false rejections <= 1 %, the per-seed check-point NEES
    p-values uniform (Kolmogorov-Smirnov p > 0.001) and their sum chi2(720)."""
    tot = np.zeros(4)
    nees, pvals = [], []
    for seed in range(10, 30):
        sc = make_scene(seed, blunder_rate=0.10)
        res = triangulate(sc.block)
        tot += _detection(sc, res)
        nees.append(res.check_nees_joint)
        pvals.append(stats.chi2.cdf(res.check_nees_joint, res.check_nees_dof))
    assert tot[0] >= 0.95 * tot[1] and tot[2] <= 0.01 * tot[3], tot
    assert stats.kstest(pvals, "uniform").pvalue > 1e-3
    lo, hi = _chi2_band(36 * 20)
    assert lo < sum(nees) < hi


# ------------------------------------------------------------------ an independent solver
def _scipy_solution(block, x_start_points):
    """scipy.optimize.least_squares on the block, written from the sensor models alone: residuals
    = (projection - measurement) / sigma and the priors' whitened errors, analytic Jacobians of
    the models (`project_jacobians`), priors on the EO vectors."""
    from scipy.optimize import least_squares

    from factors import compensated_project_jacobian, enu_rotation

    fr = block.frame
    o = block.observations
    P_ = block.points
    M = len(block.images)
    # parameters: per image (rpc shift 2, pushbroom 18 coefficients, frame X Y Z omega phi kappa), IO 3, points
    sizes = [2 if im.sensor == "rpc" else 18 if im.sensor == "pushbroom" else 6 for im in block.images] + [3]
    offs = np.concatenate([[0], np.cumsum(sizes)])
    var = np.flatnonzero(~((P_.role == "gcp") & np.all(P_.cov_enu_m2.reshape(-1, 9) == 0, axis=1)))
    pcol = {int(p): offs[-1] + 3 * j for j, p in enumerate(var)}
    n = offs[-1] + 3 * var.size
    sig = [image_prior_sigmas(block, m) for m in range(M)]
    s_io = io_prior_sigmas(block, "rc30")
    io0 = block.images[4].model.io
    nominal = [im.model for im in block.images]
    x0 = np.zeros(n)
    for m, im in enumerate(block.images):
        if im.sensor == "pushbroom":
            x0[offs[m]:offs[m + 1]] = im.model.eo.vector()
        elif im.sensor == "frame":
            x0[offs[m]:offs[m + 1]] = im.model.eo_vector()
    x0[offs[M]:offs[M + 1]] = io0.vector()[:3]
    for p, c in pcol.items():
        x0[c:c + 3] = x_start_points[p]
    gcp = [int(p) for p in np.flatnonzero(P_.role == "gcp") if p in pcol]
    known = {p: fr.geodetic2enu(P_.lon_deg[p], P_.lat_deg[p], P_.h_m[p]) for p in gcp}
    Lg = {}
    for p in gcp:
        R = fr.rotation @ enu_rotation(P_.lon_deg[p], P_.lat_deg[p]).T
        C = R @ P_.cov_enu_m2[p] @ R.T
        Lg[p] = np.linalg.cholesky(np.linalg.inv(C)).T
    n_rows = 2 * o.point.size + sum(s.size for s in sig) + 3 + 3 * len(gcp)

    def cams(x):
        out = []
        io = io0.with_vector(np.r_[x[offs[M]:offs[M + 1]], io0.vector()[3:]])
        for m, im in enumerate(block.images):
            seg = x[offs[m]:offs[m + 1]]
            if im.sensor == "pushbroom":
                out.append(im.model.with_eo_vector(seg))
            elif im.sensor == "frame":
                out.append(FrameCamera(io, seg[:3], seg[3:]))
            else:
                out.append(seg)
        return out

    def model(x, want):
        cs = cams(x)
        r = np.zeros(n_rows)
        J = np.zeros((n_rows, n)) if want else None
        X_all = np.array([x[pcol[p]:pcol[p] + 3] if p in pcol else
                          fr.geodetic2enu(P_.lon_deg[p], P_.lat_deg[p], P_.h_m[p]) for p in range(len(P_.ids))])
        for m, im in enumerate(block.images):  # one batch per image
            k = np.flatnonzero(o.image == m)
            X = X_all[o.point[k]]
            if im.sensor == "rpc":
                lon, lat, h, Jg = fr.enu2geodetic_jacobian(X)
                c, rr, Jgr, Jp = compensated_project_jacobian(im.model, cs[m], "shift", lon, lat, h)
                Jx, Jm, Ji = Jgr @ Jg, Jp, None
            else:
                c, rr, Jx, Jm, Jio = cs[m].project_jacobians(X)[:5]
                Ji = Jio[:, :, :3] if im.sensor == "frame" else None
            s = o.sigma_px[k][:, None]
            res = np.column_stack([c - o.col[k], rr - o.row[k]]) / s
            r[np.r_[2 * k, 2 * k + 1]] = np.r_[res[:, 0], res[:, 1]]
            if want:
                for a, rows in ((0, 2 * k), (1, 2 * k + 1)):
                    J[rows, offs[m]:offs[m + 1]] = Jm[:, a, :] / s
                    if Ji is not None:
                        J[rows, offs[M]:offs[M + 1]] = Ji[:, a, :] / s
                    for q, kk in enumerate(k):
                        p = int(o.point[kk])
                        if p in pcol:
                            J[rows[q], pcol[p]:pcol[p] + 3] = Jx[q, a] / s[q, 0]
        row = 2 * o.point.size
        for m, im in enumerate(block.images):
            seg = x[offs[m]:offs[m + 1]]
            d = sig[m].size
            base = (0.0 if im.sensor == "rpc" else nominal[m].eo.vector() if im.sensor == "pushbroom"
                    else nominal[m].eo_vector())  # frame: EO (X, Y, Z, omega, phi, kappa), prior on it
            r[row:row + d] = (seg - base) / sig[m]
            if want:
                J[row:row + d, offs[m]:offs[m + 1]] = np.diag(1 / sig[m])
            row += d
        r[row:row + 3] = (x[offs[M]:offs[M + 1]] - io0.vector()[:3]) / s_io
        if want:
            J[row:row + 3, offs[M]:offs[M + 1]] = np.diag(1 / s_io)
        row += 3
        for p in gcp:
            r[row:row + 3] = Lg[p] @ (x[pcol[p]:pcol[p] + 3] - known[p])
            if want:
                J[row:row + 3, pcol[p]:pcol[p] + 3] = Lg[p]
            row += 3
        return r, J

    # solved for the corrections z = x - x0: MINPACK's step test is relative to |x|, and absolute
    # EO coefficients (680 km) would end it at 1e-6 sigma short of the minimum
    sol = least_squares(lambda z: model(x0 + z, False)[0], np.zeros(n), jac=lambda z: model(x0 + z, True)[1],
                        method="lm", x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=200)
    sol.x = x0 + sol.x
    # MINPACK stops on its step test (xtol) ~2e-6 sigma short of the minimum here (its own Newton
    # step at the solution, in the metric of the normal matrix): finish with plain Gauss-Newton
    # steps of the same residual code until that step is below 1e-8 sigma (the cost's evaluation
    # noise, from the pushbroom's imaging-time solve, sets the floor)
    for _ in range(5):
        r, J = model(sol.x, True)
        step = -np.linalg.solve(J.T @ J, J.T @ r)
        sol.x = sol.x + step
        if np.sqrt(step @ (J.T @ J) @ step) < 1e-8:
            break
    r, J = model(sol.x, True)
    cov = np.linalg.inv(J.T @ J)
    return sol, r, J, cov, offs, pcol


def test_agrees_with_scipy_least_squares():
    """On the block without blunders, scipy.optimize.least_squares (the residuals written anew from
    the sensor models) reaches the same parameters, to 1e-6 of their standard deviations, and
    the covariances equal (J'WJ)^-1 at its solution, as do the redundancy numbers
    (trace of I - J (J'J)^-1 J' per observation)."""
    sc = make_scene(5, n_tie=80, blunder_rate=0.0)
    res = triangulate(sc.block, robust=None, snooping_alpha=None)
    start = sc.truth_enu + 5.0 * np.random.default_rng(0).standard_normal(sc.truth_enu.shape)
    sol, r, J, cov, offs, pcol = _scipy_solution(sc.block, start)
    assert sol.success
    n_img = offs[-1]
    x_sp = sol.x[:n_img]
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_array_less(np.abs(res.params - x_sp), 1e-6 * sd[:n_img])
    C = res.cov_params
    scale = np.sqrt(np.outer(np.diag(cov[:n_img, :n_img]), np.diag(cov[:n_img, :n_img])))
    np.testing.assert_array_less(np.abs(C - cov[:n_img, :n_img]) / scale, 1e-6)
    fr = sc.block.frame
    for p, c in pcol.items():
        np.testing.assert_array_less(np.abs(res.points_enu_m[p] - sol.x[c:c + 3]), 1e-6 * sd[c:c + 3])
        lon, lat, _ = res.points_lon_lat_h[p]
        from factors import enu_rotation

        R = enu_rotation(lon, lat) @ fr.rotation.T
        Cp = R @ cov[c:c + 3, c:c + 3] @ R.T
        sp = np.sqrt(np.outer(np.diag(Cp), np.diag(Cp)))
        np.testing.assert_array_less(np.abs(res.points_cov_enu_m2[p] - Cp) / sp, 1e-6)
    K = sc.block.observations.point.size
    H = J @ cov @ J.T
    r_obs = 2 - np.array([np.trace(H[2 * k:2 * k + 2, 2 * k:2 * k + 2]) for k in range(K)])
    np.testing.assert_allclose(res.observations.redundancy, r_obs, atol=1e-6)
    # the cost and degrees of freedom
    np.testing.assert_allclose(res.variance_factor * res.dof, r @ r, rtol=1e-9)
    assert res.dof == J.shape[0] - J.shape[1]


def test_graph_path_agrees_with_batch():
    """The CustomFactor graph of the factor factories (`build_graph`, solver="graph") and the batched
    linearisation reach the same estimate and covariance (1e-6 relative), with and without blunders."""
    sc = make_scene(6, n_tie=12, n_gcp=4, n_check=3, blunder_rate=0.08)
    # the two pushbroom images share one detector array: a second IO group (f and y0 adjusted)
    ims = tuple(dataclasses.replace(im, io_group="sat2") if im.sensor == "pushbroom" else im for im in sc.block.images)
    block = dataclasses.replace(sc.block, images=ims,
                                io_groups=sc.block.io_groups + (IOGroup("sat2", ("f_mm", "y0_mm")),))
    kw = dict(robust="huber", snooping_alpha=0.001, robust_max_iter=5)
    a = triangulate(block, solver="batch", **kw)
    b = triangulate(block, solver="graph", **kw)
    assert a.rejected and [g.name for g in a.io_groups] == ["rc30", "sat2"]
    assert [r.index for r in a.rejected] == [r.index for r in b.rejected]
    sd = np.sqrt(np.diag(a.cov_params))
    np.testing.assert_array_less(np.abs(a.params - b.params), 1e-6 * sd)
    np.testing.assert_array_less(np.abs(b.cov_params - a.cov_params) / np.outer(sd, sd), 1e-6)
    ok = np.isfinite(a.points_enu_m[:, 0])
    np.testing.assert_allclose(b.points_enu_m[ok], a.points_enu_m[ok], rtol=0, atol=1e-6)
    capped = triangulate(block, max_rounds=1, **kw)  # one robust round, then one plain adjustment
    assert capped.rounds == 2 and not capped.clean and capped.rejected == ()
    assert np.isfinite(capped.cov_params).all()
    graph, values, keys = build_graph(block)
    assert len(keys.images) == 6 and values.exists(keys.images[4]) and values.exists(keys.io_groups["sat2"])
    assert graph.size() == block.observations.point.size + 6 + 2 + 4  # observations, EO priors, IO, GCPs


# ------------------------------------------------------------------ files
def _pushbroom_with_everything():
    cam = _satellite(10.0, -5.0)
    io = dataclasses.replace(cam.io, x_offset_mm=0.37, curvature_per_mm=1.25e-6, y0_mm=-0.0123)
    c = np.array(cam.eo.coeffs)
    c = np.column_stack([c, [1e-3, -2e-3, 3e-4, 1e-7, -2e-7, 3e-8]])  # cubic
    return PushbroomCamera(io, PolynomialEO(c), line_period_s=cam.line_period_s * (1 + 1e-9), n_rows=1234,
                           centre_row=600.123456789)


def test_support_files_round_trip_bit_for_bit(tmp_path):
    frame_cam = aerial_frame_camera((12.3456789, -98.7654321, 3066.000001), (0.0123, -0.0456, 2.9),
                                    k1=2.3e-9, k2=-1.1e-13, k3=3e-18, p1=3e-7, p2=-2e-7)
    for cam in (frame_cam, _pushbroom_with_everything()):
        for fr in (FRAME, None):
            p = tmp_path / "cam.json"
            write_camera(cam, p, fr)
            back, fr2 = read_camera(p)
            assert fr2 == fr
            assert type(back) is type(cam)
            assert camera_to_dict(back, fr) == camera_to_dict(cam, fr)
            if isinstance(cam, PushbroomCamera):
                assert np.array_equal(back.eo.coeffs, cam.eo.coeffs) and back.io == cam.io
                assert back.line_period_s == cam.line_period_s and back.centre_row == cam.centre_row
            else:
                assert back == cam
            X = np.array([[100.0, -50.0, 20.0]])
            assert np.array_equal(np.r_[back.project(X)], np.r_[cam.project(X)])
    d = camera_to_dict(frame_cam)
    with pytest.raises(ValueError, match="`camera.kind`"):
        camera_from_dict({**d, "kind": "lidar"})
    with pytest.raises(ValueError, match="lacks the field `position_m`"):
        camera_from_dict({k: v for k, v in d.items() if k != "position_m"})
    with pytest.raises(ValueError, match="`camera.format`"):
        camera_from_dict({**d, "format": "other/1"})
    with pytest.raises(ValueError, match="unknown fields"):
        camera_from_dict({**d, "io": {**d["io"], "zoom": 2}})
    with pytest.raises(TypeError, match="`camera`"):
        camera_to_dict("not a camera")


def test_block_json_round_trip(tmp_path):
    sc = make_scene(7, n_tie=10, n_gcp=3, n_check=2)
    b = sc.block
    images = list(b.images)
    images[2] = dataclasses.replace(images[2], prior_sigmas={"position_m": 5.0})
    images[0] = dataclasses.replace(images[0], prior_sigmas=[3.0, 4.0])
    b = dataclasses.replace(b, images=tuple(images), sigma_defaults={"frame": {"rotation_rad": 0.02}})
    files = write_block(b, tmp_path / "block.json")
    assert files[-1].name == "block.json" and len(files) == 7
    back = read_block(tmp_path / "block.json")
    assert back.frame == b.frame and back.sigma_defaults == b.sigma_defaults
    assert back.io_groups == b.io_groups
    for x, y in zip(back.images, b.images):
        assert (x.id, x.sensor, x.form, x.io_group) == (y.id, y.sensor, y.form, y.io_group)
        if x.sensor == "rpc":
            assert x.model == y.model
        else:
            assert camera_to_dict(x.model) == camera_to_dict(y.model)
        if isinstance(y.prior_sigmas, np.ndarray):
            assert np.array_equal(x.prior_sigmas, y.prior_sigmas)
        else:
            assert x.prior_sigmas == y.prior_sigmas
    for f in ("lon_deg", "lat_deg", "h_m", "cov_enu_m2"):
        assert np.array_equal(getattr(back.points, f), getattr(b.points, f), equal_nan=True)
    assert back.points.ids == b.points.ids and list(back.points.role) == list(b.points.role)
    for f in ("point", "image", "col", "row", "sigma_px"):
        assert np.array_equal(getattr(back.observations, f), getattr(b.observations, f))
    # the second write references the files already there and gives the same text
    write_block(back, tmp_path / "again.json")
    t1 = json.loads((tmp_path / "block.json").read_text())
    t2 = json.loads((tmp_path / "again.json").read_text())
    assert t1 == t2
    for m in range(len(b.images)):
        assert np.array_equal(image_prior_sigmas(back, m), image_prior_sigmas(b, m))


def test_block_file_errors(tmp_path):
    sc = make_scene(7, n_tie=4, n_gcp=2, n_check=1)
    write_block(sc.block, tmp_path / "b.json")
    d = json.loads((tmp_path / "b.json").read_text())

    def bad(mod, match):
        dd = json.loads(json.dumps(d))
        mod(dd)
        (tmp_path / "x.json").write_text(json.dumps(dd))
        with pytest.raises(ValueError, match=match):
            read_block(tmp_path / "x.json")

    bad(lambda x: x.update(format="nope"), "`format`")
    bad(lambda x: x["observations"][0].update(image="nowhere"), "`image` 'nowhere'")
    bad(lambda x: x["observations"][0].pop("col_px"), "lacks the field `col_px`")
    bad(lambda x: x["images"][0].update(sensor="sar"), "`sensor`")
    bad(lambda x: x["points"][0].update(cov_enu_m2=[[1, 0], [0, 1]]), "`cov_enu_m2`")
    bad(lambda x: x.update(frame={"lon_deg": 0.0, "lat_deg": 0.0, "h_m": 0.0}), "frame")
    # the errors name the entry, the point and the image
    g = next(i for i, p in enumerate(d["points"]) if p["role"] == "gcp")
    gid = d["points"][g]["id"]
    bad(lambda x: x["points"][g].update(cov_enu_m2=[[1, 0, 0], [0, 1, 0], [0, 0, 0]]),
        rf"points\[{g}\]: point '{gid}' \(gcp\): `cov_enu_m2` is singular")
    bad(lambda x: x["points"][g].update(cov_enu_m2=[[1, 2, 0], [2, 1, 0], [0, 0, 1]]),
        rf"points\[{g}\]: point '{gid}' \(gcp\): `cov_enu_m2` is not positive semi-definite")
    bad(lambda x: x["points"][g].update(cov_enu_m2=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), "is not symmetric")
    bad(lambda x: x["points"][g].update(cov_enu_m2=[[1, 0, 0], [0, "a", 0], [0, 0, 1]]), "array of numbers")
    bad(lambda x: x["points"][1].update(id=x["points"][0]["id"]), r"points\[1\]: id .* given twice .*points\[0\]")
    o0 = d["observations"][0]
    bad(lambda x: x["observations"].append(dict(o0)),
        rf"observations\[{len(d['observations'])}\]: point '{o0['point']}' is measured twice in image "
        rf"'{o0['image']}' \(also observations\[0\]\)")
    bad(lambda x: x["observations"][0].update(sigma_px=0.0),
        r"observations\[0\]: `sigma_px` must be a number of pixels in")
    (tmp_path / "y.json").write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        read_block(tmp_path / "y.json")


# ------------------------------------------------------------------ gauge and bad input
def test_rank_deficient_block_names_the_combination():
    """Two frame images without priors and without GCPs: a similarity transform of the whole block
    (3 translations, 3 rotations, scale) is undetermined, 7 exact null directions named in the
    cameras' tangent parameters. With the default priors the same block solves."""
    sc = make_scene(8, n_tie=30, n_gcp=0, n_check=0)
    b = sc.block
    frames = [i for i, im in enumerate(b.images) if im.sensor == "frame"]
    keep_obs = np.isin(b.observations.image, frames)
    obs = b.observations.subset(keep_obs)
    used_pts = np.unique(obs.point)
    twice = used_pts[np.bincount(obs.point, minlength=len(b.points.ids))[used_pts] >= 2]
    sel = np.isin(obs.point, twice)
    obs = obs.subset(sel)
    remap = -np.ones(len(b.points.ids), int)
    remap[twice] = np.arange(twice.size)
    pts = BlockPoints(tuple(b.points.ids[i] for i in twice), b.points.lon_deg[twice], b.points.lat_deg[twice],
                      b.points.h_m[twice], b.points.role[twice], b.points.cov_enu_m2[twice])
    obs = BlockObservations(remap[obs.point], obs.image - frames[0], obs.col, obs.row, obs.sigma_px)
    ims = tuple(dataclasses.replace(b.images[i], prior_sigmas="free", io_group=None) for i in frames)
    free = Block(ims, pts, obs, frame=FRAME)
    with pytest.raises(RankDeficiencyError, match="air_1") as info:
        triangulate(free)
    assert len(info.value.directions) == 7
    assert all(d.relative < 1e-10 for d in info.value.directions)
    ok = triangulate(Block(tuple(dataclasses.replace(im, prior_sigmas=None) for im in ims), pts, obs, frame=FRAME),
                     robust=None)
    assert ok.converged and np.all(np.isfinite(ok.cov_params))


def test_bad_input_is_named():
    sc = make_scene(9, n_tie=6, n_gcp=2, n_check=1)
    b = sc.block
    rpc = b.images[0].model
    cam = b.images[2].model
    with pytest.raises(ValueError, match="`sensor`"):
        BlockImage("a", "lidar", rpc)
    with pytest.raises(TypeError, match="`model`"):
        BlockImage("a", "rpc", cam)
    with pytest.raises(ValueError, match="`io_group`"):
        BlockImage("a", "rpc", rpc, io_group="g")
    with pytest.raises(ValueError, match="`form`"):
        BlockImage("a", "rpc", rpc, form="quadratic")
    o4 = b.observations.subset(b.observations.image == 4)
    o4 = BlockObservations(o4.point, np.zeros_like(o4.image), o4.col, o4.row, o4.sigma_px)
    with pytest.raises(ValueError, match="`io_group` 'nowhere'"):
        Block((BlockImage("a", "frame", b.images[4].model, io_group="nowhere"),), b.points, o4, frame=FRAME)
    with pytest.raises(ValueError, match="`free`"):
        IOGroup("g", ("f_mm", "f_mm"))
    with pytest.raises(ValueError, match="unknown frame IO parameters"):
        dataclasses.replace(b, io_groups=(IOGroup("rc30", ("f_mm", "zoom")),))
    with pytest.raises(ValueError, match="ids must be unique"):
        dataclasses.replace(b, images=(b.images[0], b.images[0]))
    with pytest.raises(ValueError, match="`frame`"):
        Block(b.images, b.points, b.observations, io_groups=b.io_groups)
    with pytest.raises(ValueError, match="`observations.image`"):
        Block(b.images[:2], b.points, b.observations)
    with pytest.raises(ValueError, match="`sigma_defaults"):
        dataclasses.replace(b, sigma_defaults={"rpc": {"bias_px": 3}})
    wrong = dataclasses.replace(b, images=(dataclasses.replace(b.images[0], prior_sigmas=[1.0, 2.0, 3.0]),)
                                + b.images[1:])
    with pytest.raises(ValueError, match="`prior_sigmas` of image 'ik_fwd' must have 2 entries"):
        triangulate(wrong)
    for kw, match in ((dict(robust="tukey"), "`robust`"), (dict(snooping_alpha=1.5), "`snooping_alpha`"),
                      (dict(test="t"), "`test`"), (dict(rejection="all"), "`rejection`"),
                      (dict(solver="ceres"), "`solver`"), (dict(max_rounds=0), "`max_rounds`"),
                      (dict(robust_k=-1.0), "`robust_k`")):
        with pytest.raises(ValueError, match=match):
            triangulate(b, **kw)
    # a tie point seen once
    o = b.observations
    t = next(i for i, r in enumerate(b.points.role) if r == "tie")
    drop = np.flatnonzero(o.point == t)[1:]
    keep = np.ones(o.point.size, bool)
    keep[drop] = False
    with pytest.raises(ValueError, match="at least 2 image observations"):
        triangulate(dataclasses.replace(b, observations=o.subset(keep)))


# ------------------------------------------------------------------ the statistics alone
def test_snooping_statistics_on_a_closed_form_case():
    """n 2-D measurements of one 2-D location (sigma 1): Sigma_x = I / n, so R_i = (1 - 1/n) I and
    r_i = 2 (1 - 1/n); under no blunder T_i ~ chi2(2) (false-alarm rate alpha over many draws,
    binomial 5-sigma band); a 20-sigma blunder is the one selected in its group."""
    from estimation.blunders import observation_tests, redundancy_blocks, select_rejections

    rng = np.random.default_rng(3)
    n, trials, alpha = 5, 4000, 0.01
    A = np.broadcast_to(np.eye(2), (n, 2, 2))
    R = redundancy_blocks(A, np.broadcast_to(np.eye(2) / n, (n, 2, 2)))
    np.testing.assert_allclose(R, np.broadcast_to((1 - 1 / n) * np.eye(2), (n, 2, 2)), atol=1e-15)
    e = rng.standard_normal((trials, n, 2))
    v = e - e.mean(axis=1, keepdims=True)  # least-squares residuals
    t = observation_tests(v.reshape(-1, 2), np.tile(R, (trials, 1, 1)))
    np.testing.assert_allclose(t.redundancy, 2 * (1 - 1 / n))
    rate = np.mean(t.p_value < alpha)
    assert abs(rate - alpha) < 5 * np.sqrt(alpha * (1 - alpha) / (trials * n))
    w = observation_tests(v.reshape(-1, 2), np.tile(R, (trials, 1, 1)), test="w")
    np.testing.assert_allclose(w.w, v.reshape(-1, 2) / np.sqrt(1 - 1 / n))
    e = rng.standard_normal((n, 2))
    e[3] += [20.0, 0.0]
    v = e - e.mean(axis=0)
    t = observation_tests(v, R)
    assert list(select_rejections(t.log_p, np.zeros(n, int), alpha)) == [3]
    assert list(select_rejections(t.log_p, np.zeros(n, int), alpha, scheme="worst")) == [3]
    # gross errors far beyond where p-values underflow still rank
    t2 = observation_tests(np.array([[60.0, 0.0], [70.0, 0.0]]), np.broadcast_to(np.eye(2), (2, 2, 2)))
    assert t2.p_value[0] == 0.0 and t2.log_p[1] < t2.log_p[0]
    assert list(select_rejections(t2.log_p, [0, 0], alpha)) == [1]


def test_triangulate_command_line_end_to_end(tmp_path):
    """`sensorgraph triangulate BLOCK` on a written block file: report, models and points appear,
    and the blunders the library finds are the ones the report lists."""
    import json as _json

    from estimation.cli import main

    sc = make_scene(3, n_tie=60, n_gcp=6, n_check=6, blunder_rate=0.1)
    write_block(sc.block, tmp_path / "block.json")
    out = tmp_path / "out"
    assert main(["triangulate", str(tmp_path / "block.json"), "--out", str(out)]) == 0
    rep = _json.loads((out / "report.json").read_text())
    assert rep["check_points"]["summary"]["n"] == 6
    found = {(r["point"], r["image"]) for r in rep["rejected_observations"]}  # as blunders, or with their point
    located = {(r["point"], r["image"]) for r in rep["rejected_observations"] if r["located"]}
    whole = {r["point"] for r in rep["rejected_observations"] if not r["located"]}
    assert whole == set(rep["unlocatable_points"]["ids"])
    truth = {(sc.block.points.ids[sc.block.observations.point[k]], sc.block.images[sc.block.observations.image[k]].id)
             for k in np.flatnonzero(sc.blunder)}
    assert len(found & truth) >= 0.9 * len(truth) and len(located - truth) <= 2
    assert (out / "report.html").exists() and (out / "points.csv").exists()
    assert len(list((out / "models").iterdir())) == len(sc.block.images)
    # points.csv: each point's full ENU covariance as the library computes it, and its flags
    import csv as _csv

    lib = triangulate(sc.block)
    # dropped observations: their index in the block file with its point and image ids
    assert [e["index"] for e in rep["dropped_observations"]] == sorted(lib.dropped)
    blockfile = _json.loads((tmp_path / "block.json").read_text())["observations"]
    for e in rep["dropped_observations"] + rep["rejected_observations"]:
        assert (blockfile[e["index"]]["point"], blockfile[e["index"]]["image"]) == (e["point"], e["image"])
    # and each one in the Markdown / HTML report, by its index, point and image
    md = (out / "report.md").read_text()
    for e in rep["rejected_observations"]:
        assert f"| {e['index']} | {e['point']} | {e['image']} |" in md
    rows = list(_csv.DictReader(open(out / "points.csv")))
    assert [r["id"] for r in rows] == list(lib.point_ids)
    for r, C, pid in zip(rows, lib.points_cov_enu_m2, lib.point_ids):
        got = [float(r[k]) for k in ("cov_ee_m2", "cov_en_m2", "cov_eu_m2", "cov_nn_m2", "cov_nu_m2", "cov_uu_m2")]
        np.testing.assert_array_equal(got, C[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])
        assert (r["flag"] == "unlocatable blunder: rejected") == (pid in whole)
        assert (r["flag"] == "unverifiable") == (pid in lib.unverifiable_points and pid not in whole)
    # points.geojson: the same points, coordinates and covariances
    feats = _json.loads((out / "points.geojson").read_text())["features"]
    assert [f["properties"]["id"] for f in feats] == list(lib.point_ids)
    for f, P, C in zip(feats, lib.points_lon_lat_h, lib.points_cov_enu_m2):
        if f["geometry"] is not None:
            np.testing.assert_array_equal(f["geometry"]["coordinates"], P)
            assert f["properties"]["cov_nu_m2"] == C[1, 2]


def test_observation_tests_closed_form_2x2_matches_eigh():
    """The chi-square statistic from the closed-form 2 x 2 eigen-decomposition equals the one from
    numpy's eigh (pseudo-inverse on the eigenvalues above the rank threshold) on random, rank-1,
    diagonal, isotropic and zero redundancy blocks."""
    from estimation.blunders import observation_tests

    rng = np.random.default_rng(3)
    n = 400
    A = rng.standard_normal((n, 2, 2))
    R = A @ np.swapaxes(A, 1, 2) / 4.0
    u = rng.standard_normal((50, 2))
    R[:50] = np.einsum("ni,nj->nij", u, u)  # rank 1
    R[50:80] = np.eye(2) * rng.uniform(0.1, 1.0, (30, 1, 1))  # isotropic
    R[80:100] = np.array([[0.7, 0.0], [0.0, 0.0]])  # one direction untestable
    R[100:110] = 0.0
    v = rng.standard_normal((n, 2)) * 3.0
    t = observation_tests(v, R)
    lam, U = np.linalg.eigh(R)
    keep = lam > 1e-8
    proj = np.einsum("nij,ni->nj", U, v)
    stat = np.sum(np.where(keep, proj**2 / np.where(keep, lam, 1.0), 0.0), axis=1)
    np.testing.assert_array_equal(t.dof, keep.sum(axis=1))
    np.testing.assert_allclose(t.statistic, stat, rtol=1e-9, atol=1e-12)


def test_ambiguous_points_by_the_margin():
    """`ambiguous_points`: a selected ray is located when its statistic exceeds every other ray's of
    its point by the margin; two rays of equal statistics (a point of two rays) are ambiguous; rays
    without a test (dof 0) do not compete; ``w`` tests compare w^2."""
    from estimation.blunders import LOCATE_MARGIN, ambiguous_points

    stat = np.array([100.0, 20.0, 5.0, 40.0, 40.0, 50.0, 50.0 - LOCATE_MARGIN - 1.0, 80.0, 79.0])
    dof = np.array([2, 2, 2, 2, 2, 2, 2, 2, 0])
    pts = np.array([0, 0, 0, 1, 1, 2, 2, 3, 3])
    sel = np.array([0, 3, 5, 7])
    np.testing.assert_array_equal(ambiguous_points(sel, stat, dof, pts), [1])
    np.testing.assert_array_equal(ambiguous_points([6], stat, dof, pts), [2])  # not the best of its point
    w = np.sqrt(stat)
    np.testing.assert_array_equal(ambiguous_points(sel, w, dof, pts, test="w"), [1])
    assert ambiguous_points([], stat, dof, pts).size == 0


def test_external_reliability_against_brute_force():
    """`external_reliability` = the largest b' H b over blunders b with b' R b = lambda_0, found by
    sweeping the direction of b (1e5 angles); infinite when R has a direction of eigenvalue 0 that
    H sees; lambda_0 is Baarda's 17.07 for one degree of freedom (alpha 0.001, power 0.8)."""
    from estimation.blunders import detectable_noncentrality, external_reliability

    rng = np.random.default_rng(7)
    n = 20
    A, Bm = rng.standard_normal((n, 2, 2)), rng.standard_normal((n, 2, 2))
    R = A @ np.swapaxes(A, 1, 2) / 4 + 0.05 * np.eye(2)
    H = Bm @ np.swapaxes(Bm, 1, 2)
    got = external_reliability(R, H, np.full(n, 2), alpha=0.001)
    lam0 = detectable_noncentrality(0.001, 2)
    t = np.linspace(0, np.pi, 100_000)
    u = np.stack([np.cos(t), np.sin(t)])  # (2, m)
    for k in range(n):
        ratio = np.einsum("im,ij,jm->m", u, H[k], u) / np.einsum("im,ij,jm->m", u, R[k], u)
        np.testing.assert_allclose(got[k], lam0 * ratio.max(), rtol=1e-6)
    np.testing.assert_allclose(detectable_noncentrality(0.001, 1), 4.13**2, rtol=2e-3)
    Rs = np.array([[[1.0, 0.0], [0.0, 0.0]]])  # the second direction untested
    assert np.isinf(external_reliability(Rs, np.array([[[0.0, 0.0], [0.0, 1.0]]]), [1]))[0]
    assert np.isfinite(external_reliability(Rs, np.array([[[1.0, 0.0], [0.0, 0.0]]]), [1]))[0]


def test_point_effects_match_a_readjustment():
    """`ReducedSystem.point_effects`: the move of a point per unit whitened change of one of its
    observations, against adjusting the block again with that observation moved by 0.05 px in col
    and, separately, in row (finite differences of the whole adjustment)."""
    import dataclasses

    from estimation.refinement import BlockObservations
    from studies.rigorous_blocks import simulate_frame_block

    sim = simulate_frame_block(4, 80, 8, seed=2, n_check=0, blunder_rate=0.0)
    b = sim.block
    kw = dict(robust=None, snooping_alpha=None)
    base = triangulate(b, **kw)
    o = b.observations
    k = int(np.flatnonzero(b.points.role[o.point] == "tie")[3])
    p, m = int(o.point[k]), int(o.image[k])
    from estimation.triangulation import _Problem, _initial_values  # the engine's own factorisation

    prob = _Problem(b, 50.0, "schur")
    act = np.ones(prob.n_obs, bool)
    st = _initial_values(prob, act, as_state=True)
    st.points[:] = base.points_enu_m
    st.cam[:] = np.concatenate([im.values for im in base.images])
    nb = prob.normal_blocks(st, act, None)
    red = prob.reduced(nb)
    a = next(j for j, r in enumerate(nb["rows"]) if r.obs.size and int(prob.obs.image[r.obs[0]]) == m)
    B = red.point_effects()[a][int(np.flatnonzero(nb["rows"][a].obs == k)[0])]  # (3, 2), m per sigma
    h, s = 0.05, float(o.sigma_px[k])
    for c in range(2):
        col, row = o.col.copy(), o.row.copy()
        (col if c == 0 else row)[k] += h
        moved = triangulate(dataclasses.replace(b, observations=BlockObservations(o.point, o.image, col, row,
                                                                                  o.sigma_px)), **kw)
        fd = (moved.points_enu_m[p] - base.points_enu_m[p]) / (h / s)
        np.testing.assert_allclose(B[:, c], fd, rtol=2e-3, atol=1e-6)


def test_triangulate_command_line_warns_and_reports_variance_components(tmp_path, capsys):
    """A block file without `sigma_px` (1 px implied; the scene's noise is less): the CLI warns
    of the implicit sigma and of the variance factor the data give, in stderr, report.json and
    report.html; with --variance-components test the sigma is estimated and the covariances
    are a-posteriori, the factor matching the one the library estimates from the same block."""
    import json as _json

    from estimation.cli import main

    sc = make_scene(3, n_tie=60, n_gcp=6, n_check=6, blunder_rate=0.0)
    write_block(sc.block, tmp_path / "block.json")
    d = _json.loads((tmp_path / "block.json").read_text())
    for o in d["observations"]:
        o.pop("sigma_px")
    (tmp_path / "b.json").write_text(_json.dumps(d))
    assert main(["triangulate", str(tmp_path / "b.json"), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    rep = _json.loads((tmp_path / "o" / "report.json").read_text())
    assert "1 px assumed" in err and any("1 px assumed" in w for w in rep["warnings"])
    assert any("measurements: variance factor" in w for w in rep["warnings"])
    assert rep["covariance_basis"].startswith("a-priori")
    assert "Warnings" in (tmp_path / "o" / "report.html").read_text()
    sigma = float(np.unique(sc.block.observations.sigma_px)[0])
    vc = rep["variance_components"][0]
    assert abs(vc["variance_factor"] - sigma**2) < 4 * vc["sd"], (vc, sigma)
    assert main(["triangulate", str(tmp_path / "b.json"), "--out", str(tmp_path / "t"),
                 "--variance-components", "test"]) == 0
    rep = _json.loads((tmp_path / "t" / "report.json").read_text())
    assert rep["covariance_basis"].startswith("a-posteriori") and rep["variance_components"][0]["applied"]
    # --sigma-px states the sigma of the observations without one: no warning, the factor near 1
    capsys.readouterr()
    assert main(["triangulate", str(tmp_path / "b.json"), "--out", str(tmp_path / "s"), "--sigma-px",
                 repr(sigma)]) == 0
    rep = _json.loads((tmp_path / "s" / "report.json").read_text())
    assert not any("1 px assumed" in w for w in rep["warnings"]) and "1 px assumed" not in capsys.readouterr().err
    vc = rep["variance_components"][0]
    assert abs(vc["variance_factor"] - 1.0) < 4 * vc["sd"], vc


def test_triangulate_command_line_reports_how_each_model_was_written(tmp_path):
    """RPC images adjusted with an affine correction (cross terms, separate denominators) cannot be
    folded exactly: report.json says they were re-fitted and gives the re-fit RMS, which bounds
    the written RPC's error against the compensated model at the adjusted points; the
    rigorous images are written as adjusted models."""
    from estimation.cli import main
    from factors import compensated_project

    sc = make_scene(4, n_tie=60, n_gcp=6, n_check=4)
    write_block(sc.block, tmp_path / "block.json")
    d = json.loads((tmp_path / "block.json").read_text())
    for im in d["images"]:
        if im["sensor"] == "rpc":
            im["form"] = "affine"
            im.pop("prior_sigmas", None)
    (tmp_path / "b.json").write_text(json.dumps(d))
    out = tmp_path / "o"
    assert main(["triangulate", str(tmp_path / "b.json"), "--out", str(out), "--robust", "none",
                 "--no-snooping"]) == 0
    rep = json.loads((out / "report.json").read_text())
    how = {e["image"]: e for e in rep["refined_models"]}
    block = read_block(tmp_path / "b.json")
    lib = adjust_block(block, robust=None, snooping_alpha=None)
    P = lib.points_enu_m[np.isfinite(lib.points_enu_m).all(axis=1)]
    lon, lat, h = block.frame.enu2geodetic(P)
    n_rpc = 0
    for m, im in enumerate(lib.images):
        e = how[im.id]
        if im.sensor != "rpc":
            assert e["how"] == "adjusted model" and e["refit_rms_px"] == 0
            continue
        n_rpc += 1
        assert e["how"] == "re-fitted RPC" and e["refit_rms_px"] > 0
        assert "re-fitted RPC" in (out / "report.md").read_text()
        back = read_rpc(e["files"][0])
        c0, r0 = compensated_project(block.images[m].model, im.values, "affine", lon, lat, h)
        c1, r1 = back.project(lon, lat, h)
        rms = np.sqrt(np.mean((c1 - c0) ** 2 + (r1 - r0) ** 2))
        # the re-fit here is at rounding level (1e-10 px): the bound is the reported RMS or 1e-6 px
        assert rms < 10 * e["refit_rms_px"] + 1e-6, (rms, e["refit_rms_px"])
    assert n_rpc >= 1
