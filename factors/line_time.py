"""The imaging time of ground points in a pushbroom-type sensor: one vectorised solver.

A linear array sees a ground point at the time t* when its along-track image
coordinate meets the detector line, g(t*) = 0. `solve_line_time` finds t* for
many points at once, for any model that supplies g:

1. Newton on t from the centre line (t = 0) for all points, steps capped at the
   window width, points that run away dropped;
2. Newton roots inside the window [lo, hi] and in front of the sensor (image
   depth p2 < 0) are accepted;
3. the others: the window is scanned for a sign change of g in front of the
   sensor, then a safeguarded Newton (bisection when Newton leaves the bracket
   or does not halve the step; Numerical Recipes' rtsafe) down to ``tol_t``.

Status codes (shared by `factors.pushbroom` and `factors.orbit`): 0 ok, 1 no
line in the window sees the point, 2 behind the sensor, 3 not converged.

`factors._pushbroom_kernels` runs the same algorithm compiled, one point per
loop body, for the pushbroom camera (this vectorised version stays its
reference in the tests, and the solver of models that supply g as numpy
callables, such as `factors.orbit`): keep the two in step.
"""

from __future__ import annotations

import numpy as np

__all__ = ["solve_line_time"]


def solve_line_time(rate, depth, X, lo, hi, tol_t, max_iter, n_scan):
    """t* (N,) seconds, status (N,), iterations (N,) for points X (N, 3).

    Parameters
    ----------
    rate : callable
        ``rate(t (k,), X (k, 3)) -> (g (k,), dg/dt (k,))``, the line condition
        and its time derivative.
    depth : callable
        ``depth(t (k,), X (k, 3)) -> (g (k,), p2 (k,))``, the line condition and
        the image-space depth (negative in front of the sensor).
    X : (N, 3) ndarray
        Points in the model's frame.
    lo, hi : float
        Time window, seconds.
    tol_t : float
        Convergence tolerance, seconds.
    max_iter, n_scan : int
        Newton iteration cap; intervals of the fallback scan.

    Returns
    -------
    t, status, iterations : (N,) ndarrays
        t is NaN where status != 0.
    """
    width = hi - lo
    n = X.shape[0]
    t = np.zeros(n)
    its = np.zeros(n, np.int64)
    newton_ok = np.zeros(n, bool)
    act = np.arange(n)
    for _ in range(int(max_iter)):
        if act.size == 0:
            break
        g, gdot = rate(t[act], X[act])
        with np.errstate(divide="ignore", invalid="ignore"):
            step = -g / gdot
        finite = np.isfinite(step)
        step = np.clip(np.where(finite, step, 0.0), -width, width)
        t[act] += step
        its[act] += 1
        done = finite & (np.abs(step) <= tol_t)
        lost = ~finite | (t[act] < lo - width) | (t[act] > hi + width)
        newton_ok[act[done]] = True
        act = act[~done & ~lost]

    status = np.zeros(n, np.int64)
    p2_end = depth(t, X)[1]
    inside = (t >= lo) & (t <= hi)
    accept = newton_ok & inside & (p2_end < 0)
    behind_root = newton_ok & inside & ~(p2_end < 0)

    need = np.flatnonzero(~accept)
    if need.size:
        m = need.size
        ts = np.linspace(lo, hi, int(n_scan) + 1)
        gs, p2s = depth(np.tile(ts, m), np.repeat(X[need], ts.size, axis=0))
        gs, p2s = gs.reshape(m, -1), p2s.reshape(m, -1)
        front = (p2s[:, :-1] < 0) & (p2s[:, 1:] < 0)
        change = front & np.isfinite(gs[:, :-1]) & np.isfinite(gs[:, 1:]) & (gs[:, :-1] * gs[:, 1:] <= 0)
        has = change.any(axis=1)
        j = np.argmax(change, axis=1)
        none_front = ~np.any(p2s < 0, axis=1)
        status[need] = np.where(none_front | behind_root[need], 2, 1)
        sel = need[has]
        if sel.size:
            root, ok, k = _safeguarded_newton(rate, X[sel], ts[j[has]], ts[j[has] + 1], gs[has, j[has]], tol_t,
                                              int(max_iter))
            t[sel] = root
            its[sel] += k
            status[sel] = np.where(ok, 0, 3)
    t[status != 0] = np.nan
    return t, status, its


def _safeguarded_newton(rate, X, a, b, ga, tol_t, max_iter):
    """Root of g in [a, b] (g(a) g(b) <= 0), vectorised rtsafe."""
    n_bisect = int(np.ceil(np.log2(max(float(np.max(b - a)), tol_t) / tol_t))) + 1
    lo, hi = a.copy(), b.copy()
    sign_lo = np.sign(ga)
    t = 0.5 * (lo + hi)
    dx_old = hi - lo
    ok = np.zeros(t.shape, bool)
    k = np.zeros(t.shape, np.int64)
    act = np.arange(t.size)
    for _ in range(max_iter + n_bisect):
        if act.size == 0:
            break
        g, gd = rate(t[act], X[act])
        # shrink the bracket with the sign of g at the current point
        same = np.sign(g) == sign_lo[act]
        lo[act] = np.where(same, t[act], lo[act])
        hi[act] = np.where(same, hi[act], t[act])
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = t[act] - g / gd
        use_newton = np.isfinite(tn) & (tn > lo[act]) & (tn < hi[act]) & (np.abs(g) <= 0.5 * np.abs(dx_old[act] * gd))
        # where g is exactly 0, t is the root: keep it (the bisection midpoint would be returned as
        # converged, since g == 0 ends the iteration)
        tnew = np.where(g == 0, t[act], np.where(use_newton, tn, 0.5 * (lo[act] + hi[act])))
        dx = np.abs(tnew - t[act])
        dx_old[act] = dx
        t[act] = tnew
        k[act] += 1
        conv = (dx <= tol_t) | ((hi[act] - lo[act]) <= tol_t) | (g == 0)
        ok[act[conv & np.isfinite(g)]] = True
        act = act[~conv & np.isfinite(g)]
    return t, ok, k
