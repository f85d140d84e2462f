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
