"""Simulated blocks of usgscsm cameras: the CTX image with a second, simulated view.

`ctx_stereo_pair` turns usgscsm's CTX line scanner (Mars, ``tests/data/csm/ctxLineScan.json``)
into a stereo pair: the second view is the same camera displaced cross-track (usgscsm's
cross-track position bias) and rolled back so that its centre sees the same ground, a
base-to-height ratio of about 0.2. `simulate_csm_block` draws the cameras' true parameters
from their priors, places tie, control and check points on the ground both images see,
and measures them with Gaussian pixel noise: a `estimation.triangulation.Block` whose truth
is known.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimation.refinement import BlockObservations, BlockPoints
from estimation.triangulation import Block, BlockImage
from factors.csm import read_csm
from factors.sensors import CSMSensor

__all__ = ["CTX_ISD", "ctx_stereo_pair", "CSMScene", "simulate_csm_block"]

CTX_ISD = Path(__file__).resolve().parents[1] / "tests" / "data" / "csm" / "ctxLineScan.json"
"""usgscsm's CTX test ISD (origin: tests/data/csm/SOURCES.md)."""


def ctx_stereo_pair(baseline_m: float = 60e3, path=CTX_ISD):
    """The CTX camera and a second view ``baseline_m`` cross-track, looking at the same ground.

    Returns
    -------
    first, second : factors.csm.CSMLineScanner
        ``second`` is ``first`` with usgscsm's cross-track position bias set to ``baseline_m``
        and its omega and phi biases (metres, usgscsm's units) solved (Newton, 2 x 2) so that
        the ground of the first image's centre at height 0 projects to the second's centre.
    frame : LocalFrame
        On Mars, at that ground point.
    """
    first = read_csm(path)
    frame = CSMSensor.default_frame(first)
    s1 = CSMSensor(first, frame)
    centre = np.array([first.n_samples / 2.0 - 0.5, first.n_lines / 2.0 - 0.5])
    p0, _ = s1.localize(centre[:1], centre[1:], np.zeros(1))
    p = np.zeros(16)
    p[1] = baseline_m
    for _ in range(20):
        pr = CSMSensor(first, frame, p).project_jacobians(p0)
        r = pr.pixels[0] - centre
        if np.abs(r).max() < 1e-6:
            break
        J = pr.J_params[0][:, [6, 7]]
        p[[6, 7]] -= np.linalg.solve(J, r)
    else:  # pragma: no cover - the geometry above converges in a few steps
        raise RuntimeError("the second CTX view did not converge on the first's centre")
    return first, first.with_params(p), frame


@dataclass(frozen=True)
class CSMScene:
    """A simulated block with its truth.

    Attributes
    ----------
    block : Block
        A-priori cameras (the nominal ones), measurements, points.
    truth_params : (2 * 16,) ndarray
        The true parameters of both images, the rows of `TriangulationResult.params`.
    truth_enu_m : (N, 3) ndarray
        True points in ``block.frame``.
    prior_sigmas : (2 * 16,) ndarray
    """

    block: Block
    truth_params: np.ndarray
    truth_enu_m: np.ndarray
    prior_sigmas: np.ndarray


def simulate_csm_block(rng: np.random.Generator, cameras, frame, *, n_tie: int = 120, n_gcp: int = 6,
                       n_check: int = 10, sigma_px: float = 0.3, gcp_sigma_m: float = 1.0,
                       prior_scale: float = 1.0, free=None) -> CSMScene:
    """A block of usgscsm cameras with truth drawn from the priors.

    Parameters
    ----------
    rng : numpy Generator
    cameras : sequence of CSMLineScanner
        The a-priori (nominal) cameras.
    frame : LocalFrame
        On their body.
    n_tie, n_gcp, n_check : int
        Points: seen by every image, heights uniform in +-500 m; GCPs known to ``gcp_sigma_m``
        per axis (their given coordinates are the truth plus that noise).
    sigma_px : float
        Measurement noise, pixels (stated as the observations' sigma).
    prior_scale : float
        The true parameters are the nominal ones plus N(0, (prior_scale * sigma)^2) with the
        sensors' default prior sigmas (1: the prior is right).
    free : sequence of str, optional
        Parameters adjusted (default all 16); the others stay at their true = nominal values.

    Returns
    -------
    CSMScene
    """
    sensors = [CSMSensor(c, frame) for c in cameras]
    k = len(sensors[0].param_names)
    idx = np.arange(k) if free is None else np.array([sensors[0].param_names.index(n) for n in free])
    sig = [s.prior_sigmas() for s in sensors]
    truth = []
    for s, sg in zip(sensors, sig):
        t = s.params.copy()
        t[idx] += prior_scale * sg[idx] * rng.standard_normal(idx.size)
        truth.append(s.with_params(t))
    n = n_tie + n_gcp + n_check
    # points seen by every image: pixels of the first true image, kept where all see them
    P = np.zeros((0, 3))
    while len(P) < n:
        m = 4 * n
        c0, c1, r0, r1 = truth[0].image_box
        c = rng.uniform(c0 + 0.05 * (c1 - c0), c1 - 0.05 * (c1 - c0), m)
        r = rng.uniform(r0 + 0.05 * (r1 - r0), r1 - 0.05 * (r1 - r0), m)
        q, st = truth[0].localize(c, r, rng.uniform(-500.0, 500.0, m))
        ok = st == 0
        for s in truth[1:]:
            pr = s.project(q)
            b = s.image_box
            ok &= (pr.status == 0) & (pr.col > b[0]) & (pr.col < b[1]) & (pr.row > b[2]) & (pr.row < b[3])
        P = np.vstack([P, q[ok]])
    P = P[:n]
    role = np.array(["gcp"] * n_gcp + ["check"] * n_check + ["tie"] * n_tie, dtype=object)
    pt, img, col, row = [], [], [], []
    for j, s in enumerate(truth):
        pr = s.project(P)
        pt.append(np.arange(n))
        img.append(np.full(n, j))
        col.append(pr.col + sigma_px * rng.standard_normal(n))
        row.append(pr.row + sigma_px * rng.standard_normal(n))
    pt, img, col, row = (np.concatenate(a) for a in (pt, img, col, row))
    given = P.copy()
    gcp = role == "gcp"
    given[gcp] += gcp_sigma_m * rng.standard_normal((n_gcp, 3))
    lon, lat, h = frame.enu2geodetic(given)
    tie = role == "tie"
    lon[tie] = lat[tie] = h[tie] = np.nan
    cov = np.zeros((n, 3, 3))
    cov[gcp] = np.eye(3) * gcp_sigma_m**2
    points = BlockPoints(tuple(f"p{i}" for i in range(n)), lon, lat, h, role, cov)
    obs = BlockObservations(pt, img, col, row, np.full(pt.size, sigma_px))
    names = None if free is None else tuple(free)
    images = tuple(BlockImage(f"ctx{j}", "csm", c, free=names) for j, c in enumerate(cameras))
    block = Block(images, points, obs, frame=frame)
    return CSMScene(block, np.concatenate([s.params[idx] for s in truth]), P,
                    np.concatenate([sg[idx] for sg in sig]))
