"""The live view: replay's rerun scene fed piece by piece while a session records, plus cues.

:class:`LiveScene` is :mod:`reduction.replay`'s scene (same entity paths, blueprint, decimation)
fed as the samples arrive (the realtime engine's 20 ms previews, or ``follow``'s blocks) and
flushed at once. Until a series' reference pose is known (the baseline before its first load,
as replay) q is shown relative to the series' first block (stated in the event log); from the
first load on it is replay's q.

:class:`OperatorCues` (per applied load, dof ``d`` = the load's index): the current creep rate
of ``q[d]`` (mm/s or deg/s: the slope at the newest row of a two-exponential creep fit with
free time constants to every row since the load, :class:`CreepFit`), a "settled" marker at the
first update where it is below the reduction's creep threshold
(:class:`reduction.options.MeasureOptions`) for every pair of time constants the data do not
rule out (all six dofs' rows weigh in on the shared time constants), the time left until the read window, and the
read-window mean +- SD of this repeat against the earlier repeats of the same load. Text panel
``live/cues``; plot series and markers under ``timeseries/cues`` and ``timeseries/q/*/settled``.

:class:`LiveTee` is an :class:`acquisition.engine.Sink`: every call goes to the MCAP writer
first; display work goes on a bounded queue served by one thread (pieces are dropped when it
is full, said once on stderr); a failing or closed viewer ends only the display.

Arrays: sample pieces ``v_isl``, ``v_lc`` ``(n, 6)`` V; rows ``t`` ``(m,)`` s from the session
start, ``q`` ``(m, 6)`` (mm, rad).
"""

from __future__ import annotations

import math
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, NS_PER_S, WRENCH_NAMES
from kneerig.errors import BadInputError
from kneerig.options import default_of
from reduction.options import MeasureOptions, ReplayOptions
from reduction.replay import _Replayer, _Slot, replay_blueprint

CREEP_MIN_SPAN_S = 1.0
"""No rate (and no settled marker) before the fitted rows span this long."""
QUEUE_BLOCKS = 512
"""Display queue: sample pieces (the engine's 20 ms previews, or whole block pairs) waiting
for the display thread, about 10 s of previews (events are never dropped)."""
END_WAIT_S = 10.0
"""At the session's end, the longest wait for the display to show what is queued and close."""
LIVE_MODES = ("spawn", "serve", "connect", "save")
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"  # rerun's own default viewer port


def note(text: str) -> None:
    print(f"kneerig: note: {text}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# the scene
# ---------------------------------------------------------------------------------------------
class LiveScene(_Replayer):
    """Replay's scene fed incrementally: :meth:`add_block` logs the block's rows at once."""

    def __init__(self, rec: Any, header: Any, calibration: Any, *, cues: OperatorCues | None,
                 **kw: Any) -> None:
        super().__init__(rec, header, calibration, **kw)
        self.cues = cues
        self.provisional: set[int] = set()
        self.eager = True  # log each block's rows at once (False: the caller calls flush())

    def add_block(self, item: tuple[int, int, int, np.ndarray, np.ndarray]) -> None:
        _seq, t0, period, v_isl, _v_lc = item
        n = v_isl.shape[0]
        t = t0 + period * np.arange(n, dtype=np.int64)
        k = self.slot_index(t)
        for kk in np.unique(k):
            slot = self._slot_for(int(kk))
            if slot.T_eq is None:  # provisional: the pose of the series' first block shown
                from reduction.calibration import compute_femur_tibia

                slot.v_eq = v_isl[k == kk].mean(axis=0)
                slot.T_eq = compute_femur_tibia(slot.v_eq[None, :], self.cal.isl)[0]
                self.provisional.add(id(slot))
                self.say(float((t[0] - self.start_ns) / NS_PER_S),
                          f"live: q of {slot.name} is relative to its first block until its first "
                          "load's baseline is read (then as replay)")
        super().add_block(item)
        if self.eager:
            self.flush(complete=False)  # at once (replay batches 20k rows)

    def resolve(self) -> None:
        waiting = [s for s in self.slots if id(s) in self.provisional
                   and s.first_load_ns is not None and self.last_end_ns >= s.first_load_ns]
        saved = {id(s): (s.v_eq, s.T_eq) for s in waiting}
        for s in waiting:
            s.v_eq = s.T_eq = None
        super().resolve()
        for s in waiting:
            if s.T_eq is None:
                s.v_eq, s.T_eq = saved[id(s)]
            else:
                self.provisional.discard(id(s))

    def event(self, ev: Any) -> None:
        if not self.eager:
            self.flush(complete=False)  # the rows before the event first (the cues' order)
        super().event(ev)
        if self.cues is not None:
            self.cues.event(ev, (ev.t_ns - self.start_ns) / NS_PER_S)

    def rows_logged(self, t: np.ndarray, q: np.ndarray, slot: _Slot) -> None:
        if self.cues is not None:
            self.cues.rows(t, q)

    def finish(self) -> None:
        """Everything still held (a series never loaded) is shown with replay's fallback."""
        self.resolve()
        self.drain(final=True)
        self.flush()
        if self.cues is not None:
            self.cues.publish(force=True)

    def say(self, t_s: float, text: str) -> None:
        """One INFO line in the event log at ``t_s``."""
        import rerun as rr

        self.rec.set_time("time", duration=t_s)
        self.rec.log("events", rr.TextLog(text, level="INFO"))
        self.rec.reset_time()


def live_blueprint() -> Any:
    """Replay's layout with the operator cues (text panel and creep-rate plot) added."""
    import rerun.blueprint as rrb

    return replay_blueprint(extra=(
        rrb.Horizontal(rrb.TextDocumentView(origin="/live/cues", name="operator cues"),
                       rrb.TimeSeriesView(origin="/timeseries/cues", name="creep rate")),))


# ---------------------------------------------------------------------------------------------
# operator cues
# ---------------------------------------------------------------------------------------------
CREEP_TAUS_S = tuple(float(x) for x in np.geomspace(0.2, 30.0, 24))
"""Grid of the creep fit's time constants (s); a pair is at least two grid steps apart."""
SETTLED_MARGIN_SE = 0.0
"""Settled: the rate's magnitude plus this many of its standard errors is below the threshold.
0: the estimate itself (``bench/bench_live.py --cues-seeds``, before
:data:`SETTLED_PROFILE_DELTA`: 1 SE made 39% instead of 54% of the markers land within a block
of the true crossing, fewer early but many more late)."""
SETTLED_PROFILE_DELTA = 4.0
"""Settled only when the rate is below the threshold for every pair of time constants the data
do not rule out: the pairs whose score (``n log RSS`` plus the other evidence, i.e. -2 log
likelihood up to a constant) is within this of the best (4: a 2-sigma profile interval). The
rate's SE holds the time constants fixed, and a pair of short ones fitted to the first seconds
can make a creeping dof look settled. ``bench/bench_live.py --cues-seeds 12 --cues-only``
(72 loads, paper noise): best pair only, 14 markers more than a block before the true crossing
(by up to 2.5 s), 53% within a block; with this and the other dofs' evidence
(:meth:`OperatorCues._prior`), 1 (by 0.59 s), 42% within a block, the rest late."""
CUE_UPDATE_S = 0.5
"""The rate is refitted this often (s of data; a finer step gave more early markers from noise
dips: 46% instead of 54% within 0.5 s of the true crossing, ``bench/bench_live.py
--cues-seeds 4``)."""
CUE_TEXT_S = 0.5
"""The text panel is redrawn at most this often (s of data), and at every load event."""
CREEP_SKIP_S = 0.02
"""Rows this soon after a load are left out of the fit (a bin may hold samples from before)."""


class CreepFit:
    """The creep rate of one dof after a load step: a two-exponential fit with free time constants.

    ``x(t) = c + b1 exp(-t / tau_a) + b2 exp(-t / tau_b)`` (``t`` s since the load) is fitted by
    least squares to every row so far, over the pairs ``tau_a < tau_b`` of
    :data:`CREEP_TAUS_S`; the rate is the best pair's ``dx/dt`` at the newest row. The sums the
    normal equations need are kept per time constant, so each :meth:`add` costs O(rows x grid^2)
    and each :meth:`rate` 253 3x3 solves, however long the hold.
    """

    def __init__(self, taus: tuple[float, ...] = CREEP_TAUS_S) -> None:
        self.inv = 1.0 / np.asarray(taus, dtype=float)
        m = self.inv.size
        self.n = 0
        self.t_last = 0.0
        self.t_first: float | None = None
        self.x0 = 0.0
        self.last_se = 0.0
        self.last_hi = 0.0
        self.sx = 0.0
        self.sxx = 0.0
        self.se = np.zeros(m)
        self.sex = np.zeros(m)
        self.see = np.zeros((m, m))
        ia, ib = np.triu_indices(m, k=2)
        self.pairs = (ia, ib)

    def add(self, t: np.ndarray, x: np.ndarray) -> None:
        """Rows ``t`` (s since the load, ``(n,)``) and values ``x`` ``(n,)``."""
        if not t.size:
            return
        if self.t_first is None:
            self.x0 = float(x[0])  # centred: the sums of squares keep their digits
        x = x - self.x0
        E = np.exp(-t[:, None] * self.inv[None, :])
        self.n += t.size
        self.sx += float(x.sum())
        self.sxx += float(x @ x)
        self.se += E.sum(axis=0)
        self.sex += E.T @ x
        self.see += E.T @ E
        self.t_last = float(t[-1])
        if self.t_first is None:
            self.t_first = float(t[0])

    @property
    def span_s(self) -> float:
        return 0.0 if self.t_first is None else self.t_last - self.t_first

    def _solve(self) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients ``(pairs, 3)`` and residual sums of squares ``(pairs,)`` of every pair."""
        ia, ib = self.pairs
        k = ia.size
        G = np.empty((k, 3, 3))
        G[:, 0, 0] = self.n
        G[:, 0, 1] = G[:, 1, 0] = self.se[ia]
        G[:, 0, 2] = G[:, 2, 0] = self.se[ib]
        G[:, 1, 1] = self.see[ia, ia]
        G[:, 2, 2] = self.see[ib, ib]
        G[:, 1, 2] = G[:, 2, 1] = self.see[ia, ib]
        r = np.stack([np.full(k, self.sx), self.sex[ia], self.sex[ib]], axis=1)
        with np.errstate(all="ignore"):
            try:
                c = np.linalg.solve(G, r[:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                c = np.stack([np.linalg.lstsq(g, v, rcond=None)[0] for g, v in zip(G, r)])
            rss = self.sxx - np.einsum("ij,ij->i", c, r)
        rss[~np.isfinite(rss)] = np.inf
        return c, np.maximum(rss, 1e-300)

    def evidence(self) -> np.ndarray | None:
        """``n log(RSS)`` per pair (the profile log-likelihood, up to constants), or None."""
        if self.n < 10:
            return None
        return self.n * np.log(self._solve()[1])

    def rate(self, prior: np.ndarray | None = None) -> float | None:
        """``dx/dt`` (units of x per s) at the newest row, or None with fewer than 10 rows.

        Also sets ``last_se`` (its SE, time constants fixed) and ``last_hi`` (the largest
        ``|dx/dt|`` over the pairs within :data:`SETTLED_PROFILE_DELTA` of the best score).

        ``prior``: the :meth:`evidence` of earlier loads of the same specimen, summed (a linear
        viscoelastic specimen creeps with the same time constants under every load), added to
        this load's when the pair of time constants is chosen.
        """
        if self.n < 10:
            return None
        ia, ib = self.pairs
        c, rss = self._solve()
        score = self.n * np.log(rss) + (0.0 if prior is None else prior)
        j = int(np.argmin(score))
        t = self.t_last
        with np.errstate(all="ignore"):
            A, B = self.inv[ia], self.inv[ib]
            every = np.abs(A * np.exp(-t * A) * c[:, 1] + B * np.exp(-t * B) * c[:, 2])
            near = (score <= score[j] + SETTLED_PROFILE_DELTA) & np.isfinite(every)
        a, b = self.inv[ia[j]], self.inv[ib[j]]
        g = np.array([0.0, -a * math.exp(-t * a), -b * math.exp(-t * b)])
        self.last_se = 0.0
        if self.n > 3:  # the rate's standard error for this pair (time constants held fixed)
            G = self._gram(j)
            with np.errstate(all="ignore"):
                try:
                    var = float(rss[j] / (self.n - 3) * g @ np.linalg.solve(G, g))
                except np.linalg.LinAlgError:
                    var = float("inf")
            self.last_se = math.sqrt(var) if math.isfinite(var) and var > 0 else 0.0
        rate = float(g @ c[j])
        self.last_hi = max(abs(rate), float(np.max(every[near], initial=0.0)))
        return rate

    def _gram(self, j: int) -> np.ndarray:
        ia, ib = self.pairs
        i, k = ia[j], ib[j]
        return np.array([[self.n, self.se[i], self.se[k]],
                         [self.se[i], self.see[i, i], self.see[i, k]],
                         [self.se[k], self.see[i, k], self.see[k, k]]])


@dataclass
class _Load:
    series: str
    index: int
    repeat: int
    t_load: float
    fit: CreepFit = field(default_factory=CreepFit)
    others: list[CreepFit] = field(default_factory=lambda: [CreepFit() for _ in range(6)])
    """Fits of every dof of this load (the loaded dof's unused): their evidence of the shared
    time constants is added to the loaded dof's (:meth:`OperatorCues._prior`)."""
    rate: float | None = None
    settled_at: float | None = None
    window_mean: float | None = None
    window_sd: float | None = None
    window_n: int = 0
    next_fit: float = 0.0
    w_n: int = 0
    w_s: float = 0.0
    w_ss: float = 0.0
    w_n_done: int = 0
    w_s_done: float = 0.0
    w_ss_done: float = 0.0
    removed: bool = False


class OperatorCues:
    """Per applied load: creep rate, settled marker, time to the read window, repeat statistics.

    Parameters
    ----------
    rec : rerun.RecordingStream
    read_window_s : (float, float)
        The protocol's read window after a load (s).
    creep_mm_per_s, creep_deg_per_s : float
        The reduction's creep thresholds (settled = the rate's magnitude below them).
    """

    def __init__(self, rec: Any, *, read_window_s: tuple[float, float],
                 creep_mm_per_s: float = default_of(MeasureOptions, "creep_mm_per_s"),
                 creep_deg_per_s: float = default_of(MeasureOptions, "creep_deg_per_s")) -> None:
        self.rec = rec
        self.read_window = (float(read_window_s[0]), float(read_window_s[1]))
        self.thr = (float(creep_mm_per_s), float(creep_deg_per_s))
        self.load: _Load | None = None
        self.done: dict[tuple[str, int], list[_Load]] = {}
        self.now = 0.0
        self.settled: list[tuple[str, int, int, float]] = []  # (series, load, repeat, t)
        self.evidence: np.ndarray | None = None  # of the finished loads' creep fits
        self._styled = False
        self._last_text = ""
        self._last_pub = -math.inf
        self._rates: list[tuple[float, float, float]] = []

    @staticmethod
    def unit(index: int) -> str:
        return "mm" if index < 3 else "deg"

    def _dof(self, q: np.ndarray, index: int) -> np.ndarray:
        return q[:, index] * (DEG_PER_RAD if index >= 3 else 1.0)

    def event(self, ev: Any, t: float) -> None:
        if ev.kind == "load_applied" and 0 <= ev.load_index <= 5:
            self.load = _Load(series=ev.series, index=ev.load_index, repeat=ev.repeat, t_load=t)
            self.now = t
            self.publish(force=True)
        elif ev.kind == "load_removed" and self.load is not None:
            self.load.removed = True
            ev_load = self.load.fit.evidence()
            if ev_load is not None:
                self.evidence = ev_load if self.evidence is None else self.evidence + ev_load
            self.done.setdefault((self.load.series, self.load.index), []).append(self.load)
            self.now = t
            self.publish(force=True)
            self.load = None

    def rows(self, t: np.ndarray, q: np.ndarray) -> None:
        """Rows ``t`` (s) and ``q`` ``(n, 6)`` just logged: update the cues as the data go, in
        steps of :data:`CUE_UPDATE_S` (so a backlog gives the same cues as live arrival)."""
        ld = self.load
        if ld is None or not t.size:
            if t.size:
                self.now = max(self.now, float(t[-1]))
            self.publish()
            return
        sel = t > ld.t_load + CREEP_SKIP_S
        if not np.any(sel):
            return
        tt, xx = t[sel], self._dof(q[sel], ld.index)
        qq = q[sel]
        w0, w1 = (ld.t_load + self.read_window[0], ld.t_load + self.read_window[1])
        inw = (tt >= w0) & (tt <= w1)
        if np.any(inw):  # running read-window statistics (sums)
            ld.w_n += int(np.count_nonzero(inw))
            ld.w_s += float(xx[inw].sum())
            ld.w_ss += float((xx[inw] ** 2).sum())
        i, n = 0, tt.size
        while i < n:
            k = max(int(np.searchsorted(tt, ld.next_fit, side="left")), i)
            if k >= n:  # no update due in the rest
                if tt[-1] <= w1:
                    ld.fit.add(tt[i:] - ld.t_load, xx[i:])
                    self._add_others(ld, tt[i:] - ld.t_load, qq[i:])
                break
            if tt[k] <= w1:  # after the read window the rate is no longer needed
                ld.fit.add(tt[i:k + 1] - ld.t_load, xx[i:k + 1])
                self._add_others(ld, tt[i:k + 1] - ld.t_load, qq[i:k + 1])
            i = k + 1
            ld.next_fit = float(tt[k]) + CUE_UPDATE_S
            self.now = max(self.now, float(tt[k]))
            upto = tt[:k + 1]
            m = int(np.count_nonzero((upto >= w0) & (upto <= w1)))
            self._window_stats(ld, xx[:k + 1][(upto >= w0) & (upto <= w1)] if m else None)
            if tt[k] <= w1 and ld.fit.span_s >= CREEP_MIN_SPAN_S:
                ld.rate = ld.fit.rate(self._prior(ld))
                if ld.rate is not None:
                    self._rate_logged(ld, float(tt[k]), float(xx[k]))
            self.publish()
        self.now = max(self.now, float(t[-1]))
        self._window_stats(ld, None, final=True)
        self._send_rates()
        self.publish()

    def _add_others(self, ld: _Load, t: np.ndarray, q: np.ndarray) -> None:
        for d in range(6):
            if d != ld.index:
                ld.others[d].add(t, self._dof(q, d))

    def _prior(self, ld: _Load) -> np.ndarray | None:
        """The evidence of the time constants besides the loaded dof's own: the earlier loads'
        (loaded dof only) plus this load's other five dofs' (a linear viscoelastic specimen
        creeps with the same time constants in every dof). The other dofs of earlier loads are
        left out: summed over loads they made the choice overconfident (5 of 72 markers more
        than a block early instead of 1, ``bench/bench_live.py --cues-seeds 12 --cues-only``)."""
        out = self.evidence
        for d in range(6):
            if d != ld.index:
                ev = ld.others[d].evidence()
                if ev is not None:
                    out = ev if out is None else out + ev
        return out

    def _send_rates(self) -> None:
        from kneerig import viz

        if not self._rates:
            return
        arr = np.array(self._rates)
        self._rates.clear()
        style = not self._styled
        self._styled = True
        viz.send_scalars(self.rec, "timeseries/cues/creep_rate", arr[:, 0], arr[:, 1],
                         names=["|creep rate| (mm/s or deg/s)"], style=style)
        viz.send_scalars(self.rec, "timeseries/cues/threshold", arr[:, 0], arr[:, 2],
                         names=["creep threshold"], style=style)

    def _window_stats(self, ld: _Load, batch: np.ndarray | None, *, final: bool = False) -> None:
        """Mean +- SD of the read-window rows so far (``final``: every row of this batch)."""
        if final:
            n, s1, s2 = ld.w_n, ld.w_s, ld.w_ss
        else:  # the rows up to an update inside a batch: the earlier batches' sums plus these
            n, s1, s2 = ld.w_n_done, ld.w_s_done, ld.w_ss_done
            if batch is not None:
                n, s1, s2 = n + batch.size, s1 + float(batch.sum()), s2 + float((batch ** 2).sum())
        if final:
            ld.w_n_done, ld.w_s_done, ld.w_ss_done = n, s1, s2
        if n:
            ld.window_n = n
            ld.window_mean = s1 / n
            var = (s2 - n * ld.window_mean ** 2) / (n - 1) if n > 1 else 0.0
            ld.window_sd = math.sqrt(max(var, 0.0))

    def _rate_logged(self, ld: _Load, t: float, x: float) -> None:
        """Log the rate at ``t``; the settled marker the first time it is below the threshold."""
        import rerun as rr

        thr = self.thr[0 if ld.index < 3 else 1]
        self._rates.append((t, abs(ld.rate), thr))  # sent by rows() in one batch
        if ld.settled_at is None and ld.fit.last_hi + SETTLED_MARGIN_SE * ld.fit.last_se < thr:
            ld.settled_at = t
            self.settled.append((ld.series, ld.index, ld.repeat, t))
            group = "q/translation_mm" if ld.index < 3 else "q/rotation_deg"
            self.rec.set_time("time", duration=t)
            self.rec.log(f"timeseries/{group}/settled", rr.Scalars(x))
            self.rec.log("timeseries/cues/settled", rr.Scalars(thr))
            self.rec.log("events", rr.TextLog(
                f"t = {t:.3f} s: settled ({ld.series}, load {WRENCH_NAMES[ld.index]}, "
                f"repeat {ld.repeat + 1}): creep rate {abs(ld.rate):.4g} {self.unit(ld.index)}/s "
                f"< {thr:g}", level="INFO"))
            self.rec.reset_time()

    def text(self) -> str:
        """The text panel (markdown)."""
        ld = self.load
        lines = ["# Operator cues", ""]
        if ld is None:
            lines.append(f"t = {self.now:.1f} s: no load applied")
            return "\n".join(lines)
        u = self.unit(ld.index)
        thr = self.thr[0 if ld.index < 3 else 1]
        elapsed = self.now - ld.t_load
        lines.append(f"**{ld.series}, load {WRENCH_NAMES[ld.index]}, repeat {ld.repeat + 1}** "
                     f"(t = {self.now:.1f} s, {elapsed:.1f} s after the load)")
        if ld.rate is None:
            lines.append(f"- creep rate: (measuring; {CREEP_MIN_SPAN_S:g} s of rows needed)")
        else:
            state = (f"SETTLED since {ld.settled_at - ld.t_load:.1f} s" if ld.settled_at is not None
                     else "creeping")
            lines.append(f"- creep rate: {abs(ld.rate):.4f} +- {ld.fit.last_se:.4f} {u}/s "
                         f"(threshold {thr:g}): {state}")
        w0, w1 = self.read_window
        if elapsed < w0:
            lines.append(f"- read window in {w0 - elapsed:.1f} s ({w0:g}-{w1:g} s after the load)")
        elif elapsed <= w1:
            lines.append(f"- reading: window {w0:g}-{w1:g} s, {w1 - elapsed:.1f} s left")
        else:
            lines.append(f"- read window ({w0:g}-{w1:g} s) passed")
        cur = ("-" if ld.window_mean is None else
               f"{ld.window_mean:.4f} +- {ld.window_sd:.4f} {u} (n = {ld.window_n})")
        lines.append(f"- this repeat, read-window mean +- SD: {cur}")
        prev = [p for p in self.done.get((ld.series, ld.index), []) if p.window_mean is not None]
        if prev:
            means = np.array([p.window_mean for p in prev])
            sd = float(np.std(means, ddof=1)) if means.size > 1 else 0.0
            lines.append(f"- earlier repeats ({means.size}): mean {float(np.mean(means)):.4f} +- "
                         f"{sd:.4f} {u}; " + ", ".join(f"{m:.4f}" for m in means))
        else:
            lines.append("- earlier repeats: none")
        return "\n".join(lines)

    def publish(self, *, force: bool = False) -> None:
        import rerun as rr

        if not force and self.now - self._last_pub < CUE_TEXT_S:
            return
        text = self.text()
        if text == self._last_text and not force:
            return
        self._last_text = text
        self._last_pub = self.now
        self.rec.set_time("time", duration=self.now)
        self.rec.log("live/cues", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
        self.rec.reset_time()

    def static(self) -> None:
        import rerun as rr

        for group in ("q/translation_mm", "q/rotation_deg"):
            self.rec.log(f"timeseries/{group}/settled",
                         rr.SeriesPoints(names="settled", colors=[(30, 120, 230, 255)],
                                         markers="diamond", marker_sizes=7.0), static=True)
        self.rec.log("timeseries/cues/settled",
                     rr.SeriesPoints(names="settled", colors=[(30, 120, 230, 255)],
                                     markers="diamond", marker_sizes=7.0), static=True)


# ---------------------------------------------------------------------------------------------
# building a scene from a session's records
# ---------------------------------------------------------------------------------------------
def header_from_session(session: dict[str, Any], channels: dict[str, tuple[str, tuple[str, ...],
                                                                          tuple[str, ...]]]) -> Any:
    """What :class:`LiveScene` reads of a recording header, from the writer's own inputs."""
    from kneerig import records

    chans = {topic: SimpleNamespace(channel_names=tuple(names), units=tuple(units))
             for topic, (_device, names, units) in channels.items()}
    return SimpleNamespace(session=session, channels=chans,
                           session_start_ns=records.session_start_ns(session))


def make_scene(rec: Any, header: Any, calibration: dict[str, Any], *,
               series_rate_Hz: float | None = default_of(ReplayOptions, "series_rate_hz"),
               scene_rate_Hz: float = default_of(ReplayOptions, "scene_rate_hz"),
               exaggerate: float = default_of(ReplayOptions, "exaggerate"),
               baseline_s: float = default_of(ReplayOptions, "baseline_s"),
               cues: bool = True) -> LiveScene:
    """A :class:`LiveScene` with its static parts and (``cues``) the operator cues logged."""
    from reduction.calibration import Calibration

    protocol = header.session.get("protocol") or {}
    window = tuple(protocol.get("read_window_s", default_of(MeasureOptions, "window_s")))
    cal = Calibration.from_dict(calibration, source="the session")
    oc = OperatorCues(rec, read_window_s=window) if cues else None  # type: ignore[arg-type]
    scene = LiveScene(rec, header, cal, cues=oc, exaggerate=float(exaggerate),
                      scene_rate_Hz=float(scene_rate_Hz), baseline_s=float(baseline_s),
                      series_rate_Hz=None if series_rate_Hz is None else float(series_rate_Hz))
    scene.static()
    if oc is not None:
        oc.static()
        oc.publish(force=True)
    return scene


# ---------------------------------------------------------------------------------------------
# where the live stream goes
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LiveTarget:
    """``mode``: spawn | serve | connect (``url``) | save (``path``, staged by the caller)."""

    mode: str
    url: str = DEFAULT_CONNECT_URL
    path: str | None = None
    bind: str = "127.0.0.1"
    port: int = 9876


def parse_live(text: str) -> LiveTarget:
    """``spawn``, ``serve``, ``connect``, ``connect=ADDR`` or ``save=OUT.rrd`` (one line if bad)."""
    mode, _, value = text.partition("=")
    if mode not in LIVE_MODES:
        raise BadInputError(f"--live must be spawn, serve, connect[=ADDR] or save=OUT.rrd, "
                            f"got {text!r}")
    if mode == "connect":
        if not value:
            return LiveTarget("connect")
        if "://" not in value:
            host, _, port = value.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise BadInputError(f"--live connect=ADDR: ADDR must be HOST:PORT or a rerun URL, "
                                    f"got {value!r}")
            value = f"rerun+http://{host}:{int(port)}/proxy"
        return LiveTarget("connect", url=value)
    if mode == "save":
        if not value:
            raise BadInputError("--live save=OUT.rrd needs a path")
        return LiveTarget("save", path=value)
    if value:
        raise BadInputError(f"--live {mode} takes no value, got {text!r}")
    return LiveTarget(mode)


_ABANDONED: list[Any] = []
"""Streams whose disconnect did not finish in time (never dropped: see :meth:`LiveStream.close`)."""


class LiveStream:
    """A ``rerun.RecordingStream`` to a :class:`LiveTarget` that never stops a recording:
    :meth:`close` is bounded; a spawned viewer that exits is noticed (:attr:`viewer_gone`).

    ``connect`` attaches its sink in :meth:`attach` (rerun's gRPC client waits ~5 s for an
    address where nothing listens: the live view calls it on its own thread); a viewer is
    spawned, a file opened and a server bound at once, so that they refuse before recording.
    """

    def __init__(self, target: LiveTarget, *, blueprint: Any, rec: Any = None,
                 attach: bool = True) -> None:
        import rerun as rr

        from kneerig.viz import APPLICATION_ID

        self.target = target
        self.viewer = None
        self._pending: Any = None
        if rec is None and target.mode == "spawn":
            from kneerig.viewer import spawn_viewer

            self.viewer = spawn_viewer()
        if rec is None:
            rec = rr.RecordingStream(APPLICATION_ID, send_properties=False,
                                     batcher_config=rr.ChunkBatcherConfig(
                                         flush_tick=0.02, flush_num_bytes=1 << 20))
            rec.set_log_time_enabled(False)
            if target.mode == "save":
                rec.save(target.path, default_blueprint=blueprint)
            elif target.mode == "spawn":
                rec.set_sinks(rr.GrpcSink(self.viewer.url), default_blueprint=blueprint)
                note(f"live view: streaming to a rerun viewer on {self.viewer.url}")
            elif target.mode == "serve":
                sink = rr.GrpcServerSink(bind_ip=target.bind, port=target.port)
                rec.set_sinks(sink, default_blueprint=blueprint)
                note(f"live view: serving on {sink.uri} (bound to {target.bind}); connect with "
                     f"`rerun --connect {sink.uri}`")
            else:
                self._pending = blueprint
        self.rec = rec
        if attach:
            self.attach()

    def attach(self) -> None:
        """Connect a ``connect`` target's sink (may wait for a while; idempotent)."""
        import rerun as rr

        if self._pending is None:
            return
        blueprint, self._pending = self._pending, None
        self.rec.set_sinks(rr.GrpcSink(self.target.url), default_blueprint=blueprint)
        note(f"live view: streaming to {self.target.url}")

    @property
    def viewer_gone(self) -> bool:
        return self.viewer is not None and self.viewer.process.poll() is not None

    def close(self, *, timeout_s: float | None = None) -> bool:
        """Flush and disconnect within ``timeout_s`` (default: 10 s for a file, 1 s for a viewer
        or server, which may be gone); False if that did not finish."""
        if timeout_s is None:
            timeout_s = 10.0 if self.target.mode == "save" else 1.0
        from kneerig.viewer import _in_background

        def finish() -> None:
            try:
                self.rec.flush(timeout_sec=timeout_s)
            finally:  # a flush that timed out still disconnects
                self.rec.disconnect()

        done = _in_background(finish, "kneerig-live-close").wait(timeout_s + 1.0)
        if not done:
            # dropping a stream whose gRPC client still retries blocks for seconds (rerun's
            # __del__): it is kept until the process ends and its disconnect finishes alone
            _ABANDONED.append(self.rec)
        if not done or self.target.mode != "save":
            import rerun as rr

            # rerun's at-exit flush would wait (~5 s) for a viewer that is gone or never was
            rr.unregister_shutdown()
        return done


# ---------------------------------------------------------------------------------------------
# the tee sink
# ---------------------------------------------------------------------------------------------
class LiveDisplay:
    """One thread showing queued records on a :class:`LiveScene` (never blocks the caller).

    ``offer_*`` never wait: blocks beyond :data:`QUEUE_BLOCKS` are dropped (said once), events
    are always kept. Any failure of the display ends the display only (said once).
    """

    def __init__(self, make: Callable[[], tuple[LiveStream, LiveScene]], *,
                 queue_blocks: int = QUEUE_BLOCKS,
                 arrival: Callable[[int, int], None] | None = None) -> None:
        self._make = make
        self.queue: deque[tuple[str, Any]] = deque()
        self.cond = threading.Condition()
        self.queue_blocks = int(queue_blocks)
        self.n_blocks_queued = 0
        self.dropped = 0
        self.shown = 0
        self.dead: str | None = None
        self.ending = False
        self.stream: LiveStream | None = None
        self.scene: LiveScene | None = None
        self.arrival = arrival  # bench hook: (t0_ns, n) after a block was handed to rerun
        self.thread = threading.Thread(target=self._run, name="kneerig-live", daemon=True)
        self.thread.start()

    def offer_block(self, item: tuple[int, int, int, np.ndarray, np.ndarray]) -> None:
        with self.cond:
            if self.dead is not None or self.ending:
                return
            if self.n_blocks_queued >= self.queue_blocks:
                if not self.dropped:
                    note("the live view fell behind; dropping display frames (the recording is "
                         "unaffected)")
                self.dropped += 1
                return
            self.queue.append(("block", item))
            self.n_blocks_queued += 1
            self.cond.notify()

    def offer_event(self, ev: Any) -> None:
        with self.cond:
            if self.dead is not None or self.ending:
                return
            self.queue.append(("event", ev))
            self.cond.notify()

    def _die(self, why: str) -> None:
        with self.cond:
            if self.dead is None:
                self.dead = why
                note(f"the live view stopped ({why}); the recording goes on")
            self.queue.clear()
            self.n_blocks_queued = 0

    def _run(self) -> None:
        try:
            self.stream, self.scene = self._make()
        except Exception as error:  # noqa: BLE001 - the display never fails the recording
            self._die(f"{type(error).__name__}: {error}")
            return
        while True:
            with self.cond:
                while not self.queue and not self.ending:
                    self.cond.wait(0.5)
                    if self.stream.viewer_gone:
                        break
                if self.stream.viewer_gone:
                    self._die("the viewer was closed")
                    return
                if not self.queue and self.ending:
                    break
                kind, item = self.queue.popleft()
                if kind == "block":
                    self.n_blocks_queued -= 1
            try:
                if kind == "block":
                    self.scene.add_block(item)
                    self.shown += 1
                    if self.arrival is not None:
                        self.arrival(item[1], item[3].shape[0])
                else:
                    self.scene.event(item)
            except Exception as error:  # noqa: BLE001
                self._die(f"{type(error).__name__}: {error}")
                return
        try:
            self.scene.finish()
        except Exception as error:  # noqa: BLE001
            self._die(f"{type(error).__name__}: {error}")

    def end(self, *, timeout_s: float = END_WAIT_S) -> bool:
        """Show what is queued (at most ``timeout_s``), then close the stream; True if clean."""
        with self.cond:
            self.ending = True
            self.cond.notify()
        self.thread.join(timeout_s)
        if self.thread.is_alive():
            self._die(f"it did not finish within {timeout_s:g} s")
            return False
        if self.stream is None:
            return False
        ok = self.stream.close()
        if not ok and self.dead is None:
            note("the live view could not send everything before closing")
        return ok and self.dead is None


class LiveTee:
    """An :class:`acquisition.engine.Sink` writing to ``writer`` and showing on ``display``.

    Every call reaches the writer first and unchanged; the display gets ISL/load-cell block
    pairs (paired by sequence) and events through :class:`LiveDisplay`'s bounded queue.
    ``on_end`` runs once when the display is done (e.g. commit a saved .rrd).
    """

    def __init__(self, writer: Any, display: LiveDisplay, *,
                 on_end: Callable[[bool], None] | None = None) -> None:
        from kneerig import records

        self.writer = writer
        self.display = display
        self.on_end = on_end
        self._isl = records.TOPIC_ISL
        self._half: dict[int, tuple[int, int, np.ndarray]] = {}
        self._ended = False
        self._previews = 0  # pieces shown before their block is written (realtime engine)

    @property
    def broken(self) -> bool:
        return self.writer.broken

    def write_block(self, topic: str, *, sequence: int, t0_ns: int, period_ns: int,
                    volts: np.ndarray) -> None:
        self.writer.write_block(topic, sequence=sequence, t0_ns=t0_ns, period_ns=period_ns,
                                volts=volts)
        if self._previews:
            return  # shown already, piece by piece
        try:
            if topic == self._isl:
                self._half[sequence] = (t0_ns, period_ns, volts)
            else:
                first = self._half.pop(sequence, None)
                if first is not None and first[0] == t0_ns and first[2].shape == volts.shape:
                    self.display.offer_block((sequence, t0_ns, period_ns, first[2], volts))
                if len(self._half) > 64:
                    self._half.clear()
        except Exception:  # noqa: BLE001, S110 - the display never fails the recording
            pass

    def preview(self, *, t0_ns: int, period_ns: int, pot: np.ndarray, bridge: np.ndarray) -> None:
        """Samples whose time has passed, before their block is written (``acquisition.engine``
        calls this with ``realtime``): shown at once; the writer is not involved."""
        try:
            self._previews += 1
            self.display.offer_block((-self._previews, t0_ns, period_ns, pot, bridge))
        except Exception:  # noqa: BLE001, S110 - the display never fails the recording
            pass

    def write_event(self, event: Any) -> None:
        self.writer.write_event(event)
        try:
            self.display.offer_event(event)
        except Exception:  # noqa: BLE001, S110 - nor does an event it cannot show
            pass

    def flush(self, t_ns: int) -> None:
        self.writer.flush(t_ns)

    def maybe_flush(self, t_ns: int) -> Any:
        return self.writer.maybe_flush(t_ns)

    def close(self) -> None:
        try:
            self.writer.close()
        finally:
            self.end()

    def abandon(self) -> None:
        try:
            self.writer.abandon()
        finally:
            self.end()

    def end(self) -> None:
        """Finish the display (bounded; idempotent)."""
        if self._ended:
            return
        self._ended = True
        ok = False
        try:
            ok = self.display.end()
        except Exception as error:  # noqa: BLE001
            note(f"the live view did not close cleanly ({type(error).__name__}: {error})")
        d = self.display
        if d.dropped:
            note(f"live view: {d.shown} blocks shown, {d.dropped} not shown (the display fell "
                 "behind)")
        if self.on_end is not None:
            self.on_end(ok)


def make_live_tee(writer: Any, *, session: dict[str, Any], calibration: dict[str, Any],
                  target: LiveTarget, on_end: Callable[[bool], None] | None = None,
                  rec: Any = None, arrival: Callable[[int, int], None] | None = None,
                  series_rate_Hz: float | None = default_of(ReplayOptions, "series_rate_hz")
                  ) -> LiveTee:
    """A :class:`LiveTee` over ``writer`` (a :class:`recordings.writer.RecordingWriter`).

    The stream is opened here (a viewer that cannot start refuses in one line, before the
    recording exists); the scene is built on the display thread.
    """
    stream = LiveStream(target, blueprint=live_blueprint(), rec=rec, attach=False)
    header = header_from_session(session, writer.channels_spec)

    def make() -> tuple[LiveStream, LiveScene]:
        stream.attach()  # on the display thread: the recording starts at once
        return stream, make_scene(stream.rec, header, calibration, series_rate_Hz=series_rate_Hz)

    return LiveTee(writer, LiveDisplay(make, arrival=arrival), on_end=on_end)


__all__ = [
    "CreepFit",
    "LiveDisplay",
    "LiveScene",
    "LiveStream",
    "LiveTarget",
    "LiveTee",
    "OperatorCues",
    "header_from_session",
    "live_blueprint",
    "make_live_tee",
    "make_scene",
    "parse_live",
]
