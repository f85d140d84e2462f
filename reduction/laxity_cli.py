"""``kneerig laxity REC [--json] [--csv FILE]`` on a recording written by ``kneerig import simvitro``:
the command line of :func:`reduction.laxity_recording.laxity_recording`."""

from __future__ import annotations

import argparse
import sys

from reduction.laxity_recording import format_laxity_report, laxity_recording


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``kneerig laxity``."""
    p = sub.add_parser("laxity", help="laxity curves and tangent stiffness per flexion angle "
                                      "(imported simVITRO recordings)",
                       description="End-of-hold load-displacement points of every hold and the "
                                   "tangent stiffness of the loaded degrees of freedom at each "
                                   "flexion angle (SPD least squares, standard errors).")
    from kneerig.argtypes import input_path, output_path

    input_path(p, "recording", content="imported", metavar="REC",
               help="a recording from `kneerig import simvitro`")
    from kneerig.options import add_options
    from reduction.options import LaxityOptions

    add_options(p, LaxityOptions)
    p.add_argument("--json", action="store_true", help="print one JSON object (N, mm, rad)")
    output_path(p, "--csv", metavar="FILE", help="write the hold table (one row per hold)")
    output_path(p, "--levels-csv", metavar="FILE",
                help="write the levels table (per angle, loaded DOF and load level: the mean "
                     "displacements from the neutral holds, N, N mm, mm, rad; total laxity)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --csv file")
    p.set_defaults(handler=run_laxity)


def run_laxity(args: argparse.Namespace) -> int:
    import json
    import math

    from kneerig.errors import BadInputError
    from kneerig.outputs import transaction

    if not (math.isfinite(args.max_moment_Nm) and args.max_moment_Nm > 0):  # named in N m, as given
        raise BadInputError(f"--max-moment-Nm must be finite and > 0, got {args.max_moment_Nm:g}")
    with transaction(inputs=[("REC", args.recording)], force=args.force) as tx:
        csv_tmp = tx.path("--csv", args.csv) if args.csv is not None else None
        levels_csv = getattr(args, "levels_csv", None)
        if levels_csv is not None:
            tx.path("--levels-csv", levels_csv)
        result = laxity_recording(args.recording, max_force_N=args.max_force_N,
                                  max_moment_Nmm=args.max_moment_Nm * 1000.0,
                                  flexion_tolerance_deg=args.flexion_tolerance_deg)
        if csv_tmp is not None:
            tx.write_text("--csv", args.csv, result.table.to_csv(index=False))
        if levels_csv is not None:
            tx.write_text("--levels-csv", levels_csv, result.levels_frame().to_csv(index=False))
    if args.json:
        print(json.dumps(result.to_dict(), indent=1))
    else:
        print(format_laxity_report(result))
    for w in result.warnings:
        print(f"kneerig: warning: {w}", file=sys.stderr)
    return 0


__all__ = ["register", "run_laxity"]
