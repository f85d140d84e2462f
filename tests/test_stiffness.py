"""reduction.stiffness: the paper's thresholding of small displacements against its resolution."""

from __future__ import annotations

import re

import numpy as np


def test_below_the_resolution_means_below_and_says_by_how_much():
    from reduction.stiffness import threshold_displacements

    U = np.diag([2.0, 2.0, 0.5, 0.1, 0.1, 0.1])  # mm, rad: rotations far above 0.5 deg
    _, _, assumed, warnings = threshold_displacements(U)
    assert assumed == [] and warnings == []  # 0.5 mm is not below the resolution 0.5 mm
    U[2, 2] = 0.5 - 1e-13
    _, _, assumed, warnings = threshold_displacements(U)
    assert assumed == [2] and len(warnings) == 1
    value = re.search(r"= (\S+) mm is below the resolution (\S+) mm", warnings[0])
    assert value and float(value.group(1)) < float(value.group(2)) == 0.5, warnings[0]

