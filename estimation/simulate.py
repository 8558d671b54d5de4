"""Simulated RPC scenes and blocks the package itself needs (its demo and its distributed runs).

`studies.scenes` re-exports these with the other scene builders of the studies; they live here so
that nothing in the package imports `studies` (imports run studies -> estimation -> factors).
Every generator takes an explicit ``rng`` (numpy.random.Generator) and keeps the truth next to the
simulated measurements. Conventions: lon/lat degrees (WGS84), heights metres above the WGS84
ellipsoid, pixels (col, row) with (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RPCScene", "rpc_scene", "biased_rpc", "survey_gcps", "rpc_block"]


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
    from .refinement import BlockObservations, BlockPoints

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
