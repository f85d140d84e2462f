"""ISL kinematics and potentiometers, checked against independent computations.

The reference FK here is the literal DH product with 4x4 matrices (one sample at a time), written
from the formula in recordings/README.md, not from acquisition.isl.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from acquisition import isl
from kneerig.errors import BadInputError, SingularDataError


def naive_fk(calib: dict, theta: np.ndarray, points: list | None = None) -> np.ndarray:
    """T_femur_tibia from a calibration['isl'] dict, by explicit 4x4 products.

    ``points``, if given, collects the origins of the base, frames 1..6 and the tibia."""
    T = np.array(calib["T_femur_base"], dtype=float)
    if points is not None:
        points.append(T[:3, 3].copy())
    for row, th in zip(calib["dh"], theta):
        ang = th + row["theta_offset_rad"]
        Rz = np.eye(4)
        Rz[:2, :2] = [[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]]
        Tz = np.eye(4)
        Tz[2, 3] = row["d_mm"]
        Tx = np.eye(4)
        Tx[0, 3] = row["a_mm"]
        Rx = np.eye(4)
        ca, sa = math.cos(row["alpha_rad"]), math.sin(row["alpha_rad"])
        Rx[1:3, 1:3] = [[ca, -sa], [sa, ca]]
        T = T @ Rz @ Tz @ Tx @ Rx
        if points is not None:
            points.append(T[:3, 3].copy())
    T = T @ np.array(calib["T_flange_tibia"], dtype=float)
    if points is not None:
        points.append(T[:3, 3].copy())
    return T


GEOM = isl.default_isl()
CAL = isl.default_calibration()
THETA_EQ = np.radians(isl.DEFAULT_THETA_EQ_DEG)


def test_fk_matches_naive_dh_product():
    """forward_kinematics, its (3, n) columns and joint_positions against the literal DH product."""
    rng = np.random.default_rng(1)
    theta = THETA_EQ + rng.normal(0, 0.3, (50, 6))
    T = isl.forward_kinematics(GEOM, theta)
    X, Y, Z, P = isl.forward_kinematics_columns(GEOM, theta)
    pts = isl.joint_positions(GEOM, theta)
    assert T.shape == (50, 4, 4) and X.shape == P.shape == (3, 50) and pts.shape == (50, 8, 3)
    calib = CAL.to_calibration()
    for k in range(50):
        naive_pts: list = []
        ref = naive_fk(calib, theta[k], naive_pts)
        np.testing.assert_allclose(T[k, :3, :3], ref[:3, :3], atol=1e-13)
        np.testing.assert_allclose(T[k, :3, 3], ref[:3, 3], atol=1e-10)
        np.testing.assert_array_equal(T[k, 3], [0.0, 0.0, 0.0, 1.0])
        np.testing.assert_allclose(np.c_[X[:, k], Y[:, k], Z[:, k]], ref[:3, :3], atol=1e-13)
        np.testing.assert_allclose(P[:, k], ref[:3, 3], atol=1e-10)
        np.testing.assert_allclose(pts[k], np.array(naive_pts), atol=1e-10)
    with pytest.raises(BadInputError, match=r"theta must have shape \(n, 6\)"):
        isl.forward_kinematics(GEOM, THETA_EQ)


def test_default_posture_puts_tibia_on_femur_frame():
    T = naive_fk(CAL.to_calibration(), THETA_EQ)
    np.testing.assert_allclose(T, np.eye(4), atol=1e-10)


def test_default_links_realistic_and_posture_well_conditioned():
    for link in GEOM.links:
        assert 100.0 <= math.hypot(link.a_mm, link.d_mm) <= 250.0
    # independent Jacobian: central differences of the naive FK (twist in femoral axes)
    calib = CAL.to_calibration()
    J = np.zeros((6, 6))
    h = 1e-6
    T0 = naive_fk(calib, THETA_EQ)
    for j in range(6):
        dp = np.zeros(6)
        dp[j] = h
        Tp, Tm = naive_fk(calib, THETA_EQ + dp), naive_fk(calib, THETA_EQ - dp)
        J[:3, j] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T0[:3, :3].T
        J[3:, j] = [dR[2, 1], dR[0, 2], dR[1, 0]]
    np.testing.assert_allclose(isl.jacobian(GEOM, THETA_EQ[None])[0], J, atol=1e-6)
    Js = J.copy()
    Js[3:] *= 150.0
    cond = np.linalg.cond(Js)
    assert cond == pytest.approx(isl.condition_number(GEOM, THETA_EQ), rel=1e-6)
    assert cond < 5.0


def test_resolution_about_half_mm():
    res = isl.compute_resolution(GEOM, CAL.potentiometers, isl.default_pot_adc(), THETA_EQ)
    # independent: half an LSB through the finite-difference-free analytic slope
    lsb = 10.0 / 4096
    J = isl.jacobian(GEOM, THETA_EQ[None])[0]
    slope = CAL.potentiometers.gain_V_per_rad + 2 * CAL.potentiometers.quadratic_V_per_rad2 * THETA_EQ
    expected = (np.abs(J) @ (0.5 * lsb / slope))
    assert res["translation_mm"] == pytest.approx(expected[:3].max())
    assert 0.3 <= res["translation_mm"] <= 0.6
    assert res["rotation_deg"] <= 0.5


poses = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6)


@settings(max_examples=30, deadline=None)
@given(st.lists(poses, min_size=1, max_size=20), st.floats(1.0, 5.0))
def test_fk_ik_round_trip(rows, scale):
    """Random poses within +-5 mm / +-5 deg of the equilibrium: FK(IK(T)) = T below 1e-9 mm."""
    x = np.array(rows)
    q = np.c_[x[:, :3] * scale, np.radians(x[:, 3:] * scale)]
    R = Rotation.from_rotvec(q[:, 3:]).as_matrix()
    p = q[:, :3]
    theta = isl.inverse_kinematics(GEOM, isl.pose_matrix(R, p), guess=THETA_EQ)
    calib = CAL.to_calibration()
    for k in range(len(q)):
        T = naive_fk(calib, theta[k])
        assert np.abs(T[:3, 3] - p[k]).max() < 1e-9
        assert np.abs(T[:3, :3] - R[k]).max() < 1e-12


def test_smooth_ik_round_trip_with_jumps():
    n = 3000
    t = np.arange(n) / 1000.0
    shape = 1 - 0.1 * np.exp(-t / 0.8) - 0.05 * np.exp(-t / 3.0)
    q = np.outer(shape, [2.5, -1.0, 0.4, 0.01, 0.08, -0.1])
    q[1200:] *= -0.5  # a load step
    q[2500:] = 0.0
    R = Rotation.from_rotvec(q[:, 3:]).as_matrix()
    theta = isl.inverse_kinematics_smooth(GEOM, isl.pose_matrix(R, q[:, :3]), guess=THETA_EQ)
    T2 = isl.forward_kinematics(GEOM, theta)
    assert np.abs(T2[:, :3, 3] - q[:, :3]).max() < 1e-9
    assert np.abs(T2[:, :3, :3] - R).max() < 1e-12
    calib = CAL.to_calibration()
    for k in (0, 1199, 1200, 1201, 2999):
        np.testing.assert_allclose(naive_fk(calib, theta[k])[:3, 3], q[k, :3], atol=1e-9)


def test_reach_per_pose_outcome_and_ik_raises():
    """Batched IK: reachable poses solved (checked by the naive FK); an unreachable or non-finite
    pose keeps its guess in reach() and makes inverse_kinematics() raise."""
    rng = np.random.default_rng(2)
    truth = THETA_EQ + rng.normal(0, 0.05, size=(40, 6))
    calib = CAL.to_calibration()
    T = np.array([naive_fk(calib, th) for th in truth])
    T[7, :3, 3] += 5000.0  # 5 m away: out of reach
    T[11, 0, 0] = np.nan
    guess = truth + rng.normal(0, 0.02, size=truth.shape)
    theta, ok = isl.reach(GEOM, T, guess=guess, tol_mm=1e-6, tol_rad=1e-9)
    assert not ok[7] and not ok[11] and ok.sum() == 38
    np.testing.assert_array_equal(theta[[7, 11]], guess[[7, 11]])
    for k in np.flatnonzero(ok):
        got = naive_fk(calib, theta[k])
        np.testing.assert_allclose(got[:3, 3], T[k, :3, 3], atol=1e-6)
        np.testing.assert_allclose(got[:3, :3], T[k, :3, :3], atol=1e-9)
    with pytest.raises(SingularDataError, match="2 of 40 poses"):
        isl.inverse_kinematics(GEOM, T, guess=guess)
    theta_ok = isl.inverse_kinematics(GEOM, T[ok], guess=guess[ok])
    np.testing.assert_allclose(theta_ok, truth[ok], atol=1e-9)  # the branch reached from the guess
    with pytest.raises(BadInputError, match=r"\(n, 4, 4\)"):
        isl.inverse_kinematics(GEOM, T[0], guess=THETA_EQ)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-2.9, 2.9), min_size=6, max_size=6))
def test_pot_inverse_exact(angles):
    pots = CAL.potentiometers
    theta = np.array([angles])
    v = pots.volts_from_theta(theta)
    # independent: the quadratic formula's monotonic root per joint
    for j in range(6):
        o, g, c = pots.offset_V[j], pots.gain_V_per_rad[j], pots.quadratic_V_per_rad2[j]
        root = (-g + math.sqrt(g * g + 4 * c * (v[0, j] - o))) / (2 * c)
        assert root == pytest.approx(angles[j], abs=1e-9)
    np.testing.assert_allclose(pots.theta_from_volts(v), theta, atol=1e-12)


def test_calibration_dict_round_trip():
    d = CAL.to_calibration()
    again = isl.ISLCalibration.from_calibration(d).to_calibration()
    assert again == d
    assert list(d) == ["channel_names", "dh", "T_femur_base", "T_flange_tibia", "potentiometers"]


def test_bad_geometry_rejected():
    d = CAL.to_calibration()
    bad = dict(d, T_femur_base=(np.eye(4) * 2).tolist())
    with pytest.raises(BadInputError, match="T_femur_base"):
        isl.ISLCalibration.from_calibration(bad)
    with pytest.raises(BadInputError, match="6 DH links"):
        isl.ISLGeometry(links=GEOM.links[:5], T_femur_base=np.eye(4), T_flange_tibia=np.eye(4))
    with pytest.raises(BadInputError, match="gains must be positive"):
        isl.Potentiometers(offset_V=np.zeros(6), gain_V_per_rad=-np.ones(6),
                           quadratic_V_per_rad2=np.zeros(6))


def test_adc_quantizes_to_codes():
    adc = isl.default_pot_adc()
    v = np.linspace(0.1, 9.9, 101)
    out = adc.sample(v, None)
    codes = out / adc.lsb_V
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-9)
    assert np.abs(out - v).max() <= adc.lsb_V / 2 + 1e-15
