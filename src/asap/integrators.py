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


def rk4_step(field: VectorField, y: jax.Array, t: jax.Array, dt: jax.Array) -> jax.Array:
    """One classical Runge-Kutta step of ``ydot = field(y, t)``."""
    k1 = field(y, t)
    k2 = field(y + 0.5 * dt * k1, t + 0.5 * dt)
    k3 = field(y + 0.5 * dt * k2, t + 0.5 * dt)
    k4 = field(y + dt * k3, t + dt)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def integrate(
    field: VectorField, y0: jax.Array, t0: jax.Array, dt: jax.Array, steps: int
) -> jax.Array:
    """RK4 over ``steps`` uniform steps; returns ``(steps + 1, ...)`` including ``y0``."""

    def body(y, k):
        y_next = rk4_step(field, y, t0 + k * dt, dt)
        return y_next, y_next

    _, ys = jax.lax.scan(body, y0, jnp.arange(steps))
    return jnp.concatenate([y0[None], ys], axis=0)
