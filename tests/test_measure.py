"""reduction.measure: what ``measure_recording`` measures and warns about, against the file itself
(the mcap library's reader and writer, kneerig's reader, the events' integer nanoseconds).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REC = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"


def test_truncation_warning_time_is_from_the_session_start(tmp_path):
    from recordings import recording_format as rf
    from recordings.reader import RecordingReader, read_header
    from reduction.measure import MeasureOptions, measure_recording

    cut = tmp_path / "cut.mcap"
    data = REC.read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    m = measure_recording(cut, options=MeasureOptions())
    found = [re.search(r"data end at t=([\d.]+) s", w) for w in m.warnings]
    found = [f for f in found if f]
    assert len(found) == 1, m.warnings
    reader = RecordingReader(cut)
    for _ in reader:
        pass
    end_ns = reader.report.topics[rf.TOPIC_ISL].end_t_ns
    start_ns = int(read_header(REC).session["start_ns"])
    assert float(found[0].group(1)) == pytest.approx((end_ns - start_ns) / 1e9, abs=0.05)


def test_ignored_event_warning_time_is_from_the_session_start(tmp_path):
    """One load_applied event rewritten with load_index -1 (mcap's own writer): its warning names
    the event's time as (t_ns - start_ns) / 1e9."""
    import dataclasses

    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from recordings import recording_format as rf
    from recordings.reader import read_header
    from reduction.measure import MeasureOptions, measure_recording

    bad = tmp_path / "bad_event.mcap"
    changed = None
    with open(REC, "rb") as f, open(bad, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start("kneerig", "")
        schemas = {sid: w.register_schema(x.name, x.encoding, x.data) for sid, x in summary.schemas.items()}
        chans = {cid: w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], dict(c.metadata))
                 for cid, c in summary.channels.items()}
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        for _, c, m in reader.iter_messages(log_time_order=False):
            data = m.data
            if c.topic == rf.TOPIC_EVENTS and changed is None:
                ev = rf.decode_event(data)
                if ev.kind == "load_applied" and ev.series == "acl_cut":
                    changed = ev
                    data = rf.encode_event(dataclasses.replace(ev, load_index=-1))
            w.add_message(chans[c.id], m.log_time, data, m.publish_time)
        w.finish()
    assert changed is not None
    m = measure_recording(bad, options=MeasureOptions())
    found = [re.search(r"load_applied event at t=([\d.]+) s has series='acl_cut', load_index=-1", w)
             for w in m.warnings]
    found = [x for x in found if x]
    assert len(found) == 1, m.warnings
    start_ns = int(read_header(REC).session["start_ns"])
    assert float(found[0].group(1)) == pytest.approx((changed.t_ns - start_ns) / 1e9, abs=5e-4)
    assert "" not in m.warnings

