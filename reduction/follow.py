"""``kneerig follow``: show a recording that another process is still writing, as it grows.

:class:`Tail` re-walks the file with :func:`recordings.walker.walk_records` from the first
record it has not read yet (the walker's ``cut_off_at`` of the previous walk: the writer only
appends whole chunks, flushed at least every 2 s), so each poll reads only what was added.
:func:`follow_recording` feeds what it reads to :class:`reduction.live.LiveScene` (replay's scene
plus the operator cues) until ``session_end``, the file's footer, or (no writer holds the
recording's lock any more and nothing was added) a cut-off file, which it says.

Times: ns in the file, s from the session start on the timeline.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from kneerig.errors import RecordingError

POLL_S = 0.2
"""How often the file is looked at (s); the writer flushes at least every 2 s."""
WAIT_FOR_FILE_S = 30.0
"""How long to wait for a recording that a live writer has claimed but not created yet."""
STOP_CHECK_ITEMS = 64
"""Within a look, Ctrl-C and a closed viewer are checked for after every this many records."""


def writer_alive(path: str | os.PathLike[str]) -> bool:
    """True if a kneerig process holds the output lock of ``path`` (it is being written)."""
    import fcntl

    from kneerig.outputs import LOCK_SUFFIX

    directory, name = os.path.split(os.path.abspath(path))
    lock = os.path.join(directory, f".{name}{LOCK_SUFFIX}")
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # closing releases a lock we got
    return False


class Tail:
    """The records appended to a growing recording since the last :meth:`poll`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.pos = 8
        self.complete = False
        self.problem: str | None = None
        self.topics: dict[int, str] = {}
        self.metadata: dict[str, Any] = {}
        self.channels: dict[str, Any] = {}
        self.bytes_read = 0

    def poll(self) -> list[Any]:
        """New items: ``("meta", name, doc)``, ``(topic, SampleBlock)``, :class:`ProtocolEvent`."""
        import json

        from mcap.opcode import Opcode

        from recordings import recording_format as rf
        from recordings.walker import WalkState, walk_records

        if self.complete or self.problem:
            return []
        state = WalkState()
        out: list[Any] = []
        for op, rec in walk_records(self.path, state, validate_crcs=True, policy="stop",
                                    require_magic=True, start=self.pos):
            if op == Opcode.METADATA:
                try:
                    doc = json.loads(rec.metadata[rf.METADATA_JSON_KEY])
                except (KeyError, ValueError):
                    continue
                self.metadata[rec.name] = doc
                out.append(("meta", rec.name, doc))
            elif op == Opcode.CHANNEL:
                self.topics[rec.id] = rec.topic
                self.channels[rec.topic] = rec
            elif op == Opcode.MESSAGE:
                topic = self.topics.get(rec.channel_id)
                if topic == rf.TOPIC_EVENTS:
                    out.append(rf.decode_event(rec.data))
                elif topic in rf.SAMPLE_TOPICS:
                    out.append((topic, rf.decode_sample_block(rec.data)))
        self.bytes_read = state.file_bytes
        damage = [d for d in state.damage if d.kind != "truncated"]
        if state.has_footer:
            self.complete = True
        elif damage:
            self.problem = damage[0].detail
        elif state.cut_off_at is not None:
            self.pos = max(self.pos, state.cut_off_at)
        return out


@dataclass
class FollowSummary:
    n_samples: int = 0
    n_blocks: int = 0
    n_events: int = 0
    ended_by: str = ""
    notes: list[str] = field(default_factory=list)


def follow_recording(path: str | os.PathLike[str], rec: Any, *, poll_s: float = POLL_S,
                     series_rate_Hz: float | None = None, cues: bool = True,
                     should_stop: Callable[[], bool] = lambda: False,
                     arrival: Callable[[int, int], None] | None = None,
                     viewer_gone: Callable[[], bool] = lambda: False) -> FollowSummary:
    """Follow ``path`` into the rerun stream ``rec`` until the session ends (see module doc).

    Parameters
    ----------
    path : str or Path
        The recording (being written, finished or cut off).
    rec : rerun.RecordingStream
    poll_s : float
        Seconds between looks at the file.
    series_rate_Hz : float or None
        Display rate of the time series (``None``: replay's default; ``math.inf``: every
        sample).
    cues : bool
        Log the operator cues.
    should_stop, viewer_gone : callable
        Polled between looks, and within a look every :data:`STOP_CHECK_ITEMS` records: end
        the follow early.
    arrival : callable, optional
        ``arrival(t0_ns, n_samples)`` after each block was handed to rerun (the bench's probe).

    Returns
    -------
    FollowSummary
    """
    import math

    from kneerig.options import default_of
    from reduction.options import ReplayOptions

    if series_rate_Hz is None:
        series_rate_Hz = default_of(ReplayOptions, "series_rate_hz")
    elif math.isinf(series_rate_Hz):
        series_rate_Hz = None
    _wait_for_file(path, poll_s=poll_s)
    follower = _Follower(path, rec, series_rate_Hz=series_rate_Hz, cues=cues,
                         should_stop=should_stop, viewer_gone=viewer_gone, arrival=arrival,
                         poll_s=poll_s)
    while (pause := follower.look()) is not None:
        time.sleep(pause)
    return follower.finish()


def _wait_for_file(path: str | os.PathLike[str], *, poll_s: float) -> None:
    """Wait for a recording that its (live) writer has claimed but not created yet."""
    deadline = time.monotonic() + WAIT_FOR_FILE_S
    while not os.path.exists(path):
        if not writer_alive(path) or time.monotonic() > deadline:
            raise RecordingError(f"{os.fspath(path)}: cannot open recording: it does not exist")
        time.sleep(poll_s)


class _Follower:
    """One follow between its looks at the file: the scene (made once the session and
    calibration records and the three channels are on disk; what is read before that waits),
    the pairing of the two devices' blocks, and the summary."""

    def __init__(self, path: str | os.PathLike[str], rec: Any, *, series_rate_Hz: float | None,
                 cues: bool, should_stop: Callable[[], bool], viewer_gone: Callable[[], bool],
                 arrival: Callable[[int, int], None] | None, poll_s: float) -> None:
        from recordings import recording_format as rf
        from recordings.walker import BlockPairer

        self.path, self.rec = path, rec
        self.series_rate_Hz, self.cues, self.poll_s = series_rate_Hz, cues, poll_s
        self.should_stop, self.viewer_gone, self.arrival = should_stop, viewer_gone, arrival
        self.summary = FollowSummary()
        self.tail = Tail(path)
        self.scene: Any = None
        self.waiting: list[Any] = []
        self.pairer = BlockPairer((rf.TOPIC_ISL, rf.TOPIC_LOADCELL))
        self.ended = False  # session_end was read
        self.quiet_since: float | None = None  # when a look found nothing and no writer
        self.arrived: list[tuple[int, int]] = []

    def look(self) -> float | None:
        """Read and show what was added; the seconds to wait before the next look, or None
        when the follow ends (``summary.ended_by`` says why)."""
        tail, summary = self.tail, self.summary
        items = [i for i in tail.poll() if not (isinstance(i, tuple) and i[0] == "meta")]
        if self.scene is None:
            self.waiting.extend(items)
            items = []
            if self._header_ready():
                self._make_scene()
                items, self.waiting = self.waiting, []
        stopped = self._show(items)
        if stopped is None:
            if self.ended or tail.complete:
                summary.ended_by = summary.ended_by or "the file's footer"
                return None
            if tail.problem:
                summary.ended_by = "damage"
                summary.notes.append(f"{self.path}: {tail.problem}; followed up to there")
                return None
            stopped = self._stop_reason()
        if stopped is not None:
            summary.ended_by = stopped
            return None
        if items:
            self.quiet_since = None
        elif not writer_alive(self.path):
            # no writer: one more look (a last flush may have landed), then it is cut off
            if self.quiet_since is not None:
                summary.ended_by = "cut off"
                summary.notes.append(f"{self.path} is cut off (no session_end, and no process "
                                     f"is writing it): shown up to byte {tail.pos}")
                return None
            self.quiet_since = time.monotonic()
            return 0.0
        return self.poll_s

    def finish(self) -> FollowSummary:
        """Show what is still held, and say where a cut-off file ends."""
        if self.scene is None:
            raise RecordingError(f"{os.fspath(self.path)}: no session and calibration records "
                                 "to follow")
        self.pairer.close()
        self.scene.finish()
        if self.summary.ended_by == "cut off":
            self.scene.say(self.scene.summary.duration_s, self.summary.notes[-1])
        return self.summary

    def _header_ready(self) -> bool:
        from recordings import recording_format as rf

        tail = self.tail
        return (rf.METADATA_SESSION in tail.metadata and rf.METADATA_CALIBRATION in tail.metadata
                and {rf.TOPIC_ISL, rf.TOPIC_LOADCELL, rf.TOPIC_EVENTS} <= set(tail.channels))

    def _make_scene(self) -> None:
        from recordings import recording_format as rf
        from reduction.live import header_from_session, make_scene

        tail = self.tail
        chans = {t: ("", tuple(_split(c.metadata.get(rf.CHANNEL_NAMES_KEY, ""))),
                     tuple(_split(c.metadata.get(rf.CHANNEL_UNITS_KEY, ""))))
                 for t, c in tail.channels.items()}
        header = header_from_session(tail.metadata[rf.METADATA_SESSION], chans)
        self.scene = make_scene(self.rec, header, tail.metadata[rf.METADATA_CALIBRATION],
                                series_rate_Hz=self.series_rate_Hz, cues=self.cues)
        self.scene.eager = False  # one batch per look (a backlog is shown at replay's pace)

    def _show(self, items: list[Any]) -> str | None:
        """Feed a look's records to the scene and hand its batch to rerun; why the follow
        stopped within the look, if it did (then nothing more of the look is shown)."""
        for k, item in enumerate(items):
            self._feed(item)
            # a look can bring a whole finished recording: Ctrl-C and a closed viewer are
            # noticed within it too, not only between looks
            if k % STOP_CHECK_ITEMS == STOP_CHECK_ITEMS - 1:
                stopped = self._stop_reason()
                if stopped is not None:
                    return stopped
        if self.scene is not None and items:
            self.scene.flush(complete=False)
            if self.arrival is not None:
                for t0_ns, n in self.arrived:
                    self.arrival(t0_ns, n)
            self.arrived.clear()
        return None

    def _feed(self, item: Any) -> None:
        from recordings import recording_format as rf

        summary = self.summary
        if isinstance(item, rf.ProtocolEvent):
            summary.n_events += 1
            self.scene.event(item)
            if item.kind == "session_end":
                self.ended = True
                summary.ended_by = f"session_end ({item.status})"
            return
        pair = self.pairer.feed(*item)
        if pair is None:
            return
        seq, b_isl, b_lc = pair
        if b_isl.t0_ns != b_lc.t0_ns or b_isl.n_samples != b_lc.n_samples:
            summary.notes.append(f"block {seq}: devices disagree; skipped")
            return
        self.scene.add_block((seq, b_isl.t0_ns, b_isl.period_ns, b_isl.volts, b_lc.volts))
        summary.n_blocks += 1
        summary.n_samples += b_isl.n_samples
        self.arrived.append((b_isl.t0_ns, b_isl.n_samples))

    def _stop_reason(self) -> str | None:
        if self.should_stop():
            return "stopped"
        if self.viewer_gone():
            return "the viewer was closed"
        return None


def _split(text: str) -> list[str]:
    return [x.strip() for x in text.split(",")] if text else []


__all__ = ["POLL_S", "FollowSummary", "Tail", "follow_recording", "writer_alive"]
