"""The tail-actuated robotic fish study: the paper's Fig. 5 and 6, measured.

The fish (30)-(35) tracks the circle of radius 0.5 m centred at (0, 0.5) in 180 s,
``x_d = 0.5 sin(2 pi t / 180)``, ``y_d = 0.5 (1 - cos(2 pi t / 180))``, with second-order
SAC (T = 10 s, ts = 0.2 s, ``Q_J = diag(1e4, 1e4, 0, 0, 0, 0)``, ``P_J = diag(1e3, 1e3,
0, 0, 0, 0)``) at the flapping frequency ``omega_a = 3 pi / 2``. The adaptive controller
estimates the eleven lumped parameters of the linear parameterisation (36)-(38) online,
one discrete RLS (15)-(17) per velocity equation with ``P(0) = 1e8 I``; the comparison
is with the non-adaptive controller that keeps its wrong parameters and with the oracle
(see [`asap.studies.runner`][asap.studies.runner]). The true parameters ``theta*`` are the ones
identified from the real robot's runs (`asap.models.robotic_fish.FISH_LUMPED_PARAMS`).

**Model and plant.** SAC plans with [`robotic_fish`][asap.models.robotic_fish.robotic_fish], the
model affine in the virtual inputs ``w = (w1, w2)`` (thrust and turning factors), whose
box bounds also contain inputs no tail can produce (a turn without thrust). The plant is
the same equations fed with what the tail can do: ``w`` projected onto the reachable set
([`fish_input_map`][asap.studies.fish.fish_input_map], thrust first). The closed loop applies that
map to each command (`StudySpec.input_map`): the plant receives, the estimator regresses on, and
SAC's committed plan holds the realisable input. [`fish_plant`][asap.studies.fish.fish_plant]
applies it as well, so a plant used on its own is never fed an unreachable input.

The choices where the paper is silent, and the measurements behind them, are in
`CHOICES` (and every ``summary.md``).
"""

from __future__ import annotations

import importlib
import math
import shlex
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asap.compilation import DEFAULT_CACHE_DIR
from asap.cost import QuadraticTrackingCost
from asap.estimation import OnlineEstimator
from asap.heading import HeadingCost
from asap.plotting import pyplot, save_figure
from asap.simulation import SimulationResult
from asap.studies.cases import zeta_label
from asap.studies.controllers import default_estimator
from asap.studies.figures import focus
from asap.studies.metrics import position_error
from asap.studies.report import find_run, fmt, rmse_table, select
from asap.studies.runner import run_study
from asap.studies.settings import (
    ControllerSettings,
    EstimatorSettings,
    PlantSettings,
    StudyConfig,
    estimator_settings,
    study_config,
)
from asap.studies.spec import StudySpec
from asap.system import System

# the module, not the factory function that asap.models re-exports under its name
rf = importlib.import_module("asap.models.robotic_fish")

HORIZON = 10.0
TS = 0.2
Q_DIAG = (1e4, 1e4, 0.0, 0.0, 0.0, 0.0)
P_DIAG = (1e3, 1e3, 0.0, 0.0, 0.0, 0.0)
P0 = 1e8
OMEGA_A = rf.OMEGA_A_STUDY
ZETAS = (0.5, -0.5, 0.9, -0.9)
LAP = 180.0
"""Period of the reference circle (s)."""
RADIUS = 0.5
SPEED = 2.0 * np.pi * RADIUS / LAP
"""The reference's speed along the circle, about 0.0175 m/s."""
YAW_RATE = 2.0 * np.pi / LAP
"""The reference's turning rate, about 0.035 rad/s (counter-clockwise)."""
DURATION = 2.0 * LAP
"""Two laps of the circle."""
SETTLE_TIME = LAP
"""``rmse_position_after_settle_m`` is the second lap's."""
X0 = (0.0, 0.0, 0.0, SPEED, 0.0, YAW_RATE)
"""On the reference at (0, 0), heading along it (+x) at its speed and turning rate."""
INPUT_PRIORITY = "w1"
"""What the tail keeps of an unreachable command: its thrust (see
[`fish_input_map`][asap.studies.fish.fish_input_map])."""
_W_LOWER, _W_UPPER = rf.virtual_input_bounds()
R_SCALE = 10.0
R_DIAG = (R_SCALE / _W_UPPER[0] ** 2, R_SCALE / _W_UPPER[1] ** 2)
"""``R = 10 diag(1 / w1_max^2, 1 / w2_max^2)``: each input weighted by its range."""
NOMINAL = "last"
COSTS = ("paper", "heading")
"""SAC's cost in the study: ``"paper"``, the paper's ``J_1`` on the positions alone
([`fish_cost`][asap.studies.fish.fish_cost]); ``"heading"``, with a terminal heading term
as well ([`fish_heading_cost`][asap.studies.fish.fish_heading_cost])."""
HEADING_WEIGHT = 300.0
"""rad^-2: the weight of the ``"heading"`` cost's terminal heading term, P_J's position
weight times (0.55 m)^2: a heading error at the horizon's end weighs as the position error
it grows into over the 0.55 m the reference swims in 31 s. Chosen on the oracle alone, as
the smallest of 30, 100, 300, 1000 and 3000 that tracks from the most of its eight starts
(see `CHOICES_HEADING`)."""
SIDESLIP_WINDOW = HORIZON
"""s: the window over which the ``"heading"`` cost averages the measured sideslip."""
QUICK_DURATION = 60.0
QUICK_SEEDS = 1
MUCH_BETTER = 2.0
""""Much better" (the paper's word at +-90 %) read as at least this ratio of RMSEs."""
TRACKING_BOUND = 0.1
"""m: a run whose RMSE over the second lap exceeds this has lost the circle (a fifth of
the radius; the oracle's is below 0.01 m)."""
COASTING = 0.9
"""A lost run whose tail gets no input in at least this fraction of its samples is
reported as coasting: SAC has stopped acting, rather than steering the fish wrong."""
ORACLE_STARTS: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("no initial turn", (0.0, 0.0, 0.0, SPEED, 0.0, 0.0)),
    ("at rest", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
    ("5 cm outside", (0.0, -0.05, 0.0, SPEED, 0.0, YAW_RATE)),
    ("5 cm inside", (0.0, 0.05, 0.0, SPEED, 0.0, YAW_RATE)),
    ("10 cm behind", (-0.1, 0.0, 0.0, SPEED, 0.0, YAW_RATE)),
    ("heading +0.3 rad", (0.0, 0.0, 0.3, SPEED, 0.0, YAW_RATE)),
    ("40 % too fast", (0.0, 0.0, 0.0, 1.4 * SPEED, 0.0, YAW_RATE)),
)
"""Other initial states of the oracle (reported apart): how much its tracking depends
on starting on the reference."""

CHOICES = f"""\
- **The circle is at the fish's limit.** With the identified parameters the fish's
  steady turns have a radius that does not depend on the flapping amplitude (every
  velocity term of (33)-(35) is quadratic, the inputs enter linearly) and shrinks with
  the bias: 1.00 m at 5 deg, 0.71 m at 20 deg, 0.60 m at 30 deg, 0.44 m at the 47 deg
  limit. The reference's 0.5 m needs a bias of about 40 deg, at an amplitude of about
  3 deg (the reference's 0.0175 m/s; the fish swims 0.2 m/s at 30 deg). The fish has no
  brake: coasting from 40 % too fast back to the reference's speed takes 31 s of drag
  alone, and a fish that is too fast, behind or on the inside has to make a detour
  (it drifts off or loops instead); a 10 s horizon sees 0.18 m of path, less than one
  turning radius.
- **Input map: thrust first** (`priority="w1"` of `project_virtual_inputs`). SAC's
  model is affine in w = (w1, w2) with the box 0 <= w1 <= {_W_UPPER[0]:.3f},
  |w2| <= {_W_UPPER[1]:.3f}, which also contains turns without thrust that no tail
  can make (turning needs amplitude: w1 >= 2.4 |w2| near w = 0). An unreachable
  command keeps its w1 and gets the largest turn that w1 allows; the other order
  (keep w2, add the thrust it needs) turns every hard-turn command into a burst of
  speed that the fish cannot brake from. The closed loop applies the map to the
  command, and SAC's committed plan holds the mapped input (otherwise its next
  predictions assume inputs that never act).
- **Measured on the oracle only**, 360 s, from eight starts (on the reference and the
  seven of the oracle-starts table), RMSE over the run, each alternative run through
  `run_study` with this library: thrust first (the choice) 0.011 m on the reference,
  and it tracks from rest, without the initial turn and from 5 cm outside (table). Turn
  first, plan mapped: 0.011 m on the reference and 0.017 m without the initial turn, but
  it loses the circle from the six other starts (0.52-0.69 m, looping at 0.15 m/s).
  Turn first with no map in SAC at all (R = I), as the first pilot: 0.66 m on the
  reference, 0.67-0.73 m from every start. Thrust first with the map only in the plant
  (SAC not told) tracks from the same four starts as the choice (0.011 m); the map is
  still applied in the loop because the estimator must regress on the input that acted.
  The starts lost with the choice (5 cm inside, 10 cm behind, 40 % too fast, +0.3 rad
  of heading) need a detour longer than the 10 s horizon sees. SAC's discrete choices
  (tau, lambda, accept or not) amplify round-off: an exploratory script that built the
  same loop with its own, numerically identical copy of the map got 0.002 m on the
  reference and also tracked from +0.3 rad, so the marginal starts can go either way.
- **R = 10 diag(1/w1_max^2, 1/w2_max^2)**, the glider study's pattern: each input
  weighted by its range, chosen on an earlier revision of the library. Re-measured on
  the oracle with this one (starts tracked of eight, RMSE on the reference): scale 1:
  three, 0.011 m; 10 (the choice) and 100: four, 0.011 m; 1e3: five (also 5 cm inside),
  0.014 m; 1e4: 0.065 m on the reference; R = I: four, 0.012 m. Never tuned on the
  adaptive or non-adaptive runs, and not changed after they were seen.
- **Nominal control between actions: the last applied one** (`nominal="last"`): the tail
  keeps flapping as it was, as the glider's actuators hold their setting. `"zero"`
  (coast) tracks from the same four starts (0.010 m on the reference).
- **Cost: the paper's Q_J and P_J**, positions only. A speed term (v1 against the
  reference's speed) tracked from the same four starts with weight 1e5 (0.012 m) and
  from one with 1e6 (0.032 m on the reference), so it was left out. A terminal term on
  the heading is the study's other cost, `--cost heading` (`CHOICES_HEADING`).
- **Initial state** x0 = (0, 0, 0, {SPEED:.4f} m/s, 0, {YAW_RATE:.4f} rad/s): on the
  reference, heading along it at its speed and turning rate, as the glider study starts
  on its reference at its speed.
- **SAC's action search**: the library defaults (lambda_max = 8 ts, three halvings,
  tau over the whole horizon, beta = 1.6); one prediction step per sample (RK4, 0.2 s).
- **Tail limits** amplitude 0-30 deg, bias +-47 deg (the real robot's); omega_a =
  3 pi / 2 as in the paper (the parameters were identified at 1 Hz, the model scales
  the input gains with omega_a^2).
- **Estimator**: discrete RLS in its stable form (P(k+1) in (16)), m = 1 + phi^T phi,
  filters s/(s+1) and 1/(s+1), zero-order hold; all 11 lumped parameters unknown, one
  RLS per velocity equation (36)-(38), each P(0) = 1e8 I. It regresses on the applied
  (mapped) input, the one the tail really produced.
- **Errors**: uniform, every lumped parameter scaled by 1 + zeta (the paper's
  (1 +- zeta) theta*); mixed, each parameter off by zeta in a random direction (fixed
  seeds; the +zeta and -zeta patterns of one seed are mirror images).
- **Run length** 360 s, two laps; "after settle" is the second lap.
- **Lost the circle**: RMSE over the second lap above {TRACKING_BOUND:g} m (a fifth of
  the radius). **Diverged**: stopped on a non-finite value or a position error above 5 m.
"""
CHOICES_HEADING = f"""\
- **This run's cost is `"heading"`, not the paper's** (`asap reproduce fish --cost
  heading`): J_1 with a terminal term 1/2 w wrap(psi - (chi_r - beta))^2 on the heading
  (`asap.heading.HeadingCost`), w = {HEADING_WEIGHT:g}. chi_r = 2 pi t / 180 is the
  circle's course and beta the fish's sideslip, the angle of its body-frame velocity
  (v1, v2) low-passed over {SIDESLIP_WINDOW:g} s: on the circle the fish moves about
  0.13 rad off its heading, and the course alone as the heading's reference would pull
  it off the circle by that much. The positions' terms are the paper's. Why: with them
  alone the cost cannot tell a fish that ends the horizon heading along the circle from
  one that ends it heading away, and a fish that is heading away does not get back
  within 10 s. **Measured on the oracle only**, from its eight starts, w = 0 (the
  paper's), 30, 100, 300, 1000, 3000: 4, 4, 5, 6, 6, 6 starts tracked; RMSE on the
  reference 0.0109, 0.0106, 0.0106, 0.0116, 0.0163, 0.0262 m over the run. 300 is the
  smallest weight that tracks from six (from 5 cm inside and from +0.3 rad of heading as
  well); 10 cm behind and 40 % too fast stay lost, since the fish cannot slow down and
  keep its turn.
"""


# ---------------------------------------------------------------------- the model
def fish_reference(t: jnp.ndarray) -> jnp.ndarray:
    """``x*(t) = (0.5 sin(2 pi t / 180), 0.5 (1 - cos(2 pi t / 180)), 0, 0, 0, 0)``."""
    phase = 2.0 * jnp.pi * t / LAP
    zero = jnp.zeros_like(phase)
    return jnp.array(
        [RADIUS * jnp.sin(phase), RADIUS * (1.0 - jnp.cos(phase)), zero, zero, zero, zero]
    )


def fish_cost() -> QuadraticTrackingCost:
    """``J_1`` of the paper, with ``Q_J`` and ``P_J`` on the two positions."""
    return QuadraticTrackingCost(np.diag(Q_DIAG), np.diag(P_DIAG), fish_reference)


def fish_course(t: jnp.ndarray) -> jnp.ndarray:
    """The direction the reference moves in, ``2 pi t / 180`` (rad, unwrapped)."""
    return 2.0 * jnp.pi * t / LAP


def fish_heading_cost(
    weight: float = HEADING_WEIGHT, window: float = SIDESLIP_WINDOW
) -> HeadingCost:
    """``J_1`` with a terminal heading term (the ``"heading"`` cost,
    [`HeadingCost`][asap.heading.HeadingCost]): at the horizon's end the fish's heading
    is charged against the circle's course minus the fish's measured sideslip, averaged
    over ``window`` seconds."""
    return HeadingCost(
        fish_cost(), fish_course, weight, heading=2, velocity=(3, 4), window=window
    )


def fish_model(params=None, omega_a: float = OMEGA_A) -> System:
    """What SAC predicts with: (30)-(35), affine in the virtual inputs ``w``."""
    return rf.robotic_fish(params, omega_a)


def fish_input_map(w: jnp.ndarray, priority: str = INPUT_PRIORITY) -> jnp.ndarray:
    """What the tail can do of a command ``w``: its projection onto the reachable set,
    thrust first by default
    ([`project_virtual_inputs`][asap.models.robotic_fish.project_virtual_inputs]
    with ``priority="w1"``; ``"w2"``: turn first); a reachable ``w`` is unchanged."""
    return rf.project_virtual_inputs(w, priority=priority)


def fish_plant(params=None, omega_a: float = OMEGA_A, *,
               input_priority: str = INPUT_PRIORITY) -> System:
    """The true fish: (30)-(35) fed with ``fish_input_map(w, input_priority)``.

    Not affine in ``w`` (the projection is not), so it is built with ``check=False``;
    it is only integrated, never differentiated by the controller. Its parameters,
    names and box bounds are the model's.
    """
    if input_priority not in rf.PRIORITIES:
        raise ValueError(f"input_priority must be one of {rf.PRIORITIES}, got {input_priority!r}")
    model = fish_model(params, omega_a)

    def dynamics(x, w, theta):
        return rf.fish_dynamics(x, fish_input_map(w, input_priority), theta, omega_a)

    return System(
        dynamics,
        n_states=model.n_states,
        n_inputs=model.n_inputs,
        params=dict(zip(model.param_names, model.params.tolist(), strict=True)),
        state_names=model.state_names,
        input_names=model.input_names,
        input_bounds=model.input_bounds,
        name="robotic_fish_plant",
        state_scale=model.state_scale,
        check=False,
    )


def fish_estimator(config: StudyConfig) -> OnlineEstimator:
    """One discrete RLS (15)-(17) per velocity equation (36)-(38), ``P(0) = p0 I`` (in the
    parameters' units, or relative to the initial estimate with ``scaling="initial"``)."""
    return default_estimator(fish_model(), config, rows=("v1", "v2", "omega"))


# ---------------------------------------------------------------------- configuration
def fish_config(
    *,
    quick: bool = False,
    seeds: int | None = None,
    orders: Sequence[int] = (2,),
    duration: float | None = None,
    zetas: Sequence[float] = ZETAS,
    **overrides: Any,
) -> StudyConfig:
    """The study's configuration (``quick``: 60 s runs, one mixed pattern per zeta).

    ``overrides``: any other [`asap.studies.settings`][asap.studies.settings] field, by name.
    """
    return study_config(
        "fish",
        quick=quick,
        seeds=seeds,
        duration=duration,
        full_duration=DURATION,
        quick_duration=QUICK_DURATION,
        quick_seeds=QUICK_SEEDS,
        settle_time=SETTLE_TIME,
        zetas=zetas,
        orders=orders,
        overrides=overrides,
        controller=ControllerSettings(
            horizon=HORIZON, ts=TS, Q_diag=Q_DIAG, P_diag=P_DIAG, R_diag=R_DIAG,
            nominal=NOMINAL,
        ),
        estimator=EstimatorSettings(p0=P0),
        plant=PlantSettings(x0=X0),
    )


def fish_spec(
    *, oracle_starts: bool = True, input_priority: str = INPUT_PRIORITY, cost: str = "paper"
) -> StudySpec:
    """The fish, its cost, the input map, labels and the discussion of the results.

    ``oracle_starts``: also run the oracle from [`ORACLE_STARTS`][asap.studies.fish.ORACLE_STARTS]
    (same batch). ``input_priority``: what the tail keeps of an unreachable command, ``"w1"`` (the
    study's choice, thrust) or ``"w2"`` (the turn; to reproduce the comparison of
    `CHOICES`, e.g. ``run_study(fish_spec(input_priority="w2"), fish_config(),
    out)``). ``cost``: SAC's cost, one of [`COSTS`][asap.studies.fish.COSTS].
    """
    if cost not in COSTS:
        raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
    choices = CHOICES
    if cost == "heading":
        choices = CHOICES_HEADING + choices
    if input_priority != INPUT_PRIORITY:
        choices = (
            f"- **This run maps unreachable commands with priority={input_priority!r}, not "
            f"the study's {INPUT_PRIORITY!r}** (the text below is about the study's "
            "setting).\n" + CHOICES
        )
    return StudySpec(
        name="fish",
        plant=fish_plant(input_priority=input_priority),
        cost=fish_heading_cost() if cost == "heading" else fish_cost(),
        position=(0, 1),
        position_labels=("x (m)", "y (m)"),
        invert_vertical=False,
        equal_axes=True,
        param_groups=(
            ("theta_1 (v1, (36))", tuple(range(0, 4))),
            ("theta_2 (v2, (37))", tuple(range(4, 8))),
            ("theta_3 (omega, (38))", tuple(range(8, 11))),
        ),
        choices=choices,
        discussion=discussion,
        estimator=fish_estimator,
        model=fish_model(),
        input_map=partial(fish_input_map, priority=input_priority),
        focus_zetas=(0.9,),
        figure_numbers=(5, 6),
        expectation=expectation,
        expectation_title=(
            f"The paper's expectation, at +-90 % (and +-50 %): adaptive much better than "
            f"non-adaptive, read as non-adaptive RMSE / adaptive RMSE >= {MUCH_BETTER:g}"
        ),
        oracle_starts=ORACLE_STARTS if oracle_starts else (),
        extra_metrics=fish_metrics,
        extra_figures=figure_tail,
    )


# ---------------------------------------------------------------------- metrics
@jax.jit
def _tail_deg(w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Amplitude and bias (deg) of applied virtual inputs ``(K, 2)`` (compiled once per
    run length: eagerly, the bisection would dispatch op by op)."""
    amplitude, bias = rf.physical_inputs(w, priority=INPUT_PRIORITY)
    return jnp.rad2deg(amplitude), jnp.rad2deg(bias)


def fish_metrics(result: SimulationResult) -> dict[str, Any]:
    """Speed, the tail's amplitude and bias, how often the input map acted and how often
    the tail got no input at all (``no_input_fraction``: the fish coasts)."""
    v = np.hypot(result.state[:, 3], result.state[:, 4])
    amplitude, bias = (np.asarray(a) for a in _tail_deg(jnp.asarray(result.control)))
    requested = result.info.get("requested_control")
    mapped = (
        float(np.mean(np.any(np.abs(requested - result.control) > 1e-12, axis=1)))
        if requested is not None else 0.0
    )
    err = position_error(result, (0, 1))
    late = result.time >= min(SETTLE_TIME, 0.5 * float(result.time[-1]))
    lap2 = float(np.sqrt(np.mean(err[late] ** 2)))
    return {
        "speed_mean_m_s": float(np.mean(v)),
        "speed_max_m_s": float(np.max(v)),
        "amplitude_mean_deg": float(np.mean(amplitude)),
        "amplitude_max_deg": float(np.max(amplitude)),
        "bias_abs_mean_deg": float(np.mean(np.abs(bias))),
        "input_mapped_fraction": mapped,
        "no_input_fraction": float(np.mean(np.all(result.control == 0.0, axis=1))),
        "lost_circle": bool(lap2 > TRACKING_BOUND),
    }


# ---------------------------------------------------------------------- expectation
def expectation(facts: list[dict], controller: str, rows: list[dict]) -> tuple[str, dict]:
    """The paper's claim, measured: at +-90 % (also +-50 %) the adaptive controller
    tracks much better than the non-adaptive one. The factor is non-adaptive RMSE over
    adaptive RMSE, for the uniform error and per mixed-sign pattern (same seed)."""
    lines, verdicts = [], {}
    for f in facts:
        if not any(math.isclose(abs(f["zeta"]), m) for m in (0.5, 0.9)):
            continue
        z = zeta_label(f["zeta"])
        factor = (
            f["non_adaptive"] / f["adaptive"]
            if f["adaptive"] and f["non_adaptive"] is not None else None
        )
        am = {r["seed"]: r["rmse_position_m"]
              for r in select(rows, controller, "adaptive", f["zeta"], "mixed")}
        nm = {r["seed"]: r["rmse_position_m"]
              for r in select(rows, controller, "non-adaptive", f["zeta"], "mixed")}
        seeds = sorted(set(am) & set(nm))
        factors = np.array([nm[s] / am[s] for s in seeds if am[s] > 0])
        mixed_median = float(np.median(factors)) if factors.size else None
        verdicts[z] = {
            "uniform_factor": factor,
            "uniform_much_better": factor is not None and factor >= MUCH_BETTER,
            "mixed_median_factor": mixed_median,
            "mixed_adaptive_better": int(np.sum(factors > 1.0)),
            "mixed_much_better": int(np.sum(factors >= MUCH_BETTER)),
            "mixed_patterns": int(factors.size),
        }
        verdict = "much better" if verdicts[z]["uniform_much_better"] else "NOT much better"
        text = (
            f"- {controller}, {z}, uniform: non-adaptive / adaptive = {fmt(factor, 2)} "
            f"(adaptive {fmt(f['adaptive'])} m, non-adaptive {fmt(f['non_adaptive'])} m: "
            f"{verdict})"
        )
        if factors.size:
            text += (
                f"; mixed signs: median factor {fmt(mixed_median, 2)}, adaptive better in "
                f"{verdicts[z]['mixed_adaptive_better']} of {factors.size} and much better "
                f"in {verdicts[z]['mixed_much_better']}"
            )
        lines.append(text + ".")
    return "\n".join(lines), verdicts


def discussion(rows: list[dict], config: StudyConfig) -> str:
    """What the measurements say about the paper's Fig. 5 and 6."""
    lines = []
    for order in config.cases.orders:
        c = f"sac{order}"
        oracle = find_run(rows, c, "oracle")
        if oracle is None:
            continue
        o = oracle["rmse_position_m"]
        lines.append(
            f"**{c}.** The oracle tracks the circle with {fmt(o)} m RMSE "
            f"({fmt(oracle['rmse_position_after_settle_m'])} m after "
            f"{config.cases.settle_time:g} s), at {fmt(oracle['speed_mean_m_s'])} m/s on average "
            f"(the reference's {SPEED:.4f}), amplitude {fmt(oracle['amplitude_mean_deg'], 2)} "
            f"deg and |bias| {fmt(oracle['bias_abs_mean_deg'], 2)} deg on average."
        )
        _, verdicts = expectation(rmse_table(rows, config, c)[1], c, rows)
        claims = []
        for zeta in config.cases.zetas:
            v = verdicts.get(zeta_label(zeta))
            if v is None or not math.isclose(abs(zeta), 0.9):
                continue
            agree = v["uniform_much_better"] and (
                v["mixed_median_factor"] is None or v["mixed_median_factor"] >= MUCH_BETTER
            )
            claims.append(
                f"at {zeta_label(zeta)} the measurement {'agrees' if agree else 'DISAGREES'} "
                f"(non-adaptive / adaptive RMSE {fmt(v['uniform_factor'], 2)} uniform, median "
                f"{fmt(v['mixed_median_factor'], 2)} over {v['mixed_patterns']} mixed "
                f"patterns, much better in {v['mixed_much_better']} of them)"
            )
        if claims:
            lines.append(
                "The paper's claim, adaptive much better than non-adaptive with 90 % wrong "
                f"parameters (ratio >= {MUCH_BETTER:g}): " + "; ".join(claims) + "."
            )
        for variant in ("adaptive", "non-adaptive"):
            runs = [r for r in rows if r["controller"] == c and r["variant"] == variant]
            lost = [r for r in runs if r["lost_circle"]]
            if not runs:
                continue
            by_zeta = ", ".join(
                f"{zeta_label(z)}: {sum(1 for r in lost if math.isclose(r['zeta'], z))}"
                for z in config.cases.zetas
            )
            fast = sum(1 for r in lost if r["speed_max_m_s"] > 3.0 * SPEED)
            coast = sum(1 for r in lost if r["no_input_fraction"] >= COASTING)
            lines.append(
                f"{variant.capitalize()}: {len(lost)} of {len(runs)} runs lose the circle "
                f"(RMSE over the second lap above {TRACKING_BOUND:g} m; per zeta {by_zeta}); "
                f"{fast} of those swim faster than 3 x the reference's speed at some point, "
                f"and {coast} coast: the tail gets no input in at least {COASTING:.0%} of "
                "their samples."
            )
        for zeta in config.cases.zetas:
            a = find_run(rows, c, "adaptive", zeta, pattern="uniform")
            if a is None or not a["lost_circle"]:
                continue
            names = [k[len("final_rel_error_"):] for k in a if k.startswith("final_rel_error_")]
            near = [n for n in names if abs(a[f"final_rel_error_{n}"]) <= 0.1]
            far = [n for n in names if abs(a[f"final_rel_error_{n}"]) > 0.5]
            lines.append(
                f"The adaptive run at {zeta_label(zeta)} (uniform) loses the circle "
                f"({fmt(a['rmse_position_m'])} m; the tail's mean amplitude "
                f"{fmt(a['amplitude_mean_deg'], 2)} deg against the oracle's "
                f"{fmt(oracle['amplitude_mean_deg'], 2)}). Its final estimate has "
                f"{', '.join(near) or 'no lump'} within 10 % of theta* and "
                f"{', '.join(far) or 'no lump'} still off by more than 50 %. A uniform "
                "error scales every term of (33)-(35) by the same factor, so the "
                "non-adaptive model's steady turns, the circle itself, are the true ones "
                "and only its time scale is wrong; an estimate that corrects some lumps "
                "and not the others no longer has that balance."
            )
        adaptive = [r for r in rows if r["controller"] == c and r["variant"] == "adaptive"
                    and r["pattern"] != "unknown"]
        if adaptive:
            lines.append(parameter_paragraph(adaptive))
    lines.append(
        "The paper shows paths and parameter errors only (Fig. 5 and 6), no numbers, and "
        "its true parameters come from a reference we do not have; ours are identified "
        "from the real robot's runs. Where the factors above are below the paper's "
        "\"much better\", that is the measurement, not a tuning target: the "
        "configuration was chosen on the oracle alone."
    )
    return "\n\n".join(lines)


def parameter_paragraph(adaptive: list[dict], tolerance: float = 0.1) -> str:
    """Which lumped parameters the adaptive runs identify (Fig. 6), in numbers."""
    names = [k[len("final_rel_error_"):] for k in adaptive[0] if k.startswith("final_rel_error_")]
    med = {n: float(np.median([abs(r[f"final_rel_error_{n}"]) for r in adaptive])) for n in names}
    good = [n for n in names if med[n] <= tolerance]
    bad = sorted((n for n in names if med[n] > tolerance), key=lambda n: -med[n])
    norm = np.array([r["final_param_norm_rel_error"] for r in adaptive])
    worst = ", ".join(f"{n} ({fmt(med[n], 2)})" for n in bad[:5]) or "none"
    return (
        f"Parameter estimates (Fig. 6): over the {len(adaptive)} adaptive runs, {len(good)} "
        f"of the {len(names)} lumped parameters end within {tolerance:.0%} of theta* in the "
        f"median run ({', '.join(good) or 'none'}); the worst (median final |relative "
        f"error|) are {worst}. ||theta - theta*|| / ||theta*|| ends at "
        f"{fmt(float(np.median(norm)))} in the median run (range {fmt(float(norm.min()))} "
        f"to {fmt(float(norm.max()))}). Partial convergence, as the paper reports: the "
        "slow circle excites little beyond one steady turn."
    )


# ---------------------------------------------------------------------- figures
def figure_tail(spec: StudySpec, config: StudyConfig, records, controller: str,
                out: Path) -> list[str]:
    """The tail's amplitude and bias (deg) and the speed over time: oracle, and adaptive
    and non-adaptive at +-90 % (uniform)."""
    plt = pyplot()
    picks = [("oracle", records.get((controller, "oracle", 0.0, None)))]
    for zeta in focus(spec, config) or list(config.cases.zetas)[:2]:
        for variant in ("adaptive", "non-adaptive"):
            picks.append((f"{variant} {zeta_label(zeta)}",
                          records.get((controller, variant, round(zeta, 6), None))))
    picks = [(label, r) for label, r in picks if r is not None]
    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    for k, (label, r) in enumerate(picks):
        amplitude, bias = (np.asarray(a) for a in _tail_deg(jnp.asarray(r.control)))
        color = "k" if label == "oracle" else f"C{k}"
        axes[0].step(r.time[:-1], amplitude, where="post", lw=0.7, color=color, label=label)
        axes[1].step(r.time[:-1], bias, where="post", lw=0.7, color=color)
        axes[2].plot(r.time, np.hypot(r.state[:, 3], r.state[:, 4]), lw=0.8, color=color)
    axes[2].axhline(SPEED, color="0.5", ls="--", lw=0.8, label="reference speed")
    axes[0].set_ylabel("amplitude (deg)")
    axes[1].set_ylabel("bias (deg)")
    axes[2].set_ylabel("speed (m/s)")
    axes[2].set_yscale("log")
    axes[2].set_xlabel("time (s)")
    axes[0].legend(fontsize="small", ncol=3)
    axes[2].legend(fontsize="small")
    axes[0].set_title(f"{controller}: the tail (the applied, reachable inputs) and the speed",
                      loc="left")
    fig.tight_layout()
    stem = f"tail_inputs_{controller}"
    save_figure(fig, out / stem)
    plt.close(fig)
    return [stem]


# ---------------------------------------------------------------------- the study
def run_fish_study(
    out_dir: str | Path,
    *,
    quick: bool = False,
    seeds: int | None = None,
    orders: Sequence[int] = (2,),
    progress: bool = True,
    duration: float | None = None,
    zetas: Sequence[float] = ZETAS,
    oracle_starts: bool = True,
    save_runs: bool = True,
    cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
    estimator: str = "paper",
    cost: str = "paper",
    **overrides: Any,
) -> dict[str, Any]:
    """Run the fish study (Fig. 5 and 6) and write its results into ``out_dir``.

    Parameters
    ----------
    out_dir:
        Output folder (created): ``metrics.json``, ``metrics.csv``, ``summary.md``,
        ``config.json``, ``timing.json``, ``oracle_starts.json``, figures
        ``fig5_paths_sac*`` (and ``fig5_paths_mixed_seed0_sac*``),
        ``fig6_parameter_errors_sac*``, ``controls_sac*``, ``tail_inputs_sac*`` and
        ``position_errors_sac*`` (PNG and SVG), and ``runs/*.npz`` (the uniform-error,
        first mixed-pattern and oracle runs).
    quick:
        A short version for CI: 60 s runs, one mixed pattern per zeta.
    seeds:
        Mixed-sign patterns per zeta (default 10, or 1 with ``quick``).
    orders:
        SAC orders (2 is the paper's controller; ``(1, 2)`` runs both).
    progress:
        Show a progress bar.
    duration:
        Run length in s (default 360, two laps; 60 with ``quick``).
    zetas:
        Initial relative parameter errors.
    oracle_starts:
        Also run the oracle from [`ORACLE_STARTS`][asap.studies.fish.ORACLE_STARTS] (in the same
        batch).
    save_runs:
        Also save the uniform-error and oracle runs as ``.npz``.
    estimator:
        The named estimator configuration
        ([`ESTIMATORS`][asap.studies.settings.ESTIMATORS]): ``"paper"`` or ``"scaled"``.
    cost:
        SAC's cost ([`COSTS`][asap.studies.fish.COSTS]): ``"paper"`` or ``"heading"``.
    cache_dir:
        Folder of JAX's persistent compilation cache; ``None`` compiles afresh.
    **overrides:
        Any other [`asap.studies.settings`][asap.studies.settings] field, by name (e.g. ``R_diag``).

    Returns
    -------
    dict
        ``runs`` (the rows of ``metrics.json``), ``oracle_starts``, ``facts``,
        ``verdicts``, ``timing``, ``config``, ``files`` and ``markdown`` (the summary).
    """
    config = fish_config(
        quick=quick, seeds=seeds, orders=orders, duration=duration, zetas=zetas,
        **{**estimator_settings(estimator), **overrides},
    )
    command = ["asap", "reproduce", "fish", "--out", str(out_dir)]
    if quick:
        command.append("--quick")
    if seeds is not None:
        command += ["--seeds", str(seeds)]
    if tuple(orders) != (2,):
        command += ["--orders", *map(str, orders)]
    if estimator != "paper":
        command += ["--estimator", estimator]
    if cost != "paper":
        command += ["--cost", cost]
    spec = fish_spec(oracle_starts=oracle_starts, cost=cost)  # refuses an unknown cost now
    return run_study(
        spec, config, out_dir, progress=progress,
        command=shlex.join(command), save_runs=save_runs, cache_dir=cache_dir,
    )


__all__ = [
    "CHOICES",
    "CHOICES_HEADING",
    "COSTS",
    "ORACLE_STARTS",
    "fish_config",
    "fish_cost",
    "fish_course",
    "fish_heading_cost",
    "fish_estimator",
    "fish_input_map",
    "fish_model",
    "fish_plant",
    "fish_reference",
    "fish_spec",
    "run_fish_study",
]
