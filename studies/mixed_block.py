"""Study: a Denver-style mixed-sensor block with known truth, to check the block engine.

Question
    de Venecia, Paderes and Walker (2006) triangulated six images of several
    sensors over Denver in one SOCET SET block. Does
    `estimation.triangulation.triangulate` do the same for a block that mixes
    every sensor model of the package: does it find the gross errors without
    rejecting good measurements, and are its covariances honest (check-point
    NEES, and parameter NEES per sensor kind, chi-square)?
Model (six images, all over the footprint of the real WorldView-1 image)
    =========  ===========  ===================================================
    ``wv1_a``  ephemeris    the real WorldView-1 support data
                            (`rpcm_wv01_2017.xml`, Belgium, 21 x 15 km,
                            0.5 m, 25 deg off nadir from the east)
    ``wv1_b``  ephemeris    a second WorldView-1 pass: the support data of
                            ``wv1_a`` turned by `WV1B_TURN_DEG` (90 deg)
                            about the ellipsoid normal through the scene
                            centre (`turned_support`): the satellite looks
                            from the north-north-west, 35 deg convergence
    ``spot``   orbit        a SPOT-like Keplerian image (60 km, 10 m) aimed
                            at the scene centre at `SPOT_VIEW_DEG` across
                            track on a descending pass (from the west)
    ``rpc_1``  rpc          cubic RPCs fitted to IKONOS-like pushbrooms
    ``rpc_2``               (1 m, 24 x 18 km) looking +-`RPC_PITCH_DEG` along
                            track (north-bound), shift compensation
    ``air``    frame        an aerial frame (153 mm, 0.75 m) over a 6.6 km
                            square of the area
    =========  ===========  ===================================================

    Adjusted: ephemeris `EPHEMERIS_FREE` (position and attitude offsets),
    orbit `ORBIT_FREE` (the same six for the orbit), the RPCs' shifts, the
    frame EO; every other parameter is held at its nominal value.
Truth
    Each image's nominal (vendor, a-priori) sensor is what the block gets; its
    true sensor is ``nominal.with_params(nominal.params + sigma z)``, z ~
    N(0, 1), sigma the default a-priori sigmas the adjustment uses, over the
    free parameters (the vendor RPC is the fitted truth biased by a shift
    drawn from its prior, `studies.scenes.biased_rpc`). Ground points lie on
    a seeded smooth DEM (250 m relief) over the WorldView-1 footprint: GCPs
    (spread out, seen in every image that sees them, surveyed with a 3 x 3
    covariance), check points (3-5 rays) and tie points (2-5 rays). The
    measurements are the true projections plus Gaussian noise; blunders of
    5-50 px in a random direction hit tie points with three or more rays, at
    most one per point.
Rays (as `make_scene` of tests/test_triangulation.py)
    Random image subsets of each point, redrawn until (1) the rays alone fix
    the point to `MAX_POINT_SIGMA_M` (image noise, largest axis) and (2) for a
    tie point with three or more rays, the others check every ray: its 2 x 2
    redundancy matrix has no eigenvalue below `MIN_RAY_REDUNDANCY` (the
    other rays place the point in that image to 0.87 px), so a blunder of
    5 px in any direction is detectable (Baarda's minimal detectable bias
    4.4 sigma / sqrt(0.25) = 4.4 px). Without (2) a SPOT ray (10 m pixels)
    cannot check a WorldView ray (0.5 m), and a blunder of a few pixels in a
    point seen twice by WorldView and once by SPOT is undetectable. A point
    where no subset of the drawn size qualifies is replaced by another
    location, so three-ray tie points are few (three rays check one another
    only when they are of similar resolution and well spread); with the rule
    off (``min_ray_redundancy=0``) about 2 % of the blunders went unfound
    (seeds 0-2: 230 of 235 found).
Result (seeds 100-119, the defaults)
    99.6 % of 1583 blunders found, 0.12 % of 21035 good observations
    rejected; summed NEES: check points 914 / 900 dof, ephemeris 234 / 240,
    orbit 102 / 120, rpc 69 / 80, frame 118 / 120 (all p > 0.2). Every
    missed blunder sat in a point where the robust stage rejected a good ray
    of the same point instead (a mis-attribution, not a test too weak).
Run
    ``python -m studies.mixed_block [--seed S] [--seeds N] [--quick] [--out DIR]``;
    prints, per seed, blunders found, false alarms, check-point RMSE and NEES,
    and the parameter NEES per sensor kind; ``--out`` writes
    ``mixed_block.json`` and ``mixed_block.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from .study_args import count, seed

__all__ = [
    "EPHEMERIS_FREE",
    "ISD_PATH",
    "ORBIT_FREE",
    "RPC_PITCH_DEG",
    "SPOT_VIEW_DEG",
    "WV1B_TURN_DEG",
    "MixedScene",
    "convergence_deg",
    "evaluate",
    "main",
    "make_mixed_block",
    "mixed_frame",
    "mixed_models",
    "scene_geometry",
    "summary",
    "turned_support",
    "view_directions",
]

ISD_PATH = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc" / "rpcm_wv01_2017.xml"
FRAME_H_M = 80.0  # height of the frame origin above the ellipsoid (Belgian lowland)
WV1B_TURN_DEG = 90.0  # wv1_b: the support data of wv1_a turned about the local vertical
SPOT_VIEW_DEG = 20.0  # SPOT across-track view angle, descending pass: the satellite west of the scene
RPC_PITCH_DEG = 20.0  # the IKONOS-like pair: +-20 deg along track
RPC_SIZE = (24_000, 18_000)  # (cols, rows) of the IKONOS-like images, 1 m: 24 x 18 km
RPC_H_RANGE_M = (-300.0, 500.0)  # heights spanned by the fitted RPCs (the DEM lies inside)
AIR_POSITION_M = (2500.0, -1500.0, 4600.0)  # the aerial frame, 4.6 km above the ground: 0.75 m
AIR_OPK_RAD = (0.01, -0.015, 0.3)
RELIEF_M = 250.0
EPHEMERIS_FREE = ("X_m", "Y_m", "Z_m", "omega_rad", "phi_rad", "kappa_rad")
ORBIT_FREE = ("dx0_m", "dy0_m", "dz0_m", "roll0_rad", "pitch0_rad", "yaw0_rad")
MAX_POINT_SIGMA_M = 3.0  # the rays of a point must fix it to 3 m (largest axis, image noise alone)
MIN_RAY_REDUNDANCY = 0.25  # every ray of a tie point with >= 3 rays is checked by the others
BORDER_FRACTION = 0.01  # points at least 1 % of the image size (>= 20 px) inside every image
IMAGE_IDS = ("wv1_a", "wv1_b", "spot", "rpc_1", "rpc_2", "air")


@dataclass
class MixedScene:
    """One simulated mixed block and its truth.

    Attributes
    ----------
    block : estimation.triangulation.Block
        The nominal (vendor) images, the points and the noisy observations.
    truth_enu : (N, 3) ndarray
        True ground points, metres in ``block.frame``.
    blunder : (K,) bool ndarray
        Observation carries a gross error.
    truth_params : dict
        Image id -> the true values of its sensor's parameters (``params`` of
        the true sensor: the sensor's own parameterisation and order).
    truth_sensors : dict
        Image id -> the true `factors.sensors.Sensor`.
    kinds : dict
        Image id -> sensor kind.
    image_sizes : dict
        Image id -> (n_cols, n_rows).
    build_s : float
        Seconds to build the scene.
    """

    block: object
    truth_enu: np.ndarray
    blunder: np.ndarray
    truth_params: dict
    truth_sensors: dict
    kinds: dict = dataclasses.field(default_factory=dict)
    image_sizes: dict = dataclasses.field(default_factory=dict)
    build_s: float = float("nan")


# ------------------------------------------------------------------ the six models
_CACHE: dict = {}


def _wv1():
    if "wv1" not in _CACHE:
        from factors.dg_isd import read_dg_isd

        _CACHE["wv1"] = read_dg_isd(ISD_PATH)
    return _CACHE["wv1"]


def mixed_frame():
    """The local frame: origin where the centre pixel of the WorldView-1 image sees `FRAME_H_M`."""
    from factors.geodesy import LocalFrame

    m = _wv1()
    lon, lat = m.localize(m.support.centre_col, m.support.centre_row, FRAME_H_M)
    return LocalFrame(float(lon), float(lat), FRAME_H_M)


def _quat_product(a, b):
    """Hamilton product a b of quaternions in the DigitalGlobe order (x, y, z, w); b may be (n, 4)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = np.asarray(b, float).T
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], -1)


def turned_support(model, frame, angle_deg: float):
    """An `EphemerisModel` whose satellite is ``model``'s turned by ``angle_deg`` about the local vertical.

    The whole spacecraft (ephemeris positions about the frame origin,
    velocities, attitude) is rotated by the active rotation R about the
    ellipsoid normal through ``frame``'s origin G0, counter-clockwise seen
    from above: ``p' = G0 + R (p - G0)``, ``v' = R v``, ``R(q') = R R(q)``
    (``q' = q_R q``). Rays through G0 stay rays through G0, so the centre
    pixel still sees the scene centre (to 0.1 px: the Earth-rotation term
    of the light time is not turned) at the same zenith angle, from an
    azimuth ``angle_deg`` further round; the footprint turns with it.
    """
    from factors.ephemeris import quaternion_matrix

    a = np.radians(angle_deg)
    up = frame.rotation[2]
    q_r = np.r_[up * np.sin(a / 2), np.cos(a / 2)]
    R = quaternion_matrix(q_r)
    s = model.support
    G0 = frame.origin_ecef
    q = _quat_product(q_r, s.att_q)
    q /= np.linalg.norm(q, axis=1)[:, None]
    s2 = dataclasses.replace(s, eph_p_ecef_m=G0 + (s.eph_p_ecef_m - G0) @ R.T, eph_v_ecef_m_s=s.eph_v_ecef_m_s @ R.T,
                             att_q=q, source=f"{s.source} turned {angle_deg:g} deg about the vertical")
    return dataclasses.replace(model, support=s2)


def mixed_models():
    """The six true-geometry models (before the parameter errors): {id: (kind, model, (n_cols, n_rows))}.

    Cached: the RPC fits take about a second each.
    """
    if "models" in _CACHE:
        return _CACHE["models"]
    from estimation.fitting import fit_rpc
    from studies.orbit_scenes import spot_like_camera
    from studies.scenes import aerial_frame_camera, ikonos_like_pushbroom

    frame = mixed_frame()
    wv1 = _wv1()
    wv1_b = turned_support(wv1, frame, WV1B_TURN_DEG)
    spot = spot_like_camera(SPOT_VIEW_DEG, frame.lon_deg, frame.lat_deg, FRAME_H_M)
    out = {"wv1_a": ("ephemeris", wv1, (wv1.support.n_cols, wv1.support.n_rows)),
           "wv1_b": ("ephemeris", wv1_b, (wv1_b.support.n_cols, wv1_b.support.n_rows)),
           "spot": ("orbit", spot, (spot.n_cols, spot.n_rows))}
    for name, pitch in (("rpc_1", RPC_PITCH_DEG), ("rpc_2", -RPC_PITCH_DEG)):
        cam = ikonos_like_pushbroom(pitch, n_cols=RPC_SIZE[0], n_rows=RPC_SIZE[1])
        fit = fit_rpc(cam, frame, h_range_m=RPC_H_RANGE_M)
        out[name] = ("rpc", fit.model, RPC_SIZE)
    air = aerial_frame_camera(AIR_POSITION_M, AIR_OPK_RAD)
    out["air"] = ("frame", air, (air.io.n_cols, air.io.n_rows))
    _CACHE["models"] = out
    return out


def _free(kind):
    return {"ephemeris": EPHEMERIS_FREE, "orbit": ORBIT_FREE}.get(kind)


def _nominal_and_truth(kind, model, frame, rng):
    """(BlockImage model, nominal Sensor, true Sensor) of one image; the errors drawn from the prior."""
    from factors.sensors import make_sensor
    from studies.scenes import biased_rpc

    free = _free(kind)
    opts = {"form": "shift"} if kind == "rpc" else {} if free is None else {"free": free}
    exact = make_sensor(kind, model, frame, **opts)
    sig = np.asarray(exact.prior_sigmas(), float)
    names = tuple(exact.param_names)
    mask = np.isin(names, free) if free is not None else np.ones(len(names), bool)
    mask &= np.isfinite(sig)
    z = rng.standard_normal(len(names))
    delta = np.where(mask, sig * z, 0.0)
    if kind == "rpc":
        # the vendor predicts truth - shift; the compensation that repairs it is +shift
        vendor = biased_rpc(model, delta)
        nominal = make_sensor(kind, vendor, frame, **opts)
        return vendor, nominal, nominal.with_params(nominal.params + delta)
    return model, exact, exact.with_params(exact.params + delta)


# ------------------------------------------------------------------ geometry helpers
def view_directions(sensor, P) -> np.ndarray:
    """(N, 3) unit lines of sight (ground towards the sensor, local frame) at points P: the kernel of
    the 2 x 3 point Jacobian of the projection, oriented upwards."""
    J = sensor.project_jacobians(P).J_point
    d = np.cross(J[:, 0], J[:, 1])
    d /= np.linalg.norm(d, axis=1)[:, None]
    return d * np.where(d[:, 2] < 0, -1.0, 1.0)[:, None]


def convergence_deg(sa, sb, P) -> np.ndarray:
    """(N,) angle between the lines of sight of sensors ``sa`` and ``sb`` at points P, degrees."""
    c = np.sum(view_directions(sa, P) * view_directions(sb, P), axis=1)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _inside(pr, size, border):
    return pr.ok & (pr.col >= border) & (pr.col <= size[0] - 1 - border) & (pr.row >= border) & (
        pr.row <= size[1] - 1 - border)


def _footprint_box(frame):
    """E, N bounds (m) of the WorldView-1 footprint at the frame height."""
    m = _wv1()
    s = m.support
    lon, lat = m.localize([0, s.n_cols - 1, s.n_cols - 1, 0], [0, 0, s.n_rows - 1, s.n_rows - 1], FRAME_H_M)
    en = frame.geodetic2enu(lon, lat, np.full(4, FRAME_H_M))
    return en[:, 0].min(), en[:, 0].max(), en[:, 1].min(), en[:, 1].max()


def _spread(P, n, rng):
    """Indices of n of the points P picked far apart (greedy max-min distance from a random start)."""
    pick = [int(rng.integers(len(P)))]
    d = np.linalg.norm(P[:, :2] - P[pick[0], :2], axis=1)
    for _ in range(n - 1):
        pick.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(P[:, :2] - P[pick[-1], :2], axis=1))
    return np.array(pick)


def _valid_subsets(A, vis, k, min_redundancy):
    """The subsets (s, k) of the images ``vis`` of size ``k`` meeting criteria (1) and (2) of the module
    docstring, from the whitened point Jacobians A (M, 2, 3) of one point (all subsets at once)."""
    subs = np.array(list(itertools.combinations(vis, k)), int).reshape(-1, k)
    if not subs.size:
        return subs
    As = A[subs]  # (s, k, 2, 3)
    U = np.einsum("skai,skaj->sij", As, As)
    ok = np.linalg.eigvalsh(U)[:, 0] > MAX_POINT_SIGMA_M**-2
    if min_redundancy > 0 and k >= 3 and ok.any():
        Ui = np.linalg.inv(np.where(ok[:, None, None], U, np.eye(3)))
        H = np.einsum("skai,sij,skbj->skab", As, Ui, As)  # hat blocks of each ray
        R = np.eye(2) - 0.5 * (H + np.swapaxes(H, -1, -2))  # redundancy matrices
        ok &= np.linalg.eigvalsh(R)[..., 0].min(axis=1) >= min_redundancy
    return subs[ok]


# ------------------------------------------------------------------ the block
def make_mixed_block(seed, *, n_tie=300, n_gcp=8, n_check=15, blunder_rate=0.07, sigma_px=0.5,
                     gcp_sigma_m=0.3, min_ray_redundancy=MIN_RAY_REDUNDANCY) -> MixedScene:
    """A simulated six-image mixed-sensor block with known truth (see the module docstring).

    Parameters
    ----------
    seed : int
        Seeds every random draw (parameter errors, DEM, points, rays, noise, blunders).
    n_tie, n_gcp, n_check : int
        Numbers of tie points, GCPs and check points.
    blunder_rate : float
        Blunders as a fraction of all observations (capped by the tie points
        with three or more rays: at most one per point).
    sigma_px : float
        Image noise of every measurement, pixels.
    gcp_sigma_m : float
        GCP survey accuracy per axis, metres (their stated covariance).
    min_ray_redundancy : float
        Criterion (2) of the module docstring for tie points with three or
        more rays (0: off).

    Returns
    -------
    MixedScene
    """
    from estimation.refinement import BlockObservations, BlockPoints
    from estimation.triangulation import Block, BlockImage
    from .scenes import survey_gcps
    from studies.scenes import terrain

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    frame = mixed_frame()
    models = mixed_models()
    images, truth_sensors, truth_params, nominal_sensors, kinds, sizes = [], {}, {}, {}, {}, {}
    for name in IMAGE_IDS:
        kind, model, size = models[name]
        block_model, nominal, true = _nominal_and_truth(kind, model, frame, rng)
        images.append(BlockImage(name, kind, block_model, form="shift", free=_free(kind)))
        nominal_sensors[name], truth_sensors[name] = nominal, true
        truth_params[name] = np.array(true.params, float)
        kinds[name], sizes[name] = kind, size
    M = len(IMAGE_IDS)
    # --- candidate ground points on a DEM over the WorldView-1 footprint
    e0, e1, n0, n1 = _footprint_box(frame)
    dem = terrain(rng, 0.5 * max(e1 - e0, n1 - n0), RELIEF_M)
    n_all = n_gcp + n_check + n_tie
    n_cand = 3 * n_all + 40 * n_gcp
    en = np.column_stack([rng.uniform(e0, e1, n_cand), rng.uniform(n0, n1, n_cand)])
    P = np.column_stack([en, dem.height(en[:, 0], en[:, 1])])
    sees = np.zeros((n_cand, M), bool)
    A = np.full((n_cand, M, 2, 3), np.nan)  # whitened point Jacobians of the true sensors
    col, row = np.full((n_cand, M), np.nan), np.full((n_cand, M), np.nan)
    for m, name in enumerate(IMAGE_IDS):
        size = sizes[name]
        border = max(20.0, BORDER_FRACTION * max(size))
        pr = truth_sensors[name].project_jacobians(P)
        ok = _inside(pr, size, border) & _inside(nominal_sensors[name].project(P), size, border)
        sees[:, m] = ok
        col[:, m], row[:, m] = pr.col, pr.row
        A[ok, m] = pr.J_point[ok] / sigma_px
    in_a = sees[:, 0]  # all over the footprint of the real image
    # --- roles: GCPs spread out, then check and tie points; rays drawn per point
    order = rng.permutation(np.flatnonzero(in_a & (sees.sum(1) >= 3)))
    pool = order[: 40 * n_gcp]
    gcp = pool[_spread(P[pool], n_gcp, rng)] if n_gcp else np.zeros(0, int)
    chosen = list(gcp)
    role = ["gcp"] * len(chosen)
    rays = [np.flatnonzero(sees[i]) for i in chosen]  # GCPs: every image that sees them
    it = iter(order[~np.isin(order, gcp)])
    for want_role, count, k_lo in (("check", n_check, 3), ("tie", n_tie, 2)):
        have = 0
        while have < count:
            try:
                i = next(it)
            except StopIteration:
                raise RuntimeError(f"too few determined {want_role} points; raise the candidates") from None
            vis = np.flatnonzero(sees[i])
            k = int(rng.integers(k_lo, 6))
            k = min(k, vis.size)
            if k < k_lo:
                continue
            good = _valid_subsets(A[i], vis, k, min_ray_redundancy if want_role == "tie" else 0.0)
            if not len(good):
                continue  # no subset of this size qualifies here: another point
            chosen.append(i)
            role.append(want_role)
            rays.append(good[rng.integers(len(good))])
            have += 1
    chosen = np.array(chosen, int)
    role = np.array(role, dtype=object)
    Pt = P[chosen]
    # --- observations: true projections plus noise
    pt = np.concatenate([np.full(len(r), j) for j, r in enumerate(rays)])
    img = np.concatenate(rays)
    oc = col[chosen[pt], img] + sigma_px * rng.standard_normal(pt.size)
    orow = row[chosen[pt], img] + sigma_px * rng.standard_normal(pt.size)
    # --- blunders: tie points with >= 3 rays, at most one per point, 5-50 px in a random direction
    blunder = np.zeros(pt.size, bool)
    n_rays = np.array([len(r) for r in rays])
    cand = np.flatnonzero((role == "tie") & (n_rays >= 3))
    n_bl = min(round(blunder_rate * pt.size), cand.size)
    for j in rng.choice(cand, n_bl, replace=False):
        k = rng.choice(np.flatnonzero(pt == j))
        blunder[k] = True
        size, ang = rng.uniform(5.0, 50.0), rng.uniform(0.0, 2 * np.pi)
        oc[k] += size * np.cos(ang)
        orow[k] += size * np.sin(ang)
    # --- GCP coordinates surveyed with their stated covariance; tie points unknown
    lon, lat, h = frame.enu2geodetic(Pt)
    lon, lat, h, cov = survey_gcps(lon, lat, h, role == "gcp", gcp_sigma_m, rng)
    tie = role == "tie"
    lon[tie] = lat[tie] = h[tie] = np.nan
    points = BlockPoints(tuple(f"{r[0]}{j}" for j, r in enumerate(role)), lon, lat, h, role, cov)
    obs = BlockObservations(pt, img, oc, orow, np.full(pt.size, float(sigma_px)))
    block = Block(tuple(images), points=points, observations=obs, frame=frame)
    return MixedScene(block, Pt, blunder, truth_params, truth_sensors, kinds, sizes, time.perf_counter() - t0)


# ------------------------------------------------------------------ evaluation
def scene_geometry(sc: MixedScene) -> dict:
    """Observations per image; per pair of images the median convergence (deg) at the points both observe."""
    b = sc.block
    o = b.observations
    ids = [im.id for im in b.images]
    out = {"observations": {}, "convergence_deg": {}}
    for m, name in enumerate(ids):
        out["observations"][name] = int(np.sum(o.image == m))
    sens = [sc.truth_sensors[i] for i in ids]
    for a in range(len(ids)):
        for c in range(a + 1, len(ids)):
            pa = set(o.point[o.image == a].tolist()) & set(o.point[o.image == c].tolist())
            if not pa:
                continue
            P = sc.truth_enu[sorted(pa)]
            out["convergence_deg"][f"{ids[a]}/{ids[c]}"] = float(np.median(convergence_deg(sens[a], sens[c], P)))
    return out


def _truth_of(sc, im):
    """True values of an adjusted image's parameters, in the result's order (matched by name)."""
    true = sc.truth_sensors[im.id]
    t = dict(zip(true.param_names, np.asarray(true.params, float)))
    return np.array([t[n] for n in im.param_names])


def evaluate(sc: MixedScene, res) -> dict:
    """Blunders found / false alarms, check-point RMSE and NEES, parameter NEES per sensor kind.

    False alarms are good observations rejected as located blunders; the good rays rejected with a
    point whose blunder could not be located (``located=False``, the engine does not call them
    blunders) are counted apart, with those points."""
    rej = np.array([r.index for r in res.rejected], int)
    located = np.array([r.index for r in res.rejected if r.located], int)
    whole = np.array([r.index for r in res.rejected if not r.located], int)
    found = int(np.isin(np.flatnonzero(sc.blunder), rej).sum())
    false = int((~sc.blunder[located]).sum()) if located.size else 0
    out = {"blunders": int(sc.blunder.sum()), "found": found, "good": int((~sc.blunder).sum()),
           "false_alarms": false, "good_in_unlocatable": int((~sc.blunder[whole]).sum()) if whole.size else 0,
           "unlocatable_points": len(res.unlocatable_points),
           "converged": bool(res.converged), "clean": bool(res.clean)}
    chk = res.check
    e = np.asarray(chk.errors_enu_m, float)
    out["check_n"] = int(e.shape[0])
    out["check_rmse_enu_m"] = np.sqrt(np.mean(e**2, axis=0)).tolist()
    out["check_nees"] = float(res.check_nees_joint)
    out["check_nees_dof"] = int(res.check_nees_dof)
    per_kind = {}
    for im in res.images:
        kind = sc.kinds[im.id]
        d = np.asarray(im.values, float) - _truth_of(sc, im)
        per_kind.setdefault(kind, []).append((im.id, d))
    nees = {}
    for kind, items in per_kind.items():
        ids = [i for i, _ in items]
        d = np.concatenate([x for _, x in items])
        _, C = res.joint_covariance(image_ids=tuple(ids))
        nees[kind] = {"nees": float(d @ np.linalg.solve(C, d)), "dof": int(d.size)}
    out["param_nees"] = nees
    return out


# ------------------------------------------------------------------ the study
def run(seeds, **scene_kw) -> list:
    """One scene per seed (`make_mixed_block` with ``scene_kw``), triangulated and evaluated; prints a line each."""
    from estimation.triangulation import triangulate

    rows = []
    for seed in seeds:
        sc = make_mixed_block(seed, **scene_kw)
        t = time.perf_counter()
        res = triangulate(sc.block)
        r = {"seed": int(seed), "build_s": sc.build_s, "adjust_s": time.perf_counter() - t,
             "observations": int(sc.blunder.size), **evaluate(sc, res)}
        rows.append(r)
        _print_row(r)
    return rows


def _print_row(r):
    """Print one seed's line."""
    pn = " ".join(f"{k} {v['nees']:.1f}/{v['dof']}" for k, v in sorted(r["param_nees"].items()))
    print(f"seed {r['seed']:3d}: blunders {r['found']}/{r['blunders']}, false {r['false_alarms']}/{r['good']}, "
          f"{r.get('unlocatable_points', 0)} point(s) rejected whole ({r.get('good_in_unlocatable', 0)} good rays), "
          f"check RMSE E/N/U {'/'.join(f'{x:.2f}' for x in r['check_rmse_enu_m'])} m, "
          f"check NEES {r['check_nees']:.1f}/{r['check_nees_dof']}, param NEES {pn}; "
          f"build {r['build_s']:.1f} s, adjust {r['adjust_s']:.1f} s" + ("" if r["converged"] else " NOT CONVERGED"))


def summary(rows) -> dict:
    """Pooled over seeds: detection rates, the summed NEES with their chi-square p-values (two-sided)."""
    from scipy import stats

    def p2(x, d):
        return float(2 * min(stats.chi2.cdf(x, d), stats.chi2.sf(x, d)))

    s = {"seeds": len(rows), "found": sum(r["found"] for r in rows), "blunders": sum(r["blunders"] for r in rows),
         "false_alarms": sum(r["false_alarms"] for r in rows), "good": sum(r["good"] for r in rows),
         "good_in_unlocatable": sum(r.get("good_in_unlocatable", 0) for r in rows),
         "unlocatable_points": sum(r.get("unlocatable_points", 0) for r in rows),
         "converged": all(r["converged"] for r in rows)}
    s["found_rate"] = s["found"] / max(s["blunders"], 1)
    s["false_rate"] = s["false_alarms"] / max(s["good"], 1)
    s["unlocatable_rate"] = s["good_in_unlocatable"] / max(s["good"], 1)
    x, d = sum(r["check_nees"] for r in rows), sum(r["check_nees_dof"] for r in rows)
    s["check_nees"] = {"sum": x, "dof": d, "mean_per_dof": x / d, "p_two_sided": p2(x, d)}
    e = np.array([r["check_rmse_enu_m"] for r in rows]) ** 2
    s["check_rmse_enu_m"] = np.sqrt(e.mean(axis=0)).tolist()
    s["param_nees"] = {}
    for kind in sorted({k for r in rows for k in r["param_nees"]}):
        x = sum(r["param_nees"][kind]["nees"] for r in rows if kind in r["param_nees"])
        d = sum(r["param_nees"][kind]["dof"] for r in rows if kind in r["param_nees"])
        s["param_nees"][kind] = {"sum": x, "dof": d, "mean_per_dof": x / d, "p_two_sided": p2(x, d)}
    return s


def _nees_cell(x, dof, p=None) -> str:
    return f"{x:.1f} / {dof}" + ("" if p is None else f" (p {p:.2f})")


def _markdown(rows, s) -> str:
    kinds = sorted(s["param_nees"])
    head = ["seed", "found / blunders", "false / good", "points rejected whole (good rays)", "check RMSE E, N, U (m)",
            "check NEES / dof"] + [
        f"{k} NEES / dof" for k in kinds]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["seed"]), f"{r['found']} / {r['blunders']}", f"{r['false_alarms']} / {r['good']}",
                 f"{r.get('unlocatable_points', 0)} ({r.get('good_in_unlocatable', 0)})", ", ".join(f"{x:.2f}" for x in r["check_rmse_enu_m"]),
                 _nees_cell(r["check_nees"], r["check_nees_dof"])]
        cells += [_nees_cell(r["param_nees"][k]["nees"], r["param_nees"][k]["dof"]) for k in kinds]
        md.append("| " + " | ".join(cells) + " |")
    cells = ["all", f"{s['found']} / {s['blunders']} ({100 * s['found_rate']:.1f} %)",
             f"{s['false_alarms']} / {s['good']} ({100 * s['false_rate']:.2f} %)",
             f"{s['unlocatable_points']} ({s['good_in_unlocatable']}, {100 * s['unlocatable_rate']:.2f} %)", ", ".join(f"{x:.2f}" for x in s["check_rmse_enu_m"]),
             _nees_cell(s["check_nees"]["sum"], s["check_nees"]["dof"], s["check_nees"]["p_two_sided"])]
    cells += [_nees_cell(v["sum"], v["dof"], v["p_two_sided"]) for v in (s["param_nees"][k] for k in kinds)]
    md.append("| " + " | ".join(cells) + " |")
    return "\n".join(md)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=seed, default=0, help="first random seed (default 0)")
    p.add_argument("--seeds", type=count, default=None, help="number of seeds, from --seed on (default 1)")
    p.add_argument("--quick", action="store_true", help="one seed, 120 tie points")
    p.add_argument("--out", default=None, help="folder for mixed_block.json and mixed_block.md")
    a = p.parse_args(argv)
    if a.quick and a.seeds is not None:
        p.error("--quick runs one seed: leave out --seeds, or leave out --quick")
    a.seeds = 1 if a.seeds is None else a.seeds
    kw = {"n_tie": 120} if a.quick else {}
    seeds = [a.seed] if a.quick else list(range(a.seed, a.seed + a.seeds))
    print(f"seeds {seeds[0]}..{seeds[-1]}")
    sc = make_mixed_block(seeds[0], **kw)
    geo = scene_geometry(sc)
    print("observations per image: " + ", ".join(f"{k} {v}" for k, v in geo["observations"].items()))
    print("median convergence (deg): " + ", ".join(f"{k} {v:.1f}" for k, v in geo["convergence_deg"].items()))
    rows = run(seeds, **kw)
    s = summary(rows)
    text = _markdown(rows, s)
    print(text)
    if a.out is not None:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "mixed_block.md").write_text(text + "\n")
        (out / "mixed_block.json").write_text(json.dumps({"rows": rows, "summary": s, "geometry": geo}, indent=1))
    return rows, s


if __name__ == "__main__":
    main()
