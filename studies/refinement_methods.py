"""Study: how well do the RPC refinement methods repair biased vendor models, as a function
of the number of GCPs?

Question
    Check-point accuracy (RMSE per axis, CE90/LE90, and whether the predicted
    covariance is honest: mean NEES) of image-space compensation (shift,
    shift-drift, affine), ground-polynomial correction (orders 1, 2) and
    coefficient re-fitting, with 0, 1, 2, 4 and 9 GCPs.
Model and truth
    Part A: the real Pleiades-1A tri-stereo RPCs (calanques 1-3) and the
    Pleiades-1B pair are the truth; the "vendor" models are the truth biased by
    a shift drawn from N(0, 10 m / GSD) per image and coordinate plus a drift
    along the lines (re-fitted into a cubic), so the vendor models are wrong by
    about 10 m as delivered. GCPs, tie and check points over the common
    footprint, image noise 0.5 px.
    Part B (Di, Ma and Li 2003, Table 1 pattern): an IKONOS-like along-track
    stereo pair (pushbroom at +-25 deg, RPCs fitted to it) over flat terrain;
    with few GCPs, correcting the derived ground coordinates (Di et al.'s
    method 2) beats re-fitting the RPC coefficients (method 1).
Run
    ``python -m studies.refinement_methods [--out DIR] [--trials N] [--seed S] [--quick]``.
    Writes ``refinement_methods.csv``, ``.md``, ``.json`` and ``refinement_methods.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from .study_args import count, seed

RPC_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc"
BLOCKS = {
    "pleiades_tri": [f"s2p_phr1a_calanques{i}_RPC.XML" for i in (1, 2, 3)],
    "pleiades_pair": [f"s2p_phr1a_calanques{i}_RPC.XML" for i in (1, 3)],
}
METHODS = ("shift", "shift-drift", "affine", "ground-poly1", "ground-poly2", "refit")


def _vendor(truth, rng, gsd_m, bias_m=10.0, drift_px=2.0):
    """Biased vendor models: a shift of N(0, bias_m/GSD) px and a drift of N(0, drift_px) px along the lines."""
    from estimation.refinement import refit_compensated

    out = []
    for m in truth:
        s = rng.normal(0.0, bias_m / gsd_m, 2)
        d = rng.normal(0.0, drift_px, 2)
        # the vendor predicts truth - bias: its compensation is +bias
        vm, _ = refit_compensated(m, -np.array([s[0], d[0], s[1], d[1]]), "shift-drift", n_layers=5, grid=9)
        out.append(vm)
    return out


def _run_method(method, vendor, pts, obs):
    from estimation.refinement import refine_compensation, refine_ground_polynomial, refine_refit

    if method in ("shift", "shift-drift", "affine"):
        return refine_compensation(vendor, pts, obs, form=method, leave_one_out=False, refit=False).check
    if method.startswith("ground-poly"):
        return refine_ground_polynomial(vendor, pts, obs, order=int(method[-1])).check
    return refine_refit(vendor, pts, obs, min_gcps=False).check


def part_a(trials, gcp_counts, rng, blocks=BLOCKS, methods=METHODS, n_check=20, n_tie=10, sigma_px=0.5):
    from estimation.refinement import MIN_GCPS, ground_sample_distance_m
    from factors import read_rpc
    from studies.scenes import rpc_block

    rows = []
    for name, files in blocks.items():
        truth = [read_rpc(RPC_DIR / f) for f in files]
        gsd = ground_sample_distance_m(truth[0])
        for n_gcp in gcp_counts:
            errs = {m: [] for m in methods}
            nees = {m: [] for m in methods}
            for _ in range(trials):
                pts, obs = rpc_block(truth, rng, n_gcp=n_gcp, n_check=n_check, n_tie=n_tie, sigma_px=sigma_px)
                vendor = _vendor(truth, rng, gsd)
                for method in methods:
                    if method.startswith("ground-poly") and n_gcp < MIN_GCPS[method]:
                        continue
                    if method == "refit" and n_gcp == 0:
                        continue
                    chk = _run_method(method, vendor, pts, obs)
                    errs[method].append(chk.errors_enu_m)
                    nees[method].append(chk.nees)
            for method in methods:
                if not errs[method]:
                    continue
                e = np.concatenate(errs[method])
                rows.append(dict(
                    block=name, method=method, n_gcp=n_gcp, n_check=int(e.shape[0]),
                    rmse_e_m=float(np.sqrt(np.mean(e[:, 0] ** 2))), rmse_n_m=float(np.sqrt(np.mean(e[:, 1] ** 2))),
                    rmse_u_m=float(np.sqrt(np.mean(e[:, 2] ** 2))),
                    ce90_m=float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 90)),
                    le90_m=float(np.percentile(np.abs(e[:, 2]), 90)),
                    mean_nees=float(np.mean(np.concatenate(nees[method]))),
                ))
    return rows


def part_b(trials, gcp_counts, rng, n_check=30, sigma_px=0.5):
    """Di et al. Table 1 pattern on a simulated IKONOS-like stereo pair over flat terrain."""
    from estimation.fitting import fit_rpc
    from estimation.refinement import BlockObservations, BlockPoints, refine_ground_polynomial, refine_refit
    from factors import LocalFrame
    from studies.scenes import biased_rpc, ikonos_like_pushbroom

    frame = LocalFrame(-82.5, 27.9, 0.0)  # a flat coastal scene
    cams = [ikonos_like_pushbroom(-25.0, n_rows=6000, n_cols=6000), ikonos_like_pushbroom(25.0, n_rows=6000,
                                                                                          n_cols=6000)]
    truth = [fit_rpc(c, frame, h_range_m=(-50.0, 150.0), n_layers=5, grid=10).model for c in cams]
    rows = []
    for n_gcp in gcp_counts:
        res = {"ground-poly1": [], "refit": []}
        nees = {"ground-poly1": [], "refit": []}
        for _ in range(trials):
            n = n_gcp + n_check
            p = np.column_stack([rng.uniform(-2500, 2500, (n, 2)), rng.uniform(-2.0, 2.0, n)])  # flat: +-2 m
            lon, lat, h = frame.enu2geodetic(p)
            role = np.array(["gcp"] * n_gcp + ["check"] * n_check, dtype=object)
            pts = BlockPoints(tuple(f"p{i}" for i in range(n)), lon, lat, h, role, np.zeros((n, 3, 3)))
            pt, im, col, row = [], [], [], []
            for k, m in enumerate(truth):
                c, r = m.project(lon, lat, h)
                pt += list(range(n))
                im += [k] * n
                col += list(c + sigma_px * rng.standard_normal(n))
                row += list(r + sigma_px * rng.standard_normal(n))
            obs = BlockObservations(np.array(pt), np.array(im), np.array(col), np.array(row), np.full(2 * n, sigma_px))
            vendor = [biased_rpc(m, rng.normal(0.0, 10.0, 2)) for m in truth]  # ~10 m at 1 m GSD
            checks = {"refit": refine_refit(vendor, pts, obs, min_gcps=False).check}
            if n_gcp >= 4:
                checks["ground-poly1"] = refine_ground_polynomial(vendor, pts, obs, order=1).check
            for method, chk in checks.items():
                res[method].append(chk.errors_enu_m)
                nees[method].append(chk.nees)
        for method, errs in res.items():
            if errs:
                e = np.concatenate(errs)
                rows.append(dict(block="ikonos_like_flat", method=method, n_gcp=n_gcp, n_check=int(e.shape[0]),
                                 rmse_e_m=float(np.sqrt(np.mean(e[:, 0] ** 2))),
                                 rmse_n_m=float(np.sqrt(np.mean(e[:, 1] ** 2))),
                                 rmse_u_m=float(np.sqrt(np.mean(e[:, 2] ** 2))),
                                 ce90_m=float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 90)),
                                 le90_m=float(np.percentile(np.abs(e[:, 2]), 90)),
                                 mean_nees=float(np.mean(np.concatenate(nees[method])))))
    return rows


COLUMNS = ("block", "method", "n_gcp", "n_check", "rmse_e_m", "rmse_n_m", "rmse_u_m", "ce90_m", "le90_m", "mean_nees")


def to_markdown(rows) -> str:
    out = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        out.append("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in COLUMNS) + " |")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="out/refinement_methods", help="output folder")
    p.add_argument("--trials", type=count, default=None, help="simulated blocks per configuration (default 10)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--quick", action="store_true", help="one trial, GCP counts 0 and 4, pair only (smoke test)")
    a = p.parse_args(argv)
    if a.quick and a.trials is not None:
        p.error("--quick runs one trial: leave out --trials, or leave out --quick")
    a.trials = 10 if a.trials is None else a.trials
    print(f"seed {a.seed}")
    rng = np.random.default_rng(a.seed)
    if a.quick:
        rows = part_a(1, (0, 4), rng, blocks={"pleiades_pair": BLOCKS["pleiades_pair"]},
                      methods=("shift", "ground-poly1"), n_check=8, n_tie=4)
        rows += part_b(1, (4,), rng, n_check=10)
    else:
        rows = part_a(a.trials, (0, 1, 2, 4, 9), rng) + part_b(a.trials, (4, 6, 9), rng)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    md = to_markdown(rows)
    print(md)
    (out / "refinement_methods.md").write_text(md + "\n")
    with open(out / "refinement_methods.csv", "w") as f:
        f.write(",".join(COLUMNS) + "\n")
        for r in rows:
            f.write(",".join(str(r[c]) for c in COLUMNS) + "\n")
    (out / "refinement_methods.json").write_text(json.dumps(rows, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    blocks = sorted({r["block"] for r in rows})
    fig, axes = plt.subplots(1, len(blocks), figsize=(5 * len(blocks), 4), squeeze=False)
    for ax, b in zip(axes[0], blocks):
        for method in METHODS:
            rr = [r for r in rows if r["block"] == b and r["method"] == method]
            if rr:
                ax.plot([r["n_gcp"] for r in rr], [np.hypot(r["rmse_e_m"], r["rmse_n_m"]) for r in rr], "o-",
                        label=method)
        ax.set_yscale("log")
        ax.set_xlabel("GCPs")
        ax.set_ylabel("check-point horizontal RMSE (m)")
        ax.set_title(b)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "refinement_methods.png", dpi=100)
    plt.close(fig)
    return rows


if __name__ == "__main__":
    main()
