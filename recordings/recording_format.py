"""The kneerig recording format, version 1: topics, schemas, and block encode/decode.

The records themselves (topics, metadata names, :class:`SampleBlock`, :class:`ProtocolEvent`) are
the shared vocabulary in :mod:`kneerig.records`, re-exported here; ``recordings/README.md``
documents the format for humans and ``recordings/kneerig_recording.proto`` is the schema source. This module builds the same
protobuf descriptor in code (no generated code, no protoc at install time).

Arrays
------
``volts``: shape ``(n_samples, n_channels)``, float64, volts; rows are samples in time order.
Times are integer nanoseconds since the Unix epoch; they are converted to seconds only by the
reader that hands arrays to the reduction.

Fast path
---------
:func:`encode_sample_block` / :func:`decode_sample_block` write and parse the wire bytes
directly (the packed ``volts`` field is one ``np.frombuffer``); they produce and accept exactly
what the standard protobuf runtime does (tests compare them with ``SampleBlock`` from
:func:`message_classes`).
"""

from __future__ import annotations

import struct
from functools import lru_cache
from typing import Any

import numpy as np

from kneerig.errors import DamagedRecordingError
from kneerig.records import (CHANNEL_DEVICE_KEY, CHANNEL_NAMES_KEY, CHANNEL_UNITS_KEY,  # noqa: F401
                             END_STATUSES, EVENT_KINDS, FORMAT_VERSION, METADATA_CALIBRATION,
                             METADATA_JSON_KEY, METADATA_SESSION, METADATA_SIMULATION_TRUTH,
                             SAMPLE_TOPICS, SERIES_NAMES, TOPIC_EVENTS, TOPIC_ISL, TOPIC_LOADCELL,
                             ProtocolEvent, SampleBlock, session_start_ns)

PROTO_PACKAGE = FORMAT_VERSION
PROTO_FILE_NAME = "kneerig_recording.proto"

SAMPLE_BLOCK_SCHEMA = f"{PROTO_PACKAGE}.SampleBlock"
PROTOCOL_EVENT_SCHEMA = f"{PROTO_PACKAGE}.ProtocolEvent"


# --------------------------------------------------------------------------------------------
# descriptors
# --------------------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def file_descriptor_set_bytes() -> bytes:
    """The serialized ``FileDescriptorSet`` embedded as MCAP schema data for both messages."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(_file_descriptor_proto())
    return fds.SerializeToString(deterministic=True)


def _file_descriptor_proto() -> Any:
    from google.protobuf import descriptor_pb2 as d

    F = d.FieldDescriptorProto
    fdp = d.FileDescriptorProto(name=PROTO_FILE_NAME, package=PROTO_PACKAGE, syntax="proto3")

    def add(msg: Any, name: str, number: int, ftype: int, repeated: bool = False) -> None:
        label = F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL
        msg.field.add(name=name, number=number, type=ftype, label=label, json_name=_camel(name))

    sb = fdp.message_type.add(name="SampleBlock")
    add(sb, "sequence", 1, F.TYPE_UINT64)
    add(sb, "t0_ns", 2, F.TYPE_SFIXED64)
    add(sb, "period_ns", 3, F.TYPE_SFIXED64)
    add(sb, "n_channels", 4, F.TYPE_UINT32)
    add(sb, "n_samples", 5, F.TYPE_UINT32)
    add(sb, "volts", 6, F.TYPE_DOUBLE, repeated=True)

    ev = fdp.message_type.add(name="ProtocolEvent")
    add(ev, "t_ns", 1, F.TYPE_SFIXED64)
    add(ev, "kind", 2, F.TYPE_STRING)
    add(ev, "series", 3, F.TYPE_STRING)
    add(ev, "load_index", 4, F.TYPE_SINT32)
    add(ev, "repeat", 5, F.TYPE_SINT32)
    add(ev, "nominal_wrench", 6, F.TYPE_DOUBLE, repeated=True)
    add(ev, "status", 7, F.TYPE_STRING)
    add(ev, "reason", 8, F.TYPE_STRING)
    return fdp


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part.capitalize() for part in rest)


@lru_cache(maxsize=1)
def message_classes() -> tuple[type, type]:
    """The standard protobuf classes ``(SampleBlock, ProtocolEvent)`` built from the descriptor."""
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor_proto())
    sample_block = message_factory.GetMessageClass(pool.FindMessageTypeByName(SAMPLE_BLOCK_SCHEMA))
    event = message_factory.GetMessageClass(pool.FindMessageTypeByName(PROTOCOL_EVENT_SCHEMA))
    return sample_block, event


# --------------------------------------------------------------------------------------------
# wire encoding (fast path, byte-identical to the protobuf runtime's serialization)
# --------------------------------------------------------------------------------------------
_WT_VARINT, _WT_I64, _WT_LEN, _WT_I32 = 0, 1, 2, 5


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _read_varint(data: bytes | memoryview, pos: int) -> tuple[int, int]:
    result = 0
    shift = 0
    end = len(data)
    while True:
        if pos >= end:
            raise DamagedRecordingError("sample block ends inside a varint")
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise DamagedRecordingError("sample block has a varint longer than 10 bytes")


def encode_sample_block(*, sequence: int, t0_ns: int, period_ns: int, volts: np.ndarray) -> bytes:
    """Serialize one block; ``volts`` shape ``(n_samples, n_channels)``.

    Output equals ``SampleBlock(...).SerializeToString()`` of the standard runtime (proto3 omits
    fields at their default value, so zeros are not written).
    """
    head, samples = encode_sample_block_parts(sequence=sequence, t0_ns=t0_ns, period_ns=period_ns,
                                              volts=volts)
    return head + samples


def encode_sample_block_parts(*, sequence: int, t0_ns: int, period_ns: int,
                              volts: np.ndarray) -> tuple[bytes, memoryview]:
    """:func:`encode_sample_block` in two parts whose concatenation is the block: the fields
    up to the ``volts`` length prefix, and the samples' bytes (a view of ``volts`` when it is
    C-contiguous little-endian float64: not copied)."""
    arr = np.ascontiguousarray(volts, dtype="<f8")
    if arr.ndim != 2:
        raise ValueError(f"volts must be 2-D (n_samples, n_channels), got shape {arr.shape}")
    n_samples, n_channels = arr.shape
    parts: list[bytes] = []
    if sequence:
        parts.append(b"\x08" + _varint(sequence))
    if t0_ns:
        parts.append(b"\x11" + struct.pack("<q", t0_ns))
    if period_ns:
        parts.append(b"\x19" + struct.pack("<q", period_ns))
    if n_channels:
        parts.append(b"\x20" + _varint(n_channels))
    if n_samples:
        parts.append(b"\x28" + _varint(n_samples))
    if arr.size:
        parts.append(b"\x32" + _varint(arr.nbytes))
        return b"".join(parts), memoryview(arr).cast("B")
    return b"".join(parts), memoryview(b"")


def decode_sample_block(data: bytes | memoryview) -> SampleBlock:
    """Parse one serialized ``SampleBlock`` without the protobuf runtime.

    Accepts any valid encoding (fields in any order, unknown fields skipped, ``volts`` packed
    or not). A block without samples or channels is never written, so it counts as damaged.
    Raises :class:`DamagedRecordingError` on bytes that are not a valid block.
    """
    buf = memoryview(data).cast("B") if not isinstance(data, bytes) else data
    block = _decode_canonical(buf)
    return block if block is not None else _decode_any(buf)


_I64_AT = struct.Struct("<q").unpack_from


def _varint_within(buf: bytes | memoryview, pos: int, end: int, max_bytes: int
                   ) -> tuple[int, int] | None:
    """The varint at ``pos`` and the position after it, if it ends within ``max_bytes`` bytes
    and before ``end``; else None (:func:`_decode_canonical`'s never-raising reader)."""
    value = shift = 0
    stop = min(pos + max_bytes, end)
    while pos < stop:
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7
    return None


def _decode_canonical(buf: bytes | memoryview) -> SampleBlock | None:
    """The block in the layout :func:`encode_sample_block` writes (every kneerig recording),
    parsed field by field in that order; None on anything else (then :func:`_decode_any`
    parses, or rejects, the bytes: this path never raises and never decides what is damaged).

    Accepted only when the general parser reads exactly these fields in this order, with
    nothing after the packed ``volts`` and the checks it makes passed, so both give the
    same block (``tests/test_decode_canonical.py`` compares them on mutated bytes)."""
    end = len(buf)
    if end < 22:  # period (9) + channels (2) + samples (2) + volts key, length, one value
        return None
    pos = sequence = 0
    if buf[0] == 0x08:  # sequence, omitted when 0
        got = _varint_within(buf, 1, end, 10)
        if got is None:
            return None
        sequence, pos = got
        sequence &= 0xFFFFFFFFFFFFFFFF
    t0 = 0
    if pos + 9 <= end and buf[pos] == 0x11:  # t0_ns, omitted when 0
        t0 = _I64_AT(buf, pos + 1)[0]
        pos += 9
    if pos + 13 > end or buf[pos] != 0x19 or buf[pos + 9] != 0x20:
        return None
    period = _I64_AT(buf, pos + 1)[0]
    n_channels = buf[pos + 10]
    if period <= 0 or not 0 < n_channels < 0x80 or buf[pos + 11] != 0x28:
        return None
    got = _varint_within(buf, pos + 12, end, 4)  # n_samples: < 2**28
    if got is None:
        return None
    n_samples, pos = got
    if n_samples == 0 or pos + 2 > end or buf[pos] != 0x32:
        return None
    got = _varint_within(buf, pos + 1, end, 5)  # the packed volts' byte count: < 2**35
    if got is None:
        return None
    length, pos = got
    if pos + length != end or length != 8 * n_samples * n_channels:
        return None
    values = np.frombuffer(buf, dtype="<f8", count=length // 8, offset=pos)
    return SampleBlock(sequence=sequence, t0_ns=t0, period_ns=period,
                       volts=values.reshape(n_samples, n_channels))


def _decode_any(buf: bytes | memoryview) -> SampleBlock:
    """:func:`decode_sample_block` of any encoding (the general parser)."""
    pos = 0
    end = len(buf)
    sequence = t0 = period = 0
    n_channels = n_samples = 0
    pieces: list[np.ndarray] = []
    while pos < end:
        key_at = pos
        key, pos = _read_varint(buf, pos)
        if key > 0xFFFFFFFF or pos - key_at > 5:  # as the runtime: a key is a 32-bit varint
            raise DamagedRecordingError("sample block has a field key longer than 32 bits")
        field, wire = key >> 3, key & 7
        if field == 0:
            raise DamagedRecordingError("sample block has field number 0")
        if wire == _WT_VARINT:
            value, pos = _read_varint(buf, pos)
            if field == 1:
                sequence = value & 0xFFFFFFFFFFFFFFFF  # uint64, as the runtime truncates
            elif field == 4:
                n_channels = value & 0xFFFFFFFF
            elif field == 5:
                n_samples = value & 0xFFFFFFFF
        elif wire == _WT_I64:
            if pos + 8 > end:
                raise DamagedRecordingError("sample block ends inside a 64-bit field")
            if field == 2:
                (t0,) = struct.unpack_from("<q", buf, pos)
            elif field == 3:
                (period,) = struct.unpack_from("<q", buf, pos)
            elif field == 6:
                pieces.append(np.frombuffer(buf, dtype="<f8", count=1, offset=pos))
            pos += 8
        elif wire == _WT_LEN:
            length, pos = _read_varint(buf, pos)
            if pos + length > end:
                raise DamagedRecordingError(
                    f"sample block field {field} claims {length} bytes, {end - pos} remain"
                )
            if field == 6:
                if length % 8:
                    raise DamagedRecordingError(f"packed volts length {length} is not a multiple of 8")
                pieces.append(np.frombuffer(buf, dtype="<f8", count=length // 8, offset=pos))
            pos += length
        elif wire == _WT_I32:
            pos += 4
            if pos > end:
                raise DamagedRecordingError("sample block ends inside a 32-bit field")
        else:
            raise DamagedRecordingError(f"sample block has invalid wire type {wire} (field {field})")
    values = pieces[0] if len(pieces) == 1 else (np.concatenate(pieces) if pieces else np.empty(0))
    if n_channels == 0 or n_samples == 0 or values.size != n_channels * n_samples:
        raise DamagedRecordingError(
            f"sample block holds {values.size} values, header says {n_samples} x {n_channels}"
        )
    if period <= 0:
        raise DamagedRecordingError(f"sample block period_ns {period} is not positive")
    return SampleBlock(
        sequence=sequence, t0_ns=t0, period_ns=period, volts=values.reshape(n_samples, n_channels)
    )


def encode_event(event: ProtocolEvent) -> bytes:
    """Serialize a :class:`ProtocolEvent` with the standard runtime (events are rare)."""
    _, cls = message_classes()
    msg = cls(
        t_ns=event.t_ns,
        kind=event.kind,
        series=event.series,
        load_index=event.load_index,
        repeat=event.repeat,
        nominal_wrench=list(event.nominal_wrench),
        status=event.status,
        reason=event.reason,
    )
    return msg.SerializeToString(deterministic=True)


def decode_event(data: bytes) -> ProtocolEvent:
    """Parse a serialized ``ProtocolEvent``; :class:`DamagedRecordingError` on bad bytes."""
    from google.protobuf.message import DecodeError

    _, cls = message_classes()
    msg = cls()
    try:
        msg.ParseFromString(bytes(data))
        return ProtocolEvent(
            t_ns=msg.t_ns,
            kind=msg.kind,
            series=msg.series,
            load_index=msg.load_index,
            repeat=msg.repeat,
            nominal_wrench=tuple(msg.nominal_wrench),
            status=msg.status,
            reason=msg.reason,
        )
    except (DecodeError, ValueError) as error:
        raise DamagedRecordingError(f"protocol event cannot be decoded: {error}") from None




__all__ = [
    "session_start_ns",
    "FORMAT_VERSION",
    "SAMPLE_BLOCK_SCHEMA",
    "PROTOCOL_EVENT_SCHEMA",
    "TOPIC_ISL",
    "TOPIC_LOADCELL",
    "TOPIC_EVENTS",
    "SAMPLE_TOPICS",
    "METADATA_SESSION",
    "METADATA_CALIBRATION",
    "METADATA_SIMULATION_TRUTH",
    "METADATA_JSON_KEY",
    "CHANNEL_NAMES_KEY",
    "CHANNEL_UNITS_KEY",
    "CHANNEL_DEVICE_KEY",
    "EVENT_KINDS",
    "SERIES_NAMES",
    "END_STATUSES",
    "SampleBlock",
    "ProtocolEvent",
    "file_descriptor_set_bytes",
    "message_classes",
    "encode_sample_block",
    "encode_sample_block_parts",
    "decode_sample_block",
    "encode_event",
    "decode_event",
]
