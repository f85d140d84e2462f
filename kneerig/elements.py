"""Stiffness of the discrete elements (ACL or graft spring, cartilage layer) and stiffness checks.

Shared by every stage: the simulated specimen (acquisition), the identification (reduction,
``K_knee = K_joint - K_layer``) and the model (knee_model) all use these formulas, so there is
one copy of them. Both elements are linearized about the equilibrium with no initial tension (Loch et al. 1992, eq A4-A10).
An element whose length (or thickness) changes by ``delta = g . q`` for a small motion ``q``
contributes ``k g g^T`` to the joint stiffness, where ``g`` (shape ``(6,)``) is its
*generalized direction*: for a line of action through a tibial point ``p`` with unit direction
``n``, ``g = (n, p x n)`` (the Pluecker coordinates of the line).

Arrays
------
points: shape ``(..., 3)``, mm, in the tibial frame at equilibrium (= femoral frame there).
g: shape ``(..., 6)``; ``K``: shape ``(..., 6, 6)``, units as in :mod:`kneerig.conventions`.
"""

from __future__ import annotations

import numbers

import numpy as np

from kneerig.errors import BadInputError, StiffnessError

SYMMETRY_RTOL = 1e-6
"""|K - K^T| may be at most this times max|K|; K is then replaced by (K + K^T)/2."""


def validate_stiffness(K: object, *, name: str = "K_knee") -> np.ndarray:
    """Return ``K`` as a symmetric ``(6, 6)`` float array, or raise :class:`StiffnessError`.

    Checks: shape 6x6, finite, symmetric within ``SYMMETRY_RTOL`` of its largest entry, and
    positive definite (Cholesky). Messages name ``name`` and the offending entry.
    """
    if isinstance(K, np.ndarray):
        if K.dtype.kind not in "iuf":
            raise StiffnessError(f"{name} is not a numeric 6x6 matrix")
    elif isinstance(K, (list, tuple)):
        # JSON true is not 1 and "23.4" is not a number: entries are checked before conversion
        for i, row in enumerate(K):
            if not isinstance(row, (list, tuple)):
                raise StiffnessError(f"{name} must be 6x6 (a list of 6 rows), row {i} is {row!r}")
            for j, v in enumerate(row):
                if isinstance(v, bool) or not isinstance(v, numbers.Real):
                    raise StiffnessError(f"{name}[{i}][{j}] is {v!r}, not a number")
    else:
        raise StiffnessError(f"{name} is not a numeric 6x6 matrix, got {type(K).__name__}")
    try:
        arr = np.array(K, dtype=float)
    except (TypeError, ValueError):
        raise StiffnessError(f"{name} must be 6x6 (rows of different lengths)") from None
    if arr.shape != (6, 6):
        raise StiffnessError(f"{name} must be 6x6, got shape {arr.shape}")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        i, j = bad[0]
        raise StiffnessError(f"{name}[{i}][{j}] is {arr[i, j]} (a non-finite entry)")
    scale = float(np.max(np.abs(arr)))
    asym = np.abs(arr - arr.T)
    if scale == 0 or asym.max() > SYMMETRY_RTOL * scale:
        i, j = np.unravel_index(np.argmax(asym), asym.shape)
        raise StiffnessError(
            f"{name} is not symmetric: [{i}][{j}] = {arr[i, j]:g} but [{j}][{i}] = {arr[j, i]:g}"
        )
    sym = 0.5 * (arr + arr.T)
    try:
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        low = float(np.linalg.eigvalsh(sym)[0])
        raise StiffnessError(
            f"{name} is not positive definite (smallest eigenvalue {low:.6g})"
        ) from None
    return sym


def generalized_direction(point_mm: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``g = (n, p x n)`` with ``n`` the unit ``direction``; broadcasts over leading axes.

    Examples
    --------
    >>> generalized_direction(np.array([0.0, 26.0, 11.0]), np.array([0.0, 0.0, 1.0]))
    array([ 0.,  0.,  1., 26.,  0.,  0.])
    """
    p = np.asarray(point_mm, dtype=float)
    d = np.asarray(direction, dtype=float)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise BadInputError(f"direction must be a finite non-zero vector, got {d.tolist()}")
    n = d / norm
    return np.concatenate(np.broadcast_arrays(n, np.cross(p, n)), axis=-1)


def graft_direction(femur_attachment_mm: np.ndarray, tibia_attachment_mm: np.ndarray) -> np.ndarray:
    """Generalized direction of a graft: elongation ``= g . q`` (eq A5, A6).

    The graft runs from the femoral attachment ``A`` to the tibial attachment ``t``; a small
    tibial motion moves ``t`` by ``u + theta x t``, so the elongation is ``e . u + theta . (t x e)``
    with ``e = (t - A)/|t - A|``.
    """
    femur = np.asarray(femur_attachment_mm, dtype=float)
    tibia = np.asarray(tibia_attachment_mm, dtype=float)
    length = np.linalg.norm(tibia - femur, axis=-1)
    if np.any(length <= 0):
        raise BadInputError(
            f"graft attachments coincide (femur {femur.tolist()}, tibia {tibia.tolist()})"
        )
    return generalized_direction(tibia, tibia - femur)


def spring_stiffness(g: np.ndarray, stiffness_N_per_mm: np.ndarray | float) -> np.ndarray:
    """``k g g^T`` for springs of generalized direction ``g`` (shape ``(..., 6)``)."""
    g = np.asarray(g, dtype=float)
    k = np.asarray(stiffness_N_per_mm, dtype=float)
    return k[..., None, None] * (g[..., :, None] * g[..., None, :])


def acl_stiffness(
    *, femur_attachment_mm: np.ndarray, tibia_attachment_mm: np.ndarray, stiffness_N_per_mm: float
) -> np.ndarray:
    """K_ACL (eq A5, A6) of one linear spring between the two attachment points.

    Examples
    --------
    >>> K = acl_stiffness(femur_attachment_mm=[-10, -6, 41], tibia_attachment_mm=[16, 11.5, 11],
    ...                   stiffness_N_per_mm=200.0)
    >>> round(float(K[0, 0]), 4)
    71.8289
    """
    g = graft_direction(femur_attachment_mm, tibia_attachment_mm)
    return spring_stiffness(g, stiffness_N_per_mm)


def contact_directions(contact_points_mm: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """Generalized directions ``(n_points, 6)`` of the contact springs; normals default to +z."""
    points = np.atleast_2d(np.asarray(contact_points_mm, dtype=float))
    if points.shape[-1] != 3:
        raise BadInputError(f"contact points must be (n, 3) in mm, got shape {points.shape}")
    if normals is None:
        normals = np.broadcast_to([0.0, 0.0, 1.0], points.shape)
    return generalized_direction(points, np.asarray(normals, dtype=float))


def layer_stiffness(
    *,
    contact_points_mm: np.ndarray,
    stiffness_N_per_mm: float,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """K_layer (eq A10): the sum of ``k g_i g_i^T`` over the contact points.

    Examples
    --------
    >>> K = layer_stiffness(contact_points_mm=[[0, 26, 11], [0, -26, 11]], stiffness_N_per_mm=25)
    >>> float(K[2, 2]), float(K[3, 3])
    (50.0, 33800.0)
    """
    g = contact_directions(contact_points_mm, normals)
    return spring_stiffness(g, stiffness_N_per_mm).sum(axis=0)
