"""A running cost that reads the control, l(x, u, t), and a reference input for R.

(6') and (8') (asap.insertion's notes) against simulated needles; the local model used
by (10) against (8') as printed; (10) as the minimiser of its objective; the adjoints
as the derivatives of the predicted cost; and a set point held with first-order SAC
only when R pulls toward the hover input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.adjoint import adjoints
from asap.insertion import (
    control_cost_model,
    first_order_action,
    insertion_gradient,
    insertion_hessian,
    local_model,
    second_order_action,
    with_control_cost,
)
from asap.prediction import rollout_costs, tail_cost
from needles import fit_local_model

HORIZON = 1.0
TS = 0.01
SPEC = dict(x0=[0.4, -0.3, 0.6], nominal=[0.5, -0.4], value=[1.5, 1.0])


def control_cost():
    """A tracking cost with a control term whose reference moves in time and an x-u cross
    term, so that every term (6') and (8') add is exercised."""
    W = jnp.array([[0.8, 0.2], [0.2, 0.5]])

    def running(x, u, t):
        e = x - jnp.array([0.5 * jnp.sin(t), 0.0, 0.2])
        du = u - jnp.array([0.3 * jnp.cos(2.0 * t), -0.1])
        return 0.5 * (3.0 * e[0] ** 2 + e[1] ** 2 + 2.0 * e[2] ** 2) + 0.5 * du @ W @ du + (
            0.4 * x[0] * u[0]
        )

    return asap.Cost(running, lambda x, t: 0.5 * (2.0 * x[0] ** 2 + 0.5 * x[1] ** 2))


@pytest.fixture(scope="module")
def planned(coupled_system):
    cost = control_cost()
    assert cost.depends_on_control
    sac = asap.SAC(coupled_system, cost, HORIZON, TS, order=2,
                   nominal=np.asarray(SPEC["nominal"]))
    return coupled_system, cost, sac, sac.plan(0.0, SPEC["x0"])


@pytest.mark.parametrize("k_tau", [10, 45])
def test_6_and_8_with_a_control_cost_match_simulated_needles(planned, k_tau):
    system, cost, _, plan = planned
    theta = jnp.asarray(system.params)
    t = plan.times[k_tau]
    u1, v = (jnp.asarray(SPEC[k], dtype=float) for k in ("nominal", "value"))
    x, rho, omega = plan.nominal_states[k_tau], plan.adjoint[k_tau], plan.second_adjoint[k_tau]
    d1 = float(insertion_gradient(system, theta, x, u1, v, rho, cost, t))
    d2 = float(insertion_hessian(system, cost, theta, t, x, u1, v, rho, omega))
    fit1, fit2 = fit_local_model(system, cost, SPEC, float(t), HORIZON)
    assert abs(d1) > 1e-2
    np.testing.assert_allclose(d1, fit1, rtol=2e-3)
    # (measured: both agree with the fits to about 1e-5 relative)
    np.testing.assert_allclose(d2, fit2, rtol=2e-3, atol=1e-3 * abs(d1))
    # the paper's forms, which leave the control cost out, miss it
    paper_d1 = float(insertion_gradient(system, theta, x, u1, v, rho))
    assert abs(paper_d1 - fit1) > 10 * 2e-3 * abs(fit1)
    # (8) as printed is (8') less the terms the control cost adds
    f2 = system.f(x, v, theta)
    dl_dx, dl_dt = jax.grad(cost.running_cost), jax.grad(cost.running_cost, argnums=1)
    paper_d2 = float(d2 - (dl_dx(x, t, v) - dl_dx(x, t, u1)) @ f2
                     - dl_dt(x, t, v) + dl_dt(x, t, u1))
    assert abs(paper_d2 - fit2) > 5 * 2e-3 * abs(fit2)


def test_local_model_is_8_prime_as_printed(planned):
    system, cost, _, plan = planned
    theta = jnp.asarray(system.params)
    rng = np.random.default_rng(3)
    for k in (0, 17, 60):
        t, x = plan.times[k], plan.nominal_states[k]
        rho, omega = plan.adjoint[k], plan.second_adjoint[k]
        u1 = plan.nominal_controls[k]
        h = system.input_matrix(x, theta)
        model = with_control_cost(
            local_model(system, cost, theta, t, x, u1, rho, omega, h),
            control_cost_model(system, cost, theta, t, x, u1), u1,
        )
        for u in rng.uniform(-3, 3, (4, 2)):
            printed = insertion_hessian(system, cost, theta, t, x, u1, u, rho, omega)
            np.testing.assert_allclose(model(jnp.asarray(u)), printed, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("reference", [None, [0.7, -0.2]])
def test_10_minimises_its_objective_with_a_control_cost(planned, reference):
    system, cost, _, plan = planned
    theta = jnp.asarray(system.params)
    R = jnp.array([[2.0, 0.3], [0.3, 1.0]])
    lam = 0.04
    k = 20
    t, x = plan.times[k], plan.nominal_states[k]
    rho, omega, u1 = plan.adjoint[k], plan.second_adjoint[k], plan.nominal_controls[k]
    u_r = jnp.zeros(2) if reference is None else jnp.asarray(reference)

    def objective(u):
        return (lam * insertion_gradient(system, theta, x, u1, u, rho, cost, t)
                + 0.5 * lam**2 * insertion_hessian(system, cost, theta, t, x, u1, u, rho, omega)
                + 0.5 * (u - u_r) @ R @ (u - u_r))

    h = system.input_matrix(x, theta)
    extra = control_cost_model(system, cost, theta, t, x, u1)
    model = with_control_cost(local_model(system, cost, theta, t, x, u1, rho, omega, h), extra,
                              u1)
    u, regularised = second_order_action(
        model.gamma, model.delta, h.T @ rho + extra.gradient, R, lam,
        control_hessian=extra.hessian, u1=u1,
        reference_pull=None if reference is None else R @ u_r,
    )
    assert not bool(regularised)
    np.testing.assert_allclose(jax.grad(objective)(u), 0.0, atol=1e-9)
    # a minimum, not a saddle
    assert np.all(np.linalg.eigvalsh(np.asarray(jax.hessian(objective)(u))) > 0)


def test_adjoints_are_the_derivatives_of_the_predicted_cost_with_a_control_cost(planned):
    system, cost, _, _ = planned
    theta = jnp.asarray(system.params)
    steps, dt, t0 = 12, 0.1, 0.2
    controls = jnp.asarray(np.random.default_rng(5).uniform(-2, 2, (steps, 2)))
    times = t0 + dt * jnp.arange(steps + 1)
    xs, _, _, stages = rollout_costs(system, cost, theta, t0, jnp.asarray(SPEC["x0"]),
                                     controls, dt, with_stages=True)
    rho, omega = jax.jit(adjoints, static_argnums=(0, 1, 6))(
        system, cost, theta, times, xs, controls, True, stages
    )
    grad = jax.jit(jax.jacfwd(lambda x, k: tail_cost(system, cost, theta, t0, k, x, controls,
                                                     dt)))
    hess = jax.jit(jax.jacfwd(jax.jacfwd(lambda x, k: tail_cost(system, cost, theta, t0, k, x,
                                                                controls, dt))))
    for k in (0, 6, steps):
        np.testing.assert_allclose(rho[k], grad(xs[k], k), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(omega[k], hess(xs[k], k), rtol=1e-9, atol=1e-10)


def test_a_quadratic_tracking_cost_can_weigh_the_control():
    cost = asap.QuadraticTrackingCost([1.0, 2.0], [0.0, 0.0], [0.0, 0.0],
                                      control_weight=[0.5], control_reference=[2.0])
    value = cost.running_cost(jnp.array([1.0, 1.0]), 0.0, jnp.array([1.0]))
    assert float(value) == pytest.approx(0.5 * (1 + 2) + 0.5 * 0.5 * (1.0 - 2.0) ** 2)
    with pytest.raises(TypeError, match="reads the control"):
        cost.running_cost(jnp.ones(2), 0.0)
    with pytest.raises(ValueError, match="control_reference needs a control_weight"):
        asap.QuadraticTrackingCost([1.0], [0.0], [0.0], control_reference=[1.0])
    with pytest.raises(TypeError, match=r"running\(x, t\) or running\(x, u, t\)"):
        asap.Cost(lambda x: x @ x)


def test_first_order_action_pulls_toward_the_reference_input():
    h_rho = jnp.array([0.0])  # no sensitivity: only R speaks
    u = first_order_action(h_rho, jnp.array([1.0]), jnp.array([[1.0]]), -5.0)
    assert float(u[0]) == pytest.approx(0.0)
    u = first_order_action(h_rho, jnp.array([1.0]), jnp.array([[1.0]]), -5.0,
                           reference_pull=jnp.array([9.81]))
    assert float(u[0]) == pytest.approx(9.81)


def hover(x, u, theta):
    """A mass held up by a thrust: height and rate, thrust in N, mass theta[0]."""
    return jnp.array([x[1], u[0] / theta[0] - 9.81])


@pytest.mark.parametrize("order", [1, 2])
def test_a_set_point_is_held_when_r_pulls_toward_the_hover_thrust(order):
    mass = 1.5
    system = asap.System(hover, 2, 1, [mass], input_bounds=(0.0, 40.0), name="hover")
    cost = asap.QuadraticTrackingCost([50.0, 5.0], [0.0, 0.0], [1.0, 0.0])
    hover_thrust = mass * 9.81
    held = asap.SAC(system, cost, 1.0, 0.05, order=order, R=0.01, nominal=[hover_thrust],
                    reference_input=[hover_thrust])
    run = asap.simulate(system, held, [0.0, 0.0], 8.0, engine="scan")
    assert not run.diverged
    assert abs(run.state[-1, 0] - 1.0) < 0.02 and abs(run.state[-1, 1]) < 0.05
    if order == 1:
        # without the reference input R pulls the first-order action toward zero thrust,
        # and the mass does not reach the set point
        pulled = asap.SAC(system, cost, 1.0, 0.05, order=1, R=0.01, nominal=[hover_thrust])
        off = asap.simulate(system, pulled, [0.0, 0.0], 8.0, engine="scan")
        assert abs(off.state[-1, 0] - 1.0) > 10 * abs(run.state[-1, 0] - 1.0)


def test_a_control_cost_is_integrated_along_the_run(coupled_system):
    cost = asap.QuadraticTrackingCost([3.0, 1.0, 2.0], [0.0] * 3, [0.0, 0.0, 0.2],
                                      control_weight=[0.2, 0.1])
    sac = asap.SAC(coupled_system, cost, 0.5, 0.05, order=2)
    run = asap.simulate(coupled_system, sac, SPEC["x0"], 1.0, engine="scan")
    state_only = asap.QuadraticTrackingCost([3.0, 1.0, 2.0], [0.0] * 3, [0.0, 0.0, 0.2])
    # the recorded running cost is the state part plus the control part at each sample
    k = 7
    expected = state_only.running_cost(jnp.asarray(run.state[k]), run.time[k]) + 0.5 * (
        0.2 * run.control[k, 0] ** 2 + 0.1 * run.control[k, 1] ** 2
    )
    assert run.running_cost[k] == pytest.approx(float(expected))
    assert np.isfinite(run.total_cost) and run.total_cost > 0
