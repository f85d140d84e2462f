"""recordings.simvitro: trials written by bench/simvitro_fixture.py (npTDMS), read back."""

from __future__ import annotations

import configparser
import hashlib
import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
from nptdms import TdmsFile

from bench import simvitro_fixture as fx
from recordings import simvitro as sv
from kneerig.errors import BadFileError


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    root = tmp_path_factory.mktemp("sv")
    folder, arrays = fx.write_trial(root, "017_AP laxity_30degrees", fx.FixtureKnee(), 30.0, "AP",
                                    noise=True, seed=4)
    return folder, arrays


def _independent_offset(project: Path) -> np.ndarray:
    with zipfile.ZipFile(project) as z:
        text = z.read("State.cfg").decode("latin-1")
    cfg = configparser.RawConfigParser()
    cfg.read_string(text)
    raw = cfg.get("Knee JCS", "Position Offset (m,rad)").strip('"')
    return np.array(raw.split(">", 1)[1].split(), dtype=float)


def test_offsets_restored_units_converted_provenance(trial):
    folder, arrays = trial
    tdms_path = folder / "Data" / f"{folder.name}_main_processed.tdms"
    project = folder / "Configuration" / "Project.sVprj"
    rec = sv.read_trial(folder)
    off = _independent_offset(project)
    assert not np.allclose(off, 0)
    f = TdmsFile.read(str(tdms_path))
    kin = np.column_stack([f["State.Knee JCS"][c][:] for c in fx.KIN])
    loads = np.column_stack([f["State.JCS Load"][c][:] for c in fx.LOADS])
    # absolute = relative + offset; m -> mm exactly, deg -> rad
    np.testing.assert_array_equal(rec.jcs[:, :3], kin[:, :3] + off[:3] * 1000.0)
    np.testing.assert_allclose(rec.jcs[:, 3:], kin[:, 3:] * math.pi / 180.0 + off[3:], rtol=0, atol=1e-14)
    np.testing.assert_allclose(rec.jcs, arrays["jcs_abs"], rtol=0, atol=1e-9)  # the truth
    np.testing.assert_array_equal(rec.offset[:3], off[:3] * 1000.0)
    np.testing.assert_array_equal(rec.offset[3:], off[3:])
    # loads: N and N m -> N mm; generalized force = minus the oppositely named channel
    np.testing.assert_allclose(rec.loads[:, :3], loads[:, :3], rtol=0, atol=0)
    np.testing.assert_allclose(rec.loads[:, 3:], loads[:, 3:] * 1000.0, rtol=1e-15)
    np.testing.assert_allclose(rec.f_gen[:, 1], -loads[:, 1], rtol=0, atol=0)  # posterior = -anterior drawer
    np.testing.assert_allclose(rec.f_gen[:, 5], -loads[:, 5] * 1000.0, rtol=1e-15)  # internal = -external
    # the commanded posterior load is the truth profile
    np.testing.assert_allclose(rec.f_gen_commanded[:, 1], arrays["f5"][:, 1], rtol=0, atol=1e-12)
    # time = running sum of dt (ms)
    np.testing.assert_allclose(rec.time_s, np.cumsum(arrays["dt_ms"]) / 1000.0, rtol=1e-15)
    assert rec.flexion_deg == pytest.approx(30.0, abs=0.01)
    assert rec.side == "right" and not rec.warnings
    assert rec.sources == {str(project): hashlib.sha256(project.read_bytes()).hexdigest(),
                           str(tdms_path): hashlib.sha256(tdms_path.read_bytes()).hexdigest()}


def test_bare_tdms_with_state_cfg_reads_the_same(trial, tmp_path):
    folder, _ = trial
    tdms_path = folder / "Data" / f"{folder.name}_main_processed.tdms"
    state = tmp_path / "State.cfg"
    with zipfile.ZipFile(folder / "Configuration" / "Project.sVprj") as z:
        state.write_bytes(z.read("State.cfg"))
    a = sv.read_trial(folder)
    b = sv.read_trial(tdms_path, state_cfg=state, side="right")
    np.testing.assert_array_equal(a.jcs, b.jcs)
    assert b.name == folder.name
    assert str(state) in b.sources
    with pytest.raises(BadFileError, match="State.cfg"):
        sv.read_trial(tdms_path)


def test_holds_from_commanded_and_from_measured(tmp_path):
    knee = fx.FixtureKnee()
    folder, _ = fx.write_trial(tmp_path, "t_cmd", knee, 60.0, "IE", noise=True, seed=2)
    folder2, _ = fx.write_trial(tmp_path, "t_meas", knee, 60.0, "IE", noise=True, seed=2,
                                commanded=False)
    period = 1.5 + 0.5
    n_levels = len(fx.PROTOCOL["IE"][1])
    true = [(k * period, k * period + 1.5) for k in range(2 * n_levels + 1)]
    for rec, source in ((sv.read_trial(folder), "commanded"), (sv.read_trial(folder2), "measured")):
        assert [h.source for h in rec.holds] == [source] * len(true)
        assert len(rec.ramps) == len(true) - 1
        for h, (a, b) in zip(rec.holds, true):
            t_win = rec.time_s[h.window_i0:h.i1]
            # the end-of-hold window lies inside the true hold (times are the dt running sum)
            assert a - 1e-9 <= t_win[0] - 0.01 and t_win[-1] - 0.01 <= b + 1e-9, (h, a, b)
            assert t_win[-1] - t_win[0] >= 0.3
    assert sv.read_trial(folder2).commanded is None


def test_left_knee_mirrors(tmp_path):
    knee = fx.FixtureKnee()
    right, _ = fx.write_trial(tmp_path, "r", knee, 30.0, "IE", side="right")
    left, _ = fx.write_trial(tmp_path, "l", knee, 30.0, "IE", side="left")
    r, l = sv.read_trial(right), sv.read_trial(left)
    assert (r.side, l.side) == ("right", "left")
    # clinical coordinates of the mirror-image knee are the same channels ...
    np.testing.assert_array_equal(l.q_gen, r.q_gen)
    # ... and the pose in kneerig's right-handed axes is the sagittal mirror image
    M = np.diag([1.0, -1.0, 1.0, 1.0])
    np.testing.assert_allclose(l.poses(), M @ r.poses() @ M, rtol=0, atol=1e-12)
    from acquisition.rigid import q_from_pose

    ql, qr = q_from_pose(l.poses()), q_from_pose(r.poses())
    np.testing.assert_allclose(ql, qr * np.array([1, -1, 1, -1, 1, -1]), rtol=0, atol=1e-12)
    # --side overrides Setup.cfg, with a warning
    o = sv.read_trial(left, side="right")
    assert o.side == "right" and any("overrides" in w for w in o.warnings)


def test_convention_override(trial, tmp_path):
    folder, _ = trial
    doc = json.loads(json.dumps(sv.DEFAULT_CONVENTION))
    doc["coordinates"]["posterior"] = ["Knee JCS Posterior", -1]
    doc["loads"]["posterior"] = ["JCS Load Anterior Drawer", 1]
    path = tmp_path / "conv.json"
    path.write_text(json.dumps(doc))
    a = sv.read_trial(folder)
    b = sv.read_trial(folder, convention=sv.load_convention(path))
    np.testing.assert_array_equal(b.q_gen[:, 1], -a.q_gen[:, 1])
    np.testing.assert_array_equal(b.f_gen[:, 1], -a.f_gen[:, 1])
    np.testing.assert_array_equal(b.q_gen[:, 0], a.q_gen[:, 0])
    doc["loads"]["medial"] = ["JCS Load Anterior Drawer", 1]  # a channel used twice
    path.write_text(json.dumps(doc))
    with pytest.raises(BadFileError, match="twice"):
        sv.load_convention(path)


BAD = fx.BAD_TRIALS


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line(case, tmp_path):
    kwargs, damage, pattern = BAD[case]
    folder, _ = fx.write_trial(tmp_path, "bad", fx.FixtureKnee(), 0.0, "AP", hold_s=0.6,
                               ramp_s=0.2, **kwargs)
    if damage:
        damage(folder)
    with pytest.raises(sv.SimVitroError, match=pattern) as info:
        sv.read_trial(folder)
    msg = str(info.value)
    assert "\n" not in msg and str(folder) in msg
    assert isinstance(info.value, BadFileError)


def test_tdms_lead_in_walk_counts_segments(trial):
    folder, _ = trial
    data = (folder / "Data" / f"{folder.name}_main_processed.tdms").read_bytes()
    assert sv.check_tdms_segments(data, "x") == 2
    with pytest.raises(sv.SimVitroError, match="lead-in"):
        sv.check_tdms_segments(data + data[:10], "x")


def test_load_motion_lag_found_and_corrected(tmp_path):
    """An injected 40 ms lag of the kinematics is found within 5 ms; --shift-ms removes it."""
    from reduction import laxity

    knee = fx.FixtureKnee()
    lagged, clean = [], []
    for k, protocol in enumerate(fx.PROTOCOL):
        a, _ = fx.write_trial(tmp_path, f"lag_{protocol}", knee, 30.0, protocol, noise=True, seed=k, lag_ms=40.0)
        b, _ = fx.write_trial(tmp_path, f"clean_{protocol}", knee, 30.0, protocol, noise=True, seed=k)
        lagged.append(a)
        clean.append(b)
    for folder in lagged:
        rec = sv.read_trial(folder)
        assert rec.lag_ms == pytest.approx(40.0, abs=5.0)
        assert any("--shift-ms" in w for w in rec.warnings)
        fixed = sv.read_trial(folder, shift_ms=40.0)
        assert fixed.lag_ms == pytest.approx(0.0, abs=5.0) and not fixed.warnings
        assert fixed.shift_ms == 40.0
        np.testing.assert_allclose(fixed.jcs - fixed.jcs_relative, np.tile(fixed.offset, (fixed.n_samples, 1)),
                                   rtol=0, atol=1e-12)
    for folder in clean:
        rec = sv.read_trial(folder)
        assert rec.lag_ms == pytest.approx(0.0, abs=5.0) and not rec.warnings
    K_clean = laxity.identify_laxity([sv.read_trial(f) for f in clean]).flexion[0].K
    K_fixed = laxity.identify_laxity([sv.read_trial(f, shift_ms=40.0) for f in lagged]).flexion[0].K
    d = 1 / np.sqrt(np.diag(K_clean))
    err = np.linalg.norm(d[:, None] * (K_fixed - K_clean) * d) / np.linalg.norm(d[:, None] * K_clean * d)
    assert err < 0.01


def test_holds_ignore_the_position_controlled_flexion_moment():
    """Flexion is held by position: its moment may vary at will without breaking a hold."""
    rate = 100.0
    load = fx.load_profile((25.0, -25.0), rate_hz=rate, hold_s=1.0, ramp_s=0.3)
    n = load.size
    t = (np.arange(n) + 1) / rate
    f = np.zeros((n, 6))
    f[:, 1] = load
    f[:, 3] = 500.0 * np.sin(2 * np.pi * t / 0.7)  # a wildly varying flexion moment (N mm)
    for commanded in (True, False):
        holds, ramps = sv.detect_holds(t, f, commanded=commanded)
        assert len(holds) == 5 and len(ramps) == 4, commanded


# --------------------------------------------------------------------------------------------
# variants of the public material: accepted, each with a warning naming it
# --------------------------------------------------------------------------------------------
def _nan_first_commanded(arrays, k=5):
    arrays["cmd_channels"] = arrays["cmd_channels"].copy()
    arrays["cmd_channels"][:k] = np.nan


def _first_dt_zero(arrays):
    arrays["dt_ms"] = arrays["dt_ms"].copy()
    arrays["dt_ms"][0] = 0.0


VARIANTS = {  # case -> (write_trial keyword arguments, the warning's words)
    "[JCS] section": (dict(state=fx.state_cfg_text(fx.FixtureKnee().offset_m_rad).replace(
        "[Knee JCS]", "[JCS]")), r"\[JCS\]"),
    "NI_UnitDescription": (dict(unit_property="NI_UnitDescription"), "NI_UnitDescription"),
    "first Actual dt 0": (dict(edit=_first_dt_zero), "first Actual dt is 0"),
    "NaN first commanded": (dict(edit=_nan_first_commanded), "Kinetics.JCS.Desired are NaN"),
}


@pytest.mark.parametrize("case", list(VARIANTS))
def test_public_file_variants_accepted_with_a_named_warning(case, tmp_path):
    kw, words = VARIANTS[case]
    knee = fx.FixtureKnee()
    ref_folder, arrays = fx.write_trial(tmp_path / "ref", "t", knee, 30.0, "AP")
    folder, _ = fx.write_trial(tmp_path / "v", "t", knee, 30.0, "AP", **kw)
    ref, rec = sv.read_trial(ref_folder), sv.read_trial(folder)
    assert not ref.warnings
    assert len(rec.warnings) == 1 and __import__("re").search(words, rec.warnings[0]), rec.warnings
    # the same trial otherwise: absolute kinematics and the holds' loads (the truth)
    np.testing.assert_allclose(rec.jcs, arrays["jcs_abs"], rtol=0, atol=1e-9)
    assert len(rec.holds) == len(ref.holds) == 13
    if case == "first Actual dt 0":
        assert rec.time_s[0] == 0.0
        np.testing.assert_allclose(np.diff(rec.time_s), arrays["dt_ms"][1:] / 1000.0, rtol=1e-12)
    if case == "NaN first commanded":
        assert np.all(np.isfinite(rec.commanded))
        assert rec.holds[0].i0 >= 5  # no hold before the controller runs
    for h, g in zip(rec.holds[1:], ref.holds[1:]):
        np.testing.assert_allclose(rec.hold_means(h)["f_commanded"], ref.hold_means(g)["f_commanded"],
                                   rtol=0, atol=1e-9)


def test_variants_beyond_what_is_tolerated_stay_refused(tmp_path):
    knee = fx.FixtureKnee()
    cases = {
        "NaN after the first samples": (dict(edit=lambda a: a["cmd_channels"].__setitem__((50, 1), np.nan)),
                                        "non-finite"),
        "a dt of 0 later": (dict(edit=lambda a: a["dt_ms"].__setitem__(20, 0.0)), "non-positive"),
        "NI_UnitDescription wrong": (dict(unit_property="NI_UnitDescription",
                                          units={("State.Knee JCS", "Knee JCS Medial"): "cm"}),
                                     "NI_UnitDescription 'cm', expected 'mm'"),
        "offset in neither section": (dict(state="[Other]\nPosition Offset (m,rad) = \"<size(s)=6> 0 0 0 0 0 0\"\n"),
                                      r"no \[Knee JCS\] section \(nor \[JCS\]\)"),
    }
    for name, (kw, words) in cases.items():
        folder, _ = fx.write_trial(tmp_path / name.replace(" ", "_"), "t", knee, 30.0, "AP", **kw)
        with pytest.raises(BadFileError, match=words):
            sv.read_trial(folder)


# --------------------------------------------------------------------------------------------
# the lag: its standard error, a warning only when significant
# --------------------------------------------------------------------------------------------
def test_lag_warning_no_false_alarm_and_30_ms_found(tmp_path):
    """No lag injected: 0 warnings over 18 noisy trials (two ramp speeds, three protocols, every
    angle); 30 ms injected: found in every one, within 3 standard errors and 3 ms."""
    knee = fx.FixtureKnee()
    false_alarms, found, z = 0, 0, []
    n = 0
    for k in range(18):
        protocol = list(fx.PROTOCOL)[k % 3]
        timing = dict(hold_s=1.0, ramp_s=0.3) if k % 2 else dict(hold_s=1.5, ramp_s=1.0)
        flex = fx.FLEXIONS_DEG[k % 4]
        clean, _ = fx.write_trial(tmp_path, f"c{k}", knee, flex, protocol, noise=True, seed=300 + k, **timing)
        lagged, _ = fx.write_trial(tmp_path, f"l{k}", knee, flex, protocol, noise=True, seed=300 + k,
                                   lag_ms=30.0, **timing)
        a, b = sv.read_trial(clean), sv.read_trial(lagged)
        false_alarms += any("lag the loads" in w for w in a.warnings)
        found += any("lag the loads" in w and __import__("re").search(r"--shift-ms (29|30|31)\b", w)
                     for w in b.warnings)
        assert a.lag_se_ms is not None and a.lag_se_ms > 0
        assert abs(b.lag_ms - 30.0) < max(3.0 * b.lag_se_ms, 0.5) or abs(b.lag_ms - 30.0) < 3.0
        z.append(a.lag_ms / a.lag_se_ms)
        n += 1
    assert false_alarms == 0, f"{false_alarms} of {n}"
    assert found == n
    assert np.std(z) > 0.1  # the estimates do scatter: the no-alarm count is not by construction


def test_lag_estimate_significance_rule():
    est = sv.LagEstimate(lag_ms=25.0, se_ms=10.0, n_segments=8, dof="posterior")
    assert not est.significant()  # 2.5 SE
    assert sv.LagEstimate(lag_ms=31.0, se_ms=10.0, n_segments=8, dof="posterior").significant()
    assert not sv.LagEstimate(lag_ms=9.0, se_ms=0.1, n_segments=8, dof="posterior").significant()
    assert sv.LagEstimate(lag_ms=-40.0, se_ms=None, n_segments=1, dof="posterior").significant()


# --------------------------------------------------------------------------------------------
# absurd values: one line naming the channel
# --------------------------------------------------------------------------------------------
def test_absurd_dt_and_kinematics_refused_by_name(tmp_path):
    knee = fx.FixtureKnee()

    def huge_dt(a):
        a["dt_ms"] = a["dt_ms"].copy()
        a["dt_ms"][40] = 1e12

    def huge_kin(a):
        a["kin_channels"] = a["kin_channels"] * 1e300

    def long_dt(a):  # every step under an hour, but 50 minutes each: beyond 30 days in all
        a["dt_ms"] = np.full_like(a["dt_ms"], 3_000_000.0)

    for name, edit, words in (("dt", huge_dt, "Actual dt is 1e+12 ms at sample 40"),
                              ("long", long_dt, "Actual dt sums to {:.3g} days, above 30"),
                              ("kin", huge_kin, "State.Knee JCS/Knee JCS Medial reaches")):
        folder, arrays = fx.write_trial(tmp_path / name, "t", knee, 30.0, "AP", edit=edit)
        days = arrays["dt_ms"].sum() / 86_400_000.0  # (the samples' count sets the sum)
        with pytest.raises(BadFileError, match=words.format(days).replace("+", "[+]")):
            sv.read_trial(folder)
