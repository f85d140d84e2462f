"""Array-level stiffness identification: the paper's method (Loch et al. 1992) and least squares.

Arrays and frames
-----------------
``U``: displacement matrix, shape ``(6, 6)`` [dof, load]; column ``j`` is the response q to load
``j`` (rows ux, uy, uz in mm; thx, thy, thz in rad), in the axes of the series' equilibrium frame.
``F``: the applied loads, either the diagonal ``(6,)`` (fx, fy, fz [N], mx, my, mz [N mm]) or a
full ``(6, 6)`` [wrench component, load] matrix of measured wrench columns.
``K``: stiffness ``(6, 6)`` mapping q to f, blocks ``[[N/mm, N/rad], [N mm/mm, N mm/rad]]``.
``dq``, ``df``: increments, shape ``(n_obs, 6)`` [observation, dof] for the least-squares fit.

Degrees appear only in :func:`to_report_units` / thresholds given in degrees (labelled ``_deg``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kneerig.conventions import DEG_PER_RAD, DOF_NAMES
from kneerig.errors import BadInputError, SingularDataError
from kneerig.options import default_of
from reduction.options import IdentifyOptions

_DEFAULT = {name: default_of(IdentifyOptions, name)  # the one definition (reduction/options.py)
            for name in ("threshold_mm", "threshold_deg", "assume_diagonal_mm", "assume_diagonal_deg")}

ROTATION_ROWS = slice(3, 6)
_ROW_SCALE_TO_REPORT = np.array([1.0, 1.0, 1.0, DEG_PER_RAD, DEG_PER_RAD, DEG_PER_RAD])


# --------------------------------------------------------------------------------------------
# unit helpers
# --------------------------------------------------------------------------------------------
def to_report_units(U: np.ndarray) -> np.ndarray:
    """Convert the rows of ``U`` (shape ``(6, ...)``) from mm/rad to mm/deg."""
    U = np.asarray(U, dtype=float)
    return U * _ROW_SCALE_TO_REPORT.reshape((6,) + (1,) * (U.ndim - 1))


def from_report_units(U_mm_deg: np.ndarray) -> np.ndarray:
    """Convert the rows of ``U`` (shape ``(6, ...)``) from mm/deg to mm/rad."""
    U = np.asarray(U_mm_deg, dtype=float)
    return U / _ROW_SCALE_TO_REPORT.reshape((6,) + (1,) * (U.ndim - 1))


def _check_square6(name: str, A: np.ndarray) -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.shape != (6, 6):
        raise BadInputError(f"{name} must be 6x6, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise BadInputError(f"{name} has non-finite entries")
    return A


def _as_load_matrix(F: np.ndarray) -> np.ndarray:
    F = np.asarray(F, dtype=float)
    if F.shape == (6,):
        F = np.diag(F)
    return _check_square6("F", F)


# --------------------------------------------------------------------------------------------
# the paper's method
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class PaperSteps:
    """Every intermediate of the paper's method for one series (U in mm/rad).

    Attributes
    ----------
    U_raw, U_thresholded, U_adjusted : numpy.ndarray, shape (6, 6)
        Measured U, U after thresholding and diagonal assumption, U after eq 14.
    F : numpy.ndarray, shape (6, 6)
        The load matrix used (diagonal in the paper).
    K_joint : numpy.ndarray, shape (6, 6)
        ``F @ inv(U_adjusted)``, symmetrized (it is symmetric up to rounding by construction).
    zeroed : list of (int, int)
        Off-diagonal entries set to zero.
    assumed : list of int
        Diagonal entries replaced by the assumed value.
    warnings : list of str
    """

    U_raw: np.ndarray
    U_thresholded: np.ndarray
    U_adjusted: np.ndarray
    F: np.ndarray
    K_joint: np.ndarray
    zeroed: list[tuple[int, int]] = field(default_factory=list)
    assumed: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("U_raw", "U_thresholded", "U_adjusted", "F", "K_joint"):
            _check_square6(name, getattr(self, name))


def threshold_displacements(
    U: np.ndarray,
    *,
    threshold_mm: float = _DEFAULT["threshold_mm"],
    threshold_deg: float = _DEFAULT["threshold_deg"],
    assume_diagonal_mm: float = _DEFAULT["assume_diagonal_mm"],
    assume_diagonal_deg: float = _DEFAULT["assume_diagonal_deg"],
) -> tuple[np.ndarray, list[tuple[int, int]], list[int], list[str]]:
    """Apply the paper's resolution rules to ``U`` (mm/rad, shape ``(6, 6)``).

    Off-diagonal entries with ``|u| < threshold`` (mm for translation rows, deg for rotation rows)
    become 0; a threshold of 0 disables this. A diagonal entry with ``|u|`` below the resolution
    (the same thresholds) is set to the assumed value (keeping its sign, + if zero) with a
    warning; an assumed value of 0 keeps the measured value (still warned).

    Returns
    -------
    U_new : numpy.ndarray, shape (6, 6)
    zeroed : list of (int, int)
    assumed : list of int
    warnings : list of str
    """
    for name, value in (
        ("threshold_mm", threshold_mm),
        ("threshold_deg", threshold_deg),
        ("assume_diagonal_mm", assume_diagonal_mm),
        ("assume_diagonal_deg", assume_diagonal_deg),
    ):
        if not math.isfinite(value) or value < 0:
            raise BadInputError(f"{name} must be finite and >= 0, got {value}")
    U = _check_square6("U", U).copy()
    U_rep = to_report_units(U)
    thr = np.array([threshold_mm] * 3 + [threshold_deg] * 3)[:, None] * np.ones((1, 6))
    off = ~np.eye(6, dtype=bool)
    zero_mask = off & (np.abs(U_rep) < thr) & (U_rep != 0.0)
    zeroed = [(int(i), int(j)) for i, j in zip(*np.nonzero(zero_mask))]
    U[zero_mask] = 0.0
    assumed: list[int] = []
    warnings: list[str] = []
    for j in range(6):
        is_rot = j >= 3
        resolution = threshold_deg if is_rot else threshold_mm
        unit = "deg" if is_rot else "mm"
        value_rep = U_rep[j, j]
        if abs(value_rep) < resolution:
            assume = assume_diagonal_deg if is_rot else assume_diagonal_mm
            below = (f"U[{DOF_NAMES[j]},{j + 1}] = {_below_text(value_rep, resolution)} {unit} is below "
                     f"the resolution {float(resolution)!r} {unit}")
            if assume > 0:
                sign = -1.0 if value_rep < 0 else 1.0
                new_rep = sign * assume
                U[j, j] = new_rep / (DEG_PER_RAD if is_rot else 1.0)
                assumed.append(j)
                warnings.append(f"{below}; assumed {new_rep:g} {unit}")
            else:
                warnings.append(f"{below}; kept (no assumed value)")
    return U, zeroed, assumed, warnings


def _below_text(value: float, bound: float) -> str:
    """``value`` (``|value| < bound``) with 4 significant digits, more when fewer would read as
    ``bound`` (0.49999999999986 is not printed as 0.5)."""
    for digits in range(4, 18):
        text = f"{value:.{digits}g}"
        if abs(float(text)) < bound:
            return text
    return repr(float(value))


def adjust_symmetry(U: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Eq 14: ``U_adj = (U + F^-1 U^T F) / 2`` (U in mm/rad so that U F^-1 is a compliance).

    Parameters
    ----------
    U : numpy.ndarray, shape (6, 6)
    F : numpy.ndarray, shape (6,) or (6, 6)
        Diagonal loads or a load matrix (must be invertible).
    """
    U = _check_square6("U", U)
    Fm = _as_load_matrix(F)
    try:
        F_inv = np.linalg.inv(Fm)
    except np.linalg.LinAlgError:
        raise SingularDataError("the load matrix F is singular (a load was not applied?)") from None
    return 0.5 * (U + F_inv @ U.T @ Fm)


def compute_joint_stiffness(U: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``K_joint = F U^-1`` (eq 11); raises :class:`SingularDataError` for a singular U."""
    U = _check_square6("U", U)
    Fm = _as_load_matrix(F)
    cond = np.linalg.cond(U)
    if not np.isfinite(cond) or cond > 1e12:
        bad = [DOF_NAMES[j] for j in range(6) if np.allclose(U[:, j], 0.0)]
        which = f" (column(s) {', '.join(bad)} all zero)" if bad else ""
        raise SingularDataError(f"the displacement matrix U is singular, condition {cond:.3g}{which}")
    return Fm @ np.linalg.inv(U)


def identify_paper(
    U: np.ndarray,
    F: np.ndarray,
    *,
    threshold_mm: float = _DEFAULT["threshold_mm"],
    threshold_deg: float = _DEFAULT["threshold_deg"],
    assume_diagonal_mm: float = _DEFAULT["assume_diagonal_mm"],
    assume_diagonal_deg: float = _DEFAULT["assume_diagonal_deg"],
) -> PaperSteps:
    """The paper's method exactly: threshold, assume small diagonals, eq 14, ``K = F U_adj^-1``.

    Parameters
    ----------
    U : numpy.ndarray, shape (6, 6)
        Mean measured displacements (mm, rad), column j = response to load j.
    F : numpy.ndarray, shape (6,)
        Diagonal loads (N, N mm), as the paper used.
    """
    Fm = _as_load_matrix(F)
    U_raw = _check_square6("U", U)
    U_thr, zeroed, assumed, warnings = threshold_displacements(
        U_raw,
        threshold_mm=threshold_mm,
        threshold_deg=threshold_deg,
        assume_diagonal_mm=assume_diagonal_mm,
        assume_diagonal_deg=assume_diagonal_deg,
    )
    compute_joint_stiffness(U_thr, Fm)  # a singular measured U (e.g. a load with no response)
    U_adj = adjust_symmetry(U_thr, Fm)
    K = compute_joint_stiffness(U_adj, Fm)
    return PaperSteps(
        U_raw=U_raw,
        U_thresholded=U_thr,
        U_adjusted=U_adj,
        F=Fm,
        K_joint=0.5 * (K + K.T),
        zeroed=zeroed,
        assumed=assumed,
        warnings=warnings,
    )


# --------------------------------------------------------------------------------------------
# least squares
# --------------------------------------------------------------------------------------------
_TRIU = np.triu_indices(6)


def _sym_from_params(c: np.ndarray) -> np.ndarray:
    C = np.zeros((6, 6))
    C[_TRIU] = c
    return C + np.triu(C, 1).T


def _design_matrix(df: np.ndarray) -> np.ndarray:
    """Rows for ``dq = C df`` with symmetric C (21 parameters): shape (n_obs*6, 21)."""
    n = df.shape[0]
    X = np.zeros((n, 6, 21))
    for p, (i, j) in enumerate(zip(*_TRIU)):
        X[:, i, p] += df[:, j]
        if i != j:
            X[:, j, p] += df[:, i]
    return X.reshape(n * 6, 21)


@dataclass(frozen=True, slots=True)
class LsqFit:
    """Least-squares stiffness of one series.

    Attributes
    ----------
    K : numpy.ndarray, shape (6, 6)
        Symmetric positive-definite stiffness (N, mm, rad).
    K_se : numpy.ndarray, shape (6, 6)
        Standard errors of K (delta method from the compliance covariance).
    C : numpy.ndarray, shape (6, 6)
        The fitted compliance ``K^-1``.
    C_cov : numpy.ndarray, shape (21, 21)
        Covariance of the upper-triangle compliance parameters (row-major ``triu`` order).
    residual_sd : numpy.ndarray, shape (6,)
        Residual SD of each q component (mm, rad) at the repeat level.
    n_obs : int
        Number of observations (repeats) used.
    K_cov : numpy.ndarray, shape (21, 21)
        Covariance of the upper-triangle K parameters (row-major ``triu`` order, as ``C_cov``);
        ``K_se`` is the square root of its diagonal, placed symmetrically.
    dof : float
        Degrees of freedom of the standard errors: repeats minus loads (the replication units
        left after each load's mean response). Intervals use Student's t with these.
    constrained : bool
        True if the unconstrained fit was not positive definite and the constrained one was used.
    warnings : list of str
    """

    K: np.ndarray
    K_se: np.ndarray
    C: np.ndarray
    C_cov: np.ndarray
    residual_sd: np.ndarray
    n_obs: int
    constrained: bool
    warnings: list[str] = field(default_factory=list)
    K_cov: np.ndarray = field(default_factory=lambda: np.zeros((21, 21)))
    dof: float = math.inf

    def __post_init__(self) -> None:
        for name in ("K", "K_se", "C"):
            _check_square6(name, getattr(self, name))
        for name in ("C_cov", "K_cov"):
            if getattr(self, name).shape != (21, 21):
                raise ValueError(f"{name} must be 21x21, got {getattr(self, name).shape}")
        if not self.dof > 0:
            raise ValueError(f"dof must be > 0, got {self.dof}")

    @property
    def t975(self) -> float:
        """Two-sided 95% Student-t quantile for :attr:`dof`."""
        return t_quantile_975(self.dof)

    @property
    def K_ci95_halfwidth(self) -> np.ndarray:
        """Half-width (6, 6) of the nominal 95% interval of each K entry: ``t975 * K_se``."""
        return self.t975 * self.K_se


def _wls(X: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    sw = np.sqrt(w)
    c, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
    return c


def _fit_pd(X: np.ndarray, y: np.ndarray, w: np.ndarray, C0: np.ndarray) -> np.ndarray:
    """Weighted least squares over SPD compliances, parameterized by a Cholesky factor."""
    from scipy.optimize import least_squares

    lo = np.tril_indices(6)
    evals, evecs = np.linalg.eigh(0.5 * (C0 + C0.T))
    floor = max(float(np.max(evals)) * 1e-8, 1e-300)
    C_start = (evecs * np.maximum(evals, floor)) @ evecs.T
    L0 = np.linalg.cholesky(C_start)
    sw = np.sqrt(w)

    def residuals(p: np.ndarray) -> np.ndarray:
        L = np.zeros((6, 6))
        L[lo] = p
        C = L @ L.T
        return (X @ C[_TRIU] - y) * sw

    sol = least_squares(residuals, L0[lo], method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    L = np.zeros((6, 6))
    L[lo] = sol.x
    return _floor_eigenvalues(L @ L.T, relative=PD_FLOOR)


PD_FLOOR = 1e-4
"""Smallest eigenvalue of the diagonally normalized compliance kept by the SPD fit (relative to
the largest): the SPD optimum may sit on the boundary (a direction of infinite stiffness)."""


def _floor_eigenvalues(C: np.ndarray, *, relative: float) -> np.ndarray:
    d = np.sqrt(np.abs(np.diag(C)))
    d = np.where(d > 0, d, 1.0)
    Cn = C / np.outer(d, d)
    evals, evecs = np.linalg.eigh(0.5 * (Cn + Cn.T))
    evals = np.maximum(evals, relative * float(np.max(evals)))
    return ((evecs * evals) @ evecs.T) * np.outer(d, d)


SE_METHODS = ("jackknife", "model", "scatter")


def _k_jacobian(K: np.ndarray) -> np.ndarray:
    J = np.zeros((36, 21))
    for p, (i, j) in enumerate(zip(*_TRIU)):
        E = np.zeros((6, 6))
        E[i, j] = 1.0
        E[j, i] = 1.0
        J[:, p] = (-K @ E @ K).reshape(36)
    return J


def _scatter_model_variance(X: np.ndarray, y: np.ndarray, C: np.ndarray, n_obs: int,
                            noise_cov: np.ndarray | None = None, w: np.ndarray | None = None) -> np.ndarray:
    """Covariance (21, 21) of the upper-triangle K parameters under the error model
    ``e_i ~ N(0, s^2 m_i m_i^T + Sigma_i)``, ``m_i = C f_i`` (the response).

    ``s`` is the relative repeat scatter of the response (pooled over all observations) and
    ``Sigma_i`` the additive ISL noise of observation ``i``. With ``noise_cov`` (the ISL noise
    *measured* from the samples of each read window and baseline, :mod:`reduction.observations`)
    ``s^2`` and a factor ``lambda >= 1`` on that noise (the measured noise is a floor: residuals
    from sources the window samples do not show, e.g. rounding in noise-free data or slow drift,
    may only raise it) are estimated by moments of HC2 leverage-corrected residuals
    (``r / sqrt(1 - h)``: unbiased for the residual variance) weighted by their model variance;
    without it ``s^2`` and a diagonal ``Sigma`` (one variance per q component) are both estimated
    by moments of HC3-corrected residuals (the older, optimistic path). The covariance of the
    weighted-LS compliance under that model is the sandwich ``B^-1 (sum X_i^T W Sigma_i W X_i) B^-1``
    (``B = X^T W X``), mapped to K by ``dK = -K dC K``.
    """
    c = C[_TRIU]
    Xb = X.reshape(n_obs, 6, 21)
    yb = y.reshape(n_obs, 6)
    m = np.einsum("ikp,p->ik", Xb, c)
    r = yb - m
    w0 = 1.0 / np.maximum(np.mean(r**2, axis=0), 1e-300)
    Xw = X * np.sqrt(np.tile(w0, n_obs))[:, None]
    Q, _ = np.linalg.qr(Xw)
    h = np.minimum(np.sum(Q**2, axis=1), 0.99).reshape(n_obs, 6)
    if noise_cov is not None:
        r2 = r**2 / (1.0 - h)
        eta = np.einsum("ikk->ik", noise_cov)
        tiny = 1e-300
        from scipy.optimize import nnls

        def moments(weight: np.ndarray) -> tuple[float, float]:
            """E[r2] = s2 m^2 + lam eta by nonnegative least squares, rows scaled by ``weight``."""
            A = np.stack([(m**2 * weight).reshape(-1), (eta * weight).reshape(-1)], axis=1)
            col = np.maximum(np.abs(A).max(axis=0), tiny)  # column scaling: s2 and lam differ by decades
            theta, _ = nnls(A / col, (r2 * weight).reshape(-1))
            s2_, lam_ = theta / col
            if lam_ < 1.0:  # the measured noise is a floor: residuals may only raise it
                lam_ = 1.0
                a = A[:, 0]
                s2_ = max(float(a @ ((r2 - eta) * weight).reshape(-1)) / max(float(a @ a), tiny), 0.0)
            return float(s2_), float(lam_)

        # start: rows scaled per q component by its residual level; then weights 1 / model variance
        s2, lam = moments(np.broadcast_to(1.0 / np.maximum(np.mean(r2, axis=0), tiny), r2.shape))
        for _ in range(6):
            s2, lam = moments(1.0 / np.maximum(s2 * m**2 + lam * eta, tiny))
        Sig = s2 * np.einsum("ik,il->ikl", m, m) + lam * noise_cov
    else:
        # leverage correction (HC3-style): residuals of high-leverage rows are shrunk by the fit
        r = r / (1.0 - h)
        # E[r_ik^2] = s^2 m_ik^2 + sigma_k^2 (moments; 7 unknowns); rows scaled per component
        scale = np.sqrt(np.mean(r**2, axis=0)) + 1e-300
        A = np.zeros((n_obs * 6, 7))
        A[:, 0] = (m**2 / scale**2).reshape(-1)
        for k in range(6):
            A[k::6, 1 + k] = 1.0 / scale[k] ** 2
        from scipy.optimize import nnls

        theta, _ = nnls(A, (r**2 / scale**2).reshape(-1))
        Sig = theta[0] * np.einsum("ik,il->ikl", m, m) + np.einsum("k,kl->kl", theta[1:], np.eye(6))[None]
    if w is None:
        w = 1.0 / np.maximum(np.mean((yb - m) ** 2, axis=0), 1e-300)
    else:
        w = np.asarray(w, dtype=float)[:6]  # the row weights of the fit (one per q component)
    B = np.einsum("ikp,k,ikq->pq", Xb, w, Xb)
    Binv = np.linalg.inv(B)
    meat = np.einsum("ikp,k,ikl,l,ilq->pq", Xb, w, Sig, w, Xb)
    cov = Binv @ meat @ Binv
    K = np.linalg.inv(C)
    J = _k_jacobian(0.5 * (K + K.T))[_TRIU_FLAT]
    return J @ cov @ J.T


_TRIU_FLAT = _TRIU[0] * 6 + _TRIU[1]


def k_cov_to_var(K_cov: np.ndarray) -> np.ndarray:
    """Variances (6, 6) of every K entry from the (21, 21) covariance of its ``triu`` parameters."""
    v = np.zeros((6, 6))
    v[_TRIU] = np.diag(K_cov)
    return v + np.triu(v, 1).T


def t_quantile_975(dof: float) -> float:
    """Two-sided 95% Student-t quantile (1.96 for infinite dof)."""
    from scipy.stats import t

    return float(t.ppf(0.975, dof)) if math.isfinite(dof) else 1.959963984540054


def identify_lsq(
    dq: np.ndarray, df: np.ndarray, *, n_iterations: int = 3, se_method: str = "scatter",
    noise_cov: np.ndarray | None = None, groups: np.ndarray | None = None,
) -> LsqFit:
    """Symmetric SPD stiffness from measured increments by weighted least squares.

    The model is ``dq = C df`` (the ISL carries the measurement error, the load cell is precise)
    with a symmetric compliance ``C`` (21 parameters), fitted to every observation using the
    measured wrench vectors. Each q component gets its own weight ``1/sigma_k^2`` estimated from
    the residuals (feasible GLS, ``n_iterations`` rounds). If the fitted C is not positive definite
    the fit is redone over SPD matrices (Cholesky parameterization, ``scipy.optimize``).
    ``K = C^-1``. Standard errors: ``scatter`` (default) is a sandwich under the error model
    "relative repeat scatter of the response + additive ISL noise", pooled over all repeats from
    leverage-corrected residuals. Given ``noise_cov`` (the ISL noise measured from each window's
    samples, :mod:`reduction.observations`) that noise is a floor and only the scatter and a
    factor >= 1 on the noise are estimated (HC2), and the nominal 95% intervals
    ``+-t975(dof) K_se`` are meant to cover the truth 95% of the time (``bench/se_coverage.py``
    measures how often they do). ``jackknife`` is the delete-one-repeat jackknife of K;
    ``model`` propagates the weighted-LS parameter covariance by the delta method
    ``dK = -K dC K`` (right for independent additive ISL noise only).

    Parameters
    ----------
    dq : numpy.ndarray, shape (n_obs, 6)
        Displacement increments (mm, rad), one row per observation (e.g. repeat means).
    df : numpy.ndarray, shape (n_obs, 6)
        The measured wrench increments (N, N mm) of the same observations.
    n_iterations : int
        Rounds of weight re-estimation.
    se_method : {"scatter", "jackknife", "model"}
    noise_cov : numpy.ndarray, shape (n_obs, 6, 6), optional
        Measured covariance of each observation's additive ISL noise (mm, rad).
    groups : numpy.ndarray, shape (n_obs,), optional
        The load of each observation; ``dof = n_obs - n_groups`` (default ``n_obs - 6``).
    """
    if se_method not in SE_METHODS:
        raise BadInputError(f"se_method must be one of {SE_METHODS}, got {se_method!r}")
    dq, df, noise_cov = _lsq_inputs(dq, df, noise_cov)
    n_obs = dq.shape[0]
    n_groups = 6 if groups is None else len(set(np.asarray(groups).tolist()))
    dof_se = float(max(n_obs - n_groups, 1))
    X = _design_matrix(df)
    y = dq.reshape(-1)
    # effective residual degrees of freedom per q component
    dof_row = max(n_obs - 21.0 / 6.0, 1.0)
    w = _gls_weights(X, y, n_obs, dof_row, n_iterations)
    c = _wls(X, y, w)
    C = _sym_from_params(c)
    warnings: list[str] = []
    constrained = False
    if np.min(np.linalg.eigvalsh(C)) <= 0:
        C = _fit_pd(X, y, w, C)
        c = C[_TRIU]
        constrained = True
        warnings.append("the unconstrained least-squares compliance was not positive definite; "
                        "refitted over positive-definite matrices")
    res = (y - X @ c).reshape(n_obs, 6)
    residual_sd = np.sqrt(np.sum(res**2, axis=0) / dof_row)
    XtWX = (X * w[:, None]).T @ X
    try:
        C_cov = np.linalg.inv(XtWX)
    except np.linalg.LinAlgError:
        raise SingularDataError("the least-squares normal matrix is singular") from None
    try:
        K = np.linalg.inv(C)
    except np.linalg.LinAlgError:
        raise SingularDataError("the fitted compliance is singular") from None
    K = 0.5 * (K + K.T)
    if se_method == "model":
        # delta method: dK = -K dC K; Jacobian of vec(K) w.r.t. the 21 compliance parameters
        J = _k_jacobian(K)[_TRIU_FLAT]
        K_cov = J @ C_cov @ J.T
    elif se_method == "scatter":
        K_cov = _scatter_model_variance(X, y, C, n_obs, noise_cov, w)
    else:
        K_cov = _jackknife_cov(X, y, w, n_obs)
    K_cov = 0.5 * (K_cov + K_cov.T)
    K_se = np.sqrt(np.maximum(k_cov_to_var(K_cov), 0.0))
    return LsqFit(
        K=K,
        K_se=K_se,
        C=C,
        C_cov=C_cov,
        residual_sd=residual_sd,
        n_obs=n_obs,
        constrained=constrained,
        warnings=warnings,
        K_cov=K_cov,
        dof=dof_se,
    )


def _lsq_inputs(dq: np.ndarray, df: np.ndarray, noise_cov: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`identify_lsq`'s observations as float arrays, refused unless they can identify
    the 21 compliance parameters."""
    dq = np.asarray(dq, dtype=float)
    df = np.asarray(df, dtype=float)
    if dq.ndim != 2 or dq.shape[1] != 6 or df.shape != dq.shape:
        raise BadInputError(f"dq and df must both be (n_obs, 6), got {dq.shape} and {df.shape}")
    n_obs = dq.shape[0]
    if n_obs < 6:
        raise SingularDataError(f"least squares needs at least 6 load observations, got {n_obs}")
    if np.linalg.matrix_rank(df) < 6:
        raise SingularDataError("the measured wrench increments do not span all six directions")
    if noise_cov is not None:
        noise_cov = np.asarray(noise_cov, dtype=float)
        if noise_cov.shape != (n_obs, 6, 6) or not np.all(np.isfinite(noise_cov)):
            raise BadInputError(f"noise_cov must be finite ({n_obs}, 6, 6), got {noise_cov.shape}")
    return dq, df, noise_cov


def _gls_weights(X: np.ndarray, y: np.ndarray, n_obs: int, dof_row: float,
                 n_iterations: int) -> np.ndarray:
    """Feasible GLS: each q component's weight ``1/sigma_k^2`` from the residuals of the fit
    with the previous weights, ``n_iterations`` rounds from 1 deg weighing like 1 mm."""
    sigma2 = np.array([1.0] * 3 + [1.0 / DEG_PER_RAD**2] * 3)
    floor = np.array([1e-9] * 3 + [1e-9 / DEG_PER_RAD] * 3)
    for _ in range(max(n_iterations, 1)):
        w = np.tile(1.0 / sigma2, n_obs)
        c = _wls(X, y, w)
        res = (y - X @ c).reshape(n_obs, 6)
        rss = np.sum(res**2, axis=0)
        scale = np.sqrt(rss / dof_row)
        sigma2 = np.maximum(scale, floor) ** 2
    return np.tile(1.0 / sigma2, n_obs)


def _jackknife_cov(X: np.ndarray, y: np.ndarray, w: np.ndarray, n_obs: int) -> np.ndarray:
    """Delete-one jackknife covariance of K's 21 parameters over the observations (repeats):
    robust to errors that scale with the response or correlate across the six q components
    within a repeat."""
    rows = np.arange(n_obs * 6).reshape(n_obs, 6)
    K_jack = np.empty((n_obs, 6, 6))
    for i in range(n_obs):
        keep = np.delete(rows, i, axis=0).reshape(-1)
        try:
            Ci = _sym_from_params(_wls(X[keep], y[keep], w[keep]))
            if np.min(np.linalg.eigvalsh(Ci)) <= 0:
                Ci = _fit_pd(X[keep], y[keep], w[keep], Ci)
            K_jack[i] = np.linalg.inv(Ci)
        except np.linalg.LinAlgError:
            raise SingularDataError(
                f"the fit without observation {i} is singular (a load with a single repeat?)"
            ) from None
    Kt = K_jack.reshape(n_obs, 36)[:, _TRIU_FLAT]
    Kt = Kt - Kt.mean(0)
    return (n_obs - 1) / n_obs * (Kt.T @ Kt)


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Validation:
    """Measured vs predicted intact U (both mm/rad, shape (6, 6)).

    Attributes
    ----------
    U_measured, U_predicted : numpy.ndarray, shape (6, 6)
    components : list of (int, int)
        Entries differing by more than the tolerance (1 mm or 1 deg by default).
    """

    U_measured: np.ndarray
    U_predicted: np.ndarray
    components: list[tuple[int, int]]

    def __post_init__(self) -> None:
        _check_square6("U_measured", self.U_measured)
        _check_square6("U_predicted", self.U_predicted)

    @property
    def significant_differences(self) -> int:
        return len(self.components)


def validate_prediction(
    U_measured: np.ndarray,
    K_predicted: np.ndarray,
    F_measured: np.ndarray,
    *,
    tolerance_mm: float = 1.0,
    tolerance_deg: float = 1.0,
) -> Validation:
    """Compare measured U with ``K_predicted^-1 F`` (eq 21) component by component.

    Parameters
    ----------
    U_measured : numpy.ndarray, shape (6, 6)
        Measured intact U (mm, rad).
    K_predicted : numpy.ndarray, shape (6, 6)
        ``K_knee + K_layer + K_ACL``.
    F_measured : numpy.ndarray, shape (6,) or (6, 6)
        The measured intact loads (diagonal, or full measured wrench columns).
    """
    U_m = _check_square6("U_measured", U_measured)
    K = _check_square6("K_predicted", K_predicted)
    Fm = _as_load_matrix(F_measured)
    try:
        U_p = np.linalg.solve(K, Fm)
    except np.linalg.LinAlgError:
        raise SingularDataError("the predicted intact stiffness is singular") from None
    diff = to_report_units(U_m - U_p)
    tol = np.array([tolerance_mm] * 3 + [tolerance_deg] * 3)[:, None]
    comps = [(int(i), int(j)) for i, j in zip(*np.nonzero(np.abs(diff) > tol))]
    return Validation(U_measured=U_m, U_predicted=U_p, components=comps)


__all__ = [
    "to_report_units",
    "from_report_units",
    "PaperSteps",
    "threshold_displacements",
    "adjust_symmetry",
    "compute_joint_stiffness",
    "identify_paper",
    "LsqFit",
    "identify_lsq",
    "k_cov_to_var",
    "t_quantile_975",
    "Validation",
    "validate_prediction",
]
