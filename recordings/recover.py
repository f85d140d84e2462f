"""Salvage a damaged or cut-off recording: ``kneerig recover``.

:func:`salvage_walk` is the one record walker (:func:`recordings.walker.walk_records`) with the
skip-and-report policy: it never stops at damage; a chunk whose CRC does not match, that does not
decompress, or whose records do not parse is skipped *whole* and reported as a :class:`Damage`;
after garbage it resynchronizes on the next chunk whose CRC is present and matches. The summary
section is read from the footer when the file has one (its schemas and channels serve messages
whose channel record was lost; its statistics give exact lost counts).

:func:`recover_file` rewrites everything readable -- header, metadata records, schemas, channels,
every message of every intact chunk -- into a complete, indexed MCAP (zstd chunks, summary,
footer), written to a temporary file beside the output and moved into place with
:func:`os.replace`. It never invents a ``session_end`` event.

Exit codes of ``kneerig recover`` (the Go ``mcap recover`` tool's): 0 nothing in the input was
lost (a file merely cut off at a record boundary loses nothing that reached the disk); 3
something was (a damaged or partial chunk, garbage, sequence gaps); 1 nothing could be read.

Times are integer ns (MCAP ``log_time``); reports give seconds from the session start.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.opcode import Opcode

from kneerig.errors import BadFileError, BadInputError, DamagedRecordingError

from recordings import recording_format as rf
from recordings.walker import (DATA_OPS, KNOWN_OPS, MCAP_MAGIC, Damage, SequenceTracker,  # noqa: F401
                               TopicSequence, WalkState, walk_records)

# mcap's opcodes under the names recover_file uses (no table of our own)
OP_HEADER, OP_METADATA, OP_SCHEMA = Opcode.HEADER, Opcode.METADATA, Opcode.SCHEMA
OP_CHANNEL, OP_MESSAGE = Opcode.CHANNEL, Opcode.MESSAGE


class NothingRecoverableError(DamagedRecordingError):
    """Nothing at all could be read from the input (``kneerig recover`` exit 1)."""

    exit_code = 1


def salvage_walk(path: str | os.PathLike[str], state: WalkState, *, validate_crcs: bool = True
                 ) -> Iterator[tuple[int, Any]]:
    """:func:`recordings.walker.walk_records` with the skip-and-report policy (what recover reads).

    Yields ``(opcode, record)`` for every readable data record, in file order; damage is
    appended to ``state.damage``; nothing raises for bad bytes.

    Raises
    ------
    BadFileError
        The path cannot be opened (missing, a directory, unreadable).
    """
    return walk_records(path, state, validate_crcs=validate_crcs, policy="skip")


# --------------------------------------------------------------------------------------------
# recover
# --------------------------------------------------------------------------------------------
@dataclass(slots=True)
class TopicTally:
    """Per-topic account of a recovery: what was read (``seen``, the walker's sequence tracker's
    own record, not a copy of its counters) and what was lost."""

    seen: TopicSequence = field(default_factory=TopicSequence)
    lost_blocks: int = 0
    lost_samples: int = 0
    gap_ranges: list[tuple[int, int, int]] = field(default_factory=list)  # (t_from, t_to, blocks)

    @property
    def blocks(self) -> int:
        return self.seen.blocks

    @property
    def samples(self) -> int:
        return self.seen.samples

    @property
    def first_t_ns(self) -> int | None:
        return self.seen.first_t_ns

    @property
    def end_t_ns(self) -> int | None:
        return self.seen.end_t_ns


@dataclass(slots=True)
class RecoveryResult:
    """What :func:`recover_file` did. ``exit_code`` 0, 3 (or 1 via an error)."""

    source: str
    output: str
    state: WalkState
    topics: dict[str, TopicTally]
    n_metadata: int
    metadata_names: list[str]
    n_events: int
    session_end: bool
    session_start_ns: int | None
    lost_unknown_channel: int
    undecodable_messages: int
    counts_by_channel: dict[int, int] | None = None  # input channel id -> messages recovered

    @property
    def lost(self) -> bool:
        stats = self.state.statistics if self.state.summary_ok else None
        if stats is not None and self.counts_by_channel is not None:
            # a valid summary tells exactly what the file held: compare, record for record
            held = dict(stats.channel_message_counts)
            return (any(self.counts_by_channel.get(cid, 0) < n for cid, n in held.items())
                    or self.n_metadata < stats.metadata_count
                    or self.lost_unknown_channel > 0 or self.undecodable_messages > 0)
        return (self.state.data_lost or self.lost_unknown_channel > 0 or self.undecodable_messages > 0
                or any(t.lost_blocks for t in self.topics.values()))

    @property
    def exit_code(self) -> int:
        return 3 if self.lost else 0

    def _s(self, t_ns: int | None) -> str:
        if t_ns is None:
            return "?"
        base = self.session_start_ns if self.session_start_ns is not None else 0
        return f"{(t_ns - base) / 1e9:.3f}"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready account (times in s from the session start)."""
        return {
            "source": self.source,
            "output": self.output,
            "exit_code": self.exit_code,
            "lost": self.lost,
            "session_end": self.session_end,
            "cut_off": not self.session_end,
            "chunks_read": self.state.chunks_ok,
            "chunks_damaged": self.state.chunks_bad,
            "metadata_records": self.metadata_names,
            "events": self.n_events,
            "damage": [{"kind": d.kind, "offset": d.offset, "end": d.end, "detail": d.detail,
                        "t_start_s": None if d.t_start_ns is None else float(self._s(d.t_start_ns)),
                        "t_end_s": None if d.t_end_ns is None else float(self._s(d.t_end_ns)),
                        "data": d.data} for d in self.state.damage],
            "topics": {t: {"blocks": c.blocks, "samples": c.samples, "lost_blocks": c.lost_blocks,
                           "lost_samples": c.lost_samples,
                           "t_start_s": None if c.first_t_ns is None else float(self._s(c.first_t_ns)),
                           "t_end_s": None if c.end_t_ns is None else float(self._s(c.end_t_ns))}
                       for t, c in self.topics.items()},
            "messages_on_unknown_channels": self.lost_unknown_channel,
            "undecodable_messages": self.undecodable_messages,
        }

    def lines(self) -> list[str]:
        """The human-readable account printed by ``kneerig recover``."""
        st = self.state
        out = [f"recovered {self.source} -> {self.output}: {st.chunks_ok} chunk(s) read, "
               f"{st.chunks_bad} damaged chunk(s) skipped, {len(self.metadata_names)} metadata "
               f"record(s) ({', '.join(self.metadata_names) or 'none'}), {self.n_events} event(s)"]
        for d in st.damage:
            rng = (f" (t={self._s(d.t_start_ns)}..{self._s(d.t_end_ns)} s)"
                   if d.t_start_ns is not None else "")
            out.append(f"  {'LOST' if d.data else 'skipped'}: {d.kind}{rng}: {d.detail}")
        for topic, c in self.topics.items():
            line = (f"  {topic}: recovered {c.blocks} blocks, {c.samples} samples "
                    f"(t={self._s(c.first_t_ns)}..{self._s(c.end_t_ns)} s)")
            if c.lost_blocks:
                line += f"; lost {c.lost_blocks} blocks, about {c.lost_samples} samples"
                for a, b, n in c.gap_ranges[:5]:
                    line += f"; gap t={self._s(a)}..{self._s(b)} s ({n} blocks)"
                if len(c.gap_ranges) > 5:
                    line += f"; and {len(c.gap_ranges) - 5} more gaps"
            out.append(line)
        if self.lost_unknown_channel:
            out.append(f"  LOST: {self.lost_unknown_channel} message(s) on channels whose definition "
                       "was lost")
        if self.undecodable_messages:
            out.append(f"  LOST: {self.undecodable_messages} message(s) that do not decode")
        if st.cut_off_at is not None and not st.has_footer:
            out.append(f"  the input has no footer: cut off at byte {st.cut_off_at} of {st.file_bytes}")
        if not self.session_end:
            out.append("  the session was cut off: no session_end event (none was added)")
        out.append("  something was lost (exit 3)" if self.lost else "  nothing was lost (exit 0)")
        return out


def _check_paths(src: Path, dst: Path, force: bool) -> tuple[Any, Path]:
    """Check the input; check, lock and stage ``--out`` (:mod:`kneerig.outputs`): (tx, tmp)."""
    from kneerig.outputs import begin

    if not src.exists():
        raise BadFileError(f"{src} does not exist")
    if src.is_dir():
        raise BadFileError(f"{src} is a directory, not a recording")
    tx = begin(inputs=[("DAMAGED", str(src))], force=force)
    try:
        return tx, Path(tx.path("--out", dst))
    except BaseException:
        tx.close()
        raise


def recover_file(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
                 force: bool = False) -> RecoveryResult:
    """Rewrite everything readable of ``source`` into a complete MCAP at ``output``.

    Parameters
    ----------
    source
        The damaged or cut-off recording (never modified).
    output
        The recovered file; written to a temporary file in the same directory, then
        :func:`os.replace` d into place.
    force
        Overwrite an existing ``output``.

    Returns
    -------
    RecoveryResult
        ``exit_code`` 0 (nothing lost) or 3 (something lost).

    Raises
    ------
    NothingRecoverableError
        Not one record could be read (exit 1); nothing is written.
    BadInputError
        Bad paths (exit 2).
    """
    src, dst = Path(source), Path(output)
    tx, tmp = _check_paths(src, dst, force)
    try:
        out = open(tmp, "wb")
    except OSError as error:
        tx.close()
        raise BadInputError(f"cannot write {tmp}: {error.strerror}") from None
    copy = _Salvage(out)
    try:
        with out:
            for op, rec in salvage_walk(src, copy.state):
                copy.record(op, rec)
            if copy.n_items == 0:
                state = copy.state
                raise NothingRecoverableError(
                    f"nothing could be read from {src}"
                    + (f" ({state.damage[0].detail})" if state.damage else " (empty file)"))
            copy.finish()
            out.flush()
            os.fsync(out.fileno())
        _tally_lost(copy.state, copy.topics, copy.channel_topic, copy.channels_src,
                    copy.block_samples)
        tx.commit()
    except OSError as error:
        from kneerig.outputs import OUTPUT_ERRNOS, write_error

        if error.errno in OUTPUT_ERRNOS:  # the output's disk, not the input
            raise write_error("--out", str(dst), error) from None
        raise
    finally:
        tx.close()  # removes the temporary file unless committed
    return RecoveryResult(source=str(src), output=str(dst), state=copy.state, topics=copy.topics,
                          n_metadata=len(copy.metadata_names), metadata_names=copy.metadata_names,
                          n_events=copy.n_events, session_end=copy.session_end,
                          session_start_ns=copy.session_start_ns,
                          lost_unknown_channel=copy.lost_unknown,
                          undecodable_messages=copy.undecodable, counts_by_channel=copy.per_channel)


class _Salvage:
    """The copy :func:`recover_file` writes, record by record, and its tally: each input schema
    and channel registered once (from the file, or from its summary when the file lost it),
    metadata records by name, and the sample blocks' sequence gaps and the events."""

    def __init__(self, out: Any) -> None:
        self.out = out
        self.writer: Any = None  # started at the header (or the first record, without one)
        self.state = WalkState()
        self.topics: dict[str, TopicTally] = {}
        self.sequences = SequenceTracker()  # the one gap tracker (recordings.walker)
        self.schemas_src: dict[int, Any] = {}
        self.channels_src: dict[int, Any] = {}
        self.schema_map: dict[int, int] = {}
        self.channel_map: dict[int, int] = {}
        self.channel_topic: dict[int, str] = {}
        self.metadata_names: list[str] = []
        self.per_channel: dict[int, int] = {}
        self.n_items = self.n_events = self.lost_unknown = self.undecodable = 0
        self.session_end = False
        self.session_start_ns: int | None = None
        self.block_samples: int | None = None

    def record(self, op: int, rec: Any) -> None:
        """One record of the walk."""
        from recordings.writer import mcap_records

        if self.writer is None:
            self.writer = mcap_records(self.out)
            if op == OP_HEADER:
                self.writer.start(profile=rec.profile, library=rec.library)
                return
            self.writer.start(profile="kneerig", library="kneerig recover")
        if op == OP_HEADER:
            return
        self.n_items += 1
        if op == OP_METADATA:
            self.metadata(rec)
        elif op == OP_SCHEMA:
            self.schemas_src.setdefault(rec.id, rec)
        elif op == OP_CHANNEL:
            self.channels_src.setdefault(rec.id, rec)
            self.channel(rec.id)  # keep the input's channel order
        elif op == OP_MESSAGE:
            self.message(rec)

    def metadata(self, rec: Any) -> None:
        """A metadata record, copied once per name; the session's start and block size noted."""
        if rec.name in self.metadata_names:
            return
        self.metadata_names.append(rec.name)
        self.writer.add_metadata(rec.name, dict(rec.metadata))
        if rec.name == rf.METADATA_SESSION:
            try:
                import json

                doc = json.loads(rec.metadata.get(rf.METADATA_JSON_KEY, ""))
                self.session_start_ns = int(doc["start_ns"])
                self.block_samples = int(doc["block_samples"])
            except Exception:  # noqa: BLE001 - a session without these is still copied
                pass

    def channel(self, cid: int) -> int | None:
        """The output channel of input channel ``cid`` (registered with its schema on first
        use), or None if neither the file nor its summary defines it."""
        if cid in self.channel_map:
            return self.channel_map[cid]
        state = self.state
        ch = self.channels_src.get(cid) or state.summary_channels.get(cid)
        if ch is None:
            return None
        sid = 0
        if ch.schema_id:
            if ch.schema_id not in self.schema_map:
                sc = self.schemas_src.get(ch.schema_id) or state.summary_schemas.get(ch.schema_id)
                if sc is None:
                    return None
                self.schema_map[ch.schema_id] = self.writer.register_schema(sc.name, sc.encoding,
                                                                            sc.data)
            sid = self.schema_map[ch.schema_id]
        self.channel_map[cid] = self.writer.register_channel(ch.topic, ch.message_encoding, sid,
                                                             dict(ch.metadata))
        self.channel_topic[cid] = ch.topic
        return self.channel_map[cid]

    def message(self, rec: Any) -> None:
        """A message, copied if its channel is known and (for kneerig's topics) it decodes."""
        cid = self.channel(rec.channel_id)
        if cid is None:
            self.lost_unknown += 1
            return
        topic = self.channel_topic[rec.channel_id]
        if topic in rf.SAMPLE_TOPICS:
            if not self.sample_block(topic, rec.data):
                return
        elif topic == rf.TOPIC_EVENTS:
            try:
                ev = rf.decode_event(rec.data)
            except Exception:  # noqa: BLE001
                self.undecodable += 1
                return
            self.n_events += 1
            self.session_end |= ev.kind == "session_end"
        self.writer.add_message(cid, log_time=rec.log_time, data=bytes(rec.data),
                                publish_time=rec.publish_time, sequence=rec.sequence)
        self.per_channel[rec.channel_id] = self.per_channel.get(rec.channel_id, 0) + 1

    def sample_block(self, topic: str, data: Any) -> bool:
        """A sample block's sequence, into the gap tally; False if it does not decode."""
        try:
            block = rf.decode_sample_block(data)
        except Exception:  # noqa: BLE001
            self.undecodable += 1
            return False
        c = self.topics.setdefault(topic, TopicTally())
        jump = self.sequences.feed(topic, block.sequence, block.t0_ns, block.n_samples,
                                   block.period_ns)
        if jump is not None and jump.kind == "gap":
            c.lost_blocks += jump.n
            c.gap_ranges.append((jump.t_from_ns, jump.t_to_ns, jump.n))
        c.seen = self.sequences.topics[topic]
        return True

    def finish(self) -> None:
        """Every sample channel keeps its definition (also one whose messages were all lost);
        then the summary and the footer."""
        channels = {**self.state.summary_channels, **self.channels_src}
        for topic in rf.SAMPLE_TOPICS:
            for cid, ch in channels.items():
                if ch.topic == topic and cid not in self.channel_map:
                    self.channel(cid)
        self.writer.finish()


def _tally_lost(state: WalkState, topics: dict[str, TopicTally], channel_topic: dict[int, str],
                channels_src: dict[int, Any], block_samples: int | None) -> None:
    """Lost blocks per topic: exact from a valid summary's statistics, else from sequence gaps
    and the message indexes of damaged chunks (whichever counts more)."""
    names = {cid: ch.topic for cid, ch in {**state.summary_channels, **channels_src}.items()}
    names.update(channel_topic)
    from_index: dict[str, int] = {}
    for d in state.damage:
        for cid, n in d.lost_messages.items():
            if cid in names:
                from_index[names[cid]] = from_index.get(names[cid], 0) + n
    stats = state.statistics if state.summary_ok else None
    for topic in set(from_index) | set(topics):
        if topic not in topics and topic not in rf.SAMPLE_TOPICS:
            continue
        c = topics.setdefault(topic, TopicTally())
        if stats is not None:
            total = sum(n for cid, n in stats.channel_message_counts.items() if names.get(cid) == topic)
            c.lost_blocks = max(total - c.blocks, c.lost_blocks)
        else:
            c.lost_blocks = max(c.lost_blocks, from_index.get(topic, 0))
    for c in topics.values():
        per = block_samples or (c.samples // c.blocks if c.blocks else 0)
        c.lost_samples = c.lost_blocks * per


__all__ = [
    "Damage",
    "WalkState",
    "NothingRecoverableError",
    "RecoveryResult",
    "TopicTally",
    "salvage_walk",
    "recover_file",
]
