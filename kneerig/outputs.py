"""The one output layer: every file a kneerig command writes goes through :class:`OutputTransaction`.

Foundation level (imports no stage). Rules, the same for every command and option:

- an existing output is refused without ``--force`` (:class:`~kneerig.errors.OutputExistsError`);
- an output is never one of the command's inputs: same ``(st_dev, st_ino)``, so also through
  symbolic and hard links;
- an output must be a new path or an existing regular file: directories, device nodes, FIFOs
  and sockets are refused; a **symbolic link as the output itself is refused** (write to the
  real path; a symlinked *directory* on the way is fine);
- each output is written to a hidden temporary file ``.NAME.XXXX.part`` in the target's
  directory and moved into place with :func:`os.replace` only when the whole command succeeded
  (:meth:`OutputTransaction.commit`); on any failure, SIGINT or SIGTERM every temporary file is
  removed and every pre-existing output is untouched; a temporary file that a SIGKILL left
  behind (the same name pattern, no kneerig process holding the lock) is removed by the next
  writer of that target once it holds the lock;
- a target is locked (``fcntl.flock``, non-blocking) for the whole command through the sidecar
  ``.NAME.lock`` (a new target has no inode to lock yet), removed at the end; a second writer
  fails at once with "... is being written by another kneerig process" (exit 2);
- every output gets the mode ``0o666 & ~umask`` (0644 by default);
- a **directory output** (``batch identify --out DIR``, ``simulate-cohort --out DIR``) is claimed
  as a whole: created if missing (and removed again if the command leaves nothing in it), locked
  through ``DIR/.kneerig.lock`` for the whole command, and written one member at a time
  (:meth:`OutputTransaction.member`): each member is a staged temporary file moved into place by
  :meth:`OutputTransaction.commit` (all at the end, or the members named, as results arrive);
  every member obeys the rules above (never an input, never a link, device or FIFO).

Inputs are declared with the outputs: a file, or a directory with the patterns of what the
command reads in it (:meth:`OutputTransaction.add_input`), so that no output may replace any of
them; an input added after an output was claimed is checked against it at once. The command
line declares both with the options themselves (:mod:`kneerig.argtypes`: ``input_path`` and
``output_path``) and :func:`kneerig.cli.main` claims every declared output before the command
runs; library code joins that transaction through :func:`transaction`, which makes a new one
when none is open (the API).

Typical use::

    with OutputTransaction(inputs=[("REC", rec), ("--calibration", cal)], force=force) as tx:
        tx.write_text("--out", out_path, text)      # staged
        save_rrd(tx.path("--rerun", rrd_path))       # staged: write the returned temp path
    # both are in place here, or neither (and the old files are untouched)
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextvars import ContextVar
from dataclasses import dataclass, field

from kneerig.errors import (BadInputError, KneerigError, OutputBusyError, OutputError,  # noqa: F401
                            OutputExistsError)
from kneerig.inputs import file_kind

LOCK_SUFFIX = ".lock"
PART_SUFFIX = ".part"
DIRECTORY_LOCK = ".kneerig.lock"
"""The lock file inside a directory output (hidden: no reader of a result directory lists it)."""
OUTPUT_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)
"""``OSError`` numbers that mean "the output cannot be written" (disk full, file too large)."""
MIN_FREE_BYTES = 64 * 1024
"""Free space below which a target file system counts as full (pre-check and rerun's sink)."""

_STAGED: dict[str, tuple[str, str]] = {}
# every transaction not yet closed, so that the command line can abort what a signal left open
# (a SIGTERM landing between the staging of a temporary file and the caller's try/finally)
_OPEN: set["OutputTransaction"] = set()
"""Temporary files staged by an open transaction of this process: ``{tmp: (option, path)}``."""


def file_mode() -> int:
    """The mode of every output: ``0o666 & ~umask``."""
    try:  # read without setting it (os.umask is process-wide: rerun's threads create files)
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def write_error(option: str, path: str, error: OSError) -> OutputError:
    """The one-line error of a failed write of ``option``'s ``path``."""
    why = error.strerror or str(error)
    if error.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(f"{option} {path}: not writable ({why})")
    if error.errno in (errno.ENOSPC, errno.EDQUOT):  # EDQUOT: the user's share is full
        why = "no space left on device"
    return OutputError(f"{option} {path}: cannot write ({why}); nothing was replaced")


def free_bytes(directory: str) -> int | None:
    """Bytes available to this user on ``directory``'s file system (None if unknown)."""
    try:
        st = os.statvfs(directory)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


@dataclass
class _Input:
    option: str
    path: str
    key: tuple[int, int]


@dataclass
class _Output:
    option: str
    path: str          # as given (for messages)
    target: str        # absolute path
    tmp: str | None    # staged temp file (None: claimed for direct writing)
    existed: bool
    lock_fd: int       # -1: no lock of its own (a member of a claimed directory)
    lock_path: str
    adopted: bool = False  # ``tmp`` is a finished file the caller made (not removed on failure)
    kind: str = "file"     # "file", "directory" or "member"
    replace: bool = False  # a member that may replace an existing file without --force
    created: list[str] = field(default_factory=list)  # directories this claim created
    done: bool = False     # committed (a member committed early)


class OutputTransaction:
    """All outputs of one command: checked and locked at once, committed together.

    Parameters
    ----------
    inputs : iterable of (option, path)
        Every file the command reads (``None`` paths are skipped). No output may be one of them.
        Directories whose files are read: :meth:`add_input` with ``reads``.
    force : bool
        Replace existing outputs (``--force``).

    Notes
    -----
    Use as a context manager (commit on normal exit, abort on an exception) or call
    :meth:`commit` / :meth:`close` explicitly. Multi-file commits are not atomic as a whole:
    every target is re-checked before the first :func:`os.replace`, then all are moved.
    """

    def __init__(self, *, inputs: Iterable[tuple[str, str | os.PathLike[str] | None]] = (),
                 force: bool = False) -> None:
        self.force = bool(force)
        self.inputs: list[_Input] = []
        self.outputs: list[_Output] = []
        self.committed = False
        self.closed = False
        _OPEN.add(self)
        for option, path in inputs:
            self.add_input(option, path)

    # ----------------------------------------------------------------------------------------
    def __enter__(self) -> "OutputTransaction":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:  # noqa: ANN001
        if exc_type is None:
            self.commit()
        else:
            self.close()

    # ----------------------------------------------------------------------------------------
    def add_input(self, option: str, path: str | os.PathLike[str] | None, *,
                  reads: Iterable[str] = ()) -> None:
        """Declare ``path`` as one of the command's inputs (no output may replace it).

        A directory with ``reads`` (glob patterns relative to it, ``**`` for any depth) declares
        every file matching them; a directory without is declared as itself. A missing input is
        its reader's error to report (nothing to protect). An output already claimed that is
        this input is refused now (:class:`~kneerig.errors.BadInputError`).
        """
        if path is None:
            return
        p = os.fspath(path)
        try:
            st = os.stat(p)
        except OSError:
            return
        found = [(p, st)]
        if stat.S_ISDIR(st.st_mode) and reads:
            import glob

            found = []
            for pattern in reads:
                for name in glob.glob(os.path.join(glob.escape(p), pattern), recursive=True,
                                      include_hidden=True):
                    try:
                        found.append((name, os.stat(name)))
                    except OSError:
                        continue
        known = {i.key for i in self.inputs}
        for name, s in found:
            key = (s.st_dev, s.st_ino)
            if key in known:
                continue
            known.add(key)
            inp = _Input(option, name, key)
            self.inputs.append(inp)
            for out in self.outputs:
                if out.kind != "directory" and _same_file(out.target, key):
                    raise BadInputError(f"{out.option} {out.path} is the input {option} {name}; "
                                        "kneerig never writes over its input")

    def _check(self, option: str, path: str, *, new_only: bool = False,
               replace: bool = False) -> tuple[str, bool]:
        """Validate ``path`` as ``option``'s output file: (absolute target, existed)."""
        if not path:
            raise BadInputError(f"{option} needs a path")
        target = os.path.abspath(path)
        directory = os.path.dirname(target)
        if not os.path.isdir(directory):
            what = "is not a directory" if os.path.exists(directory) else "does not exist"
            raise BadInputError(f"{option} {path}: {directory} {what}")
        for other in self.outputs:
            if other.target == target and other.option != option:
                raise BadInputError(f"{option} {path} is also the output of {other.option}")
        try:
            st = os.lstat(target)
        except FileNotFoundError:
            return target, False
        except OSError as error:
            raise write_error(option, path, error) from None
        if stat.S_ISLNK(st.st_mode):
            try:
                real = os.stat(target)
            except OSError:
                real = None
            for inp in self.inputs:
                if real is not None and (real.st_dev, real.st_ino) == inp.key:
                    raise BadInputError(f"{option} {path} is the input {inp.option} {inp.path} "
                                        "(through a symbolic link); kneerig never writes over "
                                        "its input")
            raise BadInputError(f"{option} {path} is a symbolic link; give the real path "
                                "(kneerig does not write through or replace links)")
        for inp in self.inputs:
            if (st.st_dev, st.st_ino) == inp.key:
                raise BadInputError(f"{option} {path} is the input {inp.option} {inp.path}; "
                                    "kneerig never writes over its input")
        if not stat.S_ISREG(st.st_mode):
            raise BadInputError(f"{option} {path} is {file_kind(st.st_mode)}, not a regular file")
        if new_only:
            raise OutputExistsError(f"{option} {path} exists (a previous session's partial "
                                    "recording?); move it away first")
        if not (self.force or replace):
            raise OutputExistsError(f"{option} {path} exists (use --force to overwrite)")
        return target, True

    def _lock(self, option: str, path: str, lock_path: str) -> int:
        import fcntl

        for _attempt in range(5):
            try:
                fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC,
                             file_mode())
            except OSError as error:
                raise write_error(option, path, error) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutputBusyError(f"{option} {path} is being written by another kneerig "
                                      "process") from None
            except OSError as error:
                os.close(fd)
                raise write_error(option, path, error) from None
            # the lock file may have been removed (and recreated) by its last holder meanwhile
            try:
                same = os.path.samestat(os.fstat(fd), os.lstat(lock_path))
            except OSError:
                same = False
            if same:
                return fd
            os.close(fd)
        raise OutputBusyError(f"{option} {path} is being written by another kneerig process")

    def _find(self, option: str, target: str) -> _Output | None:
        for out in self.outputs:
            if out.option == option and out.target == target and not out.done:
                return out
        return None

    def _register(self, option: str, path: str, *, stage: bool, new_only: bool = False) -> _Output:
        # the lock file and the temporary file are created first and recorded next: a signal in
        # between would leave a file that no cleanup knows of (CI saw both)
        with signals_deferred():
            return self._register_now(option, path, stage=stage, new_only=new_only)

    def _register_now(self, option: str, path: str, *, stage: bool, new_only: bool) -> _Output:
        path = os.fspath(path)
        out = self._find(option, os.path.abspath(path))
        if out is None:
            target, existed = self._check(option, path, new_only=new_only)
            directory, name = os.path.split(target)
            lock_path = os.path.join(directory, f".{name}{LOCK_SUFFIX}")
            fd = self._lock(option, path, lock_path)
            # re-check under the lock: another writer may have finished between check and lock
            try:
                target, existed = self._check(option, path, new_only=new_only)
            except BaseException:
                _release(fd, lock_path)
                raise
            out = _Output(option, path, target, None, existed, fd, lock_path)
            self.outputs.append(out)
            _remove_abandoned_parts(target)
        if stage and out.tmp is None:
            self._stage(out)
        return out

    def _stage(self, out: _Output) -> None:
        directory, name = os.path.split(out.target)
        free = free_bytes(directory)
        if free is not None and free < MIN_FREE_BYTES:
            raise OutputError(f"{out.option} {out.path}: cannot write (no space left on device); "
                              "nothing was replaced")
        try:
            tfd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=PART_SUFFIX, dir=directory)
        except OSError as error:
            raise write_error(out.option, out.path, error) from None
        out.tmp = tmp
        _STAGED[tmp] = (out.option, out.path)
        try:
            os.fchmod(tfd, file_mode())
        finally:
            os.close(tfd)

    # ----------------------------------------------------------------------------------------
    def check(self, option: str, path: str | os.PathLike[str]) -> bool:
        """Check ``path`` as ``option``'s output without locking it; True if it exists."""
        out = self._find(option, os.path.abspath(os.fspath(path)))
        return out.existed if out is not None else self._check(option, os.fspath(path))[1]

    def path(self, option: str, path: str | os.PathLike[str]) -> str:
        """Check and lock ``option``'s output ``path``; the temporary file to write instead.

        The temporary file exists (empty, mode :func:`file_mode`); write it by path (truncate
        or replace it). It is moved onto ``path`` by :meth:`commit`. Calling it again for the
        same option and path returns the same temporary file.
        """
        out = self._register(option, path, stage=True)
        return out.tmp  # type: ignore[return-value]

    def claim(self, option: str, path: str | os.PathLike[str], *, new_only: bool = False,
              kind: str = "file") -> bool:
        """Check and lock ``path`` for direct writing (no temporary file); True if it exists.

        ``new_only``: refuse an existing file even with ``--force``. The caller writes the path
        itself and keeps whatever it wrote on failure (e.g. a crash-safe partial recording).
        ``kind="directory"``: claim a directory output (see :meth:`directory`).
        """
        if kind == "directory":
            return self.directory(option, path)
        if kind != "file":
            raise ValueError(f"kind must be 'file' or 'directory', got {kind!r}")
        return self._register(option, path, stage=False, new_only=new_only).existed

    def directory(self, option: str, path: str | os.PathLike[str]) -> bool:
        """Claim the directory output ``path``: create it (and missing parents) if need be and
        lock it for the whole command; True if it existed. Its files are :meth:`member` s.

        On :meth:`close` without a commit of any member, directories this claim created are
        removed again if nothing but the lock is in them.
        """
        with signals_deferred():
            return self._directory_now(option, os.fspath(path))

    def _directory_now(self, option: str, path: str) -> bool:
        if not path:
            raise BadInputError(f"{option} needs a path")
        target = os.path.abspath(path)
        for out in self.outputs:
            if out.kind == "directory" and out.target == target:
                return out.existed
        try:
            st = os.lstat(target)
        except FileNotFoundError:
            st = None
        except OSError as error:
            raise write_error(option, path, error) from None
        if st is not None and stat.S_ISLNK(st.st_mode):
            raise BadInputError(f"{option} {path} is a symbolic link; give the real path "
                                "(kneerig does not write through or replace links)")
        if st is not None and not stat.S_ISDIR(st.st_mode):
            what = "a file" if stat.S_ISREG(st.st_mode) else file_kind(st.st_mode)
            raise BadInputError(f"{option} {path} exists and is {what}, not a directory")
        created: list[str] = []
        if st is None:
            missing = []
            here = target
            while not os.path.exists(here):
                missing.append(here)
                parent = os.path.dirname(here)
                if parent == here:
                    break
                here = parent
            if not os.path.isdir(here):
                raise BadInputError(f"{option} {path}: {here} is not a directory")
            for d in reversed(missing):
                try:
                    os.mkdir(d)
                except FileExistsError:
                    if not os.path.isdir(d):
                        raise BadInputError(f"{option} {path}: {d} is not a directory") from None
                    continue
                except OSError as error:
                    _remove_empty(created)
                    raise OutputError(f"{option} {path}: cannot create the directory "
                                      f"({error.strerror or error})") from None
                created.append(d)
        lock_path = os.path.join(target, DIRECTORY_LOCK)
        try:
            fd = self._lock(option, path, lock_path)
        except BaseException:
            _remove_empty(created)
            raise
        self.outputs.append(_Output(option, path, target, None, st is not None, fd, lock_path,
                                    kind="directory", created=created))
        return st is not None

    def member(self, option: str, name: str, *, replace: bool | None = None) -> str:
        """The temporary file to write for ``name`` inside ``option``'s claimed directory.

        The member obeys every rule of a file output; an existing file is replaced only with
        ``--force``, or when ``replace`` (the command's own earlier result: a cache, a result it
        recomputes). Moved into place by :meth:`commit` (all, or this member: ``commit(path)``).
        """
        with signals_deferred():
            out = self._member(option, name, replace=replace)
            if out.tmp is None:
                self._stage(out)
            return out.tmp  # type: ignore[return-value]

    def check_member(self, option: str, name: str, *, replace: bool | None = None) -> bool:
        """Check ``name`` as a member of ``option``'s claimed directory without staging it (a
        command that writes its members later, all checked first); True if it exists."""
        full, shown = self._member_path(option, name)
        return self._check(option, shown, replace=bool(replace))[1]

    def _member_path(self, option: str, name: str) -> tuple[str, str]:
        """(absolute path, path as shown) of ``name`` inside ``option``'s claimed directory."""
        owner = next((o for o in self.outputs if o.kind == "directory" and o.option == option),
                     None)
        if owner is None:
            raise KeyError(f"{option} is not a claimed directory output")
        if not name or os.sep in name or name in (".", "..") or name == DIRECTORY_LOCK:
            raise BadInputError(f"{option}: {name!r} cannot name a file in it")
        return os.path.join(owner.target, name), os.path.join(owner.path, name)

    def _member(self, option: str, name: str, *, replace: bool | None) -> _Output:
        """``name``'s output inside ``option``'s claimed directory, checked (an open one of the
        same name is returned as it is)."""
        full, shown = self._member_path(option, name)
        for other in self.outputs:
            if other.target == full and not other.done and other.tmp is not None:
                return other
        target, existed = self._check(option, shown, replace=bool(replace))
        out = _Output(option, shown, target, None, existed, -1, "", kind="member",
                      replace=bool(replace))
        self.outputs.append(out)
        _remove_abandoned_parts(target)
        return out

    def adopt_member(self, option: str, name: str, finished: str | os.PathLike[str], *,
                     replace: bool | None = None) -> None:
        """At commit, move the finished file ``finished`` (made by the caller on the same file
        system) onto ``name`` inside ``option``'s claimed directory; checked like :meth:`member`."""
        with signals_deferred():
            out = self._member(option, name, replace=replace)
            if out.tmp is not None and not out.adopted:  # staged already: the finished file wins
                _unlink(out.tmp)
                _STAGED.pop(out.tmp, None)
            out.tmp = os.path.abspath(os.fspath(finished))
            out.adopted = True

    def discard(self, tmp: str) -> None:
        """Remove the staged temporary file ``tmp`` (a member the command will not write)."""
        for out in self.outputs:
            if out.tmp == tmp and not out.adopted and not out.done:
                _unlink(tmp)
                _STAGED.pop(tmp, None)
                out.tmp = None
                out.done = True
        self._forget_finished_members()

    def adopt(self, option: str, finished: str | os.PathLike[str]) -> None:
        """At commit, move the finished file ``finished`` onto ``option``'s claimed target."""
        for out in self.outputs:
            if out.option == option and out.tmp is None and out.kind == "file":
                out.tmp = os.path.abspath(os.fspath(finished))
                out.adopted = True
                return
        raise KeyError(option)

    def write_text(self, option: str, path: str | os.PathLike[str], text: str, *,
                   newline: str | None = None) -> None:
        """Stage ``text`` as ``option``'s output ``path`` (UTF-8; checked now unless
        :meth:`path` already staged it)."""
        target = os.path.abspath(os.fspath(path))
        staged = [o.tmp for o in self.outputs if o.option == option and o.target == target
                  and o.tmp is not None and not o.adopted and not o.done]
        tmp = staged[0] if staged else self.path(option, path)
        write_file(tmp, text, option=option, path=os.fspath(path), newline=newline)

    # ----------------------------------------------------------------------------------------
    def commit(self, *only: str) -> None:
        """Move staged files into place. With no argument: every one, then release the locks
        (the transaction is over). With temporary paths or targets: just those, now (a member
        committed as its result arrives); the transaction stays open."""
        if self.closed:
            return
        if only:
            wanted = {os.path.abspath(os.fspath(p)) for p in only}
            chosen = [o for o in self.outputs if o.tmp is not None and not o.done
                      and (o.tmp in wanted or o.target in wanted)]
            self._move_into_place(chosen)
            return
        try:
            self._move_into_place([o for o in self.outputs if o.tmp is not None and not o.done])
            self.committed = True
        finally:
            self.close()

    def _move_into_place(self, chosen: list[_Output]) -> None:
        raise_swallowed_stop()  # a command stopped where Python could not say so moves nothing
        for out in chosen:  # every target still what it was when checked, and not an input
            try:
                st = os.lstat(out.target)
            except FileNotFoundError:
                st = None
            except OSError as error:
                raise write_error(out.option, out.path, error) from None
            if st is not None and not stat.S_ISREG(st.st_mode):
                raise OutputError(f"{out.option} {out.path} became {file_kind(st.st_mode)} while "
                                  "kneerig ran; nothing was replaced")
            if st is not None:
                for inp in self.inputs:
                    if (st.st_dev, st.st_ino) == inp.key:
                        raise BadInputError(f"{out.option} {out.path} is the input {inp.option} "
                                            f"{inp.path}; kneerig never writes over its input")
            if not out.adopted:
                try:
                    fd = os.open(out.tmp, os.O_RDONLY)  # type: ignore[arg-type]
                    try:
                        os.fsync(fd)
                    finally:
                        os.close(fd)
                except OSError as error:
                    raise write_error(out.option, out.path, error) from None
        done: list[str] = []
        for out in chosen:
            try:
                _move(out.tmp, out.target, clobber=self.force or out.existed or out.replace)  # type: ignore[arg-type]
            except FileExistsError:
                raise OutputExistsError(f"{out.option} {out.path} was created by another "
                                        "program while kneerig ran; it was kept"
                                        + _replaced(done)) from None
            except OSError as error:
                raise OutputError(str(write_error(out.option, out.path, error))
                                  .replace("; nothing was replaced", "") + _replaced(done)) from None
            done.append(f"{out.option} {out.path}")
            _STAGED.pop(out.tmp, None)  # type: ignore[arg-type]
            if not out.adopted:
                out.tmp = None
            out.done = True
            for owner in self.outputs:  # a directory with a result in it is kept
                if owner.kind == "directory" and out.target.startswith(owner.target + os.sep):
                    owner.created.clear()
        for directory in {os.path.dirname(o.target) for o in chosen}:
            _fsync_dir(directory)
        self._forget_finished_members()

    def _forget_finished_members(self) -> None:
        """Members committed or discarded hold no lock and need no cleanup: dropped, so that a
        batch of many results does not scan all of them for each new one."""
        self.outputs = [o for o in self.outputs if not (o.kind == "member" and o.done)]

    def close(self) -> None:
        """Abort what is not committed: remove staged files, release the locks. Idempotent."""
        if self.closed:
            return
        with signals_deferred():  # a second Ctrl-C must not cut the cleanup short
            self._close_now()

    def _close_now(self) -> None:
        self.closed = True
        _OPEN.discard(self)
        for out in self.outputs:
            if out.tmp is not None and not out.adopted and not out.done:
                _unlink(out.tmp)
                _STAGED.pop(out.tmp, None)
        for out in self.outputs:
            if out.lock_fd >= 0:
                _release(out.lock_fd, out.lock_path)
            if out.kind == "directory" and out.created:
                _remove_empty(out.created)

    abort = close


_SWALLOWED: list[BaseException] = []
"""The interrupts that Python dropped (:func:`swallowed_stop`), not yet raised again."""


def swallowed_stop(stop: BaseException) -> None:
    """Remember a Ctrl-C or SIGTERM whose exception Python dropped: its handler ran inside a
    weakref callback or a finalizer (the signal landed while one ran), where an exception is
    printed as "Exception ignored" and the code goes on. The next commit raises it instead of
    moving anything into place (:func:`raise_swallowed_stop`): a stopped command leaves nothing."""
    _SWALLOWED.append(stop)


def forget_swallowed_stops() -> None:
    """Drop what :func:`swallowed_stop` remembered (a command starts or has ended)."""
    _SWALLOWED.clear()


def raise_swallowed_stop() -> None:
    """Raise the interrupt :func:`swallowed_stop` remembered, if any (once)."""
    if _SWALLOWED:
        stop = _SWALLOWED[-1]
        _SWALLOWED.clear()
        raise stop


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM for the block; hand them to their own handlers after it.

    Python runs signal handlers in the main thread only, so code on any other thread is never
    interrupted by one and needs no holding. A signal whose handler was not set from Python is
    left alone. A signal landing while the handlers are put back is handed on at once.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[tuple[int, object]] = []
    previous: dict[int, object] = {}
    over = False

    def deliver(signum: int, frame: object) -> None:
        handler = previous[signum]
        if handler == signal.SIG_IGN:
            return
        if handler == signal.SIG_DFL:
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
            return
        handler(signum, frame)  # type: ignore[operator]

    def hold(signum: int, frame: object) -> None:
        if over:
            deliver(signum, frame)
        else:
            held.append((signum, frame))

    try:
        for signum in (signal.SIGINT, signal.SIGTERM):
            handler = signal.getsignal(signum)
            if handler is None:  # set outside Python: it cannot be put back
                continue
            previous[signum] = handler
            signal.signal(signum, hold)
        yield
    finally:
        over = True
        for signum, handler in previous.items():
            signal.signal(signum, handler)  # type: ignore[arg-type]
        for signum, frame in held:
            deliver(signum, frame)


PATHS_ATTRIBUTE = "__kneerig_paths__"
"""The attribute :func:`declares` sets on an API function."""


def declares(*, inputs: tuple[str, ...] = (), outputs: tuple[str, ...] = (),
             directories: tuple[str, ...] = ()):  # noqa: ANN201
    """Declare which parameters of an API function are paths it reads (``inputs``), files it
    writes (``outputs``) or directories it writes (``directories``): the API's counterpart of
    :func:`kneerig.argtypes.input_path` / ``output_path``, so that the test suite can hold every
    writer of the API to the output rules, as it does every command's outputs."""
    def mark(function):  # noqa: ANN001, ANN202
        setattr(function, PATHS_ATTRIBUTE, {"inputs": tuple(inputs), "outputs": tuple(outputs),
                                            "directories": tuple(directories)})
        return function
    return mark


_CURRENT: ContextVar["OutputTransaction | None"] = ContextVar("kneerig_output_transaction",
                                                               default=None)


def current() -> "OutputTransaction | None":
    """The transaction of the command running in this context (:func:`kneerig.cli.main`'s), if
    one is open."""
    tx = _CURRENT.get()
    return tx if tx is not None and not tx.closed else None


@contextlib.contextmanager
def transaction(*, inputs: Iterable[tuple[str, str | os.PathLike[str] | None]] = (),
                force: bool = False) -> Iterator["OutputTransaction"]:
    """The output transaction of library code: the command's own when one is open (``inputs``
    are added to it; the files staged in the block are moved into place when it ends normally,
    the locks held until the command ends), else a new one, current for the block, committed
    when the block ends normally and aborted on an exception (the API)."""
    tx = current()
    if tx is not None:
        for option, path in inputs:
            tx.add_input(option, path)
        before = {id(o): (o, o.tmp) for o in tx.outputs}  # (the object kept: its id stays its)
        yield tx
        # the files staged in the block are moved into place as it ends (as with a transaction
        # of its own: the code after it may read them); on an exception, the command aborts
        staged = [o.tmp for o in tx.outputs if o.tmp is not None and not o.done
                  and before.get(id(o), (None, None))[1] != o.tmp]
        if staged:
            tx.commit(*staged)
        return
    with OutputTransaction(inputs=inputs, force=force) as tx:
        token = _CURRENT.set(tx)
        try:
            yield tx
        finally:
            _CURRENT.reset(token)


def begin(*, inputs: Iterable[tuple[str, str | os.PathLike[str] | None]] = (),
          force: bool = False) -> "OutputTransaction":
    """The command's transaction when one is open (``inputs`` added), else a new one, for code
    that commits and closes it explicitly (a recording that is replaced only if it completed)."""
    tx = current()
    if tx is None:
        return OutputTransaction(inputs=inputs, force=force)
    for option, path in inputs:
        tx.add_input(option, path)
    return tx


@contextlib.contextmanager
def running(tx: "OutputTransaction") -> Iterator["OutputTransaction"]:
    """Make ``tx`` the current transaction for the block (the command line's, for a handler)."""
    token = _CURRENT.set(tx)
    try:
        yield tx
    finally:
        _CURRENT.reset(token)


def write_file(tmp: str, data: str | bytes, *, option: str, path: str,
               newline: str | None = None) -> None:
    """Write ``data`` (text as UTF-8, or bytes) to the staged file ``tmp`` (:meth:`~
    OutputTransaction.commit` fsyncs it before the move); a failure is :func:`write_error`'s one
    line about ``option``'s ``path``."""
    mode = {"mode": "wb"} if isinstance(data, bytes) else {"mode": "w", "encoding": "utf-8",
                                                          "newline": newline}
    try:
        with open(tmp, **mode) as handle:
            handle.write(data)
    except OSError as error:
        raise write_error(option, path, error) from None


def open_transactions() -> set["OutputTransaction"]:
    """The transactions of this process that are not closed yet (a copy)."""
    return set(_OPEN)


def close_transactions(keep: set["OutputTransaction"] = frozenset()) -> None:  # type: ignore[assignment]
    """Close every open transaction except ``keep``: what is not committed is removed."""
    for tx in list(_OPEN):
        if tx not in keep:
            tx.close()


def _remove_abandoned_parts(target: str) -> None:
    """Remove ``.NAME.XXXXXXXX.part`` files of ``target`` (``tempfile.mkstemp``'s names) that no
    transaction of this process staged: the caller holds the target's lock, so no kneerig
    process is writing them (a SIGKILLed command left them)."""
    import re

    directory, name = os.path.split(target)
    pattern = re.compile(rf"^\.{re.escape(name)}\.[A-Za-z0-9_]{{8}}{re.escape(PART_SUFFIX)}$")
    try:
        names = os.listdir(directory or ".")
    except OSError:
        return
    for entry in names:
        full = os.path.join(directory, entry)
        if pattern.match(entry) and full not in _STAGED:
            try:
                if stat.S_ISREG(os.lstat(full).st_mode):
                    os.unlink(full)
            except OSError:
                pass


def staged_target(path: str | os.PathLike[str]) -> tuple[str, str] | None:
    """``(option, path)`` if ``path`` is a temporary file staged by an open transaction of this
    process (write it directly: the transaction commits it), else None."""
    return _STAGED.get(os.path.abspath(os.fspath(path)))


def partial_path(path: str | os.PathLike[str]) -> str:
    """Where ``simulate --force`` records before replacing ``path``: ``X.partial.mcap``."""
    p = os.fspath(path)
    stem = p[:-len(".mcap")] if p.endswith(".mcap") else p
    return stem + ".partial.mcap"


def _replaced(done: list[str]) -> str:
    return f" (already in place: {', '.join(done)})" if done else "; nothing was replaced"


def _move(tmp: str, target: str, *, clobber: bool) -> None:
    """``os.replace``; without ``clobber`` a file that appeared meanwhile is never replaced
    (``os.link`` fails on an existing name; file systems without hard links fall back)."""
    if not clobber:
        try:
            os.link(tmp, target)
        except FileExistsError:
            raise
        except OSError as error:
            if error.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
                raise
        else:
            os.unlink(tmp)
            return
    os.replace(tmp, target)


def _release(fd: int, lock_path: str) -> None:
    try:
        if os.path.samestat(os.fstat(fd), os.lstat(lock_path)):
            os.unlink(lock_path)  # still holding the lock: nobody else owns this file
    except OSError:
        pass
    try:
        os.close(fd)
    except OSError:
        pass


def _same_file(path: str, key: tuple[int, int]) -> bool:
    try:
        st = os.stat(path)
    except OSError:
        return False
    return (st.st_dev, st.st_ino) == key


def _remove_empty(created: list[str]) -> None:
    """Remove the directories a claim created (deepest first) if they hold nothing but a lock
    (a failed command leaves no empty output directory behind)."""
    for d in sorted(created, key=len, reverse=True):
        try:
            names = os.listdir(d)
        except OSError:
            continue
        if set(names) <= {DIRECTORY_LOCK}:
            for n in names:
                _unlink(os.path.join(d, n))
            try:
                os.rmdir(d)
            except OSError:
                pass


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _fsync_dir(directory: str) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


__all__ = [
    "OutputTransaction",
    "current",
    "transaction",
    "begin",
    "running",
    "write_file",
    "OutputError",
    "OutputBusyError",
    "file_mode",
    "free_bytes",
    "write_error",
    "staged_target",
    "partial_path",
    "MIN_FREE_BYTES",
    "OUTPUT_ERRNOS",
]
