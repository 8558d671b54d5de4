"""Compiled (numba) pushbroom projection: imaging-time solve, pixels and Jacobians per point.

These kernels are private: `factors.pushbroom.PushbroomCamera` validates its
inputs and then calls `project_kernel` (or, for large batches with more than
one numba thread, `project_kernel_parallel`) on flat, contiguous float64
arrays. One loop body handles one point from start to end (Newton, fallback
scan, safeguarded Newton, pixels, Jacobians), so nothing is gathered or
scattered between iterations.

The algorithm is `factors.line_time.solve_line_time` point by point, step by
step (the same start, caps, acceptance tests, scan and rtsafe, and the same
status codes: 0 ok, 1 no line in the window sees the point, 2 behind the
sensor, 3 not converged), followed by the implicit-function-theorem Jacobians
of `PushbroomCamera.project_jacobians` (see its Notes). The numpy code stays
in `factors.pushbroom` as the reference path (``PushbroomCamera._reference_*``)
the tests compare against.

Packed inputs
-------------
``C`` (6, K) float64: the EO coefficients (`PolynomialEO.coeffs`).
``cam`` (8,) float64::

    [f_mm, y0_mm, x_offset_mm, curvature_per_mm, pixel_size_mm, centre_col,
     centre_row, line_period_s]

``ts`` (n_scan + 1,) float64: the fallback's scan times (``np.linspace(lo, hi,
n_scan + 1)``, passed in so that they are numpy's to the last bit).

Rotation: ``M = M_kappa M_phi M_omega`` (`factors.rotations`), written out.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_JIT = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}
# `_point` and `_jacobians` are inlined into the two loops (numba IR inlining): as calls, with their
# many array arguments, they cost about a fifth of the time; `_state` stays a call (inlined at its
# five sites it triples the compile time for ~10 % of speed)

# per-point work array, filled by `_state` in mode 2 (for the Jacobians): [0:9] M (row-major),
# [9:12] d = X - Xs, [12:15] p, [15:18] dM/domega d, [18:21] dM/dphi d, [21:24] dM/dkappa d,
# [24] x, [25] y, [26] ydot, [27] gdot, [28] dp2/dt
_W = 29

# a converged Newton step at most this long (seconds; the default tol_px of 1e-9 lines is 1e-13 to
# 1e-11 s) moves the last iterate's state to t* to first order instead of evaluating it again: the
# second-order terms are below 1e-20 px, and the Jacobians, which change by less than 1 % per
# second in satellite and airborne geometries, by less than 1e-12 relative
_EXTRAPOLATE_S = 1e-10

# |delta| below which sin and cos of a small angle increment are their Taylor polynomials
# (through delta^7 and delta^8: the first omitted terms are < 2e-18 relative at 0.03 rad)
_SMALL_ANGLE = 0.03


@njit(inline="always", **_JIT)
def _sign(v):
    if v > 0.0:
        return 1.0
    if v < 0.0:
        return -1.0
    if v == 0.0:
        return 0.0
    return np.nan


@njit(**_JIT)
def _increments(C):
    """C with the constant terms of the three angles set to 0: their polynomials are then the
    increments delta(t) = angle(t) - angle(0)."""
    D = C.copy()
    for a in range(3, 6):
        D[a, 0] = 0.0
    return D


@njit(**_JIT)
def _trig0(C):
    """(angle(0), sin, cos) of omega, phi, kappa at t = 0, (9,)."""
    out = np.empty(9)
    for a in range(3):
        v = C[3 + a, 0]
        out[3 * a] = v
        out[3 * a + 1] = math.sin(v)
        out[3 * a + 2] = math.cos(v)
    return out


@njit(inline="always", **_JIT)
def _sin_cos(tr, a, delta):
    """sin and cos of angle a at t = 0 plus ``delta``, by the angle-sum formulas from ``tr`` (`_trig0`)."""
    s0 = tr[3 * a + 1]
    c0 = tr[3 * a + 2]
    if abs(delta) < _SMALL_ANGLE:
        z = delta * delta
        sd = delta * (1.0 + z * (-1.0 / 6.0 + z * (1.0 / 120.0 + z * (-1.0 / 5040.0))))
        cd = 1.0 + z * (-0.5 + z * (1.0 / 24.0 + z * (-1.0 / 720.0 + z * (1.0 / 40320.0))))
        return s0 * cd + c0 * sd, c0 * cd - s0 * sd
    v = tr[3 * a] + delta
    return math.sin(v), math.cos(v)


@njit(**_JIT)
def _state(D, tr, cam, X0, X1, X2, t, mode, w):
    """Collinearity and the line condition of point X at time t.

    ``D`` from `_increments`, ``tr`` from `_trig0`. Returns (g mm, dg/dt mm/s, p2 m); mode 0 computes g
    and p2 only (dg/dt returned as 0), mode 1 dg/dt too, mode 2 also fills ``w`` (layout above).
    """
    K = D.shape[1]
    # Horner with the derivative, all six elements in one loop: positions e, angle increments q,
    # their rates v and r
    e0 = D[0, K - 1]
    e1 = D[1, K - 1]
    e2 = D[2, K - 1]
    q0 = D[3, K - 1]
    q1 = D[4, K - 1]
    q2 = D[5, K - 1]
    v0 = 0.0
    v1 = 0.0
    v2 = 0.0
    r0 = 0.0
    r1 = 0.0
    r2 = 0.0
    for k in range(K - 2, -1, -1):
        v0 = v0 * t + e0
        v1 = v1 * t + e1
        v2 = v2 * t + e2
        r0 = r0 * t + q0
        r1 = r1 * t + q1
        r2 = r2 * t + q2
        e0 = e0 * t + D[0, k]
        e1 = e1 * t + D[1, k]
        e2 = e2 * t + D[2, k]
        q0 = q0 * t + D[3, k]
        q1 = q1 * t + D[4, k]
        q2 = q2 * t + D[5, k]
    so, co = _sin_cos(tr, 0, q0)
    sp, cp = _sin_cos(tr, 1, q1)
    sk, ck = _sin_cos(tr, 2, q2)
    d0 = X0 - e0
    d1 = X1 - e1
    d2 = X2 - e2
    # p = Mk Mp Mo d, factored: Mo d = (d0, a1, a2), Mp Mo d = (b0, a1, p2)
    a1 = co * d1 + so * d2
    a2 = -so * d1 + co * d2
    b0 = cp * d0 - sp * a2
    p2 = sp * d0 + cp * a2
    p0 = ck * b0 + sk * a1
    p1 = -sk * b0 + ck * a1
    f = cam[0]
    c = cam[3]
    x = -f * p0 / p2
    y = cam[1] - f * p1 / p2
    g = x - (cam[2] + c * y * y)
    if mode == 0:
        return g, 0.0, p2
    # dM/d(omega, phi, kappa) d
    uo0 = ck * sp * a1 + sk * a2
    uo1 = -sk * sp * a1 + ck * a2
    uo2 = -cp * a1
    up0 = -ck * p2
    up1 = sk * p2
    up2 = b0
    # M v (the centre's velocity), factored the same way
    m1 = co * v1 + so * v2
    m2 = -so * v1 + co * v2
    n0 = cp * v0 - sp * m2
    mv2 = sp * v0 + cp * m2
    mv0 = ck * n0 + sk * m1
    mv1 = -sk * n0 + ck * m1
    # dp/dt = Mdot d - M v, Mdot = dM/domega omega' + dM/dphi phi' + dM/dkappa kappa'
    pd0 = r0 * uo0 + r1 * up0 + r2 * p1 - mv0
    pd1 = r0 * uo1 + r1 * up1 - r2 * p0 - mv1
    pd2 = r0 * uo2 + r1 * up2 - mv2
    xdot = -f * (pd0 * p2 - p0 * pd2) / (p2 * p2)
    ydot = -f * (pd1 * p2 - p1 * pd2) / (p2 * p2)
    gdot = xdot - 2.0 * c * y * ydot
    if mode == 2:
        w[0] = ck * cp
        w[1] = ck * sp * so + sk * co
        w[2] = -ck * sp * co + sk * so
        w[3] = -sk * cp
        w[4] = -sk * sp * so + ck * co
        w[5] = sk * sp * co + ck * so
        w[6] = sp
        w[7] = -cp * so
        w[8] = cp * co
        w[9] = d0
        w[10] = d1
        w[11] = d2
        w[12] = p0
        w[13] = p1
        w[14] = p2
        w[15] = uo0
        w[16] = uo1
        w[17] = uo2
        w[18] = up0
        w[19] = up1
        w[20] = up2
        w[21] = p1
        w[22] = -p0
        w[23] = 0.0
        w[24] = x
        w[25] = y
        w[26] = ydot
        w[27] = gdot
        w[28] = pd2
    return g, gdot, p2


@njit(**_JIT)
def _safeguarded_newton(D, tr, cam, X0, X1, X2, a, b, ga, tol_t, n_iter, w):
    """Root of g in [a, b] (g(a) g(b) <= 0), rtsafe step by step as `factors.line_time._safeguarded_newton`.

    Returns (t, ok, iterations).
    """
    lo = a
    hi = b
    sign_lo = _sign(ga)
    t = 0.5 * (lo + hi)
    dx_old = hi - lo
    k = 0
    for _ in range(n_iter):
        g, gd, _p2 = _state(D, tr, cam, X0, X1, X2, t, 1, w)
        if _sign(g) == sign_lo:
            lo = t
        else:
            hi = t
        tn = t - g / gd
        if g == 0.0:
            tnew = t  # an exact root: keep it
        elif np.isfinite(tn) and tn > lo and tn < hi and abs(g) <= 0.5 * abs(dx_old * gd):
            tnew = tn
        else:
            tnew = 0.5 * (lo + hi)
        dx = abs(tnew - t)
        dx_old = dx
        t = tnew
        k += 1
        if not np.isfinite(g):
            return t, False, k
        if (dx <= tol_t) or ((hi - lo) <= tol_t) or (g == 0.0):
            return t, True, k
    return t, False, k


@njit(inline="always", **_JIT)
def _point(i, X, D, tr, cam, lo, hi, tol_t, max_iter, ts, n_bisect, jac, w,
           col, row, t_out, status, its, J_point, J_eo, J_io):
    """Solve, project and (if ``jac``) differentiate point i; writes row i of every output."""
    X0 = X[i, 0]
    X1 = X[i, 1]
    X2 = X[i, 2]
    width = hi - lo
    # 1. Newton from the centre line, steps capped at the window width, runaways dropped
    # (each iteration fills w: the last one's state, moved by its step, is the state at t*)
    t = 0.0
    k = 0
    newton_ok = False
    step = 0.0
    p2 = 0.0
    for _ in range(max_iter):
        g, gd, p2 = _state(D, tr, cam, X0, X1, X2, t, 2, w)
        step = -g / gd
        finite = np.isfinite(step)
        if not finite:
            step = 0.0
        if step > width:
            step = width
        elif step < -width:
            step = -width
        t += step
        k += 1
        if finite and abs(step) <= tol_t:
            newton_ok = True
            break
        if (not finite) or t < lo - width or t > hi + width:
            break
    if newton_ok:
        if abs(step) <= _EXTRAPOLATE_S:
            # the state at t* to first order in the last step (second-order terms far below the
            # float64 floor): y and p2 moved along, the Jacobians (smooth in t) taken as they are
            w[25] += w[26] * step
            p2 += w[28] * step
        else:
            _g, _gd, p2 = _state(D, tr, cam, X0, X1, X2, t, 2, w)
    # 2. Newton roots inside the window and in front of the sensor are accepted
    st = 0
    inside = t >= lo and t <= hi
    if not (newton_ok and inside and p2 < 0.0):
        behind_root = newton_ok and inside
        # 3. scan for the first sign change of g in front of the sensor, then rtsafe
        any_front = False
        found = -1
        ga = 0.0
        g_prev = 0.0
        front_prev = False
        for j in range(ts.shape[0]):
            gs, _gd, p2s = _state(D, tr, cam, X0, X1, X2, ts[j], 0, w)
            front = p2s < 0.0
            any_front = any_front or front
            if (j > 0 and found < 0 and front_prev and front and np.isfinite(g_prev) and np.isfinite(gs)
                    and g_prev * gs <= 0.0):
                found = j - 1
                ga = g_prev
            g_prev = gs
            front_prev = front
        st = 2 if (not any_front or behind_root) else 1
        if found >= 0:
            t, ok, kk = _safeguarded_newton(D, tr, cam, X0, X1, X2, ts[found], ts[found + 1], ga, tol_t,
                                            max_iter + n_bisect, w)
            k += kk
            st = 0 if ok else 3
            if ok:
                _state(D, tr, cam, X0, X1, X2, t, 2, w)
    status[i] = st
    its[i] = k
    if st != 0:
        t_out[i] = np.nan
        col[i] = np.nan
        row[i] = np.nan
        if jac:
            for r in range(2):
                for j in range(3):
                    J_point[i, r, j] = np.nan
                for j in range(J_eo.shape[2]):
                    J_eo[i, r, j] = np.nan
                for j in range(4):
                    J_io[i, r, j] = np.nan
        return
    f = cam[0]
    c = cam[3]
    pix = cam[4]
    T = cam[7]
    y = w[25]
    t_out[i] = t
    col[i] = cam[5] + y / pix
    row[i] = cam[6] + t / T
    if jac:
        _jacobians(i, t, f, cam[1], c, pix, T, D.shape[1], w, J_point, J_eo, J_io)


@njit(inline="always", **_JIT)
def _jacobians(i, t, f, y0, c, pix, T, K, w, J_point, J_eo, J_io):
    """Row i of the Jacobians from the state ``w`` at t* (implicit function theorem:
    dt*/dtheta = -g_theta / g_t, dy*/dtheta = y_theta + ydot dt*/dtheta)."""
    p0 = w[12]
    p1 = w[13]
    p2 = w[14]
    y = w[25]
    ydot = w[26]
    gdot = w[27]
    # d(x, y)/dp (mm per m) and dg/dp
    dx0 = -f / p2
    dx2 = f * p0 / (p2 * p2)
    dy1 = -f / p2
    dy2 = f * p1 / (p2 * p2)
    cy2 = 2.0 * c * y
    dg0 = dx0
    dg1 = -cy2 * dy1
    dg2 = dx2 - cy2 * dy2
    inv_pix = 1.0 / pix
    inv_T = 1.0 / T
    # the point: dp/dX = M; the centre's coordinates: dp/dXs = -M, times t^k
    for j in range(3):
        mj0 = w[j]
        mj1 = w[3 + j]
        mj2 = w[6 + j]
        gX = dg0 * mj0 + dg1 * mj1 + dg2 * mj2
        yX = dy1 * mj1 + dy2 * mj2
        dt = -gX / gdot
        J_point[i, 0, j] = (yX + ydot * dt) * inv_pix
        J_point[i, 1, j] = dt * inv_T
        tk = 1.0
        for kk in range(K):
            J_eo[i, 0, j * K + kk] = -(yX + ydot * dt) * tk * inv_pix
            J_eo[i, 1, j * K + kk] = -dt * tk * inv_T
            tk *= t
    # the angles: dp/d(angle) = dM d, times t^k
    for a in range(3):
        u0 = w[15 + 3 * a]
        u1 = w[16 + 3 * a]
        u2 = w[17 + 3 * a]
        ge = dg0 * u0 + dg1 * u1 + dg2 * u2
        ye = dy1 * u1 + dy2 * u2
        dt = -ge / gdot
        jc = (ye + ydot * dt) * inv_pix
        jr = dt * inv_T
        tk = 1.0
        for kk in range(K):
            J_eo[i, 0, (3 + a) * K + kk] = jc * tk
            J_eo[i, 1, (3 + a) * K + kk] = jr * tk
            tk *= t
    # IO: x_f = x/f, y_f = (y - y0)/f; y_y0 = 1; g_xoff = -1; g_c = -y^2
    x_f = w[24] / f
    y_f = (y - y0) / f
    dt = -(x_f - cy2 * y_f) / gdot
    J_io[i, 0, 0] = (y_f + ydot * dt) * inv_pix
    J_io[i, 1, 0] = dt * inv_T
    dt = cy2 / gdot
    J_io[i, 0, 1] = (1.0 + ydot * dt) * inv_pix
    J_io[i, 1, 1] = dt * inv_T
    dt = 1.0 / gdot
    J_io[i, 0, 2] = ydot * dt * inv_pix
    J_io[i, 1, 2] = dt * inv_T
    dt = y * y / gdot
    J_io[i, 0, 3] = ydot * dt * inv_pix
    J_io[i, 1, 3] = dt * inv_T


@njit(**_JIT)
def project_kernel(X, C, cam, lo, hi, tol_t, max_iter, ts, n_bisect, jac,
                   col, row, t_out, status, its, J_point, J_eo, J_io):
    """All points, one thread.

    Outputs: (N,) col, row, t, status, iterations and, when ``jac``, the (N, 2, 3), (N, 2, 6K),
    (N, 2, 4) Jacobians (otherwise they may be empty and are not touched). NaN where status != 0.
    """
    D = _increments(C)
    tr = _trig0(C)
    w = np.empty(_W)
    for i in range(X.shape[0]):
        _point(i, X, D, tr, cam, lo, hi, tol_t, max_iter, ts, n_bisect, jac, w,
               col, row, t_out, status, its, J_point, J_eo, J_io)


_CHUNK = 64


@njit(parallel=True, **_JIT)
def project_kernel_parallel(X, C, cam, lo, hi, tol_t, max_iter, ts, n_bisect, jac,
                            col, row, t_out, status, its, J_point, J_eo, J_io):
    """`project_kernel` over numba's threads in chunks of 64 points (worth its launch cost only for
    large batches)."""
    D = _increments(C)
    tr = _trig0(C)
    n = X.shape[0]
    n_blocks = (n + _CHUNK - 1) // _CHUNK
    for b in prange(n_blocks):
        w = np.empty(_W)
        for i in range(b * _CHUNK, min(n, (b + 1) * _CHUNK)):
            _point(i, X, D, tr, cam, lo, hi, tol_t, max_iter, ts, n_bisect, jac, w,
                   col, row, t_out, status, its, J_point, J_eo, J_io)
