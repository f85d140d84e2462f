"""The model's results as DataFrames: Table 1 (one row per case), with Monte Carlo spread.

Columns: ``case`` (1..5), ``name``, the motion ``ux_mm .. thz_deg``, ``graft_force_N`` and
``contact_force_1_N`` .. (one per contact point; Table 1's sign, negative = more compression).
With ``draws > 0`` each quantity ``X`` also has ``X_sd``, ``X_p2_5`` and ``X_p97_5`` over the
draws of ``K_knee`` (:mod:`knee_model.draws`: the same draws for every case).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kneerig.errors import BadInputError
from knee_model.knee import Knee

STATS = (("sd", "sd"), ("p2_5", "p2_5"), ("p97_5", "p97_5"))


def table1_frame(knee: Knee, *, cov: np.ndarray | None = None, draws: int = 0, seed: int | None = None) -> Any:
    """Table 1 for ``knee`` as a DataFrame (see the module docstring).

    ``cov``: the (21, 21) covariance of ``K_knee`` the draws come from (needed when
    ``draws > 0``); ``seed``: the draws' (default: :func:`knee_model.draws.draw_stiffness`'s).
    """
    import pandas as pd

    from knee_model.cases import table1_cases

    if isinstance(draws, bool) or not isinstance(draws, (int, np.integer)) or draws < 0:
        raise BadInputError(f"draws must be a whole number >= 0, got {draws!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise BadInputError(f"seed must be a whole number >= 0, got {seed!r}")
    cases = table1_cases(knee)
    rows = []
    for case in cases:
        c = case.predict().case(0)
        row: dict[str, Any] = {"case": case.id, "name": case.name}
        row.update({k: v for k, v in c.items() if k not in ("contact_forces_N", "graft_elongation_mm")})
        for j, x in enumerate(c["contact_forces_N"]):
            row[f"contact_force_{j + 1}_N"] = x
        rows.append(row)
    if draws:
        from knee_model import draws as _draws

        if cov is None:
            raise BadInputError("draws need a knee with a covariance of K_knee (an identification "
                                "with method='lsq', or a knee file with K_knee_cov or K_knee_spread_cov)")
        _draws.check_draws(int(draws))
        K = _draws.draw_stiffness(knee.K_knee, cov, int(draws), **({} if seed is None else {"seed": int(seed)}))
        for row, summary in zip(rows, _draws.case_draws(cases, K)):
            for name, stats in summary.items():
                if name == "contact_forces_N":
                    for j, st in enumerate(stats):
                        for suffix, key in STATS:
                            row[f"contact_force_{j + 1}_N_{suffix}"] = st[key]
                elif isinstance(stats, dict) and name in row:
                    for suffix, key in STATS:
                        row[f"{name}_{suffix}"] = stats[key]
    df = pd.DataFrame(rows).set_index("case")
    df.attrs["knee"] = knee.source
    df.attrs["load"] = "fx = 55 N at the tibial origin"
    if draws:
        df.attrs["draws"] = {"n": int(draws), "seed": seed}
    return df


__all__ = ["table1_frame"]
