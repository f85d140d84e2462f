"""Adversarial cases of `kneerig import simvitro` (pipelined: reading, chunk threads) and
`kneerig laxity`: outputs onto inputs, late bad trials, garbage options, signals, a full disk,
two imports at once. Each ends in one line, the right exit code and nothing partial left."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
from pathlib import Path

import pytest

from bench import simvitro_fixture as fx
from bench.common import mount_tmpfs
from kneerig.testing import Process, run, start
from tests.helpers import cpu_ticks, has_open, stop_when
from kneerig.cli import main

SMALL = dict(hold_s=0.6, ramp_s=0.2)


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run_lines(*argv) -> tuple[int, list[str]]:
    """``kneerig ARGV`` in-process: (exit code, the lines of stderr)."""
    code, _out, err = run(*argv)
    return code, err.strip().splitlines()


def leftovers(directory: Path) -> list[str]:
    """Hidden files (locks, .part, .importing) anywhere under ``directory``."""
    return sorted(p.name for p in directory.rglob(".*"))


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    """Three small good trials, one bad (truncated TDMS), one left knee, one without commanded."""
    root = tmp_path_factory.mktemp("svtrust")
    knee = fx.FixtureKnee()
    good = [fx.write_trial(root, f"g{k}", knee, flex, prot, **SMALL)[0]
            for k, (flex, prot) in enumerate(((0.0, "AP"), (30.0, "VV"), (60.0, "IE")))]
    bad, _ = fx.write_trial(root, "bad", knee, 90.0, "AP", **SMALL)
    fx.BAD_TRIALS["truncated TDMS"][1](bad)
    left, _ = fx.write_trial(root, "left", knee, 90.0, "AP", side="left", **SMALL)
    nocmd, _ = fx.write_trial(root, "nocmd", knee, 90.0, "VV", commanded=False, **SMALL)
    return {"good": good, "bad": bad, "left": left, "nocmd": nocmd}


@pytest.fixture(scope="module")
def long_trials(tmp_path_factory):
    """Trials that take the import a while (1 kHz, long holds): for signals mid-way."""
    root = tmp_path_factory.mktemp("svlong")
    knee = fx.FixtureKnee()
    return [fx.write_trial(root, f"L{k}", knee, 30.0 * k, "AP", rate_hz=1000.0, hold_s=1.5,
                           ramp_s=0.3)[0] for k in range(4)]


def tdms_of(folder: Path) -> Path:
    return folder / "Data" / f"{folder.name}_main_processed.tdms"


# -- outputs onto inputs -----------------------------------------------------------------------
def test_out_onto_an_input_tdms_directly_by_symlink_or_hard_link(trials, tmp_path):
    g0 = trials["good"][0]
    tdms = tdms_of(g0)
    before = sha(tdms)
    (tmp_path / "sym.mcap").symlink_to(tdms)
    os.link(tdms, tmp_path / "hard.mcap")
    for out, force in ((tdms, True), (tdms, False), (tmp_path / "sym.mcap", True),
                       (tmp_path / "hard.mcap", True), (g0 / "Configuration" / "Project.sVprj", True)):
        argv = ["import", "simvitro", g0, *trials["good"][1:], "--out", out] + (["--force"] if force else [])
        code, err = run_lines(*argv)
        assert code == 2 and len(err) == 1, (out, err)
        assert ("input" in err[0] or "exists" in err[0] or "symbolic link" in err[0]), err
    assert sha(tdms) == before and leftovers(g0.parent) == [] and leftovers(tmp_path) == []


def test_laxity_csv_onto_its_input_or_a_symlink_to_it(trials, tmp_path):
    rec = tmp_path / "r.mcap"
    assert run_lines("import", "simvitro", *trials["good"], "--out", rec)[0] == 0
    before = sha(rec)
    (tmp_path / "link.csv").symlink_to(rec)
    for out in (rec, tmp_path / "link.csv"):
        code, err = run_lines("laxity", rec, "--csv", out, "--force")
        assert code == 2 and len(err) == 1 and "input" in err[0], err
    assert sha(rec) == before and leftovers(tmp_path) == []


# -- a mistake or bad trial found late -------------------------------------------------------
@pytest.mark.parametrize("late", ["bad", "left", "missing"])
def test_last_trial_bad_one_line_existing_output_untouched(trials, tmp_path, late):
    out = tmp_path / "out.mcap"
    out.write_bytes(b"precious")
    last = tmp_path / "nope" if late == "missing" else trials[late]
    for extra in ([], [trials["nocmd"]]):  # the pipelined path and the whole-set fallback
        code, err = run_lines("import", "simvitro", *trials["good"], *extra, last, "--out", out,
                        "--force")
        assert code == 2 and len(err) == 1 and err[0].startswith("kneerig: error:"), err
        assert out.read_bytes() == b"precious" and leftovers(tmp_path) == []


def test_the_same_trial_given_twice_is_one_line_nothing_written(trials, tmp_path):
    """A repeated folder, a folder and its own TDMS file, or a symlink to the folder would
    import that trial twice; each is refused before any reading."""
    g0, g1 = trials["good"][:2]
    (tmp_path / "again").symlink_to(g0)
    out = tmp_path / "o.mcap"
    for twice in ([g0, g1, g0], [g0, tdms_of(g0)], [g0, tmp_path / "again"]):
        # (a bare TDMS file would also need --state-cfg: the repeat is named first)
        code, err = run_lines("import", "simvitro", *twice, "--out", out)
        assert code == 2 and len(err) == 1 and "again" in err[0], (twice, err)
        assert not out.exists() and leftovers(tmp_path) == []
    # distinct trials still import
    assert run_lines("import", "simvitro", g0, g1, "--out", out)[0] == 0


# -- absurd options ----------------------------------------------------------------------------
@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e300", "-1e300", "", "1e-400x"])
def test_absurd_shift_ms_one_line(trials, tmp_path, value):
    code, err = run_lines("import", "simvitro", trials["good"][0], "--out", tmp_path / "o.mcap",
                    f"--shift-ms={value}")
    assert code == 2 and len(err) == 1 and "--shift-ms" in err[0], err
    assert list(tmp_path.iterdir()) == []


GARBAGE_CONVENTIONS = [b"garbage", b"\xff\xfe\x00", b"[]", b"null", b'{"coordinates": 3}',
                       b"[" * 100_000 + b"]" * 100_000, b'{"format": [1]}']


@pytest.mark.parametrize("k", range(len(GARBAGE_CONVENTIONS)))
def test_garbage_convention_one_line(trials, tmp_path, k):
    conv = tmp_path / "conv.json"
    conv.write_bytes(GARBAGE_CONVENTIONS[k])
    code, err = run_lines("import", "simvitro", trials["good"][0], "--out", tmp_path / "o.mcap",
                    "--convention", conv)
    assert code == 2 and len(err) == 1 and "conv.json" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["conv.json"]


def test_laxity_of_trials_without_holds_is_one_line(tmp_path):
    folder, _ = fx.write_trial(tmp_path, "short", fx.FixtureKnee(), 0.0, "AP", hold_s=0.2, ramp_s=0.1)
    rec = tmp_path / "short.mcap"
    assert run_lines("import", "simvitro", folder, "--out", rec)[0] == 0  # warns: no holds
    code, err = run_lines("laxity", rec)
    assert code == 2 and len(err) == 1 and "hold" in err[0], err


def test_damaged_recording_laxity_one_line(trials, tmp_path):
    rec = tmp_path / "r.mcap"
    assert run_lines("import", "simvitro", *trials["good"], "--out", rec)[0] == 0
    data = bytearray(rec.read_bytes())
    flipped = tmp_path / "flip.mcap"
    data[len(data) // 2] ^= 0x10  # one bit inside a compressed chunk
    flipped.write_bytes(bytes(data))
    chunk = tmp_path / "chunk.mcap"
    data = bytearray(rec.read_bytes())
    data[len(data) // 3: len(data) // 3 + 512] = os.urandom(512)
    chunk.write_bytes(bytes(data))
    for damaged in (flipped, chunk):
        code, err = run_lines("laxity", damaged)
        assert code == 2 and len(err) == 1 and err[0].startswith("kneerig: error:"), err


def test_laxity_of_a_recording_with_damaged_trial_metadata_one_line(trials, tmp_path):
    """Valid JSON, wrong numbers (a hold's end before its window): one line, not a ValueError."""
    import re

    rec = tmp_path / "r.mcap"
    assert run_lines("import", "simvitro", *trials["good"], "--out", rec)[0] == 0
    data = rec.read_bytes()
    m = re.search(rb'"i1": (\d+)', data)
    data = data[:m.start(1)] + b"1".ljust(len(m.group(1))) + data[m.end(1):]  # same length
    rec.write_bytes(data)
    code, err = run_lines("laxity", rec)
    assert code == 2 and len(err) == 1 and "damaged" in err[0], err


def _flip_dt_exponent(raw: bytearray) -> None:
    """One bit of one ``Actual dt`` (10 ms): 10.0 -> 1.3e155 ms; the time sum stops growing."""
    import struct

    raw[raw.index(struct.pack("<d", 10.0) * 4) + 7] ^= 0x20


def _flip_path_length(raw: bytearray) -> None:
    """One bit of a metadata path's length: npTDMS quotes ~100 kB of the file in its error."""
    raw[raw.index(b"/'State.Knee JCS'") - 2] ^= 0x01


def _flip_raw_data_offset(raw: bytearray) -> None:
    """One bit of the first segment's raw-data offset (lead-in): npTDMS logs on stderr itself."""
    raw[21] ^= 0x20


@pytest.mark.parametrize("damage, codes", [(_flip_dt_exponent, {2}), (_flip_path_length, {2}),
                                           (_flip_raw_data_offset, {0, 2})])
def test_one_flipped_bit_in_a_tdms_short_lines(tmp_path, damage, codes):
    folder, _ = fx.write_trial(tmp_path, "f", fx.FixtureKnee(), 0.0, "AP", **SMALL)
    tdms = tdms_of(folder)
    raw = bytearray(tdms.read_bytes())
    damage(raw)
    tdms.write_bytes(bytes(raw))
    out = tmp_path / "o.mcap"
    code, err = run_lines("import", "simvitro", folder, "--out", out)
    assert code in codes and err and all(len(e) < 400 and e.isprintable() for e in err), err
    assert all(e.startswith("kneerig: ") for e in err), err  # no npTDMS log lines, no traceback
    if code == 2:
        assert len(err) == 1 and not out.exists(), err
    else:  # read, but the damage is named
        assert any("npTDMS" in e for e in err), err
    assert leftovers(tmp_path) == []


# -- signals, two at once, a full disk (real processes) --------------------------------------
def _caught(argv, ready, reset=lambda: None, attempts: int = 5, confirm=None) -> Process:
    """``kneerig ARGV`` started and stopped (SIGSTOP) once ``ready()``, and ``ready()`` (and
    ``confirm()``, a look that is safe only while the process is stopped) still true with the
    process alive after the stop. The write phase of a small import is short: under load the
    look and the stop can straddle its end; such a round is thrown away (``reset()`` restores
    the starting state) and tried again, so no test depends on the race."""
    for _ in range(attempts):
        proc = start(*argv)
        try:
            stop_when(proc, ready)
            if proc.poll() is None and ready() and (confirm is None or confirm()):
                return proc
        except AssertionError:
            pass
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=60)
        reset()
    pytest.fail(f"in {attempts} rounds the import was never caught at that point")


def _fresh(out: Path, content: bytes | None = None):
    """A ``reset`` for :func:`_caught`: ``out`` as it was (``content``, or absent) and no hidden
    file left beside it by a thrown-away round (a killed writer's lock or .part)."""
    def reset() -> None:
        for p in out.parent.glob(".*"):
            p.unlink()
        if content is None:
            out.unlink(missing_ok=True)
        else:
            out.write_bytes(content)
    return reset


@pytest.mark.parametrize("sig, code, line, when", [
    (signal.SIGTERM, 143, "kneerig: terminated", "reading"),
    (signal.SIGINT, 130, "kneerig: interrupted", "reading"),
    (signal.SIGTERM, 143, "kneerig: terminated", "staged")])
def test_signal_mid_import_one_line_nothing_left(long_trials, tmp_path, sig, code, line, when):
    out = tmp_path / "o.mcap"
    out.write_bytes(b"old")
    argv = ("import", "simvitro", *long_trials, "--out", out, "--force")
    if when == "reading":  # some CPU spent, nothing staged: reading (chunk threads running)
        proc = start(*argv)
        reading_since: list[int] = []  # the CPU ticks when its first input was seen open

        def reading() -> bool:
            if not reading_since and has_open(proc.pid, long_trials[0].parent):
                reading_since.append(cpu_ticks(proc.pid))
            return bool(reading_since) and cpu_ticks(proc.pid) >= reading_since[0] + 5

        stop_when(proc, reading)
        # only the lock of --out, claimed before the command reads anything
        assert leftovers(tmp_path) == [".o.mcap.lock"]
    else:
        proc = _caught(argv, lambda: any(n.endswith(".part") for n in leftovers(tmp_path)),
                       reset=_fresh(out, b"old"))
    proc.send_signal(sig)
    proc.send_signal(signal.SIGCONT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == code and err.strip().splitlines() == [line], err
    assert out.read_bytes() == b"old" and leftovers(tmp_path) == []


def test_signal_in_the_commands_cleanup_is_one_line_no_traceback(trials, tmp_path, monkeypatch, capsys):
    """A SIGINT/SIGTERM at the very end of an import (seen: in main's closing of transactions)
    escaped as a traceback, exit 1. Here the cleanup raises the SIGTERM's exception once."""
    import sys

    from kneerig import cli, outputs

    real = outputs.close_transactions
    calls = []

    def interrupted_once(*args, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise cli.Terminated(signal.SIGTERM)
        return real(*args, **kw)

    monkeypatch.setattr(outputs, "close_transactions", interrupted_once)
    monkeypatch.setattr(sys, "argv", ["kneerig", "import", "simvitro", str(trials["good"][0]),
                                      "--out", str(tmp_path / "o.mcap")])
    capsys.readouterr()
    try:
        cli.run()
    except SystemExit as stop:
        code = stop.code
    except KeyboardInterrupt as escaped:  # (would stop pytest itself)
        pytest.fail(f"{escaped!r} escaped the command line")
    assert code == 143 and len(calls) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["kneerig: terminated"]
    # the console script's handlers are its own: a caller in this process gets its own back
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is not cli._on_sigterm
    assert leftovers(tmp_path) == []


def test_sigkill_mid_write_then_the_next_import_cleans_up(long_trials, tmp_path):
    out = tmp_path / "o.mcap"
    proc = _caught(("import", "simvitro", *long_trials, "--out", out),
                   lambda: any(n.endswith(".importing") or n.endswith(".part")
                               for n in leftovers(tmp_path)),
                   reset=_fresh(out))
    proc.kill()
    proc.communicate(timeout=30)
    assert not out.exists()
    again = start("import", "simvitro", long_trials[0], "--out", out)
    _o, err = again.communicate(timeout=60)
    assert again.returncode == 0, err
    assert leftovers(tmp_path) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["o.mcap"]


def test_two_imports_to_one_out_one_wins(long_trials, tmp_path):
    """The first import holds the output's lock only while it writes (after reading every
    trial); it is stopped (SIGSTOP) inside that window, and the second import, run meanwhile,
    is refused in one line. Under load the window can pass between the look and the stop: then
    the round is tried again (:func:`_caught`), so the test never depends on the race. The lock
    file exists a moment before it is locked (created, then flock'ed): stopped in that moment,
    the first import held nothing and the second one won (seen once, two suites at once), so a
    round counts only when the stopped import holds the lock."""
    def locked() -> bool:
        return any(n.endswith(".lock") for n in leftovers(tmp_path))

    def held() -> bool:  # only while the first import is stopped: a probe that got it lets go
        import fcntl

        for path in tmp_path.rglob(".*.lock"):
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            finally:
                os.close(fd)
        return False

    out = tmp_path / "o.mcap"
    first = _caught(("import", "simvitro", *long_trials, "--out", out, "--force"), locked,
                    reset=_fresh(out), confirm=held)
    try:
        code, err = run_lines("import", "simvitro", long_trials[0], "--out", out, "--force")
    finally:
        first.send_signal(signal.SIGCONT)
    assert code == 2 and len(err) == 1 and "another kneerig process" in err[0], err
    _o, ferr = first.communicate(timeout=60)
    assert first.returncode == 0, ferr
    code, info = run_lines("info", out, "--json")
    assert code == 0 and leftovers(tmp_path) == []


@pytest.fixture
def full_disk(tmp_path):
    full = tmp_path / "full"
    if not mount_tmpfs(full, "160k"):
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield full
    subprocess.run(["umount", "-l", str(full)], capture_output=True, timeout=30)


def test_full_disk_one_line_nothing_partial(long_trials, full_disk):
    old = full_disk / "o.mcap"
    old.write_bytes(b"old")
    proc = start("import", "simvitro", *long_trials, "--out", old, "--force")
    _o, err = proc.communicate(timeout=60)
    lines = err.strip().splitlines()
    assert proc.returncode in (1, 2) and len(lines) == 1 and "space" in lines[0], err
    assert f"--out {old}" in lines[0] and ".part" not in lines[0], err  # the user's name for it
    assert old.read_bytes() == b"old" and leftovers(full_disk) == []
    # the output file system read-only: also one line
    code = subprocess.run(["mount", "-o", "remount,ro", str(full_disk)], capture_output=True,
                          timeout=30).returncode
    if code == 0:
        proc = start("import", "simvitro", long_trials[0], "--out", full_disk / "n.mcap")
        _o, err = proc.communicate(timeout=60)
        assert proc.returncode in (1, 2) and len(err.strip().splitlines()) == 1, err
