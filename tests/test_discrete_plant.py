"""Plants that are not asap models: a discrete-time step function in both engines and the
batch, the cost along the chord, and the refusals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.simulation import DiscretePlant, chord_cost

DT = 0.05


def pendulum(x, u, theta):
    return jnp.array([x[1], theta[0] * jnp.sin(x[0]) + theta[1] * u[0]])


def pendulum_step(x, u, theta):
    """Semi-implicit Euler with a speed clip (Gymnasium's Pendulum-v1)."""
    rate = jnp.clip(x[1] + (theta[0] * jnp.sin(x[0]) + theta[1] * u[0]) * DT, -8.0, 8.0)
    return jnp.array([x[0] + rate * DT, rate])


@pytest.fixture(scope="module")
def loop():
    model = asap.System(pendulum, 2, 1, {"a": 15.0, "b": 3.0}, input_bounds=(-2.0, 2.0),
                        state_names=("theta", "rate"), input_names=("torque",),
                        state_scale=(3.0, 8.0))
    plant = DiscretePlant(pendulum_step, 2, 1, DT, params={"a": 15.0, "b": 3.0},
                          state_names=("theta", "rate"), input_names=("torque",))
    cost = asap.QuadraticTrackingCost(Q=[2.0, 0.2], P=[0.0, 0.0], reference=[0.0, 0.0],
                                      angle_states=(0,))
    sac = asap.SAC(model, cost, horizon=1.0, ts=DT, order=1, R=0.002, max_duration=4 * DT)
    return model, plant, sac


def test_a_discrete_plant_is_advanced_by_its_own_step_in_both_engines(loop):
    _, plant, sac = loop
    x0 = [2.5, 0.0]
    run = asap.simulate(plant, sac, x0, 1.0)
    scan = asap.simulate(plant, sac, x0, 1.0, engine="scan")
    np.testing.assert_allclose(run.state, scan.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.control, scan.control, rtol=0, atol=1e-12)
    # each sample is exactly one call of the step function with the control held
    step = jax.jit(lambda x, u: pendulum_step(x, u, jnp.asarray(plant.params)))
    for k in range(run.control.shape[0]):
        np.testing.assert_array_equal(run.state[k + 1], step(run.state[k], run.control[k]))
    assert run.meta["plant"] == "discrete_plant" and run.meta["plant_params"] == {
        "a": 15.0, "b": 3.0
    }
    assert run.state_names == ("theta", "rate") and not run.diverged


def test_the_batch_takes_a_discrete_plant_as_the_runs_one_by_one(loop):
    model, plant, sac = loop
    x0s = np.array([[2.5, 0.0], [-1.0, 0.5]])
    thetas = np.stack([model.params, 2.0 * model.params])
    batch = asap.simulate_batch(plant, sac, x0s, 0.5, thetas)
    for i in range(2):
        single = asap.simulate(plant, sac, x0s[i], 0.5, engine="scan", theta=thetas[i])
        np.testing.assert_allclose(batch[i].state, single.state, rtol=0, atol=1e-10)
        assert batch[i].total_cost == pytest.approx(single.total_cost, rel=1e-10)


def test_the_cost_of_a_sample_is_integrated_along_the_chord():
    cost = asap.QuadraticTrackingCost(Q=[2.0, 4.0], P=[0.0, 0.0], reference=[0.5, 0.0])
    x, x_next, u = jnp.array([1.0, -2.0]), jnp.array([3.0, 1.0]), jnp.zeros(1)
    # 1/2 int_0^ts e(s)^T Q e(s) ds along e(s) = e0 + (e1 - e0) s / ts, in closed form
    e0, e1 = np.array([0.5, -2.0]), np.array([2.5, 1.0])
    exact = 0.5 * DT * np.sum(np.array([2.0, 4.0]) * (e0**2 + e0 * e1 + e1**2) / 3.0)
    for substeps in (1, 3):  # RK4 integrates the quadratic exactly
        got = chord_cost(cost, 0.0, x, x_next, u, DT, substeps)
        assert float(got) == pytest.approx(exact, rel=1e-12)


def test_a_two_argument_step_runs_without_parameters(loop):
    model, _, sac = loop
    theta = jnp.asarray(model.params)
    plant = DiscretePlant(lambda x, u: pendulum_step(x, u, theta), 2, 1, DT)
    assert plant.n_params == 0 and not plant.takes_params
    run = asap.simulate(plant, sac, [2.5, 0.0], 0.2, engine="scan")
    assert run.meta["plant_params"] == {} and run.state.shape == (5, 2)


@pytest.mark.parametrize(
    "args, kwargs, error, match",
    [
        ((pendulum_step, 2, 1, DT), {}, TypeError, "give its values as params"),
        ((lambda x, u: x, 2, 1, DT), {"params": [1.0]}, TypeError, "step takes \\(x, u\\)"),
        ((lambda x, u: x[:1], 2, 1, DT), {}, ValueError, "shape \\(2,\\)"),
        ((lambda x, u: jnp.zeros(2, dtype=jnp.int32), 2, 1, DT), {}, TypeError,
         "floating-point"),
        ((lambda x, u: x @ jnp.ones((3, 2)), 2, 1, DT), {}, TypeError, "step\\(x, u\\) failed"),
        ((pendulum_step, 2, 1, -DT), {"params": [1.0, 1.0]}, ValueError, "ts must be"),
        ((pendulum_step, 0, 1, DT), {"params": [1.0, 1.0]}, ValueError, "n_states"),
        (("not a function", 2, 1, DT), {}, TypeError, "step must be callable"),
    ],
)
def test_bad_discrete_plants_are_refused_naming_the_argument(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        DiscretePlant(*args, **kwargs)


def test_a_plant_at_another_period_is_refused(loop):
    _, plant, sac = loop
    other = DiscretePlant(pendulum_step, 2, 1, 2 * DT, params=plant.params)
    with pytest.raises(ValueError, match="must equal the controller's ts"):
        asap.simulate(other, sac, [2.5, 0.0], 1.0)
    with pytest.raises(ValueError, match="must equal the controller's ts"):
        asap.simulate_batch(other, sac, [2.5, 0.0], 1.0, plant.params[None])


def test_an_environment_as_plant_is_pointed_to_the_gymnasium_loop(loop):
    class Environment:
        action_space = observation_space = None

        def reset(self):
            pass

        def step(self, action):
            pass

    _, _, sac = loop
    with pytest.raises(TypeError, match="asap.gym.run_episodes"):
        asap.simulate(Environment(), sac, [2.5, 0.0], 1.0)
    with pytest.raises(TypeError, match="asap.System or an asap.simulation.DiscretePlant"):
        asap.simulate(object(), sac, [2.5, 0.0], 1.0)
