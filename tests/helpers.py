"""Helpers shared by the test files: a test imports them as ``from tests.helpers import ...``.

Commands run one of two ways, both imported from :mod:`kneerig.testing`: ``run`` (in this
process) and ``start`` (a real process of the ``kneerig`` console script); the README's
development section says which to use when. The rest are readers and process probes;
expected values still come from independent sources (the mcap library, the protobuf runtime,
rerun's reader, :mod:`bench.common`), never from kneerig's own numbers.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bench.common import read_rrd, rrd_timed, true_creep_crossings
from kneerig.testing import REPO, run
from recordings import recording_format as rf
from recordings.reader import RecordingReader, read_header

REFERENCE_PATH = REPO.parent / "shared" / "reference" / "loch1992.json"  # the paper's numbers
# the project's packages, in the order data flows (the foundation last)
STAGES = ("acquisition", "recordings", "reduction", "knee_model")
SOURCE_PACKAGES = (*STAGES, "kneerig")
# a 6 s session: one series, one load, at 100 Hz (the ``small_recording`` fixture)
SMALL_SESSION = ["--rate", "100", "--series", "intact", "--loads", "0", "--repeats", "1",
                 "--settle-s", "1", "--baseline-s", "1", "--hold-s", "2", "--recovery-s", "1"]


def imports_in(path: Path) -> list[tuple[str, int, bool]]:
    """``(top-level package, line, at module level)`` of every absolute import in ``path``, read
    with ``ast`` (imports inside functions included)."""
    import ast

    tree = ast.parse(Path(path).read_text(), filename=str(path))
    module_level = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found += [(name.split(".")[0], node.lineno, id(node) in module_level) for name in names]
    return found


def refused(argv: list, *fragments: str) -> str:
    """``kneerig ARGV`` (in-process) ends with exit 2 and exactly one stderr line containing
    every fragment (case-insensitive); that line."""
    code, _out, err = run(*argv)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (argv, code, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment.lower() in lines[0].lower(), (fragment, lines[0])
    return lines[0]


def one_line_error(err: str) -> str:
    """The single line of ``err`` (fails on a traceback or more than one line)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def stop_when(proc, ready: Callable[[], bool], *, timeout: float = 30.0,
              what: str = "the command never reached the point to stop it at") -> None:
    """Poll ``ready()`` and freeze ``proc`` (SIGSTOP) the first time it is true, returning once
    the process is stopped (or gone); the process ending first fails with its output,
    ``timeout`` seconds without it fails with ``what``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if ready():
            proc.send_signal(signal.SIGSTOP)
            wait_stopped(proc.pid)
            return
        assert proc.poll() is None, proc.communicate(timeout=30)
        time.sleep(0.002)
    raise AssertionError(what)


def _stat_fields(pid: int) -> list[str] | None:
    """The fields of ``/proc/PID/stat`` after the command name (None once the process is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def process_state(pid: int) -> str | None:
    """The kernel's one-letter state of ``pid`` (``R``, ``S`` waiting, ``T`` stopped, ``Z``
    ...), None once it is gone."""
    fields = _stat_fields(pid)
    return fields[0] if fields else None


def cpu_ticks(pid: int) -> int:
    """User + system CPU time of ``pid`` (all its threads) in clock ticks (0 once it is gone)."""
    fields = _stat_fields(pid)
    return int(fields[11]) + int(fields[12]) if fields else 0


def threads_of(pid: int | str) -> list[tuple[str, str]]:
    """(name, one-letter state) of each thread of ``pid`` (or ``"self"``), from
    ``/proc/PID/task/TID/stat``; empty once the process is gone."""
    threads = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return threads
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/stat") as f:
                text = f.read()
            name, rest = text[text.index("(") + 1:].rsplit(")", 1)
            threads.append((name, rest.split()[0]))
        except (OSError, ValueError, IndexError):  # the thread ended meanwhile
            pass
    return threads


def has_open(pid: int, directory: Path) -> bool:
    """Whether ``pid`` has a file under ``directory`` open (``/proc/PID/fd``): a command that
    started reading its inputs, past its interpreter's start-up."""
    prefix = str(Path(directory).resolve()) + os.sep
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}").startswith(prefix):
                return True
        except OSError:  # closed meanwhile
            pass
    return False


def wait_stopped(pid: int, *, timeout: float = 30.0) -> None:
    """Wait until a SIGSTOP sent to ``pid`` has taken effect in every thread (a signal is
    delivered when a thread next runs: on a loaded machine some milliseconds later) or the
    process is gone."""
    t_end = time.monotonic() + timeout
    while any(state not in ("T", "t", "Z", "X") for _name, state in threads_of(pid)):
        assert time.monotonic() < t_end, f"process {pid} did not stop"
        time.sleep(0.001)


def wait_idle(pid: int, *, quiet_s: float = 0.3, timeout: float = 10.0) -> bool:
    """Wait until ``pid`` waits: its main thread asleep (``S``) and no CPU used by any of its
    threads for ``quiet_s`` seconds. False if that was not seen within ``timeout`` or the
    process ended first."""
    t_end = time.monotonic() + timeout
    last, since = cpu_ticks(pid), time.monotonic()
    while time.monotonic() < t_end:
        time.sleep(0.05)
        state, ticks = process_state(pid), cpu_ticks(pid)
        if state is None or state in ("Z", "X"):
            return False
        if ticks != last or state != "S":
            last, since = ticks, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return True
    return False


def samples_of(path: Path) -> dict[str, np.ndarray]:
    """topic -> every sample's volts ``(n, n_channels)``, in file order, via kneerig's reader."""
    got: dict[str, list] = {t: [] for t in rf.SAMPLE_TOPICS}
    for item in RecordingReader(path):
        if isinstance(item, tuple):
            got[item[0]].append(item[1].volts)
    return {t: (np.concatenate(v) if v else np.empty((0, 6))) for t, v in got.items()}


def read_truth(path: Path) -> dict:
    """The simulator's ``simulation_truth`` record, read with the mcap library."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        for m in make_reader(fh).iter_metadata():
            if m.name == rf.METADATA_SIMULATION_TRUTH:
                return json.loads(m.metadata["json"])
    raise AssertionError("no simulation_truth record")


def write_modified(src: Path, dst: Path, *, edit=None, drop=lambda topic, block: False,
                   sequence=lambda topic, block: block.sequence) -> None:
    """Rewrite ``src`` through kneerig's writer, editing block volts or sequence numbers, or
    dropping blocks (``edit``, ``drop``, ``sequence``: functions of (topic, block))."""
    from recordings.writer import RecordingWriter

    hdr = read_header(src, include_simulation_truth=True)
    spec = {t: (hdr.channels[t].device, hdr.channels[t].channel_names, hdr.channels[t].units)
            for t in rf.SAMPLE_TOPICS}
    w = RecordingWriter(dst, channels=spec)
    w.open(session=hdr.session, calibration=hdr.calibration, simulation_truth=hdr.simulation_truth,
           overwrite=True)
    for item in RecordingReader(src):
        if isinstance(item, rf.ProtocolEvent):
            w.write_event(item)
        elif isinstance(item, tuple):
            topic, b = item
            if drop(topic, b):
                continue
            v = b.volts if edit is None else edit(topic, b)
            w.write_block(topic, sequence=sequence(topic, b), t0_ns=b.t0_ns, period_ns=b.period_ns, volts=v)
            w.maybe_flush(b.t0_ns)
    w.close()


def random_spd(seed: int) -> np.ndarray:
    """A random knee-like SPD stiffness in N, mm, rad (diagonal scales like the paper's)."""
    rng = np.random.default_rng(seed)
    scale = np.array([25.0, 35.0, 100.0, 4e5, 5e4, 4e4]) ** 0.5
    A = rng.standard_normal((6, 6)) * 0.35 + np.eye(6)
    S = A @ A.T + 0.3 * np.eye(6)
    return S * np.outer(scale, scale)


def settled_vs_truth(tmp_path: Path, loads: str, seed: int, *extra: str,
                     hold_s: float = 14.0) -> list[tuple[int, float, float, float]]:
    """Simulate one intact series at 1 kHz (``hold_s`` holds), ``follow --save`` it, and pair
    each load's one settled marker with the true crossing of the threshold (0.01 mm/s or
    deg/s) by the loaded dof's creep rate from simulation_truth (:func:`true_creep_crossings`).
    Returns ``[(dof, t_load, marker, crossing)]`` in load order."""
    out, rrd = tmp_path / "c.mcap", tmp_path / "c.rrd"
    code, _o, err = run("simulate", "--out", out, "--rate", "1000", "--settle-s", "5",
                        "--baseline-s", "1", "--hold-s", hold_s, "--recovery-s", "2", "--repeats",
                        "1", "--series", "intact", "--loads", loads, "--seed", str(seed), *extra)
    assert code == 0, err
    code, _o, err = run("follow", out, "--save", rrd)
    assert code == 0, err
    e = read_rrd(rrd)
    marks = []
    for g in ("/timeseries/q/translation_mm/settled", "/timeseries/q/rotation_deg/settled"):
        if any(not static for static, _rb in e.get(g, [])):
            marks += list(rrd_timed(e, g)[0])
    rows = []
    for t0, d, crossing in true_creep_crossings(out, window_s=hold_s):
        m = [x for x in marks if t0 < x < t0 + hold_s]
        assert len(m) == 1, (d, m)
        rows.append((d, t0, m[0], crossing))
    return rows


def edit_bytes(data: bytes, edits) -> bytes:
    """``data`` after ``edits``, each ``(kind, frac, arg)`` at position ``frac`` of the current
    length: ``flip`` (XOR the byte there with ``arg[0]``, or 1), ``truncate`` (cut there),
    ``delete`` (``len(arg)`` bytes from there) or ``insert`` (``arg`` there; at the end too)."""
    b = bytearray(data)
    for kind, frac, arg in edits:
        pos = min(int(frac * len(b)), len(b))
        if kind == "flip" and b:
            b[min(pos, len(b) - 1)] ^= arg[0] or 1
        elif kind == "truncate":
            del b[pos:]
        elif kind == "delete":
            del b[pos:pos + len(arg)]
        elif kind == "insert":
            b[pos:pos] = arg
    return bytes(b)
