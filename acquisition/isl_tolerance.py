"""The ISL as built: its parameters, their drawing tolerances, a toleranced linkage, the fixture.

Parameters (:data:`PARAMETERS`, 48, in the calibration's priority order)
--------------------------------------------------------------------------
``pot{j}.gain_V_per_rad``, ``pot{j}.offset_V`` (j = 1..6: the potentiometers' linear terms; the
quadratic wiper term is a bench calibration of each pot and stays as drawn);
``base.{tx,ty,tz}_mm``, ``base.{rx,ry,rz}_rad``: ``T_femur_base @ dT`` (the DH base frame's
mounting error, in base axes); ``tool.{...}``: ``dT @ T_flange_tibia`` (in flange axes), with
``dT = [[rotvec(r), t], [0, 1]]``; ``link{j}.a_mm``, ``link{j}.alpha_rad``, ``link{j}.d_mm``,
``link{j}.theta_offset_rad`` (j = 1..6). A parameter vector ``delta`` ``(48,)`` holds deviations
from the nominal drawing in these units (:func:`apply_deltas`).

A physical linkage (:func:`true_calibration`) deviates from the drawing by Gaussian draws of
:data:`TOLERANCES` (standard deviations, clipped at 3 sd) from ``--isl-seed S``; its serial is
``SIM-ISL-S`` (:func:`linkage_identity`). No ``--isl-seed``: the drawing itself (nominal).

Fixture (:func:`fixture_poses`)
-------------------------------
A set of known transforms: a calibration jig with :data:`FIXTURE_STATIONS` docking stations, each
a kinematic mount whose pose (the tibial mount's frame in the femoral mount's frame, ``(4, 4)``
mm) is certified by a coordinate measuring machine (taken as exact). Stations spread over +-20 mm
and +-20 deg about the knee's neutral pose (a fixed list: the jig is one object).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from acquisition.isl import (DEFAULT_THETA_EQ_DEG, N_JOINTS, DHLink, ISLCalibration, ISLGeometry,
                             Potentiometers, default_calibration, reach)
from acquisition.calibration_options import FIXTURE_STATIONS
from acquisition.protocol import MAX_SEED as MAX_ISL_SEED
from kneerig.conventions import to_rad
from kneerig.errors import BadInputError

SERIAL_PREFIX = "SIM-ISL-"
FIXTURE_NAME = "kneerig ISL calibration jig, 200 CMM-certified docking stations"
FIXTURE_SPAN_MM = 20.0
FIXTURE_SPAN_DEG = 20.0
_FIXTURE_SEED = 1992_13  # the jig's stations (a fixed list, like the load cell's sheet)

# tolerance (sd) per parameter kind, in the parameter's unit
TOLERANCES = {
    "gain_fraction": 0.02,  # pot gain: 2 % sd of its nominal gain
    "offset_V": 0.02,  # pot offset: 20 mV sd (0.7 deg)
    "mount_mm": 0.3,  # base and tool mounts, translation
    "mount_rad": float(to_rad(0.3)),  # base and tool mounts, rotation
    "length_mm": 0.2,  # DH a, d
    "angle_rad": float(to_rad(0.2)),  # DH alpha, theta offset
}
CLIP_SD = 3.0


@dataclass(frozen=True, slots=True)
class Parameter:
    """One calibration parameter: ``name``, ``unit``, ``kind`` (group) and ``joint`` (1..6 or 0)."""

    name: str
    unit: str
    kind: str
    joint: int = 0


def _parameters() -> tuple[Parameter, ...]:
    out = [Parameter(f"pot{j}.gain_V_per_rad", "V/rad", "pot_gain", j) for j in range(1, 7)]
    out += [Parameter(f"pot{j}.offset_V", "V", "pot_offset", j) for j in range(1, 7)]
    for frame in ("base", "tool"):
        out += [Parameter(f"{frame}.t{c}_mm", "mm", f"{frame}_t") for c in "xyz"]
        out += [Parameter(f"{frame}.r{c}_rad", "rad", f"{frame}_r") for c in "xyz"]
    for key, unit in (("a_mm", "mm"), ("alpha_rad", "rad"), ("d_mm", "mm"), ("theta_offset_rad", "rad")):
        out += [Parameter(f"link{j}.{key}", unit, key, j) for j in range(1, 7)]
    return tuple(out)


PARAMETERS = _parameters()
PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)
N_PARAMETERS = len(PARAMETERS)


def parameter_index(names: list[str] | tuple[str, ...]) -> np.ndarray:
    """Indices into :data:`PARAMETERS` of ``names``; :class:`BadInputError` naming an unknown one."""
    pos = {n: i for i, n in enumerate(PARAMETER_NAMES)}
    bad = [n for n in names if n not in pos]
    if bad:
        raise BadInputError(f"unknown ISL parameter(s) {', '.join(bad[:5])}; known: "
                            "pot1..6.gain_V_per_rad|offset_V, base|tool.tx..tz_mm|rx..rz_rad, "
                            "link1..6.a_mm|alpha_rad|d_mm|theta_offset_rad")
    if len(set(names)) != len(names):
        raise BadInputError("ISL parameters are named more than once")
    return np.array([pos[n] for n in names], dtype=int)


def tolerance_scale(nominal: ISLCalibration) -> np.ndarray:
    """The sd of each parameter ``(48,)`` in its unit (also the fit's natural column scale)."""
    g = nominal.potentiometers.gain_V_per_rad
    s = np.empty(N_PARAMETERS)
    for i, p in enumerate(PARAMETERS):
        if p.kind == "pot_gain":
            s[i] = TOLERANCES["gain_fraction"] * g[p.joint - 1]
        elif p.kind == "pot_offset":
            s[i] = TOLERANCES["offset_V"]
        elif p.kind.endswith("_t"):
            s[i] = TOLERANCES["mount_mm"]
        elif p.kind.endswith("_r"):
            s[i] = TOLERANCES["mount_rad"]
        elif p.kind in ("a_mm", "d_mm"):
            s[i] = TOLERANCES["length_mm"]
        else:
            s[i] = TOLERANCES["angle_rad"]
    return s


def _dT(t: np.ndarray, r: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(r).as_matrix()
    T[:3, 3] = t
    return T


def apply_deltas(nominal: ISLCalibration, delta: np.ndarray) -> ISLCalibration:
    """The linkage ``nominal`` deviated by ``delta`` ``(48,)`` (units of :data:`PARAMETERS`)."""
    d = np.asarray(delta, dtype=float).reshape(-1)
    if d.shape != (N_PARAMETERS,) or not np.all(np.isfinite(d)):
        raise BadInputError(f"ISL parameter deviations must be {N_PARAMETERS} finite numbers")
    pots = nominal.potentiometers
    geo = nominal.geometry
    links = []
    for j, link in enumerate(geo.links):
        links.append(DHLink(a_mm=link.a_mm + d[24 + j], alpha_rad=link.alpha_rad + d[30 + j],
                            d_mm=link.d_mm + d[36 + j],
                            theta_offset_rad=link.theta_offset_rad + d[42 + j]))
    base = geo.T_femur_base @ _dT(d[12:15], d[15:18])
    tool = _dT(d[18:21], d[21:24]) @ geo.T_flange_tibia
    return ISLCalibration(
        geometry=ISLGeometry(links=tuple(links), T_femur_base=base, T_flange_tibia=tool),
        potentiometers=Potentiometers(offset_V=pots.offset_V + d[6:12],
                                      gain_V_per_rad=pots.gain_V_per_rad + d[0:6],
                                      quadratic_V_per_rad2=pots.quadratic_V_per_rad2,
                                      theta_range_rad=pots.theta_range_rad),
        channel_names=nominal.channel_names)


def draw_deltas(nominal: ISLCalibration, isl_seed: int) -> np.ndarray:
    """The deviations ``(48,)`` of physical linkage ``isl_seed`` from the drawing ``nominal``."""
    if isinstance(isl_seed, bool) or not isinstance(isl_seed, (int, np.integer)) \
            or not 0 <= int(isl_seed) <= MAX_ISL_SEED:
        raise BadInputError(f"--isl-seed {isl_seed!r}: allowed 0 to {MAX_ISL_SEED}")
    # its own stream (tagged 13), independent of --seed's noise streams
    rng = np.random.default_rng(np.random.SeedSequence([int(isl_seed), 13]))
    z = np.clip(rng.standard_normal(N_PARAMETERS), -CLIP_SD, CLIP_SD)
    return z * tolerance_scale(nominal)


def nominal_calibration() -> ISLCalibration:
    """The drawing: the default ISL and its potentiometers (what the lab believes uncalibrated)."""
    return default_calibration()


def true_calibration(isl_seed: int | None) -> ISLCalibration:
    """The physical linkage ``isl_seed`` (``None``: built exactly to the drawing)."""
    nominal = nominal_calibration()
    if isl_seed is None:
        return nominal
    return apply_deltas(nominal, draw_deltas(nominal, isl_seed))


def drawing_sha256(isl: ISLCalibration | None = None) -> str:
    """SHA-256 (hex) of the drawing's canonical JSON (``calibration["isl"]`` layout)."""
    doc = (isl or nominal_calibration()).to_calibration()
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def linkage_identity(isl_seed: int | None) -> dict[str, str] | None:
    """``{"serial", "drawing_sha256"}`` of the simulated linkage (``None`` for the drawing itself:
    recordings of the nominal instrument carry no linkage record, as before)."""
    if isl_seed is None:
        return None
    return {"serial": f"{SERIAL_PREFIX}{int(isl_seed)}", "drawing_sha256": drawing_sha256()}


# --------------------------------------------------------------------------------------------
# the fixture
# --------------------------------------------------------------------------------------------
def fixture_poses(n: int | None = None) -> np.ndarray:
    """The jig's first ``n`` stations (all :data:`FIXTURE_STATIONS` if None): ``(n, 4, 4)`` mm.

    Station ``k``: translation uniform in +-:data:`FIXTURE_SPAN_MM` per axis, rotation vector
    uniform in +-:data:`FIXTURE_SPAN_DEG` per component, in the femoral frame.
    """
    n = FIXTURE_STATIONS if n is None else int(n)
    if not 1 <= n <= FIXTURE_STATIONS:
        raise BadInputError(f"--poses {n}: the fixture has stations 1 to {FIXTURE_STATIONS}")
    rng = np.random.default_rng(_FIXTURE_SEED)
    u = rng.uniform(-1.0, 1.0, size=(FIXTURE_STATIONS, 6))[:n]
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.from_rotvec(u[:, 3:] * to_rad(FIXTURE_SPAN_DEG)).as_matrix()
    T[:, :3, 3] = u[:, :3] * FIXTURE_SPAN_MM
    T[:, 3, 3] = 1.0
    return T


def station_angles(isl: ISLCalibration, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint variables ``(n, 6)`` rad reaching ``poses`` ``(n, 4, 4)`` from the equilibrium
    posture's branch, and whether each was reached within the potentiometers' travel ``(n,)``."""
    guess = to_rad(np.asarray(DEFAULT_THETA_EQ_DEG))
    theta, ok = reach(isl.geometry, np.asarray(poses, dtype=float), guess=guess)
    within = np.all(np.abs(theta) < isl.potentiometers.theta_range_rad, axis=1)
    return theta, ok & within


__all__ = ["PARAMETERS", "PARAMETER_NAMES", "N_PARAMETERS", "Parameter", "TOLERANCES",
           "MAX_ISL_SEED", "FIXTURE_NAME", "FIXTURE_STATIONS", "parameter_index", "tolerance_scale",
           "apply_deltas", "draw_deltas", "nominal_calibration", "true_calibration",
           "drawing_sha256", "linkage_identity", "fixture_poses", "station_angles", "N_JOINTS"]


def truth_record(isl_seed: int) -> dict:
    """``simulation_truth["isl"]``: the physical linkage ``isl_seed`` and its deviations."""
    nominal = nominal_calibration()
    delta = draw_deltas(nominal, isl_seed)
    return {"isl_seed": int(isl_seed), "linkage": linkage_identity(isl_seed),
            "tolerances_sd": dict(TOLERANCES),
            "deviations": {name: float(x) for name, x in zip(PARAMETER_NAMES, delta)},
            "calibration": apply_deltas(nominal, delta).to_calibration()}


def believed_isl_record(isl_seed: int | None, calibration_file: object = None) -> dict:
    """What the lab writes into ``calibration["isl"]`` for linkage ``isl_seed``: the drawing with
    the linkage's identity, or the calibration file's linkage (refused for another linkage)."""
    from acquisition.isl_calibration_file import calibration_isl_record, check_linkage

    linkage = linkage_identity(isl_seed)
    if calibration_file is None:
        return {**nominal_calibration().to_calibration(), "linkage": linkage}
    where = (f"the simulated linkage {linkage['serial']} (--isl-seed {isl_seed})" if linkage
             else "the simulated linkage (no --isl-seed: built exactly to the drawing)")
    check_linkage(calibration_file, linkage, where=where)
    return calibration_isl_record(calibration_file)
