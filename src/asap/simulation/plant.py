"""The plant: the true system advanced over one sampling period under a held control.

A plant is either an asap [`System`][asap.system.System], integrated with RK4 on finer steps
under a zero-order hold, or a [`DiscretePlant`][asap.simulation.plant.DiscretePlant], a
discrete-time step function ``x[k+1] = step(x[k], u[k])`` that is not a model of asap's
(a simulator's step, a map identified from data, an environment's update written in JAX).
[`plant_step`][asap.simulation.plant.plant_step] advances either, with the running cost
accrued over the sample.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_bounds, as_names, as_positive, as_vector
from asap.cost import Cost
from asap.prediction import step_map
from asap.system import System, draw_inputs, draw_states

Step = Callable[..., jax.Array]


class DiscretePlant:
    """A plant given as a discrete-time step function, one step per sampling period.

    Parameters
    ----------
    step:
        ``step(x, u) -> x_next`` or, with ``params``, ``step(x, u, theta) -> x_next``: a pure
        JAX function of a state ``(n,)``, the input held over the period ``(m,)`` and the
        parameter vector ``(p,)``, returning the state one period later, ``(n,)``. It
        needs no particular form in ``u`` (a clip or a saturation inside is fine: the
        controller plans with its own model, not with this one).
    n_states, n_inputs:
        Dimensions ``n`` and ``m``.
    ts:
        The period one call of ``step`` advances (s); a closed loop's controller must
        run at the same period.
    params:
        The parameter values ``theta`` passed to ``step`` (a sequence, or a mapping name
        to value whose keys become ``param_names``); ``None`` for a two-argument ``step``.

    Other Parameters
    ----------------
    state_names, input_names, param_names:
        Names for results and error messages (default ``x0, ...``, ``u0, ...``,
        ``theta0, ...``).
    input_bounds:
        ``(lower, upper)`` box of the inputs, where the derived discrete parametric model
        ([`DiscreteParameterisation`][asap.estimation._discrete.DiscreteParameterisation])
        draws its sample inputs; the plant itself does not clip.
    sample_states, state_scale:
        Where the derived parametric model checks its linearity: ``(k, n)`` states, or 8
        states drawn from ``N(0, state_scale^2)`` with a fixed seed.
    name:
        A label for results.

    Raises
    ------
    TypeError
        If ``step`` is not callable, takes a parameter vector that was not given (or the
        other way round), or does not return floating-point values.
    ValueError
        If ``step`` does not return an array of shape ``(n,)``, or an argument is out of
        range.

    Notes
    -----
    [`asap.simulate`][asap.simulation.closed_loop.simulate] and
    [`asap.simulate_batch`][asap.simulation.batch.simulate_batch] take a discrete plant in
    place of a [`System`][asap.system.System]: each sample is one call of ``step``
    (``substeps`` then only sets how finely the running cost is integrated, along the
    straight line between the two samples: see
    [`chord_cost`][asap.simulation.plant.chord_cost]).

    Examples
    --------
    Gymnasium's ``Pendulum-v1`` update, semi-implicit Euler at 0.05 s with its speed
    clip, in the lumps ``theta = (3 g / (2 l), 3 / (m l^2))``::

        def pendulum_step(x, u, theta):
            rate = jnp.clip(x[1] + (theta[0] * jnp.sin(x[0]) + theta[1] * u[0]) * 0.05, -8, 8)
            return jnp.array([x[0] + rate * 0.05, rate])

        plant = DiscretePlant(pendulum_step, 2, 1, ts=0.05, params={"a": 15.0, "b": 3.0})
    """

    def __init__(
        self,
        step: Step,
        n_states: int,
        n_inputs: int,
        ts: float,
        params: Sequence[float] | Mapping[str, float] | np.ndarray | None = None,
        *,
        state_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        param_names: Sequence[str] | None = None,
        input_bounds=None,
        sample_states=None,
        state_scale: float | Sequence[float] = 1.0,
        name: str = "discrete_plant",
    ) -> None:
        if not callable(step):
            raise TypeError(f"step must be callable step(x, u[, theta]), got {step!r}")
        for arg, value in (("n_states", n_states), ("n_inputs", n_inputs)):
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{arg} must be a positive integer, got {value!r}")
        if isinstance(params, Mapping):
            if param_names is not None and tuple(param_names) != tuple(params):
                raise ValueError("param_names must match the keys of params when both are given")
            param_names = tuple(params)
            params = list(params.values())
        takes_params = params is not None
        theta = np.zeros(0) if params is None else as_vector("params", params)
        if takes_params and theta.size == 0:
            raise ValueError("params must hold at least one value; None for step(x, u)")
        check_arity(step, takes_params)
        self.step = step
        self.takes_params = takes_params
        self.n_states = int(n_states)
        self.n_inputs = int(n_inputs)
        self.ts = as_positive("ts", ts)
        self.params = theta
        self.state_names = as_names("state_names", state_names, self.n_states, "x")
        self.input_names = as_names("input_names", input_names, self.n_inputs, "u")
        self.param_names = as_names("param_names", param_names, theta.size, "theta")
        self.input_bounds = as_bounds("input_bounds", input_bounds, self.n_inputs)
        self.state_scale = np.broadcast_to(
            np.asarray(state_scale, dtype=np.float64), (self.n_states,)
        ).copy()
        if sample_states is not None:
            sample_states = np.atleast_2d(np.asarray(sample_states, dtype=np.float64))
            if sample_states.shape[1] != self.n_states:
                raise ValueError(
                    f"sample_states must have shape (k, {self.n_states}), got "
                    f"{sample_states.shape}"
                )
        self.sample_states = sample_states
        self.name = str(name)
        self._check_output()

    @property
    def n_params(self) -> int:
        return int(self.params.size)

    @property
    def lower(self) -> np.ndarray:
        return self.input_bounds[0]

    @property
    def upper(self) -> np.ndarray:
        return self.input_bounds[1]

    def advance(self, x: jax.Array, u: jax.Array, theta: jax.Array) -> jax.Array:
        """``x[k+1]`` from ``x[k]`` and the input held over the period; ``theta`` is
        ignored by a two-argument ``step``."""
        if self.takes_params:
            return self.step(x, u, theta)
        return self.step(x, u)

    def with_params(self, params) -> DiscretePlant:
        """The same plant with other parameter values."""
        theta = as_vector("params", params, self.n_params)
        new = object.__new__(DiscretePlant)
        new.__dict__.update(self.__dict__)
        new.params = theta
        return new

    def default_sample_states(self, count: int = 8, seed: int = 0) -> np.ndarray:
        """``sample_states``, or ``count`` states drawn from ``N(0, state_scale^2)``."""
        return draw_states(self.sample_states, self.state_scale, count, seed)

    def sample_inputs(self, count: int, seed: int = 1) -> np.ndarray:
        """``count`` inputs drawn uniformly in the input box (``[-1, 1]`` where unbounded)."""
        return draw_inputs(self.lower, self.upper, count, seed)

    def _check_output(self) -> None:
        """The shape and type of ``step``'s output, from its trace alone (no compile)."""
        args = (
            jax.ShapeDtypeStruct((self.n_states,), jnp.float64),
            jax.ShapeDtypeStruct((self.n_inputs,), jnp.float64),
            jax.ShapeDtypeStruct((self.n_params,), jnp.float64),
        )
        try:
            out = jax.eval_shape(self.advance, *args)
        except Exception as exc:  # noqa: BLE001 - re-raised with context
            form = "step(x, u, theta)" if self.takes_params else "step(x, u)"
            raise TypeError(
                f"{form} failed on x of shape ({self.n_states},), u of shape "
                f"({self.n_inputs},), theta of shape ({self.n_params},): {exc}"
            ) from exc
        if not hasattr(out, "shape") or out.shape != (self.n_states,):
            raise ValueError(
                f"step must return the next state, an array of shape ({self.n_states},), "
                f"got {getattr(out, 'shape', type(out).__name__)}"
            )
        if not jnp.issubdtype(out.dtype, jnp.floating):
            raise TypeError(f"step must return floating-point values, got {out.dtype}")


def check_arity(step: Step, takes_params: bool) -> None:
    """Refuse a ``step`` whose signature contradicts whether ``params`` were given."""
    try:
        signature = inspect.signature(step)
    except (TypeError, ValueError):
        return  # a builtin or a wrapped callable without a signature: trust the caller
    kinds = [p.kind for p in signature.parameters.values()]
    if inspect.Parameter.VAR_POSITIONAL in kinds:
        return
    positional = [
        p for p in signature.parameters.values()
        if p.kind in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    ]
    required = sum(p.default is inspect.Parameter.empty for p in positional)
    if takes_params and len(positional) < 3:
        raise TypeError(
            "params were given but step takes (x, u): write step(x, u, theta), or leave "
            "params out"
        )
    if not takes_params and required > 2:
        raise TypeError(
            "step takes a parameter vector (x, u, theta): give its values as params=..."
        )


class Chord:
    """The straight line between two samples, as a model whose rate is its parameter.

    [`asap.prediction.step_map`][asap.prediction.step_map] integrates a running cost along
    any model's motion; along this one, ``x(t) = x_k + (t - t_k) v`` with ``theta = v``,
    the motion between two samples of a plant that gives nothing in between.
    """

    @staticmethod
    def f(x: jax.Array, u: jax.Array, theta: jax.Array) -> jax.Array:
        return theta


def chord_cost(cost: Cost, t, x, x_next, u, ts: float, substeps: int) -> jax.Array:
    """The running cost accrued over ``[t, t + ts]`` along the straight line from ``x`` to
    ``x_next`` with ``u`` held: RK4 on ``substeps`` steps, as the prediction integrates it.

    A discrete-time plant says nothing of its motion between samples; the chord is exact
    for the cost's quadrature where the motion is that line, and otherwise an ``O(ts^2)``
    approximation of the integral along the true motion. An angle must not be wrapped by
    the step function (wrapping is the cost's business, ``angle_states``), else the chord
    of a wrapping sample crosses the whole circle.
    """
    dt = ts / substeps
    step = step_map(Chord(), cost, (x_next - x) / ts, dt)

    def body(carry, k):
        xx, j = carry
        x_k, dj = step(xx, t + k * dt, u)
        return (x_k, j + dj), None

    (_, j), _ = jax.lax.scan(body, (x, jnp.zeros((), x.dtype)), jnp.arange(substeps))
    return j


def plant_step(
    plant: System | DiscretePlant, cost: Cost, theta, t, x, u, ts: float, substeps: int
):
    """Advance the plant over one sample with ``u`` held; returns ``(x_next, cost increment)``.

    A [`System`][asap.system.System] is integrated with the same RK4 step with running cost as
    the controller's prediction ([`asap.prediction.step_map`][asap.prediction.step_map]), on
    ``substeps`` finer steps, so that the reported tracking cost is the integral of (3)'s
    integrand along the true motion. A [`DiscretePlant`][asap.simulation.plant.DiscretePlant]
    takes one call of its step function, and the cost is integrated along the chord between
    the two samples ([`chord_cost`][asap.simulation.plant.chord_cost]).
    """
    if isinstance(plant, DiscretePlant):
        x_next = plant.advance(x, u, theta)
        return x_next, chord_cost(cost, t, x, x_next, u, ts, substeps)
    dt = ts / substeps
    step = step_map(plant, cost, theta, dt)

    def body(carry, k):
        xx, j = carry
        x_next, dj = step(xx, t + k * dt, u)
        return (x_next, j + dj), None

    (x_next, j), _ = jax.lax.scan(body, (x, jnp.zeros((), x.dtype)), jnp.arange(substeps))
    return x_next, j
