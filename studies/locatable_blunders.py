"""Study: blunders that can be located and blunders that can only be detected (along-track tri-stereo).

Question: on a tri-stereo block of the real Pleiades-1A calanques RPCs (three
views along one track), does `estimation.triangulate` remove the blunders and
leave no point silently wrong? The line-direction residuals of a point's three
rays are correlated at about 0.99 there (redundancy numbers 0.17 / 0.66 /
0.17): a blunder along the line is detected but its ray cannot be told from
the point's other rays, and a screening that rejects one ray picks it by noise.

Block (truth known): the three RPCs are the truth; the block gets biased
copies (`studies.scenes.biased_rpc`, shifts drawn from the images' a-priori
sigmas); `studies.scenes.rpc_block`: ``n_tie`` tie points, ``n_gcp`` GCPs
surveyed at ``gcp_sigma_m`` per axis (their 3 x 3 covariance), ``n_check``
check points, all seen in the three images with ``sigma_px`` noise. Blunders:
a fraction ``blunder_rate`` of the tie and check points get one blunder each,
on a random ray, of a uniform size in ``BLUNDER_PX`` (5-50 px), along the
line (``direction="line"``) or in a random direction (``"any"``).

Counted over seeds: blunders found (rejected), good observations rejected
(false alarms; the good rays of points rejected whole because their blunder
could not be located are counted apart), blunders left in the result, and points whose error is
beyond their reported covariance at p = 1e-6 (NEES above chi-square(3)'s
1 - 1e-6 quantile, 27.6) split into flagged (unlocatable or unverifiable,
dropped, or NaN) and silent.

Run: ``python -m studies.locatable_blunders [--seeds 20] [--direction line]``.
Conventions: pixels (col, row), (0, 0) the centre of the top-left pixel; ENU
metres at each point; heights above the WGS84 ellipsoid.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from .study_args import count

__all__ = ["BLUNDER_PX", "NEES_LIMIT", "evaluate", "main", "run", "simulate"]

BLUNDER_PX = (5.0, 50.0)
"""Blunder sizes (uniform), pixels."""

NEES_LIMIT = 27.63
"""chi-square(3) quantile at 1 - 1e-6: a point's NEES above it is beyond its covariance at p = 1e-6."""

_MODELS = ("s2p_phr1a_calanques1_RPC.XML", "s2p_phr1a_calanques2_RPC.XML", "s2p_phr1a_calanques3_RPC.XML")


def _truth_models():
    from estimation.demo import DEMO_DATA
    from factors import read_rpc

    return [read_rpc(DEMO_DATA / f) for f in _MODELS]


def simulate(seed: int, *, n_tie: int = 300, n_gcp: int = 8, n_check: int = 15, sigma_px: float = 0.5,
             gcp_sigma_m: float = 0.3, blunder_rate: float = 0.07, direction: str = "line"):
    """One block: (Block, truth (N, 3) lon_deg/lat_deg/h_m, blunder (K,) bool)."""
    from estimation.triangulation import Block, BlockImage, image_prior_sigmas
    from studies.scenes import biased_rpc, rpc_block, rpc_scene

    if direction not in ("line", "any"):
        raise ValueError(f"`direction` must be 'line' or 'any', got {direction!r}")
    rng = np.random.default_rng(seed)
    truth = _truth_models()
    pts, obs = rpc_block(truth, rng, n_gcp=n_gcp, n_check=n_check, n_tie=n_tie, sigma_px=sigma_px,
                         gcp_sigma_m=gcp_sigma_m)
    exact = Block(tuple(BlockImage(f"phr{k + 1}", "rpc", m, form="shift") for k, m in enumerate(truth)), pts, obs)
    images = []
    for k, (im, m) in enumerate(zip(exact.images, truth)):
        s = image_prior_sigmas(exact, k)  # the vendor's pointing error, drawn from its prior
        images.append(BlockImage(im.id, "rpc", biased_rpc(m, s * rng.standard_normal(2)), form="shift"))
    # the true ground points: rpc_block draws them first from its generator (rpc_scene), so a
    # generator of the same seed draws them again
    sc = rpc_scene(truth, n_gcp + n_check + n_tie, np.random.default_rng(seed))
    true_llh = np.column_stack([sc.lon_deg, sc.lat_deg, sc.h_m])
    col, row = obs.col.copy(), obs.row.copy()
    blunder = np.zeros(col.size, bool)
    cand = np.flatnonzero(pts.role != "gcp")
    hit = cand[rng.random(cand.size) < blunder_rate]
    for p in hit:
        rays = np.flatnonzero(obs.point == p)
        k = rng.choice(rays)
        size = rng.uniform(*BLUNDER_PX)
        if direction == "line":
            d = np.array([0.0, rng.choice([-1.0, 1.0])])
        else:
            a = rng.uniform(0, 2 * np.pi)
            d = np.array([np.cos(a), np.sin(a)])
        col[k] += size * d[0]
        row[k] += size * d[1]
        blunder[k] = True
    obs = dataclasses.replace(obs, col=col, row=row)
    return Block(tuple(images), pts, obs), true_llh, blunder


def evaluate(res, block, true_llh, blunder) -> dict:
    """Counts for one result (module docstring)."""
    from factors import metres_per_degree

    rej = np.zeros(blunder.size, bool)
    rej[[r.index for r in res.rejected]] = True
    rej[list(res.dropped)] = True
    whole = np.zeros(blunder.size, bool)  # rejected with their whole point (blunder not located)
    whole[[r.index for r in res.rejected if not r.located]] = True
    lon, lat, h = res.points_lon_lat_h.T
    m_lon, m_lat = metres_per_degree(true_llh[:, 1], true_llh[:, 2])
    err = np.column_stack([(lon - true_llh[:, 0]) * m_lon, (lat - true_llh[:, 1]) * m_lat, h - true_llh[:, 2]])
    role = np.asarray(block.points.role)
    ok = np.isfinite(err).all(axis=1) & (role != "gcp")
    C = res.points_cov_enu_m2
    nees = np.full(len(role), np.nan)
    nees[ok] = np.einsum("ni,nij,nj->n", err[ok], np.linalg.inv(C[ok]), err[ok])
    flagged = np.zeros(len(role), bool)
    for name in ("unlocatable_points", "unverifiable_points"):
        ids = set(getattr(res, name, ()) or ())
        flagged |= np.array([pid in ids for pid in block.points.ids])
    beyond = ok & (nees > NEES_LIMIT)
    return {
        "blunders": int(blunder.sum()), "found": int((rej & blunder).sum()),
        "good": int((~blunder).sum()), "false_alarms": int((rej & ~blunder & ~whole).sum()),
        "good_in_unlocatable": int((whole & ~blunder).sum()), "unlocatable_points": len(res.unlocatable_points),
        "unverifiable_points": len(res.unverifiable_points), "estimated_points": int(ok.sum()),
        "silent_nees": [float(x) for x in nees[beyond & ~flagged]],
        "silent_reliability": [float(x) for x in res.points_reliability[beyond & ~flagged]],
        "left": int((~rej & blunder).sum()),
        "beyond_flagged": int((beyond & flagged).sum()), "beyond_silent": int((beyond & ~flagged).sum()),
        "silent_ids": [block.points.ids[i] for i in np.flatnonzero(beyond & ~flagged)],
        "silent_max_err_m": float(np.max(np.linalg.norm(err[beyond & ~flagged], axis=1), initial=0.0)),
    }


def run(seeds=range(20), *, direction: str = "line", blunder_rate: float = 0.07, log=print) -> dict:
    """Totals over ``seeds`` (module docstring)."""
    from estimation.triangulation import triangulate

    tot: dict = {}
    for s in seeds:
        block, truth, blunder = simulate(int(s), blunder_rate=blunder_rate, direction=direction)
        e = evaluate(triangulate(block), block, truth, blunder)
        for k, v in e.items():
            tot[k] = tot.get(k, 0) + v if not isinstance(v, list) else tot.get(k, []) + v
        tot["silent_max_err_m"] = max(tot.get("silent_max_err_m", 0.0), e["silent_max_err_m"])
    tot["found_pct"] = 100.0 * tot["found"] / max(tot["blunders"], 1)
    tot["false_alarm_pct"] = 100.0 * tot["false_alarms"] / max(tot["good"], 1)
    log(f"{direction} blunders, {len(list(seeds))} seeds: found {tot['found']}/{tot['blunders']} "
        f"({tot['found_pct']:.1f} %), false alarms {tot['false_alarms']}/{tot['good']} ({tot['false_alarm_pct']:.2f} %), "
        f"left {tot['left']}; {tot['unlocatable_points']} points rejected whole (blunder not locatable; "
        f"{tot['good_in_unlocatable']} good rays with them), {tot['unverifiable_points']} of "
        f"{tot['estimated_points']} estimated points unverifiable; "
        f"points beyond their covariance at p = 1e-6: {tot['beyond_flagged']} flagged, "
        f"{tot['beyond_silent']} silent (largest silent error {tot['silent_max_err_m']:.1f} m; their NEES "
        f"{[round(x, 1) for x in tot['silent_nees']]}, external reliability "
        f"{[round(x, 1) for x in tot['silent_reliability']]})")
    return tot


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=count, default=20, help="number of seeds (default 20)")
    ap.add_argument("--direction", choices=("line", "any"), default="line", help="blunder direction (default line)")
    ap.add_argument("--blunder-rate", type=float, default=0.07, help="fraction of points with a blunder (default 0.07)")
    a = ap.parse_args(argv)
    run(range(a.seeds), direction=a.direction, blunder_rate=a.blunder_rate)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
