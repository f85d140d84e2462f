"""Human-readable identification report: matrices laid out as the paper prints them (eqs 15-21).

Works on the JSON document of :func:`reduction.identify.result_to_dict` (no numpy needed).
"""

from __future__ import annotations

from typing import Any

from kneerig.conventions import DOF_REPORT_NAMES, WRENCH_REPORT_NAMES

_LOADS = ("f1=fx", "f2=fy", "f3=fz", "m4=mx", "m5=my", "m6=mz")


def _fmt(x: Any, width: int = 11) -> str:
    if x is None:
        return "-".rjust(width)
    if x == 0:
        return "0".rjust(width)
    ax = abs(x)
    if ax >= 1e4:
        s = f"{x:,.0f}"
    elif ax >= 100:
        s = f"{x:.1f}"
    else:  # three decimals, as the paper prints U (the JSON keeps full precision)
        s = f"{round(x, 3) + 0.0:.3f}"
    return s.rjust(width)


def format_matrix(title: str, M: list[list[Any]] | None, row_names: tuple[str, ...], col_names: tuple[str, ...]) -> str:
    """A labelled 6x6 block."""
    if M is None:
        return f"{title}: (not available)"
    lines = [title, " " * 10 + "".join(c.rjust(11) for c in col_names)]
    for name, row in zip(row_names, M):
        lines.append(name.ljust(10) + "".join(_fmt(v) for v in row))
    return "\n".join(lines)


def format_report(doc: dict[str, Any]) -> str:
    """The text report of ``kneerig identify`` (without ``--json``)."""
    k_rows = ("fx N", "fy N", "fz N", "mx N mm", "my N mm", "mz N mm")
    k_cols = ("ux mm", "uy mm", "uz mm", "thx rad", "thy rad", "thz rad")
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
        out.append("[F] diagonal (N, N mm): " + "  ".join(f"{n}={'-' if v is None else format(v, '.4g')}"
                                                  for n, v in zip(WRENCH_REPORT_NAMES, doc["F"][series])))
        out.append(format_matrix("[U] measured (mm, deg), column j = response to load j",
                                 doc["U"][series], DOF_REPORT_NAMES, _LOADS))
        out.append(format_matrix("repeat SD of U (mm, deg)", doc["repeat_sd"][series], DOF_REPORT_NAMES, _LOADS))
        if series in doc.get("U_adjusted", {}):
            out.append(format_matrix("[U] adjusted (eq 14, after thresholding) (mm, deg)",
                                     doc["U_adjusted"][series], DOF_REPORT_NAMES, _LOADS))
    out.append("")
    out.append(format_matrix("[K_joint] ACL cut (eq 19) (N, mm, rad)", doc["K_joint_acl_cut"], k_rows, k_cols))
    out.append(format_matrix("[K_knee] = K_joint(ACL cut) - K_layer (N, mm, rad)", doc["K_knee"], k_rows, k_cols))
    if "K_knee_se" in doc:
        out.append(format_matrix("standard errors of K_knee (N, mm, rad)", doc["K_knee_se"], k_rows, k_cols))
        cmp = doc.get("lsq", {}).get("comparison_with_paper") or {}
        if cmp:
            out.append("lsq vs paper method, relative difference of the diagonal: "
                       + "  ".join(_fmt(x, 0) for x in cmp["relative_difference_diagonal"])
                       + f"; components beyond 2 SE: {cmp['components_beyond_2se']}")
    out.append(format_matrix("[K_joint] intact, predicted = K_knee + K_layer + K_ACL (eq 20) (N, mm, rad)",
                             doc["K_joint_intact_predicted"], k_rows, k_cols))
    out.append(format_matrix("[K_joint] intact, measured (N, mm, rad)", doc["K_joint_intact_measured"], k_rows, k_cols))
    v = doc["validation"]
    out.append("")
    if v.get("skipped"):
        out.append("validation: skipped (no complete intact series)")
    else:
        out.append(format_matrix("[U] intact predicted (eq 21) (mm, deg)", v["U_predicted"], DOF_REPORT_NAMES, _LOADS))
        out.append(f"validation: {v['significant_differences']} of 36 components of measured vs predicted U "
                   f"differ by more than 1 mm or 1 deg: {v['components']}")
    if doc["warnings"]:
        out.append("")
        out.append("warnings:")
        out.extend(f"  - {w}" for w in doc["warnings"])
    return "\n".join(out)


__all__ = ["format_matrix", "format_report"]
