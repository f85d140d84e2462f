"""``kneerig report RESULT.json|REC --out report.html [--method paper|lsq] [--force]`` (import-light:
numpy, matplotlib and the reduction are imported inside the handler)."""

from __future__ import annotations

import argparse
import sys

from kneerig.argtypes import input_path, output_path


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``report`` to the kneerig parser."""
    p = sub.add_parser(
        "report", help="write one self-contained HTML report of an identification or laxity",
        description="Write one self-contained HTML page (figures inline as SVG, nothing fetched "
                    "from a network): for an identification (an `identify --out` result, or a "
                    "recording identified here) the summary with the recording's SHA-256, K_knee "
                    "with SEs and 95% intervals (lsq), U and F, the validation and warnings, each "
                    "load's holds with their read windows and creep, U and K as heat maps, and the "
                    "model's Table 1 predictions (with their spread when the result has a "
                    "covariance); for an imported simVITRO recording the laxity per flexion angle "
                    "(stiffness, levels, load-displacement curves).")
    input_path(p, "source", content="result", metavar="RESULT.json|REC",
               help="an identify --out result, a kneerig recording or an imported simVITRO "
                    "recording")
    output_path(p, "--out", metavar="report.html", required=True, help="the HTML file to write")
    p.add_argument("--method", choices=("paper", "lsq"), default=None,
                   help="for a kneerig recording: the identification method (default: paper)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.set_defaults(handler=run_report)


def run_report(args: argparse.Namespace) -> int:
    """Handler of ``kneerig report``: the page is built, then written through the output layer."""
    from kneerig.outputs import transaction
    from knee_model.report import report_html

    with transaction(inputs=[("RESULT.json|REC", args.source)], force=args.force) as tx:
        page = report_html(args.source, method=args.method)
        tx.write_text("--out", args.out, page)
    print(f"wrote {args.out} ({len(page.encode('utf-8')) // 1024} KiB)", file=sys.stderr)
    return 0


__all__ = ["register", "run_report"]
