"""``kneerig check``: integrity and soundness findings of a recording, one per line.

One streaming pass with CRC validation on (:func:`recordings.walker.walk_records`, policy
``skip``: damaged chunks are skipped whole and reported, intact chunks after them still read).
The head line gives the file's status (:func:`recordings.walker.classify`, the one
classification ``info`` and ``identify`` use too); a valid MCAP file without kneerig's session
metadata and topics is reported as "not a kneerig recording" (exit 2). Findings:

========================  ========  =======================================================
kind                      severity  what
========================  ========  =======================================================
``crc_mismatch``          error     a chunk's CRC does not match (its messages are skipped)
``damaged``               error     a chunk/record does not decode, or garbage bytes
``data_crc_mismatch``     error     the data-section CRC does not match
``truncated``             error     the file ends inside a record or has no footer
``summary_damaged``       warning   the summary/footer is unreadable (data intact; recover)
``sequence_gap``          error     a jump in a topic's block ``sequence``
``non_monotonic_time``    error     a block starting before the previous one ended, or an
                                    event earlier than the previous event
``saturated``             error     a run of >= ``min_run`` samples at an ADC rail
``non_finite``            error     NaN or Inf samples
``missing_session``       error     no ``session`` metadata record
``missing_calibration``   error     no ``calibration`` metadata record
``missing_channel``       error     a sample topic has no blocks
``cut_off``               error     no ``session_end`` event
``session_not_completed`` warning   ``session_end`` status ``aborted`` or ``failed``
``missing_events``        warning   no ``load_applied`` events (the reduction must detect steps)
========================  ========  =======================================================

Rails: an ADC reports codes ``0 .. 2**bits - 1`` over ``[v_min, v_max]``; a sample is at a rail
when it is within half an LSB of the lowest or the highest code. The ranges come from the
calibration record (``isl.adc`` / ``load_cell.adc``: ``bits``, ``v_min``, ``v_max``) when it has
them, else from the rig's hardware ADCs (:func:`acquisition.isl.default_pot_adc`, 12 bit
0..10 V; :func:`acquisition.devices.default_bridge_adc`, 16 bit -10..10 V).

The rules for ``sequence_gap`` (forward jumps), ``saturated`` and ``non_finite`` are
:class:`UnsoundTracker`'s, which the reduction also feeds block by block during its one pass to
exclude the repeats that touch such spans (``reduction/soundness.py``).

Arrays: a block's ``volts`` is ``(n_samples, 6)``; rail/NaN masks are the same shape.
Times in reports: seconds from the session start (``session.start_ns``, else the first sample).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kneerig.conventions import NS_PER_S
from kneerig.errors import RecordingError

# ndarray.min()/max() without the Python wrapper around the same ufunc reductions (the same
# values, NaN propagated alike): asked of every sample block read, where the wrapper's cost
# is most of the call's
_MIN_OF, _MAX_OF = np.minimum.reduce, np.maximum.reduce

ERROR, WARNING = "error", "warning"
SEVERITY = {
    "crc_mismatch": ERROR, "damaged": ERROR, "data_crc_mismatch": ERROR, "truncated": ERROR,
    "summary_damaged": WARNING, "sequence_gap": ERROR, "non_monotonic_time": ERROR,
    "saturated": ERROR, "non_finite": ERROR, "missing_session": ERROR,
    "missing_calibration": ERROR, "missing_channel": ERROR, "cut_off": ERROR,
    "session_not_completed": WARNING, "missing_events": WARNING,
}
DEFAULT_MIN_RUN = 3


@dataclass(frozen=True, slots=True)
class Rails:
    """Lowest and highest code voltages of one ADC and the tolerance (half an LSB), V."""

    low_V: float
    high_V: float
    tol_V: float

    @classmethod
    def from_adc(cls, *, bits: int, v_min: float, v_max: float) -> "Rails":
        lsb = (v_max - v_min) / 2 ** int(bits)
        return cls(low_V=v_min, high_V=v_min + (2 ** int(bits) - 1) * lsb, tol_V=0.5 * lsb)

    def mask(self, volts: np.ndarray) -> np.ndarray:
        """Samples at a rail, same shape as ``volts``."""
        with np.errstate(invalid="ignore"):
            return (volts <= self.low_V + self.tol_V) | (volts >= self.high_V - self.tol_V)


def adc_rails(calibration: dict[str, Any] | None) -> dict[str, Rails]:
    """Rails per sample topic from the calibration's ``adc`` entries, else the hardware ADCs."""
    from recordings import recording_format as rf
    from acquisition.devices import default_bridge_adc
    from acquisition.isl import default_pot_adc

    out: dict[str, Rails] = {}
    for topic, key, default in ((rf.TOPIC_ISL, "isl", default_pot_adc()),
                                (rf.TOPIC_LOADCELL, "load_cell", default_bridge_adc())):
        adc = None
        if isinstance(calibration, dict) and isinstance(calibration.get(key), dict):
            adc = calibration[key].get("adc")
        try:
            out[topic] = Rails.from_adc(bits=int(adc["bits"]), v_min=float(adc["v_min"]),
                                        v_max=float(adc["v_max"]))
        except (TypeError, KeyError, ValueError):
            out[topic] = Rails.from_adc(bits=default.bits, v_min=default.v_min, v_max=default.v_max)
    return out


class RunTracker:
    """Runs of flagged samples per channel across consecutive blocks (streaming).

    :meth:`feed` takes a block's mask ``(n, c)`` and sample times ``(n,)`` (int ns) and returns
    the runs that closed; :meth:`close` returns the open ones. A run is
    ``(channel, t_first_ns, t_last_ns, n_samples)``. A break in time (a gap) closes open runs.
    """

    def __init__(self, n_channels: int) -> None:
        self.start: list[int | None] = [None] * n_channels
        self.last: list[int] = [0] * n_channels
        self.count: list[int] = [0] * n_channels
        self._end_ns: int | None = None

    def feed(self, mask: np.ndarray, times_ns: np.ndarray, period_ns: int) -> list[tuple[int, int, int, int]]:
        closed: list[tuple[int, int, int, int]] = []
        if self._end_ns is not None and times_ns.size and times_ns[0] != self._end_ns:
            closed += self.close()
        if not self._open and not mask.any():  # the common case: nothing flagged, nothing open
            self._end_ns = int(times_ns[-1]) + period_ns if times_ns.size else self._end_ns
            return closed
        n = mask.shape[0]
        for c in range(min(mask.shape[1], len(self.start))):
            col = mask[:, c]
            if not col.any():
                if self.start[c] is not None:
                    closed.append(self._end(c))
                continue
            edges = np.diff(np.concatenate(([0], col.view(np.int8), [0])))
            starts = np.nonzero(edges == 1)[0]
            ends = np.nonzero(edges == -1)[0]  # exclusive
            if self.start[c] is not None and (starts.size == 0 or starts[0] != 0):
                closed.append(self._end(c))
            for s, e in zip(starts, ends):
                if s == 0 and self.start[c] is not None:
                    self.count[c] += int(e)
                else:
                    self.start[c] = int(times_ns[s])
                    self.count[c] = int(e - s)
                self.last[c] = int(times_ns[e - 1])
                if e < n:
                    closed.append(self._end(c))
        self._end_ns = int(times_ns[-1]) + period_ns if times_ns.size else self._end_ns
        return closed

    @property
    def _open(self) -> bool:
        return self.start.count(None) != len(self.start)  # any run open (asked twice per block)

    def _end(self, c: int) -> tuple[int, int, int, int]:
        run = (c, int(self.start[c]), self.last[c], self.count[c])
        self.start[c] = None
        self.count[c] = 0
        return run

    def close(self) -> list[tuple[int, int, int, int]]:
        return [self._end(c) for c in range(len(self.start)) if self.start[c] is not None]

    def feed_clean(self, t0_ns: int, end_ns: int) -> list[tuple[int, int, int, int]]:
        """:meth:`feed` of a non-empty block with nothing flagged, samples ``t0_ns ..< end_ns``."""
        closed: list[tuple[int, int, int, int]] = []
        if self._end_ns is not None and t0_ns != self._end_ns:
            closed += self.close()
        if self._open:
            closed += self.close()
        self._end_ns = end_ns
        return closed


@dataclass(frozen=True, slots=True)
class UnsoundSpan:
    """One unsound interval ``[t_start_ns, t_end_ns)`` of one sample topic (int ns since the epoch).

    ``kind`` is ``gap`` (a forward jump in the block ``sequence``: from the end of the last block
    before it to the start of the first block after it; ``n`` blocks missing, ``channel`` ""),
    ``saturated`` (``n`` >= ``min_run`` consecutive samples of ``channel`` at an ADC rail) or
    ``non_finite`` (``n`` consecutive NaN/Inf samples of ``channel``) or ``damaged`` (data the
    record walker skipped: a chunk failing its CRC, garbage; ``topic`` "", ``channel`` the
    byte range and what was wrong).
    """

    kind: str
    topic: str
    channel: str
    t_start_ns: int
    t_end_ns: int
    n: int

    def describe(self, start_ns: int) -> str:
        """One phrase, times in s from ``start_ns``."""
        a = (self.t_start_ns - start_ns) / NS_PER_S
        b = (self.t_end_ns - start_ns) / NS_PER_S
        if self.kind == "damaged":
            return f"damaged data skipped at t={a:.3f}..{b:.3f} s ({self.channel})"
        what = {"gap": f"{self.n} block(s) missing",
                "saturated": f"{self.channel} at an ADC rail for {self.n} samples",
                "non_finite": f"{self.channel} NaN/Inf for {self.n} samples"}[self.kind]
        return f"{self.kind} on {self.topic} at t={a:.3f}..{b:.3f} s ({what})"


class UnsoundTracker:
    """Streaming detection of :class:`UnsoundSpan` in the sample blocks of a recording.

    Feed every decoded sample block in file order (:meth:`feed` returns the spans that closed
    with it, in the order gap, saturated, non_finite), then :meth:`close` for the runs still open.
    Rails come from the calibration document (:func:`adc_rails`; :meth:`set_calibration` when the
    ``calibration`` record arrives), else the rig's hardware ADCs. Memory: a few numbers per
    topic and channel.
    """

    def __init__(self, *, min_run: int = DEFAULT_MIN_RUN, calibration: dict[str, Any] | None = None) -> None:
        self.min_run = min_run
        self.rails = adc_rails(calibration)
        self._topic: dict[str, list[Any]] = {}  # per topic: the trackers, the rails' inner bounds, quiet
        from recordings.walker import SequenceTracker

        self.sequences = SequenceTracker()  # the one block-sequence tracker (gaps, order)
        self.last_jump: Any = None  # the SequenceJump of the last block fed (None: in order)
        self._period: dict[str, int] = {}
        self._names: dict[str, Any] = {}

    def set_calibration(self, calibration: dict[str, Any] | None) -> None:
        self.rails = rails = adc_rails(calibration)
        for topic, st in self._topic.items():  # the new rails' bounds
            st[2], st[3] = rails[topic].low_V + rails[topic].tol_V, rails[topic].high_V - rails[topic].tol_V

    def feed(self, topic: str, block: Any, channel_names: Any = ()) -> list[UnsoundSpan]:
        """One ``SampleBlock`` of ``topic``; ``channel_names`` label the columns."""
        out: list[UnsoundSpan] = []
        t0, per, volts = block.t0_ns, block.period_ns, block.volts
        n = volts.shape[0]
        self._period[topic] = per
        self._names[topic] = channel_names
        jump = self.last_jump = self.sequences.feed(topic, block.sequence, t0, n, per)
        if jump is not None and jump.kind == "gap":
            out.append(UnsoundSpan("gap", topic, "", jump.t_from_ns, t0, jump.n))
        st = self._topic.get(topic)
        if st is None:
            rails = self.rails[topic]
            sat, bad = RunTracker(block.n_channels), RunTracker(block.n_channels)
            # the trackers, the volts strictly between which are off the rails, nothing open
            st = self._topic[topic] = [sat, bad, rails.low_V + rails.tol_V, rails.high_V - rails.tol_V, True]
        sat, bad, low, high, quiet = st
        if n and _MIN_OF(volts, None) > low and _MAX_OF(volts, None) < high:
            # the common case: every sample finite (NaN fails the comparisons) and off the rails
            end = t0 + n * per
            if quiet and sat._end_ns == t0 and bad._end_ns == t0:
                sat._end_ns = bad._end_ns = end  # continuing, nothing open: nothing can close
                return out
            self._spans(topic, "saturated", sat.feed_clean(t0, end), out)
            self._spans(topic, "non_finite", bad.feed_clean(t0, end), out)
            st[4] = True
            return out
        finite = np.isfinite(volts)
        times = block.times_ns()
        self._spans(topic, "saturated", sat.feed(self.rails[topic].mask(volts) & finite, times, per), out)
        self._spans(topic, "non_finite", bad.feed(~finite, times, per), out)
        st[4] = not sat._open and not bad._open
        return out

    def close(self) -> list[UnsoundSpan]:
        """The runs still open at the end of the pass."""
        out: list[UnsoundSpan] = []
        for topic, (sat, bad, *_bounds) in self._topic.items():
            self._spans(topic, "saturated", sat.close(), out)
            self._spans(topic, "non_finite", bad.close(), out)
        return out

    def _spans(self, topic: str, kind: str, runs: list[tuple[int, int, int, int]],
               out: list[UnsoundSpan]) -> None:
        per = self._period.get(topic, 0)
        labels = self._names.get(topic) or ()
        for c, a, b, n in runs:
            if kind == "saturated" and n < self.min_run:
                continue
            label = labels[c] if c < len(labels) else f"column {c + 1}"
            out.append(UnsoundSpan(kind, topic, label, a, b + per, n))


@dataclass(slots=True)
class Finding:
    """One finding; times in s from the session start (None when unknown)."""

    kind: str
    detail: str
    topic: str = ""
    t_start_s: float | None = None
    t_end_s: float | None = None

    @property
    def severity(self) -> str:
        return SEVERITY[self.kind]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "severity": self.severity, "topic": self.topic,
                "t_start_s": self.t_start_s, "t_end_s": self.t_end_s, "detail": self.detail}

    def line(self) -> str:
        if self.t_start_s is None:
            span = "t=?"
        elif self.t_end_s is None or self.t_end_s == self.t_start_s:
            span = f"t={self.t_start_s:.3f} s"
        else:
            span = f"t={self.t_start_s:.3f}..{self.t_end_s:.3f} s"
        where = f" {self.topic}" if self.topic else ""
        return f"{self.severity.upper()} {self.kind}{where} {span}: {self.detail}"


@dataclass(slots=True)
class CheckReport:
    """All findings of one recording."""

    path: str
    complete: bool
    findings: list[Finding] = field(default_factory=list)
    blocks: dict[str, int] = field(default_factory=dict)
    samples: dict[str, int] = field(default_factory=dict)
    status: str = ""  # recordings.walker.classify: complete, cut_off, damaged, not_kneerig
    not_kneerig_reason: str = ""

    @property
    def exit_code(self) -> int:
        if self.status == "not_kneerig":
            return 2
        return 1 if any(f.severity == ERROR for f in self.findings) else 0

    def to_dict(self) -> dict[str, Any]:
        return {"file": self.path, "status": self.status, "complete": self.complete,
                "findings": [f.to_dict() for f in self.findings]}

    def lines(self) -> list[str]:
        if self.status == "not_kneerig":
            return [f"{self.path}: not a kneerig recording ({self.not_kneerig_reason})"]
        n_err = sum(f.severity == ERROR for f in self.findings)
        label = {"complete": "complete", "cut_off": "INCOMPLETE (cut off)",
                 "damaged": "INCOMPLETE (damaged)"}.get(self.status, "INCOMPLETE")
        head = (f"{self.path}: {label}; "
                + ", ".join(f"{t} {self.blocks.get(t, 0)} blocks {self.samples.get(t, 0)} samples"
                            for t in self.blocks)
                + f"; {n_err} error(s), {len(self.findings) - n_err} warning(s)")
        return [head] + [f.line() for f in self.findings] + (["clean"] if not self.findings else [])


def check_recording(path: str | os.PathLike[str], *, min_run: int = DEFAULT_MIN_RUN,
                    max_findings_per_kind: int = 200) -> CheckReport:
    """Check one recording (see the module docstring for the findings).

    The steps: the magic is checked; :class:`_Checker` takes every record of one walk (metadata,
    channels, sample blocks, events); :meth:`_Checker.file_findings` adds what the file as a
    whole lacks or the walk found damaged; :meth:`_Checker.report` times and classifies them.

    Parameters
    ----------
    path
        The recording.
    min_run
        Consecutive samples at a rail that make a ``saturated`` finding.
    max_findings_per_kind
        Further findings of one kind and topic are summarized in one line.

    Raises
    ------
    RecordingError
        The file is not an MCAP file at all, or cannot be opened (exit 2).
    """
    from mcap.opcode import Opcode

    from recordings.walker import open_recording_file
    from recordings.walker import MCAP_MAGIC, WalkState, walk_records

    p = Path(path)
    with open_recording_file(p) as fh:
        magic = fh.read(8)
    if magic != MCAP_MAGIC:
        raise RecordingError(f"{p} is not an MCAP file (bad magic {magic[:8]!r})")
    state = WalkState()
    checker = _Checker(min_run=min_run, max_findings_per_kind=max_findings_per_kind)
    for op, rec in walk_records(p, state, validate_crcs=True, policy="skip"):
        if op == Opcode.METADATA:
            checker.on_metadata(rec)
        elif op == Opcode.CHANNEL:
            checker.on_channel(rec)
        elif op == Opcode.MESSAGE:
            checker.on_message(rec)
    for span in checker.unsound.close():
        checker.emit_run(span)
    checker.file_findings(state)
    return checker.report(p, state)


class _Checker:
    """The findings of one walk over a recording, record by record (:func:`check_recording`)."""

    def __init__(self, *, min_run: int, max_findings_per_kind: int) -> None:
        from recordings import recording_format as rf

        self.max_per_kind = max_findings_per_kind
        self.raw: list[tuple[str, str, int | None, int | None, str]] = []  # kind, topic, t0, t1 ns, detail
        self.per_kind: dict[tuple[str, str], int] = {}
        self.channels: dict[int, str] = {}
        self.metadata: dict[str, Any] = {}
        self.unsound = UnsoundTracker(min_run=min_run)
        self.blocks: dict[str, int] = {t: 0 for t in rf.SAMPLE_TOPICS}
        self.samples: dict[str, int] = {t: 0 for t in rf.SAMPLE_TOPICS}
        self.names: dict[str, list[str]] = {}
        self.first_t: int | None = None
        self.last_event_t: int | None = None
        self.session_end: Any = None
        self.n_loads = 0
        self.n_events = 0

    def add(self, kind: str, detail: str, *, topic: str = "", t0: int | None = None,
            t1: int | None = None) -> None:
        key = (kind, topic)
        self.per_kind[key] = self.per_kind.get(key, 0) + 1
        if self.per_kind[key] <= self.max_per_kind:
            self.raw.append((kind, topic, t0, t1, detail))

    def emit_run(self, span: UnsoundSpan) -> None:
        what = "at an ADC rail" if span.kind == "saturated" else "NaN/Inf"
        self.add(span.kind, f"{span.channel}: {span.n} samples {what}", topic=span.topic,
                 t0=span.t_start_ns, t1=span.t_end_ns)

    def on_metadata(self, rec: Any) -> None:
        from recordings import recording_format as rf

        if rec.name in self.metadata:
            return
        try:
            self.metadata[rec.name] = json.loads(rec.metadata.get(rf.METADATA_JSON_KEY, ""))
        except (json.JSONDecodeError, TypeError):
            self.metadata[rec.name] = None
            self.add("damaged", f"metadata record {rec.name!r} is not JSON")
        if rec.name == rf.METADATA_CALIBRATION:
            self.unsound.set_calibration(self.metadata[rec.name])

    def on_channel(self, rec: Any) -> None:
        from recordings import recording_format as rf

        self.channels.setdefault(rec.id, rec.topic)
        if rec.topic in rf.SAMPLE_TOPICS:
            text = dict(rec.metadata).get(rf.CHANNEL_NAMES_KEY, "")
            self.names.setdefault(rec.topic, [x.strip() for x in text.split(",")] if text else [])

    def on_message(self, rec: Any) -> None:
        from recordings import recording_format as rf

        topic = self.channels.get(rec.channel_id)
        if topic in rf.SAMPLE_TOPICS:
            try:
                block = rf.decode_sample_block(rec.data)
            except Exception as error:  # noqa: BLE001
                self.add("damaged", f"sample block does not decode: {error}", topic=topic, t0=rec.log_time)
                return
            self.on_block(topic, block)
        elif topic == rf.TOPIC_EVENTS:
            try:
                ev = rf.decode_event(rec.data)
            except Exception as error:  # noqa: BLE001
                self.add("damaged", f"protocol event does not decode: {error}", topic=topic,
                         t0=rec.log_time)
                return
            self.on_event(topic, ev)

    def on_block(self, topic: str, block: Any) -> None:
        """Counts, sequence gaps and jumps back, time overlaps, saturated and NaN/Inf runs."""
        self.blocks[topic] += 1
        self.samples[topic] += block.n_samples
        t0, per, n = block.t0_ns, block.period_ns, block.n_samples
        end = t0 + n * per
        self.first_t = t0 if self.first_t is None else min(self.first_t, t0)
        found = self.unsound.feed(topic, block, self.names.get(topic, ()))
        for span in found:
            if span.kind == "gap":  # forward jump: span.n blocks missing
                self.add("sequence_gap", f"blocks {block.sequence - span.n}..{block.sequence - 1} "
                                         f"missing ({span.n} blocks)",
                         topic=topic, t0=span.t_start_ns, t1=span.t_end_ns)
        jump = self.unsound.last_jump
        if jump is not None and jump.kind == "backward":
            self.add("sequence_gap", f"sequence goes back from {jump.n} to {block.sequence}",
                     topic=topic, t0=t0, t1=end)
        overlap = self.unsound.sequences.topics[topic].overlap_ns
        if overlap > 0:
            self.add("non_monotonic_time", f"block {block.sequence} starts "
                                           f"{overlap / 1e9:.6g} s before the previous "
                                           "block ended", topic=topic, t0=t0, t1=t0 + overlap)
        for span in found:
            if span.kind != "gap":
                self.emit_run(span)

    def on_event(self, topic: str, ev: Any) -> None:
        self.n_events += 1
        last = self.last_event_t
        if last is not None and ev.t_ns < last:
            self.add("non_monotonic_time", f"event {ev.kind} is {(last - ev.t_ns) / 1e9:.6g} "
                                           "s earlier than the previous event",
                     topic=topic, t0=ev.t_ns, t1=last)
        self.last_event_t = ev.t_ns if last is None else max(last, ev.t_ns)
        self.n_loads += ev.kind == "load_applied"
        if ev.kind == "session_end":
            self.session_end = ev

    def file_findings(self, state: Any) -> None:
        """Damage the walk found; what the file lacks (footer, metadata, channels, events)."""
        from recordings import recording_format as rf

        add = self.add
        for d in state.damage:
            kind = {"crc_mismatch": "crc_mismatch", "truncated": "truncated",
                    "summary_damaged": "summary_damaged", "index_damaged": "summary_damaged",
                    "data_crc_mismatch": "data_crc_mismatch"}.get(d.kind, "damaged")
            if kind == "truncated" and not d.data and state.has_data_end:
                kind = "summary_damaged"
            detail = d.detail
            if d.lost_messages:
                detail += f"; {sum(d.lost_messages.values())} message(s) skipped"
            add(kind, detail, t0=d.t_start_ns, t1=d.t_end_ns)
        if not state.has_footer and not any(d.kind == "truncated" for d in state.damage):
            add("truncated", f"no footer: the file ends at byte {state.file_bytes} without a summary "
                             "(cut off at a record boundary)")
        if rf.METADATA_SESSION not in self.metadata:
            add("missing_session", "no 'session' metadata record")
        if rf.METADATA_CALIBRATION not in self.metadata:
            add("missing_calibration", "no 'calibration' metadata record (identify needs --calibration)")
        for topic in rf.SAMPLE_TOPICS:
            if self.blocks[topic] == 0:
                add("missing_channel", "no sample blocks", topic=topic)
        ends = self.unsound.sequences.topics.values()
        end_ns = max((c.end_t_ns for c in ends if c.end_t_ns is not None), default=None)
        session_end = self.session_end
        if session_end is None:
            add("cut_off", "no session_end event: the session was cut off"
                           + (" (data end at the time shown)" if end_ns is not None else ""),
                t0=end_ns, t1=end_ns)
        elif session_end.status != "completed":
            add("session_not_completed", f"session_end status {session_end.status!r}: "
                                         f"{session_end.reason}", topic=rf.TOPIC_EVENTS,
                t0=session_end.t_ns)
        if self.n_loads == 0:
            add("missing_events", f"no load_applied events ({self.n_events} events in all)",
                topic=rf.TOPIC_EVENTS)
        for (kind, topic), n in self.per_kind.items():
            if n > self.max_per_kind:
                self.raw.append((kind, topic, None, None,
                                 f"... and {n - self.max_per_kind} more {kind} findings"))

    def report(self, p: Path, state: Any) -> CheckReport:
        """The findings timed from the session start, and the file's status."""
        from recordings import recording_format as rf
        from recordings.reader import KNEERIG_TOPICS
        from recordings.walker import classify

        session = self.metadata.get(rf.METADATA_SESSION)
        start = rf.session_start_ns(session, self.first_t if self.first_t is not None else 0)

        def sec(t: int | None) -> float | None:
            if t is None:
                return None
            v = (int(t) - start) / 1e9
            return v if math.isfinite(v) else None

        findings = [Finding(kind=k, detail=" ".join(d.split()), topic=t, t_start_s=sec(a), t_end_s=sec(b))
                    for k, t, a, b, d in self.raw]
        channels = self.channels
        kneerig = rf.METADATA_SESSION in self.metadata or any(t in KNEERIG_TOPICS for t in channels.values())
        status = classify(state, kneerig=kneerig, session_end=self.session_end is not None,
                          bad_content=any(f.kind == "damaged" for f in findings))
        why = ""
        if status == "not_kneerig":
            topics = ", ".join(sorted(set(channels.values()))[:5]) or "none"
            why = (f"a valid MCAP file without kneerig's 'session' metadata record and topics "
                   f"{', '.join(KNEERIG_TOPICS)}; its topics: {topics}")
        return CheckReport(path=str(p), complete=status == "complete", findings=findings,
                           blocks=self.blocks, samples=self.samples, status=status,
                           not_kneerig_reason=why)


__all__ = ["Rails", "adc_rails", "RunTracker", "UnsoundSpan", "UnsoundTracker", "DEFAULT_MIN_RUN",
           "Finding", "CheckReport", "check_recording", "SEVERITY", "ERROR", "WARNING"]
