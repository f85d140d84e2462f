"""`kneerig import simvitro` and `kneerig laxity` (in-process through kneerig.cli.main)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import simvitro_fixture as fx
from kneerig.testing import run, start
from recordings import simvitro as sv
from reduction import laxity
from reduction.laxity_cli import read_simvitro_recording

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("svcli")
    folders = fx.write_trial_set(root / "trials", fx.FixtureKnee(), noise=True, seed=7,
                                 hold_s=1.0, ramp_s=0.3)
    out = root / "knee.mcap"
    assert run("import", "simvitro", *map(str, folders), "--out", str(out)).returncode == 0
    return folders, out


def test_round_trip_through_the_recording(imported):
    folders, out = imported
    direct = [sv.read_trial(f) for f in folders]
    back = read_simvitro_recording(out)
    assert [t.name for t in back] == [t.name for t in direct]
    for a, b in zip(direct, back):
        np.testing.assert_array_equal(b.jcs, a.jcs)
        np.testing.assert_array_equal(b.loads, a.loads)
        np.testing.assert_array_equal(b.commanded, a.commanded)
        np.testing.assert_array_equal(b.flexion_angle, a.flexion_angle)
        np.testing.assert_allclose(b.time_s, a.time_s, rtol=0, atol=1e-9)
        assert [(h.i0, h.i1, h.window_i0) for h in b.holds] == [(h.i0, h.i1, h.window_i0) for h in a.holds]
        assert b.sources == a.sources and b.side == a.side
        np.testing.assert_array_equal(b.offset_m_rad, a.offset_m_rad)


def test_laxity_json_equals_the_direct_identification(imported):
    folders, out = imported
    res = run("laxity", str(out), "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    want = laxity.identify_laxity([sv.read_trial(f) for f in folders])
    assert [e["flexion_deg"] for e in doc["flexion"]] == [f.flexion_deg for f in want.flexion]
    for e, f in zip(doc["flexion"], want.flexion):
        assert e["loaded_dofs"] == list(f.loaded_dofs) and e["n_holds"] == f.n_holds
        np.testing.assert_allclose(e["K"], f.K, rtol=1e-9)
        np.testing.assert_allclose(e["K_se"], f.K_se, rtol=1e-9)


def test_csv_text_report_and_existing_output(imported, tmp_path):
    _, out = imported
    csv = tmp_path / "holds.csv"
    res = run("laxity", str(out), "--csv", str(csv))
    assert res.returncode == 0, res.stderr
    text = res.stdout
    assert "flexion 30.0 deg" in text and "posterior" in text
    import pandas as pd

    table = pd.read_csv(csv)
    assert len(table) == 12 * 13 and "d_posterior_mm" in table.columns
    res = run("laxity", str(out), "--csv", str(csv))  # exists, no --force
    assert res.returncode == 2, res.stderr
    assert "exists" in res.stderr


def test_imported_recording_checks_clean_and_identify_does_laxity(imported):
    _, out = imported
    res = run("check", str(out))
    assert res.returncode == 0, res.stderr
    res = run("info", str(out), "--json")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["complete"] and info["session"]["knee_side"] == "right"
    assert info["channels"]["/isl/potentiometers"]["device"] == "simvitro_jcs"
    assert info["events"]["load_applied"] == 12 * 13
    # identify recognises the import and does the laxity reduction, and says so
    res = run("laxity", str(out), "--json")
    assert res.returncode == 0, res.stderr
    want = json.loads(res.stdout)
    res = run("identify", str(out), "--json")
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert got["reduction"] == "laxity" and "laxity" in got["note"]
    assert {k: v for k, v in got.items() if k not in ("reduction", "note")} == want
    assert "imported simVITRO recording: tangent stiffness per flexion angle (laxity)" in res.stderr
    res = run("identify", str(out))  # text report: the laxity table
    assert res.returncode == 0, res.stderr
    assert "flexion 30.0 deg" in res.stdout and "K (N, mm, rad)" in res.stdout and "laxity" in res.stderr
    # volts-only options: --calibration/--rerun refused in one line, others ignored with a warning
    res = run("identify", str(out), "--rerun", str(out) + ".rrd")
    assert res.returncode == 2, res.stderr
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "--rerun" in err[0] and not (out.parent / (out.name + ".rrd")).exists()
    res = run("identify", str(out), "--json", "--method", "lsq")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["flexion"] == want["flexion"] and "--method ignored" in res.stderr


def test_identify_out_writes_the_laxity_document(imported, tmp_path):
    _, out = imported
    dest = tmp_path / "lax.json"
    res = run("identify", str(out), "--out", str(dest))
    assert res.returncode == 0, res.stderr
    doc = json.loads(dest.read_text())
    assert doc["reduction"] == "laxity" and len(doc["flexion"]) == 4
    res = run("identify", str(out), "--out", str(dest))  # exists, no --force
    assert res.returncode == 2, res.stderr
    assert "exists" in res.stderr


def test_same_input_gives_a_byte_identical_recording(imported, tmp_path):
    folders, out = imported
    again = tmp_path / "again.mcap"
    assert run("import", "simvitro", *map(str, folders), "--out", str(again)).returncode == 0
    assert again.read_bytes() == out.read_bytes()


@pytest.mark.parametrize("case", ["missing channel", "truncated TDMS", "zip without State.cfg"])
def test_bad_input_exit_2_one_line_nothing_written(case, tmp_path):
    kwargs, damage, _ = fx.BAD_TRIALS[case]
    good, _ = fx.write_trial(tmp_path, "good", fx.FixtureKnee(), 0.0, "AP", hold_s=0.6, ramp_s=0.2)
    bad, _ = fx.write_trial(tmp_path, "bad", fx.FixtureKnee(), 0.0, "AP", hold_s=0.6, ramp_s=0.2, **kwargs)
    if damage:
        damage(bad)
    out = tmp_path / "out.mcap"
    argv = ["import", "simvitro", str(good), str(bad), "--out", str(out)]
    if case == "missing channel":  # once as a process: exit status and no traceback
        # the console script's run() and the interpreter's exit
        r = start(*argv).result(timeout=120)
        code, err = r.returncode, r.stderr
    else:
        code, _out, err = run(*argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "bad" in lines[0], err
    assert not out.exists() and list(tmp_path.glob("*.mcap*")) == [] and list(tmp_path.glob(".*")) == []


def test_existing_output_is_kept_without_force(imported, tmp_path):
    folders, _ = imported
    out = tmp_path / "x.mcap"
    out.write_bytes(b"precious")
    assert run("import", "simvitro", str(folders[0]), "--out", str(out)).returncode == 2
    assert out.read_bytes() == b"precious"
    assert run("import", "simvitro", str(folders[0]), "--out", str(out), "--force").returncode == 0
    assert read_simvitro_recording(out)[0].name == folders[0].name


def test_shift_ms_on_import(tmp_path):
    folder, _ = fx.write_trial(tmp_path, "lagged", fx.FixtureKnee(), 60.0, "AP", noise=True, seed=1,
                               lag_ms=40.0, hold_s=1.0, ramp_s=0.3)
    out = tmp_path / "a.mcap"
    res = run("import", "simvitro", str(folder), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "--shift-ms" in res.stderr  # the lag is reported
    res = run("import", "simvitro", str(folder), "--out", str(out), "--force", "--shift-ms", "40",
                 "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["lag_ms"]["lagged"] == pytest.approx(0.0, abs=5.0)
    assert "--shift-ms" not in res.stderr
    (trial,) = read_simvitro_recording(out)
    assert trial.shift_ms == 40.0 and trial.lag_ms == pytest.approx(0.0, abs=5.0)


def test_cut_off_recording_gives_back_the_complete_trials(imported, tmp_path):
    from recordings.import_cli import write_simvitro_recording
    from kneerig.errors import RecordingError

    folders, _ = imported
    trials = [sv.read_trial(f) for f in folders]
    full = tmp_path / "full.mcap"
    write_simvitro_recording(trials, full, overwrite=False, chunk_bytes=32 * 1024)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(RecordingError, match="samples"):
        read_simvitro_recording(cut)
    skipped: list[str] = []
    back = read_simvitro_recording(cut, skipped=skipped)
    assert back and skipped and len(back) + len(skipped) == len(trials)
    assert [t.name for t in back] == [t.name for t in trials[: len(back)]]
    for a, b in zip(trials, back):
        np.testing.assert_array_equal(b.jcs, a.jcs)
    res = run("laxity", str(cut), "--json")
    assert res.returncode == 0, res.stderr
    assert f"{skipped[0]!r} is incomplete" in res.stderr
    assert 1 <= len(json.loads(res.stdout)["flexion"]) < 4


def test_laxity_refuses_a_recording_that_was_not_imported():
    res = run("laxity", str(REPO / "recordings" / "loch1992_reference.mcap"))
    assert res.returncode == 2, res.stderr
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "kneerig import simvitro" in err[0]
