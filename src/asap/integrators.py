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
    field: VectorField, y: jax.Array, t: jax.Array, dt: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One classical Runge-Kutta step and the points it evaluated ``field`` at.

    Returns ``(y_next, stages)`` with ``stages[i]`` the argument of the ``i``-th field
    evaluation, ``(4, ...)``: what the discrete adjoint of the step differentiates
    (:mod:`asap.adjoint`).
    """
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


def integrate(
    field: VectorField, y0: jax.Array, t0: jax.Array, dt: jax.Array, steps: int
) -> jax.Array:
    """RK4 over ``steps`` uniform steps; returns ``(steps + 1, ...)`` including ``y0``."""

    def body(y, k):
        y_next = rk4_step(field, y, t0 + k * dt, dt)
        return y_next, y_next

    _, ys = jax.lax.scan(body, y0, jnp.arange(steps))
    return jnp.concatenate([y0[None], ys], axis=0)
