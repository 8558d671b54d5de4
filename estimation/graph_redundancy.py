"""Leverages and redundancy numbers of a GTSAM graph whose factors each touch at most one point.

A refinement block's graph (`estimation.refinement`) holds image measurements (a point and
one image's corrections), GCP priors (a point) and correction priors (one image): an
"arrow" normal matrix with 3 x 3 point blocks on the diagonal and a small dense camera
part. With each factor's whitened Jacobian split into ``A_p`` (rows x 3, its point) and
``A_c`` (rows x C, the camera columns), eliminating the points gives

    S = N_cc - sum_p N_pc' N_pp^-1 N_pc ,     Sigma_cc = S^-1

and the leverages of a factor's rows, the diagonal of ``A Sigma A'`` over its own point
and the cameras only, are

    h = diag(A_p N_pp^-1 A_p') + diag(Z Sigma_cc Z') ,   Z = A_c - A_p N_pp^-1 N_pc .

The work grows as points x C^2; nothing of size points^2 is formed. The redundancy of the
rows is ``rows - sum(h)``.
"""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = ["factor_leverages"]


def factor_leverages(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, camera_keys):
    """Per-factor leverage sums, row counts and whitened squared residuals at ``values``.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
        Factors on the camera keys and at most one other (point) key each, with Gaussian
        noise models.
    values : gtsam.Values
        The linearisation point (the solution).
    camera_keys : sequence of int
        Keys of the vector-valued camera variables; every other key is a point (3 columns).

    Returns
    -------
    h : (F,) ndarray
        Sum of the leverages of each factor's whitened rows (dimensionless, 0..rows).
    rows : (F,) int ndarray
    wss : (F,) ndarray
        Each factor's whitened sum of squared residuals (``2 * error``).

    Raises
    ------
    ValueError
        A factor touching two points.
    numpy.linalg.LinAlgError
        The system is singular (a point or the cameras undetermined).
    """
    offset, C = {}, 0
    for key in camera_keys:
        offset[int(key)] = C
        C += values.atVector(key).size
    F = graph.size()
    h = np.zeros(F)
    rows = np.zeros(F, int)
    wss = np.zeros(F)
    parts = []  # (factor, point key or None, A_p, A_c)
    Npp, Npc = {}, {}
    Ncc = np.zeros((C, C))
    for i in range(F):
        f = graph.at(i)
        wss[i] = 2.0 * f.error(values)
        jf = f.linearize(values)
        A, _ = jf.jacobian()
        rows[i] = A.shape[0]
        A_c = np.zeros((A.shape[0], C))
        A_p, pkey, col = None, None, 0
        for key in jf.keys():
            key = int(key)
            if key in offset:
                d = values.atVector(key).size
                A_c[:, offset[key]:offset[key] + d] = A[:, col:col + d]
            else:
                if pkey is not None:
                    raise ValueError(f"factor {i} touches two points; the arrow elimination needs at most one")
                d = 3
                pkey, A_p = key, A[:, col:col + 3]
            col += d
        Ncc += A_c.T @ A_c
        if pkey is not None:
            Npp[pkey] = Npp.get(pkey, 0.0) + A_p.T @ A_p
            Npc[pkey] = Npc.get(pkey, 0.0) + A_p.T @ A_c
        parts.append((i, pkey, A_p, A_c))
    Uinv = {p: np.linalg.inv(U) for p, U in Npp.items()}
    W = {p: Uinv[p] @ Npc[p] for p in Npp}  # N_pp^-1 N_pc (3 x C)
    S = Ncc - sum((Npc[p].T @ W[p] for p in Npp), np.zeros((C, C)))
    Scc = np.linalg.inv(S) if C else np.zeros((0, 0))
    for i, pkey, A_p, A_c in parts:
        if pkey is None:
            h[i] = np.sum((A_c @ Scc) * A_c)
        else:
            Z = A_c - A_p @ W[pkey]
            h[i] = np.sum((A_p @ Uinv[pkey]) * A_p) + np.sum((Z @ Scc) * Z)
    return h, rows, wss
