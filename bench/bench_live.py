"""Benchmark: latency of the live view and lag of ``follow``, read back in-process (no GUI).

Usage::

    python bench/bench_live.py [--seconds S] [--rate HZ] [--block-s S ...] [--cues-seeds N]
                               [--cues-only]

(a) ``simulate --realtime --live``: a realtime session (the run engine, the MCAP writer and the
tee of :mod:`reduction.live`, as ``kneerig simulate`` builds them) whose live stream goes to an
in-process rerun sink (``rerun.binary_stream``). After each block is logged the display thread
reads the sink with ``flush=True``: the moment that returns, the block's rows are in the sink.
A sample's latency is that moment minus its acquisition time (the engine's clock: sample ``j``
is acquired at ``wall0 + (j + 1) / rate``). Printed: the median and 95th percentile over all
samples, beside the baseline of the same run: the wait for the engine to hand the sample over
(it gives a previewing sink the samples in ``acquisition.engine.PREVIEW_S`` = 20 ms pieces as
they fall due, whatever ``--block-s``; median 10 ms), so "display" = latency - that wait.

(b) ``follow``: a realtime writer (engine + RecordingWriter, holding the output lock as
``simulate`` does) on a thread, and ``follow_recording`` in the main thread into another
in-process sink; lag = the moment a block is in the sink minus its samples' acquisition times
(median and maximum). The writer flushes at least every 2 s of acquisition; the target is < 3 s.

(c) With ``--cues-seeds N``: the settled marker's error against ``simulation_truth``'s creep
rate over N seeded recordings (not timed; 1 kHz, the paper's magnitudes, all six loads):
median, 90th percentile and fraction within one 0.5 s block of |error|, early (marker before
the true crossing by more than a block) and late counts, over all loads and per dof.
The noise floor: the standard error of the crossing time that a fit with the TRUE time
constants to the rows up to the true crossing gives (the displayed 100 Hz q; no estimator using
only this load's rows does better on average; the cues pool every step of the series,
:class:`reduction.live.SharedCreep`, and do). ``--cues-first-seed F``: seeds F .. F + N - 1
(seeds 1-12 tuned the cues; 101-124 are fresh). ``--cues-only`` skips (a) and (b).

The machine may be shared: the latencies are wall-clock and include its load.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np


def _plan(seconds: float):
    from acquisition.protocol import ProtocolPlan

    # settle, then loads of (baseline 1 + hold + recovery 1) s until about `seconds`
    hold = max(2.0, (seconds - 2.0) / 2 - 2.0)
    return ProtocolPlan(series=("intact",), load_order=(0, 5), repeats=1, settle_s=2.0,
                        baseline_s=1.0, hold_s=hold, recovery_s=1.0)


def _prepare(seconds: float, rate: float, block_s: float):
    from acquisition.options import SimulationOptions
    from acquisition.simulate import prepare_simulation

    opts = SimulationOptions(rate_hz=rate, block_s=block_s, realtime=True, plan=_plan(seconds),
                             seed=1)
    return prepare_simulation(opts)


def _writer(path: str, prep):
    from recordings.writer import RecordingWriter, rig_channels

    return RecordingWriter(path, channels=rig_channels(prep.rig))


def _sink_rec():
    import rerun as rr

    rec = rr.RecordingStream("kneerig-bench", send_properties=False,
                             batcher_config=rr.ChunkBatcherConfig(flush_tick=0.02,
                                                                  flush_num_bytes=1 << 20))
    rec.set_log_time_enabled(False)
    return rec, rr.binary_stream(recording=rec)


def _latencies(arrivals, wall0: float, start_ns: int, period_ns: int) -> np.ndarray:
    out = []
    for t0_ns, n, at in arrivals:
        j = (t0_ns - start_ns) // period_ns + np.arange(n)
        out.append(at - (wall0 + (j + 1) * period_ns / 1e9))
    return np.concatenate(out)


def bench_live(seconds: float, rate: float, block_s: float, tmp: str) -> dict[str, float]:
    from acquisition.engine import RunEngine
    from acquisition.protocol import generate_plan
    from reduction.live import LiveTarget, make_live_tee

    prep = _prepare(seconds, rate, block_s)
    path = os.path.join(tmp, f"live_{block_s:g}.mcap")
    writer = _writer(path, prep)
    rec, stream = _sink_rec()
    arrivals, nbytes = [], [0]

    def arrival(t0_ns: int, n: int) -> None:
        data = stream.read(flush=True)  # returns once the logged rows are encoded into the sink
        arrivals.append((t0_ns, n, time.monotonic()))
        nbytes[0] += len(data or b"")

    tee = make_live_tee(writer, session=prep.session, calibration=prep.calibration,
                        target=LiveTarget("connect"), rec=rec, arrival=arrival)
    writer.open(session=prep.session, calibration=prep.calibration,
                simulation_truth=prep.truth, overwrite=False)
    engine = RunEngine(prep.rig, tee, rate_hz=prep.rate_hz, block_samples=prep.block_samples,
                       start_ns=prep.start_ns, realtime=True)
    result = engine.run(generate_plan(_plan(seconds)))
    tee.end()
    period_ns = round(1e9 / prep.rate_hz)
    lat = _latencies(arrivals, engine._wall0, prep.start_ns, period_ns)
    # the baseline: how long each sample waited for the piece it was handed over in
    wait = []
    for t0_ns, n, _at in arrivals:
        wait.append((n - 1 - np.arange(n)) * period_ns / 1e9)
    wait = np.concatenate(wait)
    return {"samples": float(result.n_samples), "shown": float(lat.size),
            "median_ms": 1e3 * float(np.median(lat)), "p95_ms": 1e3 * float(np.percentile(lat, 95)),
            "block_wait_ms": 1e3 * float(np.median(wait)),
            "display_ms": 1e3 * float(np.median(lat) - np.median(wait)),
            "dropped": float(tee.display.dropped), "sink_MB": nbytes[0] / 1e6}


def bench_follow(seconds: float, rate: float, block_s: float, tmp: str) -> dict[str, float]:
    from acquisition.engine import RunEngine
    from acquisition.protocol import generate_plan
    from kneerig.outputs import OutputTransaction
    from reduction.follow import follow_recording

    prep = _prepare(seconds, rate, block_s)
    path = os.path.join(tmp, f"follow_{block_s:g}.mcap")
    tx = OutputTransaction()
    tx.claim("--out", path)  # as simulate: the lock tells follow that a writer is alive
    writer = _writer(path, prep)
    writer.open(session=prep.session, calibration=prep.calibration,
                simulation_truth=prep.truth, overwrite=False)
    engine = RunEngine(prep.rig, writer, rate_hz=prep.rate_hz, block_samples=prep.block_samples,
                       start_ns=prep.start_ns, realtime=True)

    def write() -> None:
        try:
            engine.run(generate_plan(_plan(seconds)))
        finally:
            tx.commit()

    th = threading.Thread(target=write, daemon=True)
    th.start()
    while engine._wall0 == 0.0:
        time.sleep(0.001)
    rec, stream = _sink_rec()
    arrivals = []

    def arrival(t0_ns: int, n: int) -> None:
        stream.read(flush=True)
        arrivals.append((t0_ns, n, time.monotonic()))

    summary = follow_recording(path, rec, arrival=arrival)
    th.join()
    period_ns = round(1e9 / prep.rate_hz)
    lag = _latencies(arrivals, engine._wall0, prep.start_ns, period_ns)
    return {"samples": float(summary.n_samples), "median_s": float(np.median(lag)),
            "max_s": float(np.max(lag))}


def _crossing_time_se(t: np.ndarray, x: np.ndarray, tau: np.ndarray, tc: float) -> float:
    """The noise floor of any estimate of the crossing time from this load's rows alone: the
    standard error (s) of the time at which the fitted rate crosses, at the true crossing
    ``tc`` (s since the load), of a least-squares fit ``c + sum_i b_i exp(-t / tau_i)`` with
    the TRUE time constants ``tau`` held fixed, to the rows ``t <= tc`` (rate SE / |d rate/dt|;
    the noise from the residuals)."""
    m = t <= tc
    A = np.column_stack([np.ones(int(m.sum()))] + [np.exp(-t[m] / k) for k in tau])
    coef, *_ = np.linalg.lstsq(A, x[m], rcond=None)
    sig2 = float(np.sum((x[m] - A @ coef) ** 2)) / (int(m.sum()) - A.shape[1])
    g = np.array([0.0] + [-math.exp(-tc / k) / k for k in tau])
    h = np.array([0.0] + [math.exp(-tc / k) / k ** 2 for k in tau])
    se_rate = math.sqrt(sig2 * float(g @ np.linalg.solve(A.T @ A, g)))
    return se_rate / abs(float(h @ coef))


def cue_errors(seeds: int, tmp: str, first: int = 1) -> list[tuple[int, int, float, float, float]]:
    """(seed, load, marker - true crossing, true crossing after the load, the crossing time's
    noise floor from :func:`_crossing_time_se`) over ``seeds`` runs."""
    from kneerig.cli import main
    from recordings.reader import read_header
    from bench.common import read_rrd, rrd_timed, true_creep_crossings

    rows = []
    for seed in range(first, first + seeds):
        out, rrd = os.path.join(tmp, f"c{seed}.mcap"), os.path.join(tmp, f"c{seed}.rrd")
        assert main(["simulate", "--out", out, "--rate", "1000", "--settle-s", "5", "--baseline-s",
                     "1", "--hold-s", "14", "--recovery-s", "2", "--repeats", "1", "--series",
                     "intact", "--seed", str(seed)]) == 0
        assert main(["follow", out, "--save", rrd]) == 0
        truth = read_header(out, include_simulation_truth=True).simulation_truth
        tau = np.array(truth["noise"]["creep"]["time_constants_s"])
        e = read_rrd(rrd)
        qt, qv = rrd_timed(e, "/timeseries/q/translation_mm")
        rt, rv = rrd_timed(e, "/timeseries/q/rotation_deg")
        marks = []
        for g in ("/timeseries/q/translation_mm/settled", "/timeseries/q/rotation_deg/settled"):
            try:
                marks += list(rrd_timed(e, g)[0])
            except ValueError:
                pass
        for t0, d, crossing in true_creep_crossings(Path(out), window_s=14):
            m = [x for x in marks if t0 < x < t0 + 14]
            tq, vq = (qt, qv) if d < 3 else (rt, rv)
            sel = (tq > t0 + 0.02) & (tq < t0 + 14)
            xq = np.array([vq[i][d % 3] for i in np.flatnonzero(sel)])
            floor = _crossing_time_se(tq[sel] - t0, xq, tau, crossing - t0)
            rows.append((seed, d, (m[0] - crossing) if m else float("nan"), crossing - t0, floor))
    return rows


def _cue_stats(err: np.ndarray, label: str) -> str:
    """One line: median, p90, within one block, early/late counts of marker - true crossing."""
    a = np.abs(err)
    return (f"{label:>7}: n {err.size:2d}, median |err| {np.nanmedian(a):.2f} s, p90 "
            f"{np.nanpercentile(a, 90):.2f} s, within 0.5 s {np.mean(a <= 0.5):4.0%}, early "
            f"{int(np.sum(err < -0.5))}, late {int(np.sum(err > 0.5))}, no marker "
            f"{int(np.sum(np.isnan(err)))}, range {np.nanmin(err):+.2f}..{np.nanmax(err):+.2f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=14.0, help="session length (s)")
    parser.add_argument("--rate", type=float, default=1000.0, help="sample rate (Hz)")
    parser.add_argument("--block-s", type=float, nargs="+", default=[0.5, 0.1, 0.02])
    parser.add_argument("--cues-seeds", type=int, default=0)
    parser.add_argument("--cues-only", action="store_true", help="only (c)")
    parser.add_argument("--cues-first-seed", type=int, default=1,
                        help="(c) uses seeds FIRST .. FIRST + N - 1 (1-12 tuned the cues)")
    args = parser.parse_args(argv)
    os.environ.setdefault("RUST_LOG", "off")
    with tempfile.TemporaryDirectory() as tmp:
        if not args.cues_only:
            print(f"(a) simulate --realtime --live: {args.seconds:g} s at {args.rate:g} Hz, in-process sink")
            for b in args.block_s:
                r = bench_live(args.seconds, args.rate, b, tmp)
                print(f"  --block-s {b:<5g} latency median {r['median_ms']:7.1f} ms, p95 {r['p95_ms']:7.1f} ms"
                      f" | baseline (waiting for the engine's 20 ms piece) {r['block_wait_ms']:5.1f} ms"
                      f" -> display {r['display_ms']:5.1f} ms | {r['shown']:.0f}/{r['samples']:.0f}"
                      f" samples shown, {r['dropped']:.0f} blocks dropped")
            r = bench_follow(args.seconds, args.rate, 0.5, tmp)
            print(f"(b) follow (--block-s 0.5, writer flushes every 2 s): lag median {r['median_s']:.2f} s, "
                  f"max {r['max_s']:.2f} s over {r['samples']:.0f} samples (target < 3 s)")
        if args.cues_seeds:
            rows = cue_errors(args.cues_seeds, tmp, args.cues_first_seed)
            err = np.array([x[2] for x in rows])
            dof = np.array([x[1] for x in rows])
            print(f"(c) settled marker - true crossing over {len(rows)} loads ({args.cues_seeds} seeds from {args.cues_first_seed}, "
                  "1 kHz, paper magnitudes; early/late = off by more than one 0.5 s block):")
            print("    " + _cue_stats(err, "all"))
            for k in range(6):
                floor = np.median([x[4] for x in rows if x[1] == k])
                print("    " + _cue_stats(err[dof == k], f"load {k}")
                      + f"; noise floor (median) {floor:.2f} s")
            for seed, d, e, c, f in rows:
                print(f"    seed {seed} load {d}: true crossing {c:5.2f} s after the load, marker "
                      f"{e:+.2f} s (noise floor: SE {f:.2f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
