"""Benchmark: ``kneerig import simvitro`` of an hour of 1 kHz trials vs npTDMS alone, in one run.

Usage::

    python bench/bench_import.py [--cache DIR] [--repeat N] [--segments S] [--keep-output]

The trial set (the Open Knee(s) laxity layout: AP, VV, IE at 0, 30, 60, 90 degrees, 12 trial
folders, holds of 17.5 s and ramps of 5 s at 1 kHz, realistic noise: 3.45 M samples, about
57.5 min) is written once with the tests' writer (``tests/simvitro_fixture.py``, npTDMS) into
``--cache`` (default ``$XDG_CACHE_HOME/kneerig/bench_import`` or ``~/.cache/...``) and reused.
Then, in this one process and interleaved, ``--repeat`` times (default 3), it times

1. npTDMS alone: ``nptdms.TdmsFile.read(path)`` of every TDMS file (all channel data in
   memory), and
2. the import: ``kneerig import simvitro FOLDER... --out OUT.mcap --force`` run in-process
   (``kneerig.cli.main``): reading, checks, holds, lag estimate, writing the recording,

and prints the best of each and the ratio import / npTDMS (the issue's target: <= 2), the same
ratio in CPU seconds (all threads; steadier on a shared machine), and one more import timed in
its two phases (reading + checking; writing the recording). The machine may be shared: compare
the ratios of one run, not times across runs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RATE_HZ = 1000.0
HOLD_S = 17.5
RAMP_S = 5.0


def _cache_dir(given: str | None, segments: int) -> Path:
    if given:
        return Path(given)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "kneerig" / "bench_import" / f"hour_{int(RATE_HZ)}Hz_{segments}seg"


def generate(root: Path, *, segments: int) -> list[Path]:
    """Write (once) the 12 trial folders; returns them in protocol order."""
    sys.path.insert(0, str(REPO / "tests"))
    import simvitro_fixture as fx

    done = root / ".complete"
    knee = fx.FixtureKnee()
    folders = []
    k = 0
    for flex in fx.FLEXIONS_DEG:
        for protocol in fx.PROTOCOL:
            k += 1
            folders.append((root / f"{k:03d}_{protocol} laxity_{int(flex)}degrees", flex, protocol, k))
    if not done.exists():
        root.mkdir(parents=True, exist_ok=True)
        print(f"writing the trial set to {root} (once) ...", file=sys.stderr)
        for folder, flex, protocol, seed in folders:
            dof, levels = fx.PROTOCOL[protocol]
            import numpy as np

            arrays = fx.trial_arrays(knee, flex, dof, levels, rate_hz=RATE_HZ, hold_s=HOLD_S,
                                     ramp_s=RAMP_S, noise=True, rng=np.random.default_rng(seed))
            (folder / "Data").mkdir(parents=True, exist_ok=True)
            (folder / "Configuration").mkdir(parents=True, exist_ok=True)
            fx.write_tdms(folder / "Data" / f"{folder.name}_main_processed.tdms", arrays,
                          segments=segments)
            fx.write_project(folder / "Configuration" / "Project.sVprj",
                             state=fx.state_cfg_text(knee.offset_m_rad),
                             setup=fx.setup_cfg_text("right"))
        done.write_text("ok\n")
    return [f for f, *_ in folders]


def time_nptdms(files: list[Path]) -> tuple[float, float, int]:
    """Wall and CPU (all threads) seconds of ``TdmsFile.read`` of every file; samples."""
    from nptdms import TdmsFile

    t, c = time.perf_counter(), time.process_time()
    n = 0
    for p in files:
        f = TdmsFile.read(str(p))
        n += len(f["State.Knee JCS"]["Knee JCS Medial"])
    return time.perf_counter() - t, time.process_time() - c, n


def time_import(folders: list[Path], out: Path) -> tuple[float, float]:
    from kneerig.cli import main as kneerig_main

    argv = ["import", "simvitro", *map(str, folders), "--out", str(out), "--force"]
    stdout, stderr = io.StringIO(), io.StringIO()
    t, c = time.perf_counter(), time.process_time()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = kneerig_main(argv)
    dt, dc = time.perf_counter() - t, time.process_time() - c
    if code not in (0, None):
        raise SystemExit(f"import failed ({code}): {stderr.getvalue().strip()}")
    return dt, dc


def time_phases(folders: list[Path], out: Path) -> dict[str, tuple[float, float]]:
    """One more import, in its two phases (wall, CPU s): reading + checking every trial
    (``recordings.import_cli.read_trials``), and writing the recording
    (``write_simvitro_recording``: MCAP zstd chunks with CRCs)."""
    from recordings.import_cli import read_trials, write_simvitro_recording

    t, c = time.perf_counter(), time.process_time()
    trials = read_trials([str(f) for f in folders])
    read = (time.perf_counter() - t, time.process_time() - c)
    t, c = time.perf_counter(), time.process_time()
    write_simvitro_recording(trials, out, overwrite=True)
    write = (time.perf_counter() - t, time.process_time() - c)
    return {"read + check (threads)": read, "write recording": write}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", metavar="DIR", help="where the TDMS trial set is kept")
    parser.add_argument("--repeat", type=int, default=3, metavar="N", help="rounds (default 3)")
    parser.add_argument("--segments", type=int, default=20, metavar="S",
                        help="TDMS segments per file (default 20)")
    parser.add_argument("--keep-output", metavar="OUT.mcap", help="keep the imported recording here")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")
    sys.path.insert(0, str(REPO))
    os.chdir(REPO)  # the worktree's code (kneerig.cli from here)
    folders = generate(_cache_dir(args.cache, args.segments), segments=args.segments)
    files = [next((f / "Data").glob("*_main_processed.tdms")) for f in folders]
    size = sum(p.stat().st_size for p in files)
    import kneerig.cli  # noqa: F401  - module import outside the timings
    import nptdms  # noqa: F401

    with tempfile.TemporaryDirectory(prefix="bench-import-") as tmp:
        out = Path(args.keep_output) if args.keep_output else Path(tmp) / "imported.mcap"
        time_nptdms(files[:1])  # warm the page cache and imports
        reads, imports, read_cpu, import_cpu = [], [], [], []
        n = 0
        for r in range(args.repeat):
            dt, dc, n = time_nptdms(files)
            reads.append(dt)
            read_cpu.append(dc)
            dt, dc = time_import(folders, out)
            imports.append(dt)
            import_cpu.append(dc)
            print(f"round {r + 1}: npTDMS {reads[-1]:.3f} s (CPU {read_cpu[-1]:.3f} s), import "
                  f"{imports[-1]:.3f} s (CPU {import_cpu[-1]:.3f} s), ratio {imports[-1] / reads[-1]:.2f}",
                  file=sys.stderr)
        out_size = out.stat().st_size
        phases = time_phases(folders, Path(tmp) / "phases.mcap")
    best_read, best_import = min(reads), min(imports)
    print(f"{len(files)} TDMS files, {size / 1e6:.1f} MB, {n} samples "
          f"({n / RATE_HZ / 60:.1f} min at {RATE_HZ:g} Hz); recording {out_size / 1e6:.1f} MB")
    print(f"npTDMS TdmsFile.read (best of {args.repeat}): {best_read:.3f} s")
    print(f"kneerig import simvitro (best of {args.repeat}): {best_import:.3f} s")
    print(f"ratio import / npTDMS: {best_import / best_read:.2f} (target <= 2); CPU seconds (all "
          f"threads, best): {min(import_cpu):.3f} / {min(read_cpu):.3f} = "
          f"{min(import_cpu) / min(read_cpu):.2f}")
    for name, (wall, cpu) in phases.items():
        print(f"  phase {name}: {wall:.3f} s wall, {cpu:.3f} s CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
