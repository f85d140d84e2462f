"""A recording as DataFrames: its events, each series' reference pose, q and f of every sample.

What :class:`kneerig.api.Recording` shows; the reduction's definitions are used, not restated:
the reference pose of a series is the pose at the mean potentiometer volts over the
``baseline_s`` before its first ``load_applied`` (the reduction's window,
:class:`reduction.windows.WindowSum`, over blocks paired by :class:`recordings.walker.BlockPairer`),
and q, f come from :func:`reduction.calibration.compute_q_f`. Every pass streams the file's
blocks (:class:`recordings.reader.RecordingReader`); a full-rate result is written into arrays
allocated once (:class:`recordings.reader.SampleBuffer`), so the peak memory is about the result's.

Times in every frame are float seconds from the session start. Repeats are numbered from 1, as
the paper counts (the file stores them from 0).

Arrays
------
``v_isl``, ``v_lc`` ``(n, 6)`` V of a block pair; ``q`` ``(n, 6)`` mm, rad and ``f`` ``(n, 6)``
N, N mm; a motion row ``(12,)`` = q (mm, deg), f. Reference volts ``v_eq`` ``(6,)`` V per series.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, DOF_REPORT_NAMES, NS_PER_S, WRENCH_NAMES, WRENCH_REPORT_NAMES
from kneerig.errors import BadInputError, RecordingError
from recordings import recording_format as rf
from recordings.reader import ReadReport, RecordingReader, SampleBuffer, sample_capacity
from recordings.walker import BlockPairer

BATCH_SAMPLES = 20_000
"""Samples calibrated at a time by :func:`motion_frame` (bounds its working memory)."""
RING_EXTRA_NS = 1_000_000_000
"""History (ns) kept beyond the baseline for a reference window that opens in the past."""
MOTION_COLUMNS: tuple[str, ...] = (*DOF_REPORT_NAMES, *WRENCH_REPORT_NAMES)
NOMINAL_COLUMNS: tuple[str, ...] = tuple(f"nominal_{n}" for n in WRENCH_REPORT_NAMES)


def damage_warnings(report: ReadReport, path: str) -> list[str]:
    """What a pass that stopped early or skipped undecodable content should say."""
    out = []
    skipped = report.bad_blocks + report.bad_events + report.bad_metadata + report.unknown_channel_messages
    if report.problem and report.finished:
        out.append(f"{path}: {report.problem}; read up to there")
    if skipped:
        out.append(f"{path}: {skipped} undecodable message(s) or record(s) skipped")
    return out


def warn_damage(report: ReadReport, path: str, *, stacklevel: int = 3) -> None:
    """:func:`damage_warnings` as Python warnings (a notebook sees them once per call)."""
    for text in damage_warnings(report, path):
        warnings.warn(text, stacklevel=stacklevel)


# --------------------------------------------------------------------------------------------
# the events pass: events, series starts and reference volts
# --------------------------------------------------------------------------------------------
@dataclass
class ReferenceScan:
    """What one pass over a recording found: events, series boundaries, reference volts."""

    events: list[rf.ProtocolEvent]
    report: ReadReport
    series_starts: list[tuple[int, str]]  # (t_ns, series) of each series_start, in file order
    v_eq: dict[str, np.ndarray]  # series -> (6,) mean potentiometer volts defining T_eq
    references: dict[str, str]  # series -> how its T_eq was found
    notes: list[str] = field(default_factory=list)


def scan_references(path: str, *, baseline_s: float) -> ReferenceScan:
    """One pass: the events and each series' reference volts (see the module docstring).

    A series without a usable load event is referred to the mean volts of its first
    ``baseline_s`` (a note says so).
    """
    from reduction.windows import RecentBlocks, WindowSum

    if not (isinstance(baseline_s, (int, float)) and not isinstance(baseline_s, bool)
            and math.isfinite(baseline_s) and baseline_s > 0):
        raise BadInputError(f"baseline_s must be a positive number of seconds, got {baseline_s!r}")
    base_ns = int(round(baseline_s * NS_PER_S))
    reader = RecordingReader(path, skip_undecodable=True)
    pairer = BlockPairer((rf.TOPIC_ISL, rf.TOPIC_LOADCELL))
    events: list[rf.ProtocolEvent] = []
    starts: list[tuple[int, str]] = []
    recent = RecentBlocks(keep_ns=base_ns + RING_EXTRA_NS)  # windows opened after their start
    first_load: dict[str, Any] = {}
    first_span: dict[str, Any] = {}

    for item in reader:
        if type(item) is tuple:
            pair = pairer.feed(*item)
            if pair is None:
                continue
            seq, b_isl, b_lc = pair
            if (b_isl.n_channels != 6 or b_lc.n_channels != 6 or b_isl.t0_ns != b_lc.t0_ns
                    or b_isl.n_samples != b_lc.n_samples):
                continue
            recent.add(seq, b_isl.t0_ns, b_isl.period_ns, b_isl.volts, b_lc.volts)
        elif isinstance(item, rf.ProtocolEvent):
            events.append(item)
            if item.kind == "series_start" and item.series:
                starts.append((item.t_ns, item.series))
                if item.series not in first_span:
                    first_span[item.series] = recent.open(WindowSum(item.t_ns, item.t_ns + base_ns))
            elif item.kind == "load_applied" and item.series and item.series not in first_load:
                first_load[item.series] = recent.open(WindowSum(item.t_ns - base_ns, item.t_ns))
    v_eq: dict[str, np.ndarray] = {}
    references: dict[str, str] = {}
    notes: list[str] = []
    for name in dict.fromkeys([s for _, s in starts] + list(first_load)):
        w = first_load.get(name)
        if w is not None and w.n:
            v_eq[name] = np.asarray(w.mean()[0], dtype=float)
            references[name] = (f"the pose at the mean potentiometer volts of the {baseline_s:g} s "
                                f"before its first load ({w.n} samples)")
            continue
        w = first_span.get(name)
        if w is not None and w.n:
            v_eq[name] = np.asarray(w.mean()[0], dtype=float)
            references[name] = (f"the pose at the mean potentiometer volts of its first "
                                f"{baseline_s:g} s ({w.n} samples): it has no load event")
            notes.append(f"series {name} has no usable load event; q is relative to "
                         + references[name].split(" (")[0])
    if reader.report.problem:
        notes.append(f"{path}: {reader.report.problem}; read up to there")
    return ReferenceScan(events=events, report=reader.report, series_starts=starts, v_eq=v_eq,
                         references=references, notes=notes)


def events_frame(events: list[rf.ProtocolEvent], *, start_ns: int) -> Any:
    """The protocol events as a DataFrame (see :attr:`kneerig.api.Recording.events`)."""
    import pandas as pd

    from kneerig.records import EVENT_KINDS

    nominal = np.full((len(events), 6), np.nan)
    for i, e in enumerate(events):
        if len(e.nominal_wrench) == 6:
            nominal[i] = e.nominal_wrench
    df = pd.DataFrame({
        "time_s": [(e.t_ns - start_ns) / NS_PER_S for e in events],
        "kind": pd.Categorical([e.kind for e in events], categories=list(EVENT_KINDS)),
        "series": [e.series or None for e in events],
        "load": [WRENCH_NAMES[e.load_index] if 0 <= e.load_index <= 5 else None for e in events],
        "repeat": pd.array([e.repeat + 1 if e.repeat >= 0 else None for e in events], dtype="Int64"),
        "status": [e.status or None for e in events],
    })
    for j, name in enumerate(NOMINAL_COLUMNS):
        df[name] = nominal[:, j]
    return df


def time_range(start_s: Any, stop_s: Any) -> tuple[float | None, float | None]:
    """``(start_s, stop_s)`` checked: each None or a finite number of seconds, the stop after
    the start. Refused in one line (:class:`kneerig.errors.BadInputError`)."""
    out = []
    for name, value in (("start_s", start_s), ("stop_s", stop_s)):
        if value is None:
            out.append(None)
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise BadInputError(f"{name} must be a number of seconds or None, got {value!r}")
        if not math.isfinite(float(value)):
            raise BadInputError(f"{name} must be finite, got {value!r}")
        out.append(float(value))
    if out[0] is not None and out[1] is not None and out[1] <= out[0]:
        raise BadInputError(f"stop_s ({out[1]:g}) must be after start_s ({out[0]:g})")
    return out[0], out[1]


# --------------------------------------------------------------------------------------------
# samples
# --------------------------------------------------------------------------------------------
def samples_frame(path: str, topic: str, info: Any, *, start_ns: int, start_s: float | None,
                  stop_s: float | None, dtype: Any) -> Any:
    """Raw voltages of ``topic`` over ``[start_s, stop_s)`` s as a DataFrame (``info``: the
    topic's :class:`recordings.reader.ChannelInfo`); see :meth:`kneerig.api.Recording.samples`."""
    import pandas as pd

    from recordings.reader import read_samples

    start_s, stop_s = time_range(start_s, stop_s)
    lo = None if start_s is None else start_ns + int(round(start_s * NS_PER_S))
    hi = None if stop_s is None else start_ns + int(round(stop_s * NS_PER_S))
    t_s, volts, report = read_samples(path, topic, start_ns=start_ns, lo_ns=lo, hi_ns=hi, dtype=dtype)
    warn_damage(report, path, stacklevel=4)
    width = volts.shape[1]
    names = list(info.channel_names)
    if len(names) != width:
        names = [f"{info.device or 'channel'}_{j + 1}" for j in range(width)]
    units = list(info.units) if len(info.units) == width else ["V"] * width
    df = pd.DataFrame(volts, columns=names, index=pd.Index(t_s, name="time_s", copy=False), copy=False)
    df.attrs["units"] = dict(zip(names, units))
    df.attrs["topic"] = topic
    return df


# --------------------------------------------------------------------------------------------
# motion
# --------------------------------------------------------------------------------------------
class _Bins:
    """Bin means of motion rows over ``[k/rate, (k+1)/rate)`` s, split at series changes; a bin
    that may go on into the next batch is carried."""

    def __init__(self, bin_ns: int) -> None:
        self.bin_ns = bin_ns
        self.t: list[np.ndarray] = []
        self.v: list[np.ndarray] = []
        self.k: list[np.ndarray] = []
        self.carry: list[Any] = []  # [key (k, bin), sums (13,), n]

    def emit_carry(self) -> None:
        if self.carry:
            (k, _), sums, n = self.carry
            self.t.append(np.array([sums[0] / n]))
            self.v.append(sums[None, 1:] / n)
            self.k.append(np.array([k]))
            self.carry = []

    def add(self, rel_ns: np.ndarray, rows: np.ndarray, k: np.ndarray, *, final: bool) -> None:
        """``rows`` ``(n, 13)``: time s, then a motion row."""
        b_id = rel_ns // self.bin_ns
        edges = np.flatnonzero((np.diff(b_id) != 0) | (np.diff(k) != 0)) + 1
        first = np.r_[0, edges]
        sums = np.add.reduceat(rows, first, axis=0)
        counts = np.diff(np.r_[first, rows.shape[0]]).astype(float)
        keys = list(zip(k[first].tolist(), b_id[first].tolist()))
        if self.carry:
            if self.carry[0] == keys[0]:
                sums[0] += self.carry[1]
                counts[0] += self.carry[2]
                self.carry = []
            else:
                self.emit_carry()
        last = len(keys) - 1
        m = last if not final else last + 1
        if m:
            self.t.append(sums[:m, 0] / counts[:m])
            self.v.append(sums[:m, 1:] / counts[:m, None])
            self.k.append(k[first[:m]])
        if not final:
            self.carry = [keys[last], sums[last].copy(), counts[last]]

    def arrays(self, dtype: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.emit_carry()
        t = np.concatenate(self.t) if self.t else np.empty(0)
        v = np.concatenate(self.v).astype(dtype, copy=False) if self.v else np.empty((0, 12), dtype=dtype)
        k = np.concatenate(self.k).astype(np.int8) if self.k else np.empty(0, dtype=np.int8)
        return t, v, k


def motion_frame(path: str, calibration_doc: dict[str, Any], scan: ReferenceScan, *, start_ns: int,
                 rate_hz: float | None = None, series: str | None = None, lo_s: float | None = None,
                 hi_s: float | None = None, dtype: Any = np.float64) -> Any:
    """q and f of every sample in ``[lo_s, hi_s)`` s (or their bin means at ``rate_hz``) as a
    DataFrame; see :meth:`kneerig.api.Recording.motion`. ``scan`` gives the reference poses."""
    import pandas as pd

    from reduction.calibration import Calibration

    bin_ns = _bin_ns(rate_hz)
    lo_s, hi_s = time_range(lo_s, hi_s)
    names = list(dict.fromkeys(s for _, s in scan.series_starts))
    if not names:
        raise RecordingError(f"{path}: no series_start events, so no series to refer q to")
    if series is not None and series not in names:
        raise BadInputError(f"series {series!r} is not in this recording; it has {', '.join(names)}")
    cal = Calibration.from_dict(calibration_doc, source="the recording")
    rows = _MotionRows(cal, _reference_poses(path, names, scan, cal), start_ns=start_ns,
                       bin_ns=bin_ns, dtype=dtype)
    bounds = np.array([t for t, _ in scan.series_starts], dtype=np.int64)
    code_of_start = np.array([names.index(s) for _, s in scan.series_starts], dtype=np.int8)
    want = -1 if series is None else names.index(series)
    lo, hi = _window_ns(scan, series, bounds, start_ns=start_ns, lo_s=lo_s, hi_s=hi_s)
    pairer = BlockPairer((rf.TOPIC_ISL, rf.TOPIC_LOADCELL))
    reader = RecordingReader(path, skip_undecodable=True)
    it = iter(reader)
    try:
        for item in it:
            if type(item) is not tuple:
                continue
            pair = pairer.feed(*item)
            if pair is None:
                continue
            _, b_isl, b_lc = pair
            if (b_isl.t0_ns != b_lc.t0_ns or b_isl.n_samples != b_lc.n_samples
                    or b_isl.n_channels != 6 or b_lc.n_channels != 6):
                continue
            if hi is not None and b_isl.t0_ns >= hi:
                break  # pairs come in time order
            t = b_isl.times_ns()
            kk = code_of_start[np.maximum(np.searchsorted(bounds, t, side="right") - 1, 0)]
            kept = _select(t, kk, b_isl.volts, b_lc.volts, want=want, lo=lo, hi=hi)
            if kept is None:
                continue
            if rows.buf is None and rows.bins is None:
                rows.buf = SampleBuffer(
                    sample_capacity(reader.summary_counts(), rf.TOPIC_ISL,
                                    block_samples=b_isl.n_samples,
                                    period_ns=max(1, b_isl.period_ns), lo_ns=lo, hi_ns=hi),
                    12, dtype=dtype, codes=True)
            rows.add(*kept)
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()
    rows.process(final=True)
    warn_damage(reader.report, path, stacklevel=4)
    t_all, v_all, k_all = rows.arrays()
    df = pd.DataFrame(v_all, columns=list(MOTION_COLUMNS), index=pd.Index(t_all, name="time_s", copy=False),
                      copy=False)
    df["series"] = pd.Categorical.from_codes(k_all, categories=names)
    used = names if want < 0 else [series]
    df.attrs["references"] = {n: scan.references[n] for n in used}
    df.attrs["rate_hz"] = rate_hz
    return df


def _bin_ns(rate_hz: Any) -> int | None:
    """The bin width (ns) of ``rate_hz`` bins; None for every sample."""
    if rate_hz is None:
        return None
    if not (isinstance(rate_hz, (int, float)) and not isinstance(rate_hz, bool)
            and math.isfinite(rate_hz) and rate_hz > 0):
        raise BadInputError(f"rate_hz must be a positive number, got {rate_hz!r}")
    return max(1, int(round(NS_PER_S / float(rate_hz))))


def _reference_poses(path: str, names: list[str], scan: ReferenceScan, cal: Any
                     ) -> list[np.ndarray]:
    """Each series' reference pose ``T_eq`` (4x4), from its reference volts."""
    from reduction.calibration import compute_femur_tibia

    T_eq = []
    for name in names:
        if name not in scan.v_eq:
            raise RecordingError(f"{path}: series {name} has no potentiometer samples to define its "
                                 "reference pose")
        T_eq.append(compute_femur_tibia(scan.v_eq[name][None, :], cal.isl)[0])
    return T_eq


def _window_ns(scan: ReferenceScan, series: str | None, bounds: np.ndarray, *, start_ns: int,
               lo_s: float | None, hi_s: float | None) -> tuple[int | None, int | None]:
    """``[lo, hi)`` in file ns; with ``series`` of one span, the span's end ends it too."""
    lo = None if lo_s is None else start_ns + int(round(lo_s * NS_PER_S))
    hi = None if hi_s is None else start_ns + int(round(hi_s * NS_PER_S))
    if series is not None:
        spans = [int(bounds[i + 1]) if i + 1 < len(bounds) else None
                 for i, (_, s) in enumerate(scan.series_starts) if s == series]
        if len(spans) == 1 and spans[0] is not None:
            hi = spans[0] if hi is None else min(hi, spans[0])
    return lo, hi


def _select(t: np.ndarray, kk: np.ndarray, v_isl: np.ndarray, v_lc: np.ndarray, *, want: int,
            lo: int | None, hi: int | None) -> tuple[np.ndarray, ...] | None:
    """A block's samples of series ``want`` (all if -1) within ``[lo, hi)``; None if none."""
    sel = None
    if want >= 0:
        sel = kk == want
    if lo is not None or hi is not None:
        inside = np.ones(t.shape, dtype=bool)
        if lo is not None:
            inside &= t >= lo
        if hi is not None:
            inside &= t < hi
        sel = inside if sel is None else sel & inside
    if sel is not None:
        if not sel.any():
            return None
        if not sel.all():
            return t[sel], kk[sel], v_isl[sel], v_lc[sel]
    return t, kk, v_isl, v_lc


class _MotionRows:
    """The rows of :func:`motion_frame`, a batch of blocks at a time: q (mm, deg) and f of every
    sample into a :class:`SampleBuffer`, or of their bin means (:class:`_Bins`)."""

    _SCALE = np.array([1.0, 1.0, 1.0, DEG_PER_RAD, DEG_PER_RAD, DEG_PER_RAD])

    def __init__(self, cal: Any, T_eq: list[np.ndarray], *, start_ns: int, bin_ns: int | None,
                 dtype: Any) -> None:
        self.cal, self.T_eq, self.start_ns, self.dtype = cal, T_eq, start_ns, dtype
        self.buf: SampleBuffer | None = None  # made at the first block (sized from the file)
        self.bins = None if bin_ns is None else _Bins(bin_ns)
        self.batch: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.batch_n = 0

    def add(self, t: np.ndarray, kk: np.ndarray, v_isl: np.ndarray, v_lc: np.ndarray) -> None:
        self.batch.append((t, v_isl, v_lc, kk))
        self.batch_n += t.shape[0]
        if self.batch_n >= BATCH_SAMPLES:
            self.process(final=False)

    def process(self, *, final: bool) -> None:
        """q and f of the batch, per series run (each run against its series' reference)."""
        from reduction.calibration import compute_q_f

        batch = self.batch
        if not batch:
            return
        t_ns, v_isl, v_lc, k = (np.concatenate([b[i] for b in batch]) if len(batch) > 1
                                else batch[0][i] for i in range(4))
        self.batch = []
        self.batch_n = 0
        rel = t_ns - np.int64(self.start_ns)
        cuts = np.flatnonzero(np.diff(k)) + 1
        runs = list(zip(np.r_[0, cuts], np.r_[cuts, k.shape[0]]))
        cal, T_eq, scale = self.cal, self.T_eq, self._SCALE
        if self.bins is None:
            buf = self.buf
            assert buf is not None
            sl = buf.reserve(t_ns.shape[0])
            np.divide(rel, NS_PER_S, out=buf.time_s[sl])
            out = buf.values[sl]
            for a, b in runs:
                q, f = compute_q_f(v_isl[a:b], v_lc[a:b], cal, T_eq[k[a]])
                np.multiply(q, scale, out=out[a:b, :6], casting="unsafe")
                out[a:b, 6:] = f
            buf.codes[sl] = k
            return
        rows = np.empty((t_ns.shape[0], 13))
        rows[:, 0] = rel / NS_PER_S
        for a, b in runs:
            q, f = compute_q_f(v_isl[a:b], v_lc[a:b], cal, T_eq[k[a]])
            rows[a:b, 1:7] = q * scale
            rows[a:b, 7:13] = f
        self.bins.add(rel, rows, k, final=final)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Times (s), the 12 values and the series codes of every row."""
        if self.bins is not None:
            return self.bins.arrays(self.dtype)
        if self.buf is not None:
            return self.buf.arrays()
        return (np.empty(0), np.empty((0, 12), dtype=self.dtype), np.empty(0, dtype=np.int8))


def jcs_frame(path: str, *, session: dict[str, Any], calibration: dict[str, Any], start_ns: int,
              scan: ReferenceScan | None, rate_hz: float | None = None, series: str | None = None) -> Any:
    """Grood-Suntay joint coordinates of every sample (or bin means at ``rate_hz``), with each
    series' equilibrium pose in ``attrs["equilibrium"]`` when ``scan`` is given (our recordings;
    None for an imported one); see :meth:`kneerig.api.Recording.jcs`."""
    from reduction.jcs_series import equilibrium_jcs, recording_jcs

    if rate_hz is not None and not (isinstance(rate_hz, (int, float)) and not isinstance(rate_hz, bool)
                                    and math.isfinite(rate_hz) and rate_hz > 0):
        raise BadInputError(f"rate_hz must be a positive number, got {rate_hz!r}")
    reader = RecordingReader(path, skip_undecodable=True)
    df = recording_jcs(reader, session=session, calibration=calibration, start_ns=start_ns,
                       rate_hz=rate_hz, series=series,
                       series_starts=[] if scan is None else scan.series_starts)
    warn_damage(reader.report, path, stacklevel=4)
    if scan is not None:
        df.attrs["equilibrium"] = equilibrium_jcs(scan.v_eq, calibration, side=df.attrs["side"])
    return df


def read_simulation_truth(path: str) -> dict[str, Any] | None:
    """The ``simulation_truth`` record of a simulated recording, or None (a real recording).

    The writer puts it beside the session and calibration records, before the channels, so the
    pass stops at the first sample block."""
    reader = RecordingReader(path, include_simulation_truth=True, skip_undecodable=True)
    it = iter(reader)
    try:
        for item in it:
            if rf.METADATA_SIMULATION_TRUTH in reader.metadata or type(item) is tuple:
                break
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()
    truth = reader.metadata.get(rf.METADATA_SIMULATION_TRUTH)
    return truth if isinstance(truth, dict) else None


def hold_span(events: list[rf.ProtocolEvent], *, series: str, load: str, repeat: int) -> tuple[int, int]:
    """``(t_applied_ns, t_removed_ns)`` of one hold; ``repeat`` from 1. Refused (one line) when
    the recording has no such hold or it was never removed."""
    if load not in WRENCH_NAMES:
        raise BadInputError(f"load must be one of {', '.join(WRENCH_NAMES)}, got {load!r}")
    if not (isinstance(repeat, (int, np.integer)) and not isinstance(repeat, bool) and repeat >= 1):
        raise BadInputError(f"repeat counts from 1; got {repeat!r}")
    j = WRENCH_NAMES.index(load)
    key = (series, j, int(repeat) - 1)
    applied = next((e.t_ns for e in events if e.kind == "load_applied"
                    and (e.series, e.load_index, e.repeat) == key), None)
    if applied is None:
        held = sorted({e.repeat + 1 for e in events if e.kind == "load_applied"
                       and (e.series, e.load_index) == key[:2]})
        have = f"repeats {', '.join(map(str, held))}" if held else "no such hold"
        raise BadInputError(f"no hold {series} {load} repeat {repeat} in this recording ({have})")
    removed = next((e.t_ns for e in events if e.kind == "load_removed" and e.t_ns >= applied
                    and (e.series, e.load_index, e.repeat) == key), None)
    if removed is None:
        raise RecordingError(f"hold {series} {load} repeat {repeat} has no load_removed event")
    return applied, removed


__all__ = ["ReferenceScan", "scan_references", "events_frame", "samples_frame", "motion_frame",
           "hold_span", "jcs_frame", "read_simulation_truth", "time_range", "damage_warnings", "warn_damage", "MOTION_COLUMNS", "NOMINAL_COLUMNS", "BATCH_SAMPLES"]
