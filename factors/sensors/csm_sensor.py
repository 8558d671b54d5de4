"""usgscsm cameras (`factors.csm`: line scanner and frame) as a `Sensor`, on any body.

The camera works in usgscsm's conventions (body-fixed metres, CSM (line, sample) with (0, 0)
the upper-left corner of the image); the sensor converts: ground points are local ENU metres
of a `LocalFrame` on the camera's own ellipsoid (a frame on another body is refused, so a
block cannot mix bodies), pixels are the package's (col, row) = (sample - 0.5, line - 0.5)
with (0, 0) the centre of the top-left pixel.

Parameters
----------
Line scanner: usgscsm's 16 adjustable parameters, in its order and units (metres: angles are
scaled by the flying height or the half swath, rates and accelerations per half image time,
see `factors.csm.linescan`), prior mean the camera's values (zero for an ISD).

Frame: the sensor position (body-fixed X, Y, Z, metres; usgscsm's first three parameters) and
a rotation vector (rad, 3) composed on the right of the camera-to-body rotation (a rotation
of the camera about its own axes); written back as usgscsm's 7 parameters (position and
quaternion x, y, z, w), since a quaternion is not an additive parameter.

Jacobians
---------
Batched central differences inside one vectorised call. The line scanner's projection is an
iterative solve for the image line L with detector-line error e(G, L; p) = 0; its Jacobians
follow by the implicit-function theorem from the partial derivatives at the solved line
(``dL/dq = -(de/dq) / (de/dL)``, ``dsample/dq = ds/dq + ds/dL dL/dq``), each a difference of
one evaluation at fixed time (no re-solve); the parameters act on the interpolated nominal
state, which is computed once. Steps: a hundredth of the ground sample distance (at most 1 m) in the ground point and
in the metre parameters, 0.01
line in L, 1e-6 rad in the frame rotation: within 1e-6 (CTX, LRO NAC; 5e-6 on usgscsm's
16-pixel test cameras) of re-solved differences with other steps at 95 % of the points; the rest straddle a kink of usgscsm's 8-point Lagrange
interpolation, whose window moves at every sample (LRO NAC: every 4.6 lines), up to 2e-3.

Default a-priori sigmas (`prior_sigmas`), with their rationale
-------------------------------------------------------------
Line scanner (keywords; all metres as usgscsm defines the parameters):
``position_m=100`` in-track, cross-track and radial position bias (reconstructed orbits of
Mars and Moon missions: tens to a few hundred metres); ``velocity_m=10`` their drift over half
the image time; ``attitude_m=100`` omega, phi, kappa bias as displacement on the ground (50
urad at 300 km is 15 m; 100 m leaves room for an uncalibrated boresight); ``rate_m=10`` and
``acceleration_m=1`` their change over the image (jitter-free smooth pointing);
``focal_m=0.01`` the focal bias (usgscsm adds it to the focal length in millimetres when
projecting: 10 micrometres, thermal focus changes).
Frame: ``position_m=100``, ``rotation_rad=1e-3`` (0.06 degree, reconstructed pointing).
A usgscsm state's own ``m_covariance`` is not read as the prior (usgscsm fills it with its
defaults, gsd^2, which are no a-priori knowledge); give ``prior_sigmas`` per image to use an
earlier adjustment's sigmas.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..csm import CSMFrame, CSMLineScanner
from ..geodesy import Ellipsoid, LocalFrame
from .base import SensorBase, SensorProjection, parameter_index

__all__ = ["CSMSensor", "LINE_SCAN_PARAMS", "FRAME_CSM_PARAMS", "csm_ellipsoid"]

LINE_SCAN_PARAMS = (
    "it_pos_bias", "ct_pos_bias", "rad_pos_bias", "it_vel_bias", "ct_vel_bias", "rad_vel_bias",
    "omega_bias", "phi_bias", "kappa_bias", "omega_rate", "phi_rate", "kappa_rate",
    "omega_accl", "phi_accl", "kappa_accl", "focal_bias",
)
"""The sensor's names of usgscsm's 16 line-scan parameters (`factors.csm.PARAMETER_NAMES`), m."""

FRAME_CSM_PARAMS = ("x_m", "y_m", "z_m", "rot_x_rad", "rot_y_rad", "rot_z_rad")
"""Frame: body-fixed sensor position (m) and a rotation vector about the camera axes (rad)."""

_KNOWN_BODIES = {(6378137.0, 6356752.314245): "WGS84", (3396190.0, 3376200.0): "Mars",
                 (1737400.0, 1737400.0): "Moon", (289000.0, 229000.0): "Vesta (Dawn FC ISD)"}

_H_LINE = 0.01
_H_ROT_RAD = 1e-6
_CONVERGED_PX = 1e-6  # detector-line error below which the line scanner's solve counts as converged


def csm_ellipsoid(camera) -> Ellipsoid:
    """The body ellipsoid of a usgscsm camera (named when its radii are a known body's)."""
    a, b = float(camera.semi_major_m), float(camera.semi_minor_m)
    name = next((n for (ka, kb), n in _KNOWN_BODIES.items() if abs(ka - a) < 1e-3 and abs(kb - b) < 1e-3), "")
    return Ellipsoid.from_radii(a, b, name or "the camera's body")


@functools.lru_cache(maxsize=64)
def _camera_constants(camera) -> tuple[float, float]:
    """(difference step in metres, forward sign) of a nominal camera, computed once per camera (a
    sensor is rebuilt at every parameter update, its camera is not).

    The step: a hundredth of the ground sample distance at the image centre, at most 1 m
    (usgscsm's test cameras image a 10 m sphere). The sign: that of the camera z of the ground
    the image centre sees. usgscsm takes the surface intersection nearest the sensor on either
    side of the focal plane (its synthetic test cameras look along -z, CTX along +z); a point on
    the other side projects to the same pixel but is behind the sensor (status 2).
    """
    h = float(np.mean(camera.height_range_m))
    lc, sc = camera.n_lines / 2.0, camera.n_samples / 2.0
    a = np.array(camera.image_to_ground_ecef(lc, sc, h), float)
    b = np.array(camera.image_to_ground_ecef(lc + 1.0, sc + 1.0, h), float)
    gsd = np.linalg.norm(b - a) / np.sqrt(2.0)
    step = float(min(1.0, 0.01 * gsd)) if gsd > 0 else 1.0
    if isinstance(camera, CSMLineScanner):
        P, R = camera._sensor(camera.image_time(np.array([lc])))
        cz = np.einsum("nji,nj->ni", R, a[None, :] - P)[0, 2]
    else:
        cz = ((a[None, :] - camera.params[:3]) @ camera._rotation())[0, 2]
    return step, (1.0 if cz >= 0 else -1.0)


def _rotvec_quat(q_xyzw, rotvec):
    """q (x, y, z, w) composed on the right with the rotation vector (rad); sign kept near q."""
    from scipy.spatial.transform import Rotation

    out = (Rotation.from_quat(q_xyzw) * Rotation.from_rotvec(rotvec)).as_quat()
    return -out if np.dot(out, q_xyzw) < 0 else out


@dataclass(frozen=True, eq=False)
class CSMSensor(SensorBase):
    """A usgscsm camera (`CSMLineScanner` or `CSMFrame`) bound to a frame on its body.

    Parameters
    ----------
    camera : CSMLineScanner or CSMFrame
        The a-priori camera (from `factors.read_csm`).
    frame : LocalFrame
        On the camera's ellipsoid (``frame.ellipsoid``), else ValueError naming both bodies.
    params : (k,) array_like, optional
        The ``free`` parameters. Line scanner: of the 16 (default the camera's values); frame:
        of position (m) and rotation vector (rad) (default the camera's position and 0).
    free : sequence of str, optional
        The adjustable parameters (names of `LINE_SCAN_PARAMS` or `FRAME_CSM_PARAMS`), default
        all; the others are held at the camera's values.
    """

    kind: ClassVar[str] = "csm"
    OPTIONS: ClassVar[tuple] = ("free",)
    support_suffix: ClassVar[str] = ".csm_state.json"
    io_names: ClassVar[tuple] = ()
    sigma_keywords: ClassVar[dict] = {"position_m": 100.0, "velocity_m": 10.0, "attitude_m": 100.0, "rate_m": 10.0,
                                      "acceleration_m": 1.0, "focal_m": 0.01, "rotation_rad": 1e-3}
    """Defaults of `prior_sigmas` (module docstring): a line scanner uses all but
    ``rotation_rad``, a frame camera ``position_m`` and ``rotation_rad``."""

    camera: object
    frame: LocalFrame
    params: np.ndarray = None
    io_params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    free: tuple = None

    def __post_init__(self):
        if not isinstance(self.camera, (CSMLineScanner, CSMFrame)):
            raise TypeError(f"`camera` must be a CSMLineScanner or CSMFrame, got {type(self.camera).__name__}")
        if not isinstance(self.frame, LocalFrame):
            raise TypeError(f"`frame` must be a LocalFrame, got {type(self.frame).__name__}")
        body = csm_ellipsoid(self.camera)
        if self.frame.ellipsoid != body:
            raise ValueError(f"the camera is on {body.label()} (a = {body.a_m:.0f} m, b = {body.b_m:.0f} m) but the "
                             f"frame on {self.frame.ellipsoid.label()} (a = {self.frame.ellipsoid.a_m:.0f} m, "
                             f"b = {self.frame.ellipsoid.b_m:.0f} m): one estimation cannot mix bodies")
        names = self._all_names
        idx = parameter_index(names, None if self.free is None else tuple(self.free), "free")
        object.__setattr__(self, "free", tuple(names[i] for i in idx))
        object.__setattr__(self, "_idx", idx)
        full = self.camera.params.copy() if self.is_line_scanner else np.r_[self.camera.params[:3], np.zeros(3)]
        object.__setattr__(self, "_nominal", full)
        if self.params is None:
            p = full[idx].copy()
        else:
            p = np.array(self.params, dtype=float).reshape(-1)
            if p.shape != (idx.size,) or not np.isfinite(p).all():
                raise ValueError(f"`params` of a csm sensor must be {idx.size} finite numbers "
                                 f"({', '.join(self.param_names)}), got {p.tolist()}")
        object.__setattr__(self, "params", p)

    # ------------------------------------------------------------ construction and I/O
    @classmethod
    def from_model(cls, model, frame, *, free=None, **_):
        return cls(model, frame, free=None if free is None else tuple(free))

    @classmethod
    def read_support(cls, path):
        """An ISD or a usgscsm model state (`factors.csm.read_csm`); no frame of its own."""
        from ..csm import read_csm

        try:
            return read_csm(path), None
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: cannot be read ({exc})") from None

    @classmethod
    def default_frame(cls, model) -> LocalFrame:
        """The frame of a CSM-only block: where the image centre's ray meets the body's ellipsoid
        at the middle of the camera's height range."""
        h = float(np.mean(model.height_range_m))
        x, y, z = model.image_to_ground_ecef(model.n_lines / 2.0, model.n_samples / 2.0, h)
        from ..geodesy import ecef2geodetic

        ell = csm_ellipsoid(model)
        lon, lat, hh = ecef2geodetic(np.array([x, y, z], float), ell)
        return LocalFrame(float(lon), float(lat), float(hh), ell)

    @property
    def is_line_scanner(self) -> bool:
        return isinstance(self.camera, CSMLineScanner)

    @property
    def _all_names(self) -> tuple:
        return LINE_SCAN_PARAMS if self.is_line_scanner else FRAME_CSM_PARAMS

    @property
    def param_names(self) -> tuple:
        return self.free

    @property
    def param_units(self) -> tuple:
        units = ("m",) * 16 if self.is_line_scanner else ("m",) * 3 + ("rad",) * 3
        return tuple(units[i] for i in self._idx)

    @property
    def full_params(self) -> np.ndarray:
        """All the camera's parameters (16, or 6 for a frame camera) at the current values."""
        v = self._nominal.copy()
        v[self._idx] = self.params
        return v

    def prior_sigmas(self, **keywords) -> np.ndarray:
        """(k,) default a-priori sigmas (module docstring), in the units of `param_units`."""
        kw = {k: float(v) for k, v in self._keywords(keywords).items()}
        if not self.is_line_scanner:
            s = np.r_[np.full(3, kw["position_m"]), np.full(3, kw["rotation_rad"])]
        else:
            s = np.r_[np.full(3, kw["position_m"]), np.full(3, kw["velocity_m"]), np.full(3, kw["attitude_m"]),
                      np.full(3, kw["rate_m"]), np.full(3, kw["acceleration_m"]), kw["focal_m"]]
        return s[self._idx]

    @property
    def image_box(self) -> tuple:
        c = self.camera
        return (-0.5, c.n_samples - 0.5, -0.5, c.n_lines - 0.5)

    @property
    def height_range_m(self) -> tuple:
        return tuple(float(h) for h in self.camera.height_range_m)

    @cached_property
    def model(self):
        """The usgscsm camera at the current parameters (frame: the rotation vector folded into
        the quaternion)."""
        v = self.full_params
        if self.is_line_scanner:
            return self.camera.with_params(v)
        return self.camera.with_params(np.r_[v[:3], _rotvec_quat(self.camera.params[3:], v[3:])])

    def write(self, path) -> Path:
        """The camera at the current parameters as a usgscsm model state (`factors.csm.write_state`)."""
        from ..csm.state import write_state

        return write_state(self.model, path)

    def write_adjusted(self, path, cov) -> Path:
        """`write` with the covariance of the free parameters ``cov`` (k, k) in the state, in
        usgscsm's parameters (frame: position and quaternion, the rotation vector's covariance
        propagated through d q / d rotvec); the parameters held fixed keep the state's (or
        usgscsm's default) variances, uncorrelated."""
        from ..csm.state import model_state, write_state

        import json

        cov = np.asarray(cov, float)
        k = self._idx.size
        if cov.shape != (k, k):
            raise ValueError(f"`cov` must be ({k}, {k}), got {cov.shape}")
        base = json.loads(model_state(self.model).partition("\n")[2])
        key, n = ("m_covariance", 16) if self.is_line_scanner else ("m_currentParameterCovariance", 7)
        full = np.array(base[key], float).reshape(n, n)
        if self.is_line_scanner:
            T = np.eye(16)[:, self._idx]  # (16, k)
        else:
            v = self.full_params
            T6 = np.eye(6)[:, self._idx]
            J = np.zeros((7, 6))
            J[:3, :3] = np.eye(3)
            for j in range(3):
                d = np.zeros(3)
                d[j] = _H_ROT_RAD
                q1 = _rotvec_quat(self.camera.params[3:], v[3:] + d)
                q0 = _rotvec_quat(self.camera.params[3:], v[3:] - d)
                J[3:, 3 + j] = (q1 - q0) / (2 * _H_ROT_RAD)
            T = J @ T6
        touched = np.any(T != 0, axis=1)
        full[touched, :] = 0.0
        full[:, touched] = 0.0
        full += T @ cov @ T.T
        return write_state(self.model, path, covariance=full)

    # ------------------------------------------------------------ projection
    @property
    def _step_m(self) -> float:
        """The difference step in the ground point and the metre parameters (`_camera_constants`)."""
        return _camera_constants(self.camera)[0]

    @property
    def _forward_sign(self) -> float:
        """+1 or -1: the side of the focal plane the camera sees (`_camera_constants`)."""
        return _camera_constants(self.camera)[1]

    def _project(self, p, jacobians):
        G = self.frame._enu2ecef(p)
        if self.is_line_scanner:
            return self._project_line_scanner(G, jacobians)
        return self._project_frame(G, jacobians)

    def _project_line_scanner(self, G, jacobians):
        cam = self.model
        n = G.shape[0]
        line, sample, e = cam.ground_to_image_ecef(G[:, 0], G[:, 1], G[:, 2], full_output=True)
        t = cam.image_time(line)
        status = np.zeros(n, np.int64)
        status[~(np.isfinite(e) & (np.abs(e) < _CONVERGED_PX))] = 3
        lo_t = max(cam.t0_ephem, cam.t0_quat)
        hi_t = min(cam.t0_ephem + cam.dt_ephem * (cam.positions_m.shape[0] - 1),
                   cam.t0_quat + cam.dt_quat * (cam.quaternions_xyzw.shape[0] - 1))
        margin = max(cam.dt_ephem, cam.dt_quat)
        status[(status == 0) & ~((t >= lo_t - margin) & (t <= hi_t + margin))] = 1
        ok = np.flatnonzero(status == 0)
        Pn, Vn, Rn = cam._nominal(t[ok])
        P, R = cam._adjusted(cam.params, t[ok], Pn, Vn, Rn)
        front = np.einsum("nji,nj->ni", R, G[ok] - P)[:, 2] * self._forward_sign > 0
        status[ok[~front]] = 2
        col, row = np.where(status == 0, sample - 0.5, np.nan), np.where(status == 0, line - 0.5, np.nan)
        if not jacobians:
            return SensorProjection(col, row, status)
        k = 16
        Jp, Jq = np.full((n, 2, 3), np.nan), np.full((n, 2, k), np.nan)
        sel = front
        idx, Gs, ts = ok[sel], G[ok[sel]], t[ok[sel]]
        if idx.size:
            Pn, Vn, Rn, P, R = Pn[sel], Vn[sel], Rn[sel], P[sel], R[sel]
            f15 = cam.params[15]
            m = idx.size
            # d/dL at the solved line (the time enters the interpolated state)
            L = line[idx]
            Ls = np.r_[L + _H_LINE, L - _H_LINE]
            eL, sL = cam._camera_error(np.r_[Gs, Gs], *cam._sensor(cam.image_time(Ls)), f15)
            de_dL, ds_dL = (eL[:m] - eL[m:]) / (2 * _H_LINE), (sL[:m] - sL[m:]) / (2 * _H_LINE)
            # d/d point (ECEF) at fixed time
            steps = np.repeat(np.eye(3) * self._step_m, m, axis=0)
            Gp = np.r_[np.tile(Gs, (3, 1)) + steps, np.tile(Gs, (3, 1)) - steps]
            ep, sp = cam._camera_error(Gp, np.tile(P, (6, 1)), np.tile(R, (6, 1, 1)), f15)
            de_dx = ((ep[:3 * m] - ep[3 * m:]) / (2 * self._step_m)).reshape(3, m).T
            ds_dx = ((sp[:3 * m] - sp[3 * m:]) / (2 * self._step_m)).reshape(3, m).T
            # d/d params at fixed time
            de_dq, ds_dq = np.zeros((m, k)), np.zeros((m, k))
            for j in self._idx:
                out = []
                for sgn in (1.0, -1.0):
                    q = cam.params.copy()
                    q[j] += sgn * self._step_m
                    Pq, Rq = cam._adjusted(q, ts, Pn, Vn, Rn)
                    out.append(cam._camera_error(Gs, Pq, Rq, q[15]))
                de_dq[:, j] = (out[0][0] - out[1][0]) / (2 * self._step_m)
                ds_dq[:, j] = (out[0][1] - out[1][1]) / (2 * self._step_m)
            dL_dx, dL_dq = -de_dx / de_dL[:, None], -de_dq / de_dL[:, None]
            J_ecef = np.stack([ds_dx + ds_dL[:, None] * dL_dx, dL_dx], axis=1)
            Jp[idx] = J_ecef @ self.frame.rotation.T
            Jq[idx] = np.stack([ds_dq + ds_dL[:, None] * dL_dq, dL_dq], axis=1)
        return SensorProjection(col, row, status, Jp, Jq[:, :, self._idx], np.zeros((n, 2, 0)))

    def _frame_pixels(self, cam, G):
        line, sample = cam.ground_to_image_ecef(G[:, 0], G[:, 1], G[:, 2])
        return sample - 0.5, line - 0.5

    def _project_frame(self, G, jacobians):
        cam = self.model
        n = G.shape[0]
        front = ((G - cam.params[:3]) @ cam._rotation()[:, 2]) * self._forward_sign > 0
        status = np.where(front, 0, 2).astype(np.int64)
        col, row = np.full(n, np.nan), np.full(n, np.nan)
        idx = np.flatnonzero(front)
        if idx.size:
            col[idx], row[idx] = self._frame_pixels(cam, G[idx])
            status[idx[~(np.isfinite(col[idx]) & np.isfinite(row[idx]))]] = 3
        ok = status == 0
        col[~ok], row[~ok] = np.nan, np.nan
        if not jacobians:
            return SensorProjection(col, row, status)
        Jp, Jq = np.full((n, 2, 3), np.nan), np.full((n, 2, 6), np.nan)
        idx = np.flatnonzero(ok)
        m = idx.size
        if m:
            # rolling-shutter jitter is constant within an image line (usgscsm takes the rounded
            # line's time): its derivative is zero except at line boundaries, so the Jacobians
            # are those of the jitter-free camera
            cam = dataclasses.replace(cam, line_times=np.zeros(0))
            nominal = dataclasses.replace(self.camera, line_times=np.zeros(0))
            Gs = G[idx]
            steps = np.repeat(np.eye(3) * self._step_m, m, axis=0)
            c, r = self._frame_pixels(cam, np.r_[np.tile(Gs, (3, 1)) + steps, np.tile(Gs, (3, 1)) - steps])
            d = np.stack([c[:3 * m] - c[3 * m:], r[:3 * m] - r[3 * m:]], axis=1) / (2 * self._step_m)  # (3m, 2)
            J_ecef = d.reshape(3, m, 2).transpose(1, 2, 0)
            Jp[idx] = J_ecef @ self.frame.rotation.T
            Jq[idx, :, :3] = -J_ecef  # moving the sensor moves the image as moving the point back
            v = self.full_params
            for j in range(3):
                out = []
                for sgn in (1.0, -1.0):
                    th = v[3:].copy()
                    th[j] += sgn * _H_ROT_RAD
                    q = _rotvec_quat(self.camera.params[3:], th)
                    out.append(self._frame_pixels(nominal.with_params(np.r_[v[:3], q]), Gs))
                Jq[idx, 0, 3 + j] = (out[0][0] - out[1][0]) / (2 * _H_ROT_RAD)
                Jq[idx, 1, 3 + j] = (out[0][1] - out[1][1]) / (2 * _H_ROT_RAD)
        return SensorProjection(col, row, status, Jp, Jq[:, :, self._idx], np.zeros((n, 2, 0)))

    # ------------------------------------------------------------ localisation
    def localize(self, col, row, h_m, *, iterations: int = 3):
        """Image points (col, row) to local points at heights ``h_m`` above the frame's ellipsoid.

        usgscsm intersects the ellipsoid of semi-axes (a + h, b + h); the height passed to it is
        corrected by the difference of the result's geodetic height to ``h_m``, ``iterations``
        times (micrometres after two). Returns (p_enu (N, 3), status (N,)); status 5 where the
        ray misses the surface.
        """
        c, r, h = (np.asarray(a, dtype=float).reshape(-1) for a in np.broadcast_arrays(col, row, h_m))
        cam = self.model
        hc = h.copy()
        away = np.zeros(c.shape, bool)  # a ray that misses the surface at h stays a miss
        for it in range(int(iterations) + 1):
            x, y, z, missed = cam.image_to_ground_ecef(r + 0.5, c + 0.5, hc, full_output=True)
            away |= missed
            p = self.frame._ecef2enu(np.column_stack([x, y, z]))
            if it == iterations:
                break
            _, _, hh = self.frame.enu2geodetic(p)
            hc = np.where(away, hc, hc + (h - hh))
        status = np.where(away | ~np.isfinite(p).all(axis=1), 5, 0).astype(np.int64)
        p[status != 0] = np.nan
        return p, status
