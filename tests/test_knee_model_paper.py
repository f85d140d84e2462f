"""knee_model against the paper (Loch et al. 1992): Table 1, eq 19/20, the slack graft.

Ground truth is ../shared/reference/loch1992.json; nothing here is computed by the code under
test and then compared with itself.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from knee_model.cases import table1_cases
from kneerig.elements import acl_stiffness, layer_stiffness
from knee_model.knee import load_knee
from knee_model.predict import generalized_force, predict
from kneerig.testing import run, start
from tests.helpers import REFERENCE_PATH

CASE_KEYS = ["1_intact", "2_acl_removed", "3_graft_4x_stiff", "4_cartilage_4x_stiff", "5_slack_graft"]


def _row(case: dict) -> list[float]:
    """Table 1's printed rows: ux, thx, thz, graft force, contact 1, contact 2."""
    return [case["ux_mm"], case["thx_deg"], case["thz_deg"], case["graft_force_N"],
            *case["contact_forces_N"]]


def _assert_table1(rows: list[list[float]], reference: dict, *, against: str,
                   keys: list[str] = CASE_KEYS) -> None:
    tol = reference["table1"]["tolerance"]
    tolerances = np.array([tol["ux_mm"], tol["deg"], tol["deg"], tol["force_N"], tol["force_N"],
                           tol["force_N"]])
    for key, row in zip(keys, rows, strict=True):
        expected = np.array(reference["table1"]["cases"][key][against], dtype=float)
        diff = np.abs(np.array(row) - expected)
        assert np.all(diff <= tolerances), f"case {key}: {row} vs {against} {expected.tolist()}"


def test_packaged_reference_is_the_shared_file():
    from importlib import resources

    packaged = resources.files("kneerig").joinpath("data/loch1992.json").read_bytes()
    assert packaged == REFERENCE_PATH.read_bytes()


def test_table1_api_matches_printed_and_recomputed(reference):
    rows = [_row(c.predict().case(0)) for c in table1_cases(load_knee())]
    _assert_table1(rows, reference, against="printed")
    # the reference's recomputation is printed to 4 decimals from its own 4-decimal K: agree to
    # within two units of that last decimal
    for key, row in zip(CASE_KEYS, rows):
        recomputed = np.array(reference["table1"]["cases"][key]["recomputed"])
        assert np.all(np.abs(np.array(row) - recomputed) <= 2e-4), (key, row, recomputed)


def test_table1_case_parameters_follow_the_reference(reference):
    cases = {c.id: c for c in table1_cases(load_knee())}
    for key in CASE_KEYS:
        spec = reference["table1"]["cases"][key]
        case = cases[int(key[0])]
        acl_k = 0 if case.knee.graft is None else case.knee.graft.stiffness_N_per_mm
        assert acl_k == spec["acl_k"]
        assert case.knee.cartilage.stiffness_N_per_mm == spec["cartilage_k"]
    assert cases[5].engage_force_N == reference["table1"]["cases"]["5_slack_graft"][
        "graft_engages_at_added_fx_N"]


def test_table1_through_the_console_script(reference):
    out = start("model", "cases", "--json").result()
    assert out.returncode == 0, out.stderr
    cases = json.loads(out.stdout)["cases"]
    assert [c["id"] for c in cases] == [1, 2, 3, 4, 5]
    for c in cases:
        assert set(c) >= {"id", "name", "ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg",
                          "thz_deg", "graft_force_N", "contact_forces_N"}
        assert len(c["contact_forces_N"]) == 2
    _assert_table1([_row(c) for c in cases], reference, against="printed")


def test_cases_with_stiffness_file_equal_to_default(tmp_path, reference):
    path = tmp_path / "knee.json"
    path.write_text(json.dumps({k: reference[k] for k in ("K_knee_rad", "acl", "cartilage")}))
    res = run("model", "cases", "--stiffness", str(path), "--json")
    assert res.returncode == 0, res.stderr
    cases = json.loads(res.stdout)["cases"]
    _assert_table1([_row(c) for c in cases], reference, against="printed")


def test_element_stiffness_matches_reference(reference):
    acl = reference["acl"]
    K_acl = acl_stiffness(femur_attachment_mm=acl["femur_attachment_mm"],
                          tibia_attachment_mm=acl["tibia_attachment_mm"],
                          stiffness_N_per_mm=acl["stiffness_N_per_mm"])
    np.testing.assert_allclose(K_acl, reference["K_acl_rad"], rtol=1e-6, atol=1e-4)
    cart = reference["cartilage"]
    K_layer = layer_stiffness(contact_points_mm=cart["contact_points_tibia_mm"],
                              stiffness_N_per_mm=cart["stiffness_N_per_mm"])
    np.testing.assert_allclose(K_layer, reference["K_layer_rad"], atol=1e-9)


def _printed_unit(values: np.ndarray) -> np.ndarray:
    """One unit in the last printed digit of a matrix printed to 3 significant figures."""
    v = np.abs(values)
    out = np.zeros_like(v)
    nz = v > 0
    out[nz] = 10.0 ** (np.floor(np.log10(v[nz])) - 2)
    return out


def test_eq19_plus_acl_reproduces_eq20_within_printing(reference):
    eq19 = np.array(reference["acl_cut_series"]["K_joint_noacl_printed_eq19"], dtype=float)
    eq20 = np.array(reference["intact_series"]["K_joint_acl_printed_eq20"], dtype=float)
    acl = reference["acl"]
    K_acl = acl_stiffness(femur_attachment_mm=acl["femur_attachment_mm"],
                          tibia_attachment_mm=acl["tibia_attachment_mm"],
                          stiffness_N_per_mm=acl["stiffness_N_per_mm"])
    # both matrices are printed to 3 significant figures; zeros of eq 19 are exact (thresholded)
    tolerance = 0.5 * _printed_unit(eq19) + _printed_unit(eq20)
    assert np.all(np.abs(eq19 + K_acl - eq20) <= tolerance)
    # and the unrounded eq 19 (F U_adj^-1) plus K_ACL is the model's intact K_joint
    unrounded = np.array(reference["acl_cut_series"]["K_joint_noacl_from_F_U_rad"])
    np.testing.assert_allclose(load_knee().K_joint(), unrounded + K_acl, rtol=1e-9, atol=1e-6)


def test_eq19_is_the_joint_without_acl_with_layer(reference):
    knee = load_knee()
    np.testing.assert_allclose(knee.K_without_graft(),
                               reference["acl_cut_series"]["K_joint_noacl_from_F_U_rad"],
                               rtol=1e-9, atol=1e-6)


def test_slack_given_as_length_equals_slack_given_as_engagement(reference):
    res = run("model", "predict", "--fx", "55", "--graft-slack-mm", "0.617", "--json")
    assert res.returncode == 0, res.stderr
    by_slack = json.loads(res.stdout)
    res = run("model", "predict", "--fx", "55", "--graft-engage-N", "27.5", "--json")
    assert res.returncode == 0, res.stderr
    by_engage = json.loads(res.stdout)
    for key in ("ux_mm", "thx_deg", "thz_deg"):
        assert by_slack[key] == pytest.approx(by_engage[key], abs=1e-3)
    assert by_slack["graft_force_N"] == pytest.approx(by_engage["graft_force_N"], abs=0.01)
    np.testing.assert_allclose(by_slack["contact_forces_N"], by_engage["contact_forces_N"], atol=0.01)
    # the 0.617 mm graft engages at 27.5 N of added drawer (to the rounding of 0.617)
    assert by_slack["graft_engages_at_force_N"] == pytest.approx(27.5, abs=0.05)
    assert by_engage["graft_slack_mm"] == pytest.approx(0.617, abs=0.0005)
    _assert_table1([_row(by_slack)], reference, against="printed", keys=["5_slack_graft"])


def test_slack_graft_is_bilinear_in_the_load(reference):
    """Below 27.5 N the graft carries nothing and the knee moves as without ACL (Case 2 scaled)."""
    knee = load_knee()
    case5 = table1_cases(knee)[4]
    for fx in (10.0, 27.0):
        p = predict(knee, generalized_force(force_N=[fx, 0, 0]), slack_mm=case5.slack_mm)
        assert p.graft_force_N[0] == 0.0
        ux_no_acl = reference["table1"]["cases"]["2_acl_removed"]["recomputed"][0]
        assert p.q[0, 0] == pytest.approx(ux_no_acl * fx / 55.0, rel=1e-4)


def test_graft_only_pulls():
    knee = load_knee()
    f = generalized_force(force_N=[-55.0, 0, 0])  # posterior drawer shortens the ACL
    p = predict(knee, f)
    assert p.graft_force_N[0] == 0.0
    np.testing.assert_allclose(p.q[0], np.linalg.solve(knee.K_without_graft(), f))


def test_force_at_a_point_is_moved_to_the_origin():
    # eq 6 by hand: a 10 N fz at (20, 0, 0) is fz = 10 and my = -(20 * 10)
    f = generalized_force(force_N=[0, 0, 10], point_mm=[20, 0, 0])
    np.testing.assert_allclose(f, [0, 0, 10, 0, -200, 0])
