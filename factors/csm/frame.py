"""usgscsm's frame camera (``USGS_ASTRO_FRAME_SENSOR_MODEL``), vectorised.

Conventions as `factors.csm.linescan`. The geometry, restated from usgscsm:

- one sensor position (the first ``instrument_position`` sample, rotated into the body-fixed
  frame at its own time) and one camera-to-body rotation (body . sensor^-1 at the first
  orientation time); these are the 7 adjustable parameters, as in usgscsm: position x, y,
  z (m) and the quaternion (x, y, z, w) (usgscsm names them "w, v1, v2, v3", radians);
- pixel -> detector: ``det = pixel * summing + starting_detector`` for line and sample; the
  2 x 2 inverse of ``focal2pixel_lines/samples`` about ``detector_center``; distortion removed;
  the ray (x, y, f) rotated to the body frame, meeting the (a + h, b + h) ellipsoid at the
  root (-B - sqrt(D)) / 2A (usgscsm takes that root even behind the camera);
- ground -> image: the direct projection, distortion applied, pixels;
- rolling-shutter jitter (the ISD's optional ``jitter`` block): polynomials in time,
  highest power first, no constant term, of the line and sample; the time of a pixel is
  ``lineExposureTimes[clamp(round(line), 1, n) - 1]``; removed before image to ground,
  added back after ground to image by fixed-point iteration.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .distortion import Distortion
from .linescan import intersect_ellipsoid
from .optics import detector_pixel, focal_plane, read_optics
from .orientation import camera_to_body, read_orientation, read_states
from .quaternions import qmatrix

__all__ = ["FRAME", "FRAME_PARAMETER_NAMES", "CSMFrame"]

FRAME = "USGS_ASTRO_FRAME_SENSOR_MODEL"
FRAME_PARAMETER_NAMES = ("X Sensor Position (m)", "Y Sensor Position (m)", "Z Sensor Position (m)",
                         "w", "v1", "v2", "v3")
"""usgscsm's names of the 7 frame parameters: position (m), then the camera-to-body
quaternion components x, y, z, w (usgscsm labels them w, v1, v2, v3 and "radians")."""


@dataclass(frozen=True, eq=False)
class CSMFrame:
    """A usgscsm frame camera; build it with `factors.csm.read_csm`.

    Attributes
    ----------
    n_lines, n_samples : int
    center_time : float
        ET seconds.
    focal_mm : float
    focal2pixel_lines, focal2pixel_samples : (3,) ndarray
    detector_center : (2,) ndarray
        (line, sample), pixels.
    starting_detector : (2,) ndarray
    summing : (2,) ndarray
    distortion : Distortion
    semi_major_m, semi_minor_m : float
    height_range_m : (float, float)
    params : (7,) ndarray
        Position (m, body-fixed) and camera-to-body quaternion (x, y, z, w).
    velocity_mps : (3,) ndarray
        Body-fixed sensor velocity (kept in the model state, unused by the geometry).
    jitter_line, jitter_sample : (k,) ndarray
        Rolling-shutter polynomial coefficients (pixels per s^j), highest power first.
    line_times : (n,) ndarray
        ``lineExposureTimes`` (s), empty without jitter.
    """

    n_lines: int
    n_samples: int
    center_time: float
    focal_mm: float
    focal2pixel_lines: np.ndarray
    focal2pixel_samples: np.ndarray
    detector_center: np.ndarray
    starting_detector: np.ndarray
    summing: np.ndarray
    distortion: Distortion
    semi_major_m: float
    semi_minor_m: float
    height_range_m: tuple
    params: np.ndarray
    velocity_mps: np.ndarray
    jitter_line: np.ndarray
    jitter_sample: np.ndarray
    line_times: np.ndarray
    image_identifier: str = ""
    sensor_name: str = ""
    platform_name: str = ""
    sun_position_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    focal_epsilon_mm: float = 0.0
    state: dict | None = dataclasses.field(default=None, repr=False)  # the usgscsm state read, if any

    model_name = FRAME
    parameter_names = FRAME_PARAMETER_NAMES

    @classmethod
    def from_isd(cls, fields) -> CSMFrame:
        """The model of an ISD (`factors.csm.isd.IsdFields`), as usgscsm builds it."""
        f = fields
        body = read_orientation(f, "body_rotation", constant_needs_frames=False)
        sensor = read_orientation(f, "instrument_pointing", constant_needs_frames=True)
        tp = f.array("instrument_position.ephemeris_times", (-1,))
        pos, vel = read_states(f, "instrument_position", body, tp[:1])
        t_rot = np.union1d(sensor.times, body.times)[:1]
        q = camera_to_body(sensor, body, t_rot)[0]  # [w, x, y, z]
        jl = js = lt = np.zeros(0)
        if f.has("jitter"):
            jl = f.array("jitter.lineJitterCoefficients", (-1,))
            js = f.array("jitter.sampleJitterCoefficients", (-1,))
            lt = f.array("jitter.lineExposureTimes", (-1,))
        sun = read_states(f, "sun_position", body, tp[:1])[0][0] if f.has("sun_position") else np.zeros(3)
        return cls(**read_optics(f), center_time=f.number("center_ephemeris_time"),
                   params=np.concatenate([pos[0], q[1:], q[:1]]), velocity_mps=vel[0],
                   jitter_line=jl, jitter_sample=js, line_times=lt, sun_position_m=sun,
                   focal_epsilon_mm=f.number("focal_length_model.focal_epsilon", 1.0))  # ALE's default: 1

    def with_params(self, params) -> CSMFrame:
        """The same camera with other parameters ((7,): position m, quaternion x, y, z, w)."""
        p = np.asarray(params, float).reshape(7)
        if not np.isfinite(p).all() or not np.linalg.norm(p[3:]) > 0:
            raise ValueError("the 7 parameters must be finite, with a non-zero quaternion")
        return dataclasses.replace(self, params=p.copy())

    def _rotation(self) -> np.ndarray:
        x, y, z, w = self.params[3:]
        return qmatrix(np.array([w, x, y, z]))

    def _jitter(self, line):
        if self.line_times.size == 0:
            return np.zeros_like(line), np.zeros_like(line)
        n = self.line_times.size
        k = np.clip(np.floor(line + 0.5), 1, n).astype(np.int64) - 1
        t = self.line_times[k]
        return _poly_no_constant(self.jitter_line, t), _poly_no_constant(self.jitter_sample, t)

    def image_to_remote_imaging_locus(self, line, sample):
        """The imaging ray of image points (see `factors.csm.CSMLineScanner.image_to_remote_imaging_locus`);
        like usgscsm, without the jitter correction."""
        line, sample = np.broadcast_arrays(np.asarray(line, float), np.asarray(sample, float))
        shape = line.shape
        look = self._looks(line.ravel(), sample.ravel())
        return np.broadcast_to(self.params[:3], look.shape).reshape(shape + (3,)).copy(), look.reshape(shape + (3,))

    def _looks(self, line, sample):
        """Unit rays (n, 3), body-fixed, of (jitter-free) image points."""
        xd, yd = focal_plane(self, line * self.summing[0] + self.starting_detector[0],
                             sample * self.summing[1] + self.starting_detector[1])
        xu, yu = self.distortion.remove(xd, yd)
        look = np.stack([xu, yu, np.full_like(xu, self.focal_mm)], axis=1) @ self._rotation().T
        return look / np.linalg.norm(look, axis=1, keepdims=True)

    def image_to_ground_ecef(self, line, sample, height_m=0.0, *, full_output: bool = False):
        """Image to body-fixed ground, as usgscsm's ``imageToGround`` (see
        `factors.csm.CSMLineScanner.image_to_ground_ecef` for the arguments)."""
        line, sample, h = np.broadcast_arrays(*(np.asarray(a, float) for a in (line, sample, height_m)))
        shape = line.shape
        line, sample, h = line.ravel(), sample.ravel(), h.ravel()
        jl, js = self._jitter(line)
        look = self._looks(line - jl, sample - js)
        P = np.broadcast_to(self.params[:3], look.shape)
        G, missed = intersect_ellipsoid(P, look, self.semi_major_m + h, self.semi_minor_m + h, nearest=False)
        x, y, z = (G[:, k].reshape(shape) for k in range(3))
        return (x, y, z, missed.reshape(shape)) if full_output else (x, y, z)

    def ground_to_image_ecef(self, x, y, z, *, precision_px: float = 1e-8, max_iter: int = 50):
        """Body-fixed ground (metres) to CSM image (line, sample) pixels, as usgscsm's
        ``groundToImage`` (jitter added to ``precision_px``)."""
        x, y, z = np.broadcast_arrays(*(np.asarray(a, float) for a in (x, y, z)))
        shape = x.shape
        G = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
        c = (G - self.params[:3]) @ self._rotation()
        xd, yd = self.distortion.apply(self.focal_mm * c[:, 0] / c[:, 2], self.focal_mm * c[:, 1] / c[:, 2])
        line, sample = detector_pixel(self, xd, yd)
        if self.line_times.size:
            l0, s0 = line.copy(), sample.copy()
            for _ in range(max_iter):
                jl, js = self._jitter(line)
                new_l, new_s = l0 + jl, s0 + js
                done = np.all(np.abs(new_l - line) < precision_px) and np.all(np.abs(new_s - sample) < precision_px)
                line, sample = new_l, new_s
                if done:
                    break
        return line.reshape(shape), sample.reshape(shape)


def _poly_no_constant(c, t) -> np.ndarray:
    """sum_j c_j t^(n - j), j = 0..n-1 (highest power first, no constant term)."""
    n = c.size
    return sum(cj * t ** (n - j) for j, cj in enumerate(c)) if n else np.zeros_like(t)
