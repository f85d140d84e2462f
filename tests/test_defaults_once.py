"""One definition of each default, each degree conversion, the session start and the load names.

The source scans (``ast``) fail when a second definition appears in production code; the
``--help`` checks read each option's default from its dataclass field and from today's values.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import SOURCE_PACKAGES as PACKAGES

REPO = Path(__file__).resolve().parents[1]
CONVENTIONS = "kneerig/conventions.py"


@functools.cache
def _sources() -> tuple[tuple[str, ast.AST], ...]:
    """Every production source file, parsed (once, when a test first needs it: not while the
    test files are collected, which every worker does)."""
    out = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            rel = path.relative_to(REPO).as_posix()
            out.append((rel, ast.parse(path.read_text(encoding="utf-8"), filename=rel)))
    return tuple(out)


@pytest.fixture(scope="module", autouse=True)
def _forget_the_sources():
    """The parsed sources (some 2 x 10^5 syntax-tree nodes) go with this module, so that every
    later garbage collection of the worker need not walk them."""
    yield
    _sources.cache_clear()


# option name -> today's default (the values the command lines have always had; replay's
# exaggeration 10, not 20: at 20 4% of the bundled recording's drawn poses were out of reach)
DEFAULTS = {
    "window_s": (20.0, 30.0), "read_window_s": (20.0, 30.0), "baseline_s": 5.0,
    "threshold_mm": 0.5, "threshold_deg": 0.5, "assume_diagonal_mm": 0.5, "assume_diagonal_deg": 0.5,
    "creep_mm_per_s": 0.01, "creep_deg_per_s": 0.01,
    "exaggerate": 10.0, "series_rate_hz": 100.0, "scene_rate_hz": 10.0,
    "settle_s": 30.0, "hold_s": 30.0, "recovery_s": 10.0, "rate_hz": 1000.0, "block_s": 0.5,
}


def _literal(node: ast.AST | None) -> object:
    """A numeric literal or a tuple/list of them, else None."""
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
            and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        v = _literal(node.operand)
        return -v if isinstance(v, float) else None
    if isinstance(node, (ast.Tuple, ast.List)) and node.elts:
        vals = [_literal(e) for e in node.elts]
        return tuple(vals) if all(isinstance(v, float) for v in vals) else None
    return None


def _value_of_definition(node: ast.AST | None) -> object:
    """The literal bound by ``x = 5.0``, ``x = option(5.0, ...)`` or ``x = field(default=5.0)``."""
    if isinstance(node, ast.Call):
        name = getattr(node.func, "id", getattr(node.func, "attr", ""))
        if name in ("option", "field", "same_option"):
            for kw in node.keywords:
                if kw.arg == "default":
                    return _literal(kw.value)
            if name == "option" and node.args:
                return _literal(node.args[0])
        return None
    return _literal(node)


def _norm(name: str) -> str:
    name = name.lower()
    return name[len("default_"):] if name.startswith("default_") else name


def _bindings(sources=None) -> dict[str, list[str]]:
    """Every place a numeric literal equal to an option's default is bound to that option's name
    (in ``sources``, default: the production sources)."""
    found: dict[str, list[str]] = {}

    def hit(name: str, value: object, where: str) -> None:
        key = _norm(name)
        if key in DEFAULTS and value is not None and value == DEFAULTS[key]:
            found.setdefault(key, []).append(where)

    for rel, tree in (_sources() if sources is None else sources):
        for node in ast.walk(tree):
            at = f"{rel}:{getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                hit(node.target.id, _value_of_definition(node.value), at)
            elif isinstance(node, ast.Assign):
                for t in node.targets:
                    if isinstance(t, ast.Name):
                        hit(t.id, _value_of_definition(node.value), at)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                a = node.args
                pos = a.posonlyargs + a.args
                for arg, d in zip(pos[len(pos) - len(a.defaults):], a.defaults):
                    hit(arg.arg, _literal(d), at)
                for arg, d in zip(a.kwonlyargs, a.kw_defaults):
                    hit(arg.arg, _literal(d), at)
            elif isinstance(node, ast.Call):
                for kw in node.keywords:
                    if kw.arg:
                        hit(kw.arg, _literal(kw.value), at)
                # add_argument("--baseline-s", ..., default=5.0)
                if getattr(node.func, "attr", "") == "add_argument" and node.args \
                        and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                    flag = node.args[0].value.lstrip("-").replace("-", "_")
                    for kw in node.keywords:
                        if kw.arg == "default":
                            hit(flag, _literal(kw.value), at)
    return found


def test_each_option_default_is_defined_once():
    found = _bindings()
    # window_s and baseline_s come from the protocol's read_window_s and baseline_s
    expected_once = [k for k in DEFAULTS if k != "window_s"]
    for key in expected_once:
        places = found.get(key, [])
        assert len(places) == 1, f"{key} = {DEFAULTS[key]} is defined {len(places)} times: {places}"
        assert places[0].split(":")[0] in ("reduction/options.py", "acquisition/protocol.py",
                                           "acquisition/options.py"), places
    assert "window_s" not in found, found["window_s"]


def test_the_scan_sees_a_second_definition(tmp_path):
    """The scan is able to fail: a copy of a default in any of the forms it knows is found (the
    scan judges each node on its own, so a file of copies alone shows what it finds)."""
    extra = ("def f(*, baseline_s=5.0): pass\nx = g(threshold_mm=0.5)\n"
             "p.add_argument('--creep-mm-per-s', default=0.01)\nDEFAULT_SCENE_RATE_HZ = 10.0\n")
    found = _bindings([("fake.py", ast.parse(extra))])
    for key in ("baseline_s", "threshold_mm", "creep_mm_per_s", "scene_rate_hz"):
        assert any(p.startswith("fake.py") for p in found[key]), (key, found.get(key))


def _has_180(node: ast.AST) -> bool:
    """180 itself, or a product with 180 in it (``x * 180``)."""
    if _literal(node) == 180.0:
        return True
    return isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mult) and (
        _has_180(node.left) or _has_180(node.right))


def _degree_conversions(sources) -> list[str]:
    bad = []
    names = {"degrees", "radians", "rad2deg", "deg2rad"}
    for rel, tree in sources:
        if rel == CONVENTIONS:
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                    and node.func.attr in names and isinstance(node.func.value, ast.Name) \
                    and node.func.value.id in ("np", "numpy", "math"):
                bad.append(f"{rel}:{node.lineno} {node.func.value.id}.{node.func.attr}(")
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
                pair = (node.left, node.right)
                is_pi = [isinstance(x, ast.Attribute) and x.attr == "pi" for x in pair]
                is_180 = [_has_180(x) for x in pair]
                if (is_pi[0] and is_180[1]) or (is_180[0] and is_pi[1]):
                    bad.append(f"{rel}:{node.lineno} 180 and pi")
            if isinstance(node, ast.Constant) and isinstance(node.value, float) \
                    and (abs(node.value - 180 / math.pi) < 1e-3 or abs(node.value - math.pi / 180) < 1e-6):
                bad.append(f"{rel}:{node.lineno} literal {node.value}")
    return bad


def test_one_degree_conversion():
    assert _degree_conversions(_sources()) == []
    fake = [("fake.py", ast.parse("a = np.degrees(x)\nb = x * 180 / np.pi\nc = math.radians(y)\n"
                                  "d = np.pi / 180.0\ne = 57.29577951308232\n"))]
    assert len(_degree_conversions(fake)) == 5


def test_to_deg_and_to_rad_match_numpy_and_math_bit_for_bit():
    np = pytest.importorskip("numpy")
    from kneerig.conventions import to_deg, to_rad

    x = np.random.default_rng().normal(scale=400.0, size=20_000)
    assert np.array_equal(to_deg(x), np.degrees(x))
    assert np.array_equal(to_rad(x), np.radians(x))
    for v in x[:500].tolist():
        assert to_deg(v) == math.degrees(v) and to_rad(v) == math.radians(v)


def test_one_list_of_load_names():
    from kneerig.conventions import WRENCH_NAMES

    assert WRENCH_NAMES == ("fx", "fy", "fz", "mx", "my", "mz")
    copies = []
    for rel, tree in _sources():
        for node in ast.walk(tree):
            if isinstance(node, (ast.Tuple, ast.List)) and len(node.elts) == 6 and all(
                    isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.elts):
                if tuple(e.value for e in node.elts) == WRENCH_NAMES and rel != CONVENTIONS:
                    copies.append(f"{rel}:{node.lineno}")
    assert copies == []
    from acquisition.protocol import LOAD_NAMES as protocol_names
    from reduction.measure import LOAD_NAMES as measure_names
    from reduction.replay import LOAD_NAMES as replay_names

    assert protocol_names is WRENCH_NAMES and measure_names is WRENCH_NAMES and replay_names is WRENCH_NAMES


def test_session_start_rule_is_written_once():
    """``session["start_ns"]`` is read only by kneerig.records.session_start_ns
    (recover copies the record, laxity reads its own per-trial documents)."""
    allowed = {"kneerig/records.py", "recordings/recover.py", "reduction/laxity_recording.py"}
    readers = []
    for rel, tree in _sources():
        for node in ast.walk(tree):
            key = None
            if isinstance(node, ast.Subscript) and isinstance(node.ctx, ast.Load):
                key = node.slice
            elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "get" and node.args:
                key = node.args[0]
            if isinstance(key, ast.Constant) and key.value == "start_ns" and rel not in allowed:
                readers.append(f"{rel}:{node.lineno}")
    assert readers == []


def test_session_start_ns():
    from recordings.recording_format import session_start_ns

    assert session_start_ns({"start_ns": 1_700_000_000_000_000_000}, 5) == 1_700_000_000_000_000_000
    assert session_start_ns({}, 7) == 7
    assert session_start_ns({"start_ns": "soon"}, 7) == 7
    assert session_start_ns({"start_ns": None}, 7) == 7
    assert session_start_ns({"start_ns": float("inf")}, 7) == 7
    assert session_start_ns(["not", "a", "dict"], 3) == 3
    assert session_start_ns(None) is None
    assert session_start_ns({"start_ns": 12}) == 12


# --------------------------------------------------------------------------------------------
# --help shows the dataclass's defaults; parsing nothing gives them
# --------------------------------------------------------------------------------------------
def _subparser(name: str) -> argparse.ArgumentParser:
    from kneerig.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def _cases():
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from reduction.options import IdentifyOptions, ReplayOptions

    return [("identify", IdentifyOptions, ["REC"]), ("replay", ReplayOptions, ["REC", "--save", "x.rrd"]),
            ("simulate", ProtocolPlan, ["--out", "x.mcap"]),
            ("simulate/run", SimulationOptions, ["--out", "x.mcap"])]


@pytest.mark.parametrize("command", ["identify", "replay", "simulate", "simulate/run"])
def test_help_shows_each_default_from_the_dataclass(command):
    from kneerig.options import option_fields, show_default

    cls, argv = {c: (k, a) for c, k, a in _cases()}[command]
    p = _subparser(command.split("/")[0])
    text = " ".join(p.format_help().split())
    fields = option_fields(cls)
    assert len(fields) >= 4
    parsed = p.parse_args(argv)
    for f in fields:
        flag = f.metadata["flag"]
        action = next(a for a in p._actions if flag in a.option_strings)
        help_line = " ".join(action.help.split())
        assert f"default: {show_default(f.default)}" in help_line, (flag, help_line)
        assert help_line.replace("%%", "%") in text
        value = getattr(parsed, f.name)
        assert (tuple(value) if isinstance(value, list) else value) == f.default, flag
        key = f.name if f.name in DEFAULTS else None
        if key:  # today's values
            assert f.default == DEFAULTS[key], (flag, f.default)


def test_identify_help_lists_todays_defaults():
    text = " ".join(_subparser("identify").format_help().split())
    for shown in ("default: 20 30", "default: 5", "default: 0.5", "default: 0.01 mm/s",
                  "default: 0.01 deg/s", "default: paper"):
        assert shown in text, shown


@pytest.mark.parametrize("command,flag,good,bad", [
    ("identify", "--baseline-s", "86400", "0"), ("identify", "--baseline-s", "1e-9", "86401"),
    ("identify", "--threshold-mm", "100", "100.5"), ("identify", "--threshold-deg", "0", "90.5"),
    ("identify", "--assume-diagonal-deg", "90", "-0.1"), ("identify", "--creep-mm-per-s", "1000", "0"),
    ("replay", "--baseline-s", "86400", "0"), ("replay", "--exaggerate", "1000", "1001"),
    ("replay", "--series-rate-hz", "1e-3", "0"), ("simulate", "--hold-s", "86400", "86401"),
    ("simulate", "--repeats", "1", "0"), ("simulate", "--rate", "1e6", "0.5"),
    ("simulate", "--block-s", "2", "0"), ("simulate", "--seed", str(2**63 - 1), "-1"),
])
def test_bounds_kept(command, flag, good, bad, capsys):
    cls, argv = {c: (k, a) for c, k, a in _cases()}[command]
    p = _subparser(command)
    p.parse_args(argv + [flag, good])
    with pytest.raises(SystemExit):
        p.parse_args(argv + [flag, bad])
    capsys.readouterr()


def test_identify_options_round_trip():
    from reduction.cli import identify_options_from_args
    from reduction.options import IdentifyOptions

    args = _subparser("identify").parse_args(
        ["REC", "--window-s", "15", "25", "--baseline-s", "3", "--threshold-mm", "0.2",
         "--assume-diagonal-deg", "0", "--creep-deg-per-s", "0.5", "--method", "lsq",
         "--no-validate-crcs", "--calibration", "c.json"])
    opts = identify_options_from_args(args)
    assert opts == IdentifyOptions(method="lsq", window_s=(15.0, 25.0), baseline_s=3.0, threshold_mm=0.2,
                                   assume_diagonal_deg=0.0, creep_deg_per_s=0.5, calibration_file="c.json",
                                   validate_crcs=False)
    assert opts.measure_options().window_s == (15.0, 25.0)


def test_api_identify_takes_every_option_keyword():
    """``kneerig.identify(**options)`` accepts exactly IdentifyOptions' fields (names unchanged)."""
    from reduction.identify import IdentifyOptions as from_identify
    from reduction.options import IdentifyOptions

    assert from_identify is IdentifyOptions
    names = [f.name for f in dataclasses.fields(IdentifyOptions)]
    assert names == ["method", "window_s", "baseline_s", "threshold_mm", "threshold_deg",
                     "assume_diagonal_mm", "assume_diagonal_deg", "creep_mm_per_s", "creep_deg_per_s",
                     "calibration_file", "geometry_file", "validate_crcs"]


def test_parser_builds_without_numpy():
    code = ("import sys, kneerig.cli; kneerig.cli.build_parser(); "
            "bad = [m for m in ('numpy', 'pandas', 'mcap', 'rerun') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_main_parses_with_one_parser_whose_defaults_no_command_can_change(monkeypatch):
    """``main`` reuses one parser per process (``shared_parser``): a command that edits the list
    it was given (``--at``'s default, ``--window-s``'s) edits its own copy, never the parser's
    default that the next command starts from."""
    from kneerig import cli

    parser = cli.shared_parser()
    assert cli.shared_parser() is parser
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    seen = []

    def editing_handler(args):
        name = "at" if hasattr(args, "at") else "window_s"
        seen.append(list(getattr(args, name)))
        getattr(args, name).append(99.0)
        getattr(args, name)[0] = 5.0
        return 0

    monkeypatch.setitem(sub.choices["model"]._subparsers._group_actions[0].choices["predict"]._defaults,
                        "handler", editing_handler)
    monkeypatch.setitem(sub.choices["identify"]._defaults, "handler", editing_handler)
    expected = []
    for argv in (["model", "predict"], ["identify", "x.mcap"]):
        fresh = vars(cli.build_parser().parse_args(argv))
        expected += [list(fresh["at" if "at" in fresh else "window_s"])] * 2
        assert cli.main(argv) == 0
        assert cli.main(argv) == 0
    assert seen == expected and len(expected[0]) == 3 and len(expected[2]) == 2
    for name in ("identify", "model"):
        fresh = cli.build_parser()
        argv = {"identify": ["identify", "x.mcap"], "model": ["model", "predict"]}[name]
        assert {k: v for k, v in vars(parser.parse_args(argv)).items() if k != "handler"} == \
            {k: v for k, v in vars(fresh.parse_args(argv)).items() if k != "handler"}
