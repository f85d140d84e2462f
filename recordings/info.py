"""What ``kneerig info`` says of a recording: one full pass of the reader, as a document.

:func:`recording_info` reads the file once (CRCs checked unless asked not to) and returns
:class:`RecordingInfo`: ``doc`` is the ``kneerig info --json`` document (session, channels with
their blocks, samples and gaps, events by kind, completeness and damage), ``report`` the
reader's :class:`recordings.reader.ReadReport` behind it. Times in the document are seconds
from the session start.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class RecordingInfo:
    """A recording's description (:func:`recording_info`)."""

    doc: dict[str, Any]
    report: Any
    session: dict[str, Any]


def recording_info(path: str | os.PathLike[str], *, validate_crcs: bool = True) -> RecordingInfo:
    """Describe the recording at ``path`` (see the module docstring).

    Raises
    ------
    RecordingError
        Not a kneerig recording.
    """
    from kneerig.conventions import NS_PER_S
    from kneerig.errors import RecordingError
    from recordings import recording_format as rf
    from recordings.reader import RecordingReader

    path = os.fspath(path)
    reader = RecordingReader(path, validate_crcs=validate_crcs)
    counts: dict[str, int] = {}
    for item in reader:
        if isinstance(item, rf.ProtocolEvent):
            counts[item.kind] = counts.get(item.kind, 0) + 1
    rep = reader.report
    if rep.status == "not_kneerig":
        raise RecordingError(f"{path}: not a kneerig recording ({rep.not_kneerig_reason()})")
    session = reader.metadata.get(rf.METADATA_SESSION, {})
    start_ns = rf.session_start_ns(session)
    ends = [c.end_t_ns for c in rep.topics.values() if c.end_t_ns is not None]
    duration = (max(ends) - start_ns) / NS_PER_S if ends and start_ns is not None else 0.0
    report_doc = rep.to_dict()
    doc = {
        "path": path,
        "complete": rep.complete,
        "status": rep.status,
        "damage": report_doc["damage"],
        "session": {k: v for k, v in session.items() if k != "protocol"},
        "channels": {t: {"device": c.device, "channel_names": list(c.channel_names),
                         "units": list(c.units),
                         "blocks": rep.topics.get(t).blocks if t in rep.topics else 0,
                         "samples": rep.topics.get(t).samples if t in rep.topics else 0,
                         "gaps": rep.topics.get(t).gaps if t in rep.topics else 0}
                     for t, c in reader.channels.items()},
        "duration_s": duration,
        "events": counts,
        "session_end": report_doc["session_end"],
        "metadata_records": rep.metadata_names,
        "has_footer": rep.has_footer,
        "has_summary": rep.has_summary,
        "problem": rep.problem,
        "readable_bytes": rep.readable_bytes,
        "file_bytes": rep.file_bytes,
    }
    return RecordingInfo(doc=doc, report=rep, session=session)


__all__ = ["recording_info", "RecordingInfo"]
