"""Shared fixtures: small models whose input matrix depends on the state."""

import jax.numpy as jnp
import numpy as np
import pytest

import asap


def coupled_dynamics(x, u, theta):
    """A three-state model with state-dependent h, so the grad-h terms of (8)-(10) matter."""
    a, b = theta
    return jnp.array(
        [
            x[1] + 0.3 * x[2] * u[1],
            -a * jnp.sin(x[0]) - 0.1 * x[1] + (1.0 + 0.5 * jnp.cos(x[0])) * u[0],
            -b * x[2] + x[0] * u[1] + 0.2 * x[1] ** 2,
        ]
    )


@pytest.fixture(scope="session")
def coupled_system():
    return asap.System(
        coupled_dynamics,
        3,
        2,
        {"a": 2.0, "b": 0.5},
        state_names=("p", "q", "r"),
        input_names=("u_a", "u_b"),
        input_bounds=(-5.0, 5.0),
        name="coupled",
    )


@pytest.fixture(scope="session")
def coupled_cost():
    def reference(t):
        return jnp.array([0.5 * jnp.sin(t), 0.0, 0.2])

    return asap.QuadraticTrackingCost(
        np.diag([3.0, 1.0, 2.0]), np.diag([2.0, 0.5, 1.0]), reference
    )

