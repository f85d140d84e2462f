"""Writer/reader round trips, simulated recordings checked independently, damaged files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recordings import recording_format as rf
from recordings.reader import (MetadataRecord, RecordingReader, read_all_samples, read_header,
                                read_events, times_s)
from acquisition.rigid import invert, move_wrench, pose_from_q, q_from_pose
from recordings.writer import RecordingWriter, flushlog_path
from kneerig.errors import DamagedRecordingError, RecordingError
from kneerig.testing import run

TINY = ["--rate", "100", "--settle-s", "2", "--baseline-s", "1", "--hold-s", "3",
        "--recovery-s", "1", "--repeats", "1"]


def _channels():
    return {rf.TOPIC_ISL: ("isl", tuple(f"pot_{j}" for j in range(1, 7)), ("V",) * 6),
            rf.TOPIC_LOADCELL: ("load_cell", tuple(f"bridge_{j}" for j in range(1, 7)), ("V",) * 6)}


def _write_random(path: Path, *, n_blocks: int, block: int, seed: int = 0, finish: bool = True):
    rng = np.random.default_rng(seed)
    w = RecordingWriter(path, channels=_channels(), flush_interval_s=2.0)
    session = {"format": rf.FORMAT_VERSION, "start_ns": 10**18, "specimen_id": "x"}
    cal = {"format": "kneerig.calibration.v1", "isl": {"a": [1.5, 2]}, "load_cell": {}}
    w.open(session=session, calibration=cal, simulation_truth={"seed": seed}, overwrite=False)
    written = {t: [] for t in rf.SAMPLE_TOPICS}
    events = [rf.ProtocolEvent(t_ns=10**18, kind="session_start")]
    w.write_event(events[0])
    period = 10_000_000
    for b in range(n_blocks):
        t0 = 10**18 + b * block * period
        for topic in rf.SAMPLE_TOPICS:
            v = rng.normal(size=(block, 6))
            written[topic].append(v)
            w.write_block(topic, sequence=b, t0_ns=t0, period_ns=period, volts=v)
        if b % 3 == 1:
            ev = rf.ProtocolEvent(t_ns=t0 + 5, kind="load_applied", series="intact",
                                  load_index=b % 6, repeat=0, nominal_wrench=(1.0,) * 6)
            w.write_event(ev)
            events.append(ev)
        w.maybe_flush(t0 + block * period)
    if finish:
        end = rf.ProtocolEvent(t_ns=10**18 + n_blocks * block * period, kind="session_end",
                               status="completed", reason="done")
        w.write_event(end)
        events.append(end)
        w.close()
    else:
        w.flush()
        w.abandon()
    return session, cal, {t: np.concatenate(v) for t, v in written.items()}, events


def test_round_trip_exact(tmp_path):
    path = tmp_path / "r.mcap"
    session, cal, written, events = _write_random(path, n_blocks=25, block=50)
    reader = RecordingReader(path, validate_crcs=True, include_simulation_truth=True)
    got = {t: [] for t in rf.SAMPLE_TOPICS}
    got_events, metas, seqs = [], [], {t: [] for t in rf.SAMPLE_TOPICS}
    for item in reader:
        if isinstance(item, MetadataRecord):
            metas.append(item)
        elif isinstance(item, rf.ProtocolEvent):
            got_events.append(item)
        else:
            topic, block = item
            got[topic].append(block.volts)
            seqs[topic].append(block.sequence)
    for t in rf.SAMPLE_TOPICS:
        np.testing.assert_array_equal(np.concatenate(got[t]), written[t])
        assert seqs[t] == list(range(25))
    assert got_events == events
    assert [m.name for m in metas] == ["session", "calibration", "simulation_truth"]
    assert metas[0].data == session and metas[1].data == cal
    rep = reader.report
    assert rep.complete and rep.problem is None and rep.has_summary
    assert rep.topics[rf.TOPIC_ISL].samples == 25 * 50
    assert not flushlog_path(path).exists()  # removed on a clean finish
    hdr = read_header(path)
    assert hdr.session == session and hdr.calibration == cal
    assert hdr.channels[rf.TOPIC_LOADCELL].channel_names == _channels()[rf.TOPIC_LOADCELL][1]
    assert hdr.channels[rf.TOPIC_ISL].units == ("V",) * 6


def test_reader_never_yields_truth_by_default(tmp_path):
    path = tmp_path / "r.mcap"
    _write_random(path, n_blocks=3, block=10)
    names = [i.name for i in RecordingReader(path) if isinstance(i, MetadataRecord)]
    assert names == ["session", "calibration"]


def test_times_s_converted_once_exactly():
    block = rf.SampleBlock(sequence=0, t0_ns=1_700_000_000_123_456_789, period_ns=1_000_000,
                           volts=np.zeros((4, 6)))
    t = times_s(block, 1_700_000_000_000_000_000)
    np.testing.assert_array_equal(t, (123_456_789 + np.arange(4) * 1_000_000) / 1e9)
    assert t.dtype == np.float64


@pytest.fixture(scope="module")
def complete_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "c.mcap"
    _write_random(path, n_blocks=40, block=100, seed=3)
    return path


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 1.0))
def test_cut_off_file_reads_a_prefix(complete_file, tmp_path_factory, fraction):
    data = complete_file.read_bytes()
    cut = int(fraction * (len(data) - 1))
    path = tmp_path_factory.mktemp("cut") / "cut.mcap"
    path.write_bytes(data[:cut])
    _, written, _ = None, read_all_samples(complete_file, rf.TOPIC_ISL)[1], None
    if cut < 8:
        with pytest.raises(RecordingError):
            list(RecordingReader(path))
        return
    reader = RecordingReader(path)
    volts = [b.volts for topic, b in (i for i in reader if isinstance(i, tuple)) if topic == rf.TOPIC_ISL]
    got = np.concatenate(volts) if volts else np.empty((0, 6))
    np.testing.assert_array_equal(got, written[: len(got)])
    assert not reader.report.complete
    assert reader.report.truncated
    with pytest.raises(DamagedRecordingError, match="cut off"):
        list(RecordingReader(path, strict=True))


def test_crc_damage_detected(complete_file, tmp_path):
    data = bytearray(complete_file.read_bytes())
    # flip a byte in the middle of the file (inside a chunk's compressed data)
    data[len(data) // 2] ^= 0xFF
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    reader = RecordingReader(path, validate_crcs=True)
    for _ in reader:
        pass
    assert reader.report.problem is not None and not reader.report.truncated
    assert not reader.report.complete
    with pytest.raises(DamagedRecordingError) as info:
        list(RecordingReader(path, validate_crcs=True, strict=True))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_not_an_mcap(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_header(path)
    with pytest.raises(RecordingError, match="cannot open"):
        read_header(tmp_path / "missing.mcap")


# --------------------------------------------------------------------------------------------
# simulated recordings
# --------------------------------------------------------------------------------------------
def _dh(row, th):
    c, s = math.cos(th + row["theta_offset_rad"]), math.sin(th + row["theta_offset_rad"])
    ca, sa = math.cos(row["alpha_rad"]), math.sin(row["alpha_rad"])
    a, d = row["a_mm"], row["d_mm"]
    return np.array([[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d],
                     [0, 0, 0, 1]])


def _pose_from_calibration(cal, v):
    """Independent voltage -> T_femur_tibia from the calibration dict (README formulas)."""
    isl = cal["isl"]
    T = np.array(isl["T_femur_base"])
    for row, pot, vj in zip(isl["dh"], isl["potentiometers"], v):
        o, g, c = pot["offset_V"], pot["gain_V_per_rad"], pot["quadratic_V_per_rad2"]
        th = (-g + math.sqrt(g * g + 4 * c * (vj - o))) / (2 * c) if c else (vj - o) / g
        T = T @ _dh(row, th)
    return T @ np.array(isl["T_flange_tibia"])


@pytest.fixture(scope="module")
def ideal_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "ideal.mcap"
    assert run("simulate", "--out", str(path), "--noise", "none", *TINY).returncode == 0
    return path


def test_ideal_recording_recovers_truth(ideal_recording):
    """--noise none: calibrated voltages give the simulated pose and K exactly (independent code)."""
    reader = RecordingReader(ideal_recording, include_simulation_truth=True)
    pot, bri, tns, events = [], [], [], []
    for item in reader:
        if isinstance(item, rf.ProtocolEvent):
            events.append(item)
        elif isinstance(item, tuple):
            (pot if item[0] == rf.TOPIC_ISL else bri).append(item[1].volts)
            if item[0] == rf.TOPIC_ISL:
                tns.append(item[1].times_ns())
    assert reader.report.complete and reader.report.session_end.status == "completed"
    P, B, t = np.concatenate(pot), np.concatenate(bri), np.concatenate(tns)
    cal, truth = reader.metadata["calibration"], reader.metadata["simulation_truth"]
    lc = cal["load_cell"]
    C, z0, Ttl = (np.array(lc["matrix_wrench_per_V"]), np.array(lc["zero_V"]),
                  np.array(lc["T_tibia_loadcell"]))
    loads = {(d["series"], d["load_index"]): np.array(d["actual_wrench"]) for d in truth["loads"]}
    for series in ("intact", "acl_cut"):
        applied = [e for e in events if e.series == series and e.kind == "load_applied"]
        assert [e.load_index for e in applied] == list(range(6))
        T_eq_true = np.array(truth["T_femur_eq"][series])
        K = np.array(truth["K_joint_rad"][series])
        k0 = int(np.searchsorted(t, applied[0].t_ns)) - 1  # last baseline sample
        T_eq = _pose_from_calibration(cal, P[k0])
        np.testing.assert_allclose(T_eq, T_eq_true, atol=1e-9)
        U, F = np.zeros((6, 6)), np.zeros((6, 6))
        for e in applied:
            k = int(np.searchsorted(t, e.t_ns)) + 5
            T = _pose_from_calibration(cal, P[k])
            # the simulated pose: T_eq @ pose(K^-1 dF) (linear, static specimen)
            q_true = np.linalg.solve(K, loads[(series, e.load_index)])
            np.testing.assert_allclose(T, T_eq_true @ pose_from_q(q_true), atol=1e-9)
            Tr = invert(T_eq) @ T
            w_t = move_wrench(C @ (B[k] - z0), Ttl)
            f = np.r_[Tr[:3, :3] @ w_t[:3], Tr[:3, :3] @ w_t[3:]]
            Trb = invert(T_eq) @ _pose_from_calibration(cal, P[k0])
            wb = move_wrench(C @ (B[k0] - z0), Ttl)
            fb = np.r_[Trb[:3, :3] @ wb[:3], Trb[:3, :3] @ wb[3:]]
            U[:, e.load_index] = q_from_pose(Tr)
            F[:, e.load_index] = f - fb
        np.testing.assert_allclose(F @ np.linalg.inv(U), K, rtol=1e-8, atol=1e-6 * np.abs(K).max())


def test_ideal_recording_layout(ideal_recording):
    hdr = read_header(ideal_recording)
    s = hdr.session
    assert s["format"] == rf.FORMAT_VERSION and s["knee_side"] == "right"
    assert s["sample_rate_Hz"] == 100.0 and s["block_samples"] == 50
    assert s["date"] == "2024-01-15T09:00:00+00:00"
    assert hdr.simulation_truth is None
    rep, events = read_events(ideal_recording, validate_crcs=True)
    assert rep.complete
    kinds = [e.kind for e in events]
    assert kinds[0] == "session_start" and kinds[-1] == "session_end"
    assert kinds.index("acl_cut") > kinds.index("series_end")
    times = [e.t_ns for e in events]
    assert times == sorted(times)
    duration_s = 2 * (2 + 6 * (1 + 3 + 1))
    assert rep.topics[rf.TOPIC_ISL].samples == duration_s * 100
    assert rep.topics[rf.TOPIC_LOADCELL].samples == duration_s * 100
    assert rep.topics[rf.TOPIC_ISL].gaps == 0


def test_same_seed_identical_file(tmp_path):
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    args = [*TINY, "--series", "intact", "--loads", "0,3"]
    assert run("simulate", "--out", str(a), "--seed", "7", *args).returncode == 0
    assert run("simulate", "--out", str(b), "--seed", "7", *args).returncode == 0
    assert run("simulate", "--out", str(c), "--seed", "8", *args).returncode == 0
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_paper_noise_load_cell_sees_misalignment(tmp_path):
    """Paper noise: the measured wrench has off-axis components (the real, misaligned load)."""
    path = tmp_path / "p.mcap"
    assert run("simulate", "--out", str(path), *TINY, "--series", "intact", "--loads", "0").returncode == 0
    reader = RecordingReader(path, include_simulation_truth=True)
    items = list(reader)
    truth = reader.metadata["simulation_truth"]
    actual = np.array(truth["loads"][0]["actual_wrench"])
    assert np.abs(actual[1:]).max() > 0.01  # off-axis components
    lc = reader.metadata["calibration"]["load_cell"]
    B = np.concatenate([b.volts for tpc, b in (i for i in items if isinstance(i, tuple))
                        if tpc == rf.TOPIC_LOADCELL])
    C, z0 = np.array(lc["matrix_wrench_per_V"]), np.array(lc["zero_V"])
    w = move_wrench((B - z0) @ C.T, np.array(lc["T_tibia_loadcell"]))  # tibial axes
    P = np.concatenate([b.volts for tpc, b in (i for i in items if isinstance(i, tuple))
                        if tpc == rf.TOPIC_ISL])
    ev = next(e for e in items if isinstance(e, rf.ProtocolEvent) and e.kind == "load_applied")
    k = (ev.t_ns - reader.metadata["session"]["start_ns"]) // 10_000_000
    cal = reader.metadata["calibration"]
    T_eq = np.mean([_pose_from_calibration(cal, P[j]) for j in range(k - 90, k)], axis=0)
    def f_eq(j):  # wrench at the tibial origin in equilibrium axes
        R = (invert(T_eq) @ _pose_from_calibration(cal, P[j]))[:3, :3]
        return np.r_[R @ w[j, :3], R @ w[j, 3:]]
    dw = (np.mean([f_eq(j) for j in range(k + 200, k + 290)], axis=0)
          - np.mean([f_eq(j) for j in range(k - 90, k)], axis=0))
    np.testing.assert_allclose(dw[:3], actual[:3], atol=0.6)
    np.testing.assert_allclose(dw[3:], actual[3:], atol=30.0)
    assert json.dumps(truth)  # serializable record


def _rewrite_with_bad_content(src: Path, dst: Path, *, bad_block: int, bad_event: int) -> None:
    """Copy ``src`` with mcap's writer; the ``bad_block``-th sample block and the ``bad_event``-th
    event get bytes that do not decode, one message goes to an undeclared channel and one metadata
    record is not JSON (the framing and every CRC stay valid)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start("kneerig", "")
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        chans = {cid: w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], dict(c.metadata))
                 for cid, c in summary.channels.items()}
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        w.add_metadata("notes", {rf.METADATA_JSON_KEY: "{not json"})
        n_block = n_event = 0
        for _, c, m in reader.iter_messages(log_time_order=False):
            data = m.data
            if c.topic in rf.SAMPLE_TOPICS:
                if n_block == bad_block:
                    data = b"\xff\xff\xff"  # wire type 7: not a SampleBlock
                n_block += 1
            elif c.topic == rf.TOPIC_EVENTS:
                if n_event == bad_event:
                    data = b"\xff\xff\xff"
                    w.add_message(max(chans.values()) + 7, m.log_time, m.data, m.publish_time)
                n_event += 1
            w.add_message(chans[c.id], m.log_time, data, m.publish_time)
        w.finish()


def test_skip_undecodable_counts_and_goes_on(tmp_path):
    src = tmp_path / "good.mcap"
    _write_random(src, n_blocks=12, block=10)
    bad = tmp_path / "bad.mcap"
    _rewrite_with_bad_content(src, bad, bad_block=5, bad_event=2)
    want = {t: sum(1 for item in RecordingReader(src) if isinstance(item, tuple) and item[0] == t)
            for t in rf.SAMPLE_TOPICS}
    n_events = sum(1 for item in RecordingReader(src) if isinstance(item, rf.ProtocolEvent))
    # by default the first undecodable content stops the pass (and strict raises)
    strict_default = RecordingReader(bad, validate_crcs=True)
    list(strict_default)
    assert strict_default.report.problem is not None and not strict_default.report.complete
    assert strict_default.report.status == "damaged"
    with pytest.raises(DamagedRecordingError):
        list(RecordingReader(bad, strict=True))
    # skip_undecodable: everything else is read, each skip is counted, the file is intact
    reader = RecordingReader(bad, validate_crcs=True, skip_undecodable=True, strict=True)
    items = list(reader)
    got = {t: sum(1 for item in items if isinstance(item, tuple) and item[0] == t) for t in rf.SAMPLE_TOPICS}
    rep = reader.report
    # the framing is intact (no problem), but content that does not decode makes the file
    # 'damaged', as `check` calls it (one classification for info/check/identify)
    assert rep.problem is None and rep.status == "damaged" and not rep.complete
    assert sum(got.values()) == sum(want.values()) - 1 and rep.bad_blocks == 1
    assert sum(isinstance(item, rf.ProtocolEvent) for item in items) == n_events - 1
    assert (rep.bad_events, rep.bad_metadata, rep.unknown_channel_messages) == (1, 1, 1)
    assert [i.name for i in items if isinstance(i, MetadataRecord)] == ["session", "calibration"]


def test_missing_file_says_so(tmp_path):
    with pytest.raises(RecordingError, match="does not exist"):
        list(RecordingReader(tmp_path / "missing.mcap"))
    with pytest.raises(RecordingError, match="is a directory"):
        list(RecordingReader(tmp_path))


@pytest.mark.parametrize("failure", [RuntimeError("an internal error"), OSError(28, "No space left on device")])
def test_a_recording_that_never_got_its_header_is_removed(tmp_path, monkeypatch, failure):
    # writing the header fails: the file holds nothing a reader or recover could use, so it is
    # removed instead of blocking the next run without --force; a full disk is one line (exit 1,
    # an acquisition that failed)
    out = tmp_path / "x.mcap"

    def fail(self):
        raise failure

    with monkeypatch.context() as patch:
        patch.setattr(RecordingWriter, "_register_channels", fail)
        if isinstance(failure, OSError):
            code, _out, err = run("simulate", "--out", out, "--rate", "10", "--hold-s", "1")
            assert code == 1 and len(err.strip().splitlines()) == 1 and "No space left" in err, err
        else:
            with pytest.raises(RuntimeError):
                run("simulate", "--out", out, "--rate", "10", "--hold-s", "1")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    code, _out, err = run("simulate", "--out", out, "--rate", "10", "--hold-s", "1")
    assert code == 0 and out.stat().st_size > 0, err
    assert not flushlog_path(out).exists()


def _syncer_fsyncs(monkeypatch) -> list[tuple[float, int]]:
    """Record ``(monotonic start, file size)`` of each fsync the writer's sync thread makes."""
    import os
    import threading
    import time

    real, calls = os.fsync, []

    def fsync(fd):
        if threading.current_thread().name == "kneerig-fsync":
            calls.append((time.monotonic(), os.fstat(fd).st_size))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return calls


def _fast_flushes(w: RecordingWriter, until) -> int:
    """Write a block pair and flush, as fast as possible, until ``until()``; the flushes made."""
    rng = np.random.default_rng(0)
    period, k = 10_000_000, 0
    while not until():
        t0 = 10**18 + k * 10 * period
        for topic in rf.SAMPLE_TOPICS:
            w.write_block(topic, sequence=k, t0_ns=t0, period_ns=period, volts=rng.normal(size=(10, 6)))
        k += 1
        w.flush(t0 + 10 * period)
    return k


def _open_writer(path: Path) -> RecordingWriter:
    w = RecordingWriter(path, channels=_channels(), flush_interval_s=2.0, keep_flushlog=True)
    w.open(session={"format": rf.FORMAT_VERSION, "start_ns": 10**18, "specimen_id": "x"},
           calibration={"format": "kneerig.calibration.v1", "isl": {}, "load_cell": {}},
           simulation_truth=None, overwrite=False)
    return w


def test_a_writer_flushing_faster_than_the_disk_syncs_at_most_every_interval(tmp_path, monkeypatch):
    """A simulation faster than real time flushes every few hundred microseconds: the sync
    thread's fsyncs start at least MIN_FSYNC_INTERVAL_S apart, and still every flush gets its
    log line, in order, after an fsync that began once its data were in the file."""
    from recordings import writer as W

    monkeypatch.setattr(W, "MIN_FSYNC_INTERVAL_S", 0.2)
    calls = _syncer_fsyncs(monkeypatch)
    path = tmp_path / "fast.mcap"
    w = _open_writer(path)
    n = _fast_flushes(w, until=lambda: len(calls) >= 3)
    w.close()
    starts = [t for t, _ in calls]
    # the last one is the close's (it does not wait out the interval); the spy reads the clock
    # a moment after the thread did (0.01 s of slack for that moment)
    assert all(b - a >= 0.19 for a, b in zip(starts[:-2], starts[1:-1])), np.diff(starts)
    assert n > 4 * len(calls), (n, len(calls))  # many flushes per fsync
    lines = [json.loads(x) for x in flushlog_path(path).read_text().splitlines()]
    assert [x["flush"] for x in lines] == list(range(1, n + 1))
    for x in lines:  # covered: some fsync started with at least the line's bytes in the file
        assert any(size >= x["bytes"] for _t, size in calls), x


def test_closing_a_writer_does_not_wait_out_the_sync_interval(tmp_path, monkeypatch):
    """With an interval of an hour, the flushes after the first sync wait for the next one; close
    syncs them at once and logs every flush."""
    import threading

    from recordings import writer as W

    monkeypatch.setattr(W, "MIN_FSYNC_INTERVAL_S", 3600.0)
    calls = _syncer_fsyncs(monkeypatch)
    path = tmp_path / "held.mcap"
    w = _open_writer(path)
    n = _fast_flushes(w, until=lambda: len(calls) >= 1)
    w.flush()  # after the first sync began: held for the next one, an hour away
    closer = threading.Thread(target=w.close)
    closer.start()
    closer.join(60)  # a hang guard, not a speed limit: waiting out the interval takes an hour
    assert not closer.is_alive(), "close waited for the sync interval"
    assert len(calls) == 2  # the first flushes' sync, then close's for the rest
    lines = flushlog_path(path).read_text().splitlines()
    assert [json.loads(x)["flush"] for x in lines] == list(range(1, n + 2))
