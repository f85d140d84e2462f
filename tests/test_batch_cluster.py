"""``batch identify --scheduler`` on a cluster whose scheduler and worker are processes of their
own (``dask scheduler`` / ``dask worker`` on 127.0.0.1), as on other machines: the worker opens
each recording at the catalog's path and checks that it has the catalog's SHA-256; a worker that
cannot see a file, or sees another file under its name, gives that recording one line naming the
worker and the path (and both hashes), while the others complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kneerig.testing import run

SIM = ["--rate", "20", "--settle-s", "1", "--baseline-s", "1", "--hold-s", "3", "--recovery-s", "1",
       "--repeats", "2"]
IDENTIFY = ["--window-s", "1", "2.5", "--baseline-s", "1", "--no-progress"]
START_TIMEOUT_S = 90.0


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _start(argv: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", *argv], stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _address(info: Path, scheduler: subprocess.Popen, log: Path) -> str:
    """The scheduler's address, once its scheduler file is there and whole (valid JSON)."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        try:
            return json.loads(info.read_text())["address"]
        except (OSError, ValueError, KeyError):
            assert scheduler.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "the scheduler did not start"
            time.sleep(0.05)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A scheduler and one worker, each its own process (and process group), on 127.0.0.1; both
    start at once (the worker finds the scheduler through its scheduler file). distributed is
    imported here, not when the file is collected: every worker collects every file, and only
    the one that runs this module needs it (half a second of imports)."""
    distributed = pytest.importorskip("distributed")
    d = tmp_path_factory.mktemp("cluster")
    info = d / "scheduler.json"
    procs = []
    try:
        procs.append(_start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                             "--no-dashboard", "--scheduler-file", str(info)], d / "scheduler.log"))
        procs.append(_start(["distributed.cli.dask_worker", "--scheduler-file", str(info),
                             "--nworkers", "1", "--nthreads", "1", "--no-dashboard", "--host",
                             "127.0.0.1", "--name", "kneerig-test-worker", "--local-directory",
                             str(d / "worker")], d / "worker.log"))
        address = _address(info, procs[0], d / "scheduler.log")
        with distributed.Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=START_TIMEOUT_S)
            workers = list(client.scheduler_info()["workers"])
        yield address, workers
    finally:
        for proc in reversed(procs):  # the worker first: it would wait for a scheduler gone
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in reversed(procs):
            _stop(proc)


def test_a_cluster_of_other_processes_checks_each_file_where_it_opens_it(cluster, tmp_path):
    address, workers = cluster
    lab = tmp_path / "lab"
    lab.mkdir()
    for i, name in enumerate(("good", "gone", "changed")):
        assert run("simulate", "--out", str(lab / f"{name}.mcap"), "--seed", str(i), *SIM).returncode == 0
    catalog = lab / "catalog.parquet"
    assert run("catalog", str(lab), "--out", str(catalog)).returncode == 0
    cataloged = {name: sha(lab / f"{name}.mcap") for name in ("good", "gone", "changed")}
    (lab / "gone.mcap").unlink()  # the worker cannot see it
    os.replace(lab / "good.mcap", lab / "keep.mcap")
    (lab / "good.mcap").write_bytes((lab / "keep.mcap").read_bytes())
    (lab / "changed.mcap").write_bytes((lab / "keep.mcap").read_bytes())  # another file, its name
    res = tmp_path / "res"
    res_run = run("batch", "identify", catalog, "--out", res, "--scheduler", address, *IDENTIFY)
    assert res_run.returncode == 1, res_run.stdout + res_run.stderr
    good = json.loads((res / "good.json").read_text())
    assert good["provenance"]["input_sha256"] == cataloged["good"]
    gone = (res / "gone.error").read_text().strip()
    assert gone.startswith(f"worker {workers[0]}: ") and str(lab / "gone.mcap") in gone, gone
    assert len(gone.splitlines()) == 1
    changed = (res / "changed.error").read_text().strip()
    assert changed.startswith(f"worker {workers[0]}: "), changed
    assert cataloged["changed"] in changed and cataloged["good"] in changed, changed
    assert not (res / "gone.json").exists() and not (res / "changed.json").exists()
