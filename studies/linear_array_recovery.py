"""Study: Di, Ma and Li (2003), Tables 4 and 5 -- what do layered and flat control determine of a
linear-array (pushbroom) camera, for one scan line and for a segment with cubic EO polynomials?

Question
    Table 4 recovers the exterior orientation of one scan line, Table 5 the
    EO polynomials (and interior parameters) of an image segment, from
    control on several elevation layers or on flat terrain. Which unknowns
    are determined, which only weakly ("sensitive to initial values"), which
    not at all, and what are the degenerate combinations in physical units?
Model and truth
    The HRSC-like nadir array of `studies.scenes.hrsc_like_three_line`
    (airborne, 3000 m, f = 175 mm, 5184 detectors of 7 um, 30,000 lines,
    cubic EO with a gentle wobble: 24 coefficients). One line: the centre
    line, 15 points across the array per height. Segment: a 7 x 7 image
    grid (5 % margins) per height. Layers at -100, 50 and 200 m, or the
    plane Z = 0. Image noise 0.1 px (also the weight).
Method
    One line: `estimation.recovery.resect_line_eo` (EO, IO known) and, for the
    IO scenarios, least squares on `estimation.identifiability.pushbroom_line_problem`
    (a line at fixed time is a frame camera). Segment: least squares on
    `estimation.identifiability.pushbroom_problem` (or, with ``--gtsam``,
    `estimation.resection.resect_pushbroom` and its `Marginals` as the
    Laplace covariance) from EO constants off by up to 20 m / 5 mrad and f
    by 0.5 mm; the scenarios of `estimation.recovery.PUSHBROOM_SCENARIOS`. Then
    `estimation.identifiability.analyse` with start perturbations of 20 m, 5
    mrad (coefficient k of an element: that over (T/2)^k, T the segment's
    duration), 0.5 mm (f) and 0.07 mm = 10 detectors (y0, x_offset). MCMC
    (emcee, whitened) on the line cells; on the segment only with
    ``--mcmc-segment`` (each walker projects through the line condition:
    minutes per cell).
Run
    ``python -m studies.linear_array_recovery [--out DIR] [--seed S] [--quick]``.
    Writes ``linear_array_recovery.csv``, ``_parameters.csv``, ``.md``,
    ``.json`` and a corner plot of the layered line EO.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from studies.flat_plane_frame import _json_safe, write_csv
from .study_args import count, positive, seed

CONTROLS = ("layers", "plane")
HEIGHTS = {"layers": (-100.0, 50.0, 200.0), "plane": (0.0,)}
LINE_SCENARIOS = {"line: EO": (), "line: EO + f": ("f_mm",), "line: EO + f + y0": ("f_mm", "y0_mm")}
SEGMENT_SCENARIOS = {
    "segment: EO": "eo", "segment: EO + f": "eo+f", "segment: EO + f + y0": "eo+f+y0",
    "segment: EO + f + y0 + x_offset": "eo+f+y0+x_offset",
}
ELEMENT_DELTAS = (20.0, 20.0, 20.0, 5e-3, 5e-3, 5e-3)  # m, m, m, rad, rad, rad: start errors of the EO
IO_DELTAS = {"f_mm": 0.5, "y0_mm": 0.07, "x_offset_mm": 0.07, "curvature_per_mm": 1e-6}
N_LINE_POINTS = 15
GRID = 7
MARGIN = 0.05


def sensor():
    """The HRSC-like nadir array (truth)."""
    from studies.scenes import hrsc_like_three_line

    return hrsc_like_three_line()[1]


def segment_deltas(cam, io_free) -> np.ndarray:
    """Start perturbations of the EO coefficients (element delta / (T/2)^k) and of the free IO."""
    half = 0.5 * cam.n_rows * cam.line_period_s
    K = cam.eo.n_terms
    eo = np.array([[d / half**k for k in range(K)] for d in ELEMENT_DELTAS]).ravel()
    return np.concatenate([eo, [IO_DELTAS[n] for n in io_free]])


def line_cell(cam, ctl, scen, *, sigma_px, rng, mcmc, n_starts, mcmc_options):
    from estimation.degeneracy import RankDeficiencyError
    from estimation.identifiability import analyse, pushbroom_line_problem
    from estimation.recovery import resect_line_eo

    io_free = LINE_SCENARIOS[scen]
    row = 0.5 * (cam.n_rows - 1)
    cols = np.linspace(0.0, cam.io.n_cols - 1.0, N_LINE_POINTS)
    P = np.concatenate([cam.localize(cols, np.full(cols.size, row), h) for h in HEIGHTS[ctl]])
    col = np.tile(cols, len(HEIGHTS[ctl])) + sigma_px * rng.standard_normal(cols.size * len(HEIGHTS[ctl]))
    problem = pushbroom_line_problem(cam, row, P, col, sigma_px=sigma_px, io_free=io_free,
                                     label=f"{ctl}: {scen}")
    problem = replace(problem, truth=problem.theta_hat.copy())
    deltas = np.concatenate([ELEMENT_DELTAS, [IO_DELTAS[n] for n in io_free]])
    start = problem.theta_hat + deltas * rng.uniform(-1.0, 1.0, problem.n)
    note = ""
    if not io_free:
        try:
            res = resect_line_eo(cam, row, P, col, eo0=start[:6], sigma_px=sigma_px, rank_rel_tol=1e-12)
            problem = problem.with_theta_hat(res.eo)
            note = f"resect_line_eo, {res.iterations} iterations"
        except RankDeficiencyError as exc:
            note = f"resect_line_eo refused: [{exc.directions[0].description}]"
    if not note or "refused" in note:
        problem, how = _least_squares(problem, start)
        note = (note + "; " if note else "") + how
    rep = analyse(problem, deltas, rng=rng, n_starts=n_starts, mcmc=mcmc, mcmc_options=mcmc_options)
    return rep, note, P.shape[0]


def _least_squares(problem, start):
    from estimation.identifiability import refine

    for theta, where in ((start, "the start"), (problem.theta_hat, "the truth")):
        try:
            return refine(problem, theta), f"least squares from {where}"
        except (RuntimeError, ValueError):
            continue
    return problem, "analysed at the truth (least squares failed)"


def segment_cell(cam, ctl, scen, *, sigma_px, rng, mcmc, n_starts, mcmc_options, gtsam=False, max_nfev=100):
    from estimation.degeneracy import RankDeficiencyError
    from estimation.identifiability import analyse, pushbroom_problem
    from estimation.recovery import PUSHBROOM_SCENARIOS
    from estimation.resection import resect_pushbroom
    from factors.pushbroom import IO_PARAMS as PB_IO

    io_free = PUSHBROOM_SCENARIOS[SEGMENT_SCENARIOS[scen]]
    nr, nc = cam.n_rows, cam.io.n_cols
    cols = np.linspace(MARGIN * (nc - 1), (1 - MARGIN) * (nc - 1), GRID)
    rows = np.linspace(MARGIN * (nr - 1), (1 - MARGIN) * (nr - 1), GRID)
    C, R = (a.ravel() for a in np.meshgrid(cols, rows))
    P = np.concatenate([cam.localize(C, R, h) for h in HEIGHTS[ctl]])
    c, r = cam.project(P)
    noise = sigma_px * rng.standard_normal((2, c.size))
    c, r = c + noise[0], r + noise[1]
    problem = pushbroom_problem(cam, P, c, r, sigma_px=sigma_px, io_free=io_free, label=f"{ctl}: {scen}")
    problem = replace(problem, truth=problem.theta_hat.copy())
    deltas = segment_deltas(cam, io_free)
    # the start: constant EO offsets and IO errors (as an initial camera would have), higher terms exact
    pert = np.zeros(problem.n)
    K = cam.eo.n_terms
    pert[0:6 * K:K] = np.asarray(ELEMENT_DELTAS) * rng.uniform(-1.0, 1.0, 6)
    pert[6 * K:] = deltas[6 * K:] * rng.uniform(-1.0, 1.0, len(io_free))
    start = problem.theta_hat + pert
    v = cam.io.vector()
    v[[PB_IO.index(n) for n in io_free]] = start[6 * K:]
    cam0 = cam.with_eo_vector(start[:6 * K]).with_io_vector(v)
    cov = None
    if not gtsam:
        problem, note = _least_squares(problem, start)
        rep = analyse(problem, deltas, rng=rng, n_starts=n_starts, max_nfev=max_nfev, mcmc=mcmc,
                      mcmc_options=mcmc_options)
        return rep, note, P.shape[0]
    try:
        res = resect_pushbroom(cam0, P, c, r, sigma_px=sigma_px, io_free=io_free)
        theta = np.concatenate([res.camera.eo.vector(), res.camera.io.vector()[[PB_IO.index(n) for n in io_free]]])
        problem, cov = problem.with_theta_hat(theta), res.cov
        note = f"GTSAM resect_pushbroom, {res.iterations} iterations"
    except RankDeficiencyError as exc:
        d = exc.directions[0]
        note = f"GTSAM refused: RankDeficiencyError [{d.description}] (rel. eig. {d.relative:.1e})"
        problem, how = _least_squares(problem, start)
        note += "; " + how
    rep = analyse(problem, deltas, rng=rng, cov=cov, n_starts=n_starts, max_nfev=max_nfev, mcmc=mcmc,
                  mcmc_options=mcmc_options)
    return rep, note, P.shape[0]


def cell_row(ctl, scen, rep, note, n_points) -> dict:
    from estimation.identifiability import PAPER_WORDS

    w = rep.weak[0]
    worst = int(np.argmax(rep.dependence))
    ratio = rep.mcmc_sd_ratio
    return {
        "control": ctl, "scenario": scen, "n_points": n_points, "n_parameters": len(rep.names),
        "verdict": rep.verdict, "words": PAPER_WORDS[rep.verdict],
        "min_relative_eigenvalue": float(rep.relative_eigenvalues[0]), "weakest_direction": w.description,
        "sd_along_weakest": float(w.sd_pivot), "weakest_pivot": w.pivot,
        "max_dependence": float(rep.dependence[worst]), "max_dependence_parameter": rep.names[worst],
        "dependence_measured": rep.weighted_starts.dependence is not None,
        "mcmc_sd_over_laplace_min": None if ratio is None else float(np.min(ratio)),
        "mcmc_sd_over_laplace_max": None if ratio is None else float(np.max(ratio)),
        "mcmc": rep.mcmc_note, "solver": note, "reasons": " | ".join(rep.reasons),
    }


def markdown(rows, config) -> str:
    by = {(r["control"], r["scenario"]): r for r in rows}
    scen = list(dict.fromkeys(r["scenario"] for r in rows))
    lines = [
        "# Di, Ma and Li (2003), Tables 4 and 5 pattern: a linear array from layered and flat control", "",
        f"HRSC-like nadir array, noise {config['sigma_px']} px, layers {HEIGHTS['layers']} m, plane Z = 0; "
        f"seed {config['seed']}.", "",
        "| unknowns | multiple layers | flat plane |", "|---|---|---|",
    ]
    for s in scen:
        lines.append(f"| {s} | " + " | ".join(by[(c, s)]["words"] if (c, s) in by else "-" for c in CONTROLS) + " |")
    lines += ["", "## Why (data information, physical units)", "",
              "| control | unknowns | rel. eigenvalue | weakest direction | sd along it | max start dependence |"
              " MCMC sd / Laplace sd |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        sd = "inf (null)" if r["sd_along_weakest"] is None or not np.isfinite(r["sd_along_weakest"]) else \
            f"{r['sd_along_weakest']:.3g} of {r['weakest_pivot']}"
        ratio = "-" if r["mcmc_sd_over_laplace_min"] is None else \
            f"{r['mcmc_sd_over_laplace_min']:.3f} - {r['mcmc_sd_over_laplace_max']:.3f}"
        dep = f"{r['max_dependence']:.2g} ({r['max_dependence_parameter']})" + (
            "" if r["dependence_measured"] else ", linear")
        lines.append(f"| {r['control']} | {r['scenario']} | {r['min_relative_eigenvalue']:.1e} | "
                     f"{r['weakest_direction']} | {sd} | {dep} | {ratio} |")
    return "\n".join(lines) + "\n"


def run(args):
    from estimation.identifiability import corner_plot

    rng = np.random.default_rng(args.seed)
    cam = sensor()
    config = {"sigma_px": args.sigma_px, "seed": args.seed}
    opts = {"max_steps": args.max_steps, "progress": not args.quick}
    rows, params, figures, reports = [], [], [], []
    for ctl in CONTROLS:
        for scen in LINE_SCENARIOS:
            mcmc = not args.no_mcmc and (not args.quick or (ctl, scen) == ("layers", "line: EO"))
            rep, note, n = line_cell(cam, ctl, scen, sigma_px=args.sigma_px, rng=rng, mcmc=mcmc,
                                     n_starts=None, mcmc_options=opts)
            rows.append(cell_row(ctl, scen, rep, note, n))
            params += [{"control": ctl, "scenario": scen, **p} for p in rep.rows()]
            reports.append((ctl, scen, rep))
            print(f"{ctl:6s} {scen:34s} {rep.verdict}")
        for scen in SEGMENT_SCENARIOS:
            rep, note, n = segment_cell(cam, ctl, scen, sigma_px=args.sigma_px, rng=rng, mcmc=args.mcmc_segment,
                                        n_starts=3 if args.quick else None, mcmc_options=opts, gtsam=args.gtsam,
                                        max_nfev=30 if args.quick else 100)
            rows.append(cell_row(ctl, scen, rep, note, n))
            params += [{"control": ctl, "scenario": scen, **p} for p in rep.rows()]
            print(f"{ctl:6s} {scen:34s} {rep.verdict}")
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for ctl, scen, rep in reports:
            if rep.mcmc is not None and (ctl, scen) == ("layers", "line: EO"):
                path = out / "corner_layers_line_eo.png"
                corner_plot(rep.mcmc, path, truths=rep.truth, title=rep.label,
                            scale=[1e-3 if u == "rad" else 1.0 for u in rep.units])
                figures.append(path.name)
    return {"config": config, "cells": rows, "parameters": params, "figures": figures}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sigma-px", type=positive, default=0.1, help="image noise and weight, pixels (default 0.1)")
    p.add_argument("--max-steps", type=count, default=20_000, help="MCMC step cap per cell (default 20000)")
    p.add_argument("--no-mcmc", action="store_true", help="no MCMC on the line cells")
    p.add_argument("--mcmc-segment", action="store_true", help="MCMC on the segment cells too (slow)")
    p.add_argument("--gtsam", action="store_true",
                   help="solve the segment cells with GTSAM's resect_pushbroom (its Python callbacks project "
                        "point by point: 10-30 s per cell) instead of least squares on the batch residuals")
    p.add_argument("--seed", type=seed, default=0, help="seed of the noise, starts and MCMC (default 0)")
    p.add_argument("--quick", action="store_true",
                   help="three multi-starts of at most 30 evaluations per segment cell (the start dependence "
                        "from the linear theory) and MCMC on the layered line EO only (seconds)")
    p.add_argument("--out", help="output folder for the CSV, Markdown, JSON and PNG")
    args = p.parse_args(argv)
    print(f"seed {args.seed}")
    res = run(args)
    md = markdown(res["cells"], res["config"])
    print(md)
    if args.out:
        out = Path(args.out)
        write_csv(out / "linear_array_recovery.csv", res["cells"])
        write_csv(out / "linear_array_recovery_parameters.csv", res["parameters"])
        (out / "linear_array_recovery.md").write_text(md)
        (out / "linear_array_recovery.json").write_text(json.dumps(_json_safe(res), indent=1))
    return res


if __name__ == "__main__":
    main()
