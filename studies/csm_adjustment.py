"""Adjusting usgscsm cameras on Mars: calibrated covariances and what a few GCPs cannot separate.

Two studies on the CTX stereo pair of `studies.csm_scenes` (the real CTX ISD and a simulated
second view 60 km cross-track):

- `monte_carlo`: trials with the true usgscsm parameters of both images drawn from their
  default priors, 120 tie points, 6 GCPs (1 m) and 10 check points measured with 0.3 px noise;
  each trial adjusted by `estimation.triangulate` (all 16 parameters of each image free with
  their priors). The NEES of the 32 parameters against the truth, with the reported joint
  covariance, is chi-square with 32 degrees of freedom when the covariance is right; its
  trial mean must lie in the two-sided 99 % band of the mean of n such variables.
- `identifiability`: the Fisher information of one CTX image resected from a handful of GCPs
  (`estimation.identifiability.sensor_problem`, no priors), its weakest directions named by
  `weak_directions`: along a line scanner's short, straight arc the in-track position bias and
  the pitch (phi) bias move the image alike, as do the cross-track position and roll (omega),
  and the time-dependent terms trade against each other.

Run: ``python -m studies.csm_adjustment [--trials 100]``.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass

import numpy as np
from scipy import stats

from estimation.identifiability import sensor_problem, weak_directions
from estimation.triangulation import triangulate
from factors.sensors import CSMSensor

from .csm_scenes import ctx_stereo_pair, simulate_csm_block
from .study_args import count, seed

__all__ = ["MonteCarloResult", "monte_carlo", "identifiability", "main"]


@dataclass(frozen=True)
class MonteCarloResult:
    """NEES of the adjusted parameters (and of the check points) over the trials.

    Attributes
    ----------
    nees : (n,) ndarray
        e' C^-1 e of the 32 parameters per trial.
    dof : int
    band : (float, float)
        Two-sided 99 % band of the trial mean of ``nees`` (chi-square(n dof) / n).
    check_nees_mean : float
        Mean per-trial joint NEES of the check points over its dof (1 when calibrated).
    """

    nees: np.ndarray
    dof: int
    band: tuple
    check_nees_mean: float

    @property
    def mean(self) -> float:
        return float(np.mean(self.nees))

    @property
    def calibrated(self) -> bool:
        return self.band[0] <= self.mean <= self.band[1]


def monte_carlo(trials: int = 100, seed: int = 0, *, progress=None) -> MonteCarloResult:
    """The Monte Carlo of the module docstring (``trials`` adjustments, about 0.6 s each)."""
    first, second, frame = ctx_stereo_pair()
    rng = np.random.default_rng(seed)
    nees, chk = [], []
    for t in range(trials):
        sc = simulate_csm_block(rng, [first, second], frame)
        r = triangulate(sc.block, robust=None, snooping_alpha=None)
        if not r.converged:
            raise RuntimeError(f"trial {t}: the adjustment did not converge: {r.message}")
        e = r.params - sc.truth_params
        nees.append(float(e @ np.linalg.solve(r.cov_params, e)))
        chk.append(r.check_nees_joint / r.check_nees_dof)
        if progress is not None and (t + 1) % 10 == 0:
            progress(f"{t + 1}/{trials} trials, mean NEES {np.mean(nees):.2f}")
    dof = len(sc.truth_params)
    band = tuple(stats.chi2.ppf([0.005, 0.995], trials * dof) / trials)
    return MonteCarloResult(np.array(nees), dof, band, float(np.mean(chk)))


def identifiability(n_gcp: int = 5, sigma_px: float = 0.3, seed: int = 1, k: int = 4):
    """The ``k`` weakest directions of one CTX image resected from ``n_gcp`` GCPs (no priors).

    Returns
    -------
    list of estimation.identifiability.WeakDirection
        Weakest first, named in usgscsm's parameters (metres).
    """
    first, _, frame = ctx_stereo_pair()
    s = CSMSensor(first, frame)
    rng = np.random.default_rng(seed)
    c0, c1, r0, r1 = s.image_box
    col = rng.uniform(c0 + 200, c1 - 200, n_gcp)
    row = rng.uniform(r0 + 500, r1 - 500, n_gcp)
    p, st = s.localize(col, row, rng.uniform(-500.0, 500.0, n_gcp))
    assert (st == 0).all()
    prob = sensor_problem(s, p, col, row, sigma_px=sigma_px)
    return weak_directions(prob.information(), prob.names, prob.units, k=k)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.csm_adjustment", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=count, default=100)
    ap.add_argument("--seed", type=seed, default=0)
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    r = monte_carlo(a.trials, a.seed, progress=lambda m: print(m, flush=True))
    print(f"parameters: mean NEES {r.mean:.2f} over {a.trials} trials (dof {r.dof}; 99 % band "
          f"{r.band[0]:.2f}..{r.band[1]:.2f}): {'calibrated' if r.calibrated else 'NOT calibrated'}; "
          f"check points: mean NEES/dof {r.check_nees_mean:.2f}")
    for w in identifiability():
        print(f"weak: {w.description} (relative eigenvalue {w.relative_eigenvalue:.2g})")
    return 0 if r.calibrated else 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
