"""The compiled frame projection (`factors._frame_kernels`) equals the numpy formulas it replaces.

The numpy path (`FrameCamera._project_jacobians_numpy`) is itself checked against finite
differences and OpenCV in tests/test_frame.py; here the two implementations must agree
to rounding, with and without distortion, and a point behind the camera still raises.
"""

from __future__ import annotations

import numpy as np
import pytest

from factors import CheiralityError
from studies.scenes import aerial_frame_camera

DISTORTIONS = ({}, {"k1": -2e-5, "k2": 3e-9, "k3": -1e-13, "p1": 4e-6, "p2": -3e-6})


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_compiled_projection_equals_numpy(dist):
    cam = aerial_frame_camera(**dist)
    rng = np.random.default_rng(3)
    p = np.column_stack([rng.uniform(-900, 900, (500, 2)), rng.uniform(-50, 400, 500)])
    fast = cam.project_jacobians(p)
    ref = cam._project_jacobians_numpy(p)
    for a, b in zip(fast, ref):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
    # shapes (..., 3) are kept
    fast2 = cam.project_jacobians(p.reshape(25, 20, 3))
    assert fast2[0].shape == (25, 20) and fast2[3].shape == (25, 20, 2, 6)
    np.testing.assert_array_equal(fast2[3].reshape(-1, 2, 6), fast[3])


def test_point_behind_the_camera_still_raises():
    cam = aerial_frame_camera()
    p = np.array([[0.0, 0.0, 100.0], [0.0, 0.0, 5000.0]])
    with pytest.raises(CheiralityError) as err:
        cam.project_jacobians(p)
    assert list(err.value.indices) == [1]


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_compiled_pixels_equal_numpy(dist):
    from factors.frame import _project

    cam = aerial_frame_camera(**dist)
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-900, 900, (300, 2)), rng.uniform(-50, 400, 300)])
    ref = _project(cam.io, cam.local2camera(p), jacobians=False)
    np.testing.assert_allclose(cam.project(p), ref, rtol=1e-13, atol=1e-9)
