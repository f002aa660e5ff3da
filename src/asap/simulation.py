"""Closed-loop simulation: a controller against a plant with its own (true) parameters.

The plant is integrated with RK4 on ``substeps`` steps per sampling period under a
zero-order hold of the applied control, together with the running cost, so that the
reported tracking cost is the integral of eq. (3)'s integrand along the true motion.

Actuators can be made slow with ``rate_limits`` (a plant-side actuator model, see
:func:`apply_rate_limits`): the control the plant receives then moves toward the
commanded one by at most ``rate * ts`` per sample, and the controller is told where
the actuator really is (see :func:`tell_applied_control`).
"""

from __future__ import annotations

import csv
import json
import math
import os
import threading
import time
import warnings
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from asap._io import write_atomic
from asap._validation import as_positive, as_vector
from asap.adjoint import step_map
from asap.compilation import jit
from asap.cost import Cost
from asap.system import System


class Controller(Protocol):
    """What :func:`simulate` needs of a controller (SAC and AdaptiveSAC have it)."""

    system: System
    cost: Cost
    ts: float

    def init_state(self, theta=None) -> Any: ...

    def cycle(self, state, t, x) -> tuple[Any, jax.Array, Any]: ...


def plant_step(plant: System, cost: Cost, theta, t, x, u, ts: float, substeps: int):
    """Advance the plant over one sample with ``u`` held; returns (x_next, cost increment).

    The same RK4 step with running cost as the controller's prediction
    (:func:`asap.adjoint.step_map`), on ``substeps`` finer steps.
    """
    dt = ts / substeps
    step = step_map(plant, cost, theta, dt)

    def body(carry, k):
        xx, j = carry
        x_next, dj = step(xx, t + k * dt, u)
        return (x_next, j + dj), None

    (x_next, j), _ = jax.lax.scan(body, (x, jnp.zeros((), x.dtype)), jnp.arange(substeps))
    return x_next, j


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
        rates = np.broadcast_to(
            np.asarray(rate_limits, dtype=np.float64), (system.n_inputs,)
        ).copy()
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


def tell_applied_control(controller, state, u: jax.Array):
    """Tell the controller which control the plant really received over the sample.

    Uses ``controller.with_applied_control(state, u)`` where it exists; otherwise it
    replaces the ``last_control`` field of a SAC state, or of the ``controller`` part of
    an adaptive state. That field is the record of the input held over the last sample
    that :class:`~asap.AdaptiveSAC`'s estimator regresses on: with a slow actuator the
    commanded control never reached the plant, and an estimator fed with it would fit
    the parameters to an input that did not act. SAC's planned control (and the
    ``nominal="last"`` fill) keeps the commands, and its prediction still assumes an
    actuator that follows them.
    """
    if hasattr(controller, "with_applied_control"):
        return controller.with_applied_control(state, u)
    fields = getattr(state, "_fields", ())
    if "last_control" in fields:
        return state._replace(last_control=u)
    inner = getattr(state, "controller", None)
    if "controller" in fields and "last_control" in getattr(inner, "_fields", ()):
        return state._replace(controller=inner._replace(last_control=u))
    return state


def initial_actuator(controller, state, n_inputs: int) -> jax.Array:
    """Where the actuator starts: the controller's initial control if it has one."""
    fields = getattr(state, "_fields", ())
    if "last_control" in fields:
        return jnp.asarray(state.last_control)
    inner = getattr(state, "controller", None)
    if "last_control" in getattr(inner, "_fields", ()):
        return jnp.asarray(inner.last_control)
    return jnp.zeros(n_inputs)


@dataclass
class SimulationResult:
    """A closed-loop run, time-major: row ``k`` is time ``time[k]``.

    ``control[k]`` is held over ``[time[k], time[k + 1]]``; ``cost_to_date[k]`` is the
    integral of the running cost up to ``time[k]``; ``cycle_time[k]`` is the wall time
    of the controller cycle at ``time[k]`` in seconds. ``info`` holds per-cycle
    diagnostics (``(K, ...)`` arrays) and ``meta`` JSON-serialisable settings.
    """

    time: np.ndarray
    state: np.ndarray
    control: np.ndarray
    reference: np.ndarray
    running_cost: np.ndarray
    cost_to_date: np.ndarray
    cycle_time: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    info: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def total_cost(self) -> float:
        """The integral of the running cost over the run (eq. (3) without terminal)."""
        return float(self.cost_to_date[-1])

    @property
    def diverged(self) -> bool:
        return bool(self.meta.get("diverged", False))

    def save(self, path: str | os.PathLike) -> Path:
        """Save to a ``.npz`` file, written under a temporary name then renamed."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        arrays = {
            "time": self.time,
            "state": self.state,
            "control": self.control,
            "reference": self.reference,
            "running_cost": self.running_cost,
            "cost_to_date": self.cost_to_date,
            "cycle_time": self.cycle_time,
        }
        arrays.update({f"info__{k}": np.asarray(v) for k, v in self.info.items()})
        header = {
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
            "meta": self.meta,
        }
        arrays["header"] = np.asarray(json.dumps(header))
        return write_atomic(path, lambda tmp: np.savez_compressed(tmp, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike) -> SimulationResult:
        """Load a result written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            info = {k[6:]: data[k] for k in data.files if k.startswith("info__")}
            return cls(
                time=data["time"],
                state=data["state"],
                control=data["control"],
                reference=data["reference"],
                running_cost=data["running_cost"],
                cost_to_date=data["cost_to_date"],
                cycle_time=data["cycle_time"],
                state_names=tuple(header["state_names"]),
                input_names=tuple(header["input_names"]),
                info=info,
                meta=header["meta"],
            )

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Export time, states, references, controls and costs as CSV (atomically).

        The last row has no control (nothing is applied after the final time).
        """
        names = (
            ["time"]
            + list(self.state_names)
            + [f"{n}_ref" for n in self.state_names]
            + list(self.input_names)
            + ["running_cost", "cost_to_date"]
        )
        K = self.control.shape[0]

        def write(tmp: Path) -> None:
            with open(tmp, "w", newline="") as fh:
                writer = csv.writer(fh)
                writer.writerow(names)
                for k in range(self.time.shape[0]):
                    controls = (
                        [repr(float(v)) for v in self.control[k]]
                        if k < K
                        else [""] * len(self.input_names)
                    )
                    writer.writerow(
                        [repr(float(self.time[k]))]
                        + [repr(float(v)) for v in self.state[k]]
                        + [repr(float(v)) for v in self.reference[k]]
                        + controls
                        + [repr(float(self.running_cost[k])), repr(float(self.cost_to_date[k]))]
                    )

        return write_atomic(path, write)

    def plot(self, path: str | os.PathLike | None = None):
        """States against references and controls over time (see :mod:`asap.plotting`)."""
        from asap.plotting import plot_result

        return plot_result(self, path)


def _reference(cost: Cost, times: jax.Array, n: int) -> jax.Array:
    ref = cost.reference(times[0])
    if ref is None:
        return jnp.full((times.shape[0], n), jnp.nan)
    return jax.vmap(cost.reference)(times)


def closed_loop_steps(
    controller: Controller,
    plant: System,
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
    ts = controller.ts
    step = None if rate_limits is None else jnp.asarray(np.asarray(rate_limits) * ts)

    def run(carry, times):
        def body(carry, t):
            state, x, bad, actuator = carry
            state_new, command, info = controller.cycle(state, t, x)
            if step is None:
                u = command
            else:
                u = apply_rate_limits(actuator, command, step)
                state_new = tell_applied_control(controller, state_new, u)
            x_next, dcost = plant_step(plant, cost, plant_theta, t, x, u, ts, substeps)
            finite = jnp.all(jnp.isfinite(x_next)) & jnp.all(jnp.isfinite(u))
            bad_new = bad | ~finite
            # freeze a diverged run rather than let NaN travel on
            x_next = jnp.where(bad_new, x, x_next)
            dcost = jnp.where(bad_new, 0.0, dcost)
            u = jnp.where(bad_new, jnp.zeros_like(u), u)
            command = jnp.where(bad_new, jnp.zeros_like(command), command)
            state_new = jax.tree_util.tree_map(
                lambda a, b: jnp.where(bad_new, a, b), state, state_new
            )
            actuator_new = jnp.where(bad_new, actuator, u)
            return (state_new, x_next, bad_new, actuator_new), (
                x_next, u, dcost, info, bad_new, command,
            )

        return jax.lax.scan(body, carry, times)

    return run


def initial_carry(controller: Controller, n_inputs: int, state0, x0):
    """The carry of :func:`closed_loop_steps` at the start of a run."""
    return (state0, x0, jnp.asarray(False), initial_actuator(controller, state0, n_inputs))


def closed_loop(
    controller: Controller,
    plant: System,
    cost: Cost,
    plant_theta,
    substeps: int,
    rate_limits: np.ndarray | None = None,
):
    """The pure closed-loop map ``(controller_state, x0, t0, K) -> trajectory``.

    Returns a function ``run(state0, x0, times)`` (jittable, vmappable over runs) that
    gives ``(xs, us, dcosts, infos, bads)``; see :func:`closed_loop_steps`.
    """
    steps = closed_loop_steps(controller, plant, cost, plant_theta, substeps, rate_limits)

    def run(state0, x0, times):
        _, (xs, us, dcosts, infos, bads, _) = steps(
            initial_carry(controller, plant.n_inputs, state0, x0), times
        )
        return xs, us, dcosts, infos, bads

    return run


def simulate(
    plant: System,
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
) -> SimulationResult:
    """Run ``controller`` in closed loop on ``plant`` from ``x0`` for ``t_final`` seconds.

    Parameters
    ----------
    plant:
        The true system (its ``params`` are the true parameters).
    controller:
        A :class:`~asap.SAC`, :class:`~asap.AdaptiveSAC` or anything with
        ``init_state`` and a pure ``cycle``.
    x0, t_final:
        Initial state and duration (s).
    ts:
        Sampling period; defaults to (and must equal) ``controller.ts``.
    substeps:
        RK4 steps per sample for the plant.
    cost:
        Cost whose running part is integrated along the run (default the controller's).
    theta:
        The controller's initial model parameters (default its system's).
    engine:
        ``"loop"`` calls the compiled cycle once per sample from Python and times each
        call (what a real-time loop sees); ``"scan"`` compiles the whole run into one
        program (fast; ``cycle_time`` is then the run's wall time divided by the cycles).
    progress:
        Show a progress bar (loop engine).
    rate_limits:
        ``None`` (default): the plant receives the commanded control. Otherwise the
        largest rate of each input (units per second; a sequence in input order, or a
        mapping by input name, ``inf`` for unlimited): a slow actuator whose output
        moves toward the command by at most ``rate * ts`` per sample, starting from
        the controller's initial control. ``control`` is then what the plant
        received and ``info["commanded_control"]`` what was asked for; the controller
        is told the actuator's position (:func:`tell_applied_control`).
    """
    if not isinstance(plant, System):
        raise TypeError(f"plant must be an asap.System, got {type(plant).__name__}")
    if plant.n_states != controller.system.n_states or plant.n_inputs != controller.system.n_inputs:
        raise ValueError(
            f"plant has {plant.n_states} states and {plant.n_inputs} inputs but the "
            f"controller's model has {controller.system.n_states} and "
            f"{controller.system.n_inputs}"
        )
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
    K = int(math.floor(t_final / ts + 1e-9))
    if K < 1:
        raise ValueError(f"t_final ({t_final}) must be at least one sample ts ({ts})")
    times = jnp.arange(K) * ts
    state0 = controller.init_state(theta)
    plant_theta = jnp.asarray(plant.params)

    if engine == "scan":
        steps = closed_loop_steps(controller, plant, cost, plant_theta, substeps, rates)
        carry0 = initial_carry(controller, plant.n_inputs, state0, x0)
        # compiled ahead of time, so that the timing excludes compilation without
        # running the whole closed loop twice
        run = jit(steps).lower(carry0, times).compile()
        start = time.perf_counter()
        _, (xs, us, dcosts, infos, bads, commands) = jax.block_until_ready(run(carry0, times))
        per_cycle = (time.perf_counter() - start) / K
        cycle_times = np.full(K, per_cycle)
        timing = "amortised"
    else:
        xs, us, dcosts, infos, bads, cycle_times, commands = _loop(
            controller, plant, cost, plant_theta, substeps, state0, x0, times, progress, rates
        )
        timing = "per-cycle"

    return _result(
        plant, cost, ts, K, substeps, engine, timing, x0, xs, us, dcosts, infos, bads,
        cycle_times, meta, None if rates is None else commands, rates,
    )


def _result(
    plant, cost, ts, K, substeps, engine, timing, x0, xs, us, dcosts, infos, bads,
    cycle_times, meta, commands=None, rates=None,
) -> SimulationResult:
    """Assemble a :class:`SimulationResult` from the arrays of one run."""
    xs = np.asarray(xs)
    all_times = np.arange(K + 1) * ts
    states = np.concatenate([np.asarray(x0)[None], xs], axis=0)
    running = np.asarray(jax.vmap(cost.running_cost)(jnp.asarray(states), jnp.asarray(all_times)))
    ref = np.asarray(_reference(cost, jnp.asarray(all_times), plant.n_states))
    info = {k: np.asarray(v) for k, v in infos._asdict().items()} if hasattr(
        infos, "_asdict"
    ) else {}
    if commands is not None:
        info["commanded_control"] = np.asarray(commands)
    bads = np.asarray(bads)
    diverged = bool(bads.any())
    meta_all = {
        "plant": plant.name,
        "ts": ts,
        "t_final": K * ts,
        "substeps": int(substeps),
        "engine": engine,
        "timing": timing,
        "diverged": diverged,
        "diverged_at": float(all_times[1 + int(np.argmax(bads))]) if diverged else None,
        "plant_params": dict(zip(plant.param_names, map(float, plant.params), strict=True)),
    }
    if rates is not None:
        meta_all["rate_limits"] = {
            name: (float(r) if np.isfinite(r) else None)
            for name, r in zip(plant.input_names, rates, strict=True)
        }
    if meta:
        meta_all.update(dict(meta))
    return SimulationResult(
        time=all_times,
        state=states,
        control=np.asarray(us),
        reference=ref,
        running_cost=running,
        cost_to_date=np.concatenate([[0.0], np.cumsum(np.asarray(dcosts))]),
        cycle_time=np.asarray(cycle_times),
        state_names=plant.state_names,
        input_names=plant.input_names,
        info=info,
        meta=meta_all,
    )


ProgressCallback = Callable[[int], None]


def _compile(lowered, compiler_options: Mapping[str, Any] | None):
    """Compile, dropping (with a warning) options that this XLA does not have."""
    if not compiler_options:
        return lowered.compile()
    try:
        return lowered.compile(compiler_options=dict(compiler_options))
    except Exception as exc:  # noqa: BLE001 - XLA reports unknown options as a runtime error
        if "compile option" not in str(exc).lower():
            raise
        warnings.warn(
            f"ignoring compiler_options {dict(compiler_options)}: {exc}", stacklevel=3
        )
        return lowered.compile()


def simulate_batch(
    plant: System,
    controller: Controller,
    x0s,
    t_final: float,
    thetas,
    *,
    substeps: int = 10,
    cost: Cost | None = None,
    metas: list[Mapping[str, Any]] | None = None,
    rate_limits=None,
    progress: bool | ProgressCallback = False,
    chunks: int | None = None,
    states: Sequence[Any] | None = None,
    workers: int = 1,
    compiler_options: Mapping[str, Any] | None = None,
    programs: MutableMapping[Any, Any] | None = None,
) -> list[SimulationResult]:
    """Run a batch of closed loops that share a plant and a controller structure.

    Run ``i`` starts from ``x0s[i]`` with the controller's initial parameters
    ``thetas[i]``. The runs are batched with ``jax.vmap`` into one compiled program
    and give the same results as :func:`simulate` with ``engine="scan"`` run by run.
    ``cycle_time`` is the batch's wall time (compilation excluded) divided by cycles
    and runs.

    Parameters
    ----------
    rate_limits:
        Slow actuators, as for :func:`simulate`.
    progress:
        ``True`` shows a progress bar over the cycles; a callable is called with the
        number of run-cycles (cycles times runs) completed after each chunk, to drive a
        caller's bar.
    chunks:
        Run the closed loop in this many pieces of equal length (the last padded with
        cycles that are computed and dropped), one compiled program for all. Default:
        20 with ``progress``, else 1. The result does not depend on it beyond round-off.
    states:
        The controllers' initial states, one per run, in place of
        ``controller.init_state(thetas[i])`` (for controllers whose runs differ in more
        than their parameters); ``thetas`` then only sets the batch size and is
        recorded nowhere else.
    workers:
        Split the runs into this many equal groups simulated in parallel threads (one
        compiled program; XLA runs one program on about one CPU core, so on a machine
        with idle cores this divides the wall time). The results do not depend on it
        beyond round-off.
    compiler_options:
        XLA options for compiling the closed loop (``jax.stages.Lowered.compile``); an
        option this XLA does not know is dropped with a warning.
    programs:
        A mapping the caller keeps between calls, where the compiled closed loop is
        stored keyed by the batch's shapes: a later call with the same shapes reuses it
        and skips tracing and compiling (seconds for a large model, against
        milliseconds for a short batch). The caller guarantees that every call given
        the same mapping simulates the same plant, controller structure and settings,
        cost, substeps, rate limits and compiler options (e.g. one mapping per sweep
        configuration and SAC order).
    """
    thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
    x0s = np.atleast_2d(np.asarray(x0s, dtype=np.float64))
    B = thetas.shape[0]
    if x0s.shape[0] == 1 and B > 1:
        x0s = np.repeat(x0s, B, axis=0)
    if x0s.shape != (B, plant.n_states):
        raise ValueError(f"x0s must have shape ({B}, {plant.n_states}), got {x0s.shape}")
    if not np.all(np.isfinite(x0s)) or not np.all(np.isfinite(thetas)):
        raise ValueError("x0s and thetas must be finite")
    if metas is not None and len(metas) != B:
        raise ValueError(f"metas must hold one mapping per run ({B}), got {len(metas)}")
    t_final = as_positive("t_final", t_final)
    rates = as_rate_limits(rate_limits, plant)
    ts = controller.ts
    K = int(math.floor(t_final / ts + 1e-9))
    if K < 1:
        raise ValueError(f"t_final ({t_final}) must be at least one sample ts ({ts})")
    if not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if chunks is None:
        chunks = 20 if progress else 1
    if not isinstance(chunks, int | np.integer) or chunks < 1:
        raise ValueError(f"chunks must be a positive integer, got {chunks!r}")
    chunks = min(int(chunks), K)
    length = -(-K // chunks)  # ceil
    cost = controller.cost if cost is None else cost
    times = jnp.arange(chunks * length) * ts
    if states is None:
        states = [controller.init_state(th) for th in thetas]
    elif len(states) != B:
        raise ValueError(f"states must hold one initial state per run ({B}), got {len(states)}")
    state0 = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *states)
    steps = closed_loop_steps(controller, plant, cost, jnp.asarray(plant.params), substeps, rates)
    carry = jax.vmap(lambda s, x: initial_carry(controller, plant.n_inputs, s, x))(
        state0, jnp.asarray(x0s)
    )
    # equal groups of runs, one per worker thread (the last padded with copies of the
    # last run, whose results are dropped), all through one compiled program
    workers = min(int(workers), B)
    size = -(-B // workers)  # ceil
    pad = workers * size - B

    def group(tree, w):
        def part(a):
            a = jnp.asarray(a)
            if pad:
                a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)
            return a[w * size : (w + 1) * size]

        return jax.tree_util.tree_map(part, tree)

    compile_start = time.perf_counter()
    example = group(carry, 0)
    key = None
    run = None
    if programs is not None:
        # what the compiled program depends on beyond the caller's guarantee
        leaves, treedef = jax.tree_util.tree_flatten(example)
        key = (treedef, tuple((a.shape, str(a.dtype)) for a in leaves), int(length))
        run = programs.get(key)
    reused = run is not None
    lower_s = 0.0
    if run is None:
        lowered = jax.jit(jax.vmap(steps, in_axes=(0, None))).lower(example, times[:length])
        lower_s = time.perf_counter() - compile_start
        run = _compile(lowered, compiler_options)
        if programs is not None:
            programs[key] = run
    compile_s = time.perf_counter() - compile_start

    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=K * B, desc="simulate_batch", unit="cycle", unit_scale=True,
                   leave=False)
    lock = threading.Lock()

    def advance(w: int) -> list:
        c_w, pieces = group(carry, w), []
        runs_here = min(size, B - w * size)
        for c in range(chunks):
            c_w, piece = jax.block_until_ready(run(c_w, times[c * length : (c + 1) * length]))
            pieces.append(piece)
            done = min(length, K - c * length) * runs_here
            with lock:
                if bar is not None:
                    bar.update(done)
                elif callable(progress):
                    progress(done)
        return pieces

    start = time.perf_counter()
    if workers == 1:
        parts = [advance(0)]
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            parts = list(pool.map(advance, range(workers)))
    per_cycle = (time.perf_counter() - start) / (K * B)
    if bar is not None:
        bar.close()
    xs, us, dcosts, infos, bads, commands = jax.tree_util.tree_map(
        lambda *a: np.concatenate(
            [np.concatenate([np.asarray(a[w * chunks + c]) for c in range(chunks)], axis=1)
             for w in range(workers)],
            axis=0,
        )[:B, :K],
        *[piece for pieces in parts for piece in pieces],
    )
    batch_meta = {
        "batch_runs": B,
        "batch_workers": workers,
        "batch_trace_and_lower_s": lower_s,
        "batch_compile_s": compile_s,
        "batch_program_reused": reused,
        "batch_simulate_s": per_cycle * K * B,
    }
    results = []
    for i in range(B):
        take = lambda a, i=i: a[i]  # noqa: E731
        meta_i = dict(batch_meta, **(metas[i] if metas is not None else {}))
        results.append(
            _result(
                plant, cost, ts, K, substeps, "batch", "amortised", x0s[i], take(xs),
                take(us), take(dcosts), jax.tree_util.tree_map(take, infos), take(bads),
                np.full(K, per_cycle), meta_i, None if rates is None else take(commands), rates,
            )
        )
    return results


def _loop(
    controller, plant, cost, plant_theta, substeps, state0, x0, times, progress, rates=None
):
    """The per-sample Python loop of the "loop" engine, with timed controller calls."""
    cycle = jit(controller.cycle)
    step = jit(
        lambda t, x, u: plant_step(plant, cost, plant_theta, t, x, u, controller.ts, substeps)
    )
    limit = None if rates is None else jnp.asarray(rates * controller.ts)
    tell = jit(lambda s, u: tell_applied_control(controller, s, u))
    state, x = state0, x0
    actuator = initial_actuator(controller, state0, plant.n_inputs)
    jax.block_until_ready(cycle(state, times[0], x))  # compile outside the timing
    xs, us, dcosts, infos, bads, cycle_times, commands = [], [], [], [], [], [], []
    iterator = range(times.shape[0])
    if progress:
        from tqdm.auto import tqdm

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
        if limit is None:
            u = command
        else:
            u = apply_rate_limits(actuator, command, limit)
            state_new = tell(state_new, u)
        x_next, dcost = step(t, x, u)
        if not (bool(jnp.all(jnp.isfinite(x_next))) and bool(jnp.all(jnp.isfinite(u)))):
            bad = True
            x_next, u, dcost = x, jnp.zeros_like(u), jnp.zeros(())
            command = jnp.zeros_like(command)
        else:
            state = state_new
            actuator = u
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
