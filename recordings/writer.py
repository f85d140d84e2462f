"""The recording writer: MCAP, zstd chunks, embedded protobuf schemas, crash-safe flushing.

Layout written (``recordings/README.md``): header; metadata records ``session``,
``calibration`` and (simulator only) ``simulation_truth`` FIRST, as top-level records; then
chunks holding the schemas, channels, sample blocks and events; then the summary.

Crash safety: :meth:`RecordingWriter.flush` closes the open chunk, writes it, flushes the stream
and ``os.fsync``s the file (on a background thread, overlapping the next acquisition); :meth:`RecordingWriter.maybe_flush` does so whenever
``flush_interval_s`` of acquisition time have passed since the last flush (2 s by default). After
each flush one JSON line is appended (and fsynced) to the sidecar ``PATH.flushlog``:
``{"flush": k, "t_ns": ..., "bytes": ..., "topics": {topic: [blocks, samples]}, "events": n}``
— the counts that are on disk (the log itself is flushed, not fsynced). The sidecar is removed when the file is finished cleanly.

Any ``OSError`` on the sink becomes :class:`~kneerig.errors.AcquisitionError` (a lost sink is
fatal); the writer then refuses further writes.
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
    """

    def __init__(self, path: str | os.PathLike[str], *, channels: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]],
                 flush_interval_s: float = 2.0, software: str = "kneerig",
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, keep_flushlog: bool = False) -> None:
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
    def _sink_failed(self, error: OSError, doing: str) -> AcquisitionError:
        self._broken = f"cannot write {self.path} ({doing}): {error.strerror or error}"
        return AcquisitionError(self._broken + "; acquisition stopped")

    def _check(self) -> None:
        if self._broken:
            raise AcquisitionError(self._broken)
        if self._mcap is None or self.closed:
            raise AcquisitionError(f"{self.path}: writer is not open")

    def open(self, *, session: dict[str, Any], calibration: dict[str, Any],
             simulation_truth: dict[str, Any] | None, overwrite: bool) -> None:
        """Create the file and write header, metadata, schemas and channels."""
        from mcap.writer import CompressionType, Writer

        try:
            self._file = open(self.path, "wb" if overwrite else "xb")
        except OSError as error:
            raise self._sink_failed(error, "open") from None
        try:
            self._mcap = Writer(self._file, chunk_size=self.chunk_bytes,
                                compression=CompressionType.ZSTD, enable_crcs=True,
                                enable_data_crcs=True)
            self._mcap.start(profile=MCAP_PROFILE, library=self.software)
            for name, doc in ((rf.METADATA_SESSION, session), (rf.METADATA_CALIBRATION, calibration),
                              (rf.METADATA_SIMULATION_TRUTH, simulation_truth)):
                if doc is not None:
                    self._mcap.add_metadata(name, {rf.METADATA_JSON_KEY: json.dumps(doc)})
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
            self._log = open(flushlog_path(self.path), "w", encoding="utf-8")
        except OSError as error:
            raise self._sink_failed(error, "header") from None

    def write_block(self, topic: str, *, sequence: int, t0_ns: int, period_ns: int,
                    volts: np.ndarray) -> None:
        """One sample block (``volts`` ``(n, 6)`` V)."""
        self._check()
        data = rf.encode_sample_block(sequence=sequence, t0_ns=t0_ns, period_ns=period_ns,
                                      volts=volts)
        try:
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
        """Close the file handles without finishing (after a fatal sink error)."""
        try:
            self._stop_syncer()
        except AcquisitionError:
            pass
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


class _Syncer:
    """One background thread that fsyncs the recording and then appends flush-log lines.

    :meth:`request` never blocks on the disk: lines queued while an fsync runs are written after
    the next fsync, which covers their data (it starts after they were queued). The first
    ``OSError`` stops the thread and is kept in :attr:`failure` as ``(error, doing)``.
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
            self._cond.notify()

    def stop(self) -> None:
        """Finish every queued request, then end the thread."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._lines and not self._stopping:
                    self._cond.wait()
                if not self._lines:
                    return
                lines, self._lines = self._lines, []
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


__all__ = ["RecordingWriter", "flushlog_path", "rig_channels", "MCAP_PROFILE"]
