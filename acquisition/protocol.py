"""The test protocol as a plan: a sequence of messages the engine executes (Bluesky style).

A plan is data (:class:`ProtocolPlan`, written into the ``session`` record's ``protocol``) plus
a generator of :class:`Msg` commands (:func:`generate_plan`). The engine
(:mod:`acquisition.engine`) runs the commands against a :class:`~acquisition.devices.Rig`,
writes the events and the samples. The plan knows nothing about files or devices.

Timeline of the paper's protocol (defaults)::

    session_start
    for series in (intact, acl_cut):
        [acl_cut event, before the acl_cut series]
        series_start; settle settle_s (preload 89 N +x on; the equilibrium establishes)
        for load in fx, fy, fz, mx, my, mz:            # one at a time
            for repeat in 0..repeats-1:
                baseline baseline_s; load_applied; hold hold_s; load_removed; recovery recovery_s
        series_end
    session_end

The reduction reads the baseline as the ``baseline_s`` seconds before each ``load_applied`` and
the loaded pose 20-30 s after it (``read_window_s``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

from kneerig.argtypes import bounded_float, bounded_int
from kneerig.conventions import WRENCH_NAMES
from kneerig.errors import BadInputError, OptionError
from kneerig.options import option

LOAD_NAMES = WRENCH_NAMES  # the one list (kneerig.conventions)

# bounds of simulate's options (plain numbers: the command line imports them at start-up)
MAX_BLOCK_S = 2.0
"""Longest sample block: the writer flushes at least every 2 s of acquisition (its default
``flush_interval_s``), which a longer block would defeat."""
MAX_PHASE_S = 86_400.0
"""Longest settle, baseline, hold or recovery phase (one day)."""
MAX_SESSION_S = 7 * 86_400.0
"""Longest session (a week; a specimen does not last that long)."""
MAX_RATE_HZ = 1e6
"""Highest sampling rate (Hz); the lowest is 1 Hz."""
MAX_SEED = 2**63 - 1
"""Largest random seed."""
_phase = bounded_float(0.0, MAX_PHASE_S, unit="s", lo_open=True)


def _paper_magnitudes() -> dict[str, tuple[float, ...]]:
    from kneerig.knee import paper_reference  # the one packaged copy

    doc = paper_reference()
    return {
        "intact": tuple(float(x) for x in doc["intact_series"]["F_diag_inferred"]),
        "acl_cut": tuple(float(x) for x in doc["acl_cut_series"]["F_diag"]),
    }


def paper_preload_N() -> float:
    from kneerig.knee import paper_reference  # the one packaged copy

    doc = paper_reference()
    return float(doc["experiment"]["preload_N"])


@dataclass(frozen=True)
class ProtocolPlan:
    """What the protocol does; validated on construction. Times in s, loads in N and N mm."""

    series: tuple[str, ...] = ("intact", "acl_cut")
    magnitudes: dict[str, tuple[float, ...]] = field(default_factory=_paper_magnitudes)
    load_order: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    repeats: int = option(3, flag="--repeats", type=bounded_int(1, 10**9),
                          help="repeats per load (default: {default}; the planned loads must fit in a "
                               "quarter of the available memory, about 4 kB each)")
    preload_N: float = field(default_factory=paper_preload_N)
    settle_s: float = option(30.0, flag="--settle-s", type=_phase, metavar="S",
                             help="settling at the start of each series")
    baseline_s: float = option(5.0, flag="--baseline-s", type=_phase, metavar="S",
                               help="baseline before each load")
    hold_s: float = option(30.0, flag="--hold-s", type=_phase, metavar="S", help="load hold time")
    recovery_s: float = option(10.0, flag="--recovery-s", type=_phase, metavar="S",
                               help="recovery after each load")
    read_window_s: tuple[float, float] = (20.0, 30.0)

    def __post_init__(self) -> None:
        series = tuple(self.series)
        if not series or len(set(series)) != len(series):
            raise OptionError("series", f"must be distinct names, got {list(series)}")
        for s in series:
            if s not in ("intact", "acl_cut"):
                raise BadInputError(f"unknown series {s!r}; expected intact and/or acl_cut")
        if series == ("acl_cut", "intact"):
            raise BadInputError("the intact series must come before the acl_cut series")
        object.__setattr__(self, "series", series)
        mags = {k: tuple(float(x) for x in v) for k, v in dict(self.magnitudes).items()}
        for s in series:
            if s not in mags or len(mags[s]) != 6:
                raise BadInputError(f"series {s!r} needs 6 load magnitudes")
            if not all(math.isfinite(x) and x > 0 for x in mags[s]):
                raise BadInputError(f"load magnitudes of {s!r} must be positive, got {list(mags[s])}")
        object.__setattr__(self, "magnitudes", mags)
        order = tuple(int(i) for i in self.load_order)
        if not order or any(i not in range(6) for i in order) or len(set(order)) != len(order):
            raise OptionError("load_order", f"must be distinct indices 0..5, got {list(order)}")
        object.__setattr__(self, "load_order", order)
        if int(self.repeats) < 1:
            raise OptionError("repeats", f"must be >= 1, got {self.repeats}")
        for key in ("settle_s", "baseline_s", "hold_s", "recovery_s"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and 0 < value <= MAX_PHASE_S):
                raise OptionError(key, "must be a positive number of seconds up to "
                                    f"{MAX_PHASE_S:g}, got {value!r}")
        if not (math.isfinite(self.preload_N) and self.preload_N >= 0):
            raise OptionError("preload_N", f"must be >= 0 N, got {self.preload_N}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["series"] = list(self.series)
        d["magnitudes"] = {k: list(v) for k, v in self.magnitudes.items()}
        d["load_order"] = list(self.load_order)
        d["read_window_s"] = list(self.read_window_s)
        d["load_names"] = list(LOAD_NAMES)
        d["preload_direction"] = "+x at the tibial origin"
        d["duration_s"] = self.duration_s()
        return d

    def duration_s(self) -> float:
        """Planned acquisition time, s."""
        per_load = self.baseline_s + self.hold_s + self.recovery_s
        per_series = self.settle_s + len(self.load_order) * self.repeats * per_load
        return len(self.series) * per_series


@dataclass(frozen=True, slots=True)
class Msg:
    """One plan command: ``command`` and its arguments.

    Commands: ``session_start``; ``series_start(series)``; ``acl_cut``;
    ``acquire(seconds, phase)``; ``apply_load(series, load_index, repeat, nominal_wrench)``;
    ``remove_load(series, load_index, repeat)``; ``series_end(series)``.
    """

    command: str
    args: dict[str, Any] = field(default_factory=dict)


def generate_plan(plan: ProtocolPlan) -> Iterator[Msg]:
    """The commands of ``plan`` in order (the engine adds ``session_end``)."""
    yield Msg("session_start")
    for series in plan.series:
        if series == "acl_cut":
            yield Msg("acl_cut")
        yield Msg("series_start", {"series": series})
        yield Msg("acquire", {"seconds": plan.settle_s, "phase": "settle"})
        for load_index in plan.load_order:
            magnitude = plan.magnitudes[series][load_index]
            nominal = tuple(magnitude if j == load_index else 0.0 for j in range(6))
            for repeat in range(plan.repeats):
                yield Msg("acquire", {"seconds": plan.baseline_s, "phase": "baseline"})
                yield Msg("apply_load", {"series": series, "load_index": load_index,
                                         "repeat": repeat, "nominal_wrench": nominal})
                yield Msg("acquire", {"seconds": plan.hold_s, "phase": "hold"})
                yield Msg("remove_load", {"series": series, "load_index": load_index,
                                          "repeat": repeat})
                yield Msg("acquire", {"seconds": plan.recovery_s, "phase": "recovery"})
        yield Msg("series_end", {"series": series})


__all__ = ["LOAD_NAMES", "MAX_BLOCK_S", "MAX_PHASE_S", "MAX_SESSION_S", "MAX_RATE_HZ", "MAX_SEED",
           "ProtocolPlan", "Msg", "generate_plan", "paper_preload_N"]
