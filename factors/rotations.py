"""Photogrammetric rotations: omega, phi, kappa and the collinearity rotation matrix.

Convention (Wolf and Dewitt, "Elements of Photogrammetry", sec. C-7; Di, Ma and
Li 2003, eq. 1-2): the rotation matrix M takes object-space (local ENU)
vectors into image space,

.. math::

    M = M_\\kappa M_\\varphi M_\\omega,\\quad
    M_\\omega = \\begin{bmatrix}1&0&0\\\\0&\\cos\\omega&\\sin\\omega\\\\0&-\\sin\\omega&\\cos\\omega\\end{bmatrix},\\
    M_\\varphi = \\begin{bmatrix}\\cos\\varphi&0&-\\sin\\varphi\\\\0&1&0\\\\\\sin\\varphi&0&\\cos\\varphi\\end{bmatrix},\\
    M_\\kappa = \\begin{bmatrix}\\cos\\kappa&\\sin\\kappa&0\\\\-\\sin\\kappa&\\cos\\kappa&0\\\\0&0&1\\end{bmatrix},

so that with ``p_img = M (X - X_s)`` the collinearity equations read
x - x0 = -f p_img[0] / p_img[2], y - y0 = -f p_img[1] / p_img[2]. Image space
axes: x right, y up (in the image), z towards the viewer, so a camera with
omega = phi = kappa = 0 looks straight down (-Z) with x east and y north.
``M`` has rows a1, a2, a3 (the a_ij of the collinearity equations). The
rotation of the camera axes in the world (world_R_camera, as in ``gtsam.Pose3``)
is ``M.T``; a GTSAM camera, whose axes are x right, y down, z forward, needs
``M.T @ diag(1, -1, -1)``.

Angles are radians.
"""

from __future__ import annotations

import numpy as np

__all__ = ["opk_matrix", "opk_matrix_derivatives", "matrix_to_opk"]


def _trig(omega_rad, phi_rad, kappa_rad):
    o, p, k = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (omega_rad, phi_rad, kappa_rad)))
    return np.cos(o), np.sin(o), np.cos(p), np.sin(p), np.cos(k), np.sin(k)


def opk_matrix(omega_rad, phi_rad, kappa_rad) -> np.ndarray:
    """Object-to-image rotation M(omega, phi, kappa) = M_kappa M_phi M_omega.

    Parameters
    ----------
    omega_rad, phi_rad, kappa_rad : array_like
        Angles in radians, broadcast to shape ``S``.

    Returns
    -------
    M : (*S, 3, 3) ndarray
    """
    return opk_matrix_derivatives(omega_rad, phi_rad, kappa_rad)[0]


def opk_matrix_derivatives(omega_rad, phi_rad, kappa_rad):
    """M and its partial derivatives with respect to omega, phi and kappa.

    Returns
    -------
    M, dM_domega, dM_dphi, dM_dkappa : (*S, 3, 3) ndarrays
        Derivatives per radian.
    """
    co, so, cp, sp, ck, sk = _trig(omega_rad, phi_rad, kappa_rad)
    z = np.zeros_like(co)
    one = np.ones_like(co)

    def mat(rows):
        out = np.empty(co.shape + (3, 3))
        for i, r in enumerate(rows):
            for j, x in enumerate(r):
                out[..., i, j] = x
        return out

    Mo = mat([[one, z, z], [z, co, so], [z, -so, co]])
    Mp = mat([[cp, z, -sp], [z, one, z], [sp, z, cp]])
    Mk = mat([[ck, sk, z], [-sk, ck, z], [z, z, one]])
    dMo = mat([[z, z, z], [z, -so, co], [z, -co, -so]])
    dMp = mat([[-sp, z, -cp], [z, z, z], [cp, z, -sp]])
    dMk = mat([[-sk, ck, z], [-ck, -sk, z], [z, z, z]])
    M = Mk @ Mp @ Mo
    return M, Mk @ Mp @ dMo, Mk @ dMp @ Mo, dMk @ Mp @ Mo


def matrix_to_opk(M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(omega, phi, kappa) in radians of a rotation matrix in the `opk_matrix` convention.

    Parameters
    ----------
    M : (..., 3, 3) array_like
        A rotation matrix (orthonormal, det +1).

    Returns
    -------
    omega_rad, phi_rad, kappa_rad : ndarray
        phi in [-pi/2, pi/2], omega and kappa in (-pi, pi]. At phi = +-pi/2
        (gimbal lock) omega and kappa are not separately determined; kappa is
        then returned as 0.

    Raises
    ------
    ValueError
        If ``M`` is not a rotation matrix (to 1e-9).
    """
    M = np.asarray(M, dtype=float)
    if M.shape[-2:] != (3, 3):
        raise ValueError(f"`M` must have shape (..., 3, 3), got {M.shape}")
    eye = np.eye(3)
    if not np.allclose(M @ np.swapaxes(M, -1, -2), eye, atol=1e-9) or not np.all(np.linalg.det(M) > 0):
        raise ValueError("`M` must be a rotation matrix (orthonormal with determinant +1)")
    # M[2] = (sin phi, -sin omega cos phi, cos omega cos phi); M[1,0] = -sin k cos p, M[0,0] = cos k cos p
    phi = np.arcsin(np.clip(M[..., 2, 0], -1.0, 1.0))
    omega = np.arctan2(-M[..., 2, 1], M[..., 2, 2])
    kappa = np.arctan2(-M[..., 1, 0], M[..., 0, 0])
    lock = np.abs(np.cos(phi)) < 1e-12
    if np.any(lock):
        # kappa := 0; then M[1] = (0, cos w, sin w) for either sign of phi
        omega = np.where(lock, np.arctan2(M[..., 1, 2], M[..., 1, 1]), omega)
        kappa = np.where(lock, 0.0, kappa)
    return omega, phi, kappa
