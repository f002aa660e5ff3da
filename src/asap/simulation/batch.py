"""Many closed loops in one compiled program: runs batched with ``jax.vmap``."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from asap._validation import as_positive
from asap.actuators import as_rate_limits
from asap.compilation import compile_lowered
from asap.controller import Controller
from asap.cost import Cost
from asap.simulation.closed_loop import (
    actuated_plant,
    check_loop,
    check_run,
    closed_loop_steps,
    initial_carry,
)
from asap.simulation.plant import DiscretePlant
from asap.simulation.result import Divergence, SimulationResult, build_result
from asap.system import System

ProgressCallback = Callable[[int], None]


def simulate_batch(
    plant: System | DiscretePlant,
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
    divergence: Divergence | None = None,
) -> list[SimulationResult]:
    """Run a batch of closed loops that share a plant and a controller structure.

    Run ``i`` starts from ``x0s[i]`` with the controller's initial parameters
    ``thetas[i]``. The runs are batched with ``jax.vmap`` into one compiled program
    and give the same results as `simulate` with ``engine="scan"`` run by run.
    ``cycle_time`` is the batch's wall time (compilation excluded) divided by cycles
    and runs.

    Parameters
    ----------
    plant:
        The true system (its ``params`` are the true parameters), shared by the runs: a
        [`System`][asap.system.System] or a
        [`DiscretePlant`][asap.simulation.plant.DiscretePlant] (whose step function is then
        batched with ``jax.vmap``).
    controller:
        The controller structure the runs share (any
        [`Controller`][asap.controller.Controller]).
    x0s:
        ``(B, n)`` initial states, or one ``(n,)`` state for all runs.
    t_final:
        Duration of every run (s).
    thetas:
        ``(B, p)`` the controllers' initial parameters, one row per run.
    rate_limits:
        Slow actuators, as for [`simulate`][asap.simulation.closed_loop.simulate].
    divergence:
        Bounds past which a run counts as diverged, as for
        [`simulate`][asap.simulation.closed_loop.simulate].
    progress:
        ``True`` shows a progress bar over the cycles; a callable is called with the
        number of run-cycles (cycles times runs) completed after each chunk, to drive a
        caller's bar.

    Other Parameters
    ----------------
    substeps:
        RK4 steps per sample for the plant.
    cost:
        Cost whose running part is integrated (default the controller's).
    metas:
        One mapping per run of extra entries for its result's ``meta``.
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
    plant, x0s, rate_limits = actuated_plant(plant, controller, x0s, rate_limits)
    check_loop(plant, controller)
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
    if not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if chunks is None:
        chunks = 20 if progress else 1
    if not isinstance(chunks, int | np.integer) or chunks < 1:
        raise ValueError(f"chunks must be a positive integer, got {chunks!r}")
    cost = controller.cost if cost is None else cost
    if states is None:
        states = [controller.init_state(th) for th in thetas]
    elif len(states) != B:
        raise ValueError(f"states must hold one initial state per run ({B}), got {len(states)}")
    K = check_run(plant, controller, cost, x0s, t_final, runs=B, divergence=divergence)
    chunks = min(int(chunks), K)
    length = -(-K // chunks)  # ceil
    times = jnp.arange(chunks * length) * ts
    state0 = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *states)
    steps = closed_loop_steps(controller, plant, cost, jnp.asarray(plant.params), substeps, rates)
    carry = jax.vmap(lambda s, x: initial_carry(controller, s, x))(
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
        run = compile_lowered(lowered, compiler_options)
        if programs is not None:
            programs[key] = run
    compile_s = time.perf_counter() - compile_start

    bar = None
    if progress is True:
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
            build_result(
                plant, cost, ts, x0s[i], take(xs), take(us), take(dcosts),
                jax.tree_util.tree_map(take, infos), take(bads), np.full(K, per_cycle),
                substeps=substeps, engine="batch", timing="amortised", meta=meta_i,
                commands=None if rates is None else take(commands), rate_limits=rates,
                divergence=divergence,
            )
        )
    return results
