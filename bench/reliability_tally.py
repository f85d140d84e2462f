"""Reliability figures for the README: faults tried and samples lost, by fault kind.

Usage::

    python bench/reliability_tally.py [--rec FILE] [--kills N] [--seed S]

Without ``--rec`` it simulates a small session (2 series x 6 loads x 2 repeats at 50 Hz, 62 s).
Fault kinds: truncation at every chunk boundary; truncation at random offsets; one flipped byte
in a random chunk; a flipped byte in the summary; a missing footer; SIGKILL of a realtime
acquisition at random moments (a shorter session, 6 s); a full disk (RLIMIT_FSIZE) at random
sizes. "lost beyond the fault" counts samples that reached the disk intact (complete, CRC-valid
chunks; for SIGKILL: flushed per the flush log) but were not recovered -- it must be 0. "lost to
the fault" counts the samples inside the damaged chunk or after the cut (the bound of the loss
window). Prints a markdown table; then a second one for the commands a lab runs: random
single-bit flips of the reference recording through ``identify`` (``bench/bitflips.py``) and the
user-mistakes and damage corpus of ``bench/trust_corpus.py`` (``bench/trust_tally.py``).
"""

from __future__ import annotations

import argparse
import json
import random
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from recordings import recording_format as rf  # noqa: E402
from recordings.check import check_recording  # noqa: E402
from recordings.recover import recover_file  # noqa: E402
from recordings.writer import flushlog_path  # noqa: E402
from kneerig.cli import main  # noqa: E402
from bench.common import DISK_OPTS, KILL_OPTS, SHORT, chunk_table, flush_points, log_lines as _log_lines  # noqa: E402

ISL = rf.TOPIC_ISL


class Row:
    def __init__(self, kind: str) -> None:
        self.kind, self.tried, self.recovered_all, self.lost_beyond, self.lost_fault = kind, 0, 0, 0, 0
        self.detected, self.exit_codes = 0, {}

    def add(self, *, want: int, got: int, fault_loss: int, detected: bool, code: int) -> None:
        self.tried += 1
        self.lost_beyond += max(want - got, 0)
        self.recovered_all += got >= want
        self.lost_fault += fault_loss
        self.detected += detected
        self.exit_codes[code] = self.exit_codes.get(code, 0) + 1


def recovered(path: Path, out: Path) -> tuple[int, int]:
    res = recover_file(path, out, force=True)
    return (res.topics[ISL].samples if ISL in res.topics else 0), res.exit_code


def main_() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rec", help="a complete recording (default: simulate a small one)")
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--random-cuts", type=int, default=50)
    ap.add_argument("--flips", type=int, default=50)
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--flips-identify", type=int, default=200,
                    help="random single-bit flips of the reference recording through identify "
                         "(0: skip; default 200)")
    ap.add_argument("--no-corpus", action="store_true",
                    help="skip the user-mistakes and damage corpus (bench/trust_corpus.py)")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    work = Path(tempfile.mkdtemp(prefix="kneerig-tally-"))
    rec = Path(a.rec) if a.rec else work / "small.mcap"
    if not a.rec:
        assert main(["simulate", "--out", str(rec), *SHORT]) == 0
    data = rec.read_bytes()
    table = chunk_table(rec)
    total = sum(c.samples[ISL] for c in table)
    out = work / "fixed.mcap"
    rows: list[Row] = []

    def cut_rows(kind: str, cuts: list[int]) -> None:
        row = Row(kind)
        for cut in cuts:
            f = work / "cut.mcap"
            f.write_bytes(data[:cut])
            want = sum(c.samples[ISL] for c in table if c.end <= cut)
            got, code = recovered(f, out)
            row.add(want=want, got=got, fault_loss=total - got,
                    detected=bool(check_recording(f).findings), code=code)
        rows.append(row)

    cut_rows("truncation at a chunk boundary", sorted({c.start for c in table} | {c.end for c in table}))
    cut_rows("truncation at a random offset", [rng.randrange(table[0].start, len(data))
                                               for _ in range(a.random_cuts)])
    row = Row("flipped byte in chunk data")
    for _ in range(a.flips):
        c = rng.choice(table)
        b = bytearray(data)
        b[rng.randrange(c.start + 9 + 40, c.end)] ^= rng.randrange(1, 256)
        f = work / "flip.mcap"
        f.write_bytes(bytes(b))
        got, code = recovered(f, out)
        row.add(want=total - c.samples[ISL], got=got, fault_loss=total - got,
                detected=check_recording(f).exit_code == 1, code=code)
    rows.append(row)
    row = Row("flipped byte in the summary")
    for _ in range(10):
        b = bytearray(data)
        b[rng.randrange(table[-1].end + 200, len(data) - 40)] ^= 0xFF
        f = work / "summ.mcap"
        f.write_bytes(bytes(b))
        got, code = recovered(f, out)
        rep = check_recording(f)
        row.add(want=total, got=got, fault_loss=total - got,
                detected=any(x.kind == "summary_damaged" for x in rep.findings), code=code)
    rows.append(row)
    row = Row("missing footer")
    f = work / "nofoot.mcap"
    f.write_bytes(data[: len(data) - 37])
    got, code = recovered(f, out)
    row.add(want=total, got=got, fault_loss=total - got, detected=check_recording(f).exit_code == 1, code=code)
    rows.append(row)

    # SIGKILL of a realtime acquisition
    full = work / "kfull.mcap"
    assert main(["simulate", "--out", str(full), *KILL_OPTS]) == 0
    points = flush_points(full)
    ktotal = points[-1]
    row = Row("SIGKILL during acquisition")
    outs = [work / f"k{i}.mcap" for i in range(a.kills)]
    delays = [rng.uniform(0, 5.9) for _ in outs]
    procs = [subprocess.Popen([sys.executable, "-m", "kneerig.cli", "simulate", "--out", str(o),
                               "--realtime", *KILL_OPTS], cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for o in outs]
    ready: dict[int, float] = {}
    killed: set[int] = set()
    t_end = time.monotonic() + 120
    while len(killed) < len(procs) and time.monotonic() < t_end:
        now = time.monotonic()
        for i, (p, o) in enumerate(zip(procs, outs)):
            if i in killed:
                continue
            if i not in ready and _log_lines(o):
                ready[i] = now
            if i in ready and now >= ready[i] + delays[i]:
                p.send_signal(signal.SIGKILL)
                killed.add(i)
        time.sleep(0.01)
    for p in procs:
        p.wait()
    for o in outs:
        lines = _log_lines(o)
        flushed = lines[-1]["topics"][ISL][1] if lines else 0
        if not flushlog_path(o).exists():
            flushed = ktotal
        got, code = recovered(o, out)
        row.add(want=flushed, got=got, fault_loss=ktotal - got, detected=check_recording(o).exit_code == 1,
                code=code)
    rows.append(row)

    # disk full
    dfull = work / "dfull.mcap"
    assert main(["simulate", "--out", str(dfull), *DISK_OPTS]) == 0
    dtable = chunk_table(dfull)
    dtotal = sum(c.samples[ISL] for c in dtable)
    row = Row("disk full (RLIMIT_FSIZE)")
    for _ in range(6):
        limit = rng.randrange(dtable[0].end, dtable[-1].end)

        def pre(limit=limit) -> None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

        o = work / "disk.mcap"
        o.unlink(missing_ok=True)
        proc = subprocess.run([sys.executable, "-m", "kneerig.cli", "simulate", "--out", str(o), *DISK_OPTS],
                              cwd=REPO, capture_output=True, text=True, preexec_fn=pre)
        one_line = proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1
        size = o.stat().st_size
        want = sum(c.samples[ISL] for c in dtable if c.end <= size)
        got, code = recovered(o, out)
        row.add(want=want, got=got, fault_loss=dtotal - got, detected=one_line, code=code)
    rows.append(row)

    print(f"recording: {len(table)} chunks, {total} samples per topic ({rec.name}); "
          f"SIGKILL session {ktotal}; disk-full session {dtotal}\n")
    print("| fault | tried | detected | all intact samples recovered | samples lost beyond the fault "
          "| samples lost to the fault (total) | recover exit codes |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        codes = ", ".join(f"{k}: {v}" for k, v in sorted(r.exit_codes.items()))
        print(f"| {r.kind} | {r.tried} | {r.detected} | {r.recovered_all} | {r.lost_beyond} | "
              f"{r.lost_fault} | {codes} |")
    if a.flips_identify or not a.no_corpus:
        print("\nThe commands a lab runs, on damage and on user mistakes: \"detected\" = "
              "refused in one line or warned by name; \"lost beyond the fault\" = inputs or "
              "pre-existing outputs changed or lost, or (bit flips) a K changed without a warning.\n")
        _command_faults(a, work)
    print(json.dumps({"work_dir": str(work)}), file=sys.stderr)


def _command_faults(a: argparse.Namespace, work: Path) -> None:
    """Random bit flips through identify, and the corpus of bench/trust_corpus.py, as one table."""
    sys.path.insert(0, str(REPO / "bench"))
    from bitflips import tally as flip_tally
    from trust_tally import corpus_table, run_corpus

    table = corpus_table(run_corpus(work / "corpus")) if not a.no_corpus else ""
    lines = table.splitlines() or ["| fault or mistake | tried | detected | lost beyond the fault "
                                   "| passed the corpus rules | exit codes |", "|---|---|---|---|---|---|"]
    if a.flips_identify:
        res = flip_tally(a.flips_identify, a.seed, work / "flips")
        c = res["counts"]
        lines.insert(2, f"| random single-bit flip of the reference recording, through identify "
                        f"(same K: {c['same']}) | {res['flips']} | {c['warned'] + c['exit2']} | "
                        f"{c['silent']} | {res['flips'] - c['silent'] - c['crash']} | "
                        f"0: {c['same'] + c['warned']}, 2: {c['exit2']}, crash: {c['crash']} |")
    print("\n".join(lines))


if __name__ == "__main__":
    main_()
