"""``identify --rerun OUT.rrd``: the identification laid out in rerun.

What is written (timeline ``time`` = seconds from the session start, as ``kneerig replay``)
-----------------------------------------------------------------------------------------
- ``identify/series/q/translation_mm``, ``.../rotation_deg``, ``.../force_N``, ``.../moment_Nmm``:
  the reduction's block-mean history (one point per 0.5 s block, calibrated with the series'
  ``T_eq``: these are the values the reduction works with), and optionally the full-rate series
  ``q_s``/``q``/``f`` the caller passes;
- ``identify/series/translation_mm/windows/<series>_<load>_r<repeat>/{baseline,read}``: for every
  load/repeat, its baseline and read window drawn on the ux plot as a flat two-point line across
  the window (baseline at 0, read window at the measured increment dux), plus a text row with
  the window times and the increment dq (mm, deg) in ``identify/warnings``;
- ``identify/U/<series>`` (mm/deg rows, loads as columns) and ``identify/U_sd/<series>``:
  repeat averages and their SD as tensors (heat maps), with ``identify/repeats/<series>/<dof>``
  scalars of each repeat's increment and ``identify/repeat_mean/<series>/<dof>`` their mean, on a
  sequence timeline ``load`` (0..5 = fx..mz), to show the scatter about the average;
- ``identify/K/...``: ``K_joint_acl_cut``, ``K_knee``, ``K_joint_intact_predicted`` (and the
  measured intact K when identified) as tensors, in N, mm, rad blocks;
- ``identify/warnings``: every warning of the identification as a WARN text row.

Arrays
------
``U``, ``U_sd``: ``(6, 6)`` [dof, load], logged as mm and deg by row; ``K``: ``(6, 6)``.
Optional full-rate ``times_s`` ``(n,)``, ``q`` ``(n, 6)`` (mm, rad), ``f`` ``(n, 6)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, DOF_REPORT_NAMES, NS_PER_S, WRENCH_NAMES

_ROWS = DOF_REPORT_NAMES
_LOADS = WRENCH_NAMES
_SCALE = np.array([1.0, 1.0, 1.0, DEG_PER_RAD, DEG_PER_RAD, DEG_PER_RAD])


def _session_start_s(measurement: Any) -> float:
    return measurement.session_start_ns() / NS_PER_S  # recordings.recording_format.session_start_ns


def identify_blueprint() -> Any:
    """Time series with windows beside U/K heat maps and the warnings."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/identify/series/translation_mm", name="q: translation (mm)"),
                rrb.TimeSeriesView(origin="/identify/series/rotation_deg", name="q: rotation (deg)"),
                rrb.TimeSeriesView(origin="/identify/series/force_N", name="force (N)"),
                rrb.TextLogView(origin="/identify/warnings", name="warnings and windows"),
            ),
            rrb.Vertical(
                rrb.Tabs(*[rrb.TensorView(origin=o, name=n) for o, n in (
                    ("/identify/U/acl_cut", "U acl_cut (mm, deg)"),
                    ("/identify/U_sd/acl_cut", "U SD acl_cut"),
                    ("/identify/U/intact", "U intact (mm, deg)"),
                    ("/identify/U_sd/intact", "U SD intact"),
                )]),
                rrb.Tabs(*[rrb.TensorView(origin=o, name=n) for o, n in (
                    ("/identify/K/K_joint_acl_cut", "K_joint (acl_cut)"),
                    ("/identify/K/K_knee", "K_knee"),
                    ("/identify/K/K_joint_intact_predicted", "K_joint intact predicted"),
                    ("/identify/K/K_joint_intact_measured", "K_joint intact measured"),
                )]),
                rrb.TimeSeriesView(origin="/identify/repeats", name="repeats per load"),
            ),
        ),
        rrb.TimePanel(timeline="time"),
        collapse_panels=False,
    )


def save_identification(
    path: str | Path | Any,
    result: Any,
    *,
    times_s: np.ndarray | None = None,
    q: np.ndarray | None = None,
    f: np.ndarray | None = None,
) -> None:
    """Write an identification (``reduction.identify.Identification``) to rerun.

    Parameters
    ----------
    path : str, Path or kneerig.viz.Target
        The ``.rrd`` (written atomically) or a viewer target.
    result : reduction.identify.Identification
        What :func:`reduction.identify.identify_recording` returned.
    times_s, q, f : numpy.ndarray, optional
        Full-rate series to draw under the windows (seconds from the session start, ``(n,)``;
        ``(n, 6)`` mm/rad and N/N mm). Without them the block-mean history of the measurement is
        drawn (every 0.5 s block).
    """
    import rerun as rr

    from kneerig import viz
    from reduction.calibration import compute_q_f

    m = result.measurement
    t0 = _session_start_s(m)
    with viz.open_stream(path, blueprint=identify_blueprint()) as rec:
        # ---- series: block-mean history calibrated with each series' T_eq ------------------
        t_h = m.history_t_s
        if times_s is not None and q is not None:
            t_plot = np.asarray(times_s, dtype=float)
            q_plot = np.asarray(q, dtype=float)
            f_plot = np.asarray(f, dtype=float) if f is not None else None
        elif t_h.size and m.series:
            # a block belongs to the last series whose first baseline started before it
            # (blocks before the first series: the first series)
            firsts = sorted((min(seg.baseline_s[0] for seg in sm.segments), name)
                            for name, sm in m.series.items() if sm.segments)
            starts = np.array([t for t, _ in firsts])
            k = np.clip(np.searchsorted(starts, t_h, side="right") - 1, 0, len(firsts) - 1)
            q_plot = np.full((t_h.size, 6), np.nan)
            f_plot = np.full((t_h.size, 6), np.nan)
            for j, (_, name) in enumerate(firsts):
                sel = k == j
                if sel.any():
                    qq, ff = compute_q_f(m.history_v_isl[sel], m.history_v_lc[sel], m.calibration,
                                         m.series[name].T_eq)
                    q_plot[sel], f_plot[sel] = qq, ff
            t_plot = t_h - t0
        else:
            t_plot = q_plot = f_plot = None
        if t_plot is not None:
            viz.send_scalars(rec, "identify/series/translation_mm", t_plot, q_plot[:, :3],
                             names=["ux (mm)", "uy (mm)", "uz (mm)"])
            viz.send_scalars(rec, "identify/series/rotation_deg", t_plot, q_plot[:, 3:] * DEG_PER_RAD,
                             names=["thx (deg)", "thy (deg)", "thz (deg)"])
            if f_plot is not None:
                viz.send_scalars(rec, "identify/series/force_N", t_plot, f_plot[:, :3],
                                 names=["fx (N)", "fy (N)", "fz (N)"])

        # ---- windows of every load/repeat --------------------------------------------------
        texts, t_text = [], []
        for seg in m.segments:
            base = f"identify/series/translation_mm/windows/{seg.series}_{_LOADS[seg.load_index]}_r{seg.repeat + 1}"
            for kind, (a, b) in (("baseline", seg.baseline_s), ("read", seg.window_s)):
                level = 0.0
                if seg.dq is not None and kind == "read":
                    level = float(seg.dq[0])
                viz.send_scalars(rec, f"{base}/{kind}", np.array([a - t0, b - t0]),
                                 np.array([level, level]),
                                 names=[f"{kind} window {seg.series} {_LOADS[seg.load_index]} "
                                        f"r{seg.repeat + 1}"],
                                 colors=[(60, 140, 220, 255) if kind == "baseline" else (230, 120, 30, 255)])
            msg = (f"{seg.series} {_LOADS[seg.load_index]} repeat {seg.repeat + 1} ({seg.source}): "
                   f"baseline {seg.baseline_s[0] - t0:.2f}-{seg.baseline_s[1] - t0:.2f} s, read "
                   f"{seg.window_s[0] - t0:.2f}-{seg.window_s[1] - t0:.2f} s")
            if seg.dq is not None:
                msg += "; dq = " + ", ".join(f"{v:.4g}" for v in seg.dq * _SCALE) + " (mm, deg)"
            if not seg.usable:
                msg += f"; dropped: {seg.note}"
            texts.append(msg)
            t_text.append(seg.t_applied_s - t0)
        if texts:
            viz.send_text_log(rec, "identify/warnings", np.array(t_text), texts,
                              levels=["INFO" if s.usable else "WARN" for s in m.segments])

        # ---- U, SD, repeats ------------------------------------------------------------------
        for name, s in m.series.items():
            rec.log(f"identify/U/{name}", rr.Tensor(s.U * _SCALE[:, None], dim_names=["dof", "load"]),
                    static=True)
            rec.log(f"identify/U_sd/{name}", rr.Tensor(np.nan_to_num(s.U_sd * _SCALE[:, None]),
                                                      dim_names=["dof", "load"]), static=True)
            for i, dof in enumerate(_ROWS):
                loads = np.array([seg.load_index for seg in s.segments], dtype=np.int64)
                values = np.array([seg.dq[i] * _SCALE[i] for seg in s.segments])
                order = np.argsort(loads, kind="stable")
                viz.send_sequence_scalars(rec, f"identify/repeats/{name}/{dof}", loads[order],
                                          values[order], timeline="load", names=[f"{name} {dof}"])
                viz.send_sequence_scalars(rec, f"identify/repeat_mean/{name}/{dof}",
                                          np.arange(6), s.U[i] * _SCALE[i], timeline="load",
                                          names=[f"{name} {dof} mean"])
        # ---- stiffness matrices --------------------------------------------------------------
        mats = {"K_joint_acl_cut": result.K_joint_acl_cut, "K_knee": result.K_knee,
                "K_joint_intact_predicted": result.K_joint_intact_predicted,
                "K_layer": result.K_layer, "K_acl": result.K_acl}
        if result.K_joint_intact_measured is not None:
            mats["K_joint_intact_measured"] = result.K_joint_intact_measured
        for key, K in mats.items():
            rec.log(f"identify/K/{key}", rr.Tensor(np.asarray(K, dtype=float), dim_names=["f", "q"]),
                    static=True)
        # ---- warnings --------------------------------------------------------------------------
        if result.warnings:
            viz.send_text_log(rec, "identify/warnings", np.zeros(len(result.warnings)),
                              list(result.warnings), levels=["WARN"] * len(result.warnings))


__all__ = ["save_identification", "identify_blueprint"]
