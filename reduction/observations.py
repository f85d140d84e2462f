"""Repeat-level observations of a series for least squares, with their measured ISL noise.

Per usable segment ``i`` of a series: ``dq_i = q(window mean volts) - q_baseline_i`` and
``df_i`` as in :mod:`reduction.measure` (the load cell's own per-segment baseline). The noise of
the potentiometers is measured, not assumed: the per-sample covariance ``S`` (6, 6) [q, q] of the
block means inside every read window (linear trend removed, weighted by block sample counts,
pooled over the series) gives each observation's additive noise covariance
``S (1/N_window_i + v_baseline_i)``.

Baselines (``baseline=``):

* ``"segment"``: the 5 s before each load (the paper's and :mod:`reduction.measure`'s).
* ``"series"``: the unloaded pose fitted over every baseline of the series as a straight line in
  time (equilibrium + slow drift), evaluated at each load. The baseline noise then averages over
  all ``n`` baselines (variance ``~1/(n N_b)`` instead of ``1/N_b``); used when the baselines lie
  on that line within their noise (chi-square per dof below :data:`DRIFT_CHI2_LIMIT`), otherwise
  the per-segment baselines are kept, with a warning.

Arrays: ``dq`` (n_obs, 6) mm, rad; ``df`` (n_obs, 6) N, N mm; ``noise_cov`` (n_obs, 6, 6);
``load`` (n_obs,) load index 0..5.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kneerig.conventions import DOF_NAMES
from kneerig.errors import BadInputError

from reduction.calibration import Calibration, compute_q_f
from reduction.measure import SeriesMeasurement

BASELINES = ("segment", "series")
DRIFT_NOISE_FLOOR = np.array([1e-6] * 3 + [1e-8] * 3)
"""Per-sample SD (mm, rad) below which a measured ISL noise is taken as this floor in the drift
test (noise-free data: the baselines then agree to rounding, far below it)."""
DRIFT_CHI2_LIMIT = 3.0
"""Mean squared baseline residual about the drift line, in units of its expected noise variance,
above which the series baseline is refused (the equilibrium moved more than a straight line)."""


@dataclass(frozen=True, slots=True)
class SeriesObservations:
    """Observations of one series for :func:`reduction.stiffness.identify_lsq`."""

    dq: np.ndarray
    df: np.ndarray
    load: np.ndarray
    noise_cov: np.ndarray | None
    baseline: str
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = self.dq.shape[0]
        if self.dq.shape != (n, 6) or self.df.shape != (n, 6) or self.load.shape != (n,):
            raise ValueError("dq, df must be (n, 6) and load (n,)")
        if self.noise_cov is not None and self.noise_cov.shape != (n, 6, 6):
            raise ValueError(f"noise_cov must be ({n}, 6, 6), got {self.noise_cov.shape}")


def sample_noise_cov(pieces_q: list[np.ndarray], counts: list[np.ndarray]) -> np.ndarray | None:
    """Per-sample covariance (6, 6) of q from per-block means (each ``(n_blocks, 6)``, ``counts``
    samples per block), linear trend removed per window, pooled; None with < 3 blocks anywhere."""
    S = np.zeros((6, 6))
    dof = 0
    for p, k in zip(pieces_q, counts):
        p = np.asarray(p, dtype=float)
        k = np.asarray(k, dtype=float)
        if p.shape[0] < 3:
            continue
        t = np.arange(p.shape[0], dtype=float)
        A = np.stack([np.ones_like(t), t - t.mean()], axis=1)
        sw = np.sqrt(k)[:, None]
        c, *_ = np.linalg.lstsq(A * sw, p * sw, rcond=None)
        r = (p - A @ c) * sw  # block mean residual scaled to per-sample variance
        S += r.T @ r
        dof += p.shape[0] - 2
    if dof == 0:
        return None
    return S / dof


def series_observations(series: SeriesMeasurement, calibration: Calibration, *,
                        baseline: str = "segment") -> SeriesObservations:
    """The usable segments of ``series`` as (dq, df, load, noise_cov); see the module docstring."""
    if baseline not in BASELINES:
        raise BadInputError(f"baseline must be one of {BASELINES}, got {baseline!r}")
    segs = list(series.segments)
    dq = np.array([s.dq for s in segs], dtype=float)
    df = np.array([s.df for s in segs], dtype=float)
    load = np.array([s.load_index for s in segs], dtype=int)
    warnings: list[str] = []
    have = all(s._win is not None and s._base is not None and s.pieces_q is not None for s in segs)
    if not have or not segs:
        return SeriesObservations(dq=dq, df=df, load=load, noise_cov=None, baseline="segment")
    counts = [np.array([p[3] for p in s._win.pieces], dtype=float) for s in segs]
    S = sample_noise_cov([s.pieces_q for s in segs], counts)
    if S is None:
        return SeriesObservations(dq=dq, df=df, load=load, noise_cov=None, baseline="segment")
    n_w = np.array([s._win.n for s in segs], dtype=float)
    n_b = np.array([s._base.n for s in segs], dtype=float)
    v_base = 1.0 / n_b
    used = "segment"
    if baseline == "series" and len(segs) >= 4:
        vb = np.array([s._base.mean()[0] for s in segs])
        vl = np.array([s._base.mean()[1] for s in segs])
        qb, _ = compute_q_f(vb, vl, calibration, series.T_eq)
        t = np.array([0.5 * (s.baseline_s[0] + s.baseline_s[1]) for s in segs])
        tc = t - t.mean()
        A = np.stack([np.ones_like(tc), tc], axis=1)
        wb = n_b / n_b.mean()  # baselines of more samples weigh more
        sw = np.sqrt(wb)[:, None]
        c, *_ = np.linalg.lstsq(A * sw, qb * sw, rcond=None)
        resid = qb - A @ c
        var = np.maximum(np.diag(S), DRIFT_NOISE_FLOOR**2)
        chi2 = np.sum(resid**2 * n_b[:, None], axis=0) / var / (len(segs) - 2)
        if np.all(chi2 < DRIFT_CHI2_LIMIT):
            q_line = A @ c
            dq = dq + (qb - q_line)  # dq_i = q_window_i - line(t_i)
            AtWA_inv = np.linalg.inv((A * wb[:, None]).T @ A)
            v_base = np.einsum("ij,jk,ik->i", A, AtWA_inv, A) / n_b.mean()
            used = "series"
        else:
            worst = int(np.argmax(chi2))
            warnings.append(f"{series.series}: the unloaded pose moved between loads beyond a straight-line "
                            f"drift ({DOF_NAMES[worst]}: {chi2[worst]:.1f} x its noise); per-load "
                            "baselines kept")
    noise_cov = (1.0 / n_w + v_base)[:, None, None] * S[None]
    return SeriesObservations(dq=dq, df=df, load=load, noise_cov=noise_cov, baseline=used, warnings=warnings)


__all__ = ["BASELINES", "DRIFT_CHI2_LIMIT", "DRIFT_NOISE_FLOOR", "SeriesObservations", "sample_noise_cov", "series_observations"]
