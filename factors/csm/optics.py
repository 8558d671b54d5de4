"""The ISD fields both usgscsm models read alike: image size, focal plane, distortion, body.

`read_optics` returns them as keyword arguments of the model dataclasses; `focal_plane` and
`detector_pixel` are the two directions of usgscsm's pixel <-> focal-plane mapping:
``line_c = L0 + L1 x + L2 y``, ``sample_c = S0 + S1 x + S2 y`` (``focal2pixel_lines`` =
[L0, L1, L2], ``focal2pixel_samples`` = [S0, S1, S2], pixels per mm) about
``detector_center``.
"""

from __future__ import annotations

import numpy as np

from .distortion import parse_distortion

__all__ = ["detector_pixel", "focal_plane", "read_optics"]


def read_optics(fields) -> dict:
    """The common fields of an ISD (`factors.csm.isd.IsdFields`), validated, by model field name."""
    f = fields
    focal = f.number("focal_length_model.focal_length", positive=True)
    lo, hi = f.number("reference_height.minheight", -1000.0), f.number("reference_height.maxheight", 1000.0)
    if not lo < hi:
        raise f.error("reference_height", f"minheight {lo:g} must be below maxheight {hi:g}")
    out = {
        "n_lines": f.integer("image_lines", minimum=1), "n_samples": f.integer("image_samples", minimum=1),
        "focal_mm": focal, "focal2pixel_lines": f.array("focal2pixel_lines", (3,)),
        "focal2pixel_samples": f.array("focal2pixel_samples", (3,)),
        "detector_center": np.array([f.number("detector_center.line"), f.number("detector_center.sample")]),
        "starting_detector": np.array([f.number("starting_detector_line", 0.0),
                                       f.number("starting_detector_sample", 0.0)]),
        "summing": np.array([f.number("detector_line_summing", 1.0, positive=True),
                             f.number("detector_sample_summing", 1.0, positive=True)]),
        "distortion": parse_distortion(f, focal),
        "semi_major_m": 1000.0 * f.number("radii.semimajor", positive=True),
        "semi_minor_m": 1000.0 * f.number("radii.semiminor", positive=True), "height_range_m": (lo, hi),
        "image_identifier": str(f.raw("image_identifier", "", required=False)),
        "sensor_name": str(f.raw("name_sensor", "", required=False)),
        "platform_name": str(f.raw("name_platform", "", required=False)),
    }
    _, L1, L2 = out["focal2pixel_lines"]
    _, S1, S2 = out["focal2pixel_samples"]
    if abs(L1 * S2 - L2 * S1) < 1e-12:
        raise f.error("focal2pixel_lines", "with focal2pixel_samples: a singular pixel <-> focal-plane mapping")
    return out


def focal_plane(model, det_line, det_sample):
    """Distorted focal-plane (x, y), mm, of detector coordinates (pixels)."""
    L0, L1, L2 = model.focal2pixel_lines
    S0, S1, S2 = model.focal2pixel_samples
    bl = det_line - model.detector_center[0] - L0
    bs = det_sample - model.detector_center[1] - S0
    det = L1 * S2 - L2 * S1
    return (S2 * bl - L2 * bs) / det, (-S1 * bl + L1 * bs) / det


def detector_pixel(model, xd, yd):
    """Image (line, sample) pixels of distorted focal-plane (x, y) mm: the detector
    coordinates less the starting detector, over the summing."""
    L0, L1, L2 = model.focal2pixel_lines
    S0, S1, S2 = model.focal2pixel_samples
    line = (L0 + L1 * xd + L2 * yd + model.detector_center[0] - model.starting_detector[0]) / model.summing[0]
    sample = (S0 + S1 * xd + S2 * yd + model.detector_center[1] - model.starting_detector[1]) / model.summing[1]
    return line, sample
