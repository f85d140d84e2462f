"""Opening a user's input file: the one place that turns a missing file, a directory, a FIFO
or an OS error into one line, and the one streamed SHA-256 of a file.

A FIFO or a device is refused before anything reads it (``O_NONBLOCK`` open, then ``fstat``): a
FIFO given as a recording would otherwise block for ever, a device never end.
"""

from __future__ import annotations

import os
import stat
from typing import IO

from kneerig.errors import BadInputError, KneerigError


def file_kind(mode: int) -> str:
    """``"a directory"``, ``"a FIFO"``, ... for an ``st_mode`` that is not a regular file."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return name
    return "not a regular file"


def open_input(path: str | os.PathLike[str], *, label: str,
               error: type[KneerigError] = BadInputError) -> IO[bytes]:
    """Open ``path`` for binary reading, or raise ``error("<label>: <why>")`` (one line).

    ``label`` names the input as the user gave it (``"x.mcap: cannot open recording"``,
    ``"--geometry 'g.json'"``). Why: ``it does not exist``, ``it is a directory``, ``it is a FIFO,
    not a regular file``, or the OS's reason (``it cannot be read (Permission denied)``).

    Examples
    --------
    >>> open_input("/no/such.mcap", label="/no/such.mcap: cannot open recording")
    Traceback (most recent call last):
    ...
    kneerig.errors.BadInputError: /no/such.mcap: cannot open recording: it does not exist
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error(f"{label}: it does not exist") from None
    except IsADirectoryError:
        raise error(f"{label}: it is a directory") from None
    except OSError as exc:
        raise error(f"{label}: it cannot be read ({exc.strerror or exc})") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = file_kind(mode)
            raise error(f"{label}: it is {kind}" + ("" if kind == "a directory" else ", not a regular file"))
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def sha256_file(path: str | os.PathLike[str], *, label: str | None = None) -> str:
    """SHA-256 hex digest of a file, streamed in 1 MiB blocks (``label``: see :func:`open_input`)."""
    import hashlib

    h = hashlib.sha256()
    with open_input(path, label=label or f"{os.fspath(path)}: cannot hash") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


__all__ = ["file_kind", "open_input", "sha256_file"]
