"""The demo a new user runs first: refine biased Pleiades RPCs with GCPs, intersect, report.

On the real Pleiades-1A tri-stereo RPCs bundled with the package
(`studies/data/`), treated as the truth: the "vendor" models are the truth
with a simulated pointing bias (about 10 m per image), the ground points are
simulated over the common footprint (GCPs, tie points, check points) with
0.5 px image noise. The demo writes the inputs in the formats users have
(`_rpc.txt` models, a GCP/measurement CSV), refines the models (image-space
shift, GCPs, ties), writes the refined RPCs, intersects every point with the
refined models (with covariances), and writes the accuracy report
(HTML/JSON/Markdown and figures). Seeded; about 10 seconds.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

__all__ = ["DEMO_DATA", "run_demo"]

DEMO_DATA = Path(__file__).resolve().parents[1] / "studies" / "data"


def run_demo(out_dir="sensorgraph_demo", *, seed: int = 2013, n_gcp: int = 5, n_tie: int = 30, n_check: int = 12,
             sigma_px: float = 0.5, bias_m: float = 10.0, verbose: bool = True, announce_dir=None,
             say=print) -> dict:
    """Run the demo; returns a dict of output paths and headline numbers.

    ``announce_dir``: the folder the last printed line names (default ``out_dir``), for a
    caller that writes into a staging folder and moves its files there afterwards; ``say``
    prints each line (default `print`; a caller may hold them until its folder is in place)."""
    from factors import read_rpc, write_rpc_txt
    from .simulate import biased_rpc, rpc_block

    from .intersection import intersect
    from .refinement import CheckPointStats, ground_sample_distance_m, refine_compensation
    from .report import accuracy_report, to_markdown, write_report

    out = Path(out_dir)
    (out / "inputs").mkdir(parents=True, exist_ok=True)
    (out / "refined").mkdir(parents=True, exist_ok=True)
    files = sorted(DEMO_DATA.glob("s2p_phr1a_calanques*_RPC.XML"))
    if len(files) != 3:
        raise FileNotFoundError(f"the bundled demo RPCs are missing from {DEMO_DATA}")
    truth = [read_rpc(f) for f in files]
    rng = np.random.default_rng(seed)
    gsd = ground_sample_distance_m(truth[0])
    bias_px = rng.normal(0.0, bias_m / gsd, (3, 2))
    vendor = [biased_rpc(m, b) for m, b in zip(truth, bias_px)]
    pts, obs = rpc_block(truth, rng, n_gcp=n_gcp, n_check=n_check, n_tie=n_tie, sigma_px=sigma_px)

    # inputs, as a user would have them
    vendor_files = []
    for k, m in enumerate(vendor):
        f = out / "inputs" / f"vendor_image{k}_rpc.txt"
        write_rpc_txt(m, f)
        vendor_files.append(str(f))
    with open(out / "inputs" / "gcps.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "lon_deg", "lat_deg", "h_m", "role"] + [f"{c}_px_{k}" for k in range(3) for c in ("col", "row")])
        for i, pid in enumerate(pts.ids):
            cells = []
            for k in range(3):
                s = (obs.point == i) & (obs.image == k)
                cells += [repr(float(obs.col[s][0])), repr(float(obs.row[s][0]))]
            w.writerow([pid, repr(float(pts.lon_deg[i])), repr(float(pts.lat_deg[i])), repr(float(pts.h_m[i])),
                        pts.role[i]] + cells)

    res = refine_compensation(vendor, pts, obs, form="shift")
    refined = []
    for k, m in enumerate(res.models):
        f = out / "refined" / f"image{k}_refined_rpc.txt"
        write_rpc_txt(m, f)
        refined.append(m)

    # intersect every point with the refined models (GCPs too: their errors are the control table)
    N = len(pts.ids)
    col = np.full((N, 3), np.nan)
    row = np.full((N, 3), np.nan)
    col[obs.point, obs.image] = obs.col
    row[obs.point, obs.image] = obs.row
    it = intersect(refined, col, row, sigma_px=sigma_px)
    from factors import metres_per_degree

    m_lon, m_lat = metres_per_degree(pts.lat_deg, pts.h_m)
    err = np.stack([(it.lon_deg - pts.lon_deg) * m_lon, (it.lat_deg - pts.lat_deg) * m_lat, it.h_m - pts.h_m], -1)
    with open(out / "points.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "role", "lon_deg", "lat_deg", "h_m", "sigma_e_m", "sigma_n_m", "sigma_u_m"])
        for i, pid in enumerate(pts.ids):
            w.writerow([pid, pts.role[i], repr(float(it.lon_deg[i])), repr(float(it.lat_deg[i])),
                        repr(float(it.h_m[i]))] + [f"{s:.4f}" for s in it.sigma_enu_m[i]])
    g = np.flatnonzero(pts.role == "gcp")
    from .accuracy import ce90_empirical, ce90_predicted, le90_empirical, le90_predicted, rmse

    C = it.cov_enu_m2[g]
    control = CheckPointStats(
        tuple(pts.ids[i] for i in g), err[g], C, rmse(err[g], axis=0), ce90_empirical(err[g, 0], err[g, 1]),
        le90_empirical(err[g, 2]), float(np.mean(ce90_predicted(C[:, :2, :2]))),
        float(np.mean(le90_predicted(C[:, 2, 2]))), np.einsum("ni,nij,nj->n", err[g], np.linalg.inv(C), err[g]))
    adjusted = pts.role[obs.point] != "check"
    rep = accuracy_report(
        title="sensorgraph demo: Pleiades tri-stereo, vendor bias refined with GCPs",
        check=res.check, control=control,
        residuals_px=it.residuals_px[obs.point, obs.image][adjusted],
        image_index=obs.image[adjusted], image_names=[f.name for f in files], sensor_names=["Pleiades-1A"] * 3,
        sigma_px=obs.sigma_px[adjusted], positions_px=np.column_stack([obs.col, obs.row])[adjusted],
        variance_factor=res.variance_factor,
        dof=res.dof,
        extra={
            "simulated_bias_px": bias_px.tolist(),
            "estimated_shift_px": res.params_px.tolist(),
            "estimated_shift_sd_px": res.sigma_px.tolist(),
            "gcp_rms_px_before": res.gcp_rms_px_before, "gcp_rms_px_after": res.gcp_rms_px_after,
            "loo_rms_px": res.loo_rms_px, "seed": seed, "sigma_px": sigma_px,
        },
    )
    paths = write_report(rep, out)
    if verbose:
        say(to_markdown(rep))
        say(f"simulated vendor bias (px): {np.round(bias_px, 2).tolist()}; estimated: "
            f"{np.round(res.params_px, 2).tolist()}")
        say(f"report written to {(Path(announce_dir or out) / Path(paths['html']).name).resolve()}")
    return {"out": str(out), **paths, "check_rmse_enu_m": res.check.rmse_enu_m.tolist(),
            "gcp_rms_px_before": res.gcp_rms_px_before, "gcp_rms_px_after": res.gcp_rms_px_after}
