"""Helpers shared by the test files and ``bench/reliability_tally.py`` (one copy of each).

Test files import them as ``from tests.helpers import ...``; the bench script puts ``tests/`` on
``sys.path`` and imports ``helpers``. Expected values still come from independent sources (the
mcap library, the protobuf runtime, rerun's reader): these are readers and runners, never oracles
of kneerig's own numbers.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from collections import defaultdict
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


def _cli_exit(argv: list[str]) -> None:
    """Body of a :func:`fork_cli` child: the command line, output discarded, its exit code."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    sys.exit(main(argv))


def fork_cli(*args):
    """``kneerig ARGS`` in a new process forked from a server that has kneerig imported
    (``multiprocessing`` forkserver: no interpreter start-up per process, and no fork of the
    multithreaded test process). A real process: ``.kill()`` sends SIGKILL; output discarded.
    """
    import multiprocessing

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["tests.helpers"])
    proc = ctx.Process(target=_cli_exit, args=([str(a) for a in args],), daemon=True)
    proc.start()
    return proc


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
