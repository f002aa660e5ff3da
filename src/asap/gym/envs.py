"""Gymnasium environments of the library's robots, and of any asap model.

[`ModelEnv`][asap.gym.envs.ModelEnv] makes an environment of a [`System`][asap.system.System]
and a [`Cost`][asap.cost.Cost]: the observation is the state (and the time, where the cost's
reference moves), the action the model's inputs within its bounds, the reward minus the
running cost accrued over the step, and the plant is integrated with RK4 as
[`asap.simulation.plant_step`][asap.simulation.plant.plant_step] integrates it in
[`asap.simulate`][asap.simulation.closed_loop.simulate]. The robots:

- [`CartPendulumEnv`][asap.gym.envs.CartPendulumEnv], ``asap/CartPendulum-v0``: 1/60 s a
  step, 600 steps (10 s); the observation is the state;
- [`GliderEnv`][asap.gym.envs.GliderEnv], ``asap/Glider-v0``: 0.1 s, 4000 steps (400 s); the
  state and the time;
- [`RoboticFishEnv`][asap.gym.envs.RoboticFishEnv], ``asap/RoboticFish-v0``: 0.2 s, 1800 steps
  (360 s); the state and the time.

Each uses its study's model, cost, sampling period, start and run length
([`asap.studies`][asap.studies]).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_positive, as_vector
from asap.cost import Cost
from asap.models import cart_pendulum, glider
from asap.simulation import plant_step
from asap.studies import cart_pendulum as cart_pendulum_study
from asap.studies import fish as fish_study
from asap.studies import glider as glider_study
from asap.system import System


class ModelEnv(gymnasium.Env):
    """A Gymnasium environment of an asap model and cost.

    Parameters
    ----------
    system:
        The plant (its ``params`` are the true parameters). Its input bounds must be
        finite: they are the action box.
    cost:
        The cost whose running part, accrued over a step, is minus the reward.
    ts:
        The environment's step (s): the control is held over it.
    x0:
        The nominal initial state.

    Other Parameters
    ----------------
    reset_noise:
        Half-width of the uniform noise added to ``x0`` on reset, a scalar or one value
        per state (default 0: every episode starts at ``x0``).
    max_steps:
        Steps after which an episode is truncated.
    time_in_observation:
        Append the time since the reset to the observation, for a cost whose reference
        moves (the controller then needs it, and ``obs_to_state`` drops it).
    substeps:
        RK4 steps per environment step.
    name:
        A label (the class name by default).

    Notes
    -----
    ``reset(seed=..., options={"x0": x})`` starts an episode from ``x`` exactly.
    ``terminated`` is set when the state stops being finite, ``truncated`` after
    ``max_steps``. ``info`` holds the time ``t`` at the new observation.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        system: System,
        cost: Cost,
        ts: float,
        x0: Sequence[float] | np.ndarray,
        *,
        reset_noise: float | Sequence[float] = 0.0,
        max_steps: int = 1000,
        time_in_observation: bool = False,
        substeps: int = 10,
        name: str | None = None,
    ) -> None:
        if not isinstance(system, System):
            raise TypeError(f"system must be an asap.System, got {type(system).__name__}")
        if not isinstance(cost, Cost):
            raise TypeError(f"cost must be an asap.Cost, got {type(cost).__name__}")
        if not (np.all(np.isfinite(system.lower)) and np.all(np.isfinite(system.upper))):
            raise ValueError(
                f"the system '{system.name}' needs finite input_bounds: they are the action box"
            )
        for arg, value in (("max_steps", max_steps), ("substeps", substeps)):
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{arg} must be a positive integer, got {value!r}")
        n = system.n_states
        self.system = system
        self.cost = cost
        self.ts = as_positive("ts", ts)
        self.x0 = as_vector("x0", x0, n)
        noise = np.broadcast_to(np.asarray(reset_noise, dtype=np.float64), (n,)).copy()
        if not np.all(np.isfinite(noise)) or np.any(noise < 0):
            raise ValueError(f"reset_noise must be finite and non-negative, got {reset_noise!r}")
        self.reset_noise = noise
        self.max_steps = int(max_steps)
        self.time_in_observation = bool(time_in_observation)
        self.substeps = int(substeps)
        self.name = type(self).__name__ if name is None else str(name)
        size = n + int(self.time_in_observation)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float64)
        self.action_space = gymnasium.spaces.Box(
            system.lower.astype(np.float64), system.upper.astype(np.float64),
            (system.n_inputs,), np.float64,
        )
        theta = np.asarray(system.params)
        self._advance = jax.jit(
            lambda t, x, u: plant_step(system, cost, jnp.asarray(theta), t, x, u, self.ts,
                                       self.substeps)
        )
        self._x = self.x0.copy()
        self._steps = 0

    @property
    def dt(self) -> float:
        """The environment's step (s), where [`run_episodes`][asap.gym.loop.run_episodes]
        reads it."""
        return self.ts

    @property
    def state(self) -> np.ndarray:
        """The plant's state now."""
        return self._x.copy()

    @property
    def time(self) -> float:
        """The time since the reset (s)."""
        return self._steps * self.ts

    def obs_to_state(self, obs) -> np.ndarray:
        """The state in an observation (without the time, where it holds one)."""
        obs = np.asarray(obs, dtype=np.float64)
        return obs[: self.system.n_states]

    def observation(self) -> np.ndarray:
        """The observation now: the state, and the time where it is observed."""
        if self.time_in_observation:
            return np.concatenate([self._x, [self.time]])
        return self._x.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: at ``x0`` plus the reset noise, or at ``options["x0"]``."""
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"x0"}
        if unknown:
            raise ValueError(f"reset options: unknown {sorted(unknown)}; the option is 'x0'")
        if "x0" in options:
            self._x = as_vector("options['x0']", options["x0"], self.system.n_states)
        else:
            self._x = self.x0 + self.np_random.uniform(-self.reset_noise, self.reset_noise)
        self._steps = 0
        return self.observation(), {"t": 0.0}

    def step(self, action):
        """Hold ``action`` (clipped to the box) over one step; the reward is minus the
        running cost accrued."""
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(self.system.n_inputs),
                    self.system.lower, self.system.upper)
        x_next, dcost = self._advance(jnp.asarray(self.time), jnp.asarray(self._x),
                                      jnp.asarray(u))
        self._x = np.asarray(x_next, dtype=np.float64)
        self._steps += 1
        reward = -float(dcost)
        terminated = not (np.all(np.isfinite(self._x)) and np.isfinite(reward))
        if not np.isfinite(reward):
            reward = 0.0
        truncated = self._steps >= self.max_steps
        return self.observation(), reward, terminated, truncated, {"t": self.time}


class CartPendulumEnv(ModelEnv):
    """The cart-pendulum swing-up: [`asap.models.cart_pendulum`][asap.models.cart_pendulum]
    from hanging, the study's cost (``asap.studies.cart_pendulum.swing_up_cost()``), 60 steps
    a second for 10 s.

    Observation: angle from upright (rad), its rate, the cart's position (m) and velocity;
    action: the cart's acceleration, within ±10 m/s².

    Parameters
    ----------
    reset_noise:
        Half-width of the uniform noise on the hanging start, per state.
    max_steps:
        Episode length in steps.
    """

    def __init__(
        self, *, reset_noise: float | Sequence[float] = (0.05, 0.05, 0.05, 0.05),
        max_steps: int = 600,
    ) -> None:
        super().__init__(
            cart_pendulum(), cart_pendulum_study.swing_up_cost(), cart_pendulum_study.TS,
            cart_pendulum_study.START, reset_noise=reset_noise, max_steps=max_steps,
        )


class GliderEnv(ModelEnv):
    """The gliding robotic fish tracking its dive: [`asap.models.glider`][asap.models.glider],
    the study's reference and cost ([`glider_cost`][asap.studies.glider.glider_cost]), 10
    steps a second for 400 s (four dives).

    Observation: ``(x, z, theta, v1, v3, omega2, t)``, the state and the time (the
    reference moves); action: ``(rp1, m0)`` within ±0.05 m and ±0.1 kg.

    Parameters
    ----------
    reset_noise:
        Half-width of the uniform noise on the study's start, per state.
    max_steps:
        Episode length in steps.
    """

    def __init__(
        self, *, reset_noise: float | Sequence[float] = (0.02, 0.02, 0.01, 0.01, 0.01, 0.0),
        max_steps: int = 4000,
    ) -> None:
        super().__init__(
            glider(), glider_study.glider_cost(), glider_study.TS, glider_study.X0,
            reset_noise=reset_noise, max_steps=max_steps, time_in_observation=True,
        )


class RoboticFishEnv(ModelEnv):
    """The tail-actuated robotic fish swimming its circle: the study's plant
    ([`fish_plant`][asap.studies.fish.fish_plant], whose tail realises the reachable part of a
    command), reference and cost ([`fish_cost`][asap.studies.fish.fish_cost]), 5 steps a
    second for 360 s (two laps).

    Observation: ``(x, y, psi, v1, v2, omega, t)``, the state and the time; action: the
    virtual inputs ``(w1, w2)`` within their box
    ([`virtual_input_bounds`][asap.models.robotic_fish.virtual_input_bounds]).

    Parameters
    ----------
    reset_noise:
        Half-width of the uniform noise on the study's start, per state.
    max_steps:
        Episode length in steps.
    """

    def __init__(
        self, *, reset_noise: float | Sequence[float] = (0.01, 0.01, 0.02, 0.0, 0.0, 0.0),
        max_steps: int = 1800,
    ) -> None:
        super().__init__(
            fish_study.fish_plant(), fish_study.fish_cost(), fish_study.TS, fish_study.X0,
            reset_noise=reset_noise, max_steps=max_steps, time_in_observation=True,
        )
