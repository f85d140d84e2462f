"""``kneerig simulate-cohort`` and the cohort spread model (acquisition/cohort.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from acquisition.cohort import SIGMA_DOF, SIGMA_ELEMENTS, draw_cohort, recording_seed
from kneerig.knee import paper_reference
from kneerig.testing import run

REPO = Path(__file__).resolve().parents[1]


def _metadata(path: Path) -> dict[str, dict]:
    with open(path, "rb") as fh:
        return {m.name: json.loads(m.metadata["json"]) for m in make_reader(fh).iter_metadata()
                if "json" in m.metadata}


def test_spread_is_the_stated_congruence() -> None:
    ref = paper_reference()
    K0 = np.array(ref["K_knee_rad"])
    docs = draw_cohort(3000, seed=5)
    K = np.array([d["K_knee_rad"] for d in docs])
    assert np.all(np.linalg.eigvalsh(K) > 0) and np.allclose(K, np.swapaxes(K, 1, 2))
    # K_ab / K0_ab = exp(sigma (z_a + z_b)): log ratio of a coupling = mean of the two diagonals'
    ld = np.log(np.diagonal(K, axis1=1, axis2=2) / np.diag(K0))  # = 2 sigma z
    for a, b in ((0, 4), (1, 5), (2, 3)):
        if K0[a, b] != 0:
            assert np.allclose(np.log(K[:, a, b] / K0[a, b]), 0.5 * (ld[:, a] + ld[:, b]), atol=1e-9)
    assert np.allclose(ld.std(axis=0), 2 * SIGMA_DOF, rtol=0.08)
    assert np.allclose(ld.mean(axis=0), 0.0, atol=0.02)
    lk = np.log([d["acl"]["stiffness_N_per_mm"] / ref["acl"]["stiffness_N_per_mm"] for d in docs])
    assert abs(lk.std() - SIGMA_ELEMENTS) < 0.01
    assert draw_cohort(3, seed=5)[2] == docs[2]  # specimen i does not depend on N


def test_simulate_cohort_writes_one_recording_each_truth_hidden(tmp_path: Path) -> None:
    out = tmp_path / "cohort"
    cmd = ["simulate-cohort", "--n", "2", "--out", str(out), "--seed", "3", "--rate", "10", "--settle-s", "5"]
    res = run(*cmd)
    assert res.returncode == 0, res.stderr
    files = sorted(p.name for p in out.iterdir())
    assert files == ["seed3_specimen_000.mcap", "seed3_specimen_001.mcap"]
    docs = draw_cohort(2, seed=3)
    for i, doc in enumerate(docs):
        md = _metadata(out / files[i])
        truth = md["simulation_truth"]
        assert np.array_equal(truth["specimen"]["K_knee_rad"], doc["K_knee_rad"])
        assert truth["seed"] == recording_seed(3, i)
        assert md["session"]["specimen_id"] == f"seed3_specimen_{i:03d}"
        for name, rec in md.items():  # the drawn stiffness appears nowhere but the truth record
            if name != "simulation_truth":
                assert "K_knee_rad" not in json.dumps(rec), name
    before = (out / files[0]).read_bytes()
    again = run(*cmd)
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1 and "--force" in again.stderr
    assert (out / files[0]).read_bytes() == before
    bad = run(*cmd[:2], "0", *cmd[3:])
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
