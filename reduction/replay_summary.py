"""What a replay logged (shared by the replay of a kneerig recording and of an imported one)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ReplaySummary:
    """What a replay logged."""

    n_samples: int = 0
    n_rows: int = 0
    series_rate_Hz: float | None = None
    decimation: str = ""
    n_events: int = 0
    duration_s: float = 0.0
    scene_frames: int = 0
    scene_unreached: int = 0
    references: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


__all__ = ["ReplaySummary"]
