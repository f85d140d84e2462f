"""Degenerate fits, refused by name: the one condition-number bound and the one stiffness ceiling.

A stiffness is identified from displacements measured under loads. The fit is degenerate when

- a DOF's motion does not move (a dead sensor, a channel recorded as a constant): its row of the
  displacement matrix is zero or at the noise level;
- the loads do not span the loaded DOFs (a load never applied, two loads always together): the
  load matrix has a zero or dependent column;

and then ``K = F U^-1`` (or ``C^-1``) is a number of 1e12 and more that means nothing. Every
identification (the paper's method, least squares, laxity) checks its matrices here before it
inverts them, and its stiffness after, so that no door reports such a K with exit code 0.

Units and scaling
-----------------
Conditioning is judged on *unit-balanced* matrices: translations in mm and rotations in degrees,
forces in N and moments in N m (the scales a knee moves and is loaded on: 1 mm ~ 1 deg,
1 N ~ 1 N m is the ISL's resolution and the paper's load magnitudes). Internal units (mm, rad,
N, N mm) would make the rotational block dominate by 1e3-1e5 and hide a dead channel.

Arrays: ``A`` of shape ``(n_rows, n_cols)``; a DOF's kind (translation or rotation, force or
moment) is given per row and per column as booleans ``rotational`` (True: rad or N mm).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kneerig.conventions import DEG_PER_RAD
from kneerig.errors import SingularDataError

MAX_CONDITION = 1e6
"""Largest unit-balanced condition number of a displacement or load matrix that is inverted. A
sound session is far below (the paper's U: about 30; a noisy 1 kHz session: below 100); a DOF
that does not move puts it above 1e8."""

STIFFNESS_CEILING = 1e12
"""No identified stiffness entry (N/mm, N/rad, N mm/mm, N mm/rad) may reach this: the stiffest
knee block measured (rotation about the tibial axis, ~4e5 N mm/rad) is six orders below."""

_PER_NMM_AS_NM = 1000.0  # a moment in N mm expressed in N m: divide by this


def balance(A: np.ndarray, *, row_rotational: Sequence[bool] | None = None,
            col_rotational: Sequence[bool] | None = None, rows: str = "displacement",
            cols: str = "load") -> np.ndarray:
    """``A`` in balanced units: rows/columns of kind ``"displacement"`` with rotations in degrees,
    of kind ``"load"`` with moments in N m; other kinds are left as they are.

    ``A[i, j]`` is in (row unit) per (column unit) when ``cols`` is ``"per_load"``: then the column
    scale is inverted (a compliance's column per N mm becomes per N m); likewise
    ``"per_displacement"`` (a stiffness's column per rad becomes per degree).
    """
    B = np.array(A, dtype=float, copy=True)
    if B.ndim != 2:
        raise ValueError("balance needs a 2-D array")

    def scale(kind: str, rotational: Sequence[bool] | None, n: int) -> np.ndarray:
        rot = np.zeros(n, dtype=bool) if rotational is None else np.asarray(rotational, dtype=bool)
        if rot.shape != (n,):
            raise ValueError(f"rotational flags of length {rot.size} for {n} entries")
        if kind == "displacement":
            return np.where(rot, DEG_PER_RAD, 1.0)
        if kind == "load":
            return np.where(rot, 1.0 / _PER_NMM_AS_NM, 1.0)
        if kind == "per_load":
            return np.where(rot, _PER_NMM_AS_NM, 1.0)
        if kind == "per_displacement":
            return np.where(rot, 1.0 / DEG_PER_RAD, 1.0)
        return np.ones(n)

    B *= scale(rows, row_rotational, B.shape[0])[:, None]
    B *= scale(cols, col_rotational, B.shape[1])[None, :]
    return B


def condition_number(A: np.ndarray) -> float:
    """2-norm condition number of ``A`` (inf for a singular or non-finite matrix)."""
    A = np.asarray(A, dtype=float)
    if A.size == 0 or not np.all(np.isfinite(A)):
        return float("inf")
    s = np.linalg.svd(A, compute_uv=False)
    if s[0] == 0 or s[-1] == 0:
        return float("inf")
    return float(s[0] / s[-1])


def weakest_direction(A: np.ndarray, names: Sequence[str], *, side: str = "rows") -> str:
    """The name of the row (``side="rows"``) or column that dominates ``A``'s smallest singular
    direction: the DOF that does not move, or the load that is missing or dependent."""
    A = np.asarray(A, dtype=float)
    U, _s, Vt = np.linalg.svd(np.nan_to_num(A), full_matrices=True)
    vec = U[:, -1] if side == "rows" else Vt[-1]
    return names[int(np.argmax(np.abs(vec)))]


def require_well_conditioned(A: np.ndarray, *, what: str, row_names: Sequence[str],
                             col_names: Sequence[str], rows: str = "motion",
                             bound: float = MAX_CONDITION) -> float:
    """Refuse a unit-balanced ``A`` (see :func:`balance`) whose condition number is above ``bound``.

    ``rows``: what a row of ``A`` is, ``"motion"`` (a DOF's displacements: a zero row did not
    move) or ``"loads"`` (a load's components: a zero row was not applied). Returns the condition
    number. The error names the matrix (``what``), the number, the bound and the DOF that does
    not move or the load that is missing or dependent.

    Raises
    ------
    SingularDataError
        ``A`` is singular, not finite, or its condition number exceeds ``bound``.
    """
    A = np.asarray(A, dtype=float)
    cond = condition_number(A)
    if cond <= bound:
        return cond
    if rows not in ("motion", "loads"):
        raise ValueError(f"rows must be 'motion' or 'loads', got {rows!r}")
    zero_rows = [row_names[i] for i in range(A.shape[0]) if not np.any(A[i])]
    zero_cols = [col_names[j] for j in range(A.shape[1]) if not np.any(A[:, j])]
    if zero_rows and rows == "loads":
        why = f"load(s) {', '.join(zero_rows)} not applied (all zero)"
    elif zero_rows:
        why = f"{', '.join(zero_rows)} did not move at all"
    elif zero_cols:
        why = f"load(s) {', '.join(zero_cols)} not applied (an all-zero column)"
    elif rows == "motion":
        why = (f"{weakest_direction(A, row_names, side='rows')} barely moves, or moves only "
               "with the others (a dead or duplicated channel?)")
    else:
        why = (f"load {weakest_direction(A, col_names, side='cols')} is not independent of the "
               "others (the loads do not span the loaded DOFs)")
    shown = "inf" if not np.isfinite(cond) else f"{cond:.3g}"
    raise SingularDataError(f"{what} is degenerate: condition number {shown} above the bound "
                            f"{bound:.0e}; {why}")


def require_below_ceiling(K: np.ndarray, *, what: str, names: Sequence[str],
                          ceiling: float = STIFFNESS_CEILING) -> None:
    """Refuse a stiffness with a non-finite entry or one of magnitude ``ceiling`` or more."""
    K = np.asarray(K, dtype=float)
    bad = ~np.isfinite(K) | (np.abs(K) >= ceiling)
    if np.any(bad):
        i, j = (int(x) for x in np.argwhere(bad)[0])
        raise SingularDataError(f"{what}[{names[i]},{names[j]}] is {K[i, j]:.3g}, at or above the "
                                f"ceiling {ceiling:.0e} of any knee stiffness: the data do not "
                                "determine it (a DOF that does not move?)")


__all__ = ["MAX_CONDITION", "STIFFNESS_CEILING", "balance", "condition_number",
           "require_well_conditioned", "require_below_ceiling", "weakest_direction"]
