"""The cart-pendulum swing-up benchmark of the SAC literature (Ansari & Murphey 2016).

State ``(theta, thetadot, xc, xcdot)``: pendulum angle from upright (rad), its rate,
cart position (m) and velocity. Input: the cart acceleration ``u`` (m/s^2), ``|u| <= 10``.

    thetaddot = (g sin(theta) + u cos(theta)) / l
    xcddot    = u - b xcdot

The parameters are the lumped ``(g / l, 1 / l, b)`` so that the model is linear in them
(the estimation machinery can then identify an unknown length and cart damping);
``b = 0`` is the benchmark.
"""

from __future__ import annotations

import jax.numpy as jnp

from asap._validation import as_positive
from asap.system import System

GRAVITY = 9.81  # m/s^2, as in the benchmark


def cart_pendulum_dynamics(x, u, theta):
    g_over_l, inv_l, damping = theta
    angle, rate, _, velocity = x
    return jnp.array(
        [
            rate,
            g_over_l * jnp.sin(angle) + inv_l * jnp.cos(angle) * u[0],
            velocity,
            u[0] - damping * velocity,
        ]
    )


def cart_pendulum(
    length: float = 1.0,
    cart_damping: float = 0.0,
    gravity: float = GRAVITY,
    max_acceleration: float = 10.0,
) -> System:
    """The cart-pendulum with pendulum length ``length`` (m) and cart damping (1/s)."""
    length = as_positive("length", length)
    gravity = as_positive("gravity", gravity)
    cart_damping = as_positive("cart_damping", cart_damping, allow_zero=True)
    max_acceleration = as_positive("max_acceleration", max_acceleration)
    return System(
        cart_pendulum_dynamics,
        n_states=4,
        n_inputs=1,
        params={
            "gravity_over_length": gravity / length,
            "inverse_length": 1.0 / length,
            "cart_damping": cart_damping,
        },
        state_names=("theta", "theta_dot", "cart_x", "cart_v"),
        input_names=("cart_acceleration",),
        input_bounds=(-max_acceleration, max_acceleration),
        name="cart_pendulum",
        state_scale=(3.0, 3.0, 1.0, 1.0),
    )
