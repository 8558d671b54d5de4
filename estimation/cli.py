"""The ``sensorgraph`` command line.

Subcommands so far::

    sensorgraph rpc info FILE                 summary of an RPC file
    sensorgraph rpc check FILE                localise/project round trip over the image
    sensorgraph rpc project FILE ...          ground (lon, lat, h) -> image (col, row)
    sensorgraph rpc localize FILE ...         image (col, row) + h -> ground (lon, lat)
    sensorgraph rpc convert FILE OUT --to F   write as _rpc.txt, .RPB or GDAL JSON
    sensorgraph intersect --rpc A --rpc B --csv M.csv --out P.csv
    sensorgraph locate MODEL --dem DEM.tif --csv M.csv --out P.csv   ground points on a DEM with covariances
                                              ground points with covariances
    sensorgraph refine RPC... --gcps G --method M --out DIR
                                              refined RPCs and report.json
    sensorgraph triangulate BLOCK --out DIR   multi-sensor block adjustment + report
    sensorgraph fit-rpc FILE OUT --order N    re-fit an RPC
    sensorgraph demo [--out DIR]              the demo
    sensorgraph study NAME [...]              a study or benchmark

Units: lon/lat in degrees (WGS84), h in metres above the WGS84 ellipsoid,
col/row in pixels with (0, 0) the centre of the top-left pixel (RPC00B). A
block of usgscsm cameras of another body (``triangulate``) is on that body's
ellipsoid, named in its frame and in every report.
Ground control may give heights above the EGM96 geoid instead (``refine
--vertical-datum egm96``, or a ``datum`` column per point); they are turned
into ellipsoidal heights (h = H + N, `factors.geoid`) as soon as they are
read, and every output height is ellipsoidal unless stated otherwise
(``intersect --output-datum egm96`` adds an ``H_egm96_m`` column).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

__all__ = ["main"]


from .cli_output import (
    CLIError,
    CommandFailed,
    check_misspelt_columns,
    atomic_file,
    atomic_path,
    json_text,
    output_file,
    staged_folder,
    sigma_px_ok,
    SIGMA_PX_RANGE,
    SIGMA_PX_WORDS,
    StrictDictReader,
    text_stream,
    unique_names,
)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_PIPE = 0, 1, 2, 141  # 141: the reader went away (SIGPIPE), as Unix tools


ID_COLUMNS = ("point_id", "id")  # a CSV's point identifier, passed through to the output


_MEANINGFUL_COLUMNS = {
    "datum": "heights here are above the WGS84 ellipsoid; convert EGM96 heights first, h = H + N",
    "vertical_datum": "heights here are above the WGS84 ellipsoid; convert EGM96 heights first, h = H + N",
    "h_m": "the DEM gives the heights",
    "sigma_px": "no measurement sigma is used",
    "sigma_e_m": "no ground sigma is used",
}
"""Columns other commands read that a plain column reader would skip silently, with the reason."""


def _read_columns(path: str, names: tuple[str, ...], ids: list | None = None) -> list[np.ndarray]:
    """Read float columns by header name from a CSV file; errors name file, line and field.
    With a list ``ids``, the first of `ID_COLUMNS` the file has is appended to it (its name
    first), row by row."""
    with text_stream(path) as f:
        reader = StrictDictReader(f, path, known=(*names, *ID_COLUMNS))
        if reader.fieldnames is None:
            raise CLIError(f"{path}: empty file, expected a header with {', '.join(names)}")
        missing = [n for n in names if n not in reader.fieldnames]
        if missing:
            raise CLIError(
                f"{path}: line 1: missing column(s) {', '.join(missing)}; header is {', '.join(reader.fieldnames)}"
            )
        unread = [c for c in _MEANINGFUL_COLUMNS if c in reader.fieldnames and c not in names]
        if unread:
            c = unread[0]
            raise CLIError(f"{path}: line 1: column `{c}` is not read here ({_MEANINGFUL_COLUMNS[c]}); this command "
                           f"reads {', '.join(names)}: remove the column")
        cols = {n: [] for n in names}
        id_col = next((c for c in ID_COLUMNS if c in reader.fieldnames), None)
        if ids is not None and id_col is not None:
            ids.append(id_col)
        for rec in reader:
            if ids is not None and id_col is not None:
                ids.append(rec[id_col])
            for n in names:
                v = rec[n]
                try:
                    x = float(v)
                except (TypeError, ValueError):
                    raise CLIError(f"{path}: line {reader.line_num}: field `{n}`: not a number: {v!r}") from None
                if not np.isfinite(x):
                    raise CLIError(f"{path}: line {reader.line_num}: field `{n}`: not finite: {v!r}")
                cols[n].append(x)
    if not cols[names[0]]:
        raise CLIError(f"{path}: no data rows after the header")
    return [np.array(cols[n]) for n in names]


def _write_columns(out, header: tuple[str, ...], columns, ids=None) -> None:
    """CSV of float columns; ``ids`` ([name, value per row]) becomes the first column."""
    w = csv.writer(out, lineterminator="\n")
    w.writerow(([ids[0]] if ids else []) + list(header))
    for k, rec in enumerate(zip(*columns)):
        w.writerow(([ids[k + 1]] if ids else []) + [repr(float(x)) for x in rec])


def _load(path: str):
    from factors import RPCFormatError, read_rpc

    try:
        return read_rpc(path)
    except RPCFormatError as exc:
        raise CLIError(str(exc)) from exc
    except OSError as exc:
        raise CLIError(f"{path}: cannot read: {exc.strerror}") from exc


def _cmd_info(args) -> int:
    m = _load(args.file)
    lon0, lat0 = m.long_off, m.lat_off
    print(f"file            {args.file}")
    print(f"form            order {m.order}, {'common' if m.same_denominator else 'separate'} denominators"
          f"{' (DLT)' if m.is_dlt else ''}")
    print(f"centre          lon {lon0:.8f} deg, lat {lat0:.8f} deg, h {m.height_off:.2f} m (WGS84 ellipsoid)")
    print(f"ground box      lon ±{abs(m.long_scale):.6f} deg, lat ±{abs(m.lat_scale):.6f} deg, h ±{abs(m.height_scale):.2f} m")
    negative = [n.upper() for n in ("long_scale", "lat_scale", "height_scale", "samp_scale", "line_scale")
                if getattr(m, n) < 0]
    if negative:
        print(f"negative scales {', '.join(negative)}: valid, but unusual (the axis runs backwards)")
    print(f"image box       col {m.samp_off:.3f} ±{abs(m.samp_scale):.3f} px, row {m.line_off:.3f} ±{abs(m.line_scale):.3f} px "
          "((0, 0) = centre of the top-left pixel)")
    eb = "not given" if m.err_bias is None else f"{m.err_bias} m"
    er = "not given" if m.err_rand is None else f"{m.err_rand} m"
    print(f"err_bias/rand   {eb} / {er}")
    print(f"approx. inverse {'yes (vendor image-to-ground polynomials)' if m.inverse is not None else 'no'}")
    return 0


CHECK_MAX_POINTS = 2_000_000  # rpc check's grid: about 1 GB of working arrays at this size


def _cmd_check(args) -> int:
    n_pts = args.grid**2 * args.layers
    if n_pts > CHECK_MAX_POINTS:
        raise CLIError(f"--grid {args.grid} --layers {args.layers} is {n_pts:,} points; at most "
                       f"{CHECK_MAX_POINTS:,} (e.g. --grid 200 --layers 50)")
    m = _load(args.file)
    n = args.grid
    u = np.linspace(-1.0, 1.0, n)
    hs = np.linspace(-1.0, 1.0, args.layers)
    cn, rn, hn = np.meshgrid(u, u, hs, indexing="ij")
    col = m.samp_off + m.samp_scale * cn.ravel()
    row = m.line_off + m.line_scale * rn.ravel()
    h = m.height_off + m.height_scale * hn.ravel()
    try:
        r = m.localize(col, row, h, tol_px=args.tol_px, full_output=True)
        ok = r.converged
        c2, r2 = m.project(r.lon_deg[ok], r.lat_deg[ok], h[ok])
    except ValueError as exc:  # e.g. a denominator that vanishes inside the model's own box
        raise CLIError(f"{args.file}: {exc}") from None
    err = np.maximum(np.abs(c2 - col[ok]), np.abs(r2 - row[ok]))
    print(f"{args.file}: localise {col.size} image points ({n} x {n} grid over the image box, "
          f"{args.layers} height layers {h.min():.1f} .. {h.max():.1f} m), then project back")
    print(f"converged       {ok.sum()} / {ok.size} (tolerance {args.tol_px:g} px)")
    if ok.any():
        print(f"round trip      max {err.max():.3e} px, RMS {np.sqrt(np.mean(err**2)):.3e} px")
        print(f"Newton steps    mean {r.iterations[ok].mean():.2f}, max {r.iterations[ok].max()}")
    if m.inverse is not None and ok.any():
        lon_a, lat_a = m.inverse.localize(col[ok], row[ok], h[ok])
        d_m = 111_320.0 * np.hypot((lon_a - r.lon_deg[ok]) * np.cos(np.radians(lat_a)), lat_a - r.lat_deg[ok])
        print(f"vendor inverse  differs from the exact inverse by max {d_m.max():.3f} m")
    if ok.any() and err.max() > args.tol_px:
        print(f"sensorgraph: the round trip (max {err.max():.3e} px) exceeds --tol-px {args.tol_px:g}: below about "
              "1e-9 px a localisation meets float64 rounding, not the model", file=sys.stderr)
        return 1
    return 0 if ok.all() else 1


def _points(args, names, ids=None):
    """The input points: from --csv (its id column appended to ``ids``, see `_read_columns`), or
    from the per-column options (equal lengths, or one value for all); both at once is refused."""
    opts = ['--' + n.replace('_', '-') for n in names]
    vals = [getattr(args, n) for n in names]
    if args.csv:
        given = [o for o, v in zip(opts, vals) if v is not None]
        if given:
            raise CLIError(f"give --csv or {', '.join(opts)}, not both (got --csv and {', '.join(given)})")
        return _read_columns(args.csv, names, ids)
    if any(v is None for v in vals):
        raise CLIError(f"give --csv FILE or all of {', '.join(opts)}")
    n = max(len(v) for v in vals)
    bad = [f"{o} has {len(v)}" for o, v in zip(opts, vals) if len(v) not in (1, n)]
    if bad:
        raise CLIError(f"{', '.join(opts)} must give the same number of values (or one for all): {n} points, "
                       f"but {', '.join(bad)}")
    return [np.broadcast_to(np.asarray(v, float), (n,)).copy() for v in vals]


@contextlib.contextmanager
def _out(args):
    """Standard output, or --out written atomically (checked with `_check_out` before the work)."""
    if not args.out:
        yield sys.stdout
        return
    with atomic_file(args.out, "w", newline="") as f:
        yield f


def _distinct_inputs(files, option) -> None:
    """Refuse the same model file given for two images (``option`` names how they were given)."""
    from .cli_output import same_file

    for a in range(len(files)):
        for b in range(a):
            if same_file(files[a], files[b]):
                raise CLIError(f"{option} {files[a]} is given twice (images {b} and {a}): each image needs its own RPC")


def _distinct_models(models, files, option) -> None:
    """Refuse two images with identical RPCs (every offset, scale and coefficient equal): a
    copy of one image's file under another name, which `_distinct_inputs` cannot see; two
    acquisitions never share a model, and their rays would coincide."""
    def key(m):
        return (m.line_off, m.samp_off, m.lat_off, m.long_off, m.height_off, m.line_scale, m.samp_scale,
                m.lat_scale, m.long_scale, m.height_scale,
                *(tuple(np.asarray(c, float).ravel()) for c in (m.line_num_coeff, m.line_den_coeff,
                                                                 m.samp_num_coeff, m.samp_den_coeff)))

    seen = {}
    for a, m in enumerate(models):
        k = key(m)
        if k in seen:
            b = seen[k]
            raise CLIError(f"{option} {files[a]} (image {a}) and {files[b]} (image {b}) hold identical RPCs: a copy "
                           "of one image's file? each image needs its own RPC")
        seen[k] = a


def _about(path, exc) -> str:
    """``exc``'s message prefixed by the file it is about, unless it already names it first."""
    msg = str(exc)
    return msg if msg.startswith((str(path), Path(path).name)) else f"{path}: {msg}"


def _check_out(args, *inputs, suffixes=(".csv",)):
    if args.out is not None and not args.out.strip():
        raise CLIError("--out is empty: name a file, or leave --out out for standard output")
    if args.out:
        output_file(args.out, inputs=[x for x in inputs if x], suffixes=suffixes, overwrite=args.overwrite)


def _cmd_project(args) -> int:
    _check_out(args, args.file, args.csv)
    m = _load(args.file)
    ids = []
    lon, lat, h = _points(args, ("lon_deg", "lat_deg", "h_m"), ids)
    off = np.flatnonzero(~((lat >= -90.0) & (lat <= 90.0) & (lon >= -180.0) & (lon <= 360.0)))
    if off.size:
        i = int(off[0])
        raise CLIError(f"{args.csv + ': line ' + str(i + 2) if args.csv else 'point ' + str(i + 1)}: lon_deg "
                       f"{lon[i]:g}, lat_deg {lat[i]:g} is not a place on the globe")
    from factors.rpc import DenominatorError

    try:
        col, row = m.project(lon, lat, h)
    except DenominatorError as exc:
        idx = np.asarray(exc.indices)
        where = ", ".join(str(i + (2 if args.csv else 1)) for i in idx[:10]) + (" ..." if idx.size > 10 else "")
        raise CLIError(f"{args.csv + ': ' if args.csv else ''}{'line' if args.csv else 'point'}"
                       f"{'s' if idx.size > 1 else ''} {where}: the RPC's denominator is (nearly) zero there "
                       f"({idx.size} point(s)): far outside its ground box (centre lon {m.long_off:g}, lat "
                       f"{m.lat_off:g} deg, height {m.height_off:g} m)") from exc
    except ValueError as exc:
        raise CLIError(f"{args.csv or 'the points'}: {exc}") from exc
    with _out(args) as f:
        _write_columns(f, ("lon_deg", "lat_deg", "h_m", "col_px", "row_px"), (lon, lat, h, col, row), ids)
    u = np.column_stack([(lon - m.long_off) / m.long_scale, (lat - m.lat_off) / m.lat_scale,
                         (h - m.height_off) / m.height_scale])
    far = np.flatnonzero(np.abs(u).max(axis=1) > DOMAIN_LIMIT)
    if far.size:
        where = ", ".join(str(i + (2 if args.csv else 1)) for i in far[:10])
        print(f"sensorgraph: warning: {far.size} point(s) lie outside the RPC's ground box (more than {DOMAIN_LIMIT} "
              f"half-widths from its centre): their pixels are an extrapolation of the polynomials, not the "
              f"camera's; input {'lines' if args.csv else 'points'} {where}{' ...' if far.size > 10 else ''}",
              file=sys.stderr)
        return 1
    return 0


DOMAIN_LIMIT = 1.5  # normalised RPC coordinates beyond this: outside the fitted domain
INTERSECT_DOMAIN_MARGIN = 0.1  # intersect's status 5: a point beyond 1.1 of an observing RPC's box


def _cmd_localize(args) -> int:
    _check_out(args, args.file, args.csv)
    m = _load(args.file)
    ids = []
    col, row, h = _points(args, ("col_px", "row_px", "h_m"), ids)
    from factors.rpc import LOCALIZE_STATUS

    r = m.localize(col, row, h, tol_px=args.tol_px, full_output=True)
    with _out(args) as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(([ids[0]] if ids else []) + ["col_px", "row_px", "h_m", "lon_deg", "lat_deg", "converged",
                                                 "residual_px", "status", "message"])
        for k in range(col.size):
            w.writerow(([ids[k + 1]] if ids else []) + [repr(float(x)) for x in (
                col[k], row[k], h[k], r.lon_deg[k], r.lat_deg[k], float(r.converged[k]), r.residual_px[k])]
                + [int(r.status[k]), LOCALIZE_STATUS[int(r.status[k])].replace(" (see `domain_margin`)", "")])
    ok = r.status == 0
    u = np.column_stack([(r.lon_deg - m.long_off) / m.long_scale, (r.lat_deg - m.lat_off) / m.lat_scale,
                         (h - m.height_off) / m.height_scale])
    far = np.flatnonzero(ok & (np.abs(u).max(axis=1) > DOMAIN_LIMIT))
    if far.size:
        where = ", ".join(str(i + (2 if args.csv else 1)) for i in far[:10])
        print(f"sensorgraph: warning: {far.size} localised point(s) lie outside the RPC's ground box or height "
              f"range (more than {DOMAIN_LIMIT} half-widths from its centre): an extrapolation of the polynomials; "
              f"input {'lines' if args.csv else 'points'} {where}{' ...' if far.size > 10 else ''}", file=sys.stderr)
    if not (r.status == 0).all():
        bad = np.flatnonzero(r.status != 0)
        codes, counts = np.unique(r.status[bad], return_counts=True)
        why = "; ".join(f"{n} {LOCALIZE_STATUS[int(c)].replace(' (see `domain_margin`)', '')}"
                        for c, n in zip(codes, counts))
        rows = ", ".join(str(i + (2 if args.csv else 1)) for i in bad[:10])  # CSV lines (1: the header)
        print(f"sensorgraph: warning: {bad.size} point(s) not localised ({why}); input "
              f"{'lines' if args.csv else 'points'} {rows}{' ...' if bad.size > 10 else ''} (columns status, "
              "message)", file=sys.stderr)
        return 1
    return 1 if far.size else 0


def _cmd_convert(args) -> int:
    from factors import to_gdal_metadata, write_rpb, write_rpc_txt

    output_file(args.out, inputs=[args.file], suffixes=_RPC_SUFFIXES[args.to], option="OUT", overwrite=args.overwrite)
    m = _load(args.file)
    with atomic_path(args.out) as tmp:
        if args.to == "txt":
            write_rpc_txt(m, tmp)
        elif args.to == "rpb":
            write_rpb(m, tmp)
        else:
            tmp.write_text(json.dumps(to_gdal_metadata(m), indent=1))
    if getattr(m, "inverse", None) is not None:
        print(f"sensorgraph: note: {args.file}'s vendor inverse (image-to-ground) polynomials are not carried: "
              f"the {args.to} format has none; sensorgraph localises with the exact inverse of the forward RPC",
              file=sys.stderr)
    return 0


_RPC_SUFFIXES = {"txt": (".txt",), "rpb": (".rpb",), "gdal-json": (".json",)}


def _read_measurements(path: str, n_images: int):
    """Long-format image measurements: one row per (point, image) with
    point_id, image (0-based index into the --rpc list), col_px, row_px and an
    optional sigma_px. Returns point ids (in first-seen order) and (N, M)
    col, row, sigma arrays with NaN where a point is not seen. The wide layout of
    `refine` (``point_id, col_px_0, row_px_0, col_px_1, ...``) is read too."""
    need = ("point_id", "image", "col_px", "row_px")
    with text_stream(path) as f:
        reader = StrictDictReader(f, path, known=(*need, "id", "sigma_px", *_wide_columns(n_images)))
        if reader.fieldnames is None:
            raise CLIError(f"{path}: empty file, expected a header with {', '.join(need)}[, sigma_px]")
        wide = [n for n in reader.fieldnames if n.startswith(("col_px_", "row_px_"))]
        if wide and "image" in reader.fieldnames:
            raise CLIError(f"{path}: line 1: columns of both layouts (`image` with col_px, row_px, and {wide[0]}): "
                           "give one row per measurement or one row per point")
        if wide:
            return _read_wide_measurements(path, reader, n_images)
        missing = [n for n in need if n not in reader.fieldnames]
        if missing:
            raise CLIError(f"{path}: line 1: missing column(s) {', '.join(missing)}; header is {', '.join(reader.fieldnames)}")
        has_sigma = "sigma_px" in reader.fieldnames
        ids: dict[str, int] = {}
        obs = []
        pairs: set[tuple[int, int]] = set()
        for rec in reader:
            ln = reader.line_num
            m = _image_index(path, ln, rec, n_images)
            vals = []
            for name in ("col_px", "row_px") + (("sigma_px",) if has_sigma else ()):
                try:
                    x = float(rec[name])
                except (TypeError, ValueError):
                    raise CLIError(f"{path}: line {ln}: field `{name}`: not a number: {rec[name]!r}") from None
                if not np.isfinite(x) or (name == "sigma_px" and not sigma_px_ok(x)):
                    raise CLIError(f"{path}: line {ln}: field `{name}`: must be {SIGMA_PX_WORDS if name == 'sigma_px' else 'finite'}: {rec[name]!r}")
                vals.append(x)
            pid = _point_id(path, reader.line_num, rec, "point_id")
            i = ids.setdefault(pid, len(ids))
            if (i, m) in pairs:
                raise CLIError(f"{path}: line {ln}: point {pid!r} is measured twice in image {m}")
            pairs.add((i, m))
            obs.append((i, m, *vals) if has_sigma else (i, m, *vals, 1.0))
    N = len(ids)
    if N == 0:
        raise CLIError(f"{path}: no data rows after the header")
    col = np.full((N, n_images), np.nan)
    row = np.full((N, n_images), np.nan)
    sig = np.ones((N, n_images))
    for i, m, c, r, sg in obs:
        col[i, m], row[i, m], sig[i, m] = c, r, sg
    _refuse_twin_measurements(path, list(ids), col, row)
    return list(ids), col, row, sig, has_sigma


def _refuse_twin_measurements(path, ids, col, row) -> None:
    """Two point ids with every measurement identical: the same point twice (it would count double)."""
    seen = {}
    for i in range(len(ids)):
        key = tuple(np.nan_to_num(np.r_[col[i], row[i]], nan=-1e300).tolist())
        if key in seen:
            raise CLIError(f"{path}: points {ids[seen[key]]!r} and {ids[i]!r} have identical measurements in every "
                           "image: the same point twice under two ids; keep one")
        seen[key] = i


def _read_wide_measurements(path, reader, n_images):
    """`_read_measurements` for the wide layout (as `refine` reads): ``point_id``, then
    ``col_px_k, row_px_k`` per image k (empty where not seen) and optionally ``sigma_px``."""
    id_col = next((c for c in ID_COLUMNS if c in reader.fieldnames), None)  # point_id, or refine's id
    if id_col is None:
        raise CLIError(f"{path}: line 1: missing column point_id (or id); header is {', '.join(reader.fieldnames)}")
    _check_measurement_columns(path, reader.fieldnames, n_images)
    has_sigma = "sigma_px" in reader.fieldnames
    ids, cols, rows, sigs = [], [], [], []
    seen = {}
    for rec in reader:
        ln = reader.line_num
        pid = _point_id(path, ln, rec, id_col)
        if pid in seen:
            raise CLIError(f"{path}: line {ln}: point {pid!r} is given twice (also line {seen[pid]})")
        seen[pid] = ln
        c, r = np.full(n_images, np.nan), np.full(n_images, np.nan)
        for k in range(n_images):
            cr = _pixel_pair(path, ln, rec, f"col_px_{k}", f"row_px_{k}", pid)
            if cr is not None:
                c[k], r[k] = cr
        sg = 1.0
        if has_sigma:
            try:
                sg = float(rec["sigma_px"])
            except (TypeError, ValueError):
                sg = float("nan")
            if not sigma_px_ok(sg):
                raise CLIError(f"{path}: line {ln}: field `sigma_px`: must be {SIGMA_PX_WORDS}: {rec['sigma_px']!r}")
        ids.append(pid)
        cols.append(c)
        rows.append(r)
        sigs.append(np.full(n_images, sg))
    if not ids:
        raise CLIError(f"{path}: no data rows after the header")
    shape = (len(ids), n_images)
    _refuse_twin_measurements(path, ids, np.array(cols).reshape(shape), np.array(rows).reshape(shape))
    return (ids, np.array(cols).reshape(shape), np.array(rows).reshape(shape), np.array(sigs).reshape(shape),
            has_sigma)


def _cmd_intersect(args) -> int:
    from estimation import INTERSECTION_STATUS, intersect

    out_datum = _datum_name(args.output_datum, "--output-datum")
    _check_out(args, *args.rpc, args.csv, suffixes=(".csv", ".geojson", ".json"))
    _distinct_inputs(args.rpc, "--rpc")
    models = [_load(f) for f in args.rpc]
    _distinct_models(models, args.rpc, "--rpc")
    if len(models) < 2:
        raise CLIError("give at least two --rpc files (one per image)")
    ids, col, row, sig, has_sigma = _read_measurements(args.csv, len(models))
    for k, m in enumerate(models):  # measurements far outside their image: wrong image index or convention
        u = np.maximum(np.abs((col[:, k] - m.samp_off) / m.samp_scale), np.abs((row[:, k] - m.line_off) / m.line_scale))
        far = np.flatnonzero(u > DOMAIN_LIMIT)
        if far.size:
            i = far[0]
            raise CLIError(f"{args.csv}: point {ids[i]!r}: its measurement in image {k} ({args.rpc[k]}), col "
                           f"{col[i, k]:.6g}, row {row[i, k]:.6g} px, is outside that image (more than {DOMAIN_LIMIT} "
                           f"half-widths from its centre); {far.size} measurement(s) like it")
    if has_sigma and args.sigma_px is not None:
        print(f"sensorgraph: warning: {_SIGMA_UNUSED.format(args.sigma_px)}", file=sys.stderr)
    sigma = sig if has_sigma else (1.0 if args.sigma_px is None else args.sigma_px)
    try:
        r = intersect(models, col, row, sigma_px=sigma, min_angle_deg=args.min_angle_deg, allow_failures=True,
                      domain_margin=INTERSECT_DOMAIN_MARGIN)
    except (ValueError, TypeError) as exc:
        raise CLIError(str(exc)) from exc
    C = r.cov_enu_m2
    sq = r.residuals_px**2
    cnt = np.isfinite(sq).sum(axis=(1, 2))
    rms = np.where(cnt > 0, np.sqrt(np.nansum(sq, axis=(1, 2)) / np.maximum(cnt, 1)), np.nan)
    cols = {"point_id": ids, "lon_deg": r.lon_deg, "lat_deg": r.lat_deg, "h_m": r.h_m}
    if out_datum == "egm96":
        from factors.geoid import ellipsoidal_to_orthometric

        ok = np.isfinite(r.lon_deg) & np.isfinite(r.lat_deg) & np.isfinite(r.h_m)
        H = np.full(len(ids), np.nan)
        H[ok] = ellipsoidal_to_orthometric(r.lon_deg[ok], r.lat_deg[ok], r.h_m[ok])
        cols["H_egm96_m"] = H
    cols |= {
        "sigma_e_m": r.sigma_enu_m[:, 0], "sigma_n_m": r.sigma_enu_m[:, 1], "sigma_u_m": r.sigma_enu_m[:, 2],
        "cov_ee_m2": C[:, 0, 0], "cov_en_m2": C[:, 0, 1], "cov_eu_m2": C[:, 0, 2],
        "cov_nn_m2": C[:, 1, 1], "cov_nu_m2": C[:, 1, 2], "cov_uu_m2": C[:, 2, 2],
        "n_obs": r.n_obs, "angle_deg": r.angle_deg, "rms_px": rms, "status": r.status,
        "message": [_cli_words(INTERSECTION_STATUS[int(k)]) for k in r.status],
    }
    for i in np.flatnonzero(r.status == 5):  # name the images whose ground box the point leaves
        out_of = [f"image {k} ({args.rpc[k]})" for k in np.flatnonzero(r.outside_domain[i])]
        if out_of:
            cols["message"][i] = f"outside the ground box of {', '.join(out_of)}"
    pv = r.p_value
    flagged = pv < args.alpha
    cols |= {"chi2": np.where(r.ok, r.chi2, np.nan), "dof": np.where(r.ok, r.dof, 0), "p_value": pv,
             "flag": [f"residuals fail their chi-square test (p = {p:.2g} < {args.alpha:g}): a blunder, a wrong "
                      "model or image order, or sigmas too small" if f else "" for p, f in zip(pv, flagged)]}
    # a-posteriori sigmas: the a-priori ones times the square root of the variance factor pooled over the
    # unflagged points, where that pool has the redundancy to estimate it
    pool = r.ok & (r.dof > 0) & ~flagged
    pool_dof = int(r.dof[pool].sum())
    vf_pool = float(r.chi2[pool].sum() / pool_dof) if pool_dof >= MIN_POOL_DOF else float("nan")
    post = r.sigma_enu_m * np.sqrt(vf_pool)
    cols |= {"sigma_e_post_m": post[:, 0], "sigma_n_post_m": post[:, 1], "sigma_u_post_m": post[:, 2]}
    out = args.out
    if out and out.lower().endswith((".geojson", ".json")):
        feats = []
        for k in range(len(ids)):
            props = {n: (v[k] if n in _TEXT else (int(v[k]) if n in _INTS else
                     (None if not np.isfinite(v[k]) else float(v[k])))) for n, v in cols.items()}
            geom = None if r.status[k] else {"type": "Point", "coordinates": [float(r.lon_deg[k]), float(r.lat_deg[k]), float(r.h_m[k])]}
            feats.append({"type": "Feature", "geometry": geom, "properties": props})
        with atomic_file(out) as f:
            f.write(json.dumps({"type": "FeatureCollection", "features": feats}, indent=1))
    else:
        with _out(args) as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(list(cols))
            for k in range(len(ids)):
                w.writerow([v[k] if n in _TEXT else (int(v[k]) if n in _INTS else repr(float(v[k])))
                            for n, v in cols.items()])
    bad = int((r.status != 0).sum())
    heights = "h_m above the WGS84 ellipsoid" + ("; H_egm96_m above the EGM96 geoid" if out_datum == "egm96" else "")
    pooled = (f"{vf_pool:.3g} over the {pool_dof} degrees of freedom of the unflagged points, which scales the "
              "sigma_*_post_m columns" if np.isfinite(vf_pool) and pool_dof > 0 else
              f"the unflagged points have {pool_dof} degrees of freedom: too few to scale the sigma_*_post_m columns, "
              "left empty")
    vf = f"{r.variance_factor:.3f}" if np.isfinite(r.variance_factor) else "not estimable (no redundancy)"
    print(f"intersected {len(ids) - bad} of {len(ids)} point(s); a-posteriori variance factor {vf} (1 when the "
          f"pixel sigmas are right; {pooled}); covariances in m^2 (a priori), east/north/up at each point; {heights}",
          file=sys.stderr)
    if flagged.any():
        worst = np.flatnonzero(flagged)[np.argsort(pv[flagged])][:5]
        print(f"sensorgraph: warning: {int(flagged.sum())} point(s) fail the chi-square test of their residuals "
              f"(p < {args.alpha:g}; column flag), e.g. " + ", ".join(f"{ids[k]} (rms {rms[k]:.3g} px)" for k in worst)
              + ": a blunder, a wrong model or image order, or sigmas too small", file=sys.stderr)
    return 1 if bad or flagged.any() else 0


_TEXT, _INTS = ("point_id", "message", "flag"), ("n_obs", "status", "dof")
MIN_POOL_DOF = 10  # redundancy below which intersect gives no a-posteriori sigmas (NaN)


def read_gcps(path: str, n_images: int, vertical_datum: str = "ellipsoid", sigma_px: float | None = None,
              crs: str | None = None):
    """Read ground points and their image measurements for `refine`.

    CSV: header ``id, lon_deg, lat_deg, h_m`` then optional ``sigma_e_m,
    sigma_n_m, sigma_u_m`` (GCP sigmas, metres; absent = exact), optional
    ``role`` (gcp, check or tie; default gcp), optional ``datum`` (the
    vertical datum of that row's ``h_m``: ellipsoid or egm96; empty = the
    `vertical_datum` argument) and per image k the columns ``col_px_k,
    row_px_k`` (empty where not seen; for a single image plain ``col_px,
    row_px`` also work). Or one row per measurement (the layout `intersect`
    reads): the point's columns repeated on each of its rows, with ``image,
    col_px, row_px``. GeoJSON: Point features [lon, lat, h] whose
    properties carry ``ji`` = [col, row] (one image; orthority's convention,
    pixel centres) or ``images`` = {"k": [col, row], ...}, optionally ``id``,
    ``role``, ``sigmas_enu_m`` (or ``sigma_e_m``, ``sigma_n_m``, ``sigma_u_m`` as in the CSV),
    ``sigma_px`` and ``datum``.

    Measurement sigmas (pixels, the same for col and row): a ``sigma_px`` column
    (CSV) or property (GeoJSON) per point, else the `sigma_px` argument, else
    1 px, which the returned ``sigma_source`` says is implicit.

    Heights in ``egm96`` (above the EGM96 geoid) are converted to heights
    above the WGS84 ellipsoid here, h = H + N (`factors.geoid`).

    ``crs`` (CSV only; any CRS pyproj knows, e.g. ``EPSG:32631``): the CSV gives
    ``x, y`` in that CRS's axis units (easting, northing for a projected CRS; longitude,
    latitude for a geographic one) instead of ``lon_deg, lat_deg``; they are converted to
    WGS84 here (pyproj), and the horizontal sigmas, given along the CRS's axes, are turned
    into east/north at each point (grid convergence and scale, from the transformation's
    own Jacobian).

    Returns (BlockPoints, BlockObservations, datums, sigma_source): the points
    with ellipsoidal heights, the vertical datum each height was given in, and
    where the measurement sigmas came from ("file", "file and option", "option" or "implicit").
    """
    from estimation.refinement import BlockObservations, BlockPoints
    from factors.geoid import VERTICAL_DATUMS, to_ellipsoidal

    default_datum = _datum_name(vertical_datum, "--vertical-datum")

    def row_datum(value, where):
        if value is None or (isinstance(value, str) and value.strip() == ""):
            return default_datum
        if not isinstance(value, str) or value.strip().lower() not in VERTICAL_DATUMS:
            raise CLIError(f"{where}: `datum` must be one of {', '.join(VERTICAL_DATUMS)}, got {value!r}")
        return value.strip().lower()

    p = Path(path)
    text = text_stream(path).getvalue()
    to_wgs84 = None
    if crs is not None:
        if p.suffix.lower() in (".geojson", ".json"):
            raise CLIError(f"{path}: --crs is for CSV files; GeoJSON coordinates are WGS84 longitude, latitude "
                           "(RFC 7946)")
        to_wgs84 = _crs_transformer(crs)
    xy = ("x", "y") if to_wgs84 else ("lon_deg", "lat_deg")
    ids, ll, sig, role, meas, datums, spx = [], [], [], [], [], [], []

    def point_sigma(value, where):
        if value is None or (isinstance(value, str) and value.strip() == ""):
            return None
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = float("nan")
        if not sigma_px_ok(v):
            raise CLIError(f"{where}: `sigma_px` must be a number of pixels in {SIGMA_PX_RANGE[0]:g}..."
                           f"{SIGMA_PX_RANGE[1]:g}, got {value!r}")
        return v

    if p.suffix.lower() in (".geojson", ".json"):
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise CLIError(f"{path}: not JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
            kind = doc.get("type") if isinstance(doc, dict) else type(doc).__name__
            raise CLIError(f"{path}: not a GeoJSON FeatureCollection (its type is {kind!r})")
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise CLIError(f"{path}: `features` must be a list of Point Features, got "
                           f"{'nothing' if feats is None else type(feats).__name__}")
        crs_member = doc.get("crs") if isinstance(doc, dict) else None
        if crs_member is not None and "CRS84" not in json.dumps(crs_member) and "4326" not in json.dumps(crs_member):
            raise CLIError(f"{path}: the file declares a `crs` ({json.dumps(crs_member)[:80]}); GeoJSON coordinates "
                           "are read as WGS84 longitude, latitude (RFC 7946): give the points in WGS84, or as a CSV "
                           "with --crs")
        for n, f in enumerate(feats):
            where = f"{path}: feature {n}"
            try:
                if f.get("type") != "Feature" or f["geometry"].get("type") != "Point":
                    raise ValueError
                coords = f["geometry"]["coordinates"]
                if len(coords) != 3 or not all(_is_number(x) for x in coords):
                    raise ValueError
                lon, lat, h = (float(x) for x in coords)
            except (KeyError, TypeError, ValueError, AttributeError):
                raise CLIError(f"{where}: must be a Feature whose geometry is a Point with [lon, lat, h]") from None
            pr = f.get("properties") or {}
            if not isinstance(pr, dict):
                raise CLIError(f"{where}: `properties` must be an object")
            check_misspelt_columns(where, list(pr), GCP_PROPERTIES, where="property", noun="properties")
            if "ji" in pr and "images" in pr:
                raise CLIError(f"{where}: properties give both `ji` and `images`: give one")
            imgs = pr.get("images") or ({"0": pr["ji"]} if "ji" in pr else None)
            if not imgs:
                raise CLIError(f"{where}: properties need `ji` = [col, row] or `images`")
            try:
                if not isinstance(imgs, dict) or any(len(v) != 2 or not all(_is_number(x) for x in v)
                                                     for v in imgs.values()):
                    raise ValueError
                obs = {int(k): (float(v[0]), float(v[1])) for k, v in imgs.items()}
            except (TypeError, ValueError, IndexError):
                raise CLIError(f"{where}: image measurements must be [col, row] pixel pairs") from None
            if len(obs) != len(imgs) or any(str(int(k)) != str(k) for k in imgs):
                raise CLIError(f"{where}: `images` keys must be image numbers 0, 1, ... each once, without leading "
                               f"zeros, got {list(imgs)}")
            if not all(np.isfinite(cr).all() for cr in obs.values()):
                raise CLIError(f"{where}: point {pr.get('id', f.get('id', n))!r}: image measurements must be finite "
                               "pixels, got "
                               f"{imgs}")
            csv_sig = [c for c in ("sigma_e_m", "sigma_n_m", "sigma_u_m") if c in pr]
            if csv_sig and "sigmas_enu_m" in pr:
                raise CLIError(f"{where}: properties give both `sigmas_enu_m` and {', '.join(csv_sig)}: give one")
            if csv_sig and len(csv_sig) < 3:
                raise CLIError(f"{where}: property {', '.join(csv_sig)} without the others: give sigma_e_m, "
                               "sigma_n_m and sigma_u_m together (metres), or sigmas_enu_m = [e, n, u]")
            ids.append(str(pr.get("id", f.get("id", n))))  # properties.id, else the Feature's id (RFC 7946)
            ll.append((lon, lat, h))
            datums.append(row_datum(pr.get("datum"), where))
            sig.append([pr[c] for c in ("sigma_e_m", "sigma_n_m", "sigma_u_m")] if csv_sig
                       else pr.get("sigmas_enu_m"))
            spx.append(point_sigma(pr.get("sigma_px"), where))
            role.append(pr.get("role", "gcp"))
            meas.append(obs)
    else:
        reader = StrictDictReader(text.splitlines(), path, known=(
            "id", *xy, "h_m", "sigma_e_m", "sigma_n_m", "sigma_u_m", "role", "datum", "sigma_px", "image", "col_px",
            "row_px", *_wide_columns(n_images)))
        if reader.fieldnames is None:
            raise CLIError(f"{path}: empty file")
        need = ("id", *xy, "h_m")
        if not to_wgs84 and {"x", "y"} & set(reader.fieldnames):
            raise CLIError(f"{path}: line 1: columns x, y are read only with --crs (projected coordinates); "
                           "give --crs, or drop them to use lon_deg, lat_deg")
        if to_wgs84 and {"lon_deg", "lat_deg"} & set(reader.fieldnames) and set(xy) & set(reader.fieldnames):
            raise CLIError(f"{path}: line 1: columns lon_deg/lat_deg and, with --crs {crs}, x, y: give one layout "
                           "(drop --crs to read lon_deg, lat_deg; or drop those columns)")
        missing = [c for c in need if c not in reader.fieldnames]
        if missing:
            raise CLIError(f"{path}: line 1: missing column(s) {', '.join(missing)}; header is "
                           f"{', '.join(reader.fieldnames)}" + (f" (with --crs {crs}: x, y in that CRS)"
                                                                 if to_wgs84 else ""))
        _check_measurement_columns(path, reader.fieldnames, n_images)
        long = "image" in reader.fieldnames  # one row per measurement (as intersect reads)
        wide_cols = [n for n in reader.fieldnames if re.fullmatch(r"(col|row)_px_\d+", n or "")]
        if long and wide_cols:
            raise CLIError(f"{path}: line 1: columns of both layouts (`image` with col_px, row_px, and "
                           f"{wide_cols[0]}): give one row per measurement or one row per point")
        if long and not {"col_px", "row_px"} <= set(reader.fieldnames):
            raise CLIError(f"{path}: line 1: a column `image` needs `col_px` and `row_px` (one row per measurement)")
        long_rows = {}  # id -> (index into the lists, first line, the row's point fields)
        for rec in reader:
            ln = reader.line_num
            try:
                xyh = tuple(float(rec[c]) for c in (*xy, "h_m"))
            except (TypeError, ValueError):
                raise CLIError(f"{path}: line {ln}: {', '.join(xy)}, h_m must be numbers") from None
            if long:
                k, cr = _long_measurement(path, ln, rec, n_images)
                fields = (xyh, *(rec.get(c) or "" for c in ("sigma_e_m", "sigma_n_m", "sigma_u_m", "role", "datum",
                                                            "sigma_px")))
                if rec["id"] in long_rows:
                    i, ln0, fields0 = long_rows[rec["id"]]
                    if fields != fields0:
                        raise CLIError(f"{path}: line {ln}: point {rec['id']!r}: its coordinates, sigmas, role or "
                                       f"datum differ from line {ln0} (one point, one set of values)")
                    if k in meas[i]:
                        raise CLIError(f"{path}: line {ln}: point {rec['id']!r} is measured twice in image {k}")
                    meas[i][k] = cr
                    continue
                long_rows[rec["id"]] = (len(ids), ln, fields)
            ll.append(xyh)
            obs = {}
            if long:
                obs[k] = cr
            for k in range(n_images if not long else 0):
                names = [(f"col_px_{k}", f"row_px_{k}")] + ([("col_px", "row_px")] if n_images == 1 else [])
                for cn, rn in names:
                    cr = _pixel_pair(path, ln, rec, cn, rn, rec["id"])
                    if cr is not None:
                        obs[k] = cr
            s = None
            given = [c for c in ("sigma_e_m", "sigma_n_m", "sigma_u_m") if c in reader.fieldnames]
            if given and len(given) < 3:
                raise CLIError(f"{path}: line 1: column(s) {', '.join(given)} without the others: give sigma_e_m, "
                               "sigma_n_m and sigma_u_m together (metres)")
            if rec.get("sigma_e_m") not in (None, ""):
                try:
                    s = [float(rec[c]) for c in ("sigma_e_m", "sigma_n_m", "sigma_u_m")]
                except (TypeError, ValueError):
                    raise CLIError(f"{path}: line {ln}: sigma_e_m, sigma_n_m, sigma_u_m must be numbers") from None
            ids.append(_point_id(path, ln, rec, "id"))
            datums.append(row_datum(rec.get("datum"), f"{path}: line {ln}"))
            spx.append(point_sigma(rec.get("sigma_px"), f"{path}: line {ln}"))
            sig.append(s)
            role.append((rec.get("role") or "gcp").strip())
            meas.append(obs)
    n = len(ids)
    if n == 0:
        raise CLIError(f"{path}: no points")
    J_en = None
    if to_wgs84 is not None:
        ll, J_en = _crs_to_wgs84(to_wgs84, np.asarray(ll, float).reshape(-1, 3), path, ids)
    first = {}
    for i, pid in enumerate(ids):
        if pid in first:
            raise CLIError(f"{path}: point id {pid!r} is given twice (entries {first[pid] + 1} and {i + 1})")
        first[pid] = i
    bad = [(pid, r) for pid, r in zip(ids, role) if r not in ("gcp", "check", "tie")]
    if bad:
        raise CLIError(f"{path}: point {bad[0][0]!r}: role must be gcp, check or tie, got {bad[0][1]!r}")
    ll_arr = np.asarray(ll, float).reshape(-1, 3)
    for i, (lon, lat, h) in enumerate(ll_arr):
        if not (np.isfinite([lon, lat, h]).all() and -180.0 <= lon <= 360.0 and -90.0 <= lat <= 90.0
                and -12_000.0 <= h <= 12_000.0):
            raise CLIError(f"{path}: point {ids[i]!r}: lon_deg {lon:g}, lat_deg {lat:g}, h_m {h:g} is not a "
                           "place on the Earth's surface (longitude -180..360, latitude -90..90 degrees, height "
                           "-12..12 km)")
    cov = np.zeros((n, 3, 3))
    for i, s in enumerate(sig):
        if s is not None:
            if not (isinstance(s, (list, tuple)) and len(s) == 3 and all(_is_number(x) for x in s)):
                raise CLIError(f"{path}: point {ids[i]!r}: sigmas must be 3 positive metres, got {s!r}")
            s = np.asarray(s, float)
            if s.shape != (3,) or not np.all(s > 0):
                raise CLIError(f"{path}: point {ids[i]!r}: sigmas must be 3 positive metres")
            cov[i] = np.diag(s**2)
            if J_en is not None:  # sigmas along the CRS axes -> east, north at the point
                cov[i, :2, :2] = J_en[i] @ cov[i, :2, :2] @ J_en[i].T
    if sigma_px is not None and not (np.isfinite(sigma_px) and sigma_px > 0):
        raise CLIError(f"`--sigma-px` must be a positive number of pixels, got {sigma_px!r}")
    fallback = 1.0 if sigma_px is None else float(sigma_px)
    source = "file" if any(v is not None for v in spx) else ("option" if sigma_px is not None else "implicit")
    if source == "file" and sigma_px is not None and any(v is None for v in spx):
        source = "file and option"  # the option fills the points without a sigma_px
    twins = {}
    for i, o in enumerate(meas):
        key = (tuple(ll[i]), tuple(sorted(o.items())))
        if key in twins:
            raise CLIError(f"{path}: points {ids[twins[key]]!r} and {ids[i]!r} are identical (coordinates and every "
                           "measurement): the same point twice under two ids weighs it double; keep one")
        twins[key] = i
    empty = [ids[i] for i, obs in enumerate(meas) if not obs]
    if empty:
        raise CLIError(f"{path}: point(s) {', '.join(map(repr, empty[:10]))} have no image measurements (every "
                       "col_px/row_px empty): measure them or leave them out")
    pt, im, c, r, sp = [], [], [], [], []
    for i, obs in enumerate(meas):
        for k, (cc, rr) in sorted(obs.items()):
            if not 0 <= k < n_images:
                raise CLIError(f"{path}: point {ids[i]!r}: image {k} is not in 0..{n_images - 1}")
            pt.append(i)
            im.append(k)
            c.append(cc)
            r.append(rr)
            sp.append(fallback if spx[i] is None else spx[i])
    ll = np.array(ll)
    try:
        h = to_ellipsoidal(ll[:, 0], ll[:, 1], ll[:, 2], datums)  # heights above the ellipsoid from here on
        pts = BlockPoints(tuple(ids), ll[:, 0], ll[:, 1], h, np.array(role, dtype=object), cov)
        obs = BlockObservations(np.array(pt), np.array(im), np.array(c), np.array(r), np.array(sp))
    except ValueError as exc:
        raise CLIError(f"{path}: {exc}") from exc
    return pts, obs, datums, source


def _point_id(path, ln, rec, column) -> str:
    """A CSV row's point identifier, stripped; an empty one is refused naming the line."""
    pid = (rec.get(column) or "").strip()
    if not pid:
        raise CLIError(f"{path}: line {ln}: field `{column}`: empty (every point needs an identifier)")
    return pid


def _pixel_pair(path, ln, rec, cn, rn, pid):
    """(col, row) from a CSV record's columns ``cn``, ``rn``, or None where both are empty; one of
    them alone, a word or a non-finite value is refused naming the line, the point and the field."""
    has_c, has_r = rec.get(cn) not in (None, ""), rec.get(rn) not in (None, "")
    if has_c != has_r:
        raise CLIError(f"{path}: line {ln}: point {pid!r}: `{cn if has_c else rn}` is given but "
                       f"`{rn if has_c else cn}` is empty: give both or neither")
    if not has_c:
        return None
    try:
        cr = (float(rec[cn]), float(rec[rn]))
    except ValueError:
        raise CLIError(f"{path}: line {ln}: field `{cn}`/`{rn}`: not a number") from None
    if not np.isfinite(cr).all():
        raise CLIError(f"{path}: line {ln}: field `{cn}`/`{rn}`: not finite")
    return cr


def _image_index(path, ln, rec, n_images) -> int:
    """A long-layout CSV row's 0-based ``image`` (into the RPC files, in command-line order)."""
    try:
        k = int(rec["image"])
    except (TypeError, ValueError):
        raise CLIError(f"{path}: line {ln}: field `image`: not an integer: {rec['image']!r}") from None
    if not 0 <= k < n_images:
        raise CLIError(f"{path}: line {ln}: field `image`: {k} is not in 0..{n_images - 1} (one per RPC file, in "
                       "command-line order)")
    return k


def _long_measurement(path, ln, rec, n_images):
    """(image, (col, row)) of one row of a long-layout GCP CSV; errors name the line and field."""
    k = _image_index(path, ln, rec, n_images)
    try:
        cr = (float(rec["col_px"]), float(rec["row_px"]))
    except (TypeError, ValueError):
        raise CLIError(f"{path}: line {ln}: field `col_px`/`row_px`: not a number") from None
    if not np.isfinite(cr).all():
        raise CLIError(f"{path}: line {ln}: field `col_px`/`row_px`: not finite")
    return k, cr


GCP_PROPERTIES = ("id", "ji", "images", "role", "datum", "sigma_px", "sigmas_enu_m", "sigma_e_m", "sigma_n_m",
                  "sigma_u_m")
"""The GeoJSON GCP properties read; others are kept out of the computation (orthority's files carry more)."""


def _crs_transformer(crs: str):
    """A pyproj transformer from ``crs`` to WGS84 longitude, latitude (degrees), x/y order."""
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    try:
        src = CRS.from_user_input(crs)
    except CRSError as exc:
        raise CLIError(f"--crs {crs}: not a coordinate reference system pyproj knows ({exc})") from None
    if src.is_compound or src.is_vertical or (src.is_geographic and len(src.axis_info) == 3):
        raise CLIError(f"--crs {crs}: {src.name!r} has a vertical part; --crs takes the horizontal CRS only "
                       "(e.g. EPSG:32631), and the heights' datum is --vertical-datum (ellipsoid or egm96) or a "
                       "datum column")
    if not (src.is_projected or src.is_geographic):
        raise CLIError(f"--crs {crs}: {src.name!r} is not a horizontal (projected or geographic) CRS")
    return Transformer.from_crs(src, "EPSG:4326", always_xy=True)


def _crs_to_wgs84(transformer, xyh, path, ids):
    """(N, 3) x, y, h in the CRS -> ((N, 3) lon_deg, lat_deg, h_m, (N, 2, 2) Jacobian of local east,
    north (m) with respect to x, y), by 1-unit differences of the transformation itself."""
    from factors import LocalFrame

    x, y, h = xyh.T
    lon, lat = transformer.transform(x, y)
    lon, lat = np.asarray(lon, float), np.asarray(lat, float)
    bad = np.flatnonzero(~(np.isfinite(lon) & np.isfinite(lat) & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 360.0)))
    if bad.size:
        raise CLIError(f"{path}: point {ids[bad[0]]!r}: x {x[bad[0]]:.10g}, y {y[bad[0]]:.10g} do not transform to "
                       "a place on the globe (outside the CRS's area, or coordinates in other units than the "
                       "CRS's?)")
    J = np.zeros((len(x), 2, 2))
    for j, (dx, dy) in enumerate(((1.0, 0.0), (0.0, 1.0))):
        lo, la = transformer.transform(x + dx, y + dy)
        for i in range(len(x)):
            J[i, :, j] = LocalFrame(lon[i], lat[i], h[i]).geodetic2enu(lo[i], la[i], h[i])[:2]
    return np.column_stack([lon, lat, h]), J


def _is_number(x) -> bool:
    """A JSON number (not a boolean, string or null)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _wide_columns(n_images: int) -> list[str]:
    """The measurement columns of the one-row-per-point layout: col_px_k, row_px_k per image."""
    return [f"{c}_px_{k}" for k in range(n_images) for c in ("col", "row")]


def _check_measurement_columns(path, fieldnames, n_images) -> None:
    """Refuse measurement columns for images that were not given (``col_px_3`` with two --rpc)."""
    import re

    for name in fieldnames:
        if re.fullmatch(r"sigma_px_\d+", name or ""):
            raise CLIError(f"{path}: line 1: column `{name}`: per-image sigmas are not read; give `sigma_px` (one "
                           "per point) or one row per measurement with its own sigma_px (columns point_id, image, "
                           "col_px, row_px, sigma_px)")
        mo = re.fullmatch(r"(col|row)_px_(\d+)", name or "")
        if mo and len(mo.group(2)) > 1 and mo.group(2).startswith("0"):
            raise CLIError(f"{path}: line 1: column `{name}`: image numbers are written without leading zeros "
                           f"(`{mo.group(1)}_px_{int(mo.group(2))}`)")
        if mo and int(mo.group(2)) >= n_images:
            raise CLIError(f"{path}: line 1: column `{name}` is for image {mo.group(2)}, but {n_images} RPC file(s) "
                           f"were given (images 0..{n_images - 1}, in command-line order)")


def check_ground_domain(models, pts, obs, files, *, limit: float = 1.5) -> None:
    """Refuse ground points far outside the ground box of an RPC that measures them, and
    measurements far outside their image.

    A point whose normalised longitude, latitude or height (RPC00B offsets and scales) exceeds
    ``limit`` in an image it is measured in lies outside the region the vendor fitted the
    polynomials to: its projection there is an extrapolation, not a measurement model.
    """
    for k, m in enumerate(models):
        here = obs.image == k
        u_px = np.column_stack([(obs.col[here] - m.samp_off) / m.samp_scale, (obs.row[here] - m.line_off) / m.line_scale])
        far = np.flatnonzero(np.abs(u_px).max(axis=1) > limit)
        if far.size:
            j = far[0]
            raise CLIError(f"point {pts.ids[obs.point[here][j]]!r}: its measurement in image {k} ({files[k]}), col "
                           f"{obs.col[here][j]:.6g}, row {obs.row[here][j]:.6g} px, is outside that image (more than "
                           f"{limit} half-widths from its centre); {len(far)} measurement(s) like it")
        sel = obs.point[here]
        known = sel[pts.role[sel] != "tie"]
        if not known.size:
            continue
        u = np.column_stack([(pts.lon_deg[known] - m.long_off) / m.long_scale,
                             (pts.lat_deg[known] - m.lat_off) / m.lat_scale,
                             (pts.h_m[known] - m.height_off) / m.height_scale])
        far = np.flatnonzero(np.abs(u).max(axis=1) > limit)
        if far.size:
            i, j = known[far[0]], int(np.argmax(np.abs(u[far[0]])))
            what = ("longitude", "latitude", "height")[j]
            raise CLIError(f"point {pts.ids[i]!r} is outside the ground box of image {k} ({files[k]}): its {what} "
                           f"is {abs(u[far[0], j]):.2f} half-widths from the box centre (limit {limit}); "
                           f"{len(far)} point(s) like it: wrong image, coordinates or order of the RPC files")


def _datum_name(value: str, option: str) -> str:
    """A vertical datum given on the command line, checked; errors are one line (exit 2)."""
    from factors.geoid import VERTICAL_DATUMS

    name = value.strip().lower() if isinstance(value, str) else value
    if name not in VERTICAL_DATUMS:
        raise CLIError(f"`{option}` must be one of {', '.join(VERTICAL_DATUMS)}, got {value!r}")
    return name


def _datum_report(datums: list[str]) -> dict:
    """The report.json section on vertical datums: inputs as given, outputs ellipsoidal."""
    counts = {d: datums.count(d) for d in sorted(set(datums))}
    section = {"input_heights": datums[0] if len(counts) == 1 else "mixed (per point)", "points_by_datum": counts,
               "output_heights": "ellipsoid",
               "note": "input heights were converted to heights above the WGS84 ellipsoid when read; every height "
                       "in this report and in the refined models is above the WGS84 ellipsoid"}
    if "egm96" in counts:
        section["geoid"] = "EGM96, NGA 15' grid, bilinear interpolation (factors.geoid), h = H + N"
    return section


def _model_stem(src: str) -> str:
    """An input model file's name without its RPC extension (the refined file's name base)."""
    stem = Path(src).name
    for suffix in (".XML", ".xml", ".RPB", ".rpb", ".txt", ".TXT", ".json", ".vrt"):
        if stem.endswith(suffix):
            return stem[: -len(suffix)]
    return stem


def _write_model(model, src: str, out_dir: Path, fmt: str | None, stem: str | None = None):
    """Write a refined RPC as ``<stem>_refined...`` in ``out_dir``, in the input's format where
    there is a writer (``fmt`` overrides); returns (path, format)."""
    from factors import to_gdal_metadata, write_rpb, write_rpc_txt

    stem = stem or _model_stem(src)
    text = Path(src).read_bytes()[:4096].decode("latin-1")
    if fmt is None:
        if src.lower().endswith(".rpb"):
            fmt = "rpb"
        elif src.lower().endswith(".json") and "LINE_NUM_COEFF" in text:
            fmt = "gdal-json"
        else:
            fmt = "txt"  # formats without a writer here (DIMAP, ISD, ALOS, VRT, SatNeRF) become _rpc.txt
    if fmt == "rpb":
        path = out_dir / f"{stem}_refined.RPB"
        write_rpb(model, path)
    elif fmt == "gdal-json":
        path = out_dir / f"{stem}_refined_rpc.json"
        path.write_text(json.dumps(to_gdal_metadata(model), indent=1))
    else:
        path = out_dir / f"{stem}_refined_rpc.txt"
        write_rpc_txt(model, path)
    return str(path), fmt


def _image_names(text: str, files) -> str:
    """A library message's "image m" with the file it is, for the command line."""
    import re

    return re.sub(r"\bimage (\d+)\b", lambda mo: f"image {mo.group(1)} ({files[int(mo.group(1))]})"
                  if int(mo.group(1)) < len(files) else mo.group(0), text)


def _compensation_report(r, files) -> dict:
    """report.json sections of a compensation result: estimates with sd, the full covariance
    (final and with the assumed sigmas), the priors used, variance components, prior tests."""
    M = len(files)
    names = [f"image{m}.{n}" for m in range(M) for n in r.param_names]
    sec = {
        "parameters": [{"image": files[m], **{n: {"value": float(v), "sd": float(sd)}
                                              for n, v, sd in zip(r.param_names, r.params_px[m], r.sigma_px[m])}}
                       for m in range(M)],
        "covariance_basis": r.covariance_basis,
        "parameter_covariance_px2": {"names": names, "matrix": r.cov_params.tolist(),
                                     "basis": r.covariance_basis},
        "parameter_covariance_a_priori_px2": {"names": names, "matrix": r.cov_params_a_priori.tolist(),
                                              "basis": "a-priori: the assumed sigmas"},
        "prior_sigmas_px": None if r.prior_sigma_px is None else [
            {"image": files[m], **dict(zip(r.param_names, map(float, r.prior_sigma_px[m])))} for m in range(M)],
        "variance_components": [{**c.as_dict(), "group": _image_names(c.group, files)}
                                for c in r.variance_components],
        "prior_conflicts": [{**t.as_dict(), "group": _image_names(t.group, files)} for t in r.prior_conflicts],
        "gcp_tests": {"note": "each GCP against the corrections of the others: its measurements predicted at its "
                              "surveyed coordinates, statistic = whitened squared prediction error (chi2(dof) when it "
                              "fits), p_value of the F test against the variance factor of the rest; residuals_px "
                              "are projected - measured per image with the final corrections; rejected GCPs were "
                              "left out of the adjustment",
                      "gcps": [t.as_dict() for t in r.gcp_tests]},
    }
    return sec


def _cmd_refine(args) -> int:
    datum = _datum_name(args.vertical_datum, "--vertical-datum")
    _distinct_inputs(args.rpc, "RPC")
    if args.method.startswith("ground-poly") or args.method == "refit":
        unused = [o for o, given in (("--format", args.format is not None and args.method != "refit"),
                                     ("--no-priors", args.no_priors), ("--no-loo", args.no_loo),
                                     ("--variance-components", args.variance_components != "test")) if given]
        what = ("corrects ground coordinates and writes no RPC, priors, leave-one-out or variance components"
                if args.method != "refit" else "re-fits the coefficients with its own regularisation: no "
                "correction priors, leave-one-out or variance components")
        if unused:
            raise CLIError(f"--method {args.method} {what}: {', '.join(unused)} would be ignored")
    models = [_load(f) for f in args.rpc]
    _distinct_models(models, args.rpc, "RPC")
    pts, obs, datums, sigma_source = read_gcps(args.gcps, len(models), datum, args.sigma_px, args.crs)
    if not (pts.role == "gcp").any():
        raise CLIError(f"{args.gcps}: no GCPs (points with role gcp): --method {args.method} needs ground control")
    check_ground_domain(models, pts, obs, args.rpc)
    final = Path(args.out)
    stems = unique_names(_model_stem(f) for f in args.rpc)
    said = _Said()
    with staged_folder(args.out, overwrite=args.overwrite, inputs=[*args.rpc, args.gcps]) as out:
        rc = _refine_into(args, models, pts, obs, datums, sigma_source, stems, out, final, said)
    said.emit()  # after the folder is in place: a closed standard output cannot lose it
    return rc


class _Said:
    """What a command says on stdout/stderr, held until its output folder is in place."""

    def __init__(self):
        self.lines = []

    def out(self, text):
        self.lines.append((sys.stdout, text))

    def err(self, text):
        self.lines.append((sys.stderr, _cli_words(text)))

    def emit(self):
        for stream, text in self.lines:
            print(text, file=stream)


MEAS_FLAG_SCALE = 5.0  # measurements this many times noisier than stated (p < 1e-6): a flagged result
MEAS_FLAG = "the image measurements scatter"
VF_FLAG = "the adjustment's residuals are"
FLAGS = ("check points disagree", MEAS_FLAG, VF_FLAG, "the GCPs do not move the corrections")  # exit status 1
MAX_FIT_RMS_PX = 10.0  # GCP residuals after a bias compensation beyond this: not a refinement
MAX_SIGMA_SCALE = 10.0  # ... when also this many times the measurement sigma


PRIOR_HELD_FLAG = "the GCPs do not move the corrections"
PRIOR_HELD_RATIO = 0.9  # posterior / prior variance above which a correction counts as held by its prior


def _prior_held(r, args) -> list:
    """A flag (exit 1) when every image's corrections stay at their priors: the GCP measurements
    carry less than a tenth of the prior's information on every correction (a huge --sigma-px),
    so the "refined" models are the vendor's."""
    from estimation.degeneracy import prior_dominated_directions

    if r.prior_sigma_px is None or r.cov_params is None:
        return []
    M, k = r.prior_sigma_px.shape
    held = []
    for m in range(M):
        C = r.cov_params[m * k:(m + 1) * k, m * k:(m + 1) * k]
        sig = np.asarray(r.prior_sigma_px[m], float)
        d = prior_dominated_directions(C, sig, [f"c{j}" for j in range(k)], str(m), max_ratio=PRIOR_HELD_RATIO)
        if len(d) < int(np.isfinite(sig).sum()):
            return []  # the GCPs determine some correction of this image
        held.append(args.rpc[m])
    return [f"{PRIOR_HELD_FLAG}: every correction of every image keeps more than {PRIOR_HELD_RATIO:.0%} of its "
            f"prior variance ({', '.join(map(str, held))}): the measurements carry almost no information at their "
            "stated sigma (--sigma-px or the sigma_px column); the written models are the vendor's"]


def _refuse_failed_fit(r, args) -> None:
    """Fail (exit 1, nothing written) when the compensated models do not fit the GCPs: residuals
    of tens of pixels after the correction, many times the measurement sigma, mean a wrong image
    order, model, coordinate system or pixel convention, not a refinement."""
    meas = next((c for c in r.variance_components if c.group == "image measurements"), None)
    scale = meas.sigma_scale if meas is not None and np.isfinite(meas.factor) else float("nan")
    if r.gcp_rms_px_after > MAX_FIT_RMS_PX and not scale <= MAX_SIGMA_SCALE:
        per = sorted(((float(np.sqrt(np.mean(np.square(t.residuals_px)))), t.id) for t in r.gcp_tests
                      if not t.rejected and np.size(t.residuals_px)), reverse=True)
        worst = ""
        if len(per) >= 2:
            top = [x for x in per if x[0] > MAX_FIT_RMS_PX][:min(3, len(per) - 1)] or per[:min(3, len(per) - 1)]
            worst = (f"; largest GCP residuals {', '.join(f'{pid!r} {v:.3g} px' for v, pid in top)}, the other "
                     f"{len(per) - len(top)} at most {per[len(top)][0]:.3g} px")
        raise CommandFailed(
            f"{args.gcps}: the refined models do not fit the GCPs: {r.gcp_rms_px_after:.3g} px RMS after the "
            f"{args.method} correction ({r.gcp_rms_px_before:.3g} px before), {scale:.3g} x the measurement sigma: "
            "a wrong image order (the RPC files in the order of the GCP columns?), model, coordinate system or "
            "pixel convention rather than a bias, or blunders in more GCPs than the screening can locate"
            f"{worst}; nothing written")


_SIGMA_UNUSED = ("--sigma-px {:g} is not used: every measurement has its own sigma_px (the option fills in only "
                 "missing ones)")


def _refine_into(args, models, pts, obs, datums, sigma_source, stems, out, final, said) -> int:
    """`_cmd_refine` once its inputs are read: computes, then writes into the staging folder
    ``out`` (reports name the files in ``final``, where they are moved on success); what it says
    goes to ``said``."""
    from estimation.degeneracy import RankDeficiencyError
    from estimation.refinement import refine_compensation, refine_ground_polynomial, refine_refit

    warnings = []
    if sigma_source == "implicit":
        warnings.append("image measurement sigma not given (no `sigma_px` column or property, no --sigma-px): "
                        "1 px assumed (the variance components below say whether the data agree)")
    if args.sigma_px is not None and sigma_source == "file":
        warnings.append(_SIGMA_UNUSED.format(args.sigma_px))
    report: dict = {"method": args.method, "images": args.rpc, "gcps_file": args.gcps,
                    "n_gcp": int((pts.role == "gcp").sum()), "n_check": int((pts.role == "check").sum()),
                    "n_tie": int((pts.role == "tie").sum()), "vertical_datum": _datum_report(datums),
                    "units": "pixels ((0,0) = centre of the top-left pixel); metres east/north/up at each point"}
    try:
        # everything is computed before anything is written: a failure leaves no half-written folder
        if args.method in ("shift", "shift-drift", "affine"):
            priors = None if args.no_priors else "default"
            r = refine_compensation(models, pts, obs, form=args.method, prior_sigmas_px=priors,
                                    variance_components=args.variance_components, leave_one_out=not args.no_loo)
            report.update(gcp_rms_px_before=r.gcp_rms_px_before, gcp_rms_px_after=r.gcp_rms_px_after,
                          loo_rms_px=r.loo_rms_px, variance_factor_a_priori_weights=r.variance_factor,
                          variance_factor=r.variance_factor, measurement_sigma_px_source=sigma_source)
            report.update(_compensation_report(r, args.rpc))
            warnings += [_image_names(w, args.rpc) for w in r.warnings]
            _refuse_failed_fit(r, args)
            warnings += _prior_held(r, args)
            meas = next((c for c in r.variance_components if c.group == "image measurements"), None)
            if meas is not None and np.isfinite(meas.factor) and meas.sigma_scale > MEAS_FLAG_SCALE \
                    and meas.p_value < 1e-6:
                worst = _worst_tie_points(models, r, pts, obs, args.method)
                warnings.append(f"{MEAS_FLAG} {meas.sigma_scale:.3g} x the stated sigma (variance factor "
                                f"{meas.factor:.3g}, p = {meas.p_value:.2g}) after the GCP screening: a blunder among "
                                "the tie or check point measurements (they are not screened), or the stated sigma "
                                "is too small" + (f"; largest tie-point residuals (RMS px): {worst}" if worst else ""))
            written = []
            for m, (src, fm) in enumerate(zip(args.rpc, r.models)):
                if fm is None:
                    written.append({"image": src, "file": None, "note": "no model written"})
                else:
                    path, fmt = _write_model(fm, src, out, args.format, stems[m])
                    path = str(final / Path(path).name)
                    exact = bool(r.refit_rms_px[m] == 0.0)
                    written.append({"image": src, "file": path, "format": fmt, "exact": exact,
                                    "refit_rms_px": float(r.refit_rms_px[m]),
                                    "note": "correction folded into the coefficients exactly" if exact else
                                            "cubic re-fitted to the compensated model over a 3-D grid"})
            report["refined_models"] = written
            check = r.check
        elif args.method == "refit":
            r = refine_refit(models, pts, obs)
            report.update(gcp_rms_px_before=r.gcp_rms_px_before, gcp_rms_px_after=r.gcp_rms_px_after,
                          loo_rms_px=None, coefficient_prior_sigma=r.coefficient_sigma)
            report["refined_models"] = []
            for src, fm, stem in zip(args.rpc, r.models, stems):
                path, fmt = _write_model(fm, src, out, args.format, stem)
                report["refined_models"].append({"file": str(final / Path(path).name), "format": fmt, "image": src})
            check = r.check
        else:
            r = refine_ground_polynomial(models, pts, obs, order=int(args.method[-1]))
            report.update(ground_polynomial_order=r.order, gcp_rms_m_after=float(np.sqrt(np.mean(
                np.sum(r.gcp_residuals_m**2, axis=1)))), variance_factor=r.variance_factor,
                coefficients_m=r.coefficients.tolist(),
                coefficients_sd_m=np.sqrt(np.diag(r.cov_coefficients)).reshape(r.coefficients.shape).tolist(),
                note="a ground polynomial corrects derived coordinates; the RPCs themselves are unchanged")
            check = r.check
    except (ValueError, RankDeficiencyError) as exc:
        raise CLIError(str(exc)) from exc
    n_check = int((pts.role == "check").sum())
    if check is None and n_check:
        warnings.append(f"{n_check} check point(s) not evaluated: a check point needs measurements in two or more "
                        "images to be intersected")
    elif check is not None and len(check.ids) < n_check:
        seen = set(check.ids)
        missed = [pid for pid, rl in zip(pts.ids, pts.role) if rl == "check" and pid not in seen]
        warnings.append(f"{len(missed)} check point(s) not evaluated (measured in fewer than two images): "
                        f"{', '.join(missed[:10])}" + (" ..." if len(missed) > 10 else ""))
    if check is not None:
        report["check_points"] = {
            "n": len(check.ids), "rmse_enu_m": check.rmse_enu_m.tolist(), "ce90_m": check.ce90_m,
            "le90_m": check.le90_m, "ce90_predicted_m": check.ce90_pred_m, "le90_predicted_m": check.le90_pred_m,
        }
        t = check.tests()  # with the points' correlations where the method gives them
        flag = (_check_flag(t.joint_nees_p_value, len(check.ids), t.joint_nees, t.joint_nees_dof)
                if t.joint_nees_dof else
                _check_flag(t.mean_nees_p_value, len(check.ids), t.mean_nees * 3 * len(check.ids), 3 * len(check.ids)))
        if flag:
            if flag.startswith("check points disagree"):
                flag += "; largest per-point NEES (chi-square, 3 dof): " + _worst_check_points(check)
            warnings.append(flag)
        report["check_points"].update(per_point=[
            {"id": pid, "error_enu_m": [float(x) for x in e], "nees": float(q)}
            for pid, e, q in zip(check.ids, check.errors_enu_m, check.nees)])
        report["check_points"].update(
            mean_nees=t.mean_nees, mean_nees_band_95=list(t.mean_nees_band_95), mean_nees_p_value=t.mean_nees_p_value,
            nees_basis=t.basis, joint_nees=None if t.joint_nees_dof == 0 else t.joint_nees,
            joint_nees_dof=t.joint_nees_dof, joint_nees_p_value=None if t.joint_nees_dof == 0 else t.joint_nees_p_value)
    report["warnings"] = warnings
    (out / "report.json").write_text(json_text(report))
    _refine_html(report, r, check, args, out)
    for w in warnings:
        said.err(f"sensorgraph: warning: {w}")
    b, a = report.get("gcp_rms_px_before"), report.get("gcp_rms_px_after")
    where = f"report: {final / 'report.json'}, {final / 'report.html'}"
    said.out(f"GCP residuals {b:.3f} px RMS before, {a:.3f} px after; {where}" if b is not None else where)
    return 1 if any(w.startswith(FLAGS) for w in warnings) else 0


def _refine_html(report, r, check, args, out) -> dict:
    """report.md and report.html of a refinement: warnings, GCP residuals, variance components,
    prior tests, parameters and models written (report.json is the refinement's own)."""
    from estimation.report import accuracy_report, write_report

    files = args.rpc
    labels = {"gcp_rms_px_before": "GCP residual RMS before (px)", "gcp_rms_px_after": "GCP residual RMS after (px)",
              "loo_rms_px": "leave-one-out GCP RMS (px)", "gcp_rms_m_after": "GCP residual RMS after (m)",
              "variance_factor": "variance factor (with the assumed sigmas)"}
    summary = [{"quantity": lab, "value": f"{report[k]:.4g}"} for k, lab in labels.items() if report.get(k) is not None]
    sections = [_warnings_section(report["warnings"]),
                {"title": "Fit", "note": f"Method {args.method}; {report['n_gcp']} GCPs, {report['n_check']} check "
                 f"points, {report['n_tie']} tie points.", "columns": ["quantity", "value"], "rows": summary}]
    if getattr(r, "variance_components", None):
        sec = _variance_section(r)
        for row in sec["rows"]:
            row["group"] = _image_names(row["group"], files)
        sections.append(sec)
    if getattr(r, "prior_conflicts", None):
        sections.append({"title": "Corrections against their priors",
                         "note": "chi-square test of each image's estimated correction against its prior sigma",
                         "columns": ["group", "statistic", "dof", "p_value"],
                         "rows": [{"group": _image_names(t.group, files), "statistic": f"{t.statistic:.3g}",
                                   "dof": str(t.dof), "p_value": f"{t.p_value:.3g}"} for t in r.prior_conflicts]})
    if "parameters" in report:
        prior = {e["image"]: e for e in report.get("prior_sigmas_px") or []}
        rows = [{"image": Path(e["image"]).name, "parameter": n, "value (px)": f"{v['value']:.4g}",
                 "sd (px)": f"{v['sd']:.3g}",
                 "prior sd (px)": f"{prior[e['image']][n]:.3g}" if e["image"] in prior else "free"}
                for e in report["parameters"] for n, v in e.items() if n != "image"]
        sections.append({"title": "Adjusted corrections", "note": f"Sigmas: {report.get('covariance_basis', '')}",
                         "columns": ["image", "parameter", "value (px)", "sd (px)", "prior sd (px)"], "rows": rows})
    if getattr(r, "gcp_tests", None):
        rows = [{"GCP": t.id, "images": " ".join(map(str, t.images.tolist())),
                 "residual RMS (px)": f"{np.sqrt(np.mean(np.sum(t.residuals_px**2, axis=1))):.3g}",
                 "statistic": f"{t.statistic:.3g}", "dof": str(t.dof), "p_value": f"{t.p_value:.2g}",
                 "rejected": "yes" if t.rejected else ""} for t in r.gcp_tests]
        sections.append({"title": "GCPs", "note": "Each GCP tested against the corrections of the others "
                         "(F test against the variance factor of the rest; rejected GCPs were left out as "
                         "blunders). Residuals: projected - measured with the final corrections.",
                         "columns": ["GCP", "images", "residual RMS (px)", "statistic", "dof", "p_value", "rejected"],
                         "rows": rows})
    if report.get("refined_models"):
        sections.append({"title": "Models written", "note": "", "columns": ["image", "file", "note"],
                         "rows": [{"image": Path(e["image"]).name, "file": Path(e.get("file") or "").name,
                                   "note": e.get("note", "")} for e in report["refined_models"]]})
    rep = accuracy_report(title=f"sensorgraph refine ({args.method}) of {', '.join(Path(f).name for f in files)}",
                          check=check, extra={"sections": [x for x in sections if x]})
    return write_report(rep, out, json_file=False)


def _cmd_demo(args) -> int:
    from estimation.demo import run_demo

    said = _Said()
    with staged_folder(args.out, overwrite=args.overwrite) as stage:
        run_demo(stage, seed=args.seed, announce_dir=args.out, say=said.out)
    said.emit()  # after the folder is in place: a closed standard output cannot lose it
    return 0


STUDIES = {
    "bench-rpc": "studies.bench_rpc",
    "bench-intersection": "studies.bench_intersection",
    "rpc-fit-accuracy": "studies.rpc_fit_accuracy",
    "refinement-methods": "studies.refinement_methods",
    "bench-triangulation": "studies.bench_triangulation",
    "bench-rigorous-blocks": "studies.bench_rigorous_blocks",
    "bench-pushbroom": "studies.bench_pushbroom",
    "bench-satellite": "studies.bench_satellite",
    "flat-plane-frame": "studies.flat_plane_frame",
    "linear-array-recovery": "studies.linear_array_recovery",
    "satellite-correlations": "studies.satellite_correlations",
    "mixed-block": "studies.mixed_block",
    "locatable-blunders": "studies.locatable_blunders",
    "bench-distributed": "studies.bench_distributed",
}


def _cmd_study(args) -> int:
    import importlib

    if args.name is None:
        raise CLIError(f"give a study name: {', '.join(sorted(STUDIES))}")
    if args.name not in STUDIES:
        raise CLIError(f"unknown study {args.name!r}; choose from {', '.join(sorted(STUDIES))}")
    try:
        mod = importlib.import_module(STUDIES[args.name])
    except ModuleNotFoundError as exc:
        raise CLIError(f"study {args.name} needs the Python package {exc.name!r}, which is not installed: "
                       "pip install -e \".[test]\" installs every study's dependencies") from None
    rest = list(args.study_args)
    overwrite = "--overwrite" in rest
    rest = [a for a in rest if a != "--overwrite"]
    out = next((rest[i + 1] for i, a in enumerate(rest[:-1]) if a == "--out"), None)
    out = next((a.split("=", 1)[1] for a in rest if a.startswith("--out=")), out)
    if out is not None:
        o = Path(out)
        if o.exists() and not o.is_dir():
            raise CLIError(f"--out {out}: is a file, not a folder")
        if o.is_dir() and any(o.iterdir()) and not overwrite:
            raise CLIError(f"--out {out}: folder is not empty; give --overwrite to write into it (files of the same "
                           "name are replaced) or name another folder")
    mod.main(rest)
    return 0


def _cmd_fit_rpc(args) -> int:
    from estimation.degeneracy import RankDeficiencyError
    from estimation.fitting import fit_rpc, min_control_points

    output_file(args.out, inputs=[args.file], suffixes=(".rpb", ".json", ".txt"), option="OUT",
                overwrite=args.overwrite)
    need = min_control_points(args.order, args.same_denominator)
    if args.regularization is None and args.grid**2 * args.layers < need:
        raise CLIError(f"--grid {args.grid} --layers {args.layers} gives {args.grid**2 * args.layers} grid points; an "
                       f"order {args.order} fit needs at least {need} (more --grid or --layers, or --regularization)")
    m = _load(args.file)
    try:
        r = fit_rpc(m, order=args.order, same_denominator=args.same_denominator, n_layers=args.layers,
                    grid=args.grid, method=args.method, regularization=args.regularization)
    except (ValueError, RankDeficiencyError) as exc:
        raise CLIError(str(exc)) from exc
    except RuntimeError as exc:  # the model cannot be inverted over its own image (a pole, degenerate terms)
        raise CommandFailed(f"{args.file}: the model cannot be localised over its own image box, so no grid of "
                            f"control points can be made ({str(exc).splitlines()[0][:200]}); nothing written") from exc
    from factors import to_gdal_metadata, write_rpb, write_rpc_txt

    with atomic_path(args.out) as tmp:
        if args.out.lower().endswith(".rpb"):
            write_rpb(r.model, tmp)
        elif args.out.lower().endswith(".json"):
            tmp.write_text(json.dumps(to_gdal_metadata(r.model), indent=1))
        else:
            write_rpc_txt(r.model, tmp)
    print(f"order {args.order} ({'common' if args.same_denominator else 'separate'} denominators) fitted to "
          f"{args.file} on {r.n_points} grid points: check grid RMS {r.rms_check_px:.3g} px, max "
          f"{r.max_check_px:.3g} px; written to {args.out}")
    if not r.max_check_px <= FIT_FLAG_PX:
        print(f"sensorgraph: warning: the fitted RPC misses the model by up to {r.max_check_px:.3g} px on the check "
              f"grid (more than {FIT_FLAG_PX:g} px): too low an order, too few grid points or too strong a "
              "regularization for this model", file=sys.stderr)
        return 1
    return 0


FIT_FLAG_PX = 1.0  # a fitted RPC worse than this on its check grid is a flagged result (exit 1)


def _regularization(text):
    if text in (None, "none"):
        return None
    if text in ("gcv", "lcurve"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("give none, gcv, lcurve or a number") from None


def _cmd_triangulate(args) -> int:
    from estimation.degeneracy import RankDeficiencyError
    from estimation.triangulation import read_block, triangulate

    try:
        block = read_block(args.block, default_sigma_px=args.sigma_px or 1.0)
    except OSError as exc:
        raise CLIError(f"{args.block}: cannot read: {exc.strerror or exc}"
                       + (f" ({exc.filename})" if exc.filename and str(exc.filename) != str(args.block) else "")) from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise CLIError(_about(args.block, exc)) from exc
    if args.no_snooping and args.alpha is not None:
        raise CLIError(f"--no-snooping and --alpha {args.alpha:g}: without snooping there is no test level; give one")
    if args.write_rpc and not block.frame.ellipsoid.is_wgs84:
        raise CLIError(f"{args.block}: --write-rpc: RPCs are defined on WGS84, but this block is on "
                       f"{_body(block.frame)}: leave out --write-rpc")
    final = Path(args.out)
    inputs = [args.block, *(im.source for im in block.images if im.source)]
    say = _progress(args)
    say(f"{args.block}: {len(block.images)} images, {len(block.points.ids)} points, "
        f"{block.observations.point.size} observations")
    said = _Said()
    with staged_folder(args.out, overwrite=args.overwrite, inputs=inputs) as out:
        try:
            r = triangulate(block, robust=None if args.robust == "none" else args.robust,
                            snooping_alpha=None if args.no_snooping else (args.alpha or 0.001),
                            variance_components=args.variance_components, progress=say)
        except (ValueError, RankDeficiencyError) as exc:
            raise CLIError(str(exc)) from exc
        _refuse_failed_block(r, block, args)
        say("adjusted; writing the models and the report")
        rc = _triangulate_into(args, block, r, out, final, said)
    said.emit()  # after the folder is in place: a closed standard output cannot lose it
    return rc


def _progress(args):
    """A progress printer for long commands: one line per stage on stderr with the elapsed
    seconds, silent with --quiet."""
    import time

    t0 = time.perf_counter()

    def say(msg):
        if not getattr(args, "quiet", False):
            print(f"sensorgraph: [{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)
    return say


MIN_KEPT_FRACTION = 0.5  # an image (or the block) that keeps less of its observations is a failed adjustment


CHECK_P_FLAG = 1e-6  # check points this unlikely under their covariances: a flagged result (exit 1)


def _worst_tie_points(models, r, pts, obs, form, k: int = 3) -> str:
    """The ``k`` tie points whose measurements fit the refined models worst (RMS of their
    residuals at their adjusted positions, pixels), named with the value: the suspects of a
    measurement blunder refine does not screen. Empty when there are no estimated tie points."""
    from factors import compensated_project

    tie = np.flatnonzero(pts.role == "tie")
    est = getattr(r, "tie_points_lon_lat_h", None)
    if est is None or tie.size == 0 or len(est) != tie.size:
        return ""
    out = []
    for j, i in enumerate(tie):
        sel = obs.point == i
        if not sel.any() or not np.isfinite(est[j]).all():
            continue
        res = [np.subtract(compensated_project(models[m], r.params_px[m], form, *est[j]), (c, rr))
               for m, c, rr in zip(obs.image[sel], obs.col[sel], obs.row[sel])]
        out.append((float(np.sqrt(np.mean(np.square(res)))), pts.ids[i]))
    out.sort(reverse=True)
    return ", ".join(f"{pid} {v:.3g}" for v, pid in out[:k])


def _worst_check_points(check, k: int = 3) -> str:
    """The ``k`` check points of largest NEES, named with the value (the suspects)."""
    order = np.argsort(-np.nan_to_num(np.asarray(check.nees, float), nan=-1.0))[:k]
    return ", ".join(f"{check.ids[i]} {float(check.nees[i]):.3g}" for i in order)


def _check_flag(p_value, n, nees=None, dof=None) -> str | None:
    """The warning for check points whose NEES contradicts their covariances, or None.

    ``p_value`` is two-sided; with the ``nees`` and its ``dof``, a NEES far *below* its dof
    (the check points fit much better than their covariances say) is a warning that the
    covariances are pessimistic, not a flag: the coordinates are not suspect.
    """
    if not (n and np.isfinite(p_value) and p_value < CHECK_P_FLAG):
        return None
    if nees is not None and dof and np.isfinite(nees) and nees < dof:
        return (f"check points fit far better than their covariances say (joint NEES {nees:.3g} for {dof} dof, "
                f"p = {p_value:.2g}, {n} points): the reported covariances are pessimistic (measurement or "
                "GCP sigmas too large?); --variance-components estimates them")
    return (f"check points disagree with their covariances (joint NEES p = {p_value:.2g} < {CHECK_P_FLAG:g}, "
            f"{n} points): a check point's coordinates, datum or id are wrong, or the covariances are too "
            "small; the numbers below are not confirmed by independent control")


def _block_result_warnings(r, block) -> list:
    """Warnings the command line adds to a block result: check points that contradict their
    covariances, GCPs whose every measurement was rejected (their coordinates are suspect)."""
    out = []
    flag = _check_flag(r.check_nees_p_value, 0 if r.check is None else len(r.check.ids), r.check_nees_joint,
                       r.check_nees_dof)
    if flag:
        out.append(flag)
    reweighted = any(c.applied for c in r.variance_components)
    if not reweighted and r.dof > 0 and np.isfinite(r.variance_factor) and r.variance_factor > MEAS_FLAG_SCALE**2 / 4:
        from scipy.stats import chi2

        p = float(chi2.sf(r.variance_factor * r.dof, r.dof))
        if p < 1e-6:
            out.append(f"{VF_FLAG} {np.sqrt(r.variance_factor):.3g} x the stated sigmas (variance factor "
                       f"{r.variance_factor:.3g}, p = {p:.2g}): undetected blunders or sigmas too small; the "
                       "covariances are too optimistic (--variance-components test rescales them)")
    obs = block.observations
    gone = np.isin(np.arange(obs.point.size), [x.index for x in r.rejected])
    for i in np.flatnonzero(block.points.role == "gcp"):
        mine = obs.point == i
        if mine.sum() >= 2 and gone[mine].all():
            out.append(f"GCP {block.points.ids[i]!r}: all {int(mine.sum())} of its measurements were rejected: its "
                       "coordinates (or id) are probably wrong, not its measurements")
    blind = [im.id for m, im in enumerate(block.images) if not np.any(obs.image == m)]
    if blind:
        out.append(f"{len(blind)} image(s) without any measurement: their corrections are the priors' and their "
                   f"written models the a-priori ones: {', '.join(blind[:10])}")
    P = block.points
    tied = [P.ids[i] for i in range(len(P.ids)) if P.role[i] == "tie" and np.isfinite(P.lon_deg[i])]
    if tied:
        out.append(f"{len(tied)} tie point(s) carry coordinates, which a tie point does not use (role check to "
                   f"test them, gcp to control the block): {', '.join(tied[:10])}" + (" ..." if len(tied) > 10 else ""))
    unseen = [block.points.ids[i] for i in range(len(block.points.ids)) if not np.any(obs.point == i)]
    if unseen:
        out.append(f"{len(unseen)} point(s) without any measurement take no part in the adjustment (a GCP among "
                   f"them controls nothing; points.csv repeats its given coordinates): {', '.join(unseen[:10])}"
                   + (" ..." if len(unseen) > 10 else ""))
    return out


def _refuse_failed_block(r, block, args) -> None:
    """Fail (exit 1, nothing written) when the adjustment threw most of the data away: an image that
    keeps fewer than half of its observations (or fewer than 3), or a block that keeps fewer than
    half: a wrong model or wrong image order, not blunders."""
    st = r.observations.status
    img = block.observations.image
    n_all = np.bincount(img, minlength=len(block.images))
    n_used = np.bincount(img[st == "used"], minlength=len(block.images))
    bad = [f"{im.id} keeps {u} of {a}" for im, u, a in zip(block.images, n_used, n_all)
           if a and (u < MIN_KEPT_FRACTION * a or u < 3)]
    total = int((st == "used").sum())
    if bad or total < MIN_KEPT_FRACTION * st.size:
        raise CommandFailed(
            f"{args.block}: the adjustment kept {total} of {st.size} observations"
            + (f"; image(s) {'; '.join(bad[:5])}" if bad else "")
            + ": a wrong model, image order or measurement convention rather than blunders; nothing written")


def _triangulate_into(args, block, r, out, final, said) -> int:
    """`_cmd_triangulate` after a successful adjustment: writes into the staging folder ``out``
    (the reports name the files in ``final``, where they are moved)."""
    from estimation.report import accuracy_report, to_markdown, write_report

    written = r.write_models(out / "models", rpc=args.write_rpc, details=True)
    for v in written.values():
        v["files"] = [final / Path(f).relative_to(out) for f in v["files"]]
    models = {k: (v["files"] if args.write_rpc else v["files"][0]) for k, v in written.items()}
    refined = [{"image": im.id, "sensor": im.sensor, **written[im.id],
                "files": [str(x) for x in written[im.id]["files"]]} for im in block.images if im.id in written]
    obs = block.observations
    used = r.observations.status == "used"
    image_ids = [im.id for im in r.images]
    rejected = [dict(index=int(x.index), point=x.point_id, image=x.image_id, col_px=float(x.col_px),
                     row_px=float(x.row_px), residual_px=[float(v) for v in x.residual_px],
                     statistic=float(x.statistic), p_value=float(x.p_value), round=int(x.round), stage=x.stage,
                     located=bool(x.located)) for x in r.rejected]
    dropped = [dict(index=int(k), point=block.points.ids[obs.point[k]], image=image_ids[obs.image[k]],
                    col_px=float(obs.col[k]), row_px=float(obs.row[k]),
                    reason="its point was left with fewer than two rays after rejections: not estimated")
               for k in sorted(r.dropped)]
    params = [{"image": im.id, **{n: {"value": float(v), "sd": float(sd)}
                                   for n, v, sd in zip(im.param_names, im.values, im.sigmas)}} for im in r.images]
    warnings = list(r.warnings) + _block_result_warnings(r, block)
    if args.sigma_px is None and block_sigma_implicit(args.block):
        warnings.insert(0, "image measurement sigma not given for every observation (no `sigma_px`, no --sigma-px): "
                           "1 px assumed where missing (see the variance components)")
    if args.sigma_px is not None and not block_sigma_implicit(args.block):
        warnings.insert(0, _SIGMA_UNUSED.format(args.sigma_px))
    sections = [_warnings_section(warnings), _variance_section(r), _parameter_section(r), _prior_dominated_section(r),
                _models_section(refined), _rejected_section(rejected, dropped),
                {"title": "Heights", "note": f"Input point heights: {_block_datum(args.block)} (converted on reading). "
                 "Every height written (points.csv h_m, the adjusted models) is in metres above the "
                 f"{_body(r.frame)} ellipsoid." + ("" if r.frame.ellipsoid.is_wgs84 else
                                                   " No points.geojson: GeoJSON coordinates are WGS84 (RFC 7946).")}]
    rep = accuracy_report(
        title=f"sensorgraph triangulation of {Path(args.block).name}",
        check=r.check, residuals_px=r.observations.residual_px[used], image_index=obs.image[used],
        image_names=image_ids, sensor_names=[im.sensor for im in block.images], sigma_px=obs.sigma_px[used],
        positions_px=np.column_stack([obs.col, obs.row])[used], variance_factor=r.variance_factor, dof=r.dof,
        rejected=rejected,
        extra={"parameters": params, "sections": [x for x in sections if x],
               "models_written": {k: (str(v) if not isinstance(v, list) else [str(x) for x in v])
                                  for k, v in models.items()},
               "refined_models": refined, "dropped_observations": dropped,
               "iterations": r.iterations, "rounds": r.rounds,
               "converged": r.converged, "residual_rms_px": r.residual_rms_px,
               "check_nees_joint": r.check_nees_joint, "check_nees_dof": r.check_nees_dof, "message": r.message,
               "warnings": warnings, "covariance_basis": r.covariance_basis,
               "variance_components": [c.as_dict() for c in r.variance_components],
               "unlocatable_points": {"ids": list(r.unlocatable_points),
                                      "note": "a blunder was detected but could not be told from the point's other "
                                              "rays: every ray rejected (located = false), the point not estimated"},
               "unverifiable_points": {"ids": list(r.unverifiable_points),
                                       "note": "left with two rays after a rejection: a further blunder could not be "
                                               "located"},
               "vertical_datum": {"input": _block_datum(args.block),
                                  "outputs": "ellipsoid (points.csv h_m and every height of this report: metres "
                                             f"above the {_body(r.frame)} ellipsoid)"}},
    )
    paths = write_report(rep, out)
    unloc, unver = set(r.unlocatable_points), set(r.unverifiable_points)
    C = r.points_cov_enu_m2
    sig = np.sqrt(np.diagonal(C, axis1=-2, axis2=-1))
    rel = r.points_reliability if r.points_reliability is not None else np.full(len(r.point_ids), np.nan)
    terms = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    cov_names = ["cov_ee_m2", "cov_en_m2", "cov_eu_m2", "cov_nn_m2", "cov_nu_m2", "cov_uu_m2"]
    measured = np.bincount(block.observations.point, minlength=len(r.point_ids)) > 0
    flags = ["unlocatable blunder: rejected" if pid in unloc else "unverifiable" if pid in unver
             else "not estimated" if not np.isfinite(r.points_lon_lat_h[i]).all()
             else "no measurements: not in the adjustment" if not measured[i] else ""
             for i, pid in enumerate(r.point_ids)]
    with open(out / "points.csv", "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["id", "role", "lon_deg", "lat_deg", "h_m", "sigma_e_m", "sigma_n_m", "sigma_u_m", *cov_names,
                    "reliability_nees", "flag"])
        for i, pid in enumerate(r.point_ids):
            w.writerow([pid, r.point_role[i], *(repr(float(x)) for x in r.points_lon_lat_h[i]),
                        *(f"{x:.4f}" for x in sig[i]), *(repr(float(C[i, a, b])) for a, b in terms),
                        f"{rel[i]:.1f}", flags[i]])
    feats = []  # the same in GeoJSON (RFC 7946: WGS84 lon, lat, ellipsoidal h; no geometry where not estimated)
    for i, pid in enumerate(r.point_ids):
        ok = np.isfinite(r.points_lon_lat_h[i]).all()
        props = {"id": pid, "role": str(r.point_role[i]), "sigma_e_m": sig[i, 0], "sigma_n_m": sig[i, 1],
                 "sigma_u_m": sig[i, 2], **{n: C[i, a, b] for n, (a, b) in zip(cov_names, terms)},
                 "reliability_nees": rel[i], "flag": flags[i]}
        feats.append({"type": "Feature", "properties": props,
                      "geometry": {"type": "Point", "coordinates": r.points_lon_lat_h[i]} if ok else None})
    if r.frame.ellipsoid.is_wgs84:  # GeoJSON is WGS84 by definition (RFC 7946)
        (out / "points.geojson").write_text(json_text({"type": "FeatureCollection", "features": feats}))
    said.out(to_markdown(rep))
    for w in warnings:
        said.err(f"sensorgraph: warning: {w}")
    said.out(f"{len(r.rejected)} observation(s) rejected"
             + (f" ({sum(not x.located for x in r.rejected)} with {len(r.unlocatable_points)} point(s) whose "
                f"blunder could not be located: {', '.join(r.unlocatable_points[:10])})" if r.unlocatable_points
                else "")
             + f"; report written to {(final / Path(paths['html']).name).resolve()}")
    return 1 if any(w.startswith(FLAGS) for w in warnings) else 0


def _body(frame) -> str:
    """The name of a frame's ellipsoid for messages ("WGS84", "Mars", ...)."""
    ell = frame.ellipsoid
    return "WGS84" if ell.is_wgs84 else ell.label()


def _public_name(path: str) -> str:
    """A path with the staging names of `estimation.cli_output` (``.NAME.XXXXXXXX.part``) shown as
    the output the user named."""
    return re.sub(r"(^|/)\.([^/]+?)\.[A-Za-z0-9_]{8}\.part(?=/|$)", r"\1\2", path)


def block_sigma_implicit(path) -> bool:
    """Whether some observation of a block file has no ``sigma_px`` (it then defaults to 1 px)."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8-sig"))
    except (OSError, ValueError):
        return False
    return any(isinstance(o, dict) and "sigma_px" not in o for o in d.get("observations") or [])


def _block_datum(path) -> str:
    """The vertical datum a block file declares for its points' heights (converted on reading)."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8-sig"))
    except (OSError, ValueError):
        return "ellipsoid"
    top = d.get("vertical_datum", "ellipsoid")
    per = {p.get("vertical_datum", top) for p in d.get("points") or [] if isinstance(p, dict) and "lon_deg" in p}
    return top if per <= {top} else "mixed (per point): " + ", ".join(sorted(map(str, per)))


def _parameter_section(r) -> dict:
    """Estimated corrections per image (adjusted - a-priori) with their a-posteriori and prior sigmas."""
    rows = []
    for im in r.images:
        prior = im.prior_sigmas if im.prior_sigmas is not None else np.full(len(im.values), np.inf)
        units = im.param_units or ("",) * len(im.values)
        for n, u, v, v0, sd, s0 in zip(im.param_names, units, im.values, im.nominal, im.sigmas, prior):
            rows.append({"image": im.id, "sensor": im.sensor, "parameter": n, "unit": u,
                         "correction": f"{v - v0:.4g}", "sd": f"{sd:.3g}",
                         "prior_sd": "free" if not np.isfinite(s0) else f"{s0:.3g}"})
    return {"title": "Adjusted parameters (correction = adjusted - a priori)",
            "note": "Sigmas are a-priori covariances propagated to the solution (not scaled by the variance "
                    "factor).", "columns": ["image", "sensor", "parameter", "unit", "correction", "sd", "prior_sd"],
            "rows": rows}


MAX_REPORT_ROWS = 200  # rows of a per-observation table in report.html/md (report.json has them all)


def _rejected_section(rejected, dropped) -> dict | None:
    """The rejected and dropped observations, one row each (the first MAX_REPORT_ROWS)."""
    rows = [{"index": str(e["index"]), "point": e["point"], "image": e["image"],
             "residual (px)": f"{np.hypot(*e['residual_px']):.3g}", "statistic": f"{e['statistic']:.3g}",
             "p_value": f"{e['p_value']:.2g}", "why": "blunder" if e["located"] else
             "blunder not located: the point's every ray"} for e in rejected]
    rows += [{"index": str(e["index"]), "point": e["point"], "image": e["image"], "residual (px)": "",
              "statistic": "", "p_value": "", "why": "dropped: its point kept fewer than two rays"} for e in dropped]
    if not rows:
        return None
    more = len(rows) - MAX_REPORT_ROWS
    return {"title": "Rejected and dropped observations",
            "note": "index: the observation's position in the block file's observations list. "
                    + (f"The first {MAX_REPORT_ROWS} of {len(rows)}; report.json lists all." if more > 0 else ""),
            "columns": ["index", "point", "image", "residual (px)", "statistic", "p_value", "why"],
            "rows": rows[:MAX_REPORT_ROWS]}


def _models_section(refined) -> dict | None:
    """How each adjusted model was written: folded exactly, re-fitted (with its error) or rigorous."""
    if not refined:
        return None
    def px(v):
        return "" if v is None else f"{v:.3g}"
    rows = [{"image": e["image"], "sensor": e["sensor"], "written as": e["how"],
             "re-fit RMS (px)": px(e["refit_rms_px"]) if e["how"] == "re-fitted RPC" else "",
             "regenerated RPC RMS (px)": px(e["regenerated_rpc_rms_px"]),
             "files": ", ".join(Path(f).name for f in e["files"])} for e in refined]
    return {"title": "Adjusted models written",
            "note": "An RPC correction is folded into the coefficients exactly where its form allows, else a "
                    "cubic is re-fitted to the compensated model (RMS on a check grid between the fit's "
                    "nodes); a regenerated RPC of a rigorous model (--write-rpc) carries its own fit RMS.",
            "columns": ["image", "sensor", "written as", "re-fit RMS (px)", "regenerated RPC RMS (px)", "files"],
            "rows": rows}


def _warnings_section(warnings) -> dict | None:
    """The warnings a user must read before trusting the numbers, one row each."""
    if not warnings:
        return None
    return {"title": "Warnings", "note": "Read these before using the numbers below.", "columns": ["warning"],
            "rows": [{"warning": w} for w in warnings]}


def _variance_section(r) -> dict | None:
    """Variance components: the estimated factor of each group's assumed sigmas."""
    if not r.variance_components:
        return None
    rows = [{"group": c.group, "factor": f"{c.factor:.3g}", "sd": f"{c.sd:.2g}", "redundancy": f"{c.redundancy:.1f}",
             "reweighted": "yes" if c.applied else "no", "note": c.note} for c in r.variance_components]
    return {"title": "Variance components",
            "note": "Estimated variance factor of each group's assumed sigmas (1 when they are right; the sigmas are "
                    "sqrt(factor) times the assumed ones). Covariances: " + r.covariance_basis + ".",
            "columns": ["group", "factor", "sd", "redundancy", "reweighted", "note"], "rows": rows}


def _prior_dominated_section(r) -> dict | None:
    """Combinations the observations determine less than their priors do (their values are the prior's)."""
    if not r.prior_dominated:
        return None
    rows = [{"image": w.group, "posterior/prior variance": f"{w.variance_ratio:.2f}",
             "combination (per prior sigma)": w.description} for w in r.prior_dominated]
    return {"title": "Combinations determined by the priors, not the data",
            "note": "The observations carry less information on these combinations than their a-priori sigmas "
                    "(posterior variance above half the prior's): their estimates and sigmas reflect the priors. "
                    "Add GCPs or images with other geometry to determine them.",
            "columns": ["image", "posterior/prior variance", "combination (per prior sigma)"], "rows": rows}


# library parameter names in messages -> the command-line options (or plain words) a user knows
_CLI_WORDS = {"`n_layers`": "--layers", "`snooping_alpha`": "--alpha", "`min_angle_deg`": "--min-angle-deg",
              "`regularization`": "--regularization", "`tol_px`": "--tol-px", "`den_tol`": "the denominator tolerance",
              "`rank_rtol`": "the rank tolerance", " (see `domain_margin`)": "",
              "`lat_off`": "LAT_OFF", "`long_off`": "LONG_OFF", "`line_den_coeff`": "LINE_DEN_COEFF",
              "`samp_den_coeff`": "SAMP_DEN_COEFF", "variance_components='test'": "--variance-components test",
              "must be None, 'gcv', 'lcurve' or a number >= 0": "must be gcv, lcurve or a number >= 0"}


def _cli_words(msg: str) -> str:
    for k, v in _CLI_WORDS.items():
        msg = msg.replace(k, v)
    return msg


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sensorgraph")
    except PackageNotFoundError:  # a source tree that is not installed
        return "(not installed)"


def _at_least(n, most=None):
    """An argparse type: an integer >= n (and <= ``most``: grids beyond it would not fit in memory)."""
    def parse(text):
        try:
            x = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if x < n:
            raise argparse.ArgumentTypeError(f"must be >= {n}, got {text!r}")
        if most is not None and x > most:
            raise argparse.ArgumentTypeError(f"must be <= {most}, got {text!r}")
        return x
    parse.__name__ = f"integer >= {n}"
    return parse


def _float_in(lo, hi, what, *, open_lo=False, open_hi=False):
    """An argparse type: a finite number in [lo, hi] (open ends as asked); ``what`` describes the range."""
    def parse(text):
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        inside = (lo < x if open_lo else lo <= x) and (x < hi if open_hi else x <= hi)
        if not (np.isfinite(x) and inside):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return x
    return parse


# a measurement sigma in pixels (SIGMA_PX_RANGE); an angle; a localisation tolerance (below 1e-10 px double
# precision cannot tell a converged point on a 40,000-pixel image); a significance level
_sigma_px = _float_in(*SIGMA_PX_RANGE, f"a number of pixels in {SIGMA_PX_RANGE[0]:g}..{SIGMA_PX_RANGE[1]:g}")
_angle_deg = _float_in(0.0, 90.0, "in [0, 90) degrees", open_hi=True)
_tolerance_px = _float_in(1e-10, 1.0, "in 1e-10..1 pixels")
_probability = _float_in(0.0, 1.0, "between 0 and 1", open_lo=True, open_hi=True)
# a significance level: above 0.1 a test rejects a tenth of good observations by design
_significance = _float_in(0.0, 0.1, "a significance level in (0, 0.1] (0.001 is usual)", open_lo=True)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="sensorgraph",
        description="Photogrammetric adjustment with honest uncertainty. Units: degrees (WGS84), "
        "metres above the WGS84 ellipsoid, pixels with (0, 0) the centre of the top-left pixel.",
    )
    p.add_argument("--version", action="version", version=f"sensorgraph {_version()}")
    p.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    p.add_argument("--quiet", action="store_true", help="no progress lines on standard error")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    rpc = sub.add_parser("rpc", help="rational polynomial camera tools")
    rs = rpc.add_subparsers(dest="rpc_command", required=True, metavar="{info,check,project,localize,convert}")

    a = rs.add_parser("info", help="summarise an RPC file (any supported format)")
    a.add_argument("file", help="RPC file: _rpc.txt, .RPB, ISD XML, DIMAP, ALOS, GDAL VRT/JSON, SatNeRF JSON")
    a.set_defaults(func=_cmd_info)

    a = rs.add_parser("check", help="localise a grid of image points and project them back")
    a.add_argument("file")
    a.add_argument("--grid", type=_at_least(2, 1000), default=21, help="points per image axis, 2..1000 (default 21)")
    a.add_argument("--layers", type=_at_least(1, 100), default=5,
                   help="height layers over the model's range, 1..100 (default 5)")
    a.add_argument("--tol-px", type=_tolerance_px, default=1e-8, help="localisation tolerance, pixels, "
                   "1e-10..1 (default 1e-8)")
    a.set_defaults(func=_cmd_check)

    a = rs.add_parser("project", help="ground to image; CSV columns lon_deg,lat_deg,h_m in, col_px,row_px out")
    a.add_argument("file")
    a.add_argument("--csv", help="input CSV with header lon_deg,lat_deg,h_m")
    a.add_argument("--lon-deg", dest="lon_deg", type=float, nargs="+", help="longitudes, degrees")
    a.add_argument("--lat-deg", dest="lat_deg", type=float, nargs="+", help="latitudes, degrees")
    a.add_argument("--h-m", dest="h_m", type=float, nargs="+", help="heights, metres above the WGS84 ellipsoid")
    a.add_argument("--out", help="output CSV (default: standard output)")
    a.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    a.set_defaults(func=_cmd_project)

    a = rs.add_parser("localize", help="image to ground at given heights; CSV columns col_px,row_px,h_m in")
    a.add_argument("file")
    a.add_argument("--csv", help="input CSV with header col_px,row_px,h_m")
    a.add_argument("--col-px", dest="col_px", type=float, nargs="+", help="columns (samples), pixels")
    a.add_argument("--row-px", dest="row_px", type=float, nargs="+", help="rows (lines), pixels")
    a.add_argument("--h-m", dest="h_m", type=float, nargs="+", help="heights, metres above the WGS84 ellipsoid")
    a.add_argument("--tol-px", type=_tolerance_px, default=1e-8, help="tolerance, pixels, 1e-10..1 (default 1e-8)")
    a.add_argument("--out", help="output CSV (default: standard output)")
    a.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    a.set_defaults(func=_cmd_localize)

    a = rs.add_parser("convert", help="write an RPC in another format")
    a.add_argument("file")
    a.add_argument("out")
    a.add_argument("--overwrite", action="store_true", help="replace an existing OUT file")
    a.add_argument("--to", choices=("txt", "rpb", "gdal-json"), required=True,
                   help="_rpc.txt, DigitalGlobe .RPB, or a JSON of GDAL RPC metadata strings")
    a.set_defaults(func=_cmd_convert)

    a = sub.add_parser(
        "intersect",
        help="ground points (with covariances) from their image coordinates in two or more RPC images",
        description="Space intersection. Measurements: CSV with columns point_id, image (0-based index into the "
        "--rpc list), col_px, row_px and optionally sigma_px (pixels, (0, 0) = centre of the top-left pixel), one "
        "row per measurement; or one row per point with point_id, col_px_k, row_px_k per image k (as refine reads). "
        "Output: lon_deg, lat_deg (WGS84), h_m (above the ellipsoid), sigmas and covariance terms in metres "
        "(east/north/up at each point), the intersection angle, residual RMS, a status per point, the "
        "chi-square test of each point's residuals (chi2, dof, p_value, flag), and a-posteriori sigmas "
        "(sigma_*_post_m: scaled by the variance factor of the unflagged points, when they have 10 or more "
        "degrees of freedom). Exit status 1 when some points "
        "could not be intersected or fail the test (their rows say why).",
    )
    a.add_argument("--rpc", action="append", required=True, help="RPC file of an image; repeat, in image order")
    a.add_argument("--csv", required=True, help="measurements CSV (see above)")
    a.add_argument("--sigma-px", type=_sigma_px, default=None,
                   help="pixel sigma when the CSV has no sigma_px (default 1)")
    a.add_argument("--alpha", type=_significance, default=0.001,
                   help="significance of the per-point chi-square test of the residuals (default 0.001): points "
                        "that fail it are flagged (column flag) and the exit status is 1")
    a.add_argument("--min-angle-deg", type=_angle_deg, default=1.0,
                   help="refuse points whose rays meet at less than this, degrees (default 1)")
    a.add_argument("--out", help="output .csv or .geojson (default: CSV on standard output)")
    a.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    a.add_argument("--output-datum", default="ellipsoid", metavar="{ellipsoid,egm96}",
                   help="ellipsoid (default): heights h_m above the WGS84 ellipsoid only; egm96: also a column "
                        "(GeoJSON: property) H_egm96_m, the height above the EGM96 geoid (GeoJSON geometry stays "
                        "ellipsoidal, as RFC 7946 requires)")
    a.set_defaults(func=_cmd_intersect)

    from .locate_cli import add_locate_parser  # imports this module: registered here, not at the top

    add_locate_parser(sub)

    a = sub.add_parser(
        "refine",
        help="refine vendor RPCs with ground control (bias compensation, re-fit, ground polynomial)",
        description="Refine one or more RPC images with GCPs (and tie/check points). GCP file: CSV with id, "
        "lon_deg, lat_deg, h_m[, sigma_e_m, sigma_n_m, sigma_u_m][, role][, datum] and col_px_k, row_px_k per "
        "image k (0-based, in --rpc order), or GeoJSON points with properties ji = [col, row] (pixel centres) or "
        "images = {k: [col, row]}. Heights are above the WGS84 ellipsoid unless --vertical-datum egm96 or a "
        "datum of egm96 says they are above the EGM96 geoid; they are converted to ellipsoidal heights on reading. "
        "Writes the refined models (same format as the input where a writer exists, "
        "else _rpc.txt) and DIR/report.json (gcp_rms_px_before/after, loo_rms_px, parameters with sd, "
        "check-point RMSE/CE90/LE90, the vertical datum of the inputs).",
    )
    a.add_argument("rpc", nargs="+", help="RPC files, one per image")
    a.add_argument("--gcps", required=True, help="CSV or GeoJSON of ground points and measurements")
    a.add_argument("--method", default="shift",
                   choices=("shift", "shift-drift", "affine", "refit", "ground-poly1", "ground-poly2"))
    a.add_argument("--out", required=True, help="output folder")
    a.add_argument("--format", choices=("txt", "rpb", "gdal-json"), help="output RPC format (default: as input)")
    a.add_argument("--vertical-datum", default="ellipsoid", metavar="{ellipsoid,egm96}",
                   help="datum of the GCP heights h_m: ellipsoid (WGS84, default) or egm96 (above the EGM96 geoid); "
                        "a `datum` column (CSV) or property (GeoJSON) overrides it per point")
    a.add_argument("--crs", default=None,
                   help="CRS of the CSV's ground coordinates, any pyproj input (e.g. EPSG:32631): columns x, y in "
                        "its units instead of lon_deg, lat_deg (default: WGS84 degrees)")
    a.add_argument("--no-priors", action="store_true",
                   help="no a-priori sigmas on the corrections (then each image needs enough GCPs)")
    a.add_argument("--sigma-px", type=_sigma_px, default=None,
                   help="image measurement sigma, pixels, where the GCP file has no `sigma_px` (default 1, "
                        "with a warning)")
    a.add_argument("--overwrite", action="store_true", help="write into a non-empty --out folder")
    a.add_argument("--no-loo", action="store_true",
                   help="skip the leave-one-out GCP residuals (closed form from the solved block: milliseconds "
                        "per GCP)")
    a.add_argument("--variance-components", default="test", choices=("test", "always", "off"),
                   help="estimate the sigma of each observation group (each image's measurements, the GCP "
                        "coordinates, the priors) and reweight: `test` (default) where the data contradict the "
                        "assumed sigma, `always` wherever estimable, `off` report only")
    a.set_defaults(func=_cmd_refine)

    a = sub.add_parser(
        "triangulate",
        help="multi-sensor block adjustment (RPC, frame, pushbroom, ephemeris, orbit, usgscsm) with blunder detection "
        "and a report",
        description="Reads a block file (JSON, format sensorgraph-block/2 or /1: images with their sensor kind "
        "(rpc, frame, pushbroom, ephemeris, orbit, csm: usgscsm ISDs or model states, any body), models and "
        "adjustable parameters, points (gcp/check/tie) and "
        "image measurements; see estimation.triangulation), adjusts it in one GTSAM problem with a robust start "
        "and data snooping, and writes the adjusted models in their support formats (DIR/models), points.csv, "
        "and the accuracy report (report.html/json/md and figures) with the corrections per image and the "
        "combinations the data leave to the priors.",
    )
    a.add_argument("block", help="block JSON file")
    a.add_argument("--out", required=True, help="output folder")
    a.add_argument("--robust", choices=("huber", "cauchy", "none"), default="huber",
                   help="robust loss of the first stage (default huber)")
    a.add_argument("--alpha", type=_significance, default=None,
                   help="data-snooping significance level, 0 < alpha <= 0.1 (default 0.001)")
    a.add_argument("--no-snooping", action="store_true", help="no blunder tests")
    a.add_argument("--write-rpc", action="store_true",
                   help="also write an RPC (_rpc.txt, fitted to the adjusted model, Tao and Hu) for every rigorous "
                        "image, for GDAL users")
    a.add_argument("--overwrite", action="store_true", help="write into a non-empty --out folder")
    a.add_argument("--sigma-px", type=_sigma_px, default=None,
                   help="image measurement sigma, pixels, of the observations without `sigma_px` (default 1, with "
                        "a warning)")
    a.add_argument("--variance-components", default="off", choices=("off", "test", "always"),
                   help="the measurement sigma of each sensor kind is always estimated and reported; `test` re-runs "
                        "the adjustment with the sigmas the data contradict replaced by their estimates, `always` "
                        "with every estimable one (default off: the assumed sigmas)")
    a.set_defaults(func=_cmd_triangulate)

    a = sub.add_parser("fit-rpc", help="fit an RPC of a chosen order/form to an RPC (terrain-independent grid)",
                       description="Tao and Hu's terrain-independent fit: a 3-D grid of virtual control points "
                       "over the image box and height range of FILE, solved for the chosen form; prints the check-grid "
                       "error (pixels) and writes the model (.RPB, .json = GDAL metadata, else _rpc.txt).")
    a.add_argument("file", help="input RPC (any supported format)")
    a.add_argument("out", help="output file: .rpb (DigitalGlobe), .json (GDAL RPC metadata) or .txt (_rpc.txt)")
    a.add_argument("--overwrite", action="store_true", help="replace an existing OUT file")
    a.add_argument("--order", type=int, choices=(1, 2, 3), default=3)
    a.add_argument("--same-denominator", action="store_true", help="common denominator (order 1: the DLT)")
    a.add_argument("--layers", type=_at_least(1, 100), default=5, help="elevation layers, 1..100 (default 5)")
    a.add_argument("--grid", type=_at_least(2, 300), default=10,
                   help="grid points per image axis per layer, 2..300 (default 10)")
    a.add_argument("--method", choices=("direct", "iterative"), default="direct")
    a.add_argument("--regularization", type=_regularization, default=None,
                   help="none (default), gcv, lcurve, or a Tikhonov weight")
    a.set_defaults(func=_cmd_fit_rpc)

    a = sub.add_parser("demo", help="the complete job on bundled Pleiades data: refine, intersect, report",
                       description="Simulated vendor bias on the real Pleiades-1A tri-stereo RPCs bundled with the "
                       "package; GCPs, tie and check points; refinement; intersection; an accuracy report "
                       "(HTML, JSON, Markdown, figures) written to --out, named at the end. About 10 s.")
    a.add_argument("--out", default="sensorgraph_demo", help="output folder (default ./sensorgraph_demo)")
    a.add_argument("--seed", type=_at_least(0), default=2013, help="random seed, an integer >= 0 (default 2013)")
    a.add_argument("--overwrite", action="store_true", help="write into a non-empty --out folder")
    a.set_defaults(func=_cmd_demo)

    a = sub.add_parser("study", help="run a study or benchmark by name (options after the name go to it)",
                       description="Studies: " + ", ".join(sorted(STUDIES)) + ". Pass -h after the name for its "
                       "options, e.g. `sensorgraph study refinement-methods -h`. A study's --out folder must be new or empty "
                       "unless --overwrite is given.")
    a.add_argument("name", nargs="?", help="study name")
    a.add_argument("study_args", nargs=argparse.REMAINDER, help="options for the study")
    a.set_defaults(func=_cmd_study)
    _global_flags_everywhere(p)
    return p


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error (the option and what is wrong, then where the help is)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _global_flags_everywhere(parser) -> None:
    """--quiet and --debug after the subcommand too (``sensorgraph triangulate B --quiet``): added to
    every subparser with no default of their own, so the top-level default stands when absent."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                names = {o for a in sp._actions for o in a.option_strings}
                for flag, help_ in (("--quiet", "no progress lines on standard error"),
                                    ("--debug", "show the traceback of an internal error")):
                    if flag not in names:
                        sp.add_argument(flag, action="store_true", default=argparse.SUPPRESS, help=help_)
                _global_flags_everywhere(sp)


def main(argv: list[str] | None = None) -> int:
    """Run a subcommand; returns the exit status.

    0 done; 1 the computation failed or some results are bad (their rows or the
    report say which); 2 bad input or usage (one line naming the file, line, field
    or id); 141 the reader of standard output went away (``| head``). Tracebacks
    only with ``--debug``.
    """
    import signal

    def _terminate(signum, frame):  # SIGTERM cleans up (staging files and folders) as Ctrl-C does
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not in the main thread: leave the handler alone
        signal.signal(signal.SIGTERM, _terminate)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # usage errors (2), --help and --version (0): argparse has printed them
        return int(exc.code or 0)
    try:
        return args.func(args)
    except CLIError as exc:
        print(f"sensorgraph: error: {_cli_words(str(exc))}", file=sys.stderr)
        return EXIT_USAGE
    except CommandFailed as exc:
        print(f"sensorgraph: failed: {_cli_words(str(exc))}", file=sys.stderr)
        return EXIT_FAILED
    except BrokenPipeError:
        # stop quietly; point stdout at /dev/null so that the interpreter's final flush cannot fail again
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_PIPE
    except KeyboardInterrupt:
        print("sensorgraph: interrupted (nothing written)", file=sys.stderr)
        return 130
    except OSError as exc:
        if args.debug:
            raise
        import errno

        out = getattr(args, "out", None)
        full = exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EIO)
        if exc.filename is not None:
            where = _public_name(str(exc.filename))
        elif full and out:
            where = f"writing {out}"
        else:
            where = "standard output or error"
        print(f"sensorgraph: {'failed' if full else 'error'}: {where}: {exc.strerror or exc}"
              + (" (nothing was left half-written)" if full else ""), file=sys.stderr)
        return EXIT_FAILED if full else EXIT_USAGE
    except Exception as exc:  # an internal error: one line, the traceback with --debug
        if args.debug:
            raise
        print(f"sensorgraph: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the "
              "traceback, and please report it)", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
