"""Command-line registration of ``kneerig recover`` and ``kneerig check`` (import-light).

Heavy imports (mcap, numpy) happen inside the handlers.
"""

from __future__ import annotations

import argparse

RECOVER_EPILOG = """exit codes (those of `mcap recover`):
  0  nothing in the input was lost (a file cut off at a record boundary still exits 0;
     the output then says the session was cut off)
  3  something was lost: the output lists the time ranges and per-topic block/sample counts
  1  nothing could be read (no output written)
  2  bad options or paths (missing input, --out exists without --force, --out is the input)"""

CHECK_EPILOG = """exit codes:
  0  no finding of severity error (warnings may be printed)
  1  at least one finding of severity error (CRC mismatch, damage, truncation, sequence gap,
     non-monotonic time, saturation, NaN/Inf, missing session/calibration record, cut off)
  2  the input is not an MCAP file at all (or cannot be opened), a valid MCAP file that is
     not a kneerig recording (no session metadata, none of kneerig's topics), or a bad option"""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``recover`` and ``check`` to the kneerig parser."""
    from kneerig.argtypes import input_path, output_path

    p = sub.add_parser(
        "recover", help="rewrite everything readable of a damaged or cut-off recording",
        description="Rewrite every readable record of a damaged or cut-off MCAP recording "
                    "(metadata, schemas, channels, every message of every intact chunk) into a "
                    "complete, indexed MCAP file, written atomically. A missing session_end event "
                    "is reported, never invented.",
        epilog=RECOVER_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    input_path(p, "path", content="recording", metavar="DAMAGED",
               help="the damaged recording (never modified)")
    output_path(p, "--out", required=True, metavar="FIXED", help="the recovered .mcap file")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--json", action="store_true", help="print the account as one JSON object")
    p.set_defaults(handler=run_recover)

    q = sub.add_parser(
        "check", help="check a recording: CRCs, gaps, time order, saturation, NaN, missing records",
        description="Read a recording with CRC validation on and list every finding, one line "
                    "each with its time range (s from the session start) and severity.",
        epilog=CHECK_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    input_path(q, "path", content="recording", metavar="REC", help="the recording")
    q.add_argument("--json", action="store_true",
                   help='print {"file", "complete", "findings": [{"kind", "severity", "topic", '
                        '"t_start_s", "t_end_s", "detail"}]}')
    q.set_defaults(handler=run_check)


def run_recover(args: argparse.Namespace) -> int:
    """Handler of ``kneerig recover``: 0 nothing lost, 3 something lost (1 via an error)."""
    import json

    from recordings.recover import recover_file

    result = recover_file(args.path, args.out, force=args.force)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print("\n".join(result.lines()))
    return result.exit_code


def run_check(args: argparse.Namespace) -> int:
    """Handler of ``kneerig check``: 0 clean (no errors), 1 errors found."""
    import json

    from recordings.check import check_recording

    report = check_recording(args.path)
    if report.status == "not_kneerig":  # one line on stderr and exit 2, as info and identify
        from kneerig.errors import RecordingError

        raise RecordingError(report.lines()[0])
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print("\n".join(report.lines()))
    return report.exit_code
