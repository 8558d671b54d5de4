"""Compiled (numba) inner loops of the ephemeris + quaternion model (`factors.ephemeris`).

Private: `factors.ephemeris.EphemerisModel` validates its inputs, builds the
local geometry of the ground points (`_Ground`) and calls these kernels on
packed, contiguous arrays. Each kernel loops over the points; one point's
work is scalar code on 3-vectors and 3 x 3 matrices (row-major 9-tuples,
kept in registers), the same formulas in the same order as the vectorised
reference `EphemerisModel._evaluate` (numpy), which stays the definition of
the model; the tests check the two against each other to 1e-9 relative.

* `_lagrange`: the weights of `factors.ephemeris._lagrange`;
* `_evaluate`: the condition F = 0 and its partials (`factors.ephemeris`
  module docstring);
* `project_kernel`: Newton on (col, row), `EphemerisModel._project_ground`;
* `jacobian_kernel`: the implicit-function Jacobians at the solution,
  `EphemerisModel._jacobians`;
* `evaluate_kernel`: `_evaluate` at given pixels, for the tests.

Why compiled, and why packed: numpy spends 30-100 us per point on a
projection (hundreds of small array operations per Newton iteration on
(P, 3, 3) and (P, 8, 8) temporaries). In numba every array passed to a
non-inlined function costs a reference-count increment and decrement,
about 17 ns on this loaded machine: with the 17 arrays of the support data
and the ground geometry as separate arguments that was 0.4 us of each
0.9 us evaluation. Hence two arrays for the model and one for the points,
and matrices as tuples rather than scratch arrays.

Packed layout
-------------
``gr`` (P, 15) float64 per point: ECEF p (3), the ellipsoid normal up (3),
east (3), north (3), N + h, M + h, h.

``tab`` (1-D float64): ``sc`` (9) = [t_centre_s, centre_col, n_cols,
det_origin_x_mm, det_origin_y_mm, det_pitch_mm, principal_distance_mm,
t_lo_s, t_hi_s], then the 23 corrections, then the support tables tlc_row,
tlc_t_s, eph_t_s, eph_p (3 n, row-major), eph_v, att_t_s, att_q (4 m) and
the camera matrix (9), at the offsets of ``fl``.

``fl`` (16,) int64: [eph_nodes, att_nodes, aberration, light_time,
refraction, k (TLC rows), n (EPH samples), m (ATT samples), then the
offsets in ``tab`` of tlc_row, tlc_t_s, eph_t_s, eph_p, eph_v, att_t_s,
att_q, cam]. Built by `pack_model`.

Status codes (`factors.ephemeris.EPHEMERIS_STATUS`): 0 ok, 1 line time
outside the samples, 2 behind the sensor / below the horizon, 3 not
converged.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._rpc_kernels import SizeDispatch
from .geodesy import SPEED_OF_LIGHT_M_S, WGS84_OMEGA_E_RAD_S

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")
_LEAF = _JIT

_C = SPEED_OF_LIGHT_M_S
_W = WGS84_OMEGA_E_RAD_S
# ISA constants (as factors.ephemeris; repeated here so that the kernels do not import it)
_ISA_T0_K = 288.15
_ISA_LAPSE_K_M = 0.0065
_ISA_EXPONENT = 9.80665 / (287.05287 * 0.0065)
_K0_M = 2.7631e-4 * 287.05287 * 288.15 / 9.80665

SERIAL_BELOW = 4096
"""Batches smaller than this run serially (`factors._rpc_kernels.SizeDispatch`): a parallel launch costs
0.4-15 ms on the loaded 2-core machine, a point 2-10 us here, so 4,096 points are 10-40 ms serially."""

N_GROUND = 15
N_OUT = 29  # columns of the (2, N_OUT) output of `_evaluate`: F, F_col, F_row, F_G (3), F_th (23)
_CHUNK = 256  # points per scratch allocation (and per parallel task)
_N_SC = 9
_N_TH = 23
_I3 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_OMX = (0.0, -_W / _C, 0.0, _W / _C, 0.0, 0.0, 0.0, 0.0, 0.0)  # [(0, 0, W) x] / c


def pack_model(sc, th, tables, eph_nodes, att_nodes, aberration, light_time, refraction):
    """(tab, fl) of the module docstring from ``sc`` (9,), ``th`` (23,) and the eight support tables."""
    tlc_row, eph_t, att_t = tables[0], tables[2], tables[5]
    parts = [np.asarray(sc, np.float64), np.asarray(th, np.float64)]
    offsets = []
    pos = _N_SC + _N_TH
    for a in tables:
        offsets.append(pos)
        parts.append(np.asarray(a, np.float64).reshape(-1))
        pos += parts[-1].size
    tab = np.ascontiguousarray(np.concatenate(parts))
    fl = np.array([eph_nodes, att_nodes, bool(aberration), bool(light_time), bool(refraction),
                   tlc_row.size, eph_t.size, att_t.size, *offsets], np.int64)
    return tab, fl


def pack_ground(p, up, east, north, n_h, m_h, h):
    """(P, 15) ``gr`` of the module docstring."""
    return np.ascontiguousarray(np.column_stack([p, up, east, north, n_h, m_h, h]), dtype=np.float64)


# ------------------------------------------------------------------ small helpers
@njit(**_LEAF)
def _search_right(a, off, size, x):
    """np.searchsorted(a[off:off + size], x, side="right") for an increasing table (NaN sorts last)."""
    if np.isnan(x):
        return size
    lo = 0
    hi = size
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[off + mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(**_LEAF)
def _line_time(tab, fl, r):
    """t(row) seconds and dt/drow (`SupportData.line_time_s`)."""
    k = fl[5]
    o_r = fl[8]
    o_t = fl[9]
    seg = _search_right(tab, o_r, k, r) - 1
    if seg < 0:
        seg = 0
    if seg > k - 2:
        seg = k - 2
    slope = (tab[o_t + seg + 1] - tab[o_t + seg]) / (tab[o_r + seg + 1] - tab[o_r + seg])
    return tab[o_t + seg] + slope * (r - tab[o_r + seg]), slope


@njit(**_LEAF)
def _time_ok(tab, fl, r):
    t, _ = _line_time(tab, fl, r)
    return (t >= tab[7]) and (t <= tab[8])


@njit(**_JIT)
def _lagrange(t, tab, off, size, n, lw):
    """Lagrange weights lw[0, :n] and their time derivatives lw[1, :n] over the n nodes around t.

    The nodes are ``tab[off:off + size]``. Returns the first node index
    (relative to ``off``); ``lw[2:4, :n]`` is scratch. The weights of
    `factors.ephemeris._lagrange` (the same window), written as products of
    differences over their denominators, O(n^2): with d_k = t - t_k and
    D_j = prod_{k != j} (t_j - t_k), w_j = prod_{k != j} d_k / D_j and
    dw_j = sum_{m != j} prod_{k != j, m} d_k / D_j. They agree with the
    reference's products of ratios to a few units in the last place.
    """
    j = _search_right(tab, off, size, t) - 1
    i0 = j - (n // 2 - 1)
    if i0 > size - n:
        i0 = size - n
    if i0 < 0:
        i0 = 0
    base = off + i0
    for b in range(n):
        lw[2, b] = t - tab[base + b]
    for a in range(n):
        ta = tab[base + a]
        den = 1.0
        for b in range(n):
            if b != a:
                den *= ta - tab[base + b]
        # prefix products of e_k = d_k (k != a), 1 (k = a): lw[3, m] = prod_{k < m} e_k
        pre = 1.0
        for m in range(n):
            lw[3, m] = pre
            if m != a:
                pre *= lw[2, m]
        s = 0.0  # sum over m != a of prefix(m) * suffix(m)
        suf = 1.0
        for m in range(n - 1, -1, -1):
            if m != a:
                s += lw[3, m] * suf
                suf *= lw[2, m]
        lw[0, a] = pre / den
        lw[1, a] = s / den
    return i0


@njit(**_LEAF)
def _add(A, B):
    """A + B (3 x 3 matrices as row-major 9-tuples)."""
    return (A[0] + B[0], A[1] + B[1], A[2] + B[2],
            A[3] + B[3], A[4] + B[4], A[5] + B[5],
            A[6] + B[6], A[7] + B[7], A[8] + B[8])


@njit(**_LEAF)
def _sub(A, B):
    """A - B."""
    return (A[0] - B[0], A[1] - B[1], A[2] - B[2],
            A[3] - B[3], A[4] - B[4], A[5] - B[5],
            A[6] - B[6], A[7] - B[7], A[8] - B[8])


@njit(**_LEAF)
def _scale(A, s):
    """s A."""
    return (s * A[0], s * A[1], s * A[2],
            s * A[3], s * A[4], s * A[5],
            s * A[6], s * A[7], s * A[8])


@njit(**_LEAF)
def _div(A, s):
    """A / s."""
    return (A[0] / s, A[1] / s, A[2] / s,
            A[3] / s, A[4] / s, A[5] / s,
            A[6] / s, A[7] / s, A[8] / s)


@njit(**_LEAF)
def _neg(A):
    """-A."""
    return (-A[0], -A[1], -A[2],
            -A[3], -A[4], -A[5],
            -A[6], -A[7], -A[8])


@njit(**_LEAF)
def _mm(A, B):
    """A @ B."""
    return (A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
            A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
            A[3] * B[0] + A[4] * B[3] + A[5] * B[6], A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
            A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
            A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
            A[6] * B[2] + A[7] * B[5] + A[8] * B[8])


@njit(**_LEAF)
def _tr(A):
    """A^T."""
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


@njit(**_LEAF)
def _mv(A, x, y, z):
    """A (x, y, z)."""
    return (A[0] * x + A[1] * y + A[2] * z, A[3] * x + A[4] * y + A[5] * z, A[6] * x + A[7] * y + A[8] * z)


@njit(**_LEAF)
def _mtv(A, x, y, z):
    """A^T (x, y, z)."""
    return (A[0] * x + A[3] * y + A[6] * z, A[1] * x + A[4] * y + A[7] * z, A[2] * x + A[5] * y + A[8] * z)


@njit(**_LEAF)
def _outer(a0, a1, a2, b0, b1, b2):
    """a b^T."""
    return (a0 * b0, a0 * b1, a0 * b2, a1 * b0, a1 * b1, a1 * b2, a2 * b0, a2 * b1, a2 * b2)


@njit(**_LEAF)
def _quat_quadratic(x, y, z, w):
    """Q(p) of `factors.ephemeris._quat_quadratic`."""
    return (w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z)


@njit(**_LEAF)
def _opk(o, p, k):
    """`factors.rotations.opk_matrix_derivatives` of one angle triple: M, dM/domega, dM/dphi, dM/dkappa."""
    co, so, cp, sp, ck, sk = np.cos(o), np.sin(o), np.cos(p), np.sin(p), np.cos(k), np.sin(k)
    Mo = (1.0, 0.0, 0.0, 0.0, co, so, 0.0, -so, co)
    Mp = (cp, 0.0, -sp, 0.0, 1.0, 0.0, sp, 0.0, cp)
    Mk = (ck, sk, 0.0, -sk, ck, 0.0, 0.0, 0.0, 1.0)
    dMo = (0.0, 0.0, 0.0, 0.0, -so, co, 0.0, -co, -so)
    dMp = (-sp, 0.0, -cp, 0.0, 0.0, 0.0, cp, 0.0, -sp)
    dMk = (-sk, ck, 0.0, -ck, -sk, 0.0, 0.0, 0.0, 0.0)
    KP = _mm(Mk, Mp)
    return _mm(KP, Mo), _mm(KP, dMo), _mm(_mm(Mk, dMp), Mo), _mm(_mm(dMk, Mp), Mo)


@njit(**_LEAF)
def _isa(h):
    """P(h)/P0 of the ISA troposphere and its derivative per metre (`factors.ephemeris._isa_pressure_ratio`)."""
    base = 1.0 - _ISA_LAPSE_K_M * h / _ISA_T0_K
    if base > 0:
        return base ** _ISA_EXPONENT, -_ISA_EXPONENT * _ISA_LAPSE_K_M / _ISA_T0_K * base ** (_ISA_EXPONENT - 1.0)
    return 0.0, 0.0


# ------------------------------------------------------------------ the condition F = 0
@njit(**_JIT)
def _evaluate(i, col, row, gr, tab, fl, level, lw, out):
    """F of ground point ``gr[i]`` at (col, row) into out[:, 0] (mm); level >= 1 adds F_col and F_row
    (out[:, 1], out[:, 2]); level 2 F_G (out[:, 3:6]) and F_th (out[:, 6:29]).

    Returns ``ok`` (geometry valid and F finite). ``lw`` (4, nmax) is
    scratch. The steps and names follow `EphemerisModel._evaluate`.
    """
    th = _N_SC  # offset of the corrections in tab
    t, t_row = _line_time(tab, fl, row)
    tc = t - tab[0]
    # --- ephemeris: position and velocity relative to the window's first sample
    n = fl[0]
    i0 = _lagrange(t, tab, fl[10], fl[6], n, lw)
    op = fl[11] + 3 * i0
    ov = fl[12] + 3 * i0
    O0 = O1 = O2 = dO0 = dO1 = dO2 = V0 = V1 = V2 = dV0 = dV1 = dV2 = 0.0
    for a in range(n):
        wa_ = lw[0, a]
        da_ = lw[1, a]
        x0 = tab[op + 3 * a] - tab[op]
        x1 = tab[op + 3 * a + 1] - tab[op + 1]
        x2 = tab[op + 3 * a + 2] - tab[op + 2]
        O0 += wa_ * x0
        O1 += wa_ * x1
        O2 += wa_ * x2
        dO0 += da_ * x0
        dO1 += da_ * x1
        dO2 += da_ * x2
        x0 = tab[ov + 3 * a] - tab[ov]
        x1 = tab[ov + 3 * a + 1] - tab[ov + 1]
        x2 = tab[ov + 3 * a + 2] - tab[ov + 2]
        V0 += wa_ * x0
        V1 += wa_ * x1
        V2 += wa_ * x2
        dV0 += da_ * x0
        dV1 += da_ * x1
        dV2 += da_ * x2
    O0 += tab[op]
    O1 += tab[op + 1]
    O2 += tab[op + 2]
    V0 += tab[ov]
    V1 += tab[ov + 1]
    V2 += tab[ov + 2]
    # --- attitude: quaternion components, signs aligned to the window's first sample
    n = fl[1]
    i0 = _lagrange(t, tab, fl[13], fl[7], n, lw)
    oq = fl[14] + 4 * i0
    px = py = pz = pw_ = qx = qy = qz = qw = 0.0
    for a in range(n):
        k = oq + 4 * a
        s = 1.0
        if (tab[k] * tab[oq] + tab[k + 1] * tab[oq + 1] + tab[k + 2] * tab[oq + 2] + tab[k + 3] * tab[oq + 3]) < 0:
            s = -1.0
        wa_ = lw[0, a]
        da_ = lw[1, a]
        px += wa_ * (s * tab[k])
        py += wa_ * (s * tab[k + 1])
        pz += wa_ * (s * tab[k + 2])
        pw_ += wa_ * (s * tab[k + 3])
        qx += da_ * (s * tab[k])
        qy += da_ * (s * tab[k + 1])
        qz += da_ * (s * tab[k + 2])
        qw += da_ * (s * tab[k + 3])
    n2 = px * px + py * py + pz * pz + pw_ * pw_
    pdp = 2.0 * (px * qx + py * qy + pz * qz + pw_ * qw)
    Q = _quat_quadratic(px, py, pz, pw_)
    dQ = _scale(_sub(_quat_quadratic(px + qx, py + qy, pz + qz, pw_ + qw),
                     _quat_quadratic(px - qx, py - qy, pz - qz, pw_ - qw)), 0.5)
    Rb = _div(Q, n2)
    dRb = _sub(_div(dQ, n2), _div(_scale(Q, pdp), n2 * n2))
    oc = fl[15]
    cam = (tab[oc], tab[oc + 1], tab[oc + 2], tab[oc + 3], tab[oc + 4], tab[oc + 5], tab[oc + 6], tab[oc + 7],
           tab[oc + 8])
    M = _mm(Rb, cam)
    dM = _mm(dRb, cam)
    # --- corrections
    pw1 = tc
    pw2 = tc * tc
    dpw2 = 2 * tc
    om = tab[th + 5] + tab[th + 6] * pw1 + tab[th + 7] * pw2
    ph = tab[th + 8] + tab[th + 9] * pw1 + tab[th + 10] * pw2
    ka = tab[th + 11] + tab[th + 12] * pw1 + tab[th + 13] * pw2
    dom = tab[th + 6] + tab[th + 7] * dpw2
    dph = tab[th + 9] + tab[th + 10] * dpw2
    dka = tab[th + 12] + tab[th + 13] * dpw2
    Mop, dMo, dMp, dMk = _opk(om, ph, ka)
    D = _tr(Mop)  # active rotation about the ECEF axes
    R = _mm(D, M)
    Op0 = O0 + (tab[th + 14] + tab[th + 15] * pw1 + tab[th + 16] * pw2)
    Op1 = O1 + (tab[th + 17] + tab[th + 18] * pw1 + tab[th + 19] * pw2)
    Op2 = O2 + (tab[th + 20] + tab[th + 21] * pw1 + tab[th + 22] * pw2)
    dOp0 = dO0 + (tab[th + 15] + tab[th + 16] * dpw2)
    dOp1 = dO1 + (tab[th + 18] + tab[th + 19] * dpw2)
    dOp2 = dO2 + (tab[th + 21] + tab[th + 22] * dpw2)
    G0, G1, G2 = gr[i, 0], gr[i, 1], gr[i, 2]
    u0, u1, u2 = gr[i, 3], gr[i, 4], gr[i, 5]
    ok = True
    refr = fl[4] != 0
    s0 = s1 = s2 = L = czs = wv0 = wv1 = wv2 = K = dK = Qv0 = Qv1 = Qv2 = 0.0
    if refr:
        d0, d1, d2 = G0 - Op0, G1 - Op1, G2 - Op2
        L = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        s0, s1, s2 = -d0 / L, -d1 / L, -d2 / L
        cz = u0 * s0 + u1 * s1 + u2 * s2
        ok = cz > 0
        czs = cz if cz > 0 else 1.0
        wv0, wv1, wv2 = s0 - czs * u0, s1 - czs * u1, s2 - czs * u2
        c3 = czs ** 3
        Qv0, Qv1, Qv2 = wv0 / c3, wv1 / c3, wv2 / c3
        ratio, dratio = _isa(gr[i, 14])
        K = _K0_M * ratio
        dK = _K0_M * dratio
        Gp0, Gp1, Gp2 = G0 - K * Qv0, G1 - K * Qv1, G2 - K * Qv2
    else:
        Gp0, Gp1, Gp2 = G0, G1, G2
    gv0, gv1, gv2 = Gp0 - Op0, Gp1 - Op1, Gp2 - Op2
    rho = np.sqrt(gv0 * gv0 + gv1 * gv1 + gv2 * gv2)
    uu0, uu1, uu2 = gv0 / rho, gv1 / rho, gv2 / rho
    wa0, wa1, wa2 = uu0, uu1, uu2
    if fl[2] != 0:
        wa0 += V0 / _C
        wa1 += V1 / _C
        wa2 += V2 / _C
    if fl[3] != 0:  # cross((0, 0, W), Op - G) / c
        wa0 += (-_W * (Op1 - G1)) / _C
        wa1 += (_W * (Op0 - G0)) / _C
    cv0, cv1, cv2 = _mtv(R, wa0, wa1, wa2)  # R^T wa, camera frame
    ok = ok and cv2 > 0
    c2 = cv2 if cv2 > 0 else 1.0
    S = (col - tab[1]) / (0.5 * tab[2])
    ax = tab[3] + tab[th] + tab[th + 1] * S
    ay = tab[4] - col * tab[5] + tab[th + 2] + tab[th + 3] * S
    az = tab[6] + tab[th + 4]
    rx = cv0 / c2
    ry = cv1 / c2
    out[0, 0] = az * rx - ax
    out[1, 0] = az * ry - ay
    ok = ok and np.isfinite(out[0, 0]) and np.isfinite(out[1, 0])
    if level == 0:
        return ok
    # --- partials: dF/dc (2 x 3) = [[f00, 0, f02], [0, f11, f12]]
    f00 = az / c2
    f02 = -az * rx / c2
    f11 = az / c2
    f12 = -az * ry / c2
    want_G = level >= 2
    Pu = _div(_sub(_I3, _outer(uu0, uu1, uu2, uu0, uu1, uu2)), rho)
    dwa_dG = Pu
    if refr:
        Ps = _div(_sub(_I3, _outer(s0, s1, s2, s0, s1, s2)), L)
        c3 = czs ** 3
        c4 = czs ** 4
        QsPs = _mm(_sub(_div(_sub(_I3, _outer(u0, u1, u2, u0, u1, u2)), c3),
                        _div(_scale(_outer(wv0, wv1, wv2, u0, u1, u2), 3.0), c4)), Ps)
        dwa_dO = _mm(Pu, _sub(_scale(QsPs, -K), _I3))
        if want_G:
            Qn = _sub(_div(_neg(_add(_outer(u0, u1, u2, s0, s1, s2), _scale(_I3, czs))), c3),
                      _div(_scale(_outer(wv0, wv1, wv2, s0, s1, s2), 3.0), c4))
            e0, e1, e2 = gr[i, 6], gr[i, 7], gr[i, 8]
            n0, n1, n2_ = gr[i, 9], gr[i, 10], gr[i, 11]
            dn_dG = _add(_div(_outer(e0, e1, e2, e0, e1, e2), gr[i, 12]),
                         _div(_outer(n0, n1, n2_, n0, n1, n2_), gr[i, 13]))
            dGp_dG = _sub(_add(_sub(_I3, _scale(_outer(Qv0, Qv1, Qv2, u0, u1, u2), dK)), _scale(QsPs, K)),
                          _scale(_mm(Qn, dn_dG), K))
            dwa_dG = _mm(Pu, dGp_dG)
    else:
        dwa_dO = _neg(Pu)
    if fl[3] != 0:
        dwa_dO = _add(dwa_dO, _OMX)
        dwa_dG = _sub(dwa_dG, _OMX)
    # dF/dc R^T, rows g0 and g1: g_r[b] = sum_a dF_dc[r, a] R[b, a]
    g00 = f00 * R[0] + f02 * R[2]
    g01 = f00 * R[3] + f02 * R[5]
    g02 = f00 * R[6] + f02 * R[8]
    g10 = f11 * R[1] + f12 * R[2]
    g11 = f11 * R[4] + f12 * R[5]
    g12 = f11 * R[7] + f12 * R[8]
    # dwa/dt = dwa_dO dOp (+ dV / c)
    dt0, dt1, dt2 = _mv(dwa_dO, dOp0, dOp1, dOp2)
    if fl[2] != 0:
        dt0 += dV0 / _C
        dt1 += dV1 / _C
        dt2 += dV2 / _C
    # dR = dD_dt M + D dM, dD_dt = sum_i dMi^T dang_i
    dD_dt = _tr(_add(_add(_scale(dMo, dom), _scale(dMp, dph)), _scale(dMk, dka)))
    dR = _add(_mm(dD_dt, M), _mm(D, dM))
    e0, e1, e2 = _mtv(dR, wa0, wa1, wa2)
    h0, h1, h2 = _mtv(R, dt0, dt1, dt2)
    dc0, dc1, dc2 = e0 + h0, e1 + h1, e2 + h2
    out[0, 2] = (f00 * dc0 + f02 * dc2) * t_row
    out[1, 2] = (f11 * dc1 + f12 * dc2) * t_row
    half = 0.5 * tab[2]
    out[0, 1] = -(tab[th + 1] / half)
    out[1, 1] = -((tab[th + 3] - tab[5] * half) / half)
    if level == 1:
        return ok
    for b in range(3):  # F_G = dF/dc R^T dwa_dG
        out[0, 3 + b] = g00 * dwa_dG[b] + g01 * dwa_dG[3 + b] + g02 * dwa_dG[6 + b]
        out[1, 3 + b] = g10 * dwa_dG[b] + g11 * dwa_dG[3 + b] + g12 * dwa_dG[6 + b]
    out[0, 6] = -1.0
    out[1, 6] = 0.0
    out[0, 7] = -S
    out[1, 7] = 0.0
    out[0, 8] = 0.0
    out[1, 8] = -1.0
    out[0, 9] = 0.0
    out[1, 9] = -S
    out[0, 10] = rx
    out[1, 10] = ry
    for j in range(3):  # attitude: dc = M^T dD^T wa with dD^T = dM_j
        dMj = dMo if j == 0 else (dMp if j == 1 else dMk)
        x0, x1, x2 = _mv(dMj, wa0, wa1, wa2)
        y0, y1, y2 = _mtv(M, x0, x1, x2)
        a0 = f00 * y0 + f02 * y2
        a1 = f11 * y1 + f12 * y2
        out[0, 11 + 3 * j] = a0
        out[1, 11 + 3 * j] = a1
        out[0, 12 + 3 * j] = a0 * pw1
        out[1, 12 + 3 * j] = a1 * pw1
        out[0, 13 + 3 * j] = a0 * pw2
        out[1, 13 + 3 * j] = a1 * pw2
    for j in range(3):  # position: F_O = dF/dc R^T dwa_dO
        a0 = g00 * dwa_dO[j] + g01 * dwa_dO[3 + j] + g02 * dwa_dO[6 + j]
        a1 = g10 * dwa_dO[j] + g11 * dwa_dO[3 + j] + g12 * dwa_dO[6 + j]
        out[0, 20 + 3 * j] = a0
        out[1, 20 + 3 * j] = a1
        out[0, 21 + 3 * j] = a0 * pw1
        out[1, 21 + 3 * j] = a1 * pw1
        out[0, 22 + 3 * j] = a0 * pw2
        out[1, 22 + 3 * j] = a1 * pw2
    return ok


# ------------------------------------------------------------------ kernels
def _project_body(col, row, gr, tab, fl, tol, max_iter, status, its):
    """Newton on (col, row) for every point (`EphemerisModel._project_ground`).

    ``col``, ``row`` hold the starting pixels and receive the solution;
    ``status``, ``its`` the `EPHEMERIS_STATUS` codes and the iterations.
    """
    P = col.shape[0]
    nmax = max(fl[0], fl[1])
    for ch in prange((P + _CHUNK - 1) // _CHUNK):
        lw = np.empty((4, nmax))
        out = np.empty((2, N_OUT))
        for i in range(ch * _CHUNK, min(P, (ch + 1) * _CHUNK)):
            c = col[i]
            r = row[i]
            st = 3
            it_used = 0
            for it in range(1, max_iter + 1):
                ok = _evaluate(i, c, r, gr, tab, fl, 1, lw, out)
                j00, j01, j10, j11 = out[0, 1], out[0, 2], out[1, 1], out[1, 2]
                det = j00 * j11 - j01 * j10
                good = ok and np.isfinite(det) and det != 0
                dets = det if good else 1.0
                dc = -(j11 * out[0, 0] - j01 * out[1, 0]) / dets
                dr = -(-j10 * out[0, 0] + j00 * out[1, 0]) / dets
                if good:
                    c += dc
                    r += dr
                it_used = it
                done = good and max(abs(dc), abs(dr)) <= tol
                if not ok:
                    st = 2
                if done:
                    st = 0
                # a step to a line outside the samples (the polynomials would be extrapolated): stop there
                away = good and (not done) and (not _time_ok(tab, fl, r))
                if away:
                    st = 1
                if not (good and (not done) and (not away)):
                    break
            if st == 0 and not _time_ok(tab, fl, r):
                st = 1
            col[i] = c
            row[i] = r
            status[i] = st
            its[i] = it_used


def _jacobian_body(col, row, gr, tab, fl, J_G, J_th):
    """d(col, row)/dG (P, 2, 3) and d(col, row)/dtheta (P, 2, 23) at the solved pixels:
    ``-[F_col F_row]^-1 [F_G F_th]`` (implicit function theorem, `EphemerisModel._jacobians`)."""
    P = col.shape[0]
    nmax = max(fl[0], fl[1])
    for ch in prange((P + _CHUNK - 1) // _CHUNK):
        lw = np.empty((4, nmax))
        out = np.empty((2, N_OUT))
        for i in range(ch * _CHUNK, min(P, (ch + 1) * _CHUNK)):
            _evaluate(i, col[i], row[i], gr, tab, fl, 2, lw, out)
            j00, j01, j10, j11 = out[0, 1], out[0, 2], out[1, 1], out[1, 2]
            det = j00 * j11 - j01 * j10
            a00, a01, a10, a11 = j11 / det, -j01 / det, -j10 / det, j00 / det  # the inverse
            for b in range(3):
                J_G[i, 0, b] = -(a00 * out[0, 3 + b] + a01 * out[1, 3 + b])
                J_G[i, 1, b] = -(a10 * out[0, 3 + b] + a11 * out[1, 3 + b])
            for b in range(23):
                J_th[i, 0, b] = -(a00 * out[0, 6 + b] + a01 * out[1, 6 + b])
                J_th[i, 1, b] = -(a10 * out[0, 6 + b] + a11 * out[1, 6 + b])


def _evaluate_body(col, row, gr, tab, fl, level, out, ok):
    """`_evaluate` of every point at given pixels into out (P, 2, N_OUT) and ok (P,)."""
    P = col.shape[0]
    nmax = max(fl[0], fl[1])
    for i in prange(P):
        lw = np.empty((4, nmax))
        ok[i] = _evaluate(i, col[i], row[i], gr, tab, fl, level, lw, out[i])


project_kernel = SizeDispatch(_project_body, "ephemeris_project_kernel", SERIAL_BELOW)
jacobian_kernel = SizeDispatch(_jacobian_body, "ephemeris_jacobian_kernel", SERIAL_BELOW)
evaluate_kernel = njit(**_JIT)(_evaluate_body)
