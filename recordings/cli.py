"""Command-line registration of the commands that make and describe recordings (import-light).

``kneerig simulate --out PATH ...`` (the acquisition stage's run engine writing through
:class:`recordings.writer.RecordingWriter`) and ``kneerig info PATH [--json]``.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    """Add this stage's subcommands to the kneerig parser."""
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from kneerig.argtypes import example, input_path, output_path
    from kneerig.options import add_options
    p = sub.add_parser("simulate", help="simulate the paper's experiment and write an MCAP recording",
                       description="Simulate a cadaveric knee test (ISL + six-axis load cell) and "
                                   "write the raw voltages to an MCAP recording.")
    output_path(p, "--out", required=True, metavar="PATH",
                help="output .mcap file. A new path is written in place (a crash leaves a "
                        "readable partial recording there); with --force over an existing "
                        "recording the session is recorded into PATH.partial.mcap (X.mcap -> "
                        "X.partial.mcap) and replaces PATH only when it completed: after a crash "
                        "or Ctrl-C the old recording is kept and the new one is left beside it")
    input_path(p, "--specimen", content="specimen", metavar="FILE",
               help="specimen JSON (keys K_knee_rad, acl, cartilage); default: the paper's knee")
    add_options(p, SimulationOptions, ("seed", "rate_hz", "noise"))
    # the protocol's timing and repeats: flags, bounds, defaults and help from ProtocolPlan's fields
    add_options(p, ProtocolPlan, ("hold_s", "baseline_s", "recovery_s", "settle_s", "repeats"))
    p.add_argument("--series", default="intact,acl_cut", help="series to run (default intact,acl_cut)")
    p.add_argument("--loads", default="0,1,2,3,4,5", metavar="I,J,..",
                   help="load indices to apply, in order (0..5 = fx fy fz mx my mz; default all)")
    p.add_argument("--magnitudes-intact", metavar="6 VALUES", help="comma-separated N, N mm (default: paper)")
    p.add_argument("--magnitudes-acl-cut", metavar="6 VALUES", help="comma-separated N, N mm (default: paper)")
    add_options(p, SimulationOptions, ("nonlinearity", "block_s", "isl_seed"))
    input_path(p, "--calibration", content="isl_calibration", metavar="FILE",
               help="an ISL calibration file (kneerig calibrate) written into the recording's "
                    "calibration record, as a lab would; refused for another linkage")
    p.add_argument("--realtime", action="store_true", help="pace the writing in wall-clock time")
    add_options(p, SimulationOptions, ("speed",))
    p.add_argument("--start", metavar="ISO8601",
                   help="session start time (default: a fixed date, or the clock with --realtime)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing output when the session completed")
    p.set_defaults(handler=run_simulate)
    example(p, "--rate", "20", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1",
            "--recovery-s", "0.5", "--repeats", "1", "--loads", "0", "--series", "intact")

    q = sub.add_parser("info", help="describe a recording (complete or cut off)",
                       description="Session metadata, channels, duration, events, completeness.")
    input_path(q, "path", content="recording", metavar="PATH")
    q.add_argument("--json", action="store_true", help="machine-readable output")
    q.add_argument("--validate-crcs", dest="validate_crcs", action="store_true", default=True,
                   help="check chunk and data CRCs (the default; kept for old scripts)")
    q.add_argument("--no-validate-crcs", dest="validate_crcs", action="store_false",
                   help="skip the CRC checks (faster; damage inside a chunk may go unnoticed)")
    q.set_defaults(handler=run_info)


def run_simulate(args: argparse.Namespace) -> int:
    """Handler of ``kneerig simulate`` (:func:`recordings.session.record_from_arguments`): a
    progress bar on a terminal, then one line on stderr for what was written or how it was
    stopped."""
    from recordings.session import record_from_arguments

    bars: list[Any] = []

    def progress(total: int) -> Any:
        if not sys.stderr.isatty():
            return None
        from tqdm import tqdm

        bars.append(tqdm(total=total, unit="sample", unit_scale=True, desc="simulate",
                         file=sys.stderr))
        return bars[-1].update

    try:
        done = record_from_arguments(args, progress=progress,
                                     wrap_sink=getattr(args, "wrap_sink", None))  # --live's tee
    finally:
        for bar in bars:
            bar.close()
    if done.status == "aborted":
        print(f"kneerig: {done.stopped_text()}", file=sys.stderr)
        return done.exit_code
    # one line on success: what was written (stdout stays free for pipelines)
    size_mb = os.path.getsize(done.out) / 1e6
    print(f"wrote {done.out}: {done.duration_s:.1f} s, {size_mb:.1f} MB, "
          f"{done.n_samples} samples per stream, {done.n_events} events", file=sys.stderr)
    return 0


def run_info(args: argparse.Namespace) -> int:
    import json

    from kneerig.conventions import NS_PER_S
    from recordings import recording_format as rf
    from recordings.info import recording_info

    info = recording_info(args.path, validate_crcs=args.validate_crcs)
    out, rep, session = info.doc, info.report, info.session
    status, duration, counts = out["status"], out["duration_s"], out["events"]
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    label = {"complete": "COMPLETE", "cut_off": "INCOMPLETE (cut off)",
             "damaged": "INCOMPLETE (damaged)"}[status]
    print(f"{args.path}: {label}")
    if not rep.complete:
        why = rep.problem or ("no session_end event" if rep.session_end is None else "no summary")
        print(f"  {'damaged' if status == 'damaged' else 'cut off'}: {why}; readable: "
              f"{rep.readable_bytes} of {rep.file_bytes} bytes, "
              f"{sum(c.samples for c in rep.topics.values()) // max(len(rep.topics), 1)} samples per topic, "
              f"{rep.n_events} events")
        start = rf.session_start_ns(session)
        for d in rep.damage:
            rng = ""
            if d.t_start_ns is not None and isinstance(start, int):
                rng = f" t={(d.t_start_ns - start) / NS_PER_S:.3f}..{(d.t_end_ns - start) / NS_PER_S:.3f} s"
            print(f"  {'LOST' if d.data else 'skipped'} {d.kind} bytes {d.offset}..{d.end}{rng}: {d.detail}")
    for key in ("specimen_id", "knee_side", "flexion_deg", "operator", "date", "software_version",
                "sample_rate_Hz", "block_samples"):
        if key in session:
            print(f"  {key}: {session[key]}")
    print(f"  duration: {duration:.3f} s")
    for t, c in out["channels"].items():
        print(f"  {t} [{c['device']}]: {c['blocks']} blocks, {c['samples']} samples"
              + (f", {c['gaps']} gaps" if c["gaps"] else "")
              + (f"; {', '.join(f'{n} ({u})' for n, u in zip(c['channel_names'], c['units']))}"
                 if c["channel_names"] else ""))
    print("  events: " + ", ".join(f"{k} x{v}" for k, v in counts.items()))
    if rep.session_end is not None:
        print(f"  session_end: {rep.session_end.status} ({rep.session_end.reason})")
    return 0
