"""Devices: the interfaces a real rig implements, and their simulated versions.

Interfaces (``typing.Protocol``) — a DAQ driver replaces the simulation by implementing them:

- :class:`Rig`: synchronous acquisition of the 6 potentiometer and 6 bridge voltages, plus the
  protocol's physical actions (apply/remove a load, cut the ACL). On a real rig the actions
  prompt the operator and return when done.

Arrays (first axis = sample)
----------------------------
``pot_volts``: ``(n, 6)`` V, joints 1..6; ``bridge_volts``: ``(n, 6)`` V;
``w_lc``: load-cell wrench ``(n, 6)`` (N, N mm) in load-cell axes about its origin;
``f``: applied wrench ``(n, 6)`` at the current tibial origin, equilibrium-frame axes.

Loading fixture (the paper's): a ring of 95 mm diameter around the tibial cylinder at the level
of the tibial origin and a 420 mm rod along the tibia (-z). fx, fy act on the ring, fz along
the rod, mz is a tangential couple on the ring, mx and my are couples across the rod's length.
:func:`compute_applied_wrench` builds each load from its point forces, so a misaligned point or
direction yields the off-axis components the load cell then measures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from acquisition.isl import ADC
from kneerig.conventions import to_rad
from kneerig.errors import BadInputError

RING_RADIUS_MM = 47.5
ROD_LENGTH_MM = 420.0


# the sample streams' column names of every rig kneerig simulates
POT_CHANNEL_NAMES = tuple(f"pot_{j + 1}" for j in range(6))
BRIDGE_CHANNEL_NAMES = tuple(f"bridge_{j + 1}" for j in range(6))


@runtime_checkable
class Rig(Protocol):
    """What the engine needs from a rig (simulated or real)."""

    pot_channel_names: tuple[str, ...]
    bridge_channel_names: tuple[str, ...]

    def acquire(self, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
        """The next ``n_samples`` synchronous samples: ``(pot_volts (n, 6), bridge_volts (n, 6))``."""
        ...

    def begin_series(self, series: str) -> None:
        """A series starts (the preload is on; the rig settles to its equilibrium)."""
        ...

    def apply_load(self, load_index: int, repeat: int, nominal_wrench: np.ndarray) -> None:
        """Apply one load (between two samples)."""
        ...

    def remove_load(self) -> None:
        """Remove the incremental load (the preload stays)."""
        ...

    def cut_acl(self) -> None:
        """Cut the ACL."""
        ...


# --------------------------------------------------------------------------------------------
# loading fixture
# --------------------------------------------------------------------------------------------
def nominal_point_forces(load_index: int, magnitude: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Point forces ``[(point_mm (3,), force_N (3,)), ...]`` in tibial axes producing the nominal load.

    ``magnitude`` is N for forces (indices 0-2) and N mm for moments (3-5).
    """
    r, L = RING_RADIUS_MM, ROD_LENGTH_MM
    x, y, z = np.eye(3)
    m = float(magnitude)
    if load_index == 0:
        return [(r * x, m * x)]
    if load_index == 1:
        return [(r * y, m * y)]
    if load_index == 2:
        return [(-L * z, m * z)]
    if load_index == 3:  # couple across the rod: +F y at the rod's end, -F y at its top
        F = m / L
        return [(-L * z, F * y), (np.zeros(3), -F * y)]
    if load_index == 4:
        F = m / L
        return [(-L * z, -F * x), (np.zeros(3), F * x)]
    if load_index == 5:  # tangential couple on the ring
        F = m / (2 * r)
        return [(r * x, F * y), (-r * x, -F * y)]
    raise BadInputError(f"load index must be 0..5, got {load_index}")


def compute_applied_wrench(points: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Wrench ``(6,)`` at the tibial origin of point forces: ``(sum f, sum p x f)``."""
    w = np.zeros(6)
    for p, f in points:
        w[:3] += f
        w[3:] += np.cross(p, f)
    return w


@dataclass(frozen=True, slots=True)
class Misalignment:
    """Scatter of each applied point force: direction (rad rms per axis), point (mm rms), magnitude (fraction rms)."""

    direction_rad: float = to_rad(1.5)
    point_mm: float = 1.0
    magnitude: float = 0.002

    def perturb(self, points: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator
                ) -> list[tuple[np.ndarray, np.ndarray]]:
        from kneerig.jcs import rotation_from_rotvec  # the one rotation vector -> matrix

        out = []
        for p, f in points:
            rot = rotation_from_rotvec(rng.normal(0.0, self.direction_rad, 3))
            scale = 1.0 + rng.normal(0.0, self.magnitude)
            out.append((p + rng.normal(0.0, self.point_mm, 3), scale * (rot @ f)))
        return out


# --------------------------------------------------------------------------------------------
# load cell
# --------------------------------------------------------------------------------------------
def default_loadcell_matrix() -> np.ndarray:
    """6x6 V -> (N, N mm): 50 N/V forces, 2500 N mm/V moments (+-10 V = +-500 N, +-25 N m), ~2% cross-talk.

    Fixed numbers (a deterministic generator seeded 1992), as a manufacturer's sheet would give.
    """
    rng = np.random.default_rng(1992)
    gains = np.array([50.0, 50.0, 50.0, 2500.0, 2500.0, 2500.0])
    cross = np.eye(6) + rng.normal(0.0, 0.02, (6, 6)) * (1 - np.eye(6))
    return np.round(np.diag(gains) @ cross, 6)


def default_T_tibia_loadcell() -> np.ndarray:
    """Load-cell pose in the tibial frame: 60 mm below the tibial origin on the rod, turned 30 deg about z."""
    from kneerig.jcs import rotation_from_rotvec

    T = np.eye(4)
    T[:3, :3] = rotation_from_rotvec(np.array([0.0, 0.0, to_rad(30.0)]))
    T[:3, 3] = [0.0, 0.0, -60.0]
    return T


def default_bridge_adc(*, ideal: bool = False) -> ADC:
    """16-bit ADC over +-10 V, 0.5 mV rms noise on the amplified bridge signals."""
    return ADC(bits=16, v_min=-10.0, v_max=10.0, noise_V=0.0 if ideal else 0.5e-3)


def _rotate_transposed(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R^T v`` per sample, ``R (n, 3, 3)``, ``v (n, 3)`` (elementwise, no stacked matmul)."""
    return R[:, 0, :] * v[:, 0:1] + R[:, 1, :] * v[:, 1:2] + R[:, 2, :] * v[:, 2:3]


@dataclass(frozen=True, eq=False)
class LoadCellModel:
    """Six-axis load cell: ``w_lc = matrix_wrench_per_V @ (V - zero_V)``."""

    matrix_wrench_per_V: np.ndarray
    zero_V: np.ndarray
    T_tibia_loadcell: np.ndarray
    channel_names: tuple[str, ...] = tuple(f"bridge_{j + 1}" for j in range(6))

    def __post_init__(self) -> None:
        C = np.array(self.matrix_wrench_per_V, dtype=float)
        if C.shape != (6, 6) or not np.all(np.isfinite(C)):
            raise BadInputError("load-cell matrix must be 6x6 and finite")
        if abs(np.linalg.det(C)) == 0 or np.linalg.cond(C) > 1e12:
            raise BadInputError("load-cell matrix is singular")
        z = np.array(self.zero_V, dtype=float).reshape(-1)
        if z.shape != (6,) or not np.all(np.isfinite(z)):
            raise BadInputError("load-cell zero_V must be 6 finite numbers")
        T = np.array(self.T_tibia_loadcell, dtype=float)
        if T.shape != (4, 4):
            raise BadInputError("T_tibia_loadcell must be 4x4")
        object.__setattr__(self, "matrix_wrench_per_V", C)
        object.__setattr__(self, "zero_V", z)
        object.__setattr__(self, "T_tibia_loadcell", T)

    @classmethod
    def default(cls) -> "LoadCellModel":
        return cls(matrix_wrench_per_V=default_loadcell_matrix(),
                   zero_V=np.array([0.021, -0.013, 0.034, -0.008, 0.017, -0.026]),
                   T_tibia_loadcell=default_T_tibia_loadcell())

    @classmethod
    def from_calibration(cls, lc: dict[str, Any]) -> "LoadCellModel":
        try:
            return cls(matrix_wrench_per_V=lc["matrix_wrench_per_V"], zero_V=lc["zero_V"],
                       T_tibia_loadcell=lc["T_tibia_loadcell"],
                       channel_names=tuple(lc.get("channel_names", cls.channel_names)))
        except (KeyError, TypeError) as error:
            raise BadInputError(f"load-cell calibration is malformed: {error}") from None

    def to_calibration(self) -> dict[str, Any]:
        return {
            "channel_names": list(self.channel_names),
            "matrix_wrench_per_V": self.matrix_wrench_per_V.tolist(),
            "zero_V": self.zero_V.tolist(),
            "T_tibia_loadcell": self.T_tibia_loadcell.tolist(),
        }

    def wrench_from_volts(self, volts: np.ndarray) -> np.ndarray:
        """``(n, 6)`` V -> ``w_lc (n, 6)``."""
        return (np.asarray(volts, dtype=float) - self.zero_V) @ self.matrix_wrench_per_V.T

    def volts_from_wrench(self, w_lc: np.ndarray) -> np.ndarray:
        """Ideal bridge voltages for ``w_lc (n, 6)``."""
        return self.zero_V + np.linalg.solve(self.matrix_wrench_per_V, np.asarray(w_lc).T).T

    def loadcell_wrench_from_tibial(self, R_eq_tibia: np.ndarray, f: np.ndarray) -> np.ndarray:
        """``f`` ``(n, 6)`` at the tibial origin in equilibrium axes -> ``w_lc`` ``(n, 6)``.

        ``R_eq_tibia`` ``(n, 3, 3)`` is the tibia's rotation in the equilibrium frame.
        """
        force_t = _rotate_transposed(R_eq_tibia, f[:, :3])  # R^T f: tibial axes
        moment_t = _rotate_transposed(R_eq_tibia, f[:, 3:])
        R_tl = self.T_tibia_loadcell[:3, :3]
        p_tl = self.T_tibia_loadcell[:3, 3]
        # about the load-cell origin: m' = m - p x f (tibial axes), then into load-cell axes
        moment_lc_t = moment_t - np.cross(p_tl, force_t)
        out = np.empty_like(f)
        out[:, :3] = force_t @ R_tl
        out[:, 3:] = moment_lc_t @ R_tl
        return out


__all__ = [
    "Rig",
    "RING_RADIUS_MM",
    "ROD_LENGTH_MM",
    "nominal_point_forces",
    "compute_applied_wrench",
    "Misalignment",
    "LoadCellModel",
    "default_loadcell_matrix",
    "default_T_tibia_loadcell",
    "default_bridge_adc",
]
