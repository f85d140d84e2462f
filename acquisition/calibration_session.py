"""The simulated ISL calibration session: the linkage's end docked at known fixture stations.

A calibration session (written by :func:`recordings.calibration_cli.write_calibration_session`)
is an ordinary kneerig recording (``recordings/CALIBRATION.md``): the same
topics (potentiometers; the unloaded load cell), ``session_start``/``session_end`` events, the
``calibration`` record (what the lab believes: the drawing) and ``simulation_truth`` (the
physical linkage). New: ``session["kind"] = "isl_calibration"`` and ``session["isl_fixture"]``,
the fixture's name and its stations ``[{"station", "T_femur_tibia" (4x4 mm), "t_start_ns",
"t_end_ns"}]`` (the docked window of each station, end exclusive).

Timeline: from the equilibrium posture the linkage moves to station 0 in ``move_s`` (a smooth
joint-space path), is docked ``station_s``, moves to station 1, ... Arrays: joint variables
``(n, 6)`` rad, volts ``(n, 6)`` V, poses ``(n, 4, 4)`` mm.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from acquisition import isl as isl_mod
from acquisition.calibration_options import CalibrationSessionOptions
from acquisition.devices import BRIDGE_CHANNEL_NAMES, POT_CHANNEL_NAMES, LoadCellModel, default_bridge_adc
from acquisition.isl import ADC, ISLCalibration
from acquisition.isl_calibration_file import FIXTURE_FORMAT
from acquisition.protocol import MAX_RATE_HZ, MAX_SEED, Msg
from acquisition.simulate import DEFAULT_START, PreparedSimulation
from kneerig import records as rf
from kneerig.conventions import to_rad
from kneerig.errors import BadInputError, CalibrationError

SESSION_KIND = "isl_calibration"
FIXTURE_KEY = "isl_fixture"


class CalibrationRig:
    """A rig whose ISL end visits fixture stations (implements the engine's ``acquire``)."""

    pot_channel_names = POT_CHANNEL_NAMES
    bridge_channel_names = BRIDGE_CHANNEL_NAMES

    def __init__(self, *, isl: ISLCalibration, theta_stations: np.ndarray, theta_start: np.ndarray,
                 move_n: int, hold_n: int, pot_adc: ADC | None, bridge_adc: ADC | None,
                 load_cell: LoadCellModel, rng: tuple[np.random.Generator, np.random.Generator]) -> None:
        self.isl = isl
        self.targets = np.asarray(theta_stations, dtype=float)
        self.starts = np.vstack([theta_start[None, :], self.targets[:-1]])
        self.move_n, self.hold_n = int(move_n), int(hold_n)
        self.pot_adc, self.bridge_adc = pot_adc, bridge_adc
        self.load_cell = load_cell
        self.rng = rng
        self.k = 0

    @property
    def n_samples(self) -> int:
        return self.targets.shape[0] * (self.move_n + self.hold_n)

    def theta(self, idx: np.ndarray) -> np.ndarray:
        """Joint variables ``(n, 6)`` at sample indices ``idx`` ``(n,)``."""
        per = self.move_n + self.hold_n
        station = np.minimum(idx // per, self.targets.shape[0] - 1)
        s = np.clip((idx - station * per) / max(self.move_n, 1), 0.0, 1.0)
        if self.move_n == 0:
            s = np.ones_like(s)
        s = s * s * (3.0 - 2.0 * s)  # smooth start and stop
        a, b = self.starts[station], self.targets[station]
        return a + (b - a) * s[:, None]

    def acquire(self, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
        idx = np.arange(self.k, self.k + n_samples)
        self.k += n_samples
        pot = self.isl.potentiometers.volts_from_theta(self.theta(idx))
        if self.pot_adc is not None:
            pot = self.pot_adc.sample(pot, self.rng[0])
        bridge = np.repeat(self.load_cell.zero_V[None, :], n_samples, axis=0)  # unloaded
        if self.bridge_adc is not None:
            bridge = self.bridge_adc.sample(bridge, self.rng[1])
        return pot, bridge

    # the load protocol's actions do not occur in a calibration session
    def begin_series(self, series: str) -> None:
        raise BadInputError("a calibration session has no series")

    def apply_load(self, load_index: int, repeat: int, nominal_wrench: np.ndarray) -> None:
        raise BadInputError("a calibration session applies no loads")

    def remove_load(self) -> None:
        raise BadInputError("a calibration session applies no loads")

    def cut_acl(self) -> None:
        raise BadInputError("a calibration session has no ACL")


@dataclass
class PreparedCalibrationSession(PreparedSimulation):
    """A prepared simulation whose rig is a :class:`CalibrationRig`, with its own plan."""

    def plan(self) -> list[Msg]:
        period_ns = int(round(1e9 / self.rate_hz))
        return [Msg("session_start"),
                Msg("acquire", {"seconds": self.rig.n_samples * period_ns / 1e9, "phase": "stations"})]


def prepare_calibration_session(opts: CalibrationSessionOptions, *,
                                true_isl: ISLCalibration | None = None) -> PreparedCalibrationSession:
    """Check the options, reach every station with the physical linkage, build the metadata.

    ``true_isl`` replaces the physical linkage of ``opts.isl_seed`` (tests: a faulty instrument).

    Raises
    ------
    BadInputError
        Bad options.
    CalibrationError
        A fixture station outside the linkage's workspace (not reached within its
        potentiometers' travel).
    """
    from acquisition.isl_tolerance import (FIXTURE_NAME, believed_isl_record, fixture_poses,
                                           station_angles, true_calibration, truth_record)
    from kneerig.version import __version__

    rate = opts.rate_hz
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 1.0 <= rate <= MAX_RATE_HZ):
        raise BadInputError(f"--rate {rate!r} Hz: allowed 1 to {MAX_RATE_HZ:g} Hz")
    period_ns = int(round(1e9 / rate))
    if abs(period_ns * rate - 1e9) > 1e-3:
        raise BadInputError(f"--rate {rate:g} Hz has no integer-ns period")
    if not (isinstance(opts.seed, int) and 0 <= opts.seed <= MAX_SEED):
        raise BadInputError(f"--seed {opts.seed!r}: allowed 0 to {MAX_SEED}")
    for name in ("station_s", "move_s", "block_s"):
        v = getattr(opts, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise BadInputError(f"--{name.replace('_', '-')} {v!r}: not a finite number of seconds")
    hold_n = int(round(opts.station_s * rate))
    move_n = int(round(opts.move_s * rate))
    block_samples = int(round(opts.block_s * rate))
    if hold_n < 2:
        raise BadInputError(f"--station-s {opts.station_s:g} s is {hold_n} sample(s) at {rate:g} Hz; "
                            "each station needs at least 2 (its mean and its scatter)")
    if block_samples < 1:
        raise BadInputError(f"--block-s {opts.block_s:g} s is less than one sample at {rate:g} Hz")
    if opts.noise not in ("paper", "none"):
        raise BadInputError(f"--noise must be paper or none, got {opts.noise!r}")
    if opts.fixture is not None:
        poses = np.asarray(opts.fixture, dtype=float)
        name = opts.fixture_name or "fixture file"
    else:
        poses, name = fixture_poses(opts.poses), FIXTURE_NAME
    physical = true_isl if true_isl is not None else true_calibration(opts.isl_seed)
    theta, ok = station_angles(physical, poses)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise CalibrationError(
            f"fixture station {k} is outside the ISL's workspace (the linkage cannot dock there "
            f"within its potentiometers' travel); {int((~ok).sum())} of {ok.size} stations are")
    start_dt = _dt.datetime.fromisoformat(opts.start or DEFAULT_START)
    if start_dt.tzinfo is None:
        start_dt = start_dt.replace(tzinfo=_dt.timezone.utc)
    start_ns = int(start_dt.timestamp()) * 1_000_000_000
    noisy = opts.noise == "paper"
    pot_seq, bridge_seq = np.random.SeedSequence(opts.seed).spawn(2)
    load_cell = LoadCellModel.default()
    rig = CalibrationRig(isl=physical, theta_stations=theta,
                         theta_start=to_rad(np.asarray(isl_mod.DEFAULT_THETA_EQ_DEG)),
                         move_n=move_n, hold_n=hold_n,
                         pot_adc=isl_mod.default_pot_adc() if noisy else None,
                         bridge_adc=default_bridge_adc() if noisy else None, load_cell=load_cell,
                         rng=(np.random.default_rng(pot_seq), np.random.default_rng(bridge_seq)))
    per = move_n + hold_n
    stations = [{"station": k, "T_femur_tibia": poses[k].tolist(),
                 "t_start_ns": start_ns + (k * per + move_n) * period_ns,
                 "t_end_ns": start_ns + (k + 1) * per * period_ns} for k in range(poses.shape[0])]
    session = {
        "format": rf.FORMAT_VERSION,
        "kind": SESSION_KIND,
        "operator": opts.operator,
        "date": start_dt.isoformat(),
        "start_ns": start_ns,
        "software_version": f"kneerig {__version__}",
        "sample_rate_Hz": float(rate),
        "period_ns": period_ns,
        "block_samples": block_samples,
        "simulated": True,
        FIXTURE_KEY: {"format": FIXTURE_FORMAT, "name": name, "station_s": float(opts.station_s),
                      "move_s": float(opts.move_s), "stations": stations},
    }
    isl_record = (believed_isl_record(opts.isl_seed) if opts.isl_seed is not None
                  else isl_mod.default_calibration().to_calibration())
    calibration = {"format": rf.CALIBRATION_FORMAT, "isl": isl_record,
                   "load_cell": load_cell.to_calibration()}
    truth: dict[str, Any] = {"format": rf.TRUTH_FORMAT, "seed": int(opts.seed),
                             "noise": {"name": opts.noise,
                                       "pot_adc": rig.pot_adc.to_dict() if noisy else None},
                             "theta_stations_rad": theta.tolist()}
    if true_isl is not None:
        truth["isl"] = {"isl_seed": None, "calibration": true_isl.to_calibration()}
    elif opts.isl_seed is not None:
        truth["isl"] = truth_record(opts.isl_seed)
    return PreparedCalibrationSession(rig=rig, session=session, calibration=calibration, truth=truth,
                                      start_ns=start_ns, block_samples=block_samples, rate_hz=rate)


__all__ = ["CalibrationRig", "PreparedCalibrationSession", "prepare_calibration_session",
           "SESSION_KIND", "FIXTURE_KEY"]
