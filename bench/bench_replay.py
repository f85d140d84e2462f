"""Benchmark: replay of a 1-hour 1 kHz recording to .rrd vs its identification, in one run.

Usage::

    python bench/bench_replay.py [REC.mcap] [--keep DIR]

Without ``REC`` it simulates one first (``kneerig simulate --hold-s 90``: about 1 h at 1 kHz,
not timed). Then, in this one process and in this order, it times

1. ``kneerig identify REC`` (``reduction.identify.identify_recording``, paper method), and
2. ``kneerig replay REC --save OUT.rrd`` (``reduction.replay.replay_recording``): every sample
   of the 12 raw voltages, q and the wrench is logged (columnar, ~10k-row slices); only the 3D
   scene is decimated (20 Hz).

and prints both wall-clock times and the ratio replay / identify (target <= 2). ``import
rerun`` is done before timing (it is a one-off start-up cost of the process, ~0.6 s).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", nargs="?", help="a recording (default: simulate ~1 h at 1 kHz)")
    parser.add_argument("--keep", metavar="DIR", help="keep the simulated recording and the .rrd here")
    args = parser.parse_args(argv)

    import rerun  # noqa: F401  - start-up cost, outside the timings

    from kneerig.cli import main as kneerig_main
    from reduction.identify import IdentifyOptions, identify_recording
    from reduction.replay import replay_recording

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

    t = time.perf_counter()
    result = identify_recording(rec, options=IdentifyOptions())
    t_identify = time.perf_counter() - t

    out = work / "hour.rrd"
    t = time.perf_counter()
    summary = replay_recording(rec, str(out))
    t_replay = time.perf_counter() - t

    n = summary.n_samples
    print(f"recording: {rec} ({size_mb:.1f} MB, {n} samples x 12 channels, "
          f"{summary.duration_s / 3600:.2f} h)")
    print(f"identify:  {t_identify:.2f} s  (K_knee[0][0] = {result.K_knee[0, 0]:.2f} N/mm)")
    print(f"replay:    {t_replay:.2f} s  -> {out} ({os.path.getsize(out) / 1e6:.1f} MB; "
          f"{n} rows x 24 scalar series at full rate, {summary.scene_frames} 3D frames)")
    ratio = t_replay / t_identify
    print(f"ratio replay/identify: {ratio:.2f} (target <= 2): {'PASS' if ratio <= 2 else 'FAIL'}")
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
