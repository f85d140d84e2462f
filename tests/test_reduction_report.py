"""reduction.report (the text report of ``kneerig identify``): one number format per kind,
the validation line, what the lsq report shows -- checked against the JSON document it prints.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

REC = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"


@pytest.fixture(scope="module")
def reports():
    """The identify documents and text reports of the bundled recording (paper and lsq)."""
    from reduction.identify import IdentifyOptions, identify_recording, result_to_dict
    from reduction.report import format_report

    out = {}
    for method in ("paper", "lsq"):
        doc = result_to_dict(identify_recording(REC, options=IdentifyOptions(method=method)))
        out[method] = (doc, format_report(doc))
    return out


def _matrix_entries(report: str) -> list[str]:
    """Every entry of every 6x6 block: the lines starting with a row name."""
    rows = ("ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg", "thz_deg",
            "fx N", "fy N", "fz N", "mx N mm", "my N mm", "mz N mm")
    entries = []
    for line in report.splitlines():
        if line.startswith(rows) and len(line) == 10 + 66:
            entries += [line[10 + 11 * k: 10 + 11 * (k + 1)].strip() for k in range(6)]
    return entries


@pytest.mark.parametrize("method", ["paper", "lsq"])
def test_report_one_number_format_per_kind(reports, method):
    doc, report = reports[method]
    assert not re.search(r"\d,\d{3}", report), "thousands separators"
    assert "-0.000" not in report and not re.search(r"(?<![\d.])-0(\.0+)?(?![\d.])", report)
    # loads: every one with two decimals, equal to the JSON's value
    f_lines = [line for line in report.splitlines() if line.startswith("[F] diagonal")]
    assert len(f_lines) == 2
    for line, series in zip(f_lines, ("acl_cut", "intact")):
        values = re.findall(r"=(-?\d+\.\d+|-)", line)
        assert len(values) == 6 and all(re.fullmatch(r"-?\d+\.\d{2}", v) for v in values), line
        np.testing.assert_allclose([float(v) for v in values], doc["F"][series], atol=0.005)
    # matrices: >= 5 significant digits, <= 3 decimals, or an exact 0
    entries = _matrix_entries(report)
    assert len(entries) >= 36 * 8
    for text in entries:
        if text in ("0", "-"):
            continue
        whole, _, frac = text.lstrip("-").partition(".")
        assert len(frac) == max(0, min(3, 5 - len(whole.lstrip("0") or "0"))), text
    # what is printed is the JSON's number, rounded
    k = doc["K_joint_acl_cut"]
    printed = [float(x) for x in _matrix_entries(report.split("[K_joint] ACL cut")[1])[:36]]
    np.testing.assert_allclose(printed, np.ravel(k), rtol=1e-4, atol=5e-4)


def test_report_validation_line_names_components_or_nothing(reports):
    from reduction.report import format_report

    doc, report = reports["paper"]
    line = next(x for x in report.splitlines() if x.startswith("validation:"))
    assert doc["validation"]["significant_differences"] == 0
    assert line.endswith("differ by more than 1 mm or 1 deg") and "[]" not in report
    doc2 = json.loads(json.dumps(doc))
    doc2["validation"].update(significant_differences=2, components=[[0, 0], [5, 3]])
    line2 = next(x for x in format_report(doc2).splitlines() if x.startswith("validation:"))
    assert line2.endswith(": U[ux_mm, f1=fx], U[thz_deg, m4=mx]"), line2


def test_lsq_report_shows_only_what_lsq_used(reports):
    doc, report = reports["lsq"]
    paper_doc, paper_report = reports["paper"]
    assert any("assumed" in w for w in paper_doc["warnings"])  # the paper's method assumed u33
    assert not any("assumed" in w for w in doc["warnings"])
    head, sep, comparison = report.partition("for comparison: the paper's method")
    assert sep, "no comparison heading"
    assert "adjusted (eq 14" not in head and "assumed" not in head
    assert "adjusted (eq 14" in comparison and "assumed" in comparison
    assert doc["lsq"]["comparison_with_paper"]["paper_warnings"] == [
        w for w in paper_doc["warnings"] if w.startswith("acl_cut: U[")]
    assert "for comparison" not in paper_report and "adjusted (eq 14" in paper_report

