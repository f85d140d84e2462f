"""A command's arguments from Python keywords: what lets an API function take the command line's
options as keywords and call the library entry the command's handler calls (one core, thin doors).

A keyword is an option's destination (``rate_hz`` for ``--rate``, ``hold_s`` for ``--hold-s``);
its value is converted and checked by the option's own ``type`` and ``choices`` (the one
definition of its bounds), and the error names the keyword.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence
from typing import Any

from kneerig.errors import BadInputError


class _Refusing(argparse.ArgumentParser):
    """A parser whose errors are :class:`BadInputError` (never SystemExit)."""

    def error(self, message: str) -> Any:  # noqa: D102
        raise BadInputError(" ".join(message.split()))


def subcommands(parser: argparse.ArgumentParser) -> tuple[str | None, dict[str, argparse.ArgumentParser]]:
    """The destination and the parsers of ``parser``'s sub-commands ((None, {}) if it has none)."""
    sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
    return (None, {}) if sub is None else (sub.dest, sub.choices)


def command_parser(register: Callable[[Any], None], command: str) -> argparse.ArgumentParser:
    """The sub-parser of ``command`` as ``register`` (a stage's registrar) declares it; a
    command of two words (``"import simvitro"``) is the second's parser inside the first's."""
    root = _Refusing(prog="kneerig", add_help=False)
    register(root.add_subparsers(dest="command", parser_class=_Refusing))
    parser: argparse.ArgumentParser = root
    for name in command.split():
        choices = subcommands(parser)[1]
        if name not in choices:
            raise ValueError(f"{register!r} registers no {command!r} command")
        parser = choices[name]
    return parser


def keywords(parser: argparse.ArgumentParser, *, exclude: Sequence[str] = ()) -> list[str]:
    """The keywords ``parser`` takes (its options' destinations), in declaration order."""
    return [a.dest for a in parser._actions
            if a.option_strings and a.dest not in ("help", *exclude) and a.dest != argparse.SUPPRESS]


def namespace_from_keywords(parser: argparse.ArgumentParser, argv: Sequence[str], options: dict[str, Any],
                            *, exclude: Sequence[str] = (), what: str = "") -> argparse.Namespace:
    """``parser.parse_args(argv)`` (the required arguments), then each of ``options`` set by
    its destination, converted by the option's ``type`` and checked against its ``choices``.

    Raises
    ------
    BadInputError
        An unknown keyword (the known ones listed), or a value the option refuses.
    """
    args = parser.parse_args(list(argv))
    by_dest = {a.dest: a for a in parser._actions if a.option_strings and a.dest not in exclude}
    label = f"{what}(): " if what else ""
    unknown = sorted(k for k in options if k not in by_dest or k == "help")
    if unknown:
        raise BadInputError(f"{label}unknown option(s) {', '.join(unknown)}; options: "
                            f"{', '.join(keywords(parser, exclude=exclude))}")
    for key, value in options.items():
        action = by_dest[key]
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            if not isinstance(value, bool):
                raise BadInputError(f"{label}{key} must be True or False, got {value!r}")
            setattr(args, key, value if isinstance(action, argparse._StoreTrueAction) else not value)
            continue
        if value is None:
            setattr(args, key, None)
            continue
        many = action.nargs not in (None, "?")
        values = list(value) if many and isinstance(value, (list, tuple)) else [value]
        if not many and isinstance(value, (list, tuple)):
            values = [",".join(str(v) for v in value)]  # comma-separated options (--loads 0,1,2)
        converted = []
        for v in values:
            if isinstance(v, os.PathLike):  # a path option given as a Path
                v = os.fspath(v)
            text = v if isinstance(v, str) else repr(v) if isinstance(v, float) else str(v)
            try:
                x = action.type(text) if action.type is not None else text
            except (argparse.ArgumentTypeError, TypeError, ValueError) as error:
                raise BadInputError(f"{label}{key}: {error}") from None
            if action.choices is not None and x not in action.choices:
                raise BadInputError(f"{label}{key} must be one of {', '.join(map(str, action.choices))}, "
                                    f"got {v!r}")
            converted.append(x)
        setattr(args, key, converted if many else converted[0])
    return args


__all__ = ["command_parser", "keywords", "namespace_from_keywords", "subcommands"]
