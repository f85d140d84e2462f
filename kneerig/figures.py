"""Static figures shared by the views and the report: labelled matrix heat maps (matplotlib).

Foundation level: imports no stage. matplotlib is imported inside the functions (its import
costs about half a second) and only its object-oriented API is used (``matplotlib.figure.Figure``
rendered by its own canvas, never ``pyplot``): no global backend, no window, safe in a worker.

Colour scales
-------------
- Displacements (``U``, its SD): mm and degrees (1 mm ~ 1 deg is the ISL's resolution, so the
  two blocks are comparable as they are), one linear diverging scale symmetric about 0.
- Stiffness ``K``: shown *unit-balanced* (:func:`balanced_stiffness`: forces in N, moments in
  N m; per mm, per degree, as :mod:`kneerig.conditioning` judges matrices), on a signed
  logarithmic scale (``SymLogNorm``: linear within ``LOG_DECADES`` decades below the largest
  entry). In internal units (N mm/rad) the rotational block is 1e3-1e5 times the translational
  one, and a linear scale shows only it.
Every cell is annotated with its value, rows and columns with their names and units, and the
colour bar with the scale used.

Arrays: a matrix ``M`` of shape ``(n_rows, n_cols)``; ``rows``/``cols`` of that length.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np

from kneerig.conventions import DOF_NAMES, WRENCH_NAMES

ROTATIONAL = (False, False, False, True, True, True)
"""Which of q's (and f's) six components are rotations (moments)."""
LOG_DECADES = 4
"""The signed-log stiffness scale is linear below 10**-LOG_DECADES of its largest entry."""
DPI = 100
U_ROWS = tuple(f"{n} ({u})" for n, u in zip(DOF_NAMES, ("mm",) * 3 + ("deg",) * 3))
"""Row labels of a displacement matrix in mm and degrees."""
LOAD_COLS = tuple(f"{n} load" for n in WRENCH_NAMES)
"""Column labels of a displacement matrix: the load each column responds to."""
K_ROWS = tuple(f"{n} ({u})" for n, u in zip(WRENCH_NAMES, ("N",) * 3 + ("N m",) * 3))
K_COLS = tuple(f"per {n} ({u})" for n, u in zip(DOF_NAMES, ("mm",) * 3 + ("deg",) * 3))
"""Row and column labels of a unit-balanced stiffness (:func:`balanced_stiffness`)."""
STIFFNESS_SCALE_NOTE = (f"unit-balanced (N, N m per mm, deg); signed log colour scale, linear "
                        f"below 1e-{LOG_DECADES} of the largest entry")


def balanced_stiffness(K: Any) -> np.ndarray:
    """``K`` (6, 6) in N, mm, rad blocks -> N/mm, N/deg, N m/mm, N m/deg (the same balance as
    :func:`kneerig.conditioning.balance`)."""
    from kneerig.conditioning import balance

    return balance(np.asarray(K, dtype=float), row_rotational=ROTATIONAL,
                   col_rotational=ROTATIONAL, rows="load", cols="per_displacement")


def displacement_mm_deg(U: Any) -> np.ndarray:
    """A displacement matrix (6, n) with rotation rows in rad -> mm and degrees."""
    from kneerig.conditioning import balance

    U = np.asarray(U, dtype=float)
    return balance(U, row_rotational=ROTATIONAL, rows="displacement", cols="none")


def _cell_text(x: float) -> str:
    """A cell's annotation: three significant digits, ``0`` for an exact zero."""
    if not np.isfinite(x):
        return "-"
    if x == 0:
        return "0"
    return f"{x:.3g}"


def matrix_figure(M: Any, *, rows: Sequence[str], cols: Sequence[str], title: str,
                  colorbar_label: str, log: bool = False, width_in: float = 6.4,
                  height_in: float = 4.8) -> Any:
    """A labelled heat map of ``M`` (a ``matplotlib.figure.Figure``).

    ``log``: signed logarithmic colour scale (see the module docstring), else linear; both
    symmetric about 0 with a diverging colour map (red positive, blue negative).
    """
    from matplotlib.colors import Normalize, SymLogNorm
    from matplotlib.figure import Figure
    from matplotlib.ticker import FixedLocator

    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape != (len(rows), len(cols)):
        raise ValueError(f"matrix of shape {M.shape} for {len(rows)} rows, {len(cols)} columns")
    finite = M[np.isfinite(M)]
    vmax = float(np.max(np.abs(finite), initial=0.0)) or 1.0
    norm = (SymLogNorm(linthresh=vmax * 10.0 ** -LOG_DECADES, vmin=-vmax, vmax=vmax, base=10)
            if log else Normalize(vmin=-vmax, vmax=vmax))
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    # fixed margins (a constrained layout costs several times the drawing)
    ax = fig.add_axes((0.17, 0.17, 0.62, 0.75))
    cax = fig.add_axes((0.82, 0.17, 0.025, 0.75))
    image = ax.imshow(np.where(np.isfinite(M), M, 0.0), cmap="RdBu_r", norm=norm, aspect="auto")
    ax.set_xticks(range(len(cols)), labels=list(cols), rotation=30, ha="right")
    ax.set_yticks(range(len(rows)), labels=list(rows))
    ax.set_title(title, fontsize=11)
    # how far each cell's colour is from the scale's middle (one call of the norm for all)
    shade = np.where(np.isfinite(M), np.abs(np.asarray(norm(np.where(np.isfinite(M), M, 0.0))) - 0.5), 0.0)
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            ax.text(j, i, _cell_text(M[i, j]), ha="center", va="center", fontsize=8,
                    color="white" if shade[i, j] > 0.35 else "black")
    ticks = minor = None
    if log:  # a tick every second decade, and 0 (matplotlib's own ticks overlap near 0)
        top = int(np.floor(np.log10(vmax)))
        decades = [10.0 ** k for k in range(top, top - LOG_DECADES, -2)]
        between = [10.0 ** k for k in range(top, top - LOG_DECADES - 1, -1)
                   if 10.0 ** k not in decades]
        ticks = sorted([-d for d in decades] + [0.0] + decades)
        minor = sorted([-d for d in between] + between)
    bar = fig.colorbar(image, cax=cax, ticks=ticks)
    if ticks is not None:  # plain labels: matplotlib's default log labels are slow mathtext
        bar.set_ticklabels([f"{t:g}" for t in ticks])
        # unlabelled ticks at the other decades down to the linear part, placed here: the
        # symlog locator would search for the same ones at every draw, a large part of it
        bar.ax.yaxis.set_minor_locator(FixedLocator(minor))
    bar.set_label(colorbar_label, fontsize=8)
    bar.ax.tick_params(labelsize=7)
    return fig


def displacement_figure(U_mm_deg: Any, *, title: str, cols: Sequence[str] = LOAD_COLS,
                        rows: Sequence[str] = U_ROWS, **kwargs: Any) -> Any:
    """:func:`matrix_figure` of a displacement matrix already in mm and degrees."""
    return matrix_figure(U_mm_deg, rows=rows, cols=cols, title=title,
                         colorbar_label="mm (translations), deg (rotations); linear", **kwargs)


def stiffness_figure(K: Any, *, title: str, **kwargs: Any) -> Any:
    """:func:`matrix_figure` of a stiffness (N, mm, rad blocks), shown unit-balanced."""
    return matrix_figure(balanced_stiffness(K), rows=K_ROWS, cols=K_COLS, title=title,
                         colorbar_label=STIFFNESS_SCALE_NOTE.replace("; ", ";\n"), log=True,
                         **kwargs)


def png_bytes(fig: Any) -> bytes:
    """``fig`` as PNG bytes (no timestamp or software metadata: the same figure, the same bytes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def svg_text(fig: Any) -> str:
    """``fig`` as an inline SVG element (no XML prolog, no date; element ids salted so that
    several figures on one page do not clash)."""
    import matplotlib

    buf = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": f"kneerig-{id(fig)}", "svg.fonttype": "path"}):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    text = buf.getvalue()
    return text[text.index("<svg"):]


__all__ = ["balanced_stiffness", "displacement_mm_deg", "matrix_figure", "displacement_figure",
           "stiffness_figure", "png_bytes", "svg_text", "K_ROWS", "K_COLS", "U_ROWS", "LOAD_COLS",
           "STIFFNESS_SCALE_NOTE", "LOG_DECADES"]
