"""Compiled Gauss-Newton step of the batch intersection (numba).

One loop over points; for each point, one pass over the images that see it:
project with `factors._rpc_kernels.project_with_jacobian`, form the metric
Jacobian (pixels per metre east/north/up at the point), accumulate the
3x3 normal matrix, solve it by the explicit symmetric inverse. Doing this per
point in compiled code avoids numpy's per-call cost on millions of 3x3
matrices (about 5x faster than batched ``np.matmul``/``np.linalg.solve``).

Packed models: ``offs`` (M, 10) and ``coef`` (4 M, 20) with image m's four
polynomials in rows 4m .. 4m + 3 (the layouts of `factors._rpc_kernels`).

`gn_step_kernel` is one loop body compiled in parallel and serially
(`factors._rpc_kernels.SizeDispatch`): calls with fewer than 4,096
observations (points x images), such as the last iterations on the few
points still moving, run serially and skip the thread-pool launch.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from factors._rpc_kernels import SizeDispatch, project_with_jacobian


def _gn_step_body(
    lon, lat, h, col, row, seen, W, offs, coef, m_lon, m_lat, active, want_details,
    dx, cov, chi2, ok, resid, rays,
):
    """Normal equations, Gauss-Newton step, covariance and chi2 of every active point.

    Parameters (n points, M images)
    ----------
    lon, lat, h : (n,) current estimate, deg, deg, m
    col, row : (n, M) measurements, px (ignored where not ``seen``)
    seen : (n, M) bool
    W : (n, M, 2, 2) weights, 1/px^2
    offs, coef : packed models, see the module docstring
    m_lon, m_lat : (n,) metres per degree of longitude / latitude at the estimate
    active : (n,) bool, points to process (others untouched)
    want_details : bool, also write ``resid`` (n, M, 2) px and ``rays`` (n, M, 3)

    Outputs
    -------
    dx : (n, 3) step in metres east, north, up (dx = -A^-1 b)
    cov : (n, 3, 3) A^-1, m^2
    chi2 : (n,) sum of e' W e
    ok : (n,) bool, A positive definite (all leading minors > 0)
    """
    n = lon.shape[0]
    M = offs.shape[0]
    for i in prange(n):
        if not active[i]:
            continue
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        b0 = b1 = b2 = 0.0
        c2 = 0.0
        for m in range(M):
            if not seen[i, m]:
                continue
            c, r, j00, j01, j02, j10, j11, j12, _dl, _ds = project_with_jacobian(
                coef, 4 * m, offs[m], lon[i], lat[i], h[i]
            )
            ec = c - col[i, m]
            er = r - row[i, m]
            # px/deg -> px per metre east / north at the point
            j00 /= m_lon[i]
            j10 /= m_lon[i]
            j01 /= m_lat[i]
            j11 /= m_lat[i]
            w00 = W[i, m, 0, 0]
            w01 = W[i, m, 0, 1]
            w11 = W[i, m, 1, 1]
            # (W J) columns
            u0 = w00 * j00 + w01 * j10
            u1 = w00 * j01 + w01 * j11
            u2 = w00 * j02 + w01 * j12
            v0 = w01 * j00 + w11 * j10
            v1 = w01 * j01 + w11 * j11
            v2 = w01 * j02 + w11 * j12
            a00 += j00 * u0 + j10 * v0
            a01 += j00 * u1 + j10 * v1
            a02 += j00 * u2 + j10 * v2
            a11 += j01 * u1 + j11 * v1
            a12 += j01 * u2 + j11 * v2
            a22 += j02 * u2 + j12 * v2
            b0 += u0 * ec + v0 * er
            b1 += u1 * ec + v1 * er
            b2 += u2 * ec + v2 * er
            c2 += ec * (w00 * ec + w01 * er) + er * (w01 * ec + w11 * er)
            if want_details:
                resid[i, m, 0] = ec
                resid[i, m, 1] = er
                # ray direction: null vector of the 2x3 Jacobian (cross product of its rows)
                rays[i, m, 0] = j01 * j12 - j02 * j11
                rays[i, m, 1] = j02 * j10 - j00 * j12
                rays[i, m, 2] = j00 * j11 - j01 * j10
        # symmetric 3x3 inverse by cofactors
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        det = a00 * c00 + a01 * c01 + a02 * c02
        good = (a00 > 0.0) and (a00 * a11 - a01 * a01 > 0.0) and (det > 0.0) and np.isfinite(det)
        ok[i] = good
        chi2[i] = c2
        if not good:
            dx[i, 0] = dx[i, 1] = dx[i, 2] = np.nan
            continue
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        inv = 1.0 / det
        q00 = c00 * inv
        q01 = c01 * inv
        q02 = c02 * inv
        q11 = c11 * inv
        q12 = c12 * inv
        q22 = c22 * inv
        cov[i, 0, 0] = q00
        cov[i, 0, 1] = cov[i, 1, 0] = q01
        cov[i, 0, 2] = cov[i, 2, 0] = q02
        cov[i, 1, 1] = q11
        cov[i, 1, 2] = cov[i, 2, 1] = q12
        cov[i, 2, 2] = q22
        dx[i, 0] = -(q00 * b0 + q01 * b1 + q02 * b2)
        dx[i, 1] = -(q01 * b0 + q11 * b1 + q12 * b2)
        dx[i, 2] = -(q02 * b0 + q12 * b1 + q22 * b2)


def _observations(args):
    """Batch size of a `gn_step_kernel` call: points x images (``col`` is (n, M))."""
    return args[3].size


# serial below ~1 ms of serial work: 420 ns per point of 2 images, about 210 ns
# per (point, image); measurements in the `factors._rpc_kernels` docstring
# ("Serial and parallel")
gn_step_kernel = SizeDispatch(_gn_step_body, "gn_step_kernel", 4_096, size=_observations)
