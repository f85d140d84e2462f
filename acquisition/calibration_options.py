"""``kneerig simulate-calibration``'s options, defined once (numpy-free: the command line imports
this at start-up); seed, rate, noise, block length and the linkage come from
:class:`acquisition.options.SimulationOptions`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from acquisition.options import SimulationOptions
from kneerig.argtypes import bounded_float, bounded_int
from kneerig.options import option, same_option

FIXTURE_STATIONS = 200
"""Docking stations of the calibration jig (:func:`acquisition.isl_tolerance.fixture_poses`)."""
MIN_FIT_POSES = 12
"""Fewest stations in the fit: 72 equations for at most 36 identifiable parameters (twice over)."""
HOLDOUT_EVERY = 5
"""Every 5th station (the 5th, 10th, ...) is held out of the fit to validate it."""
MIN_HOLDOUT_POSES = 3
"""Fewest stations held out of the fit."""
MIN_POSES = MIN_FIT_POSES + MIN_HOLDOUT_POSES
"""Fewest stations ``kneerig calibrate`` accepts (6 poses are the bare minimum of 36 unknowns)."""
MAX_STATION_S = 3600.0


@dataclass
class CalibrationSessionOptions:
    """Options of ``kneerig simulate-calibration`` (checked by
    :func:`acquisition.calibration_session.prepare_calibration_session`)."""

    poses: int = option(
        40, flag="--poses", type=bounded_int(1, FIXTURE_STATIONS), metavar="N",
        help=f"fixture stations visited, the jig's first N of {FIXTURE_STATIONS} (kneerig "
             f"calibrate needs at least {MIN_POSES}: {MIN_FIT_POSES} to fit, every "
             f"{HOLDOUT_EVERY}th held out; "
             "default: {default})")
    seed: int = same_option(SimulationOptions, "seed")
    isl_seed: int | None = same_option(
        SimulationOptions, "isl_seed",
        help="the physical ISL being calibrated: linkage S (the same S as simulate --isl-seed); "
             "default: {default}: a linkage built exactly to the drawing, whose session "
             "calibrate refuses (it names no linkage)")
    rate_hz: float = same_option(SimulationOptions, "rate_hz")
    noise: str = same_option(SimulationOptions, "noise",
                             help="paper: simulate's potentiometer ADC (12 bit, 0.6 LSB noise); "
                                  "none: exact volts")
    station_s: float = option(
        1.0, flag="--station-s", type=bounded_float(0.0, MAX_STATION_S, unit="s", lo_open=True),
        metavar="S", help="time docked at each station, s; calibrate averages its samples "
                          "(at least 2 samples; default: {default})")
    move_s: float = option(
        0.5, flag="--move-s", type=bounded_float(0.0, MAX_STATION_S, unit="s"), metavar="S",
        help="time moving between stations, s (default: {default})")
    block_s: float = same_option(SimulationOptions, "block_s")
    fixture_name: str | None = None  # --fixture FILE: its name and poses
    fixture: Any = None  # (n, 4, 4) poses of a --fixture file
    start: str | None = None
    operator: str = "simulator"
