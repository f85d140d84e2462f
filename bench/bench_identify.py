"""Benchmark ``kneerig identify``: speed against merely iterating the messages, and peak memory.

Usage::

    python bench/bench_identify.py [--rate 1000] [--hold-s 90] [--workdir /tmp/kbench]
        [--repeats 3] [--skip-memory]

1. Simulates a recording (``kneerig simulate --hold-s 90``: ~1 hour, 3840 s at ``--rate``;
   ``--hold-s 280``: ~3 hours).
2. Speed: wall time of ``kneerig identify REC --json`` in a fresh process (start-up included) vs a
   fresh ``python -c`` that only iterates every message with ``mcap.reader.make_reader``; best of
   ``--repeats`` each, run side by side (alternating). Goal: ratio <= 2.5. Also identify with CRC
   validation (the default) against ``--no-validate-crcs``, alternating. Goal: ratio <= 1.15.
   And identify against the floor of its own file: a fresh ``python -c`` that does, in one thread,
   only what no reader of the file can skip while it vouches for it: one CRC-32 over the data
   section (the check identify makes when the data CRC matches) and decompressing every chunk
   (nothing parsed). Goal: ratio <= 1.5. Printed as the best of each, and as the median of
   each round's pair (the floor run just before identify): on a machine whose speed drifts
   within seconds, the pairs compare the two at the same speed.
3. Memory: peak RSS (``resource.getrusage(RUSAGE_CHILDREN)`` of one child process) of identify
   on the 1-hour recording and on a ~10-hour one (``--hold-s 1050``: 38460 s). Goal: ratio <= 1.2.

Prints one JSON object with the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ITERATE = (
    "from mcap.reader import make_reader\n"
    "import sys\n"
    "n = 0\n"
    "with open(sys.argv[1], 'rb') as f:\n"
    "    for _s, _c, _m in make_reader(f).iter_messages():\n"
    "        n += 1\n"
    "print(n)\n"
)

FLOOR = (
    "import mmap, struct, sys, zlib\n"
    "import zstandard\n"
    "d = zstandard.ZstdDecompressor()\n"
    "with open(sys.argv[1], 'rb') as f:\n"
    "    mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)\n"
    "size = len(mm)\n"
    "pos, n, data_end = 8, 0, None\n"
    "while pos + 9 <= size:\n"
    "    op, length = struct.unpack_from('<BQ', mm, pos)\n"
    "    if op == 0x06:  # CHUNK: start, end, usize, crc, compression, records\n"
    "        (usize,) = struct.unpack_from('<Q', mm, pos + 25)\n"
    "        (clen,) = struct.unpack_from('<I', mm, pos + 37)\n"
    "        at = pos + 41 + clen\n"
    "        comp = bytes(mm[pos + 41:at]).decode()\n"
    "        (rlen,) = struct.unpack_from('<Q', mm, at)\n"
    "        raw = memoryview(mm)[at + 8:at + 8 + rlen]\n"
    "        if comp == 'zstd':\n"
    "            n += len(d.decompress(raw, max_output_size=max(usize, 1)))\n"
    "        elif comp == 'lz4':\n"
    "            import lz4.frame\n"
    "            n += len(lz4.frame.decompress(bytes(raw)))\n"
    "        else:\n"
    "            n += len(raw)\n"
    "    elif op == 0x0F:  # DATA_END\n"
    "        data_end = pos\n"
    "        break\n"
    "    pos += 9 + length\n"
    "crc = zlib.crc32(memoryview(mm)[:data_end if data_end is not None else pos])\n"
    "print(n, crc)\n"
)

PEAK = (
    "import resource, subprocess, sys\n"
    "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL)\n"
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
)


def kneerig_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "kneerig.cli", *args]


def simulate(out: Path, *, hold_s: float, rate: float) -> float:
    if out.exists():
        return 0.0
    t0 = time.perf_counter()
    subprocess.run(kneerig_cmd("simulate", "--out", str(out), "--hold-s", str(hold_s), "--rate", str(rate),
                               "--force"), check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def peak_rss_kib(cmd: list[str]) -> int:
    out = subprocess.run([sys.executable, "-c", PEAK, *cmd], check=True, capture_output=True, text=True)
    return int(out.stdout.strip())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--hold-s", type=float, default=90.0,
                        help="hold of each load in the simulated session (90: ~1 h; 280: ~3 h)")
    parser.add_argument("--workdir", default="/tmp/kneerig_bench")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-memory", action="store_true")
    args = parser.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    rate_tag = f"{int(args.rate)}hz"
    hold_tag = "" if args.hold_s == 90 else f"_hold{args.hold_s:g}s"
    one = work / f"one_hour_{rate_tag}{hold_tag}.mcap"
    sim_1h = simulate(one, hold_s=args.hold_s, rate=args.rate)
    identify = kneerig_cmd("identify", str(one), "--json")  # CRCs validated (the default)
    identify_fast = kneerig_cmd("identify", str(one), "--json", "--no-validate-crcs")
    iterate = [sys.executable, "-c", ITERATE, str(one)]
    floor = [sys.executable, "-c", FLOOR, str(one)]
    t_iter, t_ident, t_fast, t_floor = [], [], [], []
    for _ in range(args.repeats):  # the floor just before identify: a pair in each round
        t_floor.append(wall(floor))
        t_ident.append(wall(identify))
        t_iter.append(wall(iterate))
        t_fast.append(wall(identify_fast))
    paired = sorted(i / f for i, f in zip(t_ident, t_floor))
    result: dict[str, object] = {
        "rate_Hz": args.rate,
        "hold_s": args.hold_s,
        "one_hour_file": str(one),
        "one_hour_bytes": one.stat().st_size,
        "simulate_1h_s": round(sim_1h, 2),
        "iterate_messages_s": round(min(t_iter), 3),
        "identify_s": round(min(t_ident), 3),
        "ratio_identify_over_iterate": round(min(t_ident) / min(t_iter), 2),
        "goal_ratio": 2.5,
        "floor_decompress_crc_s": round(min(t_floor), 3),
        "ratio_identify_over_floor": round(min(t_ident) / min(t_floor), 2),
        "ratio_identify_over_floor_median_of_pairs": round(paired[len(paired) // 2], 2),
        "goal_floor_ratio": 1.5,
        "identify_no_crc_s": round(min(t_fast), 3),
        "ratio_crc_over_no_crc": round(min(t_ident) / min(t_fast), 3),
        "goal_crc_ratio": 1.15,
    }
    if not args.skip_memory:
        ten = work / f"ten_hours_{rate_tag}.mcap"
        sim_10h = simulate(ten, hold_s=1050, rate=args.rate)
        rss_1 = peak_rss_kib(kneerig_cmd("identify", str(one), "--json"))
        rss_10 = peak_rss_kib(kneerig_cmd("identify", str(ten), "--json"))
        t_10 = wall(kneerig_cmd("identify", str(ten), "--json"))
        result.update({
            "ten_hour_file": str(ten),
            "ten_hour_bytes": ten.stat().st_size,
            "simulate_10h_s": round(sim_10h, 2),
            "identify_10h_s": round(t_10, 3),
            "peak_rss_1h_MiB": round(rss_1 / 1024, 1),
            "peak_rss_10h_MiB": round(rss_10 / 1024, 1),
            "ratio_peak_rss_10h_over_1h": round(rss_10 / rss_1, 3),
            "goal_memory_ratio": 1.2,
        })
    result["cpu_count"] = os.cpu_count()
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
