"""The simulated rig and the ``simulate`` job: specimen + loading + ISL + load cell -> recording.

:class:`SimulatedRig` implements :class:`~acquisition.devices.Rig`. Per call of
:meth:`SimulatedRig.acquire` (a whole piece of samples at once, vectorized):

1. the specimen gives ``q (n, 6)`` in the current series' equilibrium frame (creep included);
2. ``T_femur_tibia = T_eq @ pose(q)`` -> joint angles by Newton IK on the whole piece ->
   potentiometer voltages -> ADC (noise, quantization);
3. the applied wrench ``f (6,)`` (preload + the actual, misaligned load) at the current tibial
   origin in equilibrium axes -> load-cell axes (through the current tibial rotation and
   ``T_tibia_loadcell``) -> bridge voltages -> ADC.

Noise ``paper``: pot ADC 12 bit with 0.6 LSB noise, bridge ADC 16 bit with 0.5 mV noise, creep
(10 % at 0.8 s, 5 % at 3 s), load misalignment (1.5 deg, 1 mm, 0.2 % per point force), repeat
scatter of the compliance (2 % rms per load/repeat). ``none``: all of these off; the specimen is
linear and static, so ``f - f_baseline = K q`` holds to rounding in every sample.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from acquisition import isl as isl_mod
from kneerig import records
from acquisition.devices import (BRIDGE_CHANNEL_NAMES, POT_CHANNEL_NAMES, LoadCellModel, Misalignment, compute_applied_wrench,
                                 default_bridge_adc, nominal_point_forces)
from acquisition.isl import ADC, ISLCalibration
from acquisition.protocol import (MAX_BLOCK_S, MAX_PHASE_S, MAX_RATE_HZ, MAX_SEED, MAX_SESSION_S,
                                  ProtocolPlan)
from acquisition.rigid import pose_from_q, q_from_pose
from acquisition.specimen import (SERIES_ACL_CUT, SERIES_INTACT, CreepModel, SpecimenProperties,
                                  ViscoelasticKnee)
from acquisition.options import SimulationOptions  # noqa: F401  (re-exported: defined once there)
from kneerig.conventions import to_rad
from kneerig.errors import BadInputError, OptionError
from kneerig.jcs import rotation_from_rotvec

DEFAULT_START = "2024-01-15T09:00:00+00:00"
"""Fixed session start of simulated sessions (byte-identical files); ``--realtime`` uses the clock."""

ACL_PRETENSION_N = 60.0
"""Tension in the ACL at the intact equilibrium; cutting it moves the equilibrium (acl_cut series)."""


@dataclass(frozen=True)
class NoiseModel:
    """All imperfections of the simulation (``paper`` or ``none``)."""

    name: str
    pot_adc: ADC | None  # None: no quantization, no noise
    bridge_adc: ADC | None
    creep: CreepModel
    misalignment: Misalignment | None
    compliance_scatter: float
    nonlinearity: float = 0.0

    @classmethod
    def paper(cls, *, nonlinearity: float = 0.0) -> "NoiseModel":
        return cls(name="paper", pot_adc=isl_mod.default_pot_adc(), bridge_adc=default_bridge_adc(),
                   creep=CreepModel(), misalignment=Misalignment(), compliance_scatter=0.02,
                   nonlinearity=nonlinearity)

    @classmethod
    def none(cls) -> "NoiseModel":
        return cls(name="none", pot_adc=None, bridge_adc=None,
                   creep=CreepModel(amplitudes=(), time_constants_s=()), misalignment=None,
                   compliance_scatter=0.0, nonlinearity=0.0)

    def to_dict(self) -> dict[str, Any]:
        m = self.misalignment
        return {
            "name": self.name,
            "pot_adc": None if self.pot_adc is None else self.pot_adc.to_dict(),
            "bridge_adc": None if self.bridge_adc is None else self.bridge_adc.to_dict(),
            "creep": {"amplitudes": list(self.creep.amplitudes),
                      "time_constants_s": list(self.creep.time_constants_s)},
            "misalignment": None if m is None else {
                "direction_rad_rms": m.direction_rad, "point_mm_rms": m.point_mm,
                "magnitude_rms": m.magnitude},
            "compliance_scatter_rms": self.compliance_scatter,
            "nonlinearity": self.nonlinearity,
        }


class SimulatedRig:
    """A simulated rig (see module docstring). ``rng``: the (pot ADC, bridge ADC) noise streams."""

    pot_channel_names = POT_CHANNEL_NAMES
    bridge_channel_names = BRIDGE_CHANNEL_NAMES

    def __init__(self, *, specimen: SpecimenProperties, isl: ISLCalibration, load_cell: LoadCellModel,
                 noise: NoiseModel, preload_N: float, rate_hz: float,
                 rng: tuple[np.random.Generator, np.random.Generator],
                 theta_eq: np.ndarray) -> None:
        self.specimen = specimen
        self.isl = isl
        self.load_cell = load_cell
        self.noise = noise
        self.dt = 1.0 / rate_hz
        self.rng = rng
        self.theta_last = np.asarray(theta_eq, dtype=float).copy()
        self.preload = np.array([preload_N, 0, 0, 0, 0, 0], dtype=float)  # femoral axes
        self.K = {s: specimen.stiffness(s) for s in (SERIES_INTACT, SERIES_ACL_CUT)}
        # equilibria in the femoral frame: intact = identity (the frames coincide there);
        # after the cut the ACL's pre-tension is carried by the rest: K_cut dq = T0 * g_acl
        t = specimen.acl_tibia_attachment_mm
        e = t - specimen.acl_femur_attachment_mm
        e = e / np.linalg.norm(e)
        g = np.concatenate([e, np.cross(t, e)])
        self.q_cut_shift = np.linalg.solve(self.K[SERIES_ACL_CUT], ACL_PRETENSION_N * g)
        self.T_eq = {SERIES_INTACT: np.eye(4), SERIES_ACL_CUT: pose_from_q(self.q_cut_shift)}
        self.series = SERIES_INTACT
        self.knee = ViscoelasticKnee(creep=noise.creep, nonlinearity=noise.nonlinearity)
        # session start: the preload has just been hung on the unloaded knee
        q_unloaded = -np.linalg.solve(self.K[SERIES_INTACT], self.preload)
        self.knee.reset_frame(q_unloaded)
        self.load = np.zeros(6)  # actual incremental wrench, equilibrium axes
        self.f_pre = self.preload.copy()  # preload in the current equilibrium axes

    # ---------------------------------------------------------------------------- actions
    def begin_series(self, series: str) -> None:
        if series != self.series:
            raise BadInputError(f"series {series!r} started before its ACL state was set")

    def cut_acl(self) -> None:
        if self.series == SERIES_ACL_CUT:
            return
        # current pose, re-expressed in the new equilibrium frame
        T_now = self.T_eq[self.series] @ pose_from_q(self._current_q())
        T_new = self.T_eq[SERIES_ACL_CUT]
        q_new = q_from_pose(np.linalg.inv(T_new) @ T_now)
        self.series = SERIES_ACL_CUT
        self.knee.reset_frame(q_new)
        self.f_pre = T_new[:3, :3].T @ self.preload[:3]
        self.f_pre = np.concatenate([self.f_pre, np.zeros(3)])

    def draw_loads(self, plan: ProtocolPlan, rng: np.random.Generator) -> None:
        """Draw every load's actual wrench and compliance scale up front (for the truth record)."""
        self.load_draws: dict[tuple[str, int, int], tuple[np.ndarray, float]] = {}
        for series in plan.series:
            for load_index in plan.load_order:
                magnitude = plan.magnitudes[series][load_index]
                for repeat in range(plan.repeats):
                    points = nominal_point_forces(load_index, magnitude)
                    if self.noise.misalignment is not None:
                        points = self.noise.misalignment.perturb(points, rng)
                    scale = 1.0
                    if self.noise.compliance_scatter:
                        scale = 1.0 + rng.normal(0.0, self.noise.compliance_scatter)
                    self.load_draws[(series, load_index, repeat)] = (
                        compute_applied_wrench(points), scale)

    def loads_to_dict(self) -> list[dict[str, Any]]:
        return [{"series": s, "load_index": i, "repeat": r, "actual_wrench": w.tolist(),
                 "compliance_scale": c} for (s, i, r), (w, c) in self.load_draws.items()]

    def apply_load(self, load_index: int, repeat: int, nominal_wrench: np.ndarray) -> None:
        key = (self.series, int(load_index), int(repeat))
        if key in getattr(self, "load_draws", {}):
            actual, scale = self.load_draws[key]
        else:  # a load outside the drawn plan: nominal
            actual, scale = compute_applied_wrench(
                nominal_point_forces(load_index, float(nominal_wrench[load_index]))), 1.0
        self.load = actual
        self.knee.set_target(self.knee.static_response(self.K[self.series], actual, scale=scale))

    def remove_load(self) -> None:
        self.load = np.zeros(6)
        self.knee.set_target(np.zeros(6))

    def _current_q(self) -> np.ndarray:
        return self.knee.q_static - self.knee.z.sum(axis=0)

    # ---------------------------------------------------------------------------- sampling
    def acquire(self, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
        q = self.knee.advance(n_samples, self.dt)  # (n, 6), equilibrium frame
        R_rel = rotation_from_rotvec(q[:, 3:])
        T_eq = self.T_eq[self.series]
        A = T_eq[:3, :3]
        if np.array_equal(A, np.eye(3)):
            R = R_rel
        else:  # A @ R_rel[n], elementwise
            R = (A[None, :, 0, None] * R_rel[:, None, 0, :] + A[None, :, 1, None] * R_rel[:, None, 1, :]
                 + A[None, :, 2, None] * R_rel[:, None, 2, :])
        p = q[:, :3] @ T_eq[:3, :3].T + T_eq[:3, 3]
        theta = isl_mod.inverse_kinematics_smooth(self.isl.geometry, isl_mod.pose_matrix(R, p),
                                                  guess=self.theta_last)
        self.theta_last = theta[-1].copy()
        pot = self.isl.potentiometers.volts_from_theta(theta)
        if self.noise.pot_adc is not None:
            pot = self.noise.pot_adc.sample(pot, self.rng[0])
        f = np.broadcast_to(self.f_pre + self.load, (n_samples, 6))
        w_lc = self.load_cell.loadcell_wrench_from_tibial(R_rel, f)
        bridge = self.load_cell.volts_from_wrench(w_lc)
        if self.noise.bridge_adc is not None:
            bridge = self.noise.bridge_adc.sample(bridge, self.rng[1])
        return pot, bridge


# --------------------------------------------------------------------------------------------
# --------------------------------------------------------------------------------------------
# bounds: checked before any work (one line each: what was asked, what is allowed)
BYTES_PER_SAMPLE = 16.0
"""On-disk bytes per sample time (12 channels, zstd): measured 12.2 at 1 kHz and 15.2 at
100 Hz with the paper's noise (README: 44 MB per recorded hour at 1 kHz); rounded up."""
BYTES_PER_BLOCK = 64.0
"""On-disk overhead per block (both topics): measured 53 B."""
BYTES_PER_LOAD_FILE = 512.0
"""On-disk bytes per applied load (its events and its record in the truth metadata)."""
BYTES_FIXED_FILE = 64_000.0
"""Fixed on-disk overhead (schemas, session, calibration, summary): measured about 10 kB."""
BYTES_PER_LOAD_MEMORY = 4096.0
"""Memory per applied load while preparing (its drawn wrench, the truth and session records):
measured 1.4 kB at 12,000 loads; rounded up."""
MEMORY_FRACTION = 0.25
"""The planned loads may use at most this fraction of the available memory."""
DISK_FRACTION = 0.9
"""The projected recording may use at most this fraction of the free disk space."""


def n_applied_loads(plan: ProtocolPlan) -> int:
    """How many loads the plan applies (series x loads x repeats)."""
    return len(plan.series) * len(plan.load_order) * int(plan.repeats)


def projected_recording_bytes(plan: ProtocolPlan, *, rate_hz: float, block_s: float) -> float:
    """Projected size (bytes) of the recording of ``plan`` (an upper estimate, see the constants)."""
    n_samples = plan.duration_s() * rate_hz
    n_blocks = n_samples / max(1.0, round(block_s * rate_hz))
    return (n_samples * BYTES_PER_SAMPLE + n_blocks * BYTES_PER_BLOCK
            + n_applied_loads(plan) * BYTES_PER_LOAD_FILE + BYTES_FIXED_FILE)


MCAP_CLOCK_MAX_NS = 2**64 - 1
"""MCAP log times are unsigned 64-bit nanoseconds since 1970-01-01 UTC (to 2554-07-21)."""


def session_start(opts: "SimulationOptions") -> "_dt.datetime":
    """The session's start time (UTC when ``--start`` names no zone), checked: ISO 8601, and the
    whole session (start + planned duration) on the MCAP clock (1970-01-01 to 2554-07-21 UTC);
    one line, :class:`BadInputError`, otherwise."""
    if opts.start is not None:
        try:
            start_dt = _dt.datetime.fromisoformat(opts.start)
        except (TypeError, ValueError):
            raise OptionError("start", f"{opts.start!r} is not an ISO 8601 time") from None
    elif opts.realtime:
        start_dt = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)
    else:
        start_dt = _dt.datetime.fromisoformat(DEFAULT_START)
    if start_dt.tzinfo is None:
        start_dt = start_dt.replace(tzinfo=_dt.timezone.utc)
    try:
        start_s = int(start_dt.timestamp())
    except (OverflowError, OSError, ValueError):
        start_s = -1
    end_ns = (start_s + math.ceil(opts.plan.duration_s()) + 1) * 1_000_000_000
    if start_s < 0 or end_ns > MCAP_CLOCK_MAX_NS:
        raise OptionError("start", f"{start_dt.isoformat()}: the session must lie on the MCAP "
                          "clock (nanoseconds since 1970-01-01 UTC, up to 2554-07-21)")
    return start_dt


def option_warnings(opts: "SimulationOptions") -> list[str]:
    """Options that are valid but change nothing: each named, so that no number differs from
    what was asked without a word."""
    from acquisition.options import SimulationOptions

    out = []
    if opts.noise == "none" and opts.nonlinearity != SimulationOptions().nonlinearity:
        out.append(f"--nonlinearity {opts.nonlinearity:g} has no effect with --noise none (the "
                   "noise-free linkage is linear); use --noise paper to simulate it")
    return out


def check_bounds(opts: "SimulationOptions") -> None:
    """Refuse (one line, :class:`BadInputError`) options whose sizes cannot work, before any work.

    Sample rate 1 Hz..1 MHz; each phase at least one sample and at most :data:`MAX_PHASE_S`;
    the session at most :data:`MAX_SESSION_S`; ``--block-s`` from one sample to
    :data:`MAX_BLOCK_S`; the planned loads within :data:`MEMORY_FRACTION` of the available memory.
    """
    from kneerig.argtypes import available_memory_bytes, human_bytes

    rate = opts.rate_hz
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 1.0 <= rate <= MAX_RATE_HZ):
        raise OptionError("rate_hz", f"{rate!r} Hz: allowed 1 to {MAX_RATE_HZ:g} Hz")
    block = opts.block_s
    if not (isinstance(block, (int, float)) and math.isfinite(block)):
        raise OptionError("block_s", f"{block!r}: not a finite number of seconds")
    if round(block * rate) < 1 or block > MAX_BLOCK_S:
        raise OptionError(
            "block_s", f"{block:g} s: allowed from one sample ({1.0 / rate:g} s at {rate:g} Hz) to "
            f"{MAX_BLOCK_S:g} s (the file is flushed at least every {MAX_BLOCK_S:g} s)")
    if not (isinstance(opts.seed, int) and 0 <= opts.seed <= MAX_SEED):
        raise OptionError("seed", f"{opts.seed!r}: allowed 0 to {MAX_SEED}")
    session_start(opts)
    plan = opts.plan
    for key in ("settle_s", "baseline_s", "hold_s", "recovery_s"):
        value = float(getattr(plan, key))
        if value * rate < 1.0 or value > MAX_PHASE_S:
            raise OptionError(key, f"{value:g} s: allowed from one sample ({1.0 / rate:g} s at "
                                   f"{rate:g} Hz) to {MAX_PHASE_S:g} s")
    duration = plan.duration_s()
    if duration > MAX_SESSION_S:
        raise BadInputError(f"the planned session lasts {duration:.4g} s: allowed at most "
                            f"{MAX_SESSION_S:g} s (a week); fewer --repeats or shorter phases")
    n_loads = n_applied_loads(plan)
    need = n_loads * BYTES_PER_LOAD_MEMORY
    allowed = MEMORY_FRACTION * available_memory_bytes()
    if need > allowed:
        raise OptionError(
            "repeats", f"{plan.repeats}: {n_loads} loads would need about {human_bytes(need)} of "
            f"memory; allowed {human_bytes(allowed)} ({MEMORY_FRACTION:.0%} of the available "
            f"memory, at most {int(allowed // (BYTES_PER_LOAD_MEMORY * len(plan.series) * len(plan.load_order)))}"
            " repeats)")


def check_disk_space(opts: "SimulationOptions", out_path: str, *, need_bytes: float | None = None,
                     what: str = "the recording") -> None:
    """Refuse (one line) a recording whose projected size (or ``need_bytes``: a cohort's)
    exceeds the free space where it goes."""
    import os
    import shutil

    from kneerig.argtypes import human_bytes

    directory = os.path.dirname(os.path.abspath(out_path)) or "."
    try:
        free = shutil.disk_usage(directory).free
    except OSError:
        return  # the output checks name a missing directory
    need = need_bytes if need_bytes is not None else \
        projected_recording_bytes(opts.plan, rate_hz=opts.rate_hz, block_s=opts.block_s)
    allowed = DISK_FRACTION * free
    if need > allowed:
        raise BadInputError(
            f"{what} would take about {human_bytes(need)} ({opts.plan.duration_s():.4g} s at "
            f"{opts.rate_hz:g} Hz, about {BYTES_PER_SAMPLE:g} bytes per sample); allowed "
            f"{human_bytes(allowed)} ({DISK_FRACTION:.0%} of the {human_bytes(free)} free in "
            f"{directory})")


def _check_reach(rig: "SimulatedRig", plan: ProtocolPlan) -> None:
    """Refuse loads that would move the knee out of the ISL's reach (before anything is written)."""
    from kneerig.errors import KneerigError

    for series in plan.series:
        keys = [k for k in rig.load_draws if k[0] == series]
        if not keys:
            continue
        K, T_eq = rig.K[series], rig.T_eq[series]
        with np.errstate(all="ignore"):
            q = np.array([rig.knee.static_response(K, rig.load_draws[k][0],
                                                   scale=rig.load_draws[k][1]) for k in keys])
        bad = ~np.all(np.isfinite(q), axis=1)
        if not bad.any():
            R = T_eq[:3, :3] @ rotation_from_rotvec(q[:, 3:])
            p = q[:, :3] @ T_eq[:3, :3].T + T_eq[:3, 3]
            try:
                isl_mod.inverse_kinematics(rig.isl.geometry, isl_mod.pose_matrix(R, p), guess=rig.theta_last)
                continue
            except (KneerigError, np.linalg.LinAlgError, FloatingPointError):
                bad[:] = True
        names = sorted({plan_load_name(k[1]) for k, b in zip(keys, bad) if b})
        option = "--magnitudes-" + series.replace("_", "-")
        raise BadInputError(
            f"{option}: load(s) {', '.join(names)} of {list(plan.magnitudes[series])} move the knee "
            "out of the ISL's reach (its inverse kinematics fails); use smaller magnitudes")


def plan_load_name(index: int) -> str:
    from acquisition.protocol import LOAD_NAMES

    return LOAD_NAMES[int(index)]


@dataclass
class PreparedSimulation:
    """A session ready to run: the rig (a :class:`SimulatedRig`, or a calibration session's rig)
    and the three metadata records, the start and the block size."""

    rig: Any
    session: dict[str, Any]
    calibration: dict[str, Any]
    truth: dict[str, Any]
    start_ns: int
    block_samples: int
    rate_hz: float


def _linkage(opts: SimulationOptions) -> tuple[ISLCalibration | None, dict[str, Any] | None]:
    """The physical linkage (None: the drawing) and the lab's ``calibration["isl"]`` (None: the
    drawing, without a linkage record)."""
    if opts.isl_seed is None and opts.isl_calibration is None:
        return None, None
    from acquisition.isl_tolerance import believed_isl_record, true_calibration

    return true_calibration(opts.isl_seed), believed_isl_record(opts.isl_seed, opts.isl_calibration)


def prepare_simulation(opts: SimulationOptions) -> PreparedSimulation:
    """Validate the options and build the rig and the metadata (nothing is written)."""
    from kneerig.version import __version__

    check_bounds(opts)
    period_ns = int(round(1e9 / opts.rate_hz))
    if abs(period_ns * opts.rate_hz - 1e9) > 1e-6 * 1e9:
        raise BadInputError(f"--rate {opts.rate_hz} Hz has no integer-ns period")
    block_samples = int(round(opts.block_s * opts.rate_hz))
    if opts.noise not in ("paper", "none"):
        raise BadInputError(f"--noise must be paper or none, got {opts.noise!r}")
    if not (math.isfinite(opts.nonlinearity) and 0 <= opts.nonlinearity <= 1):
        raise BadInputError(f"--nonlinearity must be in [0, 1], got {opts.nonlinearity}")
    if opts.seed < 0:
        raise BadInputError(f"--seed must be >= 0, got {opts.seed}")
    specimen = opts.specimen or SpecimenProperties.paper()
    noise = NoiseModel.paper(nonlinearity=opts.nonlinearity) if opts.noise == "paper" else NoiseModel.none()
    start_dt = session_start(opts)
    start_ns = int(start_dt.timestamp()) * 1_000_000_000
    calibration_isl = isl_mod.default_calibration()
    true_isl, believed_isl = _linkage(opts)
    load_cell = LoadCellModel.default()
    theta_eq = to_rad(np.asarray(isl_mod.DEFAULT_THETA_EQ_DEG))
    # independent streams, so the samples do not depend on how the run is cut into pieces
    pot_seq, bridge_seq, load_seq = np.random.SeedSequence(opts.seed).spawn(3)
    rng = (np.random.default_rng(pot_seq), np.random.default_rng(bridge_seq))
    rig = SimulatedRig(specimen=specimen, isl=true_isl or calibration_isl, load_cell=load_cell, noise=noise,
                       preload_N=opts.plan.preload_N, rate_hz=opts.rate_hz, rng=rng,
                       theta_eq=theta_eq)
    rig.draw_loads(opts.plan, np.random.default_rng(load_seq))
    _check_reach(rig, opts.plan)
    session = {
        "format": records.FORMAT_VERSION,
        "specimen_id": specimen.specimen_id,
        "knee_side": "right",
        "flexion_deg": 0.0,
        "operator": opts.operator,
        "date": start_dt.isoformat(),
        "start_ns": start_ns,
        "software_version": f"kneerig {__version__}",
        "sample_rate_Hz": float(opts.rate_hz),
        "period_ns": period_ns,
        "block_samples": block_samples,
        "simulated": True,
        "protocol": opts.plan.to_dict(),
        # what the lab measured or assumed about the specimen (not the hidden true stiffness):
        # the ACL attachment sites and stiffness and the cartilage contact points and stiffness
        "specimen": {key: value for key, value in specimen.to_dict().items()
                     if key in ("acl", "cartilage")},
    }
    calibration = {
        "format": records.CALIBRATION_FORMAT,
        "isl": believed_isl or calibration_isl.to_calibration(),
        "load_cell": load_cell.to_calibration(),
    }
    truth = {
        "format": records.TRUTH_FORMAT,
        "seed": int(opts.seed),
        "noise": noise.to_dict(),
        "specimen": specimen.to_dict(),
        "K_joint_rad": {s: rig.K[s].tolist() for s in (SERIES_INTACT, SERIES_ACL_CUT)},
        "K_acl_rad": specimen.k_acl().tolist(),
        "K_layer_rad": specimen.k_layer().tolist(),
        "T_femur_eq": {s: rig.T_eq[s].tolist() for s in (SERIES_INTACT, SERIES_ACL_CUT)},
        "acl_pretension_N": ACL_PRETENSION_N,
        "preload_wrench_femoral": rig.preload.tolist(),
        "theta_eq_rad": theta_eq.tolist(),
        "loads": rig.loads_to_dict(),
    }
    if opts.isl_seed is not None:  # the physical linkage (absent: built exactly to the drawing)
        from acquisition.isl_tolerance import truth_record

        truth["isl"] = truth_record(opts.isl_seed)
    return PreparedSimulation(rig=rig, session=session, calibration=calibration, truth=truth,
                              start_ns=start_ns, block_samples=block_samples, rate_hz=opts.rate_hz)


__all__ = ["NoiseModel", "SimulatedRig", "SimulationOptions", "PreparedSimulation",
           "prepare_simulation", "check_bounds", "check_disk_space", "projected_recording_bytes",
           "n_applied_loads", "MAX_BLOCK_S", "MAX_PHASE_S", "MAX_SESSION_S", "DEFAULT_START", "ACL_PRETENSION_N"]
