"""asap.lqr: the regulator of a linearisation, and its Riccati solution as a terminal
weight that lets a short horizon balance what it could not without."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.lqr import linearise, lqr
from asap.models import cart_pendulum

Q_CART = np.diag([200.0, 0.0, 100.0, 50.0])


def double_integrator():
    return asap.System(lambda x, u, th: jnp.array([x[1], th[0] * u[0]]), 2, 1, [1.0])


def test_the_riccati_solution_solves_its_equation():
    system = cart_pendulum()
    reg = lqr(system, Q_CART, [0.3], np.zeros(4), np.zeros(1))
    A, B, P = reg.A, reg.B, reg.P
    residual = A.T @ P + P @ A - P @ B @ B.T @ P / 0.3 + Q_CART
    np.testing.assert_allclose(residual, 0.0, atol=1e-8 * np.abs(P).max())
    np.testing.assert_allclose(P, P.T)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.all(np.linalg.eigvals(A - B @ reg.K).real < 0)  # it stabilises
    np.testing.assert_allclose(reg.K, B.T @ P / 0.3)


def test_the_double_integrators_regulator_is_the_textbook_one():
    q1, q2, r = 4.0, 1.0, 0.25
    reg = lqr(double_integrator(), [q1, q2], [r], [0.0, 0.0], [0.0])
    p12 = np.sqrt(q1 * r)
    p22 = np.sqrt(r * (q2 + 2 * p12))
    np.testing.assert_allclose(reg.P, [[p12 * p22 / r, p12], [p12, p22]], rtol=1e-10)


def test_the_linearisation_is_the_jacobians():
    system = cart_pendulum()
    x, u = np.array([0.2, -0.1, 0.3, 0.4]), np.array([1.5])
    lin = linearise(system, x, u)
    eps = 1e-6
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        fd = (np.asarray(system.f(jnp.asarray(x + dx), jnp.asarray(u), jnp.asarray(system.params)))
              - np.asarray(system.f(jnp.asarray(x - dx), jnp.asarray(u),
                                    jnp.asarray(system.params)))) / (2 * eps)
        np.testing.assert_allclose(lin.A[:, j], fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(lin.B[:, 0], np.asarray(system.input_matrix(
        jnp.asarray(x), jnp.asarray(system.params)))[:, 0])


def test_a_point_that_is_no_equilibrium_or_cannot_be_stabilised_is_refused():
    with pytest.raises(ValueError, match="not an equilibrium"):
        lqr(cart_pendulum(), Q_CART, [0.3], [0.0, 0.0, 0.0, 1.0], [0.0])
    unstable_uncontrolled = asap.System(
        lambda x, u, th: jnp.array([th[0] * x[0], x[0] + u[0]]), 2, 1, [1.0]
    )
    with pytest.raises(ValueError, match="no stabilising LQR|does not stabilise"):
        lqr(unstable_uncontrolled, [1.0, 1.0], [1.0], [0.0, 0.0], [0.0])
    with pytest.raises(ValueError, match="R must be positive definite"):
        lqr(double_integrator(), [1.0, 1.0], [0.0], [0.0, 0.0], [0.0])


def test_a_short_horizon_balances_with_the_lqr_terminal_weight():
    """T = 0.3 s sees too little to keep the pendulum up from 0.3 rad: it falls over.
    With the Riccati solution as its terminal weight it balances (measured: final state
    within 1e-2 of upright, tracking cost 75 against 1528)."""
    system = cart_pendulum()
    reg = lqr(system, Q_CART, [0.3], np.zeros(4), np.zeros(1))
    runs = {}
    for name, P in (("none", np.zeros((4, 4))), ("lqr", reg.P)):
        cost = asap.QuadraticTrackingCost(Q_CART, P, np.zeros(4), angle_states=(0,))
        sac = asap.SAC(system, cost, 0.3, 1 / 60, order=2, R=0.3)
        runs[name] = asap.simulate(system, sac, [0.3, 0.0, 0.0, 0.0], 6.0, engine="scan")
    held = runs["lqr"]
    assert np.all(np.abs(held.state[-60:, 0]) < 0.02)  # upright over the last second
    assert abs(runs["none"].state[-1, 0]) > 1.0  # fell over
    assert held.total_cost < 0.2 * runs["none"].total_cost
