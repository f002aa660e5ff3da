"""Actuators in the model (asap.actuators.with_actuators) and in the closed loop.

The wrapped model's field and input matrix against finite differences, SAC's insertion
derivatives on it against simulated needles, and in closed loop: no rate and no position
beyond its limit, the plant receiving exactly what the plan assumed, and the adaptive
loop estimating the model's own parameters through the wrapper.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.actuators import ActuatedSystem, apply_rate_limits, with_actuators
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.insertion import insertion_gradient, insertion_hessian
from needles import fit_local_model

RATE = 0.8
BOUND = 0.5


def spring(x, u, theta):
    """A mass on a spring and damper, pushed by a force: theta = (k, c, b)."""
    return jnp.array([x[1], -theta[0] * x[0] - theta[1] * x[1] + theta[2] * u[0]])


@pytest.fixture(scope="module")
def plant():
    return asap.System(spring, 2, 1, {"k": 2.0, "c": 0.4, "b": 1.5},
                       input_bounds=(-BOUND, BOUND), name="spring")


@pytest.fixture(scope="module")
def model(plant):
    return with_actuators(plant, rate_limits=RATE)


def far_cost(model):
    # a set point the force cannot hold: the position must sit at its bound
    return model.lift_cost(asap.QuadraticTrackingCost(np.diag([50.0, 1.0]), np.diag([5.0, 0.0]),
                                                      np.array([1.0, 0.0])))


def test_the_wrapped_field_is_the_model_behind_its_actuators(coupled_system):
    base = coupled_system
    model = with_actuators(base, rate_limits={"u_a": 4.0}, time_constants={"u_b": 0.3})
    assert model.state_names[-2:] == ("u_a", "u_b")
    assert model.input_names == ("u_a_rate", "u_b_command")
    np.testing.assert_array_equal(model.lower, [-4.0, base.lower[1]])
    np.testing.assert_array_equal(model.params, base.params)
    theta = jnp.asarray(model.params)
    f, f_base = jax.jit(model.f), jax.jit(base.f)
    h, g = jax.jit(model.input_matrix), jax.jit(model.drift)
    rng = np.random.default_rng(5)
    for _ in range(3):
        x = jnp.asarray(rng.uniform(-1.0, 1.0, 5) * [1.0, 1.0, 1.0, 5.0, 5.0])
        v = jnp.asarray(rng.uniform(-1.0, 1.0, 2) * [4.0, 5.0])
        xdot = f(x, v, theta)
        np.testing.assert_allclose(xdot[:3], f_base(x[:3], x[3:], theta), rtol=1e-14)
        np.testing.assert_allclose(xdot[3:], [v[0], (v[1] - x[4]) / 0.3], rtol=1e-14)
        # the input matrix against central differences of the field
        eps = 1e-6
        fd = np.stack([(f(x, v + eps * e, theta) - f(x, v - eps * e, theta)) / (2 * eps)
                       for e in jnp.eye(2)], axis=1)
        np.testing.assert_allclose(h(x, theta), fd, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(g(x, theta), f(x, jnp.zeros(2), theta))
        np.testing.assert_allclose(f(x, v, theta), g(x, theta) + h(x, theta) @ v,
                                   rtol=1e-12, atol=1e-15)


def test_insertion_derivatives_on_a_wrapped_model_match_simulated_needles(
    coupled_system, coupled_cost
):
    model = with_actuators(coupled_system, rate_limits={"u_a": 4.0}, time_constants={"u_b": 0.3})
    cost = model.lift_cost(coupled_cost)
    spec = dict(x0=[0.4, -0.3, 0.6, 0.5, -1.0], nominal=[0.5, -0.4], value=[3.0, 2.0])
    sac = SAC_for(model, cost, nominal=np.asarray(spec["nominal"]))
    plan = sac.plan(0.0, spec["x0"])
    theta = jnp.asarray(model.params)
    u1 = jnp.asarray(spec["nominal"])
    v = jnp.asarray(spec["value"])
    for k_tau in (10, 45):
        x, rho, omega = plan.nominal_states[k_tau], plan.adjoint[k_tau], plan.second_adjoint[k_tau]
        d1 = float(insertion_gradient(model, theta, x, u1, v, rho))
        d2 = float(insertion_hessian(model, cost, theta, plan.times[k_tau], x, u1, v, rho, omega))
        fit1, fit2 = fit_local_model(model, cost, spec, float(plan.times[k_tau]), 1.0)
        assert abs(d1) > 1e-2
        np.testing.assert_allclose(d1, fit1, rtol=2e-3)
        np.testing.assert_allclose(d2, fit2, rtol=2e-2, atol=1e-2 * abs(d1))


def SAC_for(model, cost, **kwargs):
    # a horizon of 1 s in 0.01 s steps, where the nominal never reaches a bound
    return asap.SAC(model, cost, 1.0, 0.01, order=2, **kwargs)


def test_saturation_keeps_a_held_rate_inside_the_position_bounds(model):
    x = jnp.array([0.0, 0.0, BOUND - 0.1])
    # 0.1 of travel left: at most 0.2 / s for 0.5 s, the full rate for 0.1 s
    np.testing.assert_allclose(model.saturate_at(x, jnp.array([5.0]), 0.5), [0.2])
    np.testing.assert_allclose(model.saturate_at(x, jnp.array([5.0]), 0.1), [RATE])
    np.testing.assert_allclose(model.saturate_at(x, jnp.array([-5.0]), 0.5), [-RATE])
    at_bound = jnp.array([0.0, 0.0, BOUND])
    np.testing.assert_allclose(model.saturate_at(at_bound, jnp.array([0.3]), 0.1), [0.0])
    np.testing.assert_allclose(model.saturate_at(at_bound, jnp.array([-0.3]), 0.1), [-0.3])
    plan = model.project_controls(jnp.array([0.0, 0.0, 0.0]), jnp.full((40, 1), RATE), 0.1)
    positions = np.cumsum(np.asarray(plan)[:, 0]) * 0.1
    assert positions.max() == pytest.approx(BOUND, abs=1e-14)
    assert np.all(positions <= BOUND + 1e-14)
    assert np.all(np.asarray(plan)[8:] == 0.0)  # at the bound after 0.625 s: held there


@pytest.mark.parametrize("order", [1, 2])
def test_no_rate_and_no_position_ever_leaves_its_limit(plant, model, order):
    sac = asap.SAC(model, far_cost(model), 2.0, 0.1, order=order, R=1.0)
    res = asap.simulate(plant, sac, [0.0, 0.0], 12.0, engine="scan")
    assert res.state.shape[1] == 3
    rates, positions = res.control[:, 0], res.state[:, 2]
    assert np.all(np.abs(rates) <= RATE * (1 + 1e-12))
    assert np.all(np.abs(positions) <= BOUND * (1 + 1e-12))
    # the bound was reached, so the test means something
    assert np.max(positions) > 0.999 * BOUND
    # and every plan's predicted positions stay inside too
    for k in (0, 15, 40, 90):
        state = sac.init_state()._replace(planned=jnp.broadcast_to(res.control[k], (20, 1)))
        p = sac.plan_state(state, res.time[k], res.state[k])
        assert np.all(np.abs(np.asarray(p.nominal_states)[:, 2]) <= BOUND * (1 + 1e-12))
        assert np.all(np.abs(np.asarray(p.controls)) <= RATE * (1 + 1e-12))


def test_the_plant_receives_exactly_what_the_plan_assumed(plant, model):
    sac = asap.SAC(model, far_cost(model), 2.0, 0.1, R=1.0)
    res = asap.simulate(plant, sac, [0.1, 0.0], 6.0)  # the loop engine: cycle by cycle
    # the held rate is the command (nothing was cut on the way), and the positions are
    # what the plan predicted: the previous one advanced by the rate over the sample
    np.testing.assert_array_equal(res.control, res.info["requested_control"])
    np.testing.assert_allclose(res.state[1:, 2], res.state[:-1, 2] + 0.1 * res.control[:, 0],
                               rtol=0, atol=1e-15)
    # replayed cycle by cycle from the measured states: each plan's first sample is what
    # the plant received
    state, cycle = sac.init_state(), jax.jit(sac.cycle)
    for k in range(6):
        plan = sac.plan_state(state, res.time[k], res.state[k])
        state = cycle(state, jnp.asarray(res.time[k]), jnp.asarray(res.state[k]))[0]
        np.testing.assert_array_equal(np.asarray(plan.applied_control), res.control[k])
        assert np.abs(plan.nominal_states[:, 2]).max() <= BOUND


def test_a_position_command_is_followed_at_the_rate_limit(plant):
    # a controller without actuator states: the plant's actuator ramps toward its command
    sac = asap.SAC(plant, asap.QuadraticTrackingCost(np.diag([50.0, 1.0]), np.diag([5.0, 0.0]),
                                                     np.array([1.0, 0.0])), 2.0, 0.1)
    res = asap.simulate(plant, sac, [0.0, 0.0], 3.0, rate_limits=[RATE])
    commands = res.info["commanded_control"][:, 0]
    step = RATE * 0.1
    ends = [0.0]
    for c in commands:
        ends.append(float(apply_rate_limits(jnp.array([ends[-1]]), jnp.array([c]),
                                            jnp.array([step]))[0]))
    ends = np.array(ends)
    # what the plant received over each sample is the mean of the ramp between its ends
    np.testing.assert_allclose(res.control[:, 0], 0.5 * (ends[:-1] + ends[1:]), atol=1e-15)
    assert np.max(np.abs(np.diff(ends))) == pytest.approx(step)


def test_the_adaptive_loop_estimates_the_models_own_parameters(plant, model):
    cost = model.lift_cost(asap.QuadraticTrackingCost(
        np.diag([20.0, 1.0]), np.diag([2.0, 0.0]), lambda t: jnp.array([0.3 * jnp.sin(t), 0.0])
    ))
    sac = asap.SAC(model, cost, 2.0, 0.05, R=0.1)
    lp = LinearParameterisation(model)
    assert lp.n_unknown == plant.n_params
    estimator = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e4), ts=0.05, pole=2.0)
    theta0 = 1.5 * plant.params
    res = asap.simulate(plant, asap.AdaptiveSAC(sac, estimator), [0.0, 0.0], 30.0,
                        theta=theta0, engine="scan")
    final = res.info["theta"][-1]
    assert np.all(np.abs(final / plant.params - 1.0) < 0.05), final
    assert np.max(np.abs(res.control)) <= RATE * (1 + 1e-12)


def test_a_plant_flies_behind_the_models_actuators(plant, model):
    actuated = model.around(plant.with_params([3.0, 0.2, 1.0]))
    assert isinstance(actuated, ActuatedSystem)
    np.testing.assert_array_equal(actuated.params, [3.0, 0.2, 1.0])
    np.testing.assert_array_equal(actuated.rates, model.rates)
    np.testing.assert_array_equal(model.full_state([0.3, 0.1]), [0.3, 0.1, 0.0])
    sac = asap.SAC(model, far_cost(model), 1.0, 0.1)
    with pytest.raises(ValueError, match="differ from those of the controller's model"):
        asap.simulate(plant, sac, [0.0, 0.0], 1.0, rate_limits=[2 * RATE])
    with pytest.raises(ValueError, match="x0 must hold"):
        asap.simulate(plant, sac, [0.0, 0.0, 0.0, 0.0], 1.0)


def test_bad_actuators_are_refused(plant, coupled_system):
    with pytest.raises(ValueError, match="both a rate limit and a time constant"):
        with_actuators(coupled_system, rate_limits={"u_a": 1.0}, time_constants={"u_a": 1.0})
    with pytest.raises(ValueError, match="at least one finite"):
        with_actuators(plant)
    with pytest.raises(ValueError, match="unknown inputs"):
        with_actuators(plant, rate_limits={"thrust": 1.0})
    with pytest.raises(ValueError, match="must be positive"):
        with_actuators(plant, time_constants=[-1.0])
    with pytest.raises(TypeError, match="already has actuators"):
        with_actuators(with_actuators(plant, rate_limits=1.0), rate_limits=1.0)


def test_the_glider_study_plans_with_its_actuators_when_they_are_slow():
    from asap.studies.controllers import controller_model, make_sac
    from asap.studies.glider import glider_config, glider_spec

    spec = glider_spec()
    slow = glider_config(rate_limits=(0.005, 0.02))
    assert slow.controller.configuration == "actuator-aware"
    sac = make_sac(spec, slow, 2)
    assert isinstance(sac.system, ActuatedSystem) and sac.horizon == pytest.approx(10.0)
    np.testing.assert_allclose(np.diag(sac.R), [10 / 0.005**2, 10 / 0.02**2])
    np.testing.assert_array_equal(sac.system.rates, [0.005, 0.02])
    paper = glider_config(rate_limits=(0.005, 0.02), configuration="paper")
    assert controller_model(spec, paper) is spec.plant
    assert controller_model(spec, glider_config()) is spec.plant
    with pytest.raises(ValueError, match="needs rate_limits"):
        glider_config(configuration="actuator-aware")
