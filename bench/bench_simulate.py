"""Benchmark: simulate and write the full paper protocol (both series) at 1 kHz.

Usage::

    python bench/bench_simulate.py [--hold-s 30] [--rate 1000] [--out PATH]

Reports wall time, recorded time, the real-time ratio (goal >= 200x on a 2-core machine) and MB
per recorded hour. ``--hold-s 90`` gives the ~1-hour session the reduction benchmark uses.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from recordings.reader import read_events
from kneerig.cli import main as kneerig_main


def run_bench(*, hold_s: float, rate: float, out: str | None) -> dict[str, float]:
    """Run one simulation; return the measurements."""
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory()
        out = os.path.join(tmp.name, "bench.mcap")
    t0 = time.perf_counter()
    code = kneerig_main(["simulate", "--out", out, "--rate", str(rate), "--hold-s", str(hold_s),
                         "--force"])
    wall = time.perf_counter() - t0
    if code != 0:
        raise SystemExit(f"simulate failed with exit code {code}")
    size = os.path.getsize(out)
    rep, _ = read_events(out)
    recorded_s = rep.topics["/isl/potentiometers"].samples / rate
    result = {"wall_s": wall, "recorded_s": recorded_s, "ratio": recorded_s / wall,
              "file_MB": size / 1e6, "MB_per_hour": size / 1e6 * 3600 / recorded_s}
    if tmp is not None:
        tmp.cleanup()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hold-s", type=float, default=30.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--out", default=None, help="keep the recording here")
    parser.add_argument("--repeat", type=int, default=3, help="runs (the median is reported)")
    args = parser.parse_args()
    runs = [run_bench(hold_s=args.hold_s, rate=args.rate, out=args.out) for _ in range(args.repeat)]
    for r in runs:
        print(f"recorded {r['recorded_s']:.0f} s at {args.rate:g} Hz in {r['wall_s']:.2f} s wall: "
              f"{r['ratio']:.0f}x real time; file {r['file_MB']:.1f} MB = {r['MB_per_hour']:.0f} MB "
              f"per recorded hour")
    ratios = sorted(r["ratio"] for r in runs)
    print(f"median {ratios[len(ratios) // 2]:.0f}x real time over {len(runs)} runs "
          f"(min {ratios[0]:.0f}x, max {ratios[-1]:.0f}x; goal >= 200x)")


if __name__ == "__main__":
    main()
