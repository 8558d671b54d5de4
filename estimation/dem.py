"""Positioning on a DEM (monoplotting) with uncertainty: one image, one terrain model.

A pixel of one image defines a ray, the curve of local points
``sensor.localize(col, row, h)`` over the ellipsoidal height h. Its ground
point is where the ray meets the terrain h = DEM(lon, lat): the first root,
from the sensor's side, of

.. math::

    f(h) = h_p(h) - \\mathrm{DEM}(\\lambda_p(h), \\varphi_p(h)),

with :math:`(\\lambda_p, \\varphi_p, h_p)` the geodetic coordinates of the
localised point (:math:`h_p = h` for an RPC; within millimetres for the
rigorous sensors, which localise on planes). Any `factors.sensors.Sensor`
works: RPC, frame, pushbroom, ephemeris, orbit.

The DEM (`DEM`, `read_dem`)
---------------------------
A raster of heights in any CRS pyproj knows (geographic or projected), read
from a GeoTIFF with rasterio, heights stored as metres above the WGS84
ellipsoid (an EGM96 DEM is converted node by node, h = H + N, with
`factors.geoid`). Heights between nodes are bilinear in the node-centred
raster coordinates (u, v) = (pixel - 0.5, line - 0.5) (GDAL's pixel/line,
pixel-corner based), with the 4 surrounding nodes :math:`H_{ij}` and
fractions :math:`f_u, f_v`:

.. math::

    H = (1 - f_v)[(1 - f_u) H_{00} + f_u H_{01}] + f_v[(1 - f_u) H_{10} + f_u H_{11}],

the interpolation of GDAL's ``RPC_DEM_INTERPOLATION=bilinear``. A point is
inside the raster between the outermost node centres; a node with non-zero
weight at nodata makes the sample nodata. The gradient (for slopes) chains
dH/d(u, v) with the inverse geotransform and d(x, y)/d(lon, lat) of the CRS
(central differences through pyproj for a projected or non-WGS84 CRS), then
metres per degree at the point: dh/dE, dh/dN in metres per metre of the
point's local east and north.

The ray-DEM intersection (`locate_on_dem`)
------------------------------------------
1. Scan: f at K equally spaced heights from `SCAN_MARGIN_M` (1 m, or 0.1 %
   of the DEM's relief if more) above the DEM's highest node down to as much
   below its lowest, all points and heights in one vectorised call (in
   batches of about a million samples); K so that the fastest ray moves at
   most `SCAN_CELLS_PER_STEP` DEM cells horizontally per step (between
   `SCAN_MIN_LEVELS` and `SCAN_MAX_LEVELS`), or from ``scan_step_m``.
2. Bracket the first sign change of f from above (f > 0 above the terrain).
   Every sign change between consecutive valid samples counts as a crossing.
   A local minimum of the sampled f above the first crossing is refined by a
   golden-section search: below 0 it hides two crossings (the first is then
   bracketed there), within ``graze_m`` above 0 the ray grazes the terrain.
3. Refine in the bracket by a safeguarded secant (Illinois regula falsi,
   bisection when the secant leaves the bracket) until the estimated height
   error |f / f'| is below ``tol_m`` (default 1e-4 m).

The covariance
--------------
Linearise the two conditions that define the point p (east, north, up in
the point's own ENU axes, metres) at the solution: the sensor sees p at the
measured pixel x, and p lies on the tangent plane of the DEM,

.. math::

    \\mathrm{project}(p; \\theta) = x,\\qquad U = \\mathrm{DEM}(E, N) + \\delta_H,

so that (implicit function theorem), with :math:`J = \\partial x / \\partial
p` (2 x 3, px/m), :math:`J_\\theta = \\partial x / \\partial \\theta` (2 x k)
and the terrain slopes :math:`s_E = \\partial h / \\partial E`, :math:`s_N =
\\partial h / \\partial N`,

.. math::

    A\\,\\delta p = \\begin{bmatrix} \\delta x - J_\\theta\\,\\delta\\theta \\\\ \\delta_H \\end{bmatrix},
    \\qquad A = \\begin{bmatrix} J \\\\ -s_E \\;\\; -s_N \\;\\; 1 \\end{bmatrix},

    \\Sigma_p = A^{-1} \\begin{bmatrix} \\Sigma_x + J_\\theta \\Sigma_\\theta J_\\theta^T & 0 \\\\
                                           0 & \\sigma_H^2 \\end{bmatrix} A^{-T}.

:math:`\\Sigma_x` is the pixel covariance, :math:`\\Sigma_\\theta` the sensor
parameters' covariance (``params_cov``, e.g. from an adjustment) and
:math:`\\sigma_H^2` the DEM's height variance at the point: with
``dem_error="surface"`` (default) the DEM's sigma is that of the interpolated
surface (errors correlated over several cells, as a DEM's stated vertical
accuracy usually is), :math:`\\sigma_H = \\sigma`; with ``"nodes"`` the nodes
err independently and :math:`\\sigma_H^2 = \\sigma^2 \\sum w_{ij}^2` with the
bilinear weights (a quarter of :math:`\\sigma^2` at a cell centre). The result
has rank 3 when :math:`\\sigma_H > 0` (rank 2 otherwise: the point is then
exactly on the DEM). A ray nearly parallel to the terrain makes A singular:
points whose ray meets the terrain at less than ``min_grazing_deg`` are
refused (status 6).

Left out of the covariance: the error of the DEM's slope (second order in
the DEM error times the displacement), the terrain's curvature within the
displacement, and the cross-covariances between points (sharing DEM nodes or
``params_cov``).

Validation (tests/test_dem.py): lon/lat within 1e-10 deg of GDAL's RPC
transformer with ``RPC_DEM`` (bilinear) for a Pleiades RPC on DEMs in
EPSG:4326 and UTM; within 1e-4 m of a brute-force ray march (RPC and frame
camera, rough terrain and a ridge); mean NEES within the 99.9 % chi-square
band over 3000 Monte Carlo samples (pixel noise, DEM nodes perturbed and
re-interpolated), flat and 30 degree terrain, RPC and frame camera.

Conventions: lon/lat degrees (WGS84), heights metres above the WGS84
ellipsoid, pixels (col, row) with (0, 0) the centre of the top-left pixel,
covariances in m^2 in the east/north/up axes at each point (as
`estimation.intersect`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from factors import LocalFrame, RPCModel, enu_rotation, metres_per_degree
from factors.sensors import Sensor, make_sensor

__all__ = [
    "DEM",
    "DEMSample",
    "DEMLocation",
    "DEM_DATUMS",
    "DEM_HEIGHT_LIMIT_M",
    "DEM_SAMPLE_STATUS",
    "LOCATE_STATUS",
    "DEFAULT_TOL_M",
    "DEFAULT_MIN_GRAZING_DEG",
    "GRAZE_FLOOR_M",
    "SCAN_CELLS_PER_STEP",
    "SCAN_MIN_LEVELS",
    "SCAN_MAX_LEVELS",
    "SCAN_MARGIN_M",
    "read_dem",
    "locate_on_dem",
]

DEM_DATUMS: tuple[str, ...] = ("ellipsoid", "egm96")
"""Vertical datums a DEM file may have: WGS84 ellipsoidal heights, or EGM96 orthometric heights."""

DEM_SAMPLE_STATUS: dict[int, str] = {
    0: "ok",
    1: "outside the DEM raster (beyond the outermost node centres)",
    2: "nodata (a node with non-zero interpolation weight is nodata)",
}
"""Meaning of `DEMSample.status`."""

LOCATE_STATUS: dict[int, str] = {
    0: "ok",
    1: "ray misses the DEM: never over the raster (or not localisable) within the DEM's height range",
    2: "ray leaves the DEM raster before it crosses the terrain",
    3: "ray lands on nodata",
    4: "ray crosses the terrain more than once: the first crossing from the sensor is reported",
    5: "not converged",
    6: "ray grazes the terrain (tangent to it, or passing within `graze_m` of it before the crossing)",
}
"""Meaning of `DEMLocation.status`. Status 4 points carry a position and a covariance (the first crossing);
every other non-zero status has NaN position and covariance."""

DEFAULT_TOL_M = 1e-4
"""Default convergence tolerance of the ray-DEM intersection: estimated height error, metres."""

DEFAULT_MIN_GRAZING_DEG = 1.0
"""Default smallest angle between the ray and the terrain's tangent plane, degrees (below: status 6)."""

GRAZE_FLOOR_M = 1e-3
"""Smallest near-miss distance counted as grazing, metres (the default ``graze_m`` is max(3 sigma_H, this))."""

SCAN_CELLS_PER_STEP = 0.5
"""Horizontal travel of the ray per scan step, in DEM cells."""

SCAN_MIN_LEVELS = 16
"""Fewest heights of the scan."""

SCAN_MAX_LEVELS = 4096
"""Most heights of the scan."""

SCAN_MARGIN_M = 1.0
"""The scan starts this far above the DEM's highest node and ends this far below its lowest, metres."""

_SCAN_BATCH = 1_000_000  # samples per vectorised scan call (memory bound: a few hundred MB)
_GOLDEN_ITERATIONS = 40  # golden-section steps: the interval shrinks to 1e-8 of the scan step
_FD_DEG = 1e-5  # central-difference step of the CRS Jacobian, degrees (about 1 m)
_CODE_SENSOR = 3  # scan sample code: the sensor could not localise at that height


# ====================================================================== the DEM
@dataclass(frozen=True)
class DEMSample:
    """Heights interpolated in a DEM at N points.

    Attributes
    ----------
    h_m : (N,) ndarray
        Metres above the WGS84 ellipsoid; NaN where ``status != 0``.
    status : (N,) ndarray of int
        `DEM_SAMPLE_STATUS` codes: 0 ok, 1 outside the raster, 2 nodata.
    weights_sq : (N,) ndarray
        Sum of the squared bilinear weights, in [1/4, 1]: the interpolated
        height's variance is ``sigma**2 * weights_sq`` when the nodes err
        independently with ``sigma``.
    grad_en : (N, 2) ndarray or None
        (dh/dE, dh/dN), metres per metre of the point's local east and north
        (when asked).
    grad_lonlat : (N, 2) ndarray or None
        (dh/dlon, dh/dlat), metres per degree (when asked).
    """

    h_m: np.ndarray
    status: np.ndarray
    weights_sq: np.ndarray
    grad_en: np.ndarray | None = None
    grad_lonlat: np.ndarray | None = None

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool, status == 0."""
        return self.status == 0

    @property
    def slope_deg(self) -> np.ndarray:
        """(N,) terrain slope, degrees (needs ``grad_en``)."""
        if self.grad_en is None:
            raise ValueError("the sample has no gradient: interpolate with gradient=True")
        return np.degrees(np.arctan(np.hypot(self.grad_en[:, 0], self.grad_en[:, 1])))


def _horizontal_crs(crs):
    """The pyproj CRS of ``crs`` (any pyproj input) and its horizontal part."""
    from pyproj import CRS

    c = CRS.from_user_input(crs)
    if c.is_compound:
        horiz = c.sub_crs_list[0]
    elif c.is_vertical:
        raise ValueError(f"`crs` must have a horizontal part, got the vertical CRS {c.name!r}")
    else:
        horiz = c.to_2d() if len(c.axis_info) == 3 else c
    return c, horiz


def _crs_datum(c) -> str | None:
    """The vertical datum a pyproj CRS declares: "ellipsoid", "egm96", None (none declared); ValueError
    for a vertical CRS that is neither."""
    if c.is_compound:
        vert = c.sub_crs_list[1]
        name = f"{vert.name} / {vert.datum.name if vert.datum is not None else ''}"
        if vert.to_epsg() == 5773 or "EGM96" in name.upper().replace(" ", ""):
            return "egm96"
        raise ValueError(f"vertical CRS {vert.name!r} is not supported; heights must be above the WGS84 ellipsoid "
                         "or the EGM96 geoid (convert the DEM first, e.g. with gdalwarp)")
    if c.is_geographic and len(c.axis_info) == 3:
        return "ellipsoid"  # a 3-D geographic CRS (EPSG:4979): ellipsoidal heights
    return None


def _undulation_hook(lon_deg, lat_deg) -> np.ndarray:
    """EGM96 geoid undulations N (metres) at nodes: the hook to `factors.geoid`."""
    try:
        from factors.geoid import geoid_undulation_m
    except ImportError as exc:  # pragma: no cover - the module is part of the package
        raise RuntimeError("a DEM in EGM96 heights needs `factors.geoid.geoid_undulation_m` (h = H + N), which is "
                           f"not available ({exc}); convert the DEM to ellipsoidal heights first") from exc
    return np.asarray(geoid_undulation_m(lon_deg, lat_deg), dtype=float)


DEM_HEIGHT_LIMIT_M = 12_000.0
"""Heights beyond +-12 km are not the Earth's surface (Everest 8.8 km, the Dead Sea -0.4 km,
the geoid within -106..85 m): a node there is an undeclared fill value (-32768, 1e30, -3.4e38)."""


@dataclass(frozen=True, eq=False)
class DEM:
    """A raster of terrain heights above the WGS84 ellipsoid.

    Build with `read_dem` (a GeoTIFF) or `DEM.from_array` (any datum);
    direct construction takes ellipsoidal heights.

    Parameters
    ----------
    heights_m : (R, C) array_like
        Node heights, metres above the WGS84 ellipsoid; NaN = nodata. Row 0
        is the first raster line. At least 2 x 2 nodes and one valid.
    transform : 6 floats or affine.Affine
        The raster's affine geotransform in rasterio's order (a, b, c, d, e,
        f): x = a * pixel + b * line + c, y = d * pixel + e * line + f, with
        (pixel, line) GDAL's pixel-corner coordinates (node (i, j) is at
        pixel j + 0.5, line i + 0.5) and (x, y) in ``crs`` units (easting,
        northing or lon, lat degrees).
    crs : str or pyproj-compatible
        The raster's CRS (WKT, "EPSG:32631", ...); a compound CRS's
        horizontal part is used.
    source_datum : {"ellipsoid", "egm96"}
        The datum of the heights as they were read (informational: the
        stored heights are ellipsoidal).
    sigma_m : float or None
        Vertical standard deviation of the DEM, metres (None: unknown).
    path : str or None
        The file it was read from.
    """

    heights_m: np.ndarray
    transform: tuple
    crs: str
    source_datum: str = "ellipsoid"
    sigma_m: float | None = None
    path: str | None = None

    def __post_init__(self):
        H = np.array(self.heights_m, dtype=float)
        if H.ndim != 2 or H.shape[0] < 2 or H.shape[1] < 2:
            raise ValueError(f"`heights_m` must be a 2-D raster of at least 2 x 2 nodes, got shape {H.shape}")
        if np.isinf(H).any():
            raise ValueError("the DEM's heights must be finite or nodata, got infinite values")
        if not np.isfinite(H).any():
            raise ValueError("the DEM has no valid height (every node is nodata)")
        with np.errstate(invalid="ignore"):
            off = np.argwhere(np.abs(H) > DEM_HEIGHT_LIMIT_M)
        if off.size:
            r, c = off[0]
            raise ValueError(f"{self.path or 'the DEM'}: {len(off)} node(s) with heights beyond +-{DEM_HEIGHT_LIMIT_M:g} m, "
                             f"e.g. {H[r, c]:g} m at row {r}, column {c}: an undeclared nodata value? ("
                             + ("declare it in the file: gdal_edit.py -a_nodata VALUE FILE)" if self.path else
                                "give it as `nodata` to DEM.from_array)"))
        H.setflags(write=False)
        object.__setattr__(self, "heights_m", H)
        t = tuple(float(v) for v in tuple(self.transform)[:6])
        if len(t) != 6 or not all(np.isfinite(t)):
            raise ValueError(f"`transform` must be 6 finite numbers (a, b, c, d, e, f), got {self.transform!r}")
        if abs(t[0] * t[4] - t[1] * t[3]) == 0.0:
            raise ValueError(f"`transform` {t} is singular")
        object.__setattr__(self, "transform", t)
        c, _ = _horizontal_crs(self.crs)  # ValueError for nonsense
        object.__setattr__(self, "crs", c.to_wkt())
        if self.source_datum not in DEM_DATUMS:
            raise ValueError(f"`source_datum` must be one of {DEM_DATUMS}, got {self.source_datum!r}")
        if self.sigma_m is not None:
            s = float(self.sigma_m)
            if not (s >= 0 and np.isfinite(s)):
                raise ValueError(f"`sigma_m` must be a non-negative number of metres, got {self.sigma_m!r}")
            object.__setattr__(self, "sigma_m", s)

    # ---------------------------------------------------------------- building
    @classmethod
    def from_array(cls, heights, transform, crs, *, datum: str = "ellipsoid", nodata=None, sigma_m=None,
                   path=None) -> DEM:
        """A DEM from node heights in ``datum``.

        Parameters
        ----------
        heights : (R, C) array_like
            Node heights, metres above ``datum``.
        transform, crs
            As the class parameters.
        datum : {"ellipsoid", "egm96"}
            "egm96": orthometric heights H, converted at each node to h = H + N
            with the EGM96 undulation N (`factors.geoid`).
        nodata : float, optional
            Value marking missing nodes (NaN always does).
        sigma_m : float, optional
            Vertical standard deviation, metres.
        """
        if datum not in DEM_DATUMS:
            raise ValueError(f"`datum` must be one of {DEM_DATUMS}, got {datum!r}")
        H = np.array(heights, dtype=float)
        if nodata is not None and np.isfinite(nodata):
            H[H == float(nodata)] = np.nan
        if datum == "egm96":
            dem = cls(np.where(np.isfinite(H), H, np.nan), transform, crs, "ellipsoid", sigma_m, path)
            lon, lat = dem.node_lonlat()
            H = H + _undulation_hook(lon, lat)
        return cls(H, transform, crs, datum, sigma_m, path)

    # ---------------------------------------------------------------- geometry
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of nodes."""
        return self.heights_m.shape

    @cached_property
    def h_min_m(self) -> float:
        """Lowest valid node height, metres above the ellipsoid."""
        return float(np.nanmin(self.heights_m))

    @cached_property
    def h_max_m(self) -> float:
        """Highest valid node height, metres above the ellipsoid."""
        return float(np.nanmax(self.heights_m))

    @cached_property
    def _crs_pair(self):
        return _horizontal_crs(self.crs)

    @cached_property
    def _is_wgs84_lonlat(self) -> bool:
        from pyproj import CRS

        return self._crs_pair[1].equals(CRS("EPSG:4326"), ignore_axis_order=True)

    @cached_property
    def _to_crs(self):
        from pyproj import Transformer

        return Transformer.from_crs("EPSG:4326", self._crs_pair[1], always_xy=True)

    @cached_property
    def _from_crs(self):
        from pyproj import Transformer

        return Transformer.from_crs(self._crs_pair[1], "EPSG:4326", always_xy=True)

    @cached_property
    def _inv_linear(self) -> np.ndarray:
        a, b, _, d, e, _ = self.transform
        return np.linalg.inv(np.array([[a, b], [d, e]]))

    def lonlat_to_xy(self, lon_deg, lat_deg) -> tuple[np.ndarray, np.ndarray]:
        """(lon, lat) degrees (WGS84) -> (x, y) in the DEM's CRS units."""
        lon = np.asarray(lon_deg, dtype=float)
        lat = np.asarray(lat_deg, dtype=float)
        if self._is_wgs84_lonlat:
            return lon.copy(), lat.copy()
        x, y = self._to_crs.transform(lon, lat)
        return np.asarray(x, dtype=float), np.asarray(y, dtype=float)

    def xy_to_raster(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) CRS units -> node-centred raster coordinates (u, v) = (pixel - 0.5, line - 0.5):
        node (i, j) is at (u, v) = (j, i)."""
        _, _, c, _, _, f = self.transform
        Ai = self._inv_linear
        dx, dy = np.asarray(x, float) - c, np.asarray(y, float) - f
        return Ai[0, 0] * dx + Ai[0, 1] * dy - 0.5, Ai[1, 0] * dx + Ai[1, 1] * dy - 0.5

    def node_lonlat(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, C) longitudes and latitudes of the nodes, degrees (WGS84)."""
        R, C = self.shape
        jj, ii = np.meshgrid(np.arange(C) + 0.5, np.arange(R) + 0.5)
        a, b, c, d, e, f = self.transform
        x, y = a * jj + b * ii + c, d * jj + e * ii + f
        if self._is_wgs84_lonlat:
            return x, y
        lon, lat = self._from_crs.transform(x, y)
        return np.asarray(lon, float), np.asarray(lat, float)

    @cached_property
    def cell_size_m(self) -> float:
        """The smaller side of a raster cell on the ground, metres (approximate: at the raster's centre)."""
        a, b, _, d, e, _ = self.transform
        pc = self._crs_pair[1]
        if pc.is_geographic:
            R, C = self.shape
            _, lat = self.node_lonlat()
            sx, sy = metres_per_degree(float(lat[R // 2, C // 2]))
        else:
            sx = sy = pc.axis_info[0].unit_conversion_factor if pc.axis_info else 1.0
        return float(min(np.hypot(a * sx, d * sy), np.hypot(b * sx, e * sy)))

    # ---------------------------------------------------------------- sampling
    def interpolate(self, lon_deg, lat_deg, *, gradient: bool = False) -> DEMSample:
        """Bilinear heights (and gradients) at points.

        Parameters
        ----------
        lon_deg, lat_deg : array_like
            Degrees (WGS84); broadcast together to N points (flattened).
        gradient : bool
            Also return the gradient (dh/dE, dh/dN) m/m and (dh/dlon, dh/dlat)
            m/deg.

        Returns
        -------
        DEMSample
            Heights in metres above the WGS84 ellipsoid; status 1 outside the
            raster (beyond the outermost node centres, or a non-finite
            input), 2 on nodata; NaN heights and gradients there.
        """
        lon, lat = (np.asarray(a, dtype=float).reshape(-1) for a in np.broadcast_arrays(lon_deg, lat_deg))
        x, y = self.lonlat_to_xy(lon, lat)
        u, v = self.xy_to_raster(x, y)
        H = self.heights_m
        R, C = H.shape
        n = lon.size
        status = np.ones(n, np.int64)
        h = np.full(n, np.nan)
        wsq = np.full(n, np.nan)
        inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= C - 1) & (v >= 0) & (v <= R - 1)
        idx = np.flatnonzero(inside)
        gu = gv = None
        if idx.size:
            ui, vi = u[idx], v[idx]
            j0 = np.minimum(np.floor(ui).astype(np.intp), C - 2)
            i0 = np.minimum(np.floor(vi).astype(np.intp), R - 2)
            fu, fv = ui - j0, vi - i0
            nodes = (H[i0, j0], H[i0, j0 + 1], H[i0 + 1, j0], H[i0 + 1, j0 + 1])
            w = ((1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv)
            nod = np.zeros(idx.size, bool)
            acc = np.zeros(idx.size)
            for Hn, wn in zip(nodes, w):
                use = wn > 0
                nod |= use & np.isnan(Hn)
                acc += np.where(use, wn * np.where(np.isnan(Hn), 0.0, Hn), 0.0)
            st = np.where(nod, 2, 0)
            status[idx] = st
            good = st == 0
            h[idx[good]] = acc[good]
            wsq[idx[good]] = sum(wn[good] ** 2 for wn in w)
            if gradient:
                H00, H01, H10, H11 = nodes
                gu = np.full(n, np.nan)
                gv = np.full(n, np.nan)
                gu[idx] = (1 - fv) * (H01 - H00) + fv * (H11 - H10)
                gv[idx] = (1 - fu) * (H10 - H00) + fu * (H11 - H01)
                gu[idx[~good]] = np.nan
                gv[idx[~good]] = np.nan
        if not gradient:
            return DEMSample(h, status, wsq)
        if gu is None:
            return DEMSample(h, status, wsq, np.full((n, 2), np.nan), np.full((n, 2), np.nan))
        # d h / d(x, y) = d h / d(u, v) @ d(u, v) / d(x, y)
        Ai = self._inv_linear
        gx = gu * Ai[0, 0] + gv * Ai[1, 0]
        gy = gu * Ai[0, 1] + gv * Ai[1, 1]
        # d(x, y) / d(lon, lat): identity for WGS84 lon/lat, else central differences through the CRS
        if self._is_wgs84_lonlat:
            g_lon, g_lat = gx, gy
        else:
            g_lon = np.full(n, np.nan)
            g_lat = np.full(n, np.nan)
            ok = np.flatnonzero(status == 0)
            if ok.size:
                lo, la = lon[ok], lat[ok]
                d = _FD_DEG
                xe, ye = self.lonlat_to_xy(np.r_[lo + d, lo - d, lo, lo], np.r_[la, la, la + d, la - d])
                m = ok.size
                dx_dlon = (xe[:m] - xe[m:2 * m]) / (2 * d)
                dy_dlon = (ye[:m] - ye[m:2 * m]) / (2 * d)
                dx_dlat = (xe[2 * m:3 * m] - xe[3 * m:]) / (2 * d)
                dy_dlat = (ye[2 * m:3 * m] - ye[3 * m:]) / (2 * d)
                g_lon[ok] = gx[ok] * dx_dlon + gy[ok] * dy_dlon
                g_lat[ok] = gx[ok] * dx_dlat + gy[ok] * dy_dlat
        g_ll = np.column_stack([g_lon, g_lat])
        g_en = np.full((n, 2), np.nan)
        ok = np.flatnonzero(status == 0)
        if ok.size:
            m_lon, m_lat = metres_per_degree(lat[ok], h[ok])
            g_en[ok, 0] = g_lon[ok] / m_lon
            g_en[ok, 1] = g_lat[ok] / m_lat
        return DEMSample(h, status, wsq, g_en, g_ll)


def read_dem(path, *, datum: str | None = None, sigma_m: float | None = None, band: int = 1) -> DEM:
    """Read a DEM raster (GeoTIFF or anything GDAL reads) with rasterio.

    Parameters
    ----------
    path : str or Path
        The raster file. Its CRS may be geographic or projected (any CRS
        pyproj knows); heights in metres.
    datum : {"ellipsoid", "egm96"} or None
        Vertical datum of the file's heights. None (default): the file's
        vertical CRS if it declares one (a compound CRS with EGM96 height,
        EPSG:5773, or a 3-D geographic CRS), else the WGS84 ellipsoid.
        Giving a datum that contradicts the file's declaration is an error.
        EGM96 heights are converted node by node to ellipsoidal heights with
        `factors.geoid`.
    sigma_m : float, optional
        The DEM's vertical standard deviation, metres (kept in `DEM.sigma_m`
        as the default of `locate_on_dem`'s ``dem_sigma_m``).
    band : int
        1-based band of the heights.

    Returns
    -------
    DEM

    Raises
    ------
    ImportError
        Without rasterio.
    OSError
        If the file cannot be opened (rasterio's ``RasterioIOError``).
    ValueError
        No CRS, an unsupported vertical CRS, a datum conflict, a bad band or
        sigma.
    """
    try:
        import rasterio
    except ImportError as exc:  # pragma: no cover - rasterio is an extra
        raise ImportError("reading a DEM needs rasterio: pip install 'sensorgraph[dem]' (or rasterio)") from exc
    if datum is not None and datum not in DEM_DATUMS:
        raise ValueError(f"`datum` must be one of {DEM_DATUMS} or None, got {datum!r}")
    with rasterio.open(path) as src:
        if not 1 <= int(band) <= src.count:
            raise ValueError(f"`band` must be in 1..{src.count} for {path}, got {band}")
        if src.crs is None:
            raise ValueError(f"{path}: the raster has no CRS; a DEM needs one (geographic or projected)")
        arr = src.read(int(band), masked=True).astype(float)
        heights = np.ma.filled(arr, np.nan)
        transform = tuple(src.transform)[:6]
        wkt = src.crs.to_wkt()
    from pyproj import CRS

    declared = _crs_datum(CRS.from_wkt(wkt))
    if datum is None:
        datum = declared or "ellipsoid"
    elif declared is not None and declared != datum:
        raise ValueError(f"`datum`={datum!r} contradicts {path}'s vertical CRS ({declared}); "
                         "drop `datum` to use the file's")
    return DEM.from_array(heights, transform, wkt, datum=datum, sigma_m=sigma_m, path=str(path))


# ====================================================================== locating
@dataclass(frozen=True)
class DEMLocation:
    """Ground points of single-image pixels on a DEM, with covariances.

    Attributes
    ----------
    lon_deg, lat_deg, h_m : (N,) ndarray
        Degrees (WGS84), metres above the WGS84 ellipsoid; NaN unless status
        is 0 or 4.
    cov_enu_m2 : (N, 3, 3) ndarray
        Covariance in m^2, rows and columns east, north, up at each point
        (see the module docstring); NaN unless status is 0 or 4.
    status : (N,) ndarray of int
        `LOCATE_STATUS` codes: 0 ok, 1 misses the DEM, 2 leaves the raster,
        3 nodata, 4 several crossings (first reported), 5 not converged, 6
        grazing.
    iterations : (N,) ndarray of int
        Secant iterations of the refinement.
    n_crossings : (N,) ndarray of int
        Crossings of the terrain found along the ray within the DEM's height
        range.
    slope_deg : (N,) ndarray
        Terrain slope at the point, degrees.
    grazing_deg : (N,) ndarray
        Angle between the ray and the terrain's tangent plane, degrees (90 =
        the ray along the terrain's normal).
    frame : str
        Description of the covariance axes.
    """

    lon_deg: np.ndarray
    lat_deg: np.ndarray
    h_m: np.ndarray
    cov_enu_m2: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    n_crossings: np.ndarray
    slope_deg: np.ndarray
    grazing_deg: np.ndarray
    frame: str = "east, north, up at each point (m, m^2)"

    @property
    def sigma_enu_m(self) -> np.ndarray:
        """(N, 3) standard deviations along east, north, up, metres."""
        return np.sqrt(np.diagonal(self.cov_enu_m2, axis1=-2, axis2=-1))

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool, status == 0."""
        return self.status == 0

    @property
    def located(self) -> np.ndarray:
        """(N,) bool: a point is given (status 0, or 4 = the first of several crossings)."""
        return (self.status == 0) | (self.status == 4)


class _Ray:
    """f(h) along the rays of pixels (col, row): vectorised evaluation at (point index, height) pairs."""

    def __init__(self, sensor, dem: DEM, col, row):
        self.sensor, self.dem, self.col, self.row = sensor, dem, col, row

    def __call__(self, idx, h):
        """f, code (0 valid, 1 outside, 2 nodata, 3 sensor failure), p (n, 3), lon, lat, weights_sq."""
        idx = np.asarray(idx).reshape(-1)
        h = np.asarray(h, dtype=float).reshape(-1)
        n = h.size
        f = np.full(n, np.nan)
        code = np.full(n, _CODE_SENSOR, np.int64)
        lon = np.full(n, np.nan)
        lat = np.full(n, np.nan)
        wsq = np.full(n, np.nan)
        p, st = self.sensor.localize(self.col[idx], self.row[idx], h)
        ok = np.flatnonzero((np.asarray(st) == 0) & np.isfinite(p).all(axis=1))
        if ok.size:
            lo, la, hh = self.sensor.frame.enu2geodetic(p[ok])
            s = self.dem.interpolate(lo, la)
            code[ok] = s.status
            f[ok] = hh - s.h_m
            lon[ok], lat[ok], wsq[ok] = lo, la, s.weights_sq
        return f, code, p, lon, lat, wsq


def _pixel_covariance(n, sigma_px, cov_px2) -> np.ndarray:
    if cov_px2 is not None:
        if sigma_px is not None:
            raise ValueError("give `sigma_px` or `cov_px2`, not both")
        C = np.array(cov_px2, dtype=float)
        if C.shape not in ((2, 2), (n, 2, 2)):
            raise ValueError(f"`cov_px2` must have shape (2, 2) or ({n}, 2, 2), got {C.shape}")
        C = np.broadcast_to(C, (n, 2, 2))
        det = C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] * C[:, 1, 0]
        good = np.isfinite(C).all(axis=(1, 2)) & (C[:, 0, 0] > 0) & (det > 0) & np.isclose(C[:, 0, 1], C[:, 1, 0])
        if not good.all():
            raise ValueError("`cov_px2` must be symmetric positive definite (px^2) for every point")
        return np.array(C)
    s = np.array(1.0 if sigma_px is None else sigma_px, dtype=float)
    if s.ndim > 1 or (s.ndim == 1 and s.shape != (n,)):
        raise ValueError(f"`sigma_px` must be a number or have shape ({n},), got {s.shape}")
    s = np.broadcast_to(s, (n,))
    if not np.all((s > 0) & np.isfinite(s)):
        raise ValueError("`sigma_px` must be positive and finite, pixels")
    C = np.zeros((n, 2, 2))
    C[:, 0, 0] = C[:, 1, 1] = s**2
    return C


def _params_covariance(sensor, params_cov):
    if params_cov is None:
        return None
    k = len(sensor.params)
    S = np.array(params_cov, dtype=float)
    if S.shape != (k, k):
        raise ValueError(f"`params_cov` must be ({k}, {k}) for the {k} parameters {tuple(sensor.param_names)} of "
                         f"this {sensor.kind} sensor, got {S.shape}")
    if k == 0:
        return S
    scale = max(float(np.abs(S).max()), 1e-300) if np.isfinite(S).all() else np.nan
    if not np.isfinite(scale) or not np.allclose(S, S.T, rtol=1e-9, atol=1e-12 * scale):
        raise ValueError("`params_cov` must be finite and symmetric")
    if np.linalg.eigvalsh(0.5 * (S + S.T)).min() < -1e-9 * scale:
        raise ValueError("`params_cov` must be positive semi-definite")
    return 0.5 * (S + S.T)


def _golden_min(ray, pts, a, b, iters):
    """Minimise f over [a, b] (a < b) for each (point pts[i]) by golden-section search; returns (h, f_min)."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = a.copy(), b.copy()

    def fval(h):
        f, code, *_ = ray(pts, h)
        return np.where(code == 0, f, np.inf)

    c = b - g * (b - a)
    d = a + g * (b - a)
    fc, fd = fval(c), fval(d)
    for _ in range(iters):
        left = fc < fd
        b = np.where(left, d, b)
        a = np.where(left, a, c)
        # the kept interior point
        c_new = np.where(left, b - g * (b - a), d)
        d_new = np.where(left, c, a + g * (b - a))
        fc_new = np.where(left, np.nan, fd)
        fd_new = np.where(left, fc, np.nan)
        ev = np.where(left, c_new, d_new)
        fe = fval(ev)
        fc = np.where(left, fe, fc_new)
        fd = np.where(left, fd_new, fe)
        c, d = c_new, d_new
    h = np.where(fc < fd, c, d)
    return h, np.minimum(fc, fd)


def _scan(ray, idx, levels, graze_m):
    """Scan f over ``levels`` (K,) descending for the points ``idx``; returns per point the bracket
    (h_lo, f_lo, h_hi, f_hi) of the first crossing (NaN if none), a pre-status and the crossing count."""
    n, K = idx.size, levels.size
    pts = np.repeat(idx, K)
    f, code, *_ = ray(pts, np.tile(levels, n))
    f = f.reshape(n, K)
    code = code.reshape(n, K)
    valid = code == 0
    below = valid & (f <= 0)
    has = below.any(axis=1)
    kc = np.where(has, np.argmax(below, axis=1), K)
    rows = np.arange(n)
    status = np.zeros(n, np.int64)
    h_lo = np.full(n, np.nan)
    f_lo = np.full(n, np.nan)
    h_hi = np.full(n, np.nan)
    f_hi = np.full(n, np.nan)
    # a crossing whose sample above is valid: bracketed; else the terrain there is unknown
    prev = np.where(has & (kc > 0), code[rows, np.maximum(kc - 1, 0)], -1)
    br = has & (prev == 0)
    h_lo[br], f_lo[br] = levels[kc[br]], f[br, kc[br]]
    h_hi[br], f_hi[br] = levels[kc[br] - 1], f[br, kc[br] - 1]
    status[has & (prev == 1)] = 2
    status[has & (prev == 2)] = 3
    status[has & ((prev == _CODE_SENSOR) | (prev == -1))] = 1
    # no crossing: never over the raster (1), into nodata (3), or out of the raster (2)
    none = ~has
    ever = valid.any(axis=1)
    any_nod = (code == 2).any(axis=1)
    last_valid = np.where(ever, K - 1 - np.argmax(valid[:, ::-1], axis=1), -1)
    after = np.arange(K)[None, :] > last_valid[:, None]
    nod_after = ((code == 2) & after).any(axis=1)
    status[none & ever & nod_after] = 3
    status[none & ever & ~nod_after] = 2
    status[none & ~ever & any_nod] = 3
    status[none & ~ever & ~any_nod] = 1
    # visible crossings: sign changes between consecutive valid samples
    both = valid[:, 1:] & valid[:, :-1]
    n_cross = (both & ((f[:, 1:] > 0) != (f[:, :-1] > 0))).sum(axis=1)
    # local minima of f above the first crossing: hidden crossing pairs or grazing
    if K >= 3:
        fm, f0, fp = f[:, :-2], f[:, 1:-1], f[:, 2:]
        trip = valid[:, :-2] & valid[:, 1:-1] & valid[:, 2:]
        k = np.arange(1, K - 1)[None, :]
        depth = np.maximum(fm - f0, fp - f0)
        dip = trip & (f0 > 0) & (f0 <= fm) & (f0 <= fp) & (k < kc[:, None]) & (f0 <= graze_m + depth)
        ci, ck = np.nonzero(dip)
        if ci.size:
            ck = ck + 1
            hm, fmin = _golden_min(ray, idx[ci], levels[ck + 1], levels[ck - 1], _GOLDEN_ITERATIONS)
            np.add.at(n_cross, ci, 2 * (fmin <= 0))
            hit = fmin <= graze_m
            if hit.any():
                # the highest such dip of each point decides (ci, ck are in row-major order)
                first = np.unique(ci[hit], return_index=True)[1]
                sel = np.flatnonzero(hit)[first]
                for_pt = ci[sel]
                cross = fmin[sel] <= 0
                pc, sc = for_pt[cross], sel[cross]
                status[pc] = 0
                h_lo[pc], f_lo[pc] = hm[sc], fmin[sc]
                h_hi[pc], f_hi[pc] = levels[ck[sc] - 1], f[pc, ck[sc] - 1]
                pg = for_pt[~cross]
                status[pg] = 6
                h_lo[pg] = h_hi[pg] = np.nan
    return h_lo, f_lo, h_hi, f_hi, status, n_cross


def _refine(ray, idx, lo, f_lo, hi, f_hi, tol_m, max_iter):
    """Illinois regula falsi in [lo, hi] (f(lo) <= 0 < f(hi)); bisection when the secant leaves the bracket.
    Returns h, p (n, 3), iterations, converged, failure code (0, or the scan code of an invalid sample)."""
    n = idx.size
    a, fa = lo.copy(), f_lo.copy()  # f <= 0 side
    b, fb = hi.copy(), f_hi.copy()  # f > 0 side
    ta, tb = fa.copy(), fb.copy()  # true f at the ends (fa, fb carry the Illinois halvings)
    last = np.zeros(n, np.int64)  # +1: b replaced last, -1: a replaced last
    h = np.full(n, np.nan)
    p = np.full((n, 3), np.nan)
    iters = np.zeros(n, np.int64)
    conv = np.zeros(n, bool)
    fail = np.zeros(n, np.int64)
    active = np.ones(n, bool)
    # an end already on the terrain
    exact = fa == 0
    for _ in range(int(max_iter)):
        act = np.flatnonzero(active)
        if not act.size:
            break
        A, B, FA, FB = a[act], b[act], fa[act], fb[act]
        x = B - FB * (B - A) / (FB - FA)
        lo_, hi_ = np.minimum(A, B), np.maximum(A, B)
        bis = ~np.isfinite(x) | (x <= lo_) | (x >= hi_)
        x = np.where(bis, 0.5 * (A + B), x)
        x = np.where(exact[act], A, x)
        fx, code, px, *_ = ray(idx[act], x)
        iters[act] += 1
        h[act] = x
        p[act] = px
        bad = code != 0
        fail[act[bad]] = code[bad]
        active[act[bad]] = False
        g = ~bad
        ag, xg, fg = act[g], x[g], fx[g]
        pos = fg > 0
        # the new point replaces the end of its sign; Illinois: an end kept twice in a row has its f halved
        ib = ag[pos]
        fa[ib[last[ib] == 1]] *= 0.5
        b[ib], fb[ib], tb[ib], last[ib] = xg[pos], fg[pos], fg[pos], 1
        ia = ag[~pos]
        fb[ia[last[ia] == -1]] *= 0.5
        a[ia], fa[ia], ta[ia], last[ia] = xg[~pos], fg[~pos], fg[~pos], -1
        # error estimate |f / f'| with f' the secant over the new bracket (true values, > 0)
        width = b[ag] - a[ag]
        slope = (tb[ag] - ta[ag]) / width
        done = (fg == 0) | (np.abs(fg) <= tol_m * slope) | (np.abs(width) <= tol_m) | exact[ag]
        conv[ag[done]] = True
        active[ag[done]] = False
    return h, p, iters, conv, fail


def locate_on_dem(
    sensor,
    col,
    row,
    dem: DEM,
    *,
    sigma_px=None,
    cov_px2=None,
    dem_sigma_m: float | None = None,
    dem_error: str = "surface",
    params_cov=None,
    tol_m: float = DEFAULT_TOL_M,
    max_iter: int = 60,
    scan_step_m: float | None = None,
    min_grazing_deg: float = DEFAULT_MIN_GRAZING_DEG,
    graze_m: float | None = None,
) -> DEMLocation:
    """Ground points of pixels of one image on a DEM, with their covariances.

    Parameters
    ----------
    sensor : Sensor or RPCModel
        The image's model (any `factors.sensors.Sensor`); an `RPCModel` is
        wrapped in an `RPCSensor` in the frame of its ground offsets.
    col, row : array_like
        Pixels, (0, 0) = centre of the top-left pixel; broadcast to N points.
    dem : DEM
        The terrain (`read_dem`).
    sigma_px : float or (N,) array_like, optional
        Standard deviation of each pixel coordinate, pixels (default 1).
    cov_px2 : (2, 2) or (N, 2, 2) array_like, optional
        Full (col, row) covariance, px^2, instead of ``sigma_px``.
    dem_sigma_m : float, optional
        The DEM's vertical standard deviation, metres (default: ``dem.sigma_m``;
        one of the two is required, 0 for an exact DEM).
    dem_error : {"surface", "nodes"}
        How ``dem_sigma_m`` is meant: the error of the interpolated surface
        (sigma_H = sigma, default), or independent errors of the grid nodes
        (sigma_H^2 = sigma^2 sum w^2 with the bilinear weights).
    params_cov : (k, k) array_like, optional
        Covariance of ``sensor.params`` (units^2 of ``sensor.param_units``),
        e.g. from an adjustment, propagated through J_params. The per-point
        covariances then share this error (their cross-covariances are not
        returned).
    tol_m : float
        Convergence: estimated height error |f / f'| below this, metres
        (default 1e-4).
    max_iter : int
        Secant iterations at most (status 5 beyond).
    scan_step_m : float, optional
        Height step of the scan, metres (default: the ray moves
        `SCAN_CELLS_PER_STEP` DEM cells per step). Terrain features narrower
        than a step along the ray may be missed.
    min_grazing_deg : float
        Rays meeting the terrain at less than this angle are refused (status
        6), degrees.
    graze_m : float, optional
        A ray passing within this distance (in f, metres) above the terrain
        before its crossing is grazing (status 6); default max(3 sigma_H,
        `GRAZE_FLOOR_M`) with sigma_H at the DEM's sigma.

    Returns
    -------
    DEMLocation

    Raises
    ------
    TypeError, ValueError
        Malformed input (a sensor that is not one, shapes, sigmas,
        covariances, options), naming the argument.

    Notes
    -----
    The scan assumes the sensor is above the terrain (a satellite, an
    aircraft): the first crossing is the first from above. Nodata cells or
    the raster's outside that the ray passes over above the terrain are
    assumed lower than the ray. See the module docstring for the method and
    the covariance.
    """
    if isinstance(sensor, RPCModel):
        sensor = make_sensor("rpc", sensor, LocalFrame(sensor.long_off, sensor.lat_off, sensor.height_off))
    if not isinstance(sensor, Sensor):
        raise TypeError(f"`sensor` must be a factors.sensors.Sensor or an RPCModel, got {type(sensor).__name__}")
    if not isinstance(dem, DEM):
        raise TypeError(f"`dem` must be a DEM (estimation.dem.read_dem), got {type(dem).__name__}")
    ell = getattr(sensor.frame, "ellipsoid", None)
    if ell is not None and not ell.is_wgs84:
        raise ValueError(f"DEMs are read as the Earth's (WGS84 or EGM96 heights); the sensor is on {ell.label()}: "
                         "positioning on another body's DEM is not supported yet")
    try:
        c, r = (np.asarray(a, dtype=float).reshape(-1) for a in np.broadcast_arrays(col, row))
    except ValueError:
        raise ValueError(f"`col` and `row` must broadcast together, got shapes {np.shape(col)} and "
                         f"{np.shape(row)}") from None
    if not (np.isfinite(c).all() and np.isfinite(r).all()):
        raise ValueError("`col` and `row` must be finite pixels")
    if not (tol_m > 0 and np.isfinite(tol_m)):
        raise ValueError(f"`tol_m` must be a positive number of metres, got {tol_m!r}")
    if int(max_iter) < 1:
        raise ValueError(f"`max_iter` must be >= 1, got {max_iter!r}")
    if dem_error not in ("surface", "nodes"):
        raise ValueError(f"`dem_error` must be 'surface' or 'nodes', got {dem_error!r}")
    if not (0 <= min_grazing_deg < 90):
        raise ValueError(f"`min_grazing_deg` must be in [0, 90) degrees, got {min_grazing_deg!r}")
    sig_h = dem.sigma_m if dem_sigma_m is None else dem_sigma_m
    if sig_h is None:
        raise ValueError("give `dem_sigma_m` (the DEM's vertical standard deviation, metres; 0 for an exact DEM) "
                         "or read the DEM with `sigma_m`")
    sig_h = float(sig_h)
    if not (sig_h >= 0 and np.isfinite(sig_h)):
        raise ValueError(f"`dem_sigma_m` must be a non-negative number of metres, got {dem_sigma_m!r}")
    if graze_m is None:
        graze_m = max(3.0 * sig_h, GRAZE_FLOOR_M)
    if not (graze_m >= 0 and np.isfinite(graze_m)):
        raise ValueError(f"`graze_m` must be a non-negative number of metres, got {graze_m!r}")
    if scan_step_m is not None and not (scan_step_m > 0 and np.isfinite(scan_step_m)):
        raise ValueError(f"`scan_step_m` must be a positive number of metres, got {scan_step_m!r}")
    n = c.size
    Cx = _pixel_covariance(n, sigma_px, cov_px2)
    Ct = _params_covariance(sensor, params_cov)

    ray = _Ray(sensor, dem, c, r)
    top = dem.h_max_m + max(SCAN_MARGIN_M, 1e-3 * (dem.h_max_m - dem.h_min_m))
    bottom = dem.h_min_m - max(SCAN_MARGIN_M, 1e-3 * (dem.h_max_m - dem.h_min_m))
    span = top - bottom
    if scan_step_m is not None:
        K = int(np.ceil(span / scan_step_m)) + 1
    else:
        # horizontal travel of each ray over the height range, from its two ends
        p_top = sensor.localize(c, r, np.full(n, top))[0]
        p_bot = sensor.localize(c, r, np.full(n, bottom))[0]
        travel = np.hypot(p_top[:, 0] - p_bot[:, 0], p_top[:, 1] - p_bot[:, 1])
        travel = travel[np.isfinite(travel)]
        t_max = float(travel.max()) if travel.size else 0.0
        K = int(np.ceil(t_max / (SCAN_CELLS_PER_STEP * dem.cell_size_m))) + 1
    K = int(np.clip(K, SCAN_MIN_LEVELS, SCAN_MAX_LEVELS))
    levels = np.linspace(top, bottom, K)

    status = np.zeros(n, np.int64)
    n_cross = np.zeros(n, np.int64)
    h_lo = np.full(n, np.nan)
    f_lo = np.full(n, np.nan)
    h_hi = np.full(n, np.nan)
    f_hi = np.full(n, np.nan)
    step = max(1, _SCAN_BATCH // K)
    for s0 in range(0, n, step):
        idx = np.arange(s0, min(n, s0 + step))
        out = _scan(ray, idx, levels, graze_m)
        h_lo[idx], f_lo[idx], h_hi[idx], f_hi[idx], status[idx], n_cross[idx] = out

    iters = np.zeros(n, np.int64)
    p = np.full((n, 3), np.nan)
    todo = np.flatnonzero(status == 0)
    if todo.size:
        _, pt, it, conv, fail = _refine(ray, todo, h_lo[todo], f_lo[todo], h_hi[todo], f_hi[todo],
                                        float(tol_m), int(max_iter))
        iters[todo] = it
        p[todo] = pt
        st = np.where(conv, 0, 5)
        st[fail == 1] = 2
        st[fail == 2] = 3
        st[fail == _CODE_SENSOR] = 5
        status[todo] = st

    lon = np.full(n, np.nan)
    lat = np.full(n, np.nan)
    hgt = np.full(n, np.nan)
    cov = np.full((n, 3, 3), np.nan)
    slope = np.full(n, np.nan)
    graze = np.full(n, np.nan)
    fin = np.flatnonzero(status == 0)
    if fin.size:
        lo_, la_, hh_ = sensor.frame.enu2geodetic(p[fin])
        proj = sensor.project_jacobians(p[fin])
        smp = dem.interpolate(lo_, la_, gradient=True)
        g = smp.grad_en
        okj = (proj.status == 0) & np.isfinite(proj.J_point).all(axis=(1, 2)) & np.isfinite(g).all(axis=1)
        # J in each point's own ENU axes: d p_frame = R_frame R_point^T d p_point
        R = sensor.frame.rotation @ np.swapaxes(enu_rotation(lo_, la_), -1, -2)
        J = proj.J_point @ R
        A = np.zeros((fin.size, 3, 3))
        A[:, :2, :] = J
        A[:, 2, 0], A[:, 2, 1], A[:, 2, 2] = -g[:, 0], -g[:, 1], 1.0
        # ray direction (null vector of J) against the terrain normal
        d = np.cross(J[:, 0, :], J[:, 1, :])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        nrm = np.column_stack([-g[:, 0], -g[:, 1], np.ones(fin.size)])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        gr = np.degrees(np.arcsin(np.clip(np.abs(np.sum(d * nrm, axis=1)), 0.0, 1.0)))
        M = np.zeros((fin.size, 3, 3))
        M[:, :2, :2] = Cx[fin]
        if Ct is not None and Ct.size:
            Jt = proj.J_params
            M[:, :2, :2] += Jt @ Ct @ np.swapaxes(Jt, -1, -2)
        var_h = sig_h**2 * (smp.weights_sq if dem_error == "nodes" else 1.0)
        M[:, 2, 2] = var_h
        use = okj & (gr >= min_grazing_deg)
        Ai = np.full_like(A, np.nan)
        Ai[use] = np.linalg.inv(A[use])
        C = Ai @ M @ np.swapaxes(Ai, -1, -2)
        cov[fin] = 0.5 * (C + np.swapaxes(C, -1, -2))
        lon[fin], lat[fin], hgt[fin] = lo_, la_, hh_
        slope[fin] = np.degrees(np.arctan(np.hypot(g[:, 0], g[:, 1])))
        graze[fin] = gr
        st = np.zeros(fin.size, np.int64)
        st[okj & (gr < min_grazing_deg)] = 6
        st[~okj] = 5
        status[fin] = st
    status[(status == 0) & (n_cross > 1)] = 4
    bad = (status != 0) & (status != 4)
    lon[bad] = lat[bad] = hgt[bad] = np.nan
    cov[bad] = np.nan
    return DEMLocation(lon_deg=lon, lat_deg=lat, h_m=hgt, cov_enu_m2=cov, status=status, iterations=iters,
                       n_crossings=n_cross, slope_deg=slope, grazing_deg=graze)
