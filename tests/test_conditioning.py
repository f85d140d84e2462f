"""kneerig.conditioning: the one bound on a fit's conditioning and the one stiffness ceiling."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kneerig.conditioning import (MAX_CONDITION, STIFFNESS_CEILING, balance, condition_number,
                                  require_below_ceiling, require_well_conditioned)
from kneerig.errors import SingularDataError

DOFS = ["ux", "uy", "uz", "thx", "thy", "thz"]
LOADS = ["fx", "fy", "fz", "mx", "my", "mz"]


def test_condition_number_of_a_diagonal_is_the_ratio_of_its_extremes():
    # closed form: cond(diag(a)) = max|a| / min|a|
    assert condition_number(np.diag([2.0, 0.5, 8.0])) == pytest.approx(16.0, rel=1e-12)
    assert condition_number(np.diag([1.0, 0.0])) == float("inf")
    assert condition_number(np.array([[np.nan, 1.0], [0.0, 1.0]])) == float("inf")


def test_balance_puts_rotations_in_degrees_and_moments_in_newton_metres():
    A = np.ones((2, 2))
    B = balance(A, row_rotational=[False, True], col_rotational=[False, True], rows="displacement",
                cols="load")
    assert B == pytest.approx(np.array([[1.0, 1e-3], [180 / np.pi, 180 / np.pi * 1e-3]]), rel=1e-15)
    C = balance(A, row_rotational=[False, True], col_rotational=[False, True], rows="displacement",
                cols="per_load")
    assert C[1, 1] == pytest.approx(180 / np.pi * 1e3, rel=1e-15)


def test_the_papers_displacement_matrix_is_far_below_the_bound(reference):
    U = np.array(reference["acl_cut_series"]["U_adjusted_mm_deg"])  # mm and deg already
    cond = require_well_conditioned(U, what="U", row_names=DOFS, col_names=LOADS)
    assert cond == pytest.approx(np.linalg.cond(U), rel=1e-12)
    assert cond < MAX_CONDITION / 1e4


def test_a_dof_that_does_not_move_is_refused_by_name(reference):
    U = np.array(reference["acl_cut_series"]["U_adjusted_mm_deg"])
    U[3] = 0.0
    with pytest.raises(SingularDataError, match=r"U is degenerate.*thx did not move"):
        require_well_conditioned(U, what="U", row_names=DOFS, col_names=LOADS)
    U = np.array(reference["acl_cut_series"]["U_adjusted_mm_deg"])
    U[4] = 1e-9 * U[0] + U[1]  # thy moves only with ux and uy: dependent
    U[4] += 1e-12
    with pytest.raises(SingularDataError, match="condition number"):
        require_well_conditioned(U, what="U", row_names=DOFS, col_names=LOADS)


def test_a_load_that_was_not_applied_is_named():
    F = np.diag([55.0, 52.8, 0.0, 3.09, 2.76, 2.8])
    with pytest.raises(SingularDataError, match="fz not applied"):
        require_well_conditioned(F, what="F", row_names=LOADS, col_names=LOADS, rows="loads")


def test_the_ceiling_refuses_a_stiffness_of_1e12_and_non_finite_entries(reference):
    K = np.array(reference["K_knee_rad"])
    require_below_ceiling(K, what="K_knee", names=DOFS)  # a real knee passes
    K[2, 2] = STIFFNESS_CEILING
    with pytest.raises(SingularDataError, match=r"K_knee\[uz,uz\] is 1e\+12"):
        require_below_ceiling(K, what="K_knee", names=DOFS)
    K[2, 2] = np.inf
    with pytest.raises(SingularDataError, match=r"K_knee\[uz,uz\] is inf"):
        require_below_ceiling(K, what="K_knee", names=DOFS)
