"""Fault injection on a finished recording: truncation, flipped bytes, damaged summary, missing
footer, saturation and gaps, and bad options/files for every command.

Expected counts come from the mcap library's own view of the original file (its chunk indexes,
``breakup_chunk`` and the protobuf runtime's ``SampleBlock``), not from kneerig's walker.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest

from recordings import recording_format as rf
from recordings.check import check_recording
from recordings.reader import RecordingReader, read_header
from recordings.recover import NothingRecoverableError, recover_file
from bench.common import IDENTIFY, SHORT, ChunkInfo, chunk_table
from kneerig.testing import run
from tests.helpers import one_line_error, samples_of, write_modified


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rel") / "small.mcap"
    assert run("simulate", "--out", str(path), *SHORT).returncode == 0
    return path


@pytest.fixture(scope="module")
def table(rec) -> list[ChunkInfo]:
    t = chunk_table(rec)
    assert len(t) > 20 and sum(c.samples[rf.TOPIC_ISL] for c in t) > 0
    return t


# --------------------------------------------------------------------------------------------
# truncation
# --------------------------------------------------------------------------------------------
def expected_before(table: list[ChunkInfo], cut: int) -> dict[str, int]:
    return {t: sum(c.samples[t] for c in table if c.end <= cut) for t in rf.SAMPLE_TOPICS}


def inside_chunk(table: list[ChunkInfo], cut: int) -> bool:
    return any(c.start < cut < c.end for c in table)


def test_truncation_at_every_chunk_boundary_and_random_offsets(rec, table, tmp_path):
    data = rec.read_bytes()
    rng = random.Random(6)
    cuts = sorted({c.start for c in table} | {c.end for c in table}
                  | {rng.randrange(table[0].start, len(data)) for _ in range(25)})
    total = {t: sum(c.samples[t] for c in table) for t in rf.SAMPLE_TOPICS}
    orig = samples_of(rec)  # the original's samples: read once, compared after every cut
    for k, cut in enumerate(cuts):
        cut_file = tmp_path / f"cut{k}.mcap"
        cut_file.write_bytes(data[:cut])
        out = tmp_path / f"fixed{k}.mcap"
        res = recover_file(cut_file, out)
        want = expected_before(table, cut)
        if cut >= table[-1].end:
            want = total
        got = {t: res.topics.get(t).samples if t in res.topics else 0 for t in rf.SAMPLE_TOPICS}
        assert got == want, (cut, got, want)
        assert res.exit_code == (3 if inside_chunk(table, cut) else 0), (cut, res.lines())
        # the output is a complete, indexed, CRC-valid file holding exactly those samples (one
        # reading of it: the counts, the report and the volts ``samples_of`` would read again)
        r = RecordingReader(out, validate_crcs=True)
        n = {t: 0 for t in rf.SAMPLE_TOPICS}
        volts: dict[str, list] = {t: [] for t in rf.SAMPLE_TOPICS}
        for item in r:
            if isinstance(item, tuple):
                n[item[0]] += item[1].n_samples
                volts[item[0]].append(item[1].volts)
        assert n == want and r.report.has_footer and r.report.has_summary and r.report.problem is None
        assert (r.report.session_end is None) == (cut < table[-1].end)  # never invented
        if r.report.session_end is None:
            assert "session was cut off" in "\n".join(res.lines())
        # the samples are the original's first samples, bit for bit
        for t in rf.SAMPLE_TOPICS:
            mine = np.concatenate(volts[t]) if volts[t] else np.empty((0, 6))
            assert len(mine) == n[t]
            np.testing.assert_array_equal(mine, orig[t][: len(mine)])


def test_identify_on_truncated_file_reports_what_is_missing(rec, table, tmp_path):
    data = rec.read_bytes()
    for frac in (0.3, 0.6, 0.8):
        cut = table[int(frac * len(table))].start + 100
        f = tmp_path / f"t{frac}.mcap"
        f.write_bytes(data[:cut])
        code, out, err = run("identify", str(f), *IDENTIFY, "--json")
        if code == 0:
            doc = json.loads(out)
            assert any("truncated" in w for w in doc["warnings"]), doc["warnings"]
            assert doc["provenance"]["recording_truncated"] is True
        else:
            assert code == 2
            line = one_line_error(err)
            assert "truncated" in line and ("no usable" in line), line
    # a cut inside the second half of the acl_cut series: identify says which loads are missing
    cut = table[-4].start + 50
    f = tmp_path / "late.mcap"
    f.write_bytes(data[:cut])
    code, out, err = run("identify", str(f), *IDENTIFY)
    assert code == 2
    line = one_line_error(err)
    assert "acl_cut" in line and "have no usable repeat" in line and "truncated" in line


# --------------------------------------------------------------------------------------------
# flipped bytes, damaged summary, missing footer
# --------------------------------------------------------------------------------------------
def test_flipped_bytes_in_chunk_data(rec, table, tmp_path):
    data = bytearray(rec.read_bytes())
    k = len(table) // 2
    c = table[k]
    data[(c.start + c.end) // 2] ^= 0x5A
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    rep = check_recording(bad)
    kinds = {f.kind for f in rep.findings}
    assert kinds & {"crc_mismatch", "damaged"}, rep.lines()
    hit = next(f for f in rep.findings if f.kind in ("crc_mismatch", "damaged"))
    start_ns = read_header(rec).session_start_ns
    assert hit.t_start_s == pytest.approx((c.t0_ns - start_ns) / 1e9)
    assert "sequence_gap" in kinds and rep.exit_code == 1
    code, out, _ = run("check", str(bad), "--json")
    assert code == 1 and json.loads(out)["complete"] is False
    # recover keeps every other chunk, and says what was lost
    res = recover_file(bad, tmp_path / "flip_fixed.mcap")
    assert res.exit_code == 3
    for t in rf.SAMPLE_TOPICS:
        total = sum(x.samples[t] for x in table)
        assert res.topics[t].samples == total - c.samples[t]
        assert res.topics[t].lost_blocks == c.blocks[t]
    text = "\n".join(res.lines())
    assert "LOST" in text and f"lost {c.blocks[rf.TOPIC_ISL]} blocks" in text


def test_flipped_bytes_in_the_chunks_decompressed_ahead(rec, table, tmp_path):
    # the walk decompresses the first chunks ahead while it checks the data CRC, and the next
    # ones while it parses: a damaged chunk among them is lost alone, named at its offset, the
    # rest read as the mcap library counts them (a flip in the middle of a chunk's compressed
    # bytes: zstd fails, or inflates bytes that fail the chunk's CRC)
    original = rec.read_bytes()
    total = {t: sum(x.samples[t] for x in table) for t in rf.SAMPLE_TOPICS}
    for k in (0, 1, 2, 3, 4, 5, len(table) - 1):
        c = table[k]
        data = bytearray(original)
        data[(c.start + c.end) // 2] ^= 0x5A
        bad = tmp_path / f"flip{k}.mcap"
        bad.write_bytes(bytes(data))
        reader = RecordingReader(bad)
        got = {t: 0 for t in rf.SAMPLE_TOPICS}
        for item in reader:
            if isinstance(item, tuple):
                got[item[0]] += item[1].volts.shape[0]
        assert got == {t: total[t] - c.samples[t] for t in rf.SAMPLE_TOPICS}, k
        chunk_damage = [d for d in reader.report.damage if d.kind in ("crc_mismatch", "chunk_undecodable")]
        assert [d.offset for d in chunk_damage] == [c.start], (k, reader.report.damage)


def test_flipped_length_field_resynchronizes_on_next_intact_chunk(rec, table, tmp_path):
    data = bytearray(rec.read_bytes())
    c = table[5]
    data[c.start + 5] ^= 0xFF  # the record length: the framing is lost
    bad = tmp_path / "len.mcap"
    bad.write_bytes(bytes(data))
    res = recover_file(bad, tmp_path / "len_fixed.mcap")
    assert res.exit_code == 3
    got = res.topics[rf.TOPIC_ISL].samples
    total = sum(x.samples[rf.TOPIC_ISL] for x in table)
    assert got == total - c.samples[rf.TOPIC_ISL]  # only the damaged chunk is lost


def test_damaged_summary_and_missing_footer(rec, table, tmp_path):
    data = rec.read_bytes()
    total = {t: sum(x.samples[t] for x in table) for t in rf.SAMPLE_TOPICS}
    summ = bytearray(data)
    summ[table[-1].end + (len(data) - table[-1].end) // 2] ^= 0xFF
    f1 = tmp_path / "summary.mcap"
    f1.write_bytes(bytes(summ))
    rep = check_recording(f1)
    assert [f.kind for f in rep.findings if f.severity == "error"] == [], rep.lines()
    # the flipped byte may hit a message index (not checked by any CRC) or the summary proper
    res = recover_file(f1, tmp_path / "summary_fixed.mcap")
    assert res.exit_code == 0 and {t: res.topics[t].samples for t in total} == total
    nofoot = tmp_path / "nofooter.mcap"
    nofoot.write_bytes(data[: len(data) - 8 - 29])
    rep = check_recording(nofoot)
    assert "truncated" in {f.kind for f in rep.findings} and rep.exit_code == 1
    code, out, _ = run("check", str(nofoot))
    assert code == 1 and "truncated" in out
    res = recover_file(nofoot, tmp_path / "nofooter_fixed.mcap")
    assert res.exit_code == 0 and {t: res.topics[t].samples for t in total} == total
    assert check_recording(tmp_path / "nofooter_fixed.mcap").exit_code == 0


def test_clean_file_checks_clean_and_recovers_identically(rec, table, tmp_path):
    code, out, err = run("check", str(rec))
    assert code == 0 and "clean" in out, out + err
    code, out, err = run("recover", str(rec), "--out", str(tmp_path / "same.mcap"))
    assert code == 0 and "nothing was lost" in out
    a, b = samples_of(rec), samples_of(tmp_path / "same.mcap")
    for t in rf.SAMPLE_TOPICS:
        np.testing.assert_array_equal(a[t], b[t])
    assert read_header(tmp_path / "same.mcap").session == read_header(rec).session


def test_recover_nothing_readable_exit_1(tmp_path):
    g = tmp_path / "garbage.mcap"
    g.write_bytes(b"\x00garbage" * 100)
    code, out, err = run("recover", str(g), "--out", str(tmp_path / "o.mcap"))
    assert code == 1 and "nothing could be read" in one_line_error(err)
    assert not (tmp_path / "o.mcap").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["garbage.mcap"]  # no temp file left
    with pytest.raises(NothingRecoverableError):
        recover_file(g, tmp_path / "o.mcap")


# --------------------------------------------------------------------------------------------
# saturation, NaN and gaps: check finds them, the reduction excludes them
# --------------------------------------------------------------------------------------------
def _window_ns(rec: Path, series: str, load: int, repeat: int) -> tuple[int, int]:
    for item in RecordingReader(rec):
        if (isinstance(item, rf.ProtocolEvent) and item.kind == "load_applied"
                and item.series == series and item.load_index == load and item.repeat == repeat):
            return item.t_ns + int(0.5e9), item.t_ns + int(1.5e9)
    raise AssertionError("event not found")


def _saturate(windows: list[tuple[int, int]], channel: int = 2):
    def edit(topic, b):
        if topic != rf.TOPIC_ISL:
            return b.volts
        v = b.volts.copy()
        t = b.times_ns()
        for a, z in windows:
            v[(t >= a) & (t < z), channel] = 10.0 - 10.0 / 2**12  # the highest code of the pot ADC
        return v
    return edit


def test_saturated_repeat_excluded_and_named(rec, tmp_path):
    w = _window_ns(rec, "acl_cut", 0, 0)
    sat = tmp_path / "sat.mcap"
    write_modified(rec, sat, edit=_saturate([w]))
    rep = check_recording(sat)
    f = [x for x in rep.findings if x.kind == "saturated"]
    assert len(f) == 1 and f[0].topic == rf.TOPIC_ISL and "pot_3" in f[0].detail and rep.exit_code == 1
    start = read_header(rec).session_start_ns
    assert f[0].t_start_s == pytest.approx((w[0] - start) / 1e9, abs=0.03)
    code, out, err = run("identify", str(sat), *IDENTIFY, "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["n_repeats"]["acl_cut"][0] == 1 and doc["n_repeats"]["acl_cut"][1] == 2
    assert any("saturated" in x and "acl_cut fx repeat 1" in x for x in doc["warnings"]), doc["warnings"]
    # both repeats saturated: no quiet K, a clear one-line failure
    both = tmp_path / "sat2.mcap"
    write_modified(rec, both, edit=_saturate([w, _window_ns(rec, "acl_cut", 0, 1)]))
    code, out, err = run("identify", str(both), *IDENTIFY)
    assert code == 2
    line = one_line_error(err)
    assert "fx" in line and "saturated" in line and "K cannot be identified" in line


def test_gap_and_nan_found_and_excluded(rec, tmp_path):
    a, z = _window_ns(rec, "acl_cut", 3, 1)
    gap = tmp_path / "gap.mcap"
    nan_at = _window_ns(rec, "intact", 1, 0)

    def edit(topic, b):
        if topic != rf.TOPIC_LOADCELL:
            return b.volts
        v = b.volts.copy()
        t = b.times_ns()
        v[(t >= nan_at[0]) & (t < nan_at[0] + int(0.2e9)), 4] = np.nan
        return v

    write_modified(rec, gap, edit=edit, drop=lambda topic, b: b.t0_ns <= a + int(0.3e9) < b.t0_ns + b.n_samples * b.period_ns)
    rep = check_recording(gap)
    kinds = [x.kind for x in rep.findings]
    assert kinds.count("sequence_gap") == 2 and "non_finite" in kinds
    code, out, err = run("identify", str(gap), *IDENTIFY, "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["n_repeats"]["acl_cut"][3] == 1
    assert doc["n_repeats"]["intact"][1] == 1
    assert any("acl_cut mx repeat 2" in x and "gap" in x for x in doc["warnings"]), doc["warnings"]
    assert any("non_finite" in x for x in doc["warnings"])
    assert all(np.isfinite(np.array(doc["K_knee_rad"], dtype=float)).ravel())


# --------------------------------------------------------------------------------------------
# bad options and files: exit 2, one line, no traceback
# --------------------------------------------------------------------------------------------
def test_bad_options_and_files_every_command(rec, tmp_path):
    missing = str(tmp_path / "missing.mcap")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap at all")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    exists = tmp_path / "exists.mcap"
    exists.write_bytes(b"keep")
    cases = [
        ["simulate"], ["simulate", "--out", str(exists)], ["simulate", "--out", "x.mcap", "--rate", "abc"],
        ["simulate", "--out", str(tmp_path / "n.mcap"), "--repeats", "0"],
        ["simulate", "--out", str(tmp_path / "n.mcap"), "--loads", "9"],
        ["simulate", "--out", str(tmp_path / "n.mcap"), "--series", "bogus"],
        ["info"], ["info", missing], ["info", str(tmp_path)], ["info", str(garbage)], ["info", str(rec), "--bogus"],
        ["identify"], ["identify", missing], ["identify", str(garbage)], ["identify", str(empty)],
        ["identify", str(rec), "--window-s", "3", "1"], ["identify", str(rec), "--method", "magic"],
        ["identify", str(rec), "--calibration", missing], ["identify", str(rec), "--out", str(exists)],
        ["replay"], ["replay", missing, "--save", str(tmp_path / "r.rrd")],
        ["replay", str(garbage), "--save", str(tmp_path / "r.rrd")], ["replay", str(rec)],
        ["recover"], ["recover", str(rec)], ["recover", missing, "--out", str(tmp_path / "o.mcap")],
        ["recover", str(rec), "--out", str(exists)], ["recover", str(rec), "--out", str(rec), "--force"],
        ["recover", str(tmp_path), "--out", str(tmp_path / "o.mcap")],
        ["recover", str(rec), "--out", str(tmp_path / "no" / "dir.mcap")],
        ["check"], ["check", missing], ["check", str(garbage)], ["check", str(empty)], ["check", str(tmp_path)],
        ["check", str(rec), "--bogus"],
        ["model", "bogus"], ["bogus"],
    ]
    for argv in cases:
        code, out, err = run(*argv)
        assert code == 2, (argv, code, out, err)
        one_line_error(err)
    assert exists.read_bytes() == b"keep"
    assert not (tmp_path / "o.mcap").exists()
