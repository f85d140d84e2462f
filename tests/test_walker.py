"""The record walker's threads (recordings/walker.py): the SHA-256 of the file and the look-ahead
that decompresses chunks. Ctrl-C can land while the walk starts one; the command still ends in
its one line and leaves no thread behind."""

from __future__ import annotations

import threading

import pytest

from kneerig.testing import run
from tests.helpers import one_line_error


@pytest.mark.parametrize("when", ["before it runs", "once it runs"])
@pytest.mark.parametrize("name", ["kneerig-sha256", "kneerig-inflate"])
def test_ctrl_c_inside_a_thread_start_is_one_line_and_leaves_no_thread(small_recording, tmp_path,
                                                                       monkeypatch, name, when):
    """``Thread.start`` of that thread raises KeyboardInterrupt, before or after the thread
    really starts (what a SIGINT inside ``start`` does): exit 130, "interrupted", no output
    file, and no kneerig thread left running."""
    real_start = threading.Thread.start
    started = []

    def start(self):
        if self.name != name:
            return real_start(self)
        if when == "once it runs":
            real_start(self)
            started.append(self)
        raise KeyboardInterrupt

    from recordings import walker

    monkeypatch.setattr(walker, "INFLATE_AHEAD_MIN_BYTES", 0)  # its small chunks on the thread too
    monkeypatch.setattr(threading.Thread, "start", start)
    out = tmp_path / "out" / "result.json"
    out.parent.mkdir()
    code, _out, err = run("identify", small_recording, "--out", out)
    assert (code, one_line_error(err)) == (130, "kneerig: interrupted")
    assert list(out.parent.iterdir()) == []
    assert [t.name for t in threading.enumerate() if t.name.startswith("kneerig-")] == []
    assert all(not t.is_alive() for t in started)


def test_a_thread_starts_with_sigint_and_sigterm_held_back(monkeypatch):
    """:func:`recordings.walker.start_thread`: inside ``start`` the two signals are blocked on
    the calling thread (a Ctrl-C then waits until start returns), afterwards they are not."""
    import signal

    from recordings.walker import start_thread

    masks = []
    real_start = threading.Thread.start

    def start(self):
        masks.append(signal.pthread_sigmask(signal.SIG_BLOCK, []))
        real_start(self)

    monkeypatch.setattr(threading.Thread, "start", start)
    thread = threading.Thread(target=lambda: None)
    start_thread(thread)
    thread.join()
    assert {signal.SIGINT, signal.SIGTERM} <= masks[0]
    assert not {signal.SIGINT, signal.SIGTERM} & signal.pthread_sigmask(signal.SIG_BLOCK, [])


@pytest.mark.parametrize("budget", [1, 100_000])
def test_the_look_ahead_holds_at_most_its_budget_of_decompressed_bytes(small_recording,
                                                                       monkeypatch, budget):
    """With a budget below one chunk the walk keeps one chunk in flight at a time (a recording
    of large chunks), with a larger one as many as fit; either way it reads what the walk with
    the default look-ahead reads."""
    from recordings import walker

    def walk():
        state = walker.WalkState()
        return [(op, getattr(rec, "data", None) and bytes(rec.data))
                for op, rec in walker.walk_records(small_recording, state)]

    expected = walk()
    seen = []
    real_init, real_fill = walker._Inflater.__init__, walker._Inflater._fill

    def init(self, mm, size, **kw):
        real_init(self, mm, size, budget=budget)

    def fill(self):
        real_fill(self)
        seen.append((len(self._pending), self._inflight,
                     max((u for _a, _h, u in self._pending), default=0)))

    monkeypatch.setattr(walker, "INFLATE_AHEAD_MIN_BYTES", 0)  # its small chunks on the thread too
    monkeypatch.setattr(walker._Inflater, "__init__", init)
    monkeypatch.setattr(walker._Inflater, "_fill", fill)
    assert walk() == expected
    assert max(n for n, _b, _u in seen) >= 1
    for n, inflight, largest in seen:  # beyond the first chunk, no more than the budget
        assert n <= 1 or inflight - largest < budget, (n, inflight, budget)
    if budget == 1:
        assert max(n for n, _b, _u in seen) == 1
    else:
        assert max(n for n, _b, _u in seen) > 1


def _mixed_chunks(path) -> None:
    """A recording whose chunks alternate between small (one 10-sample block pair, about 1 KiB)
    and large (twenty 500-sample pairs, about 480 KiB), by where it is flushed."""
    import numpy as np

    from recordings import recording_format as rf
    from recordings.writer import RecordingWriter

    channels = {rf.TOPIC_ISL: ("isl", tuple(f"pot_{j}" for j in range(1, 7)), ("V",) * 6),
                rf.TOPIC_LOADCELL: ("load_cell", tuple(f"bridge_{j}" for j in range(1, 7)),
                                    ("V",) * 6)}
    w = RecordingWriter(path, channels=channels, flush_interval_s=2.0)
    w.open(session={"format": rf.FORMAT_VERSION, "start_ns": 10**18, "specimen_id": "x"},
           calibration={"format": "kneerig.calibration.v1", "isl": {}, "load_cell": {}},
           simulation_truth=None, overwrite=False)
    rng = np.random.default_rng(1)
    period, t, seq = 1_000_000, 10**18, 0
    for part in range(8):
        for _ in range(1 if part % 2 == 0 else 20):
            n = 10 if part % 2 == 0 else 500
            for topic in rf.SAMPLE_TOPICS:
                w.write_block(topic, sequence=seq, t0_ns=t, period_ns=period,
                              volts=rng.normal(size=(n, 6)))
            seq += 1
            t += n * period
        w.flush(t)
    w.close()


@pytest.mark.parametrize("threshold", ["default", "every chunk on the thread", "none on it"])
def test_small_chunks_are_inflated_by_the_walk_and_large_ones_ahead(tmp_path, monkeypatch,
                                                                    threshold):
    """A chunk below INFLATE_AHEAD_MIN_BYTES is passed over by the look-ahead and inflated by
    the walk; the records are the same whichever thread inflates which chunk (the mcap
    library's reader gives them), and the look-ahead thread starts only for a large one."""
    from mcap.reader import make_reader

    from recordings import walker

    path = tmp_path / "mixed.mcap"
    _mixed_chunks(path)
    with open(path, "rb") as fh:
        expected = [bytes(m.data) for _s, _c, m in make_reader(fh).iter_messages(log_time_order=False)]
    sizes = {"default": walker.INFLATE_AHEAD_MIN_BYTES, "every chunk on the thread": 0,
             "none on it": 1 << 40}
    monkeypatch.setattr(walker, "INFLATE_AHEAD_MIN_BYTES", sizes[threshold])
    started = []
    real_start = threading.Thread.start

    def start(self):
        started.append(self.name)
        real_start(self)

    monkeypatch.setattr(threading.Thread, "start", start)
    taken = []
    real_take = walker._Inflater.take

    def take(self, pos, end, body):
        before = len(self._pending)
        data, head = real_take(self, pos, end, body)
        taken.append((head["usize"] if "usize" in head else len(data), before > len(self._pending)))
        return data, head

    monkeypatch.setattr(walker._Inflater, "take", take)
    state = walker.WalkState()
    got = [bytes(rec.data) for op, rec in walker.walk_records(path, state)
           if op == walker.Opcode.MESSAGE]
    assert got == expected and not state.damage
    assert ("kneerig-inflate" in started) == (threshold != "none on it")
    small = [ahead for size, ahead in taken if size < 32 << 10]
    large = [ahead for size, ahead in taken if size >= 32 << 10]
    assert len(small) == len(large) == 4, taken
    if threshold == "default":
        assert not any(small) and all(large)
    elif threshold == "none on it":
        assert not any(small + large)
    else:  # (the walk's first chunk may come before the thread has it)
        assert all(small[1:] + large)
