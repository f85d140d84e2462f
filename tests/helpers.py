"""Helpers shared by the test files and ``bench/reliability_tally.py`` (one copy of each).

Test files and the bench scripts import them one way only, ``from tests.helpers import ...``
(and ``tests.simvitro_fixture``, ``tests.trust_corpus`` likewise): pytest's ``pythonpath = ["."]``
puts the repository root on ``sys.path`` (``.ci/run`` runs pytest there too); a bench script puts
the root on ``sys.path`` itself. Expected values still come from independent sources (the
mcap library, the protobuf runtime, rerun's reader): these are readers and runners, never oracles
of kneerig's own numbers.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recordings import recording_format as rf
from recordings.reader import RecordingReader, read_header
from recordings.writer import flushlog_path
from kneerig.cli import main

REPO = Path(__file__).resolve().parents[1]
REFERENCE_PATH = REPO.parent / "shared" / "reference" / "loch1992.json"  # the paper's numbers
# the project's packages, in the order data flows (the foundation last)
STAGES = ("acquisition", "recordings", "reduction", "knee_model")
SOURCE_PACKAGES = (*STAGES, "kneerig")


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

# a small session for the damage tests: 2 series x 6 loads x 2 repeats at 50 Hz
SHORT = ["--rate", "50", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
         "--recovery-s", "0.5", "--repeats", "2", "--seed", "7"]
IDENTIFY = ["--window-s", "0.5", "1.5", "--baseline-s", "0.5"]
# 1 + 2 * (0.5 + 1.5 + 0.5) = 6 s of acquisition, flushes every 2 s
KILL_OPTS = ["--rate", "100", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
             "--recovery-s", "0.5", "--repeats", "1", "--loads", "0,5", "--series", "intact"]
DISK_OPTS = SHORT


# --------------------------------------------------------------------------------------------
# the command line: in-process and in a subprocess
# --------------------------------------------------------------------------------------------
def run(capsys, *argv: str) -> tuple[int, str, str]:
    """``kneerig.cli.main(argv)`` in-process: (exit code, stdout, stderr)."""
    code = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def cli(*argv) -> tuple[int, str, str]:
    """``kneerig.cli.main(argv)`` in-process without ``capsys`` (usable in session fixtures)."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def cli_result(*argv) -> subprocess.CompletedProcess:
    """:func:`cli` shaped like :func:`kneerig`'s result (``returncode``, ``stdout``, ``stderr``)."""
    code, out, err = cli(*argv)
    return subprocess.CompletedProcess([str(a) for a in argv], code, out, err)


def one_line_error(err: str) -> str:
    """The single line of ``err`` (fails on a traceback or more than one line)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def kneerig(*args, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """``python -m kneerig.cli ARGS`` in a subprocess from the repository root (text output)."""
    return subprocess.run([sys.executable, "-m", "kneerig.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, timeout=timeout, **kw)


def spawn(*args, **kw) -> subprocess.Popen:
    """``python -m kneerig.cli ARGS`` started in the background (pipes for stdout/stderr, text)."""
    return subprocess.Popen([sys.executable, "-m", "kneerig.cli", *map(str, args)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


# what a forked command finds imported: numpy, scipy, pandas, pyarrow, mcap, protobuf, kneerig's
# stages and main's parser (tests/forkserver_warm.py; rerun is left to the commands: it starts
# threads on import, and reads its log settings when it starts)
FORK_PRELOAD = ["tests.forkserver_warm"]


def _forkserver():
    import multiprocessing

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(FORK_PRELOAD)
    return ctx


def _console_child(argv: list[str], out_path: str, err_path: str, env: dict[str, str] | None,
                   cwd: str, rlimits: dict[int, tuple[int, int]]) -> None:
    """Body of a :class:`Forked` child: what ``python -m kneerig.cli ARGV`` does after its
    imports -- ``kneerig.cli.run()`` with ``sys.argv``, stdin from /dev/null, stdout/stderr to
    files, the interpreter's exit (threads joined, ``atexit`` handlers, streams flushed; an
    uncaught exception prints its traceback and exits 1)."""
    import resource
    import threading
    import traceback

    for which, limits in rlimits.items():
        resource.setrlimit(which, limits)
    os.chdir(cwd)
    if env is not None:
        os.environ.clear()
        os.environ.update(env)
    fd = os.open(os.devnull, os.O_RDONLY)
    os.dup2(fd, 0)
    os.close(fd)
    for num, path in ((1, out_path), (2, err_path)):
        fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        os.dup2(fd, num)
        os.close(fd)
    enc = sys.stdout.encoding if sys.stdout else "utf-8"
    # the interpreter's own streams, on the new fds (live until the child exits)
    sys.stdin = open(0, encoding=enc, closefd=False)  # noqa: SIM115
    sys.stdout = open(1, "w", encoding=enc, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", encoding=enc, errors="backslashreplace", closefd=False,  # noqa: SIM115
                      buffering=1)
    sys.argv = [str(REPO / "kneerig" / "cli.py"), *argv]
    from kneerig import cli as _cli

    try:
        _cli.run()
        code = 0
    except SystemExit as stop:
        if stop.code is None or isinstance(stop.code, int):
            code = stop.code or 0
        else:
            print(stop.code, file=sys.stderr)
            code = 1
    except BaseException:  # noqa: BLE001 -- what the interpreter does with an uncaught exception
        traceback.print_exc()
        code = 1
    with contextlib.suppress(Exception):
        threading._shutdown()  # type: ignore[attr-defined]  # join non-daemon threads
    _cli.exit_now(code & 0xFF)


class Forked:
    """``python -m kneerig.cli ARGS`` as a real process forked from a ``multiprocessing``
    forkserver that has numpy, scipy, mcap and kneerig imported: the interpreter start-up and
    imports are paid once per test worker, not per command, and the test process (threads,
    pytest's state) is never forked. Shaped like :class:`subprocess.Popen` with text output:
    ``pid``, ``poll``, ``wait``, ``send_signal``, ``terminate``, ``kill``, ``communicate``,
    ``returncode`` (negative: killed by that signal), and ``stdout``/``stderr`` readable while it
    runs (files, not pipes: a full pipe never blocks the child). stdin is /dev/null; ``env`` is
    the child's whole environment (default: this process's); ``rlimits`` maps a
    ``resource.RLIMIT_*`` to the (soft, hard) limits the child sets before it runs (they apply
    to its captured output too); ``capture=False`` sends the output to /dev/null.
    """

    def __init__(self, *args, env: dict[str, str] | None = None,
                 rlimits: dict[int, tuple[int, int]] | None = None, capture: bool = True) -> None:
        self.args = [str(a) for a in args]
        self._dir = tempfile.mkdtemp(prefix="kneerig-forked-") if capture else None
        if capture:
            out, err = os.path.join(self._dir, "out"), os.path.join(self._dir, "err")
            for path in (out, err):
                open(path, "wb").close()
            # read while the child runs, closed by communicate()
            self.stdout = open(out, encoding="utf-8", errors="replace")  # noqa: SIM115
            self.stderr = open(err, encoding="utf-8", errors="replace")  # noqa: SIM115
        else:
            out = err = os.devnull
            self.stdout, self.stderr = io.StringIO(), io.StringIO()
        self._proc = _forkserver().Process(
            target=_console_child,
            args=(self.args, out, err, dict(os.environ) if env is None else dict(env), str(REPO),
                  dict(rlimits or {})),
            daemon=True)
        self._proc.start()
        self.pid = self._proc.pid
        self.returncode: int | None = None

    @property
    def process(self):
        """The ``multiprocessing.Process`` (``.kill()``, ``.is_alive()``, ``.join()``,
        ``.exitcode``)."""
        return self._proc

    def poll(self) -> int | None:
        if self.returncode is None and not self._proc.is_alive():
            self._proc.join()
            self.returncode = self._proc.exitcode
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self.poll() is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        """Wait (``subprocess.TimeoutExpired`` after ``timeout``, the process left running), then
        the (stdout, stderr) text not read yet."""
        self.wait(timeout)
        texts = tuple(f.read() for f in (self.stdout, self.stderr))
        self._cleanup()
        return texts

    def _cleanup(self) -> None:
        for f in (getattr(self, "stdout", None), getattr(self, "stderr", None)):
            if f is not None:
                f.close()
        if getattr(self, "_dir", None):
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __del__(self) -> None:
        self._cleanup()


def mount_tmpfs(directory: Path, size: str) -> bool:
    """Mount a ``size`` tmpfs (e.g. ``"64k"``) on ``directory`` (created): a disk that fills.
    False where that is not allowed (not root); ``umount -l`` it when done."""
    directory.mkdir(exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(directory)],
                       capture_output=True, timeout=30)
    return r.returncode == 0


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


def fork_run(*args, timeout: float = 300, env: dict[str, str] | None = None,
             rlimits: dict[int, tuple[int, int]] | None = None) -> subprocess.CompletedProcess:
    """:class:`Forked` run to the end, shaped like :func:`kneerig`'s result (``returncode``,
    ``stdout``, ``stderr``); ``subprocess.TimeoutExpired`` (the child killed) after ``timeout``."""
    proc = Forked(*args, env=env, rlimits=rlimits)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def fork_cli(*args):
    """``kneerig ARGS`` in a :class:`Forked` process, output discarded: its
    ``multiprocessing.Process`` (``.kill()`` sends SIGKILL, ``.is_alive()``, ``.join()``,
    ``.exitcode``)."""
    return Forked(*args, capture=False).process


# --------------------------------------------------------------------------------------------
# recordings, read with the mcap library and kneerig's reader
# --------------------------------------------------------------------------------------------
@dataclass
class ChunkInfo:
    start: int  # offset of the chunk record
    end: int  # offset just after it
    t0_ns: int
    t1_ns: int
    blocks: dict[str, int]
    samples: dict[str, int]


def chunk_table(path: Path) -> list[ChunkInfo]:
    """Per chunk of a complete file: offsets and sample/block counts, via the mcap library."""
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import breakup_chunk

    sample_block, _ = rf.message_classes()
    data = path.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    out = []
    for ci in summary.chunk_indexes:
        body = data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        blocks = {t: 0 for t in rf.SAMPLE_TOPICS}
        samples = {t: 0 for t in rf.SAMPLE_TOPICS}
        for rec in breakup_chunk(chunk, validate_crc=True):
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            if isinstance(rec, Message) and topics[rec.channel_id] in rf.SAMPLE_TOPICS:
                msg = sample_block()
                msg.ParseFromString(rec.data)
                blocks[topics[rec.channel_id]] += 1
                samples[topics[rec.channel_id]] += msg.n_samples
        out.append(ChunkInfo(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length,
                             ci.message_start_time, ci.message_end_time, blocks, samples))
    return out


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


def log_lines(path: Path) -> list[dict]:
    """The flush log of a recording in progress (a line being written at a kill ends it)."""
    log = flushlog_path(path)
    if not log.exists():
        return []
    lines = []
    for text in log.read_text().splitlines():
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError:  # a line being written at the kill
            break
    return lines


def flush_points(full: Path) -> list[int]:
    """Cumulative ISL samples at each flush of the completed session (0 = the start flush)."""
    pts, total = [0], 0
    for c in chunk_table(full):
        total += c.samples[rf.TOPIC_ISL]
        pts.append(total)
    return sorted(set(pts))


# --------------------------------------------------------------------------------------------
# knees and rerun files
# --------------------------------------------------------------------------------------------
def true_creep_crossings(path: Path, *, window_s: float, threshold: float = 0.01,
                         series: str = "intact") -> list[tuple[float, int, float]]:
    """``(t_load, dof, t_crossing)`` (s from the session start) for every applied load of
    ``series``: when the loaded dof's TRUE creep rate first falls below ``threshold`` (mm/s or
    deg/s) within ``window_s`` of the load. The rate comes from ``simulation_truth`` alone (the
    creep model's steps: preload, each load and removal, K^-1 of the actual wrench times its
    compliance scale), the oracle of the live view's settled marker."""
    from kneerig.conventions import DEG_PER_RAD
    from recordings.reader import scan_recording

    h = read_header(path, include_simulation_truth=True)
    tr, start = h.simulation_truth, h.session_start_ns
    _rep, events = scan_recording(path)
    K = np.array(tr["K_joint_rad"][series])
    a = np.array(tr["noise"]["creep"]["amplitudes"])
    tau = np.array(tr["noise"]["creep"]["time_constants_s"])
    draws = {(x["series"], x["load_index"], x["repeat"]): x for x in tr["loads"]}
    steps = [(0.0, np.linalg.solve(K, np.array(tr["preload_wrench_femoral"])))]  # q_unloaded -> 0
    target, applied = np.zeros(6), []
    for ev in events:
        t = (ev.t_ns - start) / 1e9
        if ev.kind == "load_applied" and ev.series == series:
            x = draws[(ev.series, ev.load_index, ev.repeat)]
            new = x["compliance_scale"] * np.linalg.solve(K, np.array(x["actual_wrench"]))
            steps.append((t, new - target))
            target = new
            applied.append((t, ev.load_index))
        elif ev.kind == "load_removed" and ev.series == series:
            steps.append((t, -target))
            target = np.zeros(6)
    out = []
    for t0, d in applied:
        grid = np.arange(t0, t0 + window_s, 1e-3)
        rate = np.zeros_like(grid)
        for ts, dq in steps:
            on = grid >= ts
            rate[on] += sum(a[i] * dq[d] / tau[i] * np.exp(-(grid[on] - ts) / tau[i])
                            for i in range(a.size))
        rate *= DEG_PER_RAD if d >= 3 else 1.0
        out.append((t0, d, float(grid[np.flatnonzero(np.abs(rate) < threshold)[0]])))
    return out


def scale_balanced_error(K: np.ndarray, K_true: np.ndarray) -> float:
    """Relative Frobenius error after scaling each DOF to unit true diagonal stiffness:
    ``||D (K - K_true) D||_F / ||D K_true D||_F`` with ``D = diag(K_true)^(-1/2)``, so that
    N/mm and N mm/rad entries weigh alike."""
    d = 1.0 / np.sqrt(np.diag(K_true))
    return float(np.linalg.norm(d[:, None] * (K - K_true) * d) / np.linalg.norm(d[:, None] * K_true * d))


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
    code, _o, err = cli("simulate", "--out", out, "--rate", "1000", "--settle-s", "5",
                        "--baseline-s", "1", "--hold-s", hold_s, "--recovery-s", "2", "--repeats",
                        "1", "--series", "intact", "--loads", loads, "--seed", str(seed), *extra)
    assert code == 0, err
    code, _o, err = cli("follow", out, "--save", rrd)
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


def rrd_timed(entities, entity, name="Scalars:scalars"):
    """(times_s (n,), values list) of component ``name`` on ``entity`` of a :func:`read_rrd`
    result, over the ``time`` timeline, sorted by time (static rows skipped)."""
    import numpy as np

    ts, vals = [], []
    for static, rb in entities[entity]:
        if static or name not in rb.schema.names or "time" not in rb.schema.names:
            continue
        ts.append(np.asarray(rb.column("time").cast("int64").to_numpy(zero_copy_only=False)))
        vals += rb.column(name).to_pylist()
    t = np.concatenate(ts) / 1e9
    order = np.argsort(t, kind="stable")
    return t[order], [vals[i] for i in order]


def read_rrd(path):
    """entity path -> list of (static, pyarrow.RecordBatch), via ``rerun.chunk.RrdReader``."""
    from rerun.chunk import RrdReader

    out = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        out[chunk.entity_path].append((chunk.is_static, chunk.to_record_batch()))
    return out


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
