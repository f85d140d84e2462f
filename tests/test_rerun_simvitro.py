"""rerun replay of imported simVITRO recordings (JCS, loads, holds, laxity curves) and the JCS
plots of our own recordings' replay, read back with rerun's own reader (tests/helpers.py read_rrd)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import simvitro_fixture as fx
from kneerig.testing import run
from bench.common import read_rrd, rrd_timed

NS = 1_000_000_000


def timed(entities, entity, name="Scalars:scalars"):
    t, vals = rrd_timed(entities, entity, name)
    return t, np.array(vals, dtype=float)


def static_points(entities, entity, name):
    for static, rb in entities[entity]:
        if static and name in rb.schema.names:
            return rb.column(name).to_pylist()[0]
    raise KeyError(entity)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    d = tmp_path_factory.mktemp("rr_sv")
    knee = fx.FixtureKnee()
    folders, arrays = [], []
    for k, (flex, prot) in enumerate(((30.0, "AP"), (30.0, "IE"), (60.0, "AP"))):
        folder, a = fx.write_trial(d / "trials", f"{k:03d}_{prot}_{int(flex)}", knee, flex, prot,
                                   hold_s=0.8, ramp_s=0.2)
        folders.append(folder)
        arrays.append(a)
    rec = d / "imp.mcap"
    assert run("import", "simvitro", *map(str, folders), "--out", str(rec)).returncode == 0
    out = d / "imp.rrd"
    assert run("replay", str(rec), "--save", str(out), "--full-rate").returncode == 0
    return knee, folders, arrays, rec, read_rrd(out)


def test_imported_entities(imported):
    *_, ents = imported
    for e in ("/timeseries/jcs/translation_mm", "/timeseries/jcs/rotation_deg",
              "/timeseries/loads/force_N/measured", "/timeseries/loads/force_N/commanded",
              "/timeseries/loads/moment_Nm/measured", "/timeseries/loads/moment_Nm/commanded",
              "/timeseries/holds/state", "/timeseries/flexion_angle_deg", "/events",
              "/laxity/flexion_30deg/posterior/holds", "/laxity/flexion_30deg/internal_rotation/holds",
              "/laxity/flexion_60deg/posterior/holds", "/laxity/flexion_30deg/posterior/tangent"):
        assert e in ents, e
    assert "/laxity/flexion_60deg/internal_rotation/holds" not in ents  # not loaded at 60


def test_imported_jcs_and_loads_are_the_written_channels(imported):
    knee, folders, arrays, rec, ents = imported
    t, tr = timed(ents, "/timeseries/jcs/translation_mm")
    _, rot = timed(ents, "/timeseries/jcs/rotation_deg")
    _, cmd = timed(ents, "/timeseries/loads/force_N/commanded")
    _, meas_m = timed(ents, "/timeseries/loads/moment_Nm/measured")
    jcs_true = np.vstack([a["jcs_abs"] for a in arrays])
    assert tr.shape == (jcs_true.shape[0], 3)
    np.testing.assert_allclose(tr, jcs_true[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rot, np.degrees(jcs_true[:, 3:]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(cmd, np.vstack([a["cmd_channels"][:, :3] for a in arrays]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(meas_m, np.vstack([a["load_channels"][:, 3:] for a in arrays]),
                               rtol=1e-12, atol=1e-12)
    # trials follow one another 1 s apart on the session timeline
    n0 = arrays[0]["n"]
    assert t[n0] - t[n0 - 1] == pytest.approx(1.0, abs=1e-9)


def test_hold_state_marks_every_hold(imported):
    *_, ents = imported
    _, v = timed(ents, "/timeseries/holds/state")
    # 13 holds per trial (6 levels: 0, L1, 0, ..., 0), three transitions of two points each
    assert v.size == 3 * 13 * 3 * 2
    assert set(np.unique(v)) == {0.0, 1.0, 2.0}


def test_laxity_points_lie_on_the_true_compliance(imported):
    knee, *_, ents = imported
    pts = np.array(static_points(ents, "/laxity/flexion_30deg/posterior/holds", "Points2D:positions"))
    C = np.linalg.inv(knee.stiffness(30.0))
    j = fx.DOFS.index("posterior")
    neutral = knee.neutral(30.0)[1]
    levels = {0.0, 25.0, 50.0, -25.0, -50.0, 90.0, -90.0}
    assert {round(x, 4) for x in pts[:, 0]} <= levels
    # Points2D positions are float32 in rerun: 1e-6 relative
    np.testing.assert_allclose(pts[:, 1], neutral + C[j, j] * pts[:, 0], rtol=1e-6, atol=1e-6)
    pts_ie = np.array(static_points(ents, "/laxity/flexion_30deg/internal_rotation/holds",
                                    "Points2D:positions"))
    k = fx.DOFS.index("internal_rotation")  # x in N m, y in deg
    np.testing.assert_allclose(np.radians(pts_ie[:, 1]),
                               knee.neutral(30.0)[5] + C[k, k] * pts_ie[:, 0] * 1000.0, rtol=1e-6, atol=1e-7)


def test_imported_replay_refuses_calibration(imported, tmp_path):
    *_, rec, _ = imported
    code, _out, err = run("replay", rec, "--save", tmp_path / "x.rrd", "--calibration", rec)
    assert code == 2
    err = err.strip().splitlines()
    assert len(err) == 1 and "--calibration" in err[0]
    assert not (tmp_path / "x.rrd").exists()


def test_our_replay_has_jcs_plots_equal_to_the_api(tmp_path):
    import kneerig

    rec = tmp_path / "ours.mcap"
    assert run("simulate", "--out", str(rec), "--rate", "20", "--noise", "none", "--repeats", "1",
                 "--settle-s", "6", "--recovery-s", "3", "--hold-s", "8", "--loads", "0,3").returncode == 0
    out = tmp_path / "ours.rrd"
    assert run("replay", str(rec), "--save", str(out), "--full-rate").returncode == 0
    ents = read_rrd(out)
    t, tr = timed(ents, "/timeseries/jcs/translation_mm")
    _, rot = timed(ents, "/timeseries/jcs/rotation_deg")
    want = kneerig.open_recording(str(rec)).jcs()
    # at the 3D scene's rows (10 Hz of the 20 Hz rows: every 2nd sample), at their times
    t_all = want.index.to_numpy()
    idx = np.searchsorted(t_all, t)
    np.testing.assert_allclose(t_all[idx], t, rtol=0, atol=1e-9)
    assert len(t) == len(range(0, len(t_all), 2)) and np.allclose(np.diff(idx), 2)
    np.testing.assert_allclose(tr, want.iloc[idx, :3].to_numpy(), rtol=0, atol=1e-7)
    np.testing.assert_allclose(rot, want.iloc[idx, 3:6].to_numpy(), rtol=0, atol=1e-7)
    assert np.ptp(tr[:, 1]) > 0.01 and math.isfinite(float(rot.sum()))  # it moves under load
