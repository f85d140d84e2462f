"""``kneerig calibrate CAL.mcap [--out isl-calibration.json] [--json] [--parameters NAMES]``
(import-light: the fit is imported by the handler)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` to the kneerig parser."""
    from kneerig.argtypes import input_path, output_path

    p = sub.add_parser(
        "calibrate", help="fit the ISL's parameters to a calibration session (weighted least squares)",
        description="Fit the identifiable DH parameters, mounts and potentiometer gains/offsets of "
                    "the ISL to a calibration session (kneerig simulate-calibration): estimates "
                    "with standard errors, the parameters left out as not identifiable and why, "
                    "pose errors at the fitted and the held-out stations (every 5th), and the "
                    "linkage's resolution and accuracy. --out writes the calibration file "
                    "(recordings/CALIBRATION.md) that identify, replay and simulate take as "
                    "--calibration.")
    input_path(p, "session", content="calibration_session", metavar="CAL.mcap",
               help="the calibration session")
    output_path(p, "--out", metavar="FILE", help="write the ISL calibration file")
    p.add_argument("--json", action="store_true", help="print the calibration file's JSON")
    p.add_argument("--parameters", metavar="NAMES",
                   help="comma-separated candidate parameters, in priority order (default: all "
                        "48; e.g. pot1.gain_V_per_rad,link2.a_mm,base.tx_mm)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.set_defaults(handler=run_calibrate)


def run_calibrate(args: argparse.Namespace) -> int:
    import json

    from acquisition.isl_calibration_file import dumps
    from kneerig.errors import BadInputError
    from kneerig.outputs import transaction
    from reduction.isl_calibration import calibrate_session, calibration_document, format_report

    names = None
    if args.parameters is not None:
        names = [x.strip() for x in args.parameters.split(",") if x.strip()]
        if not names:
            raise BadInputError("--parameters names no parameter")
    with transaction(inputs=[("CAL.mcap", args.session)], force=args.force) as tx:
        if args.out:
            tx.path("--out", args.out)
        fit, cs = calibrate_session(args.session, parameters=names)
        doc = calibration_document(fit, cs)
        if args.out:
            tx.write_text("--out", args.out, dumps(doc))
    print(json.dumps(doc) if args.json else format_report(doc))
    return 0
