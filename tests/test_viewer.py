"""kneerig.viewer and the rerun viewer commands (``replay --spawn``, ``--serve``): no hangs,
no tracebacks, localhost only. The commands run as real processes of the console script
(``kneerig.testing.start``) with a timeout as a hang guard (not a benchmark); a fake ``rerun``
executable on PATH stands in for a viewer that closes or never answers.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from kneerig.testing import Process, start
from tests.helpers import refused, wait_idle

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- viewer: no hangs
FAKE_VIEWER = textwrap.dedent("""\
    #!{python}
    # stands in for the rerun viewer: listens where told, never answers gRPC, closes once the
    # file FAKE_VIEWER_CLOSE names exists (or after 60 s); with FAKE_VIEWER_EXIT_AFTER_PROBE, it
    # exits as soon as the command has seen it listening (as a viewer without a usable display)
    import os, socket, sys, time
    a = sys.argv
    port, bind = int(a[a.index("--port") + 1]), a[a.index("--bind") + 1]
    open(os.environ["FAKE_VIEWER_PIDS"], "a").write(f"{{os.getpid()}} {{bind}}\\n")
    s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((bind, port)); s.listen(8)
    if os.environ.get("FAKE_VIEWER_EXIT_AFTER_PROBE"):
        s.accept()[0].close(); s.close()
        print("Error: the fake viewer could not open a window", file=sys.stderr)
        sys.exit(3)
    close, end = os.environ.get("FAKE_VIEWER_CLOSE", ""), time.monotonic() + 60
    while not (close and os.path.exists(close)) and time.monotonic() < end:
        time.sleep(0.02)
    print("Error: the fake viewer was closed", file=sys.stderr)
    sys.exit(3)
""")


@pytest.fixture
def fake_viewer(tmp_path):
    """A PATH whose ``rerun`` is the fake viewer; its processes are killed afterwards."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    exe = bin_dir / "rerun"
    exe.write_text(FAKE_VIEWER.format(python=sys.executable))
    exe.chmod(0o755)
    pids = tmp_path / "viewer.pids"
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
               DISPLAY=":0", FAKE_VIEWER_PIDS=str(pids))
    yield env, pids
    if pids.exists():
        for line in pids.read_text().splitlines():
            try:
                os.kill(int(line.split()[0]), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass


def test_spawn_without_display_is_one_line_within_seconds(small_recording):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = start("replay", small_recording, "--spawn", env=env).result(timeout=30)  # hang guard
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "needs a display" in lines[0] and "DISPLAY" in lines[0]


def test_no_viewer_executable_is_one_line(monkeypatch, small_recording):
    from kneerig import viewer

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(viewer, "find_viewer_executable", lambda: None)
    refused(["replay", str(small_recording), "--spawn"], "no rerun viewer executable")


def test_display_rule():
    from kneerig.viewer import display_problem

    assert display_problem({}, "linux") is not None
    assert display_problem({"DISPLAY": ":0"}, "linux") is None
    assert display_problem({"WAYLAND_DISPLAY": "wayland-0"}, "linux") is None
    assert display_problem({}, "darwin") is None


def test_viewer_command_binds_localhost_with_flags_of_the_installed_rerun():
    from kneerig.viewer import find_viewer_executable, viewer_command, viewer_url

    cmd = viewer_command("rerun", 12345)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert cmd[cmd.index("--port") + 1] == "12345"
    assert viewer_url(12345) == "rerun+http://127.0.0.1:12345/proxy"
    exe = find_viewer_executable()
    if exe is None:
        pytest.skip("no rerun executable")
    helptext = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60).stdout
    for flag in ("--bind", "--port", "--memory-limit", "--expect-data-soon"):
        assert flag in helptext, flag


def test_closed_viewer_ends_the_command_in_one_line(fake_viewer, small_recording):
    env, pids = fake_viewer
    close = pids.with_name("close-the-viewer")
    proc = start("replay", small_recording, "--spawn", env=dict(env, FAKE_VIEWER_CLOSE=str(close)))
    try:
        deadline = time.monotonic() + 60  # hang guard
        # the viewer closes while the command streams to it (or waits for it to take the data)
        while "streaming" not in _peek(proc) and proc.poll() is None:
            assert time.monotonic() < deadline, _peek(proc)
            time.sleep(0.02)
        close.touch()
        code, _out, err = proc.result(timeout=60)  # hang guard
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    err = proc._peeked + err
    lines = err.strip().splitlines()
    assert code == 1, err
    assert lines[-1].startswith("kneerig: error: the rerun viewer closed (exit code 3)"), err
    assert "Traceback" not in err and "ERROR" not in err, err  # no rerun log
    assert pids.read_text().split()[1] == "127.0.0.1"  # the viewer was told to bind localhost


@pytest.mark.parametrize("command", [["replay", "{rec}", "--spawn"],
                                     ["simulate", "--out", "{out}", "--live", "spawn"]],
                         ids=["replay --spawn", "simulate --live spawn"])
def test_viewer_that_exits_once_listening_ends_the_command_before_it_streams(
        fake_viewer, small_recording, tmp_path, command):
    """The viewer listens and then exits before the command connects (a real one without a
    usable display can): the command says so in one line, exit 1, before it says it streams.
    (Without the connection waited for in slices, rerun's call blocks for seconds against the
    dead port, the command prints "streaming ..." and only then fails.)"""
    env, pids = fake_viewer
    out = tmp_path / "live.mcap"
    args = [a.format(rec=small_recording, out=out) for a in command]
    proc = start(*args, env=dict(env, FAKE_VIEWER_EXIT_AFTER_PROBE="1")).result(timeout=60)  # hang guard
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("kneerig: error: the rerun viewer closed (exit code 3)"), lines
    assert "could not open a window" in lines[0]
    assert not out.exists()  # the live session refused before recording
    assert pids.read_text().split()[1] == "127.0.0.1"


def _listeners(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp*) listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:
                found.append(local.rsplit(":", 1)[0])
    return found


def _interrupt_when_listening(argv: list[str], port: int, env: dict[str, str]):
    proc = start(*argv, env=env)
    try:
        deadline = time.monotonic() + 60
        while not _listeners(port) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        listeners = _listeners(port)
        # let it reach its wait (streamed, serving until Ctrl-C: asleep, no CPU)
        assert wait_idle(proc.pid), ("the command never settled into its wait", _peek(proc))
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=20)  # hang guard
        return proc.returncode, err, listeners, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs /proc/net/tcp")
def test_serve_listens_on_localhost_only_and_ctrl_c_exits_130(small_recording):
    from kneerig.viewer import free_port

    port = free_port()
    code, err, listeners, _ = _interrupt_when_listening(
        ["replay", str(small_recording), "--serve", "--port", str(port)], port, dict(os.environ))
    assert listeners == ["0100007F"], listeners  # 127.0.0.1, and nothing on 0.0.0.0 or ::
    assert code == 130, err
    assert err.strip().splitlines()[-1] == "kneerig: interrupted"
    assert "0.0.0.0" not in err


def test_ctrl_c_while_waiting_on_a_silent_viewer_exits_130(fake_viewer, small_recording):
    env, _ = fake_viewer
    proc = start("replay", small_recording, "--spawn", env=env)
    try:
        deadline = time.monotonic() + 60
        while "streaming" not in _peek(proc) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        # waiting on the viewer that never answers (asleep, no CPU), as a user who gives up sees it
        assert wait_idle(proc.pid), ("the command never settled into its wait", _peek(proc))
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)  # hang guard: SIGINT must not be ignored
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    err = getattr(proc, "_peeked", "") + err
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "kneerig: interrupted"


def _peek(proc: Process) -> str:
    """Non-blocking read of what the process wrote to stderr so far."""
    import select

    out = getattr(proc, "_peeked", "")
    while select.select([proc.stderr], [], [], 0)[0]:
        chunk = os.read(proc.stderr.fileno(), 4096).decode("utf-8", "replace")
        if not chunk:
            break
        out += chunk
    proc._peeked = out  # type: ignore[attr-defined]
    return out


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="xvfb-run not installed")
def test_real_viewer_under_xvfb_binds_localhost():  # pragma: no cover - needs Xvfb
    script = ("from kneerig.viewer import spawn_viewer, _terminate\n"
              "v = spawn_viewer()\n"
              "print(v.port, flush=True)\n"
              "import time; time.sleep(1)\n"
              "from tests.test_viewer import _listeners\n"
              "print(','.join(_listeners(v.port)), flush=True)\n"
              "_terminate(v.process)\n")
    proc = subprocess.run(["xvfb-run", "-a", sys.executable, "-c", script], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    port, listeners = proc.stdout.split()[:2]
    assert listeners.split(",") == ["0100007F"], (port, listeners)


def test_real_viewer_that_cannot_open_a_window_is_one_line(small_recording):
    """The installed rerun viewer, started with our flags, on a display that does not exist:
    it exits at once, and so does the command (one line, no hang)."""
    from kneerig.viewer import find_viewer_executable

    if find_viewer_executable() is None:
        pytest.skip("no rerun executable")
    env = dict(os.environ, DISPLAY=":987")
    env.pop("WAYLAND_DISPLAY", None)
    proc = start("replay", small_recording, "--spawn", env=env).result(timeout=60)  # hang guard
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr
    # it may die before it listens ("exited at start"), after it listens ("closed ... before",
    # before the command streams: test_viewer_that_exits_once_listening_...), or after it took
    # the connection ("streaming to ..." first, truthfully, then "closed ... before")
    if len(lines) == 2:
        assert lines[0].startswith("streaming to a rerun viewer on rerun+http://127.0.0.1:"), lines
        lines = lines[1:]
    assert len(lines) == 1 and lines[0].startswith("kneerig: error: the rerun viewer "), lines
    assert "X server" in lines[0] or "display" in lines[0].lower()
    assert "unexpected argument" not in lines[0]  # --bind/--port were accepted


def test_spawned_viewer_runs_with_rerun_analytics_off(tmp_path):
    """No telemetry: the environment kneerig gives the viewer has rerun's analytics disabled, as
    the rerun executable itself reports it (`rerun analytics config`), and leaves the user's own
    rerun settings alone."""
    import json
    import shutil
    import subprocess

    from kneerig.viewer import no_telemetry_env

    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("no rerun executable")
    home_cfg = tmp_path / "user-config"
    env = no_telemetry_env({**os.environ, "XDG_CONFIG_HOME": str(home_cfg)})
    assert env["XDG_CONFIG_HOME"] != str(home_cfg)
    out = subprocess.run([exe, "analytics", "config"], env=env, capture_output=True, text=True,
                         timeout=60, stdin=subprocess.DEVNULL)
    doc = json.loads(out.stdout[out.stdout.index("{"):out.stdout.rindex("}") + 1])
    assert doc["analytics_enabled"] is False, out.stdout
    assert not home_cfg.exists()


def test_viewer_closing_before_the_stream_starts_is_its_error_not_an_interrupt(monkeypatch, tmp_path):
    """CI saw `replay --spawn` on a dead display print "kneerig: interrupted" (exit 130): the
    watchdog's interrupt landed on the status line printed between start_watchdog() and the
    body. Here the watchdog fires inside start_watchdog(), the earliest point it can."""
    import _thread

    import kneerig.viewer as viewer_mod
    from kneerig.errors import ViewerError
    from kneerig.viz import Target, open_stream

    class Fired:
        url = "rerun+http://127.0.0.1:9/proxy"  # nothing listens (discard port)
        watchdog_fired = False

        def connect(self, rec, *, blueprint=None):  # as the real one, without its waiting
            rec.set_sinks(rr.GrpcSink(self.url), default_blueprint=blueprint)

        def start_watchdog(self):
            self.watchdog_fired = True
            _thread.interrupt_main()

        closed_early = property(lambda self: self.watchdog_fired)

        def closed_error(self):
            return ViewerError("the rerun viewer closed (exit code 1) before everything was sent")

        def stop_watchdog(self):
            pass

        def disconnect(self, rec, sent):
            rec.disconnect()

    import rerun as rr

    monkeypatch.setattr(viewer_mod, "spawn_viewer", lambda: Fired())
    # the stream goes to a file instead of the (absent) viewer's gRPC port: no connection wait
    monkeypatch.setattr(rr, "GrpcSink", lambda url: rr.FileSink(str(tmp_path / "x.rrd")))
    try:
        with pytest.raises(ViewerError, match="viewer closed"):
            with open_stream(Target("spawn")):
                end = time.monotonic() + 10  # the body would run here; the interrupt comes
                while time.monotonic() < end:  # first (however long the main thread waits for
                    time.sleep(0.001)          # its turn: a busy loop could end before it)
    except KeyboardInterrupt:
        pytest.fail("the watchdog's interrupt escaped as Ctrl-C")


@pytest.mark.parametrize("ending", ["viewer exits", "ctrl-c", "the call fails"])
def test_a_connection_that_never_reaches_the_viewer_unregisters_reruns_exit_flush(monkeypatch,
                                                                                   ending):
    """Viewer.connect waits for rerun's set_sinks in slices: whatever ends that wait early (the
    viewer exits, Ctrl-C, the call itself raises), the error propagates and rerun's at-exit
    flush, which would wait for the viewer for seconds, is unregistered; the connection that
    succeeds leaves it registered."""
    import _thread
    import tempfile
    import threading

    import rerun as rr

    import kneerig.viewer as viewer_mod
    from kneerig.errors import ViewerError

    monkeypatch.setattr(viewer_mod, "FLUSH_SLICE_S", 0.01)
    unregistered = []
    monkeypatch.setattr(rr, "unregister_shutdown", lambda: unregistered.append(1))
    release = threading.Event()

    class Rec:
        def set_sinks(self, *sinks, default_blueprint=None):
            if ending == "the call fails":
                raise RuntimeError("the sink refused")
            if ending == "connects":
                return
            release.wait(30)  # blocks as against a dead port

    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        viewer = viewer_mod.Viewer(process=alive, port=9, log=tempfile.TemporaryFile())
        if ending == "viewer exits":
            alive.kill()
            alive.wait()
            with pytest.raises(ViewerError, match="closed"):
                viewer.connect(Rec())
        elif ending == "ctrl-c":
            threading.Timer(0.05, _thread.interrupt_main).start()
            with pytest.raises(KeyboardInterrupt):
                viewer.connect(Rec())
        else:
            with pytest.raises(RuntimeError, match="the sink refused"):
                viewer.connect(Rec())
        assert unregistered == [1]
        ending = "connects"
        unregistered.clear()
        viewer.connect(Rec())
        assert unregistered == []
    finally:
        release.set()
        alive.kill()
        alive.wait()
