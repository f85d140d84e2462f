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
