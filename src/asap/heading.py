"""A terminal heading term for a planar vehicle that tracks a path: the heading cost.

A cost on positions alone cannot tell a vehicle that ends the horizon heading along its
path from one that ends it heading away: both are charged only for where they are. For
a slow, underactuated vehicle (a fish, a boat) whose turns take longer than the horizon,
the difference decides whether it can still rejoin the path. The heading cost adds to a
base cost's terminal term

    1/2 w wrap(psi(T) - (chi_r(T) - beta))^2

with ``psi`` the vehicle's heading, ``chi_r(t)`` the course of the reference (the
direction it moves in) and ``beta`` the vehicle's sideslip, the angle between its
heading and the direction it moves in. On a steady turn a vehicle with sway
(``v2 != 0``) moves at ``beta`` off its heading, so its heading on the path is the
course minus ``beta``; a heading reference of the course alone would pull it off the
path by the sideslip. ``beta`` depends on the vehicle's dynamics, so it is measured
rather than modelled: the body-frame velocities ``(v1, v2)`` are low-passed over a
window and ``beta = atan2(v2_mean, v1_mean)``. The filter is the cost's state
([`Cost.observe`][asap.cost.Cost.observe]), carried in the controller's state like a
cost's weights.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_positive
from asap.cost import Cost, wrap_angle


class HeadingCost(Cost):
    """``base``'s cost with a terminal term on the heading against the reference's
    course, corrected by the measured sideslip (see the module's text).

    Parameters
    ----------
    base:
        The cost to extend: its running cost, reference and terminal term are kept.
    course:
        ``course(t) -> chi_r``: the direction the reference moves in at time ``t``
        (rad, a JAX function; in the same unwrapped sense as the heading state).
    weight:
        ``w`` of the heading term (cost units per rad^2).
    heading:
        Index of the heading state ``psi``.
    velocity:
        Indices of the body-frame surge and sway velocities ``(v1, v2)``.
    window:
        Time constant (s) of the low-pass filter of the measured velocities from which
        the sideslip is taken.

    Notes
    -----
    The filter starts from the first measured state and is updated once per controller
    cycle, with the time elapsed since the previous one, so a real-time loop whose
    period varies keeps the same window.
    """

    def __init__(
        self,
        base: Cost,
        course: Callable[[jax.Array], jax.Array],
        weight: float,
        *,
        heading: int,
        velocity: tuple[int, int],
        window: float,
    ) -> None:
        if not isinstance(base, Cost):
            raise TypeError(f"base must be an asap cost, got {type(base).__name__}")
        if not callable(course):
            raise TypeError("course must be a function of t")
        weight = float(weight)
        if not np.isfinite(weight) or weight < 0.0:
            raise ValueError(f"weight must be finite and non-negative, got {weight}")
        indices = (int(heading), int(velocity[0]), int(velocity[1]))
        if len(set(indices)) != 3 or min(indices) < 0:
            raise ValueError(
                f"heading and velocity must be three distinct state indices, got "
                f"heading={heading}, velocity={tuple(velocity)}"
            )
        window = as_positive("window", window)
        super().__init__(base.running, None)
        for name, value in (
            ("base", base), ("course", course), ("weight", weight), ("heading", indices[0]),
            ("velocity", indices[1:]), ("window", window),
        ):
            object.__setattr__(self, name, value)
        self._install((jnp.zeros(2), jnp.asarray(-jnp.inf)))

    def _install(self, state) -> None:
        """Set the terminal term of the filter ``state`` (mean velocities, last time)."""
        beta = self.sideslip(state)

        def terminal(x, t):
            error = wrap_angle(x[self.heading] - (self.course(t) - beta))
            return self.base.terminal_cost(x, t) + 0.5 * self.weight * error * error

        object.__setattr__(self, "terminal", terminal)
        object.__setattr__(self, "_state", state)

    @staticmethod
    def sideslip(state) -> jax.Array:
        """``beta`` of a filter state: the angle of the mean body-frame velocity."""
        mean, _ = state
        return jnp.arctan2(mean[1], mean[0])

    def reference(self, t: jax.Array) -> jax.Array | None:
        return self.base.reference(t)

    def check(self, n_states: int, n_inputs: int | None = None) -> None:
        largest = max(self.heading, *self.velocity)
        if largest >= n_states:
            raise ValueError(
                f"the heading cost reads state {largest}, but the system has {n_states} states"
            )
        super().check(n_states, n_inputs)

    def weights(self):
        """The filter's state: the mean body-frame velocities and the time of the last
        measurement (``-inf`` before the first)."""
        return self._state

    def with_weights(self, weights) -> HeadingCost:
        copy = object.__new__(type(self))
        copy.__dict__.update(self.__dict__)
        copy._install(weights)
        return copy

    def observe(self, weights, t, x):
        """The filter after the state ``x`` measured at ``t``: the mean velocities move
        toward the measured ones by ``1 - exp(-dt / window)`` (all the way at the first
        measurement, where ``dt`` is infinite)."""
        mean, last = weights
        dt = jnp.maximum(t - last, 0.0)
        gain = 1.0 - jnp.exp(-dt / self.window)
        v = jnp.stack([x[self.velocity[0]], x[self.velocity[1]]])
        return mean + gain * (v - mean), jnp.asarray(t, dtype=mean.dtype)
