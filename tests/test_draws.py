"""Monte Carlo through the model (knee_model/draws.py): collapse, delta method, SPD, CLI.

Expected values are computed here: the deterministic prediction by ``knee_model.predict`` (the
model's own solver, a different code path from the draws' Sherman-Morrison), the delta method by
hand (``d(K0^-1 f) = -K0^-1 dK K0^-1 f``), sample covariances with numpy.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kneerig.testing import run
from knee_model import draws
from knee_model.cases import table1_cases
from knee_model.knee import load_knee, paper_reference

IU = np.triu_indices(6)


def _sym_unit(p: int) -> np.ndarray:
    E = np.zeros((6, 6))
    i, j = IU[0][p], IU[1][p]
    E[i, j] = E[j, i] = 1.0
    return E


def _cov(knee, rel: float, seed: int = 0) -> np.ndarray:
    """A full (correlated) PSD covariance of the 21 K_knee terms, SDs ``rel`` of |K| (+ a floor)."""
    sd = rel * (np.abs(knee.K_knee[IU]) + 0.05 * np.abs(np.diag(knee.K_knee))[IU[0]])
    A = np.random.default_rng(seed).normal(size=(21, 21))
    M = A @ A.T + 21 * np.eye(21)
    R = M / np.sqrt(np.outer(np.diag(M), np.diag(M)))  # a full-rank correlation matrix
    return R * np.outer(sd, sd)


def _knee_file(tmp_path: Path, **extra) -> Path:
    doc = dict(paper_reference())
    doc.update({k: np.asarray(v).tolist() for k, v in extra.items()})
    p = tmp_path / f"knee{len(list(tmp_path.glob('knee*.json')))}.json"
    p.write_text(json.dumps(doc))
    return p


def test_zero_covariance_collapses_onto_the_deterministic_prediction(tmp_path: Path) -> None:
    knee = load_knee()
    cases = table1_cases(knee)
    K = draws.draw_stiffness(knee.K_knee, np.zeros((21, 21)), 50, seed=1)
    assert np.array_equal(K, np.broadcast_to(knee.K_knee, K.shape))  # bit for bit
    for case, summary in zip(cases, draws.case_draws(cases, K)):
        det = case.predict().case(0)
        for name, value in det.items():
            stats = summary[name]
            for st, v in zip(stats if isinstance(stats, list) else [stats], value if isinstance(value, list) else [value]):
                for key in ("mean", "p2_5", "p97_5"):
                    assert st[key] == pytest.approx(v, rel=1e-12, abs=1e-12), (case.name, name, key)
                assert st["sd"] <= 1e-12 * max(1.0, abs(v)), (case.name, name)
    # and through the CLI, on a knee file with a zero K_knee_cov
    path = _knee_file(tmp_path, K_knee_cov=np.zeros((21, 21)))
    res = run("model", "cases", "--stiffness", str(path), "--draws", "20", "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    for row in doc["cases"]:
        d = row["draws"]
        for name in ("ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg", "thz_deg", "graft_force_N",
                     "graft_elongation_mm"):
            assert set(d[name]) == {"mean", "sd", "p2_5", "p97_5"}
            assert d[name]["mean"] == pytest.approx(row[name], rel=1e-12, abs=1e-12)
        assert len(d["contact_forces_N"]) == len(row["contact_forces_N"])
        for st, v in zip(d["contact_forces_N"], row["contact_forces_N"]):
            assert st["p2_5"] == pytest.approx(v, rel=1e-12, abs=1e-12)


def test_draws_match_the_covariance_and_the_delta_method() -> None:
    knee = load_knee()
    cov = _cov(knee, 0.01)
    n = 100_000
    K = draws.draw_stiffness(knee.K_knee, cov, n, seed=7)
    # the drawn K terms: sample covariance = the given one (first order; MC error ~ 1/sqrt(n))
    X = K[:, IU[0], IU[1]]
    S = np.cov(X, rowvar=False)
    assert np.allclose(np.sqrt(np.diag(S)), np.sqrt(np.diag(cov)), rtol=0.02)
    assert np.linalg.norm(S - cov) / np.linalg.norm(cov) < 0.03
    # case 2 (no graft): ux = e1 . K0^-1 f, delta method by hand
    case = table1_cases(knee)[1]
    K0 = knee.K_without_graft()
    q = np.linalg.solve(K0, case.f)
    r = np.linalg.solve(K0, np.eye(6)[0])  # K0^-1 e1 (K0 symmetric)
    grad = np.array([-(r @ _sym_unit(p) @ q) for p in range(21)])
    sd_delta = float(np.sqrt(grad @ cov @ grad))
    summary = draws.case_draws([case], K)[0]
    assert summary["ux_mm"]["sd"] == pytest.approx(sd_delta, rel=0.03)
    # mean: the deterministic value up to second order (SE 1%) and MC error
    assert abs(summary["ux_mm"]["mean"] - q[0]) < 4 * sd_delta / np.sqrt(n) + 1e-3 * abs(q[0])
    # a Gaussian: the 95% range is about +-1.96 SD
    width = summary["ux_mm"]["p97_5"] - summary["ux_mm"]["p2_5"]
    assert width == pytest.approx(2 * 1.96 * sd_delta, rel=0.05)


def test_draws_stay_positive_definite_where_a_gaussian_would_not() -> None:
    knee = load_knee()
    cov = _cov(knee, 0.5, seed=3)  # 50% standard errors: a plain Gaussian leaves the SPD cone
    K = draws.draw_stiffness(knee.K_knee, cov, 20_000, seed=2)
    assert np.allclose(K, np.swapaxes(K, 1, 2))
    assert np.min(np.linalg.eigvalsh(K)) > 0
    z = knee.K_knee[IU] + np.random.default_rng(2).standard_normal((20_000, 21)) @ np.linalg.cholesky(cov).T
    G = np.zeros((20_000, 6, 6))
    G[:, IU[0], IU[1]] = z
    G = G + np.triu(G, 1).swapaxes(1, 2)
    assert np.mean(np.min(np.linalg.eigvalsh(G), axis=1) <= 0) > 0.05


def test_cli_draws_need_a_covariance_and_are_bounded(tmp_path: Path) -> None:
    plain = _knee_file(tmp_path)
    res = run("model", "cases", "--stiffness", str(plain), "--draws", "10")
    assert res.returncode == 2, res.stderr
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "K_knee_cov" in err[0]
    res = run("model", "predict", "--fx", "10", "--draws", "10")  # the packaged knee: none
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    path = _knee_file(tmp_path, K_knee_cov=_cov(load_knee(), 0.02))
    res = run("model", "cases", "--stiffness", str(path), "--draws", str(draws.MAX_DRAWS + 1))
    assert res.returncode == 2, res.stderr
    assert "--draws" in res.stderr
    bad = _knee_file(tmp_path, K_knee_cov=-np.eye(21))
    res = run("model", "cases", "--stiffness", str(bad), "--draws", "10")
    assert res.returncode == 2, res.stderr
    assert "positive semidefinite" in res.stderr
    # spread + estimate add; predict and sweep carry draws per row; the seed reproduces
    both = _knee_file(tmp_path, K_knee_cov=_cov(load_knee(), 0.02), K_knee_spread_cov=_cov(load_knee(), 0.02))
    args = ["model", "predict", "--stiffness", str(both), "--fx", "30", "--draws", "2000", "--seed", "5", "--json"]
    res = run(*args)
    assert res.returncode == 0, res.stderr
    a = json.loads(res.stdout)
    res = run(*args)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["draws"] == a["draws"]
    res = run("model", "predict", "--stiffness", str(path), "--fx", "30", "--draws", "2000", "--seed", "5",
                 "--json")
    assert res.returncode == 0, res.stderr
    single = json.loads(res.stdout)
    assert a["draws"]["ux_mm"]["sd"] == pytest.approx(np.sqrt(2) * single["draws"]["ux_mm"]["sd"], rel=0.1)
    res = run("model", "sweep", "acl_stiffness", "100", "300", "3", "--stiffness", str(path),
                 "--draws", "500", "--json")
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)["rows"]
    assert len(rows) == 3 and all("draws" in r for r in rows)
    for r in rows:
        assert r["draws"]["graft_force_N"]["p2_5"] < r["graft_force_N"] < r["draws"]["graft_force_N"]["p97_5"]


def test_a_cohort_spread_drawn_back_reproduces_the_cohort() -> None:
    """K_knee_spread_cov of a simulated cohort's true K: draws spread like the cohort (per term SD)."""
    from acquisition.cohort import draw_cohort

    K = np.array([d["K_knee_rad"] for d in draw_cohort(400, seed=9)])
    mean, cov = draws.spread_covariance(K)
    assert np.allclose(mean, K.mean(axis=0))
    X = K[:, IU[0], IU[1]]
    assert np.allclose(np.sqrt(np.diag(cov)), X.std(axis=0, ddof=1), rtol=1e-10)
    D = draws.draw_stiffness(mean, cov, 50_000, seed=4)
    assert np.min(np.linalg.eigvalsh(D)) > 0
    # first-order covariance: the cohort's 20% spread is large, so allow the second-order terms
    sd_draws, sd_cohort = D[:, IU[0], IU[1]].std(axis=0), X.std(axis=0, ddof=1)
    live = sd_cohort > 0  # the paper's exact zeros stay zero in a congruence cohort
    assert np.allclose(sd_draws[live], sd_cohort[live], rtol=0.15)
    assert np.all(sd_draws[~live] < 1e-9 * sd_cohort.max())
