"""The heading cost: its terminal term, its sideslip filter, and SAC carrying the filter."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.cost import QuadraticTrackingCost
from asap.heading import HeadingCost

WEIGHT, WINDOW = 40.0, 5.0


def unicycle(x, u, theta):
    """A planar vehicle with sway: (x, y, psi, v1, v2, omega); thrust and turning moment."""
    drag, sway_drag = theta
    _, _, psi, v1, v2, omega = x
    return jnp.array([
        v1 * jnp.cos(psi) - v2 * jnp.sin(psi),
        v1 * jnp.sin(psi) + v2 * jnp.cos(psi),
        omega,
        -drag * v1 + u[0],
        -sway_drag * v2 - 0.5 * v1 * omega,
        -omega + u[1],
    ])


def vehicle() -> asap.System:
    return asap.System(unicycle, 6, 2, {"drag": 0.5, "sway_drag": 2.0},
                       input_bounds=([0.0, -1.0], [2.0, 1.0]))


def course(t):
    return 0.1 * t


def base_cost():
    return QuadraticTrackingCost([1.0, 1.0, 0, 0, 0, 0], [2.0, 2.0, 0, 0, 0, 0],
                                 lambda t: jnp.array([t, 0.0, 0.0, 0.0, 0.0, 0.0]))


def heading_cost(weight=WEIGHT):
    return HeadingCost(base_cost(), course, weight, heading=2, velocity=(3, 4), window=WINDOW)


def state(psi=0.0, v1=1.0, v2=0.0, x=0.0, y=0.0):
    return jnp.array([x, y, psi, v1, v2, 0.0])


def test_the_heading_term_vanishes_for_a_vehicle_moving_along_the_course():
    """With the filter at the vehicle's own velocities, a vehicle whose motion (heading
    plus sideslip) points along the reference's course pays only the base cost."""
    cost, base = heading_cost(), base_cost()
    t = jnp.asarray(3.0)
    v1, v2 = 0.8, -0.15
    beta = math.atan2(v2, v1)
    x = state(psi=float(course(t)) - beta, v1=v1, v2=v2, x=1.0, y=0.5)
    filtered = cost.with_weights(cost.observe(cost.weights(), t, x))
    assert float(filtered.sideslip(filtered.weights())) == pytest.approx(beta, abs=1e-12)
    assert float(filtered.terminal_cost(x, t)) == pytest.approx(
        float(base.terminal_cost(x, t)), abs=1e-12)
    # ...and the course alone as the heading reference would charge the sideslip
    assert float(heading_cost().with_weights((jnp.array([1.0, 0.0]), t)).terminal_cost(x, t)) \
        == pytest.approx(float(base.terminal_cost(x, t)) + 0.5 * WEIGHT * beta**2, rel=1e-12)


@pytest.mark.parametrize("error", [0.3, -1.2, 2.9])
def test_the_heading_term_is_half_the_weight_times_the_wrapped_error_squared(error):
    cost, base = heading_cost(), base_cost()
    t = jnp.asarray(2.0)
    x = state(psi=float(course(t)) + error + 2.0 * math.pi)  # a full turn more: same heading
    assert float(cost.terminal_cost(x, t)) == pytest.approx(
        float(base.terminal_cost(x, t)) + 0.5 * WEIGHT * error**2, rel=1e-12)
    # its gradient in the heading, against a central difference
    grad = jax.grad(cost.terminal_cost)(x, t)[2]
    h = 1e-6
    dx = jnp.zeros(6).at[2].set(h)
    fd = (cost.terminal_cost(x + dx, t) - cost.terminal_cost(x - dx, t)) / (2 * h)
    assert float(grad) == pytest.approx(float(fd), rel=1e-7)
    assert float(grad) == pytest.approx(WEIGHT * error, rel=1e-9)


def test_the_filter_is_a_first_order_low_pass_in_the_elapsed_time():
    cost = heading_cost()
    first = cost.observe(cost.weights(), jnp.asarray(1.0), state(v1=0.5, v2=0.1))
    np.testing.assert_allclose(first[0], [0.5, 0.1])  # the first measurement, in full
    dt = 0.7
    second = cost.observe(first, jnp.asarray(1.0 + dt), state(v1=1.5, v2=-0.3))
    gain = 1.0 - math.exp(-dt / WINDOW)
    np.testing.assert_allclose(second[0], [0.5 + gain * 1.0, 0.1 - gain * 0.4], rtol=1e-12)
    # a constant measurement is reached: its sideslip, whatever the start
    w = second
    for k in range(1, 400):
        w = cost.observe(w, jnp.asarray(1.0 + dt + 0.25 * k), state(v1=0.9, v2=0.2))
    assert float(cost.sideslip(w)) == pytest.approx(math.atan2(0.2, 0.9), abs=1e-6)
    # a clock that goes back moves nothing
    back = cost.observe(second, jnp.asarray(0.0), state(v1=9.0, v2=9.0))
    np.testing.assert_allclose(back[0], second[0])


def test_with_weights_leaves_the_original_cost_as_it_was():
    cost = heading_cost()
    t = jnp.asarray(0.0)
    x = state(psi=0.2, v1=1.0, v2=-0.2)
    before = float(cost.terminal_cost(x, t))
    moved = cost.with_weights(cost.observe(cost.weights(), t, x))
    assert float(moved.terminal_cost(x, t)) != pytest.approx(before)
    assert float(cost.terminal_cost(x, t)) == before
    assert moved.reference(t) is not None and moved.running is cost.running


def test_sac_carries_the_filter_in_its_state_and_keeps_it_when_r_changes():
    system = vehicle()
    sac = asap.SAC(system, heading_cost(), 2.0, 0.1, R=np.eye(2))
    x = state(v1=0.6, v2=-0.1)
    s0 = sac.init_state()
    s1, u, _ = jax.jit(sac.cycle)(s0, jnp.asarray(0.0), x)
    mean, last = s1.weights.cost
    np.testing.assert_allclose(mean, [0.6, -0.1])
    assert float(last) == 0.0 and np.all(np.isfinite(np.asarray(u)))
    sac.step(0.0, np.asarray(x))
    sac.step(0.1, np.asarray(state(v1=1.0, v2=0.0)))
    kept = sac._state.weights.cost
    sac.set_weights(R=2.0 * np.eye(2))
    np.testing.assert_array_equal(sac._state.weights.cost[0], kept[0])
    # a plan from a state observes that state, as a cycle does
    plan = sac.plan(0.2, np.asarray(x))
    assert np.isfinite(float(plan.nominal_cost))


def test_bad_heading_costs_are_refused_with_the_argument_named():
    with pytest.raises(ValueError, match="weight"):
        heading_cost(weight=-1.0)
    with pytest.raises(ValueError, match="window"):
        HeadingCost(base_cost(), course, 1.0, heading=2, velocity=(3, 4), window=0.0)
    with pytest.raises(ValueError, match="distinct state indices"):
        HeadingCost(base_cost(), course, 1.0, heading=2, velocity=(2, 4), window=1.0)
    with pytest.raises(TypeError, match="base"):
        HeadingCost(lambda x, t: 0.0, course, 1.0, heading=2, velocity=(3, 4), window=1.0)
    small = asap.System(lambda x, u, th: -x + u[0], 3, 1, {})
    cost = HeadingCost(QuadraticTrackingCost([1.0] * 3, [1.0] * 3, np.zeros(3)), course, 1.0,
                       heading=2, velocity=(3, 4), window=1.0)
    with pytest.raises(ValueError, match="reads state 4, but the system has 3 states"):
        asap.SAC(small, cost, 1.0, 0.1)


def test_a_heading_cost_behind_slow_actuators_still_observes_the_vehicle():
    """Lifted onto a model with actuator states, the cost reads the vehicle's part of the
    state and keeps its filter in the controller's state."""
    from asap.actuators import with_actuators

    system = vehicle()
    actuated = with_actuators(system, rate_limits=[1.0, 1.0])
    lifted = actuated.lift_cost(heading_cost())
    sac = asap.SAC(actuated, lifted, 2.0, 0.1, R=np.eye(2))
    x = jnp.concatenate([state(v1=0.6, v2=-0.1), jnp.array([0.3, 0.0])])
    s1, _, _ = jax.jit(sac.cycle)(sac.init_state(), jnp.asarray(0.0), x)
    np.testing.assert_allclose(s1.weights.cost[0], [0.6, -0.1])
    moved = lifted.with_weights(s1.weights.cost)
    assert float(moved.terminal_cost(x, 0.0)) == pytest.approx(
        float(heading_cost().with_weights(s1.weights.cost).terminal_cost(x[:6], 0.0)))


def test_the_adaptive_loop_keeps_the_filter_when_r_changes():
    from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator

    system = vehicle()
    cost = heading_cost()
    lp = LinearParameterisation(system)
    loop = asap.AdaptiveSAC(asap.SAC(system, cost, 2.0, 0.1, R=np.eye(2)),
                            OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e2), ts=0.1))
    loop.step(0.0, np.asarray(state(v1=0.6, v2=-0.1)))
    observed = loop._state.controller.weights.cost
    np.testing.assert_allclose(observed[0], [0.6, -0.1])
    loop.set_weights(R=2.0 * np.eye(2))
    np.testing.assert_array_equal(loop._state.controller.weights.cost[0], observed[0])
    np.testing.assert_allclose(loop._state.controller.weights.R, 2.0 * np.eye(2))
