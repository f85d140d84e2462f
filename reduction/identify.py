"""Identify the knee stiffness from a recording and build the hand-off result.

Pipeline: :func:`reduction.measure.measure_recording` (read, calibrate, segment, measure) ->
:func:`reduction.stiffness.identify_paper` or :func:`reduction.stiffness.identify_lsq` on the
ACL-cut series -> ``K_knee = K_joint(acl_cut) - K_layer`` -> validation on the intact series
(``K_knee + K_layer + K_ACL`` vs measured) -> a JSON-ready result that ``knee_model`` loads
(top-level ``K_knee_rad``, ``acl``, ``cartilage``).

Matrices are (6, 6) in N, mm, rad; U in the JSON is in mm and degrees (rows), as the paper prints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD, DOF_NAMES
from kneerig.errors import BadFileError, SingularDataError
from kneerig.jsonio import load_json_file
from kneerig.inputs import sha256_file  # noqa: F401  (re-exported in __all__)
from kneerig.knee import cartilage_from_dict, graft_from_dict, paper_reference

from reduction.calibration import Calibration, load_calibration_file
from reduction.measure import LOAD_NAMES, Measurement, SeriesMeasurement, measure_recording
from reduction.options import METHODS, IdentifyOptions  # noqa: F401  (re-exported: defined once there)
from reduction.soundness import exclude_unsound
from reduction.stiffness import (
    LsqFit,
    PaperSteps,
    Validation,
    identify_lsq,
    identify_paper,
    to_report_units,
    validate_prediction,
)

RESULT_FORMAT = "kneerig.stiffness_result.v1"


@dataclass(slots=True)
class Identification:
    """The result of :func:`identify_recording` (arrays N, mm, rad)."""

    options: IdentifyOptions
    measurement: Measurement
    acl: dict[str, Any]
    cartilage: dict[str, Any]
    geometry_source: str
    K_layer: np.ndarray
    K_acl: np.ndarray
    K_joint_acl_cut: np.ndarray
    K_knee: np.ndarray
    paper_acl_cut: PaperSteps | None
    lsq_acl_cut: LsqFit | None
    K_joint_intact_measured: np.ndarray | None
    K_joint_intact_predicted: np.ndarray
    validation: Validation | None
    comparison: dict[str, Any] | None
    warnings: list[str]
    input_sha256: str
    input_path: str
    extra: dict[str, Any] = field(default_factory=dict)

    def __repr__(self) -> str:  # the generated one prints every array (~1 MB)
        return (f"Identification(method={self.options.method!r}, input_path={self.input_path!r}, "
                f"K_knee diagonal={[float(f'{x:.4g}') for x in self.K_knee.diagonal()]}, "
                f"{len(self.warnings)} warning(s))")


# --------------------------------------------------------------------------------------------
def _geometry_from(doc: Any) -> tuple[dict[str, Any], dict[str, Any]] | None:
    if isinstance(doc, dict) and isinstance(doc.get("acl"), dict) and isinstance(doc.get("cartilage"), dict):
        return doc["acl"], doc["cartilage"]
    return None


def load_geometry_file(path: str) -> tuple[dict[str, Any], dict[str, Any], str]:
    """``--geometry``: the file's ``acl`` and ``cartilage`` objects, validated (one line on error)."""
    doc = load_json_file(path, what="--geometry")
    found = _geometry_from(doc)
    if found is None:
        raise BadFileError(f"--geometry {path!r} lacks 'acl' and 'cartilage' objects")
    source = f"--geometry {path!r}"
    _element_matrices(found[0], found[1], source=source)
    return found[0], found[1], source


def resolve_geometry(
    measurement: Measurement, *, geometry_file: str | None
) -> tuple[dict[str, Any], dict[str, Any], str]:
    """ACL and cartilage geometry: ``--geometry`` file, else the recording's session/specimen
    metadata, else the paper's knee (``kneerig/data/loch1992.json``, the foundation's one copy).

    The objects are returned as found (they are written to the result); :func:`_element_matrices`
    validates them through :mod:`kneerig.knee`, as the model does.
    """
    if geometry_file is not None:
        return load_geometry_file(geometry_file)
    candidates: list[tuple[str, Any]] = []
    if measurement.session is not None:
        candidates.append(("session metadata", measurement.session))
        candidates.append(("session specimen metadata", measurement.session.get("specimen")))
    for name, doc in measurement.specimen_metadata.items():
        candidates.append((f"metadata record {name!r}", doc))
        if isinstance(doc, dict):
            candidates.append((f"metadata record {name!r}", doc.get("specimen")))
    for where, doc in candidates:
        found = _geometry_from(doc)
        if found is not None:
            return found[0], found[1], where
    doc = paper_reference()
    return doc["acl"], doc["cartilage"], "packaged reference kneerig/data/loch1992.json"


def _element_matrices(acl: dict[str, Any], cartilage: dict[str, Any], *,
                      source: str = "") -> tuple[np.ndarray, np.ndarray]:
    """K_ACL and K_layer of the validated graft and cartilage (:mod:`kneerig.knee`, as the model)."""
    graft = graft_from_dict(acl, source=source)
    layer = cartilage_from_dict(cartilage, source=source)
    return graft.stiffness(), layer.stiffness()


def _damage_note(measurement: Measurement) -> str:
    if measurement.truncated:
        return " (the recording is truncated)"
    return " (the recording is damaged: see the warnings)" if measurement.damaged else ""


def _require_complete(series: SeriesMeasurement | None, name: str, measurement: Measurement) -> SeriesMeasurement:
    if series is None:
        extra = _damage_note(measurement)
        raise SingularDataError(f"the recording has no usable {name} series{extra}; K cannot be identified")
    missing = [LOAD_NAMES[j] for j in range(6) if series.n_repeats[j] == 0]
    if missing:
        extra = _damage_note(measurement)
        raise SingularDataError(
            f"series {name}: load(s) {', '.join(missing)} have no usable repeat{extra}; U is incomplete"
        )
    return series


def identify_recording(path: str | Path, *, options: IdentifyOptions) -> Identification:
    """Read, calibrate, segment, measure and identify; see the module docstring.

    Raises
    ------
    kneerig.errors.KneerigError
        Any user-caused failure (bad file, missing data, singular U), with a one-line message.
    """
    calibration: Calibration | None = None
    if options.calibration_file is not None:
        calibration = load_calibration_file(options.calibration_file)
    # a bad --geometry is refused before the recording is read
    geometry = load_geometry_file(options.geometry_file) if options.geometry_file is not None else None
    measurement = measure_recording(path, options=options.measure_options(),
                                 calibration_override=calibration, validate_crcs=options.validate_crcs)
    # gaps, saturated and NaN spans found during the scan: drop the repeats they touch, name them
    exclude_unsound(measurement, options=options.measure_options())
    warnings = list(measurement.warnings)
    acl, cartilage, geometry_source = geometry or resolve_geometry(measurement, geometry_file=None)
    K_acl, K_layer = _element_matrices(acl, cartilage, source=geometry_source)
    cut = _require_complete(measurement.series.get("acl_cut"), "acl_cut", measurement)
    thr = dict(threshold_mm=options.threshold_mm, threshold_deg=options.threshold_deg,
               assume_diagonal_mm=options.assume_diagonal_mm, assume_diagonal_deg=options.assume_diagonal_deg)
    _check_loads(cut, warnings)
    paper_cut = identify_paper(cut.U, cut.F_diag, **thr)
    lsq_cut: LsqFit | None = None
    comparison: dict[str, Any] | None = None
    if options.method == "paper":
        warnings += [f"acl_cut: {w}" for w in paper_cut.warnings]
        K_cut = paper_cut.K_joint
    else:
        from reduction.observations import series_observations

        obs = series_observations(cut, measurement.calibration, baseline="segment")
        lsq_cut = identify_lsq(obs.dq, obs.df, noise_cov=obs.noise_cov, groups=obs.load)
        warnings += [f"acl_cut lsq: {w}" for w in lsq_cut.warnings]
        K_cut = lsq_cut.K
        # the paper's steps (thresholds, assumed diagonals) only serve the comparison: their
        # warnings are the comparison's, not the lsq result's
        comparison = _compare(lsq_cut, paper_cut.K_joint)
        comparison["paper_warnings"] = [f"acl_cut: {w}" for w in paper_cut.warnings]
    K_knee = K_cut - K_layer
    K_knee = 0.5 * (K_knee + K_knee.T)
    if np.min(np.linalg.eigvalsh(K_knee)) <= 0:
        warnings.append("K_knee is not positive definite; the model will refuse it "
                        f"(smallest eigenvalue {np.min(np.linalg.eigvalsh(K_knee)):.4g})")
    K_pred = K_knee + K_layer + K_acl
    intact = measurement.series.get("intact")
    K_intact: np.ndarray | None = None
    validation: Validation | None = None
    if intact is None or np.any(intact.n_repeats == 0):
        missing = "no usable intact series" if intact is None else (
            "intact load(s) " + ", ".join(LOAD_NAMES[j] for j in range(6) if intact.n_repeats[j] == 0)
            + " have no usable repeat")
        warnings.append(f"{missing}; validation skipped")
    else:
        _check_loads(intact, warnings)
        try:
            if options.method == "paper":
                steps = identify_paper(intact.U, intact.F_diag, **thr)
                warnings += [f"intact: {w}" for w in steps.warnings]
                K_intact = steps.K_joint
            else:
                # the intact knee moves ~0.5 mm: baseline noise matters, so the unloaded pose
                # is fitted over all of the series' baselines (reduction.observations)
                from reduction.observations import series_observations

                obs = series_observations(intact, measurement.calibration, baseline="series")
                warnings += obs.warnings
                K_intact = identify_lsq(obs.dq, obs.df, noise_cov=obs.noise_cov, groups=obs.load).K
        except SingularDataError as error:
            warnings.append(f"intact stiffness not identified: {error}")
        validation = validate_prediction(intact.U, K_pred, intact.F_full)
    return Identification(
        options=options,
        measurement=measurement,
        acl=acl,
        cartilage=cartilage,
        geometry_source=geometry_source,
        K_layer=K_layer,
        K_acl=K_acl,
        K_joint_acl_cut=K_cut,
        K_knee=K_knee,
        paper_acl_cut=paper_cut,
        lsq_acl_cut=lsq_cut,
        K_joint_intact_measured=K_intact,
        K_joint_intact_predicted=K_pred,
        validation=validation,
        comparison=comparison,
        warnings=warnings,
        input_sha256=measurement.report.walk.sha256 or sha256_file(path),
        input_path=str(path),
    )


def _check_loads(series: SeriesMeasurement, warnings: list[str]) -> None:
    """Warn when a load's measured wrench is far from a pure diagonal load (misaligned axis)."""
    F = series.F_full
    for j in range(6):
        col = F[:, j]
        if col[j] <= 0:
            warnings.append(f"{series.series} load {LOAD_NAMES[j]}: measured component {col[j]:.4g} is not "
                            "positive (load applied in the wrong direction?)")
            continue
        # compare like units: forces vs forces, moments vs moments
        same = slice(0, 3) if j < 3 else slice(3, 6)
        off = np.delete(col[same], j % 3)
        ratio = float(np.max(np.abs(off)) / col[j]) if off.size else 0.0
        if ratio > 0.05:
            warnings.append(f"{series.series} load {LOAD_NAMES[j]}: off-axis measured component is "
                            f"{100 * ratio:.1f}% of the load (misaligned load axis); the paper method "
                            "uses the diagonal only, lsq uses the measured wrench")


def _compare(fit: LsqFit, K_paper: np.ndarray) -> dict[str, Any]:
    """Where the lsq estimate differs from the paper method's by more than 2 standard errors."""
    diff = fit.K - K_paper
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(fit.K_se > 0, np.abs(diff) / fit.K_se, np.inf)
    comps = [[int(i), int(j)] for i, j in zip(*np.nonzero(np.triu(z > 2.0)))]
    rel_diag = (np.diag(diff) / np.where(np.diag(K_paper) != 0, np.diag(K_paper), np.nan)).tolist()
    return {
        "K_joint_acl_cut_paper": K_paper.tolist(),
        "difference_lsq_minus_paper": diff.tolist(),
        "relative_difference_diagonal": rel_diag,
        "components_beyond_2se": comps,
    }


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------
def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    return x


def result_to_dict(result: Identification) -> dict[str, Any]:
    """The JSON document of ``--json`` / ``--out`` (loadable by ``knee_model``).

    Layout: ``K_knee_rad``, ``acl``, ``cartilage`` (reference-file layout), ``method``,
    ``K_joint_acl_cut``, ``K_knee``, ``K_joint_intact_measured``, ``K_joint_intact_predicted``,
    ``K_layer``, ``K_acl`` (N, mm, rad); ``U`` {series: 6x6 mm/deg, measured repeat means};
    ``U_adjusted`` {series: 6x6 mm/deg, paper method}; ``F`` {series: [6] measured diagonal};
    ``F_measured`` {series: 6x6 measured wrench columns}; ``repeat_sd`` {series: 6x6 mm/deg};
    ``n_repeats``; ``validation``; ``warnings``; ``segments`` (the segment table; its times and
    every time a warning names are s from the session start); lsq: ``K_knee_se``, ``K_knee_cov``
    (21x21, upper-triangle order), ``K_knee_ci95_halfwidth`` (t-based), ``lsq`` {se_dof, t975,
    residual_sd_mm_deg, constrained, comparison (with the paper's method's ``paper_warnings``)};
    ``provenance``; ``jcs`` (:func:`reduction.jcs_series.identification_jcs`: T_eq and each
    load's response in JCS).
    """
    m = result.measurement
    out: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "K_knee_rad": result.K_knee.tolist(),
        "acl": result.acl,
        "cartilage": result.cartilage,
        "method": result.options.method,
        "K_joint_acl_cut": result.K_joint_acl_cut.tolist(),
        "K_knee": result.K_knee.tolist(),
        "K_joint_intact_measured": None if result.K_joint_intact_measured is None
        else result.K_joint_intact_measured.tolist(),
        "K_joint_intact_predicted": result.K_joint_intact_predicted.tolist(),
        "K_layer": result.K_layer.tolist(),
        "K_acl": result.K_acl.tolist(),
        "U": {},
        "U_adjusted": {},
        "F": {},
        "F_measured": {},
        "repeat_sd": {},
        "n_repeats": {},
        "T_eq": {},
    }
    for name, s in m.series.items():
        out["U"][name] = to_report_units(s.U).tolist()
        out["F"][name] = s.F_diag.tolist()
        out["F_measured"][name] = s.F_full.tolist()
        out["repeat_sd"][name] = to_report_units(s.U_sd).tolist()
        out["n_repeats"][name] = s.n_repeats.tolist()
        out["T_eq"][name] = s.T_eq.tolist()
    from reduction.jcs_series import identification_jcs  # the same motion in Grood-Suntay JCS

    out["jcs"] = identification_jcs(m.series, side=str((m.session or {}).get("knee_side") or "right"))
    if result.paper_acl_cut is not None:
        out["U_adjusted"]["acl_cut"] = to_report_units(result.paper_acl_cut.U_adjusted).tolist()
        out["paper_steps"] = {
            "zeroed": [list(z) for z in result.paper_acl_cut.zeroed],
            "assumed_diagonal": result.paper_acl_cut.assumed,
        }
    v = result.validation
    out["validation"] = (
        {"significant_differences": None, "components": [], "skipped": True}
        if v is None
        else {
            "significant_differences": v.significant_differences,
            "components": [list(c) for c in v.components],
            "U_measured": to_report_units(v.U_measured).tolist(),
            "U_predicted": to_report_units(v.U_predicted).tolist(),
            "tolerance": {"mm": 1.0, "deg": 1.0},
        }
    )
    if result.lsq_acl_cut is not None:
        fit = result.lsq_acl_cut
        out["K_knee_se"] = fit.K_se.tolist()
        # K_knee = K_joint(acl_cut) - K_layer (K_layer known): the same covariance
        out["K_knee_cov"] = fit.K_cov.tolist()
        out["K_knee_cov_order"] = "upper triangle of K, row-major: (0,0), (0,1), .., (0,5), (1,1), .., (5,5)"
        out["K_knee_ci95_halfwidth"] = fit.K_ci95_halfwidth.tolist()
        out["lsq"] = {
            "se_dof": fit.dof,
            "t975": fit.t975,
            "n_observations": fit.n_obs,
            "residual_sd_mm_deg": (fit.residual_sd * np.array([1, 1, 1, DEG_PER_RAD, DEG_PER_RAD, DEG_PER_RAD])).tolist(),
            "constrained_positive_definite": fit.constrained,
            "comparison_with_paper": result.comparison,
        }
    out["warnings"] = list(result.warnings)
    out["segmentation"] = m.segmentation
    out["segments"] = m.segment_table()
    from kneerig.version import __version__

    out["provenance"] = {
        "input_file": result.input_path,
        "input_sha256": result.input_sha256,
        "method": result.options.method,
        "parameters": result.options.to_dict(),
        "calibration_source": m.calibration_source,
        "geometry_source": result.geometry_source,
        "software": "kneerig",
        "software_version": __version__,
        "recording_session": {k: m.session.get(k) for k in ("format", "specimen_id", "knee_side", "date",
                                                            "software_version")} if m.session else None,
        "recording_truncated": m.truncated,
        "recording_status": m.report.status,  # complete, cut_off, damaged (as info and check say)
        "units": "N, mm, rad (U, repeat_sd in mm and deg by row)",
        "dof": list(DOF_NAMES),
    }
    return _nan_to_none(out)


__all__ = [
    "RESULT_FORMAT",
    "METHODS",
    "IdentifyOptions",
    "Identification",
    "identify_recording",
    "load_geometry_file",
    "resolve_geometry",
    "result_to_dict",
    "sha256_file",
]
