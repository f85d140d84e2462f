"""Benchmark: replay of a 1-hour 1 kHz recording to .rrd vs its identification, in one run.

Usage::

    python bench/bench_replay.py [REC.mcap] [--keep DIR] [--repeat N]
                                 [--series-rate-hz HZ | --full-rate]

Without ``REC`` it simulates one first (``kneerig simulate --hold-s 90``: about 1 h at 1 kHz,
not timed). Then, in this one process, ``--repeat`` times (default 3) and in this order, it times

1. ``kneerig identify REC`` (``reduction.identify.identify_recording``, paper method), and
2. ``kneerig replay REC --save OUT.rrd`` (``reduction.replay.replay_recording``) with its
   defaults: the 24 time series (12 raw voltages, q, wrench) decimated for display to 100 Hz
   bin means (10-sample means at 1 kHz; q and the wrench computed from the bin-mean volts),
   events undecimated, the 3D scene (with its inverse kinematics) at 10 Hz from those rows.
   ``--series-rate-hz`` / ``--full-rate`` time another rate / every sample instead.

and prints both wall-clock times and the ratio replay / identify of each round (target <= 2)
and their median. The machine may be shared, so compare the ratios of one round, not times
across runs. Not timed, and printed separately: ``import rerun`` (~0.6 s) and rerun's one-off
start-up of its first recording sink in the process (~0.3 s; a throwaway .rrd is saved before
the rounds); both are constant costs of a process, independent of the recording. The ratio
including the sink start-up is printed too.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", nargs="?", help="a recording (default: simulate ~1 h at 1 kHz)")
    parser.add_argument("--keep", metavar="DIR", help="keep the simulated recording and the .rrd here")
    parser.add_argument("--repeat", type=int, default=3, metavar="N",
                        help="rounds of identify + replay (default 3)")
    rate = parser.add_mutually_exclusive_group()
    rate.add_argument("--series-rate-hz", type=float, default=None, metavar="HZ",
                      help="replay's display rate (default: replay's default, 100)")
    rate.add_argument("--full-rate", action="store_true", help="replay every sample")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")

    t = time.perf_counter()
    import rerun  # noqa: F401  - start-up cost, outside the timings
    t_import = time.perf_counter() - t

    from kneerig import viz
    from kneerig.cli import main as kneerig_main
    from reduction.identify import IdentifyOptions, identify_recording
    from reduction.replay import DEFAULT_SERIES_RATE_HZ, replay_blueprint, replay_recording

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-replay-"))
    work.mkdir(parents=True, exist_ok=True)
    rec = Path(args.recording) if args.recording else work / "hour.mcap"
    if not args.recording:
        t = time.perf_counter()
        code = kneerig_main(["simulate", "--hold-s", "90", "--out", str(rec), "--force"])
        if code:
            return code
        print(f"simulated {rec} in {time.perf_counter() - t:.1f} s (not timed)", file=sys.stderr)
    size_mb = os.path.getsize(rec) / 1e6

    # rerun's first sink in a process starts its machinery (~0.3 s, once): outside the timings
    warm = work / "warm-up.rrd"
    t = time.perf_counter()
    with viz.open_stream(str(warm), blueprint=replay_blueprint()):
        pass
    t_sink = time.perf_counter() - t
    warm.unlink(missing_ok=True)

    series_rate = None if args.full_rate else (args.series_rate_hz or DEFAULT_SERIES_RATE_HZ)
    out = work / "hour.rrd"
    ratios, ratios_sink = [], []
    summary = result = None
    print(f"recording: {rec} ({size_mb:.1f} MB)")
    print(f"not timed: import rerun {t_import:.2f} s, rerun's first sink {t_sink:.2f} s")
    for k in range(args.repeat):
        t = time.perf_counter()
        result = identify_recording(rec, options=IdentifyOptions())
        t_identify = time.perf_counter() - t

        t = time.perf_counter()
        summary = replay_recording(rec, str(out), series_rate_Hz=series_rate)
        t_replay = time.perf_counter() - t
        ratios.append(t_replay / t_identify)
        ratios_sink.append((t_replay + t_sink) / t_identify)
        print(f"round {k + 1}: identify {t_identify:.2f} s, replay {t_replay:.2f} s "
              f"({os.path.getsize(out) / 1e6:.1f} MB), ratio {ratios[-1]:.2f} "
              f"({ratios_sink[-1]:.2f} with the sink start-up)")
    assert summary is not None and result is not None
    what = (f"every sample ({summary.n_rows} rows)" if series_rate is None
            else f"{summary.n_rows} rows of {series_rate:g} Hz bin means")
    print(f"{summary.n_samples} samples x 12 channels ({summary.duration_s / 3600:.2f} h); "
          f"24 series as {what}; {summary.scene_frames} 3D frames "
          f"(K_knee[0][0] = {result.K_knee[0, 0]:.2f} N/mm)")
    ratio = statistics.median(ratios)
    print(f"median ratio replay/identify: {ratio:.2f} ({statistics.median(ratios_sink):.2f} with "
          f"the sink start-up; target <= 2): {'PASS' if ratio <= 2 else 'FAIL'}")
    if not args.keep:
        out.unlink(missing_ok=True)
        if not args.recording:
            rec.unlink(missing_ok=True)
        try:
            work.rmdir()
        except OSError:
            pass
    return 0 if ratio <= 2 else 1


if __name__ == "__main__":
    sys.exit(main())
