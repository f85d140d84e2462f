"""Options defined once: a dataclass field is the source of a CLI flag, its default and its help.

A field made by :func:`option` carries its flag, argparse type (with its bounds), ``nargs``,
``metavar``, ``choices`` and help text in its metadata; :func:`add_options` turns such fields into
argparse arguments whose help ends with the field's default, and :func:`options_from_args` builds
the dataclass back from the parsed namespace. Imports only the standard library (the command line
builds its parser without numpy).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Iterable
from typing import Any

_KEYS = ("flag", "help", "type", "nargs", "metavar", "choices")


def option(default: Any, *, flag: str, help: str, type: Callable[[str], Any] | None = None,
           nargs: int | str | None = None, metavar: str | tuple[str, ...] | None = None,
           choices: Iterable[Any] | None = None) -> Any:
    """A dataclass field that is also a command-line option.

    Parameters
    ----------
    default
        The one default (immutable: a tuple for ``nargs`` options).
    flag : str
        The option string, e.g. ``"--window-s"``; its ``dest`` is the field's name.
    help : str
        Help text; ``{default}`` in it is replaced by the shown default, else
        ``" (default: ...)"`` is appended.
    type, nargs, metavar, choices
        As for :meth:`argparse.ArgumentParser.add_argument`.
    """
    meta = {"flag": flag, "help": help, "type": type, "nargs": nargs, "metavar": metavar,
            "choices": tuple(choices) if choices is not None else None}
    return dataclasses.field(default=default, metadata=meta)


def same_option(cls: type, name: str, **changes: Any) -> Any:
    """A new field with the default and metadata of ``cls``'s field ``name`` (``changes`` override
    metadata keys, e.g. ``help=``; ``default=`` overrides the default)."""
    f = _field(cls, name)
    meta = dict(f.metadata)
    default = changes.pop("default", f.default)
    unknown = set(changes) - set(_KEYS)
    if unknown:
        raise TypeError(f"unknown option metadata {sorted(unknown)}")
    meta.update(changes)
    return dataclasses.field(default=default, metadata=meta)


def default_of(cls: type, name: str) -> Any:
    """The default of ``cls``'s field ``name`` (works for ``slots=True`` dataclasses too)."""
    f = _field(cls, name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise TypeError(f"{cls.__name__}.{name} has no default")


def show_default(value: Any) -> str:
    """A default as a user would type it: ``20 30`` for a pair, ``%g`` for numbers."""
    if isinstance(value, (tuple, list)):
        return " ".join(show_default(v) for v in value)
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def option_fields(cls: type, names: Iterable[str] | None = None) -> list[dataclasses.Field]:
    """The fields of ``cls`` that are options (in definition order, or in the order of ``names``)."""
    fields = [f for f in dataclasses.fields(cls) if "flag" in f.metadata]
    if names is None:
        return fields
    by_name = {f.name: f for f in fields}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise KeyError(f"{cls.__name__} has no option field(s) {missing}")
    return [by_name[n] for n in names]


def help_text(f: dataclasses.Field) -> str:
    """The help of an option field, with its default shown (``%`` escaped for argparse)."""
    shown = show_default(f.default)
    text = f.metadata["help"]
    text = text.replace("{default}", shown) if "{default}" in text else f"{text} (default: {shown})"
    return text.replace("%", "%%")


def add_options(parser: Any, cls: type, names: Iterable[str] | None = None) -> list[argparse.Action]:
    """Add the option fields of ``cls`` (all, or ``names``) to ``parser`` (a parser or group).

    The argparse default is the field's default (a list for ``nargs`` options, as argparse gives
    parsed values); ``dest`` is the field's name.
    """
    actions = []
    for f in option_fields(cls, names):
        m = f.metadata
        kw: dict[str, Any] = {"dest": f.name, "help": help_text(f)}
        default = f.default
        kw["default"] = list(default) if isinstance(default, tuple) else default
        for key in ("type", "nargs", "metavar", "choices"):
            if m.get(key) is not None:
                kw[key] = m[key]
        actions.append(parser.add_argument(m["flag"], **kw))
    return actions


def option_values(cls: type, args: argparse.Namespace, names: Iterable[str] | None = None
                  ) -> dict[str, Any]:
    """The values of ``cls``'s option fields in ``args`` (pairs as tuples), by field name."""
    out: dict[str, Any] = {}
    for f in option_fields(cls, names):
        if not hasattr(args, f.name):
            continue
        value = getattr(args, f.name)
        if isinstance(f.default, tuple) and isinstance(value, list):
            value = tuple(value)
        out[f.name] = value
    return out


def options_from_args(cls: type, args: argparse.Namespace, **extra: Any) -> Any:
    """Build ``cls`` from the parsed ``args`` (its option fields) and ``extra`` keywords."""
    return cls(**{**option_values(cls, args), **extra})


def _field(cls: type, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{cls.__name__} has no field {name!r}")
