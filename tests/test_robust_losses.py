"""The vectorised Huber and Cauchy losses and weights equal GTSAM's own C++ mEstimators."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.blunders import robust_cost, robust_estimator, robust_sqrt_weights


@pytest.mark.parametrize("name,k", [("huber", 1.345), ("huber", 3.0), ("cauchy", 2.3849), ("cauchy", 0.5)])
def test_vectorised_losses_equal_gtsam(name, k):
    est = robust_estimator(name, k)
    e = np.concatenate([[0.0, k, -k, 1e-12], np.random.default_rng(1).normal(0, 4 * k, 200)])
    w_gtsam = np.array([est.weight(float(x)) for x in e])
    loss_gtsam = sum(est.loss(float(x)) for x in e)
    np.testing.assert_allclose(robust_sqrt_weights(est, e) ** 2, w_gtsam, rtol=1e-14, atol=0)
    assert robust_cost(est, e) == pytest.approx(loss_gtsam, rel=1e-13)
