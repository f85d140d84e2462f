"""Coverage of the lsq 95% intervals and the intact estimate's error, over paper-noise seeds.

A held-out knee (``bench/_paper_noise.py``: specimen 0 of ``draw_cohort(1, seed=4242)``, not the
paper's knee) is recorded by ``kneerig simulate --noise paper --rate RATE --settle-s 10`` in
process for each seed (the full protocol otherwise: two series x six loads x three repeats);
each recording is scanned once (``reduction.measure.measure_recording``) and its observations
cached, so the candidates below are compared on identical data.

Candidates for the standard errors of K (the ACL-cut joint; K_knee = K_joint - K_layer with a
known K_layer, so its coverage is the same):

* ``scatter_z``: the old default (error model with both variances from residuals, +-1.96 SE);
* ``scatter_t``: the same SEs with Student-t (dof = repeats - loads = 12);
* ``jackknife_t``: delete-one-repeat jackknife, t(12);
* ``measured_z``: ISL noise measured from the window samples (a floor: a factor >= 1 on it is
  estimated with the repeat scatter from HC2 residuals), +-1.96 SE;
* ``measured_t``: the same with t(12) -- the new default of ``identify --method lsq``.

Intact: median over seeds of |relative error| of each diagonal element of
``K_joint_intact_measured`` (lsq), per-load baselines (old) vs the series baseline (new).

Run: ``python3 bench/se_coverage.py [--seeds 120] [--rate 20] [--cache DIR]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paper_noise  # noqa: E402

from reduction.stiffness import identify_lsq, t_quantile_975  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=120)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/kneerig_se_coverage_cache"))
    args = ap.parse_args()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    z: dict[str, list[np.ndarray]] = {}
    err: dict[str, list[np.ndarray]] = {}
    for s in seeds:
        d = _paper_noise.observations(s, rate=args.rate, cache=args.cache)
        dq, df, load, noise = (d["acl_cut_segment_dq"], d["acl_cut_df"], d["acl_cut_load"],
                               d["acl_cut_segment_noise"])
        truth = np.diag(d["acl_cut_K"])
        fits = {
            "scatter_z": (identify_lsq(dq, df, groups=load), 1.959963984540054),
            "jackknife_t": (identify_lsq(dq, df, groups=load, se_method="jackknife"), None),
            "measured_z": (identify_lsq(dq, df, groups=load, noise_cov=noise), 1.959963984540054),
            "measured_t": (identify_lsq(dq, df, groups=load, noise_cov=noise), None),
        }
        fits["scatter_t"] = (fits["scatter_z"][0], None)
        for name, (fit, q) in fits.items():
            q = fit.t975 if q is None else q
            z.setdefault(name, []).append((np.diag(fit.K) - truth) / (q * np.diag(fit.K_se)))
        ti = np.diag(d["intact_K"])
        for base in ("segment", "series"):
            fit = identify_lsq(d[f"intact_{base}_dq"], d["intact_df"], groups=d["intact_load"],
                               noise_cov=d[f"intact_{base}_noise"])
            err.setdefault(f"intact_{base}", []).append(np.abs(np.diag(fit.K) / ti - 1))
        fit = identify_lsq(d["acl_cut_series_dq"], df, groups=load, noise_cov=d["acl_cut_series_noise"])
        err.setdefault("acl_cut_series", []).append(np.abs(np.diag(fit.K) / truth - 1))
        z.setdefault("measured_t_series_baseline", []).append((np.diag(fit.K) - truth) / (fit.t975 * np.diag(fit.K_se)))
        err.setdefault("acl_cut_segment", []).append(np.abs(np.diag(fits["measured_t"][0].K) / truth - 1))
    n = len(seeds)
    print(f"{n} paper-noise seeds ({args.first_seed}..{args.first_seed + n - 1}), held-out knee, "
          f"--rate {args.rate:g} Hz; t975(12) = {t_quantile_975(12):.3f}")
    print("coverage of nominal 95% intervals of the K diagonal (K11..K66) and overall:")
    for name, zz in z.items():
        c = np.mean(np.abs(np.array(zz)) < 1.0, axis=0)
        ok = bool(np.all((c >= 0.89) & (c <= 0.99)) and 0.93 <= c.mean() <= 0.97)
        print(f"  {name:28s} {' '.join(f'{x:.3f}' for x in c)}  overall {c.mean():.3f}"
              f"  {'meets 89-99% / 93-97%' if ok else 'misses the goal'}")
    print("median |relative error| of the diagonal over seeds (K11..K66), lsq with measured noise:")
    for name, e in err.items():
        e = np.array(e)
        med = np.median(e, axis=0)
        print(f"  {name:28s} {' '.join(f'{100 * x:5.2f}%' for x in med)}  worst {100 * med.max():.2f}%"
              f"  (all seeds, all elements: median {100 * np.median(e):.2f}%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
