"""Positions and orientations of an ISD: the J2000 samples turned into body-fixed ones.

`body_rotation(fields, t)` is the J2000 -> body-fixed rotation at times t; `sensor_rotation`
the J2000 -> sensor one (its ``constant_rotation`` applied after the time-dependent part:
for the pointing only when ``time_dependent_frames`` is given, as ALE does);
`camera_to_body` = body . sensor^-1; `body_fixed_states` the instrument positions and
velocities in the body-fixed frame, metres.
"""

from __future__ import annotations

import numpy as np

from .interpolation import bracket, hermite_resample, rotation_at
from .quaternions import qconj, qfrom_matrix, qmatrix, qmul

__all__ = ["Orientation", "read_orientation", "read_states"]


class Orientation:
    """An ISD orientation block (``instrument_pointing`` or ``body_rotation``).

    ``at(t)`` is the rotation [w, x, y, z] (len(t), 4) from J2000 into the frame at times t
    (seconds, ET): the constant rotation times the SLERPed time-dependent one.
    """

    def __init__(self, times, quats, av, constant):
        self.times, self.quats, self.av = times, quats, av
        self.constant = constant  # [w, x, y, z] or None

    def time_dependent(self, t) -> np.ndarray:
        return rotation_at(self.times, self.quats, self.av, np.atleast_1d(np.asarray(t, float)))

    def at(self, t) -> np.ndarray:
        q = self.time_dependent(t)
        return q if self.constant is None else qmul(np.broadcast_to(self.constant, q.shape), q)

    def angular_velocity(self, t) -> np.ndarray:
        """(len(t), 3) rad/s, linear between the samples (the one sample if single)."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.av is None:
            return np.zeros((t.size, 3))
        if len(self.times) == 1:
            return np.repeat(self.av[:1], t.size, axis=0)
        k, s = bracket(self.times, t)
        return self.av[k] + (self.av[k + 1] - self.av[k]) * s[:, None]


def read_orientation(fields, key: str, *, constant_needs_frames: bool) -> Orientation:
    """Read ``key`` (``instrument_pointing`` or ``body_rotation``) of an ISD."""
    times = fields.array(f"{key}.ephemeris_times", (-1,))
    quats = fields.array(f"{key}.quaternions", (times.size, 4))
    if np.any(np.diff(times) <= 0):
        raise fields.error(f"{key}.ephemeris_times", "must increase strictly")
    norms = np.linalg.norm(quats, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        i = int(np.argmax(np.abs(norms - 1.0)))
        raise fields.error(f"{key}.quaternions[{i}]", f"not a unit quaternion [w, x, y, z] (norm {norms[i]:.9g})")
    quats = quats / norms[:, None]
    av = fields.array(f"{key}.angular_velocities", (times.size, 3)) if fields.has(f"{key}.angular_velocities") \
        else None
    constant = None
    if fields.has(f"{key}.constant_rotation") and (not constant_needs_frames
                                                   or fields.has(f"{key}.time_dependent_frames")):
        C = fields.array(f"{key}.constant_rotation", (9,)).reshape(3, 3)
        if np.abs(C @ C.T - np.eye(3)).max() > 1e-6 or np.linalg.det(C) < 0:
            raise fields.error(f"{key}.constant_rotation", "not a rotation matrix (9 numbers, row-major)")
        constant = qfrom_matrix(C)
    return Orientation(times, quats, av, constant)


def camera_to_body(sensor: Orientation, body: Orientation, t) -> np.ndarray:
    """[w, x, y, z] (len(t), 4) of the rotation from the sensor frame to the body-fixed frame."""
    return qmul(body.at(t), qconj(sensor.at(t)))


def read_states(fields, key: str, body: Orientation, t) -> tuple[np.ndarray, np.ndarray]:
    """Body-fixed positions (m) and velocities (m/s), (len(t), 3), of ``key``
    (``instrument_position``) at times ``t`` (ET seconds): the J2000 samples (km, km/s)
    resampled by `hermite_resample`, rotated with the body rotation B at the same time:
    p_bf = B p, v_bf = B (v - w x p), w the body's angular velocity."""
    times = fields.array(f"{key}.ephemeris_times", (-1,))
    pos = fields.array(f"{key}.positions", (times.size, 3))
    if not fields.has(f"{key}.velocities"):
        raise fields.error(f"{key}.velocities", "missing: positions without velocities are not supported")
    vel = fields.array(f"{key}.velocities", (times.size, 3))
    if np.any(np.diff(times) <= 0):
        raise fields.error(f"{key}.ephemeris_times", "must increase strictly")
    p, v = hermite_resample(times, pos, vel, t)
    B = qmatrix(body.at(t))
    w = body.angular_velocity(t)
    p_bf = np.einsum("nij,nj->ni", B, p)
    v_bf = np.einsum("nij,nj->ni", B, v - np.cross(w, p))
    return 1000.0 * p_bf, 1000.0 * v_bf
