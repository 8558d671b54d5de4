"""Positioning on a DEM (estimation.dem) against independent truth.

(a) GDAL's RPC transformer with RPC_DEM (bilinear) through rasterio, on
    smooth synthetic DEM GeoTIFFs in EPSG:4326 and in UTM 31N, for a real
    Pleiades RPC; (b) a brute-force ray march written here (its own bilinear
    interpolation, fine steps along h); (c) Monte Carlo calibration of the
    covariance (pixel noise plus DEM node noise, re-interpolated) on flat
    terrain and on a 30 degree slope, for the RPC and for a frame camera;
    (d) statuses of rays that miss the DEM, leave the raster, graze it, cross
    a ridge, land on nodata; (e) the ``locate`` command end to end.
"""

from __future__ import annotations

import argparse
import csv
import json
import warnings
import zlib

import numpy as np
import pytest

from factors import LocalFrame, enu_rotation, geodetic2ecef, metres_per_degree
from factors.sensors import make_sensor

from .conftest import gdal_transformer, rpc_path

rasterio = pytest.importorskip("rasterio")
from rasterio.transform import Affine  # noqa: E402 - after the importorskip

from estimation.dem import DEM, LOCATE_STATUS, locate_on_dem, read_dem  # noqa: E402

RPC_NAME = "s2p_phr1a_calanques1_RPC.XML"
ATOL_GDAL_DEG = 1e-7  # lon/lat agreement with GDAL's RPC_DEM transformer, degrees (about 1 cm)
ATOL_MARCH_M = 1e-3  # agreement with the brute-force ray march, metres
MARCH_COARSE_M = 0.1  # ray-march step, metres of height
MARCH_FINE_M = 1e-4  # ray-march step inside the bracketing coarse step
NEES_ALPHA = 1e-3  # two-sided level of the NEES band
UTM31N = "EPSG:32631"

# the frame-camera scene: the aerial camera 3066 m above this origin (0.5 m pixels)
FRAME_ORIGIN = (5.45, 43.25, 200.0)


# ----------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def rpc():
    from factors import read_rpc

    return read_rpc(rpc_path(RPC_NAME))


@pytest.fixture(scope="module")
def rpc_sensor(rpc):
    return make_sensor("rpc", rpc, LocalFrame(rpc.long_off, rpc.lat_off, rpc.height_off))


@pytest.fixture(scope="module")
def frame_sensor():
    from studies.scenes import aerial_frame_camera

    return make_sensor("frame", aerial_frame_camera(), LocalFrame(*FRAME_ORIGIN))


def write_tif(path, heights, transform, crs, nodata=None):
    """Write a float64 GeoTIFF DEM with rasterio; returns the path as a string."""
    H = np.asarray(heights, dtype=float)
    with rasterio.open(path, "w", driver="GTiff", width=H.shape[1], height=H.shape[0], count=1, dtype="float64",
                       crs=crs, transform=transform, nodata=nodata) as dst:
        dst.write(H, 1)
    return str(path)


def geo_grid(lon_c, lat_c, half_m, cell_m):
    """An EPSG:4326 grid about (lon_c, lat_c): node (lon, lat) arrays, local (E, N) metres (linear in lon/lat)
    and the geotransform."""
    m_lon, m_lat = metres_per_degree(lat_c)
    rx, ry = cell_m / m_lon, cell_m / m_lat
    n = int(round(2 * half_m / cell_m)) + 1
    west, north = lon_c - (n / 2) * rx, lat_c + (n / 2) * ry
    lon = west + (np.arange(n) + 0.5) * rx
    lat = north - (np.arange(n) + 0.5) * ry
    LO, LA = np.meshgrid(lon, lat)
    return LO, LA, (LO - lon_c) * m_lon, (LA - lat_c) * m_lat, Affine(rx, 0.0, west, 0.0, -ry, north)


def bilinear(H, transform, lon, lat):
    """This test's own bilinear interpolation in an EPSG:4326 raster (node centres at pixel + 0.5); NaN
    outside the node centres or on NaN nodes."""
    a, _, c, _, e, f = tuple(transform)[:6]
    u = (np.asarray(lon) - c) / a - 0.5
    v = (np.asarray(lat) - f) / e - 0.5
    R, C = H.shape
    inside = (u >= 0) & (u <= C - 1) & (v >= 0) & (v <= R - 1)
    j = np.clip(np.floor(np.where(inside, u, 0)).astype(int), 0, C - 2)
    i = np.clip(np.floor(np.where(inside, v, 0)).astype(int), 0, R - 2)
    fu, fv = u - j, v - i
    h = ((1 - fv) * ((1 - fu) * H[i, j] + fu * H[i, j + 1]) + fv * ((1 - fu) * H[i + 1, j] + fu * H[i + 1, j + 1]))
    return np.where(inside, h, np.nan)


def geo_of(sensor, rpc=None):
    """(col, row, h) -> (lon, lat, h of the point): the RPC's own localisation, else the sensor's."""
    if rpc is not None:
        return lambda c, r, h: (*rpc.localize(c, r, h), np.asarray(h, float))

    def f(c, r, h):
        p, st = sensor.localize(c, r, h)
        assert (st == 0).all()
        return sensor.frame.enu2geodetic(p)

    return f


def march(geo, H, transform, col, row, top, bottom, min_above=-np.inf):
    """Brute-force first crossing of f(h) = h - DEM along each ray, from ``top`` down: steps of MARCH_COARSE_M,
    then MARCH_FINE_M in the bracketing step, then linear interpolation. Returns (lon, lat, h, sign changes of the
    coarse march, min f over the coarse march at heights above ``min_above``); NaN where no crossing."""
    hs = np.arange(top, bottom, -MARCH_COARSE_M)
    n, K = col.size, hs.size
    lo, la, hh = geo(np.repeat(col, K), np.repeat(row, K), np.tile(hs, n))
    f = (hh - bilinear(H, transform, lo, la)).reshape(n, K)
    fin = np.isfinite(f)
    below = fin & (f <= 0)
    changes = (fin[:, 1:] & fin[:, :-1] & ((f[:, 1:] > 0) != (f[:, :-1] > 0))).sum(axis=1)
    k = np.argmax(below, axis=1)
    has = below.any(axis=1) & (k > 0)
    out = np.full((3, n), np.nan)
    idx = np.flatnonzero(has)
    if idx.size:
        fine = np.linspace(hs[k[idx] - 1], hs[k[idx]], int(round(MARCH_COARSE_M / MARCH_FINE_M)) + 1, axis=1)
        m = fine.shape[1]
        lo, la, hh = geo(np.repeat(col[idx], m), np.repeat(row[idx], m), fine.ravel())
        ff = (hh - bilinear(H, transform, lo, la)).reshape(idx.size, m)
        j = np.argmax(ff <= 0, axis=1)
        r = np.arange(idx.size)
        f0, f1 = ff[r, j - 1], ff[r, j]
        h0, h1 = fine[r, j - 1], fine[r, j]
        hr = h0 + (h1 - h0) * f0 / (f0 - f1)
        out[0, idx], out[1, idx], out[2, idx] = geo(col[idx], row[idx], hr)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # all-NaN rows
        f_min = np.nanmin(np.where(fin & (hs > min_above)[None, :], f, np.nan), axis=1)
    return out[0], out[1], out[2], changes, f_min


def enu_error(lon, lat, h, lon_t, lat_t, h_t):
    """(N, 3) east/north/up of the estimate minus the truth, metres, in the truth's ENU axes."""
    d = geodetic2ecef(lon, lat, h) - geodetic2ecef(lon_t, lat_t, h_t)
    return np.einsum("nij,nj->ni", enu_rotation(lon_t, lat_t), d)


def nees_band(n, dof=3):
    from scipy.stats import chi2

    return chi2.ppf(NEES_ALPHA / 2, dof * n) / n, chi2.ppf(1 - NEES_ALPHA / 2, dof * n) / n


def project_truth(sensor, lon, lat, h):
    pr = sensor.project(sensor.frame.geodetic2enu(lon, lat, h))
    assert (pr.status == 0).all()
    return pr.col, pr.row


# ----------------------------------------------------------------------- DEM reading and sampling
def test_interpolation_gradient_nodata_and_outside(tmp_path):
    LO, LA, E, N, tr = geo_grid(5.5, 43.3, 500.0, 25.0)
    H = 300.0 + 0.2 * E - 0.1 * N + 20 * np.sin(E / 90.0) * np.cos(N / 70.0)
    H[10:14, 20:25] = -9999.0
    dem = read_dem(write_tif(tmp_path / "d.tif", H, tr, "EPSG:4326", nodata=-9999.0), sigma_m=1.5)
    assert dem.sigma_m == 1.5 and dem.source_datum == "ellipsoid"
    assert np.isnan(dem.heights_m[10:14, 20:25]).all()
    # at the nodes: the node heights exactly
    s = dem.interpolate(LO[3, 4:9], LA[3, 4:9])
    np.testing.assert_allclose(s.h_m, H[3, 4:9], rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.weights_sq, 1.0, atol=1e-9)
    # between: this test's bilinear; the gradient against central differences (inside a cell)
    rng = np.random.default_rng(1)
    lon = rng.uniform(LO[0, 1], LO[0, 35], 300)
    lat = rng.uniform(LA[35, 0], LA[1, 0], 300)
    s = dem.interpolate(lon, lat, gradient=True)
    ref = bilinear(np.where(H == -9999.0, np.nan, H), tr, lon, lat)
    ok = np.isfinite(ref)
    assert (s.status[ok] == 0).all() and (s.status[~ok] == 2).all() and np.isnan(s.h_m[~ok]).all()
    np.testing.assert_allclose(s.h_m[ok], ref[ok], rtol=0, atol=1e-9)
    d = 1e-8
    g_lon = (dem.interpolate(lon + d, lat).h_m - dem.interpolate(lon - d, lat).h_m) / (2 * d)
    g_lat = (dem.interpolate(lon, lat + d).h_m - dem.interpolate(lon, lat - d).h_m) / (2 * d)
    good = ok & np.isfinite(g_lon) & np.isfinite(g_lat)
    np.testing.assert_allclose(s.grad_lonlat[good, 0], g_lon[good], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(s.grad_lonlat[good, 1], g_lat[good], rtol=1e-5, atol=1e-3)
    m_lon, _ = metres_per_degree(lat[good], s.h_m[good])
    np.testing.assert_allclose(s.grad_en[good, 0], g_lon[good] / m_lon, rtol=1e-5, atol=1e-8)
    # outside the outermost node centres
    out = dem.interpolate([LO[0, 0] - 1e-5, LO[0, -1] + 1e-5, 5.5], [LA[5, 0], LA[5, 0], LA[0, 0] + 1e-5])
    assert out.status.tolist() == [1, 1, 1] and np.isnan(out.h_m).all()


def test_projected_dem_gradient_in_metres(tmp_path, rpc):
    from pyproj import Transformer

    x0, y0 = Transformer.from_crs("EPSG:4326", UTM31N, always_xy=True).transform(rpc.long_off, rpc.lat_off)
    n, cell = 101, 20.0
    X = x0 - 1000 + cell * np.arange(n)
    Y = y0 + 1000 - cell * np.arange(n)
    XX, YY = np.meshgrid(X, Y)
    H = 400.0 + np.tan(np.radians(30.0)) * (XX - x0)  # a 30 degree slope facing west, in UTM metres
    tr = Affine(cell, 0.0, X[0] - cell / 2, 0.0, -cell, Y[0] + cell / 2)
    dem = read_dem(write_tif(tmp_path / "utm.tif", H, tr, UTM31N))
    assert dem.cell_size_m == pytest.approx(cell)
    s = dem.interpolate(rpc.long_off + np.array([-0.005, 0.0, 0.004]), rpc.lat_off + np.array([0.003, 0.0, -0.004]),
                        gradient=True)
    assert (s.status == 0).all()
    # UTM's grid is rotated from true east by the meridian convergence and scaled by k (~0.9996 here)
    np.testing.assert_allclose(s.slope_deg, 30.0, atol=0.1)


def test_read_dem_vertical_datum(tmp_path, rpc, rpc_sensor):
    from factors.geoid import geoid_undulation_m

    LO, LA, E, _, tr = geo_grid(5.5, 43.3, 200.0, 50.0)
    H = 100.0 + 0 * E
    p = write_tif(tmp_path / "egm.tif", H, tr, "EPSG:4326+5773")
    dem = read_dem(p)  # the file declares EGM96 heights: converted node by node, h = H + N
    assert dem.source_datum == "egm96"
    np.testing.assert_allclose(dem.heights_m, H + geoid_undulation_m(LO, LA), rtol=0, atol=1e-9)
    # located on it: ellipsoidal heights H + N (about 149 m here)
    n_geoid = float(geoid_undulation_m(5.5, 43.3))
    c, r_ = rpc.project(5.5, 43.3, 100.0 + n_geoid)
    loc = locate_on_dem(rpc_sensor, c, r_, dem, dem_sigma_m=0.5)
    assert loc.status[0] == 0 and loc.h_m[0] == pytest.approx(100.0 + n_geoid, abs=0.01)
    with pytest.raises(ValueError, match="datum"):
        read_dem(p, datum="ellipsoid")
    q = write_tif(tmp_path / "plain.tif", H, tr, "EPSG:4326")
    np.testing.assert_allclose(read_dem(q).heights_m, H)
    np.testing.assert_allclose(read_dem(q, datum="egm96").heights_m, dem.heights_m, atol=1e-9)
    with pytest.raises(ValueError, match="`datum`"):
        read_dem(q, datum="msl")


# ----------------------------------------------------------------------- (a) GDAL's RPC transformer with a DEM
def _smooth_dem(tmp_path, rpc, crs):
    """A smooth DEM (two bumps on a gentle slope, 300 .. 750 m) over the scene's centre, in ``crs``."""
    if crs == "EPSG:4326":
        _, _, E, N, tr = geo_grid(rpc.long_off, rpc.lat_off, 4000.0, 20.0)
    else:
        from pyproj import Transformer

        fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
        x0, y0 = fwd.transform(rpc.long_off, rpc.lat_off)
        n, cell = 401, 20.0
        X = x0 - 4000 + cell * np.arange(n)
        Y = y0 + 4000 - cell * np.arange(n)
        XX, YY = np.meshgrid(X, Y)
        E, N = XX - x0, YY - y0
        tr = Affine(cell, 0.0, X[0] - cell / 2, 0.0, -cell, Y[0] + cell / 2)
    H = 500.0 + 0.02 * E + 150 * np.sin(E / 900.0) * np.cos(N / 1100.0) + 80 * np.exp(-(E**2 + N**2) / 2e6)
    return write_tif(tmp_path / f"smooth_{crs.replace(':', '')}.tif", H, tr, crs)


@pytest.mark.parametrize("crs", ["EPSG:4326", UTM31N])
def test_matches_gdal_rpc_dem(tmp_path, rpc, rpc_sensor, crs):
    path = _smooth_dem(tmp_path, rpc, crs)
    dem = read_dem(path)
    rng = np.random.default_rng(7)
    lon = rpc.long_off + rng.uniform(-0.04, 0.04, 300)
    lat = rpc.lat_off + rng.uniform(-0.03, 0.03, 300)
    col, row = rpc.project(lon, lat, np.full(lon.size, 500.0))
    r = locate_on_dem(rpc_sensor, col, row, dem, sigma_px=0.5, dem_sigma_m=0.0)
    assert (r.status == 0).all(), np.unique(r.status, return_counts=True)
    # the points are on the DEM and seen at the pixels
    np.testing.assert_allclose(r.h_m, dem.interpolate(r.lon_deg, r.lat_deg).h_m, rtol=0, atol=2e-4)
    c2, r2 = rpc.project(r.lon_deg, r.lat_deg, r.h_m)
    assert max(np.abs(c2 - col).max(), np.abs(r2 - row).max()) < 1e-6
    with gdal_transformer(rpc, RPC_DEM=path, RPC_DEM_INTERPOLATION="bilinear", RPC_PIXEL_ERROR_THRESHOLD=1e-7,
                          RPC_MAX_ITERATIONS=100) as tr:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # GDAL's pixel/line are pixel-corner based: col + 0.5, row + 0.5
            x, y = tr.xy(row + 0.5, col + 0.5, np.zeros(col.size), offset="ul")
    x, y = np.asarray(x), np.asarray(y)
    assert np.isfinite(x).all() and np.isfinite(y).all()
    d_lon, d_lat = np.abs(r.lon_deg - x).max(), np.abs(r.lat_deg - y).max()
    print(f"{crs}: max |lon - GDAL| {d_lon:.2e} deg, |lat - GDAL| {d_lat:.2e} deg over {x.size} pixels")
    assert max(d_lon, d_lat) < ATOL_GDAL_DEG, (d_lon, d_lat)


# ----------------------------------------------------------------------- (b) brute-force ray march
def _bumpy(cell_m=10.0):
    _, _, E, N, tr = geo_grid(FRAME_ORIGIN[0], FRAME_ORIGIN[1], 2500.0, cell_m)
    H = (FRAME_ORIGIN[2] + 0.03 * E + 60 * np.sin(E / 150.0) * np.cos(N / 230.0)
         + 25 * np.sin((E + 2 * N) / 60.0))
    return H, tr


def test_intersection_matches_ray_march_rpc(tmp_path, rpc, rpc_sensor):
    _, _, E, N, tr = geo_grid(rpc.long_off, rpc.lat_off, 1500.0, 15.0)
    H = 450.0 + 120 * np.sin(E / 200.0) * np.cos(N / 260.0) + 40 * np.sin((E - N) / 45.0)
    dem = read_dem(write_tif(tmp_path / "rough.tif", H, tr, "EPSG:4326"))
    rng = np.random.default_rng(3)
    col, row = rpc.project(rpc.long_off + rng.uniform(-0.015, 0.015, 25),
                           rpc.lat_off + rng.uniform(-0.01, 0.01, 25), np.full(25, 450.0))
    r = locate_on_dem(rpc_sensor, col, row, dem, dem_sigma_m=0.0)
    lo, la, hh, changes, _ = march(geo_of(rpc_sensor, rpc), H, tr, col, row, dem.h_max_m + 1, dem.h_min_m - 1)
    assert (r.status == np.where(changes > 1, 4, 0)).all()
    err = enu_error(r.lon_deg, r.lat_deg, r.h_m, lo, la, hh)
    print(f"max |located - ray march| E/N/U {np.abs(err).max(axis=0)} m")
    assert np.abs(err).max() < ATOL_MARCH_M, np.abs(err).max(axis=0)


def test_intersection_matches_ray_march_frame(frame_sensor):
    H, tr = _bumpy()
    dem = DEM(H, tr, "EPSG:4326")  # built in memory: any DEM object works
    rng = np.random.default_rng(4)
    col, row = rng.uniform(1500, 7780, (2, 20))  # the image's central part: rays over the DEM
    r = locate_on_dem(frame_sensor, col, row, dem, dem_sigma_m=0.0)
    lo, la, hh, changes, _ = march(geo_of(frame_sensor), H, tr, col, row, dem.h_max_m + 1, dem.h_min_m - 1)
    assert np.isfinite(hh).all()
    assert (r.status == np.where(changes > 1, 4, 0)).all(), (r.status, changes)
    assert (r.n_crossings == changes).all()
    err = enu_error(r.lon_deg, r.lat_deg, r.h_m, lo, la, hh)
    print(f"max |located - ray march| E/N/U {np.abs(err).max(axis=0)} m")
    assert np.abs(err).max() < ATOL_MARCH_M, np.abs(err).max(axis=0)


# ----------------------------------------------------------------------- (c) Monte Carlo calibration
def _tilted(lon_c, lat_c, half_m, cell_m, slope_deg, h0, azimuth_deg=30.0):
    """A plane linear in lon/lat (so bilinear interpolation is exact) rising towards ``azimuth_deg``."""
    _, _, E, N, tr = geo_grid(lon_c, lat_c, half_m, cell_m)
    az = np.radians(azimuth_deg)
    return h0 + np.tan(np.radians(slope_deg)) * (np.sin(az) * E + np.cos(az) * N), tr


def _mc_points(dem, lon_lim, lat_lim, n_points, rng):
    """Truth points in cells of the DEM that share no node (every third cell), at random fractions in the
    middle half of the cell; returns lon, lat and the (i, j) of each point's cell."""
    R, C = dem.shape
    lon, lat = dem.node_lonlat()
    ii, jj = np.meshgrid(np.arange(1, R - 2, 3), np.arange(1, C - 2, 3), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    inside = ((lon[ii, jj] > lon_lim[0]) & (lon[ii, jj] < lon_lim[1]) & (lat[ii, jj] > lat_lim[0])
              & (lat[ii, jj] < lat_lim[1]))
    sel = rng.choice(np.flatnonzero(inside), n_points, replace=False)
    ii, jj = ii[sel], jj[sel]
    fu, fv = rng.uniform(0.25, 0.75, (2, n_points))
    plon = (1 - fu) * lon[ii, jj] + fu * lon[ii, jj + 1]
    plat = (1 - fv) * lat[ii, jj] + fv * lat[ii + 1, jj]
    return plon, plat, ii, jj


def _nees(sensor, dem, lon_t, lat_t, cells, *, cov_px2, sigma_h, dem_error, trials, rng):
    """Mean NEES over trials x points: pixel noise ~ cov_px2, DEM nodes perturbed by sigma_h (independently,
    or one offset per point's cell for dem_error='surface') and re-interpolated."""
    h_t = dem.interpolate(lon_t, lat_t).h_m
    col, row = project_truth(sensor, lon_t, lat_t, h_t)
    L = np.linalg.cholesky(cov_px2)
    ii, jj = cells
    n = lon_t.size
    total, count, sig_u = 0.0, 0, []
    for _ in range(trials):
        e_px = rng.standard_normal((n, 2)) @ L.T
        dH = rng.normal(0.0, sigma_h, dem.shape)
        if dem_error == "surface":
            z = rng.normal(0.0, sigma_h, n)
            for di in (0, 1):
                for dj in (0, 1):
                    dH[ii + di, jj + dj] = z
        noisy = DEM(dem.heights_m + dH, dem.transform, dem.crs)
        r = locate_on_dem(sensor, col + e_px[:, 0], row + e_px[:, 1], noisy, cov_px2=cov_px2,
                          dem_sigma_m=sigma_h, dem_error=dem_error)
        assert (r.status == 0).all()
        e = enu_error(r.lon_deg, r.lat_deg, r.h_m, lon_t, lat_t, h_t)
        total += float(np.einsum("ni,ni->", e, np.linalg.solve(r.cov_enu_m2, e[..., None])[..., 0]))
        count += n
        sig_u.append(r.sigma_enu_m)
    return total / count, count, np.mean(sig_u, axis=(0, 1))


MC_CASES = {
    # name: (sensor, slope_deg, pixel covariance px^2, DEM sigma m, dem_error)
    "rpc-flat": ("rpc", 0.0, [[0.25, 0.0], [0.0, 0.25]], 2.0, "nodes"),
    "rpc-30deg": ("rpc", 30.0, [[0.25, 0.0], [0.0, 0.25]], 2.0, "nodes"),
    "rpc-30deg-surface": ("rpc", 30.0, [[0.3, 0.1], [0.1, 0.2]], 1.0, "surface"),
    "frame-flat": ("frame", 0.0, [[0.25, 0.0], [0.0, 0.25]], 1.0, "nodes"),
    "frame-30deg": ("frame", 30.0, [[0.3, -0.1], [-0.1, 0.2]], 1.0, "nodes"),
}


@pytest.mark.parametrize("case", list(MC_CASES))
def test_covariance_calibrated_monte_carlo(case, rpc, rpc_sensor, frame_sensor):
    kind, slope, cov_px2, sigma_h, dem_error = MC_CASES[case]
    rng = np.random.default_rng(zlib.crc32(case.encode()))  # a seed per case, the same in every process
    if kind == "rpc":
        sensor, (lon_c, lat_c, h0), half = rpc_sensor, (rpc.long_off, rpc.lat_off, 400.0), 1500.0
    else:
        sensor, (lon_c, lat_c, h0), half = frame_sensor, FRAME_ORIGIN, 1200.0
    H, tr = _tilted(lon_c, lat_c, half, 30.0, slope, h0)
    dem = DEM(H, tr, "EPSG:4326")
    m_lon, m_lat = metres_per_degree(lat_c)
    lim = 0.8 * half
    lon_t, lat_t, ii, jj = _mc_points(dem, (lon_c - lim / m_lon, lon_c + lim / m_lon),
                                      (lat_c - lim / m_lat, lat_c + lim / m_lat), 150, rng)
    mean, n, sig = _nees(sensor, dem, lon_t, lat_t, (ii, jj), cov_px2=np.array(cov_px2), sigma_h=sigma_h,
                         dem_error=dem_error, trials=20, rng=rng)
    lo, hi = nees_band(n)
    print(f"{case}: mean NEES {mean:.3f} over {n} (band {lo:.3f} .. {hi:.3f}); mean sigma E/N/U {sig} m")
    assert lo < mean < hi


def test_covariance_terms(rpc, rpc_sensor):
    """Rank 3 with a DEM sigma, rank 2 (the point on the DEM) without; params_cov of the RPC's shift
    compensation (J_params = I) adds like pixel covariance."""
    H, tr = _tilted(rpc.long_off, rpc.lat_off, 800.0, 30.0, 20.0, 400.0)
    dem = DEM(H, tr, "EPSG:4326")
    col, row = rpc.project(rpc.long_off + np.array([0.0, 0.003]), rpc.lat_off + np.array([0.0, -0.002]), 400.0)
    with_h = locate_on_dem(rpc_sensor, col, row, dem, sigma_px=0.5, dem_sigma_m=2.0)
    without = locate_on_dem(rpc_sensor, col, row, dem, sigma_px=0.5, dem_sigma_m=0.0)
    ev_h = np.linalg.eigvalsh(with_h.cov_enu_m2)
    ev_0 = np.linalg.eigvalsh(without.cov_enu_m2)
    assert (ev_h[:, 0] > 1e-3).all()
    assert (np.abs(ev_0[:, 0]) < 1e-12 * ev_0[:, 2]).all()
    assert (with_h.sigma_enu_m[:, 2] > 2.0).all()  # up: the DEM sigma and more on a slope
    S = np.array([[0.2, 0.05], [0.05, 0.1]])
    a = locate_on_dem(rpc_sensor, col, row, dem, cov_px2=np.eye(2) * 0.25 + S, dem_sigma_m=2.0)
    b = locate_on_dem(rpc_sensor, col, row, dem, sigma_px=0.5, dem_sigma_m=2.0, params_cov=S)
    np.testing.assert_allclose(b.cov_enu_m2, a.cov_enu_m2, rtol=1e-9, atol=1e-12)
    # the covariance is in each point's own ENU axes: the same whatever the sensor's frame (here 150 km away)
    far = make_sensor("rpc", rpc, LocalFrame(rpc.long_off + 1.5, rpc.lat_off - 1.0, 0.0))
    c = locate_on_dem(far, col, row, dem, sigma_px=0.5, dem_sigma_m=2.0)
    np.testing.assert_allclose(c.cov_enu_m2, with_h.cov_enu_m2, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(c.grazing_deg, with_h.grazing_deg, rtol=0, atol=1e-6)
    # the independent-nodes model: a quarter of the variance at a cell centre, the full variance at a node
    nd = locate_on_dem(rpc_sensor, col, row, dem, sigma_px=1e-6, dem_sigma_m=2.0, dem_error="nodes")
    sf = locate_on_dem(rpc_sensor, col, row, dem, sigma_px=1e-6, dem_sigma_m=2.0)
    ratio = nd.cov_enu_m2[:, 2, 2] / sf.cov_enu_m2[:, 2, 2]
    assert ((ratio >= 0.25 - 1e-6) & (ratio <= 1 + 1e-6)).all()


# ----------------------------------------------------------------------- (d) statuses
def _ridge(frame_sensor, cell_m=4.0):
    """A north-south Gaussian ridge 150 m high, 40 m wide, 1500 m east of the camera, on flat ground at the
    origin's height; EPSG:4326, 4 m cells."""
    _, _, E, _, tr = geo_grid(FRAME_ORIGIN[0], FRAME_ORIGIN[1], 2400.0, cell_m)
    return FRAME_ORIGIN[2] + 150.0 * np.exp(-0.5 * ((E - 1500.0) / 40.0) ** 2), tr


def _col_where(target, lo, hi, g, iters=22):
    """Bisect the column at which g(col) = target (g monotone between lo and hi)."""
    glo = g(lo) - target
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        gm = g(mid) - target
        if np.sign(gm) == np.sign(glo):
            lo, glo = mid, gm
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_ridge_first_crossing_and_grazing(frame_sensor):
    H, tr = _ridge(frame_sensor)
    dem = DEM(H, tr, "EPSG:4326")
    geo = geo_of(frame_sensor)
    top, bottom = dem.h_max_m + 1, dem.h_min_m - 1
    # the row through the camera's ground point and the ridge crest's pixel columns
    crest = frame_sensor.project(np.array([[1500.0, 0.0, 150.0]]))
    row0, c_crest = float(crest.row[0]), float(crest.col[0])
    # the ray's clearance over the ridge: min f above where the rays that pass the ridge land
    hs = np.arange(top, FRAME_ORIGIN[2] + 40.0, -0.25)  # sampled minimum within 1e-3 m of the true one

    def fmin(c):
        lo, la, hh = geo(np.full(hs.size, c), np.full(hs.size, row0), hs)
        return np.min(hh - bilinear(H, tr, lo, la))

    # kappa turns the image: find on which side of the crest's pixel the rays pass above it
    step = next(d for d in (100.0, -100.0, 200.0, -200.0, 400.0, -400.0) if fmin(c_crest + d) > 0)
    c_tan = _col_where(0.0, c_crest, c_crest + step, fmin)
    cols = {}
    # grazing 2 cm above the ridge; 2 cm into it (a crossing pair within a scan step); 3 m into it (in, out,
    # and down on the ground behind); 2 m above it (down on the ground behind)
    for name, target in (("graze", 0.02), ("hidden", -0.02), ("through", -3.0), ("over", 2.0)):
        cols[name] = _col_where(target, c_crest, c_tan + 2 * (c_tan - c_crest), fmin)
    names = list(cols)
    col = np.array([cols[k] for k in names])
    rows = np.full(col.size, row0)
    r = locate_on_dem(frame_sensor, col, rows, dem, dem_sigma_m=0.0, graze_m=0.05)
    got = dict(zip(names, r.status))
    assert got["graze"] == 6 and np.isnan(r.lon_deg[names.index("graze")])
    assert got["hidden"] == 4 and got["through"] == 4 and got["over"] == 0
    lo, la, hh, changes, _ = march(geo, H, tr, col, rows, top, bottom)
    assert changes[names.index("through")] == 3 and r.n_crossings[names.index("through")] == 3
    for k in ("hidden", "through", "over"):
        i = names.index(k)
        err = enu_error(r.lon_deg[i:i + 1], r.lat_deg[i:i + 1], r.h_m[i:i + 1], lo[i:i + 1], la[i:i + 1],
                        hh[i:i + 1])
        assert np.abs(err).max() < ATOL_MARCH_M, (k, err)
    # the first crossing is on the ridge (not on the ground behind it, where the ray that passes lands)
    e_through, e_over = frame_sensor.frame.geodetic2enu(r.lon_deg[2:], r.lat_deg[2:], r.h_m[2:])[:, 0]
    assert r.h_m[names.index("through")] > FRAME_ORIGIN[2] + 40.0 > r.h_m[names.index("over")]
    assert e_through < e_over
    # a ray too flat against the terrain for the caller's `min_grazing_deg`
    flat = locate_on_dem(frame_sensor, col[-1:], rows[-1:], dem, dem_sigma_m=0.0, min_grazing_deg=89.0)
    assert flat.status[0] == 6 and flat.grazing_deg[0] < 89.0


def test_misses_leaves_raster_and_nodata(tmp_path, frame_sensor):
    # heights 100 .. 300 m: a bump in the middle, flat ground at 100 m near the east edge
    LO, LA, E, N, tr = geo_grid(FRAME_ORIGIN[0], FRAME_ORIGIN[1], 1000.0, 10.0)
    H = 100.0 + 200.0 * np.exp(-(E**2 + N**2) / (2 * 150.0**2))
    H[(np.abs(E + 400) < 60) & (np.abs(N - 300) < 60)] = -32768.0  # a nodata hole
    # a ray along the image's east side: at the DEM's top inside the raster, at 100 m outside it
    pr = frame_sensor.project(np.array([[950.0, -200.0, -100.0]]))
    c0, r0 = float(pr.col[0]), float(pr.row[0])
    p_top, _ = frame_sensor.localize([c0], [r0], [301.0])
    p_bot, _ = frame_sensor.localize([c0], [r0], [100.0])
    e_edge = 0.5 * (p_top[0, 0] + p_bot[0, 0])
    keep = E[0] <= e_edge  # cut the raster's east edge between the two
    H, LO, LA = H[:, keep], LO[:, keep], LA[:, keep]
    path = write_tif(tmp_path / "holes.tif", H, tr, "EPSG:4326", nodata=-32768.0)
    dem = read_dem(path)
    assert dem.shape == H.shape
    far = frame_sensor.project(np.array([[0.0, 1800.0, -100.0]]))  # beyond the raster's north edge
    hole = frame_sensor.project(np.array([[-400.0, 300.0, -100.0]]))
    ok = frame_sensor.project(np.array([[200.0, -300.0, -100.0]]))
    col = np.r_[far.col, c0, hole.col, ok.col]
    row = np.r_[far.row, r0, hole.row, ok.row]
    r = locate_on_dem(frame_sensor, col, row, dem, dem_sigma_m=1.0)
    assert r.status.tolist() == [1, 2, 3, 0], [LOCATE_STATUS[int(s)] for s in r.status]
    assert np.isnan(r.lon_deg[:3]).all() and np.isnan(r.cov_enu_m2[:3]).all()
    assert np.isfinite(r.cov_enu_m2[3]).all()
    # the RPC wrapper and a vectorised call of many rays give the same codes per ray
    many = locate_on_dem(frame_sensor, np.repeat(col, 50), np.repeat(row, 50), dem, dem_sigma_m=1.0)
    assert (many.status == np.repeat(r.status, 50)).all()


def test_not_converged(frame_sensor):
    H, tr = _bumpy()
    rng = np.random.default_rng(5)
    col, row = rng.uniform(1500, 7780, (2, 40))
    r = locate_on_dem(frame_sensor, col, row, DEM(H, tr, "EPSG:4326"), dem_sigma_m=0.0, max_iter=1)
    assert set(r.status.tolist()) <= {0, 5} and (r.status == 5).any()
    assert np.isnan(r.h_m[r.status == 5]).all() and (r.iterations == 1).all()


def test_argument_errors(rpc, rpc_sensor):
    H, tr = _tilted(rpc.long_off, rpc.lat_off, 300.0, 30.0, 0.0, 400.0)
    dem = DEM(H, tr, "EPSG:4326")
    with pytest.raises(ValueError, match="dem_sigma_m"):
        locate_on_dem(rpc_sensor, 100.0, 100.0, dem)
    with pytest.raises(ValueError, match="sigma_px"):
        locate_on_dem(rpc_sensor, 100.0, 100.0, dem, sigma_px=-1, dem_sigma_m=1)
    with pytest.raises(ValueError, match="params_cov"):
        locate_on_dem(rpc_sensor, 100.0, 100.0, dem, dem_sigma_m=1, params_cov=np.eye(3))
    with pytest.raises(ValueError, match="dem_error"):
        locate_on_dem(rpc_sensor, 100.0, 100.0, dem, dem_sigma_m=1, dem_error="cells")
    with pytest.raises(TypeError, match="sensor"):
        locate_on_dem("rpc", 100.0, 100.0, dem, dem_sigma_m=1)
    with pytest.raises(ValueError, match="heights_m"):
        DEM(np.zeros((1, 5)), tr, "EPSG:4326")
    spiked = np.array(H, float)
    spiked[3, 4] = 1e30  # an undeclared fill value: every ray would miss the terrain
    with pytest.raises(ValueError, match=r"1 node\(s\) with heights beyond \+-12000 m, e.g. 1e\+30 m at row 3, "
                                         r"column 4: an undeclared nodata value"):
        DEM(spiked, tr, "EPSG:4326")
    assert np.isnan(DEM.from_array(spiked, tr, "EPSG:4326", nodata=1e30).heights_m[3, 4])
    # an RPCModel is wrapped in its own frame
    c, r_ = rpc.project(rpc.long_off, rpc.lat_off, 400.0)
    a = locate_on_dem(rpc, c, r_, dem, dem_sigma_m=1.0)
    b = locate_on_dem(rpc_sensor, c, r_, dem, dem_sigma_m=1.0)
    np.testing.assert_allclose([a.lon_deg, a.lat_deg, a.h_m], [b.lon_deg, b.lat_deg, b.h_m], rtol=0, atol=1e-12)


# ----------------------------------------------------------------------- (e) the command line
def _run_cli(argv):
    from estimation.locate_cli import add_locate_parser

    parser = argparse.ArgumentParser()
    add_locate_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_locate_end_to_end(tmp_path, rpc, rpc_sensor, capsys):
    from estimation.cli import CLIError

    dem_path = _smooth_dem(tmp_path, rpc, "EPSG:4326")
    rng = np.random.default_rng(11)
    col, row = rpc.project(rpc.long_off + rng.uniform(-0.02, 0.02, 6), rpc.lat_off + rng.uniform(-0.02, 0.02, 6),
                           np.full(6, 500.0))
    col = np.r_[col, 10.0]  # the last one far outside the DEM
    row = np.r_[row, 10.0]
    sig = np.r_[np.full(6, 0.7), 1.0]
    meas = tmp_path / "m.csv"
    with meas.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["point_id", "col_px", "row_px", "sigma_px"])
        for k in range(col.size):
            w.writerow([f"P{k}", repr(float(col[k])), repr(float(row[k])), float(sig[k])])
    model = str(rpc_path(RPC_NAME))
    out_csv = tmp_path / "p.csv"
    rc = _run_cli(["locate", model, "--dem", dem_path, "--csv", str(meas), "--out", str(out_csv),
                   "--dem-sigma-m", "2"])
    assert rc == 1  # one point cannot be located
    assert "located 6 of 7" in capsys.readouterr().err
    ref = locate_on_dem(rpc_sensor, col, row, read_dem(dem_path), sigma_px=sig, dem_sigma_m=2.0)
    with out_csv.open() as f:
        recs = list(csv.DictReader(f))
    header = list(recs[0])
    assert header[:13] == ["point_id", "lon_deg", "lat_deg", "h_m", "sigma_e_m", "sigma_n_m", "sigma_u_m",
                           "cov_ee_m2", "cov_en_m2", "cov_eu_m2", "cov_nn_m2", "cov_nu_m2", "cov_uu_m2"]
    assert header[-2:] == ["status", "message"]
    got = np.array([[float(x[k]) for k in ("lon_deg", "lat_deg", "h_m", "cov_uu_m2", "cov_en_m2")] for x in recs])
    want = np.column_stack([ref.lon_deg, ref.lat_deg, ref.h_m, ref.cov_enu_m2[:, 2, 2], ref.cov_enu_m2[:, 0, 1]])
    np.testing.assert_array_equal(got, want)
    assert [int(x["status"]) for x in recs] == ref.status.tolist() and recs[-1]["status"] == "1"
    assert recs[-1]["message"] == LOCATE_STATUS[1]
    # GeoJSON, with the EGM96 height column
    out_js = tmp_path / "p.geojson"
    rc = _run_cli(["locate", model, "--dem", dem_path, "--csv", str(meas), "--out", str(out_js),
                   "--dem-sigma-m", "2", "--output-datum", "egm96"])
    assert rc == 1
    fc = json.loads(out_js.read_text())
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 7
    f0 = fc["features"][0]
    np.testing.assert_allclose(f0["geometry"]["coordinates"], [ref.lon_deg[0], ref.lat_deg[0], ref.h_m[0]])
    assert f0["properties"]["point_id"] == "P0" and f0["properties"]["status"] == 0
    assert f0["properties"]["H_egm96_m"] < ref.h_m[0]  # the geoid is ~49 m above the ellipsoid here
    assert fc["features"][-1]["geometry"] is None and fc["features"][-1]["properties"]["lon_deg"] is None
    # usage errors are one-line CLIErrors
    with pytest.raises(CLIError, match="the file exists; give --overwrite"):
        _run_cli(["locate", model, "--dem", dem_path, "--csv", str(meas), "--out", str(out_csv)])
    with pytest.raises(CLIError, match="--dem-sigma-m"):
        _run_cli(["locate", model, "--dem", dem_path, "--csv", str(meas), "--out", str(out_csv), "--overwrite"])
    bad = tmp_path / "bad.csv"
    bad.write_text("point_id,col_px\nA,1\n")
    with pytest.raises(CLIError, match="missing column"):
        _run_cli(["locate", model, "--dem", dem_path, "--csv", str(bad), "--dem-sigma-m", "1"])
    with pytest.raises(CLIError, match="cannot read the DEM"):
        _run_cli(["locate", model, "--dem", str(tmp_path / "nope.tif"), "--csv", str(meas), "--dem-sigma-m", "1"])
