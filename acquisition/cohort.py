"""A simulated cohort: N specimens drawn around the paper's knee, one recording each.

Spread model (stated, positive definite by construction)
-------------------------------------------------------
``K_knee_i = D_i K_paper D_i`` with ``D_i = diag(exp(sigma_dof * z_i))``, ``z_i ~ N(0, I_6)``:
a congruence, so every draw is symmetric positive definite. Term by term
``K_knee_i[a, b] = K_paper[a, b] * exp(sigma_dof * (z_a + z_b))``: a diagonal term is log-normal with
log-SD ``2 sigma_dof`` (default 0.20, i.e. ~20% specimen-to-specimen CV), an off-diagonal term with
log-SD ``sqrt(2) sigma_dof`` (0.14), and the correlation structure (coupling ratios
``K_ab / sqrt(K_aa K_bb)``) is the paper's in every specimen. The ACL stiffness and the cartilage
stiffness are each log-normal with log-SD ``sigma_elements`` (default 0.15); the attachment and
contact geometry is the paper's. Seeds: specimen ``i`` of cohort seed ``S`` is drawn from
``SeedSequence(S).spawn(n)[i]`` and recorded with simulate seed ``S * 1000 + i`` (distinct noise).

Arrays: ``K_knee`` ``(6, 6)`` in N, mm, rad blocks (see :mod:`acquisition.specimen`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from acquisition.specimen import SpecimenProperties
from kneerig.errors import BadInputError
from kneerig.knee import knee_from_dict, paper_reference

SIGMA_DOF = 0.10
"""Log-SD of each dof's scale in ``D`` (K_ii log-SD = 2 * SIGMA_DOF)."""
SIGMA_ELEMENTS = 0.15
"""Log-SD of the ACL and cartilage stiffness."""
MAX_COHORT = 10_000
"""Most specimens one ``simulate-cohort`` writes."""


@dataclass(frozen=True, slots=True)
class CohortSpread:
    """The spread of a simulated cohort (log-SDs, see the module docstring)."""

    sigma_dof: float = SIGMA_DOF
    sigma_elements: float = SIGMA_ELEMENTS

    def __post_init__(self) -> None:
        for name in ("sigma_dof", "sigma_elements"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise BadInputError(f"{name} must be in [0, 1], got {v}")

    def to_dict(self) -> dict[str, Any]:
        return {"model": "K_knee_i = D_i K_paper D_i, D_i = diag(exp(sigma_dof z)); "
                         "k_acl, k_cartilage log-normal(sigma_elements)",
                "sigma_dof": self.sigma_dof, "sigma_elements": self.sigma_elements}


def draw_specimen_doc(rng: np.random.Generator, *, spread: CohortSpread, specimen_id: str,
                      base: dict[str, Any] | None = None) -> dict[str, Any]:
    """One specimen document (keys ``specimen_id``, ``K_knee_rad``, ``acl``, ``cartilage``)."""
    base = base or paper_reference()
    K0 = np.asarray(base["K_knee_rad"], dtype=float)
    z = rng.standard_normal(6)
    d = np.exp(spread.sigma_dof * z)
    K = d[:, None] * K0 * d[None, :]
    K = 0.5 * (K + K.T)
    e = np.exp(spread.sigma_elements * rng.standard_normal(2))
    acl = dict(base["acl"])
    acl["stiffness_N_per_mm"] = float(acl["stiffness_N_per_mm"]) * float(e[0])
    cart = dict(base["cartilage"])
    cart["stiffness_N_per_mm"] = float(cart["stiffness_N_per_mm"]) * float(e[1])
    doc = {"specimen_id": specimen_id, "K_knee_rad": K.tolist(), "acl": acl, "cartilage": cart}
    knee_from_dict(doc, source=specimen_id)  # validated (SPD) like any knee
    return doc


def draw_cohort(n: int, *, seed: int, spread: CohortSpread | None = None) -> list[dict[str, Any]]:
    """``n`` specimen documents around the paper's knee (reproducible from ``seed``)."""
    if not 1 <= n <= MAX_COHORT:
        raise BadInputError(f"--n must be between 1 and {MAX_COHORT}, got {n}")
    if seed < 0:
        raise BadInputError(f"--seed must be >= 0, got {seed}")
    spread = spread or CohortSpread()
    seqs = np.random.SeedSequence(seed).spawn(n)
    return [draw_specimen_doc(np.random.default_rng(s), spread=spread,
                              specimen_id=cohort_specimen_id(seed, i))
            for i, s in enumerate(seqs)]


def cohort_specimen_id(seed: int, index: int) -> str:
    """The id (and file stem) of specimen ``index`` of the cohort drawn from ``seed``: unique
    across cohorts, so that two cohorts' recordings in one study stay different specimens."""
    return f"seed{int(seed)}_specimen_{int(index):03d}"


def specimen_from_doc(doc: dict[str, Any]) -> SpecimenProperties:
    return SpecimenProperties.from_dict(doc, source=str(doc.get("specimen_id", "cohort")))


def recording_seed(cohort_seed: int, index: int) -> int:
    """The simulate seed of specimen ``index`` (its sensor noise and load draws)."""
    return int(cohort_seed) * 1000 + int(index)


__all__ = ["SIGMA_DOF", "SIGMA_ELEMENTS", "MAX_COHORT", "CohortSpread", "draw_specimen_doc", "draw_cohort",
           "specimen_from_doc", "recording_seed"]
