"""The Schur complement of a block's point blocks, sparse in the images a point is seen in.

A block's Gauss-Newton system, with the whitened Jacobian of observation k
(point p, image m) split into ``A_pk`` (2 x 3) on the point and ``A_ck``
(2 x d_m) on the camera columns of image m (its own parameters and those of
its IO group), has the normal matrix

    [ U     W  ]    U = blockdiag(U_p),  U_p = sum_k A_pk' A_pk (+ GCP information)
    [ W'    N  ]    W_p = sum_k Y_k on image m_k's columns,  Y_k = A_pk' A_ck (3 x d_m)

Eliminating the 3 x 3 point blocks leaves the reduced camera system
S = N - sum_p W_p' U_p^-1 W_p with, for G_l = U_p^-1 Y_l,

    W_p' U_p^-1 W_p = sum_{k, l in p} Y_k' G_l   (on columns of images m_k, m_l),

so S is built from the pairs of
rays of each point, grouped by their pair of images: one matrix product (3 n x d_a)' (3 n x d_b) per pair of overlapping
images. Nothing of size points x all camera columns is formed: the work grows
as points x (rays x parameters per image)^2.

Covariances from the same factorisation (``Sigma_cc = S^-1``, ``G_k = U_p^-1 Y_k``):

    Sigma_pc = -sum_{k in p} G_k Sigma_cc[m_k, :]
    Sigma_pq = delta_pq U_p^-1 + sum_{k in p, l in q} G_k Sigma_cc[m_k, m_l] G_l'

and each observation's redundancy block ``R_k = I - A_k Sigma_k A_k'`` from the
covariance of its own point and image columns only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ._block_kernels import (back_substitute, pair_covariances, ray_gains, ray_redundancy, reduce_gradient,
                             reduce_pairs_blocked)

__all__ = ["ImageRows", "ReducedSystem", "inv_sym3", "ray_pairs"]


def inv_sym3(U) -> np.ndarray:
    """Inverses (n, 3, 3) of symmetric 3 x 3 matrices U (n, 3, 3) by the adjugate (closed form,
    ~10x faster than batched LU); LinAlgError unless every determinant is positive and finite."""
    a, b, c = U[:, 0, 0], U[:, 0, 1], U[:, 0, 2]
    d, e, f = U[:, 1, 1], U[:, 1, 2], U[:, 2, 2]
    A = d * f - e * e
    B = c * e - b * f
    Cc = b * e - c * d
    det = a * A + b * B + c * Cc
    if not np.all(np.isfinite(det) & (det > 0)):
        raise np.linalg.LinAlgError("a point block is not positive definite")
    out = np.empty_like(U)
    r = 1.0 / det
    out[:, 0, 0] = A * r
    out[:, 0, 1] = out[:, 1, 0] = B * r
    out[:, 0, 2] = out[:, 2, 0] = Cc * r
    out[:, 1, 1] = (a * f - c * c) * r
    out[:, 1, 2] = out[:, 2, 1] = (b * c - a * e) * r
    out[:, 2, 2] = (a * d - b * b) * r
    return out


@dataclass
class ImageRows:
    """The whitened Jacobian rows of one image's active observations.

    Attributes
    ----------
    image : int
        Image index.
    obs : (n,) int ndarray
        Observation indices (block order).
    points : (n,) int ndarray
        Point index of each observation.
    cols : (d,) int ndarray
        The camera columns the observations involve (image parameters, then IO).
    A_pt : (n, 2, 3) ndarray
        Whitened Jacobian on the point (zero for points held fixed), 1/m.
    A_cam : (n, 2, d) ndarray
        Whitened Jacobian on ``cols``.
    e : (n, 2) ndarray
        Whitened (and robustly reweighted) residuals.
    Y : (n, 3, d) ndarray, optional
        A_pt' A_cam (computed when not given).
    """

    image: int
    obs: np.ndarray
    points: np.ndarray
    cols: np.ndarray
    A_pt: np.ndarray
    A_cam: np.ndarray
    e: np.ndarray
    Y: np.ndarray | None = None


def ray_pairs(rows: list[ImageRows], var: np.ndarray):
    """The pairs (k, l), k <= l, of rays of each variable point, as indices into the rays of
    ``rows`` concatenated: (K, L) int arrays. Depends only on which rays are active and which
    points variable (cache it across iterations)."""
    pt = np.concatenate([r.points for r in rows]) if rows else np.zeros(0, np.int64)
    ray = np.flatnonzero(var[pt])
    order = ray[np.argsort(pt[ray], kind="stable")]
    p = pt[order]
    starts = np.flatnonzero(np.r_[True, p[1:] != p[:-1]]) if p.size else np.zeros(0, int)
    counts = np.diff(np.r_[starts, p.size])
    K, L = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for r in np.unique(counts):
        s = starts[counts == r]
        O = order[s[:, None] + np.arange(r)[None, :]]  # (n_r, r) rays of the points with r rays
        i, j = np.triu_indices(int(r))
        K.append(O[:, i].ravel())
        L.append(O[:, j].ravel())
    return np.concatenate(K).astype(np.int64), np.concatenate(L).astype(np.int64)


class ReducedSystem:
    """The reduced camera system of a block and its covariances.

    Parameters
    ----------
    rows : list of ImageRows
    U : (N, 3, 3) ndarray
        Point information blocks (GCP information included).
    gp : (N, 3) ndarray
        Gradient of the cost with respect to the points.
    N_cc : (C, C) ndarray
        Normal matrix of the camera columns (priors included).
    gc : (C,) ndarray
        Gradient with respect to the camera columns.
    var : (N,) bool ndarray
        Variable points (the others are not eliminated; their A_pt are zero).
    pairs : (K, L), optional
        `ray_pairs` of the rows (computed when not given).

    Notes
    -----
    The rays of all images are stored together, padded to the largest column count
    (compiled kernels in `estimation._block_kernels` loop over rays and ray pairs).
    """

    def __init__(self, rows, U, gp, N_cc, gc, var, pairs=None):
        self.rows = rows
        self.var = var
        self.n_pts = U.shape[0]
        self.C = N_cc.shape[0]
        M = len(rows)
        self.dims = np.array([r.cols.size for r in rows], np.int64)
        dmax = int(self.dims.max()) if M else 0
        self.cols = np.zeros((M, dmax), np.int64)
        sizes = [r.obs.size for r in rows]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        R = int(self.offsets[-1])
        Y = np.zeros((R, 3, dmax))
        for a, r in enumerate(rows):
            d = self.dims[a]
            self.cols[a, :d] = r.cols
            Y[self.offsets[a]:self.offsets[a + 1], :, :d] = (np.swapaxes(r.A_pt, -1, -2) @ r.A_cam
                                                              if r.Y is None else r.Y)
        self.ray_img = np.repeat(np.arange(M), sizes).astype(np.int64)
        self.ray_pt = (np.concatenate([r.points for r in rows]) if rows else np.zeros(0)).astype(np.int64)
        vi = np.flatnonzero(var)
        self.Uinv = np.zeros_like(U)
        self.Uinv[vi] = inv_sym3(U[vi])
        self.gp = gp
        # per ray G = U^-1 Y; reduced gradient g_red = gc - sum_p W_p' U_p^-1 gp_p
        self.G = np.empty_like(Y)
        ray_gains(self.Uinv, self.ray_pt, Y, self.G)
        self.g_red = gc.copy()
        reduce_gradient(self.G, gp, self.ray_img, self.ray_pt, self.cols, self.dims, self.g_red)
        self.K, self.L = ray_pairs(rows, var) if pairs is None else pairs
        S = N_cc.copy()
        reduce_pairs_blocked(Y, self.G, self.ray_img, self.cols, self.dims, self.K, self.L, S)
        self.S = 0.5 * (S + S.T)
        self._Scc = None
        self._cov = None
        self._rays_of = None

    # ------------------------------------------------------------- the step
    def solve(self):
        """The Gauss-Newton step: (camera step (C,), point steps (N, 3)); RuntimeError if S is not positive definite."""
        try:
            cf = scipy.linalg.cho_factor(self.S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            raise RuntimeError("Indeterminant linear system (the reduced camera system is not positive definite)")
        dc = -scipy.linalg.cho_solve(cf, self.g_red, check_finite=False)
        Wdc = np.zeros((self.n_pts, 3))  # U_p^-1 W_p dc = sum_k G_k dc[cols]
        back_substitute(self.G, dc, self.ray_img, self.ray_pt, self.cols, self.dims, Wdc)
        dp = np.zeros((self.n_pts, 3))
        vi = self.var
        dp[vi] = -(np.einsum("pij,pj->pi", self.Uinv[vi], self.gp[vi]) + Wdc[vi])
        return dc, dp

    # ------------------------------------------------------------- covariances
    @property
    def Scc(self) -> np.ndarray:
        """The camera columns' covariance S^-1 (C, C)."""
        if self._Scc is None:
            Si = np.linalg.inv(self.S)
            self._Scc = 0.5 * (Si + Si.T)
        return self._Scc

    def _covariances(self):
        if self._cov is None:
            cov = self.Uinv.copy()
            cross = np.zeros_like(self.G)
            SB = np.ascontiguousarray(self.Scc[self.cols[:, None, :, None], self.cols[None, :, None, :]])
            pair_covariances(self.G, self.ray_img, self.ray_pt, self.dims, self.K, self.L, SB, cov, cross, True)
            cov[~self.var] = 0.0
            self._cov = (0.5 * (cov + np.swapaxes(cov, -1, -2)), cross)
        return self._cov

    def point_covariances(self) -> np.ndarray:
        """Every point's 3 x 3 covariance (N, 3, 3) in the frame's axes (zero for fixed points)."""
        return self._covariances()[0]

    def ray_covariances(self):
        """Per image (in ``rows`` order): (Sigma_pp (n, 3, 3), Sigma_pc (n, 3, d)) of each ray's point
        and its image's columns."""
        cov, cross = self._covariances()
        out = []
        for a, r in enumerate(self.rows):
            sl = slice(self.offsets[a], self.offsets[a + 1])
            out.append((cov[r.points], cross[sl, :, :self.dims[a]]))
        return out

    def redundancy_blocks(self) -> list[np.ndarray]:
        """Per image: the (n, 2, 2) redundancy blocks R = I - A Sigma A' of its rays (as
        `estimation.blunders.redundancy_blocks`), each from the covariance of its own point and
        image columns (compiled, `estimation._block_kernels.ray_redundancy`)."""
        cov, cross = self._covariances()
        Scc = np.ascontiguousarray(self.Scc)
        out = []
        for a, r in enumerate(self.rows):
            R = np.empty((r.obs.size, 2, 2))
            ray_redundancy(np.ascontiguousarray(r.A_pt), np.ascontiguousarray(r.A_cam), int(self.offsets[a]),
                           self.ray_pt, int(self.dims[a]), cov, cross, np.ascontiguousarray(Scc[np.ix_(r.cols, r.cols)]), R)
            out.append(R)
        return out

    def point_effects(self) -> list[np.ndarray]:
        """Per image (in ``rows`` order): B (n, 3, 2) = Sigma_pp A_pt' + Sigma_pc A_cam', the move of
        each ray's point estimate per unit whitened change of that ray's measurement (frame axes,
        metres per sigma: a measurement moved by +h px moves the point by B h / sigma_px; zero for
        fixed points)."""
        cov, cross = self._covariances()
        out = []
        for a, r in enumerate(self.rows):
            sl = slice(self.offsets[a], self.offsets[a + 1])
            d = int(self.dims[a])
            out.append(cov[r.points] @ np.swapaxes(r.A_pt, -1, -2)
                       + cross[sl, :, :d] @ np.swapaxes(r.A_cam, -1, -2))
        return out

    def point_gains(self, p: int) -> np.ndarray:
        """sum_{k in p} G_k on the camera columns: U_p^-1 W_p (3, C)."""
        if self._rays_of is None:
            order = np.argsort(self.ray_pt, kind="stable")
            self._rays_of = (order, np.searchsorted(self.ray_pt[order], np.arange(self.n_pts + 1)))
        order, bounds = self._rays_of
        out = np.zeros((3, self.C))
        for k in order[bounds[p]:bounds[p + 1]]:
            a = self.ray_img[k]
            d = self.dims[a]
            out[:, self.cols[a, :d]] += self.G[k, :, :d]
        return out
