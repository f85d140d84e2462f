"""One core, thin doors: ``kneerig identify``, ``kneerig.identify`` and ``kneerig batch identify``
give the same document, or the same refusal, on a simulated, an imported (simVITRO fixture) and
a cut-off recording, and on an imported one missing a trial (the same warnings).

The three doors are run as a user runs them (the command in process, the API function, the batch
command writing its directory); their outputs are compared with each other, and each kind's
document with what that kind must hold (laxity of an imported file, stiffness of a session).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench import simvitro_fixture as fx
from kneerig.testing import run as cli
from tests.helpers import one_line_error, samples_of

REPO = Path(__file__).resolve().parents[1]
REC = REPO / "recordings" / "loch1992_reference.mcap"


def _cli_door(path: Path) -> tuple[str, object]:
    code, out, err = cli("identify", path, "--json")
    if code == 0:
        return "doc", json.loads(out)
    assert code == 2
    line = one_line_error(err)
    assert line.startswith("kneerig: error: ")
    return "refused", line[len("kneerig: error: "):]


def _api_door(path: Path) -> tuple[str, object]:
    import warnings

    import kneerig
    from kneerig.errors import KneerigError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return "doc", json.loads(json.dumps(kneerig.identify(path).to_dict()))
    except KneerigError as error:
        return "refused", str(error)


def _batch_door(path: Path, out: Path) -> tuple[str, object]:
    code, _, _ = cli("batch", "identify", path, "--out", out, "--executor", "serial", "--no-progress")
    stem = path.stem
    if code == 0:
        return "doc", json.loads((out / f"{stem}.json").read_text())
    assert code == 1 and not (out / f"{stem}.json").exists()
    return "refused", (out / f"{stem}.error").read_text().strip()


def _doors(path: Path, tmp: Path) -> list[tuple[str, object]]:
    return [_cli_door(path), _api_door(path), _batch_door(path, tmp / f"batch_{path.stem}")]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("doors")
    folders = fx.write_trial_set(root / "trials", fx.FixtureKnee(), noise=True, seed=3,
                                 hold_s=1.0, ramp_s=0.3)
    out = root / "imported.mcap"
    code, _, err = cli("import", "simvitro", *folders, "--out", out)
    assert code == 0, err
    return out


def test_simulated_recording_same_document_from_every_door(tmp_path):
    results = _doors(REC, tmp_path)
    assert [kind for kind, _ in results] == ["doc"] * 3
    cli_doc, api_doc, batch_doc = (doc for _, doc in results)
    assert cli_doc == api_doc == batch_doc
    assert cli_doc["format"] == "kneerig.stiffness_result.v1"
    assert cli_doc["provenance"]["input_file"] == str(REC)


def test_imported_recording_same_laxity_document_from_every_door(imported, tmp_path):
    results = _doors(imported, tmp_path)
    assert [kind for kind, _ in results] == ["doc"] * 3
    cli_doc, api_doc, batch_doc = (doc for _, doc in results)
    assert cli_doc == api_doc == batch_doc
    assert cli_doc["reduction"] == "laxity"
    assert [round(e["flexion_deg"]) for e in cli_doc["flexion"]] == list(fx.FLEXIONS_DEG)


def test_cut_off_recording_same_refusal_from_every_door(tmp_path):
    data = REC.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])  # inside the acl_cut series
    results = _doors(cut, tmp_path)
    assert [kind for kind, _ in results] == ["refused"] * 3
    messages = {msg for _, msg in results}
    assert len(messages) == 1
    (msg,) = messages
    assert "acl_cut" in msg and "truncated" in msg


def test_cut_off_imported_recording_same_refusal_from_every_door(imported, tmp_path):
    # known as an imported recording by its session record, refused by the laxity reader the
    # same way whichever door it came through (not by the volts reduction's calibration check)
    data = imported.read_bytes()
    cut = tmp_path / "imported_cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    results = _doors(cut, tmp_path)
    assert [kind for kind, _ in results] == ["refused"] * 3
    assert len({msg for _, msg in results}) == 1
    msg = results[0][1]
    assert "cut-off" in msg and "calibration" not in msg


def test_a_calibration_on_an_imported_recording_is_the_same_refusal(imported, tmp_path):
    import kneerig
    from kneerig.errors import BadInputError

    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    code, _, err = cli("identify", imported, "--calibration", cal)
    line = one_line_error(err)
    with pytest.raises(BadInputError) as api:
        kneerig.identify(imported, calibration=cal)
    assert code == 2 and line == f"kneerig: error: {api.value}"
    assert "does not apply to an imported simVITRO recording" in line


# Run in a process of its own: an audit hook cannot be removed once added. One process counts
# the opens of every case (each case its own recording, so one case's opens are not another's).
_COUNT_OPENS = r"""
import json, os, sys, warnings
opened = []
def hook(event, args):
    if event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
        opened.append(os.path.realpath(os.fsdecode(args[0])))
sys.addaudithook(hook)
import kneerig
from kneerig.cli import main
from kneerig.errors import KneerigError
warnings.simplefilter("ignore")
cases = json.loads(sys.argv[1])
result = {}
for which, (path, out) in cases.items():
    counts = {}
    def door(name, call):
        del opened[:]
        try:
            call()
        except KneerigError:
            pass
        counts[name] = opened.count(os.path.realpath(path))
    door("cli", lambda: main(["identify", path, "--json"]))
    door("api", lambda: kneerig.identify(path))
    door("batch", lambda: main(["batch", "identify", path, "--out", out, "--executor", "serial",
                                "--no-progress"]))
    result[which] = counts
print(json.dumps(result))
"""

DOOR_CASES = ["simulated", "imported", "cut_off"]


@pytest.fixture(scope="module")
def opens_per_door(imported, tmp_path_factory) -> dict:
    """{case: {door: times the case's recording was opened}}, counted in one fresh process."""
    import subprocess
    import sys

    d = tmp_path_factory.mktemp("opens")
    cut = d / "cut.mcap"
    cut.write_bytes(REC.read_bytes()[: int(REC.stat().st_size * 0.7)])
    paths = {"simulated": REC, "imported": imported, "cut_off": cut}
    cases = {which: (str(paths[which]), str(d / f"batch_{which}")) for which in DOOR_CASES}
    proc = subprocess.run([sys.executable, "-c", _COUNT_OPENS, json.dumps(cases)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("which", DOOR_CASES)
def test_every_door_opens_the_recording_once(which, opens_per_door):
    counts = opens_per_door[which]
    assert counts == {"cli": 1, "api": 1, "batch": 1}, counts


# --------------------------------------------------------------------------------------------
# simulate: the command, the API and a cohort's members record through one library entry
# --------------------------------------------------------------------------------------------
SIM = {"rate_hz": 20.0, "settle_s": 1.0, "baseline_s": 0.5, "hold_s": 1.0, "recovery_s": 0.5,
       "repeats": 1, "seed": 7}
SIM_ARGS = ["--rate", "20", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1",
            "--recovery-s", "0.5", "--repeats", "1", "--seed", "7"]


def _record_calls(monkeypatch) -> list[tuple[str, object]]:
    """Every call of :func:`recordings.session.record_simulation` (its ``out`` and options)."""
    from recordings import session

    calls, real = [], session.record_simulation

    def spy(out, opts, **kw):
        entry = [str(out), opts]
        calls.append(entry)
        if not callable(opts):
            return real(out, opts, **kw)

        def read():  # options read by the entry (after its check of out): recorded as read
            entry[1] = opts()
            return entry[1]

        return real(out, read, **kw)

    monkeypatch.setattr(session, "record_simulation", spy)
    return calls


def test_simulate_command_and_api_record_through_one_entry_the_same_bytes(tmp_path, monkeypatch,
                                                                          capsys):
    import kneerig

    calls = _record_calls(monkeypatch)
    cli_out, api_out = tmp_path / "cli.mcap", tmp_path / "api.mcap"
    code, _out, err = cli("simulate", "--out", cli_out, *SIM_ARGS)
    assert code == 0, err
    capsys.readouterr()
    rec = kneerig.simulate(api_out, **SIM)
    assert capsys.readouterr() == ("", "")
    assert [out for out, _ in calls] == [str(cli_out), str(api_out)]
    assert calls[0][1] == calls[1][1]  # the same SimulationOptions from both doors
    assert cli_out.read_bytes() == api_out.read_bytes()
    assert rec.truth is not None
    # the command says what it wrote, in one line (samples counted by kneerig's reader, the
    # duration at 20 Hz); the API says nothing and returns it
    n = {t: v.shape[0] for t, v in samples_of(cli_out).items()}
    assert len(set(n.values())) == 1, n
    n = n.popitem()[1]
    assert err.strip().splitlines() == [
        f"wrote {cli_out}: {n / 20:.1f} s, {cli_out.stat().st_size / 1e6:.1f} MB, "
        f"{n} samples per stream, {len(rec.events)} events"]


def test_each_cohort_member_is_recorded_by_the_same_entry(tmp_path, monkeypatch):
    from acquisition.cohort import draw_cohort, recording_seed

    calls = _record_calls(monkeypatch)
    code, _out, err = cli("simulate-cohort", "--n", "2", "--seed", "3", "--out", tmp_path / "c",
                          "--rate", "20", "--settle-s", "1")
    assert code == 0, err
    assert len(calls) == 2
    for i, ((out, opts), doc) in enumerate(zip(calls, draw_cohort(2, seed=3))):
        assert Path(out).name == f"{doc['specimen_id']}.mcap"
        assert opts.seed == recording_seed(3, i) and opts.rate_hz == 20.0
        assert opts.specimen.specimen_id == doc["specimen_id"]
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == sorted(
        f"{doc['specimen_id']}.mcap" for doc in draw_cohort(2, seed=3))


def test_no_library_module_calls_a_command_handler():
    """A command's handler (``run_*`` of a ``*cli`` module) is a door: only the command line
    calls it. The API and the stages call the library entries the handlers call."""
    import ast
    import re

    from tests.helpers import SOURCE_PACKAGES

    found = []
    for pkg in SOURCE_PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            if path.name.endswith("cli.py"):
                continue
            text = path.read_text(encoding="utf-8")
            if not re.search(r"\brun_\w+\(", text):  # calls nothing named run_*: nothing to parse
                continue
            tree = ast.parse(text)
            handlers = {alias.asname or alias.name for node in ast.walk(tree)
                        if isinstance(node, ast.ImportFrom) and (node.module or "").endswith("cli")
                        for alias in node.names if alias.name.startswith("run_")}
            cli_modules = {alias.asname or alias.name.rsplit(".", 1)[-1]
                           for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
                           for alias in node.names if alias.name.endswith("cli")}
            for node in ast.walk(tree):
                if not isinstance(node, ast.Call):
                    continue
                f = node.func
                if isinstance(f, ast.Name) and f.id in handlers:
                    found.append(f"{path.relative_to(REPO)}:{node.lineno} {f.id}")
                elif (isinstance(f, ast.Attribute) and f.attr.startswith("run_")
                      and isinstance(f.value, ast.Name) and f.value.id in cli_modules):
                    found.append(f"{path.relative_to(REPO)}:{node.lineno} {f.value.id}.{f.attr}")
    assert not found, found


def test_stage_modules_import_nothing_from_a_command_line_module():
    """A stage's library modules (``acquisition/``, ``recordings/``, ``reduction/``,
    ``knee_model/``) take nothing from a command-line module (``*cli.py``): what a command and
    another door share is library code, in a module named after what it does. (The front door,
    ``kneerig/``, builds the API's options from the commands' parsers.)"""
    import ast

    found = []
    for pkg in ("acquisition", "recordings", "reduction", "knee_model"):
        for path in sorted((REPO / pkg).rglob("*.py")):
            if path.name.endswith("cli.py"):
                continue
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ImportFrom):
                    names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
                elif isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                else:
                    continue
                hits = [n for n in names if n.rsplit(".", 1)[-1].endswith("cli")
                        and n.split(".", 1)[0] in ("acquisition", "recordings", "reduction",
                                                   "knee_model", "kneerig")]
                if hits:
                    found.append(f"{path.relative_to(REPO)}:{node.lineno} {hits[0]}")
    assert not found, found


def test_import_command_and_api_write_the_same_recording_and_warnings(tmp_path):
    """``kneerig import simvitro`` and :func:`kneerig.import_simvitro` call one library entry:
    the same bytes, and the same warnings (a trial copied under another name, imported once)
    on stderr from the command and as Python warnings from the API."""
    import shutil
    import warnings

    import kneerig

    knee = fx.FixtureKnee()
    folders = [fx.write_trial(tmp_path / "trials", f"{k:03d}_{prot}_30", knee, 30.0, prot,
                              hold_s=0.8, ramp_s=0.2)[0] for k, prot in enumerate(("AP", "IE"))]
    copy = shutil.copytree(folders[0], tmp_path / "trials" / "copy_of_the_first")
    given = [*map(str, folders), str(copy)]
    code, out, err = cli("import", "simvitro", *given, "--out", tmp_path / "cli.mcap")
    assert code == 0, err
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = kneerig.import_simvitro(given, tmp_path / "api.mcap")
    assert (tmp_path / "cli.mcap").read_bytes() == (tmp_path / "api.mcap").read_bytes()
    lines = [line[len("kneerig: warning: "):] for line in err.splitlines()
             if line.startswith("kneerig: warning: ")]
    assert [str(w.message) for w in caught] == lines and len(lines) == 1
    assert "has the same content as" in lines[0] and str(copy) in lines[0]
    assert out.startswith(f"wrote {tmp_path / 'cli.mcap'}: 2 trial(s)")
    assert rec.kind == kneerig.open_recording(tmp_path / "cli.mcap").kind


def test_a_refused_session_shows_no_progress_and_a_recorded_one_plans_every_sample(tmp_path):
    from acquisition.options import SimulationOptions
    from acquisition.protocol import ProtocolPlan
    from kneerig.errors import OutputExistsError
    from recordings.session import record_simulation

    opts = SimulationOptions(rate_hz=20.0, plan=ProtocolPlan(settle_s=1.0, baseline_s=0.5, hold_s=1.0,
                                                             recovery_s=0.5, repeats=1))
    totals, steps = [], []

    def progress(total):
        totals.append(total)
        return steps.append

    old = tmp_path / "old.mcap"
    old.write_bytes(b"kept\n")
    with pytest.raises(OutputExistsError):
        record_simulation(str(old), opts, progress=progress)
    assert totals == [] and old.read_bytes() == b"kept\n"
    done = record_simulation(str(tmp_path / "new.mcap"), opts, progress=progress)
    n = {t: v.shape[0] for t, v in samples_of(tmp_path / "new.mcap").items()}
    assert totals == [done.n_samples] == [sum(steps)] == sorted(set(n.values()))


def test_the_api_reads_no_option_file_that_is_its_output(tmp_path):
    import kneerig
    from kneerig.errors import BadInputError

    rec = tmp_path / "a.mcap"
    code, _out, err = cli("simulate", "--out", rec, *SIM_ARGS)
    assert code == 0, err
    before = rec.read_bytes()
    for key in ("specimen", "calibration"):
        with pytest.raises(BadInputError, match="never writes over its input"):
            kneerig.simulate(rec, **{key: rec}, force=True, **SIM)
    assert rec.read_bytes() == before


def test_the_api_says_where_a_stopped_session_left_its_recording(tmp_path, monkeypatch):
    import signal

    import kneerig
    from kneerig.errors import KneerigError
    from recordings import session

    out = tmp_path / "a.mcap"
    stopped = session.RecordedSession(out=str(out), path=str(tmp_path / "a.partial.mcap"),
                                      status="aborted", signal=signal.SIGINT, n_samples=40,
                                      rate_hz=20.0, n_events=3)
    monkeypatch.setattr(session, "record_simulation", lambda *a, **kw: stopped)
    with pytest.raises(KneerigError) as caught:
        kneerig.simulate(out, **SIM)
    assert str(caught.value) == (f"simulate aborted by signal 2; {out} was kept unchanged; the new "
                                 f"recording (40 samples, finished cleanly) is {tmp_path / 'a.partial.mcap'}")
    assert stopped.exit_code == 130


def test_the_api_warns_of_an_option_that_changes_nothing_and_runs_off_the_main_thread(tmp_path, capsys):
    import threading
    import warnings

    import kneerig

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kneerig.simulate(tmp_path / "w.mcap", noise="none", nonlinearity=0.1, **SIM)
    assert [str(w.message) for w in caught if "nonlinearity" in str(w.message)] == [
        "--nonlinearity 0.1 has no effect with --noise none (the noise-free linkage is linear); "
        "use --noise paper to simulate it"]
    assert capsys.readouterr().err == ""
    # a notebook's worker thread: no signal handler there, and nothing left locked
    got = []
    t = threading.Thread(target=lambda: got.append(kneerig.simulate(tmp_path / "t.mcap", **SIM)))
    t.start()
    t.join(120)
    assert len(got) == 1 and got[0].truth is not None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.mcap", "w.mcap"]


def test_the_import_api_refuses_an_existing_output_before_reading_a_trial(tmp_path, monkeypatch):
    import kneerig
    from kneerig.errors import OutputExistsError
    from recordings import simvitro

    folder = fx.write_trial(tmp_path / "trials", "000_AP_30", fx.FixtureKnee(), 30.0, "AP",
                            hold_s=0.8, ramp_s=0.2)[0]
    old = tmp_path / "old.mcap"
    old.write_bytes(b"kept\n")

    def no_reading(*a, **kw):
        raise AssertionError("a trial was read before the output was checked")

    monkeypatch.setattr(simvitro, "read_trial", no_reading)
    with pytest.raises(OutputExistsError):
        kneerig.import_simvitro([folder], old)
    assert old.read_bytes() == b"kept\n"


@pytest.mark.parametrize("case", ["side not recorded", "shift longer than the trial"])
def test_import_option_errors_name_the_field_in_the_api_and_the_flag_on_the_command_line(
        tmp_path, case):
    """The import's library raises :class:`kneerig.errors.OptionError` with the option's field
    (``side``, ``shift_ms``): the API's message names the keyword, the command's the flag, and
    nothing is written by either."""
    import kneerig
    from kneerig.errors import OptionError

    if case == "side not recorded":  # no Setup.cfg: the side must be given
        folder, _ = fx.write_trial(tmp_path / "trials", "t", fx.FixtureKnee(), 30.0, "AP",
                                   setup=None)
        options, field, flag = {}, "side", "--side"
    else:  # a short trial: 6 holds of 0.5 s
        folder, _ = fx.write_trial(tmp_path / "trials", "t", fx.FixtureKnee(), 30.0, "AP",
                                   hold_s=0.5, ramp_s=0.2)
        options, field, flag = {"shift_ms": 9999.0}, "shift_ms", "--shift-ms"
    with pytest.raises(OptionError) as raised:
        kneerig.import_simvitro([folder], tmp_path / "api.mcap", **options)
    assert raised.value.field == field and str(raised.value).startswith(f"{field} ")
    argv = [f"--{k.replace('_', '-')}={v:g}" for k, v in options.items()]
    code, _out, err = cli("import", "simvitro", str(folder), "--out", str(tmp_path / "cli.mcap"),
                          *argv)
    line = one_line_error(err)
    assert code == 2 and f"error: {flag} {raised.value.problem}" in line, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trials"]
