"""The two ways to run a ``kneerig`` command from a test or a bench script.

- :func:`run` -- in this process: ``kneerig.cli.main(argv)`` with stdout and stderr captured.
  The quick way, for everything that does not need a process of its own.
- :func:`start` -- a real process of the ``kneerig`` console script (the entry point that
  ``pip install`` writes from ``[project.scripts]``): for signals, kills, resource limits, two
  commands at once, the interpreter's own exit. ``start(...).result()`` runs it to the end.

Both give a :class:`Result` ``(returncode, stdout, stderr)``. The process runs this tree's code
(the repository root first on ``PYTHONPATH``), from the repository root, stdin /dev/null.
"""

from __future__ import annotations

import io
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path
from typing import NamedTuple

REPO = Path(__file__).resolve().parents[1]


class Result(NamedTuple):
    """What a finished command gave: exit status (negative: killed by that signal), its text."""

    returncode: int
    stdout: str
    stderr: str


def run(*argv) -> Result:
    """``kneerig ARGV`` in this process (``kneerig.cli.main``), its output captured.

    Example::

        code, out, err = run("model", "predict", "--json")
    """
    from kneerig.cli import main

    out, err = (io.TextIOWrapper(io.BytesIO(), encoding="utf-8", write_through=True)
                for _ in range(2))
    with redirect_stdout(out), redirect_stderr(err), _warnings_as_a_process_shows_them():
        code = main([str(a) for a in argv])
    return Result(code, *(s.buffer.getvalue().decode("utf-8", "replace") for s in (out, err)))


@contextmanager
def _warnings_as_a_process_shows_them() -> Iterator[None]:
    """Python's own default warning filters, each warning written to ``sys.stderr``: what a
    user of the console script would see (pytest would otherwise collect them apart)."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))

    with warnings.catch_warnings():
        warnings.resetwarnings()
        warnings.filterwarnings("default", category=DeprecationWarning, module="__main__")
        for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
            warnings.filterwarnings("ignore", category=category, append=True)
        warnings.showwarning = show
        yield


def console_script() -> str:
    """The ``kneerig`` script installed beside this interpreter (``pip install -e .``)."""
    for candidate in (Path(sys.executable).with_name("kneerig"), shutil.which("kneerig")):
        if candidate and Path(candidate).is_file():
            return str(candidate)
    raise FileNotFoundError("the kneerig console script is not installed: pip install -e '.[test]'")


class Process:
    """``kneerig ARGS`` running as a real process of the console script.

    Shaped like :class:`subprocess.Popen` with text output: ``pid``, ``poll``, ``wait``,
    ``send_signal``, ``terminate``, ``kill``, ``communicate``, ``returncode``; ``stdout`` and
    ``stderr`` are files that can be read while it runs (a full pipe never blocks the command).
    ``env`` is the command's whole environment (default: this process's); ``rlimits`` maps a
    ``resource.RLIMIT_*`` to the (soft, hard) limits set in the child before the script starts
    (they apply to its captured output too); ``capture=False`` sends the output to /dev/null.
    """

    def __init__(self, *args, env: dict[str, str] | None = None,
                 rlimits: dict[int, tuple[int, int]] | None = None, capture: bool = True) -> None:
        self.args = [str(a) for a in args]
        self._dir = tempfile.mkdtemp(prefix="kneerig-process-") if capture else None
        if capture:
            out_path, err_path = (os.path.join(self._dir, n) for n in ("out", "err"))
            sinks = [open(p, "wb") for p in (out_path, err_path)]  # noqa: SIM115
            self.stdout = open(out_path, encoding="utf-8", errors="replace")  # noqa: SIM115
            self.stderr = open(err_path, encoding="utf-8", errors="replace")  # noqa: SIM115
        else:
            sinks = [subprocess.DEVNULL, subprocess.DEVNULL]
            self.stdout, self.stderr = io.StringIO(), io.StringIO()
        child_env = dict(os.environ if env is None else env)
        # as on a user's machine, the interpreter keeps its compiled bytecode (an environment
        # that turns that off would recompile every module in every process the suite starts)
        child_env.pop("PYTHONDONTWRITEBYTECODE", None)
        child_env["PYTHONPATH"] = os.pathsep.join(
            filter(None, (str(REPO), child_env.get("PYTHONPATH"))))
        limits = dict(rlimits or {})

        def set_limits() -> None:
            for which, value in limits.items():
                resource.setrlimit(which, value)

        try:
            self._popen = subprocess.Popen(
                [console_script(), *self.args], cwd=REPO, env=child_env, stdin=subprocess.DEVNULL,
                stdout=sinks[0], stderr=sinks[1], preexec_fn=set_limits if limits else None)
        finally:
            for sink in sinks:
                if not isinstance(sink, int):
                    sink.close()
        self.pid = self._popen.pid

    @property
    def returncode(self) -> int | None:
        return self._popen.returncode

    def poll(self) -> int | None:
        return self._popen.poll()

    def wait(self, timeout: float | None = None) -> int:
        return self._popen.wait(timeout)

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            self._popen.send_signal(sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        """Wait (``subprocess.TimeoutExpired`` after ``timeout``, the process left running), then
        the (stdout, stderr) text not read yet."""
        self.wait(timeout)
        texts = (self.stdout.read(), self.stderr.read())
        self._cleanup()
        return texts

    def result(self, timeout: float = 300) -> Result:
        """Run to the end; after ``timeout`` seconds the process is killed and
        ``subprocess.TimeoutExpired`` raised."""
        try:
            out, err = self.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            self.communicate()
            raise
        return Result(self.returncode, out, err)

    def _cleanup(self) -> None:
        for f in (getattr(self, "stdout", None), getattr(self, "stderr", None)):
            if f is not None:
                f.close()
        if getattr(self, "_dir", None):
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __del__(self) -> None:
        self._cleanup()


def start(*args, env: dict[str, str] | None = None,
          rlimits: dict[int, tuple[int, int]] | None = None, capture: bool = True) -> Process:
    """``kneerig ARGS`` started as a real process of the console script (see :class:`Process`).

    Example::

        code, out, err = start("simulate", "--out", "s.mcap").result(timeout=60)
    """
    return Process(*args, env=env, rlimits=rlimits, capture=capture)
