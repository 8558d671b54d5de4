"""``sensorgraph locate``: ground points of single-image pixels on a DEM, with covariances.

::

    sensorgraph locate MODEL --dem DEM.tif --csv M.csv --out P.csv
        [--dem-datum ellipsoid|egm96] [--dem-sigma-m S] [--dem-error surface|nodes]
        [--sigma-px S] [--output-datum ellipsoid|egm96]

MODEL is any RPC file `factors.read_rpc` reads. The measurements CSV has
columns ``point_id, col_px, row_px`` and optionally ``sigma_px`` (pixels,
(0, 0) = centre of the top-left pixel). The output (.csv, or .geojson/.json
by extension) has the columns of ``sensorgraph intersect`` up to the
covariance terms (lon_deg, lat_deg, h_m above the WGS84 ellipsoid, sigmas
and covariance in metres, east/north/up at each point), then n_crossings,
slope_deg, grazing_deg, status and message (`estimation.dem.LOCATE_STATUS`).
Exit status 0 when every point is located, 1 when some are not (their rows
say why), 2 for a usage error.

The lead registers the parser: ``add_locate_parser(subparsers)`` in
`estimation.cli.build_parser`.
"""

from __future__ import annotations

import contextlib
import csv
import json
import sys

import numpy as np

from .cli import _about, _load
from .cli_output import SIGMA_PX_WORDS, CLIError, StrictDictReader, atomic_file, output_file, sigma_px_ok, text_stream

__all__ = ["add_locate_parser", "cmd_locate", "read_pixels", "write_points"]

_TEXT_COLUMNS = ("point_id", "message")
_INT_COLUMNS = ("n_crossings", "status")


def read_pixels(path: str):
    """Read ``point_id, col_px, row_px[, sigma_px]``; returns (ids, col, row, sigma or None).

    Errors (`CLIError`) name the file, the line and the field.
    """
    need = ("point_id", "col_px", "row_px")
    with text_stream(path) as f:
        reader = StrictDictReader(f, path, known=(*need, "sigma_px"))
        if reader.fieldnames is None:
            raise CLIError(f"{path}: empty file, expected a header with {', '.join(need)}[, sigma_px]")
        if "image" in reader.fieldnames or any(n.startswith("col_px_") for n in reader.fieldnames):
            raise CLIError(f"{path}: line 1: locate positions one image's pixels; this file has measurements of "
                           "several images (an `image` or col_px_k column): use intersect, or one file per image")
        missing = [n for n in need if n not in reader.fieldnames]
        if missing:
            raise CLIError(f"{path}: line 1: missing column(s) {', '.join(missing)}; "
                           f"header is {', '.join(reader.fieldnames)}")
        for c in ("h_m", "datum", "lon_deg", "lat_deg"):
            if c in reader.fieldnames:
                raise CLIError(f"{path}: line 1: column `{c}` is not read: locate takes the ground from the DEM "
                               "(point_id, col_px, row_px[, sigma_px]); remove the column")
        has_sigma = "sigma_px" in reader.fieldnames
        names = ("col_px", "row_px") + (("sigma_px",) if has_sigma else ())
        ids, vals, seen = [], [], set()
        for rec in reader:
            ln = reader.line_num
            pid = rec["point_id"]
            if pid is None or pid == "":
                raise CLIError(f"{path}: line {ln}: field `point_id`: empty")
            if pid in seen:
                raise CLIError(f"{path}: line {ln}: point {pid!r} is given twice")
            seen.add(pid)
            row = []
            for name in names:
                try:
                    x = float(rec[name])
                except (TypeError, ValueError):
                    raise CLIError(f"{path}: line {ln}: field `{name}`: not a number: {rec[name]!r}") from None
                if not np.isfinite(x) or (name == "sigma_px" and not sigma_px_ok(x)):
                    raise CLIError(f"{path}: line {ln}: field `{name}`: must be "
                                   f"{SIGMA_PX_WORDS if name == 'sigma_px' else 'finite'}: {rec[name]!r}")
                row.append(x)
            ids.append(pid)
            vals.append(row)
    if not ids:
        raise CLIError(f"{path}: no points")
    a = np.array(vals, dtype=float)
    return ids, a[:, 0], a[:, 1], (a[:, 2] if has_sigma else None)


def _cell(name, v):
    if name in _TEXT_COLUMNS:
        return v
    if name in _INT_COLUMNS:
        return int(v)
    return float(v)


def write_points(out: str | None, cols: dict, lon, lat, h, has_point) -> None:
    """Write point columns as ``sensorgraph intersect`` does: CSV (``repr`` floats, NaN as ``nan``) to ``out``
    or standard output, or a GeoJSON FeatureCollection when ``out`` ends in .geojson/.json (Point [lon, lat, h]
    geometry where ``has_point``, null otherwise; non-finite numbers as null)."""
    n = len(lon)
    if out and out.lower().endswith((".geojson", ".json")):
        feats = []
        for k in range(n):
            props = {}
            for name, v in cols.items():
                x = _cell(name, v[k])
                props[name] = None if isinstance(x, float) and not np.isfinite(x) else x
            geom = ({"type": "Point", "coordinates": [float(lon[k]), float(lat[k]), float(h[k])]}
                    if has_point[k] else None)
            feats.append({"type": "Feature", "geometry": geom, "properties": props})
        with atomic_file(out) as f:
            f.write(json.dumps({"type": "FeatureCollection", "features": feats}, indent=1))
        return
    with (atomic_file(out, "w", newline="") if out else contextlib.nullcontext(sys.stdout)) as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(list(cols))
        for k in range(n):
            cells = (_cell(name, v[k]) for name, v in cols.items())
            w.writerow([x if isinstance(x, (str, int)) else repr(x) for x in cells])


def cmd_locate(args) -> int:
    """Run ``sensorgraph locate`` from parsed arguments (see the module docstring); returns the exit status."""
    from factors import LocalFrame
    from factors.sensors import make_sensor

    from .dem import LOCATE_STATUS, locate_on_dem, read_dem

    if args.dem_sigma_m is not None and not (0 <= args.dem_sigma_m <= 1000.0):
        raise CLIError(f"--dem-sigma-m must be a number of metres in 0..1000, got {args.dem_sigma_m}")
    if not sigma_px_ok(args.sigma_px):
        raise CLIError(f"--sigma-px must be a positive number of pixels, got {args.sigma_px}")
    if args.out:
        output_file(args.out, inputs=[args.model, args.dem, args.csv], suffixes=(".csv", ".geojson", ".json"),
                    overwrite=args.overwrite)
    model = _load(args.model)
    ids, col, row, sig = read_pixels(args.csv)
    u = np.maximum(np.abs((col - model.samp_off) / model.samp_scale), np.abs((row - model.line_off) / model.line_scale))
    far = np.flatnonzero(u > 1.5)
    if far.size:
        i = int(far[0])
        raise CLIError(f"{args.csv}: point {ids[i]!r}: col {col[i]:.6g}, row {row[i]:.6g} px is outside the image of "
                       f"{args.model} (more than 1.5 half-widths from its centre); {far.size} point(s) like it")
    try:
        dem = read_dem(args.dem, datum=args.dem_datum, sigma_m=args.dem_sigma_m)
    except (ValueError, RuntimeError) as exc:
        raise CLIError(_about(args.dem, exc)) from exc
    except OSError as exc:  # rasterio's RasterioIOError
        raise CLIError(f"{args.dem}: cannot read the DEM: {exc}") from exc
    if dem.sigma_m is None:
        raise CLIError("give --dem-sigma-m S: the DEM's vertical standard deviation, metres (0 for an exact DEM)")
    sensor = make_sensor("rpc", model, LocalFrame(model.long_off, model.lat_off, model.height_off))
    try:
        r = locate_on_dem(sensor, col, row, dem, sigma_px=sig if sig is not None else args.sigma_px,
                          dem_error=args.dem_error)
    except (ValueError, TypeError) as exc:
        raise CLIError(str(exc)) from exc
    C = r.cov_enu_m2
    cols = {"point_id": ids, "lon_deg": r.lon_deg, "lat_deg": r.lat_deg, "h_m": r.h_m}
    if args.output_datum == "egm96":
        from factors.geoid import ellipsoidal_to_orthometric

        H = np.full(len(ids), np.nan)
        ok = r.located
        if ok.any():
            H[ok] = ellipsoidal_to_orthometric(r.lon_deg[ok], r.lat_deg[ok], r.h_m[ok])
        cols["H_egm96_m"] = H
    cols |= {
        "sigma_e_m": r.sigma_enu_m[:, 0], "sigma_n_m": r.sigma_enu_m[:, 1], "sigma_u_m": r.sigma_enu_m[:, 2],
        "cov_ee_m2": C[:, 0, 0], "cov_en_m2": C[:, 0, 1], "cov_eu_m2": C[:, 0, 2],
        "cov_nn_m2": C[:, 1, 1], "cov_nu_m2": C[:, 1, 2], "cov_uu_m2": C[:, 2, 2],
        "n_crossings": r.n_crossings, "slope_deg": r.slope_deg, "grazing_deg": r.grazing_deg,
        "status": r.status, "message": [LOCATE_STATUS[int(k)] for k in r.status],
    }
    write_points(args.out, cols, r.lon_deg, r.lat_deg, r.h_m, r.located)
    n_bad = int((~r.located).sum())
    n_multi = int((r.status == 4).sum())
    heights = "h_m above the WGS84 ellipsoid" + ("; H_egm96_m above the EGM96 geoid"
                                                 if args.output_datum == "egm96" else "")
    print(f"located {len(ids) - n_bad} of {len(ids)} point(s) on {args.dem} ({n_multi} on the first of several "
          f"crossings, status 4); DEM sigma {dem.sigma_m:g} m ({args.dem_error}); covariances in m^2, "
          f"east/north/up at each point; {heights}", file=sys.stderr)
    return 1 if n_bad else 0


def add_locate_parser(subparsers):
    """Add the ``locate`` subcommand to an ``argparse`` subparsers object; returns its parser."""
    a = subparsers.add_parser(
        "locate",
        help="ground points (with covariances) of pixels of one RPC image on a DEM (monoplotting)",
        description="Intersect the ray of each pixel with a DEM (GeoTIFF in any CRS; bilinear heights). "
        "Measurements: CSV with columns point_id, col_px, row_px and optionally sigma_px (pixels, (0, 0) = "
        "centre of the top-left pixel). Output: lon_deg, lat_deg (WGS84), h_m (above the ellipsoid), sigmas "
        "and covariance terms in metres (east/north/up at each point; from the pixel sigma and the DEM's "
        "vertical sigma through the terrain slope), the number of terrain crossings, the slope, the angle "
        "between ray and terrain and a status per point (4 = first of several crossings). Exit status 1 when "
        "some points could not be located (their rows say why).",
    )
    a.add_argument("model", help="RPC file of the image (any format sensorgraph reads)")
    a.add_argument("--dem", required=True, help="DEM raster (GeoTIFF), heights in metres")
    a.add_argument("--csv", required=True, help="measurements CSV (see above)")
    a.add_argument("--out", help="output .csv or .geojson (default: CSV on standard output)")
    a.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    a.add_argument("--dem-datum", choices=("ellipsoid", "egm96"), default=None,
                   help="vertical datum of the DEM's heights (default: the file's vertical CRS if it declares "
                        "one, else the WGS84 ellipsoid); egm96 heights are converted with the EGM96 geoid")
    a.add_argument("--dem-sigma-m", type=float, default=None,
                   help="vertical standard deviation of the DEM, metres (required; 0 for an exact DEM)")
    a.add_argument("--dem-error", choices=("surface", "nodes"), default="surface",
                   help="the DEM sigma is that of the interpolated surface (default) or of independent grid nodes")
    a.add_argument("--sigma-px", type=float, default=1.0, help="pixel sigma when the CSV has no sigma_px (default 1)")
    a.add_argument("--output-datum", choices=("ellipsoid", "egm96"), default="ellipsoid",
                   help="also write H_egm96_m (height above the EGM96 geoid) when egm96 (default ellipsoid)")
    a.set_defaults(func=cmd_locate)
    return a
