"""``kneerig model ...`` (knee_model/cli.py): its help and tables; every user mistake ends in one
line on stderr and exit code 2."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from kneerig.testing import run, start
from tests.helpers import refused


def _knee_file(tmp_path, reference, **changes):
    data = {k: reference[k] for k in ("K_knee_rad", "acl", "cartilage")}
    data.update(changes)
    path = tmp_path / "knee.json"
    path.write_text(json.dumps(data))
    return str(path)


def _assert_one_line_error(argv, *, fragment: str):
    captured = run(*argv)
    assert captured.returncode == 2, captured
    lines = captured.stderr.strip().splitlines()
    assert len(lines) == 1, captured.stderr
    assert "Traceback" not in captured.stderr
    assert fragment.lower() in lines[0].lower(), lines[0]


def _singular(reference):
    K = np.array(reference["K_knee_rad"])
    K[2, :] = 0
    K[:, 2] = 0
    return K.tolist()


def _asymmetric(reference):
    K = np.array(reference["K_knee_rad"])
    K[0, 3] += 50.0
    return K.tolist()


@pytest.mark.parametrize("command", [["model", "cases"], ["model", "predict", "--fx", "10"],
                                     ["model", "sweep", "slack_mm", "0", "1", "5"]])
@pytest.mark.parametrize("kind,fragment", [
    ("singular", "not positive definite"),
    ("asymmetric", "not symmetric"),
    ("nan", "not a finite number"),
    ("missing", "missing key 'K_knee_rad'"),
    ("missing_nested", "missing key 'acl.tibia_attachment_mm'"),
    ("negative", "non-negative"),
    ("shape", "must be 6x6"),
    ("notjson", "not valid JSON"),
    ("absent", "does not exist"),
])
def test_bad_stiffness_files(tmp_path, reference, command, kind, fragment):
    if kind == "singular":
        path = _knee_file(tmp_path, reference, K_knee_rad=_singular(reference))
    elif kind == "asymmetric":
        path = _knee_file(tmp_path, reference, K_knee_rad=_asymmetric(reference))
    elif kind == "nan":
        path = tmp_path / "knee.json"
        text = json.dumps({k: reference[k] for k in ("K_knee_rad", "acl", "cartilage")})
        path.write_text(text.replace("23.6119", "NaN", 1))
        path = str(path)
    elif kind == "missing":
        path = tmp_path / "knee.json"
        path.write_text(json.dumps({"acl": reference["acl"], "cartilage": reference["cartilage"]}))
        path = str(path)
    elif kind == "missing_nested":
        acl = dict(reference["acl"])
        del acl["tibia_attachment_mm"]
        path = _knee_file(tmp_path, reference, acl=acl)
    elif kind == "negative":
        path = _knee_file(tmp_path, reference, acl={**reference["acl"], "stiffness_N_per_mm": -5})
    elif kind == "shape":
        path = _knee_file(tmp_path, reference, K_knee_rad=[[1, 0], [0, 1]])
    elif kind == "notjson":
        path = tmp_path / "knee.json"
        path.write_text("{ this is not json")
        path = str(path)
    else:
        path = str(tmp_path / "nowhere.json")
    _assert_one_line_error([*command, "--stiffness", path], fragment=fragment)


@pytest.mark.parametrize("argv,fragment", [
    (["model", "predict", "--fx", "abc"], "not a number"),
    (["model", "predict", "--fx", "inf"], "not a finite number"),
    (["model", "predict", "--acl-stiffness", "-3"], "out of range: allowed >= 0 N/mm"),
    (["model", "predict", "--cartilage-stiffness", "-1"], "out of range: allowed >= 0 N/mm"),
    (["model", "predict", "--fx", "55", "--graft-slack-mm", "1", "--graft-engage-N", "3"],
     "not allowed with"),
    (["model", "predict", "--mz", "1000", "--graft-engage-N", "3"], "needs an applied force"),
    (["model", "predict", "--fx", "10", "--graft-engage-N", "30"], "exceeds the applied force"),
    (["model", "predict", "--fx", "-55", "--graft-engage-N", "20"], "never engages"),
    (["model", "predict", "--acl-stiffness", "0", "--graft-slack-mm", "1"], "needs a graft"),
    (["model", "predict", "--at", "1", "2"], "expected 3 arguments"),
    (["model", "predict", "--bogus"], "unrecognized arguments"),
    (["model", "sweep", "bogus", "0", "1", "3"], "unknown sweep parameter"),
    (["model", "sweep", "slack_mm", "0", "1", "0"], "out of range: allowed 1 to 1000000"),
    (["model", "sweep", "slack_mm", "-1", "1", "3"], "slack_mm START -1: allowed 0 to 1000"),
    (["model", "sweep", "acl_stiffness", "-10", "1", "3"], "acl_stiffness START -10: allowed 0 to"),
    (["model", "sweep", "slack_mm", "0", "1", "3", "--csv", "/nonexistent/dir/x.csv"],
     "does not exist"),
    (["model"], "required"),
])
def test_bad_options(argv, fragment):
    _assert_one_line_error(argv, fragment=fragment)


def test_bad_input_through_the_console_script(tmp_path, reference):
    path = _knee_file(tmp_path, reference, K_knee_rad=_singular(reference))
    out = start("model", "cases", "--stiffness", path).result()
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert out.stdout == ""


def test_sweep_csv_written(tmp_path):
    path = tmp_path / "sweep.csv"
    assert run("model", "sweep", "acl-stiffness", "0", "800", "5", "--csv", str(path)).returncode == 0
    import pandas as pd

    table = pd.read_csv(path)
    assert list(table["acl_stiffness"]) == [0.0, 200.0, 400.0, 600.0, 800.0]
    assert table["graft_force_N"].iloc[0] == 0.0


def _help(argv: list[str]) -> str:
    code, out, _err = run(*argv, "--help")
    assert code == 0
    return out


def test_sweep_positionals_have_help():
    from knee_model.cli import MAX_SWEEP_POINTS
    from knee_model.sweep_parameters import SWEEP_LIMITS, SWEEP_PARAMETERS

    text = " ".join(_help(["model", "sweep"]).split())
    positional = text.split("positional arguments:")[1].split("options:")[0]
    for name in ("PARAM", "START", "STOP", "N"):
        assert re.search(rf"\b{name} \S", positional), name  # a help text follows the name
    for key, what in SWEEP_PARAMETERS.items():
        lo, hi = SWEEP_LIMITS[key]
        assert f"{key}: {what}, {lo:g} to {hi:g}" in positional
    assert f"1 to {MAX_SWEEP_POINTS}" in positional and "number of values" in positional


def test_sweep_table_names_its_load_and_knee_and_has_no_negative_zero(tmp_path, reference):
    from kneerig.knee import PAPER_SOURCE

    code, out, _err = run("model", "sweep", "acl_stiffness", "0", "100", "3")
    assert code == 0
    header = out.splitlines()[0]
    assert "fx = 55 N, fy = 0 N, fz = 0 N, mx = 0 N mm, my = 0 N mm, mz = 0 N mm" in header
    assert header.endswith(f"knee: {PAPER_SOURCE}")
    assert not re.search(r"-0\.0+(?!\d*[1-9])", out), out
    knee = tmp_path / "knee.json"
    knee.write_text(json.dumps({k: reference[k] for k in ("K_knee_rad", "acl", "cartilage")}))
    code, out, _err = run("model", "sweep", "slack_mm", "0", "1", "2", "--stiffness", knee,
                          "--fy", "-2.5e1")
    assert code == 0
    header = out.splitlines()[0]
    assert "fx = 0 N, fy = -25 N" in header and str(knee) in header


def test_stiffness_options_state_their_defaults(reference):
    for sub in ("predict", "sweep"):
        text = " ".join(_help(["model", sub]).split())
        for option, key in (("--acl-stiffness", "acl"), ("--cartilage-stiffness", "cartilage")):
            own = text.split(f"{option} N_per_mm ", 1)[1].split(" --", 1)[0]
            assert "default: the knee's own" in own
            assert f"the paper's knee: {reference[key]['stiffness_N_per_mm']:g} N/mm" in own, own


# ---------------------------------------------------------------------------- model
@pytest.mark.parametrize("argv,fragments", [
    (["model", "predict", "--fx", "1e300"], ["load too large for a linear model"]),
    (["model", "predict", "--fx", "1e308", "--fy", "1e308"], ["load too large for a linear model"]),
    (["model", "predict", "--mx", "1e308"], ["load too large for a linear model"]),
    (["model", "predict", "--fy", "1e10", "--at", "1e300", "0", "0"],
     ["load too large for a linear model"]),
    (["model", "predict", "--fx", "1e308", "--graft-engage-N", "1"],
     ["load too large for a linear model"]),
    (["model", "predict", "--cartilage-stiffness", "1e308"], ["--cartilage-stiffness", "<= 1e+09"]),
    (["model", "predict", "--graft-slack-mm", "1e308"], ["--graft-slack-mm", "<= 1000 mm"]),
    (["model", "sweep", "acl_stiffness", "0", "800", "10000000"], ["N", "allowed 1 to 1000000"]),
    (["model", "sweep", "acl_stiffness", "0", "800", "9" * 30], ["N", "allowed 1 to 1000000"]),
    (["model", "sweep", "slack_mm", "0", "1e308", "3"], ["slack_mm STOP", "allowed 0 to 1000"]),
    (["model", "sweep", "tibia_x_mm", "--", "-1e308", "1e308", "3"], ["tibia_x_mm START"]),
    (["model", "sweep", "cartilage_stiffness", "0", "1e308", "3"], ["allowed 0 to 1e+09"]),
    (["model", "sweep", "acl_stiffness", "0", "800", "3", "--fx", "1e300"],
     ["load too large for a linear model"]),
])
def test_model_overflow_and_bounds_one_line(recwarn, argv, fragments):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy RuntimeWarning would fail here
        refused(argv, *fragments)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_overflow_is_not_called_singular():
    """Independent check: the same K solves a unit load finitely, so 1e308 overflow is the load."""
    import numpy as np

    from kneerig.errors import BadInputError
    from knee_model.knee import load_knee
    from knee_model.predict import predict

    knee = load_knee(None)
    assert np.all(np.isfinite(np.linalg.solve(knee.K_without_graft(), np.ones(6))))
    with np.errstate(all="raise"), pytest.raises(BadInputError, match="load too large") as info:
        predict(knee, np.full(6, 1e308))
    assert "singular" not in str(info.value)


def test_sweep_memory_rule(monkeypatch, tmp_path):
    from kneerig import argtypes

    monkeypatch.setattr(argtypes, "available_memory_bytes", lambda default=0: 4_000_000)
    csv = tmp_path / "s.csv"
    refused(["model", "sweep", "acl_stiffness", "0", "800", "1000", "--csv", str(csv)],
             "sweep of 1000 values", "memory", "at most 250 values")
    assert not csv.exists()


def test_sweep_csv_against_free_disk(monkeypatch, tmp_path):
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**6, 10**6 - 1000, 1000))
    csv = tmp_path / "s.csv"
    refused(["model", "sweep", "acl_stiffness", "0", "800", "100", "--csv", str(csv)],
             "--csv", "100 values would take about", "free disk space")
    assert not csv.exists()
