"""Coordinate, unit and naming conventions shared by every stage (Loch et al. 1992).

Frames
    Femoral frame (x, y, z) fixed to the femur; tibial frame (X, Y, Z) fixed to the tibia. They
    coincide at the initial (loaded) equilibrium. Right knee: x anterior, y medial, z superior.
    The common origin is the tibial origin, 11 mm below the joint surface.

Generalized displacement ``q`` (shape ``(6,)`` or ``(n_time, 6)``)
    ``(ux, uy, uz)`` in mm: displacement of the tibial origin in femoral axes;
    ``(thx, thy, thz)`` in rad: rotation of the tibial frame relative to the femoral frame,
    expressed as a rotation vector (``R = expm([theta]_x)``) about the femoral axes. To first
    order this is the paper's small-rotation matrix (eq A3).

Generalized force ``f`` (same shapes)
    ``(fx, fy, fz)`` in N and ``(mx, my, mz)`` in N mm: the applied wrench in femoral axes, moments
    taken about the (current) tibial origin (eq 6).

Stiffness ``K`` (shape ``(6, 6)``) maps q to f: blocks ``[[N/mm, N/rad], [N mm/mm, N mm/rad]]``.

Units inside the code are N, mm, rad, s. Degrees appear only at the edges (CLI, reports), always
labelled ``_deg``.
"""

from __future__ import annotations

import math

DOF_NAMES: tuple[str, ...] = ("ux", "uy", "uz", "thx", "thy", "thz")
"""Names of the six components of q."""

DOF_UNITS_INTERNAL: tuple[str, ...] = ("mm", "mm", "mm", "rad", "rad", "rad")
DOF_UNITS_REPORT: tuple[str, ...] = ("mm", "mm", "mm", "deg", "deg", "deg")
DOF_REPORT_NAMES: tuple[str, ...] = ("ux_mm", "uy_mm", "uz_mm", "thx_deg", "thy_deg", "thz_deg")

WRENCH_NAMES: tuple[str, ...] = ("fx", "fy", "fz", "mx", "my", "mz")
WRENCH_UNITS: tuple[str, ...] = ("N", "N", "N", "N mm", "N mm", "N mm")
WRENCH_REPORT_NAMES: tuple[str, ...] = ("fx_N", "fy_N", "fz_N", "mx_Nmm", "my_Nmm", "mz_Nmm")

DEG_PER_RAD: float = 180.0 / math.pi
RAD_PER_DEG: float = math.pi / 180.0

NS_PER_S: int = 1_000_000_000


def to_deg(x):
    """Radians to degrees: ``x * DEG_PER_RAD`` (a float or a numpy array; the one conversion,
    bit-identical to ``numpy.degrees`` and ``math.degrees``)."""
    return x * DEG_PER_RAD


def to_rad(x):
    """Degrees to radians: ``x * RAD_PER_DEG`` (a float or a numpy array; the one conversion,
    bit-identical to ``numpy.radians`` and ``math.radians``)."""
    return x * RAD_PER_DEG
