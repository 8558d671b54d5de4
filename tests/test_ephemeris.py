"""Ephemeris + quaternion pushbroom model of DigitalGlobe ISD files, its factor and adjustment.

Reference values, in tiers:

* closed forms and independent implementations: quaternion matrices against
  gtsam's ``Rot3``; the ISA pressure and density tables (ISO 2533); the
  refraction displacement against a numerical ray trace through Snell's law;
* the vendor's own data: EPH velocities against the derivative of the
  interpolated positions, samples left out of the interpolation;
* THE REAL-WORLD CHECK: the vendor RPC in the same ISD file (an independent
  fit by the vendor of its own rigorous model) on an 11 x 11 image grid at
  three heights, with each secondary effect switched off in turn;
* round trips, central finite differences and gtsam's numerical derivatives;
* simulated adjustments: noise-free recovery, NEES over seeded trials, and
  the rank deficiency without a prior.
"""

from __future__ import annotations

import dataclasses
import json
import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from estimation.degeneracy import RankDeficiencyError
from factors import geodetic2ecef, read_rpc
from factors.dg_isd import ISDFormatError, read_dg_isd
from factors.ephemeris import (
    AIR_REFRACTIVITY_STD,
    CORRECTION_NAMES,
    DEFAULT_SIGMAS,
    EPHEMERIS_STATUS,
    N_CORRECTIONS,
    REFRACTION_K0_M,
    EphemerisError,
    EphemerisModel,
    quaternion_matrix,
    read_ephemeris_json,
    refraction_displacement_m,
    default_sigma_vector,
    write_ephemeris_json,
)
from factors.ephemeris_factor import adjust_corrections, ephemeris_factor, ephemeris_factor_error
from factors.geodesy import LocalFrame

from .conftest import rpc_path

WV01_FILES = ["rpcm_wv01_2017.xml", "rpcm_wv01_2012_fullisd.xml"]

# --- tolerances ---------------------------------------------------------------
# the brief's acceptance bounds for model - vendor RPC, per axis, pixels
RPC_RMS_PX = 0.15
RPC_MAX_PX = 0.3
RPC_MEAN_PX = 0.1  # exposes half-pixel and time-origin slips (0.5 px each)
# float64 floor of the geometry: 1e-9 m rounding of ECEF over a 650 km range is
# ~1.5e-15 rad, ~1e-9 px at the 7.95 m principal distance; Newton stops at 1e-8 px
ATOL_PX = 1e-7  # round trips, pixels
ATOL_M = 1e-6  # round trips on the ground, 1 micrometre
# a central difference of a projection carries ~2e-9 px of rounding, so with step h
# its noise is FD_NOISE_PX / h; truncation is relative
FD_NOISE_PX = 2e-8
FD_RTOL = 1e-6
FD_GROUND_STEPS = (1e-6, 1e-6, 0.1)  # deg, deg, m: ~0.1 m on the ground
FD_SIGMA_FRACTION = 0.1  # corrections: steps of 0.1 a-priori sigma

SIGMAS = default_sigma_vector()
EFFECTS_OFF = [("aberration",), ("light_time",), ("refraction",)]


@pytest.fixture(scope="module")
def models():
    return {name: read_dg_isd(rpc_path(name)) for name in WV01_FILES}


@pytest.fixture(scope="module")
def rpcs():
    return {name: read_rpc(rpc_path(name)) for name in WV01_FILES}


def _frame(model):
    lon, lat = model.localize(model.support.centre_col, model.support.centre_row, 80.0)
    return LocalFrame(float(lon), float(lat), 80.0)


def _perturbed(model, seed, scale=3.0):
    rng = np.random.default_rng(seed)
    return model.with_corrections(scale * rng.normal(0.0, SIGMAS))


# --- closed forms and independent implementations ---------------------------------
def test_quaternion_matrix_matches_gtsam_and_convention():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ours = quaternion_matrix(q)
    for qi, Ri in zip(q, ours):
        x, y, z, w = qi
        np.testing.assert_allclose(Ri, gtsam.Rot3.Quaternion(w, x, y, z).matrix(), atol=1e-15)
    np.testing.assert_allclose(quaternion_matrix(-q), ours, atol=1e-15)  # q and -q: the same rotation
    # 90 degrees about +z maps +x to +y (active, right-handed)
    Rz = quaternion_matrix([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(Rz @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    with pytest.raises(ValueError, match="`q`"):
        quaternion_matrix([0.0, 0.0, 0.0])


def test_isa_pressure_and_refraction_constant():
    # ISO 2533 tables: p(11 km) = 22632.06 Pa; sea-level density 1.2250 kg/m^3
    z = np.radians(30.0)
    p11 = 101325.0 * refraction_displacement_m(z, 11000.0) / refraction_displacement_m(z, 0.0)
    assert abs(p11 - 22632.06) < 1.0  # 1 Pa: the table's rounding and g0 conventions
    # K0 = (n0 - 1) P0 / (rho0 g0) from the tabulated density (hydrostatic column)
    assert REFRACTION_K0_M == pytest.approx(AIR_REFRACTIVITY_STD * 101325.0 / (1.2250 * 9.80665), rel=1e-4)
    # Edlen (1966) at 650 nm, recomputed
    s2 = (1 / 0.65) ** 2
    edlen = (8342.13 + 2406030 / (130 - s2) + 15997 / (38.9 - s2)) * 1e-8
    assert AIR_REFRACTIVITY_STD == pytest.approx(edlen, rel=1e-4)


@pytest.mark.parametrize("zenith_deg", [10.0, 25.0, 40.0])
def test_refraction_against_ray_trace(zenith_deg):
    """Snell's law through a flat exponential atmosphere with the same column of (n - 1)."""
    eps0 = AIR_REFRACTIVITY_STD
    H = REFRACTION_K0_M / eps0  # scale height giving the same integral of (n - 1)
    s_inf = math.sin(math.radians(zenith_deg))  # = n(h) sin z(h) (Snell), the vacuum direction

    def tan_gap(h):
        s = s_inf / (1.0 + eps0 * math.exp(-h / H))
        return s_inf / math.sqrt(1 - s_inf**2) - s / math.sqrt(1 - s * s)

    d_trace, _ = integrate.quad(tan_gap, 0.0, 40 * H, limit=200)
    # first order in (n - 1) ~ 3e-4: the second-order terms are a few 1e-4 relative
    assert refraction_displacement_m(math.radians(zenith_deg), 0.0) == pytest.approx(d_trace, rel=2e-3)


# --- the reader and the interpolation against the vendor's own data ------------------
@pytest.mark.parametrize("name", WV01_FILES)
def test_reader_contents(models, name):
    sd = models[name].support
    imd = {"rpcm_wv01_2017.xml": (26828, 35180, 1036), "rpcm_wv01_2012_fullisd.xml": (23969, 35180, 761)}[name]
    assert (sd.n_rows, sd.n_cols, sd.eph_t_s.size) == imd  # IMD NUMROWS, NUMCOLUMNS, EPH NUMPOINTS
    assert sd.att_t_s.size == imd[2]
    # time origin at the centre line; 24000 lines per second (AVGLINERATE)
    t, dt = sd.line_time_s([sd.centre_row, 0.0])
    assert abs(t[0]) < 1e-9
    np.testing.assert_allclose(dt, 1 / 24000.0, rtol=1e-6)
    np.testing.assert_allclose(sd.row_of_time(t), [sd.centre_row, 0.0], atol=1e-6)
    # WorldView-1 orbits ~500 km up at ~7.6 km/s
    r = np.linalg.norm(sd.eph_p_ecef_m, axis=1)
    assert np.all((r > 6.8e6) & (r < 6.95e6))
    v = np.linalg.norm(sd.eph_v_ecef_m_s, axis=1)
    assert np.all((v > 7.5e3) & (v < 7.8e3))
    assert models[name].support.source.endswith(name)


@pytest.mark.parametrize("name", WV01_FILES)
def test_interpolation_against_vendor_samples(models, name):
    sd = models[name].support
    # every other sample dropped: the dropped ones are predicted
    half = dataclasses.replace(
        sd, eph_t_s=sd.eph_t_s[::2], eph_p_ecef_m=sd.eph_p_ecef_m[::2], eph_v_ecef_m_s=sd.eph_v_ecef_m_s[::2],
        att_t_s=sd.att_t_s[::2], att_q=sd.att_q[::2],
    )
    t = sd.eph_t_s[1::2][5:-5]
    p, dp, v, _, R, _ = half.interpolate(t)
    assert np.abs(p - sd.eph_p_ecef_m[1::2][5:-5]).max() < 1e-3  # 1 mm
    assert np.abs(v - sd.eph_v_ecef_m_s[1::2][5:-5]).max() < 1e-2  # 1 cm/s
    # the derivative of the positions is the vendor's velocity, to the vendor's own
    # consistency (4-9 cm/s between its EPH positions and velocities)
    assert np.abs(dp - v).max() < 0.1
    # attitude: rms angle to the dropped quaternions. The ATT samples carry short
    # ~5 urad excursions (2012) that no interpolation predicts: bound the rms
    Rt = quaternion_matrix(sd.att_q[1::2][5:-5])
    ang = np.arccos(np.clip((np.trace(np.swapaxes(Rt, 1, 2) @ R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert np.sqrt(np.mean(ang**2)) < 1e-6


# --- THE REAL-WORLD CHECK: the vendor RPC in the same file ----------------------------
def _rpc_grid(rpc, sd):
    u = np.linspace(-1.0, 1.0, 11)
    cn, rn, hn = np.meshgrid(u, u, [-0.5, 0.0, 0.5], indexing="ij")
    col = np.clip(rpc.samp_off + rpc.samp_scale * cn, 0, sd.n_cols - 1).ravel()
    row = np.clip(rpc.line_off + rpc.line_scale * rn, 0, sd.n_rows - 1).ravel()
    h = (rpc.height_off + rpc.height_scale * hn).ravel()
    return col, row, h


@pytest.fixture(scope="module")
def rpc_table(models, rpcs):
    """Model - RPC statistics per file and variant: {(file, variant): (rms, max, mean) x (col, row)}."""
    table = {}
    for name in WV01_FILES:
        model, rpc = models[name], rpcs[name]
        col, row, h = _rpc_grid(rpc, model.support)
        lon, lat = rpc.localize(col, row, h)
        variants = [("all effects", model)] + [
            (f"no {e[0].replace('_', ' ')}", model.with_effects(**{e[0]: False})) for e in EFFECTS_OFF
        ]
        for label, m in variants:
            c, r = m.project(lon, lat, h)
            d = np.stack([c - col, r - row])
            table[name, label] = (np.sqrt(np.mean(d**2, axis=1)), np.abs(d).max(axis=1), d.mean(axis=1))
    return table


def test_rpc_agreement_table(rpc_table):
    lines = [f"{'file':28s} {'variant':15s}  {'rms col':>8s} {'max col':>8s} {'mean col':>8s}  "
             f"{'rms row':>8s} {'max row':>8s} {'mean row':>8s}   (model - RPC, px)"]
    for (name, label), (rms, mx, mean) in rpc_table.items():
        lines.append(f"{name:28s} {label:15s}  {rms[0]:8.3f} {mx[0]:8.3f} {mean[0]:+8.3f}  "
                     f"{rms[1]:8.3f} {mx[1]:8.3f} {mean[1]:+8.3f}")
    print("\n" + "\n".join(lines))
    for name in WV01_FILES:
        rms, mx, mean = rpc_table[name, "all effects"]
        assert np.all(rms <= RPC_RMS_PX), (name, rms)
        assert np.all(mx <= RPC_MAX_PX), (name, mx)
        assert np.all(np.abs(mean) <= RPC_MEAN_PX), (name, mean)


@pytest.mark.parametrize("name", WV01_FILES)
def test_each_effect_is_needed(rpc_table, name):
    _, mx_all, mean_all = rpc_table[name, "all effects"]
    # aberration: |V|/c x range ~ 16 m, 23-25 px; refraction ~1.2 m, ~2 px
    assert rpc_table[name, "no aberration"][1].max() > 10.0
    assert rpc_table[name, "no refraction"][1].max() > 1.0
    # light time: 6-9 cm across track, 0.1-0.15 px in the mean
    assert np.abs(rpc_table[name, "no light time"][2]).max() > np.abs(mean_all).max() + 0.05


@pytest.mark.parametrize("name", WV01_FILES)
def test_rpc_residual_depends_on_the_line_only(models, rpcs, name):
    """The residual pattern: constant along each line and over height (attitude timing)."""
    model, rpc = models[name], rpcs[name]
    col, row, h = _rpc_grid(rpc, model.support)
    lon, lat = rpc.localize(col, row, h)
    c, r = model.project(lon, lat, h)
    d = np.stack([c - col, r - row], -1).reshape(11, 11, 3, 2)  # (col, row, h, axis)
    spread = d - d.mean(axis=(0, 2), keepdims=True)  # remove the per-line mean
    assert np.abs(spread).max() < 0.03  # px, against per-line variations up to 0.1 px


# --- round trips --------------------------------------------------------------------
@pytest.mark.parametrize("name", WV01_FILES)
@pytest.mark.parametrize("effects", [{}, {"aberration": False, "light_time": False, "refraction": False}])
def test_round_trips(models, name, effects):
    model = _perturbed(models[name], 1).with_effects(**effects)
    sd = model.support
    u = np.linspace(0.0, 1.0, 7)
    c, r, h = (a.ravel() for a in np.meshgrid(u * (sd.n_cols - 1), u * (sd.n_rows - 1), [-400.0, 0.0, 3000.0]))
    lon, lat = model.localize(c, r, h)
    c2, r2 = model.project(lon, lat, h)
    assert np.abs(c2 - c).max() < ATOL_PX and np.abs(r2 - r).max() < ATOL_PX
    lon3, lat3 = model.localize(c2, r2, h)
    assert np.abs(geodetic2ecef(lon3, lat3, h) - geodetic2ecef(lon, lat, h)).max() < ATOL_M
    # ECEF input gives the same pixels
    c4, r4 = model.project_ecef(geodetic2ecef(lon, lat, h))
    assert np.abs(c4 - c2).max() < ATOL_PX and np.abs(r4 - r2).max() < ATOL_PX


@settings(max_examples=25, deadline=None)
@given(
    cf=st.floats(-0.05, 1.05), rf=st.floats(-0.05, 1.05), h=st.floats(-500.0, 8000.0), seed=st.integers(0, 2**16)
)
def test_round_trip_property(cf, rf, h, seed):
    model = _perturbed(_model_2012(), seed)
    sd = model.support
    c, r = cf * sd.n_cols, rf * sd.n_rows
    lon, lat = model.localize(c, r, h)
    c2, r2 = model.project(lon, lat, h)
    assert abs(c2 - c) < ATOL_PX and abs(r2 - r) < ATOL_PX


_CACHE = {}


def _model_2012():
    if "m" not in _CACHE:
        _CACHE["m"] = read_dg_isd(rpc_path("rpcm_wv01_2012_fullisd.xml"))
    return _CACHE["m"]


# --- Jacobians against central differences ----------------------------------------------
def _fd_assert(J, fd, step, name):
    err = np.abs(J - fd)
    bound = FD_NOISE_PX / step + FD_RTOL * np.abs(J).max()
    assert err.max() <= bound, f"{name}: |J - FD| = {err.max():.3g} > {bound:.3g}"


@pytest.mark.parametrize("effects", [{}, {"aberration": False, "light_time": False, "refraction": False}])
def test_project_jacobians_vs_finite_differences(models, effects):
    model = _perturbed(models["rpcm_wv01_2017.xml"], 2).with_effects(**effects)
    c0 = np.array([50.0, 17000.0, 34000.0, 9000.0])
    r0 = np.array([20.0, 13000.0, 26000.0, 21000.0])
    h = np.array([83.0, -300.0, 1500.0, 400.0])
    lon, lat = model.localize(c0, r0, h)
    c, r, Jg, Jt = model.project_jacobians(lon, lat, h)
    assert Jg.shape == (4, 2, 3) and Jt.shape == (4, 2, N_CORRECTIONS)
    for k, s in enumerate(FD_GROUND_STEPS):
        d = np.zeros(3)
        d[k] = s
        cp, rp = model.project(lon + d[0], lat + d[1], h + d[2])
        cm, rm = model.project(lon - d[0], lat - d[1], h - d[2])
        _fd_assert(Jg[:, :, k], np.stack([cp - cm, rp - rm], -1) / (2 * s), s, f"ground {k}")
    for k, name in enumerate(CORRECTION_NAMES):
        s = FD_SIGMA_FRACTION * SIGMAS[k]
        v = model.corrections.copy()
        v[k] += s
        cp, rp = model.with_corrections(v).project(lon, lat, h)
        v[k] -= 2 * s
        cm, rm = model.with_corrections(v).project(lon, lat, h)
        _fd_assert(Jt[:, :, k], np.stack([cp - cm, rp - rm], -1) / (2 * s), s, name)
    # ECEF Jacobian: the geodetic one through d p_ecef / d(lon, lat, h)
    p = geodetic2ecef(lon, lat, h)
    _, _, Je, Jt2 = model.project_ecef_jacobians(p)
    np.testing.assert_allclose(Jt2, Jt, rtol=1e-9, atol=1e-9)
    for k in range(3):
        d = np.zeros(3)
        d[k] = 0.1  # m
        cp, rp = model.project_ecef(p + d)
        cm, rm = model.project_ecef(p - d)
        _fd_assert(Je[:, :, k], np.stack([cp - cm, rp - rm], -1) / 0.2, 0.1, f"ecef {k}")


# --- failures and input errors -------------------------------------------------------------
def test_failures_are_reported_per_point(models):
    model = models["rpcm_wv01_2017.xml"]
    lon, lat = model.localize(17000.0, 13000.0, 80.0)
    lons, lats = [lon, lon, lon - 180.0], [lat, lat + 5.0, -lat]  # ok, 550 km along track, antipode
    with pytest.raises(EphemerisError) as info:
        model.project(lons, lats, 80.0)
    assert info.value.indices.tolist() == [1, 2]
    res = model.project(lons, lats, 80.0, full_output=True)
    assert res.status.tolist() == [0, 1, 2]
    assert np.isnan(res.col[1:]).all() and np.isfinite(res.col[0])
    assert set(EPHEMERIS_STATUS) >= set(res.status.tolist())
    loc = model.localize([100.0, 100.0], [100.0, 1e7], 0.0, full_output=True)
    assert loc.status.tolist() == [0, 1]


def test_input_errors(models):
    model = models["rpcm_wv01_2017.xml"]
    with pytest.raises(ValueError, match="`lon_deg`"):
        model.project(np.nan, 51.0, 0.0)
    with pytest.raises(ValueError, match="`lat_deg`"):
        model.project(4.0, 91.0, 0.0)
    with pytest.raises(ValueError, match="`corrections`.*\\(23,\\)"):
        model.with_corrections(np.zeros(22))
    with pytest.raises(ValueError, match="`tol_px`"):
        model.localize(0.0, 0.0, 0.0, tol_px=0.0)
    with pytest.raises(ValueError, match="`p_ecef`"):
        model.project_ecef(np.zeros(2))
    with pytest.raises(ValueError, match="unknown effect"):
        model.with_effects(fog=True)
    with pytest.raises(ValueError, match="`att_nodes`"):
        dataclasses.replace(model, att_nodes=1)
    with pytest.raises(ValueError, match="`eph_t_s` must be strictly increasing"):
        dataclasses.replace(model.support, eph_t_s=model.support.eph_t_s[::-1])


def _mutate(tmp_path, text, old, new):
    assert old in text
    p = tmp_path / "isd.xml"
    p.write_text(text.replace(old, new))
    return p


@pytest.mark.parametrize(
    "old, new, section, field",
    [
        ("EPH>", "EPHX>", "EPH", None),  # both tags renamed: the section is missing
        ("<NUMPOINTS>1036</NUMPOINTS>", "<NUMPOINTS>1035</NUMPOINTS>", "EPH", "EPHEMLISTList/EPHEMLIST"),
        ("<AVGLINERATE>2.400000000000000e+04", "<AVGLINERATE>fast", "IMD", "IMAGE/AVGLINERATE"),
        ("<DETROTANGLE>0.000000000000000e+00", "<DETROTANGLE>1.0e-03", "GEO",
         "DETECTOR_MOUNTING/BAND_P/DETECTOR_ARRAY/DETROTANGLE"),
        ("<ATTLIST>1.000000000000000e+00 -9.18", "<ATTLIST>1.000000000000000e+00 -8.18", "ATT", "ATTLISTList/ATTLIST"),
        ("<PD>7.949165000000000e+03</PD>", "<PD>-1</PD>", "GEO", "PRINCIPAL_DISTANCE/PD"),
        ("<FIRSTLINETIME>2017-05-25T13:37:39.990313Z", "<FIRSTLINETIME>2017-05-25T13:37:40.990313Z", "IMD",
         "IMAGE/FIRSTLINETIME"),
    ],
)
def test_isd_errors_name_the_field(tmp_path, old, new, section, field):
    text = rpc_path("rpcm_wv01_2017.xml").read_text()
    path = _mutate(tmp_path, text, old, new)
    with pytest.raises(ISDFormatError) as info:
        read_dg_isd(path)
    assert (info.value.section, info.value.field) == (section, field)
    assert str(path) in str(info.value)


def test_isd_not_xml_or_not_isd(tmp_path):
    p = tmp_path / "bad.xml"
    p.write_text("<isd><IMD>")
    with pytest.raises(ISDFormatError, match="not well-formed"):
        read_dg_isd(p)
    p.write_text("<other/>")
    with pytest.raises(ISDFormatError, match="root element"):
        read_dg_isd(p)


# --- support file -----------------------------------------------------------------------------
def test_support_json_round_trip(models, tmp_path):
    model = _perturbed(models["rpcm_wv01_2012_fullisd.xml"], 3).with_effects(light_time=False)
    path = tmp_path / "model.json"
    write_ephemeris_json(model, path)
    back = read_ephemeris_json(path)
    assert back == model
    assert np.array_equal(back.corrections, model.corrections)  # bit for bit
    assert back.corrections.tobytes() == model.corrections.tobytes()
    lon, lat = model.localize([10.0, 30000.0], [5.0, 20000.0], 60.0)
    np.testing.assert_array_equal(back.project(lon, lat, 60.0), model.project(lon, lat, 60.0))
    doc = json.loads(path.read_text())
    assert set(doc["corrections"]) == set(CORRECTION_NAMES)
    assert doc["support"]["source"].endswith("rpcm_wv01_2012_fullisd.xml")
    # bad documents name the key
    del doc["corrections"]["kappa_rad"]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="kappa_rad"):
        read_ephemeris_json(path)
    path.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="'format'"):
        read_ephemeris_json(path)


def test_default_sigmas_documented():
    assert list(DEFAULT_SIGMAS) == list(CORRECTION_NAMES)
    for name, s in DEFAULT_SIGMAS.items():
        assert s.sigma > 0 and s.unit and s.description
        assert f"_{s.unit.split('/')[0]}" in name  # the unit is part of the name: "_mm", "_rad", "_m"


# --- the GTSAM factor ---------------------------------------------------------------------------
KEY_C, KEY_P = gtsam.symbol("c", 0), gtsam.symbol("p", 0)
NUM_STEP_CORR = 1e-5  # numericalDerivative11 step in every correction unit (mm, rad, m, per s, per s^2)
NUM_STEP_M = 1e-2  # ground point step, metres


@pytest.fixture(scope="module")
def factor_scene(models):
    model = _perturbed(models["rpcm_wv01_2017.xml"], 4)
    frame = _frame(model)
    lon, lat = model.localize(30000.0, 4000.0, 250.0)
    p = frame.geodetic2enu(lon, lat, 250.0)
    return model, frame, p


def _values(corr, point=None):
    v = gtsam.Values()
    v.insert(KEY_C, np.asarray(corr, float))
    if point is not None:
        v.insert(KEY_P, np.asarray(point, float))
    return v


def test_factor_zero_residual_at_truth(factor_scene):
    model, frame, p = factor_scene
    f = ephemeris_factor(model, frame, KEY_C, [30000.0, 4000.0], 0.5, point_m=p)
    assert np.abs(f.unwhitenedError(_values(model.corrections))).max() < ATOL_PX


def test_factor_jacobians_vs_numerical_derivative(factor_scene):
    model, frame, p = factor_scene
    meas = [30000.4, 3999.7]
    f = ephemeris_factor(model, frame, KEY_C, meas, 0.5, point_key=KEY_P)
    x, pt = np.array(model.corrections), np.asarray(p, float)
    J = f.linearize(_values(x, pt))
    A, _ = J.jacobian()
    A = A * 0.5  # unwhiten (isotropic sigma 0.5 px)
    Jc_num = numericalDerivative11(lambda c: f.unwhitenedError(_values(c, pt)), x, NUM_STEP_CORR)
    Jp_num = numericalDerivative11(lambda q: f.unwhitenedError(_values(x, q)), pt, NUM_STEP_M)
    Jc, Jp = A[:, :N_CORRECTIONS], A[:, N_CORRECTIONS:]
    # numerical noise FD_NOISE_PX / step; truncation with 1e-5 rad of attitude ~1e-5 relative
    for an, num, step in ((Jc, Jc_num, NUM_STEP_CORR), (Jp, Jp_num, NUM_STEP_M)):
        err = np.abs(an - num).max()
        assert err <= FD_NOISE_PX / step + 1e-5 * np.abs(an).max(), err
    # the same blocks as the model's implicit-function Jacobians
    _, Jc2, Jp2 = ephemeris_factor_error(model, frame, x, pt, meas, True)
    np.testing.assert_allclose(Jc, Jc2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Jp, Jp2, rtol=1e-9, atol=1e-12)


def test_factor_free_subset_and_guards(factor_scene, monkeypatch):
    model, frame, p = factor_scene
    free = ["phi_rad", "f_mm", "Z_m"]
    idx = [CORRECTION_NAMES.index(n) for n in free]
    f = ephemeris_factor(model, frame, KEY_C, [30000.0, 4000.0], 1.0, point_m=p, free=free)
    x = np.array(model.corrections[idx])
    Jnum = numericalDerivative11(lambda c: f.unwhitenedError(_values(c)), x, NUM_STEP_CORR)
    A, _ = f.linearize(_values(x)).jacobian()
    assert A.shape == (2, 3)
    assert np.abs(A - Jnum).max() <= FD_NOISE_PX / NUM_STEP_CORR + 1e-5 * np.abs(A).max()
    # no Jacobian work when none is requested
    monkeypatch.setattr(EphemerisModel, "project_ecef_jacobians", lambda *a, **k: pytest.fail("Jacobian computed"))
    f.error(_values(x))
    monkeypatch.undo()
    with pytest.raises(ValueError, match="Vector of 3"):
        f.error(_values(np.zeros(23)))
    with pytest.raises(ValueError, match="exactly one"):
        ephemeris_factor(model, frame, KEY_C, [1.0, 2.0])
    with pytest.raises(ValueError, match="unknown correction"):
        ephemeris_factor(model, frame, KEY_C, [1.0, 2.0], point_m=p, free=["zoom"])


# --- simulated adjustments ---------------------------------------------------------------------
def _gcps(model_true, frame, rng, n_side, noise_px):
    """Ground control through the true model: pixels on a grid, heights uniform in [-200, 600] m."""
    sd = model_true.support
    u = np.linspace(0.04, 0.96, n_side)
    c, r = (a.ravel() for a in np.meshgrid(u * sd.n_cols, u * sd.n_rows))
    h = rng.uniform(-200.0, 600.0, c.size)
    lon, lat = model_true.localize(c, r, h)
    pts = frame.geodetic2enu(lon, lat, h)
    z = np.stack([c, r], -1) + rng.normal(0.0, noise_px, (c.size, 2)) if noise_px else np.stack([c, r], -1)
    return pts, z


GN_FAST = {"rel_tol": 1e-10, "max_halvings": 2}  # the problem is linear to ~1e-6: 3-4 iterations


def test_noise_free_recovery_of_determinable_corrections(models):
    """Attitude offsets and rates and the focal length, free without a prior, from exact GCPs."""
    model = models["rpcm_wv01_2017.xml"]
    frame = _frame(model)
    free = ["omega_rad", "phi_rad", "kappa_rad", "omega_rate_rad_s", "phi_rate_rad_s", "kappa_rate_rad_s", "f_mm"]
    idx = [CORRECTION_NAMES.index(n) for n in free]
    rng = np.random.default_rng(5)
    truth = np.zeros(N_CORRECTIONS)
    truth[idx] = 3.0 * rng.normal(0.0, SIGMAS[idx])
    pts, z = _gcps(model.with_corrections(truth), frame, rng, 4, 0.0)
    res = adjust_corrections(model, frame, pts, z, 0.1, free=free, prior_sigmas=None, **GN_FAST)
    assert res.converged
    # in units of the a-priori sigmas: float64 floor of pixels (1e-9) over the weakest
    # direction's leverage (the rates: 1 sigma moves the image ends by ~0.5 px)
    assert np.abs((res.corrections - truth[idx]) / SIGMAS[idx]).max() < 1e-6
    assert np.abs(res.residuals_px).max() < ATOL_PX


def test_nees_with_priors_is_calibrated(models):
    """Truth drawn from the prior, 0.5 px noise, all 23 corrections with DEFAULT_SIGMAS priors.

    For a linear-Gaussian problem the posterior error's NEES is chi-square with 23
    degrees of freedom; the model is linear to ~1e-6 over these corrections, so the
    sum over N seeded trials must lie in the two-sided 99 % band of chi2(23 N).
    """
    model = models["rpcm_wv01_2017.xml"]
    frame = _frame(model)
    rng = np.random.default_rng(20240611)
    n_trials, sigma_px = 20, 0.5
    nees = []
    for _ in range(n_trials):
        truth = rng.normal(0.0, SIGMAS)
        pts, z = _gcps(model.with_corrections(truth), frame, rng, 3, sigma_px)
        res = adjust_corrections(model, frame, pts, z, sigma_px, **GN_FAST)
        e = res.corrections - truth
        nees.append(float(e @ np.linalg.solve(res.covariance, e)))
        assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
    dof = N_CORRECTIONS * n_trials
    lo, hi = stats.chi2.ppf([0.005, 0.995], dof)
    assert lo <= sum(nees) <= hi, (sum(nees) / n_trials, lo / n_trials, hi / n_trials)


def test_without_prior_the_rank_deficiency_is_named(models):
    model = models["rpcm_wv01_2017.xml"]
    frame = _frame(model)
    rng = np.random.default_rng(6)
    pts, z = _gcps(_perturbed(model, 7, 1.0), frame, rng, 4, 0.3)
    with pytest.raises(RankDeficiencyError) as info:
        adjust_corrections(model, frame, pts, z, 0.3, prior_sigmas=None)
    desc = [d.description for d in info.value.directions]
    position = ("X_m", "Y_m", "Z_m")
    attitude = ("omega_rad", "phi_rad", "kappa_rad")
    # a shift of the sensor is seen as a rotation of the camera (1 m ~ 1.6 urad from 620 km)
    assert any(any(p in d for p in position) and any(a in d for a in attitude) for d in desc), desc
    # the principal distance and the across-track scale y1 are the same image scale
    assert any("f_mm" in d and "y1_mm" in d for d in desc), desc
    assert "DEFAULT_SIGMAS" in str(info.value)


# --- the compiled engine against the numpy reference (issue 15) ----------------------------------
# The kernels of `factors._ephemeris_kernels` re-implement `EphemerisModel._evaluate` point by point;
# the numpy code stays the definition. Both stop Newton at 1e-8 px from the same start, so the pixels
# differ by the float64 floor of one evaluation (~2e-9 px on a 35,000-pixel image, 1e-13 relative).
ENGINE_RTOL = 1e-9  # the brief's bound for projections, relative
ENGINE_ATOL_PX = 1e-8  # and absolute near col = 0 (the solver's tolerance)
ENGINE_JAC_RTOL = 1e-9  # Jacobians: relative to the largest entry of their column

EFFECT_SETS = [{}, {"aberration": False, "light_time": False, "refraction": False}, {"refraction": False},
               {"aberration": False}, {"light_time": False}]


def _engine_points(model, n=7, heights=(-400.0, 0.0, 2500.0)):
    sd = model.support
    u = np.linspace(0.0, 1.0, n)
    c, r, h = (a.ravel() for a in np.meshgrid(u * (sd.n_cols - 1), u * (sd.n_rows - 1), heights))
    lon, lat = model.localize(c, r, h)
    return lon, lat, h


def _column_close(a, b, rtol, name):
    scale = np.abs(b).max(axis=tuple(range(b.ndim - 1)), keepdims=True)
    err = np.abs(a - b) / np.where(scale > 0, scale, 1.0)
    assert err.max() <= rtol, f"{name}: max |a - b| / column scale = {err.max():.3g}"


@pytest.mark.parametrize("effects", EFFECT_SETS)
def test_compiled_projection_equals_numpy_reference(models, effects):
    model = _perturbed(models["rpcm_wv01_2017.xml"], 11).with_effects(**effects)
    lon, lat, h = _engine_points(model)
    # add points that fail: 550 km along track (outside the samples) and the antipode (below the horizon)
    lon = np.concatenate([lon, [lon[0], lon[0] - 180.0]])
    lat = np.concatenate([lat, [lat[0] + 5.0, -lat[0]]])
    h = np.concatenate([h, [0.0, 0.0]])
    a = model.project(lon, lat, h, full_output=True)
    b = model.project(lon, lat, h, full_output=True, engine="numpy")
    np.testing.assert_array_equal(a.status, b.status)
    assert np.all(a.status[-2:] != 0) and np.all(a.status[:-2] == 0)
    if model.refraction:  # the horizon test is the refraction's cos z > 0
        assert a.status[-2] == 1 and a.status[-1] == 2
    ok = a.status == 0
    np.testing.assert_allclose(a.col[ok], b.col[ok], rtol=ENGINE_RTOL, atol=ENGINE_ATOL_PX)
    np.testing.assert_allclose(a.row[ok], b.row[ok], rtol=ENGINE_RTOL, atol=ENGINE_ATOL_PX)
    assert np.abs(a.iterations - b.iterations).max() <= 1  # the same Newton, up to the last rounding
    # the ECEF entry and a starting guess: the same
    p = geodetic2ecef(lon[ok], lat[ok], h[ok])
    guess = (a.col[ok] + 0.3, a.row[ok] - 0.2)
    c1, r1 = model.project_ecef(p, guess=guess)
    c2, r2 = model.project_ecef(p, guess=guess, engine="numpy")
    np.testing.assert_allclose(c1, c2, rtol=ENGINE_RTOL, atol=ENGINE_ATOL_PX)
    np.testing.assert_allclose(r1, r2, rtol=ENGINE_RTOL, atol=ENGINE_ATOL_PX)


@pytest.mark.parametrize("effects", EFFECT_SETS[:3])
def test_compiled_jacobians_equal_numpy_reference(models, effects):
    model = _perturbed(models["rpcm_wv01_2012_fullisd.xml"], 12).with_effects(**effects)
    lon, lat, h = _engine_points(model, 5)
    a = model.project_jacobians(lon, lat, h)
    b = model.project_jacobians(lon, lat, h, engine="numpy")
    for x, y, name in zip(a, b, ("col", "row", "jac_ground", "jac_corrections")):
        if x.ndim == 1:
            np.testing.assert_allclose(x, y, rtol=ENGINE_RTOL, atol=ENGINE_ATOL_PX)
        else:
            _column_close(x, y, ENGINE_JAC_RTOL, name)
    p = geodetic2ecef(lon, lat, h)
    a = model.project_ecef_jacobians(p)
    b = model.project_ecef_jacobians(p, engine="numpy")
    _column_close(a[2], b[2], ENGINE_JAC_RTOL, "jac_ecef")
    _column_close(a[3], b[3], ENGINE_JAC_RTOL, "jac_corrections (ecef)")


@pytest.mark.parametrize("effects", EFFECT_SETS)
def test_compiled_partials_equal_numpy_reference_away_from_the_root(models, effects):
    """Every output of the kernel's `_evaluate` (F, F_col, F_row, F_G, F_th) at pixels that do not solve
    F = 0, against `EphemerisModel._evaluate` (the definition); eph_nodes 6, att_nodes 3 too."""
    from factors import _ephemeris_kernels as K
    from factors.ephemeris import _DEG, _ground

    base = _perturbed(models["rpcm_wv01_2017.xml"], 13).with_effects(**effects)
    for model in (base, dataclasses.replace(base, eph_nodes=6, att_nodes=3)):
        lon, lat, h = _engine_points(model, 4)
        rng = np.random.default_rng(3)
        c, r = model.project(lon, lat, h)
        c = c + rng.uniform(-40.0, 40.0, c.size)
        r = r + rng.uniform(-40.0, 40.0, r.size)
        g = _ground(lon * _DEG, lat * _DEG, h)
        ref = model._evaluate(c, r, g, "all")
        out = np.empty((c.size, 2, K.N_OUT))
        ok = np.empty(c.size, np.bool_)
        K.evaluate_kernel(c, r, model._ground_args(g), *model._kernel_model, 2, out, ok)
        np.testing.assert_array_equal(ok, ref.ok)
        _column_close(out[:, :, 0], ref.F, 1e-9, "F")
        _column_close(out[:, :, 1], ref.F_col, 1e-12, "F_col")
        _column_close(out[:, :, 2], ref.F_row, 1e-9, "F_row")
        _column_close(out[:, :, 3:6], ref.F_G, 1e-9, "F_G")
        _column_close(out[:, :, 6:], ref.F_th, 1e-9, "F_th")


def test_engine_is_validated(models):
    model = models["rpcm_wv01_2017.xml"]
    with pytest.raises(ValueError, match="engine"):
        model.project(0.0, 0.0, 0.0, engine="fortran")
    with pytest.raises(ValueError, match="engine"):
        model.project_ecef_jacobians([[6.4e6, 0.0, 0.0]], engine="gpu")
    # empty batches pass through
    c, r = model.project(np.zeros(0), np.zeros(0), np.zeros(0))
    assert c.shape == (0,) and r.shape == (0,)


def test_sensor_guess_gives_the_same_pixels(models):
    from factors.sensors import EphemerisSensor

    model = _perturbed(models["rpcm_wv01_2017.xml"], 14)
    frame = _frame(model)
    lon, lat, h = _engine_points(model, 3, (100.0,))
    p = frame.geodetic2enu(lon, lat, h)
    sn = EphemerisSensor(model, frame)
    a = sn.project_jacobians(p)
    b = sn.project_jacobians(p, guess=a.pixels + 0.4)
    np.testing.assert_allclose(b.pixels, a.pixels, rtol=0, atol=ATOL_PX)
    _column_close(b.J_params, a.J_params, 1e-9, "J_params")
    np.testing.assert_allclose(sn.project(p, guess=a.pixels).pixels, a.pixels, rtol=0, atol=ATOL_PX)
    with pytest.raises(ValueError, match="guess"):
        sn.project(p, guess=a.pixels[:2])


# --- the batch adjustment against the GTSAM graph (issue 15) -------------------------------------
# Both run the same Gauss-Newton (estimation.solvers.gauss_newton's rules) on the same residuals; the
# graph path eliminates one CustomFactor per control point in GTSAM, the batch path solves the stacked
# system in numpy. Agreement is limited by the float64 floor of the projections (~1e-9 px per residual),
# which decides the last accepted step: here ~1e-9 of the posterior sigmas.
PATH_RTOL = 1e-6  # the brief's bound for adjusted corrections and covariances, relative


def _assert_same_adjustment(a, b):
    sd = np.sqrt(np.diag(b.covariance))
    assert a.names == b.names
    assert np.abs(a.corrections - b.corrections).max() <= PATH_RTOL * np.abs(b.corrections).max()
    assert np.all(np.abs(a.corrections - b.corrections) <= PATH_RTOL * sd)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=PATH_RTOL,
                               atol=PATH_RTOL * np.abs(b.covariance).max())
    corr = np.abs(a.covariance - b.covariance) / np.outer(sd, sd)
    assert corr.max() <= PATH_RTOL
    np.testing.assert_allclose(a.residuals_px, b.residuals_px, rtol=0, atol=1e-6)
    assert a.error == pytest.approx(b.error, rel=PATH_RTOL)
    assert a.converged and b.converged
    np.testing.assert_allclose(a.model.corrections, b.model.corrections, rtol=PATH_RTOL,
                               atol=PATH_RTOL * np.abs(b.model.corrections).max())


@pytest.mark.parametrize("case", ["prior", "no_prior_subset", "prior_subset"])
def test_batch_adjustment_equals_the_graph_path(models, case):
    model = models["rpcm_wv01_2017.xml"]
    frame = _frame(model)
    rng = np.random.default_rng({"prior": 31, "no_prior_subset": 32, "prior_subset": 33}[case])
    truth = rng.normal(0.0, SIGMAS)
    pts, z = _gcps(model.with_corrections(truth), frame, rng, 4, 0.5)
    kw = {}
    if case == "no_prior_subset":
        kw = dict(free=["omega_rad", "phi_rad", "kappa_rad", "omega_rate_rad_s", "phi_rate_rad_s", "f_mm"],
                  prior_sigmas=None)
    elif case == "prior_subset":
        kw = dict(free=["X_m", "phi_rad", "y1_mm", "f_mm", "kappa_acc_rad_s2"],
                  prior_sigmas=[2.0, 2e-5, 0.01, 0.1, 1e-6])
    a = adjust_corrections(model, frame, pts, z, 0.5, **kw)
    b = adjust_corrections(model, frame, pts, z, 0.5, path="graph", **kw)
    _assert_same_adjustment(a, b)
    assert "converged" in a.message and a.residuals_px.shape == (16, 2)


def test_batch_adjustment_options_and_failures(models):
    from estimation.solvers import ConvergenceError

    model = models["rpcm_wv01_2017.xml"]
    frame = _frame(model)
    rng = np.random.default_rng(34)
    pts, z = _gcps(_perturbed(model, 8, 1.0), frame, rng, 3, 0.3)
    with pytest.raises(ValueError, match="path"):
        adjust_corrections(model, frame, pts, z, path="fast")
    with pytest.raises(ConvergenceError):
        adjust_corrections(model, frame, pts, z, 0.3, max_iter=1, rel_tol=0.0)
    res = adjust_corrections(model, frame, pts, z, 0.3, max_iter=1, rel_tol=0.0, raise_on_failure=False)
    assert not res.converged and res.iterations == 1
    with pytest.raises(TypeError):
        adjust_corrections(model, frame, pts, z, 0.3, tolerance=1.0)
    # a control point the model cannot see: the batch path names it
    far = pts.copy()
    far[2] += [0.0, 600_000.0, 0.0]
    with pytest.raises(EphemerisError) as info:
        adjust_corrections(model, frame, far, z, 0.3)
    assert 2 in info.value.indices.tolist()


def test_whitened_solve_against_lstsq():
    from factors.ephemeris_factor import whitened_solve

    rng = np.random.default_rng(35)
    A = rng.normal(size=(60, 5)) * np.array([1e-6, 1.0, 1e5, 3.0, 1e-2])  # columns of very different units
    b = rng.normal(size=60)
    dx, C = whitened_solve(A, b, covariance=True)
    np.testing.assert_allclose(dx, np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-10)
    np.testing.assert_allclose(C, np.linalg.inv(A.T @ A), rtol=1e-9)
    # nearly collinear columns (scaled condition number 2e6): the QR fallback, a least-squares solution
    # (the solution itself is determined only to ~cond x eps relative, so compare the residual norms)
    B = A.copy()
    B[:, 4] = B[:, 3] * 1e-2 * (1.0 + 1e-6 * rng.normal(size=60))
    dx = whitened_solve(B, b)
    best = np.linalg.norm(B @ np.linalg.lstsq(B, b, rcond=None)[0] - b)
    # rel 1e-10: evaluating the residual itself (columns of 1e-6..1e5, B @ dx cancelling) rounds at ~5e-12
    # relative, and the two solvers' residuals differ by that with numpy 2.4's BLAS
    assert np.linalg.norm(B @ dx - b) == pytest.approx(best, rel=1e-10)
    B[:, 4] = B[:, 3]
    with pytest.raises(np.linalg.LinAlgError):
        whitened_solve(B, b)
