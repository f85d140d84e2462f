"""The Python API (kneerig.api) on the committed reference recording (100 Hz, 28 min).

Each check compares against an independent computation: the reader's own events and blocks,
a pandas group-by of the full-rate motion, the command line's JSON in a subprocess.
"""

from __future__ import annotations

import doctest
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kneerig.testing import run

REPO = Path(__file__).resolve().parents[1]
REC = REPO / "recordings" / "loch1992_reference.mcap"


@pytest.fixture(scope="module")
def rec():
    import kneerig

    return kneerig.open_recording(str(REC))


@pytest.fixture(scope="module")
def result(rec):
    import kneerig

    return kneerig.identify(rec)


def test_import_kneerig_is_light():
    # one fresh interpreter: what `import kneerig` loaded is printed before anything else is
    # touched, then the API is reached from it (its first attribute access imports the rest)
    code = ("import sys, kneerig; assert callable(kneerig.__getattr__); "
            "print(sorted(m for m in ('numpy', 'pandas', 'rerun', 'mcap', 'scipy') if m in sys.modules)); "
            "print(kneerig.open_recording.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         timeout=60, check=True)
    light, module = out.stdout.strip().splitlines()
    assert light == "[]"
    # and the API is reachable from it
    assert module == "kneerig.api"


def test_events_match_the_reader(rec):
    import pandas as pd

    from recordings import recording_format as rf
    from recordings.reader import RecordingReader

    evs = [x for x in RecordingReader(REC) if isinstance(x, rf.ProtocolEvent)]
    start = int(rec.session["start_ns"])
    df = rec.events
    assert list(df.columns) == ["time_s", "kind", "series", "load", "repeat", "status",
                                "nominal_fx_N", "nominal_fy_N", "nominal_fz_N",
                                "nominal_mx_Nmm", "nominal_my_Nmm", "nominal_mz_Nmm"]
    assert isinstance(df["kind"].dtype, pd.CategoricalDtype)
    assert len(df) == len(evs) == 79
    assert df["time_s"].tolist() == [(e.t_ns - start) / 1e9 for e in evs]
    assert df["kind"].tolist() == [e.kind for e in evs]
    for row, e in zip(df.itertuples(), evs):
        assert (row.series if isinstance(row.series, str) else "") == e.series
        assert (row.load if isinstance(row.load, str) else -1) == (
            ("fx", "fy", "fz", "mx", "my", "mz")[e.load_index] if e.load_index >= 0 else -1)
        # repeats count from 1 in the API (the file stores them from 0, -1: none)
        assert (-1 if pd.isna(row.repeat) else int(row.repeat) - 1) == e.repeat
        assert (row.status if isinstance(row.status, str) else "") == e.status
        nominal = [getattr(row, f"nominal_{n}") for n in ("fx_N", "fy_N", "fz_N", "mx_Nmm", "my_Nmm", "mz_Nmm")]
        if e.nominal_wrench:
            assert nominal == list(e.nominal_wrench)
        else:
            assert all(np.isnan(nominal))
    assert df["status"].dropna().tolist() == [e.status for e in evs if e.status]


def test_samples_index_and_columns(rec):
    from recordings.reader import read_all_samples

    t_ns, volts = read_all_samples(REC, "/loadcell/bridges")
    start = int(rec.session["start_ns"])
    df = rec.samples("load_cell", start_s=100.25, stop_s=101.0)  # straddles a block edge
    assert list(df.columns) == [f"bridge_{j}" for j in range(1, 7)]
    assert df.index.name == "time_s"
    sel = (t_ns - start >= 100_250_000_000) & (t_ns - start < 101_000_000_000)
    assert len(df) == sel.sum() == 75
    np.testing.assert_array_equal(df.index.to_numpy(), (t_ns[sel] - start) / 1e9)
    np.testing.assert_array_equal(df.to_numpy(), volts[sel])
    whole = rec.samples("/isl/potentiometers")
    assert len(whole) == 168_000 and whole.index[0] == 0.0 and whole.index[-1] == pytest.approx(1679.99)


def test_motion_bin_means_equal_a_groupby_of_every_sample(rec):
    full = rec.motion()
    assert list(full.columns[:12]) == ["ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg", "thz_deg",
                                       "fx_N", "fy_N", "fz_N", "mx_Nmm", "my_Nmm", "mz_Nmm"]
    assert len(full) == 168_000
    rate = 0.7  # 1.43 s bins: they straddle the 0.5 s blocks and the 840 s series start
    binned = rec.motion(rate_hz=rate)
    bin_ns = round(1e9 / rate)
    rel_ns = np.round(full.index.to_numpy() * 1e9).astype(np.int64)
    keys = [full["series"].to_numpy(), rel_ns // bin_ns]
    expect = full.assign(time_s=full.index.to_numpy()).groupby(keys, sort=False).mean(numeric_only=True)
    assert len(binned) == len(expect)
    np.testing.assert_allclose(binned.index.to_numpy(), expect["time_s"].to_numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(binned.iloc[:, :12].to_numpy(), expect.iloc[:, :12].to_numpy(),
                               rtol=1e-9, atol=1e-9)
    assert binned["series"].tolist() == [k[0] for k in expect.index]
    # q is relative to the reduction's T_eq: ~0 over the baseline before each series' first load
    for name, t_first in (("intact", 35.0), ("acl_cut", 875.0)):
        base = full[(full.series == name) & (full.index >= t_first - 5) & (full.index < t_first)]
        assert np.abs(base.iloc[:, :3].mean().to_numpy()).max() < 1e-3  # mm (second order)
        assert len(base) == 500


def test_motion_series_filter_and_bad_input(rec):
    from kneerig.errors import BadInputError

    cut = rec.motion(rate_hz=1, series="acl_cut")
    assert set(cut["series"]) == {"acl_cut"} and cut.index[0] > 840 and len(cut) == 840
    with pytest.raises(BadInputError, match="series 'both'"):
        rec.motion(series="both")
    with pytest.raises(BadInputError, match="rate_hz"):
        rec.motion(rate_hz=0)
    with pytest.raises(BadInputError, match="unknown sample topic"):
        rec.samples("/nope")


def test_identify_to_dict_is_the_cli_json_and_save_is_out(result, tmp_path):
    out = tmp_path / "cli.json"
    cli = run("identify", REC, "--json", "--out", out)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(json.dumps(result.to_dict())) == json.loads(cli.stdout)
    mine = result.save(tmp_path / "api.json")
    assert Path(mine).read_bytes() == out.read_bytes()
    np.testing.assert_array_equal(result.K_knee, np.array(json.loads(cli.stdout)["K_knee_rad"]))


def test_identify_options_come_from_the_dataclass(rec, result):
    import kneerig
    from kneerig.errors import BadInputError

    assert result.options == __import__("reduction.identify", fromlist=["x"]).IdentifyOptions()
    with pytest.raises(BadInputError, match="unknown option.*threshold"):
        kneerig.identify(rec, threshhold_mm=0)
    doc = kneerig.identify(rec, method="lsq", threshold_mm=0.0).to_dict()
    assert doc["method"] == "lsq" and doc["provenance"]["parameters"]["threshold_mm"] == 0.0


def test_result_accessors_and_short_repr(rec, result):
    doc = result.to_dict()
    np.testing.assert_allclose(result.U["acl_cut"].to_numpy(), np.array(doc["U"]["acl_cut"]), rtol=0, atol=0)
    np.testing.assert_array_equal(result.F["intact"].to_numpy(), np.array(doc["F"]["intact"]))
    assert result.warnings == doc["warnings"]
    frames = result.frames()
    assert len(frames) == 36 and frames["usable"].all()
    np.testing.assert_allclose(frames["t_applied_s"], [r["t_applied_s"] for r in doc["segments"]])
    np.testing.assert_allclose(frames["ux_mm"], [r["dq_mm_deg"][0] for r in doc["segments"]])
    # the frames' read windows are the events' times + 20 s
    applied = rec.events.query("kind == 'load_applied'")["time_s"].to_numpy()
    np.testing.assert_allclose(frames["window_start_s"], applied + 20.0)
    for text in (repr(result), repr(rec), repr(result.identification)):
        assert len(text) < 1000
    assert re.search(r"method paper", repr(result)) and "warning" in repr(result)
    assert len(result._repr_html_()) < 5000


def test_save_refuses_an_existing_path(result, tmp_path):
    from kneerig.errors import OutputExistsError

    target = tmp_path / "k.json"
    target.write_text("keep me")
    with pytest.raises(OutputExistsError, match="exists"):
        result.save(target)
    assert target.read_text() == "keep me"
    result.save(target, force=True)
    assert json.loads(target.read_text())["format"] == "kneerig.stiffness_result.v1"


def test_model_wrappers(result):
    import kneerig
    from knee_model.knee import load_knee

    f = [55.0, 0, 0, 0, 0, 0]
    ours = kneerig.predict(None, f).q
    np.testing.assert_array_equal(ours, __import__("knee_model.predict", fromlist=["x"]).predict(load_knee(), f).q)
    identified = result.knee()
    np.testing.assert_array_equal(identified.K_knee, result.K_knee)
    assert [c.name for c in kneerig.cases(kneerig.load_knee())][0] == "intact"
    assert len(kneerig.sweep(None, "acl_stiffness", [0.0, 100.0], f)) == 2


def test_format_document_claims_hold_on_the_reference_recording(result):
    """recordings/README.md: events channel metadata, event times, -1 fields, session keys, times."""
    from recordings import recording_format as rf
    from recordings.reader import RecordingReader, read_header

    header = read_header(REC, include_simulation_truth=True)
    assert header.channels[rf.TOPIC_EVENTS].metadata == {"device": "protocol"}
    assert set(header.session) == {
        "format", "specimen_id", "knee_side", "flexion_deg", "operator", "date", "start_ns",
        "software_version", "sample_rate_Hz", "period_ns", "block_samples", "simulated",
        "protocol", "specimen"}
    assert all(set(x) == {"series", "load_index", "repeat", "actual_wrench", "compliance_scale"}
               for x in header.simulation_truth["loads"])
    reader = RecordingReader(REC)
    evs = [x for x in reader if isinstance(x, rf.ProtocolEvent)]
    end = reader.report.topics[rf.TOPIC_ISL].end_t_ns
    assert [(e.kind, e.t_ns) for e in evs[-2:]] == [("series_end", end), ("session_end", end)]
    assert [e.series for e in evs if e.kind == "acl_cut"] == ["acl_cut"]
    for e in evs:
        has_load = e.kind in ("load_applied", "load_removed")
        assert (e.load_index >= 0 and e.repeat >= 0) if has_load else (e.load_index == e.repeat == -1)
    # identify's JSON segment times are seconds from the session start, as the events' ns say
    start_ns = int(header.session["start_ns"])
    applied = {(e.series, e.load_index, e.repeat): e.t_ns - start_ns for e in evs if e.kind == "load_applied"}
    removed = {(e.series, e.load_index, e.repeat): e.t_ns - start_ns for e in evs if e.kind == "load_removed"}
    segs = result.to_dict()["segments"]
    assert len(segs) == len(applied) == 36
    for seg in segs:
        key = (seg["series"], seg["load_index"], seg["repeat"])
        t, t_off = applied[key], removed[key]
        assert seg["t_applied_s"] == pytest.approx(t / 1e9, abs=1e-6)
        assert seg["t_removed_s"] == pytest.approx(t_off / 1e9, abs=1e-6)
        assert seg["baseline_s"] == pytest.approx([(t - 5_000_000_000) / 1e9, t / 1e9], abs=1e-6)
        assert seg["window_s"] == pytest.approx([(t + 20_000_000_000) / 1e9, (t + 30_000_000_000) / 1e9],
                                                abs=1e-6)
    assert min(s["baseline_s"][0] for s in segs) > 0  # session seconds, not epoch seconds
    assert max(s["t_removed_s"] for s in segs) <= (end - start_ns) / 1e9


def _readme_section() -> str:
    text = (REPO / "README.md").read_text()
    m = re.search(r"^## Python API\n(.*?)(?=^## |\Z)", text, flags=re.S | re.M)
    assert m, "README.md has no '## Python API' section"
    blocks = re.findall(r"^```python\n(.*?)^```", m.group(1), flags=re.S | re.M)
    assert blocks, "the Python API section has no ```python block"
    return "\n".join(blocks)


def test_readme_python_api_session_runs(monkeypatch):
    monkeypatch.chdir(REPO)
    section = _readme_section()
    test = doctest.DocTestParser().get_doctest(section, {}, "README.md: Python API", "README.md", 0)
    assert len(test.examples) >= 15
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    out: list[str] = []
    runner.run(test, out=out.append)
    assert runner.failures == 0, "".join(out)


def test_the_python_api_names_its_keywords():
    import kneerig
    from kneerig.errors import BadInputError

    with pytest.raises(BadInputError) as caught:
        kneerig.identify(str(REC), baseline_s=0.0)
    assert str(caught.value).startswith("baseline_s must be > 0") and "--" not in str(caught.value)
    with pytest.raises(BadInputError, match=r"^window_s must be two numbers"):
        kneerig.identify(str(REC), window_s=(30.0, 20.0))



def test_refusals_found_while_reading_name_the_keyword_and_the_command_its_flag(tmp_path):
    # windows that reach past a hold, a baseline into the previous load, a batch's workers and
    # executor: the library names the field (the API's keyword), the command line the flag
    import kneerig
    from kneerig.errors import OptionError

    cases = [
        (lambda: kneerig.identify(str(REC), window_s=(20.0, 70.0)), "window_s 20 70: the read window",
         ["identify", REC, "--window-s", "20", "70"], "--window-s 20 70: the read window"),
        (lambda: kneerig.identify(str(REC), baseline_s=20.0), "baseline_s 20: the baseline of",
         ["identify", REC, "--baseline-s", "20"], "--baseline-s 20: the baseline of"),
        (lambda: kneerig.batch_identify(str(REC), tmp_path / "a", workers=0), "workers must be >= 1",
         None, None),
        (lambda: kneerig.batch_identify(str(REC), tmp_path / "a", workers=100000), "workers 100000: at most",
         ["batch", "identify", REC, "--out", tmp_path / "b", "--workers", "100000"], "--workers 100000: at most"),
        (lambda: kneerig.batch_identify(str(REC), tmp_path / "c", executor="threads"),
         "executor must be one of", None, None),
    ]
    for call, api_text, argv, cli_text in cases:
        with pytest.raises(OptionError) as caught:
            call()
        assert str(caught.value).startswith(api_text) and "--" not in str(caught.value), caught.value
        if argv is not None:
            code, _out, err = run(*argv)
            assert code == 2 and len(err.strip().splitlines()) == 1, err
            assert err.startswith(f"kneerig: error: {cli_text}"), err
