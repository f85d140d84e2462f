"""The five hypothetical knee states of Table 1 (Loch et al. 1992) as named presets.

Every case applies an incremental anterior force of 55 N at the tibial origin, added to the
89 N equilibrium. The presets are defined relative to any knee, so ``--stiffness FILE`` gives
"the same five questions" for another specimen:

1. ``intact``: the knee as given (graft taut at the equilibrium).
2. ``acl_removed``: no graft.
3. ``graft_4x_stiff``: graft four times as stiff.
4. ``cartilage_4x_stiff``: cartilage layer four times as stiff.
5. ``slack_graft``: the graft is slack until the added anterior drawer reaches 27.5 N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from knee_model.knee import Knee
from knee_model.predict import Predictions, generalized_force, predict, slack_for_engagement

TABLE1_FX_N = 55.0
"""Table 1's incremental anterior drawer (N)."""
TABLE1_ENGAGE_FX_N = 27.5
"""Case 5: added drawer (N) at which the slack graft starts to carry load."""


@dataclass(frozen=True)
class Case:
    """One preset: its Table 1 number, name, the modified knee, the load and the graft slack."""

    id: int
    name: str
    description: str
    knee: Knee
    f: np.ndarray  # (6,) N, N mm
    slack_mm: float = 0.0
    engage_force_N: float | None = None

    def predict(self) -> Predictions:
        return predict(self.knee, self.f, slack_mm=self.slack_mm)


def table1_cases(knee: Knee) -> list[Case]:
    """The five Table 1 cases for ``knee`` (the paper's knee reproduces Table 1)."""
    f = generalized_force(force_N=[TABLE1_FX_N, 0.0, 0.0])
    graft = knee.graft
    cases = [Case(1, "intact", "intact ACL, +55 N anterior drawer", knee, f)]
    cases.append(Case(2, "acl_removed", "ACL removed", knee.replace(graft=None), f))
    if graft is not None:
        stiff = knee.replace(graft=graft.replace(stiffness_N_per_mm=4 * graft.stiffness_N_per_mm))
        cases.append(Case(3, "graft_4x_stiff", "graft four times as stiff", stiff, f))
    cart = knee.replace(
        cartilage=knee.cartilage.replace(stiffness_N_per_mm=4 * knee.cartilage.stiffness_N_per_mm)
    )
    cases.append(Case(4, "cartilage_4x_stiff", "cartilage layer four times as stiff", cart, f))
    if graft is not None:
        slack = slack_for_engagement(knee, f, engage_fraction=TABLE1_ENGAGE_FX_N / TABLE1_FX_N)
        cases.append(
            Case(
                5,
                "slack_graft",
                f"graft slack until the added drawer reaches {TABLE1_ENGAGE_FX_N:g} N",
                knee,
                f,
                slack_mm=slack,
                engage_force_N=TABLE1_ENGAGE_FX_N,
            )
        )
    return cases
