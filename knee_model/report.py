"""``kneerig report RESULT.json|REC --out report.html``: one self-contained HTML page a lab can keep.

What the page holds
-------------------
For an identification (an ``identify --out`` result, or a kneerig recording identified here with
``method``):

- summary: method, recording file and its SHA-256, specimen, knee side, session date and status,
  calibration and geometry sources, the parameters;
- ``K_knee`` (N, mm, rad blocks) with its standard errors and 95 % intervals when the method
  estimated them (``lsq``), ``U`` (mm, deg; with the repeat SD) and ``F`` per series, the
  validation (measured vs predicted intact U), the warnings;
- figures of each load's holds (the loaded DOF's displacement from its baseline against the time
  from load application, every repeat, the baseline and read windows shaded, the creep slope over
  the read window drawn, a creeping repeat marked) when the recording is at hand (a recording
  input; for a JSON input, its ``provenance.input_file`` if that file has the SHA-256 the result
  names);
- U and K as labelled heat maps (:mod:`kneerig.figures`);
- the model's Table 1 predictions for the identified knee (:func:`knee_model.cases.table1_cases`)
  and, when the result has a covariance of ``K_knee``, their spread over :data:`DRAWS` draws
  (:mod:`knee_model.draws`, seed :data:`SEED`): mean, SD and the 2.5/97.5 percentiles.

For an imported simVITRO recording (``kneerig import simvitro``): the laxity reduction's result
(:func:`reduction.entry.identify_any`): per flexion angle the tangent stiffness with its
standard errors, the levels table (displacement per commanded load level, with SD) and the
load-displacement curves of every loaded DOF (holds and the tangent line).

Self-contained: figures are inline SVG (matplotlib, Agg, fonts as paths), styles inline, no
script, no link or image fetched from anywhere. Numbers are shown with five significant digits in
cells marked ``data-key`` (the JSON key) so that they can be read back.

Units: N, mm, rad inside; degrees and N m only where labelled.
"""

from __future__ import annotations

import hashlib
import html
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, DOF_NAMES, WRENCH_NAMES
from kneerig.errors import BadFileError, BadInputError
from reduction.inspect_laxity import angle_text as _angle
from reduction.inspect_laxity import is_rotation as _rot
from reduction.inspect_laxity import laxity_figure, stiffness_unit

DRAWS = 2000
"""Monte Carlo draws of K_knee for the spread of the Table 1 predictions."""
SEED = 0
MCAP_MAGIC = b"\x89MCAP0\r\n"
IDENTIFY_FORMAT = "kneerig.stiffness_result.v1"
SIGNIFICANT = 5
"""Significant digits of every number in the page's tables."""

_K_ROW = tuple(f"{n} ({u})" for n, u in zip(WRENCH_NAMES, ("N",) * 3 + ("N mm",) * 3))
_K_COL = tuple(f"{n} ({u})" for n, u in zip(DOF_NAMES, ("mm",) * 3 + ("rad",) * 3))
_U_ROW = tuple(f"{n} ({u})" for n, u in zip(DOF_NAMES, ("mm",) * 3 + ("deg",) * 3))
_LOAD_COL = tuple(f"{n} load" for n in WRENCH_NAMES)
_F_COL = tuple(f"{n} ({u})" for n, u in zip(WRENCH_NAMES, ("N",) * 3 + ("N mm",) * 3))

_CSS = """
body{font-family:sans-serif;margin:24px;max-width:1150px;color:#222}
h1{font-size:22px}h2{font-size:18px;border-bottom:1px solid #ccc;padding-bottom:3px;margin-top:28px}
h3{font-size:15px;margin-bottom:4px}
table{border-collapse:collapse;margin:6px 0 12px 0;font-size:12px}
th,td{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#f2f2f2}
td.l,th.l{text-align:left}td.l{max-width:900px;word-break:break-word}.note{color:#555;font-size:12px}.warn{color:#a33}
.figs{display:flex;flex-wrap:wrap;gap:8px}.figs svg{max-width:100%;height:auto}
span.se,span.ci{display:block;color:#555;font-size:10px}
"""


# --------------------------------------------------------------------------------------------
# numbers and tables
# --------------------------------------------------------------------------------------------
def number(x: Any) -> str:
    """A table number: :data:`SIGNIFICANT` significant digits, ``0`` for an exact zero, ``-``
    for a missing or non-finite value."""
    if x is None:
        return "-"
    x = float(x)
    if not math.isfinite(x):
        return "-"
    if x == 0:
        return "0"
    return f"{x:.{SIGNIFICANT}g}"


def _esc(text: Any) -> str:
    return html.escape(str(text), quote=True)


def matrix_table(key: str, M: Any, rows: tuple[str, ...], cols: tuple[str, ...], *,
                 se: Any = None, half: Any = None, caption: str = "") -> str:
    """A labelled matrix; with ``se`` and ``half`` (95 % half-width) each cell also shows the SE
    and the interval ``[M - half, M + half]``."""
    M = np.asarray(M, dtype=float)
    out = [f'<table data-key="{_esc(key)}">']
    if caption:
        out.append(f"<caption class='note'>{_esc(caption)}</caption>")
    out.append("<tr><th></th>" + "".join(f"<th>{_esc(c)}</th>" for c in cols) + "</tr>")
    for i, name in enumerate(rows):
        cells = []
        for j in range(M.shape[1]):
            cell = f'<span class="v">{number(M[i, j])}</span>'
            if se is not None:
                s = float(np.asarray(se, dtype=float)[i, j])
                cell += f'<span class="se">SE <span class="sev">{number(s)}</span></span>'
            if half is not None:
                h = float(np.asarray(half, dtype=float)[i, j])
                cell += (f'<span class="ci">[<span class="lo">{number(M[i, j] - h)}</span>, '
                         f'<span class="hi">{number(M[i, j] + h)}</span>]</span>')
            cells.append(f"<td>{cell}</td>")
        out.append(f"<tr><th class='l'>{_esc(name)}</th>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _kv_table(key: str, pairs: list[tuple[str, Any]]) -> str:
    rows = "".join(f"<tr><th class='l'>{_esc(k)}</th><td class='l'>{_esc(v)}</td></tr>"
                   for k, v in pairs)
    return f'<table data-key="{_esc(key)}">{rows}</table>'


def _figure(fig: Any) -> str:
    from kneerig.figures import svg_text

    return svg_text(fig)


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------
def _is_mcap(path: str) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError as error:
        raise BadInputError(f"{path}: cannot read ({error.strerror or error})") from None


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _options_from(params: dict[str, Any]) -> Any:
    from reduction.options import IdentifyOptions

    fields = IdentifyOptions.__dataclass_fields__
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in params.items() if k in fields}
    return IdentifyOptions(**kw)


def _recording_of(doc: dict[str, Any], json_path: str) -> tuple[str | None, str]:
    """The recording the result was identified from, if it is at hand with its SHA-256."""
    prov = doc.get("provenance") or {}
    name, sha = prov.get("input_file"), prov.get("input_sha256")
    if not name or not sha:
        return None, "the result names no recording"
    for candidate in (name, os.path.join(os.path.dirname(os.path.abspath(json_path)), name)):
        if os.path.isfile(candidate):
            if _sha256(candidate) == sha:
                return candidate, ""
            return None, f"{candidate} is not the recording the result names (SHA-256 differs)"
    return None, f"the recording {name} is not at hand"


# --------------------------------------------------------------------------------------------
# sections: identification
# --------------------------------------------------------------------------------------------
def _summary(doc: dict[str, Any]) -> str:
    prov = doc.get("provenance") or {}
    sess = prov.get("recording_session") or {}
    pairs = [("method", doc.get("method")), ("recording", prov.get("input_file")),
             ("recording SHA-256", prov.get("input_sha256")),
             ("specimen", sess.get("specimen_id")), ("knee side", sess.get("knee_side")),
             ("session date", sess.get("date")), ("recording status", prov.get("recording_status")),
             ("segmentation", doc.get("segmentation")),
             ("calibration", prov.get("calibration_source")),
             ("geometry", prov.get("geometry_source")),
             ("software", f"{prov.get('software', 'kneerig')} {prov.get('software_version', '')}")]
    params = prov.get("parameters") or {}
    pairs.append(("parameters", ", ".join(f"{k} {json.dumps(v)}" for k, v in params.items())))
    return "<h2>Summary</h2>" + _kv_table("summary", pairs)


def _stiffness_section(doc: dict[str, Any]) -> str:
    out = ["<h2>Knee stiffness K_knee</h2>"]
    se = doc.get("K_knee_se")
    half = doc.get("K_knee_ci95_halfwidth")
    if se is not None and half is None:
        t975 = (doc.get("lsq") or {}).get("t975")
        if t975:
            half = (np.asarray(se, dtype=float) * float(t975)).tolist()
    caption = "N, mm, rad blocks: [[N/mm, N/rad], [N mm/mm, N mm/rad]]"
    if se is not None:
        caption += "; each cell: value, SE, 95 % interval"
    else:
        caption += ("; the paper's method estimates no standard errors (identify with --method "
                    "lsq for SEs and 95 % intervals)")
    out.append(matrix_table("K_knee", doc["K_knee"], _K_ROW, _K_COL, se=se, half=half,
                            caption=caption))
    for key, title in (("K_joint_acl_cut", "K_joint, ACL cut"),
                       ("K_joint_intact_predicted", "K_joint intact, predicted (K_knee + K_layer + K_ACL)"),
                       ("K_joint_intact_measured", "K_joint intact, measured")):
        if doc.get(key) is not None:
            out.append(f"<h3>{_esc(title)}</h3>")
            out.append(matrix_table(key, doc[key], _K_ROW, _K_COL))
    return "\n".join(out)


def _u_f_section(doc: dict[str, Any]) -> str:
    out = ["<h2>Displacements U and loads F</h2>"]
    for series, U in (doc.get("U") or {}).items():
        out.append(f"<h3>U {_esc(series)}: mean increment per load (mm, deg)</h3>")
        out.append(matrix_table(f"U.{series}", U, _U_ROW, _LOAD_COL))
        sd = (doc.get("repeat_sd") or {}).get(series)
        if sd is not None:
            n = (doc.get("n_repeats") or {}).get(series)
            out.append(f"<h3>repeat SD of U {_esc(series)} (mm, deg; repeats per load: "
                       f"{_esc(n)})</h3>")
            out.append(matrix_table(f"repeat_sd.{series}", sd, _U_ROW, _LOAD_COL))
        adj = (doc.get("U_adjusted") or {}).get(series)
        if adj is not None:
            out.append(f"<h3>U {_esc(series)} adjusted (thresholded, eq 14; mm, deg)</h3>")
            out.append(matrix_table(f"U_adjusted.{series}", adj, _U_ROW, _LOAD_COL))
    F = doc.get("F") or {}
    if F:
        out.append("<h3>F: the applied loads (measured diagonal)</h3>")
        names = tuple(F)
        out.append(matrix_table("F", np.array([F[s] for s in names], dtype=float), names, _F_COL))
    return "\n".join(out)


def _validation_section(doc: dict[str, Any]) -> str:
    v = doc.get("validation")
    out = ["<h2>Validation</h2>"]
    if not v:
        out.append("<p class='note'>No intact series: the predicted intact knee is not compared "
                   "with a measured one.</p>")
        return "\n".join(out)
    n = v.get("significant_differences", 0)
    out.append(f"<p>Measured vs predicted intact U: <b data-key='validation.significant_differences'>"
               f"{_esc(n)}</b> of 36 components differ by more than 1 mm or 1 deg.</p>")
    comps = v.get("components") or []
    if comps:
        out.append("<ul>" + "".join(f"<li>{_esc(json.dumps(c))}</li>" for c in comps) + "</ul>")
    if v.get("U_predicted") is not None:
        out.append("<h3>U intact, predicted (eq 21; mm, deg)</h3>")
        out.append(matrix_table("validation.U_predicted", v["U_predicted"], _U_ROW, _LOAD_COL))
    return "\n".join(out)


def _warnings_section(warnings: list[str]) -> str:
    if not warnings:
        return "<h2>Warnings</h2><p data-key='warnings'>none</p>"
    items = "".join(f"<li class='warn'>{_esc(w)}</li>" for w in warnings)
    return f"<h2>Warnings</h2><ul data-key='warnings'>{items}</ul>"


def _heat_maps(doc: dict[str, Any]) -> str:
    from kneerig import figures

    figs = []
    for series, U in (doc.get("U") or {}).items():
        figs.append(figures.displacement_figure(U, title=f"U {series} (mm, deg)", width_in=5.6,
                                                height_in=4.2))
    for key in ("K_knee", "K_joint_acl_cut", "K_joint_intact_predicted", "K_joint_intact_measured"):
        if doc.get(key) is not None:
            figs.append(figures.stiffness_figure(doc[key], title=key, width_in=5.6, height_in=4.2))
    svgs = "".join(f"<div>{_figure(f)}</div>" for f in figs)
    return ("<h2>Heat maps of U and K</h2><p class='note'>U in mm and degrees on a linear scale; "
            f"K {_esc(figures.STIFFNESS_SCALE_NOTE)}.</p><div class='figs'>{svgs}</div>")


def _holds_section(measurement: Any, note: str) -> str:
    out = ["<h2>Holds, read windows and creep</h2>"]
    if measurement is None:
        out.append(f"<p class='note'>Not drawn: {_esc(note)}.</p>")
        return "\n".join(out)
    out.append("<p class='note'>Each panel: the loaded DOF's displacement from its baseline "
               "(mm or deg) against the time from load application, every repeat; blue: baseline "
               "window, orange: read window, black dashes: the creep slope measured over the "
               "read window (a repeat beyond the creep limit is marked 'creeping').</p>")
    for series in measurement.series:
        out.append(f"<h3>{_esc(series)}</h3>")
        out.append(_figure(holds_figure(measurement, series)))
    return "\n".join(out)


def holds_figure(measurement: Any, series: str) -> Any:
    """Six panels (fx..mz): the loaded DOF's displacement from baseline per repeat (s from the
    load's application), with the baseline and read windows and the creep slope."""
    from matplotlib.figure import Figure

    from reduction.inspect_identify import _session_start_s, history_q_f

    t, q, _ = history_q_f(measurement)
    t0 = _session_start_s(measurement)
    fig = Figure(figsize=(11.0, 5.6), dpi=100)
    axes = fig.subplots(2, 3).ravel()
    segs = [seg for seg in measurement.segments if seg.series == series]
    colors = ("#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e")
    for j, ax in enumerate(axes):
        scale = DEG_PER_RAD if j >= 3 else 1.0
        unit = "deg" if j >= 3 else "mm"
        ax.set_title(f"load {WRENCH_NAMES[j]}: {DOF_NAMES[j]} ({unit})", fontsize=10)
        ax.set_xlabel("s from load applied", fontsize=8)
        ax.tick_params(labelsize=7)
        mine = [seg for seg in segs if seg.load_index == j]
        for k, seg in enumerate(mine):
            ta = seg.t_applied_s - t0
            a0, a1 = (x - t0 for x in seg.baseline_s)
            r0, r1 = (x - t0 for x in seg.window_s)
            if k == 0:
                ax.axvspan(a0 - ta, a1 - ta, color="#3c8cdc", alpha=0.15)
                ax.axvspan(r0 - ta, r1 - ta, color="#e6781e", alpha=0.2)
            if t is None:
                continue
            sel = (t >= a0 - 2.0) & (t <= r1 + 5.0)
            base = (t >= a0) & (t <= a1)
            if not sel.any() or not base.any():
                continue
            y = (q[sel, j] - np.nanmean(q[base, j])) * scale
            label = f"repeat {seg.repeat + 1}" + (" (creeping)" if seg.creeping else "")
            ax.plot(t[sel] - ta, y, color=colors[k % len(colors)], lw=1.0, label=label)
            if seg.dq is not None and seg.slope is not None:
                mid = 0.5 * (r0 + r1) - ta
                level = float(seg.dq[j]) * scale
                slope = float(seg.slope[j]) * scale
                xs = np.array([r0 - ta, r1 - ta])
                ax.plot(xs, level + slope * (xs - mid), "k--", lw=1.2)
        if mine:
            ax.legend(fontsize=6, loc="lower right")
    fig.subplots_adjust(left=0.06, right=0.99, top=0.93, bottom=0.09, wspace=0.22, hspace=0.42)
    return fig


def _table1_section(doc: dict[str, Any], source: str) -> str:
    from kneerig.knee import knee_from_dict
    from knee_model.cases import table1_cases

    knee = knee_from_dict(doc, source=source)
    cases = table1_cases(knee)
    preds = [c.predict() for c in cases]
    draws = None
    from knee_model import draws as kd

    cov = kd.covariance_from_doc(doc, source=source)
    if cov is not None:
        draws = kd.case_draws(cases, kd.draw_stiffness(knee.K_knee, cov, DRAWS, seed=SEED))
    n_contacts = len(preds[0].case(0)["contact_forces_N"])
    cols = (["ux (mm)", "uy (mm)", "uz (mm)", "thx (deg)", "thy (deg)", "thz (deg)",
             "graft force (N)"] + [f"contact {k + 1} (N)" for k in range(n_contacts)])
    keys = (["ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg", "thz_deg", "graft_force_N"]
            + [f"contact_forces_N.{k}" for k in range(n_contacts)])
    out = ["<h2>Model: Table 1 predictions for this knee</h2>",
           "<p class='note'>+55 N anterior drawer at the tibial origin on the five knee states of "
           "Loch et al. (1992), Table 1; contact forces negative = more compression.</p>"]
    if draws is not None:
        out.append(f"<p class='note'>Spread over {DRAWS} draws of K_knee from the result's "
                   f"covariance (seed {SEED}): each cell shows the prediction, then mean &plusmn; SD "
                   "and [2.5 %, 97.5 %] of the draws.</p>")
    else:
        out.append("<p class='note'>No covariance of K_knee in the result (the paper's method): "
                   "no spread (identify with --method lsq).</p>")
    out.append('<table data-key="table1"><tr><th class="l">case</th>'
               + "".join(f"<th>{_esc(c)}</th>" for c in cols) + "</tr>")
    for i, (case, pred) in enumerate(zip(cases, preds)):
        row = pred.case(0)
        cells = []
        for key in keys:
            if key.startswith("contact_forces_N."):
                k = int(key.split(".")[1])
                value = row["contact_forces_N"][k]
                stats = draws[i]["contact_forces_N"][k] if draws is not None else None
            else:
                value = row[key]
                stats = draws[i][key] if draws is not None else None
            cell = f'<span class="v">{number(value)}</span>'
            if stats is not None:
                cell += (f'<span class="se"><span class="mean">{number(stats["mean"])}</span> &plusmn; '
                         f'<span class="sd">{number(stats["sd"])}</span></span>'
                         f'<span class="ci">[<span class="lo">{number(stats["p2_5"])}</span>, '
                         f'<span class="hi">{number(stats["p97_5"])}</span>]</span>')
            cells.append(f'<td data-key="{_esc(key)}">{cell}</td>')
        out.append(f"<tr data-case='{case.id}'><th class='l'>{case.id}. {_esc(case.name)}</th>"
                   + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def identification_html(doc: dict[str, Any], *, measurement: Any = None, holds_note: str = "",
                        source: str = "") -> str:
    """The report page of an identification document (:func:`reduction.identify.result_to_dict`)."""
    if doc.get("format") != IDENTIFY_FORMAT or doc.get("K_knee") is None:
        raise BadFileError(f"{source}: not an identification result (format "
                           f"{doc.get('format')!r}; expected {IDENTIFY_FORMAT!r} with K_knee)")
    prov = doc.get("provenance") or {}
    title = f"kneerig identification report: {os.path.basename(str(prov.get('input_file', source)))}"
    body = [f"<h1>{_esc(title)}</h1>", _summary(doc), _stiffness_section(doc), _heat_maps(doc),
            _warnings_section(list(doc.get("warnings") or [])), _validation_section(doc),
            _holds_section(measurement, holds_note), _u_f_section(doc),
            _table1_section(doc, source)]
    return _page(title, body)


# --------------------------------------------------------------------------------------------
# sections: laxity (imported simVITRO recordings)
# --------------------------------------------------------------------------------------------


def laxity_html(result: Any, *, source: str, sha256: str) -> str:
    """The report page of a laxity result (:class:`reduction.laxity.LaxityResult`)."""
    title = f"kneerig laxity report: {os.path.basename(source)}"
    body = [f"<h1>{_esc(title)}</h1>", "<h2>Summary</h2>",
            _kv_table("summary", [("reduction", "laxity (imported simVITRO recording)"),
                                  ("recording", source), ("recording SHA-256", sha256),
                                  ("small-load range", f"{result.max_force_N:g} N, "
                                   f"{result.max_moment_Nmm / 1000:g} N m"),
                                  ("flexion angles", ", ".join(f"{_angle(f.flexion_deg)} deg"
                                                               for f in result.flexion))])]
    body.append(_warnings_section(list(result.warnings)))
    body.append("<h2>Laxity per flexion angle</h2>")
    levels = result.levels_frame() if hasattr(result, "levels_frame") else None
    for g, fs in enumerate(result.flexion):
        names = tuple(fs.loaded_dofs)
        body.append(f"<h3>{_angle(fs.flexion_deg)} deg flexion: {fs.n_holds} holds in "
                    f"{fs.n_trials} trial(s)</h3>")
        units = tuple(f"{a} ({'N mm' if _rot(a) else 'N'})" for a in names)
        cols = tuple(f"per {b} ({'rad' if _rot(b) else 'mm'})" for b in names)
        body.append(matrix_table(f"flexion.{g}.K", fs.K, units, cols, se=fs.K_se,
                                 caption="tangent stiffness K with SE (" + ", ".join(
                                     sorted({stiffness_unit(a, b) for a in names for b in names})) + ")"))
        if levels is not None and len(levels):
            rows = levels[np.isclose(levels["flexion_deg"].to_numpy(dtype=float), fs.flexion_deg)]
            if len(rows):
                body.append(_levels_table(g, rows))
        body.append(f"<div class='figs'>{_figure(laxity_figure(result, g))}</div>")
    return _page(title, body)


def _levels_table(g: int, rows: Any) -> str:
    from recordings.simvitro import LAXITY_DOFS

    disp = [c for d in LAXITY_DOFS for c in rows.columns if c.startswith(f"d_{d}_") and not c.endswith("_sd")]
    head = ["DOF", "load", "holds"] + [c[2:] for c in disp] + ["total laxity"]
    out = [f'<table data-key="flexion.{g}.levels"><caption class="note">levels: mean displacement '
           "from the neutral holds (SD below) per commanded load level (N or N mm; mm or rad)"
           "</caption><tr>" + "".join(f"<th>{_esc(h)}</th>" for h in head) + "</tr>"]
    for _, r in rows.iterrows():
        cells = [f"<td class='l'>{_esc(r['dof'])}</td>", f"<td>{number(r['load'])}</td>",
                 f"<td>{_esc(r['n_holds'])}</td>"]
        for c in disp:
            sd = r.get(c.rsplit("_", 1)[0] + "_sd")
            shown = sd is not None and math.isfinite(float(sd))  # one hold: no SD
            cells.append(f'<td><span class="v">{number(r[c])}</span>'
                         + (f'<span class="se">SD <span class="sev">{number(sd)}</span></span>'
                            if shown else "") + "</td>")
        cells.append(f"<td>{number(r['total_laxity'])}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


# --------------------------------------------------------------------------------------------
def _page(title: str, body: list[str]) -> str:
    from kneerig.version import __version__

    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body)
            + f"\n<p class='note'>Written by kneerig {_esc(__version__)} (kneerig report).</p>"
              "\n</body></html>\n")


def report_html(path: str | os.PathLike[str], *, method: str | None = None) -> str:
    """The report page of ``path``: an identification result (JSON), a kneerig recording
    (identified here with ``method``, default the paper's) or an imported simVITRO recording
    (its laxity).

    Raises
    ------
    kneerig.errors.KneerigError
        An unreadable or unsuitable input (one line).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise BadInputError(f"{path}: no such file")
    if os.path.isdir(path):
        raise BadInputError(f"{path}: is a directory, not a result or recording")
    if _is_mcap(path):
        from reduction.entry import identify_any, recording_kind
        from reduction.options import IdentifyOptions

        if recording_kind(path) == "laxity" and method is not None:
            raise BadInputError("--method does not apply to an imported simVITRO recording "
                                "(its report is the laxity reduction)")
        # the one entry of every door: the recording's kind decides the reduction
        red = identify_any(path, options=IdentifyOptions(method=method or "paper"))
        if red.kind == "laxity":
            return laxity_html(red.laxity, source=path, sha256=_sha256(path))
        return identification_html(red.document, measurement=red.identification.measurement,
                                   source=path)
    if method is not None:
        raise BadInputError("--method applies to a recording, not to a result file (it was "
                            "identified already)")
    from kneerig.jsonio import load_json_file

    doc = load_json_file(path, what="RESULT")
    recording, note = _recording_of(doc, path)
    measurement = None
    if recording is not None and doc.get("format") == IDENTIFY_FORMAT:
        from reduction.identify import identify_recording

        params = (doc.get("provenance") or {}).get("parameters") or {}
        measurement = identify_recording(recording, options=_options_from(params)).measurement
    return identification_html(doc, measurement=measurement, holds_note=note, source=path)


__all__ = ["report_html", "identification_html", "laxity_html", "holds_figure",
           "matrix_table", "number", "DRAWS", "SEED"]
