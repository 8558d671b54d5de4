"""Exceptions shared by the model layer and the estimation layer.

`ConvergenceError` is raised by iterations in `factors` (the batched Gauss-Newton of
`factors.ephemeris_factor.gauss_newton_arrays`) and in `estimation` (`estimation.solvers`,
which re-exports it); it lives here so that `factors` need not import `estimation`.
"""

from __future__ import annotations

__all__ = ["ConvergenceError"]


class ConvergenceError(RuntimeError):
    """The iteration did not converge.

    Attributes
    ----------
    iterations : int
    error : float
        Last value of the graph's error (0.5 sum of squared whitened residuals).
    """

    def __init__(self, message, iterations, error):
        super().__init__(message)
        self.iterations = iterations
        self.error = error
