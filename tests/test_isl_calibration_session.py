"""ISL calibration end to end: an imperfect simulated linkage, its calibration session,
``kneerig calibrate``, and identify/simulate with the calibration file; bad sessions and files.

The references are independent of the fit: the simulator's truth (``simulation_truth``, read
with the mcap library) read through the same noisy volts gives the noise floor and the
identification with the true linkage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from acquisition.calibration_options import CalibrationSessionOptions
from recordings.calibration_cli import write_calibration_session
from acquisition.isl import ISLCalibration, Potentiometers
from acquisition.isl_tolerance import nominal_calibration, true_calibration
from bench.common import scale_balanced_error
from kneerig.testing import run
from tests.helpers import one_line_error, read_truth
from kneerig.errors import CalibrationError
from reduction.isl_calibration import (Stations, check_stations, pose_error_summary, pose_residuals,
                                       read_calibration_session, split_stations)

ISL_SEED = 7
SESSION = ["--isl-seed", str(ISL_SEED), "--rate", "200", "--poses", "40", "--seed", "5"]
# a short paper-noise protocol of a knee the pipeline has never seen (cohort seed 4242)
PROTOCOL = ["--rate", "50", "--settle-s", "2", "--baseline-s", "1", "--hold-s", "4",
            "--recovery-s", "1", "--repeats", "2", "--seed", "3", "--noise", "paper"]
WINDOW = {"window_s": (2.0, 4.0), "baseline_s": 1.0}
IDENTIFY = ["--window-s", "2", "4", "--baseline-s", "1"]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """The calibration session of linkage 7 and its calibration file."""
    d = tmp_path_factory.mktemp("islcal")
    cal, out = d / "cal.mcap", d / "isl-calibration.json"
    code, _, err = run("simulate-calibration", "--out", cal, *SESSION)
    assert code == 0, err
    code, report, err = run("calibrate", cal, "--out", out)
    assert code == 0, err
    return d, cal, out, json.loads(out.read_text()), report


@pytest.fixture(scope="module")
def knee_recordings(calibrated, tmp_path_factory):
    """A held-out knee recorded with linkage 7: as the lab records it uncalibrated (the drawing in
    its calibration record) and with the calibration file (``simulate --calibration``)."""
    from acquisition.cohort import draw_cohort

    d, _, cal_file, _, _ = calibrated
    spec = d / "knee.json"
    spec.write_text(json.dumps(draw_cohort(1, seed=4242)[0]))
    plain, with_cal = d / "knee.mcap", d / "knee-cal.mcap"
    for out, extra in ((plain, []), (with_cal, ["--calibration", cal_file])):
        code, _, err = run("simulate", "--out", out, "--specimen", spec, "--isl-seed", str(ISL_SEED),
                           *PROTOCOL, *extra)
        assert code == 0, err
    truth = read_truth(plain)
    true_doc = d / "true-calibration.json"  # the simulator's linkage as a whole calibration document
    with open(plain, "rb") as fh:
        from mcap.reader import make_reader

        calib = next(json.loads(m.metadata["json"]) for m in make_reader(fh).iter_metadata()
                     if m.name == "calibration")
    true_doc.write_text(json.dumps({"format": "kneerig.calibration.v1",
                                    "isl": truth["isl"]["calibration"], "load_cell": calib["load_cell"]}))
    return plain, with_cal, true_doc, calib, truth


# --------------------------------------------------------------------------------------------
def test_the_recording_holds_the_lab_s_belief_and_the_truth_apart(calibrated):
    _, cal, _, _, _ = calibrated
    truth = read_truth(cal)
    from recordings.reader import read_header

    isl = dict(read_header(cal).calibration["isl"])
    assert isl.pop("linkage") == truth["isl"]["linkage"] == {
        "serial": "SIM-ISL-7", "drawing_sha256": truth["isl"]["linkage"]["drawing_sha256"]}
    assert isl == nominal_calibration().to_calibration()  # the drawing, never the truth
    assert truth["isl"]["calibration"] == true_calibration(ISL_SEED).to_calibration()
    assert truth["isl"]["calibration"] != isl
    # tenths of mm / degree, a few % gain
    dev = truth["isl"]["deviations"]
    assert 0.01 < max(abs(dev[f"link{j}.a_mm"]) for j in range(1, 7)) < 0.6
    gains = [abs(dev[f"pot{j}.gain_V_per_rad"]) / nominal_calibration().potentiometers.gain_V_per_rad[j - 1]
             for j in range(1, 7)]
    assert 0.005 < max(gains) < 0.06


def test_without_isl_seed_the_instrument_is_the_drawing():
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from acquisition.simulate import prepare_simulation

    plan = ProtocolPlan(settle_s=1, baseline_s=0.5, hold_s=1, recovery_s=0.5, repeats=1, load_order=(0,))
    for noise in ("paper", "none"):
        prep = prepare_simulation(SimulationOptions(rate_hz=50, plan=plan, noise=noise))
        assert "isl" not in prep.truth and "linkage" not in prep.calibration["isl"]
        assert prep.calibration["isl"] == nominal_calibration().to_calibration()
        assert prep.rig.isl.to_calibration() == prep.calibration["isl"]


def test_with_adc_noise_the_calibrated_linkage_is_at_the_noise_floor(calibrated):
    """Held-out stations read through the same noisy volts: the calibrated linkage's pose error is
    within 1.5x the true linkage's (the noise floor); the drawing's is far worse."""
    _, cal, _, doc, report = calibrated
    cs = read_calibration_session(str(cal))
    _, held = split_stations(cs.stations.n)
    st = cs.stations.take(held)
    true_isl = ISLCalibration.from_calibration(read_truth(cal)["isl"]["calibration"])
    calib = ISLCalibration.from_calibration(doc["isl"])
    floor = pose_error_summary(pose_residuals(true_isl, st.volts, st.T_fixture))
    mine = pose_error_summary(pose_residuals(calib, st.volts, st.T_fixture))
    nominal = pose_error_summary(pose_residuals(cs.nominal, st.volts, st.T_fixture))
    print(f"held-out RMS: true {floor['rms_mm']:.4f} mm {floor['rms_deg']:.4f} deg, calibrated "
          f"{mine['rms_mm']:.4f} mm {mine['rms_deg']:.4f} deg, nominal {nominal['rms_mm']:.3f} mm "
          f"{nominal['rms_deg']:.3f} deg")
    assert 0 < floor["rms_mm"] < 0.1
    assert mine["rms_mm"] <= 1.5 * floor["rms_mm"] and mine["rms_deg"] <= 1.5 * floor["rms_deg"]
    assert nominal["rms_mm"] > 20 * floor["rms_mm"] and nominal["rms_deg"] > 20 * floor["rms_deg"]
    # the file reports the same numbers, and the report names what it left out and why
    assert doc["fit"]["pose_error"]["held_out"]["calibrated"]["rms_mm"] == pytest.approx(mine["rms_mm"])
    assert doc["fit"]["identifiability"]["kept"] == 36 and len(doc["fit"]["not_identifiable"]) == 12
    assert 0.5 < doc["fit"]["reduced_chi2"] < 2.0  # the whitening matches the noise
    assert "link1.theta_offset_rad: dependent on pot1.offset_V" in report
    assert all(r["se"] > 0 for r in doc["fit"]["parameters"])


def test_end_to_end_k_knee_with_the_calibration(knee_recordings, calibrated):
    """The uncalibrated linkage biases K_knee; the calibrated one is within 2% of the true
    linkage's result (scale-balanced relative Frobenius), and simulate --calibration records
    what identify --calibration applies."""
    import kneerig

    plain, with_cal, true_doc, _, _ = knee_recordings
    cal_file = calibrated[2]
    K_true = kneerig.identify(plain, calibration=true_doc, **WINDOW).K_knee
    K_nominal = kneerig.identify(plain, **WINDOW).K_knee
    K_cal = kneerig.identify(plain, calibration=cal_file, **WINDOW).K_knee
    bias, err = scale_balanced_error(K_nominal, K_true), scale_balanced_error(K_cal, K_true)
    print(f"K_knee vs the true linkage's: nominal {bias:.1%}, calibrated {err:.3%}")
    assert bias > 0.10
    assert err < 0.02
    # the recording written with --calibration holds the file's linkage; identify uses it as is
    K_rec = kneerig.identify(with_cal, **WINDOW).K_knee
    np.testing.assert_array_equal(K_rec, K_cal)


def test_calibration_record_written_by_simulate(knee_recordings, calibrated):
    _, with_cal, _, _, _ = knee_recordings
    from recordings.reader import read_header

    isl = read_header(with_cal).calibration["isl"]
    doc = calibrated[3]
    assert isl["linkage"] == doc["linkage"]
    assert {k: isl[k] for k in doc["isl"]} == doc["isl"]
    assert isl["calibrated"]["format"] == "kneerig.isl_calibration.v1"


# --------------------------------------------------------------------------------------------
# bad sessions and files: one line, exit 2
# --------------------------------------------------------------------------------------------
def test_too_few_poses(tmp_path):
    cal = tmp_path / "few.mcap"
    assert run("simulate-calibration", "--out", cal, "--poses", "10", "--rate", "20",
               "--isl-seed", "7")[0] == 0
    code, _, err = run("calibrate", cal)
    assert code == 2 and "10 fixture poses" in one_line_error(err) and "at least 15" in err


def test_a_session_that_names_no_linkage(tmp_path):
    cal = tmp_path / "nominal.mcap"
    assert run("simulate-calibration", "--out", cal, "--poses", "15", "--rate", "10")[0] == 0
    code, _, err = run("calibrate", cal)
    assert code == 2 and "names no linkage" in one_line_error(err)


def test_a_pose_outside_the_workspace(tmp_path):
    from acquisition.isl_tolerance import fixture_poses

    poses = fixture_poses(16)
    poses[3, :3, 3] = [400.0, 0.0, 0.0]  # 400 mm away: beyond the linkage's reach
    fixture = tmp_path / "fixture.json"
    fixture.write_text(json.dumps({"format": "kneerig.isl_fixture.v1", "name": "bad jig",
                                   "poses": poses.tolist()}))
    code, _, err = run("simulate-calibration", "--out", tmp_path / "c.mcap", "--fixture",
                       fixture, "--isl-seed", "7", "--rate", "20")
    assert code == 2 and "fixture station 3 is outside the ISL's workspace" in one_line_error(err)
    assert not (tmp_path / "c.mcap").exists()
    # a session from elsewhere with such a station: the fit refuses it as well
    nominal = nominal_calibration()
    v = np.full((16, 6), 5.0)
    st = Stations(index=np.arange(16), T_fixture=poses, volts=v, volts_se=np.zeros_like(v),
                  n_samples=np.full(16, 10))
    with pytest.raises(CalibrationError, match="fixture station 3 is outside"):
        check_stations(st, nominal)


def test_a_saturated_potentiometer(tmp_path):
    """Pot 3 mis-wired (its offset at 9.9 V): it reads the ADC's top rail at some stations."""
    nominal = nominal_calibration()
    p = nominal.potentiometers
    offset = p.offset_V.copy()
    offset[2] = 9.9
    faulty = ISLCalibration(geometry=true_calibration(7).geometry,
                            potentiometers=Potentiometers(offset_V=offset, gain_V_per_rad=p.gain_V_per_rad,
                                                          quadratic_V_per_rad2=p.quadratic_V_per_rad2))
    cal = tmp_path / "sat.mcap"
    write_calibration_session(str(cal), CalibrationSessionOptions(poses=20, rate_hz=20, isl_seed=7),
                              true_isl=faulty)
    code, _, err = run("calibrate", cal)
    line = one_line_error(err)
    assert code == 2 and "potentiometer pot_3 is saturated" in line


def test_a_calibration_file_for_another_linkage(calibrated, knee_recordings, tmp_path):
    plain = knee_recordings[0]
    doc = dict(calibrated[3])
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**doc, "linkage": {**doc["linkage"], "serial": "SIM-ISL-8"}}))
    code, _, err = run("identify", plain, "--calibration", other, *IDENTIFY)
    assert code == 2 and "is for linkage SIM-ISL-8" in one_line_error(err) and "SIM-ISL-7" in err
    drawing = tmp_path / "drawing.json"
    drawing.write_text(json.dumps({**doc, "linkage": {**doc["linkage"], "drawing_sha256": "0" * 64}}))
    code, _, err = run("replay", plain, "--calibration", drawing, "--save", tmp_path / "r.rrd")
    assert code == 2 and "drawing 000000000000" in one_line_error(err)
    # simulate: the simulated linkage must be the file's
    code, _, err = run("simulate", "--out", tmp_path / "x.mcap", "--isl-seed", "8",
                       "--calibration", calibrated[2], *PROTOCOL)
    assert code == 2 and "SIM-ISL-8" in one_line_error(err)
    assert not (tmp_path / "x.mcap").exists()
    # a recording that names no linkage (the reference recording's kind) refuses it too
    code, _, err = run("simulate", "--out", tmp_path / "y.mcap", "--calibration", calibrated[2],
                       *PROTOCOL)
    assert code == 2 and "names no linkage" in one_line_error(err)


@pytest.mark.parametrize("edit,expect", [
    (lambda d: {**d, "format": "kneerig.isl_calibration.v9"}, "a newer kneerig"),
    (lambda d: {k: v for k, v in d.items() if k != "linkage"}, "lacks its 'linkage'"),
    (lambda d: {**d, "isl": {**d["isl"], "dh": d["isl"]["dh"][:5]}}, "6 DH links"),
])
def test_a_bad_calibration_file(calibrated, knee_recordings, tmp_path, edit, expect):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(edit(calibrated[3])))
    code, _, err = run("identify", knee_recordings[0], "--calibration", bad, *IDENTIFY)
    assert code == 2 and expect in one_line_error(err)


def test_an_isl_calibration_file_replaces_only_the_isl_part(calibrated, knee_recordings):
    """replay/identify's resolution: the file's linkage, the recording's load cell."""
    from reduction.calibration import Calibration, load_calibration_file, resolve_calibration

    plain, _, _, calib, _ = knee_recordings
    cal = resolve_calibration(load_calibration_file(calibrated[2]), calib, where="the recording")
    assert cal.isl.to_calibration() == calibrated[3]["isl"]
    rec = Calibration.from_dict(calib)
    np.testing.assert_array_equal(cal.load_cell.matrix_wrench_per_V, rec.load_cell.matrix_wrench_per_V)


def test_identify_and_calibrate_refuse_each_other_s_recordings(calibrated, knee_recordings):
    code, _, err = run("identify", calibrated[1])
    assert code == 2 and "is an ISL calibration session" in one_line_error(err)
    code, _, err = run("calibrate", knee_recordings[0])
    assert code == 2 and "is not an ISL calibration session" in one_line_error(err)
    code, _, err = run("calibrate", calibrated[1], "--parameters", "link7.a_mm")
    assert code == 2 and "unknown ISL parameter(s) link7.a_mm" in one_line_error(err)


def test_a_wrong_station_is_refused_and_a_loose_one_warned_about():
    """Station 2 read where station 3 is: refused (one line). Station 2 docked 2 mm off its
    certified pose: the fit cannot make the residuals the readings' noise, and says so."""
    from acquisition.isl_tolerance import fixture_poses, station_angles
    from reduction.isl_calibration import fit_isl

    true_isl = true_calibration(7)
    T = fixture_poses(20)
    theta, _ = station_angles(true_isl, T)
    v = true_isl.potentiometers.volts_from_theta(theta)
    se = np.full_like(v, 1e-4)
    swapped = v.copy()
    swapped[2] = v[3]
    st = Stations(index=np.arange(20), T_fixture=T, volts=swapped, volts_se=se, n_samples=np.full(20, 100))
    with pytest.raises(CalibrationError, match="fixture station 2: the linkage reads"):
        check_stations(st, nominal_calibration())
    loose = T.copy()
    loose[2, :3, 3] += [2.0, 0.0, 0.0]
    st = Stations(index=np.arange(20), T_fixture=loose, volts=v, volts_se=se, n_samples=np.full(20, 100))
    fit = fit_isl(st, nominal_calibration())
    assert any("fixture station 2" in w and "reduced chi^2" in w for w in fit.warnings), fit.warnings


def test_noise_free_session_through_the_recording(tmp_path):
    """simulate-calibration --noise none, read back from the MCAP: the calibrated linkage reads
    the held-out stations as the true one does (the session's volts are the exact ones)."""
    cal, out = tmp_path / "exact.mcap", tmp_path / "exact.json"
    assert run("simulate-calibration", "--out", cal, "--noise", "none", "--isl-seed", "9",
               "--poses", "20", "--rate", "10", "--station-s", "0.3", "--move-s", "0.2")[0] == 0
    assert run("calibrate", cal, "--out", out)[0] == 0
    doc = json.loads(out.read_text())
    held = doc["fit"]["pose_error"]["held_out"]
    assert held["calibrated"]["max_mm"] < 1e-8 and held["calibrated"]["max_deg"] < 1e-8
    assert held["nominal"]["rms_mm"] > 1.0
    true_isl = ISLCalibration.from_calibration(read_truth(cal)["isl"]["calibration"])
    import kneerig

    api_doc = kneerig.calibrate_isl(cal)  # the API's fit is the command's
    assert api_doc["isl"] == doc["isl"] and api_doc["linkage"] == doc["linkage"]
    for j in range(5):  # a1..a5: no mount absorbs them, so they are the true linkage's
        assert doc["isl"]["dh"][j]["a_mm"] == pytest.approx(true_isl.geometry.links[j].a_mm, abs=1e-8)
