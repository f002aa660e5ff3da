"""Closed-loop simulation: a controller against a plant with its own (true) parameters.

The plant is integrated with RK4 on ``substeps`` steps per sampling period under a
zero-order hold of the applied control, together with the running cost, so that the
reported tracking cost is the integral of eq. (3)'s integrand along the true motion.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_positive, as_vector
from asap.cost import Cost
from asap.integrators import rk4_step
from asap.system import System


class Controller(Protocol):
    """What :func:`simulate` needs of a controller (SAC and AdaptiveSAC have it)."""

    system: System
    cost: Cost
    ts: float

    def init_state(self, theta=None) -> Any: ...

    def cycle(self, state, t, x) -> tuple[Any, jax.Array, Any]: ...


def plant_step(plant: System, cost: Cost, theta, t, x, u, ts: float, substeps: int):
    """Advance the plant over one sample with ``u`` held; returns (x_next, cost increment)."""
    dt = ts / substeps

    def field(y, tt):
        xx = y[:-1]
        return jnp.concatenate([plant.f(xx, u, theta), cost.running_cost(xx, tt)[None]])

    def body(y, k):
        return rk4_step(field, y, t + k * dt, dt), None

    y0 = jnp.concatenate([x, jnp.zeros(1)])
    y, _ = jax.lax.scan(body, y0, jnp.arange(substeps))
    return y[:-1], y[-1]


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
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
        os.close(fd)
        try:
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        return path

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
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        names = (
            ["time"]
            + list(self.state_names)
            + [f"{n}_ref" for n in self.state_names]
            + list(self.input_names)
            + ["running_cost", "cost_to_date"]
        )
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".csv")
        try:
            with os.fdopen(fd, "w", newline="") as fh:
                writer = csv.writer(fh)
                writer.writerow(names)
                K = self.control.shape[0]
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
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        return path

    def plot(self, path: str | os.PathLike | None = None):
        """States against references and controls over time (see :mod:`asap.plotting`)."""
        from asap.plotting import plot_result

        return plot_result(self, path)


def _reference(cost: Cost, times: jax.Array, n: int) -> jax.Array:
    ref = cost.reference(times[0])
    if ref is None:
        return jnp.full((times.shape[0], n), jnp.nan)
    return jax.vmap(cost.reference)(times)


def closed_loop(controller: Controller, plant: System, cost: Cost, plant_theta, substeps: int):
    """The pure closed-loop map ``(controller_state, x0, t0, K) -> trajectory``.

    Returns a function ``run(state0, x0, times)`` (jittable, vmappable over runs).
    """
    ts = controller.ts

    def run(state0, x0, times):
        def body(carry, t):
            state, x, bad = carry
            state_new, u, info = controller.cycle(state, t, x)
            x_next, dcost = plant_step(plant, cost, plant_theta, t, x, u, ts, substeps)
            finite = jnp.all(jnp.isfinite(x_next)) & jnp.all(jnp.isfinite(u))
            bad_new = bad | ~finite
            # freeze a diverged run rather than let NaN travel on
            x_next = jnp.where(bad_new, x, x_next)
            dcost = jnp.where(bad_new, 0.0, dcost)
            u = jnp.where(bad_new, jnp.zeros_like(u), u)
            state_new = jax.tree_util.tree_map(
                lambda a, b: jnp.where(bad_new, a, b), state, state_new
            )
            return (state_new, x_next, bad_new), (x_next, u, dcost, info, bad_new)

        carry0 = (state0, x0, jnp.asarray(False))
        (_, _, bad), (xs, us, dcosts, infos, bads) = jax.lax.scan(body, carry0, times)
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
    cost = controller.cost if cost is None else cost
    K = int(math.floor(t_final / ts + 1e-9))
    if K < 1:
        raise ValueError(f"t_final ({t_final}) must be at least one sample ts ({ts})")
    times = jnp.arange(K) * ts
    state0 = controller.init_state(theta)
    plant_theta = jnp.asarray(plant.params)

    if engine == "scan":
        run = jax.jit(closed_loop(controller, plant, cost, plant_theta, substeps))
        jax.block_until_ready(run(state0, x0, times))  # compile outside the timing
        start = time.perf_counter()
        xs, us, dcosts, infos, bads = jax.block_until_ready(run(state0, x0, times))
        per_cycle = (time.perf_counter() - start) / K
        cycle_times = np.full(K, per_cycle)
        timing = "amortised"
    else:
        xs, us, dcosts, infos, bads, cycle_times = _loop(
            controller, plant, cost, plant_theta, substeps, state0, x0, times, progress
        )
        timing = "per-cycle"

    return _result(
        plant, cost, ts, K, substeps, engine, timing, x0, xs, us, dcosts, infos, bads,
        cycle_times, meta,
    )


def _result(
    plant, cost, ts, K, substeps, engine, timing, x0, xs, us, dcosts, infos, bads,
    cycle_times, meta,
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
) -> list[SimulationResult]:
    """Run a batch of closed loops that share a plant and a controller structure.

    Run ``i`` starts from ``x0s[i]`` with the controller's initial parameters
    ``thetas[i]``. The runs are batched with ``jax.vmap`` into one compiled program
    and give the same results as :func:`simulate` with ``engine="scan"`` run by run.
    ``cycle_time`` is the batch's wall time divided by cycles and runs.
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
    t_final = as_positive("t_final", t_final)
    ts = controller.ts
    K = int(math.floor(t_final / ts + 1e-9))
    if K < 1:
        raise ValueError(f"t_final ({t_final}) must be at least one sample ts ({ts})")
    cost = controller.cost if cost is None else cost
    times = jnp.arange(K) * ts
    states = [controller.init_state(th) for th in thetas]
    state0 = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)
    run = jax.jit(
        jax.vmap(
            closed_loop(controller, plant, cost, jnp.asarray(plant.params), substeps),
            in_axes=(0, 0, None),
        )
    )
    jax.block_until_ready(run(state0, jnp.asarray(x0s), times))
    start = time.perf_counter()
    xs, us, dcosts, infos, bads = jax.block_until_ready(run(state0, jnp.asarray(x0s), times))
    per_cycle = (time.perf_counter() - start) / (K * B)
    results = []
    for i in range(B):
        take = lambda a, i=i: a[i]  # noqa: E731
        results.append(
            _result(
                plant, cost, ts, K, substeps, "batch", "amortised", x0s[i], take(xs),
                take(us), take(dcosts), jax.tree_util.tree_map(take, infos), take(bads),
                np.full(K, per_cycle), None if metas is None else metas[i],
            )
        )
    return results


def _loop(controller, plant, cost, plant_theta, substeps, state0, x0, times, progress):
    """The per-sample Python loop of the "loop" engine, with timed controller calls."""
    cycle = jax.jit(controller.cycle)
    step = jax.jit(
        lambda t, x, u: plant_step(plant, cost, plant_theta, t, x, u, controller.ts, substeps)
    )
    state, x = state0, x0
    jax.block_until_ready(cycle(state, times[0], x))  # compile outside the timing
    xs, us, dcosts, infos, bads, cycle_times = [], [], [], [], [], []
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
            dcosts.append(jnp.zeros(()))
            infos.append(infos[-1])
            bads.append(True)
            cycle_times.append(0.0)
            continue
        start = time.perf_counter()
        state_new, u, info = jax.block_until_ready(cycle(state, t, x))
        cycle_times.append(time.perf_counter() - start)
        x_next, dcost = step(t, x, u)
        if not (bool(jnp.all(jnp.isfinite(x_next))) and bool(jnp.all(jnp.isfinite(u)))):
            bad = True
            x_next, u, dcost = x, jnp.zeros_like(u), jnp.zeros(())
        else:
            state = state_new
        xs.append(x_next)
        us.append(u)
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
    )
