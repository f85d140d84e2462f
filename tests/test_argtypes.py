"""kneerig.argtypes: every numeric option of every command refuses NaN and infinity at the
option, in one line.

The adversarial sweep behind this (every option of info, check, recover, replay, model,
laxity and import with nan, inf, -1, 0, 1e308, 1e-308, '', 'abc' and a 23-digit number, run as
subprocesses: no traceback, no hang, one line) found the unbounded identify and simulate
options fixed in this change; this test keeps the cheap half of it: the parser itself.
"""

from __future__ import annotations

import argparse
import contextlib
import io

import pytest

from kneerig.cli import build_parser

# positional arguments each command needs to get as far as the option under test
BASE = {
    ("simulate",): ["--out", "x.mcap"], ("info",): ["r.mcap"], ("check",): ["r.mcap"],
    ("recover",): ["r.mcap", "--out", "o.mcap"], ("identify",): ["r.mcap"],
    ("replay",): ["r.mcap", "--save", "o.rrd"], ("model", "cases"): [],
    ("model", "predict"): [], ("model", "sweep"): ["slack_mm", "0", "1", "3"],
    ("laxity",): ["r.mcap"], ("import", "simvitro"): ["trial", "--out", "o.mcap"],
    ("batch", "identify"): ["r.mcap", "--out", "res"], ("study",): ["res"], ("catalog",): ["dir"],
    ("simulate-cohort",): ["--n", "2", "--out", "cohort"],
    ("simulate-calibration",): ["--out", "c.mcap"], ("calibrate",): ["c.mcap"],
    ("follow",): ["r.mcap", "--save", "o.rrd"],
}


def _numeric_options(parser: argparse.ArgumentParser):
    def walk(p, prefix):
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if subs:
            for name, sp in subs[0].choices.items():
                yield from walk(sp, (*prefix, name))
            return
        for a in p._actions:
            if not a.option_strings or a.nargs == 0 or a.choices or a.type is None:
                continue
            try:  # a numeric option's type accepts a plain number
                a.type("1")
            except (argparse.ArgumentTypeError, ValueError, TypeError):
                continue
            if isinstance(a.type("1"), (int, float)):
                yield prefix, a

    return list(walk(parser, ()))


PARSER = build_parser()
"""The command line, built once: parsing reads it and changes nothing in it."""
OPTIONS = _numeric_options(PARSER)


def test_the_sweep_sees_the_numeric_options():
    names = {(" ".join(c), a.option_strings[-1]) for c, a in OPTIONS}
    for must in [("simulate", "--block-s"), ("identify", "--baseline-s"), ("replay", "--exaggerate"),
                 ("model predict", "--fx"), ("identify", "--window-s"),
                 ("simulate", "--isl-seed"), ("simulate-calibration", "--poses"),
                 ("simulate-calibration", "--station-s"), ("simulate-calibration", "--move-s"),
                 ("simulate-calibration", "--isl-seed"), ("follow", "--poll-s"),
                 ("follow", "--series-rate-hz"), ("simulate", "--live-port")]:
        assert must in names, must
    assert len(names) >= 30


@pytest.mark.parametrize("command,action", OPTIONS,
                         ids=[f"{' '.join(c)} {a.option_strings[-1]}" for c, a in OPTIONS])
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_nan_and_inf_refused_at_the_option(command, action, value):
    n = action.nargs if isinstance(action.nargs, int) else 1
    argv = [*command, *BASE.get(command, []), action.option_strings[-1], *[value] * n]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as stop:
        PARSER.parse_args(argv)
    lines = err.getvalue().strip().splitlines()
    assert stop.value.code == 2 and len(lines) == 1, (argv, err.getvalue())
    assert action.option_strings[-1] in lines[0], lines[0]  # refused by name, not for a missing argument
