"""Naming what the data cannot determine: null spaces of information matrices.

When a normal (information) matrix is rank deficient, or so ill-conditioned
that the estimate is meaningless, the useful answer is *which combination* of
parameters is undetermined: the eigenvectors of the smallest eigenvalues,
expressed in the parameters' names and scaled to their units.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "RankDeficiencyError",
    "UndeterminedDirection",
    "undetermined_directions",
    "describe_direction",
    "PriorDominated",
    "prior_dominated_directions",
]


@dataclass(frozen=True)
class UndeterminedDirection:
    """One poorly determined combination of parameters.

    Attributes
    ----------
    eigenvalue : float
        Of the (scaled) information matrix; 0 for an exact null direction.
    relative : float
        eigenvalue / largest eigenvalue.
    vector : (n,) ndarray
        Unit eigenvector in the scaled parameters.
    description : str
        e.g. "0.71 Z_m - 0.70 f_mm": the parameters with the largest
        components, in their scaled units.
    """

    eigenvalue: float
    relative: float
    vector: np.ndarray
    description: str


class RankDeficiencyError(ValueError):
    """The data do not determine all parameters.

    Attributes
    ----------
    directions : list of UndeterminedDirection
        The undetermined combinations, most undetermined first.
    """

    def __init__(self, message: str, directions: Sequence[UndeterminedDirection]):
        super().__init__(message)
        self.directions = list(directions)


def describe_direction(vector, names: Sequence[str], min_weight: float = 0.1, max_terms: int = 6) -> str:
    """A readable linear combination of the largest components of ``vector``."""
    v = np.asarray(vector, float)
    order = np.argsort(-np.abs(v))
    terms = [f"{v[i]:+.2f} {names[i]}" for i in order[:max_terms] if abs(v[i]) >= min_weight]
    return " ".join(terms).lstrip("+") if terms else "(spread over all parameters)"


def undetermined_directions(information, names: Sequence[str], *, rel_tol: float = 1e-10, scales=None):
    """Eigen-directions of an information matrix whose eigenvalue is below ``rel_tol`` x the largest.

    Parameters
    ----------
    information : (n, n) array_like
        Symmetric positive semi-definite information (normal) matrix.
    names : sequence of n str
        Parameter names (with units), for the descriptions.
    rel_tol : float
        Relative eigenvalue threshold (dimensionless).
    scales : (n,) array_like, optional
        Typical magnitude of each parameter (its a-priori sigma, say); the
        matrix is analysed in units of these (D I D with D = diag(scales)),
        so that metres and radians are comparable. Default: the inverse square
        root of the diagonal (a Jacobi scaling).

    Returns
    -------
    list of UndeterminedDirection
        Most undetermined first; empty when the matrix is well determined.
    """
    A = np.asarray(information, dtype=float)
    n = A.shape[0]
    if A.shape != (n, n) or len(names) != n:
        raise ValueError(f"`information` must be ({len(names)}, {len(names)}) to match `names`, got {A.shape}")
    if scales is None:
        d = np.sqrt(np.clip(np.diag(A), 0.0, None))
        scales = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 1.0)
    d = np.asarray(scales, float)
    S = d[:, None] * (0.5 * (A + A.T)) * d[None, :]
    w = np.linalg.eigvalsh(S)  # eigenvalues alone first: the vectors only when some are small
    top = max(float(w[-1]), np.finfo(float).tiny)
    if not np.any(np.maximum(w, 0.0) / top < rel_tol):
        return []
    w, V = np.linalg.eigh(S)
    top = max(float(w[-1]), np.finfo(float).tiny)
    out = []
    for k in range(n):
        rel = max(float(w[k]), 0.0) / top
        if rel < rel_tol:
            out.append(UndeterminedDirection(float(w[k]), rel, V[:, k], describe_direction(V[:, k], names)))
    return out


@dataclass(frozen=True)
class PriorDominated:
    """A combination of one image's parameters that the data determine less than its prior does.

    Attributes
    ----------
    group : str
        The image (or IO group) id.
    variance_ratio : float
        Posterior / prior variance along the combination, in (0, 1]: above
        0.5 the observations carry less information on it than the prior.
    vector : (k,) ndarray
        Unit vector in prior-sigma units over the group's parameters.
    description : str
        e.g. "0.71 wv1.Y_m +0.70 wv1.phi_rad" (weights per prior sigma).
    """

    group: str
    variance_ratio: float
    vector: np.ndarray
    description: str


def prior_dominated_directions(cov, prior_sigmas, names: Sequence[str], group: str, *,
                               max_ratio: float = 0.5) -> list[PriorDominated]:
    """Combinations whose posterior variance is more than ``max_ratio`` of the prior's.

    Parameters
    ----------
    cov : (k, k) array_like
        Posterior covariance of one group's parameters (in their units).
    prior_sigmas : (k,) array_like
        Their a-priori sigmas; ``inf`` (no prior) entries are left out.
    names : sequence of k str
    group : str
    max_ratio : float
        Posterior / prior variance above which a direction counts as prior
        dominated (0.5: the data's information equals the prior's).

    Returns
    -------
    list of PriorDominated
        Largest ratio first; empty when the data dominate every direction.

    Notes
    -----
    With D = diag(prior sigmas), the eigenvalues mu of D^-1 C D^-1 are the
    posterior-to-prior variance ratios of its eigen-directions; with
    information I_data from the observations, mu = 1 / (1 + lambda) for the
    eigenvalues lambda of D I_data D.
    """
    s = np.asarray(prior_sigmas, float).reshape(-1)
    have = np.flatnonzero(np.isfinite(s))
    if have.size == 0:
        return []
    C = np.asarray(cov, float)[np.ix_(have, have)]
    d = s[have]
    Cw = C / d[:, None] / d[None, :]
    mu, V = np.linalg.eigh(0.5 * (Cw + Cw.T))
    sub = [names[i] for i in have]
    out = []
    for k in np.argsort(-mu):
        if mu[k] <= max_ratio:
            break
        out.append(PriorDominated(group, float(min(mu[k], 1.0)), V[:, k], describe_direction(V[:, k], sub)))
    return out
