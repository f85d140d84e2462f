"""What a new user stumbled on (issue 10, item 10), one test each, in-process where possible.

Each expectation is checked against something the code under test did not compute: the file
on disk and the mcap library's own reader, the packaged reference data, the events' integer
nanoseconds, the parser's own list of commands.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from kneerig.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
REC = REPO / "recordings" / "loch1992_reference.mcap"
TINY = ["--rate", "100", "--settle-s", "2", "--baseline-s", "1", "--hold-s", "3",
        "--recovery-s", "1", "--repeats", "1", "--series", "intact", "--loads", "0,1"]


@pytest.fixture(scope="module")
def reports():
    """The identify documents and text reports of the bundled recording (paper and lsq)."""
    from reduction.identify import IdentifyOptions, identify_recording, result_to_dict
    from reduction.report import format_report

    out = {}
    for method in ("paper", "lsq"):
        doc = result_to_dict(identify_recording(REC, options=IdentifyOptions(method=method)))
        out[method] = (doc, format_report(doc))
    return out


# ------------------------------------------------------------------------------- simulate
def test_simulate_says_what_it_wrote(tmp_path, capsys):
    from mcap.reader import make_reader

    out = tmp_path / "knee.mcap"
    assert main(["simulate", "--out", str(out), *TINY]) == 0
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    m = re.fullmatch(r"wrote (.+): ([\d.]+) s, ([\d.]+) MB, (\d+) samples per stream, (\d+) events",
                     lines[0])
    assert m, lines[0]
    assert m.group(1) == str(out)
    assert float(m.group(3)) == pytest.approx(out.stat().st_size / 1e6, abs=0.05)
    # the file as mcap's own reader sees it
    from recordings import recording_format as rf
    from recordings.reader import read_all_samples

    with open(out, "rb") as fh:
        n_events = sum(1 for _, ch, _ in make_reader(fh).iter_messages() if ch.topic == rf.TOPIC_EVENTS)
    assert int(m.group(5)) == n_events > 0
    for topic in rf.SAMPLE_TOPICS:
        t_ns, _ = read_all_samples(out, topic)
        assert int(m.group(4)) == t_ns.shape[0]
    assert float(m.group(2)) == pytest.approx(int(m.group(4)) / 100.0, abs=0.05)  # --rate 100


# ------------------------------------------------------------------------------- usage
def test_a_missing_command_prints_the_usage_and_the_commands(capsys):
    assert main([]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert lines[0].startswith("usage: kneerig") and "commands:" in lines
    names = next(a for a in build_parser()._actions if a.dest == "command").choices
    for name in names:
        assert any(line.split()[:1] == [name] for line in lines), (name, err)
    assert sum("error" in line for line in lines) == 1 and "error" in lines[-1]
    assert "Traceback" not in err
    # a subcommand's missing SUBCOMMAND stays the one line it was
    assert main(["model"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_negative_numbers_in_exponent_form_are_values(capsys):
    assert main(["model", "predict", "--fx", "-5.5e1", "--json"]) == 0
    exponent = json.loads(capsys.readouterr().out)
    assert main(["model", "predict", "--fx", "-55", "--json"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert exponent["load"]["force_N"] == [-55.0, 0.0, 0.0] and exponent == plain
    assert main(["model", "predict", "--mz", "-1E+3", "--fy", "-.5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["load"]["moment_Nmm"] == [0.0, 0.0, -1000.0]
    # an option-looking word is still an error, in one line
    assert main(["model", "predict", "--fx", "-e5"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------- identify report
def _matrix_entries(report: str) -> list[str]:
    """Every entry of every 6x6 block: the lines starting with a row name."""
    rows = ("ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg", "thz_deg",
            "fx N", "fy N", "fz N", "mx N mm", "my N mm", "mz N mm")
    entries = []
    for line in report.splitlines():
        if line.startswith(rows) and len(line) == 10 + 66:
            entries += [line[10 + 11 * k: 10 + 11 * (k + 1)].strip() for k in range(6)]
    return entries


@pytest.mark.parametrize("method", ["paper", "lsq"])
def test_report_one_number_format_per_kind(reports, method):
    doc, report = reports[method]
    assert not re.search(r"\d,\d{3}", report), "thousands separators"
    assert "-0.000" not in report and not re.search(r"(?<![\d.])-0(\.0+)?(?![\d.])", report)
    # loads: every one with two decimals, equal to the JSON's value
    f_lines = [line for line in report.splitlines() if line.startswith("[F] diagonal")]
    assert len(f_lines) == 2
    for line, series in zip(f_lines, ("acl_cut", "intact")):
        values = re.findall(r"=(-?\d+\.\d+|-)", line)
        assert len(values) == 6 and all(re.fullmatch(r"-?\d+\.\d{2}", v) for v in values), line
        np.testing.assert_allclose([float(v) for v in values], doc["F"][series], atol=0.005)
    # matrices: >= 5 significant digits, <= 3 decimals, or an exact 0
    entries = _matrix_entries(report)
    assert len(entries) >= 36 * 8
    for text in entries:
        if text in ("0", "-"):
            continue
        whole, _, frac = text.lstrip("-").partition(".")
        assert len(frac) == max(0, min(3, 5 - len(whole.lstrip("0") or "0"))), text
    # what is printed is the JSON's number, rounded
    k = doc["K_joint_acl_cut"]
    printed = [float(x) for x in _matrix_entries(report.split("[K_joint] ACL cut")[1])[:36]]
    np.testing.assert_allclose(printed, np.ravel(k), rtol=1e-4, atol=5e-4)


def test_report_validation_line_names_components_or_nothing(reports):
    from reduction.report import format_report

    doc, report = reports["paper"]
    line = next(x for x in report.splitlines() if x.startswith("validation:"))
    assert doc["validation"]["significant_differences"] == 0
    assert line.endswith("differ by more than 1 mm or 1 deg") and "[]" not in report
    doc2 = json.loads(json.dumps(doc))
    doc2["validation"].update(significant_differences=2, components=[[0, 0], [5, 3]])
    line2 = next(x for x in format_report(doc2).splitlines() if x.startswith("validation:"))
    assert line2.endswith(": U[ux_mm, f1=fx], U[thz_deg, m4=mx]"), line2


def test_lsq_report_shows_only_what_lsq_used(reports):
    doc, report = reports["lsq"]
    paper_doc, paper_report = reports["paper"]
    assert any("assumed" in w for w in paper_doc["warnings"])  # the paper's method assumed u33
    assert not any("assumed" in w for w in doc["warnings"])
    head, sep, comparison = report.partition("for comparison: the paper's method")
    assert sep, "no comparison heading"
    assert "adjusted (eq 14" not in head and "assumed" not in head
    assert "adjusted (eq 14" in comparison and "assumed" in comparison
    assert doc["lsq"]["comparison_with_paper"]["paper_warnings"] == [
        w for w in paper_doc["warnings"] if w.startswith("acl_cut: U[")]
    assert "for comparison" not in paper_report and "adjusted (eq 14" in paper_report


def test_below_the_resolution_means_below_and_says_by_how_much():
    from reduction.stiffness import threshold_displacements

    U = np.diag([2.0, 2.0, 0.5, 0.1, 0.1, 0.1])  # mm, rad: rotations far above 0.5 deg
    _, _, assumed, warnings = threshold_displacements(U)
    assert assumed == [] and warnings == []  # 0.5 mm is not below the resolution 0.5 mm
    U[2, 2] = 0.5 - 1e-13
    _, _, assumed, warnings = threshold_displacements(U)
    assert assumed == [2] and len(warnings) == 1
    value = re.search(r"= (\S+) mm is below the resolution (\S+) mm", warnings[0])
    assert value and float(value.group(1)) < float(value.group(2)) == 0.5, warnings[0]


# ------------------------------------------------------------------------------- identify times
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


# ------------------------------------------------------------------------------- model
def _help(argv: list[str], capsys) -> str:
    assert main([*argv, "--help"]) == 0
    return capsys.readouterr().out


def test_sweep_positionals_have_help(capsys):
    from knee_model.cli import MAX_SWEEP_POINTS
    from knee_model.sweep_parameters import SWEEP_LIMITS, SWEEP_PARAMETERS

    text = " ".join(_help(["model", "sweep"], capsys).split())
    positional = text.split("positional arguments:")[1].split("options:")[0]
    for name in ("PARAM", "START", "STOP", "N"):
        assert re.search(rf"\b{name} \S", positional), name  # a help text follows the name
    for key, what in SWEEP_PARAMETERS.items():
        lo, hi = SWEEP_LIMITS[key]
        assert f"{key}: {what}, {lo:g} to {hi:g}" in positional
    assert f"1 to {MAX_SWEEP_POINTS}" in positional and "number of values" in positional


def test_sweep_table_names_its_load_and_knee_and_has_no_negative_zero(capsys, tmp_path, reference):
    from kneerig.knee import PAPER_SOURCE

    assert main(["model", "sweep", "acl_stiffness", "0", "100", "3"]) == 0
    out = capsys.readouterr().out
    header = out.splitlines()[0]
    assert "fx = 55 N, fy = 0 N, fz = 0 N, mx = 0 N mm, my = 0 N mm, mz = 0 N mm" in header
    assert header.endswith(f"knee: {PAPER_SOURCE}")
    assert not re.search(r"-0\.0+(?!\d*[1-9])", out), out
    knee = tmp_path / "knee.json"
    knee.write_text(json.dumps({k: reference[k] for k in ("K_knee_rad", "acl", "cartilage")}))
    assert main(["model", "sweep", "slack_mm", "0", "1", "2", "--stiffness", str(knee),
                 "--fy", "-2.5e1"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "fx = 0 N, fy = -25 N" in header and str(knee) in header


def test_stiffness_options_state_their_defaults(capsys, reference):
    for sub in ("predict", "sweep"):
        text = " ".join(_help(["model", sub], capsys).split())
        for option, key in (("--acl-stiffness", "acl"), ("--cartilage-stiffness", "cartilage")):
            own = text.split(f"{option} N_per_mm ", 1)[1].split(" --", 1)[0]
            assert "default: the knee's own" in own
            assert f"the paper's knee: {reference[key]['stiffness_N_per_mm']:g} N/mm" in own, own


# ------------------------------------------------------------------------------- names in messages
@pytest.mark.parametrize("argv,flag", [
    (["--loads", "0,0"], "--loads"),
    (["--series", "intact,intact"], "--series"),
])
def test_simulate_messages_name_the_flag(tmp_path, capsys, argv, flag):
    assert main(["simulate", "--out", str(tmp_path / "x.mcap"), "--rate", "100", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("kneerig: error: ") and f"{flag} must be" in err and "_" not in err.split(":")[2]
    assert not (tmp_path / "x.mcap").exists()


def test_library_keywords_are_named_as_the_commands_flags():
    from kneerig.cli import _flag_names

    parser = build_parser()
    args = parser.parse_args(["laxity", "r.mcap"])
    assert _flag_names("max_force_N must be finite and > 0, got 0.0", parser, args) == \
        "--max-force-N must be finite and > 0, got 0.0"
    assert _flag_names("flexion_tolerance_deg must be finite", parser, args) == \
        "--flexion-tolerance-deg must be finite"
    # only a "NAME must be": other words stay
    assert _flag_names("the knee has no max_force_N here", parser, args) == "the knee has no max_force_N here"


def test_the_python_api_names_its_keywords():
    import kneerig
    from kneerig.errors import BadInputError

    with pytest.raises(BadInputError) as caught:
        kneerig.identify(str(REC), baseline_s=0.0)
    assert str(caught.value).startswith("baseline_s must be > 0") and "--" not in str(caught.value)
    with pytest.raises(BadInputError, match=r"^window_s must be two numbers"):
        kneerig.identify(str(REC), window_s=(30.0, 20.0))


# ------------------------------------------------------------------------------- replay
def test_replay_notes_are_one_short_line_each(tmp_path, capsys):
    out = tmp_path / "r.rrd"
    assert main(["replay", str(REC), "--save", str(out), "--series-rate-hz", "10"]) == 0
    lines = capsys.readouterr().err.strip().splitlines()
    notes = [x for x in lines if x.startswith("note: ")]
    assert any("10 Hz bin means of the 100 Hz recording" in n and "--full-rate" in n for n in notes), lines
    reach = [n for n in notes if "ISL's reach" in n]
    assert len(reach) == 1 and re.search(r"at x20, [\d.]+% of the drawn poses", reach[0]), notes
    assert "--exaggerate 10" in reach[0]
    assert all(len(n) <= 160 for n in notes), [len(n) for n in notes]
    full = " ".join(_help(["replay"], capsys).split())
    assert "beyond the ISL's reach" in full and "does not meet the drawn tibia" in full
