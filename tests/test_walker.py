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
