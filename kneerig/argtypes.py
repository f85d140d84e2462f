"""argparse value types shared by every stage's command line (errors are one line, exit 2)."""

from __future__ import annotations

import argparse
import math


def finite_float(text: str) -> float:
    """A finite float (``nan`` and ``inf`` rejected)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def nonnegative_float(text: str) -> float:
    """A finite float >= 0."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def positive_float(text: str) -> float:
    """A finite float > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def positive_int(text: str, *, maximum: int = 10_000_000) -> int:
    """A whole number from 1 to ``maximum``."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1 or value > maximum:
        raise argparse.ArgumentTypeError(f"{text!r} must be between 1 and {maximum}")
    return value


def bounded_float(lo: float, hi: float, *, unit: str = "", lo_open: bool = False):
    """An argparse type: a finite float in ``[lo, hi]`` (``(lo, hi]`` if ``lo_open``)."""
    u = f" {unit}" if unit else ""

    def parse(text: str) -> float:
        value = finite_float(text)
        if (value <= lo if lo_open else value < lo) or value > hi:
            raise argparse.ArgumentTypeError(
                f"{text!r} is out of range: allowed {'>' if lo_open else '>='} {lo:g}{u} and "
                f"<= {hi:g}{u}")
        return value

    parse.__name__ = "number"
    return parse


def bounded_int(lo: int, hi: int):
    """An argparse type: a whole number from ``lo`` to ``hi``."""

    def parse(text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not a whole number") from None
        if not lo <= value <= hi:
            shown = text if len(text) <= 24 else text[:20] + "..."
            raise argparse.ArgumentTypeError(f"{shown} is out of range: allowed {lo} to {hi}")
        return value

    parse.__name__ = "whole number"
    return parse


def available_memory_bytes(default: int = 2 * 1024**3) -> int:
    """``MemAvailable`` from ``/proc/meminfo`` (bytes); ``default`` where that cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return default


def human_bytes(n: float) -> str:
    """``1.2 GB``-style size (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000.0
    return f"{n:.3g} PB"  # pragma: no cover


def path_text(text: str) -> str:
    """A file path option: not empty (an empty path would silently mean "no output"/"default")."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path is not a file")
    if "\x00" in text:
        raise argparse.ArgumentTypeError("a path cannot contain a NUL character")
    return text


# --------------------------------------------------------------------------------------------
# declared inputs and outputs: every path a command reads or writes is declared with its option
# --------------------------------------------------------------------------------------------
PATH_ROLE = "kneerig_path"
"""The attribute of an argparse action that carries its :class:`PathRole`."""

INPUT_CONTENTS = ("recording", "imported", "calibration_session", "specimen", "isl_calibration",
                  "geometry", "fixture", "stiffness", "result", "simvitro", "simvitro_state",
                  "simvitro_setup", "convention", "recordings", "batch_inputs", "batch_results")
"""What a declared input holds (the test suite makes one of each to run every command)."""


class PathRole:
    """What a path option is: an ``input`` or an ``output``, of ``kind`` ``file`` or
    ``directory`` (inputs also ``path``: a file or a directory), with

    - ``reads``: the glob patterns of the files read inside a directory input (``**`` any depth);
    - ``content``: what an input holds (one of :data:`INPUT_CONTENTS`);
    - ``path_of``: the path in the option's parsed value (default: the value itself; ``None``
      when the value names no file);
    - ``template``: how a path is written as the option's text (default ``"{}"``).
    """

    __slots__ = ("role", "kind", "reads", "content", "path_of", "template")

    def __init__(self, role: str, kind: str, *, reads: tuple[str, ...] = (),
                 content: str | None = None, path_of=None, template: str = "{}") -> None:  # noqa: ANN001
        if role not in ("input", "output"):
            raise ValueError(f"role must be 'input' or 'output', got {role!r}")
        if kind not in (("file", "directory", "path") if role == "input" else ("file", "directory")):
            raise ValueError(f"an {role} cannot be of kind {kind!r}")
        if role == "input" and content not in INPUT_CONTENTS:
            raise ValueError(f"an input's content must be one of {INPUT_CONTENTS}, got {content!r}")
        self.role, self.kind, self.reads, self.content = role, kind, tuple(reads), content
        self.path_of, self.template = path_of, template

    def paths(self, value) -> list[str]:  # noqa: ANN001
        """The paths named by a parsed value of the option (a list for ``nargs`` options)."""
        values = value if isinstance(value, list) else [value]
        out = []
        for v in values:
            p = self.path_of(v) if self.path_of is not None and v is not None else v
            if p is not None:
                out.append(str(p))
        return out


def input_path(parser, *flags: str, content: str, kind: str = "file", reads=(), **kw):  # noqa: ANN001
    """Add a path option (or positional) that the command reads; see :class:`PathRole`."""
    kw.setdefault("type", path_text)
    action = parser.add_argument(*flags, **kw)
    setattr(action, PATH_ROLE, PathRole("input", kind, reads=tuple(reads), content=content))
    return action


def output_path(parser, *flags: str, kind: str = "file", path_of=None, template: str = "{}",  # noqa: ANN001
                **kw):
    """Add a path option that the command writes (claimed, locked and checked against every
    input before the command runs: :func:`kneerig.cli.main`); see :class:`PathRole`."""
    kw.setdefault("type", path_text)
    action = parser.add_argument(*flags, **kw)
    setattr(action, PATH_ROLE, PathRole("output", kind, path_of=path_of, template=template))
    return action


def path_role(action) -> PathRole | None:  # noqa: ANN001
    """The declared role of an argparse action (None: not a declared path)."""
    return getattr(action, PATH_ROLE, None)


EXAMPLE = "kneerig_example"
"""The attribute of a command's parser that holds :func:`example`'s arguments."""


def example(parser, *argv: str) -> None:  # noqa: ANN001
    """Record the arguments a quick run of the command needs besides its declared paths (a
    required number, a small protocol): the test suite runs every command of the parser with
    them, on small inputs of each declared content, to hold every output to the rules."""
    setattr(parser, EXAMPLE, [str(a) for a in argv])


def example_of(parser) -> list[str] | None:  # noqa: ANN001
    """:func:`example`'s arguments of a command's parser (None: none recorded)."""
    value = getattr(parser, EXAMPLE, None)
    return list(value) if value is not None else None
