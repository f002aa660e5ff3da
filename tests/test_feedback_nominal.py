"""A feedback nominal control: u1 = kappa(x, t) wherever no action is committed.

The adjoints are the closed loop's: checked against the derivatives of the discrete
predicted cost with its control law. (6) and (8) (with the closed-loop terms of
asap.insertion.with_feedback_nominal) against the cost of simulated needles after which
the feedback resumes. And in closed loop, a feedback nominal (the LQR's) lowers the
swing-up's cost where the zero nominal coasts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.adjoint import closed_loop_adjoints
from asap.insertion import (
    feedback_gains,
    insertion_gradient,
    local_model,
    with_feedback_nominal,
)
from asap.lqr import lqr
from asap.models import cart_pendulum
from asap.prediction import rollout_costs, tail_cost

GAIN = 4.0 * jnp.array([[0.8, 0.3, -0.2], [-0.1, 0.2, 0.6]])


def law(x, t):
    """A linear feedback of the coupled model's state, strong enough that the closed
    loop's terms of (8) matter, unsaturated, and varying in time."""
    return 0.5 - GAIN @ x * (1.0 + 0.1 * jnp.sin(t))


@pytest.fixture(scope="module")
def fine_plan(coupled_system, coupled_cost):
    # a fine prediction grid, so that the feedback held over a step is nearly continuous
    sac = asap.SAC(coupled_system, coupled_cost, 0.5, 0.001, order=2, nominal=law)
    x0 = [0.4, -0.3, 0.6]
    return coupled_system, coupled_cost, sac, x0, sac.plan(0.0, x0)


def test_the_plan_follows_the_feedback_where_nothing_is_committed(fine_plan):
    system, _, sac, x0, plan = fine_plan
    xs = np.asarray(plan.nominal_states)
    for k in (0, 50, 200):
        expected = np.clip(np.asarray(law(jnp.asarray(xs[k]), plan.times[k])), system.lower,
                           system.upper)
        np.testing.assert_allclose(plan.nominal_controls[k], expected, rtol=1e-12)
    if not bool(plan.committed[0]):
        np.testing.assert_allclose(plan.applied_control, sac.saturate_feedback(
            jnp.asarray(x0), jnp.asarray(0.0)), rtol=1e-12)
    # and a cycle recedes it: what stays committed moves up one sample
    state = sac.init_state()
    new_state, _, _ = jax.jit(sac.cycle)(state, 0.0, jnp.asarray(x0))
    np.testing.assert_array_equal(new_state.committed[:-1], plan.committed[1:])
    assert not bool(new_state.committed[-1])


def test_closed_loop_adjoints_are_the_derivatives_of_the_predicted_cost(coupled_system,
                                                                       coupled_cost):
    system, cost = coupled_system, coupled_cost
    theta = jnp.asarray(system.params)
    steps, dt, t0 = 10, 0.05, 0.1
    times = t0 + dt * jnp.arange(steps + 1)
    placeholders = jnp.zeros((steps, 2))
    held = jnp.zeros(steps, dtype=bool).at[3:5].set(True)  # two committed steps
    values = placeholders.at[3:5].set(jnp.array([1.0, -0.5]))

    def control_law(k, x):
        return jnp.where(held[k], values[k], jnp.clip(law(x, times[k]), -5.0, 5.0))

    x0 = jnp.array([0.4, -0.3, 0.6])
    xs = rollout_costs(system, cost, theta, t0, x0, values, dt, control_law=control_law)[0]
    rho, omega = jax.jit(closed_loop_adjoints, static_argnums=(0, 1, 5, 6))(
        system, cost, theta, times, xs, control_law, True
    )

    def cost_to_go(x, k):
        return tail_cost(system, cost, theta, t0, k, x, values, dt, control_law)

    grad = jax.jit(jax.jacfwd(cost_to_go))
    hess = jax.jit(jax.jacfwd(jax.jacfwd(cost_to_go)))
    for k in (0, 3, 7, steps):
        np.testing.assert_allclose(rho[k], grad(xs[k], k), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(omega[k], hess(xs[k], k), rtol=1e-9, atol=1e-10)


def needle_fit(system, cost, x0, tau, value, horizon=0.5, fine=1e-4):
    """J(lambda) - J(0) of needles on [tau, tau + lambda], the feedback elsewhere (per fine
    step), fitted by ``a lambda + b lambda^2 / 2 + c lambda^3``."""
    theta = jnp.asarray(system.params)
    steps = int(round(horizon / fine))
    k_all = jnp.arange(steps)

    def J(n):
        on = (k_all >= int(round(tau / fine))) & (k_all < int(round(tau / fine)) + n)

        def control_law(k, x):
            return jnp.where(on[k], value, jnp.clip(law(x, k * fine), -5.0, 5.0))

        return tail_cost(system, cost, theta, 0.0, 0, x0, jnp.zeros((steps, 2)), fine,
                         control_law)

    counts = np.arange(0, 13) * 4
    Js = np.asarray(jax.jit(jax.vmap(J))(jnp.asarray(counts)))
    lams = counts[1:] * fine
    design = np.stack([lams, 0.5 * lams**2, lams**3], axis=1)
    coef, *_ = np.linalg.lstsq(design, Js[1:] - Js[0], rcond=None)
    return coef[0], coef[1]


def test_6_and_8_with_a_feedback_nominal_match_simulated_needles(fine_plan):
    system, cost, sac, x0, plan = fine_plan
    theta = jnp.asarray(system.params)
    k = 120
    t, x = plan.times[k], plan.nominal_states[k]
    rho, omega = plan.adjoint[k], plan.second_adjoint[k]
    u1 = sac.saturate_feedback(x, t)
    v = jnp.array([1.5, 1.0])
    h = system.input_matrix(x, theta)
    d1 = float(insertion_gradient(system, theta, x, u1, v, rho))
    model = local_model(system, cost, theta, t, x, u1, rho, omega, h)
    K, rate = feedback_gains(sac.saturate_feedback, jnp.zeros(1, dtype=bool), t[None],
                             x[None].repeat(2, 0))
    closed = with_feedback_nominal(model, K[0], rate[0], h, h.T @ rho,
                                   system.f(x, u1, theta), u1)
    fit1, fit2 = needle_fit(system, cost, jnp.asarray(x0), float(t), v)
    # (the prediction holds the feedback over 1 ms steps, the fit over 0.1 ms ones)
    np.testing.assert_allclose(d1, fit1, rtol=1e-2)
    np.testing.assert_allclose(float(closed(v)), fit2, rtol=1e-2)
    # (measured: 0.3 % and 0.5 %) the open-loop (8), which ignores that the feedback
    # resumes after the needle, misses by 35 %
    assert abs(float(model(v)) - fit2) > 10 * 1e-2 * abs(fit2)


def test_an_lqr_feedback_nominal_lowers_the_cost_of_holding_upright():
    """Measured: from 0.3 rad with T = 1.2 s, tracking cost 66 with the LQR's feedback as
    the nominal against 360 with the zero nominal, both upright at the end."""
    cart = cart_pendulum()
    Q = np.diag([200.0, 0.0, 100.0, 50.0])
    gain = jnp.asarray(lqr(cart, Q, [0.3], np.zeros(4), np.zeros(1)).K)

    def lqr_law(x, t):
        e = x.at[0].set(asap.cost.wrap_angle(x[0]))
        return -gain @ e

    cost = asap.QuadraticTrackingCost(Q, np.zeros((4, 4)), np.zeros(4), angle_states=(0,))
    runs = {}
    for name, nominal in (("zero", "zero"), ("lqr", lqr_law)):
        sac = asap.SAC(cart, cost, 1.2, 1 / 60, order=2, R=0.3, nominal=nominal)
        runs[name] = asap.simulate(cart, sac, [0.3, 0.0, 0.0, 0.0], 4.0, engine="scan")
    for run in runs.values():
        assert abs(float(asap.cost.wrap_angle(run.state[-1, 0]))) < 0.05
    assert runs["lqr"].total_cost < 0.5 * runs["zero"].total_cost


def test_a_feedback_nominal_is_checked(coupled_system, coupled_cost):
    with pytest.raises(ValueError, match=r"must map \(x, t\) to \(2,\)"):
        asap.SAC(coupled_system, coupled_cost, 0.5, 0.05, nominal=lambda x, t: x)
    with pytest.raises(ValueError, match="steps_per_sample=1"):
        asap.SAC(coupled_system, coupled_cost, 0.5, 0.05, nominal=law, steps_per_sample=2)
