"""Recordings written by ``kneerig import simvitro``, read back: their trials and their laxity.

:func:`read_simvitro_recording` turns the recording back into
:class:`recordings.simvitro.SimVitroTrial` records (layout: ``recordings/SIMVITRO.md``);
:func:`laxity_recording` is their laxity (what ``kneerig laxity`` and ``kneerig identify`` on
such a recording compute), and :func:`format_laxity_report` the text both commands print.
"""

from __future__ import annotations

import os
from typing import Any


def trial_start_ns(trial_doc: dict[str, Any]) -> int:
    """Where an imported trial starts, int ns (its document in ``session.simvitro.trials``; a
    trial's start, not the session's: that is :func:`recordings.recording_format.session_start_ns`)."""
    return int(trial_doc["start_ns"])


def read_simvitro_recording(path: str | os.PathLike[str], *,
                            skipped: list[str] | None = None) -> list[Any]:
    """The trials of an imported recording, as :class:`recordings.simvitro.SimVitroTrial`.

    Parameters
    ----------
    skipped : list, optional
        If given, a trial whose samples are not all in the file (a cut-off or recovered
        recording) is left out and its name appended here; otherwise it is an error.

    Raises
    ------
    RecordingError
        Not a recording written by ``kneerig import simvitro``, inconsistent, or no trial left.
    """
    import numpy as np

    from recordings.simvitro import Convention
    from kneerig.errors import RecordingError

    doc, t_jcs, jcs7, loads = _read_streams(path)
    convention = Convention.from_dict(doc.get("convention"), source=f"{path} session.simvitro")
    trials = []
    docs = list(doc.get("trials", []))
    starts = [trial_start_ns(td) for td in docs] + [np.iinfo(np.int64).max]
    used = 0
    try:  # a damaged (still valid JSON) session document: wrong types, keys, sample ranges
        for k, td in enumerate(docs):
            n = int(td["n_samples"])
            i = int(np.searchsorted(t_jcs, starts[k]))
            found = int(np.searchsorted(t_jcs, starts[k + 1])) - i
            if found != n or i >= t_jcs.size or t_jcs[i] != starts[k]:
                if skipped is None:
                    raise RecordingError(f"{path}: trial {td.get('name')!r} has {found} of its {n} samples "
                                         "(a damaged recording? see `kneerig check`)")
                skipped.append(str(td.get("name")))
                continue
            used += n
            trials.append(_trial(td, slice(i, i + n), t_jcs, jcs7, loads, convention))
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as error:
        raise RecordingError(f"{path}: damaged session.simvitro trial metadata "
                             f"({type(error).__name__}: {str(error)[:120]}); see `kneerig check`") from None
    if used != t_jcs.size and skipped is None:
        raise RecordingError(f"{path}: {t_jcs.size - used} samples belong to no trial")
    if not trials:
        raise RecordingError(f"{path}: no complete trial")
    return trials


def _read_streams(path: str | os.PathLike[str]) -> tuple[dict[str, Any], Any, Any, Any]:
    """The import's session document and its two sample-aligned streams: times (ns), the JCS
    block (absolute JCS + flexion angle, 7 columns) and the loads (6, or 12 with the commanded)."""
    import numpy as np

    from recordings import recording_format as rf
    from recordings.simvitro_import import DEVICE_JCS, DEVICE_LOADS, IMPORT_FORMAT
    from recordings.reader import RecordingReader
    from kneerig.errors import RecordingError

    reader = RecordingReader(path)
    times: dict[str, list[Any]] = {rf.TOPIC_ISL: [], rf.TOPIC_LOADCELL: []}
    values: dict[str, list[Any]] = {rf.TOPIC_ISL: [], rf.TOPIC_LOADCELL: []}
    doc: Any = None

    def check_session() -> Any:
        session = reader.metadata.get(rf.METADATA_SESSION) or {}
        d = session.get("simvitro") if isinstance(session, dict) else None
        if not isinstance(d, dict) or d.get("format") != IMPORT_FORMAT:
            raise RecordingError(f"{path}: not a recording written by `kneerig import simvitro` "
                                 f"(no session.simvitro of format {IMPORT_FORMAT!r})")
        return d

    for item in reader:
        if doc is None and rf.METADATA_SESSION in reader.metadata:
            doc = check_session()  # the session record comes first: refuse other files early
        if isinstance(item, tuple) and item[0] in times:
            times[item[0]].append(item[1].times_ns())
            values[item[0]].append(item[1].volts)
    if doc is None:
        doc = check_session()
    devices = {t: reader.channels[t].device for t in times if t in reader.channels}
    if not devices or not times[rf.TOPIC_ISL]:
        raise RecordingError(f"{path}: no samples (a damaged or cut-off recording? see `kneerig check` "
                             "and `kneerig recover`)")
    if devices != {rf.TOPIC_ISL: DEVICE_JCS, rf.TOPIC_LOADCELL: DEVICE_LOADS}:
        raise RecordingError(f"{path}: sample channels are {devices}, expected the simVITRO devices")
    t_jcs = np.concatenate(times[rf.TOPIC_ISL])
    t_load = np.concatenate(times[rf.TOPIC_LOADCELL])
    jcs7 = np.concatenate(values[rf.TOPIC_ISL])
    loads = np.concatenate(values[rf.TOPIC_LOADCELL])
    m = min(t_jcs.size, t_load.size)  # a cut-off file may end between the blocks of one sequence
    t_jcs, t_load, jcs7, loads = t_jcs[:m], t_load[:m], jcs7[:m], loads[:m]
    if not np.array_equal(t_jcs, t_load):
        raise RecordingError(f"{path}: the JCS and load streams are not sample-aligned "
                             f"({t_jcs.size} vs {t_load.size} samples)")
    if jcs7.shape[1] != 7 or loads.shape[1] not in (6, 12):
        raise RecordingError(f"{path}: unexpected column counts {jcs7.shape[1]} and {loads.shape[1]}")
    return doc, t_jcs, jcs7, loads


def _trial(td: dict[str, Any], sl: slice, t_jcs: Any, jcs7: Any, loads: Any,
           convention: Any) -> Any:
    """The trial of document ``td`` from its samples ``sl`` of the streams."""
    import numpy as np

    from recordings.simvitro import Hold, SimVitroTrial

    i = sl.start
    time_s = float(td["t_first_s"]) + (t_jcs[sl] - t_jcs[i]).astype(np.float64) / 1e9
    jcs = jcs7[sl, :6]
    offset = np.asarray(td["offset_mm_rad"], dtype=float)
    ld = loads[sl, :6]
    cmd = loads[sl, 6:] if (loads.shape[1] == 12 and td.get("commanded")) else None
    holds = tuple(Hold(index=int(h["index"]), i0=int(h["i0"]), i1=int(h["i1"]),
                       window_i0=int(h["window_i0"]), start_s=float(time_s[int(h["i0"])]),
                       end_s=float(time_s[int(h["i1"]) - 1]), source=str(h["source"]))
                  for h in td["holds"])
    return SimVitroTrial(
        name=str(td["name"]), side=str(td["side"]), time_s=time_s, jcs=jcs,
        offset=offset,
        offset_m_rad=np.asarray(td["offset_m_rad"], dtype=float), loads=ld, commanded=cmd,
        q_gen=convention.coordinates(jcs), f_gen=convention.forces(ld),
        f_gen_commanded=None if cmd is None else convention.forces(cmd),
        flexion_angle=jcs7[sl, 6], flexion_deg=float(td["flexion_deg"]), holds=holds,
        ramps=tuple((holds[k].end_s, holds[k + 1].start_s) for k in range(len(holds) - 1)),
        sources=dict(td["sources"]), convention=convention.document,
        warnings=list(td.get("warnings", [])), lag_ms=td.get("lag_ms"),
        lag_se_ms=td.get("lag_se_ms"), tdms_source=_tdms_source(td["sources"]),
        shift_ms=float(td.get("shift_ms", 0.0)))


def laxity_recording(path: str | os.PathLike[str], *, max_force_N: float | None = None,
                     max_moment_Nmm: float | None = None,
                     flexion_tolerance_deg: float | None = None) -> Any:
    """The laxity of an imported recording (``kneerig laxity REC`` as a function): the
    :class:`reduction.laxity.LaxityResult` of its complete trials (``.table`` the holds,
    ``.levels_frame()`` the levels table as a DataFrame, ``.to_dict()`` the ``--json``
    document). Options left None keep their defaults. A trial cut off in the file is left out,
    with a warning in the result's ``warnings`` naming it."""
    from reduction import laxity

    skipped: list[str] = []
    trials = read_simvitro_recording(path, skipped=skipped)
    options = {k: v for k, v in (("max_force_N", max_force_N), ("max_moment_Nmm", max_moment_Nmm),
                                 ("flexion_tolerance_deg", flexion_tolerance_deg)) if v is not None}
    result = laxity.identify_laxity(trials, **options)
    result.warnings[:0] = [f"trial {n!r} is incomplete in {path}; left out" for n in skipped]
    return result


def _tdms_source(sources: dict[str, str]) -> str:
    """The key of a trial's ``sources`` that is its TDMS file ("" if none is)."""
    return next((k for k in sources if str(k).lower().endswith(".tdms")), "")


def format_laxity_report(result: Any) -> str:
    """The text report of a :class:`reduction.laxity.LaxityResult` (``kneerig laxity``)."""
    import numpy as np

    lines = []
    for fs in result.flexion:
        lines.append(f"flexion {round(fs.flexion_deg, 1) + 0.0:.1f} deg: {fs.n_holds} holds in {fs.n_trials} trial(s), "
                     f"loaded {', '.join(fs.loaded_dofs)}"
                     + (" (constrained SPD fit)" if fs.constrained else ""))
        units = {"medial": "mm", "posterior": "mm", "superior": "mm", "valgus": "rad",
                 "internal_rotation": "rad"}
        lines.append("  K (N, mm, rad) +- SE:")
        for i, a in enumerate(fs.loaded_dofs):
            cells = "  ".join(f"{fs.K[i, j]:>11.4g} +- {fs.K_se[i, j]:<9.2g}" for j in range(len(fs.loaded_dofs)))
            lines.append(f"    {a:>17} [{units[a]}]  {cells}")
        for u, row in zip(fs.coupled_dofs, np.atleast_2d(fs.coupling)):
            lines.append(f"  coupled {u} per unit load: "
                         + ", ".join(f"{l}: {v:.4g}" for l, v in zip(fs.loaded_dofs, row)))
        lines += _levels_report(fs)
    for w in result.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


_ROTATIONS = ("valgus", "internal_rotation")
_SHORT = {"medial": "medial", "posterior": "posterior", "superior": "superior", "valgus": "valgus",
          "internal_rotation": "int_rot"}


def _load_text(dof: str, value: float) -> str:
    """A generalized load for the report: N, or N m for a moment (held internally in N mm)."""
    return f"{value / 1000.0:+.3g} N m" if dof in _ROTATIONS else f"{value:+.4g} N"


def _disp_text(dof: str, value: float | None) -> str:
    """A displacement for the report: mm, or degrees for a rotation (held internally in rad)."""
    from kneerig.conventions import to_deg

    if value is None:
        return "-"
    return f"{to_deg(value):.3f}" if dof in _ROTATIONS else f"{value:.3f}"


def _levels_report(fs: Any) -> list[str]:
    """The preload, levels table and total laxity of one angle, in mm and degrees."""
    from recordings.simvitro import LAXITY_DOFS

    lines = []
    if fs.preload:
        lines.append("  preload (held at rest; K is the tangent about it): "
                     + ", ".join(f"{d} {_load_text(d, v)}" for d, v in fs.preload.items()))
    if not fs.levels:
        return lines
    head = "".join(f"{_SHORT[d] + (' deg' if d in _ROTATIONS else ' mm'):>15}" for d in LAXITY_DOFS)
    lines.append("  levels: mean displacement from the neutral holds (SD over n holds)")
    lines.append(f"    {'loaded':>17} {'load':>11} {'n':>3}{head}")
    for e in fs.levels:
        cells = "".join(f"{_disp_text(d, e['displacement'][d]):>15}" for d in LAXITY_DOFS)
        lines.append(f"    {e['dof']:>17} {_load_text(e['dof'], e['load']):>11} {e['n_holds']:>3}{cells}")
        if e["n_holds"] > 1:
            sds = "".join(f"{'(' + _disp_text(d, e['displacement_sd'][d]) + ')':>15}" for d in LAXITY_DOFS)
            lines.append(f"    {'':>17} {'':>11} {'':>3}{sds}")
    if fs.total_laxity:
        lines.append("  total laxity (displacement at +load minus at -load):")
        for dof in dict.fromkeys(t["dof"] for t in fs.total_laxity):
            unit = "deg" if dof in _ROTATIONS else "mm"
            lines.append(f"    {dof:>17}: " + ", ".join(
                f"{_disp_text(dof, t['total'])} {unit} at {_load_text(dof, t['load']).lstrip('+')}"
                for t in fs.total_laxity if t["dof"] == dof))
    return lines


IDENTIFY_NOTE = "imported simVITRO recording: tangent stiffness per flexion angle (laxity)"
"""What ``kneerig identify`` says (stderr, and ``note`` in its JSON) on an imported recording."""


__all__ = ["read_simvitro_recording", "laxity_recording", "format_laxity_report", "trial_start_ns",
           "IDENTIFY_NOTE"]
