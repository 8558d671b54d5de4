"""The frame (collinearity) camera as a `Sensor`.

Parameters: the exterior orientation (`factors.frame.EO_PARAMS`: X, Y, Z in
the local frame, metres; omega, phi, kappa, radians), prior mean the support
file's values. IO (shareable by an IO group): `factors.frame.IO_PARAMS`.
Jacobians: `FrameCamera.project_jacobians` (point, EO, IO), analytic.

Default a-priori sigmas (`prior_sigmas(rotation_rad=0.01, position_m=10.0)`):
0.01 rad (0.57 deg) per angle and 10 m per axis, typical of GNSS/IMU-supported
aerial photography before adjustment. IO defaults (`io_prior_sigmas`): each
parameter alone moves a point at the image corner by one pixel (r = half
diagonal, p = pixel size, mm): f p f / r, x0 and y0 p, k1 p / r^3, k2 p / r^5,
k3 p / r^7, p1 and p2 p / r^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..frame import EO_PARAMS, IO_PARAMS, CheiralityError, FrameCamera, UndistortionError
from ..geodesy import LocalFrame
from .base import SensorBase, SensorProjection

__all__ = ["FrameSensor", "DEFAULT_FRAME_EO_SIGMAS"]

DEFAULT_FRAME_EO_SIGMAS = {"rotation_rad": 0.01, "position_m": 10.0}
"""Default a-priori accuracies of a frame camera's EO: 0.01 rad (0.57 deg) per
angle and 10 m per axis, typical of GNSS/IMU-supported aerial photography
before adjustment. Override per image."""

_UNITS = {"m": "m", "rad": "rad"}


@dataclass(frozen=True, eq=False)
class FrameSensor(SensorBase):
    """A `FrameCamera` (defined in ``frame``) with its EO and IO as parameters."""

    kind: ClassVar[str] = "frame"
    OPTIONS: ClassVar[tuple] = ()
    support_suffix: ClassVar[str] = ".camera.json"
    sigma_keywords: ClassVar[dict] = DEFAULT_FRAME_EO_SIGMAS
    param_names: ClassVar[tuple] = EO_PARAMS
    param_units: ClassVar[tuple] = ("m", "m", "m", "rad", "rad", "rad")
    io_names: ClassVar[tuple] = IO_PARAMS

    camera: FrameCamera
    frame: LocalFrame
    params: np.ndarray = None
    io_params: np.ndarray = None

    def __post_init__(self):
        if not isinstance(self.camera, FrameCamera):
            raise TypeError(f"`camera` must be a FrameCamera, got {type(self.camera).__name__}")
        object.__setattr__(self, "params", self.camera.eo_vector() if self.params is None
                           else np.array(self.params, dtype=float).reshape(6))
        object.__setattr__(self, "io_params", self.camera.io.vector() if self.io_params is None
                           else np.array(self.io_params, dtype=float).reshape(len(IO_PARAMS)))

    @classmethod
    def from_model(cls, model, frame, **_):
        return cls(model, frame)

    @classmethod
    def read_support(cls, path):
        from ..support_files import read_camera

        return read_camera(path)

    @property
    def image_box(self) -> tuple:
        io = self.camera.io
        return (-0.5, io.n_cols - 0.5, -0.5, io.n_rows - 0.5)

    @cached_property
    def model(self) -> FrameCamera:
        """The camera at the current EO and IO (built once per sensor: its rotations are reused)."""
        io = self.camera.io.with_vector(self.io_params)
        return FrameCamera(io, self.params[:3], self.params[3:])

    def prior_sigmas(self, **keywords) -> np.ndarray:
        kw = self._keywords(keywords)
        return np.r_[np.full(3, float(kw["position_m"])), np.full(3, float(kw["rotation_rad"]))]

    def _io_sigma_table(self, names):
        io = self.camera.io
        p = io.pixel_size_mm
        r = 0.5 * p * np.hypot(io.n_cols, io.n_rows)
        t = {"f_mm": p * io.f_mm / r, "x0_mm": p, "y0_mm": p, "k1": p / r**3, "k2": p / r**5, "k3": p / r**7,
             "p1": p / r**2, "p2": p / r**2}
        return np.array([t[n] for n in names], dtype=float)

    def _project(self, p, jacobians):
        cam = self.model
        n = p.shape[0]
        status = np.zeros(n, np.int64)
        if cam._compiled_ok:  # one compiled pass; NaN (status 2) behind the camera
            px, Jp, Je, Ji, front = cam._compiled_raw(p, jacobians)
            status[~front] = 2
            if not jacobians:
                return SensorProjection(px[:, 0], px[:, 1], status)
            return SensorProjection(px[:, 0], px[:, 1], status, Jp, Je, Ji)
        # behind the camera: camera z >= 0 (the camera looks along -z)
        front = cam.local2camera(p)[:, 2] < 0
        status[~front] = 2
        col, row = np.full(n, np.nan), np.full(n, np.nan)
        J = (np.full((n, 2, 3), np.nan), np.full((n, 2, 6), np.nan), np.full((n, 2, len(IO_PARAMS)), np.nan))
        ok = np.flatnonzero(front)
        if ok.size:
            try:
                if jacobians:
                    c, r, Jp, Je, Ji = cam.project_jacobians(p[ok])
                    J[0][ok], J[1][ok], J[2][ok] = Jp, Je, Ji
                else:
                    c, r = cam.project(p[ok])
                col[ok], row[ok] = c, r
            except CheiralityError as exc:
                status[ok[exc.indices]] = 2
                return self._project_subset(p, jacobians, status)
            except UndistortionError as exc:  # the observed-to-ideal distortion's Newton solve
                status[ok[exc.indices]] = 3
                return self._project_subset(p, jacobians, status)
        if not jacobians:
            return SensorProjection(col, row, status)
        return SensorProjection(col, row, status, *J)

    def _project_subset(self, p, jacobians, status):
        good = np.flatnonzero(status == 0)
        sub = self._project(p[good], jacobians)
        n = p.shape[0]
        out = [np.full(n, np.nan), np.full(n, np.nan)]
        out[0][good], out[1][good] = sub.col, sub.row
        st = status.copy()
        st[good] = sub.status
        if not jacobians:
            return SensorProjection(out[0], out[1], st)
        Js = []
        for Jsub, k in ((sub.J_point, 3), (sub.J_params, 6), (sub.J_io, len(IO_PARAMS))):
            Jf = np.full((n, 2, k), np.nan)
            Jf[good] = Jsub
            Js.append(Jf)
        return SensorProjection(out[0], out[1], st, *Js)

    def _localize_plane(self, col, row, u_m):
        cam = self.model
        n = col.size
        p = np.full((n, 3), np.nan)
        status = np.zeros(n, np.int64)
        todo = np.arange(n)
        while todo.size:
            try:
                p[todo] = cam.localize(col[todo], row[todo], u_m[todo])
                break
            except CheiralityError as exc:
                status[todo[exc.indices]] = 5
                todo = todo[status[todo] == 0]
            except UndistortionError as exc:
                status[todo[exc.indices]] = 3
                todo = todo[status[todo] == 0]
        return p, status

    def write(self, path) -> Path:
        from ..support_files import write_camera

        write_camera(self.model, path, self.frame)
        return Path(path)
