"""``kneerig batch identify`` and ``kneerig study`` (import-light: heavy imports in handlers).

``kneerig batch identify CATALOG_OR_FILES... --out DIR [identify options] [--executor
serial|processes|dask] [--workers N] [--scheduler tcp://HOST:PORT] [--json]``
``kneerig study DIR [--by specimen,series,flexion] [--pair A,B] [--csv FILE | --parquet FILE]
[--json]``
"""

from __future__ import annotations

import argparse
import sys

from kneerig.argtypes import input_path, output_path
from kneerig.argtypes import positive_int as _positive_int
from reduction.batch import MAX_WORKERS_PER_CPU


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``batch`` and ``study`` to the kneerig parser."""
    from reduction.cli import add_identify_options

    b = sub.add_parser("batch", help="run a reduction over many recordings (batch identify)")
    bsub = b.add_subparsers(dest="batch_command", metavar="JOB", parser_class=type(b))
    bsub.required = True
    bi = bsub.add_parser(
        "identify", help="identify every recording; one DIR/<stem>.json each (cached by content hash)",
        description="Identify every recording of the catalogs, directories or files given, in "
        "parallel, with the options of `kneerig identify`. One DIR/<stem>.json per recording "
        "(the `identify --json` document), DIR/<stem>.error for a failure; unchanged inputs "
        "with unchanged options are not recomputed (DIR/.cache.json). Exit 1 when a recording "
        "failed (the others are complete).")
    input_path(bi, "inputs", nargs="+", kind="path", content="batch_inputs",
               reads=("**/*.mcap",), metavar="CATALOG_OR_FILES",
               help="catalog .parquet/.csv files, directories, or .mcap files")
    output_path(bi, "--out", kind="directory", required=True, metavar="DIR",
                help="result directory (created; locked while the batch writes it)")
    add_identify_options(bi)
    bi.add_argument("--executor", choices=("serial", "processes", "dask"), default=None,
                    help="serial, local worker processes (default), or dask (default with --scheduler)")
    bi.add_argument("--workers", type=_positive_int, metavar="N",
                    help="worker processes (default: the CPUs available; at most "
                         f"{MAX_WORKERS_PER_CPU} per CPU available, unless --scheduler)")
    bi.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                    help="a running Dask scheduler (implies --executor dask)")
    bi.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    bi.add_argument("--json", action="store_true",
                    help='print {"computed", "cached", "failed", "results": [...]}')
    bi.add_argument("--force", action="store_true",
                    help="replace the result of another recording that has the same name in DIR "
                         "(without it such a batch is refused before anything is computed)")
    bi.set_defaults(handler=run_batch_identify)

    s = sub.add_parser(
        "study", help="study tables: identified terms per recording, mean, SD, 95%% CI, paired differences",
        description="Read a batch result directory; per recording every K_knee entry, the U entries "
        "and K_joint of each series and the validation counts; their mean, SD and t-based 95% "
        "confidence interval across specimens per group; paired differences between two series "
        "of the same specimen.")
    input_path(s, "directory", kind="directory", content="batch_results",
               reads=("*.json", "*.error", ".cache.json"), metavar="DIR",
               help="a `kneerig batch identify` result directory")
    s.add_argument("--by", default="series,flexion", metavar="KEYS",
                   help="group keys among specimen, side, condition, series, flexion, method "
                   "(default series,flexion: statistics across specimens)")
    s.add_argument("--pair", default=None, metavar="A,B",
                   help="paired difference A - B between two series of each specimen "
                   "(default intact,acl_cut)")
    out = s.add_mutually_exclusive_group()
    output_path(out, "--csv", metavar="FILE", help="write the statistics table (summary + paired) as CSV")
    output_path(out, "--parquet", metavar="FILE", help="write the statistics table as Parquet")
    s.add_argument("--force", action="store_true", help="overwrite an existing output file")
    s.add_argument("--json", action="store_true",
                   help='print {"recordings": [...], "summary": [...], "paired": [...]}')
    s.set_defaults(handler=run_study)


def _write_frame(option: str, path: str, frame, kind: str) -> None:  # noqa: ANN001
    """Write ``frame`` to the command's declared output ``option`` (claimed before it ran)."""
    from kneerig import outputs
    from recordings.catalog import frame_bytes

    with outputs.transaction() as tx:
        outputs.write_file(tx.path(option, path), frame_bytes(frame, kind), option=option, path=path)


def run_batch_identify(args: argparse.Namespace) -> int:
    """Handler of ``kneerig batch identify``."""
    import json

    from reduction.batch import batch_identify
    from reduction.cli import identify_options_from_args

    executor = args.executor or ("dask" if args.scheduler else "processes")
    report = batch_identify(args.inputs, args.out, options=identify_options_from_args(args), executor=executor,
                            workers=args.workers, scheduler=args.scheduler,
                            progress=not args.no_progress, force=args.force)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        for r in report.results:
            print(f"{r['recording']}: {r['status']}" + (f": {r['error']}" if r.get("error") else ""))
        print(f"{report.computed} computed, {report.cached} cached, {report.failed} failed",
              file=sys.stderr)
    return 1 if report.failed else 0


def run_study(args: argparse.Namespace) -> int:
    """Handler of ``kneerig study``."""
    import json

    from reduction.study import parse_by, parse_pair, study_tables

    tables = study_tables(args.directory, by=parse_by(args.by),
                          pair=parse_pair(args.pair) if args.pair is not None else None)
    stats = tables.statistics()
    if args.csv or args.parquet:
        kind = "parquet" if args.parquet else "csv"
        path = args.parquet or args.csv
        _write_frame(f"--{kind}", path, stats, kind)
    if args.json:
        print(json.dumps(tables.to_dict()))
    else:
        print(tables.format())
    return 0
