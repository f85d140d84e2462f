"""The one reader of JSON files named on a command line (``--geometry``, ``--calibration``,
``--specimen``, ``--stiffness``, ...).

Every way a user's file can be wrong (missing, a directory, unreadable, larger than
:data:`MAX_JSON_BYTES`, not UTF-8, not JSON, ``NaN``/``Infinity``, nested too deep, top level not
an object) ends in one :class:`~kneerig.errors.BadFileError` line naming the option and the file.
"""

from __future__ import annotations

import json
import os
from typing import Any

from kneerig.errors import BadFileError

MAX_JSON_BYTES = 64 * 1024 * 1024
"""Largest JSON file read (64 MiB): a knee, a calibration or a result is a few kB."""


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a finite number")


def parse_json_text(text: str | bytes, *, what: str) -> dict[str, Any]:
    """Parse a JSON document that must be an object; ``what`` names it in the one-line error."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as error:
            raise BadFileError(f"{what} is not UTF-8 text (invalid byte at offset {error.start})") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as error:
        raise BadFileError(f"{what} is not valid JSON ({error.msg} at line {error.lineno} "
                           f"column {error.colno})") from None
    except RecursionError:
        raise BadFileError(f"{what} is nested too deeply to be read as JSON") from None
    except ValueError as error:  # NaN / Infinity
        raise BadFileError(f"{what}: {error}") from None
    if not isinstance(doc, dict):
        raise BadFileError(f"{what} must hold a JSON object, got a JSON {type(doc).__name__}")
    return doc


def load_json_file(path: str | os.PathLike[str], *, what: str) -> dict[str, Any]:
    """Read the JSON object in ``path``; ``what`` is the option (``"--geometry"``) or file role.

    Raises
    ------
    BadFileError
        One line: ``"<what> '<path>': <what is wrong>"``.
    """
    from kneerig.inputs import open_input

    label = f"{what} {os.fspath(path)!r}"
    with open_input(path, label=label, error=BadFileError) as fh:
        st = os.fstat(fh.fileno())
        if st.st_size > MAX_JSON_BYTES:
            raise BadFileError(f"{label} is {st.st_size} bytes; a JSON input may be at most "
                               f"{MAX_JSON_BYTES // (1024 * 1024)} MiB")
        try:
            data = fh.read(MAX_JSON_BYTES + 1)
        except OSError as error:
            raise BadFileError(f"{label}: it cannot be read ({error.strerror or error})") from None
    if len(data) > MAX_JSON_BYTES:
        raise BadFileError(f"{label} is larger than {MAX_JSON_BYTES // (1024 * 1024)} MiB")
    return parse_json_text(data, what=label)


__all__ = ["MAX_JSON_BYTES", "load_json_file", "parse_json_text"]
