"""A simulated session recorded to one MCAP file: the library entry of ``kneerig simulate``.

:func:`record_simulation` runs the acquisition stage's engine (:mod:`acquisition.engine`) on the
simulated rig of :func:`acquisition.simulate.prepare_simulation`, writing through
:class:`recordings.writer.RecordingWriter`. The ``simulate`` command, :func:`kneerig.simulate`
and each member of ``simulate-cohort`` (:mod:`recordings.cohort`) call it with their
:class:`acquisition.options.SimulationOptions` and differ only in what they print.

What it guarantees, whoever calls it:

- Every check (``out`` against the inputs and an existing file, the options' bounds, the free
  disk space) is made before the file exists.
- A new ``out`` is written in place (a crash leaves a readable partial recording there). Over an
  existing recording (``force``) the session is recorded beside it
  (:func:`kneerig.outputs.partial_path`) and replaces it only when it completed.
- SIGINT and SIGTERM stop the session cleanly (status ``aborted``; the recording is finished and
  readable) when it runs on the main thread, the one where Python handles signals; an error
  removes a replacement that was not completed (it is reproducible from its seed), while a new
  file stays as far as it got.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class RecordedSession:
    """How a :func:`record_simulation` ended.

    ``path`` is where the new recording is: ``out``, or beside it when a replacement was stopped
    (the old ``out`` kept). ``signal`` is the signal that stopped it (status ``aborted``)."""

    out: str
    path: str
    status: str
    signal: int | None
    n_samples: int
    rate_hz: float
    n_events: int

    def __post_init__(self) -> None:
        if self.status not in ("completed", "aborted"):
            raise ValueError(f"status must be 'completed' or 'aborted', got {self.status!r}")

    @property
    def exit_code(self) -> int:
        """0 when completed; 130 (SIGINT) or 143 (SIGTERM) when stopped, as a shell shows it."""
        if self.status == "completed":
            return 0
        return 130 if self.signal == signal.SIGINT else 143

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.rate_hz

    def stopped_text(self) -> str:
        """How a stopped session ended and where its recording is (``aborted`` only)."""
        if self.path != self.out:
            return (f"simulate aborted by signal {self.signal}; {self.out} was kept unchanged; the "
                    f"new recording ({self.n_samples} samples, finished cleanly) is {self.path}")
        return (f"simulate aborted by signal {self.signal}; {self.out} finished cleanly "
                f"({self.n_samples} samples)")


def _floats(text: str | None, field: str) -> tuple[float, ...] | None:
    """Six comma-separated positive numbers (a load magnitude per axis), or None if not given."""
    import math

    from kneerig.errors import OptionError

    if text is None:
        return None
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise OptionError(field, f"must be comma-separated numbers, got {text[:80]!r}") from None
    if len(values) != 6 or not all(math.isfinite(v) and v > 0 for v in values):
        raise OptionError(field, f"must be 6 finite positive numbers (N, N mm: fx fy fz mx my mz), "
                                 f"got {text[:80]!r}")
    return values


def simulation_options(args: Any) -> Any:
    """The :class:`acquisition.options.SimulationOptions` of ``simulate``'s parsed arguments (the
    command's, or the API's keywords set on its parser's namespace):
    the protocol from ``--series``, ``--loads`` and the magnitudes, the specimen and the ISL
    calibration read from their files."""
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from acquisition.specimen import SpecimenProperties
    from kneerig.errors import BadInputError, OptionError
    from kneerig.options import options_from_args

    specimen = SpecimenProperties.from_file(args.specimen) if args.specimen else None
    series = tuple(s.strip() for s in args.series.split(",") if s.strip())
    try:
        loads = tuple(int(x) for x in args.loads.split(","))
    except ValueError:
        raise OptionError("loads", f"must be comma-separated indices 0..5, got {args.loads!r}") from None
    if not loads or len(set(loads)) != len(loads) or any(not 0 <= i <= 5 for i in loads):
        raise OptionError("loads", f"must be distinct indices 0..5, got {args.loads!r}")
    mags = ProtocolPlan().magnitudes
    for key, text in (("intact", args.magnitudes_intact), ("acl_cut", args.magnitudes_acl_cut)):
        values = _floats(text, f"magnitudes_{key}")
        if values is not None:
            mags[key] = values
    plan = ProtocolPlan(series=series, magnitudes=mags, load_order=loads, repeats=args.repeats,
                        settle_s=args.settle_s, baseline_s=args.baseline_s, hold_s=args.hold_s,
                        recovery_s=args.recovery_s)
    isl_calibration = None
    if args.calibration:
        from acquisition.isl_calibration_file import load_isl_calibration_file

        isl_calibration = load_isl_calibration_file(args.calibration)
    opts = options_from_args(SimulationOptions, args, realtime=args.realtime, plan=plan,
                             specimen=specimen, isl_calibration=isl_calibration,
                             start=getattr(args, "start", None))
    if opts.speed != 1.0 and not opts.realtime:
        raise BadInputError(f"--speed {opts.speed:g} paces a --realtime session; without "
                            "--realtime the session is written as fast as it is computed")
    return opts


def simulation_inputs(args: Any) -> list[tuple[str, str | None]]:
    """The files ``simulate``'s options are read from, by flag (never its output)."""
    return [("--specimen", args.specimen), ("--calibration", args.calibration)]


def record_from_arguments(args: Any, **door: Any) -> RecordedSession:
    """:func:`record_simulation` of ``simulate``'s parsed arguments (the command's, or the API's
    keywords set on its parser's namespace): its output, its options (read once ``out`` is
    checked against the files they come from) and ``--force``. ``door``: what the caller adds
    (``progress``, ``wrap_sink``, ``warn``)."""
    return record_simulation(args.out, lambda: simulation_options(args), force=args.force,
                             inputs=simulation_inputs(args), **door)


def check_simulation(opts: Any, out_path: str) -> None:
    """Sizes derived from the options, checked before any work (one line, exit 2): rate, phases,
    block length, loads against memory, projected size against free disk space."""
    from acquisition.simulate import check_bounds, check_disk_space

    check_bounds(opts)
    check_disk_space(opts, out_path)


def record_simulation(out: str, opts: Any, *, force: bool = False,
                      inputs: Iterable[tuple[str, str | None]] = (),
                      wrap_sink: Callable[..., Any] | None = None,
                      progress: Callable[[int], Callable[[int], Any] | None] | None = None,
                      warn: Callable[[str], None] | None = None) -> RecordedSession:
    """Simulate the session ``opts`` describes into the recording ``out``.

    Parameters
    ----------
    out : str
        The recording to write; an existing one only with ``force`` (replaced when the new
        session completed).
    opts : acquisition.options.SimulationOptions, or a function returning them
        A function (e.g. ``lambda: simulation_options(args)``) is called once ``out`` has been
        checked against ``inputs``: an ``out`` that is the specimen file is refused as such,
        before it is read as one.
    force : bool
    inputs : iterable of (option, path)
        The files the options are read from (a specimen, a calibration): ``out`` is never one
        of them.
    wrap_sink : callable, optional
        ``wrap_sink(writer, session=, calibration=)`` -> a sink that passes everything to
        ``writer`` (a later stage's tee: ``simulate --live``); its ``end()`` is called at the end.
    progress : callable, optional
        ``progress(total)`` with the planned number of samples once every check has passed and
        the recording is open; what it returns (if not None) is called with ``n`` after every
        ``n`` samples acquired (a progress bar that never shows for a refused session).
    warn : callable, optional
        Called with each option that is valid but changes nothing
        (:func:`acquisition.simulate.option_warnings`); default: one ``kneerig: warning:`` line
        on stderr each.

    Returns
    -------
    RecordedSession
    """
    from acquisition.engine import RunEngine
    from acquisition.protocol import generate_plan
    from acquisition.simulate import option_warnings, prepare_simulation
    from kneerig.outputs import begin, current, partial_path
    from recordings.writer import RecordingWriter, rig_channels

    out = os.fspath(out)
    tx = begin(inputs=list(inputs), force=force)
    own = tx is not current()  # a transaction of its own: closed here if the checks refuse
    try:
        tx.check("--out", out)  # not an input, not a device, FIFO or link
        if callable(opts):
            opts = opts()
        check_simulation(opts, out)
        for line in option_warnings(opts):
            (warn or _warn)(line)
        prep = prepare_simulation(opts)
    except BaseException:
        if own:
            tx.close()
        raise

    # lock out; over an existing recording, record beside it
    write_path = out
    try:
        if tx.claim("--out", out):
            write_path = partial_path(out)
            tx.claim("--out (new recording)", write_path, new_only=True)
    except BaseException:
        tx.close()
        raise
    writer = RecordingWriter(write_path, channels=rig_channels(prep.rig),
                             software=prep.session["software_version"])
    stop: dict[str, int | None] = {"signal": None}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["signal"] = signum

    old: dict[int, Any] = {}
    sink: Any = writer
    try:
        if threading.current_thread() is threading.main_thread():  # (only there can Python
            for s in (signal.SIGINT, signal.SIGTERM):                # handle signals)
                old[s] = signal.signal(s, on_signal)
        if wrap_sink is not None:
            sink = wrap_sink(writer, session=prep.session, calibration=prep.calibration)
        writer.open(session=prep.session, calibration=prep.calibration,
                    simulation_truth=prep.truth, overwrite=False)
        update = None if progress is None else progress(
            int(round(opts.plan.duration_s() * prep.rate_hz)))
        engine = RunEngine(prep.rig, sink, rate_hz=prep.rate_hz, block_samples=prep.block_samples,
                           start_ns=prep.start_ns, realtime=opts.realtime, speed=opts.speed,
                           should_stop=lambda: stop["signal"] is not None, progress=update)
        result = engine.run(generate_plan(opts.plan))
        if result.status == "completed" and write_path != out:
            tx.adopt("--out", write_path)  # the new recording replaces the old one now
        tx.commit()
    except Exception:
        if write_path != out:  # a failed replacement: the old recording stays, and the new
            _discard_partial(write_path)  # one (reproducible from its seed) goes
        raise
    finally:
        if sink is not writer:
            sink.end()  # idempotent: the display is done (or given up) when the engine is
        for s, h in old.items():
            signal.signal(s, h)
        tx.close()
    return RecordedSession(out=out, path=write_path if result.status == "aborted" else out,
                           status=result.status, signal=stop["signal"],
                           n_samples=result.n_samples, rate_hz=prep.rate_hz,
                           n_events=writer.n_events)


def _warn(line: str) -> None:
    print(f"kneerig: warning: {line}", file=sys.stderr)


def _discard_partial(path: str) -> None:
    """Remove the recording that was to replace ``out`` (and its flush log) after a failure, so
    that it does not block the next ``force`` (a recording cut off by SIGKILL stays)."""
    from recordings.writer import flushlog_path

    for p in (path, flushlog_path(path)):
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass


__all__ = ["RecordedSession", "check_simulation", "record_simulation", "record_from_arguments",
           "simulation_inputs", "simulation_options"]
