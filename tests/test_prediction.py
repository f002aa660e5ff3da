"""asap.rollout: the prediction's compiled program and the candidate tails."""

import jax
import jax.numpy as jnp
import numpy as np

import asap
from asap.models import glider
from asap.prediction import extended_field, rollout_costs, tail_cost

STEPS, DT = 20, 0.1


def glider_task():
    system = glider()
    cost = asap.QuadraticTrackingCost(
        np.diag([3.0, 2.0, 0.5, 0.0, 0.0, 0.1]), np.diag([5.0, 4.0, 0.0, 0.0, 0.0, 0.0]),
        lambda t: jnp.array([0.3 * t, 0.1 * t, 0.0, 0.0, 0.0, 0.0]),
    )
    rng = np.random.default_rng(5)
    controls = jnp.asarray(rng.uniform(-1.0, 1.0, (STEPS, 2)) * np.array([0.01, 0.05]))
    return system, cost, jnp.array([0.0, 0.0, -0.4, 0.3, 0.02, 0.01]), controls


def test_the_prediction_compiles_one_copy_of_the_model():
    # the RK4 stages of the prediction run as a loop: one field evaluation in its
    # program, where the written-out step had four (what makes it compile fast)
    system, cost, x0, controls = glider_task()
    theta = jnp.asarray(system.params)
    field = extended_field(system, cost, theta)
    one = jax.jit(lambda x: field(x, 0.0, controls[0])).lower(x0).as_text()
    prediction = jax.jit(
        lambda x: rollout_costs(system, cost, theta, 0.0, x, controls, DT, with_stages=True)
    ).lower(x0).as_text()
    assert one.count("stablehlo.cosine") > 0
    assert prediction.count("stablehlo.cosine") == one.count("stablehlo.cosine")


def test_a_tail_is_the_prediction_from_its_step_on():
    system, cost, x0, controls = glider_task()
    theta = jnp.asarray(system.params)
    xs, running, terminal = rollout_costs(system, cost, theta, 0.2, x0, controls, DT)
    for k in (0, 7, STEPS - 1):
        tail = tail_cost(system, cost, theta, 0.2, jnp.asarray(k), xs[k], controls, DT)
        np.testing.assert_allclose(tail, jnp.sum(running[k:]) + terminal, rtol=1e-12)
