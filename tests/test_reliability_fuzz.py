"""Fuzzing: mutated recordings and random bytes never crash or hang the reader, ``info``,
``check``, ``recover`` or ``identify``; each ends in a result or a one-line error.

Runs in-process (``kneerig.testing.run``, i.e. :func:`kneerig.cli.main`); a SIGALRM deadline per example turns a hang
into a failure. Any exception escaping ``main`` (a traceback for the user) fails the test.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recordings.reader import RecordingReader
from kneerig.testing import run
from kneerig.errors import KneerigError

OPTS = ["--rate", "50", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
        "--recovery-s", "0.5", "--repeats", "1", "--seed", "3"]
DEADLINE_S = 20
ALLOWED = {"info": {0, 2}, "check": {0, 1, 2}, "recover": {0, 1, 2, 3}, "identify": {0, 2}}


class Base:
    """The valid recording the mutations start from (a holder: keeps it out of hypothesis' reprs)."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def __repr__(self) -> str:
        return f"Base({len(self.data)} bytes)"


def _commands(f: Path, work: Path) -> list[tuple[str, list[str]]]:
    return [("info", ["info", str(f)]), ("check", ["check", str(f)]),
            ("recover", ["recover", str(f), "--out", str(work / "r.mcap"), "--force"]),
            ("identify", ["identify", str(f), "--window-s", "0.5", "1.5", "--baseline-s", "0.5"])]


@pytest.fixture(scope="module", autouse=True)
def one_parser(tmp_path_factory):
    """``main`` parses with one parser per process (:func:`kneerig.cli.shared_parser`): after
    this module's ~900 in-process commands it still parses the four commands as a fresh parser
    does (what a command does with its arguments never reaches the parser)."""
    from kneerig import cli

    parser = cli.shared_parser()
    work = tmp_path_factory.mktemp("parser")

    def same_as_fresh() -> None:
        for _, argv in _commands(work / "m.mcap", work):
            assert vars(parser.parse_args(argv)) == vars(cli.build_parser().parse_args(argv)), argv

    same_as_fresh()
    yield
    assert cli.shared_parser() is parser
    same_as_fresh()


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Base:
    path = tmp_path_factory.mktemp("fuzz") / "base.mcap"
    assert run("simulate", "--out", str(path), *OPTS).returncode == 0
    return Base(path.read_bytes())


class Hang(Exception):
    pass


def _alarm(_signum, _frame):
    raise Hang(f"no result within {DEADLINE_S} s")


def exercise(data: bytes, work: Path) -> None:
    f = work / "m.mcap"
    f.write_bytes(data)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(DEADLINE_S)
    try:
        try:
            for _ in RecordingReader(f, validate_crcs=True):
                pass
        except KneerigError as error:
            assert "\n" not in str(error)
        for cmd, argv in _commands(f, work):
            code, _out, err = run(*argv)
            assert code in ALLOWED[cmd], (cmd, code, err)
            assert "Traceback" not in err and len(err.strip().splitlines()) <= 1, (cmd, err)
            if code == 2 or (cmd == "recover" and code == 1):
                assert err.startswith("kneerig"), (cmd, err)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


mutation = st.one_of(
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)),
                                        min_size=1, max_size=8)),
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("splice"), st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 0.2))),
    st.tuples(st.just("insert"), st.tuples(st.floats(0, 1), st.binary(min_size=1, max_size=64))),
)


def mutate(data: bytes, m) -> bytes:
    kind, arg = m
    b = bytearray(data)
    n = len(b)
    if kind == "flip" and n:
        for frac, x in arg:
            b[min(int(frac * n), n - 1)] ^= x
    elif kind == "truncate":
        del b[int(arg * n):]
    elif kind == "splice":
        a, c, length = (int(arg[0] * n), int(arg[1] * n), int(arg[2] * n))
        b[c:c] = b[a:a + length]
    elif kind == "insert":
        pos = int(arg[0] * n)
        b[pos:pos] = arg[1]
    return bytes(b)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(ms=st.lists(mutation, min_size=1, max_size=3))
def test_mutated_recordings(base, tmp_path, ms):
    data = base.data
    for m in ms:
        data = mutate(data, m)
    exercise(data, tmp_path)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.one_of(st.binary(max_size=2048),
                      st.binary(max_size=2048).map(lambda x: b"\x89MCAP0\r\n" + x)))
def test_random_bytes(tmp_path, data):
    exercise(data, tmp_path)
