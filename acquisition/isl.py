"""The instrumented spatial linkage (ISL): a 6R serial linkage with one potentiometer per joint.

Kinematics (standard Denavit-Hartenberg, as in ``recordings/README.md``)
------------------------------------------------------------------------
Link ``j`` (1..6, femur side to tibia side)::

    A_j = Rz(theta_j + theta_offset_j) Tz(d_j) Tx(a_j) Rx(alpha_j)
    T_femur_tibia = T_femur_base @ A_1 ... A_6 @ T_flange_tibia      (4x4, mm)

Arrays (first axis = time / sample)
-----------------------------------
``theta``: joint variables, shape ``(n, 6)``, rad (the DH variable *before* the offset is added).
``volts``: potentiometer voltages, shape ``(n, 6)``, V.
``T``: pose of the tibial frame in the femoral frame, shape ``(n, 4, 4)``, mm.
``J``: geometric Jacobian at the tibial origin in femoral axes, shape ``(n, 6, 6)``:
rows (v_x, v_y, v_z [mm/rad], w_x, w_y, w_z [rad/rad]), columns joints 1..6.

Kinematics (the only implementation in kneerig)
-----------------------------------------------
:func:`forward_kinematics` ``(geometry, theta (n, 6)) -> T (n, 4, 4)``;
:func:`forward_kinematics_columns` ``-> X, Y, Z, P`` each ``(3, n)`` (the same numbers in the
layout they are computed in: each frame is carried as three column arrays and every joint
costs a dozen vector operations, no per-sample loop and no stacked 4x4 product);
:func:`joint_positions` ``-> points (n, 8, 3)`` (base, frames 1..6, tibial origin);
:func:`jacobian` ``-> J (n, 6, 6)``;
:func:`inverse_kinematics` ``(geometry, T (n, 4, 4), *, guess (6,) or (n, 6)) -> theta (n, 6)``
(batched Newton, raises if a pose is not reached), :func:`reach` (the same with a per-pose
outcome) and :func:`inverse_kinematics_smooth` (for smooth time series).

Default ISL and resolution
--------------------------
:func:`default_isl` is a linkage with links of 100-250 mm whose posture at the equilibrium has
a Jacobian condition number of about 2.9 (rotation rows scaled by 150 mm;
:func:`condition_number`). The potentiometers are single-turn, 340 deg electrical travel on a
10 V excitation (gain 10 V / 340 deg = 1.685 V/rad, 5 V at theta = 0, a small quadratic term of
the wiper nonlinearity), read by a 12-bit ADC over 0-10 V (LSB 10 V / 4096 = 2.44 mV = 1.45 mrad = 0.083 deg)
with 0.6 LSB rms noise. :func:`compute_resolution` gives the worst-case pose error when every
joint is off by half an LSB: about 0.5 mm in translation (the paper's 0.5 mm) and 0.2 deg in
rotation (rotation is finer than the paper's 0.5 deg: a linkage of 100-250 mm links turns a
joint angle into a much larger lever-arm displacement, so the translation limit binds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kneerig.conventions import to_deg, to_rad
from kneerig.errors import BadInputError, SingularDataError

N_JOINTS = 6
ROTATION_SCALE_MM = 150.0
"""Characteristic length (mm) that scales the Jacobian's rotation rows for its condition number."""
IK_TOL_MM = 1e-11
IK_TOL_RAD = 1e-13
IK_MAX_ITER = 30
"""Inverse kinematics' default tolerances (position mm, rotation rad) and Newton steps at most."""


# --------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------
_EYE3 = np.eye(3)
_ORTHONORMAL_TOL = 1e-9 + 1e-05 * np.abs(_EYE3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_LAST_ROW_TOL = 1e-08 + 1e-05 * np.abs(_LAST_ROW)


def _check_rigid(T: Any, name: str) -> np.ndarray:
    arr = np.array(T, dtype=float)
    if arr.shape != (4, 4):
        raise BadInputError(f"{name} must be 4x4, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise BadInputError(f"{name} has non-finite entries")
    R = arr[:3, :3]
    # np.allclose(R @ R.T, I, atol=1e-9) and np.allclose(arr[3], [0, 0, 0, 1]) spelled out: the
    # same test (|x - y| <= atol + rtol |y|, numpy's rtol 1e-5; y is finite, so isclose's other
    # terms change nothing; a NaN compares False without a warning, as in isclose) at a fraction
    # of allclose's cost (a geometry is built per residual evaluation of the ISL calibration fit)
    if not bool((np.abs(R @ R.T - _EYE3) <= _ORTHONORMAL_TOL).all()) or np.linalg.det(R) < 0:
        raise BadInputError(f"{name} rotation part is not a proper rotation")
    if not bool((np.abs(arr[3] - _LAST_ROW) <= _LAST_ROW_TOL).all()):
        raise BadInputError(f"{name} last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class DHLink:
    """One standard DH link: ``Rz(theta + theta_offset_rad) Tz(d_mm) Tx(a_mm) Rx(alpha_rad)``."""

    a_mm: float
    alpha_rad: float
    d_mm: float
    theta_offset_rad: float = 0.0

    def __post_init__(self) -> None:
        for key in ("a_mm", "alpha_rad", "d_mm", "theta_offset_rad"):
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise BadInputError(f"DH parameter {key} must be a finite number, got {value!r}")
            object.__setattr__(self, key, float(value))

    def to_calibration(self) -> dict[str, float]:
        """The calibration-record layout (``recordings/README.md``)."""
        return {
            "a_mm": self.a_mm,
            "alpha_rad": self.alpha_rad,
            "d_mm": self.d_mm,
            "theta_offset_rad": self.theta_offset_rad,
        }


@dataclass(frozen=True, eq=False)
class ISLGeometry:
    """The linkage: six DH links plus the base (femur side) and tool (tibia side) transforms.

    Parameters
    ----------
    links
        Six :class:`DHLink`, joint 1 (femur side) first.
    T_femur_base
        Pose of the DH base frame in the femoral frame, 4x4, mm.
    T_flange_tibia
        Pose of the tibial frame in the last DH frame (the flange), 4x4, mm.
    """

    links: tuple[DHLink, ...]
    T_femur_base: np.ndarray
    T_flange_tibia: np.ndarray
    _consts: dict[str, Any] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        links = tuple(self.links)
        if len(links) != N_JOINTS or not all(isinstance(x, DHLink) for x in links):
            raise BadInputError(f"an ISL needs {N_JOINTS} DH links, got {len(links)}")
        object.__setattr__(self, "links", links)
        object.__setattr__(self, "T_femur_base", _check_rigid(self.T_femur_base, "T_femur_base"))
        object.__setattr__(
            self, "T_flange_tibia", _check_rigid(self.T_flange_tibia, "T_flange_tibia")
        )
        consts = {
            "a": np.array([x.a_mm for x in links]),
            "d": np.array([x.d_mm for x in links]),
            "ca": np.cos([x.alpha_rad for x in links]),
            "sa": np.sin([x.alpha_rad for x in links]),
            "off": np.array([x.theta_offset_rad for x in links]),
        }
        # the same numbers as scalars, unpacked once here rather than indexed out of the
        # arrays per joint and per call (_chain runs on a few samples at a time in Newton)
        consts["joints"] = tuple(zip(consts["a"], consts["d"], consts["ca"], consts["sa"]))
        consts["flange"] = tuple(self.T_flange_tibia[:3].T.ravel())  # F[0, 0], F[1, 0], F[2, 0], F[0, 1], ...
        object.__setattr__(self, "_consts", consts)

    @classmethod
    def from_calibration(cls, isl: dict[str, Any]) -> "ISLGeometry":
        """Build from the ``calibration["isl"]`` dict; :class:`BadInputError` if malformed."""
        try:
            links = tuple(DHLink(**{k: row[k] for k in ("a_mm", "alpha_rad", "d_mm", "theta_offset_rad")})
                          for row in isl["dh"])
            return cls(links=links, T_femur_base=isl["T_femur_base"],
                       T_flange_tibia=isl["T_flange_tibia"])
        except (KeyError, TypeError) as error:
            raise BadInputError(f"ISL calibration is malformed: missing or bad {error}") from None

    def to_calibration(self) -> dict[str, Any]:
        """The geometry part of ``calibration["isl"]`` (``dh``, ``T_femur_base``, ``T_flange_tibia``)."""
        return {
            "dh": [x.to_calibration() for x in self.links],
            "T_femur_base": self.T_femur_base.tolist(),
            "T_flange_tibia": self.T_flange_tibia.tolist(),
        }


@dataclass(frozen=True, eq=False)
class Potentiometers:
    """The six joint potentiometers: ``V = offset_V + gain_V_per_rad*theta + quadratic_V_per_rad2*theta**2``.

    Arrays have shape ``(6,)``. ``theta_range_rad`` is the electrical travel (symmetric about 0);
    the model must be monotonic over it (checked), so the inverse is unique.
    """

    offset_V: np.ndarray
    gain_V_per_rad: np.ndarray
    quadratic_V_per_rad2: np.ndarray
    theta_range_rad: float = to_rad(170.0)

    def __post_init__(self) -> None:
        for key in ("offset_V", "gain_V_per_rad", "quadratic_V_per_rad2"):
            arr = np.array(getattr(self, key), dtype=float).reshape(-1)
            if arr.shape != (N_JOINTS,) or not np.isfinite(arr).all():
                raise BadInputError(f"potentiometer {key} must be {N_JOINTS} finite numbers")
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)
        g, c = self.gain_V_per_rad, self.quadratic_V_per_rad2
        if (g <= 0).any():
            raise BadInputError(f"potentiometer gains must be positive, got {g.tolist()}")
        # dV/dtheta = g + 2 c theta > 0 over |theta| <= range
        if (g - 2 * np.abs(c) * self.theta_range_rad <= 0).any():
            raise BadInputError("potentiometer quadratic term makes V(theta) non-monotonic")

    @classmethod
    def from_calibration(cls, rows: list[dict[str, float]]) -> "Potentiometers":
        """Build from ``calibration["isl"]["potentiometers"]`` (a list of six dicts)."""
        try:
            return cls(
                offset_V=[r["offset_V"] for r in rows],
                gain_V_per_rad=[r["gain_V_per_rad"] for r in rows],
                quadratic_V_per_rad2=[r["quadratic_V_per_rad2"] for r in rows],
            )
        except (KeyError, TypeError) as error:
            raise BadInputError(f"potentiometer calibration is malformed: {error}") from None

    def to_calibration(self) -> list[dict[str, float]]:
        """``calibration["isl"]["potentiometers"]``."""
        return [
            {"offset_V": float(o), "gain_V_per_rad": float(g), "quadratic_V_per_rad2": float(c)}
            for o, g, c in zip(self.offset_V, self.gain_V_per_rad, self.quadratic_V_per_rad2)
        ]

    def volts_from_theta(self, theta: np.ndarray) -> np.ndarray:
        """Ideal voltages, ``theta`` shape ``(n, 6)`` rad -> ``(n, 6)`` V."""
        theta = np.asarray(theta, dtype=float)
        return self.offset_V + theta * (self.gain_V_per_rad + self.quadratic_V_per_rad2 * theta)

    def theta_from_volts(self, volts: np.ndarray) -> np.ndarray:
        """Exact inverse of :meth:`volts_from_theta` (the monotonic root), ``(n, 6)`` V -> rad.

        Uses the cancellation-free root ``theta = 2 dV / (g + sqrt(g**2 + 4 c dV))`` (valid for
        ``c = 0`` too). Voltages outside the model's range give NaN.
        """
        dv = np.asarray(volts, dtype=float) - self.offset_V
        g, c = self.gain_V_per_rad, self.quadratic_V_per_rad2
        disc = g * g + 4.0 * c * dv
        with np.errstate(invalid="ignore"):
            return 2.0 * dv / (g + np.sqrt(disc))


@dataclass(frozen=True, eq=False)
class ISLCalibration:
    """Everything that turns potentiometer voltages into the tibial pose (``calibration["isl"]``)."""

    geometry: ISLGeometry
    potentiometers: Potentiometers
    channel_names: tuple[str, ...] = tuple(f"pot_{j + 1}" for j in range(N_JOINTS))

    def __post_init__(self) -> None:
        names = tuple(str(x) for x in self.channel_names)
        if len(names) != N_JOINTS:
            raise BadInputError(f"ISL needs {N_JOINTS} channel names, got {len(names)}")
        object.__setattr__(self, "channel_names", names)

    @classmethod
    def from_calibration(cls, isl: dict[str, Any]) -> "ISLCalibration":
        """Build from ``calibration["isl"]`` of a recording (``recordings/README.md``)."""
        if not isinstance(isl, dict):
            raise BadInputError("calibration 'isl' must be a JSON object")
        if "potentiometers" not in isl:
            raise BadInputError("ISL calibration is malformed: missing 'potentiometers'")
        return cls(
            geometry=ISLGeometry.from_calibration(isl),
            potentiometers=Potentiometers.from_calibration(isl["potentiometers"]),
            channel_names=tuple(isl.get("channel_names", cls.channel_names)),
        )

    def to_calibration(self) -> dict[str, Any]:
        """``calibration["isl"]`` as written into a recording."""
        return {
            "channel_names": list(self.channel_names),
            **self.geometry.to_calibration(),
            "potentiometers": self.potentiometers.to_calibration(),
        }

    def pose_from_volts(self, volts: np.ndarray) -> np.ndarray:
        """Potentiometer voltages ``(n, 6)`` -> tibial pose in the femoral frame ``T (n, 4, 4)`` (mm)."""
        return forward_kinematics(self.geometry, self.potentiometers.theta_from_volts(volts))


@dataclass(frozen=True, slots=True)
class ADC:
    """An ADC channel model: ``bits`` over ``[v_min, v_max]`` V, Gaussian input noise ``noise_V`` rms."""

    bits: int
    v_min: float
    v_max: float
    noise_V: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= int(self.bits) <= 32:
            raise BadInputError(f"ADC bits must be 1..32, got {self.bits}")
        if not (math.isfinite(self.v_min) and math.isfinite(self.v_max) and self.v_max > self.v_min):
            raise BadInputError(f"ADC range must satisfy v_min < v_max, got [{self.v_min}, {self.v_max}]")
        if not (math.isfinite(self.noise_V) and self.noise_V >= 0):
            raise BadInputError(f"ADC noise must be >= 0, got {self.noise_V}")

    @property
    def lsb_V(self) -> float:
        """One code step, V: ``(v_max - v_min) / 2**bits`` (codes 0 .. 2**bits - 1)."""
        return (self.v_max - self.v_min) / 2 ** int(self.bits)

    def sample(self, volts: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Add noise (if ``rng``), quantize to codes and return the voltages the codes stand for."""
        v = np.asarray(volts, dtype=float)
        if rng is not None and self.noise_V > 0:
            v = v + rng.normal(0.0, self.noise_V, size=v.shape)
        codes = np.clip(np.rint((v - self.v_min) / self.lsb_V), 0, 2 ** int(self.bits) - 1)
        return self.v_min + codes * self.lsb_V

    def to_dict(self) -> dict[str, float]:
        return {"bits": int(self.bits), "v_min": self.v_min, "v_max": self.v_max,
                "noise_V": self.noise_V, "lsb_V": self.lsb_V}


# --------------------------------------------------------------------------------------------
# kinematics
# --------------------------------------------------------------------------------------------
def _chain(geometry: ISLGeometry, theta: np.ndarray, want_jacobian: bool):
    """Elementwise FK: tibial frame columns X, Y, Z, origin P, flange origin, and (if
    ``want_jacobian``) the joint axes and the origins of frames 0..5, all (3, n)."""
    theta = np.asarray(theta, dtype=float)
    if theta.ndim != 2 or theta.shape[1] != N_JOINTS:
        raise BadInputError(f"theta must have shape (n, {N_JOINTS}), got {theta.shape}")
    k = geometry._consts
    ang = (theta + k["off"]).T  # (6, n)
    # cos and sin of each joint repeated over the three coordinates, (6, 3, n): the products
    # below are then same-shape ones (numpy's fast path; a (3, n) x (n,) broadcast costs about
    # twice as much at the few samples Newton works on), the same numbers
    cs = np.empty((2, N_JOINTS, 3, ang.shape[1]))
    cs[0] = np.cos(ang)[:, None, :]
    cs[1] = np.sin(ang)[:, None, :]
    cth, sth = cs
    B = geometry.T_femur_base
    # frame columns X, Y, Z and origin P: the constant base frame's, (3, 1), which the first
    # joint's products broadcast to (3, n) (the same products as on (3, n) copies); the first
    # axis and origin in ``axes``/``origins`` stay (3, 1)
    X, Y, Z, P = B[:3, 0:1], B[:3, 1:2], B[:3, 2:3], B[:3, 3:4]
    axes, origins = [], []
    for j, (a, d, ca, sa) in enumerate(k["joints"]):
        if want_jacobian:
            axes.append(Z)
            origins.append(P)
        c, s = cth[j], sth[j]
        Xn = X * c + Y * s  # Rz
        Yn = Y * c - X * s
        P = P + Xn * a + Z * d  # Tz(d) Tx(a)
        Yr = Yn * ca + Z * sa  # Rx(alpha)
        Z = Z * ca - Yn * sa
        X, Y = Xn, Yr
    f00, f10, f20, f01, f11, f21, f02, f12, f22, f03, f13, f23 = k["flange"]  # T_flange_tibia[i, j]
    Xt = X * f00 + Y * f10 + Z * f20
    Yt = X * f01 + Y * f11 + Z * f21
    Zt = X * f02 + Y * f12 + Z * f22
    Pt = P + X * f03 + Y * f13 + Z * f23
    return Xt, Yt, Zt, Pt, P, axes, origins


def forward_kinematics_columns(
    geometry: ISLGeometry, theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Forward kinematics in the layout it is computed in: four ``(3, n)`` arrays.

    Parameters
    ----------
    geometry : ISLGeometry
    theta : ndarray, shape (n, 6)
        Joint variables, rad.

    Returns
    -------
    X, Y, Z : ndarray, shape (3, n)
        The tibial frame's axes in the femoral frame (the columns of ``R``).
    P : ndarray, shape (3, n)
        The tibial origin in the femoral frame, mm.
    """
    X, Y, Z, P, _, _, _ = _chain(geometry, theta, want_jacobian=False)
    return X, Y, Z, P


def forward_kinematics(geometry: ISLGeometry, theta: np.ndarray) -> np.ndarray:
    """Tibial pose in the femoral frame, ``T_femur_base @ A_1 ... A_6 @ T_flange_tibia``.

    Parameters
    ----------
    geometry : ISLGeometry
    theta : ndarray, shape (n, 6)
        Joint variables, rad.

    Returns
    -------
    T : ndarray, shape (n, 4, 4)
        Rotation ``T[:, :3, :3]``, tibial origin ``T[:, :3, 3]`` (mm).
    """
    return _pose_from_columns(*forward_kinematics_columns(geometry, theta))


def _pose_from_columns(X: np.ndarray, Y: np.ndarray, Z: np.ndarray, P: np.ndarray) -> np.ndarray:
    n = P.shape[1]
    T = np.empty((n, 4, 4))
    T[:, :3, 0] = X.T
    T[:, :3, 1] = Y.T
    T[:, :3, 2] = Z.T
    T[:, :3, 3] = P.T
    T[:, 3, :3] = 0.0
    T[:, 3, 3] = 1.0
    return T


def joint_positions(geometry: ISLGeometry, theta: np.ndarray) -> np.ndarray:
    """The linkage's points for drawing it: ``(n, 8, 3)`` mm in the femoral frame.

    Parameters
    ----------
    geometry : ISLGeometry
    theta : ndarray, shape (n, 6)
        Joint variables, rad.

    Returns
    -------
    points : ndarray, shape (n, 8, 3)
        The DH base origin, the origins of frames 1..6 (frame 6 = the flange) and the tibial
        origin (the last one is ``forward_kinematics(geometry, theta)[:, :3, 3]``).
    """
    _, _, _, Pt, P6, _, origins = _chain(geometry, theta, want_jacobian=True)
    return np.stack([np.broadcast_to(o, Pt.shape) for o in (*origins, P6, Pt)],
                    axis=0).transpose(2, 0, 1)


def pose_matrix(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Assemble ``(n, 4, 4)`` transforms from ``R (n, 3, 3)`` and ``p (n, 3)``."""
    n = R.shape[0]
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


def jacobian(geometry: ISLGeometry, theta: np.ndarray) -> np.ndarray:
    """Geometric Jacobian at the tibial origin in femoral axes, ``(n, 6, 6)`` (see module doc)."""
    X, Y, Z, P, _, axes, origins = _chain(geometry, theta, want_jacobian=True)
    return _assemble_jacobian(P, axes, origins)


def _assemble_jacobian(P: np.ndarray, axes: list, origins: list) -> np.ndarray:
    n = P.shape[1]
    J = np.empty((6, N_JOINTS, n))  # filled contiguously, returned as a (n, 6, 6) view
    O = np.empty((3, N_JOINTS, n))
    for j, (z, o) in enumerate(zip(axes, origins)):
        J[3:, j] = z
        O[:, j] = o
    z, r = J[3:], P[:, None, :] - O  # (3, 6, n): every joint's axis and lever arm at once
    J[0] = z[1] * r[2] - z[2] * r[1]
    J[1] = z[2] * r[0] - z[0] * r[2]
    J[2] = z[0] * r[1] - z[1] * r[0]
    return J.transpose(2, 0, 1)


# the entries (i, j) of M = R_t R^T that vee(skew(M)) takes: (2,1), (1,2), (0,2), (2,0), (1,0), (0,1)
_VEE_I = np.array([2, 1, 0, 2, 1, 0])
_VEE_J = np.array([1, 2, 2, 0, 0, 1])


def _pose_error(R_t: np.ndarray, p_t: np.ndarray, X, Y, Z, P) -> np.ndarray:
    """Twist error ``(n, 6)``: position error and vee(skew(R_t R^T)) (femoral axes)."""
    e = np.empty((p_t.shape[0], 6))
    e[:, :3] = p_t - P.T
    # M = R_t R^T = sum_k R_t[:, :, k] outer R[:, :, k]; columns of R are X, Y, Z; the six
    # entries vee needs, (n, 6), each R_t[i, 0] X[j] + R_t[i, 1] Y[j] + R_t[i, 2] Z[j]
    i, j = _VEE_I, _VEE_J
    m = R_t[:, i, 0] * X[j].T + R_t[:, i, 1] * Y[j].T + R_t[:, i, 2] * Z[j].T
    # for small errors vee(skew) ~ rotation vector; exact at the fixed point
    e[:, 3:] = 0.5 * (m[:, 0::2] - m[:, 1::2])
    return e


def _check_poses(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise BadInputError(f"poses must have shape (n, 4, 4), got {T.shape}")
    return T


def reach(
    geometry: ISLGeometry,
    T: np.ndarray,
    *,
    guess: np.ndarray,
    tol_mm: float = IK_TOL_MM,
    tol_rad: float = IK_TOL_RAD,
    max_iter: int = IK_MAX_ITER,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint variables reaching tibial poses ``T``, with a per-pose outcome instead of an exception.

    Newton on all poses at once: each iteration evaluates FK and the elementwise Jacobian of the
    poses not yet converged and solves their 6x6 systems in one batched call. A pose converges
    when its position error is below ``tol_mm`` and its rotation error (vee of the skew part of
    ``R_target R^T``) below ``tol_rad``.

    Parameters
    ----------
    geometry : ISLGeometry
    T : ndarray, shape (n, 4, 4)
        Target poses of the tibia in the femoral frame (mm).
    guess : ndarray, shape (6,) or (n, 6)
        Start of Newton (e.g. the equilibrium posture), rad; the posture branch is the one
        reached from it.
    tol_mm, tol_rad : float
        Convergence tolerances.
    max_iter : int
        Newton steps at most.

    Returns
    -------
    theta : ndarray, shape (n, 6)
        Joint variables, rad; a pose not reached (out of reach within ``max_iter`` steps,
        non-finite, or a singular Jacobian on the way) keeps its ``guess``.
    reached : ndarray, shape (n,), bool
    """
    T = _check_poses(T)
    R, p = np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3])
    n = T.shape[0]
    guess = np.array(np.broadcast_to(np.asarray(guess, dtype=float), (n, N_JOINTS)))
    theta = guess.copy()
    ok = np.zeros(n, dtype=bool)
    active = np.flatnonzero(np.isfinite(theta).all(axis=1) & np.isfinite(T).all(axis=(1, 2)))
    for it in range(max_iter + 1):
        if active.size == 0:
            break
        X, Y, Z, P, _, axes, origins = _chain(geometry, theta[active], want_jacobian=True)
        err = _pose_error(R[active], p[active], X, Y, Z, P)
        e_mm, e_rad = np.abs(err[:, :3]).max(axis=1), np.abs(err[:, 3:]).max(axis=1)
        done = (e_mm < tol_mm) & (e_rad < tol_rad)
        keep = ~done & np.isfinite(e_mm + e_rad)  # a non-finite error is dropped (keeps its guess)
        ok[active[done]] = True
        if it == max_iter or not keep.any():
            break
        J = _assemble_jacobian(P, axes, origins)[keep]
        try:
            step = np.linalg.solve(J, err[keep][:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:  # a singular posture among them: those left keep the guess
            break
        active = active[keep]
        theta[active] += step
    theta[~ok] = guess[~ok]
    return theta, ok


def inverse_kinematics(
    geometry: ISLGeometry,
    T: np.ndarray,
    *,
    guess: np.ndarray,
    tol_mm: float = IK_TOL_MM,
    tol_rad: float = IK_TOL_RAD,
    max_iter: int = IK_MAX_ITER,
) -> np.ndarray:
    """Joint variables ``(n, 6)`` rad for tibial poses ``T`` ``(n, 4, 4)``: :func:`reach`, all or none.

    Parameters as :func:`reach` (``guess`` ``(6,)`` or ``(n, 6)``, e.g. the equilibrium posture).

    Raises
    ------
    SingularDataError
        If some pose was not reached (out of reach, non-finite, or a singular posture).
    """
    theta, ok = reach(geometry, T, guess=guess, tol_mm=tol_mm, tol_rad=tol_rad, max_iter=max_iter)
    if not ok.all():
        raise SingularDataError(
            f"ISL inverse kinematics did not converge for {ok.size - int(ok.sum())} of {ok.size} "
            f"poses (out of reach or near a singular posture)")
    return theta


def inverse_kinematics_smooth(
    geometry: ISLGeometry,
    T: np.ndarray,
    *,
    guess: np.ndarray,
    stride: int = 32,
    tol_mm: float = IK_TOL_MM,
    tol_rad: float = IK_TOL_RAD,
    max_chord: int = 6,
) -> np.ndarray:
    """:func:`inverse_kinematics` for a time series of poses ``T`` ``(n, 4, 4)`` smooth almost everywhere.

    Solves every ``stride``-th sample (and the last) by Newton from ``guess``, then, for
    every sample, starts from the linear interpolation of those solutions and iterates with the
    inverse Jacobian of the nearest solved sample (a chord method: no per-sample Jacobian or
    6x6 solve). Samples not converged after ``max_chord`` steps (next to a jump in the poses)
    finish with full Newton. Same tolerance and result ``(n, 6)`` as :func:`inverse_kinematics`.
    """
    T = _check_poses(T)
    R, p = T[:, :3, :3], T[:, :3, 3]
    n = p.shape[0]
    if n <= 4 * stride:
        return inverse_kinematics(geometry, T, guess=guess, tol_mm=tol_mm, tol_rad=tol_rad)
    idx = np.unique(np.r_[np.arange(0, n, stride), n - 1])
    coarse = inverse_kinematics(geometry, T[idx], guess=guess, tol_mm=tol_mm, tol_rad=tol_rad)
    try:
        Jinv = np.linalg.inv(jacobian(geometry, coarse))  # (m, 6, 6)
    except np.linalg.LinAlgError:
        raise SingularDataError("ISL inverse kinematics hit a singular posture") from None
    # nearest solved sample of each sample, and a first-order guess from it:
    # theta = theta_c + Jinv_c @ twist(target pose relative to the solved sample's pose)
    t = np.arange(n)
    pos = np.searchsorted(idx, t)
    lo = np.clip(pos - 1, 0, idx.size - 1)
    hi = np.clip(pos, 0, idx.size - 1)
    nearest = np.where(np.abs(idx[hi] - t) <= np.abs(t - idx[lo]), hi, lo)
    src = idx[nearest]
    Rc = R[src]
    cols = (Rc[:, :, 0].T, Rc[:, :, 1].T, Rc[:, :, 2].T)
    dtw = _pose_error(R, p, *cols, p[src].T)
    Ji = Jinv[nearest]
    theta = coarse[nearest] + np.einsum("nij,nj->ni", Ji, dtw)
    active: np.ndarray | None = None  # None: all samples
    for _ in range(max_chord + 1):
        if active is None:
            X, Y, Z, P, _, _, _ = _chain(geometry, theta, want_jacobian=False)
            err = _pose_error(R, p, X, Y, Z, P)
        else:
            X, Y, Z, P, _, _, _ = _chain(geometry, theta[active], want_jacobian=False)
            err = _pose_error(R[active], p[active], X, Y, Z, P)
        keep = (np.abs(err[:, :3]).max(axis=1) >= tol_mm) | (np.abs(err[:, 3:]).max(axis=1) >= tol_rad)
        n_keep = int(np.count_nonzero(keep))
        if n_keep == 0:
            return theta
        if active is None and n_keep > n // 2:
            err[~keep] = 0.0
            theta += np.einsum("nij,nj->ni", Ji, err)
            continue
        sel = np.flatnonzero(keep)
        active = sel if active is None else active[sel]
        theta[active] += np.einsum("nij,nj->ni", Jinv[nearest[active]], err[sel])
    if active is None:
        active = np.arange(n)
    theta[active] = inverse_kinematics(geometry, T[active], guess=theta[active],
                                       tol_mm=tol_mm, tol_rad=tol_rad)
    return theta


def condition_number(geometry: ISLGeometry, theta: np.ndarray, *,
                     length_mm: float = ROTATION_SCALE_MM) -> float:
    """Condition number of the Jacobian at ``theta`` ``(6,)`` with rotation rows scaled by ``length_mm``."""
    J = jacobian(geometry, np.asarray(theta, dtype=float).reshape(1, N_JOINTS))[0].copy()
    J[3:] *= length_mm
    return float(np.linalg.cond(J))


def compute_resolution(geometry: ISLGeometry, potentiometers: Potentiometers, adc: ADC,
                       theta: np.ndarray) -> dict[str, float]:
    """Worst-case pose error at ``theta`` ``(6,)`` when every joint reading is off by half an LSB.

    Returns ``translation_mm`` (largest over x, y, z of ``sum_j |J_ij| dtheta_j``),
    ``rotation_deg`` (same over the rotation rows) and ``joint_lsb_deg`` (the finest joint step).
    """
    theta = np.asarray(theta, dtype=float).reshape(1, N_JOINTS)
    J = jacobian(geometry, theta)[0]
    slope = potentiometers.gain_V_per_rad + 2 * potentiometers.quadratic_V_per_rad2 * theta[0]
    half_lsb_rad = 0.5 * adc.lsb_V / slope
    err = np.abs(J) @ half_lsb_rad
    return {
        "translation_mm": float(err[:3].max()),
        "rotation_deg": float(to_deg(err[3:].max())),
        "joint_lsb_deg": float(to_deg(2 * half_lsb_rad.min())),
    }


# --------------------------------------------------------------------------------------------
# defaults
# --------------------------------------------------------------------------------------------
# Chosen by a small search over link lengths 100-250 mm and postures for a well-conditioned
# Jacobian at the equilibrium (scaled condition number ~2.9): (a_mm, alpha_deg, d_mm).
_DEFAULT_DH = ((100.0, -90.0, 0.0), (200.0, -90.0, 0.0), (180.0, 90.0, 150.0),
               (100.0, 90.0, 0.0), (200.0, -90.0, 0.0), (250.0, 0.0, 0.0))
DEFAULT_THETA_EQ_DEG = (20.0, -50.0, 20.0, -100.0, -60.0, -110.0)
"""Joint variables (deg) of the default ISL when the tibial frame coincides with the femoral frame."""
_DEFAULT_FLANGE_TIBIA_MM = (0.0, 0.0, 60.0)

POT_TRAVEL_RAD = to_rad(340.0)
POT_EXCITATION_V = 10.0


def default_isl() -> ISLGeometry:
    """The default ISL: posture :data:`DEFAULT_THETA_EQ_DEG` puts the tibial frame on the femoral frame."""
    links = tuple(DHLink(a_mm=a, alpha_rad=to_rad(al), d_mm=d) for a, al, d in _DEFAULT_DH)
    T_ft = np.eye(4)
    T_ft[:3, 3] = _DEFAULT_FLANGE_TIBIA_MM
    probe = ISLGeometry(links=links, T_femur_base=np.eye(4), T_flange_tibia=T_ft)
    T_base_tibia = forward_kinematics(probe, to_rad(np.asarray([DEFAULT_THETA_EQ_DEG])))[0]
    # T_femur_base @ T_base_tibia = I  ->  T_femur_base = inv(T_base_tibia)
    Rb = T_base_tibia[:3, :3].T
    T_fb = np.eye(4)
    T_fb[:3, :3] = Rb
    T_fb[:3, 3] = -Rb @ T_base_tibia[:3, 3]
    return ISLGeometry(links=links, T_femur_base=T_fb, T_flange_tibia=T_ft)


def default_potentiometers(*, ideal: bool = False) -> Potentiometers:
    """Six identical-model pots: 5 V at 0, 10 V / 340 deg, a small quadratic term (0 if ``ideal``).

    Per-joint offsets and gains differ slightly (as a bench calibration of real pots would find).
    """
    gain = POT_EXCITATION_V / POT_TRAVEL_RAD
    offsets = 5.0 + np.array([0.012, -0.020, 0.007, 0.015, -0.009, 0.004])
    gains = gain * (1.0 + np.array([0.004, -0.006, 0.002, 0.005, -0.003, 0.001]))
    quad = np.zeros(6) if ideal else np.array([0.004, -0.003, 0.002, -0.005, 0.003, 0.001])
    return Potentiometers(offset_V=offsets, gain_V_per_rad=gains, quadratic_V_per_rad2=quad)


def default_pot_adc(*, ideal: bool = False) -> ADC:
    """12-bit ADC over 0-10 V with 0.6 LSB rms noise; ``ideal``: 32-bit-free (no quantization) marker.

    For ``ideal`` the returned ADC has zero noise; callers skip quantization entirely.
    """
    lsb = 10.0 / 2**12
    return ADC(bits=12, v_min=0.0, v_max=10.0, noise_V=0.0 if ideal else 0.6 * lsb)


def default_calibration(*, ideal: bool = False) -> ISLCalibration:
    """The default ISL with its potentiometers."""
    return ISLCalibration(geometry=default_isl(), potentiometers=default_potentiometers(ideal=ideal))


__all__ = [
    "N_JOINTS",
    "IK_TOL_MM",
    "IK_TOL_RAD",
    "IK_MAX_ITER",
    "DHLink",
    "ISLGeometry",
    "Potentiometers",
    "ISLCalibration",
    "ADC",
    "forward_kinematics",
    "forward_kinematics_columns",
    "joint_positions",
    "pose_matrix",
    "jacobian",
    "reach",
    "inverse_kinematics",
    "inverse_kinematics_smooth",
    "condition_number",
    "compute_resolution",
    "default_isl",
    "default_potentiometers",
    "default_pot_adc",
    "default_calibration",
    "DEFAULT_THETA_EQ_DEG",
]
