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
from kneerig.errors import BadInputError


def naive_fk(calib: dict, theta: np.ndarray) -> np.ndarray:
    """T_femur_tibia from a calibration['isl'] dict, by explicit 4x4 products."""
    T = np.array(calib["T_femur_base"], dtype=float)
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
    return T @ np.array(calib["T_flange_tibia"], dtype=float)


GEOM = isl.default_isl()
CAL = isl.default_calibration()
THETA_EQ = np.radians(isl.DEFAULT_THETA_EQ_DEG)


def test_fk_matches_naive_dh_product():
    rng = np.random.default_rng(1)
    theta = THETA_EQ + rng.normal(0, 0.3, (50, 6))
    R, p = isl.forward_kinematics(GEOM, theta)
    calib = CAL.to_calibration()
    for k in range(50):
        T = naive_fk(calib, theta[k])
        np.testing.assert_allclose(R[k], T[:3, :3], atol=1e-13)
        np.testing.assert_allclose(p[k], T[:3, 3], atol=1e-10)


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
    theta = isl.inverse_kinematics(GEOM, R, p, theta_guess=THETA_EQ)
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
    theta = isl.inverse_kinematics_smooth(GEOM, R, q[:, :3], theta_guess=THETA_EQ)
    R2, p2 = isl.forward_kinematics(GEOM, theta)
    assert np.abs(p2 - q[:, :3]).max() < 1e-9
    assert np.abs(R2 - R).max() < 1e-12
    calib = CAL.to_calibration()
    for k in (0, 1199, 1200, 1201, 2999):
        np.testing.assert_allclose(naive_fk(calib, theta[k])[:3, 3], q[k, :3], atol=1e-9)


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
