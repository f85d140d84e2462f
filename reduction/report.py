"""Human-readable identification report: matrices laid out as the paper prints them (eqs 15-21).

Works on the JSON document of :func:`reduction.identify.result_to_dict` (no numpy needed).
"""

from __future__ import annotations

from typing import Any

from kneerig.conventions import DOF_REPORT_NAMES, WRENCH_REPORT_NAMES

_LOADS = ("f1=fx", "f2=fy", "f3=fz", "m4=mx", "m5=my", "m6=mz")
_K_ROWS = ("fx N", "fy N", "fz N", "mx N mm", "my N mm", "mz N mm")
_K_COLS = ("ux mm", "uy mm", "uz mm", "thx rad", "thy rad", "thz rad")


def _number(x: float, decimals: int) -> str:
    """``x`` with ``decimals`` decimals, never ``-0.000``."""
    return f"{round(x, decimals) + 0.0:.{decimals}f}"


def _fmt(x: Any, width: int = 11) -> str:
    """A matrix entry: one rule for every matrix (U, its SD, K, its SE).

    At least five significant digits and at most three decimals (``2.817``, ``23.440``,
    ``192.60``, ``5204.4``, ``337066``); no thousands separators; an exact zero (an entry the
    method set to zero) is ``0``; a missing one ``-``. The JSON keeps full precision.
    """
    if x is None:
        return "-".rjust(width)
    if x == 0:
        return "0".rjust(width)
    int_digits = len(str(int(abs(x)))) if abs(x) >= 1 else 1
    return _number(x, max(0, min(3, 5 - int_digits))).rjust(width)


def _fmt_load(x: Any) -> str:
    """A load (N or N mm): always two decimals."""
    return "-" if x is None else _number(x, 2)


def format_matrix(title: str, M: list[list[Any]] | None, row_names: tuple[str, ...], col_names: tuple[str, ...]) -> str:
    """A labelled 6x6 block."""
    if M is None:
        return f"{title}: (not available)"
    lines = [title, " " * 10 + "".join(c.rjust(11) for c in col_names)]
    for name, row in zip(row_names, M):
        lines.append(name.ljust(10) + "".join(_fmt(v) for v in row))
    return "\n".join(lines)


def _named(components: list[list[int]], rows: tuple[str, ...], cols: tuple[str, ...], matrix: str) -> str:
    """``[[2, 2], ...]`` as ``U[uz_mm, f3=fz], ...``; ``none`` when there are none."""
    return ", ".join(f"{matrix}[{rows[i]}, {cols[j]}]" for i, j in components) or "none"


def format_report(doc: dict[str, Any]) -> str:
    """The text report of ``kneerig identify`` (without ``--json``).

    Only what the chosen method used: the lsq report shows the paper's steps (thresholded,
    eq-14-adjusted U, assumed diagonals) under "for comparison: the paper's method".
    """
    k_rows, k_cols = _K_ROWS, _K_COLS
    lsq = doc["method"] == "lsq"
    out: list[str] = []
    prov = doc.get("provenance", {})
    out.append(f"kneerig identify: {prov.get('input_file')} (sha256 {str(prov.get('input_sha256'))[:16]}...)")
    out.append(f"method: {doc['method']}; segmentation: {doc.get('segmentation')}; "
               f"geometry: {prov.get('geometry_source')}; calibration: {prov.get('calibration_source')}")
    for series in ("acl_cut", "intact"):
        if series not in doc["U"]:
            continue
        label = "knee without the ACL" if series == "acl_cut" else "intact knee"
        out.append("")
        out.append(f"== {label} ({series}); repeats per load: {doc['n_repeats'][series]}")
        out.append("[F] diagonal (N, N mm): " + "  ".join(f"{n}={_fmt_load(v)}"
                                                  for n, v in zip(WRENCH_REPORT_NAMES, doc["F"][series])))
        out.append(format_matrix("[U] measured (mm, deg), column j = response to load j",
                                 doc["U"][series], DOF_REPORT_NAMES, _LOADS))
        out.append(format_matrix("repeat SD of U (mm, deg)", doc["repeat_sd"][series], DOF_REPORT_NAMES, _LOADS))
        if not lsq and series in doc.get("U_adjusted", {}):
            out.append(format_matrix("[U] adjusted (eq 14, after thresholding) (mm, deg)",
                                     doc["U_adjusted"][series], DOF_REPORT_NAMES, _LOADS))
    out.append("")
    out.append(format_matrix("[K_joint] ACL cut (eq 19) (N, mm, rad)", doc["K_joint_acl_cut"], k_rows, k_cols))
    out.append(format_matrix("[K_knee] = K_joint(ACL cut) - K_layer (N, mm, rad)", doc["K_knee"], k_rows, k_cols))
    if "K_knee_se" in doc:
        out.append(format_matrix("standard errors of K_knee (N, mm, rad)", doc["K_knee_se"], k_rows, k_cols))
    out.append(format_matrix("[K_joint] intact, predicted = K_knee + K_layer + K_ACL (eq 20) (N, mm, rad)",
                             doc["K_joint_intact_predicted"], k_rows, k_cols))
    out.append(format_matrix("[K_joint] intact, measured (N, mm, rad)", doc["K_joint_intact_measured"], k_rows, k_cols))
    v = doc["validation"]
    out.append("")
    if v.get("skipped"):
        out.append("validation: skipped (no complete intact series)")
    else:
        out.append(format_matrix("[U] intact predicted (eq 21) (mm, deg)", v["U_predicted"], DOF_REPORT_NAMES, _LOADS))
        n = v["significant_differences"]
        line = f"validation: {n} of 36 components of measured vs predicted U differ by more than 1 mm or 1 deg"
        if n:
            line += ": " + _named(v["components"], DOF_REPORT_NAMES, _LOADS, "U")
        out.append(line)
    if doc["warnings"]:
        out.append("")
        out.append("warnings:")
        out.extend(f"  - {w}" for w in doc["warnings"])
    cmp = doc.get("lsq", {}).get("comparison_with_paper") or {} if lsq else {}
    if cmp:
        out.append("")
        out.append("== for comparison: the paper's method (thresholds, eq 14, assumed diagonals; not used by lsq)")
        if "acl_cut" in doc.get("U_adjusted", {}):
            out.append(format_matrix("[U] adjusted (eq 14, after thresholding) (mm, deg)",
                                     doc["U_adjusted"]["acl_cut"], DOF_REPORT_NAMES, _LOADS))
        if cmp.get("K_joint_acl_cut_paper") is not None:
            out.append(format_matrix("[K_joint] ACL cut, paper's method (eq 19) (N, mm, rad)",
                                     cmp["K_joint_acl_cut_paper"], k_rows, k_cols))
        rel = cmp.get("relative_difference_diagonal") or []
        out.append("lsq vs paper's method, diagonal of K_joint (ACL cut): "
                   + "  ".join("-" if x is None else f"{_number(100 * x, 1)}%" for x in rel)
                   + "; components beyond 2 SE: "
                   + _named(cmp.get("components_beyond_2se", []), tuple(r.split()[0] for r in k_rows),
                            tuple(c.split()[0] for c in k_cols), "K"))
        for w in cmp.get("paper_warnings", []):
            out.append(f"  paper's method: {w}")
    return "\n".join(out)


__all__ = ["format_matrix", "format_report"]
