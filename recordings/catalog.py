"""A catalog of recordings: one row per MCAP file, from its summary and metadata records only.

No chunk is read (so no sample and no event is decoded): a complete file's footer and summary
section are read by seeking (``mcap.reader.make_reader(f).get_summary()``), then only the
``session`` metadata record, where the summary's metadata index points; a file without a summary (cut off) is read from
its start up to the first record that is not a header or a metadata record (the writer puts
the metadata first, ``recordings/README.md``), of which only the 9-byte opcode/length prefix
is read. The SHA-256 of the whole file is the one exception that reads every byte (the batch
cache keys on it); ``sha256=False`` skips it.

Completeness without reading events: a file is ``complete`` when its summary is present and the
``/protocol/events`` channel holds exactly the number of events the session's protocol plans
(``session_start`` ... ``session_end``), since ``session_end`` is the last event written and a
session that ended early (aborted, failed) wrote fewer. ``end_state`` is ``complete``,
``ended early`` (summary, fewer events than planned) or ``cut off`` (no summary: the events of
such a file are in its chunks, which the catalog does not read; ``check=True`` reads them).
The ``check`` column says what the summary shows (``summary ok``, or what disagrees with the
plan); with ``check=True`` it is :func:`recordings.check.check_recording`'s verdict
(``ok``, ``warning: kinds``, ``error: kinds``; this reads every chunk).

Row keys (:data:`COLUMNS`): times in s, angles in degrees (``flexion_deg``; ``flexion_angles_deg``
the distinct angles of the session, or of an imported session's trials, comma-separated), sizes
in bytes; ``source`` is the session's (``simvitro`` for imports), else ``simulator``/``kneerig``;
``specimen_sha256`` (:func:`specimen_sha256`) tells specimens apart that share an id.
A catalog file (:func:`write_catalog`) names each recording by its path relative to the catalog
file's folder and by its SHA-256; its format is its extension (``.parquet`` or ``.csv``).
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from recordings import recording_format as rf
from kneerig.errors import BadInputError, KneerigError, RecordingError
from kneerig.inputs import sha256_file

COLUMNS = ("path", "stem", "size_bytes", "sha256", "source", "specimen_id", "specimen_sha256",
           "knee_side", "condition",
           "series", "flexion_deg", "flexion_angles_deg", "date", "operator", "simulated", "sample_rate_Hz",
           "duration_s", "planned_duration_s", "complete", "end_state", "n_events",
           "n_events_planned", "isl_blocks", "loadcell_blocks", "n_chunks", "check", "error")
"""The catalog's columns, in order."""

_MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_OP_HEADER, _OP_METADATA = 0x01, 0x0C
_MAX_METADATA_BYTES = 64 * 1024 * 1024


def find_recordings(paths: Iterable[str | os.PathLike[str]]) -> list[str]:
    """Every ``*.mcap`` under the given directories (recursively, sorted; hidden files and
    whatever is inside hidden folders skipped: a cohort's staging folder, for one) and the given
    files.

    Raises
    ------
    BadInputError
        A path does not exist, or is neither a directory nor a regular file (a FIFO, a device).
    """
    import stat

    from kneerig.inputs import file_kind

    found: list[str] = []
    for p in paths:
        path = Path(p)
        try:
            mode = path.stat().st_mode
        except FileNotFoundError:
            raise BadInputError(f"{os.fspath(p)}: no such file or directory") from None
        except OSError as error:
            raise BadInputError(f"{os.fspath(p)}: cannot be read ({error.strerror or error})") from None
        if stat.S_ISDIR(mode):
            found += sorted(str(f) for f in path.rglob("*.mcap") if f.is_file()
                            and not any(part.startswith(".") for part in f.relative_to(path).parts))
        elif stat.S_ISREG(mode):
            found.append(str(path))
        else:
            raise BadInputError(f"{os.fspath(p)} is {file_kind(mode)}, not a recording or a "
                                "directory of recordings")
    return found


CATALOG_FORMATS = {".parquet": "parquet", ".csv": "csv"}
"""A catalog file's format, by its extension (what ``batch identify`` reads it by)."""


def catalog_format(path: str | os.PathLike[str], *, option: str = "--out",
                   allowed: tuple[str, ...] = ("parquet", "csv")) -> str:
    """``"parquet"`` or ``"csv"``: the format of a catalog file named ``path`` (its extension),
    or a one-line :class:`BadInputError` (another extension would be read by none)."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    fmt = CATALOG_FORMATS.get(ext)
    if fmt not in allowed:
        names = " or ".join(e for e, f in CATALOG_FORMATS.items() if f in allowed)
        raise BadInputError(f"{option} {os.fspath(path)}: a catalog file ends in {names} "
                            "(`batch identify` reads a catalog by its extension)")
    return fmt  # type: ignore[return-value]


def catalog_bytes(frame: Any, path: str | os.PathLike[str], *, fmt: str) -> bytes:
    """The catalog ``frame`` as the file ``path`` holds it: ``fmt`` (``parquet``/``csv``), each
    ``path`` relative to the folder of ``path`` (so the catalog and its recordings move together,
    and ``batch identify`` finds them from any working directory)."""
    base = os.path.dirname(os.path.abspath(os.fspath(path)))
    frame = frame.copy()
    frame["path"] = [None if p is None or p != p else os.path.relpath(os.path.abspath(str(p)), base)
                     for p in frame["path"]]
    frame["path"] = frame["path"].astype("string")
    return frame_bytes(frame, fmt)


def frame_bytes(frame: Any, fmt: str) -> bytes:
    """A table as the bytes of a ``parquet`` or ``csv`` file (what catalog and study write)."""
    import io

    buf = io.BytesIO()
    if fmt == "parquet":
        frame.to_parquet(buf, index=False)
    else:
        buf.write(frame.to_csv(index=False).encode("utf-8"))
    return buf.getvalue()


def write_catalog(frame: Any, path: str | os.PathLike[str], *, option: str = "--out",
                  fmt: str | None = None, force: bool = False) -> None:
    """Write the catalog ``frame`` to ``path`` (format by extension unless ``fmt``) through the
    output layer: the command's transaction when one is open, else its own (``force``)."""
    from kneerig import outputs

    fmt = fmt or catalog_format(path, option=option)
    data = catalog_bytes(frame, path, fmt=fmt)
    with outputs.transaction(force=force) as tx:
        outputs.write_file(tx.path(option, path), data, option=option, path=os.fspath(path))


def planned_event_count(protocol: dict[str, Any], session: dict[str, Any] | None = None) -> int | None:
    """Events the protocol writes: session_start, per series series_start/[acl_cut]/series_end
    and 2 per load and repeat, session_end (``recordings/README.md``); for an imported simVITRO
    session (no protocol) session_start, per trial series_start, 2 per hold, series_end,
    session_end (``recordings/SIMVITRO.md``). None if not stated."""
    trials = _trials(session)
    if not protocol and trials is not None:
        try:
            return 2 + sum(2 + 2 * len(t["holds"]) for t in trials)
        except (KeyError, TypeError):
            return None
    try:
        series = list(protocol["series"])
        per_series = 2 * len(protocol["load_order"]) * int(protocol["repeats"])
    except (KeyError, TypeError, ValueError):
        return None
    return 2 + sum(2 + (s == "acl_cut") + per_series for s in series)


def _trials(session: dict[str, Any] | None) -> list[dict[str, Any]] | None:
    """The trials of an imported (simVITRO) session, else None."""
    sv = (session or {}).get("simvitro")
    trials = sv.get("trials") if isinstance(sv, dict) else None
    return [t for t in trials if isinstance(t, dict)] if isinstance(trials, list) else None


def _flexion_angles(session: dict[str, Any]) -> str | None:
    """Distinct flexion angles (deg, 0.1 deg), in order: the session's, or its trials'."""
    trials = _trials(session)
    values = ([t.get("flexion_deg") for t in trials] if trials is not None
              else [session.get("flexion_deg")])
    out: list[str] = []
    for v in values:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            text = f"{round(float(v), 1) + 0.0:g}"  # + 0.0: no "-0"
            if text not in out:
                out.append(text)
    return ",".join(out) or None


def _read_exact(fh: Any, n: int) -> bytes:
    data = fh.read(n)
    if len(data) != n:
        raise EOFError
    return data


def _parse_metadata(content: bytes) -> tuple[str, dict[str, str]]:
    """An MCAP Metadata record's content: name (string) and metadata (map<string, string>)."""
    (n,) = struct.unpack_from("<I", content, 0)
    name = content[4:4 + n].decode("utf-8")
    pos = 4 + n
    (map_len,) = struct.unpack_from("<I", content, pos)
    pos += 4
    end = pos + map_len
    out: dict[str, str] = {}
    while pos < end:
        (kl,) = struct.unpack_from("<I", content, pos)
        key = content[pos + 4:pos + 4 + kl].decode("utf-8")
        pos += 4 + kl
        (vl,) = struct.unpack_from("<I", content, pos)
        out[key] = content[pos + 4:pos + 4 + vl].decode("utf-8")
        pos += 4 + vl
    return name, out


def head_metadata(fh: Any) -> Iterator[tuple[str, dict[str, str]]]:
    """The metadata records at the start of an MCAP stream (stops at the first other record,
    having read only its opcode and length)."""
    fh.seek(0)
    if fh.read(len(_MAGIC)) != _MAGIC:
        raise RecordingError("not an MCAP file (bad magic)")
    while True:
        try:
            op, length = _HEAD.unpack(_read_exact(fh, _HEAD.size))
        except EOFError:
            return
        if op == _OP_HEADER:
            fh.seek(length, os.SEEK_CUR)
        elif op == _OP_METADATA and length <= _MAX_METADATA_BYTES:
            try:
                yield _parse_metadata(_read_exact(fh, length))
            except (EOFError, struct.error, UnicodeDecodeError):
                return
        else:
            return


def _session_doc(records: Iterable[tuple[str, dict[str, str]]]) -> dict[str, Any] | None:
    for name, meta in records:
        if name == rf.METADATA_SESSION:
            try:
                doc = json.loads(meta.get(rf.METADATA_JSON_KEY, ""))
            except ValueError:
                return None
            return doc if isinstance(doc, dict) else None
    return None


def _indexed_metadata(fh: Any, summary: Any, name: str) -> Iterator[tuple[str, dict[str, str]]]:
    for index in summary.metadata_indexes:
        if index.name != name:
            continue
        fh.seek(index.offset)
        op, length = _HEAD.unpack(_read_exact(fh, _HEAD.size))
        if op == _OP_METADATA and length <= _MAX_METADATA_BYTES:
            yield _parse_metadata(_read_exact(fh, length))


def _summary(fh: Any) -> tuple[Any, dict[str, Any] | None] | None:
    """(summary, session) of a file with a readable summary, else None (seeks only)."""
    from mcap.reader import make_reader

    try:
        reader = make_reader(fh)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            return None
        # the metadata index says where the session record is: seek there, read that one only
        session = _session_doc(_indexed_metadata(fh, summary, rf.METADATA_SESSION))
    except Exception:  # noqa: BLE001 - any damage to footer/summary: read the head instead
        return None
    return summary, session


def catalog_recording(path: str | os.PathLike[str], *, sha256: bool = True,
                      check: bool = False, opener: Any = None) -> dict[str, Any]:
    """One catalog row (:data:`COLUMNS`) of the recording ``path``; see the module docstring.

    Parameters
    ----------
    path
        The MCAP file.
    sha256
        Hash the whole file (reads every byte; the only read outside summary and metadata).
    check
        Run :func:`recordings.check.check_recording` for the ``check`` column (reads chunks).
    opener
        ``opener(path)`` returns the binary file object to read (tests count its reads);
        default :func:`open`.

    Notes
    -----
    A file that cannot be opened or is not MCAP gives a row with ``error`` set (never raises).
    """
    p = os.fspath(path)
    row: dict[str, Any] = dict.fromkeys(COLUMNS)
    row.update(path=p, stem=Path(p).stem, complete=False)
    try:
        row["size_bytes"] = os.path.getsize(p)
        with (opener or open)(p, "rb") as fh:
            found = _summary(fh)
            if found is None:
                summary, session = None, _session_doc(head_metadata(fh))
            else:
                summary, session = found
    except (OSError, RecordingError) as error:
        row.update(end_state="unreadable", check="unreadable",
                   error=" ".join(str(getattr(error, "strerror", None) or error).split()))
        return row
    session = session or {}
    row.update(session_columns(session))
    problems: list[str] = [] if session else ["no session record"]
    if summary is None:
        row.update(end_state="cut off")
        problems.append("cut off (no summary)")
    else:
        st = summary.statistics
        counts = {summary.channels[cid].topic: n for cid, n in st.channel_message_counts.items()
                  if cid in summary.channels}
        row.update(n_chunks=st.chunk_count, n_events=counts.get(rf.TOPIC_EVENTS, 0),
                   isl_blocks=counts.get(rf.TOPIC_ISL, 0),
                   loadcell_blocks=counts.get(rf.TOPIC_LOADCELL, 0))
        if st.message_count:
            row["duration_s"] = (st.message_end_time - st.message_start_time) / 1_000_000_000
        planned = row["n_events_planned"]
        if planned is not None and row["n_events"] == planned:
            row.update(complete=True, end_state="complete")
        else:
            row.update(end_state="ended early" if planned is not None else "unknown")
            problems.append(f"{row['n_events']} events of {planned if planned is not None else '?'} planned")
        for topic in rf.SAMPLE_TOPICS:
            if counts.get(topic, 0) == 0:
                problems.append(f"no blocks on {topic}")
        if row["isl_blocks"] != row["loadcell_blocks"]:
            problems.append(f"{row['isl_blocks']} ISL vs {row['loadcell_blocks']} load-cell blocks")
    row["check"] = "summary: " + "; ".join(problems) if problems else "summary ok"
    if sha256:
        try:
            row["sha256"] = sha256_file(p)
        except KneerigError as error:  # gone or replaced by a FIFO since it was read
            row["error"] = f"cannot hash: {error}"
        except OSError as error:
            row["error"] = f"cannot hash: {error.strerror or error}"
    if check:
        row.update(_full_check(p))
    return row


def session_columns(session: dict[str, Any] | None) -> dict[str, Any]:
    """The catalog columns a recording's ``session`` record gives (``source``, ``specimen_id``,
    ``specimen_sha256``, ``knee_side``, ``condition``, ``series``, ``flexion_deg``, ...): the one
    reading of a session record into a row, for the catalog and for a batch's report."""
    session = session or {}
    protocol = session.get("protocol") if isinstance(session.get("protocol"), dict) else {}
    series = protocol.get("series")
    return dict(
        source=session.get("source", "simulator" if session.get("simulated") else "kneerig")
        if session else None,
        flexion_angles_deg=_flexion_angles(session),
        specimen_id=session.get("specimen_id"), specimen_sha256=specimen_sha256(session),
        knee_side=session.get("knee_side"),
        condition=session.get("condition", protocol.get("condition")),
        series=",".join(map(str, series)) if isinstance(series, list) else None,
        flexion_deg=_float(session.get("flexion_deg")), date=session.get("date"),
        operator=session.get("operator"), simulated=session.get("simulated"),
        sample_rate_Hz=_float(session.get("sample_rate_Hz")),
        planned_duration_s=_float(protocol.get("duration_s")),
        n_events_planned=planned_event_count(protocol, session),
    )


def specimen_sha256(session: dict[str, Any] | None) -> str | None:
    """SHA-256 of what the session records about its specimen (the ``specimen`` record: ACL
    and cartilage as the lab measured them), canonical JSON; None when it records nothing. Two
    recordings with one ``specimen_id`` but different values are different specimens."""
    import hashlib

    spec = (session or {}).get("specimen")
    if not isinstance(spec, dict) or not spec:
        return None
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def catalog(paths: Iterable[str | os.PathLike[str]], *, sha256: bool = True,
            check: bool = False) -> list[dict[str, Any]]:
    """Rows of every recording under ``paths`` (:func:`find_recordings`)."""
    return [catalog_recording(p, sha256=sha256, check=check) for p in find_recordings(paths)]


def catalog_frame(rows: list[dict[str, Any]]) -> Any:
    """The rows as a pandas DataFrame with the columns :data:`COLUMNS`, typed for Parquet."""
    import pandas as pd

    frame = pd.DataFrame(rows, columns=list(COLUMNS))
    for name in ("size_bytes", "n_events", "n_events_planned", "isl_blocks", "loadcell_blocks",
                 "n_chunks"):
        frame[name] = frame[name].astype("Int64")
    for name in ("flexion_deg", "sample_rate_Hz", "duration_s", "planned_duration_s"):
        frame[name] = frame[name].astype("float64")
    frame["complete"] = frame["complete"].astype(bool)
    frame["simulated"] = frame["simulated"].astype("boolean")
    for name in ("path", "stem", "sha256", "source", "specimen_id", "specimen_sha256", "knee_side",
                 "condition",
                 "series", "flexion_angles_deg",
                 "date", "operator", "end_state", "check", "error"):
        frame[name] = frame[name].astype("string")
    return frame


def _float(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def _full_check(path: str) -> dict[str, Any]:
    from recordings.check import check_recording

    try:
        report = check_recording(path)
    except RecordingError as error:
        return {"check": f"error: {error}"}
    kinds = sorted({f.kind for f in report.findings if f.severity == "error"})
    warns = sorted({f.kind for f in report.findings if f.severity != "error"})
    verdict = (f"error: {', '.join(kinds)}" if kinds else f"warning: {', '.join(warns)}" if warns
               else "ok")
    # check's "complete" is the file's (footer, summary, session_end); the catalog's is the
    # session's: an aborted or failed session_end "ended early"
    early = any(f.kind == "session_not_completed" for f in report.findings)
    out: dict[str, Any] = {"check": verdict, "complete": bool(report.complete) and not early}
    if report.complete:
        out["end_state"] = "ended early" if early else "complete"
    return out
