"""usgscsm cameras (factors.csm) against usgscsm itself.

The truth is independent of this package: `tests/data/csm/usgscsm_values` holds what usgscsm
(ba32d13, built on this machine) computes on each ISD, and `usgscsm_unit_tests.json` the
numbers usgscsm's own unit tests assert, with the fixtures' modifications (SOURCES.md there).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from factors.csm import CSMFormatError, Distortion, read_csm

DATA = Path(__file__).parent / "data" / "csm"
NAMES = ("constVelocityLineScan", "orbitalLineScan", "flippedOrbitalLineScan", "ctxLineScan", "toughLroNacLineScan",
         "simpleFramerISD", "orbitalFramer", "jitterFramer", "dawnfc_radtan")
LINE_SCANNERS = NAMES[:5]
GROUND_TOL_M = 1e-4  # the 0.1 mm
IMAGE_TOL_PX = 1e-3
CONVERGED_PX = 1e-3  # usgscsm's own ground-to-image reports a larger last update where it did not converge


def _table(rows) -> np.ndarray:
    """Rows of numbers, None (a value usgscsm does not report: frame models set no achieved
    precision) as NaN."""
    return np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=float)


def _converged(achieved) -> np.ndarray:
    return ~(np.abs(achieved) >= CONVERGED_PX)  # NaN: not reported (frame models, direct projection)


@pytest.fixture(scope="module", params=NAMES)
def case(request):
    name = request.param
    return name, read_csm(DATA / f"{name}.json"), json.loads((DATA / "usgscsm_values" / f"{name}.json").read_text())


def test_image_to_ground_matches_usgscsm(case):
    """Every grid point at the minimum, zero and maximum reference heights (147 + 3 per file)
    within 0.1 mm of usgscsm's imageToGround, CTX, LRO NAC (2x2 summing) and Dawn FC included."""
    name, m, ref = case
    a = _table(ref["image_to_ground"])
    x, y, z = m.image_to_ground_ecef(a[:, 0], a[:, 1], a[:, 2])
    err = np.linalg.norm(np.column_stack([x, y, z]) - a[:, 3:6], axis=1)
    assert err.max() < GROUND_TOL_M, (name, err.max())


def test_ground_to_image_matches_usgscsm(case):
    """usgscsm's groundToImage of those ground points, where its own iteration converged,
    within 1e-3 px (line and sample)."""
    name, m, ref = case
    a = _table(ref["ground_to_image"])
    ok = _converged(a[:, 5])
    assert ok.mean() > 0.8, name
    line, sample = m.ground_to_image_ecef(a[ok, 0], a[ok, 1], a[ok, 2])
    assert np.abs(line - a[ok, 3]).max() < IMAGE_TOL_PX and np.abs(sample - a[ok, 4]).max() < IMAGE_TOL_PX, name


def test_round_trips_to_a_micro_pixel(case):
    """image -> ground (each height) -> image returns the pixel to 1e-6 px wherever the ray
    meets the body. simpleFramerISD's transverse coefficients are degenerate (distorted y =
    undistorted x), so there, as in usgscsm, only its diagonal line = sample round-trips."""
    name, m, _ = case
    g = np.linspace(0.0, 1.0, 9)
    L, S = np.meshgrid(g * m.n_lines, g * m.n_samples, indexing="ij")
    L, S = L.ravel(), S.ravel()
    if name == "simpleFramerISD":
        L, S = L[L == S], S[L == S]
    for h in (*m.height_range_m, 0.0):
        if m.semi_minor_m + h < 0.5 * m.semi_minor_m:  # the 10 m spheres' -1 km: no body left
            continue
        x, y, z, missed = m.image_to_ground_ecef(L, S, h, full_output=True)
        line, sample = m.ground_to_image_ecef(x[~missed], y[~missed], z[~missed])
        assert (~missed).sum() >= min(3, L.size)  # the 10 m spheres fill only the centre of their images
        err = np.maximum(np.abs(line - L[~missed]), np.abs(sample - S[~missed]))
        assert err.max() < 1e-6, (name, h, err.max())


def test_line_scan_scale_constants_match_usgscsm(case):
    """gsd, flying height, half swath and half time (the scales of the 16 parameters)."""
    name, m, ref = case
    if name not in LINE_SCANNERS:
        pytest.skip("a frame model has no scale constants")
    s = ref["scale"]
    got = (m.gsd_m, m.flying_height_m, m.half_swath_m, m.half_time_s)
    want = (s["m_gsd"], s["m_flyingHeight"], s["m_halfSwath"], s["m_halfTime"])
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_parameters_match_usgscsm(case):
    """The parameter names and initial values are usgscsm's; with parameters set (usgscsm's
    units), groundToImage of the nominal ground points and the adjusted model's own
    imageToGround agree with usgscsm as the nominal model does."""
    name, m, ref = case
    assert [p["name"].strip() for p in ref["parameters"]] == list(m.parameter_names)
    np.testing.assert_allclose(m.params, [p["value"] for p in ref["parameters"]], rtol=0, atol=1e-9)
    for adj in ref["adjusted"]:
        mm = m.with_params(adj["parameter_values"])
        a = _table(adj["points"])
        x, y, z = mm.image_to_ground_ecef(a[:, 0], a[:, 1], 0.0)
        err = np.linalg.norm(np.column_stack([x, y, z]) - a[:, 8:11], axis=1)
        assert err.max() < GROUND_TOL_M, (name, adj["label"], err.max())
        ok = _converged(a[:, 7])
        line, sample = mm.ground_to_image_ecef(a[ok, 2], a[ok, 3], a[ok, 4])
        assert np.abs(line - a[ok, 5]).max() < IMAGE_TOL_PX, (name, adj["label"])
        assert np.abs(sample - a[ok, 6]).max() < IMAGE_TOL_PX, (name, adj["label"])


# ---------------------------------------------------------------- usgscsm's own unit tests
UNIT = json.loads((DATA / "usgscsm_unit_tests.json").read_text())["records"]
FIXTURES = {"ConstVelocityLineScanSensorModel": "constVelocityLineScan", "OrbitalLineScanSensorModel": "orbitalLineScan",
            "FlippedOrbitalLineScanSensorModel": "flippedOrbitalLineScan", "FrameSensorModel": "simpleFramerISD",
            "FrameStateTest": "simpleFramerISD", "OrbitalFrameSensorModel": "orbitalFramer",
            "JitterFrameSensorModel": "jitterFramer"}
STATE_FIELDS = {"m_focalLength": "focal_mm", "m_majorAxis": "semi_major_m", "m_minorAxis": "semi_minor_m",
                "m_detectorSampleSumming": ("summing", 1), "m_detectorLineSumming": ("summing", 0),
                "m_startingDetectorSample": ("starting_detector", 1), "m_startingDetectorLine": ("starting_detector", 0)}


def _modified(model, mods):
    """The fixture's model with the test's modifications (a model-state field, or parameters)."""
    params = np.array(model.params, float)
    for mod in mods:
        if mod["target"] == "parameter":
            params[int(mod["field"])] = mod["value"]
            continue
        attr = STATE_FIELDS[mod["field"]]
        if isinstance(attr, tuple):
            arr = np.array(getattr(model, attr[0]), float)
            arr[attr[1]] = mod["value"]
            model = dataclasses.replace(model, **{attr[0]: arr})
        else:
            model = dataclasses.replace(model, **{attr: float(mod["value"])})
    return model.with_params(params)


def _tol(rec):
    t = rec["tolerance"]["value"]
    return 1e-12 if isinstance(t, str) else float(t)  # "4 ULP" (EXPECT_DOUBLE_EQ) at these magnitudes


GROUND_CASES = [r for r in UNIT if r["fixture"] in FIXTURES and r["call"] in (
    "imageToGround", "setParameterValue(...) then imageToGround") and {"x", "y", "z"} <= set(r["expected"])]


@pytest.mark.parametrize("rec", GROUND_CASES, ids=[f"{r['fixture']}.{r['test']}" for r in GROUND_CASES])
def test_usgscsm_unit_test_image_to_ground(rec):
    """usgscsm's asserted imageToGround values (28 cases: centre, off-body, focal length,
    axes, summing, starting detector and position/rotation edits), within their tolerances."""
    m = _modified(read_csm(DATA / f"{FIXTURES[rec['fixture']]}.json"), rec["modifications"])
    i = rec["inputs"]
    got = m.image_to_ground_ecef(i["line"], i["sample"], i["height"])
    want = [rec["expected"][k] for k in "xyz"]
    tol = _tol(rec) * (max(1.0, np.max(np.abs(want))) if isinstance(rec["tolerance"]["value"], str) else 1.0)
    np.testing.assert_allclose(np.ravel(got), want, rtol=0, atol=tol)


INVERSION_CASES = [r for r in UNIT if r["fixture"] in FIXTURES and "groundToImage" in r["call"]
                   and "imageToGround" in r["call"]]


@pytest.mark.parametrize("rec", INVERSION_CASES, ids=[f"{r['fixture']}.{r['test']}" for r in INVERSION_CASES])
def test_usgscsm_unit_test_inversions(rec):
    """usgscsm's round-trip assertions (image -> ground at a height -> image), within their
    tolerances; the jitter fixture over its 17 x 17 points."""
    m = read_csm(DATA / f"{FIXTURES[rec['fixture']]}.json")
    i = rec["inputs"]
    lines = np.asarray(i.get("lines", [i.get("line")]), float)
    samples = np.asarray(i.get("samples", [i.get("sample")] * len(lines)), float)
    if rec["fixture"] == "JitterFrameSensorModel":
        lines, samples = (a.ravel() for a in np.meshgrid(lines, samples, indexing="ij"))
    x, y, z = m.image_to_ground_ecef(lines, samples, i["height"])
    line, sample = m.ground_to_image_ecef(x, y, z)
    tol = _tol(rec)
    np.testing.assert_allclose(line, lines, rtol=0, atol=max(tol, 1e-10))
    np.testing.assert_allclose(sample, samples, rtol=0, atol=max(tol, 1e-10))


def test_usgscsm_unit_test_jitter_centre_and_height():
    """The jitter fixture at (8, 8) images the plain fixture's (7.75, 8.25) (usgscsm's
    JitterFrameSensorModel.Center), and orbitalLineScan at h = 100 m lies 1000.1 km from the
    centre (ImageToGroundHeight)."""
    plain, jit = read_csm(DATA / "orbitalFramer.json"), read_csm(DATA / "jitterFramer.json")
    np.testing.assert_allclose(jit.image_to_ground_ecef(8.0, 8.0, 0.0), plain.image_to_ground_ecef(7.75, 8.25, 0.0),
                               rtol=0, atol=1e-9)
    ols = read_csm(DATA / "orbitalLineScan.json")
    assert np.linalg.norm(ols.image_to_ground_ecef(8.5, 8.0, 100.0)) == pytest.approx(1000100.0, rel=1e-15)


DISTORTION_CASES = [r for r in UNIT if r["fixture"].startswith("(none") and any(
    k in r["call"] for k in ("TRANSVERSE", "RADIAL", "LROLROCNAC", "RADTAN")) and r["numeric"]]


@pytest.mark.parametrize("rec", DISTORTION_CASES, ids=[r["test"] for r in DISTORTION_CASES])
def test_usgscsm_unit_test_distortion(rec):
    """usgscsm's distortion assertions: transverse removal, radial inverse and round trip,
    LRO NAC and radtan values, within their tolerances."""
    i, e, call = rec["inputs"], rec["expected"], rec["call"]
    kind = next(k for k in ("transverse", "radial", "lrolrocnac", "radtan") if k.upper() in call)
    coef = i.get("coeffs", i.get("coeffs_[k1,k2,p1,p2,k3]"))
    d = Distortion(kind, tuple(coef), i["focal_length"])
    tol = max(_tol(rec), 1e-12)
    if call.startswith("removeDistortion(") and "then" not in call:
        np.testing.assert_allclose(d.remove(i["dx"], i["dy"]), (e["ux"], e["uy"]), rtol=0, atol=tol)
    elif call.startswith("applyDistortion(") and "then" not in call:
        np.testing.assert_allclose(d.apply(i["ux"], i["uy"]), (e["dx"], e["dy"]), rtol=0, atol=tol)
    elif call.startswith("removeDistortion"):  # remove, then apply back
        u = d.remove(i["dx"], i["dy"])
        if "ux" in e:
            np.testing.assert_allclose(u, (e["ux"], e["uy"]), rtol=0, atol=tol)
        back = d.apply(*u)
        np.testing.assert_allclose(back, (e.get("redistorted_dx", e.get("dx")), e.get("redistorted_dy", e.get("dy"))),
                                   rtol=0, atol=tol)
    else:  # apply, then remove
        dd = d.apply(i["ux"], i["uy"])
        if "dx" in e:
            np.testing.assert_allclose(dd, (e["dx"], e["dy"]), rtol=0, atol=tol)
        np.testing.assert_allclose(d.remove(*dd), (e.get("ux2", e.get("ux")), e.get("uy2", e.get("uy"))), rtol=0,
                                   atol=tol)


def test_distortion_inverses_are_exact():
    """apply and remove are each other's inverse to 1e-12 mm over a CTX-sized focal plane for
    the radial (CTX's coefficients), LRO NAC and radtan models; radial against its closed
    form at one point (u = d (1 - k0 - k1 r^2 - k2 r^4))."""
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-17.5, 17.5, (2, 500))
    for d in (Distortion("radial", (-0.00734339, 2.83759e-05, 1.2842e-08), 352.927),
              Distortion("lrolrocnac", (1.81e-05,), 699.62), Distortion("radtan", (8.4e-06, 1e-7, 1e-6, -2e-6, 0.0), 150.07)):
        np.testing.assert_allclose(d.remove(*d.apply(x, y)), (x, y), rtol=0, atol=1e-12)
    d = Distortion("radial", (-0.00734339, 2.83759e-05, 1.2842e-08), 352.927)
    r2 = 3.0**2 + 4.0**2
    np.testing.assert_allclose(d.remove(3.0, 4.0), np.multiply((3.0, 4.0), 1 - (-0.00734339 + 2.83759e-05 * r2
                                                                                  + 1.2842e-08 * r2 * r2)), rtol=1e-15)


# ---------------------------------------------------------------- bad files
def _broken(tmp_path, name, change):
    isd = json.loads((DATA / f"{name}.json").read_text())
    change(isd)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(isd))
    return p


@pytest.mark.parametrize("change, pattern", [
    (lambda d: d.pop("focal_length_model"), r"bad\.json: `focal_length_model\.focal_length`: missing"),
    (lambda d: d.update(name_model="USGS_ASTRO_SAR_SENSOR_MODEL"), r"`name_model`: 'USGS_ASTRO_SAR_SENSOR_MODEL' is not"),
    (lambda d: d.update(optical_distortion={"cahvor": {"coefficients": [0] * 6}}),
     r"`optical_distortion\.cahvor`: a usgscsm model this package does not implement; supported: radial"),
    (lambda d: d["instrument_pointing"]["quaternions"][3].__setitem__(0, 5.0),
     r"`instrument_pointing\.quaternions\[3\]`: not a unit quaternion"),
    (lambda d: d["instrument_position"]["positions"][2].__setitem__(1, "x"),
     r"`instrument_position\.positions`: must be an array of numbers"),
    (lambda d: d["instrument_position"].pop("velocities"),
     r"`instrument_position\.velocities`: missing: positions without velocities are not supported"),
    (lambda d: d.update(line_scan_rate=[[0.5, -0.85, 0.0]]), r"`line_scan_rate`: integration times"),
    (lambda d: d.update(focal2pixel_lines=[0, 0, 0]), r"`focal2pixel_lines`: with focal2pixel_samples: a singular"),
    (lambda d: d.update(image_lines=-3), r"`image_lines`: must be >= 1"),
])
def test_bad_isd_fields_are_named(tmp_path, change, pattern):
    with pytest.raises(CSMFormatError, match=pattern):
        read_csm(_broken(tmp_path, "orbitalLineScan", change))


def test_bad_files_are_named(tmp_path):
    p = tmp_path / "x.json"
    p.write_text('{"name_model": "USGS_ASTRO_FRAME_SENSOR_MODEL",\n "radii": }')
    with pytest.raises(CSMFormatError, match=r"x\.json: line 2, column 11: not JSON"):
        read_csm(p)
    p.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(CSMFormatError, match=r"x\.json: not UTF-8"):
        read_csm(p)
    with pytest.raises(CSMFormatError, match=r"nope\.json: cannot read"):
        read_csm(tmp_path / "nope.json")


LAGRANGE_CASES = [r for r in UNIT if r["call"].startswith("lagrangeInterp(") and "value" in r["expected"]]


@pytest.mark.parametrize("rec", LAGRANGE_CASES, ids=[r["test"] for r in LAGRANGE_CASES])
def test_usgscsm_unit_test_lagrange(rec):
    """usgscsm's fixed-spacing Lagrange interpolation: orders 2-8 and their reduction near the
    ends (values 2^k on 8 nodes), and a 2-vector."""
    from factors.csm.interpolation import lagrange

    i = rec["inputs"]
    v = np.asarray(i["values"], float)
    v = v.reshape(-1, 2) if np.ndim(rec["expected"]["value"]) else v[:, None]
    got = lagrange(v, 0.0, 1.0, i["time"], max_order=i.get("max_order", 8))[0]
    np.testing.assert_allclose(got, np.ravel(rec["expected"]["value"]), rtol=1e-15, atol=0)


def test_usgscsm_unit_test_attitude_and_loci():
    """usgscsm's calculateAttitudeCorrection (phi bias pi/2 x flying height -> Ry(pi/2)), the
    remote imaging loci of ConstVelocity and OrbitalFrame (the sensor position, the direction
    towards imageToGround's point), and FocalLengthAdjustment (p15 = 0.9 half swath: the
    image-to-ground focal length 0.1 f)."""
    from factors.csm.linescan import _attitude

    R = _attitude(np.array([0.0]), np.array([np.pi / 2]), np.array([0.0]))[0]
    np.testing.assert_allclose(R.ravel(), [0, 0, 1, 0, 1, 0, -1, 0, 0], atol=1e-15)
    for name, (line, sample), point in (("constVelocityLineScan", (8.5, 8.0), (1000.0, 0.0, 0.0)),
                                        ("orbitalFramer", (8.0, 8.0), (1050000.0, 0.0, 0.0))):
        m = read_csm(DATA / f"{name}.json")
        P, d = m.image_to_remote_imaging_locus(line, sample)
        G = np.array(m.image_to_ground_ecef(line, sample, 0.0))
        np.testing.assert_allclose(P, point, rtol=0, atol=1e-10)
        np.testing.assert_allclose(d, (G - P) / np.linalg.norm(G - P), rtol=0, atol=1e-10)
    m = read_csm(DATA / "constVelocityLineScan.json")
    p = np.zeros(16)
    p[15] = 0.9 * m.half_swath_m
    _, d = m.with_params(p).image_to_remote_imaging_locus(8.5, 4.0)
    np.testing.assert_allclose(d, [-0.996765758414952, -0.07974126067319616, -0.00996765758414952], rtol=0, atol=1e-14)
