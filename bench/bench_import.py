"""Benchmark: ``kneerig import simvitro`` of an hour of 1 kHz trials vs npTDMS alone, in one run.

Usage::

    python bench/bench_import.py [--cache DIR] [--repeat N] [--segments S] [--keep-output]
                                 [--levels L,L,...]

The trial set (the Open Knee(s) laxity layout: AP, VV, IE at 0, 30, 60, 90 degrees, 12 trial
folders, holds of 17.5 s and ramps of 5 s at 1 kHz, realistic noise: 3.45 M samples, about
57.5 min) is written once with the fixture writer the tests use (``bench/simvitro_fixture.py``, npTDMS) into
``--cache`` (default ``$XDG_CACHE_HOME/kneerig/bench_import`` or ``~/.cache/...``) and reused.

``--segments`` (default 1000, one TDMS segment per 0.29 s of a 5-minute trial): files written
while acquiring, as LabVIEW's TDMS Write does (a new segment per write unless buffered), not
defragmented; ``--segments 20`` is a file written in a few large pieces (npTDMS's best case).
Then, in this one process and interleaved, ``--repeat`` times (default 5), it times

1. npTDMS alone: ``nptdms.TdmsFile.read(path)`` of every TDMS file (all channel data in
   memory),
2. the import: ``kneerig import simvitro FOLDER... --out OUT.mcap --force`` run in-process
   (``kneerig.cli.main``): reading, SHA-256, checks, holds, lag estimate, writing the recording,
3. the floor the import cannot go below while it keeps its integrity features and its output,
   each part alone: SHA-256 of every input byte (read into one buffer), zstd compression of the
   recording's chunks at the import's level with their CRC-32s (one thread), and writing the
   recording's bytes to a new file with its data-section CRC-32 and fsync,

and prints the medians, the ratio import / npTDMS (the issue's target: <= 2) in wall and CPU
seconds (all threads; steadier on a shared machine), the floor's parts in CPU seconds, one more
import timed in its two phases (reading + checking; writing the recording), and with
``--levels`` the write phase and the recording's size at other zstd levels. The machine may be
shared: compare the ratios of one run, not times across runs.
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
    sys.path.insert(0, str(REPO))
    from bench import simvitro_fixture as fx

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
    """One more import as the CLI runs it, in its two phases (wall, CPU s): reading + checking
    every trial while its chunks are built and compressed (``SimVitroImport.add``, the next
    file read ahead), and writing the file (``SimVitroImport.finish``)."""
    from recordings.simvitro_import import SimVitroImport
    from recordings.simvitro import ReadAhead, read_trial

    t, c = time.perf_counter(), time.process_time()
    build, ahead = SimVitroImport(), ReadAhead()
    for i, f in enumerate(folders):
        if i + 1 < len(folders):
            ahead.prefetch(folders[i + 1])
        build.add(read_trial(f, scratch=ahead))
    read = (time.perf_counter() - t, time.process_time() - c)
    t, c = time.perf_counter(), time.process_time()
    build.finish(out, overwrite=True)
    write = (time.perf_counter() - t, time.process_time() - c)
    return {"read + check + chunks compressed": read, "write the file": write}


def _chunk_payloads(path: Path) -> list[bytes]:
    """The uncompressed records of every chunk of a recording (for the floor's compression)."""
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    d = zstandard.ZstdDecompressor()
    with open(path, "rb") as f:
        return [d.decompress(r.data, max_output_size=r.uncompressed_size)
                for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


def time_floor(files: list[Path], payloads: list[bytes], recording: bytes,
               tmp: Path) -> dict[str, tuple[float, float]]:
    """Wall and CPU seconds of each unavoidable part, alone (see the module docstring)."""
    import hashlib
    import zlib

    from recordings.simvitro_import import IMPORT_ZSTD_LEVEL
    from recordings.writer import zstd_compressor
    from recordings.simvitro import ReadBuffer

    out = {}
    buf = ReadBuffer()
    t, c = time.perf_counter(), time.process_time()
    for p in files:
        hashlib.sha256(buf.read(p)).hexdigest()
    out["SHA-256 of the inputs"] = (time.perf_counter() - t, time.process_time() - c)
    compress = zstd_compressor(IMPORT_ZSTD_LEVEL)
    t, c = time.perf_counter(), time.process_time()
    for chunk in payloads:
        zlib.crc32(chunk)
        compress(chunk)
    out[f"zstd level {IMPORT_ZSTD_LEVEL} + chunk CRC-32 (1 thread)"] = (
        time.perf_counter() - t, time.process_time() - c)
    target = tmp / "floor.bin"
    view = memoryview(recording)
    t, c = time.perf_counter(), time.process_time()
    with open(target, "wb") as f:
        for i in range(0, len(view), 8 << 20):
            f.write(view[i:i + (8 << 20)])
        zlib.crc32(view)
        f.flush()
        os.fsync(f.fileno())
    out["write the recording + data CRC-32 + fsync"] = (time.perf_counter() - t, time.process_time() - c)
    target.unlink()
    return out


def time_levels(folders: list[Path], levels: list[int], tmp: Path) -> list[tuple[int, float, float, int]]:
    """The write phase at each zstd level: (level, wall s, CPU s, recording bytes)."""
    from recordings.simvitro_import import read_trials, write_simvitro_recording
    from recordings.writer import zstd_compressor

    trials = read_trials([str(f) for f in folders])
    rows = []
    for level in levels:
        out = tmp / f"level{level}.mcap"
        t, c = time.perf_counter(), time.process_time()
        write_simvitro_recording(trials, out, overwrite=True, compress=zstd_compressor(level))
        rows.append((level, time.perf_counter() - t, time.process_time() - c, out.stat().st_size))
        out.unlink()
    return rows


def main(argv: list[str] | None = None) -> int:
    import statistics

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", metavar="DIR", help="where the TDMS trial set is kept")
    parser.add_argument("--repeat", type=int, default=5, metavar="N", help="rounds (default 5)")
    parser.add_argument("--segments", type=int, default=1000, metavar="S",
                        help="TDMS segments per file (default 1000: written while acquiring)")
    parser.add_argument("--keep-output", metavar="OUT.mcap", help="keep the imported recording here")
    parser.add_argument("--levels", metavar="L,L,...", default="",
                        help="also time the write phase at these zstd levels (e.g. 3,1,-1,-3)")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")
    try:
        levels = [int(x) for x in args.levels.split(",") if x.strip()]
    except ValueError:
        parser.error("--levels must be integers separated by commas")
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
        time_import(folders, out)  # and the import's; its output feeds the floor
        payloads, recording = _chunk_payloads(out), out.read_bytes()
        rows: dict[str, list[tuple[float, float]]] = {}
        n = 0
        for r in range(args.repeat):
            dt, dc, n = time_nptdms(files)
            rows.setdefault("npTDMS", []).append((dt, dc))
            rows.setdefault("import", []).append(time_import(folders, out))
            for name, v in time_floor(files, payloads, recording, Path(tmp)).items():
                rows.setdefault(name, []).append(v)
            (rt, rc), (it, ic) = rows["npTDMS"][-1], rows["import"][-1]
            print(f"round {r + 1}: npTDMS {rt:.3f} s (CPU {rc:.3f} s), import {it:.3f} s "
                  f"(CPU {ic:.3f} s), ratio {it / rt:.2f} (CPU {ic / rc:.2f}); "
                  f"load average {os.getloadavg()[0]:.2f}", file=sys.stderr)
        out_size = out.stat().st_size
        del payloads, recording
        phases = time_phases(folders, Path(tmp) / "phases.mcap")
        by_level = time_levels(folders, levels, Path(tmp)) if levels else []
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v))
           for k, v in rows.items()}
    (rt, rc), (it, ic) = med["npTDMS"], med["import"]
    ratios = sorted(w / r for (w, _), (r, _) in zip(rows["import"], rows["npTDMS"]))
    print(f"{len(files)} TDMS files, {size / 1e6:.1f} MB, {n} samples "
          f"({n / RATE_HZ / 60:.1f} min at {RATE_HZ:g} Hz); recording {out_size / 1e6:.1f} MB")
    print(f"medians of {args.repeat} rounds: npTDMS TdmsFile.read {rt:.3f} s (CPU {rc:.3f} s); "
          f"kneerig import simvitro {it:.3f} s (CPU {ic:.3f} s)")
    print(f"ratio import / npTDMS: {it / rt:.2f} wall (per round {ratios[0]:.2f}..{ratios[-1]:.2f}; "
          f"target <= 2), {ic / rc:.2f} CPU seconds (all threads)")
    floor = [k for k in med if k not in ("npTDMS", "import")]
    floor_cpu = rc + sum(med[k][1] for k in floor)
    print(f"floor (npTDMS + each part alone, CPU s): {floor_cpu:.3f} = {floor_cpu / rc:.2f} x npTDMS; "
          f"the import is {ic / floor_cpu:.2f} x its floor")
    for k in floor:
        print(f"  {k}: {med[k][1]:.3f} s CPU ({med[k][1] / rc:.2f} x npTDMS), {med[k][0]:.3f} s wall")
    for name, (wall, cpu) in phases.items():
        print(f"  phase {name}: {wall:.3f} s wall, {cpu:.3f} s CPU")
    for level, wall, cpu, nbytes in by_level:
        print(f"  write phase at zstd level {level}: {wall:.3f} s wall, {cpu:.3f} s CPU, "
              f"recording {nbytes / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
