"""The live view (issue 14): ``simulate --realtime --live``, ``follow``, the operator cues.

Every session here is a few seconds of realtime acquisition at 100 Hz (TINY: 6 s, 1 series,
2 loads), run as subprocesses in parallel where they are independent; nothing opens a GUI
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
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import REPO, cli, one_line_error, read_rrd, rrd_timed

TINY = ["--rate", "100", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
        "--recovery-s", "0.5", "--repeats", "1", "--loads", "0,5", "--series", "intact",
        "--seed", "3", "--start", "2026-01-01T00:00:00"]


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _popen(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "kneerig.cli", *map(str, args)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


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
def live_runs(tmp_path_factory):
    """The same seeded realtime session four times, at once: without --live, with --live
    save=, with --live connect= to nothing, and to a headless rerun server killed mid-session."""
    from kneerig.viewer import find_viewer_executable

    d = tmp_path_factory.mktemp("live")
    nowhere, port = _free_port(), _free_port()
    server = None
    exe = find_viewer_executable()
    if exe is not None:
        server = subprocess.Popen([exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  start_new_session=True)
        time.sleep(0.5)
    runs = {
        "plain": [],
        "save": ["--live", f"save={d / 'live.rrd'}"],
        "absent": ["--live", f"connect=127.0.0.1:{nowhere}"],
    }
    if server is not None:
        runs["killed"] = ["--live", f"connect=127.0.0.1:{port}"]
    procs = {k: _popen("simulate", "--out", d / f"{k}.mcap", "--realtime", *TINY, *extra)
             for k, extra in runs.items()}
    if server is not None:
        time.sleep(3.0)  # mid-session
        server.kill()
        server.wait()
    results = {k: p.communicate(timeout=120) + (p.returncode,) for k, p in procs.items()}
    return d, results


def test_live_mcap_is_identical_to_the_recording_without_live(live_runs):
    d, results = live_runs
    for k, (_out, err, code) in results.items():
        assert code == 0, (k, err)
    digests = {k: _sha(d / f"{k}.mcap") for k in results}
    assert len(set(digests.values())) == 1, digests
    assert "killed" in digests, "no rerun executable: the killed-viewer case did not run"
    # and it holds every planned sample (the mcap library's reader): 6 s at 100 Hz
    samples = _mcap_samples(d / "save.mcap")
    assert all(v.size == 600 for v in samples.values())


def test_live_save_shows_replays_scene(live_runs, tmp_path):
    """Same entity paths as replay; the volts rows are replay's; q is replay's from the first
    load on (before it, live shows q relative to the series' first block, and says so)."""
    d, results = live_runs
    code, _out, err = cli("replay", d / "plain.mcap", "--save", tmp_path / "replay.rrd")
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
    code, _o, err = cli("simulate", "--out", out, *TINY, "--live", "spawn")
    assert code == 2 and "display" in one_line_error(err)
    assert not out.exists() and os.listdir(tmp_path) == []


@pytest.mark.parametrize("bad", ["viewer", "connect=nohost", "save=", "spawn=1"])
def test_bad_live_mode_one_line(tmp_path, bad):
    code, _o, err = cli("simulate", "--out", tmp_path / "x.mcap", *TINY, "--live", bad)
    assert code == 2 and "--live" in one_line_error(err)
