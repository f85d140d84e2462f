"""``identify --rerun OUT.rrd``: the identification laid out in rerun.

What is written (timeline ``time`` = seconds from the session start, as ``kneerig replay``)
-----------------------------------------------------------------------------------------
- ``identify/series/q/translation_mm``, ``.../rotation_deg``, ``.../force_N``, ``.../moment_Nmm``:
  the reduction's block-mean history (one point per 0.5 s block, calibrated with the series'
  ``T_eq``: these are the values the reduction works with), and optionally the full-rate series
  ``q_s``/``q``/``f`` the caller passes;
- ``identify/series/translation_mm/windows/<series>/{baseline,read}``: every load/repeat's
  baseline and read window drawn on the ux plot as a flat line across the window (baseline at
  0, read window at the measured increment dux), in time order, one line per window (a NaN row
  :data:`WINDOW_GAP_S` after each window's end breaks it from the next: four legend entries,
  not one per window), plus a text row with the window times and the increment dq (mm, deg)
  in ``identify/warnings``;
- ``identify/U/<series>`` (mm/deg rows, loads as columns) and ``identify/U_sd/<series>``:
  repeat averages and their SD as tensors (the numbers, for a reader of the file);
- ``identify/repeats/{translation_mm,rotation_deg}/<series>``: each repeat's increment (points,
  ``ux..uz`` in mm, ``thx..thz`` in deg) at the middle of its read window, on ``time`` like
  every other plot, and ``identify/repeats/.../mean/<series>``: the repeats' mean (the entries
  of U; crosses) at the mean time of that load's read windows, to show the scatter about the
  average;
- ``identify/K/...``: ``K_joint_acl_cut``, ``K_knee``, ``K_joint_intact_predicted`` (and the
  measured intact K when identified) as tensors, in N, mm, rad blocks;
- ``identify/heatmaps/{U,U_sd,K}/...``: the same matrices as labelled heat-map images
  (:mod:`kneerig.figures`: DOF and load names with units, every value, a colour bar; K
  unit-balanced on a signed log scale, so that its translational block is visible), which the
  blueprint shows;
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

from kneerig.conventions import DEG_PER_RAD, DOF_NAMES, DOF_REPORT_NAMES, NS_PER_S, WRENCH_NAMES

_ROWS = DOF_REPORT_NAMES
_DOFS = DOF_NAMES
_LOADS = WRENCH_NAMES
_SCALE = np.array([1.0, 1.0, 1.0, DEG_PER_RAD, DEG_PER_RAD, DEG_PER_RAD])


def _session_start_s(measurement: Any) -> float:
    return measurement.session_start_ns() / NS_PER_S  # recordings.recording_format.session_start_ns


WINDOW_GAP_S = 1e-3
"""Where the NaN that ends a window's line sits after the window (s)."""
REPEATS_TIMELINE = "time"
"""The timeline of the repeats plots: the one the blueprint's time panel shows."""
_U_VIEWS = (("acl_cut", "U acl_cut (mm, deg)"), ("acl_cut_sd", "U SD acl_cut"),
            ("intact", "U intact (mm, deg)"), ("intact_sd", "U SD intact"))
_K_VIEWS = (("K_knee", "K_knee"), ("K_joint_acl_cut", "K_joint (acl_cut)"),
            ("K_joint_intact_predicted", "K_joint intact predicted"),
            ("K_joint_intact_measured", "K_joint intact measured"))


def _heatmap_path(kind: str, name: str) -> str:
    return f"identify/heatmaps/{kind}/{name}"


def identify_blueprint() -> Any:
    """Time series with windows beside U/K heat maps, the repeats and the warnings; every plot
    opens on the whole session."""
    import rerun.blueprint as rrb

    from kneerig.viz import series_view

    def image(path: str, title: str) -> Any:
        return rrb.Spatial2DView(origin="/" + path, name=title)

    u_views = [image(_heatmap_path("U", n), t) for n, t in _U_VIEWS]
    k_views = [image(_heatmap_path("K", n), t) for n, t in _K_VIEWS]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                series_view("/identify/series/translation_mm", "q: translation (mm)"),
                series_view("/identify/series/rotation_deg", "q: rotation (deg)"),
                series_view("/identify/series/force_N", "force (N)"),
                rrb.Tabs(
                    series_view("/identify/repeats/translation_mm",
                                "repeats per load: translation (mm)"),
                    series_view("/identify/repeats/rotation_deg", "repeats per load: rotation (deg)"),
                ),
                rrb.TextLogView(origin="/identify/warnings", name="warnings and windows"),
                row_shares=[2, 2, 2, 3, 2],
            ),
            rrb.Vertical(rrb.Tabs(*u_views), rrb.Tabs(*k_views)),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="time"),
        collapse_panels=False,
    )


def _log_heatmap(rec: Any, path: str, fig: Any) -> None:
    import rerun as rr

    from kneerig.figures import png_bytes

    rec.log(path, rr.EncodedImage(contents=png_bytes(fig), media_type="image/png"), static=True)


def history_q_f(m: Any) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """The measurement's block-mean history as ``(t_s (n,), q (n, 6), f (n, 6))``: seconds from
    the session start, q (mm, rad) and f calibrated with each series' ``T_eq`` (the values the
    reduction works with); ``(None, None, None)`` without a history.

    A block belongs to the last series whose first baseline started before it (blocks before
    the first series: the first series).
    """
    from reduction.calibration import compute_q_f

    t_h = m.history_t_s
    if not (t_h.size and m.series):
        return None, None, None
    firsts = sorted((min(seg.baseline_s[0] for seg in sm.segments), name)
                    for name, sm in m.series.items() if sm.segments)
    if not firsts:
        return None, None, None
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
    return t_h - _session_start_s(m), q_plot, f_plot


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
    from kneerig import viz

    m = result.measurement
    t0 = _session_start_s(m)
    source = getattr(result, "input_path", "")
    label = f"identification {viz.recording_label(source)}" if source else "identification"
    with viz.open_stream(path, blueprint=identify_blueprint(), name=label) as rec:
        _log_series(rec, m, times_s=times_s, q=q, f=f)
        _log_windows(rec, m, t0)
        for name, s in m.series.items():
            _log_displacements(rec, name, s, t0)
        _log_stiffness(rec, result)
        if result.warnings:
            viz.send_text_log(rec, "identify/warnings", np.zeros(len(result.warnings)),
                              list(result.warnings), levels=["WARN"] * len(result.warnings))


def _log_series(rec: Any, m: Any, *, times_s: np.ndarray | None, q: np.ndarray | None,
                f: np.ndarray | None) -> None:
    """q (and f) over the session: the full-rate series given, else the block-mean history
    calibrated with each series' T_eq."""
    from kneerig import viz

    if times_s is not None and q is not None:
        t_plot = np.asarray(times_s, dtype=float)
        q_plot = np.asarray(q, dtype=float)
        f_plot = np.asarray(f, dtype=float) if f is not None else None
    else:
        t_plot, q_plot, f_plot = history_q_f(m)
    if t_plot is None:
        return
    viz.send_scalars(rec, "identify/series/translation_mm", t_plot, q_plot[:, :3],
                     names=["ux (mm)", "uy (mm)", "uz (mm)"])
    viz.send_scalars(rec, "identify/series/rotation_deg", t_plot, q_plot[:, 3:] * DEG_PER_RAD,
                     names=["thx (deg)", "thy (deg)", "thz (deg)"])
    if f_plot is not None:
        viz.send_scalars(rec, "identify/series/force_N", t_plot, f_plot[:, :3],
                         names=["fx (N)", "fy (N)", "fz (N)"])


def _log_windows(rec: Any, m: Any, t0: float) -> None:
    """The baseline and read windows of every load and repeat, and a line on each."""
    from kneerig import viz

    texts, t_text = [], []
    lines: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    for seg in m.segments:
        for kind, (a, b) in (("baseline", seg.baseline_s), ("read", seg.window_s)):
            level = 0.0
            if seg.dq is not None and kind == "read":
                level = float(seg.dq[0])
            lines.setdefault((seg.series, kind), []).append((a - t0, b - t0, level))
        msg = (f"{seg.series} {_LOADS[seg.load_index]} repeat {seg.repeat + 1} ({seg.source}): "
               f"baseline {seg.baseline_s[0] - t0:.2f}-{seg.baseline_s[1] - t0:.2f} s, read "
               f"{seg.window_s[0] - t0:.2f}-{seg.window_s[1] - t0:.2f} s")
        if seg.dq is not None:
            msg += "; dq = " + ", ".join(f"{v:.4g}" for v in seg.dq * _SCALE) + " (mm, deg)"
        if not seg.usable:
            msg += f"; dropped: {seg.note}"
        texts.append(msg)
        t_text.append(seg.t_applied_s - t0)
    for (series, kind), spans in lines.items():
        spans.sort()
        t_w = np.array([[a, b, b + WINDOW_GAP_S] for a, b, _ in spans]).reshape(-1)
        v_w = np.array([[v, v, np.nan] for _, _, v in spans]).reshape(-1)
        viz.send_scalars(rec, f"identify/series/translation_mm/windows/{series}/{kind}", t_w,
                         v_w, names=[f"{kind} windows, {series}"],
                         colors=[(60, 140, 220, 255) if kind == "baseline" else (230, 120, 30, 255)])
    if texts:
        viz.send_text_log(rec, "identify/warnings", np.array(t_text), texts,
                          levels=["INFO" if s.usable else "WARN" for s in m.segments])


def _log_displacements(rec: Any, name: str, s: Any, t0: float) -> None:
    """One series' U and its repeat SD (tensors and heat maps), and every repeat's increment
    beside the mean on the repeats' timeline."""
    import rerun as rr

    from kneerig import figures, viz

    U = s.U * _SCALE[:, None]
    U_sd = np.nan_to_num(s.U_sd * _SCALE[:, None])
    rec.log(f"identify/U/{name}", rr.Tensor(U, dim_names=["dof", "load"]), static=True)
    rec.log(f"identify/U_sd/{name}", rr.Tensor(U_sd, dim_names=["dof", "load"]), static=True)
    _log_heatmap(rec, _heatmap_path("U", name),
                 figures.displacement_figure(U, title=f"U {name}: mean increment per load"))
    _log_heatmap(rec, _heatmap_path("U", f"{name}_sd"),
                 figures.displacement_figure(U_sd, title=f"U {name}: repeat SD"))
    segs = [seg for seg in s.segments if seg.dq is not None]
    if not segs:
        return
    t_read = np.array([0.5 * (seg.window_s[0] + seg.window_s[1]) - t0 for seg in segs])
    order = np.argsort(t_read, kind="stable")
    segs = [segs[k] for k in order]
    t_read = t_read[order]
    dq = np.array([seg.dq * _SCALE for seg in segs])
    for group, cols, unit in (("translation_mm", slice(0, 3), "mm"),
                              ("rotation_deg", slice(3, 6), "deg")):
        dofs = _DOFS[cols]
        viz.send_scalars(rec, f"identify/repeats/{group}/{name}", t_read, dq[:, cols],
                         names=[f"{name} {d} repeat ({unit})" for d in dofs],
                         timeline=REPEATS_TIMELINE, points=True)
        loads = sorted({seg.load_index for seg in segs})
        t_mean = np.array([t_read[[seg.load_index == j for seg in segs]].mean() for j in loads])
        path = f"identify/repeats/{group}/mean/{name}"
        rec.log(path, rr.SeriesPoints(names=[f"{name} {d} mean ({unit})" for d in dofs],
                                      markers=["cross"] * 3, marker_sizes=[7.0] * 3),
                static=True)
        viz.send_scalars(rec, path, t_mean, U[cols][:, loads].T, timeline=REPEATS_TIMELINE,
                         style=False)


def _log_stiffness(rec: Any, result: Any) -> None:
    """The stiffness matrices (tensors, and heat maps of the ones the views show)."""
    import rerun as rr

    from kneerig import figures

    mats = {"K_joint_acl_cut": result.K_joint_acl_cut, "K_knee": result.K_knee,
            "K_joint_intact_predicted": result.K_joint_intact_predicted,
            "K_layer": result.K_layer, "K_acl": result.K_acl}
    if result.K_joint_intact_measured is not None:
        mats["K_joint_intact_measured"] = result.K_joint_intact_measured
    views = dict(_K_VIEWS)
    for key, K in mats.items():
        rec.log(f"identify/K/{key}", rr.Tensor(np.asarray(K, dtype=float), dim_names=["f", "q"]),
                static=True)
        if key in views:
            _log_heatmap(rec, _heatmap_path("K", key),
                         figures.stiffness_figure(K, title=f"{views[key]}"))


__all__ = ["save_identification", "identify_blueprint", "history_q_f", "REPEATS_TIMELINE",
           "WINDOW_GAP_S"]
