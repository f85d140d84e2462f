"""``kneerig catalog DIR... [--out catalog.parquet|.csv] [--csv FILE.csv] [--json] [--check]
[--no-sha256]`` (import-light registration; :mod:`recordings.catalog` does the work)."""

from __future__ import annotations

import argparse
import sys

from kneerig.argtypes import input_path, output_path


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``catalog`` to the kneerig parser."""
    p = sub.add_parser(
        "catalog", help="list recordings (specimen, series, duration, complete?) from their summaries",
        description="One row per *.mcap file found (recursively): read from the MCAP summary and "
        "metadata records only (no chunk is read, except with --check); SHA-256 of each file. "
        "A catalog file names each recording by its path relative to the catalog file's folder.")
    input_path(p, "paths", nargs="+", kind="path", content="recordings", reads=("**/*.mcap",),
               metavar="DIR", help="directories (searched recursively) or files")
    output_path(p, "--out", metavar="FILE.parquet",
                help="write the catalog (Parquet for .parquet, CSV for .csv)")
    output_path(p, "--csv", metavar="FILE.csv", help="write the catalog as CSV")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON array")
    p.add_argument("--check", action="store_true",
                   help="run `kneerig check` on each file for the check column (reads every chunk)")
    p.add_argument("--no-sha256", action="store_true",
                   help="skip hashing (hashing is the one step that reads every byte of a file)")
    p.add_argument("--force", action="store_true", help="overwrite existing --out / --csv files")
    p.set_defaults(handler=run_catalog)


def run_catalog(args: argparse.Namespace) -> int:
    """Handler of ``kneerig catalog``."""
    import json

    from recordings.catalog import catalog, catalog_format, catalog_frame, write_catalog

    files = [(option, path, catalog_format(path, option=option, allowed=allowed))
             for option, path, allowed in (("--out", args.out, ("parquet", "csv")),
                                           ("--csv", args.csv, ("csv",))) if path]
    rows = catalog(args.paths, sha256=not args.no_sha256, check=args.check)
    frame = catalog_frame(rows)
    for option, path, fmt in files:
        write_catalog(frame, path, option=option, fmt=fmt)
    if args.json:
        print(json.dumps(rows))
    else:
        n_complete = sum(bool(r["complete"]) for r in rows)
        for r in rows:
            what = r["error"] or (f"{r['specimen_id']} {r['series']} {r['flexion_deg']} deg "
                                  f"{r['duration_s'] if r['duration_s'] is not None else '?'} s")
            print(f"{r['path']}: {r['end_state']}; {what}; {r['check']}")
        print(f"{len(rows)} recording(s), {n_complete} complete", file=sys.stderr)
    return 0
