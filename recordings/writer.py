"""The recording writer: MCAP, zstd chunks, embedded protobuf schemas, crash-safe flushing.

Layout written (``recordings/README.md``): header; metadata records ``session``,
``calibration`` and (simulator only) ``simulation_truth`` FIRST, as top-level records; then
chunks holding the schemas, channels, sample blocks and events; then the summary.

Crash safety: :meth:`RecordingWriter.flush` closes the open chunk, writes it, flushes the stream
and ``os.fsync``s the file (on a background thread, overlapping the next acquisition; one fsync
covers every flush before it, and they start at most every :data:`MIN_FSYNC_INTERVAL_S` of wall
clock); :meth:`RecordingWriter.maybe_flush` does so whenever ``flush_interval_s`` of acquisition
time have passed since the last flush (2 s by default). Once a flush's data are fsynced, its JSON
line is appended to the sidecar ``PATH.flushlog``:
``{"flush": k, "t_ns": ..., "bytes": ..., "topics": {topic: [blocks, samples]}, "events": n}``
— the counts that are on disk (the log itself is flushed, not fsynced). The sidecar is removed when the file is finished cleanly.

Any ``OSError`` on the sink becomes :class:`~kneerig.errors.AcquisitionError` (a lost sink is
fatal); the writer then refuses further writes.

The MCAP records of both modes are written by :class:`_McapRecords` (the calls of mcap's
``Writer``, the bytes mcap's ``Writer`` writes for them: ``tests/test_simvitro_fastpaths.py``
compares the two, flushes included):

* live (the default): each chunk is joined, CRC'd and compressed (zstd level 3) on the calling
  thread as it closes (at :meth:`RecordingWriter.flush` or when it is full); flushes, fsyncs and
  the flush log above (acquisition, simulation);
* ``parallel=True``: for a recording written in one go (an import). Each closed chunk is joined,
  CRC'd and compressed on a thread pool (zlib and zstd release the GIL) while the next ones are
  built, and the chunks are written in order. The chunk and data-section CRCs are kept (each
  chunk's taken on its worker, combined with :func:`crc32_combine`). No flush log and no
  :meth:`RecordingWriter.flush`; ``close`` fsyncs.
  :meth:`RecordingWriter.begin` ... :meth:`RecordingWriter.finish` keeps the compressed chunks
  until the session's metadata are known. An ``OSError`` names the output
  (:func:`kneerig.outputs.write_error`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from recordings import recording_format as rf
from kneerig.errors import AcquisitionError

MCAP_PROFILE = "kneerig"
DEFAULT_CHUNK_BYTES = 8 * 1024 * 1024
ZSTD_LEVEL = 3
"""The chunks' zstd level by default: that of ``zstandard.compress`` and of mcap's ``Writer``."""


def flushlog_path(path: str | os.PathLike[str]) -> Path:
    """The sidecar flush log of a recording."""
    return Path(f"{os.fspath(path)}.flushlog")


def rig_channels(rig: Any) -> dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]]:
    """The ``channels`` of :class:`RecordingWriter` for a rig's two sample streams (volts)."""
    return {rf.TOPIC_ISL: ("isl", tuple(rig.pot_channel_names), ("V",) * 6),
            rf.TOPIC_LOADCELL: ("load_cell", tuple(rig.bridge_channel_names), ("V",) * 6)}


class RecordingWriter:
    """Writes one recording. Use :meth:`open`, ``write_*``, then :meth:`close`.

    Parameters
    ----------
    path
        Output file (written in place, as a live rig would).
    channels
        ``{topic: (device, channel_names, units)}`` for the two sample topics.
    flush_interval_s
        Maximum acquisition time between flushes (s).
    software
        Library string of the MCAP header.
    parallel
        The parallel mode (see the module docstring).
    workers
        Compression threads of the parallel mode (default: the CPUs, at most 4).
    compress
        ``bytes -> bytes`` zstd frames (thread-safe; default level 3, the frames
        ``zstandard.compress`` and mcap's ``Writer`` make; see :func:`zstd_compressor`).
    """

    def __init__(self, path: str | os.PathLike[str], *, channels: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]],
                 flush_interval_s: float = 2.0, software: str = "kneerig",
                 chunk_bytes: int | None = DEFAULT_CHUNK_BYTES, keep_flushlog: bool = False,
                 parallel: bool = False, workers: int | None = None, compress: Any = None) -> None:
        if chunk_bytes is None:
            chunk_bytes = DEFAULT_CHUNK_BYTES
        self.parallel = bool(parallel)
        self.workers = max(1, workers or min(os.cpu_count() or 1, 4))
        self._compress = compress
        self.path = Path(path)
        self.channels_spec = channels
        self.flush_interval_ns = int(round(flush_interval_s * 1e9))
        self.software = software
        self.chunk_bytes = chunk_bytes
        self.keep_flushlog = keep_flushlog
        self._file: Any = None
        self._mcap: Any = None
        self._log: Any = None
        self._channel_ids: dict[str, int] = {}
        self._counts: dict[str, list[int]] = {t: [0, 0] for t in rf.SAMPLE_TOPICS}
        self._n_events = 0
        self._n_flushes = 0
        self._last_flush_ns: int | None = None
        self._broken: str | None = None
        self._syncer: _Syncer | None = None
        self.closed = False

    @property
    def broken(self) -> bool:
        """True once a write has failed (every later write raises)."""
        return self._broken is not None

    # ----------------------------------------------------------------------------------------
    def _sink_failed(self, error: OSError, doing: str) -> Exception:
        self._broken = f"cannot write {self.path} ({doing}): {error.strerror or error}"
        if self.parallel:
            from kneerig.outputs import staged_target, write_error

            # a command's staged temporary file is named as the output it becomes (--out REC)
            option, path = staged_target(self.path) or ("recording", str(self.path))
            return write_error(option, path, error)
        return AcquisitionError(self._broken + "; acquisition stopped")

    def _check(self) -> None:
        if self._broken:
            raise AcquisitionError(self._broken)
        if self._mcap is None or self.closed:
            raise AcquisitionError(f"{self.path}: writer is not open")

    def open(self, *, session: dict[str, Any], calibration: dict[str, Any],
             simulation_truth: dict[str, Any] | None, overwrite: bool) -> None:
        """Create the file and write header, metadata, schemas and channels.

        If that fails, the file (and its flush log) is removed again: it holds at most part of
        a header, nothing a reader or ``recover`` could use, and it would block the next run."""
        self._create_file(overwrite)
        try:
            self._mcap = self._new_records(self._file)
            self._start(session, calibration, simulation_truth)
            self._register_channels()
            if not self.parallel:
                self._log = open(flushlog_path(self.path), "w", encoding="utf-8")
        except BaseException as error:
            self._abandon()
            if isinstance(error, OSError):
                raise self._sink_failed(error, "header") from None
            raise

    def _abandon(self) -> None:
        """Close and remove the file :meth:`open` created (and its flush log, if it made one)."""
        paths = [self.path] + ([flushlog_path(self.path)] if self._log is not None else [])
        for handle in (self._log, self._file):
            if handle is not None:
                try:
                    handle.close()
                except OSError:
                    pass
        self._log = self._file = self._mcap = None
        self.closed = True
        for path in paths:
            try:
                os.unlink(path)
            except OSError:
                pass

    def begin(self) -> None:
        """Parallel mode: start the records without a file (the schemas and channels open the
        first chunk); blocks and events can be added and their chunks are compressed meanwhile,
        and :meth:`finish` writes the file once the session's metadata are known. The bytes are
        those of :meth:`open` ... :meth:`close` with the same metadata."""
        if not self.parallel:
            raise ValueError("begin/finish need the parallel mode")
        self._mcap = self._new_records(None)
        self._register_channels()

    def finish(self, *, session: dict[str, Any], calibration: dict[str, Any],
               simulation_truth: dict[str, Any] | None, overwrite: bool) -> None:
        """After :meth:`begin`: create the file (at :attr:`path`), write its header and
        metadata, then every chunk, the summary and footer (as :meth:`close`)."""
        self._check()
        self._create_file(overwrite)
        try:
            self._mcap.attach(self._file)
            self._start(session, calibration, simulation_truth)
        except OSError as error:
            raise self._sink_failed(error, "header") from None
        self.close()

    def _create_file(self, overwrite: bool) -> None:
        try:
            self._file = open(self.path, "wb" if overwrite else "xb")
        except OSError as error:
            raise self._sink_failed(error, "open") from None

    def _new_records(self, file: Any) -> _McapRecords:
        """The MCAP record writer of this mode: chunks packed on a pool (parallel) or as they
        close (live)."""
        return _McapRecords(file, chunk_size=self.chunk_bytes,
                            workers=self.workers if self.parallel else 0,
                            compress=self._compress or zstd_compressor(ZSTD_LEVEL))

    def _start(self, session: dict[str, Any], calibration: dict[str, Any],
               simulation_truth: dict[str, Any] | None) -> None:
        """The header and the metadata records, first in the file."""
        self._mcap.start(profile=MCAP_PROFILE, library=self.software)
        for name, doc in ((rf.METADATA_SESSION, session), (rf.METADATA_CALIBRATION, calibration),
                          (rf.METADATA_SIMULATION_TRUTH, simulation_truth)):
            if doc is not None:
                self._mcap.add_metadata(name, {rf.METADATA_JSON_KEY: json.dumps(doc)})

    def _register_channels(self) -> None:
        """The two schemas and the three channels (the first records of the first chunk)."""
        data = rf.file_descriptor_set_bytes()
        sb = self._mcap.register_schema(rf.SAMPLE_BLOCK_SCHEMA, "protobuf", data)
        ev = self._mcap.register_schema(rf.PROTOCOL_EVENT_SCHEMA, "protobuf", data)
        for topic in rf.SAMPLE_TOPICS:
            device, names, units = self.channels_spec[topic]
            self._channel_ids[topic] = self._mcap.register_channel(
                topic, "protobuf", sb, {rf.CHANNEL_DEVICE_KEY: device,
                                        rf.CHANNEL_NAMES_KEY: ",".join(names),
                                        rf.CHANNEL_UNITS_KEY: ",".join(units)})
        self._channel_ids[rf.TOPIC_EVENTS] = self._mcap.register_channel(
            rf.TOPIC_EVENTS, "protobuf", ev, {rf.CHANNEL_DEVICE_KEY: "protocol"})

    def write_block(self, topic: str, *, sequence: int, t0_ns: int, period_ns: int,
                    volts: np.ndarray) -> None:
        """One sample block (``volts`` ``(n, c)``; V for a rig). In the parallel mode the
        samples are copied once, by the worker that joins the chunk."""
        self._check()
        try:
            if self.parallel:
                head, samples = rf.encode_sample_block_parts(sequence=sequence, t0_ns=t0_ns,
                                                             period_ns=period_ns, volts=volts)
                self._mcap.add_message_parts(self._channel_ids[topic], t0_ns, sequence, head, samples)
            else:
                data = rf.encode_sample_block(sequence=sequence, t0_ns=t0_ns, period_ns=period_ns,
                                              volts=volts)
                self._mcap.add_message(self._channel_ids[topic], log_time=t0_ns, data=data,
                                       publish_time=t0_ns, sequence=sequence)
        except OSError as error:
            raise self._sink_failed(error, "sample block") from None
        c = self._counts[topic]
        c[0] += 1
        c[1] += int(volts.shape[0])

    def write_event(self, event: rf.ProtocolEvent) -> None:
        """One protocol event."""
        self._check()
        try:
            self._mcap.add_message(self._channel_ids[rf.TOPIC_EVENTS], log_time=event.t_ns,
                                   data=rf.encode_event(event), publish_time=event.t_ns,
                                   sequence=self._n_events)
        except OSError as error:
            raise self._sink_failed(error, "event") from None
        self._n_events += 1

    def maybe_flush(self, t_ns: int) -> bool:
        """Flush if ``flush_interval_s`` of acquisition time passed since the last flush."""
        if self._last_flush_ns is None:
            self._last_flush_ns = t_ns
        if t_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.flush(t_ns)
            return True
        return False

    def flush(self, t_ns: int | None = None) -> None:
        """Close the open chunk and write it; fsync it and log the on-disk counts.

        The ``fsync`` and the flush-log line run on one background thread (:class:`_Syncer`) so
        that acquisition goes on while the disk catches up (fsync releases the GIL); requests
        that arrive while an fsync runs are covered by the next one, and a log line is written
        only after an fsync that began after its data were written. A failed fsync is raised
        at the next flush or at close, so a lost sink stops acquisition within one flush
        interval.
        """
        self._check()
        if self.parallel:
            raise ValueError("the parallel mode writes in one go: no flush")
        if self._syncer is None:
            self._syncer = _Syncer(self._file, self._log)
        self._raise_sync_failure()
        try:
            self._mcap.flush()
            self._file.flush()  # the chunk is in the page cache now: it survives a killed process
            size = self._file.tell()
        except OSError as error:
            raise self._sink_failed(error, "flush") from None
        if t_ns is not None:
            self._last_flush_ns = t_ns
        self._n_flushes += 1
        self._syncer.request(json.dumps({
            "flush": self._n_flushes, "t_ns": t_ns, "bytes": size,
            "topics": {t: list(c) for t, c in self._counts.items()},
            "events": self._n_events}) + "\n")

    def _raise_sync_failure(self) -> None:
        failure = self._syncer.failure if self._syncer is not None else None
        if failure is not None:
            error, doing = failure
            raise self._sink_failed(error, doing)

    def _stop_syncer(self) -> None:
        """Wait for every requested fsync and log line; stop the thread; raise a failure."""
        if self._syncer is not None:
            self._syncer.stop()
            self._raise_sync_failure()
            self._syncer = None

    @property
    def n_events(self) -> int:
        """Protocol events written so far."""
        return self._n_events

    def close(self) -> None:
        """Finish the file (summary, footer), fsync and close; remove the flush log."""
        if self.closed:
            return
        self._check()
        self._stop_syncer()
        try:
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
        except OSError as error:
            raise self._sink_failed(error, "finish") from None
        self.closed = True
        if self._log is not None:
            self._log.close()
            if not self.keep_flushlog:
                try:
                    flushlog_path(self.path).unlink()
                except OSError:
                    pass

    def abandon(self) -> None:
        """Close the file handles without finishing (after a fatal sink error); in the parallel
        mode, stop the compression threads first."""
        try:
            self._stop_syncer()
        except AcquisitionError:
            pass
        if self._mcap is not None:
            self._mcap.abandon()
        for handle in (self._file, self._log):
            try:
                if handle is not None:
                    handle.close()
            except OSError:
                pass
        self.closed = True

    @property
    def counts(self) -> dict[str, tuple[int, int]]:
        """Blocks and samples written so far per sample topic."""
        return {t: (c[0], c[1]) for t, c in self._counts.items()}


MIN_FSYNC_INTERVAL_S = 0.1
"""The flush log's fsyncs start at least this far apart (wall clock, s): see :class:`_Syncer`."""


class _Syncer:
    """One background thread that fsyncs the recording and then appends flush-log lines.

    :meth:`request` never blocks on the disk: lines queued while an fsync runs are written after
    the next fsync, which covers their data (it starts after they were queued). An fsync starts
    at most every :data:`MIN_FSYNC_INTERVAL_S` (except the last, at :meth:`stop`): a simulation
    faster than real time asks for a flush every few hundred microseconds, and syncing each one
    would cost it a disk commit per flush; a rig at its 2 s flush interval never waits. The
    first ``OSError`` stops the thread and is kept in :attr:`failure` as ``(error, doing)``.
    """

    def __init__(self, data_file: Any, log_file: Any) -> None:
        import threading

        self._data = data_file
        self._log = log_file
        self._cond = threading.Condition()
        self._lines: list[str] = []
        self._stopping = False
        self.failure: tuple[OSError, str] | None = None
        self._thread = threading.Thread(target=self._run, name="kneerig-fsync", daemon=True)
        self._thread.start()

    def request(self, line: str) -> None:
        with self._cond:
            self._lines.append(line)
            if len(self._lines) == 1:  # else the thread already has lines to wait for or sync
                self._cond.notify()

    def stop(self) -> None:
        """Finish every queued request, then end the thread."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join()

    def _run(self) -> None:
        import time

        due = 0.0  # monotonic time before which the next fsync does not start
        while True:
            with self._cond:
                # until lines are queued and their fsync is due, or the writer stops
                while not self._stopping and (not self._lines or time.monotonic() < due):
                    self._cond.wait(due - time.monotonic() if self._lines else None)
                if not self._lines:
                    return
                lines, self._lines = self._lines, []
            due = time.monotonic() + MIN_FSYNC_INTERVAL_S
            doing = "fsync"
            try:
                os.fsync(self._data.fileno())
                doing = "flush log"
                self._log.write("".join(lines))
                self._log.flush()  # in the page cache: survives a killed process
            except OSError as error:
                with self._cond:
                    self.failure = (error, doing)
                    self._lines.clear()
                return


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


def mcap_records(file: Any, *, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> "_McapRecords":
    """The record writer of :class:`RecordingWriter`'s live mode for a caller that writes MCAP
    records itself (``recover`` copying what it salvaged): mcap ``Writer``'s calls, level-3 zstd
    chunks, chunk and data-section CRCs, the summary and footer at ``finish``. Message data are
    kept by reference until their chunk closes: pass bytes that stay as they are."""
    return _McapRecords(file, chunk_size=chunk_bytes, workers=0,
                        compress=zstd_compressor(ZSTD_LEVEL))


class _McapRecords:
    """The MCAP records of a recording: the calls :class:`RecordingWriter` makes of mcap's
    ``Writer`` (``start``, ``add_metadata``, ``register_schema``, ``register_channel``,
    ``add_message``, ``flush``, ``finish``) writing the same records. Each closed chunk is
    joined, CRC'd and compressed on a pool of ``workers`` threads and written in order, or with
    ``workers=0`` on the calling thread as it closes. ``file`` may be ``None`` until
    :meth:`attach` (the chunks are kept meanwhile)."""

    def __init__(self, file: Any, *, chunk_size: int, workers: int, compress: Any) -> None:
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        self._file = file
        self.chunk_size = int(chunk_size)
        self._compress = compress
        self._workers = workers
        self._pool = (ThreadPoolExecutor(max_workers=workers, thread_name_prefix="kneerig-chunk")
                      if workers > 0 else None)
        self._pending: deque[tuple[Any, tuple[int, int, int, list[Any]]]] = deque()
        self._pos = 0
        self._crc = 0
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._chunk_indexes: list[Any] = []
        self._counts: dict[int, int] = {}
        self._n_messages = 0
        self._t_min = self._t_max = 0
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

    def _write(self, data: bytes | memoryview) -> None:
        import zlib

        self._file.write(data)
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

    def _close_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        pieces = self._pieces
        meta = (self._chunk_t0, self._chunk_t1, self._size, list(self._indexes.values()))
        self._n_chunks += 1
        if self._pool is not None:
            packed = self._pool.submit(self._pack, pieces, meta)
        else:
            from concurrent.futures import Future

            packed = Future()
            packed.set_result(self._pack(pieces, meta))
        self._pending.append((packed, meta))
        self._new_chunk()
        while self._file is not None and len(self._pending) > 2 * self._workers:
            self._write_chunk(*self._pending.popleft())  # (without a file: kept until attach)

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
        crc = (zlib.crc32(index_bytes, zlib.crc32(compressed, zlib.crc32(head)))
               if self._pool is not None else None)  # (packed on the writing thread: see there)
        return head, compressed, index_bytes, index_offsets, crc

    def _write_chunk(self, future: Any, meta: tuple[int, int, int, list[Any]]) -> None:
        from mcap.records import ChunkIndex

        t0, t1, size, _ = meta
        head, compressed, index_bytes, index_offsets, crc = future.result()
        start = self._pos
        if crc is None:  # packed on this thread: written and CRC'd as any record
            for part in (head, compressed, index_bytes):
                self._write(part)
        else:  # the worker's CRC of them, combined without reading them again
            n = len(head) + len(compressed) + len(index_bytes)
            for part in (head, compressed, index_bytes):
                self._file.write(part)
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

    # -- mcap Writer's calls ----------------------------------------------------------------
    def attach(self, file: Any) -> None:
        """The file the records go to (after a start without one)."""
        self._file = file

    def start(self, *, profile: str, library: str) -> None:
        from mcap.records import Header
        from mcap.writer import MCAP0_MAGIC

        self._write(MCAP0_MAGIC)
        self._write(self._record_bytes(Header(profile, library)))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        b = self._record_bytes(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(b), name=name))
        self._write(b)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema

        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._add_record(self._record_bytes(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str]) -> int:
        from mcap.records import Channel

        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=metadata)
        self._channels.append(channel)
        self._add_record(self._record_bytes(channel))
        return channel.id

    def add_message(self, channel_id: int, *, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        self._add_message(channel_id, log_time, publish_time, sequence, b"", data)

    def add_message_parts(self, channel_id: int, t_ns: int, sequence: int, head: bytes,
                          data: Any) -> None:
        """One message at ``t_ns`` (log and publish time) whose data are ``head + data`` (not
        joined here: by the worker)."""
        self._add_message(channel_id, t_ns, t_ns, sequence, head, data)

    def _add_message(self, channel_id: int, t_ns: int, publish_ns: int, sequence: int,
                     head: bytes, data: Any) -> None:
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
        self._add_record(struct.pack("<BQHIQQ", 0x05, 22 + n, channel_id, sequence, t_ns,
                                     publish_ns))
        if head:
            self._add_record(head)
        self._add_record(data)
        if self._size > self.chunk_size:
            self._close_chunk()

    def flush(self) -> None:
        """Close the chunk in progress (if it holds a message) and write every closed chunk (as
        mcap's ``Writer.flush``; the caller flushes and fsyncs the file)."""
        self._close_chunk()
        while self._pending:
            self._write_chunk(*self._pending.popleft())

    def finish(self) -> None:
        """The last chunk, data end, summary and footer (as mcap's ``Writer.finish``)."""
        import struct
        import zlib

        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset
        from mcap.writer import MCAP0_MAGIC

        self.flush()
        if self._pool is not None:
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

    def abandon(self) -> None:
        """Stop the pool (queued chunks cancelled); the caller closes the file."""
        for future, _ in self._pending:
            future.cancel()
        if self._pool is not None:
            self._pool.shutdown()

__all__ = ["RecordingWriter", "flushlog_path", "rig_channels", "MCAP_PROFILE", "zstd_compressor",
           "crc32_combine", "mcap_records"]

