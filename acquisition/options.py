"""``kneerig simulate``'s options, defined once (numpy-free: the command line imports this at
start-up). Each field is the source of its default, CLI flag, bounds and help
(:func:`kneerig.options.option`); the protocol's timing comes from
:class:`acquisition.protocol.ProtocolPlan`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from acquisition.protocol import MAX_BLOCK_S, MAX_RATE_HZ, MAX_SEED, ProtocolPlan
from kneerig.argtypes import bounded_float, bounded_int
from kneerig.options import option

MIN_SPEED, MAX_SPEED = 0.01, 100.0
"""Slowest and fastest ``--speed`` of a ``--realtime`` simulation (at the slowest a 1-hour
session takes 100 hours; a pace near 0 would ask for sleeps beyond the platform's clock)."""

if TYPE_CHECKING:  # pragma: no cover
    from acquisition.specimen import SpecimenProperties


@dataclass
class SimulationOptions:
    """Options of ``kneerig simulate`` (validated by :func:`acquisition.simulate.prepare_simulation`)."""

    seed: int = option(0, flag="--seed", type=bounded_int(0, MAX_SEED),
                       help=f"random seed, 0 to {MAX_SEED}")
    rate_hz: float = option(1000.0, flag="--rate", type=bounded_float(1.0, MAX_RATE_HZ, unit="Hz"),
                            metavar="HZ", help="sampling rate, 1 Hz to 1 MHz with a whole-ns period")
    noise: str = option("paper", flag="--noise", choices=("paper", "none"),
                        help="paper: realistic sensors and specimen; none: ideal, for exact checks")
    block_s: float = option(
        0.5, flag="--block-s", type=bounded_float(0.0, MAX_BLOCK_S, unit="s", lo_open=True),
        metavar="S",
        help=f"sample block length, one sample to {MAX_BLOCK_S:g} s (the file is flushed at "
             f"least every {MAX_BLOCK_S:g} s; default: {{default}})")
    realtime: bool = False
    speed: float = option(
        1.0, flag="--speed", type=bounded_float(MIN_SPEED, MAX_SPEED), metavar="X",
        help=f"with --realtime: pace the session at X times real time, {MIN_SPEED:g} to "
             f"{MAX_SPEED:g} "
             "(a simulated session: demonstrations, operator training, tests; the recording is "
             "the same whatever the pace); default: {default}")
    nonlinearity: float = option(0.0, flag="--nonlinearity", type=bounded_float(0.0, 1.0),
                                 metavar="NONLINEARITY", help="mild stiffening beta, 0 to 1")
    isl_seed: int | None = option(
        None, flag="--isl-seed", type=bounded_int(0, MAX_SEED), metavar="S",
        help="the physical ISL: linkage S (serial SIM-ISL-S), off its drawing by the drawing's "
             "tolerances (the same S in simulate-calibration is the same linkage; the recording's "
             "calibration record keeps the drawing, or --calibration, never the truth; with "
             "--noise none: ideal sensors on linkage S); default: {default}: a linkage built exactly "
             "to the drawing, a perfect instrument (no linkage record in the recording)")
    plan: ProtocolPlan = field(default_factory=ProtocolPlan)
    isl_calibration: Any = None  # a loaded acquisition.isl_calibration_file.ISLCalibrationFile
    specimen: SpecimenProperties | None = None
    start: str | None = None  # ISO 8601; default DEFAULT_START (or the clock with realtime)
    operator: str = "simulator"
