"""Laxity curves as a static figure (matplotlib), for the simVITRO replay and ``kneerig report``.

One figure per flexion angle of a :class:`reduction.laxity.LaxityResult`: a panel per loaded DOF,
its load (N, or N m for a moment) against its displacement (mm, or deg for a rotation), each hold
a point (green within the small-load range, grey outside it) and the tangent line the reduction
fitted over that range. A rerun 2D view draws N against mm at one scale (a 90 N range beside a
3 mm one is a flat line) and puts a label on every point; this figure has its own axes.

Arrays: the result's holds ``table`` (one row per hold; forces N or N mm, displacements mm or
rad) and per angle ``K``, ``C`` ``(m, m)`` over the ``m`` loaded DOFs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from kneerig.conventions import DEG_PER_RAD

ROTATIONS = ("valgus", "internal_rotation")
"""The laxity DOFs that are rotations (their loads are moments)."""
NM_PER_NMM = 1e-3


def is_rotation(dof: str) -> bool:
    return dof in ROTATIONS


def angle_text(deg: float) -> str:
    """A flexion angle to 0.1 deg, never ``-0.0``."""
    return f"{round(float(deg), 1) + 0.0:.1f}"


def stiffness_unit(a: str, b: str) -> str:
    """The unit of K[a, b] (load of ``a`` per displacement of ``b``) in N, mm, rad."""
    return f"{'N mm' if is_rotation(a) else 'N'}/{'rad' if is_rotation(b) else 'mm'}"


def laxity_figure(result: Any, g: int, *, vertical: bool = False) -> Any:
    """Load-displacement curves of flexion angle ``g``: one panel per loaded DOF (holds as
    points, the tangent line over the small-load range); N or N m against mm or deg. Panels
    side by side (a page), or one above the other when ``vertical`` (a narrow viewer panel)."""
    from matplotlib.figure import Figure

    from recordings.simvitro import LAXITY_DOFS
    from reduction.laxity import _d_columns, _f_columns

    table = result.table
    fs = result.flexion[g]
    centres = np.array([f.flexion_deg for f in result.flexion])
    group = np.argmin(np.abs(table["flexion_deg"].to_numpy(dtype=float)[:, None] - centres[None, :]),
                      axis=1)
    near = group == g
    fcols, dcols = _f_columns(), _d_columns()
    m = len(fs.loaded_dofs)
    n = max(m, 1)
    fig = Figure(figsize=(4.6, 3.0 * n) if vertical else (3.8 * n, 3.2), dpi=100)
    axes = np.atleast_1d(fig.subplots(n, 1) if vertical else fig.subplots(1, n))
    for i, dof in enumerate(fs.loaded_dofs):
        ax = axes[i]
        j = LAXITY_DOFS.index(dof)
        rows = table[near & table["loaded_dof"].isin([dof, "none"])]
        f_scale = NM_PER_NMM if is_rotation(dof) else 1.0
        d_scale = DEG_PER_RAD if is_rotation(dof) else 1.0
        f = rows[fcols[j]].to_numpy(dtype=float)
        d = rows[dcols[j]].to_numpy(dtype=float)
        inr = rows["in_range"].to_numpy(dtype=bool)
        ax.plot(f[~inr] * f_scale, d[~inr] * d_scale, "o", color="#999", ms=3, label="hold (outside range)")
        ax.plot(f[inr] * f_scale, d[inr] * d_scale, "o", color="#1b9e77", ms=3, label="hold (in range)")
        c = float(fs.C[i, i])
        if inr.any() and math.isfinite(c):
            d0 = float(np.mean(d[inr] - c * f[inr]))
            lim = float(np.max(np.abs(f[inr]))) or 1.0
            xs = np.array([-lim, lim])
            ax.plot(xs * f_scale, (d0 + c * xs) * d_scale, "-", color="#c33",
                    label=f"tangent, K {fs.K[i, i]:.5g} {stiffness_unit(dof, dof)}")
        ax.set_xlabel(f"{dof} load ({'N m' if is_rotation(dof) else 'N'})", fontsize=8)
        ax.set_ylabel(f"{dof} ({'deg' if is_rotation(dof) else 'mm'})", fontsize=8)
        ax.set_title(f"{dof} at {angle_text(fs.flexion_deg)} deg flexion", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    if vertical:
        fig.subplots_adjust(left=0.16, right=0.97, top=1 - 0.3 / (3.0 * n),
                            bottom=0.5 / (3.0 * n), hspace=0.45)
    else:
        fig.subplots_adjust(left=0.08, right=0.98, top=0.88, bottom=0.17, wspace=0.35)
    return fig


__all__ = ["laxity_figure", "is_rotation", "angle_text", "stiffness_unit", "ROTATIONS"]
