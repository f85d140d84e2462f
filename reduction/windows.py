"""Exact means of sample volts over time windows, from a stream of sample blocks.

A series' reference pose ``T_eq`` is the pose of the mean potentiometer volts over a window (the
``baseline_s`` before its first load); a load's increment is a read-window mean minus a baseline
mean. Every reader of a recording that needs such a mean (measurement, replay, the API) takes it
from :class:`WindowSum`, fed from :class:`RecentBlocks` (the recent blocks, for a window that
starts before the event that names it arrives) and from the blocks that follow.

A block is ``(seq, t0_ns, period_ns, *volts)``: its sequence number, first sample time and sample
period (int ns), and one or more ``(n_samples, n_channels)`` volt arrays of the same samples
(e.g. ISL and load cell). Sample ``i`` is at ``t0_ns + i * period_ns``; a window holds the samples
with ``t_start_ns <= t < t_end_ns`` (exact integer ranges, no interpolation).

Arrays: ``WindowSum.sums`` one ``(n_channels,)`` per stream, V; ``pieces`` rows
``(t_mid_s, mean of each stream (n_channels,)..., k)``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kneerig.conventions import NS_PER_S

_ONES: dict[int, np.ndarray] = {}


def column_sums(volts: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The sum of each channel of a ``(n_samples, n_channels)`` float64 block, into ``out`` if
    given: one BLAS product with a vector of ones. numpy's axis-0 reduction of a block this
    narrow adds it row by row and costs several times more; the sums agree to rounding."""
    n = volts.shape[0]
    ones = _ONES.get(n)
    if ones is None:
        ones = np.ones(n)
        if n <= 4096:  # the block sizes a recording repeats; a rare long one is not kept
            _ONES[n] = ones
    if out is None:
        return np.dot(ones, volts)
    return np.dot(ones, volts, out=out)


@dataclass(slots=True)
class WindowSum:
    """Sums of each stream's volts over the samples with ``t_start_ns <= t < t_end_ns``.

    Feed blocks in sequence order (:meth:`feed`): a block whose ``seq`` is not above the last one
    that added samples is ignored, so a block met twice (in the ring, then live) counts once.
    With ``keep_pieces`` each block's part is also kept as a piece (its mid time, the mean of
    each stream over it, its sample count): the within-window time series a creep test fits.

    Attributes
    ----------
    n : int
        Samples summed so far.
    expected : int
        Samples the window holds at the first fed block's period (0 before any block).
    """

    t_start_ns: int
    t_end_ns: int
    keep_pieces: bool = False
    sums: list[np.ndarray] = field(default_factory=list)
    n: int = 0
    expected: int = 0
    pieces: list[tuple[Any, ...]] = field(default_factory=list)
    last_seq: int = -(1 << 63)  # below any sequence number (previews count down from -1)

    def feed(self, seq: int, t0_ns: int, period_ns: int, *volts: np.ndarray) -> None:
        """Add the samples of one block that fall inside the window."""
        if seq <= self.last_seq:
            return
        n = volts[0].shape[0]
        i0 = max(0, -((t0_ns - self.t_start_ns) // period_ns))  # ceil((t_start - t0)/period)
        i1 = min(n, -((t0_ns - self.t_end_ns) // period_ns))
        if self.expected == 0:
            self.expected = max(1, -((self.t_start_ns - self.t_end_ns) // period_ns))
        if i1 <= i0:
            return
        self.last_seq = seq
        parts = [column_sums(v[i0:i1]) for v in volts]
        k = i1 - i0
        if self.sums:
            for total, part in zip(self.sums, parts):
                total += part
        else:
            self.sums = [part.copy() for part in parts]
        self.n += k
        if self.keep_pieces:
            t_mid = (t0_ns + period_ns * (i0 + i1 - 1) / 2.0) / NS_PER_S
            self.pieces.append((t_mid, *(p / k for p in parts), k))

    @property
    def complete(self) -> bool:
        """Every sample the window should hold was summed (one may fall on the boundary)."""
        return self.n > 0 and self.n >= self.expected - 1

    def mean(self) -> tuple[np.ndarray, ...]:
        """The mean volts of each stream fed, ``(n_channels,)`` each (needs ``n > 0``)."""
        if self.n == 0:
            raise ValueError("the window holds no samples")
        return tuple(total / self.n for total in self.sums)

    @classmethod
    def over(cls, blocks: Iterable[tuple[Any, ...]], t_start_ns: int, t_end_ns: int, *,
             streams: int = 1) -> WindowSum:
        """The window over ``blocks`` (any order, a block possibly repeated: taken once per
        sequence number, its first occurrence, in sequence order); the first ``streams`` volt
        arrays are summed."""
        unique: dict[int, tuple[Any, ...]] = {}
        for b in blocks:
            unique.setdefault(b[0], b)
        w = cls(t_start_ns, t_end_ns)
        for seq in sorted(unique):
            b = unique[seq]
            w.feed(seq, b[1], b[2], *b[3:3 + streams])
        return w


class RecentBlocks:
    """The blocks of the last ``keep_ns`` of samples, and the windows still open.

    :meth:`add` keeps a block (dropping the ones that ended more than ``keep_ns`` before it
    ended) and feeds it to every open window; :meth:`open` feeds a new window the blocks kept
    so far and keeps it open until a block reaches its end. A window must start no earlier
    than ``keep_ns`` before the latest block ends to see all of its samples.
    """

    def __init__(self, *, keep_ns: int) -> None:
        self.keep_ns = int(keep_ns)
        self.blocks: deque[tuple[Any, ...]] = deque()
        self._open: list[WindowSum] = []

    def add(self, seq: int, t0_ns: int, period_ns: int, *volts: np.ndarray) -> None:
        end = t0_ns + period_ns * volts[0].shape[0]
        ring = self.blocks
        ring.append((seq, t0_ns, period_ns, *volts))
        while ring and ring[0][1] + ring[0][2] * ring[0][3].shape[0] < end - self.keep_ns:
            ring.popleft()
        if self._open:
            for w in self._open:
                w.feed(seq, t0_ns, period_ns, *volts)
            self._open = [w for w in self._open if end < w.t_end_ns]

    def open(self, window: WindowSum) -> WindowSum:
        """Feed ``window`` the kept blocks; it is fed the blocks :meth:`add` gets until it ends."""
        for seq, t0, period, *volts in self.blocks:
            window.feed(seq, t0, period, *volts)
        last = self.blocks[-1] if self.blocks else None
        if last is None or last[1] + last[2] * last[3].shape[0] < window.t_end_ns:
            self._open.append(window)
        return window


__all__ = ["WindowSum", "RecentBlocks", "column_sums"]
