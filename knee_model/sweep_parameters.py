"""The parameters ``kneerig model sweep`` can vary (a plain dict: imported at CLI start-up)."""

from __future__ import annotations

SWEEP_PARAMETERS: dict[str, str] = {
    "acl_stiffness": "graft stiffness (N/mm)",
    "slack_mm": "graft slack (mm)",
    "cartilage_stiffness": "cartilage layer stiffness per contact (N/mm)",
    "tibia_x_mm": "offset of the tibial graft attachment along x (mm)",
    "tibia_y_mm": "offset of the tibial graft attachment along y (mm)",
    "tibia_z_mm": "offset of the tibial graft attachment along z (mm)",
    "femur_x_mm": "offset of the femoral graft attachment along x (mm)",
    "femur_y_mm": "offset of the femoral graft attachment along y (mm)",
    "femur_z_mm": "offset of the femoral graft attachment along z (mm)",
}

MAX_SLACK_MM = 1000.0
"""Largest graft slack (mm): more than any knee moves (the model's motion limit is 1000 mm)."""
MAX_STIFFNESS_N_PER_MM = 1e9
"""Largest graft or cartilage stiffness swept (N/mm): far stiffer than steel, still finite sums."""
MAX_OFFSET_MM = 1000.0
"""Largest attachment offset swept (mm)."""

SWEEP_LIMITS: dict[str, tuple[float, float]] = {
    "acl_stiffness": (0.0, MAX_STIFFNESS_N_PER_MM),
    "slack_mm": (0.0, MAX_SLACK_MM),
    "cartilage_stiffness": (0.0, MAX_STIFFNESS_N_PER_MM),
    **{f"{end}_{axis}_mm": (-MAX_OFFSET_MM, MAX_OFFSET_MM)
       for end in ("tibia", "femur") for axis in "xyz"},
}
"""Allowed range of each sweep parameter's values (checked before any work)."""
