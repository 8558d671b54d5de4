"""Study: which corrections of a narrow-field satellite model can a handful of GCPs determine?

Question
    For the 23-parameter ephemeris/attitude correction model (real WorldView-1
    support data, `rpcm_wv01_2017.xml`) and the 26-parameter Keplerian model
    (a simulated SPOT-like scene), with 4, 7 (the seed used about 7) or 15
    GCPs spread over the image, or 7 clustered in one corner: which parameters
    are determined by the data (posterior sd well below the prior sd), which
    are correlated, and what is the least-determined combination?
Model
    Linearised at the nominal model (the Laplace approximation of the
    adjustment with the default a-priori sigmas; exact for the Gaussian
    linear model, and what `gtsam.Marginals` returns at the optimum): the
    information of the GCP observations F = J' J / sigma_px^2 with J from the
    models' analytic Jacobians, the prior P = diag(1 / sigma_prior^2), the
    posterior covariance (F + P)^-1.
Verdicts (per parameter)
    "determined": posterior sd < 0.5 prior sd; "weak": 0.5 - 0.9;
    "prior only": >= 0.9 (the data add almost nothing). The position-angle
    pair column gives, from the data alone, the correlation of the position
    offset and attitude angle that trade most closely when only those two are
    estimated: the narrow-field effect (a tilt of the view is nearly a shift
    of the projection centre).
Run
    ``python -m studies.satellite_correlations [--out DIR] [--sigma-px S] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from .study_args import positive, seed

RPC_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "rpc"


def _gcp_pixels(n_cols, n_rows, n, clustered, rng):
    if clustered:
        c = rng.uniform(0.0, 0.2 * n_cols, n)
        r = rng.uniform(0.0, 0.2 * n_rows, n)
    else:
        k = int(np.ceil(np.sqrt(n)))
        u = (np.arange(k) + 0.5) / k
        cc, rr = np.meshgrid(u * (n_cols - 1), u * (n_rows - 1))
        idx = rng.permutation(cc.size)[:n]
        c, r = cc.ravel()[idx], rr.ravel()[idx]
    return c, r


def pair_correlation(F, i, j):
    """Data-only correlation of parameters i and j when only these two are estimated (the others fixed)."""
    C2 = np.linalg.inv(F[np.ix_([i, j], [i, j])])
    return float(C2[0, 1] / np.sqrt(C2[0, 0] * C2[1, 1]))


def position_angle_pair(F, names, positions, angles):
    """The (position, angle) pair with the largest data-only correlation, and that correlation."""
    best = max(((a, b, pair_correlation(F, names.index(a), names.index(b))) for a in positions for b in angles),
               key=lambda t: abs(t[2]))
    return best


def analyse_information(J, prior_sd, names, sigma_px, positions=(), angles=()):
    """Posterior sds, verdicts, top correlations, the position-angle trade and the weakest data direction."""
    from estimation.degeneracy import undetermined_directions

    Jw = J.reshape(-1, J.shape[-1]) / sigma_px
    F = Jw.T @ Jw
    P = np.diag(1.0 / prior_sd**2)
    C = np.linalg.inv(F + P)
    sd = np.sqrt(np.diag(C))
    ratio = sd / prior_sd
    verdict = np.where(ratio < 0.5, "determined", np.where(ratio < 0.9, "weak", "prior only"))
    R = C / np.outer(sd, sd)
    iu = np.triu_indices(len(names), 1)
    order = np.argsort(-np.abs(R[iu]))[:5]
    top = [(names[iu[0][k]], names[iu[1][k]], float(R[iu][k])) for k in order]
    weakest = undetermined_directions(F, list(names), rel_tol=1.0, scales=prior_sd)[0]
    pa = position_angle_pair(F, list(names), positions, angles) if positions else None
    return dict(sd=sd, ratio=ratio, verdict=verdict, corr=R, top_correlations=top, weakest=weakest.description,
                weakest_relative_eigenvalue=weakest.relative, position_angle=pa)


def ephemeris_case(n, clustered, rng, sigma_px):
    from factors import EPHEMERIS_CORRECTION_NAMES, ephemeris_default_sigmas, read_dg_isd

    m = read_dg_isd(RPC_DIR / "rpcm_wv01_2017.xml")
    n_cols, n_rows = m.support.n_cols, m.support.n_rows
    c, r = _gcp_pixels(n_cols, n_rows, n, clustered, rng)
    h = rng.uniform(0.0, 100.0, n)
    lon, lat = m.localize(c, r, h)
    _, _, _, Jp = m.project_jacobians(lon, lat, h)
    return analyse_information(np.asarray(Jp), ephemeris_default_sigmas(), list(EPHEMERIS_CORRECTION_NAMES), sigma_px,
                               positions=("X_m", "Y_m", "Z_m"), angles=("omega_rad", "phi_rad", "kappa_rad"))


def orbit_case(n, clustered, rng, sigma_px, view_deg=20.0):
    from factors import ORBIT_DEFAULT_SIGMAS, ORBIT_PARAMS
    from studies.orbit_scenes import spot_like_camera

    m = spot_like_camera(view_deg, 5.0, 44.0, 0.0)
    c, r = _gcp_pixels(m.n_cols, m.n_rows, n, clustered, rng)
    h = rng.uniform(0.0, 500.0, n)
    lon, lat = m.localize(c, r, h)
    _, _, _, Jp = m.project_jacobians(lon, lat, h)
    return analyse_information(np.asarray(Jp), np.asarray(ORBIT_DEFAULT_SIGMAS), list(ORBIT_PARAMS), sigma_px,
                               positions=("dx0_m", "dy0_m", "dz0_m"), angles=("view_rad", "roll0_rad", "pitch0_rad"))


CASES = (("spread", 4, False), ("spread", 7, False), ("spread", 15, False), ("clustered", 7, True))


def run(sigma_px=0.5, seed=0, cases=CASES):
    rng = np.random.default_rng(seed)
    rows = []
    for model, fn in (("ephemeris-23 (WorldView-1)", ephemeris_case), ("keplerian-26 (SPOT-like)", orbit_case)):
        for dist, n, clustered in cases:
            a = fn(n, clustered, rng, sigma_px)
            counts = {v: int(np.sum(a["verdict"] == v)) for v in ("determined", "weak", "prior only")}
            rows.append(dict(model=model, gcps=n, distribution=dist, **counts,
                             top_correlation=f"{a['top_correlations'][0][0]} / {a['top_correlations'][0][1]}: "
                                             f"{a['top_correlations'][0][2]:+.4f}",
                             position_angle_pair=f"{a['position_angle'][0]} / {a['position_angle'][1]}: "
                                                 f"{a['position_angle'][2]:+.6f}",
                             weakest_direction=a["weakest"],
                             weakest_relative_eigenvalue=float(a["weakest_relative_eigenvalue"]),
                             _analysis=a))
    return rows


COLUMNS = ("model", "gcps", "distribution", "determined", "weak", "prior only", "top_correlation",
           "position_angle_pair", "weakest_direction", "weakest_relative_eigenvalue")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="out/satellite_correlations", help="output folder")
    p.add_argument("--sigma-px", type=positive, default=0.5, help="image noise, pixels (default 0.5)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--quick", action="store_true", help="only 7 spread and 7 clustered GCPs")
    a = p.parse_args(argv)
    print(f"seed {a.seed}")
    cases = (("spread", 7, False), ("clustered", 7, True)) if a.quick else CASES
    rows = run(a.sigma_px, a.seed, cases)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    md = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        md.append("| " + " | ".join(f"{r[c]:.2e}" if isinstance(r[c], float) else str(r[c]) for c in COLUMNS) + " |")
    text = "\n".join(md)
    print(text)
    (out / "satellite_correlations.md").write_text(text + "\n")
    with open(out / "satellite_correlations.csv", "w") as f:
        f.write(",".join(COLUMNS) + "\n")
        for r in rows:
            f.write(",".join(f'"{r[c]}"' for c in COLUMNS) + "\n")
    (out / "satellite_correlations.json").write_text(json.dumps(
        [{k: v for k, v in r.items() if k != "_analysis"} for r in rows], indent=1))
    return rows


if __name__ == "__main__":
    main()
