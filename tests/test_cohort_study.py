"""End to end on a simulated cohort of 12 specimens: ``simulate-cohort`` ->
``batch identify`` -> ``study``.

The truth is read from each recording's ``simulation_truth`` record (the drawn knee and the
actual, misaligned wrench and compliance scale of every applied load), never from kneerig's
identification: the study's 95% interval of each mean K_knee diagonal term must cover the
cohort's true mean, and the paired intact - ACL-cut difference in anterior laxity (ux under the
anterior force fx) must be negative (the ACL restrains anterior drawer) and its interval must
cover the true mean difference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.helpers import read_truth
from kneerig.testing import run
from kneerig.conventions import DOF_NAMES

N = 12


RAM_DISK = Path("/dev/shm")
COHORT_BYTES = 64 * 2**20  # 12 recordings of 0.6 MB and their results, with room to spare


def _scratch(tmp_path_factory):
    """Where the cohort is written: a fresh directory on the RAM disk when there is one with room
    (each recording is flushed and fsynced every 2 s of its 1640 s session, 9,840 fsyncs in all,
    ~0.7 CPU s on a real disk), else pytest's temporary directory. Nothing else changes."""
    import shutil
    import tempfile

    try:
        if RAM_DISK.is_dir() and shutil.disk_usage(RAM_DISK).free > 4 * COHORT_BYTES:
            return Path(tempfile.mkdtemp(prefix="kneerig-cohort-", dir=RAM_DISK)), True
    except OSError:
        pass
    return tmp_path_factory.mktemp("cohort"), False


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    import shutil

    root, remove = _scratch(tmp_path_factory)
    try:
        yield _cohort_study(root)
    finally:
        if remove:
            shutil.rmtree(root, ignore_errors=True)


def _cohort_study(root: Path):
    from reduction.study import study_tables

    cohort, results = root / "cohort", root / "results"
    # 2 s blocks (the longest): the same samples as the default 0.5 s blocks, a quarter of the
    # per-block work in the writer and in identify's pass
    assert run("simulate-cohort", "--n", str(N), "--out", str(cohort), "--seed", "11",
                 "--rate", "10", "--settle-s", "10", "--block-s", "2").returncode == 0
    assert run("batch", "identify", str(cohort), "--out", str(results), "--method", "lsq",
                 "--executor", "serial", "--no-progress").returncode == 0
    files = sorted(cohort.glob("*_specimen_*.mcap"))
    truths = [read_truth(p) for p in files]
    assert len(truths) == N
    assert {_session(p)["block_samples"] for p in files} == {20}  # --block-s reached simulate
    return study_tables(results), truths


def _session(path) -> dict:
    """The ``session`` metadata record, read with the mcap library."""
    import json

    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        (doc,) = [json.loads(m.metadata["json"]) for m in make_reader(fh).iter_metadata()
                  if m.name == "session"]
    return doc


@pytest.mark.parametrize("block_s", ["0.05", "5", "nan"])  # under one sample at 10 Hz; over 2 s
def test_simulate_cohort_refuses_an_absurd_block_length(block_s, tmp_path):
    out = tmp_path / "cohort"
    code, _out, err = run("simulate-cohort", "--n", "2", "--out", out, "--rate", "10",
                          "--block-s", block_s)
    err = err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--block-s" in err[0], (code, err)
    assert not out.exists()  # refused before anything was written


def _row(frame, term, **where):
    sel = frame["term"] == term
    for k, v in where.items():
        sel &= frame[k] == v
    rows = frame[sel]
    assert len(rows) == 1, (term, where, len(rows))
    return rows.iloc[0]


def test_mean_K_diagonal_interval_covers_the_cohort_true_mean(study):
    tables, truths = study
    for i, name in enumerate(DOF_NAMES):
        true_mean = np.mean([t["specimen"]["K_knee_rad"][i][i] for t in truths])
        r = _row(tables.summary, f"K_knee[{name},{name}]", series="acl_cut")
        assert r["n"] == N
        assert r["ci_low"] <= true_mean <= r["ci_high"], (name, true_mean, r["ci_low"], r["ci_high"])


def _true_anterior_laxity_mm(truth: dict, series: str) -> float:
    """Mean over the repeats of ux under the fx load: compliance scale x C_series @ actual wrench."""
    C = np.linalg.inv(np.array(truth["K_joint_rad"][series]))
    ux = [load["compliance_scale"] * (C @ np.array(load["actual_wrench"]))[0]
          for load in truth["loads"] if load["series"] == series and load["load_index"] == 0]
    assert ux
    return float(np.mean(ux))


def test_paired_intact_minus_acl_cut_anterior_laxity(study):
    tables, truths = study
    diffs = [_true_anterior_laxity_mm(t, "intact") - _true_anterior_laxity_mm(t, "acl_cut")
             for t in truths]
    true_mean = float(np.mean(diffs))
    assert true_mean < 0  # the truth itself: cutting the ACL increases anterior laxity
    r = _row(tables.paired, "U[ux_mm,fx]")
    assert r["n"] == N
    assert r["mean"] < 0 and r["ci_high"] < 0, r.to_dict()  # the right sign, resolved
    assert r["ci_low"] <= true_mean <= r["ci_high"], (true_mean, r["ci_low"], r["ci_high"])
    # and the right magnitude: within 10% of the true mean difference
    assert abs(r["mean"] - true_mean) <= 0.1 * abs(true_mean), (r["mean"], true_mean)
