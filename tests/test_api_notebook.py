"""The notebook API's newer surface (kneerig.api): labelled matrices, Table 1, holds, truth,
simulate, typed signatures, refusals of bad arguments, and its numpydoc examples (run here as
doctests). Each value is checked against an independent computation: the result document, the
reference file's Table 1, the reader's own samples, the mcap library's metadata, a solve per draw.
"""

from __future__ import annotations

import doctest
import inspect
import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
REC = REPO / "recordings" / "loch1992_reference.mcap"


@pytest.fixture(scope="module")
def rec():
    import kneerig

    return kneerig.open_recording(str(REC))


@pytest.fixture(scope="module")
def lsq():
    import kneerig

    return kneerig.identify(REC, method="lsq")


def test_the_api_examples_run_as_doctests(monkeypatch, tmp_path):
    import tempfile

    import kneerig.api

    monkeypatch.chdir(REPO)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the examples' scratch files
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    out: list[str] = []
    tests = [t for t in finder.find(kneerig.api) if t.examples]
    for test in tests:
        runner.run(test, out=out.append)
    assert runner.failures == 0, "".join(out)
    names = {t.name.rsplit(".", 1)[-1] for t in tests}
    assert {"Recording", "IdentifyResult", "identify", "simulate", "simulate_cohort", "table1",
            "predict", "samples", "motion", "open_recording"} <= names


def test_public_functions_are_typed_and_documented():
    import kneerig.api as api

    for name in api.__all__:
        obj = getattr(api, name)
        members = [obj] if inspect.isfunction(obj) else [
            m for n, m in inspect.getmembers(obj, inspect.isfunction) if not n.startswith("_")]
        for fn in members:
            ret = inspect.signature(fn).return_annotation
            assert ret is not inspect.Signature.empty and ret not in ("Any", "object"), (name, fn.__name__)
            assert fn.__doc__, (name, fn.__name__)


def test_every_matrix_is_labelled_and_equal_to_the_document(lsq):
    doc = lsq.to_dict()
    names = lsq.matrix_names()
    assert {"K_knee", "K_knee_se", "K_knee_cov", "K_knee_ci95_halfwidth", "U_acl_cut",
            "F_measured_intact", "repeat_sd_acl_cut", "validation_U_predicted"} <= set(names)
    for name in names:
        df = lsq.matrix(name)
        if name.startswith("validation_"):
            want = doc["validation"][name[len("validation_"):]]
        elif name in doc:
            want = doc[name]
        else:
            key, series = name.rsplit("_", 2)[0], "_".join(name.rsplit("_", 2)[1:])
            if series not in doc.get(key, {}):
                key, series = name.rsplit("_", 1)
            want = doc[key][series]
        np.testing.assert_array_equal(df.to_numpy(), np.array(want, dtype=float), err_msg=name)
        assert df.attrs["units"] and df.attrs["name"] == name
    K = lsq.matrix("K_knee")
    assert list(K.index) == ["fx_N", "fy_N", "fz_N", "mx_Nmm", "my_Nmm", "mz_Nmm"]
    assert list(K.columns) == ["ux_mm", "uy_mm", "uz_mm", "thx_rad", "thy_rad", "thz_rad"]
    np.testing.assert_array_equal(K.to_numpy(), lsq.K_knee)
    cov = lsq.matrix("K_knee_cov")
    assert cov.shape == (21, 21) and cov.index[1] == "fx_N/uy_mm" and cov.index[6] == "fy_N/uy_mm"
    # the SE is the square root of the covariance's diagonal, entry by entry (upper triangle)
    iu = np.triu_indices(6)
    np.testing.assert_allclose(np.sqrt(np.diag(cov.to_numpy())), lsq.matrix("K_knee_se").to_numpy()[iu],
                               rtol=1e-9)
    from kneerig.errors import BadInputError

    with pytest.raises(BadInputError, match="no matrix 'K_nope'.*K_knee"):
        lsq.matrix("K_nope")


def test_table1_reproduces_the_reference_file(reference):
    import kneerig

    t1 = reference["table1"]
    table = kneerig.table1()
    assert list(table.index) == [1, 2, 3, 4, 5]
    cols = {"ux_mm": "ux_mm", "thx_deg": "thx_deg", "thz_deg": "thz_deg", "graft_force_N": "graft_force_N",
            "contact_force_point1_N": "contact_force_1_N", "contact_force_point2_N": "contact_force_2_N"}
    for key, case in t1["cases"].items():
        row = table.loc[int(key.split("_", 1)[0])]
        assert row["name"] == key.split("_", 1)[1]
        for printed_name, value in zip(t1["rows"], case["recomputed"]):
            assert row[cols[printed_name]] == pytest.approx(value, abs=2e-4), (key, printed_name)
    assert not any(c.endswith("_sd") for c in table.columns)


def test_table1_draws_are_the_spread_of_one_solve_per_draw(lsq):
    import kneerig
    from knee_model.draws import covariance_from_doc, draw_stiffness
    from knee_model.predict import predict

    table = kneerig.table1(lsq, draws=300, seed=4)
    for col in ("ux_mm", "graft_force_N", "contact_force_1_N"):
        assert {f"{col}_sd", f"{col}_p2_5", f"{col}_p97_5"} <= set(table.columns)
    # case 1 (intact) by hand: each draw solved on its own
    knee = lsq.knee()
    K = draw_stiffness(knee.K_knee, covariance_from_doc(lsq.to_dict(), source="t"), 300, seed=4)
    ux = np.array([predict(knee.replace(K_knee=k), [55.0, 0, 0, 0, 0, 0]).case(0)["ux_mm"] for k in K])
    assert table.loc[1, "ux_mm_sd"] == pytest.approx(ux.std(ddof=1), rel=1e-6)
    assert table.loc[1, "ux_mm_p2_5"] == pytest.approx(np.percentile(ux, 2.5), rel=1e-6)
    assert table.loc[1, "ux_mm_p97_5"] == pytest.approx(np.percentile(ux, 97.5), rel=1e-6)
    from kneerig.errors import BadInputError

    with pytest.raises(BadInputError, match="covariance"):
        kneerig.table1(None, draws=10)


def test_hold_is_the_events_span_of_samples_and_motion(rec):
    from recordings.reader import read_all_samples

    ev = rec.events
    applied = ev[(ev.kind == "load_applied") & (ev.series == "intact") & (ev.load == "my") & (ev.repeat == 2)]
    removed = ev[(ev.kind == "load_removed") & (ev.series == "intact") & (ev.load == "my") & (ev.repeat == 2)]
    hold = rec.hold("intact", "my", 2)
    assert (hold.start_s, hold.stop_s) == (applied.time_s.item(), removed.time_s.item())
    t_ns, volts = read_all_samples(REC, "/isl/potentiometers")
    t = (t_ns - rec.start_ns) / 1e9
    sel = (t >= hold.start_s) & (t < hold.stop_s)
    np.testing.assert_array_equal(hold.samples[[f"pot_{j}" for j in range(1, 7)]].to_numpy(), volts[sel])
    assert hold.samples.shape[1] == 12 and len(hold.motion) == sel.sum()
    full = rec.motion(series="intact")
    want = full[(full.index >= hold.start_s) & (full.index < hold.stop_s)]
    np.testing.assert_allclose(hold.motion.iloc[:, :12].to_numpy(), want.iloc[:, :12].to_numpy(), rtol=0, atol=1e-12)
    from kneerig.errors import BadInputError

    with pytest.raises(BadInputError, match="repeat counts from 1"):
        rec.hold("intact", "my", 0)
    with pytest.raises(BadInputError, match="no hold intact my repeat 9 .*repeats 1, 2, 3"):
        rec.hold("intact", "my", 9)


def test_truth_is_the_simulators_record_and_context_manager(tmp_path):
    import kneerig
    from tests.helpers import read_truth

    with kneerig.open_recording(REC) as rec:
        assert rec.truth == read_truth(REC)
        rec.events  # a pass, cached until the end of the block
        assert rec._scans
    assert not rec._scans


def test_samples_whole_recording_and_float32(rec):
    from recordings.reader import read_all_samples

    t_ns, volts = read_all_samples(REC, "/loadcell/bridges")
    df = rec.samples("load_cell")
    np.testing.assert_array_equal(df.to_numpy(), volts)
    np.testing.assert_array_equal(df.index.to_numpy(), (t_ns - rec.start_ns).astype(float) / 1e9)
    f32 = rec.samples("load_cell", dtype="float32")
    assert f32.dtypes.unique().tolist() == [np.dtype(np.float32)]
    np.testing.assert_array_equal(f32.to_numpy(), volts.astype(np.float32))
    m32 = rec.motion(series="acl_cut", dtype=np.float32)
    m64 = rec.motion(series="acl_cut")
    assert m32.iloc[:, :12].dtypes.unique().tolist() == [np.dtype(np.float32)]
    np.testing.assert_allclose(m32.iloc[:, :12].to_numpy(), m64.iloc[:, :12].to_numpy(), rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("kw, match", [
    (dict(start_s=float("nan")), "start_s must be finite"),
    (dict(start_s=20, stop_s=10), r"stop_s \(10\) must be after start_s \(20\)"),
    (dict(start_s="10"), "start_s must be a number of seconds"),
    (dict(stop_s=True), "stop_s must be a number of seconds"),
    (dict(dtype="int16"), "dtype must be float64 or float32"),
])
def test_samples_refuses_bad_ranges_in_one_line(rec, kw, match):
    from kneerig.errors import BadInputError

    with pytest.raises(BadInputError, match=match):
        rec.samples("isl", **kw)


def test_predict_refuses_a_short_load_and_repr_is_in_degrees():
    import kneerig
    from kneerig.errors import BadInputError

    with pytest.raises(BadInputError, match=r"shape \(6,\) or \(n, 6\).*got shape \(3,\)"):
        kneerig.predict(None, [55, 0, 0])
    with pytest.raises(BadInputError, match="finite"):
        kneerig.predict(None, [55, 0, 0, 0, float("nan"), 0])
    p = kneerig.predict(None, [[55, 0, 0, 0, 0, 0], [0, 0, 0, 1000, 0, 0]])
    text = repr(p)
    assert "thx_deg" in text and "mm and deg" in text and len(text.splitlines()) == 4
    # the repr's numbers are the case's degrees (not radians)
    assert f"{p.case(1)['thx_deg']:9.4g}".strip() in text.splitlines()[3]


def test_simulate_keywords_are_the_commands_options(tmp_path):
    import kneerig
    from kneerig.errors import BadInputError, OutputExistsError

    out = tmp_path / "s.mcap"
    rec = kneerig.simulate(out, rate_hz=20, noise="none", loads=[2], repeats=1, hold_s=2.0,
                           settle_s=1.0, recovery_s=1.0, baseline_s=1.0, seed=5)
    assert rec.session["sample_rate_Hz"] == 20.0
    assert rec.truth["seed"] == 5
    ev = rec.events
    assert ev[ev.kind == "load_applied"].load.tolist() == ["fz", "fz"]
    with pytest.raises(OutputExistsError):
        kneerig.simulate(out, rate_hz=20)
    with pytest.raises(BadInputError, match="rate_hz"):
        kneerig.simulate(tmp_path / "t.mcap", rate_hz=-1)
    with pytest.raises(BadInputError, match="unknown option.*rate.*options:.*rate_hz"):
        kneerig.simulate(tmp_path / "t.mcap", rate=20)
    with pytest.raises(BadInputError, match="noise must be one of"):
        kneerig.simulate(tmp_path / "t.mcap", noise="loud")
    assert not (tmp_path / "t.mcap").exists()


def test_simulate_cohort_truths_are_the_specimens_drawn(tmp_path):
    import kneerig
    from acquisition.cohort import draw_cohort

    paths = kneerig.simulate_cohort(tmp_path / "c", n=2, seed=3, rate_hz=10, settle_s=1.0)
    drawn = draw_cohort(2, seed=3)
    for path, doc in zip(paths, drawn):
        truth = kneerig.open_recording(path).truth
        np.testing.assert_allclose(truth["specimen"]["K_knee_rad"], doc["K_knee_rad"], rtol=1e-12)


def test_batch_identify_takes_the_catalog_frame(tmp_path):
    import shutil

    import kneerig

    recs = tmp_path / "recs"
    recs.mkdir()
    shutil.copy(REC, recs / "a.mcap")
    frame = kneerig.catalog(recs)
    report = kneerig.batch_identify(frame, tmp_path / "out", executor="serial")
    assert (report["computed"], report["failed"]) == (1, 0)
    doc = json.loads((tmp_path / "out" / "a.json").read_text())
    assert doc == json.loads(json.dumps(kneerig.identify(recs / "a.mcap").to_dict()))
    # a list may mix a frame and paths; each recording once
    again = kneerig.batch_identify([frame, recs / "a.mcap"], tmp_path / "out", executor="serial")
    assert again["cached"] == 1 and again["computed"] == 0


def test_imported_recording_has_no_truth_and_laxity_kind(tmp_path):
    import kneerig
    from bench import simvitro_fixture as fx
    from kneerig.testing import run as cli

    folders = fx.write_trial_set(tmp_path / "trials", fx.FixtureKnee(), hold_s=1.0, ramp_s=0.3)
    out = tmp_path / "imp.mcap"
    assert cli("import", "simvitro", *folders, "--out", out)[0] == 0
    rec = kneerig.open_recording(out)
    assert rec.kind == "laxity" and rec.truth is None
    with pytest.warns(UserWarning, match="threshold_mm ignored"):
        res = kneerig.identify(rec, threshold_mm=1.0)
    assert res.kind == "laxity" and res.to_dict()["reduction"] == "laxity"
    assert "flexion" in repr(res)


def test_samples_and_motion_of_a_file_without_summary_grow_their_arrays(tmp_path):
    """A cut-off file has no summary to size the arrays from: they grow, and hold the same rows."""
    import warnings

    import kneerig
    from recordings.reader import RecordingReader, sample_message_counts

    data = REC.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    assert sample_message_counts(cut) is None and sample_message_counts(REC) is not None
    want = [b.volts for item in RecordingReader(cut, skip_undecodable=True)
            if isinstance(item, tuple) and item[0] == "/isl/potentiometers" for b in [item[1]]]
    want = np.concatenate(want)
    rec = kneerig.open_recording(cut)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        df = rec.samples("isl")
        m = rec.motion()
    np.testing.assert_array_equal(df.to_numpy(), want)
    assert len(m) <= len(df) and len(m) > 0.9 * len(df)  # pairs of both devices' blocks only
    full = kneerig.open_recording(REC).motion()
    np.testing.assert_allclose(m.iloc[:, :12].to_numpy(), full.iloc[: len(m), :12].to_numpy(), rtol=0, atol=1e-12)


def test_whole_recording_arrays_are_sized_from_the_summary(rec):
    from recordings.reader import sample_capacity, sample_message_counts

    counts = sample_message_counts(REC)
    n = len(rec.samples("isl"))
    assert sample_capacity(counts, "/isl/potentiometers", block_samples=50, period_ns=10_000_000) == n
    # a range: its length at the sample period, plus the one sample on its boundary
    assert sample_capacity(counts, "/isl/potentiometers", block_samples=50, period_ns=10_000_000,
                           lo_ns=rec.start_ns + 10**10, hi_ns=rec.start_ns + 2 * 10**10) == 1001
