"""The along-track tri-stereo study (`studies.locatable_blunders`): blunders located or their points
rejected whole, none pinned on a good ray, and no point beyond its covariance that the result does not
either flag or bound by its external reliability.

Truth: the simulation's own blunders and true points (real Pleiades-1A RPCs, biased copies)."""

from __future__ import annotations

import pytest

from studies.locatable_blunders import run


def _check(tot):
    assert tot["found"] >= 0.98 * tot["blunders"], tot
    assert tot["false_alarms"] <= 0.005 * tot["good"], tot
    # a point beyond its covariance at p = 1e-6 is flagged, or it is within what the result says an
    # undetected blunder can do to it (its external reliability)
    for nees, rel in zip(tot["silent_nees"], tot["silent_reliability"]):
        assert nees <= rel, tot


@pytest.mark.parametrize("direction", ["line", "any"])
def test_tri_stereo_blunders_few_seeds(direction):
    """5 seeds, 7 % of the points with a 5-50 px blunder."""
    _check(run(range(5), direction=direction, log=lambda *_: None))


@pytest.mark.slow
@pytest.mark.parametrize("direction", ["line", "any"])
def test_tri_stereo_blunders_20_seeds(direction):
    """20 seeds: at most one point silently beyond its covariance (a blunder below the minimal
    detectable one), and that within its external reliability."""
    tot = run(range(20), direction=direction, log=lambda *_: None)
    _check(tot)
    assert tot["beyond_silent"] <= 1, tot
