"""Studies: catalog (summary + metadata only), batch identify on three executors, study tables.

A cohort of 4 specimens (the paper's knee scaled) x 2 seeds of tiny recordings (20 Hz, 3 s
holds) plus one damaged (truncated) recording. Expected values come from independent sources:
hashlib, the simulator's options, the result documents read with json, numpy and scipy.stats.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import multiprocessing
import os
import shutil
import socket
import struct
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from kneerig.knee import paper_reference
from kneerig.testing import run

REPO = Path(__file__).resolve().parents[1]
SIM = ["--rate", "20", "--settle-s", "1", "--baseline-s", "1", "--hold-s", "3", "--recovery-s", "1",
       "--repeats", "2"]
PLANNED_S = 2 * (1 + 6 * 2 * (1 + 3 + 1))  # two series: settle, then 6 loads x 2 repeats
IDENTIFY = ["--window-s", "1", "2.5", "--baseline-s", "1"]
SCALES = {"S1": 0.8, "S2": 0.95, "S3": 1.1, "S4": 1.25}


@pytest.fixture(scope="module")
def cohort(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("cohort")
    rec_dir = base / "recordings"
    (rec_dir / "nested").mkdir(parents=True)
    ref = paper_reference()
    specimen_of = {}
    for sid, scale in SCALES.items():
        spec = base / f"{sid}.json"
        spec.write_text(json.dumps({"specimen_id": sid, "acl": ref["acl"], "cartilage": ref["cartilage"],
                                    "K_knee_rad": (scale * np.array(ref["K_knee_rad"])).tolist()}))
        for seed in (1, 2):
            sub = rec_dir / "nested" if seed == 2 else rec_dir  # found recursively
            out = sub / f"{sid}_s{seed}.mcap"
            assert run("simulate", "--out", out, "--specimen", spec, "--seed", seed,
                       *SIM).returncode == 0
            specimen_of[out.stem] = sid
    good = sorted(rec_dir.rglob("*.mcap"))
    damaged = rec_dir / "damaged.mcap"
    data = good[0].read_bytes()
    damaged.write_bytes(data[: len(data) // 5])  # cut off in the intact series
    return {"base": base, "dir": rec_dir, "good": good, "damaged": damaged, "specimen_of": specimen_of}


@pytest.fixture(scope="module")
def serial_run(cohort) -> dict:
    out = cohort["base"] / "serial"
    proc = run("batch", "identify", str(cohort["dir"]), "--out", str(out), *IDENTIFY,
                "--executor", "serial", "--json")
    assert proc.returncode == 1, proc.stderr  # one recording failed
    return {"out": out, "report": json.loads(proc.stdout)}


@pytest.fixture(scope="module")
def executor_runs(cohort, tmp_path_factory) -> dict:
    """The cohort through the process pool and a Dask LocalCluster (2 workers each), once: the
    results, and (read in the very workers that computed them) the workers' environment."""
    from kneerig.api import batch_identify
    from reduction import batch

    runs: dict = {}

    def worker_environment() -> tuple:
        # a local function: cloudpickle sends it by value, so the workers do not import this
        # test module (pandas, scipy.stats, hypothesis) to run it
        import os

        return os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS")

    class EnvDask(batch._EXECUTORS["dask"]):
        def start(self):
            super().start()
            runs["dask_worker_env"] = list(self.client.run(worker_environment).values())
            scheduler = self.cluster.scheduler
            runs["dask_http"] = (scheduler.http_server.address, scheduler.http_server.port)

    base = tmp_path_factory.mktemp("executors")
    # another cluster's dashboard on dask's default port, 8787, while ours starts (taken here
    # unless something already has it)
    taken = socket.socket()
    with contextlib.suppress(OSError):
        taken.bind(("127.0.0.1", 8787))
        taken.listen()
    try:
        with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            mp.setitem(batch._EXECUTORS, "dask", EnvDask)
            for executor in ("processes", "dask"):
                out = base / executor
                report = batch_identify(str(cohort["dir"]), out, executor=executor, workers=2,
                                        window_s=(1.0, 2.5), baseline_s=1.0)
                runs[executor] = {"out": out, "report": report}
    finally:
        taken.close()
    runs["warnings"] = [str(w.message) for w in seen]
    return runs


def _files(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir())
            if p.suffix in (".json", ".error") and not p.name.startswith(".")}


# --------------------------------------------------------------------------------------------
# batch
# --------------------------------------------------------------------------------------------
def test_batch_identical_across_executors_cached_rerun_and_damaged_file(cohort, serial_run, executor_runs,
                                                                       tmp_path):
    from kneerig.api import batch_identify

    rep = serial_run["report"]
    n = len(cohort["good"])
    assert n >= 8 and (rep["computed"], rep["cached"], rep["failed"]) == (n, 0, 1)
    serial = _files(serial_run["out"])
    assert sorted(serial) == sorted([f"{p.stem}.json" for p in cohort["good"]] + ["damaged.error"])
    error_text = serial["damaged.error"].decode()
    assert error_text.count("\n") == 1 and "truncated" in error_text
    # the same document as `kneerig identify --out` (the CLI's own command, in-process)
    one = cohort["good"][0]
    alone = tmp_path / "alone.json"
    assert run("identify", str(one), *IDENTIFY, "--out", str(alone)).returncode == 0
    assert serial[f"{one.stem}.json"] == alone.read_bytes()

    opts = dict(window_s=(1.0, 2.5), baseline_s=1.0)
    for executor in ("processes", "dask"):  # 2 worker processes each
        got, out = executor_runs[executor]["report"], executor_runs[executor]["out"]
        assert (got["computed"], got["cached"], got["failed"]) == (n, 0, 1), executor
        assert _files(out) == serial, executor  # byte-identical JSON (and error line)

    # a second run recomputes nothing (the failed one is retried and fails again)
    again = batch_identify(str(cohort["dir"]), serial_run["out"], executor="serial", **opts)
    assert (again["computed"], again["cached"], again["failed"]) == (0, n, 1)
    assert _files(serial_run["out"]) == serial
    # a changed option recomputes (its key differs)
    changed = batch_identify([str(p) for p in cohort["good"][:2]], executor_runs["dask"]["out"],
                             executor="serial", window_s=(1.0, 2.0), baseline_s=1.0)
    assert changed["computed"] == 2


def test_batch_input_change_recomputes_only_that_recording(cohort, tmp_path):
    from kneerig.api import batch_identify

    recs = tmp_path / "recs"
    recs.mkdir()
    for p in cohort["good"][:2]:
        shutil.copy(p, recs / p.name)
    out = tmp_path / "out"
    opts = dict(window_s=(1.0, 2.5), baseline_s=1.0, executor="serial")
    assert batch_identify(str(recs), out, **opts)["computed"] == 2
    shutil.copy(cohort["good"][3], recs / cohort["good"][0].name)  # new content, same name
    got = batch_identify(str(recs), out, **opts)
    assert (got["computed"], got["cached"]) == (1, 1)
    doc = json.loads((out / f"{cohort['good'][0].stem}.json").read_text())
    assert doc["provenance"]["input_sha256"] == hashlib.sha256(cohort["good"][3].read_bytes()).hexdigest()


# --------------------------------------------------------------------------------------------
# catalog
# --------------------------------------------------------------------------------------------
def test_batch_interrupted_keeps_finished_results(cohort, tmp_path, monkeypatch):
    from reduction import batch

    real = batch._EXECUTORS["serial"]

    class Interrupted(real):  # Ctrl-C after 2 results
        def run(self, paths, options):  # noqa: ANN001
            for i, item in enumerate(super().run(paths, options)):
                if i == 2:
                    raise KeyboardInterrupt
                yield item

    monkeypatch.setitem(batch._EXECUTORS, "serial", Interrupted)
    from kneerig.api import batch_identify

    out = tmp_path / "out"
    opts = dict(window_s=(1.0, 2.5), baseline_s=1.0, executor="serial")
    recs = [str(p) for p in cohort["good"][:4]]
    with pytest.raises(KeyboardInterrupt):
        batch_identify(recs, out, **opts)
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [".cache.json"] + [f"{Path(p).stem}.json" for p in recs[:2]])  # no temporary file left
    monkeypatch.setitem(batch._EXECUTORS, "serial", real)
    got = batch_identify(recs, out, **opts)
    assert (got["computed"], got["cached"]) == (2, 2)


def test_catalog_columns_parquet_and_cut_off_row(cohort, serial_run, tmp_path):
    parquet, csv = tmp_path / "cat.parquet", tmp_path / "cat.csv"
    proc = run("catalog", str(cohort["dir"]), "--out", str(parquet), "--csv", str(csv), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {r["stem"]: r for r in json.loads(proc.stdout)}
    frame = pd.read_parquet(parquet)
    assert len(frame) == len(rows) == len(cohort["good"]) + 1
    assert list(pd.read_csv(csv)["stem"]) == list(frame["stem"])
    for p in cohort["good"]:
        r = rows[p.stem]
        assert r["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
        assert r["specimen_id"] == cohort["specimen_of"][p.stem]
        assert (r["knee_side"], r["series"], r["flexion_deg"]) == ("right", "intact,acl_cut", 0.0)
        assert r["duration_s"] == PLANNED_S and r["sample_rate_Hz"] == 20.0
        assert (r["complete"], r["end_state"], r["check"]) == (True, "complete", "summary ok")
        assert r["n_events"] == r["n_events_planned"] == 1 + 2 * 2 + 1 + 2 * 6 * 2 * 2 + 1
        assert r["isl_blocks"] == r["loadcell_blocks"] == PLANNED_S * 20 // 10
        pr = frame[frame["stem"] == p.stem].iloc[0]
        assert pr["sha256"] == r["sha256"] and pr["duration_s"] == r["duration_s"] and bool(pr["complete"])
    cut = rows["damaged"]
    assert (cut["complete"], cut["end_state"], cut["duration_s"]) == (False, "cut off", None)
    assert cut["specimen_id"] == cohort["specimen_of"][cohort["good"][0].stem]  # from the head
    assert cut["check"].startswith("summary:") and "cut off" in cut["check"]
    # a catalog is an input of batch identify: every recording there is cached
    from kneerig.api import batch_identify

    got = batch_identify(str(parquet), serial_run["out"], executor="serial", window_s=(1.0, 2.5),
                         baseline_s=1.0)
    assert (got["computed"], got["cached"], got["failed"]) == (0, len(cohort["good"]), 1)
    # --check runs `kneerig check`'s function
    from recordings.catalog import catalog_recording

    assert catalog_recording(cohort["damaged"], check=True)["check"].startswith("error:")
    assert catalog_recording(cohort["good"][0], check=True)["check"] == "ok"


def _chunk_record_ranges(path: Path) -> list[tuple[int, int]]:
    """(start, end) byte ranges of every chunk's compressed records (MCAP spec, Chunk record)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        ranges = []
        for ci in summary.chunk_indexes:
            fh.seek(ci.chunk_start_offset)
            op, _length = struct.unpack("<BQ", fh.read(9))
            assert op == 0x06
            fixed = fh.read(8 + 8 + 8 + 4)
            (n,) = struct.unpack("<I", fh.read(4))
            compression = fh.read(n).decode()
            (records_len,) = struct.unpack("<Q", fh.read(8))
            assert records_len == ci.compressed_size and len(fixed) == 28 and compression == "zstd"
            start = fh.tell()
            ranges.append((start, start + records_len))
    return ranges


class _CountingFile(io.FileIO):
    reads: list[tuple[int, int]] = []

    def read(self, size=-1):  # noqa: ANN001
        start = self.tell()
        data = super().read(size)
        type(self).reads.append((start, start + len(data)))
        return data

    def readinto(self, b):  # noqa: ANN001
        start = self.tell()
        n = super().readinto(b)
        type(self).reads.append((start, start + (n or 0)))
        return n


def _counting_open(path, mode):  # noqa: ANN001
    # a 1-byte buffer: the raw reads counted are what the catalog asks for (no read-ahead)
    return io.BufferedReader(_CountingFile(path, "r"), buffer_size=1)


def test_catalog_reads_no_chunk_data(cohort, tmp_path):
    from recordings.catalog import catalog_recording

    src = cohort["good"][0]
    ranges = _chunk_record_ranges(src)
    assert len(ranges) > 10
    # 1. every read of the catalog (without hashing) misses every chunk's records
    _CountingFile.reads = []
    row = catalog_recording(src, sha256=False, opener=_counting_open)
    assert row["complete"] and _CountingFile.reads
    touched = [(a, b) for a, b in _CountingFile.reads for c, d in ranges if a < d and c < b]
    assert not touched
    total = sum(b - a for a, b in _CountingFile.reads)
    assert total < 0.2 * src.stat().st_size
    # the cut-off file: the head only (metadata records, then one record prefix)
    _CountingFile.reads = []
    catalog_recording(cohort["damaged"], sha256=False, opener=_counting_open)
    assert not [(a, b) for a, b in _CountingFile.reads for c, d in ranges if a < d and c < b]
    # 2. zero every chunk's compressed records (framing kept): the same row but for the hash
    zeroed = tmp_path / "zeroed.mcap"
    data = bytearray(src.read_bytes())
    for a, b in ranges:
        data[a:b] = bytes(b - a)
    zeroed.write_bytes(bytes(data))
    from recordings.check import check_recording

    assert check_recording(zeroed).exit_code == 1  # the zeroing did destroy the data
    before = catalog_recording(src)
    after = catalog_recording(zeroed)
    for key in ("path", "stem", "sha256"):
        before.pop(key), after.pop(key)
    assert after == before


# --------------------------------------------------------------------------------------------
# study tables
# --------------------------------------------------------------------------------------------
def _expected(docs: dict[str, dict], specimen_of: dict[str, str], value) -> dict:  # noqa: ANN001
    per: dict[str, list[float]] = {}
    for stem, doc in docs.items():
        per.setdefault(specimen_of[stem], []).append(value(doc))
    x = np.array([np.mean(v) for v in per.values()])
    n = x.size
    lo, hi = stats.t.interval(0.95, n - 1, loc=x.mean(), scale=x.std(ddof=1) / np.sqrt(n))
    return {"n": n, "mean": x.mean(), "sd": x.std(ddof=1), "ci_low": lo, "ci_high": hi}


def test_study_mean_ci_and_paired_differences(cohort, serial_run, tmp_path):
    from kneerig.api import study_paired, study_recordings, study_summary

    out = serial_run["out"]
    docs = {p.stem: json.loads(p.read_text()) for p in out.glob("*.json") if not p.name.startswith(".")}
    assert len(docs) == len(cohort["good"])
    summary = study_summary(out)
    paired = study_paired(out)
    checks = [
        (summary, "acl_cut", "K_knee[ux,ux]", lambda d: d["K_knee"][0][0]),
        (summary, "acl_cut", "K_knee[ux,thy]", lambda d: d["K_knee"][0][4]),
        (summary, "intact", "K_joint[uz,uz]", lambda d: d["K_joint_intact_measured"][2][2]),
        (summary, "intact", "U[thy_deg,my]", lambda d: d["U"]["intact"][4][4]),
        (paired, None, "U[ux_mm,fx]", lambda d: d["U"]["intact"][0][0] - d["U"]["acl_cut"][0][0]),
        (paired, None, "K_joint[uy,uy]",
         lambda d: d["K_joint_intact_measured"][1][1] - d["K_joint_acl_cut"][1][1]),
    ]
    for table, series, term, value in checks:
        sel = table["term"] == term
        if series is not None:
            sel &= table["series"] == series
        (row,) = table[sel].to_dict("records")
        exp = _expected(docs, cohort["specimen_of"], value)
        assert row["n"] == exp["n"] == len(SCALES)
        for k in ("mean", "sd", "ci_low", "ci_high"):
            assert row[k] == pytest.approx(exp[k], rel=1e-12, abs=1e-12), (term, k)
    # anterior laxity: larger with the ACL cut, in every specimen, so the interval excludes 0
    (lax,) = paired[paired["term"] == "U[ux_mm,fx]"].to_dict("records")
    assert lax["ci_high"] < 0
    # the knee's stiffness follows the specimens' scale: the per-recording table is tidy
    rec = study_recordings(out)
    kxx = rec[rec["term"] == "K_knee[ux,ux]"].groupby("specimen")["value"].mean()
    assert list(kxx.sort_values().index) == sorted(SCALES, key=SCALES.get)
    # the CLI writes the same statistics (summary + paired) as Parquet
    pq = tmp_path / "study.parquet"
    proc = run("study", str(out), "--parquet", str(pq), "--json")
    assert proc.returncode == 0, proc.stderr
    written = pd.read_parquet(pq)
    assert len(written) == len(summary) + len(paired)
    got = written[(written["table"] == "summary") & (written["term"] == "K_knee[ux,ux]")]
    assert got["mean"].iloc[0] == summary[summary["term"] == "K_knee[ux,ux]"]["mean"].iloc[0]
    doc = json.loads(proc.stdout)
    assert {"recordings", "summary", "paired"} <= set(doc) and len(doc["summary"]) == len(summary)


def test_catalog_of_an_imported_simvitro_session(tmp_path):
    from mcap.reader import make_reader

    from recordings.catalog import catalog_recording
    from recordings.recording_format import message_classes
    from bench import simvitro_fixture as fx

    folders = fx.write_trial_set(tmp_path / "trials", fx.FixtureKnee(), seed=3)
    chosen = [folders[0], folders[3]]  # 0 and 30 degrees
    rec = tmp_path / "imported.mcap"
    assert run("import", "simvitro", *map(str, chosen), "--out", str(rec)).returncode == 0
    row = catalog_recording(rec)
    _, Event = message_classes()
    with open(rec, "rb") as fh:  # the events, decoded by the standard protobuf runtime
        kinds = [Event.FromString(m.data).kind for _s, _c, m in make_reader(fh).iter_messages(
            topics=["/protocol/events"])]
    assert kinds[-1] == "session_end" and row["n_events"] == row["n_events_planned"] == len(kinds)
    assert (row["source"], row["flexion_angles_deg"], row["complete"]) == ("simvitro", "0,30", True)


def test_dask_workers_start_without_the_malloc_trim_setting(executor_runs):
    """distributed's Nannies set MALLOC_TRIM_THRESHOLD_=65536, which turns off glibc's dynamic
    mmap threshold and made every recording cost 13-17% more CPU in a Dask worker than in a
    process pool (bench/bench_batch.py); the cluster batch starts leaves it unset (read in the
    workers of the LocalCluster that batch_identify started for the cohort, not a second one)."""
    assert executor_runs["dask_worker_env"] == [(None, "1")] * 2


def test_dask_scheduler_http_server_is_local_on_a_free_port_and_silent(executor_runs):
    """The scheduler of that cluster starts an HTTP server (health and metrics; no dashboard)
    even with the dashboard off: on this machine only, on a free port, not on dask's 8787
    (held by "another cluster" while it started), and without distributed's 4-line warning
    that 8787 was taken."""
    address, port = executor_runs["dask_http"]
    assert address == "127.0.0.1" and port not in (0, 8787), executor_runs["dask_http"]
    assert not any("already in use" in w for w in executor_runs["warnings"]), executor_runs["warnings"]


def test_batch_keys_results_by_the_hash_identify_took_and_reports_a_missing_input(cohort, tmp_path):
    """A fresh batch hashes each recording once (identify's own provenance hash keys the cache);
    the sidecar's input_sha256 is the file's SHA-256 (hashlib on its bytes), a rerun finds every
    result cached, and a catalog row whose file is gone is that row's one-line error."""
    from kneerig.api import batch_identify

    good = [Path(p) for p in cohort["good"][:2]]
    missing = tmp_path / "gone.mcap"
    cat = tmp_path / "cat.csv"
    cat.write_text("path\n" + "".join(f"{p}\n" for p in [*good, missing]))
    out = tmp_path / "out"
    opts = dict(window_s=(1.0, 2.5), baseline_s=1.0, executor="serial")
    first = batch_identify(str(cat), out, **opts)
    assert (first["computed"], first["cached"], first["failed"]) == (2, 0, 1)
    sidecar = json.loads((out / ".cache.json").read_text())["recordings"]
    for p in good:
        assert sidecar[p.stem]["input_sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
    error = (out / "gone.error").read_text()
    assert error.count("\n") == 1 and str(missing) in error and "does not exist" in error
    again = batch_identify(str(cat), out, **opts)  # the cached rows are hashed and validated now
    assert (again["computed"], again["cached"], again["failed"]) == (0, 2, 1)
    # a cached row whose file has since gone: its error, not the whole batch's
    copy = tmp_path / "copy.mcap"
    shutil.copy(good[0], copy)
    cat.write_text(f"path\n{copy}\n{good[1]}\n")
    assert batch_identify(str(cat), out, **opts)["computed"] == 1
    copy.unlink()
    gone = batch_identify(str(cat), out, **opts)
    assert (gone["computed"], gone["cached"], gone["failed"]) == (0, 1, 1)
    assert "does not exist" in (out / "copy.error").read_text()
    (out / f"{good[1].stem}.json").unlink()  # a deleted result is recomputed, not an error
    redo = batch_identify(str(cat), out, **opts)
    assert (redo["computed"], redo["cached"], redo["failed"]) == (1, 0, 1)


def test_a_fully_cached_batch_starts_no_executor(cohort, tmp_path, monkeypatch):
    """Workers are started early only when work is certain (a recording without a cached result);
    a rerun where every result is cached starts none, and one whose cached input changed starts
    them when that recording needs them."""
    from kneerig.api import batch_identify
    from reduction import batch

    starts = []
    real = batch._EXECUTORS["processes"]

    class Counted(real):
        def start(self):
            starts.append(self.workers)
            super().start()

    monkeypatch.setitem(batch._EXECUTORS, "processes", Counted)
    recs = tmp_path / "recs"
    recs.mkdir()
    for p in cohort["good"][:2]:
        shutil.copy(p, recs / p.name)
    out = tmp_path / "out"
    opts = dict(window_s=(1.0, 2.5), baseline_s=1.0, executor="processes", workers=1)
    assert batch_identify(str(recs), out, **opts)["computed"] == 2 and len(starts) == 1
    assert batch_identify(str(recs), out, **opts)["cached"] == 2 and len(starts) == 1
    shutil.copy(cohort["good"][3], recs / cohort["good"][0].name)  # a cached input changes
    got = batch_identify(str(recs), out, **opts)
    assert (got["computed"], got["cached"]) == (1, 1) and len(starts) == 2


@pytest.mark.parametrize("executor", ["processes", "dask"])
def test_absurd_worker_counts_are_refused_before_any_process_starts(cohort, tmp_path, monkeypatch,
                                                                    executor):
    """``--workers 100000`` started that many worker processes (it ran for minutes before it
    was killed): a pool or cluster kneerig starts itself takes at most MAX_WORKERS_PER_CPU per
    CPU available, refused in one line, exit 2, before the output directory or any process."""
    from reduction import batch

    cpus = len(os.sched_getaffinity(0))
    limit = batch.MAX_WORKERS_PER_CPU * cpus
    started = []

    class Counted(batch._Executor):  # starts nothing, runs in this process, counts
        def start(self):
            started.append(self.workers)

    monkeypatch.setitem(batch._EXECUTORS, executor, Counted)
    out = tmp_path / "out"
    for workers in (limit + 1, 100_000):
        code, _out, err = run("batch", "identify", cohort["good"][0], "--out", out, *IDENTIFY,
                              "--executor", executor, "--workers", workers, "--no-progress")
        err = err.strip().splitlines()
        assert code == 2 and len(err) == 1, (code, err)
        assert f"--workers {workers}: at most {limit} worker processes" in err[0], err
    assert not out.exists() and started == []
    # the limit itself is allowed (the executor is stubbed: no process is started here)
    code = run("batch", "identify", cohort["good"][0], "--out", out, *IDENTIFY,
               "--executor", executor, "--workers", limit, "--no-progress").returncode
    assert code == 0 and started == [limit]
