"""The ``kneerig`` console script: one subcommand per job.

Each stage registers its own subcommands from its ``cli`` module (kept import-light: numpy,
mcap and rerun are imported inside the handlers, so ``kneerig --help`` and start-up stay fast).

Exit codes: 0 success; 2 bad input (any :class:`~kneerig.errors.BadInputError`, a bad option);
1 an acquisition or internal failure reported as one line; 3 ``recover`` lost data;
130 interrupted (SIGINT); 143 terminated (SIGTERM). Both signals unwind the handler as an
exception (:class:`Terminated` is a ``KeyboardInterrupt``), so every ``finally`` runs and no
temporary output survives them (``simulate`` installs its own handlers: it ends the recording).
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import sys
from collections.abc import Callable, Sequence
from typing import Any

from kneerig import __version__
from kneerig.errors import KneerigError

PROG = "kneerig"


# a negative number, also in exponent form (-5.5e1, -1E-3, -.5): a value, never an option
# (argparse's own matcher accepts only -5 and -5.5, so `--fx -5.5e1` was "expected one argument")
_NEGATIVE_NUMBER = re.compile(r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit code 2.

    A missing command prints the usage and the list of commands before that line;
    negative numbers in exponent form are values (``--fx -5.5e1``).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message: str) -> "NoReturn":  # type: ignore[name-defined]  # noqa: F821
        missing = self._missing_command(message)
        if missing is not None:
            self.exit(2, missing)
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")

    def _missing_command(self, message: str) -> str | None:
        """Usage, the commands and one error line, when ``kneerig`` is given no command (a
        subcommand's missing SUBCOMMAND stays one line)."""
        if self.prog != PROG or not message.startswith("the following arguments are required"):
            return None
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction) and action.metavar and \
                    action.metavar in message.split(":", 1)[1].replace(",", " ").split():
                width = max((len(c.dest) for c in action._choices_actions), default=0)
                lines = [self.format_usage().rstrip(), "", f"{action.metavar.lower()}s:"]
                lines += [f"  {c.dest.ljust(width)}  {c.help or ''}".rstrip() for c in action._choices_actions]
                lines += ["", (f"{self.prog}: error: give a {action.metavar} ({self.prog} {action.metavar} "
                               "--help shows its options)")]
                return "\n".join(lines) + "\n"
        return None


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM (exit 143); a ``KeyboardInterrupt`` so that
    ``except Exception`` blocks never swallow it and ``finally`` blocks clean up."""

    exit_code = 143


def _on_sigterm(signum: int, _frame: object) -> None:
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup
    raise Terminated(signum)


Registrar = Callable[[argparse._SubParsersAction], None]


def _registrars() -> list[Registrar]:
    from recordings import cli as recordings_cli
    from recordings import cohort_cli, integrity_cli
    from knee_model import cli as knee_model_cli
    from reduction import cli as reduction_cli
    from reduction import replay_cli

    return [recordings_cli.register,
            __import__("reduction.live_cli", fromlist=["register"]).register,  # --live, follow
            reduction_cli.register, replay_cli.register,
            __import__("reduction.laxity_cli", fromlist=["register"]).register,  # import, laxity
            __import__("reduction.study_cli", fromlist=["register"]).register,  # catalog, batch, study
            knee_model_cli.register, integrity_cli.register, cohort_cli.register,
            __import__("recordings.calibration_cli", fromlist=["register"]).register,  # calibrate
            __import__("reduction.isl_calibration_cli", fromlist=["register"]).register]


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Cadaveric knee testing: simulate, inspect, identify stiffness, predict.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for register in _registrars():
        register(sub)
    return parser


def _flag_names(message: str, parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """``max_force_N must be ...`` -> ``--max-force-N must be ...``: a keyword of the library code
    the command called is named as the command's flag with that destination."""
    p = parser
    while True:  # the subcommand that ran
        sub = next((a for a in p._actions if isinstance(a, argparse._SubParsersAction)), None)
        if sub is None or getattr(args, sub.dest, None) not in sub.choices:
            break
        p = sub.choices[getattr(args, sub.dest)]
    for action in p._actions:
        flags = [o for o in action.option_strings if o.startswith("--")]
        if flags and action.dest != "help":
            message = re.sub(rf"(?<![\w-]){re.escape(action.dest)} must be", f"{flags[0]} must be", message)
    return message


@functools.cache
def shared_parser() -> argparse.ArgumentParser:
    """:func:`build_parser`, built once per process for :func:`main` (most of its cost is
    argparse's own gettext look-ups, and a notebook or a test suite calls ``main`` hundreds of
    times).
    Parsing reads the parser and never changes it; every default that depends on the machine
    (memory, disk, cores) is looked up when the command runs, not when the parser is built."""
    return build_parser()


def main(argv: Sequence[str] | None = None) -> int:
    parser = shared_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, --version, or a one-line usage error (code 2)
        return int(stop.code or 0) if not isinstance(stop.code, str) else 2
    for key, value in vars(args).items():  # a list default is the parser's own object: a copy
        if isinstance(value, list):
            setattr(args, key, list(value))
    handler = args.handler
    import signal

    # rerun logs its own failures (a full disk, a closed viewer) as several lines on stderr;
    # kneerig reports them as one line (kneerig.viz.open_stream), so rerun's log is off unless
    # the user chose RUST_LOG
    from kneerig.viz import quiet_rerun_log

    quiet_rerun_log()

    try:
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (an embedding application): leave SIGTERM alone
        old_term = None
    from kneerig import outputs

    open_before = outputs.open_transactions()
    try:
        code = handler(args)
    except KneerigError as error:
        print(f"{PROG}: error: {_flag_names(str(error), parser, args)}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM (Terminated)
        return _stopped(stop)
    except BrokenPipeError:
        # the reader of our stdout went away (e.g. `| head`): not an error worth a traceback
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    finally:
        # a signal can land between a temporary file's staging and the code that would remove
        # it: whatever this command left open is closed here (uncommitted files removed)
        outputs.close_transactions(keep=open_before)
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return int(code or 0)


def _stopped(stop: KeyboardInterrupt) -> int:
    """The one line and the exit status of a command stopped by Ctrl-C (130) or SIGTERM (143)."""
    terminated = isinstance(stop, Terminated)
    print(f"{PROG}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
    return Terminated.exit_code if terminated else 130


def exit_now(code: int) -> None:
    """End the process with ``code`` at once: ``atexit`` handlers run and the streams are
    flushed, but not the interpreter's own exit (see :func:`run`)."""
    import atexit

    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def run() -> None:
    """The ``kneerig`` console script and ``python -m kneerig.cli``: :func:`main`, then exit.

    An interrupted command exits 130 without going through the interpreter's own exit: CPython
    3.11 keeps a stale "unhandled KeyboardInterrupt" flag when Ctrl-C lands inside a nested
    ``PyRun_*`` call of an extension module's import, and ``python -m`` then kills itself with
    SIGINT (returncode -2) after main has already caught the interrupt and returned 130 (one run
    in three of ``tests/test_outputs.py``'s SIGINT case). ``atexit`` handlers still run.
    """
    try:
        code = main()
    except KeyboardInterrupt as stop:  # a signal landing after the command's own handling (in
        from kneerig import outputs  # its cleanup): the same one line and exit status, no traceback

        outputs.close_transactions()
        code = _stopped(stop)
    if code == 130:
        exit_now(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
