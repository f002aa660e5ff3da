"""The closed loop: a controller against a plant with its own (true) parameters.

The plant is integrated with RK4 on ``substeps`` steps per sampling period under a
zero-order hold of the applied control, together with the running cost, so that the
reported tracking cost is the integral of eq. (3)'s integrand along the true motion. A
[`DiscretePlant`][asap.simulation.plant.DiscretePlant] instead advances by one call of its step
function per sample ([`plant_step`][asap.simulation.plant.plant_step]).

Actuators can be made slow with ``rate_limits``: the plant then sits behind
rate-limited actuators ([`slow_actuators`][asap.simulation.closed_loop.slow_actuators]) whose
positions ramp toward the commanded ones at up to their rates, and the controller is told
what the plant received ([`with_applied_control`][asap.controller.Controller.with_applied_control]).
A controller whose model carries the actuators as states
([`asap.actuators.with_actuators`][asap.actuators.with_actuators]) commands their rates, and
flies the plant behind the same actuators
([`actuated_plant`][asap.simulation.closed_loop.actuated_plant]):
what it predicts of them is what they do.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from asap._validation import as_positive, as_vector
from asap.actuators import ActuatedSystem, apply_rate_limits, as_rate_limits, with_actuators
from asap.compilation import jit
from asap.controller import Controller
from asap.cost import Cost
from asap.simulation.plant import DiscretePlant, plant_step
from asap.simulation.result import Divergence, SimulationResult, build_result
from asap.system import System


def closed_loop_steps(
    controller: Controller,
    plant: System | DiscretePlant,
    cost: Cost,
    plant_theta,
    substeps: int,
    rate_limits: np.ndarray | None = None,
):
    """The closed loop as a resumable map ``(carry, times) -> (carry, trajectory)``.

    ``carry = (controller_state, x, diverged, actuator)``: what one sample hands to the
    next, so that a long run can be cut into chunks (e.g. for a progress bar) with the
    same result. The trajectory is ``(xs, us, dcosts, infos, bads, commands)``: the
    plant states after each sample, the controls the plant received, the running-cost
    increments, the controller's per-cycle info, the divergence flags and the
    controls the controller commanded (equal to ``us`` without ``rate_limits``).
    Jittable and vmappable over runs.
    """
    sample, tells = plant_sample(plant, cost, plant_theta, controller.ts, substeps, rate_limits)

    def run(carry, times):
        def body(carry, t):
            state, x, bad, actuator = carry
            state_new, command, info = controller.cycle(state, t, x)
            x_next, dcost, u, reached = sample(t, x, actuator, command)
            if tells:
                state_new = controller.with_applied_control(state_new, u)
            finite = (
                jnp.all(jnp.isfinite(x_next)) & jnp.all(jnp.isfinite(u)) & jnp.isfinite(dcost)
            )
            bad_new = bad | ~finite
            # freeze a diverged run rather than let NaN travel on
            x_next = jnp.where(bad_new, x, x_next)
            dcost = jnp.where(bad_new, 0.0, dcost)
            u = jnp.where(bad_new, jnp.zeros_like(u), u)
            command = jnp.where(bad_new, jnp.zeros_like(command), command)
            state_new = jax.tree_util.tree_map(
                lambda a, b: jnp.where(bad_new, a, b), state, state_new
            )
            actuator_new = jnp.where(bad_new, actuator, reached)
            return (state_new, x_next, bad_new, actuator_new), (
                x_next, u, dcost, info, bad_new, command,
            )

        return jax.lax.scan(body, carry, times)

    return run


def plant_sample(plant: System | DiscretePlant, cost: Cost, plant_theta, ts: float,
                 substeps: int, rate_limits: np.ndarray | None = None):
    """The plant's side of one sample, for both engines: ``(sample, tells)``, where
    ``sample(t, x, actuator, command) -> (x_next, cost increment, input received,
    actuator at the end)`` and ``tells`` says whether the controller must be told the
    input received (a slow actuator did not follow its command).

    A [`System`][asap.system.System] behind ``rate_limits`` flies
    [`slow_actuators`][asap.simulation.closed_loop.slow_actuators]; a discrete plant's input
    jumps toward the command by at most ``rate * ts``
    ([`apply_rate_limits`][asap.actuators.apply_rate_limits]); a plant with actuator states
    ([`ActuatedSystem`][asap.actuators.ActuatedSystem]) stops them at their bounds. Rates that
    are all infinite are instant actuators.
    """
    if rate_limits is not None and not np.any(np.isfinite(rate_limits)):
        rate_limits = None
    if rate_limits is not None and isinstance(plant, System):
        return slow_actuators(plant, cost, plant_theta, rate_limits, ts, substeps), True
    jump = None if rate_limits is None else jnp.asarray(np.asarray(rate_limits) * ts)

    def sample(t, x, actuator, command):
        if jump is not None:
            u = apply_rate_limits(actuator, command, jump)
        elif isinstance(plant, ActuatedSystem):
            u = plant.saturate_at(x, command, ts)
        else:
            u = command
        x_next, dcost = plant_step(plant, cost, plant_theta, t, x, u, ts, substeps)
        return x_next, dcost, u, u

    return sample, jump is not None


def slow_actuators(plant: System, cost: Cost, plant_theta, rates: np.ndarray, ts: float,
                   substeps: int):
    """One sample of ``plant`` behind rate-limited actuators that follow a command of
    positions: ``(t, x, actuator, command) -> (x_next, cost increment, mean input,
    actuator at the end)``.

    The actuators are [`with_actuators`][asap.actuators.with_actuators]' (a held rate
    ramps each position, stopped at the input bounds), the model a controller with
    actuator states predicts with, so that a controller that commands positions and one
    that commands rates fly the same plant. A position moves toward its command at up to
    its rate and arrives within the sample if it can (the end point is
    [`apply_rate_limits`][asap.actuators.apply_rate_limits]'); the input reported, and
    told to the controller, is its mean over the sample, what a zero-order-hold regression
    sees."""
    actuated = with_actuators(plant, rate_limits=rates, check=False)
    lifted = actuated.lift_cost(cost)
    slow = np.array(actuated.slow_inputs, dtype=int)
    n = plant.n_states

    def sample(t, x, actuator, command):
        xa = jnp.concatenate([x, actuator[slow]])
        v = actuated.follow(xa, command, ts)
        xa_next, dcost = plant_step(actuated, lifted, plant_theta, t, xa, v, ts, substeps)
        mean = actuated.mean_input(xa, v, ts)
        reached = v.at[slow].set(xa_next[n:])
        return xa_next[:n], dcost, mean, reached

    return sample


def actuated_plant(plant, controller: Controller, x0s, rate_limits):
    """The plant a controller with actuator states flies, and its initial states.

    A controller whose model is an [`ActuatedSystem`][asap.actuators.ActuatedSystem]
    around a model of ``plant``'s size flies ``plant`` behind the same actuators
    ([`around`][asap.actuators.ActuatedSystem.around]), from ``x0s`` with the actuators'
    positions appended where not given; ``rate_limits`` must then be ``None`` or the
    model's own. Anything else passes unchanged. Returns ``(plant, x0s, rate_limits)``.
    """
    model = controller.system
    if not (isinstance(model, ActuatedSystem) and isinstance(plant, System)
            and not isinstance(plant, ActuatedSystem)
            and plant.n_states == model.base.n_states):
        return plant, x0s, rate_limits
    if rate_limits is not None:
        rates = as_rate_limits(rate_limits, plant)
        if not np.allclose(rates, model.rates, rtol=1e-12, atol=0.0):
            raise ValueError(
                f"rate_limits {rates.tolist()} differ from those of the controller's model "
                f"{model.rates.tolist()}: the plant flies behind the model's actuators (give "
                "rate_limits=None, or build the model with these)"
            )
    return model.around(plant), model.full_state(x0s), None


def initial_carry(controller: Controller, state0, x0):
    """The carry of [`closed_loop_steps`][asap.simulation.closed_loop.closed_loop_steps] at the
    start of a run (the actuator at the controller's initial control)."""
    return (state0, x0, jnp.asarray(False), jnp.asarray(controller.last_control(state0)))


def closed_loop(
    controller: Controller,
    plant: System | DiscretePlant,
    cost: Cost,
    plant_theta,
    substeps: int,
    rate_limits: np.ndarray | None = None,
):
    """The pure closed-loop map ``run(state0, x0, times) -> (xs, us, dcosts, infos, bads)``.

    Jittable and vmappable over runs; see
    [`closed_loop_steps`][asap.simulation.closed_loop.closed_loop_steps].
    """
    steps = closed_loop_steps(controller, plant, cost, plant_theta, substeps, rate_limits)

    def run(state0, x0, times):
        _, (xs, us, dcosts, infos, bads, _) = steps(initial_carry(controller, state0, x0), times)
        return xs, us, dcosts, infos, bads

    return run


def looks_like_an_environment(plant) -> bool:
    """Whether ``plant`` has the interface of a Gymnasium environment."""
    return all(hasattr(plant, a) for a in ("reset", "step", "action_space", "observation_space"))


def check_loop(plant: System | DiscretePlant, controller: Controller) -> None:
    """Refuse a plant and a controller that do not fit together, before any work."""
    if not isinstance(plant, System | DiscretePlant):
        if looks_like_an_environment(plant):
            raise TypeError(
                "plant is a Gymnasium environment, which sets its own initial state, time "
                "and episode length: run it with asap.gym.run_episodes(env, controller, "
                "obs_to_state=...) (the gym extra: pip install 'asap[gym]')"
            )
        raise TypeError(
            "plant must be an asap.System or an asap.simulation.DiscretePlant, got "
            f"{type(plant).__name__}"
        )
    if plant.n_states != controller.system.n_states or plant.n_inputs != controller.system.n_inputs:
        raise ValueError(
            f"plant has {plant.n_states} states and {plant.n_inputs} inputs but the "
            f"controller's model has {controller.system.n_states} and "
            f"{controller.system.n_inputs}"
        )
    if isinstance(plant, DiscretePlant) and abs(plant.ts - controller.ts) > 1e-9 * plant.ts:
        raise ValueError(
            f"the discrete plant's ts ({plant.ts:g} s) must equal the controller's ts "
            f"({controller.ts:g} s): the plant advances one step per controller cycle"
        )


def cycles_in(t_final: float, ts: float) -> int:
    """The number of whole samples in ``t_final`` (at least one)."""
    K = int(math.floor(t_final / ts + 1e-9))
    if K < 1:
        raise ValueError(f"t_final ({t_final}) must be at least one sample ts ({ts})")
    return K


def machine_memory() -> int | None:
    """This machine's physical memory in bytes, if the OS says."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def check_run(
    plant: System | DiscretePlant, controller: Controller, cost: Cost, x0, t_final: float,
    runs: int = 1, divergence: Divergence | None = None,
) -> int:
    """Refuse, before any work, a run that cannot give a result: a cost or reference
    that is not finite where the run starts, a divergence bound that does not fit the
    plant, or a record too large for this machine's memory. Returns the cycles."""
    K = cycles_in(t_final, controller.ts)
    t0 = jnp.asarray(0.0)
    ref = cost.reference(t0)
    if ref is not None and not bool(jnp.all(jnp.isfinite(ref))):
        raise ValueError(f"the cost's reference is not finite at t = 0: {np.asarray(ref)}")
    starts = np.atleast_2d(np.asarray(x0))
    # a cost that reads the control is taken at zero control here
    values = np.asarray(jax.vmap(cost.running_cost, in_axes=(0, None, None))(
        jnp.asarray(starts), t0, jnp.zeros(plant.n_inputs)
    ))
    if not np.all(np.isfinite(values)):
        k = int(np.argmin(np.isfinite(values)))
        raise ValueError(
            f"the running cost is not finite at the initial state {starts[k]}: {values[k]}"
        )
    if divergence is not None:
        divergence.check(plant.n_states)
    # what a cycle records, generously: states, inputs, the per-cycle info (a few
    # scalars, the inputs again, the parameters and a value per regression row)
    model = controller.system
    per_cycle = 3 * plant.n_states + 4 * plant.n_inputs + 2 * model.n_params + 32
    needed = 8 * K * runs * per_cycle
    memory = machine_memory()
    if memory is not None and needed > memory // 2:
        raise ValueError(
            f"t_final ({t_final:g} s) is {K} samples of {controller.ts:g} s; the record of "
            f"{runs} run(s) would take {needed / 1e9:.3g} GB, more than half of this "
            f"machine's {memory / 1e9:.3g} GB: shorten t_final or run it in pieces"
        )
    return K


def simulate(
    plant: System | DiscretePlant,
    controller: Controller,
    x0,
    t_final: float,
    ts: float | None = None,
    *,
    substeps: int = 10,
    cost: Cost | None = None,
    theta=None,
    engine: Literal["loop", "scan"] = "loop",
    progress: bool = False,
    meta: Mapping[str, Any] | None = None,
    rate_limits=None,
    divergence: Divergence | None = None,
) -> SimulationResult:
    """Run ``controller`` in closed loop on ``plant`` from ``x0`` for ``t_final`` seconds.

    Parameters
    ----------
    plant:
        The true system (its ``params`` are the true parameters): a
        [`System`][asap.system.System], integrated with RK4, or a
        [`DiscretePlant`][asap.simulation.plant.DiscretePlant], a step function of its own
        sampling period (which must be the controller's). A Gymnasium environment is run
        by [`asap.gym.run_episodes`][asap.gym.loop.run_episodes] instead, which returns
        the same results: an environment sets its own initial state, time and episode
        length, which ``x0`` and ``t_final`` would contradict.
    controller:
        A [`SAC`][asap.controller.SAC], an [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC], or any
        [`Controller`][asap.controller.Controller].
    x0, t_final:
        Initial state and duration (s).
    theta:
        The controller's initial model parameters (default its system's).
    rate_limits:
        ``None`` (default): the plant receives the commanded control. Otherwise the
        largest rate of each input (units per second; a sequence in input order, or a
        mapping by input name, ``inf`` for unlimited): a slow actuator whose position
        ramps toward the command at up to its rate (arriving within the sample if it
        can, stopped at the input bounds), starting from the controller's initial
        control. ``control`` is then the actuator's mean over each sample, what the
        plant received, and ``info["commanded_control"]`` what was asked for; the
        controller is told that mean. A controller whose model has actuator states
        ([`asap.actuators.with_actuators`][asap.actuators.with_actuators]) needs none:
        the plant flies behind the model's actuators, from ``x0`` with their positions
        appended (at zero, clipped to the bounds) unless given, and the result holds
        the model's states and inputs (the positions, and their rates).
    progress:
        Show a progress bar (loop engine).
    divergence:
        Bounds past which the run counts as diverged
        ([`Divergence`][asap.simulation.result.Divergence]: a state
        norm, a box, a tracking error); a non-finite state or control always counts,
        and stops the run.

    Other Parameters
    ----------------
    ts:
        Sampling period; defaults to (and must equal) ``controller.ts``.
    substeps:
        RK4 steps per sample for the plant (for a discrete plant, for the running cost
        along the chord between samples).
    cost:
        Cost whose running part is integrated along the run (default the controller's).
    engine:
        ``"loop"`` calls the compiled cycle once per sample from Python and times each
        call (what a real-time loop sees); ``"scan"`` compiles the whole run into one
        program (fast; ``cycle_time`` is then the run's wall time divided by the cycles).
    meta:
        Extra entries for the result's ``meta``.
    """
    plant, x0, rate_limits = actuated_plant(plant, controller, x0, rate_limits)
    check_loop(plant, controller)
    x0 = jnp.asarray(as_vector("x0", x0, plant.n_states))
    t_final = as_positive("t_final", t_final)
    if ts is not None and abs(as_positive("ts", ts) - controller.ts) > 1e-12 * controller.ts:
        raise ValueError(f"ts ({ts}) must equal the controller's ts ({controller.ts})")
    ts = controller.ts
    if not isinstance(substeps, int | np.integer) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    if engine not in ("loop", "scan"):
        raise ValueError(f"engine must be 'loop' or 'scan', got {engine!r}")
    rates = as_rate_limits(rate_limits, plant)
    cost = controller.cost if cost is None else cost
    state0 = controller.init_state(theta)
    K = check_run(plant, controller, cost, x0, t_final, divergence=divergence)
    times = jnp.arange(K) * ts
    plant_theta = jnp.asarray(plant.params)

    if engine == "scan":
        steps = closed_loop_steps(controller, plant, cost, plant_theta, substeps, rates)
        carry0 = initial_carry(controller, state0, x0)
        # compiled ahead of time, so that the timing excludes compilation without
        # running the whole closed loop twice
        run = jit(steps).lower(carry0, times).compile()
        start = time.perf_counter()
        _, (xs, us, dcosts, infos, bads, commands) = jax.block_until_ready(run(carry0, times))
        per_cycle = (time.perf_counter() - start) / K
        cycle_times = np.full(K, per_cycle)
        timing = "amortised"
    else:
        xs, us, dcosts, infos, bads, cycle_times, commands = run_loop(
            controller, plant, cost, plant_theta, substeps, state0, x0, times, progress, rates
        )
        timing = "per-cycle"

    return build_result(
        plant, cost, ts, x0, xs, us, dcosts, infos, bads, cycle_times,
        substeps=substeps, engine=engine, timing=timing, meta=meta,
        commands=None if rates is None else commands, rate_limits=rates, divergence=divergence,
    )


def run_loop(
    controller, plant, cost, plant_theta, substeps, state0, x0, times, progress, rates=None
):
    """The per-sample Python loop of the ``"loop"`` engine, with timed controller calls.

    Returns ``(xs, us, dcosts, infos, bads, cycle_times, commands)`` as
    [`closed_loop_steps`][asap.simulation.closed_loop.closed_loop_steps] does, plus the wall time of
    every cycle.
    """
    cycle = jit(controller.cycle)
    sample, tells = plant_sample(plant, cost, plant_theta, controller.ts, substeps, rates)
    sample = jit(sample)
    tell = jit(controller.with_applied_control)
    state, x = state0, x0
    actuator = jnp.asarray(controller.last_control(state0))
    jax.block_until_ready(cycle(state, times[0], x))  # compile outside the timing
    xs, us, dcosts, infos, bads, cycle_times, commands = [], [], [], [], [], [], []
    iterator = range(times.shape[0])
    if progress:
        iterator = tqdm(iterator, desc="simulate", unit="cycle", leave=False)
    bad = False
    for k in iterator:
        t = times[k]
        if bad:
            xs.append(x)
            us.append(jnp.zeros(plant.n_inputs))
            commands.append(jnp.zeros(plant.n_inputs))
            dcosts.append(jnp.zeros(()))
            infos.append(infos[-1])
            bads.append(True)
            cycle_times.append(0.0)
            continue
        start = time.perf_counter()
        state_new, command, info = jax.block_until_ready(cycle(state, t, x))
        cycle_times.append(time.perf_counter() - start)
        x_next, dcost, u, reached = sample(t, x, actuator, command)
        if tells:
            state_new = tell(state_new, u)
        finite = bool(jnp.all(jnp.isfinite(x_next))) and bool(jnp.all(jnp.isfinite(u)))
        if not (finite and bool(jnp.isfinite(dcost))):
            bad = True
            x_next, u, dcost = x, jnp.zeros_like(u), jnp.zeros(())
            command = jnp.zeros_like(command)
        else:
            state = state_new
            actuator = reached
        xs.append(x_next)
        us.append(u)
        commands.append(command)
        dcosts.append(dcost)
        infos.append(info)
        bads.append(bad)
        x = x_next
    infos_stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *infos)
    return (
        jnp.stack(xs),
        jnp.stack(us),
        jnp.stack(dcosts),
        infos_stacked,
        np.asarray(bads),
        np.asarray(cycle_times),
        jnp.stack(commands),
    )
