"""Accuracy reports a mapping engineer can hand to a client: numbers, figures, HTML/JSON/Markdown.

From an adjustment's check-point and control-point statistics
(`estimation.refinement.CheckPointStats`), its image residuals and its
variance factor, `accuracy_report` computes:

- RMSE per axis (east, north, up, metres at each point), mean and max errors,
  CE90 and LE90 empirical (percentiles of the errors) and predicted (from the
  covariances, `estimation.accuracy`);
- per-point horizontal error ellipses (1-sigma semi-axes and orientation) and
  vertical sigmas;
- image residual statistics per image and per sensor: RMS along sample (col)
  and along line (row), 2-D RMS and max, pixels;
- rejected blunders; the a-posteriori variance factor with its chi-square
  test (two-sided p-value of sigma0^2 * dof under chi2(dof));

and `write_report` writes ``report.json`` (all numbers), ``report.md`` (a
terminal summary), ``report.html`` (self-contained, figures embedded) and the
figures as PNG: residual vectors on each image footprint, check-point errors
with their predicted 1-sigma ellipses, and a histogram of normalised residuals
(e / sigma) against N(0, 1).
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

from .accuracy import LE90_FACTOR, ce90_predicted
from .cli_output import json_text
from .nees import nees_tests

__all__ = ["AccuracyReport", "accuracy_report", "error_ellipses", "write_report"]


def error_ellipses(cov_h_m2) -> np.ndarray:
    """1-sigma horizontal error ellipses: (n, 3) = semi-major (m), semi-minor (m),
    azimuth of the major axis (degrees clockwise from north)."""
    C = np.asarray(cov_h_m2, float)
    w, V = np.linalg.eigh(0.5 * (C + np.swapaxes(C, -1, -2)))
    major = V[..., :, 1]  # (east, north) components
    az = np.degrees(np.arctan2(major[..., 0], major[..., 1])) % 180.0
    return np.stack([np.sqrt(np.maximum(w[..., 1], 0)), np.sqrt(np.maximum(w[..., 0], 0)), az], -1)


def _point_table(stats_):
    if stats_ is None:
        return None
    e = np.asarray(stats_.errors_enu_m)
    C = np.asarray(stats_.cov_enu_m2)
    ell = error_ellipses(C[:, :2, :2])
    sig = np.sqrt(np.diagonal(C, axis1=-2, axis2=-1))
    ce = ce90_predicted(C[:, :2, :2])
    rows = [
        dict(id=str(i), de_m=float(a[0]), dn_m=float(a[1]), du_m=float(a[2]), sigma_e_m=float(s[0]),
             sigma_n_m=float(s[1]), sigma_u_m=float(s[2]), ellipse_major_m=float(el[0]), ellipse_minor_m=float(el[1]),
             ellipse_azimuth_deg=float(el[2]), ce90_pred_m=float(c), le90_pred_m=float(LE90_FACTOR * s[2]),
             nees=float(n))
        for i, a, s, el, c, n in zip(stats_.ids, e, sig, ell, ce, stats_.nees)
    ]
    summary = dict(
        n=len(rows), rmse_e_m=float(np.sqrt(np.mean(e[:, 0] ** 2))), rmse_n_m=float(np.sqrt(np.mean(e[:, 1] ** 2))),
        rmse_u_m=float(np.sqrt(np.mean(e[:, 2] ** 2))), mean_e_m=float(e[:, 0].mean()), mean_n_m=float(e[:, 1].mean()),
        mean_u_m=float(e[:, 2].mean()), max_horizontal_m=float(np.hypot(e[:, 0], e[:, 1]).max()),
        max_vertical_m=float(np.abs(e[:, 2]).max()), ce90_m=float(stats_.ce90_m), le90_m=float(stats_.le90_m),
        ce90_pred_m=float(stats_.ce90_pred_m), le90_pred_m=float(stats_.le90_pred_m),
    )
    t = nees_tests(e, C, getattr(stats_, "joint_cov_enu_m2", None))
    summary.update(
        mean_nees=t.mean_nees, mean_nees_band_95=list(t.mean_nees_band_95), nees_p_value=t.mean_nees_p_value,
        nees_basis=t.basis, joint_nees=None if t.joint_nees_dof == 0 else t.joint_nees,
        joint_nees_dof=t.joint_nees_dof, joint_nees_p_value=None if t.joint_nees_dof == 0 else t.joint_nees_p_value,
    )
    return dict(summary=summary, points=rows)


def _two_sided(x, dof):
    if dof <= 0:
        return float("nan")
    p = stats.chi2.cdf(x, dof)
    return float(2 * min(p, 1 - p))


@dataclass
class AccuracyReport:
    """All the numbers of a report (see the module docstring), plus the figures (PNG bytes)."""

    title: str
    numbers: dict
    figures: dict = field(default_factory=dict)


def accuracy_report(
    *,
    title: str,
    check=None,
    control=None,
    residuals_px=None,
    image_index=None,
    image_names=None,
    sensor_names=None,
    sigma_px=None,
    positions_px=None,
    variance_factor: float | None = None,
    dof: int | None = None,
    rejected=None,
    extra: dict | None = None,
    figures: bool = True,
) -> AccuracyReport:
    """Assemble an accuracy report.

    Parameters
    ----------
    title : str
    check, control : CheckPointStats, optional
        Check points (not used in the adjustment) and control points, with
        errors (estimated - known, m, east/north/up at each point) and
        predicted covariances (m^2).
    residuals_px : (K, 2) array_like, optional
        Image residuals (predicted - measured) of the adjusted observations, pixels.
    image_index : (K,) int
        Image of each residual; ``image_names`` (M,) and ``sensor_names``
        (M,) label them.
    sigma_px : (K,) array_like, optional
        The observations' sigmas, for the normalised-residual histogram.
    positions_px : (K, 2) array_like, optional
        Measured (col, row) of each residual, for the residual-vector plots.
    variance_factor : float, optional
        A-posteriori sigma0^2; with ``dof`` its chi-square test is reported.
    rejected : list of dict, optional
        Rejected observations (e.g. {"point": .., "image": .., "test": ..}).
    extra : dict, optional
        More numbers to carry into the JSON (e.g. the estimated parameters).
        Its ``"sections"`` entry, a list of {"title", "note", "columns",
        "rows" (list of dicts)}, is also rendered as tables in the Markdown
        and HTML reports.
    figures : bool
        Make the figures (matplotlib, Agg).
    """
    numbers: dict = {"title": title, "units": {
        "errors": "metres, east/north/up at each point (estimated - known)",
        "residuals": "pixels, predicted - measured; col = sample, row = line; (0, 0) = centre of the top-left pixel",
        "ce90_le90": "metres; empirical = 90th percentile of the errors, predicted = from each point's covariance",
    }}
    numbers["check_points"] = _point_table(check)
    numbers["control_points"] = _point_table(control)
    if residuals_px is not None:
        r = np.asarray(residuals_px, float).reshape(-1, 2)
        idx = np.zeros(len(r), int) if image_index is None else np.asarray(image_index, int)
        names = list(image_names) if image_names is not None else [f"image {m}" for m in range(idx.max() + 1)]
        sensors = list(sensor_names) if sensor_names is not None else names
        per_image = []
        for m, name in enumerate(names):
            s = idx == m
            if not s.any():
                continue
            rr = r[s]
            per_image.append(dict(image=name, sensor=sensors[m], n_obs=int(s.sum()),
                                  rms_sample_px=float(np.sqrt(np.mean(rr[:, 0] ** 2))),
                                  rms_line_px=float(np.sqrt(np.mean(rr[:, 1] ** 2))),
                                  rms_px=float(np.sqrt(np.mean(np.sum(rr**2, 1)))),
                                  max_px=float(np.hypot(rr[:, 0], rr[:, 1]).max())))
        per_sensor = []
        for sname in dict.fromkeys(sensors):
            s = np.isin(idx, [m for m, x in enumerate(sensors) if x == sname])
            if s.any():
                rr = r[s]
                per_sensor.append(dict(sensor=sname, n_obs=int(s.sum()),
                                       rms_sample_px=float(np.sqrt(np.mean(rr[:, 0] ** 2))),
                                       rms_line_px=float(np.sqrt(np.mean(rr[:, 1] ** 2))),
                                       rms_px=float(np.sqrt(np.mean(np.sum(rr**2, 1))))))
        numbers["image_residuals"] = per_image
        numbers["sensor_residuals"] = per_sensor
    if variance_factor is not None:
        numbers["variance_factor"] = dict(
            sigma0_squared=float(variance_factor), dof=None if dof is None else int(dof),
            chi2_p_value=None if dof is None else _two_sided(variance_factor * dof, dof),
        )
    numbers["rejected_observations"] = list(rejected or [])
    if extra:
        numbers.update(extra)
    rep = AccuracyReport(title, numbers)
    if figures:
        rep.figures = _figures(check, residuals_px, image_index, image_names, sigma_px, positions_px)
    return rep


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _figures(check, residuals_px, image_index, image_names, sigma_px, positions_px) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    figs = {}
    if check is not None and len(check.ids):
        e = np.asarray(check.errors_enu_m)
        ell = error_ellipses(np.asarray(check.cov_enu_m2)[:, :2, :2])
        fig, ax = plt.subplots(figsize=(5, 5))
        for (de, dn, _), (a, b, az) in zip(e, ell):
            ax.add_patch(Ellipse((0, 0), 2 * a, 2 * b, angle=90 - az, fill=False, alpha=0.25))
        ax.plot(e[:, 0], e[:, 1], "o", ms=4)
        lim = 1.2 * max(np.abs(e[:, :2]).max(), ell[:, 0].max())
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xlabel("east error (m)")
        ax.set_ylabel("north error (m)")
        ax.set_title("check-point errors and predicted 1-sigma ellipses")
        figs["check_points.png"] = _png(fig)
    if residuals_px is not None:
        r = np.asarray(residuals_px, float).reshape(-1, 2)
        if sigma_px is not None:
            z = (r / np.asarray(sigma_px, float).reshape(-1, 1)).ravel()
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.hist(z, bins=40, density=True, alpha=0.7, label="e / sigma")
            x = np.linspace(-4, 4, 200)
            ax.plot(x, stats.norm.pdf(x), "k-", label="N(0, 1)")
            ax.set_xlabel("normalised residual")
            ax.legend()
            ax.set_title("image residuals against N(0, 1)")
            figs["residual_histogram.png"] = _png(fig)
        if positions_px is not None:
            pos = np.asarray(positions_px, float).reshape(-1, 2)
            idx = np.zeros(len(r), int) if image_index is None else np.asarray(image_index, int)
            M = int(idx.max()) + 1
            fig, axes = plt.subplots(1, M, figsize=(4 * M, 4), squeeze=False)
            scale = 0.05 * np.ptp(pos, axis=0).max() / max(np.abs(r).max(), 1e-12)
            for m in range(M):
                s = idx == m
                ax = axes[0, m]
                ax.quiver(pos[s, 0], pos[s, 1], r[s, 0] * scale, -r[s, 1] * scale, angles="xy", scale_units="xy",
                          scale=1, width=0.004)
                ax.invert_yaxis()
                ax.set_aspect("equal")
                ax.set_title(image_names[m] if image_names is not None else f"image {m}", fontsize=8)
                ax.set_xlabel("col (px)")
                ax.set_ylabel("row (px)")
            fig.suptitle(f"residual vectors (x{scale:.3g})")
            figs["residual_vectors.png"] = _png(fig)
    return figs


def _md_table(rows, cols):
    if not rows:
        return ""
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    return "\n".join(out)


def to_markdown(rep: AccuracyReport) -> str:
    n = rep.numbers
    lines = [f"# {rep.title}", ""]
    for key, label in (("check_points", "Check points"), ("control_points", "Control points")):
        t = n.get(key)
        if t:
            s = t["summary"]
            lines += [f"## {label} ({s['n']})", "",
                      f"RMSE east {s['rmse_e_m']:.3f} m, north {s['rmse_n_m']:.3f} m, up {s['rmse_u_m']:.3f} m; "
                      f"CE90 {s['ce90_m']:.3f} m (predicted {s['ce90_pred_m']:.3f}), "
                      f"LE90 {s['le90_m']:.3f} m (predicted {s['le90_pred_m']:.3f}); mean NEES {s['mean_nees']:.2f} "
                      f"(3 when the covariances are right, 95 % band {s['mean_nees_band_95'][0]:.2f}-"
                      f"{s['mean_nees_band_95'][1]:.2f} from the {s['nees_basis']}; p = {s['nees_p_value']:.3f})"
                      + ("" if s.get("joint_nees") is None else
                         f"; joint NEES {s['joint_nees']:.1f} for {s['joint_nees_dof']} dof "
                         f"(p = {s['joint_nees_p_value']:.3f})"), ""]
    if n.get("image_residuals"):
        lines += ["## Image residuals (pixels)", "",
                  _md_table(n["image_residuals"], ["image", "sensor", "n_obs", "rms_sample_px", "rms_line_px",
                                                   "rms_px", "max_px"]), ""]
    vf = n.get("variance_factor")
    if vf:
        p = vf["chi2_p_value"]
        lines += [f"A-posteriori variance factor {vf['sigma0_squared']:.3f} (dof {vf['dof']}"
                  + (f", chi-square test p = {p:.3f})" if p is not None else ")"), ""]
    if n.get("rejected_observations"):
        rej = n["rejected_observations"]
        whole = [r for r in rej if not r.get("located", True)]
        lines += [f"Rejected observations: {len(rej)}"
                  + (f", {len(whole)} of them with the {len({r['point'] for r in whole})} point(s) whose blunder "
                     "could not be located among their rays (every ray of the point rejected)" if whole else ""), ""]
    for sec in n.get("sections") or ():
        lines += [f"## {sec['title']}", ""]
        if sec.get("note"):
            lines += [sec["note"], ""]
        if sec.get("rows"):
            lines += [_md_table(sec["rows"], sec["columns"]), ""]
    return "\n".join(lines)


def write_report(rep: AccuracyReport, out_dir, *, json_file: bool = True) -> dict:
    """Write report.json (unless ``json_file`` is False: a caller with its own), report.md,
    report.html and the figures into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, png in rep.figures.items():
        (out / name).write_bytes(png)
        paths[name] = str(out / name)
    if json_file:
        (out / "report.json").write_text(json_text(rep.numbers))  # strict JSON: NaN written as null
        paths["json"] = str(out / "report.json")
    md = to_markdown(rep)
    (out / "report.md").write_text(md + "\n")
    body = [f"<h1>{html.escape(rep.title)}</h1>"]
    for block in md.split("\n\n")[1:]:
        if block.startswith("## "):
            body.append(f"<h2>{html.escape(block[3:].splitlines()[0])}</h2>")
            rest = "\n".join(block.splitlines()[1:])
            if rest.strip():
                body.append(_html_block(rest))
        elif block.strip():
            body.append(_html_block(block))
    for name, png in rep.figures.items():
        b64 = base64.b64encode(png).decode("ascii")
        body.append(f'<figure><img alt="{html.escape(name)}" src="data:image/png;base64,{b64}"/>'
                    f"<figcaption>{html.escape(name[:-4].replace('_', ' '))}</figcaption></figure>")
    for key in ("check_points", "control_points"):
        t = rep.numbers.get(key)
        if t:
            body.append(f"<h2>{key.replace('_', ' ')}: per point</h2>")
            body.append(_html_table(t["points"]))
    doc = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>" + html.escape(rep.title)
           + "</title><style>body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse}"
           "td,th{border:1px solid #ccc;padding:2px 6px;font-size:12px}</style></head><body>"
           + "\n".join(body) + "</body></html>")
    (out / "report.html").write_text(doc)
    paths.update({"md": str(out / "report.md"), "html": str(out / "report.html")})
    return paths


def _html_block(text):
    if text.lstrip().startswith("|"):
        rows = [r.strip().strip("|").split("|") for r in text.strip().splitlines()]
        head, body = rows[0], rows[2:]
        return ("<table><tr>" + "".join(f"<th>{html.escape(h.strip())}</th>" for h in head) + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>" for c in r) + "</tr>" for r in body)
                + "</table>")
    return f"<p>{html.escape(text)}</p>"


def _html_table(rows):
    if not rows:
        return ""
    cols = list(rows[0])
    return ("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>"
            + "".join("<tr>" + "".join(f"<td>{r[c]:.4g}</td>" if isinstance(r[c], float) else
                                      f"<td>{html.escape(str(r[c]))}</td>" for c in cols) + "</tr>" for r in rows)
            + "</table>")
