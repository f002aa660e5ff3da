"""The two searches of a SAC cycle: when to act (the application time) and how long.

Both follow Ansari & Murphey (IEEE T-RO 2016), on the prediction grid of one cycle:

* the **application time** ``tau`` minimises ``||u2*_sat(t)|| + dJ/dlambda(t) +
  (t - t0)^beta`` over a window after ``t0``, on sample boundaries
  ([`application_time`][asap.search.application_time]);
* the **duration** ``lambda`` is the longest of ``lambda_max, lambda_max / 2, ...``
  whose needle, simulated from ``tau`` on, lowers the predicted cost
  ([`duration_search`][asap.search.duration_search]); if none does, nothing is applied.

The needle sits on ``[tau, tau + lambda]``: (8) is the second derivative of the cost
for a needle that starts at ``tau`` (the paper notes). Everything here is pure and
jittable; [`asap.SAC.cycle`][asap.controller.SAC.cycle] chains it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from asap.cost import Cost
from asap.prediction import ControlLaw, tail_cost
from asap.system import System


def application_time_criterion(
    times: jax.Array,
    t0: jax.Array,
    saturated_schedule: jax.Array,
    insertion_gradient: jax.Array,
    exponent: float,
) -> jax.Array:
    """The criterion ``||u2*_sat(t)|| + dJ/dlambda(t) + (t - t0)^beta`` on the grid.

    Parameters
    ----------
    times:
        ``(N + 1,)`` the horizon grid.
    t0:
        The cycle's time.
    saturated_schedule:
        ``(N + 1, m)`` the best action value at every grid point, clipped to the bounds.
    insertion_gradient:
        ``(N + 1,)`` dJ/dlambda (6) of those values.
    exponent:
        ``beta``: how strongly a late action is penalised.
    """
    elapsed = times - t0
    return jnp.linalg.norm(saturated_schedule, axis=1) + insertion_gradient + elapsed**exponent


def application_time(
    criterion: jax.Array, window_steps: int, samples_per_step: int
) -> jax.Array:
    """The grid index of ``tau``: the criterion's minimiser over the search window.

    The window is the grid points ``k <= window_steps`` that start a prediction step
    (``k < N``) on a sample boundary (``k`` a multiple of ``samples_per_step``), so that
    an action always starts where a sample does and every sample holds one value.
    """
    k_all = jnp.arange(criterion.shape[0])
    last_step = criterion.shape[0] - 1
    in_window = (
        (k_all <= window_steps) & (k_all < last_step) & (k_all % samples_per_step == 0)
    )
    return jnp.argmin(jnp.where(in_window, criterion, jnp.inf))


def needle(
    nominal_controls: jax.Array, k_tau: jax.Array, n_steps: jax.Array, value: jax.Array
) -> jax.Array:
    """The nominal controls ``(N, m)`` with ``value`` held on steps ``k_tau ..
    k_tau + n_steps - 1``: the action of duration ``n_steps dt`` applied at ``tau``."""
    k_step = jnp.arange(nominal_controls.shape[0])
    on = (k_step >= k_tau) & (k_step < k_tau + n_steps)
    return jnp.where(on[:, None], value[None, :], nominal_controls)


def needle_cost_change(
    system: System,
    cost: Cost,
    theta: jax.Array,
    t0: jax.Array,
    k_tau: jax.Array,
    x_tau: jax.Array,
    nominal_controls: jax.Array,
    n_steps: jax.Array,
    value: jax.Array,
    dt: float,
    nominal_tail: jax.Array,
    law_for: Callable[[jax.Array, jax.Array], ControlLaw] | None = None,
    committed: jax.Array | None = None,
) -> jax.Array:
    """The simulated change of the cost (3) that a needle brings.

    The needle of ``n_steps`` steps at ``value`` from step ``k_tau`` on is simulated from
    the nominal state ``x_tau`` at ``tau`` (the trajectory before ``tau`` does not
    change); ``nominal_tail`` is the nominal cost from ``tau`` on. With a feedback
    nominal, ``law_for(controls, held)`` gives the control law of a plan whose steps
    ``held`` are committed (``committed``, and the needle's).
    """
    controls = needle(nominal_controls, k_tau, n_steps, value)
    law = None
    if law_for is not None:
        k_step = jnp.arange(nominal_controls.shape[0])
        on = (k_step >= k_tau) & (k_step < k_tau + n_steps)
        law = law_for(controls, committed | on)
    return tail_cost(system, cost, theta, t0, k_tau, x_tau, controls, dt, law) - nominal_tail


class DurationSearch(NamedTuple):
    """What the duration search found, over the durations tried (longest first)."""

    values: jax.Array  # (K, m) the saturated action value of each duration
    predicted: jax.Array  # (K,) the local model's cost change of each
    simulated: jax.Array  # (K,) the simulated cost change of each
    accepted: jax.Array  # whether some duration lowers the simulated cost
    index: jax.Array  # the chosen duration (the longest that lowers it; 0 if none)


def longest_improving(
    simulated: jax.Array, nominal_cost: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """``(accepted, j)``: whether some simulated change is negative, and the first such
    (durations are ordered longest first). A change within round-off of the nominal
    cost's size (``1e-12 (1 + |J|)``) does not count as lowering it."""
    threshold = -1e-12 * (1.0 + jnp.abs(nominal_cost))
    improves = simulated < threshold
    return jnp.any(improves), jnp.argmax(improves)


def duration_search(
    candidate: Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array]],
    steps: jax.Array,
    durations: jax.Array,
    nominal_cost: jax.Array,
) -> DurationSearch:
    """Backtracking on the simulated cost: try every duration, keep the longest that helps.

    ``candidate(n_steps, lambda) -> (value, predicted, simulated)`` evaluates one
    duration (its action value, the local model's and the simulated cost change).
    Every duration is evaluated in one batched pass: a loop that stops at the first
    improvement would repeat the sequential horizon up to ``K`` times in the cycles
    where nothing improves, which are common.
    """
    values, predicted, simulated = jax.vmap(candidate)(steps, durations)
    accepted, j = longest_improving(simulated, nominal_cost)
    return DurationSearch(values, predicted, simulated, accepted, j)
