"""Tally of the user-mistakes and damage corpus (``bench/trust_corpus.py``), by kind.

Usage::

    python bench/trust_tally.py [--entries]

Runs every corpus entry through kneerig's command line (as ``tests/test_trust_corpus.py`` does)
and prints a markdown table: per kind, entries tried, detected (refused with one line, or a
warning that names the problem), and "lost beyond the fault": inputs or pre-existing outputs
changed or lost against the rules (must be 0); with ``--entries`` also one row per entry (exit
code, the one line). ``bench/reliability_tally.py`` prints the same table after its own.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.trust_corpus import CORPUS, run_entry  # noqa: E402

KIND_TITLES = {
    "damage": "damaged recording (flipped bit, garbage chunk, bad length, truncation, foreign MCAP)",
    "mistake": "output onto an input / existing file / device / FIFO; failing second output",
    "option": "misleading or malformed option or JSON input",
    "bounds": "absurd sizes, NaN, overflow, no display",
    "signal": "SIGINT / SIGTERM / SIGKILL mid-command",
    "concurrency": "two writers of one output at once",
    "disk": "full disk (64 KiB tmpfs)",
}


def run_corpus(work: Path) -> list[tuple[object, object, object, object]]:
    out = []
    for i, entry in enumerate(CORPUS):
        try:
            case, res, verdict = run_entry(entry, work / f"e{i:02d}")
        except BaseException as error:  # noqa: BLE001 - a skipped entry (e.g. no tmpfs) is reported
            if type(error).__name__ == "Skipped":
                out.append((entry, None, None, None))
                continue
            raise
        out.append((entry, case, res, verdict))
    return out


def corpus_table(results, *, entries: bool = False) -> str:
    lines = ["| fault or mistake | tried | detected | lost beyond the fault | passed the corpus rules | exit codes |",
             "|---|---|---|---|---|---|"]
    for kind, title in KIND_TITLES.items():
        rows = [r for r in results if r[0].kind == kind and r[3] is not None]
        if not rows:
            continue
        codes: dict[int, int] = {}
        for _, _, res, _ in rows:
            codes[res.code] = codes.get(res.code, 0) + 1
        lines.append(f"| {title} | {len(rows)} | {sum(v.detected for *_, v in rows)} | "
                     f"{sum(v.lost for *_, v in rows)} | {sum(v.ok for *_, v in rows)} | "
                     + ", ".join(f"{k}: {n}" for k, n in sorted(codes.items())) + " |")
    if entries:
        lines += ["", "| entry | exit | the one line (or the warning) | ok |", "|---|---|---|---|"]
        for entry, case, res, verdict in results:
            if verdict is None:
                lines.append(f"| {entry.name} | skipped | | |")
                continue
            line = verdict.line.replace("|", "\\|")[:160]
            lines.append(f"| {entry.name} | {res.code} | {line} | {'yes' if verdict.ok else 'NO: ' + '; '.join(verdict.problems)[:200]} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--entries", action="store_true", help="also one row per corpus entry")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="kneerig-trust-") as tmp:
        results = run_corpus(Path(tmp))
    print(corpus_table(results, entries=a.entries))
    return 0 if all(v is None or v.ok for *_, v in results) else 1


if __name__ == "__main__":
    sys.exit(main())
