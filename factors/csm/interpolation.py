"""Time interpolation as usgscsm does it: samples resampled once onto uniform grids, then
Lagrange polynomials of fixed spacing at run time.

- `hermite_resample`: positions (and velocities) at the uniform grid times from the ISD's
  samples by the cubic Hermite spline between the two bracketing samples (exact at a
  sample; the end intervals' cubics extrapolate).
- `rotation_at`: an orientation at any times from its ISD samples, SLERP between the two
  bracketing samples (the end pair extrapolates), or, with a single sample, that sample
  turned at its angular velocity.
- `lagrange`: usgscsm's run-time interpolation on a uniform grid: the interval containing
  t (clamped to the grid), order 8 in the interior and 6, 4, 2 towards the ends, nodes
  placed symmetrically about the interval.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from .quaternions import qfrom_rotvec, qmul, qslerp

__all__ = ["bracket", "hermite_resample", "lagrange", "rotation_at"]


def bracket(times, t) -> tuple[np.ndarray, np.ndarray]:
    """Index k of the last sample with times[k] <= t, clamped to 0..n-2, and the fraction
    s = (t - times[k]) / (times[k+1] - times[k]) (outside [0, 1] beyond the ends)."""
    times = np.asarray(times, float)
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    return k, (np.asarray(t, float) - times[k]) / (times[k + 1] - times[k])


def hermite_resample(times, pos, vel, t) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (len(t), 3) at times ``t`` from samples (n, 3).

    One sample: ``pos + vel (t - t_1)``. Otherwise the piecewise cubic Hermite spline of
    the samples and their velocities (scipy's `CubicHermiteSpline`), extrapolated with
    the end intervals' cubics.
    """
    times, pos, vel, t = (np.asarray(a, float) for a in (times, pos, vel, t))
    if len(times) == 1:
        return pos[0] + vel[0] * (t - times[0])[:, None], np.repeat(vel[:1], len(t), axis=0)
    sp = CubicHermiteSpline(times, pos, vel, axis=0, extrapolate=True)
    return sp(t), sp.derivative()(t)


def rotation_at(times, quats, angular_velocity, t) -> np.ndarray:
    """[w, x, y, z] (len(t), 4) of an orientation at times ``t``.

    Parameters
    ----------
    times : (n,) array, seconds
    quats : (n, 4) [w, x, y, z]
    angular_velocity : (n, 3) array, rad/s, or None
        Used only when n = 1.
    t : (m,) array, seconds
    """
    times, quats, t = np.asarray(times, float), np.asarray(quats, float), np.asarray(t, float)
    if len(times) == 1:
        w = np.zeros(3) if angular_velocity is None else np.asarray(angular_velocity, float)[0]
        turn = qfrom_rotvec(w[None, :] * (t - times[0])[:, None])
        return qmul(turn, np.broadcast_to(quats[0], turn.shape))
    k, s = bracket(times, t)
    return qslerp(quats[k], quats[k + 1], s)


def _weights(u, offsets) -> np.ndarray:
    """Lagrange basis weights (m, len(offsets)) at u for nodes at integer ``offsets``."""
    offsets = np.asarray(offsets, float)
    W = np.ones((u.size, offsets.size))
    for j, oj in enumerate(offsets):
        for k, ok in enumerate(offsets):
            if k != j:
                W[:, j] *= (u - ok) / (oj - ok)
    return W


def lagrange(values, t0: float, dt: float, t, max_order: int = 8) -> np.ndarray:
    """usgscsm's fixed-spacing Lagrange interpolation of ``values`` (n, d) at times ``t`` (m,).

    f = (t - t0) / dt; the interval index i = trunc(f) clamped to 0..n-2 and u = f - i; the
    order is 8 where 3 <= i < n-4, else 6 where 2 <= i < n-3, else 4 where 1 <= i < n-2,
    else 2, capped at ``max_order``; the nodes are i - order/2 + 1 ... i + order/2.
    """
    values = np.asarray(values, float)
    t = np.atleast_1d(np.asarray(t, float))
    n = len(values)
    if n == 1:
        return np.repeat(values, t.size, axis=0)
    f = (t - t0) / dt
    i = np.clip(np.trunc(f).astype(np.int64), 0, n - 2)
    u = f - i
    order = np.where((i >= 3) & (i < n - 4), 8, np.where((i >= 2) & (i < n - 3), 6,
                                                           np.where((i >= 1) & (i < n - 2), 4, 2)))
    order = np.minimum(order, max_order)
    out = np.empty((t.size, values.shape[1]))
    for o in np.unique(order):
        sel = order == o
        offs = np.arange(-o // 2 + 1, o // 2 + 1)
        W = _weights(u[sel], offs)
        idx = i[sel][:, None] + offs[None, :]
        out[sel] = np.einsum("mj,mjd->md", W, values[idx])
    return out
