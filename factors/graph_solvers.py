"""Driving GTSAM from Python: Gauss-Newton on `graph.linearize`, and marginal covariances.

GTSAM's own optimizers copy the whole ``Values`` into every Python
``CustomFactor`` callback, so their cost per iteration grows as factors x
variables (see DESIGN.md). Linearising from Python on a Python-owned Values
avoids the copy; elimination stays in GTSAM. A step that does not reduce the
error is halved (a simple line search), which is enough for the
well-conditioned local-frame problems of this package.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.errors import ConvergenceError

__all__ = ["GNResult", "gauss_newton", "ConvergenceError", "marginal_information"]


@dataclass(frozen=True)
class GNResult:
    """Outcome of `gauss_newton`: the estimate, iterations, final error and convergence flag."""

    values: gtsam.Values
    iterations: int
    error: float
    converged: bool


def gauss_newton(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    *,
    rel_tol: float = 1e-12,
    abs_tol: float = 1e-14,
    max_iter: int = 50,
    max_halvings: int = 20,
    raise_on_failure: bool = True,
) -> GNResult:
    """Gauss-Newton with step halving, linearised from Python and eliminated by GTSAM.

    Parameters
    ----------
    graph, values : the problem and the initial estimate (not modified).
    rel_tol : float
        Converged when the error decreases by less than ``rel_tol`` x error
        (dimensionless) in one step.
    abs_tol : float
        ... or the error itself is below this.
    max_iter, max_halvings : caps on iterations and on step halvings per iteration.
    raise_on_failure : bool
        Raise `ConvergenceError` when ``max_iter`` is reached, else return with
        ``converged=False``.

    Raises
    ------
    ConvergenceError
    RuntimeError
        GTSAM's IndeterminantLinearSystemException for a rank-deficient
        system (callers translate it into a named undetermined combination).
    """
    vals = gtsam.Values(values)
    err = graph.error(vals)
    for it in range(1, int(max_iter) + 1):
        delta = graph.linearize(vals).optimize()
        step = 1.0
        for _ in range(int(max_halvings) + 1):
            trial = vals.retract(delta if step == 1.0 else delta.scale(step))
            new_err = graph.error(trial)
            if new_err <= err:
                break
            step *= 0.5
        else:
            # no decrease: at the minimum within float precision
            return GNResult(vals, it, err, True)
        decrease = err - new_err
        vals, err = trial, new_err
        if err <= abs_tol or decrease <= rel_tol * max(err, np.finfo(float).tiny):
            return GNResult(vals, it, err, True)
    if raise_on_failure:
        raise ConvergenceError(f"Gauss-Newton did not converge in {max_iter} iterations (error {err:.6g})",
                               int(max_iter), err)
    return GNResult(vals, int(max_iter), err, False)


def marginal_information(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys, n: int) -> np.ndarray:
    """Information matrix of the variables ``keys`` at ``values``, the others eliminated.

    The Gauss-Newton Hessian ordered with ``keys`` first (their tangent
    dimensions adding up to ``n``), then the Schur complement of every other
    variable (ground points, say): what the data say about ``keys`` alone.
    A pseudo-inverse is used for the eliminated block, so that this also
    serves to diagnose blocks that are singular elsewhere.
    """
    lin = graph.linearize(values)
    ordering = gtsam.Ordering()
    keys = list(keys)
    for k in keys + [k for k in values.keys() if k not in keys]:
        ordering.push_back(k)
    H, _ = lin.hessian(ordering)
    A = H[:n, :n]
    if H.shape[0] > n:
        B = H[:n, n:]
        A = A - B @ np.linalg.pinv(H[n:, n:]) @ B.T
    return 0.5 * (A + A.T)
