"""Laxity: end-of-hold load–displacement points and the tangent stiffness at each flexion angle.

Input: :class:`recordings.simvitro.SimVitroTrial` records (holds already detected).

Arrays and units
----------------
Degrees of freedom :data:`recordings.simvitro.LAXITY_DOFS` = (medial, posterior, superior,
valgus, internal_rotation): displacements ``d`` in mm (translations) and rad (rotations),
generalized forces ``f`` in N and N mm, in the same senses (the trial's sign convention).
For the ``m`` loaded DOFs ``L`` of one flexion angle: ``K``, ``K_se``, ``C`` are ``(m, m)``
(N/mm, N/rad, N mm/mm, N mm/rad); the coupled motion of the unloaded DOFs ``U`` is
``(len(U), m)`` (mm or rad per N or N mm).

Model
-----
Over the holds within the small-load range (every load within ``max_force_N`` /
``max_moment_Nmm`` of its trial's neutral level, by the commanded load when recorded),
``d_L = a_trial + C f_L`` with a
symmetric positive-definite compliance ``C`` and one intercept per trial and DOF, fitted by
weighted least squares (weights per DOF from the residuals, feasible GLS; over SPD matrices by a
Cholesky factor if the plain fit is not positive definite). ``K = C^-1`` is the stiffness over
the loaded DOFs with the others load-free; standard errors by the delta method
``dK = -K dC K``. The unloaded DOFs: ``d_U = b_trial + G f_L`` by ordinary least squares, ``G``
the coupled motion per unit load. (``reduction.stiffness.identify_lsq`` is fixed to 6x6 without
intercepts, so it is not reused here.)

Loaded DOFs, neutral level, preload
-----------------------------------
Each trial's *neutral level* of a DOF is the load (commanded when recorded) that most of its
holds share (levels within :data:`NEUTRAL_FRACTION` of the range are one). A hold loads the DOFs
whose load differs from that level by more than :data:`NEUTRAL_FRACTION` of the range, and is
neutral when it loads none; the small-load range applies to that difference. A DOF whose
neutral level is not zero carries a *preload* (reported per angle, ``preload``); K is the
tangent about the preloaded state (the per-trial intercepts take up the constant part).
Holds that load two DOFs at once (combined loading) enter the fit as they are (their load
vector is in ``f_L``) and are left out of the levels table, with a warning naming them.

The levels table
----------------
Per flexion angle, per loaded DOF and commanded load level (the difference from the neutral
level, every level of the protocol, within the range or not): the number of holds and the mean
and SD over them of each DOF's displacement from its trial's neutral holds (mm, rad). The total
laxity of a DOF at a level is its displacement at ``+level`` minus that at ``-level``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from recordings import simvitro as _sv
from recordings.simvitro import LAXITY_DOFS, SimVitroTrial, load_clusters, neutral_level
from kneerig.conditioning import balance, require_below_ceiling, require_well_conditioned
from kneerig.conventions import RAD_PER_DEG
from kneerig.errors import BadInputError, SingularDataError
from kneerig.jcs import JCS_NAMES, one_side, q_signs
from kneerig.options import default_of
from reduction.options import LaxityOptions

DEFAULT_MAX_FORCE_N = default_of(LaxityOptions, "max_force_N")
DEFAULT_MAX_MOMENT_NMM = default_of(LaxityOptions, "max_moment_Nm") * 1000.0  # N m -> N mm
DEFAULT_FLEXION_TOLERANCE_DEG = default_of(LaxityOptions, "flexion_tolerance_deg")
LOAD_RANGE_SLACK = 0.02
"""A hold's load may exceed the range by this fraction (measured loads scatter around commanded)."""
NEUTRAL_FRACTION = _sv.NEUTRAL_FRACTION
"""A hold's load within this fraction of the range of its trial's neutral level does not load
that DOF; load levels closer than this are one level."""
LAXITY_FORMAT = "kneerig.laxity.v1"
"""The ``format`` of the laxity document (``kneerig laxity --json``)."""

_GEN = [JCS_NAMES.index(d) for d in LAXITY_DOFS]  # columns of q_gen / f_gen
_IS_ROT = np.array([d in ("valgus", "internal_rotation") for d in LAXITY_DOFS])


def _force_unit(dof: str) -> str:
    return "Nmm" if dof in ("valgus", "internal_rotation") else "N"


def _disp_unit(dof: str) -> str:
    return "rad" if dof in ("valgus", "internal_rotation") else "mm"


def _limits(max_force_N: float, max_moment_Nmm: float) -> np.ndarray:
    return np.where(_IS_ROT, max_moment_Nmm, max_force_N)


# --------------------------------------------------------------------------------------------
# the hold table
# --------------------------------------------------------------------------------------------
def hold_table(trials: Sequence[SimVitroTrial], *, max_force_N: float = DEFAULT_MAX_FORCE_N,
               max_moment_Nmm: float = DEFAULT_MAX_MOMENT_NMM) -> Any:
    """One row per hold of every trial: end-of-hold means and SDs (a pandas DataFrame).

    Columns: ``trial``, ``flexion_deg`` (the trial's), ``hold``, ``start_s``, ``end_s``,
    ``n_window``, ``loaded_dof`` (``"none"`` for a neutral hold, ``"a+b"`` for combined
    loading), ``load`` (the measured generalized force of the (most) loaded DOF less its
    neutral level), ``level`` (the same from the commanded load when recorded), ``in_range``
    (every DOF's load within the small-load range of its neutral level), then for each DOF
    ``f0_<dof>_<N|Nmm>`` (the trial's neutral level), and ``f_<dof>_<N|Nmm>``, ``f_<dof>_sd``,
    ``d_<dof>_<mm|rad>``, ``d_<dof>_sd``.
    """
    import pandas as pd

    limits = _limits(max_force_N, max_moment_Nmm)
    tol = NEUTRAL_FRACTION * limits
    rows = []
    for ti, tr in enumerate(trials):
        with np.errstate(over="ignore", invalid="ignore"):  # absurd values: _require_plausible
            means = [tr.hold_means(h) for h in tr.holds]
        if not means:
            continue
        sel_all = np.array([(m["f_commanded"] if "f_commanded" in m else m["f_mean"])[_GEN]
                            for m in means])
        neutral = np.array([neutral_level(sel_all[:, j], tol[j]) for j in range(len(LAXITY_DOFS))])
        for h, m, f_sel in zip(tr.holds, means, sel_all):
            f = m["f_mean"][_GEN]
            dev = f_sel - neutral
            ratio = np.abs(dev) / limits
            on = [j for j in range(len(LAXITY_DOFS)) if ratio[j] > NEUTRAL_FRACTION]
            k = max(on, key=lambda j: ratio[j]) if on else int(np.argmax(ratio))
            loaded = "+".join(LAXITY_DOFS[j] for j in on) if on else "none"
            row: dict[str, Any] = {
                "trial": tr.name, "trial_index": ti, "flexion_deg": tr.flexion_deg, "hold": h.index,
                "start_s": h.start_s, "end_s": h.end_s, "n_window": h.i1 - h.window_i0,
                "loaded_dof": loaded, "load": float(f[k] - neutral[k]) if on else 0.0,
                "level": float(dev[k]) if on else 0.0,
                "in_range": bool(np.all(ratio <= 1.0 + LOAD_RANGE_SLACK)),
            }
            for j, dof in enumerate(LAXITY_DOFS):
                row[f"f0_{dof}_{_force_unit(dof)}"] = float(neutral[j])
            for j, dof in enumerate(LAXITY_DOFS):
                row[f"f_{dof}_{_force_unit(dof)}"] = float(f[j])
                row[f"f_{dof}_sd"] = float(m["f_sd"][_GEN][j])
                row[f"d_{dof}_{_disp_unit(dof)}"] = float(m["q_mean"][_GEN][j])
                row[f"d_{dof}_sd"] = float(m["q_sd"][_GEN][j])
            rows.append(row)
    return pd.DataFrame(rows)


def _f_columns() -> list[str]:
    return [f"f_{d}_{_force_unit(d)}" for d in LAXITY_DOFS]


def _d_columns() -> list[str]:
    return [f"d_{d}_{_disp_unit(d)}" for d in LAXITY_DOFS]


# --------------------------------------------------------------------------------------------
# the tangent stiffness
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class FlexionStiffness:
    """Tangent stiffness at one flexion angle (see the module docstring for units).

    Attributes
    ----------
    flexion_deg : float
    loaded_dofs, coupled_dofs : tuple of str
    K, K_se, C : numpy.ndarray, shape (m, m)
    coupling, coupling_se : numpy.ndarray, shape (len(coupled_dofs), m)
    residual_sd : numpy.ndarray, shape (m,)
    n_holds, n_trials : int
    constrained : bool
    side : str
    warnings : list of str
    preload : dict
        ``{dof: load}`` (N, N mm): the neutral level of every DOF that holds a load at rest
        (mean over the angle's trials); K is the tangent about that state.
    levels : tuple of dict
        The levels table (module docstring): ``{"dof", "load", "n_holds", "displacement":
        {dof: mean}, "displacement_sd": {dof: sd or None}}`` (N or N mm; mm or rad).
    total_laxity : tuple of dict
        ``{"dof", "load", "total"}``: at each level ``load`` (> 0) applied both ways, the
        DOF's displacement at ``+load`` minus that at ``-load`` (mm or rad).
    """

    flexion_deg: float
    loaded_dofs: tuple[str, ...]
    K: np.ndarray
    K_se: np.ndarray
    C: np.ndarray
    coupled_dofs: tuple[str, ...]
    coupling: np.ndarray
    coupling_se: np.ndarray
    residual_sd: np.ndarray
    n_holds: int
    n_trials: int
    constrained: bool
    side: str
    warnings: list[str] = field(default_factory=list)
    preload: dict[str, float] = field(default_factory=dict)
    levels: tuple[dict[str, Any], ...] = ()
    total_laxity: tuple[dict[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if set(self.preload) - set(LAXITY_DOFS):
            raise ValueError(f"preload names unknown DOFs {sorted(set(self.preload) - set(LAXITY_DOFS))}")
        for entry in self.levels:
            if set(entry) != {"dof", "load", "n_holds", "displacement", "displacement_sd"}:
                raise ValueError(f"a levels entry has the keys {sorted(entry)}")
        m = len(self.loaded_dofs)
        for name in ("K", "K_se", "C"):
            if getattr(self, name).shape != (m, m):
                raise ValueError(f"{name} must be ({m}, {m})")
        if self.coupling.shape != (len(self.coupled_dofs), m):
            raise ValueError("coupling has the wrong shape")

    def q_axes(self) -> tuple[tuple[str, ...], np.ndarray]:
        """K in kneerig's q components (small motion; mirrored for a left knee): (names, K_q)."""
        from kneerig.conventions import DOF_NAMES

        table = q_signs(self.side)
        idx = [table[JCS_NAMES.index(d)] for d in self.loaded_dofs]
        s = np.array([sign for _, sign in idx])
        return tuple(DOF_NAMES[i] for i, _ in idx), self.K * np.outer(s, s)

    def to_dict(self) -> dict[str, Any]:
        names, Kq = self.q_axes()
        return {
            "flexion_deg": self.flexion_deg, "loaded_dofs": list(self.loaded_dofs),
            "K": self.K.tolist(), "K_se": self.K_se.tolist(), "C": self.C.tolist(),
            "n_holds": self.n_holds, "n_trials": self.n_trials,
            "coupled_dofs": list(self.coupled_dofs), "coupling": self.coupling.tolist(),
            "coupling_se": self.coupling_se.tolist(), "residual_sd": self.residual_sd.tolist(),
            "constrained": self.constrained, "side": self.side,
            "K_q_axes": {"dofs": list(names), "K": Kq.tolist()}, "warnings": list(self.warnings),
            "preload": dict(self.preload),
            "levels": [{**e, "displacement": dict(e["displacement"]),
                        "displacement_sd": dict(e["displacement_sd"])} for e in self.levels],
            "total_laxity": [dict(e) for e in self.total_laxity],
        }


@dataclass(frozen=True, slots=True)
class LaxityResult:
    """Holds table and the tangent stiffness at each flexion angle."""

    table: Any
    flexion: tuple[FlexionStiffness, ...]
    max_force_N: float
    max_moment_Nmm: float
    warnings: list[str] = field(default_factory=list)

    def levels_frame(self) -> Any:
        """The levels table of every flexion angle as a pandas DataFrame, one row per loaded
        DOF and level: ``flexion_deg``, ``dof``, ``load`` (N or N mm), ``load_unit``,
        ``n_holds``, ``d_<dof>_<mm|rad>`` and ``d_<dof>_sd`` for each DOF, and
        ``total_laxity`` (the DOF's displacement at ``+|load|`` minus at ``-|load|``, mm or
        rad; NaN where the level was not applied both ways)."""
        import pandas as pd

        rows = []
        for fs in self.flexion:
            totals = {(t["dof"], t["load"]): t["total"] for t in fs.total_laxity}
            for e in fs.levels:
                row: dict[str, Any] = {"flexion_deg": fs.flexion_deg, "dof": e["dof"],
                                       "load": e["load"], "load_unit": _force_unit(e["dof"]),
                                       "n_holds": e["n_holds"]}
                for d in LAXITY_DOFS:
                    row[f"d_{d}_{_disp_unit(d)}"] = e["displacement"][d]
                    sd = e["displacement_sd"][d]
                    row[f"d_{d}_sd"] = math.nan if sd is None else sd
                tol = NEUTRAL_FRACTION * (self.max_moment_Nmm if _IS_ROT[LAXITY_DOFS.index(e["dof"])]
                                          else self.max_force_N)
                row["total_laxity"] = next((v for (d, lv), v in totals.items() if d == e["dof"]
                                            and abs(lv - abs(e["load"])) <= tol), math.nan)
                rows.append(row)
        columns = (["flexion_deg", "dof", "load", "load_unit", "n_holds"]
                   + [c for d in LAXITY_DOFS for c in (f"d_{d}_{_disp_unit(d)}", f"d_{d}_sd")]
                   + ["total_laxity"])
        return pd.DataFrame(rows, columns=columns)

    def to_dict(self) -> dict[str, Any]:
        return {"format": LAXITY_FORMAT, "flexion": [f.to_dict() for f in self.flexion],
                "units": {"force": "N", "moment": "N mm", "translation": "mm", "rotation": "rad"},
                "max_force_N": self.max_force_N, "max_moment_Nmm": self.max_moment_Nmm,
                "dofs": list(LAXITY_DOFS), "warnings": list(self.warnings)}


def _group_flexion(angles: Sequence[float], tol: float) -> list[list[int]]:
    order = sorted(range(len(angles)), key=lambda i: angles[i])
    groups: list[list[int]] = []
    for i in order:
        if groups and angles[i] - angles[groups[-1][0]] <= tol:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def _sym_design(x: np.ndarray) -> np.ndarray:
    """Rows for ``y = C x`` with symmetric C: ``(n*m, m(m+1)/2)``, upper-triangle order."""
    n, m = x.shape
    iu = np.triu_indices(m)
    X = np.zeros((n, m, len(iu[0])))
    for p, (i, j) in enumerate(zip(*iu)):
        X[:, i, p] += x[:, j]
        if i != j:
            X[:, j, p] += x[:, i]
    return X.reshape(n * m, -1)


def _intercept_design(trial_of: np.ndarray, n_trials: int, m: int) -> np.ndarray:
    n = trial_of.size
    A = np.zeros((n, m, n_trials * m))
    for r in range(m):
        A[np.arange(n), r, trial_of * m + r] = 1.0
    return A.reshape(n * m, -1)


def _fit_spd(X: np.ndarray, A: np.ndarray, y: np.ndarray, w: np.ndarray, m: int,
             c0: np.ndarray) -> np.ndarray:
    """Weighted LS over SPD C (Cholesky factor) with free intercepts; returns [c_upper, a]."""
    from scipy.optimize import least_squares

    iu, lo = np.triu_indices(m), np.tril_indices(m)
    C0 = np.zeros((m, m))
    C0[iu] = c0[: len(iu[0])]
    C0 = C0 + np.triu(C0, 1).T
    ev, V = np.linalg.eigh(C0)
    C0 = (V * np.maximum(ev, max(float(ev.max()), 1e-300) * 1e-6)) @ V.T
    L0 = np.linalg.cholesky(C0)
    sw = np.sqrt(w)
    nc = len(lo[0])

    def unpack(p: np.ndarray) -> np.ndarray:
        L = np.zeros((m, m))
        L[lo] = p[:nc]
        return (L @ L.T)[iu]

    def residuals(p: np.ndarray) -> np.ndarray:
        return (X @ unpack(p) + A @ p[nc:] - y) * sw

    p0 = np.concatenate([L0[lo], c0[len(iu[0]):]])
    sol = least_squares(residuals, p0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return np.concatenate([unpack(sol.x), sol.x[nc:]])


def fit_flexion(f_L: np.ndarray, d_L: np.ndarray, d_U: np.ndarray, trial_of: np.ndarray, *,
                rotation: np.ndarray | None = None, n_iterations: int = 3,
                names: Sequence[str] | None = None) -> dict[str, Any]:
    """Fit ``d_L = a_trial + C f_L`` (C SPD) and ``d_U = b_trial + G f_L`` (arrays ``(n_holds, .)``).

    ``trial_of`` ``(n_holds,)``: trial number 0.. of each hold; ``rotation`` ``(m,)``: which loaded
    DOFs are rotations (their first-round weight: 1 deg weighs like 1 mm); ``names`` ``(m,)``:
    the loaded DOFs, for the refusal of a K at or above the stiffness ceiling
    (:data:`kneerig.conditioning.STIFFNESS_CEILING`: SingularDataError naming the entry).

    Returns a dict with ``C``, ``K``, ``K_se``, ``G``, ``G_se``, ``residual_sd``, ``constrained``.
    """
    n, m = f_L.shape
    n_trials = int(trial_of.max()) + 1
    X = _sym_design(f_L)
    A = _intercept_design(trial_of, n_trials, m)
    D = np.hstack([X, A])
    n_par = D.shape[1]
    if n * m <= n_par or np.linalg.matrix_rank(D) < n_par:
        raise SingularDataError(f"{n} holds over {n_trials} trial(s) do not determine the "
                                f"{m}x{m} compliance (loads do not span the loaded DOFs?)")
    y = d_L.reshape(-1)
    rot = np.zeros(m, dtype=bool) if rotation is None else np.asarray(rotation, dtype=bool)
    scale = np.where(rot, RAD_PER_DEG, 1.0)
    sigma2 = scale**2
    dof = max(n - n_par / m, 1.0)
    for _ in range(max(n_iterations, 1)):
        w = np.tile(1.0 / sigma2, n)
        p = np.linalg.lstsq(D * np.sqrt(w)[:, None], y * np.sqrt(w), rcond=None)[0]
        res = (y - D @ p).reshape(n, m)
        sigma2 = np.maximum(np.sum(res**2, axis=0) / dof, (1e-12 * scale) ** 2)
    w = np.tile(1.0 / sigma2, n)
    p = np.linalg.lstsq(D * np.sqrt(w)[:, None], y * np.sqrt(w), rcond=None)[0]
    iu = np.triu_indices(m)
    nc = len(iu[0])

    def sym(c: np.ndarray) -> np.ndarray:
        C = np.zeros((m, m))
        C[iu] = c
        return C + np.triu(C, 1).T

    C = sym(p[:nc])
    constrained = False
    if np.min(np.linalg.eigvalsh(C)) <= 0:
        p = _fit_spd(X, A, y, w, m, p)
        C = sym(p[:nc])
        constrained = True
    res = (y - D @ p).reshape(n, m)
    residual_sd = np.sqrt(np.sum(res**2, axis=0) / dof)
    w = np.tile(1.0 / np.maximum(residual_sd**2, (1e-12 * scale) ** 2), n)
    labels = tuple(names) if names is not None else tuple(f"dof {i}" for i in range(m))
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            cov = np.linalg.inv((D * w[:, None]).T @ D)[:nc, :nc]
    except np.linalg.LinAlgError:
        raise SingularDataError(f"the residuals of {', '.join(labels)} do not give the fit's "
                                "covariance (not finite: displacements or loads of absurd size?)") from None
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            K = np.linalg.inv(C)
    except np.linalg.LinAlgError:
        K = np.full((m, m), np.inf)
    K = 0.5 * (K + K.T)
    require_below_ceiling(K, what="K", names=labels)  # before its products overflow
    J = np.zeros((m * m, nc))
    for q, (i, j) in enumerate(zip(*iu)):
        E = np.zeros((m, m))
        E[i, j] = E[j, i] = 1.0
        J[:, q] = (-K @ E @ K).reshape(-1)
    K_se = np.sqrt(np.maximum(np.einsum("ap,pq,aq->a", J, cov, J), 0.0)).reshape(m, m)
    # coupled motion of the unloaded DOFs: OLS per DOF, intercept per trial
    B = np.hstack([f_L, np.eye(n_trials)[trial_of]])
    G = np.zeros((d_U.shape[1], m))
    G_se = np.zeros_like(G)
    if d_U.shape[1]:
        coef, *_ = np.linalg.lstsq(B, d_U, rcond=None)
        r = d_U - B @ coef
        dof_u = max(n - B.shape[1], 1)
        s2 = np.sum(r**2, axis=0) / dof_u
        BtB_inv = np.linalg.pinv(B.T @ B)
        G = coef[:m].T
        G_se = np.sqrt(np.outer(s2, np.diag(BtB_inv)[:m]))
    return {"C": C, "K": K, "K_se": K_se, "G": G, "G_se": G_se, "residual_sd": residual_sd,
            "constrained": constrained}


def identify_laxity(
    trials: Sequence[SimVitroTrial],
    *,
    max_force_N: float = DEFAULT_MAX_FORCE_N,
    max_moment_Nmm: float = DEFAULT_MAX_MOMENT_NMM,
    flexion_tolerance_deg: float = DEFAULT_FLEXION_TOLERANCE_DEG,
) -> LaxityResult:
    """Hold table and tangent stiffness per flexion angle from imported simVITRO trials.

    Parameters
    ----------
    trials : sequence of SimVitroTrial
        All of one specimen (one side).
    max_force_N, max_moment_Nmm : float
        The small-load range (default the paper's magnitudes, 55 N and 3 N m).
    flexion_tolerance_deg : float
        Trials whose flexion angles lie within this of the group's first are one flexion angle.

    Raises
    ------
    SingularDataError
        A flexion angle whose holds do not determine the compliance of its loaded DOFs.
    """
    for name, value in (("max_force_N", max_force_N), ("max_moment_Nmm", max_moment_Nmm),
                        ("flexion_tolerance_deg", flexion_tolerance_deg)):
        if not math.isfinite(value) or value <= 0:
            raise BadInputError(f"{name} must be finite and > 0, got {value}")
    if not trials:
        raise BadInputError("no trials given")
    side = one_side((t.side for t in trials), purpose="one specimen at a time")
    warnings: list[str] = []
    trials = _each_content_once(trials, warnings)
    table = hold_table(trials, max_force_N=max_force_N, max_moment_Nmm=max_moment_Nmm)
    _require_plausible(table)
    if table.empty:
        raise BadInputError("no load holds in any trial (too short, or no load steps): "
                            "nothing to identify")
    out = []
    fcols, dcols = _f_columns(), _d_columns()
    limits = _limits(max_force_N, max_moment_Nmm)
    for group in _group_flexion([t.flexion_deg for t in trials], flexion_tolerance_deg):
        flex = float(np.mean([trials[i].flexion_deg for i in group]))
        where = f"flexion {flex:.1f} deg"
        sel = table[table["trial_index"].isin(group) & table["in_range"]]
        loaded = tuple(d for d in LAXITY_DOFS
                       if sel["loaded_dof"].str.split("+").apply(lambda ds, d=d: d in ds).any())
        if not loaded:
            warnings.append(f"{where}: no loaded hold within the load range; skipped")
            continue
        unloaded = tuple(d for d in LAXITY_DOFS if d not in loaded)
        li = [LAXITY_DOFS.index(d) for d in loaded]
        ui = [LAXITY_DOFS.index(d) for d in unloaded]
        f_all = sel[fcols].to_numpy()
        d_all = sel[dcols].to_numpy()
        trial_ids = sel["trial_index"].to_numpy()
        _, trial_of = np.unique(trial_ids, return_inverse=True)
        _require_determined(f_all[:, li], d_all[:, li], trial_of, loaded, where=where)
        try:
            fit = fit_flexion(f_all[:, li], d_all[:, li], d_all[:, ui], trial_of,
                              rotation=_IS_ROT[li], names=loaded)
        except SingularDataError as error:
            shifted = sorted({trials[i].shift_ms for i in group if trials[i].shift_ms})
            hint = (f"; its trials were imported with --shift-ms {', '.join(f'{v:g}' for v in shifted)}: "
                    "kinematics moved off their loads?" if shifted else "")
            raise SingularDataError(f"{where}: {error}{hint}") from None
        fw = []
        if fit["constrained"]:
            fw.append("the unconstrained compliance was not positive definite; refitted over SPD matrices")
        everything = table[table["trial_index"].isin(group)]
        preload, preload_warnings = _preload(everything, limits)
        levels, totals, level_warnings = _levels(everything, limits)
        fw += preload_warnings + level_warnings
        warnings += [f"{where}: {w}" for w in preload_warnings + level_warnings]
        out.append(FlexionStiffness(
            flexion_deg=round(flex, 3) + 0.0, loaded_dofs=loaded, K=fit["K"], K_se=fit["K_se"],
            C=fit["C"], coupled_dofs=unloaded, coupling=fit["G"], coupling_se=fit["G_se"],
            residual_sd=fit["residual_sd"], n_holds=int(len(sel)),
            n_trials=int(trial_of.max()) + 1, constrained=fit["constrained"], side=side,
            warnings=fw, preload=preload, levels=tuple(levels), total_laxity=tuple(totals)))
    return LaxityResult(table=table, flexion=tuple(out), max_force_N=max_force_N,
                        max_moment_Nmm=max_moment_Nmm, warnings=warnings)


def _require_plausible(table: Any) -> None:
    """Refuse hold means beyond the import's bounds on a knee's motion and load
    (:data:`recordings.simvitro.MAX_ABS_TRANSLATION_MM` ...): a recording imported without
    them may hold a wrong scale, whose squares overflow the fit."""
    bounds = []
    for d in LAXITY_DOFS:
        rot = d in ("valgus", "internal_rotation")
        bounds.append((f"d_{d}_{_disp_unit(d)}", _sv.MAX_ABS_ROTATION_RAD if rot else _sv.MAX_ABS_TRANSLATION_MM))
        bounds.append((f"f_{d}_{_force_unit(d)}", _sv.MAX_ABS_MOMENT_NMM if rot else _sv.MAX_ABS_FORCE_N))
    for col, bound in bounds:
        if col not in table:
            continue
        v = table[col].to_numpy(dtype=float)
        bad = ~np.isfinite(v) | (np.abs(v) > bound)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise SingularDataError(f"trial {table['trial'].iloc[i]!r} hold {table['hold'].iloc[i]}: "
                                    f"{col} is {v[i]:.3g}, beyond {bound:.3g}: not a knee's motion "
                                    "or load (a wrong scale?)")


def _each_content_once(trials: Sequence[SimVitroTrial], warnings: list[str]) -> list[SimVitroTrial]:
    """The trials, each content (SHA-256 of its TDMS file) once: a copy under another name
    (in a recording imported before such copies were recognised) would count its holds twice."""
    first: dict[str, str] = {}
    out = []
    for t in trials:
        digest = t.content_sha256
        if digest is not None and digest in first:
            warnings.append(f"trial {t.name!r} has the same content as {first[digest]!r} "
                            f"(SHA-256 {digest[:16]}...): used once")
            continue
        if digest is not None:
            first[digest] = t.name
        out.append(t)
    return out


def _require_determined(f_L: np.ndarray, d_L: np.ndarray, trial_of: np.ndarray,
                        loaded: tuple[str, ...], *, where: str) -> None:
    """Refuse, by name, holds whose loaded DOFs' displacements do not move (a dead sensor) or
    whose loads do not span the loaded DOFs, before the compliance is fitted and inverted
    (each trial's mean removed: its intercept takes it; unit-balanced, kneerig.conditioning)."""
    rot = _IS_ROT[[LAXITY_DOFS.index(d) for d in loaded]]

    def centred(x: np.ndarray) -> np.ndarray:
        x = np.array(x, dtype=float, copy=True)
        for t in np.unique(trial_of):
            x[trial_of == t] -= x[trial_of == t].mean(axis=0)
        return x

    holds = [f"hold {i}" for i in range(len(trial_of))]
    F = balance(centred(f_L), col_rotational=rot, rows="none", cols="load")  # (holds, loaded)
    F = F[np.any(F != 0, axis=1)]  # a hold at its trial's mean load adds nothing
    require_well_conditioned(F, what=f"{where}: the load matrix of {len(trial_of)} holds",
                             row_names=holds[:len(F)], col_names=loaded, rows="loads")
    D = centred(d_L).T
    scale = np.max(np.abs(balance(D, row_rotational=rot, rows="displacement", cols="none")))
    # a channel that moves by less than a millionth of the largest motion is a channel that
    # does not move (its rounding is not motion)
    D[np.abs(balance(D, row_rotational=rot, rows="displacement", cols="none")) <= 1e-9 * scale] = 0.0
    require_well_conditioned(balance(D, row_rotational=rot, rows="displacement", cols="none"),
                             what=f"{where}: the displacement matrix of {len(trial_of)} holds",
                             row_names=loaded, col_names=holds, rows="motion")


def _preload(holds: Any, limits: np.ndarray) -> tuple[dict[str, float], list[str]]:
    """The angle's preload ``{dof: load}`` from its trials' neutral levels (``f0_`` columns of
    the hold table), and warnings where its trials disagree."""
    per_trial = holds.groupby("trial_index")[[f"f0_{d}_{_force_unit(d)}" for d in LAXITY_DOFS]].first()
    out: dict[str, float] = {}
    warnings: list[str] = []
    for j, d in enumerate(LAXITY_DOFS):
        v = per_trial.iloc[:, j].to_numpy()
        tol = NEUTRAL_FRACTION * limits[j]
        if np.ptp(v) > tol:
            warnings.append(f"the neutral level of {d} differs between trials ({v.min():.4g} .. "
                            f"{v.max():.4g} {_force_unit(d).replace('Nmm', 'N mm')}): preload "
                            "reported as their mean")
        if abs(float(np.mean(v))) > tol:
            out[d] = float(np.mean(v))
    return out, warnings


def _levels(holds: Any, limits: np.ndarray) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[str]]:
    """The levels table and the total laxity of one angle's holds (module docstring)."""
    dcols = _d_columns()
    warnings: list[str] = []
    rel = np.full((len(holds), len(LAXITY_DOFS)), np.nan)
    d = holds[dcols].to_numpy()
    index = holds["trial_index"].to_numpy()
    neutral_hold = (holds["loaded_dof"] == "none").to_numpy()
    no_neutral = []
    for t in np.unique(index):
        mine = index == t
        if not np.any(mine & neutral_hold):
            no_neutral.append(str(holds["trial"].to_numpy()[mine][0]))
            continue
        rel[mine] = d[mine] - d[mine & neutral_hold].mean(axis=0)
    if no_neutral:
        warnings.append(f"trial(s) {', '.join(no_neutral)} have no neutral hold: not in the levels table")
    loaded_dof = holds["loaded_dof"].to_numpy()
    combined = sorted({x for x in loaded_dof if "+" in x})
    if combined:
        n = int(np.isin(loaded_dof, combined).sum())
        warnings.append(f"{n} hold(s) of combined loading ({'; '.join(combined)}) are in the "
                        "stiffness fit but not in the levels table")
    level = holds["level"].to_numpy()
    levels: list[dict[str, Any]] = []
    totals: list[dict[str, Any]] = []
    for j, dof in enumerate(LAXITY_DOFS):
        mine = np.nonzero((loaded_dof == dof) & np.isfinite(rel[:, 0]))[0]
        if mine.size == 0:
            continue
        tol = NEUTRAL_FRACTION * limits[j]
        entries = []
        for c in load_clusters(level[mine], tol):
            rows = mine[c]
            mean = rel[rows].mean(axis=0)
            sd = rel[rows].std(axis=0, ddof=1) if rows.size > 1 else [None] * len(LAXITY_DOFS)
            entries.append({"dof": dof, "load": float(level[rows].mean()), "n_holds": int(rows.size),
                            "displacement": {k: float(v) for k, v in zip(LAXITY_DOFS, mean)},
                            "displacement_sd": {k: None if v is None else float(v)
                                                for k, v in zip(LAXITY_DOFS, sd)}})
        levels += entries
        for pos in (e for e in entries if e["load"] > 0):
            neg = [e for e in entries if e["load"] < 0 and abs(abs(e["load"]) - pos["load"]) <= tol]
            if neg:
                totals.append({"dof": dof, "load": pos["load"],
                               "total": pos["displacement"][dof] - neg[0]["displacement"][dof]})
    return levels, totals, warnings


__all__ = [
    "LAXITY_FORMAT",
    "DEFAULT_MAX_FORCE_N",
    "DEFAULT_MAX_MOMENT_NMM",
    "DEFAULT_FLEXION_TOLERANCE_DEG",
    "hold_table",
    "FlexionStiffness",
    "LaxityResult",
    "fit_flexion",
    "identify_laxity",
]
