"""Reduction on recordings written by ``kneerig simulate`` (the acquisition stage's simulator).

Expected values come from the reference file, closed forms computed here with numpy, or the
simulator's ``simulation_truth`` record (tests may read it; the reduction never does).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from recordings import recording_format as rf
from kneerig.testing import run
from tests.helpers import REFERENCE_PATH, one_line_error, random_spd, read_truth

REF = json.loads(REFERENCE_PATH.read_text())
CUT = REF["acl_cut_series"]
K19 = np.array(CUT["K_joint_noacl_from_F_U_rad"])
F_CUT = np.array(CUT["F_diag"])
ROW_DEG = np.array([1, 1, 1, 180 / math.pi, 180 / math.pi, 180 / math.pi])[:, None]
OFF = ("--threshold-mm", "0", "--threshold-deg", "0", "--assume-diagonal-mm", "0")


def simulate(out: Path, *args: str) -> Path:
    code, _, err = run("simulate", "--out", out, "--force", *args)
    assert code == 0, err
    return out


def identify(path: Path, *args: str) -> dict:
    code, out, err = run("identify", path, "--json", *args)
    assert code == 0, err
    return json.loads(out)


def g_acl(acl: dict) -> np.ndarray:
    a, t = np.array(acl["femur_attachment_mm"]), np.array(acl["tibia_attachment_mm"])
    e = (t - a) / np.linalg.norm(t - a)
    return np.concatenate([e, np.cross(t, e)])


def g_contacts(cart: dict) -> np.ndarray:
    n = np.array([0.0, 0.0, 1.0])
    return np.array([np.concatenate([n, np.cross(p, n)]) for p in np.array(cart["contact_points_tibia_mm"])])


def table1(K_knee: np.ndarray) -> dict[str, np.ndarray]:
    """Table 1 of the paper from K_knee, the reference geometry, and a 55 N fx increment."""
    G = g_contacts(REF["cartilage"])
    ga = g_acl(REF["acl"])
    f = np.array([55.0, 0, 0, 0, 0, 0])
    out = {}
    for name, case in REF["table1"]["cases"].items():
        kg, kc = case["acl_k"], case["cartilage_k"]
        K_layer = kc * G.T @ G
        K_noacl = K_knee + K_layer
        K_int = K_noacl + kg * np.outer(ga, ga)
        if "graft_engages_at_added_fx_N" in case:
            f0 = case["graft_engages_at_added_fx_N"]
            q_slack = np.linalg.solve(K_noacl, f * f0 / 55.0)
            q_taut = np.linalg.solve(K_int, f * (55.0 - f0) / 55.0)
            q = q_slack + q_taut
            graft = kg * ga @ q_taut
        else:
            q = np.linalg.solve(K_int, f)
            graft = kg * ga @ q
        contact = -kc * G @ q
        out[name] = np.array([q[0], math.degrees(q[3]), math.degrees(q[5]), graft, contact[0], contact[1]])
    return out


@pytest.fixture(scope="session")
def paper_none(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate(tmp_path_factory.mktemp("sim") / "paper_none.mcap", "--noise", "none", "--rate", "50")


def test_paper_knee_thresholds_off_reproduces_eq19_and_table1(paper_none: Path) -> None:
    doc = identify(paper_none, *OFF)
    K = np.array(doc["K_joint_acl_cut"])
    assert np.all(np.abs(np.diag(K) / np.diag(K19) - 1) < 1e-3)
    assert doc["F"]["acl_cut"] == pytest.approx(list(F_CUT), rel=1e-6)
    # the identified K_knee fed to the paper's model reproduces Table 1 within 1%
    ours = table1(np.array(doc["K_knee_rad"]))
    for name, case in REF["table1"]["cases"].items():
        expected = np.array(case["recomputed"])
        assert np.all(np.abs(ours[name] - expected) <= 0.01 * np.abs(expected) + 2e-3), (name, ours[name], expected)
    # the model's own command on the hand-off file agrees (it loads the result directly)
    assert doc["validation"]["significant_differences"] == 0
    assert doc["acl"] == REF["acl"] and doc["cartilage"] == REF["cartilage"]


def test_paper_knee_default_thresholds_are_the_papers_steps(paper_none: Path) -> None:
    doc = identify(paper_none)
    # the paper's steps by hand on the exact response U = K^-1 F
    U = np.linalg.solve(K19, np.diag(F_CUT)) * ROW_DEG  # mm, deg
    assert U[3, 5] == pytest.approx(-0.488, abs=1e-3)
    thr = np.array([0.5] * 3 + [0.5] * 3)[:, None]
    U[(np.abs(U) < thr) & ~np.eye(6, dtype=bool)] = 0.0
    for j in range(6):
        if abs(U[j, j]) < 0.5:
            U[j, j] = 0.5 if j < 3 else 0.5
    U_rad = U / ROW_DEG
    Fm = np.diag(F_CUT)
    U_adj = 0.5 * (U_rad + np.linalg.inv(Fm) @ U_rad.T @ Fm)
    K_hand = Fm @ np.linalg.inv(U_adj)
    K = np.array(doc["K_joint_acl_cut"])
    assert np.allclose(K, 0.5 * (K_hand + K_hand.T), rtol=1e-6, atol=1e-6)
    # not idempotent: K44 and K66 move by about 7% from eq 19
    for i in (3, 5):
        assert 0.05 < abs(K[i, i] / K19[i, i] - 1) < 0.09
    assert np.allclose(doc["U_adjusted"]["acl_cut"], U_adj * ROW_DEG, atol=1e-9)


def test_random_spd_specimens_recovered(tmp_path: Path) -> None:
    G = g_contacts(REF["cartilage"])
    K_layer = 25.0 * G.T @ G
    for seed in (21, 22, 23):
        K_knee = random_spd(seed)
        spec = tmp_path / f"spec{seed}.json"
        spec.write_text(json.dumps({"K_knee_rad": K_knee.tolist(), "acl": REF["acl"], "cartilage": REF["cartilage"]}))
        rec = simulate(tmp_path / f"spd{seed}.mcap", "--noise", "none", "--rate", "20", "--specimen", spec,
                       "--series", "acl_cut", "--settle-s", "10")
        doc = identify(rec, *OFF)
        K_true = K_knee + K_layer
        K = np.array(doc["K_joint_acl_cut"])
        assert np.linalg.norm(K - K_true) / np.linalg.norm(K_true) < 1e-3
        assert np.linalg.norm(np.array(doc["K_knee_rad"]) - K_knee) / np.linalg.norm(K_knee) < 1e-3
        assert any("validation skipped" in w for w in doc["warnings"])


def test_paper_noise_lsq_vs_paper_and_coverage(tmp_path: Path) -> None:
    """>= 20 seeds of paper-level noise: lsq at least as accurate as the paper method on the
    diagonal, and its nominal 95% intervals (+-t975(dof) SE, ISL noise measured from the window
    samples) cover the truth at about that rate (bench/se_coverage.py: >= 100 seeds)."""
    from reduction.identify import IdentifyOptions, identify_recording
    from scipy.stats import t as student_t

    seeds = list(range(20))
    paths = [tmp_path / f"n{s}.mcap" for s in seeds]
    # 2 s blocks: the same samples as the default 0.5 s blocks (the block is the file's
    # packaging), a quarter of the messages to write and read
    common = ["--noise", "paper", "--rate", "20", "--series", "acl_cut", "--settle-s", "10",
              "--block-s", "2"]
    for s, p in zip(seeds, paths):  # in-process: no interpreter start-up per recording
        simulate(p, "--seed", str(s), *common)
    err_paper, err_lsq, z = [], [], []
    t975 = float(student_t.ppf(0.975, 18 - 6))  # 18 repeats, 6 loads: the replication dof
    for p in paths:
        truth = np.array(read_truth(p)["K_joint_rad"]["acl_cut"])
        r = identify_recording(p, options=IdentifyOptions(method="lsq"))
        K_paper = r.paper_acl_cut.K_joint
        K_lsq = r.K_joint_acl_cut
        fit = r.lsq_acl_cut
        assert fit.dof == 12 and fit.t975 == pytest.approx(t975, rel=1e-12)
        # the covariance's diagonal is the squared SE (upper-triangle order)
        iu = np.triu_indices(6)
        assert np.allclose(np.sqrt(np.diag(fit.K_cov)), fit.K_se[iu], rtol=1e-12)
        d = np.diag(truth)
        err_paper.append(np.diag(K_paper) / d - 1)
        err_lsq.append(np.diag(K_lsq) / d - 1)
        z.append((np.diag(K_lsq) - d) / np.diag(fit.K_ci95_halfwidth))
    rms_paper = np.sqrt(np.mean(np.square(err_paper), axis=0))
    rms_lsq = np.sqrt(np.mean(np.square(err_lsq), axis=0))
    # at least as accurate on every diagonal element (10% slack for seed-to-seed chance), and
    # clearly better overall
    assert np.all(rms_lsq <= 1.1 * rms_paper), (rms_lsq, rms_paper)
    assert rms_lsq.mean() < 0.6 * rms_paper.mean()
    inside = np.abs(np.array(z)) < 1.0
    coverage = float(np.mean(inside))
    print(f"rms rel error diag paper {rms_paper.round(4)} lsq {rms_lsq.round(4)}; coverage {coverage:.3f} "
          f"per element {inside.mean(axis=0).round(2)}")
    # 120 seeds (bench/se_coverage.py): 0.93-0.98 per element, ~0.96 overall; 120 intervals here,
    # so +-0.04 is about two binomial SDs
    assert 0.90 <= coverage <= 1.0, coverage
    assert np.all(inside.mean(axis=0) >= 0.80), inside.mean(axis=0)


def test_block_decode_fast_path_matches_protobuf(paper_none: Path) -> None:
    from mcap.reader import make_reader

    SampleBlockPB, _ = rf.message_classes()
    n = 0
    with open(paper_none, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=list(rf.SAMPLE_TOPICS)):
            fast = rf.decode_sample_block(message.data)
            pb = SampleBlockPB.FromString(message.data)
            assert fast.sequence == pb.sequence and fast.t0_ns == pb.t0_ns and fast.period_ns == pb.period_ns
            assert fast.volts.shape == (pb.n_samples, pb.n_channels)
            assert np.array_equal(fast.volts.reshape(-1), np.array(pb.volts))
            n += 1
            if n >= 400:
                break
    assert n == 400


def test_truncated_simulated_recording(paper_none: Path, tmp_path: Path) -> None:
    data = paper_none.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])  # inside the ACL-cut series
    code, _, err = run("identify", cut)
    line = one_line_error(err)
    assert code == 2 and "acl_cut" in line and "truncated" in line
