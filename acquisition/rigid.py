"""Rigid-body helpers shared by the simulator and the reduction (vectorized, no Python loops).

Arrays
------
``T``: homogeneous transforms, shape ``(..., 4, 4)``, translations in mm.
``q``: generalized displacement, shape ``(..., 6)`` = (ux, uy, uz [mm], thx, thy, thz [rad]),
the rotation part a rotation vector (see :mod:`kneerig.conventions`).
``w``: wrench, shape ``(..., 6)`` = (fx, fy, fz [N], mx, my, mz [N mm]).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def pose_from_q(q: np.ndarray) -> np.ndarray:
    """Transform ``[[R, u], [0, 1]]`` with ``R = expm([theta]x)``; ``q`` shape ``(..., 6)``."""
    q = np.asarray(q, dtype=float)
    lead = q.shape[:-1]
    flat = q.reshape(-1, 6)
    T = np.zeros((flat.shape[0], 4, 4))
    T[:, :3, :3] = Rotation.from_rotvec(flat[:, 3:]).as_matrix()
    T[:, :3, 3] = flat[:, :3]
    T[:, 3, 3] = 1.0
    return T.reshape(*lead, 4, 4)


def q_from_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_from_q`; ``T`` shape ``(..., 4, 4)`` -> ``(..., 6)``.

    A pose with a non-finite rotation (e.g. from NaN/Inf volts) gives NaN rotation entries.
    """
    T = np.asarray(T, dtype=float)
    lead = T.shape[:-2]
    flat = T.reshape(-1, 4, 4)
    q = np.empty((flat.shape[0], 6))
    q[:, :3] = flat[:, :3, 3]
    finite = np.isfinite(flat[:, :3, :3]).all(axis=(1, 2))
    if finite.all():
        q[:, 3:] = Rotation.from_matrix(flat[:, :3, :3]).as_rotvec()
    else:  # scipy's SVD does not converge on NaN/Inf
        q[:, 3:] = np.nan
        if finite.any():
            q[finite, 3:] = Rotation.from_matrix(flat[finite, :3, :3]).as_rotvec()
    return q.reshape(*lead, 6)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms, shape ``(..., 4, 4)``."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def move_wrench(w: np.ndarray, T_a_b: np.ndarray) -> np.ndarray:
    """Express a wrench given in frame b (about b's origin) in frame a's axes about a's origin.

    ``T_a_b`` is the pose of b in a, shape ``(..., 4, 4)``; ``w`` shape ``(..., 6)``.
    ``f_a = R f_b``; ``m_a = R m_b + p x f_a``.
    """
    w = np.asarray(w, dtype=float)
    R = T_a_b[..., :3, :3]
    p = T_a_b[..., :3, 3]
    f = np.einsum("...ij,...j->...i", R, w[..., :3])
    m = np.einsum("...ij,...j->...i", R, w[..., 3:]) + np.cross(p, f)
    return np.concatenate([f, m], axis=-1)
