"""``kneerig import simvitro PATH... --out REC.mcap``: the command line of the simVITRO import
(:func:`recordings.simvitro_import.import_simvitro`, which :func:`kneerig.import_simvitro` calls
too); it prints the import's warnings and its summary. Import-light."""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``kneerig import simvitro``."""
    p = sub.add_parser("import", help="import another lab's sessions into a kneerig recording",
                       description="Import sessions recorded by other systems.")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT", parser_class=type(p))
    fmt.required = True
    s = fmt.add_parser("simvitro", help="simVITRO / Open Knee(s) TDMS trials",
                       description="Trial folders (Data/*_main_processed.tdms + "
                                   "Configuration/Project.sVprj) or TDMS files with --state-cfg "
                                   "become one recording: absolute JCS kinematics, loads, "
                                   "commanded loads, flexion angle, holds, side, provenance.")
    from kneerig.argtypes import input_path, output_path

    input_path(s, "paths", content="simvitro", kind="path", reads=("**/*",), nargs="+",
               metavar="PATH", help="trial folders or .tdms files")
    output_path(s, "--out", required=True, metavar="REC.mcap", help="output recording")
    s.add_argument("--side", choices=("left", "right"), help="knee side (overrides Setup.cfg)")
    input_path(s, "--state-cfg", content="simvitro_state", metavar="FILE",
               help="State.cfg (or Project.sVprj) for TDMS files")
    input_path(s, "--setup-cfg", content="simvitro_setup", metavar="FILE",
               help="Setup.cfg (specimen side)")
    input_path(s, "--convention", content="convention", metavar="FILE",
               help="sign-convention JSON (layout of recordings.simvitro.DEFAULT_CONVENTION)")
    from kneerig.argtypes import bounded_float

    s.add_argument("--shift-ms", type=bounded_float(-10_000.0, 10_000.0, unit="ms"), default=0.0,
                   metavar="MS",
                   help="move the kinematics this much earlier, to undo a lag behind the loads "
                        "(-10000 to 10000 ms; the import estimates the lag of every trial and "
                        "warns above 10 ms)")
    s.add_argument("--force", action="store_true", help="overwrite an existing output")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(handler=run_import_simvitro)


def run_import_simvitro(args: argparse.Namespace) -> int:
    """Handler of ``kneerig import simvitro``: the warnings on stderr, the summary on stdout."""
    from recordings.simvitro_import import import_from_arguments

    summary = import_from_arguments(args)
    for w in summary["warnings"]:
        print(f"kneerig: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"wrote {summary['path']}: {summary['trials']} trial(s), {summary['samples']} samples, "
              f"{summary['holds']} holds, {summary['side']} knee")
        lags = [v for v in summary["lag_ms"].values() if v is not None]
        if lags:
            print(f"  load/motion lag (kinematics behind loads, after --shift-ms {args.shift_ms:g}): "
                  f"{min(lags):.1f} .. {max(lags):.1f} ms over {len(lags)} trial(s)")
    return 0


__all__ = ["register", "run_import_simvitro"]
