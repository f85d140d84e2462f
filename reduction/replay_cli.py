"""``kneerig replay REC [--save OUT.rrd | --spawn | --serve] [--exaggerate X]`` (import-light)."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``replay`` to the kneerig parser."""
    from kneerig.viz import add_output_options

    p = sub.add_parser(
        "replay", help="replay a recording in rerun (volts, q, wrench, events, the rig in 3D)",
        description="Replay a recording into rerun: the 12 raw voltages, calibrated q (mm, deg) "
                    "and the wrench at the tibial origin on the recording's timeline (s from the "
                    "session start), protocol events as a log and plot markers, and the rig in 3D.")
    p.add_argument("recording", metavar="REC", help="the MCAP recording")
    add_output_options(p)
    p.add_argument("--exaggerate", type=float, default=20.0, metavar="X",
                   help="exaggeration of the drawn tibial motion (default 20)")
    p.add_argument("--scene-rate-hz", type=float, default=20.0, metavar="HZ",
                   help="rate of the 3D scene (time series keep every sample; default 20)")
    p.add_argument("--baseline-s", type=float, default=5.0, metavar="S",
                   help="baseline before a series' first load that defines its equilibrium "
                        "(default 5, as identify)")
    p.add_argument("--calibration", metavar="FILE", help="calibration JSON overriding the recording's")
    p.set_defaults(handler=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    """Handler of ``kneerig replay``."""
    from kneerig.viz import target_from_args
    from reduction.replay import replay_recording

    target = target_from_args(args)
    summary = replay_recording(args.recording, target, exaggerate=args.exaggerate,
                               scene_rate_Hz=args.scene_rate_hz, baseline_s=args.baseline_s,
                               calibration_file=args.calibration)
    where = args.save if args.save else target.mode
    print(f"replayed {summary.n_samples} samples ({summary.duration_s:.1f} s), {summary.n_events} "
          f"events, {summary.scene_frames} 3D frames -> {where}", file=sys.stderr)
    for note in summary.notes:
        print(f"note: {note}", file=sys.stderr)
    return 0
