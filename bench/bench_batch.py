"""Benchmark ``kneerig batch identify``: serial vs 2 local worker processes vs a Dask LocalCluster.

Usage::

    python bench/bench_batch.py [--n 16] [--rate 1000] [--hold-s 90] [--workdir /tmp/kbench_batch]

1. Simulates ``--n`` recordings once into ``WORKDIR/recordings`` (``kneerig simulate --hold-s 90
   --rate 1000 --seed i``: 3840 s each, about one hour at 1 kHz; ~12 s each to generate on an
   idle core), reused by later runs.
2. Runs, each in a fresh process and into an empty result directory (start-up, hashing and, for
   Dask, the cluster's start included): ``kneerig batch identify DIR --out OUT --executor serial``,
   ``--executor processes --workers 2`` and ``--executor dask --workers 2`` (a LocalCluster on
   127.0.0.1, dashboard off). Goal: each parallel run >= 1.7x the serial one on 2 cores.
3. Checks that the three result directories are byte-identical.

Prints one JSON object with the numbers: wall time per run, speedups, the load average. On a shared
machine with ``kernel.sched_autogroup_enabled`` (all of one session's processes share one
fair-scheduling slot) two workers get no more CPU than one while others keep the cores busy:
then the speedup says more about the load than about the executors.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def kneerig(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kneerig.cli", *args], cwd=REPO, capture_output=True,
                          text=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--rate", default="1000")
    ap.add_argument("--hold-s", default="90")
    ap.add_argument("--workers", default="2")
    ap.add_argument("--workdir", default="/tmp/kbench_batch")
    ap.add_argument("--executors", default="serial,processes,dask")
    args = ap.parse_args()
    work = Path(args.workdir)
    recs = work / f"recordings_{args.rate}Hz_hold{args.hold_s}"
    recs.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    generated = 0
    files = [recs / f"rec_{i:02d}.mcap" for i in range(args.n)]
    for i, out in enumerate(files):
        if not out.exists():
            proc = kneerig("simulate", "--out", str(out), "--seed", str(i), "--rate", args.rate,
                           "--hold-s", args.hold_s)
            assert proc.returncode == 0, proc.stderr
            generated += 1
    gen_s = time.perf_counter() - t
    results: dict = {"n_recordings": args.n, "rate_Hz": float(args.rate),
                     "bytes_total": sum(p.stat().st_size for p in files),
                     "generated": generated, "generate_s": round(gen_s, 1),
                     "cpus": len(os.sched_getaffinity(0)), "loadavg_before": os.getloadavg()}
    outputs = {}
    for executor in args.executors.split(","):
        out = work / f"out_{executor}"
        shutil.rmtree(out, ignore_errors=True)
        cmd = ["batch", "identify", *map(str, files), "--out", str(out), "--executor", executor,
               "--no-progress", "--json"]
        if executor != "serial":
            cmd += ["--workers", args.workers]
        t = time.perf_counter()
        proc = kneerig(*cmd)
        wall = time.perf_counter() - t
        assert proc.returncode == 0, proc.stderr
        doc = json.loads(proc.stdout)
        assert doc["computed"] == args.n, doc
        results[f"{executor}_s"] = round(wall, 2)
        outputs[executor] = {p.name: p.read_bytes() for p in sorted(out.glob("*.json"))}
    if "serial_s" in results:
        for executor in ("processes", "dask"):
            if f"{executor}_s" in results:
                results[f"speedup_{executor}"] = round(results["serial_s"] / results[f"{executor}_s"], 2)
    first = next(iter(outputs.values()))
    results["byte_identical"] = all(o == first for o in outputs.values())
    results["loadavg_after"] = os.getloadavg()
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
