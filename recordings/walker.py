"""The one MCAP record walker under every reader (info, check, recover, identify, replay).

:func:`walk_records` reads a file's top-level records in file order with bounded memory (the
file is memory-mapped; the next few chunks are decompressed ahead on a thread of their own) and
yields ``(opcode, record)``
(``mcap.opcode.Opcode`` values, ``mcap.records`` objects) for every readable data record:
``HEADER``, ``METADATA``, ``SCHEMA``, ``CHANNEL``, ``MESSAGE`` (from intact chunks or top level).
What it finds besides the records goes into a :class:`WalkState`. Damage policy ``policy``:

* ``"skip"`` (skip and report; the default): a chunk whose CRC does not match, that does not
  decompress or whose records do not parse is skipped *whole* and reported as a :class:`Damage`
  with its byte range and (from the chunk header, when readable) its time range; after garbage
  it resynchronizes on the next chunk whose CRC is present and matches;
* ``"stop"``: the first damage to data is reported and the walk ends there;
* ``"strict"``: the first damage of any kind raises :class:`~kneerig.errors.DamagedRecordingError`.

With ``validate_crcs`` the data-section CRC is checked first (through the footer): when it
matches, every chunk is proven intact by it. Otherwise (a cut-off file, a mismatch) every
chunk's CRC is checked, and the message index records and chunk-header times are checked
against the chunk they describe, so that a
data-section CRC mismatch that no damaged chunk or index explains (a flipped bit in a metadata
record, e.g. the calibration) is reported as data damage (``Damage.kind == "data_crc_mismatch"``,
``data=True``).

:func:`classify` is the one classification of a file (``complete``, ``cut_off``, ``damaged``,
``not_kneerig``) that ``info``, ``check``, ``identify`` and ``replay`` report.
:class:`SequenceTracker` is the one per-topic block-sequence/gap tracker and
:class:`BlockPairer` the one ISL/load-cell block pairer (bounded memory).

Times are integer ns (MCAP ``log_time``).
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.opcode import Opcode

from kneerig.errors import DamagedRecordingError, RecordingError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_MAX_CHUNK_UNCOMPRESSED = 1 << 30  # refuse to inflate a chunk claiming more (damage)
_RELEASE_STEP = 1 << 22  # a pass over the mapping lets go of its pages behind it in these steps


def _release(mm: Any, start: int, end: int) -> None:
    """Unmap this process's pages of ``mm[start:end]`` (whole pages inside it): they stay in the
    page cache, and a later read maps them again. A pass that releases what it has read keeps
    its resident memory bounded instead of growing to the file's size."""
    if mm is None or not hasattr(mm, "madvise") or not hasattr(mmap, "MADV_DONTNEED"):
        return
    page = mmap.PAGESIZE
    a, b = -(-start // page) * page, end // page * page
    if b > a:
        mm.madvise(mmap.MADV_DONTNEED, a, b - a)


def _pieces(mm: Any, end: int) -> Iterator[memoryview]:
    """``mm[:end]`` in steps, each let go of (:func:`_release`) once the caller has read it."""
    view = memoryview(mm)
    for at in range(0, end, _RELEASE_STEP):
        stop = min(end, at + _RELEASE_STEP)
        yield view[at:stop]
        _release(mm, at, stop)


def _crc_of(mm: Any, end: int) -> int:
    """CRC-32 of ``mm[:end]``, letting go of the pages behind it."""
    crc = 0
    for piece in _pieces(mm, end):
        crc = zlib.crc32(piece, crc)
    return crc

KNOWN_OPS = frozenset(int(o) for o in Opcode)
DATA_OPS = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.METADATA,
                      Opcode.ATTACHMENT})
DAMAGE_POLICIES = ("skip", "stop", "strict")

# a zstd / lz4 chunk record: opcode, length, 3 x u64 + u32 of header, then the compression string
_CHUNK_SIGNATURES = (b"\x04\x00\x00\x00zstd", b"\x03\x00\x00\x00lz4")
_SIG_OFFSET = 9 + 8 + 8 + 8 + 4

STATUSES = ("complete", "cut_off", "damaged", "not_kneerig")


@dataclass(slots=True)
class Damage:
    """One unreadable region of the file.

    Attributes
    ----------
    kind : str
        ``crc_mismatch``, ``chunk_undecodable``, ``record_undecodable``, ``garbage``,
        ``truncated`` (cut off inside a record), ``summary_damaged``, ``index_damaged`` (a message
        index or chunk-header time that does not match its intact chunk), ``data_crc_mismatch``.
    offset : int
        Byte offset where the region starts.
    end : int
        Byte offset where reading resumed (or the file size).
    detail : str
        One line.
    t_start_ns, t_end_ns : int or None
        Time range (``log_time``) of the messages lost, from the chunk header when readable.
    lost_messages : dict
        Channel id -> messages lost, when countable (message index records after the chunk).
    data : bool
        True if data (messages, metadata, schemas, channels) may be lost or wrong; False for
        index or summary records only.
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
    """What :func:`walk_records` found besides the records it yields."""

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
    cut_off_at: int | None = None  # the file ends inside a record (or without a footer) here
    stopped: bool = False  # policy "stop" ended the walk at damage
    sha256: str | None = None  # of the bytes walked (walk_records(sha256=True))

    @property
    def data_lost(self) -> bool:
        return any(d.data for d in self.damage)

    @property
    def cut_off(self) -> bool:
        """No footer: the file ends at (or inside) a record before its end."""
        return self.cut_off_at is not None or not self.has_footer



def open_recording_file(path: str | os.PathLike[str]) -> Any:
    """Open a recording for binary reading; one-line :class:`RecordingError` if it cannot be.

    Every command (``info``, ``check``, ``recover``, ``identify``, ``replay``) opens its recording
    here, through :func:`kneerig.inputs.open_input` (a FIFO or device is refused, not read).
    """
    from kneerig.inputs import open_input

    return open_input(path, label=f"{os.fspath(path)}: cannot open recording", error=RecordingError)

def classify(state: WalkState, *, kneerig: bool, session_end: bool, bad_content: bool = False) -> str:
    """The one classification of a recording: one of :data:`STATUSES`.

    Parameters
    ----------
    state
        The walk's account.
    kneerig
        A ``session`` metadata record or one of kneerig's topics was seen.
    session_end
        A ``session_end`` event was read.
    bad_content
        A message or metadata record inside intact framing did not decode.

    Returns
    -------
    str
        ``not_kneerig`` (a complete, valid MCAP without kneerig's session metadata and topics;
        a file cut off before them is ``cut_off``),
        ``damaged`` (CRC mismatch, garbage, undecodable chunk/record/content, damaged summary or
        index), ``cut_off`` (no footer/summary, ends inside a record, or no ``session_end``),
        else ``complete``.
    """
    damaged = bad_content or any(d.kind != "truncated" for d in state.damage)
    if not kneerig and not damaged and not state.cut_off:
        return "not_kneerig"  # a complete, valid MCAP file of somebody else's
    if damaged:
        return "damaged"
    if state.cut_off or not state.summary_ok or not session_end or state.damage:
        return "cut_off"
    return "complete"


class _CRCError(ValueError):
    pass


_OP_MESSAGE = int(Opcode.MESSAGE)
_local = threading.local()


def _zstd() -> Any:
    """This thread's ``zstandard.ZstdDecompressor``, made once (one per chunk was a third of the
    decompression time of a recording's ~0.5 s chunks); each ``decompress`` starts afresh."""
    dctx = getattr(_local, "zstd", None)
    if dctx is None:
        import zstandard

        dctx = _local.zstd = zstandard.ZstdDecompressor()
    return dctx


def parse_chunk(body: bytes | memoryview, *, validate_crc: bool = True, want_index: bool = False
                ) -> tuple[list[tuple[int, Any]], dict[str, Any]]:
    """Decompress and parse one chunk body; ``ValueError`` (one line) on any damage.

    Returns the chunk's records ``[(opcode, record)]`` (schemas, channels, messages) and its
    header fields (``start``, ``end``, ``crc``; with ``want_index`` also ``index``: channel id ->
    ``[log_time, offset, log_time, offset, ...]`` as the writer's message index records list them, and
    ``t_min``/``t_max`` of the messages).
    """
    data, head = inflate_chunk(body, validate_crc=validate_crc)
    return chunk_records(data, head, want_index=want_index)


def chunk_head(body: bytes | memoryview) -> tuple[dict[str, Any], str, Any, int]:
    """The header of one chunk body: its fields (``start``, ``end``, ``crc``), its compression,
    its compressed records (a view of ``body``) and their uncompressed size; ``ValueError``
    (one line) when the header cannot be a chunk's."""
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
    if usize > _MAX_CHUNK_UNCOMPRESSED:
        raise ValueError(f"chunk claims {usize} uncompressed bytes")
    return {"start": start, "end": end, "crc": crc}, compression, body[pos:pos + rlen], usize


def inflate_chunk(body: bytes | memoryview, *, validate_crc: bool = True
                  ) -> tuple[bytes, dict[str, Any]]:
    """The decompressed records of one chunk body and its header fields (``start``, ``end``,
    ``crc``), its CRC checked (``validate_crc``); ``ValueError`` (one line) on any damage.
    Only this half of :func:`parse_chunk` runs without the GIL (zstd, lz4, zlib.crc32)."""
    head, compression, raw, usize = chunk_head(body)
    try:
        if compression == "zstd":
            data = _zstd().decompress(raw, max_output_size=max(int(usize), 1))
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(bytes(raw))
        elif compression == "":
            data = bytes(raw)
        else:
            raise ValueError(f"unknown chunk compression {compression!r}")
    except ValueError:
        raise
    except Exception as error:  # noqa: BLE001 - any decompression failure is damage
        raise ValueError(f"chunk does not decompress ({type(error).__name__})") from None
    _check_inflated(data, head, usize, validate_crc)
    return data, head


def _check_inflated(data: bytes, head: dict[str, Any], usize: int, validate_crc: bool,
                    computed: int | None = None) -> None:
    """The inflated size, and the CRC (``computed``, if it was already) when it is checked."""
    if len(data) != usize:
        raise ValueError(f"chunk inflates to {len(data)} bytes, header says {usize}")
    crc = head["crc"]
    if validate_crc and crc != 0:
        got = computed if computed is not None else zlib.crc32(data)
        if got != crc:
            raise _CRCError(f"chunk CRC mismatch (stored {crc:#010x}, computed {got:#010x})")


def chunk_records(data: bytes, head: dict[str, Any], *, want_index: bool = False
                  ) -> tuple[list[tuple[int, Any]], dict[str, Any]]:
    """Parse the records of a chunk inflated by :func:`inflate_chunk` (the other half of
    :func:`parse_chunk`)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message, Schema

    records: list[tuple[int, Any]] = []
    add = records.append
    index: dict[int, list[int]] = {}
    t_min = t_max = None
    p = 0
    n = len(data)
    unpack_head, unpack_msg = _HEAD.unpack_from, _MSG_HEAD.unpack_from
    view = memoryview(data)  # message data are views of the chunk's bytes, not copies
    while p < n:
        if p + 9 > n:
            raise ValueError("chunk ends inside a record header")
        op, length = unpack_head(data, p)
        rec_at = p
        p += 9
        if p + length > n:
            raise ValueError(f"chunk record (opcode 0x{op:02x}) overruns the chunk")
        try:
            if op == _OP_MESSAGE:
                if length < 22:
                    raise ValueError("message record shorter than its header")
                cid, seq, log_time, pub = unpack_msg(data, p)
                # positional: channel_id, log_time, data, publish_time, sequence
                add((op, Message(cid, log_time, view[p + 22:p + length], pub, seq)))
                if want_index:
                    flat = index.get(cid)
                    if flat is None:
                        flat = index[cid] = []
                    flat += (log_time, rec_at)
                    t_min = log_time if t_min is None else min(t_min, log_time)
                    t_max = log_time if t_max is None else max(t_max, log_time)
            elif op == Opcode.SCHEMA:
                records.append((op, Schema.read(ReadDataStream(io.BytesIO(data[p:p + length])))))
            elif op == Opcode.CHANNEL:
                records.append((op, Channel.read(ReadDataStream(io.BytesIO(data[p:p + length])))))
            # other opcodes inside a chunk are not defined by MCAP v0: skipped
        except Exception as error:  # noqa: BLE001
            raise ValueError(f"chunk record (opcode 0x{op:02x}) does not parse "
                             f"({type(error).__name__})") from None
        p += length
    if want_index:
        head["index"], head["t_min"], head["t_max"] = index, t_min, t_max
    return records, head


class _Inflater:
    """Chunks decompressed ahead of the walk on a thread of its own.

    zstd and ``zlib.crc32`` release the GIL, so while the walk parses the records of one
    chunk (Python, under the GIL) the next ones decompress on the other core. The walk reads the
    chunk headers ahead (:func:`chunk_head`, cheap) and hands the thread only the compressed
    bytes, several at a time: the thread inflates those waiting in one call and needs the GIL
    once per batch, so it waits on the walk's Python at most once a batch. A header it cannot
    follow (damage, a cut-off end) stops the look-ahead, and the walk inflates what it meets there itself, as
    it does any chunk that is not zstd or that fails on the thread (its error is the walk's
    own call's). Bounded memory: at most ``ahead`` chunks and, beyond the first one, at most
    ``budget`` bytes of decompressed data are in flight (a recording of large chunks has one
    in flight at a time, as the walk parses the one before). A chunk smaller than
    :data:`INFLATE_AHEAD_MIN_BYTES` is passed over by the look-ahead and inflated by the walk
    itself: handing it to the thread and back costs more than inflating it.
    """

    def __init__(self, mm: Any, size: int, *, ahead: int = 32, budget: int = 8 << 20) -> None:
        from collections import deque

        self._mm, self._size, self._ahead, self._budget = mm, size, ahead, budget
        self._inflight = 0  # decompressed bytes of the chunks in ``_pending``
        self.validate_crc = True  # set by the walk once it knows whether chunk CRCs are checked
        self._jobs: Any = None  # queue.SimpleQueue of (raw, usize, crc); None stops the thread
        self._done: Any = None  # queue.SimpleQueue of the results, in job order
        self._thread: threading.Thread | None = None  # started for the first chunk ahead
        self._pending: Any = deque()  # (chunk record offset, head, usize) of each job, in order
        self._scan: int | None = None  # next record offset the look-ahead reads; None: stopped
        self._seen = 0  # the look-ahead has read every record before this offset (since it began)

    def take(self, pos: int, end: int, body: memoryview) -> tuple[bytes, dict[str, Any]]:
        """:func:`inflate_chunk` of the chunk record at ``pos`` (its body ``body``, its end
        ``end``); its ``ValueError`` is raised here, as the walk's own call would."""
        pending = self._pending
        while pending and pending[0][0] < pos:
            self._inflight -= pending.popleft()[2]
            self._done.get()  # passed over (the walk resynchronized beyond it)
        if pending and pending[0][0] == pos:
            _, head, usize = pending.popleft()
            self._inflight -= usize
            data = self._done.get()
            self._fill()
            if isinstance(data, tuple):  # (a primed job had no CRC asked: computed here if due)
                _check_inflated(data[0], head, usize, self.validate_crc, data[1])
                return data[0], head
            return inflate_chunk(body, validate_crc=self.validate_crc)  # its own words for it
        if pos < self._seen:  # (every chunk still pending lies beyond pos and before _seen)
            # a small chunk the look-ahead passed over: inflated here, the look-ahead goes on
            self._fill()
            return inflate_chunk(body, validate_crc=self.validate_crc)
        self._drain()
        self._scan = end
        self._fill()
        return inflate_chunk(body, validate_crc=self.validate_crc)

    def prime(self, pos: int) -> None:
        """Start decompressing the chunks from the record at ``pos`` before the walk gets there
        (while the walk computes the data CRC on its own thread); their CRCs are checked when
        taken, if the data CRC does not vouch for them."""
        self._scan = pos
        self._fill()

    def _fill(self) -> None:
        """Hand the thread the next chunks, once half of those in flight (by count or by bytes)
        have been taken: the thread then finds several at once and inflates them in one call
        (:func:`_inflate_jobs`)."""
        mm, size, pending, budget = self._mm, self._size, self._pending, self._budget
        if len(pending) > self._ahead // 2 or self._inflight > budget // 2:
            return
        records = 0  # read ahead in this call: a recording of small chunks is read as it goes
        while (self._scan is not None and len(pending) < self._ahead
               and (not pending or self._inflight < budget) and records < 4 * self._ahead):
            records += 1
            at = self._scan
            if size - at < 9:
                self._scan = None
                break
            op, length = _HEAD.unpack_from(mm, at)
            end = at + 9 + length
            if op not in KNOWN_OPS or end > size or op in (Opcode.DATA_END, Opcode.FOOTER):
                self._scan = None
                break
            if op == Opcode.CHUNK:
                try:
                    head, compression, raw, usize = chunk_head(memoryview(mm)[at + 9:end])
                except ValueError:
                    self._scan = None  # the walk meets it and says what is wrong
                    break
                if compression != "zstd":
                    self._scan = None
                    break
                if usize >= INFLATE_AHEAD_MIN_BYTES:  # else the walk inflates it (see the class)
                    if self._thread is None:
                        self._start()
                    # the job first: an interrupt between the two leaves a result nobody waits
                    # for (harmless), never a wait for a result that will not come
                    self._jobs.put((raw, usize, self.validate_crc and head["crc"] != 0))
                    pending.append((at, head, usize))
                    self._inflight += usize
            self._scan = self._seen = end

    def _start(self) -> None:
        import queue

        self._jobs, self._done = queue.SimpleQueue(), queue.SimpleQueue()
        self._thread = threading.Thread(target=_inflate_jobs, args=(self._jobs, self._done),
                                        name="kneerig-inflate", daemon=True)
        start_thread(self._thread)

    def _drain(self) -> None:
        while self._pending:
            self._inflight -= self._pending.popleft()[2]
            self._done.get()

    def close(self) -> None:
        """Stop the look-ahead and wait for its thread (before the mapping closes); a thread
        that never started (an interrupt inside its start) has nothing to stop."""
        self._scan = None
        thread, self._thread = self._thread, None
        if thread is not None and thread.ident is not None:
            self._drain()
            self._jobs.put(None)
            thread.join()
        self._pending.clear()
        self._inflight = 0


INFLATE_AHEAD_MIN_BYTES = 32 << 10
"""The smallest decompressed chunk the look-ahead thread inflates (:class:`_Inflater`): below
it the walk's own call costs less than handing the chunk over and back (a 100 Hz recording's
2 s chunks, about 20 KiB, are below it; a 500 Hz one's, about 100 KiB, above)."""
INFLATE_BATCH = 16
INFLATE_BATCH_BYTES = 4 << 20
"""Chunks (at most, and decompressed bytes beyond the first) the look-ahead thread inflates in
one call of zstd (GIL released once for all); a larger chunk is inflated on its own."""


def _inflate_jobs(jobs: Any, done: Any) -> None:
    """The look-ahead thread: decompress each ``(raw, usize, crc)`` of ``jobs`` into ``done``:
    ``(bytes, their CRC-32 if crc else None)``, or the exception; until ``None``.

    The jobs waiting are taken together (up to :data:`INFLATE_BATCH` chunks and
    :data:`INFLATE_BATCH_BYTES` of decompressed data) and inflated by one
    ``multi_decompress_to_buffer`` call: a thread that gives up the GIL for each chunk waits to
    get it back for each one while the walk parses, and one wait per batch keeps it ahead. A
    batch that fails is inflated chunk by chunk, so each chunk gets its own result or error."""
    import queue

    dctx = _zstd()
    stopping = False
    carry: Any = None  # a job taken from the queue that did not fit the last batch
    while not stopping:
        job, carry = (carry, None) if carry is not None else (jobs.get(), None)
        if job is None:
            return
        batch, nbytes = [job], int(job[1])
        while len(batch) < INFLATE_BATCH and nbytes < INFLATE_BATCH_BYTES:
            try:
                job = jobs.get_nowait()
            except queue.Empty:
                break
            if job is None:
                stopping = True
                break
            if nbytes + int(job[1]) > INFLATE_BATCH_BYTES:
                carry = job
                break
            batch.append(job)
            nbytes += int(job[1])
        results: list[Any] | None = None
        if len(batch) > 1:
            try:
                sizes = struct.pack(f"<{len(batch)}Q", *(max(int(u), 1) for _r, u, _c in batch))
                out = dctx.multi_decompress_to_buffer([r for r, _u, _c in batch],
                                                      decompressed_sizes=sizes)
                results = [out[i].tobytes() for i in range(len(batch))]
                del out
            except Exception:  # noqa: BLE001 - one of them is damaged: each on its own below
                results = None
        for i, (raw, usize, crc) in enumerate(batch):
            try:
                data = (results[i] if results is not None
                        else dctx.decompress(raw, max_output_size=max(int(usize), 1)))
                done.put((data, zlib.crc32(data) if crc else None))
            except Exception as error:  # noqa: BLE001 - the walk inflates this chunk itself
                done.put(error)
        del raw, job, batch, results  # no view of the mapping outlives the walk


def _read_summary(mm: Any, size: int, state: WalkState) -> None:
    """Read the summary section through the footer, if there is one and its CRC matches."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema, Statistics

    foot_len = 9 + 20
    if size < 8 + foot_len + 8 or bytes(mm[size - 8:size]) != MCAP_MAGIC:
        return
    fpos = size - 8 - foot_len
    op, length = _HEAD.unpack_from(mm, fpos)
    if op != Opcode.FOOTER or length != 20:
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
            if op == Opcode.SCHEMA:
                rec = Schema.read(stream)
                schemas[rec.id] = rec
            elif op == Opcode.CHANNEL:
                rec = Channel.read(stream)
                channels[rec.id] = rec
            elif op == Opcode.STATISTICS:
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
            if cand < start or mm[cand] != Opcode.CHUNK:
                continue
            (length,) = _U64.unpack_from(mm, cand + 1)
            if cand + 9 + length > size:
                continue
            (crc,) = struct.unpack_from("<I", mm, cand + 9 + 24)
            if crc == 0:
                continue  # integrity cannot be proven: not a safe resync point
            try:
                parse_chunk(memoryview(mm)[cand + 9:cand + 9 + length])
            except ValueError:
                continue
            best.append(cand)
            break
    return min(best) if best else None


class OpenedRecording:
    """A recording opened once (through :func:`open_recording_file`) and mapped read-only.

    Every pass over it reads the one mapping: :func:`walk_records` and
    :class:`recordings.reader.RecordingReader` take it wherever they take a path, and
    :meth:`sha256` hashes the mapping (once; a walk with ``sha256=True`` fills it). ``str()`` and
    ``os.fspath()`` give its path, so every message names the file as before. A context manager.

    Raises
    ------
    RecordingError
        The path cannot be opened (one line; a FIFO or a device is refused, not read).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self._fh = open_recording_file(path)
        try:
            self.size = os.fstat(self._fh.fileno()).st_size
            self.mm: Any = (mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
                            if self.size else None)
        except BaseException:
            self._fh.close()
            raise
        self._sha256: str | None = None

    def __fspath__(self) -> str:
        return self.path

    def __str__(self) -> str:
        return self.path

    def __repr__(self) -> str:
        return f"OpenedRecording({self.path!r})"

    def sha256(self) -> str:
        """SHA-256 (hex) of the file's bytes, from the mapping (its pages let go of behind it)."""
        if self._sha256 is None:
            import hashlib

            h = hashlib.sha256()
            if self.mm is not None:
                for piece in _pieces(self.mm, self.size):
                    h.update(piece)
            self._sha256 = h.hexdigest()
        return self._sha256

    def close(self) -> None:
        if self.mm is not None:
            try:
                self.mm.close()
            except BufferError:  # pragma: no cover - a caller still holds a view; GC closes it
                pass
        self._fh.close()

    def __enter__(self) -> OpenedRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def walk_records(path: str | os.PathLike[str] | OpenedRecording, state: WalkState, *,
                 validate_crcs: bool = True, policy: str = "skip", require_magic: bool = False,
                 start: int = 8, sha256: bool = False,
                 whole_file: bool = True) -> Iterator[tuple[int, Any]]:
    """Yield ``(opcode, record)`` for every readable data record, in file order.

    The ``data`` of a message read from a chunk is a read-only ``memoryview`` of the chunk's
    decompressed bytes (no copy per message; ``bytes(record.data)`` when bytes are needed).

    Parameters
    ----------
    path
        The MCAP file, or an :class:`OpenedRecording` of it (read without opening it again;
        left open).
    state
        Filled with what the walk found (damage, footer, summary, CRCs).
    validate_crcs
        Check chunk CRCs, the data-section CRC, message indexes and chunk-header times.
    whole_file
        The walk is meant to read the whole file: when the data-section CRC can prove every
        chunk at once it is computed up front, and the chunks' own CRCs are skipped if it
        matches. False for a walk that stops early (a header read): each chunk it reads is
        inflated when reached and checked by its own CRC, and the rest of the file is not read.
    sha256
        Also hash the whole file (on a thread, from the same mapping): ``state.sha256``.
    policy
        ``skip``, ``stop`` or ``strict`` (module docstring).
    require_magic
        Raise :class:`RecordingError` ("not an MCAP file") when the file does not start with
        the MCAP magic, instead of searching it for intact chunks (what ``recover`` does).
    start
        Byte offset of the first record to read (a record boundary found by an earlier walk,
        e.g. its ``cut_off_at``: ``kneerig follow`` re-walks a growing file from there).

    Raises
    ------
    RecordingError
        The path cannot be opened, or (``require_magic``) it is not an MCAP file.
    DamagedRecordingError
        ``policy="strict"`` and the file is damaged (one line naming the file).
    """
    if policy not in DAMAGE_POLICIES:
        raise ValueError(f"policy must be one of {DAMAGE_POLICIES}, got {policy!r}")
    if isinstance(path, OpenedRecording):
        yield from _walk_opened(path, state, validate_crcs, policy, require_magic, start, sha256,
                                whole_file)
        return
    with OpenedRecording(path) as opened:
        yield from _walk_opened(opened, state, validate_crcs, policy, require_magic, start, sha256,
                                whole_file)


def _walk_opened(opened: OpenedRecording, state: WalkState, validate_crcs: bool, policy: str,
                 require_magic: bool, start: int, sha256: bool,
                 whole_file: bool) -> Iterator[tuple[int, Any]]:
    p, size, mm = Path(opened.path), opened.size, opened.mm
    state.file_bytes = size
    if size < 8 and require_magic:
        raise RecordingError(f"{p}: not an MCAP file (bad magic)")
    if size == 0:
        if sha256:
            state.sha256 = opened.sha256()
        return
    hasher = _hash_in_background(opened, state) if sha256 else None
    # a walk that stops early reads a chunk or two: no look-ahead thread to start and wait for
    inflater = _Inflater(mm, size) if whole_file else _Inflater(mm, size, ahead=0)
    try:
        if hasher is not None:
            start_thread(hasher)
        if require_magic and bytes(mm[:8]) != MCAP_MAGIC:
            raise RecordingError(f"{p}: not an MCAP file (bad magic)")
        if policy == "strict":
            for item in _walk(mm, size, state, validate_crcs, policy, start, inflater, whole_file):
                if state.damage:
                    break
                yield item
        else:
            yield from _walk(mm, size, state, validate_crcs, policy, start, inflater, whole_file)
        _police(p, state, policy)
    finally:
        inflater.close()
        if hasher is not None and hasher.ident is not None:
            hasher.join()  # the mapping stays open until the hash has read it


def _hash_in_background(opened: OpenedRecording, state: WalkState) -> threading.Thread:
    """A thread (to start) that computes :meth:`OpenedRecording.sha256` into ``state.sha256``
    (hashlib releases the GIL): the provenance hash of exactly the bytes walked, from the one
    opening of the file, while the walk parses on the other core."""

    def run() -> None:
        state.sha256 = opened.sha256()

    return threading.Thread(target=run, name="kneerig-sha256", daemon=True)


def start_thread(thread: threading.Thread) -> None:
    """``thread.start()`` with SIGINT and SIGTERM held back on the calling thread until it
    returns: Ctrl-C then lands before or after the start, never inside it, so whoever stops the
    thread knows whether it runs (``thread.ident``). The thread inherits the mask, so the
    signals go to the main thread, whose handlers run them as before."""
    import signal

    held = {signal.SIGINT, signal.SIGTERM}
    if not hasattr(signal, "pthread_sigmask"):
        thread.start()
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        thread.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _police(path: Path, state: WalkState, policy: str) -> None:
    if policy == "strict" and state.damage:
        raise DamagedRecordingError(f"{path}: {state.damage[0].detail}")


class _Walk:
    """The bookkeeping of one walk over a mapped file's records (:func:`_walk`), shared by its
    steps: whether the data section can still be proven by its CRC, what the last chunk's index
    must match, and whether the damage found so far explains a data CRC that does not match."""

    __slots__ = ("mm", "size", "state", "validate_crcs", "policy", "inflater", "crc_ok",
                 "pre_at", "pre_crc", "per_chunk", "last_chunk_damage", "last_index",
                 "damage_in_section", "in_summary")

    def __init__(self, mm: Any, size: int, state: WalkState, validate_crcs: bool, policy: str,
                 inflater: _Inflater) -> None:
        self.mm, self.size, self.state = mm, size, state
        self.validate_crcs, self.policy, self.inflater = validate_crcs, policy, inflater
        self.crc_ok = True  # the data section can be checked (no garbage skipped)
        self.pre_at: int | None = None  # DATA_END's offset, when its CRC was computed up front
        self.pre_crc: int | None = None
        self.per_chunk = validate_crcs  # each chunk's own CRC is checked
        self.last_chunk_damage: Damage | None = None
        self.last_index: dict[int, list[int]] | None = None  # of the last intact chunk
        self.damage_in_section = False
        self.in_summary = False

    def stop_here(self) -> bool:
        """After damage: True (and the walk marked stopped) unless the policy skips it."""
        if self.policy == "skip":
            return False
        self.state.stopped = True
        return True

    def note(self, damage: Damage) -> None:
        """Damage in the data section (it explains a data CRC that does not match)."""
        self.state.damage.append(damage)
        self.damage_in_section = True

    def damaged(self, damage: Damage) -> bool:
        """:meth:`note` the damage; True if the walk stops there."""
        self.note(damage)
        return self.stop_here()

    def begin(self, start: int, *, whole_file: bool = True) -> int | None:
        """Read the summary and the opening magic; the first record's offset (None: stop).
        ``whole_file``: see :func:`walk_records`."""
        mm, size, state = self.mm, self.size, self.state
        _read_summary(mm, size, state)
        if state.damage and self.policy == "strict":
            return None
        state.magic_ok = bytes(mm[:8]) == MCAP_MAGIC
        if state.magic_ok:
            pos = max(8, int(start))
        else:
            nxt = _resync(mm, 0, size)
            state.damage.append(Damage("garbage", 0, nxt if nxt is not None else size,
                                       "the file does not start with the MCAP magic"))
            if nxt is None or self.stop_here():
                return None
            pos = nxt
            self.crc_ok = False
        if whole_file:
            self.prove_data_section(pos)
        return pos

    def prove_data_section(self, pos: int) -> None:
        """A complete file's data-section CRC covers every byte of every chunk: when it matches,
        each chunk is proven intact by one CRC over the (compressed) file instead of one per
        chunk over the uncompressed data (8x more bytes). Otherwise every chunk's own CRC is
        checked."""
        mm, inflater = self.mm, self.inflater
        checkable = self.validate_crcs and self.crc_ok
        self.pre_at = at = _data_end_offset(mm, self.size) if checkable else None
        stored = None
        if at is not None:
            inflater.validate_crc = False
            inflater.prime(pos)  # the first chunks decompress while the data CRC is computed
            (stored,) = struct.unpack_from("<I", mm, at + 9)
            if stored:
                self.pre_crc = _crc_of(mm, at)
        proven = self.pre_crc is not None and self.pre_crc == stored
        self.per_chunk = inflater.validate_crc = self.validate_crcs and not proven

    def cut_in_header(self, pos: int) -> None:
        """Fewer than a record header's 9 bytes left at ``pos``."""
        state = self.state
        state.cut_off_at = pos
        state.damage.append(Damage("truncated", pos, self.size,
                                   f"cut off inside a record header at byte {pos}",
                                   data=self.mm[pos] in DATA_OPS and not self.in_summary))

    def unreadable(self, pos: int, op: int, length: int) -> int | None:
        """No record at ``pos`` (an unknown opcode, or a length past the end): the file cut off
        inside it, or garbage up to the next intact chunk; that chunk's offset (None: stop)."""
        mm, size, state = self.mm, self.size, self.state
        plausible_cut = op in KNOWN_OPS and length < (1 << 40)
        if plausible_cut and op == Opcode.CHUNK and size - pos >= 9 + 24:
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
                data=op in DATA_OPS and not self.in_summary))
            return None
        self.note(Damage(
            "garbage", pos, nxt if nxt is not None else size,
            f"unreadable bytes at {pos}" + (f" (opcode 0x{op:02x}, length {length})")
            + (f"; resynchronized at the intact chunk at byte {nxt}" if nxt is not None else
               "; no intact chunk after it"), data=not self.in_summary))
        self.last_chunk_damage = None
        self.last_index = None
        if nxt is None or self.stop_here():
            return None
        self.crc_ok = False  # the data CRC cannot be checked across garbage
        return nxt

    def chunk(self, pos: int, end: int, body: memoryview) -> list[tuple[int, Any]] | None:
        """A chunk's records; a chunk that does not inflate or check is damage (None: stop)."""
        state = self.state
        self.last_chunk_damage = None
        self.last_index = None
        try:
            records, head = chunk_records(*self.inflater.take(pos, end, body),
                                          want_index=self.per_chunk)
        except ValueError as error:
            t0 = t1 = None
            if len(body) >= 16:
                t0, t1 = struct.unpack_from("<QQ", body, 0)
            kind = "crc_mismatch" if isinstance(error, _CRCError) else "chunk_undecodable"
            self.last_chunk_damage = Damage(kind, pos, end, f"chunk at byte {pos}: {error}",
                                            t_start_ns=t0, t_end_ns=t1)
            state.chunks_bad += 1
            return None if self.damaged(self.last_chunk_damage) else []
        state.chunks_ok += 1
        if self.per_chunk:
            self.last_index = head["index"]
            if head["t_min"] is not None and (head["start"], head["end"]) != (
                    head["t_min"], head["t_max"]):
                self.note(Damage(
                    "index_damaged", pos, end,
                    f"chunk at byte {pos}: header times {head['start']}..{head['end']} "
                    f"do not match its messages ({head['t_min']}..{head['t_max']}); "
                    "the messages are intact", data=False))
        return records

    def message_index(self, pos: int, end: int, body: memoryview) -> None:
        """A message index: the messages a damaged chunk lost, or a check of an intact one's."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import MessageIndex

        if self.last_chunk_damage is not None:
            idx = MessageIndex.read(ReadDataStream(io.BytesIO(bytes(body))))
            lost = self.last_chunk_damage.lost_messages
            lost[idx.channel_id] = lost.get(idx.channel_id, 0) + len(idx.records)
        elif self.last_index is not None and not _index_matches(body, self.last_index):
            self.note(Damage(
                "index_damaged", pos, end,
                f"message index at byte {pos} does not match its chunk (the chunk is intact)",
                data=False))

    def data_end(self, pos: int, body: memoryview) -> bool:
        """The end of the data section and its CRC; True if a mismatch stops the walk."""
        state = self.state
        state.has_data_end = True
        self.in_summary = True
        if len(body) >= 4:
            (state.data_crc_stored,) = struct.unpack_from("<I", body, 0)
        crc = None
        if self.crc_ok and self.validate_crcs:
            crc = self.pre_crc if pos == self.pre_at else _crc_of(self.mm, pos)
        state.data_crc_computed = crc
        if not (self.validate_crcs and state.data_crc_stored and crc is not None
                and crc != state.data_crc_stored):
            return False
        explained = self.damage_in_section
        state.damage.append(Damage(
            "data_crc_mismatch", 8, pos,
            f"data section CRC mismatch (stored {state.data_crc_stored:#010x}, computed "
            f"{crc:#010x})" + ("; explained by the damage above" if explained else
                               "; every chunk and index is intact, so a record outside "
                               "the chunks (header, metadata such as the calibration) "
                               "is damaged"), data=not explained))
        return not explained and self.stop_here()

    def footer(self, end: int) -> None:
        """The footer, and the closing magic after it."""
        state, size = self.state, self.size
        state.has_footer = True
        if end + 8 > size:
            state.cut_off_at = end
            state.damage.append(Damage("truncated", end, size,
                                       "cut off inside the closing magic", data=False))
        elif bytes(self.mm[end:end + 8]) != MCAP_MAGIC:
            state.damage.append(Damage("truncated", end, size,
                                       "footer not followed by the closing magic", data=False))


def _data_record(op: int, body: memoryview, length: int) -> Any:
    """A record outside the chunks (header, metadata, schema, channel, message), parsed."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Header, Message, Metadata, Schema

    stream = ReadDataStream(io.BytesIO(bytes(body)))
    if op == Opcode.MESSAGE:
        return Message.read(stream, length)
    return {Opcode.HEADER: Header, Opcode.METADATA: Metadata, Opcode.SCHEMA: Schema,
            Opcode.CHANNEL: Channel}[op].read(stream)


_OUTSIDE_CHUNKS = frozenset((Opcode.HEADER, Opcode.METADATA, Opcode.SCHEMA, Opcode.CHANNEL,
                             Opcode.MESSAGE))


def _walk(mm: Any, size: int, state: WalkState, validate_crcs: bool, policy: str,
          start: int, inflater: _Inflater, whole_file: bool) -> Iterator[tuple[int, Any]]:
    walk = _Walk(mm, size, state, validate_crcs, policy, inflater)
    pos = walk.begin(start, whole_file=whole_file)
    if pos is None:
        return
    released = 0  # the pages before this offset have been let go of (:func:`_release`)
    while pos < size:
        if size - pos < 9:
            walk.cut_in_header(pos)
            return
        op, length = _HEAD.unpack_from(mm, pos)
        end = pos + 9 + length
        if op not in KNOWN_OPS or end > size:
            pos = walk.unreadable(pos, op, length)
            if pos is None:
                return
            continue
        body = memoryview(mm)[pos + 9:end]
        try:
            if op == Opcode.CHUNK:
                records = walk.chunk(pos, end, body)
                if records is None:
                    return
                yield from records
            elif op == Opcode.MESSAGE_INDEX:
                walk.message_index(pos, end, body)
            elif op == Opcode.DATA_END:
                if walk.data_end(pos, body):
                    return
            elif op == Opcode.FOOTER:
                walk.footer(end)
                return
            elif walk.in_summary:
                pass  # summary records were read through the footer (when it is valid)
            elif op in _OUTSIDE_CHUNKS:
                record = _data_record(op, body, length)
                if op == Opcode.HEADER:
                    state.header = record
                yield (op, record)
        except Exception as error:  # noqa: BLE001 - a record that does not parse is damage
            if isinstance(error, GeneratorExit):  # pragma: no cover
                raise
            if walk.damaged(Damage("record_undecodable", pos, end,
                                   f"record (opcode 0x{op:02x}) at byte {pos} does not parse "
                                   f"({type(error).__name__})",
                                   data=op in DATA_OPS and not walk.in_summary)):
                return
        pos = end
        if pos - released >= _RELEASE_STEP:
            _release(mm, released, pos)
            released = pos
    if not state.has_footer and state.cut_off_at is None:
        state.cut_off_at = size  # ends at a record boundary: cut off, nothing partial


def _data_end_offset(mm: Any, size: int) -> int | None:
    """Offset of the DataEnd record, found through the footer (None if it cannot be)."""
    foot = size - 8 - 29
    if foot < 8 or bytes(mm[size - 8:size]) != MCAP_MAGIC:
        return None
    op, length = _HEAD.unpack_from(mm, foot)
    if op != Opcode.FOOTER or length != 20:
        return None
    (summary_start,) = _U64.unpack_from(mm, foot + 9)
    at = (summary_start or foot) - 13
    if not 8 <= at <= foot - 13:
        return None
    op, length = _HEAD.unpack_from(mm, at)
    return at if op == Opcode.DATA_END and length == 4 else None


def _index_matches(body: memoryview, index: dict[int, list[int]]) -> bool:
    """A message index record equals what the intact chunk before it implies."""
    if len(body) < 6:
        return False
    cid, n_bytes = struct.unpack_from("<HI", body, 0)
    want = index.get(cid)
    if want is None or n_bytes != 8 * len(want) or len(body) != 6 + n_bytes:
        return False
    return body[6:] == struct.pack(f"<{len(want)}Q", *want)


# --------------------------------------------------------------------------------------------
# block sequences and pairing (the one tracker and the one pairer)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SequenceJump:
    """A block whose ``sequence`` does not follow the previous block of its topic.

    ``kind`` ``gap`` (forward jump; ``n`` blocks missing, ``t_from_ns`` the end of the block
    before, ``t_to_ns`` the start of this one) or ``backward`` (``n`` = previous sequence).
    """

    kind: str
    topic: str
    n: int
    t_from_ns: int
    t_to_ns: int
    sequence: int


@dataclass(slots=True)
class TopicSequence:
    """Running account of one topic's blocks."""

    blocks: int = 0
    samples: int = 0
    gaps: int = 0
    missing: int = 0
    first_t_ns: int | None = None
    end_t_ns: int | None = None  # time just after the last sample (t0 + n*period)
    last_sequence: int = -1
    overlap_ns: int = 0  # > 0 when the last block started before the previous one ended


class SequenceTracker:
    """Per-topic block sequence: counts, gaps (forward jumps), backward jumps (streaming)."""

    def __init__(self) -> None:
        self.topics: dict[str, TopicSequence] = {}

    def feed(self, topic: str, sequence: int, t0_ns: int, n_samples: int, period_ns: int
             ) -> SequenceJump | None:
        """Account one block; the jump it makes, if any."""
        c = self.topics.get(topic)
        if c is None:
            c = self.topics[topic] = TopicSequence()
        jump = None
        if c.blocks:
            last, end = c.last_sequence, c.end_t_ns or t0_ns
            if sequence > last + 1:
                n = sequence - last - 1
                c.gaps += 1
                c.missing += n
                jump = SequenceJump("gap", topic, n, end, t0_ns, sequence)
            elif sequence <= last:
                jump = SequenceJump("backward", topic, last, t0_ns, t0_ns, sequence)
            overlap = end - t0_ns
            c.overlap_ns = overlap if overlap > 0 else 0
        else:
            c.first_t_ns = t0_ns
        c.last_sequence = sequence
        c.blocks += 1
        c.samples += n_samples
        c.end_t_ns = t0_ns + n_samples * period_ns
        return jump


class BlockPairer:
    """Pairs the blocks of two topics by ``sequence`` with bounded memory.

    :meth:`feed` returns ``(sequence, block_a, block_b)`` when both blocks of a sequence have
    arrived (``a``/``b`` in the order of ``topics``), else None. At most ``max_pending``
    sequences wait; the oldest is then dropped and counted in :attr:`unpaired`.
    """

    def __init__(self, topics: tuple[str, str], *, max_pending: int = 64) -> None:
        self.topics = topics
        self.max_pending = max_pending
        self.pending: dict[int, dict[str, Any]] = {}
        self.unpaired = 0

    def feed(self, topic: str, block: Any) -> tuple[int, Any, Any] | None:
        seq = block.sequence
        slot = self.pending.get(seq)
        if slot is None:
            slot = self.pending[seq] = {}
        slot[topic] = block
        if len(slot) == 2:
            del self.pending[seq]
            return seq, slot[self.topics[0]], slot[self.topics[1]]
        if len(self.pending) > self.max_pending:
            del self.pending[min(self.pending)]
            self.unpaired += 1
        return None

    def close(self) -> int:
        """Count the blocks still waiting as unpaired; the total unpaired."""
        self.unpaired += len(self.pending)
        self.pending.clear()
        return self.unpaired


__all__ = ["Damage", "WalkState", "OpenedRecording", "walk_records", "parse_chunk", "classify", "STATUSES",
           "DAMAGE_POLICIES", "SequenceJump", "SequenceTracker", "TopicSequence", "BlockPairer",
           "MCAP_MAGIC", "KNOWN_OPS", "DATA_OPS"]
