"""Every output of every command, enumerated from the command-line parser itself.

A command declares each path it reads or writes with its option (``kneerig.argtypes.input_path``
/ ``output_path``); :func:`kneerig.cli.main` claims the outputs before the command runs. Here the
parser is walked: every path-like option must be declared, and every declared output, of a
command written tomorrow as much as of today's, is held to the rules: never an input (same path,
symbolic link, hard link), never an existing file without ``--force``, never a FIFO or a device
(made in this test's own directory), never a missing directory, never a file another kneerig
process is writing; and a successful run leaves its outputs in place with the output mode and no
temporary or lock file. Inputs are made from the content each input declares
(:data:`kneerig.argtypes.INPUT_CONTENTS`); a command's other required arguments are its
``example`` (:func:`kneerig.argtypes.example`).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import stat
from pathlib import Path

import pytest

from kneerig.argtypes import example_of, path_role, path_text
from kneerig.cli import build_parser
from kneerig.testing import run as kneerig_run
from kneerig.outputs import DIRECTORY_LOCK, OutputTransaction, file_mode

REPO = Path(__file__).resolve().parents[1]
REFERENCE_REC = REPO / "recordings" / "loch1992_reference.mcap"
KNEE_JSON = REPO / "kneerig" / "data" / "loch1992.json"
LEFTOVER = re.compile(r"(\.lock|\.part|\.partial\.mcap|\.importing|\.flushlog)$|^\.kneerig-")
PATH_METAVAR = re.compile(r"FILE|DIR|REC|OUT|PATH|\.(mcap|rrd|json|csv|parquet|html)\b")


def walk(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(command words, parser) of every command, from the parser's own sub-parsers."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix, parser
        return
    for action in subs:
        for name, sub in action.choices.items():
            yield from walk(sub, (*prefix, name))


PARSER = build_parser()
COMMANDS = dict(walk(PARSER))
OUTPUTS = [(words, a) for words, p in COMMANDS.items() for a in p._actions
           if path_role(a) is not None and path_role(a).role == "output"]


def flag(action: argparse.Action) -> str:
    return next((o for o in action.option_strings if o.startswith("--")), action.dest)


def output_id(item) -> str:
    words, action = item
    return f"{' '.join(words)} {flag(action)}"


# --------------------------------------------------------------------------------------------
# inputs of each declared content, made once
# --------------------------------------------------------------------------------------------
class Made:
    """A path holding each content a command may read (made on first use, read-only after)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.cache: dict[str, Path] = {}

    SAME = {"stiffness": "specimen", "batch_inputs": "recordings"}

    def __call__(self, content: str) -> Path:
        content = self.SAME.get(content, content)
        if content not in self.cache:
            self.cache[content] = getattr(self, f"_{content}")()
        return self.cache[content]

    def _dir(self, name: str) -> Path:
        d = self.root / name
        d.mkdir()
        return d

    def _recording(self) -> Path:
        """The paper's protocol at 10 Hz, one repeat: identifiable with the default options, small
        (the commands that show every sample, such as follow, take seconds, not tens)."""
        path = self._dir("recording") / "rec.mcap"
        ok("simulate", "--out", str(path), "--rate", "10", "--repeats", "1")
        return path

    def _short_recording(self) -> Path:
        """Two loads of one series at 10 Hz: what ``follow`` is given (:data:`GIVEN_INSTEAD`)."""
        path = self._dir("short_recording") / "short.mcap"
        ok("simulate", "--out", str(path), "--rate", "10", "--repeats", "1", "--series", "intact",
           "--loads", "0,1")
        return path

    def _specimen(self) -> Path:
        path = self._dir("specimen") / "knee.json"
        shutil.copyfile(KNEE_JSON, path)
        return path

    def _recordings(self) -> Path:
        d = self._dir("recordings")
        shutil.copyfile(self("recording"), d / "one.mcap")
        return d

    def _batch_results(self) -> Path:
        d = self.root / "batch_results"
        ok("batch", "identify", str(self("recordings")), "--out", str(d),
                     "--executor", "serial", "--no-progress")
        return d

    def _simvitro_set(self) -> Path:
        from bench import simvitro_fixture as fx

        d = self._dir("simvitro")
        fx.write_trial_set(d, fx.FixtureKnee(), seed=3, hold_s=1.0, ramp_s=0.3)
        return d

    def _simvitro(self) -> Path:
        """One trial folder (what ``import simvitro`` is given)."""
        return sorted(self("simvitro_set").iterdir())[0]

    def _imported(self) -> Path:
        path = self._dir("imported") / "knee.mcap"
        folders = sorted(str(f) for f in self("simvitro_set").iterdir())
        ok("import", "simvitro", *folders, "--out", str(path))
        return path

    def _result(self) -> Path:
        path = self._dir("result") / "knee.json"
        ok("identify", str(self("recording")), "--out", str(path))
        return path

    def _fixture(self) -> Path:
        import json

        from acquisition.isl_tolerance import fixture_poses

        path = self._dir("fixture") / "jig.json"
        path.write_text(json.dumps({"format": "kneerig.isl_fixture.v1", "name": "test jig",
                                    "poses": fixture_poses(16).tolist()}))
        return path

    def _calibration_session(self) -> Path:
        path = self._dir("calibration_session") / "cal.mcap"
        argv = ["simulate-calibration", "--out", str(path),
                *example_of(COMMANDS[("simulate-calibration",)])]
        ok(*argv)
        return path


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Made:
    return Made(tmp_path_factory.mktemp("inputs"))


GIVEN_OPTIONAL = ("specimen", "stiffness", "fixture")
"""Optional inputs given anyway, so that a command with no required input has one to protect."""
GIVEN_INSTEAD = {("follow",): {"recording": "short_recording"}}
"""Inputs of another content for a command: ``follow`` shows every sample and refits its creep
cues every half second of each hold, so it follows a session of two holds, not the paper's
twelve (its outputs are held to the same rules; nothing it is given needs identifying)."""


def command_line(words, made: Made, outputs: dict[str, str],
                 spare: Path | None = None) -> tuple[list[str], dict[str, Path]]:
    """``words`` with its example, its inputs and ``outputs`` ({flag: path}; a required output
    not among them: a new path in ``spare``); and the inputs given ({flag: path})."""
    parser = COMMANDS[words]
    argv = [*words, *(example_of(parser) or [])]
    given: dict[str, Path] = {}
    for action in parser._actions:
        role = path_role(action)
        if role is None:
            continue
        name = flag(action)
        if role.role == "input":
            if action.required or not action.option_strings or role.content in GIVEN_OPTIONAL:
                path = made(GIVEN_INSTEAD.get(words, {}).get(role.content, role.content))
                given[name] = path
                argv += [str(path)] if not action.option_strings else [name, str(path)]
        elif name in outputs:
            argv += [name, role.template.format(outputs[name])]
        elif action.required:
            assert spare is not None, f"{' '.join(words)} {name} is required"
            argv += [name, role.template.format(spare / f"required-{name.strip('-')}.out")]
    return argv, given


def run(argv) -> tuple[int, list[str]]:
    """``kneerig ARGV`` in this process: exit code and stderr lines."""
    res = kneerig_run(*argv)
    return res.returncode, res.stderr.strip().splitlines()


def ok(*argv) -> None:
    res = kneerig_run(*argv)
    assert res.returncode == 0, res.stderr


def refused(argv, match: str) -> None:
    code, err = run(argv)
    assert code == 2 and len(err) == 1 and match in err[0], (argv, code, err)


def sha_tree(paths) -> dict[str, str]:
    out = {}
    for p in paths:
        files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
        for f in files:
            out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def leftovers(*dirs: Path) -> list[str]:
    return sorted(str(f) for d in dirs for f in d.rglob("*") if LEFTOVER.search(f.name)
                  and f.name != ".cache.json")


def read_files(given: dict[str, Path], action: argparse.Action) -> list[Path]:
    """Files each given input is read from (a directory input: the files it reads)."""
    out = []
    for path in given.values():
        if path.is_file():
            out.append(path)
        else:
            out += sorted(f for f in path.rglob("*") if f.is_file() and not f.name.startswith("."))[:1]
    return out


# --------------------------------------------------------------------------------------------
def test_the_parser_has_commands_and_outputs():
    """The enumeration itself sees what it must (a parser walk that found nothing passes all)."""
    names = {" ".join(w) for w in COMMANDS}
    assert {"simulate", "identify", "batch identify", "catalog", "study", "simulate-cohort",
            "model sweep", "import simvitro"} <= names
    assert len(OUTPUTS) >= 20


@pytest.mark.parametrize("words", sorted(COMMANDS), ids=" ".join)
def test_every_path_option_is_declared(words):
    """Every option that takes a path says whether it is read or written; every writing command
    has --force; a command with a required argument besides its paths records an example."""
    parser = COMMANDS[words]
    for action in parser._actions:
        looks_like_a_path = action.type is path_text or (
            action.metavar is not None and PATH_METAVAR.search(str(action.metavar)))
        if looks_like_a_path and not isinstance(action, argparse._SubParsersAction):
            assert path_role(action) is not None, f"{' '.join(words)} {flag(action)} is not declared"
    if any(path_role(a) is not None and path_role(a).role == "output" for a in parser._actions):
        assert any("--force" in a.option_strings for a in parser._actions), words
    plain_required = [a for a in parser._actions if path_role(a) is None and
                      (a.required or (not a.option_strings and a.nargs != 0))
                      and not isinstance(a, argparse._HelpAction)]
    if plain_required:
        assert example_of(parser) is not None, f"{' '.join(words)} needs an example"


@pytest.mark.parametrize("item", OUTPUTS, ids=output_id)
def test_an_output_is_never_an_input(made, tmp_path, item):
    words, action = item
    name = flag(action)
    _argv, given = command_line(words, made, {}, tmp_path)
    before = sha_tree(given.values())
    if not any(path_role(a) is not None and path_role(a).role == "input"
               for a in COMMANDS[words]._actions):
        pytest.skip(f"{' '.join(words)} reads no file")
    targets = read_files(given, action)
    assert targets, f"{output_id(item)}: the test gave no input to protect"
    for i, target in enumerate(targets):
        link = tmp_path / f"link{i}{target.suffix}"
        link.symlink_to(target)
        hard = tmp_path / f"hard{i}{target.suffix}"
        os.link(target, hard)
        for path, match in ((target, "never writes over its input"),
                            (link, "(through a symbolic link)"), (hard, "is the input")):
            argv, _ = command_line(words, made, {name: str(path)}, tmp_path)
            if path_role(action).kind == "directory":
                match = "not a directory" if path != link else "symbolic link"
            refused([*argv, "--force"], match)
    assert sha_tree(given.values()) == before
    assert leftovers(tmp_path, *[p if p.is_dir() else p.parent for p in given.values()]) == []


@pytest.mark.parametrize("item", OUTPUTS, ids=output_id)
def test_an_output_that_is_not_a_regular_file_is_refused(made, tmp_path, item):
    words, action = item
    name = flag(action)
    fifo = tmp_path / "fifo.out"
    os.mkfifo(fifo)
    cases = [(fifo, "is a FIFO")]
    device = tmp_path / "null.out"
    try:  # a character device like /dev/null, made here: no test writes at a system path
        os.mknod(device, 0o600 | stat.S_IFCHR, os.makedev(1, 3))
        cases.append((device, "is a character device"))
    except PermissionError:
        pass
    if path_role(action).kind == "file":
        directory = tmp_path / "adir"
        directory.mkdir()
        cases += [(directory, "is a directory"), (tmp_path / "no" / "such" / "x.out", "does not exist")]
    for path, match in cases:
        argv, _ = command_line(words, made, {name: str(path)}, tmp_path)
        refused([*argv, "--force"], match)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert not device.exists() or stat.S_ISCHR(os.lstat(device).st_mode)
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("item", OUTPUTS, ids=output_id)
def test_an_existing_output_needs_force_and_a_busy_one_is_refused(made, tmp_path, item):
    words, action = item
    name = flag(action)
    if path_role(action).kind == "file":
        old = tmp_path / "old.out"
        old.write_bytes(b"an existing output\n")
        argv, _ = command_line(words, made, {name: str(old)}, tmp_path)
        refused(argv, f"{name} {old} exists (use --force to overwrite)")
        holder = OutputTransaction(force=True)
        holder.path(name, old)  # another writer (this test) holds its lock
        try:
            refused([*argv, "--force"], "is being written by another kneerig process")
        finally:
            holder.close()
        assert old.read_bytes() == b"an existing output\n"
    else:
        out = tmp_path / "out_dir"
        holder = OutputTransaction(force=True)
        holder.directory(name, out)
        try:
            argv, _ = command_line(words, made, {name: str(out)}, tmp_path)
            refused([*argv, "--force"], "is being written by another kneerig process")
        finally:
            holder.close()
        assert not out.exists()  # the holder created it, and removed it again: empty
    assert leftovers(tmp_path) == []


def success_runs():
    """Per command, the sets of outputs one run can write together (mutually exclusive
    options apart), each output in one set."""
    runs = []
    for words, parser in COMMANDS.items():
        outs = [a for a in parser._actions if path_role(a) is not None and path_role(a).role == "output"]
        if not outs:
            continue
        groups = [set(g._group_actions) for g in parser._mutually_exclusive_groups]
        todo = list(outs)
        while todo:
            chosen = []
            for a in list(todo):
                if not any(a in g and any(c in g for c in chosen) for g in groups):
                    chosen.append(a)
                    todo.remove(a)
            runs.append((words, tuple(flag(a) for a in chosen)))
    return runs


@pytest.mark.parametrize("words, flags", success_runs(),
                         ids=lambda v: " ".join(v) if isinstance(v, tuple) else str(v))
def test_a_successful_run_leaves_its_outputs_and_nothing_else(made, tmp_path, words, flags):
    outs = {}
    for name in flags:
        action = next(a for a in COMMANDS[words]._actions if flag(a) == name)
        suffix = {"--rerun": ".rrd", "--save": ".rrd", "--live": ".rrd", "--csv": ".csv",
                  "--levels-csv": ".csv", "--parquet": ".parquet"}.get(name, ".mcap" if "simulate" in words[0] or
                                              words[0] in ("import", "recover") else ".json")
        if words == ("catalog",) and name == "--out":
            suffix = ".parquet"
        if words == ("report",):
            suffix = ".html"
        outs[name] = str(tmp_path / (name.strip("-") + ("" if path_role(action).kind ==
                                                          "directory" else suffix)))
    argv, given = command_line(words, made, outs)
    before = sha_tree(given.values())
    code, err = run(argv)
    assert code == 0, (argv, err)
    for name, path in outs.items():
        p = Path(path)
        if p.is_dir():
            members = [f for f in p.iterdir() if not f.name.startswith(".")]
            assert members and all(f.is_file() for f in members), (name, members)
            assert not (p / DIRECTORY_LOCK).exists()
            files = members
        else:
            assert p.is_file(), (name, path)
            files = [p]
        for f in files:
            assert stat.S_IMODE(f.stat().st_mode) == file_mode(), (name, f)
    assert sha_tree(given.values()) == before
    assert leftovers(tmp_path, *[p if p.is_dir() else p.parent for p in given.values()]) == []


# --------------------------------------------------------------------------------------------
# the API's writers (kneerig.outputs.declares), enumerated from the API itself
# --------------------------------------------------------------------------------------------
PATH_PARAMETERS = {"path", "out", "out_dir", "output", "session"}


def api_callables():
    """(name, function) of every public function of ``kneerig`` and method of its classes."""
    import inspect

    import kneerig

    for name in kneerig.__all__:
        obj = getattr(kneerig, name)
        if inspect.isclass(obj):
            for attr, f in vars(obj).items():
                if not attr.startswith("_") and inspect.isfunction(f):
                    yield f"{name}.{attr}", f
        elif inspect.isfunction(obj):
            yield name, obj


def test_every_api_function_with_a_path_parameter_declares_it():
    import inspect

    from kneerig.outputs import PATHS_ATTRIBUTE

    writers = set()
    for name, f in api_callables():
        declared = getattr(f, PATHS_ATTRIBUTE, None)
        params = set(inspect.signature(f).parameters)
        for p in params & PATH_PARAMETERS:
            assert declared is not None and any(p in declared[k] for k in declared), \
                f"kneerig.{name}: parameter {p!r} is not declared (kneerig.outputs.declares)"
        if declared and (declared["outputs"] or declared["directories"]):
            writers.add(name)
    assert writers == set(API_WRITER_CALLS), "every API writer is held to the rules below"


def _result(made):
    import kneerig

    return kneerig.identify(str(made("recording")))


# how each writer is called with its output at OUT (inputs from made, the test's own files)
API_WRITER_CALLS = {
    "IdentifyResult.save": lambda made, out, **kw: _result(made).save(out, **kw),
    "LaxityIdentifyResult.save": lambda made, out, **kw: __import__("kneerig").identify(
        str(made("imported"))).save(out, **kw),
    "calibrate_isl": lambda made, out, **kw: __import__("kneerig").calibrate_isl(
        made("calibration_session"), out=out, **kw),
    "simulate": lambda made, out, **kw: __import__("kneerig").simulate(
        out, specimen=str(made("specimen")), **dict(zip(*[iter(
            ["rate_hz", 20.0, "settle_s", 1.0, "repeats", 1, "series", "intact"])] * 2)), **kw),
    "simulate_cohort": lambda made, out, **kw: __import__("kneerig").simulate_cohort(
        out, n=1, seed=1, rate_hz=20.0, **kw),
    "batch_identify": lambda made, out, **kw: __import__("kneerig").batch_identify(
        [str(made("recordings"))], out, executor="serial", **kw),
    "import_simvitro": lambda made, out, **kw: __import__("kneerig").import_simvitro(
        [str(made("simvitro"))], out, **kw),
}
API_INPUT = {"IdentifyResult.save": "recording", "LaxityIdentifyResult.save": "imported",
             "calibrate_isl": "calibration_session", "simulate": "specimen",
             "batch_identify": "recordings", "import_simvitro": "simvitro"}


@pytest.mark.parametrize("name", sorted(API_WRITER_CALLS))
def test_an_api_writer_keeps_its_inputs_and_existing_files(made, tmp_path, name):
    from kneerig.errors import BadInputError, OutputExistsError

    from kneerig.outputs import open_transactions

    already_open = open_transactions()
    call = API_WRITER_CALLS[name]
    content = API_INPUT.get(name)
    if content is not None:
        target = made(content)
        if target.is_dir():
            target = sorted(f for f in target.rglob("*") if f.is_file() and not f.name.startswith("."))[0]
        before = hashlib.sha256(target.read_bytes()).hexdigest()
        with pytest.raises(BadInputError, match="never writes over its input|not a directory"):
            call(made, str(target), force=True)
        assert hashlib.sha256(target.read_bytes()).hexdigest() == before
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(BadInputError, match="FIFO"):
        call(made, str(fifo), force=True)
    old = tmp_path / "old.out"
    old.write_bytes(b"an existing output\n")
    if name in ("simulate_cohort", "batch_identify"):
        with pytest.raises(BadInputError, match="not a directory"):
            call(made, str(old))
    else:
        with pytest.raises(OutputExistsError, match="exists"):
            call(made, str(old))
    assert old.read_bytes() == b"an existing output\n"
    assert leftovers(tmp_path) == []
    assert open_transactions() <= already_open  # every refusal closed what it opened
