"""Command-line registration for the reduction stage (import-light: heavy imports in handlers).

``kneerig identify REC [--method paper|lsq] [--window-s 20 30] [--threshold-mm 0.5]
[--threshold-deg 0.5] [--assume-diagonal-mm 0.5] [--calibration FILE] [--out FILE] [--json]
[--rerun OUT.rrd]``
"""

from __future__ import annotations

import argparse
from typing import Any

from kneerig.argtypes import nonnegative_float as _nonnegative


def register(sub: argparse._SubParsersAction) -> None:
    """Add this stage's subcommands to the kneerig parser."""
    p = sub.add_parser(
        "identify",
        help="identify the knee stiffness from a recording (Loch et al. 1992, or least squares)",
        description="Read a recording, calibrate, segment by load and repeat, measure increments, "
        "and identify K_joint (ACL cut), K_knee = K_joint - K_layer, and validate on the intact series.",
    )
    p.add_argument("recording", metavar="REC", help="the MCAP recording")
    p.add_argument("--method", choices=("paper", "lsq"), default="paper",
                   help="paper: threshold + eq 14 + F U^-1 (default); lsq: SPD least squares with SEs")
    p.add_argument("--window-s", nargs=2, type=_nonnegative, default=[20.0, 30.0], metavar=("START", "END"),
                   help="read window after the load was applied, s (default 20 30)")
    p.add_argument("--baseline-s", type=_nonnegative, default=5.0, metavar="S",
                   help="baseline length just before each load, s (default 5)")
    p.add_argument("--threshold-mm", type=_nonnegative, default=0.5, metavar="MM",
                   help="off-diagonal |u| below this is set to 0 (0 disables; default 0.5)")
    p.add_argument("--threshold-deg", type=_nonnegative, default=0.5, metavar="DEG",
                   help="off-diagonal |theta| below this is set to 0 (0 disables; default 0.5)")
    p.add_argument("--assume-diagonal-mm", type=_nonnegative, default=0.5, metavar="MM",
                   help="a translation diagonal below the resolution is set to this (0: keep; default 0.5)")
    p.add_argument("--assume-diagonal-deg", type=_nonnegative, default=0.5, metavar="DEG",
                   help="a rotation diagonal below the resolution is set to this (0: keep; default 0.5)")
    p.add_argument("--creep-mm-per-s", type=_nonnegative, default=0.01, metavar="R",
                   help="flag read windows creeping faster than this (default 0.01 mm/s)")
    p.add_argument("--creep-deg-per-s", type=_nonnegative, default=0.01, metavar="R",
                   help="flag read windows creeping faster than this (default 0.01 deg/s)")
    p.add_argument("--calibration", metavar="FILE", help="calibration JSON overriding the recording's")
    p.add_argument("--geometry", metavar="FILE",
                   help="JSON with 'acl' and 'cartilage' (reference-file layout) overriding the recording's")
    p.add_argument("--validate-crcs", dest="validate_crcs", action="store_true", default=True,
                   help="check MCAP CRCs while reading (the default; kept for old scripts)")
    p.add_argument("--no-validate-crcs", dest="validate_crcs", action="store_false",
                   help="skip the CRC checks (faster; a flipped bit inside a chunk may go unnoticed)")
    p.add_argument("--out", metavar="FILE", help="write the result JSON (loadable by `kneerig model`)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--rerun", metavar="OUT.rrd",
                   help="also write a rerun recording of the identification (windows, U, K, warnings)")
    p.set_defaults(handler=run_identify)


def run_identify(args: argparse.Namespace) -> int:
    """Handler of ``kneerig identify``."""
    import json
    import os

    from kneerig.errors import OutputExistsError

    from reduction.identify import IdentifyOptions, identify_recording, result_to_dict
    from reduction.report import format_report

    from kneerig.errors import BadInputError

    if args.window_s[1] <= args.window_s[0]:
        raise BadInputError(f"--window-s {args.window_s[0]:g} {args.window_s[1]:g}: the end must be "
                            "after the start")
    for name, path in (("--out", args.out), ("--rerun", args.rerun)):
        if path and os.path.exists(path) and not args.force:
            raise OutputExistsError(f"{name} {path!r} exists; give --force to overwrite")
        if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise BadInputError(f"{name} {path!r}: directory does not exist")
    options = IdentifyOptions(
        method=args.method,
        window_s=(float(args.window_s[0]), float(args.window_s[1])),
        baseline_s=args.baseline_s,
        threshold_mm=args.threshold_mm,
        threshold_deg=args.threshold_deg,
        assume_diagonal_mm=args.assume_diagonal_mm,
        assume_diagonal_deg=args.assume_diagonal_deg,
        creep_mm_per_s=args.creep_mm_per_s,
        creep_deg_per_s=args.creep_deg_per_s,
        calibration_file=args.calibration,
        geometry_file=args.geometry,
        validate_crcs=args.validate_crcs,
    )
    result = identify_recording(args.recording, options=options)
    doc: dict[str, Any] = result_to_dict(result)
    if args.out:
        tmp = f"{args.out}.tmp{os.getpid()}"
        try:
            with open(tmp, "w") as fh:
                json.dump(doc, fh, indent=1)
                fh.write("\n")
            os.replace(tmp, args.out)
        except OSError as error:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise BadInputError(f"--out {args.out!r}: cannot write ({error.strerror or error})") from None
    if args.rerun:
        from reduction.inspect_identify import save_identification

        save_identification(args.rerun, result)
    if args.json:
        print(json.dumps(doc))
    else:
        print(format_report(doc))
    return 0
