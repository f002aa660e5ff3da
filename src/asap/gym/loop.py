"""A controller against a Gymnasium environment, episode by episode.

[`run_episodes`][asap.gym.loop.run_episodes] resets the environment with a seed, turns each
observation into the controller's state, runs one compiled controller cycle per environment
step (timed), hands the control to the environment, and collects the rewards; each episode
becomes a [`SimulationResult`][asap.simulation.result.SimulationResult] like those of
[`asap.simulate`][asap.simulation.closed_loop.simulate]. The loop is in Python by nature: the
environment steps in Python.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from asap._validation import as_positive, as_vector
from asap.compilation import jit
from asap.controller import Controller
from asap.cost import Cost
from asap.simulation import SimulationResult, build_result, chord_cost

ObsToState = Callable[[Any], Any]
ActionMap = Callable[[np.ndarray], Any]


class EnvironmentPlant:
    """What a result records of an environment as its plant: names, and no parameters.

    Parameters
    ----------
    name:
        The environment's id (or its class name).
    state_names, input_names:
        The controller's model's: the states ``obs_to_state`` produces and the inputs it
        commands.
    """

    def __init__(self, name: str, state_names: tuple[str, ...], input_names: tuple[str, ...]):
        self.name = name
        self.state_names = tuple(state_names)
        self.input_names = tuple(input_names)
        self.n_states = len(self.state_names)
        self.n_inputs = len(self.input_names)
        self.param_names: tuple[str, ...] = ()
        self.params = np.zeros(0)


def environment_name(env: gymnasium.Env) -> str:
    """The environment's registered id, or its class name if it was not made by id."""
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return str(spec.id)
    return type(env.unwrapped).__name__


def environment_step(env: gymnasium.Env, ts: float | None = None) -> tuple[float, str]:
    """The environment's step (s) and where it was read: ``ts`` if given, else
    ``env.unwrapped.dt``, else ``1 / env.metadata["render_fps"]``.

    Raises
    ------
    ValueError
        If none is available, or ``ts`` contradicts ``env.unwrapped.dt``.
    """
    dt = getattr(env.unwrapped, "dt", None)
    if dt is not None:
        dt = as_positive("env.unwrapped.dt", dt)
    if ts is not None:
        ts = as_positive("ts", ts)
        if dt is not None and not math.isclose(ts, dt, rel_tol=1e-9):
            raise ValueError(
                f"ts ({ts:g} s) contradicts the environment's step, env.unwrapped.dt = "
                f"{dt:g} s"
            )
        return ts, "ts"
    if dt is not None:
        return dt, "env.unwrapped.dt"
    fps = (getattr(env, "metadata", None) or {}).get("render_fps")
    if fps:
        return 1.0 / as_positive('env.metadata["render_fps"]', fps), "1/render_fps"
    raise ValueError(
        "the environment says nothing of its step (no env.unwrapped.dt, no "
        'metadata["render_fps"]): give it as ts=...'
    )


def check_action_bounds(env: gymnasium.Env, controller: Controller) -> None:
    """Refuse a model whose input box reaches outside the environment's action box: the
    environment would clip what the controller commands, and the controller, planning
    with its own box, would not know."""
    space = env.action_space
    if not isinstance(space, gymnasium.spaces.Box):
        raise TypeError(
            f"the environment's action space is a {type(space).__name__}, not a Box: give "
            "action_map=..., which turns the controller's input into an action"
        )
    model = controller.system
    if int(np.prod(space.shape)) != model.n_inputs:
        raise ValueError(
            f"the environment's actions have shape {space.shape} but the controller's model "
            f"has {model.n_inputs} inputs: give action_map=..."
        )
    low, high = (np.asarray(b, dtype=np.float64).reshape(-1) for b in (space.low, space.high))
    # the action box is often float32: its ends round a double's by about 1e-7
    slack = 1e-6 * np.maximum(1.0, np.abs(np.where(np.isfinite(high), high, 0.0)))
    if np.any(model.lower < low - slack) or np.any(model.upper > high + slack):
        raise ValueError(
            f"the controller's input bounds {model.lower.tolist()} .. {model.upper.tolist()} "
            f"reach outside the environment's action box {low.tolist()} .. {high.tolist()}: "
            "give the model input_bounds within the box (the environment clips its actions), "
            "or an action_map that maps one box onto the other"
        )


def default_action(space: gymnasium.spaces.Box) -> ActionMap:
    """The control as an action of ``space``: its shape and dtype."""

    def action(u: np.ndarray) -> np.ndarray:
        return np.asarray(u, dtype=space.dtype).reshape(space.shape)

    return action


def run_episodes(
    env: gymnasium.Env,
    controller: Controller,
    episodes: int = 1,
    *,
    seed: int | None = 0,
    obs_to_state: ObsToState | None = None,
    action_map: ActionMap | None = None,
    ts: float | None = None,
    theta: Sequence[float] | np.ndarray | None = None,
    max_steps: int | None = None,
    cost: Cost | None = None,
    substeps: int = 10,
    progress: bool = False,
    meta: Mapping[str, Any] | None = None,
) -> list[SimulationResult]:
    """Run ``controller`` on a Gymnasium environment for ``episodes`` episodes.

    Each episode resets the environment (episode ``i`` with seed ``seed + i``) and the
    controller (``controller.init_state(theta)``: an adaptive controller starts again from
    ``theta``), then, once per environment step at ``t = k ts``: the observation becomes
    the state ``x = obs_to_state(obs)``, one controller cycle gives the control ``u``
    (timed), and the environment steps with ``action_map(u)``; until it terminates or
    truncates, or ``max_steps``.

    Parameters
    ----------
    env:
        A Gymnasium environment (made with ``gymnasium.make`` or constructed).
    controller:
        A [`SAC`][asap.controller.SAC], an [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] or any
        [`Controller`][asap.controller.Controller]. Its ``ts`` must equal the environment's
        step.
    episodes:
        How many episodes.
    seed:
        The first episode's reset seed; episode ``i`` uses ``seed + i``. ``None`` resets
        without seeds.
    obs_to_state:
        ``obs -> x``: the controller's state from an observation (default: the
        observation itself). It may return NumPy or JAX values.
    action_map:
        ``u -> action``: the environment's action from the controller's input (default:
        ``u`` in the action space's shape and dtype; the model's input bounds must then
        lie within the action box).
    ts:
        The environment's step (s), for an environment that does not give
        ``env.unwrapped.dt`` or ``metadata["render_fps"]``.
    theta:
        The controller's initial model parameters (default its system's).
    max_steps:
        At most this many steps per episode (default: until the environment ends it).
    cost:
        Cost recorded along each episode (default the controller's): ``running_cost``
        and ``cost_to_date`` of the results, along the chords between the observed
        states ([`chord_cost`][asap.simulation.plant.chord_cost], ``substeps`` steps).
    progress:
        A progress bar over the episodes (off by default, as for
        [`asap.simulate`][asap.simulation.closed_loop.simulate]).
    meta:
        Extra entries for every result's ``meta``.

    Returns
    -------
    list of SimulationResult
        One per episode, as [`asap.simulate`][asap.simulation.closed_loop.simulate] returns
        one: ``state`` the observed states, ``control`` the controls handed to the
        environment, ``cycle_time`` the controller's wall time per step, ``info`` the
        controller's per-cycle record with ``reward`` (the environment's, per step) and
        ``env_step_time`` (its wall time per step, s); ``meta`` with ``return`` (the sum of
        the rewards), ``seed``, ``episode``, ``terminated``, ``truncated``, ``steps``, the
        environment's id as ``plant`` and where ``ts`` came from (``ts_source``).

    Raises
    ------
    TypeError
        If ``env`` is not a Gymnasium environment, or its action space is not a ``Box``
        and no ``action_map`` is given.
    ValueError
        If the controller's ``ts`` differs from the environment's step; if
        ``obs_to_state`` does not give a finite state of the model's size; if the model's
        input bounds reach outside the action box (without ``action_map``); or if an
        argument is out of range. All are checked on the first reset, before any episode
        runs.
    """
    if not isinstance(env, gymnasium.Env):
        raise TypeError(f"env must be a gymnasium.Env, got {type(env).__name__}")
    for name, value in (("episodes", episodes), ("substeps", substeps)):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if max_steps is not None and (
        not isinstance(max_steps, int | np.integer) or isinstance(max_steps, bool)
        or max_steps < 1
    ):
        raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")
    if seed is not None and (not isinstance(seed, int | np.integer) or isinstance(seed, bool)):
        raise TypeError(f"seed must be an integer or None, got {seed!r}")
    env_ts, ts_source = environment_step(env, ts)
    if not math.isclose(env_ts, controller.ts, rel_tol=1e-9):
        raise ValueError(
            f"the controller's ts ({controller.ts:g} s) must equal the environment's step "
            f"({env_ts:g} s, from {ts_source}): build the controller with ts={env_ts:g}"
        )
    if action_map is None:
        check_action_bounds(env, controller)
        action_map = default_action(env.action_space)
    elif not callable(action_map):
        raise TypeError(f"action_map must be callable u -> action, got {action_map!r}")
    if obs_to_state is None:
        obs_to_state = np.asarray
    elif not callable(obs_to_state):
        raise TypeError(f"obs_to_state must be callable obs -> x, got {obs_to_state!r}")
    if theta is not None:
        theta = as_vector("theta", theta, controller.system.n_params)
    cost = controller.cost if cost is None else cost
    n = controller.system.n_states
    ts = controller.ts
    plant = EnvironmentPlant(
        environment_name(env), controller.system.state_names, controller.system.input_names
    )
    cycle = jit(controller.cycle)
    costs = jax.jit(jax.vmap(
        lambda t, x, x_next, u: chord_cost(cost, t, x, x_next, u, ts, substeps)
    ))

    def state_of(obs) -> np.ndarray:
        try:
            x = np.asarray(obs_to_state(obs), dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"obs_to_state failed on the observation {obs!r}: {exc}") from exc
        if x.shape != (n,):
            raise ValueError(
                f"obs_to_state must give the controller's state, shape ({n},), got shape "
                f"{x.shape} from an observation of shape {np.shape(obs)}"
            )
        return x

    results = []
    iterator = range(int(episodes))
    bar = tqdm(iterator, desc="episodes", unit="episode", leave=False) if progress else None
    for episode in bar if bar is not None else iterator:
        episode_seed = None if seed is None else int(seed) + episode
        obs, _ = env.reset(seed=episode_seed)
        x = state_of(obs)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"obs_to_state gave a non-finite initial state {x}")
        state = controller.init_state(theta)
        if episode == 0:
            jax.block_until_ready(cycle(state, jnp.asarray(0.0), jnp.asarray(x)))  # compile
        record = run_episode(env, cycle, state, x, ts, state_of, action_map, max_steps)
        xs, us, infos, rewards, cycle_times, env_times, terminated, truncated, stopped = record
        K = len(us)
        increments = episode_costs(costs, ts, x, xs, us)
        episode_return = float(np.sum(rewards))
        entries = {
            "episode": episode,
            "seed": episode_seed,
            "return": episode_return,
            "terminated": terminated,
            "truncated": truncated,
            "steps": K,
            "ts_source": ts_source,
        }
        entries.update(dict(meta or {}))
        result = build_result(
            plant, cost, ts, x, xs, us, increments, infos, stopped, cycle_times,
            substeps=substeps, engine="gymnasium", timing="per-cycle", meta=entries,
        )
        result.info["reward"] = rewards
        result.info["env_step_time"] = env_times
        results.append(result)
        if bar is not None:
            bar.set_postfix(last_return=f"{episode_return:.4g}")
    return results


def episode_costs(costs: Callable, ts: float, x0: np.ndarray, xs: np.ndarray,
                  us: np.ndarray) -> np.ndarray:
    """The running cost of each step of an episode, ``(K,)``, by ``costs(times, states
    before, states after, controls)``, on arrays padded to a power of two so that
    episodes of many lengths share few compiled programs."""
    K = us.shape[0]
    padded = 1 << (K - 1).bit_length()

    def pad(a):
        return jnp.asarray(np.concatenate([a, np.repeat(a[-1:], padded - K, axis=0)]))

    before = np.concatenate([x0[None], xs[:-1]], axis=0)
    return np.asarray(costs(pad(np.arange(K) * ts), pad(before), pad(xs), pad(us)))[:K]


def run_episode(
    env: gymnasium.Env,
    cycle: Callable,
    state: Any,
    x: np.ndarray,
    ts: float,
    state_of: Callable[[Any], np.ndarray],
    action_map: ActionMap,
    max_steps: int | None,
) -> tuple:
    """One episode from the reset state ``x``: the per-step loop, with the controller's
    cycles timed alone (the environment's steps are timed apart).

    Returns ``(states, controls, infos, rewards, cycle_times, env_step_times, terminated,
    truncated, stopped)``, the arrays over the steps taken; an episode whose state or
    control stops being finite ends there, with ``stopped`` set from that step.
    """
    xs, us, infos, rewards, cycle_times, env_times, stopped = [], [], [], [], [], [], []
    terminated = truncated = False
    k = 0
    while max_steps is None or k < max_steps:
        start = time.perf_counter()
        state, u, info = jax.block_until_ready(cycle(state, jnp.asarray(k * ts), jnp.asarray(x)))
        cycle_times.append(time.perf_counter() - start)
        u = np.asarray(u)
        start = time.perf_counter()
        obs, reward, terminated, truncated, _ = env.step(action_map(u))
        env_times.append(time.perf_counter() - start)
        x_next = state_of(obs)
        bad = not (np.all(np.isfinite(x_next)) and np.all(np.isfinite(u)))
        xs.append(np.where(bad, x, x_next))
        us.append(np.where(np.isfinite(u), u, 0.0))
        infos.append(info)
        rewards.append(float(reward))
        stopped.append(bad)
        x = x_next
        k += 1
        if terminated or truncated or bad:
            break
    stacked = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(v) for v in a]), *infos)
    return (
        np.stack(xs), np.stack(us), stacked, np.asarray(rewards), np.asarray(cycle_times),
        np.asarray(env_times), bool(terminated), bool(truncated), np.asarray(stopped),
    )
