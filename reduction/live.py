"""The live view: replay's rerun scene fed piece by piece while a session records, plus cues.

:class:`LiveScene` is :mod:`reduction.replay`'s scene (same entity paths, blueprint, decimation)
fed as the samples arrive (the realtime engine's 20 ms previews, or ``follow``'s blocks) and
flushed at once. Until a series' reference pose is known (the baseline before its first load,
as replay) q is shown relative to the series' first block (stated in the event log); from the
first load on it is replay's q.

:class:`OperatorCues` (per applied load, dof ``d`` = the load's index): the current creep rate
of ``q[d]`` (mm/s or deg/s) from one quasi-linear viscoelastic creep model of the whole series
(:class:`SharedCreep`: every step, in every dof, creeps with the same amplitudes and time
constants), refitted every :data:`CUE_UPDATE_S`; a "settled" marker at the first row at or
after the time the last fit says the rate falls below the reduction's creep threshold
(:class:`reduction.options.MeasureOptions`); the time left until the read window, and the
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
import os
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, NS_PER_S, WRENCH_NAMES
from kneerig.errors import BadInputError
from kneerig.options import default_of
from kneerig.viewer import viewer_url
from kneerig.viz import DEFAULT_SERVE_PORT, SERVE_BIND_IP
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
DEFAULT_CONNECT_URL = viewer_url(DEFAULT_SERVE_PORT)  # rerun's own default viewer port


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
                if self.cues is not None:  # the rows so far, in the new reference's frame
                    self.cues.reframe(_pose_q(saved[id(s)][1], s.T_eq))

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


def _pose_q(T_old: np.ndarray, T_new: np.ndarray) -> np.ndarray:
    """q (mm, deg) of the pose ``T_new`` relative to ``T_old`` (4 x 4 each)."""
    from acquisition.rigid import invert, q_from_pose

    q = q_from_pose(invert(T_old) @ T_new)
    return np.concatenate([q[:3], q[3:] * DEG_PER_RAD])


def live_blueprint() -> Any:
    """Replay's layout with the operator cues (text panel and creep-rate plot) added."""
    import rerun.blueprint as rrb

    return replay_blueprint(extra=(
        rrb.Horizontal(rrb.TextDocumentView(origin="/live/cues", name="operator cues"),
                       rrb.TimeSeriesView(origin="/timeseries/cues", name="creep rate")),),
        whole_session=False)


# ---------------------------------------------------------------------------------------------
# operator cues
# ---------------------------------------------------------------------------------------------
CREEP_TAUS_S = tuple(float(x) for x in np.geomspace(0.2, 30.0, 24))
"""Grid of the creep model's time constants (s); a pair is at least two grid steps apart."""
SETTLED_PROFILE_DELTA = 0.0
"""The settled marker waits until the rate is below the threshold for every pair of time
constants whose chi-square (with the earlier windows' evidence) is within this of the best.
0: the best pair alone (the neighbouring grid pairs extrapolate the crossing later);
``bench/bench_live.py --cues-only`` measures how often the marker lands within one block of
the true crossing."""
CUE_UPDATE_S = 0.5
"""The creep model is refitted this often (s of data); between fits the settled marker fires
at the first row at or after the crossing the last fit predicts."""
CUE_TEXT_S = 0.5
"""The text panel is redrawn at most this often (s of data), and at every load event."""
CREEP_SKIP_S = 0.02
"""Rows this soon after a step (a load or its removal) are left out of the fit (a bin may hold
samples from before), and rows this close before it (``/ 3``)."""
CREEP_MAX_STEPS = 4
"""Steps (loads) one window of :class:`SharedCreep` holds; a window is closed at each removal
and series start, or before a step beyond this."""


class _CreepSums:
    """Sufficient statistics of the rows since ``W0``: base columns ``[1, E_tau(t - W0)`` for
    every grid ``tau``, and per step ``s``: ``H(t - t_s), H E_tau(t - t_s)]`` (``E_tau(u) =
    exp(-u / tau)``); Gram ``G``, cross products ``R`` ``(nb, 6)``, ``xx`` ``(6,)``."""

    def __init__(self, W0: float, inv: np.ndarray, max_steps: int, *,
                 from_step: bool = False) -> None:
        self.W0, self.inv = float(W0), inv
        self.steps: list[float] = []
        self.max_steps = max_steps
        self.nb = 1 + inv.size + max_steps * (1 + inv.size)
        self.G = np.zeros((self.nb, self.nb))
        self.R = np.zeros((self.nb, 6))
        self.xx = np.zeros(6)
        self.n = 0
        self.x0: np.ndarray | None = None
        self.from_step = from_step

    def add(self, t: np.ndarray, x: np.ndarray) -> None:
        if self.x0 is None:
            self.x0 = x[0].copy()  # centred: the sums of squares keep their digits
        x = x - self.x0
        m = self.inv.size
        nb = 1 + m + len(self.steps) * (1 + m)  # the columns of steps not taken yet are 0
        B = np.zeros((t.size, nb))
        B[:, 0] = 1.0
        B[:, 1:1 + m] = np.exp(-(t - self.W0)[:, None] * self.inv)
        for j, ts in enumerate(self.steps):
            u = t - ts
            h = u >= 0
            o = 1 + m + j * (1 + m)
            B[:, o] = h
            B[:, o + 1:o + 1 + m] = h[:, None] * np.exp(-np.where(h, u, 0.0)[:, None] * self.inv)
        # einsum, not B.T @ B: a product this size runs on BLAS threads that spin for ~0.1 s
        # after each call (OpenBLAS; twice the CPU of the whole fit)
        self.G[:nb, :nb] += np.einsum("ni,nj->ij", B, B)
        self.R[:nb] += np.einsum("ni,nd->id", B, x)
        self.xx += (x * x).sum(axis=0)
        self.n += t.size


class SharedCreep:
    """Quasi-linear viscoelastic creep shared by every dof and every step, fitted live.

    Every step ``dq_s`` of the static target (a load, its removal) at ``t_s`` gives each dof
    ``dq_s,d (1 - sum_i a_i exp(-(t - t_s) / tau_i))``; ``a`` and ``tau`` (a pair of
    :data:`CREEP_TAUS_S`) are the same for all dofs and steps (the estimator's assumption, the
    standard ligament model), ``dq`` per step and dof is free (the immediate jump fixes it),
    and so are an offset and the creep state at the start ``W0`` of the fitted span (free per
    dof and mode; at a series start, the preload step's ``-a w_d``). Given ``tau``, ``a`` is
    found by Newton steps on the chi-square (per-dof noise from first differences), the linear
    parameters profiled out from the span's sums (:class:`_CreepSums`).

    Evidence windows run from one removal (or series start) to the next; the fitted span is
    the current window and the one before (so a load's span holds the previous load, its
    removal and the load: the creep state before the load is modelled, not free); the windows
    before the span are kept as a prior, each one's chi-square in ``a`` as a quadratic per
    pair of time constants. Cost per fit: a few batched solves over the 253 pairs of systems of
    a few unknowns, however long the session.

    Rows ``t`` ``(n,)`` s, ``x`` ``(n, 6)`` (mm, deg: the cue's units).
    """

    def __init__(self, taus: tuple[float, ...] = CREEP_TAUS_S, *,
                 max_steps: int = CREEP_MAX_STEPS) -> None:
        self.inv = 1.0 / np.asarray(taus, dtype=float)
        self.ia, self.ib = np.triu_indices(self.inv.size, k=2)
        P = self.ia.size
        self.max_steps = int(max_steps)
        self.a = np.tile([0.05, 0.05], (P, 1))
        self.pA = np.zeros((P, 2, 2))
        self.pb = np.zeros((P, 2))
        self.pc = np.zeros(P)
        self.win: _CreepSums | None = None  # the evidence window: rows since the last start
        self.span: _CreepSums | None = None  # the fitted span: since the start before (or = win)
        self._pending: tuple[np.ndarray, ...] | None = None  # win's evidence, once closed
        self._from_step = False  # the next window starts with a preload step (a series start)
        self._pending_start: float | None = 0.0
        self.ss = np.zeros(6)
        self.sn = 0
        self.last: tuple[float, np.ndarray] | None = None
        self.quiet_until = -math.inf
        self._fit: tuple[Any, ...] | None = None

    # -- the data --------------------------------------------------------------------------
    def start(self, t: float, *, continues: bool = True) -> None:
        """A new evidence window from ``t``. ``continues`` (a removal: a step of the same
        frame): the window so far goes on as the fitted span, with ``t`` as a step; else (a
        series start: a new frame and preload) the span starts afresh."""
        w = self.win
        ev = self._evidence(w)
        span = continues and w is not None and len(w.steps) < w.max_steps
        for e in (self._pending, None if span else ev):
            if e is not None:  # disjoint from the span from now on: into the prior
                A, a, f0 = e
                self.pA += A
                self.pb += (A @ a[:, :, None])[:, :, 0]
                self.pc += f0 + (a[:, :, None] * A * a[:, None, :]).sum(axis=(1, 2))
        self._pending = ev if span else None
        if span:
            w.steps.append(float(t))
        self.span = w if span else None
        self._from_step = not continues
        if not continues:
            self.last = None
        self.win = None
        self._fit = None
        self._pending_start = float(t)
        self.quiet_until = float(t) + 2 * CREEP_SKIP_S

    def step(self, t: float) -> None:
        """A step of the static target at ``t`` (a load)."""
        if self.win is not None and len(self.win.steps) >= self.max_steps:
            self.start(t, continues=False)  # a fresh span (free creep state), not a preload
            self._from_step = False
        if self.win is None:
            self._open(t - 1e-9)
        self.win.steps.append(float(t))
        if self.span is not self.win:
            if len(self.span.steps) < self.span.max_steps:
                self.span.steps.append(float(t))
            else:
                self.span = self.win
        self.quiet_until = float(t) + 2 * CREEP_SKIP_S

    def _open(self, t: float) -> None:
        self.win = _CreepSums(t, self.inv, 2 * self.max_steps + 1, from_step=self._from_step)
        self._from_step = False
        if self.span is None:
            self.span = self.win
        self._pending_start = None

    def reframe(self, delta: np.ndarray) -> None:
        """The rows from now on are ``delta`` ``(6,)`` lower than in the frame so far."""
        for w in {id(w): w for w in (self.win, self.span) if w is not None}.values():
            if w.x0 is not None:
                w.x0 = w.x0 - delta
        if self.last is not None:
            self.last = (self.last[0], self.last[1] - delta)

    def rows(self, t: np.ndarray, x: np.ndarray) -> None:
        if not t.size:
            return
        if self.win is None:
            t0 = self._pending_start if self._pending_start is not None else float(t[0])
            keep = t >= t0 + CREEP_SKIP_S
            t, x = t[keep], x[keep]
            if not t.size:
                return
            self._open(t0)
        keep = t >= self.win.W0
        for ts in set(self.win.steps) | set(self.span.steps):
            keep &= ~((t > ts - CREEP_SKIP_S / 3) & (t < ts + CREEP_SKIP_S))
        t, x = t[keep], x[keep]
        if not t.size:
            return
        if self.last is not None:  # the noise: first differences of neighbouring rows
            ts_ = np.concatenate([[self.last[0]], t])
            xs = np.vstack([self.last[1][None, :], x])
        else:
            ts_, xs = t, x
        dt = np.diff(ts_)
        ok = (dt < 1.5 * np.median(dt)) & (ts_[1:] > self.quiet_until) if dt.size else dt > 0
        dx = np.diff(xs, axis=0)[ok]
        self.ss += (dx ** 2).sum(axis=0)
        self.sn += int(dx.shape[0])
        self.last = (float(t[-1]), x[-1].copy())
        self.win.add(t, x)
        if self.span is not self.win:
            self.span.add(t, x)

    def sigma2(self) -> np.ndarray:
        return np.maximum(self.ss / max(self.sn, 1) / 2.0, 1e-30)

    # -- the fit ---------------------------------------------------------------------------
    def _sub(self, w: _CreepSums) -> tuple[np.ndarray, np.ndarray, int]:
        m, S = self.inv.size, len(w.steps)
        ia, ib = self.ia, self.ib
        idx = [np.zeros_like(ia), 1 + ia, 1 + ib]
        for j in range(S):
            o = 1 + m + j * (1 + m)
            idx += [np.full_like(ia, o), o + 1 + ia, o + 1 + ib]
        ix = np.stack(idx, axis=1)
        return w.G[ix[:, :, None], ix[:, None, :]], w.R[ix], S

    def _L(self, w: _CreepSums, a: np.ndarray, S: int) -> np.ndarray:
        """``(P, 3 + 3 S, p)``: the linear parameters -> the base columns' coefficients.
        Parameters: offset, the creep state at ``W0`` (two free amplitudes; one, ``w``, with
        amplitudes ``-a w`` when the window starts with a step whose jump is unseen: a series'
        preload), ``dq`` per step."""
        P = a.shape[0]
        z = 1 if w.from_step else 2
        L = np.zeros((P, 3 + 3 * S, 1 + z + S))
        L[:, 0, 0] = 1.0
        if w.from_step:
            L[:, 1, 1], L[:, 2, 1] = -a[:, 0], -a[:, 1]
        else:
            L[:, 1, 1] = L[:, 2, 2] = 1.0
        for j in range(S):
            L[:, 3 + 3 * j, 1 + z + j] = 1.0
            L[:, 4 + 3 * j, 1 + z + j] = -a[:, 0]
            L[:, 5 + 3 * j, 1 + z + j] = -a[:, 1]
        return L

    def _chi2(self, w: _CreepSums, a: np.ndarray, sub: tuple, *, want: bool = False) -> Any:
        Gb, Rb, S = sub
        L = self._L(w, a, S)
        Lt = L.transpose(0, 2, 1)
        G = Lt @ Gb @ L
        R = Lt @ Rb
        G += np.eye(G.shape[1]) * (1e-12 * np.trace(G, axis1=1, axis2=2))[:, None, None]
        with np.errstate(all="ignore"):
            try:
                phi = np.linalg.solve(G, R)
            except np.linalg.LinAlgError:
                phi = np.stack([np.linalg.lstsq(g, r, rcond=None)[0] for g, r in zip(G, R)])
            rss = w.xx[None, :] - np.einsum("pid,pid->pd", R, phi)
            c = (np.maximum(rss, 0.0) / self.sigma2()).sum(axis=1)
        c[~np.isfinite(c)] = np.inf
        return (c, L @ phi) if want else c

    def _prior(self, a: np.ndarray) -> np.ndarray:
        return ((a[:, :, None] * self.pA * a[:, None, :]).sum(axis=(1, 2))
                - 2 * (a * self.pb).sum(axis=1) + self.pc)

    def _newton(self, w: _CreepSums, a: np.ndarray, *, prior: bool, iters: int,
                h: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Newton steps on ``a``: ``(a, f(a), Hessian, theta(a))`` (theta: the base columns'
        coefficients at the final ``a``, from the same evaluation as ``f(a)``)."""
        sub = self._sub(w)
        offs = np.array([(0, 0), (h, 0), (-h, 0), (0, h), (0, -h), (h, h)])

        def penalty(aa: np.ndarray) -> np.ndarray | float:
            return self._prior(aa) if prior else 0.0

        def f(aa: np.ndarray) -> np.ndarray:
            return self._chi2(w, aa, sub) + penalty(aa)

        H = np.zeros((a.shape[0], 2, 2))
        for _ in range(iters):
            f0, fp1, fm1, fp2, fm2, fpp = (f(a + o) for o in offs)
            with np.errstate(all="ignore"):
                g = np.stack([(fp1 - fm1) / (2 * h), (fp2 - fm2) / (2 * h)], axis=1)
                H[:, 0, 0] = (fp1 - 2 * f0 + fm1) / h ** 2
                H[:, 1, 1] = (fp2 - 2 * f0 + fm2) / h ** 2
                H[:, 0, 1] = H[:, 1, 0] = (fpp - fp1 - fp2 + f0) / h ** 2
            bad = ~np.isfinite(g).all(axis=1) | ~np.isfinite(H).all(axis=(1, 2))
            g[bad] = 0.0
            H[bad] = np.eye(2)
            ev, V = np.linalg.eigh(H)
            ev = np.maximum(ev, 1e-6 * np.maximum(ev.max(axis=1, keepdims=True), 1e-9) + 1e-9)
            H = (V * ev[:, None, :]) @ V.transpose(0, 2, 1)
            a = a + np.clip(-np.linalg.solve(H, g[:, :, None])[:, :, 0], -0.05, 0.05)
        c, theta = self._chi2(w, a, sub, want=True)
        return a, c + penalty(a), H, theta

    def _evidence(self, w: _CreepSums | None) -> tuple[np.ndarray, ...] | None:
        """A window's chi-square in ``a`` per pair as a quadratic ``(A, a_hat, min)``."""
        if w is None or not w.steps or w.n < 20:
            return None
        a, f0, H, _theta = self._newton(w, self.a.copy(), prior=False, iters=3)
        ok = np.isfinite(f0)
        return (np.where(ok[:, None, None], H / 2.0, 0.0), np.where(ok[:, None], a, 0.0),
                np.where(ok, f0, 0.0))

    def fit(self, t: float, d: int, *, delta: float = SETTLED_PROFILE_DELTA
            ) -> tuple[float, float] | None:
        """Refit; ``(rate, hi)`` of dof ``d`` at ``t`` (the best pair's ``dx/dt``, and the
        largest ``|dx/dt|`` over the pairs within ``delta`` of the best), or None."""
        w = self.span
        if w is None or not w.steps or w.n < 20:
            return None
        a, f, _H, theta = self._newton(w, self.a, prior=True, iters=2)
        self.a = a
        j = int(np.argmin(f))
        if not np.isfinite(f[j]):
            return None
        near = np.flatnonzero(f <= f[j] + delta)
        self._fit = (w, theta[near][:, :, d], near, int(np.flatnonzero(near == j)[0]))
        r = self.curve(np.array([t]))
        return float(r[0, self._fit[3]]), float(np.max(np.abs(r[0])))

    def curve(self, t: np.ndarray) -> np.ndarray:
        """``dx/dt`` of the last fit's dof at times ``t`` ``(g,)`` for its near pairs
        ``(g, k)``."""
        w, theta, near, _j = self._fit  # theta: the base columns' coefficients (k, 3 + 3 S)
        ta, tb = self.inv[self.ia[near]], self.inv[self.ib[near]]
        r = np.zeros((t.size, near.size))
        for k, ts in enumerate([w.W0, *w.steps]):
            v = (t - ts)[:, None]
            on = v >= 0  # d/dt of theta E(t - ts) is -theta / tau E
            v = np.where(on, v, 0.0)
            r -= on * (theta[:, 1 + 3 * k] * ta * np.exp(-v * ta)
                       + theta[:, 2 + 3 * k] * tb * np.exp(-v * tb))
        return r

    def crossing(self, t: float, thr: float, *, horizon_s: float, dt: float = 0.01
                 ) -> float | None:
        """The first time from ``t`` on (within ``horizon_s``) when the last fit's rate is
        below ``thr`` for every near pair, or None."""
        if self._fit is None:
            return None
        grid = t + np.arange(0.0, max(horizon_s, dt), dt)
        below = np.flatnonzero(np.max(np.abs(self.curve(grid)), axis=1) < thr)
        return float(grid[below[0]]) if below.size else None


@dataclass
class _Load:
    series: str
    index: int
    repeat: int
    t_load: float
    rate: float | None = None
    rate_hi: float = 0.0
    """The largest ``|rate|`` over the time constants the data do not rule out."""
    cross_at: float | None = None
    """Where the last fit puts the crossing of the threshold (s from the session start)."""
    t_first: float | None = None
    t_fit: float = 0.0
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
        self.creep = SharedCreep()
        self._styled = False
        self._last_text = ""
        self._last_pub = -math.inf
        self._rates: list[tuple[float, float, float]] = []

    def reframe(self, delta: np.ndarray) -> None:
        """The q rows from now on are relative to a new reference: ``delta`` (mm, deg) is the
        new reference in the old frame (first order: the old rows minus ``delta``)."""
        self.creep.reframe(np.asarray(delta, dtype=float))

    @staticmethod
    def unit(index: int) -> str:
        return "mm" if index < 3 else "deg"

    def _dof(self, q: np.ndarray, index: int) -> np.ndarray:
        return q[:, index] * (DEG_PER_RAD if index >= 3 else 1.0)

    def event(self, ev: Any, t: float) -> None:
        if ev.kind == "series_start":
            self.creep.start(t, continues=False)  # a new frame and preload
        elif ev.kind == "load_applied" and 0 <= ev.load_index <= 5:
            self.creep.step(t)
            self.load = _Load(series=ev.series, index=ev.load_index, repeat=ev.repeat, t_load=t)
            self.now = t
            self.publish(force=True)
        elif ev.kind == "load_removed":
            self.creep.start(t)
        if ev.kind == "load_removed" and self.load is not None:
            self.load.removed = True
            self.done.setdefault((self.load.series, self.load.index), []).append(self.load)
            self.now = t
            self.publish(force=True)
            self.load = None

    def rows(self, t: np.ndarray, q: np.ndarray) -> None:
        """Rows ``t`` (s) and ``q`` ``(n, 6)`` just logged: update the cues as the data go, in
        steps of :data:`CUE_UPDATE_S` (so a backlog gives the same cues as live arrival)."""
        ld = self.load
        if not t.size:
            self.publish()
            return
        x_all = np.column_stack([self._dof(q, d) for d in range(6)])
        if ld is None:
            self.creep.rows(t, x_all)
            self.now = max(self.now, float(t[-1]))
            self.publish()
            return
        sel = t > ld.t_load + CREEP_SKIP_S
        self.creep.rows(t[~sel], x_all[~sel])
        if not np.any(sel):
            return
        tt, X = t[sel], x_all[sel]
        xx = X[:, ld.index]
        if ld.t_first is None:
            ld.t_first = float(tt[0])
        w0, w1 = (ld.t_load + self.read_window[0], ld.t_load + self.read_window[1])
        inw = (tt >= w0) & (tt <= w1)
        if np.any(inw):  # running read-window statistics (sums)
            ld.w_n += int(np.count_nonzero(inw))
            ld.w_s += float(xx[inw].sum())
            ld.w_ss += float((xx[inw] ** 2).sum())
        i, n = 0, tt.size
        while i < n:
            k = max(int(np.searchsorted(tt, ld.next_fit, side="left")), i)
            self.creep.rows(tt[i:k + 1], X[i:k + 1])
            self._fire_predicted(ld, tt[i:k + 1], xx[i:k + 1])
            if k >= n:  # no update due in the rest
                break
            i = k + 1
            ld.next_fit = float(tt[k]) + CUE_UPDATE_S
            self.now = max(self.now, float(tt[k]))
            upto = tt[:k + 1]
            m = int(np.count_nonzero((upto >= w0) & (upto <= w1)))
            self._window_stats(ld, xx[:k + 1][(upto >= w0) & (upto <= w1)] if m else None)
            if tt[k] <= w1 and float(tt[k]) - ld.t_first >= CREEP_MIN_SPAN_S:
                self._refit(ld, float(tt[k]), float(xx[k]), w1)
            self.publish()
        self.now = max(self.now, float(t[-1]))
        self._window_stats(ld, None, final=True)
        self._send_rates()
        self.publish()

    def _refit(self, ld: _Load, t: float, x: float, w1: float) -> None:
        """Refit the creep model at ``t``; the rate logged, the crossing predicted."""
        got = self.creep.fit(t, ld.index)
        if got is None:
            return
        ld.rate, ld.rate_hi = got
        ld.t_fit = t
        thr = self.thr[0 if ld.index < 3 else 1]
        self._rates.append((t, abs(ld.rate), thr))  # sent by rows() in one batch
        if ld.settled_at is None:
            ld.cross_at = self.creep.crossing(t, thr, horizon_s=w1 - t)
            if ld.cross_at is not None and ld.cross_at <= t:
                self._settled(ld, t, x)

    def _fire_predicted(self, ld: _Load, t: np.ndarray, x: np.ndarray) -> None:
        """The marker at the first of these rows at or after the last fit's predicted crossing."""
        if ld.settled_at is not None or ld.cross_at is None or not t.size:
            return
        k = int(np.searchsorted(t, ld.cross_at, side="left"))
        if k < t.size:
            self._settled(ld, float(t[k]), float(x[k]))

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

    def _settled(self, ld: _Load, t: float, x: float) -> None:
        """The settled marker at ``t`` (once per load)."""
        import rerun as rr

        thr = self.thr[0 if ld.index < 3 else 1]
        ld.settled_at = t
        self.settled.append((ld.series, ld.index, ld.repeat, t))
        group = "q/translation_mm" if ld.index < 3 else "q/rotation_deg"
        self.rec.set_time("time", duration=t)
        self.rec.log(f"timeseries/{group}/settled", rr.Scalars(x))
        self.rec.log("timeseries/cues/settled", rr.Scalars(thr))
        self.rec.log("events", rr.TextLog(
            f"t = {t:.3f} s: settled ({ld.series}, load {WRENCH_NAMES[ld.index]}, "
            f"repeat {ld.repeat + 1}): creep rate below {thr:g} {self.unit(ld.index)}/s (last fit "
            f"{abs(ld.rate or 0.0):.4g} at {ld.t_fit - ld.t_load:.1f} s)",
            level="INFO"))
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
            lines.append(f"- creep rate: {abs(ld.rate):.4f} {u}/s (threshold {thr:g}): {state}")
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
    bind: str = SERVE_BIND_IP
    port: int = DEFAULT_SERVE_PORT
    port_option: str = "--port"  # how the port's option is spelled in a message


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
    (``failure``: why a saved file could not be finished, after :meth:`close`)
    :meth:`close` is bounded; a spawned viewer that exits is noticed (:attr:`viewer_gone`).

    ``connect`` attaches its sink in :meth:`attach` (rerun's gRPC client waits ~5 s for an
    address where nothing listens: the live view calls it on its own thread); a viewer is
    spawned, a file opened and a server bound at once, so that they refuse before recording.
    """

    def __init__(self, target: LiveTarget, *, blueprint: Any, rec: Any = None,
                 attach: bool = True) -> None:
        import rerun as rr

        from kneerig.viz import APPLICATION_ID

        self.failure: str | None = None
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
                self.viewer.connect(rec, blueprint=blueprint)
                note(f"live view: streaming to a rerun viewer on {self.viewer.url}")
            elif target.mode == "serve":
                from kneerig.viz import grpc_server_sink

                sink = grpc_server_sink(target.bind, target.port, port_option=target.port_option)
                rec.set_sinks(sink, default_blueprint=blueprint)
                from kneerig.viz import serve_uri

                uri = serve_uri(target.bind, target.port)
                note(f"live view: serving on {uri} (bound to {target.bind}); connect with "
                     f"`rerun --connect {uri}`")
            else:
                self._pending = blueprint
            from kneerig.viz import name_recording

            name_recording(rec, "live view")  # the viewer's source list (a connect sink: buffered)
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

        failed: list[str] = []

        def finish() -> None:
            try:
                self.rec.flush(timeout_sec=timeout_s)
            except RuntimeError as error:  # the file sink stopped (a full disk, a timeout)
                failed.append(" ".join(str(error).split())[:160])
            finally:  # a flush that timed out still disconnects
                self.rec.disconnect()

        done = _in_background(finish, "kneerig-live-close").wait(timeout_s + 1.0)
        if self.target.mode == "save" and self.target.path:
            from kneerig.viz import _sink_failed

            # rerun's file sink stops silently on a full disk: what is left is cut off
            why = _sink_failed(os.path.dirname(os.path.abspath(self.target.path)))
            if failed or why == "no space left on device":
                self.failure = why if why == "no space left on device" else failed[0]
                done = False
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
        batching = isinstance(self.scene, LiveScene)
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
                if batching:  # all that waits (a backlog: one batch of rows, as follow does)
                    todo = list(self.queue)
                    self.queue.clear()
                    self.n_blocks_queued = 0
                else:
                    todo = [self.queue.popleft()]
                    if todo[0][0] == "block":
                        self.n_blocks_queued -= 1
            try:
                self._show(todo)
            except Exception as error:  # noqa: BLE001
                self._die(f"{type(error).__name__}: {error}")
                return
        try:
            self.scene.finish()
        except Exception as error:  # noqa: BLE001
            self._die(f"{type(error).__name__}: {error}")

    def _show(self, todo: list[tuple[str, Any]]) -> None:
        """Show queued records in order; several blocks are logged as one batch of rows (the
        same rows: pieces that waited are shown late anyway, and each log call costs)."""
        blocks = [item for kind, item in todo if kind == "block"]
        batch = len(blocks) > 1
        if batch:
            self.scene.eager = False  # LiveScene.event logs the rows before an event first
        try:
            for kind, item in todo:
                if kind == "block":
                    self.scene.add_block(item)
                    self.shown += 1
                    if self.arrival is not None and not batch:
                        self.arrival(item[1], item[3].shape[0])
                else:
                    self.scene.event(item)
            if batch:
                self.scene.flush(complete=False)
        finally:
            if batch:
                self.scene.eager = True
        if batch and self.arrival is not None:
            for item in blocks:
                self.arrival(item[1], item[3].shape[0])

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
    "LiveDisplay",
    "LiveScene",
    "LiveStream",
    "LiveTarget",
    "LiveTee",
    "OperatorCues",
    "SharedCreep",
    "header_from_session",
    "live_blueprint",
    "make_live_tee",
    "make_scene",
    "parse_live",
]
