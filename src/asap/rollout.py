"""Prediction: the trajectory and cost (3) under a piecewise-constant control."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asap.adjoint import step_map
from asap.cost import Cost
from asap.system import System


def rollout(
    system: System,
    cost: Cost,
    theta,
    t0: jax.Array,
    x0: jax.Array,
    controls: jax.Array,
    dt: jax.Array,
):
    """Integrate the state and the running cost with RK4 under ``controls[k]`` held
    on ``[t0 + k dt, t0 + (k + 1) dt]``.

    Returns ``(states (N + 1, n), cost J)`` with ``J`` the running-cost integral plus
    the terminal cost at ``t0 + N dt``, eq. (3).
    """
    states, running, terminal = rollout_costs(system, cost, theta, t0, x0, controls, dt)
    return states, jnp.sum(running) + terminal


def rollout_costs(system, cost, theta, t0, x0, controls, dt, with_stages: bool = False):
    """:func:`rollout` with the cost split: ``(states, running (N,), terminal)``.

    ``running[k]`` is the running cost accrued over step ``k``. With ``with_stages``,
    also the RK4 stage points of every step, ``(N, 4, n)``, for
    :func:`asap.adjoint.adjoints`. The stages of a step run as a loop
    (:func:`asap.integrators.rk4_stages`), so the prediction compiles one copy of the
    model rather than four.
    """
    step = step_map(system, cost, theta, dt, with_stages=True, loop_stages=True)

    def body(x, k):
        x_next, dj, stages = step(x, t0 + k * dt, controls[k])
        return x_next, (x_next, dj, stages)

    steps = controls.shape[0]
    x_f, (xs, running, stages) = jax.lax.scan(body, x0, jnp.arange(steps))
    states = jnp.concatenate([x0[None], xs], axis=0)
    terminal = cost.terminal_cost(x_f, t0 + steps * dt)
    if with_stages:
        return states, running, terminal, stages
    return states, running, terminal


def tail_cost(system, cost, theta, t0, k0, x_k0, controls, dt) -> jax.Array:
    """The cost (3) accrued from step ``k0`` on, starting from ``x_k0`` at ``t0 + k0 dt``.

    ``k0`` may be traced: the loop runs only the ``N - k0`` steps that a change of the
    control from step ``k0`` on can affect (a needle at tau leaves the trajectory
    before tau as it was), which is what makes a candidate action cheap to simulate.
    """
    step = step_map(system, cost, theta, dt)
    steps = controls.shape[0]

    def body(k, carry):
        x, j = carry
        x_next, dj = step(x, t0 + k * dt, controls[k])
        return x_next, j + dj

    x_f, j = jax.lax.fori_loop(k0, steps, body, (x_k0, jnp.zeros((), x_k0.dtype)))
    return j + cost.terminal_cost(x_f, t0 + steps * dt)


def rollout_cost(system, cost, theta, t0, x0, controls, dt) -> jax.Array:
    """The cost (3) of :func:`rollout` alone."""
    return rollout(system, cost, theta, t0, x0, controls, dt)[1]
