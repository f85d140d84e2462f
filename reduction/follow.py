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
    from recordings import recording_format as rf
    from recordings.walker import BlockPairer
    from reduction.live import header_from_session, make_scene
    from reduction.options import ReplayOptions

    if series_rate_Hz is None:
        series_rate_Hz = default_of(ReplayOptions, "series_rate_hz")
    elif math.isinf(series_rate_Hz):
        series_rate_Hz = None
    summary = FollowSummary()
    deadline = time.monotonic() + WAIT_FOR_FILE_S
    while not os.path.exists(path):
        if not writer_alive(path) or time.monotonic() > deadline:
            raise RecordingError(f"{os.fspath(path)}: cannot open recording: it does not exist")
        time.sleep(poll_s)
    tail = Tail(path)
    scene = None
    waiting: list[Any] = []
    pairer = BlockPairer((rf.TOPIC_ISL, rf.TOPIC_LOADCELL))
    ended = False
    quiet_since: float | None = None
    arrived: list[tuple[int, int]] = []

    def header_ready() -> bool:
        return (rf.METADATA_SESSION in tail.metadata and rf.METADATA_CALIBRATION in tail.metadata
                and {rf.TOPIC_ISL, rf.TOPIC_LOADCELL, rf.TOPIC_EVENTS} <= set(tail.channels))

    def feed(item: Any) -> None:
        nonlocal ended
        if isinstance(item, rf.ProtocolEvent):
            summary.n_events += 1
            scene.event(item)
            if item.kind == "session_end":
                ended = True
                summary.ended_by = f"session_end ({item.status})"
        else:
            pair = pairer.feed(*item)
            if pair is None:
                return
            seq, b_isl, b_lc = pair
            if b_isl.t0_ns != b_lc.t0_ns or b_isl.n_samples != b_lc.n_samples:
                summary.notes.append(f"block {seq}: devices disagree; skipped")
                return
            scene.add_block((seq, b_isl.t0_ns, b_isl.period_ns, b_isl.volts, b_lc.volts))
            summary.n_blocks += 1
            summary.n_samples += b_isl.n_samples
            arrived.append((b_isl.t0_ns, b_isl.n_samples))

    def stop_reason() -> str | None:
        if should_stop():
            return "stopped"
        if viewer_gone():
            return "the viewer was closed"
        return None

    while True:
        items = [i for i in tail.poll() if not (isinstance(i, tuple) and i[0] == "meta")]
        if scene is None:
            waiting.extend(items)
            items = []
            if header_ready():
                session = tail.metadata[rf.METADATA_SESSION]
                chans = {t: ("", tuple(_split(c.metadata.get(rf.CHANNEL_NAMES_KEY, ""))),
                             tuple(_split(c.metadata.get(rf.CHANNEL_UNITS_KEY, ""))))
                         for t, c in tail.channels.items()}
                scene = make_scene(rec, header_from_session(session, chans),
                                   tail.metadata[rf.METADATA_CALIBRATION],
                                   series_rate_Hz=series_rate_Hz, cues=cues)
                scene.eager = False  # one batch per look (a backlog is shown at replay's pace)
                items, waiting = waiting, []
        stopped = None
        for k, item in enumerate(items):
            feed(item)
            # a look can bring a whole finished recording: Ctrl-C and a closed viewer are
            # noticed within it too, not only between looks
            if k % STOP_CHECK_ITEMS == STOP_CHECK_ITEMS - 1:
                stopped = stop_reason()
                if stopped is not None:
                    break
        if scene is not None and items and stopped is None:
            scene.flush(complete=False)
            if arrival is not None:
                for t0_ns, n in arrived:
                    arrival(t0_ns, n)
            arrived.clear()
        if stopped is not None:
            summary.ended_by = stopped
            break
        if ended or tail.complete:
            summary.ended_by = summary.ended_by or "the file's footer"
            break
        if tail.problem:
            summary.ended_by = "damage"
            summary.notes.append(f"{path}: {tail.problem}; followed up to there")
            break
        stopped = stop_reason()
        if stopped is not None:
            summary.ended_by = stopped
            break
        if items:
            quiet_since = None
        elif not writer_alive(path):
            # no writer: one more look (a last flush may have landed), then it is cut off
            if quiet_since is not None:
                summary.ended_by = "cut off"
                summary.notes.append(f"{path} is cut off (no session_end, and no process is "
                                     f"writing it): shown up to byte {tail.pos}")
                break
            quiet_since = time.monotonic()
            continue
        time.sleep(poll_s)
    if scene is None:
        raise RecordingError(f"{os.fspath(path)}: no session and calibration records to follow")
    pairer.close()
    scene.finish()
    if summary.ended_by == "cut off" and scene is not None:
        scene.say(scene.summary.duration_s, summary.notes[-1])
    return summary


def _split(text: str) -> list[str]:
    return [x.strip() for x in text.split(",")] if text else []


__all__ = ["POLL_S", "FollowSummary", "Tail", "follow_recording", "writer_alive"]
