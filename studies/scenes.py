"""Simulated scenes for tests, studies and benchmarks.

Every generator takes an explicit ``rng`` (numpy.random.Generator) and keeps
the truth next to the simulated measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RPCScene", "rpc_scene", "Terrain", "terrain", "ground_points", "aerial_frame_camera",
           "ikonos_like_pushbroom", "hrsc_like_three_line", "biased_rpc", "rpc_block"]


@dataclass(frozen=True)
class RPCScene:
    """Ground truth and exact image coordinates of points seen by several RPC images.

    Attributes
    ----------
    lon_deg, lat_deg, h_m : (N,) ndarray
        Truth: degrees (WGS84), metres above the WGS84 ellipsoid.
    col, row : (N, M) ndarray
        Exact projections into each image, pixels ((0, 0) = centre of the
        top-left pixel).
    """

    lon_deg: np.ndarray
    lat_deg: np.ndarray
    h_m: np.ndarray
    col: np.ndarray
    row: np.ndarray

    def noisy(self, sigma_px: float, rng: np.random.Generator):
        """(col, row) with independent Gaussian noise of ``sigma_px`` pixels added."""
        return (
            self.col + sigma_px * rng.standard_normal(self.col.shape),
            self.row + sigma_px * rng.standard_normal(self.row.shape),
        )


def rpc_scene(models, n: int, rng: np.random.Generator, *, image_box=None, height_frac: float = 0.8) -> RPCScene:
    """Ground points over the common footprint of ``models``.

    Points are drawn uniformly in the first image (inside ``image_box`` =
    (col_min, col_max, row_min, row_max) pixels, default the central 80 % of its
    normalised box) at heights uniform over ``height_frac`` of its height
    range, localised, projected into every image, and kept only when they fall
    inside every image's box (the full-scene box, or ``image_box`` for the
    first image). Draws until ``n`` points are kept.

    Parameters
    ----------
    models : sequence of RPCModel
    n : int
    rng : numpy.random.Generator
    image_box : tuple of 4 floats, optional
        Pixel box in which all images must see the points (e.g. a crop
        ``(0, 1023, 0, 1023)``); default: each image's central 80 %.
    height_frac : float
        Fraction of the first model's height scale used on each side of its
        height offset.
    """
    m0 = models[0]
    out = {k: [] for k in ("lon", "lat", "h", "col", "row")}
    have = 0
    for _ in range(1000):
        k = max(2 * (n - have), 64)
        if image_box is None:
            c = m0.samp_off + 0.8 * m0.samp_scale * rng.uniform(-1, 1, k)
            r = m0.line_off + 0.8 * m0.line_scale * rng.uniform(-1, 1, k)
        else:
            c = rng.uniform(image_box[0], image_box[1], k)
            r = rng.uniform(image_box[2], image_box[3], k)
        h = m0.height_off + height_frac * m0.height_scale * rng.uniform(-1, 1, k)
        lon, lat = m0.localize(c, r, h)
        C = np.empty((k, len(models)))
        R = np.empty((k, len(models)))
        keep = np.ones(k, bool)
        for j, m in enumerate(models):
            C[:, j], R[:, j] = m.project(lon, lat, h)
            if image_box is None:
                keep &= (np.abs(C[:, j] - m.samp_off) <= 0.8 * abs(m.samp_scale)) & (
                    np.abs(R[:, j] - m.line_off) <= 0.8 * abs(m.line_scale))
            else:
                keep &= (C[:, j] >= image_box[0]) & (C[:, j] <= image_box[1]) & (
                    R[:, j] >= image_box[2]) & (R[:, j] <= image_box[3])
        for key, v in zip(out, (lon, lat, h, C, R)):
            out[key].append(v[keep])
        have += int(keep.sum())
        if have >= n:
            break
    else:
        raise RuntimeError("the images have (almost) no common footprint")
    cat = {key: np.concatenate(v)[:n] for key, v in out.items()}
    return RPCScene(cat["lon"], cat["lat"], cat["h"], cat["col"], cat["row"])


# ------------------------------------------------------------------ terrain
@dataclass(frozen=True)
class Terrain:
    """A smooth synthetic DEM in a local ENU frame: U = z(E, N), metres.

    z = base_m + relief_m * (sum of a few seeded Gaussian hills and dips,
    scaled so that its range over the extent is relief_m). ``relief_m = 0``
    is a flat plane.

    Attributes
    ----------
    base_m, relief_m : float
    extent_m : float
        Half-width of the square the hills are placed in (metres about the
        origin).
    centres_m, widths_m, amplitudes : (k, 2), (k,), (k,) arrays
    """

    base_m: float
    relief_m: float
    extent_m: float
    centres_m: np.ndarray
    widths_m: np.ndarray
    amplitudes: np.ndarray

    def height(self, e_m, n_m) -> np.ndarray:
        """Terrain height U (m) at (E, N) (m), broadcast."""
        e = np.asarray(e_m, float)[..., None]
        n = np.asarray(n_m, float)[..., None]
        g = np.exp(-((e - self.centres_m[:, 0]) ** 2 + (n - self.centres_m[:, 1]) ** 2) / (2 * self.widths_m**2))
        return self.base_m + self.relief_m * (g @ self.amplitudes)


def terrain(rng: np.random.Generator, extent_m: float, relief_m: float, base_m: float = 0.0, n_hills: int = 6) -> Terrain:
    """A seeded smooth DEM over [-extent_m, extent_m]^2 whose height range is about ``relief_m``."""
    centres = rng.uniform(-extent_m, extent_m, (n_hills, 2))
    widths = rng.uniform(0.2, 0.5, n_hills) * extent_m
    amps = rng.uniform(-1.0, 1.0, n_hills)
    t = Terrain(float(base_m), 1.0, float(extent_m), centres, widths, amps)
    u = np.linspace(-extent_m, extent_m, 41)
    z = t.height(*np.meshgrid(u, u)) - base_m
    span = float(z.max() - z.min()) or 1.0
    return Terrain(float(base_m), float(relief_m) / span, float(extent_m), centres, widths, amps)


def ground_points(rng: np.random.Generator, n: int, extent_m: float, *, dem: Terrain | None = None,
                  layers_m=None, plane_m: float | None = None) -> np.ndarray:
    """Ground points (n, 3) in local ENU metres, uniform in E, N over [-extent_m, extent_m].

    Heights: on the ``dem``; or spread over the elevation ``layers_m`` in
    turn (control on several layers, as for terrain-independent RPC fitting);
    or all on the horizontal plane ``plane_m`` (the classic degenerate
    configuration). Exactly one of the three must be given.
    """
    if sum(x is not None for x in (dem, layers_m, plane_m)) != 1:
        raise ValueError("give exactly one of `dem`, `layers_m`, `plane_m`")
    en = rng.uniform(-extent_m, extent_m, (n, 2))
    if dem is not None:
        u = dem.height(en[:, 0], en[:, 1])
    elif layers_m is not None:
        layers = np.asarray(layers_m, float)
        u = layers[np.arange(n) % layers.size]
    else:
        u = np.full(n, float(plane_m))
    return np.column_stack([en, u])


# ------------------------------------------------------------------ cameras
def aerial_frame_camera(position_m=(0.0, 0.0, 3066.0), opk_rad=(0.01, -0.015, 0.3), **distortion):
    """The seed's aerial frame camera (Di, Ma and Li 2003): f = 153.28 mm, 9280 x 9280
    pixels of 0.025 mm (232 mm format), 0.5 m ground resolution at 3066 m above the
    ground. ``distortion`` may set k1, k2, k3, p1, p2 (see `factors.frame.FrameIO`)."""
    from factors.frame import FrameCamera, FrameIO

    io = FrameIO(f_mm=153.28, x0_mm=0.0, y0_mm=0.0, pixel_size_mm=0.025, n_cols=9280, n_rows=9280, **distortion)
    return FrameCamera(io, np.asarray(position_m, float), np.asarray(opk_rad, float))


def ikonos_like_pushbroom(pitch_deg: float = 0.0, *, altitude_m: float = 680e3, speed_m_s: float = 7000.0,
                          n_rows: int = 10_000, n_cols: int = 10_000):
    """An IKONOS-like satellite pushbroom: about 680 km up, 1 m GSD, flying north.

    f = 10 m and 0.0147 mm pixels give 0.9996 m at nadir; ``pitch_deg`` (about
    +-25 for along-track stereo) tilts the view forward (+) or backward (-) by
    omega, aimed so that the image centre line sees the scene origin. Kappa is
    90 deg so that image x points along the flight. Quadratic EO with a small
    downward acceleration (the orbit's curvature, -v^2/(R + h)).
    """
    from factors.pushbroom import LinearArrayIO, PolynomialEO, PushbroomCamera

    om = np.radians(pitch_deg)
    io = LinearArrayIO(f_mm=10_000.0, y0_mm=0.0, pixel_size_mm=0.0147, n_cols=n_cols)
    eo = PolynomialEO.from_state(
        position_m=[0.0, -altitude_m * np.tan(om), altitude_m],
        opk_rad=[om, 0.0, np.pi / 2],
        velocity_m_s=[0.0, speed_m_s, 0.0],
        acceleration_m_s2=[0.0, 0.0, -speed_m_s**2 / (6371e3 + altitude_m)],
    )
    return PushbroomCamera(io, eo, line_period_s=1.0 / speed_m_s, n_rows=n_rows)


def hrsc_like_three_line(altitude_m: float = 3000.0, speed_m_s: float = 70.0, n_rows: int = 30_000):
    """An HRSC-like airborne three-line sensor: three linear arrays (backward, nadir,
    forward at -+18.9 deg) behind one lens sharing one cubic EO.

    f = 175 mm, 5184 detectors of 0.007 mm (0.12 m GSD at 3000 m). Returns the
    three `PushbroomCamera` objects, which differ only in ``x_offset_mm``
    (= f tan(18.9 deg) = 59.9 mm). The cubic EO carries a gentle wobble. The
    default 30,000 lines (3.6 km of flight) let all three arrays see the
    scene origin (the forward and backward views reach 1 km ahead / behind).
    """
    from factors.pushbroom import LinearArrayIO, PolynomialEO, PushbroomCamera

    f = 175.0
    pix = 0.007
    coeffs = np.array([
        [0.0, 0.5, -0.01, 1e-4],
        [0.0, speed_m_s, 0.02, -2e-4],
        [altitude_m, 0.2, -0.005, 5e-5],
        [0.0, 1e-3, -5e-5, 1e-6],
        [0.0, -8e-4, 3e-5, -1e-6],
        [np.pi / 2, 5e-4, -2e-5, 5e-7],
    ])
    gsd = altitude_m * pix / f
    cams = []
    for ang in (-18.9, 0.0, 18.9):
        io = LinearArrayIO(f_mm=f, y0_mm=0.0, pixel_size_mm=pix, n_cols=5184, x_offset_mm=f * np.tan(np.radians(ang)))
        cams.append(PushbroomCamera(io, PolynomialEO(coeffs), line_period_s=gsd / speed_m_s, n_rows=n_rows))
    return tuple(cams)


# ------------------------------------------------------------ RPC blocks
def biased_rpc(model, shift_px):
    """The RPC a vendor would deliver if its pointing were off by ``shift_px`` = (dcol, drow):
    it predicts (col - dcol, row - drow) where the truth is (col, row), so the
    compensation that repairs it is a shift of (+dcol, +drow)."""
    import dataclasses

    return dataclasses.replace(model, samp_off=model.samp_off - float(shift_px[0]),
                               line_off=model.line_off - float(shift_px[1]), inverse=None)


def survey_gcps(lon_deg, lat_deg, h_m, is_gcp, sigma_m: float, rng: np.random.Generator):
    """Surveyed GCP coordinates: the true ones perturbed by ``sigma_m`` metres per east, north, up axis.

    Parameters
    ----------
    lon_deg, lat_deg, h_m : (N,) array_like
        True coordinates, degrees and metres above the ellipsoid.
    is_gcp : (N,) bool array_like
        The points to perturb.
    sigma_m : float
        Survey sigma per axis, metres (0: exact, nothing drawn).
    rng : numpy.random.Generator

    Returns
    -------
    lon_deg, lat_deg, h_m : (N,) ndarray
        Copies, perturbed at the GCPs.
    cov_enu_m2 : (N, 3, 3) ndarray
        ``sigma_m**2 I`` at the GCPs, zero elsewhere.
    """
    from factors import metres_per_degree

    lon, lat, h = (np.array(a, dtype=float) for a in (lon_deg, lat_deg, h_m))
    g = np.asarray(is_gcp, bool)
    cov = np.zeros((lon.size, 3, 3))
    if sigma_m > 0 and g.any():
        m_lon, m_lat = metres_per_degree(lat[g], h[g])
        d = sigma_m * rng.standard_normal((int(g.sum()), 3))
        lon[g] += d[:, 0] / m_lon
        lat[g] += d[:, 1] / m_lat
        h[g] += d[:, 2]
        cov[g] = np.eye(3) * sigma_m**2
    return lon, lat, h, cov


def rpc_block(models, rng, *, n_gcp: int, n_check: int, n_tie: int, sigma_px: float, gcp_sigma_m: float = 0.0):
    """A simulated block over the common footprint of ``models`` (the truth).

    Returns (BlockPoints, BlockObservations) with GCPs, check points and tie
    points seen in every image, image noise ``sigma_px`` and GCP coordinates
    perturbed by ``gcp_sigma_m`` per axis (their stated covariance).
    """
    from estimation.refinement import BlockObservations, BlockPoints

    n = n_gcp + n_check + n_tie
    sc = rpc_scene(models, n, rng)
    role = np.array(["gcp"] * n_gcp + ["check"] * n_check + ["tie"] * n_tie, dtype=object)
    lon, lat, h, cov = survey_gcps(sc.lon_deg, sc.lat_deg, sc.h_m, role == "gcp", gcp_sigma_m, rng)
    M = len(models)
    col, row = sc.noisy(sigma_px, rng)
    pts = BlockPoints(tuple(f"{r[0]}{i}" for i, r in enumerate(role)), lon, lat, h, role, cov)
    obs = BlockObservations(np.repeat(np.arange(n), M), np.tile(np.arange(M), n), col.ravel(), row.ravel(),
                            np.full(n * M, sigma_px))
    return pts, obs
