"""Sensor models behind one interface (`Sensor`), and the registry of sensor kinds.

Every sensor model of the package implements `Sensor` once, in its own
module: adjustable parameters with names, units and default a-priori sigmas,
batched projection with the Jacobians w.r.t. the ground point and the
parameters, parameter update, localisation at a height, support-file I/O.
`estimation` is written against the interface only; a kind registered here
(`register_sensor`) can be named in block files.

=============  ===============================================================
kind           adapter (module)
=============  ===============================================================
``rpc``        `RPCSensor`: RPC + image-space compensation (`rpc_sensor`)
``frame``      `FrameSensor`: collinearity, EO + shareable IO (`frame_sensor`)
``pushbroom``  `PushbroomSensor`: polynomial EO in time (`pushbroom_sensor`)
``ephemeris``  `EphemerisSensor`: DigitalGlobe ephemeris + quaternions, 23
               corrections (`ephemeris_sensor`)
``orbit``      `OrbitSensor`: Keplerian orbit, 26 parameters (`orbit_sensor`)
``csm``        `CSMSensor`: usgscsm line scanner (16 parameters) or frame
               camera (position, rotation), any body (`csm_sensor`)
=============  ===============================================================

Imports only `factors` modules (never gtsam, never `estimation`).
"""

from __future__ import annotations

from .base import (
    PROJECTION_STATUS,
    Sensor,
    SensorBase,
    SensorProjection,
    as_points,
    parameter_index,
    partial_sigmas,
)
from .csm_sensor import CSMSensor
from .ephemeris_sensor import EphemerisSensor
from .frame_sensor import DEFAULT_FRAME_EO_SIGMAS, FrameSensor
from .orbit_sensor import OrbitSensor
from .pushbroom_sensor import PushbroomSensor, default_pushbroom_eo_sigmas
from .rpc_sensor import RPCSensor

__all__ = [
    "PROJECTION_STATUS",
    "Sensor",
    "SensorBase",
    "SensorProjection",
    "as_points",
    "partial_sigmas",
    "parameter_index",
    "RPCSensor",
    "FrameSensor",
    "PushbroomSensor",
    "EphemerisSensor",
    "OrbitSensor",
    "CSMSensor",
    "DEFAULT_FRAME_EO_SIGMAS",
    "default_pushbroom_eo_sigmas",
    "SENSOR_KINDS",
    "register_sensor",
    "sensor_class",
    "make_sensor",
    "read_sensor",
]

SENSOR_KINDS: dict = {}
"""kind -> adapter class (``from_model(model, frame, **options)``, ``read_support(path)``,
``OPTIONS``, ``support_suffix``)."""


def register_sensor(cls):
    """Register an adapter class under its ``kind`` (usable as a decorator); returns ``cls``."""
    kind = getattr(cls, "kind", None)
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"a sensor class needs a non-empty string `kind`, got {kind!r}")
    for attr in ("from_model", "read_support"):
        if not callable(getattr(cls, attr, None)):
            raise TypeError(f"sensor class {cls.__name__} lacks `{attr}`")
    SENSOR_KINDS[kind] = cls
    return cls


def sensor_class(kind: str):
    """The adapter class of ``kind`` (ValueError naming the known kinds)."""
    try:
        return SENSOR_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown sensor kind {kind!r}; known: {tuple(SENSOR_KINDS)}") from None


def make_sensor(kind: str, model, frame, **options):
    """The `Sensor` of ``model`` (a model object of ``kind``, or already a `Sensor`) in ``frame``."""
    if isinstance(model, Sensor):
        return model
    cls = sensor_class(kind)
    bad = sorted(set(options) - set(getattr(cls, "OPTIONS", ())))
    if bad:
        raise ValueError(f"unknown option(s) {bad} for a {kind} sensor; expected {getattr(cls, 'OPTIONS', ())}")
    return cls.from_model(model, frame, **options)


def read_sensor(kind: str, path, frame=None, **options):
    """Read a support file of ``kind``; returns (sensor, the file's own frame or None).

    ``frame``: the estimation frame; default the file's own (required then).
    """
    cls = sensor_class(kind)
    model, own = cls.read_support(path)
    use = frame if frame is not None else own
    if use is None:
        raise ValueError(f"{path}: a {kind} support file without a frame needs the block's `frame`")
    return make_sensor(kind, model, use, **options), own


for _cls in (RPCSensor, FrameSensor, PushbroomSensor, EphemerisSensor, OrbitSensor, CSMSensor):
    register_sensor(_cls)
