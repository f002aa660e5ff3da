"""Prediction, eqs. (2)-(3): the trajectory and the cost under a piecewise-constant control.

The state and the running cost are integrated together with RK4
([`step_map`][asap.prediction.step_map]), so that the cost has the prediction's accuracy; the
adjoints ([`asap.adjoint`][asap.adjoint]) are the exact derivatives of this discrete prediction.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from asap.cost import Cost
from asap.integrators import rk4_stages
from asap.system import System


def extended_field(system: System, cost: Cost, theta):
    """``(x, t, u) -> (f(x, u, theta), l(x, u, t))``: the state's rate and the running
    cost's, integrated together so that the cost (3) has the prediction's accuracy."""

    def field(x, t, u):
        return jnp.concatenate([system.f(x, u, theta), cost.running_cost(x, t, u)[None]])

    return field


def step_map(
    system: System, cost: Cost, theta, dt, with_stages: bool = False, loop_stages: bool = False
):
    """One RK4 prediction step ``(x, t, u) -> (x_next, running cost accrued)``.

    With ``with_stages``, also the four stage points of the step, ``(4, n)``, which
    [`asap.adjoint.adjoints`][asap.adjoint.adjoints] differentiates at. ``loop_stages`` runs the
    four stages as a loop ([`asap.integrators.rk4_stages`][asap.integrators.rk4_stages]), which the
    nominal prediction does.
    """
    field = extended_field(system, cost, theta)

    def step(x, t, u):
        y, stages = rk4_stages(
            lambda yy, tt: field(yy[:-1], tt, u), jnp.concatenate([x, jnp.zeros(1, x.dtype)]),
            t, dt, loop=loop_stages,
        )
        if with_stages:
            return y[:-1], y[-1], stages[:, :-1]
        return y[:-1], y[-1]

    return step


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
    states, running, terminal = rollout_costs(system, cost, theta, t0, x0, controls, dt)
    return states, jnp.sum(running) + terminal


ControlLaw = Callable[[jax.Array, jax.Array], jax.Array]
"""``(k, x) -> u``: the control held over prediction step ``k`` from the state ``x`` at its
start (a feedback nominal control where no action is committed)."""


def rollout_costs(
    system, cost, theta, t0, x0, controls, dt, with_stages: bool = False,
    control_law: ControlLaw | None = None,
):
    """[`rollout`][asap.prediction.rollout] with the cost split: ``(states, running (N,),
    terminal)``.

    ``running[k]`` is the running cost accrued over step ``k``. With ``with_stages``,
    also the RK4 stage points of every step, ``(N, 4, n)``, for
    [`asap.adjoint.adjoints`][asap.adjoint.adjoints]. The stages of a step run as a loop
    ([`asap.integrators.rk4_stages`][asap.integrators.rk4_stages]), so the prediction compiles one
    copy of the model rather than four.

    With a ``control_law``, step ``k`` holds ``control_law(k, x_k)`` instead of
    ``controls[k]`` (which then only sets the number of steps), and the controls held
    are returned last, ``(N, m)``.
    """
    step = step_map(system, cost, theta, dt, with_stages=True, loop_stages=True)

    def body(x, k):
        if control_law is None:
            x_next, dj, stages = step(x, t0 + k * dt, controls[k])
            return x_next, (x_next, dj, stages)
        u = control_law(k, x)
        x_next, dj, stages = step(x, t0 + k * dt, u)
        return x_next, (x_next, dj, stages, u)

    steps = controls.shape[0]
    x_f, outputs = jax.lax.scan(body, x0, jnp.arange(steps))
    xs, running, stages = outputs[:3]
    states = jnp.concatenate([x0[None], xs], axis=0)
    terminal = cost.terminal_cost(x_f, t0 + steps * dt)
    out = (states, running, terminal) + ((stages,) if with_stages else ())
    return out + (outputs[3],) if control_law is not None else out


def tail_cost(
    system, cost, theta, t0, k0, x_k0, controls, dt, control_law: ControlLaw | None = None
) -> jax.Array:
    """The cost (3) accrued from step ``k0`` on, starting from ``x_k0`` at ``t0 + k0 dt``.

    ``k0`` may be traced: the loop runs only the ``N - k0`` steps that a change of the
    control from step ``k0`` on can affect (a needle at tau leaves the trajectory
    before tau as it was), which is what makes a candidate action cheap to simulate.
    With a ``control_law``, step ``k`` holds ``control_law(k, x_k)``.
    """
    step = step_map(system, cost, theta, dt)
    steps = controls.shape[0]

    def body(k, carry):
        x, j = carry
        u = controls[k] if control_law is None else control_law(k, x)
        x_next, dj = step(x, t0 + k * dt, u)
        return x_next, j + dj

    x_f, j = jax.lax.fori_loop(k0, steps, body, (x_k0, jnp.zeros((), x_k0.dtype)))
    return j + cost.terminal_cost(x_f, t0 + steps * dt)


def rollout_cost(system, cost, theta, t0, x0, controls, dt) -> jax.Array:
    """The cost (3) of [`rollout`][asap.prediction.rollout] alone."""
    return rollout(system, cost, theta, t0, x0, controls, dt)[1]
