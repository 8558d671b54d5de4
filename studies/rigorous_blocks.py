"""Simulated rigorous-model blocks at scale, with their truth: aerial frame, satellite pushbroom, WorldView-1.

The rigorous-model counterpart of `studies.bench_triangulation.simulate_block`
(RPC): large blocks of one sensor kind built with the package's public API
only (`estimation.triangulation.Block`, `BlockImage`;
`estimation.refinement.BlockPoints`, `BlockObservations`; the sensor adapters
of `factors.sensors`), for benchmarks (`studies.bench_rigorous_blocks`) and
tests.

The three blocks
----------------
=============  ==============================================================
``frame``      An aerial frame block: pinhole camera WITHOUT lens distortion
               (`FRAME_IO`: f 120 mm, 8000 x 6000 pixels of 12 um; so that
               GTSAM's ``Cal3_S2`` is the same camera), flying
               `FRAME_HEIGHT_M` (1200 m) above the mean terrain (0.12 m
               GSD, 960 x 720 m footprint), x (columns) east, on a grid of
               strips with `OVERLAP` (60 %) forward and side overlap.
               Adjusted: the EO (X, Y, Z, omega, phi, kappa) of every image,
               a-priori errors `FRAME_EO_SIGMAS` (0.5 m, 0.5 mrad: GNSS/IMU).
``pushbroom``  IKONOS-like satellite pushbrooms (`studies.scenes.
               ikonos_like_pushbroom`: 680 km, 1 m GSD, 10,000 x 10,000
               pixels, flying north), looking `PUSHBROOM_PITCHES_DEG` along
               track, translated on the ground onto a grid of footprints
               overlapping by 60 %. Adjusted: the QUADRATIC EO polynomials,
               18 coefficients per image (6 EO elements x 3 powers of
               time), a-priori errors `PUSHBROOM_SIGMAS` (each term alone
               moves its element by 2 m or 10 urad at the image ends).
``ephemeris``  WorldView-1-like images: the real DigitalGlobe support data
               bundled with the tests (`studies.mixed_block.ISD_PATH`: 0.5 m,
               35,180 x 26,828 pixels, 25 deg off nadir), turned about the
               vertical through the scene centre by `EPHEMERIS_TURNS_DEG`
               (`studies.mixed_block.turned_support`: three view azimuths
               120 deg apart, 43 deg convergence) and translated on the
               ground (`translated_support`) onto a grid of footprints
               overlapping by 60 %. Adjusted: `EPHEMERIS_FREE` of the 23
               corrections (position and attitude offsets, attitude
               drifts), a-priori errors the sensor's default sigmas.
=============  ==============================================================

Truth
    Each image's nominal (a-priori) sensor is what the block gets; its true
    sensor is ``nominal.with_params(nominal.params + sigma z)``, z ~ N(0, 1),
    sigma the image's prior sigmas (`BlockImage.prior_sigmas`). Ground points
    lie on a seeded smooth DEM (`studies.scenes.terrain`) over the block.
    Every point (GCPs, check points, tie points) is seen in exactly three
    images: three random images among those whose footprint contains it
    (frame), or one random image of each of the three view directions
    (pushbroom, ephemeris: good intersection geometry). Measurements are the
    true projections plus Gaussian noise of ``sigma_px``; GCPs are surveyed
    with ``gcp_sigma_m`` per axis (their coordinates perturbed by it, their
    stated covariance ``gcp_sigma_m^2 I``); blunders (``blunder_rate``) of
    5-50 px in a random direction hit tie points, at most one per point.
    Points are at least `BORDER_FRACTION` of the image size inside each
    image that sees them.
Cost
    Candidate points are tested against each image's footprint (its corners
    localised at the lowest and highest terrain heights) and projected only
    into the three images chosen for them, in one vectorised call per image;
    the 50,000-point blocks build in a few seconds (pushbroom and ephemeris
    projections solve for the imaging time: about 20-45 us a point).

Conventions: the local frame of every block is `block_frame` (the ENU frame
of the WorldView-1 scene, `studies.mixed_block.mixed_frame`), metres; lon/lat
degrees (WGS84), h metres above the WGS84 ellipsoid; pixels (col, row), (0,
0) the centre of the top-left pixel; angles radians.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BORDER_FRACTION",
    "EPHEMERIS_FREE",
    "EPHEMERIS_TURNS_DEG",
    "FRAME_EO_SIGMAS",
    "FRAME_HEIGHT_M",
    "FRAME_IO",
    "GCP_SIGMA_M",
    "OVERLAP",
    "PUSHBROOM_PITCHES_DEG",
    "PUSHBROOM_SIGMAS",
    "RigorousBlock",
    "block_frame",
    "cal3_s2_parameters",
    "grid_offsets",
    "simulate_ephemeris_block",
    "simulate_frame_block",
    "simulate_pushbroom_block",
    "translated_support",
    "world_T_camera",
]

OVERLAP = 0.6
"""Forward and side overlap of neighbouring footprints (the grid step is 1 - OVERLAP of a footprint)."""

BORDER_FRACTION = 0.01
"""Points at least this fraction of the image size inside every image that sees them."""

GCP_SIGMA_M = 0.3
"""GCP survey sigma per axis, metres."""

FRAME_IO = {"f_mm": 120.0, "pixel_size_mm": 0.012, "n_cols": 8000, "n_rows": 6000}
"""The aerial frame camera: principal distance, pixel size (mm), image size (pixels); no distortion,
principal point at the image centre."""

FRAME_HEIGHT_M = 1200.0
"""Flying height of the frame block above the mean terrain, metres (GSD 0.12 m)."""

FRAME_EO_SIGMAS = {"position_m": 0.5, "rotation_rad": 5e-4}
"""A-priori (and simulated) errors of the frame EO: 0.5 m per axis, 0.5 mrad per angle (GNSS/IMU)."""

PUSHBROOM_PITCHES_DEG = (-20.0, 0.0, 20.0)
"""Along-track view angles of the pushbroom images (grid cell (ix, iy) uses index (ix + iy) mod 3)."""

PUSHBROOM_SIGMAS = {"position_m": 2.0, "angle_rad": 1e-5}
"""A-priori (and simulated) errors of the pushbroom EO terms (`PushbroomSensor.prior_sigmas` keywords):
each term alone moves its element by 2 m or 1e-5 rad (7 m on the ground) at the image ends."""

EPHEMERIS_TURNS_DEG = (0.0, 120.0, 240.0)
"""Turns of the WorldView-1 support data about the vertical (grid cell (ix, iy) uses (ix + iy) mod 3)."""

EPHEMERIS_FREE = ("omega_rad", "phi_rad", "kappa_rad", "omega_rate_rad_s", "phi_rate_rad_s", "kappa_rate_rad_s",
                  "X_m", "Y_m", "Z_m")
"""The adjusted WorldView-1 corrections: attitude offsets and drifts, position offsets (9 of the 23)."""

_BLUNDER_PX = (5.0, 50.0)  # blunder sizes, uniform, pixels
_MAX_ROUNDS = 200  # candidate draws before giving up on a block without common footprints


# ------------------------------------------------------------------ the record
@dataclass(frozen=True)
class RigorousBlock:
    """A simulated rigorous-model block with its truth.

    Attributes
    ----------
    block : estimation.triangulation.Block
        The nominal images, the points (GCPs first, then check points, then
        tie points) and the observations (three per point, point-major).
    kind : str
        The sensor kind of every image ("frame", "pushbroom", "ephemeris").
    param_names : tuple of str
        Names of each image's parameters (the sensor's order).
    truth_params : (M, k) ndarray
        True values of every image's parameters, units of ``param_names``.
    nominal_params : (M, k) ndarray
        The a-priori values (the blocks' sensors' ``params``, the prior means).
    prior_sigmas : (M, k) ndarray
        The sigmas the errors were drawn with, also the images' prior sigmas.
    truth_sensors : tuple of factors.sensors.Sensor
        The true sensors (in ``block.frame``).
    truth_enu_m : (N, 3) ndarray
        True ground points, metres in ``block.frame``.
    lon_deg, lat_deg, h_m : (N,) ndarray
        The same, geodetic (degrees; metres above the ellipsoid).
    true_pixels : (K, 2) ndarray
        The true projections (col, row) of the observations, pixels.
    blunder : (K,) bool ndarray
        The observation carries a gross error.
    sigma_px : float
        Image noise, pixels.
    seed : int
    build_s : float
        Seconds to build the block.
    calibration : (5,) ndarray or None
        Frame blocks: GTSAM ``Cal3_S2`` parameters (fx, fy, s, u0, v0) in
        pixels (`cal3_s2_parameters`), the same for every image.
    world_T_camera_true, world_T_camera_nominal : (M, 4, 4) ndarray or None
        Frame blocks: GTSAM poses (camera to local frame; camera x right, y
        down, z forward) of the true and of the nominal EO (`world_T_camera`).
    """

    block: object
    kind: str
    param_names: tuple
    truth_params: np.ndarray
    nominal_params: np.ndarray
    prior_sigmas: np.ndarray
    truth_sensors: tuple
    truth_enu_m: np.ndarray
    lon_deg: np.ndarray
    lat_deg: np.ndarray
    h_m: np.ndarray
    true_pixels: np.ndarray
    blunder: np.ndarray
    sigma_px: float
    seed: int
    build_s: float
    calibration: np.ndarray | None = None
    world_T_camera_true: np.ndarray | None = None
    world_T_camera_nominal: np.ndarray | None = None


# ------------------------------------------------------------------ frame and grids
def block_frame():
    """The local ENU frame of every simulated block: that of the WorldView-1 scene (`studies.mixed_block`)."""
    from studies.mixed_block import mixed_frame

    return mixed_frame()


def grid_offsets(n_images: int, step_e_m: float, step_n_m: float):
    """Grid cells of ``n_images`` images, centred on the origin.

    ceil(sqrt(2 n)) columns (east) by as many rows (north) as needed, filled
    row by row, as `studies.bench_triangulation.simulate_block`.

    Returns
    -------
    ix, iy : (n,) int ndarray
        Column and row of each image.
    offsets_m : (n, 2) ndarray
        (east, north) of each cell centre, metres.
    """
    nx = math.ceil(math.sqrt(2 * n_images))
    ny = math.ceil(n_images / nx)
    ix, iy = np.arange(n_images) % nx, np.arange(n_images) // nx
    off = np.column_stack([(ix - 0.5 * (nx - 1)) * step_e_m, (iy - 0.5 * (ny - 1)) * step_n_m])
    return ix, iy, off


# ------------------------------------------------------------------ GTSAM's camera
def cal3_s2_parameters(io) -> np.ndarray:
    """GTSAM ``Cal3_S2`` (fx, fy, s, u0, v0), pixels, of a distortion-free `factors.frame.FrameIO`.

    Notes
    -----
    The package: x_mm = -f p_cam[0] / p_cam[2] + x0, col = cx + x_mm / pixel;
    y_mm = -f p_cam[1] / p_cam[2] + y0, row = cy - y_mm / pixel (camera x
    right, y up, z towards the viewer). GTSAM: u = fx X / Z + u0, v = fy Y /
    Z + v0 with X = p_cam[0], Y = -p_cam[1], Z = -p_cam[2] (x right, y down,
    z forward), so fx = fy = f / pixel, s = 0, u0 = cx + x0 / pixel, v0 = cy -
    y0 / pixel.

    Raises
    ------
    ValueError
        If ``io`` has lens distortion (Cal3_S2 has none).
    """
    if io.has_distortion:
        raise ValueError("`io` has lens distortion; GTSAM's Cal3_S2 is a pinhole without it")
    f_px = io.f_mm / io.pixel_size_mm
    return np.array([f_px, f_px, 0.0, io.centre_col_px + io.x0_mm / io.pixel_size_mm,
                     io.centre_row_px - io.y0_mm / io.pixel_size_mm])


def world_T_camera(position_m, opk_rad) -> np.ndarray:
    """GTSAM poses (camera to local frame, 4 x 4) of frame EOs.

    Parameters
    ----------
    position_m : (M, 3) array_like
        Projection centres, local ENU metres.
    opk_rad : (M, 3) array_like
        (omega, phi, kappa), radians (`factors.rotations`: p_cam = M (X - Xs)).

    Returns
    -------
    T : (M, 4, 4) ndarray
        [[R, t], [0, 1]] with t = Xs and R = M' diag(1, -1, -1): GTSAM's
        camera axes (x right, y down, z forward) are the package's (x right,
        y up, z towards the viewer) with y and z flipped.
    """
    from factors.rotations import opk_matrix

    pos = np.atleast_2d(np.asarray(position_m, float))
    opk = np.atleast_2d(np.asarray(opk_rad, float))
    Mr = opk_matrix(opk[:, 0], opk[:, 1], opk[:, 2])
    T = np.zeros((pos.shape[0], 4, 4))
    T[:, :3, :3] = np.swapaxes(Mr, -1, -2) * np.array([1.0, -1.0, -1.0])  # M' diag(1, -1, -1)
    T[:, :3, 3] = pos
    T[:, 3, 3] = 1.0
    return T


# ------------------------------------------------------------------ the ephemeris images
def translated_support(model, frame, d_enu_m):
    """An `EphemerisModel` whose satellite is ``model``'s moved by ``d_enu_m`` (local ENU metres).

    Every ephemeris position moves by the ECEF vector ``R' d`` (R =
    ``frame.rotation``); velocities and attitude are kept, so each line of
    sight moves parallel to itself and the footprint by about ``d`` (to the
    Earth's curvature: d^2 / 2R, 8 m of height at 10 km).
    """
    d = np.asarray(d_enu_m, float).reshape(3) @ frame.rotation
    s = model.support
    s2 = dataclasses.replace(s, eph_p_ecef_m=s.eph_p_ecef_m + d,
                             source=f"{s.source} moved by ENU {np.round(d_enu_m, 3).tolist()} m")
    return dataclasses.replace(model, support=s2)


# ------------------------------------------------------------------ the shared builder
def _footprint(sensor, h_m, border):
    """(H, 4, 2) east/north corners (m) of the image box inset by ``border`` (2,) pixels, localised at each
    of the heights ``h_m`` (H,) (m above the ellipsoid), in one call.

    One height correction of the plane localisation (``iterations=1``,
    where the sensor has the option): centimetres at 20 km from the origin,
    far below the `BORDER_FRACTION` margin these footprints are used with.
    """
    h = np.atleast_1d(np.asarray(h_m, float))
    c0, c1, r0, r1 = sensor.image_box
    c = np.tile([c0 + border[0], c1 - border[0], c1 - border[0], c0 + border[0]], h.size)
    r = np.tile([r0 + border[1], r0 + border[1], r1 - border[1], r1 - border[1]], h.size)
    p, st = sensor.localize(c, r, np.repeat(h, 4), iterations=1)
    if np.any(st != 0):
        raise RuntimeError(f"a {sensor.kind} image corner does not reach the heights {h} m (status {st})")
    return p[:, :2].reshape(h.size, 4, 2)


def _inside_quads(quads, en):
    """(n,) bool: points ``en`` (n, 2) inside every convex quadrilateral of ``quads`` (H, 4, 2).

    Bounding-box test first; the edge-side test (either orientation) on the points inside it.
    """
    lo, hi = quads.min(axis=1).max(axis=0), quads.max(axis=1).min(axis=0)
    idx = np.flatnonzero((en[:, 0] > lo[0]) & (en[:, 0] < hi[0]) & (en[:, 1] > lo[1]) & (en[:, 1] < hi[1]))
    e, n = en[idx, 0], en[idx, 1]
    keep = np.ones(idx.size, bool)
    for q in quads:
        pos = np.ones(idx.size, bool)
        neg = np.ones(idx.size, bool)
        for a in range(4):
            b = (a + 1) % 4
            side = (q[b, 0] - q[a, 0]) * (n - q[a, 1]) - (q[b, 1] - q[a, 1]) * (e - q[a, 0])
            pos &= side > 0
            neg &= side < 0
        keep &= pos | neg
    out = np.zeros(en.shape[0], bool)
    out[idx[keep]] = True
    return out


def _pick_images(vis, classes, n_views, rng):
    """(c, n_views) image indices (sorted) per candidate and (c,) bool: enough visible images.

    ``classes`` None: ``n_views`` random visible images; else one random
    visible image of each class (``n_views`` classes).
    """
    c, M = vis.shape
    score = np.where(vis, rng.random((c, M)), -1.0)
    if classes is None:
        pick = np.argpartition(-score, n_views - 1, axis=1)[:, :n_views]
        ok = np.take_along_axis(score, pick, axis=1).min(axis=1) >= 0
    else:
        pick = np.empty((c, n_views), int)
        ok = np.ones(c, bool)
        for b in range(n_views):
            sc = np.where((classes == b)[None, :], score, -1.0)
            pick[:, b] = np.argmax(sc, axis=1)
            ok &= sc[np.arange(c), pick[:, b]] >= 0
    return np.sort(pick, axis=1), ok


def _build(kind, images, nominal, truth, frame, rng, *, n_points, n_gcp, n_check, sigma_px, gcp_sigma_m,
           blunder_rate, relief_m, classes, seed, t0, n_views=3, **extra):
    """Points, observations and the `Block` of a simulated block (see the module docstring)."""
    from estimation.refinement import BlockObservations, BlockPoints
    from estimation.triangulation import Block
    from .scenes import survey_gcps
    from studies.scenes import terrain

    for name, v in (("n_points", n_points), ("n_gcp", n_gcp), ("n_check", n_check)):
        if v < 0:
            raise ValueError(f"`{name}` must be >= 0, got {v}")
    if not sigma_px > 0:
        raise ValueError(f"`sigma_px` must be > 0, got {sigma_px}")
    if not gcp_sigma_m >= 0:
        raise ValueError(f"`gcp_sigma_m` must be >= 0, got {gcp_sigma_m}")
    if not 0 <= blunder_rate < 1:
        raise ValueError(f"`blunder_rate` must be in [0, 1), got {blunder_rate}")
    M = len(images)
    # --- footprints at the lowest and highest terrain heights (a point inside both is inside the image)
    box = np.array([s.image_box for s in truth])
    size = np.column_stack([box[:, 1] - box[:, 0], box[:, 3] - box[:, 2]])
    border = BORDER_FRACTION * size
    allq = np.concatenate([_footprint(s, frame.h_m, 2 * b)[0] for s, b in zip(truth, border)])
    e0, n0 = allq.min(axis=0)
    e1, n1 = allq.max(axis=0)
    dem = terrain(rng, 0.5 * max(e1 - e0, n1 - n0), relief_m)
    u = np.linspace(-1.0, 1.0, 41)
    zz = dem.height(*np.meshgrid(0.5 * (e0 + e1) + 0.5 * (e1 - e0) * u, 0.5 * (n0 + n1) + 0.5 * (n1 - n0) * u))
    h_lo, h_hi = frame.h_m + zz.min(), frame.h_m + zz.max()
    quads = [_footprint(s, (h_lo, h_hi), 2 * b) for s, b in zip(truth, border)]
    allq = np.concatenate(quads).reshape(-1, 2)
    e0, n0 = allq.min(axis=0)
    e1, n1 = allq.max(axis=0)
    # --- candidates until enough points are seen in three images
    need = n_gcp + n_check + n_points
    got = {"P": [], "img": [], "px": []}
    have = drawn = 0
    for _ in range(_MAX_ROUNDS):
        if have >= need:
            break
        # scale the draw by the yield so far (the share of the bounding box seen by three images)
        rate = have / drawn if have else 0.5
        c = max(int(1.2 * (need - have) / max(rate, 1e-3)), 512)
        drawn += c
        en = np.column_stack([rng.uniform(e0, e1, c), rng.uniform(n0, n1, c)])
        P = np.column_stack([en, dem.height(en[:, 0], en[:, 1])])
        vis = np.zeros((c, M), bool)
        for m, q in enumerate(quads):
            vis[:, m] = _inside_quads(q, en)
        seen = np.flatnonzero(vis.sum(axis=1) >= n_views)
        vis, en, P = vis[seen], en[seen], P[seen]
        pick, ok = _pick_images(vis, classes, n_views, rng)
        idx = np.flatnonzero(ok)
        pick = pick[idx]
        P = P[idx]
        # one projection call per image over the observations assigned to it
        px = np.full(pick.shape + (2,), np.nan)
        for m in range(M):
            rr, kk = np.nonzero(pick == m)
            if rr.size == 0:
                continue
            pr = truth[m].project(P[rr])
            inside = (pr.ok & (pr.col >= box[m, 0] + border[m, 0]) & (pr.col <= box[m, 1] - border[m, 0])
                      & (pr.row >= box[m, 2] + border[m, 1]) & (pr.row <= box[m, 3] - border[m, 1]))
            px[rr, kk] = np.where(inside[:, None], pr.pixels, np.nan)
        good = np.all(np.isfinite(px), axis=(1, 2))
        got["P"].append(P[good])
        got["img"].append(pick[good])
        got["px"].append(px[good])
        have += int(good.sum())
    else:
        raise RuntimeError(f"too few points seen in {n_views} images of the {kind} block; the footprints hardly "
                           "overlap")
    Pt = np.concatenate(got["P"])[:need]
    img = np.concatenate(got["img"])[:need]
    true_px = np.concatenate(got["px"])[:need].reshape(-1, 2)
    N = need
    K = N * n_views
    pt = np.repeat(np.arange(N), n_views)
    role = np.array(["gcp"] * n_gcp + ["check"] * n_check + ["tie"] * n_points, dtype=object)
    # --- observations: true projections plus noise, then blunders in tie points (one per point at most)
    obs_px = true_px + sigma_px * rng.standard_normal((K, 2))
    blunder = np.zeros(K, bool)
    tie_pts = np.flatnonzero(role == "tie")
    n_bl = min(round(blunder_rate * K), tie_pts.size)
    if n_bl:
        which = rng.choice(tie_pts, n_bl, replace=False)
        k = which * n_views + rng.integers(0, n_views, n_bl)
        blunder[k] = True
        size_px = rng.uniform(*_BLUNDER_PX, n_bl)
        ang = rng.uniform(0.0, 2 * np.pi, n_bl)
        obs_px[k] += size_px[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    # --- points: GCPs surveyed with their stated covariance, check points exact, tie points unknown
    lon_t, lat_t, h_t = (np.asarray(a, float) for a in frame.enu2geodetic(Pt))
    lon, lat, h, cov = survey_gcps(lon_t, lat_t, h_t, role == "gcp", gcp_sigma_m, rng)
    tie = role == "tie"
    lon[tie] = lat[tie] = h[tie] = np.nan
    ids = tuple([f"g{i}" for i in range(n_gcp)] + [f"c{i}" for i in range(n_check)]
                + [f"t{i}" for i in range(n_points)])
    points = BlockPoints(ids, lon, lat, h, role, cov)
    obs = BlockObservations(pt, img.reshape(-1), obs_px[:, 0].copy(), obs_px[:, 1].copy(),
                            np.full(K, float(sigma_px)))
    block = Block(tuple(images), points=points, observations=obs, frame=frame)
    return RigorousBlock(
        block=block, kind=kind, param_names=tuple(nominal[0].param_names),
        truth_params=np.array([s.params for s in truth], float),
        nominal_params=np.array([s.params for s in nominal], float),
        prior_sigmas=np.array([im.prior_sigmas for im in images], float), truth_sensors=tuple(truth),
        truth_enu_m=Pt, lon_deg=lon_t, lat_deg=lat_t, h_m=h_t, true_pixels=true_px, blunder=blunder,
        sigma_px=float(sigma_px), seed=int(seed), build_s=time.perf_counter() - t0, **extra)


def _perturbed(nominal, sig, rng):
    """The true sensors: ``nominal.params + sig * z`` (z ~ N(0, 1) per parameter)."""
    return [s.with_params(s.params + sg * rng.standard_normal(sg.size)) for s, sg in zip(nominal, sig)]


# ------------------------------------------------------------------ the three simulators
def simulate_frame_block(n_images: int = 50, n_points: int = 50_000, n_gcp: int = 200, seed: int = 0,
                         sigma_px: float = 0.5, blunder_rate: float = 0.0, *, n_check: int = 0,
                         gcp_sigma_m: float = GCP_SIGMA_M, relief_m: float = 60.0,
                         position_sigma_m: float = FRAME_EO_SIGMAS["position_m"],
                         rotation_sigma_rad: float = FRAME_EO_SIGMAS["rotation_rad"]) -> RigorousBlock:
    """An aerial frame block (pinhole, no distortion) with known truth (see the module docstring).

    Parameters
    ----------
    n_images : int
        Images (>= 3), on `grid_offsets` with steps of 1 - `OVERLAP` of the
        footprint (384 m east, 288 m north).
    n_points, n_gcp : int
        Tie points and GCPs, each seen in exactly three images.
    seed : int
        Seeds every draw (nominal attitudes, EO errors, DEM, points, noise, blunders).
    sigma_px : float
        Image noise, pixels.
    blunder_rate : float
        Blunders as a fraction of all observations (tie points only, one per point at most).
    n_check : int
        Check points (known coordinates, not used by the adjustment), three rays each.
    gcp_sigma_m : float
        GCP survey sigma per axis, metres (0: exact GCPs).
    relief_m : float
        Height range of the terrain, metres.
    position_sigma_m, rotation_sigma_rad : float
        A-priori EO errors, metres per axis and radians per angle (the priors
        and the sigmas the true EO is drawn with).

    Returns
    -------
    RigorousBlock
        With ``calibration`` (Cal3_S2 of `FRAME_IO`) and the GTSAM poses of
        the true and nominal EO.

    Notes
    -----
    Nominal EO: the grid cell centre at `FRAME_HEIGHT_M` above the mean
    terrain plus N(0, 5 m) in height; omega and phi N(0, 0.01 rad), kappa
    N(0, 0.02 rad) (an aircraft's attitude, x towards east).
    """
    from estimation.triangulation import BlockImage
    from factors.frame import FrameCamera, FrameIO
    from factors.sensors import make_sensor

    t0 = time.perf_counter()
    if n_images < 3:
        raise ValueError(f"`n_images` must be >= 3 (three rays per point), got {n_images}")
    rng = np.random.default_rng(seed)
    frame = block_frame()
    io = FrameIO(f_mm=FRAME_IO["f_mm"], x0_mm=0.0, y0_mm=0.0, pixel_size_mm=FRAME_IO["pixel_size_mm"],
                 n_cols=FRAME_IO["n_cols"], n_rows=FRAME_IO["n_rows"])
    gsd = FRAME_HEIGHT_M * io.pixel_size_mm / io.f_mm
    step = (1.0 - OVERLAP) * gsd * np.array([io.n_cols, io.n_rows])
    _, _, off = grid_offsets(n_images, *step)
    M = n_images
    pos = np.column_stack([off, FRAME_HEIGHT_M + 5.0 * rng.standard_normal(M)])
    opk = rng.standard_normal((M, 3)) * np.array([0.01, 0.01, 0.02])
    sig = np.r_[np.full(3, position_sigma_m), np.full(3, rotation_sigma_rad)]
    images, nominal = [], []
    for m in range(M):
        cam = FrameCamera(io, pos[m], opk[m])
        images.append(BlockImage(f"f{m:03d}", "frame", cam, prior_sigmas=sig))
        nominal.append(make_sensor("frame", cam, frame))
    truth = _perturbed(nominal, [sig] * M, rng)
    tp = np.array([s.params for s in truth])
    return _build("frame", images, nominal, truth, frame, rng, n_points=n_points, n_gcp=n_gcp, n_check=n_check,
                  sigma_px=sigma_px, gcp_sigma_m=gcp_sigma_m, blunder_rate=blunder_rate, relief_m=relief_m,
                  classes=None, seed=seed, t0=t0, calibration=cal3_s2_parameters(io),
                  world_T_camera_true=world_T_camera(tp[:, :3], tp[:, 3:]),
                  world_T_camera_nominal=world_T_camera(pos, opk))


def simulate_pushbroom_block(n_images: int = 50, n_points: int = 50_000, n_gcp: int = 200, seed: int = 0,
                             sigma_px: float = 0.5, blunder_rate: float = 0.0, *, n_check: int = 0,
                             gcp_sigma_m: float = GCP_SIGMA_M, relief_m: float = 300.0,
                             position_sigma_m: float = PUSHBROOM_SIGMAS["position_m"],
                             angle_sigma_rad: float = PUSHBROOM_SIGMAS["angle_rad"]) -> RigorousBlock:
    """A block of IKONOS-like pushbrooms with quadratic EO (18 parameters per image) and known truth.

    Parameters
    ----------
    n_images : int
        Images (>= 3), on `grid_offsets` with steps of 1 - `OVERLAP` of the
        10 km footprint; grid cell (ix, iy) looks `PUSHBROOM_PITCHES_DEG`
        [(ix + iy) mod 3] along track.
    n_points, n_gcp, seed, sigma_px, blunder_rate, n_check, gcp_sigma_m, relief_m
        As `simulate_frame_block` (every point seen by one image of each pitch).
    position_sigma_m, angle_sigma_rad : float
        `PushbroomSensor.prior_sigmas` keywords: each EO term alone moves
        its element by this much at the image ends (metres, radians); the
        priors and the sigmas of the true EO's errors.

    Returns
    -------
    RigorousBlock
        ``param_names`` the 18 EO coefficients (`PolynomialEO.parameter_names`).
    """
    from estimation.triangulation import BlockImage
    from factors.sensors import make_sensor
    from studies.scenes import ikonos_like_pushbroom

    t0 = time.perf_counter()
    if n_images < 3:
        raise ValueError(f"`n_images` must be >= 3 (one image per view direction), got {n_images}")
    rng = np.random.default_rng(seed)
    frame = block_frame()
    base = [ikonos_like_pushbroom(p) for p in PUSHBROOM_PITCHES_DEG]
    width_m = 1.0 * base[1].io.n_cols  # 1 m GSD
    step = (1.0 - OVERLAP) * width_m
    ix, iy, off = grid_offsets(n_images, step, step)
    cls = (ix + iy) % 3
    images, nominal, sigs = [], [], []
    for m in range(n_images):
        b = base[int(cls[m])]
        coeffs = np.array(b.eo.coeffs, float)
        coeffs[0, 0] += off[m, 0]
        coeffs[1, 0] += off[m, 1]
        cam = b.with_eo_vector(coeffs.ravel())
        sn = make_sensor("pushbroom", cam, frame)
        sg = sn.prior_sigmas(position_m=position_sigma_m, angle_rad=angle_sigma_rad)
        images.append(BlockImage(f"p{m:03d}", "pushbroom", cam, prior_sigmas=sg))
        nominal.append(sn)
        sigs.append(sg)
    truth = _perturbed(nominal, sigs, rng)
    return _build("pushbroom", images, nominal, truth, frame, rng, n_points=n_points, n_gcp=n_gcp, n_check=n_check,
                  sigma_px=sigma_px, gcp_sigma_m=gcp_sigma_m, blunder_rate=blunder_rate, relief_m=relief_m,
                  classes=cls, seed=seed, t0=t0)


def simulate_ephemeris_block(n_images: int = 10, n_points: int = 20_000, n_gcp: int = 100, seed: int = 0,
                             sigma_px: float = 0.5, blunder_rate: float = 0.0, *, n_check: int = 0,
                             gcp_sigma_m: float = GCP_SIGMA_M, relief_m: float = 250.0,
                             free=EPHEMERIS_FREE) -> RigorousBlock:
    """A block of WorldView-1-like ephemeris images (a free subset of the 23 corrections) with known truth.

    Parameters
    ----------
    n_images : int
        Images (>= 3), on `grid_offsets` with steps of 1 - `OVERLAP` of the
        footprint's smaller side; grid cell (ix, iy) is the real support
        data turned by `EPHEMERIS_TURNS_DEG` [(ix + iy) mod 3] about the
        vertical, then moved onto the cell (`translated_support`).
    n_points, n_gcp, seed, sigma_px, blunder_rate, n_check, gcp_sigma_m, relief_m
        As `simulate_frame_block` (every point seen from each of the three
        azimuths).
    free : sequence of str
        The adjusted corrections (`factors.ephemeris.CORRECTION_NAMES`);
        their errors are drawn from, and their priors are, the sensor's
        default sigmas (`EphemerisSensor.prior_sigmas`).

    Returns
    -------
    RigorousBlock
        ``param_names`` = ``free``.
    """
    from estimation.triangulation import BlockImage
    from factors.dg_isd import read_dg_isd
    from factors.sensors import make_sensor
    from studies.mixed_block import ISD_PATH, turned_support

    t0 = time.perf_counter()
    if n_images < 3:
        raise ValueError(f"`n_images` must be >= 3 (one image per view azimuth), got {n_images}")
    free = tuple(free)
    rng = np.random.default_rng(seed)
    frame = block_frame()
    wv1 = read_dg_isd(ISD_PATH)
    base = [wv1 if t == 0 else turned_support(wv1, frame, t) for t in EPHEMERIS_TURNS_DEG]
    q = _footprint(make_sensor("ephemeris", wv1, frame, free=free), frame.h_m, (0.0, 0.0))[0]
    side_m = min(np.ptp(q[:, 0]), np.ptp(q[:, 1]))
    step = (1.0 - OVERLAP) * side_m
    ix, iy, off = grid_offsets(n_images, step, step)
    cls = (ix + iy) % 3
    images, nominal, sigs = [], [], []
    for m in range(n_images):
        model = translated_support(base[int(cls[m])], frame, np.r_[off[m], 0.0])
        sn = make_sensor("ephemeris", model, frame, free=free)
        sg = np.asarray(sn.prior_sigmas(), float)
        images.append(BlockImage(f"e{m:03d}", "ephemeris", model, free=free, prior_sigmas=sg))
        nominal.append(sn)
        sigs.append(sg)
    truth = _perturbed(nominal, sigs, rng)
    return _build("ephemeris", images, nominal, truth, frame, rng, n_points=n_points, n_gcp=n_gcp,
                  n_check=n_check, sigma_px=sigma_px, gcp_sigma_m=gcp_sigma_m, blunder_rate=blunder_rate,
                  relief_m=relief_m, classes=cls, seed=seed, t0=t0)
