"""Bad input through every subcommand (issue 17): each case must end with the documented exit status
(2 bad input or usage, 1 a failed computation), one message line naming the culprit (file, line,
field, option or id), no traceback, no internal error, and no output written or changed.

The cases are data: a name, the arguments (with {placeholders} for files made here), the exit
status, a regular expression the message must match, and the paths that must not appear or change.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimation.cli import main

from .conftest import rpc_path

PLEIADES = rpc_path("s2p_phr1a_calanques1_RPC.XML")
QB = rpc_path("orthority_qb02_basic1b_geotiff_rpc.json")
QB_GCPS = rpc_path("orthority_qb02_basic1b_gcps.geojson")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The files the cases name: good inputs, broken copies and output places."""
    d = tmp_path_factory.mktemp("bad_input")
    f = {"dir": d}
    f["rpc"] = d / "RPC.XML"
    shutil.copy(PLEIADES, f["rpc"])
    f["rpc2"] = d / "RPC2.XML"
    shutil.copy(rpc_path("s2p_phr1a_calanques2_RPC.XML"), f["rpc2"])
    f["qb"] = d / "qb_rpc.json"
    shutil.copy(QB, f["qb"])
    for name in ("a", "b"):  # two images whose RPC files have the same name (vendors do this)
        (d / name).mkdir()
        qb = json.loads(QB.read_text())  # image b's model 1e-6 px apart: two images never share an RPC
        qb["RPC"]["LINE_OFF"] = repr(float(qb["RPC"]["LINE_OFF"]) + (1e-6 if name == "b" else 0.0))
        (d / name / "qb_rpc.json").write_text(json.dumps(qb))
    f["qb_copy"] = d / "qb_copy_rpc.json"
    shutil.copy(QB, f["qb_copy"])
    f["garbage"] = d / "garbage_RPC.txt"
    f["garbage"].write_text("LINE_OFF: twelve\nthis is not an RPC\n")
    text = (PLEIADES.parent / "gdal_ikonos_hobart_rpc.txt").read_text()
    f["lat95"] = d / "lat95_rpc.txt"
    f["lat95"].write_text("\n".join("LAT_OFF: 95.0" if ln.startswith("LAT_OFF") else ln for ln in text.splitlines()))
    f["zden"] = d / "zden_rpc.txt"
    f["zden"].write_text("\n".join(ln.split(":")[0] + ": 0" if ln.startswith("LINE_DEN_COEFF") else ln
                                   for ln in text.splitlines()))
    f["den0"] = d / "den0_rpc.txt"
    f["den0"].write_text("\n".join("SAMP_DEN_COEFF_1: 0" if ln.startswith("SAMP_DEN_COEFF_1:") else ln
                                   for ln in text.splitlines()))
    f["sig_e_only"] = d / "sig_e_only.csv"
    f["sig_e_only"].write_text("id,lon_deg,lat_deg,h_m,sigma_e_m,col_px,row_px\ng,1,2,3,0.3,10,20\n")
    f["bigoff"] = d / "bigoff_rpc.txt"
    f["bigoff"].write_text("\n".join("SAMP_OFF: 1e308" if ln.startswith("SAMP_OFF") else ln for ln in text.splitlines()))
    from studies.make_example_block import OUT as EXAMPLE

    shutil.copytree(EXAMPLE, d / "example")
    orbit = json.loads((d / "example" / "spot.orbit.json").read_text())
    orbit["params"]["a_m"] = 1000.0
    (d / "example" / "spot.orbit.json").write_text(json.dumps(orbit))
    f["example"] = d / "example" / "block.json"
    shutil.copytree(EXAMPLE, d / "example_trav")  # an image id that climbs out of --out
    blk_t = json.loads((d / "example_trav" / "block.json").read_text())
    old_id = blk_t["images"][3]["id"]
    blk_t["images"][3]["id"] = "../../escaped"
    for o in blk_t["observations"]:
        if o["image"] == old_id:
            o["image"] = "../../escaped"
    (d / "example_trav" / "block.json").write_text(json.dumps(blk_t))
    f["example_trav"] = d / "example_trav" / "block.json"
    f["escaped"] = d.parent / "escaped_rpc.txt"
    text_s = (PLEIADES.parent / "gdal_ikonos_hobart_rpc.txt").read_text()
    f["tiny_scale"] = d / "tiny_scale_rpc.txt"
    f["tiny_scale"].write_text("\n".join("SAMP_SCALE: 1e-300" if ln.startswith("SAMP_SCALE") else ln
                                          for ln in text_s.splitlines()))
    shutil.copytree(EXAMPLE, d / "example_foo")
    cam = json.loads((d / "example_foo" / "air.camera.json").read_text())
    cam["foo"] = 1
    (d / "example_foo" / "air.camera.json").write_text(json.dumps(cam))
    f["example_foo"] = d / "example_foo" / "block.json"
    shutil.copytree(EXAMPLE, d / "example_same")
    shutil.copy(d / "example_same" / "rpc_1_rpc.txt", d / "example_same" / "rpc_2_rpc.txt")
    f["example_same"] = d / "example_same" / "block.json"
    f["ground"] = d / "ground.csv"
    f["ground"].write_text("lon_deg,lat_deg,h_m\n5.5,43.25,100\n5.52,43.27,120\n")
    f["bom"] = d / "bom.csv"
    f["bom"].write_bytes(b"\xef\xbb\xbflon_deg,lat_deg,h_m\n5.5,43.25,100\n")
    f["latin1"] = d / "latin1.csv"
    f["latin1"].write_bytes(b"lon_deg,lat_deg,h_m\n5.5,43.25,100\n5.5,43.25,100 # caf\xe9\n")
    f["badnum"] = d / "badnum.csv"
    f["badnum"].write_text("lon_deg,lat_deg,h_m\n5.5,43.25,100\n5.5,north,100\n")
    f["dupcol"] = d / "dupcol.csv"
    f["dupcol"].write_text("lon_deg,lat_deg,h_m,lat_deg\n5.5,43.25,100,43.3\n")
    f["comma"] = d / "comma.csv"
    f["comma"].write_text("lon_deg,lat_deg,h_m\n5.5,43.25,100\n5,5,43.27,100\n")
    f["short"] = d / "short.csv"
    f["short"].write_text("lon_deg,lat_deg,h_m\n5.5,43.25\n")
    f["header_only"] = d / "header_only.csv"
    f["header_only"].write_text("lon_deg,lat_deg,h_m\n")
    f["meas_header"] = d / "meas_header.csv"
    f["meas_header"].write_text("point_id,image,col_px,row_px\n")
    f["meas_noid"] = d / "meas_noid.csv"
    f["meas_noid"].write_text("point_id,image,col_px,row_px\n,0,100,200\n,1,110,190\n")
    f["existing"] = d / "existing.csv"
    f["existing"].write_text("keep me\n")
    # measurements for intersect
    f["meas"] = d / "meas.csv"
    f["meas"].write_text("point_id,image,col_px,row_px\np1,0,100,200\np1,1,110,190\n")
    f["meas_both"] = d / "meas_both.csv"
    f["meas_both"].write_text("point_id,image,col_px,row_px,col_px_0,row_px_0\np1,0,100,200,100,200\n")
    f["meas_img"] = d / "meas_img.csv"
    f["meas_img"].write_text("point_id,image,col_px,row_px\np1,0,100,200\np1,7,110,190\n")
    f["meas_twice"] = d / "meas_twice.csv"
    f["meas_twice"].write_text("point_id,image,col_px,row_px\np1,0,100,200\np1,1,110,190\np1,0,101,201\n")
    f["meas_far"] = d / "meas_far.csv"
    f["meas_far"].write_text("point_id,image,col_px,row_px\np1,0,100,200\np1,1,1e9,190\n")
    f["pix_far"] = d / "pix_far.csv"
    f["pix_far"].write_text("point_id,col_px,row_px\nq1,100,200\nq2,1e6,200\n")
    f["meas_sigma"] = d / "meas_sigma.csv"
    f["meas_sigma"].write_text("point_id,image,col_px,row_px,sigma_px\np1,0,100,200,0\np1,1,110,190,1\n")
    # GCPs for refine: the real QuickBird points as CSV, and broken copies
    feats = json.loads(QB_GCPS.read_text())["features"]
    rows = [(p["properties"].get("id", f"g{i}"), *p["geometry"]["coordinates"], *p["properties"]["ji"])
            for i, p in enumerate(feats)]
    head = "id,lon_deg,lat_deg,h_m,col_px_0,row_px_0\n"
    body = "".join(f"{r[0]},{r[1]!r},{r[2]!r},{r[3]!r},{r[4]!r},{r[5]!r}\n" for r in rows)
    f["gcps"] = d / "gcps.csv"
    f["gcps"].write_text(head + body)
    f["gcps_two"] = d / "gcps_two.csv"
    f["gcps_two"].write_text("id,lon_deg,lat_deg,h_m,col_px_0,row_px_0,col_px_1,row_px_1\n" + "".join(
        f"{r[0]},{r[1]!r},{r[2]!r},{r[3]!r},{r[4]!r},{r[5]!r},{r[4]!r},{r[5]!r}\n" for r in rows))
    f["gcps_check"] = d / "gcps_check.csv"
    f["gcps_check"].write_text("id,lon_deg,lat_deg,h_m,col_px_0,row_px_0,role\n" + "".join(
        f"{r[0]},{r[1]!r},{r[2]!r},{r[3]!r},{r[4]!r},{r[5]!r},check\n" for r in rows))
    f["gcps_cols"] = d / "gcps_cols.csv"
    f["gcps_cols"].write_text("name,lon,lat,h,col_px_0,row_px_0\n" + body)
    f["gcps_norow"] = d / "gcps_norow.csv"
    f["gcps_norow"].write_text(head + body.replace(f",{rows[1][5]!r}\n", ",\n", 1))
    f["gcps_dup"] = d / "gcps_dup.csv"
    f["gcps_dup"].write_text(head + body + body.splitlines(keepends=True)[0])
    f["gcps_high"] = d / "gcps_high.csv"
    f["gcps_high"].write_text(head + body.replace(f",{rows[2][3]!r},", ",214000.0,", 1))
    f["gcps_far"] = d / "gcps_far.csv"
    f["gcps_far"].write_text(head + body.replace(f",{rows[2][2]!r},", f",{rows[2][2] + 4.5!r},", 1))
    f["gcps_million"] = d / "gcps_million.csv"
    f["gcps_million"].write_text(head + body.replace(f",{rows[1][4]!r},", f",{rows[1][4] + 1e6!r},", 1))
    f["gcps_img5"] = d / "gcps_img5.csv"
    f["gcps_img5"].write_text("id,lon_deg,lat_deg,h_m,col_px_5,row_px_5\n" + body)
    f["gcps_role"] = d / "gcps_role.csv"
    f["gcps_role"].write_text("id,lon_deg,lat_deg,h_m,col_px_0,row_px_0,role\n" + "".join(
        f"{r[0]},{r[1]!r},{r[2]!r},{r[3]!r},{r[4]!r},{r[5]!r},{'control' if i == 3 else 'gcp'}\n"
        for i, r in enumerate(rows)))
    # a tri-stereo GCP file (simulated on the real Pleiades RPCs) for the wrong-order case
    from factors import read_rpc
    from studies.scenes import rpc_block

    tri = [rpc_path(f"s2p_phr1a_calanques{i}_RPC.XML") for i in (1, 2, 3)]
    pts, obs = rpc_block([read_rpc(t) for t in tri], np.random.default_rng(5), n_gcp=8, n_check=0, n_tie=0,
                         sigma_px=0.5)
    lines = ["id,lon_deg,lat_deg,h_m," + ",".join(f"col_px_{k},row_px_{k}" for k in range(3))]
    for i, pid in enumerate(pts.ids):
        px = {int(m): (float(c), float(r)) for p, m, c, r in zip(obs.point, obs.image, obs.col, obs.row) if p == i}
        lines.append(f"{pid},{float(pts.lon_deg[i])!r},{float(pts.lat_deg[i])!r},{float(pts.h_m[i])!r},"
                     + ",".join(f"{px[k][0]!r},{px[k][1]!r}" for k in range(3)))
    f["tri_gcps"] = d / "tri_gcps.csv"
    f["tri_gcps"].write_text("\n".join(lines) + "\n")
    f["tri_gcps_m"] = d / "tri_gcps_m.csv"  # x, y in metres (UTM-like numbers) declared as EPSG:4326 degrees
    f["tri_gcps_m"].write_text("\n".join(["id,x,y,h_m,col_px_0,row_px_0,col_px_1,row_px_1,col_px_2,row_px_2"]
                                         + [f"g{i},703173.4,4790459.3,100,1,2,3,4,5,6" for i in range(3)]) + "\n")
    f["tri"] = " ".join(str(t) for t in tri)
    f["tri_wrong"] = " ".join(str(t) for t in (tri[2], tri[0], tri[1]))
    gj = json.loads(QB_GCPS.read_text())
    gj["features"][0]["properties"]["ji"] = [1.0, 2.0, 3.0]
    f["gj_ji3"] = d / "gj_ji3.geojson"
    f["gj_ji3"].write_text(json.dumps(gj))
    gj = json.loads(QB_GCPS.read_text())
    gj["crs"] = {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32735"}}
    f["gj_crs"] = d / "gj_crs.geojson"
    f["gj_crs"].write_text(json.dumps(gj))
    f["gcps_sigpix"] = d / "gcps_sigpix.csv"  # a misspelt optional column would be ignored
    f["gcps_sigpix"].write_text("id,lon_deg,lat_deg,h_m,col_px_0,row_px_0,sigma_pix\n" + "".join(
        f"{r[0]},{r[1]!r},{r[2]!r},{r[3]!r},{r[4]!r},{r[5]!r},0.3\n" for r in rows))
    f["meas_case"] = d / "meas_case.csv"
    f["meas_case"].write_text("point_id,image,col_px,row_px,Sigma_PX\np1,0,100,200,0.5\np1,1,110,190,0.5\n")
    gj = json.loads(QB_GCPS.read_text())
    gj["features"][0]["properties"]["ji"] = [True, False]
    f["gj_bool"] = d / "gj_bool.geojson"
    f["gj_bool"].write_text(json.dumps(gj))
    f["gj_feature"] = d / "gj_feature.geojson"
    f["gj_feature"].write_text(json.dumps(dict(json.loads(QB_GCPS.read_text())["features"][0],
                                               features=[])))
    gj = json.loads(QB_GCPS.read_text())
    gj["features"][0]["properties"]["sigmas_enu_m"] = ["a", 1, 1]
    f["gj_sig_text"] = d / "gj_sig_text.geojson"
    f["gj_sig_text"].write_text(json.dumps(gj))
    gj = json.loads(QB_GCPS.read_text())
    gj["features"][2]["properties"]["sigmas_enu_m"] = [1e6, 1e6, 1e6]
    f["gj_loose"] = d / "gj_loose.geojson"
    f["gj_loose"].write_text(json.dumps(gj))
    gj = json.loads(QB_GCPS.read_text())
    for k in (1, 3):  # two 40 px blunders among five GCPs: more than the screening can locate
        gj["features"][k]["properties"]["ji"][0] += 40.0
    f["gj_two_blunders"] = d / "gj_two_blunders.geojson"
    f["gj_two_blunders"].write_text(json.dumps(gj))
    f["two_blunder_ids"] = "|".join(re.escape(repr(gj["features"][k]["properties"]["id"])) for k in (1, 3))
    # the fourth tour (issue 17): GeoJSON sigmas under the CSV's names, a misspelt property, an
    # unmeasured GCP, a GDAL ground box beyond the poles, a camera file with an unknown field, two
    # images with identical model files
    gj = json.loads(QB_GCPS.read_text())
    for ft in gj["features"]:
        ft["properties"].update(sigma_e_m=-5, sigma_n_m=-5, sigma_u_m=-5)
    f["gj_sig_neg"] = d / "gj_sig_neg.geojson"
    f["gj_sig_neg"].write_text(json.dumps(gj))
    gj = json.loads(QB_GCPS.read_text())
    gj["features"][0]["properties"]["sigma_pix"] = 0.5
    f["gj_typo"] = d / "gj_typo.geojson"
    f["gj_typo"].write_text(json.dumps(gj))
    f["gj_features_obj"] = d / "gj_features_obj.geojson"
    f["gj_features_obj"].write_text(json.dumps({"type": "FeatureCollection", "features": {}}))
    f["gcps_unseen"] = d / "gcps_unseen.csv"
    f["gcps_unseen"].write_text(head + f"{rows[0][0]},{rows[0][1]!r},{rows[0][2]!r},{rows[0][3]!r},,\n"
                                + "".join(body.splitlines(keepends=True)[1:]))
    qb = json.loads(QB.read_text())
    qb["RPC"]["MIN_LAT"] = "99"
    f["qb_minlat"] = d / "qb_minlat_rpc.json"
    f["qb_minlat"].write_text(json.dumps(qb))
    # the fifth tour: per-image sigma columns, a datum column where heights are ellipsoidal only,
    # lon/lat beside --crs x, y, a usgscsm state with NaN, a Mars frame named Earth
    f["meas_sigk"] = d / "meas_sigk.csv"
    f["meas_sigk"].write_text("point_id,col_px_0,row_px_0,col_px_1,row_px_1,sigma_px_0,sigma_px_1\n"
                              "p1,100,200,110,190,0.1,0.1\n")
    f["meas_sigma_short"] = d / "meas_sigma_short.csv"
    f["meas_sigma_short"].write_text("point_id,image,col_px,row_px,sigma\np1,0,100,200,20\np1,1,110,190,20\n")
    f["gcps_twin"] = d / "gcps_twin.csv"
    first = body.splitlines(keepends=True)[0]
    f["gcps_twin"].write_text(head + body + "twin," + first.split(",", 1)[1])
    f["gcps_00"] = d / "gcps_00.csv"
    f["gcps_00"].write_text(head.replace("col_px_0,row_px_0", "col_px_00,row_px_00") + body)
    f["gcps_mixed"] = d / "gcps_mixed.csv"
    f["gcps_mixed"].write_text("id,lon_deg,lat_deg,h_m,image,col_px,row_px,col_px_0,row_px_0\n"
                               f"{rows[0][0]},{rows[0][1]!r},{rows[0][2]!r},{rows[0][3]!r},0,1,2,3,4\n")
    gj = json.loads(QB_GCPS.read_text())
    ji = gj["features"][0]["properties"].pop("ji")
    gj["features"][0]["properties"]["images"] = {"0": ji, "00": [1000.0, 1000.0]}
    f["gj_keys00"] = d / "gj_keys00.geojson"
    f["gj_keys00"].write_text(json.dumps(gj))
    f["ground_datum"] = d / "ground_datum.csv"
    f["ground_datum"].write_text("lon_deg,lat_deg,h_m,datum\n5.5,43.25,100,egm96\n")
    f["gcps_both_xy"] = d / "gcps_both_xy.csv"
    f["gcps_both_xy"].write_text("id,x,y,lon_deg,lat_deg,h_m,col_px_0,row_px_0\ng1,703173.4,4790459.3,5.5,43.2,100,1,2\n")
    csm = Path(__file__).parent / "data" / "csm"
    st = (csm / "usgscsm_states" / "ctxLineScan.state.txt").read_text()
    f["csm_nan"] = d / "ctx_nan.state.txt"
    f["csm_nan"].write_text(st.replace('"m_centerEphemerisTime": 316465864.8457341', '"m_centerEphemerisTime": NaN'))
    mars = {"format": "sensorgraph-block/2",
            "frame": {"lon_deg": 77.3, "lat_deg": 17.9, "h_m": 0.0,
                      "ellipsoid": {"name": "Earth", "a_m": 3396190.0, "b_m": 3376200.0}},
            "images": [{"id": "ctx0", "sensor": "csm", "model": str(csm / "ctxLineScan.json")}],
            "points": [{"id": "t", "role": "tie"}], "observations": []}
    f["block_earth_named_mars"] = d / "block_earth_named_mars.json"
    f["block_earth_named_mars"].write_text(json.dumps(mars))
    mars["frame"]["ellipsoid"]["name"] = "Mars"
    mars["images"][0]["model"] = str(f["csm_nan"])
    f["block_csm_nan"] = d / "block_csm_nan.json"
    f["block_csm_nan"].write_text(json.dumps(mars))
    f["full"] = d / "full_out"
    f["full"].mkdir()
    (f["full"] / "old.txt").write_text("an earlier result\n")
    # a block file for triangulate
    from estimation.triangulation import write_block

    from .test_triangulation import make_scene

    sc = make_scene(11, n_tie=40, n_gcp=6, n_check=3)
    write_block(sc.block, d / "block.json")
    f["block"] = d / "block.json"
    blk = json.loads(f["block"].read_text())
    rpcs = [im for im in blk["images"] if im["sensor"] == "rpc"]

    def variant(name, change):
        b = json.loads(json.dumps(blk))
        change(b)
        f[name] = d / f"{name}.json"
        f[name].write_text(json.dumps(b))

    def scramble(b):  # one image's measurements belong to another image (or another model): 300 px off
        rng = np.random.default_rng(0)
        for o in b["observations"]:
            if o["image"] == rpcs[0]["id"]:
                o["col_px"] += rng.uniform(-300, 300)
                o["row_px"] += rng.uniform(-300, 300)

    variant("block_wrong_model", scramble)
    g = next(i for i, p in enumerate(blk["points"]) if p["role"] == "gcp")
    variant("block_singular", lambda b: b["points"][g].update(cov_enu_m2=[[1, 0, 0], [0, 1, 0], [0, 0, 0]]))
    variant("block_twice", lambda b: b["observations"].append(dict(b["observations"][0])))
    variant("block_dup_image", lambda b: b["images"][1].update(id=b["images"][0]["id"]))
    variant("block_lat95", lambda b: b["points"][g].update(lat_deg=95.0))
    variant("block_nomodel", lambda b: b["images"][2].update(model="missing_rpc.txt"))
    variant("block_badform", lambda b: b["images"][0].update(form="twist"))
    variant("block_typo", lambda b: b["images"][0].update(frm="affine"))
    variant("block_far_pixel", lambda b: b["observations"][3].update(col_px=1e9))
    f["block_gcp_id"] = blk["points"][g]["id"]
    f["wrong_image"] = rpcs[0]["id"]
    f["block_text"] = d / "block_text.json"
    f["block_text"].write_text("{this is not json")
    return f


NEW = "{dir}/new_out"  # an output that must not be created

CASES = [
    # name, argv, exit status, message pattern, paths that must not exist afterwards
    ("info: missing file", "rpc info {dir}/nope_RPC.txt", 2, r"nope_RPC\.txt: cannot read", ()),
    ("info: not an RPC", "rpc info {garbage}", 2, r"garbage_RPC\.txt", ()),
    ("info: LAT_OFF 95", "rpc info {lat95}", 2, r"lat95_rpc\.txt: .*LAT_OFF must be a latitude", ()),
    ("check: denominators all zero", "rpc check {zden}", 2, r"zden_rpc\.txt: .*LINE_DEN_COEFF is all zero", ()),
    ("check: --grid 100000", "rpc check {rpc} --grid 100000", 2, r"--grid: must be <= 1000", ()),
    ("intersect: --sigma-px 1e300", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas} --sigma-px 1e300", 2,
     r"--sigma-px: must be a number of pixels in", ()),
    ("intersect: --min-angle-deg 400", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas} --min-angle-deg 400", 2,
     r"--min-angle-deg: must be in \[0, 90\)", ()),
    ("info: SAMP_OFF 1e308", "rpc info {bigoff}", 2, r"`samp_off` must be a number of pixels below 1e8", ()),
    ("triangulate: an orbit inside the Earth", "triangulate {example} --out " + NEW, 2,
     r"images\[2\]: `model` 'spot\.orbit\.json': .*perigee inside the Earth", (NEW,)),
    ("info: a denominator without its constant", "rpc info {den0}", 2, r"SAMP_DEN_COEFF has a constant term of 0",
     ()),
    ("refine: one sigma column of three", "refine {qb} --gcps {sig_e_only} --out " + NEW, 2,
     r"sig_e_only\.csv: line 1: column\(s\) sigma_e_m without the others", (NEW,)),
    ("refine: --crs in degrees given metres", "refine {tri} --gcps {tri_gcps_m} --crs EPSG:4326 --out " + NEW, 2,
     r"do not transform to a place on the globe", (NEW,)),
    ("check: --grid 0", "rpc check {rpc} --grid 0", 2, r"--grid: must be >= 2", ()),
    ("check: --tol-px 0", "rpc check {rpc} --tol-px 0", 2, r"--tol-px: must be in 1e-10..1 pixels", ()),
    ("check: --layers -1", "rpc check {rpc} --layers -1", 2, r"--layers: must be >= 1", ()),
    ("project: words for numbers", "rpc project {rpc} --lon-deg a b c --lat-deg 1 --h-m 1", 2, r"--lon-deg", ()),
    ("project: unequal lists", "rpc project {rpc} --lon-deg 5.5 5.51 5.52 --lat-deg 43.2 43.21 --h-m 100", 2,
     r"--lat-deg has 2", ()),
    ("project: --csv and --lon-deg", "rpc project {rpc} --csv {ground} --lon-deg 5.5", 2,
     r"not both .*--lon-deg", ()),
    ("project: --out is a folder", "rpc project {rpc} --csv {ground} --out {dir}", 2, r"is a folder", ()),
    ("project: --out in a missing folder", "rpc project {rpc} --csv {ground} --out {dir}/no/such/p.csv", 2,
     r"folder .*no/such does not exist", ("{dir}/no",)),
    ("project: --out is the input", "rpc project {rpc} --csv {ground} --out {ground}", 2,
     r"is the input .*ground\.csv", ()),
    ("project: --out extension", "rpc project {rpc} --csv {ground} --out {dir}/p.xyz", 2,
     r"extension '\.xyz'.*\.csv", ("{dir}/p.xyz",)),
    ("project: missing column", "rpc project {rpc} --csv {meas}", 2, r"meas\.csv: line 1: missing column", ()),
    ("project: not UTF-8", "rpc project {rpc} --csv {latin1}", 2, r"latin1\.csv: line 3: not UTF-8", ()),
    ("project: word in a number field", "rpc project {rpc} --csv {badnum}", 2,
     r"badnum\.csv: line 3: field `lat_deg`", ()),
    ("project: a column named twice", "rpc project {rpc} --csv {dupcol}", 2, r"line 1: column `lat_deg` is named "
     "twice", ()),
    ("project: a decimal comma", "rpc project {rpc} --csv {comma}", 2, r"comma\.csv: line 3: 4 field\(s\), the "
     "header has 3", ()),
    ("project: a missing value", "rpc project {rpc} --csv {short}", 2, r"short\.csv: line 2: 2 field\(s\)", ()),
    ("project: no data rows", "rpc project {rpc} --csv {header_only}", 2, r"no data rows", ()),
    ("intersect: no data rows", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_header}", 2, r"no data rows", ()),
    ("intersect: empty point id", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_noid}", 2,
     r"line 2: field `point_id`: empty", ()),
    ("localize: --tol-px -1", "rpc localize {rpc} --col-px 1 --row-px 1 --h-m 1 --tol-px -1", 2,
     r"--tol-px: must be in 1e-10..1 pixels", ()),
    ("localize: --out over an existing input", "rpc localize {rpc} --csv {ground} --out {rpc}", 2,
     r"is the input", ()),
    ("convert: OUT exists (another image's RPC)", "rpc convert {rpc} {qb} --to gdal-json", 2,
     r"qb_rpc\.json: the file exists; give --overwrite", ()),
    ("project: --out exists", "rpc project {rpc} --csv {ground} --out {existing}", 2, r"the file exists", ()),
    ("convert: OUT is the input", "rpc convert {rpc} {rpc} --to txt", 2, r"is the input", ()),
    ("convert: OUT extension against --to", "rpc convert {rpc} {dir}/x_rpc.txt --to rpb", 2,
     r"extension '\.txt'.*\.rpb", ("{dir}/x_rpc.txt",)),
    ("fit-rpc: OUT is the input", "fit-rpc {rpc} {rpc}", 2, r"is the input", ()),
    ("fit-rpc: --grid 1", "fit-rpc {rpc} {dir}/f_rpc.txt --grid 1", 2, r"--grid: must be >= 2",
     ("{dir}/f_rpc.txt",)),
    ("fit-rpc: OUT in a missing folder", "fit-rpc {rpc} {dir}/nowhere/f_rpc.txt", 2, r"does not exist",
     ("{dir}/nowhere",)),
    ("intersect: the same RPC twice", "intersect --rpc {rpc} --rpc {rpc} --csv {meas}", 2,
     r"--rpc .*RPC\.XML is given twice \(images 0 and 1\)", ()),
    ("intersect: both layouts", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_both}", 2,
     r"columns of both layouts", ()),
    ("refine: --out in a missing folder", "refine {qb} --gcps {gcps} --out {dir}/nowhere/deep/x", 2,
     r"folder .*nowhere/deep does not exist", ("{dir}/nowhere",)),
    ("intersect: --out empty", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas} --out=", 2, r"--out is empty", ()),
    ("locate: a multi-image file", "locate {rpc} --dem {dir}/none.tif --csv {meas} --dem-sigma-m 1", 2,
     r"meas\.csv: line 1: locate positions one image's pixels", ()),
    ("locate: --dem-sigma-m 1e9", "locate {rpc} --dem {dir}/none.tif --csv {pix_far} --dem-sigma-m 1e9", 2,
     r"--dem-sigma-m must be a number of metres in 0\.\.1000", ()),
    ("rpc: no subcommand", "rpc", 2, r"required: \{{info,check,project,localize,convert\}}", ()),
    ("intersect: one image", "intersect --rpc {rpc} --csv {meas}", 2, r"at least two --rpc", ()),
    ("intersect: image index", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_img}", 2,
     r"meas_img\.csv: line 3: field `image`: 7", ()),
    ("intersect: a pixel of 1e9", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_far}", 2,
     r"meas_far\.csv: point 'p1': its measurement in image 1 .* is outside that image", ()),
    ("intersect: measured twice", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_twice}", 2,
     r"line 4: point 'p1' is measured twice in image 0", ()),
    ("intersect: sigma_px 0", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_sigma}", 2,
     r"line 2: field `sigma_px`", ()),
    ("intersect: --sigma-px 0", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas} --sigma-px 0", 2,
     r"--sigma-px: must be a number of pixels in", ()),
    ("intersect: --out extension", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas} --out {dir}/p.shp", 2,
     r"extension '\.shp'", ("{dir}/p.shp",)),
    ("refine: non-empty --out", "refine {qb} --gcps {gcps} --out {full}", 2, r"full_out: folder is not empty.*"
     r"--overwrite", ()),
    ("refine: --out is a file", "refine {qb} --gcps {gcps} --out {existing}", 2, r"existing\.csv: is a file", ()),
    ("refine: no GCPs", "refine {qb} --gcps {gcps_check} --out " + NEW, 2, r"gcps_check\.csv: no GCPs", (NEW,)),
    ("refine: wrong column names", "refine {qb} --gcps {gcps_cols} --out " + NEW, 2,
     r"gcps_cols\.csv: line 1: column `lon` is not read; did you mean `lon_deg`", (NEW,)),
    ("refine: --sigma-px -1", "refine {qb} --gcps {gcps} --sigma-px -1 --out " + NEW, 2, r"--sigma-px", (NEW,)),
    ("refine: col without row", "refine {qb} --gcps {gcps_norow} --out " + NEW, 2,
     r"gcps_norow\.csv: line 3: point .*`col_px_0` is given but `row_px_0` is empty", (NEW,)),
    ("refine: duplicate ids", "refine {qb} --gcps {gcps_dup} --out " + NEW, 2, r"given twice", (NEW,)),
    ("refine: a height of 214 km", "refine {qb} --gcps {gcps_high} --out " + NEW, 2,
     r"h_m 214000 is not a place on the Earth", (NEW,)),
    ("refine: 4.5 degrees outside the ground box", "refine {qb} --gcps {gcps_far} --out " + NEW, 2,
     r"outside the ground box of image 0 .*latitude", (NEW,)),
    ("refine: a GCP measured 10^6 px off", "refine {qb} --gcps {gcps_million} --out " + NEW, 2,
     r"point .*: its measurement in image 0 .* is outside that image", (NEW,)),
    ("refine: column for a missing image", "refine {qb} --gcps {gcps_img5} --out " + NEW, 2,
     r"column `col_px_5` is for image 5, but 1 RPC file", (NEW,)),
    ("refine: --crs unknown", "refine {qb} --gcps {gcps} --crs EPSG:999999 --out " + NEW, 2,
     r"--crs EPSG:999999: not a coordinate reference system", (NEW,)),
    ("refine: --crs with GeoJSON", "refine {qb} --gcps " + str(QB_GCPS) + " --crs EPSG:32631 --out " + NEW, 2,
     r"--crs is for CSV files", (NEW,)),
    ("refine: --crs without x, y columns", "refine {qb} --gcps {gcps} --crs EPSG:32631 --out " + NEW, 2,
     r"missing column\(s\) x, y", (NEW,)),
    ("refine: RPC files in the wrong order", "refine {tri_wrong} --gcps {tri_gcps} --out " + NEW, 1,
     r"failed: .*do not fit the GCPs.*wrong image order.*nothing written", (NEW,)),
    ("refine: the same files in the right order (the control)", "refine {tri} --gcps {tri_gcps} --out "
     "{dir}/tri_ok", 0, None, ()),
    ("refine: GeoJSON ji of three numbers", "refine {qb} --gcps {gj_ji3} --out " + NEW, 2,
     r"gj_ji3\.geojson: feature 0: image measurements must be \[col, row\]", (NEW,)),
    ("refine: GeoJSON with a projected crs member", "refine {qb} --gcps {gj_crs} --out " + NEW, 2,
     r"declares a `crs`", (NEW,)),
    ("refine: unknown role", "refine {qb} --gcps {gcps_role} --out " + NEW, 2, r"role must be .*'control'",
     (NEW,)),
    ("refine: a misspelt sigma_px column", "refine {qb} --gcps {gcps_sigpix} --out " + NEW, 2,
     r"gcps_sigpix\.csv: line 1: column `sigma_pix` is not read; did you mean `sigma_px`\?", (NEW,)),
    ("intersect: a sigma column in other case", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_case}", 2,
     r"meas_case\.csv: line 1: column `Sigma_PX` is not read; did you mean `sigma_px`\?", ()),
    ("refine: GeoJSON ji of booleans", "refine {qb} --gcps {gj_bool} --out " + NEW, 2,
     r"gj_bool\.geojson: feature 0: image measurements must be \[col, row\]", (NEW,)),
    ("refine: a GeoJSON Feature, not a collection", "refine {qb} --gcps {gj_feature} --out " + NEW, 2,
     r"gj_feature\.geojson: not a GeoJSON FeatureCollection \(its type is 'Feature'\)", (NEW,)),
    ("refine: GeoJSON sigmas as text", "refine {qb} --gcps {gj_sig_text} --out " + NEW, 2,
     r"gj_sig_text\.geojson: point .*: sigmas must be 3 positive metres", (NEW,)),
    ("refine: a GCP sigma of 1000 km", "refine {qb} --gcps {gj_loose} --out " + NEW, 2,
     r"gj_loose\.geojson: point .* \(gcp\): a coordinate sigma of 1e\+06 m, above 10000 m.*role tie", (NEW,)),
    ("refine: two GCP blunders of 40 px", "refine {qb} --gcps {gj_two_blunders} --out " + NEW, 1,
     r"do not fit the GCPs.*or blunders in more GCPs than the screening can locate; largest GCP residuals "
     r"({two_blunder_ids}) \d+(\.\d+)? px, ({two_blunder_ids}) \d+(\.\d+)? px, the other 3 at most", (NEW,)),
    ("refine: a byte-identical copy of an RPC", "refine {qb} {qb_copy} --gcps {gcps_two} --out " + NEW, 2,
     r"RPC .*qb_copy_rpc\.json \(image 1\) and .*qb_rpc\.json \(image 0\) hold identical RPCs", (NEW,)),
    ("intersect: a byte-identical copy of an RPC", "intersect --rpc {qb} --rpc {qb_copy} --csv {meas}", 2,
     r"--rpc .*qb_copy_rpc\.json \(image 1\) and .*qb_rpc\.json \(image 0\) hold identical RPCs", ()),
    ("triangulate: --out empty", "triangulate {block} --out=", 2, r"--out is empty: name the output folder", ()),
    ("triangulate: a folder for the block file", "triangulate {dir} --out " + NEW, 2,
     r"bad_input\d*: cannot read: Is a directory$", (NEW,)),
    ("triangulate: not JSON", "triangulate {block_text} --out " + NEW, 2, r"block_text\.json: not JSON", (NEW,)),
    ("triangulate: singular GCP covariance", "triangulate {block_singular} --out " + NEW, 2,
     r"points\[\d+\]: point '{block_gcp_id}' \(gcp\): `cov_enu_m2` is singular", (NEW,)),
    ("triangulate: measured twice", "triangulate {block_twice} --out " + NEW, 2, r"is measured twice in image",
     (NEW,)),
    ("triangulate: duplicate image id", "triangulate {block_dup_image} --out " + NEW, 2,
     r"images\[1\]: image id .* is given twice \(also images\[0\]\)", (NEW,)),
    ("triangulate: a GCP at latitude 95", "triangulate {block_lat95} --out " + NEW, 2,
     r"block_lat95\.json: points\[\d+\]: point '{block_gcp_id}': .*latitude", (NEW,)),
    ("triangulate: a missing model file", "triangulate {block_nomodel} --out " + NEW, 2,
     r"block_nomodel\.json: images\[2\]: `model` 'missing_rpc\.txt': no such file", (NEW,)),
    ("triangulate: the file named once", "triangulate {block_badform} --out " + NEW, 2,
     r"error: [^:]*block_badform\.json: images\[0\]: (?!.*block_badform)", (NEW,)),
    ("triangulate: a pixel of 1e9", "triangulate {block_far_pixel} --out " + NEW, 2,
     r"observations\[3\]: point .* in image .*: col 1e\+09, .* is outside the image", (NEW,)),
    ("triangulate: a misspelt field", "triangulate {block_typo} --out " + NEW, 2,
     r"images\[0\]: unknown field\(s\) 'frm'; an? image has .*form", (NEW,)),
    ("triangulate: --alpha 2", "triangulate {block} --alpha 2 --out " + NEW, 2, r"--alpha: must be a significance",
     (NEW,)),
    ("triangulate: --alpha 0.9", "triangulate {block} --alpha 0.9 --out " + NEW, 2,
     r"--alpha: must be a significance level in \(0, 0\.1\]", (NEW,)),
    ("triangulate: a camera file with an unknown field", "triangulate {example_foo} --out " + NEW, 2,
     r"air\.camera\.json` has unknown fields \['foo'\]", (NEW,)),
    ("triangulate: two images with identical model files", "triangulate {example_same} --out " + NEW, 2,
     r"images 'rpc_1' and 'rpc_2' have the same model", (NEW,)),
    ("refine: GeoJSON sigma_e_m -5", "refine {qb} --gcps {gj_sig_neg} --out " + NEW, 2,
     r"sigmas must be 3 positive metres", (NEW,)),
    ("refine: a misspelt GeoJSON property", "refine {qb} --gcps {gj_typo} --out " + NEW, 2,
     r"feature 0: property `sigma_pix` is not read; did you mean `sigma_px`", (NEW,)),
    ("refine: GeoJSON features not a list", "refine {qb} --gcps {gj_features_obj} --out " + NEW, 2,
     r"`features` must be a list of Point Features, got dict", (NEW,)),
    ("refine: a GCP without measurements", "refine {qb} --gcps {gcps_unseen} --out " + NEW, 2,
     r"gcps_unseen\.csv: point\(s\) '.*' have no image measurements", (NEW,)),
    ("refine: --crs with a vertical part", "refine {tri} --gcps {tri_gcps_m} --crs EPSG:32631+5773 --out " + NEW, 2,
     r"--crs EPSG:32631\+5773: .* has a vertical part", (NEW,)),
    ("info: a GDAL ground box beyond the pole", "rpc info {qb_minlat}", 2, r"MIN_LAT.*99 degrees is beyond \+-90",
     ()),
    ("study: zero points", "study bench-rpc --n-project 0", 2, None, ()),
    ("study: a pitch of 95 degrees", "study rpc-fit-accuracy --quick --pitch-deg 95", 2, None, ()),
    ("study: --quick with --trials", "study refinement-methods --quick --trials 3", 2, None, ()),
    ("refine: a zero-padded image number", "refine {qb} --gcps {gcps_00} --out " + NEW, 2,
     r"column `col_px_00`: image numbers are written without leading zeros", (NEW,)),
    ("refine: both measurement layouts", "refine {qb} --gcps {gcps_mixed} --out " + NEW, 2,
     r"columns of both layouts", (NEW,)),
    ("refine: GeoJSON image keys 0 and 00", "refine {qb} --gcps {gj_keys00} --out " + NEW, 2,
     r"`images` keys must be image numbers 0, 1, \.\.\. each once", (NEW,)),
    ("refine: refit with --no-priors", "refine {qb} --gcps {gcps} --method refit --no-priors --out " + NEW, 2,
     r"--method refit re-fits .*: --no-priors would be ignored", (NEW,)),
    ("triangulate: an image id with a path", "triangulate {example_trav} --out " + NEW, 2,
     r"image id '\.\./\.\./escaped': the adjusted models are written as <id><suffix>", (NEW, "{escaped}")),
    ("info: a scale of 1e-300 px", "rpc info {tiny_scale}", 2, r"SAMP_SCALE.*magnitude is outside 0\.5\.\.inf", ()),
    ("check: a grid of 1e8 points", "rpc check {rpc} --grid 1000 --layers 100", 2,
     r"--grid 1000 --layers 100 is 100,000,000 points; at most 2,000,000", ()),
    ("intersect: a column `sigma`", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_sigma_short}", 2,
     r"column `sigma` is not read; did you mean `sigma_px`", ()),
    ("refine: x, y without --crs", "refine {qb} --gcps {gcps_both_xy} --out " + NEW, 2,
     r"columns x, y are read only with --crs", (NEW,)),
    ("refine: the same GCP under two ids", "refine {qb} --gcps {gcps_twin} --out " + NEW, 2,
     r"points '.*' and 'twin' are identical", (NEW,)),
    ("intersect: per-image sigma columns", "intersect --rpc {rpc} --rpc {rpc2} --csv {meas_sigk}", 2,
     r"column `sigma_px_0`: per-image sigmas are not read", ()),
    ("project: a datum column", "rpc project {rpc} --csv {ground_datum}", 2,
     r"ground_datum\.csv: line 1: column `datum` is not read here", ()),
    ("refine: lon/lat beside --crs x, y", "refine {qb} --gcps {gcps_both_xy} --crs EPSG:32631 --out " + NEW, 2,
     r"columns lon_deg/lat_deg and, with --crs EPSG:32631, x, y: give one layout", (NEW,)),
    ("refine: ground-poly with --format", "refine {qb} --gcps {gcps} --method ground-poly1 --format rpb --out " + NEW,
     2, r"--method ground-poly1 .* --format would be ignored", (NEW,)),
    ("triangulate: --no-snooping with --alpha", "triangulate {block} --no-snooping --alpha 0.01 --out " + NEW, 2,
     r"--no-snooping and --alpha 0\.01", (NEW,)),
    ("triangulate: a Mars frame named Earth", "triangulate {block_earth_named_mars} --out " + NEW, 2,
     r"`frame\.ellipsoid`: named 'Earth', whose radii are about a = 6378137 m", (NEW,)),
    ("triangulate: a usgscsm state with NaN", "triangulate {block_csm_nan} --out " + NEW, 2,
     r"ctx_nan\.state\.txt: `m_centerEphemerisTime`: not a finite number", (NEW,)),
    ("study: --out not empty", "study mixed-block --quick --out {full}", 2, r"--out .*full_out: folder is not empty",
     ()),
    ("study: --out a file", "study mixed-block --quick --out {existing}", 2, r"existing\.csv: is a file", ()),
    ("triangulate: non-empty --out", "triangulate {block} --out {full}", 2, r"folder is not empty", ()),
    ("triangulate: a wrong model", "triangulate {block_wrong_model} --out " + NEW, 1,
     r"failed: .*image\(s\) {wrong_image} keeps \d+ of \d+.*nothing written", (NEW,)),
    ("demo: --seed -1", "demo --seed -1 --out " + NEW, 2, r"--seed: must be >= 0", (NEW,)),
    ("demo: non-empty --out", "demo --out {full}", 2, r"folder is not empty", ()),
    ("study: unknown", "study no-such-study", 2, r"unknown study 'no-such-study'", ()),
    ("locate: --out is the input", "locate {rpc} --dem {dir}/dem.tif --csv {meas} --out {meas}", 2,
     r"is the input .*meas\.csv", ()),
    ("study: no name", "study", 2, r"give a study name: bench-distributed", ()),
    ("fit-rpc: one layer (named as the option)", "fit-rpc {rpc} {dir}/one_rpc.txt --layers 1", 2,
     r"use --layers >= 2", ("{dir}/one_rpc.txt",)),
    ("locate: a pixel outside the image", "locate {rpc} --dem {dir}/none.tif --csv {pix_far} --dem-sigma-m 1", 2,
     r"pix_far\.csv: point 'q2': col 1e\+06, row 200 px is outside the image", ()),
    ("project: latitude 95", "rpc project {rpc} --lon-deg 5.5 --lat-deg 95 --h-m 0", 2,
     r"point 1: lon_deg 5\.5, lat_deg 95 is not a place on the globe", ()),
    ("no subcommand", "", 2, r"required", ()),
]


def _snapshot(d):
    return {p: p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, files, capsys):
    name, argv, status, pattern, absent = case
    fill = {k: str(v) for k, v in files.items()}
    args = argv.format(**fill).split()
    before = _snapshot(files["dir"])
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse's usage errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == status, (name, rc, err)
    assert "Traceback" not in err and "internal error" not in err, err
    if pattern is not None:
        msg = [ln for ln in err.splitlines() if ln.startswith("sensorgraph") and "error" in ln or "failed:" in ln]
        assert len(msg) == 1, err
        if status == 2:  # bad input: that line is all it says (no usage block, no progress)
            assert len([ln for ln in err.splitlines() if not re.match(r"sensorgraph: \[\s*[\d.]+ s\]", ln)]) == 1, err
        assert re.search(pattern.format(**fill), msg[0]), (pattern, msg[0])
    for a in absent:
        assert not Path(a.format(**fill)).exists(), a
    after = _snapshot(files["dir"])
    if status != 0:
        assert after == before, sorted(set(after) ^ set(before)) or "a file changed"
        assert not [p for p in files["dir"].rglob(".*.part")], "a staging file was left behind"


def test_refine_images_with_the_same_file_name_keep_both(files, capsys):
    """Two images whose RPC files are both called qb_rpc.json: two refined models, not one over the other."""
    out = files["dir"] / "two"
    a, b = files["dir"] / "a" / "qb_rpc.json", files["dir"] / "b" / "qb_rpc.json"
    assert main(["refine", str(a), str(b), "--gcps", str(files["gcps_two"]), "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    written = [e["file"] for e in rep["refined_models"]]
    assert len(set(written)) == 2 and all((out / w.split("/")[-1]).exists() for w in written), written
    from factors import read_rpc

    m0, m1 = (read_rpc(w) for w in written)
    # the same measurements in both images, refined with the same priors: the same correction
    assert abs(m0.samp_off - m1.samp_off) < 1e-6 and abs(m0.samp_off - read_rpc(QB).samp_off) > 0.1
    assert not list(files["dir"].glob(".two.*"))


def test_report_json_is_strict_json(files, capsys):
    """report.json never holds NaN or Infinity (not JSON): absent numbers are null."""
    from estimation.cli_output import json_text

    out = files["dir"] / "strict"
    assert main(["refine", str(files["qb"]), "--gcps", str(files["gcps"]), "--out", str(out)]) == 0
    text = (out / "report.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"report.json holds {c}"))
    back = json.loads(json_text({"a": float("nan"), "b": np.float64(np.inf), "c": np.array([1.5, np.nan]),
                                 "d": (np.int64(3), np.bool_(True)), "e": Path("x")}))
    assert back == {"a": None, "b": None, "c": [1.5, None], "d": [3, True], "e": "x"}


def test_staged_folder_never_replaces_an_input(tmp_path):
    """--overwrite into the folder that holds an input: a file of the input's name is refused, and
    nothing of the staged output lands (the input is unchanged)."""
    from estimation.cli_output import CLIError, staged_folder

    out = tmp_path / "out"
    out.mkdir()
    src = out / "img_rpc.txt"
    src.write_text("the input\n")
    with pytest.raises(CLIError, match="would replace the input"):
        with staged_folder(out, overwrite=True, inputs=[src]) as stage:
            (stage / "report.json").write_text("{}")
            (stage / "img_rpc.txt").write_text("the output\n")
    assert src.read_text() == "the input\n" and sorted(p.name for p in out.iterdir()) == ["img_rpc.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging folder left


def test_version_and_debug(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert re.fullmatch(r"sensorgraph \S+\n", out), out


def test_broken_pipe_is_quiet(tmp_path):
    """`sensorgraph rpc project ... | head -1`: the reader goes away; no traceback, status 141."""
    n = 200_000
    rng = np.random.default_rng(1)
    pts = tmp_path / "many.csv"
    pts.write_text("lon_deg,lat_deg,h_m\n" + "".join(
        f"{5.5 + 0.01 * float(a)!r},{43.25 + 0.01 * float(b)!r},100\n" for a, b in rng.uniform(-1, 1, (n, 2))))
    cmd = [sys.executable, "-m", "estimation.cli", "rpc", "project", str(PLEIADES), "--csv", str(pts)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.readline()
    p.stdout.close()  # as `head -1` does
    err = p.stderr.read().decode()
    rc = p.wait(timeout=120)
    assert "Traceback" not in err and "Error" not in err, err
    assert rc == 141, (rc, err)


@pytest.mark.parametrize("command", ["triangulate", "demo"])
def test_a_closed_standard_output_loses_no_results(tmp_path, command):
    """`sensorgraph triangulate BLOCK --out D | head -1` (and the demo): the reader goes away
    after one line, the command stops quietly with status 141, and D holds the whole result."""
    from studies.make_example_block import OUT

    out = tmp_path / "d"
    args = (["triangulate", str(OUT / "block.json")] if command == "triangulate" else ["demo"]) + ["--out", str(out)]
    p = subprocess.Popen([sys.executable, "-m", "estimation.cli", "--quiet", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    p.stdout.readline()
    p.stdout.close()
    err = p.stderr.read().decode()
    rc = p.wait(timeout=300)
    assert rc in (0, 141) and "Traceback" not in err, (rc, err)
    assert (out / "report.json").exists() and (out / "report.html").exists()
    json.loads((out / "report.json").read_text())


def test_wrong_control_is_flagged(files, capsys, tmp_path):
    """A check point 1 km off its true place: triangulate writes its report but exits 1 with a
    warning that the check points disagree; a GCP 1 km off: the warning names it (every one of
    its measurements rejected) instead of leaving six unexplained rejections."""
    blk = json.loads(files["block"].read_text())
    c = next(i for i, p in enumerate(blk["points"]) if p["role"] == "check")
    blk["points"][c]["lat_deg"] += 0.01
    f = files["dir"] / "block_check_off.json"
    f.write_text(json.dumps(blk))
    assert main(["--quiet", "triangulate", str(f), "--out", str(tmp_path / "c")]) == 1
    err = capsys.readouterr().err
    assert "check points disagree with their covariances" in err and (tmp_path / "c" / "report.json").exists()
    blk = json.loads(files["block"].read_text())
    g = next(i for i, p in enumerate(blk["points"]) if p["role"] == "gcp")
    blk["points"][g]["lat_deg"] += 0.01
    f.write_text(json.dumps(blk))
    main(["--quiet", "triangulate", str(f), "--out", str(tmp_path / "g")])
    err = capsys.readouterr().err
    assert f"GCP {blk['points'][g]['id']!r}: all" in err and "coordinates (or id) are probably wrong" in err


def test_outputs_get_the_usual_file_mode(tmp_path):
    """Files written under a temporary name get the mode the umask gives (mkstemp makes them 0600)."""
    import os

    from estimation.cli_output import atomic_file

    with atomic_file(tmp_path / "x.csv") as f:
        f.write("a\n")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "x.csv").stat().st_mode & 0o777 == 0o666 & ~umask


def test_overwrite_keeps_a_symlink(tmp_path):
    """--overwrite through a symbolic link replaces the file it names and keeps the link."""
    target = tmp_path / "real.csv"
    target.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    assert main(["rpc", "project", str(PLEIADES), "--lon-deg", "5.5", "--lat-deg", "43.25", "--h-m", "100",
                 "--out", str(link), "--overwrite"]) == 0
    assert link.is_symlink() and target.read_text().startswith("lon_deg")


def test_fit_rpc_of_a_model_with_a_pole_fails_cleanly(files, tmp_path, capsys):
    """An RPC whose denominator has a pole inside its image: fit-rpc cannot build its grid; exit 1,
    one 'failed' line, nothing written."""
    text = (PLEIADES.parent / "gdal_ikonos_hobart_rpc.txt").read_text().splitlines()
    f = tmp_path / "pole_rpc.txt"
    f.write_text("\n".join("LINE_DEN_COEFF_2: +2.5" if ln.startswith("LINE_DEN_COEFF_2:") else ln for ln in text))
    out = tmp_path / "fit_rpc.txt"
    rc = main(["fit-rpc", str(f), str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "failed: " in err and "internal error" not in err and not out.exists(), err


def test_single_image_refine_with_check_points(files, capsys, tmp_path):
    """One image with a check point (it cannot be intersected): refine runs and says the check point
    was not evaluated (it used to fail with a numpy reduction error)."""
    gj = json.loads(QB_GCPS.read_text())
    gj["features"][0]["properties"]["role"] = "check"
    g = tmp_path / "g.geojson"
    g.write_text(json.dumps(gj))
    assert main(["refine", str(files["qb"]), "--gcps", str(g), "--out", str(tmp_path / "o")]) == 0
    assert "1 check point(s) not evaluated" in capsys.readouterr().err


def test_pessimistic_covariances_are_a_warning_not_a_flag(files, capsys, tmp_path):
    """Check points that fit far better than their covariances (sigma_px 100x the simulated 0.5 px,
    variance components off: with the default `test` they rescale it to the data's sigma):
    the joint NEES is far below its dof, so refine warns that the covariances are pessimistic and
    exits 0; the same points with the right sigma give no such warning. The NEES side is
    re-derived here from report.json (chi-square lower tail), independent of the message."""
    from scipy.stats import chi2

    lines = files["tri_gcps"].read_text().splitlines()
    rows = [lines[0] + ",role"] + [ln + (",check" if k < 3 else ",gcp") for k, ln in enumerate(lines[1:])]
    g = tmp_path / "gc.csv"
    g.write_text("\n".join(rows) + "\n")
    tri = files["tri"].split()
    assert main(["--quiet", "refine", *tri, "--gcps", str(g), "--sigma-px", "50", "--variance-components",
                 "off", "--out", str(tmp_path / "p")]) == 0
    err = capsys.readouterr().err
    cp = json.loads((tmp_path / "p" / "report.json").read_text())["check_points"]
    assert cp["joint_nees"] < cp["joint_nees_dof"] and chi2.cdf(cp["joint_nees"], cp["joint_nees_dof"]) < 1e-6
    assert "check points fit far better than their covariances say" in err and "disagree" not in err
    assert main(["--quiet", "refine", *tri, "--gcps", str(g), "--sigma-px", "0.5", "--out", str(tmp_path / "r")]) == 0
    assert "check points" not in capsys.readouterr().err


def test_overwrite_removes_what_an_earlier_run_wrote_and_nothing_else(files, capsys, tmp_path):
    """--overwrite: the folder holds one run's outputs (a figure of an earlier run with check points
    goes when the new run has none); a file the user put there stays."""
    lines = files["tri_gcps"].read_text().splitlines()
    g = tmp_path / "gc.csv"
    g.write_text("\n".join([lines[0] + ",role"] + [ln + (",check" if k < 3 else ",gcp")
                                                   for k, ln in enumerate(lines[1:])]) + "\n")
    tri = files["tri"].split()
    out = tmp_path / "ow"
    assert main(["--quiet", "refine", *tri, "--gcps", str(g), "--sigma-px", "0.5", "--out", str(out)]) == 0
    assert (out / "check_points.png").exists()
    (out / "my_notes.txt").write_text("mine\n")
    assert main(["--quiet", "refine", *tri, "--gcps", str(files["tri_gcps"]), "--sigma-px", "0.5", "--out", str(out),
                 "--overwrite"]) == 0
    assert not (out / "check_points.png").exists()
    assert (out / "my_notes.txt").read_text() == "mine\n" and (out / "report.json").exists()


def test_measurements_that_carry_no_weight_are_a_flag(files, capsys):
    """--sigma-px 1e5: the GCPs leave every correction at its prior; the 'refined' models are the
    vendor's: exit 1 with a warning that says so."""
    out = files["dir"] / "noweight"
    rc = main(["refine", str(files["qb"]), "--gcps", str(files["gcps"]), "--sigma-px", "1e5", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "the GCPs do not move the corrections" in err, err


def test_a_tie_point_blunder_is_named(files, capsys, tmp_path):
    """refine does not screen tie points, but when their measurements inflate the variance factor it
    names the tie points that fit worst: an 80 px blunder in one of them leads the list."""
    lines = files["tri_gcps"].read_text().splitlines()
    rows = [lines[0] + ",role"]
    for k, ln in enumerate(lines[1:]):
        f = ln.split(",")
        if k == 6:
            f[6] = repr(float(f[6]) + 80.0)  # col_px_1 of the third of four tie points
        rows.append(",".join(f) + (",gcp" if k < 4 else ",tie"))
    g = tmp_path / "gt.csv"
    g.write_text("\n".join(rows) + "\n")
    bad = lines[7].split(",")[0]
    main(["--quiet", "refine", *files["tri"].split(), "--gcps", str(g), "--sigma-px", "0.5", "--out",
          str(tmp_path / "t")])
    err = capsys.readouterr().err
    assert f"largest tie-point residuals (RMS px): {bad} " in err, err


def test_stems_made_distinct_never_collide(tmp_path):
    """RPC.txt, RPC.txt and RPC_1.txt: the suffixed second name must not become the third's."""
    from estimation.cli_output import unique_names

    names = unique_names(["RPC", "RPC", "RPC_1"])
    assert len(set(names)) == 3 and names[:2] == ["RPC_0", "RPC_1"], names


def test_block_ids_must_be_strings(files, tmp_path):
    from estimation.triangulation import read_block

    blk = json.loads(files["block"].read_text())
    blk["points"][0]["id"] = None
    p = tmp_path / "b.json"
    p.write_text(json.dumps(blk))
    for im in blk["images"]:  # the model paths relative to the copy
        im["model"] = str(files["block"].parent / im["model"])
    p.write_text(json.dumps(blk))
    with pytest.raises(ValueError, match=r"points\[0\]: `id` must be a non-empty string \(an id\), got null"):
        read_block(p)
