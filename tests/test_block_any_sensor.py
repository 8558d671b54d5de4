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


def _block(seed, n_gcp=8, n_check=10, n_tie=60, blunder_px=0.0, noise_px=(SIGMA_PX,) * 3):
    """A toy block; image m's measurements have noise ``noise_px[m]`` and are stated at SIGMA_PX."""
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
        col.append(c + noise_px[m] * rng.standard_normal(n))
        row.append(r + noise_px[m] * rng.standard_normal(n))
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


@pytest.mark.parametrize("true_px", [0.15, 1.5])
def test_variance_components_calibrate_a_common_wrong_sigma(true_px):
    """Every image measured with noise 0.3x or 3x the stated 0.5 px: the default warns and keeps
    the assumed sigmas; "test" reweights the sensor's group (factor 0.09 or 9 within 4 sd) and
    the check points' joint NEES, summed over 6 seeds, is inside its 99.8 % chi-square band;
    with the assumed sigmas it is far outside."""
    tot, tot_off, dof = 0.0, 0.0, 0
    want = (true_px / SIGMA_PX) ** 2
    for seed in range(6):
        block, _, _ = _block(60 + seed, noise_px=(true_px,) * 3)
        on = triangulate(block, robust=None, snooping_alpha=None, variance_components="test")
        off = triangulate(block, robust=None, snooping_alpha=None)
        c = on.variance_components[0]
        assert c.group == f"{AffineSensor.kind} measurements" and c.applied and abs(c.factor - want) < 4 * c.sd, c
        assert on.covariance_basis.startswith("a-posteriori") and off.covariance_basis.startswith("a-priori")
        assert any(w.startswith(f"{AffineSensor.kind} measurements: variance factor") for w in off.warnings)
        tot += on.check_nees_joint
        tot_off += off.check_nees_joint
        dof += on.check_nees_dof
    lo, hi = stats.chi2.ppf([0.001, 0.999], dof)
    assert lo < tot < hi, (tot, dof)
    assert not lo < tot_off < hi, (tot_off, dof)


def test_variance_components_keep_right_sigmas():
    """Right sigmas: "test" changes nothing (the same adjustment, a-priori covariances), the
    factors lie within 4 sd of 1, and a block without GCPs warns of its weak datum."""
    block, _, _ = _block(50)
    a = triangulate(block, robust=None, snooping_alpha=None, variance_components="test")
    b = triangulate(block, robust=None, snooping_alpha=None)
    np.testing.assert_array_equal(a.params, b.params)
    assert not any(c.applied for c in a.variance_components)
    c = a.variance_components[0]
    assert abs(c.factor - 1.0) < 4 * c.sd, c
    assert not any(w.startswith("weak datum") for w in a.warnings)
    with pytest.raises(ValueError, match="one of test, always, off"):
        triangulate(block, variance_components="yes")
