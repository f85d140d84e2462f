"""``kneerig import simvitro PATH... --out REC.mcap``: simVITRO trials -> one kneerig recording.

The layout written is documented in ``recordings/SIMVITRO.md``. It is the layout of
:class:`recordings.writer.RecordingWriter` (written by :class:`ParallelChunkWriter`, which
compresses chunks on threads), so the two sample topics keep their names and carry
the imported streams, told apart by their channel ``device`` metadata (``simvitro_jcs``,
``simvitro_loads``) and a ``calibration`` record of its own format (so the volts reduction refuses
it with one line instead of computing from joint coordinates as if they were volts).

Arrays: ``/isl/potentiometers`` blocks ``(n, 7)`` = absolute JCS (mm, rad; ``kneerig.jcs.JCS_NAMES``)
+ ``Flexion Angle`` (rad); ``/loadcell/bridges`` blocks ``(n, 6)`` or ``(n, 12)`` = measured load
channels (N, N mm, channel senses) [+ commanded]. Times int ns, one session start.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, Sequence

IMPORT_FORMAT = "kneerig.simvitro_import.v1"
CALIBRATION_FORMAT = "kneerig.simvitro_calibration.v1"
DEVICE_JCS = "simvitro_jcs"
DEVICE_LOADS = "simvitro_loads"
START_NS = 946_684_800 * 1_000_000_000  # 2000-01-01T00:00:00Z: a fixed start, reproducible files
TRIAL_GAP_NS = 1_000_000_000  # trials follow one another 1 s apart on the recording's timeline
DEFAULT_BLOCK_SAMPLES = 2000  # 2 s at 1 kHz: large blocks, little per-message cost
TIME_TOLERANCE_NS = 1_000  # a block's uniform times t0 + i*period match the dt running sum to 1 us
_WIDE_ADC = {"bits": 52, "v_min": -1e12, "v_max": 1e12}  # no rails: these are not ADC volts

JCS_COLUMNS = ("medial_mm", "posterior_mm", "superior_mm", "flexion_rad", "valgus_rad",
               "internal_rotation_rad", "flexion_angle_rad")
JCS_UNITS = ("mm", "mm", "mm", "rad", "rad", "rad", "rad")
LOAD_COLUMNS = ("lateral_drawer_N", "anterior_drawer_N", "distraction_N", "extension_torque_Nmm",
                "varus_torque_Nmm", "external_rotation_torque_Nmm")
LOAD_UNITS = ("N", "N", "N", "N mm", "N mm", "N mm")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``kneerig import simvitro``."""
    p = sub.add_parser("import", help="import another lab's sessions into a kneerig recording",
                       description="Import sessions recorded by other systems.")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT", parser_class=type(p))
    fmt.required = True
    s = fmt.add_parser("simvitro", help="simVITRO / Open Knee(s) TDMS trials",
                       description="Trial folders (Data/*_main_processed.tdms + "
                                   "Configuration/Project.sVprj) or TDMS files with --state-cfg "
                                   "become one recording: absolute JCS kinematics, loads, "
                                   "commanded loads, flexion angle, holds, side, provenance.")
    from kneerig.argtypes import input_path, output_path

    input_path(s, "paths", content="simvitro", kind="path", reads=("**/*",), nargs="+",
               metavar="PATH", help="trial folders or .tdms files")
    output_path(s, "--out", required=True, metavar="REC.mcap", help="output recording")
    s.add_argument("--side", choices=("left", "right"), help="knee side (overrides Setup.cfg)")
    input_path(s, "--state-cfg", content="simvitro_state", metavar="FILE",
               help="State.cfg (or Project.sVprj) for TDMS files")
    input_path(s, "--setup-cfg", content="simvitro_setup", metavar="FILE",
               help="Setup.cfg (specimen side)")
    input_path(s, "--convention", content="convention", metavar="FILE",
               help="sign-convention JSON (layout of recordings.simvitro.DEFAULT_CONVENTION)")
    from kneerig.argtypes import bounded_float

    s.add_argument("--shift-ms", type=bounded_float(-10_000.0, 10_000.0, unit="ms"), default=0.0,
                   metavar="MS",
                   help="move the kinematics this much earlier, to undo a lag behind the loads "
                        "(-10000 to 10000 ms; the import estimates the lag of every trial and "
                        "warns above 10 ms)")
    s.add_argument("--force", action="store_true", help="overwrite an existing output")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(handler=run_import_simvitro)


def _uniform_blocks(t_ns: Any, max_samples: int) -> list[tuple[int, int, int]]:
    """Split sample times ``(n,)`` int ns into ``(i0, i1, period_ns)`` runs of uniform spacing."""
    import numpy as np

    n = int(t_ns.shape[0])
    if n >= 2:  # the common case, checked at once: one period fits every sample time
        period = int(t_ns[1] - t_ns[0])
        dev = np.abs(t_ns - (t_ns[0] + np.arange(n, dtype=np.int64) * period))
        if period > 0 and int(dev.max()) <= TIME_TOLERANCE_NS:
            return [(i, min(i + max_samples, n), period) for i in range(0, n, max_samples)]
    out = []
    i = 0
    while i < n:
        if i == n - 1:
            period = out[-1][2] if out else 1_000_000
            out.append((i, n, period))
            break
        period = int(t_ns[i + 1] - t_ns[i])
        stop = min(n, i + max_samples)
        k = np.arange(stop - i, dtype=np.int64)
        dev = np.abs(t_ns[i:stop] - (t_ns[i] + k * period))
        bad = np.nonzero(dev > TIME_TOLERANCE_NS)[0]
        j = i + (int(bad[0]) if bad.size else stop - i)
        out.append((i, j, period))
        i = j
    return out


IMPORT_ZSTD_LEVEL = 1
"""zstd level of the import's chunks: level 1 compresses imported channels to about the size the
writer's default 3 gives, in less time (``bench/bench_import.py`` prints both)."""


def zstd_compressor(level: int) -> Any:
    """A thread-safe ``bytes -> zstd frame`` at ``level`` (one compressor per thread; the frame
    records the content size, like ``zstandard.compress``)."""
    import threading

    import zstandard

    local = threading.local()

    def compress(data: bytes) -> bytes:
        c = getattr(local, "c", None)
        if c is None:
            c = local.c = zstandard.ZstdCompressor(level=level)
        return c.compress(data)

    return compress


_CRC32_POLY = 0xEDB88320  # zlib's CRC-32, reflected


def _crc_multmodp(a: int, b: int) -> int:
    """``a(x) b(x)`` modulo the CRC-32 polynomial (zlib's ``multmodp``; ``a`` nonzero)."""
    m, p = 1 << 31, 0
    while True:
        if a & m:
            p ^= b
            if not a & (m - 1):
                return p
        m >>= 1
        b = (b >> 1) ^ _CRC32_POLY if b & 1 else b >> 1


_CRC_X2N = [1 << 30]  # x^(2^k) modulo the polynomial
for _ in range(31):
    _CRC_X2N.append(_crc_multmodp(_CRC_X2N[-1], _CRC_X2N[-1]))


def crc32_combine(crc1: int, crc2: int, len2: int) -> int:
    """The CRC-32 of ``A + B`` from ``crc1 = crc32(A)``, ``crc2 = crc32(B)`` and ``len(B)``
    (zlib's ``crc32_combine``, which Python's zlib does not expose)."""
    p, k, n = 1 << 31, 3, int(len2)  # x^(8 len2)
    while n:
        if n & 1:
            p = _crc_multmodp(_CRC_X2N[k & 31], p)
        n >>= 1
        k += 1
    return _crc_multmodp(p, crc1) ^ crc2


def _join(pieces: list[Any], size: int) -> Any:
    """``b"".join(pieces)`` as a uint8 array: the sample blocks (the bulk) are copied by numpy
    without the GIL, so the reading thread is not held up while a worker joins a chunk."""
    import numpy as np

    out = np.empty(size, dtype=np.uint8)
    at = 0
    for piece in pieces:
        n = len(piece)
        if n >= 4096:
            out[at:at + n] = np.frombuffer(piece, dtype=np.uint8)
        else:
            out.data[at:at + n] = piece
        at += n
    if at != size:
        raise AssertionError(f"chunk pieces hold {at} bytes, expected {size}")
    return out


class ParallelChunkWriter:
    """What :class:`recordings.writer.RecordingWriter` writes (the same MCAP records in the same
    order; byte-identical for the same compressor, which a test checks), for a recording written
    in one go: each closed chunk is joined, CRC'd and compressed on a thread pool (zlib and zstd
    release the GIL) while the next ones are built, and the chunks are written in order. The
    chunk and data-section CRCs are kept (each chunk's taken on its worker, combined with
    :func:`crc32_combine`). No flush log (the import writes a temporary file and renames it
    into place); ``close`` fsyncs. ``open`` ... ``close`` writes as it goes; ``begin`` ...
    ``finish`` keeps the compressed chunks until the session's metadata are known.

    ``compress``: ``bytes -> bytes`` zstd frames (default: level :data:`IMPORT_ZSTD_LEVEL`).
    """

    def __init__(self, path: str | os.PathLike[str], *,
                 channels: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]], software: str,
                 chunk_bytes: int | None = None, compress: Any = None,
                 workers: int | None = None) -> None:
        from recordings.writer import DEFAULT_CHUNK_BYTES

        self.path = Path(path)
        self.channels_spec = channels
        self.software = software
        self.chunk_bytes = DEFAULT_CHUNK_BYTES if chunk_bytes is None else int(chunk_bytes)
        self._compress = compress if compress is not None else zstd_compressor(IMPORT_ZSTD_LEVEL)
        self._workers = max(1, workers or min(os.cpu_count() or 1, 4))
        self._file: Any = None
        self._pool: Any = None
        self._pos = 0
        self._crc = 0
        self._channel_ids: dict[str, int] = {}
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._chunk_indexes: list[Any] = []
        self._pending: Any = None
        self._counts: dict[int, int] = {}
        self._n_messages = 0
        self._t_min = self._t_max = 0
        self._n_events = 0
        self._n_chunks = 0
        self._new_chunk()

    # -- records --------------------------------------------------------------------------
    @staticmethod
    def _record_bytes(*records: Any) -> bytes:
        from mcap.data_stream import RecordBuilder

        rb = RecordBuilder()
        for r in records:
            r.write(rb)
        return rb.end()

    def _failed(self, error: OSError) -> Exception:
        from kneerig.outputs import staged_target, write_error

        # a command's staged temporary file is named as the output it becomes (--out REC)
        option, path = staged_target(self.path) or ("recording", str(self.path))
        return write_error(option, path, error)

    def _write(self, data: bytes | memoryview) -> None:
        import zlib

        try:
            self._file.write(data)
        except OSError as error:
            raise self._failed(error) from None
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def _new_chunk(self) -> None:
        self._pieces: list[Any] = []
        self._size = 0
        self._chunk_messages = 0
        self._chunk_t0 = self._chunk_t1 = 0
        self._indexes: dict[int, Any] = {}

    def _add_record(self, data: Any) -> None:
        self._pieces.append(data)
        self._size += len(data)

    def _add_message(self, channel_id: int, t_ns: int, sequence: int, head: bytes, data: Any) -> None:
        import struct

        from mcap.records import MessageIndex

        if self._n_messages == 0:
            self._t_min = t_ns
        else:
            self._t_min = min(t_ns, self._t_min)
        self._t_max = max(t_ns, self._t_max)
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        self._n_messages += 1
        if self._chunk_messages == 0:
            self._chunk_t0 = t_ns
        else:
            self._chunk_t0 = min(self._chunk_t0, t_ns)
        self._chunk_t1 = max(self._chunk_t1, t_ns)
        index = self._indexes.get(channel_id)
        if index is None:
            index = self._indexes[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((t_ns, self._size))
        self._chunk_messages += 1
        n = len(head) + len(data)
        self._add_record(struct.pack("<BQHIQQ", 0x05, 22 + n, channel_id, sequence, t_ns, t_ns))
        if head:
            self._add_record(head)
        self._add_record(data)
        if self._size > self.chunk_bytes:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        pieces = self._pieces
        meta = (self._chunk_t0, self._chunk_t1, self._size, list(self._indexes.values()))
        self._n_chunks += 1
        self._pending.append((self._pool.submit(self._pack, pieces, meta), meta))
        self._new_chunk()
        while self._file is not None and len(self._pending) > 2 * self._workers:
            self._write_chunk(*self._pending.popleft())  # (after begin(): kept until finish())

    def _pack(self, pieces: list[Any], meta: tuple[int, int, int, list[Any]]) -> tuple[Any, ...]:
        """On a worker: the chunk record and its message indexes as written, with the CRC-32
        of those bytes (combined into the data section's by :meth:`_write_chunk`)."""
        import struct
        import zlib

        t0, t1, size, indexes = meta
        data = _join(pieces, size)
        compressed = self._compress(data)
        head = struct.pack("<BQQQQIi4sQ", 0x06, 8 + 8 + 8 + 4 + 4 + 4 + 8 + len(compressed),
                           t0, t1, size, zlib.crc32(data), 4, b"zstd", len(compressed))
        del data
        index_offsets, parts, at = [], [], 0
        for index in indexes:
            index_offsets.append((index.channel_id, at))
            b = self._record_bytes(index)
            parts.append(b)
            at += len(b)
        index_bytes = b"".join(parts)
        crc = zlib.crc32(index_bytes, zlib.crc32(compressed, zlib.crc32(head)))
        return head, compressed, index_bytes, index_offsets, crc

    def _write_chunk(self, future: Any, meta: tuple[int, int, int, list[Any]]) -> None:
        from mcap.records import ChunkIndex

        t0, t1, size, _ = meta
        head, compressed, index_bytes, index_offsets, crc = future.result()
        start = self._pos
        n = len(head) + len(compressed) + len(index_bytes)
        for part in (head, compressed, index_bytes):
            try:
                self._file.write(part)
            except OSError as error:
                raise self._failed(error) from None
        self._crc = crc32_combine(self._crc, crc, n)
        self._pos += n
        chunk_length = len(head) + len(compressed)
        index_start = start + chunk_length
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=t0, message_end_time=t1, chunk_start_offset=start,
            chunk_length=chunk_length,
            message_index_offsets={cid: index_start + at for cid, at in index_offsets},
            message_index_length=len(index_bytes), compression="zstd",
            compressed_size=len(compressed), uncompressed_size=size))

    # -- RecordingWriter's interface -------------------------------------------------------
    def open(self, *, session: dict[str, Any], calibration: dict[str, Any],
             simulation_truth: dict[str, Any] | None, overwrite: bool) -> None:
        """Create the file; header, metadata, schemas and channels as RecordingWriter does."""
        self._create(session=session, calibration=calibration, simulation_truth=simulation_truth,
                     overwrite=overwrite)
        self.begin()

    def begin(self) -> None:
        """Start the records without a file (the schemas and channels open the first chunk):
        blocks and events can be added and their chunks are compressed meanwhile, and
        :meth:`finish` writes the file once the session's metadata are known. The bytes are
        those of :meth:`open` ... :meth:`close` with the same metadata."""
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        from recordings import recording_format as rf

        self._pool = ThreadPoolExecutor(max_workers=self._workers, thread_name_prefix="kneerig-chunk")
        self._pending = deque()
        self._add_schemas_and_channels(rf)

    def finish(self, *, session: dict[str, Any], calibration: dict[str, Any],
               simulation_truth: dict[str, Any] | None, overwrite: bool) -> None:
        """After :meth:`begin`: create the file, write its header and metadata, then every
        chunk, the summary and footer (as :meth:`close`)."""
        self._create(session=session, calibration=calibration, simulation_truth=simulation_truth,
                     overwrite=overwrite)
        self.close()

    def _create(self, *, session: dict[str, Any], calibration: dict[str, Any],
                simulation_truth: dict[str, Any] | None, overwrite: bool) -> None:
        import json

        from mcap.records import Header, Metadata, MetadataIndex
        from mcap.writer import MCAP0_MAGIC

        from recordings import recording_format as rf
        from recordings.writer import MCAP_PROFILE

        try:
            self._file = open(self.path, "wb" if overwrite else "xb")
        except OSError as error:
            raise self._failed(error) from None
        self._write(MCAP0_MAGIC)
        self._write(self._record_bytes(Header(MCAP_PROFILE, self.software)))
        for name, doc in ((rf.METADATA_SESSION, session), (rf.METADATA_CALIBRATION, calibration),
                          (rf.METADATA_SIMULATION_TRUTH, simulation_truth)):
            if doc is not None:
                b = self._record_bytes(Metadata(name=name, metadata={rf.METADATA_JSON_KEY: json.dumps(doc)}))
                self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(b), name=name))
                self._write(b)

    def _add_schemas_and_channels(self, rf: Any) -> None:
        from mcap.records import Schema

        data = rf.file_descriptor_set_bytes()
        for name in (rf.SAMPLE_BLOCK_SCHEMA, rf.PROTOCOL_EVENT_SCHEMA):
            schema = Schema(id=len(self._schemas) + 1, data=data, encoding="protobuf", name=name)
            self._schemas.append(schema)
            self._add_record(self._record_bytes(schema))
        for topic in rf.SAMPLE_TOPICS:
            device, names, units = self.channels_spec[topic]
            self._add_channel(topic, 1, {rf.CHANNEL_DEVICE_KEY: device, rf.CHANNEL_NAMES_KEY: ",".join(names),
                                         rf.CHANNEL_UNITS_KEY: ",".join(units)})
        self._add_channel(rf.TOPIC_EVENTS, 2, {rf.CHANNEL_DEVICE_KEY: "protocol"})

    def _add_channel(self, topic: str, schema_id: int, metadata: dict[str, str]) -> None:
        from mcap.records import Channel

        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding="protobuf",
                          schema_id=schema_id, metadata=metadata)
        self._channels.append(channel)
        self._channel_ids[topic] = channel.id
        self._add_record(self._record_bytes(channel))

    def write_block(self, topic: str, *, sequence: int, t0_ns: int, period_ns: int, volts: Any) -> None:
        """One sample block (``volts`` ``(n, c)``), encoded as RecordingWriter.write_block does;
        the samples are copied once, by the worker that joins the chunk."""
        from recordings import recording_format as rf

        head, samples = rf.encode_sample_block_parts(sequence=sequence, t0_ns=t0_ns,
                                                     period_ns=period_ns, volts=volts)
        self._add_message(self._channel_ids[topic], t0_ns, sequence, head, samples)

    def write_event(self, event: Any) -> None:
        from recordings import recording_format as rf

        self._add_message(self._channel_ids[rf.TOPIC_EVENTS], event.t_ns, self._n_events, b"",
                          rf.encode_event(event))
        self._n_events += 1

    def close(self) -> None:
        """The last chunk, data end, summary and footer (as mcap's ``Writer.finish``); fsync."""
        import struct
        import zlib

        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset
        from mcap.writer import MCAP0_MAGIC

        self._close_chunk()
        while self._pending:
            self._write_chunk(*self._pending.popleft())
        self._pool.shutdown()
        self._write(self._record_bytes(DataEnd(self._crc)))
        summary_start = self._pos
        parts: list[bytes] = []
        offsets = []
        at = 0
        stats = Statistics(message_count=self._n_messages, schema_count=len(self._schemas),
                           channel_count=len(self._channels), attachment_count=0,
                           metadata_count=len(self._metadata_indexes), chunk_count=self._n_chunks,
                           message_start_time=self._t_min, message_end_time=self._t_max,
                           channel_message_counts=dict(self._counts))
        for opcode, records in ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                                (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                                (Opcode.ATTACHMENT_INDEX, []), (Opcode.METADATA_INDEX, self._metadata_indexes)):
            b = self._record_bytes(*records)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + at,
                                         group_length=len(b)))
            parts.append(b)
            at += len(b)
        summary_offset_start = summary_start + at
        parts.append(self._record_bytes(*offsets))
        summary = b"".join(parts)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._write(summary)
        self._write(self._record_bytes(Footer(summary_start=summary_start,
                                              summary_offset_start=summary_offset_start, summary_crc=crc)))
        self._write(MCAP0_MAGIC)
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        except OSError as error:
            raise self._failed(error) from None

    def abandon(self) -> None:
        """Stop the pool and close the file without finishing it."""
        if self._pool is not None:
            for future, _ in self._pending or ():
                future.cancel()
            self._pool.shutdown()
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass


def _load_columns(with_commanded: bool) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The load topic's column names and units (measured [+ commanded])."""
    cols = LOAD_COLUMNS + (tuple(f"commanded_{c}" for c in LOAD_COLUMNS) if with_commanded else ())
    return cols, LOAD_UNITS * (2 if with_commanded else 1)


def _new_writer(path: str | os.PathLike[str], *, with_commanded: bool, chunk_bytes: int | None,
                compress: Any, workers: int | None) -> Any:
    from recordings import recording_format as rf
    from kneerig import __version__

    load_cols, load_units = _load_columns(with_commanded)
    return ParallelChunkWriter(path, channels={
        rf.TOPIC_ISL: (DEVICE_JCS, JCS_COLUMNS, JCS_UNITS),
        rf.TOPIC_LOADCELL: (DEVICE_LOADS, load_cols, load_units)},
        software=f"kneerig {__version__}", chunk_bytes=chunk_bytes, compress=compress,
        workers=workers)


def _trial_times(tr: Any, t_start_ns: int) -> Any:
    """The trial's sample times ``(n,)`` int ns on the recording's timeline, from ``t_start_ns``."""
    import numpy as np

    return t_start_ns + np.rint((tr.time_s - tr.time_s[0]) * 1e9).astype(np.int64)


def _trial_doc(tr: Any, t_ns: Any) -> dict[str, Any]:
    return {
        "name": tr.name, "side": tr.side, "flexion_deg": tr.flexion_deg,
        "start_ns": int(t_ns[0]), "n_samples": tr.n_samples, "t_first_s": float(tr.time_s[0]),
        "offset_m_rad": tr.offset_m_rad.tolist(), "offset_mm_rad": tr.offset.tolist(),
        "sources": dict(tr.sources), "warnings": list(tr.warnings),
        "commanded": tr.commanded is not None, "lag_ms": tr.lag_ms,
        "lag_se_ms": getattr(tr, "lag_se_ms", None), "shift_ms": tr.shift_ms,
        "holds": [{"index": h.index, "i0": h.i0, "i1": h.i1, "window_i0": h.window_i0,
                   "source": h.source} for h in tr.holds],
    }


def _session_and_calibration(*, specimen_id: str, side: str, period_ns: int, block_samples: int,
                             convention: Any, with_commanded: bool,
                             trial_docs: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    from recordings import recording_format as rf
    from kneerig import __version__

    session = {
        "format": rf.FORMAT_VERSION, "specimen_id": specimen_id, "knee_side": side,
        "flexion_deg": None, "operator": "", "date": "2000-01-01T00:00:00+00:00",
        "software_version": f"kneerig {__version__}", "sample_rate_Hz": 1e9 / period_ns,
        "block_samples": block_samples, "start_ns": START_NS, "period_ns": period_ns,
        "simulated": False, "source": "simvitro",
        "simvitro": {"format": IMPORT_FORMAT, "convention": convention,
                     "jcs_columns": list(JCS_COLUMNS),
                     "load_columns": list(_load_columns(with_commanded)[0]),
                     "trials": trial_docs},
    }
    calibration = {"format": CALIBRATION_FORMAT,
                   "note": "imported simVITRO joint coordinates and loads, not volts",
                   "isl": {"adc": dict(_WIDE_ADC)}, "load_cell": {"adc": dict(_WIDE_ADC)}}
    return session, calibration


def _first_period_ns(t_ns: Any) -> int:
    import numpy as np

    return int(np.median(np.diff(t_ns))) if t_ns.size > 1 else 1_000_000


def _emit_trial(writer: Any, tr: Any, t_ns: Any, *, seq: int, signs: Any, with_commanded: bool,
                block_samples: int) -> tuple[int, int]:
    """The trial's sample blocks and events, in time order; returns (next sequence, holds)."""
    import numpy as np

    from recordings import recording_format as rf
    from recordings.simvitro import HOLD_SCALES
    from kneerig.jcs import JCS_NAMES

    from recordings.simvitro import NEUTRAL_FRACTION, neutral_level

    jcs_block, load_block = _record_blocks(tr, with_commanded)
    events = [rf.ProtocolEvent(t_ns=int(t_ns[0]), kind="series_start")]
    means = [tr.hold_means(h) for h in tr.holds]
    fs = np.array([m.get("f_commanded", m["f_mean"]) for m in means]).reshape(-1, 6)
    # a hold loads the DOF whose load differs most from the trial's neutral level (a preload
    # held through the trial loads nothing)
    neutral = [neutral_level(fs[:, j], NEUTRAL_FRACTION * HOLD_SCALES[j]) for j in range(6)] if len(fs) else 0.0
    for h, f in zip(tr.holds, fs):
        ratio = np.abs(f - neutral) / HOLD_SCALES
        ratio[JCS_NAMES.index("flexion")] = 0.0  # position-controlled
        k = int(np.argmax(ratio))
        load_index = signs[k][0] if ratio[k] > NEUTRAL_FRACTION else -1  # -1: a neutral hold
        events.append(rf.ProtocolEvent(t_ns=int(t_ns[h.i0]), kind="load_applied",
                                       load_index=load_index, repeat=h.index))
        events.append(rf.ProtocolEvent(t_ns=int(t_ns[h.i1 - 1]), kind="load_removed",
                                       load_index=load_index, repeat=h.index))
    events.append(rf.ProtocolEvent(t_ns=int(t_ns[-1]), kind="series_end"))
    events.sort(key=lambda e: e.t_ns)
    ei = 0
    for i0, i1, per in _uniform_blocks(t_ns, block_samples):
        while ei < len(events) and events[ei].t_ns < int(t_ns[i0]):
            writer.write_event(events[ei])
            ei += 1
        t0 = int(t_ns[i0])
        writer.write_block(rf.TOPIC_ISL, sequence=seq, t0_ns=t0, period_ns=per,
                           volts=jcs_block[i0:i1])
        writer.write_block(rf.TOPIC_LOADCELL, sequence=seq, t0_ns=t0, period_ns=per,
                           volts=load_block[i0:i1])
        seq += 1
    for e in events[ei:]:
        writer.write_event(e)
    return seq, len(tr.holds)


def _discard(tmp: Path) -> None:
    for p in (tmp, Path(f"{tmp}.flushlog")):
        try:
            p.unlink()
        except OSError:
            pass


def _move_into_place(tmp: Path, out: Path, *, overwrite: bool) -> None:
    if out.exists() and not overwrite:  # appeared meanwhile
        tmp.unlink()
        from kneerig.errors import OutputExistsError

        raise OutputExistsError(f"output {out} exists (use --force to overwrite)")
    if tmp != out:
        os.replace(tmp, out)


def _importing_path(out: Path) -> Path:
    from kneerig.outputs import staged_target

    if staged_target(out) is not None:  # an OutputTransaction's temporary file: write it itself
        return out  # (a SIGKILL then leaves only a .part, which the next writer removes)
    return out.with_name(f".{out.name}.importing")


def write_simvitro_recording(trials: Sequence[Any], path: str | os.PathLike[str], *, overwrite: bool,
                             block_samples: int = DEFAULT_BLOCK_SAMPLES,
                             chunk_bytes: int | None = None, compress: Any = None,
                             workers: int | None = None) -> dict[str, Any]:
    """Write imported trials to one recording (atomically: a temporary file renamed into place)
    with :class:`ParallelChunkWriter` (``compress``, ``workers``: its options).
    :class:`SimVitroImport` writes the same bytes while it reads the trials.

    Returns a summary ``{"path", "trials", "samples", "holds", "warnings"}``.
    """
    from recordings import recording_format as rf
    from kneerig.errors import BadInputError
    from kneerig.jcs import one_side, q_signs

    if not trials:
        raise BadInputError("no trials to import")
    side = one_side((t.side for t in trials), purpose="one specimen per recording")
    warnings = [w for t in trials for w in t.warnings]
    with_commanded = all(t.commanded is not None for t in trials)
    if not with_commanded and any(t.commanded is not None for t in trials):
        warnings.append(_MIXED_COMMANDED)
    # timeline: trial k starts TRIAL_GAP_NS after the previous one's last sample
    plans = []
    t_next = START_NS
    for tr in trials:
        t_ns = _trial_times(tr, t_next)
        plans.append(t_ns)
        t_next = int(t_ns[-1]) + TRIAL_GAP_NS
    session, calibration = _session_and_calibration(
        specimen_id=trials[0].name, side=side, period_ns=_first_period_ns(plans[0]),
        block_samples=block_samples, convention=trials[0].convention,
        with_commanded=with_commanded, trial_docs=[_trial_doc(tr, t) for tr, t in zip(trials, plans)])
    out = Path(path)
    tmp = _importing_path(out)
    writer = _new_writer(tmp, with_commanded=with_commanded, chunk_bytes=chunk_bytes,
                         compress=compress, workers=workers)
    signs = q_signs(side)
    n_holds = 0
    try:
        writer.open(session=session, calibration=calibration, simulation_truth=None, overwrite=True)
        writer.write_event(rf.ProtocolEvent(t_ns=START_NS, kind="session_start"))
        seq = 0
        for tr, t_ns in zip(trials, plans):
            seq, holds = _emit_trial(writer, tr, t_ns, seq=seq, signs=signs,
                                     with_commanded=with_commanded, block_samples=block_samples)
            n_holds += holds
        writer.write_event(rf.ProtocolEvent(t_ns=int(plans[-1][-1]), kind="session_end",
                                            status="completed", reason="imported"))
        writer.close()
    except BaseException:
        writer.abandon()
        _discard(tmp)
        raise
    _move_into_place(tmp, out, overwrite=overwrite)
    return {"path": str(out), "trials": len(trials), "samples": int(sum(t.n_samples for t in trials)),
            "holds": n_holds, "side": side, "warnings": warnings,
            "lag_ms": {t.name: t.lag_ms for t in trials}}


_MIXED_COMMANDED = "some trials lack Kinetics.JCS.Desired: commanded loads not written for any"


class SimVitroImport:
    """The recording of trials given one at a time, in order (:meth:`add`), built as they come:
    each trial's sample blocks and events go into chunks at once, which are compressed on
    threads while the next trial is read; :meth:`finish` writes the file (the session's
    metadata, which describe every trial, come first in it). The bytes are those of
    :func:`write_simvitro_recording` of the same trials (a test checks this).

    The load topic's columns are those of the first trial: if it has commanded loads and a
    later one has none, :meth:`add` returns False and the trials must be written with
    :func:`write_simvitro_recording` (which then writes the measured loads only, as it
    always does for such a set).
    """

    def __init__(self, *, block_samples: int = DEFAULT_BLOCK_SAMPLES, chunk_bytes: int | None = None,
                 compress: Any = None, workers: int | None = None) -> None:
        self.block_samples = int(block_samples)
        if workers is None:  # the reading thread (npTDMS: the GIL) keeps a core of its own
            workers = max(1, min((os.cpu_count() or 2) - 1, 4))
        self._options = {"chunk_bytes": chunk_bytes, "compress": compress, "workers": workers}
        self._writer: Any = None
        self._with_commanded = False
        self._any_commanded = False
        self._signs: Any = None
        self._t_next = START_NS
        self._t_last = START_NS
        self._seq = 0
        self._period_ns = 1_000_000
        self._first: dict[str, Any] = {}
        self._sides: list[str] = []
        self._docs: list[dict[str, Any]] = []
        self._warnings: list[str] = []
        self._lags: dict[str, Any] = {}
        self._samples = 0
        self._holds = 0
        self.sources: list[str] = []
        """Every file the trials were read from, in order."""

    def add(self, tr: Any) -> bool:
        """Build the trial's records; False if the set needs :func:`write_simvitro_recording`."""
        from recordings import recording_format as rf
        from kneerig.jcs import q_signs

        if self._writer is None:
            self._with_commanded = tr.commanded is not None
            self._signs = q_signs(tr.side)  # a set of both sides is refused in finish()
            self._first = {"name": tr.name, "side": tr.side, "convention": tr.convention}
            self._writer = _new_writer(Path(os.devnull), with_commanded=self._with_commanded,
                                       **self._options)
            self._writer.begin()
            self._writer.write_event(rf.ProtocolEvent(t_ns=START_NS, kind="session_start"))
        elif self._with_commanded and tr.commanded is None:
            return False
        self._any_commanded |= tr.commanded is not None
        t_ns = _trial_times(tr, self._t_next)
        if not self._docs:
            self._period_ns = _first_period_ns(t_ns)
        if tr.side == self._first["side"]:
            self._seq, holds = _emit_trial(self._writer, tr, t_ns, seq=self._seq, signs=self._signs,
                                           with_commanded=self._with_commanded,
                                           block_samples=self.block_samples)
            self._holds += holds
        self._sides.append(tr.side)
        self._docs.append(_trial_doc(tr, t_ns))
        self._warnings.extend(tr.warnings)
        self._lags[tr.name] = tr.lag_ms
        self._samples += tr.n_samples
        self.sources.extend(tr.sources)
        self._t_last = int(t_ns[-1])
        self._t_next = self._t_last + TRIAL_GAP_NS
        return True

    def finish(self, path: str | os.PathLike[str], *, overwrite: bool) -> dict[str, Any]:
        """Write the recording to ``path`` (a temporary file renamed into place); the summary of
        :func:`write_simvitro_recording`."""
        from recordings import recording_format as rf
        from kneerig.errors import BadInputError
        from kneerig.jcs import one_side

        if self._writer is None:
            raise BadInputError("no trials to import")
        writer = self._writer
        side = one_side(self._sides, purpose="one specimen per recording")
        warnings = list(self._warnings)
        if not self._with_commanded and self._any_commanded:
            warnings.append(_MIXED_COMMANDED)
        session, calibration = _session_and_calibration(
            specimen_id=self._first["name"], side=side, period_ns=self._period_ns,
            block_samples=self.block_samples, convention=self._first["convention"],
            with_commanded=self._with_commanded, trial_docs=self._docs)
        out = Path(path)
        tmp = _importing_path(out)
        writer.path = tmp
        try:
            writer.write_event(rf.ProtocolEvent(t_ns=self._t_last, kind="session_end",
                                                status="completed", reason="imported"))
            writer.finish(session=session, calibration=calibration, simulation_truth=None,
                          overwrite=True)
        except BaseException:
            self.abandon()
            _discard(tmp)
            raise
        self._writer = None
        _move_into_place(tmp, out, overwrite=overwrite)
        return {"path": str(out), "trials": len(self._docs), "samples": int(self._samples),
                "holds": self._holds, "side": side, "warnings": warnings, "lag_ms": dict(self._lags)}

    def abandon(self) -> None:
        """Stop the compression threads; nothing is written."""
        if self._writer is not None:
            self._writer.abandon()
            self._writer = None


def _record_blocks(tr: Any, with_commanded: bool) -> tuple[Any, Any]:
    """The trial's ``(n, 7)`` JCS and ``(n, 6|12)`` load block arrays (C-contiguous rows)."""
    import numpy as np

    blocks = getattr(tr, "record_blocks", None)
    if blocks is not None:
        jcs7, lb = blocks
        if (jcs7.shape == (tr.n_samples, 7) and np.shares_memory(jcs7, tr.jcs)
                and np.shares_memory(lb, tr.loads)):
            if lb.shape[1] == (12 if with_commanded else 6):
                return jcs7, lb
            return jcs7, np.ascontiguousarray(lb[:, :6])
    jcs7 = np.column_stack([tr.jcs, tr.flexion_angle])
    lb = tr.loads if not with_commanded else np.column_stack([tr.loads, tr.commanded])
    return jcs7, np.ascontiguousarray(lb)


def read_trials(paths: Sequence[str], *, workers: int | None = None, **kw: Any) -> list[Any]:
    """:func:`recordings.simvitro.read_trial` of every path, in order, on up to ``workers``
    threads (default: the CPUs, at most 4; file reads, SHA-256 and most numpy work release the
    GIL), each reading into one reused buffer. The first failing path (in order) raises."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from recordings.simvitro import ReadBuffer, read_trial

    n = min(len(paths), workers or min(os.cpu_count() or 1, 4))
    if n <= 1:
        scratch = ReadBuffer()
        return [read_trial(p, scratch=scratch, **kw) for p in paths]
    local = threading.local()

    def one(p: str) -> Any:
        if not hasattr(local, "scratch"):
            local.scratch = ReadBuffer()
        return read_trial(p, scratch=local.scratch, **kw)

    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="kneerig-import") as pool:
        futures = [pool.submit(one, p) for p in paths]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _refuse_a_trial_given_twice(paths: Sequence[str]) -> None:
    """The same TDMS file named twice (a folder and its file, a link, a repeated argument) would
    import its trial twice: one clear line instead. Paths that do not resolve to a TDMS file
    are left to the reading, which names what is wrong with them."""
    from kneerig.errors import BadInputError
    from recordings.simvitro import SimVitroError, trial_tdms_file

    seen: dict[tuple[int, int], str] = {}
    for p in paths:
        try:
            st = os.stat(trial_tdms_file(Path(p)))
        except (OSError, SimVitroError):
            continue
        key = (st.st_dev, st.st_ino)
        if key in seen:
            raise BadInputError(f"PATH {p} is the trial {seen[key]} again (the same TDMS file): "
                                f"give each trial once")
        seen[key] = p


class _ContentSeen:
    """The trials already read, by the SHA-256 of their TDMS file: the same bytes under another
    name (a copied folder) are imported once, with a warning naming both paths."""

    def __init__(self) -> None:
        self._first: dict[str, str] = {}
        self.warnings: list[str] = []
        self.sources: list[str] = []
        """The files of the trials left out (still inputs: never an output)."""

    def first_time(self, tr: Any, path: str) -> bool:
        digest = tr.content_sha256
        if digest is None:
            return True
        if digest in self._first:
            self.warnings.append(f"PATH {path} has the same content as {self._first[digest]} "
                                 f"(SHA-256 {digest[:16]}...): imported once")
            self.sources.extend(tr.sources)
            return False
        self._first[digest] = path
        return True


def run_import_simvitro(args: argparse.Namespace) -> int:
    import json

    from recordings.simvitro import ReadAhead, load_convention, read_trial
    from kneerig.outputs import transaction

    inputs = [("PATH", p) for p in args.paths] + [
        ("--state-cfg", args.state_cfg), ("--setup-cfg", args.setup_cfg), ("--convention", args.convention)]
    _refuse_a_trial_given_twice(args.paths)
    convention = load_convention(args.convention)
    kw = dict(state_cfg=args.state_cfg, setup_cfg=args.setup_cfg, side=args.side,
              convention=convention, shift_ms=args.shift_ms)
    # every trial is read and checked before anything is written; each one's chunks are built
    # (and compressed on threads while the next one is read) as it comes
    build = SimVitroImport()
    trials = None
    seen = _ContentSeen()
    ahead = ReadAhead()  # the next trial's file is read and hashed meanwhile
    try:
        for i, p in enumerate(args.paths):
            if i + 1 < len(args.paths):
                ahead.prefetch(args.paths[i + 1], state_cfg=args.state_cfg)
            tr = read_trial(p, scratch=ahead, **kw)
            if not seen.first_time(tr, p):
                continue
            if not build.add(tr):
                build.abandon()  # commanded loads in some trials only: the set as a whole
                seen = _ContentSeen()
                trials = [t for t, q in zip(read_trials(args.paths, **kw), args.paths)
                          if seen.first_time(t, q)]
                break
    except BaseException:
        build.abandon()
        raise
    finally:
        ahead.close()
    sources = build.sources if trials is None else [s for tr in trials for s in tr.sources]
    sources += seen.sources
    inputs += [("PATH", src) for src in sources]
    try:
        with transaction(inputs=inputs, force=args.force) as tx:
            staged = tx.path("--out", args.out)
            if trials is None:
                summary = build.finish(staged, overwrite=True)
            else:
                summary = write_simvitro_recording(trials, staged, overwrite=True)
    finally:
        build.abandon()
    summary["path"] = str(args.out)
    summary["warnings"] = seen.warnings + summary["warnings"]
    for w in summary["warnings"]:
        print(f"kneerig: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"wrote {summary['path']}: {summary['trials']} trial(s), {summary['samples']} samples, "
              f"{summary['holds']} holds, {summary['side']} knee")
        lags = [v for v in summary["lag_ms"].values() if v is not None]
        if lags:
            print(f"  load/motion lag (kinematics behind loads, after --shift-ms {args.shift_ms:g}): "
                  f"{min(lags):.1f} .. {max(lags):.1f} ms over {len(lags)} trial(s)")
    return 0


__all__ = ["register", "write_simvitro_recording", "SimVitroImport", "read_trials", "ParallelChunkWriter", "zstd_compressor",
           "IMPORT_ZSTD_LEVEL", "run_import_simvitro", "IMPORT_FORMAT",
           "CALIBRATION_FORMAT", "DEVICE_JCS", "DEVICE_LOADS", "JCS_COLUMNS", "LOAD_COLUMNS"]
