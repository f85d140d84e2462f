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

from acquisition.calibration_options import (HOLDOUT_EVERY, MIN_FIT_POSES, MIN_HOLDOUT_POSES,
                                             MIN_POSES)
from acquisition.isl import (ADC, DEFAULT_THETA_EQ_DEG, ISLCalibration, compute_resolution,
                             default_pot_adc, jacobian)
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
MISMATCH_MM = 60.0
MISMATCH_DEG = 30.0
"""A station read by the nominal linkage this far from its fixture pose is a wrong station."""
CHI2_WARN = 4.0
"""A reduced chi^2 above this is warned about (the residuals are not the readings' noise)."""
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
    warnings: list[str] = field(default_factory=list)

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
    theta_eq = to_rad(np.asarray(DEFAULT_THETA_EQ_DEG))
    resolution = compute_resolution(calibrated.geometry, calibrated.potentiometers, adc, theta_eq)
    accuracy = _predicted_accuracy(nominal, delta, free, scale, cov_x, theta_eq)
    accuracy.update({f"held_out_{k}": v for k, v in errors["held_out"]["calibrated"].items() if k != "n"})
    warnings = []
    if chi2 / dof > CHI2_WARN:
        worst = int(np.argmax(np.linalg.norm(r.reshape(-1, 6), axis=1)))
        warnings.append(
            f"reduced chi^2 {chi2 / dof:.3g} > {CHI2_WARN:g}: the residuals exceed the readings' noise "
            f"(worst: fixture station {int(st_fit.index[worst])}); a wrong station, a loose mount "
            "or an error the model lacks")
    for w in ident.weak:
        warnings.append(f"{w['name']} is weakly identifiable (its scaled column keeps "
                        f"{w['residual_fraction']:.1e} of its norm outside the others'): large SE")
    return ISLFit(nominal=nominal, calibrated=calibrated, delta=delta, se=se, identifiability=ident,
                  chi2=chi2, dof=dof, errors=errors, resolution=resolution, accuracy=accuracy,
                  n_fit=st_fit.n, n_held_out=st_held.n,
                  fit_index=[int(i) for i in st_fit.index],
                  held_out_index=[int(i) for i in st_held.index], iterations=int(sol.nfev),
                  warnings=warnings)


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


# --------------------------------------------------------------------------------------------
# a calibration session (recording) -> stations; the fit -> the calibration file
# --------------------------------------------------------------------------------------------
@dataclass
class CalibrationSession:
    """What :func:`read_calibration_session` found in a calibration session."""

    path: str
    session: dict[str, Any]
    calibration_doc: dict[str, Any]
    nominal: ISLCalibration
    stations: Stations
    linkage: dict[str, str] | None
    fixture_name: str
    sha256: str


def _fixture_stations(session: dict[str, Any], where: str) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    from acquisition.calibration_session import FIXTURE_KEY, SESSION_KIND
    from acquisition.isl_calibration_file import fixture_from_doc

    if session.get("kind") != SESSION_KIND or not isinstance(session.get(FIXTURE_KEY), dict):
        raise CalibrationError(f"{where} is not an ISL calibration session (no session kind "
                               f"{SESSION_KIND!r} with an {FIXTURE_KEY!r} record): record one with "
                               "kneerig simulate-calibration")
    fx = session[FIXTURE_KEY]
    rows = fx.get("stations")
    if not isinstance(rows, list) or not rows:
        raise CalibrationError(f"{where}: the fixture record lists no stations")
    try:
        name, T = fixture_from_doc({"format": fx.get("format"), "name": fx.get("name", ""),
                                    "poses": [r["T_femur_tibia"] for r in rows]}, source=where)
        index = np.array([int(r["station"]) for r in rows])
        t0 = np.array([int(r["t_start_ns"]) for r in rows], dtype=np.int64)
        t1 = np.array([int(r["t_end_ns"]) for r in rows], dtype=np.int64)
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{where}: a fixture station lacks station, T_femur_tibia, "
                               "t_start_ns or t_end_ns") from None
    if np.any(t1 <= t0) or np.any(t0[1:] < t1[:-1]):
        raise CalibrationError(f"{where}: the fixture stations' windows are empty or overlap")
    return name, index, T, np.stack([t0, t1], axis=1)


def read_calibration_session(path: str, *, validate_crcs: bool = True) -> CalibrationSession:
    """Stream a calibration session: the mean volts, their standard errors and the samples at an
    ADC rail of every docked window. One-line errors: not a calibration session, a station
    without samples, a saturated potentiometer."""
    import hashlib

    from kneerig import records as rf
    from recordings.check import adc_rails
    from acquisition.isl_calibration_file import recording_linkage
    from recordings.reader import MetadataRecord, RecordingReader
    from kneerig.errors import BadInputError, RecordingError

    where = f"calibration session {str(path)!r}"
    reader = RecordingReader(path, validate_crcs=validate_crcs)
    session: dict[str, Any] | None = None
    cal_doc: Any = None
    acc: dict[str, Any] = {}

    def setup() -> None:
        name, index, T, win = _fixture_stations(session or {}, where)
        rails = adc_rails(cal_doc if isinstance(cal_doc, dict) else None)[rf.TOPIC_ISL]
        n = index.size
        acc.update(name=name, index=index, T=T, win=win, rails=rails, s1=np.zeros((n, 6)),
                   s2=np.zeros((n, 6)), ref=None, count=np.zeros(n, dtype=np.int64),
                   rail=np.zeros((n, 6), dtype=np.int64))

    for item in reader:
        if isinstance(item, MetadataRecord):
            if item.name == rf.METADATA_SESSION:
                session = item.data
            elif item.name == rf.METADATA_CALIBRATION:
                cal_doc = item.data
            continue
        if not isinstance(item, tuple) or item[0] != rf.TOPIC_ISL:
            continue
        if not acc:
            setup()
        block = item[1]
        t = block.times_ns()
        k = np.searchsorted(acc["win"][:, 0], t, side="right") - 1
        inside = (k >= 0) & (t < acc["win"][np.maximum(k, 0), 1])
        if not inside.any():
            continue
        k, v = k[inside], block.volts[inside]
        if acc["ref"] is None:
            acc["ref"] = v[0].copy()  # shift: sums of squares without cancellation
        dv = v - acc["ref"]
        for j in range(6):
            acc["s1"][:, j] += np.bincount(k, weights=dv[:, j], minlength=acc["s1"].shape[0])
            acc["s2"][:, j] += np.bincount(k, weights=dv[:, j] ** 2, minlength=acc["s1"].shape[0])
            acc["rail"][:, j] += np.bincount(k, weights=acc["rails"].mask(v[:, j:j + 1])[:, 0],
                                             minlength=acc["s1"].shape[0]).astype(np.int64)
        acc["count"] += np.bincount(k, minlength=acc["count"].size)
    if reader.report.status == "not_kneerig":
        raise RecordingError(f"{path}: not a kneerig recording ({reader.report.not_kneerig_reason()})")
    if session is None:
        raise CalibrationError(f"{where} has no session record")
    if not acc:
        setup()
    if not isinstance(cal_doc, dict) or not isinstance(cal_doc.get("isl"), dict):
        raise CalibrationError(f"{where} has no calibration record with an 'isl' part (the nominal "
                               "linkage the fit starts from)")
    try:
        nominal = ISLCalibration.from_calibration(cal_doc["isl"])
    except BadInputError as error:
        raise CalibrationError(f"{where}: {error}") from None
    count = acc["count"]
    if np.any(count < 2):
        i = int(np.flatnonzero(count < 2)[0])
        raise CalibrationError(f"{where}: fixture station {int(acc['index'][i])} has {int(count[i])} "
                               "samples in its docked window (cut off or damaged session?)")
    rail = acc["rail"]
    if rail.any():
        i, j = (int(x) for x in np.argwhere(rail > 0)[0])
        raise CalibrationError(
            f"{where}: fixture station {int(acc['index'][i])}: potentiometer {nominal.channel_names[j]} "
            f"is saturated (at its ADC rail in {int(rail[i, j])} of {int(count[i])} samples): its "
            "reading is clipped; check the pot's wiring and travel, or leave that station out")
    n = count[:, None].astype(float)
    mean_dv = acc["s1"] / n
    var = np.maximum(acc["s2"] / n - mean_dv**2, 0.0) * n / (n - 1)
    stations = Stations(index=acc["index"], T_fixture=acc["T"], volts=acc["ref"] + mean_dv,
                        volts_se=np.sqrt(var / n), n_samples=count)
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return CalibrationSession(path=str(path), session=session, calibration_doc=cal_doc,
                              nominal=nominal, stations=stations, linkage=recording_linkage(cal_doc),
                              fixture_name=acc["name"], sha256=h.hexdigest())


def calibrate_session(path: str, *, parameters: list[str] | None = None,
                      validate_crcs: bool = True) -> tuple[ISLFit, CalibrationSession]:
    """Read a calibration session and fit it (:func:`read_calibration_session`, :func:`fit_isl`)."""
    from acquisition.isl import ADC as _ADC

    cs = read_calibration_session(path, validate_crcs=validate_crcs)
    if cs.linkage is None:
        raise CalibrationError(
            f"calibration session {str(path)!r} names no linkage (its calibration record has no "
            "isl.linkage serial): a calibration must say which linkage it is for (simulate-"
            "calibration --isl-seed S records linkage SIM-ISL-S)")
    adc_doc = cs.calibration_doc["isl"].get("adc")
    adc = None
    if isinstance(adc_doc, dict):
        try:
            adc = _ADC(bits=int(adc_doc["bits"]), v_min=float(adc_doc["v_min"]),
                       v_max=float(adc_doc["v_max"]))
        except (KeyError, TypeError, ValueError):
            adc = None
    return fit_isl(cs.stations, cs.nominal, parameters=parameters, adc=adc), cs


def calibration_document(fit: ISLFit, cs: CalibrationSession) -> dict[str, Any]:
    """The ISL calibration file (``kneerig.isl_calibration.v1``, ``recordings/CALIBRATION.md``)."""
    import os

    from acquisition.isl_calibration_file import ISL_CALIBRATION_FORMAT
    from kneerig.version import __version__

    ident = fit.identifiability
    return {
        "format": ISL_CALIBRATION_FORMAT,
        "linkage": dict(cs.linkage or {}),
        "created": {"software": f"kneerig {__version__}", "session": os.path.basename(cs.path),
                    "session_sha256": cs.sha256, "session_date": cs.session.get("date"),
                    "fixture": cs.fixture_name, "n_stations": cs.stations.n},
        "isl": fit.calibrated.to_calibration(),
        "fit": {
            "method": "weighted least squares (scipy least_squares, Levenberg-Marquardt); pose "
                      "residuals whitened by each station's joint noise",
            "parameters": fit.parameter_table(),
            "not_identifiable": [{"name": d["name"], "reason": d["reason"],
                                  "dependent_on": d["dependent_on"]} for d in ident.dropped],
            "weakly_identifiable": ident.weak,
            "identifiability": {
                "candidates": len(ident.candidates), "kept": len(ident.kept), "rank": ident.rank,
                # None: infinite (an exactly singular set; JSON has no infinity)
                "condition_number_candidates": _finite(ident.condition_number_candidates),
                "condition_number_kept": _finite(ident.condition_number_kept),
                "dependence_tol": DEPENDENCE_TOL},
            "chi2": fit.chi2, "dof": fit.dof, "reduced_chi2": fit.chi2 / fit.dof,
            "stations": {"fit": fit.fit_index, "held_out": fit.held_out_index},
            "pose_error": fit.errors,
            "resolution": fit.resolution,
            "accuracy": fit.accuracy,
            "warnings": list(fit.warnings),
        },
    }


def _cond(x: float | None) -> str:
    return "infinite" if x is None else f"{x:.3g}"


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def format_report(doc: dict[str, Any]) -> str:
    """A human-readable summary of a calibration document."""
    f = doc["fit"]
    ident = f["identifiability"]
    lines = [f"ISL calibration of linkage {doc['linkage'].get('serial')} from {doc['created']['session']} "
             f"({doc['created']['n_stations']} stations: {len(f['stations']['fit'])} fitted, "
             f"{len(f['stations']['held_out'])} held out)",
             f"  identifiable: {ident['kept']} of {ident['candidates']} parameters (rank {ident['rank']}; "
             f"condition number of the column-scaled Jacobian {_cond(ident['condition_number_kept'])}, "
             f"{_cond(ident['condition_number_candidates'])} with all candidates)",
             f"  reduced chi^2 {f['reduced_chi2']:.3g} ({f['dof']} dof)",
             "  parameter                  nominal       estimate      SE"]
    for r in f["parameters"]:
        lines.append(f"  {r['name']:<24} {r['nominal']:>12.6g} {r['estimate']:>14.8g} {r['se']:>10.2g} {r['unit']}")
    lines.append("  not identifiable (left at nominal):")
    for d in f["not_identifiable"]:
        lines.append(f"    {d['name']}: {d['reason']}")
    for key in ("fit", "held_out"):
        e = f["pose_error"][key]
        for which in ("nominal", "calibrated"):
            s = e[which]
            if s.get("n"):
                lines.append(f"  {key.replace('_', '-')} poses, {which:<10}: RMS {s['rms_mm']:.4g} mm "
                             f"{s['rms_deg']:.4g} deg, worst {s['max_mm']:.4g} mm {s['max_deg']:.4g} deg")
    res, acc = f["resolution"], f["accuracy"]
    lines.append(f"  resolution (half an ADC LSB per joint, worst case): {res['translation_mm']:.3g} mm, "
                 f"{res['rotation_deg']:.3g} deg")
    lines.append(f"  accuracy: held-out RMS {acc.get('held_out_rms_mm', float('nan')):.3g} mm "
                 f"{acc.get('held_out_rms_deg', float('nan')):.3g} deg; predicted 1 sd at the neutral "
                 f"pose {acc['predicted_sd_mm']:.2g} mm {acc['predicted_sd_deg']:.2g} deg")
    lines += [f"  warning: {w}" for w in f.get("warnings", [])]
    return "\n".join(lines)
