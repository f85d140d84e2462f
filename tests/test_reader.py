"""recordings.reader, as every command uses it: one reading of a recording, CRC-checked by
default, resuming after damage, the same everywhere.

In-process ``identify``/``info``/``check`` on the 100 Hz reference recording (~2.6 MB) only.
Independent references: ``identify`` on the undamaged file, and ``identify`` on ``recover``'s
rewrite of a damaged file (a different reading path: the recovered file has no damage left).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from kneerig.testing import run

REFERENCE = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"

FLIP_BYTE, FLIP_BIT = 1784129, 0x04  # without CRC checks this flip changes K_knee[fz,uz] silently
RANGE = re.compile(r"damaged data skipped at t=(-?\d+\.\d+)\.\.(-?\d+\.\d+) s")


def identify(path: Path, *options: str) -> tuple[int, dict | None, str]:
    code, out, err = run("identify", str(path), "--json", *options)
    return code, (json.loads(out) if code == 0 else None), err


def flipped(tmp: Path, data: bytes, byte: int, bit: int, name: str = "flip.mcap") -> Path:
    buf = bytearray(data)
    buf[byte] ^= bit
    path = tmp / name
    path.write_bytes(bytes(buf))
    return path


@pytest.fixture(scope="module")
def ref_bytes() -> bytes:
    return REFERENCE.read_bytes()


@pytest.fixture(scope="module")
def undamaged() -> dict:
    code, doc, err = identify(REFERENCE)
    assert code == 0, err
    return doc


@pytest.fixture(scope="module")
def issue_flip(tmp_path_factory, ref_bytes) -> Path:
    return flipped(tmp_path_factory.mktemp("flip"), ref_bytes, FLIP_BYTE, FLIP_BIT)


@pytest.fixture(scope="module")
def issue_flip_identified(issue_flip) -> tuple[int, str, str]:
    """``identify --json`` on the issue's flip, run once for this module's four tests that read
    it (exit code, stdout text, stderr): each test parses its own copy of the document."""
    return run("identify", str(issue_flip), "--json")


def parsed(identified: tuple[int, str, str]) -> tuple[int, dict | None, str]:
    code, out, err = identified
    return code, (json.loads(out) if code == 0 else None), err


def test_issue_flip_is_caught_and_named(issue_flip, issue_flip_identified, undamaged):
    code, doc, err = parsed(issue_flip_identified)
    assert code == 0, err
    # the flipped chunk (t = 1170.0 .. 1172.0 s, inside an ACL-cut fz read window) is skipped
    # and named: K is not the undamaged K, so the warning must say why
    K, K0 = np.array(doc["K_knee"]), np.array(undamaged["K_knee"])
    assert not np.array_equal(K, K0)
    hits = [RANGE.search(w) for w in doc["warnings"]]
    ranges = [(float(m[1]), float(m[2])) for m in hits if m]
    assert ranges == [(1170.0, 1172.0)], doc["warnings"]
    assert any("acl_cut fz repeat 1" in w and "1170.000..1172.000" in w for w in doc["warnings"])
    # without CRC checks the flip is read as data (the issue's silent change), for contrast
    code, out, _ = run("identify", str(issue_flip), "--json", "--no-validate-crcs")
    assert code == 0 and abs(json.loads(out)["K_knee"][2][2] - 52.562) < 1e-3


def test_info_check_identify_agree_damaged(issue_flip, issue_flip_identified):
    from reduction.measure import MeasureOptions, measure_recording

    code, out, _ = run("info", str(issue_flip), "--json")
    assert code == 0 and json.loads(out)["status"] == "damaged"
    code, out, _ = run("info", str(issue_flip))
    assert "INCOMPLETE (damaged)" in out and "t=1170.000..1171.500 s" in out
    code, out, _ = run("check", str(issue_flip), "--json")
    assert code == 1 and json.loads(out)["status"] == "damaged"
    assert measure_recording(issue_flip, options=MeasureOptions()).report.status == "damaged"
    code, doc, _ = parsed(issue_flip_identified)
    assert code == 0 and doc["provenance"]["recording_status"] == "damaged"
    code, out, _ = run("info", str(REFERENCE), "--json")
    assert json.loads(out)["status"] == "complete"


def test_identify_reads_past_damage_as_recover_does(issue_flip, issue_flip_identified, tmp_path):
    from recordings.recover import recover_file

    fixed = tmp_path / "fixed.mcap"
    result = recover_file(issue_flip, fixed)
    assert result.exit_code == 3  # the damaged chunk is lost
    code, doc, err = parsed(issue_flip_identified)
    code_r, doc_r, err_r = identify(fixed)
    assert code == code_r == 0, (err, err_r)
    np.testing.assert_array_equal(np.array(doc["K_knee"]), np.array(doc_r["K_knee"]))
    assert not any("truncated" in w or "session_end" in w for w in doc["warnings"])
    # everything after the damage was read: the last repeat of the last load counts
    rows = [r for r in doc["segments"] if r["series"] == "acl_cut" and r["load"] == "mz"]
    assert rows and all(r["usable"] for r in rows)


def _foreign_mcap(path: Path) -> Path:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        sid = w.register_schema("Odom", "jsonschema", b"{}")
        cid = w.register_channel("/robot/odom", "json", sid)
        for i in range(5):
            w.add_message(cid, log_time=i * 1000, data=b'{"x": 1}', publish_time=i * 1000)
        w.finish()
    return path


def test_not_a_kneerig_recording_everywhere(tmp_path):
    from recordings.reader import read_header
    from kneerig.errors import RecordingError

    path = _foreign_mcap(tmp_path / "odom.mcap")
    for cmd in ("info", "identify", "check"):
        code, out, err = run(cmd, str(path))
        assert code == 2 and "not a kneerig recording" in err and "/robot/odom" in err, (cmd, err)
        assert len(err.strip().splitlines()) == 1 and not out
    # the same file cut off before its end is "cut off", not "not kneerig" (it may be ours)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-40])
    code, out, _ = run("info", str(cut), "--json")
    assert code == 0 and json.loads(out)["status"] == "cut_off"
    with pytest.raises(RecordingError, match="not a kneerig recording"):
        read_header(path)  # what replay reads first


def _gap_file(src: Path, dst: Path, drop: set[int]) -> Path:
    """Rewrite ``src`` (mcap's reader and writer) without the blocks whose sequence is in ``drop``."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from recordings import recording_format as rf

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        w = Writer(f_out, compression=CompressionType.ZSTD)
        w.start(profile="kneerig", library="test")
        for rec in reader.iter_metadata():
            w.add_metadata(rec.name, dict(rec.metadata))
        ids: dict[int, int] = {}
        schemas: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in ids:
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                     schemas[schema.id], dict(channel.metadata))
            if channel.topic in rf.SAMPLE_TOPICS and msg.sequence in drop:
                continue
            w.add_message(ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def gap_corpus(tmp_path_factory, ref_bytes, issue_flip) -> list[Path]:
    tmp = tmp_path_factory.mktemp("corpus")
    gap = _gap_file(REFERENCE, tmp / "gap.mcap", {2341})  # inside the ACL-cut fz window
    two = _gap_file(REFERENCE, tmp / "gaps.mcap", {400, 2341, 3000})
    garbage = bytearray(ref_bytes)
    garbage[1781476:1781476 + 64] = b"\xee" * 64  # a chunk's record header: resynchronize
    g = tmp / "garbage.mcap"
    g.write_bytes(bytes(garbage))
    return [gap, two, g, issue_flip]


def test_warnings_unique_on_gap_and_damage_corpus(gap_corpus, issue_flip, issue_flip_identified):
    for path in gap_corpus:
        # the issue's flip: the module's one run of the same command (identify FILE --json)
        code, doc, err = parsed(issue_flip_identified) if path == issue_flip else identify(path)
        if code != 0:
            assert code == 2 and len(err.strip().splitlines()) == 1, err
            continue
        assert len(doc["warnings"]) == len(set(doc["warnings"])), (path.name, doc["warnings"])
        assert any("unsound data excluded" in w for w in doc["warnings"]), path.name


def test_regression_soundness_measures_once(gap_corpus, monkeypatch):
    """exclude_unsound measures each series once: its warnings are not appended twice."""
    import reduction.measure as measure
    from reduction.measure import MeasureOptions, measure_recording
    from reduction.soundness import exclude_unsound

    calls: list[str] = []
    real = measure._measure_series

    def counting(name, *a, **k):
        calls.append(name)
        return real(name, *a, **k)

    monkeypatch.setattr(measure, "_measure_series", counting)
    opts = MeasureOptions()
    m = measure_recording(gap_corpus[0], options=opts)
    assert sorted(calls) == ["acl_cut", "intact"]  # each series measured once
    assert any(s.kind == "gap" for s in m.unsound_spans) and m.exclusions
    before = list(m.warnings)
    n_rep = {k: v.n_repeats.copy() for k, v in m.series.items()}
    exclude_unsound(m, options=opts)
    exclude_unsound(m, options=opts)
    assert m.warnings == before and sorted(calls) == ["acl_cut", "intact"]
    assert all(np.array_equal(n_rep[k], v.n_repeats) for k, v in m.series.items())
    assert len(before) == len(set(before))
    excluded = [ex.segment for ex in m.exclusions]
    assert all(not s.usable for s in excluded)
    assert all(s not in m.series["acl_cut"].segments for s in excluded)


SMALL_SIM = ("--rate", "20", "--settle-s", "1", "--baseline-s", "1", "--hold-s", "3",
             "--recovery-s", "1", "--repeats", "2", "--seed", "5")
SMALL_IDENTIFY = ("--window-s", "1", "2.5", "--baseline-s", "1")


def test_random_single_bit_flips_never_change_K_silently(tmp_path):
    """25 random flips anywhere in a small recording (91 kB, both series, 20 Hz: identify in
    30 ms; the reference's 2.6 MB took 0.25 s each). ``bench/bitflips.py --n 200`` tallies the
    reference recording itself."""
    from bench.bitflips import classify_flip

    src = tmp_path / "small.mcap"
    code, _out, err = run("simulate", "--out", str(src), *SMALL_SIM)
    assert code == 0, err
    code, doc, err = identify(src, *SMALL_IDENTIFY)
    assert code == 0, err
    K0 = np.array(doc["K_knee"])
    data = src.read_bytes()
    rng = np.random.default_rng(20260915)
    seen = {}
    for i in range(25):
        byte = int(rng.integers(0, len(data)))
        bit = 1 << int(rng.integers(0, 8))
        path = flipped(tmp_path, data, byte, bit, name=f"f{i}.mcap")
        outcome = classify_flip(path, K0, SMALL_IDENTIFY)
        assert outcome not in ("silent", "crash"), (byte, bit, outcome)
        seen[outcome] = seen.get(outcome, 0) + 1
        path.unlink()
    assert sum(seen.values()) == 25
    assert seen.get("warned", 0) + seen.get("exit2", 0) > 0, seen  # some flips did damage


def _records(data: bytes, opcode: int) -> list[tuple[int, int]]:
    """(offset, length) of the top-level records with ``opcode`` (plain struct walk, MCAP spec)."""
    import struct

    out, p = [], 8
    while p < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, p)
        if op == opcode:
            out.append((p, length))
        if op == 0x02:
            break
        p += 9 + length
    return out


def test_flips_outside_the_chunks(ref_bytes, undamaged, tmp_path):
    """Bits no chunk CRC covers: a metadata record is refused (exit 2), an index is harmless."""
    calibration = _records(ref_bytes, 0x0C)[1]  # session, calibration, simulation_truth
    path = flipped(tmp_path, ref_bytes, calibration[0] + 9 + 40, 0x10, name="meta.mcap")
    code, _, err = identify(path)
    assert code == 2 and "data section CRC mismatch" in err and len(err.strip().splitlines()) == 1
    index = _records(ref_bytes, 0x07)[2]
    path = flipped(tmp_path, ref_bytes, index[0] + 9 + 8, 0x10, name="index.mcap")
    code, doc, err = identify(path)
    assert code == 0 and doc["K_knee"] == undamaged["K_knee"], err
    assert any("index/summary is damaged" in w for w in doc["warnings"])


def test_damage_policies(issue_flip):
    from recordings.reader import RecordingReader
    from kneerig.errors import DamagedRecordingError

    def blocks(reader):
        return sum(1 for item in reader if isinstance(item, tuple))

    skip, stop = RecordingReader(issue_flip), RecordingReader(issue_flip, damage="stop")
    n_skip, n_stop = blocks(skip), blocks(stop)
    ref = RecordingReader(REFERENCE)
    assert blocks(ref) - n_skip == 8  # the damaged chunk's 4 + 4 blocks, nothing else
    assert stop.walk.stopped and 0 < n_stop < n_skip and stop.report.status == "damaged"
    assert skip.report.session_end is not None and skip.report.status == "damaged"
    with pytest.raises(DamagedRecordingError, match="CRC mismatch"):
        blocks(RecordingReader(issue_flip, strict=True))


def test_read_header_checks_only_what_it_reads(monkeypatch, tmp_path, ref_bytes):
    """A header read (session, calibration, channels: the file's first records) checks the
    chunks it reads by their own CRCs instead of one CRC over the whole data section, so its
    cost does not grow with the recording; a damaged first chunk is still caught (skipped, the
    channels taken from the next one) and the same header comes back."""
    import zlib

    from mcap.reader import make_reader

    from recordings.reader import read_header

    crc_bytes: list[int] = []
    real = zlib.crc32

    def counting(data, *start):
        crc_bytes.append(len(memoryview(data).cast("B")))
        return real(data, *start)

    monkeypatch.setattr(zlib, "crc32", counting)
    header = read_header(REFERENCE)
    monkeypatch.setattr(zlib, "crc32", real)
    assert 0 < sum(crc_bytes) < len(ref_bytes) / 4, (sum(crc_bytes), len(ref_bytes))
    # the header is the file's, as the mcap library reads it
    with open(REFERENCE, "rb") as f:
        records = {m.name: json.loads(m.metadata["json"]) for m in make_reader(f).iter_metadata()}
    assert header.session == records["session"] and header.calibration == records["calibration"]
    # a bit flipped in the first chunk's compressed bytes: the same header, read past it
    with open(REFERENCE, "rb") as f:
        first_chunk = next(i for i in make_reader(f).get_summary().chunk_indexes)
    at = first_chunk.chunk_start_offset + first_chunk.chunk_length - 100
    damaged = flipped(tmp_path, ref_bytes, at, 4)
    again = read_header(damaged)
    assert (again.session, again.calibration, sorted(again.channels)) == (
        header.session, header.calibration, sorted(header.channels))


def test_a_damaged_calibration_record_is_named_by_the_commands_that_read_the_header(tmp_path, ref_bytes):
    """A bit flipped inside the calibration record's JSON (outside the chunks, so no chunk CRC
    covers it): replay, which reads the header first, says that record is not JSON, in one
    line with exit 2, instead of calling it missing."""
    start = ref_bytes.index(b'"kneerig.calibration.v1"')
    comma = ref_bytes.index(b",", start + 200)  # a delimiter inside the document
    damaged = flipped(tmp_path, ref_bytes, comma, 0x01)  # "," -> "-"
    code, _out, err = run("replay", str(damaged), "--save", str(tmp_path / "r.rrd"))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert "'calibration'" in lines[0] and "is not JSON" in lines[0], lines[0]
    assert not (tmp_path / "r.rrd").exists()
