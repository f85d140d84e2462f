"""kneerig.jcs against an independent, geometric construction of the Grood–Suntay floating axis."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneerig import jcs

REPO_REC = "recordings/loch1992_reference.mcap"


def _independent_right(T: np.ndarray) -> np.ndarray:
    """Grood–Suntay by axes and projections (no Euler decomposition), right knee, kneerig axes."""
    out = []
    for Ti in T.reshape(-1, 4, 4):
        R, H = Ti[:3, :3], Ti[:3, 3]
        x_f = np.array([1.0, 0.0, 0.0])
        e1 = np.array([0.0, 1.0, 0.0])  # femoral flexion axis (medial)
        e3 = R[:, 2]  # tibial long axis (superior)
        e2 = np.cross(e3, e1)
        e2 /= np.linalg.norm(e2)  # floating axis
        post_f = -x_f
        flexion = np.arctan2(np.dot(np.cross(post_f, e2), e1), np.dot(post_f, e2))
        valgus = np.arcsin(np.dot(e1, e3))  # angle between e1 and e3 minus 90 deg, valgus +
        post_t = -R[:, 0]
        internal = np.arctan2(np.dot(np.cross(e2, post_t), e3), np.dot(e2, post_t))
        S = np.linalg.solve(np.column_stack([e1, e2, e3]), H)
        out.append([S[0], S[1], S[2], flexion, valgus, internal])
    return np.array(out).reshape(T.shape[:-2] + (6,))


def _random_poses(rng: np.random.Generator, n: int, max_angle: float = 1.2) -> np.ndarray:
    T = np.zeros((n, 4, 4))
    # rotations well inside the gimbal limits (|varus| < 90 deg)
    angles = rng.uniform(-max_angle, max_angle, size=(n, 3))
    T[:, :3, :3] = Rotation.from_euler("YXZ", angles).as_matrix() @ Rotation.from_rotvec(
        rng.normal(scale=0.05, size=(n, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(scale=20.0, size=(n, 3))
    T[:, 3, 3] = 1.0
    return T


def test_random_poses_match_independent_construction():
    rng = np.random.default_rng(11)
    T = _random_poses(rng, 500)
    got = jcs.jcs_from_pose(T)
    want = _independent_right(T)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    # a flexion beyond 90 deg (a deeply flexed knee) too
    T2 = _random_poses(rng, 50, max_angle=0.5)
    T2[:, :3, :3] = Rotation.from_euler("y", 2.3).as_matrix() @ T2[:, :3, :3]
    np.testing.assert_allclose(jcs.jcs_from_pose(T2), _independent_right(T2), rtol=0, atol=1e-9)


def test_round_trip_and_batch_shapes():
    rng = np.random.default_rng(5)
    T = _random_poses(rng, 24).reshape(2, 3, 4, 4, 4)
    for side in jcs.SIDES:
        j = jcs.jcs_from_pose(T, side=side)
        assert j.shape == (2, 3, 4, 6)
        np.testing.assert_allclose(jcs.pose_from_jcs(j, side=side), T, rtol=0, atol=1e-10)


def test_senses_right_knee():
    """Each coordinate is positive in the sense its simVITRO channel name says (right knee)."""
    def pose(R=np.eye(3), p=(0.0, 0.0, 0.0)):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p
        return T

    # x anterior, y medial (right knee), z superior
    assert jcs.jcs_from_pose(pose(p=(0, 2.0, 0)))[0] == pytest.approx(2.0)  # medial
    assert jcs.jcs_from_pose(pose(p=(-3.0, 0, 0)))[1] == pytest.approx(3.0)  # posterior
    assert jcs.jcs_from_pose(pose(p=(0, 0, 1.5)))[2] == pytest.approx(1.5)  # superior
    # flexion: the distal tibia (-Z) moves posteriorly (-x)
    R = Rotation.from_rotvec([0, 0.3, 0]).as_matrix()
    assert (R @ [0, 0, -1])[0] < 0
    assert jcs.jcs_from_pose(pose(R))[3] == pytest.approx(0.3)
    # valgus: the distal tibia moves laterally (-y for a right knee)
    R = Rotation.from_rotvec([0.2, 0, 0]).as_matrix()
    assert (R @ [0, 0, -1])[1] > 0  # medially: varus
    assert jcs.jcs_from_pose(pose(R))[4] == pytest.approx(-0.2)
    # internal rotation: the tibial anterior axis turns medially
    R = Rotation.from_rotvec([0, 0, 0.25]).as_matrix()
    assert (R @ [1, 0, 0])[1] > 0
    assert jcs.jcs_from_pose(pose(R))[5] == pytest.approx(0.25)


def test_left_knee_mirror_senses_and_construction():
    """A left knee: +y is lateral. Senses by direct construction, and the mirror of a right knee."""
    def pose(R=np.eye(3), p=(0.0, 0.0, 0.0)):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p
        return T

    left = lambda T: jcs.jcs_from_pose(T, side="left")  # noqa: E731
    assert left(pose(p=(0, -2.0, 0)))[0] == pytest.approx(2.0)  # medial is -y
    assert left(pose(p=(-3.0, 0, 0)))[1] == pytest.approx(3.0)
    R = Rotation.from_rotvec([0, 0.3, 0]).as_matrix()
    assert left(pose(R))[3] == pytest.approx(0.3)  # flexion unchanged
    # valgus of a left knee: the distal tibia moves laterally = +y
    R = Rotation.from_rotvec([0.2, 0, 0]).as_matrix()
    assert (R @ [0, 0, -1])[1] > 0
    assert left(pose(R))[4] == pytest.approx(0.2)
    # internal rotation: anterior axis turns medially = toward -y
    R = Rotation.from_rotvec([0, 0, -0.25]).as_matrix()
    assert (R @ [1, 0, 0])[1] < 0
    assert left(pose(R))[5] == pytest.approx(0.25)
    # random poses: left JCS of a pose = independent right JCS of its reflection y -> -y
    rng = np.random.default_rng(3)
    T = _random_poses(rng, 200)
    M = np.diag([1.0, -1.0, 1.0, 1.0])
    np.testing.assert_allclose(left(T), _independent_right(M @ T @ M), rtol=0, atol=1e-9)
    # and the small-motion sign table
    q = np.array([0.3, -0.2, 0.1, 1e-4, -2e-4, 3e-4])
    for side in jcs.SIDES:
        j = jcs.jcs_from_q(q, side=side)
        approx = [s * q[i] for i, s in jcs.q_signs(side)]
        np.testing.assert_allclose(j, approx, atol=1e-3 * 0.3)


def test_jcs_from_q_matches_rotvec_pose():
    """q's pose is ``[[expm([theta]x), u], [0, 1]]``: built here with the matrix exponential of
    the skew matrix (scipy.linalg.expm), not with the rotation-vector code under test."""
    from scipy.linalg import expm

    rng = np.random.default_rng(8)
    q = np.column_stack([rng.normal(scale=5, size=(100, 3)), rng.normal(scale=0.4, size=(100, 3))])
    q[0, 3:] = 0.0
    q[1, 3:] = [0.0, 0.0, 3.1]  # near a half turn
    T = np.zeros((100, 4, 4))
    for i, (x, y, z) in enumerate(q[:, 3:]):
        T[i, :3, :3] = expm(np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]))
    T[:, :3, 3] = q[:, :3]
    T[:, 3, 3] = 1
    np.testing.assert_allclose(jcs.pose_from_q(q), T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(jcs.jcs_from_q(q), _independent_right(T), rtol=0, atol=1e-9)


def test_reference_recording_poses_match_independent_construction():
    from recordings import reader
    from recordings import recording_format as rf
    from reduction.calibration import Calibration, compute_femur_tibia

    header = reader.read_header(REPO_REC)
    cal = Calibration.from_dict(header.calibration)
    _, volts = reader.read_all_samples(REPO_REC, rf.TOPIC_ISL)
    T = compute_femur_tibia(volts[::97], cal.isl)
    assert len(T) > 100
    got = jcs.jcs_from_pose(T)
    np.testing.assert_allclose(got, _independent_right(T), rtol=0, atol=1e-9)
    # and the rotation part agrees with the q rotation vector at small motion (x anterior...)
    from acquisition.rigid import q_from_pose

    q = q_from_pose(T)
    np.testing.assert_allclose(jcs.jcs_from_q(q), got, rtol=0, atol=1e-9)


def test_trials_of_both_sides_are_refused_by_import_and_laxity(tmp_path):
    """One rule (kneerig.jcs.one_side) for the importer and the laxity reduction: a left and a right
    trial are two specimens; each refuses them in one line before anything is written."""
    from types import SimpleNamespace

    import pytest

    from kneerig.errors import BadInputError
    from kneerig.jcs import one_side
    from recordings.simvitro_import import write_simvitro_recording
    from reduction.laxity import identify_laxity

    trials = [SimpleNamespace(side="right", warnings=[]), SimpleNamespace(side="left", warnings=[])]
    out = tmp_path / "x.mcap"
    with pytest.raises(BadInputError, match=r"both sides given \(left, right\): one specimen per recording"):
        write_simvitro_recording(trials, out, overwrite=False)
    with pytest.raises(BadInputError, match=r"both sides given \(left, right\): one specimen at a time"):
        identify_laxity(trials)
    assert not out.exists()
    assert one_side(["left"] * 3, purpose="x") == "left"
    with pytest.raises(BadInputError, match="knee side must be 'right' or 'left'"):
        one_side(["sinister"], purpose="x")


@pytest.mark.parametrize("scale", [0.0, 1e-9, 5e-4, 1e-3, 2e-3, 0.05, 0.5, 2.0, 7.0])
def test_rotation_from_rotvec_has_scipys_bits(scale):
    """The rotation of pose_from_q equals scipy's Rotation.from_rotvec(...).as_matrix() to the
    bit (the committed recordings were made with scipy's), on both sides of the small-angle
    series, and is a rotation within rounding."""
    from kneerig.jcs import rotation_from_rotvec

    theta = np.random.default_rng(int(scale * 1e9) % 2**32).normal(size=(5000, 3)) * scale
    R = rotation_from_rotvec(theta)
    assert np.array_equal(R, Rotation.from_rotvec(theta).as_matrix())
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    assert rotation_from_rotvec(theta.reshape(50, 100, 3)).shape == (50, 100, 3, 3)


def test_quaternion_from_rotation_is_scipys_up_to_sign():
    # scipy's Rotation (independent of kneerig) on random rotations and on each branch of the
    # method: the trace largest (identity), and each diagonal entry largest (half turns)
    from kneerig.jcs import quaternion_from_rotation

    R = np.concatenate([Rotation.random(500, random_state=7).as_matrix(), np.eye(3)[None],
                        np.diag([1.0, -1.0, -1.0])[None], np.diag([-1.0, 1.0, -1.0])[None],
                        np.diag([-1.0, -1.0, 1.0])[None]])
    q = quaternion_from_rotation(R)
    want = Rotation.from_matrix(R).as_quat()
    same = np.minimum(np.abs(q - want).max(axis=1), np.abs(q + want).max(axis=1))
    assert same.max() < 1e-12
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert quaternion_from_rotation(R.reshape(2, 252, 3, 3)).shape == (2, 252, 4)
