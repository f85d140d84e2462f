"""Salvage a damaged or cut-off recording: a tolerant MCAP walker and ``kneerig recover``.

:func:`salvage_walk` reads an MCAP file's top-level records in file order with bounded memory
(the file is memory-mapped; one chunk is decompressed at a time) and never stops at damage: a
chunk whose CRC does not match, that does not decompress, or whose records do not parse is
skipped *whole* (none of its messages are trusted) and reported as a :class:`Damage`; after
garbage (a record header that cannot be right) it resynchronizes on the next chunk whose
uncompressed CRC is present and matches, so an intact chunk after a damaged region is kept only
when its integrity is proven. The summary section is read from the footer when the file has
one (its schemas and channels serve messages whose channel record was lost; its statistics give
exact lost counts).

:func:`recover_file` rewrites everything readable -- header, metadata records, schemas, channels,
every message of every intact chunk -- into a complete, indexed MCAP (zstd chunks, summary,
footer), written to a temporary file beside the output and moved into place with
:func:`os.replace`. It never invents a ``session_end`` event.

Exit codes of ``kneerig recover`` (the Go ``mcap recover`` tool's): 0 nothing in the input was
lost (a file merely cut off at a record boundary loses nothing that reached the disk); 3
something was (a damaged or partial chunk, garbage, sequence gaps); 1 nothing could be read.

Times are integer ns (MCAP ``log_time``); reports give seconds from the session start.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kneerig.errors import BadFileError, BadInputError, DamagedRecordingError, OutputExistsError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_U64 = struct.Struct("<Q")
_MAX_CHUNK_UNCOMPRESSED = 1 << 30  # refuse to inflate a chunk claiming more (damage)

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0B, 0x0C, 0x0D, 0x0E, 0x0F
KNOWN_OPS = frozenset(range(0x01, 0x10))
DATA_OPS = frozenset({OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_METADATA, OP_ATTACHMENT})

# a zstd / lz4 chunk record: opcode, length, 3 x u64 + u32 of header, then the compression string
_CHUNK_SIGNATURES = (b"\x04\x00\x00\x00zstd", b"\x03\x00\x00\x00lz4")
_SIG_OFFSET = 9 + 8 + 8 + 8 + 4


class NothingRecoverableError(DamagedRecordingError):
    """Nothing at all could be read from the input (``kneerig recover`` exit 1)."""

    exit_code = 1


@dataclass(slots=True)
class Damage:
    """One unreadable region of the file.

    Attributes
    ----------
    kind : str
        ``crc_mismatch``, ``chunk_undecodable``, ``record_undecodable``, ``garbage``,
        ``truncated`` (cut off inside a record), ``summary_damaged``.
    offset : int
        Byte offset where the region starts.
    end : int
        Byte offset where reading resumed (or the file size).
    detail : str
        One line.
    t_start_ns, t_end_ns : int or None
        Time range of the messages lost (from the chunk header, when it is readable).
    lost_messages : dict
        Channel id -> messages lost, when countable (message index records after the chunk).
    data : bool
        True if data (messages, metadata, schemas, channels) may be lost; False for index or
        summary records only.
    """

    kind: str
    offset: int
    end: int
    detail: str
    t_start_ns: int | None = None
    t_end_ns: int | None = None
    lost_messages: dict[int, int] = field(default_factory=dict)
    data: bool = True


@dataclass(slots=True)
class WalkState:
    """What :func:`salvage_walk` found besides the items it yields."""

    file_bytes: int = 0
    magic_ok: bool = False
    header: Any = None
    has_data_end: bool = False
    has_footer: bool = False
    summary_ok: bool = False
    data_crc_stored: int | None = None
    data_crc_computed: int | None = None
    statistics: Any = None  # mcap Statistics from a valid summary
    summary_schemas: dict[int, Any] = field(default_factory=dict)
    summary_channels: dict[int, Any] = field(default_factory=dict)
    chunks_ok: int = 0
    chunks_bad: int = 0
    damage: list[Damage] = field(default_factory=list)
    cut_off_at: int | None = None  # the file ends inside a record at this offset

    @property
    def data_lost(self) -> bool:
        return any(d.data for d in self.damage)


def _parse_chunk(body: bytes | memoryview, *, validate_crc: bool = True
                 ) -> tuple[list[tuple[int, Any]], dict[str, int]]:
    """Decompress and parse one chunk body; ``ValueError`` (one line) on any damage.

    Returns the chunk's records ``[(opcode, record)]`` (schemas, channels, messages) and its
    header fields (``start``, ``end``, ``crc``).
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message, Schema

    import io

    if len(body) < 8 + 8 + 8 + 4 + 4:
        raise ValueError("chunk header is incomplete")
    start, end, usize = struct.unpack_from("<QQQ", body, 0)
    (crc,) = struct.unpack_from("<I", body, 24)
    (clen,) = struct.unpack_from("<I", body, 28)
    pos = 32
    if clen > 16 or pos + clen + 8 > len(body):
        raise ValueError(f"chunk compression name length {clen} is impossible")
    compression = bytes(body[pos:pos + clen]).decode("ascii", errors="replace")
    pos += clen
    (rlen,) = _U64.unpack_from(body, pos)
    pos += 8
    if pos + rlen != len(body):
        raise ValueError(f"chunk records length {rlen} does not match the record ({len(body) - pos})")
    head = {"start": start, "end": end, "crc": crc}
    if usize > _MAX_CHUNK_UNCOMPRESSED:
        raise ValueError(f"chunk claims {usize} uncompressed bytes")
    raw = bytes(body[pos:pos + rlen])
    try:
        if compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=max(int(usize), 1))
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(raw)
        elif compression == "":
            data = raw
        else:
            raise ValueError(f"unknown chunk compression {compression!r}")
    except ValueError:
        raise
    except Exception as error:  # noqa: BLE001 - any decompression failure is damage
        raise ValueError(f"chunk does not decompress ({type(error).__name__})") from None
    if len(data) != usize:
        raise ValueError(f"chunk inflates to {len(data)} bytes, header says {usize}")
    if validate_crc and crc != 0:
        got = zlib.crc32(data)
        if got != crc:
            raise _CRCError(f"chunk CRC mismatch (stored {crc:#010x}, computed {got:#010x})")
    records: list[tuple[int, Any]] = []
    p = 0
    n = len(data)
    while p < n:
        if p + 9 > n:
            raise ValueError("chunk ends inside a record header")
        op, length = _HEAD.unpack_from(data, p)
        p += 9
        if p + length > n:
            raise ValueError(f"chunk record (opcode 0x{op:02x}) overruns the chunk")
        rec_body = data[p:p + length]
        p += length
        try:
            stream = ReadDataStream(io.BytesIO(rec_body))
            if op == OP_MESSAGE:
                records.append((op, Message.read(stream, length)))
            elif op == OP_SCHEMA:
                records.append((op, Schema.read(stream)))
            elif op == OP_CHANNEL:
                records.append((op, Channel.read(stream)))
            # other opcodes inside a chunk are not defined by MCAP v0: skipped
        except Exception as error:  # noqa: BLE001
            raise ValueError(f"chunk record (opcode 0x{op:02x}) does not parse "
                             f"({type(error).__name__})") from None
    return records, head


class _CRCError(ValueError):
    pass


def _read_summary(mm: Any, size: int, state: WalkState) -> None:
    """Read the summary section through the footer, if there is one and its CRC matches."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema, Statistics

    import io

    foot_len = 9 + 20
    if size < 8 + foot_len + 8 or bytes(mm[size - 8:size]) != MCAP_MAGIC:
        return
    fpos = size - 8 - foot_len
    op, length = _HEAD.unpack_from(mm, fpos)
    if op != OP_FOOTER or length != 20:
        return
    summary_start, _offsets_start, summary_crc = struct.unpack_from("<QQI", mm, fpos + 9)
    if summary_start == 0:
        return
    if not 8 <= summary_start <= fpos:
        state.damage.append(Damage("summary_damaged", fpos, size,
                                   f"footer points to summary at byte {summary_start}, outside the file",
                                   data=False))
        return
    if summary_crc:
        got = zlib.crc32(mm[summary_start:fpos + 9 + 16])
        if got != summary_crc:
            state.damage.append(Damage("summary_damaged", summary_start, fpos,
                                       f"summary CRC mismatch (stored {summary_crc:#010x}, "
                                       f"computed {got:#010x})", data=False))
            return
    p = summary_start
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    stats = None
    try:
        while p < fpos:
            op, length = _HEAD.unpack_from(mm, p)
            if p + 9 + length > fpos:
                raise ValueError("summary record overruns the footer")
            stream = ReadDataStream(io.BytesIO(bytes(mm[p + 9:p + 9 + length])))
            if op == OP_SCHEMA:
                rec = Schema.read(stream)
                schemas[rec.id] = rec
            elif op == OP_CHANNEL:
                rec = Channel.read(stream)
                channels[rec.id] = rec
            elif op == OP_STATISTICS:
                stats = Statistics.read(stream)
            p += 9 + length
    except Exception as error:  # noqa: BLE001
        state.damage.append(Damage("summary_damaged", p, fpos,
                                   f"summary record at byte {p} does not parse ({type(error).__name__})",
                                   data=False))
        return
    state.summary_ok = True
    state.summary_schemas, state.summary_channels, state.statistics = schemas, channels, stats


def _resync(mm: Any, start: int, size: int) -> int | None:
    """Offset of the next chunk record at or after ``start`` whose CRC is present and matches."""
    best: list[int] = []
    for sig in _CHUNK_SIGNATURES:
        p = start + _SIG_OFFSET
        while True:
            hit = mm.find(sig, p)
            if hit < 0:
                break
            cand = hit - _SIG_OFFSET
            p = hit + 1
            if cand < start or mm[cand] != OP_CHUNK:
                continue
            (length,) = _U64.unpack_from(mm, cand + 1)
            if cand + 9 + length > size:
                continue
            (crc,) = struct.unpack_from("<I", mm, cand + 9 + 24)
            if crc == 0:
                continue  # integrity cannot be proven: not a safe resync point
            try:
                _parse_chunk(memoryview(mm)[cand + 9:cand + 9 + length])
            except ValueError:
                continue
            best.append(cand)
            break
    return min(best) if best else None


def salvage_walk(path: str | os.PathLike[str], state: WalkState, *, validate_crcs: bool = True
                 ) -> Iterator[tuple[int, Any]]:
    """Yield ``(opcode, record)`` for every readable data record, in file order.

    Records yielded: ``OP_HEADER`` (Header), ``OP_METADATA`` (Metadata), ``OP_SCHEMA``,
    ``OP_CHANNEL`` and ``OP_MESSAGE`` (from intact chunks, or top-level), ``OP_ATTACHMENT`` is
    skipped. Damage is appended to ``state.damage``; nothing raises for bad bytes.

    Raises
    ------
    BadFileError
        The path cannot be opened (missing, a directory, unreadable).
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Header, Message, Metadata, MessageIndex, Schema

    import io

    from acquisition.reader import open_recording_file

    p = Path(path)
    fh = open_recording_file(p)
    with fh:
        size = os.fstat(fh.fileno()).st_size
        state.file_bytes = size
        if size == 0:
            return
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield from _walk(mm, size, state, validate_crcs, ReadDataStream, io,
                             (Channel, Header, Message, Metadata, MessageIndex, Schema))
        finally:
            try:
                mm.close()
            except BufferError:  # pragma: no cover - a caller still holds a view; GC closes it
                pass


def _walk(mm: Any, size: int, state: WalkState, validate_crcs: bool, ReadDataStream: Any, io: Any,
          classes: tuple) -> Iterator[tuple[int, Any]]:
    Channel, Header, Message, Metadata, MessageIndex, Schema = classes
    _read_summary(mm, size, state)
    state.magic_ok = bytes(mm[:8]) == MCAP_MAGIC
    pos = 8
    crc = zlib.crc32(mm[:8])
    if not state.magic_ok:
        nxt = _resync(mm, 0, size)
        state.damage.append(Damage("garbage", 0, nxt if nxt is not None else size,
                                   "the file does not start with the MCAP magic"))
        if nxt is None:
            return
        pos = nxt
        crc = None
    last_chunk_damage: Damage | None = None
    in_summary = False
    while pos < size:
        if size - pos < 9:
            state.cut_off_at = pos
            op = mm[pos]
            state.damage.append(Damage("truncated", pos, size,
                                       f"cut off inside a record header at byte {pos}",
                                       data=op in DATA_OPS and not in_summary))
            return
        op, length = _HEAD.unpack_from(mm, pos)
        end = pos + 9 + length
        if op not in KNOWN_OPS or end > size:
            plausible_cut = op in KNOWN_OPS and length < (1 << 40)
            if plausible_cut and op == OP_CHUNK and size - pos >= 9 + 24:
                t0, t1 = struct.unpack_from("<QQ", mm, pos + 9)
            else:
                t0 = t1 = None
            nxt = _resync(mm, pos + 1, size)
            if nxt is None and plausible_cut:
                state.cut_off_at = pos
                state.damage.append(Damage(
                    "truncated", pos, size,
                    f"cut off inside a record (opcode 0x{op:02x}, {length} bytes) at byte {pos}; "
                    f"{size - pos} bytes remain", t_start_ns=t0, t_end_ns=t1,
                    data=op in DATA_OPS and not in_summary))
                return
            state.damage.append(Damage(
                "garbage", pos, nxt if nxt is not None else size,
                f"unreadable bytes at {pos}" + (f" (opcode 0x{op:02x}, length {length})")
                + (f"; resynchronized at the intact chunk at byte {nxt}" if nxt is not None else
                   "; no intact chunk after it"), data=not in_summary))
            last_chunk_damage = None
            if nxt is None:
                return
            pos = nxt
            crc = None  # the data CRC cannot be checked across garbage
            continue
        body = memoryview(mm)[pos + 9:end]
        if crc is not None and not state.has_data_end and op != OP_DATA_END:
            crc = zlib.crc32(body, zlib.crc32(mm[pos:pos + 9], crc))
        try:
            if op == OP_CHUNK:
                last_chunk_damage = None
                try:
                    records, _head = _parse_chunk(body, validate_crc=validate_crcs)
                except ValueError as error:
                    t0 = t1 = None
                    if len(body) >= 16:
                        t0, t1 = struct.unpack_from("<QQ", body, 0)
                    kind = "crc_mismatch" if isinstance(error, _CRCError) else "chunk_undecodable"
                    last_chunk_damage = Damage(kind, pos, end, f"chunk at byte {pos}: {error}",
                                               t_start_ns=t0, t_end_ns=t1)
                    state.damage.append(last_chunk_damage)
                    state.chunks_bad += 1
                else:
                    state.chunks_ok += 1
                    yield from records
            elif op == OP_MESSAGE_INDEX:
                if last_chunk_damage is not None:
                    idx = MessageIndex.read(ReadDataStream(io.BytesIO(bytes(body))))
                    lost = last_chunk_damage.lost_messages
                    lost[idx.channel_id] = lost.get(idx.channel_id, 0) + len(idx.records)
            elif op == OP_DATA_END:
                state.has_data_end = True
                in_summary = True
                if len(body) >= 4:
                    (state.data_crc_stored,) = struct.unpack_from("<I", body, 0)
                state.data_crc_computed = crc
            elif op == OP_FOOTER:
                state.has_footer = True
                if end + 8 > size or bytes(mm[end:end + 8]) != MCAP_MAGIC:
                    state.damage.append(Damage("truncated", end, size,
                                               "footer not followed by the closing magic", data=False))
                return
            elif in_summary:
                pass  # summary records were read through the footer (when it is valid)
            elif op == OP_HEADER:
                state.header = Header.read(ReadDataStream(io.BytesIO(bytes(body))))
                yield (op, state.header)
            elif op == OP_METADATA:
                yield (op, Metadata.read(ReadDataStream(io.BytesIO(bytes(body)))))
            elif op == OP_SCHEMA:
                yield (op, Schema.read(ReadDataStream(io.BytesIO(bytes(body)))))
            elif op == OP_CHANNEL:
                yield (op, Channel.read(ReadDataStream(io.BytesIO(bytes(body)))))
            elif op == OP_MESSAGE:
                yield (op, Message.read(ReadDataStream(io.BytesIO(bytes(body))), length))
        except Exception as error:  # noqa: BLE001 - a record that does not parse is damage
            if isinstance(error, GeneratorExit):  # pragma: no cover
                raise
            state.damage.append(Damage("record_undecodable", pos, end,
                                       f"record (opcode 0x{op:02x}) at byte {pos} does not parse "
                                       f"({type(error).__name__})",
                                       data=op in DATA_OPS and not in_summary))
        pos = end
    if not state.has_footer and state.cut_off_at is None:
        state.cut_off_at = size  # ends at a record boundary: cut off, nothing partial


# --------------------------------------------------------------------------------------------
# recover
# --------------------------------------------------------------------------------------------
@dataclass(slots=True)
class TopicTally:
    """Per-topic counts of a recovery (blocks = messages)."""

    blocks: int = 0
    samples: int = 0
    lost_blocks: int = 0
    lost_samples: int = 0
    first_t_ns: int | None = None
    end_t_ns: int | None = None
    last_sequence: int = -1
    gap_ranges: list[tuple[int, int, int]] = field(default_factory=list)  # (t_from, t_to, blocks)


@dataclass(slots=True)
class RecoveryResult:
    """What :func:`recover_file` did. ``exit_code`` 0, 3 (or 1 via an error)."""

    source: str
    output: str
    state: WalkState
    topics: dict[str, TopicTally]
    n_metadata: int
    metadata_names: list[str]
    n_events: int
    session_end: bool
    session_start_ns: int | None
    lost_unknown_channel: int
    undecodable_messages: int
    counts_by_channel: dict[int, int] | None = None  # input channel id -> messages recovered

    @property
    def lost(self) -> bool:
        stats = self.state.statistics if self.state.summary_ok else None
        if stats is not None and self.counts_by_channel is not None:
            # a valid summary tells exactly what the file held: compare, record for record
            held = dict(stats.channel_message_counts)
            return (any(self.counts_by_channel.get(cid, 0) < n for cid, n in held.items())
                    or self.n_metadata < stats.metadata_count
                    or self.lost_unknown_channel > 0 or self.undecodable_messages > 0)
        return (self.state.data_lost or self.lost_unknown_channel > 0 or self.undecodable_messages > 0
                or any(t.lost_blocks for t in self.topics.values()))

    @property
    def exit_code(self) -> int:
        return 3 if self.lost else 0

    def _s(self, t_ns: int | None) -> str:
        if t_ns is None:
            return "?"
        base = self.session_start_ns if self.session_start_ns is not None else 0
        return f"{(t_ns - base) / 1e9:.3f}"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready account (times in s from the session start)."""
        return {
            "source": self.source,
            "output": self.output,
            "exit_code": self.exit_code,
            "lost": self.lost,
            "session_end": self.session_end,
            "cut_off": not self.session_end,
            "chunks_read": self.state.chunks_ok,
            "chunks_damaged": self.state.chunks_bad,
            "metadata_records": self.metadata_names,
            "events": self.n_events,
            "damage": [{"kind": d.kind, "offset": d.offset, "end": d.end, "detail": d.detail,
                        "t_start_s": None if d.t_start_ns is None else float(self._s(d.t_start_ns)),
                        "t_end_s": None if d.t_end_ns is None else float(self._s(d.t_end_ns)),
                        "data": d.data} for d in self.state.damage],
            "topics": {t: {"blocks": c.blocks, "samples": c.samples, "lost_blocks": c.lost_blocks,
                           "lost_samples": c.lost_samples,
                           "t_start_s": None if c.first_t_ns is None else float(self._s(c.first_t_ns)),
                           "t_end_s": None if c.end_t_ns is None else float(self._s(c.end_t_ns))}
                       for t, c in self.topics.items()},
            "messages_on_unknown_channels": self.lost_unknown_channel,
            "undecodable_messages": self.undecodable_messages,
        }

    def lines(self) -> list[str]:
        """The human-readable account printed by ``kneerig recover``."""
        st = self.state
        out = [f"recovered {self.source} -> {self.output}: {st.chunks_ok} chunk(s) read, "
               f"{st.chunks_bad} damaged chunk(s) skipped, {len(self.metadata_names)} metadata "
               f"record(s) ({', '.join(self.metadata_names) or 'none'}), {self.n_events} event(s)"]
        for d in st.damage:
            rng = (f" (t={self._s(d.t_start_ns)}..{self._s(d.t_end_ns)} s)"
                   if d.t_start_ns is not None else "")
            out.append(f"  {'LOST' if d.data else 'skipped'}: {d.kind}{rng}: {d.detail}")
        for topic, c in self.topics.items():
            line = (f"  {topic}: recovered {c.blocks} blocks, {c.samples} samples "
                    f"(t={self._s(c.first_t_ns)}..{self._s(c.end_t_ns)} s)")
            if c.lost_blocks:
                line += f"; lost {c.lost_blocks} blocks, about {c.lost_samples} samples"
                for a, b, n in c.gap_ranges[:5]:
                    line += f"; gap t={self._s(a)}..{self._s(b)} s ({n} blocks)"
                if len(c.gap_ranges) > 5:
                    line += f"; and {len(c.gap_ranges) - 5} more gaps"
            out.append(line)
        if self.lost_unknown_channel:
            out.append(f"  LOST: {self.lost_unknown_channel} message(s) on channels whose definition "
                       "was lost")
        if self.undecodable_messages:
            out.append(f"  LOST: {self.undecodable_messages} message(s) that do not decode")
        if st.cut_off_at is not None and not st.has_footer:
            out.append(f"  the input has no footer: cut off at byte {st.cut_off_at} of {st.file_bytes}")
        if not self.session_end:
            out.append("  the session was cut off: no session_end event (none was added)")
        out.append("  something was lost (exit 3)" if self.lost else "  nothing was lost (exit 0)")
        return out


def _check_paths(src: Path, dst: Path, force: bool) -> tuple[Any, Path]:
    """Check the input; check, lock and stage ``--out`` (:mod:`kneerig.outputs`): (tx, tmp)."""
    from kneerig.outputs import OutputTransaction

    if not src.exists():
        raise BadFileError(f"{src} does not exist")
    if src.is_dir():
        raise BadFileError(f"{src} is a directory, not a recording")
    tx = OutputTransaction(inputs=[("DAMAGED", str(src))], force=force)
    try:
        return tx, Path(tx.path("--out", dst))
    except BaseException:
        tx.close()
        raise


def recover_file(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
                 force: bool = False) -> RecoveryResult:
    """Rewrite everything readable of ``source`` into a complete MCAP at ``output``.

    Parameters
    ----------
    source
        The damaged or cut-off recording (never modified).
    output
        The recovered file; written to a temporary file in the same directory, then
        :func:`os.replace` d into place.
    force
        Overwrite an existing ``output``.

    Returns
    -------
    RecoveryResult
        ``exit_code`` 0 (nothing lost) or 3 (something lost).

    Raises
    ------
    NothingRecoverableError
        Not one record could be read (exit 1); nothing is written.
    BadInputError
        Bad paths (exit 2).
    """
    from mcap.writer import CompressionType, Writer

    from acquisition import recording_format as rf
    from acquisition.writer import DEFAULT_CHUNK_BYTES

    src, dst = Path(source), Path(output)
    tx, tmp = _check_paths(src, dst, force)
    state = WalkState()
    topics: dict[str, TopicTally] = {}
    schemas_src: dict[int, Any] = {}
    channels_src: dict[int, Any] = {}
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    channel_topic: dict[int, str] = {}
    metadata_names: list[str] = []
    n_events = 0
    session_end = False
    session_start_ns: int | None = None
    block_samples: int | None = None
    lost_unknown = 0
    undecodable = 0
    n_items = 0
    per_channel: dict[int, int] = {}
    writer: Any = None
    try:
        out = open(tmp, "wb")
    except OSError as error:
        tx.close()
        raise BadInputError(f"cannot write {tmp}: {error.strerror}") from None

    def start_writer(profile: str, library: str) -> None:
        nonlocal writer
        writer = Writer(out, chunk_size=DEFAULT_CHUNK_BYTES, compression=CompressionType.ZSTD,
                        enable_crcs=True, enable_data_crcs=True)
        writer.start(profile=profile, library=library)

    def out_channel(cid: int) -> int | None:
        if cid in channel_map:
            return channel_map[cid]
        ch = channels_src.get(cid) or state.summary_channels.get(cid)
        if ch is None:
            return None
        sid = 0
        if ch.schema_id:
            if ch.schema_id not in schema_map:
                sc = schemas_src.get(ch.schema_id) or state.summary_schemas.get(ch.schema_id)
                if sc is None:
                    return None
                schema_map[ch.schema_id] = writer.register_schema(sc.name, sc.encoding, sc.data)
            sid = schema_map[ch.schema_id]
        channel_map[cid] = writer.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
        channel_topic[cid] = ch.topic
        return channel_map[cid]

    try:
        with out:
            for op, rec in salvage_walk(src, state):
                if writer is None:
                    if op == OP_HEADER:
                        start_writer(rec.profile, rec.library)
                        continue
                    start_writer("kneerig", "kneerig recover")
                if op == OP_HEADER:
                    continue
                n_items += 1
                if op == OP_METADATA:
                    if rec.name in metadata_names:
                        continue
                    metadata_names.append(rec.name)
                    writer.add_metadata(rec.name, dict(rec.metadata))
                    if rec.name == rf.METADATA_SESSION:
                        try:
                            import json

                            doc = json.loads(rec.metadata.get(rf.METADATA_JSON_KEY, ""))
                            session_start_ns = int(doc["start_ns"])
                            block_samples = int(doc["block_samples"])
                        except Exception:  # noqa: BLE001 - a session without these is still copied
                            pass
                elif op == OP_SCHEMA:
                    schemas_src.setdefault(rec.id, rec)
                elif op == OP_CHANNEL:
                    channels_src.setdefault(rec.id, rec)
                    out_channel(rec.id)  # keep the input's channel order
                elif op == OP_MESSAGE:
                    cid = out_channel(rec.channel_id)
                    if cid is None:
                        lost_unknown += 1
                        continue
                    topic = channel_topic[rec.channel_id]
                    if topic in rf.SAMPLE_TOPICS:
                        try:
                            block = rf.decode_sample_block(rec.data)
                        except Exception:  # noqa: BLE001
                            undecodable += 1
                            continue
                        c = topics.setdefault(topic, TopicTally())
                        if c.last_sequence >= 0 and block.sequence > c.last_sequence + 1:
                            missing = block.sequence - c.last_sequence - 1
                            c.lost_blocks += missing
                            c.gap_ranges.append((c.end_t_ns or block.t0_ns, block.t0_ns, missing))
                        c.last_sequence = max(c.last_sequence, block.sequence)
                        c.blocks += 1
                        c.samples += block.n_samples
                        if c.first_t_ns is None:
                            c.first_t_ns = block.t0_ns
                        c.end_t_ns = block.t0_ns + block.n_samples * block.period_ns
                    elif topic == rf.TOPIC_EVENTS:
                        try:
                            ev = rf.decode_event(rec.data)
                        except Exception:  # noqa: BLE001
                            undecodable += 1
                            continue
                        n_events += 1
                        session_end |= ev.kind == "session_end"
                    writer.add_message(cid, log_time=rec.log_time, data=rec.data,
                                       publish_time=rec.publish_time, sequence=rec.sequence)
                    per_channel[rec.channel_id] = per_channel.get(rec.channel_id, 0) + 1
            if n_items == 0:
                raise NothingRecoverableError(
                    f"nothing could be read from {src}"
                    + (f" ({state.damage[0].detail})" if state.damage else " (empty file)"))
            for topic in rf.SAMPLE_TOPICS:  # every sample channel keeps its definition
                for cid, ch in {**state.summary_channels, **channels_src}.items():
                    if ch.topic == topic and cid not in channel_map:
                        out_channel(cid)
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
        _tally_lost(state, topics, channel_topic, channels_src, block_samples)
        tx.commit()
    except OSError as error:
        from kneerig.outputs import OUTPUT_ERRNOS, write_error

        if error.errno in OUTPUT_ERRNOS:  # the output's disk, not the input
            raise write_error("--out", str(dst), error) from None
        raise
    finally:
        tx.close()  # removes the temporary file unless committed
    return RecoveryResult(source=str(src), output=str(dst), state=state, topics=topics,
                          n_metadata=len(metadata_names), metadata_names=metadata_names,
                          n_events=n_events, session_end=session_end,
                          session_start_ns=session_start_ns, lost_unknown_channel=lost_unknown,
                          undecodable_messages=undecodable, counts_by_channel=per_channel)


def _tally_lost(state: WalkState, topics: dict[str, TopicTally], channel_topic: dict[int, str],
                channels_src: dict[int, Any], block_samples: int | None) -> None:
    """Lost blocks per topic: exact from a valid summary's statistics, else from sequence gaps
    and the message indexes of damaged chunks (whichever counts more)."""
    names = {cid: ch.topic for cid, ch in {**state.summary_channels, **channels_src}.items()}
    names.update(channel_topic)
    from_index: dict[str, int] = {}
    for d in state.damage:
        for cid, n in d.lost_messages.items():
            if cid in names:
                from_index[names[cid]] = from_index.get(names[cid], 0) + n
    stats = state.statistics if state.summary_ok else None
    for topic in set(from_index) | set(topics):
        if topic not in topics and topic not in ("/isl/potentiometers", "/loadcell/bridges"):
            continue
        c = topics.setdefault(topic, TopicTally())
        if stats is not None:
            total = sum(n for cid, n in stats.channel_message_counts.items() if names.get(cid) == topic)
            c.lost_blocks = max(total - c.blocks, c.lost_blocks)
        else:
            c.lost_blocks = max(c.lost_blocks, from_index.get(topic, 0))
    for c in topics.values():
        per = block_samples or (c.samples // c.blocks if c.blocks else 0)
        c.lost_samples = c.lost_blocks * per


__all__ = [
    "Damage",
    "WalkState",
    "NothingRecoverableError",
    "RecoveryResult",
    "TopicTally",
    "salvage_walk",
    "recover_file",
]
