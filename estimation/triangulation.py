"""Multi-sensor block triangulation: images of any sensor in one adjustment.

The SOCET SET multi-sensor triangulation of de Venecia et al. (2006): images
of different sensors, each with its own adjustable parameters and their
a-priori sigmas, tied together by common ground points (tie points, ground
control with a 3 x 3 covariance, check points), adjusted in one least-squares
block with blunder detection, and written back as adjusted models.

Every image enters through the sensor interface (`factors.sensors.Sensor`):
the block engine below knows parameters, Jacobians and support files only
through it, so a new sensor kind is a new adapter, not a change here.

The block
---------
`Block` (dataclasses, or a JSON file: `read_block` / `write_block`) lists

=============  ===============================================================
images         `BlockImage`: an id, the sensor kind and its model, the prior
               sigmas of its adjustable parameters, options (``form``,
               ``free``), an optional ``io_group``
sensor kinds   the registered adapters (`factors.sensors.SENSOR_KINDS`):
               ``"rpc"`` (RPC + image-space compensation of ``form``, pixels),
               ``"pushbroom"`` (every coefficient of the polynomial EO),
               ``"frame"`` (EO: X, Y, Z, omega, phi, kappa), ``"ephemeris"``
               (the 23 DigitalGlobe corrections, any subset ``free``),
               ``"orbit"`` (the 26 Keplerian parameters, any subset
               ``free``); or any `Sensor` given as the model
io groups      `IOGroup`: one IO variable (the named free parameters of the
               sensors' ``io_names``) shared by the images of one camera
points         `estimation.refinement.BlockPoints`: tie points (unknown), GCPs
               (lon/lat/h with a 3 x 3 covariance in the point's ENU axes,
               m^2; all zeros = exact, held fixed) and check points
observations   `estimation.refinement.BlockObservations`: (point, image, col,
               row, sigma_px) per measurement
=============  ===============================================================

Default a-priori sigmas: each sensor's ``prior_sigmas`` with its keywords
(`DEFAULT_PRIOR_SIGMAS`; rationale in each adapter's docstring), overridable
per kind with ``Block.sigma_defaults``, per image with
``BlockImage.prior_sigmas`` as a dict of the same keywords or an explicit
array in the sensor's parameter order (``inf`` = no prior on that entry;
``"free"`` = none at all). IO groups: the sensor's ``io_prior_sigmas`` (each
free parameter alone moves a point at the image edge by one pixel).

Variables and estimation
------------------------
Everything is estimated in one local ENU frame (`LocalFrame`, metres): the
block's ``frame`` (the frame of the rigorous cameras' support files; for an
RPC-only block the first RPC's offsets). Ground points are ``gtsam.Point3``;
every image's parameters are one vector of the sensor's ``params``
(absolute values, prior mean the a-priori model's); IO groups are vectors of
the free IO parameters' absolute values. Check points are adjusted as tie
points (their known coordinates are not used) and compared with their known
coordinates afterwards.

The graph is that of the factor factory over the interface (`build_graph`:
`factors.sensor_factors.sensor_factor`, `sensor_prior_factor`,
`gcp_prior_factor`). The default ``solver="batch"`` linearises the same
factors in one vectorised call per image (`Sensor.project_jacobians`) and
solves the linear system with one of two backends: ``"schur"`` (default)
eliminates the 3 x 3 point blocks from the pairs of rays of each point
(`estimation.block_schur`, compiled kernels), solves the reduced camera
system by Cholesky and takes every covariance and redundancy number from
that factorisation, restricted to each point's own images (cost grows as
points x (rays x parameters per image)^2); the parameters then live in
arrays (`estimation.block_state`), not in ``gtsam.Values``. ``"gtsam"`` hands
GTSAM the JacobianFactors (point, image, IO: at most 3 keys) for
elimination and takes covariances from ``gtsam.Marginals``: the cross-check.
``solver="graph"`` linearises the CustomFactor graph itself. All use the
same Gauss-Newton iteration with step halving; they agree to 1e-6 of the
parameters' standard deviations or better (tests on 2,000-point blocks of
every kind). Redundancy numbers always come from the Schur factorisation.

After the adjustment each image's parameters are compared with what the data
alone determine: combinations whose information from the observations is
below that of their prior (`TriangulationResult.prior_dominated`, e.g.
along-track position against pitch for a satellite) are named in the result
and the report, since their estimates are the prior's, not the data's.

Blunders (`estimation.blunders`): a robust loss first (Huber by default)
with a point-wise screening of its solution, then data snooping of the
image observations on plain least squares (see `triangulate`). Tie and
check points left with fewer than two rays are dropped (with their last
observation). GCP coordinates and parameter priors are not tested.

Conventions: lon/lat degrees (WGS84), h metres above the ellipsoid, pixels
(col, row) with (0, 0) the centre of the top-left pixel, residuals =
predicted - measured, point covariances in m^2 in each point's own
east/north/up axes.

References
----------
de Venecia, K. J., Paderes, F. and Walker, A. S. (2006), "Rigorous sensor
modeling and triangulation for OrbView-3", ASPRS annual conference, Reno.
Grodecki, J. and Dial, G. (2003), "Block adjustment of high-resolution
satellite images described by rational polynomials", PE&RS 69(1).
Foerstner, W. and Wrobel, B. (2016), "Photogrammetric Computer Vision",
ch. 4 (estimation, testing) and 15 (bundle adjustment).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from factors import LocalFrame, compensation_indices, enu_rotation, frame_from_dict
from factors.sensors import PROJECTION_STATUS, SENSOR_KINDS, Sensor, make_sensor, partial_sigmas, sensor_class

from .blunders import (
    REJECTION_SCHEMES,
    TESTS,
    ObservationTests,
    RejectedObservation,
    ambiguous_points,
    external_reliability,
    observation_tests,
    robust_cost,
    robust_estimator,
    robust_sqrt_weights,
    select_rejections,
)
from ._block_kernels import accumulate_rays
from .block_schur import ImageRows, ReducedSystem, inv_sym3, ray_pairs
from .block_state import BlockDelta, BlockLayout, BlockState
from .degeneracy import RankDeficiencyError, prior_dominated_directions, undetermined_directions
from .refinement import BlockObservations, BlockPoints, CheckPointStats, point_covariance_problem

__all__ = [
    "SENSORS",
    "BLOCK_FORMAT",
    "DEFAULT_PRIOR_SIGMAS",
    "BlockImage",
    "IOGroup",
    "Block",
    "read_block",
    "write_block",
    "image_prior_sigmas",
    "default_io_sigmas",
    "io_prior_sigmas",
    "BlockKeys",
    "build_graph",
    "ImageAdjustment",
    "IOAdjustment",
    "ObservationRecord",
    "TriangulationResult",
    "triangulate",
    "adjust_block",
]

SENSORS = tuple(SENSOR_KINDS)
"""Sensor kinds of a block image built into the package (`factors.sensors.SENSOR_KINDS`; a kind
registered later with `factors.sensors.register_sensor`, or a `Sensor` object as the model, works too)."""

BLOCK_FORMAT = "sensorgraph-block/2"
"""Value of the ``format`` field of the block files written (``/1`` files are read too)."""

READ_FORMATS = ("sensorgraph-block/1", "sensorgraph-block/2")

TIMING_PHASES = ("setup", "initial_points", "rank_check", "adjustment", "tests", "results")
"""The phases of `triangulate` timed in `TriangulationResult.timings_s`."""

START_GRID_NODES = 17
"""Nodes per axis of the grid of localised pixels from which the starting points of an image
with many rays are interpolated (`_Problem._starts`)."""

DEFAULT_PRIOR_SIGMAS: dict[str, dict[str, float | None]] = {k: dict(c.sigma_keywords) for k, c in SENSOR_KINDS.items()}
"""Keywords (and defaults) of the a-priori sigmas per built-in sensor kind (each sensor's
``sigma_keywords``; see `factors.sensors`). ``rpc``: ``bias_m = None`` means the RPC's ERR_BIAS,
else `refinement.DEFAULT_BIAS_SIGMA_M`."""


# =============================================================== the block
@dataclass(frozen=True)
class BlockImage:
    """One image of a block.

    Parameters
    ----------
    id : str
        Unique within the block.
    sensor : str
        The sensor kind (`factors.sensors.SENSOR_KINDS`: "rpc", "frame",
        "pushbroom", "ephemeris", "orbit", or a registered kind).
    model : model object or Sensor
        The a-priori (vendor) model of that kind (RPCModel, FrameCamera,
        PushbroomCamera, EphemerisModel, OrbitalPushbroom; rigorous cameras in
        the block's frame), or a `factors.sensors.Sensor` already bound to the
        block's frame (used as it is: a kind defined outside the package).
    form : {"shift", "shift-drift", "affine"}
        Sensors with a ``form`` option (RPC): the image-space compensation.
    prior_sigmas : None, "free", dict or (k,) array_like
        None: the sensor's defaults (`Sensor.prior_sigmas`, after
        ``Block.sigma_defaults``); a dict overrides some of its keywords; an
        array gives every sigma in the sensor's parameter order and units
        (``inf`` = no prior on that parameter); ``"free"``: no prior.
    io_group : str, optional
        Sensors with IO parameters: the `IOGroup` whose IO variable this image uses.
    source : str, optional
        File the model was read from (kept by `write_block`).
    free : sequence of str, optional
        Sensors with a ``free`` option (ephemeris, orbit): the adjusted
        parameters (default all).
    """

    id: str
    sensor: str
    model: Any
    form: str = "shift"
    prior_sigmas: Any = None
    io_group: str | None = None
    source: str | None = None
    free: tuple | None = None

    def __post_init__(self):
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"`id` must be a non-empty string, got {self.id!r}")
        if not _SAFE_ID.fullmatch(self.id):
            raise ValueError(f"image id {self.id!r}: the adjusted models are written as <id><suffix>, so an image id "
                             "is a plain file name: letters, digits and . _ - + (no path separator, no leading dot)")
        if isinstance(self.model, Sensor):
            if self.model.kind != self.sensor:
                raise ValueError(f"`sensor` of image {self.id!r} is {self.sensor!r} but its Sensor model is of kind "
                                 f"{self.model.kind!r}")
        elif self.sensor not in SENSOR_KINDS:
            raise ValueError(f"`sensor` of image {self.id!r} must be one of {tuple(SENSOR_KINDS)} (or the model a "
                             f"Sensor), got {self.sensor!r}")
        if self.free is not None:
            free = tuple(self.free)
            if not free:
                raise ValueError(f"`free` of image {self.id!r} is empty: list the parameters to adjust, or leave "
                                 "`free` out for the sensor's defaults")
            if not all(isinstance(n, str) for n in free) or len(set(free)) != len(free):
                raise ValueError(f"`free` of image {self.id!r} must be distinct parameter names, got {list(free)}")
            object.__setattr__(self, "free", free)
        opts = self._class_options()
        if self.free is not None and "free" not in opts:
            raise ValueError(f"`free` of image {self.id!r}: a {self.sensor} image has no `free` option")
        if "form" in opts:
            compensation_indices(self.form)  # ValueError for an unknown form
        ps = self.prior_sigmas
        if isinstance(ps, str):
            if ps != "free":
                raise ValueError(f"`prior_sigmas` of image {self.id!r} must be None, 'free', a dict or an array, "
                                 f"got {ps!r}")
        elif ps is not None and not isinstance(ps, dict):
            a = np.array(ps, dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, "prior_sigmas", a)
        # build the sensor once: TypeError/ValueError for a model of the wrong type
        probe = self.model
        if not isinstance(self.model, Sensor):
            try:
                cls = sensor_class(self.sensor)
                probe = cls.from_model(self.model, _probe_frame(cls, self.model), **self.options())
            except TypeError as exc:
                raise TypeError(f"`model` of {self.sensor} image {self.id!r}: {exc}") from None
        if self.io_group is not None and not probe.io_names:
            raise ValueError(f"`io_group` of image {self.id!r}: a {self.sensor} image has no interior orientation")

    def _class_options(self) -> tuple:
        if isinstance(self.model, Sensor):
            return tuple(getattr(self.model, "OPTIONS", ()))
        return tuple(getattr(SENSOR_KINDS[self.sensor], "OPTIONS", ()))

    def options(self, **extra) -> dict:
        """The sensor options of this image (``form``, ``free``) plus those of ``extra`` the kind accepts."""
        opts = self._class_options()
        out = {}
        if "form" in opts:
            out["form"] = self.form
        if "free" in opts and self.free is not None:
            out["free"] = self.free
        out.update({k: v for k, v in extra.items() if k in opts})
        return out

    def make_sensor(self, frame, **extra):
        """This image's `Sensor` in ``frame`` at its a-priori parameters."""
        if isinstance(self.model, Sensor):
            if self.model.frame != frame:
                raise ValueError(f"the Sensor of image {self.id!r} is bound to {self.model.frame}, not the block's "
                                 f"frame {frame}")
            return self.model
        return make_sensor(self.sensor, self.model, frame, **self.options(**extra))


_PROBE_FRAME = LocalFrame(0.0, 0.0, 0.0)  # only for validating a model's type in BlockImage
_SAFE_ID = re.compile(r"[A-Za-z0-9_+\-][A-Za-z0-9_.+\-]{0,199}")
"""An image id, used as a file name of its adjusted model: no path separator, no leading dot."""


def _probe_frame(cls, model) -> LocalFrame:
    """A frame to validate ``model`` in: the kind's own default frame for it (on the model's
    body: a usgscsm camera of Mars), else a WGS84 one."""
    default = getattr(cls, "default_frame", None)
    if default is not None:
        try:
            return default(model)
        except Exception:  # a model of the wrong type: from_model names it
            pass
    return _PROBE_FRAME


@dataclass(frozen=True)
class IOGroup:
    """An interior orientation shared by several rigorous images of one camera.

    Parameters
    ----------
    name : str
    free : sequence of str
        The adjusted IO parameters, names from `factors.frame.IO_PARAMS` or
        `factors.pushbroom.IO_PARAMS`; the others stay at the images' values.
    prior_sigmas : None, "free", dict or (len(free),) array_like
        None: `default_io_sigmas`; a dict {name: sigma} overrides some; an
        array gives all, in ``free`` order and the parameters' units.
    """

    name: str
    free: tuple
    prior_sigmas: Any = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"`name` of an IO group must be a non-empty string, got {self.name!r}")
        free = tuple(self.free)
        if not free or len(set(free)) != len(free) or not all(isinstance(n, str) for n in free):
            raise ValueError(f"`free` of IO group {self.name!r} must be distinct parameter names, got {free!r}")
        object.__setattr__(self, "free", free)
        ps = self.prior_sigmas
        if isinstance(ps, str) and ps != "free":
            raise ValueError(f"`prior_sigmas` of IO group {self.name!r} must be None, 'free', a dict or an array")
        if ps is not None and not isinstance(ps, (str, dict)):
            a = np.array(ps, dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, "prior_sigmas", a)


@dataclass(frozen=True)
class Block:
    """A multi-sensor block (see the module docstring).

    Parameters
    ----------
    images : sequence of BlockImage
    points : BlockPoints
    observations : BlockObservations
        ``image`` indexes ``images``, ``point`` indexes ``points``.
    io_groups : sequence of IOGroup
    frame : LocalFrame, optional
        The local ENU frame of the rigorous cameras and of the estimation.
        Required when there are rigorous images; default for an RPC-only
        block: the first RPC's ground offsets.
    sigma_defaults : dict, optional
        Per sensor kind, overrides of `DEFAULT_PRIOR_SIGMAS` keywords, e.g.
        ``{"pushbroom": {"position_m": 5.0}}``.

    Raises
    ------
    ValueError, TypeError
        Duplicate ids, unknown IO groups, groups mixing sensors or cameras
        with different IO, unknown free parameters, observation indices out
        of range, a rigorous block without a frame, unknown sigma keywords.
    """

    images: tuple
    points: BlockPoints
    observations: BlockObservations
    io_groups: tuple = ()
    frame: LocalFrame | None = None
    sigma_defaults: dict = field(default_factory=dict)

    def __post_init__(self):
        images = tuple(self.images)
        if not images:
            raise ValueError("`images` must not be empty")
        for im in images:
            if not isinstance(im, BlockImage):
                raise TypeError(f"`images` must hold BlockImage, got {type(im).__name__}")
        ids = [im.id for im in images]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"`images` ids must be unique, repeated: {dup}")
        object.__setattr__(self, "images", images)
        if not isinstance(self.points, BlockPoints):
            raise TypeError(f"`points` must be a BlockPoints, got {type(self.points).__name__}")
        if not isinstance(self.observations, BlockObservations):
            raise TypeError(f"`observations` must be a BlockObservations, got {type(self.observations).__name__}")
        o = self.observations
        if o.image.size and (o.image.min() < 0 or o.image.max() >= len(images)):
            raise ValueError(f"`observations.image` must index the {len(images)} images, got range "
                             f"[{o.image.min()}, {o.image.max()}]")
        n_pts = len(self.points.ids)
        if o.point.size and (o.point.min() < 0 or o.point.max() >= n_pts):
            raise ValueError(f"`observations.point` must index the {n_pts} points, got range "
                             f"[{o.point.min()}, {o.point.max()}]")
        groups = tuple(self.io_groups)
        names = [g.name for g in groups]
        if len(set(names)) != len(names):
            raise ValueError(f"`io_groups` names must be unique, got {names}")
        object.__setattr__(self, "io_groups", groups)
        by_name = {g.name: g for g in groups}
        if self.frame is None:
            cls = None if isinstance(images[0].model, Sensor) else SENSOR_KINDS[images[0].sensor]
            default = getattr(cls, "default_frame", None)
            others = [im.id for im in images if im.sensor != images[0].sensor]
            if default is None or others:
                raise ValueError("`frame` (the local ENU frame of the estimation and of the rigorous cameras) is "
                                 f"required for a block of {sorted({im.sensor for im in images})} images")
            object.__setattr__(self, "frame", default(images[0].model))
        elif not isinstance(self.frame, LocalFrame):
            raise TypeError(f"`frame` must be a LocalFrame, got {type(self.frame).__name__}")
        sensors = []
        for im in images:
            try:
                sensors.append(im.make_sensor(self.frame))
            except ValueError as exc:  # e.g. a camera of another body than the frame's
                raise ValueError(f"image {im.id!r}: {exc}") from None
        for g in groups:
            members = [m for m, im in enumerate(images) if im.io_group == g.name]
            if not members:
                raise ValueError(f"IO group {g.name!r} has no images")
            kinds = {images[m].sensor for m in members}
            if len(kinds) != 1:
                raise ValueError(f"IO group {g.name!r} mixes sensors {sorted(kinds)}")
            kind = kinds.pop()
            names = sensors[members[0]].io_names
            bad = [n for n in g.free if n not in names]
            if bad:
                raise ValueError(f"`free` of IO group {g.name!r} has unknown {kind} IO parameters {bad}; "
                                 f"choose from {names}")
            if any(not np.array_equal(sensors[m].io_params, sensors[members[0]].io_params) for m in members[1:]):
                raise ValueError(f"IO group {g.name!r}: its images must share one interior orientation "
                                 f"(the IO of {[images[m].id for m in members]} differs)")
        for im, sn in zip(images, sensors):
            if im.io_group is not None:
                if not sn.io_names:
                    raise ValueError(f"`io_group` of image {im.id!r}: a {im.sensor} image has no interior "
                                     "orientation to share")
                if im.io_group not in by_name:
                    raise ValueError(f"`io_group` {im.io_group!r} of image {im.id!r} is not among `io_groups` "
                                     f"{[g.name for g in groups]}")
        sd = dict(self.sigma_defaults or {})
        kw_of = {im.sensor: dict(sn.sigma_keywords) for im, sn in zip(images, sensors)}
        for kind, kw in sd.items():
            known = kw_of.get(kind, DEFAULT_PRIOR_SIGMAS.get(kind))
            if known is None or not isinstance(kw, dict):
                raise ValueError(f"`sigma_defaults` must map sensor kinds {tuple(SENSOR_KINDS)} to dicts, got "
                                 f"{kind!r}: {kw!r}")
            bad = sorted(set(kw) - set(known))
            if bad:
                raise ValueError(f"`sigma_defaults[{kind!r}]` has unknown keywords {bad}; expected {sorted(known)}")
        object.__setattr__(self, "sigma_defaults", sd)
        object.__setattr__(self, "_sensors", tuple(sensors))

    @property
    def sensors(self) -> tuple:
        """The images' `Sensor` objects in ``frame`` at their a-priori parameters."""
        return self._sensors

    def image_index(self, image_id: str) -> int:
        """Index of the image with id ``image_id`` (ValueError if absent)."""
        for i, im in enumerate(self.images):
            if im.id == image_id:
                return i
        raise ValueError(f"`image_id` {image_id!r} is not in the block")


# ------------------------------------------------------------------ sigmas
def _positive(a, n, what):
    s = np.array(a, dtype=float).reshape(-1) if np.ndim(a) else np.full(n, float(a))
    if s.shape != (n,):
        raise ValueError(f"{what} must have {n} entries, got {s.size}")
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"{what} must be positive and finite, got {s.tolist()}")
    return s


def image_prior_sigmas(block: Block, i: int) -> np.ndarray | None:
    """The a-priori sigmas of image ``i``'s adjustable parameters, in its sensor's order; None if free.

    Order and units: the sensor's ``param_names`` / ``param_units``
    (`factors.sensors`); ``inf`` entries have no prior.

    Raises
    ------
    ValueError
        An explicit array of the wrong length or not positive, an unknown
        keyword.
    """
    im = block.images[i]
    sn = block.sensors[i]
    spec = im.prior_sigmas
    what = f"`prior_sigmas` of image {im.id!r}"
    if isinstance(spec, str):
        return None
    if spec is not None and not isinstance(spec, dict):
        return partial_sigmas(sn.param_names, spec, what)
    kw = dict(block.sigma_defaults.get(im.sensor, {}))
    kw.update(spec or {})
    bad = sorted(set(kw) - set(sn.sigma_keywords))
    if bad:
        raise ValueError(f"{what} has unknown keywords {bad}; expected {sorted(sn.sigma_keywords)}")
    s = partial_sigmas(sn.param_names, sn.prior_sigmas(**kw), what)
    return None if np.all(np.isinf(s)) else s


def default_io_sigmas(camera, free) -> np.ndarray:
    """Default a-priori sigmas of free IO parameters: each alone moves a point by one pixel at the edge.

    Parameters
    ----------
    camera : FrameCamera, PushbroomCamera or Sensor
    free : sequence of str
        IO parameter names of the camera's kind.

    Returns
    -------
    (len(free),) ndarray
        The sensor's ``io_prior_sigmas`` (`factors.sensors.FrameSensor`,
        `factors.sensors.PushbroomSensor`: formulas in their docstrings).
    """
    if isinstance(camera, Sensor):
        sn = camera
    else:
        sn = next((c.from_model(camera, _PROBE_FRAME) for c in SENSOR_KINDS.values()
                   if c.io_names and _accepts(c, camera)), None)
        if sn is None:
            raise TypeError(f"`camera` must be a model with interior orientation, got {type(camera).__name__}")
    return sn.io_prior_sigmas(tuple(free))


def _accepts(cls, model) -> bool:
    try:
        cls.from_model(model, _PROBE_FRAME)
        return True
    except (TypeError, ValueError):
        return False


def io_prior_sigmas(block: Block, name: str) -> np.ndarray | None:
    """The a-priori sigmas of IO group ``name`` in its ``free`` order; None if free."""
    g = next((g for g in block.io_groups if g.name == name), None)
    if g is None:
        raise ValueError(f"`name` {name!r} is not an IO group of the block")
    spec = g.prior_sigmas
    what = f"`prior_sigmas` of IO group {name!r}"
    if isinstance(spec, str):
        return None
    if spec is not None and not isinstance(spec, dict):
        return _positive(spec, len(g.free), what)
    sn = next(block.sensors[m] for m, im in enumerate(block.images) if im.io_group == name)
    s = np.array(sn.io_prior_sigmas(g.free), dtype=float)
    for k, v in (spec or {}).items():
        if k not in g.free:
            raise ValueError(f"{what} names {k!r}, which is not among its free parameters {g.free}")
        s[g.free.index(k)] = v
    return _positive(s, len(g.free), what)


# =============================================================== JSON files
def _finite_float(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ValueError(f"{what} must be a finite number, got {v!r}")
    return float(v)


_BLOCK_KEYS = {  # the fields a block file's entries may have: any other is a typo, refused by name
    "top": {"format", "frame", "sigma_defaults", "io_groups", "images", "points", "observations", "vertical_datum"},
    "image": {"id", "sensor", "model", "form", "free", "prior_sigmas", "io_group"},
    "point": {"id", "role", "lon_deg", "lat_deg", "h_m", "cov_enu_m2", "sigmas_enu_m", "vertical_datum"},
    "observation": {"point", "image", "col_px", "row_px", "sigma_px"},
}


def _known_keys(e, kind, where):
    """Refuse fields a block entry of ``kind`` does not have (a typo would be ignored silently)."""
    if isinstance(e, dict):
        extra = sorted(set(e) - _BLOCK_KEYS[kind])
        if extra:
            what = "block file" if kind == "top" else kind
            raise ValueError(f"{where}: unknown field(s) {', '.join(map(repr, extra))}; a {what} has "
                             f"{', '.join(sorted(_BLOCK_KEYS[kind]))}")


def _text(v, what) -> str:
    """An id of a block file: a non-empty string (a number or null would be turned into one silently)."""
    if not isinstance(v, str) or not v:
        raise ValueError(f"{what} must be a non-empty string (an id), got {json.dumps(v)}")
    return v


def _need(d, key, where):
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(d).__name__}")
    if key not in d:
        raise ValueError(f"{where} lacks the field `{key}`")
    return d[key]


def _sigmas_to_json(s):
    if s is None or isinstance(s, str):
        return s
    if isinstance(s, dict):
        return {k: (None if v is None else float(v)) for k, v in s.items()}
    return [float(x) for x in np.asarray(s).ravel()]


def read_block(path, *, default_sigma_px: float = 1.0) -> Block:
    """Read a block file (JSON).

    Layout (``"format": "sensorgraph-block/2"``, or ``/1``, which has no
    ephemeris/orbit images nor ``free``; model paths relative to the block
    file)::

        {"format": "sensorgraph-block/2",
         "frame": {"lon_deg": -104.99, "lat_deg": 39.74, "h_m": 1600.0},
         "sigma_defaults": {"pushbroom": {"position_m": 10.0}},
         "io_groups": [{"name": "rc30", "free": ["f_mm", "x0_mm", "y0_mm"],
                        "prior_sigmas": null}],
         "images": [
           {"id": "ik_fwd", "sensor": "rpc", "model": "ik_fwd_rpc.txt", "form": "shift"},
           {"id": "sat2_a", "sensor": "pushbroom", "model": "sat2_a.camera.json",
            "prior_sigmas": {"position_m": 5.0, "angle_rad": 5e-5}},
           {"id": "air_1", "sensor": "frame", "model": "air_1.camera.json",
            "io_group": "rc30"},
           {"id": "wv1", "sensor": "ephemeris", "model": "wv1.XML",
            "free": ["X_m", "Y_m", "Z_m", "omega_rad", "phi_rad", "kappa_rad"],
            "prior_sigmas": {"position_m": 2.0}},
           {"id": "spot", "sensor": "orbit", "model": "spot.orbit.json",
            "free": ["dx0_m", "dy0_m", "roll0_rad", "pitch0_rad"]}],
         "points": [
           {"id": "t1", "role": "tie"},
           {"id": "g1", "role": "gcp", "lon_deg": -104.99, "lat_deg": 39.74,
            "h_m": 1612.3, "cov_enu_m2": [[0.09, 0, 0], [0, 0.09, 0], [0, 0, 0.16]]},
           {"id": "g2", "role": "gcp", "lon_deg": ..., "sigmas_enu_m": [0.3, 0.3, 0.4]},
           {"id": "c1", "role": "check", "lon_deg": ..., "lat_deg": ..., "h_m": ...}],
         "observations": [
           {"point": "t1", "image": "ik_fwd", "col_px": 812.25, "row_px": 455.5,
            "sigma_px": 0.5}]}

    A GCP without ``cov_enu_m2`` or ``sigmas_enu_m`` is exact (held fixed).
    Heights ``h_m`` are above the WGS84 ellipsoid unless the file declares
    ``"vertical_datum": "egm96"`` (top level, or per point to override it):
    those are converted on reading (h = H + N, `factors.geoid`); written
    block files hold ellipsoidal heights.
    ``prior_sigmas``: null (defaults), "free", an object of keywords or a list.
    ``frame`` may be omitted when the rigorous support files carry it (all
    must agree) or the block holds only RPC images.
    An observation without ``sigma_px`` gets ``default_sigma_px`` (pixels).

    Raises
    ------
    ValueError
        Not JSON, wrong format, missing fields, unknown ids, frames that
        disagree, and the validation errors of `Block`.
    OSError
        A file cannot be read.
    """

    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8-sig"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not JSON ({exc})") from None
    where = p.name
    fmt = _need(d, "format", where)
    _known_keys(d, "top", where)
    if fmt not in READ_FORMATS:
        raise ValueError(f"{where}: `format` must be one of {READ_FORMATS}, got {fmt!r}")
    frame = None
    if d.get("frame") is not None:
        try:
            frame = frame_from_dict(d["frame"], "frame")
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    images, image_entry = [], {}
    for n, e in enumerate(_need(d, "images", where)):
        w = f"{where}: images[{n}]"
        _known_keys(e, "image", w)
        iid = _text(_need(e, "id", w), f"{w}: `id`")
        if iid in image_entry:
            raise ValueError(f"{w}: image id {iid!r} is given twice (also images[{image_entry[iid]}])")
        image_entry[iid] = n
        sensor = _need(e, "sensor", w)
        src = _need(e, "model", w)
        if not isinstance(src, str):
            raise ValueError(f"{w}: `model` must be a file path, got {src!r}")
        mp = Path(src) if os.path.isabs(src) else p.parent / src
        if sensor not in SENSOR_KINDS:
            raise ValueError(f"{w}: `sensor` must be one of {tuple(SENSOR_KINDS)}, got {sensor!r}")
        cls = SENSOR_KINDS[sensor]
        for opt in ("form", "free"):
            if opt in e and opt not in getattr(cls, "OPTIONS", ()):
                raise ValueError(f"{w}: a {sensor} image takes no `{opt}`")
        if not mp.is_file():
            raise ValueError(f"{w}: `model` {src!r}: no such file ({mp})")
        try:
            model, cam_frame = cls.read_support(mp)
        except ValueError as exc:
            raise ValueError(f"{w}: `model` {src!r}: {exc}") from None
        if cam_frame is not None:
            if frame is None:
                frame = cam_frame
            elif cam_frame != frame:
                def _fr(f):
                    return (f"lon {f.lon_deg:.9g} deg, lat {f.lat_deg:.9g} deg, h {f.h_m:.6g} m"
                            + ("" if f.ellipsoid.is_wgs84 else f" on {f.ellipsoid.label()}"))
                raise ValueError(f"{w}: the support file's frame ({_fr(cam_frame)}) differs from the block's "
                                 f"({_fr(frame)}): one block, one local frame")
        free = e.get("free")
        if free is not None and (not isinstance(free, list) or not all(isinstance(n, str) for n in free)):
            raise ValueError(f"{w}: `free` must be a list of parameter names, got {free!r}")
        try:
            images.append(BlockImage(id=str(_need(e, "id", w)), sensor=sensor, model=model,
                                     form=e.get("form", "shift"), prior_sigmas=e.get("prior_sigmas"),
                                     io_group=e.get("io_group"), source=str(mp),
                                     free=None if free is None else tuple(free)))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{w}: {exc}") from None
    _distinct_model_files(images, where)
    groups = [IOGroup(name=_need(g, "name", f"{where}: io_groups[{n}]"), free=_need(g, "free", f"{where}: io_groups[{n}]"),
                      prior_sigmas=g.get("prior_sigmas")) for n, g in enumerate(d.get("io_groups") or [])]
    pts = _need(d, "points", where)
    # Vertical datum of the points' h_m: "vertical_datum" at the top level ("ellipsoid",
    # the default, or "egm96": above the EGM96 geoid), overridden per point by the same
    # key. EGM96 heights become ellipsoidal (h = H + N) right after this loop.
    from factors.geoid import VERTICAL_DATUMS, to_ellipsoidal

    def datum_of(e, default, w):
        v = e.get("vertical_datum", default)
        if not isinstance(v, str) or v.strip().lower() not in VERTICAL_DATUMS:
            raise ValueError(f"{w}: `vertical_datum` must be one of {VERTICAL_DATUMS}, got {v!r}")
        return v.strip().lower()

    block_datum = datum_of(d, "ellipsoid", where)
    ids, ll, role, cov, egm96 = [], [], [], [], []
    for n, e in enumerate(pts):
        w = f"{where}: points[{n}]"
        _known_keys(e, "point", w)
        ids.append(_text(_need(e, "id", w), f"{w}: `id`"))
        r = e.get("role", "tie")
        role.append(r)
        if r == "tie" and "lon_deg" not in e:
            ll.append((np.nan, np.nan, np.nan))
        else:
            lon, lat, h = (_finite_float(_need(e, k, w), f"{w}: `{k}`") for k in ("lon_deg", "lat_deg", "h_m"))
            if not (-180.0 <= lon <= 360.0 and -90.0 <= lat <= 90.0 and -12_000.0 <= h <= 12_000.0):
                raise ValueError(f"{w}: point {ids[-1]!r}: lon_deg {lon:g}, lat_deg {lat:g}, h_m {h:g} is not a place "
                                 "on the Earth's surface (longitude -180..360, latitude -90..90 degrees, height "
                                 "-12..12 km)")
            ll.append((lon, lat, h))
        egm96.append(datum_of(e, block_datum, w) == "egm96" and "lon_deg" in e)
        C = np.zeros((3, 3))
        if "cov_enu_m2" in e:
            try:
                C = np.array(e["cov_enu_m2"], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"{w}: `cov_enu_m2` must be a 3 x 3 array of numbers (m^2), "
                                 f"got {e['cov_enu_m2']!r}") from None
            if C.shape != (3, 3):
                raise ValueError(f"{w}: `cov_enu_m2` must be 3 x 3, got shape {C.shape}")
        elif "sigmas_enu_m" in e:
            s = np.array(e["sigmas_enu_m"], dtype=float)
            if s.shape != (3,) or not np.all(s > 0):
                raise ValueError(f"{w}: `sigmas_enu_m` must be 3 positive metres, got {e['sigmas_enu_m']!r}")
            C = np.diag(s**2)
        cov.append(C)
    first = {}
    for n, pid in enumerate(ids):
        if pid in first:
            raise ValueError(f"{where}: points[{n}]: id {pid!r} is given twice (also points[{first[pid]}])")
        first[pid] = n
    cov = np.array(cov).reshape(-1, 3, 3)
    problem = point_covariance_problem(ids, role, cov)
    if problem:
        raise ValueError(f"{where}: points[{problem[0]}]: {problem[1]}")
    ll = np.array(ll, dtype=float).reshape(-1, 3)
    sel = np.array(egm96, dtype=bool)
    if sel.any():
        body = frame.ellipsoid if frame is not None else _probe_frame(SENSOR_KINDS[images[0].sensor],
                                                                      images[0].model).ellipsoid
        if not body.is_wgs84:
            first = ids[int(np.flatnonzero(sel)[0])]
            raise ValueError(f"{where}: point {first!r}: egm96 heights are the Earth's geoid, but the block is on "
                             f"{body.label()}: give heights above its ellipsoid")
        try:
            ll[sel, 2] = to_ellipsoidal(ll[sel, 0], ll[sel, 1], ll[sel, 2], "egm96")
        except ValueError as exc:
            raise ValueError(f"{where}: points with egm96 heights: {exc}") from None
    points = BlockPoints(tuple(ids), ll[:, 0], ll[:, 1], ll[:, 2], np.array(role, dtype=object), cov)
    pidx = {k: i for i, k in enumerate(ids)}
    iidx = {im.id: i for i, im in enumerate(images)}
    rows, seen = [], {}
    for n, e in enumerate(_need(d, "observations", where)):
        w = f"{where}: observations[{n}]"
        _known_keys(e, "observation", w)
        pt, im = _text(_need(e, "point", w), f"{w}: `point`"), _text(_need(e, "image", w), f"{w}: `image`")
        if pt not in pidx:
            raise ValueError(f"{w}: `point` {pt!r} is not among the points")
        if im not in iidx:
            raise ValueError(f"{w}: `image` {im!r} is not among the images")
        if (pt, im) in seen:
            raise ValueError(f"{w}: point {pt!r} is measured twice in image {im!r} "
                             f"(also observations[{seen[pt, im]}])")
        seen[pt, im] = n
        sig = _finite_float(e.get("sigma_px", default_sigma_px), f"{w}: `sigma_px`")
        if not 1e-6 <= sig <= 1e6:  # beyond: a typo (1e-9 px made the block look undetermined)
            raise ValueError(f"{w}: `sigma_px` must be a number of pixels in 1e-06..1e+06, got {e.get('sigma_px')!r}")
        rows.append((pidx[pt], iidx[im], _finite_float(_need(e, "col_px", w), f"{w}: `col_px`"),
                     _finite_float(_need(e, "row_px", w), f"{w}: `row_px`"), sig))
    cols = list(zip(*rows)) if rows else [[], [], [], [], []]
    obs = BlockObservations(np.array(cols[0], int), np.array(cols[1], int), np.array(cols[2], float),
                            np.array(cols[3], float), np.array(cols[4], float))
    block = Block(tuple(images), points, obs, tuple(groups), frame, d.get("sigma_defaults") or {})
    _check_pixels_in_images(block, where)
    return block


def _distinct_model_files(images, where) -> None:
    """Refuse two images of a block whose model files are the same file or identical copies: one
    model for two images makes their rays coincide (a copy under another name, or a path typed twice)."""
    import hashlib

    seen = {}
    for im in images:
        if not im.source:
            continue
        try:
            key = hashlib.sha256(Path(im.source).read_bytes()).hexdigest()
        except OSError:
            continue
        if key in seen:
            raise ValueError(f"{where}: images {seen[key][0]!r} and {im.id!r} have the same model "
                             f"({seen[key][1]} and {im.source} are identical): each image needs its own")
        seen[key] = (im.id, im.source)


def _check_pixels_in_images(block, where, margin: float = 0.5) -> None:
    """Refuse a measurement farther outside its image than ``margin`` times the image's size: a
    wrong image id, pixel convention or typo (it would otherwise fail the image's adjustment)."""
    o = block.observations
    for m, sn in enumerate(block.sensors):
        c0, c1, r0, r1 = sn.image_box
        w, h = c1 - c0, r1 - r0
        sel = np.flatnonzero(o.image == m)
        bad = sel[(o.col[sel] < c0 - margin * w) | (o.col[sel] > c1 + margin * w)
                  | (o.row[sel] < r0 - margin * h) | (o.row[sel] > r1 + margin * h)]
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"{where}: observations[{k}]: point {block.points.ids[o.point[k]]!r} in image "
                             f"{block.images[m].id!r}: col {o.col[k]:.6g}, row {o.row[k]:.6g} px is outside the image "
                             f"(col {c0:g}..{c1:g}, row {r0:g}..{r1:g}); {bad.size} measurement(s) like it")


def write_block(block: Block, path) -> list[Path]:
    """Write a block file (JSON, layout of `read_block`) and the model files it needs.

    Images whose ``source`` file exists are referenced there (relative to the
    block file when below its folder); the others get their model written
    beside the block file: ``<id>_rpc.txt`` (`factors.write_rpc_txt`, exact;
    an RPC's approximate inverse is not carried) or ``<id>.camera.json``
    (`factors.support_files.write_camera`, exact, with the block's frame).
    Numbers are written as ``repr(float)``: reading the file back gives the
    block bit for bit.

    Returns
    -------
    list of Path
        The files written (the block file last).
    """

    p = Path(path)
    written = []
    imgs = []
    for im in block.images:
        src = Path(im.source) if im.source else None
        if src is None or not src.is_file():
            sn = block.sensors[block.image_index(im.id)]
            src = sn.write(p.parent / f"{im.id}{sn.support_suffix}")
            written.append(src)
        try:
            ref = str(src.resolve().relative_to(p.parent.resolve()))
        except ValueError:
            ref = str(src.resolve())
        e = {"id": im.id, "sensor": im.sensor, "model": ref}
        e.update({k: (list(v) if isinstance(v, tuple) else v) for k, v in im.options().items()})
        if im.prior_sigmas is not None:
            e["prior_sigmas"] = _sigmas_to_json(im.prior_sigmas)
        if im.io_group is not None:
            e["io_group"] = im.io_group
        imgs.append(e)
    pts = []
    P = block.points
    for i, pid in enumerate(P.ids):
        e = {"id": pid, "role": str(P.role[i])}
        if P.role[i] != "tie" or np.isfinite(P.lon_deg[i]):
            e.update(lon_deg=float(P.lon_deg[i]), lat_deg=float(P.lat_deg[i]), h_m=float(P.h_m[i]))
        if P.role[i] == "gcp" and np.any(P.cov_enu_m2[i] != 0):
            e["cov_enu_m2"] = [[float(x) for x in row] for row in P.cov_enu_m2[i]]
        pts.append(e)
    O = block.observations
    obs = [{"point": P.ids[pi], "image": block.images[ii].id, "col_px": float(c), "row_px": float(r),
            "sigma_px": float(s)} for pi, ii, c, r, s in zip(O.point, O.image, O.col, O.row, O.sigma_px)]
    d = {"format": BLOCK_FORMAT,
         "frame": block.frame.to_dict(),
         "sigma_defaults": {k: _sigmas_to_json(v) for k, v in block.sigma_defaults.items()},
         "io_groups": [{"name": g.name, "free": list(g.free), "prior_sigmas": _sigmas_to_json(g.prior_sigmas)}
                       for g in block.io_groups],
         "images": imgs, "points": pts, "observations": obs}
    p.write_text(json.dumps(d, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    written.append(p)
    return written


# =============================================================== the problem
@dataclass(frozen=True)
class BlockKeys:
    """GTSAM keys of a block's variables.

    Attributes
    ----------
    images : tuple of int
        Per image: compensation / EO-correction vector, or Pose3.
    io_groups : dict
        Group name -> key of its IO vector.
    points : tuple
        Per point: key of its Point3, or None for an exact GCP (held fixed).
    """

    images: tuple
    io_groups: dict
    points: tuple


def _skew(v):
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


class _ProjectionFailure(ValueError):
    def __init__(self, message, obs):
        super().__init__(message)
        self.obs = np.asarray(obs, int)


class _Problem:
    """The block's variables, priors and batch linearisation (internal)."""

    def __init__(self, block: Block, margin_rows: float, backend: str = "gtsam"):
        self.backend = backend
        self.block = block
        self.frame = block.frame
        self.margin_rows = float(margin_rows)
        o = block.observations
        self.obs = o
        self.meas = np.column_stack([o.col, o.row])
        self.sigma = o.sigma_px.astype(float)
        self.n_obs = o.point.size
        self.images = block.images
        M = len(self.images)
        # every image through the sensor interface, at its a-priori parameters
        self.sensors = [im.make_sensor(block.frame, margin_rows=self.margin_rows) for im in self.images]
        self.nominal = [np.array(sn.params, dtype=float) for sn in self.sensors]
        self.image_keys = tuple(gtsam.symbol("i", m) for m in range(M))
        self.group_names = tuple(g.name for g in block.io_groups)
        self.group_keys = {g: gtsam.symbol("k", j) for j, g in enumerate(self.group_names)}
        self.group_of = [None if im.io_group is None else self.group_names.index(im.io_group) for im in self.images]
        self.group_free = []
        self.group_nominal = []
        for g in block.io_groups:
            sn = next(self.sensors[m] for m, im in enumerate(self.images) if im.io_group == g.name)
            idx = np.array([sn.io_names.index(n) for n in g.free], int)
            self.group_free.append(idx)
            self.group_nominal.append(np.array(sn.io_params, dtype=float)[idx])
        self.image_dims = [sn.params.size for sn in self.sensors]
        self.group_dims = [len(g.free) for g in block.io_groups]
        self.image_sigmas = [image_prior_sigmas(block, m) for m in range(M)]
        self.group_sigmas = [io_prior_sigmas(block, g) for g in self.group_names]
        # camera-parameter columns: images, then IO groups
        dims = self.image_dims + self.group_dims
        self.cam_offsets = np.concatenate([[0], np.cumsum(dims)]).astype(int)
        self.n_cam = int(self.cam_offsets[-1])
        self.cam_keys = list(self.image_keys) + [self.group_keys[g] for g in self.group_names]
        self.image_cols = []
        for m in range(M):
            c = list(range(self.cam_offsets[m], self.cam_offsets[m + 1]))
            if self.group_of[m] is not None:
                j = M + self.group_of[m]
                c += list(range(self.cam_offsets[j], self.cam_offsets[j + 1]))
            self.image_cols.append(np.array(c, int))
        self.cam_names = []
        for im, sn in zip(self.images, self.sensors):
            self.cam_names += [f"{im.id}.{n}" for n in sn.param_names]
        for g in block.io_groups:
            self.cam_names += [f"{g.name}.{n}" for n in g.free]
        # points
        P = block.points
        self.n_pts = len(P.ids)
        self.known_enu = np.full((self.n_pts, 3), np.nan)
        known = P.role != "tie"
        if known.any():
            self.known_enu[known] = self.frame.geodetic2enu(P.lon_deg[known], P.lat_deg[known], P.h_m[known])
        self.exact = (P.role == "gcp") & np.all(P.cov_enu_m2.reshape(self.n_pts, 9) == 0, axis=1)
        self.point_keys = tuple(None if self.exact[i] else gtsam.symbol("p", i) for i in range(self.n_pts))
        self.gcp_info = {}
        from factors.ground_factors import cov_local_to_frame

        for i in np.flatnonzero((P.role == "gcp") & ~self.exact):
            C = cov_local_to_frame(self.frame, P.lon_deg[i], P.lat_deg[i], P.cov_enu_m2[i])
            self.gcp_info[int(i)] = np.linalg.inv(0.5 * (C + C.T))
        self.by_image = [np.flatnonzero(o.image == m) for m in range(M)]
        self.layout = BlockLayout(self.cam_keys, self.cam_offsets, self.point_keys)
        self._pairs_key, self._pairs = None, None
        self._sensor_cache = {}
        self._checked = self._linearized = None
        self._stats = self._screened = None
        self._last_px = self.meas.copy()  # each observation's last projection (`_projection`)
        self._guessing = [bool(getattr(sn, "uses_guess", False)) for sn in self.sensors]
        # the camera priors as numpy vectors (the numpy path): mean and weight 1 / sigma^2 (0 = free)
        self.prior_mean = np.zeros(self.n_cam)
        self.prior_w = np.zeros(self.n_cam)
        for j, (x0, sg) in enumerate(zip(self.nominal + self.group_nominal, self.image_sigmas + self.group_sigmas)):
            if sg is not None:
                sl = slice(self.cam_offsets[j], self.cam_offsets[j + 1])
                self.prior_mean[sl] = x0
                sg = np.broadcast_to(np.asarray(sg, float), x0.shape)
                self.prior_w[sl] = np.where(np.isfinite(sg), 1.0 / sg**2, 0.0)

    def present(self, values) -> np.ndarray:
        """(N,) bool: variable points present in ``values``."""
        if isinstance(values, BlockState):
            return values.present & self.layout.variable
        return np.array([k is not None and values.exists(k) for k in self.point_keys], bool)

    def prior_error(self, values) -> float:
        """0.5 |whitened prior residuals|^2 of the camera and GCP priors at a `BlockState`."""
        d = values.cam - self.prior_mean
        err = 0.5 * float(np.sum(self.prior_w * d * d))
        for i, info in self.gcp_info.items():
            if values.present[i]:
                dp = values.points[i] - self.known_enu[i]
                err += 0.5 * float(dp @ info @ dp)
        return err

    # -------------------------------------------------------------- priors
    def prior_graphs(self):
        """(camera priors, GCP priors) as NonlinearFactorGraphs (`factors.sensor_factors.sensor_prior_factor`)."""
        from factors.ground_factors import gcp_prior_factor
        from factors.sensor_factors import sensor_prior_factor

        cam = gtsam.NonlinearFactorGraph()
        for m in range(len(self.images)):
            s = self.image_sigmas[m]
            f = None if s is None else sensor_prior_factor(self.image_keys[m], self.nominal[m], s)
            if f is not None:
                cam.add(f)
        for j, g in enumerate(self.group_names):
            if self.group_sigmas[j] is not None:
                cam.add(sensor_prior_factor(self.group_keys[g], self.group_nominal[j], self.group_sigmas[j]))
        gcp = gtsam.NonlinearFactorGraph()
        P = self.block.points
        for i in self.gcp_info:
            gcp.add(gcp_prior_factor(self.point_keys[i], self.frame, lon_deg=P.lon_deg[i], lat_deg=P.lat_deg[i],
                                     h_m=P.h_m[i], cov_enu_m2=P.cov_enu_m2[i]))
        return cam, gcp

    def n_prior_rows(self):
        return (sum(int(np.isfinite(s).sum()) for s in self.image_sigmas if s is not None)
                + sum(d for d, s in zip(self.group_dims, self.group_sigmas) if s is not None) + 3 * len(self.gcp_info))

    def nominal_values(self) -> gtsam.Values:
        v = gtsam.Values()
        for m in range(len(self.images)):
            v.insert(self.image_keys[m], self.nominal[m].copy())
        for j, g in enumerate(self.group_names):
            v.insert(self.group_keys[g], np.array(self.group_nominal[j], float))
        return v

    def point_array(self, values) -> np.ndarray:
        if isinstance(values, BlockState):
            return values.present_points()
        out = self.known_enu.copy()
        for i, k in enumerate(self.point_keys):
            if k is not None and values.exists(k):
                out[i] = values.atPoint3(k)
            elif k is not None:
                out[i] = np.nan
        return out

    # ----------------------------------------------------- adjusted models
    def sensor_at(self, m, values):
        """The `Sensor` of image m at ``values`` (its parameters and its group's IO)."""
        sn = self.sensors[m]
        j = self.group_of[m]
        io = None
        if j is not None:
            io = np.array(sn.io_params, dtype=float)
            io[self.group_free[j]] = values.atVector(self.group_keys[self.group_names[j]])
        params = np.asarray(values.atVector(self.image_keys[m]), float)
        # the points' refinement and the cost evaluations ask for the same parameters many times:
        # one sensor per parameter vector (a model's derived data, e.g. rotations, built once)
        key = params.tobytes() + (b"" if io is None else io.tobytes())
        hit = self._sensor_cache.get(m)
        if hit is not None and hit[0] == key:
            return hit[1]
        out = sn.with_params(params, io)
        self._sensor_cache[m] = (key, out)
        return out

    # ------------------------------------------------------- batch rows
    def image_rows(self, m, values, P, idx, want):
        """Residuals (n, 2) px of observations ``idx`` of image m at points P (n, 3) and, when
        ``want``, their Jacobians (point (n, 2, 3), image (n, 2, d), IO (n, 2, j) or None).
        Raises _ProjectionFailure (with the observation indices) when a point cannot be projected."""
        pr = self._projection(m, values, P, idx, want)
        bad = pr.status != 0
        if bad.any():
            why = ", ".join(PROJECTION_STATUS.get(c, f"status {c}") for c in sorted(set(pr.status[bad].tolist())))
            pts = np.unique(self.obs.point[idx[bad]])
            named = ", e.g. point " + ", ".join(repr(self.block.points.ids[i]) for i in pts[:3]) + (
                " ..." if pts.size > 3 else "")
            raise _ProjectionFailure(f"image {self.images[m].id!r}: {int(bad.sum())} point(s) not imaged ({why})"
                                     f"{named}", idx[bad])
        res = pr.pixels - self.meas[idx]
        if not want:
            return res, None
        jg = self.group_of[m]
        J_io = pr.J_io[:, :, self.group_free[jg]] if jg is not None else None
        return res, (pr.J_point, pr.J_params, J_io)

    def _projection(self, m, values, P, idx, want):
        """Image m's `SensorProjection` of points P (n, 3) for observations ``idx`` (with Jacobians
        when ``want``). A sensor whose projection is an iterative solve (``uses_guess``) starts
        it at each observation's last projected pixel, and its new pixels are kept for the next
        call: the ephemeris model's Newton on (col, row) to 1e-8 px then takes 1-2 iterations
        instead of 3 from the measurements, as the adjustment moves a projection by less than
        0.1 px between evaluations."""
        sn = self.sensor_at(m, values)
        guess = self._last_px[idx] if self._guessing[m] else None
        pr = sn.project_jacobians(P, guess=guess) if want else sn.project(P, guess=guess)
        if guess is not None:
            ok = (pr.status == 0) & np.isfinite(pr.pixels).all(axis=1)
            self._last_px[idx[ok]] = pr.pixels[ok]
        return pr

    def residuals(self, values, active):
        """Residuals (K, 2) of the active observations (NaN for the others), pixels."""
        P = self.point_array(values)
        res = np.full((self.n_obs, 2), np.nan)
        for m in range(len(self.images)):
            idx = self.by_image[m][active[self.by_image[m]]]
            if idx.size:
                res[idx] = self.image_rows(m, values, P[self.obs.point[idx]], idx, False)[0]
        return res

    # ----------------------------------------------------------- cost, linearisation
    def cost(self, values, active, estimator, priors):
        try:
            res = self.residuals(values, active)
        except _ProjectionFailure:
            return np.inf
        e = np.linalg.norm(res[active] / self.sigma[active, None], axis=1)
        prior = self.prior_error(values) if isinstance(values, BlockState) else priors.error(values)
        return robust_cost(estimator, e) + prior

    def cost_linearized(self, values, active, estimator, cam_priors):
        """`cost` at a `BlockState` from a full linearisation, kept for the next `schur_system` at the
        same values (Gauss-Newton evaluates every trial's cost and then linearises at it)."""
        try:
            nb = self.normal_blocks(values, active, cam_priors, estimator)
        except _ProjectionFailure:
            return np.inf
        self._linearized = (values, estimator, active.copy(), nb)
        res = nb["res"]
        e = np.linalg.norm(res[active] / self.sigma[active, None], axis=1)
        return robust_cost(estimator, e) + self.prior_error(values)

    def linearize(self, values, active, estimator, priors):
        """The GaussianFactorGraph of the active observations (whitened, robustly reweighted) and the priors."""
        gfg = priors.linearize(values)
        return self._assemble(values, active, estimator, gfg, gtsam.noiseModel.Unit.Create(2))

    def _assemble(self, values, active, estimator, gfg, unit):
        P = self.point_array(values)
        kimg, kgrp = self.image_keys, self.group_keys
        for m in range(len(self.images)):
            idx = self.by_image[m][active[self.by_image[m]]]
            if idx.size == 0:
                continue
            r, (J_pt, J_img, J_io) = self.image_rows(m, values, P[self.obs.point[idx]], idx, True)
            s = self.sigma[idx]
            vw = r / s[:, None]
            sw = robust_sqrt_weights(estimator, np.linalg.norm(vw, axis=1))
            f = (sw / s)[:, None, None]
            A_pt, A_img = f * J_pt, f * J_img
            A_io = f * J_io if J_io is not None else None
            b = -(sw[:, None] * vw)
            ki = kimg[m]
            kg = kgrp[self.group_names[self.group_of[m]]] if self.group_of[m] is not None else None
            for n, i in enumerate(idx):
                kp = self.point_keys[self.obs.point[i]]
                if kp is None and kg is None:
                    gfg.add(ki, A_img[n], b[n], unit)
                elif kp is None:
                    gfg.add(ki, A_img[n], kg, A_io[n], b[n], unit)
                elif kg is None:
                    gfg.add(kp, A_pt[n], ki, A_img[n], b[n], unit)
                else:
                    gfg.add(kp, A_pt[n], ki, A_img[n], kg, A_io[n], b[n], unit)
        return gfg

    # ------------------------------------------------------------- the graph path
    def graph(self, active, estimator, priors) -> gtsam.NonlinearFactorGraph:
        """The nonlinear graph of `factors.sensor_factors.sensor_factor` for the active observations, plus the priors."""
        from factors.sensor_factors import sensor_factor

        g = gtsam.NonlinearFactorGraph()
        g.push_back(priors)
        for i in np.flatnonzero(active):
            m, p = int(self.obs.image[i]), int(self.obs.point[i])
            base = gtsam.noiseModel.Isotropic.Sigma(2, float(self.sigma[i]))
            noise = base if estimator is None else gtsam.noiseModel.Robust.Create(estimator, base)
            kp = self.point_keys[p]
            pt = {"point_key": kp} if kp is not None else {"point_m": self.known_enu[p]}
            jg = self.group_of[m]
            io = {} if jg is None else {"io_key": self.group_keys[self.group_names[jg]],
                                        "io_free": self.group_free[jg]}
            g.add(sensor_factor(self.sensors[m], self.image_keys[m], self.meas[i], noise, **pt, **io))
        return g

    # ------------------------------------------------------------- initial points
    def initial_points(self, values, active, *, max_iter=50, tol_m=1e-5):
        """Intersect every variable non-GCP point with the models at ``values`` (batch Gauss-Newton per point).

        ``tol_m`` (metres, default 1 mm): a start for the adjustment, whose first step moves the
        points by the image parameters' errors (metres); the screening's re-intersections
        (`local_statistics`) converge to 1e-5 m."""
        P = self.known_enu.copy()
        o = self.obs
        P_role = self.block.points.role
        todo = np.array([k is not None for k in self.point_keys], bool) & (np.asarray(P_role) != "gcp")
        n_rays = np.bincount(o.point[active], minlength=self.n_pts)
        few = np.flatnonzero(todo & (n_rays < 2))
        if few.size:
            ids = [self.block.points.ids[i] for i in few[:10]]
            raise ValueError(f"tie and check points need at least 2 image observations; {few.size} have fewer: "
                             f"{ids}")
        # start: the first ray of each point on the frame's horizontal plane (U = 0)
        act = np.flatnonzero(active)
        pts, at = np.unique(o.point[act], return_index=True)  # each point's first active ray
        first = np.full(self.n_pts, -1)
        first[pts] = act[at]
        starts = first[np.flatnonzero(todo)]
        P[np.flatnonzero(todo)] = self._starts(starts)
        return self._refine_points(values, active, P, todo, max_iter=max_iter, tol_m=tol_m)

    def _point_normals(self, values, active, P, busy, *, strict):
        """Each point of ``busy`` alone, image parameters held at ``values``: its cost (sum of squared
        whitened residuals of its active rays, plus its GCP prior; inf where a ray cannot be
        projected or is not finite), normal matrix U (n_pts, 3, 3) and gradient g (n_pts, 3) of
        half that cost, metres. ``strict``: a ray that cannot be projected raises
        _ProjectionFailure instead (the starting values must be evaluable)."""
        o = self.obs
        c = np.zeros(self.n_pts)
        U = np.zeros((self.n_pts, 3, 3))
        g = np.zeros((self.n_pts, 3))
        for m in range(len(self.images)):
            idx = self.by_image[m][active[self.by_image[m]] & busy[o.point[self.by_image[m]]]]
            if idx.size == 0:
                continue
            if strict:
                r, J = self.image_rows(m, values, P[o.point[idx]], idx, True)
                Jp = J[0]
            else:
                pr = self._projection(m, values, P[o.point[idx]], idx, True)
                r, Jp = pr.pixels - self.meas[idx], pr.J_point
                bad = (pr.status != 0) | ~np.isfinite(r).all(axis=1) | ~np.isfinite(Jp).all(axis=(1, 2))
                if bad.any():
                    c[o.point[idx[bad]]] = np.inf
                    keep = ~bad
                    idx, r, Jp = idx[keep], r[keep], Jp[keep]
            s = self.sigma[idx]
            A = np.ascontiguousarray(Jp / s[:, None, None])
            b = np.ascontiguousarray(r / s[:, None])
            n = idx.size
            accumulate_rays(A, np.zeros((n, 2, 0)), b, o.point[idx], U, g, np.zeros((n, 3, 0)))
            c += np.bincount(o.point[idx], np.sum(b**2, axis=1), minlength=self.n_pts)
        for i, info in self.gcp_info.items():
            if busy[i]:
                d = P[i] - self.known_enu[i]
                U[i] += info
                g[i] += info @ d
                c[i] += d @ info @ d
        return c, U, g

    def _refine_points(self, values, active, P, todo, *, max_iter=50, tol_m=1e-5):
        """Levenberg-Marquardt on each point of ``todo`` alone (image parameters held at ``values``),
        GCP priors included; all points at once, with a damping per point (a pair of nearly parallel
        rays makes a plain Gauss-Newton step of kilometres from a poor start). One projection with
        Jacobians per ray and iteration: the trial's evaluation is also the next linearisation; a
        step below ``tol_m`` (metres, on every axis) is taken unevaluated and ends the point's
        iterations."""
        P = P.copy()
        lam = np.full(self.n_pts, 1e-4)
        busy = todo.copy()  # points still iterating
        cost, U, g = self._point_normals(values, active, P, busy, strict=True)
        for _ in range(int(max_iter)):
            sel = np.flatnonzero(busy)
            D = np.diagonal(U[sel], axis1=1, axis2=2)
            A = U[sel] + (lam[sel, None] * np.maximum(D, 1e-12))[:, :, None] * np.eye(3)
            dx = np.zeros((self.n_pts, 3))
            dx[sel] = -np.linalg.solve(A, g[sel][..., None])[..., 0]
            # a step below the tolerance is taken without evaluating it: the point has converged
            small = busy & (np.abs(dx).max(axis=1) <= tol_m)
            P[small] += dx[small]
            busy &= ~small
            if not busy.any():
                break
            trial = P + dx
            c_new, U_new, g_new = self._point_normals(values, active, trial, busy, strict=False)
            take = busy & (c_new <= cost)
            P[take] = trial[take]
            cost[take] = c_new[take]
            U[take] = U_new[take]
            g[take] = g_new[take]
            lam[take] = np.maximum(lam[take] / 10.0, 1e-12)
            lam[busy & ~take] *= 10.0
            busy &= lam < 1e12
            if not busy.any():
                break
        return P

    def local_statistics(self, values, active, test, rank_rtol_test):
        """Tests with the image parameters held at ``values``: each point re-intersected by plain least
        squares from its active rays (and GCP prior), residuals and the point-only redundancy
        R_i = I - A_i U^-1 A_i^T. Used to screen the robust solution (see `triangulate`).
        A later screening round at the same ``values`` recomputes only the points whose rays
        changed: the others' positions, residuals, redundancy blocks and tests are those of the
        previous round (each depends on its own point's rays alone), so the result is the same as
        a full recomputation."""
        todo = self.present(values)
        prev = self._screened
        n = self.n_obs
        if prev is not None and prev[0] is values and prev[3] == (test, rank_rtol_test):
            redo = np.zeros(self.n_pts, bool)
            redo[self.obs.point[prev[1] != active]] = True
            P = self._refine_points(values, active, prev[2], todo & redo)
            res, Rb = prev[4].copy(), prev[5].copy()
            full = {k: v.copy() for k, v in prev[6].items()}
        else:
            redo = np.ones(self.n_pts, bool)
            P = self._refine_points(values, active, self.point_array(values), todo)
            res = np.full((n, 2), np.nan)
            Rb = np.full((n, 2, 2), np.nan)
            full = {"statistic": np.zeros(n), "dof": np.zeros(n, int), "log_p": np.zeros(n),
                    "redundancy": np.zeros(n), "w": np.zeros((n, 2))}
        U = np.zeros((self.n_pts, 3, 3))
        g_unused = np.zeros((self.n_pts, 3))  # accumulate_rays also sums gradients; not needed here
        rows = []
        for m in range(len(self.images)):
            idx = self.by_image[m][active[self.by_image[m]] & redo[self.obs.point[self.by_image[m]]]]
            if idx.size == 0:
                continue
            r, J = self.image_rows(m, values, P[self.obs.point[idx]], idx, True)
            res[idx] = r
            A = J[0] / self.sigma[idx][:, None, None]
            A[~todo[self.obs.point[idx]]] = 0.0  # fixed points: nothing to re-fit
            accumulate_rays(A, np.zeros((idx.size, 2, 0)), np.zeros((idx.size, 2)), self.obs.point[idx], U,
                            g_unused, np.zeros((idx.size, 3, 0)))
            rows.append((idx, A))
        for i, info in self.gcp_info.items():
            U[i] += info
        Uinv = np.zeros_like(U)
        inv = todo & redo
        try:
            Uinv[inv] = inv_sym3(U[inv])
        except np.linalg.LinAlgError:
            Uinv[inv] = np.linalg.inv(U[inv])
        for idx, A in rows:
            Q = A @ Uinv[self.obs.point[idx]] @ np.swapaxes(A, -1, -2)
            Rb[idx] = np.eye(2) - 0.5 * (Q + np.swapaxes(Q, -1, -2))
        res[~active] = np.nan
        Rb[~active] = np.nan
        sub = np.flatnonzero(active & redo[self.obs.point])
        t = observation_tests(res[sub] / self.sigma[sub, None], Rb[sub], test=test, rank_rtol=rank_rtol_test)
        for k in full:
            full[k][sub] = getattr(t, k)
        self._screened = (values, active.copy(), P, (test, rank_rtol_test), res, Rb, full)
        act = np.flatnonzero(active)
        tests = ObservationTests(full["statistic"][act], full["dof"][act], np.exp(full["log_p"][act]),
                                 full["log_p"][act], full["redundancy"][act], full["w"][act], test)
        return res.copy(), Rb.copy(), act, tests

    def _starts(self, obs_idx):
        """The rays of observations ``obs_idx`` on the plane U = 0 of the frame (the origin's height),
        one vectorised localisation per image (zeros where a ray fails): exact for up to
        `START_GRID_NODES`^2 x 4 rays of an image, else a bicubic spline through a grid of
        START_GRID_NODES^2 localised pixels over the rays' pixel box (a satellite model's own
        image-to-ground solve costs ~50 us a ray; the plane mapping is smooth, and the points are
        only a start)."""
        out = np.zeros((obs_idx.size, 3))
        img = self.obs.image[obs_idx]
        for m in np.unique(img):
            sel = np.flatnonzero(img == m)
            c, r = self.meas[obs_idx[sel]].T
            p = self._plane_points(int(m), c, r)
            good = np.all(np.isfinite(p), axis=1)
            out[sel[good]] = p[good]
        return out

    def _plane_points(self, m, c, r, nodes=START_GRID_NODES):
        """(n, 3) local points of pixels (c, r) of image m on the plane U = 0, NaN where a ray fails."""
        from scipy.interpolate import RectBivariateSpline

        sn = self.sensors[m]

        def exact(cc, rr):
            # on the plane U = 0 itself (no curvature iterations: a start)
            p, status = sn.localize(cc, rr, np.full(cc.size, self.frame.h_m), iterations=0)
            p = np.asarray(p, float).reshape(-1, 3)
            good = (np.asarray(status).reshape(-1) == 0) & np.all(np.isfinite(p), axis=1)
            return np.where(good[:, None], p, np.nan)

        if c.size <= 4 * nodes * nodes or np.ptp(c) < nodes or np.ptp(r) < nodes:
            return exact(c, r)
        gc, gr = np.linspace(c.min(), c.max(), nodes), np.linspace(r.min(), r.max(), nodes)
        CC, RR = np.meshgrid(gc, gr, indexing="ij")
        G = exact(CC.ravel(), RR.ravel()).reshape(nodes, nodes, 3)
        if not np.isfinite(G).all():  # a node's ray fails (off the model's domain): every ray exactly
            return exact(c, r)
        return np.column_stack([RectBivariateSpline(gc, gr, G[..., k])(c, r, grid=False) for k in range(3)])

    # -------------------------------------------------------------- Schur statistics
    def normal_blocks(self, values, active, cam_priors, estimator=None):
        """Whitened per-observation Jacobians and the Schur blocks of the normal matrix.

        Returns a dict with: res (K, 2) residuals (NaN inactive); rows, one
        `estimation.block_schur.ImageRows` per image with active observations; U (N, 3, 3);
        N_cc (C, C); gradients gp (N, 3) and gc (C,) of the cost at ``values``; var (N,) bool for
        variable points with observations or priors. ``estimator``: robust reweighting (IRLS).
        Nothing of size points x camera columns is formed (`estimation.block_schur`).
        """
        P = self.point_array(values)
        res = np.full((self.n_obs, 2), np.nan)
        C = self.n_cam
        U = np.zeros((self.n_pts, 3, 3))
        N = np.zeros((C, C))
        gp = np.zeros((self.n_pts, 3))
        gc = np.zeros(C)
        rows = []
        var_key = self.layout.variable
        for m in range(len(self.images)):
            idx = self.by_image[m][active[self.by_image[m]]]
            if idx.size == 0:
                continue
            r, (J_pt, J_img, J_io) = self.image_rows(m, values, P[self.obs.point[idx]], idx, True)
            res[idx] = r
            s = self.sigma[idx]
            vw = r / s[:, None]
            if estimator is None:
                f, e = (1.0 / s)[:, None, None], vw
            else:
                sw = robust_sqrt_weights(estimator, np.linalg.norm(vw, axis=1))
                f = (sw / s)[:, None, None]
                e = sw[:, None] * vw  # whitened, reweighted residual
            A_pt = f * J_pt
            A_cam = f * (J_img if J_io is None else np.concatenate([J_img, J_io], axis=-1))
            cols = self.image_cols[m]
            pts = self.obs.point[idx]
            fixed = ~var_key[pts]
            if fixed.any():
                A_pt[fixed] = 0.0
            d = cols.size
            A_cam = np.ascontiguousarray(A_cam)
            e = np.ascontiguousarray(e)
            Y = np.empty((idx.size, 3, d))
            accumulate_rays(A_pt, A_cam, e, pts, U, gp, Y)
            A2 = A_cam.reshape(-1, d)
            N_img, g_img = A2.T @ A2, A2.T @ e.reshape(-1)
            N[np.ix_(cols, cols)] += N_img
            gc[cols] += g_img
            rows.append(ImageRows(m, idx, pts, cols, A_pt, A_cam, e, Y))
        if isinstance(values, BlockState):
            N[np.diag_indices(C)] += self.prior_w
            gc += self.prior_w * (values.cam - self.prior_mean)
        elif cam_priors.size():
            lin = cam_priors.linearize(values)
            have = set(lin.keys())
            present = [j for j, k in enumerate(self.cam_keys) if k in have]
            o = gtsam.Ordering()
            for j in present:
                o.push_back(self.cam_keys[j])
            cols = np.concatenate([np.arange(self.cam_offsets[j], self.cam_offsets[j + 1]) for j in present])
            H, eta = lin.hessian(o)
            N[np.ix_(cols, cols)] += H[:cols.size, :cols.size]
            gc[cols] -= eta[:cols.size]  # gradient of 0.5 |A x - b|^2 at 0 is -A'b
        for i, info in self.gcp_info.items():
            U[i] += info
            if np.all(np.isfinite(P[i])):
                gp[i] += info @ (P[i] - self.known_enu[i])
        var_pts = self.present(values)
        return {"res": res, "rows": rows, "U": U, "N": N, "gp": gp, "gc": gc, "var": var_pts}

    # ------------------------------------------------------------ the Schur backend
    def schur_system(self, values, active, estimator, cam_priors):
        """The Gauss-Newton system at ``values`` (a `BlockState`) solved by eliminating the 3 x 3 point
        blocks in numpy (`_SchurSystem`: ``optimize()`` and ``gradientAtZero()`` as a
        GaussianFactorGraph offers, as `BlockDelta` steps)."""
        hit, lin = self._checked, self._linearized
        self._checked = self._linearized = None

        def same(h):
            return h is not None and h[0] is values and h[1] is estimator and np.array_equal(h[2], active)

        if same(hit):
            nb, red = hit[3], hit[4]  # the rank check's factorisation, at the same values and weights
        else:
            nb = lin[3] if same(lin) else self.normal_blocks(values, active, cam_priors, estimator)
            red = self.reduced(nb, check=False)
        dc, dp = red.solve()
        var = nb["var"]
        return _SchurSystem(BlockDelta(dc, dp, var), BlockDelta(nb["gc"], nb["gp"], var))

    def marginals(self, values, active, priors, cam_priors):
        """Marginal covariances at ``values``: ``gtsam.Marginals`` of the linear system, or the Schur
        formulas (`_SchurMarginals`) with the Schur backend."""
        if self.backend == "schur":
            return _SchurMarginals(self, values, active, cam_priors)
        return gtsam.Marginals(self.linearize(values, active, None, priors), values)

    def reduced(self, nb, check=True) -> ReducedSystem:
        """The reduced camera system (`estimation.block_schur.ReducedSystem`); RankDeficiencyError
        naming the points whose own observations do not determine them (eigenvalues of every
        point block below 1e-12 of its largest; with ``check=False`` only when a point block's
        Cholesky factorisation fails, as inside the iterations)."""
        key = (np.packbits(nb["var"]).tobytes(), tuple(r.obs.tobytes() for r in nb["rows"]))
        if self._pairs_key != key:  # the pair structure changes only with the active rays
            self._pairs_key, self._pairs = key, ray_pairs(nb["rows"], nb["var"])
        if not check:
            try:
                return ReducedSystem(nb["rows"], nb["U"], nb["gp"], nb["N"], nb["gc"], nb["var"], self._pairs)
            except np.linalg.LinAlgError:
                pass
        var = np.flatnonzero(nb["var"])
        Uv = nb["U"][var]
        # lambda_min / lambda_max >= det / trace^3 for a positive semi-definite 3 x 3 (det <= lambda_min
        # lambda_max^2, lambda_max <= trace): only blocks failing that bound need their eigenvalues
        tr = np.trace(Uv, axis1=1, axis2=2)
        det = (Uv[:, 0, 0] * (Uv[:, 1, 1] * Uv[:, 2, 2] - Uv[:, 1, 2] * Uv[:, 2, 1])
               - Uv[:, 0, 1] * (Uv[:, 1, 0] * Uv[:, 2, 2] - Uv[:, 1, 2] * Uv[:, 2, 0])
               + Uv[:, 0, 2] * (Uv[:, 1, 0] * Uv[:, 2, 1] - Uv[:, 1, 1] * Uv[:, 2, 0]))
        doubt = ~(det > 1e-10 * tr**3)
        bad = np.zeros(var.size, bool)
        if doubt.any():
            w = np.linalg.eigvalsh(Uv[doubt])
            bad[doubt] = w[:, 0] <= 1e-12 * np.maximum(w[:, -1], np.finfo(float).tiny)
        if bad.any():
            pts = var[bad][:10]
            ids = [self.block.points.ids[i] for i in pts]
            O = self.block.observations
            seen = sorted({self.block.images[m].id for m in O.image[np.isin(O.point, pts)]})
            raise RankDeficiencyError(f"the observations do not determine the ground points {ids} "
                                      f"(rays parallel, or too few; seen in images {seen}: a model or "
                                      "measurement there may be wrong)", [])
        return ReducedSystem(nb["rows"], nb["U"], nb["gp"], nb["N"], nb["gc"], nb["var"], self._pairs)

    def check_determined(self, values, active, cam_priors, rank_rtol, estimator=None):
        """RankDeficiencyError naming the combinations of image parameters the block leaves undetermined.

        The reduced information S (points eliminated) is analysed in units of each parameter's
        information before the elimination (scales 1 / sqrt(N_ii)): a parameter that the points
        absorb entirely (S_ii at rounding level, e.g. a frame camera's position along the baseline
        of a two-image block) is then a null direction of its own, where a Jacobi scaling by
        S_ii itself would amplify the rounding and hide it.
        ``estimator``: robust weights (positive: the same null space); the first iteration
        of the Schur backend at the same values reuses this factorisation.
        """
        nb = self.normal_blocks(values, active, cam_priors, estimator)
        red = self.reduced(nb)
        self._checked = (values, estimator, active.copy(), nb, red)
        S = red.S
        dN = np.sqrt(np.clip(np.diag(nb["N"]), 0.0, None))
        scales = np.where(dN > 0, 1.0 / np.where(dN > 0, dN, 1.0), 1.0)
        dirs = undetermined_directions(S, self.cam_names, rel_tol=rank_rtol, scales=scales)
        if dirs:
            raise RankDeficiencyError(
                f"the block does not determine {len(dirs)} combination(s) of the image parameters: "
                + "; ".join(f"[{d.description}]" for d in dirs[:7])
                + ". Add GCPs or a-priori sigmas (`prior_sigmas`).", dirs)

    def statistics(self, values, active, cam_priors, test, rank_rtol_test):
        """Residuals, redundancy blocks and tests of the active observations at ``values``.

        Each observation's redundancy from the covariance of its own point p and its image's
        columns c (`estimation.block_schur.ReducedSystem.redundancy_blocks`): Sigma_cc = S^-1,
        Sigma_pc = -U_p^-1 W_p Sigma_cc, Sigma_pp = U_p^-1 + U_p^-1 W_p Sigma_cc W_p' U_p^-1.
        """
        lin = self._linearized  # the last cost evaluation's linearisation, when at these values
        if lin is not None and lin[0] is values and lin[1] is None and np.array_equal(lin[2], active):
            nb = lin[3]
        else:
            nb = self.normal_blocks(values, active, cam_priors)
        red = self.reduced(nb)
        Rb = np.full((self.n_obs, 2, 2), np.nan)
        for r, R in zip(nb["rows"], red.redundancy_blocks()):
            Rb[r.obs] = R
        self._stats = (values, active.copy(), nb, red)  # the final covariances reuse it
        act = np.flatnonzero(active)
        vw = nb["res"] / self.sigma[:, None]
        tests = observation_tests(vw[act], Rb[act], test=test, rank_rtol=rank_rtol_test)
        return nb["res"], Rb, act, tests


class _SchurSystem:
    """A solved linear system with the two methods `_gauss_newton` uses."""

    def __init__(self, delta, gradient):
        self._delta, self._gradient = delta, gradient

    def optimize(self):
        return self._delta

    def gradientAtZero(self):  # noqa: N802 (GTSAM's name)
        return self._gradient


class _SchurMarginals:
    """Covariances from the Schur complement of the point blocks, with ``gtsam.Marginals``' methods.

    Sigma_cc = S^-1 (image and IO parameters), Sigma_pc = -U_p^-1 W_p Sigma_cc,
    Sigma_pq = delta_pq U_p^-1 + U_p^-1 W_p Sigma_cc W_q' U_q^-1 (points in the frame's axes);
    every point's own 3 x 3 in one pass (`point_covariances`).
    """

    def __init__(self, prob, values, active, cam_priors):
        st = prob._stats
        if st is not None and st[0] is values and np.array_equal(st[1], active):
            nb, self.red = st[2], st[3]  # the last statistics' factorisation, at these values
        else:
            nb = prob.normal_blocks(values, active, cam_priors)
            self.red = prob.reduced(nb)
        self.Scc = self.red.Scc
        self.Uinv = self.red.Uinv
        self._gains = {}
        self._point_covs = None
        self.where = {}
        for j, k in enumerate(prob.cam_keys):
            self.where[k] = ("c", np.arange(prob.cam_offsets[j], prob.cam_offsets[j + 1]))
        for i, k in enumerate(prob.point_keys):
            if k is not None and nb["var"][i]:
                self.where[k] = ("p", i)

    def _gain(self, p):
        if p not in self._gains:
            self._gains[p] = self.red.point_gains(p)
        return self._gains[p]

    def point_covariances(self) -> np.ndarray:
        """(N, 3, 3) covariance of every point in the frame's axes (zero for fixed points)."""
        if self._point_covs is None:
            self._point_covs = self.red.point_covariances()
        return self._point_covs

    def at(self, ka, kb):
        (ta, a), (tb, b) = self.where[ka], self.where[kb]
        if ta == "c" and tb == "c":
            return self.Scc[np.ix_(a, b)]
        if ta == "p" and tb == "c":
            return -self._gain(a) @ self.Scc[:, b]
        if ta == "c" and tb == "p":
            return self.at(kb, ka).T
        if a == b:
            return self.point_covariances()[a]
        return self._gain(a) @ self.Scc @ self._gain(b).T

    def jointMarginalCovariance(self, keys):  # noqa: N802 (GTSAM's name)
        return _SchurJoint(self, list(keys))

    def marginalCovariance(self, key):  # noqa: N802
        return self.at(key, key)


class _SchurJoint:
    """The joint covariance of some image and point keys, in one product (``at`` as GTSAM's
    ``JointMarginal``).

    With L_c the selection of an image's columns and L_p = -U_p^-1 W_p for a point (its gain),
    Sigma_ab = L_a Scc L_b' (+ U_p^-1 when a and b are the same point): one (D, C) x (C, C) x
    (C, D) product for D requested rows, where a pair-by-pair evaluation costs a (3, C) x (C, C)
    product per pair (3.3 s for the 50 check points of a 50-image pushbroom block).
    """

    def __init__(self, marginals, keys):
        self._m = marginals
        self._pos = {}
        cols, gains, off = [], [], 0
        for k in keys:
            if k in self._pos:
                continue
            t, a = marginals.where[k]
            d = a.size if t == "c" else 3
            self._pos[k] = (t, a, slice(off, off + d))
            off += d
            if t == "c":
                cols.append(a)
            else:
                gains.append(k)
        Scc = marginals.Scc
        if not gains:  # image keys only: a sub-block of Scc
            sel = np.concatenate(cols) if cols else np.zeros(0, int)
            self._J = Scc[np.ix_(sel, sel)]
            return
        L = np.zeros((off, Scc.shape[0]))
        for k, (t, a, sl) in self._pos.items():
            if t == "c":
                L[np.arange(sl.start, sl.stop), a] = 1.0
            else:
                L[sl] = -marginals._gain(a)
        LS = L @ Scc
        J = LS @ L.T
        self._J = 0.5 * (J + J.T)

    def at(self, ka, kb):
        ta, a, sa = self._pos[ka]
        tb, b, sb = self._pos[kb]
        out = self._J[sa, sb].copy()
        if ta == "p" and tb == "p" and a == b:
            out += self._m.Uinv[a]
        return out


# ================================================================ the GTSAM graph
def build_graph(block: Block, values: gtsam.Values | None = None, *, robust: str | None = None,
                robust_k: float | None = None, margin_rows: float = 50.0):
    """The block as one GTSAM nonlinear factor graph, with initial values.

    Parameters
    ----------
    block : Block
    values : gtsam.Values, optional
        Default: the a-priori parameters and the ground points intersected
        with them (as `triangulate` starts).
    robust, robust_k
        Wrap every image observation's noise in ``gtsam.noiseModel.Robust``
        (`estimation.blunders.robust_estimator`).
    margin_rows : float
        Pushbroom lines beyond the image edges accepted by the intersection.

    Returns
    -------
    graph : gtsam.NonlinearFactorGraph
        Camera priors, GCP priors, then one factor per observation in
        ``block.observations`` order (factories of `factors`).
    values : gtsam.Values
    keys : BlockKeys
    """
    prob = _Problem(block, margin_rows)
    cam, gcp = prob.prior_graphs()
    priors = gtsam.NonlinearFactorGraph()
    priors.push_back(cam)
    priors.push_back(gcp)
    active = np.ones(prob.n_obs, bool)
    if values is None:
        values = _initial_values(prob, active)
    est = robust_estimator(robust, robust_k) if robust is not None else None
    return prob.graph(active, est, priors), values, _keys(prob)


def _keys(prob):
    return BlockKeys(prob.image_keys, dict(prob.group_keys), prob.point_keys)


def _initial_values(prob, active, as_state=False):
    if as_state:  # the numpy path: a BlockState, no gtsam.Values
        cam = np.concatenate(prob.nominal + prob.group_nominal) if prob.n_cam else np.zeros(0)
        st = BlockState(prob.layout, cam, prob.known_enu.copy(), np.zeros(prob.n_pts, bool))
        P = prob.initial_points(st, active)
        var = prob.layout.variable
        gcp = prob.block.points.role == "gcp"
        st.points[var & ~gcp] = P[var & ~gcp]
        st.present[:] = var
        return st
    values = prob.nominal_values()
    P = prob.initial_points(values, active)
    for i, k in enumerate(prob.point_keys):
        if k is None:
            continue
        if prob.block.points.role[i] == "gcp":
            values.insert(k, prob.known_enu[i])
        else:
            values.insert(k, P[i])
    return values


# ================================================================ results
@dataclass(frozen=True)
class ImageAdjustment:
    """The adjusted parameters of one image.

    Attributes
    ----------
    id, sensor : str
    param_names : tuple of str
        rpc: the compensation parameters (px); pushbroom: the EO
        coefficients (`PolynomialEO.parameter_names`); frame: `X_m, Y_m,
        Z_m, omega_rad, phi_rad, kappa_rad` (local frame).
    values, nominal : (k,) ndarray
        Adjusted and a-priori values (rpc: nominal 0).
    cov : (k, k) ndarray
        Covariance of ``values`` (frame: propagated from the Pose3 tangent).
    prior_sigmas : (k,) ndarray or None
        As used (the variable's order, see `image_prior_sigmas`).
    model : RPCModel, PushbroomCamera, FrameCamera or None
        The adjusted model: an RPC with the compensation folded in (exactly,
        or re-fitted when ``refit``; None if neither), the camera with the
        adjusted EO and IO.
    refit_rms_px : float
        Check-grid RMS of a re-fitted RPC against the compensated model; 0
        for an exact fold or a rigorous model; NaN without a model.
    param_units : tuple of str
        Units of ``param_names``.
    sensor_model : Sensor
        The adjusted `factors.sensors.Sensor` (``write`` gives its support
        file; `estimation.fitting.regenerate_rpc` an RPC of it).
    """

    id: str
    sensor: str
    param_names: tuple
    values: np.ndarray
    nominal: np.ndarray
    cov: np.ndarray
    prior_sigmas: np.ndarray | None
    model: Any
    refit_rms_px: float
    param_units: tuple = ()
    sensor_model: Any = field(default=None, repr=False, compare=False)

    @property
    def sigmas(self) -> np.ndarray:
        """A-posteriori standard deviations of ``values``."""
        return np.sqrt(np.diag(self.cov))


@dataclass(frozen=True)
class IOAdjustment:
    """The adjusted IO of a group: free parameter names, adjusted and a-priori values, covariance, member images."""

    name: str
    param_names: tuple
    values: np.ndarray
    nominal: np.ndarray
    cov: np.ndarray
    prior_sigmas: np.ndarray | None
    images: tuple


@dataclass(frozen=True)
class ObservationRecord:
    """Per observation (rows of ``block.observations``) at the final estimate.

    Attributes
    ----------
    status : (K,) ndarray of str
        "used", "rejected" (a blunder) or "dropped" (its point lost the
        rays it needs after rejections; not tested).
    residual_px : (K, 2) ndarray
        Predicted - measured (col, row), pixels, also for rejected
        observations (their blunder estimate); NaN where the point is not
        estimated.
    redundancy : (K,) ndarray
        Redundancy number r_i of the used observations (NaN otherwise).
    statistic, p_value : (K,) ndarray
        Final-round test (`estimation.blunders.observation_tests`); NaN where not used.
    dof : (K,) ndarray of int
        Degrees of freedom of the test (0: untestable; -1: not used).
    test : str
    """

    status: np.ndarray
    residual_px: np.ndarray
    redundancy: np.ndarray
    statistic: np.ndarray
    p_value: np.ndarray
    dof: np.ndarray
    test: str


@dataclass(frozen=True)
class TriangulationResult:
    """Outcome of `triangulate`.

    Attributes
    ----------
    frame : LocalFrame
        The estimation frame.
    images : tuple of ImageAdjustment
    io_groups : tuple of IOAdjustment
    param_names : tuple of str
        ``"<image id>.<name>"`` and ``"<group>.<name>"``: the rows of ``cov_params``.
    params : (n,) ndarray
    cov_params : (n, n) ndarray
        Joint covariance of all image and IO parameters (``gtsam.Marginals``;
        frame EO propagated from the Pose3 tangent to X, Y, Z, omega, phi, kappa).
    point_ids : tuple of str
    point_role : (N,) ndarray of str
    points_lon_lat_h : (N, 3) ndarray
        Adjusted points (degrees, degrees, metres above the ellipsoid); exact
        GCPs at their given coordinates; NaN for dropped points.
    points_enu_m : (N, 3) ndarray
        The same in ``frame``, metres.
    points_cov_enu_m2 : (N, 3, 3) ndarray
        Marginal covariances in each point's own east/north/up axes, m^2
        (zeros for exact GCPs, NaN for dropped points).
    observations : ObservationRecord
    residual_rms_px : float
        RMS of the used observations' residuals per coordinate, pixels.
    variance_factor : float
        A-posteriori variance factor v'Pv / dof (priors included).
    dof : int
        Observations (2 per image measurement, plus prior rows) minus unknowns.
    chi2_p_value : float
        Two-sided p-value of dof * variance_factor ~ chi2(dof).
    iterations : int
        Gauss-Newton iterations in all (robust stage and every round).
    converged : bool
        The last adjustment converged.
    rounds : int
        Adjustments (snooping rounds), robust and plain.
    clean : bool
        The last round found no significant test (always True without snooping).
    check : CheckPointStats or None
        Check points: adjusted - known in each point's ENU axes, RMSE per
        axis, CE90/LE90 empirical and predicted, per-point NEES.
    check_nees_joint : float
        e' C^-1 e over all check points with their joint covariance; chi2 with
        ``check_nees_dof`` = 3 x check points when the covariance is right.
    check_nees_dof : int
    check_nees_p_value : float
        Two-sided.
    rejected : tuple of RejectedObservation
    dropped : tuple of int
        Observations dropped with their under-determined points.
    message : str
    variance_components : tuple of estimation.variance_components.VarianceComponent
        Per sensor kind ("<kind> measurements") and for all priors together (image, IO and
        GCP rows, "priors"; reported, never reweighted), the estimated variance factor of
        the assumed sigmas with its sd and whether the group was reweighted
        (``variance_components`` of `triangulate`).
    covariance_basis : str
        Which sigmas the covariances use: "a-priori: ..." (the assumed ones) or
        "a-posteriori: ..." naming the images whose sigmas were estimated.
    warnings : tuple of str
        One line each: weak datum (no control), sigmas the data contradict, a variance
        factor far from 1.
    timings_s : dict
        Wall time of each phase of `triangulate`, seconds (`TIMING_PHASES`: setup, initial_points,
        rank_check, adjustment (every Gauss-Newton iteration), tests (screening and redundancy),
        results (covariances, reliability, statistics)).
    unlocatable_points : tuple of str
        Points whose blunder was detected but could not be located among their rays
        (`estimation.blunders.ambiguous_points`): every ray rejected (``located=False``); named
        in ``message``. Tie and check points among them are not estimated.
    unverifiable_points : tuple of str
        Tie and check points a blunder could move unseen: a direction of one of their rays that
        no test sees moves them (``points_reliability`` infinite: two rays, whose blunders along
        their epipolar line do not show), or a rejection left them two rays.
    points_reliability : (N,) ndarray
        External reliability (Baarda): the largest shift of each point, in its own NEES
        (dimensionless), that a blunder in one of its rays can cause while that ray's test
        misses it (`estimation.blunders.external_reliability`: detected with probability below
        0.8 at ``snooping_alpha``, 0.001 without snooping); inf where a ray has a direction no
        test sees; NaN for points not estimated. Its square root is the largest move in sigmas;
        points of three rays are typically at 30-90 (5-9 sigmas): a blunder below the minimal
        detectable one can leave a point well outside its covariance, unseen. Summarised in
        ``message``.
    prior_dominated : tuple of estimation.degeneracy.PriorDominated
        Per image and IO group, the combinations of its parameters whose
        posterior variance is more than half the prior's: the observations
        carry less information on them than the prior (e.g. along-track
        position against pitch), so their estimates and sigmas are the
        prior's, not the data's. Named in ``message`` and the report.
    keys : BlockKeys
        GTSAM keys of the variables (for ``values`` and `joint_covariance`).
    values : gtsam.Values
        The estimate in the frame (Pose3, Point3, vectors; see the module docstring).
    """

    frame: LocalFrame
    images: tuple
    io_groups: tuple
    param_names: tuple
    params: np.ndarray
    cov_params: np.ndarray
    point_ids: tuple
    point_role: np.ndarray
    points_lon_lat_h: np.ndarray
    points_enu_m: np.ndarray
    points_cov_enu_m2: np.ndarray
    observations: ObservationRecord
    residual_rms_px: float
    variance_factor: float
    dof: int
    chi2_p_value: float
    iterations: int
    converged: bool
    rounds: int
    clean: bool
    check: CheckPointStats | None
    check_nees_joint: float
    check_nees_dof: int
    check_nees_p_value: float
    rejected: tuple
    dropped: tuple
    message: str
    prior_dominated: tuple = ()
    unlocatable_points: tuple = ()
    unverifiable_points: tuple = ()
    points_reliability: np.ndarray | None = None
    variance_components: tuple = ()
    covariance_basis: str = "a-priori: the assumed sigmas"
    warnings: tuple = ()
    timings_s: dict = field(default_factory=dict, compare=False)
    _group_stats: Any = field(repr=False, compare=False, default=None)
    keys: BlockKeys = field(repr=False, compare=False, default=None)
    values: Any = field(repr=False, compare=False, default=None)
    _marginals: Any = field(repr=False, compare=False, default=None)
    _tangent_to_eo: dict = field(repr=False, compare=False, default_factory=dict)

    def image(self, image_id: str) -> ImageAdjustment:
        """The `ImageAdjustment` of ``image_id``."""
        for im in self.images:
            if im.id == image_id:
                return im
        raise ValueError(f"`image_id` {image_id!r} is not in the result")

    def joint_covariance(self, point_ids=(), image_ids=(), io_groups=()):
        """Joint covariance of some points, images and IO groups (``gtsam.Marginals``).

        Returns
        -------
        names : list of str
            Row names: ``"<point>.E_m"``, ``.N_m``, ``.U_m`` (each point's own
            ENU axes), then the image and group parameters as in ``param_names``.
        cov : (n, n) ndarray
        """
        blocks = []  # (key, transform (k, tangent), names)
        pidx = {p: i for i, p in enumerate(self.point_ids)}
        for p in point_ids:
            if p not in pidx:
                raise ValueError(f"`point_ids`: {p!r} is not a point of the block")
            i = pidx[p]
            k = self.keys.points[i]
            if k is None or not self.values.exists(k):
                raise ValueError(f"`point_ids`: {p!r} is not estimated (exact GCP or dropped)")
            lon, lat, _ = self.points_lon_lat_h[i]
            R = enu_rotation(lon, lat) @ self.frame.rotation.T
            blocks.append((k, R, [f"{p}.E_m", f"{p}.N_m", f"{p}.U_m"]))
        for iid in image_ids:
            m = next((j for j, im in enumerate(self.images) if im.id == iid), None)
            if m is None:
                raise ValueError(f"`image_ids`: {iid!r} is not an image of the block")
            im = self.images[m]
            T = self._tangent_to_eo.get(iid, np.eye(len(im.values)))
            blocks.append((self.keys.images[m], T, [f"{iid}.{n}" for n in im.param_names]))
        for g in io_groups:
            ga = next((x for x in self.io_groups if x.name == g), None)
            if ga is None:
                raise ValueError(f"`io_groups`: {g!r} is not an IO group of the block")
            blocks.append((self.keys.io_groups[g], np.eye(len(ga.values)), [f"{g}.{n}" for n in ga.param_names]))
        if not blocks:
            return [], np.zeros((0, 0))
        jm = self._marginals.jointMarginalCovariance(gtsam.KeyVector([b[0] for b in blocks]))
        sizes = [b[1].shape[0] for b in blocks]
        offs = np.concatenate([[0], np.cumsum(sizes)])
        out = np.zeros((offs[-1], offs[-1]))
        for a, (ka, Ta, _) in enumerate(blocks):
            for b, (kb, Tb, _) in enumerate(blocks):
                out[offs[a]:offs[a + 1], offs[b]:offs[b + 1]] = Ta @ jm.at(ka, kb) @ Tb.T
        return [n for b in blocks for n in b[2]], out

    def write_models(self, directory, *, rpc: bool = False, h_range_m=None, details: bool = False) -> dict:
        """Write the adjusted models in their support formats: ``<id><suffix>`` (the sensor's
        ``support_suffix``: ``_rpc.txt``, ``.camera.json`` with the frame, ``.ephemeris.json``,
        ``.orbit.json``); an RPC compensation that does not fold exactly is written as its re-fitted
        RPC. ``rpc=True`` also writes ``<id>_rpc.txt`` for every rigorous image: an RPC regenerated
        from the adjusted model (`estimation.fitting.regenerate_rpc`, over ``h_range_m``, default
        the adjusted points' heights +- 100 m). Returns {image id: path} (with ``rpc``, {image id:
        [paths]}); images without a model are skipped. With ``details``, {image id: dict} with
        ``files`` (list of Path), ``how`` ("adjusted model", "correction folded exactly",
        "re-fitted RPC"), ``refit_rms_px`` (check-grid RMS of a re-fitted RPC against the
        compensated model, pixels; 0 exact) and ``regenerated_rpc_rms_px`` (check-grid RMS of the
        regenerated RPC against the adjusted rigorous model, pixels; None without ``rpc``)."""
        from factors.rpc_formats import write_rpc_txt

        from .fitting import regenerate_rpc

        if rpc and not self.frame.ellipsoid.is_wgs84:
            raise ValueError(f"RPCs are defined on WGS84; this block is on {self.frame.ellipsoid.label()}: "
                             "write the adjusted models without regenerated RPCs")
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        if h_range_m is None:
            h = self.points_lon_lat_h[:, 2]
            h = h[np.isfinite(h)]
            h_range_m = (float(h.min()) - 100.0, float(h.max()) + 100.0) if h.size else None
        out = {}
        for im in self.images:
            if im.model is None:
                continue
            sn = im.sensor_model
            paths = []
            if sn is not None and sn.model is not None:
                target = d / f"{im.id}{sn.support_suffix}"
                if target.resolve().parent != d.resolve():  # BlockImage ids are plain names; never write elsewhere
                    raise ValueError(f"image id {im.id!r} would write {target} outside {d}")
                with_cov = getattr(sn, "write_adjusted", None)  # formats that hold a covariance (usgscsm states)
                paths.append(with_cov(target, im.cov) if with_cov is not None else sn.write(target))
            else:
                p = d / f"{im.id}_rpc.txt"
                write_rpc_txt(im.model, p)
                paths.append(p)
            regen_rms = None
            if rpc and sn is not None and sn.model is not None and not str(paths[0]).endswith("_rpc.txt"):
                model, regen_rms = regenerate_rpc(sn, h_range_m=getattr(sn, "height_range_m", None) or h_range_m)
                p = d / f"{im.id}_rpc.txt"
                write_rpc_txt(model, p)
                paths.append(p)
            if details:
                how = ("adjusted model" if im.sensor != "rpc" else
                       "correction folded exactly" if im.refit_rms_px == 0 else "re-fitted RPC")
                out[im.id] = {"files": paths, "how": how, "refit_rms_px": float(im.refit_rms_px),
                              "regenerated_rpc_rms_px": None if regen_rms is None else float(regen_rms)}
            else:
                out[im.id] = paths if rpc else paths[0]
        return out


# ================================================================ the adjustment
def _gauss_newton(lin_fn, cost_fn, values, *, max_iter, rel_tol=0.0, step_tol=0.0, max_halvings=30,
                  quadratic_sigma=1e-3, predict=False):
    """Gauss-Newton with step halving on callables; returns (values, iterations, converged).

    Converged when the Gauss-Newton step is shorter than ``step_tol`` in the metric of the
    normal matrix, sqrt(delta' N delta) (twice the decrease the linear model predicts), which bounds every parameter's move by ``step_tol`` of its standard deviation
    (|delta_i| <= sigma_i sqrt(delta' N delta)); or when the cost decreases by less than
    ``rel_tol`` x cost; or when no step length decreases it (the minimum to float precision).
    ``predict`` (plain least squares, quadratically convergent): also converged when the next
    step predicted from the last two, s_k^3 / s_(k-1)^2, is below ``step_tol`` while both are
    in the quadratic regime (s_(k-1) <= 0.1; saves the last iteration, whose step would be
    that small).
    """
    err = cost_fn(values)
    if not np.isfinite(err):
        raise ValueError("the initial values cannot be evaluated (points outside an image or behind a camera)")
    prev = None
    for it in range(1, int(max_iter) + 1):
        lin = lin_fn(values)
        delta = lin.optimize()
        # delta' N delta = delta' A' b = -delta . gradient at zero (no cancellation)
        step_sigma = float(np.sqrt(max(-delta.dot(lin.gradientAtZero()), 0.0)))
        step = 1.0
        for _ in range(int(max_halvings) + 1):
            trial = values.retract(delta if step == 1.0 else delta.scale(step))
            new = cost_fn(trial)
            # a step this short is in the quadratic regime: its predicted decrease (step_sigma^2 / 2)
            # is below the evaluation noise of the cost (the pushbroom's imaging-time solve leaves
            # ~1e-10 px per point), so it is taken without the test
            if new <= err or step_sigma <= quadratic_sigma:
                break
            step *= 0.5
        else:
            return values, it, True  # no decrease: at the minimum to float precision
        dec = max(err - new, 0.0)
        values, err = trial, new
        if step == 1.0 and step_sigma <= step_tol:
            return values, it, True
        if (predict and step == 1.0 and prev is not None and prev <= 1e-1 and step_sigma < prev
                and step_sigma**3 <= step_tol * prev**2):
            return values, it, True
        prev = step_sigma if step == 1.0 else None
        if rel_tol > 0 and dec <= rel_tol * max(err, np.finfo(float).tiny):
            return values, it, True
    return values, int(max_iter), False


def _two_sided_chi2(x, dof):
    from scipy.stats import chi2

    if dof <= 0 or not np.isfinite(x):
        return float("nan")
    return float(2.0 * min(chi2.cdf(x, dof), chi2.sf(x, dof)))


def triangulate(block: Block, *, variance_components: str = "off", **options) -> TriangulationResult:
    """Adjust a multi-sensor block with blunder detection, and estimate how well each image's
    measurements were weighted.

    Parameters
    ----------
    block : Block
    variance_components : {"off", "test", "always"}
        The variance factor (measurement sigma over the assumed one, squared) of each
        sensor kind's measurements ("frame measurements", "rpc measurements", ...) is
        estimated from the residuals and redundancy numbers of the adjustment and reported
        (`estimation.variance_components`), with a warning where the data contradict the
        assumed sigma. "off" (default) keeps the assumed sigmas: the covariances are
        a-priori. "test" re-runs the whole adjustment, blunder detection included, with the
        contradicted groups' sigmas scaled, until the estimates settle (Helmert iteration,
        a few re-runs), and "always" does so for every group with the degrees of freedom;
        the covariances are then a-posteriori. The priors (image, IO and GCP rows) are
        estimated as one group and never reweighted. Groups are per sensor kind, not per
        image: images that share every tie point separate their sigmas poorly (on a
        three-image toy block per-image factors, iterated, drifted to 0.03 where the truth
        was 0.09, and the check points came out overconfident), while a kind's images
        pooled are well determined.
    **options
        As `adjust_block` (robust stage, snooping, solver, backend, threads, ...).

    Returns
    -------
    TriangulationResult
        With ``variance_components``, ``covariance_basis`` and ``warnings``.
    """
    from . import variance_components as vce

    if variance_components not in vce.MODES:
        raise ValueError(f"`variance_components` must be one of {', '.join(vce.MODES)}, "
                         f"got {variance_components!r}")
    kinds = sorted({im.sensor for im in block.images})
    kind_of = np.array([kinds.index(im.sensor) for im in block.images], int)
    M = len(kinds)
    groups = [f"{k} measurements" for k in kinds] + ["priors"]

    def solve(scales, previous):
        b = block
        if np.any(scales[:M] != 1.0):
            o = block.observations
            b = dataclasses.replace(block, observations=dataclasses.replace(
                o, sigma_px=o.sigma_px * np.sqrt(scales[:M][kind_of[o.image]])))
        out = adjust_block(b, **options)
        return (out, *out._group_stats)

    state, _, comps = vce.estimate(solve, groups, mode=variance_components, report_only=[M])
    out = state[0]
    applied = [c.group for c in comps if c.applied]
    contradicted = [c.group for c in comps if not c.applied and c.p_value < vce.ALPHA]
    basis = ("a-posteriori: the sigmas of " + ", ".join(applied) + " were estimated (variance components)"
             if applied else "a-priori: the assumed sigmas")
    if contradicted:
        basis += "; the data contradict the assumed sigmas of " + ", ".join(contradicted) + " (not reweighted)"
    warn = list(out.warnings)
    if not np.any(block.points.role == "gcp"):
        warn.append("weak datum: no ground control; the absolute position of the block rests on the image "
                    "parameters' a-priori sigmas alone")
    for c in comps:
        if np.isfinite(c.p_value) and c.p_value < vce.ALPHA:
            how = ("the covariances use the estimated sigmas" if c.applied else
                   "the covariances use the assumed sigmas (re-run with variance_components='test' to "
                   "reweight)" if c.group != "priors" else "priors are reported, not reweighted")
            warn.append(f"{c.group}: variance factor {c.factor:.3g} +- {c.sd:.2g} (sigmas {c.sigma_scale:.3g} x the "
                        f"assumed; p = {c.p_value:.2g}): {how}")
    if np.isfinite(out.chi2_p_value) and out.chi2_p_value < vce.ALPHA and not applied:
        warn.append(f"a-posteriori variance factor {out.variance_factor:.3g} (dof {out.dof}, p = "
                    f"{out.chi2_p_value:.2g}) is far from 1: the assumed sigmas do not fit the residuals")
    return dataclasses.replace(out, variance_components=comps, covariance_basis=basis, warnings=tuple(warn))


def adjust_block(
    block: Block,
    *,
    robust: str | None = "huber",
    robust_k: float | None = None,
    snooping_alpha: float | None = 0.001,
    test: str = "chi2",
    rejection: str = "per-point",
    max_rounds: int = 20,
    max_iter: int = 50,
    step_tol: float = 1e-6,
    robust_rel_tol: float = 1e-4,
    robust_step_tol: float = 3.0,
    robust_max_iter: int = 4,
    margin_rows: float = 50.0,
    rank_rtol: float = 1e-10,
    test_rank_rtol: float = 1e-8,
    solver: str = "batch",
    backend: str = "schur",
    refit: bool = True,
    numba_threads: int | None = 1,
    blas_threads: int | None = 1,
    progress=None,
) -> TriangulationResult:
    """Adjust a multi-sensor block with blunder detection (one adjustment; `triangulate` adds the
    variance components and may re-run it with estimated sigmas).

    Parameters
    ----------
    block : Block
    robust : {"huber", "cauchy"} or None
        M-estimator of the first stage (`estimation.blunders`); None skips it.
    robust_k : float, optional
        Its threshold in sigmas (default `estimation.blunders.DEFAULT_ROBUST_K`).
    snooping_alpha : float or None
        Significance level of each observation test, in (0, 1). None: no
        testing; the result is plain least squares over all observations
        (started from the robust solution).
    test : {"chi2", "w"}
        The 2-D chi-square of each observation, or Baarda's w per coordinate.
    rejection : {"per-point", "worst"}
        Observations removed per round (`estimation.blunders.select_rejections`).
    max_rounds : int
        Cap on snooping rounds (plain adjustments); ``clean`` is False when
        it is reached with significant tests left.
    max_iter : int
        Cap on Gauss-Newton iterations per adjustment.
    step_tol : float
        Plain adjustments converge when a full Gauss-Newton step moves every
        parameter by less than ``step_tol`` of its standard deviation (the
        step's length in the metric of the normal matrix; dimensionless).
        A criterion on the cost would stop early along weak directions: a
        move of d sigmas changes the cost by only d^2 / 2, and the cost of a
        pushbroom block carries ~1e-8 of evaluation noise (its imaging-time
        solve), which also sets a floor of ~1e-8 on the step length: the
        default leaves a margin above it. Convergence being quadratic, the
        step after one of 1e-6 would be ~1e-12 plus that noise.
    robust_rel_tol, robust_step_tol, robust_max_iter : float, float, int
        The robust stage converges when its cost decreases by less than
        ``robust_rel_tol`` x cost in a step, or when a full step moves every
        parameter by less than ``robust_step_tol`` of its (reweighted)
        standard deviation, or stops at ``robust_max_iter`` iterations
        (defaults 1e-4, 3 sigmas, 4). It is iteratively reweighted least
        squares, linearly convergent, and only has to reach the basin: its
        solution is screened, and the result is the plain adjustment of the
        observations the screening keeps. Measured on simulated blocks with
        2 % blunders of 5-50 px (`studies.rigorous_blocks`, 3 seeds each:
        frame 20 images / 10,000 points, pushbroom 10 / 4,000, ephemeris
        5 / 3,000), 3, 4, 5, 6 and 10 robust iterations found the same
        blunders (96.2-96.9 %) with the same false alarms (0.14-0.16 %,
        within one observation), and the same parameter and tie-point NEES.
    margin_rows : float
        Pushbroom lines beyond the image edges where the EO polynomial is
        extrapolated while points and EO move (pixels of row).
    rank_rtol : float
        Relative eigenvalue (Jacobi-scaled reduced information of the image
        parameters) below which a combination counts as undetermined.
    test_rank_rtol : float
        Eigenvalues of an observation's whitened residual covariance below
        this count as untested directions (`observation_tests`).
    solver : {"batch", "graph"}
        Linearise in vectorised numpy per image (default) or through the
        CustomFactor graph of `build_graph` (`factors.sensor_factors`; slow,
        the reference path).
    backend : {"schur", "gtsam"}
        With ``solver="batch"``: the linear system of each iteration and the
        final covariances from the numpy Schur complement of the 3 x 3 point
        blocks (default: built from the pairs of rays of each point, dense
        Cholesky of the reduced camera system, every covariance and
        redundancy number from the same factorisation; `estimation.block_schur`),
        or from GTSAM (JacobianFactors eliminated, points first;
        ``gtsam.Marginals``; the cross-check, and slower on large blocks).
        The two agree to ~1e-9 relative.
    refit : bool
        RPC images whose compensation does not fold exactly are re-fitted
        (`estimation.refinement.refit_compensated`) for the adjusted model.
    numba_threads : int or None
        Threads of the compiled (numba, ``parallel=True``) RPC kernels during
        the call, restored afterwards (numba's setting is per calling
        thread). The batches here are one image's observations (hundreds of
        points), where starting threads costs more than it saves: 150 points
        took 12 us on one thread and 9 ms on two on a loaded 2-core machine.
        None keeps numba's setting.
    blas_threads : int or None
        Threads of the BLAS libraries during the call (threadpoolctl),
        restored afterwards: the reduced camera system is a few hundred
        columns, where a second thread on a loaded 2-core machine made a
        300 x 300 Cholesky take 0.5 s instead of milliseconds. None keeps
        the setting.
    progress : callable(str), optional
        Called with a one-line summary after each round of adjustment and tests.

    Returns
    -------
    TriangulationResult

    Raises
    ------
    ValueError
        Bad options, tie or check points with fewer than two observations,
        initial values that cannot be evaluated.
    RankDeficiencyError
        The block (with its priors and GCPs) leaves combinations of the image
        parameters undetermined; ``directions`` names them.

    Notes
    -----
    Robust stage (screening): minimise sum rho(|v_i| / sigma_i) + priors;
    hold the image parameters at that solution, re-intersect every point by
    plain least squares from its rays, test each observation with that
    point-wise redundancy R_i = I - A_i U_p^-1 A_i' (`estimation.blunders`),
    remove the worst significant one per point, and repeat until no test is
    significant. The robust solution keeps the image parameters free of the
    blunders, and the point-wise least squares restores the property that
    a single blunder has the largest statistic among the rays of its point.
    (On the simulated block of the tests, 10 % blunders of 5-50 px: testing
    the first plain solution rejected 87 of 749 good observations, the
    blunders having biased the image parameters by pixels; testing the
    robust residuals directly 21, the robust point sometimes following the
    blunder; this screening none, with all blunders found.)
    Plain stage: rounds of plain least squares with the full redundancy
    (Schur complement) until no test is significant; its last adjustment is
    the result.
    Covariances come from the final plain adjustment (the Schur formulas, or
    ``gtsam.Marginals`` on its linear system with ``backend="gtsam"``); the
    redundancy numbers from the Schur complement of the point blocks (numpy).
    """
    if not isinstance(block, Block):
        raise TypeError(f"`block` must be a Block, got {type(block).__name__}")
    if robust is not None and robust not in ("huber", "cauchy"):
        raise ValueError(f"`robust` must be 'huber', 'cauchy' or None, got {robust!r}")
    if snooping_alpha is not None and not (isinstance(snooping_alpha, (int, float)) and 0 < snooping_alpha < 1):
        raise ValueError(f"`snooping_alpha` must be in (0, 1) or None, got {snooping_alpha!r}")
    if test not in TESTS:
        raise ValueError(f"`test` must be one of {TESTS}, got {test!r}")
    if rejection not in REJECTION_SCHEMES:
        raise ValueError(f"`rejection` must be one of {REJECTION_SCHEMES}, got {rejection!r}")
    if solver not in ("batch", "graph"):
        raise ValueError(f"`solver` must be 'batch' or 'graph', got {solver!r}")
    if backend not in ("gtsam", "schur"):
        raise ValueError(f"`backend` must be 'gtsam' or 'schur', got {backend!r}")
    for name, v in (("max_rounds", max_rounds), ("max_iter", max_iter), ("robust_max_iter", robust_max_iter)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"`{name}` must be an integer >= 1, got {v!r}")
    for name, v in (("robust_rel_tol", robust_rel_tol), ("robust_step_tol", robust_step_tol)):
        if not (isinstance(v, (int, float)) and v >= 0):
            raise ValueError(f"`{name}` must be a number >= 0, got {v!r}")
    if not (margin_rows >= 0):
        raise ValueError(f"`margin_rows` must be >= 0, got {margin_rows!r}")
    if numba_threads is not None and (isinstance(numba_threads, bool) or not isinstance(numba_threads, (int, np.integer))
                                      or numba_threads < 1):
        raise ValueError(f"`numba_threads` must be an integer >= 1 or None, got {numba_threads!r}")
    if blas_threads is not None and (isinstance(blas_threads, bool) or not isinstance(blas_threads, (int, np.integer))
                                     or blas_threads < 1):
        raise ValueError(f"`blas_threads` must be an integer >= 1 or None, got {blas_threads!r}")
    est = robust_estimator(robust, robust_k) if robust is not None else None
    with _numba_threads(numba_threads), _blas_threads(blas_threads):
        return _triangulate(block, est, snooping_alpha, test, rejection, max_rounds, max_iter, step_tol,
                            (robust_rel_tol, robust_step_tol), robust_max_iter, margin_rows, rank_rtol, test_rank_rtol,
                            solver, refit, backend, progress)


@contextlib.contextmanager
def _blas_threads(n):
    if n is None:
        yield
        return
    import scipy.linalg  # noqa: F401 (load scipy's BLAS before limiting it)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=int(n), user_api="blas"):
        yield


@contextlib.contextmanager
def _numba_threads(n):
    if n is None:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _triangulate(block, est, snooping_alpha, test, rejection, max_rounds, max_iter, step_tol, robust_rel_tol,
                 robust_max_iter, margin_rows, rank_rtol, test_rank_rtol, solver, refit, backend="gtsam",
                 progress=None):
    timings = dict.fromkeys(TIMING_PHASES, 0.0)
    clock = _PhaseClock(timings)
    with clock("setup"):
        prob = _Problem(block, margin_rows, backend if solver == "batch" else "gtsam")
        schur = solver == "batch" and backend == "schur"
        # the numpy path keeps its priors as vectors (`_Problem.prior_error`): no factor graphs
        cam_priors, gcp_priors = ((gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()) if schur
                                  else prob.prior_graphs())
        priors = gtsam.NonlinearFactorGraph()
        priors.push_back(cam_priors)
        priors.push_back(gcp_priors)
        K = prob.n_obs
        active = np.ones(K, bool)
    with clock("initial_points"):
        values = _initial_values(prob, active, as_state=schur)
    with clock("rank_check"):
        prob.check_determined(values, active, cam_priors, rank_rtol, est if schur else None)

    def adjust(values, active, estimator, tol, n_iter):
        if solver == "batch" and backend == "schur":
            lin = lambda v: prob.schur_system(v, active, estimator, cam_priors)  # noqa: E731
            cost = lambda v: prob.cost_linearized(v, active, estimator, cam_priors)  # noqa: E731
        elif solver == "batch":
            lin = lambda v: prob.linearize(v, active, estimator, priors)  # noqa: E731
            cost = lambda v: prob.cost(v, active, estimator, priors)  # noqa: E731
        else:
            g = prob.graph(active, estimator, priors)
            lin = g.linearize

            def cost(v):
                try:
                    return g.error(v)
                except RuntimeError:
                    return np.inf
        try:
            if estimator is None:
                return _gauss_newton(lin, cost, values, step_tol=tol, max_iter=n_iter, predict=True)
            return _gauss_newton(lin, cost, values, rel_tol=tol[0], step_tol=tol[1], max_iter=n_iter)
        except RuntimeError as exc:
            if "ndeterminant" not in str(exc):  # not GTSAM's IndeterminantLinearSystemException
                raise
            prob.check_determined(values, active, cam_priors, rank_rtol)
            raise RankDeficiencyError(f"the linear system is singular ({exc})", []) from exc

    iterations = 0
    rejected, dropped = [], []
    unlocatable = set()  # points whose blunder could not be located: rejected whole
    rounds, clean = 0, False
    stage = "robust" if est is not None else "plain"
    P_ids, I_ids = block.points.ids, [im.id for im in block.images]
    screen_again = False  # a screening round after rejections: image parameters held, no re-adjustment
    while True:
        robust_now = stage == "robust"
        if not screen_again:
            with clock("adjustment"):
                values, it, converged = adjust(values, active, est if robust_now else None,
                                               robust_rel_tol if robust_now else step_tol,
                                               robust_max_iter if robust_now else max_iter)
            iterations += it
        screen_again = False
        rounds += 1
        with clock("tests"):
            if robust_now:
                res, Rb, act, tests = prob.local_statistics(values, active, test, test_rank_rtol)
            else:
                res, Rb, act, tests = prob.statistics(values, active, cam_priors, test, test_rank_rtol)
        sel = np.zeros(0, int)
        if snooping_alpha is not None:
            sel = select_rejections(tests.log_p, block.observations.point[act], snooping_alpha, scheme=rejection)
        if progress is not None:
            progress(f"round {rounds} ({stage} least squares): {iterations} iterations so far, "
                     f"{len(rejected)} observation(s) rejected, {sel.size} more to reject")
        if sel.size == 0:
            if robust_now:
                stage = "plain"  # robust screening done: the final rounds are plain least squares
                values = _screened_start(prob, values, active)
                continue
            clean = snooping_alpha is not None
            break
        if rounds >= max_rounds:
            if robust_now:  # the result must still be a plain adjustment
                stage = "plain"
                values = _screened_start(prob, values, active)
                continue
            break
        # a blunder that cannot be told from another ray of its point: the whole point goes
        grp = block.observations.point[act]
        amb = ambiguous_points(sel, tests.statistic, tests.dof, grp, test)
        unlocatable.update(int(p) for p in amb)
        whole = np.isin(grp, amb)
        for j in np.union1d(sel, np.flatnonzero(whole)):
            i = int(act[j])
            rejected.append(RejectedObservation(
                index=i, point_id=P_ids[block.observations.point[i]], image_id=I_ids[block.observations.image[i]],
                col_px=float(prob.meas[i, 0]), row_px=float(prob.meas[i, 1]), residual_px=res[i].copy(),
                statistic=float(tests.statistic[j]), dof=int(tests.dof[j]), p_value=float(tests.p_value[j]),
                redundancy=float(tests.redundancy[j]), round=rounds, stage=stage, located=not whole[j]))
            active[i] = False
        screen_again = robust_now
        # tie and check points left with fewer than two rays are no longer determined
        n_rays = np.bincount(block.observations.point[active], minlength=prob.n_pts)
        for p in np.flatnonzero((n_rays < 2) & (block.points.role != "gcp")):
            k = prob.point_keys[p]
            if k is not None and values.exists(k):
                left = np.flatnonzero(active & (block.observations.point == p))
                active[left] = False
                dropped.extend(int(i) for i in left)
                values.erase(k)
        if not robust_now:  # the points that lost a ray, re-intersected: the next round's first step is the cameras'
            hit = np.zeros(prob.n_pts, bool)
            hit[block.observations.point[act[sel]]] = True
            values = _reintersected(prob, values, active, hit)
    if snooping_alpha is None:
        clean = True

    with clock("results"):
        out = _result(prob, block, values, active, priors, cam_priors, res, Rb, act, tests, rejected, dropped,
                      iterations, converged, rounds, clean, test, refit, unlocatable,
                      0.001 if snooping_alpha is None else snooping_alpha)
    return dataclasses.replace(out, timings_s=dict(timings))


class _PhaseClock:
    """``with clock(phase):`` adds the block's wall time (s) to ``timings[phase]``."""

    def __init__(self, timings):
        self.timings = timings

    @contextlib.contextmanager
    def __call__(self, phase):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[phase] += time.perf_counter() - t0


def _reintersected(prob, values, active, hit):
    """``values`` with the present points of ``hit`` (N,) bool re-intersected from their active
    rays, the image parameters held (`_Problem._refine_points`)."""
    todo = prob.present(values) & hit
    if not todo.any():
        return values
    return _with_points(prob, values, prob._refine_points(values, active, prob.point_array(values), todo), todo)


def _with_points(prob, values, P, todo):
    """A copy of ``values`` (`BlockState` or ``gtsam.Values``) with the points ``todo`` at P (N, 3)."""
    if isinstance(values, BlockState):
        pts = values.points.copy()
        pts[todo] = P[todo]
        return BlockState(values.layout, values.cam, pts, values.present.copy())
    out = gtsam.Values(values)
    for i in np.flatnonzero(todo):
        out.update(prob.point_keys[i], np.asarray(P[i], float))
    return out


def _screened_start(prob, values, active):
    """The plain stage's start after the robust screening: the robust solution's
    image parameters, each point re-intersected by least squares from its kept rays (the last
    `_Problem.local_statistics`). The plain stage's first step would otherwise make that move
    itself (on the 50-image frame block, 971 sigma of its length)."""
    sc = prob._screened
    if sc is None or sc[0] is not values or not np.array_equal(sc[1], active):
        return values
    return _with_points(prob, values, sc[2], prob.present(values))


def _result(prob, block, values, active, priors, cam_priors, res, Rb, act, tests, rejected, dropped,
            iterations, converged, rounds, clean, test, refit, unlocatable=(), reliability_alpha=0.001):
    from .accuracy import ce90_empirical, ce90_predicted, le90_empirical, le90_predicted, rmse
    from .fitting import regenerate_rpc

    frame = prob.frame
    K = prob.n_obs
    marg = prob.marginals(values, active, priors, cam_priors)
    # --- image and IO parameters, joint
    cam_keys = prob.cam_keys
    jm = marg.jointMarginalCovariance(gtsam.KeyVector(cam_keys))
    T = {}
    blocks_T = []
    imgs = []
    for m, im in enumerate(prob.images):
        k = prob.image_keys[m]
        adj = prob.sensor_at(m, values)
        Tm = np.eye(prob.image_dims[m])
        blocks_T.append(Tm)
        cov = jm.at(k, k)
        refit_rms = 0.0
        model = adj.model
        if model is None and refit:
            try:
                model, refit_rms = regenerate_rpc(adj)
            except ValueError:
                model = None
        if model is None:
            refit_rms = float("nan")
        imgs.append(ImageAdjustment(im.id, im.sensor, tuple(adj.param_names), np.array(adj.params, dtype=float),
                                    prob.nominal[m].copy(), cov, prob.image_sigmas[m], model, float(refit_rms),
                                    tuple(adj.param_units), adj))
    groups = []
    for j, g in enumerate(block.io_groups):
        k = prob.group_keys[g.name]
        blocks_T.append(np.eye(prob.group_dims[j]))
        groups.append(IOAdjustment(g.name, g.free, np.asarray(values.atVector(k), float), prob.group_nominal[j].copy(),
                                   jm.at(k, k), prob.group_sigmas[j],
                                   tuple(im.id for im in block.images if im.io_group == g.name)))
    C = prob.n_cam
    cov_params = np.zeros((C, C))
    offs = prob.cam_offsets
    for a, ka in enumerate(cam_keys):
        for b, kb in enumerate(cam_keys):
            cov_params[offs[a]:offs[a + 1], offs[b]:offs[b + 1]] = blocks_T[a] @ jm.at(ka, kb) @ blocks_T[b].T
    params = np.concatenate([im.values for im in imgs] + [g.values for g in groups])
    weak = []
    for m, im in enumerate(imgs):
        if im.prior_sigmas is not None:
            names = [f"{im.id}.{n}" for n in im.param_names]
            weak += prior_dominated_directions(im.cov, im.prior_sigmas, names, im.id)
    for g in groups:
        if g.prior_sigmas is not None:
            weak += prior_dominated_directions(g.cov, g.prior_sigmas, [f"{g.name}.{n}" for n in g.param_names], g.name)
    param_names = tuple(f"{im.id}.{n}" for im in imgs for n in im.param_names) + tuple(
        f"{g.name}.{n}" for g in groups for n in g.param_names)
    # --- points
    P_enu = prob.point_array(values)
    N = prob.n_pts
    lon, lat, h = (np.full(N, np.nan) for _ in range(3))
    ok = np.all(np.isfinite(P_enu), axis=1)
    if ok.any():
        lon[ok], lat[ok], h[ok] = frame.enu2geodetic(P_enu[ok])
    covs = np.full((N, 3, 3), np.nan)
    covs[prob.exact] = 0.0
    have = prob.present(values)
    if have.any():
        if isinstance(marg, _SchurMarginals):
            C_frame = marg.point_covariances()[have]
        else:
            C_frame = np.array([marg.marginalCovariance(prob.point_keys[i]) for i in np.flatnonzero(have)])
        R = enu_rotation(lon[have], lat[have]) @ frame.rotation.T
        covs[have] = R @ C_frame @ np.swapaxes(R, -1, -2)
    # --- observations
    all_res = np.full((K, 2), np.nan)
    st = prob._stats
    need = np.ones(K, bool)
    if st is not None and st[0] is values and np.array_equal(st[1], active):
        all_res[active] = st[2]["res"][active]  # the last statistics' residuals, at these values
        need = ~active
    for m in range(len(prob.images)):
        idx = prob.by_image[m]
        idx = idx[need[idx] & np.all(np.isfinite(P_enu[block.observations.point[idx]]), axis=1)]
        if idx.size:
            try:
                all_res[idx] = prob.image_rows(m, values, P_enu[block.observations.point[idx]], idx, False)[0]
            except _ProjectionFailure:
                used = idx[active[idx]]
                if used.size:
                    all_res[used] = prob.image_rows(m, values, P_enu[block.observations.point[used]], used, False)[0]
    status = np.full(K, "used", dtype=object)
    status[[r.index for r in rejected]] = "rejected"
    status[list(dropped)] = "dropped"
    red = np.full(K, np.nan)
    stat = np.full(K, np.nan)
    pval = np.full(K, np.nan)
    dof_t = np.full(K, -1, int)
    red[act], stat[act], pval[act], dof_t[act] = tests.redundancy, tests.statistic, tests.p_value, tests.dof
    record = ObservationRecord(status, all_res, red, stat, pval, dof_t, test)
    used = np.flatnonzero(active)
    rms = float(np.sqrt(np.mean(all_res[used] ** 2))) if used.size else float("nan")
    # --- variance factor
    n_unknowns = C + 3 * int(prob.present(values).sum())
    dof = 2 * used.size + prob.n_prior_rows() - n_unknowns
    # 2 x the cost at the solution (`_Problem.cost` without a robust estimator), from its residuals
    prior_err = prob.prior_error(values) if isinstance(values, BlockState) else priors.error(values)
    vtpv = float(np.sum((all_res[used] / prob.sigma[used, None]) ** 2)) + 2.0 * prior_err
    vf = vtpv / dof if dof > 0 else float("nan")
    # --- per group (each image's measurements; all priors) the whitened squared residuals, the
    # redundancy (sum of the used observations' redundancy numbers; the priors' is the rest of dof)
    # and the rows, for the variance components (`estimation.variance_components`)
    kinds = sorted({im.sensor for im in block.images})
    kind_of = np.array([kinds.index(im.sensor) for im in block.images], int)
    G = len(kinds)
    img_u = kind_of[block.observations.image[used]]
    wss_u = np.sum((all_res[used] / prob.sigma[used, None]) ** 2, axis=1)
    r_img = np.bincount(img_u, red[used], G)
    group_stats = (np.append(np.bincount(img_u, wss_u, G), 2.0 * prior_err),
                   np.append(r_img, max(dof - r_img.sum(), 0.0)),
                   np.append(2 * np.bincount(img_u, minlength=G), prob.n_prior_rows()))
    # --- check points
    chk = np.flatnonzero((block.points.role == "check") & ok)
    check, nees_j, nees_dof, nees_p = None, float("nan"), 0, float("nan")
    if chk.size:
        known = prob.known_enu[chk]
        Rs = enu_rotation(lon[chk], lat[chk]) @ frame.rotation.T
        err = (Rs @ (P_enu[chk] - known)[..., None])[..., 0]
        cc = covs[chk]
        nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cc), err)
        keys = [prob.point_keys[i] for i in chk]
        jmc = marg.jointMarginalCovariance(gtsam.KeyVector(keys))
        n = len(keys)
        Cj = np.zeros((3 * n, 3 * n))
        for a in range(n):
            for b in range(n):
                Cj[3 * a:3 * a + 3, 3 * b:3 * b + 3] = Rs[a] @ jmc.at(keys[a], keys[b]) @ Rs[b].T
        check = CheckPointStats(
            ids=tuple(block.points.ids[i] for i in chk), errors_enu_m=err, cov_enu_m2=cc,
            rmse_enu_m=rmse(err, axis=0), ce90_m=ce90_empirical(err[:, 0], err[:, 1]),
            le90_m=le90_empirical(err[:, 2]), ce90_pred_m=float(np.mean(ce90_predicted(cc[:, :2, :2]))),
            le90_pred_m=float(np.mean(le90_predicted(cc[:, 2, 2]))), nees=nees, joint_cov_enu_m2=0.5 * (Cj + Cj.T))
        e = err.ravel()
        nees_j = float(e @ np.linalg.solve(Cj, e))
        nees_dof = 3 * n
        nees_p = _two_sided_chi2(nees_j, nees_dof)
    msg = (f"{used.size} observations used, {len(rejected)} rejected, {len(dropped)} dropped in {rounds} round(s); "
           f"variance factor {vf:.3f} (dof {dof}); " + ("clean" if clean else "significant tests remain")
           + ("" if converged else "; the last adjustment did not converge"))
    # external reliability: the largest NEES shift of each point an undetected blunder in one of
    # its rays could cause (from the last statistics' factorisation, at these values)
    reliability = np.full(prob.n_pts, np.nan)
    st = prob._stats
    if st is not None and st[0] is values and np.array_equal(st[1], active):
        nb_s, red_s = st[2], st[3]
        dof_obs = np.zeros(K, int)
        dof_obs[act] = tests.dof
        var_pts = nb_s["var"]
        Ci = np.zeros((prob.n_pts, 3, 3))  # every point's inverse covariance, once
        Cv = red_s.point_covariances()[var_pts]
        try:
            Ci[var_pts] = inv_sym3(Cv)
        except np.linalg.LinAlgError:
            Ci[var_pts] = np.linalg.inv(Cv)
        for r, B in zip(nb_s["rows"], red_s.point_effects()):
            sel_r = var_pts[r.points]
            if not sel_r.any():
                continue
            pts_r, obs_r, B = r.points[sel_r], r.obs[sel_r], B[sel_r]
            H = np.swapaxes(B, 1, 2) @ Ci[pts_r] @ B
            rel = external_reliability(Rb[obs_r], 0.5 * (H + np.swapaxes(H, 1, 2)), dof_obs[obs_r],
                                       alpha=reliability_alpha)
            np.fmax.at(reliability, pts_r, rel)
    # points whose blunder was only detected (rejected whole), and points a rejection left with two
    # rays (a further blunder in either could not be located, and along the epipolar line not seen)
    P_ids = block.points.ids
    unloc_ids = tuple(P_ids[p] for p in sorted(unlocatable))
    n_rays = np.bincount(block.observations.point[active], minlength=prob.n_pts)
    touched = np.zeros(prob.n_pts, bool)
    touched[[block.observations.point[r.index] for r in rejected]] = True
    # unverifiable: a blunder in a direction no test sees would move the point (two rays: along
    # their epipolar line), or a rejection left it two rays
    blind = np.isinf(reliability) | (touched & (n_rays == 2))
    unverifiable_ids = tuple(P_ids[p] for p in np.flatnonzero(blind & ~prob.exact & (block.points.role != "gcp")))
    finite_rel = reliability[np.isfinite(reliability)]
    if unloc_ids:
        msg += (f"; {len(unloc_ids)} point(s) with a blunder that cannot be located among their rays, "
                f"rejected whole: {list(unloc_ids[:10])}")
    if unverifiable_ids:
        msg += (f"; {len(unverifiable_ids)} point(s) unverifiable (a blunder in one of their rays could move them "
                f"unseen: two rays, or left with two by a rejection), e.g. {list(unverifiable_ids[:5])}")
    if finite_rel.size:
        msg += (f"; external reliability: an undetected blunder (power 0.8) could move a point by up to "
                f"{np.sqrt(np.median(finite_rel)):.1f} of its sigmas (median over points; "
                f"largest {np.sqrt(finite_rel.max()):.1f})")
    if weak:
        msg += (f"; {len(weak)} parameter combination(s) determined mainly by their priors, e.g. "
                + "; ".join(f"[{w.description}] (posterior/prior variance {w.variance_ratio:.2f})" for w in weak[:3]))
    return TriangulationResult(
        frame=frame, images=tuple(imgs), io_groups=tuple(groups), param_names=param_names, params=params,
        cov_params=cov_params, point_ids=tuple(block.points.ids), point_role=block.points.role.copy(),
        points_lon_lat_h=np.column_stack([lon, lat, h]), points_enu_m=P_enu, points_cov_enu_m2=covs,
        observations=record, residual_rms_px=rms, variance_factor=float(vf), dof=int(dof),
        chi2_p_value=_two_sided_chi2(vtpv, dof), iterations=int(iterations), converged=bool(converged),
        rounds=int(rounds), clean=bool(clean), check=check, check_nees_joint=nees_j, check_nees_dof=nees_dof,
        check_nees_p_value=nees_p, rejected=tuple(rejected), dropped=tuple(dropped), message=msg,
        prior_dominated=tuple(weak), unlocatable_points=unloc_ids, unverifiable_points=unverifiable_ids,
        points_reliability=reliability, _group_stats=group_stats,
        keys=_keys(prob), values=values.to_values() if isinstance(values, BlockState) else values,
        _marginals=marg, _tangent_to_eo=T)
