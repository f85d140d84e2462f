"""Monte Carlo through the model: draws of ``K_knee`` from its covariance -> distributions.

Covariance of ``K_knee`` (``(21, 21)``, the upper triangle of the 6x6 matrix in row-major order,
N, mm, rad blocks) from the knee file: ``K_knee_cov`` (the identification's standard errors, as
``identify --method lsq --out`` writes) and/or ``K_knee_spread_cov`` (specimen-to-specimen spread
of a study); when both are given they add (a new specimen of that population, as identified).

SPD by parametrization: with ``K = L L^T`` (Cholesky), the draw is ``K + dL L^T + L dL^T + dL dL^T
= (L + dL)(L + dL)^T`` where ``dL`` (lower triangle, 21 numbers) is Gaussian with the covariance that
maps through the linearization ``dK = dL L^T + L dL^T`` onto the given one. Every draw is
therefore symmetric positive (semi)definite with no rejection; its covariance matches the given one
to first order; the price is a mean shifted by ``E[dL dL^T]`` (second order in the standard errors,
PSD: draws are on average very slightly stiffer). A zero covariance gives ``dL = 0`` and every draw
is the given ``K_knee`` exactly.

Arrays: draws ``(n_draws, 6, 6)``; quantities ``(n_draws,)`` or ``(n_draws, n_points)``.
Statistics: mean, SD (ddof 1), 2.5 and 97.5 percentiles (numpy's linear interpolation).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, DOF_REPORT_NAMES
from kneerig.errors import BadFileError, BadInputError
from knee_model.knee import Knee
from knee_model.predict import Predictions, predict

MAX_DRAWS = 250_000
"""Most draws per command: ~1.2 kB of working memory per draw (K, its factor and one case's
quantities), so ~300 MB at the cap."""
MAX_SWEEP_DRAW_SOLVES = 5_000_000
"""Most sweep values x draws in one ``sweep --draws`` (time; memory is per value)."""
COV_KEYS = ("K_knee_cov", "K_knee_spread_cov")
_TRIU = np.triu_indices(6)
_TRIL = np.tril_indices(6)


MIN_DRAWS = 2
"""Fewest draws: a standard deviation and a 95% interval need two draws or more."""
MAX_RELATIVE_SE = 1.0
"""Above this ratio of a K_knee entry's standard error to the size of the matrix's entries on its
row and column, the draws say more about the covariance than about the knee: warned."""


def check_draws(n: int, *, n_values: int = 1) -> int:
    """``--draws`` bounds (one clear line)."""
    if n < MIN_DRAWS or n > MAX_DRAWS:
        raise BadInputError(f"--draws must be between {MIN_DRAWS} and {MAX_DRAWS}, got {n} (an SD "
                            "and a 95% interval need two draws or more)")
    if n * n_values > MAX_SWEEP_DRAW_SOLVES:
        raise BadInputError(f"--draws {n} x {n_values} sweep values exceeds {MAX_SWEEP_DRAW_SOLVES} solves; "
                            "use fewer draws or points")
    return n


def covariance_from_doc(doc: Any, *, source: str) -> np.ndarray | None:
    """The (21, 21) covariance of ``K_knee`` in ``doc`` (sum of :data:`COV_KEYS` present), or None."""
    if not isinstance(doc, dict):
        return None
    total = None
    for key in COV_KEYS:
        if doc.get(key) is None:
            continue
        try:
            cov = np.array(doc[key], dtype=float)
        except (TypeError, ValueError):
            raise BadFileError(f"{source}: {key} must be a 21x21 matrix of numbers") from None
        if cov.shape != (21, 21) or not np.all(np.isfinite(cov)):
            raise BadFileError(f"{source}: {key} must be a finite 21x21 matrix, got shape {cov.shape}")
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.max(np.abs(cov))))):
            raise BadFileError(f"{source}: {key} is not symmetric")
        cov = 0.5 * (cov + cov.T)
        ev = np.linalg.eigvalsh(cov)
        if ev[0] < -1e-9 * max(float(ev[-1]), 0.0):
            raise BadFileError(f"{source}: {key} is not positive semidefinite (eigenvalue {ev[0]:.3g})")
        total = cov if total is None else total + cov
    return total


def load_covariance(path: str | None) -> np.ndarray:
    """The K_knee covariance of the knee file ``path`` (``--stiffness``); one line if absent."""
    if path is None:
        raise BadInputError("--draws needs a knee file with a covariance (--stiffness FILE with "
                            "K_knee_cov, e.g. an `identify --method lsq --out` result, or K_knee_spread_cov)")
    from kneerig.jsonio import load_json_file

    doc = load_json_file(path, what="--stiffness")
    cov = covariance_from_doc(doc, source=f"--stiffness {path!r}")
    if cov is None:
        raise BadInputError(f"--draws: --stiffness {path!r} has no K_knee_cov or K_knee_spread_cov "
                            "(identify with --method lsq writes K_knee_cov)")
    return cov


def covariance_warnings(K: np.ndarray, cov: np.ndarray) -> list[str]:
    """Warnings about a covariance too wide for its ``K_knee`` (see :data:`MAX_RELATIVE_SE`):
    the first-order draws then stiffen the knee far beyond it, and predictions collapse."""
    K = np.asarray(K, dtype=float)
    se = np.sqrt(np.maximum(np.diag(np.asarray(cov, dtype=float)), 0.0))
    d = np.sqrt(np.abs(np.diag(K)))
    scale = np.outer(d, d)[_TRIU]  # sqrt(K_ii K_jj): the size of entry ij (any units)
    rel = se / np.maximum(scale, np.finfo(float).tiny)
    worst = int(np.argmax(rel))
    if not np.isfinite(rel[worst]) or rel[worst] > MAX_RELATIVE_SE:
        i, j = _TRIU[0][worst], _TRIU[1][worst]
        return [f"the covariance's standard error of K_knee[{DOF_REPORT_NAMES[i]},"
                f"{DOF_REPORT_NAMES[j]}] is {rel[worst]:.3g} times the size of that entry: the "
                "draws reflect the covariance, not the knee (check its units and values)"]
    return []


def spread_covariance(K_knees: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A study's specimens ``(n, 6, 6)`` -> (mean K_knee (6, 6), specimen-to-specimen covariance
    (21, 21) of the upper triangle, ddof 1): the ``K_knee_rad`` and ``K_knee_spread_cov`` of a
    "typical specimen" knee file for ``--draws``."""
    K = np.asarray(K_knees, dtype=float)
    if K.ndim != 3 or K.shape[1:] != (6, 6) or K.shape[0] < 2:
        raise BadInputError(f"a spread needs at least two 6x6 stiffness matrices, got shape {K.shape}")
    X = K[:, _TRIU[0], _TRIU[1]]
    return K.mean(axis=0), np.atleast_2d(np.cov(X, rowvar=False))


def _cholesky_jacobian(L: np.ndarray) -> np.ndarray:
    """J (21, 21): triu params of ``dL L^T + L dL^T`` per tril param of ``dL``."""
    J = np.zeros((21, 21))
    for p, (a, b) in enumerate(zip(*_TRIL)):
        E = np.zeros((6, 6))
        E[a, b] = 1.0
        dK = E @ L.T + L @ E.T
        J[:, p] = dK[_TRIU]
    return J


def draw_stiffness(K: np.ndarray, cov: np.ndarray, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` SPD draws ``(n, 6, 6)`` around ``K`` with covariance ``cov`` (21, 21); see module doc."""
    K = np.asarray(K, dtype=float)
    L = np.linalg.cholesky(0.5 * (K + K.T))
    J = _cholesky_jacobian(L)
    Ji = np.linalg.inv(J)
    cov_L = Ji @ cov @ Ji.T
    ev, V = np.linalg.eigh(0.5 * (cov_L + cov_L.T))
    A = V * np.sqrt(np.maximum(ev, 0.0))  # cov_L = A A^T
    z = np.random.default_rng(seed).standard_normal((n, 21))
    place = np.zeros((21, 36))  # lower-triangle parameters -> flat 6x6 (a BLAS product, not a scatter)
    place[np.arange(21), _TRIL[0] * 6 + _TRIL[1]] = 1.0
    M = (z @ (A.T @ place)).reshape(n, 6, 6)
    M += L[None]  # L + dL
    LLt = L[None] @ L.T[None]  # the same batched product as M M^T: identical bits when dL = 0
    return K[None] + (M @ np.swapaxes(M, 1, 2) - LLt)


def predict_draws(knee: Knee, K_knee_draws: np.ndarray, f: np.ndarray, *,
                  slack_mm: float | None = None) -> Predictions:
    """:func:`knee_model.predict.predict` of ``knee`` with each draw of ``K_knee`` (batched)."""
    return predict(knee, f, slack_mm=slack_mm, K0=K_knee_draws + knee.cartilage.stiffness()[None])


def percentiles(X: np.ndarray, pct: tuple[float, ...]) -> list[np.ndarray]:
    """``np.percentile(X, pct, axis=-1)`` (its default linear interpolation) by one partition."""
    n = X.shape[-1]
    h = [(n - 1) * p / 100.0 for p in pct]
    ks = sorted({int(math.floor(x)) for x in h} | {min(int(math.floor(x)) + 1, n - 1) for x in h})
    Z = np.partition(X, ks, axis=-1)
    out = []
    for x in h:
        lo = int(math.floor(x))
        hi = min(lo + 1, n - 1)
        out.append(Z[..., lo] + (x - lo) * (Z[..., hi] - Z[..., lo]))
    return out


def quantities(pred: Predictions) -> dict[str, np.ndarray]:
    """The case-object quantities of every draw (mm, degrees, N), as ``Predictions.case`` names them."""
    out: dict[str, np.ndarray] = {}
    for k, name in enumerate(DOF_REPORT_NAMES):
        out[name] = pred.q[:, k] * (DEG_PER_RAD if k >= 3 else 1.0)
    out["graft_force_N"] = pred.graft_force_N
    out["contact_forces_N"] = pred.contact_forces_N
    out["graft_elongation_mm"] = pred.graft_elongation_mm
    return out


def summarize(pred: Predictions) -> dict[str, Any]:
    """``{"ux_mm": {"mean", "sd", "p2_5", "p97_5"}, ..., "contact_forces_N": [{...} per point]}``."""
    qs = quantities(pred)
    cols = [x[:, None] if x.ndim == 1 else x for x in qs.values()]
    X = np.ascontiguousarray(np.concatenate(cols, axis=1).T)  # (n_quantities, n_draws)
    mean = X.mean(axis=1)
    sd = X.std(axis=1, ddof=1) if X.shape[1] > 1 else np.zeros(X.shape[0])
    lo, hi = percentiles(X, (2.5, 97.5))
    stats = [{"mean": float(mean[i]), "sd": float(sd[i]), "p2_5": float(lo[i]), "p97_5": float(hi[i])}
             for i in range(X.shape[0])]
    out: dict[str, Any] = {}
    i = 0
    for name, x in qs.items():
        if x.ndim == 2:
            out[name] = stats[i:i + x.shape[1]]
            i += x.shape[1]
        else:
            out[name] = stats[i]
            i += 1
    out["graft_engaged_fraction"] = float(np.mean(pred.graft_engaged))
    return out


def case_draws(cases: list, K_knee_draws: np.ndarray) -> list[dict[str, Any]]:
    """Summaries of the Table 1 ``cases`` (:func:`knee_model.cases.table1_cases`) over the same draws.

    Each case keeps its modification of the graft or cartilage and its slack (case 5: the slack of
    the given knee, a fixed length, so the engagement point moves with the draw).
    """
    return [summarize(p) for p in case_predictions(cases, K_knee_draws)]


def case_predictions(cases: list, K_knee_draws: np.ndarray) -> list[Predictions]:
    """Batched predictions of each case over the draws: one solve per distinct ``K0 = K_knee +
    K_layer`` with the load and the graft direction as right-hand sides (``a = K0^-1 f``,
    ``b = K0^-1 g``); an engaged graft then gives, exactly (Sherman-Morrison),
    ``q = a + b k (s - g.a) / (1 + k g.b)``."""
    n = K_knee_draws.shape[0]
    # group the cases by (K_layer, load): one batched solve per group, right-hand sides the load
    # and every distinct graft direction of the group's cases
    groups: dict[tuple[bytes, bytes], list[np.ndarray]] = {}
    for c in cases:
        key = (c.knee.cartilage.stiffness().tobytes(), np.asarray(c.f, dtype=float).tobytes())
        dirs = groups.setdefault(key, [])
        g = None if c.knee.graft is None else c.knee.graft.direction
        if g is not None and not any(np.array_equal(g, d) for d in dirs):
            dirs.append(g)
    solved: dict[tuple[bytes, bytes], np.ndarray] = {}
    for (layer_bytes, f_bytes), dirs in groups.items():
        K_layer = np.frombuffer(layer_bytes).reshape(6, 6)
        rhs = np.stack([np.frombuffer(f_bytes), *dirs], axis=1)  # (6, 1 + n_dirs)
        sol = np.linalg.solve(K_knee_draws + K_layer[None], np.broadcast_to(rhs, (n, 6, rhs.shape[1])))
        if not np.all(np.isfinite(sol)):
            from kneerig.errors import SingularDataError

            raise SingularDataError("a drawn joint stiffness is singular")
        solved[(layer_bytes, f_bytes)] = np.ascontiguousarray(np.moveaxis(sol, 2, 0))  # (1 + n_dirs, n, 6)
    out: list[Predictions] = []
    for c in cases:
        knee = c.knee
        key = (knee.cartilage.stiffness().tobytes(), np.asarray(c.f, dtype=float).tobytes())
        g = None if knee.graft is None else knee.graft.direction
        sol = solved[key]
        a = sol[0]
        b = None if g is None else sol[1 + next(i for i, d in enumerate(groups[key]) if np.array_equal(g, d))]
        k = 0.0 if g is None else knee.graft.stiffness_N_per_mm
        s = c.slack_mm
        q = a.copy()
        if g is None or k == 0:
            elong0 = np.zeros(n) if g is None else a @ g
            engaged = np.zeros(n, dtype=bool)
            elong = elong0
        else:
            elong0 = a @ g
            engaged = elong0 > s
            beta = b @ g
            coef = np.where(engaged, k * (s - elong0) / (1.0 + k * beta), 0.0)
            q += coef[:, None] * b
            elong = q @ g
        graft_force = np.where(engaged, k * np.maximum(elong - s, 0.0), 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(engaged, np.where(s > 0, s / elong0, 0.0), np.nan)
        kc = knee.cartilage.stiffness_N_per_mm
        contact = -kc * (q @ knee.cartilage.directions.T)
        out.append(Predictions(q=q, f=np.broadcast_to(np.asarray(c.f, dtype=float), (n, 6)),
                               graft_force_N=graft_force, graft_elongation_mm=elong, graft_engaged=engaged,
                               engage_fraction=frac, contact_forces_N=contact, slack_mm=np.full(n, s)))
    return out


def knee_with_parameter(knee: Knee, key: str, value: float) -> tuple[Knee, float | None]:
    """``knee`` with sweep parameter ``key`` (:data:`knee_model.sweep_parameters.SWEEP_PARAMETERS`)
    set to ``value`` as :func:`knee_model.sweep.sweep_predictions` sets it; returns the knee and a
    slack override (``slack_mm``) or None."""
    graft = knee.graft
    if key == "slack_mm":
        return knee, float(value)
    if key == "cartilage_stiffness":
        return knee.replace(cartilage=knee.cartilage.replace(stiffness_N_per_mm=float(value))), None
    if graft is None:
        raise BadInputError(f"the knee has no graft, so {key!r} cannot be swept")
    if key == "acl_stiffness":
        return knee.replace(graft=graft.replace(stiffness_N_per_mm=float(value))), None
    end, axis = key.split("_")[0], "xyz".index(key.split("_")[1])
    attach = "tibia_attachment_mm" if end == "tibia" else "femur_attachment_mm"
    point = np.array(getattr(graft, attach), dtype=float)
    point[axis] += value
    return knee.replace(graft=graft.replace(**{attach: point})), None


def sweep_draws(knee: Knee, key: str, values: np.ndarray, K_knee_draws: np.ndarray,
                f: np.ndarray, *, slack_mm: float | None = None) -> list[dict[str, Any]]:
    """Summaries over the same draws of K_knee at each value of sweep parameter ``key``
    (:func:`knee_model.sweep.sweep`'s knees: :func:`knee_with_parameter`), one per value."""
    rows = []
    for v in values:
        knee_v, slack_v = knee_with_parameter(knee, key, float(v))
        rows.append(summarize(predict_draws(knee_v, K_knee_draws, f,
                                            slack_mm=slack_mm if slack_v is None else slack_v)))
    return rows


def stats_text(summary: dict[str, Any], *, n: int) -> str:
    """A short text table of a summary (for the CLI without --json)."""
    lines = [f"  over {n} draws of K_knee: mean, SD, [2.5%, 97.5%]"]
    for name, s in summary.items():
        if name == "graft_engaged_fraction":
            continue
        items = s if isinstance(s, list) else [s]
        for j, st in enumerate(items):
            label = f"{name}[{j + 1}]" if isinstance(s, list) else name
            lines.append(f"    {label:22}{st['mean']:>11.4f} {st['sd']:>10.4f}  "
                         f"[{st['p2_5']:.4f}, {st['p97_5']:.4f}]")
    return "\n".join(lines)


__all__ = ["MAX_DRAWS", "MAX_SWEEP_DRAW_SOLVES", "COV_KEYS", "check_draws", "covariance_from_doc",
           "load_covariance", "spread_covariance", "draw_stiffness", "predict_draws", "case_predictions", "knee_with_parameter", "quantities", "summarize", "case_draws",
           "sweep_draws", "stats_text"]
