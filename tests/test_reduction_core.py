"""Array-level reduction: the paper's method against the paper's numbers, LSQ, elements, calibration.

Every expected number comes from the reference file (../shared/reference/loch1992.json), a
closed form, or the paper's steps written out by hand in the test -- never from reduction itself.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from reduction import stiffness as st
from tests.helpers import REFERENCE_PATH

REF = json.loads(REFERENCE_PATH.read_text())
CUT = REF["acl_cut_series"]
F_CUT = np.array(CUT["F_diag"])
K19 = np.array(CUT["K_joint_noacl_from_F_U_rad"])
K19_PRINTED = np.array(CUT["K_joint_noacl_printed_eq19"])
ROW_DEG = np.array([1, 1, 1, 180 / math.pi, 180 / math.pi, 180 / math.pi])[:, None]
OFF = dict(threshold_mm=0, threshold_deg=0, assume_diagonal_mm=0, assume_diagonal_deg=0)


def hand_paper(U_mm_deg: np.ndarray, F: np.ndarray, thr_mm: float = 0.5, thr_deg: float = 0.5) -> np.ndarray:
    """The paper's steps by hand: zero small off-diagonals, eq 14 in rad, K = F U^-1."""
    U = np.array(U_mm_deg, dtype=float)
    thr = np.array([thr_mm] * 3 + [thr_deg] * 3)[:, None]
    mask = (np.abs(U) < thr) & ~np.eye(6, dtype=bool)
    U[mask] = 0.0
    U_rad = U / ROW_DEG
    Fm = np.diag(F)
    U_adj = 0.5 * (U_rad + np.linalg.inv(Fm) @ U_rad.T @ Fm)
    return Fm @ np.linalg.inv(U_adj)


def test_element_matrices_match_reference() -> None:
    from kneerig.knee import Cartilage, Graft

    K_acl = Graft(**REF["acl"]).stiffness()  # the validated records reduction builds (--geometry)
    assert np.allclose(K_acl, REF["K_acl_rad"], rtol=1e-5, atol=1e-3)
    cart = REF["cartilage"]
    K_layer = Cartilage(contact_points_mm=cart["contact_points_tibia_mm"],
                        stiffness_N_per_mm=cart["stiffness_N_per_mm"]).stiffness()
    assert np.allclose(K_layer, REF["K_layer_rad"], atol=1e-9)
    # closed form: two points (0, +-26, 11), k = 25: K33 = 2k, K44 = 2k * 26^2, cross terms cancel
    assert K_layer[2, 2] == pytest.approx(50.0) and K_layer[3, 3] == pytest.approx(2 * 25 * 26**2)


def test_eq14_on_printed_U_reproduces_eq19() -> None:
    U_adj_rad = np.array(CUT["U_adjusted_mm_deg"]) / ROW_DEG
    steps = st.identify_paper(U_adj_rad, F_CUT, **OFF)
    assert np.allclose(steps.K_joint, K19, rtol=1e-4, atol=1e-3)
    # printed eq 19: three significant figures
    nz = K19_PRINTED != 0
    assert np.all(np.abs(steps.K_joint[nz] / K19_PRINTED[nz] - 1) < 6e-3)
    assert np.all(np.abs(steps.K_joint[~nz]) < 1e-9)
    # K33 = f3 / u33 = 50.3 / 0.5 (the assumed u33)
    assert steps.K_joint[2, 2] == pytest.approx(50.3 / 0.5)
    # the printed U is symmetric in the sense of eq 14 within printing rounding (the printed
    # 0.630/0.630 pair U56/U65 is the least symmetric: 0.630/2800 vs 0.630/2760)
    U_back = st.to_report_units(steps.U_adjusted)
    assert np.allclose(U_back, CUT["U_adjusted_mm_deg"], atol=5e-3)
    # K_knee = eq 19 - K_layer
    assert np.allclose(steps.K_joint - np.array(REF["K_layer_rad"]), REF["K_knee_rad"], rtol=1e-4, atol=1e-3)


def test_exact_response_is_not_a_fixed_point_of_the_method() -> None:
    """Fact 1 of the issue: U = K19^-1 F has U46 = -0.488 deg; the 0.5 deg threshold zeroes it and
    moves K44 and K66 by about 7%."""
    U_exact = np.linalg.solve(K19, np.diag(F_CUT))
    U_deg = U_exact * ROW_DEG
    assert U_deg[3, 5] == pytest.approx(-0.488, abs=1e-3)
    steps = st.identify_paper(U_exact, F_CUT)  # defaults: 0.5 mm / 0.5 deg, assumed 0.5 mm
    assert (3, 5) in steps.zeroed
    K_hand = hand_paper(U_deg, F_CUT)
    assert np.allclose(steps.K_joint, 0.5 * (K_hand + K_hand.T), rtol=1e-9, atol=1e-9)
    for i in (3, 5):
        change = steps.K_joint[i, i] / K19[i, i] - 1
        assert 0.05 < abs(change) < 0.09, change
    # other diagonals move much less
    for i in (0, 1, 2, 4):
        assert abs(steps.K_joint[i, i] / K19[i, i] - 1) < 0.02


def test_paper_raw_pair_gives_printed_pair() -> None:
    """Fact 2: raw U46 below 0.5 deg (zeroed) and raw U64 = -1.078 deg give -0.487/-0.539 after eq 14."""
    U_raw = np.array(CUT["U_adjusted_mm_deg"], dtype=float)
    U_raw[3, 5] = -0.31  # any value below the threshold
    U_raw[5, 3] = -1.078
    steps = st.identify_paper(U_raw / ROW_DEG, F_CUT)
    U_adj = st.to_report_units(steps.U_adjusted)
    assert U_adj[3, 5] == pytest.approx(CUT["U_adjusted_mm_deg"][3][5], abs=2e-3)  # -0.487
    assert U_adj[5, 3] == pytest.approx(CUT["U_adjusted_mm_deg"][5][3], abs=1e-3)  # -0.539
    # closed form of eq 14 for the pair
    assert U_adj[3, 5] == pytest.approx(0.5 * (-1.078) * F_CUT[5] / F_CUT[3], rel=1e-9)
    assert U_adj[5, 3] == pytest.approx(0.5 * (-1.078), rel=1e-9)


def test_diagonal_assumption_and_disable() -> None:
    U = np.linalg.solve(K19, np.diag(F_CUT))
    U[2, 2] = 0.3  # measured u33 below the 0.5 mm resolution
    steps = st.identify_paper(U, F_CUT)
    assert steps.assumed == [2] and steps.U_thresholded[2, 2] == 0.5
    assert any("below the resolution" in w for w in steps.warnings)
    steps0 = st.identify_paper(U, F_CUT, **OFF)
    assert steps0.assumed == [] and steps0.U_thresholded[2, 2] == 0.3 and not steps0.zeroed


def test_singular_u_raises() -> None:
    from kneerig.errors import SingularDataError

    U = np.linalg.solve(K19, np.diag(F_CUT))
    U[:, 4] = 0.0
    with pytest.raises(SingularDataError, match="singular"):
        st.identify_paper(U, F_CUT, **OFF)


def test_validation_counts_components() -> None:
    K_pred = np.array(REF["K_knee_rad"]) + np.array(REF["K_layer_rad"]) + np.array(REF["K_acl_rad"])
    F = np.array(REF["intact_series"]["F_diag_inferred"])
    U_pred = np.linalg.solve(K_pred, np.diag(F))
    # eq 21's diagonal (the paper's predicted intact U)
    assert np.allclose(np.diag(U_pred * ROW_DEG), REF["intact_series"]["U_predicted_eq21_diag_mm_deg"], rtol=2e-3,
                       atol=2e-3)
    U_meas = U_pred.copy()
    U_meas[0, 0] += 1.5            # 1.5 mm
    U_meas[4, 4] += math.radians(1.2)
    U_meas[5, 3] += math.radians(0.9)  # below 1 deg
    v = st.validate_prediction(U_meas, K_pred, F)
    assert v.significant_differences == 2 and sorted(v.components) == [(0, 0), (4, 4)]


# --------------------------------------------------------------------------------------------
# least squares
# --------------------------------------------------------------------------------------------
def _observations(K: np.ndarray, *, repeats: int, rng: np.random.Generator, sigma: np.ndarray,
                  misalign: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    F = np.diag(K).copy() * np.array([2, 2, 0.5, 0.01, 0.05, 0.05])
    dq, df = [], []
    for j in range(6):
        for _ in range(repeats):
            f = np.zeros(6)
            f[j] = F[j]
            f += misalign * F * rng.standard_normal(6) * (np.arange(6) != j)
            dq.append(np.linalg.solve(K, f) + sigma * rng.standard_normal(6))
            df.append(f)
    return np.array(dq), np.array(df)


def test_lsq_exact_and_misaligned() -> None:
    rng = np.random.default_rng(0)
    dq, df = _observations(K19, repeats=3, rng=rng, sigma=np.zeros(6), misalign=0.1)
    fit = st.identify_lsq(dq, df)
    assert np.linalg.norm(fit.K - K19) / np.linalg.norm(K19) < 1e-8
    assert not fit.constrained


def test_lsq_constrains_positive_definite() -> None:
    rng = np.random.default_rng(3)
    # a nearly singular knee and large noise: the unconstrained compliance is indefinite
    K = np.diag([20.0, 30.0, 100.0, 4e5, 5e4, 4e4])
    K[0, 4] = K[4, 0] = 0.999 * math.sqrt(K[0, 0] * K[4, 4])
    sigma = np.array([0.5, 0.5, 0.5, 0.01, 0.01, 0.01])
    seen = False
    for seed in range(20):
        dq, df = _observations(K, repeats=2, rng=np.random.default_rng(seed), sigma=sigma)
        fit = st.identify_lsq(dq, df)
        assert np.min(np.linalg.eigvalsh(fit.K)) > 0
        assert np.allclose(fit.K, fit.K.T)
        seen |= fit.constrained
    assert seen, "no seed exercised the positive-definite constraint"
    del rng


def test_lsq_standard_errors_cover() -> None:
    """Array-level coverage: 200 noisy data sets, nominal 95% intervals on the diagonal."""
    sigma = np.array([0.1, 0.1, 0.1, math.radians(0.1), math.radians(0.1), math.radians(0.1)])
    hits = []
    for seed in range(200):
        dq, df = _observations(K19, repeats=3, rng=np.random.default_rng(seed), sigma=sigma)
        fit = st.identify_lsq(dq, df)
        z = np.abs(np.diag(fit.K) - np.diag(K19)) / np.diag(fit.K_se)
        hits.append(z < 1.96)
    rate = np.mean(hits)
    assert 0.88 < rate < 0.99, rate


# --------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------
def _naive_pose(theta: np.ndarray, cal: dict) -> np.ndarray:
    """Per-sample 4x4 product straight from recordings/README.md."""
    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def tr(x, z):
        T = np.eye(4)
        T[0, 3], T[2, 3] = x, z
        return T

    T = np.array(cal["T_femur_base"], dtype=float)
    for j, link in enumerate(cal["dh"]):
        T = T @ rz(theta[j] + link["theta_offset_rad"]) @ tr(0, link["d_mm"]) @ tr(link["a_mm"], 0) @ rx(link["alpha_rad"])
    return T @ np.array(cal["T_flange_tibia"], dtype=float)


def test_calibration_against_readme_definitions() -> None:
    from acquisition import isl as isl_mod
    from acquisition.rigid import pose_from_q

    from reduction.calibration import Calibration, compute_femur_tibia, compute_q_f

    isl_cal = isl_mod.default_calibration().to_calibration()
    rng = np.random.default_rng(2)
    M = np.diag([100, 100, 200, 1e4, 1e4, 1e4]) + rng.standard_normal((6, 6))
    T_tl = pose_from_q(np.array([1.0, 2.0, -30.0, 0.1, 0.2, -0.3]))
    lc = {"matrix_wrench_per_V": M.tolist(), "zero_V": [0.1] * 6, "T_tibia_loadcell": T_tl.tolist()}
    cal = Calibration.from_dict({"isl": isl_cal, "load_cell": lc})
    V = 5.0 + 0.3 * rng.standard_normal((5, 6))
    T = compute_femur_tibia(V, cal.isl)
    for k in range(5):
        pots = isl_cal["potentiometers"]
        theta = []
        for j in range(6):
            o, g, c = pots[j]["offset_V"], pots[j]["gain_V_per_rad"], pots[j]["quadratic_V_per_rad2"]
            roots = np.roots([c, g, o - V[k, j]]) if c else np.array([(V[k, j] - o) / g])
            theta.append(float(np.real(roots[np.argmin(np.abs(roots - (V[k, j] - o) / g))])))
        assert np.allclose(T[k], _naive_pose(np.array(theta), isl_cal), atol=1e-9)
    # q relative to T_eq and the wrench moved to the current tibial origin, in equilibrium axes
    T_eq = T[0]
    Vlc = rng.standard_normal((5, 6))
    q, f = compute_q_f(V, Vlc, cal, T_eq)
    assert np.allclose(q[0], 0, atol=1e-12)
    for k in range(5):
        T_rel = np.linalg.inv(T_eq) @ T[k]
        assert np.allclose(q[k, :3], T_rel[:3, 3])
        w_lc = M @ (Vlc[k] - 0.1)
        R_lc, p_lc = T_tl[:3, :3], T_tl[:3, 3]
        force_t = R_lc @ w_lc[:3]
        moment_t = R_lc @ w_lc[3:] + np.cross(p_lc, force_t)
        R = T_rel[:3, :3]
        assert np.allclose(f[k, :3], R @ force_t) and np.allclose(f[k, 3:], R @ moment_t)


@pytest.mark.parametrize("bad, why", [("1.5", "finite number, got '1.5'"), (True, "finite number, got True"),
                                      (float("nan"), "finite"), ([1.0], "finite number, got [1.0]")])
def test_a_calibration_entry_that_is_not_a_number_is_refused(bad, why):
    """The calibration record's arrays go through the one validator (kneerig.validate): a string
    such as "1.5" or a bool is not a number, although np.asarray(dtype=float) would read it as one."""
    from acquisition.devices import LoadCellModel
    from kneerig.errors import BadFileError
    from reduction.calibration import LoadCellCalibration

    good = LoadCellModel.default().to_calibration()
    assert np.array_equal(LoadCellCalibration.from_dict(good).zero_V, np.asarray(good["zero_V"]))
    d = {**good, "zero_V": [bad] + good["zero_V"][1:]}
    with pytest.raises(BadFileError, match=r"calibration load_cell\.zero_V") as info:
        LoadCellCalibration.from_dict(d)
    assert why in str(info.value) and "\n" not in str(info.value)
