"""The live view: ``simulate --realtime --live``, ``follow``, the operator cues.

Every session here is a few seconds of realtime acquisition at 100 Hz (TINY: 6 s, 1 series,
2 loads), run as processes of their own in parallel where they are independent (two of them,
that no signal or kill is about, in-process: see :func:`sessions`); nothing opens a GUI
(``--live save=``/``--live connect=``, ``follow --save``). Expected values come from the mcap
library (samples), ``replay``'s .rrd (the scene) and ``simulation_truth`` (creep).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from bench.common import read_rrd, rrd_timed
from kneerig.testing import Process, run, start
from tests.helpers import one_line_error, settled_vs_truth

TINY = ["--rate", "100", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
        "--recovery-s", "0.5", "--repeats", "1", "--loads", "0,5", "--series", "intact",
        "--seed", "3", "--start", "2026-01-01T00:00:00"]


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _popen(*args) -> Process:
    """``kneerig ARGS`` as a real process of the console script."""
    return start(*args)


def _mcap_samples(path: Path) -> dict[str, np.ndarray]:
    """topic -> sample times (ns) from the mcap library's own reader (independent decoder)."""
    from mcap.reader import make_reader

    from recordings import recording_format as rf

    out: dict[str, list] = {rf.TOPIC_ISL: [], rf.TOPIC_LOADCELL: []}
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages():
            if channel.topic in out:
                b = rf.decode_sample_block(message.data)
                out[channel.topic].append(b.t0_ns + b.period_ns * np.arange(b.n_samples))
    return {k: np.concatenate(v) for k, v in out.items()}


@pytest.fixture(scope="session")
def live_runs(sessions):
    """The same seeded realtime session four times, at once: without --live (``grow``, which is
    also followed: following only reads), with --live save=, with --live connect= to nothing,
    and to a headless rerun server killed mid-session. Returns the directory and, per case,
    (its .mcap, (stdout, stderr, exit code))."""
    d, res = sessions
    cases = {"plain": "grow", "save": "save", "killed": "killed"}
    return d, {k: (d / f"{name}.mcap", res[f"sim_{name}"]) for k, name in cases.items()
               if f"sim_{name}" in res}


def test_live_mcap_is_identical_to_the_recording_without_live(live_runs):
    """(--live connect= to nothing: :func:`test_live_to_nothing_records_the_same_file`, at the
    end of this file: it ends ~5 s after its last sample, sending to no one.)"""
    d, results = live_runs
    for k, (_path, (_out, err, code)) in results.items():
        assert code == 0, (k, err)
    digests = {k: _sha(path) for k, (path, _r) in results.items()}
    assert len(set(digests.values())) == 1, digests
    assert "killed" in digests, "no rerun executable: the killed-viewer case did not run"
    assert "plain" in digests
    # and it holds every planned sample (the mcap library's reader): 6 s at 100 Hz
    samples = _mcap_samples(d / "save.mcap")
    assert all(v.size == 600 for v in samples.values())


def test_live_save_shows_replays_scene(live_runs, tmp_path):
    """Same entity paths as replay; the volts rows are replay's; q is replay's from the first
    load on (before it, live shows q relative to the series' first block, and says so)."""
    d, results = live_runs
    code, _out, err = run("replay", results["plain"][0], "--save", tmp_path / "replay.rrd")
    assert code == 0, err
    live, rep = read_rrd(d / "live.rrd"), read_rrd(tmp_path / "replay.rrd")
    assert set(rep) <= set(live)
    for entity in ("/timeseries/volts/isl", "/timeseries/volts/load_cell"):
        t_l, v_l = rrd_timed(live, entity)
        t_r, v_r = rrd_timed(rep, entity)
        np.testing.assert_array_equal(t_l, t_r)
        np.testing.assert_allclose(np.array(v_l), np.array(v_r), rtol=0, atol=1e-12)
    first_load = 1.5  # settle 1 s + baseline 0.5 s
    t_l, q_l = rrd_timed(live, "/timeseries/q/translation_mm")
    t_r, q_r = rrd_timed(rep, "/timeseries/q/translation_mm")
    after = t_l >= first_load
    np.testing.assert_allclose(np.array(q_l)[after], np.array(q_r)[after], atol=1e-9)
    _t, texts = rrd_timed(live, "/events", "TextLog:text")
    assert any("relative to its first block" in str(x) for x in texts)


def test_live_spawn_without_display_refused_before_recording(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "s.mcap"
    code, _o, err = run("simulate", "--out", out, *TINY, "--live", "spawn")
    assert code == 2 and "display" in one_line_error(err)
    assert not out.exists() and os.listdir(tmp_path) == []


def test_bad_start_one_line(tmp_path):
    code, _o, err = run("simulate", "--out", tmp_path / "x.mcap", *TINY[:-2], "--start", "noon")
    assert code == 2 and "ISO 8601" in one_line_error(err)
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("bad", ["viewer", "connect=nohost", "save=", "spawn=1"])
def test_bad_live_mode_one_line(tmp_path, bad):
    code, _o, err = run("simulate", "--out", tmp_path / "x.mcap", *TINY, "--live", bad)
    assert code == 2 and "--live" in one_line_error(err)


# ---------------------------------------------------------------------------------------------
# follow
# ---------------------------------------------------------------------------------------------
def _wait_for_file(path: Path, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not (path.exists() and path.stat().st_size > 0):
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def _wait_listening(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            assert time.monotonic() < deadline, f"nothing listens on port {port}"
            time.sleep(0.05)


@pytest.fixture(scope="session")
def sessions(tmp_path_factory):
    """Every realtime session of this file, all running together (they mostly sleep). The
    sessions followed while they are written (:func:`follow_runs`): ``grow`` followed to its
    end, ``sigint`` whose follow is interrupted (SIGINT; its writer is held, SIGSTOP, from 2 s
    into the session until then, so that it is still writing however long the follow takes to
    start, and goes on after), ``kill`` whose writer is killed (SIGKILL) mid-session, and a --live session ``live_term`` stopped by SIGTERM; once their
    follows run, ``absent`` and ``killed`` (:func:`live_runs`; the headless server
    ``killed`` streams to is killed once 2 s of it are on disk), then ``save``.

    ``grow``'s follow and the ``save`` session run in-process (:func:`kneerig.testing.run`, on
    the main thread: both install signal handlers) while the stopping runs on a thread: no
    signal is sent to either, and a process of its own would import rerun and pandas again
    (~1 CPU s each; the test process has them). Returns the directory and ``sim_NAME`` /
    ``follow_NAME`` -> (stdout, stderr, exit code)."""
    from kneerig.viewer import find_viewer_executable

    d = tmp_path_factory.mktemp("live")
    nowhere, port = _free_port(), _free_port()
    server = None
    exe = find_viewer_executable()
    if exe is not None:
        server = subprocess.Popen([exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  start_new_session=True)
    # sigint at 1x (its writer is to be held 2 s into the session: 4 s to spare), the others at
    # 2x (what a follow or the live view shows, and where a signal lands, are decided by the
    # samples on disk, not by the pace)
    followed = {"grow": ["--speed", "2"], "kill": ["--speed", "2"],
                "live_term": ["--live", f"save={d / 'live_term.rrd'}", "--speed", "2"],
                "sigint": []}
    # paced at 2x (save and absent, which nothing interrupts: 6x): what the live view shows
    # does not depend on the pace
    save = ["--live", f"save={d / 'live.rrd'}", "--speed", "6"]
    live = {"absent": ["--live", f"connect=127.0.0.1:{nowhere}", "--speed", "6"]}
    if server is not None:
        live["killed"] = ["--live", f"connect=127.0.0.1:{port}", "--speed", "2"]

    def start(runs):
        if "killed" in runs:  # the server it streams to accepts connections
            _wait_listening(port)
        sims.update({k: _popen("simulate", "--out", d / f"{k}.mcap", "--realtime", *TINY, *extra)
                     for k, extra in runs.items()})

    def in_process(*args) -> tuple[str, str, int]:
        code, out, err = run(*args)
        return out, err, code

    sims, fols, done = {}, {}, {}
    todo: set[str] = set()
    try:
        # sigint's follow first: the one the others wait for (set up, i.e. rerun imported,
        # before the live sessions start), the others start while it imports
        for k in ("sigint", "kill"):
            start({k: followed[k]})
            if k == "sigint":  # the in-process follow's imports, while the main thread waits
                import rerun  # noqa: F401
                import reduction.follow  # noqa: F401
                import reduction.live  # noqa: F401
            _wait_for_file(d / f"{k}.mcap")
            fols[k] = _popen("follow", d / f"{k}.mcap", "--save", d / f"{k}.rrd", "--full-rate")
        start({k: followed[k] for k in ("grow", "live_term")})
        _wait_for_file(d / "grow.mcap")
        deadline = time.monotonic() + 60

        def flushed(k: str) -> int:  # samples the flush log says are on disk
            try:
                lines = (d / f"{k}.mcap.flushlog").read_text().splitlines()
                return min(n for _b, n in json.loads(lines[-1])["topics"].values())
            except (OSError, ValueError, IndexError, KeyError):
                return 0

        def following() -> bool:  # follow --save staged its .rrd: its signal handlers are in place
            return any(p.name.startswith(".sigint.rrd") and p.stat().st_size > 0
                       for p in d.iterdir())

        todo.update({"kill", "live_term", "sigint", "live"})  # each stopped once flushed
        if server is not None:
            todo.add("server")
        failed: list[BaseException] = []

        def stop_each() -> None:
            try:
                _stop_each_once_flushed(sims, fols, server, todo, flushed, following, deadline,
                                        start_live=lambda: start(live))
            except BaseException as error:  # noqa: BLE001 - raised on the main thread
                failed.append(error)

        stopper = threading.Thread(target=stop_each, name="live-sessions-stopper", daemon=True)
        stopper.start()
        done["follow_grow"] = in_process("follow", d / "grow.mcap", "--save", d / "grow.rrd",
                                         "--full-rate")
        stopper.join(max(0.0, deadline - time.monotonic()) + 5)
        assert not stopper.is_alive(), f"not stopped in time: {sorted(todo)}"
        if failed:
            raise failed[0]
        done["sim_save"] = in_process("simulate", "--out", d / "save.mcap", "--realtime", *TINY,
                                      *save)
    except BaseException:
        todo.clear()  # the stopper thread ends at its next look
        for p in (*sims.values(), *fols.values()):  # none outlives a failed fixture
            p.kill()
        if server is not None and server.poll() is None:
            os.killpg(server.pid, signal.SIGKILL)
        raise
    res = _Ended({**{f"sim_{k}": p for k, p in sims.items()},
                  **{f"follow_{k}": p for k, p in fols.items()}})
    res.update(done)
    yield d, res
    res.wait_all()


class _Ended(dict):
    """``NAME`` -> (stdout, stderr, exit code) of a process, waited for when first asked: the
    sessions' tests run while the other sessions are still going (the SIGINT'd follow's writer
    is held until its follow is interrupted, and ``absent`` waits for a viewer after its last
    sample)."""

    def __init__(self, procs: dict) -> None:
        super().__init__()
        self._procs = dict(procs)

    def __missing__(self, key: str):
        proc = self._procs.pop(key)  # KeyError: no such process
        self[key] = result = proc.communicate(timeout=120) + (proc.returncode,)
        return result

    def __contains__(self, key: object) -> bool:
        return dict.__contains__(self, key) or key in self._procs

    def wait_all(self) -> None:
        for key in list(self._procs):
            self[key]


@pytest.fixture(scope="session")
def follow_runs(sessions):
    """The followed sessions of :func:`sessions` (run with the live ones)."""
    return sessions


def _stop_each_once_flushed(sims, fols, server, todo, flushed, following, deadline, *,
                            start_live) -> None:
    while todo:
        assert time.monotonic() < deadline, f"not stopped in time: {sorted(todo)}"
        if "live" in todo and (following() or "sigint" not in todo):  # the follows are up
            start_live()
            todo.discard("live")
        if "server" in todo and "live" not in todo and flushed("killed") >= 200:
            # mid-session (2 of its 6 s on disk); the whole group: `rerun` is a Python launcher whose native server would outlive
            # it (and go on receiving: nothing would be killed)
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
            todo.discard("server")
        if "kill" in todo and flushed("kill") >= 200:
            time.sleep(0.3)
            sims["kill"].kill()
            todo.discard("kill")
        if "live_term" in todo and flushed("live_term") >= 200:
            sims["live_term"].send_signal(signal.SIGTERM)
            todo.discard("live_term")
        if "sigint" in todo and fols["sigint"].poll() is not None:
            todo.discard("sigint")  # it ended first (the test says how): nothing to wait for
            todo.discard("sigint_held")
            sims["sigint"].send_signal(signal.SIGCONT)
        if "sigint" in todo and "sigint_held" not in todo and flushed("sigint") >= 200:
            sims["sigint"].send_signal(signal.SIGSTOP)  # mid-session until the follow is stopped
            todo.add("sigint_held")
        if "sigint_held" in todo and following():
            time.sleep(1.0)  # the follower has had five looks at it
            fols["sigint"].send_signal(signal.SIGINT)
            sims["sigint"].send_signal(signal.SIGCONT)
            todo.discard("sigint")
            todo.discard("sigint_held")
        time.sleep(0.05)


def _rows(rrd: Path, entity: str = "/timeseries/volts/isl") -> tuple[np.ndarray, np.ndarray]:
    t, v = rrd_timed(read_rrd(rrd), entity)
    return t, np.array(v)


def test_follow_on_a_growing_file_ends_with_exactly_the_finished_files_samples(follow_runs):
    d, res = follow_runs
    _o, err, code = res["follow_grow"]
    assert code == 0 and "ended by session_end (completed)" in err, err
    assert res["sim_grow"][2] == 0
    from mcap.reader import make_reader

    from recordings import recording_format as rf

    t_ns, volts = [], []
    with open(d / "grow.mcap", "rb") as fh:  # the mcap library's reader: independent decoding
        reader = make_reader(fh)
        for _s, _ch, msg in reader.iter_messages(topics=[rf.TOPIC_ISL]):
            b = rf.decode_sample_block(msg.data)
            t_ns.append(b.t0_ns + b.period_ns * np.arange(b.n_samples))
            volts.append(b.volts)
        session = next(m for m in reader.iter_metadata() if m.name == rf.METADATA_SESSION)
    start = json.loads(session.metadata[rf.METADATA_JSON_KEY])["start_ns"]
    expect_t = (np.concatenate(t_ns) - start) / 1e9
    t, v = _rows(d / "grow.rrd")
    assert t.size == expect_t.size == 600
    np.testing.assert_allclose(t, expect_t, atol=1e-9)
    np.testing.assert_array_equal(v, np.concatenate(volts))


def test_follow_on_a_killed_acquisition_shows_every_sample_the_flush_log_says_is_on_disk(follow_runs):
    d, res = follow_runs
    assert res["sim_kill"][2] == -signal.SIGKILL
    _o, err, code = res["follow_kill"]
    assert code == 0 and "cut off" in err, err
    lines = (d / "kill.mcap.flushlog").read_text().splitlines()
    on_disk = json.loads(lines[-1])["topics"]
    t, _v = _rows(d / "kill.rrd")
    assert 0 < min(n for _b, n in on_disk.values()) <= t.size < 600
    np.testing.assert_allclose(t, np.arange(t.size) * 0.01, atol=1e-9)  # no gap, no repeat
    _t, texts = rrd_timed(read_rrd(d / "kill.rrd"), "/events", "TextLog:text")
    assert "cut off" in str(texts[-1])


# ---------------------------------------------------------------------------------------------
# operator cues
# ---------------------------------------------------------------------------------------------
def test_settled_marker_within_one_block_of_the_true_creep_crossing(tmp_path):
    """Rotation loads at 3x the paper's magnitudes, 1 kHz, so that the rate is measurable above
    the noise at the 0.01 deg/s threshold: the marker within one 0.5 s block of the truth."""
    rows = settled_vs_truth(tmp_path, "4,5", 7, "--magnitudes-intact",
                             "164,161,151,12165,10413,13713")
    assert len(rows) == 2
    for d, t0, m, crossing in rows:
        assert crossing - t0 > 5  # a real wait, not an instant
        assert abs(m - crossing) <= 0.5, (d, m - t0, crossing - t0)


def test_settled_marker_is_not_early_for_translation_loads_at_paper_magnitudes(tmp_path):
    """Translation loads at the paper's magnitudes and noise (one load's rows alone put the
    crossing time's noise floor at about 1 s, ``bench/bench_live.py``): the marker never more
    than one block before the true crossing. Seed 10: a per-load fit's best time constants put
    load 1's marker 1.97 s early (a short pair fitted to the first seconds); the creep model
    shared by the series' steps and dofs does not."""
    rows = settled_vs_truth(tmp_path, "0,1", 10)
    assert [r[0] for r in rows] == [0, 1]
    for d, t0, m, crossing in rows:
        assert crossing - t0 > 2  # a real wait
        assert m >= crossing - 0.5, (d, m - t0, crossing - t0)


# ---------------------------------------------------------------------------------------------
# the tee: the recording never waits for, nor fails with, the display
# ---------------------------------------------------------------------------------------------
class _CountingWriter:
    broken = False

    def __init__(self):
        self.blocks, self.events, self.closed = [], [], False

    def write_block(self, topic, *, sequence, t0_ns, period_ns, volts):
        self.blocks.append((topic, sequence))

    def write_event(self, event):
        self.events.append(event)

    def flush(self, t_ns):
        pass

    def maybe_flush(self, t_ns):
        return False

    def close(self):
        self.closed = True

    def abandon(self):
        self.closed = True


class _Stream:
    viewer_gone = False

    def close(self):
        return True


class _Scene:
    def __init__(self, delay=0.0, fail_at=None):
        self.delay, self.fail_at, self.n = delay, fail_at, 0

    def add_block(self, item):
        self.n += 1
        if self.fail_at is not None and self.n >= self.fail_at:
            raise RuntimeError("viewer went away")
        time.sleep(self.delay)

    def event(self, ev):
        pass

    def finish(self):
        pass


def _feed(tee, n):
    from kneerig import records

    worst = 0.0
    for seq in range(n):
        t0 = time.perf_counter()
        for topic in (records.TOPIC_ISL, records.TOPIC_LOADCELL):
            tee.write_block(topic, sequence=seq, t0_ns=seq * 10, period_ns=1,
                            volts=np.zeros((10, 6)))
        tee.write_event(records.ProtocolEvent(t_ns=seq * 10, kind="series_end", series="intact"))
        worst = max(worst, time.perf_counter() - t0)
    return worst


def test_a_slow_display_drops_frames_says_so_once_and_never_blocks(capsys):
    from reduction.live import LiveDisplay, LiveTee

    writer = _CountingWriter()
    scene = _Scene(delay=0.05)
    tee = LiveTee(writer, LiveDisplay(lambda: (_Stream(), scene), queue_blocks=2))
    worst = _feed(tee, 40)
    tee.close()
    assert len(writer.blocks) == 80 and len(writer.events) == 40 and writer.closed
    assert worst < 0.04  # never waited for a 50 ms display step
    d = tee.display
    assert d.dropped > 0 and d.shown + d.dropped == 40 and d.shown == scene.n
    err = capsys.readouterr().err
    assert err.count("dropping display frames") == 1, err


def test_a_failing_display_ends_only_the_display(capsys):
    from reduction.live import LiveDisplay, LiveTee

    writer = _CountingWriter()
    tee = LiveTee(writer, LiveDisplay(lambda: (_Stream(), _Scene(fail_at=3))))
    _feed(tee, 20)
    time.sleep(0.2)
    _feed(tee, 5)
    tee.close()
    assert len(writer.blocks) == 50 and writer.closed
    err = capsys.readouterr().err
    assert err.count("live view stopped") == 1 and "recording goes on" in err, err


def test_cue_panel_counts_down_and_compares_the_repeat_with_the_earlier_ones(tmp_path):
    """Two repeats of one load, held past the paper's 20-30 s read window: the panel's countdown
    and its read-window mean +- SD (this repeat; the earlier repeat's mean) equal numpy's over
    the q rows the .rrd shows in that window."""
    import re

    out, rrd = tmp_path / "w.mcap", tmp_path / "w.rrd"
    code, _o, err = run("simulate", "--out", out, "--rate", "100", "--settle-s", "1",
                        "--baseline-s", "0.5", "--hold-s", "31", "--recovery-s", "0.5",
                        "--repeats", "2", "--loads", "1", "--series", "intact", "--seed", "2")
    assert code == 0, err
    code, _o, err = run("follow", out, "--save", rrd)
    assert code == 0, err
    e = read_rrd(rrd)
    tq, q = rrd_timed(e, "/timeseries/q/translation_mm")
    uy = np.array(q)[:, 1]
    tt, texts = rrd_timed(e, "/live/cues", "TextDocument:text")
    texts = [str(x[0]) if isinstance(x, list) else str(x) for x in texts]
    loads = [1.5, 1.5 + 32.0]  # settle + baseline; then + hold + recovery + baseline
    means = []
    for r, t0 in enumerate(loads):
        w = (tq >= t0 + 20) & (tq <= t0 + 30) & (tq > t0 + 0.02)
        means.append((uy[w].mean(), uy[w].std(ddof=1), int(w.sum())))
    # countdown 10 s after the second load
    i = int(np.flatnonzero((tt >= loads[1] + 10) & (tt < loads[1] + 11))[0])
    left = float(re.search(r"read window in ([\d.]+) s", texts[i]).group(1))
    assert abs(left - (20 - (tt[i] - loads[1]))) <= 0.051
    # the last panel of the second repeat (before its removal)
    i = int(np.flatnonzero(tt < loads[1] + 31)[-1])
    m = re.search(r"this repeat, read-window mean \+- SD: (-?[\d.]+) \+- ([\d.]+) mm \(n = (\d+)\)", texts[i])
    assert m, texts[i]
    assert abs(float(m.group(1)) - means[1][0]) < 1e-4 and abs(float(m.group(2)) - means[1][1]) < 1e-4
    assert int(m.group(3)) == means[1][2]
    prev = re.search(r"earlier repeats \(1\): mean (-?[\d.]+)", texts[i])
    assert prev and abs(float(prev.group(1)) - means[0][0]) < 1e-4, texts[i]


def test_tail_reads_only_what_each_flush_added(tmp_path, monkeypatch):
    """Tail re-walks from where the last walk stopped (never from the start again): each poll
    yields exactly the blocks flushed since the previous one, and the walk starts there."""
    from kneerig import records
    from recordings import recording_format as rf
    from recordings import walker
    from recordings.writer import RecordingWriter
    from reduction.follow import Tail

    path = tmp_path / "t.mcap"
    w = RecordingWriter(path, channels={rf.TOPIC_ISL: ("isl", ("a",) * 6, ("V",) * 6),
                                        rf.TOPIC_LOADCELL: ("lc", ("b",) * 6, ("V",) * 6)})
    w.open(session={"format": rf.FORMAT_VERSION, "start_ns": 0}, calibration={},
           simulation_truth=None, overwrite=False)
    starts = []
    real = walker.walk_records

    def spy(*a, **kw):
        starts.append(kw.get("start", 8))
        return real(*a, **kw)

    monkeypatch.setattr(walker, "walk_records", spy)
    tail = Tail(path)
    seq = 0
    seen = []
    for n_new in (3, 0, 5, 2):
        for _ in range(n_new):
            for topic in rf.SAMPLE_TOPICS:
                w.write_block(topic, sequence=seq, t0_ns=seq * 100, period_ns=10,
                              volts=np.full((10, 6), float(seq)))
            seq += 1
        w.flush(seq * 100)
        items = [i for i in tail.poll() if isinstance(i, tuple) and i[0] == rf.TOPIC_ISL]
        seen.append([b.sequence for _t, b in items])
    w.write_event(records.ProtocolEvent(t_ns=seq * 100, kind="session_end", status="completed"))
    w.close()
    last = tail.poll()
    assert seen == [[0, 1, 2], [], [3, 4, 5, 6, 7], [8, 9]]
    assert any(isinstance(i, records.ProtocolEvent) and i.kind == "session_end" for i in last)
    assert tail.complete
    assert starts[0] == 8
    for i, got in enumerate(seen):  # the next walk starts after what this one read
        assert starts[i + 1] > starts[i] if got else starts[i + 1] >= starts[i], starts


def test_realtime_engine_previews_samples_only_once_due_and_writes_the_same_blocks():
    """A previewing sink gets every sample exactly once, in order, never before its sample time
    (the engine's clock), and the blocks written are those of a sink without preview."""
    from acquisition.engine import RunEngine
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan, generate_plan
    from acquisition.simulate import prepare_simulation

    plan = ProtocolPlan(series=("intact",), load_order=(0,), repeats=1, settle_s=0.3,
                        baseline_s=0.2, hold_s=0.3, recovery_s=0.2)

    class Plain(_CountingWriter):
        def __init__(self):
            super().__init__()
            self.volts = []

        def write_block(self, topic, *, sequence, t0_ns, period_ns, volts):
            self.volts.append((topic, t0_ns, volts.copy()))

    class Previewing(Plain):
        def __init__(self):
            super().__init__()
            self.pieces = []

        def preview(self, *, t0_ns, period_ns, pot, bridge):
            self.pieces.append((time.monotonic(), t0_ns, pot.shape[0], pot.copy()))

    def run(kind):
        prep = prepare_simulation(SimulationOptions(rate_hz=100.0, block_s=0.5, realtime=True,
                                                    plan=plan, seed=4, start="2026-01-01T00:00:00"))
        sink = kind()
        engine = RunEngine(prep.rig, sink, rate_hz=100.0, block_samples=prep.block_samples,
                           start_ns=prep.start_ns, realtime=True)
        engine.run(generate_plan(plan))
        return sink, engine, prep

    with ThreadPoolExecutor(2) as pool:  # both at once: each mostly sleeps on its own clock
        runs = dict(zip(("Plain", "Previewing"), pool.map(run, (Plain, Previewing))))
    plain, previewing = runs["Plain"][0], runs["Previewing"][0]
    assert [(t, t0) for t, t0, _v in plain.volts] == [(t, t0) for t, t0, _v in previewing.volts]
    for (_t, _t0, a), (_u, _u0, b) in zip(plain.volts, previewing.volts):
        np.testing.assert_array_equal(a, b)
    _s, engine, prep = runs["Previewing"]
    period = 10_000_000
    k = [(t0 - prep.start_ns) // period for _at, t0, _n, _v in previewing.pieces]
    n = [p[2] for p in previewing.pieces]
    assert k == list(np.cumsum([0, *n[:-1]])) and sum(n) == 100  # each sample once, in order
    late = [at - (engine._wall0 + (kk + nn) * period / 1e9)
            for (at, _t0, nn, _v), kk in zip(previewing.pieces, k)]
    assert min(late) >= 0  # no sample shown before its time
    isl = np.concatenate([v for topic, _t0, v in previewing.volts if "isl" in topic])
    np.testing.assert_array_equal(np.concatenate([p[3] for p in previewing.pieces]), isl)


# last: it waits for the SIGINT'd follow's writer, held until its follow was interrupted (the
# tests above run meanwhile)
def test_sigint_during_follow_and_sigterm_during_live_one_line_recording_intact(follow_runs):
    from recordings.reader import RecordingReader

    d, res = follow_runs
    _o, err, code = res["follow_sigint"]
    assert code == 130 and "follow interrupted" in one_line_error(err), err
    assert res["sim_sigint"][2] == 0  # the writer did not notice
    _o, err, code = res["sim_live_term"]
    assert code in (130, 143), err
    assert "Traceback" not in err
    for k in ("sigint", "live_term"):
        reader = RecordingReader(d / f"{k}.mcap")
        for _ in reader:
            pass
        assert reader.report.complete, (k, reader.report.problem)
    assert (d / "live_term.rrd").exists()  # the view of what was recorded is kept
    assert (d / "sigint.rrd").exists()


def test_live_to_nothing_records_the_same_file(sessions):
    """``--live connect=`` to a port where nothing listens: the session completes and its file
    is the one recorded without --live (it waits ~5 s at the end for a viewer that never came:
    the tests above ran meanwhile)."""
    d, res = sessions
    _out, err, code = res["sim_absent"]
    assert code == 0, err
    assert _sha(d / "absent.mcap") == _sha(d / "grow.mcap")
    assert res["sim_grow"][2] == 0


@pytest.mark.parametrize("stop", ["should_stop", "viewer_gone"])
def test_follow_notices_ctrl_c_and_a_closed_viewer_within_a_look(stop):
    """A look at a finished recording brings all of it at once; Ctrl-C (``should_stop``) and a
    closed viewer (``viewer_gone``) are noticed within that look, after at most
    STOP_CHECK_ITEMS records, not only once the whole backlog is drawn (the bundled recording
    holds many times more: the mcap library counts them)."""
    import rerun as rr
    from mcap.reader import make_reader

    from reduction import follow

    rec_path = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"
    with open(rec_path, "rb") as fh:
        stats = make_reader(fh).get_summary().statistics
    assert stats.message_count > 4 * follow.STOP_CHECK_ITEMS
    asked = []

    def now_true() -> bool:
        asked.append(1)
        return True

    rec = rr.RecordingStream("kneerig-test-follow", send_properties=False)
    rec.memory_recording()  # a sink of its own: nothing leaves the process
    kwargs = {stop: now_true}
    summary = follow.follow_recording(rec_path, rec, poll_s=0.01, **kwargs)
    assert summary.ended_by == ("stopped" if stop == "should_stop" else "the viewer was closed")
    assert asked == [1]
    assert 0 < summary.n_blocks + summary.n_events <= follow.STOP_CHECK_ITEMS
