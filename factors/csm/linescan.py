"""usgscsm's line-scan camera (``USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL``), vectorised.

Conventions are usgscsm's: image coordinates (line, sample) with (0, 0) the upper-left
corner of the upper-left pixel; ground coordinates body-fixed Cartesian metres; heights h
of `CSMLineScanner.image_to_ground_ecef` on the ellipsoid with semi-axes (a + h, b + h), as
usgscsm intersects (not the surface of geodetic height h: on Mars at 1 km they differ by
about 1.5 mm).

The geometry, restated from usgscsm (see ``SOURCES.md`` of the test data):

- time of image line L: ``start_time_k + int_time_k (L - start_line_k + 0.5)`` for the last
  ``line_scan_rate`` row with ``start_line_k <= L`` (the first row if none), relative to
  ``center_ephemeris_time``;
- sensor position and velocity: the ISD samples resampled (`interpolation.hermite_resample`)
  onto a uniform grid of max(n, 25) times and rotated into the body-fixed frame; the
  camera-to-body quaternion: formed at the union of the pointing and body-rotation sample
  times and SLERPed onto a uniform grid of as many times; both read at run time by
  `interpolation.lagrange` (order 8);
- pixel -> focal plane: the detector line is fixed (``starting_detector_line``; the image
  line is time), ``det_sample = sample * summing + starting_detector_sample``, then the 2 x 2
  inverse of ``focal2pixel_lines/samples`` about ``detector_center``; distortion removed;
  camera ray (-x, -y, -f) rotated to the body frame; the intersection with the (a + h, b + h)
  ellipsoid nearest the sensor;
- ground -> image: the image line whose time puts the point on the detector line, by the
  secant method from a projective first guess; the sample from the focal plane at that time.

The 16 adjustable parameters (`PARAMETER_NAMES`, usgscsm's order and units, all "m"):
in-track, cross-track and radial position biases (along the unit vectors i = c x r,
c = (P x V)/|P x V|, r = P/|P| of the nominal orbit), velocity biases (metres per
``half_time`` seconds, applied over the time since the first position sample), omega/phi
bias, rate and acceleration (angle x ``flying_height``, over ``n = (t - t0_quat) /
half_time``), kappa ones (angle x ``half_swath``), and the focal-length bias. usgscsm applies
the focal bias differently in its two directions (image to ground: f (1 - p15/half_swath);
ground to image: f + p15 mm); both are reproduced here, so with p15 != 0 the two
directions are not each other's inverse (as in usgscsm).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .distortion import Distortion
from .interpolation import lagrange
from .optics import detector_pixel, focal_plane, read_optics
from .orientation import read_orientation, read_states
from .quaternions import continuous, qconj, qmatrix, qmul, qslerp

__all__ = ["LINE_SCANNER", "PARAMETER_NAMES", "CSMLineScanner"]

LINE_SCANNER = "USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL"
PARAMETER_NAMES = (
    "IT Pos. Bias", "CT Pos. Bias", "Rad Pos. Bias", "IT Vel. Bias", "CT Vel. Bias", "Rad Vel. Bias",
    "Omega Bias", "Phi Bias", "Kappa Bias", "Omega Rate", "Phi Rate", "Kappa Rate",
    "Omega Accl", "Phi Accl", "Kappa Accl", "Focal Bias",
)
"""usgscsm's names of the 16 line-scan parameters (without its padding blanks); units all m."""


@dataclass(frozen=True, eq=False)
class CSMLineScanner:
    """A usgscsm line-scan camera; build it with `factors.csm.read_csm`.

    Attributes (usgscsm's state, names shortened)
    ----------
    n_lines, n_samples : int
    line_scan_rate : (k, 3) ndarray
        Rows [start line, start time (s, relative to `center_time`), integration time (s)].
    center_time : float
        ``center_ephemeris_time``, ET seconds.
    focal_mm : float
    focal2pixel_lines, focal2pixel_samples : (3,) ndarray
        Pixels per mm: ``line = L0 + L1 x + L2 y`` (x, y mm), and the same for samples.
    detector_center : (2,) ndarray
        (line, sample) of the principal point on the detector, pixels.
    starting_detector : (2,) ndarray
        ``starting_detector_line``, ``starting_detector_sample``.
    summing : (2,) ndarray
        Detector (line, sample) summing.
    distortion : Distortion
    semi_major_m, semi_minor_m : float
        The body's ellipsoid.
    height_range_m : (float, float)
        ``reference_height`` min, max (m).
    t0_ephem, dt_ephem : float
        The position grid: first time (relative to `center_time`) and spacing, seconds.
    positions_m, velocities_mps : (M, 3) ndarray
        Body-fixed, on that grid.
    t0_quat, dt_quat : float
    quaternions_xyzw : (K, 4) ndarray
        Camera-to-body rotations on the quaternion grid, (x, y, z, w) as usgscsm stores them.
    params : (16,) ndarray
        The adjustable parameters (`PARAMETER_NAMES`), usgscsm's units (m).
    gsd_m, flying_height_m, half_swath_m, half_time_s : float
        usgscsm's scale constants of the parameters (computed from the nominal model).
    """

    n_lines: int
    n_samples: int
    line_scan_rate: np.ndarray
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
    t0_ephem: float
    dt_ephem: float
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    t0_quat: float
    dt_quat: float
    quaternions_xyzw: np.ndarray
    params: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(16))
    gsd_m: float = 1.0
    flying_height_m: float = 1000.0
    half_swath_m: float = 1000.0
    half_time_s: float = 10.0
    image_identifier: str = ""
    sensor_name: str = ""
    platform_name: str = ""
    starting_time: float = np.nan  # ET s, the ISD's starting_ephemeris_time (kept for the model state)
    sun_positions_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    sun_velocities_mps: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    state: dict | None = dataclasses.field(default=None, repr=False)  # the usgscsm state read, if any
    _guess: np.ndarray | None = None  # the projective first guess of ground_to_image (14,)

    model_name = LINE_SCANNER
    parameter_names = PARAMETER_NAMES

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_isd(cls, fields) -> CSMLineScanner:
        """The model of an ISD (`factors.csm.isd.IsdFields`), as usgscsm builds it."""
        f = fields
        tc = f.number("center_ephemeris_time")
        rate = f.array("line_scan_rate", (-1, 3))
        if np.any(rate[:, 2] <= 0):
            raise f.error("line_scan_rate", "integration times (third column) must be > 0 s")
        body = read_orientation(f, "body_rotation", constant_needs_frames=False)
        sensor = read_orientation(f, "instrument_pointing", constant_needs_frames=True)
        pt = f.array("instrument_position.ephemeris_times", (-1,))
        if pt.size < 2:
            raise f.error("instrument_position.ephemeris_times", "a line scanner needs at least 2 position samples")
        M = max(pt.size, 25)
        grid = np.linspace(pt[0], pt[-1], M)
        pos, vel = read_states(f, "instrument_position", body, grid)
        sun_p, sun_v = read_states(f, "sun_position", body, grid) if f.has("sun_position") else (np.zeros((0, 3)),) * 2
        # the camera-to-body rotation at the union of the sample times, SLERPed onto a uniform grid
        u = np.union1d(sensor.times, body.times)
        merged = qmul(body.time_dependent(u), qconj(sensor.at(u)))
        if u.size == 1:
            qgrid, t0q, dtq = merged, u[0], 1.0
        else:
            g = np.linspace(u[0], u[-1], u.size)
            k = np.clip(np.searchsorted(u, g, side="right") - 1, 0, u.size - 2)
            s = (g - u[k]) / (u[k + 1] - u[k])
            qgrid = qslerp(merged[k], merged[k + 1], s)
            if body.constant is not None:
                qgrid = qmul(np.broadcast_to(body.constant, qgrid.shape), qgrid)
            t0q, dtq = u[0], (u[-1] - u[0]) / (u.size - 1)
        if u.size == 1 and body.constant is not None:
            qgrid = qmul(body.constant[None, :], qgrid)
        qgrid = continuous(qgrid / np.linalg.norm(qgrid, axis=1, keepdims=True))
        model = cls(
            **read_optics(f), line_scan_rate=rate, center_time=tc,
            t0_ephem=grid[0] - tc, dt_ephem=(grid[-1] - grid[0]) / (M - 1), positions_m=pos, velocities_mps=vel,
            t0_quat=t0q - tc, dt_quat=dtq, quaternions_xyzw=np.roll(qgrid, -1, axis=1),
            sun_positions_m=sun_p, sun_velocities_mps=sun_v,
            starting_time=f.number("starting_ephemeris_time", np.nan) if f.has("starting_ephemeris_time") else np.nan,
        )
        return model._with_scales()

    def _with_scales(self) -> CSMLineScanner:
        """usgscsm's scale constants (gsd, flying height, half swath, half time) and the
        projective first guess, from the nominal model."""
        nom = dataclasses.replace(self, params=np.zeros(16))
        cl, cs = self.n_lines / 2.0, self.n_samples / 2.0
        ref = nom.image_to_ground_ecef(cl, cs, 0.0)
        nxt = nom.image_to_ground_ecef(cl + 1.0, cs + 1.0, 0.0)
        gsd = float(np.sqrt(np.sum((np.array(nxt) - np.array(ref)) ** 2) / 2.0))
        P, _ = nom._nominal_state(nom.image_time(np.array([cl])))
        fh = float(np.linalg.norm(P[0] - np.array(ref).ravel()))
        r = self.line_scan_rate
        half_time = 0.5 * (r[-1, 1] - r[0, 1] + r[-1, 2] * (self.n_lines - r[-1, 0]))
        out = dataclasses.replace(self, gsd_m=gsd, flying_height_m=fh, half_swath_m=gsd * self.n_samples / 2.0,
                                  half_time_s=float(half_time))
        return dataclasses.replace(out, _guess=out._fit_guess())

    def with_params(self, params) -> CSMLineScanner:
        """The same camera with other adjustable parameters ((16,), usgscsm's units)."""
        p = np.asarray(params, float).reshape(16)
        if not np.isfinite(p).all():
            raise ValueError("the 16 parameters must be finite")
        return dataclasses.replace(self, params=p.copy())

    # ------------------------------------------------------------------ geometry
    def image_time(self, line) -> np.ndarray:
        """Time (s, relative to `center_time`) of image lines (continuous, CSM convention)."""
        line = np.asarray(line, float)
        r = self.line_scan_rate
        k = np.clip(np.searchsorted(r[:, 0], line, side="right") - 1, 0, len(r) - 1)
        return r[k, 1] + r[k, 2] * (line - r[k, 0] + 0.5)

    def _nominal_state(self, t):
        P = lagrange(self.positions_m, self.t0_ephem, self.dt_ephem, t)
        V = lagrange(self.velocities_mps, self.t0_ephem, self.dt_ephem, t)
        return P, V

    def _sensor(self, t):
        """Adjusted sensor positions (n, 3) m and camera-to-body matrices C2B . A (n, 3, 3)."""
        return self._adjusted(self.params, t, *self._nominal(t))

    def _nominal(self, t):
        """The unadjusted state at times t (s): positions, velocities (n, 3) and camera-to-body
        matrices (n, 3, 3); what the parameters act on (`_adjusted`)."""
        P, V = self._nominal_state(t)
        q = lagrange(self.quaternions_xyzw, self.t0_quat, self.dt_quat, t)
        return P, V, qmatrix(np.roll(q, 1, axis=1))  # (x, y, z, w) -> [w, x, y, z]

    def _adjusted(self, p, t, P, V, R):
        """Positions and rotations of the nominal state (P, V, R) at times t adjusted by the 16
        parameters ``p``."""
        if np.any(p[:6]):
            r = P / np.linalg.norm(P, axis=1, keepdims=True)
            c = np.cross(P, V)
            c /= np.linalg.norm(c, axis=1, keepdims=True)
            i = np.cross(c, r)
            tau = (t - self.t0_ephem)[:, None]
            d = p[:3] + p[3:6] / self.half_time_s * tau
            P = P + d[:, :1] * i + d[:, 1:2] * c + d[:, 2:3] * r
        if np.any(p[6:15]):
            n = (t - self.t0_quat) / self.half_time_s
            om = (p[6] + p[9] * n + p[12] * n * n) / self.flying_height_m
            ph = (p[7] + p[10] * n + p[13] * n * n) / self.flying_height_m
            ka = (p[8] + p[11] * n + p[14] * n * n) / self.half_swath_m
            R = R @ _attitude(om, ph, ka)
        return P, R

    def image_to_remote_imaging_locus(self, line, sample):
        """The imaging ray of image points, as usgscsm's ``imageToRemoteImagingLocus``.

        Parameters
        ----------
        line, sample : array_like
            CSM image coordinates, pixels; broadcast to shape S.

        Returns
        -------
        point : (*S, 3) ndarray
            The sensor position at the line's time, body-fixed metres.
        direction : (*S, 3) ndarray
            Unit vector from the sensor towards the ground, body-fixed.
        """
        line, sample = np.broadcast_arrays(np.asarray(line, float), np.asarray(sample, float))
        shape = line.shape
        P, look = self._rays(line.ravel(), sample.ravel())
        return P.reshape(shape + (3,)), (-look).reshape(shape + (3,))

    def _rays(self, line, sample):
        """Sensor positions and usgscsm's look vectors (pointing away from the scene), (n, 3)."""
        t = self.image_time(line)
        P, R = self._sensor(t)
        det_sample = sample * self.summing[1] + self.starting_detector[1]
        xd, yd = focal_plane(self, np.full_like(sample, self.starting_detector[0]), det_sample)
        xu, yu = self.distortion.remove(xd, yd)
        f = self.focal_mm * (1.0 - self.params[15] / self.half_swath_m)
        look = np.stack([-xu, -yu, np.full_like(xu, -f)], axis=1)
        look /= np.linalg.norm(look, axis=1, keepdims=True)
        return P, np.einsum("nij,nj->ni", R, look)

    def image_to_ground_ecef(self, line, sample, height_m=0.0, *, full_output: bool = False):
        """Image to body-fixed ground, as usgscsm's ``imageToGround``.

        Parameters
        ----------
        line, sample : array_like
            CSM image coordinates, pixels ((0, 0) the upper-left corner of the image).
        height_m : array_like
            Metres: the ray meets the ellipsoid of semi-axes (a + h, b + h).
        full_output : bool
            Also return a bool array, True where the ray misses that ellipsoid (then, as
            usgscsm, the point of the ray nearest it).

        Returns
        -------
        x, y, z : ndarray
            Body-fixed metres, the broadcast shape of the inputs.
        """
        line, sample, h = np.broadcast_arrays(*(np.asarray(a, float) for a in (line, sample, height_m)))
        shape = line.shape
        P, ell = self._rays(line.ravel(), sample.ravel())
        h = h.ravel()
        G, missed = _intersect(P, ell, self.semi_major_m + h, self.semi_minor_m + h, nearest=True)
        x, y, z = (G[:, k].reshape(shape) for k in range(3))
        return (x, y, z, missed.reshape(shape)) if full_output else (x, y, z)

    def _detector_error(self, G, line):
        """Detector-line error (image lines) and image sample of ground G (n, 3) at image lines."""
        return self._camera_error(G, *self._sensor(self.image_time(line)), self.params[15])

    def _camera_error(self, G, P, R, focal_bias):
        """Detector-line error and sample of ground G seen from positions P with rotations R."""
        c = np.einsum("nji,nj->ni", R, G - P)
        f = self.focal_mm + focal_bias
        xd, yd = self.distortion.apply(f * c[:, 0] / c[:, 2], f * c[:, 1] / c[:, 2])
        e, sample = detector_pixel(self, xd, yd)
        return e, sample

    def ground_to_image_ecef(self, x, y, z, *, precision_px: float = 1e-8, max_iter: int = 50,
                             full_output: bool = False):
        """Body-fixed ground to image, as usgscsm's ``groundToImage``.

        Parameters
        ----------
        x, y, z : array_like
            Body-fixed metres.
        precision_px : float
            The iteration on the image line stops when the point is this close (pixels) to
            the detector line.
        max_iter : int
            Secant steps at most.
        full_output : bool
            Also return the last detector-line error (pixels; NaN where the iteration broke
            down) per point.

        Returns
        -------
        line, sample : ndarray
            CSM image coordinates, pixels.
        """
        x, y, z = np.broadcast_arrays(*(np.asarray(a, float) for a in (x, y, z)))
        shape = x.shape
        G = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
        d0 = self._line_guess(G)
        d1 = d0 + 0.1
        e0 = self._detector_error(G, d0)[0]
        e1 = self._detector_error(G, d1)[0]
        live = np.abs(e1) > precision_px
        for _ in range(max_iter):
            live &= np.isfinite(e1) & (e1 != e0)
            if not live.any():
                break
            idx = np.flatnonzero(live)
            d2 = d1[idx] - e1[idx] * (d1[idx] - d0[idx]) / (e1[idx] - e0[idx])
            d0[idx], e0[idx] = d1[idx], e1[idx]
            d1[idx] = d2
            e1[idx] = self._detector_error(G[idx], d2)[0]
            live[idx] = np.abs(e1[idx]) > precision_px
        e, sample = self._detector_error(G, d1)
        line = d1 + e
        out = (line.reshape(shape), sample.reshape(shape))
        return out + (e.reshape(shape),) if full_output else out

    def _fit_guess(self) -> np.ndarray:
        """usgscsm's projective first guess of the line: line = (c0 + c1 x + c2 y + c3 z) /
        (1 + c4 x + c5 y + c6 z) fitted to 9 image points at two heights (0 and 100 m)."""
        u = np.array([0.0, 0.5, 1.0])
        L, S = np.meshgrid(u * self.n_lines, u * self.n_samples, indexing="ij")
        L, S = np.tile(L.ravel(), 2), np.tile(S.ravel(), 2)
        h = np.repeat([0.0, 100.0], 9)
        X = np.column_stack(self.image_to_ground_ecef(L, S, h))
        s = np.abs(X).max()
        Xn = X / s
        A = np.column_stack([np.ones(len(L)), Xn, -L[:, None] * Xn])
        coef, *_ = np.linalg.lstsq(A, L, rcond=None)
        return np.concatenate([coef, [s]])

    def _line_guess(self, G) -> np.ndarray:
        c, s = self._guess[:7], self._guess[7]
        Xn = G / s
        with np.errstate(divide="ignore", invalid="ignore"):
            line = (c[0] + Xn @ c[1:4]) / (1.0 + Xn @ c[4:7])
        line = np.where(np.isfinite(line), line, self.n_lines / 2.0)
        return np.clip(line, 0.0, float(self.n_lines))


def _attitude(om, ph, ka) -> np.ndarray:
    """(n, 3, 3) Rz(kappa) Ry(phi) Rx(omega), radians."""
    co, so, cp, sp, ck, sk = np.cos(om), np.sin(om), np.cos(ph), np.sin(ph), np.cos(ka), np.sin(ka)
    one, zero = np.ones_like(om), np.zeros_like(om)
    Rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, co, -so], -1), np.stack([zero, so, co], -1)], -2)
    Ry = np.stack([np.stack([cp, zero, sp], -1), np.stack([zero, one, zero], -1), np.stack([-sp, zero, cp], -1)], -2)
    Rz = np.stack([np.stack([ck, -sk, zero], -1), np.stack([sk, ck, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return Rz @ Ry @ Rx


def _intersect(P, ell, a, b, *, nearest: bool):
    """Points where rays P + s ell (n, 3) meet the ellipsoids of semi-axes (a, a, b) ((n,)
    each): the root of smaller |s| (``nearest``) or (-B - sqrt(D)) / 2A; a miss (D < 0) is
    flagged and gets the ray's point nearest the ellipsoid (D taken as 0), as in usgscsm."""
    k = (a / b) ** 2
    A = ell[:, 0] ** 2 + ell[:, 1] ** 2 + k * ell[:, 2] ** 2
    B = 2.0 * (ell[:, 0] * P[:, 0] + ell[:, 1] * P[:, 1] + k * ell[:, 2] * P[:, 2])
    C = P[:, 0] ** 2 + P[:, 1] ** 2 + k * P[:, 2] ** 2 - a * a
    D = B * B - 4.0 * A * C
    missed = D < 0
    sq = np.sqrt(np.where(missed, 0.0, D))
    s1, s2 = (-B - sq) / (2.0 * A), (-B + sq) / (2.0 * A)
    s = np.where(np.abs(s1) <= np.abs(s2), s1, s2) if nearest else s1
    return P + s[:, None] * ell, missed


intersect_ellipsoid = _intersect  # the frame model's too
