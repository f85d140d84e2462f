"""The study doors (catalog, batch, study, simulate-cohort) and the other mistakes found by trying
them as a new user and as an adversary would: each keeps every input and result, says what is
wrong in one line (exit 2), and never computes a silently wrong number.

Small identifiable recordings: 20 Hz, 3 s holds, both series (as ``test_study_batch``). Expected
values come from hashlib, pandas' own readers, the files' bytes and the result documents read
with json.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from kneerig.testing import run as kneerig_run
from kneerig.outputs import OutputTransaction

REPO = Path(__file__).resolve().parents[1]
KNEE_JSON = REPO / "kneerig" / "data" / "loch1992.json"
SIM = ["--rate", "20", "--settle-s", "1", "--baseline-s", "1", "--hold-s", "3", "--recovery-s", "1",
       "--repeats", "2"]
IDENTIFY = ["--window-s", "1", "2.5", "--baseline-s", "1", "--executor", "serial", "--no-progress"]


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run(*argv) -> tuple[int, list[str]]:
    """``kneerig ARGV`` in this process: exit code and stderr lines."""
    res = kneerig_run(*argv)
    return res.returncode, res.stderr.strip().splitlines()


def ok(*argv) -> Any:
    """``kneerig ARGV`` in this process, which must succeed; its result."""
    res = kneerig_run(*argv)
    assert res.returncode == 0, res.stderr
    return res


def one_line(argv, match: str, code: int = 2) -> None:
    rc, err = run(*argv)
    assert rc == code and len(err) == 1 and match in err[0], (rc, err)


def specimen(tmp: Path, name: str, *, scale: float = 1.0, side_id: str | None = None) -> Path:
    doc = json.loads(KNEE_JSON.read_text())
    knee = {"specimen_id": side_id or name, "K_knee_rad": (np.array(doc["K_knee_rad"]) * scale).tolist()}
    for key in ("acl", "cartilage"):
        knee[key] = doc[key]
    if scale != 1.0:
        knee["acl"] = {**doc["acl"], "stiffness_N_per_mm": doc["acl"]["stiffness_N_per_mm"] * scale}
    path = tmp / f"{name}.json"
    path.write_text(json.dumps(knee))
    return path


@pytest.fixture(scope="module")
def recs(tmp_path_factory) -> dict[str, Path]:
    """Two different small recordings, ``a`` and ``b`` (another knee, another seed)."""
    d = tmp_path_factory.mktemp("recs")
    out = {}
    for name, scale, seed in (("a", 1.0, 1), ("b", 1.2, 2)):
        path = d / f"{name}.mcap"
        ok("simulate", "--out", str(path), "--specimen", str(specimen(d, name, scale=scale)),
                     "--seed", str(seed), *SIM)
        out[name] = path
    return out


def folder(tmp: Path, name: str, files: dict[str, Path]) -> Path:
    d = tmp / name
    d.mkdir()
    for stem, src in files.items():
        shutil.copyfile(src, d / f"{stem}.mcap")
    return d


# --------------------------------------------------------------------------------------------
# data lost
# --------------------------------------------------------------------------------------------
def test_1_catalog_never_writes_over_a_recording_it_catalogs(recs, tmp_path):
    d = folder(tmp_path, "d", {"specimen_000": recs["a"]})
    rec = d / "specimen_000.mcap"
    before = sha(rec)
    one_line(["catalog", d, "--out", rec, "--force"], "kneerig never writes over its input")
    one_line(["catalog", d, "--csv", rec, "--force"], "kneerig never writes over its input")
    link = tmp_path / "link.csv"
    link.symlink_to(rec)
    one_line(["catalog", d, "--csv", link, "--force"], "through a symbolic link")
    assert sha(rec) == before


def test_2_study_never_writes_over_a_result_or_the_cache(recs, tmp_path):
    d = folder(tmp_path, "d", {"a": recs["a"], "b": recs["b"]})
    res = tmp_path / "res"
    ok("batch", "identify", str(d), "--out", str(res), *IDENTIFY)
    files = {p: sha(p) for p in res.iterdir()}
    one_line(["study", res, "--csv", res / "a.json", "--force"], "never writes over its input")
    one_line(["study", res, "--parquet", res / ".cache.json", "--force"], "never writes over its input")
    assert {p: sha(p) for p in res.iterdir()} == files


def test_3_a_batch_never_replaces_another_recordings_result_and_locks_its_directory(recs, tmp_path):
    a = folder(tmp_path, "A", {"rec": recs["a"]})
    b = folder(tmp_path, "B", {"rec": recs["b"]})  # another recording under the same stem
    res = tmp_path / "res"
    ok("batch", "identify", str(a), "--out", str(res), *IDENTIFY)
    before = {p.name: sha(p) for p in res.iterdir()}
    one_line(["batch", "identify", b, "--out", res, *IDENTIFY],
             "is the result of another recording")
    assert {p.name: sha(p) for p in res.iterdir()} == before
    # the same recording again (same path, new content) is recomputed: its own result
    # another batch at once: the directory is locked
    holder = OutputTransaction()
    holder.directory("--out", res)
    try:
        one_line(["batch", "identify", a, "--out", res, *IDENTIFY],
                 "is being written by another kneerig process")
    finally:
        holder.close()
    assert {p.name: sha(p) for p in res.iterdir()} == before
    # with --force, B's result replaces A's, and the result records B's hash
    ok("batch", "identify", str(b), "--out", str(res), "--force", *IDENTIFY)
    doc = json.loads((res / "rec.json").read_text())
    assert doc["provenance"]["input_sha256"] == sha(recs["b"])
    cache = json.loads((res / ".cache.json").read_text())["recordings"]
    assert cache["rec"]["input_sha256"] == sha(recs["b"])


def test_4_a_cohort_is_refused_whole_when_the_disk_cannot_hold_it(tmp_path, monkeypatch):
    import shutil as sh

    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from acquisition.simulate import DISK_FRACTION, projected_recording_bytes

    one = projected_recording_bytes(ProtocolPlan(settle_s=1.0), rate_hz=20.0,
                                    block_s=SimulationOptions().block_s)
    real = sh.disk_usage
    monkeypatch.setattr(sh, "disk_usage",  # room for 3 recordings of 10
                        lambda p: real(p)._replace(free=int(3.5 * one / DISK_FRACTION)))
    out = tmp_path / "cohort"
    one_line(["simulate-cohort", "--n", "10", "--out", out, "--rate", "20", "--settle-s", "1"],
             "the cohort's 10 recordings would take")
    assert not out.exists()


def test_4_a_cohort_that_fails_midway_leaves_the_directory_as_it_was(tmp_path, monkeypatch):
    from kneerig.errors import OutputError
    from recordings import session

    real = session.record_simulation
    calls = []

    def second_fails(out, opts, **kw):
        calls.append(out)
        if len(calls) == 2:
            raise OutputError(f"--out {out}: cannot write (no space left on device)")
        return real(out, opts, **kw)

    monkeypatch.setattr(session, "record_simulation", second_fails)
    out = tmp_path / "cohort"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    one_line(["simulate-cohort", "--n", "3", "--out", out, "--rate", "20", "--settle-s", "1"],
             "no space left on device")
    assert len(calls) == 2
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]  # no recording, no staging


# --------------------------------------------------------------------------------------------
# silently wrong
# --------------------------------------------------------------------------------------------
def test_5_a_catalog_resolves_against_its_folder_and_checks_each_hash(recs, tmp_path, monkeypatch):
    d = folder(tmp_path, "lab", {"a": recs["a"], "b": recs["b"]})
    catalog = d / "catalog.parquet"
    ok("catalog", str(d), "--out", str(catalog))
    frame = pd.read_parquet(catalog)
    assert sorted(frame["path"]) == ["a.mcap", "b.mcap"]  # relative to the catalog's folder
    assert dict(zip(frame["path"], frame["sha256"])) == {"a.mcap": sha(recs["a"]), "b.mcap": sha(recs["b"])}
    # elsewhere a file of the same name: not what the catalog names
    other = tmp_path / "elsewhere"
    folder(tmp_path, "elsewhere", {"a": recs["b"], "b": recs["a"]})
    monkeypatch.chdir(other)
    res = tmp_path / "res"
    ok("batch", "identify", str(catalog), "--out", str(res), *IDENTIFY)
    for stem in ("a", "b"):
        doc = json.loads((res / f"{stem}.json").read_text())
        assert doc["provenance"]["input_sha256"] == sha(recs[stem])
        assert os.path.samefile(doc["provenance"]["input_file"], d / f"{stem}.mcap")
    # one recording changed since it was cataloged: its .error names both hashes, the other completes
    shutil.copyfile(recs["a"], d / "b.mcap")
    res2 = tmp_path / "res2"
    code, _err = run("batch", "identify", catalog, "--out", res2, *IDENTIFY)
    assert code == 1
    error = (res2 / "b.error").read_text()
    assert sha(recs["a"]) in error and sha(recs["b"]) in error
    assert (res2 / "a.json").exists() and not (res2 / "b.json").exists()


def test_6_cohorts_of_different_seeds_have_different_specimen_ids():
    from acquisition.cohort import draw_cohort

    one, two = draw_cohort(3, seed=1), draw_cohort(3, seed=2)
    ids = [d["specimen_id"] for d in one + two]
    assert len(set(ids)) == 6


def test_6_study_refuses_two_specimens_under_one_id(tmp_path):
    d = tmp_path / "recs"
    d.mkdir()
    for name, scale in (("x", 1.0), ("y", 1.3)):  # one id, different specimens
        spec = specimen(d, name, scale=scale, side_id="specimen_000")
        ok("simulate", "--out", str(d / f"{name}.mcap"), "--specimen", str(spec),
                     "--seed", "5", *SIM)
    res = tmp_path / "res"
    ok("batch", "identify", str(d), "--out", str(res), *IDENTIFY)
    one_line(["study", res], "carry this id but are different specimens")


def test_8_a_recording_named_like_the_cache_is_refused(recs, tmp_path):
    d = folder(tmp_path, "d", {".cache": recs["a"]})
    one_line(["batch", "identify", d / ".cache.mcap", "--out", tmp_path / "res", *IDENTIFY],
             "a name starting with '.' cannot name a result")
    assert not (tmp_path / "res").exists()


# --------------------------------------------------------------------------------------------
# tracebacks and leftovers
# --------------------------------------------------------------------------------------------
def test_9_a_port_in_use_or_an_address_not_here_is_one_line(recs, tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        one_line(["replay", recs["a"], "--serve", "--port", port], f"--port {port}: the port is in use")
        one_line(["follow", recs["a"], "--serve", "--port", port], f"--port {port}: the port is in use")
        out = tmp_path / "live.mcap"
        one_line(["simulate", "--out", out, *SIM, "--live", "serve", "--live-port", port],
                 f"--live-port {port}: the port is in use")
        assert not out.exists()
    rc, err = run("follow", recs["a"], "--serve", "--bind", "192.0.2.1")  # TEST-NET-1
    assert rc == 2 and err[-1].endswith("--bind 192.0.2.1: not an address of this machine"), err


@pytest.mark.parametrize("start", ["1900-01-01T00:00:00+00:00", "9999-12-31T23:59:59+00:00"])
def test_10_a_start_off_the_mcap_clock_is_refused_before_any_file(tmp_path, start):
    out = tmp_path / "s.mcap"
    one_line(["simulate", "--out", out, *SIM, "--start", start], "must lie on the MCAP clock")
    assert list(tmp_path.iterdir()) == []


def test_10_a_failed_replacement_leaves_no_partial_to_block_the_next_force(recs, tmp_path,
                                                                           monkeypatch):
    from acquisition import engine
    from kneerig.errors import AcquisitionError

    out = tmp_path / "s.mcap"
    shutil.copyfile(recs["a"], out)
    before = sha(out)

    def broken(self, plan):
        raise AcquisitionError("the rig stopped")

    with monkeypatch.context() as m:
        m.setattr(engine.RunEngine, "run", broken)
        one_line(["simulate", "--out", out, *SIM, "--force"], "the rig stopped", code=1)
    assert sha(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["s.mcap"]
    ok("simulate", "--out", str(out), *SIM, "--force")  # not blocked


def test_11_a_scheduler_that_is_not_tcp_or_not_there_is_one_line_and_leaves_nothing(recs, tmp_path,
                                                                                  monkeypatch):
    pytest.importorskip("distributed")
    from reduction import batch

    res = tmp_path / "res"
    one_line(["batch", "identify", recs["a"], "--out", res, "--scheduler", "http://127.0.0.1:1"],
             "give a Dask scheduler's address as tcp://HOST:PORT")
    monkeypatch.setattr(batch, "CONNECT_TIMEOUT", "0.1s")  # nothing listens there: any wait fails
    one_line(["batch", "identify", recs["a"], "--out", res, "--scheduler", "tcp://127.0.0.1:1",
                      "--no-progress"], "--scheduler tcp://127.0.0.1:1: cannot connect")
    assert not res.exists()


# --------------------------------------------------------------------------------------------
# smaller
# --------------------------------------------------------------------------------------------
def test_13_model_draws_one_is_refused(tmp_path):
    one_line(["model", "cases", "--stiffness", KNEE_JSON, "--draws", "1"],
             "--draws must be between 2 and")


def test_13_a_covariance_wider_than_its_knee_is_warned_about(tmp_path):
    doc = json.loads(KNEE_JSON.read_text())
    doc["K_knee_cov"] = (np.eye(21) * 1e30).tolist()
    knee = tmp_path / "wide.json"
    knee.write_text(json.dumps(doc))
    rc, err = run("model", "cases", "--stiffness", knee, "--draws", "10")
    assert rc == 0 and any("the draws reflect the covariance, not the knee" in line for line in err), err
    doc["K_knee_cov"] = (np.eye(21) * 1e-6).tolist()  # a narrow one: no word
    knee.write_text(json.dumps(doc))
    rc, err = run("model", "cases", "--stiffness", knee, "--draws", "10")
    assert rc == 0 and not any("warning" in line for line in err), err


def test_13_a_nonlinearity_without_noise_is_warned_about(tmp_path):
    rc, err = run("simulate", "--out", tmp_path / "s.mcap", *SIM, "--noise", "none",
                  "--nonlinearity", "0.5")
    assert rc == 0 and any("--nonlinearity 0.5 has no effect with --noise none" in line for line in err)


def test_13_study_pair_with_an_absent_series_is_one_line(recs, tmp_path):
    d = folder(tmp_path, "d", {"a": recs["a"]})
    res = tmp_path / "res"
    ok("batch", "identify", str(d), "--out", str(res), *IDENTIFY)
    one_line(["study", res, "--pair", "intact,foo"], "no result of series foo")


def test_13_catalog_names_a_fifo_and_writes_csv_for_csv(recs, tmp_path):
    fifo = tmp_path / "f.mcap"
    os.mkfifo(fifo)
    one_line(["catalog", fifo], "is a FIFO")
    d = folder(tmp_path, "d", {"a": recs["a"]})
    out = d / "catalog.csv"
    ok("catalog", str(d), "--out", str(out))
    frame = pd.read_csv(out)  # pandas' own CSV reader: a CSV file, not Parquet
    assert list(frame["path"]) == ["a.mcap"] and frame["sha256"][0] == sha(recs["a"])
    one_line(["catalog", d, "--out", d / "catalog.dat"], "a catalog file ends in .parquet or .csv")
    res = tmp_path / "res"
    ok("batch", "identify", str(out), "--out", str(res), *IDENTIFY)
    assert json.loads((res / "a.json").read_text())["provenance"]["input_sha256"] == sha(recs["a"])


# --------------------------------------------------------------------------------------------
# found by the adversarial run of the doors above
# --------------------------------------------------------------------------------------------
def test_follow_save_on_a_full_disk_is_one_line_and_leaves_nothing(recs, tmp_path):
    from bench.common import mount_tmpfs

    full = tmp_path / "full"
    if not mount_tmpfs(full, "96k"):
        pytest.skip("cannot mount a small tmpfs here (not root)")
    try:
        one_line(["follow", recs["a"], "--save", full / "f.rrd"], "no space left on device")
        assert list(full.iterdir()) == []
    finally:
        os.system(f"umount -l {full}")


def test_batch_checks_its_option_files_before_writing_any_result(recs, tmp_path):
    d = folder(tmp_path, "d", {"a": recs["a"]})
    res = tmp_path / "res"
    ok("batch", "identify", str(d), "--out", str(res), *IDENTIFY)
    before = {p.name: sha(p) for p in res.iterdir()}
    fifo = tmp_path / "cal.json"
    os.mkfifo(fifo)
    for bad in (tmp_path / "typo.json", fifo):
        rc, err = run("batch", "identify", d, "--out", res, "--calibration", bad, *IDENTIFY)
        assert rc == 2 and len(err) == 1 and "--calibration" in err[0], err
    assert {p.name: sha(p) for p in res.iterdir()} == before  # no .error hides the result


def test_a_cached_result_clears_an_older_error(recs, tmp_path):
    d = folder(tmp_path, "d", {"a": recs["a"]})
    res = tmp_path / "res"
    ok("batch", "identify", str(d), "--out", str(res), *IDENTIFY)
    (res / "a.error").write_text("an older failure\n")
    ok("batch", "identify", str(d), "--out", str(res), *IDENTIFY)
    assert not (res / "a.error").exists()
    rc, _err = run("study", res)
    assert rc == 0


def test_study_skips_a_result_changed_since_the_batch_wrote_it(recs, tmp_path):
    d = folder(tmp_path, "d", {"a": recs["a"], "b": recs["b"]})
    res = tmp_path / "res"
    ok("batch", "identify", str(d), "--out", str(res), *IDENTIFY)
    doc = json.loads((res / "a.json").read_text())
    doc["K_knee"][0][0] *= 10
    (res / "a.json").write_text(json.dumps(doc, indent=1) + "\n")
    out = json.loads(ok("study", res, "--json").stdout)
    assert {r["stem"] for r in out["recordings"]} == {"b"}
    assert any("a.json: skipped (changed since the batch wrote it" in w for w in out["warnings"])


def test_a_killed_cohorts_staging_is_never_a_recording_and_is_removed_by_the_next(recs, tmp_path):
    from recordings.cohort import STAGING_PREFIX

    out = tmp_path / "cohort"
    stale = out / f"{STAGING_PREFIX}dead"
    stale.mkdir(parents=True)
    shutil.copyfile(recs["a"], stale / "seed1_specimen_000.mcap")
    assert json.loads(ok("catalog", out, "--json").stdout) == []  # hidden: not a recording of it
    res = ok("simulate-cohort", "--n", "1", "--out", out, "--rate", "20", "--settle-s", "1")
    assert sorted(p.name for p in out.iterdir()) == ["seed0_specimen_000.mcap"]
    assert "removed" in res.stderr


def test_a_catalog_hash_that_is_not_a_sha256_is_refused(recs, tmp_path):
    d = folder(tmp_path, "d", {"a": recs["a"]})
    catalog = d / "catalog.csv"
    ok("catalog", str(d), "--out", str(catalog))
    frame = pd.read_csv(catalog)
    frame.loc[0, "sha256"] = "zz"
    frame.to_csv(catalog, index=False)
    one_line(["batch", "identify", catalog, "--out", tmp_path / "res", *IDENTIFY],
             "is 'zz', not a SHA-256")


@pytest.mark.parametrize("argv, match", [
    (["batch", "identify", "{rec}", "--out", "{tmp}/res", "--scheduler", ""], "--scheduler ''"),
    (["follow", "{rec}", "--serve", "--port", "0"], "--port 0: give the port to serve on"),
])
def test_absurd_door_options_found_by_hand(recs, tmp_path, argv, match):
    argv = [a.format(rec=recs["a"], tmp=tmp_path) for a in argv]
    one_line(argv, match)
    assert not (tmp_path / "res").exists()


def test_serve_uri_brackets_ipv6():
    from kneerig.viz import serve_uri

    assert serve_uri("::1", 9876) == "rerun+http://[::1]:9876/proxy"
    assert serve_uri("127.0.0.1", 9876) == "rerun+http://127.0.0.1:9876/proxy"


def _descendants(pid: int) -> set[int]:
    """The processes below ``pid`` (from /proc: children, their children, ...)."""
    children: dict[int, list[int]] = {}
    for stat_file in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat_file.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            children.setdefault(int(fields[1]), []).append(int(stat_file.parent.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def test_a_batch_killed_with_sigkill_leaves_no_worker_running(recs, tmp_path):
    """Its pool's workers watch the batch and end when it is gone (their parent is the
    forkserver, which the kernel's parent-death signal would not tie to the batch): already
    while the killed batch waits to be reaped (a zombie still answers ``kill(pid, 0)``)."""
    import signal
    import time

    from kneerig.testing import start

    d = tmp_path / "many"
    d.mkdir()
    for i in range(80):
        os.link(recs["a"], d / f"r{i:02d}.mcap")
    proc = start("batch", "identify", d, "--out", tmp_path / "res", "--workers", "2", *IDENTIFY[:-3],
                 "--no-progress")
    deadline = time.monotonic() + 60
    while len(_descendants(proc.pid)) < 4:  # forkserver, resource tracker, two workers
        assert proc.poll() is None and time.monotonic() < deadline, "the pool did not start"
        time.sleep(0.05)
    below = _descendants(proc.pid)
    proc.send_signal(signal.SIGKILL)
    if not _pidfd_works():  # the workers' fallback look cannot tell a zombie: reap it first
        assert proc.wait(30) == -signal.SIGKILL
    deadline = time.monotonic() + 15
    while [p for p in below if _running(p)]:  # (with pidfd: the batch is not reaped meanwhile)
        assert time.monotonic() < deadline, f"still running after the batch was killed: {below}"
        time.sleep(0.05)
    assert proc.wait(30) == -signal.SIGKILL


def _pidfd_works() -> bool:
    """This kernel and Python give a process descriptor (what the batch's workers wait on)."""
    try:
        os.close(os.pidfd_open(os.getpid()))
    except (AttributeError, OSError):
        return False
    return True


def _running(pid: int) -> bool:
    """``pid`` exists and is not a zombie (one that ended and waits to be reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
