"""The one reader of kneerig recordings (``recordings/README.md``): streaming, bounded memory.

:class:`RecordingReader` walks the MCAP file's top-level records once, in file order, holding at
most one chunk in memory, and yields decoded items:

- :class:`MetadataRecord` (``name``, ``data``: the record's JSON document as a dict);
- :class:`~acquisition.recording_format.ProtocolEvent` from ``/protocol/events``;
- ``(topic, SampleBlock)`` tuples from the sample topics (``SampleBlock.volts`` shape
  ``(n_samples, n_channels)``, V; decoded by the fast path ``decode_sample_block``).

It works on complete files and on files cut off without footer/summary (a live rig killed mid
session). After (or during) the iteration :attr:`RecordingReader.report` tells what was read and
whether the file is complete. A damaged file (bad CRC with ``validate_crcs=True``, garbage,
undecodable message) stops the iteration at the first unreadable point; ``strict=True`` then
raises :class:`~kneerig.errors.DamagedRecordingError`, otherwise the report says where and why.
With ``skip_undecodable=True`` (the reduction's choice) a message or metadata record whose
*content* does not decode -- a sample block, a protocol event, a metadata document that is not
JSON, a message on an unknown channel -- is skipped and counted in the report instead, and the
pass goes on; damage to the file's framing (CRC mismatch, garbage, cut off) still stops it.
Only :class:`~kneerig.errors.RecordingError` and its subclasses escape, with one-line messages
naming the file.

Times stay integer nanoseconds here. :func:`times_s` is the one explicit conversion to float64
seconds relative to the session start, for the reduction to call.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np

from acquisition import recording_format as rf
from kneerig.errors import DamagedRecordingError, RecordingError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_MAX_RECORD_BYTES = 1 << 30

# MCAP opcodes (mcap.opcode.Opcode values)
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_METADATA, _OP_DATA_END = 0x06, 0x0C, 0x0F
_SUMMARY_OPS = {0x07, 0x08, 0x0A, 0x0B, 0x0D, 0x0E}  # indexes, statistics, summary offsets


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


@dataclass(slots=True)
class TopicCounts:
    """Running counts of one sample topic."""

    blocks: int = 0
    samples: int = 0
    gaps: int = 0
    first_t_ns: int | None = None
    end_t_ns: int | None = None  # time just after the last sample (t0 + n*period)
    last_sequence: int = -1


@dataclass(slots=True)
class ReadReport:
    """What a pass over a recording found. Filled as the iteration proceeds."""

    path: str
    has_footer: bool = False
    has_summary: bool = False
    has_data_end: bool = False
    session_end: rf.ProtocolEvent | None = None
    n_events: int = 0
    topics: dict[str, TopicCounts] = field(default_factory=dict)
    metadata_names: list[str] = field(default_factory=list)
    truncated: bool = False
    problem: str | None = None  # first unreadable point (damage or truncation), one line
    readable_bytes: int = 0  # offset of the end of the last fully read record
    file_bytes: int = 0
    finished: bool = False  # the pass reached the end (or the first unreadable point)
    # skipped with skip_undecodable=True (otherwise the first of them stops the pass)
    bad_blocks: int = 0  # sample blocks that do not decode
    bad_events: int = 0  # protocol events that do not decode
    bad_metadata: int = 0  # metadata records without a JSON document
    unknown_channel_messages: int = 0  # messages on a channel id never declared

    @property
    def complete(self) -> bool:
        """Footer and summary present, a ``session_end`` event seen, nothing damaged."""
        return (self.finished and self.has_footer and self.has_summary
                and self.session_end is not None and self.problem is None)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (for ``kneerig info --json``)."""
        return {
            "path": self.path,
            "complete": self.complete,
            "has_footer": self.has_footer,
            "has_summary": self.has_summary,
            "truncated": self.truncated,
            "problem": self.problem,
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
        """Session start (``session["start_ns"]``), int ns since the epoch."""
        return int(self.session["start_ns"])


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


def open_recording_file(path: str | os.PathLike[str]) -> Any:
    """Open a recording for binary reading; one-line :class:`RecordingError` if it cannot be.

    The one place that turns a missing file, a directory or an OS error into the message every
    command (``info``, ``check``, ``recover``, ``identify``, ``replay``) prints.
    """
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise RecordingError(f"{os.fspath(path)}: cannot open recording: it does not exist") from None
    except IsADirectoryError:
        raise RecordingError(f"{os.fspath(path)}: cannot open recording: it is a directory") from None
    except OSError as error:
        raise RecordingError(f"{os.fspath(path)}: cannot open recording: {error.strerror}") from None


class RecordingReader:
    """A single streaming pass over one recording (iterate it once).

    Parameters
    ----------
    path
        The ``.mcap`` file.
    validate_crcs
        Check chunk CRCs and the data-section CRC (a mismatch is damage).
    strict
        Raise :class:`DamagedRecordingError` at the first unreadable point instead of stopping
        quietly (a file merely cut off at its end is also reported this way).
    include_simulation_truth
        Yield the ``simulation_truth`` metadata record too (the reduction leaves this False).
    skip_undecodable
        Skip (and count in :attr:`report`: ``bad_blocks``, ``bad_events``, ``bad_metadata``,
        ``unknown_channel_messages``) messages and metadata records whose content does not
        decode, instead of stopping there; see the module docstring.
    """

    def __init__(self, path: str | os.PathLike[str], *, validate_crcs: bool = False,
                 strict: bool = False, include_simulation_truth: bool = False,
                 skip_undecodable: bool = False) -> None:
        self.path = Path(path)
        self.validate_crcs = validate_crcs
        self.strict = strict
        self.include_simulation_truth = include_simulation_truth
        self.skip_undecodable = skip_undecodable
        self.report = ReadReport(path=str(self.path))
        self.channels: dict[str, ChannelInfo] = {}
        self.metadata: dict[str, dict[str, Any]] = {}
        self.library = ""
        self.profile = ""
        self._schemas: dict[int, str] = {}
        self._by_id: dict[int, ChannelInfo] = {}
        self._used = False

    # ----------------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Item]:
        if self._used:
            raise RecordingError(f"{self.path}: a RecordingReader can be iterated only once")
        self._used = True
        f = open_recording_file(self.path)
        with f:
            try:
                self.report.file_bytes = os.fstat(f.fileno()).st_size
            except OSError:  # pragma: no cover
                pass
            yield from self._walk(f)

    def _fail(self, problem: str, *, truncated: bool) -> None:
        self.report.problem = problem
        self.report.truncated = truncated
        self.report.finished = True
        if self.strict:
            raise DamagedRecordingError(f"{self.path}: {problem}")

    def _walk(self, f: io.BufferedReader) -> Iterator[Item]:
        rep = self.report
        crc = 0
        magic = f.read(8)
        if magic != MCAP_MAGIC:
            raise RecordingError(f"{self.path}: not an MCAP file (bad magic)")
        if self.validate_crcs:
            crc = zlib.crc32(magic)
        offset = 8
        rep.readable_bytes = offset
        while True:
            head = f.read(9)
            if not head:
                self._fail(f"cut off after {offset} bytes (no footer)", truncated=True)
                return
            if len(head) < 9:
                self._fail(f"cut off inside a record header at byte {offset}", truncated=True)
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            if length > _MAX_RECORD_BYTES or offset + 9 + length > rep.file_bytes > 0:
                beyond = offset + 9 + length > rep.file_bytes
                if beyond and length <= _MAX_RECORD_BYTES:
                    self._fail(f"cut off inside a record (opcode 0x{opcode:02x}) at byte {offset}",
                               truncated=True)
                else:
                    self._fail(f"garbage at byte {offset}: record length {length}", truncated=False)
                return
            body = f.read(length)
            if len(body) < length:
                self._fail(f"cut off inside a record (opcode 0x{opcode:02x}) at byte {offset}",
                           truncated=True)
                return
            if opcode == _OP_DATA_END:
                rep.has_data_end = True
                if self.validate_crcs and len(body) >= 4:
                    (stored,) = struct.unpack_from("<I", body)
                    if stored and stored != crc:
                        self._fail(f"data section CRC mismatch (stored {stored:#010x}, "
                                   f"computed {crc:#010x})", truncated=False)
                        return
            elif self.validate_crcs and not rep.has_data_end:
                crc = zlib.crc32(body, zlib.crc32(head, crc))
            try:
                items = list(self._decode_record(opcode, body))
            except RecordingError as error:
                msg = str(error)
                if msg.startswith(f"{self.path}: "):
                    msg = msg[len(str(self.path)) + 2:]
                self._fail(f"damaged record at byte {offset}: {msg}", truncated=False)
                return
            except Exception as error:  # noqa: BLE001 - any decode failure is damage, one line
                self._fail(f"damaged record (opcode 0x{opcode:02x}) at byte {offset}: "
                           f"{type(error).__name__}: {error}", truncated=False)
                return
            offset += 9 + length
            rep.readable_bytes = offset
            yield from items
            if opcode == _OP_FOOTER:
                rep.has_footer = True
                tail = f.read(8)
                if tail != MCAP_MAGIC:
                    if len(tail) < 8:
                        self._fail("cut off inside the closing magic", truncated=True)
                    else:
                        self._fail("footer not followed by the closing magic", truncated=False)
                    return
                rep.readable_bytes = offset + 8
                rep.finished = True
                return

    # ----------------------------------------------------------------------------------------
    def _decode_record(self, opcode: int, body: bytes) -> Iterator[Item]:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
        from mcap.stream_reader import CRCValidationError, breakup_chunk

        stream = ReadDataStream(io.BytesIO(body))
        if opcode == _OP_CHUNK:
            chunk = Chunk.read(stream)
            try:
                records = breakup_chunk(chunk, validate_crc=self.validate_crcs)
            except CRCValidationError as error:
                raise RecordingError(f"{self.path}: chunk {error}") from None
            for rec in records:
                if isinstance(rec, Message):
                    item = self._decode_message(rec)
                    if item is not None:
                        yield item
                elif isinstance(rec, Channel):
                    self._add_channel(rec)
                elif isinstance(rec, Schema):
                    self._schemas[rec.id] = rec.name
        elif opcode == _OP_MESSAGE:
            rec = Message.read(stream, len(body))
            item = self._decode_message(rec)
            if item is not None:
                yield item
        elif opcode == _OP_METADATA:
            meta = Metadata.read(stream)
            if meta.name in self.report.metadata_names:
                return
            self.report.metadata_names.append(meta.name)
            if rf.METADATA_JSON_KEY not in meta.metadata:
                if self.skip_undecodable:
                    self.report.bad_metadata += 1
                    return
                raise RecordingError(
                    f"{self.path}: metadata record {meta.name!r} has no {rf.METADATA_JSON_KEY!r} key")
            try:
                doc = json.loads(meta.metadata[rf.METADATA_JSON_KEY])
            except json.JSONDecodeError as error:
                if self.skip_undecodable:
                    self.report.bad_metadata += 1
                    return
                raise RecordingError(
                    f"{self.path}: metadata record {meta.name!r} is not JSON: {error}") from None
            if meta.name != rf.METADATA_SIMULATION_TRUTH or self.include_simulation_truth:
                self.metadata[meta.name] = doc
                yield MetadataRecord(name=meta.name, data=doc)
        elif opcode == _OP_SCHEMA:
            rec = Schema.read(stream)
            self._schemas[rec.id] = rec.name
            self.report.has_summary |= self.report.has_data_end
        elif opcode == _OP_CHANNEL:
            self._add_channel(Channel.read(stream))
            self.report.has_summary |= self.report.has_data_end
        elif opcode == _OP_HEADER:
            hdr = Header.read(stream)
            self.library, self.profile = hdr.library, hdr.profile
        elif opcode in _SUMMARY_OPS:
            if self.report.has_data_end:
                self.report.has_summary = True

    def _add_channel(self, ch: Any) -> None:
        if ch.id in self._by_id:
            return
        info = _parse_channel_metadata(ch, self._schemas.get(ch.schema_id, ""))
        self._by_id[ch.id] = info
        self.channels[info.topic] = info

    def _decode_message(self, msg: Any) -> Item | None:
        info = self._by_id.get(msg.channel_id)
        rep = self.report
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
            counts = rep.topics.setdefault(info.topic, TopicCounts())
            if block.sequence != counts.last_sequence + 1:
                counts.gaps += 1
            counts.last_sequence = block.sequence
            counts.blocks += 1
            counts.samples += block.n_samples
            if counts.first_t_ns is None:
                counts.first_t_ns = block.t0_ns
            counts.end_t_ns = block.t0_ns + block.n_samples * block.period_ns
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
    reader = RecordingReader(path, include_simulation_truth=include_simulation_truth)
    wanted = {rf.TOPIC_ISL, rf.TOPIC_LOADCELL, rf.TOPIC_EVENTS}
    for _ in reader:
        if (rf.METADATA_SESSION in reader.metadata and rf.METADATA_CALIBRATION in reader.metadata
                and wanted <= set(reader.channels)
                and (not include_simulation_truth
                     or rf.METADATA_SIMULATION_TRUTH in reader.metadata)):
            break
    for name in (rf.METADATA_SESSION, rf.METADATA_CALIBRATION):
        if name not in reader.metadata:
            raise RecordingError(f"{path}: no {name!r} metadata record at the start of the file")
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


def scan_recording(path: str | os.PathLike[str], *, validate_crcs: bool = False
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


__all__ = [
    "MetadataRecord",
    "ChannelInfo",
    "ReadReport",
    "TopicCounts",
    "RecordingHeader",
    "RecordingReader",
    "read_header",
    "scan_recording",
    "times_s",
    "read_all_samples",
]
