"""Calibration: potentiometer volts -> ISL pose, load-cell volts -> wrench, -> q and f per series.

Follows ``recordings/README.md`` ("calibration" record and "Frames, q and f").

Arrays and frames
-----------------
``v_isl``: potentiometer volts, shape ``(n_time, 6)`` [time, joint 1..6 femur side to tibia side].
``v_lc``: load-cell bridge volts, shape ``(n_time, 6)`` [time, bridge 1..6].
``theta``: DH joint variables (rad), shape ``(n_time, 6)`` [time, joint].
``T``: poses, shape ``(n_time, 4, 4)``; ``T_femur_tibia`` is the tibial frame in the femoral frame.
``q``: ``(n_time, 6)`` = (ux, uy, uz [mm], thx, thy, thz [rad]) with
``T_eq^-1 T_femur_tibia = [[R, u], [0, 1]]``, theta = rotvec(R), in equilibrium-frame axes.
``f``: ``(n_time, 6)`` = (fx, fy, fz [N], mx, my, mz [N mm]), the load-cell wrench moved to the
current tibial origin, in equilibrium-frame axes.

The ISL part (potentiometer inverse, elementwise forward kinematics) is
:class:`acquisition.isl.ISLCalibration`; this module adds the load cell and the q/f definitions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from acquisition.isl import ISLCalibration, forward_kinematics_columns
from acquisition.rigid import move_wrench, rotvec_from_columns
from kneerig.errors import BadFileError, BadInputError
from kneerig.records import CALIBRATION_FORMAT  # noqa: F401  (re-exported)



def _matrix(d: dict[str, Any], key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    """``d[key]`` as finite numbers of ``shape`` (the one validator, :func:`kneerig.validate.numeric_array`:
    no bools, no strings); a recording's bad calibration record is a :class:`BadFileError`."""
    from kneerig.errors import BadValueError
    from kneerig.validate import numeric_array

    name = f"calibration {where}.{key}"
    if key not in d:
        raise BadFileError(f"calibration {where} lacks {key!r}")
    try:
        arr = numeric_array(d[key], name=name, ndim=len(shape))
    except BadValueError as error:
        raise BadFileError(str(error)) from None
    if arr.shape != shape:
        raise BadFileError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


@dataclass(frozen=True, slots=True)
class LoadCellCalibration:
    """Six-axis load cell: ``w_lc = matrix_wrench_per_V @ (V - zero_V)``; pose in the tibia."""

    matrix_wrench_per_V: np.ndarray
    zero_V: np.ndarray
    T_tibia_loadcell: np.ndarray

    def __post_init__(self) -> None:
        if np.shape(self.matrix_wrench_per_V) != (6, 6):
            raise BadFileError("load-cell calibration matrix_wrench_per_V must be 6x6")
        if np.shape(self.zero_V) != (6,):
            raise BadFileError("load-cell calibration zero_V must have 6 values")
        if np.shape(self.T_tibia_loadcell) != (4, 4):
            raise BadFileError("load-cell calibration T_tibia_loadcell must be 4x4")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LoadCellCalibration":
        """Build from the ``calibration["load_cell"]`` dictionary of a recording."""
        if not isinstance(d, dict):
            raise BadFileError("calibration 'load_cell' is not an object")
        return cls(
            matrix_wrench_per_V=_matrix(d, "matrix_wrench_per_V", (6, 6), "load_cell"),
            zero_V=_matrix(d, "zero_V", (6,), "load_cell"),
            T_tibia_loadcell=_matrix(d, "T_tibia_loadcell", (4, 4), "load_cell"),
        )


@dataclass(frozen=True, slots=True)
class Calibration:
    """Everything needed to turn volts into q and f."""

    isl: ISLCalibration
    load_cell: LoadCellCalibration

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "recording") -> "Calibration":
        """Build from a ``calibration`` document (the recording's record or a ``--calibration`` file)."""
        if not isinstance(d, dict):
            raise BadFileError(f"calibration from {source} is not a JSON object")
        fmt = d.get("format")
        if fmt is not None and fmt != CALIBRATION_FORMAT:
            raise BadFileError(f"calibration from {source} has format {fmt!r}, expected {CALIBRATION_FORMAT!r}")
        for key in ("isl", "load_cell"):
            if key not in d:
                raise BadFileError(f"calibration from {source} lacks {key!r}")
        try:
            isl = ISLCalibration.from_calibration(d["isl"])
        except BadInputError as error:
            raise BadFileError(f"calibration from {source}: {error}") from None
        return cls(isl=isl, load_cell=LoadCellCalibration.from_dict(d["load_cell"]))


def load_calibration_file(path: str | Path) -> Any:
    """Read a ``--calibration`` file: a whole calibration document (same layout as the
    recording's ``calibration`` record) -> :class:`Calibration`; an ISL calibration file
    (``kneerig calibrate``) -> :class:`acquisition.isl_calibration_file.ISLCalibrationFile`,
    applied to a recording by :func:`resolve_calibration`."""
    from acquisition.isl_calibration_file import is_isl_calibration_doc, load_isl_calibration_file
    from kneerig.jsonio import load_json_file

    doc = load_json_file(path, what="--calibration")
    if is_isl_calibration_doc(doc):
        return load_isl_calibration_file(path)
    return Calibration.from_dict(doc, source=f"--calibration {str(path)!r}")


def resolve_calibration(override: Any, calibration_doc: Any, *, where: str) -> Calibration:
    """The calibration a recording is reduced with: a whole ``--calibration`` document as it is;
    an ISL calibration file replaces the ISL part of the recording's record after checking that
    it is for the recording's linkage (:class:`~kneerig.errors.LinkageMismatchError` if not)."""
    if isinstance(override, Calibration):
        return override
    from acquisition.isl_calibration_file import check_linkage, recording_linkage

    check_linkage(override, recording_linkage(calibration_doc), where=where)
    if calibration_doc is None:
        raise BadFileError(f"{where} has no 'calibration' record for the load cell")
    base = Calibration.from_dict(calibration_doc, source=where)
    return Calibration(isl=override.isl, load_cell=base.load_cell)


# --------------------------------------------------------------------------------------------
# kinematics (acquisition.isl: exact potentiometer inverse and elementwise forward kinematics)
# --------------------------------------------------------------------------------------------
def _check_volts(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if v.ndim != 2 or v.shape[1] != 6:
        raise BadInputError(f"{what} volts must be (n_time, 6), got shape {v.shape}")
    return v


def compute_femur_tibia(v_isl: np.ndarray, isl: ISLCalibration) -> np.ndarray:
    """Potentiometer volts ``(n_time, 6)`` -> ``T_femur_tibia`` ``(n_time, 4, 4)`` (mm)."""
    return isl.pose_from_volts(_check_volts(v_isl, "potentiometer"))


def compute_loadcell_wrench(v_lc: np.ndarray, lc: LoadCellCalibration) -> np.ndarray:
    """Bridge volts ``(n_time, 6)`` -> wrench about the tibial origin in tibial axes ``(n_time, 6)``.

    ``w = A (V - zero_V)``: the load cell's wrench ``matrix_wrench_per_V @ (V - zero_V)`` moved
    to the tibial origin (:func:`acquisition.rigid.move_wrench`, linear in the wrench), as one
    6x6 map whose column ``j`` is column ``j`` of ``matrix_wrench_per_V`` moved. The product is
    an ``einsum`` rather than ``@``: for a long block, BLAS hands a product this narrow to its
    worker threads, which then spin on another core for about 0.1 s after each call and take
    it from the stream's own threads (decompression, the viewer's encoder).
    """
    A = move_wrench(lc.matrix_wrench_per_V.T, lc.T_tibia_loadcell).T
    return np.einsum("...j,kj->...k", np.asarray(v_lc, dtype=float) - lc.zero_V, A)


def compute_q_f(
    v_isl: np.ndarray, v_lc: np.ndarray, calibration: Calibration, T_eq: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Volts -> (q, f) relative to the equilibrium pose ``T_eq`` (4, 4), per recordings/README.md.

    ``[[R, u], [0, 1]] = T_eq^-1 T_femur_tibia``, ``q = (u, rotvec(R))``; ``f`` is the load-cell
    wrench at the tibial origin (:func:`compute_loadcell_wrench`) rotated by ``R`` to the
    equilibrium axes. Evaluated in the (3, n) layout of
    :func:`acquisition.isl.forward_kinematics_columns`, without (n, 4, 4) arrays: ``R``'s columns
    are ``R_eq^T`` times the tibial axes, ``u = R_eq^T (p - p_eq)``, and the rotation vector is
    the closed form :func:`acquisition.rigid.rotvec_from_columns`.

    Parameters
    ----------
    v_isl, v_lc : numpy.ndarray, shape (n_time, 6)
    calibration : Calibration
    T_eq : numpy.ndarray, shape (4, 4)
        The series' equilibrium tibial pose in the femoral frame.

    Returns
    -------
    q, f : numpy.ndarray, shape (n_time, 6)
    """
    v = _check_volts(v_isl, "potentiometer")
    isl = calibration.isl
    X, Y, Z, P = forward_kinematics_columns(isl.geometry, isl.potentiometers.theta_from_volts(v))
    T_eq = np.asarray(T_eq, dtype=float)
    Ri = np.ascontiguousarray(T_eq[:3, :3].T)
    cx, cy, cz = Ri @ X, Ri @ Y, Ri @ Z  # the columns of R, (3, n)
    n = v.shape[0]
    q = np.empty((n, 6))
    q[:, :3] = (Ri @ (P - T_eq[:3, 3:4])).T
    q[:, 3:] = rotvec_from_columns(cx, cy, cz).T
    wt = compute_loadcell_wrench(v_lc, calibration.load_cell).T  # tibial axes, (6, n)
    f = np.empty((n, 6))
    f[:, :3] = (cx * wt[0] + cy * wt[1] + cz * wt[2]).T
    f[:, 3:] = (cx * wt[3] + cy * wt[4] + cz * wt[5]).T
    return q, f


__all__ = [
    "CALIBRATION_FORMAT",
    "LoadCellCalibration",
    "Calibration",
    "load_calibration_file",
    "resolve_calibration",
    "compute_femur_tibia",
    "compute_loadcell_wrench",
    "compute_q_f",
]
