"""Grood–Suntay joint coordinate system (JCS) of the knee from kneerig's femoral/tibial frames.

Foundation level: numpy only.

Arrays and frames
-----------------
``T``: the tibial frame in the femoral frame (``T_femur_tibia``), shape ``(..., 4, 4)``, mm;
both frames right-handed, x anterior, z superior, y = z × x (medial for a right knee, lateral for
a left knee). ``q``: kneerig's ``(..., 6)`` = (ux, uy, uz [mm], thx, thy, thz [rad], rotation
vector), ``T = [[expm([theta]x), u], [0, 1]]``.
``jcs``: shape ``(..., 6)`` in :data:`JCS_NAMES` order = (medial, posterior, superior [mm],
flexion, valgus, internal_rotation [rad]), each positive in the sense of the simVITRO channel
name (``Knee JCS Medial`` ... ``Knee JCS Internal Rotation``): the tibia moved / rotated that way
relative to the femur.

Right knee (Grood & Suntay 1983, in kneerig axes)
-------------------------------------------------
- ``e1`` = femoral flexion axis = femoral +y (medial); ``e3`` = tibial long axis = tibial +Z;
  ``e2 = e3 × e1 / |e3 × e1|``, the floating axis (posterior at the neutral pose).
- ``R = Ry(flexion) · Rx(-valgus) · Rz(internal_rotation)`` (intrinsic y–x'–z''):
  flexion about ``e1`` (+ = distal tibia posterior), varus about the floating axis (+x rotation
  moves the distal tibia medially, so valgus = −that angle), internal rotation about ``e3``
  (+ = tibial anterior axis turns medially).
- The tibial origin's position ``H`` (femoral origin to tibial origin) in the non-orthogonal
  basis: ``H = medial·e1 + posterior·e2 + superior·e3``.
- At small motion: medial ≈ uy, posterior ≈ −ux, superior ≈ uz, flexion ≈ thy, valgus ≈ −thx,
  internal_rotation ≈ thz (:func:`q_signs`).

Left knee (mirror)
------------------
A left knee is the mirror image of a right knee in the sagittal plane: with
``M = diag(1, −1, 1)`` the pose ``M T M`` is a right-knee pose, and the left knee's JCS is the
right-knee JCS of it. So medial ≈ −uy, valgus ≈ +thx, internal_rotation ≈ −thz; flexion,
posterior, superior keep their signs.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

JCS_NAMES: tuple[str, ...] = ("medial", "posterior", "superior", "flexion", "valgus",
                              "internal_rotation")
"""The six joint coordinates, in simVITRO's channel order."""

JCS_UNITS_INTERNAL: tuple[str, ...] = ("mm", "mm", "mm", "rad", "rad", "rad")
JCS_REPORT_NAMES: tuple[str, ...] = ("medial_mm", "posterior_mm", "superior_mm", "flexion_deg",
                                     "valgus_deg", "internal_rotation_deg")

SIDES: tuple[str, ...] = ("right", "left")

_MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])

_Q_SIGNS = {
    # jcs component -> (index into q, sign) at small motion
    "right": ((1, 1.0), (0, -1.0), (2, 1.0), (4, 1.0), (3, -1.0), (5, 1.0)),
    "left": ((1, -1.0), (0, -1.0), (2, 1.0), (4, 1.0), (3, 1.0), (5, -1.0)),
}


def _check_side(side: str) -> str:
    if side not in SIDES:
        from kneerig.errors import BadInputError

        raise BadInputError(f"knee side must be 'right' or 'left', got {side!r}")
    return side


def one_side(sides: "Iterable[str]", *, purpose: str) -> str:
    """The one knee side of a set of trials; one-line ``BadInputError`` naming ``purpose`` if
    they hold both (one specimen at a time) or none.

    >>> one_side(["left", "left"], purpose="one specimen per recording")
    'left'
    """
    from kneerig.errors import BadInputError

    found = set(sides)
    if len(found) > 1:
        raise BadInputError(f"trials of both sides given ({', '.join(sorted(found))}): {purpose}")
    if not found:
        raise BadInputError("no trials given")
    return _check_side(found.pop())


def mirror_pose(T: np.ndarray) -> np.ndarray:
    """``M T M`` with ``M = diag(1, -1, 1, 1)``: the sagittal mirror image of poses ``(..., 4, 4)``."""
    T = np.asarray(T, dtype=float)
    return _MIRROR @ T @ _MIRROR


def jcs_from_pose(T: np.ndarray, *, side: str = "right") -> np.ndarray:
    """Grood–Suntay joint coordinates of tibial poses.

    Parameters
    ----------
    T : numpy.ndarray, shape (..., 4, 4)
        The tibial frame in the femoral frame (mm).
    side : {"right", "left"}

    Returns
    -------
    numpy.ndarray, shape (..., 6)
        (medial, posterior, superior [mm], flexion, valgus, internal_rotation [rad]).
    """
    T = np.asarray(T, dtype=float)
    if _check_side(side) == "left":
        T = mirror_pose(T)
    R = T[..., :3, :3]
    H = T[..., :3, 3]
    flexion = np.arctan2(R[..., 0, 2], R[..., 2, 2])
    varus = np.arctan2(-R[..., 1, 2], np.hypot(R[..., 0, 2], R[..., 2, 2]))
    internal = np.arctan2(R[..., 1, 0], R[..., 1, 1])
    # basis: e1 = (0, 1, 0), e3 = R[:, 2], e2 = (-cos flexion, 0, sin flexion)
    e3 = R[..., :, 2]
    e2 = np.stack([-np.cos(flexion), np.zeros_like(flexion), np.sin(flexion)], axis=-1)
    posterior = np.einsum("...i,...i->...", H, e2)
    h1 = H[..., 1]
    h3 = np.einsum("...i,...i->...", H, e3)
    c = e3[..., 1]  # e1 . e3 = -sin(varus)
    det = 1.0 - c * c
    medial = (h1 - c * h3) / det
    superior = (h3 - c * h1) / det
    return np.stack([medial, posterior, superior, flexion, -varus, internal], axis=-1)


def _rot(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(np.shape(angle) + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def pose_from_jcs(jcs: np.ndarray, *, side: str = "right") -> np.ndarray:
    """Inverse of :func:`jcs_from_pose`: joint coordinates ``(..., 6)`` -> poses ``(..., 4, 4)``."""
    j = np.asarray(jcs, dtype=float)
    medial, posterior, superior, flexion, valgus, internal = np.moveaxis(j, -1, 0)
    R = _rot(1, flexion) @ _rot(0, -valgus) @ _rot(2, internal)
    e1 = np.zeros(R.shape[:-1])
    e1[..., 1] = 1.0
    e2 = np.stack([-np.cos(flexion), np.zeros_like(flexion), np.sin(flexion)], axis=-1)
    e3 = R[..., :, 2]
    H = medial[..., None] * e1 + posterior[..., None] * e2 + superior[..., None] * e3
    T = np.zeros(j.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = H
    T[..., 3, 3] = 1.0
    if _check_side(side) == "left":
        T = mirror_pose(T)
    return T


def rotation_from_rotvec(theta: np.ndarray) -> np.ndarray:
    """``expm([theta]x)`` ``(..., 3, 3)`` of rotation vectors ``theta`` ``(..., 3)`` rad: the
    rotation part of :func:`pose_from_q`, for callers that need only it.

    The unit quaternion ``(sin(a/2) theta/a, cos(a/2))``, ``a = |theta|`` (below 1e-3 rad the
    scale ``sin(a/2)/a`` by its series ``1/2 - a^2/48 + a^4/3840``), then its rotation matrix:
    scipy's ``Rotation.from_rotvec(theta).as_matrix()`` operation for operation, so the same
    bits (the committed recordings were made with scipy's), without importing scipy.spatial
    (most of a reduction's start-up). A rotation vector that is not finite, or so large that
    its norm overflows, gives a matrix of NaN (no warning): the caller's check refuses it.
    """
    theta = np.asarray(theta, dtype=float)
    flat = theta.reshape(-1, 3)
    x, y, z = flat[:, 0], flat[:, 1], flat[:, 2]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        angle = np.sqrt(x * x + y * y + z * z)
        small = angle <= 1e-3
        a2 = angle * angle
        scale = np.where(small, 0.5 - a2 / 48 + a2 * a2 / 3840, np.sin(angle / 2) / angle)
        qx, qy, qz, qw = x * scale, y * scale, z * scale, np.cos(angle / 2)
        x2, y2, z2, w2 = qx * qx, qy * qy, qz * qz, qw * qw
        xy, zw, xz, yw, yz, xw = qx * qy, qz * qw, qx * qz, qy * qw, qy * qz, qx * qw
        R = np.stack([x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw),
                      2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw),
                      2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2], axis=-1)
    return R.reshape(*theta.shape[:-1], 3, 3)


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as ``(x, y, z, w)`` of rotation matrices ``R`` ``(..., 3, 3)``
    (what rerun's transforms take): scipy's ``Rotation.from_matrix(R).as_quat()`` method for a
    rotation matrix (from the largest of the trace and the diagonal, so no division by a small
    number), without importing scipy.spatial. ``q`` and ``-q`` are the same rotation."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    diag = np.stack([flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]], axis=-1)
    trace = diag.sum(axis=-1)
    choice = np.argmax(np.concatenate([diag, trace[:, None]], axis=-1), axis=-1)
    q = np.empty((flat.shape[0], 4))
    by_trace = choice == 3
    m = flat[by_trace]
    q[by_trace] = np.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0],
                            m[:, 1, 0] - m[:, 0, 1], 1.0 + trace[by_trace]], axis=-1)
    for i in range(3):
        rows = choice == i
        if not rows.any():
            continue
        j, k = (i + 1) % 3, (i + 2) % 3
        m = flat[rows]
        q[rows, i] = 1.0 - trace[rows] + 2.0 * m[:, i, i]
        q[rows, j] = m[:, j, i] + m[:, i, j]
        q[rows, k] = m[:, k, i] + m[:, i, k]
        q[rows, 3] = m[:, k, j] - m[:, j, k]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(*R.shape[:-2], 4)


def pose_from_q(q: np.ndarray) -> np.ndarray:
    """The pose ``T = [[expm([theta]x), u], [0, 1]]`` ``(..., 4, 4)`` of kneerig's ``q``
    ``(..., 6)`` (mm, rotation vector in rad): the one conversion of every stage (the simulator,
    the model's scene and the reduction's reports; :mod:`acquisition.rigid` re-exports it, and
    :func:`acquisition.rigid.q_from_pose` is its inverse); the rotation is
    :func:`rotation_from_rotvec`."""
    q = np.asarray(q, dtype=float)
    lead = q.shape[:-1]
    flat = q.reshape(-1, 6)
    T = np.zeros((flat.shape[0], 4, 4))
    T[:, :3, :3] = rotation_from_rotvec(flat[:, 3:])
    T[:, :3, 3] = flat[:, :3]
    T[:, 3, 3] = 1.0
    return T.reshape(*lead, 4, 4)


def jcs_from_q(q: np.ndarray, *, side: str = "right") -> np.ndarray:
    """Joint coordinates of kneerig's ``q`` ``(..., 6)`` (rotation vector), via its pose."""
    return jcs_from_pose(pose_from_q(q), side=side)


def q_signs(side: str = "right") -> tuple[tuple[int, float], ...]:
    """For each JCS component, ``(index into q, sign)`` such that ``jcs ≈ sign · q[index]`` at small motion."""
    return _Q_SIGNS[_check_side(side)]


def jcs_to_report(jcs: np.ndarray) -> np.ndarray:
    """Joint coordinates ``(..., 6)`` in mm/rad -> mm/deg (the edge; columns :data:`JCS_REPORT_NAMES`)."""
    from kneerig.conventions import DEG_PER_RAD

    out = np.array(jcs, dtype=float, copy=True)
    out[..., 3:] *= DEG_PER_RAD
    return out


__all__ = [
    "one_side",
    "quaternion_from_rotation",
    "JCS_NAMES",
    "JCS_UNITS_INTERNAL",
    "JCS_REPORT_NAMES",
    "SIDES",
    "mirror_pose",
    "jcs_from_pose",
    "pose_from_jcs",
    "jcs_from_q",
    "pose_from_q",
    "rotation_from_rotvec",
    "q_signs",
    "jcs_to_report",
]
