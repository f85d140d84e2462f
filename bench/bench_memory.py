"""Benchmark the memory of ``Recording.samples`` and ``Recording.motion`` on a 1-hour recording.

Usage::

    python bench/bench_memory.py [--rate 1000] [--hold-s 90] [--workdir /tmp/kbench_memory]

1. Simulates a ~1-hour recording (``kneerig simulate --hold-s 90``: 3840 s at ``--rate``).
2. For each call, in a fresh process: the peak of the Python heap (``tracemalloc``, which sees
   numpy's and pandas' buffers) while the call runs, above what was allocated before it, and
   the size of the frame it returns (``DataFrame.memory_usage(deep=True)``). Goal: peak / frame
   <= 1.5 for ``samples("/isl/potentiometers")`` and ``motion()``, float64 and float32.
   The process's peak RSS is printed beside it.

Prints one JSON object with the numbers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

MEASURE = """
import json, resource, sys, tracemalloc
import numpy, pandas, kneerig
rec = kneerig.open_recording(sys.argv[1])
rec.events  # the events pass is cached before the measured call (motion needs it)
call = sys.argv[2]
tracemalloc.start()
before = tracemalloc.get_traced_memory()[0]
df = eval(call, {"rec": rec})
current, peak = tracemalloc.get_traced_memory()
frame = int(df.memory_usage(deep=True, index=True).sum())
print(json.dumps({"call": call, "rows": len(df), "frame_MiB": frame / 2**20,
                  "peak_MiB": (peak - before) / 2**20, "ratio": (peak - before) / frame,
                  "rss_peak_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

CALLS = (
    'rec.samples("/isl/potentiometers")',
    'rec.samples("/isl/potentiometers", dtype="float32")',
    "rec.motion()",
    'rec.motion(dtype="float32")',
)


def simulate(out: Path, *, hold_s: float, rate: float) -> None:
    if not out.exists():
        subprocess.run([sys.executable, "-m", "kneerig.cli", "simulate", "--out", str(out), "--hold-s",
                        str(hold_s), "--rate", str(rate), "--force"], check=True,
                       stdout=subprocess.DEVNULL, cwd=REPO)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--hold-s", type=float, default=90.0)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/kbench_memory"))
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    rec = args.workdir / f"hour_{args.rate:g}hz.mcap"
    simulate(rec, hold_s=args.hold_s, rate=args.rate)
    results = []
    for call in CALLS:
        out = subprocess.run([sys.executable, "-c", MEASURE, str(rec), call], check=True,
                             capture_output=True, text=True, cwd=REPO)
        results.append(json.loads(out.stdout))
    print(json.dumps({"recording": str(rec), "rate_hz": args.rate, "goal_ratio": 1.5,
                      "results": results}, indent=1))


if __name__ == "__main__":
    main()
