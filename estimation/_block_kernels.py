"""Compiled (numba, serial) per-ray products of the block's normal equations.

Each image's rays contribute small matrix products (2 x 3 by 2 x d) that numpy's
batched matmul evaluates at about a microsecond each, in per-matrix overhead; one
loop here costs tens of nanoseconds per ray. Formulas: `estimation.block_schur`.
"""

from __future__ import annotations

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True, fastmath={"reassoc", "contract"})
"""Reassociation and fused multiply-adds only (no finite-math assumptions: NaN and inf propagate):
LLVM then vectorises the sums over a ray's columns (pair_covariances 1.8x, reduce_pairs_blocked
1.1x on the 50-image pushbroom block, 18 columns an image); results change at rounding level."""

__all__ = ["accumulate_rays", "back_substitute", "pair_covariances", "ray_gains", "ray_redundancy",
           "reduce_gradient", "reduce_pairs_blocked"]


@numba.njit(**_JIT)
def accumulate_rays(A_pt, A_cam, e, pts, U, gp, Y):  # pragma: no cover (compiled)
    """Add one image's rays to the point blocks of the normal equations.

    A_pt (n, 2, 3), A_cam (n, 2, d), e (n, 2) whitened; pts (n,) point rows. Adds
    A_pt' A_pt to U[pts] (N, 3, 3) and A_pt' e to gp[pts] (N, 3); sets Y (n, 3, d) =
    A_pt' A_cam. The image's own block A_cam' A_cam and gradient A_cam' e are one BLAS
    product each (`estimation.triangulation._Problem.normal_blocks`): 5x faster than here.
    """
    n = A_pt.shape[0]
    d = A_cam.shape[2]
    for i in range(n):
        p = pts[i]
        for r in range(3):
            gp[p, r] += A_pt[i, 0, r] * e[i, 0] + A_pt[i, 1, r] * e[i, 1]
            for c in range(3):
                U[p, r, c] += A_pt[i, 0, r] * A_pt[i, 0, c] + A_pt[i, 1, r] * A_pt[i, 1, c]
            for c in range(d):
                Y[i, r, c] = A_pt[i, 0, r] * A_cam[i, 0, c] + A_pt[i, 1, r] * A_cam[i, 1, c]


@numba.njit(**_JIT)
def ray_gains(Uinv, pts, Y, G):  # pragma: no cover (compiled)
    """G[i] = Uinv[pts[i]] @ Y[i]: Uinv (N, 3, 3), Y (n, 3, d) -> G (n, 3, d)."""
    n = Y.shape[0]
    d = Y.shape[2]
    for i in range(n):
        p = pts[i]
        for r in range(3):
            for c in range(d):
                G[i, r, c] = Uinv[p, r, 0] * Y[i, 0, c] + Uinv[p, r, 1] * Y[i, 1, c] + Uinv[p, r, 2] * Y[i, 2, c]


@numba.njit(**_JIT)
def reduce_gradient(G, gp, ray_img, ray_pt, cols, dims, g):  # pragma: no cover (compiled)
    """g[cols of image(k)] -= G_k' gp[point(k)] for every ray k."""
    for k in range(G.shape[0]):
        a, p = ray_img[k], ray_pt[k]
        for i in range(dims[a]):
            g[cols[a, i]] -= G[k, 0, i] * gp[p, 0] + G[k, 1, i] * gp[p, 1] + G[k, 2, i] * gp[p, 2]


@numba.njit(**_JIT)
def back_substitute(G, dc, ray_img, ray_pt, cols, dims, out):  # pragma: no cover (compiled)
    """out[point(k)] += G_k dc[cols of image(k)] for every ray k (out (N, 3))."""
    for k in range(G.shape[0]):
        a, p = ray_img[k], ray_pt[k]
        for t in range(3):
            acc = 0.0
            for i in range(dims[a]):
                acc += G[k, t, i] * dc[cols[a, i]]
            out[p, t] += acc


@numba.njit(**_JIT)
def pair_covariances(G, ray_img, ray_pt, dims, K, L, SB, cov, cross, want_cross):  # pragma: no cover
    """Point covariances and ray cross covariances from Scc = S^-1.

    SB (M, M, dmax, dmax): the blocks Scc[cols of a, cols of b] (contiguous: the loops read
    rows of them). cov[point] += G_k Scc[a, b] G_l' (+ its transpose for k != l), for every
    pair; when ``want_cross``: cross (R, 3, dmax)[l] -= G_k Scc[a, b] and, k != l,
    cross[k] -= G_l Scc[b, a] (Sigma_pc of each ray's point with its own image's columns).
    """
    dmax = G.shape[2]
    H = np.empty((3, dmax))
    for q in range(K.shape[0]):
        k, l = K[q], L[q]
        a, b = ray_img[k], ray_img[l]
        da, db = dims[a], dims[b]
        p = ray_pt[k]
        # H = G_k Scc[a, b]  (3 x db)
        for t in range(3):
            for j in range(db):
                H[t, j] = 0.0
            for i in range(da):
                g = G[k, t, i]
                for j in range(db):
                    H[t, j] += g * SB[a, b, i, j]
        for t in range(3):
            for u in range(3):
                acc = 0.0
                for j in range(db):
                    acc += H[t, j] * G[l, u, j]
                cov[p, t, u] += acc
                if k != l:
                    cov[p, u, t] += acc
        if want_cross:
            for t in range(3):
                for j in range(db):
                    cross[l, t, j] -= H[t, j]
            if k != l:  # Scc[b, a][j, i] = Scc[a, b][i, j]
                for t in range(3):
                    for i in range(da):
                        acc = 0.0
                        for j in range(db):
                            acc += G[l, t, j] * SB[a, b, i, j]
                        cross[k, t, i] -= acc


@numba.njit(**_JIT)
def reduce_pairs_blocked(Y, G, ray_img, cols, dims, K, L, S):  # pragma: no cover (compiled)
    """S -= sum over ray pairs (k, l) of one point of Y_k' G_l on (cols of image(k), cols of image(l)).

    Y, G (R, 3, dmax) per ray (padded); ray_img (R,); cols (M, dmax), dims (M,); K, L (P,)
    the pairs with k <= l in the ray order of a point (each unordered pair once; for
    different images the transpose block is added too). Accumulated per pair of images in
    contiguous blocks, then added to S once (scattered updates of S per pair were slower).
    """
    M = cols.shape[0]
    dmax = Y.shape[2]
    B = np.zeros((M, M, dmax, dmax))
    for q in range(K.shape[0]):
        k, l = K[q], L[q]
        a, b = ray_img[k], ray_img[l]
        da, db = dims[a], dims[b]
        for i in range(da):
            y0, y1, y2 = Y[k, 0, i], Y[k, 1, i], Y[k, 2, i]
            for j in range(db):
                B[a, b, i, j] += y0 * G[l, 0, j] + y1 * G[l, 1, j] + y2 * G[l, 2, j]
        if k != l and a == b:  # a point seen twice in one image: the (l, k) term too
            for i in range(da):
                y0, y1, y2 = Y[l, 0, i], Y[l, 1, i], Y[l, 2, i]
                for j in range(db):
                    B[a, b, i, j] += y0 * G[k, 0, j] + y1 * G[k, 1, j] + y2 * G[k, 2, j]
    for a in range(M):
        for b in range(M):
            da, db = dims[a], dims[b]
            for i in range(da):
                for j in range(db):
                    v = B[a, b, i, j]
                    if v != 0.0:
                        S[cols[a, i], cols[b, j]] -= v
                        if a != b:
                            S[cols[b, j], cols[a, i]] -= v


@numba.njit(**_JIT)
def ray_redundancy(A_pt, A_cam, rows0, ray_pt, dim, cov_pt, cross, Saa, out):  # pragma: no cover
    """R = I - A Sigma A' (2 x 2) of the rays rows0 .. rows0 + n of one image.

    A = [A_pt (2 x 3), A_cam (2 x d)]; Sigma = [[cov_pt[p], cross[k]], [cross[k]', Saa]] with
    Saa (d, d) the image's own block of Scc.
    """
    n = A_pt.shape[0]
    d = dim
    T = np.empty((2, 3 + d))  # A Sigma
    for i in range(n):
        k = rows0 + i
        p = ray_pt[k]
        for r in range(2):
            for c in range(3):  # point columns of A Sigma
                acc = 0.0
                for t in range(3):
                    acc += A_pt[i, r, t] * cov_pt[p, t, c]
                for t in range(d):
                    acc += A_cam[i, r, t] * cross[k, c, t]
                T[r, c] = acc
            for c in range(d):  # camera columns
                acc = 0.0
                for t in range(3):
                    acc += A_pt[i, r, t] * cross[k, t, c]
                for t in range(d):
                    acc += A_cam[i, r, t] * Saa[t, c]
                T[r, 3 + c] = acc
        for r in range(2):
            for s in range(2):
                acc = 0.0
                for c in range(3):
                    acc += T[r, c] * A_pt[i, s, c]
                for c in range(d):
                    acc += T[r, 3 + c] * A_cam[i, s, c]
                out[i, r, s] = (1.0 if r == s else 0.0) - acc
        v = 0.5 * (out[i, 0, 1] + out[i, 1, 0])
        out[i, 0, 1] = v
        out[i, 1, 0] = v
