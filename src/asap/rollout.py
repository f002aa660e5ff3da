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
    step = step_map(system, cost, theta, dt)

    def body(carry, k):
        x, j = carry
        x_next, dj = step(x, t0 + k * dt, controls[k])
        return (x_next, j + dj), x_next

    steps = controls.shape[0]
    (x_f, j), xs = jax.lax.scan(body, (x0, jnp.zeros((), x0.dtype)), jnp.arange(steps))
    states = jnp.concatenate([x0[None], xs], axis=0)
    return states, j + cost.terminal_cost(x_f, t0 + steps * dt)


def rollout_cost(system, cost, theta, t0, x0, controls, dt) -> jax.Array:
    """The cost (3) of :func:`rollout` alone."""
    return rollout(system, cost, theta, t0, x0, controls, dt)[1]
