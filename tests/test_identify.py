"""``kneerig identify`` (reduction/identify.py): its warnings on recordings with damage.

One injected gap (a dropped block, a skipped sequence number) gives each warning once, in both
methods (``exclude_unsound`` re-measures the series and must not append the creep warnings
again); the damage is made with kneerig's writer and confirmed by ``check_recording``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.common import IDENTIFY, SHORT
from kneerig.testing import run
from recordings import recording_format as rf
from recordings.check import check_recording
from recordings.reader import RecordingReader
from tests.helpers import write_modified


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """The damage suite's small session (2 series x 6 loads x 2 repeats at 50 Hz)."""
    rec = tmp_path_factory.mktemp("dup") / "small.mcap"
    code, _, err = run("simulate", "--out", rec, *SHORT)
    assert code == 0, err
    return rec


def _load_ns(rec: Path, series: str, load: int, repeat: int) -> int:
    return next(e.t_ns for e in RecordingReader(rec) if isinstance(e, rf.ProtocolEvent)
                and e.kind == "load_applied" and (e.series, e.load_index, e.repeat) == (series, load, repeat))


def _in_block(b, t_ns: int) -> bool:
    return b.t0_ns <= t_ns < b.t0_ns + b.n_samples * b.period_ns


def dropped_block(rec: Path, out: Path) -> None:
    """One ISL block lost inside an acl_cut read window (the window is then incomplete)."""
    at = _load_ns(rec, "acl_cut", 3, 1) + int(0.8e9)
    write_modified(rec, out, drop=lambda topic, b: topic == rf.TOPIC_ISL and _in_block(b, at))


def skipped_sequence(rec: Path, out: Path) -> None:
    """One block number skipped inside an intact read window (every sample is still there):
    the repeat is dropped as unsound and the series measured again."""
    at = _load_ns(rec, "intact", 3, 1) + int(1.0e9)
    write_modified(rec, out, sequence=lambda topic, b: b.sequence + (b.t0_ns >= at))


@pytest.mark.parametrize("method", ["paper", "lsq"])
@pytest.mark.parametrize("inject", [
    dropped_block,
    skipped_sequence,  # the defect's case: 41 warnings, 31 distinct, before soundness.select_sound
])
def test_one_injected_gap_gives_each_warning_once(small, tmp_path, inject, method):
    gap = tmp_path / "gap.mcap"
    inject(small, gap)
    findings = [f.kind for f in check_recording(gap).findings]
    assert findings.count("sequence_gap") >= 1 and set(findings) <= {"sequence_gap"}, findings
    code, out, err = run("identify", gap, *IDENTIFY, "--method", method, "--json")
    assert code == 0, err
    warnings = json.loads(out)["warnings"]
    assert any("gap" in w for w in warnings), warnings  # the gap is reported
    duplicated = sorted({w for w in warnings if warnings.count(w) > 1})
    assert len(warnings) == len(set(warnings)), (f"{len(warnings)} warnings, {len(set(warnings))} "
                                                 f"distinct; repeated: {duplicated}")



def test_identify_hashes_the_file_in_the_pass_that_reads_it(monkeypatch):
    """The provenance SHA-256 comes from the walk's own mapping of the file (no second reading
    of it), and equals hashlib's of the file."""
    import hashlib

    from reduction import identify
    from reduction.options import IdentifyOptions

    path = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"
    calls = []
    monkeypatch.setattr(identify, "sha256_file", lambda p: calls.append(p) or "not this")
    result = identify.identify_recording(path, options=IdentifyOptions())
    assert calls == []
    assert result.input_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
