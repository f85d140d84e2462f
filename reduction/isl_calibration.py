"""ISL calibration: fit the linkage's parameters to known fixture poses (weighted least squares).

Arrays and frames
-----------------
``volts``: mean potentiometer volts per station ``(n, 6)``; ``volts_se``: their standard errors
``(n, 6)`` V. ``T``: fixture poses ``(n, 4, 4)`` (tibial mount in the femoral frame, mm).
Pose residual per station ``(6,)``: ``p_model - p_fixture`` (mm) and ``rotvec(R_model R_fixture^T)``
(rad), femoral axes. Parameters and their order: :data:`acquisition.isl_tolerance.PARAMETERS`.

Method (after Kirstukas, Lewis, Erdman 1992)
--------------------------------------------
Each station's residual is whitened by the noise of its reading: ``diag(1/sigma_theta) J^-1 r``
(``J`` the linkage Jacobian at the station, ``sigma_theta`` the joint angle noise from the
volts' standard error), so the weighted sum of squares counts joint-noise standard deviations.
Identifiability: the whitened Jacobian at the lab's nominal linkage, every column scaled to unit
norm, is taken column by column in :data:`PARAMETERS` order (electrical first, then the mounts,
then the links); a column that keeps less than :data:`DEPENDENCE_TOL` of its norm outside the span
of the columns kept before it is left out (it is a combination of them: the fit would be
singular), and the combination is reported. The rest is fitted by
``scipy.optimize.least_squares`` (Levenberg-Marquardt, analytic-free central differences);
standard errors from ``s^2 (J^T J)^-1`` with ``s^2 = chi^2 / dof``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from acquisition.isl import ADC, ISLCalibration, compute_resolution, default_pot_adc, jacobian
from acquisition.isl_tolerance import (N_PARAMETERS, PARAMETER_NAMES, PARAMETERS, apply_deltas,
                                       parameter_index, station_angles, tolerance_scale)
from kneerig.conventions import to_deg, to_rad
from kneerig.errors import CalibrationError

DEPENDENCE_TOL = 1e-6
"""A unit column keeping less than this outside the span of the columns before it is dependent."""
WEAK_TOL = 1e-2
"""A kept column keeping less than this is reported as weakly identifiable (large SE)."""
SIGMA_FLOOR_V = 1e-7
"""Floor of a station's volts standard error (V): noise-free data weigh every joint alike."""
HOLDOUT_EVERY = 5
"""Every 5th station (the 5th, 10th, ...) is held out of the fit to validate it."""
MIN_FIT_POSES = 12
"""Fewest stations in the fit: 72 equations for at most 36 identifiable parameters (2x)."""
MIN_HOLDOUT_POSES = 3
MIN_POSES = MIN_FIT_POSES + MIN_HOLDOUT_POSES
"""Fewest stations of a calibration session (the fit needs 6 poses at the very least)."""
MISMATCH_MM = 60.0
MISMATCH_DEG = 30.0
"""A station read by the nominal linkage this far from its fixture pose is a wrong station."""
FD_STEP = 1e-6
"""Central-difference step of the Jacobian, in tolerance units."""


@dataclass(frozen=True)
class Stations:
    """The readings of a calibration session: one row per fixture station."""

    index: np.ndarray  # (n,) station numbers of the fixture (0-based)
    T_fixture: np.ndarray  # (n, 4, 4)
    volts: np.ndarray  # (n, 6)
    volts_se: np.ndarray  # (n, 6)
    n_samples: np.ndarray  # (n,)

    def __post_init__(self) -> None:
        n = self.volts.shape[0]
        if self.T_fixture.shape != (n, 4, 4) or self.volts.shape != (n, 6) \
                or self.volts_se.shape != (n, 6):
            raise CalibrationError("calibration stations: inconsistent array shapes")
        if not (np.all(np.isfinite(self.volts)) and np.all(np.isfinite(self.T_fixture))):
            raise CalibrationError("calibration stations hold non-finite volts or poses")

    def take(self, rows: np.ndarray) -> "Stations":
        return Stations(index=self.index[rows], T_fixture=self.T_fixture[rows],
                        volts=self.volts[rows], volts_se=self.volts_se[rows],
                        n_samples=self.n_samples[rows])

    @property
    def n(self) -> int:
        return int(self.volts.shape[0])


# --------------------------------------------------------------------------------------------
# pose errors
# --------------------------------------------------------------------------------------------
def pose_residuals(isl: ISLCalibration, volts: np.ndarray, T_fixture: np.ndarray) -> np.ndarray:
    """``(n, 6)``: position error (mm) and rotation vector of ``R_model R_fixture^T`` (rad)."""
    T = isl.pose_from_volts(volts)
    out = np.empty((T.shape[0], 6))
    out[:, :3] = T[:, :3, 3] - T_fixture[:, :3, 3]
    out[:, 3:] = Rotation.from_matrix(T[:, :3, :3] @ T_fixture[:, :3, :3].transpose(0, 2, 1)).as_rotvec()
    return out


def pose_error_summary(res: np.ndarray) -> dict[str, float]:
    """RMS and worst position (mm) and rotation (deg) error of residuals ``(n, 6)``."""
    if res.shape[0] == 0:
        return {"n": 0}
    pos = np.linalg.norm(res[:, :3], axis=1)
    rot = to_deg(np.linalg.norm(res[:, 3:], axis=1))
    return {"n": int(res.shape[0]), "rms_mm": float(np.sqrt(np.mean(pos**2))),
            "max_mm": float(pos.max()), "rms_deg": float(np.sqrt(np.mean(rot**2))),
            "max_deg": float(rot.max())}


# --------------------------------------------------------------------------------------------
# the session's readings -> checks
# --------------------------------------------------------------------------------------------
def check_stations(stations: Stations, nominal: ISLCalibration) -> None:
    """Refuse (one line, :class:`CalibrationError`) a session the fit cannot use.

    Too few stations (:data:`MIN_POSES`), a fixture pose outside the linkage's workspace (the
    nominal linkage cannot reach it within its potentiometers' travel), or a reading that is far
    from its fixture pose (:data:`MISMATCH_MM`, :data:`MISMATCH_DEG`: a wrong station).
    """
    if stations.n < MIN_POSES:
        raise CalibrationError(
            f"the calibration session has {stations.n} fixture poses; the fit needs at least "
            f"{MIN_POSES} ({MIN_FIT_POSES} to fit 36 parameters twice over, {MIN_HOLDOUT_POSES} "
            "held out to validate it): record more with --poses")
    _, ok = station_angles(nominal, stations.T_fixture)
    if not ok.all():
        k = int(stations.index[np.flatnonzero(~ok)[0]])
        raise CalibrationError(
            f"fixture station {k} is outside the ISL's workspace (the linkage cannot reach it "
            "within its potentiometers' travel): remove it from the session")
    with np.errstate(invalid="ignore"):
        res = pose_residuals(nominal, stations.volts, stations.T_fixture)
    bad = ~np.isfinite(res).all(axis=1) | (np.linalg.norm(res[:, :3], axis=1) > MISMATCH_MM) \
        | (to_deg(np.linalg.norm(res[:, 3:], axis=1)) > MISMATCH_DEG)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise CalibrationError(
            f"fixture station {int(stations.index[i])}: the linkage reads "
            f"{np.linalg.norm(res[i, :3]):.3g} mm, {to_deg(np.linalg.norm(res[i, 3:])):.3g} deg from "
            f"its certified pose (more than {MISMATCH_MM:g} mm or {MISMATCH_DEG:g} deg): a wrong "
            "station, or a pose outside the workspace")


# --------------------------------------------------------------------------------------------
# the fit
# --------------------------------------------------------------------------------------------
@dataclass
class Identifiability:
    """Which candidate parameters the data determine (column-scaled whitened Jacobian)."""

    candidates: list[str]
    kept: list[str]
    dropped: list[dict[str, Any]]  # {"name", "reason", "dependent_on", "residual_fraction"}
    weak: list[dict[str, Any]]
    rank: int
    singular_values: list[float]
    condition_number_candidates: float
    condition_number_kept: float


@dataclass
class ISLFit:
    """The result of :func:`fit_isl`."""

    nominal: ISLCalibration
    calibrated: ISLCalibration
    delta: np.ndarray  # (48,) estimated deviations from nominal (0 where not fitted)
    se: np.ndarray  # (48,) standard errors (NaN where not fitted)
    identifiability: Identifiability
    chi2: float
    dof: int
    errors: dict[str, dict[str, dict[str, float]]]  # {"fit"|"held_out": {"nominal"|"calibrated"}}
    resolution: dict[str, float]
    accuracy: dict[str, float]
    n_fit: int
    n_held_out: int
    fit_index: list[int] = field(default_factory=list)
    held_out_index: list[int] = field(default_factory=list)
    iterations: int = 0

    def parameter_table(self) -> list[dict[str, Any]]:
        kept = set(self.identifiability.kept)
        nom = _nominal_values(self.nominal)
        rows = []
        for i, p in enumerate(PARAMETERS):
            if p.name not in kept:
                continue
            rows.append({"name": p.name, "unit": p.unit, "nominal": float(nom[i]),
                         "estimate": float(nom[i] + self.delta[i]), "deviation": float(self.delta[i]),
                         "se": float(self.se[i])})
        return rows


def _nominal_values(isl: ISLCalibration) -> np.ndarray:
    """The parameters' nominal values ``(48,)`` (mounts' deviations are 0 by definition)."""
    pots, geo = isl.potentiometers, isl.geometry
    v = np.zeros(N_PARAMETERS)
    v[0:6] = pots.gain_V_per_rad
    v[6:12] = pots.offset_V
    v[24:30] = [x.a_mm for x in geo.links]
    v[30:36] = [x.alpha_rad for x in geo.links]
    v[36:42] = [x.d_mm for x in geo.links]
    v[42:48] = [x.theta_offset_rad for x in geo.links]
    return v


class _Problem:
    """The whitened residual of the fit stations as a function of scaled deviations ``x``."""

    def __init__(self, nominal: ISLCalibration, stations: Stations, free: np.ndarray,
                 scale: np.ndarray) -> None:
        self.nominal = nominal
        self.st = stations
        self.free = free
        self.scale = scale
        pots = nominal.potentiometers
        theta = pots.theta_from_volts(stations.volts)
        slope = pots.gain_V_per_rad + 2 * pots.quadratic_V_per_rad2 * theta
        sigma_theta = np.sqrt(stations.volts_se**2 + SIGMA_FLOOR_V**2) / slope  # (n, 6) rad
        J = jacobian(nominal.geometry, theta)  # (n, 6, 6)
        try:
            Jinv = np.linalg.inv(J)
        except np.linalg.LinAlgError:
            raise CalibrationError("a fixture station puts the linkage in a singular posture") from None
        self.W = Jinv / sigma_theta[:, :, None]  # (n, 6, 6): residual -> joint-noise units

    def delta(self, x: np.ndarray) -> np.ndarray:
        d = np.zeros(N_PARAMETERS)
        d[self.free] = x * self.scale[self.free]
        return d

    def residual(self, x: np.ndarray) -> np.ndarray:
        isl = apply_deltas(self.nominal, self.delta(x))
        r = pose_residuals(isl, self.st.volts, self.st.T_fixture)
        return np.einsum("nij,nj->ni", self.W, r).ravel()

    def jac(self, x: np.ndarray) -> np.ndarray:
        cols = []
        for k in range(x.size):
            e = np.zeros(x.size)
            e[k] = FD_STEP
            cols.append((self.residual(x + e) - self.residual(x - e)) / (2 * FD_STEP))
        return np.stack(cols, axis=1)


def analyse_identifiability(J: np.ndarray, names: list[str]) -> Identifiability:
    """Column-by-column selection of the identifiable parameters of ``J`` ``(m, p)``.

    Columns are scaled to unit norm; column ``k`` is kept when it keeps at least
    :data:`DEPENDENCE_TOL` of its norm outside the span of the kept columns before it.
    """
    norms = np.linalg.norm(J, axis=0)
    Js = J / np.where(norms > 0, norms, 1.0)
    s = np.linalg.svd(Js, compute_uv=False)
    rank = int(np.sum(s > DEPENDENCE_TOL * s[0])) if s.size else 0
    cond_all = float(s[0] / s[-1]) if s.size and s[-1] > 0 else float("inf")
    Q = np.zeros((J.shape[0], 0))
    kept: list[int] = []
    dropped: list[dict[str, Any]] = []
    weak: list[dict[str, Any]] = []
    for k, name in enumerate(names):
        c = Js[:, k]
        if norms[k] == 0:
            dropped.append({"name": name, "reason": "no effect on the fixture poses (zero column)",
                            "dependent_on": [], "residual_fraction": 0.0})
            continue
        r = c - Q @ (Q.T @ c)
        r = r - Q @ (Q.T @ r)
        frac = float(np.linalg.norm(r))
        if frac < DEPENDENCE_TOL:
            coef = np.linalg.lstsq(Js[:, kept], c, rcond=None)[0]
            order = np.argsort(-np.abs(coef))
            deps = [{"name": names[kept[i]], "coefficient": float(coef[i])}
                    for i in order[:4] if abs(coef[i]) >= 1e-3 * np.abs(coef).max()]
            dropped.append({
                "name": name, "dependent_on": deps, "residual_fraction": frac,
                "reason": (f"dependent on {', '.join(d['name'] for d in deps)} (its scaled column keeps "
                           f"{frac:.1e} of its norm outside theirs, below {DEPENDENCE_TOL:g}): "
                           "fitting it too would make the fit singular")})
            continue
        if frac < WEAK_TOL:
            weak.append({"name": name, "residual_fraction": frac})
        kept.append(k)
        Q = np.column_stack([Q, r / frac])
    sk = np.linalg.svd(Js[:, kept], compute_uv=False)
    cond_kept = float(sk[0] / sk[-1]) if sk.size and sk[-1] > 0 else float("inf")
    return Identifiability(candidates=list(names), kept=[names[k] for k in kept], dropped=dropped,
                           weak=weak, rank=rank, singular_values=[float(x) for x in s],
                           condition_number_candidates=cond_all, condition_number_kept=cond_kept)


def split_stations(n: int, *, every: int = HOLDOUT_EVERY) -> tuple[np.ndarray, np.ndarray]:
    """Row indices ``(fit, held_out)``: every ``every``-th station (the ``every``-th first) is held out."""
    rows = np.arange(n)
    held = (rows % every) == every - 1
    return rows[~held], rows[held]


def fit_isl(stations: Stations, nominal: ISLCalibration, *, parameters: list[str] | None = None,
            adc: ADC | None = None, check: bool = True) -> ISLFit:
    """Fit the identifiable ISL parameters to a calibration session's stations.

    Parameters
    ----------
    stations : Stations
        Mean volts per fixture station and their standard errors.
    nominal : ISLCalibration
        What the lab believes (the drawing, or the last calibration): the start of the fit.
    parameters : list of str, optional
        Candidate parameters (default: all of :data:`acquisition.isl_tolerance.PARAMETERS`);
        those the data cannot separate from the ones before them are left out and reported.
    adc : ADC, optional
        The potentiometers' ADC, for the resolution (default :func:`acquisition.isl.default_pot_adc`).
    check : bool
        Refuse sessions :func:`check_stations` refuses.

    Returns
    -------
    ISLFit
    """
    from scipy.optimize import least_squares

    if check:
        check_stations(stations, nominal)
    names = list(PARAMETER_NAMES) if parameters is None else list(parameters)
    cand = parameter_index(names)
    fit_rows, held_rows = split_stations(stations.n)
    st_fit, st_held = stations.take(fit_rows), stations.take(held_rows)
    if st_fit.n * 6 < len(cand):
        raise CalibrationError(f"{st_fit.n} fit poses give {6 * st_fit.n} equations for "
                               f"{len(cand)} parameters: record more poses")
    scale = tolerance_scale(nominal)
    probe = _Problem(nominal, st_fit, cand, scale)
    ident = analyse_identifiability(probe.jac(np.zeros(cand.size)), names)
    free = parameter_index(ident.kept)
    prob = _Problem(nominal, st_fit, free, scale)
    sol = least_squares(prob.residual, np.zeros(free.size), jac=prob.jac, method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    x = sol.x
    r = prob.residual(x)
    chi2 = float(r @ r)
    dof = max(r.size - free.size, 1)
    J = prob.jac(x)
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    cov_x = (Vt.T / s**2) @ Vt * max(chi2 / dof, np.finfo(float).tiny)
    delta = prob.delta(x)
    se = np.full(N_PARAMETERS, np.nan)
    se[free] = np.sqrt(np.diag(cov_x)) * scale[free]
    calibrated = apply_deltas(nominal, delta)
    errors = {}
    for key, st in (("fit", st_fit), ("held_out", st_held)):
        errors[key] = {
            "nominal": pose_error_summary(pose_residuals(nominal, st.volts, st.T_fixture)),
            "calibrated": pose_error_summary(pose_residuals(calibrated, st.volts, st.T_fixture))}
    adc = adc or default_pot_adc()
    theta_eq = to_rad(np.asarray(_theta_eq_deg()))
    resolution = compute_resolution(calibrated.geometry, calibrated.potentiometers, adc, theta_eq)
    accuracy = _predicted_accuracy(nominal, delta, free, scale, cov_x, theta_eq)
    accuracy.update({f"held_out_{k}": v for k, v in errors["held_out"]["calibrated"].items() if k != "n"})
    return ISLFit(nominal=nominal, calibrated=calibrated, delta=delta, se=se, identifiability=ident,
                  chi2=chi2, dof=dof, errors=errors, resolution=resolution, accuracy=accuracy,
                  n_fit=st_fit.n, n_held_out=st_held.n,
                  fit_index=[int(i) for i in st_fit.index],
                  held_out_index=[int(i) for i in st_held.index], iterations=int(sol.nfev))


def _theta_eq_deg() -> tuple[float, ...]:
    from acquisition.isl import DEFAULT_THETA_EQ_DEG

    return DEFAULT_THETA_EQ_DEG


def _predicted_accuracy(nominal: ISLCalibration, delta: np.ndarray, free: np.ndarray,
                        scale: np.ndarray, cov_x: np.ndarray, theta_eq: np.ndarray) -> dict[str, float]:
    """1-sd pose error at the equilibrium posture from the parameters' covariance (mm, deg)."""
    v_eq = nominal.potentiometers.volts_from_theta(theta_eq[None, :])

    def pose(x: np.ndarray) -> np.ndarray:
        d = delta.copy()
        d[free] += x * scale[free]
        T = apply_deltas(nominal, d).pose_from_volts(v_eq)[0]
        return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()])

    G = np.empty((6, free.size))
    for k in range(free.size):
        e = np.zeros(free.size)
        e[k] = FD_STEP
        G[:, k] = (pose(e) - pose(-e)) / (2 * FD_STEP)
    C = G @ cov_x @ G.T
    return {"predicted_sd_mm": float(np.sqrt(np.trace(C[:3, :3]))),
            "predicted_sd_deg": float(to_deg(np.sqrt(np.trace(C[3:, 3:]))))}


__all__ = ["Stations", "ISLFit", "Identifiability", "fit_isl", "check_stations", "pose_residuals",
           "pose_error_summary", "analyse_identifiability", "split_stations", "DEPENDENCE_TOL",
           "MIN_POSES", "MIN_FIT_POSES", "HOLDOUT_EVERY"]
