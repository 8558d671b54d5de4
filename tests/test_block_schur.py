"""The sparse Schur complement (`estimation.block_schur`) equals the dense normal equations.

Independent truth: the full normal matrix [[U, W], [W', N]] of random whitened rows
(points x all camera columns, formed densely here) solved and inverted by numpy. Cases:
rays in 2-4 images, images of different parameter counts, an IO group shared by two
images (overlapping camera columns), a point seen twice in one image, a fixed point.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimation.block_schur import ImageRows, ReducedSystem, inv_sym3


def _random_block(seed):
    rng = np.random.default_rng(seed)
    n_pts = 40
    dims = [6, 6, 9, 4, 6]  # image parameter counts
    group = {0: 3, 1: 3}  # images 0 and 1 share an IO group of 3 columns
    offs = np.concatenate([[0], np.cumsum(dims)])
    C = int(offs[-1]) + 3
    cols = []
    for m, d in enumerate(dims):
        c = list(range(offs[m], offs[m + 1]))
        if m in group:
            c += list(range(offs[-1], offs[-1] + group[m]))
        cols.append(np.array(c))
    obs = []  # (point, image)
    for p in range(n_pts):
        k = rng.integers(2, 5)
        for m in rng.choice(len(dims), size=k, replace=False):
            obs.append((p, int(m)))
    obs.append((3, next(m for (p, m) in obs if p == 3)))  # point 3 seen twice in one image
    obs = np.array(obs)
    var = np.ones(n_pts, bool)
    var[7] = False  # a fixed point (exact GCP)
    rows = []
    for m in range(len(dims)):
        sel = np.flatnonzero(obs[:, 1] == m)
        A_pt = rng.normal(size=(sel.size, 2, 3))
        A_pt[~var[obs[sel, 0]]] = 0.0
        A_cam = rng.normal(size=(sel.size, 2, cols[m].size))
        e = rng.normal(size=(sel.size, 2))
        rows.append(ImageRows(m, sel, obs[sel, 0], cols[m], A_pt, A_cam, e))
    # dense Jacobian: columns = 3 per point, then C camera columns
    K = obs.shape[0]
    A = np.zeros((2 * K, 3 * n_pts + C))
    b = np.zeros(2 * K)
    for r in rows:
        for j, i in enumerate(r.obs):
            p = r.points[j]
            A[2 * i:2 * i + 2, 3 * p:3 * p + 3] = r.A_pt[j]
            A[2 * i:2 * i + 2, 3 * n_pts + r.cols] = r.A_cam[j]
            b[2 * i:2 * i + 2] = r.e[j]
    H = A.T @ A
    H[3 * n_pts:, 3 * n_pts:] += np.diag(rng.uniform(0.1, 1.0, C))  # camera priors
    H[21:24, 21:24] = np.eye(3)  # the fixed point's columns: not a variable
    g = A.T @ b
    g[21:24] = 0.0
    U = np.array([H[3 * p:3 * p + 3, 3 * p:3 * p + 3] for p in range(n_pts)])
    gp = g[:3 * n_pts].reshape(n_pts, 3)
    red = ReducedSystem(rows, U, gp, H[3 * n_pts:, 3 * n_pts:].copy(), g[3 * n_pts:].copy(), var)
    return red, H, g, rows, n_pts, var


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_step_and_covariances_equal_the_dense_solution(seed):
    red, H, g, rows, n_pts, var = _random_block(seed)
    keep = np.r_[np.repeat(var, 3), np.ones(H.shape[0] - 3 * n_pts, bool)]
    Hv = H[np.ix_(keep, keep)]
    x = -np.linalg.solve(Hv, g[keep])
    Cov = np.linalg.inv(Hv)
    nv = 3 * int(var.sum())
    dc, dp = red.solve()
    np.testing.assert_allclose(dc, x[nv:], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(dp[var].ravel(), x[:nv], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(red.Scc, Cov[nv:, nv:], rtol=1e-9, atol=1e-12)
    pc = red.point_covariances()
    dense_pc = np.array([Cov[3 * j:3 * j + 3, 3 * j:3 * j + 3] for j in range(int(var.sum()))])
    np.testing.assert_allclose(pc[var], dense_pc, rtol=1e-9, atol=1e-12)
    assert np.all(pc[~var] == 0)
    # each ray's (point, image columns) cross covariance
    where = np.cumsum(var) - 1
    for r, (S_pp, S_pc) in zip(rows, red.ray_covariances()):
        for j, p in enumerate(r.points):
            if not var[p]:
                continue
            q = 3 * where[p]
            np.testing.assert_allclose(S_pc[j], Cov[q:q + 3, nv + r.cols], rtol=1e-9, atol=1e-12)
    # point-to-camera gains U_p^-1 W_p
    p = 5
    q = 3 * where[p]
    np.testing.assert_allclose(-red.point_gains(p) @ red.Scc, Cov[q:q + 3, nv:], rtol=1e-9, atol=1e-12)


def test_closed_form_inverse():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(100, 3, 3))
    U = X @ np.swapaxes(X, -1, -2) + 1e-3 * np.eye(3)
    np.testing.assert_allclose(inv_sym3(U), np.linalg.inv(U), rtol=1e-9, atol=1e-9)
    with pytest.raises(np.linalg.LinAlgError):
        inv_sym3(np.zeros((2, 3, 3)))


@pytest.mark.parametrize("seed", [0, 3])
def test_redundancy_blocks_equal_the_dense_formula(seed):
    """R_k = I - A_k Sigma A_k' with Sigma the dense inverse normal matrix (rows of ray k)."""
    red, H, g, rows, n_pts, var = _random_block(seed)
    keep = np.r_[np.repeat(var, 3), np.ones(H.shape[0] - 3 * n_pts, bool)]
    Cov = np.linalg.inv(H[np.ix_(keep, keep)])
    nv = 3 * int(var.sum())
    where = np.cumsum(var) - 1
    for r, R in zip(rows, red.redundancy_blocks()):
        for j, p in enumerate(r.points):
            idx = np.r_[np.arange(3 * where[p], 3 * where[p] + 3) if var[p] else np.zeros(0, int), nv + r.cols]
            A = np.concatenate([r.A_pt[j] if var[p] else np.zeros((2, 0)), r.A_cam[j]], axis=1)
            ref = np.eye(2) - A @ Cov[np.ix_(idx, idx)] @ A.T
            np.testing.assert_allclose(R[j], 0.5 * (ref + ref.T), rtol=1e-9, atol=1e-11)


def test_point_with_parallel_rays_is_named():
    """A tie point whose two rays come from two images with one projection centre (a copy of a
    frame image: its 3 x 3 information has rank 2) is reported by id (RankDeficiencyError), not
    adjusted; with its second ray in an image of the block instead, it adjusts."""
    import dataclasses

    from estimation.degeneracy import RankDeficiencyError
    from estimation.refinement import BlockObservations
    from estimation.triangulation import triangulate
    from studies.rigorous_blocks import simulate_frame_block

    sim = simulate_frame_block(4, 60, 8, seed=5, n_check=0, blunder_rate=0.0)
    b = sim.block
    o = b.observations
    tie = int(np.flatnonzero(b.points.role == "tie")[0])
    rays = np.flatnonzero(o.point == tie)
    keep = np.ones(o.point.size, bool)
    keep[rays[2:]] = False  # two rays left
    good = BlockObservations(o.point[keep], o.image[keep], o.col[keep], o.row[keep], o.sigma_px[keep])
    res = triangulate(dataclasses.replace(b, observations=good), robust=None, snooping_alpha=None)
    assert np.isfinite(res.points_enu_m[tie]).all()
    img = o.image.copy()
    first = int(o.image[rays[0]])
    img[rays[1]] = len(b.images)  # the second ray in a copy of the first ray's image
    col, row = o.col.copy(), o.row.copy()
    col[rays[1]], row[rays[1]] = col[rays[0]] + 3.0, row[rays[0]] - 2.0
    bad = BlockObservations(o.point[keep], img[keep], col[keep], row[keep], o.sigma_px[keep])
    images = b.images + (dataclasses.replace(b.images[first], id="copy"),)
    with pytest.raises(RankDeficiencyError, match=str(b.points.ids[tie])):
        triangulate(dataclasses.replace(b, images=images, observations=bad), robust=None, snooping_alpha=None)
