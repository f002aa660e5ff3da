"""One controller cycle, timed the way a real-time loop sees it.

The cycle is compiled ahead of time on a packed state (as
[`asap.SAC.step`][asap.controller.SAC.step] runs
it), then called once per sample from Python on the measurements of a closed loop, each
call timed to ``block_until_ready``. [`dispatch_floor`][asap.bench.timing.dispatch_floor] is the
same call of a program that computes nothing; [`paired_overhead`][asap.bench.timing.paired_overhead]
times the adaptive loop against the plain one on the same samples, in interleaved pairs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_vector
from asap.bench.accuracy import prediction_accuracy
from asap.compilation import COMPILER_OPTIONS, compile_lowered, strongly_typed
from asap.controller import Controller
from asap.provenance import load_average
from asap.realtime import StatePacker
from asap.simulation import plant_step
from asap.system import System

CYCLES = 300
"""Timed cycles per configuration (30 s of the glider, 60 s of the fish)."""
QUICK_CYCLES = 30
"""Timed cycles per configuration of ``asap bench --quick``."""
WARMUP_CYCLES = 5
"""Cycles run before the timing starts (first calls allocate)."""
QUICK_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
"""Added to the study's XLA options by ``--quick``: compiles the glider's cycle about four
times faster (3 s instead of 11 s on a 2-core machine) into a cycle about twice as slow,
so that the tests check the machinery in seconds. Quick numbers are not the benchmark."""


def packed(controller: Controller, state) -> tuple[Callable, jax.Array, StatePacker]:
    """``controller.cycle`` on a packed state: ``(vector, t, x) -> (vector, u)``.

    This is what [`asap.SAC.step`][asap.controller.SAC.step] runs
    ([`asap.realtime`][asap.realtime]): the state crosses the call as one vector, so the dispatch
    cost does not grow with its number of arrays (21 for the adaptive controller).

    Returns
    -------
    tuple
        ``(cycle, vector, packer)``: the packed cycle, ``state`` packed, and the packer
        that unpacks a vector into a state.
    """
    packer = StatePacker(state)

    def cycle(vector, t, x):
        new_state, u, _ = controller.cycle(packer.unpack(vector), t, x)
        return packer.pack(new_state), u

    return cycle, packer.pack(state), packer


def compile_cycle(
    cycle: Callable, state, t, x, compiler_options: Mapping[str, Any] | None = None
) -> tuple[Any, float, float]:
    """Trace, lower and compile ``cycle`` (e.g. the packed cycle of
    [`packed`][asap.bench.timing.packed]) for ``(state, t, x)``.

    JAX's persistent compilation cache is off meanwhile (the studies turn it on), so
    that the time is a compilation and not a read from disk.

    Parameters
    ----------
    cycle:
        ``(state, t, x) -> outputs``, pure.
    state, t, x:
        Example arguments (their shapes and types are compiled for).
    compiler_options:
        XLA options; default
        [`asap.compilation.COMPILER_OPTIONS`][asap.compilation.COMPILER_OPTIONS], those
        [`asap.SAC.step`][asap.controller.SAC.step] compiles with, so that what is timed is what a
        real-time loop runs.

    Returns
    -------
    tuple
        ``(compiled, trace_s, xla_compile_s)``.
    """
    cache_on = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        start = time.perf_counter()
        lowered = jax.jit(cycle).lower(state, t, x)
        traced = time.perf_counter()
        options = COMPILER_OPTIONS if compiler_options is None else compiler_options
        compiled = compile_lowered(lowered, dict(options))
        done = time.perf_counter()
    finally:
        jax.config.update("jax_enable_compilation_cache", cache_on)
    return compiled, traced - start, done - traced


def dispatch_floor(compiled, state, t, x, repeats: int = 200) -> float:
    """Median time (ms) of calling a compiled program that has the cycle's inputs and
    outputs but computes nothing: what dispatching the cycle costs by itself.

    Parameters
    ----------
    compiled:
        The compiled cycle (its outputs' shapes are copied).
    state, t, x:
        Its arguments.
    repeats:
        Timed calls.
    """
    out_shapes = compiled.out_info

    def nothing(s, tt, xx):
        return jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), out_shapes)

    empty = jax.jit(nothing).lower(state, t, x).compile()
    jax.block_until_ready(empty(state, t, x))
    samples = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(empty(state, t, x))
        samples[i] = time.perf_counter() - start
    return float(np.median(samples) * 1e3)


def time_closed_loop(
    controller: Controller,
    plant: System,
    x0,
    cycles: int = CYCLES,
    *,
    theta=None,
    substeps: int = 10,
    compiler_options: Mapping[str, Any] | None = None,
    warmup: int = WARMUP_CYCLES,
    position: Sequence[int] | None = None,
    record: list | None = None,
    replay: Sequence | None = None,
) -> dict[str, Any]:
    """Compile ``controller``'s cycle, then time ``cycles`` calls of it in closed loop.

    Parameters
    ----------
    controller:
        A controller ([`SAC`][asap.controller.SAC], [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC]): its
        ``system``, ``cost``, ``ts``, ``init_state``, pure ``cycle``, and ``sac`` and ``sac_state``
        for the prediction's accuracy.
    plant:
        The true system, integrated between cycles with
        [`asap.simulation.plant_step`][asap.simulation.plant.plant_step]
        (not timed).
    x0:
        Initial state of the loop.
    cycles:
        Timed cycles (after ``warmup`` untimed ones).
    theta:
        The controller's initial parameters (default its model's).
    substeps:
        RK4 steps per sample of the plant.
    compiler_options:
        XLA options of the cycle's compilation (default those of
        [`compile_cycle`][asap.bench.timing.compile_cycle]).
    warmup:
        Cycles run before the timing starts.
    position:
        Indices of the position states, for the prediction's position error (default
        the first two).
    record:
        A list that receives ``(x, theta)`` of every cycle: the measured state and the
        parameters the controller predicted with (the estimate, if adaptive).
    replay:
        Another run's ``record`` (warmup included) to feed instead of the plant: the
        measured states, and for a non-adaptive controller also the parameters, are
        set from it before each (timed) cycle. A plain cycle replaying an adaptive
        run then does the same work but the estimation, which is how the adaptive
        loop's overhead is measured without a difference of trajectories or of
        decisions in it.

    Returns
    -------
    dict
        ``median_ms``, ``p95_ms``, ``min_ms``, ``mean_ms``, ``max_ms``, ``compile_s``
        (``trace_s + xla_compile_s``), ``trace_s``, ``xla_compile_s``, ``dispatch_ms``,
        ``cycles_timed``, ``diverged``, ``load_average`` and ``prediction`` (see
        [`prediction_accuracy`][asap.bench.accuracy.prediction_accuracy]).
    """
    if not isinstance(cycles, int | np.integer) or cycles < 1:
        raise ValueError(f"cycles must be a positive integer, got {cycles!r}")
    if not isinstance(warmup, int | np.integer) or warmup < 0:
        raise ValueError(f"warmup must be a non-negative integer, got {warmup!r}")
    n = controller.system.n_states
    x = jnp.asarray(as_vector("x0", x0, n))
    ts = float(controller.ts)
    state = strongly_typed(controller.init_state(theta))
    total = int(warmup) + int(cycles)
    times = [jnp.asarray(k * ts, dtype=jnp.float64) for k in range(total)]
    cycle, vector, packer = packed(controller, state)
    compiled, trace_s, xla_s = compile_cycle(cycle, vector, times[0], x, compiler_options)
    plant_theta = jnp.asarray(plant.params)
    cost = controller.cost
    step = jax.jit(lambda t, xx, u: plant_step(plant, cost, plant_theta, t, xx, u, ts, substeps)[0])
    u0 = jnp.zeros(controller.system.n_inputs)
    jax.block_until_ready(step(times[0], x, u0))  # compile the plant outside the timing
    dispatch_ms = dispatch_floor(compiled, vector, times[0], x)

    samples = np.full(cycles, np.nan)
    middle = warmup + cycles // 2
    probe = None
    diverged = False
    if replay is not None and len(replay) < total:
        raise ValueError(f"replay must hold at least {total} states, got {len(replay)}")
    plain = controller.sac is controller  # its whole state plans: its theta can be set
    for k in range(total):
        if replay is not None:
            x = jnp.asarray(replay[k][0])
            if plain:  # untimed: the parameters the replayed controller used
                vector = packer.pack(packer.unpack(vector)._replace(theta=replay[k][1]))
            # ready before the clock starts: dispatch is asynchronous
            vector, x = jax.block_until_ready((vector, x))
        if k == middle:
            probe = (times[k], x, packer.unpack(vector))
        start = time.perf_counter()
        vector, u = jax.block_until_ready(compiled(vector, times[k], x))
        elapsed = time.perf_counter() - start
        if k >= warmup:
            samples[k - warmup] = elapsed
        if record is not None:
            used = controller.sac_state(packer.unpack(vector)).theta
            record.append((np.asarray(x), np.asarray(used)))
        if replay is None:
            x = step(times[k], x, u)
        if not bool(jnp.all(jnp.isfinite(x))):
            diverged = True  # keep what was timed; a diverged loop times nonsense after
            break
    timed = samples[np.isfinite(samples)] * 1e3
    if timed.size == 0:
        raise RuntimeError("the closed loop diverged before any cycle was timed")
    if probe is None:
        probe = (times[0], jnp.asarray(as_vector("x0", x0, n)), strongly_typed(
            controller.init_state(theta)))
    t_probe, x_probe, state_probe = probe
    sac = controller.sac
    cstate = controller.sac_state(state_probe)
    prediction = prediction_accuracy(
        sac.system, sac.cost, cstate.theta, t_probe, x_probe, cstate.planned,
        sac.settings.dt, position=(0, 1) if position is None else tuple(position),
        compiler_options=compiler_options,
    )
    return {
        "median_ms": float(np.median(timed)),
        "p95_ms": float(np.percentile(timed, 95)),
        "min_ms": float(timed.min()),
        "mean_ms": float(timed.mean()),
        "max_ms": float(timed.max()),
        "compile_s": float(trace_s + xla_s),
        "trace_s": float(trace_s),
        "xla_compile_s": float(xla_s),
        "dispatch_ms": dispatch_ms,
        "cycles_timed": int(timed.size),
        "diverged": diverged,
        "load_average": load_average(),
        "prediction": prediction,
    }


def paired_overhead(
    adaptive: Controller,
    plain: Controller,
    replay: Sequence,
    *,
    theta=None,
    compiler_options: Mapping[str, Any] | None = None,
    warmup: int = WARMUP_CYCLES,
) -> dict[str, Any]:
    """The adaptive loop's overhead, timed in interleaved pairs on the same samples.

    On every recorded sample three compiled cycles are called back to back, in
    alternating order: the adaptive one, which estimates from the replayed states (it
    retraces its own run), the plain one, and a second, separately compiled copy of the
    plain one. Both plain cycles start from the adaptive cycle's committed plan and
    predict with the recorded estimate, so all three do the same search and the
    difference is the estimation. Separately timed runs are seconds apart, and on a
    shared machine their medians drift by more than the difference being measured; in
    pairs the machine is the same.

    Parameters
    ----------
    adaptive:
        The adaptive controller ([`AdaptiveSAC`][asap.adaptive.AdaptiveSAC]).
    plain:
        Its SAC alone (``adaptive.sac``).
    replay:
        The ``record`` of an adaptive closed loop
        ([`time_closed_loop`][asap.bench.timing.time_closed_loop]): its
        measured states and the estimates used at each cycle.
    theta:
        The controllers' initial parameters (those of the recorded run).
    compiler_options:
        XLA options of the cycles (default those of
        [`compile_cycle`][asap.bench.timing.compile_cycle]).
    warmup:
        Samples run before the timing starts.

    Returns
    -------
    dict
        ``adaptive_median_ms``, ``plain_median_ms``, ``overhead`` (the ratio of the
        medians minus 1), ``paired_overhead`` (the median of the per-sample ratios
        minus 1), ``a_a`` (the plain cycle against its copy: the pairing's own noise),
        ``estimate_mismatch`` (the largest difference between the estimates of the
        replaying adaptive cycle and the recorded ones: round-off when it retraced the
        run), ``cycles_timed`` and ``load_average``.
    """
    if not isinstance(warmup, int | np.integer) or warmup < 0:
        raise ValueError(f"warmup must be a non-negative integer, got {warmup!r}")
    if len(replay) <= warmup:
        raise ValueError(f"replay must hold more than warmup ({warmup}) samples, got "
                         f"{len(replay)}")
    ts = float(adaptive.ts)
    a_state = strongly_typed(adaptive.init_state(theta))
    p_state = strongly_typed(plain.init_state(theta))
    a_cycle, a_vec, a_packer = packed(adaptive, a_state)
    p_cycle, p_vec, p_packer = packed(plain, p_state)
    x0 = jnp.asarray(replay[0][0])
    t0 = jnp.asarray(0.0, dtype=jnp.float64)
    a_run = compile_cycle(a_cycle, a_vec, t0, x0, compiler_options)[0]
    p_run = compile_cycle(p_cycle, p_vec, t0, x0, compiler_options)[0]
    p_copy = compile_cycle(p_cycle, p_vec, t0, x0, compiler_options)[0]
    n = len(replay) - warmup
    samples = np.full((n, 3), np.nan)  # adaptive, plain, plain's copy
    mismatch = 0.0

    def timed(run, vector, t, x):
        start = time.perf_counter()
        out = jax.block_until_ready(run(vector, t, x))
        return out, time.perf_counter() - start

    for k, (x_k, theta_k) in enumerate(replay):
        t = jnp.asarray(k * ts, dtype=jnp.float64)
        x = jnp.asarray(x_k)
        # the plain cycles start from the adaptive one's committed plan and predict
        # with its estimate: the same search, whatever round-off did to earlier ones
        sac_state = adaptive.sac_state(a_packer.unpack(a_vec))._replace(
            theta=jnp.asarray(theta_k)
        )
        p_vec = q_vec = p_packer.pack(sac_state)
        # ready before the clock starts: dispatch is asynchronous
        p_vec, x, t = jax.block_until_ready((p_vec, x, t))
        calls = [(0, a_run), (1, p_run), (2, p_copy)]
        if k % 2:
            calls.reverse()
        for i, run in calls:
            vector = (a_vec, p_vec, q_vec)[i]
            (vector, _), elapsed = timed(run, vector, t, x)
            if i == 0:
                a_vec = vector
                used = adaptive.sac_state(a_packer.unpack(vector)).theta
                mismatch = max(mismatch, float(np.max(np.abs(np.asarray(used) - theta_k))))
            if k >= warmup:
                samples[k - warmup, i] = elapsed
    a_ms, p_ms, q_ms = (samples[:, i] * 1e3 for i in range(3))
    return {
        "adaptive_median_ms": float(np.median(a_ms)),
        "plain_median_ms": float(np.median(p_ms)),
        "overhead": float(np.median(a_ms) / np.median(p_ms) - 1.0),
        "paired_overhead": float(np.median(a_ms / p_ms) - 1.0),
        "a_a": float(np.median(q_ms / p_ms) - 1.0),
        "estimate_mismatch": mismatch,
        "cycles_timed": int(n),
        "load_average": load_average(),
    }
