"""Regression tests for the two defects named in issue 10's "Why".

1. One injected gap made ``identify`` repeat its warnings (``exclude_unsound`` re-measured the
   series and appended the creep warnings again: 23 warnings became 34, 23 distinct).
2. The knee JSON had three readers (``--specimen``, ``--geometry``, ``--stiffness``) that
   disagreed on the error class and on the attachment rules: the same bad file must give the
   same one-line error from all three.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from recordings import recording_format as rf
from recordings.check import check_recording
from recordings.reader import RecordingReader
from tests.helpers import IDENTIFY, SHORT, cli, one_line_error, run, write_modified


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """The damage suite's small session (2 series x 6 loads x 2 repeats at 50 Hz)."""
    rec = tmp_path_factory.mktemp("dup") / "small.mcap"
    code, _, err = cli("simulate", "--out", rec, *SHORT)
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


# the defect: soundness.exclude_unsound re-ran _measure_series, which appended the creep warnings
# again (issue 10, 'Duplicated warnings'); fixed by soundness.select_sound deciding first


@pytest.mark.parametrize("method", ["paper", "lsq"])
@pytest.mark.parametrize("inject", [
    dropped_block,
    skipped_sequence,  # the defect's case: 41 warnings, 31 distinct, before soundness.select_sound
])
def test_one_injected_gap_gives_each_warning_once(small, tmp_path, capsys, inject, method):
    gap = tmp_path / "gap.mcap"
    inject(small, gap)
    findings = [f.kind for f in check_recording(gap).findings]
    assert findings.count("sequence_gap") >= 1 and set(findings) <= {"sequence_gap"}, findings
    code, out, err = run(capsys, "identify", gap, *IDENTIFY, "--method", method, "--json")
    assert code == 0, err
    warnings = json.loads(out)["warnings"]
    assert any("gap" in w for w in warnings), warnings  # the gap is reported
    duplicated = sorted({w for w in warnings if warnings.count(w) > 1})
    assert len(warnings) == len(set(warnings)), (f"{len(warnings)} warnings, {len(set(warnings))} "
                                                 f"distinct; repeated: {duplicated}")


# --------------------------------------------------------------------------------------------
# one reader of the knee JSON
# --------------------------------------------------------------------------------------------
def _knee(reference: dict, tmp_path: Path, name: str, edit) -> Path:
    doc = json.loads(json.dumps({k: reference[k] for k in ("K_knee_rad", "acl", "cartilage")}))
    edit(doc)
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


# faults inside the acl/cartilage objects: every reader validates them through kneerig.knee
BAD_ELEMENTS = {
    "attachments coincide": lambda d: d["acl"].__setitem__(
        "tibia_attachment_mm", list(d["acl"]["femur_attachment_mm"])),
    "acl stiffness negative": lambda d: d["acl"].__setitem__("stiffness_N_per_mm", -1.0),
    "acl stiffness a string": lambda d: d["acl"].__setitem__("stiffness_N_per_mm", "23.4"),
    "attachment of 2 values": lambda d: d["acl"].__setitem__("femur_attachment_mm", [1.0, 2.0]),
    "attachment not finite": lambda d: d["acl"]["tibia_attachment_mm"].__setitem__(1, 1e400),
    "no contact points": lambda d: d["cartilage"].__setitem__("contact_points_tibia_mm", []),
    "cartilage stiffness missing": lambda d: d["cartilage"].pop("stiffness_N_per_mm"),
    "zero contact normal": lambda d: d["cartilage"].__setitem__(
        "contact_normals", [[0, 0, 1]] * (len(d["cartilage"]["contact_points_tibia_mm"]) - 1) + [[0, 0, 0]]),
}
# faults of the file's layout (a --geometry file needs no K_knee_rad, so its wording differs)
BAD_LAYOUT = {
    "cartilage missing": lambda d: d.pop("cartilage"),
    "acl not an object": lambda d: d.__setitem__("acl", [1, 2, 3]),
}
REFERENCE_REC = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"


def _argv(option: str, path: Path, tmp_path: Path) -> list:
    return {"--specimen": ["simulate", "--out", tmp_path / "x.mcap", "--specimen", path, "--rate", "20"],
            "--geometry": ["identify", REFERENCE_REC, "--geometry", path],
            "--stiffness": ["model", "cases", "--stiffness", path]}[option]


@pytest.mark.parametrize("fault", sorted(BAD_ELEMENTS))
def test_the_same_bad_knee_file_gives_the_same_error_from_every_reader(reference, tmp_path, capsys,
                                                                       fault):
    path = _knee(reference, tmp_path, "knee.json", BAD_ELEMENTS[fault])
    lines = {}
    for option in ("--specimen", "--geometry", "--stiffness"):
        code, _, err = run(capsys, *_argv(option, path, tmp_path))
        assert code == 2, (option, err)
        lines[option] = one_line_error(err)
        assert option in lines[option] and str(path) in lines[option], lines[option]
    assert not (tmp_path / "x.mcap").exists()
    # the same message, apart from the option that named the file
    texts = {line.replace(option, "OPTION") for option, line in lines.items()}
    assert len(texts) == 1, lines


@pytest.mark.parametrize("fault", sorted(BAD_LAYOUT))
def test_a_badly_laid_out_knee_file_is_the_same_kind_of_error_for_every_reader(reference, tmp_path,
                                                                               capsys, fault):
    from acquisition.specimen import SpecimenProperties
    from kneerig.errors import BadFileError
    from kneerig.knee import load_knee
    from reduction.identify import load_geometry_file

    path = _knee(reference, tmp_path, "knee.json", BAD_LAYOUT[fault])
    for read in (SpecimenProperties.from_file, load_geometry_file, load_knee):
        with pytest.raises(BadFileError) as info:
            read(str(path))
        assert type(info.value) is BadFileError and "\n" not in str(info.value)
    for option in ("--specimen", "--geometry", "--stiffness"):
        code, _, err = run(capsys, *_argv(option, path, tmp_path))
        line = one_line_error(err)
        assert code == 2 and option in line and ("acl" in line or "cartilage" in line), line
