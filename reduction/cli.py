"""Command-line registration for the reduction stage (import-light: heavy imports in handlers).

``kneerig identify REC [--method paper|lsq] [--window-s 20 30] [--threshold-mm 0.5]
[--threshold-deg 0.5] [--assume-diagonal-mm 0.5] [--calibration FILE] [--out FILE] [--json]
[--rerun OUT.rrd]``
"""

from __future__ import annotations

import argparse
from typing import Any

from acquisition.protocol import MAX_PHASE_S
from kneerig.argtypes import bounded_float, path_text

# ranges of the numeric options: a window or baseline up to a day (a protocol phase's limit),
# thresholds and assumed diagonals up to what an ISL can move (100 mm, 90 deg), creep rates
# up to 1000 per s; outside them a value cannot be meant and is refused in one line
_seconds = bounded_float(0.0, MAX_PHASE_S, unit="s")
_positive_seconds = bounded_float(0.0, MAX_PHASE_S, unit="s", lo_open=True)
_mm = bounded_float(0.0, 100.0, unit="mm")
_deg = bounded_float(0.0, 90.0, unit="deg")
_rate = bounded_float(0.0, 1000.0, lo_open=True)


def register(sub: argparse._SubParsersAction) -> None:
    """Add this stage's subcommands to the kneerig parser."""
    p = sub.add_parser(
        "identify",
        help="identify the knee stiffness from a recording (Loch et al. 1992, or least squares)",
        description="Read a recording, calibrate, segment by load and repeat, measure increments, "
        "and identify K_joint (ACL cut), K_knee = K_joint - K_layer, and validate on the intact series.",
    )
    p.add_argument("recording", type=path_text, metavar="REC", help="the MCAP recording")
    add_identify_options(p)
    p.add_argument("--out", type=path_text, metavar="FILE", help="write the result JSON (loadable by `kneerig model`)")
    p.add_argument("--force", action="store_true", help="overwrite existing --out and --rerun files")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--rerun", type=path_text, metavar="OUT.rrd",
                   help="also write a rerun recording of the identification (windows, U, K, warnings)")
    p.set_defaults(handler=run_identify)


def add_identify_options(p: argparse.ArgumentParser) -> None:
    """The identification options (shared by ``identify`` and ``batch identify``)."""
    p.add_argument("--method", choices=("paper", "lsq"), default="paper",
                   help="paper: threshold + eq 14 + F U^-1 (default); lsq: SPD least squares with SEs")
    p.add_argument("--window-s", nargs=2, type=_seconds, default=[20.0, 30.0], metavar=("START", "END"),
                   help="read window after the load was applied, s (default 20 30); it must end before "
                   "the load is removed")
    p.add_argument("--baseline-s", type=_positive_seconds, default=5.0, metavar="S",
                   help="baseline length just before each load, s (default 5); it must hold no other "
                   "load's application or removal")
    p.add_argument("--threshold-mm", type=_mm, default=0.5, metavar="MM",
                   help="off-diagonal |u| below this is set to 0 (0 disables; default 0.5)")
    p.add_argument("--threshold-deg", type=_deg, default=0.5, metavar="DEG",
                   help="off-diagonal |theta| below this is set to 0 (0 disables; default 0.5)")
    p.add_argument("--assume-diagonal-mm", type=_mm, default=0.5, metavar="MM",
                   help="a translation diagonal below the resolution is set to this (0: keep; default 0.5)")
    p.add_argument("--assume-diagonal-deg", type=_deg, default=0.5, metavar="DEG",
                   help="a rotation diagonal below the resolution is set to this (0: keep; default 0.5)")
    p.add_argument("--creep-mm-per-s", type=_rate, default=0.01, metavar="R",
                   help="a read window is still creeping when its slope exceeds this and its drift exceeds "
                   "the repeat scatter and the noise (default 0.01 mm/s)")
    p.add_argument("--creep-deg-per-s", type=_rate, default=0.01, metavar="R",
                   help="a read window is still creeping when its slope exceeds this and its drift exceeds "
                   "the repeat scatter and the noise (default 0.01 deg/s)")
    p.add_argument("--calibration", type=path_text, metavar="FILE", help="calibration JSON overriding the recording's")
    p.add_argument("--geometry", type=path_text, metavar="FILE",
                   help="JSON with 'acl' and 'cartilage' (reference-file layout) overriding the recording's")
    p.add_argument("--validate-crcs", dest="validate_crcs", action="store_true", default=True,
                   help="check MCAP CRCs while reading (the default; kept for old scripts)")
    p.add_argument("--no-validate-crcs", dest="validate_crcs", action="store_false",
                   help="skip the CRC checks (faster; a flipped bit inside a chunk may go unnoticed)")


def identify_options(args: argparse.Namespace) -> Any:
    """The :class:`~reduction.identify.IdentifyOptions` of parsed :func:`add_identify_options`."""
    from kneerig.errors import BadInputError
    from reduction.identify import IdentifyOptions

    if args.window_s[1] <= args.window_s[0]:
        raise BadInputError(f"--window-s {args.window_s[0]:g} {args.window_s[1]:g}: the end must be "
                            "after the start")
    return IdentifyOptions(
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


def run_identify(args: argparse.Namespace) -> int:
    """Handler of ``kneerig identify``."""
    import json

    from reduction.laxity_cli import identify_imported

    if (code := identify_imported(args)) is not None:  # an imported simVITRO recording: laxity
        return code

    from kneerig.outputs import OutputTransaction
    from reduction.identify import identify_recording, result_to_dict
    from reduction.report import format_report

    options = identify_options(args)
    # every output is checked and locked before the work and moved into place only when all
    # of them were written (kneerig.outputs): a failing --rerun leaves an existing --out intact
    with OutputTransaction(inputs=[("REC", args.recording), ("--calibration", args.calibration),
                                   ("--geometry", args.geometry)], force=args.force) as tx:
        if args.out:
            tx.path("--out", args.out)
        rerun_tmp = tx.path("--rerun", args.rerun) if args.rerun else None
        result = identify_recording(args.recording, options=options)
        doc: dict[str, Any] = result_to_dict(result)
        if args.out:
            tx.write_text("--out", args.out, json.dumps(doc, indent=1) + "\n")
        if rerun_tmp is not None:
            from reduction.inspect_identify import save_identification

            save_identification(rerun_tmp, result)
    if args.json:
        print(json.dumps(doc))
    else:
        print(format_report(doc))
    return 0
