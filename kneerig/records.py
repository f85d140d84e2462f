"""The records every stage speaks: topic and metadata names, sample blocks, protocol events.

The acquisition stage produces them, :mod:`recordings.recording_format` encodes them in MCAP
(protobuf), the readers hand them back. ``recordings/README.md`` documents the format.

Arrays
------
``SampleBlock.volts``: shape ``(n_samples, n_channels)``, float64, volts; rows in time order.
Times are integer nanoseconds since the Unix epoch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

FORMAT_VERSION = "kneerig.recording.v1"
CALIBRATION_FORMAT = "kneerig.calibration.v1"  # the calibration record's "format"
TRUTH_FORMAT = "kneerig.simulation_truth.v1"  # the simulation_truth record's "format"
TOPIC_ISL = "/isl/potentiometers"
TOPIC_LOADCELL = "/loadcell/bridges"
TOPIC_EVENTS = "/protocol/events"
SAMPLE_TOPICS = (TOPIC_ISL, TOPIC_LOADCELL)

# MCAP metadata record names; each record's map holds one key, "json", a JSON document.
METADATA_SESSION = "session"
METADATA_CALIBRATION = "calibration"
METADATA_SIMULATION_TRUTH = "simulation_truth"  # simulator only; the reduction never reads it
METADATA_JSON_KEY = "json"

# channel metadata keys (MCAP channel.metadata, string -> string)
CHANNEL_NAMES_KEY = "channel_names"  # comma-separated, one per column
CHANNEL_UNITS_KEY = "units"  # comma-separated, one per column
CHANNEL_DEVICE_KEY = "device"  # "isl" | "load_cell" | "protocol"

EVENT_KINDS = (
    "session_start",
    "series_start",
    "series_end",
    "acl_cut",
    "load_applied",
    "load_removed",
    "session_end",
)
SERIES_NAMES = ("intact", "acl_cut")
END_STATUSES = ("completed", "aborted", "failed")



# --------------------------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SampleBlock:
    """One decoded block: ``volts`` has shape ``(n_samples, n_channels)``, float64, volts."""

    sequence: int
    t0_ns: int
    period_ns: int
    volts: np.ndarray

    def __post_init__(self) -> None:
        if self.volts.ndim != 2:
            raise ValueError(f"volts must be (n_samples, n_channels), got shape {self.volts.shape}")
        if self.period_ns <= 0:
            raise ValueError(f"period_ns must be positive, got {self.period_ns}")
        if self.sequence < 0:
            raise ValueError(f"sequence must be >= 0, got {self.sequence}")

    @property
    def n_samples(self) -> int:
        return int(self.volts.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.volts.shape[1])

    def times_ns(self) -> np.ndarray:
        """Sample times, shape ``(n_samples,)``, int64 ns."""
        return self.t0_ns + self.period_ns * np.arange(self.n_samples, dtype=np.int64)


@dataclass(frozen=True, slots=True)
class ProtocolEvent:
    """One protocol event (see ``EVENT_KINDS``)."""

    t_ns: int
    kind: str
    series: str = ""
    load_index: int = -1
    repeat: int = -1
    nominal_wrench: tuple[float, ...] = ()
    status: str = ""
    reason: str = ""

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {self.kind!r}; expected one of {EVENT_KINDS}")
        if self.series not in ("", *SERIES_NAMES):
            raise ValueError(f"unknown series {self.series!r}")
        if not -1 <= self.load_index <= 5:
            raise ValueError(f"load_index must be -1..5, got {self.load_index}")
        if self.nominal_wrench and len(self.nominal_wrench) != 6:
            raise ValueError(f"nominal_wrench needs 6 values, got {len(self.nominal_wrench)}")
        if self.status not in ("", *END_STATUSES):
            raise ValueError(f"unknown session_end status {self.status!r}")


def session_start_ns(session: Any, first_sample_ns: int | None = None) -> int | None:
    """The session start, int ns since the epoch: the session record's ``start_ns``, else
    ``first_sample_ns`` (the time of the first sample, or None when it is not known either).

    The one rule for every reader (check, info, measure, replay, the API, the rerun inspection):
    a ``start_ns`` that is missing, or is not a whole number, falls back to ``first_sample_ns``.
    """
    if isinstance(session, dict):
        try:
            return int(session["start_ns"])
        except (KeyError, TypeError, ValueError, OverflowError):
            pass
    return None if first_sample_ns is None else int(first_sample_ns)


__all__ = ["FORMAT_VERSION", "CALIBRATION_FORMAT", "TRUTH_FORMAT", "TOPIC_ISL", "TOPIC_LOADCELL", "TOPIC_EVENTS",
           "SAMPLE_TOPICS", "METADATA_SESSION", "METADATA_CALIBRATION", "METADATA_SIMULATION_TRUTH",
           "METADATA_JSON_KEY", "CHANNEL_NAMES_KEY", "CHANNEL_UNITS_KEY", "CHANNEL_DEVICE_KEY", "EVENT_KINDS",
           "SERIES_NAMES", "END_STATUSES", "SampleBlock", "ProtocolEvent", "session_start_ns"]
