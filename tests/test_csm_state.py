"""usgscsm model states (factors.csm.state) against usgscsm.

Truths (tests/data/csm/SOURCES.md, "Model states"): the states usgscsm ba32d13 (built on this
machine) wrote for the ISDs (``isd2state``) and after ``setParameterValue`` (``setparams``),
and what usgscsm computed on loading states this package wrote (``evalstate``: its
imageToGround and groundToImage at 1e-8 px precision).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from factors.csm import CSMFormatError, model_state, read_csm, write_state
from factors.sensors import CSMSensor

DATA = Path(__file__).parent / "data" / "csm"
STATES = DATA / "usgscsm_states"
ISD_OF = {"ctx_adjusted": "ctxLineScan", "simpleFramer_p0plus10": "simpleFramerISD"}
NAMES = sorted(p.name.split(".")[0] for p in STATES.glob("*.state.txt"))
CTX_ADJUSTED = np.array([1, 2, 3, 0.1, 0.2, 0.3, 0.5, 0.6, 0.7, 0.01, 0.02, 0.03, 0.001, 0.002, 0.003, 0.05])
# fields usgscsm fills from elsewhere than the ISD's geometry (csm::Isd's file name as the image
# identifier; ALE's default focal epsilon) are compared by presence only
LOOSE = {"m_imageIdentifier"}


@pytest.mark.parametrize("name", NAMES)
def test_a_usgscsm_state_reads_and_writes_back_to_the_same_bytes(name):
    text = (STATES / f"{name}.state.txt").read_text(encoding="utf-8")
    m = read_csm(STATES / f"{name}.state.txt")
    assert model_state(m) == text
    # and its geometry is the ISD's (usgscsm's own state of the same camera)
    isd = read_csm(DATA / f"{ISD_OF.get(name, name)}.json").with_params(m.params)
    L, S = np.meshgrid(np.linspace(0, m.n_lines, 7), np.linspace(0, m.n_samples, 7))
    a = np.array(m.image_to_ground_ecef(L, S, 0.0))
    b = np.array(isd.image_to_ground_ecef(L, S, 0.0))
    assert np.abs(a - b).max() < 1e-7


def test_parameters_written_as_usgscsm_writes_them():
    """usgscsm's setParameterValue on the CTX state, then getModelState: our state of the same
    camera with the same parameters is the same bytes."""
    ctx = read_csm(STATES / "ctxLineScan.state.txt")
    assert model_state(ctx.with_params(CTX_ADJUSTED)) == (STATES / "ctx_adjusted.state.txt").read_text()
    fr = read_csm(STATES / "simpleFramerISD.state.txt")
    p = fr.params.copy()
    p[0] += 10.0
    assert model_state(fr.with_params(p)) == (STATES / "simpleFramer_p0plus10.state.txt").read_text()


@pytest.mark.parametrize("name", [n for n in NAMES if n not in ISD_OF])
def test_a_state_built_from_the_isd_has_usgscsms_fields(name):
    ours = json.loads(model_state(read_csm(DATA / f"{name}.json")).partition("\n")[2])
    ref = json.loads((STATES / f"{name}.state.txt").read_text().partition("\n")[2])
    assert list(ours) == list(ref)
    for k, y in ref.items():
        x = ours[k]
        if k in LOOSE:
            continue
        if isinstance(y, (list, float, int)) and not isinstance(y, bool):
            x, y = np.asarray(x, float), np.asarray(y, float)
            assert x.shape == y.shape, k
            tol = 1e-6 * np.abs(y).max() if k in ("m_sunPosition", "m_sunVelocity") else 1e-8
            assert np.allclose(x, y, rtol=1e-9, atol=tol), (k, np.abs(x - y).max())
        else:
            assert x == y, k


@pytest.mark.parametrize("name", ["ctx_ours", "ctx_ours_adj", "dawn_ours_adj"])
def test_usgscsm_loads_states_written_here(name):
    """States this package wrote (from the ISDs; adjusted with a covariance), loaded by usgscsm:
    its imageToGround and groundToImage agree with ours to 1e-8 m and 1e-7 px. The states are
    regenerated here, byte for byte, so the check stays about the current writer."""
    here = STATES / "written_here"
    isd = read_csm(DATA / ("ctxLineScan.json" if name.startswith("ctx") else "dawnfc_radtan.json"))
    if name == "ctx_ours":
        text = model_state(isd)
    elif name == "ctx_ours_adj":
        text = model_state(isd.with_params(10 * np.r_[CTX_ADJUSTED[:15], 0.0]), covariance=np.diag(np.arange(1, 17.0)))
    else:
        s = CSMSensor(isd, CSMSensor.default_frame(isd))
        s = s.with_params(np.r_[isd.params[:3] + [10, -20, 30], 1e-4, -2e-4, 3e-4])
        text = model_state(s.model)
    assert text == (here / f"{name}.state.txt").read_text()
    m = read_csm(here / f"{name}.state.txt")
    a = np.loadtxt(here / f"{name}.usgscsm_eval.csv", delimiter=",")
    x, y, z = m.image_to_ground_ecef(a[:, 0], a[:, 1], a[:, 2])
    assert np.linalg.norm(np.column_stack([x, y, z]) - a[:, 3:6], axis=1).max() < 1e-8
    line, sample = m.ground_to_image_ecef(a[:, 3], a[:, 4], a[:, 5])[:2]
    assert np.hypot(line - a[:, 6], sample - a[:, 7]).max() < 1e-7


def test_the_covariance_is_written_where_usgscsm_reads_it(tmp_path):
    ctx = read_csm(DATA / "ctxLineScan.json")
    C = np.diag(np.arange(1, 17.0))
    C[0, 1] = C[1, 0] = 0.5
    p = write_state(ctx, tmp_path / "c.json", covariance=C)
    back = read_csm(p)
    assert np.array_equal(np.array(back.state["m_covariance"], float).reshape(16, 16), C)
    assert not (tmp_path / "c.json.part").exists()
    with pytest.raises(ValueError, match=r"\(16, 16\)"):
        model_state(ctx, covariance=np.eye(7))


@pytest.mark.parametrize("text, words", [
    ("USGS_ASTRO_PUSHFRAME_SENSOR_MODEL\n{}", "starts with the model name"),
    ("USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL\n{not json", "not JSON"),
    ("USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL\n{}", "missing from the USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL state"),
])
def test_bad_states_are_refused_by_name(tmp_path, text, words):
    p = tmp_path / "bad.state.txt"
    p.write_text(text)
    with pytest.raises(CSMFormatError, match=None) as exc:
        read_csm(p)
    assert words in str(exc.value) and str(p) in str(exc.value)


def test_an_unsupported_distortion_in_a_state_is_named(tmp_path):
    text = (STATES / "dawnfc_radtan.state.txt").read_text().replace('"m_distortionType": 7', '"m_distortionType": 3')
    p = tmp_path / "dawnfc.state.txt"
    p.write_text(text)
    with pytest.raises(CSMFormatError, match="m_distortionType` 3"):
        read_csm(p)
