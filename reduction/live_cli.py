"""``kneerig simulate ... --live spawn|serve|connect[=ADDR]|save=OUT.rrd [--bind IP]`` and
``kneerig follow REC --spawn|--serve|--save OUT.rrd`` (import-light).

``register`` adds ``--live``/``--bind``/``--live-port`` to the ``simulate`` command that the
recordings stage registered (its handler passes ``args.wrap_sink`` to
:func:`recordings.session.record_simulation`, which calls it with the writer: the tee of
:mod:`reduction.live`), and registers ``follow`` (:mod:`reduction.follow`).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from kneerig.argtypes import bounded_float, bounded_int, input_path, output_path
from kneerig.options import add_options
from kneerig.viz import DEFAULT_SERVE_PORT as DEFAULT_PORT
from kneerig.viz import SERVE_BIND_IP as DEFAULT_BIND
from reduction.follow import POLL_S
from reduction.options import ReplayOptions


def _live_type(text: str) -> Any:
    from kneerig.errors import BadInputError
    from reduction.live import parse_live

    try:
        return parse_live(text)
    except BadInputError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


class _LiveAction(argparse.Action):
    """Stores the target and makes ``args.wrap_sink`` the tee factory bound to these args."""

    def __call__(self, parser: Any, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, values)
        namespace.wrap_sink = lambda writer, **kw: _wrap(namespace, writer, **kw)


def register(sub: argparse._SubParsersAction) -> None:
    """Extend ``simulate`` with the live view; add ``follow``."""
    sim = sub.choices.get("simulate")
    if sim is not None:
        output_path(sim, "--live", type=_live_type, action=_LiveAction, metavar="MODE",
                    path_of=lambda target: target.path if target.mode == "save" else None,
                    template="save={}",
                    help="while recording, stream to rerun: spawn (a viewer), serve (a gRPC "
                              "server on --bind), connect[=HOST:PORT|URL] (a running viewer; "
                              f"default {DEFAULT_BIND}:{DEFAULT_PORT}) or save=OUT.rrd. The "
                              "recording never waits for the display (use with --realtime)")
        sim.add_argument("--bind", default=DEFAULT_BIND, metavar="IP",
                         help=f"address --live serve / follow --serve listens on (default "
                              f"{DEFAULT_BIND}: this machine only)")
        sim.add_argument("--live-port", type=bounded_int(1, 65535), default=DEFAULT_PORT,
                         metavar="PORT", help=f"port of --live serve (default {DEFAULT_PORT})")
        sim.set_defaults(wrap_sink=None, live=None)

    p = sub.add_parser("follow", help="show a recording that is still being written, live",
                       description="Tail a recording another process is writing (flushed at least "
                                   "every 2 s): show everything so far in rerun (as replay, plus "
                                   "the operator cues), then keep up until session_end or Ctrl-C. "
                                   "A cut-off file is shown as far as it goes.")
    input_path(p, "recording", content="recording", metavar="REC")
    out = p.add_mutually_exclusive_group(required=True)
    output_path(out, "--save", metavar="OUT.rrd", help="write a rerun recording")
    out.add_argument("--spawn", action="store_true", help="open a rerun viewer")
    out.add_argument("--serve", action="store_true", help="serve over gRPC on --bind")
    p.add_argument("--bind", default=DEFAULT_BIND, metavar="IP",
                   help=f"address for --serve (default {DEFAULT_BIND}: this machine only)")
    p.add_argument("--port", type=bounded_int(0, 65535), default=DEFAULT_PORT,
                   help=f"port for --serve (default {DEFAULT_PORT})")
    rate = p.add_mutually_exclusive_group()
    add_options(rate, ReplayOptions, ("series_rate_hz",))
    rate.add_argument("--full-rate", action="store_true", help="show every sample")
    p.add_argument("--poll-s", type=bounded_float(0.01, 10.0, unit="s"), default=POLL_S,
                   metavar="S",
                   help=f"seconds between looks at the file (default {POLL_S:g})")
    p.add_argument("--force", action="store_true", help="overwrite an existing --save file")
    p.set_defaults(handler=run_follow)


def _check_bind(bind: str, port: int, *, port_option: str = "--port") -> str:
    """The server address ``--bind``, checked with its port (one line unless both can be bound)."""
    import ipaddress

    from kneerig.errors import BadInputError
    from kneerig.viz import check_serve_address

    try:
        ip = ipaddress.ip_address(bind)
    except ValueError:
        raise BadInputError(f"--bind must be an IP address, got {bind!r}") from None
    check_serve_address(str(ip), port, port_option=port_option)
    if not ip.is_loopback:
        print(f"kneerig: note: serving on {bind}: other machines can connect", file=sys.stderr)
    return str(ip)


def _wrap(args: argparse.Namespace, writer: Any, *, session: dict[str, Any],
          calibration: dict[str, Any]) -> Any:
    """The tee for ``simulate --live`` (called by :func:`recordings.session.record_simulation`)."""
    import dataclasses
    import os

    from kneerig.errors import BadInputError
    from kneerig import outputs
    from kneerig.outputs import partial_path
    from reduction.live import make_live_tee, note

    target = args.live
    if target.mode == "serve":
        target = dataclasses.replace(target, port=args.live_port, port_option="--live-port",
                                     bind=_check_bind(args.bind, args.live_port,
                                                      port_option="--live-port"))
    tx = tmp = None
    if target.mode == "save":
        here = os.path.realpath(target.path)
        if here in (os.path.realpath(args.out), os.path.realpath(partial_path(args.out))):
            raise BadInputError(f"--live save={target.path} is the recording --out {args.out}")
        # the command's transaction (it claimed --live's file): the view's file is moved into
        # place when the view ends, whatever becomes of the recording
        tx = outputs.begin(inputs=[("--specimen", args.specimen)], force=args.force)
        own = tx is not outputs.current()
        try:
            tmp = tx.path("--live", target.path)
        except BaseException:
            if own:
                tx.close()
            raise
        target = dataclasses.replace(target, path=tmp)

    def on_end(ok: bool) -> None:
        if tx is None:
            return
        if ok:
            tx.commit() if own else tx.commit(tmp)
        else:
            tx.close() if own else tx.discard(tmp)
            print(f"kneerig: warning: --live save={args.live.path} was not written (the live "
                  "view could not finish it: a full disk?); the recording is complete",
                  file=sys.stderr)

    try:
        tee = make_live_tee(writer, session=session, calibration=calibration, target=target,
                            on_end=on_end)
    except BadInputError as error:  # e.g. no display for a viewer
        if tx is not None:
            tx.close()
        raise BadInputError(str(error).replace("--spawn", "--live spawn").replace(
            "use --save OUT.rrd or --serve", "use --live save=OUT.rrd, serve or connect")) from None
    except BaseException:
        if tx is not None:
            tx.close()
        raise
    if not args.realtime:
        note("--live without --realtime: the session runs faster than the display, which will "
             "drop frames")
    return tee


def run_follow(args: argparse.Namespace) -> int:
    """Handler of ``kneerig follow``."""
    import signal
    import time

    from kneerig.errors import ViewerError
    from kneerig.outputs import transaction
    from reduction.follow import follow_recording
    from reduction.live import LiveStream, LiveTarget, live_blueprint

    if args.spawn:
        from kneerig.viewer import check_can_spawn

        check_can_spawn()
    bind = _check_bind(args.bind, args.port) if args.serve else DEFAULT_BIND
    with transaction(inputs=[("REC", args.recording)], force=args.force) as tx:
        if args.save:
            target = LiveTarget("save", path=tx.path("--save", args.save))
        else:
            target = LiveTarget("spawn" if args.spawn else "serve", bind=bind, port=args.port)
        stream = LiveStream(target, blueprint=live_blueprint())
        stop = {"signal": None}

        def on_signal(signum: int, _frame: Any) -> None:
            stop["signal"] = signum

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            summary = follow_recording(args.recording, stream.rec, poll_s=args.poll_s,
                                       series_rate_Hz=(float("inf") if args.full_rate
                                                       else args.series_rate_hz),
                                       should_stop=lambda: stop["signal"] is not None,
                                       viewer_gone=lambda: stream.viewer_gone)
            if stop["signal"] is None and args.serve:
                print("kneerig: the session is shown; serving until Ctrl-C", file=sys.stderr)
                while stop["signal"] is None:
                    time.sleep(0.2)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            closed = stream.close()
        if stream.viewer_gone:
            raise ViewerError("the rerun viewer was closed; follow ended")
        if not closed and args.save:
            from kneerig.errors import OutputError

            if stream.failure:
                raise OutputError(f"--save {args.save}: cannot write ({stream.failure}); "
                                  "nothing was replaced")
            raise ViewerError(f"--save {args.save}: rerun did not finish writing")
    if stop["signal"] is not None:  # one line; what was shown is kept (--save)
        print("kneerig: follow " + ("interrupted" if stop["signal"] == signal.SIGINT
                                    else "terminated") + f" after {summary.n_samples} samples",
              file=sys.stderr)
        return 130 if stop["signal"] == signal.SIGINT else 143
    print(f"followed {summary.n_samples} samples, {summary.n_events} events; ended by "
          f"{summary.ended_by}", file=sys.stderr)
    for text in summary.notes:
        print(f"note: {text}", file=sys.stderr)
    return 0
