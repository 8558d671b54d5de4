"""A sensor kind defined outside the package takes part in a block adjustment.

The toy affine camera of `tests.test_sensor_resection` (col = a0 + a1 E + a2 N + a3 U, row =
b0 + ...; its module is the only place it exists) joins `estimation.triangulate` as a `Sensor`
object: three such cameras with different height gains (so their rays cross), exact GCPs, tie
and check points with Gaussian noise. Truth known: the parameters and check points come back
within their reported covariances, the Schur and GTSAM backends agree, a blunder is found, and
the adjusted toy is written back through its own ``write``. Nothing in `estimation` names the kind.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from estimation.refinement import BlockObservations, BlockPoints
from estimation.triangulation import Block, BlockImage, triangulate

from .test_sensor_resection import FRAME, AffineSensor

SIGMA_PX = 0.5
AGREE_REL = 1e-6  # Schur vs GTSAM backend: relative in estimates (per sd) and covariances
# three toy views: gains in px/m; the U gains differ so that rays from different images intersect
TRUTHS = (np.array([5000.0, 2.0, 0.1, 0.9, 4000.0, -0.15, 2.0, -0.3]),
          np.array([5100.0, 2.0, -0.05, -0.8, 3900.0, 0.1, 2.0, 0.4]),
          np.array([4900.0, 1.9, 0.2, 0.1, 4100.0, -0.1, 2.1, 1.0]))
START_SD = np.array([20.0, 0.01, 0.01, 0.01] * 2)  # a-priori error of each parameter, px and px/m


def _block(seed, n_gcp=8, n_check=10, n_tie=60, blunder_px=0.0):
    rng = np.random.default_rng(seed)
    n = n_gcp + n_check + n_tie
    P = np.column_stack([rng.uniform(-500.0, 500.0, (n, 2)), rng.uniform(0.0, 300.0, n)])
    role = np.array(["gcp"] * n_gcp + ["check"] * n_check + ["tie"] * n_tie, dtype=object)
    nominal = [AffineSensor(FRAME, t + START_SD * rng.standard_normal(8)) for t in TRUTHS]
    pt, img, col, row = [], [], [], []
    for m, t in enumerate(TRUTHS):
        c, r = AffineSensor(FRAME, t).project(P).pixels.T
        pt.append(np.arange(n))
        img.append(np.full(n, m))
        col.append(c + SIGMA_PX * rng.standard_normal(n))
        row.append(r + SIGMA_PX * rng.standard_normal(n))
    pt, img, col, row = (np.concatenate(a) for a in (pt, img, col, row))
    bad = -1
    if blunder_px:
        bad = int(np.flatnonzero((role[pt] == "tie"))[5])
        col[bad] += blunder_px
    lon, lat, h = FRAME.enu2geodetic(P)
    tie = role == "tie"
    lon[tie] = lat[tie] = h[tie] = np.nan
    points = BlockPoints(tuple(f"p{i}" for i in range(n)), lon, lat, h, role, np.zeros((n, 3, 3)))
    obs = BlockObservations(pt, img, col, row, np.full(pt.size, SIGMA_PX))
    images = tuple(BlockImage(f"toy{m}", AffineSensor.kind, s) for m, s in enumerate(nominal))
    return Block(images, points, obs, frame=FRAME), P, bad


@pytest.fixture(scope="module")
def adjusted():
    block, P, _ = _block(1)
    return block, P, triangulate(block, robust=None, snooping_alpha=None), \
        triangulate(block, robust=None, snooping_alpha=None, backend="schur")


def test_toy_block_recovers_the_truth_within_its_covariance(adjusted):
    block, P, res, _ = adjusted
    assert res.converged
    e = res.params - np.concatenate(TRUTHS)
    nees = float(e @ np.linalg.solve(res.cov_params, e))
    assert stats.chi2.sf(nees, e.size) > 1e-4 and stats.chi2.cdf(nees, e.size) > 1e-4, nees
    chk = res.check
    assert chk is not None and len(chk.ids) == 10
    assert stats.chi2.sf(res.check_nees_joint, res.check_nees_dof) > 1e-4
    assert 0.5 < res.variance_factor < 1.5
    # no prior on the toy's parameters: nothing is prior-dominated
    assert res.prior_dominated == ()


def test_toy_block_schur_equals_gtsam(adjusted):
    _, _, g, s = adjusted
    sd = np.sqrt(np.diag(g.cov_params))
    np.testing.assert_array_less(np.abs(s.params - g.params), AGREE_REL * sd)
    np.testing.assert_allclose(s.cov_params, g.cov_params, rtol=AGREE_REL, atol=AGREE_REL * np.abs(g.cov_params).max())
    ok = np.isfinite(g.points_cov_enu_m2).all(axis=(1, 2)) & (np.abs(g.points_cov_enu_m2).sum(axis=(1, 2)) > 0)
    np.testing.assert_allclose(s.points_cov_enu_m2[ok], g.points_cov_enu_m2[ok], rtol=AGREE_REL,
                               atol=AGREE_REL * np.abs(g.points_cov_enu_m2[ok]).max())


def test_toy_block_finds_a_blunder_and_writes_back(tmp_path):
    block, _, bad = _block(2, blunder_px=30.0)
    res = triangulate(block)
    rej = [r.index for r in res.rejected]
    located = [r.index for r in res.rejected if r.located]
    # the blunder, and at most one false alarm (alpha = 0.001 over 234 observations expects 0.23):
    # a good ray, or a point rejected whole because the tests could not tell which ray was wrong
    assert bad in located and len(located) + len(res.unlocatable_points) <= 2, rej
    paths = res.write_models(tmp_path)
    back, _ = AffineSensor.read_support(paths["toy0"])
    np.testing.assert_array_equal(back.ravel(), res.images[0].values)
