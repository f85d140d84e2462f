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

from kneerig.jcs import pose_from_q  # noqa: F401 (the one conversion q -> T, for the stages)


def rotvec_from_columns(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3, ...)`` of the rotations whose columns are ``x``, ``y``, ``z`` ``(3, ...)``.

    Closed form: with ``v = vee(R - R^T) / 2`` (= sin(angle) * axis), ``s = |v|`` and
    ``c = (tr R - 1) / 2``, the rotation vector is ``atan2(s, c) / s * v`` (``v (1 + s**2 / 6)``
    below ``s = 1e-12``). Beyond 90 deg (``c < 0``) the axis comes from the symmetric part
    ``(R + R^T) / 2 - c I = (1 - c) axis axis^T`` instead, so the result stays accurate up to
    and at 180 deg. The angle is in ``[0, pi]``. Non-finite input gives NaN.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # non-finite input -> NaN
        v = np.stack([0.5 * (y[2] - z[1]), 0.5 * (z[0] - x[2]), 0.5 * (x[1] - y[0])])
        s = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        c = 0.5 * (x[0] + y[1] + z[2] - 1.0)
        angle = np.arctan2(s, c)
        factor = np.where(s > 1e-12, angle / np.where(s > 0, s, 1.0), 1.0 + s * s / 6.0)
        out = v * factor
    bad = ~np.isfinite(s + c)  # some entry is non-finite (every entry enters s or c)
    wide = (c < 0.0) & ~bad
    if np.any(wide):
        # B = sym(R) - c I = (1 - c) k k^T: k from B's column of largest diagonal, signed as v
        cw = c[wide]
        B = np.stack([np.stack([x[i][wide] for i in range(3)]),
                      np.stack([y[i][wide] for i in range(3)]),
                      np.stack([z[i][wide] for i in range(3)])], axis=1)  # B[i, j] = R[i, j]
        B = 0.5 * (B + B.transpose(1, 0, 2))
        for i in range(3):
            B[i, i] -= cw
        i = np.argmax(np.stack([B[0, 0], B[1, 1], B[2, 2]]), axis=0)
        m = np.arange(cw.shape[0])
        k = B[:, i, m] / np.sqrt(B[i, i, m] * (1.0 - cw))  # (3, m)
        k = np.where(np.sum(k * v[:, wide], axis=0) < 0.0, -k, k)
        out[:, wide] = k * angle[wide]
    if np.any(bad):
        out[:, bad] = np.nan
    return out


def q_from_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_from_q`; ``T`` shape ``(..., 4, 4)`` -> ``(..., 6)``.

    The rotation vector is :func:`rotvec_from_columns`. A pose with a non-finite rotation (e.g.
    from NaN/Inf volts) gives NaN rotation entries.
    """
    T = np.asarray(T, dtype=float)
    q = np.empty(T.shape[:-2] + (6,))
    q[..., :3] = T[..., :3, 3]
    R = np.moveaxis(T[..., :3, :3], (-2, -1), (0, 1))  # R[i, j, ...]
    q[..., 3:] = np.moveaxis(rotvec_from_columns(R[:, 0], R[:, 1], R[:, 2]), 0, -1)
    return q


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
