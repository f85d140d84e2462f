"""Replay a recording into rerun: raw volts, calibrated q and f, protocol events, the rig in 3D.

One streaming pass with :class:`recordings.reader.RecordingReader` (bounded memory: blocks are
held only until their series' reference pose is known, i.e. from a ``series_start`` until the
series' first load, plus a short ring for the baseline). The rows are drawn (q and f, the scene,
rerun's encoding) on a thread of their own, a batch of up to :data:`BATCH_ROWS` rows at a time,
while the next batch is read; at most two batches wait for it. The protocol events' rows go with
the batch after them, a few columns for all of them.

Timeline ``time``: seconds from the session start (``session["start_ns"]``).

Time series (columnar ``send_columns`` in slices of ~10k rows)
    ``timeseries/volts/isl`` and ``timeseries/volts/load_cell``: the 12 raw voltages (V), named
    from the channel metadata; ``timeseries/q/translation_mm`` (ux, uy, uz, mm) and
    ``timeseries/q/rotation_deg`` (thx, thy, thz, deg); ``timeseries/wrench/force_N`` and
    ``timeseries/wrench/moment_Nmm``: the wrench at the tibial origin. q and f follow the
    reduction's definitions (:func:`reduction.calibration.compute_q_f`) relative to ``T_eq`` of
    the series: the pose of the mean potentiometer volts over the ``baseline_s`` before the
    series' first ``load_applied`` (as :mod:`reduction.measure`). A sample belongs to the series
    whose ``series_start`` precedes it (samples before the first series: the first series); a
    series without any load uses the mean of its first ``baseline_s`` seconds (stated in the log).

    Display rate (``series_rate_Hz``, default 100 Hz; ``None`` = every sample). These 24 series
    are decimated by anti-aliasing bin means: the session timeline is cut into bins of
    ``1 / series_rate_Hz`` s (bin ``k`` = ``[start + k/rate, start + (k+1)/rate)``, also split at
    a ``series_start``), and each bin with samples gives one row at the mean time of its samples
    holding the mean of each of the 12 voltages; q and f of that row are computed from the
    bin-mean voltages (the same formulas as at full rate). The load-cell wrench in tibial axes is
    linear in its volts, so that part is the exact bin mean; the pose is nonlinear in the
    potentiometer volts, so q of the mean volts (and f, rotated to the equilibrium axes by that
    pose) equals the bin mean of q (f) exactly for constant signals and differs from it only at
    second order in the within-bin variation otherwise. On the simulated 1-hour 1 kHz "paper"
    recording at 100 Hz (within-bin noise SD ~0.23 mm) the difference is at most 0.001 mm,
    1e-4 deg, 0.001 N and 0.02 N mm. At a rate at or above the sample rate every bin holds one
    sample and nothing is averaged. Not decimated: events, event markers and ``active_load``.

    ``timeseries/jcs/translation_mm`` (medial, posterior, superior, mm) and
    ``timeseries/jcs/rotation_deg`` (flexion, valgus, internal rotation, deg): the absolute
    Grood–Suntay coordinates (:mod:`kneerig.jcs`, the session's ``knee_side``) of the pose
    ``T_eq pose(q)`` of the rows the 3D scene is drawn from (``--scene-rate-hz``, default 10 Hz:
    six more series at the full row rate would make replay noticeably slower). An imported
    simVITRO recording is replayed by
    :mod:`reduction.replay_simvitro` instead (JCS, measured vs commanded loads, holds, laxity).

    ``.../load_applied`` and ``.../load_removed`` children of the q and wrench plots are event
    markers (points at 0); ``timeseries/protocol/active_load`` is the active load (1..6 = fx..mz,
    0 = none).

Events: ``events`` text log, one row per protocol event, at its time; the first row states the
decimation.

3D scene ``rig`` (femoral frame = world, mm), drawn from every ``round(row_rate / scene_rate_Hz)``-th
logged time-series row (default 10 Hz; so it shows the bin means, and is never faster than the
series): ``rig/femur`` axes and femur holder; ``rig/isl/linkage`` the ISL drawn through its joint
positions (:func:`acquisition.isl.joint_positions` of the calibration); ``rig/tibia`` the tibial frame with the
tibia holder, the 420 mm rod and the 95 mm loading ring (``acquisition.devices``) and the nominal
applied point forces at their points of application while a load is on
(``rig/tibia/applied_load``, 1 mm per N); ``rig/measured_force`` the measured force at the tibial
origin (1 mm per N). Motion is exaggerated by ``exaggerate`` (default 10): the tibia is drawn at
``T_eq pose(exaggerate * q)`` and the linkage at the ISL posture reaching it
(:func:`acquisition.isl.reach`, batched Newton from ``theta_eq + exaggerate * (theta - theta_eq)``; where that pose is out of reach, that
joint-space exaggeration itself).

Arrays: ``v_isl``, ``v_lc`` ``(n, 6)`` V; ``q``, ``f`` ``(n, 6)`` (mm, rad; N, N mm);
joint positions ``(m, 8, 3)`` mm (base, joints 1..6 frames, tibial origin).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque
from itertools import chain
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, NS_PER_S, WRENCH_NAMES
from kneerig.errors import BadInputError, RecordingError
from kneerig.jcs import quaternion_from_rotation
from kneerig.options import default_of
from reduction.options import ReplayOptions
from reduction.replay_summary import ReplaySummary
from reduction.windows import RecentBlocks, WindowSum

DEFAULT_EXAGGERATION = default_of(ReplayOptions, "exaggerate")
DEFAULT_SCENE_RATE_HZ = default_of(ReplayOptions, "scene_rate_hz")
DEFAULT_SERIES_RATE_HZ = default_of(ReplayOptions, "series_rate_hz")
DEFAULT_BASELINE_S = default_of(ReplayOptions, "baseline_s")
"""Display rate of the time series (bin means); ``None`` logs every sample."""
BATCH_ROWS = 20_000
"""Output rows per processing batch (raw samples per batch: this times the samples per bin)."""
MAX_BATCH_SAMPLES = 1_000_000
MIN_RATE_HZ, MAX_RATE_HZ = 1e-3, 1e9
"""Accepted ``--series-rate-hz`` / ``--scene-rate-hz`` (a bin or scene step of at most 1000 s)."""
IK_TOL_MM = 1e-4
IK_TOL_RAD = 1e-7
IK_MAX_ITER = 20
"""The drawing's inverse kinematics (:func:`acquisition.isl.reach`): far below anything visible;
a pose not reached within ``IK_MAX_ITER`` steps keeps its guess."""
FORCE_MM_PER_N = 1.0
LOAD_NAMES = WRENCH_NAMES

_APPLIED = (40, 170, 60, 255)
_REMOVED = (200, 60, 60, 255)


@dataclass
class _Slot:
    """The samples referred to one series' equilibrium."""

    name: str
    start_ns: int | None  # series_start time (None: before any series)
    first_load_ns: int | None = None
    v_eq: np.ndarray | None = None
    T_eq: np.ndarray | None = None


class _EventRows:
    """Rows of protocol events for rerun, gathered and sent together: one ``send_columns`` per
    entity instead of one ``log`` per row (an event logs up to seven rows).

    ``events`` text rows (``TextLog``), scalar rows by entity (the event markers and
    ``active_load``), and ``rig/tibia/applied_load``: the applied point forces (``Arrows3D``) at
    a load and a non-recursive ``Clear`` at its removal. Times in s on the ``time`` timeline."""

    def __init__(self) -> None:
        self._text: list[tuple[float, str, str]] = []
        self._scalars: dict[str, tuple[list[float], list[float]]] = {}
        self._arrows: list[tuple[float, list, list, list[str]]] = []
        self._clears: list[float] = []

    def __bool__(self) -> bool:
        return bool(self._text or self._scalars or self._arrows or self._clears)

    def text(self, t: float, text: str, level: str) -> None:
        self._text.append((t, text, level))

    def scalar(self, entity: str, t: float, value: float) -> None:
        times, values = self._scalars.setdefault(entity, ([], []))
        times.append(t)
        values.append(value)

    def arrows(self, t: float, origins: list, vectors: list, labels: list[str]) -> None:
        self._arrows.append((t, origins, vectors, labels))

    def clear(self, t: float) -> None:
        self._clears.append(t)

    def send(self, rec: Any) -> None:
        import rerun as rr

        def at(times: Any) -> list[Any]:
            return [rr.TimeColumn("time", duration=np.asarray(times, dtype=np.float64))]

        if self._text:
            t, text, level = zip(*self._text)
            rec.send_columns("events", indexes=at(t),
                             columns=rr.TextLog.columns(text=list(text), level=list(level)))
        for entity, (t, values) in self._scalars.items():
            rec.send_columns(entity, indexes=at(t), columns=rr.Scalars.columns(scalars=values))
        if self._arrows:
            lengths = np.array([len(a[1]) for a in self._arrows], dtype=np.int32)
            rec.send_columns("rig/tibia/applied_load", indexes=at([a[0] for a in self._arrows]),
                             columns=rr.Arrows3D.columns(
                                 origins=np.concatenate([a[1] for a in self._arrows]),
                                 vectors=np.concatenate([a[2] for a in self._arrows]),
                                 colors=[_APPLIED] * int(lengths.sum()),
                                 labels=[label for a in self._arrows for label in a[3]])
                             .partition(lengths))
        if self._clears:
            rec.send_columns("rig/tibia/applied_load", indexes=at(self._clears),
                             columns=rr.Clear.columns(is_recursive=[False] * len(self._clears)))


class _DrawThread:
    """Calls ``draw(*args)`` on one worker thread, in the order submitted, with at most
    ``depth`` calls waiting: computing q, f and the scene of a batch and handing it to rerun
    overlaps reading and binning the next (numpy and rerun's encoder let go of the GIL for much
    of that work). An error raised by ``draw`` is raised again in the submitting thread, at its
    next :meth:`submit` or at :meth:`close`; the batches after it are not drawn.

    The thread's end is an event it sets on its way out, and the waits are on that event: a
    ``Thread.join`` interrupted by Ctrl-C marks the thread as ended while it may still draw."""

    def __init__(self, draw: Any, *, depth: int = 2) -> None:
        import queue
        import threading

        self._draw = draw
        self._queue: Any = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._run, name="kneerig-replay-draw", daemon=True)
        self._ended = threading.Event()
        self._error: BaseException | None = None
        self._stop = False

    def _run(self) -> None:
        try:
            while True:
                args = self._queue.get()
                if args is None:
                    return
                if self._error is None and not self._stop:
                    try:
                        self._draw(*args)
                    except BaseException as exc:  # noqa: BLE001 - raised again by the submitter
                        self._error = exc
        finally:
            self._ended.set()

    def _raise(self) -> None:
        if self._error is not None and not self._stop:
            self._stop = True  # raised once; what waits is not drawn
            raise self._error

    def _running(self) -> bool:
        return self._thread.ident is not None and not self._ended.is_set()

    def _wait_for_the_end(self) -> None:
        self._ended.wait()
        self._thread.join()  # it has left its loop: only its exit is left

    def submit(self, *args: Any) -> None:
        self._raise()
        if self._thread.ident is None:
            from recordings.walker import start_thread

            start_thread(self._thread)
        self._queue.put(args)

    def close(self) -> None:
        """Draw what waits, end the thread, raise its error (if any)."""
        if self._running():
            self._queue.put(None)
            self._wait_for_the_end()
        self._raise()

    def abandon(self) -> BaseException | None:
        """End the thread once its current call returns, drawing nothing more (also after an
        interrupted :meth:`close`). Returns the drawing's error if it was never raised."""
        import queue

        unraised = self._error if not self._stop else None
        self._stop = True
        if not self._running():
            return unraised
        while True:  # make room for the end marker (a second one does no harm)
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        try:
            self._queue.put_nowait(None)
        except queue.Full:  # pragma: no cover - only this thread puts, and it just emptied it
            pass
        self._wait_for_the_end()
        return unraised


class _Replayer:
    def __init__(self, rec: Any, header: Any, calibration: Any, *, exaggerate: float,
                 scene_rate_Hz: float, baseline_s: float, series_rate_Hz: float | None,
                 pipelined: bool = False) -> None:
        from recordings import recording_format as rf

        self.rec = rec
        # replay draws each batch on a thread of its own while the next one is read
        # (:class:`_DrawThread`); the live view draws at once, in its own order with the cues
        self._drawing = _DrawThread(self._draw_submitted) if pipelined else None
        self.event_rows = _EventRows()  # the events' rows not yet sent (:meth:`event`)
        self.cal = calibration
        self.start_ns = header.session_start_ns
        self.exaggerate = exaggerate
        self.baseline_ns = int(round(baseline_s * NS_PER_S))
        self.scene_rate_Hz = scene_rate_Hz
        self.series_rate_Hz = series_rate_Hz
        self.bin_ns: int | None = None  # None: every sample is a row
        self.batch_samples = BATCH_ROWS
        self.summary = ReplaySummary(series_rate_Hz=series_rate_Hz)
        self.slots: list[_Slot] = [_Slot(name="(before the first series)", start_ns=None)]
        self._starts: list[int] = []  # start_ns of slots[1:] (:meth:`add_slot`), for bisect
        self.pending: deque[tuple[int, int, int, np.ndarray, np.ndarray]] = deque()
        self.recent = RecentBlocks(keep_ns=self.baseline_ns + NS_PER_S)  # for a late first load
        self.batch: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        self.batch_n = 0
        # fast path: whole, bin-aligned blocks of one sample period, kept as they arrive
        # ((rel0 ns, bins, v_isl, v_lc) each) and binned together by :meth:`_flush_binned`
        self.binned: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.binned_rows = 0
        self.binned_period = 0  # the sample period (ns) of every block in ``binned``
        self._steps: dict[tuple[int, int], np.ndarray] = {}  # (period, n) -> sample offsets, ns
        self.binned_slot = -1
        self.row_counter = 0
        self.scene_step: int | None = None
        self.last_end_ns = self.start_ns
        self.active_load = 0
        self.styled = False

        def names(topic: str, fallback: str) -> list[str]:
            info = header.channels.get(topic)
            ch = list(info.channel_names) if info is not None and info.channel_names else []
            units = list(info.units) if info is not None and info.units else []
            if len(ch) != 6:
                ch = [f"{fallback}_{j + 1}" for j in range(6)]
            if len(units) != 6:
                units = ["V"] * 6
            return [f"{c} ({u})" for c, u in zip(ch, units)]

        self.side = str(header.session.get("knee_side") or "right")  # for the JCS plots
        self.jcs_styled = False
        self.isl_names = names(rf.TOPIC_ISL, "pot")
        self.lc_names = names(rf.TOPIC_LOADCELL, "bridge")

    # ---------------------------------------------------------------------------- reference
    def add_slot(self, slot: _Slot) -> None:
        """A series from its ``series_start`` on (series start in time order)."""
        self.slots.append(slot)
        self._starts.append(int(slot.start_ns))

    def slot_index(self, t_ns: np.ndarray) -> np.ndarray:
        """The slot of each time ``t_ns``: how many series have started by then."""
        if not self._starts:
            return np.zeros(t_ns.shape, dtype=int)
        return np.searchsorted(np.asarray(self._starts, dtype=np.int64), t_ns, side="right")

    def _slot_for(self, k: int) -> _Slot:
        # samples before the first series_start belong to the first series
        return self.slots[max(k, 1)] if len(self.slots) > 1 else self.slots[0]

    def resolve(self) -> None:
        """Compute T_eq of slots whose first load's baseline is now fully read."""
        from reduction.calibration import compute_femur_tibia

        for slot in self.slots:
            if slot.T_eq is None and slot.first_load_ns is not None and self.last_end_ns >= slot.first_load_ns:
                t = slot.first_load_ns
                w = WindowSum.over(chain(self.recent.blocks, self.pending), t - self.baseline_ns, t)
                if w.n == 0:
                    continue
                v, n = w.mean()[0], w.n
                slot.v_eq = v
                slot.T_eq = compute_femur_tibia(v[None, :], self.cal.isl)[0]
                self.summary.references.append(
                    f"{slot.name}: T_eq from the {self.baseline_ns / NS_PER_S:g} s baseline before its first "
                    f"load at t = {(t - self.start_ns) / NS_PER_S:.3f} s ({n} samples)")

    def fallback_reference(self, slot: _Slot) -> None:
        from reduction.calibration import compute_femur_tibia

        t0 = slot.start_ns if slot.start_ns is not None else self.start_ns
        w = WindowSum.over(self.pending, t0, t0 + self.baseline_ns)
        if w.n == 0:
            w = WindowSum.over(self.pending, -(2**62), 2**62)
        if w.n == 0:
            return
        v = w.mean()[0]
        slot.v_eq = v
        slot.T_eq = compute_femur_tibia(v[None, :], self.cal.isl)[0]
        note = (f"{slot.name}: no load event, so q is relative to the mean pose of its first "
                f"{self.baseline_ns / NS_PER_S:g} s")
        self.summary.references.append(note)
        self.summary.notes.append(note)

    # ---------------------------------------------------------------------------- blocks
    def add_block(self, item: tuple[int, int, int, np.ndarray, np.ndarray]) -> None:
        seq, t0, period, v_isl, v_lc = item
        end = t0 + period * v_isl.shape[0]
        self.last_end_ns = max(self.last_end_ns, end)
        if self.scene_step is None:
            self.setup_rates(period)
        self.recent.add(*item)
        self.pending.append(item)
        self.resolve()
        self.drain()

    def setup_rates(self, period_ns: int) -> None:
        """Bin width, batch size and scene step from the first block's sample period."""
        import rerun as rr

        rate = NS_PER_S / period_ns
        if self.series_rate_Hz is not None:
            bin_ns = int(round(NS_PER_S / self.series_rate_Hz))
            if bin_ns > period_ns:
                self.bin_ns = bin_ns
        if self.bin_ns is None:
            row_rate = rate
            text = (f"Time series: every sample ({rate:g} Hz; no decimation"
                    + (f": --series-rate-hz {self.series_rate_Hz:g} is not below the sample rate)"
                       if self.series_rate_Hz is not None else ")"))
        else:
            row_rate = NS_PER_S / self.bin_ns
            per_bin = self.bin_ns / period_ns
            self.batch_samples = min(MAX_BATCH_SAMPLES, int(math.ceil(BATCH_ROWS * per_bin)))
            text = (f"Time series decimated to {row_rate:g} Hz (recording: {rate:g} Hz): each row is "
                    f"the mean over a {self.bin_ns / 1e6:g} ms bin (~{per_bin:.3g} samples) of the 12 "
                    "raw voltages, at the mean time of its samples; q and the wrench are computed from "
                    "those bin-mean voltages (equal to the bin means of q and the wrench for constant "
                    "signals, off at second order in the within-bin variation otherwise; the "
                    "load-cell wrench in tibial axes is linear in its volts, so exact). Events, "
                    "markers and active_load are not decimated. "
                    "`kneerig replay --full-rate` logs every sample.")
        self.scene_step = max(1, int(round(row_rate / self.scene_rate_Hz)))
        scene_hz = row_rate / self.scene_step
        if scene_hz < 0.75 * self.scene_rate_Hz:
            self.summary.notes.append(
                f"3D scene at {scene_hz:g} Hz, not {self.scene_rate_Hz:g}: it is drawn from the "
                f"{row_rate:g} Hz time-series rows (raise --series-rate-hz)")
        # the console gets one short line (the full statement goes to the .rrd's event log)
        self.summary.decimation = "" if self.bin_ns is None else (
            f"time series shown as {row_rate:g} Hz bin means of the {rate:g} Hz recording "
            "(--full-rate logs every sample)")
        self.rec.set_time("time", duration=0.0)
        self.rec.log("events", rr.TextLog(text + f" 3D scene: one row in {self.scene_step} "
                                                 f"({scene_hz:g} Hz)."))
        self.rec.reset_time()

    def drain(self, *, final: bool = False) -> None:
        """Move pending blocks whose reference is known into the output batch, in time order."""
        starts = self._starts
        while self.pending:
            seq, t0, period, v_isl, v_lc = self.pending[0]
            n = v_isl.shape[0]
            k0 = bisect_right(starts, t0)
            if n and k0 == bisect_right(starts, t0 + period * (n - 1)):
                # the usual case: the whole block in one series
                if self._slot_for(k0).T_eq is not None:
                    self.pending.popleft()
                    if not self._append_aligned(t0, period, v_isl, v_lc, k0):
                        self._append_samples(self._times(t0, period, n), v_isl, v_lc, k0)
                    continue
            t = self._times(t0, period, n)
            k = self.slot_index(t)
            slots = [self._slot_for(int(x)) for x in np.unique(k)]
            if any(s.T_eq is None for s in slots):
                if not final:
                    return
                for s in slots:
                    if s.T_eq is None:
                        self.fallback_reference(s)
                if any(s.T_eq is None for s in slots):
                    raise RecordingError("no potentiometer samples to define a reference pose")
            self.pending.popleft()
            for kk in np.unique(k):
                sel = k == kk
                self.append(t[sel], v_isl[sel], v_lc[sel], int(kk))

    def _times(self, t0: int, period: int, n: int) -> np.ndarray:
        """Sample times (ns) of a block: ``t0 + period * arange(n)``."""
        steps = self._steps.get((period, n))
        if steps is None:
            steps = period * np.arange(n, dtype=np.int64)
            if len(self._steps) < 16:  # the few block shapes a recording repeats
                self._steps[(period, n)] = steps
        return t0 + steps

    def append(self, t_ns: np.ndarray, v_isl: np.ndarray, v_lc: np.ndarray, k: int) -> None:
        """Samples at ``t_ns`` of series ``k``: kept whole if they fill aligned bins
        (:meth:`_append_aligned`), else into the batch (:meth:`_append_samples`)."""
        n = t_ns.shape[0]
        if (n >= 2 and int(t_ns[-1] - t_ns[0]) == int(t_ns[1] - t_ns[0]) * (n - 1)
                and self._append_aligned(int(t_ns[0]), int(t_ns[1] - t_ns[0]), v_isl, v_lc, k)):
            return
        self._append_samples(t_ns, v_isl, v_lc, k)

    def _append_samples(self, t_ns: np.ndarray, v_isl: np.ndarray, v_lc: np.ndarray,
                        k: int) -> None:
        """Samples into the batch that :meth:`flush` bins (any spacing, any alignment)."""
        if (self.batch and self.batch[-1][3] != k) or (self.binned and self.binned_slot != k):
            self.flush(complete=True)  # bins never span a series_start
        self._flush_binned()
        self.batch.append((t_ns, v_isl, v_lc, k))
        self.batch_n += t_ns.shape[0]
        if self.batch_n >= self.batch_samples:
            self.flush(complete=False)

    def _append_aligned(self, t0: int, period: int, v_isl: np.ndarray, v_lc: np.ndarray,
                        k: int) -> bool:
        """Keep a block of evenly spaced samples (``t0 + period * arange(n)`` ns) that fills
        whole bins starting on a bin edge, for :meth:`_flush_binned`; False if it does not (or
        raw samples of an unfinished bin are waiting in the batch)."""
        n = v_isl.shape[0]
        bin_ns = self.bin_ns
        if bin_ns is None or n < 2 or self.batch or period <= 0 or bin_ns % period:
            return False
        rel0 = t0 - int(self.start_ns)
        per = bin_ns // period
        if rel0 % bin_ns or n % per:
            return False
        if self.binned and (self.binned_slot != k or self.binned_period != period):
            self._flush_binned()  # bins never span a series_start
        m = n // per
        self.binned.append((rel0, m, v_isl, v_lc))
        self.binned_rows += m
        self.binned_slot = k
        self.binned_period = period
        self.summary.n_samples += n
        if self.binned_rows >= BATCH_ROWS:
            self._flush_binned()
        return True

    def _flush_binned(self) -> None:
        """Log the kept aligned blocks: the bin means are one reshape-sum over all of them (each
        block starts on a bin edge and fills whole bins, so their concatenation does too), and
        the mean time of a bin's samples is its first sample plus half the samples' span."""
        if not self.binned:
            return
        parts, self.binned = self.binned, []
        rows, self.binned_rows = self.binned_rows, 0
        period = self.binned_period
        per = self.bin_ns // period
        inv = 1.0 / per
        v_isl, v_lc = (np.concatenate([p[i] for p in parts]) if len(parts) > 1 else parts[0][i]
                       for i in (2, 3))
        v_isl = np.einsum("ijk->ik", v_isl.reshape(rows, per, -1)) * inv
        v_lc = np.einsum("ijk->ik", v_lc.reshape(rows, per, -1)) * inv
        ms = np.fromiter((p[1] for p in parts), dtype=np.int64, count=len(parts))
        first = np.fromiter((p[0] for p in parts), dtype=np.float64, count=len(parts))
        # each row: its block's rel0 + half the bin's span, plus its bin's offset in the block
        within = np.arange(rows, dtype=np.int64) - np.repeat(np.cumsum(ms) - ms, ms)
        t = (np.repeat(first + period * (per - 1) / 2, ms) + (self.bin_ns * within)) / NS_PER_S
        self.emit(t, v_isl, v_lc, self._slot_for(self.binned_slot))

    # ---------------------------------------------------------------------------- output
    def flush(self, *, complete: bool = True) -> None:
        """Log the batch; unless ``complete``, keep its last (possibly unfinished) bin for later."""
        self._flush_binned()
        if not self.batch:
            return
        k = self.batch[0][3]
        if len(self.batch) == 1:
            t_ns, v_isl, v_lc, _ = self.batch[0]
        else:
            t_ns = np.concatenate([b[0] for b in self.batch])
            v_isl = np.concatenate([b[1] for b in self.batch])
            v_lc = np.concatenate([b[2] for b in self.batch])
        self.batch.clear()
        self.batch_n = 0
        n_samples = t_ns.shape[0]
        rel_ns = t_ns - np.int64(self.start_ns)
        if self.bin_ns is None:
            t = rel_ns.astype(np.float64) / NS_PER_S
        else:
            b = rel_ns // self.bin_ns
            if not complete:  # the last bin may go on in the next block: keep it for later
                other = np.flatnonzero(b != b[-1])
                cut = int(other[-1]) + 1 if other.size else 0
                self.batch.append((t_ns[cut:], v_isl[cut:], v_lc[cut:], k))
                self.batch_n = n_samples - cut
                if cut == 0:  # one bin longer than the batch (a very low rate): let it grow
                    self.batch_samples = max(self.batch_samples, 2 * n_samples)
                    return
                t_ns, v_isl, v_lc, rel_ns, b = t_ns[:cut], v_isl[:cut], v_lc[:cut], rel_ns[:cut], b[:cut]
                n_samples = cut
            starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
            counts = np.diff(np.r_[starts, n_samples])
            base = rel_ns[0]  # sums of offsets within the batch stay far inside int64
            t = (np.add.reduceat(rel_ns - base, starts) / counts + float(base)) / NS_PER_S
            inv = 1.0 / counts[:, None]
            v_isl = np.add.reduceat(v_isl, starts, axis=0) * inv
            v_lc = np.add.reduceat(v_lc, starts, axis=0) * inv
        self.summary.n_samples += n_samples
        self.emit(t, v_isl, v_lc, self._slot_for(k))

    def emit(self, t: np.ndarray, v_isl: np.ndarray, v_lc: np.ndarray, slot: _Slot) -> None:
        """Log rows at ``t`` (s) of (bin-mean or raw) volts: on the drawing thread if there is one
        (the arrays are not touched again here), else at once."""
        if self._drawing is not None:  # with the events' rows gathered since the last batch
            self._drawing.submit(self._take_events(), t, v_isl, v_lc, slot)
        else:
            self._draw(t, v_isl, v_lc, slot)

    def _draw_submitted(self, rows: _EventRows, *batch: Any) -> None:
        """The drawing thread's work: the events' rows, then the batch of rows (if any)."""
        rows.send(self.rec)
        if batch:
            self._draw(*batch)

    def finish_drawing(self) -> None:
        """Wait for every submitted batch to be drawn (and raise the drawing's error, if any):
        the summary's row and frame counts are complete after it."""
        if self._drawing is not None:
            if self.event_rows:  # the events after the last batch
                self._drawing.submit(self._take_events())
            self._drawing.close()

    def stop_drawing(self) -> BaseException | None:
        """Stop the drawing thread without drawing what waits (after an error or an interrupt);
        idempotent. Returns the drawing's own error if it failed and that was never raised."""
        if self._drawing is not None:
            return self._drawing.abandon()
        return None

    def _draw(self, t: np.ndarray, v_isl: np.ndarray, v_lc: np.ndarray, slot: _Slot) -> None:
        """The 24 series and the scene frames of rows at ``t`` (s) of (bin-mean or raw) volts."""
        from kneerig import viz
        from reduction.calibration import compute_q_f

        q, f = compute_q_f(v_isl, v_lc, self.cal, slot.T_eq)
        style = not self.styled
        self.styled = True
        rec = self.rec
        tc = viz.time_columns(t)  # the six entities' time column, built once (the live view
        # logs a short piece at a time, and building it is a large part of each piece's calls)
        viz.send_scalars(rec, "timeseries/volts/isl", t, v_isl, names=self.isl_names, style=style,
                         time_columns=tc)
        viz.send_scalars(rec, "timeseries/volts/load_cell", t, v_lc, names=self.lc_names,
                         style=style, time_columns=tc)
        viz.send_scalars(rec, "timeseries/q/translation_mm", t, q[:, :3],
                         names=["ux (mm)", "uy (mm)", "uz (mm)"], style=style, time_columns=tc)
        viz.send_scalars(rec, "timeseries/q/rotation_deg", t, q[:, 3:] * DEG_PER_RAD,
                         names=["thx (deg)", "thy (deg)", "thz (deg)"], style=style,
                         time_columns=tc)
        viz.send_scalars(rec, "timeseries/wrench/force_N", t, f[:, :3],
                         names=["fx (N)", "fy (N)", "fz (N)"], style=style, time_columns=tc)
        viz.send_scalars(rec, "timeseries/wrench/moment_Nmm", t, f[:, 3:],
                         names=["mx (N mm)", "my (N mm)", "mz (N mm)"], style=style,
                         time_columns=tc)
        # 3D scene: every scene_step-th row, on the global row counter
        n = t.shape[0]
        first = (-self.row_counter) % self.scene_step
        self.row_counter += n
        self.summary.n_rows += n
        self.summary.duration_s = max(self.summary.duration_s, float(t[-1]))
        if first < n:
            sl = slice(first, None, self.scene_step)
            self.emit_jcs(t[sl], q[sl], slot)  # at the scene's rows: cheap beside the 24 series
            self.scene(t[sl], v_isl[sl], q[sl], f[sl], slot)
        self.rows_logged(t, q, slot)

    def rows_logged(self, t: np.ndarray, q: np.ndarray, slot: _Slot) -> None:
        """Called with every batch of logged rows (``t`` s, ``q`` ``(n, 6)``); the live view's
        operator cues (:mod:`reduction.live`) listen here; replay does nothing."""

    def emit_jcs(self, t: np.ndarray, q: np.ndarray, slot: _Slot) -> None:
        """``timeseries/jcs/*``: Grood–Suntay coordinates of the rows' pose ``T_eq pose(q)``."""
        from acquisition.rigid import pose_from_q
        from kneerig import viz
        from kneerig.jcs import jcs_from_pose

        style = not self.jcs_styled
        self.jcs_styled = True
        j = jcs_from_pose(slot.T_eq @ pose_from_q(q), side=self.side)
        tc = viz.time_columns(t)
        viz.send_scalars(self.rec, "timeseries/jcs/translation_mm", t, j[:, :3],
                         names=["medial (mm)", "posterior (mm)", "superior (mm)"], style=style,
                         time_columns=tc)
        viz.send_scalars(self.rec, "timeseries/jcs/rotation_deg", t, j[:, 3:] * DEG_PER_RAD,
                         names=["flexion (deg)", "valgus (deg)", "internal rotation (deg)"],
                         style=style, time_columns=tc)

    def scene(self, t: np.ndarray, v_isl: np.ndarray, q: np.ndarray, f: np.ndarray,
              slot: _Slot) -> None:
        import rerun as rr

        from acquisition.isl import joint_positions, reach
        from acquisition.rigid import pose_from_q

        pots = self.cal.isl.potentiometers
        geometry = self.cal.isl.geometry
        # the drawn tibia: exactly T_eq @ pose(exaggerate * q)
        T = slot.T_eq @ pose_from_q(self.exaggerate * q)
        # the drawn linkage: the ISL posture that reaches the drawn tibia (IK from the
        # joint-space exaggeration); if out of reach, the joint-space exaggeration itself
        theta = pots.theta_from_volts(v_isl)
        theta_eq = pots.theta_from_volts(slot.v_eq[None, :])
        guess = theta_eq + self.exaggerate * (theta - theta_eq)
        shown, reached = reach(geometry, T, guess=guess, tol_mm=IK_TOL_MM, tol_rad=IK_TOL_RAD,
                               max_iter=IK_MAX_ITER)
        n_out = int(reached.size - np.count_nonzero(reached))
        self.summary.scene_unreached += n_out
        # the note (how many, what to do) is written once the scene is complete
        pts = joint_positions(geometry, shown)
        m = t.shape[0]
        index = [rr.TimeColumn("time", duration=t)]
        rec = self.rec
        rec.send_columns("rig/tibia", indexes=index,
                         columns=rr.Transform3D.columns(translation=T[:, :3, 3],
                                                        quaternion=quaternion_from_rotation(T[:, :3, :3])))
        pts32 = pts.astype(np.float32)
        rec.send_columns("rig/isl/linkage", indexes=index,
                         columns=rr.LineStrips3D.columns(strips=pts32).partition(np.ones(m, dtype=np.int32)))
        rec.send_columns("rig/isl/joints", indexes=index,
                         columns=rr.Points3D.columns(positions=pts32.reshape(-1, 3))
                         .partition(np.full(m, 8, dtype=np.int32)))
        # the measured force at the (drawn) tibial origin; f is in the equilibrium axes
        R_eq = slot.T_eq[:3, :3]
        vec = (f[:, :3] @ R_eq.T) * FORCE_MM_PER_N
        rec.send_columns("rig/measured_force", indexes=index,
                         columns=rr.Arrows3D.columns(origins=T[:, :3, 3], vectors=vec))
        self.summary.scene_frames += m

    # ---------------------------------------------------------------------------- events
    def event(self, ev: Any) -> None:
        """A protocol event: the series and load state it changes, and its rows for rerun
        (:class:`_EventRows`): sent with the next batch when drawing on a thread, else at once."""
        from acquisition.devices import nominal_point_forces

        rows = self.event_rows
        t = (ev.t_ns - self.start_ns) / NS_PER_S
        self.summary.n_events += 1
        parts = [ev.kind]
        if ev.series:
            parts.append(ev.series)
        if 0 <= ev.load_index <= 5:
            parts.append(f"load {LOAD_NAMES[ev.load_index]}")
        if ev.repeat >= 0:
            parts.append(f"repeat {ev.repeat + 1}")
        if ev.nominal_wrench:
            unit = "N" if ev.load_index < 3 else "N mm"
            parts.append(f"nominal {ev.nominal_wrench[ev.load_index]:g} {unit}")
        if ev.status:
            parts.append(f"status {ev.status}")
        if ev.reason:
            parts.append(ev.reason)
        level = "WARN" if ev.kind == "session_end" and ev.status not in ("", "completed") else "INFO"
        rows.text(t, f"t = {t:.3f} s: " + ", ".join(parts), level)
        if ev.kind == "series_start":
            self.add_slot(_Slot(name=ev.series or f"series {len(self.slots)}", start_ns=ev.t_ns))
        if ev.kind == "load_applied":
            k = int(self.slot_index(np.array([ev.t_ns]))[0])
            slot = self._slot_for(k)
            if slot.first_load_ns is None:
                slot.first_load_ns = ev.t_ns
            if 0 <= ev.load_index <= 5:
                magnitude = ev.nominal_wrench[ev.load_index] if ev.nominal_wrench else 0.0
                points = nominal_point_forces(ev.load_index, magnitude) if magnitude else []
                if points:
                    rows.arrows(t, [p for p, _ in points], [fv * FORCE_MM_PER_N for _, fv in points],
                                [f"{np.linalg.norm(fv):.1f} N" for _, fv in points])
                self.active_load = ev.load_index + 1
        if ev.kind == "load_removed":
            rows.clear(t)
            self.active_load = 0
        if ev.kind in ("load_applied", "load_removed"):
            for group in ("q/translation_mm", "q/rotation_deg", "wrench/force_N", "wrench/moment_Nmm"):
                rows.scalar(f"timeseries/{group}/{ev.kind}", t, 0.0)
            rows.scalar("timeseries/protocol/active_load", t, float(self.active_load))
        if self._drawing is None:
            self.send_events()

    def send_events(self) -> None:
        """Send the event rows gathered so far (at once; see :meth:`event`)."""
        if self.event_rows:
            self._take_events().send(self.rec)

    def _take_events(self) -> _EventRows:
        """The event rows gathered so far; gathering starts again empty."""
        rows, self.event_rows = self.event_rows, _EventRows()
        return rows

    def static(self) -> None:
        import rerun as rr

        from acquisition.devices import RING_RADIUS_MM, ROD_LENGTH_MM

        rec = self.rec
        rec.log("rig", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("rig/femur", rr.TransformAxes3D(40.0), static=True)
        rec.log("rig/femur/holder", rr.Boxes3D(centers=[[0, 0, 110]], half_sizes=[[30, 30, 80]],
                                               colors=[(170, 170, 190, 255)],
                                               labels=["femur holder"]), static=True)
        rec.log("rig/tibia", rr.TransformAxes3D(40.0), static=True)
        rec.log("rig/tibia/holder", rr.Boxes3D(centers=[[0, 0, -90]], half_sizes=[[30, 30, 80]],
                                               colors=[(170, 190, 170, 255)],
                                               labels=["tibia holder"]), static=True)
        a = np.linspace(0, 2 * np.pi, 65)
        ring = np.column_stack([RING_RADIUS_MM * np.cos(a), RING_RADIUS_MM * np.sin(a), np.zeros_like(a)])
        rec.log("rig/tibia/loading_ring", rr.LineStrips3D([ring], colors=[(120, 120, 120, 255)],
                                                          labels=[f"loading ring {2 * RING_RADIUS_MM:g} mm"]),
                static=True)
        rec.log("rig/tibia/rod", rr.LineStrips3D([[[0, 0, 0], [0, 0, -ROD_LENGTH_MM]]],
                                                 colors=[(120, 120, 120, 255)], radii=[2.0],
                                                 labels=[f"rod {ROD_LENGTH_MM:g} mm"]), static=True)
        rec.log("rig/isl/linkage", rr.LineStrips3D([], colors=[(230, 160, 30, 255)], radii=[3.0]),
                static=True)
        for group in ("q/translation_mm", "q/rotation_deg", "wrench/force_N", "wrench/moment_Nmm"):
            rec.log(f"timeseries/{group}/load_applied",
                    rr.SeriesPoints(names="load applied", colors=[_APPLIED], markers="up",
                                    marker_sizes=6.0), static=True)
            rec.log(f"timeseries/{group}/load_removed",
                    rr.SeriesPoints(names="load removed", colors=[_REMOVED], markers="down",
                                    marker_sizes=6.0), static=True)
        rec.log("timeseries/protocol/active_load",
                rr.SeriesLines(names="active load (1..6 = fx..mz, 0 = none)"), static=True)
        rec.set_time("time", duration=0.0)
        rec.log("events", rr.TextLog(
            f"3D scene: tibial motion exaggerated x{self.exaggerate:g} (tibia drawn at "
            f"T_eq pose({self.exaggerate:g} q); ISL linkage by inverse kinematics), at about "
            f"{self.scene_rate_Hz:g} Hz (from the time-series rows); forces {FORCE_MM_PER_N:g} mm per N."))
        rec.reset_time()


def replay_blueprint(*, extra: tuple[Any, ...] = (), whole_session: bool = True) -> Any:
    """3D rig beside q, wrench, protocol and (tabbed) raw-voltage plots, and the event log
    (``extra`` views go below the log: the live view's operator cues). ``whole_session``: every
    plot opens on the whole recording (:func:`kneerig.viz.series_view`); else rerun's own
    default range (the live view, where the session is still growing)."""
    import rerun.blueprint as rrb

    from kneerig import viz

    def series_view(origin: str, name: str) -> Any:
        if whole_session:
            return viz.series_view(origin, name)
        return rrb.TimeSeriesView(origin=origin, name=name)

    plots = rrb.Vertical(
        series_view("/timeseries/q/translation_mm", "q: translation (mm)"),
        series_view("/timeseries/q/rotation_deg", "q: rotation (deg)"),
        rrb.Tabs(
            series_view("/timeseries/wrench/force_N", "force at tibial origin (N)"),
            series_view("/timeseries/wrench/moment_Nmm", "moment (N mm)"),
            series_view("/timeseries/volts/isl", "ISL volts (V)"),
            series_view("/timeseries/volts/load_cell", "load-cell volts (V)"),
            series_view("/timeseries/protocol", "active load"),
            series_view("/timeseries/jcs/translation_mm", "JCS translation (mm)"),
            series_view("/timeseries/jcs/rotation_deg", "JCS rotation (deg)"),
        ),
        rrb.TextLogView(origin="/events", name="events"),
        *extra,
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="/rig", name="rig (3D)"), plots, column_shares=[1, 1]),
        rrb.TimePanel(timeline="time"),
        collapse_panels=False,
    )


def replay_recording(
    path: str | Path,
    target: Any,
    *,
    exaggerate: float = DEFAULT_EXAGGERATION,
    scene_rate_Hz: float = DEFAULT_SCENE_RATE_HZ,
    baseline_s: float = DEFAULT_BASELINE_S,
    calibration_file: str | None = None,
    series_rate_Hz: float | None = DEFAULT_SERIES_RATE_HZ,
) -> ReplaySummary:
    """Replay ``path`` into ``target`` (a path for ``.rrd`` or a :class:`kneerig.viz.Target`).

    Parameters
    ----------
    path : str or Path
        The MCAP recording.
    target : str or kneerig.viz.Target
    exaggerate : float
        Factor on the drawn motion (joint variables about the equilibrium).
    scene_rate_Hz : float
        Rate of the 3D scene, drawn from every ``round(row_rate / scene_rate_Hz)``-th time-series
        row (so at most the series rate).
    baseline_s : float
        Baseline before a series' first load that defines its ``T_eq`` (the reduction's default 5 s).
    calibration_file : str, optional
        Calibration JSON used instead of the recording's.
    series_rate_Hz : float or None
        Display rate of the 24 time series: rows are means over bins of ``1 / series_rate_Hz`` s
        (see the module docstring; default 100 Hz). ``None``: every sample (``--full-rate``).

    Returns
    -------
    ReplaySummary
    """
    from recordings.reader import read_header
    from kneerig import viz
    from reduction.calibration import Calibration, load_calibration_file

    for name, value in (("--exaggerate", exaggerate), ("--scene-rate-hz", scene_rate_Hz),
                        ("--baseline-s", baseline_s),
                        ("--series-rate-hz", 1.0 if series_rate_Hz is None else series_rate_Hz)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise BadInputError(f"{name} must be a positive number, got {value!r}")
    for name, value in (("--scene-rate-hz", scene_rate_Hz), ("--series-rate-hz", series_rate_Hz)):
        if value is not None and not MIN_RATE_HZ <= value <= MAX_RATE_HZ:
            raise BadInputError(f"{name} must be between {MIN_RATE_HZ:g} and {MAX_RATE_HZ:g} Hz, "
                                f"got {value!r}")
    header = read_header(path)
    from reduction.entry import kind_of_session

    if kind_of_session(header.session) == "laxity":  # kneerig import simvitro: JCS, loads, holds
        if calibration_file is not None:
            raise BadInputError("--calibration does not apply to an imported simVITRO recording")
        from reduction.replay_simvitro import replay_imported

        return replay_imported(path, target, header=header, series_rate_Hz=series_rate_Hz)
    if calibration_file is not None:
        from reduction.calibration import resolve_calibration

        cal = resolve_calibration(load_calibration_file(calibration_file), header.calibration,
                                  where=f"recording {str(path)!r}")
    else:
        cal = Calibration.from_dict(header.calibration, source="the recording")
    with viz.open_stream(target, blueprint=replay_blueprint(),
                         name=f"replay {viz.recording_label(path)}") as rec:
        rp = _Replayer(rec, header, cal, exaggerate=float(exaggerate),
                       scene_rate_Hz=float(scene_rate_Hz), baseline_s=float(baseline_s),
                       series_rate_Hz=None if series_rate_Hz is None else float(series_rate_Hz),
                       pipelined=True)
        rp.static()
        try:
            _replay_pass(rp, path)
        except BaseException as exc:  # the drawing thread ends before the stream closes
            unraised = rp.stop_drawing()
            if unraised is not None:
                exc.add_note(f"(drawing the rows had failed as well: {unraised!r})")
            raise
    return rp.summary


def _replay_pass(rp: _Replayer, path: str | Path) -> None:
    """The one streaming pass of :func:`replay_recording` (blocks paired across the devices,
    events in file order), then what is still held, and the closing notes."""
    from recordings import recording_format as rf
    from recordings.reader import RecordingReader
    from recordings.walker import BlockPairer

    pairer = BlockPairer((rf.TOPIC_ISL, rf.TOPIC_LOADCELL))  # bounded: 64 sequences wait
    reader = RecordingReader(path)  # CRCs checked; damaged chunks skipped and reported
    for item in reader:
        if isinstance(item, tuple):
            pair = pairer.feed(*item)
            if pair is not None:
                seq, b_isl, b_lc = pair
                if (b_isl.t0_ns != b_lc.t0_ns or b_isl.n_samples != b_lc.n_samples
                        or b_isl.n_channels != 6 or b_lc.n_channels != 6):
                    rp.summary.notes.append(f"block {seq}: devices disagree; skipped")
                    continue
                rp.add_block((seq, b_isl.t0_ns, b_isl.period_ns, b_isl.volts, b_lc.volts))
        elif isinstance(item, rf.ProtocolEvent):
            rp.event(item)
    if pairer.close():
        rp.summary.notes.append(f"{pairer.unpaired} block(s) without a partner on the other device; "
                                "skipped")
    rp.resolve()
    rp.drain(final=True)
    rp.flush()
    rp.finish_drawing()  # the counts below are complete from here on
    report = reader.report
    rp.rec.set_time("time", duration=0.0)
    if report.problem:
        rp.summary.notes.append(f"recording: {report.problem}")
        rp.rec.log("events", rr_text_warn(f"recording: {report.problem}"))
    if rp.summary.n_samples == 0:
        raise RecordingError(f"{path}: no paired ISL/load-cell samples to replay")
    if rp.summary.scene_unreached:
        share = 100.0 * rp.summary.scene_unreached / max(rp.summary.scene_frames, 1)
        rp.summary.notes.append(
            f"at x{rp.exaggerate:g}, {share:.2g}% of the drawn poses are beyond the ISL's reach; "
            f"the linkage there does not meet the tibia (try --exaggerate {max(rp.exaggerate / 2, 1):g})")
    for note in rp.summary.references:
        rp.rec.log("events", rr_text_info(note))


def rr_text_warn(text: str) -> Any:
    import rerun as rr

    return rr.TextLog(text, level="WARN")


def rr_text_info(text: str) -> Any:
    import rerun as rr

    return rr.TextLog(text, level="INFO")


__all__ = ["replay_recording", "replay_blueprint", "ReplaySummary",
           "DEFAULT_EXAGGERATION", "DEFAULT_SCENE_RATE_HZ", "DEFAULT_SERIES_RATE_HZ"]
