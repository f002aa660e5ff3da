"""What the parameter-error studies (glider, fish) share: one configuration, one runner,
one set of metrics and one set of output files.

A study compares three controllers on the true plant, for each initial parameter error:

* **adaptive**: :class:`~asap.AdaptiveSAC`, discrete RLS (15)-(17) from
  ``theta(0) = (1 + zeta) theta*`` (Fig. 2);
* **non-adaptive**: SAC with the same wrong parameters, never updated;
* **oracle**: SAC with the true parameters ``theta*`` (one run: it has no error to vary).

Errors are *uniform* (every parameter scaled by ``1 + zeta``, the paper's
``(1 +- zeta) theta*``) or *mixed* (each parameter off by ``zeta`` in a random
direction, one fixed pattern per seed).

All runs of one SAC order go through **one** compiled closed loop
(:class:`VariantController`: the adaptive loop with a per-run switch that freezes the
estimate for the non-adaptive and oracle runs), batched with
:func:`~asap.simulate_batch`. Compiling the closed loop costs more than simulating a
quick study, so one program per order, not one per variant, is what keeps the study
inside its time budget.

Outputs (all written atomically: a file is complete or absent): ``metrics.json`` (a
list of runs), ``metrics.csv``, ``summary.md``, ``config.json``, figures in PNG and
SVG, and the uniform-error runs as ``runs/*.npz`` (:meth:`~asap.SimulationResult.load`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._io import write_json, write_text
from asap.adaptive import AdaptiveCycleInfo, AdaptiveSAC, AdaptiveState
from asap.compilation import COMPILER_OPTIONS
from asap.controller import SAC
from asap.cost import Cost
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.simulation import SimulationResult, as_rate_limits, simulate_batch
from asap.system import System

VARIANTS = ("adaptive", "non-adaptive", "oracle")


# ---------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class StudyConfig:
    """Everything a parameter-error study runs with (written to ``config.json``).

    Attributes
    ----------
    study:
        Name of the study (``"glider"``, ``"fish"``).
    horizon, ts:
        SAC prediction horizon ``T`` and sampling period (s).
    duration:
        Length of every run (s).
    settle_time:
        ``rmse_position_after_settle_m`` is taken over ``t >= settle_time`` (s);
        ``rmse_position_after_100s_m`` always over ``t > 100 s`` (null for shorter runs).
    Q_diag, P_diag:
        Diagonals of the running and terminal weights of the cost ``J_1``.
    R_diag:
        Diagonal of the control weight R of eq. (10).
    nominal:
        SAC's default control between actions: ``"last"``, ``"zero"`` or a vector.
    x0:
        Initial state of every run.
    p0:
        ``P(0) = p0 I`` of the discrete RLS (15)-(17).
    zetas:
        Relative initial parameter errors (``+0.5`` is +50 %).
    seeds:
        Mixed-sign patterns per zeta (seeds ``0 .. seeds - 1``).
    seed_base:
        Entropy mixed with each seed, so that the patterns are fixed and repeatable.
    orders:
        SAC orders to run (2: the paper's second-order SAC; 1: first order).
    rate_limits:
        Largest input rates (units/s, input order), or ``None`` for instant actuators.
    substeps:
        RK4 steps per sample for the plant.
    steps_per_sample:
        SAC's prediction steps per sample (its RK4 step is ``ts / steps_per_sample``).
    max_duration, backtracks, tau_window, tau_exponent:
        SAC's action search (see :class:`~asap.SAC`); ``max_duration`` and
        ``tau_window`` in s, ``None`` for SAC's defaults.
    filter_pole, filter_hold:
        The regression filters ``s/(s+a)`` and ``1/(s+a)``, and how the sampled signals
        are held between samples (:class:`~asap.estimation.OnlineEstimator`).
    divergence_bound:
        A run counts as diverged if it stopped on a non-finite value or its position
        error ever exceeded this (m).
    chunks:
        Pieces each batch is simulated in (progress-bar granularity).
    workers:
        Threads that simulate equal parts of each batch (default: the CPU count, at
        most 4); the results do not depend on it beyond round-off.
    compiler_options:
        XLA options for the closed loop; default
        :data:`asap.compilation.COMPILER_OPTIONS` (see there why).
    quick:
        Whether this is the short (CI) version.
    """

    study: str
    horizon: float
    ts: float
    duration: float
    settle_time: float
    Q_diag: tuple[float, ...]
    P_diag: tuple[float, ...]
    R_diag: tuple[float, ...]
    nominal: str | tuple[float, ...]
    x0: tuple[float, ...]
    p0: float
    zetas: tuple[float, ...]
    seeds: int
    seed_base: int = 20240601
    orders: tuple[int, ...] = (2,)
    rate_limits: tuple[float, ...] | None = None
    substeps: int = 10
    steps_per_sample: int = 1
    max_duration: float | None = None
    backtracks: int = 3
    tau_window: float | None = None
    tau_exponent: float = 1.6
    filter_pole: float = 1.0
    filter_hold: str = "zoh"
    divergence_bound: float = 5.0
    chunks: int = 20
    workers: int = field(default_factory=lambda: max(1, min(4, os.cpu_count() or 1)))
    compiler_options: tuple[tuple[str, Any], ...] = tuple(COMPILER_OPTIONS.items())
    quick: bool = False

    def __post_init__(self) -> None:
        if self.duration <= self.ts:
            raise ValueError(f"duration ({self.duration} s) must exceed ts ({self.ts} s)")
        if not self.zetas:
            raise ValueError("zetas must not be empty")
        if any(z <= -1.0 for z in self.zetas):
            raise ValueError(f"zetas must exceed -1 (a parameter cannot flip sign): {self.zetas}")
        if not isinstance(self.seeds, int) or self.seeds < 0:
            raise ValueError(f"seeds must be a non-negative integer, got {self.seeds!r}")
        if not self.orders or any(o not in (1, 2) for o in self.orders):
            raise ValueError(f"orders must be a non-empty subset of (1, 2), got {self.orders}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings (infinite rates as ``None``)."""
        out = dataclasses.asdict(self)
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        if self.rate_limits is not None:
            out["rate_limits"] = [r if math.isfinite(r) else None for r in self.rate_limits]
        out["compiler_options"] = dict(self.compiler_options)
        return out


DEFAULT_CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "asap" / "xla"
"""Where the studies keep compiled closed loops between runs by default."""


def enable_compilation_cache(cache_dir: str | os.PathLike | None) -> str | None:
    """Keep compiled programs on disk (JAX's persistent cache) so that a second run of a
    study skips most of its compile time. Does nothing when ``cache_dir`` is ``None``
    or a cache is already configured; returns the cache folder in use."""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return str(current)
    if cache_dir is None:
        return None
    path = Path(cache_dir)
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return str(path)


# ---------------------------------------------------------------------- one study's model
@dataclass(frozen=True, eq=False)
class StudySpec:
    """The system-specific half of a study: model, cost, labels and discussion.

    Attributes
    ----------
    name:
        ``"glider"`` or ``"fish"`` (the ``system`` key of the metrics).
    plant:
        The true system; its ``params`` are ``theta*``. It need not be control-affine
        when ``model`` is given (a plant built with ``check=False``).
    cost:
        The cost ``J_1`` of the study (its reference defines the tracking error).
    position:
        Indices of the two position states (the tracking error is their distance).
    position_labels:
        Axis labels of the two positions.
    invert_vertical:
        Draw the second position downwards (depth).
    equal_axes:
        Draw the paths with equal scales on both axes (the fish's circle).
    param_groups:
        ``(title, indices)`` of the parameter panels of the estimation figure.
    choices:
        Markdown: what the study chose where the paper is silent, and why.
    discussion:
        Optional ``discussion(runs, config) -> markdown`` for the summary.
    estimator:
        Optional ``estimator(config) -> OnlineEstimator``; default: every parameter
        unknown, one RLS per state equation (the paper's (27)-(29)).
    model:
        The system SAC predicts with and the estimator parameterises (control-affine,
        linear in the parameters, same states, inputs and parameters as ``plant``);
        default ``plant``. The fish's model is affine in its virtual inputs, while its
        plant can only realise the reachable ones.
    input_map:
        Optional jittable ``input_map(u) -> u``: the actuator, what the plant can
        realise of a command (the fish's projection onto its reachable inputs). The
        closed loop applies it to every command (:class:`VariantController`), so the
        plant receives, the estimator regresses on and SAC's committed plan holds the
        realised input; ``info["requested_control"]`` keeps the command. It should be
        idempotent (a realisable input passes unchanged).
    focus_zetas:
        The error magnitudes the parameter and control figures show (the paper's Fig. 4
        is at 50 %, its Fig. 6 at 90 %).
    figure_numbers:
        The paper's numbers of the path and parameter figures, used in the file names
        (``fig3_paths_*``, ``fig4_parameter_errors_*`` for the glider).
    oracle_starts:
        ``(name, x0)`` pairs: extra oracle runs from other initial states, in the same
        compiled batch, reported apart (``oracle_starts.json`` and a summary table, not
        in ``metrics.json``): how much the oracle's tracking depends on its start.
    extra_metrics:
        Optional ``extra_metrics(result) -> dict``: system-specific columns of a run's
        metrics row.
    extra_figures:
        Optional ``extra_figures(spec, config, records, controller, out)``: more
        figures, written next to the common ones; returns their file stems.
    expectation:
        Optional ``expectation(facts, controller, rows) -> (markdown, verdicts)``, the
        paper's claim measured; default :func:`expectation_check` (the glider's, at
        +-50 %), titled by ``expectation_title``.
    """

    name: str
    plant: System
    cost: Cost
    position: tuple[int, int]
    position_labels: tuple[str, str]
    invert_vertical: bool
    param_groups: tuple[tuple[str, tuple[int, ...]], ...]
    equal_axes: bool = False
    choices: str = ""
    discussion: Callable[[list[dict], StudyConfig], str] | None = None
    estimator: Callable[[StudyConfig], OnlineEstimator] | None = None
    model: System | None = None
    input_map: Callable[[jax.Array], jax.Array] | None = None
    focus_zetas: tuple[float, ...] = (0.5,)
    figure_numbers: tuple[int, int] = (3, 4)
    oracle_starts: tuple[tuple[str, tuple[float, ...]], ...] = ()
    extra_metrics: Callable[[SimulationResult], dict[str, Any]] | None = None
    extra_figures: Callable[..., list[str]] | None = None
    expectation: Callable[[list[dict], str, list[dict]], tuple[str, dict]] | None = None
    expectation_title: str = (
        "Expectation at +-50 % (adaptive within 1.5 x oracle, non-adaptive at least 2 x oracle)"
    )

    def __post_init__(self) -> None:
        m = self.model
        if m is not None and (
            m.n_states != self.plant.n_states or m.n_inputs != self.plant.n_inputs
            or m.n_params != self.plant.n_params
        ):
            raise ValueError(
                f"model ({m.n_states} states, {m.n_inputs} inputs, {m.n_params} params) must "
                f"match plant ({self.plant.n_states}, {self.plant.n_inputs}, "
                f"{self.plant.n_params})"
            )
        if self.input_map is not None and not callable(self.input_map):
            raise TypeError(f"input_map must be callable, got {self.input_map!r}")
        for name, x0 in self.oracle_starts:
            if len(x0) != self.plant.n_states:
                raise ValueError(
                    f"oracle_starts: start {name!r} has {len(x0)} states, the plant "
                    f"{self.plant.n_states}"
                )

    @property
    def theta_star(self) -> np.ndarray:
        return np.asarray(self.plant.params, dtype=np.float64)

    @property
    def controller_model(self) -> System:
        """What SAC predicts with: ``model``, or the plant itself."""
        return self.plant if self.model is None else self.model


def default_estimator(plant: System, config: StudyConfig) -> OnlineEstimator:
    """Every parameter unknown, one discrete RLS (15)-(17) per state equation."""
    lp = LinearParameterisation(plant)
    rls = DiscreteRLS(lp.n_unknown, p0=config.p0)
    return OnlineEstimator(lp, rls, ts=config.ts, pole=config.filter_pole, hold=config.filter_hold)


def study_config(
    study: str,
    *,
    quick: bool,
    seeds: int | None,
    duration: float | None,
    full_duration: float,
    quick_duration: float,
    quick_seeds: int,
    settle_time: float,
    zetas: Sequence[float],
    orders: Sequence[int],
    overrides: dict[str, Any],
    **fields: Any,
) -> StudyConfig:
    """What every study's configuration shares: full or quick length and seeds (10 mixed
    patterns by default), settling time at most half a run, chunks, then ``overrides``
    (any :class:`StudyConfig` field). ``fields`` are the study's own settings."""
    if seeds is None:
        seeds = quick_seeds if quick else 10
    if duration is None:
        duration = quick_duration if quick else full_duration
    config = StudyConfig(
        study=study,
        duration=float(duration),
        settle_time=min(settle_time, 0.5 * float(duration)),
        zetas=tuple(float(z) for z in zetas),
        seeds=int(seeds),
        orders=tuple(int(o) for o in orders),
        chunks=8 if quick else 20,
        quick=bool(quick),
        **fields,
    )
    return dataclasses.replace(config, **overrides) if overrides else config


def make_sac(spec: StudySpec, config: StudyConfig, order: int) -> SAC:
    """The SAC controller of the study (its model: ``spec.controller_model``)."""
    nominal = config.nominal if isinstance(config.nominal, str) else np.asarray(config.nominal)
    kwargs: dict[str, Any] = {}
    if config.max_duration is not None:
        kwargs["max_duration"] = config.max_duration
    if config.tau_window is not None:
        kwargs["tau_window"] = config.tau_window
    return SAC(
        spec.controller_model,
        spec.cost,
        config.horizon,
        config.ts,
        order=order,
        R=np.diag(config.R_diag),
        nominal=nominal,
        steps_per_sample=config.steps_per_sample,
        backtracks=config.backtracks,
        tau_exponent=config.tau_exponent,
        **kwargs,
    )


# ---------------------------------------------------------------------- the controllers
MappedCycleInfo = NamedTuple(  # noqa: UP014 - the fields are AdaptiveCycleInfo's plus one
    "MappedCycleInfo",
    [(name, Any) for name in AdaptiveCycleInfo._fields] + [("requested_control", Any)],
)
MappedCycleInfo.__doc__ = (
    "AdaptiveCycleInfo plus ``requested_control``: SAC's command before the input map."
)


class VariantState(NamedTuple):
    """The adaptive loop's state plus whether this run adapts."""

    inner: Any  # asap.adaptive.AdaptiveState
    adapt: jax.Array  # () bool


class VariantController:
    """The adaptive loop of Fig. 2 with a per-run switch for the estimate.

    With ``adapt=True`` a cycle is :meth:`asap.AdaptiveSAC.cycle`: the estimator
    processes the sample and SAC predicts with the new estimate (certainty
    equivalence). With ``adapt=False`` the estimator still runs (so all runs share
    one program) but SAC keeps its initial parameters: the non-adaptive controller, or
    the oracle when those are ``theta*``. The tests check both against
    :class:`~asap.AdaptiveSAC` and :class:`~asap.SAC` run alone.

    ``input_map`` (optional, see :class:`StudySpec`) is the actuator: the command SAC
    chose is mapped to what the plant can realise; that is what this cycle returns,
    what the estimator regresses on next cycle (``last_control``) and what SAC's
    committed plan holds from now on (so its next predictions assume the inputs that
    will really act). The command itself is kept as ``info.requested_control``.
    """

    def __init__(
        self, adaptive: AdaptiveSAC, input_map: Callable[[jax.Array], jax.Array] | None = None
    ) -> None:
        if not isinstance(adaptive, AdaptiveSAC):
            raise TypeError(f"adaptive must be an AdaptiveSAC, got {type(adaptive).__name__}")
        if input_map is not None and not callable(input_map):
            raise TypeError(f"input_map must be callable, got {input_map!r}")
        self.adaptive = adaptive
        self.input_map = input_map

    @property
    def system(self) -> System:
        return self.adaptive.system

    @property
    def cost(self) -> Cost:
        return self.adaptive.cost

    @property
    def ts(self) -> float:
        return self.adaptive.ts

    def init_state(self, theta=None, adapt: bool = True) -> VariantState:
        return VariantState(self.adaptive.init_state(theta), jnp.asarray(bool(adapt)))

    def cycle(self, state: VariantState, t, x):
        a = self.adaptive
        inner = state.inner
        est = a.estimator.update(inner.estimator, x, inner.controller.last_control)
        theta = jnp.where(state.adapt, a.estimator.estimate(est), inner.controller.theta)
        cstate, u, info = a.controller.cycle(inner.controller._replace(theta=theta), t, x)
        extra = {}
        if self.input_map is not None:
            extra["requested_control"] = u
            u = self.input_map(u)
            cstate = cstate._replace(
                last_control=u, planned=jax.vmap(self.input_map)(cstate.planned)
            )
        fields = dict(
            **info._asdict(),
            theta=theta,
            prediction_error=est.eps,
            excitation=a.estimator.excitation(est),
            estimation_skipped=est.skipped,
        )
        full = MappedCycleInfo(**fields, **extra) if extra else AdaptiveCycleInfo(**fields)
        return VariantState(AdaptiveState(cstate, est), state.adapt), u, full

    def with_applied_control(self, state: VariantState, u) -> VariantState:
        """The actuator's real position (rate limits): the estimator regresses on it."""
        inner = state.inner
        return state._replace(
            inner=inner._replace(controller=inner.controller._replace(last_control=u))
        )


# ---------------------------------------------------------------------- the cases
@dataclass(frozen=True)
class Case:
    """One run of a study: which controller starts from which parameters."""

    variant: str
    zeta: float
    seed: int | None  # None: uniform error (or the oracle)
    theta0: np.ndarray = field(repr=False)
    start: str | None = None  # an oracle run from another initial state (oracle_starts)
    x0: np.ndarray | None = field(default=None, repr=False)  # None: config.x0

    @property
    def pattern(self) -> str:
        if self.variant == "oracle":
            return "none"
        return "uniform" if self.seed is None else "mixed"

    @property
    def label(self) -> str:
        if self.start is not None:
            return f"oracle_start_{self.start}"
        if self.variant == "oracle":
            return "oracle"
        tail = "uniform" if self.seed is None else f"seed{self.seed}"
        return f"{self.variant}_{zeta_label(self.zeta)}_{tail}"


def zeta_label(zeta: float) -> str:
    """``+50%`` style, for labels and file names (``p50``/``m50`` there)."""
    return f"{zeta * 100:+.0f}%"


def file_label(zeta: float) -> str:
    return ("p" if zeta >= 0 else "m") + f"{abs(zeta) * 100:.0f}"


def sign_pattern(p: int, seed: int, seed_base: int) -> np.ndarray:
    """The fixed random directions of mixed-sign pattern ``seed`` (``+-1`` each)."""
    rng = np.random.default_rng([seed_base, seed])
    return rng.choice(np.array([-1.0, 1.0]), size=p)


def make_cases(theta_star: np.ndarray, config: StudyConfig) -> list[Case]:
    """Oracle, then for each zeta the uniform and mixed errors, adaptive and not.

    Mixed pattern ``s`` at ``zeta`` is ``theta*_j (1 + zeta sign_j)``: the patterns
    at ``+zeta`` and ``-zeta`` of one seed are mirror images.
    """
    theta_star = np.asarray(theta_star, dtype=np.float64)
    cases = [Case("oracle", 0.0, None, theta_star.copy())]
    for zeta in config.zetas:
        errors = [(None, np.ones_like(theta_star))] + [
            (s, sign_pattern(theta_star.size, s, config.seed_base)) for s in range(config.seeds)
        ]
        for seed, signs in errors:
            theta0 = theta_star * (1.0 + zeta * signs)
            for variant in ("adaptive", "non-adaptive"):
                cases.append(Case(variant, float(zeta), seed, theta0))
    return cases


def start_cases(spec: StudySpec) -> list[Case]:
    """The oracle from each of ``spec.oracle_starts`` (reported apart from the study)."""
    theta_star = spec.theta_star
    return [
        Case("oracle", 0.0, None, theta_star.copy(), start=name,
             x0=np.asarray(x0, dtype=np.float64))
        for name, x0 in spec.oracle_starts
    ]


# ---------------------------------------------------------------------- running
@dataclass
class BatchRecord:
    """One compiled batch: its results and what it cost."""

    order: int
    cases: list[Case]
    results: list[SimulationResult]
    wall_s: float
    run_s: float

    @property
    def compile_s(self) -> float:
        return self.wall_s - self.run_s


def run_order(
    spec: StudySpec,
    config: StudyConfig,
    order: int,
    cases: Sequence[Case],
    progress: Callable[[int], None] | None = None,
    cache: dict | None = None,
) -> BatchRecord:
    """All cases of one SAC order in one compiled, batched closed loop.

    ``cache``: a dict kept between calls with the same ``spec``, ``config`` and
    ``order``, where the controller and the compiled closed loops are kept
    (``programs`` of :func:`~asap.simulate_batch`): later batches of the same size
    skip building, tracing and compiling (:mod:`asap.sweep`).
    """
    controller = None if cache is None else cache.get("controller")
    if controller is None:
        sac = make_sac(spec, config, order)
        estimator = (
            spec.estimator(config) if spec.estimator is not None else default_estimator(
                spec.controller_model, config
            )
        )
        controller = VariantController(AdaptiveSAC(sac, estimator), input_map=spec.input_map)
        if cache is not None:
            cache["controller"] = controller
    states = [controller.init_state(c.theta0, adapt=c.variant == "adaptive") for c in cases]
    thetas = np.stack([c.theta0 for c in cases])
    x0s = np.stack([
        np.asarray(config.x0 if c.x0 is None else c.x0, dtype=np.float64) for c in cases
    ])
    metas = [
        {"study": config.study, "order": order, "variant": c.variant, "zeta": c.zeta,
         "seed": c.seed, "pattern": c.pattern, "label": c.label, "start": c.start}
        for c in cases
    ]
    start = time.perf_counter()
    results = simulate_batch(
        spec.plant,
        controller,
        x0s,
        config.duration,
        thetas,
        substeps=config.substeps,
        metas=metas,
        rate_limits=None if config.rate_limits is None else np.asarray(config.rate_limits),
        progress=progress if progress is not None else False,
        chunks=config.chunks,
        states=states,
        workers=config.workers,
        compiler_options=dict(config.compiler_options),
        programs=None if cache is None else cache.setdefault("programs", {}),
    )
    wall = time.perf_counter() - start
    K = results[0].control.shape[0]
    run_s = float(results[0].cycle_time[0]) * K * len(cases)
    return BatchRecord(order, list(cases), results, wall, run_s)


# ---------------------------------------------------------------------- metrics
def input_switching(
    u: np.ndarray, ts: float, lower: np.ndarray, upper: np.ndarray, names: Sequence[str],
    *, tolerance: float = 1e-3, bound_tolerance: float = 0.01,
) -> dict[str, float]:
    """How often and how far each input moves, from the applied controls ``(K, m)``.

    Per input ``name``: ``name_reversals`` (direction changes of the input: sign
    changes between successive increments larger than ``tolerance`` times its range),
    ``name_reversals_per_100s``, ``name_sign_changes`` (crossings of zero, e.g. a
    buoyancy switching between heavy and light), ``name_total_variation`` (the sum of
    ``|u_{k+1} - u_k|``, the distance the actuator travels), its rate per 100 s,
    ``name_time_at_bounds`` (fraction of samples within ``bound_tolerance`` of the
    range from a bound) and ``name_max_rate`` (largest ``|du|/ts``, units/s).
    """
    u = np.asarray(u, dtype=np.float64)
    span_s = u.shape[0] * ts
    out: dict[str, float] = {}
    for j, name in enumerate(names):
        lo, hi = float(lower[j]), float(upper[j])
        rng = hi - lo if np.isfinite(hi - lo) else max(1.0, float(np.ptp(u[:, j])))
        du = np.diff(u[:, j])
        moves = du[np.abs(du) > tolerance * rng]
        reversals = int(np.sum(np.sign(moves[1:]) != np.sign(moves[:-1])))
        signs = np.sign(u[:, j][np.abs(u[:, j]) > tolerance * rng])
        sign_changes = int(np.sum(signs[1:] != signs[:-1]))
        tv = float(np.sum(np.abs(du)))
        near = (u[:, j] >= hi - bound_tolerance * rng) | (u[:, j] <= lo + bound_tolerance * rng)
        out[f"{name}_reversals"] = reversals
        out[f"{name}_reversals_per_100s"] = reversals * 100.0 / span_s
        out[f"{name}_sign_changes"] = sign_changes
        out[f"{name}_total_variation"] = tv
        out[f"{name}_total_variation_per_100s"] = tv * 100.0 / span_s
        out[f"{name}_time_at_bounds"] = float(np.mean(near))
        out[f"{name}_max_rate"] = float(np.max(np.abs(du)) / ts) if du.size else 0.0
    return out


def position_error(result: SimulationResult, position: tuple[int, int]) -> np.ndarray:
    """Distance from the reference position at every sample, ``(K + 1,)``."""
    idx = list(position)
    e = result.state[:, idx] - result.reference[:, idx]
    return np.sqrt(np.sum(e**2, axis=1))


def run_metrics(
    spec: StudySpec, config: StudyConfig, case: Case, result: SimulationResult, order: int
) -> dict[str, Any]:
    """The metrics of one run (one row of ``metrics.json``)."""
    err = position_error(result, spec.position)
    after = result.time >= config.settle_time
    theta_star = spec.theta_star
    theta_final = np.asarray(result.info["theta"][-1])
    rel = (theta_final - theta_star) / np.abs(theta_star)
    diverged = bool(result.diverged or np.max(err) > config.divergence_bound)
    late = result.time > 100.0
    row: dict[str, Any] = {
        "system": spec.name,
        "controller": f"sac{order}",
        "variant": case.variant,
        "zeta": case.zeta,
        "seed": case.seed,
        "pattern": case.pattern,
        "rmse_position_m": float(np.sqrt(np.mean(err**2))),
        "rmse_position_after_100s_m": (
            float(np.sqrt(np.mean(err[late] ** 2))) if np.any(late) else None
        ),
        "rmse_position_after_settle_m": (
            float(np.sqrt(np.mean(err[after] ** 2))) if np.any(after) else None
        ),
        "settle_time_s": config.settle_time,
        "max_position_error_m": float(np.max(err)),
        "final_position_error_m": float(err[-1]),
        "final_param_rel_error": float(np.sqrt(np.mean(rel**2))),
        "final_param_max_rel_error": float(np.max(np.abs(rel))),
        "final_param_norm_rel_error": float(
            np.linalg.norm(theta_final - theta_star) / np.linalg.norm(theta_star)
        ),
        "initial_param_rel_error": float(
            np.sqrt(np.mean(((case.theta0 - theta_star) / np.abs(theta_star)) ** 2))
        ),
        "diverged": diverged,
        "stopped_non_finite": bool(result.diverged),
        "cycle_ms_median": float(np.median(result.cycle_time) * 1e3),
        "tracking_cost": float(result.total_cost),
        "actions_accepted_fraction": float(np.mean(result.info["accepted"])),
        "regularised_fraction": float(np.mean(result.info["regularised"])),
        "duration_s": float(result.time[-1]),
        "rate_limited": config.rate_limits is not None,
    }
    row.update(
        input_switching(
            result.control, config.ts, spec.plant.lower, spec.plant.upper,
            spec.plant.input_names,
        )
    )
    row.update({
        f"final_rel_error_{name}": float(e)
        for name, e in zip(spec.plant.param_names, rel, strict=True)
    })
    if spec.extra_metrics is not None:
        row.update(spec.extra_metrics(result))
    return row


def _finite(value):
    """JSON-safe: non-finite floats become ``None``."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def clean_rows(rows: list[dict]) -> list[dict]:
    return [{k: _finite(v) for k, v in row.items()} for row in rows]


# ---------------------------------------------------------------------- tables
def find_run(rows: list[dict], controller: str, variant: str, zeta: float | None = None,
             seed: int | None = None, pattern: str | None = None) -> dict | None:
    for r in rows:
        if r["controller"] != controller or r["variant"] != variant:
            continue
        if variant == "oracle":
            return r
        if zeta is not None and not math.isclose(r["zeta"], zeta):
            continue
        if pattern is not None and r["pattern"] != pattern:
            continue
        if seed is not None and r["seed"] != seed:
            continue
        return r
    return None


def select(rows: list[dict], controller: str, variant: str, zeta: float, pattern: str):
    return [
        r for r in rows
        if r["controller"] == controller and r["variant"] == variant
        and r["pattern"] == pattern and math.isclose(r["zeta"], zeta)
    ]


def ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return a / b


def fmt(value, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if abs(value) >= 1e3:
        return f"{value:.0f}"
    if abs(value) < 1e-2:
        return f"{value:.{digits}g}"
    return f"{value:.{digits}f}"


def rmse_table(rows: list[dict], config: StudyConfig, controller: str) -> tuple[str, list[dict]]:
    """The RMSE table of one controller and the ratios it shows, per zeta."""
    oracle = find_run(rows, controller, "oracle")
    o = oracle["rmse_position_m"] if oracle else None
    lines = [
        "| zeta | oracle | adaptive | non-adaptive | adaptive / oracle | non-adaptive / oracle"
        " | mixed adaptive, median [max] | mixed non-adaptive, median [max]"
        " | mixed adaptive / oracle, max | mixed non-adaptive / oracle, median |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    facts = []
    for zeta in config.zetas:
        a = find_run(rows, controller, "adaptive", zeta, pattern="uniform")
        n = find_run(rows, controller, "non-adaptive", zeta, pattern="uniform")
        am = [r["rmse_position_m"] for r in select(rows, controller, "adaptive", zeta, "mixed")]
        nm = [r["rmse_position_m"] for r in select(rows, controller, "non-adaptive", zeta, "mixed")]
        ar = a["rmse_position_m"] if a else None
        nr = n["rmse_position_m"] if n else None
        fact = {
            "zeta": zeta, "oracle": o, "adaptive": ar, "non_adaptive": nr,
            "adaptive_over_oracle": ratio(ar, o), "non_adaptive_over_oracle": ratio(nr, o),
            "mixed_adaptive_median": float(np.median(am)) if am else None,
            "mixed_adaptive_max": float(np.max(am)) if am else None,
            "mixed_non_adaptive_median": float(np.median(nm)) if nm else None,
            "mixed_non_adaptive_max": float(np.max(nm)) if nm else None,
        }
        fact["mixed_adaptive_max_over_oracle"] = ratio(fact["mixed_adaptive_max"], o)
        fact["mixed_non_adaptive_median_over_oracle"] = ratio(
            fact["mixed_non_adaptive_median"], o
        )
        facts.append(fact)
        mixed_a = f"{fmt(fact['mixed_adaptive_median'])} [{fmt(fact['mixed_adaptive_max'])}]" \
            if am else "n/a"
        mixed_n = f"{fmt(fact['mixed_non_adaptive_median'])} " \
            f"[{fmt(fact['mixed_non_adaptive_max'])}]" if nm else "n/a"
        lines.append(
            f"| {zeta_label(zeta)} | {fmt(o)} | {fmt(ar)} | {fmt(nr)} | "
            f"{fmt(fact['adaptive_over_oracle'], 2)} | "
            f"{fmt(fact['non_adaptive_over_oracle'], 2)} | "
            f"{mixed_a} | {mixed_n} | {fmt(fact['mixed_adaptive_max_over_oracle'], 2)} | "
            f"{fmt(fact['mixed_non_adaptive_median_over_oracle'], 2)} |"
        )
    return "\n".join(lines), facts


def starts_table(start_rows: list[dict], controller: str, config: StudyConfig) -> str:
    """The oracle's RMSE from each extra initial state (``oracle_starts``)."""
    lines = [
        f"| start | x0 | RMSE (m) | RMSE after {config.settle_time:g} s (m) | max error (m) |",
        "|---|---|---|---|---|",
    ]
    for r in start_rows:
        if r["controller"] != controller:
            continue
        x0 = ", ".join(f"{v:.4g}" for v in r["x0"])
        lines.append(
            f"| {r['start']} | ({x0}) | {fmt(r['rmse_position_m'])} | "
            f"{fmt(r['rmse_position_after_settle_m'])} | {fmt(r['max_position_error_m'])} |"
        )
    return "\n".join(lines)


def switching_table(rows: list[dict], spec: StudySpec, config: StudyConfig, controller: str,
                    zetas: Sequence[float]) -> str:
    """Input switching of the oracle and of the uniform-error runs at ``zetas``."""
    names = spec.plant.input_names
    head = "| run |" + "".join(
        f" {n} reversals / 100 s | {n} travel / 100 s | {n} time at bounds | {n} sign changes |"
        for n in names
    )
    lines = [head, "|---|" + "---|" * (4 * len(names))]
    picks = [("oracle", find_run(rows, controller, "oracle"))]
    for zeta in zetas:
        for variant in ("adaptive", "non-adaptive"):
            picks.append(
                (f"{variant} {zeta_label(zeta)}",
                 find_run(rows, controller, variant, zeta, pattern="uniform"))
            )
    for label, r in picks:
        if r is None:
            continue
        cells = "".join(
            f" {r[f'{n}_reversals_per_100s']:.1f} | {fmt(r[f'{n}_total_variation_per_100s'])} |"
            f" {100 * r[f'{n}_time_at_bounds']:.0f} % | {r[f'{n}_sign_changes']} |"
            for n in names
        )
        lines.append(f"| {label} |{cells}")
    return "\n".join(lines)


def expectation_check(facts: list[dict], controller: str, rows: list[dict],
                      ratio_bound: float = 1.5, worse_factor: float = 2.0) -> tuple[str, dict]:
    """The issue's expectation at +-50 %, measured: adaptive within ``ratio_bound`` of
    the oracle, non-adaptive "clearly worse" (taken as at least ``worse_factor`` times
    the oracle's RMSE)."""
    lines = []
    verdicts = {}
    for f in facts:
        if not math.isclose(abs(f["zeta"]), 0.5):
            continue
        z = zeta_label(f["zeta"])
        checks = {
            "uniform_adaptive_within_bound": (
                f["adaptive_over_oracle"] is not None and f["adaptive_over_oracle"] <= ratio_bound
            ),
            "uniform_non_adaptive_clearly_worse": (
                f["non_adaptive_over_oracle"] is not None
                and f["non_adaptive_over_oracle"] >= worse_factor
            ),
            "mixed_adaptive_all_within_bound": (
                f["mixed_adaptive_max_over_oracle"] is not None
                and f["mixed_adaptive_max_over_oracle"] <= ratio_bound
            ),
            "mixed_non_adaptive_median_clearly_worse": (
                f["mixed_non_adaptive_median_over_oracle"] is not None
                and f["mixed_non_adaptive_median_over_oracle"] >= worse_factor
            ),
        }
        verdicts[z] = checks
        mixed = [
            r for r in rows
            if r["controller"] == controller and r["pattern"] == "mixed"
            and r["variant"] == "adaptive" and math.isclose(r["zeta"], f["zeta"])
        ]
        n_ok = sum(
            1 for r in mixed
            if f["oracle"] and r["rmse_position_m"] <= ratio_bound * f["oracle"]
        )
        meets = "meets" if checks["uniform_adaptive_within_bound"] else "MISSES"
        worse = (
            "clearly worse" if checks["uniform_non_adaptive_clearly_worse"]
            else "NOT clearly worse"
        )
        lines.append(
            f"- {controller}, {z}, uniform: adaptive / oracle = "
            f"{fmt(f['adaptive_over_oracle'], 2)} "
            f"({meets} <= {ratio_bound}); "
            f"non-adaptive / oracle = {fmt(f['non_adaptive_over_oracle'], 2)} "
            f"({worse}, threshold {worse_factor})."
        )
        if mixed:
            lines.append(
                f"- {controller}, {z}, mixed signs: {n_ok} of {len(mixed)} adaptive runs within "
                f"{ratio_bound} x oracle (worst {fmt(f['mixed_adaptive_max_over_oracle'], 2)}); "
                f"non-adaptive median / oracle = "
                f"{fmt(f['mixed_non_adaptive_median_over_oracle'], 2)}."
            )
    return "\n".join(lines), verdicts


# ---------------------------------------------------------------------- writing
def write_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """The runs as a CSV table (columns: the union of the keys, in first-seen order)."""
    columns: list[str] = []
    for r in rows:
        for k in r:
            if k not in columns:
                columns.append(k)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    return write_text(path, buffer.getvalue())


def machine_info() -> dict[str, Any]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {
        "cpus": os.cpu_count(),
        "load_average_1_5_15": [round(v, 2) for v in load],
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
    }


# ---------------------------------------------------------------------- figures
def _uniform(records: dict[tuple, SimulationResult], controller: str, variant: str, zeta: float,
             seed: int | None = None):
    return records.get((controller, variant, round(zeta, 6), seed))


def focus(spec: StudySpec, config: StudyConfig) -> list[float]:
    """The zetas of ``config`` whose magnitude is one of ``spec.focus_zetas``."""
    return [
        z for z in config.zetas if any(math.isclose(abs(z), f) for f in spec.focus_zetas)
    ]


def figure_paths(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path,
                 seed: int | None = None):
    """Fig. 3 (Fig. 5 for the fish): paths against the reference, adaptive and
    non-adaptive, one panel per zeta.

    ``seed=None``: the uniform errors (the paper's figure); otherwise that mixed-sign
    pattern. The axes show the reference's range (a run that loses the track leaves
    the frame, which its legend entry says).
    """
    from asap.plotting import pyplot, save_figure

    plt = pyplot()
    zetas = list(config.zetas)
    cols = min(2, len(zetas))
    rows_ = -(-len(zetas) // cols)
    size = (5.0, 5.0) if spec.equal_axes else (6.5, 3.4)
    fig, axes = plt.subplots(rows_, cols, figsize=(size[0] * cols, size[1] * rows_),
                             squeeze=False)
    oracle = records.get((controller, "oracle", 0.0, None))
    i0, i1 = spec.position
    for ax, zeta in zip(axes.flat, zetas, strict=False):
        ref = oracle.reference if oracle is not None else None
        if ref is not None:
            ax.plot(ref[:, i0], ref[:, i1], "k--", lw=1.0, label="reference")
            span0, span1 = np.ptp(ref[:, i0]), np.ptp(ref[:, i1])
            margin0, margin1 = (0.15, 0.15) if spec.equal_axes else (0.05, 0.15)
            lim0 = (ref[:, i0].min() - margin0 * span0, ref[:, i0].max() + margin0 * span0)
            lim1 = (ref[:, i1].min() - margin1 * span1, ref[:, i1].max() + margin1 * span1)
        if oracle is not None:
            ax.plot(oracle.state[:, i0], oracle.state[:, i1], color="0.55", lw=0.9,
                    label="oracle")
        for variant, color in (("non-adaptive", "C3"), ("adaptive", "C0")):
            r = _uniform(records, controller, variant, zeta, seed)
            if r is None:
                continue
            short = "adap" if variant == "adaptive" else "n-adap"
            label = f"{short} {zeta_label(zeta)}"
            if ref is not None:
                inside = (
                    (r.state[:, i0] >= lim0[0]) & (r.state[:, i0] <= lim0[1])
                    & (r.state[:, i1] >= lim1[0]) & (r.state[:, i1] <= lim1[1])
                )
                if not np.all(inside):
                    label += " (leaves the frame)"
            ax.plot(r.state[:, i0], r.state[:, i1], color=color, lw=1.1, label=label)
        if ref is not None:
            ax.set_xlim(*lim0)
            ax.set_ylim(*lim1)
        if spec.equal_axes:
            ax.set_aspect("equal")
        ax.set_xlabel(spec.position_labels[0])
        ax.set_ylabel(spec.position_labels[1])
        if spec.invert_vertical:
            ax.invert_yaxis()
        if seed is None:
            title = f"theta(0) = (1 {zeta_label(zeta)[0]} {abs(zeta) * 100:.0f} %) theta*"
        else:
            title = f"each parameter off by {abs(zeta) * 100:.0f} %, signs of pattern {seed}"
            if zeta < 0:
                title += " (mirrored)"
        ax.set_title(f"{controller}, {title}", fontsize="medium")
        ax.legend(fontsize="small", loc="best")
    for ax in list(axes.flat)[len(zetas):]:
        ax.set_visible(False)
    fig.tight_layout()
    number = spec.figure_numbers[0]
    name = f"fig{number}_paths_{controller}"
    if seed is not None:
        name = f"fig{number}_paths_mixed_seed{seed}_{controller}"
    save_figure(fig, out / name)
    plt.close(fig)


def figure_parameters(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path):
    """Fig. 4 (Fig. 6 for the fish): parameter errors ``theta* - theta(t)`` of the adaptive
    runs at ``+-spec.focus_zetas``."""
    from asap.plotting import pyplot, save_figure

    plt = pyplot()
    zetas = focus(spec, config) or list(config.zetas)[:2]
    groups = spec.param_groups
    fig, axes = plt.subplots(len(groups), len(zetas), figsize=(6.0 * len(zetas),
                             2.6 * len(groups)), squeeze=False, sharex=True)
    theta_star = spec.theta_star
    names = spec.plant.param_names
    for c, zeta in enumerate(zetas):
        r = _uniform(records, controller, "adaptive", zeta)
        if r is None:
            continue
        theta = np.asarray(r.info["theta"])
        t = r.time[:-1]
        for g, (title, idx) in enumerate(groups):
            ax = axes[g, c]
            for j in idx:
                ax.plot(t, theta_star[j] - theta[:, j], lw=1.0, label=names[j])
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_ylabel(f"{title}: theta* - theta")
            if g == 0:
                ax.set_title(f"adaptive {controller}, theta(0) = (1 {zeta_label(zeta)[0]} "
                             f"{abs(zeta) * 100:.0f} %) theta*")
            ax.legend(fontsize="x-small", ncol=3, loc="best")
        axes[-1, c].set_xlabel("time (s)")
    fig.tight_layout()
    save_figure(fig, out / f"fig{spec.figure_numbers[1]}_parameter_errors_{controller}")
    plt.close(fig)


def figure_controls(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path):
    """Inputs over time: oracle, and adaptive and non-adaptive at ``+-spec.focus_zetas``
    (uniform). Grey: the command before the input map or the rate limits, if any."""
    from asap.plotting import pyplot, save_figure

    plt = pyplot()
    zetas = focus(spec, config) or list(config.zetas)[:1]
    picks = [("oracle", records.get((controller, "oracle", 0.0, None)))]
    for zeta in zetas:
        for variant in ("adaptive", "non-adaptive"):
            picks.append((f"{variant} {zeta_label(zeta)}",
                          _uniform(records, controller, variant, zeta)))
    picks = [(label, r) for label, r in picks if r is not None]
    names = spec.plant.input_names
    fig, axes = plt.subplots(len(picks), len(names), figsize=(6.0 * len(names),
                             1.7 * len(picks) + 0.6), squeeze=False, sharex=True)
    for i, (label, r) in enumerate(picks):
        commanded = r.info.get("commanded_control", r.info.get("requested_control"))
        for j, name in enumerate(names):
            ax = axes[i, j]
            if commanded is not None:
                ax.step(r.time[:-1], commanded[:, j], where="post", color="0.7", lw=0.5)
            ax.step(r.time[:-1], r.control[:, j], where="post", lw=0.7)
            ax.set_ylim(spec.plant.lower[j] * 1.1, spec.plant.upper[j] * 1.1)
            ax.set_ylabel(name)
            ax.set_title(label, fontsize="small", loc="left")
    for j in range(len(names)):
        axes[-1, j].set_xlabel("time (s)")
    fig.tight_layout()
    save_figure(fig, out / f"controls_{controller}")
    plt.close(fig)


def figure_errors(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path):
    """Position error over time for every uniform case and the oracle."""
    from asap.plotting import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 3.6), sharey=True)
    oracle = records.get((controller, "oracle", 0.0, None))
    for ax, variant in zip(axes, ("adaptive", "non-adaptive"), strict=True):
        if oracle is not None:
            ax.plot(oracle.time, position_error(oracle, spec.position), color="k", lw=0.9,
                    label="oracle")
        for k, zeta in enumerate(config.zetas):
            r = _uniform(records, controller, variant, zeta)
            if r is not None:
                ax.plot(r.time, position_error(r, spec.position), lw=0.8, color=f"C{k}",
                        label=zeta_label(zeta))
        ax.set_yscale("log")
        ax.set_title(f"{variant} {controller}: position error", loc="left")
        ax.set_xlabel("time (s)")
        ax.legend(fontsize="small")
    axes[0].set_ylabel("|position - reference| (m)")
    fig.tight_layout()
    save_figure(fig, out / f"position_errors_{controller}")
    plt.close(fig)


# ---------------------------------------------------------------------- the whole study
def run_study(
    spec: StudySpec,
    config: StudyConfig,
    out_dir: str | os.PathLike,
    *,
    progress: bool = True,
    command: str | None = None,
    save_runs: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Run every case of ``config`` for ``spec``, write the outputs into ``out_dir``.

    ``cache_dir``: see :func:`enable_compilation_cache`.

    Returns a dict with ``runs`` (the rows of ``metrics.json``), ``facts`` (the ratios
    of the summary, per controller), ``verdicts``, ``timing``, ``config``, ``files`` and
    ``markdown`` (the summary text).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    machine_start = machine_info()
    cache = enable_compilation_cache(cache_dir)
    start = time.perf_counter()
    as_rate_limits(config.rate_limits, spec.plant)  # validate before compiling anything
    cases = make_cases(spec.theta_star, config) + start_cases(spec)
    K = int(math.floor(config.duration / config.ts + 1e-9))
    total = K * len(cases) * len(config.orders)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=f"{config.study} study", unit="cycle", unit_scale=True,
                   dynamic_ncols=True)
    rows: list[dict] = []
    start_rows: list[dict] = []
    records: dict[tuple, SimulationResult] = {}
    timing: dict[str, Any] = {"batches": []}
    try:
        for order in config.orders:
            if bar is not None:
                bar.set_postfix_str(f"sac{order}: compiling")

            def step(n: int, order=order) -> None:
                if bar is not None:
                    bar.set_postfix_str(f"sac{order}: simulating {len(cases)} runs")
                    bar.update(n)

            record = run_order(spec, config, order, cases, progress=step)
            for case, result in zip(record.cases, record.results, strict=True):
                if case.start is not None:
                    start_rows.append(
                        {"start": case.start, "x0": [float(v) for v in case.x0],
                         **run_metrics(spec, config, case, result, order)}
                    )
                    continue
                rows.append(run_metrics(spec, config, case, result, order))
                if case.seed is None or case.seed == 0:
                    key = (f"sac{order}", case.variant, round(case.zeta, 6), case.seed)
                    records[key] = result
            meta = record.results[0].meta
            timing["batches"].append({
                "controller": f"sac{order}",
                "runs": len(cases),
                "cycles_per_run": K,
                "workers": meta.get("batch_workers"),
                "wall_s": record.wall_s,
                "trace_and_lower_s": meta.get("batch_trace_and_lower_s"),
                "compile_s": meta.get("batch_compile_s"),
                "setup_s": record.wall_s - record.run_s - meta.get("batch_compile_s", 0.0),
                "simulate_s": record.run_s,
                "cycle_ms_amortised": 1e3 * record.run_s / (K * len(cases)),
            })
    finally:
        if bar is not None:
            bar.close()
    rows = clean_rows(rows)
    start_rows = clean_rows(start_rows)
    simulate_wall = time.perf_counter() - start
    # the expensive part is done: keep its numbers even if a figure fails later
    config_dict = config.to_dict()
    config_dict["theta_star"] = dict(
        zip(spec.plant.param_names, map(float, spec.theta_star), strict=True)
    )
    config_dict["input_bounds"] = {
        n: [float(lo), float(hi)]
        for n, lo, hi in zip(spec.plant.input_names, spec.plant.lower, spec.plant.upper,
                             strict=True)
    }
    config_dict["cases"] = [
        {"variant": c.variant, "zeta": c.zeta, "seed": c.seed, "pattern": c.pattern,
         "theta0": [float(v) for v in c.theta0]}
        for c in cases if c.start is None
    ]
    if spec.oracle_starts:
        config_dict["oracle_starts"] = {n: list(map(float, x0)) for n, x0 in spec.oracle_starts}
    write_json(out / "config.json", config_dict)
    write_json(out / "metrics.json", rows)
    write_csv(out / "metrics.csv", rows)
    if start_rows:
        write_json(out / "oracle_starts.json", start_rows)

    files = []
    paths, params = spec.figure_numbers
    for order in config.orders:
        c = f"sac{order}"
        figure_paths(spec, config, records, c, out)
        if config.seeds:
            figure_paths(spec, config, records, c, out, seed=0)
            files.append(f"fig{paths}_paths_mixed_seed0_{c}")
        figure_parameters(spec, config, records, c, out)
        figure_controls(spec, config, records, c, out)
        figure_errors(spec, config, records, c, out)
        if spec.extra_figures is not None:
            files += spec.extra_figures(spec, config, records, c, out)
        files += [f"fig{paths}_paths_{c}", f"fig{params}_parameter_errors_{c}", f"controls_{c}",
                  f"position_errors_{c}"]
    if save_runs:
        for (c, variant, zeta, seed), result in records.items():
            name = "oracle" if variant == "oracle" else f"{variant}_{file_label(zeta)}"
            if seed is not None:
                name += f"_seed{seed}"
            result.save(out / "runs" / f"{c}_{name}.npz")

    facts_all, verdicts_all, sections = {}, {}, []
    for order in config.orders:
        c = f"sac{order}"
        table, facts = rmse_table(rows, config, c)
        check_fn = spec.expectation if spec.expectation is not None else expectation_check
        check, verdicts = check_fn(facts, c, rows)
        facts_all[c], verdicts_all[c] = facts, verdicts
        half = focus(spec, config) or list(config.zetas)
        sections.append(
            f"### {c}: position RMSE over the whole run (m)\n\n{table}\n\n"
            f"{spec.expectation_title}:\n\n{check or '- (no such case in this run)'}\n\n"
            f"### {c}: input switching (uniform errors)\n\n"
            f"{switching_table(rows, spec, config, c, half)}\n"
        )
        if start_rows:
            sections.append(
                f"### {c}: the oracle from other initial states\n\n"
                f"{starts_table(start_rows, c, config)}\n"
            )
    wall = time.perf_counter() - start
    timing.update({
        "compilation_cache": cache,
        "simulate_and_metrics_s": simulate_wall,
        "wall_s": wall,
        "machine_at_start": machine_start,
        "machine_at_end": machine_info(),
    })
    discussion = spec.discussion(rows, config) if spec.discussion is not None else ""
    markdown = _summary_markdown(spec, config, rows, sections, discussion, timing, command)
    write_text(out / "summary.md", markdown)
    write_json(out / "timing.json", timing)
    return {
        "runs": rows,
        "oracle_starts": start_rows,
        "facts": facts_all,
        "verdicts": verdicts_all,
        "timing": timing,
        "config": config_dict,
        "files": sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()),
        "markdown": markdown,
    }


def _summary_markdown(spec, config, rows, sections, discussion, timing, command) -> str:
    start_load = timing["machine_at_start"]["load_average_1_5_15"]
    end_load = timing["machine_at_end"]["load_average_1_5_15"]
    batches = "\n".join(
        f"- {b['controller']}: {b['runs']} runs x {b['cycles_per_run']} cycles in one batch "
        f"({b['workers']} threads): {b['wall_s']:.1f} s ({b['compile_s']:.1f} s tracing and "
        f"compiling, {b['simulate_s']:.1f} s simulating, {b['cycle_ms_amortised']:.3f} ms per "
        "cycle amortised over the batch)"
        for b in timing["batches"]
    )
    n_div = sum(1 for r in rows if r["diverged"])
    settle = f"{config.settle_time:g} s"
    rate = (
        "instant actuators (no rate limits)" if config.rate_limits is None else
        "rate-limited actuators: " + ", ".join(
            f"{n} <= {r:g}/s" for n, r in zip(spec.plant.input_names, config.rate_limits,
                                              strict=True)
        )
    )
    rmse_note = (
        f"RMSE after {settle} and after 100 s" if config.settle_time != 100.0
        else "RMSE after 100 s"
    ) + ", and the other metrics, are in metrics.csv."
    parts = [
        f"# {spec.name.capitalize()} study{' (quick)' if config.quick else ''}",
        "",
        f"Command: `{command}`" if command else "",
        "",
        f"Wall time **{timing['wall_s']:.1f} s** on {timing['machine_at_start']['cpus']} CPUs "
        f"(load average {start_load[0]} at the start, {end_load[0]} at the end; 1-min).",
        "",
        batches,
        "",
        f"{len(rows)} runs of {config.duration:g} s, ts = {config.ts:g} s, T = "
        f"{config.horizon:g} s; {rate}. Diverged runs: {n_div}. {rmse_note}",
        "",
        "## Results",
        "",
        *sections,
        "",
    ]
    if discussion:
        parts += ["## Against the paper", "", discussion, ""]
    if spec.choices:
        parts += ["## Choices (where the paper is silent)", "", spec.choices, ""]
    return "\n".join(p for p in parts if p is not None) + "\n"
