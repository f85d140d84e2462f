"""Predictions of the linear model for a load increment: motion, graft force, contact forces.

The graft can only pull. With slack ``s`` (mm) its force is ``k * max(g.q - s, 0)``; the
equilibrium ``K0 q + g k max(g.q - s, 0) = f`` (``K0 = K_knee + K_layer``) is piecewise linear and
path independent, so it is solved exactly: if the graft-free solution ``q0 = K0^-1 f`` elongates
the graft by no more than ``s`` the graft stays slack, otherwise ``(K0 + k g g^T) q = f + k s g``.
Along the proportional load path ``lambda f`` the graft engages at ``lambda* = s / (g.q0)``.

Contact forces follow Table 1's sign: ``F_i = -k_c g_i.q`` (negative = more compression).

Arrays
------
``f``: generalized force, ``(6,)`` or ``(n_cases, 6)`` (N, N mm) at the tibial origin.
``q``: ``(n_cases, 6)`` (mm, rad). Contact forces: ``(n_cases, n_points)`` N.
Batched inputs broadcast over the leading ``n_cases`` axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kneerig import elements
from kneerig.conventions import DEG_PER_RAD, DOF_REPORT_NAMES, to_deg
from kneerig.errors import BadInputError, SingularDataError, StiffnessError
from knee_model.knee import Knee


MAX_LINEAR_MOTION_MM = 1000.0
"""Largest predicted translation (mm) reported: beyond, the load is too large for a linear model."""
MAX_LINEAR_ROTATION_RAD = math.pi
"""Largest predicted rotation (rad, 180 deg) reported."""


def generalized_force(
    *,
    force_N: np.ndarray = (0.0, 0.0, 0.0),
    moment_Nmm: np.ndarray = (0.0, 0.0, 0.0),
    point_mm: np.ndarray = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """eq 6: a force at a tibial point plus a moment -> ``(fx, fy, fz, mx, my, mz)`` at the origin.

    Examples
    --------
    >>> generalized_force(force_N=[55, 0, 0], point_mm=[0, 0, 11]).tolist()
    [55.0, 0.0, 0.0, 0.0, 605.0, 0.0]
    """
    F = np.asarray(force_N, dtype=float)
    M = np.asarray(moment_Nmm, dtype=float)
    P = np.asarray(point_mm, dtype=float)
    for name, v in (("force", F), ("moment", M), ("point", P)):
        if v.shape[-1:] != (3,) or not np.all(np.isfinite(v)):
            raise BadInputError(f"{name} must be 3 finite numbers, got {v.tolist()}")
    F, M, P = np.broadcast_arrays(F, M, P)
    with np.errstate(over="ignore", invalid="ignore"):
        f = np.concatenate([F, M + np.cross(P, F)], axis=-1)
    if not np.all(np.isfinite(f)):
        raise too_large("the moment of the force about the tibial origin (point x force) "
                        "overflows")
    return f


def too_large(what: str) -> BadInputError:
    """The error for a numeric overflow caused by the size of a load."""
    return BadInputError(f"load too large for a linear model: {what}")


@dataclass(frozen=True)
class Predictions:
    """Solutions for ``n_cases`` load increments (all arrays have the case axis first).

    ``engage_fraction``: for a slack graft, the fraction of the applied load at which the graft
    engages along the proportional path (``nan`` where it never engages; 0 where it is taut).
    """

    q: np.ndarray  # (n_cases, 6) mm, rad
    f: np.ndarray  # (n_cases, 6) N, N mm
    graft_force_N: np.ndarray  # (n_cases,)
    graft_elongation_mm: np.ndarray  # (n_cases,)  g.q
    graft_engaged: np.ndarray  # (n_cases,) bool
    engage_fraction: np.ndarray  # (n_cases,)
    contact_forces_N: np.ndarray  # (n_cases, n_points)
    slack_mm: np.ndarray  # (n_cases,)

    def __post_init__(self) -> None:
        n = self.q.shape[0]
        for name in ("f", "graft_force_N", "graft_elongation_mm", "graft_engaged",
                     "engage_fraction", "contact_forces_N", "slack_mm"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} cases, q has {n}")

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def __repr__(self) -> str:
        n = len(self)
        lines = [f"<Predictions: {n} case{'s' if n != 1 else ''} (q in mm and deg; forces in N)"]
        head = "  ".join(f"{name:>9}" for name in DOF_REPORT_NAMES)
        lines.append(f"      {head}  graft_force_N  contact_forces_N")
        for i in range(min(n, 10)):
            c = self.case(i)
            cells = "  ".join(f"{c[name]:9.4g}" for name in DOF_REPORT_NAMES)
            contacts = ", ".join(f"{x:.3g}" for x in c["contact_forces_N"])
            lines.append(f"  {i:>3} {cells}  {c['graft_force_N']:13.4g}  [{contacts}]")
        if n > 10:
            lines.append(f"  ... {n - 10} more (.case(i), .q in mm and rad)")
        return "\n".join(lines) + ">"

    def case(self, i: int) -> dict[str, Any]:
        """Case ``i`` as the report dict (mm, degrees, N) used by the CLI's JSON."""
        q = self.q[i]
        out: dict[str, Any] = {}
        for k, name in enumerate(DOF_REPORT_NAMES):
            out[name] = float(q[k] * (DEG_PER_RAD if k >= 3 else 1.0))
        out["graft_force_N"] = float(self.graft_force_N[i])
        out["contact_forces_N"] = [float(x) for x in self.contact_forces_N[i]]
        out["graft_elongation_mm"] = float(self.graft_elongation_mm[i])
        return out


def solve(
    *,
    K0: np.ndarray,
    f: np.ndarray,
    graft_direction: np.ndarray | None = None,
    graft_stiffness_N_per_mm: np.ndarray | float = 0.0,
    slack_mm: np.ndarray | float = 0.0,
    contact_directions: np.ndarray | None = None,
    cartilage_stiffness_N_per_mm: np.ndarray | float = 0.0,
) -> Predictions:
    """Batched exact solution of the unilateral-graft linear model.

    Parameters
    ----------
    K0 : (6, 6) or (n, 6, 6)
        Joint stiffness without the graft (K_knee + K_layer).
    f : (6,) or (n, 6)
        Load increments.
    graft_direction : (6,) or (n, 6), optional
        Generalized direction g of the graft; ``None`` for no graft.
    graft_stiffness_N_per_mm, slack_mm : scalar or (n,)
    contact_directions : (n_points, 6) or (n, n_points, 6), optional
    cartilage_stiffness_N_per_mm : scalar or (n,)
        Only used to report contact forces (K0 must already include the layer).
    """
    with np.errstate(all="ignore"):  # overflow is detected below and reported in one line
        return _solve_batch(K0=K0, f=f, graft_direction=graft_direction,
                            graft_stiffness_N_per_mm=graft_stiffness_N_per_mm, slack_mm=slack_mm,
                            contact_directions=contact_directions,
                            cartilage_stiffness_N_per_mm=cartilage_stiffness_N_per_mm)


def _solve_batch(*, K0, f, graft_direction, graft_stiffness_N_per_mm, slack_mm,
                 contact_directions, cartilage_stiffness_N_per_mm) -> Predictions:
    f = np.atleast_2d(np.asarray(f, dtype=float))
    if not np.all(np.isfinite(f)):
        raise too_large("the load is not finite")
    K0 = np.asarray(K0, dtype=float)
    K0b = K0 if K0.ndim == 3 else K0[None]
    n = max(f.shape[0], K0b.shape[0])
    if graft_direction is not None:
        n = max(n, np.atleast_2d(graft_direction).shape[0])
    k = np.broadcast_to(np.asarray(graft_stiffness_N_per_mm, dtype=float), (n,))
    s = np.broadcast_to(np.asarray(slack_mm, dtype=float), (n,))
    n = max(n, k.shape[0], s.shape[0])
    f = np.broadcast_to(f, (n, 6))
    K0b = np.broadcast_to(K0b, (n, 6, 6))

    q0 = _solve(K0b, f)
    if graft_direction is None:
        g = np.zeros((n, 6))
        k = np.zeros(n)
    else:
        g = np.broadcast_to(np.atleast_2d(np.asarray(graft_direction, dtype=float)), (n, 6))
    elong0 = np.einsum("ni,ni->n", g, q0)
    engaged = (k > 0) & (elong0 > s)
    q = q0.copy()
    if np.any(engaged):
        idx = np.flatnonzero(engaged)
        gi, ki, si = g[idx], k[idx], s[idx]
        K1 = K0b[idx] + elements.spring_stiffness(gi, ki)  # K_ACL of each engaged graft
        q[idx] = _solve(K1, f[idx] + (ki * si)[:, None] * gi)
    elong = np.einsum("ni,ni->n", g, q)
    graft_force = np.where(engaged, k * np.maximum(elong - s, 0.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(engaged, np.where(s > 0, s / elong0, 0.0), np.nan)

    if contact_directions is None:
        contact = np.zeros((n, 0))
    else:
        G = np.asarray(contact_directions, dtype=float)
        G = np.broadcast_to(G if G.ndim == 3 else G[None], (n, *G.shape[-2:]))
        kc = np.broadcast_to(np.asarray(cartilage_stiffness_N_per_mm, dtype=float), (n,))
        contact = -kc[:, None] * np.einsum("npi,ni->np", G, q)
    for name, value in (("motion", q), ("graft force", graft_force), ("graft elongation", elong),
                        ("contact forces", contact)):
        if not np.all(np.isfinite(value)):
            raise too_large(f"the {name} overflow(s) (largest |load| {np.max(np.abs(f)):.3g})")
    worst_mm = float(np.max(np.abs(q[:, :3]))) if n else 0.0
    worst_rad = float(np.max(np.abs(q[:, 3:]))) if n else 0.0
    if worst_mm > MAX_LINEAR_MOTION_MM or worst_rad > MAX_LINEAR_ROTATION_RAD:
        raise too_large(
            f"it moves the tibia {worst_mm:.3g} mm and {to_deg(worst_rad):.3g} deg; a linear "
            f"model holds for small motions (allowed up to {MAX_LINEAR_MOTION_MM:g} mm and "
            f"{to_deg(MAX_LINEAR_ROTATION_RAD):g} deg)")
    return Predictions(
        q=q,
        f=np.array(f),
        graft_force_N=graft_force,
        graft_elongation_mm=elong,
        graft_engaged=engaged,
        engage_fraction=frac,
        contact_forces_N=contact,
        slack_mm=np.array(s),
    )


def _solve(K: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``K q = f`` batched; overflow is told apart from a singular ``K`` (one line each)."""
    with np.errstate(all="ignore"):
        if not np.all(np.isfinite(K)):
            raise StiffnessError("stiffness too large for a linear model: the joint stiffness "
                                 "matrix overflows")
        try:
            q = np.linalg.solve(K, f[..., None])[..., 0]
        except np.linalg.LinAlgError:
            raise SingularDataError("the joint stiffness matrix is singular for this case") from None
        if np.all(np.isfinite(q)):
            return q
        # a finite solution for the unit load means the load's size overflowed, not K
        scale = np.max(np.abs(f), axis=-1, keepdims=True)
        unit = np.linalg.solve(K, np.where(scale > 0, f / np.where(scale > 0, scale, 1), 0)[..., None])
        if np.all(np.isfinite(unit)):
            raise too_large(f"the motion K^-1 f overflows (largest |load| {np.max(scale):.3g}; "
                            "a linear model holds for small motions)")
    raise SingularDataError("the joint stiffness matrix is singular or ill-conditioned")


def predict(knee: Knee, f: np.ndarray, *, slack_mm: float | None = None,
            K0: np.ndarray | None = None) -> Predictions:
    """Solve ``knee`` for load increment(s) ``f`` ((6,) or (n, 6)); ``slack_mm`` overrides the graft's.

    ``K0`` (6, 6) or (n, 6, 6) replaces ``knee.K_without_graft()`` (e.g. draws of K_knee plus
    the cartilage layer, :mod:`knee_model.draws`); the graft and the contacts stay the knee's.
    """
    f = _load_increments(f)
    graft = knee.graft
    if K0 is None:
        with np.errstate(all="ignore"):  # an overflowing stiffness is reported by solve
            K0 = knee.K_without_graft()
    return solve(
        K0=K0,
        f=f,
        graft_direction=None if graft is None else graft.direction,
        graft_stiffness_N_per_mm=0.0 if graft is None else graft.stiffness_N_per_mm,
        slack_mm=(graft.slack_mm if graft is not None else 0.0) if slack_mm is None else slack_mm,
        contact_directions=knee.cartilage.directions,
        cartilage_stiffness_N_per_mm=knee.cartilage.stiffness_N_per_mm,
    )


def _load_increments(f: Any) -> np.ndarray:
    """``f`` as a float array of shape ``(6,)`` or ``(n, 6)``; anything else refused in one line."""
    try:
        arr = np.asarray(f, dtype=float)
    except (TypeError, ValueError):
        raise BadInputError(f"f must be 6 numbers (fx, fy, fz N; mx, my, mz N mm) or rows of 6, "
                            f"got {f!r}") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != 6 or arr.size == 0:
        raise BadInputError(f"f must have shape (6,) or (n, 6) (fx, fy, fz N; mx, my, mz N mm), "
                            f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise BadInputError("f must be finite")
    return arr


def slack_for_engagement(knee: Knee, f: np.ndarray, *, engage_fraction: float) -> float:
    """The graft slack (mm) at which the graft engages at ``engage_fraction`` of load ``f``.

    The graft-free elongation under the load is ``g . K0^-1 f``; the slack is that times the
    fraction. Raises :class:`BadInputError` if the load does not elongate the graft.
    """
    if knee.graft is None:
        raise BadInputError("the knee has no graft to engage")
    if not (0.0 <= engage_fraction):
        raise BadInputError(f"engagement load must be >= 0, got fraction {engage_fraction}")
    with np.errstate(all="ignore"):
        K0 = knee.K_without_graft()
    q0 = _solve(K0[None], np.atleast_2d(np.asarray(f, dtype=float))[:1])[0]
    with np.errstate(all="ignore"):
        elong = float(knee.graft.direction @ q0)
    if not math.isfinite(elong):
        raise too_large("the graft elongation overflows")
    if elong <= 0:
        raise BadInputError("this load shortens the graft: it never engages; give --graft-slack-mm")
    return engage_fraction * elong
