"""The one reader of kneerig recordings (``recordings/README.md``): streaming, bounded memory.

:class:`RecordingReader` walks the MCAP file's top-level records once, in file order, holding at
most one chunk in memory, and yields decoded items:

- :class:`MetadataRecord` (``name``, ``data``: the record's JSON document as a dict);
- :class:`~recordings.recording_format.ProtocolEvent` from ``/protocol/events``;
- ``(topic, SampleBlock)`` tuples from the sample topics (``SampleBlock.volts`` shape
  ``(n_samples, n_channels)``, V; decoded by the fast path ``decode_sample_block``).

It sits on the one record walker (:func:`recordings.walker.walk_records`) and works on
complete files and on files cut off without footer/summary (a live rig killed mid session).
CRCs are validated by default. Damage to the framing (a chunk failing its CRC, not
decompressing or not parsing; garbage) follows the ``damage`` policy: by default the chunk is
skipped whole, reported in :attr:`RecordingReader.report` (``damage``, ``problem``) and the pass
resumes after it -- the reading ``check`` and ``recover`` make; ``strict=True`` raises
:class:`~kneerig.errors.DamagedRecordingError` instead. :attr:`ReadReport.status` classifies the
file (complete, cut off, damaged, not a kneerig recording). Content that does not decode inside
an intact chunk (a sample block, a protocol event, a metadata document that is not JSON, a
message on an unknown channel) stops the pass, unless ``skip_undecodable=True`` (the
reduction's choice) skips and counts it.
Only :class:`~kneerig.errors.RecordingError` and its subclasses escape, with one-line messages
naming the file.

Times stay integer nanoseconds here. :func:`times_s` is the one explicit conversion to float64
seconds relative to the session start, for the reduction to call.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np

from mcap.opcode import Opcode

from recordings import recording_format as rf
from recordings.walker import (DAMAGE_POLICIES, Damage, SequenceTracker, TopicSequence, WalkState,
                                classify, open_recording_file, walk_records)
from kneerig.errors import DamagedRecordingError, KneerigError, RecordingError

KNEERIG_TOPICS = (rf.TOPIC_ISL, rf.TOPIC_LOADCELL, rf.TOPIC_EVENTS)


@dataclass(frozen=True, slots=True)
class MetadataRecord:
    """One MCAP metadata record: ``name`` and its JSON document ``data``."""

    name: str
    data: dict[str, Any]


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """One channel, from the MCAP channel record and its metadata."""

    topic: str
    channel_id: int
    schema_name: str
    message_encoding: str
    device: str
    channel_names: tuple[str, ...]
    units: tuple[str, ...]
    metadata: dict[str, str] = field(default_factory=dict)


Item = Union[MetadataRecord, rf.ProtocolEvent, tuple[str, rf.SampleBlock]]


TopicCounts = TopicSequence  # per-topic counts (blocks, samples, gaps, first/end times)


@dataclass(slots=True)
class ReadReport:
    """What a pass over a recording found. Filled as the iteration proceeds.

    ``damage`` lists every unreadable region (:class:`~recordings.walker.Damage`: byte range,
    time range from the chunk header when readable); :attr:`status` is the one classification
    (:func:`recordings.walker.classify`) that ``info``, ``check`` and ``identify`` report.
    """

    path: str
    has_footer: bool = False
    has_summary: bool = False
    has_data_end: bool = False
    session_end: rf.ProtocolEvent | None = None
    n_events: int = 0
    topics: dict[str, TopicSequence] = field(default_factory=dict)
    metadata_names: list[str] = field(default_factory=list)
    truncated: bool = False
    problem: str | None = None  # the first damage or the cut-off point, one line
    readable_bytes: int = 0  # offset of the end of the last fully read record
    file_bytes: int = 0
    finished: bool = False  # the pass reached the end of the file (or a stopping point)
    # skipped with skip_undecodable=True (otherwise the first of them stops the pass)
    bad_blocks: int = 0  # sample blocks that do not decode
    bad_events: int = 0  # protocol events that do not decode
    bad_metadata: int = 0  # metadata records without a JSON document
    unknown_channel_messages: int = 0  # messages on a channel id never declared
    damage: list[Damage] = field(default_factory=list)
    walk: WalkState | None = None
    channel_topics: list[str] = field(default_factory=list)
    has_session: bool = False
    content_damaged: bool = False  # the pass stopped at content that does not decode

    @property
    def complete(self) -> bool:
        """Footer and summary present, a ``session_end`` event seen, nothing damaged."""
        return self.finished and self.status == "complete"

    @property
    def kneerig(self) -> bool:
        """A ``session`` record or one of kneerig's topics was seen."""
        return self.has_session or any(t in KNEERIG_TOPICS for t in self.channel_topics)

    @property
    def status(self) -> str:
        """``complete``, ``cut_off``, ``damaged`` or ``not_kneerig`` (one function for all)."""
        state = self.walk if self.walk is not None else WalkState()
        return classify(state, kneerig=self.kneerig, session_end=self.session_end is not None,
                        bad_content=bool(self.bad_blocks or self.bad_events or self.bad_metadata
                                         or self.unknown_channel_messages or self.content_damaged))

    def not_kneerig_reason(self) -> str:
        """Why the file is not a kneerig recording, for the one-line message."""
        topics = ", ".join(self.channel_topics[:5]) or "none"
        return (f"a valid MCAP file without kneerig's 'session' metadata record and topics "
                f"{', '.join(KNEERIG_TOPICS)}; its topics: {topics}")

    def data_damage(self) -> list[Damage]:
        """The damage that may have lost or changed data (not index/summary only)."""
        return [d for d in self.damage if d.data]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (for ``kneerig info --json``)."""
        return {
            "path": self.path,
            "status": self.status,
            "complete": self.complete,
            "has_footer": self.has_footer,
            "has_summary": self.has_summary,
            "truncated": self.truncated,
            "problem": self.problem,
            "damage": [{"kind": d.kind, "offset": d.offset, "end": d.end, "detail": d.detail,
                        "t_start_ns": d.t_start_ns, "t_end_ns": d.t_end_ns, "data": d.data}
                       for d in self.damage],
            "readable_bytes": self.readable_bytes,
            "file_bytes": self.file_bytes,
            "n_events": self.n_events,
            "session_end": None if self.session_end is None else {
                "status": self.session_end.status, "reason": self.session_end.reason,
                "t_ns": self.session_end.t_ns},
            "topics": {t: {"blocks": c.blocks, "samples": c.samples, "gaps": c.gaps,
                           "first_t_ns": c.first_t_ns, "end_t_ns": c.end_t_ns}
                       for t, c in self.topics.items()},
        }


@dataclass(frozen=True)
class RecordingHeader:
    """Session, calibration and channel information read from the start of a recording."""

    path: str
    session: dict[str, Any]
    calibration: dict[str, Any]
    channels: dict[str, ChannelInfo]
    simulation_truth: dict[str, Any] | None = None
    library: str = ""
    profile: str = ""

    @property
    def session_start_ns(self) -> int:
        """Session start (``session["start_ns"]``), int ns since the epoch (KeyError without one)."""
        start = rf.session_start_ns(self.session)
        if start is None:
            raise KeyError("start_ns")
        return start


def _parse_channel_metadata(ch: Any, schema_name: str) -> ChannelInfo:
    meta = dict(ch.metadata)

    def split(key: str) -> tuple[str, ...]:
        value = meta.get(key, "")
        return tuple(x.strip() for x in value.split(",")) if value else ()

    return ChannelInfo(
        topic=ch.topic, channel_id=ch.id, schema_name=schema_name,
        message_encoding=ch.message_encoding, device=meta.get(rf.CHANNEL_DEVICE_KEY, ""),
        channel_names=split(rf.CHANNEL_NAMES_KEY), units=split(rf.CHANNEL_UNITS_KEY),
        metadata=meta,
    )


class RecordingReader:
    """A single streaming pass over one recording (iterate it once).

    Parameters
    ----------
    path
        The ``.mcap`` file, or a :class:`recordings.walker.OpenedRecording` of it (read through
        its mapping, not opened again).
    validate_crcs
        Check chunk CRCs, the data-section CRC and the indexes (on by default; a mismatch is
        damage). False only for speed on files known to be intact.
    strict
        Raise :class:`DamagedRecordingError` at the first damage instead of skipping it (a file
        merely cut off at its end is also reported this way). Same as ``damage="strict"``.
    damage
        The walker's damage policy (:mod:`recordings.walker`): ``skip`` (default: a damaged
        chunk is skipped whole and reported in :attr:`report` ``.damage``, reading resumes after
        it, as ``check`` and ``recover`` read), ``stop`` (the pass ends at the first damage) or
        ``strict``.
    include_simulation_truth
        Yield the ``simulation_truth`` metadata record too (the reduction leaves this False).
    skip_undecodable
        Skip (and count in :attr:`report`: ``bad_blocks``, ``bad_events``, ``bad_metadata``,
        ``unknown_channel_messages``) messages and metadata records whose content does not
        decode inside intact chunks, instead of stopping there.
    whole_file
        False for a pass that stops early (:func:`read_header`): the chunks it reads are checked
        by their own CRCs instead of proving the whole data section up front
        (:func:`recordings.walker.walk_records`).
    """

    def __init__(self, path: str | os.PathLike[str], *, validate_crcs: bool = True,
                 strict: bool = False, damage: str = "skip", include_simulation_truth: bool = False,
                 skip_undecodable: bool = False, sha256: bool = False,
                 whole_file: bool = True) -> None:
        if damage not in DAMAGE_POLICIES:
            raise ValueError(f"damage must be one of {DAMAGE_POLICIES}, got {damage!r}")
        self.path = Path(path)
        self._source = path  # an OpenedRecording is read through its own mapping
        self.validate_crcs = validate_crcs
        self.strict = strict or damage == "strict"
        self.damage_policy = "strict" if self.strict else damage
        self.include_simulation_truth = include_simulation_truth
        self.skip_undecodable = skip_undecodable
        self.sha256 = sha256  # hash the file in the same pass (self.walk.sha256)
        self.whole_file = whole_file
        self.report = ReadReport(path=str(self.path))
        self.walk = WalkState()
        self.report.walk = self.walk
        self.report.damage = self.walk.damage
        self.channels: dict[str, ChannelInfo] = {}
        self.metadata: dict[str, dict[str, Any]] = {}
        self.library = ""
        self.profile = ""
        self._schemas: dict[int, str] = {}
        self._by_id: dict[int, ChannelInfo] = {}
        self._seq = SequenceTracker()
        self.report.topics = self._seq.topics
        self._used = False

    # ----------------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Item]:
        if self._used:
            raise RecordingError(f"{self.path}: a RecordingReader can be iterated only once")
        self._used = True
        state = self.walk
        gen = walk_records(self._source, state, validate_crcs=self.validate_crcs,
                           policy=self.damage_policy, require_magic=True, sha256=self.sha256,
                           whole_file=self.whole_file)
        message, decode_message, decode_record = int(Opcode.MESSAGE), self._decode_message, self._decode_record
        try:
            for opcode, rec in gen:
                try:
                    items = decode_message(rec) if opcode == message else decode_record(opcode, rec)
                except RecordingError as error:  # content that does not decode: stop there
                    msg = str(error)
                    if msg.startswith(f"{self.path}: "):
                        msg = msg[len(str(self.path)) + 2:]
                    self._content_failed(f"damaged record: {msg}")
                    return
                except Exception as error:  # noqa: BLE001 - any decode failure is damage, one line
                    self._content_failed(f"damaged record (opcode 0x{opcode:02x}): "
                                         f"{type(error).__name__}: {error}")
                    return
                if items is not None:
                    yield items
        finally:
            gen.close()
            self._sync()
        self.report.finished = True
        if self.strict and self.report.truncated:
            raise DamagedRecordingError(f"{self.path}: {self.report.problem}")

    def summary_counts(self) -> tuple[dict[str, int], int, int] | None:
        """``({topic: messages}, first log time ns, last log time ns)`` from the summary the walk
        reads first (a valid one), else None (cut off, damaged): known once the reader has given
        its first item, so a reader of the file sizes its arrays from it without a second
        reading of the file."""
        stats, channels = self.walk.statistics, self.walk.summary_channels
        if stats is None:
            return None
        counts = {channels[cid].topic: int(n) for cid, n in stats.channel_message_counts.items()
                  if cid in channels}
        return counts, int(stats.message_start_time), int(stats.message_end_time)

    def _content_failed(self, problem: str) -> None:
        self._sync()
        self.report.problem = problem
        self.report.content_damaged = True
        self.report.finished = True
        if self.strict:
            raise DamagedRecordingError(f"{self.path}: {problem}")

    def _sync(self) -> None:
        """Copy the walk's account into the report."""
        state, rep = self.walk, self.report
        rep.file_bytes = state.file_bytes
        rep.has_footer = state.has_footer
        rep.has_summary = state.summary_ok
        rep.has_data_end = state.has_data_end
        rep.truncated = state.cut_off_at is not None
        if rep.problem is None:
            if state.damage:
                rep.problem = state.damage[0].detail
            elif state.cut_off_at is not None:
                rep.problem = f"cut off after {state.file_bytes} bytes (no footer)"
        lost = sum(d.end - d.offset for d in state.damage if d.data)
        rep.readable_bytes = max(0, (state.cut_off_at if state.cut_off_at is not None
                                     else state.file_bytes) - lost)

    # ----------------------------------------------------------------------------------------
    def _decode_record(self, opcode: int, rec: Any) -> Item | None:
        if opcode == Opcode.MESSAGE:
            return self._decode_message(rec)
        if opcode == Opcode.METADATA:
            meta = rec
            if meta.name in self.report.metadata_names:
                return None
            self.report.metadata_names.append(meta.name)
            if meta.name == rf.METADATA_SESSION:
                self.report.has_session = True
            if rf.METADATA_JSON_KEY not in meta.metadata:
                if self.skip_undecodable:
                    self.report.bad_metadata += 1
                    return None
                raise RecordingError(
                    f"{self.path}: metadata record {meta.name!r} has no {rf.METADATA_JSON_KEY!r} key")
            try:
                doc = json.loads(meta.metadata[rf.METADATA_JSON_KEY])
            except json.JSONDecodeError as error:
                if self.skip_undecodable:
                    self.report.bad_metadata += 1
                    return None
                raise RecordingError(
                    f"{self.path}: metadata record {meta.name!r} is not JSON: {error}") from None
            if meta.name != rf.METADATA_SIMULATION_TRUTH or self.include_simulation_truth:
                self.metadata[meta.name] = doc
                return MetadataRecord(name=meta.name, data=doc)
            return None
        if opcode == Opcode.SCHEMA:
            self._schemas[rec.id] = rec.name
        elif opcode == Opcode.CHANNEL:
            self._add_channel(rec)
        elif opcode == Opcode.HEADER:
            self.library, self.profile = rec.library, rec.profile
        return None

    def _add_channel(self, ch: Any) -> None:
        if ch.id in self._by_id:
            return
        schema = self._schemas.get(ch.schema_id)
        if schema is None and ch.schema_id in self.walk.summary_schemas:
            schema = self.walk.summary_schemas[ch.schema_id].name
        info = _parse_channel_metadata(ch, schema or "")
        self._by_id[ch.id] = info
        self.channels[info.topic] = info
        self.report.channel_topics.append(info.topic)

    def _decode_message(self, msg: Any) -> Item | None:
        info = self._by_id.get(msg.channel_id)
        rep = self.report
        if info is None and msg.channel_id in self.walk.summary_channels:
            self._add_channel(self.walk.summary_channels[msg.channel_id])  # its record was lost
            info = self._by_id.get(msg.channel_id)
        if info is None:
            if self.skip_undecodable:
                rep.unknown_channel_messages += 1
                return None
            raise RecordingError(f"{self.path}: message on unknown channel id {msg.channel_id}")
        if info.topic == rf.TOPIC_EVENTS:
            try:
                event = rf.decode_event(msg.data)
            except DamagedRecordingError:
                if not self.skip_undecodable:
                    raise
                rep.bad_events += 1
                return None
            rep.n_events += 1
            if event.kind == "session_end":
                rep.session_end = event
            return event
        if info.topic in rf.SAMPLE_TOPICS:
            try:
                block = rf.decode_sample_block(msg.data)
            except (DamagedRecordingError, ValueError):
                if not self.skip_undecodable:
                    raise
                rep.bad_blocks += 1
                return None
            self._seq.feed(info.topic, block.sequence, block.t0_ns, len(block.volts), block.period_ns)
            return (info.topic, block)
        return None  # a topic this version does not know: skipped


def read_header(path: str | os.PathLike[str], *, include_simulation_truth: bool = False
                ) -> RecordingHeader:
    """Session, calibration and channel info from the start of a recording (cheap).

    Reads records only until the ``session`` and ``calibration`` metadata and the channels of
    all three topics have been seen (normally the metadata records and the first chunk).

    Raises
    ------
    RecordingError
        Not a kneerig recording, or the start of the file lacks a required record.
    """
    reader = RecordingReader(path, include_simulation_truth=include_simulation_truth,
                             whole_file=False)  # the first records only: their own CRCs
    wanted = {rf.TOPIC_ISL, rf.TOPIC_LOADCELL, rf.TOPIC_EVENTS}
    for _ in reader:
        if (rf.METADATA_SESSION in reader.metadata and rf.METADATA_CALIBRATION in reader.metadata
                and wanted <= set(reader.channels)
                and (not include_simulation_truth
                     or rf.METADATA_SIMULATION_TRUTH in reader.metadata)):
            break
    if rf.METADATA_SESSION not in reader.metadata and reader.report.finished and not reader.report.kneerig:
        raise RecordingError(f"{path}: not a kneerig recording ({reader.report.not_kneerig_reason()})")
    for name in (rf.METADATA_SESSION, rf.METADATA_CALIBRATION):
        if name not in reader.metadata:
            why = reader.report.problem  # e.g. the record is there, but damaged
            raise RecordingError(f"{path}: no readable {name!r} metadata record at the start of the "
                                 "file" + (f" ({why}; `kneerig check` lists the damage)" if why else ""))
    session = reader.metadata[rf.METADATA_SESSION]
    if session.get("format") != rf.FORMAT_VERSION:
        raise RecordingError(
            f"{path}: session format is {session.get('format')!r}, expected {rf.FORMAT_VERSION!r}")
    missing = sorted(wanted - set(reader.channels))
    if missing:
        raise RecordingError(f"{path}: channel(s) {', '.join(missing)} not found")
    return RecordingHeader(
        path=str(path), session=session, calibration=reader.metadata[rf.METADATA_CALIBRATION],
        channels=dict(reader.channels),
        simulation_truth=reader.metadata.get(rf.METADATA_SIMULATION_TRUTH),
        library=reader.library, profile=reader.profile,
    )


def read_events(path: str | os.PathLike[str], *, validate_crcs: bool = True
                ) -> tuple[ReadReport, list[rf.ProtocolEvent]]:
    """One full pass: the :class:`ReadReport` and all protocol events (samples are not kept)."""
    reader = RecordingReader(path, validate_crcs=validate_crcs)
    events = [item for item in reader if isinstance(item, rf.ProtocolEvent)]
    return reader.report, events


def times_s(block: rf.SampleBlock, session_start_ns: int) -> np.ndarray:
    """Sample times of ``block`` in float64 seconds relative to ``session_start_ns``, ``(n,)``.

    The integer difference is formed first, so the conversion loses nothing below a few ns for
    sessions up to weeks long.
    """
    rel = block.times_ns() - np.int64(session_start_ns)
    return rel.astype(np.float64) / 1e9


def read_all_samples(path: str | os.PathLike[str], topic: str
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Convenience for tests and small files: all ``(times_ns (n,), volts (n, c))`` of a topic.

    Not bounded in memory (it concatenates); the reduction streams with :class:`RecordingReader`.
    """
    times, volts = [], []
    for item in RecordingReader(path):
        if isinstance(item, tuple) and item[0] == topic:
            times.append(item[1].times_ns())
            volts.append(item[1].volts)
    if not times:
        return np.empty(0, dtype=np.int64), np.empty((0, 6))
    return np.concatenate(times), np.concatenate(volts)


# --------------------------------------------------------------------------------------------
# filling preallocated arrays (bounded peak memory for whole-recording frames)
# --------------------------------------------------------------------------------------------
def sample_message_counts(path: str | os.PathLike[str]) -> tuple[dict[str, int], int, int] | None:
    """:meth:`RecordingReader.summary_counts` of the file at ``path``, read up to its first
    record: ``({topic: messages}, first log time ns, last log time ns)``, or None when the file
    has no valid summary (cut off, damaged): callers then grow their arrays as they go."""
    reader = RecordingReader(path, validate_crcs=False, skip_undecodable=True)
    it = iter(reader)
    try:
        next(it, None)
    except (KneerigError, OSError):
        return None
    finally:
        it.close()
    return reader.summary_counts()


class SampleBuffer:
    """Rows appended into preallocated arrays: ``time_s`` ``(n,)`` float64 s, ``values``
    ``(n, width)`` of ``dtype`` and, if ``codes``, an int8 ``(n,)`` label per row.

    ``capacity`` is an estimate (:func:`sample_capacity`); when it is too small the arrays grow
    by half, when much too large :meth:`arrays` trims them (one copy), so the returned arrays
    are the only large allocation in the common case of an exact estimate.
    """

    def __init__(self, capacity: int, width: int, *, dtype: Any = np.float64, codes: bool = False) -> None:
        capacity = max(int(capacity), 1)
        self.time_s = np.empty(capacity, dtype=np.float64)
        self.values = np.empty((capacity, width), dtype=dtype)
        self.codes = np.empty(capacity, dtype=np.int8) if codes else None
        self.n = 0

    def reserve(self, k: int) -> slice:
        """The slice of the next ``k`` rows (grown if needed); they count as filled."""
        need = self.n + k
        if need > self.time_s.shape[0]:
            cap = max(need, self.time_s.shape[0] + self.time_s.shape[0] // 2)
            self.time_s = np.resize(self.time_s, cap)
            self.values = np.resize(self.values, (cap, self.values.shape[1]))
            if self.codes is not None:
                self.codes = np.resize(self.codes, cap)
        sl = slice(self.n, need)
        self.n = need
        return sl

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        n = self.n
        trim = n < 0.9 * self.time_s.shape[0]

        def cut(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            return a[:n].copy() if trim else a[:n]

        return cut(self.time_s), cut(self.values), cut(self.codes)


def sample_capacity(counts: tuple[dict[str, int], int, int] | None, topic: str, *, block_samples: int,
                    period_ns: int, lo_ns: int | None = None, hi_ns: int | None = None) -> int:
    """Samples of ``topic`` at most in ``[lo_ns, hi_ns)``, from the summary's message count
    (:func:`sample_message_counts`) and, for a range, its length at ``period_ns``."""
    total = None
    if counts is not None and topic in counts[0]:
        total = counts[0][topic] * block_samples
    if lo_ns is not None or hi_ns is not None:
        first = counts[1] if counts is not None else None
        last = counts[2] + block_samples * period_ns if counts is not None else None
        a = lo_ns if first is None else max(lo_ns if lo_ns is not None else first, first)
        b = hi_ns if last is None else min(hi_ns if hi_ns is not None else last, last)
        if a is not None and b is not None:
            span = max(0, -((a - b) // period_ns)) + 1
            total = span if total is None else min(total, span)
    return total if total is not None else 1 << 16


def read_samples(path: str | os.PathLike[str], topic: str, *, start_ns: int, lo_ns: int | None = None,
                 hi_ns: int | None = None, dtype: Any = np.float64, validate_crcs: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, ReadReport]:
    """Every sample of ``topic`` with ``lo_ns <= t < hi_ns``: ``(time_s (n,), volts (n, c), report)``.

    ``time_s`` is float64 s from ``start_ns`` (the integer difference formed first); volts are
    stored as ``dtype`` in arrays filled in place (:class:`SampleBuffer`), so the peak memory is
    about the result's. Undecodable content is skipped and counted in ``report``.
    """
    reader = RecordingReader(path, validate_crcs=validate_crcs, skip_undecodable=True)
    buf: SampleBuffer | None = None
    it = iter(reader)
    try:
        for item in it:
            if type(item) is not tuple or item[0] != topic:
                continue
            block = item[1]
            if hi_ns is not None and block.t0_ns >= hi_ns:
                break  # the blocks of a topic are in time order
            t = block.times_ns()
            i0 = 0 if lo_ns is None else int(np.searchsorted(t, lo_ns, side="left"))
            i1 = t.shape[0] if hi_ns is None else int(np.searchsorted(t, hi_ns, side="left"))
            if buf is None:
                buf = SampleBuffer(sample_capacity(reader.summary_counts(), topic, block_samples=block.n_samples,
                                                   period_ns=max(1, block.period_ns), lo_ns=lo_ns,
                                                   hi_ns=hi_ns), block.volts.shape[1], dtype=dtype)
            if i1 <= i0:
                continue
            sl = buf.reserve(i1 - i0)
            np.subtract(t[i0:i1], np.int64(start_ns), out=t[i0:i1])
            np.divide(t[i0:i1], 1e9, out=buf.time_s[sl])
            buf.values[sl] = block.volts[i0:i1]
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()
    if buf is None:
        width = len(reader.channels[topic].channel_names) if topic in reader.channels else 0
        return np.empty(0), np.empty((0, width or 6), dtype=dtype), reader.report
    t_s, values, _ = buf.arrays()
    return t_s, values, reader.report


__all__ = [
    "MetadataRecord",
    "ChannelInfo",
    "ReadReport",
    "TopicCounts",
    "KNEERIG_TOPICS",
    "RecordingHeader",
    "RecordingReader",
    "read_header",
    "read_events",
    "times_s",
    "read_all_samples",
    "read_samples",
    "sample_message_counts",
    "sample_capacity",
    "SampleBuffer",
]
