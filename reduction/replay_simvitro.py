"""Replay an imported simVITRO recording (``kneerig import simvitro``) into rerun.

Timeline ``time``: seconds from the session start (trials follow one another 1 s apart).

Time series (bin means over ``1 / series_rate_Hz`` s of the session timeline, split at a
trial boundary; ``None`` = every sample): ``timeseries/jcs/translation_mm`` (medial, posterior,
superior, mm) and ``timeseries/jcs/rotation_deg`` (flexion, valgus, internal rotation, deg):
the absolute JCS as imported; ``timeseries/flexion_angle_deg``; ``timeseries/loads/force_N/
measured`` and ``.../commanded`` (Lateral Drawer, Anterior Drawer, Distraction, N) and
``timeseries/loads/moment_Nm/measured`` / ``.../commanded`` (Extension, Varus, External
Rotation torque, N m), in the load channels' senses; ``timeseries/holds/state``: 0 between
holds, 1 in a hold, 2 in its end-of-hold window (the reduction's), logged at the transitions.

Laxity curves: per flexion angle (``reduction.laxity.identify_laxity``'s groups) and loaded
DOF, ``laxity/flexion_<F>deg/<dof>/holds``: 2D points (x = the DOF's generalized force, N or
N m; y = its displacement, mm or deg; label: trial and hold) of every hold loading that DOF,
and ``.../tangent``: the tangent line ``d = d0 + C_ii f`` over the small-load range through
the in-range holds' mean of ``d - C_ii f`` (the numbers, for a reader of the file); and
``laxity/figures/flexion_<F>deg``: the same curves as one image per flexion angle
(:func:`reduction.inspect_laxity.laxity_figure`: own axes per DOF, labelled with units), which
the blueprint shows. Events: the ``events`` text log (every protocol event, each trial's name,
flexion and lag estimate).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, NS_PER_S

JCS_TRANSLATION_NAMES = ("medial (mm)", "posterior (mm)", "superior (mm)")
JCS_ROTATION_NAMES = ("flexion (deg)", "valgus (deg)", "internal rotation (deg)")
FORCE_NAMES = ("lateral drawer (N)", "anterior drawer (N)", "distraction (N)")
MOMENT_NAMES = ("extension torque (N m)", "varus torque (N m)", "external rotation torque (N m)")
NMM_PER_NM = 1000.0
_HOLD_COLOR = (40, 170, 60, 255)
_LINE_COLOR = (200, 60, 60, 255)


def replay_blueprint_imported(flexion_dofs: list[tuple[str, str]]) -> Any:
    """JCS, loads and holds plots beside the laxity curves (one 2D view per flexion and DOF)."""
    import rerun.blueprint as rrb

    from kneerig.viz import series_view

    plots = rrb.Vertical(
        series_view("/timeseries/jcs/translation_mm", "JCS translation (mm)"),
        series_view("/timeseries/jcs/rotation_deg", "JCS rotation (deg)"),
        rrb.Tabs(
            series_view("/timeseries/loads/force_N", "force: measured vs commanded (N)"),
            series_view("/timeseries/loads/moment_Nm", "moment: measured vs commanded (N m)"),
            series_view("/timeseries/holds", "holds (1 hold, 2 end window)"),
            series_view("/timeseries/flexion_angle_deg", "Flexion Angle (deg)"),
        ),
        rrb.TextLogView(origin="/events", name="events"),
    )
    views = [rrb.Spatial2DView(origin=origin, name=name) for origin, name in flexion_dofs]
    laxity = rrb.Tabs(*views) if views else rrb.TextLogView(origin="/events", name="no laxity curves")

    return rrb.Blueprint(rrb.Horizontal(plots, laxity, column_shares=[1, 1]),
                         rrb.TimePanel(timeline="time"), collapse_panels=False)


def _laxity_views(result: Any) -> list[tuple[str, str]]:
    """One view per flexion angle: its figure (:func:`reduction.inspect_laxity.laxity_figure`)."""
    from reduction.inspect_laxity import angle_text

    return [(f"/{_figure_path(fs.flexion_deg)}",
             f"laxity at {angle_text(fs.flexion_deg)} deg: load vs displacement")
            for fs in result.flexion]


def _figure_path(flexion_deg: float) -> str:
    return f"laxity/figures/{_flex_key(flexion_deg)}"


def _flex_key(flexion_deg: float) -> str:
    return f"flexion_{round(flexion_deg) + 0:d}deg"


def replay_imported(path: str | Path, target: Any, *, header: Any,
                    series_rate_Hz: float | None) -> Any:
    """Replay an imported recording into ``target`` (path or :class:`kneerig.viz.Target`).

    Returns a :class:`reduction.replay.ReplaySummary`.
    """
    import rerun as rr

    from recordings.reader import read_events
    from kneerig import viz
    from kneerig.errors import KneerigError
    from reduction.laxity import identify_laxity
    from recordings import recording_format as rf
    from reduction.laxity_recording import read_simvitro_recording
    from reduction.replay_summary import ReplaySummary

    skipped: list[str] = []
    trials = read_simvitro_recording(path, skipped=skipped)
    report, events = read_events(path)
    session = header.session
    start_ns = rf.session_start_ns(session)
    docs = {str(d["name"]): d for d in session["simvitro"]["trials"]}
    summary = ReplaySummary(series_rate_Hz=series_rate_Hz)
    notes = [f"trial {n!r} is incomplete in the recording; left out" for n in skipped]
    try:
        result = identify_laxity(trials)
        notes += list(result.warnings)
    except KneerigError as error:
        result = None
        notes.append(f"no laxity curves: {error}")
    views = _laxity_views(result) if result is not None else []
    bin_ns = None if series_rate_Hz is None else max(1, int(round(NS_PER_S / series_rate_Hz)))
    with viz.open_stream(target, blueprint=replay_blueprint_imported(views),
                         name=f"replay (simVITRO import) {viz.recording_label(path)}") as rec:
        rec.log("laxity", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
        # ---- time series, one trial at a time (bins never span two trials)
        with_cmd = all(t.commanded is not None for t in trials)
        for k, tr in enumerate(trials):
            _log_trial(rec, k, tr, doc=docs[tr.name], start_ns=start_ns, bin_ns=bin_ns,
                       with_cmd=with_cmd, summary=summary)
        _log_events(rec, events, start_ns=start_ns, summary=summary)
        # ---- laxity curves
        if result is not None:
            _log_laxity(rec, result)
        rec.set_time("time", duration=0.0)
        text = ("Imported simVITRO recording: absolute JCS, measured vs commanded loads, hold "
                "windows; laxity curves per flexion angle and DOF (x load N or N m, y displacement "
                "mm or deg). " + ("Time series: every sample." if bin_ns is None else
                                  f"Time series: {series_rate_Hz:g} Hz bin means."))
        rec.log("events", rr.TextLog(text))
        summary.decimation = text
        if report.problem:
            notes.append(f"recording: {report.problem}")
        for note in notes:
            rec.log("events", rr.TextLog(note, level="WARN"))
    summary.notes = notes
    return summary


def _log_trial(rec: Any, k: int, tr: Any, *, doc: dict[str, Any], start_ns: int,
               bin_ns: int | None, with_cmd: bool, summary: Any) -> None:
    """Trial ``k``'s time series (bin means if ``bin_ns`` is coarser than its samples), its
    hold windows as a step signal, and its line in the event log."""
    import rerun as rr

    from kneerig import viz
    from reduction.jcs_series import _BinMeans
    from reduction.laxity_recording import trial_start_ns

    t_ns = trial_start_ns(doc) + np.rint((tr.time_s - tr.time_s[0]) * 1e9).astype(np.int64)
    cols = [tr.jcs, tr.flexion_angle[:, None], tr.loads]
    if with_cmd:
        cols.append(tr.commanded)
    values = np.column_stack(cols)
    acc = _BinMeans(start_ns, bin_ns if bin_ns is not None and bin_ns > _period(t_ns) else None)
    acc.feed(t_ns, values, np.full(t_ns.size, k))
    t, v, _ = acc.result(values.shape[1])
    summary.n_samples += tr.n_samples
    summary.n_rows += t.size
    summary.duration_s = max(summary.duration_s, float(t[-1]) if t.size else 0.0)
    style = k == 0
    viz.send_scalars(rec, "timeseries/jcs/translation_mm", t, v[:, 0:3],
                     names=list(JCS_TRANSLATION_NAMES), style=style)
    viz.send_scalars(rec, "timeseries/jcs/rotation_deg", t, v[:, 3:6] * DEG_PER_RAD,
                     names=list(JCS_ROTATION_NAMES), style=style)
    viz.send_scalars(rec, "timeseries/flexion_angle_deg", t, v[:, 6] * DEG_PER_RAD,
                     names=["Flexion Angle (deg)"], style=style)
    viz.send_scalars(rec, "timeseries/loads/force_N/measured", t, v[:, 7:10],
                     names=[f"measured {n}" for n in FORCE_NAMES], style=style)
    viz.send_scalars(rec, "timeseries/loads/moment_Nm/measured", t, v[:, 10:13] / NMM_PER_NM,
                     names=[f"measured {n}" for n in MOMENT_NAMES], style=style)
    if with_cmd:
        viz.send_scalars(rec, "timeseries/loads/force_N/commanded", t, v[:, 13:16],
                         names=[f"commanded {n}" for n in FORCE_NAMES], style=style)
        viz.send_scalars(rec, "timeseries/loads/moment_Nm/commanded", t, v[:, 16:19] / NMM_PER_NM,
                         names=[f"commanded {n}" for n in MOMENT_NAMES], style=style)
    # hold windows: a step signal at the transitions
    ht, hv = [], []
    rel = (t_ns - start_ns) / NS_PER_S
    for h in tr.holds:
        for i, before, after in ((h.i0, 0.0, 1.0), (h.window_i0, 1.0, 2.0), (h.i1 - 1, 2.0, 0.0)):
            ht += [rel[i], rel[i]]
            hv += [before, after]
    if ht:
        viz.send_scalars(rec, "timeseries/holds/state", np.array(ht), np.array(hv),
                         names=["hold state (0 none, 1 hold, 2 end-of-hold window)"],
                         style=k == 0)
    rec.set_time("time", duration=float(rel[0]))
    lag = doc.get("lag_ms")
    rec.log("events", rr.TextLog(
        f"trial {tr.name}: flexion {tr.flexion_deg:.1f} deg, {tr.n_samples} samples, "
        f"{len(tr.holds)} holds, load/motion lag "
        + ("n/a" if lag is None else f"{lag:.1f} ms") + f" (shift {tr.shift_ms:g} ms)"))
    rec.reset_time()


def _log_events(rec: Any, events: list[Any], *, start_ns: int, summary: Any) -> None:
    """The import's protocol events (holds and their loads) in the event log."""
    import rerun as rr

    for ev in events:
        t = (ev.t_ns - start_ns) / NS_PER_S
        rec.set_time("time", duration=t)
        parts = [ev.kind] + ([f"hold {ev.repeat}"] if ev.repeat >= 0 else [])
        if ev.kind in ("load_applied", "load_removed") and 0 <= ev.load_index <= 5:
            parts.append(f"q component {ev.load_index}")
        rec.log("events", rr.TextLog(f"t = {t:.3f} s: " + ", ".join(parts)))
        summary.n_events += 1
    rec.reset_time()


def _period(t_ns: np.ndarray) -> int:
    return int(np.median(np.diff(t_ns))) if t_ns.size > 1 else NS_PER_S


def _log_laxity(rec: Any, result: Any) -> None:
    import rerun as rr

    from reduction.laxity import _d_columns, _f_columns

    from recordings.simvitro import LAXITY_DOFS

    table = result.table
    fcols, dcols = _f_columns(), _d_columns()
    centres = np.array([fs.flexion_deg for fs in result.flexion])
    group = np.argmin(np.abs(table["flexion_deg"].to_numpy(dtype=float)[:, None] - centres[None, :]), axis=1)
    from kneerig.figures import png_bytes
    from reduction.inspect_laxity import laxity_figure

    for g, fs in enumerate(result.flexion):
        rec.log(_figure_path(fs.flexion_deg),
                rr.EncodedImage(contents=png_bytes(laxity_figure(result, g, vertical=True)),
                                media_type="image/png"),
                static=True)
        near = group == g  # each trial's holds go to the nearest flexion angle
        for i, dof in enumerate(fs.loaded_dofs):
            j = LAXITY_DOFS.index(dof)
            rows = table[near & (table["loaded_dof"].isin([dof, "none"]))]
            rot = dof in ("valgus", "internal_rotation")
            f_scale = 1.0 / NMM_PER_NM if rot else 1.0  # N mm -> N m
            d_scale = DEG_PER_RAD if rot else 1.0  # rad -> deg
            f = rows[fcols[j]].to_numpy(dtype=float)
            d = rows[dcols[j]].to_numpy(dtype=float)
            base = f"laxity/{_flex_key(fs.flexion_deg)}/{dof}"
            labels = [f"{tr} hold {h}: {x * f_scale:.3g}, {y * d_scale:.4g}"
                      for tr, h, x, y in zip(rows["trial"], rows["hold"], f, d)]
            rec.log(f"{base}/holds", rr.Points2D(np.column_stack([f * f_scale, d * d_scale]),
                                                 labels=labels, colors=[_HOLD_COLOR] * len(f),
                                                 radii=[0.02 * max(float(np.ptp(d * d_scale)), 1e-3)]),
                    static=True)
            c = float(fs.C[i, i])
            inr = rows["in_range"].to_numpy(dtype=bool)
            if inr.any() and math.isfinite(c):
                d0 = float(np.mean(d[inr] - c * f[inr]))
                lim = float(np.max(np.abs(f[inr]))) if np.any(f[inr]) else 1.0
                xs = np.array([-lim, lim])
                rec.log(f"{base}/tangent", rr.LineStrips2D(
                    [np.column_stack([xs * f_scale, (d0 + c * xs) * d_scale])],
                    colors=[_LINE_COLOR], labels=[f"K {fs.K[i, i]:.4g}"]), static=True)


__all__ = ["replay_imported", "replay_blueprint_imported"]
