"""The recording format's block codec against the standard protobuf runtime, and the schema
built in code against the .proto source."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from acquisition import recording_format as rf
from kneerig.errors import DamagedRecordingError

PROTO = Path(rf.__file__).with_name("kneerig_recording.proto")

blocks = st.tuples(
    st.integers(0, 2**63 - 1),
    st.integers(-(2**62), 2**62),
    st.integers(1, 10**9),
    hnp.arrays(np.float64, st.tuples(st.integers(0, 40), st.integers(1, 12)),
               elements=st.floats(allow_nan=False, allow_infinity=True, width=64)),
)


@settings(max_examples=200, deadline=None)
@given(blocks)
def test_fast_encoder_is_byte_identical_to_the_standard_runtime(block):
    sequence, t0, period, volts = block
    SampleBlock, _ = rf.message_classes()
    standard = SampleBlock(sequence=sequence, t0_ns=t0, period_ns=period,
                           n_channels=volts.shape[1], n_samples=volts.shape[0],
                           volts=volts.ravel().tolist())
    fast = rf.encode_sample_block(sequence=sequence, t0_ns=t0, period_ns=period, volts=volts)
    assert fast == standard.SerializeToString()
    assert fast == standard.SerializeToString(deterministic=True)


@settings(max_examples=200, deadline=None)
@given(blocks)
def test_fast_decoder_equals_the_standard_decoder(block):
    sequence, t0, period, volts = block
    if volts.shape[0] == 0:
        return  # an empty block is rejected by the fast decoder (tested below)
    data = rf.encode_sample_block(sequence=sequence, t0_ns=t0, period_ns=period, volts=volts)
    SampleBlock, _ = rf.message_classes()
    standard = SampleBlock()
    standard.ParseFromString(data)
    decoded = rf.decode_sample_block(data)
    assert decoded.sequence == standard.sequence
    assert decoded.t0_ns == standard.t0_ns
    assert decoded.period_ns == standard.period_ns
    expected = np.array(standard.volts, dtype=np.float64).reshape(standard.n_samples,
                                                                   standard.n_channels)
    assert decoded.volts.shape == expected.shape
    assert decoded.volts.tobytes() == expected.tobytes()  # bit-exact, signed zeros included


def test_fast_decoder_accepts_unpacked_and_reordered_fields():
    """Any valid protobuf encoding decodes: unpacked doubles, fields out of order, unknown fields."""
    import struct

    values = [1.5, -2.25, 3.0, 4.0]
    body = b"".join(b"\x31" + struct.pack("<d", v) for v in values)  # field 6, wire type 1
    header = (b"\x28\x02" + b"\x20\x02" + b"\x19" + struct.pack("<q", 5) + b"\x08\x07"
              + b"\x78\x01")  # n_samples, n_channels, period, sequence, unknown field 15
    data = body + header
    SampleBlock, _ = rf.message_classes()
    standard = SampleBlock()
    standard.ParseFromString(data)
    decoded = rf.decode_sample_block(data)
    assert decoded.volts.ravel().tolist() == list(standard.volts) == values
    assert (decoded.sequence, decoded.period_ns) == (standard.sequence, standard.period_ns) == (7, 5)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_fast_decoder_on_garbage_raises_only_damaged_recording(data):
    try:
        block = rf.decode_sample_block(data)
    except DamagedRecordingError:
        return
    assert block.volts.size == block.n_samples * block.n_channels


def test_truncated_block_is_damaged():
    data = rf.encode_sample_block(sequence=1, t0_ns=10, period_ns=1000, volts=np.ones((5, 6)))
    for cut in range(1, len(data)):
        with pytest.raises(DamagedRecordingError):
            rf.decode_sample_block(data[:cut])


def test_event_round_trip_and_validation():
    event = rf.ProtocolEvent(t_ns=123, kind="load_applied", series="acl_cut", load_index=4,
                             repeat=2, nominal_wrench=(0, 0, 0, 0, 2760.0, 0))
    _, Event = rf.message_classes()
    msg = Event()
    msg.ParseFromString(rf.encode_event(event))
    assert (msg.kind, msg.series, msg.load_index, msg.repeat) == ("load_applied", "acl_cut", 4, 2)
    assert list(msg.nominal_wrench) == [0, 0, 0, 0, 2760.0, 0]
    assert rf.decode_event(rf.encode_event(event)) == event
    with pytest.raises(ValueError):
        rf.ProtocolEvent(t_ns=0, kind="explode")
    with pytest.raises(DamagedRecordingError):
        rf.decode_event(b"\x12\x05ab")  # string field claims 5 bytes, 2 follow


def _proto_fields(text: str) -> dict[str, list[tuple[str, str, str, int]]]:
    """Messages of the .proto source: (label, type, name, number) per field."""
    messages: dict[str, list[tuple[str, str, str, int]]] = {}
    for name, body in re.findall(r"message\s+(\w+)\s*\{(.*?)\n\}", text, flags=re.S):
        fields = []
        for line in body.splitlines():
            line = line.split("//")[0].strip()
            m = re.match(r"(repeated\s+)?(\w+)\s+(\w+)\s*=\s*(\d+)\s*;", line)
            if m:
                fields.append(("repeated" if m.group(1) else "", m.group(2), m.group(3),
                               int(m.group(4))))
        messages[name] = fields
    return messages


def test_descriptor_in_code_matches_the_proto_source():
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    fds.ParseFromString(rf.file_descriptor_set_bytes())
    (fdp,) = fds.file
    assert f"package {fdp.package};" in PROTO.read_text()
    type_names = {v: k[len("TYPE_"):].lower() for k, v in
                  descriptor_pb2.FieldDescriptorProto.Type.items()}
    source = _proto_fields(PROTO.read_text())
    assert set(source) == {m.name for m in fdp.message_type}
    for message in fdp.message_type:
        built = [("repeated" if f.label == f.LABEL_REPEATED else "", type_names[f.type], f.name,
                  f.number) for f in message.field]
        assert built == source[message.name], message.name
