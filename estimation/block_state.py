"""A block's parameters as arrays, with the part of ``gtsam.Values``' interface the engine uses.

The numpy (Schur) path of `estimation.triangulation` iterates on tens of
thousands of points; keeping them in a ``gtsam.Values`` costs one Python-C++
crossing per point and per access (``atPoint3``, ``exists``, ``insert``:
about a second per iteration at 50,000 points). `BlockState` holds the camera
columns as one vector and the points as one (N, 3) array; `BlockDelta` is a
step in the same layout. `to_values` converts to ``gtsam.Values`` for results
and the GTSAM path.
"""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = ["BlockDelta", "BlockLayout", "BlockState"]


class BlockLayout:
    """Where each key's entries live: camera keys -> column slices, point keys -> point rows.

    Parameters
    ----------
    cam_keys : sequence of int
        Keys of the camera parameter vectors (images, then IO groups).
    cam_offsets : (len(cam_keys) + 1,) int array
        Their column ranges in the camera vector.
    point_keys : sequence of int or None
        One per point; None for points held fixed (exact GCPs).
    """

    def __init__(self, cam_keys, cam_offsets, point_keys):
        self.cam_keys = tuple(cam_keys)
        self.cam_offsets = np.asarray(cam_offsets, int)
        self.point_keys = tuple(point_keys)
        self.cam_slice = {k: slice(int(self.cam_offsets[j]), int(self.cam_offsets[j + 1]))
                          for j, k in enumerate(self.cam_keys)}
        self.point_row = {k: i for i, k in enumerate(self.point_keys) if k is not None}
        self.variable = np.array([k is not None for k in self.point_keys], bool)


class BlockDelta:
    """A step: camera columns (C,) and points (N, 3) (rows of absent points ignored)."""

    def __init__(self, cam: np.ndarray, points: np.ndarray, present: np.ndarray):
        self.cam, self.points, self.present = cam, points, present

    def dot(self, other: "BlockDelta") -> float:
        p = self.present
        return float(self.cam @ other.cam + np.sum(self.points[p] * other.points[p]))

    def scale(self, s: float) -> "BlockDelta":
        return BlockDelta(self.cam * s, self.points * s, self.present)


class BlockState:
    """The block's parameters: camera vector (C,), points (N, 3) in the local frame (metres),
    and which variable points are present (points whose rays were all rejected are erased).

    Fixed points (exact GCPs) are rows of ``points`` too (their known coordinates) and never
    "exist" as keys.
    """

    def __init__(self, layout: BlockLayout, cam: np.ndarray, points: np.ndarray, present: np.ndarray):
        self.layout = layout
        self.cam = np.asarray(cam, float)
        self.points = np.asarray(points, float)
        self.present = np.asarray(present, bool)

    def to_values(self) -> gtsam.Values:
        v = gtsam.Values()
        for k, s in self.layout.cam_slice.items():
            v.insert(k, self.cam[s].copy())
        for k, i in self.layout.point_row.items():
            if self.present[i]:
                v.insert(k, self.points[i].copy())
        return v

    # --- gtsam.Values' interface, as far as the engine uses it
    def atVector(self, key) -> np.ndarray:  # noqa: N802 (GTSAM's name)
        return self.cam[self.layout.cam_slice[key]]

    def atPoint3(self, key) -> np.ndarray:  # noqa: N802
        return self.points[self.layout.point_row[key]]

    def exists(self, key) -> bool:
        if key in self.layout.cam_slice:
            return True
        i = self.layout.point_row.get(key)
        return i is not None and bool(self.present[i])

    def erase(self, key) -> None:
        self.present[self.layout.point_row[key]] = False

    def retract(self, delta: BlockDelta) -> "BlockState":
        pts = self.points.copy()
        pts[self.present] += delta.points[self.present]
        return BlockState(self.layout, self.cam + delta.cam, pts, self.present.copy())

    def present_points(self) -> np.ndarray:
        """(N, 3): the variable points present, NaN for absent ones, the known coordinates for fixed ones."""
        out = self.points.copy()
        out[self.layout.variable & ~self.present] = np.nan
        return out
