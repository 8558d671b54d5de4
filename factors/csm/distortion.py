"""usgscsm's focal-plane distortion models: distorted (measured) <-> undistorted, millimetres.

`remove` maps distorted focal-plane coordinates (from the pixel) to undistorted ones (on the
camera ray), `apply` the reverse; both are vectorised over (n,) arrays. The models the
supported ISDs use (``optical_distortion`` key; the alphabetically first key counts, as in
usgscsm, whose JSON library sorts keys):

- ``radial`` [k0, k1, k2]: u = d (1 - (k0 + k1 r^2 + k2 r^4)), r = |d| (the polynomial in the
  *distorted* radius, ISIS's convention). `apply` solves r_d (1 - dr(r_d)) = |u| by Newton;
  where that has no non-negative root (coefficients far outside a lens's), no distortion is
  applied, as usgscsm does when its iteration fails.
- ``transverse`` x[10], y[10]: d = sum c_i t_i(u), t = [1, x, y, x^2, xy, y^2, x^3, x^2 y,
  x y^2, y^3] of the undistorted point (lists zero-padded to 10). `remove` is Newton from d
  that stops, as usgscsm does, where the Jacobian's determinant falls below 1e-6 (returning
  the current estimate: for a degenerate polynomial, the distorted point).
- ``lrolrocnac`` [k1]: u_y = d_y / (1 + k1 d_y^2), x unchanged. `apply` iterates
  d_y <- u_y (1 + k1 d_y^2); |u_y| > 40 mm is passed through (usgscsm's guard).
- ``radtan`` [k1, k2, p1, p2, k3]: Brown's model on normalised coordinates (x/f, y/f):
  d = u (1 + k1 r^2 + k2 r^4 + k3 r^6) + tangential terms; `remove` by Newton.

Other usgscsm models (kaguyalism, dawnfc, cahvor, lunarorbiter, kplo_shadowcam) are refused
by name in `parse_distortion`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DISTORTION_MODELS", "Distortion", "parse_distortion"]

DISTORTION_MODELS = ("radial", "transverse", "lrolrocnac", "radtan")
"""The ``optical_distortion`` models this package reads."""
_KNOWN_OTHERS = ("kaguyalism", "dawnfc", "cahvor", "lunarorbiter", "kplo_shadowcam")
_TOL_MM = 1e-12  # iterations stop below this change (mm); far below any pixel (>= 1 um)


@dataclass(frozen=True)
class Distortion:
    """One distortion model.

    Attributes
    ----------
    kind : str
        One of `DISTORTION_MODELS`.
    coefficients : tuple of float
        As in the ISD (transverse: the 10 x then the 10 y coefficients).
    focal_mm : float
        Focal length (radtan normalises by it).
    """

    kind: str
    coefficients: tuple
    focal_mm: float

    def remove(self, x, y):
        """Undistorted (x, y) mm from distorted (x, y) mm."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        c = np.asarray(self.coefficients, float)
        if self.kind == "radial":
            r2 = x * x + y * y
            s = 1.0 - (c[0] + c[1] * r2 + c[2] * r2 * r2)
            return x * s, y * s
        if self.kind == "lrolrocnac":
            return x.copy(), y / (1.0 + c[0] * y * y)
        if self.kind == "transverse":
            return _newton_inverse(lambda u, v: _transverse(c, u, v), x, y, x.copy(), y.copy(), det_floor=1e-6)
        f = self.focal_mm
        u, v = _newton_inverse(lambda a, b: _radtan(c, a, b), x / f, y / f, x / f, y / f, det_floor=0.0)
        return u * f, v * f

    def apply(self, x, y):
        """Distorted (x, y) mm from undistorted (x, y) mm."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        c = np.asarray(self.coefficients, float)
        if self.kind == "radial":
            if not np.any(c):
                return x.copy(), y.copy()
            ru = np.hypot(x, y)
            r = ru.copy()
            for _ in range(50):  # Newton on g(r) = r (1 - k0 - k1 r^2 - k2 r^4) - ru
                g = r * (1.0 - c[0] - c[1] * r**2 - c[2] * r**4) - ru
                dg = 1.0 - c[0] - 3.0 * c[1] * r**2 - 5.0 * c[2] * r**4
                step = g / dg
                r = r - step
                if np.all(np.abs(step) < _TOL_MM):
                    break
            g = r * (1.0 - c[0] - c[1] * r**2 - c[2] * r**4) - ru
            ok = np.isfinite(r) & (r >= 0) & (np.abs(g) <= 1e-9 * np.maximum(ru, 1.0))
            with np.errstate(invalid="ignore", divide="ignore"):
                k = np.where(ok & (ru > 0), r / ru, 1.0)  # no distorted radius: none applied, as usgscsm
            return x * k, y * k
        if self.kind == "lrolrocnac":
            yd = y.copy()
            for _ in range(100):
                new = y * (1.0 + c[0] * yd * yd)
                done = np.all(np.abs(new - yd) < _TOL_MM)
                yd = new
                if done:
                    break
            return x.copy(), np.where(np.abs(y) > 40.0, y, yd)
        if self.kind == "transverse":
            return _transverse(c, x, y)[:2]
        f = self.focal_mm
        a, b = _radtan(c, x / f, y / f)[:2]
        return a * f, b * f


def _transverse(c, x, y):
    """Distorted (x, y) of undistorted (x, y) and the Jacobian entries (dxx, dxy, dyx, dyy)."""
    cx, cy = c[:10], c[10:]
    t = [np.ones_like(x), x, y, x * x, x * y, y * y, x**3, x * x * y, x * y * y, y**3]
    tx = [0 * x, 1 + 0 * x, 0 * x, 2 * x, y, 0 * x, 3 * x * x, 2 * x * y, y * y, 0 * x]
    ty = [0 * x, 0 * x, 1 + 0 * x, 0 * x, x, 2 * y, 0 * x, x * x, 2 * x * y, 3 * y * y]
    dx = sum(a * b for a, b in zip(cx, t))
    dy = sum(a * b for a, b in zip(cy, t))
    return (dx, dy, sum(a * b for a, b in zip(cx, tx)), sum(a * b for a, b in zip(cx, ty)),
            sum(a * b for a, b in zip(cy, tx)), sum(a * b for a, b in zip(cy, ty)))


def _radtan(c, x, y):
    k1, k2, p1, p2, k3 = c
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    drad = k1 + 2 * k2 * r2 + 3 * k3 * r2**2  # d rad / d r2
    dx = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    dxx = rad + x * drad * 2 * x + 2 * p1 * y + p2 * 6 * x
    dxy = x * drad * 2 * y + 2 * p1 * x + p2 * 2 * y
    dyx = y * drad * 2 * x + p1 * 2 * x + 2 * p2 * y
    dyy = rad + y * drad * 2 * y + p1 * 6 * y + 2 * p2 * x
    return dx, dy, dxx, dxy, dyx, dyy


def _newton_inverse(fn, xd, yd, x, y, *, det_floor: float, iters: int = 50):
    """Solve fn(x, y)[:2] = (xd, yd) by Newton from (x, y); a point whose Jacobian
    determinant is below ``det_floor`` in magnitude keeps its current estimate."""
    live = np.ones(np.shape(x), bool)
    for _ in range(iters):
        fx, fy, a, b, c, d = fn(x, y)
        ex, ey = fx - xd, fy - yd
        det = a * d - b * c
        live &= (np.abs(ex) + np.abs(ey) > _TOL_MM * 1e-3) & (np.abs(det) > det_floor)
        if not live.any():
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = np.where(live, (d * ex - b * ey) / det, 0.0)
            sy = np.where(live, (-c * ex + a * ey) / det, 0.0)
        x, y = x - sx, y - sy
    return x, y


def parse_distortion(fields, focal_mm: float) -> Distortion:
    """The `Distortion` of an ISD's ``optical_distortion`` (see `factors.csm.isd.IsdFields`).

    Raises
    ------
    CSMFormatError
        A missing block, a model this package does not implement (named), wrong coefficients.
    """
    block = fields.raw("optical_distortion")
    if not isinstance(block, dict) or not block:
        raise fields.error("optical_distortion", "must be an object with one model, e.g. {\"radial\": ...}")
    kind = min(block)  # usgscsm's JSON object is a sorted map: its first key is the first in order
    if kind not in DISTORTION_MODELS:
        known = "a usgscsm model this package does not implement" if kind in _KNOWN_OTHERS else "not a usgscsm model"
        raise fields.error(f"optical_distortion.{kind}", f"{known}; supported: {', '.join(DISTORTION_MODELS)}")
    f = f"optical_distortion.{kind}"
    if kind == "transverse":
        cx = [float(v) for v in fields.array(f + ".x", (-1,))]
        cy = [float(v) for v in fields.array(f + ".y", (-1,))]
        if len(cx) > 10 or len(cy) > 10:
            raise fields.error(f, "x and y hold at most 10 coefficients each")
        coef = tuple(cx + [0.0] * (10 - len(cx)) + cy + [0.0] * (10 - len(cy)))
    else:
        n = {"radial": 3, "lrolrocnac": 1, "radtan": 5}[kind]
        a = [float(v) for v in fields.array(f + ".coefficients", (-1,))]
        if len(a) > n:
            raise fields.error(f + ".coefficients", f"{kind} has {n} coefficient(s), got {len(a)}")
        coef = tuple(a + [0.0] * (n - len(a)))
    return Distortion(kind, coef, float(focal_mm))
