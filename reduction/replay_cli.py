"""``kneerig replay REC [--save OUT.rrd | --spawn | --serve] [--series-rate-hz HZ | --full-rate]``
``[--exaggerate X] [--force]`` (import-light)."""

from __future__ import annotations

import argparse
import sys

from kneerig.argtypes import input_path
from kneerig.options import add_options
from reduction.options import MAX_EXAGGERATION, ReplayOptions  # noqa: F401  (bounds and defaults)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``replay`` to the kneerig parser."""
    from kneerig.viz import add_output_options

    p = sub.add_parser(
        "replay", help="replay a recording in rerun (volts, q, wrench, events, the rig in 3D)",
        description="Replay a recording into rerun: the 12 raw voltages, calibrated q (mm, deg) "
                    "and the wrench at the tibial origin on the recording's timeline (s from the "
                    "session start), protocol events as a log and plot markers, and the rig in 3D. "
                    "By default these 24 time series are decimated for display: each logged row is "
                    "the mean over a 1/HZ s bin of the session timeline (default 100 Hz, i.e. 10 ms "
                    "= 10 samples at 1 kHz) of the 12 raw voltages, at the mean time of its samples, "
                    "and q and the wrench are computed from those bin-mean voltages: that equals the "
                    "bin mean of q and of the wrench exactly for constant signals and differs only at "
                    "second order in the within-bin variation otherwise (on a simulated 1-hour 1 kHz "
                    "recording at 100 Hz: <= 0.001 mm, 1e-4 deg, 0.001 N, 0.02 N mm). Events, "
                    "event markers and the active load are never decimated; the 3D scene is drawn "
                    "from every n-th logged row. --full-rate logs every sample (for a 1-hour 1 kHz "
                    "recording about 3x the time and 7x the .rrd size). The .rrd's event log states "
                    "the decimation used.")
    input_path(p, "recording", content="recording", metavar="REC", help="the MCAP recording")
    add_output_options(p)
    add_options(p, ReplayOptions, ("exaggerate",))
    rate = p.add_mutually_exclusive_group()
    add_options(rate, ReplayOptions, ("series_rate_hz",))
    rate.add_argument("--full-rate", action="store_true",
                      help="log every sample of the volts, q and wrench series (no bin means)")
    add_options(p, ReplayOptions, ("scene_rate_hz", "baseline_s"))
    input_path(p, "--calibration", content="isl_calibration", metavar="FILE",
               help="calibration JSON overriding the recording's: a whole calibration document, "
                   "or an ISL calibration file of kneerig calibrate (replaces the ISL part; "
                   "refused for another linkage)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --save file")
    p.set_defaults(handler=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    """Handler of ``kneerig replay``."""
    from kneerig.viz import target_from_args
    from reduction.replay import replay_recording

    from kneerig.outputs import transaction
    from kneerig.viz import Target

    target = target_from_args(args)
    with transaction(inputs=[("REC", args.recording), ("--calibration", args.calibration)],
                     force=args.force) as tx:
        if target.mode == "save":  # staged: moved onto --save only when the replay finished
            target = Target("save", path=tx.path("--save", args.save))
        summary = replay_recording(args.recording, target, exaggerate=args.exaggerate,
                                   scene_rate_Hz=args.scene_rate_hz, baseline_s=args.baseline_s,
                                   calibration_file=args.calibration,
                                   series_rate_Hz=None if args.full_rate else args.series_rate_hz)
    where = args.save if args.save else target.mode
    print(f"replayed {summary.n_samples} samples ({summary.duration_s:.1f} s) as {summary.n_rows} "
          f"rows, {summary.n_events} events, {summary.scene_frames} 3D frames -> {where}",
          file=sys.stderr)
    if summary.decimation:
        print(f"note: {summary.decimation}", file=sys.stderr)
    for note in summary.notes:
        print(f"note: {note}", file=sys.stderr)
    return 0
