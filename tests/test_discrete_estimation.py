"""Estimation on a discrete-time plant: the derived one-step model, its estimator, and the
adaptive loop on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.estimation import (
    DiscreteEstimator,
    DiscreteParameterisation,
    DiscreteRLS,
    LinearParameterisation,
    NotLinearInParametersError,
    OnlineEstimator,
)
from asap.simulation import DiscretePlant

DT = 0.05
TRUTH = np.array([15.0, 3.0])


def pendulum(x, u, theta):
    return jnp.array([x[1], theta[0] * jnp.sin(x[0]) + theta[1] * u[0]])


def pendulum_step(x, u, theta):
    rate = jnp.clip(x[1] + (theta[0] * jnp.sin(x[0]) + theta[1] * u[0]) * DT, -8.0, 8.0)
    return jnp.array([x[0] + rate * DT, rate])


@pytest.fixture(scope="module")
def plant():
    return DiscretePlant(pendulum_step, 2, 1, DT, params={"a": 15.0, "b": 3.0},
                         state_names=("theta", "rate"), input_names=("torque",),
                         input_bounds=(-2.0, 2.0), state_scale=(3.0, 4.0))


@pytest.fixture(scope="module")
def record(plant):
    """A sum-of-sines run of the plant, below its speed clip: states (K + 1, 2), inputs (K, 2)."""
    step = jax.jit(lambda x, u: plant.advance(x, u, jnp.asarray(TRUTH)))
    xs, us = [np.array([np.pi - 0.3, 0.0])], []
    for k in range(200):
        u = np.array([0.6 * np.sin(1.3 * k * DT) + 0.4 * np.sin(3.1 * k * DT)])
        xs.append(np.asarray(step(xs[-1], u)))
        us.append(u)
    assert np.abs(np.array(xs)[:, 1]).max() < 8.0
    return np.array(xs), np.array(us)


def estimate(estimator, xs, us, theta0):
    update = jax.jit(estimator.update)
    state, u_prev, out = estimator.init(theta0), jnp.zeros(1), []
    for k in range(xs.shape[0]):
        state = update(state, jnp.asarray(xs[k]), u_prev)
        if k < us.shape[0]:
            u_prev = jnp.asarray(us[k])
        out.append(np.asarray(estimator.estimate(state)))
    return np.array(out), state


def test_the_one_step_model_is_the_derivative_of_the_step(plant):
    lp = DiscreteParameterisation(plant)
    assert lp.row_names == ("theta", "rate") and lp.unknown_names == ("a", "b")
    x, u = jnp.array([0.7, -1.2]), jnp.array([0.4])
    phi, kappa = lp.signals(x, u)
    np.testing.assert_allclose(phi, jax.jacfwd(lambda t: pendulum_step(x, u, t))(
        jnp.asarray(TRUTH)), rtol=1e-14)
    # exact for any theta: the step is linear in it
    other = jnp.array([7.0, -2.0])
    np.testing.assert_allclose(phi @ other + kappa, pendulum_step(x, u, other), rtol=1e-13)
    assert lp.plant is plant and lp.system.n_params == 2


def test_a_step_that_is_not_linear_in_its_parameters_is_refused():
    def rk4(x, u, theta):  # RK4 of a model linear in theta is not linear in theta
        def f(y):
            return pendulum(y, u, theta)

        k1 = f(x)
        k2 = f(x + 0.5 * DT * k1)
        k3 = f(x + 0.5 * DT * k2)
        k4 = f(x + DT * k3)
        return x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    nonlinear = DiscretePlant(rk4, 2, 1, DT, params=TRUTH)
    with pytest.raises(NotLinearInParametersError, match="nonlinearly"):
        DiscreteParameterisation(nonlinear)


def test_the_discrete_estimator_is_exact_where_the_filters_are_biased(plant, record):
    xs, us = record
    model = asap.System(pendulum, 2, 1, TRUTH, input_bounds=(-2.0, 2.0))
    theta0 = 2.0 * TRUTH
    discrete = DiscreteEstimator(DiscreteParameterisation(plant, rows=("rate",)),
                                 DiscreteRLS(2, p0=1e8))
    exact, state = estimate(discrete, xs, us, theta0)
    np.testing.assert_allclose(exact[-1], TRUTH, rtol=1e-6)
    assert np.nanmax(np.abs(state.eps)) < 1e-6 and not bool(state.skipped)
    # the continuous model seen through the filters regresses on an Euler update it does
    # not describe: biased by far more
    filtered = OnlineEstimator(LinearParameterisation(model), DiscreteRLS(2, p0=1e8), ts=DT)
    biased, _ = estimate(filtered, xs, us, theta0)
    assert np.abs(biased[-1] / TRUTH - 1).max() > 100 * np.abs(exact[-1] / TRUTH - 1).max()


def test_a_non_finite_measurement_is_skipped_and_the_next_one_primes_again(plant, record):
    xs, us = record
    est = DiscreteEstimator(DiscreteParameterisation(plant, rows=("rate",)),
                            DiscreteRLS(2, p0=1e8))
    update = jax.jit(est.update)
    state = est.init(2.0 * TRUTH)
    state = update(state, jnp.asarray(xs[0]), jnp.zeros(1))
    assert not bool(state.updated) and int(state.rls.count[0]) == 0  # only primed
    state = update(state, jnp.asarray(xs[1]), jnp.asarray(us[0]))
    before = np.asarray(est.estimate(state))
    assert bool(state.updated)
    state = update(state, jnp.array([np.nan, 0.0]), jnp.asarray(us[1]))
    assert bool(state.skipped) and np.array_equal(np.asarray(est.estimate(state)), before)
    state = update(state, jnp.asarray(xs[3]), jnp.asarray(us[2]))
    assert not bool(state.updated)  # primed again, no sample across the gap
    state = update(state, jnp.asarray(xs[4]), jnp.asarray(us[3]))
    assert bool(state.updated) and not bool(state.skipped)


def test_the_adaptive_loop_takes_the_discrete_estimator(plant):
    model = asap.System(pendulum, 2, 1, TRUTH, input_bounds=(-2.0, 2.0), state_scale=(3, 8))
    cost = asap.QuadraticTrackingCost(Q=[2.0, 0.2], P=[0.0, 0.0], reference=[0.0, 0.0],
                                      angle_states=(0,))
    sac = asap.SAC(model, cost, horizon=1.0, ts=DT, order=1, R=0.002, max_duration=4 * DT)
    est = DiscreteEstimator(DiscreteParameterisation(plant, rows=("rate",)),
                            DiscreteRLS(2, p0=1e4))
    adaptive = asap.AdaptiveSAC(sac, est)
    run = asap.simulate(plant, adaptive, [2.5, 0.0], 4.5, theta=2.0 * TRUTH, engine="scan")
    np.testing.assert_allclose(run.info["theta"][-1], TRUTH, rtol=0.01)
    assert abs(float(asap.cost.wrap_angle(run.state[-1, 0]))) < 0.05  # and it swings up


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda p, m: DiscreteParameterisation(m), TypeError, "DiscretePlant"),
        (lambda p, m: DiscreteEstimator(LinearParameterisation(m), DiscreteRLS(2)), TypeError,
         "DiscreteParameterisation"),
        (lambda p, m: DiscreteEstimator(DiscreteParameterisation(p), "rls"), TypeError,
         "DiscreteRLS"),
        (lambda p, m: DiscreteEstimator(DiscreteParameterisation(p), DiscreteRLS(2), ts=0.1),
         ValueError, "must equal the plant's ts"),
        (lambda p, m: DiscreteEstimator(DiscreteParameterisation(p), DiscreteRLS(3)),
         ValueError, "rls.n_params"),
        (lambda p, m: DiscreteParameterisation(DiscretePlant(lambda x, u: x, 2, 1, DT)),
         ValueError, "no parameters"),
    ],
)
def test_bad_discrete_estimators_are_refused(plant, make, error, match):
    model = asap.System(pendulum, 2, 1, TRUTH)
    with pytest.raises(error, match=match):
        make(plant, model)
