"""Study: how accurately do generated RPCs replace the sensor they are fitted to?

Question: for terrain-independent RPC generation
(`estimation.fitting.fit_rpc`), how does the accuracy on independent check
points depend on the order (1, 2, 3),
the denominator form (separate or common), the number of elevation layers of
the virtual control grid and the Tikhonov regularisation (none, GCV, L-curve,
fixed weights)? This is the experiment of Tao and Hu (2001), repeated on a
real vendor RPC and on a simulated rigorous pushbroom.

Model: RPCs fitted by the linearised least squares of Tao and Hu on an
image grid (``--grid`` x ``--grid`` nodes) localised on ``n_layers``
equally spaced heights over the sensor's height range.

Truth: the sensor itself. (a) A vendor RPC (default: the Pleiades-1A
calanques full-scene model, a cubic with separate denominators), used as the
rigorous model: a cubic with separate denominators must reproduce it. (b)
`studies.scenes.ikonos_like_pushbroom` (``--pitch-deg``, default 25 deg
forward) in a local ENU frame at (7 E, 45 N, 0 m), heights ``--h-range-m``.
Errors are image distances (pixels) on the check grid of `fit_rpc` (mid-way
between the fitting nodes and layers) and on ``--n-random`` random check
points (uniform over the image box and height range, drawn with ``--seed``).

Outputs in ``--out``: ``rpc_fit_accuracy.csv`` and ``.md`` (the table),
``rpc_fit_accuracy.json`` (all numbers and the settings) and
``rpc_fit_accuracy.png`` (check-grid RMS against order and against the
regularisation weight). Rank-deficient configurations (too few layers for
the height terms of the order: a cubic needs 4 layers, since on 3 layers H^3
= H) are fitted with ``on_rank_deficient="flag"`` and marked.

Run: ``python -m studies.rpc_fit_accuracy --out OUT [--quick]``.

References: Tao, C. V. and Hu, Y. (2001), PE&RS 67(12), 1347-1357.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path

import numpy as np
from .study_args import count, seed

DEFAULT_RPC = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc" / "s2p_phr1a_calanques1_RPC.XML"
FRAME_ORIGIN = (7.0, 45.0, 0.0)

COLUMNS = ("sensor", "order", "denominator", "n_layers", "regularization", "lambda", "rms_fit_px",
           "rms_check_px", "max_check_px", "rms_random_px", "condition_number", "rank_deficient",
           "n_undetermined", "seconds")


def _random_checks(adapter, n, rng):
    """n random (lon, lat, h, col, row) over the adapter's image box and height range."""
    from estimation.fitting import ControlPoints

    c0, c1, r0, r1 = adapter.image_box
    h0, h1 = adapter.h_range_m
    col, row, h = rng.uniform(c0, c1, n), rng.uniform(r0, r1, n), rng.uniform(h0, h1, n)
    lon, lat = adapter.localize(col, row, h)
    c, r = adapter.project(lon, lat, h)
    return ControlPoints(np.asarray(lon), np.asarray(lat), h, np.asarray(c), np.asarray(r))


def _rms_px(model, pts):
    from factors.rpc import DenominatorError

    try:
        c, r = model.project(pts.lon_deg, pts.lat_deg, pts.h_m)
    except DenominatorError:
        return math.inf
    return float(np.sqrt(np.mean((c - pts.col) ** 2 + (r - pts.row) ** 2)))


def _sensors(args):
    from estimation.fitting import as_ground_to_image
    from factors import LocalFrame, read_rpc
    from studies.scenes import ikonos_like_pushbroom

    rpc = read_rpc(args.rpc)
    cam = ikonos_like_pushbroom(args.pitch_deg)
    frame = LocalFrame(*FRAME_ORIGIN)
    return {
        f"vendor RPC ({Path(args.rpc).name})": as_ground_to_image(rpc),
        f"IKONOS-like pushbroom ({args.pitch_deg:g} deg)": as_ground_to_image(cam, frame,
                                                                              h_range_m=tuple(args.h_range_m)),
    }


def run(args) -> dict:
    """Fit every configuration; returns {"rows": [...], "sweep": [...], "settings": {...}}."""
    from estimation.fitting import fit_rpc

    rng = np.random.default_rng(args.seed)
    sensors = _sensors(args)
    if args.quick:
        layers, regs, sweep = (4,), (None, "gcv", 1e-8), (1e-14, 1e-8, 1e-4)
    else:
        layers = (2, 3, 4, 6)
        regs = (None, "gcv", "lcurve", 1e-12, 1e-8, 1e-4)
        sweep = tuple(10.0**e for e in range(-18, 0, 2))
    rows, sweep_rows = [], []
    for name, adapter in sensors.items():
        randoms = _random_checks(adapter, args.n_random, rng)
        for order in (1, 2, 3):
            for same in (False, True):
                for n_layers in layers:
                    for reg in regs:
                        t0 = time.perf_counter()
                        r = fit_rpc(adapter, n_layers=n_layers, grid=args.grid, order=order, same_denominator=same,
                                    regularization=reg, on_rank_deficient="flag")
                        rows.append({
                            "sensor": name, "order": order, "denominator": "common" if same else "separate",
                            "n_layers": n_layers, "regularization": "none" if reg is None else str(reg),
                            "lambda": max(r.regularization_weight), "rms_fit_px": r.rms_fit_px,
                            "rms_check_px": r.rms_check_px, "max_check_px": r.max_check_px,
                            "rms_random_px": _rms_px(r.model, randoms),
                            "condition_number": max(r.condition_number), "rank_deficient": r.rank_deficient,
                            "n_undetermined": len(r.undetermined_terms),
                            "seconds": time.perf_counter() - t0,
                        })
        n_layers = max(layers)
        for lam in sweep:  # check error against the regularisation weight: cubic, separate denominators
            r = fit_rpc(adapter, n_layers=n_layers, grid=args.grid, regularization=lam, on_rank_deficient="flag")
            sweep_rows.append({"sensor": name, "lambda": lam, "rms_check_px": r.rms_check_px})
    return {"rows": rows, "sweep": sweep_rows,
            "settings": {"rpc": str(args.rpc), "pitch_deg": args.pitch_deg, "h_range_m": list(args.h_range_m),
                         "grid": args.grid, "n_random": args.n_random, "seed": args.seed, "quick": args.quick,
                         "layers": list(layers), "frame_origin": list(FRAME_ORIGIN)}}


def _fmt(v):
    if isinstance(v, bool):
        return "yes" if v else ""
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def markdown_table(rows) -> str:
    head = "| " + " | ".join(COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    return "\n".join([head, sep] + ["| " + " | ".join(_fmt(r[c]) for c in COLUMNS) + " |" for r in rows])


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    n_layers = max(res["settings"]["layers"])
    floor = 1e-13  # to show exact fits on a log axis
    for sensor in dict.fromkeys(r["sensor"] for r in res["rows"]):
        for form, style in (("separate", "-o"), ("common", "--s")):
            pts = [r for r in res["rows"] if r["sensor"] == sensor and r["denominator"] == form
                   and r["n_layers"] == n_layers and r["regularization"] == "none"]
            ax1.semilogy([r["order"] for r in pts], [max(r["rms_check_px"], floor) for r in pts], style,
                         label=f"{sensor}, {form}")
        sw = [r for r in res["sweep"] if r["sensor"] == sensor]
        ax2.loglog([r["lambda"] for r in sw], [max(r["rms_check_px"], floor) for r in sw], "-o", label=sensor)
    ax1.set_xticks([1, 2, 3])
    ax1.set_xlabel("order")
    ax1.set_ylabel("check-grid RMS (px)")
    ax1.set_title(f"no regularisation, {n_layers} layers")
    ax1.legend(fontsize=7)
    ax2.set_xlabel("Tikhonov weight lambda (column-scaled design)")
    ax2.set_ylabel("check-grid RMS (px)")
    ax2.set_title("cubic, separate denominators")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rpc", default=str(DEFAULT_RPC), help="vendor RPC file used as the truth (any read_rpc format)")
    p.add_argument("--pitch-deg", type=float, default=25.0, help="pushbroom forward pitch, degrees (default 25)")
    p.add_argument("--h-range-m", type=float, nargs=2, default=(0.0, 1000.0), metavar=("H_MIN", "H_MAX"),
                   help="pushbroom height range, metres above the ellipsoid (default 0 1000)")
    p.add_argument("--grid", type=count, default=None, help="image grid nodes per axis (default 10, quick 6)")
    p.add_argument("--n-random", type=count, default=None, help="random check points (default 500, quick 100)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the random check points (default 0)")
    p.add_argument("--quick", action="store_true", help="a reduced table that runs in a few seconds")
    p.add_argument("--out", help="output folder for the CSV, Markdown, JSON and PNG")
    args = p.parse_args(argv)
    if not abs(args.pitch_deg) < 60.0:
        p.error(f"--pitch-deg: the simulated pushbroom's forward pitch must be within +-60 degrees (beyond, its rays "
                f"graze the ground), got {args.pitch_deg:g}")
    if not args.h_range_m[0] < args.h_range_m[1]:
        p.error(f"--h-range-m: H_MIN {args.h_range_m[0]:g} must be below H_MAX {args.h_range_m[1]:g}")
    if args.grid is not None and args.grid < 2:
        p.error(f"--grid: at least 2 nodes per axis, got {args.grid}")
    if args.grid is None:
        args.grid = 6 if args.quick else 10
    if args.n_random is None:
        args.n_random = 100 if args.quick else 500
    print(f"seed {args.seed}")
    res = run(args)
    table = markdown_table(res["rows"])
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "rpc_fit_accuracy.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows(res["rows"])
        (out / "rpc_fit_accuracy.md").write_text(
            "RPC fit accuracy (check points independent of the fitting grid; pixels)\n\n" + table + "\n")
        (out / "rpc_fit_accuracy.json").write_text(json.dumps(_json_safe(res), indent=1))
        plot(res, out / "rpc_fit_accuracy.png")
    return res


if __name__ == "__main__":
    main()
