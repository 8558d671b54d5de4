"""EGM96 geoid undulations against published values, and vertical datums in the inputs.

Reference values, each with its source and a tolerance stated for what it is:

* NGA's grid nodes (WW15MGH.GRD values quoted in westphae/geomag
  ``pkg/egm96/egm96_test.go``): bilinear interpolation returns a node's value,
  and our grid is NGA's to 1 mm (it was recomputed with NGA's F477; about
  0.1 % of the nodes differ from NGA's text by 1 mm).
* NGA's F477 harmonic synthesis at its six test points (``OUTF477.DAT``,
  quoted with ``INPUT.DAT``'s coordinates in peterjdolan/EGM96.jl
  ``test/end_to_end.jl``): bilinear vs the full model, within the 95 % bound
  of the bilinear error on this grid (0.079 m, SOURCES.md).
* NGA's INTPT.F bicubic-spline interpolation of the same grid at the same
  points (``OUTINTPT.DAT``, quoted in NGA's README.TXT and in
  westphae/geomag ``pkg/egm96/egm96_test.go``): 0.3-5.6 cm from bilinear,
  and INTPT's own scheme run on our grid reproduces it to the millimetre.
* GeographicLib's ``GeoidHeights.dat`` (EGM96 by harmonic synthesis at random
  points; its first 100 lines as embedded in mrJean1/PyGeodesy
  ``test/testGeoids.py``): a statistical bound on the bilinear error.
* MathWorks' documented examples of Aerospace Toolbox ``geoidegm96`` (a
  spline of the same grid, truncated to 0.01 m), reproduced by a spline of
  our grid within the truncation.
* NGA's binary ``WW15MGH.DAC`` (centimetres), at every node, when the shared
  data folder is beside the repository (``../shared``; skipped otherwise).

Then the datums of input heights: GCP files in EGM96 heights refine to the
model of the same file in ellipsoidal heights (CLI and API), the CLI flags,
and block files' ``vertical_datum``.
"""

from __future__ import annotations

import gzip
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from factors import geoid
from factors.geoid import (
    VERTICAL_DATUMS,
    ellipsoidal_to_orthometric,
    from_ellipsoidal,
    geoid_undulation_m,
    orthometric_to_ellipsoidal,
    to_ellipsoidal,
)

from .conftest import rpc_path

REPO = Path(__file__).resolve().parents[1]
SHARED_GEOID = REPO.parent / "shared" / "data" / "geoid"

# --- tolerances (metres) ------------------------------------------------------
ATOL_NODE_M = 0.001 + 1e-9       # our recomputed grid vs NGA's text: at most 1 mm
ATOL_F477_M = 0.079              # bilinear vs harmonic: 95 % of points (SOURCES.md error table)
ATOL_INTPT_M = 0.056 + 0.0005    # bilinear vs NGA's bicubic spline at its points (0.3-5.6 cm) + print rounding
ATOL_INTPT_REPRO_M = 0.001 + 0.0005  # INTPT's spline on our grid vs OUTINTPT: grid (1 mm) + print rounding
MATLAB_TRUNCATION_M = 0.01       # geoidegm96 truncates towards zero to 0.01 m
ATOL_MATLAB_WINDOW_M = 0.004     # its spline window is not documented: windows of 6-10 nodes spread 4 mm
ATOL_DAC_M = 0.005 + 1e-9        # DAC_cm = NINT(100 REAL*4(N)): half a centimetre
ATOL_ROUND_TRIP_M = 1e-9         # h -> H -> h
ATOL_SEAM_M = 1e-6               # either side of a seam, 1e-9 degrees apart (slopes < 30 m/degree)
ATOL_WRAP_M = 1e-9               # lon and lon + 360 k (k up to 3): rounding of the modulo only

# GeographicLib harmonic test points: bilinear error on NGA's 15' grid, measured
# at 20,000 uniform points (SOURCES.md): RMS 0.041 m, 95 % under 0.079 m; its
# tail (maximum 1.152 m in GeographicLib's metadata) is over trenches.
HARMONIC_RMS_MAX_M = 0.06           # 1.5 x the global RMS: room for the sample of 100 (its tail)
HARMONIC_FRACTION_WITHIN_95 = 0.90   # of 100 points, expected 0.95 (binomial sd 0.022)
HARMONIC_MAX_M = 1.152
BILINEAR_P99_M = 0.17                # 99 % of points: bilinear within this of the harmonic model (SOURCES.md)
ATOL_PROJ_M = 0.001 + 1e-4           # PROJ's tif: NGA's text (ours +-1 mm) in float32 (< 1e-5 m at |N| < 107 m)
GRID_FILE_MAX_BYTES = 3_000_000

# --- published values ---------------------------------------------------------
# (lat_deg, lon_deg east, N_m). NGA WW15MGH.GRD nodes, westphae/geomag
# pkg/egm96/egm96_test.go (TestEGM96GridLookup).
NGA_GRID_NODES = [(38.0, 270.0, -30.262), (-12.25, 82.75, -67.347), (-84.75, 180.5, -40.254),
                  (26.0, 279.5, -26.621), (0.0, 0.0, 17.162)]

# NGA INPUT.DAT with OUTF477.DAT (F477 harmonic synthesis), peterjdolan/EGM96.jl test/end_to_end.jl.
NGA_F477 = [(38.6281550, 269.7791550, -31.629), (-14.6212170, 305.0211140, -2.966),
            (46.8743190, 102.4487290, -43.572), (-23.6174460, 133.8747120, 15.868),
            (38.6254730, 359.9995000, 50.065), (-.4667440, .0023000, 17.330)]

# The same points with OUTINTPT.DAT (INTPT.F bicubic spline), NGA README.TXT;
# also westphae/geomag pkg/egm96/egm96_test.go and WestRidgeSystems/jmisb GeoidTest.java.
NGA_INTPT = [(38.6281550, 269.7791550, -31.628), (-14.6212170, 305.0211140, -2.969),
             (46.8743190, 102.4487290, -43.575), (-23.6174460, 133.8747120, 15.871),
             (38.6254730, 359.9995000, 50.066), (-.4667440, .0023000, 17.329)]

# MathWorks, Aerospace Toolbox documentation, geoidegm96 examples
# (https://www.mathworks.com/help/aerotbx/ug/geoidegm96.html): (lat, lon, N).
MATLAB_GEOIDEGM96 = [(42.4, 71.0, -36.59), (39.3, -77.2, -33.01), (33.4, 36.5, 25.55)]

# GeographicLib GeoidHeights.dat, first 100 lines, as embedded in mrJean1/PyGeodesy
# test/testGeoids.py: lat, east lon, EGM84, EGM96, EGM2008 (m, harmonic synthesis).
GEOID_HEIGHTS_DAT = """\
-76.981466 34.17016 11.728631 11.423169 12.63629
79.695484 88.805571 .270438 .891749 .749472
-15.244804 168.747961 67.073604 65.225787 65.108852
-19.379357 15.85511 25.343778 24.463147 24.888926
43.377784 229.448418 -28.919198 -29.682024 -29.55705
-16.074554 21.79547 14.386181 10.50343 9.741516
-11.256389 286.249745 30.699577 29.325619 30.058864
69.016564 344.078885 62.22524 60.423629 60.69041
2.221008 139.73935 70.222337 68.996386 69.133157
-9.096878 119.141551 34.336473 36.28656 36.520307
-28.523717 337.8075 8.206342 6.62604 6.80124
12.27231 223.575832 -20.073991 -20.86047 -20.651171
-15.20317 274.396247 -3.129 -3.267352 -3.040335
-63.735565 282.830364 -3.216893 -1.294072 -1.328486
-48.770825 269.897883 -1.531173 -2.322219 -2.171739
-.178524 233.631721 -16.741719 -17.556563 -17.410584
1.585536 231.113033 -15.412191 -16.593709 -16.424896
-48.780705 357.315776 25.078435 24.452906 24.698135
-49.091632 136.862256 -18.120484 -18.592271 -18.328547
47.731727 17.552416 46.224162 44.048683 43.80209
-49.109549 85.706437 18.648819 18.581347 18.715655
-49.162281 40.321209 44.763702 44.289338 44.468585
3.498333 158.117699 51.089409 49.816268 49.944166
-35.616495 122.648407 -34.470784 -36.114401 -35.878488
56.598256 263.886304 -39.124416 -41.047955 -40.777363
-31.850231 149.120596 28.142406 26.455814 26.559031
-26.568996 182.207804 49.618755 49.317355 49.360929
76.734699 294.247048 22.575416 20.713728 21.106933
-21.404166 237.732131 -6.893444 -7.361787 -7.201667
-77.133426 294.526181 -15.011837 -16.491509 -17.168179
-58.811779 2.276142 18.775885 18.11021 18.358801
4.415102 155.683336 53.645102 51.857634 52.1179
-28.145768 107.081334 -39.074187 -38.980789 -38.949896
-10.551267 233.309532 -9.644782 -9.913469 -9.934107
-25.444344 256.662816 -2.527513 -2.827762 -2.879439
24.435896 46.158715 -6.907432 -5.71888 -5.02473
-72.888898 37.106907 21.711451 22.42618 24.296122
-19.628762 13.244525 25.611378 24.545472 25.131399
-7.602449 171.264763 41.569322 40.652208 40.720931
-45.364396 358.123588 23.27953 22.383208 22.38785
-7.292121 290.820435 24.501779 22.181925 22.485568
-31.566264 193.311015 14.826064 14.929537 14.942774
-82.751144 197.91477 -45.104466 -47.094479 -47.38728
-40.699637 99.465509 -17.252382 -18.42052 -18.403108
48.675771 39.690012 12.971704 10.054773 10.184582
74.817287 281.595813 4.775889 5.785837 5.671428
-81.032306 296.135102 -23.577487 -22.83844 -24.576521
74.021785 9.431926 43.884933 42.989094 43.288464
-75.070563 17.57935 17.071599 15.353044 13.747941
-12.54612 305.149386 -6.643347 -6.336934 -5.341732
-13.621418 42.407805 -23.324774 -25.5549 -25.579123
-2.265774 268.048563 -10.69818 -9.922819 -9.849219
-18.672316 42.547125 -10.265162 -10.85178 -10.490815
-41.439867 157.413161 .689022 -.135359 .244268
53.68637 280.625 -43.757679 -43.809145 -43.820782
39.260397 329.648641 57.554204 57.150303 57.401275
-51.699195 218.506918 -16.936125 -17.657204 -17.889512
36.584861 4.515157 45.294724 46.358218 46.421497
39.641638 305.341154 -13.585597 -14.404308 -14.474804
59.761024 166.566646 11.467687 11.241571 11.118082
51.830001 13.357464 42.091574 42.236804 42.290864
-36.530912 184.569196 22.829999 22.146699 22.326393
-37.079518 125.263901 -32.302423 -33.395909 -33.097781
-68.650762 92.731524 9.227858 7.961014 9.430239
35.086645 45.335611 5.964588 7.229317 6.03228
-61.355646 190.621071 -45.012801 -44.291815 -44.33029
-36.954967 179.11982 21.117704 21.874779 21.774899
10.248399 353.286441 30.496904 28.933062 29.243138
36.868193 84.602243 -40.396259 -41.23805 -40.675514
28.636703 88.932955 -31.70367 -31.330591 -31.352523
54.810777 260.031957 -32.276942 -32.701812 -32.700724
7.610621 145.911188 61.024116 60.116956 60.628741
59.411557 170.102394 4.994457 6.45672 6.616738
-61.468618 126.144056 -30.237492 -31.961455 -31.887254
18.514019 222.916699 -26.005544 -26.571452 -26.53512
7.854318 233.200852 -29.283445 -29.76023 -29.62976
47.489222 134.182527 22.393817 21.98005 22.274668
-34.143602 348.078433 17.549603 16.848958 17.094407
-58.388787 117.457755 -20.622029 -20.922656 -20.940551
9.772764 95.845943 -41.484214 -42.748629 -42.739663
-53.120381 136.993994 -20.967976 -21.841353 -21.650771
-50.349867 .07532 25.567797 25.482432 25.240177
31.438387 189.121452 -8.580764 -8.847394 -8.757998
37.540689 206.975772 -18.329185 -19.603604 -19.60685
27.586088 2.443556 25.000651 25.668106 26.258251
-26.139126 253.79919 -2.940176 -3.772451 -3.82443
-33.425976 345.159641 18.228244 17.747731 18.195353
39.586286 206.981026 -16.506817 -17.838751 -17.724519
-60.790289 357.421837 14.274585 14.292293 14.512553
-20.130538 21.974941 16.852191 16.529145 16.808723
75.64878 99.920587 -6.872251 -8.228616 -8.025835
-.385453 336.211664 9.006041 9.829743 9.688362
-51.559564 309.67313 6.295961 6.214608 6.218105
-43.129209 192.72853 -1.481421 -2.95956 -2.724054
46.374177 71.947616 -40.915253 -42.323099 -42.565295
-22.783085 140.657444 37.495018 38.355565 38.341296
-12.05584 122.80402 32.257731 34.259127 33.888543
30.127372 94.738186 -41.528667 -37.397451 -37.380369
46.296018 185.521384 -1.376543 -2.01595 -1.858026
34.989646 15.051646 35.280295 33.911985 34.195497
"""

# Pole rows of the grid (SOURCES.md: each pole row is constant).
N_NORTH_POLE_M = 13.606
N_SOUTH_POLE_M = -29.534


def _lat_lon_n(rows):
    a = np.array(rows, dtype=float)
    return a[:, 0], a[:, 1], a[:, 2]


# ------------------------------------------------------------- published values
def test_nga_grid_nodes():
    lat, lon, n = _lat_lon_n(NGA_GRID_NODES)
    np.testing.assert_allclose(geoid_undulation_m(lon, lat), n, rtol=0, atol=ATOL_NODE_M)


def test_nga_f477_test_points():
    lat, lon, n = _lat_lon_n(NGA_F477)
    got = geoid_undulation_m(lon, lat)
    np.testing.assert_allclose(got, n, rtol=0, atol=ATOL_F477_M)
    # and the same with western longitudes
    np.testing.assert_allclose(geoid_undulation_m(lon - 360.0, lat), got, rtol=0, atol=ATOL_WRAP_M)


def test_nga_intpt_test_points():
    lat, lon, n = _lat_lon_n(NGA_INTPT)
    np.testing.assert_allclose(geoid_undulation_m(lon, lat), n, rtol=0, atol=ATOL_INTPT_M)


def _window_spline(lat_deg, lon_deg, window, bc_type):
    """INTPT.F's scheme on our grid: a cubic spline through `window` nodes along each
    row of the surrounding `window` x `window` nodes, then one along the column."""
    from scipy.interpolate import CubicSpline

    i0, j0 = int(np.floor((90.0 - lat_deg) / 0.25)), int(np.floor(lon_deg / 0.25))
    lat = 90.0 - 0.25 * np.arange(i0 - window // 2 + 1, i0 + window // 2 + 1)
    lon = 0.25 * np.arange(j0 - window // 2 + 1, j0 + window // 2 + 1)
    nodes = geoid_undulation_m(lon[None, :], lat[:, None])  # bilinear at a node = the node's value
    along_lon = [CubicSpline(lon, row, bc_type=bc_type)(lon_deg) for row in nodes]
    return float(CubicSpline(lat[::-1], along_lon[::-1], bc_type=bc_type)(lat_deg))


def test_nga_intpt_reproduced_on_our_grid():
    """INTPT.F (IWINDO = 4: natural cubic splines on a 4 x 4 window) run on the bundled
    grid gives NGA's published OUTINTPT.DAT to the millimetre: the grid around the six
    points is NGA's."""
    for lat, lon, n in NGA_INTPT:
        assert abs(_window_spline(lat, lon, 4, "natural") - n) <= ATOL_INTPT_REPRO_M


def test_matlab_geoidegm96_examples():
    """MathWorks' geoidegm96 (not-a-knot splines over a window of the same 15' grid, in
    single precision, truncated towards zero to 0.01 m) on the bundled grid."""
    for lat, lon, n in MATLAB_GEOIDEGM96:
        centre = n + np.sign(n) * MATLAB_TRUNCATION_M / 2  # truncation leaves the value in [n, n + 0.01) away from 0
        assert abs(_window_spline(lat, lon % 360.0, 8, "not-a-knot") - centre) <= (
            MATLAB_TRUNCATION_M / 2 + ATOL_MATLAB_WINDOW_M)
        # bilinear differs from a spline by up to its own error, under 0.17 m at 99 % of points
        assert abs(geoid_undulation_m(lon, lat) - n) < BILINEAR_P99_M + MATLAB_TRUNCATION_M


def test_geographiclib_harmonic_points():
    d = np.array([line.split() for line in GEOID_HEIGHTS_DAT.splitlines()], dtype=float)
    assert d.shape == (100, 5)
    err = geoid_undulation_m(d[:, 1], d[:, 0]) - d[:, 3]
    assert np.sqrt(np.mean(err**2)) < HARMONIC_RMS_MAX_M
    assert np.mean(np.abs(err) < ATOL_F477_M) >= HARMONIC_FRACTION_WITHIN_95
    assert np.max(np.abs(err)) < HARMONIC_MAX_M
    # EGM96, not EGM84 or EGM2008: those columns differ by decimetres to metres
    assert np.sqrt(np.mean((geoid_undulation_m(d[:, 1], d[:, 0]) - d[:, 2]) ** 2)) > 5 * HARMONIC_RMS_MAX_M


# ------------------------------------------------------- NGA's own files (../shared)
def _shared(name):
    path = SHARED_GEOID / name
    if not path.is_file():
        pytest.skip(f"{path} not present (CI copies shared/ beside the repository)")
    return path


def test_dac_file_at_every_node():
    dac_cm = np.frombuffer(gzip.decompress(_shared("WW15MGH.DAC.gz").read_bytes()), dtype=">i2").reshape(721, 1440)
    i, j = np.meshgrid(np.arange(721), np.arange(1440), indexing="ij")
    n = geoid_undulation_m(0.25 * j, 90.0 - 0.25 * i)
    np.testing.assert_allclose(n, dac_cm / 100.0, rtol=0, atol=ATOL_DAC_M)


def test_bundled_grid_is_the_shared_text_and_regenerates(tmp_path):
    from studies import make_geoid_grid

    source = _shared(make_geoid_grid.GRD_NAME).parent
    out = tmp_path / "g.npz"
    assert make_geoid_grid.main(["--source", str(source), "--out", str(out)]) == 0
    n_mm, _ = make_geoid_grid.read_grd(source / make_geoid_grid.GRD_NAME)
    with np.load(out) as z:
        np.testing.assert_array_equal(make_geoid_grid.decode(z["first_mm"], z["delta_mm"]), n_mm)
    i, j = np.meshgrid(np.arange(721), np.arange(1441), indexing="ij")
    np.testing.assert_array_equal(geoid_undulation_m(0.25 * j, 90.0 - 0.25 * i), n_mm / 1000.0)


# ------------------------------------------------------------ poles and seams
def test_poles_give_the_pole_value_at_every_longitude():
    lon = np.linspace(-720.0, 720.0, 97)
    np.testing.assert_array_equal(geoid_undulation_m(lon, 90.0), N_NORTH_POLE_M)
    np.testing.assert_array_equal(geoid_undulation_m(lon, -90.0), N_SOUTH_POLE_M)
    # continuous towards the pole: 1e-6 degrees away the value is the pole's to a micrometre
    np.testing.assert_allclose(geoid_undulation_m(lon, 90.0 - 1e-6), N_NORTH_POLE_M, atol=ATOL_SEAM_M)
    np.testing.assert_allclose(geoid_undulation_m(lon, -90.0 + 1e-6), N_SOUTH_POLE_M, atol=ATOL_SEAM_M)


@pytest.mark.parametrize("seam_deg", [0.0, 360.0, -360.0, 180.0, -180.0])
def test_meridian_seams_are_continuous(seam_deg):
    lat = np.linspace(-89.9, 89.9, 181)
    west = geoid_undulation_m(seam_deg - 1e-9, lat)
    east = geoid_undulation_m(seam_deg + 1e-9, lat)
    np.testing.assert_allclose(west, east, rtol=0, atol=ATOL_SEAM_M)
    np.testing.assert_allclose(geoid_undulation_m(seam_deg, lat), east, rtol=0, atol=ATOL_SEAM_M)


def test_any_real_longitude_wraps():
    rng = np.random.default_rng(96)
    lon, lat = rng.uniform(-180, 180, 500), rng.uniform(-90, 90, 500)
    n = geoid_undulation_m(lon, lat)
    for k in (-3, -1, 1, 3):
        np.testing.assert_allclose(geoid_undulation_m(lon + 360.0 * k, lat), n, rtol=0, atol=ATOL_WRAP_M)


# ---------------------------------------------------------- shapes and errors
def test_vectorised_over_any_shape():
    lon = np.array([[0.1], [120.3], [-75.2]])
    lat = np.array([-60.0, 0.0, 12.5, 89.0])
    n = geoid_undulation_m(lon, lat)
    assert n.shape == (3, 4)
    assert n[1, 2] == geoid_undulation_m(120.3, 12.5)
    assert isinstance(geoid_undulation_m(10.0, 20.0), float)
    assert geoid_undulation_m([], []).shape == (0,)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: geoid_undulation_m(0.0, 90.5), "`lat_deg` must lie in [-90, 90]"),
        (lambda: geoid_undulation_m(0.0, [0.0, -91.0]), "`lat_deg` must lie in [-90, 90]"),
        (lambda: geoid_undulation_m(np.nan, 0.0), "`lon_deg` must be finite"),
        (lambda: geoid_undulation_m(0.0, np.inf), "`lat_deg` must be finite"),
        (lambda: geoid_undulation_m([0.0, 1.0], [0.0, 1.0, 2.0]), "must broadcast together"),
        (lambda: geoid_undulation_m(0.0, 0.0, source="web"), "`source` must be one of"),
        (lambda: orthometric_to_ellipsoidal(0.0, 0.0, np.nan), "`H_m` must be finite"),
        (lambda: ellipsoidal_to_orthometric(0.0, 0.0, [1.0, np.inf]), "`h_m` must be finite"),
        (lambda: to_ellipsoidal(0.0, 0.0, 1.0, "navd88"),
         "`datum` must be one of ('ellipsoid', 'egm96'), got 'navd88'"),
        (lambda: to_ellipsoidal([0.0, 0.0], 0.0, 1.0, ["egm96", None]), "got None"),
        (lambda: to_ellipsoidal([0.0, 0.0], 0.0, 1.0, ["egm96"] * 3), "does not broadcast"),
    ],
)
def test_errors_name_the_argument(call, message):
    with pytest.raises(ValueError) as exc:
        call()
    assert message in str(exc.value)


# ------------------------------------------------------------- conversions
def test_round_trips_and_sign():
    rng = np.random.default_rng(1996)
    lon, lat = rng.uniform(-540, 540, 1000), rng.uniform(-90, 90, 1000)
    H = rng.uniform(-400, 8800, 1000)
    h = orthometric_to_ellipsoidal(lon, lat, H)
    np.testing.assert_allclose(h - H, geoid_undulation_m(lon, lat), rtol=0, atol=ATOL_ROUND_TRIP_M)
    np.testing.assert_allclose(ellipsoidal_to_orthometric(lon, lat, h), H, rtol=0, atol=ATOL_ROUND_TRIP_M)
    np.testing.assert_allclose(to_ellipsoidal(lon, lat, H, "egm96"), h, rtol=0, atol=ATOL_ROUND_TRIP_M)
    np.testing.assert_allclose(from_ellipsoidal(lon, lat, h, "EGM96"), H, rtol=0, atol=ATOL_ROUND_TRIP_M)
    # at the lowest geoid (Indian Ocean, N < -100 m) an orthometric 0 is 100 m below the ellipsoid
    assert orthometric_to_ellipsoidal(78.75, 4.75, 0.0) == pytest.approx(-106.991, abs=ATOL_NODE_M)


def test_to_ellipsoidal_datums():
    assert VERTICAL_DATUMS == ("ellipsoid", "egm96")
    lon, lat, H = np.array([5.4, 12.5, -105.0]), np.array([43.2, 41.9, 39.7]), np.array([10.0, 20.0, 1600.0])
    np.testing.assert_array_equal(to_ellipsoidal(lon, lat, H, "ellipsoid"), H)
    np.testing.assert_array_equal(from_ellipsoidal(lon, lat, H, "ellipsoid"), H)
    per_point = to_ellipsoidal(lon, lat, H, ["egm96", "ellipsoid", " Egm96 "])
    np.testing.assert_allclose(per_point, [H[0] + geoid_undulation_m(5.4, 43.2), H[1],
                                           H[2] + geoid_undulation_m(-105.0, 39.7)], rtol=0, atol=ATOL_ROUND_TRIP_M)


def test_no_grid_io_at_import():
    code = ("import factors, factors.geoid as g; assert g._grid_m is None; "
            "g.geoid_undulation_m(0, 0); assert g._grid_m is not None")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_grid_file_is_package_data():
    import tomllib
    from importlib import resources

    conf = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert {"data/*.npz", "data/*.md"} <= set(conf["tool"]["setuptools"]["package-data"]["factors"])
    res = resources.files("factors").joinpath("data", geoid.GRID_FILE)
    with resources.as_file(res) as path:
        assert path.stat().st_size < GRID_FILE_MAX_BYTES


def test_proj_grid_when_installed():
    try:
        n = geoid_undulation_m([269.779155, 12.5], [38.628155, 55.5], source="proj")
    except FileNotFoundError as exc:
        assert geoid.PROJ_GRID in str(exc)
        pytest.skip("PROJ's us_nga_egm96_15.tif is not installed")
    # PROJ's grid is NGA's text in float32: 1 mm (recomputation) + float32 rounding
    np.testing.assert_allclose(n, geoid_undulation_m([269.779155, 12.5], [38.628155, 55.5]), rtol=0, atol=ATOL_PROJ_M)


# ------------------------------------------------- vertical datums in the inputs
ATOL_PX = 1e-9            # the same GCPs in two datums: the same adjustment to rounding
ATOL_CONVERSION_M = 1e-9  # a height converted on reading vs converted by hand
QB_RPC = rpc_path("orthority_qb02_basic1b_geotiff_rpc.json")
QB_GCPS = rpc_path("orthority_qb02_basic1b_gcps.geojson")


def _qb_features():
    feats = json.loads(QB_GCPS.read_text())["features"]
    ll = np.array([f["geometry"]["coordinates"] for f in feats])
    return feats, ll


def _one_line_error(capsys):
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


def _refine(tmp_path, name, gcps, *extra):
    from estimation.cli import main

    out = tmp_path / name
    assert main(["refine", str(QB_RPC), "--gcps", str(gcps), "--method", "shift", "--no-priors",
                 "--out", str(out), *extra]) == 0
    rep = json.loads((out / "report.json").read_text())
    return rep, np.array([rep["parameters"][0][n]["value"] for n in ("a0_px", "b0_px")])


def test_refine_with_egm96_gcps_gives_the_ellipsoidal_model(tmp_path, capsys):
    """orthority's QuickBird GCPs, their heights turned into EGM96 heights by hand: refined
    with --vertical-datum egm96 they give the model of the original (ellipsoidal) file."""
    from factors import read_rpc

    feats, ll = _qb_features()
    H = ellipsoidal_to_orthometric(ll[:, 0], ll[:, 1], ll[:, 2])
    assert np.all(np.abs(ll[:, 2] - H) > 25.0)  # N is about +30 m near Cape Town: a real difference
    egm = json.loads(QB_GCPS.read_text())
    for f, Hi in zip(egm["features"], H):
        f["geometry"]["coordinates"][2] = float(Hi)
    (tmp_path / "egm96.geojson").write_text(json.dumps(egm))

    rep_h, a_h = _refine(tmp_path, "ell", QB_GCPS)
    rep_H, a_H = _refine(tmp_path, "egm", tmp_path / "egm96.geojson", "--vertical-datum", "egm96")
    np.testing.assert_allclose(a_H, a_h, rtol=0, atol=ATOL_PX)
    assert rep_H["gcp_rms_px_after"] == pytest.approx(rep_h["gcp_rms_px_after"], abs=ATOL_PX)
    assert rep_H["vertical_datum"]["input_heights"] == "egm96"
    assert rep_H["vertical_datum"]["points_by_datum"] == {"egm96": len(feats)}
    assert rep_H["vertical_datum"]["output_heights"] == "ellipsoid"
    assert rep_h["vertical_datum"]["input_heights"] == "ellipsoid" and "geoid" not in rep_h["vertical_datum"]
    m_h = read_rpc(rep_h["refined_models"][0]["file"])
    m_H = read_rpc(rep_H["refined_models"][0]["file"])
    c_h, r_h = m_h.project(ll[:, 0], ll[:, 1], ll[:, 2])
    c_H, r_H = m_H.project(ll[:, 0], ll[:, 1], ll[:, 2])
    np.testing.assert_allclose(np.r_[c_H, r_H], np.r_[c_h, r_h], rtol=0, atol=ATOL_PX)
    # read without the flag, the same file is 30 m off in height and refines to another bias
    _, a_wrong = _refine(tmp_path, "wrong", tmp_path / "egm96.geojson")
    assert np.max(np.abs(a_wrong - a_h)) > 1.0


def test_refine_csv_datum_column_per_point(tmp_path):
    """A CSV whose rows mix EGM96 and ellipsoidal heights (a `datum` column; empty cells
    take --vertical-datum) gives the model of the all-ellipsoidal file."""
    feats, ll = _qb_features()
    H = ellipsoidal_to_orthometric(ll[:, 0], ll[:, 1], ll[:, 2])
    cells = [("egm96", H[0]), ("ellipsoid", ll[1, 2]), ("", ll[2, 2]), ("EGM96", H[3]), ("ellipsoid", ll[4, 2])]
    lines = ["id,lon_deg,lat_deg,h_m,datum,col_px,row_px"]
    for f, (lon, lat, _), (datum, z) in zip(feats, ll, cells):
        col, row = f["properties"]["ji"]
        lines.append(f"{f['properties']['id']},{float(lon)!r},{float(lat)!r},{float(z)!r},{datum},{col!r},{row!r}")
    (tmp_path / "mixed.csv").write_text("\n".join(lines) + "\n")
    _, a_h = _refine(tmp_path, "ell", QB_GCPS)
    rep, a_mixed = _refine(tmp_path, "mixed", tmp_path / "mixed.csv")
    np.testing.assert_allclose(a_mixed, a_h, rtol=0, atol=ATOL_PX)
    assert rep["vertical_datum"]["input_heights"] == "mixed (per point)"
    assert rep["vertical_datum"]["points_by_datum"] == {"egm96": 2, "ellipsoid": 3}


def test_refine_python_api_with_converted_heights():
    """estimation.refine_compensation on heights converted with `to_ellipsoidal`."""
    from estimation.refinement import BlockObservations, BlockPoints, refine_compensation
    from factors import read_rpc

    feats, ll = _qb_features()
    ji = np.array([f["properties"]["ji"] for f in feats])
    n = len(ll)
    obs = BlockObservations(np.arange(n), np.zeros(n, int), ji[:, 0], ji[:, 1], np.ones(n))
    H = ellipsoidal_to_orthometric(ll[:, 0], ll[:, 1], ll[:, 2])
    h = to_ellipsoidal(ll[:, 0], ll[:, 1], H, "egm96")
    np.testing.assert_allclose(h, ll[:, 2], rtol=0, atol=ATOL_CONVERSION_M)
    res = []
    for z in (ll[:, 2], h):
        pts = BlockPoints(tuple(map(str, range(n))), ll[:, 0], ll[:, 1], z, np.array(["gcp"] * n, dtype=object),
                          np.zeros((n, 3, 3)))
        res.append(refine_compensation([read_rpc(QB_RPC)], pts, obs, form="shift", prior_sigmas_px=None).params_px)
    np.testing.assert_allclose(res[1], res[0], rtol=0, atol=ATOL_PX)


def test_refine_bad_datum_is_a_one_line_error(tmp_path, capsys):
    from estimation.cli import main

    args = ["refine", str(QB_RPC), "--gcps", str(QB_GCPS), "--out", str(tmp_path / "o")]
    assert main([*args, "--vertical-datum", "navd88"]) == 2
    err = _one_line_error(capsys)
    assert "`--vertical-datum` must be one of ellipsoid, egm96, got 'navd88'" in err
    assert not (tmp_path / "o").exists()
    (tmp_path / "g.csv").write_text("id,lon_deg,lat_deg,h_m,datum,col_px,row_px\na,24.4,-33.6,200,msl,1,2\n")
    assert main(["refine", str(QB_RPC), "--gcps", str(tmp_path / "g.csv"), "--out", str(tmp_path / "o")]) == 2
    err = _one_line_error(capsys)
    assert "g.csv: line 2: `datum` must be one of ellipsoid, egm96, got 'msl'" in err


def test_intersect_output_datum(tmp_path, capsys):
    from estimation.cli import main
    from factors import read_rpc
    from studies.scenes import rpc_scene

    tri = [str(rpc_path(f"s2p_phr1a_calanques{i}_RPC.XML")) for i in (1, 2, 3)]
    sc = rpc_scene([read_rpc(f) for f in tri], 3, np.random.default_rng(96))
    lines = ["point_id,image,col_px,row_px"] + [f"p{i},{m},{float(sc.col[i, m])!r},{float(sc.row[i, m])!r}"
                                                 for i in range(3) for m in range(3)]
    (tmp_path / "m.csv").write_text("\n".join(lines) + "\n")
    import csv

    args = ["intersect", *sum((["--rpc", f] for f in tri), []), "--csv", str(tmp_path / "m.csv")]
    out = tmp_path / "p.csv"
    assert main([*args, "--out", str(out), "--output-datum", "egm96"]) == 0
    assert "H_egm96_m above the EGM96 geoid" in capsys.readouterr().err

    rows = list(csv.DictReader(out.open()))
    lon, lat, h, H = (np.array([float(r[k]) for r in rows]) for k in ("lon_deg", "lat_deg", "h_m", "H_egm96_m"))
    np.testing.assert_allclose(h, sc.h_m, rtol=0, atol=1e-6)  # h_m stays ellipsoidal
    np.testing.assert_allclose(H, h - geoid_undulation_m(lon, lat), rtol=0, atol=ATOL_CONVERSION_M)
    gj = tmp_path / "p.geojson"
    assert main([*args, "--out", str(gj), "--output-datum", "egm96"]) == 0
    f0 = json.loads(gj.read_text())["features"][0]
    assert f0["geometry"]["coordinates"][2] == pytest.approx(h[0], abs=1e-9)  # RFC 7946: ellipsoidal
    assert f0["properties"]["H_egm96_m"] == pytest.approx(H[0], abs=1e-9)
    # the default adds no column
    assert main([*args, "--out", str(out), "--overwrite"]) == 0
    assert "H_egm96_m" not in out.read_text().splitlines()[0]
    capsys.readouterr()
    assert main([*args, "--output-datum", "msl"]) == 2
    assert "`--output-datum` must be one of ellipsoid, egm96, got 'msl'" in _one_line_error(capsys)


def test_block_file_vertical_datum(tmp_path):
    from estimation.triangulation import read_block

    lon, lat = 5.4, 43.2
    N = geoid_undulation_m(lon, lat)
    block = {
        "format": "sensorgraph-block/2", "vertical_datum": "egm96",
        "images": [{"id": "a", "sensor": "rpc", "model": str(rpc_path("s2p_phr1a_calanques1_RPC.XML"))}],
        "points": [
            {"id": "g1", "role": "gcp", "lon_deg": lon, "lat_deg": lat, "h_m": 100.0},
            {"id": "g2", "role": "gcp", "lon_deg": lon, "lat_deg": lat, "h_m": 100.0, "vertical_datum": "ellipsoid"},
            {"id": "c1", "role": "check", "lon_deg": lon, "lat_deg": lat, "h_m": 100.0, "vertical_datum": "EGM96"},
            {"id": "t1", "role": "tie"}],
        "observations": [{"point": p, "image": "a", "col_px": 10.0 + k, "row_px": 20.0}
                         for k, p in enumerate(("g1", "g2", "c1", "t1"))],
    }
    path = tmp_path / "b.json"
    path.write_text(json.dumps(block))
    h = read_block(path).points.h_m
    np.testing.assert_allclose(h[:3], [100.0 + N, 100.0, 100.0 + N], rtol=0, atol=ATOL_CONVERSION_M)
    assert np.isnan(h[3])
    block.pop("vertical_datum")  # default: ellipsoid
    path.write_text(json.dumps(block))
    np.testing.assert_allclose(read_block(path).points.h_m[:3], [100.0, 100.0, 100.0 + N], rtol=0,
                               atol=ATOL_CONVERSION_M)
    for where, bad in (("top", "navd88"), ("point", 5)):
        b = json.loads(json.dumps(block))
        (b if where == "top" else b["points"][0])["vertical_datum"] = bad
        path.write_text(json.dumps(b))
        with pytest.raises(ValueError, match=r"`vertical_datum` must be one of \('ellipsoid', 'egm96'\), got"):
            read_block(path)
