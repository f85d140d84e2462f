"""ISL calibration: the fit's recovery on noise-free fixture data and its report of
dependent parameters. The expectations are independent of the fit: the DH theory of a 6R linkage
with full-pose measurements (4 x 6 + 6 = 30 kinematic parameters + 6 potentiometer gains) and the
closed form by which a potentiometer's offset and gain absorb a joint's zero offset."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.isl_tolerance import (PARAMETER_NAMES, draw_deltas, apply_deltas, fixture_poses,
                                       nominal_calibration, parameter_index, station_angles)
from reduction.isl_calibration import Stations, fit_isl

N_POSES = 30

# left out by the theory: base rotation about joint 1 and d1 (the base mount takes them), the
# flange's a6, alpha6, d6 and its rotation about joint 6 (the tool mount takes them), and every
# joint zero offset (the potentiometer's offset and gain take it: same quadratic term)
EXPECTED_DROPPED = {"base.rz_rad", "tool.rz_rad", "link1.d_mm", "link6.a_mm", "link6.alpha_rad",
                    "link6.d_mm"} | {f"link{j}.theta_offset_rad" for j in range(1, 7)}


def _noise_free_stations(true_isl, n=N_POSES):
    T = fixture_poses(n)
    theta, ok = station_angles(true_isl, T)
    assert ok.all()
    v = true_isl.potentiometers.volts_from_theta(theta)
    return Stations(index=np.arange(n), T_fixture=T, volts=v, volts_se=np.zeros_like(v),
                    n_samples=np.ones(n))


@pytest.fixture(scope="module")
def full_fit():
    nominal = nominal_calibration()
    delta = draw_deltas(nominal, 7)
    true_isl = apply_deltas(nominal, delta)
    return nominal, delta, true_isl, fit_isl(_noise_free_stations(true_isl), nominal)


def test_the_identifiable_set_is_the_theory_s(full_fit):
    _, _, _, fit = full_fit
    ident = fit.identifiability
    assert {d["name"] for d in ident.dropped} == EXPECTED_DROPPED
    assert len(ident.kept) == 36 and ident.rank == 36
    # the 48 candidates together are singular: the fit of all of them would be
    assert ident.condition_number_candidates > 1e6 and ident.condition_number_kept < 1e4
    assert all(np.isfinite(row["se"]) for row in fit.parameter_table())


def test_noise_free_identifiable_parameters_recovered_to_1e8():
    """A linkage off the drawing in every identifiable parameter (the dependent ones as drawn):
    the fit returns each of them within 1e-8 (mm, rad, V, V/rad) of its true value."""
    nominal = nominal_calibration()
    delta = draw_deltas(nominal, 11)
    delta[parameter_index(sorted(EXPECTED_DROPPED))] = 0.0
    true_isl = apply_deltas(nominal, delta)
    fit = fit_isl(_noise_free_stations(true_isl), nominal)
    kept = parameter_index(fit.identifiability.kept)
    assert np.abs(delta[kept]).min() > 0
    np.testing.assert_allclose(fit.delta[kept], delta[kept], rtol=0, atol=1e-8)
    assert fit.errors["held_out"]["calibrated"]["max_mm"] < 1e-8
    assert fit.errors["held_out"]["nominal"]["rms_mm"] > 1.0


def test_noise_free_dependent_parameters_are_absorbed_exactly(full_fit):
    """Every parameter off the drawing: the dependent ones are taken by the parameters they
    depend on. For joints 2..5 the pot's offset and gain take the joint's zero offset D in closed
    form (V = o + g t + c t^2 with t -> t + D): o = o_t - g_t D + c D^2, g = g_t - 2 c D."""
    nominal, delta, true_isl, fit = full_fit
    c = nominal.potentiometers.quadratic_V_per_rad2
    g0, o0 = nominal.potentiometers.gain_V_per_rad, nominal.potentiometers.offset_V
    for j in range(1, 5):  # joints 2..5
        D = delta[PARAMETER_NAMES.index(f"link{j + 1}.theta_offset_rad")]
        g_t = g0[j] + delta[j]
        o_t = o0[j] + delta[6 + j]
        assert fit.calibrated.potentiometers.gain_V_per_rad[j] == pytest.approx(g_t - 2 * c[j] * D, abs=1e-8)
        assert fit.calibrated.potentiometers.offset_V[j] == pytest.approx(o_t - g_t * D + c[j] * D**2, abs=1e-8)
    # the link dimensions no mount can take are recovered as drawn by the true linkage
    for name in ("link2.a_mm", "link3.d_mm", "link4.alpha_rad", "link5.a_mm"):
        i = PARAMETER_NAMES.index(name)
        assert fit.delta[i] == pytest.approx(delta[i], abs=1e-8)
    # and the calibrated linkage reads held-out poses as the true one (to IK's tolerance)
    T = fixture_poses(60)[N_POSES:]
    theta, _ = station_angles(true_isl, T)
    v = true_isl.potentiometers.volts_from_theta(theta)
    err = fit.calibrated.pose_from_volts(v)[:, :3, 3] - T[:, :3, 3]
    assert np.abs(err).max() < 1e-8


def test_a_deliberately_dependent_set_is_reported_not_fitted_singular():
    """pot 2's offset, its gain and joint 2's zero offset: the last is named as dependent on the
    first two, and the fit of the rest has finite standard errors."""
    nominal = nominal_calibration()
    true_isl = apply_deltas(nominal, draw_deltas(nominal, 3))
    names = ["pot2.offset_V", "pot2.gain_V_per_rad", "link2.theta_offset_rad", "link3.a_mm",
             "base.tz_mm", "link1.d_mm"]
    fit = fit_isl(_noise_free_stations(true_isl), nominal, parameters=names)
    dropped = {d["name"]: d for d in fit.identifiability.dropped}
    assert set(dropped) == {"link2.theta_offset_rad", "link1.d_mm"}
    assert {d["name"] for d in dropped["link2.theta_offset_rad"]["dependent_on"]} == \
        {"pot2.offset_V", "pot2.gain_V_per_rad"}
    assert [d["name"] for d in dropped["link1.d_mm"]["dependent_on"]] == ["base.tz_mm"]
    assert "singular" in dropped["link1.d_mm"]["reason"]
    table = fit.parameter_table()
    assert [r["name"] for r in table] == ["pot2.gain_V_per_rad", "pot2.offset_V", "base.tz_mm",
                                          "link3.a_mm"]
    assert all(np.isfinite(r["se"]) and r["se"] > 0 for r in table)
