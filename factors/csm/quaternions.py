"""Unit quaternions as usgscsm and ALE use them, vectorised over leading axes.

Storage here is ``[w, x, y, z]`` (scalar first, as in the ISD) unless a name says ``xyzw``
(usgscsm's model state). A quaternion q stands for the rotation matrix R(q) of the
Hamilton convention, ``v' = R(q) v``; products compose as matrices, ``R(p q) = R(p) R(q)``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["continuous", "qconj", "qfrom_matrix", "qfrom_rotvec", "qmatrix", "qmul", "qslerp"]


def qmul(p, q) -> np.ndarray:
    """Hamilton product p q of (..., 4) [w, x, y, z] arrays."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def qconj(q) -> np.ndarray:
    """The inverse of a unit quaternion (..., 4)."""
    q = np.array(q, float)
    q[..., 1:] *= -1.0
    return q


def qslerp(p, q, s) -> np.ndarray:
    """Spherical interpolation from p (s = 0) to q (s = 1) along the shorter arc.

    ``s`` may lie outside [0, 1] (extrapolation along the same great circle). Nearly equal
    quaternions (|p.q| > 1 - 1e-15) are interpolated linearly.
    """
    p, q = np.asarray(p, float), np.asarray(q, float)
    s = np.asarray(s, float)[..., None]
    d = np.sum(p * q, axis=-1, keepdims=True)
    ad = np.minimum(np.abs(d), 1.0)
    near = ad >= 1.0 - 1e-15
    theta = np.arccos(ad)
    sin_t = np.where(near, 1.0, np.sin(theta))
    s0 = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / sin_t)
    s1 = np.where(near, s, np.sin(s * theta) / sin_t)
    s1 = np.where(d < 0, -s1, s1)
    return s0 * p + s1 * q


def qmatrix(q) -> np.ndarray:
    """(..., 3, 3) rotation matrices of (..., 4) [w, x, y, z] quaternions (normalised first)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], axis=-1),
    ], axis=-2)


def qfrom_matrix(M) -> np.ndarray:
    """[w, x, y, z] of a (..., 3, 3) rotation matrix (scipy's conversion)."""
    return Rotation.from_matrix(np.asarray(M, float)).as_quat(scalar_first=True)


def qfrom_rotvec(v) -> np.ndarray:
    """[w, x, y, z] of the rotation by |v| radians about v / |v| (identity for v = 0)."""
    return Rotation.from_rotvec(np.asarray(v, float)).as_quat(scalar_first=True)


def continuous(q) -> np.ndarray:
    """A (n, 4) sequence with signs flipped so that neighbours have a positive dot product
    (q and -q are the same rotation; component-wise interpolation needs one branch)."""
    q = np.array(q, float)
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q
