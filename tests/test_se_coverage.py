"""Honest lsq standard errors and the intact estimate (reduction/stiffness.py, reduction/observations.py).

Independent checks: the measured-noise covariance against numpy's weighted polyfit; interval
coverage in array-level trials drawn from a known error model; the series baseline's defining
least-squares property and its fallback; the intact error against the simulator's truth.
The >= 100-seed coverage on recordings is bench/se_coverage.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from scipy.stats import t as student_t

from kneerig.testing import run
from reduction.identify import IdentifyOptions, identify_recording, result_to_dict
from reduction.observations import series_observations
from reduction.stiffness import identify_lsq


def test_sample_noise_cov_matches_weighted_polyfit() -> None:
    from reduction.observations import sample_noise_cov

    rng = np.random.default_rng(0)
    true = np.diag([0.01, 0.02, 0.03, 1e-6, 2e-6, 3e-6])
    pieces, counts, S, dof = [], [], np.zeros((6, 6)), 0
    for i in range(12):
        n = 8 + i % 3
        k = rng.integers(5, 20, n).astype(float)
        t = np.arange(n, dtype=float)
        p = 0.3 + 0.01 * t[:, None] * np.arange(1, 7) + rng.multivariate_normal(np.zeros(6), true, n) / np.sqrt(k)[:, None]
        pieces.append(p)
        counts.append(k)
        # numpy's weighted linear fit, column by column
        coef = [np.polyfit(t, p[:, c], 1, w=np.sqrt(k)) for c in range(6)]
        r = np.stack([p[:, c] - np.polyval(coef[c], t) for c in range(6)], axis=1) * np.sqrt(k)[:, None]
        S += r.T @ r
        dof += n - 2
    got = sample_noise_cov(pieces, counts)
    assert np.allclose(got, S / dof, rtol=1e-9, atol=1e-15)
    assert np.allclose(np.diag(got), np.diag(true), rtol=0.25)  # and it estimates the noise


def test_intervals_cover_in_array_trials_from_the_error_model() -> None:
    """dq_i = (1 + eps_i) C f_i + eta_i, eps ~ N(0, 2%), eta ~ N(0, Sigma): 18 repeats of 6 loads."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    K = A @ A.T + 6 * np.eye(6)
    K = K * np.outer([30, 30, 60, 3e3, 3e3, 3e3], [30, 30, 60, 3e3, 3e3, 3e3]) / 900
    C = np.linalg.inv(K)
    loads = np.repeat(np.arange(6), 3)
    F = np.diag([50.0, 50, 100, 3000, 3000, 3000])
    sd = 0.04 * np.abs(np.diag(C @ F))
    Sigma = np.diag(sd**2) * 0.5 + 0.5 * np.outer(sd, sd) * np.eye(6)
    z = []
    for _ in range(200):
        df = F[loads] @ (np.eye(6) + rng.normal(0, 0.02, (6, 6)))
        dq = (1 + rng.normal(0, 0.02, (18, 1))) * (df @ C.T) + rng.multivariate_normal(np.zeros(6), Sigma, 18)
        fit = identify_lsq(dq, df, noise_cov=np.broadcast_to(Sigma, (18, 6, 6)), groups=loads)
        assert fit.dof == 12 and fit.t975 == pytest.approx(student_t.ppf(0.975, 12))
        z.append((np.diag(fit.K) - np.diag(K)) / np.diag(fit.K_ci95_halfwidth))
    inside = np.abs(np.array(z)) < 1
    assert 0.92 <= inside.mean() <= 0.99, inside.mean(axis=0)
    assert np.all(inside.mean(axis=0) >= 0.86), inside.mean(axis=0)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = []
    d = tmp_path_factory.mktemp("se")
    for seed in (11, 12, 13):
        path = d / f"s{seed}.mcap"
        # 2 s blocks: the samples, events and truth of the default 0.5 s blocks, fewer messages
        assert run("simulate", "--out", str(path), "--seed", str(seed), "--rate", "20", "--settle-s", "10",
                     "--block-s", "2").returncode == 0
        out.append(path)
    return out


@pytest.fixture(scope="module")
def lsq_results(recordings: list[Path]) -> list:
    """``identify_recording(..., method="lsq")`` of each recording, made once for the module's
    tests (a test that edits a result puts it back)."""
    return [identify_recording(p, options=IdentifyOptions(method="lsq")) for p in recordings]


def _truth(path: Path) -> dict:
    with open(path, "rb") as fh:
        for m in make_reader(fh).iter_metadata():
            if m.name == "simulation_truth":
                return json.loads(m.metadata["json"])
    raise AssertionError("no truth")


def test_series_baseline_is_the_weighted_line_and_refuses_a_moved_equilibrium(lsq_results: list) -> None:
    r = lsq_results[0]
    s, cal = r.measurement.series["intact"], r.measurement.calibration
    seg = series_observations(s, cal, baseline="segment")
    ser = series_observations(s, cal, baseline="series")
    assert ser.baseline == "series" and not ser.warnings
    assert np.array_equal(seg.dq, np.array([g.dq for g in s.segments]))
    # dq_series - dq_segment = q_baseline - line: residuals of a weighted LS line (weights = samples)
    resid = ser.dq - seg.dq
    w = np.array([g._base.n for g in s.segments], dtype=float)
    t = np.array([0.5 * sum(g.baseline_s) for g in s.segments])
    assert np.allclose(w @ resid, 0, atol=1e-9 * np.abs(resid).max())
    assert np.allclose((w * (t - t.mean())) @ resid, 0, atol=1e-6 * np.abs(resid).max() * np.ptp(t))
    # the series baseline's noise is smaller than one 5 s baseline's
    assert np.all(np.einsum("ikk->ik", ser.noise_cov) < np.einsum("ikk->ik", seg.noise_cov))
    # an equilibrium that jumped between loads (one baseline's pot volts shifted) is refused
    g = s.segments[7]
    kept = g._base.sums[0]
    g._base.sums[0] = kept + 0.02 * g._base.n  # the ISL stream's sum
    try:
        moved = series_observations(s, cal, baseline="series")
    finally:
        g._base.sums[0] = kept  # the shared result as identify made it
    assert moved.baseline == "segment" and "per-load baselines kept" in moved.warnings[0]


def test_intact_lsq_is_more_accurate_with_the_series_baseline(recordings: list[Path], lsq_results: list) -> None:
    new, old = [], []
    for path, r in zip(recordings, lsq_results):
        truth = np.diag(np.array(_truth(path)["K_joint_rad"]["intact"]))
        new.append(np.abs(np.diag(r.K_joint_intact_measured) / truth - 1))
        s = r.measurement.series["intact"]
        o = series_observations(s, r.measurement.calibration, baseline="segment")
        old.append(np.abs(np.diag(identify_lsq(o.dq, o.df, noise_cov=o.noise_cov, groups=o.load).K) / truth - 1))
        doc = result_to_dict(r)
        cov = np.array(doc["K_knee_cov"])
        se = np.array(doc["K_knee_se"])
        assert np.allclose(cov, cov.T) and np.min(np.linalg.eigvalsh(cov)) > -1e-9 * np.max(np.abs(cov))
        assert np.allclose(np.sqrt(np.diag(cov)), se[np.triu_indices(6)], rtol=1e-12)
        assert np.allclose(doc["K_knee_ci95_halfwidth"], student_t.ppf(0.975, doc["lsq"]["se_dof"]) * se)
    new, old = np.array(new), np.array(old)
    print("intact |rel err| mean per element, series baseline", new.mean(0).round(3), "per-load", old.mean(0).round(3))
    assert new.mean() < 0.85 * old.mean()
    assert np.median(new) < 0.05


def test_noise_free_recording_gives_exact_k_tiny_errors_and_no_drift_warning(tmp_path: Path) -> None:
    """Noise-free data: residuals are rounding, far above the (zero) measured noise; the noise
    floor factor absorbs that instead of inflating the scatter, and the baselines agree."""
    path = tmp_path / "none.mcap"
    assert run("simulate", "--out", str(path), "--noise", "none", "--rate", "10", "--settle-s", "5").returncode == 0
    r = identify_recording(path, options=IdentifyOptions(method="lsq"))
    truth = _truth(path)["K_joint_rad"]
    assert np.allclose(r.K_joint_acl_cut, truth["acl_cut"], rtol=1e-9, atol=1e-9 * np.abs(truth["acl_cut"]).max())
    assert np.allclose(r.K_joint_intact_measured, truth["intact"], rtol=1e-9,
                       atol=1e-9 * np.abs(truth["intact"]).max())
    assert np.all(np.diag(r.lsq_acl_cut.K_se) < 1e-9 * np.abs(np.diag(r.K_joint_acl_cut)))
    assert not any("drift" in w for w in r.warnings), r.warnings
