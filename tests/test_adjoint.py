"""The stage-by-stage discrete adjoint against automatic differentiation of the predicted cost.

:func:`asap.adjoint.adjoints` assembles rho and Omega from derivatives of single field
evaluations at the RK4 stage points (the module docstring derives it). Its claim is
that they are the exact gradient and Hessian of the *discrete* predicted cost (3) from
step k on, so they are checked against ``jax.grad`` and ``jax.hessian`` of that cost,
differentiated through the whole RK4 rollout, to round-off.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.adjoint import adjoints
from asap.models import cart_pendulum, glider
from asap.prediction import rollout_costs, step_map, tail_cost

HORIZON_STEPS = 12
DT = 0.1


def glider_case():
    system = glider()
    cost = asap.QuadraticTrackingCost(
        np.diag([3.0, 2.0, 0.5, 0.0, 0.0, 0.1]),
        np.diag([5.0, 4.0, 0.0, 0.0, 0.0, 0.0]),
        lambda t: jnp.array([0.3 * t, 0.1 * t, 0.0, 0.0, 0.0, 0.0]),
    )
    x0 = np.array([0.0, 0.0, -0.4, 0.3, 0.02, 0.01])
    rng = np.random.default_rng(3)
    controls = rng.uniform(-1.0, 1.0, (HORIZON_STEPS, 2)) * np.array([0.01, 0.05])
    return system, cost, x0, controls


def actuated_case(system, cost):
    # behind a rate-limited and a lagging actuator: their positions are states, which
    # the model reads where it read its inputs (and its input matrix depends on them)
    from asap.actuators import with_actuators

    wrapped = with_actuators(system, rate_limits={"u_a": 4.0}, time_constants={"u_b": 0.3})
    rng = np.random.default_rng(8)
    rates = rng.uniform(-1.0, 1.0, (HORIZON_STEPS, 2)) * np.array([4.0, 3.0])
    return wrapped, wrapped.lift_cost(cost), np.array([0.4, -0.3, 0.6, 0.5, -1.0]), rates


def coupled_case(system, cost):
    rng = np.random.default_rng(4)
    return system, cost, np.array([0.4, -0.3, 0.6]), rng.uniform(-2, 2, (HORIZON_STEPS, 2))


def unread_case():
    # the cart-pendulum's rates never read the cart position, and a pure integrator's
    # read no state: the derivatives skipped for them must still come out exact
    system = cart_pendulum()
    cost = asap.QuadraticTrackingCost(
        np.diag([4.0, 0.5, 2.0, 0.3]), np.diag([3.0, 0.0, 1.0, 0.0]), np.zeros(4)
    )
    rng = np.random.default_rng(6)
    return system, cost, np.array([2.5, 0.3, -0.4, 0.2]), rng.uniform(-5, 5, (HORIZON_STEPS, 1))


def integrator_case():
    system = asap.System(lambda x, u, theta: theta[0] * u, 2, 2, [1.5])
    cost = asap.QuadraticTrackingCost(
        np.array([[2.0, 0.5], [0.5, 1.0]]), np.eye(2), lambda t: jnp.array([jnp.sin(t), t])
    )
    rng = np.random.default_rng(7)
    return system, cost, np.array([0.3, -0.2]), rng.uniform(-1, 1, (HORIZON_STEPS, 2))


@pytest.fixture(params=["coupled", "glider", "cart_pendulum", "integrator", "actuated"])
def case(request, coupled_system, coupled_cost):
    if request.param == "glider":
        return glider_case()
    if request.param == "actuated":
        return actuated_case(coupled_system, coupled_cost)
    if request.param == "cart_pendulum":
        return unread_case()
    if request.param == "integrator":
        return integrator_case()
    return coupled_case(coupled_system, coupled_cost)


@pytest.mark.parametrize("second_order", [True, False])
def test_adjoints_are_the_derivatives_of_the_discrete_predicted_cost(case, second_order):
    system, cost, x0, controls = case
    theta = jnp.asarray(system.params)
    t0 = 0.2
    times = t0 + DT * jnp.arange(HORIZON_STEPS + 1)
    controls = jnp.asarray(controls)
    xs, _, _, stages = rollout_costs(
        system, cost, theta, t0, jnp.asarray(x0), controls, DT, with_stages=True
    )
    rho, omega = jax.jit(adjoints, static_argnums=(0, 1, 6))(
        system, cost, theta, times, xs, controls, second_order, stages
    )
    assert (omega is None) == (not second_order)

    def cost_to_go(x, k):
        # the cost (3) from step k on, through the whole RK4 rollout (k traced, so that
        # one compiled derivative serves every k)
        return tail_cost(system, cost, theta, t0, k, x, controls, DT)

    # forward mode: the tail's loop starts at a traced step, which reverse mode cannot take
    grad = jax.jit(jax.jacfwd(cost_to_go))
    hessian = jax.jit(jax.jacfwd(jax.jacfwd(cost_to_go)))
    for k in (0, 5, HORIZON_STEPS - 1, HORIZON_STEPS):
        expected = grad(xs[k], k)
        scale = float(jnp.max(jnp.abs(expected))) + 1.0
        np.testing.assert_allclose(rho[k], expected, rtol=1e-10, atol=1e-12 * scale)
        if second_order:
            hess = hessian(xs[k], k)
            np.testing.assert_allclose(omega[k], hess, rtol=1e-9,
                                       atol=1e-11 * (float(jnp.max(jnp.abs(hess))) + 1.0))


def test_stage_points_are_recomputed_when_not_given(coupled_system, coupled_cost):
    system, cost, x0, controls = coupled_case(coupled_system, coupled_cost)
    theta = jnp.asarray(system.params)
    times = DT * jnp.arange(HORIZON_STEPS + 1)
    controls = jnp.asarray(controls)
    xs, _, _, stages = rollout_costs(
        system, cost, theta, 0.0, jnp.asarray(x0), controls, DT, with_stages=True
    )
    compiled = jax.jit(adjoints, static_argnums=(0, 1, 6))
    given = compiled(system, cost, theta, times, xs, controls, True, stages)
    recomputed = compiled(system, cost, theta, times, xs, controls, True)
    for a, b in zip(given, recomputed, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def test_step_with_stages_is_the_plain_step(coupled_system, coupled_cost):
    theta = jnp.asarray(coupled_system.params)
    plain = step_map(coupled_system, coupled_cost, theta, DT)
    staged = step_map(coupled_system, coupled_cost, theta, DT, with_stages=True)
    x, u = jnp.array([0.4, -0.3, 0.6]), jnp.array([1.0, -0.5])
    x_next, dj = plain(x, 0.3, u)
    x_next_s, dj_s, stages = staged(x, 0.3, u)
    np.testing.assert_array_equal(x_next, x_next_s)
    np.testing.assert_array_equal(dj, dj_s)
    assert stages.shape == (4, 3)
    np.testing.assert_array_equal(stages[0], x)
