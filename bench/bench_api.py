"""Benchmark the Python API: bounded memory of ``Recording.motion`` and its speed against identify.

Usage::

    python bench/bench_api.py [--rate 100] [--workdir /tmp/kbench_api]

1. Simulates a ~1-hour and a ~10-hour recording (``kneerig simulate --hold-s 90`` / ``1050``:
   3840 s / 38460 s at ``--rate``).
2. Memory: peak RSS of a fresh process running ``kneerig.open_recording(REC).motion(rate_hz=1)``
   (q and f of every sample, 1 s bin means kept) on each; and of one running
   ``kneerig.identify(REC)``, the baseline. Goal: 10-hour / 1-hour ratio <= 1.2 (bounded).
3. Speed (same process, 1-hour file): ``motion(rate_hz=1)`` and ``motion()`` (every sample) against
   ``identify`` (the reduction's single pass), best of 3.

Prints one JSON object with the numbers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PEAK = (
    "import resource, subprocess, sys\n"
    "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL)\n"
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
)
MOTION = "import sys, kneerig; print(len(kneerig.open_recording(sys.argv[1]).motion(rate_hz=1)))"
IDENTIFY = "import sys, kneerig; kneerig.identify(sys.argv[1])"
SPEED = """
import sys, time, kneerig
path = sys.argv[1]
def best(fn):
    out = []
    for _ in range(3):
        t0 = time.perf_counter(); fn(); out.append(time.perf_counter() - t0)
    return min(out)
rec = kneerig.open_recording(path)
t_id = best(lambda: kneerig.identify(path))
t_binned = best(lambda: kneerig.open_recording(path).motion(rate_hz=1))
t_full = best(lambda: kneerig.open_recording(path).motion())
print(t_id, t_binned, t_full)
"""


def simulate(out: Path, *, hold_s: float, rate: float) -> None:
    if not out.exists():
        subprocess.run([sys.executable, "-m", "kneerig.cli", "simulate", "--out", str(out), "--hold-s",
                        str(hold_s), "--rate", str(rate), "--force"], check=True,
                       stdout=subprocess.DEVNULL, cwd=REPO)


def peak_mib(code: str, path: Path) -> float:
    out = subprocess.run([sys.executable, "-c", PEAK, sys.executable, "-c", code, str(path)],
                         check=True, capture_output=True, text=True, cwd=REPO)
    return int(out.stdout.strip()) / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--workdir", default="/tmp/kbench_api")
    args = ap.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    short, long = work / f"h1_{args.rate:g}.mcap", work / f"h10_{args.rate:g}.mcap"
    simulate(short, hold_s=90, rate=args.rate)
    simulate(long, hold_s=1050, rate=args.rate)
    m1, m10 = peak_mib(MOTION, short), peak_mib(MOTION, long)
    i1, i10 = peak_mib(IDENTIFY, short), peak_mib(IDENTIFY, long)
    out = subprocess.run([sys.executable, "-c", SPEED, str(short)], check=True, capture_output=True,
                         text=True, cwd=REPO)
    t_id, t_binned, t_full = (float(x) for x in out.stdout.split())
    print(json.dumps({
        "rate_Hz": args.rate,
        "motion_1Hz_peak_MiB": {"1h": round(m1, 1), "10h": round(m10, 1), "ratio": round(m10 / m1, 3)},
        "identify_peak_MiB": {"1h": round(i1, 1), "10h": round(i10, 1), "ratio": round(i10 / i1, 3)},
        "speed_1h_s": {"identify": round(t_id, 3), "motion_1Hz": round(t_binned, 3),
                       "motion_every_sample": round(t_full, 3),
                       "motion_1Hz_over_identify": round(t_binned / t_id, 2),
                       "motion_every_sample_over_identify": round(t_full / t_id, 2)},
    }, indent=1))


if __name__ == "__main__":
    main()
