"""A native rerun viewer started by kneerig, bound to 127.0.0.1, that never hangs a command.

``rr.spawn()`` is not used: its viewer listens on all interfaces (0.0.0.0) and, with no display,
the SDK waits forever for a viewer that already died (and does not answer Ctrl-C while it waits).
Here the viewer is started as ``rerun --bind 127.0.0.1 --port PORT --expect-data-soon`` (rerun-sdk
0.46's flags) on a free port, after refusing in one line when no display is available (Linux:
neither ``DISPLAY`` nor ``WAYLAND_DISPLAY``) or no ``rerun`` executable is found. The stream is
then sent with ``rr.GrpcSink("rerun+http://127.0.0.1:PORT/proxy")``. A watchdog ends the command
with one line if the viewer exits before everything was sent; every wait is in short slices, so
Ctrl-C always works. Foundation level: imports no stage; ``rerun`` only inside functions.
"""

from __future__ import annotations

import _thread
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from kneerig.errors import BadInputError, KneerigError, ViewerError  # noqa: F401

SERVE_BIND_IP = "127.0.0.1"
"""The one address every server and viewer kneerig starts listens on (this machine only)."""
VIEWER_BIND_IP = SERVE_BIND_IP

STARTUP_TIMEOUT_S = 10.0
"""Longest wait for a started viewer to listen on its port."""
FLUSH_SLICE_S = 0.5
"""Waits on the viewer (connecting, flushing) are in slices of this length, so that Ctrl-C and
a closed viewer are noticed."""
DISCONNECT_WAIT_S = 2.0
"""Longest wait for the stream to close after everything was sent."""
STOPPED_DISCONNECT_WAIT_S = 0.5
"""Longest wait for it to close when not everything was sent (Ctrl-C, a closed viewer): what
is unsent is given up, so the command ends promptly."""


def display_problem(environ: dict[str, str] | None = None, platform: str | None = None) -> str | None:
    """Why no native window can open here (``None`` if one can, as far as can be told)."""
    env = os.environ if environ is None else environ
    plat = sys.platform if platform is None else platform
    if plat.startswith("linux") or "bsd" in plat:
        if not env.get("DISPLAY") and not env.get("WAYLAND_DISPLAY"):
            return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    return None


def find_viewer_executable() -> str | None:
    """The rerun viewer: ``rerun`` on PATH, else the binary bundled with rerun-sdk (``None``)."""
    on_path = shutil.which("rerun")
    if on_path is not None:
        return on_path
    try:
        import rerun_cli  # the package rerun-sdk installs its viewer binary in
    except ImportError:
        return None
    bundled = os.path.join(os.path.dirname(rerun_cli.__file__),
                           "rerun.exe" if sys.platform.startswith("win") else "rerun")
    return bundled if os.path.isfile(bundled) and os.access(bundled, os.X_OK) else None


def viewer_command(executable: str, port: int, *, memory_limit: str = "75%") -> list[str]:
    """The command line of a native viewer listening on ``127.0.0.1:port`` only."""
    return [executable, "--bind", VIEWER_BIND_IP, "--port", str(int(port)),
            "--memory-limit", memory_limit, "--expect-data-soon"]


def viewer_url(port: int) -> str:
    """The gRPC URL an SDK sink connects to."""
    return f"rerun+http://{VIEWER_BIND_IP}:{int(port)}/proxy"


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((VIEWER_BIND_IP, 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    try:
        with socket.create_connection((VIEWER_BIND_IP, port), timeout=0.2):
            return True
    except OSError:
        return False


@dataclass
class Viewer:
    """A started viewer process and the URL to stream to."""

    process: subprocess.Popen
    port: int
    log: Any  # the viewer's stderr (an unlinked temporary file)
    _closed_early: threading.Event = field(default_factory=threading.Event)
    _watching: threading.Event = field(default_factory=threading.Event)

    @property
    def url(self) -> str:
        return viewer_url(self.port)

    def last_words(self) -> str:
        """The viewer's last error line (what it said before it exited)."""
        try:
            self.log.seek(0)
            text = self.log.read().decode("utf-8", "replace")
        except (OSError, ValueError):
            return ""
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        errors = [ln for ln in lines if "error" in ln.lower()]
        return (errors or lines or [""])[-1][:300]

    def closed_error(self) -> ViewerError:
        code = self.process.poll()
        said = self.last_words()
        return ViewerError(f"the rerun viewer closed (exit code {code}) before everything was sent"
                           + (f": {said}" if said else ""))

    # ------------------------------------------------------------------ watchdog
    def start_watchdog(self) -> None:
        """Interrupt the main thread if the viewer exits while the stream is being sent."""
        self._watching.set()

        def watch() -> None:
            while self._watching.is_set():
                if self.process.poll() is not None:
                    if self._watching.is_set():
                        self._closed_early.set()
                        _thread.interrupt_main()
                    return
                time.sleep(0.2)

        threading.Thread(target=watch, name="kneerig-viewer-watchdog", daemon=True).start()

    def stop_watchdog(self) -> None:
        self._watching.clear()

    @property
    def closed_early(self) -> bool:
        return self._closed_early.is_set() or self.process.poll() is not None

    def connect(self, rec: Any, *, blueprint: Any = None) -> None:
        """Send ``rec`` to the viewer (``rec.set_sinks(rr.GrpcSink(url))``), waited for in short
        slices. The SDK's call hands the viewer what the stream already holds, and it blocks
        for seconds if the viewer has gone meanwhile (one without a usable display can listen
        and then exit): a viewer that exits raises :class:`ViewerError` at once, and Ctrl-C
        works. An error of the call itself is raised as it is. Whatever ends the wait early,
        rerun's at-exit flush (which would wait for the viewer too) is unregistered."""
        import rerun as rr

        done = _in_background(
            lambda: rec.set_sinks(rr.GrpcSink(self.url), default_blueprint=blueprint),
            "kneerig-viewer-connect")
        try:
            self._wait_while_open(done)
            if done.error is not None:
                raise done.error
        except BaseException:
            # the stream never reached the viewer (it exited, Ctrl-C, the call failed): rerun's
            # at-exit flush would wait for it for seconds
            rr.unregister_shutdown()
            raise

    def _wait_while_open(self, done: threading.Event) -> None:
        """Wait for ``done`` in slices of :data:`FLUSH_SLICE_S` (Ctrl-C works); a viewer that
        exits meanwhile raises :class:`ViewerError`."""
        while not done.wait(FLUSH_SLICE_S):
            if self.process.poll() is not None:
                raise self.closed_error()

    def flush(self, rec: Any) -> None:
        """Wait until ``rec`` has sent everything; Ctrl-C works and a closed viewer raises
        :class:`ViewerError`. (The SDK's flush can block in native code regardless of its
        timeout, so it runs on a daemon thread and is waited for in short slices.)"""
        self._wait_while_open(_in_background(lambda: rec.flush(timeout_sec=1e9),
                                             "kneerig-viewer-flush"))
        time.sleep(0.3)  # a flush also "completes" when the connection drops: did the viewer go?
        if self._closed_early.is_set() or self.process.poll() is not None:
            raise self.closed_error()

    def disconnect(self, rec: Any, *, sent: bool) -> None:
        """``rec.disconnect()``, waited for at most :data:`DISCONNECT_WAIT_S` (it can block on a
        lost viewer), or :data:`STOPPED_DISCONNECT_WAIT_S` if not everything was ``sent``.

        If not everything was ``sent`` (Ctrl-C, a closed viewer), rerun's at-exit flush is
        unregistered too: it would wait for the lost viewer and keep the process from exiting.
        """
        timeout_s = DISCONNECT_WAIT_S if sent else STOPPED_DISCONNECT_WAIT_S
        finished = _in_background(rec.disconnect, "kneerig-viewer-disconnect").wait(timeout_s)
        if not (sent and finished):
            import rerun as rr

            rr.unregister_shutdown()


class _Call(threading.Event):
    """Set when a background call returns or raises; ``error`` is what it raised (if anything)."""

    error: Exception | None = None


def _in_background(call: Any, name: str) -> _Call:
    """Run ``call()`` on a daemon thread; the event is set when it returns (or raises)."""
    done = _Call()

    def run() -> None:
        try:
            call()
        except Exception as error:  # noqa: BLE001 - kept for the waiter (a flush is judged by the viewer's state)
            done.error = error
        finally:
            done.set()

    threading.Thread(target=run, name=name, daemon=True).start()
    return done


def check_can_spawn(environ: dict[str, str] | None = None) -> str:
    """The viewer executable, or :class:`BadInputError` (one line) if no viewer can open here."""
    problem = display_problem(environ)
    if problem is not None:
        raise BadInputError(f"--spawn needs a display to open the rerun viewer: {problem}; "
                            "use --save OUT.rrd or --serve instead")
    exe = find_viewer_executable()
    if exe is None:
        raise BadInputError("--spawn: no rerun viewer executable (`rerun` is not on PATH and "
                            "rerun-sdk's bundled viewer is missing); use --save OUT.rrd or --serve")
    return exe


def no_telemetry_env(environ: Any) -> dict[str, str]:
    """``environ`` for a rerun executable, with rerun's usage analytics off.

    The viewer reads its analytics switch from ``$XDG_CONFIG_HOME/rerun/analytics.json`` (what
    ``rerun analytics disable`` writes); kneerig points ``XDG_CONFIG_HOME`` and ``XDG_DATA_HOME``
    at a directory of its own (``<tmp>/kneerig-rerun-<uid>``, kept: the viewer outlives the
    command) holding that file with analytics disabled, so no telemetry is collected or sent and
    the user's own rerun settings are left alone.
    """
    import json
    import uuid

    env = dict(environ)
    base = os.path.join(tempfile.gettempdir(), f"kneerig-rerun-{os.getuid()}")
    config = os.path.join(base, "config", "rerun", "analytics.json")
    try:
        os.makedirs(os.path.dirname(config), exist_ok=True)
        os.makedirs(os.path.join(base, "data"), exist_ok=True)
        with open(config, "w") as fh:
            json.dump({"analytics_enabled": False, "analytics_id": uuid.uuid4().hex,
                       "metadata": {}, "config_file_path": config,
                       "data_dir_path": os.path.join(base, "data", "rerun", "analytics")}, fh)
    except OSError as error:
        raise ViewerError(f"--spawn: cannot prepare the viewer's settings in {base}: "
                          f"{error.strerror}") from None
    env["XDG_CONFIG_HOME"] = os.path.join(base, "config")
    env["XDG_DATA_HOME"] = os.path.join(base, "data")
    return env


def spawn_viewer(*, port: int | None = None, environ: dict[str, str] | None = None) -> Viewer:
    """Start a native viewer on ``127.0.0.1:port`` (a free port by default) and wait for it.

    Raises
    ------
    BadInputError
        No display, or no rerun executable (before anything is started).
    ViewerError
        The viewer exited or did not listen within :data:`STARTUP_TIMEOUT_S`.
    """
    exe = check_can_spawn(environ)
    port = free_port() if port is None else int(port)
    if _listening(port):
        raise BadInputError(f"--spawn: port {port} on {VIEWER_BIND_IP} is already in use")
    log = tempfile.TemporaryFile()
    env = no_telemetry_env(os.environ if environ is None else environ)
    try:
        process = subprocess.Popen(viewer_command(exe, port), stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=log, env=env,
                                   start_new_session=True)  # the viewer outlives the command
    except OSError as error:
        log.close()
        raise ViewerError(f"--spawn: cannot start {exe}: {error.strerror}") from None
    viewer = Viewer(process=process, port=port, log=log)
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    try:
        while not _listening(port):
            if process.poll() is not None:
                raise ViewerError("the rerun viewer exited at start (exit code "
                                  f"{process.returncode})" + (f": {viewer.last_words()}"
                                                              if viewer.last_words() else ""))
            if time.monotonic() > deadline:
                _terminate(process)
                raise ViewerError(f"the rerun viewer did not listen on {VIEWER_BIND_IP}:{port} "
                                  f"within {STARTUP_TIMEOUT_S:g} s")
            time.sleep(0.1)
    except KeyboardInterrupt:
        _terminate(process)
        raise
    return viewer


def _terminate(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            process.kill()


__all__ = ["VIEWER_BIND_IP", "ViewerError", "Viewer", "display_problem", "find_viewer_executable",
           "viewer_command", "viewer_url", "free_port", "check_can_spawn", "spawn_viewer"]
