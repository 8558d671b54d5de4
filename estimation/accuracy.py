"""Accuracy measures from errors and from covariances: RMSE, CE90, LE90.

CE90 is the radius of the horizontal circle containing 90 % of the error;
LE90 the half-length of the vertical interval containing 90 %. Empirical
values are percentiles of observed check-point errors; predicted values come
from each point's covariance under a Gaussian law:

- LE90 = 1.6449 sigma_U (two-sided 90 % of a normal);
- CE90 solves P(|e_h| <= r) = 0.9 for the bivariate normal of the 2x2
  horizontal covariance with eigenvalues l1 >= l2: |e_h|^2 = l1 Z1^2 + l2 Z2^2,
  so P(r) = E_Z2[erf(sqrt(max(r^2 - l2 Z2^2, 0) / (2 l1)))], evaluated by
  Gauss-Legendre quadrature after the substitution Z2 = (r / sqrt(l2)) sin u
  (which removes the square-root kink; exact in the limit l2 -> 0, where
  CE90 -> 1.6449 sqrt(l1)); r by bisection. For a circular error
  CE90 = 2.1460 sigma.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["LE90_FACTOR", "rmse", "ce90_empirical", "le90_empirical", "ce90_predicted", "le90_predicted"]

LE90_FACTOR = 1.6448536269514722
"""z such that P(|Z| <= z) = 0.9 for a standard normal Z."""


def rmse(errors, axis=0) -> np.ndarray:
    """Root mean square along ``axis`` (units of the errors)."""
    e = np.asarray(errors, float)
    return np.sqrt(np.mean(e**2, axis=axis))


def ce90_empirical(e_east_m, e_north_m) -> float:
    """90th percentile of the horizontal radial error, metres."""
    return float(np.percentile(np.hypot(e_east_m, e_north_m), 90.0))


def le90_empirical(e_up_m) -> float:
    """90th percentile of the absolute vertical error, metres."""
    return float(np.percentile(np.abs(e_up_m), 90.0))


def le90_predicted(var_up_m2) -> np.ndarray:
    """LE90 (m) from vertical variances (m^2)."""
    return LE90_FACTOR * np.sqrt(np.asarray(var_up_m2, float))


@functools.lru_cache(maxsize=8)
def _gauss_legendre(n_nodes):
    """Gauss-Legendre nodes and weights on [-1, 1] (read-only; computed once per ``n_nodes``)."""
    x, w = np.polynomial.legendre.leggauss(n_nodes)
    x.flags.writeable = w.flags.writeable = False
    return x, w


def _circular_prob(r, l1, l2, n_nodes=64):
    """P(l1 Z1^2 + l2 Z2^2 <= r^2): integral over z2 = zm sin(u), zm = r / sqrt(l2),
    which makes the integrand smooth (Gauss-Legendre in u); |z2| is cut at 9."""
    from scipy.special import erf

    x, w = _gauss_legendre(n_nodes)
    with np.errstate(divide="ignore"):
        zm = np.where(l2 > 0, r / np.sqrt(np.where(l2 > 0, l2, 1.0)), np.inf)
    umax = np.arcsin(np.minimum(1.0, 9.0 / zm))
    u = umax[..., None] * x
    z = np.where(np.isfinite(zm), zm, 0.0)[..., None] * np.sin(u)
    inner = r[..., None] * np.cos(u)  # sqrt(r^2 - l2 z^2)
    phi = np.exp(-0.5 * z**2) / np.sqrt(2 * np.pi)
    finite = np.isfinite(zm)
    dz = np.where(finite, zm, 0.0)[..., None] * np.cos(u) * umax[..., None]
    val = (phi * erf(inner / np.sqrt(2 * l1[..., None])) * dz * w).sum(axis=-1)
    # l2 = 0: the error is one-dimensional
    return np.where(finite, val, erf(r / np.sqrt(2 * l1)))


def ce90_predicted(cov_h_m2, p: float = 0.9) -> np.ndarray:
    """CE at probability ``p`` (default 90 %), metres, from (..., 2, 2) horizontal covariances (m^2)."""
    C = np.asarray(cov_h_m2, float)
    if C.shape[-2:] != (2, 2):
        raise ValueError(f"`cov_h_m2` must have shape (..., 2, 2), got {C.shape}")
    w = np.linalg.eigvalsh(0.5 * (C + np.swapaxes(C, -1, -2)))
    l1 = np.maximum(w[..., 1], 1e-300)
    l2 = np.maximum(w[..., 0], 0.0)
    lo = np.zeros_like(l1)
    hi = 4.0 * np.sqrt(l1)  # P(4 sigma_max) > 0.99 for any l2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = _circular_prob(mid, l1, l2) < p
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)
