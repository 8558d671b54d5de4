"""Study: Di, Ma and Li (2003), Table 3 for Data Set I -- which frame-camera parameters do
layered and flat control determine, and why?

Question
    The paper recovers an aerial frame camera from RPC-generated control in
    five scenarios (EO + IO; EO + f given x0, y0; EO + x0, y0 given f; EO
    given IO; IO given EO) from control on four elevation layers (13 x 14 image
    grid each, 728 points) and on a flat plane (182 points), and reports "Very
    Good" everywhere except "Failure" for EO + IO and "Sensitive (to initial
    values)" for EO + f on the plane. Do we reproduce the ten cells, what are
    the degenerate directions in physical units, and where does the pattern
    hold as the tilt, the image noise and the layers' elevation range change
    (the paper states neither tilt nor noise)?
Model and truth
    `studies.scenes.aerial_frame_camera` (Data Set I: f = 153.28 mm, 9280 x
    9280 pixels of 25 um, 3066 m above the ground; its default attitude
    omega = 0.01, phi = -0.015 rad is a 1.03 deg tilt), no distortion. Control
    points: the image grid localised on the layers (default 600 m apart in
    all: -200, 0, 200, 400 m) or on the plane Z = 0 of the local frame, the
    pixels perturbed by Gaussian noise (default 0.1 px, also the weight).
    Initial values: the truth perturbed by up to 50 m, 2 deg (omega, phi), 5
    deg (kappa), 5 mm (f), 0.5 mm (x0, y0); the same amounts are the start
    perturbations of the multi-start (`estimation.identifiability.analyse`).
Method
    EO scenarios: `estimation.resection.resect_frame` (GTSAM) from a
    perturbed start, its `Marginals` as the Laplace covariance; IO given EO:
    least squares. Then `estimation.identifiability.analyse`: Fisher
    eigen-structure, unweighted and start-weighted multi-start, MCMC (emcee,
    whitened coordinates) against the Laplace sds. Verdicts: "determined"
    (Very Good), "sensitive" (Sensitive), "undetermined" (Failure), with the
    thresholds of `estimation.identifiability.Thresholds`. A sweep varies one
    knob at a time from the base case (least squares instead of GTSAM, no
    MCMC).
Run
    ``python -m studies.flat_plane_frame [--out DIR] [--seed S] [--quick]``.
    Writes ``flat_plane_frame.csv`` (the ten cells), ``_parameters.csv``
    (per parameter: truth, optimum, Laplace and MCMC mean, sd, 16/50/84 %,
    start dependence, verdict), ``_sweep.csv``, ``.md``, ``.json`` (all of
    it, with the Laplace and MCMC correlation matrices) and corner plots
    ``corner_*.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from .study_args import count, positive, seed

SCENARIOS = ("eo+io", "eo+f", "eo+pp", "eo", "io")
SCENARIO_TEXT = {
    "eo+io": "EO + f, x0, y0", "eo+f": "EO + f given x0, y0", "eo+pp": "EO + x0, y0 given f",
    "eo": "EO given IO", "io": "IO given EO",
}
CONTROLS = ("layers", "plane")
PAPER_TABLE_3 = {(c, s): "determined" for c in CONTROLS for s in SCENARIOS}
PAPER_TABLE_3[("plane", "eo+io")] = "undetermined"
PAPER_TABLE_3[("plane", "eo+f")] = "sensitive"
"""Di et al. (2003), Table 3 (Data Set I) in our verdict words (`PAPER_WORDS` gives theirs)."""

DEFAULT_DELTAS = {
    "X_m": 50.0, "Y_m": 50.0, "Z_m": 50.0,
    "omega_rad": float(np.radians(2.0)), "phi_rad": float(np.radians(2.0)), "kappa_rad": float(np.radians(5.0)),
    "f_mm": 5.0, "x0_mm": 0.5, "y0_mm": 0.5,
}
"""Initial-value errors (largest, per parameter) of the resection starts and the multi-start."""

GRID = (13, 14)  # image grid per layer: 13 columns x 14 rows (Di et al.: 182 points per layer)
N_LAYERS = 4
BASE_TILT_AZIMUTH = float(np.arctan2(-0.015, 0.01))  # direction of the scenes camera's tilt (omega, phi)

SWEEP = {"tilt_deg": (0.0, 0.25, 3.0, 10.0), "sigma_px": (0.3, 1.0), "layer_range_m": (1.0, 10.0, 100.0, 1500.0)}
SWEEP_QUICK = {"tilt_deg": (0.0, 10.0)}


# ------------------------------------------------------------------ the scene
def camera(tilt_deg: float | None = None):
    """The Data Set I camera; ``tilt_deg`` rescales its (omega, phi) tilt keeping its direction (None: as is)."""
    from studies.scenes import aerial_frame_camera

    if tilt_deg is None:
        return aerial_frame_camera()
    t = np.radians(float(tilt_deg))
    return aerial_frame_camera(opk_rad=(t * np.cos(BASE_TILT_AZIMUTH), t * np.sin(BASE_TILT_AZIMUTH), 0.3))


def tilt_of(cam) -> float:
    """Angle between the optical axis and the vertical, degrees."""
    return float(np.degrees(np.arccos(np.clip(-cam.image_R_local[2] @ [0.0, 0.0, -1.0], -1.0, 1.0))))


def layer_heights(range_m: float, n: int = N_LAYERS) -> np.ndarray:
    """``n`` layers over ``range_m`` with the ground (0) one third up: 600 m gives -200, 0, 200, 400."""
    return np.linspace(0.0, range_m, n) - range_m / 3.0


def control(cam, heights_m, grid=GRID):
    """The image grid (``grid`` = columns, rows over the whole image) localised on each height: (N, 3), col, row."""
    cols = np.linspace(0.0, cam.io.n_cols - 1.0, grid[0])
    rows = np.linspace(0.0, cam.io.n_rows - 1.0, grid[1])
    C, R = (a.ravel() for a in np.meshgrid(cols, rows))
    P = np.concatenate([cam.localize(C, R, float(h)) for h in heights_m])
    return P, np.tile(C, len(heights_m)), np.tile(R, len(heights_m))


# ------------------------------------------------------------------ one cell
def _perturbed(cam, names, deltas, rng):
    """The camera with the parameters ``names`` perturbed by deltas * U(-1, 1) (a resection start)."""
    from factors.frame import EO_PARAMS, IO_PARAMS, FrameCamera

    eo, io = cam.eo_vector(), cam.io.vector()
    for nm in names:
        dv = deltas[nm] * rng.uniform(-1.0, 1.0)
        if nm in EO_PARAMS:
            eo[EO_PARAMS.index(nm)] += dv
        else:
            io[IO_PARAMS.index(nm)] += dv
    return FrameCamera(cam.io.with_vector(io), eo[:3], eo[3:])


def _refine_somewhere(problem, start_theta, notes):
    """Least squares from the perturbed start, else from the truth (a null ridge has no unique optimum)."""
    from estimation.identifiability import refine

    for theta, where in ((start_theta, "the start"), (problem.theta_hat, "the truth")):
        try:
            out = refine(problem, theta)
        except (RuntimeError, ValueError) as exc:
            notes["solver"] += f"; least squares from {where} failed ({str(exc)[:60]})"
            continue
        notes["solver"] += f"; least squares from {where}" if notes["solver"] else f"least squares from {where}"
        return out
    notes["solver"] += "; analysed at the truth"
    return problem


def evaluate(truth_cam, P, col, row, scenario, *, sigma_px, deltas, rng, mcmc=False, n_starts=None,
             mcmc_options=None, label="", gtsam=True):
    """Solve one scenario and analyse its identifiability.

    EO scenarios are solved by `resect_frame` (GTSAM, its Marginals the
    Laplace covariance) when ``gtsam``, else, like IO given EO, by least
    squares on the numpy residuals (faster: the sweep). Returns
    (IdentifiabilityReport, dict of notes: the solver's outcome and GTSAM's
    agreement with the numpy Fisher information and least squares).
    """
    from estimation.degeneracy import RankDeficiencyError
    from estimation.identifiability import analyse, frame_problem, laplace_covariance, refine, resection_laplace
    from estimation.recovery import FRAME_SCENARIOS
    from estimation.resection import resect_frame
    from factors.frame import IO_PARAMS

    kw = FRAME_SCENARIOS[scenario]
    problem = frame_problem(truth_cam, P, col, row, sigma_px=sigma_px, label=label, **kw)
    problem = replace(problem, truth=problem.theta_hat.copy())
    start = _perturbed(truth_cam, problem.names, deltas, rng)
    idx = [IO_PARAMS.index(n) for n in kw["io_free"]]
    start_theta = np.concatenate([start.eo_vector() if kw["eo_free"] else [], start.io.vector()[idx]])
    notes = {"solver": "", "gtsam_vs_fisher_sd": None, "gtsam_vs_lsq_sd": None}
    cov = None
    if kw["eo_free"] and gtsam:
        try:
            res = resect_frame(start, P, col, row, sigma_px=sigma_px, io_free=kw["io_free"])
        except RankDeficiencyError as exc:
            d = exc.directions[0]
            notes["solver"] = f"GTSAM refused: RankDeficiencyError [{d.description}] (rel. eig. {d.relative:.1e})"
            problem = _refine_somewhere(problem, start_theta, notes)
        except (ValueError, RuntimeError) as exc:  # e.g. LM wandered to f < 0 along the ridge
            notes["solver"] = f"GTSAM failed from the start: {type(exc).__name__}: {str(exc)[:80]}"
            problem = _refine_somewhere(problem, start_theta, notes)
        else:
            theta_hat, cov = resection_laplace(res)
            problem = problem.with_theta_hat(theta_hat)
            notes["solver"] = f"GTSAM LM, {res.iterations} iterations" + ("" if res.converged else " (cap)")
            cov_np, _, _ = laplace_covariance(problem.information())
            sd_g, sd_n = np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov_np))
            notes["gtsam_vs_fisher_sd"] = float(np.max(np.abs(sd_g / sd_n - 1.0)))
            notes["gtsam_vs_lsq_sd"] = float(np.max(np.abs(refine(problem).theta_hat - theta_hat) / sd_n))
    else:
        problem = _refine_somewhere(problem, start_theta, notes)
    rep = analyse(problem, deltas, rng=rng, cov=cov, n_starts=n_starts, mcmc=mcmc, mcmc_options=mcmc_options)
    return rep, notes


def table_3(cam, *, sigma_px, layer_range_m, deltas, rng, mcmc_cells=(), n_starts=None, mcmc_options=None,
            cells=None, gtsam=True):
    """The ten cells (or ``cells``) for one configuration: list of (control, scenario, report, notes)."""
    sets = {"layers": layer_heights(layer_range_m), "plane": np.array([0.0])}
    out = []
    wanted = [(c, s) for c in CONTROLS for s in SCENARIOS] if cells is None else list(cells)
    for ctl in CONTROLS:
        if not any(c == ctl for c, _ in wanted):
            continue
        P, c0, r0 = control(cam, sets[ctl])
        noise = rng.standard_normal((2, c0.size))
        col, row = cam.project(P)
        col, row = col + sigma_px * noise[0], row + sigma_px * noise[1]
        for scen in SCENARIOS:
            if (ctl, scen) not in wanted:
                continue
            rep, notes = evaluate(cam, P, col, row, scen, sigma_px=sigma_px, deltas=deltas, rng=rng,
                                  mcmc=(ctl, scen) in mcmc_cells, n_starts=n_starts, mcmc_options=mcmc_options,
                                  label=f"{ctl}: {SCENARIO_TEXT[scen]}", gtsam=gtsam)
            out.append((ctl, scen, rep, notes))
    return out


def cell_row(ctl, scen, rep, notes, config) -> dict:
    """The summary of one cell for the CSV/Markdown."""
    from estimation.identifiability import PAPER_WORDS

    w = rep.weak[0]
    worst = int(np.argmax(rep.dependence))
    ratio = rep.mcmc_sd_ratio
    paper = PAPER_TABLE_3[(ctl, scen)]
    return {
        **config, "control": ctl, "scenario": scen, "unknowns": SCENARIO_TEXT[scen], "n_points": None,
        "verdict": rep.verdict, "words": PAPER_WORDS[rep.verdict], "paper": PAPER_WORDS[paper],
        "match": rep.verdict == paper,
        "min_relative_eigenvalue": float(rep.relative_eigenvalues[0]),
        "weakest_direction": w.description, "sd_along_weakest": float(w.sd_pivot), "weakest_pivot": w.pivot,
        "max_dependence": float(rep.dependence[worst]), "max_dependence_parameter": rep.names[worst],
        "mcmc_sd_over_laplace_min": None if ratio is None else float(np.min(ratio)),
        "mcmc_sd_over_laplace_max": None if ratio is None else float(np.max(ratio)),
        "mcmc": rep.mcmc_note, "solver": notes["solver"], "gtsam_vs_fisher_sd": notes["gtsam_vs_fisher_sd"],
        "gtsam_vs_lsq_sd": notes["gtsam_vs_lsq_sd"], "reasons": " | ".join(rep.reasons),
    }


# ------------------------------------------------------------------ output
def _corr(cov):
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    s = np.where(s > 0, s, 1.0)
    return cov / np.outer(s, s)


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_csv(path, rows):
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def markdown(cells, sweep, config) -> str:
    """Table 3 as the paper lays it out, the reasons, and the sweep."""
    by = {(r["control"], r["scenario"]): r for r in cells}
    lines = [
        "# Di, Ma and Li (2003), Table 3, Data Set I: frame camera from layered and flat control", "",
        f"Tilt {config['tilt_deg']:.2f} deg, noise {config['sigma_px']} px, layers over "
        f"{config['layer_range_m']:g} m ({N_LAYERS} layers, {GRID[0]} x {GRID[1]} each), plane Z = 0; seed "
        f"{config['seed']}. Verdict (paper's word in brackets); a * marks a cell that differs.", "",
        "| unknowns | multiple layers | flat plane |", "|---|---|---|",
    ]
    for s in SCENARIOS:
        cellv = []
        for c in CONTROLS:
            r = by.get((c, s))
            cellv.append("-" if r is None else f"{r['words']} ({r['paper']}){'' if r['match'] else ' *'}")
        lines.append(f"| {SCENARIO_TEXT[s]} | " + " | ".join(cellv) + " |")
    lines += ["", "## Why: the least-determined direction of each cell (data information, physical units)", "",
              "| control | unknowns | rel. eigenvalue | weakest direction | sd along it | max start dependence |"
              " MCMC sd / Laplace sd |", "|---|---|---|---|---|---|---|"]
    for r in cells:
        sd = "inf (null)" if r["sd_along_weakest"] is None or not np.isfinite(r["sd_along_weakest"]) else \
            f"{r['sd_along_weakest']:.3g} of {r['weakest_pivot']}"
        ratio = "-" if r["mcmc_sd_over_laplace_min"] is None else \
            f"{r['mcmc_sd_over_laplace_min']:.3f} - {r['mcmc_sd_over_laplace_max']:.3f}"
        lines.append(f"| {r['control']} | {r['unknowns']} | {r['min_relative_eigenvalue']:.1e} | "
                     f"{r['weakest_direction']} | {sd} | {r['max_dependence']:.2g} ({r['max_dependence_parameter']})"
                     f" | {ratio} |")
    lines += ["", "Reasons of the cells that are not determined:", ""]
    lines += [f"- {r['control']}, {r['unknowns']}: {r['reasons']}" for r in cells if r["reasons"]]
    if sweep:
        keys = [f"{c}:{s}" for c in CONTROLS for s in SCENARIOS]
        lines += ["", "## Sweep (one knob at a time from the base case; D = Very Good, S = Sensitive, "
                  "F = Failure, . = not evaluated)", "",
                  "| knob | value | " + " | ".join(keys) + " | matches the paper |",
                  "|---|---|" + "---|" * len(keys) + "---|"]
        for r in sweep:
            lines.append(f"| {r['knob']} | {r['value']:g} | " + " | ".join(r.get(k, ".") for k in keys)
                         + f" | {r['matches_paper']} |")
    return "\n".join(lines) + "\n"


def run(args):
    from estimation.identifiability import corner_plot

    rng = np.random.default_rng(args.seed)
    cam = camera(args.tilt_deg)
    base = {"tilt_deg": tilt_of(cam), "sigma_px": args.sigma_px, "layer_range_m": args.layer_range_m,
            "seed": args.seed}
    n_starts = 10 if args.quick else None
    if args.no_mcmc:
        mcmc_cells = ()
    elif args.quick:
        mcmc_cells = (("layers", "io"),)
    else:
        mcmc_cells = tuple((c, s) for c in CONTROLS for s in SCENARIOS)
    mcmc_options = {"max_steps": args.max_steps, "progress": not args.quick}
    cells = table_3(cam, sigma_px=args.sigma_px, layer_range_m=args.layer_range_m, deltas=DEFAULT_DELTAS,
                    rng=rng, mcmc_cells=mcmc_cells, n_starts=n_starts, mcmc_options=mcmc_options)
    rows, params, matrices = [], [], []
    for ctl, scen, rep, notes in cells:
        r = cell_row(ctl, scen, rep, notes, base)
        r["n_points"] = (N_LAYERS if ctl == "layers" else 1) * GRID[0] * GRID[1]
        rows.append(r)
        params += [{"control": ctl, "scenario": scen, **p} for p in rep.rows()]
        matrices.append({"control": ctl, "scenario": scen, "names": rep.names,
                         "laplace_corr": _corr(rep.cov_laplace).tolist(),
                         "mcmc_corr": None if rep.mcmc is None else rep.mcmc.corr.tolist(),
                         "relative_eigenvalues": rep.relative_eigenvalues.tolist()})
    sweep = []
    grid = SWEEP_QUICK if args.quick else SWEEP
    if not args.no_sweep:
        for knob, values in grid.items():
            for v in values:
                cfg = {"tilt_deg": args.tilt_deg, "sigma_px": args.sigma_px, "layer_range_m": args.layer_range_m}
                cfg[knob] = v
                c2 = camera(cfg["tilt_deg"])
                which = [(c, s) for c in CONTROLS for s in SCENARIOS]
                if knob == "layer_range_m":
                    which = [(c, s) for c, s in which if c == "layers"]
                if args.quick:
                    which = [(c, s) for c, s in which if c == "plane" and s in ("eo+io", "eo+f", "eo+pp")]
                out = table_3(c2, sigma_px=cfg["sigma_px"], layer_range_m=cfg["layer_range_m"],
                              deltas=DEFAULT_DELTAS, rng=np.random.default_rng(args.seed), n_starts=n_starts,
                              cells=which, gtsam=False)
                srow = {"knob": knob, "value": float(v), "tilt_deg": tilt_of(c2)}
                match = True
                for ctl, scen, rep, _ in out:
                    srow[f"{ctl}:{scen}"] = {"determined": "D", "sensitive": "S", "undetermined": "F"}[rep.verdict]
                    srow[f"{ctl}:{scen}:weakest"] = rep.weak[0].description
                    srow[f"{ctl}:{scen}:max_dependence"] = float(np.max(rep.dependence))
                    match &= rep.verdict == PAPER_TABLE_3[(ctl, scen)]
                srow["matches_paper"] = bool(match)
                sweep.append(srow)
                print(f"sweep {knob} = {v:g}: " + " ".join(f"{c}:{s}={srow[f'{c}:{s}']}" for c, s, _, _ in out))
    figures = []
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for ctl, scen, rep, _ in cells:
            if rep.mcmc is not None and (args.quick or (ctl, scen) in (("plane", "eo+f"), ("layers", "eo+io"))):
                path = out / f"corner_{ctl}_{scen.replace('+', '_')}.png"
                scale = [1e-3 if u == "rad" else 1.0 for u in rep.units]
                corner_plot(rep.mcmc, path, truths=rep.truth, scale=scale, title=rep.label)
                figures.append(path.name)
    return {"config": base, "cells": rows, "parameters": params, "matrices": matrices, "sweep": sweep,
            "figures": figures, "deltas": DEFAULT_DELTAS}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sigma-px", type=positive, default=0.1, help="image noise and weight, pixels (default 0.1)")
    p.add_argument("--tilt-deg", type=float, default=None,
                   help="camera tilt, degrees, in the direction of the scenes camera's (default: its 1.03)")
    p.add_argument("--layer-range-m", type=float, default=600.0,
                   help="elevation range of the four layers, metres (default 600: -200, 0, 200, 400)")
    p.add_argument("--max-steps", type=count, default=20_000, help="MCMC step cap per cell (default 20000)")
    p.add_argument("--no-mcmc", action="store_true", help="skip the MCMC")
    p.add_argument("--no-sweep", action="store_true", help="skip the sweep")
    p.add_argument("--seed", type=seed, default=0, help="seed of the noise, starts and MCMC (default 0)")
    p.add_argument("--quick", action="store_true",
                   help="the ten cells with MCMC on one, and a two-value tilt sweep of the plane (seconds)")
    p.add_argument("--out", help="output folder for the CSV, Markdown, JSON and PNG")
    args = p.parse_args(argv)
    print(f"seed {args.seed}")
    res = run(args)
    md = markdown(res["cells"], res["sweep"], res["config"])
    print(md)
    if args.out:
        out = Path(args.out)
        write_csv(out / "flat_plane_frame.csv", res["cells"])
        write_csv(out / "flat_plane_frame_parameters.csv", res["parameters"])
        if res["sweep"]:
            write_csv(out / "flat_plane_frame_sweep.csv", res["sweep"])
        (out / "flat_plane_frame.md").write_text(md)
        (out / "flat_plane_frame.json").write_text(json.dumps(_json_safe(res), indent=1))
    return res


if __name__ == "__main__":
    main()
