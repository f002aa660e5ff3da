"""Fixed-step integration of the prediction and of the plant.

The controller's prediction and the adjoints use the classical fourth-order
Runge-Kutta method on a uniform grid; everything is a ``lax.scan`` so that a whole
horizon compiles into one program.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

VectorField = Callable[[jax.Array, jax.Array], jax.Array]  # (y, t) -> ydot


RK4_NODES = (0.0, 0.5, 0.5, 1.0)
"""The classical RK4 tableau: stage ``i`` is evaluated at ``t + c_i dt`` and at
``y + c_i dt k_{i-1}`` (its Runge-Kutta matrix has only this subdiagonal)."""
RK4_WEIGHTS = (1.0 / 6.0, 2.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0)
"""The weights ``b_i`` of the four stages in the step."""


def rk4_stages(
    field: VectorField, y: jax.Array, t: jax.Array, dt: jax.Array, loop: bool = False
) -> tuple[jax.Array, jax.Array]:
    """One classical Runge-Kutta step and the points it evaluated ``field`` at.

    Returns ``(y_next, stages)`` with ``stages[i]`` the argument of the ``i``-th field
    evaluation, ``(4, ...)``: what the discrete adjoint of the step differentiates
    ([`asap.adjoint`][asap.adjoint]).

    With ``loop``, the four stages run as a loop over one evaluation of ``field``, with
    the tableau as the loop's data, rather than as four copies of it; the arithmetic is
    the same, in the same order. Compiled, the field is then one copy rather than four:
    XLA compiled the glider's 30-step prediction in 0.18 s rather than 0.66 s, at the
    same speed. Inside a loop that is itself batched (the candidate search) the stage
    loop costs run time, so it is the prediction's choice, not the default (the
    documentation's design notes on speed).
    """
    if loop:
        return _stage_loop(field, y, t, dt)
    k1 = field(y, t)
    y2 = y + 0.5 * dt * k1
    k2 = field(y2, t + 0.5 * dt)
    y3 = y + 0.5 * dt * k2
    k3 = field(y3, t + 0.5 * dt)
    y4 = y + dt * k3
    k4 = field(y4, t + dt)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), jnp.stack([y, y2, y3, y4])


def rk4_step(field: VectorField, y: jax.Array, t: jax.Array, dt: jax.Array) -> jax.Array:
    """One classical Runge-Kutta step of ``ydot = field(y, t)``."""
    return rk4_stages(field, y, t, dt)[0]


_STAGE_SUMS = tuple(6.0 * b for b in RK4_WEIGHTS)  # (1, 2, 2, 1), exactly in float64
"""``6 b_i``: the step is ``y + dt/6 sum_i (6 b_i) k_i``, summed in the written-out order."""


def _stage_loop(field: VectorField, y, t, dt):
    """[`rk4_stages`][asap.integrators.rk4_stages] as a loop over its four stages."""
    nodes = jnp.asarray(RK4_NODES, dtype=y.dtype)
    sums = jnp.asarray(_STAGE_SUMS, dtype=y.dtype)

    def stage(i, carry):
        total, k_previous, stages = carry
        y_i = y + nodes[i] * dt * k_previous  # the first node is 0: the first point is y
        k_i = field(y_i, t + nodes[i] * dt)
        return total + sums[i] * k_i, k_i, stages.at[i].set(y_i)

    zeros = jnp.zeros_like(y)
    start = (zeros, zeros, jnp.zeros((4,) + y.shape, y.dtype))
    total, _, stages = jax.lax.fori_loop(0, 4, stage, start)
    return y + (dt / 6.0) * total, stages


def integrate(
    field: VectorField, y0: jax.Array, t0: jax.Array, dt: jax.Array, steps: int
) -> jax.Array:
    """RK4 over ``steps`` uniform steps; returns ``(steps + 1, ...)`` including ``y0``."""

    def body(y, k):
        y_next = rk4_step(field, y, t0 + k * dt, dt)
        return y_next, y_next

    _, ys = jax.lax.scan(body, y0, jnp.arange(steps))
    return jnp.concatenate([y0[None], ys], axis=0)
