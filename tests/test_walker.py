"""recordings.walker's look-ahead decompression: the same records and the same damage as the
walker decompressing each chunk itself, on intact and damaged files; its thread is gone after."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from recordings import walker
from recordings.walker import WalkState, walk_records
from kneerig.cli import main
from tests.helpers import SHORT, chunk_table


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("walk") / "small.mcap"
    assert main(["simulate", "--out", str(path), *SHORT]) == 0
    return path


def _walk(path: Path, *, validate_crcs: bool = True) -> tuple[list, list]:
    state = WalkState()
    items = []
    for op, record in walk_records(path, state, validate_crcs=validate_crcs):
        data = getattr(record, "data", None)
        items.append((op, getattr(record, "log_time", None), bytes(data) if data is not None else None))
    damage = [(d.kind, d.offset, d.end, d.detail) for d in state.damage]
    return items, damage


def _variants(rec: Path, tmp: Path) -> list[Path]:
    data = rec.read_bytes()
    table = chunk_table(rec)
    mid = table[len(table) // 2]
    out = {"intact": data}
    flipped = bytearray(data)
    flipped[(mid.start + mid.end) // 2] ^= 0xFF  # inside a chunk's compressed records
    out["flipped"] = bytes(flipped)
    out["garbage"] = data[:mid.start] + b"\x77" * 300 + data[mid.start:]
    out["cut"] = data[:(mid.start + mid.end) // 2]
    bad_len = bytearray(data)
    bad_len[mid.start + 1:mid.start + 9] = (10**12).to_bytes(8, "little")
    out["bad_length"] = bytes(bad_len)
    paths = []
    for name, content in out.items():
        p = tmp / f"{name}.mcap"
        p.write_bytes(content)
        paths.append(p)
    return paths


@pytest.mark.parametrize("validate_crcs", [True, False])
def test_look_ahead_reads_what_the_walker_reads_alone(rec, tmp_path, monkeypatch, validate_crcs):
    jobs = []
    real = walker._inflate_all

    def counted(batch):
        jobs.append(len(batch))
        return real(batch)

    for path in _variants(rec, tmp_path):
        with monkeypatch.context() as m:
            m.setattr(walker._Inflater, "MIN_FILE_BYTES", 1 << 62)  # no look-ahead
            alone = _walk(path, validate_crcs=validate_crcs)
        with monkeypatch.context() as m:
            m.setattr(walker._Inflater, "MIN_FILE_BYTES", 0)
            m.setattr(walker._Inflater, "BATCH_BYTES", 20_000)  # several chunks a job, many jobs
            m.setattr(walker, "_inflate_all", counted)
            n_jobs = len(jobs)
            ahead = _walk(path, validate_crcs=validate_crcs)
        assert ahead == alone, path.name
        assert len(jobs) - n_jobs > 3, path.name  # the look-ahead did decompress chunks
        assert alone[0], path.name
    assert not [t for t in threading.enumerate() if t.name.startswith("kneerig-inflate")]
    damaged = [p for p in _variants(rec, tmp_path) if p.stem != "intact"]
    assert all(_walk(p)[1] for p in damaged)  # every variant is damage the walker reports


def test_an_abandoned_walk_stops_the_thread(rec, monkeypatch):
    monkeypatch.setattr(walker._Inflater, "MIN_FILE_BYTES", 0)
    monkeypatch.setattr(walker._Inflater, "BATCH_BYTES", 20_000)
    it = walk_records(rec, WalkState())
    next(it), next(it), next(it)
    it.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("kneerig-inflate")]
