"""The compiled pushbroom projection (`factors._pushbroom_kernels`) against the numpy reference path.

``PushbroomCamera._reference_project`` / ``_reference_project_jacobians`` are
the vectorised numpy implementation the kernels replaced (through
`factors.line_time.solve_line_time`). Both run the same algorithm, so on the
same points they must give the same status codes, and pixels and Jacobians
equal to the float64 floor:

* pixels to 1e-9 px (each path carries up to ~5e-10 px of rounding in the
  satellite scenes: metre-level geometry seen from 700-1000 km), and to
  3e-9 px where the fallback solves the point (it stops within tol_px = 1e-9
  lines of the root);
* Jacobians to 1e-9 relative to the largest entry of their column in the
  batch (per-entry relative errors are meaningless where an entry crosses 0);
* the same iteration counts for 99 % of the Newton-solved points (see
  `assert_same_projection` for why not all).

Point sets: inside the image, near and beyond its first and last lines with
and without a margin of rows, beyond the ends of the array, behind the sensor
(the mirror image through the projection centre, above the satellite), a box
far larger than the footprint (a mix of every status), and the fallback alone
(``max_iter`` 1 and 2). Scenes: those of tests/test_pushbroom.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from factors import _pushbroom_kernels as _k
from factors.geodesy import LocalFrame
from factors.pushbroom import (
    LinearArrayIO,
    PolynomialEO,
    PushbroomCamera,
    PushbroomError,
)
from factors.sensors import PushbroomSensor

from .test_pushbroom import SCENES, airborne, pixels_and_heights, ref_eo, ref_points

ATOL_PX = 1e-9  # pixels
RTOL_PX = 1e-15  # of the pixel value: columns far beyond the array ends (1e5-1e6 px) carry ulp-level noise
RTOL_J = 1e-9  # of the column's largest entry
# Points that the fallback solves: it stops when its last step, or its bracket, is at most tol_px (1e-9)
# lines, so each path is within 1e-9 lines of the root there, and the two within twice that
FALLBACK_ATOL_PX = 2e-9 + ATOL_PX


@pytest.fixture(scope="module", params=sorted(SCENES))
def scene(request):
    return request.param, SCENES[request.param]()


def inside_points(cam, name, n, seed, frac=1.0):
    col, row, z = pixels_and_heights(cam, name, n, seed, frac)
    return cam.localize(col, row, z)


def edge_points(cam, name, n, seed, margin_rows):
    """Rows within 2 margins of the first and last line edges, cols up to 300 px beyond the array ends."""
    rng = np.random.default_rng(seed)
    n_c, n_r = cam.io.n_cols, cam.n_rows
    reach = 2 * margin_rows + 5
    row = np.where(rng.random(n) < 0.5, rng.uniform(-0.5 - reach, 20.0, n), rng.uniform(n_r - 20.0, n_r - 0.5 + reach, n))
    col = rng.uniform(-300.0, n_c + 300.0, n)
    _, _, z = pixels_and_heights(cam, name, n, seed + 1)
    return cam.localize(col, row, z)


def behind_points(cam, name, n, seed):
    """Mirror images through the projection centre of the line's time (same line, behind) and points above it."""
    col, row, z = pixels_and_heights(cam, name, n, seed)
    X = ref_points(cam, col, row, z)
    centre = np.array([ref_eo(cam, t)[:3] for t in cam.row_to_t_s(row)])
    X[0::2] = 2 * centre[0::2] - X[0::2]
    X[1::2] = centre[1::2] + [0.0, 0.0, 1000.0]
    return X


def box_points(cam, n, seed):
    """Uniform in a box three footprints wide and five image lengths long around the scene, from below the
    ground to half the altitude, and a fifth of them above the sensor (from 1.5 to 2 times its altitude).

    Left out: points near the sensor's altitude, whose rays are nearly horizontal (p_img[2] ~ 0). There the
    projection is ill-conditioned (columns of 1e5-1e6 px that the two paths' rounding moves by 1e-5 px) and
    Newton from the centre line may cycle between window ends, leaving the cycle after a different number of
    iterations in each path.
    """
    rng = np.random.default_rng(seed)
    c = cam.eo.coeffs
    h = c[2, 0]
    half = 3.0 * cam.io.n_cols * cam.io.pixel_size_mm / cam.io.f_mm * h
    along = abs(c[1, 1]) * (cam.n_rows * cam.line_period_s)
    y0 = c[1, 0] + h * np.tan(c[3, 0])  # roughly where the centre line looks
    z = np.where(rng.random(n) < 0.8, rng.uniform(-0.3 * h, 0.5 * h, n), rng.uniform(1.5 * h, 2 * h, n))
    return np.c_[rng.uniform(-half, half, n), y0 + rng.uniform(-2.5 * along, 2.5 * along, n), z]


def assert_same_projection(cam, new, ref, same_iterations=0.99, atol_px=ATOL_PX):
    """Same status, pixels and times; the same iteration count for a fraction ``same_iterations`` of the
    points (None: not compared).

    Iteration counts cannot agree everywhere: the last Newton step is rounding noise (2-5e-10 lines in the
    satellite scenes), so where it falls either side of ``tol_px`` = 1e-9 lines one path takes one more
    step; and the fallback's safeguarded Newton, near the root, alternates Newton and bisection steps on
    the sign of g at the float floor, so that its count (not its root) is chaotic.
    """
    np.testing.assert_array_equal(new.status, ref.status)
    ok = ref.status == 0
    for a, b in ((new.col, ref.col), (new.row, ref.row)):
        assert np.all(np.isnan(a[~ok]))
        np.testing.assert_allclose(a[ok], b[ok], rtol=RTOL_PX, atol=atol_px)
    assert np.all(np.isnan(new.t_s[~ok]))
    np.testing.assert_allclose(new.t_s[ok], ref.t_s[ok], rtol=0, atol=atol_px * cam.line_period_s)
    if same_iterations is not None:
        same = np.mean(new.iterations == ref.iterations)
        assert same >= same_iterations, f"the same iteration count for only {100 * same:.2f} % of the points"


def assert_same_jacobian(J, J_ref):
    scale = np.abs(J_ref).max(axis=0, keepdims=True)
    err = np.abs(J - J_ref)
    assert np.all(err <= RTOL_J * scale), f"worst {np.max(err / np.where(scale > 0, scale, 1)):.3g} of the column scale"


def compare(cam, X, same_iterations=0.99, atol_px=ATOL_PX, **options):
    """Both paths on X: projections, then the Jacobians of the points the reference images."""
    new = cam.project(X, full_output=True, **options)
    ref = cam._reference_project(X, full_output=True, **options)
    assert_same_projection(cam, new, ref, same_iterations, atol_px)
    J = cam.project_jacobians(X, full_output=True, **options)
    assert_same_projection(cam, J, new, 1.0)  # one algorithm, with or without the Jacobians
    ok = ref.status == 0
    bad = ~ok
    for Jx in (J.J_point, J.J_eo, J.J_io, J.J_line_period):
        assert np.all(np.isnan(Jx[bad]))
    if ok.any():
        r = cam._reference_project_jacobians(X[ok], **options)
        np.testing.assert_allclose(J.col[ok], r[0], rtol=RTOL_PX, atol=atol_px)
        np.testing.assert_allclose(J.row[ok], r[1], rtol=RTOL_PX, atol=atol_px)
        for Jx, Jr in zip((J.J_point, J.J_eo, J.J_io, J.J_line_period), r[2:]):
            assert_same_jacobian(Jx[ok], Jr)
    return ref.status


def test_inside_the_image(scene):
    name, cam = scene
    status = compare(cam, inside_points(cam, name, 2000, seed=21))
    assert np.all(status == 0)


@pytest.mark.parametrize("margin_rows", [0.0, 50.0])
def test_near_and_beyond_the_first_and_last_lines(scene, margin_rows):
    name, cam = scene
    status = compare(cam, edge_points(cam, name, 600, seed=22, margin_rows=margin_rows), atol_px=FALLBACK_ATOL_PX,
                     margin_rows=margin_rows)
    assert np.any(status == 0) and np.any(status == 1)


def test_behind_the_sensor(scene):
    name, cam = scene
    status = compare(cam, behind_points(cam, name, 40, seed=23), same_iterations=None, atol_px=FALLBACK_ATOL_PX)
    assert np.all(status != 0) and np.mean(status == 2) > 0.5


def test_a_box_far_larger_than_the_footprint(scene):
    _, cam = scene
    status = compare(cam, box_points(cam, 3000, seed=24), atol_px=FALLBACK_ATOL_PX, margin_rows=20.0)
    assert set(np.unique(status)) >= {0, 1}  # and 2 but for the 50 deg view, which sees ahead above its altitude


@pytest.mark.parametrize("max_iter", [1, 2])
def test_the_fallback_alone(scene, max_iter):
    """Newton capped at 1 or 2 steps: the points go through the scan and the safeguarded Newton."""
    name, cam = scene
    X = np.r_[inside_points(cam, name, 300, seed=25), edge_points(cam, name, 100, seed=26, margin_rows=10.0)]
    res = cam.project(X, max_iter=max_iter, margin_rows=10.0, full_output=True)
    assert np.mean(res.iterations > max_iter) > 0.5  # most did go to the fallback
    compare(cam, X, same_iterations=None, atol_px=FALLBACK_ATOL_PX, max_iter=max_iter, margin_rows=10.0)


def test_solver_options_and_shapes():
    cam = airborne()
    X = inside_points(cam, "airborne_cubic", 60, seed=27).reshape(3, 4, 5, 3)
    for opts in ({"tol_px": 1e-6}, {"n_scan": 3, "max_iter": 1}, {"tol_px": 1e-3, "max_iter": 3}):
        new = cam.project(X, full_output=True, **opts)
        assert new.col.shape == (3, 4, 5)
        ref = cam._reference_project(X.reshape(-1, 3), full_output=True, **opts)
        np.testing.assert_array_equal(new.status.ravel(), ref.status)
        ok = ref.status == 0
        np.testing.assert_allclose(new.row.ravel()[ok], ref.row[ok], rtol=0, atol=FALLBACK_ATOL_PX)
        np.testing.assert_allclose(new.col.ravel()[ok], ref.col[ok], rtol=0, atol=FALLBACK_ATOL_PX)
    out = cam.project_jacobians(X)
    assert [o.shape for o in out] == [(3, 4, 5), (3, 4, 5), (3, 4, 5, 2, 3), (3, 4, 5, 2, 24), (3, 4, 5, 2, 4),
                                      (3, 4, 5, 2)]
    one = cam.project(X[0, 0, 0])
    assert one[0].shape == ()
    empty = cam.project_jacobians(np.zeros((0, 3)), full_output=True)
    assert empty.col.shape == (0,) and empty.J_eo.shape == (0, 2, 24)


def test_flight_across_image_x_every_point_unseen():
    io = LinearArrayIO(f_mm=100.0, y0_mm=0.0, pixel_size_mm=0.01, n_cols=1001)
    cam = PushbroomCamera(io, PolynomialEO.from_state([0, 0, 1000.0], [0, 0, 0], [0, 50.0, 0]), 0.002, 2000)
    X = np.random.default_rng(28).uniform([-100, -100, -10], [100, 200, 50], (50, 3))
    status = compare(cam, X)
    assert np.all(status == 1)


def test_errors_name_the_same_points(scene):
    name, cam = scene
    X = np.r_[inside_points(cam, name, 5, seed=29), behind_points(cam, name, 2, seed=30),
              edge_points(cam, name, 30, seed=31, margin_rows=0.0)]
    for new_fn, ref_fn in ((cam.project, cam._reference_project),
                           (cam.project_jacobians, cam._reference_project_jacobians)):
        with pytest.raises(PushbroomError) as new:
            new_fn(X)
        with pytest.raises(PushbroomError) as ref:
            ref_fn(X)
        assert str(new.value) == str(ref.value)
        np.testing.assert_array_equal(new.value.indices, ref.value.indices)
        np.testing.assert_array_equal(new.value.status, ref.value.status)


def test_parallel_kernel_equals_the_serial_one():
    """The threaded loop runs the same per-point body: bit-identical results (any thread count)."""
    cam = SCENES["forward"]()
    X = np.ascontiguousarray(np.r_[inside_points(cam, "forward", 500, seed=32), box_points(cam, 300, seed=33)])
    lo, hi, tol_t = cam._window(1e-9, 20, 10.0, 32)
    ts = np.linspace(lo, hi, 33)
    io = cam.io
    packed = np.array([io.f_mm, io.y0_mm, io.x_offset_mm, io.curvature_per_mm, io.pixel_size_mm, io.centre_col,
                       cam.centre_row, cam.line_period_s])
    n = X.shape[0]
    outs = []
    for kernel in (_k.project_kernel, _k.project_kernel_parallel):
        out = [np.empty(n), np.empty(n), np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64),
               np.empty((n, 2, 3)), np.empty((n, 2, 18)), np.empty((n, 2, 4))]
        kernel(X, np.ascontiguousarray(cam.eo.coeffs), packed, lo, hi, tol_t, 20, ts, 40, True, *out)
        outs.append(out)
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a, b)
    assert set(np.unique(outs[0][3])) >= {0, 1}


def test_sensor_projection_by_status_in_one_call():
    """PushbroomSensor.project_jacobians on a mixed batch: pixels and Jacobians of the imaged points as the
    reference computes them on those points alone, status and NaN rows for the others."""
    cam = SCENES["backward"]()
    frame = LocalFrame(24.0, 38.0, 200.0)
    s = PushbroomSensor(cam, frame, margin_rows=50.0)
    X = np.r_[inside_points(cam, "backward", 200, seed=34), behind_points(cam, "backward", 4, seed=35),
              edge_points(cam, "backward", 100, seed=36, margin_rows=50.0)]
    pr = s.project_jacobians(X)
    ref = cam._reference_project(X, margin_rows=50.0, full_output=True)
    np.testing.assert_array_equal(pr.status, ref.status)
    ok = pr.status == 0
    assert 0 < ok.sum() < ok.size
    r = cam._reference_project_jacobians(X[ok], margin_rows=50.0)
    np.testing.assert_allclose(pr.col[ok], r[0], rtol=0, atol=ATOL_PX)
    np.testing.assert_allclose(pr.row[ok], r[1], rtol=0, atol=ATOL_PX)
    for Jx, Jr in zip((pr.J_point, pr.J_params, pr.J_io), r[2:5]):
        assert_same_jacobian(Jx[ok], Jr)
        assert np.all(np.isnan(Jx[~ok]))
    assert np.all(np.isnan(pr.col[~ok])) and np.all(np.isnan(pr.row[~ok]))
    plain = s.project(X)
    np.testing.assert_array_equal(plain.status, pr.status)
    np.testing.assert_array_equal(plain.col[ok], pr.col[ok])
    assert plain.J_point is None


def test_bench_pushbroom_smoke(tmp_path):
    """The benchmark runs and writes its table (no timing is asserted)."""
    pytest.importorskip("threadpoolctl")
    import json

    from studies import bench_pushbroom

    res = bench_pushbroom.main(["--n-image", "100", "--n-block", "300", "--n-fallback", "100", "--repeat", "1",
                                "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "bench_pushbroom.json").read_text())
    assert saved["n_block"] == 300 and len(saved["load_before"]) == 3
    assert (tmp_path / "bench_pushbroom.md").read_text().startswith("Pushbroom projection")
    for tag in ("image", "block", "fallback"):
        assert res[f"{tag}_jac_ratio"] > 0 and res[f"{tag}_max_diff_px"] <= 3e-9
