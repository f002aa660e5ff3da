"""SAC's two searches (asap.search), each against its definition.

* tau minimises the application-time criterion over the window, on sample boundaries;
* the duration chosen is the longest whose simulated cost change is negative;
* each simulated cost change equals a re-simulation of that needle from t0;
* the committed plan recedes by one sample per cycle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.prediction import rollout
from asap.search import (
    application_time,
    application_time_criterion,
    longest_improving,
    needle,
)


@pytest.fixture(scope="module")
def planner(coupled_system, coupled_cost):
    # two prediction steps per sample, so that "on a sample boundary" excludes points
    sac = asap.SAC(coupled_system, coupled_cost, 0.6, 0.05, order=2, R=0.5,
                   steps_per_sample=2, tau_window=0.4)
    x0 = np.array([0.4, -0.3, 0.6])
    return sac, x0, sac.plan(0.0, x0)


def test_tau_minimises_its_criterion_over_the_window(planner):
    sac, _, plan = planner
    s = sac.settings
    criterion = np.asarray(application_time_criterion(
        plan.times, plan.times[0], plan.saturated_schedule, plan.insertion_gradient,
        s.tau_exponent,
    ))
    # the criterion as its definition writes it
    elapsed = np.asarray(plan.times - plan.times[0])
    expected = (np.linalg.norm(np.asarray(plan.saturated_schedule), axis=1)
                + np.asarray(plan.insertion_gradient) + elapsed**s.tau_exponent)
    np.testing.assert_allclose(criterion, expected, rtol=1e-14, atol=1e-14)
    k_tau = int(application_time(jnp.asarray(criterion), s.tau_window_steps,
                                 s.samples_per_step))
    allowed = [k for k in range(s.horizon_steps)
               if k <= s.tau_window_steps and k % s.samples_per_step == 0]
    assert k_tau in allowed
    assert criterion[k_tau] == min(criterion[k] for k in allowed)
    assert float(plan.application_time) == pytest.approx(float(plan.times[k_tau]))


def test_tau_never_leaves_the_window_even_where_the_criterion_is_lower():
    criterion = jnp.array([5.0, 4.0, 3.0, -1.0, 2.0, -9.0, 0.0])
    # the lowest values sit outside the window (k = 5) or off a sample boundary (k = 3)
    assert int(application_time(criterion, window_steps=4, samples_per_step=2)) == 4
    assert int(application_time(criterion, window_steps=6, samples_per_step=1)) == 5
    # the last grid point starts no step
    assert int(application_time(jnp.array([1.0, 0.5, -3.0]), 2, 1)) == 1


def test_the_longest_improving_duration_is_chosen():
    # longest first: the first negative change wins, not the most negative
    accepted, j = longest_improving(jnp.array([0.3, -0.1, -2.0, -0.5]), jnp.asarray(10.0))
    assert bool(accepted) and int(j) == 1
    accepted, j = longest_improving(jnp.array([-0.2, -3.0]), jnp.asarray(10.0))
    assert bool(accepted) and int(j) == 0
    # no improvement, or only round-off of the nominal cost's size: apply nothing
    accepted, _ = longest_improving(jnp.array([0.1, 0.0, -1e-12]), jnp.asarray(1e3))
    assert not bool(accepted)


def test_plan_takes_the_longest_duration_whose_simulated_change_is_negative(planner):
    _, _, plan = planner
    simulated = np.asarray(plan.simulated_cost_changes)
    durations = np.asarray(plan.durations)
    assert np.all(np.diff(durations) < 0)  # longest first
    negative = np.nonzero(simulated < 0)[0]
    assert negative.size, "this case is meant to accept an action"
    assert bool(plan.accepted)
    assert float(plan.duration) == pytest.approx(durations[negative[0]])
    assert float(plan.simulated_cost_change) == pytest.approx(simulated[negative[0]])


def test_each_simulated_change_is_a_resimulation_of_its_needle(planner):
    sac, x0, plan = planner
    dt = sac.settings.dt
    theta = jnp.asarray(sac.system.params)
    J0 = float(rollout(sac.system, sac.cost, theta, jnp.asarray(0.0), jnp.asarray(x0),
                       plan.nominal_controls, dt)[1])
    assert J0 == pytest.approx(float(plan.nominal_cost), rel=1e-12)
    k_tau = int(round(float(plan.application_time) / dt))
    for steps, value, change in zip(np.asarray(sac.settings.duration_steps),
                                    np.asarray(plan.candidate_values),
                                    np.asarray(plan.simulated_cost_changes), strict=True):
        controls = needle(plan.nominal_controls, k_tau, steps, jnp.asarray(value))
        # the whole horizon from t0, not the tail from tau the search simulates
        J = float(rollout(sac.system, sac.cost, theta, jnp.asarray(0.0), jnp.asarray(x0),
                          controls, dt)[1])
        assert J - J0 == pytest.approx(float(change), rel=1e-9, abs=1e-10)


def test_needle_holds_its_value_on_its_steps_only():
    nominal = jnp.zeros((6, 2))
    u = needle(nominal, 2, 3, jnp.array([1.0, -1.0]))
    expected = np.zeros((6, 2))
    expected[2:5] = [1.0, -1.0]
    np.testing.assert_array_equal(u, expected)


def test_the_committed_plan_recedes_by_one_sample_per_cycle(coupled_system, coupled_cost):
    sac = asap.SAC(coupled_system, coupled_cost, 0.6, 0.05, order=2, R=0.5,
                   steps_per_sample=2)
    sps = sac.settings.samples_per_step
    state = sac.init_state()
    cycle = jax.jit(sac.cycle)
    x = jnp.array([0.4, -0.3, 0.6])
    for k in range(4):
        plan = sac.plan_state(state, k * sac.ts, x)
        new_state, u, _ = cycle(state, k * sac.ts, x)
        np.testing.assert_array_equal(u, plan.controls[0])
        # what is committed beyond this sample moves up by one sample
        np.testing.assert_array_equal(new_state.planned[:-sps], plan.controls[sps:])
        # and the default control fills the sample that enters the horizon
        np.testing.assert_array_equal(
            new_state.planned[-sps:], np.broadcast_to(sac.default_nominal(), (sps, 2))
        )
        state = new_state
        x = x + 0.01
