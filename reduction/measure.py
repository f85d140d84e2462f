"""Read, segment and measure a recording in one streaming pass with bounded memory.

One pass over the file in file order, through :class:`recordings.reader.RecordingReader`
(CRCs validated; ``skip_undecodable=True``: undecodable blocks/events are skipped and counted;
a chunk failing its CRC, not decompressing or not parsing is skipped whole by the record walker,
reported, and becomes an unsound ``damaged`` span; the rest of the file is still read):

* every sample block is fed to :class:`recordings.check.UnsoundTracker`, which records the
  unsound spans (sequence gaps, saturated runs at the ADC rails, NaN/Inf) as blocks stream by;
  :func:`reduction.soundness.select_sound` decides, before the series are measured (once),
  which repeats' baseline or read window touches one; those are excluded (no second pass);
* ISL and load-cell blocks are paired by ``sequence`` (:class:`recordings.walker.BlockPairer`,
  bounded); each pair's block-mean volts are appended
  to a compact history (12 doubles + time per 0.5 s block: ~7 MB for 10 hours);
* a short ring buffer of recent full blocks serves the baseline just before a ``load_applied``
  event; the read window after it is accumulated as blocks arrive (exact sample ranges, sums of
  volts plus per-block pieces), so no full samples are kept beyond those windows;
* events are collected (a few hundred at most).

Segmentation comes from the protocol events; if they are missing or damaged, the load steps are
detected from the load-cell block means (block resolution) and a warning says so.

Measurement: volts are averaged first and calibrated after (forward kinematics of the mean volts
is exact for constant signals and differs from the mean of per-sample poses only at second order
in the noise). ``T_eq`` of a series is the pose of the mean volts over the baseline before the
series' first load. Increment = read-window mean - baseline mean, in q and f.

Arrays
------
history ``t_s`` (n_blocks,) block mid times, s; ``v_isl``/``v_lc`` (n_blocks, 6) block-mean volts.
``dq``/``df`` (6,) increments (mm, rad / N, N mm) in the series' equilibrium frame.
``pieces_q``/``pieces_f`` (n_pieces, 6): per-block means inside the read window; ``pieces_t``
(n_pieces,) s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recordings import recording_format as rf
from recordings.check import DEFAULT_MIN_RUN, UnsoundSpan, UnsoundTracker
from recordings.reader import ReadReport, RecordingReader
from recordings.walker import BlockPairer, SequenceTracker
from kneerig.conventions import DEG_PER_RAD, DOF_NAMES, NS_PER_S, WRENCH_NAMES, to_rad
from kneerig.errors import BadInputError, DamagedRecordingError, OptionError, RecordingError

from reduction.calibration import Calibration, compute_femur_tibia, compute_loadcell_wrench, compute_q_f
from reduction.options import MeasureOptions  # noqa: F401  (re-exported: defined once there)
from reduction.windows import RecentBlocks, WindowSum, column_sums

LOAD_NAMES = WRENCH_NAMES


# --------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------
@dataclass(slots=True)
class Segment:
    """One load/repeat of one series: where it is and what was measured.

    Attributes
    ----------
    series : str
        ``intact`` or ``acl_cut``.
    load_index : int
        0..5 = fx, fy, fz, mx, my, mz.
    repeat : int
        0-based repeat.
    t_applied_s : float
        When the load was applied (s since the epoch; :meth:`to_row` gives session seconds).
    source : str
        ``events`` or ``detected``.
    baseline_s, window_s : (float, float)
        Absolute intervals (s).
    t_removed_s : float or None
    nominal_wrench : tuple of float
        From the event (empty if detected).
    dq, df : numpy.ndarray or None, shape (6,)
        Increments (mm, rad / N, N mm).
    slope : numpy.ndarray or None, shape (6,)
        Fitted q slope over the read window (mm/s, rad/s).
    creeping : bool
    usable : bool
        False if the baseline or window is incomplete (e.g. truncated file).
    note : str
    """

    series: str
    load_index: int
    repeat: int
    t_applied_s: float
    source: str
    baseline_s: tuple[float, float]
    window_s: tuple[float, float]
    t_removed_s: float | None = None
    nominal_wrench: tuple[float, ...] = ()
    dq: np.ndarray | None = None
    df: np.ndarray | None = None
    pieces_t: np.ndarray | None = None
    pieces_q: np.ndarray | None = None
    pieces_f: np.ndarray | None = None
    slope: np.ndarray | None = None
    creeping: bool = False
    usable: bool = False
    note: str = ""
    _base: WindowSum | None = None
    _win: WindowSum | None = None

    def __post_init__(self) -> None:
        if self.series not in rf.SERIES_NAMES:
            raise ValueError(f"unknown series {self.series!r}")
        if not 0 <= self.load_index <= 5:
            raise ValueError(f"load_index must be 0..5, got {self.load_index}")

    def to_row(self, *, start_ns: int) -> dict[str, Any]:
        """A JSON-ready row of the segment table (degrees labelled).

        Times are seconds from ``start_ns`` (the session start), to the microsecond.
        """
        start_s = start_ns / NS_PER_S

        def rel(t_s: float) -> float:
            return round(t_s - start_s, 6) + 0.0

        row: dict[str, Any] = {
            "series": self.series,
            "load": LOAD_NAMES[self.load_index],
            "load_index": self.load_index,
            "repeat": self.repeat,
            "source": self.source,
            "t_applied_s": rel(self.t_applied_s),
            "baseline_s": [rel(t) for t in self.baseline_s],
            "window_s": [rel(t) for t in self.window_s],
            "t_removed_s": None if self.t_removed_s is None else rel(self.t_removed_s),
            "usable": self.usable,
            "creeping": self.creeping,
            "note": self.note,
        }
        if self.dq is not None:
            scale = np.array([1, 1, 1, DEG_PER_RAD, DEG_PER_RAD, DEG_PER_RAD])
            row["dq_mm_deg"] = (self.dq * scale).tolist()
            row["df_N_Nmm"] = self.df.tolist()
            row["slope_mm_deg_per_s"] = (self.slope * scale).tolist()
        return row


@dataclass(slots=True)
class SeriesMeasurement:
    """Repeat-averaged U and F of one series (mm, rad; N, N mm).

    Attributes
    ----------
    series : str
    T_eq : numpy.ndarray, shape (4, 4)
    U : numpy.ndarray, shape (6, 6)
        Column j = mean dq of load j.
    U_sd : numpy.ndarray, shape (6, 6)
        Repeat SD of each entry (ddof 1; NaN for a single repeat).
    F_full : numpy.ndarray, shape (6, 6)
        Column j = mean measured wrench increment of load j.
    n_repeats : numpy.ndarray, shape (6,)
    segments : list of Segment
        The usable segments of this series.
    """

    series: str
    T_eq: np.ndarray
    U: np.ndarray
    U_sd: np.ndarray
    F_full: np.ndarray
    n_repeats: np.ndarray
    segments: list[Segment]

    @property
    def F_diag(self) -> np.ndarray:
        return np.diag(self.F_full).copy()

    def observations(self) -> tuple[np.ndarray, np.ndarray]:
        """Repeat-level ``(dq, df)``, each ``(n_repeats_total, 6)``."""
        dq = np.array([s.dq for s in self.segments])
        df = np.array([s.df for s in self.segments])
        return dq, df


@dataclass(slots=True)
class Measurement:
    """Everything measured from one recording.

    ``report`` is the reader's account of the pass (damage, skipped blocks, channels);
    ``unsound_spans`` the gaps, saturated and NaN/Inf spans found during it, in file order.
    """

    session: dict[str, Any] | None
    calibration: Calibration
    calibration_source: str
    report: ReadReport
    segments: list[Segment]
    series: dict[str, SeriesMeasurement]
    segmentation: str
    warnings: list[str]
    ended: str
    history_t_s: np.ndarray
    history_v_isl: np.ndarray
    history_v_lc: np.ndarray
    specimen_metadata: dict[str, Any] = field(default_factory=dict)
    unsound_spans: list[UnsoundSpan] = field(default_factory=list)
    exclusions: list[Any] = field(default_factory=list)  # reduction.soundness.Exclusion

    @property
    def truncated(self) -> bool:
        """The file is cut off (no footer, or it ends inside a record)."""
        return self.report.truncated

    @property
    def damaged(self) -> bool:
        """Damage was skipped (CRC mismatch, garbage, undecodable chunk): see ``report.damage``."""
        return bool(self.report.data_damage())

    def session_start_ns(self) -> int:
        """Session start (``session["start_ns"]``, else the first block's mid time), int ns."""
        return _session_start_ns(self.session, self.history_t_s)

    def segment_table(self) -> list[dict[str, Any]]:
        """Rows of the window/segment table (times in s from the session start)."""
        start_ns = self.session_start_ns()
        return [s.to_row(start_ns=start_ns) for s in self.segments]


def _session_start_ns(session: dict[str, Any] | None, history_t_s: np.ndarray) -> int:
    return rf.session_start_ns(session, int(history_t_s[0] * NS_PER_S) if history_t_s.size else 0)


# --------------------------------------------------------------------------------------------
# growing history buffer
# --------------------------------------------------------------------------------------------
class _History:
    """Append-only block means: ``t`` (n,) mid times in s, ``isl`` and ``lc`` (n, 6) volts;
    amortized growth, each array its own (the result's arrays are views, not copies)."""

    def __init__(self) -> None:
        self.t, self.isl, self.lc = np.empty(1024), np.empty((1024, 6)), np.empty((1024, 6))
        self._n = 0

    def reserve(self, rows: int) -> None:
        """Room for ``rows`` rows in all (a count from the recording's summary), before any."""
        if self._n == 0 and rows > self.t.shape[0]:
            self.t, self.isl, self.lc = np.empty(rows), np.empty((rows, 6)), np.empty((rows, 6))

    def next(self) -> int:
        """The index of the next row (the caller fills ``t``, ``isl`` and ``lc`` there)."""
        n = self._n
        if n == self.t.shape[0]:
            self.t, self.isl, self.lc = (np.concatenate([a, np.empty_like(a)])
                                         for a in (self.t, self.isl, self.lc))
        self._n = n + 1
        return n

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self._n
        return self.t[:n], self.isl[:n], self.lc[:n]


# --------------------------------------------------------------------------------------------
# the pass
# --------------------------------------------------------------------------------------------
def measure_recording(
    path: str | Path,
    *,
    options: MeasureOptions,
    calibration_override: Calibration | None = None,
    validate_crcs: bool = True,
    min_run: int = DEFAULT_MIN_RUN,
) -> Measurement:
    """One streaming pass: collect metadata and events, segment, and measure every load/repeat.

    The steps: :class:`_Pass` reads the file (blocks, pairs, events, metadata, damage);
    :func:`_refuse_unreadable` stops at what cannot be reduced; :func:`_pass_warnings` says what
    the pass met; :func:`_segments_of` takes the loads from the events or detects them;
    :func:`_drop_unsound` excludes the repeats that unsound spans touch; :func:`_measure_series`
    averages each series.

    Parameters
    ----------
    path : str or Path
        The recording.
    options : MeasureOptions
    calibration_override : Calibration, optional
        Used instead of the recording's ``calibration`` record.
    validate_crcs : bool
        Validate MCAP CRCs while reading (default; a chunk failing its CRC is skipped and
        becomes an unsound ``damaged`` span, like a gap).
    min_run : int
        Consecutive samples at an ADC rail that make a saturated span.

    Raises
    ------
    RecordingError
        Not an MCAP file, not a kneerig recording, no calibration, a missing sample channel,
        no samples.
    DamagedRecordingError
        The data-section CRC does not match although every chunk and index does: a record
        outside the chunks (e.g. the calibration metadata) is damaged and cannot be trusted.
    """
    reader = RecordingReader(path, validate_crcs=validate_crcs, skip_undecodable=True,
                             sha256=True)  # identify's provenance hash, in the same pass
    scan = _Pass(path, options=options, calibration_override=calibration_override, min_run=min_run)
    scan.read(reader)
    report = reader.report
    _refuse_unreadable(path, report, scan)
    calibration, calibration_source = _calibration_of(path, scan.calibration_doc, calibration_override)
    for topic, count in scan.n_blocks.items():
        if count == 0:
            raise RecordingError(f"recording {str(path)!r} has no {topic} sample blocks (missing channel)")
    t_hist, v_isl_hist, v_lc_hist = scan.history.arrays()
    if t_hist.size == 0:
        raise RecordingError(f"recording {str(path)!r} has no paired ISL/load-cell blocks")
    # every time a warning names is in s from the session start (start_ns, else the first block)
    start_ns = _session_start_ns(scan.session, t_hist)
    warnings = scan.named_warnings(start_ns) + _pass_warnings(report, scan, start_ns)
    segments, segmentation = _segments_of(path, scan, (t_hist, v_isl_hist, v_lc_hist),
                                          calibration=calibration, options=options,
                                          warnings=warnings)
    exclusions = _drop_unsound(segments, scan.spans, start_ns, warnings)
    series: dict[str, SeriesMeasurement] = {}
    for name in rf.SERIES_NAMES:
        segs = [s for s in segments if s.series == name and s.usable]
        if segs:
            series[name] = _measure_series(name, segs, calibration, options, warnings)
    for seg in segments:
        if not seg.usable and seg.note:
            warnings.append(f"{seg.series} {LOAD_NAMES[seg.load_index]} repeat {seg.repeat + 1}: {seg.note}")
    return Measurement(
        session=scan.session, calibration=calibration, calibration_source=calibration_source,
        report=report, segments=segments, series=series, segmentation=segmentation,
        warnings=warnings, ended=scan.ended, history_t_s=t_hist, history_v_isl=v_isl_hist,
        history_v_lc=v_lc_hist, specimen_metadata=scan.specimen_meta, unsound_spans=scan.spans,
        exclusions=exclusions,
    )


class _Pass:
    """The state of the one pass over a recording: what :meth:`read` found, item by item.

    Sample blocks go to the unsound tracker and the pairer; each pair to the block-mean history
    and to :class:`reduction.windows.RecentBlocks` (which feeds the baselines and read windows);
    protocol events open those windows (:meth:`on_event`); metadata records give the session,
    the calibration and the specimen; damage the walker skipped becomes ``damaged`` spans.
    """

    def __init__(self, path: str | Path, *, options: MeasureOptions,
                 calibration_override: Calibration | None, min_run: int) -> None:
        self.path = path
        self.options = options
        self.calibration_override = calibration_override
        self.unsound = UnsoundTracker(min_run=min_run)
        self.spans: list[UnsoundSpan] = []
        self.warnings: list[str] = []
        self.timed_warnings: list[tuple[int, int, str, str]] = []  # (index, t_ns, before, after)
        self.session: dict[str, Any] | None = None
        self.calibration_doc: Any = None
        self.specimen_meta: dict[str, Any] = {}
        self.events: list[rf.ProtocolEvent] = []
        self.history = _History()
        self.recent = RecentBlocks(keep_ns=int((options.baseline_s + 10.0) * NS_PER_S))
        self.pairer = BlockPairer((rf.TOPIC_ISL, rf.TOPIC_LOADCELL))
        self.pair_seq = SequenceTracker()  # the paired block sequence (the one tracker)
        self.segments: list[Segment] = []
        self.by_key: dict[tuple[str, int, int], Segment] = {}
        self.n_unpaired = 0
        self.n_blocks = {rf.TOPIC_ISL: 0, rf.TOPIC_LOADCELL: 0}
        self.gaps = 0
        self.ended = ""
        self.last_t_ns = 0
        self.damage: list[Any] = []

    def read(self, reader: RecordingReader) -> None:
        """Every item of the file, in file order; then the trackers' last spans and the damage."""
        channels = reader.channels
        damage = self.damage = reader.report.damage
        n_damage = 0
        data_end_ns = 0  # end of the last sample block read so far
        open_damage: list[tuple[Any, int]] = []  # (Damage, data end before it): awaiting the next block
        damage_spans: list[tuple[Any, int, int]] = []  # (Damage, t_before_ns, t_after_ns)
        max_block_ns = 0
        unsound, pairer, n_blocks = self.unsound, self.pairer, self.n_blocks
        sized = False
        for item in reader:
            if len(damage) != n_damage:  # the walker skipped something just before this item
                open_damage += [(d, data_end_ns) for d in damage[n_damage:] if _skipped(d)]
                n_damage = len(damage)
            if type(item) is tuple:
                topic, block = item
                if not sized:  # the summary was read before the first item: one pair per block
                    sized = True
                    counts = (reader.summary_counts() or ({},))[0]
                    self.history.reserve(min(counts.get(rf.TOPIC_ISL, 0), counts.get(rf.TOPIC_LOADCELL, 0)))
                if open_damage:
                    damage_spans += [(d, before, block.t0_ns) for d, before in open_damage]
                    open_damage = []
                info = channels.get(topic)
                found = unsound.feed(topic, block, info.channel_names if info is not None else ())
                if found:
                    self.spans += found
                n_blocks[topic] += 1
                b_ns = len(block.volts) * block.period_ns  # n_samples
                if block.t0_ns + b_ns > data_end_ns:
                    data_end_ns = block.t0_ns + b_ns
                    max_block_ns = max(max_block_ns, b_ns)
                pair = pairer.feed(topic, block)
                if pair is not None:
                    self.on_pair(*pair)
            elif isinstance(item, rf.ProtocolEvent):
                self.on_event(item)
            else:  # MetadataRecord (simulation_truth is never yielded)
                self.on_metadata(item.name, item.data)
        self.spans += unsound.close()
        self.n_unpaired += pairer.close()
        open_damage += [(d, data_end_ns) for d in damage[n_damage:] if _skipped(d)]
        damage_spans += [(d, before, data_end_ns) for d, before in open_damage]
        self.damage_spans = _damage_spans(damage_spans, max_block_ns)

    def on_pair(self, seq: int, b_isl: rf.SampleBlock, b_lc: rf.SampleBlock) -> None:
        """One ISL/load-cell pair: its block means into the history, its samples to the windows."""
        v_isl, v_lc = b_isl.volts, b_lc.volts
        (n, c_isl), (n_lc, c_lc) = v_isl.shape, v_lc.shape  # n_samples, n_channels
        t0 = b_isl.t0_ns
        if n != n_lc or t0 != b_lc.t0_ns or c_isl != 6 or c_lc != 6 or n == 0:
            self.n_unpaired += 1
            return
        period = b_isl.period_ns
        if self.pair_seq.feed("pairs", seq, t0, n, period) is not None:
            self.gaps += 1
        h = self.history
        i = h.next()  # filled in place: the mid time, then the block means
        h.t[i] = (t0 + period * (n - 1) / 2.0) / NS_PER_S
        mean_isl, mean_lc = h.isl[i], h.lc[i]
        column_sums(v_isl, mean_isl)
        column_sums(v_lc, mean_lc)
        mean_isl /= n
        mean_lc /= n
        self.last_t_ns = t0 + period * n
        self.recent.add(seq, t0, period, v_isl, v_lc)

    def on_event(self, ev: rf.ProtocolEvent) -> None:
        """One protocol event: checked against the earlier ones; a load opens its two windows."""
        check_load_windows(ev, self.events, options=self.options, session=self.session)
        self.events.append(ev)
        if ev.kind == "session_end":
            self.ended = ev.status or "completed"
        if ev.kind == "load_applied":
            self._open_segment(ev)
        elif ev.kind == "load_removed":
            seg = self.by_key.get((ev.series, ev.load_index, ev.repeat))
            if seg is not None:
                seg.t_removed_s = ev.t_ns / NS_PER_S

    def _open_segment(self, ev: rf.ProtocolEvent) -> None:
        if not _valid_load_event(ev):
            # its time is named from the session start, known only after the pass
            after = f" s has series={ev.series!r}, load_index={ev.load_index}, repeat={ev.repeat}; ignored"
            self.timed_warnings.append((len(self.warnings), ev.t_ns, "load_applied event at t=", after))
            self.warnings.append("")
            return
        key = (ev.series, ev.load_index, ev.repeat)
        if key in self.by_key:
            self.warnings.append(f"duplicate load_applied event for {ev.series} {LOAD_NAMES[ev.load_index]} "
                                 f"repeat {ev.repeat + 1}; the first one is used")
            return
        t = ev.t_ns
        base_ns = int(self.options.baseline_s * NS_PER_S)
        w0_ns, w1_ns = (int(w * NS_PER_S) for w in self.options.window_s)
        seg = Segment(
            series=ev.series, load_index=ev.load_index, repeat=ev.repeat, t_applied_s=t / NS_PER_S,
            source="events", baseline_s=((t - base_ns) / NS_PER_S, t / NS_PER_S),
            window_s=((t + w0_ns) / NS_PER_S, (t + w1_ns) / NS_PER_S),
            nominal_wrench=tuple(ev.nominal_wrench),
        )
        seg._base = self.recent.open(WindowSum(t - base_ns, t, keep_pieces=True))
        seg._win = self.recent.open(WindowSum(t + w0_ns, t + w1_ns, keep_pieces=True))
        self.segments.append(seg)
        self.by_key[key] = seg

    def on_metadata(self, name: str, doc: Any) -> None:
        if name == rf.METADATA_SESSION:
            self.session = doc if isinstance(doc, dict) else None
            if self.session is not None and self.session.get("kind") == "isl_calibration":
                raise RecordingError(f"{self.path} is an ISL calibration session (no knee, no "
                                     "loads): kneerig calibrate fits the linkage to it")
        elif name == rf.METADATA_CALIBRATION:
            self.calibration_doc = doc
            self.unsound.set_calibration(doc if isinstance(doc, dict) else None)
            override = self.calibration_override
            if override is not None and not isinstance(override, Calibration):
                from acquisition.isl_calibration_file import check_linkage, recording_linkage

                # an ISL calibration file for another linkage: refused before the pass
                check_linkage(override, recording_linkage(doc), where=f"recording {str(self.path)!r}")
        elif isinstance(doc, dict):
            self.specimen_meta[name] = doc  # e.g. a specimen record

    def named_warnings(self, start_ns: int) -> list[str]:
        """The pass's warnings, with the times of those that name one filled in."""
        out = list(self.warnings)
        for i, t_ns, before, after in self.timed_warnings:
            out[i] = f"{before}{(t_ns - start_ns) / NS_PER_S:.3f}{after}"
        return out


def _refuse_unreadable(path: str | Path, report: ReadReport, scan: _Pass) -> None:
    """Refuse what cannot be reduced; add the skipped damage to the unsound spans."""
    if report.status == "not_kneerig":
        raise RecordingError(f"{path}: not a kneerig recording ({report.not_kneerig_reason()})")
    unexplained = [d for d in scan.damage if d.kind == "data_crc_mismatch" and d.data]
    if unexplained:
        raise DamagedRecordingError(
            f"{path}: {unexplained[0].detail}; identify cannot vouch for the session and calibration "
            "records (kneerig check lists the damage; --no-validate-crcs reduces anyway)")
    scan.spans += scan.damage_spans


def _calibration_of(path: str | Path, doc: Any, override: Calibration | None) -> tuple[Calibration, str]:
    """The calibration the series are measured with, and where it came from."""
    if override is not None:
        from reduction.calibration import resolve_calibration

        return resolve_calibration(override, doc, where=f"recording {str(path)!r}"), "file"
    if doc is None:
        raise RecordingError(
            f"recording {str(path)!r} has no 'calibration' metadata record; give --calibration FILE"
        )
    return Calibration.from_dict(doc, source="the recording"), "recording"


def _pass_warnings(report: ReadReport, scan: _Pass, start_ns: int) -> list[str]:
    """What the pass met: truncation, damaged end or index, how the session ended, undecodable
    blocks and events, unpaired blocks, sequence gaps."""
    out: list[str] = []
    damage = scan.damage
    cut = next((d for d in damage if d.kind == "truncated"), None)
    if report.truncated:
        why = cut.detail if cut is not None else report.problem
        out.append(f"the recording is truncated ({why}); reduced what is there "
                   f"(data end at t={(scan.last_t_ns - start_ns) / NS_PER_S:.1f} s)")
    elif cut is not None:
        out.append(f"the recording's end is damaged ({cut.detail}); the data are intact")
    index_only = [d for d in damage if not d.data and d.kind not in ("truncated", "data_crc_mismatch")]
    if index_only:
        out.append(f"the recording's index/summary is damaged ({index_only[0].detail}"
                   + (f"; and {len(index_only) - 1} more" if len(index_only) > 1 else "")
                   + "); the data are intact")
    if report.truncated:
        pass  # the truncation warning above says it
    elif not scan.ended:
        out.append("the recording has no session_end event (cut off?)")
    elif scan.ended != "completed":
        reason = next((e.reason for e in scan.events if e.kind == "session_end"), "")
        out.append(f"the session ended with status {scan.ended!r}" + (f": {reason}" if reason else ""))
    if report.bad_blocks:
        out.append(f"{report.bad_blocks} sample block(s) could not be decoded and were skipped")
    if report.bad_events:
        out.append(f"{report.bad_events} protocol event(s) could not be decoded and were skipped")
    if scan.n_unpaired:
        out.append(f"{scan.n_unpaired} sample block(s) had no matching block on the other device; skipped")
    if scan.gaps:
        out.append(f"{scan.gaps} gap(s) in the block sequence")
    return out


def _segments_of(path: str | Path, scan: _Pass, history: tuple[np.ndarray, np.ndarray, np.ndarray], *,
                 calibration: Calibration, options: MeasureOptions,
                 warnings: list[str]) -> tuple[list[Segment], str]:
    """The segments from the events; when they cover fewer than the 12 series/load
    combinations, the load steps detected from the load-cell signal if those cover more."""
    t_hist, v_isl_hist, v_lc_hist = history
    segments = scan.segments
    for seg in segments:
        _finish_event_segment(seg)
    complete_from_events = _coverage(segments)
    if complete_from_events >= 12:
        return segments, "events"
    detected = detect_segments(t_hist, v_lc_hist, calibration=calibration, options=options,
                               session=scan.session, events=scan.events)
    for seg in detected:
        _measure_from_history(seg, t_hist, v_isl_hist, v_lc_hist, options)
    if _coverage(detected) > complete_from_events:
        if segments:
            warnings.append(
                f"protocol events are incomplete or damaged ({complete_from_events} of 12 "
                "series/load combinations); load steps were detected from the load-cell signal"
            )
        else:
            warnings.append(
                "the recording has no usable load events; load steps were detected from the "
                "load-cell signal"
            )
        return detected, "detected"
    if not segments:
        raise RecordingError(
            f"recording {str(path)!r} has no load events and no load steps could be detected "
            "in the load-cell signal"
        )
    return segments, "events"


def _drop_unsound(segments: list[Segment], spans: list[UnsoundSpan], start_ns: int,
                  warnings: list[str]) -> list[Any]:
    """Soundness decides which repeats count, before anything is measured (each warning once)."""
    from reduction.soundness import select_sound

    exclusions, sound_warnings = select_sound(segments, spans, start_ns)
    warnings += sound_warnings
    for ex in exclusions:
        seg = ex.segment
        if ex.already_unusable:
            seg.note = f"{seg.note or 'unusable'}; its {ex.reason(start_ns)}"
        else:
            seg.usable = False
            seg.note = f"{ex.reason(start_ns)}; repeat dropped"
    return exclusions


# --------------------------------------------------------------------------------------------
# baselines and read windows that cannot mislead
# --------------------------------------------------------------------------------------------
_ACTIONS = {
    "session_start": "the session started",
    "series_start": "the {series} series started",
    "series_end": "the {series} series ended",
    "acl_cut": "the ACL was cut",
    "load_applied": "{what} was applied",
    "load_removed": "{what} was removed",
    "session_end": "the session ended",
}


def _valid_load_event(ev: rf.ProtocolEvent) -> bool:
    return ev.series in rf.SERIES_NAMES and 0 <= ev.load_index <= 5 and ev.repeat >= 0


def _describe_action(ev: rf.ProtocolEvent, *, own: rf.ProtocolEvent) -> str:
    if ev.kind in ("load_applied", "load_removed"):
        same = (ev.series, ev.load_index, ev.repeat) == (own.series, own.load_index, own.repeat)
        what = "the load" if same else f"the load of {ev.series} {LOAD_NAMES[ev.load_index]} repeat {ev.repeat + 1}"
    else:
        what = ""
    return _ACTIONS.get(ev.kind, ev.kind).format(series=ev.series, what=what)


def check_load_windows(
    ev: rf.ProtocolEvent,
    earlier: list[rf.ProtocolEvent],
    *,
    options: MeasureOptions,
    session: dict[str, Any] | None,
) -> None:
    """Refuse a baseline or read window that spans another protocol action; call per event, in order.

    A load's baseline ``[t - baseline_s, t)`` (``t`` its ``load_applied``) must hold no other action
    (a load applied or removed, a series start or end, the ACL cut, the session start) and start
    at or after the session start; its read window ``[t + start, t + end)`` must end at or before
    the load's ``load_removed`` (the hold) and hold no other action. ``ev`` is checked against the
    ``earlier`` events (file order = time order), so the pass stops at the first overlap, before
    anything is measured from it.

    Raises
    ------
    OptionError
        One line naming the option field and the overlap, e.g. ``baseline_s 16: the baseline of
        intact fx repeat 1 starts 1.0 s before the load of intact fx repeat 0 was removed (at
        65.0 s)`` (the command line names the flag: ``--baseline-s 16: ...``).
    """
    if ev.kind not in _ACTIONS:
        return
    t0_ns = rf.session_start_ns(session, earlier[0].t_ns if earlier else None)

    def at(t_ns: int) -> str:
        return f"{(t_ns - t0_ns) / NS_PER_S:.1f} s" if t0_ns is not None else f"t={t_ns / NS_PER_S:.3f} s"

    w0, w1 = options.window_s
    w1_ns = int(round(w1 * NS_PER_S))
    # a read window of an earlier load still open when this action happened
    for prev in reversed(earlier):
        if prev.kind != "load_applied" or not _valid_load_event(prev):
            continue
        if prev.t_ns + w1_ns <= ev.t_ns:
            break
        if prev.t_ns < ev.t_ns:
            name = f"{prev.series} {LOAD_NAMES[prev.load_index]} repeat {prev.repeat + 1}"
            late = (prev.t_ns + w1_ns - ev.t_ns) / NS_PER_S
            own = ev.kind == "load_removed" and (ev.series, ev.load_index, ev.repeat) == (
                prev.series, prev.load_index, prev.repeat)
            held = f", after a {(ev.t_ns - prev.t_ns) / NS_PER_S:.1f} s hold" if own else ""
            raise OptionError(
                "window_s", f"{w0:g} {w1:g}: the read window of {name} ends {late:.1f} s after "
                f"{_describe_action(ev, own=prev)} (at {at(ev.t_ns)}{held}); the window must end "
                "before the load is removed"
            )
    if ev.kind != "load_applied" or not _valid_load_event(ev):
        return
    # this load's baseline
    b_ns = int(round(options.baseline_s * NS_PER_S))
    start = ev.t_ns - b_ns
    name = f"{ev.series} {LOAD_NAMES[ev.load_index]} repeat {ev.repeat + 1}"
    for prev in reversed(earlier):
        if prev.t_ns <= start:
            break
        if prev.kind in _ACTIONS and prev.t_ns < ev.t_ns:
            raise OptionError(
                "baseline_s", f"{options.baseline_s:g}: the baseline of {name} starts "
                f"{(prev.t_ns - start) / NS_PER_S:.1f} s before {_describe_action(prev, own=ev)} "
                f"(at {at(prev.t_ns)}); the baseline must hold no other action"
            )
    if t0_ns is not None and start < t0_ns:
        raise OptionError(
            "baseline_s", f"{options.baseline_s:g}: the baseline of {name} starts "
            f"{(t0_ns - start) / NS_PER_S:.1f} s before the recording starts"
        )


def _skipped(d: Any) -> bool:
    """Damage that skipped data inside the file (a cut-off end is the truncation warning's)."""
    return d.data and d.kind not in ("truncated", "data_crc_mismatch")


def _damage_spans(found: list[tuple[Any, int, int]], block_ns: int) -> list[UnsoundSpan]:
    """Unsound ``damaged`` spans of the skipped damage: from the end of the last block read before
    it to the start of the first block after it, widened to the chunk header's time range (its
    last message's block included)."""
    out: list[UnsoundSpan] = []
    for d, before, after in found:
        a, b = before, after
        if d.t_start_ns is not None and d.t_end_ns is not None and d.t_start_ns <= d.t_end_ns:
            a = min(a, d.t_start_ns) if a else d.t_start_ns
            b = max(b, d.t_end_ns + block_ns)
        if b <= a:
            b = a + max(block_ns, 1)
        what = d.detail.split(": ", 1)[-1] if d.detail.startswith("chunk at byte") else d.detail
        out.append(UnsoundSpan("damaged", "", f"bytes {d.offset}..{d.end}: {what}", a, b, 1))
    return out


def _coverage(segments: list[Segment]) -> int:
    return len({(s.series, s.load_index) for s in segments if s.usable})


def _finish_event_segment(seg: Segment) -> None:
    base, win = seg._base, seg._win
    assert base is not None and win is not None
    if not base.complete:
        seg.note = f"baseline incomplete ({base.n} of {base.expected} samples); repeat dropped"
        return
    if not win.complete:
        seg.note = f"read window incomplete ({win.n} of {win.expected} samples); repeat dropped"
        return
    if seg.t_removed_s is not None and seg.t_removed_s < seg.window_s[1]:
        seg.note = (f"load removed at {seg.t_removed_s - seg.t_applied_s:.1f} s, before the read "
                    f"window ended at {seg.window_s[1] - seg.t_applied_s:.1f} s; repeat dropped")
        return
    seg.usable = True


def _measure_from_history(
    seg: Segment, t: np.ndarray, v_isl: np.ndarray, v_lc: np.ndarray, options: MeasureOptions
) -> None:
    """Block-resolution baseline and window for a detected segment (blocks whose mid time is inside)."""
    b = (t >= seg.baseline_s[0]) & (t < seg.baseline_s[1])
    w = (t >= seg.window_s[0]) & (t < seg.window_s[1])
    if b.sum() == 0 or w.sum() < 2:
        seg.note = "baseline or read window has no complete block; repeat dropped"
        return
    base = WindowSum(0, 1)
    base.sums, base.n = [v_isl[b].sum(0), v_lc[b].sum(0)], int(b.sum())
    win = WindowSum(0, 1)
    win.sums, win.n = [v_isl[w].sum(0), v_lc[w].sum(0)], int(w.sum())
    win.pieces = [(float(tt), vi, vl, 1) for tt, vi, vl in zip(t[w], v_isl[w], v_lc[w])]
    seg._base, seg._win = base, win
    seg.usable = True


def _measure_series(
    name: str,
    segs: list[Segment],
    calibration: Calibration,
    options: MeasureOptions,
    warnings: list[str],
) -> SeriesMeasurement:
    first = min(segs, key=lambda s: s.t_applied_s)
    v_eq, _ = first._base.mean()
    T_eq = compute_femur_tibia(v_eq[None, :], calibration.isl)[0]
    noise: dict[int, tuple[np.ndarray, int] | None] = {}
    for seg in segs:
        vb_isl, vb_lc = seg._base.mean()
        vw_isl, vw_lc = seg._win.mean()
        pieces = seg._win.pieces
        n_w = len(pieces)
        base_pieces = seg._base.pieces  # per-block baseline means: the noise the creep test needs
        rows_isl = [vb_isl[None], vw_isl[None]] + [np.array([p[1] for p in x]) for x in (pieces, base_pieces) if x]
        rows_lc = [vb_lc[None], vw_lc[None]] + [np.array([p[2] for p in x]) for x in (pieces, base_pieces) if x]
        q, f = compute_q_f(np.vstack(rows_isl), np.vstack(rows_lc), calibration, T_eq)
        if not np.all(np.isfinite(q[: 2 + n_w])):
            seg.usable = False
            seg.note = "potentiometer voltage outside the calibrated range; repeat dropped"
            continue
        seg.dq = q[1] - q[0]
        seg.df = f[1] - f[0]
        seg.pieces_t = np.array([p[0] for p in pieces])
        seg.pieces_q = q[2 : 2 + n_w] - q[0]
        seg.pieces_f = f[2 : 2 + n_w] - f[0]
        noise[id(seg)] = _piece_noise(base_pieces, q[2 + n_w :])
    segs = [s for s in segs if s.usable]
    _flag_creep(name, segs, options, warnings, noise)
    U = np.full((6, 6), np.nan)
    U_sd = np.full((6, 6), np.nan)
    F_full = np.full((6, 6), np.nan)
    n_rep = np.zeros(6, dtype=int)
    for j in range(6):
        col = [s for s in segs if s.load_index == j]
        n_rep[j] = len(col)
        if not col:
            continue
        dq = np.array([s.dq for s in col])
        df = np.array([s.df for s in col])
        U[:, j] = dq.mean(0)
        F_full[:, j] = df.mean(0)
        if len(col) > 1:
            U_sd[:, j] = dq.std(0, ddof=1)
    return SeriesMeasurement(series=name, T_eq=T_eq, U=U, U_sd=U_sd, F_full=F_full, n_repeats=n_rep,
                             segments=segs)


# --------------------------------------------------------------------------------------------
# creep: a read window still moving
# --------------------------------------------------------------------------------------------
CREEP_NOISE_SE = 4.0
"""A drift must exceed this many standard errors of the fitted drift (when they can be estimated)."""

CREEP_MIN_SHARE = 0.01
"""A series' windows are called creeping when the loaded dof moves, on average, more than this
share of its increment over the window (and by ``CREEP_NOISE_SE`` standard errors)."""


def _piece_noise(pieces: list[tuple[float, np.ndarray, np.ndarray, int]],
                 q: np.ndarray) -> tuple[np.ndarray, int] | None:
    """Per-sample q noise SD ``(6,)`` from the baseline's per-block means ``q`` (detrended), and its dof.

    A block mean of ``k`` samples has variance ``sd**2 / k``; the linear trend (recovery from the
    previous load) is removed first. ``None`` if fewer than 4 blocks or not finite.
    """
    n = len(pieces)
    if n < 4 or q.shape[0] != n or not np.all(np.isfinite(q)):
        return None
    t = np.array([p[0] for p in pieces])
    k = np.array([p[3] for p in pieces], dtype=float)
    tt = t - t.mean()
    stt = float(tt @ tt)
    if stt <= 0:
        return None
    dev = q - q.mean(0)
    resid = dev - np.outer(tt, (tt @ dev) / stt)
    var_sample = np.sum(resid**2 * k[:, None], axis=0) / (n - 2)
    return np.sqrt(var_sample), n - 2


def _flag_creep(name: str, segs: list[Segment], options: MeasureOptions, warnings: list[str],
                base_noise: dict[int, tuple[np.ndarray, int] | None] | None = None) -> None:
    """Set ``slope``/``creeping`` of each segment; warn, by name, about windows still creeping.

    The drift of dof k over the read window is ``slope_k * (end - start)`` (least-squares slope of
    the per-block means inside the window). A window is still creeping in dof k when

    * ``|slope_k|`` exceeds the rate threshold (``creep_mm_per_s`` / ``creep_deg_per_s``), and
    * ``|drift_k|`` exceeds the tolerance: the larger of the repeat scatter of ``dq_k`` for that
      load (SD over its repeats, ddof 1: creep that moves the reading by less than the repeats
      scatter does not change what the repeats can tell) and ``CREEP_NOISE_SE`` standard errors
      of the drift (from the window's residuals, when it has >= 4 blocks).

    Neither test needs a long window: a 1 s window (two 0.5 s blocks) is judged by its slope
    against the repeat scatter. A window inside one block cannot show a slope; that is said.
    """
    rate = np.array([options.creep_mm_per_s] * 3 + [to_rad(options.creep_deg_per_s)] * 3)
    length_s = options.window_s[1] - options.window_s[0]
    scatter: dict[int, np.ndarray] = {}
    for j in range(6):
        dq = np.array([s.dq for s in segs if s.load_index == j])
        scatter[j] = dq.std(0, ddof=1) if dq.shape[0] > 1 else np.zeros(6)
    single_block: list[str] = []
    pooled: list[tuple[float, float]] = []  # (drift / increment, its SE) of each window's loaded dof
    for seg in segs:
        n = 0 if seg.pieces_t is None else seg.pieces_t.size
        slope_se = np.full(6, np.inf)
        if n >= 2:
            tt = seg.pieces_t - seg.pieces_t.mean()
            stt = max(float(tt @ tt), 1e-300)
            dev = seg.pieces_q - seg.pieces_q.mean(0)
            seg.slope = (tt @ dev) / stt
            if n >= 4:
                resid = dev - np.outer(tt, seg.slope)
                slope_se = np.sqrt(np.sum(resid**2, axis=0) / (n - 2) / stt)
            base = (base_noise or {}).get(id(seg))
            if base is not None:
                # the same noise seen in the baseline: var(slope) = sum tt_i^2 sd^2 / k_i / stt^2
                k = np.array([p[3] for p in seg._win.pieces], dtype=float)
                se_base = base[0] * math.sqrt(float(np.sum(tt**2 / k))) / stt
                slope_se = se_base if n < 4 else np.maximum(slope_se, se_base)
        else:
            seg.slope = np.zeros(6)
            single_block.append(f"{LOAD_NAMES[seg.load_index]} repeat {seg.repeat + 1}")
            continue
        drift = seg.slope * length_s
        j = seg.load_index
        if np.isfinite(slope_se[j]) and seg.dq[j] != 0:
            pooled.append((drift[j] / seg.dq[j], slope_se[j] * length_s / abs(seg.dq[j])))
        noise = np.where(np.isfinite(slope_se), CREEP_NOISE_SE * slope_se * length_s, 0.0)
        tolerance = np.maximum(noise, scatter[seg.load_index])
        bad = (np.abs(seg.slope) > rate) & (np.abs(drift) > tolerance)
        if not np.any(bad):
            continue
        seg.creeping = True
        # the loaded dof first (its drift is the one the increment's accuracy rests on)
        flagged = sorted(np.nonzero(bad)[0], key=lambda k: (k != seg.load_index,
                                                             -abs(drift[k]) / max(tolerance[k], 1e-300)))
        parts = []
        for k in flagged[:3]:
            unit, scale = ("mm", 1.0) if k < 3 else ("deg", DEG_PER_RAD)
            share = f"{100 * abs(drift[k] / seg.dq[k]):.2g}%" if seg.dq[k] != 0 else "all"
            parts.append(f"{DOF_NAMES[k]} moved {drift[k] * scale:+.2g} {unit} ({share} of the increment; "
                         f"repeats scatter {scatter[seg.load_index][k] * scale:.2g} {unit})")
        more = f" and {len(flagged) - 3} more dof" if len(flagged) > 3 else ""
        warnings.append(f"{name} {LOAD_NAMES[seg.load_index]} repeat {seg.repeat + 1}: read window "
                        f"{options.window_s[0]:g}-{options.window_s[1]:g} s still creeping: "
                        + ", ".join(parts) + more)
    if pooled:
        # creep is systematic: windows too noisy one by one still show it together
        r = np.array([p[0] for p in pooled])
        w = 1.0 / np.maximum(np.array([p[1] for p in pooled]), 1e-12) ** 2  # shares: 1e-12 is noise-free
        mean = float(np.sum(w * r) / np.sum(w))
        se = float(1.0 / math.sqrt(np.sum(w)))
        if abs(mean) > CREEP_MIN_SHARE and abs(mean) > CREEP_NOISE_SE * se:
            warnings.append(f"{name}: read windows {options.window_s[0]:g}-{options.window_s[1]:g} s are still "
                            f"creeping: over the window the loaded dof moved {100 * mean:+.2g}% of its "
                            f"increment on average ({len(pooled)} windows, standard error {100 * se:.2g}%)")
    if single_block:
        warnings.append(f"{name}: the read window holds a single sample block for "
                        f"{', '.join(single_block)}; creep could not be checked")


# --------------------------------------------------------------------------------------------
# step detection (fallback when events are missing or damaged)
# --------------------------------------------------------------------------------------------
def detect_segments(
    t_s: np.ndarray,
    v_lc: np.ndarray,
    *,
    calibration: Calibration,
    options: MeasureOptions,
    session: dict[str, Any] | None = None,
    events: list[rf.ProtocolEvent] | None = None,
) -> list[Segment]:
    """Find load steps in the block-mean load-cell signal.

    A block is loaded when some wrench component departs from its median (the unloaded level) by
    more than 15% of that component's robust load range (its 99.5th percentile); runs of loaded blocks with the same
    dominant component, lasting at least the read window's end, are loads. The onset is refined
    inside the preceding block by linear interpolation of its partial mean. Series are assigned by
    order: from ``acl_cut``/``series_start`` events if any survive, else the first half of the
    loads is the intact series and the second half the ACL-cut series (the protocol's order).

    Parameters
    ----------
    t_s : numpy.ndarray, shape (n_blocks,)
        Block mid times (s).
    v_lc : numpy.ndarray, shape (n_blocks, 6)
        Block-mean load-cell volts.

    Returns
    -------
    list of Segment
        Not yet measured (``_measure_from_history`` measures them).
    """
    if t_s.size < 4:
        return []
    w = compute_loadcell_wrench(v_lc, calibration.load_cell)  # (n_blocks, 6) tibial axes
    ref = np.median(w, axis=0)
    dev = w - ref
    # loads are applied in the positive direction of their component (the paper's F > 0)
    scale = np.percentile(np.maximum(dev, 0.0), 99.5, axis=0)
    scale = np.where(scale > 0, scale, np.inf)
    z = dev / scale
    loaded = z.max(axis=1) > 0.15
    dominant = np.argmax(z, axis=1)
    dt = float(np.median(np.diff(t_s))) if t_s.size > 1 else 0.5
    runs: list[tuple[int, int, int]] = []
    i = 0
    n = t_s.size
    while i < n:
        if not loaded[i]:
            i += 1
            continue
        k = dominant[i]
        j = i
        while j + 1 < n and loaded[j + 1] and dominant[j + 1] == k:
            j += 1
        runs.append((i, j, int(k)))
        i = j + 1
    w0, w1 = options.window_s
    segs_raw: list[tuple[float, int]] = []
    for i0, i1, k in runs:
        duration = (i1 - i0 + 1) * dt
        if duration < w1:
            continue
        t_on = t_s[i0] - dt / 2.0
        if i0 > 0:
            level = np.median(dev[i0 : i1 + 1, k])
            frac = dev[i0 - 1, k] / level if level != 0 else 0.0
            if 0.0 < frac < 1.0:
                t_on -= frac * dt
        segs_raw.append((float(t_on), k))
    if not segs_raw:
        return []
    # series assignment
    cut_times = [e.t_ns / NS_PER_S for e in (events or []) if e.kind == "acl_cut"]
    starts = [e.t_ns / NS_PER_S for e in (events or []) if e.kind == "series_start" and e.series == "acl_cut"]
    boundary = (cut_times or starts or [None])[0]
    if boundary is None:
        boundary = segs_raw[len(segs_raw) // 2][0] - 1e-9 if len(segs_raw) > 1 else math.inf
    out: list[Segment] = []
    counts: dict[tuple[str, int], int] = {}
    for t_on, k in segs_raw:
        name = "intact" if t_on < boundary else "acl_cut"
        rep = counts.get((name, k), 0)
        counts[(name, k)] = rep + 1
        out.append(
            Segment(
                series=name,
                load_index=k,
                repeat=rep,
                t_applied_s=t_on,
                source="detected",
                baseline_s=(t_on - options.baseline_s, t_on),
                window_s=(t_on + w0, t_on + w1),
            )
        )
    return out


__all__ = [
    "LOAD_NAMES",
    "MeasureOptions",
    "Segment",
    "SeriesMeasurement",
    "Measurement",
    "measure_recording",
    "check_load_windows",
    "detect_segments",
]
