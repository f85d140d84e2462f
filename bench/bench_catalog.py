"""Benchmark ``kneerig catalog`` on 1,000 small recordings (goal: < 10 s, reading no chunk).

Usage::

    python bench/bench_catalog.py [--n 1000] [--workdir /tmp/kbench_catalog] [--unique N]

1. Simulates ``--n`` small recordings once into ``WORKDIR/recordings`` (``--rate 20 --repeats 1
   --hold-s 2 ...``, one seed each, ~45 kB, ~0.15 s each; ``--unique N`` simulates N and copies
   them to reach ``--n`` files: the same bytes per file, so the same work per file).
2. Times, best of 3, in this process: the catalog with SHA-256 (the default), without
   (``sha256=False``: summary + session record only), and two baselines over the same files:
   reading every byte (``cat``: what hashing cannot beat) and iterating every message with
   ``mcap.reader`` (what a catalog that read the chunks would cost; on the first 100 files,
   scaled to ``--n``).
3. Times the CLI once in a fresh process: ``kneerig catalog DIR --out WORKDIR/catalog.parquet``.

Prints one JSON object with the numbers.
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
sys.path.insert(0, str(REPO))
SIM = ["--rate", "20", "--repeats", "1", "--hold-s", "2", "--settle-s", "1", "--baseline-s", "1",
       "--recovery-s", "1"]


def generate(directory: Path, n: int, unique: int) -> list[Path]:
    from kneerig.cli import main

    directory.mkdir(parents=True, exist_ok=True)
    paths = [directory / f"rec_{i:05d}.mcap" for i in range(n)]
    for i, p in enumerate(paths):
        if p.exists():
            continue
        if i < unique:
            assert main(["simulate", "--out", str(p), "--seed", str(i), *SIM]) == 0
        else:
            shutil.copyfile(paths[i % unique], p)
    return paths


def best(fn, repeats: int = 3) -> float:  # noqa: ANN001
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--unique", type=int, default=None, help="simulate this many, copy the rest")
    ap.add_argument("--workdir", default="/tmp/kbench_catalog")
    args = ap.parse_args()
    work = Path(args.workdir)
    t = time.perf_counter()
    paths = generate(work / "recordings", args.n, args.unique or args.n)
    gen_s = time.perf_counter() - t

    from mcap.reader import make_reader

    from recordings.catalog import catalog

    rows: list = []

    def with_sha() -> None:
        rows[:] = catalog([work / "recordings"])

    def cat_all() -> None:
        for p in paths:
            with open(p, "rb") as fh:
                while fh.read(1 << 20):
                    pass

    def iterate_100() -> None:
        for p in paths[:100]:
            with open(p, "rb") as fh:
                for _ in make_reader(fh).iter_messages():
                    pass

    t_sha = best(with_sha)
    assert len(rows) == args.n and all(r["complete"] for r in rows)
    t_nosha = best(lambda: catalog([work / "recordings"], sha256=False))
    t_cat = best(cat_all)
    t_iter = best(iterate_100) * len(paths) / min(100, len(paths))
    out = work / "catalog.parquet"
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "kneerig.cli", "catalog", str(work / "recordings"),
                           "--out", str(out), "--force"], cwd=REPO, capture_output=True, text=True)
    t_cli = time.perf_counter() - t
    assert proc.returncode == 0, proc.stderr
    print(json.dumps({
        "n_recordings": len(paths), "bytes_total": sum(os.path.getsize(p) for p in paths),
        "generate_s": round(gen_s, 2),
        "catalog_s": round(t_sha, 3), "catalog_no_sha256_s": round(t_nosha, 3),
        "baseline_read_all_bytes_s": round(t_cat, 3),
        "baseline_iterate_all_messages_s_est": round(t_iter, 3),
        "cli_fresh_process_s": round(t_cli, 3),
        "goal_catalog_under_10_s": t_sha < 10.0,
        "ratio_iterate_over_catalog_no_sha": round(t_iter / t_nosha, 1),
        "loadavg": os.getloadavg(),
    }, indent=1))


if __name__ == "__main__":
    main()
