"""The linearization (finite differences of the exact nonlinear geometry) and model properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from kneerig.elements import acl_stiffness, layer_stiffness
from knee_model.knee import Cartilage, Graft, Knee, load_knee
from knee_model.predict import generalized_force, predict, solve
from knee_model.sweep import sweep


# ---------------------------------------------------------------------------------------------
# exact nonlinear geometry, written here independently of knee_model
def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _move(q, point):
    """Position in femoral axes of a tibial point after the finite motion q (rotation vector)."""
    R = expm(_skew(q[3:]))
    return R @ point + q[:3], R


def spring_wrench(q, *, femur, tibia, k):
    """Wrench on the tibia (about its current origin) of a spring of zero initial tension."""
    femur, tibia = np.asarray(femur, float), np.asarray(tibia, float)
    L0 = np.linalg.norm(tibia - femur)
    t, _ = _move(q, tibia)
    L = np.linalg.norm(t - femur)
    force = -k * (L - L0) * (t - femur) / L
    return np.concatenate([force, np.cross(t - q[:3], force)])


def contact_wrench(q, *, point, k, radius=30.0, thickness=2.0):
    """Frictionless contact of a fixed femoral sphere on the tibial plateau plane (normal +z).

    At equilibrium the sphere's centre is above the contact point by radius + thickness; the
    layer force is along the plateau normal and proportional to the change in thickness.
    """
    p = np.asarray(point, float)
    centre = p + np.array([0, 0, radius + thickness])
    p_now, R = _move(q, p)
    n = R @ np.array([0.0, 0.0, 1.0])
    gap = n @ (centre - p_now) - radius  # layer thickness now
    compression = thickness - gap
    contact = centre - (radius + gap) * n  # plateau point under the sphere
    force = -k * compression * n
    return np.concatenate([force, np.cross(contact - q[:3], force)])


def central_difference(wrench, h=1e-5):
    K = np.zeros((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        K[:, j] = -(wrench(e) - wrench(-e)) / (2 * h)
    return K


def _relative_error(A, B):
    return np.max(np.abs(A - B)) / np.max(np.abs(B))


def test_acl_linearization_matches_finite_difference(reference):
    acl = reference["acl"]
    K_fd = central_difference(lambda q: spring_wrench(
        q, femur=acl["femur_attachment_mm"], tibia=acl["tibia_attachment_mm"],
        k=acl["stiffness_N_per_mm"]))
    K = acl_stiffness(femur_attachment_mm=acl["femur_attachment_mm"],
                      tibia_attachment_mm=acl["tibia_attachment_mm"],
                      stiffness_N_per_mm=acl["stiffness_N_per_mm"])
    assert _relative_error(K, K_fd) < 1e-6


def test_layer_linearization_matches_finite_difference(reference):
    cart = reference["cartilage"]
    k = cart["stiffness_N_per_mm"]

    def wrench(q):
        return sum(contact_wrench(q, point=p, k=k) for p in cart["contact_points_tibia_mm"])

    K_fd = central_difference(wrench)
    K = layer_stiffness(contact_points_mm=cart["contact_points_tibia_mm"], stiffness_N_per_mm=k)
    assert _relative_error(K, K_fd) < 1e-6


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-40, 40), min_size=6, max_size=6),
       st.floats(1.0, 1000.0))
def test_any_spring_linearization_matches_finite_difference(coords, k):
    femur, tibia = np.array(coords[:3]), np.array(coords[3:])
    if np.linalg.norm(tibia - femur) < 5.0:
        tibia = femur + np.array([5.0, 3.0, -7.0])
    K_fd = central_difference(lambda q: spring_wrench(q, femur=femur, tibia=tibia, k=k))
    K = acl_stiffness(femur_attachment_mm=femur, tibia_attachment_mm=tibia, stiffness_N_per_mm=k)
    assert _relative_error(K, K_fd) < 1e-6


# ---------------------------------------------------------------------------------------------
# random knees
finite = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def knees(draw):
    A = np.array(draw(st.lists(finite, min_size=36, max_size=36))).reshape(6, 6)
    scale = np.diag([1.0, 1.0, 1.0, 150.0, 150.0, 150.0])  # mm -> rotational blocks
    K = scale @ (A @ A.T + 0.5 * np.eye(6)) @ scale * 30.0
    femur = np.array(draw(st.lists(st.floats(-15, 15), min_size=3, max_size=3))) + [-10, -6, 41]
    tibia = np.array(draw(st.lists(st.floats(-15, 15), min_size=3, max_size=3))) + [16, 11.5, 11]
    graft = Graft(femur_attachment_mm=femur, tibia_attachment_mm=tibia,
                  stiffness_N_per_mm=draw(st.floats(1.0, 1000.0)))
    y = draw(st.floats(5.0, 35.0))
    cart = Cartilage(contact_points_mm=[[draw(st.floats(-10, 10)), y, 11.0],
                                        [draw(st.floats(-10, 10)), -y, 11.0]],
                     stiffness_N_per_mm=draw(st.floats(1.0, 200.0)))
    return Knee(K_knee=K, graft=graft, cartilage=cart)


loads = st.lists(st.floats(-100.0, 100.0), min_size=6, max_size=6).map(
    lambda v: np.array(v) * np.array([1, 1, 1, 50, 50, 50]))


@settings(max_examples=50, deadline=None)
@given(knees(), st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_joint_stiffness_symmetric_and_energy_nonnegative(knee, q):
    K = knee.K_joint()
    assert np.array_equal(K, K.T) or np.max(np.abs(K - K.T)) <= 1e-12 * np.max(np.abs(K))
    q = np.array(q) * np.array([1, 1, 1, 0.02, 0.02, 0.02])
    assert 0.5 * q @ K @ q >= -1e-9 * np.max(np.abs(K)) * (q @ q)


@settings(max_examples=50, deadline=None)
@given(knees(), loads, loads)
def test_superposition_of_two_increments_with_taut_graft(knee, f1, f2):
    g = knee.graft.direction
    K = knee.K_joint()
    # choose signs so that both increments stretch the taut graft (it then acts as a linear
    # spring, and the model is linear): flip an increment that would shorten it
    if g @ np.linalg.solve(K, f1) < 0:
        f1 = -f1
    if g @ np.linalg.solve(K, f2) < 0:
        f2 = -f2
    p1, p2, p12 = predict(knee, f1), predict(knee, f2), predict(knee, f1 + f2)
    scale = np.max(np.abs(p12.q)) + 1e-12
    assert np.max(np.abs(p1.q + p2.q - p12.q)) <= 1e-9 * scale
    assert p1.graft_force_N[0] + p2.graft_force_N[0] == pytest.approx(p12.graft_force_N[0],
                                                                      rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(p1.contact_forces_N + p2.contact_forces_N, p12.contact_forces_N,
                               rtol=1e-8, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(knees(), loads, st.floats(0.0, 2.0))
def test_unilateral_graft_solution_is_an_equilibrium(knee, f, slack):
    """Whatever the load, the solution satisfies K0 q + g k max(g.q - s, 0) = f exactly."""
    p = predict(knee, f, slack_mm=slack)
    g, k = knee.graft.direction, knee.graft.stiffness_N_per_mm
    q = p.q[0]
    residual = knee.K_without_graft() @ q + g * k * max(g @ q - slack, 0.0) - f
    assert np.max(np.abs(residual)) <= 1e-8 * (np.max(np.abs(f)) + 1.0)
    assert p.graft_force_N[0] >= 0.0


# ---------------------------------------------------------------------------------------------
def test_sweep_rows_equal_independent_solves():
    knee = load_knee()
    f = generalized_force(force_N=[55.0, 0, 0])
    values = np.linspace(0.0, 40.0, 9)
    table = sweep(knee, "cartilage_stiffness", values, f)
    for value, (_, row) in zip(values, table.iterrows()):
        K = knee.K_knee + layer_stiffness(contact_points_mm=knee.cartilage.contact_points_mm,
                                          stiffness_N_per_mm=value) + knee.graft.stiffness()
        q = np.linalg.solve(K, f)
        assert row["ux_mm"] == pytest.approx(q[0], rel=1e-9)
        assert row["thy_deg"] == pytest.approx(np.degrees(q[4]), rel=1e-9)
        assert row["graft_force_N"] == pytest.approx(knee.graft.stiffness_N_per_mm
                                                     * knee.graft.direction @ q, rel=1e-9)


def test_sweep_of_attachment_offset_matches_moved_graft():
    knee = load_knee()
    f = generalized_force(force_N=[55.0, 0, 0])
    table = sweep(knee, "tibia_y_mm", np.array([-2.0, 3.0]), f)
    for offset, (_, row) in zip((-2.0, 3.0), table.iterrows()):
        tibia = knee.graft.tibia_attachment_mm + [0, offset, 0]
        K_acl = acl_stiffness(femur_attachment_mm=knee.graft.femur_attachment_mm,
                              tibia_attachment_mm=tibia, stiffness_N_per_mm=200.0)
        q = np.linalg.solve(knee.K_without_graft() + K_acl, f)
        assert row["ux_mm"] == pytest.approx(q[0], rel=1e-9)


def test_sweep_of_slack_is_vectorized_and_consistent():
    knee = load_knee()
    f = generalized_force(force_N=[55.0, 0, 0])
    values = np.linspace(0, 2.0, 10_000)
    table = sweep(knee, "slack_mm", values, f)
    assert len(table) == 10_000
    # graft force falls monotonically with slack and vanishes once slack exceeds the
    # graft-free elongation g.K0^-1 f
    forces = table["graft_force_N"].to_numpy()
    assert np.all(np.diff(forces) <= 1e-12)
    free_elongation = knee.graft.direction @ np.linalg.solve(knee.K_without_graft(), f)
    assert np.all(forces[values > free_elongation] == 0)
    assert np.all(forces[values < free_elongation - 1e-6] > 0)


def test_batched_solver_broadcasts_stiffness_stacks():
    knee = load_knee()
    K0 = np.stack([knee.K_without_graft(), 2 * knee.K_without_graft()])
    p = solve(K0=K0, f=[55, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(p.q[1], p.q[0] / 2, rtol=1e-12)


def test_doctests_of_knee_model():
    import doctest

    import kneerig.elements
    import knee_model.knee
    import knee_model.predict
    import knee_model.sweep

    for module in (kneerig.elements, kneerig.knee, knee_model.predict, knee_model.sweep):
        result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0 and result.failed == 0, module.__name__
