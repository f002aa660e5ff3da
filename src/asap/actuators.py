"""Slow actuators: rate limits, and actuators as states of a model.

A real actuator (a glider's pump and moving mass) cannot follow a command at once.
[`with_actuators`][asap.actuators.with_actuators] puts rate-limited or lagging actuators
into a model ([`ActuatedSystem`][asap.actuators.ActuatedSystem]): their positions become
states and the controller commands their rates, so that SAC plans what they can do and no
plan leaves their bounds. [`asap.simulate`][asap.simulation.closed_loop.simulate] flies a
plant behind the same actuators, for a controller with them in its model or, with
``rate_limits=``, for one that commands positions; the end point of a sample's ramp is
[`apply_rate_limits`][asap.actuators.apply_rate_limits]' (which a discrete-time plant's
input follows as a jump). An input map of the controller itself (what the plant can
realise of a command at all) is [`asap.SAC`][asap.controller.SAC]'s ``input_map``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from asap.cost import Cost
from asap.system import System


def as_rate_limits(rate_limits, system: System) -> np.ndarray | None:
    """Validate ``rate_limits``: ``None``, one rate per input, or a mapping by input name.

    Rates are in input units per second, positive; ``inf`` leaves an input unlimited.
    Returns ``None`` (no actuator model) or an ``(m,)`` float64 array.
    """
    if rate_limits is None:
        return None
    return per_input("rate_limits", rate_limits, system, "rate", "inf for unlimited")


def apply_rate_limits(u_actuator: jax.Array, u_command: jax.Array, step: jax.Array) -> jax.Array:
    """The actuator after one sample: ``u_actuator`` moved toward ``u_command`` by at
    most ``step = rate * ts`` per input (a slew-rate limit; the result is held over
    the sample, like any control here). An infinite ``step`` passes the command
    through exactly."""
    moved = u_actuator + jnp.clip(u_command - u_actuator, -step, step)
    return jnp.where(jnp.isinf(step), u_command, moved)


# ---------------------------------------------------------------------------------------
# Actuators in the model: each slow input's position becomes a state


def per_input(name: str, values, system, unit: str = "value",
              none: str = "inf where none") -> np.ndarray:
    """``values`` (``None``, one number for all inputs, one per input, or a mapping by
    input name) as an ``(m,)`` array, ``inf`` where not given; checked positive. ``unit``
    names one value in the messages (``"rate"``), ``none`` what ``inf`` means. ``system``
    needs only ``input_names`` and ``n_inputs``."""
    if values is None:
        return np.full(system.n_inputs, np.inf)
    if isinstance(values, Mapping):
        unknown = set(values) - set(system.input_names)
        if unknown:
            raise ValueError(
                f"{name} names unknown inputs {sorted(unknown)}; the inputs are "
                f"{list(system.input_names)}"
            )
        out = np.array([float(values.get(n, np.inf)) for n in system.input_names])
    else:
        try:
            out = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be numbers, got {values!r}") from exc
        if out.ndim > 1 or (out.ndim == 1 and out.shape[0] != system.n_inputs):
            raise ValueError(
                f"{name} must hold one {unit} per input {list(system.input_names)} (or one "
                f"number for all), got {out.tolist()}"
            )
        out = np.broadcast_to(out, (system.n_inputs,)).copy()
    if np.any(np.isnan(out)) or np.any(out <= 0.0):
        raise ValueError(f"{name} must be positive ({none}), got {out.tolist()}")
    return out


class ActuatedSystem(System):
    """A [`System`][asap.system.System] with actuator dynamics: each slow input's
    position is a state, and the controller commands its rate (or, for a lag, its
    target). Built by [`with_actuators`][asap.actuators.with_actuators].

    The states are the model's, then the position ``a_j`` of each slow input ``j`` (named
    after the input). The inputs are, per input of the model, one of

    - ``"rate"``: a rate-limited actuator, ``da_j/dt = v_j`` with ``|v_j| <= rate_j``
      (the input's bounds), named ``<input>_rate``;
    - ``"lag"``: a first-order lag, ``da_j/dt = (v_j - a_j) / time_constant_j``, the
      command ``v_j`` in the model's input bounds, named ``<input>_command``;
    - ``"instant"``: the model's input itself.

    The model sees ``a_j`` where it saw ``u_j``, so the result is control-affine in
    ``v`` whenever the model is in ``u``, keeps the model's parameters (an estimator of
    the wrapped system estimates the original ones) and reads no parameter in the
    actuator rows. The model's input bounds become bounds on the positions: a
    rate-limited position stays in them because every held rate is cut where it would
    cross them ([`saturate_at`][asap.actuators.ActuatedSystem.saturate_at]), in the
    controller's plan ([`project_controls`][asap.actuators.ActuatedSystem.project_controls])
    as at the plant's end stops; a lag's position stays in them because its command does.

    Attributes
    ----------
    base:
        The model without actuators.
    kinds:
        Per input of ``base``: ``"instant"``, ``"rate"`` or ``"lag"``.
    rates:
        ``(m,)`` the rate limits (``inf`` where the input is not rate-limited).
    time_constants:
        ``(m,)`` the lags' time constants (``inf`` where none).
    """

    base: System
    kinds: tuple[str, ...]
    rates: np.ndarray
    time_constants: np.ndarray

    @property
    def slow_inputs(self) -> tuple[int, ...]:
        """Indices (in ``base``'s inputs) of the inputs whose position is a state."""
        return tuple(j for j, k in enumerate(self.kinds) if k != "instant")

    @functools.cached_property
    def _slow_index(self) -> np.ndarray:
        """``slow_inputs`` as an index array."""
        return np.array(self.slow_inputs, dtype=int)

    @functools.cached_property
    def _slow_is_rate(self) -> np.ndarray:
        """Per slow input, whether it is rate-limited (else a lag)."""
        return np.array([self.kinds[j] == "rate" for j in self.slow_inputs], dtype=bool)

    @property
    def n_base_states(self) -> int:
        return self.base.n_states

    def split(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(model state, actuator positions)`` of a state of this system."""
        n = self.base.n_states
        return x[..., :n], x[..., n:]

    def physical_input(self, x: jax.Array, v: jax.Array) -> jax.Array:
        """The input the model receives: the actuators' positions for slow inputs,
        ``v`` itself for instant ones."""
        _, a = self.split(x)
        slow = self._slow_index
        return jnp.asarray(v).at[slow].set(a) if slow.size else jnp.asarray(v)

    def _rate_window(self, a: jax.Array, hold) -> tuple[jax.Array, jax.Array]:
        """The rates of the slow inputs that keep each position in its bounds for
        ``hold`` seconds, intersected with the rate limits: ``(low, high)`` over the
        slow inputs (lags: their command bounds)."""
        slow = self._slow_index
        lo, hi = self.base.lower[slow], self.base.upper[slow]
        is_rate = self._slow_is_rate
        rate = np.where(is_rate, self.rates[slow], np.inf)
        reach_lo = jnp.where(jnp.isfinite(lo), (lo - a) / hold, -jnp.inf)
        reach_hi = jnp.where(jnp.isfinite(hi), (hi - a) / hold, jnp.inf)
        low = jnp.where(is_rate, jnp.maximum(-rate, jnp.minimum(reach_lo, 0.0)), lo)
        high = jnp.where(is_rate, jnp.minimum(rate, jnp.maximum(reach_hi, 0.0)), hi)
        return low, high

    def saturate_at(self, x: jax.Array, u: jax.Array, hold) -> jax.Array:
        """``u`` cut to what the actuators admit when held for ``hold`` seconds from
        ``x``: the input box, and for a rate-limited input no more rate than takes its
        position to a bound within ``hold`` (a position already at a bound may only
        leave it)."""
        u = self.saturate(u)
        slow = self._slow_index
        if not slow.size:
            return u
        _, a = self.split(x)
        low, high = self._rate_window(a, hold)
        return u.at[slow].set(jnp.minimum(jnp.maximum(u[slow], low), high))

    def project_controls(
        self, x0: jax.Array, controls: jax.Array, dt: float, samples_per_step: int = 1
    ) -> jax.Array:
        """A plan of held inputs ``(N, m)`` from ``x0`` made admissible step by step:
        each step's input cut ([`saturate_at`][asap.actuators.ActuatedSystem.saturate_at])
        so that the actuators' positions stay in their bounds to the end of the sample
        it belongs to (``samples_per_step`` prediction steps of ``dt`` per sample), the
        positions advanced exactly (a held rate moves a position linearly)."""
        slow = self._slow_index
        if not slow.size:
            return jax.vmap(self.saturate)(controls)
        _, a0 = self.split(x0)
        sps = int(samples_per_step)
        is_rate = self._slow_is_rate
        tc = self.time_constants[slow]

        def body(a, kv):
            k, v = kv
            hold = (sps - k % sps) * dt
            x = jnp.concatenate([jnp.zeros(self.base.n_states, a.dtype), a])
            v = self.saturate_at(x, v, hold)
            w = v[slow]
            decay = np.exp(-dt / np.where(is_rate, 1.0, tc))
            a_next = jnp.where(is_rate, a + w * dt, w + (a - w) * decay)
            return a_next, v

        _, out = jax.lax.scan(body, a0, (jnp.arange(controls.shape[0]), controls))
        return out

    def follow(self, x: jax.Array, command: jax.Array, ts: float) -> jax.Array:
        """The input that makes the actuators follow a command of the model's inputs
        (positions) over one sample of ``ts``: a rate-limited input moves toward its
        command as fast as allowed, arriving within the sample if it can; a lag's
        command is the command; an instant input passes."""
        _, a = self.split(x)
        slow = self._slow_index
        v = jnp.asarray(command)
        if slow.size:
            is_rate = self._slow_is_rate
            target = self.base.saturate(v)[slow]
            v = v.at[slow].set(jnp.where(is_rate, (target - a) / ts, target))
        return self.saturate_at(x, v, ts)

    def mean_input(self, x: jax.Array, v: jax.Array, ts: float) -> jax.Array:
        """The model's input averaged over one sample of ``ts`` with ``v`` held from
        ``x`` (what a zero-order-hold regression should see): a rate-limited position
        ramps, a lag's relaxes exponentially toward its command."""
        _, a = self.split(x)
        slow = self._slow_index
        u = jnp.asarray(v)
        if not slow.size:
            return u
        is_rate = self._slow_is_rate
        tc = np.where(is_rate, 1.0, self.time_constants[slow])
        w = u[slow]
        lag_mean = w + (a - w) * (tc / ts) * (1.0 - np.exp(-ts / tc))
        return u.at[slow].set(jnp.where(is_rate, a + 0.5 * w * ts, lag_mean))

    def initial_positions(self) -> np.ndarray:
        """Where the actuators start unless told: at zero, clipped to their bounds."""
        slow = list(self.slow_inputs)
        return np.clip(np.zeros(len(slow)), self.base.lower[slow], self.base.upper[slow])

    def full_state(self, x0) -> np.ndarray:
        """``x0`` of the model (positions appended at
        [`initial_positions`][asap.actuators.ActuatedSystem.initial_positions]) or of this
        system, as a state of this system."""
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape[-1] == self.n_states:
            return x0
        if x0.shape[-1] != self.base.n_states:
            raise ValueError(
                f"x0 must hold the model's {self.base.n_states} states or these "
                f"{self.n_states} (with the actuators' positions), got {x0.shape[-1]}"
            )
        a0 = np.broadcast_to(self.initial_positions(), x0.shape[:-1] + (len(self.slow_inputs),))
        return np.concatenate([x0, a0], axis=-1)

    def around(self, plant: System) -> ActuatedSystem:
        """The same actuators around another model of the same inputs (the true
        plant): what the plant does is then what this system predicts."""
        if plant.n_inputs != self.base.n_inputs or plant.n_states != self.base.n_states:
            raise ValueError(
                f"the plant has {plant.n_states} states and {plant.n_inputs} inputs; these "
                f"actuators wrap a model of {self.base.n_states} and {self.base.n_inputs}"
            )
        return with_actuators(
            plant, rate_limits=self.rates, time_constants=self.time_constants, check=False
        )

    def lift_cost(self, cost: Cost) -> ActuatedCost:
        """``cost`` of the model as a cost of this system (it reads the model's states
        and, if it reads the control, the physical input)."""
        return ActuatedCost(self, cost)


class ActuatedCost(Cost):
    """A model's cost read on an [`ActuatedSystem`][asap.actuators.ActuatedSystem]'s
    states: the model's part of the state, and the physical input where the cost reads
    the control. Its reference is the model's, the actuators' positions appended at
    zero (which no weight reads)."""

    def __init__(self, system: ActuatedSystem, cost: Cost) -> None:
        if not isinstance(cost, Cost):
            raise TypeError(f"cost must be an asap.Cost, got {type(cost).__name__}")
        n = system.base.n_states
        if cost.depends_on_control:
            def running(x, u, t):
                return cost.running_cost(x[:n], t, system.physical_input(x, u))
        else:
            def running(x, t):
                return cost.running_cost(x[:n], t)

        def terminal(x, t):
            return cost.terminal_cost(x[:n], t)

        super().__init__(running, terminal)
        object.__setattr__(self, "base", cost)
        object.__setattr__(self, "system", system)
        object.__setattr__(self, "_extra", len(system.slow_inputs))

    # the model's cost keeps its weights and what it observes (Cost.observe) on the
    # model's part of the state
    def weights(self):
        return self.base.weights()

    def with_weights(self, weights) -> ActuatedCost:
        return ActuatedCost(self.system, self.base.with_weights(weights))

    def observe(self, weights, t, x):
        return self.base.observe(weights, t, x[: self.system.base.n_states])

    def reference(self, t: jax.Array) -> jax.Array | None:
        ref = self.base.reference(t)
        if ref is None:
            return None
        return jnp.concatenate([jnp.asarray(ref), jnp.zeros(self._extra)])


def with_actuators(
    system: System, rate_limits=None, time_constants=None, *, check: bool = True
) -> ActuatedSystem:
    """``system`` with actuator dynamics in the model: each slow input's position a
    state (see [`ActuatedSystem`][asap.actuators.ActuatedSystem]).

    Parameters
    ----------
    system:
        The model (control-affine, linear in its parameters where they are estimated).
    rate_limits:
        The largest rate of each input (units per second): one number for all, one per
        input, or a mapping by input name; ``inf`` (or left out of the mapping) where the
        input is not rate-limited. Its input becomes the rate, bounded by the limit.
    time_constants:
        The time constant (s) of each input's first-order lag, given like
        ``rate_limits``; its input becomes the lag's command.
    check:
        Run [`System`][asap.system.System]'s control-affine checks on the result.

    Returns
    -------
    ActuatedSystem
        ``n + k`` states (``k`` slow inputs), the same number of inputs and parameters.

    Raises
    ------
    ValueError
        If an input is given both a rate limit and a lag, no input is slow, or an argument
        is out of range.

    Examples
    --------
    The glider's moving mass at 5 mm/s and its pump at 20 g/s::

        model = with_actuators(glider(), rate_limits={"rp1": 0.005, "m0": 0.02})
    """
    if not isinstance(system, System):
        raise TypeError(f"system must be an asap.System, got {type(system).__name__}")
    if isinstance(system, ActuatedSystem):
        raise TypeError("system already has actuators: wrap the model without them")
    rates = per_input("rate_limits", rate_limits, system, "rate", "inf for unlimited")
    lags = per_input("time_constants", time_constants, system, "time constant")
    both = np.isfinite(rates) & np.isfinite(lags)
    if np.any(both):
        raise ValueError(
            f"input '{system.input_names[int(np.argmax(both))]}' has both a rate limit and a "
            "time constant: give each input one actuator model"
        )
    kinds = tuple(
        "rate" if np.isfinite(r) else "lag" if np.isfinite(tc) else "instant"
        for r, tc in zip(rates, lags, strict=True)
    )
    slow = [j for j, k in enumerate(kinds) if k != "instant"]
    if not slow:
        raise ValueError("give at least one finite rate limit or time constant")
    n = system.n_states
    slow_idx = np.array(slow, dtype=int)
    is_rate = np.array([kinds[j] == "rate" for j in slow])
    tc = np.where(is_rate, 1.0, lags[slow_idx])
    base = system

    def dynamics(x, v, theta):
        u = v.at[slow_idx].set(x[n:])
        a_dot = jnp.where(is_rate, v[slow_idx], (v[slow_idx] - x[n:]) / tc)
        return jnp.concatenate([base.dynamics(x[:n], u, theta), a_dot])

    lower, upper = system.lower.copy(), system.upper.copy()
    lower[slow_idx] = np.where(is_rate, -rates[slow_idx], system.lower[slow_idx])
    upper[slow_idx] = np.where(is_rate, rates[slow_idx], system.upper[slow_idx])
    names = tuple(
        f"{name}_rate" if k == "rate" else f"{name}_command" if k == "lag" else name
        for name, k in zip(system.input_names, kinds, strict=True)
    )
    # where the checks sample the positions: in their bounds ([-1, 1] where unbounded)
    lo = np.where(np.isfinite(system.lower[slow_idx]), system.lower[slow_idx], -1.0)
    hi = np.where(np.isfinite(system.upper[slow_idx]), system.upper[slow_idx], 1.0)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    samples = system.default_sample_states()
    rng = np.random.default_rng(2)
    positions = mid + half * rng.uniform(-1.0, 1.0, (samples.shape[0], len(slow)))
    out = object.__new__(ActuatedSystem)
    System.__init__(
        out, dynamics, n + len(slow), system.n_inputs, system.params,
        state_names=(*system.state_names, *(system.input_names[j] for j in slow)),
        input_names=names, param_names=system.param_names, input_bounds=(lower, upper),
        name=f"{system.name}+actuators", sample_states=np.concatenate([samples, positions], 1),
        state_scale=np.concatenate([system.state_scale, half]), check=check,
    )
    set_ = object.__setattr__
    set_(out, "base", system)
    set_(out, "kinds", kinds)
    set_(out, "rates", rates)
    set_(out, "time_constants", lags)
    return out
