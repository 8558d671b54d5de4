"""Variance components: how well each group of observations was weighted, estimated from the
residuals, and the weights iterated (Helmert / Foerstner variance component estimation).

A least-squares adjustment weights the rows of group g (one image's measurements, the GCP
coordinates, the priors on the corrections) with the inverse of assumed covariances
``Sigma_g``. When ``Sigma_g`` is wrong by a factor ``s_g`` the estimate leans on the wrong
group and every reported covariance is off. With ``v_g`` the whitened residuals of the
group and ``r_g = n_g - tr(N^-1 A_g' P_g A_g)`` its redundancy (the sum of the group's
redundancy numbers, 0 <= r_ii <= 1), Foerstner's estimate (1979; Koch 1999, sec. 3.6) is

    s_g = v_g' v_g / r_g ,        sd(s_g) ~ s_g sqrt(2 / r_g)   (normal residuals)

and iterating ``Sigma_g <- s_g Sigma_g`` until every applied ``s_g`` is 1 gives Helmert's
estimate. ``sum_g r_g = n - u`` (rows minus unknowns) in every adjustment.

Policy (`estimate`): a group's estimate is always reported; its weights are scaled
(``applied``) only when

- its redundancy is at least `MIN_REDUNDANCY` (a variance from fewer than about five
  degrees of freedom is too scattered to reweight with: the prior group of a block without
  GCPs has about two, and a Monte Carlo over such blocks is no longer calibrated when it
  is reweighted), and
- in ``mode="test"`` (the default), the data contradict the assumed sigma: the two-sided
  chi-square test of ``r_g s_g ~ chi2(r_g)`` rejects at `ALPHA`. Where the data agree with
  the assumptions, the a-priori weights are kept and the answer is unchanged. ``"always"``
  reweights every estimable group, ``"off"`` reports only;
- the group does not fit implausibly well: a factor below `MIN_FACTOR` (sigmas a thousandth
  of the assumed ones or less) means measurements that fit exactly (simulated, copied from
  a projection, or rounded to the model), and scaling to them would report covariances a
  million times too small; such a group keeps its assumed weights, with a note.

A prior-data conflict test (`prior_conflict`) asks whether a parameter group's estimate
is compatible with its prior: with ``d = x_hat - x_0``, under the prior and the data's
model ``Cov(d) = Sigma_prior - Sigma_post`` (the estimate's error is uncorrelated with
its departure from the prior), so ``T = d' Cov(d)^+ d ~ chi2(rank)``; directions the data
do not inform (eigenvalues of ``Cov(d)`` below ``1e-6`` of the prior's) carry no test.

Parameter priors are estimated and reported but not reweighted (``report_only``): their
variance rests on a handful of rows, and scaling a prior the data contradict would hide
the conflict that `prior_conflict` is there to report; the user decides.

Covariances after reweighting are "a-posteriori": they use the estimated sigmas; the
callers report which kind their numbers are.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = ["ALPHA", "MIN_FACTOR", "MIN_REDUNDANCY", "MODES", "PriorConflict", "VarianceComponent", "estimate",
           "group_redundancy", "prior_conflict", "two_sided_p"]

MIN_REDUNDANCY = 5.0
"""Fewest degrees of freedom (sum of redundancy numbers) for a group's weights to be scaled."""
MIN_FACTOR = 1e-6
"""Smallest variance factor a group is reweighted to (sigmas 1e-3 of the assumed ones)."""
ALPHA = 0.01
"""Two-sided level at which ``mode="test"`` calls a group's assumed sigma contradicted."""
MODES = ("test", "always", "off")


@dataclass(frozen=True)
class VarianceComponent:
    """The estimated variance factor of one observation group.

    Attributes
    ----------
    group : str
        Its name, e.g. ``"image 0 measurements"``.
    n_rows : int
        Whitened rows (2 per image measurement, 3 per GCP, one per prior).
    redundancy : float
        Sum of the group's redundancy numbers (its degrees of freedom).
    factor : float
        Estimated variance factor relative to the a-priori weights (1 when they are right;
        the sigmas are ``sqrt(factor)`` times the assumed ones). NaN when ``redundancy`` is 0.
    sd : float
        Its standard deviation, ``factor * sqrt(2 / redundancy)``: Foerstner's approximation,
        right for a group whose rows share no unknowns with other groups' (or share them with
        much better determined ones); where groups share the unknowns (images that see the
        same tie points and nothing else) their factors are correlated and scatter more,
        up to about twice this on a three-image toy block.
    p_value : float
        Two-sided p-value of the a-priori weights (chi-square test of the first estimate).
    applied : bool
        Whether the group's weights were scaled by ``factor`` in the final adjustment.
    note : str
        Why the weights were or were not scaled.
    """

    group: str
    n_rows: int
    redundancy: float
    factor: float
    sd: float
    p_value: float
    applied: bool
    note: str

    @property
    def sigma_scale(self) -> float:
        """``sqrt(factor)``: the estimated sigmas over the assumed ones."""
        return float(np.sqrt(self.factor))

    def as_dict(self) -> dict:
        """JSON-ready (NaN as None)."""
        def num(x):
            return None if not np.isfinite(x) else float(x)

        return {"group": self.group, "n_rows": self.n_rows, "redundancy": num(self.redundancy),
                "variance_factor": num(self.factor), "sd": num(self.sd),
                "sigma_scale": num(self.sigma_scale) if np.isfinite(self.factor) else None,
                "p_value_a_priori": num(self.p_value), "applied": self.applied, "note": self.note}


def two_sided_p(wss: float, dof: float) -> float:
    """Two-sided p-value of ``wss ~ chi2(dof)`` (``dof`` need not be an integer); NaN if dof <= 0."""
    if not dof > 0:
        return float("nan")
    lo = stats.chi2.cdf(wss, dof)
    return float(min(1.0, 2.0 * min(lo, 1.0 - lo)))


def group_redundancy(h: np.ndarray, n_rows: np.ndarray, group: np.ndarray, n_groups: int):
    """Per-group redundancy ``sum(rows) - sum(leverages)``.

    Parameters
    ----------
    h : (F,) ndarray
        Sum of the leverages (diagonal of ``J N^-1 J'``) of each factor's whitened rows.
    n_rows : (F,) int ndarray
        Rows of each factor.
    group : (F,) int ndarray
        Group index of each factor.
    n_groups : int

    Returns
    -------
    (n_groups,) ndarray
    """
    return np.bincount(group, weights=n_rows - h, minlength=n_groups)


def estimate(solve: Callable, groups: Sequence[str], *, mode: str = "test", max_iter: int = 20,
             tol: float = 1e-2, report_only: Sequence[int] = ()):
    """Estimate each group's variance factor and iterate the applied groups' weights.

    Parameters
    ----------
    solve : callable
        ``solve(scales, previous) -> (state, wss, redundancy, n_rows)``: the adjustment with
        group g's assumed covariance multiplied by ``scales[g]`` ((G,) ndarray), returning
        anything the caller needs (``state``), and per group the whitened sum of squared
        residuals, the redundancy and the row count ((G,) arrays). ``previous`` is the last
        call's output (None for the first), to start from.
    groups : sequence of G str
        Group names, for the report.
    mode : {"test", "always", "off"}
        See the module docstring.
    max_iter : int
        Reweighting iterations at most (the last state is returned, with a note, if the
        factors have not settled to ``tol``).
    report_only : sequence of int
        Groups estimated and reported but never reweighted (e.g. parameter priors, which a
        prior-data conflict test judges instead).
    tol : float
        Relative change of every applied factor below which the iteration stops (1e-2: a
        twentieth of the factor's own sd at a redundancy of 100; the fixed-point iteration
        converges linearly, at a rate of about 0.5 on a tri-stereo block).

    Returns
    -------
    state
        The ``solve`` output of the final adjustment (the a-priori one when nothing is applied).
    state_a_priori
        The ``solve`` output with the assumed weights.
    components : tuple of VarianceComponent
    """
    if mode not in MODES:
        raise ValueError(f"variance components mode must be one of {', '.join(MODES)}, got {mode!r}")
    G = len(groups)
    scales = np.ones(G)
    first = solve(scales, None)
    _, wss0, r0, n0 = first
    wss0, r0 = np.asarray(wss0, float), np.asarray(r0, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        f0 = np.where(r0 > 0, wss0 / r0, np.nan)
    p0 = np.array([two_sided_p(w, r) for w, r in zip(wss0, r0)])
    estimable = r0 >= MIN_REDUNDANCY
    fixed = np.zeros(G, bool)
    fixed[list(report_only)] = True
    exact = estimable & (f0 < MIN_FACTOR)
    exact_factor = np.where(exact, f0, np.nan)  # the factor that showed a group to fit exactly
    while True:  # once more without a group whose iterated factor fell below MIN_FACTOR
        cand = estimable & ~fixed & ~exact
        apply = np.zeros(G, bool)
        state, r, total, settled = first, r0, f0.copy(), True
        p_it = np.full(G, np.nan)  # p-value of the iterated factor, where the groups were iterated
        if mode == "always" and cand.any():
            apply = cand
            state, total, r, settled = _helmert(solve, first, np.ones(G), apply, f0, max_iter, tol)
        elif mode == "test" and (cand & (p0 < ALPHA)).any():
            # iterate every estimable group (one group's wrong sigma leaks into the others' residuals,
            # so the first estimates of the others are biased), then keep the scaling only where the
            # iterated factor still contradicts the assumed sigma
            it_state, it_total, it_r, settled = _helmert(solve, first, np.ones(G), cand, f0, max_iter, tol)
            p_it = np.array([two_sided_p(rg * fg, rg) if c else np.nan for rg, fg, c in zip(it_r, it_total, cand)])
            apply = cand & (p_it < ALPHA)
            state, total, r = it_state, it_total, it_r
            if apply.any() and not np.array_equal(apply, cand):
                state, total_k, r, settled = _helmert(solve, it_state, np.where(apply, it_total, 1.0), apply,
                                                      np.ones(G), max_iter, tol)
                total = np.where(apply, total_k, it_total)
            elif not apply.any():
                state = first
        too_exact = cand & (np.asarray(total, float) < MIN_FACTOR)
        if not too_exact.any():
            break
        exact |= too_exact
        exact_factor = np.where(too_exact, total, exact_factor)
    # the groups at their assumed weights: their factor from the final adjustment's residuals
    _, wss_f, r, _ = state
    r = np.asarray(r, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        total = np.where(apply, total, np.where(r > 0, np.asarray(wss_f, float) / r, np.nan))
    comps = []
    for g in range(G):
        rg = float(r[g])
        fg = float(total[g])
        sd = float(fg * np.sqrt(2.0 / rg)) if rg > 0 else float("nan")
        if apply[g]:
            note = (f"weights scaled: the assumed sigma is contradicted (p = {p0[g]:.2g} < {ALPHA}); sigmas "
                    f"{np.sqrt(fg):.3g} x the assumed ones" if mode == "test" else
                    f"weights scaled (mode 'always'): sigmas {np.sqrt(fg):.3g} x the assumed ones")
            if not settled:
                note += f"; not settled after {max_iter} reweightings"
        elif np.isfinite(p_it[g]):
            note = (f"consistent with the assumed sigma once the other groups were reweighted (iterated factor "
                    f"{fg:.3g}, p = {p_it[g]:.2g}); assumed weights kept")
        elif exact[g] and not fixed[g] and mode != "off":
            note = (f"fits implausibly well (sigmas {np.sqrt(max(exact_factor[g], 0.0)):.3g} x the assumed when "
                    f"iterated, below "
                    f"{np.sqrt(MIN_FACTOR):g}): exact measurements (simulated, or computed from a model)? "
                    "assumed weights kept, so the covariances are the assumed ones")
        elif not estimable[g]:
            note = (f"not estimable: redundancy {r0[g]:.2g} < {MIN_REDUNDANCY:g} (too few degrees of freedom); "
                    "assumed weights kept")
        elif mode == "off":
            note = "reported only, mode off; assumed weights kept"
        elif fixed[g]:
            note = "reported only: this group is judged by a prior-data conflict test, not reweighted"
        else:
            note = f"consistent with the assumed sigma (p = {p0[g]:.2g} >= {ALPHA}); assumed weights kept"
        comps.append(VarianceComponent(group=str(groups[g]), n_rows=int(n0[g]), redundancy=rg, factor=fg, sd=sd,
                                       p_value=float(p0[g]), applied=bool(apply[g]), note=note))
    return state, first, tuple(comps)


@dataclass(frozen=True)
class PriorConflict:
    """A prior-data conflict test of one parameter group (see the module docstring).

    Attributes
    ----------
    group : str
    statistic : float
        ``d' Cov(d)^+ d``; NaN when the data add nothing to the prior (dof 0).
    dof : int
        Directions the data inform.
    p_value : float
        ``P(chi2(dof) >= statistic)``; NaN when dof is 0.
    conflict : bool
        ``p_value < alpha``.
    """

    group: str
    statistic: float
    dof: int
    p_value: float
    conflict: bool

    def as_dict(self) -> dict:
        """JSON-ready (NaN as None)."""
        return {"group": self.group, "statistic": None if not np.isfinite(self.statistic) else self.statistic,
                "dof": self.dof, "p_value": None if not np.isfinite(self.p_value) else self.p_value,
                "conflict": self.conflict}


def prior_conflict(group: str, estimate, prior_mean, cov_prior, cov_post, *, alpha: float = ALPHA,
                   rel_tol: float = 1e-6) -> PriorConflict:
    """Test a parameter group's estimate against its prior.

    Parameters
    ----------
    group : str
        Name for the report (e.g. ``"image 0 corrections"``).
    estimate, prior_mean : (k,) array_like
        Estimate and prior mean, in the parameters' units.
    cov_prior, cov_post : (k, k) array_like
        The prior covariance and the estimate's covariance (same units squared; the
        estimate's marginal block when the group is part of a larger adjustment).
    alpha : float
        Level of the test.
    rel_tol : float
        Eigenvalues of ``cov_prior - cov_post`` below ``rel_tol * max(diag(cov_prior))`` are
        directions the data do not inform.

    Returns
    -------
    PriorConflict
    """
    d = np.asarray(estimate, float) - np.asarray(prior_mean, float)
    D = np.asarray(cov_prior, float) - np.asarray(cov_post, float)
    lam, Q = np.linalg.eigh(0.5 * (D + D.T))
    keep = lam > rel_tol * float(np.max(np.diag(np.asarray(cov_prior, float))))
    dof = int(keep.sum())
    if dof == 0:
        return PriorConflict(group, float("nan"), 0, float("nan"), False)
    t = float(np.sum((Q[:, keep].T @ d) ** 2 / lam[keep]))
    p = float(stats.chi2.sf(t, dof))
    return PriorConflict(group, t, dof, p, bool(p < alpha))


def _helmert(solve, state, scales, apply, factor, max_iter, tol):
    """Iterate ``scales[g] *= factor[g]`` over the groups ``apply`` until every applied factor is
    within ``tol`` of 1; returns (state, total factors, redundancies, settled)."""
    scales = np.asarray(scales, float).copy()
    factor = np.asarray(factor, float)
    r = np.asarray(state[2], float)
    for _ in range(max_iter):
        scales = np.where(apply, scales * factor, scales)
        state = solve(scales, state)
        _, wss, r, _ = state
        r = np.asarray(r, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            factor = np.where(r > 0, np.asarray(wss, float) / r, np.nan)
        factor = np.where(apply, factor, 1.0)
        if not np.all(np.isfinite(factor) & (factor > 0)):  # a group's redundancy vanished: stop there
            return state, scales, r, False
        if np.all(np.abs(factor[apply] - 1.0) < tol):
            return state, np.where(apply, scales * factor, scales), r, True
    return state, np.where(apply, scales * factor, scales), r, False
