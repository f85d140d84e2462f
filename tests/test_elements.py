"""kneerig.elements: K_ACL, the one formula, against its closed form; every door gives it."""

from __future__ import annotations

import numpy as np
import pytest

from kneerig.elements import acl_stiffness
from kneerig.knee import Graft


@pytest.mark.parametrize("a,h,k", [(16.0, 30.0, 200.0), (-7.5, 41.0, 35.0)])
def test_acl_stiffness_is_k_g_gT_in_closed_form(a, h, k):
    """Femur attachment (0, 0, h), tibia attachment t = (a, 0, 0): e = (a, 0, -h) / r and
    t x e = (0, a h, 0) / r, r = sqrt(a^2 + h^2), so K = k g g^T with g = (a, 0, -h, 0, a h, 0) / r."""
    r = np.hypot(a, h)
    g = np.array([a, 0.0, -h, 0.0, a * h, 0.0]) / r
    closed = k * np.outer(g, g)
    femur, tibia = [0.0, 0.0, h], [a, 0.0, 0.0]
    K = acl_stiffness(femur_attachment_mm=femur, tibia_attachment_mm=tibia, stiffness_N_per_mm=k)
    np.testing.assert_allclose(K, closed, rtol=1e-12, atol=1e-12)
    graft = Graft(femur_attachment_mm=femur, tibia_attachment_mm=tibia, stiffness_N_per_mm=k)
    np.testing.assert_allclose(graft.stiffness(), closed, rtol=1e-12, atol=1e-12)
    assert K[0, 0] == pytest.approx(k * a * a / r**2) and K[4, 4] == pytest.approx(k * (a * h / r) ** 2)


def test_the_model_solves_with_the_same_graft_stiffness():
    """A taut graft under a load along its generalized direction: the model's motion is
    (K0 + K_ACL)^-1 f with the closed-form K_ACL."""
    from knee_model.predict import _solve_batch

    a, h, k = 16.0, 30.0, 200.0
    r = np.hypot(a, h)
    g = np.array([a, 0.0, -h, 0.0, a * h, 0.0]) / r
    K0 = np.diag([20.0, 30.0, 100.0, 3e5, 4e4, 4e4])
    f = -50.0 * g / np.linalg.norm(g)  # stretches the graft (g . K0^-1 f > 0 for this K0)
    f = f if g @ np.linalg.solve(K0, f) > 0 else -f
    out = _solve_batch(K0=K0, f=f, graft_direction=g, graft_stiffness_N_per_mm=k, slack_mm=0.0,
                       contact_directions=None, cartilage_stiffness_N_per_mm=0.0)
    assert out.graft_engaged[0]
    np.testing.assert_allclose(out.q[0], np.linalg.solve(K0 + k * np.outer(g, g), f), rtol=1e-10)
