"""The simulate/info command line: signals and crash safety in real processes of the console
script (``kneerig.testing.start``), bad input in-process (``kneerig.testing.run``)."""

from __future__ import annotations

import inspect
import json
import os
import shutil
import re
import signal
import stat
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from recordings import recording_format as rf
from recordings.reader import RecordingReader, read_all_samples
from recordings.writer import flushlog_path
from bench.common import KILL_OPTS
from kneerig.testing import run, start
from tests.helpers import REFERENCE_PATH, SMALL_SESSION, refused

REF = REFERENCE_PATH
# 1 + 2 * (0.5 + 1.5 + 0.5) = 6 s of acquisition
SHORT = KILL_OPTS


def wait_for_flushes(path: Path, n: int, proc: subprocess.Popen, timeout: float = 30.0) -> list[dict]:
    log = flushlog_path(path)
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if log.exists():
            lines = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
            if len(lines) >= n:
                return lines
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    raise AssertionError(f"no {n} flushes within {timeout} s")


class _VirtualClock:
    """Stands in for the engine's ``time``: ``monotonic`` advances only by ``sleep``."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.now += seconds


@pytest.mark.parametrize("speed", [1.0, 4.0, 0.5])
def test_speed_paces_a_realtime_session_and_changes_nothing_recorded(tmp_path, monkeypatch, speed):
    """``--realtime --speed X`` on a virtual clock: the 6 s session ends exactly 6/X s after it
    started (the last sample is due then and the engine never runs ahead), and the file is byte
    for byte the one written without pacing (same start)."""
    import hashlib

    import acquisition.engine as engine

    clock = _VirtualClock()
    monkeypatch.setattr(engine, "time", clock)
    start_at = ["--start", "2026-01-01T00:00:00"]
    paced, plain = tmp_path / "paced.mcap", tmp_path / "plain.mcap"
    res = run("simulate", "--out", str(paced), "--realtime", "--speed", f"{speed:g}", *start_at, *SHORT)
    assert res.returncode == 0, res.stderr
    assert clock.now - 1000.0 == pytest.approx(6.0 / speed, rel=1e-9)
    monkeypatch.undo()
    assert run("simulate", "--out", str(plain), *start_at, *SHORT).returncode == 0
    digest = [hashlib.sha256(p.read_bytes()).hexdigest() for p in (paced, plain)]
    assert digest[0] == digest[1]


def test_speed_without_realtime_or_out_of_range_is_one_line(tmp_path):
    """Without --realtime, or a pace so slow that its sleeps overflow the platform's clock
    (1e-300: an OverflowError mid-session if it were let through): one line, exit 2, nothing
    written."""
    bad = run("simulate", "--out", str(tmp_path / "x.mcap"), "--speed", "4", *SHORT)
    _one_line_exit2(bad, "--speed 4 paces a --realtime session")
    for value in ("1e-300", "0", "-1", "101", "nan"):
        bad = run("simulate", "--out", str(tmp_path / "x.mcap"), "--realtime", "--speed", value,
                     *SHORT)
        _one_line_exit2(bad, "--speed")
    assert list(tmp_path.iterdir()) == []


def test_sigkill_mid_session_recoverable_up_to_last_flush(tmp_path):
    out = tmp_path / "killed.mcap"
    proc = start("simulate", "--out", str(out), "--realtime", "--speed", "4", *SHORT)
    try:
        wait_for_flushes(out, 2, proc)  # the start flush and the one at 2 s of acquisition
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    lines = [json.loads(x) for x in flushlog_path(out).read_text().splitlines() if x.strip()]
    last = lines[-1]
    reader = RecordingReader(out)
    got = {t: [] for t in rf.SAMPLE_TOPICS}
    for item in reader:
        if isinstance(item, tuple):
            got[item[0]].append(item[1].volts)
    rep = reader.report
    assert not rep.complete and rep.session_end is None
    for topic in rf.SAMPLE_TOPICS:
        n = sum(len(v) for v in got[topic])
        assert n >= last["topics"][topic][1] > 0
    # the recovered samples are exactly the start of the same session run to completion
    full = tmp_path / "full.mcap"
    assert run("simulate", "--out", str(full), *SHORT).returncode == 0
    _, ref = read_all_samples(full, rf.TOPIC_ISL)
    mine = np.concatenate(got[rf.TOPIC_ISL])
    np.testing.assert_array_equal(mine, ref[: len(mine)])
    info = run("info", str(out))
    assert info.returncode == 0
    assert "INCOMPLETE" in info.stdout
    js = json.loads(run("info", str(out), "--json").stdout)
    assert js["complete"] is False and js["channels"][rf.TOPIC_ISL]["samples"] == len(mine)


def test_sigterm_finishes_cleanly_with_aborted(tmp_path):
    out = tmp_path / "term.mcap"
    proc = start("simulate", "--out", str(out), "--realtime", "--speed", "4", *SHORT)
    wait_for_flushes(out, 1, proc)
    time.sleep(0.25)  # 1 s into the 6 s session (paced at 4x)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 143, err  # SIGTERM: 143, as for every command (SIGINT: 130)
    reader = RecordingReader(out, validate_crcs=True)
    events = [i for i in reader if isinstance(i, rf.ProtocolEvent)]
    assert reader.report.has_footer and reader.report.has_summary
    assert events[-1].kind == "session_end" and events[-1].status == "aborted"
    assert not flushlog_path(out).exists()
    js = json.loads(run("info", str(out), "--json").stdout)
    assert js["complete"] is True and js["session_end"]["status"] == "aborted"


def _one_line_exit2(res: subprocess.CompletedProcess, match: str) -> None:
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_bad_input_one_line_exit2_nothing_written(tmp_path):
    out = tmp_path / "x.mcap"
    _one_line_exit2(run("simulate", "--out", str(out), "--specimen", str(tmp_path / "nope.json")),
                    "--specimen")
    bad = json.loads(REF.read_text())
    bad["K_knee_rad"] = (-np.eye(6)).tolist()
    spec = tmp_path / "bad.json"
    spec.write_text(json.dumps(bad))
    _one_line_exit2(run("simulate", "--out", str(out), "--specimen", str(spec)),
                    "not positive definite")
    _one_line_exit2(run("simulate", "--out", str(tmp_path / "no" / "dir.mcap")), "does not exist")
    _one_line_exit2(run("simulate", "--out", str(out), "--rate", "-5"), "--rate")
    assert not out.exists() and not flushlog_path(out).exists()
    assert list(tmp_path.iterdir()) == [spec]
    # unwritable output paths that stay unwritable for root: a file as the parent, a directory
    # as the output, a FIFO as the output (made here: no test aims a write at a system path)
    _one_line_exit2(run("simulate", "--out", str(spec / "x.mcap")), "is not a directory")
    _one_line_exit2(run("simulate", "--out", str(tmp_path), "--force"), "is a directory")
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    _one_line_exit2(run("simulate", "--out", str(fifo), "--force"), "is a FIFO")
    fifo.unlink()
    assert list(tmp_path.iterdir()) == [spec]
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # root can write anyway
            _one_line_exit2(run("simulate", "--out", str(ro / "x.mcap")), "not writable")
    finally:
        ro.chmod(0o700)


def test_existing_output_needs_force(tmp_path):
    out = tmp_path / "exists.mcap"
    out.write_bytes(b"keep me")
    _one_line_exit2(run("simulate", "--out", str(out), *SHORT), "exists")
    assert out.read_bytes() == b"keep me"
    assert run("simulate", "--out", str(out), "--force", *SHORT).returncode == 0
    assert RecordingReader(out) is not None and out.read_bytes()[:8] == b"\x89MCAP0\r\n"


def _file_size_limit(limit: int):
    """Writes beyond ``limit`` fail with EFBIG (a full disk, for one process; Python ignores
    SIGXFSZ)."""
    import resource

    return {resource.RLIMIT_FSIZE: (limit, limit)}


def test_failing_disk_is_fatal_one_line(tmp_path):
    out = tmp_path / "full.mcap"
    res = start("simulate", "--out", str(out), *SHORT, rlimits=_file_size_limit(20_000)).result()
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and f"cannot write {out}" in lines[0], res.stderr
    # a device node is refused before anything is written (it would be replaced as root); one
    # like /dev/full, made here: no test aims a write at a system path
    device = tmp_path / "full"
    try:
        os.mknod(device, 0o600 | stat.S_IFCHR, os.makedev(1, 7))
    except PermissionError:
        return  # not root: test_outputs checks the refusal of what is not a regular file
    _one_line_exit2(run("simulate", "--out", str(device), "--force", *SHORT),
                    "is a character device, not a regular file")
    assert stat.S_ISCHR(os.lstat(device).st_mode)


def test_info_on_garbage_exit2(tmp_path):
    bad = tmp_path / "g.mcap"
    bad.write_bytes(b"garbage" * 10)
    _one_line_exit2(run("info", str(bad)), "not an MCAP file")


TINY_TWO_LOADS = ["--rate", "100", "--settle-s", "2", "--baseline-s", "1", "--hold-s", "3",
        "--recovery-s", "1", "--repeats", "1", "--series", "intact", "--loads", "0,1"]


def test_simulate_says_what_it_wrote(tmp_path):
    from mcap.reader import make_reader

    out = tmp_path / "knee.mcap"
    code, stdout, stderr = run("simulate", "--out", out, *TINY_TWO_LOADS)
    assert code == 0 and stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    m = re.fullmatch(r"wrote (.+): ([\d.]+) s, ([\d.]+) MB, (\d+) samples per stream, (\d+) events",
                     lines[0])
    assert m, lines[0]
    assert m.group(1) == str(out)
    assert float(m.group(3)) == pytest.approx(out.stat().st_size / 1e6, abs=0.05)
    # the file as mcap's own reader sees it
    with open(out, "rb") as fh:
        n_events = sum(1 for _, ch, _ in make_reader(fh).iter_messages() if ch.topic == rf.TOPIC_EVENTS)
    assert int(m.group(5)) == n_events > 0
    for topic in rf.SAMPLE_TOPICS:
        t_ns, _ = read_all_samples(out, topic)
        assert int(m.group(4)) == t_ns.shape[0]
    assert float(m.group(2)) == pytest.approx(int(m.group(4)) / 100.0, abs=0.05)  # --rate 100


@pytest.mark.parametrize("argv,flag", [
    (["--loads", "0,0"], "--loads"),
    (["--series", "intact,intact"], "--series"),
])
def test_simulate_messages_name_the_flag(tmp_path, argv, flag):
    code, _out, err = run("simulate", "--out", tmp_path / "x.mcap", "--rate", "100", *argv)
    assert code == 2
    err = err.strip()
    assert err.startswith("kneerig: error: ") and f"{flag} must be" in err and "_" not in err.split(":")[2]
    assert not (tmp_path / "x.mcap").exists()


# ---------------------------------------------------------------------------- simulate bounds
@pytest.mark.parametrize("extra,fragments", [
    (["--block-s", "nan"], ["--block-s", "not a finite number"]),
    (["--block-s", "inf"], ["--block-s", "not a finite number"]),
    (["--block-s", "-1"], ["--block-s", "allowed > 0 s and <= 2 s"]),
    (["--block-s", "1e6"], ["--block-s", "<= 2 s"]),
    (["--block-s", "0.001"], ["--block-s 0.001", "one sample (0.01 s at 100 Hz)", "2 s"]),
    (["--hold-s", "1e9"], ["--hold-s", "<= 86400 s"]),
    (["--hold-s", "nan"], ["--hold-s", "not a finite number"]),
    (["--hold-s", "1e-308"], ["--hold-s", "one sample"]),
    (["--baseline-s", "-1"], ["--baseline-s", "allowed > 0 s"]),
    (["--recovery-s", "0"], ["--recovery-s", "allowed > 0 s"]),
    (["--settle-s", "inf"], ["--settle-s", "not a finite number"]),
    (["--rate", "nan"], ["--rate", "not a finite number"]),
    (["--rate", "0"], ["--rate", "allowed >= 1 Hz"]),
    (["--rate", "1e308"], ["--rate", "<= 1e+06 Hz"]),
    (["--nonlinearity", "inf"], ["--nonlinearity", "not a finite number"]),
    (["--nonlinearity", "2"], ["--nonlinearity", "<= 1"]),
    (["--seed", "-1"], ["--seed", "allowed 0 to"]),
    (["--seed", "9" * 40], ["--seed", "allowed 0 to 9223372036854775807"]),
    (["--seed", ""], ["--seed", "not a whole number"]),
    (["--repeats", "0"], ["--repeats", "allowed 1 to"]),
    (["--repeats", "x"], ["--repeats", "not a whole number"]),
    (["--magnitudes-intact", "1e300,1,1,1,1,1"], ["--magnitudes-intact", "out of the ISL's reach"]),
    (["--magnitudes-intact", "nan,1,1,1,1,1"], ["magnitudes", "positive"]),
    (["--magnitudes-intact", ""], ["--magnitudes-intact", "numbers"]),
    # a series that is not simulated still has its option checked (it was accepted silently)
    (["--series", "acl_cut", "--magnitudes-intact", "nan"], ["--magnitudes-intact", "6 finite positive"]),
    (["--magnitudes-acl-cut", "1,2,3"], ["--magnitudes-acl-cut", "6 finite positive"]),
])
def test_simulate_option_refused_before_any_file(tmp_path, extra, fragments):
    out = tmp_path / "x.mcap"
    argv = ["simulate", "--out", str(out), *SMALL_SESSION]
    # the later option wins in argparse, so the bad value replaces SMALL_SESSION's
    refused([*argv, *extra], *fragments)
    assert list(tmp_path.iterdir()) == []


def test_repeats_against_memory_refused_before_any_work(tmp_path, monkeypatch):
    """--repeats 1000000 is refused before the session is built in memory."""
    from kneerig import argtypes

    monkeypatch.setattr(argtypes, "available_memory_bytes", lambda default=0: 4 * 10**9)
    t0 = time.monotonic()
    line = refused(["simulate", "--out", str(tmp_path / "x.mcap"), "--rate", "100",
                             "--settle-s", "0.01", "--baseline-s", "0.01", "--hold-s", "0.01",
                             "--recovery-s", "0.01", "--repeats", "1000000"],
                    "--repeats 1000000", "memory", "allowed 1 GB", "at most 20345 repeats")
    assert time.monotonic() - t0 < 20  # a hang guard, not a benchmark
    assert "12000000 loads" in line
    assert list(tmp_path.iterdir()) == []


def test_session_too_longrefused(tmp_path):
    refused(["simulate", "--out", str(tmp_path / "x.mcap"), "--hold-s", "80000",
                      "--repeats", "100"], "session lasts", "allowed at most 604800 s")
    assert list(tmp_path.iterdir()) == []


def test_projected_size_against_free_disk(tmp_path, monkeypatch):
    """A recording that would not fit is refused (free space as reported by disk_usage)."""
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 10**6, 10**6))
    line = refused(["simulate", "--out", str(tmp_path / "x.mcap"), "--rate", "1000"],
                    "recording would take about", "allowed", "free in")
    assert "16 bytes per sample" in line
    assert list(tmp_path.iterdir()) == []


def test_projection_bounds_a_real_recording(small_recording, tmp_path):
    """The projection is an upper estimate of a real file, within 3x (measured, not assumed)."""
    from acquisition.protocol import ProtocolPlan
    from acquisition.simulate import projected_recording_bytes

    out = tmp_path / "k.mcap"
    args = ["--rate", "1000", "--series", "intact", "--loads", "0,1", "--repeats", "1",
            "--settle-s", "2", "--baseline-s", "2", "--hold-s", "5", "--recovery-s", "2"]
    assert run("simulate", "--out", str(out), *args).returncode == 0
    plan = ProtocolPlan(series=("intact",), load_order=(0, 1), repeats=1, settle_s=2,
                        baseline_s=2, hold_s=5, recovery_s=2)
    projected = projected_recording_bytes(plan, rate_hz=1000.0, block_s=0.5)
    actual = out.stat().st_size
    assert actual <= projected <= 3 * actual, (actual, projected)


def test_block_bound_is_the_writers_flush_interval():
    from acquisition import simulate
    from recordings.writer import RecordingWriter

    flush = inspect.signature(RecordingWriter.__init__).parameters["flush_interval_s"].default
    assert simulate.MAX_BLOCK_S == flush == 2.0
