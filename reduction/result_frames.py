"""The matrices of an identification's result document as labelled DataFrames.

Every matrix of ``kneerig identify --json`` (:func:`reduction.identify.result_to_dict`), with its
values exactly as the document holds them, rows and columns named with units:

* stiffness-like ``(6, 6)`` blocks (``K_knee``, ``K_joint_acl_cut``, ``K_joint_intact_measured``,
  ``K_joint_intact_predicted``, ``K_layer``, ``K_acl``; lsq: ``K_knee_se``,
  ``K_knee_ci95_halfwidth``): rows the wrench ``fx_N .. mz_Nmm``, columns the motion in the
  model's units ``ux_mm .. thz_rad``; entry (i, j) in (row unit) / (column unit);
* ``K_knee_cov`` ``(21, 21)``: rows and columns the upper-triangle entries of K_knee, named
  ``fx_N/ux_mm`` .. (``K_knee_cov_order``);
* per series (``U``, ``U_adjusted``, ``repeat_sd``: rows ``ux_mm .. thz_deg``; ``F_measured``:
  rows ``fx_N .. mz_Nmm``), columns the applied loads ``fx .. mz``; named ``U_acl_cut`` etc.;
* the validation's ``U_measured`` and ``U_predicted`` (intact), named ``validation_U_measured``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kneerig.conventions import DOF_NAMES, DOF_REPORT_NAMES, WRENCH_NAMES, WRENCH_REPORT_NAMES
from kneerig.errors import BadInputError

DOF_MODEL_NAMES: tuple[str, ...] = tuple(f"{n}_{'mm' if k < 3 else 'rad'}" for k, n in enumerate(DOF_NAMES))
"""Motion in the model's units (the columns of a stiffness block)."""
STIFFNESS_KEYS = ("K_knee", "K_joint_acl_cut", "K_joint_intact_measured", "K_joint_intact_predicted",
                  "K_layer", "K_acl", "K_knee_se", "K_knee_ci95_halfwidth")
SERIES_KEYS = {"U": DOF_REPORT_NAMES, "U_adjusted": DOF_REPORT_NAMES, "repeat_sd": DOF_REPORT_NAMES,
               "F_measured": WRENCH_REPORT_NAMES}
VALIDATION_KEYS = ("U_measured", "U_predicted")
_TRIU = np.triu_indices(6)
COV_NAMES: tuple[str, ...] = tuple(f"{WRENCH_REPORT_NAMES[i]}/{DOF_MODEL_NAMES[j]}" for i, j in zip(*_TRIU))


def matrix_names(doc: dict[str, Any]) -> list[str]:
    """The names :func:`matrix_frame` takes for ``doc`` (only the matrices it holds)."""
    names = [k for k in STIFFNESS_KEYS if doc.get(k) is not None]
    if doc.get("K_knee_cov") is not None:
        names.append("K_knee_cov")
    for key in SERIES_KEYS:
        names += [f"{key}_{series}" for series in (doc.get(key) or {})]
    validation = doc.get("validation") or {}
    names += [f"validation_{k}" for k in VALIDATION_KEYS if validation.get(k) is not None]
    return names


def matrix_frame(doc: dict[str, Any], name: str) -> Any:
    """One matrix of ``doc`` as a DataFrame (see the module docstring); ``attrs["units"]`` says
    what an entry is in."""
    import pandas as pd

    if name not in matrix_names(doc):
        raise BadInputError(f"no matrix {name!r} in this result; it has {', '.join(matrix_names(doc))}")
    if name in STIFFNESS_KEYS:
        df = pd.DataFrame(np.array(doc[name], dtype=float), index=list(WRENCH_REPORT_NAMES),
                          columns=list(DOF_MODEL_NAMES))
        df.attrs["units"] = "row unit per column unit (N/mm, N/rad, N mm/mm, N mm/rad)"
    elif name == "K_knee_cov":
        df = pd.DataFrame(np.array(doc[name], dtype=float), index=list(COV_NAMES), columns=list(COV_NAMES))
        df.attrs["units"] = "product of the two entries' units"
    elif name.startswith("validation_"):
        df = pd.DataFrame(np.array(doc["validation"][name[len("validation_"):]], dtype=float),
                          index=list(DOF_REPORT_NAMES), columns=list(WRENCH_NAMES))
        df.attrs["units"] = "row unit (mm, deg) under the column's load"
    else:
        key, series = next((k, name[len(k) + 1:]) for k in sorted(SERIES_KEYS, key=len, reverse=True)
                           if name.startswith(k + "_") and name[len(k) + 1:] in (doc.get(k) or {}))
        df = pd.DataFrame(np.array(doc[key][series], dtype=float), index=list(SERIES_KEYS[key]),
                          columns=list(WRENCH_NAMES))
        df.attrs["units"] = "row unit under the column's load"
    df.attrs["name"] = name
    return df


def series_U(measurement: Any) -> dict[str, Any]:
    """``{series: U}`` of a :class:`reduction.measure.Measurement`: measured repeat means, rows
    ``ux_mm .. thz_deg``, columns the loads ``fx .. mz`` (as the paper prints U)."""
    import pandas as pd

    from reduction.stiffness import to_report_units

    return {name: pd.DataFrame(to_report_units(s.U), index=list(DOF_REPORT_NAMES), columns=list(WRENCH_NAMES))
            for name, s in measurement.series.items()}


def series_F(measurement: Any) -> dict[str, Any]:
    """``{series: measured diagonal loads}`` (index ``fx_N .. mz_Nmm``)."""
    import pandas as pd

    return {name: pd.Series(s.F_diag, index=list(WRENCH_REPORT_NAMES), name=name)
            for name, s in measurement.series.items()}


def segment_frame(measurement: Any) -> Any:
    """One row per series/load/repeat of a :class:`reduction.measure.Measurement`: where it was
    read and what was measured.

    Columns: ``series, load, repeat`` (from 1), ``source, usable, creeping, t_applied_s,
    t_removed_s, baseline_start_s, baseline_stop_s, window_start_s, window_stop_s`` (s from the
    session start; windows half-open), the increments ``ux_mm .. thz_deg``, ``fx_N .. mz_Nmm``
    and ``note``. Unusable repeats have NaN increments and say why in ``note``.
    """
    import pandas as pd

    rows = []
    for r in measurement.segment_table():  # times: s from the session start
        row = {k: r[k] for k in ("series", "load", "repeat", "source", "usable", "creeping")}
        row["repeat"] = r["repeat"] + 1
        row["t_applied_s"] = r["t_applied_s"]
        row["t_removed_s"] = np.nan if r["t_removed_s"] is None else r["t_removed_s"]
        row["baseline_start_s"], row["baseline_stop_s"] = r["baseline_s"]
        row["window_start_s"], row["window_stop_s"] = r["window_s"]
        row.update(zip(DOF_REPORT_NAMES, r.get("dq_mm_deg") or [np.nan] * 6))
        row.update(zip(WRENCH_REPORT_NAMES, r.get("df_N_Nmm") or [np.nan] * 6))
        row["note"] = r["note"]
        rows.append(row)
    return pd.DataFrame(rows)


__all__ = ["series_U", "series_F", "segment_frame", "matrix_names", "matrix_frame", "DOF_MODEL_NAMES", "COV_NAMES", "STIFFNESS_KEYS"]
