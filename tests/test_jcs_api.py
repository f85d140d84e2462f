"""``Recording.jcs()``: Grood–Suntay coordinates of our recordings (against the independent
construction of tests/test_jcs.py) and of imported ones (against the fixture's truth)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import simvitro_fixture as fx
from test_jcs import REPO_REC, _independent_right


@pytest.fixture(scope="module")
def ref():
    import kneerig

    rec = kneerig.open_recording(REPO_REC)
    return rec, rec.jcs()


def test_every_sample_matches_the_independent_construction(ref):
    from recordings import reader
    from recordings import recording_format as rf
    from reduction.calibration import Calibration, compute_femur_tibia

    rec, df = ref
    t_ns, volts = reader.read_all_samples(REPO_REC, rf.TOPIC_ISL)
    assert len(df) == len(volts)
    np.testing.assert_allclose(df.index.to_numpy(), (t_ns - rec.start_ns) / 1e9, rtol=0, atol=1e-12)
    cal = Calibration.from_dict(rec.calibration)
    sel = np.arange(0, len(volts), 61)
    want = _independent_right(compute_femur_tibia(volts[sel], cal.isl))
    got = df.iloc[sel, :6].to_numpy().copy()
    got[:, 3:] = np.radians(got[:, 3:])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert list(df.columns) == ["medial_mm", "posterior_mm", "superior_mm", "flexion_deg",
                                "valgus_deg", "internal_rotation_deg", "series"]
    # the series column follows the series_start events
    ev = rec.events
    starts = ev[ev.kind == "series_start"]
    for t0, name in zip(starts.time_s, starts.series):
        assert df.series[df.index >= t0].iloc[0] == name
    # the equilibrium poses: JCS of T_eq, near the acl_cut/intact rows before the first load
    eq = df.attrs["equilibrium"]
    assert set(eq) == {"intact", "acl_cut"} and all(len(v) == 6 for v in eq.values())


def test_bin_means_equal_a_groupby_of_every_sample(ref):
    rec, df = ref
    binned = rec.jcs(rate_hz=2.0)
    g = df.assign(bin=np.floor(df.index.to_numpy() * 2.0 + 1e-9).astype(int), t=df.index.to_numpy())
    want = g.groupby(["series", "bin"], sort=False).mean(numeric_only=True)
    want = want.sort_values("t")
    assert len(binned) == len(want)
    np.testing.assert_allclose(binned.index.to_numpy(), want.t.to_numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(binned.iloc[:, :6].to_numpy(), want.iloc[:, :6].to_numpy(),
                               rtol=0, atol=1e-9)
    only = rec.jcs(rate_hz=2.0, series="acl_cut")
    assert set(only.series) == {"acl_cut"} and len(only) == int((binned.series == "acl_cut").sum())


def test_bad_arguments(ref):
    from kneerig.errors import BadInputError

    rec, _ = ref
    with pytest.raises(BadInputError, match="rate_hz"):
        rec.jcs(rate_hz=0)
    with pytest.raises(BadInputError, match="not in this recording"):
        rec.jcs(series="nope")


@pytest.mark.parametrize("side", ["right", "left"])
def test_imported_recording_gives_the_absolute_jcs_as_written(tmp_path, side):
    import kneerig
    from kneerig.testing import run

    knee = fx.FixtureKnee()
    arrays, folders = [], []
    for k, (flex, prot) in enumerate(((30.0, "AP"), (60.0, "IE"))):
        folder, a = fx.write_trial(tmp_path, f"{k:03d}_{prot}", knee, flex, prot, side=side,
                                   hold_s=0.6, ramp_s=0.2)
        folders.append(folder)
        arrays.append(a)
    out = tmp_path / "imp.mcap"
    assert run("import", "simvitro", *map(str, folders), "--out", str(out)).returncode == 0
    df = kneerig.open_recording(str(out)).jcs()
    assert list(df.series.unique()) == [f.name for f in folders]
    for folder, a in zip(folders, arrays):
        got = df[df.series == folder.name].iloc[:, :6].to_numpy()
        want = a["jcs_abs"].copy()
        want[:, 3:] *= 180.0 / math.pi
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
    assert df.attrs["imported"] and df.attrs["side"] == side


def test_identify_json_has_the_jcs_of_t_eq_and_of_each_load_response():
    """``jcs`` of ``identify --json``: JCS of T_eq and of T_eq pose(U[:, j]), rebuilt here from
    the document's own T_eq and U with scipy's rotation vector and the independent construction."""
    import kneerig
    from scipy.spatial.transform import Rotation

    doc = kneerig.identify(kneerig.open_recording(REPO_REC)).to_dict()
    block = doc["jcs"]
    assert block["side"] == "right" and block["loads"] == ["fx", "fy", "fz", "mx", "my", "mz"]
    for name, entry in block["series"].items():
        T_eq = np.array(doc["T_eq"][name])
        eq = _independent_right(T_eq[None])[0]
        eq_rep = np.r_[eq[:3], np.degrees(eq[3:])]
        np.testing.assert_allclose(entry["equilibrium"], eq_rep, rtol=0, atol=1e-9)
        U = np.array(doc["U"][name])  # mm / deg, column j = load j
        for j in range(6):
            d = U[:, j]
            P = np.eye(4)
            P[:3, :3] = Rotation.from_rotvec(np.radians(d[3:])).as_matrix()
            P[:3, 3] = d[:3]
            got = _independent_right((T_eq @ P)[None])[0]
            want = np.r_[got[:3], np.degrees(got[3:])] - eq_rep
            np.testing.assert_allclose(entry["load_response"][j], want, rtol=0, atol=1e-8)
