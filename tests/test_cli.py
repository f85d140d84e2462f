"""kneerig.cli: the one parser of the command line -- usage without a command, negative numbers
as values, library messages given with the commands' flag names.
"""

from __future__ import annotations

import json

from kneerig.cli import build_parser
from kneerig.testing import run


def test_a_missing_command_prints_the_usage_and_the_commands():
    code, _out, err = run()
    assert code == 2
    lines = err.strip().splitlines()
    assert lines[0].startswith("usage: kneerig") and "commands:" in lines
    names = next(a for a in build_parser()._actions if a.dest == "command").choices
    for name in names:
        assert any(line.split()[:1] == [name] for line in lines), (name, err)
    assert sum("error" in line for line in lines) == 1 and "error" in lines[-1]
    assert "Traceback" not in err
    # a subcommand's missing SUBCOMMAND stays the one line it was
    code, _out, err = run("model")
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_negative_numbers_in_exponent_form_are_values():
    code, out, _err = run("model", "predict", "--fx", "-5.5e1", "--json")
    assert code == 0
    exponent = json.loads(out)
    code, out, _err = run("model", "predict", "--fx", "-55", "--json")
    assert code == 0
    plain = json.loads(out)
    assert exponent["load"]["force_N"] == [-55.0, 0.0, 0.0] and exponent == plain
    code, out, _err = run("model", "predict", "--mz", "-1E+3", "--fy", "-.5", "--json")
    assert code == 0
    assert json.loads(out)["load"]["moment_Nmm"] == [0.0, 0.0, -1000.0]
    # an option-looking word is still an error, in one line
    code, _out, err = run("model", "predict", "--fx", "-e5")
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_library_keywords_are_named_as_the_commands_flags():
    """A library error names the option field (the API's keyword); the command line shows the
    command's flag for it, through the one field -> flag mapping (no text rewriting)."""
    from kneerig.cli import _flag_of
    from kneerig.errors import OptionError

    parser = build_parser()
    args = parser.parse_args(["laxity", "r.mcap"])
    error = OptionError("max_force_N", "must be finite and > 0, got 0.0")
    assert str(error) == "max_force_N must be finite and > 0, got 0.0"
    assert error.shown(_flag_of(error.field, parser, args)) == "--max-force-N must be finite and > 0, got 0.0"
    assert _flag_of("flexion_tolerance_deg", parser, args) == "--flexion-tolerance-deg"
    assert _flag_of("no_such_field", parser, args) == "no_such_field"  # not an option here



def test_the_version_is_defined_once_and_the_package_metadata_says_the_same():
    # kneerig/version.py holds it; pyproject.toml reads it from there at build time
    from importlib.metadata import version

    import kneerig

    code, out, _err = run("--version")
    assert code == 0 and out.split() == ["kneerig", version("kneerig")]
    assert kneerig.__version__ == version("kneerig")


def test_ctrl_c_that_an_import_turns_into_another_error_is_still_the_interrupt(small_recording,
                                                                               tmp_path,
                                                                               monkeypatch):
    """Ctrl-C inside an extension module's import surfaces as that import's error (numpy raises
    ImportError): the command still ends in "interrupted", exit 130, and writes nothing; and an
    error with no interrupt behind it is not taken for one."""
    import signal

    from reduction import entry

    def interrupted_import(*_args, **_kwargs):
        try:
            signal.raise_signal(signal.SIGINT)  # the handler raises KeyboardInterrupt here
        except KeyboardInterrupt:
            raise ImportError("PyCapsule_Import could not import module \"datetime\"") from None

    monkeypatch.setattr(entry, "identify_any", interrupted_import)
    out = tmp_path / "out" / "r.json"
    out.parent.mkdir()
    code, _out, err = run("identify", small_recording, "--out", out)
    assert (code, err.strip()) == (130, "kneerig: interrupted")
    assert list(out.parent.iterdir()) == []
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored

    def broken(*_args, **_kwargs):
        raise ImportError("a real import failure")

    monkeypatch.setattr(entry, "identify_any", broken)
    try:
        run("identify", small_recording, "--out", out)
    except ImportError as error:
        assert "a real import failure" in str(error)
    else:
        raise AssertionError("an ImportError without an interrupt was reported as something else")


def test_a_reader_of_stdout_that_goes_away_ends_the_command_without_a_traceback(tmp_path,
                                                                               monkeypatch,
                                                                               capsys):
    """``kneerig model cases | head -1``: the command's print meets a closed pipe; the command
    ends with exit 1 and nothing on stderr (its stdout then goes nowhere)."""
    import io

    from kneerig.cli import main

    sink = open(tmp_path / "stdout", "w")  # the descriptor the command points at /dev/null

    class ClosedPipe(io.StringIO):
        def write(self, _text):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):
            return sink.fileno()

    monkeypatch.setattr("sys.stdout", ClosedPipe())
    try:
        code = main(["model", "cases"])
    finally:
        sink.close()
    assert code == 1
    assert capsys.readouterr().err == ""
