"""Compiled (numba) inner loops of the RPC model.

These kernels are private: `factors.rpc.RPCModel` validates and broadcasts its
inputs and then calls them on flat, contiguous float64 arrays. Each loop body
handles one point, so there is no Python-level per-point work, and the
polynomial is written term by term in RPC00B order so it reads against the
specification (STDI-0002 RPC00B; see `factors.rpc.TERM_NAMES`).

The monomials are formed once per point (`_monomials`) and shared by the
four polynomials and their derivatives.

Layout of the packed model passed to every kernel
-------------------------------------------------
``offs`` (10,) float64::

    [line_off, samp_off, lat_off, long_off, height_off,
     line_scale, samp_scale, lat_scale, long_scale, height_scale]

``coef`` (4, 20) float64, rows ``line_num, line_den, samp_num, samp_den``.

Status codes written by `localize_kernel` (see `factors.rpc.LOCALIZE_STATUS`):
0 converged, 1 iteration cap reached, 2 singular Jacobian, 3 line search
failed (no step reduced the residual), 4 non-finite value met.

Serial and parallel
-------------------
Each public kernel (`project_kernel`, `project_jacobian_kernel`,
`localize_first_step_kernel`, `localize_kernel`, and
`estimation._intersection_kernels.gn_step_kernel`) is one loop body compiled
twice by `SizeDispatch`: with ``parallel=True`` for large batches and
serially below a size threshold, because a parallel launch on a tiny batch
costs far more than the work (one point: 13-34 us with one numba thread,
0.4-15 ms with two on this loaded 2-core machine; the serial kernel 2-6 us).
The threshold is the batch size at which the serial kernel runs for about
1 ms. Measured (2 numba threads, machine shared with other jobs, load
average 2.6-3.6; calanques1 Pleiades RPC, points over the image and height
range; best / mean of repeated calls, microseconds)::

    kernel (serial ns/point)     n        serial best/mean   parallel best/mean
    project (22)                 1         2.0 / 3.7          1691 / 4313
                                 4,000     73 / 84            70 / 4466
                                 32,000    833 / 876          3033 / 5542
    project_jacobian (230)       1         3.9 / 4.4          9.7 / 2637
                                 4,000     1014 / 2871        532 / 4712
                                 16,000    7190 / 9844        8775 / 16297
    localize_first_step (90)     1         3.4 / 5.5          10 / 7247
                                 8,000     675 / 2256         346 / 2027
                                 64,000    10731 / 17259      3599 / 12946
    localize (560, perturbed     1         5.6 / 7.5          12 / 101
     start, several steps)       2,000     1432 / 1566        2691 / 6299
                                 8,000     6155 / 13033       3183 / 12973
    gn_step, 2 images (420)      1         4.4 / 36           8.9 / 119
                                 2,000     828 / 3870         433 / 4972
                                 16,000    7899 / 17698       7982 / 13730

With the other jobs keeping the cores busy, the mean parallel time was above
the mean serial time at almost every size up to 64,000 points for project,
project_jacobian and localize; localize_first_step and gn_step broke even
from 8,000-16,000 points. The best times (an idle moment) show parallel
ahead from about 300 points (2,000 for project), by at most 2x: at the
threshold, serial loses at most about 0.5 ms. With one numba thread the two
compilations ran at the same speed on 100,000 points (ratios 0.85-1.06).

Thresholds: project 32,768 points, project_jacobian 4,096,
localize_first_step 8,192, localize 2,048; gn_step 4,096 observations
(points x images).
"""

from __future__ import annotations

import types

import numba
import numpy as np
from numba import njit, prange
from numba.core.compiler import Compiler

_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@njit(**_JIT)
def _monomials(L, P, H):
    """The 19 non-constant RPC00B monomials, in `TERM_NAMES` order after "1"."""
    LP = L * P
    LH = L * H
    PH = P * H
    LL = L * L
    PP = P * P
    HH = H * H
    return (L, P, H, LP, LH, PH, LL, PP, HH, LP * H, LL * L, L * PP, L * HH, LL * P, PP * P, P * HH, LL * H, PP * H, HH * H)


@njit(**_JIT)
def _dot(c, r, t):
    """Row ``r`` of coefficients ``c`` applied to precomputed monomials ``t``: c[r, 0] + sum_k c[r, k] t[k-1].

    Scalar indexing into the 2-D array (rather than passing ``c[r]``) avoids
    creating an array view per call, which costs more than the polynomial.
    """
    return (
        c[r, 0] + c[r, 1] * t[0] + c[r, 2] * t[1] + c[r, 3] * t[2] + c[r, 4] * t[3] + c[r, 5] * t[4] + c[r, 6] * t[5]
        + c[r, 7] * t[6] + c[r, 8] * t[7] + c[r, 9] * t[8] + c[r, 10] * t[9] + c[r, 11] * t[10] + c[r, 12] * t[11]
        + c[r, 13] * t[12] + c[r, 14] * t[13] + c[r, 15] * t[14] + c[r, 16] * t[15] + c[r, 17] * t[16]
        + c[r, 18] * t[17] + c[r, 19] * t[18]
    )


@njit(**_JIT)
def _d_dL(c, r, L, P, H, t):
    """d/dL of a polynomial; ``t`` from `_monomials` (t[3] = LP, t[5] = PH, t[6] = LL, t[7] = PP, t[8] = HH)."""
    return (
        c[r, 1] + c[r, 4] * P + c[r, 5] * H + 2.0 * c[r, 7] * L + c[r, 10] * t[5] + 3.0 * c[r, 11] * t[6]
        + c[r, 12] * t[7] + c[r, 13] * t[8] + 2.0 * c[r, 14] * t[3] + 2.0 * c[r, 17] * t[4]
    )


@njit(**_JIT)
def _d_dP(c, r, L, P, H, t):
    """d/dP of a polynomial; ``t`` from `_monomials` (t[3] = LP, t[4] = LH, t[5] = PH)."""
    return (
        c[r, 2] + c[r, 4] * L + c[r, 6] * H + 2.0 * c[r, 8] * P + c[r, 10] * t[4] + 2.0 * c[r, 12] * t[3]
        + c[r, 14] * t[6] + 3.0 * c[r, 15] * t[7] + c[r, 16] * t[8] + 2.0 * c[r, 18] * t[5]
    )


@njit(**_JIT)
def _residual(L, P, H, cn, rn, sc_s, sc_l, coef):
    """Residual (pixels) of (col, row) at normalised (L, P, H), and the monomials."""
    t = _monomials(L, P, H)
    rl = _dot(coef, 0, t) / _dot(coef, 1, t)
    rs = _dot(coef, 2, t) / _dot(coef, 3, t)
    return sc_s * (rs - cn), sc_l * (rl - rn), rl, rs, t


@njit(**_JIT)
def _jac_lp(L, P, H, sc_s, sc_l, coef, rl, rs, t):
    """2x2 Jacobian d(col, row)/d(L, P) in pixels, at a point whose ratios rl, rs are known."""
    dl = _dot(coef, 1, t)
    ds = _dot(coef, 3, t)
    a = sc_s * (_d_dL(coef, 2, L, P, H, t) - rs * _d_dL(coef, 3, L, P, H, t)) / ds
    b = sc_s * (_d_dP(coef, 2, L, P, H, t) - rs * _d_dP(coef, 3, L, P, H, t)) / ds
    c = sc_l * (_d_dL(coef, 0, L, P, H, t) - rl * _d_dL(coef, 1, L, P, H, t)) / dl
    d = sc_l * (_d_dP(coef, 0, L, P, H, t) - rl * _d_dP(coef, 1, L, P, H, t)) / dl
    return a, b, c, d


@njit(**_JIT)
def _d_dH(c, r, L, P, H, t):
    """d/dH of a polynomial; ``t`` from `_monomials`."""
    return (
        c[r, 3] + c[r, 5] * L + c[r, 6] * P + 2.0 * c[r, 9] * H + c[r, 10] * t[3] + 2.0 * c[r, 13] * t[4]
        + 2.0 * c[r, 16] * t[5] + c[r, 17] * t[6] + c[r, 18] * t[7] + 3.0 * c[r, 19] * t[8]
    )


def _project_body(lon, lat, h, offs, coef, den_tol, col, row, bad):
    """Ground (deg, deg, m) to image (col, row) px; ``bad`` flags |den| < den_tol or NaN."""
    n = lon.shape[0]
    for i in prange(n):
        L = (lon[i] - offs[3]) / offs[8]
        P = (lat[i] - offs[2]) / offs[7]
        H = (h[i] - offs[4]) / offs[9]
        t = _monomials(L, P, H)
        dl = _dot(coef, 1, t)
        ds = _dot(coef, 3, t)
        row[i] = offs[0] + offs[5] * (_dot(coef, 0, t) / dl)
        col[i] = offs[1] + offs[6] * (_dot(coef, 2, t) / ds)
        bad[i] = not (abs(dl) >= den_tol and abs(ds) >= den_tol)


@njit(**_JIT)
def project_with_jacobian(coef, r0, o, lon, lat, h):
    """One point through one model: (col, row) px and d(col, row)/d(lon_deg, lat_deg, h_m).

    ``coef`` rows r0 .. r0 + 3 hold the model's four polynomials and ``o`` its
    10 offsets/scales (module docstring). Returns ``(col, row, j00, j01, j02,
    j10, j11, j12, dl, ds)``: row 0 of the Jacobian is col, row 1 is row, in
    px/deg, px/deg, px/m; dl and ds are the line and samp denominators. The
    one place the quotient rule and the chain rule through the normalisation
    are written; every kernel that needs the ground Jacobian calls it.
    """
    L = (lon - o[3]) / o[8]
    P = (lat - o[2]) / o[7]
    H = (h - o[4]) / o[9]
    t = _monomials(L, P, H)
    dl = _dot(coef, r0 + 1, t)
    ds = _dot(coef, r0 + 3, t)
    rl = _dot(coef, r0, t) / dl
    rs = _dot(coef, r0 + 2, t) / ds
    ks = o[6] / ds
    kl = o[5] / dl
    j00 = ks * (_d_dL(coef, r0 + 2, L, P, H, t) - rs * _d_dL(coef, r0 + 3, L, P, H, t)) / o[8]
    j01 = ks * (_d_dP(coef, r0 + 2, L, P, H, t) - rs * _d_dP(coef, r0 + 3, L, P, H, t)) / o[7]
    j02 = ks * (_d_dH(coef, r0 + 2, L, P, H, t) - rs * _d_dH(coef, r0 + 3, L, P, H, t)) / o[9]
    j10 = kl * (_d_dL(coef, r0, L, P, H, t) - rl * _d_dL(coef, r0 + 1, L, P, H, t)) / o[8]
    j11 = kl * (_d_dP(coef, r0, L, P, H, t) - rl * _d_dP(coef, r0 + 1, L, P, H, t)) / o[7]
    j12 = kl * (_d_dH(coef, r0, L, P, H, t) - rl * _d_dH(coef, r0 + 1, L, P, H, t)) / o[9]
    return o[1] + o[6] * rs, o[0] + o[5] * rl, j00, j01, j02, j10, j11, j12, dl, ds


def _project_jacobian_body(lon, lat, h, offs, coef, den_tol, col, row, jac, bad):
    """As `project_kernel`, plus ``jac[i]`` (2, 3): d(col, row)/d(lon_deg, lat_deg, h_m)."""
    n = lon.shape[0]
    for i in prange(n):
        c, r, j00, j01, j02, j10, j11, j12, dl, ds = project_with_jacobian(coef, 0, offs, lon[i], lat[i], h[i])
        col[i] = c
        row[i] = r
        jac[i, 0, 0] = j00
        jac[i, 0, 1] = j01
        jac[i, 0, 2] = j02
        jac[i, 1, 0] = j10
        jac[i, 1, 1] = j11
        jac[i, 1, 2] = j12
        bad[i] = not (abs(dl) >= den_tol and abs(ds) >= den_tol)


def _localize_first_step_body(col, row, h, offs, coef, guess, L_out, P_out, norm_out):
    """First guess and one full Newton step for every point, branch-free.

    Writes the normalised (L, P) after the step where the step reduced
    max|f| (pixels), else the first guess, and that point's max|f| in
    ``norm_out`` (NaN/inf where anything was not finite or the Jacobian
    singular). Points still above tolerance go on to `localize_kernel`.

    The body calls only the leaf helpers (`_monomials`, `_dot`, `_d_dL`,
    `_d_dP`), which LLVM inlines, so that the loop vectorises (SIMD); a call
    to a larger helper is not inlined and would keep it scalar, about 5x
    slower.
    """
    n = col.shape[0]
    sc_l = offs[5]
    sc_s = offs[6]
    for i in prange(n):
        cn = (col[i] - offs[1]) / sc_s
        rn = (row[i] - offs[0]) / sc_l
        H = (h[i] - offs[4]) / offs[9]
        # first guess: cubic inside its fit box, affine outside (`RPCModel._guess`)
        tg = _monomials(cn, rn, H)
        inside = max(abs(cn), max(abs(rn), abs(H))) <= 1.2
        Lc = _dot(guess, 0, tg)
        Pc = _dot(guess, 1, tg)
        La = guess[2, 0] + guess[2, 1] * cn + guess[2, 2] * rn + guess[2, 3] * H
        Pa = guess[3, 0] + guess[3, 1] * cn + guess[3, 2] * rn + guess[3, 3] * H
        L = Lc if inside else La
        P = Pc if inside else Pa
        # residual and 2x2 Jacobian at the guess
        t = _monomials(L, P, H)
        dl = _dot(coef, 1, t)
        ds = _dot(coef, 3, t)
        rl = _dot(coef, 0, t) / dl
        rs = _dot(coef, 2, t) / ds
        fc = sc_s * (rs - cn)
        fr = sc_l * (rl - rn)
        a = sc_s * (_d_dL(coef, 2, L, P, H, t) - rs * _d_dL(coef, 3, L, P, H, t)) / ds
        b = sc_s * (_d_dP(coef, 2, L, P, H, t) - rs * _d_dP(coef, 3, L, P, H, t)) / ds
        c = sc_l * (_d_dL(coef, 0, L, P, H, t) - rl * _d_dL(coef, 1, L, P, H, t)) / dl
        d = sc_l * (_d_dP(coef, 0, L, P, H, t) - rl * _d_dP(coef, 1, L, P, H, t)) / dl
        det = a * d - b * c
        Lt = L - (d * fc - b * fr) / det
        Pt = P - (-c * fc + a * fr) / det
        # residual after the full step
        t = _monomials(Lt, Pt, H)
        gc = sc_s * (_dot(coef, 2, t) / _dot(coef, 3, t) - cn)
        gr = sc_l * (_dot(coef, 0, t) / _dot(coef, 1, t) - rn)
        n0 = max(abs(fc), abs(fr))
        n1 = max(abs(gc), abs(gr))
        better = n1 < n0
        L_out[i] = Lt if better else L
        P_out[i] = Pt if better else P
        norm_out[i] = n1 if better else n0


def _localize_body(
    col, row, h, offs, coef, L0, P0, tol_px, max_iter, max_halvings,
    lon, lat, resid, iters, status,
):
    """Image (col, row) px at height h (m) to (lon, lat) deg by damped Newton.

    Newton runs in normalised ground coordinates (L, P) on the pixel residual
    f = project(L, P, H) - (col, row). A full step is taken when it reduces
    max|f|; otherwise it is halved up to ``max_halvings`` times, starting from
    normalised (L0, P0) per point. The Jacobian is evaluated only at points
    whose residual is still above the tolerance.
    """
    n = col.shape[0]
    sc_l = offs[5]
    sc_s = offs[6]
    for i in prange(n):
        cn = (col[i] - offs[1]) / sc_s
        rn = (row[i] - offs[0]) / sc_l
        H = (h[i] - offs[4]) / offs[9]
        L = L0[i]
        P = P0[i]
        st = 1
        k = 0
        fc, fr, rl, rs, t = _residual(L, P, H, cn, rn, sc_s, sc_l, coef)
        norm = max(abs(fc), abs(fr))
        while True:
            if not np.isfinite(norm):
                st = 4
                break
            if norm <= tol_px:
                st = 0
                break
            if k >= max_iter:
                break
            a, b, c, d = _jac_lp(L, P, H, sc_s, sc_l, coef, rl, rs, t)
            det = a * d - b * c
            if not (abs(det) > 0.0) or not np.isfinite(det):
                st = 2
                break
            # Newton step: solve [[a, b], [c, d]] [dL, dP] = -[fc, fr]
            sL = -(d * fc - b * fr) / det
            sP = -(-c * fc + a * fr) / det
            step = 1.0
            accepted = False
            for _ in range(max_halvings + 1):
                Lt = L + step * sL
                Pt = P + step * sP
                gc, gr, rlt, rst, tt = _residual(Lt, Pt, H, cn, rn, sc_s, sc_l, coef)
                nt = max(abs(gc), abs(gr))
                if nt < norm:
                    accepted = True
                    break
                step *= 0.5
            k += 1
            if not accepted:
                # no step reduces |f|: at the float64 floor above tol_px, or stuck
                st = 3
                break
            L, P, fc, fr, rl, rs, t, norm = Lt, Pt, gc, gr, rlt, rst, tt, nt
        lon[i] = offs[3] + offs[8] * L
        lat[i] = offs[2] + offs[7] * P
        resid[i] = norm
        iters[i] = k
        status[i] = st


# ------------------------------------------------------------------ dispatch
def _renamed(fn, name):
    """A copy of the plain function ``fn`` under ``name`` (its own numba cache files).

    numba's on-disk cache keys a function by module, qualified name and
    bytecode, not by compilation flags: the serial and the parallel
    compilation of one body must be different function objects with
    different names, or one would load the other's machine code.
    """
    g = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    g.__qualname__ = name
    g.__doc__ = fn.__doc__
    g.__module__ = fn.__module__
    return g


class _NoAliasCompiler(Compiler):
    """numba's default pipeline with the ``noalias`` flag on the kernel's arguments.

    ``parallel=True`` compiles the body of a ``prange`` loop into a function
    whose array arguments are marked ``noalias`` (numba's parfor lowering),
    which lets LLVM vectorise it (SIMD). A plain ``njit`` of the same body
    does not, and LLVM then gives up on loops that read many arrays (the
    runtime overlap checks exceed its limit): `localize_first_step_kernel`
    ran 2.5-4x slower serially than in parallel on one thread. Setting the
    flag gives the serial compilation the same machine loop. Every kernel
    here writes only to output arrays distinct from its inputs (the
    contract the parallel compilation already relies on).
    """

    def define_pipelines(self):
        self.state.flags.noalias = True
        return super().define_pipelines()


class SizeDispatch:
    """One kernel body compiled twice, run serially on small batches.

    ``body`` is a plain Python function whose outer loop is ``prange`` over
    points. It is compiled with ``numba.njit(parallel=True)`` (`parallel`)
    and with plain ``numba.njit`` (`serial`, where ``prange`` is ``range``;
    see `_NoAliasCompiler`). The loop body is the same code and the points
    are independent, so both give bitwise-identical results.

    Calling the instance runs `serial` when the batch is smaller than
    `serial_below` or numba runs one thread, else `parallel`. A parallel
    launch wakes numba's thread pool: 13-34 us per call with one numba thread
    and 0.4-15 ms with two on a loaded 2-core machine, against 2-6 us for a
    serial kernel on one point.

    Thresholds (measurements in the module docstring, "Serial and
    parallel"): serial below the batch size at which the serial kernel runs
    for about 1 ms. Above it the launch cost is small beside the work; below
    it, on a loaded machine, serial was faster on average at nearly every
    size measured (the mean two-thread launch cost 0.1-7 ms), and on an idle
    one parallel can at most halve about 1 ms.

    Parameters
    ----------
    body : function
        The kernel body (not compiled).
    name : str
        Public name; the compilations are named ``name + "_parallel"`` and
        ``name + "_serial"``.
    serial_below : int
        Size threshold, in units of ``size``.
    size : callable, optional
        ``size(args)`` gives the batch size from the call's arguments
        (default: the length of the first argument, points).

    Attributes
    ----------
    parallel, serial : numba dispatcher
        The two compilations; call them directly to force one.
    serial_below : int
        Mutable, e.g. to tune or to force a path in a test.
    """

    def __init__(self, body, name: str, serial_below: int, size=None):
        self.parallel = njit(parallel=True, **_JIT)(_renamed(body, name + "_parallel"))
        self.serial = njit(pipeline_class=_NoAliasCompiler, **_JIT)(_renamed(body, name + "_serial"))
        self.serial_below = int(serial_below)
        self.size = size
        self.__name__ = self.__qualname__ = name
        self.__doc__ = body.__doc__

    def __call__(self, *args):
        n = args[0].shape[0] if self.size is None else self.size(args)
        if n < self.serial_below or numba.get_num_threads() == 1:
            return self.serial(*args)
        return self.parallel(*args)

    def __repr__(self) -> str:
        return f"<SizeDispatch {self.__name__}: serial below {self.serial_below}>"


# serial below ~1 ms of serial work (ns/point in the module docstring)
project_kernel = SizeDispatch(_project_body, "project_kernel", 32_768)
project_jacobian_kernel = SizeDispatch(_project_jacobian_body, "project_jacobian_kernel", 4_096)
localize_first_step_kernel = SizeDispatch(_localize_first_step_body, "localize_first_step_kernel", 8_192)
localize_kernel = SizeDispatch(_localize_body, "localize_kernel", 2_048)
