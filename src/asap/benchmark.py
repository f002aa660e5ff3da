"""Speed of the controllers, measured: ``asap bench`` and ``benchmarks/cycle_time.py``.

What is measured, and how:

* **One controller cycle**, after compilation, the way a real-time loop sees it: the
  compiled cycle is called once per sample from Python on the measurements of a closed
  loop (the study's controller on the study's plant, from the study's initial state,
  with the true parameters), and each call is timed to ``block_until_ready``. A closed
  loop rather than one state repeated, because the action search stops at the first
  duration that lowers the cost, so a cycle's work depends on the state. The plant's
  integration between calls is not timed. The time therefore includes JAX's dispatch of
  the call; ``dispatch_ms`` is the same dispatch for a compiled program with the same
  inputs and outputs that computes nothing, i.e. the floor no faster cycle gets under.
* **Compile time**: tracing, lowering and XLA compilation of that cycle, with the
  study's XLA options (:attr:`asap.studies.common.StudyConfig.compiler_options`), in a
  process where other programs may already have been compiled (as in a study).
* **Prediction accuracy** each cycle runs at: the controller's predicted trajectory (its
  RK4 :func:`asap.rollout.rollout` with its own ``dt``) against the same rollout on a
  64 times finer grid, under the controls it has committed, at a state of the timed
  closed loop (its middle sample).
* **Growth with the horizon**: the same configuration at several horizons, with a
  least-squares line ``median_ms = a + b N`` over the horizon steps ``N``.
* Optionally **whole studies** (:func:`asap.studies.glider.run_glider_study` and the
  fish's) into a temporary folder, and the **NMPC baseline**
  (:mod:`asap.baselines.nmpc`) against second-order SAC on the same glider scenarios.

Every figure is taken on whatever machine runs it, loaded or not: the machine, its load
averages before and after and at each row are recorded with it. No test asserts a time.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._io import write_json
from asap._validation import as_vector
from asap.compilation import COMPILER_OPTIONS, cpu_configuration
from asap.realtime import StatePacker
from asap.rollout import rollout
from asap.simulation import _compile, plant_step

SYSTEMS = ("glider", "fish")
"""The systems ``asap bench`` knows, with their study settings (T = 3 s, 10 s)."""

SCALING_HORIZONS = {"glider": (1.5, 3.0, 6.0, 12.0), "fish": (5.0, 10.0, 20.0, 40.0)}
"""Horizons (s) of the growth measurement; ``--quick`` uses :data:`QUICK_SCALING_HORIZONS`."""
QUICK_SCALING_HORIZONS = {"glider": (1.0, 2.0, 3.0), "fish": (2.0, 5.0, 10.0)}

CYCLES = 300
"""Timed cycles per configuration (30 s of the glider, 60 s of the fish)."""
QUICK_CYCLES = 30
WARMUP_CYCLES = 5
"""Cycles run before the timing starts (first calls allocate)."""
QUICK_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
"""Added to the study's XLA options by ``--quick``: compiles the glider's cycle about four
times faster (3 s instead of 11 s here) into a cycle about twice as slow, so that the
tests check the machinery in seconds. Quick numbers are not the benchmark."""
FINE_FACTOR = 64
"""The reference rollout's step is the controller's ``dt / FINE_FACTOR`` (RK4's error
then drops by about ``64^4 = 1.7e7``: the reference is exact for this purpose)."""

TARGETS = {
    "glider_sac2_adaptive_median_ms": 0.5,
    "fish_cycle_median_ms": 1.0,
    "compile_s": 5.0,
    "horizon_linearity_max_relative_residual": 0.10,
    "nmpc_speedup": 100.0,
    "rmse_ratio_sac_over_nmpc": 1.5,
}
"""The targets of issue 6 (2-core machine, one process); see :func:`evaluate_targets`."""

BASELINE_DURATION = 60.0
"""Default length (s) of each NMPC scenario: the first dive of the glider's reference
down to 3 m (at 50 s) and the start of the climb; the NMPC takes tens of ms per step."""
BASELINE_ZETA = 0.5
"""Initial relative error of every lumped parameter in the adaptive scenario (+50 %)."""


# ---------------------------------------------------------------------- helpers
def strongly_typed(tree):
    """``tree`` without weak types.

    Some initial states hold weakly typed leaves (Python scalars turned into arrays);
    a program compiled ahead of time for them refuses the strongly typed state it
    returns, and a jitted one would compile again inside the timed loop.
    """
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.asarray(a).dtype), tree)


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (NaN where the OS has none)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return [round(float(v), 2) for v in load]


def machine_info() -> dict[str, Any]:
    """The machine a figure was taken on: CPUs, CPU model, load, versions, backend."""
    from asap.studies.common import machine_info as study_machine

    info = study_machine()
    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = os.cpu_count()
    info.update(
        cpu_model=model,
        cpus_usable=affinity,
        backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()],
        x64=bool(jax.config.jax_enable_x64),
        numpy=np.__version__,
    )
    return info


def _controller_state(state):
    """The SAC part (``theta``, ``last_control``, ``planned``) of a controller's state."""
    for _ in range(4):
        if hasattr(state, "planned"):
            return state
        state = getattr(state, "inner", None) or getattr(state, "controller", None)
    raise TypeError("the controller's state holds no SAC state (no 'planned' field)")


def _sac_of(controller):
    """The :class:`~asap.SAC` inside a controller (SAC, AdaptiveSAC, the study wrappers)."""
    from asap.controller import SAC

    for _ in range(4):
        if isinstance(controller, SAC):
            return controller
        controller = next(
            (getattr(controller, a) for a in ("sac", "controller", "adaptive")
             if hasattr(controller, a)),
            None,
        )
    raise TypeError("the controller holds no asap.SAC")


class MappedSAC:
    """A plain (non-adaptive) SAC whose commands pass through an actuator map.

    The non-adaptive counterpart of :class:`asap.studies.common.VariantController`'s
    ``input_map`` (the fish's projection onto its reachable inputs): the mapped command
    is returned, recorded as the last control and held in the committed plan.
    """

    def __init__(self, sac, input_map: Callable[[jax.Array], jax.Array]) -> None:
        if not callable(input_map):
            raise TypeError(f"input_map must be callable, got {input_map!r}")
        self.sac = sac
        self.input_map = input_map

    system = property(lambda self: self.sac.system)
    cost = property(lambda self: self.sac.cost)
    ts = property(lambda self: self.sac.ts)

    def init_state(self, theta=None):
        return self.sac.init_state(theta)

    def cycle(self, state, t, x):
        state, u, info = self.sac.cycle(state, t, x)
        u = self.input_map(u)
        state = state._replace(last_control=u, planned=jax.vmap(self.input_map)(state.planned))
        return state, u, info


# ---------------------------------------------------------------------- the systems
class BenchSystem(NamedTuple):
    """A study's system and settings, as the benchmark uses them."""

    name: str
    spec: Any  # asap.studies.common.StudySpec
    config: Any  # asap.studies.common.StudyConfig
    module: Any  # the study's module (its run_<name>_study, if it has one)


def load_system(name: str) -> BenchSystem:
    """The glider's or the fish's study spec and configuration.

    Raises
    ------
    ValueError
        For an unknown ``name``.
    ImportError
        If the study's module (or its ``<name>_spec`` / ``<name>_config``) is missing.
    """
    if name not in SYSTEMS:
        raise ValueError(f"system must be one of {SYSTEMS}, got {name!r}")
    import importlib

    module = importlib.import_module(f"asap.studies.{name}")
    try:
        spec_fn = getattr(module, f"{name}_spec")
        config_fn = getattr(module, f"{name}_config")
    except AttributeError as exc:
        raise ImportError(f"asap.studies.{name} has no {name}_spec/{name}_config yet") from exc
    return BenchSystem(name, spec_fn(), config_fn(), module)


def study_controller(spec, config, order: int, adaptive: bool):
    """The study's controller: ``make_sac`` and, if ``adaptive``, the study's estimator
    in :class:`~asap.AdaptiveSAC` (the fish's actuator map applied as in the study)."""
    from asap.adaptive import AdaptiveSAC
    from asap.studies.common import VariantController, default_estimator, make_sac

    sac = make_sac(spec, config, order)
    if not adaptive:
        return sac if spec.input_map is None else MappedSAC(sac, spec.input_map)
    estimator = (
        spec.estimator(config) if spec.estimator is not None
        else default_estimator(spec.controller_model, config)
    )
    controller = AdaptiveSAC(sac, estimator)
    if spec.input_map is None:
        return controller
    return VariantController(controller, input_map=spec.input_map)  # adapt=True by default


# ---------------------------------------------------------------------- one cycle
def packed(controller, state) -> tuple[Callable, jax.Array, StatePacker]:
    """``controller.cycle`` on a packed state: ``(vector, t, x) -> (vector, u)``.

    This is what :meth:`asap.SAC.step` runs (:mod:`asap.realtime`): the state crosses
    the call as one vector, so the dispatch cost does not grow with its number of
    arrays (21 for the adaptive controller). Returns ``(cycle, vector, packer)``.
    """
    packer = StatePacker(state)

    def cycle(vector, t, x):
        new_state, u, _ = controller.cycle(packer.unpack(vector), t, x)
        return packer.pack(new_state), u

    return cycle, packer.pack(state), packer


def compile_cycle(cycle: Callable, state, t, x, compiler_options: Mapping[str, Any] | None = None):
    """Trace, lower and compile ``cycle`` (e.g. the packed cycle of :func:`packed`) for
    ``(state, t, x)``.

    ``compiler_options`` defaults to :data:`asap.compilation.COMPILER_OPTIONS`, the
    options :meth:`asap.SAC.step` compiles with, so that what is timed is what a real-time
    loop runs. Returns ``(compiled, trace_s, xla_compile_s)``. JAX's persistent
    compilation cache is off meanwhile (the studies turn it on), so that the time is a
    compilation and not a read from disk.
    """
    cache_on = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        start = time.perf_counter()
        lowered = jax.jit(cycle).lower(state, t, x)
        traced = time.perf_counter()
        options = COMPILER_OPTIONS if compiler_options is None else compiler_options
        compiled = _compile(lowered, dict(options))
        done = time.perf_counter()
    finally:
        jax.config.update("jax_enable_compilation_cache", cache_on)
    return compiled, traced - start, done - traced


def dispatch_floor(compiled, state, t, x, repeats: int = 200) -> float:
    """Median time (ms) of calling a compiled program that has the cycle's inputs and
    outputs but computes nothing: what dispatching the cycle costs by itself."""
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
    controller,
    plant,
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
        Anything with ``system``, ``cost``, ``ts``, ``init_state`` and a pure ``cycle``
        (:class:`~asap.SAC`, :class:`~asap.AdaptiveSAC`, the studies' wrappers).
    plant:
        The true system, integrated between cycles with :func:`asap.simulation.plant_step`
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
        XLA options of the cycle's compilation (default those of :func:`compile_cycle`).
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
        :func:`prediction_accuracy`).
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
    plain = hasattr(state, "planned")  # a bare SAC state: its theta can be set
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
            used = _controller_state(packer.unpack(vector)).theta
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
    sac = _sac_of(controller)
    cstate = _controller_state(state_probe)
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
    adaptive,
    plain,
    replay: Sequence,
    *,
    theta=None,
    compiler_options: Mapping[str, Any] | None = None,
    warmup: int = WARMUP_CYCLES,
) -> dict[str, Any]:
    """The adaptive loop's overhead, timed in interleaved pairs on the same samples.

    ``replay`` is the ``record`` of an adaptive closed loop (:func:`time_closed_loop`):
    its measured states and the estimates used at each cycle. On every recorded sample
    three compiled cycles are called back to back, in alternating order: the adaptive
    one, which estimates from the replayed states (it retraces its own run), the plain
    one, and a second, separately compiled copy of the plain one. Both plain cycles
    start from the adaptive cycle's committed plan and predict with the recorded
    estimate, so all three do the same search and the difference is the estimation.
    Separately timed runs are seconds apart, and on a shared machine their medians
    drift by more than the difference being measured; in pairs the machine is the same.

    Returns ``adaptive_median_ms``, ``plain_median_ms``, ``overhead`` (the ratio of the
    medians minus 1), ``paired_overhead`` (the median of the per-sample ratios minus 1),
    ``a_a`` (the plain cycle against its copy: the pairing's own noise),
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
        sac_state = _controller_state(a_packer.unpack(a_vec))._replace(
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
                used = _controller_state(a_packer.unpack(vector)).theta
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


def prediction_accuracy(
    system, cost, theta, t0, x0, controls, dt: float, *, fine: int = FINE_FACTOR,
    position: Sequence[int] = (0, 1), compiler_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Integration error of the predicted trajectory over the horizon.

    The prediction is :func:`asap.rollout.rollout` with step ``dt`` under ``controls``
    ``(N, m)`` (each held over its step), the reference the same rollout with step
    ``dt / fine`` (each control held over ``fine`` steps), compared on the coarse grid.
    Both are one program (compiled with ``compiler_options``): one compilation, not two.

    Returns
    -------
    dict
        ``max_position_error_m`` (largest distance of the position states ``position``
        over the horizon), ``relative_state_error`` (``max_k |x_k - x*_k| /
        max_k |x*_k|``, Euclidean), ``relative_cost_error`` (of the predicted cost
        (3)), ``dt``, ``reference_dt``, ``horizon_steps``, ``t0``.
    """
    if not isinstance(fine, int | np.integer) or fine < 2:
        raise ValueError(f"fine must be an integer of at least 2, got {fine!r}")
    controls = jnp.asarray(controls)
    theta = jnp.asarray(theta)

    def both(th, t, x, us):
        coarse = rollout(system, cost, th, t, x, us, dt)
        return coarse, rollout(system, cost, th, t, x, jnp.repeat(us, fine, axis=0), dt / fine)

    lowered = jax.jit(both).lower(theta, t0, x0, controls)
    (xs, J), (xf, Jf) = _compile(lowered, dict(compiler_options or {}))(theta, t0, x0, controls)
    xs, xf = np.asarray(xs), np.asarray(xf)[::fine]
    err = xs - xf
    idx = list(position)
    scale = max(float(np.max(np.linalg.norm(xf, axis=1))), np.finfo(float).tiny)
    return {
        "max_position_error_m": float(np.max(np.linalg.norm(err[:, idx], axis=1))),
        "relative_state_error": float(np.max(np.linalg.norm(err, axis=1)) / scale),
        "relative_cost_error": float(abs(float(J) - float(Jf)) / max(abs(float(Jf)), 1e-300)),
        "dt": float(dt),
        "reference_dt": float(dt / fine),
        "horizon_steps": int(controls.shape[0]),
        "t0": float(t0),
        "reference": f"the same RK4 rollout at dt/{fine}",
    }


# ---------------------------------------------------------------------- tables of cycles
def cycle_row(system: str, order: int, adaptive: bool, controller, stats: dict) -> dict:
    """One entry of ``cycles``: which configuration, then its measurements."""
    sac = _sac_of(controller)
    return {
        "system": system,
        "order": int(order),
        "adaptive": bool(adaptive),
        "horizon_s": float(sac.horizon),
        "horizon_steps": int(sac.settings.horizon_steps),
        "ts": float(sac.ts),
        "dt": float(sac.settings.dt),
        **stats,
    }


def measure_configurations(
    bench: BenchSystem,
    orders: Sequence[int] = (1, 2),
    adaptive: Sequence[bool] = (False, True),
    *,
    cycles: int = CYCLES,
    horizon: float | None = None,
    extra_compiler_options: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict]:
    """Time every ``(order, adaptive)`` configuration of ``bench`` (at ``horizon``,
    default the study's), each from the study's initial state with the true parameters,
    compiled with the study's XLA options and ``extra_compiler_options``."""
    config = bench.config if horizon is None else dataclasses.replace(
        bench.config, horizon=float(horizon)
    )
    options = {**dict(config.compiler_options), **dict(extra_compiler_options or {})}
    rows = []
    adaptive_runs: dict[int, list] = {}
    for order in orders:
        # adaptive first: the plain cycle replays it
        for adapt in sorted(adaptive, reverse=True):
            if progress is not None:
                progress(f"{bench.name}: order {order}, "
                         f"{'adaptive' if adapt else 'non-adaptive'}, T = {config.horizon:g} s")
            controller = study_controller(bench.spec, config, order, adapt)
            # a plain cycle replays the adaptive run (its states and estimates), so
            # that the overhead compares the same work: different trajectories or
            # parameters would change which actions are searched and accepted
            visited: list = []
            replay = adaptive_runs.get(order) if not adapt else None
            stats = time_closed_loop(
                controller, bench.spec.plant, config.x0, cycles,
                theta=bench.spec.theta_star, substeps=config.substeps,
                compiler_options=options, position=bench.spec.position,
                record=visited if adapt else None, replay=replay,
            )
            if adapt:
                adaptive_runs[order] = visited
            stats["measurements"] = (
                "replayed from the adaptive run" if replay is not None else "closed loop"
            )
            stats["compiler_options"] = options
            rows.append(cycle_row(bench.name, order, adapt, controller, stats))
    return rows


def linear_fit(steps: Sequence[int], median_ms: Sequence[float]) -> dict[str, float]:
    """Least-squares ``median_ms = a + b N``, its R^2 and largest relative residual."""
    N = np.asarray(steps, dtype=np.float64)
    y = np.asarray(median_ms, dtype=np.float64)
    if N.size < 2 or np.unique(N).size < 2:
        raise ValueError("linear_fit needs at least two different horizon lengths")
    b, a = np.polyfit(N, y, 1)
    fit = a + b * N
    ss_res = float(np.sum((y - fit) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return {
        "intercept_ms": float(a),
        "slope_us_per_step": float(1e3 * b),
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0,
        "max_relative_residual": float(np.max(np.abs(y - fit) / np.abs(fit))),
    }


def horizon_scaling(rows: list[dict], limit: float = TARGETS[
        "horizon_linearity_max_relative_residual"]) -> dict[str, Any]:
    """The growth of the cycle with the horizon steps, from rows of one configuration."""
    rows = sorted(rows, key=lambda r: r["horizon_steps"])
    fit = linear_fit([r["horizon_steps"] for r in rows], [r["median_ms"] for r in rows])
    first = rows[0]
    return {
        "system": first["system"],
        "order": first["order"],
        "adaptive": first["adaptive"],
        "points": [
            {k: r[k] for k in ("horizon_s", "horizon_steps", "median_ms", "p95_ms", "min_ms",
                               "compile_s", "dispatch_ms", "load_average")}
            for r in rows
        ],
        "fit": fit,
        # the fastest cycle of each horizon: less disturbed by other work on a loaded
        # machine than the median (which the criterion uses, as the target says)
        "fit_of_min": linear_fit([r["horizon_steps"] for r in rows], [r["min_ms"] for r in rows]),
        "linear": bool(fit["max_relative_residual"] <= limit),
        "criterion": f"largest |median - fit| / fit <= {limit:g} over the horizons",
    }


def format_cycles(rows: list[dict]) -> str:
    """The cycles as a text table."""
    head = (f"{'system':14} {'order':>5} {'adaptive':>8} {'T s':>5} {'steps':>5} "
            f"{'median ms':>9} {'p95 ms':>7} {'disp ms':>7} {'compile s':>9} "
            f"{'pos err m':>9} {'rel err':>8} {'load':>5}")
    lines = [head]
    for r in rows:
        p = r.get("prediction", {})
        lines.append(
            f"{r['system']:14} {r['order']:>5} {str(r['adaptive']):>8} {r['horizon_s']:>5g} "
            f"{r['horizon_steps']:>5} {r['median_ms']:>9.3f} {r['p95_ms']:>7.3f} "
            f"{r.get('dispatch_ms', math.nan):>7.3f} {r['compile_s']:>9.2f} "
            f"{p.get('max_position_error_m', math.nan):>9.1e} "
            f"{p.get('relative_state_error', math.nan):>8.1e} "
            f"{r.get('load_average', [math.nan])[0]:>5.2f}"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------- studies
def study_wall_time(name: str, quick: bool = False) -> dict[str, Any]:
    """Run one system's whole study into a temporary folder, in this process; its
    wall time and the study's own timing. The study compiles afresh (no persistent
    compilation cache), so that the time is what a first run costs."""
    bench = load_system(name)
    runner = getattr(bench.module, f"run_{bench.name}_study", None)
    if runner is None:
        return {"run": False, "note": f"asap.studies.{bench.name} has no run_{bench.name}_study"}
    load_before = load_average()
    with tempfile.TemporaryDirectory(prefix=f"asap-bench-{bench.name}-") as tmp:
        start = time.perf_counter()
        summary = runner(tmp, **_accepted(runner, quick=quick, progress=False,
                                          cache_dir=None, save_runs=False))
        wall = time.perf_counter() - start
    timing = summary.get("timing", {})
    return {
        "run": True,
        "wall_s": float(wall),
        "study_wall_s": timing.get("wall_s"),
        "batches": timing.get("batches"),
        "runs": len(summary.get("runs", [])),
        "duration_s": summary.get("config", {}).get("duration"),
        "load_average_before": load_before,
        "load_average_after": load_average(),
    }


def run_studies(systems: Sequence[BenchSystem], quick: bool = False) -> dict[str, Any]:
    """Each system's whole study, each in a fresh process: :func:`study_wall_time`.

    A fresh process starts with XLA's default CPU thread pool (``NPROC`` removed from
    its environment), which the studies' threads of batched runs need, whatever this
    process's pool is (:func:`asap.compilation.configure_cpu`); and its time is what
    ``asap reproduce`` costs. ``wall_s`` is measured inside that process.
    """
    import json
    import subprocess

    out: dict[str, Any] = {"run": True, "quick": bool(quick), "process": "one fresh per study"}
    env = {k: v for k, v in os.environ.items() if k != "NPROC"}
    for bench in systems:
        code = ("import json, sys; from asap.benchmark import study_wall_time; "
                "print(json.dumps(study_wall_time(sys.argv[1], sys.argv[2] == '1')))")
        done = subprocess.run(
            [sys.executable, "-c", code, bench.name, "1" if quick else "0"],
            capture_output=True, text=True, env=env, check=False,
        )
        if done.returncode != 0:
            tail = done.stderr.strip().splitlines()[-5:]
            raise RuntimeError(f"the {bench.name} study failed (exit {done.returncode}): "
                               + " | ".join(tail))
        out[bench.name] = json.loads(done.stdout.strip().splitlines()[-1])
    return out


def _accepted(fn: Callable, **kwargs) -> dict[str, Any]:
    """The ``kwargs`` that ``fn`` takes (a study runner written later may take fewer)."""
    import inspect

    params = inspect.signature(fn).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return kwargs
    return {k: v for k, v in kwargs.items() if k in params}


# ---------------------------------------------------------------------- NMPC baseline
BASELINE_SCENARIOS = ("true-params", "rate-limited", "adaptive")
"""``true-params``: both with theta*, instant actuators. ``rate-limited``: the glider
study's slow actuators on the plant for both (5 mm/s, 20 g/s), which the NMPC also has
as constraints (SAC's prediction cannot hold them). ``adaptive``: both certainty-
equivalent from ``(1 + zeta) theta*`` with the study's RLS (same estimator)."""


def _position_rmse(result, position) -> float:
    from asap.studies.common import position_error

    return float(np.sqrt(np.mean(position_error(result, position) ** 2)))


def _controller_summary(result, spec, ts: float) -> dict[str, Any]:
    from asap.studies.common import input_switching

    ms = np.asarray(result.cycle_time) * 1e3
    plant = spec.plant
    switching = input_switching(result.control, ts, plant.lower, plant.upper, plant.input_names)
    out = {
        "step_ms_median": float(np.median(ms)),
        "step_ms_p95": float(np.percentile(ms, 95)),
        "step_ms_max": float(np.max(ms)),
        "rmse_m": _position_rmse(result, spec.position),
        "diverged": bool(result.diverged),
    }
    for name in plant.input_names:
        for key in ("reversals_per_100s", "time_at_bounds"):
            out[f"{name}_{key}"] = float(switching[f"{name}_{key}"])
    return out


def run_baseline(
    duration: float = BASELINE_DURATION,
    scenarios: Sequence[str] = BASELINE_SCENARIOS,
    *,
    zeta: float = BASELINE_ZETA,
    order: int = 2,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """NMPC (CasADi/IPOPT) and second-order SAC side by side on the glider.

    Same plant (:func:`asap.models.glider`, RK4 with 10 substeps per sample), horizon
    (3 s), sample (0.1 s), tracking cost (the study's ``Q``, ``P`` and reference), input
    bounds and initial state, in this process, one scenario after the other (see
    :data:`BASELINE_SCENARIOS`). The control weights differ, each the one its
    controller was tuned with (SAC's ``R`` weighs an action in eq. (10), the NMPC's
    the control in its objective). Per-step times: SAC's compiled cycle called from
    Python (:func:`asap.simulate`'s loop), the NMPC's estimator update and IPOPT solve
    (:func:`asap.baselines.run_nmpc`).

    ``order`` is SAC's (2, the paper's controller; 1 only to test this quickly).

    Returns
    -------
    dict
        The scenarios, and at the top level those of ``true-params`` (or the first
        run): ``nmpc_step_ms_median``, ``sac_step_ms_median``, ``nmpc_rmse_m``,
        ``sac_rmse_m``, their p95s, ``speedup`` and ``goal_met``.
    """
    from asap.adaptive import AdaptiveSAC
    from asap.baselines import NMPC, run_nmpc
    from asap.simulation import simulate
    from asap.studies.common import default_estimator, make_sac
    from asap.studies.glider import EXAMPLE_RATE_LIMITS, glider_config, glider_spec

    unknown = set(scenarios) - set(BASELINE_SCENARIOS)
    if unknown or not scenarios:
        raise ValueError(f"scenarios must be a non-empty subset of {BASELINE_SCENARIOS}, "
                         f"got {list(scenarios)}")
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    spec = glider_spec()
    config = glider_config(duration=float(duration))
    plant = spec.plant
    theta_star = spec.theta_star
    x0 = np.asarray(config.x0)
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    sac = make_sac(spec, config, order)
    rows = []
    for name in scenarios:
        if progress is not None:
            progress(f"baseline: {name}, {duration:g} s")
        rates = EXAMPLE_RATE_LIMITS if name == "rate-limited" else None
        adaptive = name == "adaptive"
        theta0 = (1.0 + zeta) * theta_star if adaptive else theta_star
        load_before = load_average()
        nmpc = NMPC(plant, spec.cost, config.horizon, config.ts, rate_limits=rates)
        n_res = run_nmpc(
            plant, nmpc, x0, config.duration, theta0=theta0, rate_limits=rates,
            estimator=default_estimator(plant, config) if adaptive else None,
            substeps=config.substeps,
        )
        controller = AdaptiveSAC(sac, default_estimator(plant, config)) if adaptive else sac
        s_res = simulate(
            plant, controller, x0, config.duration, substeps=config.substeps, theta=theta0,
            rate_limits=rates,
        )
        n_sum = _controller_summary(n_res, spec, config.ts)
        n_sum["solve_success_fraction"] = float(np.mean(n_res.info["success"]))
        n_sum["iterations_median"] = float(np.median(n_res.info["iterations"]))
        s_sum = _controller_summary(s_res, spec, config.ts)
        speedup = n_sum["step_ms_median"] / s_sum["step_ms_median"]
        ratio = s_sum["rmse_m"] / n_sum["rmse_m"] if n_sum["rmse_m"] > 0 else math.inf
        rows.append({
            "scenario": name,
            "duration_s": float(config.duration),
            "steps": int(n_res.control.shape[0]),
            "rate_limits": None if rates is None else dict(zip(plant.input_names,
                                                                map(float, rates), strict=True)),
            "nmpc_rate_constraints": rates is not None,
            "initial_parameter_error": float(zeta) if adaptive else 0.0,
            "nmpc": n_sum,
            "sac": s_sum,
            "speedup": float(speedup),
            "rmse_ratio_sac_over_nmpc": float(ratio) if math.isfinite(ratio) else None,
            "goal_met": bool(speedup >= TARGETS["nmpc_speedup"]
                             and ratio <= TARGETS["rmse_ratio_sac_over_nmpc"]),
            "load_average_before": load_before,
            "load_average_after": load_average(),
        })
    head = next((r for r in rows if r["scenario"] == "true-params"), rows[0])
    return {
        "scenario": head["scenario"],
        "duration_s": float(config.duration),
        "nmpc_step_ms_median": head["nmpc"]["step_ms_median"],
        "nmpc_step_ms_p95": head["nmpc"]["step_ms_p95"],
        "sac_step_ms_median": head["sac"]["step_ms_median"],
        "sac_step_ms_p95": head["sac"]["step_ms_p95"],
        "nmpc_rmse_m": head["nmpc"]["rmse_m"],
        "sac_rmse_m": head["sac"]["rmse_m"],
        "speedup": head["speedup"],
        "rmse_ratio_sac_over_nmpc": head["rmse_ratio_sac_over_nmpc"],
        "goal": (f"SAC at least {TARGETS['nmpc_speedup']:g} x faster per step at most "
                 f"{TARGETS['rmse_ratio_sac_over_nmpc']:g} x the NMPC's position RMSE"),
        "goal_met": head["goal_met"],
        "goal_met_all_scenarios": all(r["goal_met"] for r in rows),
        "settings": {
            "horizon_s": float(config.horizon),
            "ts": float(config.ts),
            "plant_substeps": int(config.substeps),
            "x0": [float(v) for v in x0],
            "sac": {"order": int(order), "R_diag": list(config.R_diag), "nominal": config.nominal,
                    "timing": "compiled cycle called from Python per sample"},
            "nmpc": {"R": "identity", "transcription": "RK4 multiple shooting, one step per "
                     "interval", "solver": "IPOPT (CasADi), primal-dual warm start",
                     "timing": "estimator update + NLP set-up + IPOPT solve per sample"},
        },
        "scenarios": rows,
    }


def format_baseline(baseline: dict) -> str:
    """The baseline's scenarios as a text table."""
    lines = [f"NMPC baseline on the glider, {baseline['duration_s']:g} s per scenario",
             f"{'scenario':13} {'ctrl':5} {'median ms':>9} {'p95 ms':>8} {'RMSE m':>7} "
             f"{'m0 rev/100s':>11} {'speed-up':>8} {'RMSE x':>6} {'goal':>5}"]
    for r in baseline["scenarios"]:
        for c in ("nmpc", "sac"):
            s = r[c]
            ratio = r["rmse_ratio_sac_over_nmpc"]
            tail = (f" {r['speedup']:>8.0f} {math.nan if ratio is None else ratio:>6.2f} "
                    f"{str(r['goal_met']):>5}") if c == "sac" else ""
            lines.append(
                f"{r['scenario']:13} {c:5} {s['step_ms_median']:>9.3f} {s['step_ms_p95']:>8.3f} "
                f"{s['rmse_m']:>7.3f} {s['m0_reversals_per_100s']:>11.0f}{tail}"
            )
    return "\n".join(lines)


# ---------------------------------------------------------------------- targets
def evaluate_targets(cycles: list[dict], scaling: dict | None,
                     baseline: dict | None = None) -> list[dict]:
    """Each target of issue 6 with what was measured and whether it is met
    (``met`` is ``None`` where the measurement was not made)."""

    def target(name, description, limit, measured, unit, higher_is_better=False):
        met = None if measured is None else bool(
            measured >= limit if higher_is_better else measured <= limit
        )
        return {"name": name, "description": description, "limit": limit, "unit": unit,
                "measured": measured, "met": met}

    def find(system, order, adaptive, horizon):
        return next((r for r in cycles if r["system"] == system and r["order"] == order
                     and r["adaptive"] == adaptive and math.isclose(r["horizon_s"], horizon)),
                    None)

    glider = find("glider", 2, True, 3.0)
    fish = [r for r in cycles if r["system"] == "fish" and math.isclose(r["horizon_s"], 10.0)]
    out = [
        target("glider_sac2_adaptive_median_ms",
               "second-order adaptive glider cycle (T = 3 s), median",
               TARGETS["glider_sac2_adaptive_median_ms"],
               None if glider is None else glider["median_ms"], "ms"),
        target("fish_cycle_median_ms",
               "every fish cycle (T = 10 s, both orders, adaptive or not), worst median",
               TARGETS["fish_cycle_median_ms"],
               max((r["median_ms"] for r in fish), default=None), "ms"),
        target("compile_s", "compile time of every configuration, worst",
               TARGETS["compile_s"], max((r["compile_s"] for r in cycles), default=None), "s"),
        target("horizon_linearity_max_relative_residual",
               "cycle time linear in the horizon steps: largest relative residual of the line",
               TARGETS["horizon_linearity_max_relative_residual"],
               None if scaling is None else scaling["fit"]["max_relative_residual"], "fraction"),
    ]
    if baseline is not None:
        out += [
            target("nmpc_speedup", "NMPC median step / SAC median step (true parameters)",
                   TARGETS["nmpc_speedup"], baseline["speedup"], "x", higher_is_better=True),
            target("rmse_ratio_sac_over_nmpc",
                   "SAC position RMSE / NMPC position RMSE (true parameters)",
                   TARGETS["rmse_ratio_sac_over_nmpc"], baseline["rmse_ratio_sac_over_nmpc"],
                   "x"),
        ]
    return out


# ---------------------------------------------------------------------- the command
def run_bench(
    json_path: str | os.PathLike | None = None,
    *,
    systems: Sequence[str] = SYSTEMS,
    orders: Sequence[int] = (1, 2),
    quick: bool = False,
    cycles: int | None = None,
    studies: bool = False,
    baseline: str | None = None,
    duration: float | None = None,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """Everything ``asap bench`` measures; prints as it goes and writes ``json_path``.

    Parameters
    ----------
    json_path:
        Where to write the results (atomically), or ``None``.
    systems:
        Which of :data:`SYSTEMS`; one whose study is not importable yet is skipped and
        named in ``systems_skipped``.
    orders:
        SAC orders (each timed adaptive and not).
    quick:
        For tests and CI, not for reporting: :data:`QUICK_CYCLES` cycles, compiled
        with :data:`QUICK_COMPILER_OPTIONS`, the growth measured on three short horizons
        of the cheapest configuration (lowest order, non-adaptive) and studies (if
        asked for) in their quick versions.
    cycles:
        Timed cycles per configuration (default :data:`CYCLES`, or :data:`QUICK_CYCLES`).
    studies:
        Also run each system's whole study (minutes) and record its wall time.
    baseline:
        ``"nmpc"``: also run :func:`run_baseline`.
    duration:
        Length (s) of each baseline scenario (default :data:`BASELINE_DURATION`).
    progress:
        Print what is being measured.
    command:
        The command line, recorded in the results.
    """
    if baseline not in (None, "nmpc"):
        raise ValueError(f"baseline must be 'nmpc' or None, got {baseline!r}")
    if duration is not None and baseline is None:
        raise ValueError("duration is the length of the baseline's scenarios: give baseline='nmpc'")
    systems = list(dict.fromkeys(systems))
    for name in systems:
        if name not in SYSTEMS:
            raise ValueError(f"systems must be among {SYSTEMS}, got {name!r}")
    if not systems:
        raise ValueError("systems must not be empty")
    orders = list(dict.fromkeys(int(o) for o in orders))
    if not orders or any(o not in (1, 2) for o in orders):
        raise ValueError(f"orders must be a non-empty subset of (1, 2), got {orders}")
    if cycles is None:
        cycles = QUICK_CYCLES if quick else CYCLES
    if not isinstance(cycles, int) or cycles < 1:
        raise ValueError(f"cycles must be a positive integer, got {cycles!r}")

    def say(text: str) -> None:
        if progress:
            print(f"[bench] {text}", file=sys.stderr, flush=True)

    started = time.time()
    machine_start = machine_info()
    loaded, skipped = [], {}
    for name in systems:
        try:
            loaded.append(load_system(name))
        except ImportError as exc:
            skipped[name] = f"not measured: {exc}"
            say(f"{name} skipped ({exc})")
    if not loaded:
        raise ValueError(f"none of the systems {systems} is available: {skipped}")

    extra = QUICK_COMPILER_OPTIONS if quick else None
    cycles_rows: list[dict] = []
    for bench in loaded:
        cycles_rows += measure_configurations(bench, orders, cycles=cycles, progress=say,
                                              extra_compiler_options=extra)

    # growth with the horizon, on the first system: the hardest configuration measured
    # (the target's, second-order adaptive); --quick takes the cheapest to compile
    scale_sys = loaded[0]
    scale_order, scale_adaptive = (min(orders), False) if quick else (max(orders), True)
    horizons = (QUICK_SCALING_HORIZONS if quick else SCALING_HORIZONS)[scale_sys.name]
    scale_rows = []
    for h in horizons:
        row = next((r for r in cycles_rows if r["system"] == scale_sys.name
                    and r["order"] == scale_order and r["adaptive"] == scale_adaptive
                    and math.isclose(r["horizon_s"], h)), None)
        if row is None:
            row = measure_configurations(scale_sys, [scale_order], [scale_adaptive],
                                         cycles=cycles, horizon=h, progress=say,
                                         extra_compiler_options=extra)[0]
        scale_rows.append(row)
    scaling = horizon_scaling(scale_rows)

    studies_out: dict[str, Any] = {"run": False, "note": "not run: give --studies (minutes)"}
    if studies:
        say("whole studies (this takes minutes)")
        studies_out = run_studies(loaded, quick=quick)

    baseline_out = None
    if baseline == "nmpc":
        baseline_out = run_baseline(
            BASELINE_DURATION if duration is None else duration, progress=say
        )

    targets = evaluate_targets(cycles_rows, scaling, baseline_out)
    from asap import __version__

    results: dict[str, Any] = {
        "asap_version": __version__,
        "command": command,
        "created_unix": started,
        "wall_s": time.time() - started,
        "quick": bool(quick),
        "machine": machine_start,
        "cpu_runtime": cpu_configuration(),
        "compilation_cache": "off while compiling the timed cycles",
        "machine_at_end": machine_info(),
        "method": {
            "cycles_timed": cycles,
            "warmup_cycles": WARMUP_CYCLES,
            "timing": "each call of the compiled cycle from Python, to block_until_ready, "
                      "in closed loop on the study's plant from the study's initial state "
                      "with the true parameters (plant integration not timed); dispatch_ms: "
                      "the same call of a program that computes nothing",
            "compile": "trace + lower + XLA compile of the cycle, with the study's XLA options"
                       + (f" and {QUICK_COMPILER_OPTIONS} (--quick: the numbers check the "
                          "machinery, they are not the benchmark)" if quick else ""),
            "prediction": f"controller's RK4 rollout vs. the same at dt/{FINE_FACTOR}, under "
                          "the committed controls, at the middle timed sample",
        },
        "cycles": cycles_rows,
        "horizon_scaling": scaling,
        "studies": studies_out,
        "systems_skipped": skipped,
        "targets": targets,
        "targets_met": {t["name"]: t["met"] for t in targets},
    }
    if baseline_out is not None:
        results["baseline"] = baseline_out
    if json_path is not None:
        write_json(json_path, json_ready(results))
    return results


def json_ready(value):
    """Plain JSON types, non-finite floats as ``None`` (JSON has no NaN)."""
    if isinstance(value, Mapping):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def _format_cpu_runtime(cpu: dict | None) -> str:
    """One line on the XLA CPU runtime the cycles ran under (:mod:`asap.compilation`)."""
    if not cpu:
        return "XLA CPU runtime: not recorded"
    loops = {True: f"on (loops under {cpu.get('small_loop_bytes')} bytes)", False: "off",
             None: "n/a (not the CPU)"}[cpu.get("single_kernel_loops")]
    dispatch = {True: "synchronous", False: "asynchronous", None: "not recorded"}[
        cpu.get("synchronous_dispatch")]
    return (f"XLA CPU runtime: {cpu.get('threads')} thread(s) in its pool "
            f"({cpu.get('threads_from')}), single-kernel loops {loops}, {dispatch} dispatch")


def format_report(results: dict) -> str:
    """The printed report of :func:`run_bench`."""
    m = results["machine"]
    lines = [
        f"asap bench: {m.get('cpus')} CPUs ({m.get('cpu_model') or 'unknown CPU'}), load "
        f"average {m['load_average_1_5_15']} at start, "
        f"{results['machine_at_end']['load_average_1_5_15']} at end; "
        f"{results['method']['cycles_timed']} timed cycles per configuration",
        _format_cpu_runtime(results.get("cpu_runtime")),
        *(["--quick: compiled without XLA's backend optimisation; these numbers check the "
           "machinery, they are not the benchmark"] if results["quick"] else []),
        "",
        format_cycles(results["cycles"]),
        "",
    ]
    for name, why in results["systems_skipped"].items():
        lines.append(f"{name}: {why}")
    s = results["horizon_scaling"]
    f = s["fit"]
    lines += [
        f"growth with the horizon ({s['system']}, order {s['order']}, "
        f"{'adaptive' if s['adaptive'] else 'non-adaptive'}): "
        + ", ".join(f"{p['horizon_steps']} steps {p['median_ms']:.3f} ms" for p in s["points"]),
        f"  line: {f['intercept_ms']:.3f} ms + {f['slope_us_per_step']:.2f} us/step, "
        f"R^2 {f['r2']:.3f}, largest relative residual {f['max_relative_residual']:.1%} "
        f"({'linear' if s['linear'] else 'not linear'} by {s['criterion']})",
        f"  line of the fastest cycles: {s['fit_of_min']['intercept_ms']:.3f} ms + "
        f"{s['fit_of_min']['slope_us_per_step']:.2f} us/step, largest relative residual "
        f"{s['fit_of_min']['max_relative_residual']:.1%}",
    ]
    st = results["studies"]
    if not st.get("run"):
        lines.append(f"whole studies: {st.get('note')}")
    else:
        for name, v in st.items():
            if isinstance(v, dict):
                lines.append(f"whole study {name}: "
                             + (f"{v['wall_s']:.1f} s wall ({v['runs']} runs of "
                                f"{v['duration_s']} s)" if v.get("run") else v.get("note", "")))
    if "baseline" in results:
        lines += ["", format_baseline(results["baseline"])]
    lines += ["", "targets:"]
    for t in results["targets"]:
        verdict = {True: "met", False: "NOT met", None: "not measured"}[t["met"]]
        measured = "-" if t["measured"] is None else f"{t['measured']:.4g}"
        cmp = ">=" if t["name"] == "nmpc_speedup" else "<="
        lines.append(f"  {t['description']}: {measured} {t['unit']} ({cmp} {t['limit']:g}): "
                     f"{verdict}")
    return "\n".join(lines)


__all__ = [
    "BASELINE_DURATION",
    "BASELINE_SCENARIOS",
    "SYSTEMS",
    "TARGETS",
    "MappedSAC",
    "compile_cycle",
    "cycle_row",
    "dispatch_floor",
    "evaluate_targets",
    "format_baseline",
    "format_cycles",
    "format_report",
    "horizon_scaling",
    "json_ready",
    "linear_fit",
    "load_system",
    "machine_info",
    "measure_configurations",
    "prediction_accuracy",
    "run_baseline",
    "run_bench",
    "run_studies",
    "strongly_typed",
    "study_controller",
    "time_closed_loop",
]
