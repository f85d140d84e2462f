"""The Python API: recordings as DataFrames, identification results, the model's functions.

Everything here is reachable as ``kneerig.<name>`` (``kneerig/__init__.py`` loads this module on
first use). Only the standard library is imported at module level; numpy, pandas, mcap and the
stages are imported by the functions that need them, so ``import kneerig`` stays light.

Times in every DataFrame are float seconds from the session start (``session["start_ns"]``).
q and f carry their units in their names (``kneerig.conventions.DOF_REPORT_NAMES``,
``WRENCH_REPORT_NAMES``): ``ux_mm uy_mm uz_mm thx_deg thy_deg thz_deg`` and
``fx_N fy_N fz_N mx_Nmm my_Nmm mz_Nmm`` (the wrench at the tibial origin, in the axes of the
series' equilibrium frame, ``recordings/README.md``). Matrices (``K_knee``, ...) are numpy
``(6, 6)`` arrays in N, mm, rad, as the model takes them.

Every pass over a recording streams its blocks with :class:`recordings.reader.RecordingReader`
(bounded memory for any file length); only the rows asked for are kept.

Arrays
------
Working batches: ``v_isl``, ``v_lc`` ``(n, 6)`` V; ``q`` ``(n, 6)`` mm, rad and ``f`` ``(n, 6)``
N, N mm from :func:`reduction.calibration.compute_q_f`; rows of ``(n, 13)`` = time, q (mm, deg),
f. Reference volts ``v_eq`` ``(6,)`` V per series; ``T_eq`` ``(4, 4)`` mm.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any

_BATCH_SAMPLES = 20_000
"""Samples calibrated per batch by :meth:`Recording.motion` (bounds its working memory)."""
_RING_EXTRA_NS = 1_000_000_000
"""Extra history (ns) kept beyond the baseline for a reference window that opens in the past."""


def _identify_default(name: str) -> Any:
    """The default of one :class:`reduction.options.IdentifyOptions` field (the one definition)."""
    from kneerig.options import default_of
    from reduction.options import IdentifyOptions

    return default_of(IdentifyOptions, name)


# --------------------------------------------------------------------------------------------
# recordings
# --------------------------------------------------------------------------------------------
@dataclass
class _Window:
    """Running sum of ISL volts over the samples with ``t_start_ns <= t < t_end_ns``."""

    t_start_ns: int
    t_end_ns: int
    total: Any = None  # (6,) V
    n: int = 0
    last_seq: int = -1

    def feed(self, seq: int, t0_ns: int, period_ns: int, volts: Any) -> None:
        if seq <= self.last_seq:
            return
        i0 = max(0, -((t0_ns - self.t_start_ns) // period_ns))  # ceil
        i1 = min(volts.shape[0], -((t0_ns - self.t_end_ns) // period_ns))
        if i1 <= i0:
            return
        self.last_seq = seq
        part = volts[i0:i1].sum(axis=0)
        self.total = part if self.total is None else self.total + part
        self.n += i1 - i0

    def mean(self) -> Any:
        return None if self.n == 0 else self.total / self.n


@dataclass
class _Scan:
    """What one pass over a recording found: events, series boundaries, reference volts."""

    events: list[Any]
    report: Any
    series_starts: list[tuple[int, str]]  # (t_ns, series) of each series_start, in file order
    v_eq: dict[str, Any]  # series -> (6,) mean potentiometer volts defining T_eq
    references: dict[str, str]  # series -> how its T_eq was found
    notes: list[str] = field(default_factory=list)


class Recording:
    """One kneerig recording (``.mcap``), read lazily; see :func:`open_recording`.

    Attributes
    ----------
    path : str
    session, calibration : dict
        The recording's ``session`` and ``calibration`` metadata records.
    channels : dict
        ``{topic: recordings.reader.ChannelInfo}``.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from recordings.reader import read_header

        self.path = os.fspath(path)
        self._header = read_header(self.path)
        self._scans: dict[int, _Scan] = {}

    # ---------------------------------------------------------------- header
    @property
    def session(self) -> dict[str, Any]:
        return self._header.session

    @property
    def calibration(self) -> dict[str, Any]:
        return self._header.calibration

    @property
    def channels(self) -> dict[str, Any]:
        return self._header.channels

    @property
    def start_ns(self) -> int:
        """Session start, int ns since the epoch (the zero of every ``time_s``)."""
        from kneerig.errors import RecordingError

        try:
            return self._header.session_start_ns
        except (KeyError, TypeError, ValueError):
            raise RecordingError(f"{self.path}: the session record has no start_ns") from None

    @property
    def report(self) -> Any:
        """The reader's account of the last full pass (:class:`recordings.reader.ReadReport`)."""
        return self._scan().report

    def __repr__(self) -> str:
        s = self.session
        proto = s.get("protocol") or {}
        planned = proto.get("duration_s")
        parts = [f"specimen {s.get('specimen_id', '?')}", f"{s.get('knee_side', '?')} knee",
                 f"{s.get('sample_rate_Hz', 0):g} Hz"]
        if planned is not None:
            parts.append(f"{float(planned) / 60:.1f} min planned")
        if proto.get("series"):
            parts.append("series " + ", ".join(proto["series"]))
        return f"<kneerig Recording {self.path!r}: " + "; ".join(parts) + ">"

    def _repr_html_(self) -> str:
        import html

        s = self.session
        rows = "".join(f"<tr><th style='text-align:left'>{html.escape(str(k))}</th>"
                       f"<td style='text-align:left'>{html.escape(str(s.get(k)))}</td></tr>"
                       for k in ("specimen_id", "knee_side", "date", "sample_rate_Hz", "operator",
                                 "software_version") if k in s)
        topics = ", ".join(html.escape(t) for t in self.channels)
        return (f"<b>kneerig Recording</b> <code>{html.escape(self.path)}</code>"
                f"<table>{rows}<tr><th style='text-align:left'>topics</th>"
                f"<td style='text-align:left'>{topics}</td></tr></table>")

    # ---------------------------------------------------------------- the events pass
    def _reader(self) -> Any:
        from recordings.reader import RecordingReader

        return RecordingReader(self.path, skip_undecodable=True)

    def _warn_if_damaged(self, reader: Any) -> None:
        """A Python warning when a pass stopped early or skipped undecodable content."""
        import warnings

        rep = reader.report
        skipped = rep.bad_blocks + rep.bad_events + rep.bad_metadata + rep.unknown_channel_messages
        if rep.problem and rep.finished:
            warnings.warn(f"{self.path}: {rep.problem}; read up to there", stacklevel=3)
        if skipped:
            warnings.warn(f"{self.path}: {skipped} undecodable message(s) or record(s) skipped",
                          stacklevel=3)

    def _scan(self, baseline_s: float | None = None) -> _Scan:
        """One pass: events, series starts, and each series' reference volts (cached)."""
        import numpy as np
        from collections import deque

        from recordings import recording_format as rf
        from kneerig.conventions import NS_PER_S

        if baseline_s is None:
            baseline_s = _identify_default("baseline_s")
        if not (isinstance(baseline_s, (int, float)) and math.isfinite(baseline_s) and baseline_s > 0):
            from kneerig.errors import BadInputError

            raise BadInputError(f"baseline must be a positive number of seconds, got {baseline_s!r}")
        base_ns = int(round(baseline_s * NS_PER_S))
        if base_ns in self._scans:
            return self._scans[base_ns]
        reader = self._reader()
        events: list[Any] = []
        starts: list[tuple[int, str]] = []
        ring: deque[tuple[int, int, int, Any]] = deque()
        open_windows: list[_Window] = []
        first_load: dict[str, _Window] = {}
        first_span: dict[str, _Window] = {}

        def register(window: _Window) -> None:
            for seq, t0, period, volts in ring:
                window.feed(seq, t0, period, volts)
            open_windows.append(window)

        for item in reader:
            if type(item) is tuple:
                topic, block = item
                if topic != rf.TOPIC_ISL or block.n_channels != 6:
                    continue
                t0, period, volts = block.t0_ns, block.period_ns, block.volts
                end = t0 + period * block.n_samples
                ring.append((block.sequence, t0, period, volts))
                while ring and ring[0][1] + ring[0][2] * ring[0][3].shape[0] < end - base_ns - _RING_EXTRA_NS:
                    ring.popleft()
                if open_windows:
                    for w in open_windows:
                        w.feed(block.sequence, t0, period, volts)
                    open_windows[:] = [w for w in open_windows if end < w.t_end_ns]
            elif isinstance(item, rf.ProtocolEvent):
                events.append(item)
                if item.kind == "series_start" and item.series:
                    starts.append((item.t_ns, item.series))
                    if item.series not in first_span:
                        first_span[item.series] = _Window(item.t_ns, item.t_ns + base_ns)
                        register(first_span[item.series])
                elif item.kind == "load_applied" and item.series and item.series not in first_load:
                    first_load[item.series] = _Window(item.t_ns - base_ns, item.t_ns)
                    register(first_load[item.series])
        v_eq: dict[str, Any] = {}
        references: dict[str, str] = {}
        notes: list[str] = []
        for name in dict.fromkeys([s for _, s in starts] + list(first_load)):
            w = first_load.get(name)
            if w is not None and w.n:
                v_eq[name] = w.mean()
                references[name] = (f"the pose at the mean potentiometer volts of the {baseline_s:g} s "
                                    f"before its first load ({w.n} samples)")
                continue
            w = first_span.get(name)
            if w is not None and w.n:
                v_eq[name] = w.mean()
                references[name] = (f"the pose at the mean potentiometer volts of its first "
                                    f"{baseline_s:g} s ({w.n} samples): it has no load event")
                notes.append(f"series {name} has no usable load event; q is relative to "
                             + references[name].split(" (")[0])
        if reader.report.problem:
            notes.append(f"{self.path}: {reader.report.problem}; read up to there")
        self._warn_if_damaged(reader)
        scan = _Scan(events=events, report=reader.report, series_starts=starts,
                     v_eq={k: np.asarray(v, dtype=float) for k, v in v_eq.items()},
                     references=references, notes=notes)
        self._scans[base_ns] = scan
        return scan

    @property
    def notes(self) -> list[str]:
        """What the last pass found worth saying (damage, a series without loads)."""
        return list(self._scan().notes)

    @property
    def events(self) -> Any:
        """The protocol events as a DataFrame: ``time_s, kind, series, load, repeat``.

        ``series`` and ``load`` (``fx`` .. ``mz``) are missing (NaN) and ``repeat`` (0-based,
        nullable ``Int64``) is ``<NA>`` on events that have none (``-1`` in the file). Event times may lie
        one sample period after the last sample (``series_end``, ``session_end``).
        """
        import pandas as pd

        from kneerig.conventions import NS_PER_S, WRENCH_NAMES

        start = self.start_ns
        evs = self._scan().events
        return pd.DataFrame({
            "time_s": [(e.t_ns - start) / NS_PER_S for e in evs],
            "kind": [e.kind for e in evs],
            "series": [e.series or None for e in evs],
            "load": [WRENCH_NAMES[e.load_index] if 0 <= e.load_index <= 5 else None for e in evs],
            "repeat": pd.array([e.repeat if e.repeat >= 0 else None for e in evs], dtype="Int64"),
        })

    # ---------------------------------------------------------------- samples
    def _topic(self, topic: str) -> str:
        from kneerig.errors import BadInputError

        for t, info in self.channels.items():
            if topic in (t, info.device) and t != "/protocol/events":
                return t
        choices = [f"{t} ({i.device})" for t, i in self.channels.items() if t != "/protocol/events"]
        raise BadInputError(f"unknown sample topic {topic!r}; choose from {', '.join(choices)}")

    def samples(self, topic: str, start_s: float | None = None, stop_s: float | None = None) -> Any:
        """Raw voltages of one sample topic over ``[start_s, stop_s)`` as a DataFrame.

        Parameters
        ----------
        topic : str
            ``/isl/potentiometers`` or ``/loadcell/bridges``, or their device names ``isl``,
            ``load_cell``.
        start_s, stop_s : float, optional
            Half-open range in seconds from the session start (default: the whole recording).

        Returns
        -------
        pandas.DataFrame
            Index ``time_s`` (s from the session start); one column per channel, named from the
            channel metadata (``pot_1`` ..., ``bridge_1`` ...), in volts
            (``df.attrs["units"]`` maps each column to its unit).
        """
        import numpy as np
        import pandas as pd

        from kneerig.conventions import NS_PER_S

        topic = self._topic(topic)
        start = self.start_ns
        lo = None if start_s is None else start + int(round(float(start_s) * NS_PER_S))
        hi = None if stop_s is None else start + int(round(float(stop_s) * NS_PER_S))
        times, volts = [], []
        reader = self._reader()
        it = iter(reader)
        try:
            for item in it:
                if type(item) is not tuple or item[0] != topic:
                    continue
                block = item[1]
                if hi is not None and block.t0_ns >= hi:
                    break  # blocks of a topic are in time order
                t = block.times_ns()
                keep = np.ones(t.shape, dtype=bool)
                if lo is not None:
                    keep &= t >= lo
                if hi is not None:
                    keep &= t < hi
                if keep.any():
                    times.append(t[keep] - np.int64(start))
                    volts.append(block.volts[keep])
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
        self._warn_if_damaged(reader)
        info = self.channels[topic]
        names = list(info.channel_names)
        width = volts[0].shape[1] if volts else len(names) or 6
        if len(names) != width:
            names = [f"{info.device or 'channel'}_{j + 1}" for j in range(width)]
        units = list(info.units) if len(info.units) == width else ["V"] * width
        rel = np.concatenate(times) if times else np.empty(0, dtype=np.int64)
        data = np.concatenate(volts) if volts else np.empty((0, width))
        df = pd.DataFrame(data, columns=names,
                          index=pd.Index(rel.astype(np.float64) / NS_PER_S, name="time_s"))
        df.attrs["units"] = dict(zip(names, units))
        df.attrs["topic"] = topic
        return df

    # ---------------------------------------------------------------- motion
    def motion(self, rate_hz: float | None = None, series: str | None = None, *,
               baseline_s: float | None = None) -> Any:
        """q and f of every sample (or their bin means at ``rate_hz``) as a DataFrame.

        q is relative to each series' equilibrium ``T_eq`` -- the pose at the mean potentiometer
        volts over the ``baseline_s`` before the series' first ``load_applied`` (as the
        reduction defines it) -- and f is the load-cell wrench at the tibial origin in the
        equilibrium axes, both from :func:`reduction.calibration.compute_q_f`. A sample belongs
        to the series of the last ``series_start`` at or before it (samples before the first one:
        the first series).

        Parameters
        ----------
        rate_hz : float, optional
            Bin means: the session timeline is cut into bins ``[k/rate, (k+1)/rate)`` s (also
            split at a ``series_start``) and each bin with samples gives one row, at the mean
            time of its samples, holding the means of q and f over its samples. ``None``: every
            sample.
        series : str, optional
            ``intact`` or ``acl_cut``: only that series' samples.
        baseline_s : float, optional
            Length of the reference baseline (default: the reduction's, ``IdentifyOptions``).

        Returns
        -------
        pandas.DataFrame
            Index ``time_s``; columns ``ux_mm uy_mm uz_mm thx_deg thy_deg thz_deg fx_N fy_N fz_N
            mx_Nmm my_Nmm mz_Nmm`` and ``series``.
        """
        import numpy as np
        import pandas as pd

        from recordings import recording_format as rf
        from kneerig.conventions import DEG_PER_RAD, DOF_REPORT_NAMES, NS_PER_S, WRENCH_REPORT_NAMES
        from kneerig.errors import BadInputError, RecordingError
        from reduction.calibration import Calibration, compute_femur_tibia, compute_q_f

        bin_ns: int | None = None
        if rate_hz is not None:
            if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
                raise BadInputError(f"rate_hz must be a positive number, got {rate_hz!r}")
            bin_ns = max(1, int(round(NS_PER_S / float(rate_hz))))
        scan = self._scan(baseline_s)
        names = [s for _, s in scan.series_starts]
        if not names:
            raise RecordingError(f"{self.path}: no series_start events, so no series to refer q to")
        if series is not None and series not in names:
            raise BadInputError(f"series {series!r} is not in this recording; it has {', '.join(dict.fromkeys(names))}")
        cal = Calibration.from_dict(self.calibration, source="the recording")
        T_eq = {}
        for name in dict.fromkeys(names):
            if name not in scan.v_eq:
                raise RecordingError(f"{self.path}: series {name} has no potentiometer samples to "
                                     "define its reference pose")
            T_eq[name] = compute_femur_tibia(scan.v_eq[name][None, :], cal.isl)[0]
        bounds = np.array([t for t, _ in scan.series_starts], dtype=np.int64)
        start = self.start_ns
        scale = np.array([1.0, 1.0, 1.0, DEG_PER_RAD, DEG_PER_RAD, DEG_PER_RAD])
        out_t: list[Any] = []
        out_v: list[Any] = []
        out_k: list[Any] = []
        carry: list[Any] = []  # [key (k, bin), sums (13,), n] of a bin that may go on
        batch: list[tuple[Any, Any, Any, Any]] = []
        batch_n = 0

        def emit_carry() -> None:
            if carry:
                (k, _), sums, n = carry
                out_t.append(np.array([sums[0] / n]))
                out_v.append(sums[None, 1:] / n)
                out_k.append(np.array([k]))
                carry.clear()

        def process(final: bool) -> None:
            nonlocal batch_n
            if not batch:
                if final:
                    emit_carry()
                return
            t_ns = np.concatenate([b[0] for b in batch])
            v_isl = np.concatenate([b[1] for b in batch])
            v_lc = np.concatenate([b[2] for b in batch])
            k = np.concatenate([b[3] for b in batch])
            batch.clear()
            batch_n = 0
            rows = np.empty((t_ns.shape[0], 13))
            rows[:, 0] = (t_ns - np.int64(start)).astype(np.float64) / NS_PER_S
            cuts = np.flatnonzero(np.diff(k)) + 1
            for a, b in zip(np.r_[0, cuts], np.r_[cuts, k.shape[0]]):
                q, f = compute_q_f(v_isl[a:b], v_lc[a:b], cal, T_eq[names[k[a]]])
                rows[a:b, 1:7] = q * scale
                rows[a:b, 7:13] = f
            if bin_ns is None:
                out_t.append(rows[:, 0])
                out_v.append(rows[:, 1:])
                out_k.append(k)
                return
            b_id = (t_ns - np.int64(start)) // bin_ns
            edges = np.flatnonzero((np.diff(b_id) != 0) | (np.diff(k) != 0)) + 1
            first = np.r_[0, edges]
            sums = np.add.reduceat(rows, first, axis=0)
            counts = np.diff(np.r_[first, rows.shape[0]]).astype(float)
            keys = list(zip(k[first].tolist(), b_id[first].tolist()))
            if carry:
                if carry[0] == keys[0]:
                    sums[0] += carry[1]
                    counts[0] += carry[2]
                    carry.clear()
                else:
                    emit_carry()
            last = len(keys) - 1
            m = last if not final else last + 1
            if m:
                out_t.append(sums[:m, 0] / counts[:m])
                out_v.append(sums[:m, 1:] / counts[:m, None])
                out_k.append(k[first[:m]])
            if not final:
                carry[:] = [keys[last], sums[last].copy(), counts[last]]

        pending: dict[int, dict[str, Any]] = {}
        reader = self._reader()
        for item in reader:
            if type(item) is not tuple:
                continue
            topic, block = item
            if topic not in rf.SAMPLE_TOPICS:
                continue
            slot = pending.setdefault(block.sequence, {})
            slot[topic] = block
            if len(slot) < 2:
                if len(pending) > 64:
                    del pending[min(pending)]
                continue
            del pending[block.sequence]
            b_isl, b_lc = slot[rf.TOPIC_ISL], slot[rf.TOPIC_LOADCELL]
            if (b_isl.t0_ns != b_lc.t0_ns or b_isl.n_samples != b_lc.n_samples
                    or b_isl.n_channels != 6 or b_lc.n_channels != 6):
                continue
            t = b_isl.times_ns()
            kk = np.maximum(np.searchsorted(bounds, t, side="right") - 1, 0)
            v_isl, v_lc = b_isl.volts, b_lc.volts
            if series is not None:
                sel = np.array([names[x] == series for x in range(len(names))])[kk]
                if not sel.any():
                    continue
                t, kk, v_isl, v_lc = t[sel], kk[sel], v_isl[sel], v_lc[sel]
            batch.append((t, v_isl, v_lc, kk))
            batch_n += t.shape[0]
            if batch_n >= _BATCH_SAMPLES:
                process(final=False)
        process(final=True)
        self._warn_if_damaged(reader)
        cols = list(DOF_REPORT_NAMES) + list(WRENCH_REPORT_NAMES)
        t_all = np.concatenate(out_t) if out_t else np.empty(0)
        v_all = np.concatenate(out_v) if out_v else np.empty((0, 12))
        k_all = np.concatenate(out_k).astype(int) if out_k else np.empty(0, dtype=int)
        df = pd.DataFrame(v_all, columns=cols, index=pd.Index(t_all, name="time_s"))
        df["series"] = np.array(names, dtype=object)[k_all] if k_all.size else np.empty(0, dtype=object)
        df.attrs["references"] = {n: scan.references[n] for n in T_eq}
        df.attrs["rate_hz"] = rate_hz
        return df

    def jcs(self, rate_hz: float | None = None, series: str | None = None) -> Any:
        """Grood–Suntay joint coordinates of every sample (or bin means at ``rate_hz``).

        Absolute: the tibia relative to the femur (:mod:`kneerig.jcs`; a left knee mirrored),
        from the calibrated pose of our recordings or as imported (``kneerig import simvitro``).
        :meth:`motion`'s small-angle q stays the internal form.

        Parameters
        ----------
        rate_hz : float, optional
            Bin means over ``[k/rate, (k+1)/rate)`` s; None: every sample.
        series : str, optional
            Only this series (an imported recording: this trial).

        Returns
        -------
        pandas.DataFrame
            Index ``time_s``; columns ``medial_mm posterior_mm superior_mm flexion_deg
            valgus_deg internal_rotation_deg`` and ``series``. ``attrs["equilibrium"]``
            (our recordings): each series' ``T_eq`` in the same columns.
        """
        from kneerig.errors import BadInputError
        from reduction.jcs_series import equilibrium_jcs, is_imported_session, recording_jcs

        if rate_hz is not None and not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz)
                                        and rate_hz > 0):
            raise BadInputError(f"rate_hz must be a positive number, got {rate_hz!r}")
        imported = is_imported_session(self.session)
        scan = None if imported else self._scan()
        reader = self._reader()
        df = recording_jcs(reader, session=self.session, calibration=self.calibration,
                           start_ns=self.start_ns, rate_hz=rate_hz, series=series,
                           series_starts=[] if scan is None else scan.series_starts)
        self._warn_if_damaged(reader)
        if scan is not None:
            df.attrs["equilibrium"] = equilibrium_jcs(scan.v_eq, self.calibration,
                                                      side=df.attrs["side"])
        return df


def open_recording(path: str | os.PathLike[str]) -> Recording:
    """Open a kneerig recording (reads only its start; the data are streamed on demand).

    Examples
    --------
    >>> rec = open_recording("recordings/loch1992_reference.mcap")  # doctest: +SKIP
    >>> rec.motion(rate_hz=1, series="acl_cut")  # doctest: +SKIP
    """
    return Recording(path)


# --------------------------------------------------------------------------------------------
# identification
# --------------------------------------------------------------------------------------------
class IdentifyResult:
    """An identification (:func:`identify`): matrices, measured U and F, warnings, the document.

    Attributes
    ----------
    K_knee, K_joint_acl_cut, K_layer, K_acl : numpy.ndarray, shape (6, 6)
        N, mm, rad blocks.
    U : dict of pandas.DataFrame
        ``{series: U}``, measured repeat means; rows ``ux_mm .. thz_deg``, columns the loads
        ``fx .. mz`` (as the paper prints U).
    F : dict of pandas.Series
        ``{series: measured diagonal loads}``, index ``fx_N .. mz_Nmm``.
    warnings : list of str
    identification : reduction.identify.Identification
        Everything the reduction computed.
    """

    def __init__(self, identification: Any) -> None:
        self.identification = identification
        self._doc: dict[str, Any] | None = None

    @property
    def method(self) -> str:
        return self.identification.options.method

    @property
    def options(self) -> Any:
        return self.identification.options

    @property
    def K_knee(self) -> Any:
        return self.identification.K_knee

    @property
    def K_joint_acl_cut(self) -> Any:
        return self.identification.K_joint_acl_cut

    @property
    def K_layer(self) -> Any:
        return self.identification.K_layer

    @property
    def K_acl(self) -> Any:
        return self.identification.K_acl

    @property
    def warnings(self) -> list[str]:
        return list(self.identification.warnings)

    @property
    def U(self) -> dict[str, Any]:
        import pandas as pd

        from kneerig.conventions import DOF_REPORT_NAMES, WRENCH_NAMES
        from reduction.stiffness import to_report_units

        return {name: pd.DataFrame(to_report_units(s.U), index=list(DOF_REPORT_NAMES),
                                   columns=list(WRENCH_NAMES))
                for name, s in self.identification.measurement.series.items()}

    @property
    def F(self) -> dict[str, Any]:
        import pandas as pd

        from kneerig.conventions import WRENCH_REPORT_NAMES

        return {name: pd.Series(s.F_diag, index=list(WRENCH_REPORT_NAMES), name=name)
                for name, s in self.identification.measurement.series.items()}

    def to_dict(self) -> dict[str, Any]:
        """The result document: exactly what ``kneerig identify --json`` prints (a copy)."""
        from reduction.identify import result_to_dict

        if self._doc is None:
            self._doc = result_to_dict(self.identification)
        return copy.deepcopy(self._doc)

    def save(self, path: str | os.PathLike[str], *, force: bool = False) -> str:
        """Write :meth:`to_dict` as JSON, as ``identify --out`` does (loadable by the model).

        Written to a temporary file beside ``path`` and renamed, so an existing file is never
        half overwritten. Refuses an existing ``path`` unless ``force``.

        Returns
        -------
        str
            The path written.
        """
        from kneerig.errors import BadInputError, OutputExistsError

        p = os.fspath(path)
        if os.path.exists(p) and not force:
            raise OutputExistsError(f"{p!r} exists; give force=True to overwrite")
        if not os.path.isdir(os.path.dirname(os.path.abspath(p))):
            raise BadInputError(f"{p!r}: directory does not exist")
        doc = self.to_dict()
        tmp = f"{p}.tmp{os.getpid()}"
        try:
            with open(tmp, "w") as fh:
                json.dump(doc, fh, indent=1)
                fh.write("\n")
            os.replace(tmp, p)
        except OSError as error:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise BadInputError(f"{p!r}: cannot write ({error.strerror or error})") from None
        return p

    def frames(self) -> Any:
        """One row per series/load/repeat: where it was read and what was measured.

        Columns: ``series, load, repeat, source, usable, creeping, t_applied_s, t_removed_s,
        baseline_start_s, baseline_stop_s, window_start_s, window_stop_s`` (s from the session
        start; windows half-open), the increments ``ux_mm .. thz_deg``, ``fx_N .. mz_Nmm`` and
        ``note``. Unusable repeats have NaN increments and say why in ``note``.
        """
        import numpy as np
        import pandas as pd

        from kneerig.conventions import DOF_REPORT_NAMES, WRENCH_REPORT_NAMES

        rows = []
        for r in self.identification.measurement.segment_table():  # times: s from the session start
            row = {k: r[k] for k in ("series", "load", "repeat", "source", "usable", "creeping")}
            row["t_applied_s"] = r["t_applied_s"]
            row["t_removed_s"] = np.nan if r["t_removed_s"] is None else r["t_removed_s"]
            row["baseline_start_s"], row["baseline_stop_s"] = r["baseline_s"]
            row["window_start_s"], row["window_stop_s"] = r["window_s"]
            dq = r.get("dq_mm_deg") or [np.nan] * 6
            df = r.get("df_N_Nmm") or [np.nan] * 6
            row.update(zip(DOF_REPORT_NAMES, dq))
            row.update(zip(WRENCH_REPORT_NAMES, df))
            row["note"] = r["note"]
            rows.append(row)
        return pd.DataFrame(rows)

    def knee(self) -> Any:
        """The identified knee as a :class:`knee_model.knee.Knee` (what ``--stiffness`` loads)."""
        from knee_model.knee import knee_from_dict

        return knee_from_dict(self.to_dict(), source=f"identification of {self.identification.input_path}")

    def _diag(self, K: Any) -> str:
        d = [float(x) for x in K.diagonal()]
        return ("[" + ", ".join(f"{x:.4g}" for x in d[:3]) + "] N/mm, ["
                + ", ".join(f"{x:.4g}" for x in d[3:]) + "] N mm/rad")

    def __repr__(self) -> str:
        n = len(self.identification.warnings)
        return (f"<kneerig IdentifyResult: method {self.method}, {self.identification.input_path!r}\n"
                f" K_knee diagonal: {self._diag(self.K_knee)}\n"
                f" K_joint(acl_cut) diagonal: {self._diag(self.K_joint_acl_cut)}\n"
                f" {n} warning{'s' if n != 1 else ''} (.warnings); .to_dict(), .save(path), .frames()>")

    def _repr_html_(self) -> str:
        import html

        from kneerig.conventions import DOF_NAMES

        head = "".join(f"<th>{n}</th>" for n in DOF_NAMES)
        body = "".join("<tr><th>" + n + "</th>" + "".join(f"<td>{x:.4g}</td>" for x in row) + "</tr>"
                       for n, row in zip(DOF_NAMES, self.K_knee.tolist()))
        warns = "".join(f"<li>{html.escape(w)}</li>" for w in self.identification.warnings[:10])
        more = len(self.identification.warnings) - 10
        if more > 0:
            warns += f"<li>... {more} more (.warnings)</li>"
        return (f"<b>kneerig IdentifyResult</b> (method {html.escape(self.method)}, "
                f"<code>{html.escape(str(self.identification.input_path))}</code>)"
                f"<br>K_knee (N, mm, rad):<table><tr><th></th>{head}</tr>{body}</table>"
                f"{len(self.identification.warnings)} warning(s)<ul>{warns}</ul>")


def identify(recording: Any, method: str | None = None, **options: Any) -> IdentifyResult:
    """Identify the knee stiffness from a recording (``kneerig identify`` as a function).

    Parameters
    ----------
    recording : str, os.PathLike or Recording
    method : str, optional
        ``paper`` or ``lsq`` (default: ``IdentifyOptions``' default, the paper's method).
    **options
        Any other field of :class:`reduction.identify.IdentifyOptions` (``window_s``,
        ``baseline_s``, ``threshold_mm``, ``threshold_deg``, ``assume_diagonal_mm``,
        ``assume_diagonal_deg``, ``creep_mm_per_s``, ``creep_deg_per_s``, ``calibration_file``,
        ``geometry_file``, ``validate_crcs``); omitted ones keep their defaults.
        ``calibration`` (a path) is ``calibration_file``: a whole calibration document, or an
        ISL calibration file of ``kneerig calibrate`` (checked against the recording's linkage).

    Returns
    -------
    IdentifyResult
    """
    from kneerig.errors import BadInputError
    from reduction.identify import identify_recording

    path = recording.path if isinstance(recording, Recording) else os.fspath(recording)
    if "calibration" in options:  # the ISL calibration's keyword
        if "calibration_file" in options:
            raise BadInputError("identify(): give calibration or calibration_file, not both")
        cal = options.pop("calibration")
        options["calibration_file"] = None if cal is None else os.fspath(cal)
    try:
        return IdentifyResult(identify_recording(path, options=_identify_options(method, options)))
    except BadInputError as error:  # the code serves the CLI too: name the keyword, not the flag
        text = str(error)
        for flag, keyword in _IDENTIFY_KEYWORDS.items():
            text = re.sub(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", keyword, text)
        error.args = (text,)
        raise


def calibrate_isl(session: str | os.PathLike[str], *, parameters: list[str] | None = None,
                  out: str | os.PathLike[str] | None = None, force: bool = False) -> dict[str, Any]:
    """``kneerig calibrate`` as a function: the ISL calibration document of a calibration session.

    Parameters
    ----------
    session : str or os.PathLike
        A calibration session (``kneerig simulate-calibration``).
    parameters : list of str, optional
        Candidate parameters in priority order (default: all 48; names in
        ``recordings/CALIBRATION.md``).
    out : str or os.PathLike, optional
        Also write the file there (``identify(..., calibration=out)`` takes it); an existing file
        only with ``force``.

    Returns
    -------
    dict
        The ``kneerig.isl_calibration.v1`` document (estimates, SEs, what was left out and why,
        pose errors, resolution, accuracy).
    """
    from acquisition.isl_calibration_file import dumps
    from kneerig.outputs import OutputTransaction
    from reduction.isl_calibration import calibrate_session, calibration_document

    with OutputTransaction(inputs=[("session", session)], force=force) as tx:
        if out is not None:
            tx.path("out", out)
        doc = calibration_document(*calibrate_session(os.fspath(session), parameters=parameters))
        if out is not None:
            tx.write_text("out", out, dumps(doc))
    return doc


# identify's flags -> identify()'s keywords (the options' messages name the flags)
_IDENTIFY_KEYWORDS = {
    "--method": "method", "--window-s": "window_s", "--baseline-s": "baseline_s",
    "--threshold-mm": "threshold_mm", "--threshold-deg": "threshold_deg",
    "--assume-diagonal-mm": "assume_diagonal_mm", "--assume-diagonal-deg": "assume_diagonal_deg",
    "--creep-mm-per-s": "creep_mm_per_s", "--creep-deg-per-s": "creep_deg_per_s",
    "--calibration": "calibration_file", "--geometry": "geometry_file",
    "--no-validate-crcs": "validate_crcs=False",
}


def _identify_options(method: str | None, options: dict[str, Any]) -> Any:
    """:class:`reduction.identify.IdentifyOptions` from keyword options (as :func:`identify`)."""
    from kneerig.errors import BadInputError
    from reduction.options import IdentifyOptions

    names = [f.name for f in dataclasses.fields(IdentifyOptions)]
    unknown = sorted(set(options) - set(names)) + (["method"] if "method" in options else [])
    if unknown:
        raise BadInputError(f"identify(): unknown option(s) {', '.join(unknown)}; "
                            f"options: {', '.join(n for n in names if n != 'method')}")
    if method is not None:
        options["method"] = method
    if "window_s" in options:
        try:
            options["window_s"] = tuple(float(x) for x in options["window_s"])
        except (TypeError, ValueError):
            raise BadInputError(f"window_s must be two numbers, got {options['window_s']!r}") from None
    return IdentifyOptions(**options)


# --------------------------------------------------------------------------------------------
# studies: catalog, batch identification, study tables
# --------------------------------------------------------------------------------------------
def catalog(*paths: str | os.PathLike[str], sha256: bool = True, check: bool = False) -> Any:
    """The catalog of every ``*.mcap`` under ``paths`` as a DataFrame (``kneerig catalog``;
    columns :data:`recordings.catalog.COLUMNS`; summary and metadata records only unless
    ``check``)."""
    from recordings.catalog import catalog as _catalog
    from recordings.catalog import catalog_frame

    return catalog_frame(_catalog(paths, sha256=sha256, check=check))


def batch_identify(inputs: Any, out: str | os.PathLike[str], *, executor: str = "processes",
                   workers: int | None = None, scheduler: str | None = None,
                   progress: bool = False, method: str | None = None, **options: Any) -> dict[str, Any]:
    """``kneerig batch identify`` as a function: ``{"computed", "cached", "failed", "results"}``.

    ``inputs``: a path or a list of catalogs, directories and recordings; ``method`` and
    ``**options`` as :func:`identify`; see :func:`reduction.batch.batch_identify`.
    """
    from reduction.batch import batch_identify as _batch

    items = [os.fspath(inputs)] if isinstance(inputs, (str, os.PathLike)) else [os.fspath(i) for i in inputs]
    return _batch(items, out, options=_identify_options(method, options), executor=executor,
                  workers=workers, scheduler=scheduler, progress=progress).to_dict()


def study_recordings(directory: str | os.PathLike[str]) -> Any:
    """Every identified term of every recording of a batch directory (tidy DataFrame:
    ``stem, specimen, side, condition, flexion_deg, method, series, term, value``)."""
    from reduction.study import load_study

    return load_study(directory)[0]


def study_summary(directory: str | os.PathLike[str], *, by: Any = ("series", "flexion")) -> Any:
    """Mean, SD and t-based 95% CI of every term per group, across specimens (``kneerig study``)."""
    from reduction.study import study_tables

    return study_tables(directory, by=by).summary


def study_paired(directory: str | os.PathLike[str], *, by: Any = ("series", "flexion"),
                 pair: Any = ("intact", "acl_cut")) -> Any:
    """Statistics of the per-specimen differences ``pair[0] - pair[1]`` of every term."""
    from reduction.study import study_tables

    return study_tables(directory, by=by, pair=pair).paired


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------
def load_knee(path: str | os.PathLike[str] | None = None) -> Any:
    """A :class:`knee_model.knee.Knee` from JSON (``None``: the paper's knee); see
    :func:`knee_model.knee.load_knee`."""
    from knee_model.knee import load_knee as _load_knee

    return _load_knee(path)


def _as_knee(knee: Any) -> Any:
    from knee_model.knee import Knee

    if isinstance(knee, Knee):
        return knee
    if isinstance(knee, IdentifyResult):
        return knee.knee()
    return load_knee(knee)


def predict(knee: Any, f: Any, *, slack_mm: float | None = None) -> Any:
    """The model's response to load increment(s) ``f`` (``(6,)`` or ``(n, 6)``, N and N mm).

    ``knee`` is a Knee, an :class:`IdentifyResult`, a JSON path, or ``None`` (the paper's knee).
    Returns :class:`knee_model.predict.Predictions` (``q`` in mm, rad; ``.case(i)`` in mm, deg).
    """
    from knee_model.predict import predict as _predict

    return _predict(_as_knee(knee), f, slack_mm=slack_mm)


def cases(knee: Any = None) -> list[Any]:
    """The five Table 1 cases for ``knee`` (as :func:`predict`); see :func:`knee_model.cases.table1_cases`."""
    from knee_model.cases import table1_cases

    return table1_cases(_as_knee(knee))


def sweep(knee: Any, parameter: str, values: Any, f: Any, *, slack_mm: float | None = None) -> Any:
    """A one-parameter sweep as a DataFrame; see :func:`knee_model.sweep.sweep`."""
    from knee_model.sweep import sweep as _sweep

    return _sweep(_as_knee(knee), parameter, values, f, slack_mm=slack_mm)


def generalized_force(**kwargs: Any) -> Any:
    """eq 6: a force at a tibial point plus a moment -> f at the tibial origin; see
    :func:`knee_model.predict.generalized_force`."""
    from knee_model.predict import generalized_force as _generalized_force

    return _generalized_force(**kwargs)


__all__ = ["Recording", "open_recording", "IdentifyResult", "identify", "calibrate_isl", "load_knee", "predict",
           "cases", "sweep", "generalized_force"]
__all__ += ["catalog", "batch_identify", "study_recordings", "study_summary", "study_paired"]
