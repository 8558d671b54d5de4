"""Simulated SPOT-like scenes for the Keplerian orbital pushbroom model (`factors.orbit`).

Question: what does a SPOT-HRV-like stereo pair look like in the 26-parameter
orbital model (footprints, ground resolution, base-to-height ratio)?

Model and truth: a linear array of 6,000 detectors of 13 micrometres behind a
1,082 mm lens (10 m ground sampling at ~830 km, a 60 km swath), lines every
1.5 ms, steerable +-27 degrees across track, on a near-circular
sun-synchronous-like orbit (inclination 98.7 degrees, a = 7,200 km, e =
0.0011), descending over the scene. Each view is aimed so that its image
centre (col 2999.5, row 2999.5) sees the scene centre. Ground points are drawn
over a seeded smooth DEM (`studies.scenes.terrain`) in a local ENU frame.

Run: ``python -m studies.orbit_scenes [--seed 0] [--view-deg -20 20] [--out DIR]``
prints the geometry (and writes it as JSON to ``DIR/orbit_scene.json``).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factors.geodesy import LocalFrame, geodetic2ecef
from factors.orbit import ORBIT_PARAMS, WGS84_GM_M3_S2, OrbitalPushbroom
from .study_args import count, seed

__all__ = [
    "SPOT_LIKE",
    "MAX_VIEW_DEG",
    "spot_like_camera",
    "OrbitScene",
    "orbit_scene",
    "stereo_pair",
    "draw_from_prior",
    "geometry_summary",
    "main",
]

SPOT_LIKE: dict = {
    "n_cols": 6000,
    "n_rows": 6000,
    "pixel_size_mm": 0.013,
    "f_mm": 1082.0,
    "line_period_s": 1.5e-3,
    "a_m": 7_200_000.0,
    "e": 0.0011,
    "i_deg": 98.7,
    "argp_deg": 90.0,
}
"""SPOT-HRV-like sensor and orbit: 6,000 x 13 um detectors, f = 1,082 mm, 1.5 ms lines, a = 7,200 km
(~830 km above the scene at mid latitudes), e = 0.0011, i = 98.7 deg, perigee over the north (argp 90 deg)."""

MAX_VIEW_DEG = 27.0
"""SPOT's across-track steering range, degrees either side of nadir."""


def spot_like_camera(view_deg: float, lon_deg: float, lat_deg: float, h_m: float = 0.0, *,
                     descending: bool = True, tol_px: float = 1e-9, max_iter: int = 20,
                     **overrides) -> OrbitalPushbroom:
    """A SPOT-like orbital pushbroom whose image centre sees (lon, lat, h) at the frame-centre time.

    Parameters
    ----------
    view_deg : float
        Across-track view angle, degrees, |view_deg| <= `MAX_VIEW_DEG`; positive
        looks to the left of the flight (+y).
    lon_deg, lat_deg, h_m : float
        Scene centre: degrees (WGS84), metres above the ellipsoid.
    descending : bool
        Image on the descending (north to south) part of the orbit (SPOT's
        daytime pass), else the ascending.
    tol_px, max_iter : float, int
        Newton on (Omega_rad, t_perigee_s) until the scene centre projects
        within ``tol_px`` pixels of the image centre.
    **overrides
        Values of `SPOT_LIKE` (``a_m``, ``e``, ``i_deg``, ``argp_deg``, ...).

    Returns
    -------
    OrbitalPushbroom
        Zero attitude and position refinements.

    Raises
    ------
    ValueError
        If ``view_deg`` is out of range, the scene is beyond the orbit's
        reach, or the aiming does not converge.

    Notes
    -----
    First guess on a sphere through the scene: the line of sight at view
    angle psi from radius r meets radius R at Earth-central angle
    gamma = asin(r sin(psi) / R) - psi from the sub-satellite point, towards
    the orbit normal, so the scene direction is g = cos(gamma) x_radial +
    sin(gamma) z_normal. Then g . z_normal = sin(gamma) fixes the node,
    ``sin(Omega - lon') = (sin(gamma) - cos(i) sin(lat')) / (sin(i) cos(lat'))``
    (primes: geocentric), with the branch of the requested pass; the
    in-plane angle of g is the travelled angle u; Kepler's equation gives
    t_perigee_s. Newton with the model's own Jacobian then removes the
    ellipsoid and eccentricity errors.
    """
    unknown = sorted(set(overrides) - set(SPOT_LIKE))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown}; expected keys of SPOT_LIKE")
    cfg = {**SPOT_LIKE, **overrides}
    if not abs(view_deg) <= MAX_VIEW_DEG:
        raise ValueError(f"`view_deg` must lie in [-{MAX_VIEW_DEG}, {MAX_VIEW_DEG}] degrees, got {view_deg}")
    a, e = float(cfg["a_m"]), float(cfg["e"])
    inc, argp, psi = math.radians(cfg["i_deg"]), math.radians(cfg["argp_deg"]), math.radians(view_deg)
    G0 = geodetic2ecef(lon_deg, lat_deg, h_m)
    R = float(np.linalg.norm(G0))
    g = G0 / R
    lam, phi_c = math.atan2(g[1], g[0]), math.asin(g[2])
    gamma = math.asin(a * math.sin(psi) / R) - psi
    s = (math.sin(gamma) - math.cos(inc) * math.sin(phi_c)) / (math.sin(inc) * math.cos(phi_c))
    if abs(s) > 1:
        raise ValueError(f"no orbit of inclination {cfg['i_deg']} deg sees latitude {lat_deg} at view {view_deg} deg")
    best = None
    for d in (math.asin(s), math.pi - math.asin(s)):
        Om = lam + d
        zn = np.array([math.sin(inc) * math.sin(Om), -math.sin(inc) * math.cos(Om), math.cos(inc)])
        node = np.array([math.cos(Om), math.sin(Om), 0.0])
        u = math.atan2(float(g @ np.cross(zn, node)), float(g @ node))
        if (math.cos(u) < 0) == descending:
            best = (Om, u)
    Om, u = best
    n = math.sqrt(WGS84_GM_M3_S2 / a**3)
    nu = u - argp
    E = 2.0 * math.atan2(math.sqrt(1 - e) * math.sin(nu / 2), math.sqrt(1 + e) * math.cos(nu / 2))
    tau = ((E - e * math.sin(E)) / n) % (2 * math.pi / n)
    model = OrbitalPushbroom.from_elements(
        pixel_size_mm=cfg["pixel_size_mm"], n_cols=cfg["n_cols"], n_rows=cfg["n_rows"],
        line_period_s=cfg["line_period_s"], Omega_rad=Om, i_rad=inc, argp_rad=argp, a_m=a, e=e,
        t_perigee_s=tau, view_rad=psi, f_mm=cfg["f_mm"])
    target = np.array([model.centre_col, model.centre_row])
    j = [ORBIT_PARAMS.index("Omega_rad"), ORBIT_PARAMS.index("t_perigee_s")]
    for _ in range(int(max_iter)):
        c, r, _, Jp = model.project_jacobians_ecef(G0[None], margin_rows=10.0 * model.n_rows)
        res = np.array([c[0], r[0]]) - target
        if np.all(np.abs(res) <= tol_px):
            return model
        v = model.params.copy()
        v[j] -= np.linalg.solve(Jp[0][:, j], res)
        model = model.with_params(v)
    raise ValueError(f"aiming did not converge in {max_iter} iterations (residual {res} px)")


@dataclass(frozen=True)
class OrbitScene:
    """Ground truth and exact image coordinates of points seen by one or more orbital images.

    Attributes
    ----------
    frame : LocalFrame
        The scene's local ENU frame (origin at the scene centre, height 0).
    dem : studies.scenes.Terrain
        The terrain, heights U (m) in ``frame``.
    points_enu_m : (N, 3) ndarray
        Ground points on the DEM, ENU metres in ``frame``.
    models : tuple of OrbitalPushbroom
        The true sensor models.
    col, row : (N, M) ndarray
        Exact projections into each of the M images, pixels.
    """

    frame: LocalFrame
    dem: object
    points_enu_m: np.ndarray
    models: tuple
    col: np.ndarray
    row: np.ndarray

    @property
    def points_ecef(self) -> np.ndarray:
        """(N, 3) ECEF metres of the ground points."""
        return self.frame.enu2ecef(self.points_enu_m)

    def noisy(self, sigma_px: float, rng: np.random.Generator):
        """(col, row), each (N, M), with independent Gaussian noise of ``sigma_px`` pixels added."""
        return (self.col + sigma_px * rng.standard_normal(self.col.shape),
                self.row + sigma_px * rng.standard_normal(self.row.shape))


def orbit_scene(rng: np.random.Generator, n_points: int, view_deg=(0.0,), *, lon_deg: float = 5.7,
                lat_deg: float = 45.2, base_m: float = 300.0, relief_m: float = 2000.0, extent_m: float = 25e3,
                border_px: float = 20.0, **overrides) -> OrbitScene:
    """A SPOT-like scene: ``n_points`` ground points over a seeded DEM, seen by one image per view angle.

    Parameters
    ----------
    rng : numpy.random.Generator
        Draws the DEM and the points.
    n_points : int
        Number of points kept (each inside every image, ``border_px`` from its edges).
    view_deg : sequence of float
        Across-track view angle of each image, degrees (one orbit per image,
        as for SPOT stereo from different days).
    lon_deg, lat_deg : float
        Scene centre, degrees (default: the French Alps near Grenoble).
    base_m, relief_m, extent_m : float
        DEM: mean level and height range (m), half-width of the point area (m).
    border_px : float
        Points must project at least this far inside every image, pixels.
    **overrides
        Passed to `spot_like_camera`.

    Returns
    -------
    OrbitScene

    Raises
    ------
    RuntimeError
        If the images have (almost) no common footprint.
    """
    from studies.scenes import terrain

    frame = LocalFrame(lon_deg, lat_deg, 0.0)
    dem = terrain(rng, extent_m, relief_m, base_m)
    models = tuple(spot_like_camera(v, lon_deg, lat_deg, base_m, **overrides) for v in view_deg)
    keep_p, keep_c, keep_r = [], [], []
    have = 0
    for _ in range(100):
        k = max(2 * (n_points - have), 32)
        en = rng.uniform(-extent_m, extent_m, (k, 2))
        P = np.column_stack([en, dem.height(en[:, 0], en[:, 1])])
        G = frame.enu2ecef(P)
        C, R = np.empty((k, len(models))), np.empty((k, len(models)))
        ok = np.ones(k, bool)
        for j, m in enumerate(models):
            pr = m.project_ecef(G, full_output=True, margin_rows=0.0)
            C[:, j], R[:, j] = pr.col, pr.row
            ok &= (pr.status == 0) & (pr.col >= border_px) & (pr.col <= m.n_cols - 1 - border_px)
            ok &= (pr.row >= border_px) & (pr.row <= m.n_rows - 1 - border_px)
        keep_p.append(P[ok])
        keep_c.append(C[ok])
        keep_r.append(R[ok])
        have += int(ok.sum())
        if have >= n_points:
            break
    else:
        raise RuntimeError("the images have (almost) no common footprint")
    n = int(n_points)
    return OrbitScene(frame, dem, np.concatenate(keep_p)[:n], models, np.concatenate(keep_c)[:n],
                      np.concatenate(keep_r)[:n])


def stereo_pair(rng: np.random.Generator, n_points: int, view_deg=(-20.0, 20.0), **kwargs) -> OrbitScene:
    """A SPOT-like across-track stereo pair: two images (two orbits) at view angles ``view_deg`` (degrees).

    See `orbit_scene` for the other arguments. The default +-20 degrees give a
    base-to-height ratio of about 0.8.
    """
    if len(view_deg) != 2:
        raise ValueError(f"`view_deg` must hold two view angles, got {view_deg!r}")
    return orbit_scene(rng, n_points, tuple(view_deg), **kwargs)


def draw_from_prior(model: OrbitalPushbroom, sigmas, rng: np.random.Generator) -> OrbitalPushbroom:
    """``model`` with independent Gaussian errors of ``sigmas`` (26,) (units of `ORBIT_PARAMS`) added."""
    s = np.asarray(sigmas, float)
    if s.shape != (len(ORBIT_PARAMS),):
        raise ValueError(f"`sigmas` must have shape ({len(ORBIT_PARAMS)},), got {s.shape}")
    return model.with_params(model.params + s * rng.standard_normal(s.shape))


def geometry_summary(scene: OrbitScene) -> dict:
    """Numbers describing a scene: per image the view angle, slant range and ground sampling; B/H for pairs."""
    out = {"lon_deg": scene.frame.lon_deg, "lat_deg": scene.frame.lat_deg, "n_points": int(len(scene.points_enu_m)),
           "images": []}
    G0 = scene.frame.origin_ecef
    centres = []
    for m in scene.models:
        S = m.satellite_position_ecef(np.array(0.0))
        rng_m = float(np.linalg.norm(S - G0))
        e_lon, e_lat = m.localize([m.centre_col - 0.5, m.centre_col + 0.5], [m.centre_row] * 2, 0.0)
        P = geodetic2ecef(e_lon, e_lat, 0.0)
        out["images"].append({
            "view_deg": math.degrees(m.params[6]),
            "slant_range_km": rng_m / 1e3,
            "cross_track_gsd_m": float(np.linalg.norm(P[1] - P[0])),
            "altitude_gsd_m": rng_m * math.cos(m.params[6]) * m.pixel_size_mm / m.params[7],
        })
        centres.append(S)
    if len(centres) == 2:
        base = float(np.linalg.norm(centres[1] - centres[0]))
        h = 0.5 * sum(float(np.linalg.norm(c - G0)) * math.cos(m.params[6]) for c, m in zip(centres, scene.models))
        out["base_to_height"] = base / h
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=seed, default=0, help="seed of the DEM and points")
    ap.add_argument("--view-deg", type=float, nargs="+", default=[-20.0, 20.0], help="view angles, degrees")
    ap.add_argument("--n-points", type=count, default=20, help="ground points")
    ap.add_argument("--out", type=Path, default=None, help="folder for orbit_scene.json")
    args = ap.parse_args(argv)
    print(f"seed {args.seed}")
    scene = orbit_scene(np.random.default_rng(args.seed), args.n_points, tuple(args.view_deg))
    summary = geometry_summary(scene)
    print(json.dumps(summary, indent=2))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "orbit_scene.json").write_text(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
