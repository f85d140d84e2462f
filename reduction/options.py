"""The reduction's options, defined once (numpy-free: the command line imports this at start-up).

Each field is the source of its default, its CLI flag, its bounds and its help text
(:func:`kneerig.options.option`). :class:`MeasureOptions` (segmentation and measurement),
:class:`IdentifyOptions` (every parameter of an identification, recorded in the result) and
:class:`ReplayOptions` (``kneerig replay``'s numeric options). The baseline and the read window
default to the protocol's own (:class:`acquisition.protocol.ProtocolPlan`): the reduction reads
the baseline and the window the protocol wrote.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from acquisition.protocol import MAX_PHASE_S, ProtocolPlan
from kneerig.argtypes import bounded_float, positive_float
from kneerig.errors import BadInputError, OptionError
from kneerig.options import default_of, option, same_option

METHODS = ("paper", "lsq")

# ranges of the numeric options: a window or baseline up to a day (a protocol phase's limit),
# thresholds and assumed diagonals up to what an ISL can move (100 mm, 90 deg), creep rates
# up to 1000 per s; outside them a value cannot be meant and is refused in one line
_seconds = bounded_float(0.0, MAX_PHASE_S, unit="s")
_positive_seconds = bounded_float(0.0, MAX_PHASE_S, unit="s", lo_open=True)
_mm = bounded_float(0.0, 100.0, unit="mm")
_deg = bounded_float(0.0, 90.0, unit="deg")
_rate = bounded_float(0.0, 1000.0, lo_open=True)

_CREEP_HELP = ("a read window is still creeping when its slope exceeds this and its drift exceeds "
               "the repeat scatter and the noise (default: {default} UNIT)")


@dataclass(frozen=True, slots=True)
class MeasureOptions:
    """Parameters of segmentation and measurement (all times in s).

    Attributes
    ----------
    window_s : (float, float)
        Read window after the load was applied (paper: 20-30 s).
    baseline_s : float
        Length of the baseline just before the load was applied.
    creep_mm_per_s, creep_deg_per_s : float
        A read window whose fitted slope exceeds these (any dof) and whose drift over the window
        exceeds the repeat scatter (and 4 standard errors, when they can be estimated) is flagged
        as still creeping (:func:`reduction.measure._flag_creep`).
    """

    window_s: tuple[float, float] = option(
        default_of(ProtocolPlan, "read_window_s"), flag="--window-s", type=_seconds, nargs=2,
        metavar=("START", "END"),
        help="read window after the load was applied, s (default: {default}); it must end before "
             "the load is removed")
    baseline_s: float = option(
        default_of(ProtocolPlan, "baseline_s"), flag="--baseline-s", type=_positive_seconds,
        metavar="S",
        help="baseline length just before each load, s (default: {default}); it must hold no other "
             "load's application or removal")
    creep_mm_per_s: float = option(0.01, flag="--creep-mm-per-s", type=_rate, metavar="R",
                                   help=_CREEP_HELP.replace("UNIT", "mm/s"))
    creep_deg_per_s: float = option(0.01, flag="--creep-deg-per-s", type=_rate, metavar="R",
                                    help=_CREEP_HELP.replace("UNIT", "deg/s"))

    def __post_init__(self) -> None:
        w0, w1 = (float(x) for x in self.window_s)
        if not (math.isfinite(w0) and math.isfinite(w1) and 0 <= w0 < w1):
            raise OptionError("window_s", f"must be two numbers 0 <= start < end, got {w0:g} {w1:g}")
        if not (math.isfinite(self.baseline_s) and self.baseline_s > 0):
            raise OptionError("baseline_s", f"must be > 0, got {self.baseline_s:g}")
        for name in ("creep_mm_per_s", "creep_deg_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise OptionError(name, f"must be > 0, got {v:g}")
        object.__setattr__(self, "window_s", (w0, w1))


@dataclass(frozen=True, slots=True)
class IdentifyOptions:
    """Every parameter of an identification (recorded in the result's provenance)."""

    method: str = option("paper", flag="--method", choices=METHODS,
                         help="paper: threshold + eq 14 + F U^-1; lsq: SPD least squares with SEs")
    window_s: tuple[float, float] = same_option(MeasureOptions, "window_s")
    baseline_s: float = same_option(MeasureOptions, "baseline_s")
    threshold_mm: float = option(0.5, flag="--threshold-mm", type=_mm, metavar="MM",
                                 help="off-diagonal |u| below this is set to 0 (0 disables; default: {default})")
    threshold_deg: float = option(0.5, flag="--threshold-deg", type=_deg, metavar="DEG",
                                  help="off-diagonal |theta| below this is set to 0 (0 disables; default: {default})")
    assume_diagonal_mm: float = option(
        0.5, flag="--assume-diagonal-mm", type=_mm, metavar="MM",
        help="a translation diagonal below the resolution is set to this (0: keep; default: {default})")
    assume_diagonal_deg: float = option(
        0.5, flag="--assume-diagonal-deg", type=_deg, metavar="DEG",
        help="a rotation diagonal below the resolution is set to this (0: keep; default: {default})")
    creep_mm_per_s: float = same_option(MeasureOptions, "creep_mm_per_s")
    creep_deg_per_s: float = same_option(MeasureOptions, "creep_deg_per_s")
    calibration_file: str | None = None
    geometry_file: str | None = None
    validate_crcs: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise OptionError("method", f"must be one of {', '.join(METHODS)}, got {self.method!r}")
        for name in ("threshold_mm", "threshold_deg", "assume_diagonal_mm", "assume_diagonal_deg"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise OptionError(name, f"must be >= 0, got {v:g}")

    def measure_options(self) -> MeasureOptions:
        return MeasureOptions(window_s=self.window_s, baseline_s=self.baseline_s,
                              creep_mm_per_s=self.creep_mm_per_s, creep_deg_per_s=self.creep_deg_per_s)

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "window_s": list(self.window_s),
            "baseline_s": self.baseline_s,
            "threshold_mm": self.threshold_mm,
            "threshold_deg": self.threshold_deg,
            "assume_diagonal_mm": self.assume_diagonal_mm,
            "assume_diagonal_deg": self.assume_diagonal_deg,
            "creep_mm_per_s": self.creep_mm_per_s,
            "creep_deg_per_s": self.creep_deg_per_s,
            "calibration_file": self.calibration_file,
            "geometry_file": self.geometry_file,
            "validate_crcs": self.validate_crcs,
        }


MAX_EXAGGERATION = 1000.0


@dataclass(frozen=True, slots=True)
class ReplayOptions:
    """``kneerig replay``'s numeric options (the drawing and display rates, the baseline)."""

    exaggerate: float = option(
        10.0, flag="--exaggerate", type=bounded_float(0.0, MAX_EXAGGERATION, lo_open=True),
        metavar="X",
        help=f"exaggeration of the drawn tibial motion (> 0 to {MAX_EXAGGERATION:g}; "
             "default: {default}): the tibia is drawn at T_eq pose(X q) and the ISL linkage at "
             "the posture that reaches it (inverse kinematics from the joint angles exaggerated X "
             "times). Where an exaggerated pose is beyond the ISL's reach, the linkage is drawn at "
             "those exaggerated joint angles instead, so its end does not meet the drawn tibia; "
             "replay says for how many poses (a smaller X reaches more)")
    series_rate_hz: float = option(
        100.0, flag="--series-rate-hz", type=positive_float, metavar="HZ",
        help="display rate of the volts, q and wrench series: bin means over 1/HZ s "
             "(default: {default}; a rate at or above the sample rate logs every sample)")
    scene_rate_hz: float = option(
        10.0, flag="--scene-rate-hz", type=positive_float, metavar="HZ",
        help="rate of the 3D scene, drawn from every n-th logged series row (so at "
             "most the series rate; default: {default})")
    baseline_s: float = same_option(
        MeasureOptions, "baseline_s",
        help="baseline before a series' first load that defines its equilibrium "
             f"(> 0 to {MAX_PHASE_S:g} s; default: {{default}}, as identify)")


@dataclass(frozen=True, slots=True)
class LaxityOptions:
    """``kneerig laxity``: the small-load range of the tangent stiffness (the paper's magnitudes,
    55 N and 3 N m) and the flexion grouping; the one definition of their defaults."""

    max_force_N: float = option(
        55.0, flag="--max-force-N", type=bounded_float(0.0, 1e6, unit="N", lo_open=True),
        metavar="N", help="small-load range for forces (the paper's; default: {default} N)")
    max_moment_Nm: float = option(
        3.0, flag="--max-moment-Nm", type=bounded_float(0.0, 1e4, unit="N m", lo_open=True),
        metavar="NM", help="small-load range for moments (the paper's; default: {default} N m)")
    flexion_tolerance_deg: float = option(
        5.0, flag="--flexion-tolerance-deg", type=bounded_float(0.0, 90.0, unit="deg", lo_open=True),
        metavar="DEG", help="trials within this of each other are one flexion angle "
                            "(default: {default})")

