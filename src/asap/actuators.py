"""Actuators between a controller's command and the plant: slew-rate limits.

A real actuator (a glider's pump and moving mass) cannot follow a command at once. The
plant-side model here moves the actuator toward the command by at most ``rate * ts`` per
sample ([`apply_rate_limits`][asap.actuators.apply_rate_limits]);
[`asap.simulate`][asap.simulation.closed_loop.simulate] applies it with
``rate_limits=`` and tells the controller where the actuator really is
([`asap.SAC.with_applied_control`][asap.controller.SAC.with_applied_control]), which is what an
estimator must regress on. An input map of the controller itself (what the plant can realise of a
command at all) is [`asap.SAC`][asap.controller.SAC]'s ``input_map``.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from asap.system import System


def as_rate_limits(rate_limits, system: System) -> np.ndarray | None:
    """Validate ``rate_limits``: ``None``, one rate per input, or a mapping by input name.

    Rates are in input units per second, positive; ``inf`` leaves an input unlimited.
    Returns ``None`` (no actuator model) or an ``(m,)`` float64 array.
    """
    if rate_limits is None:
        return None
    if isinstance(rate_limits, Mapping):
        unknown = set(rate_limits) - set(system.input_names)
        if unknown:
            raise ValueError(
                f"rate_limits names unknown inputs {sorted(unknown)}; the inputs are "
                f"{system.input_names}"
            )
        rates = np.array(
            [float(rate_limits.get(name, np.inf)) for name in system.input_names]
        )
    else:
        try:
            rates = np.asarray(rate_limits, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"rate_limits must be numbers, got {rate_limits!r}") from exc
        if rates.ndim > 1 or (rates.ndim == 1 and rates.shape[0] != system.n_inputs):
            raise ValueError(
                f"rate_limits must hold one rate per input {list(system.input_names)} (or "
                f"one number for all), got {rates.tolist()}"
            )
        rates = np.broadcast_to(rates, (system.n_inputs,)).copy()
    if np.any(np.isnan(rates)) or np.any(rates <= 0.0):
        raise ValueError(f"rate_limits must be positive (inf for unlimited), got {rates}")
    return rates


def apply_rate_limits(u_actuator: jax.Array, u_command: jax.Array, step: jax.Array) -> jax.Array:
    """The actuator after one sample: ``u_actuator`` moved toward ``u_command`` by at
    most ``step = rate * ts`` per input (a slew-rate limit; the result is held over
    the sample, like any control here). An infinite ``step`` passes the command
    through exactly."""
    moved = u_actuator + jnp.clip(u_command - u_actuator, -step, step)
    return jnp.where(jnp.isinf(step), u_command, moved)
