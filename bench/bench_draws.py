"""Time the Monte Carlo of the model: 100,000 draws of K_knee x the five Table 1 cases.

Baseline in the same run: one deterministic ``table1_cases`` prediction per case (the cost of the
model without draws), and the per-draw loop that a non-vectorized version would be (timed on
1,000 draws, scaled). Covariance: 5% standard errors on every K_knee term (independent).

Wall and CPU time are both printed (on a loaded shared machine the wall time can be several
times the CPU time). Run: ``python3 bench/bench_draws.py [--draws 100000] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from knee_model import draws  # noqa: E402
from knee_model.cases import table1_cases  # noqa: E402
from knee_model.knee import load_knee  # noqa: E402
from knee_model.predict import predict  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    knee = load_knee()
    cases = table1_cases(knee)
    cov = np.diag((0.05 * np.abs(knee.K_knee[np.triu_indices(6)])) ** 2)
    best_draw = best_cases = best_total = best_cpu = np.inf
    for r in range(args.repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        K = draws.draw_stiffness(knee.K_knee, cov, args.draws, seed=r)
        t1 = time.perf_counter()
        summaries = draws.case_draws(cases, K)
        t2 = time.perf_counter()
        best_cpu = min(best_cpu, time.process_time() - c0)
        best_draw, best_cases, best_total = min(best_draw, t1 - t0), min(best_cases, t2 - t1), min(best_total, t2 - t0)
    t0 = time.perf_counter()
    for c in cases:
        c.predict()
    t_det = time.perf_counter() - t0
    n_loop = 1000
    t0 = time.perf_counter()
    for i in range(n_loop):
        k_i = knee.replace(K_knee=K[i])
        for c in cases:
            predict(c.knee.replace(K_knee=K[i]) if c.knee is not knee else k_i, c.f, slack_mm=c.slack_mm)
    t_loop = (time.perf_counter() - t0) * args.draws / n_loop
    print(f"{args.draws} draws x {len(cases)} Table 1 cases (best of {args.repeat}):")
    print(f"  draw K (SPD, Cholesky parametrization): {best_draw:.3f} s")
    print(f"  predict + statistics, 5 cases:          {best_cases:.3f} s")
    print(f"  total:                                  {best_total:.3f} s wall, {best_cpu:.3f} s CPU "
          "(CPU time: the shared machine's load inflates wall time)")
    print(f"  deterministic 5 cases once:             {t_det * 1e3:.2f} ms")
    print(f"  per-draw Python loop (scaled from {n_loop}): {t_loop:.1f} s -> vectorized is "
          f"{t_loop / best_total:.0f}x faster")
    print(f"  case 1 ux_mm: {summaries[0]['ux_mm']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
