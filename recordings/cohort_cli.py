"""``kneerig simulate-cohort --n N --out DIR --seed S [--rate HZ] [--block-s S]`` (import-light registration).

The cohort is one output (:mod:`recordings.cohort`): ``DIR/seedS_specimen_NNN.mcap``, moved into
place together when every recording is complete.
"""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``simulate-cohort`` to the kneerig parser."""
    p = sub.add_parser("simulate-cohort", help="simulate N specimens around the paper's knee",
                       description="Draw N specimens around the paper's knee (K_knee = D K D, D = "
                                   "diag(exp(0.1 z)) per dof; ACL and cartilage stiffness log-normal, "
                                   "log-SD 0.15) and write one recording each, DIR/seedS_specimen_NNN.mcap (all or none).")
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from kneerig.argtypes import bounded_int, example, output_path
    from kneerig.options import add_options

    p.add_argument("--n", type=bounded_int(1, 10_000), required=True, metavar="N",
                   help="number of specimens (1 to 10000)")
    output_path(p, "--out", kind="directory", required=True, metavar="DIR",
                help="output directory (created if missing)")
    # the cohort seed and the per-recording options: simulate's own definitions (one default each)
    add_options(p, SimulationOptions, ("seed", "rate_hz", "noise", "block_s"))
    add_options(p, ProtocolPlan, ("settle_s",))
    p.add_argument("--force", action="store_true", help="replace existing specimen files")
    p.set_defaults(handler=run_simulate_cohort)
    example(p, "--n", "2", "--rate", "20", "--settle-s", "1")


def run_simulate_cohort(args: argparse.Namespace) -> int:
    """Handler of ``kneerig simulate-cohort`` (:func:`recordings.cohort.simulate_cohort`)."""
    from recordings.cohort import CohortStopped, simulate_cohort

    def progress(i: int, n: int, path: str) -> None:
        if sys.stderr.isatty():
            print(f"simulate-cohort: {i}/{n} {path}", file=sys.stderr)

    try:
        paths = simulate_cohort(args.out, n=args.n, seed=args.seed, rate_hz=args.rate_hz,
                                noise=args.noise, block_s=args.block_s, settle_s=args.settle_s,
                                force=args.force, progress=progress)
    except CohortStopped as stop:
        print(f"kneerig: {stop}", file=sys.stderr)
        return stop.code
    print(f"wrote {len(paths)} recording(s) to {args.out}", file=sys.stderr)
    return 0
