"""Parameter sweeps of the model, vectorized over the swept values (one batched solve).

A sweep varies one parameter over ``values`` (shape ``(n_values,)``) with everything else as in
the knee and returns a :class:`pandas.DataFrame` with one row per value: the parameter, the
motion (mm, degrees), graft force and elongation, whether the graft is engaged, and every
contact force (N; negative = more compression).
"""

from __future__ import annotations

import numpy as np

from kneerig.conventions import DEG_PER_RAD, DOF_REPORT_NAMES
from kneerig.errors import BadInputError
from kneerig import elements
from knee_model.knee import Knee
from knee_model.predict import Predictions, solve

from knee_model.sweep_parameters import SWEEP_LIMITS, SWEEP_PARAMETERS


def normalize_parameter(name: str) -> str:
    key = name.strip().lower().replace("-", "_")
    aliases = {"graft_stiffness": "acl_stiffness", "graft_slack_mm": "slack_mm", "slack": "slack_mm"}
    key = aliases.get(key, key)
    if key not in SWEEP_PARAMETERS:
        raise BadInputError(
            f"unknown sweep parameter {name!r}; choose from {', '.join(SWEEP_PARAMETERS)}"
        )
    return key


def sweep_predictions(knee: Knee, parameter: str, values: np.ndarray, f: np.ndarray,
                      *, slack_mm: float | None = None) -> Predictions:
    """Batched predictions for ``parameter`` taking each of ``values`` under load ``f`` (6,)."""
    key = normalize_parameter(parameter)
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or not np.all(np.isfinite(v)):
        raise BadInputError("sweep values must be finite numbers")
    lo, hi = SWEEP_LIMITS[key]
    if v.size and (v.min() < lo or v.max() > hi):
        raise BadInputError(f"{key} values from {v.min():g} to {v.max():g}: allowed {lo:g} to {hi:g}")
    graft = knee.graft
    if graft is None and key not in ("cartilage_stiffness",):
        raise BadInputError(f"the knee has no graft, so {key!r} cannot be swept")
    cart = knee.cartilage
    G_contact = cart.directions
    K_unit_layer = elements.spring_stiffness(G_contact, 1.0).sum(axis=0)
    kc = np.full(v.shape, cart.stiffness_N_per_mm)
    K0 = knee.K_knee + cart.stiffness_N_per_mm * K_unit_layer
    g = None if graft is None else graft.direction
    k = 0.0 if graft is None else graft.stiffness_N_per_mm
    s = (graft.slack_mm if graft is not None else 0.0) if slack_mm is None else slack_mm

    if key == "acl_stiffness":
        if np.any(v < 0):
            raise BadInputError("graft stiffness must be >= 0 N/mm")
        k = v
    elif key == "slack_mm":
        if np.any(v < 0):
            raise BadInputError("graft slack must be >= 0 mm")
        s = v
    elif key == "cartilage_stiffness":
        if np.any(v < 0):
            raise BadInputError("cartilage stiffness must be >= 0 N/mm")
        kc = v
        K0 = knee.K_knee[None] + v[:, None, None] * K_unit_layer[None]
    else:
        end, axis = key.split("_")[0], "xyz".index(key.split("_")[1])
        femur = np.tile(graft.femur_attachment_mm, (v.size, 1))
        tibia = np.tile(graft.tibia_attachment_mm, (v.size, 1))
        (tibia if end == "tibia" else femur)[:, axis] += v
        g = elements.graft_direction(femur, tibia)
    return solve(
        K0=K0,
        f=np.broadcast_to(np.asarray(f, dtype=float), (v.size, 6)),
        graft_direction=g,
        graft_stiffness_N_per_mm=k,
        slack_mm=s,
        contact_directions=G_contact,
        cartilage_stiffness_N_per_mm=kc,
    )


def sweep(knee: Knee, parameter: str, values: np.ndarray, f: np.ndarray,
          *, slack_mm: float | None = None) -> "pandas.DataFrame":  # noqa: F821
    """Sweep ``parameter`` over ``values``; one row per value (mm, degrees, N).

    Examples
    --------
    >>> from knee_model.knee import load_knee
    >>> table = sweep(load_knee(), "acl_stiffness", np.linspace(0, 800, 5), [55, 0, 0, 0, 0, 0])
    >>> list(table["graft_force_N"].round(1))
    [0.0, 36.7, 39.7, 40.8, 41.3]
    """
    import pandas as pd

    key = normalize_parameter(parameter)
    p = sweep_predictions(knee, key, values, f, slack_mm=slack_mm)
    # "+ 0.0" turns a negative zero (e.g. -0.0 * 57.3) into 0.0 and changes no other value
    data: dict[str, np.ndarray] = {key: np.asarray(values, dtype=float) + 0.0}
    for i, name in enumerate(DOF_REPORT_NAMES):
        data[name] = p.q[:, i] * (DEG_PER_RAD if i >= 3 else 1.0) + 0.0
    data["graft_force_N"] = p.graft_force_N + 0.0
    data["graft_elongation_mm"] = p.graft_elongation_mm + 0.0
    data["graft_engaged"] = p.graft_engaged
    for j in range(p.contact_forces_N.shape[1]):
        data[f"contact_force_{j + 1}_N"] = p.contact_forces_N[:, j] + 0.0
    return pd.DataFrame(data)
