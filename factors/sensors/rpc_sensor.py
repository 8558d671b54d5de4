"""The RPC with image-space bias compensation as a `Sensor`.

Parameters: the compensation of one form (`factors.compensation`: shift,
shift-drift or affine), pixels, prior mean 0. The ground point goes through
the local frame to (lon, lat, h) (`LocalFrame.enu2geodetic_jacobian`), the
RPC and the compensation (`compensated_project_jacobian`): the model's own
analytic Jacobians, chained.

Default a-priori sigmas (`prior_sigmas(bias_m=None)`): the shift is the
file's ERR_BIAS (else `DEFAULT_BIAS_SIGMA_M`, 10 m) over the ground sample
distance; drift and affine terms a tenth of it
(`factors.compensation.default_compensation_sigmas_px`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..compensation import (
    COMPENSATION_NAMES,
    compensated_project_jacobian,
    compensation_basis,
    compensation_indices,
    default_compensation_sigmas_px,
    fold_compensation,
    full_compensation_vector,
)
from ..geodesy import LocalFrame
from ..rpc import RPCModel
from .base import SensorBase, SensorProjection

__all__ = ["RPCSensor"]


@dataclass(frozen=True, eq=False)
class RPCSensor(SensorBase):
    """An `RPCModel` with a compensation ``form``, bound to a local frame.

    Parameters
    ----------
    rpc : RPCModel
        The a-priori (vendor) model.
    frame : LocalFrame
    form : {"shift", "shift-drift", "affine"}
    params : (k,) array_like, optional
        Compensation values, pixels (default 0).
    domain_margin : float
        Points whose normalised ground coordinates exceed 1 + ``domain_margin``
        in magnitude (beyond the box the RPC was fitted on, in units of its
        scales) are not projected: status 1. The default of one scale admits
        the extrapolation a block needs while points move and refuses the
        far-away mathematical roots a rational polynomial also has.
    """

    kind: ClassVar[str] = "rpc"
    OPTIONS: ClassVar[tuple] = ("form", "domain_margin")
    support_suffix: ClassVar[str] = "_rpc.txt"
    sigma_keywords: ClassVar[dict] = {"bias_m": None}
    io_names: ClassVar[tuple] = ()

    rpc: RPCModel
    frame: LocalFrame
    form: str = "shift"
    params: np.ndarray = None
    io_params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    domain_margin: float = 1.0

    def __post_init__(self):
        self._require_wgs84("an RPC")
        if not isinstance(self.rpc, RPCModel):
            raise TypeError(f"`rpc` must be an RPCModel, got {type(self.rpc).__name__}")
        idx = compensation_indices(self.form)  # ValueError for an unknown form
        p = np.zeros(idx.size) if self.params is None else np.array(self.params, dtype=float).reshape(-1)
        if p.shape != idx.shape:
            raise ValueError(f"`params` of form {self.form!r} must have {idx.size} entries, got {p.size}")
        object.__setattr__(self, "params", p)
        if not (self.domain_margin >= 0):
            raise ValueError(f"`domain_margin` must be >= 0, got {self.domain_margin!r}")

    @classmethod
    def from_model(cls, model, frame, *, form="shift", domain_margin=1.0, **_):
        return cls(model, frame, form, domain_margin=float(domain_margin))

    @classmethod
    def read_support(cls, path):
        from ..rpc_formats import read_rpc

        return read_rpc(path), None

    @classmethod
    def default_frame(cls, model) -> LocalFrame:
        """The frame of an RPC-only block: the RPC's ground offsets."""
        return LocalFrame(model.long_off, model.lat_off, model.height_off)

    @property
    def image_box(self) -> tuple:
        m = self.rpc
        return (m.samp_off - abs(m.samp_scale), m.samp_off + abs(m.samp_scale),
                m.line_off - abs(m.line_scale), m.line_off + abs(m.line_scale))

    @property
    def height_range_m(self) -> tuple:
        m = self.rpc
        return (m.height_off - abs(m.height_scale), m.height_off + abs(m.height_scale))

    @property
    def param_names(self) -> tuple:
        return tuple(COMPENSATION_NAMES[j] for j in compensation_indices(self.form))

    @property
    def param_units(self) -> tuple:
        return ("px",) * len(self.params)

    def prior_sigmas(self, **keywords) -> np.ndarray:
        """(k,) px: ``bias_m`` (None: the file's ERR_BIAS, else 10 m) over the GSD; a tenth for drift/affine."""
        kw = self._keywords(keywords)
        return default_compensation_sigmas_px(self.rpc, self.form, kw["bias_m"])

    def _project(self, p, jacobians):
        lon, lat, h, Jg = self.frame.enu2geodetic_jacobian(p)
        c, r, Jgr, Jp = compensated_project_jacobian(self.rpc, self.params, self.form, lon, lat, h)
        status = np.where(~(np.isfinite(c) & np.isfinite(r)), 3, 0).astype(np.int64)
        status[(status == 0) & ~self.rpc.in_domain(lon, lat, h, margin=self.domain_margin)] = 1
        bad = status != 0
        if bad.any():
            c, r = np.where(bad, np.nan, c), np.where(bad, np.nan, r)
        if not jacobians:
            return SensorProjection(c, r, status)
        Jpt = Jgr @ Jg
        if bad.any():
            Jpt[bad], Jp[bad] = np.nan, np.nan
        return SensorProjection(c, r, status, Jpt, Jp, np.zeros((p.shape[0], 2, 0)))

    def localize(self, col, row, h_m, **_):
        """Image points at ellipsoidal heights to local points; the compensation is undone first
        (three fixed-point steps: it is affine in the normalised pixels and small)."""
        c, r, h = (np.asarray(a, dtype=float).reshape(-1) for a in np.broadcast_arrays(col, row, h_m))
        a = full_compensation_vector(self.params, self.form)
        cc, rr = c.copy(), r.copy()
        for _ in range(3):
            d = compensation_basis(self.rpc, cc, rr) @ a
            cc, rr = c - d[:, 0], r - d[:, 1]
        res = self.rpc.localize(cc, rr, h, full_output=True)
        return self._local_from_geodetic(res.lon_deg, res.lat_deg, h, np.where(np.asarray(res.status) == 0, 0, 3))

    @property
    def model(self):
        """The compensated RPC folded into a plain RPC, or None where that is not exact."""
        return fold_compensation(self.rpc, self.params, self.form)

    def write(self, path) -> Path:
        from ..rpc_formats import write_rpc_txt

        m = self.model
        if m is None:
            raise ValueError(f"the {self.form} compensation {self.params.tolist()} px does not fold exactly into "
                             "the RPC; re-fit it (`estimation.refinement.refit_compensated`)")
        write_rpc_txt(m, path)
        return Path(path)
