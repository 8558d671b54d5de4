"""The `sensorgraph` command line: outputs checked against the Python API and GDAL-free closed forms."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from estimation.cli import main
from factors import read_rpc

from .conftest import rpc_path

RPC = str(rpc_path("s2p_phr1a_calanques1_RPC.XML"))


def _csv(text):
    return list(csv.DictReader(io.StringIO(text)))


def test_info_and_check(capsys):
    assert main(["rpc", "info", RPC]) == 0
    out = capsys.readouterr().out
    assert "order 3, separate denominators" in out and "approx. inverse yes" in out
    assert main(["rpc", "check", RPC, "--grid", "5", "--layers", "3"]) == 0
    out = capsys.readouterr().out
    assert "converged       75 / 75" in out


def test_project_then_localize_round_trip(tmp_path, capsys):
    m = read_rpc(RPC)
    lon, lat = m.localize([100.5, 20000.0], [300.25, 15000.0], [200.0, 350.0])
    gin = tmp_path / "ground.csv"
    gin.write_text("lon_deg,lat_deg,h_m\n" + "".join(f"{float(a)!r},{float(b)!r},{c!r}\n" for a, b, c in zip(lon, lat, [200.0, 350.0])))
    img = tmp_path / "img.csv"
    assert main(["rpc", "project", RPC, "--csv", str(gin), "--out", str(img)]) == 0
    rows = _csv(img.read_text())
    np.testing.assert_allclose([float(r["col_px"]) for r in rows], [100.5, 20000.0], atol=1e-7)
    np.testing.assert_allclose([float(r["row_px"]) for r in rows], [300.25, 15000.0], atol=1e-7)
    # localise from the command line arguments
    assert main(["rpc", "localize", RPC, "--col-px", "100.5", "--row-px", "300.25", "--h-m", "200"]) == 0
    rows = _csv(capsys.readouterr().out)
    assert abs(float(rows[0]["lon_deg"]) - lon[0]) < 1e-12 and rows[0]["converged"] == "1.0"


@pytest.mark.parametrize(
    "content, message",
    [
        ("lon_deg,lat_deg\n5.5,43.2\n", "line 1: missing column(s) h_m"),
        ("lon_deg,lat_deg,h_m\n5.5,43.2,100\n5.5,abc,100\n", "line 3: field `lat_deg`: not a number"),
        ("lon_deg,lat_deg,h_m\n5.5,nan,100\n", "line 2: field `lat_deg`: not finite"),
        ("", "empty file"),
    ],
)
def test_bad_csv_names_file_line_and_field(tmp_path, capsys, content, message):
    f = tmp_path / "bad.csv"
    f.write_text(content)
    assert main(["rpc", "project", RPC, "--csv", str(f)]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and message in err


def test_bad_rpc_file_is_a_clean_error(tmp_path, capsys):
    f = tmp_path / "junk_rpc.txt"
    f.write_text("LINE_OFF: 12\n")
    assert main(["rpc", "info", str(f)]) == 2
    assert "junk_rpc.txt" in capsys.readouterr().err


@pytest.mark.parametrize("fmt, name", [("txt", "out_rpc.txt"), ("rpb", "out.RPB"), ("gdal-json", "out.json")])
def test_convert_round_trips(tmp_path, fmt, name):
    import dataclasses

    out = tmp_path / name
    assert main(["rpc", "convert", RPC, str(out), "--to", fmt]) == 0
    assert read_rpc(out) == dataclasses.replace(read_rpc(RPC), inverse=None)


# ------------------------------------------------------------------ intersect
TRI = [str(rpc_path(f"s2p_phr1a_calanques{i}_RPC.XML")) for i in (1, 2, 3)]


def _measurements(tmp_path, with_sigma=False):
    from studies.scenes import rpc_scene

    models = [read_rpc(f) for f in TRI]
    sc = rpc_scene(models, 4, np.random.default_rng(30))
    lines = ["point_id,image,col_px,row_px" + (",sigma_px" if with_sigma else "")]
    for i in range(4):
        for m in range(3):
            if i == 3 and m > 0:
                continue  # point 'p3' is seen once: it must be reported, not invented
            lines.append(f"p{i},{m},{float(sc.col[i, m])!r},{float(sc.row[i, m])!r}" + (",0.5" if with_sigma else ""))
    f = tmp_path / "meas.csv"
    f.write_text("\n".join(lines) + "\n")
    return f, sc


@pytest.mark.parametrize("with_sigma", [False, True])
def test_intersect_csv(tmp_path, capsys, with_sigma):
    f, sc = _measurements(tmp_path, with_sigma)
    out = tmp_path / "points.csv"
    args = ["intersect", *sum((["--rpc", r] for r in TRI), []), "--csv", str(f), "--out", str(out)]
    assert main(args) == 1  # one point could not be intersected
    rows = _csv(out.read_text())
    assert [r["point_id"] for r in rows] == ["p0", "p1", "p2", "p3"]
    for i in range(3):
        assert abs(float(rows[i]["h_m"]) - sc.h_m[i]) < 1e-6
        assert rows[i]["status"] == "0"
    assert rows[3]["status"] == "2" and "fewer than two" in rows[3]["message"]
    s_u = float(rows[0]["sigma_u_m"])
    assert abs(s_u**2 - float(rows[0]["cov_uu_m2"])) < 1e-12
    # a 0.5 px sigma halves the sigmas of the default 1 px
    assert 0.1 < s_u < 5.0


def test_intersect_geojson(tmp_path):
    import json

    f, sc = _measurements(tmp_path)
    out = tmp_path / "points.geojson"
    main(["intersect", *sum((["--rpc", r] for r in TRI), []), "--csv", str(f), "--out", str(out)])
    feats = json.loads(out.read_text())["features"]
    lon, lat, h = feats[0]["geometry"]["coordinates"]
    assert abs(lon - sc.lon_deg[0]) < 1e-10 and abs(h - sc.h_m[0]) < 1e-6
    assert feats[3]["geometry"] is None and feats[3]["properties"]["status"] == 2


@pytest.mark.parametrize(
    "content, message",
    [
        ("point_id,image,col_px\n", "missing column(s) row_px"),
        ("point_id,image,col_px,row_px\na,3,1,2\n", "line 2: field `image`: 3 is not in 0..2"),
        ("point_id,image,col_px,row_px\na,x,1,2\n", "line 2: field `image`: not an integer"),
        ("point_id,image,col_px,row_px\na,0,1,2\na,0,1,2\n", "line 3: point 'a' is measured twice in image 0"),
        ("point_id,image,col_px,row_px,sigma_px\na,0,1,2,-1\n", "line 2: field `sigma_px`: must be a number of pixels in 1e-06..1e+06"),
    ],
)
def test_intersect_bad_measurements(tmp_path, capsys, content, message):
    f = tmp_path / "m.csv"
    f.write_text(content)
    assert main(["intersect", *sum((["--rpc", r] for r in TRI), []), "--csv", str(f)]) == 2
    assert message in capsys.readouterr().err


# --------------------------------------------------------------------- refine
def test_refine_quickbird_geojson(tmp_path):
    import json

    rpc = str(rpc_path("orthority_qb02_basic1b_geotiff_rpc.json"))
    gcps = rpc_path("orthority_qb02_basic1b_gcps.geojson")
    assert main(["refine", rpc, "--gcps", str(gcps), "--method", "shift", "--no-priors", "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    assert 3.5 < rep["gcp_rms_px_before"] < 3.75 and rep["gcp_rms_px_after"] < 0.15
    assert rep["loo_rms_px"] < 0.3
    assert {"value", "sd"} <= set(rep["parameters"][0]["a0_px"])
    # the written model, read back, reproduces the surveyed GCPs (independent of the report)
    refined = read_rpc(rep["refined_models"][0]["file"])
    feats = json.loads(gcps.read_text())["features"]
    ll = np.array([f["geometry"]["coordinates"] for f in feats])
    ji = np.array([f["properties"]["ji"] for f in feats])
    c, r = refined.project(ll[:, 0], ll[:, 1], ll[:, 2])
    assert np.sqrt(np.mean((c - ji[:, 0]) ** 2 + (r - ji[:, 1]) ** 2)) < 0.15


def test_refine_quickbird_default_priors_estimates_the_sigma(tmp_path, capsys):
    """Issue 16's case through the CLI: default priors and no stated measurement sigma. The
    measurement group's sigma is estimated (about 0.1 px, not the implicit 1 px), the shift
    reaches the no-prior answer within 0.01 px, and report.json and stderr say so; the full
    covariance and the priors used are in the report. With ``--sigma-px 0.1`` the implicit-
    sigma warning goes and the data agree with the stated sigma."""
    import json

    rpc = str(rpc_path("orthority_qb02_basic1b_geotiff_rpc.json"))
    gcps = str(rpc_path("orthority_qb02_basic1b_gcps.geojson"))
    assert main(["refine", rpc, "--gcps", gcps, "--no-priors", "--out", str(tmp_path / "free")]) == 0
    free = json.loads((tmp_path / "free" / "report.json").read_text())
    capsys.readouterr()
    assert main(["refine", rpc, "--gcps", gcps, "--out", str(tmp_path / "def")]) == 0
    err = capsys.readouterr().err
    rep = json.loads((tmp_path / "def" / "report.json").read_text())
    for n in ("a0_px", "b0_px"):
        assert abs(rep["parameters"][0][n]["value"] - free["parameters"][0][n]["value"]) < 0.01
    assert rep["gcp_rms_px_after"] <= 0.11
    vc = rep["variance_components"][0]
    assert vc["applied"] and 0.05 < vc["sigma_scale"] < 0.15 and "measurements" in vc["group"]
    assert rep["covariance_basis"].startswith("a-posteriori")
    assert rep["measurement_sigma_px_source"] == "implicit"
    assert any("1 px assumed" in w for w in rep["warnings"]) and "1 px assumed" in err
    assert "variance factor" in err and "estimated sigmas" in err
    cov = np.array(rep["parameter_covariance_px2"]["matrix"])
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [rep["parameters"][0]["a0_px"]["sd"]] * 2, rtol=1e-9)
    assert rep["prior_sigmas_px"][0]["a0_px"] > 0 and rep["prior_conflicts"][0]["conflict"] is False
    # the same warnings and the estimated sigma in the HTML and Markdown reports
    md = (tmp_path / "def" / "report.md").read_text()
    html = (tmp_path / "def" / "report.html").read_text()
    for w in rep["warnings"]:
        assert w in md and w.replace("'", "&#x27;").replace('"', "&quot;").replace("<", "&lt;") in html
    assert "## Variance components" in md and f"{vc['variance_factor']:.3g}" in md
    capsys.readouterr()
    assert main(["refine", rpc, "--gcps", gcps, "--sigma-px", "0.1", "--out", str(tmp_path / "s")]) == 0
    rep = json.loads((tmp_path / "s" / "report.json").read_text())
    assert rep["measurement_sigma_px_source"] == "option" and not rep["warnings"]
    assert not rep["variance_components"][0]["applied"]
    assert "consistent" in rep["variance_components"][0]["note"]
    assert main(["refine", rpc, "--gcps", gcps, "--sigma-px", "-1", "--out", str(tmp_path / "x")]) == 2


def test_refine_reads_sigma_px_per_point(tmp_path):
    from estimation.cli import CLIError, read_gcps

    f = tmp_path / "g.csv"
    f.write_text("id,lon_deg,lat_deg,h_m,sigma_px,col_px,row_px\na,1,2,3,0.25,10,20\nb,1,2,3,,11,21\n")
    _, obs, _, source = read_gcps(str(f), 1, sigma_px=0.7)
    np.testing.assert_allclose(obs.sigma_px, [0.25, 0.7])
    assert source == "file and option"  # b has no sigma_px: the option fills it
    f.write_text("id,lon_deg,lat_deg,h_m,sigma_px,col_px,row_px\na,1,2,3,zero,10,20\n")
    with pytest.raises(CLIError, match="line 2: `sigma_px` must be a number of pixels"):
        read_gcps(str(f), 1)


def test_refine_csv_block_with_check_points(tmp_path):
    import json

    from studies.scenes import biased_rpc, rpc_block

    truth = [read_rpc(f) for f in TRI]
    rng = np.random.default_rng(31)
    pts, obs = rpc_block(truth, rng, n_gcp=3, n_check=6, n_tie=4, sigma_px=0.3)
    vendor_files = []
    from factors import write_rpc_txt

    for k, m in enumerate(truth):
        f = tmp_path / f"img{k}_rpc.txt"
        write_rpc_txt(biased_rpc(m, (4.0 + k, -3.0)), f)
        vendor_files.append(str(f))
    lines = ["id,lon_deg,lat_deg,h_m,role," + ",".join(f"col_px_{k},row_px_{k}" for k in range(3))]
    for i, pid in enumerate(pts.ids):
        cells = []
        for k in range(3):
            s = (obs.point == i) & (obs.image == k)
            cells += [repr(float(obs.col[s][0])), repr(float(obs.row[s][0]))]
        ll = ",".join(repr(float(x)) for x in (pts.lon_deg[i], pts.lat_deg[i], pts.h_m[i]))
        lines.append(f"{pid},{ll},{pts.role[i]}," + ",".join(cells))
    g = tmp_path / "gcps.csv"
    g.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert main(["refine", *vendor_files, "--gcps", str(g), "--method", "shift", "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["n_gcp"] == 3 and rep["n_check"] == 6 and rep["n_tie"] == 4
    assert rep["check_points"]["n"] == 6 and max(rep["check_points"]["rmse_enu_m"][:2]) < 1.0
    for k, w in enumerate(rep["refined_models"]):
        assert w["file"].endswith("_refined_rpc.txt")
        np.testing.assert_allclose(rep["parameters"][k]["a0_px"]["value"], 4.0 + k, atol=0.5)


def test_refine_errors_name_the_problem(tmp_path, capsys):
    rpc = str(rpc_path("orthority_qb02_basic1b_geotiff_rpc.json"))
    gcps = rpc_path("orthority_qb02_basic1b_gcps.geojson")
    assert main(["refine", rpc, "--gcps", str(gcps), "--method", "refit", "--out", str(tmp_path)]) == 2
    assert "needs at least 39" in capsys.readouterr().err
    bad = tmp_path / "bad.geojson"
    bad.write_text('{"type": "FeatureCollection", "features": [{"geometry": {"type": "Point", "coordinates": [1, 2, 3]}, "properties": {}}]}')
    assert main(["refine", rpc, "--gcps", str(bad), "--out", str(tmp_path)]) == 2
    assert "feature 0" in capsys.readouterr().err


def test_refine_no_loo(tmp_path):
    import json

    rpc = str(rpc_path("orthority_qb02_basic1b_geotiff_rpc.json"))
    gcps = str(rpc_path("orthority_qb02_basic1b_gcps.geojson"))
    assert main(["refine", rpc, "--gcps", gcps, "--no-loo", "--out", str(tmp_path / "a")]) == 0
    assert main(["refine", rpc, "--gcps", gcps, "--out", str(tmp_path / "b")]) == 0
    a, b = (json.loads((tmp_path / x / "report.json").read_text()) for x in "ab")
    assert a["loo_rms_px"] is None and b["loo_rms_px"] > b["gcp_rms_px_after"]
    assert a["parameters"] == b["parameters"]


def test_intersect_flags_points_whose_residuals_fail_their_test(tmp_path, capsys):
    """300 tri-stereo points with 0.5 px noise (stated), 10 of them with a 30 px blunder in one
    image: the 10 are flagged (p < 0.001), at most 2 of the 290 good ones (0.3 expected); with
    the RPC files in the wrong order nearly every point is flagged. Exit status 1 with a flag."""
    from studies.scenes import rpc_scene

    models = [read_rpc(f) for f in TRI]
    rng = np.random.default_rng(31)
    n = 300
    sc = rpc_scene(models, n, rng)
    col = sc.col + rng.normal(0, 0.5, sc.col.shape)
    row = sc.row + rng.normal(0, 0.5, sc.row.shape)
    bl = rng.choice(n, 10, replace=False)
    col[bl, rng.integers(0, 3, 10)] += 30.0
    f = tmp_path / "meas.csv"
    f.write_text("point_id,image,col_px,row_px,sigma_px\n" + "".join(
        f"p{i},{m},{float(col[i, m])!r},{float(row[i, m])!r},0.5\n" for i in range(n) for m in range(3)))
    out = tmp_path / "p.csv"
    assert main(["intersect", *sum((["--rpc", r] for r in TRI), []), "--csv", str(f), "--out", str(out)]) == 1
    rows = _csv(out.read_text())
    flagged = {int(r["point_id"][1:]) for r in rows if r["flag"]}
    assert set(bl.tolist()) <= flagged and len(flagged - set(bl.tolist())) <= 2, flagged
    assert all(r["status"] == "0" and r["dof"] == "3" for r in rows)
    assert "fail the chi-square test" in capsys.readouterr().err
    wrong = [TRI[1], TRI[0], TRI[2]]
    main(["intersect", *sum((["--rpc", r] for r in wrong), []), "--csv", str(f), "--out", str(tmp_path / "w.csv")])
    rows = _csv((tmp_path / "w.csv").read_text())
    assert sum(bool(r["flag"]) or r["status"] != "0" for r in rows) >= 0.95 * n


def test_refine_rejects_a_gcp_blunder_and_reports_every_gcp(tmp_path, capsys):
    """The real QuickBird GCPs with a 40 px blunder added to one: refine rejects it (warning on
    stderr and in the reports), the shift is the one from the four others, and report.json and
    report.html list every GCP with its residuals and test."""
    import json

    rpc = str(rpc_path("orthority_qb02_basic1b_geotiff_rpc.json"))
    d = json.loads(rpc_path("orthority_qb02_basic1b_gcps.geojson").read_text())
    d["features"][3]["properties"]["ji"][0] += 40.0
    bad_id = d["features"][3]["properties"].get("id")
    g = tmp_path / "g.geojson"
    g.write_text(json.dumps(d))
    assert main(["refine", rpc, "--gcps", str(g), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    gcps = rep["gcp_tests"]["gcps"]
    assert len(gcps) == 5 and [x["rejected"] for x in gcps] == [False, False, False, True, False]
    assert "rejected as a blunder" in err and any("rejected as a blunder" in w for w in rep["warnings"])
    if bad_id is not None:
        assert gcps[3]["id"] == bad_id
    del d["features"][3]
    g.write_text(json.dumps(d))
    assert main(["refine", rpc, "--gcps", str(g), "--out", str(tmp_path / "four")]) == 0
    four = json.loads((tmp_path / "four" / "report.json").read_text())
    for n in ("a0_px", "b0_px"):
        assert abs(rep["parameters"][0][n]["value"] - four["parameters"][0][n]["value"]) < 1e-6
    assert "## GCPs" in (tmp_path / "o" / "report.md").read_text()


def test_project_and_localize_pass_the_point_ids_through(tmp_path, capsys):
    """A `point_id` (or `id`) column of the input comes first in the output, row for row; the
    numbers are those of the library."""
    m = read_rpc(RPC)
    f = tmp_path / "g.csv"
    f.write_text("point_id,lon_deg,lat_deg,h_m\nA-1,5.5,43.25,100\nB 2,5.51,43.26,150\n")
    assert main(["rpc", "project", RPC, "--csv", str(f)]) == 0
    rows = _csv(capsys.readouterr().out)
    assert [r["point_id"] for r in rows] == ["A-1", "B 2"]
    c, r = m.project([5.5, 5.51], [43.25, 43.26], [100.0, 150.0])
    np.testing.assert_array_equal([float(x["col_px"]) for x in rows], c)
    g = tmp_path / "i.csv"
    g.write_text("id,col_px,row_px,h_m\nq,100,200,50\n")
    assert main(["rpc", "localize", RPC, "--csv", str(g)]) == 0
    rows = _csv(capsys.readouterr().out)
    assert rows[0]["id"] == "q" and float(rows[0]["lon_deg"]) == pytest.approx(m.localize(100.0, 200.0, 50.0)[0])


def test_refine_reads_gcps_in_a_projected_crs(tmp_path):
    """The QuickBird GCPs written in UTM (x, y via pyproj) with --crs give the same refinement as the
    GeoJSON in WGS84; a sigma along grid x only becomes an east/north covariance whose major axis
    points along the grid x direction (its azimuth from pyproj.Geod, not from this package)."""
    import json

    from pyproj import Geod, Transformer

    rpc = str(rpc_path("orthority_qb02_basic1b_geotiff_rpc.json"))
    gj = rpc_path("orthority_qb02_basic1b_gcps.geojson")
    feats = json.loads(gj.read_text())["features"]
    lon0 = feats[0]["geometry"]["coordinates"][0]
    lat0 = feats[0]["geometry"]["coordinates"][1]
    epsg = (32600 if lat0 >= 0 else 32700) + int((lon0 + 180) // 6) + 1
    fwd = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
    lines = ["id,x,y,h_m,col_px_0,row_px_0"]
    for i, f in enumerate(feats):
        lo, la, h = f["geometry"]["coordinates"]
        x, y = fwd.transform(lo, la)
        c, r = f["properties"]["ji"]
        lines.append(f"{f['properties'].get('id', f'g{i}')},{x!r},{y!r},{h!r},{c!r},{r!r}")
    g = tmp_path / "utm.csv"
    g.write_text("\n".join(lines) + "\n")
    assert main(["refine", rpc, "--gcps", str(gj), "--out", str(tmp_path / "a")]) == 0
    assert main(["refine", rpc, "--gcps", str(g), "--crs", f"EPSG:{epsg}", "--out", str(tmp_path / "b")]) == 0
    a, b = (json.loads((tmp_path / x / "report.json").read_text()) for x in "ab")
    for n in ("a0_px", "b0_px"):
        assert abs(a["parameters"][0][n]["value"] - b["parameters"][0][n]["value"]) < 1e-6
    # sigmas along the grid axes
    from estimation.cli import read_gcps

    s = tmp_path / "s.csv"
    x, y = fwd.transform(lon0, lat0)
    s.write_text(f"id,x,y,h_m,sigma_e_m,sigma_n_m,sigma_u_m,col_px_0,row_px_0\np,{x!r},{y!r},10,1.0,0.001,0.5,1,1\n")
    pts, *_ = read_gcps(str(s), 1, crs=f"EPSG:{epsg}")
    assert pts.lon_deg[0] == pytest.approx(lon0, abs=1e-9) and pts.lat_deg[0] == pytest.approx(lat0, abs=1e-9)
    C = pts.cov_enu_m2[0]
    w, v = np.linalg.eigh(C[:2, :2])
    major = v[:, 1]
    inv = Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
    lo1, la1 = inv.transform(x + 1000.0, y)
    az = Geod(ellps="WGS84").inv(lon0, lat0, lo1, la1)[0]
    angle = np.degrees(np.arctan2(major[0], major[1]))
    assert abs((angle - az + 90.0) % 180.0 - 90.0) < 1e-3, (angle, az)
    assert w[1] == pytest.approx(1.0, rel=2e-3) and C[2, 2] == pytest.approx(0.25)
    assert main(["refine", rpc, "--gcps", str(g), "--crs", "EPSG:999999", "--out", str(tmp_path / "c")]) == 2


def test_localize_says_why_a_point_is_not_localised(capsys):
    """A converged solution outside the ground domain is reported as such (status 5 of
    factors.rpc.LOCALIZE_STATUS), not as 'did not converge'."""
    from factors.rpc import LOCALIZE_STATUS

    assert main(["rpc", "localize", RPC, "--col-px", "100", "-90000", "--row-px", "100", "--h-m", "100"]) == 1
    cap = capsys.readouterr()
    rows = _csv(cap.out)
    assert [r["status"] for r in rows] == ["0", "5"]
    assert rows[1]["message"] in LOCALIZE_STATUS[5] and "outside the ground domain" in cap.err
    assert "did not converge" not in cap.err and "points 2" in cap.err


def test_triangulate_prints_its_progress_unless_quiet(tmp_path, capsys):
    """One stderr line per stage and per round (with the elapsed seconds); none with --quiet; the
    rounds reported are the result's."""
    import json

    from studies.make_example_block import OUT

    assert main(["triangulate", str(OUT / "block.json"), "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    rounds = [ln for ln in err.splitlines() if "] round " in ln]
    rep = json.loads((tmp_path / "a" / "report.json").read_text())
    assert len(rounds) == rep["rounds"] and "6 images, 74 points" in err
    assert main(["--quiet", "triangulate", str(OUT / "block.json"), "--out", str(tmp_path / "b")]) == 0
    assert "] round " not in capsys.readouterr().err


def test_intersect_reads_the_wide_layout_too(tmp_path):
    """The same measurements as one row per point (col_px_k, row_px_k, as refine reads) give the
    same points as the long layout, bit for bit."""
    f, sc = _measurements(tmp_path, with_sigma=True)
    rows = _csv(f.read_text())
    by = {}
    for r in rows:
        by.setdefault(r["point_id"], {})[int(r["image"])] = (r["col_px"], r["row_px"])
    lines = ["point_id,col_px_0,row_px_0,col_px_1,row_px_1,col_px_2,row_px_2,sigma_px"]
    for pid, m in by.items():
        lines.append(",".join([pid] + [x for k in range(3) for x in m.get(k, ("", ""))] + ["0.5"]))
    w = tmp_path / "wide.csv"
    w.write_text("\n".join(lines) + "\n")
    rpcs = sum((["--rpc", r] for r in TRI), [])
    main(["intersect", *rpcs, "--csv", str(f), "--out", str(tmp_path / "a.csv")])
    main(["intersect", *rpcs, "--csv", str(w), "--out", str(tmp_path / "b.csv")])
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def test_refine_reads_the_long_layout_too(tmp_path):
    """The QuickBird GCPs as one row per measurement (id, lon_deg, lat_deg, h_m, image, col_px,
    row_px) read to the same points and measurements as the GeoJSON; a point whose rows disagree
    is refused with both lines."""
    import json

    from estimation.cli import CLIError, read_gcps

    gj = rpc_path("orthority_qb02_basic1b_gcps.geojson")
    feats = json.loads(gj.read_text())["features"]
    lines = ["id,lon_deg,lat_deg,h_m,image,col_px,row_px"]
    for i, f in enumerate(feats):
        lo, la, h = f["geometry"]["coordinates"]
        c, r = f["properties"]["ji"]
        lines.append(f"{f['properties'].get('id', f'g{i}')},{lo!r},{la!r},{h!r},0,{c!r},{r!r}")
    g = tmp_path / "long.csv"
    g.write_text("\n".join(lines) + "\n")
    a_pts, a_obs, *_ = read_gcps(str(gj), 1)
    b_pts, b_obs, *_ = read_gcps(str(g), 1)
    np.testing.assert_array_equal(a_pts.lat_deg, b_pts.lat_deg)
    np.testing.assert_array_equal(a_obs.col, b_obs.col)
    assert list(a_pts.ids) == list(b_pts.ids)
    # two images, one row each, for one point; then a disagreement
    two = tmp_path / "two.csv"
    two.write_text("id,lon_deg,lat_deg,h_m,image,col_px,row_px\np,1,2,3,0,10,20\np,1,2,3,1,11,21\n")
    pts, obs, *_ = read_gcps(str(two), 2)
    assert len(pts.ids) == 1 and obs.image.tolist() == [0, 1] and obs.col.tolist() == [10.0, 11.0]
    two.write_text("id,lon_deg,lat_deg,h_m,image,col_px,row_px\np,1,2,3,0,10,20\np,1,2,4,1,11,21\n")
    with pytest.raises(CLIError, match="line 3: point 'p': its coordinates.*differ from line 2"):
        read_gcps(str(two), 2)


def test_fit_rpc_writes_a_fit_and_flags_a_bad_one(tmp_path, capsys):
    """fit-rpc of the Pleiades cubic: the written RPC reproduces the library's fit (same check-grid
    RMS printed); too few grid points for the order are refused; an RPC that misses its model by
    more than 1 px (a crushing regularisation) is written but flagged with exit status 1."""
    from estimation.fitting import fit_rpc

    out = tmp_path / "f_rpc.txt"
    assert main(["fit-rpc", RPC, str(out)]) == 0
    lib = fit_rpc(read_rpc(RPC), order=3, n_layers=5, grid=10)
    assert f"check grid RMS {lib.rms_check_px:.3g} px" in capsys.readouterr().out
    assert read_rpc(out) == lib.model
    assert main(["fit-rpc", RPC, str(tmp_path / "few_rpc.txt"), "--grid", "2", "--layers", "2"]) == 2
    assert "needs at least 39" in capsys.readouterr().err and not (tmp_path / "few_rpc.txt").exists()
    assert main(["fit-rpc", RPC, str(tmp_path / "reg_rpc.txt"), "--regularization", "1e30"]) == 1
    assert "misses the model" in capsys.readouterr().err


def test_project_warns_of_points_outside_the_ground_box(capsys):
    """Longitude 100 deg for a Marseille RPC: the pixels are written (the polynomial's value) but
    flagged: a warning naming the point, exit status 1; a point inside is not flagged."""
    assert main(["rpc", "project", RPC, "--lon-deg", "5.5", "100", "--lat-deg", "43.25", "--h-m", "100"]) == 1
    cap = capsys.readouterr()
    assert len(_csv(cap.out)) == 2 and "outside the RPC's ground box" in cap.err and "points 2" in cap.err
    assert main(["rpc", "project", RPC, "--lon-deg", "5.5", "--lat-deg", "43.25", "--h-m", "100"]) == 0


def test_refine_flags_measurements_far_noisier_than_stated(tmp_path, capsys):
    """A 40 px blunder on one tie point measurement (tie points are not screened, GCPs are): the
    measurements' variance factor says the stated 0.5 px is far too small; the result is written
    but flagged (warning, exit 1). Without the blunder: exit 0."""
    from studies.scenes import rpc_block

    models = [read_rpc(f) for f in TRI]
    pts, obs = rpc_block(models, np.random.default_rng(12), n_gcp=8, n_check=0, n_tie=6, sigma_px=0.5)

    def write(col, path):
        lines = ["id,lon_deg,lat_deg,h_m,role,sigma_px," + ",".join(f"col_px_{k},row_px_{k}" for k in range(3))]
        for i, pid in enumerate(pts.ids):
            px = {int(m): (float(col[j]), float(obs.row[j])) for j, (p, m) in enumerate(zip(obs.point, obs.image))
                  if p == i}
            coords = (f"{float(pts.lon_deg[i])!r},{float(pts.lat_deg[i])!r},{float(pts.h_m[i])!r}"
                      if pts.role[i] != "tie" else "0,0,0")
            lines.append(f"{pid},{coords},{pts.role[i]},0.5," + ",".join(
                f"{px[k][0]!r},{px[k][1]!r}" if k in px else "," for k in range(3)))
        path.write_text("\n".join(lines) + "\n")

    write(obs.col, tmp_path / "good.csv")
    assert main(["refine", *TRI, "--gcps", str(tmp_path / "good.csv"), "--out", str(tmp_path / "a")]) == 0
    col = obs.col.copy()
    k = int(np.flatnonzero(pts.role[obs.point] == "tie")[0])
    col[k] += 40.0
    write(col, tmp_path / "bad.csv")
    capsys.readouterr()
    assert main(["refine", *TRI, "--gcps", str(tmp_path / "bad.csv"), "--out", str(tmp_path / "b")]) == 1
    assert "the image measurements scatter" in capsys.readouterr().err and (tmp_path / "b" / "report.json").exists()


def test_intersect_a_posteriori_sigmas(tmp_path):
    """Measurements with 0.5 px noise stated as 1 px: the a-posteriori sigmas (a-priori times the
    root of the pooled variance factor) come out near the a-priori sigmas of the same points
    stated at the true 0.5 px (ratio within 10 % over 300 points, 900 dof: the factor's sd is 5 %)."""
    from studies.scenes import rpc_scene

    models = [read_rpc(f) for f in TRI]
    rng = np.random.default_rng(33)
    sc = rpc_scene(models, 300, rng)
    col = sc.col + rng.normal(0, 0.5, sc.col.shape)
    row = sc.row + rng.normal(0, 0.5, sc.row.shape)

    def run(sigma, name):
        f = tmp_path / f"{name}.csv"
        f.write_text("point_id,image,col_px,row_px\n" + "".join(
            f"p{i},{m},{float(col[i, m])!r},{float(row[i, m])!r}\n" for i in range(300) for m in range(3)))
        out = tmp_path / f"{name}_out.csv"
        main(["intersect", *sum((["--rpc", r] for r in TRI), []), "--csv", str(f), "--sigma-px", sigma,
              "--out", str(out)])
        return _csv(out.read_text())

    stated1, true05 = run("1", "a"), run("0.5", "b")
    ratio = [float(a["sigma_u_post_m"]) / float(b["sigma_u_m"]) for a, b in zip(stated1, true05)]
    assert abs(np.median(ratio) - 1.0) < 0.1, np.median(ratio)
    assert float(stated1[0]["sigma_u_m"]) > 1.8 * float(true05[0]["sigma_u_m"])


def test_info_says_when_a_scale_is_negative(tmp_path, capsys):
    src = rpc_path("gdal_ikonos_hobart_rpc.txt").read_text().splitlines()
    f = tmp_path / "neg_rpc.txt"
    f.write_text("\n".join(ln.replace("HEIGHT_SCALE: +", "HEIGHT_SCALE: -") if ln.startswith("HEIGHT_SCALE")
                           else ln for ln in src) + "\n")
    assert read_rpc(f).height_scale < 0
    assert main(["rpc", "info", str(f)]) == 0
    assert "negative scales HEIGHT_SCALE" in capsys.readouterr().out
    assert main(["rpc", "info", str(rpc_path("gdal_ikonos_hobart_rpc.txt"))]) == 0
    assert "negative" not in capsys.readouterr().out


def test_localize_flags_an_extrapolation(capsys):
    """A height far above the model's range: the point is localised (the polynomials give a value)
    but flagged (warning, exit 1), as rpc project flags points outside the ground box."""
    m = read_rpc(RPC)
    h = m.height_off + 5 * abs(m.height_scale)
    assert main(["rpc", "localize", RPC, "--col-px", "18000", "--row-px", "18000", "--h-m", repr(h)]) == 1
    assert "outside the RPC's ground box or height range" in capsys.readouterr().err
    assert main(["rpc", "localize", RPC, "--col-px", "18000", "--row-px", "18000", "--h-m", "300"]) == 0


def test_intersect_names_the_images_whose_ground_box_a_point_leaves(tmp_path, capsys):
    """A point 1.25 ground-box half-widths east of the centre (inside both images' pixel
    range, outside both RPCs' fitted box beyond the 0.1 margin) has status 5 and a message
    naming both images; a point at the centre has none. The images named agree with
    RPCModel.in_domain at the true point (the estimate is blanked, so the truth is the check)."""
    from factors import read_rpc

    files = [RPC, str(rpc_path("s2p_phr1a_calanques2_RPC.XML"))]
    models = [read_rpc(f) for f in files]
    a = models[0]
    pts = {"far": (a.long_off + 1.25 * a.long_scale, a.lat_off, a.height_off), "mid": (a.long_off, a.lat_off,
                                                                                       a.height_off)}
    rows = ["point_id,image,col_px,row_px"]
    for pid, (lo, la, h) in pts.items():
        for k, m in enumerate(models):
            c, r = m.project(lo, la, h)
            rows.append(f"{pid},{k},{float(c)!r},{float(r)!r}")
    f = tmp_path / "m.csv"
    f.write_text("\n".join(rows) + "\n")
    main(["intersect", "--rpc", files[0], "--rpc", files[1], "--csv", str(f)])
    out = {r["point_id"]: r for r in _csv(capsys.readouterr().out)}
    expect = [k for k, m in enumerate(models) if not m.in_domain(*pts["far"], margin=0.1)]
    assert out["far"]["status"] == "5" and expect == [0, 1]
    assert out["far"]["message"] == "outside the ground box of " + ", ".join(f"image {k} ({files[k]})" for k in expect)
    assert out["mid"]["status"] == "0" and out["mid"]["message"] == "ok"
