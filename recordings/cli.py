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


def _floats(text: str | None, what: str) -> tuple[float, ...] | None:
    from kneerig.errors import BadInputError

    if text is None:
        return None
    import math

    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise BadInputError(f"{what} must be comma-separated numbers, got {text[:80]!r}") from None
    if len(values) != 6 or not all(math.isfinite(v) and v > 0 for v in values):
        raise BadInputError(f"{what} must be 6 finite positive numbers (N, N mm: fx fy fz mx my mz), "
                            f"got {text[:80]!r}")
    return values


def check_simulate_bounds(opts: Any, out_path: str) -> None:
    """Sizes derived from simulate's options, checked before any work (one line, exit 2):
    rate, phases, block length, loads against memory, projected size against free disk space."""
    from acquisition.simulate import check_bounds, check_disk_space

    check_bounds(opts)
    check_disk_space(opts, out_path)


def run_simulate(args: argparse.Namespace) -> int:
    import signal

    from acquisition.engine import RunEngine
    from acquisition.protocol import ProtocolPlan, generate_plan
    from acquisition.options import SimulationOptions
    from acquisition.simulate import prepare_simulation
    from kneerig.options import options_from_args
    from acquisition.specimen import SpecimenProperties
    from recordings.writer import RecordingWriter, rig_channels
    from kneerig.errors import BadInputError

    from kneerig.outputs import begin, partial_path

    # --- everything that can be wrong with the input is checked before the file exists ---
    tx = begin(inputs=[("--specimen", args.specimen), ("--calibration", args.calibration)],
               force=args.force)
    from kneerig.outputs import current

    own = tx is not current()  # the API's own transaction: closed here if the checks refuse
    try:
        tx.check("--out", args.out)  # not the specimen, not a device, FIFO or link
        specimen = SpecimenProperties.from_file(args.specimen) if args.specimen else None
        series = tuple(s.strip() for s in args.series.split(",") if s.strip())
        try:
            loads = tuple(int(x) for x in args.loads.split(","))
        except ValueError:
            raise BadInputError(f"--loads must be comma-separated indices 0..5, got {args.loads!r}") from None
        if not loads or len(set(loads)) != len(loads) or any(not 0 <= i <= 5 for i in loads):
            raise BadInputError(f"--loads must be distinct indices 0..5, got {args.loads!r}")
        plan_kw: dict[str, Any] = {}
        mags = ProtocolPlan().magnitudes
        for key, text in (("intact", args.magnitudes_intact), ("acl_cut", args.magnitudes_acl_cut)):
            values = _floats(text, f"--magnitudes-{key.replace('_', '-')}")
            if values is not None:
                mags[key] = values
        plan = ProtocolPlan(series=series, magnitudes=mags, load_order=loads, repeats=args.repeats,
                            settle_s=args.settle_s, baseline_s=args.baseline_s, hold_s=args.hold_s,
                            recovery_s=args.recovery_s, **plan_kw)
        isl_calibration = None
        if args.calibration:
            from acquisition.isl_calibration_file import load_isl_calibration_file

            isl_calibration = load_isl_calibration_file(args.calibration)
        opts = options_from_args(SimulationOptions, args, realtime=args.realtime, plan=plan,
                                 specimen=specimen, isl_calibration=isl_calibration,
                                 start=getattr(args, "start", None))
        check_simulate_bounds(opts, args.out)
        from acquisition.simulate import option_warnings

        for line in option_warnings(opts):
            print(f"kneerig: warning: {line}", file=sys.stderr)
        if opts.speed != 1.0 and not opts.realtime:
            raise BadInputError(f"--speed {opts.speed:g} paces a --realtime session; without "
                                "--realtime the session is written as fast as it is computed")
        prep = prepare_simulation(opts)
        rig = prep.rig
    except BaseException:
        if own:
            tx.close()
        raise

    # lock --out; over an existing recording, record beside it (kneerig.outputs.partial_path)
    write_path = args.out
    try:
        if tx.claim("--out", args.out):
            write_path = partial_path(args.out)
            tx.claim("--out (new recording)", write_path, new_only=True)
    except BaseException:
        tx.close()
        raise
    writer = RecordingWriter(
        write_path,
        channels=rig_channels(rig),
        software=prep.session["software_version"],
    )
    stop = {"signal": None}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["signal"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    total = int(round(plan.duration_s() * prep.rate_hz))
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=total, unit="sample", unit_scale=True, desc="simulate", file=sys.stderr)
    sink: Any = writer
    wrap = getattr(args, "wrap_sink", None)  # a later stage's tee (reduction.live_cli: --live)
    try:
        if wrap is not None:
            sink = wrap(writer, session=prep.session, calibration=prep.calibration)
        writer.open(session=prep.session, calibration=prep.calibration,
                    simulation_truth=prep.truth, overwrite=False)
        engine = RunEngine(rig, sink, rate_hz=prep.rate_hz, block_samples=prep.block_samples,
                           start_ns=prep.start_ns, realtime=args.realtime, speed=opts.speed,
                           should_stop=lambda: stop["signal"] is not None,
                           progress=bar.update if bar is not None else None)
        result = engine.run(generate_plan(plan))
        if result.status == "completed" and write_path != args.out:
            tx.adopt("--out", write_path)  # the new recording replaces the old one now
        tx.commit()
    except Exception:
        if write_path != args.out:  # a failed replacement: the old recording stays, and the
            _discard_partial(write_path)  # new one (reproducible from its seed) goes
        raise
    finally:
        if sink is not writer:
            sink.end()  # idempotent: the display is done (or given up) when the engine is
        if bar is not None:
            bar.close()
        for s, h in old.items():
            signal.signal(s, h)
        tx.close()
    if result.status == "aborted":
        code = 130 if stop["signal"] == signal.SIGINT else 143
        if not getattr(args, "announce", True):  # a cohort's member: the cohort says it
            return code
        if write_path != args.out:
            print(f"kneerig: simulate aborted by signal {stop['signal']}; {args.out} was kept "
                  f"unchanged; the new recording ({result.n_samples} samples, finished cleanly) "
                  f"is {write_path}", file=sys.stderr)
        else:
            print(f"kneerig: simulate aborted by signal {stop['signal']}; {args.out} finished "
                  f"cleanly ({result.n_samples} samples)", file=sys.stderr)
        return code
    if not getattr(args, "announce", True):  # a cohort's member: the cohort says what it wrote
        return 0
    # one line on success: what was written (stdout stays free for pipelines)
    size_mb = os.path.getsize(args.out) / 1e6
    print(f"wrote {args.out}: {result.n_samples / prep.rate_hz:.1f} s, {size_mb:.1f} MB, "
          f"{result.n_samples} samples per stream, {writer._n_events} events", file=sys.stderr)
    return 0


def _discard_partial(path: str) -> None:
    """Remove the recording that was to replace ``--out`` (and its flush log) after a failure,
    so that it does not block the next ``--force`` (a recording cut off by SIGKILL stays)."""
    from recordings.writer import flushlog_path

    for p in (path, flushlog_path(path)):
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass


def run_info(args: argparse.Namespace) -> int:
    import json

    from recordings import recording_format as rf
    from recordings.reader import RecordingReader
    from kneerig.conventions import NS_PER_S

    reader = RecordingReader(args.path, validate_crcs=args.validate_crcs)
    counts: dict[str, int] = {}
    first_event: dict[str, Any] | None = None
    for item in reader:
        if isinstance(item, rf.ProtocolEvent):
            counts[item.kind] = counts.get(item.kind, 0) + 1
    rep = reader.report
    status = rep.status
    if status == "not_kneerig":
        from kneerig.errors import RecordingError

        raise RecordingError(f"{args.path}: not a kneerig recording ({rep.not_kneerig_reason()})")
    session = reader.metadata.get(rf.METADATA_SESSION, {})
    start_ns = rf.session_start_ns(session)
    ends = [c.end_t_ns for c in rep.topics.values() if c.end_t_ns is not None]
    duration = (max(ends) - start_ns) / NS_PER_S if ends and start_ns is not None else 0.0
    out = {
        "path": args.path,
        "complete": rep.complete,
        "status": status,
        "damage": rep.to_dict()["damage"],
        "session": {k: v for k, v in session.items() if k != "protocol"},
        "channels": {t: {"device": c.device, "channel_names": list(c.channel_names),
                         "units": list(c.units),
                         "blocks": rep.topics.get(t).blocks if t in rep.topics else 0,
                         "samples": rep.topics.get(t).samples if t in rep.topics else 0,
                         "gaps": rep.topics.get(t).gaps if t in rep.topics else 0}
                     for t, c in reader.channels.items()},
        "duration_s": duration,
        "events": counts,
        "session_end": rep.to_dict()["session_end"],
        "metadata_records": rep.metadata_names,
        "has_footer": rep.has_footer,
        "has_summary": rep.has_summary,
        "problem": rep.problem,
        "readable_bytes": rep.readable_bytes,
        "file_bytes": rep.file_bytes,
    }
    del first_event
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
