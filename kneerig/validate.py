"""The one set of value validators (numbers, vectors, point lists, stiffness matrices).

A number is a finite ``int``/``float`` (or numpy scalar) that is neither a ``bool`` nor a
string: JSON ``true`` is not 1 N/mm and ``"23.4"`` is not 23.4. One error class per kind of
mistake: :class:`~kneerig.errors.BadValueError` for a value, :class:`~kneerig.errors.StiffnessError`
for a stiffness matrix (:func:`kneerig.elements.validate_stiffness`). Messages name ``name``.

Arrays: vectors ``(size,)``; point lists ``(n, 3)``; matrices ``(rows, cols)``; all float64.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

from kneerig.errors import BadValueError


def _is_number(value: Any) -> bool:
    return (isinstance(value, numbers.Real) and not isinstance(value, bool)
            and type(value).__name__ != "bool_")


def number(value: Any, *, name: str) -> float:
    """``value`` as a finite float; :class:`BadValueError` for bools, strings, NaN, Inf, others."""
    if not _is_number(value):
        raise BadValueError(f"{name} must be a finite number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise BadValueError(f"{name} must be a finite number, got {value!r}")
    return out


def nonnegative(value: Any, *, name: str, unit: str = "") -> float:
    """A finite number >= 0."""
    out = number(value, name=name)
    if out < 0:
        raise BadValueError(f"{name} must be a finite non-negative number{' in ' + unit if unit else ''}, "
                            f"got {value!r}")
    return out


def positive(value: Any, *, name: str, unit: str = "") -> float:
    """A finite number > 0."""
    out = number(value, name=name)
    if out <= 0:
        raise BadValueError(f"{name} must be a finite positive number{' in ' + unit if unit else ''}, "
                            f"got {value!r}")
    return out


def numeric_array(value: Any, *, name: str, ndim: int) -> Any:
    """A float64 array of ``ndim`` dimensions whose every entry passes :func:`number`.

    Nested lists/tuples are walked (no bools, no strings); numeric numpy arrays pass directly.
    Shapes are checked by the callers (so that they can say what shape they need).
    """
    import numpy as np

    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise BadValueError(f"{name} must hold numbers, got an array of {value.dtype}")
        arr = value.astype(float)
    else:
        def walk(v: Any, depth: int) -> None:
            if depth == ndim:
                number(v, name=f"every entry of {name}")
                return
            if not isinstance(v, (list, tuple)):
                raise BadValueError(f"{name} must be a {ndim}-dimensional list of numbers, got {v!r}")
            for item in v:
                walk(item, depth + 1)

        walk(value, 0)
        try:
            arr = np.array(value, dtype=float)
        except ValueError:
            raise BadValueError(f"{name} has rows of different lengths") from None
    if arr.ndim != ndim:
        raise BadValueError(f"{name} must be {ndim}-dimensional, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise BadValueError(f"every entry of {name} must be a finite number")
    return arr


def vector(value: Any, *, name: str, size: int = 3) -> Any:
    """``(size,)`` finite numbers, e.g. a point in mm."""
    arr = numeric_array(value, name=name, ndim=1)
    if arr.shape != (size,):
        raise BadValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return arr


def points(value: Any, *, name: str, min_count: int = 1) -> Any:
    """``(n, 3)`` finite numbers with ``n >= min_count`` (contact points, normals)."""
    import numpy as np

    if isinstance(value, (list, tuple)) and len(value) == 0:
        arr = np.zeros((0, 3))
    else:
        arr = numeric_array(value, name=name, ndim=2)
    if arr.shape[1:] != (3,):
        raise BadValueError(f"{name} must be a list of 3-vectors (mm), got shape {arr.shape}")
    if arr.shape[0] < min_count:
        need = "one point" if min_count == 1 else f"{min_count} points"
        raise BadValueError(f"{name} must hold at least {need}, got {arr.shape[0]}")
    return arr


def stiffness_matrix(value: Any, *, name: str) -> Any:
    """A 6x6 finite symmetric positive-definite matrix (:func:`kneerig.elements.validate_stiffness`)."""
    from kneerig.elements import validate_stiffness

    return validate_stiffness(value, name=name)


__all__ = ["number", "nonnegative", "positive", "numeric_array", "vector", "points", "stiffness_matrix"]
