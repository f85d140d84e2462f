"""reduction.laxity on simVITRO trial sets written by bench/simvitro_fixture.py from a known knee."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import simvitro_fixture as fx
from bench.common import scale_balanced_error
from recordings import simvitro as sv
from kneerig import jcs
from reduction import laxity

LOADED = ("posterior", "valgus", "internal_rotation")  # Open Knee(s): AP, VV, IE


def truth(knee: fx.FixtureKnee, flexion_deg: float, loaded=LOADED):
    """Stiffness over the loaded DOFs with the others load-free, and the coupled motion per load."""
    C = np.linalg.inv(knee.stiffness(flexion_deg))
    li = [fx.DOFS.index(d) for d in loaded]
    ui = [i for i in range(5) if i not in li]
    return np.linalg.inv(C[np.ix_(li, li)]), C[np.ix_(ui, li)]


def _read_set(root, knee, **kw):
    return [sv.read_trial(f) for f in fx.write_trial_set(root, knee, **kw)]


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    knee = fx.FixtureKnee()
    return knee, _read_set(tmp_path_factory.mktemp("ideal"), knee)


def test_noise_off_tangent_stiffness_within_1_percent(ideal):
    knee, trials = ideal
    res = laxity.identify_laxity(trials)
    assert [f.flexion_deg for f in res.flexion] == pytest.approx(list(fx.FLEXIONS_DEG), abs=0.01)
    for fs in res.flexion:
        K_true, G_true = truth(knee, fs.flexion_deg)
        assert fs.loaded_dofs == LOADED
        assert fs.coupled_dofs == ("medial", "superior")
        assert fs.n_holds == 3 * 11  # 7 neutral + 4 within 55 N / 3 N m per trial; +-90 N etc. excluded
        assert scale_balanced_error(fs.K, K_true) < 0.01
        np.testing.assert_allclose(fs.K, fs.K.T, rtol=0, atol=0)
        assert np.min(np.linalg.eigvalsh(fs.K)) > 0
        np.testing.assert_allclose(fs.coupling, G_true, rtol=1e-6, atol=1e-12)
    # the stiffness does depend on flexion (the test can tell angles apart)
    K0, K30 = truth(knee, 0.0)[0], truth(knee, 30.0)[0]
    assert scale_balanced_error(K30, K0) > 0.05
    doc = json.loads(json.dumps(res.to_dict()))
    first = doc["flexion"][0]
    assert set(first) >= {"flexion_deg", "loaded_dofs", "K", "K_se", "n_holds"}
    assert np.array(first["K"]).shape == (3, 3) and first["loaded_dofs"] == list(LOADED)


def test_hold_table_points(ideal):
    knee, trials = ideal
    table = laxity.hold_table(trials)
    assert len(table) == 12 * 13
    ap30 = table[(table["trial"] == "004_AP laxity_30degrees") & (table["loaded_dof"] == "posterior")]
    levels = fx.PROTOCOL["AP"][1]
    np.testing.assert_allclose(ap30["load"], levels, rtol=0, atol=1e-9)
    f5 = np.zeros((len(levels), 5))
    f5[:, 1] = levels
    d5 = knee.response(30.0, f5) + knee.neutral(30.0)[[0, 1, 2, 4, 5]]
    cols = ["d_medial_mm", "d_posterior_mm", "d_superior_mm", "d_valgus_rad", "d_internal_rotation_rad"]
    np.testing.assert_allclose(ap30[cols].to_numpy(), d5, rtol=0, atol=1e-9)
    assert list(ap30["in_range"]) == [True, True, True, True, False, False]
    assert (ap30["d_posterior_sd"] < 1e-9).all()


def test_measured_loads_only_gives_the_same_stiffness(tmp_path):
    knee = fx.FixtureKnee()
    trials = _read_set(tmp_path, knee, commanded=False)
    assert all(t.commanded is None for t in trials)
    res = laxity.identify_laxity(trials)
    assert len(res.flexion) == 4
    for fs in res.flexion:
        assert scale_balanced_error(fs.K, truth(knee, fs.flexion_deg)[0]) < 0.01


def test_noise_within_10_percent_and_standard_errors_cover(tmp_path):
    knee = fx.FixtureKnee()
    z, worst = [], 0.0
    for seed in range(5):
        trials = _read_set(tmp_path / str(seed), knee, noise=True, seed=seed, hold_s=1.0, ramp_s=0.3)
        for fs in laxity.identify_laxity(trials).flexion:
            K_true = truth(knee, fs.flexion_deg)[0]
            worst = max(worst, scale_balanced_error(fs.K, K_true))
            assert np.all(fs.K_se > 0)
            z.extend(((fs.K - K_true) / fs.K_se)[np.triu_indices(3)])
    assert worst < 0.10
    assert worst > 1e-4  # the noise is really there
    coverage = np.mean(np.abs(np.array(z)) < 1.96)  # 5 seeds x 4 angles x 6 entries
    assert 0.85 <= coverage <= 0.995, coverage


def test_left_knee_identifies_the_mirrored_stiffness(tmp_path):
    knee = fx.FixtureKnee()
    right = laxity.identify_laxity(_read_set(tmp_path / "r", knee, side="right"))
    left = laxity.identify_laxity(_read_set(tmp_path / "l", knee, side="left"))
    for fr, fl in zip(right.flexion, left.flexion):
        assert fl.side == "left"
        np.testing.assert_allclose(fl.K, fr.K, rtol=1e-12)  # clinical coordinates: the same knee
    # in kneerig's q axes (x anterior, y to the subject's left, z superior) the left knee is the
    # mirror image: derive the small-motion map from the JCS functions by finite differences
    for fs in (right.flexion[0], left.flexion[0]):
        h = 1e-7
        J = np.column_stack([(jcs.jcs_from_q(np.eye(6)[k] * h, side=fs.side)
                              - jcs.jcs_from_q(-np.eye(6)[k] * h, side=fs.side)) / (2 * h)
                             for k in range(6)])  # d jcs / d q
        li = [jcs.JCS_NAMES.index(d) for d in fs.loaded_dofs]
        qi = [int(np.argmax(np.abs(J[i]))) for i in li]
        Jl = J[np.ix_(li, qi)]
        K_q = Jl.T @ fs.K @ Jl
        names, got = fs.q_axes()
        assert names == ("ux", "thx", "thz")
        np.testing.assert_allclose(got, K_q, rtol=1e-6)
    _, Kr = right.flexion[0].q_axes()
    _, Kl = left.flexion[0].q_axes()
    # mirror y -> -y: ux keeps its sign, thx and thz (axial vectors about x, z) flip
    S = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(Kl, S @ Kr @ S, rtol=1e-12)
    assert abs(Kr[0, 2]) > 0.01 * np.sqrt(Kr[0, 0] * Kr[2, 2])  # a coupling that the mirror flips


def test_small_load_range_selects_the_tangent(tmp_path):
    """With a mild nonlinearity the 55 N / 3 N m holds give the tangent better than all holds."""
    knee = fx.FixtureKnee(nonlinearity=0.3)
    trials = _read_set(tmp_path, knee)
    small = laxity.identify_laxity(trials)
    wide = laxity.identify_laxity(trials, max_force_N=100.0, max_moment_Nmm=7000.0)
    for fs, fw in zip(small.flexion, wide.flexion):
        K_true = truth(knee, fs.flexion_deg)[0]
        assert fw.n_holds > fs.n_holds
        assert scale_balanced_error(fs.K, K_true) < scale_balanced_error(fw.K, K_true)


def test_bad_options_and_unidentifiable_data(ideal):
    _, trials = ideal
    from kneerig.errors import BadInputError, SingularDataError

    with pytest.raises(BadInputError, match="max_force_N"):
        laxity.identify_laxity(trials, max_force_N=0.0)
    with pytest.raises(BadInputError, match="no trials"):
        laxity.identify_laxity([])
    # a range that keeps only the neutral holds: no loaded DOF, the angle is skipped with a warning
    res = laxity.identify_laxity(trials[:1], max_force_N=1.0, max_moment_Nmm=1.0)
    assert res.flexion == () and res.warnings
    # loads along one direction only cannot determine a 2x2 compliance
    f = np.column_stack([np.linspace(-50, 50, 9), 2.0 * np.linspace(-50, 50, 9)])
    with pytest.raises(SingularDataError, match="do not determine"):
        laxity.fit_flexion(f, f * 0.1, np.zeros((9, 0)), np.zeros(9, dtype=int))


# --------------------------------------------------------------------------------------------
# loaded DOFs relative to each trial's neutral level: a preload, combined loading
# --------------------------------------------------------------------------------------------
PRELOAD = {"superior": -20.0}  # 20 N compression held on the superior DOF through every trial


def test_preload_noise_free_exact(tmp_path):
    knee = fx.FixtureKnee()
    res = laxity.identify_laxity(_read_set(tmp_path, knee, preload=PRELOAD, hold_s=1.0, ramp_s=0.3))
    assert len(res.flexion) == 4 and not res.warnings
    for fs in res.flexion:
        assert fs.loaded_dofs == LOADED  # the preloaded superior DOF is not loaded
        assert fs.preload == pytest.approx(PRELOAD, abs=1e-9)
        K_true, G_true = truth(knee, fs.flexion_deg)
        assert scale_balanced_error(fs.K, K_true) < 1e-9
        np.testing.assert_allclose(fs.coupling, G_true, rtol=1e-6, atol=1e-12)
    doc = json.loads(json.dumps(res.to_dict()))
    assert doc["flexion"][0]["preload"] == pytest.approx(PRELOAD)


@pytest.mark.parametrize("commanded", [True, False])
def test_preload_noisy_within_3_percent(tmp_path, commanded):
    """Measurement and tracking noise (0.5 N on every load channel, the preloaded one too) and a
    third of the fixture's hold-to-hold scatter: each loaded DOF's stiffness within 3%."""
    knee = fx.FixtureKnee()
    worst = 0.0
    for seed in range(3):
        trials = _read_set(tmp_path / str(seed), knee, preload=PRELOAD, noise=True, seed=seed,
                           commanded=commanded, scatter=0.3)
        for fs in laxity.identify_laxity(trials).flexion:
            assert fs.loaded_dofs == LOADED
            assert fs.preload["superior"] == pytest.approx(-20.0, abs=0.5)
            K_true = truth(knee, fs.flexion_deg)[0]
            worst = max(worst, float(np.max(np.abs(np.diag(fs.K) / np.diag(K_true) - 1))))
    assert 1e-4 < worst < 0.03, worst


def test_combined_loading_is_fitted_and_named(tmp_path):
    """AP trials with an internal torque commanded with the drawer (60 N mm per N) beside the
    plain VV and IE trials: the fit takes the combined holds as they are; the levels table
    leaves them out with a warning naming the DOFs."""
    knee = fx.FixtureKnee()
    trials = []
    for k, protocol in enumerate(fx.PROTOCOL):
        combined = {"internal_rotation": 60.0} if protocol == "AP" else None
        folder, _ = fx.write_trial(tmp_path, f"{k}_{protocol}", knee, 30.0, protocol,
                                   combined=combined, hold_s=1.0, ramp_s=0.3)
        trials.append(sv.read_trial(folder))
    table = laxity.hold_table(trials)
    assert set(table["loaded_dof"]) == {"none", "posterior+internal_rotation", "valgus",
                                        "internal_rotation"}
    (fs,) = laxity.identify_laxity(trials).flexion
    assert fs.loaded_dofs == LOADED
    assert scale_balanced_error(fs.K, truth(knee, 30.0)[0]) < 1e-9
    assert any("combined loading (posterior+internal_rotation)" in w for w in fs.warnings)
    assert {e["dof"] for e in fs.levels} == {"valgus", "internal_rotation"}


# --------------------------------------------------------------------------------------------
# the levels table
# --------------------------------------------------------------------------------------------
def test_levels_table_is_C_times_f_of_the_known_knee(tmp_path):
    """Every level of the protocol (within the small-load range or not), both directions: the
    displacement of every DOF from the trial's neutral holds is C f (the fixture's compliance
    times the commanded load), with a preload held; total laxity = C_jj (L - (-L))."""
    knee = fx.FixtureKnee()
    res = laxity.identify_laxity(_read_set(tmp_path, knee, preload=PRELOAD, hold_s=1.0, ramp_s=0.3))
    for fs in res.flexion:
        C = np.linalg.inv(knee.stiffness(fs.flexion_deg))
        seen = set()
        for protocol, (dof, levels) in fx.PROTOCOL.items():
            j = fx.DOFS.index(dof)
            for level in levels:
                (e,) = [e for e in fs.levels if e["dof"] == dof and abs(e["load"] - level) < 1e-9]
                assert e["n_holds"] == 1
                np.testing.assert_allclose([e["displacement"][d] for d in fx.DOFS], C[:, j] * level,
                                           rtol=1e-9, atol=1e-12)
                assert all(v is None for v in e["displacement_sd"].values())  # one hold
                seen.add((dof, level))
            for level in sorted({abs(v) for v in levels}):
                (t,) = [t for t in fs.total_laxity if t["dof"] == dof and abs(t["load"] - level) < 1e-9]
                assert t["total"] == pytest.approx(2 * level * C[j, j], rel=1e-9)
        assert len(fs.levels) == len(seen) == 18
    frame = res.levels_frame()
    assert len(frame) == 4 * 18 and list(frame["dof"].unique()) == list(LOADED)
    row = frame[(frame["flexion_deg"].round() == 60) & (frame["dof"] == "valgus") & (frame["load"] == -3000.0)]
    C60 = np.linalg.inv(knee.stiffness(60.0))
    assert row["d_internal_rotation_rad"].item() == pytest.approx(-3000.0 * C60[4, 3], rel=1e-9)
    assert row["total_laxity"].item() == pytest.approx(6000.0 * C60[3, 3], rel=1e-9)


def test_levels_pooled_over_repeats_mean_and_sd(tmp_path):
    """Two noisy AP trials at one angle: a level's mean and SD are over both trials' holds, each
    measured from its own trial's neutral holds (an independent recomputation from the hold
    table's columns)."""
    knee = fx.FixtureKnee()
    trials = [sv.read_trial(fx.write_trial(tmp_path, f"ap{k}", knee, 30.0, "AP", noise=True, seed=k,
                                           hold_s=1.0, ramp_s=0.3)[0]) for k in range(2)]
    (fs,) = laxity.identify_laxity(trials, max_force_N=100.0).flexion
    table = laxity.hold_table(trials)
    col = "d_posterior_mm"
    want = []
    for t in ("ap0", "ap1"):
        rows = table[table["trial"] == t]
        zero = rows[rows["loaded_dof"] == "none"][col].mean()
        want.append(rows[(rows["loaded_dof"] == "posterior") & (rows["level"].round() == 50)][col].item() - zero)
    (e,) = [e for e in fs.levels if e["load"] == pytest.approx(50.0)]
    assert e["n_holds"] == 2
    assert e["displacement"]["posterior"] == pytest.approx(np.mean(want), rel=1e-12)
    assert e["displacement_sd"]["posterior"] == pytest.approx(np.std(want, ddof=1), rel=1e-9)
    assert e["displacement"]["posterior"] == pytest.approx(50.0 * np.linalg.inv(knee.stiffness(30.0))[1, 1],
                                                           rel=0.1)


# --------------------------------------------------------------------------------------------
# degenerate data refused by name
# --------------------------------------------------------------------------------------------
def test_kinematics_that_do_not_move_refused_by_name(tmp_path):
    from kneerig.errors import SingularDataError

    knee = fx.FixtureKnee()

    def dead_posterior(a):  # a dead sensor: the channel reads a constant
        a["kin_channels"] = a["kin_channels"].copy()
        a["kin_channels"][:, 1] = 1.25

    trials = [sv.read_trial(fx.write_trial(tmp_path, f"{k}_{p}", knee, 30.0, p, edit=dead_posterior,
                                           hold_s=1.0, ramp_s=0.3)[0])
              for k, p in enumerate(fx.PROTOCOL)]
    with pytest.raises(SingularDataError, match="posterior did not move"):
        laxity.identify_laxity(trials)

    def all_dead(a):
        a["kin_channels"] = np.zeros_like(a["kin_channels"]) + 0.5

    trials = [sv.read_trial(fx.write_trial(tmp_path / "all", f"{k}_{p}", knee, 30.0, p, edit=all_dead,
                                           hold_s=1.0, ramp_s=0.3)[0])
              for k, p in enumerate(fx.PROTOCOL)]
    with pytest.raises(SingularDataError, match="did not move"):
        laxity.identify_laxity(trials)


def test_document_has_its_format(ideal):
    _, trials = ideal
    doc = laxity.identify_laxity(trials).to_dict()
    assert doc["format"] == "kneerig.laxity.v1"


def test_a_trial_with_the_same_content_twice_counts_once(ideal):
    import dataclasses

    _, trials = ideal
    copy = dataclasses.replace(trials[0], name="copy_of_" + trials[0].name)
    assert copy.content_sha256 == trials[0].content_sha256 is not None
    once = laxity.identify_laxity(trials)
    twice = laxity.identify_laxity(list(trials) + [copy])
    assert twice.flexion[0].n_holds == once.flexion[0].n_holds
    assert any("same content" in w and "copy_of_" in w for w in twice.warnings)


def test_absurd_displacements_refused_by_name_without_overflow(ideal, recwarn):
    """Trials scaled by 1e300 (read by an importer without bounds): one error naming the trial
    and column, no LinAlgError and no numpy overflow warning."""
    import dataclasses

    from kneerig.errors import SingularDataError

    _, trials = ideal
    huge = [dataclasses.replace(t, q_gen=t.q_gen * 1e300) for t in trials]
    with pytest.raises(SingularDataError, match=r"d_medial_mm is .*e\+(298|299|300), beyond 1e\+04"):
        laxity.identify_laxity(huge)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_loads_that_do_not_span_refused_by_name(tmp_path):
    """The drawer always with an internal torque (60 N mm per N) and no IE trial: the posterior
    and internal-rotation loads are one direction; refused naming a load, before any fit."""
    from kneerig.errors import SingularDataError

    knee = fx.FixtureKnee()
    trials = [sv.read_trial(fx.write_trial(tmp_path, f"{k}_{p}", knee, 30.0, p, hold_s=1.0, ramp_s=0.3,
                                           combined={"internal_rotation": 60.0} if p == "AP" else None)[0])
              for k, p in enumerate(("AP", "VV"))]
    with pytest.raises(SingularDataError,
                       match=r"load matrix of \d+ holds is degenerate.*load (posterior|internal_rotation) is not independent"):
        laxity.identify_laxity(trials)
