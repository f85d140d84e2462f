"""`kneerig import simvitro` and `kneerig laxity` (in-process through kneerig.cli.main)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import simvitro_fixture as fx
from kneerig.cli import main
from kneerig.testing import run, start
from recordings import simvitro as sv
from reduction import laxity
from reduction.laxity_recording import read_simvitro_recording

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
    assert {k: v for k, v in got.items() if k not in ("reduction", "note", "provenance")} == want
    import hashlib

    assert got["provenance"]["input_sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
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
    from recordings.simvitro_import import write_simvitro_recording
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


def test_the_same_trial_content_twice_is_imported_once(tmp_path, capsys):
    """The same TDMS bytes under a second folder name (a copy): imported once, a warning naming
    both paths; its holds do not count twice."""
    import shutil

    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path, f"{k}_{p}", knee, 0.0, p, hold_s=1.0, ramp_s=0.3, noise=True,
                              seed=k)[0] for k, p in enumerate(fx.PROTOCOL)]
    copy = tmp_path / "copy_of_AP"
    shutil.copytree(folders[0], copy)
    (copy / "Data" / f"{folders[0].name}_main_processed.tdms").rename(
        copy / "Data" / "copy_of_AP_main_processed.tdms")
    once, twice = tmp_path / "once.mcap", tmp_path / "twice.mcap"
    assert main(["import", "simvitro", *map(str, folders), "--out", str(once)]) == 0
    capsys.readouterr()
    assert main(["import", "simvitro", *map(str, folders), str(copy), "--out", str(twice), "--json"]) == 0
    captured = capsys.readouterr()
    warned = [w for w in json.loads(captured.out)["warnings"] if "same content" in w]
    assert len(warned) == 1 and str(copy) in warned[0] and str(folders[0]) in warned[0]
    assert str(copy) in captured.err
    a, b = read_simvitro_recording(once), read_simvitro_recording(twice)
    assert [t.name for t in b] == [t.name for t in a]
    ka, kb = (laxity.identify_laxity(x).flexion[0] for x in (a, b))
    assert kb.n_holds == ka.n_holds
    np.testing.assert_allclose(kb.K_se, ka.K_se, rtol=1e-12)


@pytest.mark.parametrize("case", ["dt 1e12 ms", "kinematics x 1e300"])
def test_absurd_channel_values_one_line_exit_2(case, tmp_path, capsys):
    def edit(a):
        if case == "dt 1e12 ms":
            a["dt_ms"] = a["dt_ms"].copy()
            a["dt_ms"][30] = 1e12
        else:
            a["kin_channels"] = a["kin_channels"] * 1e300

    good, _ = fx.write_trial(tmp_path, "good", fx.FixtureKnee(), 0.0, "AP", hold_s=0.6, ramp_s=0.2)
    bad, _ = fx.write_trial(tmp_path, "bad", fx.FixtureKnee(), 0.0, "VV", hold_s=0.6, ramp_s=0.2, edit=edit)
    out = tmp_path / "out.mcap"
    capsys.readouterr()
    assert main(["import", "simvitro", str(good), str(bad), "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "bad" in lines[0]
    assert ("Actual dt" if case == "dt 1e12 ms" else "Knee JCS Medial reaches") in lines[0]
    assert not out.exists()


def test_dead_kinematics_and_a_wild_shift_refused_or_warned_by_name(tmp_path, capsys):
    """Kinematic channels that do not move: `laxity` refuses in one line naming the DOF (it
    printed K = 5e23 with exit 0). `import --shift-ms 9000` of good trials: the import warns that
    motion and loads are out of step; `laxity` refuses naming the shift."""
    knee = fx.FixtureKnee()

    def dead(a):
        a["kin_channels"] = np.zeros_like(a["kin_channels"]) + 0.5

    folders = [fx.write_trial(tmp_path / "dead", f"{k}_{p}", knee, 30.0, p, edit=dead, hold_s=1.0,
                              ramp_s=0.3)[0] for k, p in enumerate(fx.PROTOCOL)]
    rec = tmp_path / "dead.mcap"
    assert main(["import", "simvitro", *map(str, folders), "--out", str(rec)]) == 0
    capsys.readouterr()
    assert main(["laxity", str(rec), "--json"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1 and "did not move" in lines[0], captured.err

    good = [fx.write_trial(tmp_path / "good", f"{k}_{p}", knee, 30.0, p, noise=True, seed=k)[0]
            for k, p in enumerate(fx.PROTOCOL)]
    rec = tmp_path / "shifted.mcap"
    assert main(["import", "simvitro", *map(str, good), "--out", str(rec), "--shift-ms", "9000"]) == 0
    err = capsys.readouterr().err
    assert err.count("out of step") == 3, err
    assert main(["laxity", str(rec)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1 and "--shift-ms 9000" in lines[0], captured.err


def test_laxity_levels_in_report_json_and_csv(tmp_path, capsys):
    """A preloaded set through the recording: --json has format, preload, levels (N, N mm, mm,
    rad) and total laxity; the report the same in mm and degrees; --levels-csv the same rows."""
    import math

    import pandas as pd

    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path, f"{k}_{p}", knee, 60.0, p, preload={"superior": -20.0},
                              hold_s=1.0, ramp_s=0.3)[0] for k, p in enumerate(fx.PROTOCOL)]
    rec = tmp_path / "knee.mcap"
    assert main(["import", "simvitro", *map(str, folders), "--out", str(rec)]) == 0
    capsys.readouterr()
    assert main(["laxity", str(rec), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "kneerig.laxity.v1"
    (angle,) = doc["flexion"]
    assert angle["preload"] == pytest.approx({"superior": -20.0})
    C = np.linalg.inv(knee.stiffness(60.0))
    (ie,) = [e for e in angle["levels"] if e["dof"] == "internal_rotation" and e["load"] == pytest.approx(-3000.0)]
    assert set(ie) == {"dof", "load", "n_holds", "displacement", "displacement_sd"}
    assert ie["displacement"]["posterior"] == pytest.approx(-3000.0 * C[1, 4], rel=1e-9)
    (tot,) = [t for t in angle["total_laxity"] if t["dof"] == "valgus" and t["load"] == pytest.approx(6000.0)]
    assert tot["total"] == pytest.approx(12000.0 * C[3, 3], rel=1e-9)

    csv = tmp_path / "levels.csv"
    assert main(["laxity", str(rec), "--levels-csv", str(csv)]) == 0
    report = capsys.readouterr().out
    assert "preload (held at rest; K is the tangent about it): superior -20 N" in report
    row = next(line for line in report.splitlines() if "internal_rotation" in line and "-3 N m" in line)
    cells = row.split()
    assert float(cells[-1]) == pytest.approx(math.degrees(-3000.0 * C[4, 4]), abs=1e-3)  # degrees
    assert float(cells[-4]) == pytest.approx(-3000.0 * C[1, 4], abs=1e-3)  # posterior, mm
    assert f"{math.degrees(12000.0 * C[3, 3]):.3f} deg at 6 N m" in report
    frame = pd.read_csv(csv)
    assert len(frame) == len(angle["levels"]) == 18
    got = frame[(frame["dof"] == "internal_rotation") & (frame["load"] == -3000.0)]
    assert got["d_posterior_mm"].item() == pytest.approx(ie["displacement"]["posterior"], rel=1e-12)
    assert main(["laxity", str(rec), "--levels-csv", str(csv)]) == 2  # exists, no --force
    # the recording's events: the preload loads nothing (a neutral hold is load_index -1); the
    # loaded holds name their DOF's q component (ux for posterior at small motion, right knee)
    from recordings.reader import read_events

    _, events = read_events(rec)
    applied = [e.load_index for e in events if e.kind == "load_applied"]
    assert len(applied) == 3 * 13 and applied.count(-1) == 3 * 7
    assert sorted(set(applied)) == [-1, 0, 3, 5]


def test_laxity_recording_is_the_api_door(imported):
    """reduction.laxity_recording.laxity_recording: the result `kneerig laxity` prints, its levels
    table as a DataFrame (the JSON's levels, row for row)."""
    from reduction.laxity_recording import laxity_recording

    _, out = imported
    res = laxity_recording(out)
    frame = res.levels_frame()
    doc = res.to_dict()
    want = [(f["flexion_deg"], e["dof"], e["load"], e["n_holds"], e["displacement"]["posterior"])
            for f in doc["flexion"] for e in f["levels"]]
    got = list(frame[["flexion_deg", "dof", "load", "n_holds", "d_posterior_mm"]].itertuples(index=False, name=None))
    assert len(got) == len(want) == 4 * 18
    for g, w in zip(got, want):
        assert g[:4] == w[:4] and g[4] == pytest.approx(w[4], rel=1e-12)
