"""q and f (reduction.calibration.compute_q_f) and the rotation vector, against independent oracles.

Oracles: scipy's ``Rotation.from_matrix(...).as_rotvec()`` for the rotation vector, a literal DH
product with 4x4 matrices and ``numpy.linalg.inv`` for the relative pose, and the load-cell
wrench moved by hand (``f = R_lc w``, ``m = R_lc m + p x f``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from acquisition import isl as isl_mod
from acquisition.rigid import q_from_pose, rotvec_from_columns
from reduction.calibration import Calibration, compute_q_f


def naive_pose(theta: np.ndarray, cal: dict) -> np.ndarray:
    T = np.array(cal["T_femur_base"], dtype=float)
    for th, link in zip(theta, cal["dh"]):
        a = th + link["theta_offset_rad"]
        ca, sa = math.cos(link["alpha_rad"]), math.sin(link["alpha_rad"])
        A = np.array([[math.cos(a), -math.sin(a) * ca, math.sin(a) * sa, link["a_mm"] * math.cos(a)],
                      [math.sin(a), math.cos(a) * ca, -math.cos(a) * sa, link["a_mm"] * math.sin(a)],
                      [0.0, sa, ca, link["d_mm"]],
                      [0.0, 0.0, 0.0, 1.0]])
        T = T @ A
    return T @ np.array(cal["T_flange_tibia"], dtype=float)


def test_rotvec_closed_form_matches_scipy_at_every_angle():
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(4000, 3))
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    # small, knee-sized, wide, and within 1e-12 .. 1e-3 rad of 180 deg (where the axis comes
    # from the symmetric part), plus exactly 0 and exactly 180 deg
    angle = np.concatenate([10.0 ** rng.uniform(-14, -2, 1000), rng.uniform(0, 0.5, 1000),
                            rng.uniform(0.5, math.pi, 1000), math.pi - 10.0 ** rng.uniform(-12, -3, 1000)])
    angle[[0, -1]] = 0.0, math.pi
    R = Rotation.from_rotvec(axis * angle[:, None]).as_matrix()
    got = rotvec_from_columns(R[:, :, 0].T, R[:, :, 1].T, R[:, :, 2].T).T
    ref = Rotation.from_matrix(R).as_rotvec()
    # at exactly 180 deg +axis and -axis are the same rotation
    err = np.minimum(np.abs(got - ref).max(axis=1), np.abs(got + ref).max(axis=1))
    err[:-1] = np.abs(got - ref).max(axis=1)[:-1]
    assert err.max() < 4e-15
    # q_from_pose: the same on (..., 4, 4), NaN rotation for a non-finite one
    T = np.zeros((2, 3, 4, 4))
    T[..., :3, :3] = R[:6].reshape(2, 3, 3, 3)
    T[..., :3, 3] = rng.normal(size=(2, 3, 3))
    T[1, 2, 0, 0] = np.inf
    q = q_from_pose(T)
    assert q.shape == (2, 3, 6)
    np.testing.assert_array_equal(q[..., :3], T[..., :3, 3])
    np.testing.assert_allclose(q.reshape(6, 6)[:5, 3:], ref[:5], rtol=0, atol=4e-15)
    assert np.isnan(q[1, 2, 3:]).all()
    single = np.eye(4)
    single[:3, :3] = R[2500]  # one pose (4, 4), beyond 90 deg
    assert np.linalg.norm(ref[2500]) > math.pi / 2
    np.testing.assert_allclose(q_from_pose(single)[3:], ref[2500], rtol=0, atol=4e-15)


def test_compute_q_f_against_naive_pose_scipy_rotvec_and_hand_moved_wrench():
    isl_cal = isl_mod.default_calibration().to_calibration()
    rng = np.random.default_rng(5)
    M = np.diag([100, 100, 200, 1e4, 1e4, 1e4]) + rng.standard_normal((6, 6))
    R_lc = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    p_lc = np.array([1.0, 2.0, -30.0])
    T_tl = np.eye(4)
    T_tl[:3, :3], T_tl[:3, 3] = R_lc, p_lc
    zero = rng.normal(0, 0.05, 6)
    cal = Calibration.from_dict({"isl": isl_cal, "load_cell": {
        "matrix_wrench_per_V": M.tolist(), "zero_V": zero.tolist(), "T_tibia_loadcell": T_tl.tolist()}})
    pots = cal.isl.potentiometers
    n = 300
    # joint motion up to ~0.6 rad about the equilibrium posture: tibial rotations up to ~60 deg
    theta = np.radians(isl_mod.DEFAULT_THETA_EQ_DEG) + rng.normal(0, 0.2, size=(n, 6))
    v_isl = pots.volts_from_theta(theta)
    v_lc = zero + rng.normal(0, 0.5, size=(n, 6))
    theta_eq = np.radians(isl_mod.DEFAULT_THETA_EQ_DEG) + rng.normal(0, 0.05, 6)
    T_eq = naive_pose(theta_eq, isl_cal)
    q, f = compute_q_f(v_isl, v_lc, cal, T_eq)
    assert q.shape == f.shape == (n, 6)
    T_rel = np.array([np.linalg.inv(T_eq) @ naive_pose(theta[k], isl_cal) for k in range(n)])
    rotvec = Rotation.from_matrix(T_rel[:, :3, :3]).as_rotvec()
    assert np.abs(T_rel[:, :3, 3]).max() > 50 and np.linalg.norm(rotvec, axis=1).max() > 0.8
    np.testing.assert_allclose(q[:, :3], T_rel[:, :3, 3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(q[:, 3:], rotvec, rtol=0, atol=1e-12)
    w_lc = (v_lc - zero) @ M.T
    force_t = w_lc[:, :3] @ R_lc.T
    moment_t = w_lc[:, 3:] @ R_lc.T + np.cross(p_lc, force_t)
    f_ref = np.concatenate([np.einsum("nij,nj->ni", T_rel[:, :3, :3], force_t),
                            np.einsum("nij,nj->ni", T_rel[:, :3, :3], moment_t)], axis=1)
    assert np.abs(f_ref[:, 3:]).max() > 1e3
    np.testing.assert_allclose(f, f_ref, rtol=1e-12, atol=1e-9)
    # a voltage outside the potentiometer model gives NaN q (measure.py drops such a repeat)
    v_bad = v_isl[:3].copy()
    v_bad[1, 2] = -1e6
    q_bad, _ = compute_q_f(v_bad, v_lc[:3], cal, T_eq)
    assert np.isnan(q_bad[1]).all() and np.isfinite(q_bad[[0, 2]]).all()
