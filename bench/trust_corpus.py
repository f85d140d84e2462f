"""The user-mistakes and damage corpus: every entry is built from the bundled reference
recording, run through kneerig's command line (in this process, or in real processes of the
console script for the entries about signals, two commands at once and the interpreter's exit),
and judged by the same rules.

An entry's :class:`Case` says what the command is, which files are its inputs and which outputs
existed before it ran, the exit codes allowed and the one line it must print. :func:`judge`
proves that nothing was lost:

- the SHA-256 of every input is unchanged;
- every pre-existing output is unchanged, unless the command succeeded with ``--force``;
- a failing command printed exactly one line on stderr (no traceback) matching ``line``;
- no temporary file (``.*.part``, ``*.tmp``, ``*.lock``) is left in the work directory;
- for damaged recordings, a K that ``identify`` returns equals ``identify`` on ``recover``'s
  output of the same file (an independent path through the data), or ``identify`` refused.

The corpus is used by ``tests/test_trust_corpus.py`` (one test per entry) and by
``bench/reliability_tally.py`` (the README table). Paths: ``ws.rec`` is a private copy of the
reference recording; everything else is made inside ``ws.dir``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from bench.common import mount_tmpfs
from kneerig.testing import Process, run, start

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "recordings" / "loch1992_reference.mcap"
TEMP_PATTERNS = (re.compile(r"\.part$"), re.compile(r"\.tmp\d*$"), re.compile(r"\.lock$"),
                 re.compile(r"\.tmp-"), re.compile(r"recover-\d+"))
SMALL_SIM = ["--rate", "50", "--settle-s", "1", "--baseline-s", "0.5", "--hold-s", "1.5",
             "--recovery-s", "0.5", "--repeats", "2", "--seed", "7"]
# the issue's flip: bit 0x04 of byte 1784129 (inside an ACL-cut read window)
ISSUE_FLIP = (1784129, 0x04)


def sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except (FileNotFoundError, IsADirectoryError):
        return None


@dataclass
class Result:
    code: int
    out: str
    err: str
    seconds: float = 0.0


@dataclass
class Workspace:
    dir: Path
    rec: Path  # private copy of the reference recording

    @classmethod
    def make(cls, directory: Path) -> "Workspace":
        directory.mkdir(parents=True, exist_ok=True)
        rec = directory / "rec.mcap"
        shutil.copyfile(REFERENCE, rec)
        return cls(directory, rec)

    def file(self, name: str, data: bytes | str = b"") -> Path:
        p = self.dir / name
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        return p

    def flipped(self, name: str, offset: int, mask: int) -> Path:
        data = bytearray(self.rec.read_bytes())
        data[offset] ^= mask
        return self.file(name, bytes(data))


@dataclass
class Case:
    """One command and what must hold after it ran."""

    argv: list[str]
    codes: set[int]
    line: str | None = None  # regex the one stderr line must match (failing commands)
    inputs: list[Path] = field(default_factory=list)
    existing: list[Path] = field(default_factory=list)  # outputs that existed before
    warning: str | None = None  # regex a successful command's stdout+stderr must match
    damaged_input: Path | None = None  # compare K against identify on recover's output
    report: str | None = None  # a report command (check): its stdout must match, any stderr
    env: dict[str, str] | None = None
    timeout: float = 60.0
    run: Callable[["Case"], Result] | None = None  # custom runner (signals, concurrency)
    check: Callable[["Case", Result], None] | None = None  # extra assertions


@dataclass
class Entry:
    name: str
    kind: str  # damage | mistake | option | bounds | concurrency | signal | disk
    build: Callable[[Workspace], Case]


def _environment(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The commands' environment: this process's, without a display, plus ``extra``."""
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    env.update(extra or {})
    return env


class _Hang(BaseException):
    """Raised by the deadline's alarm inside a command (through its ``except Exception``)."""


@contextlib.contextmanager
def _environ(env: dict[str, str]):
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def run_command(case: Case) -> Result:
    """The command in this process (``kneerig.testing.run``: the parser, the handler, the exit
    status), with the entry's environment (no display) and a deadline of ``case.timeout``
    seconds (SIGALRM) that turns a hang into a result. Entries about signals, two commands at
    once or the interpreter's exit have their own runners, with real processes."""
    def alarm(_signum, _frame):
        raise _Hang

    t = time.perf_counter()
    previous = signal.signal(signal.SIGALRM, alarm)
    try:
        with _environ(_environment(case.env)):
            signal.setitimer(signal.ITIMER_REAL, case.timeout)
            try:
                code, out, err = run(*case.argv)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
    except _Hang:
        return Result(-999, "", f"HANG: no answer within {case.timeout} s", time.perf_counter() - t)
    finally:
        signal.signal(signal.SIGALRM, previous)
    return Result(code, out, err, time.perf_counter() - t)


def temp_leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.rglob("*") if p.name.startswith(".") and p.is_file()
                  or any(pat.search(p.name) for pat in TEMP_PATTERNS))


def K_of(doc_text: str) -> list[list[float]] | None:
    try:
        return json.loads(doc_text)["K_knee"]
    except (ValueError, KeyError, TypeError):
        return None


def _warnings(doc_text: str) -> list:
    try:
        return list(json.loads(doc_text).get("warnings", []))
    except (ValueError, AttributeError, TypeError):
        return []


def identify_K(path: Path, *extra: str) -> tuple[int, list[list[float]] | None, str]:
    res = run_command(Case(argv=["identify", str(path), "--json", *extra], codes={0}))
    return res.code, (K_of(res.out) if res.code == 0 else None), res.err


@dataclass
class Verdict:
    """What :func:`judge` found: ``ok`` and the reasons when not; ``detected`` = refused or warned."""

    ok: bool
    problems: list[str]
    code: int
    line: str
    detected: bool
    lost: int  # files (inputs or pre-existing outputs) changed or lost against the rules


def judge(case: Case, res: Result, work: Path, before: dict[Path, str | None]) -> Verdict:
    problems: list[str] = []
    lost = 0
    err_lines = [ln for ln in res.err.strip().splitlines() if ln.strip()]
    line = err_lines[-1] if err_lines else ""
    if res.code not in case.codes:
        problems.append(f"exit {res.code}, expected one of {sorted(case.codes)}: {res.err.strip()[:400]}")
    if "Traceback" in res.err or "Traceback" in res.out:
        problems.append("printed a traceback")
    if case.report is not None:
        if not re.search(case.report, res.out, re.IGNORECASE):
            problems.append(f"report does not match {case.report!r}: {res.out[:300]!r}")
    elif res.code not in (0, -999, -9):  # -9: killed by the test (SIGKILL prints nothing)
        if len(err_lines) != 1:
            problems.append(f"{len(err_lines)} lines on stderr, expected one: {res.err[:400]!r}")
        if case.line and not re.search(case.line, line, re.IGNORECASE):
            problems.append(f"stderr line {line!r} does not match {case.line!r}")
    if res.code == 0 and case.warning and not re.search(case.warning, res.out + res.err,
                                                         re.IGNORECASE | re.DOTALL):
        problems.append(f"succeeded without a warning matching {case.warning!r}")
    for p in case.inputs:
        if sha256(p) != before[p]:
            problems.append(f"input {p.name} changed or lost")
            lost += 1
    forced = "--force" in case.argv and res.code == 0
    for p in case.existing:
        if not forced and sha256(p) != before[p]:
            problems.append(f"pre-existing output {p.name} changed or lost")
            lost += 1
    left = temp_leftovers(work)
    if res.code == -9:  # SIGKILL cannot clean up; a stale lock sidecar is harmless and reused
        left = [n for n in left if not n.endswith(".lock")]
    if left:
        problems.append(f"temporary files left: {left}")
    if case.damaged_input is not None and res.code == 0:
        got = K_of(res.out)
        fixed = work / "recovered-for-judge.mcap"
        run_command(Case(["recover", case.damaged_input, "--out", fixed, "--force"], {0, 1, 2}))
        code_r, K_r, _ = identify_K(fixed)
        fixed.unlink(missing_ok=True)
        if got is not None:
            text = " ".join(map(str, _warnings(res.out))) + " " + res.err
            warned = re.search(r"damaged|CRC|unreadable|skipped|garbage|cut off", text, re.IGNORECASE)
            if K_r is None:
                if not warned:
                    problems.append("identify gave a K silently where identify on recover's output refused")
            elif got != K_r and not warned:
                problems.append("identify's K differs from identify on recover's output, without a warning")
            elif got != K_r:
                # a warned difference is allowed only if the recovered file's K matches when the
                # same repeats are excluded: the warning must name a time range
                if not re.search(r"\d+(\.\d+)?\s*(s\s*)?(-|–|to|\.\.)\s*\d+(\.\d+)?\s*s", text):
                    problems.append("K differs from recover's and the warning names no time range")
    if case.check is not None:
        try:
            case.check(case, res)
        except AssertionError as error:
            problems.append(f"check: {error}")
    detected = res.code != 0 or bool(case.warning and re.search(case.warning, res.out + res.err,
                                                                re.IGNORECASE | re.DOTALL))
    if res.code == 0 and case.warning:  # show the warning that named the problem
        said = [str(w) for w in _warnings(res.out)] + res.err.splitlines() + res.out.splitlines()
        line = next((w for w in said if re.search(case.warning, w, re.IGNORECASE)), line)
    return Verdict(not problems, problems, res.code, line, detected, lost)


def run_entry(entry: Entry, directory: Path) -> tuple[Case, Result, Verdict]:
    ws = Workspace.make(directory)
    case = entry.build(ws)
    watched = [*case.inputs, *case.existing]
    before = {p: sha256(p) for p in watched}
    res = (case.run or run_command)(case)
    return case, res, judge(case, res, ws.dir, before)


# --------------------------------------------------------------------------------------------
# builders
# --------------------------------------------------------------------------------------------
def _mcap_chunks(path: Path) -> list[tuple[int, int]]:
    """(start, end) byte offsets of the chunk records, from mcap's own summary."""
    import io

    from mcap.reader import make_reader

    summary = make_reader(io.BytesIO(path.read_bytes())).get_summary()
    return [(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length)
            for ci in summary.chunk_indexes]


def _chunk_in_middle(path: Path) -> tuple[int, int]:
    chunks = _mcap_chunks(path)
    return chunks[len(chunks) * 3 // 4]  # in the ACL-cut series


def b_issue_flip(ws: Workspace) -> Case:
    bad = ws.flipped("flip.mcap", *ISSUE_FLIP)
    return Case(["identify", bad, "--json"], {0, 2}, line=r"damaged|CRC", inputs=[bad],
                warning=r"damaged|CRC", damaged_input=bad)


def b_issue_flip_info(ws: Workspace) -> Case:
    bad = ws.flipped("flip.mcap", *ISSUE_FLIP)

    def check(case: Case, res: Result) -> None:
        assert "COMPLETE" not in res.out.split("\n", 1)[0].upper().replace("INCOMPLETE", ""), \
            f"info calls a damaged file complete: {res.out.splitlines()[:1]}"
    return Case(["info", bad], {0, 1, 2}, line=r"damaged|CRC", inputs=[bad], check=check,
                warning=r"damaged")


def b_issue_flip_check(ws: Workspace) -> Case:
    bad = ws.flipped("flip.mcap", *ISSUE_FLIP)
    return Case(["check", bad], {1}, report=r"crc", inputs=[bad])


def b_garbage_chunk(ws: Workspace) -> Case:
    start, end = _chunk_in_middle(ws.rec)
    data = bytearray(ws.rec.read_bytes())
    mid = (start + end) // 2
    data[mid:mid + 64] = os.urandom(64)
    bad = ws.file("garbage.mcap", bytes(data))
    return Case(["identify", bad, "--json"], {0, 2}, line=r"damaged|CRC|repeat", inputs=[bad],
                warning=r"damaged|CRC", damaged_input=bad)


def b_bad_length(ws: Workspace) -> Case:
    start, _ = _chunk_in_middle(ws.rec)
    data = bytearray(ws.rec.read_bytes())
    data[start + 1 + 3] ^= 0x40  # the chunk record's length field: garbage, then resync
    bad = ws.file("badlen.mcap", bytes(data))
    return Case(["identify", bad, "--json"], {0, 2}, line=r"damaged|garbage|repeat", inputs=[bad],
                warning=r"damaged|garbage|CRC", damaged_input=bad)


def b_truncated(ws: Workspace) -> Case:
    start, end = _chunk_in_middle(ws.rec)
    bad = ws.file("cut.mcap", ws.rec.read_bytes()[: (start + end) // 2])
    return Case(["identify", bad, "--json"], {0, 2}, line=r"cut off|truncat|missing|no .*repeat",
                inputs=[bad], warning=r"cut off|truncat", damaged_input=bad)


def b_foreign_mcap(ws: Workspace) -> Case:
    from mcap.writer import Writer

    path = ws.dir / "foreign.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="someone-else")
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/camera/frames", message_encoding="json", schema_id=sid)
        for i in range(10):
            w.add_message(channel_id=cid, log_time=i * 1000, publish_time=i * 1000,
                          data=json.dumps({"i": i}).encode())
        w.finish()
    return Case(["info", path], {2}, line=r"not a kneerig recording", inputs=[path])


def b_foreign_identify(ws: Workspace) -> Case:
    case = b_foreign_mcap(ws)
    case.argv = ["identify", case.inputs[0]]
    return case


def b_replay_onto_input(ws: Workspace) -> Case:
    return Case(["replay", ws.rec, "--save", ws.rec], {2}, line=r"input", inputs=[ws.rec])


def b_replay_onto_input_symlink(ws: Workspace) -> Case:
    link = ws.dir / "link.rrd"
    link.symlink_to(ws.rec)
    return Case(["replay", ws.rec, "--save", link, "--force"], {2}, line=r"input", inputs=[ws.rec])


def b_identify_onto_input(ws: Workspace) -> Case:
    return Case(["identify", ws.rec, "--out", ws.rec, "--force"], {2}, line=r"input",
                inputs=[ws.rec])


def b_identify_onto_hardlink(ws: Workspace) -> Case:
    hard = ws.dir / "hard.json"
    os.link(ws.rec, hard)
    return Case(["identify", ws.rec, "--out", hard, "--force"], {2}, line=r"input",
                inputs=[ws.rec])


def b_recover_onto_input(ws: Workspace) -> Case:
    return Case(["recover", ws.rec, "--out", ws.rec, "--force"], {2}, line=r"input",
                inputs=[ws.rec])


def b_existing_without_force(argv_tail: list[str], out_name: str) -> Callable[[Workspace], Case]:
    def build(ws: Workspace) -> Case:
        out = ws.file(out_name, "precious\n")
        argv = [a.replace("{rec}", str(ws.rec)).replace("{out}", str(out)) for a in argv_tail]
        return Case(argv, {2}, line=r"exists|--force", inputs=[ws.rec], existing=[out])
    return build


def b_device_output(ws: Workspace) -> Case:
    node = ws.dir / "null-device"
    os.mknod(node, 0o20666, os.makedev(1, 3))  # a character device like /dev/null

    def check(case: Case, res: Result) -> None:
        import stat

        assert stat.S_ISCHR(os.lstat(node).st_mode), "the device node was replaced"
    return Case(["model", "sweep", "slack_mm", "0", "1", "5", "--csv", node, "--force"], {2},
                line=r"not a regular file|device", check=check)


def b_fifo_output(ws: Workspace) -> Case:
    fifo = ws.dir / "pipe"
    os.mkfifo(fifo)

    def check(case: Case, res: Result) -> None:
        import stat

        assert stat.S_ISFIFO(os.lstat(fifo).st_mode), "the FIFO was replaced"
    return Case(["identify", ws.rec, "--out", fifo, "--force"], {2},
                line=r"not a regular file|fifo|pipe", inputs=[ws.rec], check=check, timeout=30)


def b_failing_second_output(ws: Workspace) -> Case:
    out = ws.file("exist.json", "{}\n")
    blocker = ws.file("afile", "x")  # a file used as a directory: unwritable even as root
    return Case(["identify", ws.rec, "--out", out, "--force", "--rerun", blocker / "x.rrd"], {2},
                line=r"rerun|directory|cannot", inputs=[ws.rec], existing=[out])


def b_option(argv: list[str], codes: set[int], line: str | None = None,
             warning: str | None = None) -> Callable[[Workspace], Case]:
    def build(ws: Workspace) -> Case:
        a = [str(ws.rec) if x == "{rec}" else str(ws.dir / "x.mcap") if x == "{out}" else x
             for x in argv]
        return Case(a, codes, line=line, warning=warning, inputs=[ws.rec])
    return build


def b_geometry(doc: object | bytes, line: str) -> Callable[[Workspace], Case]:
    def build(ws: Workspace) -> Case:
        data = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
        g = ws.file("geometry.json", data)
        return Case(["identify", ws.rec, "--geometry", g], {2}, line=line, inputs=[ws.rec, g])
    return build


def _reference_geometry() -> dict:
    ref = json.loads((REPO.parent / "shared" / "reference" / "loch1992.json").read_text())
    return {"acl": ref["acl"], "cartilage": ref["cartilage"]}


def _geometry_no_contacts() -> dict:
    g = _reference_geometry()
    cart = dict(g["cartilage"])
    for key in list(cart):
        if isinstance(cart[key], list) and cart[key] and isinstance(cart[key][0], (dict, list)):
            cart[key] = []
    return {"acl": g["acl"], "cartilage": cart}


def _geometry_with(path: tuple[str, ...], value: object) -> dict:
    g = json.loads(json.dumps(_reference_geometry()))
    node = g
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return g


def _stiffness_key() -> tuple[str, str]:
    g = _reference_geometry()
    for k, v in g["acl"].items():
        if "stiff" in k.lower() and isinstance(v, (int, float)):
            return ("acl", k)
    raise KeyError("no ACL stiffness key in the reference geometry")


def b_deep_json(ws: Workspace) -> Case:
    g = ws.file("deep.json", "[" * 100_000 + "]" * 100_000)
    return Case(["identify", ws.rec, "--geometry", g], {2}, line=r"deep|nest|geometry",
                inputs=[ws.rec, g])


def b_deep_stiffness(ws: Workspace) -> Case:
    g = ws.file("deep.json", "{\"a\":" * 50_000 + "1" + "}" * 50_000)
    return Case(["model", "cases", "--stiffness", g], {2}, line=r"deep|nest|stiffness", inputs=[g])


# --- signals, concurrency, disk ---------------------------------------------------------------
def _spawn(argv: list[str], env: dict[str, str] | None = None) -> Process:
    """The command started as a real process of the console script (Popen-like)."""
    return start(*argv, env=_environment(env))


def _signal_after(sig: int, delay_s: float, *, ready: tuple[Path, str] | None = None
                  ) -> Callable[[Case], Result]:
    """Send ``sig`` ``delay_s`` after the command is under way: after a file matching ``ready``
    (directory, glob) appears -- e.g. its output's lock or temporary file -- or after start."""
    def run(case: Case) -> Result:
        t = time.perf_counter()
        proc = _spawn(case.argv)
        if ready is not None:
            directory, pattern = ready
            t_end = time.monotonic() + 30
            while not list(directory.glob(pattern)) and proc.poll() is None and time.monotonic() < t_end:
                time.sleep(0.01)
        time.sleep(delay_s)
        proc.send_signal(sig)
        try:
            out, err = proc.communicate(timeout=case.timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            return Result(-999, out, "HANG after signal", time.perf_counter() - t)
        return Result(proc.returncode, out, err, time.perf_counter() - t)
    return run


def b_sigterm_replay(ws: Workspace) -> Case:
    out = ws.dir / "replay.rrd"

    def check(case: Case, res: Result) -> None:
        if res.code != 0:
            assert not out.exists(), "an interrupted replay left a partial output in place"
    return Case(["replay", ws.rec, "--save", out, "--full-rate"], {0, 143, 130, 2, 1},
                line=r"terminat|interrupt|signal", inputs=[ws.rec],
                run=_signal_after(signal.SIGTERM, 0.1, ready=(ws.dir, ".replay.rrd*")),
                check=check)


def b_sigint_identify(ws: Workspace) -> Case:
    out = ws.file("old.json", "{\"old\": true}\n")
    return Case(["identify", ws.rec, "--out", out, "--force", "--rerun", ws.dir / "id.rrd"],
                {0, 130}, line=r"interrupt", inputs=[ws.rec], existing=[out],
                run=_signal_after(signal.SIGINT, 0.1, ready=(ws.dir, ".old.json*")))


def b_sigterm_recover(ws: Workspace) -> Case:
    out = ws.dir / "fixed.mcap"

    def check(case: Case, res: Result) -> None:
        if res.code != 0:
            assert not out.exists(), "an interrupted recover left a partial output in place"
    return Case(["recover", ws.rec, "--out", out], {0, 143}, line=r"terminat", inputs=[ws.rec],
                run=_signal_after(signal.SIGTERM, 0.05, ready=(ws.dir, ".fixed.mcap*")), check=check)


def b_output_modes(ws: Workspace) -> Case:
    """Every output of a command gets the same mode (0666 & ~umask; --csv was 0600)."""
    csv, rrd = ws.dir / "s.csv", ws.dir / "s.rrd"

    def check(case: Case, res: Result) -> None:
        import stat

        mask = os.umask(0o022)
        os.umask(mask)
        want = 0o666 & ~mask
        for p in (csv, rrd):
            got = stat.S_IMODE(os.stat(p).st_mode)
            assert got == want, f"{p.name} has mode {got:o}, expected {want:o}"
    return Case(["model", "sweep", "slack_mm", "0", "1", "5", "--csv", csv, "--rerun", rrd], {0},
                check=check)


def b_sigkill_simulate_force(ws: Workspace) -> Case:
    old = ws.dir / "old.mcap"
    shutil.copyfile(ws.rec, old)

    def run(case: Case) -> Result:
        t = time.perf_counter()
        proc = _spawn(case.argv)
        # killed once the new session's first flush is on disk (its flush log says so): mid-way,
        # with something to recover, however loaded the machine is (a fixed sleep would not be)
        logs = lambda: [p for p in ws.dir.iterdir() if p.name.endswith(".flushlog")  # noqa: E731
                        and p.stat().st_size > 0]
        t_end = time.monotonic() + 30
        while not logs() and proc.poll() is None and time.monotonic() < t_end:
            time.sleep(0.01)
        assert logs() and proc.poll() is None, "the session neither flushed nor kept running"
        proc.kill()
        out, err = proc.communicate()
        return Result(0 if proc.returncode == 0 else -9, out, err, time.perf_counter() - t)

    def check(case: Case, res: Result) -> None:
        # the old recording is intact (judged as a pre-existing output) and any partial new one
        # next to it is readable by `info`
        partial = [p for p in ws.dir.iterdir() if p.name.startswith("old.mcap") and p != old
                   and p.suffix == ".mcap"] + [p for p in ws.dir.iterdir() if "partial" in p.name
                                               and p.suffix == ".mcap"]
        for p in partial:
            r = run_command(Case(["info", p], {0, 1}))
            assert r.code in (0, 1) and "Traceback" not in r.err, f"partial {p.name}: {r.err}"
    case = Case(["simulate", "--out", old, "--force", "--realtime", *SMALL_SIM], {-9, 0},
                existing=[old], run=run, check=check)
    return case


def _holds_flock(pid: int, path: Path) -> bool:
    """Whether process ``pid`` holds an flock on ``path`` (``/proc/locks``; where that table is
    missing: whether ``path`` exists). Read without touching the lock: a probing flock could
    take it from the process being watched."""
    try:
        inode = os.stat(path).st_ino
    except OSError:
        return False
    try:
        with open("/proc/locks") as fh:
            rows = [line.split() for line in fh]
    except OSError:
        return True
    # "N: FLOCK ADVISORY WRITE PID MAJ:MIN:INODE START END"; a waiter's row has "->" after N:
    return any(len(f) > 5 and f[1] == "FLOCK" and f[4] == str(pid)
               and f[5].rsplit(":", 1)[-1] == str(inode) for f in rows)


def _two_at_once(case: Case) -> Result:
    """Start the command twice; the second once the first holds its output (it holds the flock
    on its lock file: the file exists a moment before it is locked), with the first stopped
    (SIGSTOP) until the second has finished, so that the two really overlap however long the
    second takes to start."""
    t = time.perf_counter()
    procs = [_spawn(case.argv)]
    ready = case.__dict__.get("_ready")
    stopped = False
    if ready is not None:
        directory, name = ready
        t_end = time.monotonic() + 30
        while (not _holds_flock(procs[0].pid, directory / name) and procs[0].poll() is None
               and time.monotonic() < t_end):
            time.sleep(0.005)
        if procs[0].poll() is None:
            procs[0].send_signal(signal.SIGSTOP)
            stopped = True
    procs.append(_spawn(case.argv))
    try:
        second = procs[1].communicate(timeout=case.timeout)
    finally:
        if stopped:
            procs[0].send_signal(signal.SIGCONT)
    outs = [procs[0].communicate(timeout=case.timeout), second]
    codes = [p.returncode for p in procs]
    # report the loser (or the second) as the result; the winner's exit is checked in `check`
    i = 1 if codes[0] == 0 else 0
    case.__dict__["_winner"] = (codes[1 - i], outs[1 - i])
    return Result(codes[i], outs[i][0], outs[i][1], time.perf_counter() - t)


def b_two_simulates(ws: Workspace) -> Case:
    out = ws.dir / "same.mcap"

    def check(case: Case, res: Result) -> None:
        code, (o, e) = case.__dict__["_winner"]
        assert code == 0, f"neither writer succeeded: {e[:300]}"
        r = run_command(Case(["check", out], {0}))
        assert r.code == 0, f"the surviving file does not check clean: {r.out[-300:]}"
    # a realtime session of ~1.3 s: the second writer (started at once) starts while the first
    # holds the file (its lock exists)
    case = Case(["simulate", "--out", out, "--force", "--realtime", *SMALL_SIM,
                 "--series", "acl_cut", "--loads", "0", "--repeats", "1", "--settle-s", "0.5",
                 "--baseline-s", "0.2", "--hold-s", "0.4", "--recovery-s", "0.2"], {2},
                line=r"another|lock|busy|in use", run=_two_at_once, check=check, timeout=120)
    case.__dict__["_ready"] = (ws.dir, ".same.mcap.lock")
    return case


def b_two_identifies(ws: Workspace) -> Case:
    out = ws.dir / "same.json"

    def check(case: Case, res: Result) -> None:
        code, (o, e) = case.__dict__["_winner"]
        assert code == 0, f"neither identify succeeded: {e[:300]}"
        json.loads(out.read_text())
    # identify is quick: the second may start after the first finished (then both succeed, one
    # after the other, and the file is whole); when they overlap the second fails in one line
    case = Case(["identify", ws.rec, "--out", out, "--force"], {2, 0}, line=r"another|lock|busy|in use",
                inputs=[ws.rec], run=_two_at_once, check=check, timeout=120)
    case.__dict__["_ready"] = (ws.dir, ".same.json.lock")
    return case


def _on_full_disk(argv_of: Callable[[Workspace, Path], list[str]], line: str, size: str = "64k"
                  ) -> Callable[[Workspace], Case]:
    def build(ws: Workspace) -> Case:
        full = ws.dir / "full"
        if not mount_tmpfs(full, size):
            import pytest

            pytest.skip("cannot mount a small tmpfs here (needs root)")
        existing = full / "old.json"
        existing.write_text("{\"old\": true}\n")

        def run(case: Case) -> Result:
            try:
                return run_command(case)
            finally:
                leftovers = temp_leftovers(full)
                case.__dict__["_leftovers"] = leftovers
                subprocess.run(["umount", "-l", str(full)], capture_output=True)

        def check(case: Case, res: Result) -> None:
            assert not case.__dict__["_leftovers"], f"left on the full disk: {case.__dict__['_leftovers']}"
        return Case(argv_of(ws, full), {1, 2}, line=line, inputs=[ws.rec], run=run, check=check,
                    timeout=90)
    return build


# --------------------------------------------------------------------------------------------
# the corpus
# --------------------------------------------------------------------------------------------
CORPUS: list[Entry] = [
    # damage: one reading of a damaged file for every command
    Entry("issue flip: identify", "damage", b_issue_flip),
    Entry("issue flip: info", "damage", b_issue_flip_info),
    Entry("issue flip: check", "damage", b_issue_flip_check),
    Entry("garbage inside a chunk: identify reads past it", "damage", b_garbage_chunk),
    Entry("damaged chunk length: identify resynchronizes", "damage", b_bad_length),
    Entry("truncated mid-chunk: identify", "damage", b_truncated),
    Entry("somebody else's MCAP: info", "damage", b_foreign_mcap),
    Entry("somebody else's MCAP: identify", "damage", b_foreign_identify),
    # outputs
    Entry("replay --save onto its input", "mistake", b_replay_onto_input),
    Entry("replay --save onto a symlink to its input", "mistake", b_replay_onto_input_symlink),
    Entry("identify --out onto its input --force", "mistake", b_identify_onto_input),
    Entry("identify --out onto a hard link of its input", "mistake", b_identify_onto_hardlink),
    Entry("recover --out onto its input", "mistake", b_recover_onto_input),
    Entry("identify --out existing, no --force", "mistake",
          b_existing_without_force(["identify", "{rec}", "--out", "{out}"], "knee.json")),
    Entry("replay --save existing, no --force", "mistake",
          b_existing_without_force(["replay", "{rec}", "--save", "{out}"], "old.rrd")),
    Entry("model sweep --csv existing, no --force", "mistake",
          b_existing_without_force(["model", "sweep", "slack_mm", "0", "1", "5", "--csv", "{out}"],
                                   "old.csv")),
    Entry("model cases --rerun existing, no --force", "mistake",
          b_existing_without_force(["model", "cases", "--rerun", "{out}"], "old.rrd")),
    Entry("simulate --out existing, no --force", "mistake",
          b_existing_without_force(["simulate", "--out", "{out}", *SMALL_SIM], "old.mcap")),
    Entry("recover --out existing, no --force", "mistake",
          b_existing_without_force(["recover", "{rec}", "--out", "{out}"], "old.mcap")),
    Entry("--csv onto a device node", "mistake", b_device_output),
    Entry("--out onto a FIFO", "mistake", b_fifo_output),
    Entry("a failing --rerun leaves the existing --out", "mistake", b_failing_second_output),
    # options that cannot mislead
    Entry("--window-s 0 1 (read during creep)", "option",
          b_option(["identify", "{rec}", "--window-s", "0", "1"], {0, 2}, line=r"creep",
                   warning=r"creep")),
    Entry("--baseline-s 16 (into the previous load)", "option",
          b_option(["identify", "{rec}", "--baseline-s", "16"], {2}, line=r"--baseline-s")),
    Entry("--baseline-s 20", "option",
          b_option(["identify", "{rec}", "--baseline-s", "20"], {2}, line=r"--baseline-s")),
    Entry("--baseline-s 1e9", "option",
          b_option(["identify", "{rec}", "--baseline-s", "1e9"], {2}, line=r"--baseline-s")),
    Entry("--window-s past the hold", "option",
          b_option(["identify", "{rec}", "--window-s", "20", "45"], {2}, line=r"--window-s")),
    Entry("--geometry without contact points", "option",
          b_geometry(_geometry_no_contacts(), r"contact|cartilage")),
    Entry("--geometry stiffness true", "option",
          b_geometry(_geometry_with(_stiffness_key(), True), r"number|bool")),
    Entry("--geometry stiffness \"23.4\"", "option",
          b_geometry(_geometry_with(_stiffness_key(), "23.4"), r"number|string")),
    Entry("--geometry invalid UTF-8", "option", b_geometry(b"{\"acl\": \"\xff\xfe\"}", r"UTF-8|utf|decode")),
    Entry("--geometry nested 100,000 deep", "option", b_deep_json),
    Entry("--stiffness nested 50,000 deep", "option", b_deep_stiffness),
    Entry("identify --threshold-mm nan", "option",
          b_option(["identify", "{rec}", "--threshold-mm", "nan"], {2}, line=r"nan|finite|number")),
    # bounds and tracebacks
    Entry("simulate --block-s nan", "bounds",
          b_option(["simulate", "--out", "{out}", "--block-s", "nan"], {2}, line=r"block")),
    Entry("simulate --block-s 1e6 (defeats the 2 s flush)", "bounds",
          b_option(["simulate", "--out", "{out}", "--block-s", "1e6"], {2}, line=r"block")),
    Entry("simulate --hold-s 1e9 (fills the disk)", "bounds",
          b_option(["simulate", "--out", "{out}", "--hold-s", "1e9"], {2}, line=r"hold|disk|size")),
    Entry("simulate --repeats 1000000", "bounds",
          b_option(["simulate", "--out", "{out}", "--repeats", "1000000"], {2},
                   line=r"repeats|disk|size|memory")),
    Entry("model sweep with 10,000,000 points", "bounds",
          b_option(["model", "sweep", "slack_mm", "0", "1", "10000000"], {2}, line=r"points|memory|N")),
    Entry("model predict --fx 1e300", "bounds",
          b_option(["model", "predict", "--fx", "1e300"], {2}, line=r"too large|linear")),
    Entry("replay --spawn without a display", "bounds",
          b_option(["replay", "{rec}", "--spawn"], {2}, line=r"display|viewer")),
    # signals and concurrency
    Entry("SIGTERM mid replay --save", "signal", b_sigterm_replay),
    Entry("SIGINT mid identify --out --force", "signal", b_sigint_identify),
    Entry("SIGTERM mid recover --out", "signal", b_sigterm_recover),
    Entry("--csv and --rerun get the same file mode", "mistake", b_output_modes),
    Entry("SIGKILL mid simulate --out existing --force", "signal", b_sigkill_simulate_force),
    Entry("two simulate --out same.mcap at once", "concurrency", b_two_simulates),
    Entry("two identify --out same.json at once", "concurrency", b_two_identifies),
    # a full disk (a 64 KiB tmpfs)
    Entry("identify --rerun on a full disk", "disk",
          _on_full_disk(lambda ws, full: ["identify", ws.rec, "--rerun", full / "id.rrd"],
                        r"space|disk|write")),
    Entry("replay --save on a full disk", "disk",
          _on_full_disk(lambda ws, full: ["replay", ws.rec, "--save", full / "r.rrd"],
                        r"space|disk|write")),
    Entry("model sweep --csv on a full disk", "disk",
          _on_full_disk(lambda ws, full: ["model", "sweep", "slack_mm", "0", "1", "20000",
                                          "--csv", full / "s.csv"], r"space|disk|write")),
]

__all__ = ["CORPUS", "Entry", "Case", "Result", "Verdict", "Workspace", "judge", "run_entry"]
