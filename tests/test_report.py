"""``kneerig report``: one self-contained HTML page whose numbers are the result's.

The page is parsed with the standard library's HTML parser; every number is compared with the
JSON result (or, for Table 1, with ``kneerig model cases --json``, another door) to the page's
five significant digits; the SHA-256 with ``hashlib`` of the recording."""

from __future__ import annotations

import hashlib
import json
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from kneerig.cli import main
from bench import simvitro_fixture as fx

REC = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"
RTOL = 1e-4  # five significant digits


class Page(HTMLParser):
    """Tags with their attributes; the text of every span class inside each ``data-key`` table."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.tables: dict[str, list[list[dict[str, str]]]] = {}
        self.text: list[str] = []
        self._table: str | None = None
        self._row: list[dict[str, str]] | None = None
        self._cell: dict[str, str] | None = None
        self._spans: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if tag == "table" and "data-key" in a:
            self._table = a["data-key"]
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag == "td" and self._row is not None:
            self._cell = {}
        elif tag == "span" and self._cell is not None:
            self._spans.append(a.get("class", ""))

    def handle_endtag(self, tag):
        if tag == "span" and self._spans:
            self._spans.pop()
        elif tag == "td" and self._cell is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr" and self._row is not None:
            if self._row:
                self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            key = self._spans[-1] if self._spans else "text"
            self._cell[key] = self._cell.get(key, "") + data


def parse(path) -> Page:
    page = Page()
    page.feed(Path(path).read_text(encoding="utf-8"))
    return page


def grid(page: Page, key: str, span: str = "v") -> np.ndarray:
    return np.array([[float(c[span]) for c in row] for row in page.tables[key]])


def close(shown, expected):
    np.testing.assert_allclose(shown, np.asarray(expected, dtype=float), rtol=RTOL,
                               atol=1e-9 + RTOL * 1e-3 * np.max(np.abs(expected)))


@pytest.fixture(scope="module")
def lsq_report(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    rec = d / "knee.mcap"
    shutil.copyfile(REC, rec)
    result = d / "knee.json"
    assert main(["identify", str(rec), "--method", "lsq", "--out", str(result)]) == 0
    out = d / "report.html"
    assert main(["report", str(result), "--out", str(out)]) == 0
    return rec, result, json.loads(result.read_text()), out, parse(out)


def test_self_contained(lsq_report):
    *_, out, page = lsq_report
    links = [v for _, a in page.tags for k, v in a.items() if k in ("src", "href") and v]
    assert not [v for v in links if "http" in v.lower()], links
    assert not [t for t, _ in page.tags if t in ("script", "link", "iframe", "img", "object")]
    assert sum(t == "svg" for t, _ in page.tags) >= 2 + 4 + 2  # holds, heat maps
    assert "http" not in "".join(v for _, a in page.tags if "style" in a for v in [a["style"]])


def test_numbers_are_the_results(lsq_report):
    _, _, doc, _, page = lsq_report
    K = np.array(doc["K_knee"])
    close(grid(page, "K_knee"), K)
    close(grid(page, "K_knee", "sev"), doc["K_knee_se"])
    half = np.array(doc["K_knee_ci95_halfwidth"])
    close(grid(page, "K_knee", "lo"), K - half)
    close(grid(page, "K_knee", "hi"), K + half)
    for key in ("K_joint_acl_cut", "K_joint_intact_predicted", "K_joint_intact_measured"):
        close(grid(page, key), doc[key])
    for series, U in doc["U"].items():
        close(grid(page, f"U.{series}"), U)
        close(grid(page, f"repeat_sd.{series}"), doc["repeat_sd"][series])
    close(grid(page, "F"), [doc["F"][s] for s in doc["F"]])
    close(grid(page, "validation.U_predicted"), doc["validation"]["U_predicted"])


def test_summary_names_method_and_the_recordings_sha256(lsq_report):
    rec, _, doc, _, page = lsq_report
    text = " ".join(page.text)
    assert hashlib.sha256(rec.read_bytes()).hexdigest() in text
    assert doc["provenance"]["input_sha256"] in text
    assert "lsq" in [c.get("text") for row in page.tables["summary"] for c in row]


def test_table1_predictions_and_spread(lsq_report, capsys):
    _, result, _, _, page = lsq_report
    capsys.readouterr()
    assert main(["model", "cases", "--stiffness", str(result), "--json"]) == 0
    cases = json.loads(capsys.readouterr().out)["cases"]
    rows = page.tables["table1"]
    assert len(rows) == 5
    names = ["ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg", "thz_deg", "graft_force_N"]
    for row, case in zip(rows, cases):
        expected = [case[n] for n in names] + case["contact_forces_N"]
        close(np.array([float(c["v"]) for c in row]), expected)
        # the spread: a covariance exists (lsq), so every cell has mean, SD and an interval
        sd = np.array([float(c["sd"]) for c in row])
        lo = np.array([float(c["lo"]) for c in row])
        hi = np.array([float(c["hi"]) for c in row])
        mean = np.array([float(c["mean"]) for c in row])
        assert np.all(sd >= 0) and np.all(lo <= mean + 1e-9) and np.all(mean <= hi + 1e-9)
    assert float(rows[0][0]["sd"]) > 0  # case 1's ux varies with K_knee


def test_paper_method_says_there_are_no_ses(tmp_path):
    out = tmp_path / "r.html"
    assert main(["report", str(REC), "--out", str(out)]) == 0
    page = parse(out)
    assert "sev" not in page.tables["K_knee"][0][0]
    text = " ".join(page.text)
    assert "estimates no standard errors" in text and "no spread" in text
    assert hashlib.sha256(REC.read_bytes()).hexdigest() in text
    assert sum(t == "svg" for t, _ in page.tags) >= 8


def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    out = tmp_path / "r.html"
    assert main(["report", str(bad), "--out", str(out)]) == 2
    assert main(["report", str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("kneerig: error:") for line in err), err
    assert "not an identification result" in err[0]
    assert not out.exists()


def test_input_as_output_is_refused(lsq_report, capsys):
    _, result, *_ = lsq_report
    before = result.read_bytes()
    capsys.readouterr()
    assert main(["report", str(result), "--out", str(result), "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "input" in err[0], err
    assert result.read_bytes() == before


def test_laxity_report_of_an_imported_recording(tmp_path):
    from reduction.laxity_recording import laxity_recording

    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path / "trials", f"{k:03d}_{prot}_{int(flex)}", knee, flex, prot,
                              hold_s=0.8, ramp_s=0.2)[0]
               for k, (flex, prot) in enumerate(((30.0, "AP"), (30.0, "IE"), (30.0, "VV")))]
    rec = tmp_path / "imp.mcap"
    assert main(["import", "simvitro", *map(str, folders), "--out", str(rec)]) == 0
    out = tmp_path / "lax.html"
    assert main(["report", str(rec), "--out", str(out)]) == 0
    page = parse(out)
    result = laxity_recording(rec)
    assert len(result.flexion) == 1
    fs = result.flexion[0]
    close(grid(page, "flexion.0.K"), fs.K)
    close(grid(page, "flexion.0.K", "sev"), fs.K_se)
    levels = page.tables["flexion.0.levels"]
    frame = result.levels_frame()
    assert len(levels) == len(frame)
    disp = [c for c in frame.columns if c.startswith("d_") and not c.endswith("_sd")]
    for row, (_, expected) in zip(levels, frame.iterrows()):
        assert row[0]["text"] == expected["dof"]
        close([float(row[1]["text"])], [expected["load"]])
        close([float(c["v"]) for c in row[3:3 + len(disp)]], expected[disp].to_numpy(dtype=float))
    assert sum(t == "svg" for t, _ in page.tags) == 1
    assert hashlib.sha256(rec.read_bytes()).hexdigest() in " ".join(page.text)


def test_result_without_its_recording_still_reports_and_says_why(lsq_report, tmp_path):
    _, result, doc, _, _ = lsq_report
    moved = dict(doc, provenance=dict(doc["provenance"], input_file=str(tmp_path / "gone.mcap")))
    path = tmp_path / "knee.json"
    path.write_text(json.dumps(moved))
    out = tmp_path / "r.html"
    assert main(["report", str(path), "--out", str(out)]) == 0
    page = parse(out)
    assert "is not at hand" in " ".join(page.text)
    close(grid(page, "K_knee"), doc["K_knee"])
    # another file under the recording's name: its SHA-256 differs, no holds are drawn from it
    (tmp_path / "gone.mcap").write_bytes(b"\x89MCAP0\r\nnot that recording")
    assert main(["report", str(path), "--out", str(out), "--force"]) == 0
    assert "SHA-256 differs" in " ".join(parse(out).text)
