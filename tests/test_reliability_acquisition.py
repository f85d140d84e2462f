"""Interrupted acquisition in real processes of the console script (``kneerig.testing.start``):
SIGKILL at random moments, and a full disk.

The flush points (cumulative samples per flush) are taken from the chunk table of the same
session run to completion: the writer closes one chunk per flush, and flushes are triggered by
acquisition time, so a killed run's flushes are a prefix of them.
"""

from __future__ import annotations

import random
import resource
import signal
import time

import numpy as np
import pytest

from recordings import recording_format as rf
from recordings.recover import recover_file
from recordings.writer import flushlog_path
from bench.common import DISK_OPTS, KILL_OPTS, chunk_table, flush_points, log_lines
from kneerig.testing import run, start
from tests.helpers import samples_of

N_KILLS = 12
SPEED = 4.0


def test_sigkill_at_random_moments_loses_nothing_flushed(tmp_path):
    full = tmp_path / "full.mcap"
    assert run("simulate", "--out", str(full), *KILL_OPTS).returncode == 0
    points = flush_points(full)
    ref = samples_of(full)
    rng = random.Random(20)
    # paced at 4x: the 6 s session (flushes every 2 s of it) lasts 1.5 s of wall-clock time
    delays = [rng.uniform(0.0, 5.9) / SPEED for _ in range(N_KILLS)]
    outs = [tmp_path / f"k{i}.mcap" for i in range(N_KILLS)]
    procs = [start("simulate", "--out", o, "--realtime", "--speed", f"{SPEED:g}", *KILL_OPTS,
                   capture=False) for o in outs]
    ready: dict[int, float] = {}
    killed: set[int] = set()
    # on a loaded machine a session can run to its end before this loop first sees its flush
    # log (starting the 12 takes a while): it finished, and is judged as the "finished" outcome
    # below (everything recovered); the kills that did land mid-session are counted there too
    finished: set[int] = set()
    t_end = time.monotonic() + 90
    try:
        while len(killed) + len(finished) < N_KILLS and time.monotonic() < t_end:
            now = time.monotonic()
            for i, (p, o) in enumerate(zip(procs, outs)):
                if i in killed or i in finished:
                    continue
                if i not in ready and log_lines(o):
                    ready[i] = now  # the session started: its first flush is logged
                if i in ready and now >= ready[i] + delays[i]:
                    p.kill()  # SIGKILL
                    killed.add(i)
                elif p.poll() is not None:  # ended by itself before its kill was due
                    finished.add(i)
            time.sleep(0.01)
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=30)
    assert all(p.returncode in (0, -signal.SIGKILL) for p in procs), [p.returncode for p in procs]
    assert len(killed) + len(finished) == N_KILLS and all(procs[i].returncode == 0 for i in finished)
    outcomes = {"equal_to_log": 0, "one_flush_ahead_of_log": 0, "finished": 0, "killed_in_close": 0}
    for i, o in enumerate(outs):
        lines = log_lines(o)
        fixed = tmp_path / f"fixed{i}.mcap"
        res = recover_file(o, fixed)
        got = {t: res.topics[t].samples if t in res.topics else 0 for t in rf.SAMPLE_TOPICS}
        mine = samples_of(fixed)
        for t in rf.SAMPLE_TOPICS:  # whatever is recovered is the session's first samples
            np.testing.assert_array_equal(mine[t], ref[t][: len(mine[t])])
        if not flushlog_path(o).exists():  # the session had finished before the kill
            assert got[rf.TOPIC_ISL] == points[-1] and res.session_end
            outcomes["finished"] += 1
            continue
        if res.session_end:
            # killed while closing (seen once under load): session_end is written by the
            # writer's finish, after the last sample; its flush log was not removed yet
            assert got[rf.TOPIC_ISL] == got[rf.TOPIC_LOADCELL] == points[-1], (i, got, points)
            outcomes["killed_in_close"] += 1
            continue
        logged = lines[-1]["topics"] if lines else {t: [0, 0] for t in rf.SAMPLE_TOPICS}
        n_log = logged[rf.TOPIC_ISL][1]
        assert logged[rf.TOPIC_LOADCELL][1] == n_log
        assert got[rf.TOPIC_ISL] == got[rf.TOPIC_LOADCELL]
        # every flushed sample is recovered; at most the one flush whose fsync/log line was
        # still pending at the kill is on disk beyond the log (the writer logs after fsync)
        k = points.index(n_log)
        if got[rf.TOPIC_ISL] == n_log:
            outcomes["equal_to_log"] += 1
        else:
            assert k + 1 < len(points) and got[rf.TOPIC_ISL] == points[k + 1], (i, got, n_log, points)
            outcomes["one_flush_ahead_of_log"] += 1
        assert res.exit_code in (0, 3)
    print("sigkill outcomes:", outcomes)
    assert outcomes["equal_to_log"] + outcomes["one_flush_ahead_of_log"] >= N_KILLS // 2


def _limit_fsize(limit: int) -> dict[int, tuple[int, int]]:
    """The child's file-size limit (writes beyond it fail with EFBIG; Python ignores SIGXFSZ)."""
    return {resource.RLIMIT_FSIZE: (limit, limit)}


@pytest.mark.parametrize("fraction", [0.35, 0.7])
def test_disk_full_during_acquisition(tmp_path, fraction):
    full = tmp_path / "full.mcap"
    assert run("simulate", "--out", str(full), *DISK_OPTS).returncode == 0
    table = chunk_table(full)
    limit = int(table[0].start + fraction * (table[-1].end - table[0].start))
    out = tmp_path / "full_disk.mcap"
    proc = start("simulate", "--out", str(out), *DISK_OPTS, rlimits=_limit_fsize(limit))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err and "cannot write" in lines[0], err
    assert "File too large" in lines[0] or "No space" in lines[0], lines[0]
    size = out.stat().st_size
    assert size <= limit
    want = sum(c.samples[rf.TOPIC_ISL] for c in table if c.end <= size)
    res = recover_file(out, tmp_path / "fixed.mcap")
    assert res.topics[rf.TOPIC_ISL].samples == want > 0
    assert res.topics[rf.TOPIC_LOADCELL].samples == want
    log = log_lines(out)
    assert log and log[-1]["topics"][rf.TOPIC_ISL][1] <= want
    ref = samples_of(full)
    mine = samples_of(tmp_path / "fixed.mcap")
    np.testing.assert_array_equal(mine[rf.TOPIC_ISL], ref[rf.TOPIC_ISL][:want])
