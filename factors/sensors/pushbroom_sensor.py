"""The pushbroom camera with polynomial EO in time as a `Sensor`.

Parameters: every coefficient of the EO polynomials (`PolynomialEO.vector`,
element-major: X, Y, Z in metres, omega, phi, kappa in radians, then power of
time, units m s^-k and rad s^-k), prior mean the support file's values. IO
(shareable by an IO group): `factors.pushbroom.IO_PARAMS`. Jacobians:
`PushbroomCamera.project_jacobians` (implicit function theorem through the
imaging-time solve), analytic, compiled; one call gives every point's status
with the pixels and Jacobians of those imaged.

Default a-priori sigmas (`prior_sigmas(position_m=10.0, angle_rad=1e-4)`):
the k-th power coefficient of each element gets sigma / (duration / 2)^k, so
that each term alone moves its element by sigma at the image ends: 10 m and
1e-4 rad (20 arc seconds), typical of satellite ephemeris and attitude before
adjustment. IO defaults: each parameter alone moves a point at the array end
by one pixel (y = half array length, p = pixel size, mm): f p f / y, y0 p,
x_offset p, curvature p / y^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..geodesy import LocalFrame
from ..pushbroom import IO_PARAMS, PushbroomCamera
from .base import SensorBase, SensorProjection

__all__ = ["PushbroomSensor", "default_pushbroom_eo_sigmas"]

def default_pushbroom_eo_sigmas(order: int = 2, *, position_m: float = 10.0, angle_rad: float = 1e-4,
                                duration_s: float = 1.0) -> np.ndarray:
    """Default a-priori sigmas of the pushbroom EO coefficients, (6 (order + 1),).

    The k-th power coefficient of each element gets sigma / (duration/2)^k, so
    that every term alone moves the element by about ``sigma`` at the ends of
    the image (t = +-duration/2): position 10 m and angles 1e-4 rad (20 arc
    seconds) by default, typical of satellite ephemeris and attitude before
    adjustment. Order: element-major (X, Y, Z, omega, phi, kappa), then power.
    """
    half = 0.5 * float(duration_s)
    if not half > 0:
        raise ValueError(f"`duration_s` must be > 0, got {duration_s}")
    powers = half ** -np.arange(order + 1, dtype=float)
    base = np.array([position_m] * 3 + [angle_rad] * 3, dtype=float)
    return (base[:, None] * powers[None, :]).ravel()


@dataclass(frozen=True, eq=False)
class PushbroomSensor(SensorBase):
    """A `PushbroomCamera` (defined in ``frame``) with its EO coefficients and IO as parameters.

    ``margin_rows``: lines beyond the image's edges where points are still
    imaged (the EO polynomial extrapolated), pixels of row.
    """

    kind: ClassVar[str] = "pushbroom"
    OPTIONS: ClassVar[tuple] = ("margin_rows",)
    support_suffix: ClassVar[str] = ".camera.json"
    sigma_keywords: ClassVar[dict] = {"position_m": 10.0, "angle_rad": 1e-4}
    io_names: ClassVar[tuple] = IO_PARAMS

    camera: PushbroomCamera
    frame: LocalFrame
    params: np.ndarray = None
    io_params: np.ndarray = None
    margin_rows: float = 50.0

    def __post_init__(self):
        if not isinstance(self.camera, PushbroomCamera):
            raise TypeError(f"`camera` must be a PushbroomCamera, got {type(self.camera).__name__}")
        n = self.camera.eo.coeffs.size
        object.__setattr__(self, "params", self.camera.eo.vector() if self.params is None
                           else np.array(self.params, dtype=float).reshape(n))
        object.__setattr__(self, "io_params", self.camera.io.vector() if self.io_params is None
                           else np.array(self.io_params, dtype=float).reshape(len(IO_PARAMS)))
        if not (self.margin_rows >= 0):
            raise ValueError(f"`margin_rows` must be >= 0, got {self.margin_rows!r}")

    @classmethod
    def from_model(cls, model, frame, *, margin_rows=50.0, **_):
        return cls(model, frame, margin_rows=float(margin_rows))

    @classmethod
    def read_support(cls, path):
        from ..support_files import read_camera

        return read_camera(path)

    @property
    def param_names(self) -> tuple:
        return self.camera.eo.parameter_names

    @property
    def param_units(self) -> tuple:
        K = self.camera.eo.n_terms
        return tuple(("m" if e < 3 else "rad") + ("" if k == 0 else f" s^-{k}") for e in range(6) for k in range(K))

    @property
    def image_box(self) -> tuple:
        return (-0.5, self.camera.io.n_cols - 0.5, -0.5, self.camera.n_rows - 0.5)

    @property
    def model(self) -> PushbroomCamera:
        """The camera at the current EO and IO."""
        return self.camera.with_eo_vector(self.params).with_io_vector(self.io_params)

    def prior_sigmas(self, **keywords) -> np.ndarray:
        kw = self._keywords(keywords)
        m = self.camera
        return default_pushbroom_eo_sigmas(m.eo.order, position_m=float(kw["position_m"]),
                                           angle_rad=float(kw["angle_rad"]), duration_s=m.n_rows * m.line_period_s)

    def _io_sigma_table(self, names):
        io = self.camera.io
        p = io.pixel_size_mm
        y = 0.5 * p * io.n_cols
        t = {"f_mm": p * io.f_mm / y, "y0_mm": p, "x_offset_mm": p, "curvature_per_mm": p / y**2}
        return np.array([t[n] for n in names], dtype=float)

    def _project(self, p, jacobians):
        # one compiled solve gives every point's status and, for those imaged, pixels and Jacobians
        # (NaN rows elsewhere), so no second pass by status is needed
        cam = self.model
        if not jacobians:
            pr = cam.project(p, margin_rows=self.margin_rows, full_output=True)
            return SensorProjection(pr.col, pr.row, np.asarray(pr.status, np.int64).reshape(-1))
        r = cam.project_jacobians(p, margin_rows=self.margin_rows, full_output=True)
        return SensorProjection(r.col, r.row, np.asarray(r.status, np.int64).reshape(-1), r.J_point, r.J_eo, r.J_io)

    def _localize_plane(self, col, row, u_m):
        res = self.model.localize(col, row, u_m, full_output=True)
        return np.asarray(res.p_m, float).reshape(-1, 3), np.asarray(res.status, np.int64).reshape(-1)

    def write(self, path) -> Path:
        from ..support_files import write_camera

        write_camera(self.model, path, self.frame)
        return Path(path)
