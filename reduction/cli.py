"""Command-line registration for the reduction stage (import-light: heavy imports in handlers).

``kneerig identify REC [--method paper|lsq] [--window-s 20 30] [--threshold-mm 0.5]
[--threshold-deg 0.5] [--assume-diagonal-mm 0.5] [--calibration FILE] [--out FILE] [--json]
[--rerun OUT.rrd]``
"""

from __future__ import annotations

import argparse
from typing import Any

from kneerig.argtypes import input_path, output_path
from kneerig.options import add_options, options_from_args
from reduction.options import IdentifyOptions


def add_identify_options(parser: argparse.ArgumentParser) -> None:
    """Add the options that make an :class:`~reduction.options.IdentifyOptions` to ``parser``.

    The numeric options and ``--method`` come from the dataclass's fields (flag, bounds, default,
    help); then ``--calibration``, ``--geometry`` and ``--[no-]validate-crcs``. Read them back with
    :func:`identify_options_from_args`. Reused by every command that identifies (e.g. a batch).
    """
    add_options(parser, IdentifyOptions)
    input_path(parser, "--calibration", content="isl_calibration", metavar="FILE",
               help="calibration JSON overriding the recording's: a whole calibration document, "
                        "or an ISL calibration file of kneerig calibrate (replaces the ISL part; "
                        "refused for another linkage)")
    input_path(parser, "--geometry", content="geometry", metavar="FILE",
               help="JSON with 'acl' and 'cartilage' (reference-file layout) overriding the "
                    "recording's")
    parser.add_argument("--validate-crcs", dest="validate_crcs", action="store_true", default=True,
                        help="check MCAP CRCs while reading (the default; kept for old scripts)")
    parser.add_argument("--no-validate-crcs", dest="validate_crcs", action="store_false",
                        help="skip the CRC checks (faster; a flipped bit inside a chunk may go unnoticed)")


def identify_options_from_args(args: argparse.Namespace) -> IdentifyOptions:
    """The :class:`~reduction.options.IdentifyOptions` of options added by :func:`add_identify_options`."""
    from kneerig.errors import BadInputError

    if args.window_s[1] <= args.window_s[0]:
        raise BadInputError(f"--window-s {args.window_s[0]:g} {args.window_s[1]:g}: the end must be "
                            "after the start")
    return options_from_args(IdentifyOptions, args, calibration_file=args.calibration,
                             geometry_file=args.geometry, validate_crcs=args.validate_crcs)


FIELD_FLAGS = {"calibration_file": "--calibration", "geometry_file": "--geometry"}
"""The flags of the :class:`IdentifyOptions` fields whose flag is not the field's name."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add this stage's subcommands to the kneerig parser."""
    p = sub.add_parser(
        "identify",
        help="identify the knee stiffness from a recording (Loch et al. 1992, or least squares)",
        description="Read a recording, calibrate, segment by load and repeat, measure increments, "
        "and identify K_joint (ACL cut), K_knee = K_joint - K_layer, and validate on the intact series.",
    )
    input_path(p, "recording", content="recording", metavar="REC", help="the MCAP recording")
    add_identify_options(p)
    output_path(p, "--out", metavar="FILE", help="write the result JSON (loadable by `kneerig model`)")
    p.add_argument("--force", action="store_true", help="overwrite existing --out and --rerun files")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    output_path(p, "--rerun", metavar="OUT.rrd",
                help="also write a rerun recording of the identification (windows, U, K, warnings)")
    p.set_defaults(handler=run_identify)


def run_identify(args: argparse.Namespace) -> int:
    """Handler of ``kneerig identify``: :func:`reduction.entry.identify_any`, printed and written."""
    import json
    import sys

    from kneerig.errors import BadInputError
    from kneerig.outputs import transaction
    from reduction.entry import identify_any

    options = identify_options_from_args(args)
    # every output is checked and locked before the work and moved into place only when all
    # of them were written (kneerig.outputs): a failing --rerun leaves an existing --out intact
    with transaction(inputs=[("REC", args.recording), ("--calibration", args.calibration),
                             ("--geometry", args.geometry)], force=args.force) as tx:
        if args.out:
            tx.path("--out", args.out)
        rerun_tmp = tx.path("--rerun", args.rerun) if args.rerun else None
        reduction = identify_any(args.recording, options=options)
        if rerun_tmp is not None and reduction.kind != "stiffness":
            raise BadInputError("--rerun does not apply to an imported simVITRO recording (its joint "
                                "coordinates are not volts); use `kneerig laxity` / `kneerig replay`")
        doc: dict[str, Any] = reduction.document
        if args.out:
            tx.write_text("--out", args.out, json.dumps(doc, indent=1) + "\n")
        if rerun_tmp is not None:
            from reduction.inspect_identify import save_identification

            save_identification(rerun_tmp, reduction.identification)
    if reduction.note:
        print(f"kneerig: note: {reduction.note}", file=sys.stderr)
    if reduction.ignored:
        flags = ", ".join(FIELD_FLAGS.get(name, "--" + name.replace("_", "-")) for name in reduction.ignored)
        print(f"kneerig: warning: {flags} ignored: they set the volts reduction, not the laxity one "
              "(see `kneerig laxity --help`)", file=sys.stderr)
    if reduction.kind == "laxity":
        from reduction.laxity_recording import format_laxity_report

        print(json.dumps(doc) if args.json else format_laxity_report(reduction.laxity))
        for w in doc["warnings"]:
            print(f"kneerig: warning: {w}", file=sys.stderr)
        return 0
    from reduction.report import format_report

    print(json.dumps(doc) if args.json else format_report(doc))
    return 0
