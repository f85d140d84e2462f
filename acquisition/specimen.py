"""The simulated specimen: a knee whose incremental stiffness is K_knee + K_layer (+ K_ACL).

Frames, q and f are exactly those of ``recordings/README.md`` ("Frames, q and f"): for a series
with equilibrium pose ``T_eq`` (femoral frame), ``q = (u, theta)`` with
``T_eq^-1 @ T_femur_tibia = [[expm([theta]x), u], [0, 1]]`` and ``f`` the applied wrench at the
current tibial origin in the equilibrium frame's axes; the static response is
``f - f_baseline = K q``.

Arrays (first axis = time)
--------------------------
``q``: ``(n, 6)`` = (ux, uy, uz [mm], thx, thy, thz [rad]); ``w``/``f``: ``(n, 6)`` =
(fx, fy, fz [N], mx, my, mz [N mm]); ``K``: ``(6, 6)``, blocks [[N/mm, N/rad], [N mm/mm, N mm/rad]].

The knee is the one description of :mod:`kneerig.knee`; the element formulas are the shared
ones of :mod:`kneerig.elements`:
``K_ACL = k g g^T`` with ``g = (e, t x e)``, ``e`` the unit vector from the femoral to the
tibial attachment and ``t`` the tibial attachment; ``K_layer = sum_p k_c g g^T`` with
``g = (n, p x n)``, ``n = +z``.

Dynamics: a linear viscoelastic (creep) response. A step of the static target ``dq_s`` is
followed by ``q = q_s - sum_i z_i`` with ``z_i = a_i dq_s exp(-t / tau_i)``: a fraction
``1 - sum a_i`` is immediate, the rest creeps in with time constants of seconds.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kneerig import elements
from kneerig.conventions import to_deg
from kneerig.errors import BadFileError
from kneerig.jsonio import load_json_file
from kneerig.knee import Cartilage, Graft, Knee, knee_from_dict, paper_reference

SERIES_INTACT = "intact"
SERIES_ACL_CUT = "acl_cut"


def validate_stiffness(K: Any, name: str) -> np.ndarray:
    """A 6x6, finite, symmetric, positive-definite matrix, or :class:`StiffnessError`."""
    return elements.validate_stiffness(K, name=name)


def compute_k_acl(*, stiffness_N_per_mm: float, femur_attachment_mm: np.ndarray,
                  tibia_attachment_mm: np.ndarray) -> np.ndarray:
    """``K_ACL = k g g^T``, ``g = (e, t x e)`` (6x6)."""
    return Graft(femur_attachment_mm=femur_attachment_mm, tibia_attachment_mm=tibia_attachment_mm,
                 stiffness_N_per_mm=stiffness_N_per_mm).stiffness()


def compute_k_layer(*, stiffness_N_per_mm: float, contact_points_mm: np.ndarray) -> np.ndarray:
    """``K_layer = sum_p k_c g g^T``, ``g = (n, p x n)``, ``n = +z`` (6x6)."""
    return Cartilage(contact_points_mm=contact_points_mm, stiffness_N_per_mm=stiffness_N_per_mm).stiffness()


@dataclass(frozen=True, eq=False)
class SpecimenProperties:
    """A simulated specimen: a :class:`kneerig.knee.Knee` with an ACL, and its id.

    The knee (``K_knee``, graft, cartilage) is the one description shared with the reduction and
    the model, validated when built; the attributes below are read-only views of it.
    """

    knee: Knee
    specimen_id: str = "loch1992-right-knee"
    source: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.knee, Knee) or self.knee.graft is None:
            raise BadFileError(f"{self.source or 'specimen'}: a specimen needs a knee with an ACL ('acl')")

    # views used by the simulator (shapes (6, 6), (3,), (n, 3))
    @property
    def K_knee(self) -> np.ndarray:
        return self.knee.K_knee

    @property
    def acl_stiffness_N_per_mm(self) -> float:
        return self.knee.graft.stiffness_N_per_mm

    @property
    def acl_femur_attachment_mm(self) -> np.ndarray:
        return self.knee.graft.femur_attachment_mm

    @property
    def acl_tibia_attachment_mm(self) -> np.ndarray:
        return self.knee.graft.tibia_attachment_mm

    @property
    def cartilage_stiffness_N_per_mm(self) -> float:
        return self.knee.cartilage.stiffness_N_per_mm

    @property
    def contact_points_mm(self) -> np.ndarray:
        return self.knee.cartilage.contact_points_mm

    # ----------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, doc: Any, *, source: str) -> "SpecimenProperties":
        """From a JSON document with keys ``K_knee_rad``, ``acl``, ``cartilage`` (optional ``specimen_id``)."""
        knee = knee_from_dict(doc, source=source)
        default_id = os.path.splitext(os.path.basename(source))[0]
        return cls(knee=knee, specimen_id=str(doc.get("specimen_id", default_id)), source=source)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], *, what: str = "--specimen") -> "SpecimenProperties":
        """Read a specimen JSON file; :class:`BadFileError` / :class:`StiffnessError` on bad input."""
        doc = load_json_file(path, what=what)
        spec = cls.from_dict(doc, source=f"{what} {str(path)!r}")
        if "specimen_id" not in doc:
            object.__setattr__(spec, "specimen_id", os.path.splitext(os.path.basename(path))[0])
        return spec

    @classmethod
    def paper(cls) -> "SpecimenProperties":
        """The paper's knee (``kneerig/data/loch1992.json``, identical to the shared reference)."""
        return cls(knee=knee_from_dict(paper_reference(), source="loch1992.json"),
                   specimen_id="loch1992-right-knee", source="loch1992.json")

    # ----------------------------------------------------------------------------------------
    def k_acl(self) -> np.ndarray:
        return self.knee.graft.stiffness()

    def k_layer(self) -> np.ndarray:
        return self.knee.cartilage.stiffness()

    def stiffness(self, series: str) -> np.ndarray:
        """True joint stiffness of a series: ``K_knee + K_layer (+ K_ACL if intact)``."""
        if series == SERIES_INTACT:
            return self.knee.K_joint()
        if series == SERIES_ACL_CUT:
            return self.knee.K_without_graft()
        raise ValueError(f"unknown series {series!r}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "specimen_id": self.specimen_id,
            "K_knee_rad": self.K_knee.tolist(),
            "acl": self.knee.graft.to_json_dict(),
            "cartilage": {"stiffness_N_per_mm": self.cartilage_stiffness_N_per_mm,
                          "contact_points_tibia_mm": self.contact_points_mm.tolist()},
        }


@dataclass(frozen=True, slots=True)
class CreepModel:
    """Creep amplitudes ``a_i`` (fractions of a step) and time constants ``tau_i`` (s)."""

    amplitudes: tuple[float, ...] = (0.10, 0.05)
    time_constants_s: tuple[float, ...] = (0.8, 3.0)

    def __post_init__(self) -> None:
        if len(self.amplitudes) != len(self.time_constants_s):
            raise ValueError("creep needs one time constant per amplitude")
        if any(a < 0 for a in self.amplitudes) or sum(self.amplitudes) >= 1:
            raise ValueError("creep amplitudes must be >= 0 and sum below 1")
        if any(t <= 0 for t in self.time_constants_s):
            raise ValueError("creep time constants must be positive")


@dataclass
class ViscoelasticKnee:
    """State of the specimen during a session, in the current series' equilibrium frame.

    ``q_static`` is the static target (``(6,)``), ``z`` the creep states (``(n_modes, 6)``).
    ``nonlinearity`` beta: the static response is ``q_lin / (1 + beta * r)`` with ``r`` the norm
    of ``(u [mm], theta [deg])`` divided by 5 (a mild stiffening; 0 = linear).
    """

    creep: CreepModel
    nonlinearity: float = 0.0
    q_static: np.ndarray = field(default_factory=lambda: np.zeros(6))
    z: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.z = np.zeros((len(self.creep.amplitudes), 6))

    def static_response(self, K: np.ndarray, dw: np.ndarray, *, scale: float = 1.0) -> np.ndarray:
        """Static ``q`` for a wrench increment ``dw`` ``(6,)`` on stiffness ``K`` (times ``scale``)."""
        q = scale * np.linalg.solve(K, dw)
        if self.nonlinearity:
            r = math.sqrt(float(np.sum(q[:3] ** 2) + np.sum(to_deg(q[3:]) ** 2))) / 5.0
            q = q / (1.0 + self.nonlinearity * r)
        return q

    def set_target(self, q_target: np.ndarray) -> None:
        """Step the static target; the creep share of the step lags behind."""
        dq = np.asarray(q_target, dtype=float) - self.q_static
        self.z += np.outer(self.creep.amplitudes, dq)
        self.q_static = np.array(q_target, dtype=float)

    def reset_frame(self, q_now_in_new_frame: np.ndarray) -> None:
        """Re-express the state in a new equilibrium frame where the current pose is ``q_now``.

        The static target becomes 0 (the new equilibrium), as a step from ``q_now``: the
        immediate share ``1 - sum a_i`` of the step happens at once, the rest creeps in.
        """
        self.q_static = np.asarray(q_now_in_new_frame, dtype=float).copy()
        self.z[:] = 0.0
        self.set_target(np.zeros(6))

    def advance(self, n: int, dt_s: float) -> np.ndarray:
        """``q`` at the next ``n`` samples ``(n, 6)``; the state moves on by ``n * dt_s``."""
        k = np.arange(n, dtype=float) * dt_s
        q = np.broadcast_to(self.q_static, (n, 6)).copy()
        for i, tau in enumerate(self.creep.time_constants_s):
            if np.any(self.z[i]):
                q -= np.exp(-k / tau)[:, None] * self.z[i]
        decay = np.exp(-n * dt_s / np.asarray(self.creep.time_constants_s))
        self.z *= decay[:, None]
        return q


__all__ = [
    "SERIES_INTACT",
    "SERIES_ACL_CUT",
    "validate_stiffness",
    "compute_k_acl",
    "compute_k_layer",
    "SpecimenProperties",
    "CreepModel",
    "ViscoelasticKnee",
]
