"""The plant: the true system advanced over one sampling period under a held control."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asap.cost import Cost
from asap.prediction import step_map
from asap.system import System


def plant_step(plant: System, cost: Cost, theta, t, x, u, ts: float, substeps: int):
    """Advance the plant over one sample with ``u`` held; returns ``(x_next, cost increment)``.

    The same RK4 step with running cost as the controller's prediction
    ([`asap.prediction.step_map`][asap.prediction.step_map]), on ``substeps`` finer steps, so that
    the reported tracking cost is the integral of (3)'s integrand along the true motion.
    """
    dt = ts / substeps
    step = step_map(plant, cost, theta, dt)

    def body(carry, k):
        xx, j = carry
        x_next, dj = step(xx, t + k * dt, u)
        return (x_next, j + dj), None

    (x_next, j), _ = jax.lax.scan(body, (x, jnp.zeros((), x.dtype)), jnp.arange(substeps))
    return x_next, j
