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

from kneerig.version import __version__
from kneerig.errors import KneerigError, OptionError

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


_STOPS: list[KeyboardInterrupt] = []
"""The interrupts raised in this command so far (by :func:`_on_sigint` and :func:`_on_sigterm`):
one that an extension module's import turned into another error (numpy's ImportError when
Ctrl-C lands inside it) still ends the command as the interrupt, not as a traceback."""


def _on_sigterm(signum: int, _frame: object) -> None:
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup
    stop = Terminated(signum)
    _STOPS.append(stop)
    raise stop


def _on_sigint(signum: int, _frame: object) -> None:
    """Python's own Ctrl-C (KeyboardInterrupt), remembered in :data:`_STOPS`."""
    stop = KeyboardInterrupt()
    _STOPS.append(stop)
    raise stop


def _unraisable_hook(previous: Callable[[Any], object]) -> Callable[[Any], None]:
    """``sys.unraisablehook`` while a command runs: one of its interrupts (:data:`_STOPS`) that
    Python dropped, because the signal landed inside a weakref callback or a finalizer, is not
    printed as "Exception ignored" but kept (:func:`kneerig.outputs.swallowed_stop`): the
    command ends with it at its next commit or when its work returns, whichever comes first,
    having moved nothing into place; a second SIGTERM (or Ctrl-C) ends it at once. Anything else
    goes to ``previous``."""

    def hook(unraisable: Any) -> None:
        stop = unraisable.exc_value
        if not any(stop is s for s in _STOPS):
            previous(unraisable)
            return
        from kneerig import outputs

        outputs.swallowed_stop(stop)
        if isinstance(stop, Terminated):  # its handler ignores the next SIGTERM: not now
            import signal

            try:
                signal.signal(signal.SIGTERM, _on_sigterm)
            except ValueError:  # pragma: no cover - the handlers run in the main thread only
                pass

    return hook


Registrar = Callable[[argparse._SubParsersAction], None]


def _registrars() -> list[Registrar]:
    """Each stage's registrar, in the order of ``kneerig --help``; a command's file is its
    registrar's module (``COMMAND_MODULES``)."""
    from knee_model import cli as knee_model_cli
    from knee_model import report_cli
    from recordings import (calibration_cli, catalog_cli, cohort_cli, import_cli, integrity_cli)
    from recordings import cli as recordings_cli
    from reduction import cli as reduction_cli
    from reduction import (isl_calibration_cli, laxity_cli, live_cli, replay_cli, study_cli)

    return [recordings_cli.register, live_cli.register, reduction_cli.register,
            replay_cli.register, import_cli.register, laxity_cli.register, catalog_cli.register,
            study_cli.register, knee_model_cli.register, report_cli.register, integrity_cli.register,
            cohort_cli.register, calibration_cli.register, isl_calibration_cli.register]


COMMAND_MODULES = {
    "simulate, info": "recordings/cli.py (simulate --live: reduction/live_cli.py)",
    "follow": "reduction/live_cli.py",
    "identify": "reduction/cli.py",
    "replay": "reduction/replay_cli.py",
    "import simvitro": "recordings/import_cli.py",
    "laxity": "reduction/laxity_cli.py",
    "catalog": "recordings/catalog_cli.py",
    "batch identify, study": "reduction/study_cli.py",
    "model cases|predict|sweep": "knee_model/cli.py",
    "report": "knee_model/report_cli.py",
    "recover, check": "recordings/integrity_cli.py",
    "simulate-cohort": "recordings/cohort_cli.py",
    "simulate-calibration": "recordings/calibration_cli.py",
    "calibrate": "reduction/isl_calibration_cli.py",
}
"""Where each command is defined (its registration and handler), for a newcomer."""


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


def command_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The (sub)parser of the command that ``args`` runs."""
    from kneerig.keywords import subcommands

    p = parser
    while True:
        dest, choices = subcommands(p)
        if dest is None or getattr(args, dest, None) not in choices:
            return p
        p = choices[getattr(args, dest)]


def _flag_of(field: str, parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The command's flag for the option field ``field`` (its ``dest``); the field itself if the
    command has no such option. The one place that maps a library's field name to a flag."""
    for action in command_parser(parser, args)._actions:
        if action.dest == field and action.option_strings:
            return next((o for o in action.option_strings if o.startswith("--")),
                        action.option_strings[0])
    return field


def declared_transaction(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Any:
    """The command's :class:`kneerig.outputs.OutputTransaction`, from its declared paths
    (:func:`kneerig.argtypes.input_path` / ``output_path``): every input given, every output
    given claimed (checked against every input, locked; a directory created) before the command
    runs. ``--force`` is the command's own flag, if it has one."""
    from kneerig.argtypes import path_role
    from kneerig.outputs import OutputTransaction

    tx = OutputTransaction(force=bool(getattr(args, "force", False)))
    try:
        actions = [(a, path_role(a)) for a in command_parser(parser, args)._actions]
        for action, role in actions:
            if role is not None and role.role == "input":
                for path in role.paths(getattr(args, action.dest, None)):
                    tx.add_input(_shown(action), path, reads=role.reads)
        for action, role in actions:
            if role is not None and role.role == "output":
                for path in role.paths(getattr(args, action.dest, None)):
                    tx.claim(_shown(action), path, kind=role.kind)
    except BaseException:
        tx.close()
        raise
    return tx


def _shown(action: argparse.Action) -> str:
    """How a message names an option: its long flag, or a positional's metavar."""
    longs = [o for o in action.option_strings if o.startswith("--")]
    if longs:
        return longs[0]
    if action.option_strings:
        return action.option_strings[0]
    return str(action.metavar or action.dest).upper() if not isinstance(action.metavar, tuple) \
        else action.dest.upper()


@functools.cache
def shared_parser() -> argparse.ArgumentParser:
    """:func:`build_parser`, built once per process for :func:`main` (most of its cost is
    argparse's own gettext look-ups, and a notebook or a test suite calls ``main`` hundreds of
    times).
    Parsing reads the parser and never changes it; every default that depends on the machine
    (memory, disk, cores) is looked up when the command runs, not when the parser is built."""
    return build_parser()


def main(argv: Sequence[str] | None = None) -> int:
    _STOPS.clear()  # (an interrupt from here on is this command's)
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
    # Ctrl-C raises KeyboardInterrupt as before (remembered); an ignored SIGINT (a background
    # job) stays ignored
    old_int = signal.getsignal(signal.SIGINT) if old_term is not None else None
    if old_int is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)
    from kneerig import outputs

    open_before = outputs.open_transactions()
    outputs.forget_swallowed_stops()
    old_unraisable = sys.unraisablehook
    sys.unraisablehook = _unraisable_hook(old_unraisable)
    try:
        tx = declared_transaction(parser, args)
        with outputs.running(tx):
            code = handler(args)
        outputs.raise_swallowed_stop()  # (a command without outputs ends with it here)
        tx.commit()
    except KneerigError as error:
        text = error.shown(_flag_of(error.field, parser, args)) if isinstance(error, OptionError) \
            else str(error)
        print(f"{PROG}: error: {text}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM (Terminated)
        return _stopped(stop)
    except BrokenPipeError:
        # the reader of our stdout went away (e.g. `| head`): not an error worth a traceback
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except Exception:
        if _STOPS:  # an interrupt that surfaced as another error (inside an extension's import)
            return _stopped(_STOPS[-1])
        raise
    finally:
        # a signal can land between a temporary file's staging and the code that would remove
        # it: whatever this command left open is closed here (uncommitted files removed)
        outputs.close_transactions(keep=open_before)
        sys.unraisablehook = old_unraisable
        outputs.forget_swallowed_stops()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if old_int is signal.default_int_handler:
            signal.signal(signal.SIGINT, old_int)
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

    The signal handlers are in place before the command's modules are imported, so Ctrl-C or
    SIGTERM during start-up ends in the same one line (and an import that the interrupt broke
    into another error, too).
    """
    import signal

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    if old[signal.SIGINT] is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        code = main()
    except KeyboardInterrupt as stop:  # a signal landing after the command's own handling (in
        from kneerig import outputs  # its cleanup): the same one line and exit status, no traceback

        outputs.close_transactions()
        code = _stopped(stop)
    except Exception:
        if not _STOPS:
            raise
        from kneerig import outputs

        outputs.close_transactions()
        code = _stopped(_STOPS[-1])
    finally:  # (a caller in this process, e.g. a test, gets its own handlers back)
        for sig, handler in old.items():
            if handler is not None:
                signal.signal(sig, handler)
    if code == 130:
        exit_now(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
