"""Simulated scenes for tests, studies and benchmarks.

Every generator takes an explicit ``rng`` (numpy.random.Generator) and keeps
the truth next to the simulated measurements. The RPC scenes and blocks
(`RPCScene`, `rpc_scene`, `biased_rpc`, `survey_gcps`, `rpc_block`) live in
`estimation.simulate`, which the package's demo uses, and are re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.simulate import RPCScene, biased_rpc, rpc_block, rpc_scene, survey_gcps

__all__ = ["RPCScene", "rpc_scene", "Terrain", "terrain", "ground_points", "aerial_frame_camera",
           "ikonos_like_pushbroom", "hrsc_like_three_line", "biased_rpc", "rpc_block", "survey_gcps"]


# ------------------------------------------------------------------ terrain
@dataclass(frozen=True)
class Terrain:
    """A smooth synthetic DEM in a local ENU frame: U = z(E, N), metres.

    z = base_m + relief_m * (sum of a few seeded Gaussian hills and dips,
    scaled so that its range over the extent is relief_m). ``relief_m = 0``
    is a flat plane.

    Attributes
    ----------
    base_m, relief_m : float
    extent_m : float
        Half-width of the square the hills are placed in (metres about the
        origin).
    centres_m, widths_m, amplitudes : (k, 2), (k,), (k,) arrays
    """

    base_m: float
    relief_m: float
    extent_m: float
    centres_m: np.ndarray
    widths_m: np.ndarray
    amplitudes: np.ndarray

    def height(self, e_m, n_m) -> np.ndarray:
        """Terrain height U (m) at (E, N) (m), broadcast."""
        e = np.asarray(e_m, float)[..., None]
        n = np.asarray(n_m, float)[..., None]
        g = np.exp(-((e - self.centres_m[:, 0]) ** 2 + (n - self.centres_m[:, 1]) ** 2) / (2 * self.widths_m**2))
        return self.base_m + self.relief_m * (g @ self.amplitudes)


def terrain(rng: np.random.Generator, extent_m: float, relief_m: float, base_m: float = 0.0, n_hills: int = 6) -> Terrain:
    """A seeded smooth DEM over [-extent_m, extent_m]^2 whose height range is about ``relief_m``."""
    centres = rng.uniform(-extent_m, extent_m, (n_hills, 2))
    widths = rng.uniform(0.2, 0.5, n_hills) * extent_m
    amps = rng.uniform(-1.0, 1.0, n_hills)
    t = Terrain(float(base_m), 1.0, float(extent_m), centres, widths, amps)
    u = np.linspace(-extent_m, extent_m, 41)
    z = t.height(*np.meshgrid(u, u)) - base_m
    span = float(z.max() - z.min()) or 1.0
    return Terrain(float(base_m), float(relief_m) / span, float(extent_m), centres, widths, amps)


def ground_points(rng: np.random.Generator, n: int, extent_m: float, *, dem: Terrain | None = None,
                  layers_m=None, plane_m: float | None = None) -> np.ndarray:
    """Ground points (n, 3) in local ENU metres, uniform in E, N over [-extent_m, extent_m].

    Heights: on the ``dem``; or spread over the elevation ``layers_m`` in
    turn (control on several layers, as for terrain-independent RPC fitting);
    or all on the horizontal plane ``plane_m`` (the classic degenerate
    configuration). Exactly one of the three must be given.
    """
    if sum(x is not None for x in (dem, layers_m, plane_m)) != 1:
        raise ValueError("give exactly one of `dem`, `layers_m`, `plane_m`")
    en = rng.uniform(-extent_m, extent_m, (n, 2))
    if dem is not None:
        u = dem.height(en[:, 0], en[:, 1])
    elif layers_m is not None:
        layers = np.asarray(layers_m, float)
        u = layers[np.arange(n) % layers.size]
    else:
        u = np.full(n, float(plane_m))
    return np.column_stack([en, u])


# ------------------------------------------------------------------ cameras
def aerial_frame_camera(position_m=(0.0, 0.0, 3066.0), opk_rad=(0.01, -0.015, 0.3), **distortion):
    """The seed's aerial frame camera (Di, Ma and Li 2003): f = 153.28 mm, 9280 x 9280
    pixels of 0.025 mm (232 mm format), 0.5 m ground resolution at 3066 m above the
    ground. ``distortion`` may set k1, k2, k3, p1, p2 (see `factors.frame.FrameIO`)."""
    from factors.frame import FrameCamera, FrameIO

    io = FrameIO(f_mm=153.28, x0_mm=0.0, y0_mm=0.0, pixel_size_mm=0.025, n_cols=9280, n_rows=9280, **distortion)
    return FrameCamera(io, np.asarray(position_m, float), np.asarray(opk_rad, float))


def ikonos_like_pushbroom(pitch_deg: float = 0.0, *, altitude_m: float = 680e3, speed_m_s: float = 7000.0,
                          n_rows: int = 10_000, n_cols: int = 10_000):
    """An IKONOS-like satellite pushbroom: about 680 km up, 1 m GSD, flying north.

    f = 10 m and 0.0147 mm pixels give 0.9996 m at nadir; ``pitch_deg`` (about
    +-25 for along-track stereo) tilts the view forward (+) or backward (-) by
    omega, aimed so that the image centre line sees the scene origin. Kappa is
    90 deg so that image x points along the flight. Quadratic EO with a small
    downward acceleration (the orbit's curvature, -v^2/(R + h)).
    """
    from factors.pushbroom import LinearArrayIO, PolynomialEO, PushbroomCamera

    om = np.radians(pitch_deg)
    io = LinearArrayIO(f_mm=10_000.0, y0_mm=0.0, pixel_size_mm=0.0147, n_cols=n_cols)
    eo = PolynomialEO.from_state(
        position_m=[0.0, -altitude_m * np.tan(om), altitude_m],
        opk_rad=[om, 0.0, np.pi / 2],
        velocity_m_s=[0.0, speed_m_s, 0.0],
        acceleration_m_s2=[0.0, 0.0, -speed_m_s**2 / (6371e3 + altitude_m)],
    )
    return PushbroomCamera(io, eo, line_period_s=1.0 / speed_m_s, n_rows=n_rows)


def hrsc_like_three_line(altitude_m: float = 3000.0, speed_m_s: float = 70.0, n_rows: int = 30_000):
    """An HRSC-like airborne three-line sensor: three linear arrays (backward, nadir,
    forward at -+18.9 deg) behind one lens sharing one cubic EO.

    f = 175 mm, 5184 detectors of 0.007 mm (0.12 m GSD at 3000 m). Returns the
    three `PushbroomCamera` objects, which differ only in ``x_offset_mm``
    (= f tan(18.9 deg) = 59.9 mm). The cubic EO carries a gentle wobble. The
    default 30,000 lines (3.6 km of flight) let all three arrays see the
    scene origin (the forward and backward views reach 1 km ahead / behind).
    """
    from factors.pushbroom import LinearArrayIO, PolynomialEO, PushbroomCamera

    f = 175.0
    pix = 0.007
    coeffs = np.array([
        [0.0, 0.5, -0.01, 1e-4],
        [0.0, speed_m_s, 0.02, -2e-4],
        [altitude_m, 0.2, -0.005, 5e-5],
        [0.0, 1e-3, -5e-5, 1e-6],
        [0.0, -8e-4, 3e-5, -1e-6],
        [np.pi / 2, 5e-4, -2e-5, 5e-7],
    ])
    gsd = altitude_m * pix / f
    cams = []
    for ang in (-18.9, 0.0, 18.9):
        io = LinearArrayIO(f_mm=f, y0_mm=0.0, pixel_size_mm=pix, n_cols=5184, x_offset_mm=f * np.tan(np.radians(ang)))
        cams.append(PushbroomCamera(io, PolynomialEO(coeffs), line_period_s=gsd / speed_m_s, n_rows=n_rows))
    return tuple(cams)
