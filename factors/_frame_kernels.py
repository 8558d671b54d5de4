"""Compiled (numba, serial) frame-camera projection with its Jacobians, "ideal_to_observed" IO.

The same formulas as `factors.frame._project` (and `FrameCamera.project_jacobians`), one
loop over the points instead of some sixty whole-array numpy operations: a block
linearises every image's observations in every iteration, and the numpy version costs
a few microseconds per point in per-operation overhead alone.

Convention (as `factors.frame`): p_cam = M (p - Xs), in front when p_cam z < 0; ideal
image coordinates xb = -f u / w, yb = -f v / w (mm from the principal point, y up);
observed = ideal + d(ideal) (Brown: k1, k2, k3 radial, p1, p2 decentring); pixels
col = cx + (x0 + xo) / pixel, row = cy - (y0 + yo) / pixel.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["project_jacobians_ideal_to_observed"]


@numba.njit(cache=True, nogil=True)
def project_jacobians_ideal_to_observed(p, Xs, M, dM, io, want, out_px, J_point, J_eo, J_io):  # pragma: no cover (compiled)
    """Fill pixels and Jacobians of points p (n, 3); returns the number of points not in front (w >= 0).

    io = (f_mm, x0_mm, y0_mm, k1, k2, k3, p1, p2, pixel_size_mm, centre_col_px, centre_row_px);
    dM (3, 3, 3): dM[a] = d M / d angle a (omega, phi, kappa). Outputs: out_px (n, 2),
    J_point (n, 2, 3) px/m, J_eo (n, 2, 6) (px/m, px/rad), J_io (n, 2, 8), filled only when
    ``want`` (else they may be empty). Points not in front get NaN.
    """
    f, x0, y0, k1, k2, k3, p1, p2, pix, cc, cr = io[0], io[1], io[2], io[3], io[4], io[5], io[6], io[7], \
        io[8], io[9], io[10]
    s = 1.0 / pix
    n = p.shape[0]
    bad = 0
    d = np.empty(3)
    pc = np.empty(3)
    Jc = np.empty((2, 3))
    for i in range(n):
        for a in range(3):
            d[a] = p[i, a] - Xs[a]
        for a in range(3):
            pc[a] = M[a, 0] * d[0] + M[a, 1] * d[1] + M[a, 2] * d[2]
        u, v, w = pc[0], pc[1], pc[2]
        if not (w < 0.0):
            bad += 1
            out_px[i, 0] = np.nan
            out_px[i, 1] = np.nan
            if not want:
                continue
            for r in range(2):
                for c in range(3):
                    J_point[i, r, c] = np.nan
                for c in range(6):
                    J_eo[i, r, c] = np.nan
                for c in range(8):
                    J_io[i, r, c] = np.nan
            continue
        inv_w = 1.0 / w
        xb = -f * u * inv_w
        yb = -f * v * inv_w
        r2 = xb * xb + yb * yb
        radial = r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = xb * radial + p1 * (r2 + 2.0 * xb * xb) + 2.0 * p2 * xb * yb
        dy = yb * radial + 2.0 * p1 * xb * yb + p2 * (r2 + 2.0 * yb * yb)
        out_px[i, 0] = cc + (x0 + xb + dx) / pix
        out_px[i, 1] = cr - (y0 + yb + dy) / pix
        if not want:
            continue
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        cross = 2.0 * xb * yb * dradial
        D00 = 1.0 + radial + 2.0 * xb * xb * dradial + 6.0 * p1 * xb + 2.0 * p2 * yb
        D01 = cross + 2.0 * p1 * yb + 2.0 * p2 * xb
        D10 = D01
        D11 = 1.0 + radial + 2.0 * yb * yb * dradial + 2.0 * p1 * xb + 6.0 * p2 * yb
        P00, P01, P10, P11 = s * D00, s * D01, -s * D10, -s * D11
        aa = -f * inv_w
        Jc[0, 0] = P00 * aa
        Jc[0, 1] = P01 * aa
        Jc[0, 2] = -(P00 * xb + P01 * yb) * inv_w
        Jc[1, 0] = P10 * aa
        Jc[1, 1] = P11 * aa
        Jc[1, 2] = -(P10 * xb + P11 * yb) * inv_w
        for r in range(2):
            for c in range(3):
                v_ = Jc[r, 0] * M[0, c] + Jc[r, 1] * M[1, c] + Jc[r, 2] * M[2, c]
                J_point[i, r, c] = v_
                J_eo[i, r, c] = -v_
            for a in range(3):
                acc = 0.0
                for b in range(3):
                    # d p_cam_b / d angle_a = dM[a, b, :] . d
                    acc += Jc[r, b] * (dM[a, b, 0] * d[0] + dM[a, b, 1] * d[1] + dM[a, b, 2] * d[2])
                J_eo[i, r, 3 + a] = acc
        r4 = r2 * r2
        xf, yf = xb / f, yb / f
        J_io[i, 0, 0] = P00 * xf + P01 * yf
        J_io[i, 1, 0] = P10 * xf + P11 * yf
        J_io[i, 0, 1] = s
        J_io[i, 1, 1] = 0.0
        J_io[i, 0, 2] = 0.0
        J_io[i, 1, 2] = -s
        J_io[i, 0, 3] = s * xb * r2
        J_io[i, 1, 3] = -s * yb * r2
        J_io[i, 0, 4] = s * xb * r4
        J_io[i, 1, 4] = -s * yb * r4
        J_io[i, 0, 5] = s * xb * r4 * r2
        J_io[i, 1, 5] = -s * yb * r4 * r2
        J_io[i, 0, 6] = s * (r2 + 2.0 * xb * xb)
        J_io[i, 1, 6] = -s * 2.0 * xb * yb
        J_io[i, 0, 7] = s * 2.0 * xb * yb
        J_io[i, 1, 7] = -s * (r2 + 2.0 * yb * yb)
    return bad
