"""The ISL calibration file (``kneerig.isl_calibration.v1``) and the fixture file
(``kneerig.isl_fixture.v1``); documented in ``recordings/CALIBRATION.md``.

Read by ``identify/replay --calibration`` (through :mod:`reduction.calibration`), by
``simulate --calibration`` (which writes it into the recording's ``calibration`` record, as a
lab does) and written by ``kneerig calibrate``. It lives in the acquisition stage because the
simulator reads it; the fit that writes it is :mod:`reduction.isl_calibration`.

A file is for ONE physical linkage: ``linkage = {"serial", "drawing_sha256"}``; a recording
made with another linkage (another serial or another drawing), or one that names no linkage,
refuses it (:func:`check_linkage`, :class:`~kneerig.errors.LinkageMismatchError`).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from acquisition.isl import ISLCalibration
from kneerig.errors import BadInputError, CalibrationError, LinkageMismatchError

ISL_CALIBRATION_FORMAT = "kneerig.isl_calibration.v1"
FIXTURE_FORMAT = "kneerig.isl_fixture.v1"
_FORMAT_PREFIX = "kneerig.isl_calibration."
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True, eq=False)
class ISLCalibrationFile:
    """A loaded, validated ISL calibration file."""

    linkage: dict[str, str]
    isl: ISLCalibration
    doc: dict[str, Any]
    source: str
    sha256: str

    @property
    def serial(self) -> str:
        return self.linkage["serial"]


def _check_linkage_doc(linkage: Any, where: str) -> dict[str, str]:
    if not isinstance(linkage, dict):
        raise CalibrationError(f"{where} lacks its 'linkage' object (serial, drawing_sha256)")
    serial, sha = linkage.get("serial"), linkage.get("drawing_sha256")
    if not isinstance(serial, str) or not serial.strip() or len(serial) > 200:
        raise CalibrationError(f"{where}: linkage.serial must be a non-empty string, got {serial!r}")
    if not isinstance(sha, str) or not _HEX64.match(sha):
        raise CalibrationError(f"{where}: linkage.drawing_sha256 must be 64 lowercase hex digits")
    return {"serial": serial, "drawing_sha256": sha}


def isl_calibration_from_doc(doc: Any, *, source: str, sha256: str = "") -> ISLCalibrationFile:
    """Validate an ISL calibration document; :class:`CalibrationError` (one line) if it is bad."""
    if not isinstance(doc, dict):
        raise CalibrationError(f"{source} is not a JSON object")
    fmt = doc.get("format")
    if fmt != ISL_CALIBRATION_FORMAT:
        if isinstance(fmt, str) and fmt.startswith(_FORMAT_PREFIX):
            raise CalibrationError(f"{source} has format {fmt!r}; this kneerig reads "
                                   f"{ISL_CALIBRATION_FORMAT!r} (a newer kneerig wrote it?)")
        raise CalibrationError(f"{source} is not an ISL calibration file (format {fmt!r}, "
                               f"expected {ISL_CALIBRATION_FORMAT!r})")
    linkage = _check_linkage_doc(doc.get("linkage"), source)
    try:
        isl = ISLCalibration.from_calibration(doc.get("isl"))
    except BadInputError as error:
        raise CalibrationError(f"{source}: {error}") from None
    fit = doc.get("fit")
    if fit is not None and not isinstance(fit, dict):
        raise CalibrationError(f"{source}: 'fit' must be a JSON object")
    return ISLCalibrationFile(linkage=linkage, isl=isl, doc=doc, source=source, sha256=sha256)


def load_isl_calibration_file(path: str | os.PathLike[str], *, what: str = "--calibration"
                              ) -> ISLCalibrationFile:
    """Read and validate an ISL calibration file (one-line errors naming ``what`` and the path)."""
    from kneerig.jsonio import load_json_file

    doc = load_json_file(path, what=what)
    with open(path, "rb") as fh:
        sha = hashlib.sha256(fh.read()).hexdigest()
    return isl_calibration_from_doc(doc, source=f"{what} {os.fspath(path)!r}", sha256=sha)


def is_isl_calibration_doc(doc: Any) -> bool:
    """Whether a JSON document claims to be an ISL calibration file (any version)."""
    return isinstance(doc, dict) and isinstance(doc.get("format"), str) \
        and doc["format"].startswith(_FORMAT_PREFIX)


def recording_linkage(calibration_doc: Any) -> dict[str, str] | None:
    """The linkage a recording's ``calibration`` record names (``isl.linkage``), or None."""
    if isinstance(calibration_doc, dict) and isinstance(calibration_doc.get("isl"), dict):
        linkage = calibration_doc["isl"].get("linkage")
        if isinstance(linkage, dict):
            return linkage
    return None


def check_linkage(cal: ISLCalibrationFile, linkage: dict[str, str] | None, *, where: str) -> None:
    """Refuse ``cal`` for a recording (``where``) of another linkage, or one naming none."""
    mine = f"{cal.source} is for linkage {cal.serial}"
    if linkage is None:
        raise LinkageMismatchError(
            f"{mine}, but {where} names no linkage (the nominal instrument, or recorded before "
            "ISL calibration): the calibration cannot be checked against it and is not applied")
    if linkage.get("serial") != cal.serial:
        raise LinkageMismatchError(f"{mine}, but {where} was made with linkage "
                                   f"{linkage.get('serial')}: calibrate that linkage")
    if linkage.get("drawing_sha256") != cal.linkage["drawing_sha256"]:
        raise LinkageMismatchError(
            f"{mine} built to drawing {cal.linkage['drawing_sha256'][:12]}, but {where}'s linkage "
            f"is built to drawing {str(linkage.get('drawing_sha256'))[:12]}: another linkage")


def calibration_isl_record(cal: ISLCalibrationFile) -> dict[str, Any]:
    """``calibration["isl"]`` of a recording made with ``cal`` (what the lab believes, with the
    linkage it is for and where it came from)."""
    fit = cal.doc.get("fit") if isinstance(cal.doc.get("fit"), dict) else {}
    created = cal.doc.get("created") if isinstance(cal.doc.get("created"), dict) else {}
    return {**cal.isl.to_calibration(), "linkage": dict(cal.linkage),
            "calibrated": {"file_sha256": cal.sha256, "format": ISL_CALIBRATION_FORMAT,
                           "session_sha256": created.get("session_sha256"),
                           "held_out_rms_mm": (fit.get("pose_error", {}).get("held_out", {})
                                               .get("calibrated", {}).get("rms_mm"))}}


# --------------------------------------------------------------------------------------------
# the fixture file
# --------------------------------------------------------------------------------------------
def fixture_from_doc(doc: Any, *, source: str) -> tuple[str, np.ndarray]:
    """``(name, poses (n, 4, 4) mm)`` of a fixture document; :class:`CalibrationError` if bad."""
    if not isinstance(doc, dict) or doc.get("format") != FIXTURE_FORMAT:
        raise CalibrationError(f"{source} is not a fixture file (format must be {FIXTURE_FORMAT!r})")
    name = doc.get("name", "")
    poses = doc.get("poses")
    if not isinstance(name, str) or not isinstance(poses, list) or not poses:
        raise CalibrationError(f"{source}: needs 'name' (text) and 'poses' (a list of 4x4 matrices)")
    try:
        T = np.asarray(poses, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{source}: 'poses' must be 4x4 matrices of numbers") from None
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{source}: 'poses' must be finite 4x4 matrices, got shape {T.shape}")
    R = T[:, :3, :3]
    bad = ~np.all(np.isclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9), axis=(1, 2)) \
        | (np.linalg.det(R) < 0) | ~np.all(np.isclose(T[:, 3], [0, 0, 0, 1]), axis=1)
    if bad.any():
        raise CalibrationError(f"{source}: pose {int(np.flatnonzero(bad)[0])} is not a rigid transform")
    return name, T


def load_fixture_file(path: str | os.PathLike[str]) -> tuple[str, np.ndarray]:
    from kneerig.jsonio import load_json_file

    return fixture_from_doc(load_json_file(path, what="--fixture"),
                            source=f"--fixture {os.fspath(path)!r}")


def dumps(doc: dict[str, Any]) -> str:
    """The file's text (indented JSON, one trailing newline)."""
    return json.dumps(doc, indent=1) + "\n"


__all__ = ["ISL_CALIBRATION_FORMAT", "FIXTURE_FORMAT", "ISLCalibrationFile", "isl_calibration_from_doc",
           "load_isl_calibration_file", "is_isl_calibration_doc", "recording_linkage", "check_linkage",
           "calibration_isl_record", "fixture_from_doc", "load_fixture_file", "dumps"]
