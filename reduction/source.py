"""A thin streaming adapter over an MCAP recording for the reduction (one pass, file order).

Yields the recording's metadata documents, protocol events and sample blocks in file order,
decoding blocks with the fast codec of :mod:`acquisition.recording_format`. A truncated or damaged
file is read up to the damage; :class:`ScanStatus` says what happened. (Written before
``acquisition/reader.py`` existed; kept as the reduction's own thin adapter.)

Items
-----
``("metadata", name: str, document: dict)``
``("event", ProtocolEvent)``
``("block", topic: str, SampleBlock)`` with ``SampleBlock.volts`` shape ``(n_samples, n_channels)``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acquisition import recording_format as rf
from kneerig.errors import DamagedRecordingError, RecordingError

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class ScanStatus:
    """What a pass over a recording found (filled in while iterating).

    Attributes
    ----------
    truncated : bool
        The file ended (or broke) before its footer.
    damage : str
        One line on where/why reading stopped ("" if the file is intact).
    bad_blocks : int
        Sample blocks that could not be decoded (skipped).
    bad_events : int
        Protocol events that could not be decoded (skipped).
    channels : dict
        topic -> channel metadata of every channel seen.
    n_messages : int
        Messages read.
    """

    truncated: bool = False
    damage: str = ""
    bad_blocks: int = 0
    bad_events: int = 0
    channels: dict[str, dict[str, str]] = field(default_factory=dict)
    n_messages: int = 0


def check_mcap(path: str | Path) -> Path:
    """Raise :class:`RecordingError` unless ``path`` is a readable file starting with the MCAP magic."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise RecordingError(f"recording {str(p)!r} does not exist") from None
    except IsADirectoryError:
        raise RecordingError(f"recording {str(p)!r} is a directory") from None
    except OSError as error:
        raise RecordingError(f"recording {str(p)!r} cannot be read: {error.strerror}") from None
    if head != MCAP_MAGIC:
        raise RecordingError(f"{str(p)!r} is not an MCAP file (bad magic {head[:8]!r})")
    return p


def iter_recording(
    path: str | Path, status: ScanStatus, *, validate_crcs: bool = False
) -> Iterator[tuple[Any, ...]]:
    """Iterate a recording's items in file order (see module docstring); fills ``status``.

    Parameters
    ----------
    path : str or Path
        The MCAP file.
    status : ScanStatus
        Filled in as the pass proceeds (damage, skipped blocks, channels).
    validate_crcs : bool
        Check chunk and data CRCs (slower); a mismatch stops the pass as damage.
    """
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    p = check_mcap(path)
    channels: dict[int, str] = {}
    sample_topics = set(rf.SAMPLE_TOPICS)
    decode_block = rf.decode_sample_block
    with p.open("rb") as fh:
        reader = StreamReader(fh, validate_crcs=validate_crcs)
        records = iter(reader.records)
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as error:  # any parse failure of a damaged/truncated file
                status.truncated = True
                status.damage = (
                    f"reading stopped at byte {fh.tell()}: {type(error).__name__}"
                    + (f" ({' '.join(str(error).split())[:120]})" if str(error) else "")
                )
                break
            if isinstance(record, Message):
                topic = channels.get(record.channel_id)
                if topic is None:
                    continue
                status.n_messages += 1
                if topic in sample_topics:
                    try:
                        block = decode_block(record.data)
                    except (DamagedRecordingError, ValueError):
                        status.bad_blocks += 1
                        continue
                    yield ("block", topic, block)
                elif topic == rf.TOPIC_EVENTS:
                    try:
                        event = rf.decode_event(record.data)
                    except DamagedRecordingError:
                        status.bad_events += 1
                        continue
                    yield ("event", event)
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
                status.channels[record.topic] = dict(record.metadata)
            elif isinstance(record, Metadata):
                text = record.metadata.get(rf.METADATA_JSON_KEY)
                try:
                    doc = json.loads(text) if text is not None else None
                except json.JSONDecodeError:
                    doc = None
                yield ("metadata", record.name, doc)


__all__ = ["MCAP_MAGIC", "ScanStatus", "check_mcap", "iter_recording"]
