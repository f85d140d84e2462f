"""One output path for every command (kneerig.outputs): no input, device or concurrent writer is
ever written over; failing, interrupted and killed commands leave every old file as it was.

Every case checks the exit code, the one stderr line, and the SHA-256 of every input and
pre-existing output. Refusals run in-process (``kneerig.cli.main``); signals, kills, concurrent
writers and file-size limits in real processes of the console script (``kneerig.testing.start``;
the interpreter's own exit is the point of the stale-interrupt-flag case).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import stat
import subprocess
import time
from pathlib import Path

import pytest

from kneerig.cli import Terminated, main
from kneerig.outputs import OutputTransaction, partial_path
from kneerig.testing import run, start
from tests.helpers import stop_when

REPO = Path(__file__).resolve().parents[1]
REFERENCE_REC = REPO / "recordings" / "loch1992_reference.mcap"
KNEE_JSON = REPO.parent / "shared" / "reference" / "loch1992.json"
TINY = ["--rate", "100", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
        "--recovery-s", "0.5", "--repeats", "1", "--loads", "0,5", "--series", "intact"]


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def cli(capsys, *args: str) -> tuple[int, list[str]]:
    capsys.readouterr()
    code = main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def refused(capsys, args, match: str, code: int = 2) -> None:
    rc, err = cli(capsys, *args)
    assert rc == code and len(err) == 1 and match in err[0], (rc, err)
    assert "Traceback" not in "".join(err)


def listing(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir()}


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Path:
    """A 6-s, 100 Hz recording (read-only for the tests: copy it to modify)."""
    path = tmp_path_factory.mktemp("tiny") / "tiny.mcap"
    assert main(["simulate", "--out", str(path), *TINY]) == 0
    return path


@pytest.fixture()
def work(tmp_path, tiny) -> dict[str, Path]:
    """Inputs of every command in ``tmp_path``: a recording, a knee JSON, an existing output."""
    rec = tmp_path / "rec.mcap"
    shutil.copyfile(tiny, rec)
    knee = tmp_path / "knee.json"
    shutil.copyfile(KNEE_JSON, knee)
    old = tmp_path / "old.out"
    old.write_bytes(b"an existing output\n")
    return {"rec": rec, "knee": knee, "old": old}


# (command line with {OUT}, the input it reads as {IN}): one per writing option
def commands(w: dict[str, Path]) -> list[tuple[str, list[str], Path]]:
    rec, knee = w["rec"], w["knee"]
    return [
        ("identify --out", ["identify", rec, "--out", "{OUT}"], rec),
        ("identify --rerun", ["identify", rec, "--rerun", "{OUT}"], rec),
        ("replay --save", ["replay", rec, "--save", "{OUT}"], rec),
        ("follow --save", ["follow", rec, "--save", "{OUT}"], rec),
        ("recover --out", ["recover", rec, "--out", "{OUT}"], rec),
        ("simulate --out", ["simulate", "--specimen", knee, *TINY, "--out", "{OUT}"], knee),
        ("model sweep --csv", ["model", "sweep", "acl_stiffness", "0", "10", "3",
                               "--stiffness", knee, "--csv", "{OUT}"], knee),
        ("model cases --rerun", ["model", "cases", "--stiffness", knee, "--rerun", "{OUT}"], knee),
        ("model predict --rerun", ["model", "predict", "--fx", "10", "--stiffness", knee,
                                   "--rerun", "{OUT}"], knee),
    ]


def with_out(args: list, out: Path | str, *extra: str) -> list[str]:
    return [str(out) if a == "{OUT}" else str(a) for a in args] + list(extra)


def test_input_as_output_refused_same_path_symlink_hardlink(capsys, work, tmp_path):
    hashes = {k: sha(p) for k, p in work.items()}
    for name, args, inp in commands(work):
        link = tmp_path / f"link-{inp.name}"
        hard = tmp_path / f"hard-{inp.name}"
        if not link.exists():
            link.symlink_to(inp.name)
            os.link(inp, hard)
        refused(capsys, with_out(args, inp, "--force"), "kneerig never writes over its input")
        refused(capsys, with_out(args, link, "--force"), "(through a symbolic link)")
        refused(capsys, with_out(args, hard, "--force"), "is the input")
        # the input read through a link, the output its real path
        if inp == work["rec"]:
            via_link = [str(link) if a == inp else a for a in args]
            refused(capsys, with_out(via_link, inp, "--force"), "is the input")
    assert {k: sha(p) for k, p in work.items()} == hashes
    assert all(os.lstat(tmp_path / f"hard-{p.name}").st_nlink == 2
               for p in (work["rec"], work["knee"]))
    assert not [n for n in listing(tmp_path) if n.startswith(".")]  # no temp or lock file


def test_existing_output_needs_force(capsys, work, tmp_path):
    old = work["old"]
    hashes = {k: sha(p) for k, p in work.items()}
    for name, args, _inp in commands(work):
        opt = with_out(args, old)[with_out(args, old).index(str(old)) - 1]
        refused(capsys, with_out(args, old), f"{opt} {old} exists (use --force to overwrite)")
    assert {k: sha(p) for k, p in work.items()} == hashes
    assert listing(tmp_path) == {"rec.mcap", "knee.json", "old.out"}


def test_not_a_regular_file_refused(capsys, work, tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    directory = tmp_path / "dir"
    directory.mkdir()
    dangling = tmp_path / "dangling.out"
    dangling.symlink_to(tmp_path / "nowhere")
    # a character device like /dev/null, made here: no test aims a write at a system path
    device = tmp_path / "null"
    try:
        os.mknod(device, 0o600 | stat.S_IFCHR, os.makedev(1, 3))
    except PermissionError:
        device = None  # not root: the FIFO stands for every file that is not regular
    hashes = {k: sha(p) for k, p in work.items()}
    for name, args, _inp in commands(work):
        refused(capsys, with_out(args, fifo, "--force"), "is a FIFO, not a regular file")
        refused(capsys, with_out(args, directory, "--force"), "is a directory")
        refused(capsys, with_out(args, dangling, "--force"), "is a symbolic link")
        if device is not None:
            refused(capsys, with_out(args, device, "--force"),
                    f"{device} is a character device, not a regular file")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and list(directory.iterdir()) == []
    assert device is None or stat.S_ISCHR(os.lstat(device).st_mode)
    assert os.path.islink(dangling) and not (tmp_path / "nowhere").exists()
    assert {k: sha(p) for k, p in work.items()} == hashes


def test_busy_output_second_writer_fails_at_once(capsys, work, tmp_path):
    target = tmp_path / "busy.out"
    target.write_bytes(b"being written\n")
    before = sha(target)
    holder = OutputTransaction(force=True)
    staged = holder.path("--out", target)  # another writer (here: this test) holds the lock
    try:
        for name, args, _inp in commands(work):
            t0 = time.monotonic()
            refused(capsys, with_out(args, target, "--force"),
                    f"{target} is being written by another kneerig process")
            assert time.monotonic() - t0 < 5
    finally:
        holder.close()
    assert sha(target) == before and not os.path.exists(staged)
    assert listing(tmp_path) == {"rec.mcap", "knee.json", "old.out", "busy.out"}


def test_two_outputs_one_path_refused(capsys, work, tmp_path):
    out = tmp_path / "same"
    refused(capsys, ["identify", work["rec"], "--out", out, "--rerun", out],
            "is also the output of --out")
    assert not out.exists()


def test_modes_follow_umask_for_every_output(capsys, work, tmp_path):
    rec, knee = work["rec"], work["knee"]
    outs = tmp_path / "outs"
    outs.mkdir()
    runs = [["identify", REFERENCE_REC, "--out", outs / "k.json", "--rerun", outs / "k.rrd"],
            ["replay", rec, "--save", outs / "r.rrd"],
            ["recover", rec, "--out", outs / "fixed.mcap"],
            ["simulate", *TINY, "--out", outs / "s.mcap"],
            ["model", "sweep", "acl_stiffness", "0", "10", "3", "--stiffness", knee,
             "--csv", outs / "w.csv", "--rerun", outs / "w.rrd"],
            ["model", "cases", "--rerun", outs / "c.rrd"],
            ["model", "predict", "--fx", "10", "--rerun", outs / "p.rrd"]]
    old_mask = os.umask(0o027)
    try:
        for args in runs:
            rc, err = cli(capsys, *args)
            assert rc == 0, err
    finally:
        os.umask(old_mask)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in outs.iterdir()}
    assert modes == {n: 0o640 for n in ("k.json", "k.rrd", "r.rrd", "fixed.mcap", "s.mcap",
                                        "w.csv", "w.rrd", "c.rrd", "p.rrd")}
    # and 0644 under the usual umask, for a replaced file too (csv used to be 0600)
    old_mask = os.umask(0o022)
    try:
        assert cli(capsys, "model", "sweep", "acl_stiffness", "0", "10", "3", "--csv",
                   outs / "w.csv", "--force")[0] == 0
    finally:
        os.umask(old_mask)
    assert stat.S_IMODE((outs / "w.csv").stat().st_mode) == 0o644


def _fsize_limit(limit: int) -> dict[int, tuple[int, int]]:
    """The child's file-size limit (writes beyond it fail with EFBIG; Python ignores SIGXFSZ)."""
    import resource

    return {resource.RLIMIT_FSIZE: (limit, limit)}


def test_failing_second_output_leaves_first_untouched(tmp_path):
    """identify --out exist.json --force --rerun x.rrd where the .rrd cannot be written (the
    file-size limit stands in for a full disk): exit 2, one line, exist.json as it was."""
    rec = tmp_path / "ref.mcap"
    shutil.copyfile(REFERENCE_REC, rec)
    exist = tmp_path / "exist.json"
    exist.write_text('{"kept": true}\n')
    hashes = {p: sha(p) for p in (rec, exist)}
    proc = start("identify", rec, "--out", exist, "--force", "--rerun", tmp_path / "x.rrd",
                  rlimits=_fsize_limit(200_000))
    _out, err = proc.communicate(timeout=120)
    lines = err.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, err
    assert f"--rerun {tmp_path / 'x.rrd'}: cannot write" in lines[0] and "nothing was replaced" in lines[0]
    assert {p: sha(p) for p in hashes} == hashes
    assert listing(tmp_path) == {"ref.mcap", "exist.json"}


def _stop_when_staged(proc: subprocess.Popen, directory: Path, timeout: float = 60.0) -> None:
    """Wait for the command's temporary file, then freeze the command (SIGSTOP) mid-write."""
    stop_when(proc, lambda: any(n.endswith(".part") for n in listing(directory)),
              timeout=timeout, what="no temporary file appeared")


@pytest.mark.parametrize("sig, code, line", [(signal.SIGTERM, 143, "kneerig: terminated"),
                                              (signal.SIGINT, 130, "kneerig: interrupted")])
def test_signal_mid_write_leaves_no_temporary_file(tmp_path, sig, code, line):
    _signal_mid_write(tmp_path, sig, code, line, start=start)


# registered first, so the last exit handler to run: the flag is set whatever ran before it
_STALE_FLAG = """import atexit, ctypes
atexit.register(lambda: setattr(
    ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt"), "value", 1))
"""


@pytest.mark.skipif(not hasattr(__import__("ctypes").pythonapi, "_Py_UnhandledKeyboardInterrupt"),
                    reason="CPython without the 3.11 unhandled-KeyboardInterrupt flag")
def test_sigint_exit_code_survives_cpythons_stale_interrupt_flag(tmp_path):
    """CI saw `replay` exit by SIGINT (-2) after printing "interrupted": Ctrl-C inside a nested
    PyRun_* call of an import leaves CPython's flag set, and ``python -m`` then kills itself. Here
    a sitecustomize sets the flag at exit, so the old ``sys.exit(main())`` failed every time."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_STALE_FLAG)
    work = tmp_path / "work"
    work.mkdir()
    _signal_mid_write(work, signal.SIGINT, 130, "kneerig: interrupted", start=start,
                      env={**os.environ, "PYTHONPATH": str(site)})


def _signal_mid_write(tmp_path, sig, code, line, *, start, **kw):
    rec = tmp_path / "ref.mcap"
    shutil.copyfile(REFERENCE_REC, rec)
    old = tmp_path / "old.rrd"
    old.write_bytes(b"old replay\n")
    hashes = {p: sha(p) for p in (rec, old)}
    proc = start("replay", rec, "--save", old, "--force", **kw)
    _stop_when_staged(proc, tmp_path)
    assert any(n.endswith(".lock") for n in listing(tmp_path))
    proc.send_signal(sig)
    proc.send_signal(signal.SIGCONT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == code and err.strip().splitlines() == [line], err
    assert {p: sha(p) for p in hashes} == hashes
    assert listing(tmp_path) == {"ref.mcap", "old.rrd"}


def test_sigterm_mid_recover_and_identify_leaves_nothing(tmp_path):
    rec = tmp_path / "ref.mcap"
    shutil.copyfile(REFERENCE_REC, rec)
    before = sha(rec)
    for args in (["recover", rec, "--out", tmp_path / "fixed.mcap"],
                 ["identify", rec, "--out", tmp_path / "k.json", "--rerun", tmp_path / "k.rrd"]):
        proc = start(*args)
        _stop_when_staged(proc, tmp_path)
        proc.send_signal(signal.SIGTERM)
        proc.send_signal(signal.SIGCONT)
        _out, err = proc.communicate(timeout=60)
        assert proc.returncode == 143 and err.strip().splitlines() == ["kneerig: terminated"], err
        assert listing(tmp_path) == {"ref.mcap"}
    assert sha(rec) == before


def _wait_for(path: Path, proc: subprocess.Popen, *, lines: int = 1, timeout: float = 30.0) -> None:
    log = Path(f"{path}.flushlog")
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if log.exists() and len(log.read_text().splitlines()) >= lines:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError(f"{log}: no {lines} flushes")


def test_simulate_force_sigkill_keeps_old_and_partial_readable(tmp_path, tiny):
    from recordings.reader import RecordingReader

    out = tmp_path / "session.mcap"
    shutil.copyfile(tiny, out)
    before = sha(out)
    partial = Path(partial_path(out))
    assert partial.name == "session.partial.mcap"
    proc = start("simulate", "--out", out, "--force", "--realtime", "--speed", "4", *TINY)
    try:
        _wait_for(partial, proc, lines=2)  # the start flush and the one at 2 s (0.5 s paced)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert sha(out) == before  # the old recording is intact ...
    reader = RecordingReader(partial)  # ... and the new one is readable up to its last flush
    n = sum(1 for _ in reader)
    assert n > 0 and not reader.report.complete
    # the partial recording is never written over, not even with --force (a refusal: in-process)
    rc = run("simulate", "--out", out, "--force", *TINY)
    lines = rc.stderr.strip().splitlines()
    assert rc.returncode == 2 and len(lines) == 1 and f"{partial} exists" in lines[0], rc.stderr
    assert sha(out) == before


def test_simulate_force_concurrent_and_aborted(tmp_path, tiny):
    """Two `simulate --out same.mcap --force`: the second fails at once with one line; the first,
    stopped by SIGTERM, keeps the old recording and leaves the new one (aborted) beside it."""
    from recordings.reader import RecordingReader

    out = tmp_path / "same.mcap"
    shutil.copyfile(tiny, out)
    before = sha(out)
    partial = Path(partial_path(out))
    first = start("simulate", "--out", out, "--force", "--realtime", *TINY)
    try:
        _wait_for(partial, first)
        # the second writer is this process: another process than the first, as a second
        # user's would be (the lock is the file system's, not the interpreter's)
        second = run("simulate", "--out", out, "--force", *TINY)
        assert second.returncode == 2
        assert second.stderr.strip().splitlines() == [
            f"kneerig: error: --out {out} is being written by another kneerig process"]
    finally:
        first.send_signal(signal.SIGTERM)
        _o, err = first.communicate(timeout=30)
    lines = err.strip().splitlines()
    assert first.returncode == 143 and len(lines) == 1, err  # SIGTERM
    assert f"{out} was kept unchanged" in lines[0] and str(partial) in lines[0]
    assert sha(out) == before
    reader = RecordingReader(partial)
    for _ in reader:
        pass
    assert reader.report.session_end is not None and reader.report.session_end.status == "aborted"
    assert listing(tmp_path) == {"same.mcap", "same.partial.mcap"}


def test_simulate_force_completed_replaces(capsys, tmp_path, tiny):
    out = tmp_path / "s.mcap"
    out.write_bytes(b"old\n")
    rc, err = cli(capsys, "simulate", "--out", out, "--force", *TINY, "--seed", "1")
    assert rc == 0, err
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n" and listing(tmp_path) == {"s.mcap"}


def test_outputs_commit_together_or_not_at_all(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    b.write_text("old b")
    with pytest.raises(RuntimeError):
        with OutputTransaction(force=True) as tx:
            tx.write_text("--a", a, "new a")
            tx.write_text("--b", b, "new b")
            raise RuntimeError("the command failed after writing both")
    assert not a.exists() and b.read_text() == "old b" and listing(tmp_path) == {"b"}
    with OutputTransaction(force=True) as tx:
        tx.write_text("--a", a, "new a")
        tx.write_text("--b", b, "new b")
    assert (a.read_text(), b.read_text()) == ("new a", "new b") and listing(tmp_path) == {"a", "b"}


def test_file_created_meanwhile_is_kept_without_force(tmp_path):
    from kneerig.errors import OutputExistsError

    out = tmp_path / "new.json"
    tx = OutputTransaction(force=False)
    tx.write_text("--out", out, "kneerig's")
    out.write_text("another program's")  # appears between the check and the move
    with pytest.raises(OutputExistsError, match="created by another program"):
        tx.commit()
    assert out.read_text() == "another program's" and listing(tmp_path) == {"new.json"}


def test_an_interrupt_between_staging_and_cleanup_leaves_nothing(tmp_path, monkeypatch, capsys):
    """CI saw SIGTERM mid-recover leave .fixed.mcap.XXXX.part and its .lock: the signal landed
    after the temporary file was staged and before recover's try/finally. Here the interrupt is
    raised at exactly that point (the first thing recover builds after staging); the command
    line closes what the command left open."""
    import recordings.recover as recover_mod

    rec = tmp_path / "ref.mcap"
    shutil.copyfile(REFERENCE_REC, rec)

    def interrupted():
        assert any(n.endswith(".part") for n in listing(tmp_path))  # staged already
        raise KeyboardInterrupt

    monkeypatch.setattr(recover_mod, "WalkState", interrupted)
    assert main(["recover", str(rec), "--out", str(tmp_path / "fixed.mcap")]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["kneerig: interrupted"]
    assert listing(tmp_path) == {"ref.mcap"}


@pytest.mark.parametrize("sig, stop", [(signal.SIGINT, KeyboardInterrupt),
                                       (signal.SIGTERM, Terminated)])
@pytest.mark.parametrize("moment", ["lock file created", "temporary file created"])
def test_a_signal_the_instant_a_file_is_created_leaves_nothing(tmp_path, monkeypatch, sig, stop,
                                                               moment):
    """CI saw SIGTERM mid-replay leave .old.rrd.XXXX.part and mid-identify .k.rrd.lock: the
    signal landed after the file was created and before the transaction had recorded it
    (``tempfile.mkstemp`` and ``os.open`` return first). Here the signal is raised at exactly that
    instant, with the command line's own SIGTERM handler: the command stops with its exception,
    nothing is left, and both handlers are back in place afterwards."""
    import tempfile

    import kneerig.cli as cli_mod
    from kneerig import outputs

    real_open, real_mkstemp = os.open, tempfile.mkstemp
    raised = []

    def signal_now():
        raised.append(sig)
        signal.raise_signal(sig)  # its Python handler runs at the next bytecode boundary

    def open_then_signal(path, *args, **kw):
        fd = real_open(path, *args, **kw)
        if moment == "lock file created" and os.fspath(path).endswith(".lock") and not raised:
            signal_now()
        return fd

    def mkstemp_then_signal(*args, **kw):
        made = real_mkstemp(*args, **kw)
        if moment == "temporary file created" and not raised:
            signal_now()
        return made

    # what earlier tests of this process left open is not this transaction's to close
    open_before = outputs.open_transactions()
    monkeypatch.setattr(os, "open", open_then_signal)
    monkeypatch.setattr(tempfile, "mkstemp", mkstemp_then_signal)
    old_term = signal.signal(signal.SIGTERM, cli_mod._on_sigterm)
    try:
        with pytest.raises(stop):
            with OutputTransaction(inputs=[], force=False) as tx:
                tx.write_text("--out", tmp_path / "k.json", "{}\n")
        assert raised == [sig]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert signal.getsignal(signal.SIGTERM) in (cli_mod._on_sigterm, signal.SIG_IGN)
    finally:
        signal.signal(signal.SIGTERM, old_term)
    assert listing(tmp_path) == set() and outputs.open_transactions() == open_before


@pytest.mark.parametrize("sig, code, line", [(signal.SIGTERM, 143, "kneerig: terminated"),
                                              (signal.SIGINT, 130, "kneerig: interrupted")])
def test_a_signal_inside_a_weakref_callback_still_stops_the_command(tmp_path, monkeypatch, capsys,
                                                                    sig, code, line):
    """A signal that lands while a weakref callback runs (importlib's module-lock callback, say)
    raises its interrupt where Python prints "Exception ignored" and goes on. Here the signal is
    raised inside such a callback while the command works: it still ends as that signal (its one
    line, its exit status), nothing is written, and the hooks are back in place afterwards."""
    import sys
    import weakref

    import reduction.entry as entry

    rec = tmp_path / "ref.mcap"
    shutil.copyfile(REFERENCE_REC, rec)
    real, raised = entry.identify_any, []

    def callback(_ref):
        raised.append(sig)
        signal.raise_signal(sig)
        for _ in range(3):  # a bytecode boundary inside the callback: the handler runs here
            pass

    class Thing:
        pass

    def identify_with_a_signal_in_a_callback(*args, **kwargs):
        thing = Thing()
        ref = weakref.ref(thing, callback)  # noqa: F841 - alive until the object goes
        del thing
        return real(*args, **kwargs)

    monkeypatch.setattr(entry, "identify_any", identify_with_a_signal_in_a_callback)
    hook = sys.unraisablehook
    assert main(["identify", str(rec), "--out", str(tmp_path / "k.json")]) == code
    assert raised == [sig]
    assert capsys.readouterr().err.strip().splitlines() == [line]
    assert listing(tmp_path) == {"ref.mcap"}
    assert sys.unraisablehook is hook
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_temporary_file_left_by_sigkill_is_removed_by_the_next_writer(tmp_path, capsys):
    """SIGKILL leaves .NAME.XXXXXXXX.part (nothing can remove it then); the next command that
    holds NAME's lock removes it. Files that only look similar are left alone, and so is
    another target's temporary file."""
    out = tmp_path / "w.csv"
    victim = start("model", "sweep", "acl_stiffness", "0", "10", "200000", "--csv", out)
    _stop_when_staged(victim, tmp_path)
    victim.kill()
    victim.communicate(timeout=60)
    left = sorted(n for n in listing(tmp_path) if n.endswith(".part"))
    assert len(left) == 1 and left[0].startswith(".w.csv.")
    keep = [tmp_path / ".w.csv.notes.part", tmp_path / ".other.csv.abcd1234.part"]
    for p in keep:
        p.write_text("mine\n")
    assert cli(capsys, "model", "sweep", "acl_stiffness", "0", "10", "3", "--csv", out)[0] == 0
    names = listing(tmp_path)
    assert left[0] not in names and all(p.name in names for p in keep), names
    assert out.exists() and {n for n in names if n.endswith(".part")} == {p.name for p in keep}
