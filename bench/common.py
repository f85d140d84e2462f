"""What the bench scripts and the tests share: small session options and independent readers.

The readers take recordings apart with the mcap library, kneerig's reader and rerun's own reader,
and compute the truth of a simulated session from its ``simulation_truth`` record: they read and
count, and are never oracles of kneerig's own numbers. Tests import them as ``bench.common``
(pytest puts the repository root on ``sys.path``); a bench script puts the root there itself.
"""

from __future__ import annotations

import io
import json
import subprocess
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recordings import recording_format as rf
from recordings.reader import read_header
from recordings.writer import flushlog_path

# a small session for the damage tests: 2 series x 6 loads x 2 repeats at 50 Hz
SHORT = ["--rate", "50", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
         "--recovery-s", "0.5", "--repeats", "2", "--seed", "7"]
IDENTIFY = ["--window-s", "0.5", "1.5", "--baseline-s", "0.5"]
# 1 + 2 * (0.5 + 1.5 + 0.5) = 6 s of acquisition, flushes every 2 s
KILL_OPTS = ["--rate", "100", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
             "--recovery-s", "0.5", "--repeats", "1", "--loads", "0,5", "--series", "intact"]
DISK_OPTS = SHORT


def mount_tmpfs(directory: Path, size: str) -> bool:
    """Mount a ``size`` tmpfs (e.g. ``"64k"``) on ``directory`` (created): a disk that fills.
    False where that is not allowed (not root); ``umount -l`` it when done."""
    directory.mkdir(exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(directory)],
                       capture_output=True, timeout=30)
    return r.returncode == 0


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


def true_creep_crossings(path: Path, *, window_s: float, threshold: float = 0.01,
                         series: str = "intact") -> list[tuple[float, int, float]]:
    """``(t_load, dof, t_crossing)`` (s from the session start) for every applied load of
    ``series``: when the loaded dof's TRUE creep rate first falls below ``threshold`` (mm/s or
    deg/s) within ``window_s`` of the load. The rate comes from ``simulation_truth`` alone (the
    creep model's steps: preload, each load and removal, K^-1 of the actual wrench times its
    compliance scale), the oracle of the live view's settled marker."""
    from kneerig.conventions import DEG_PER_RAD
    from recordings.reader import read_events

    h = read_header(path, include_simulation_truth=True)
    tr, start = h.simulation_truth, h.session_start_ns
    _rep, events = read_events(path)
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
