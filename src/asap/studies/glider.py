"""The paper's glider study (Figs. 3 and 4): ``asap reproduce glider --out DIR``.

Settings of the paper: second-order SAC with ``T = 3 s``, ``ts = 0.1 s``, the cost
``J_1`` with ``Q_J = diag(1e4, 1e4, 0, 0, 0, 0)`` and ``P_J = diag(1e3, 1e3, 0, 0, 0, 0)``,
the reference ``x_d = 0.2 t``, ``z_d = 3 sin^2(2 pi t / 200)``, and one discrete RLS
(15)-(17) per state equation (27)-(29) with ``P(0) = 5e4 I``, started from
``theta(0) = (1 + zeta) theta*``. The glider is [`asap.models.glider`][asap.models.glider] (the 18
lumped parameters, the sign-corrected (21)-(23), Grace's parameter values).

What the paper leaves open is chosen here, once, on the **oracle** (SAC with the true
parameters) and never on the adaptive or non-adaptive results: see `CHOICES`,
which the summary repeats.
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from asap.compilation import DEFAULT_CACHE_DIR
from asap.cost import QuadraticTrackingCost
from asap.models.glider import M0_BOUND, RP1_BOUND, glider
from asap.studies.cases import zeta_label
from asap.studies.report import find_run, fmt, select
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

HORIZON = 3.0
TS = 0.1
Q_DIAG = (1e4, 1e4, 0.0, 0.0, 0.0, 0.0)
P_DIAG = (1e3, 1e3, 0.0, 0.0, 0.0, 0.0)
P0 = 5e4
ZETAS = (0.25, -0.25, 0.5, -0.5)
DURATION = 400.0
"""Four dives of the reference (its depth has a period of 100 s)."""
SETTLE_TIME = 100.0
R_SCALE = 10.0
R_DIAG = (R_SCALE / RP1_BOUND**2, R_SCALE / M0_BOUND**2)
"""``R = 10 diag(1 / rp1_max^2, 1 / m0_max^2)``: each input weighted by its range."""
X0 = (0.0, 0.0, 0.0, 0.2, 0.0, 0.0)
"""On the reference at the surface, level, moving forward at the reference's 0.2 m/s."""
NOMINAL = "last"
QUICK_DURATION = 60.0
QUICK_SEEDS = 1
EXAMPLE_RATE_LIMITS = (0.005, 0.02)
"""A slow mass shifter (5 mm/s) and buoyancy pump (20 g/s): an example for ``rate_limits``."""
ACTUATED_HORIZON = 10.0
"""The actuator-aware configuration's horizon (s): the time the buoyancy pump, which drives
the dives, needs to cross its range at 20 g/s (0.2 kg); a single-action prediction is linear
in its length, so a long one is cheap."""
ACTUATED_NOMINAL = "zero"
"""Between actions the actuators hold their positions (zero rate)."""


def actuated_R_diag(rate_limits: Sequence[float]) -> tuple[float, ...]:
    """``R = 10 diag(1 / rate_max^2)``: each rate weighed by its limit, with the scale of
    the paper configuration's ``R`` (which weighs each position by its range)."""
    return tuple(R_SCALE / float(r) ** 2 for r in rate_limits)

CHOICES = """\
- **Initial state** x0 = (0, 0, 0, 0.2 m/s, 0, 0): on the reference at the surface,
  level, moving forward at the reference's speed, so the runs measure tracking, not
  a start-up transient.
- **Nominal control between actions: the last applied control** (`nominal="last"`).
  A glider's buoyancy pump and mass shifter hold their setting; coasting at neutral
  buoyancy and a centred mass (`"zero"`) is not a glide. Measured on the oracle over
  200 s (R = diag(400, 100)): 0.032 m RMSE with "last", 0.13 m with "zero", and one
  of the +-50 % non-adaptive runs lost the track entirely (7 m) with "zero".
- **R = 10 diag(1/rp1_max^2, 1/m0_max^2) = diag(4000, 1000)** (rp1 in m, m0 in kg):
  each input weighted by its range so that neither is favoured by its units; the scale
  10 is the best of 1e-1 ... 1e3 for the **oracle** over 200 s (oracle RMSE 0.18, 0.14,
  0.032, 0.026, 0.079, 0.35 m for scales 0.1, 1/400 (R = 1), 1, 10, 100, 1000). It was
  never tuned on the adaptive or non-adaptive runs.
- **SAC's action search**: the library defaults (lambda_max = 8 ts, three halvings,
  tau over the whole horizon, beta = 1.6); actions commit into the planned control.
- **Input bounds** |rp1| <= 0.05 m, |m0| <= 0.1 kg (glider-parameters.md, the same as
  the NMPC anchor).
- **Estimator**: the library's discrete RLS in its stable form (the printed (16) with
  P(k+1)), m = 1 + phi^T phi, filter pole 1 rad/s as in the paper, zero-order hold of
  the sampled signals; every one of the 18 lumped parameters unknown; one RLS per
  state equation (27)-(29), each P(0) = 5e4 I.
- **Errors**: uniform, every lumped parameter scaled by 1 + zeta (the paper's
  (1 +- zeta) theta*); mixed, each parameter off by zeta in a random direction (fixed
  seeds; the +zeta and -zeta patterns of one seed are mirror images).
- **Run length** 400 s (four dives); "after 100 s" skips the first dive.
- **Actuators**: instant unless `rate_limits` is given. Then the plant's actuators ramp
  toward their commands at up to those rates, and by default SAC runs its
  **actuator-aware configuration**: rp1 and m0 are states of its model
  (`asap.actuators.with_actuators`), its inputs their rates bounded by the limits,
  T = 10 s (the time the pump needs to cross its 0.2 kg range at 20 g/s; 3 and 6 s
  left m0 at a bound 28 % and 9 % of the time), nominal "zero" (hold the actuators),
  R = 10 diag(1/rate_max^2) (each rate weighed by its limit, the scale of the
  paper's R); the estimator regresses on the actuators' positions. The paper's SAC
  with slow actuators is `--configuration paper`.
- **Oracle**: SAC with the true parameters, one run (it has no error to vary).
- **Diverged**: stopped on a non-finite value, or a position error above 5 m.
"""


def glider_reference(t: jnp.ndarray) -> jnp.ndarray:
    """``x*(t) = (0.2 t, 3 sin^2(2 pi t / 200), 0, 0, 0, 0)``: dives while moving on."""
    return jnp.array(
        [0.2 * t, 3.0 * jnp.sin(2.0 * jnp.pi * t / 200.0) ** 2, 0.0, 0.0, 0.0, 0.0]
    )


def glider_cost() -> QuadraticTrackingCost:
    """``J_1`` of the paper (the implementation's 1/2 only rescales it against R)."""
    return QuadraticTrackingCost(np.diag(Q_DIAG), np.diag(P_DIAG), glider_reference)


def glider_config(
    *,
    quick: bool = False,
    seeds: int | None = None,
    orders: Sequence[int] = (2,),
    rate_limits: Sequence[float] | None = None,
    duration: float | None = None,
    zetas: Sequence[float] = ZETAS,
    configuration: str | None = None,
    **overrides: Any,
) -> StudyConfig:
    """The study's configuration (``quick``: 60 s runs, one mixed pattern per zeta).

    ``configuration`` names SAC's: ``"paper"`` (the default with instant actuators) or
    ``"actuator-aware"`` (the default with ``rate_limits``: the actuators in the model,
    a horizon of [`ACTUATED_HORIZON`][asap.studies.glider.ACTUATED_HORIZON], the rates
    weighed by [`actuated_R_diag`][asap.studies.glider.actuated_R_diag]).
    """
    if configuration is None:
        configuration = "paper" if rate_limits is None else "actuator-aware"
    if configuration == "actuator-aware":
        if rate_limits is None:
            raise ValueError("the actuator-aware configuration needs rate_limits")
        controller = ControllerSettings(
            horizon=ACTUATED_HORIZON, ts=TS, Q_diag=Q_DIAG, P_diag=P_DIAG,
            R_diag=actuated_R_diag(rate_limits), nominal=ACTUATED_NOMINAL,
            configuration=configuration,
        )
    else:
        controller = ControllerSettings(
            horizon=HORIZON, ts=TS, Q_diag=Q_DIAG, P_diag=P_DIAG, R_diag=R_DIAG,
            nominal=NOMINAL, configuration=configuration,
        )
    return study_config(
        "glider",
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
        controller=controller,
        estimator=EstimatorSettings(p0=P0),
        plant=PlantSettings(
            x0=X0,
            rate_limits=None if rate_limits is None else tuple(float(r) for r in rate_limits),
        ),
    )


def glider_spec() -> StudySpec:
    """The glider, its cost, labels and the discussion of the results."""
    plant = glider()
    return StudySpec(
        name="glider",
        plant=plant,
        cost=glider_cost(),
        position=(0, 1),
        position_labels=("x (m)", "z, depth (m)"),
        invert_vertical=True,
        param_groups=(
            ("theta_1 (v1, (27))", tuple(range(0, 6))),
            ("theta_2 (v3, (28))", tuple(range(6, 12))),
            ("theta_3 (w2, (29))", tuple(range(12, 18))),
        ),
        choices=CHOICES,
        discussion=discussion,
    )


def discussion(rows: list[dict], config: StudyConfig) -> str:
    """What the measurements say about the paper's claims (Fig. 3, Fig. 4)."""
    lines = []
    for order in config.cases.orders:
        c = f"sac{order}"
        oracle = find_run(rows, c, "oracle")
        if oracle is None:
            continue
        o = oracle["rmse_position_m"]
        late = oracle["rmse_position_after_100s_m"]
        lines.append(
            f"**{c}.** The oracle tracks with {fmt(o)} m RMSE"
            + (f" ({fmt(late)} m after 100 s)." if late is not None else ".")
        )
        for zeta in config.cases.zetas:
            if not math.isclose(abs(zeta), 0.5):
                continue
            a = find_run(rows, c, "adaptive", zeta, pattern="uniform")
            n = find_run(rows, c, "non-adaptive", zeta, pattern="uniform")
            am = select(rows, c, "adaptive", zeta, "mixed")
            nm = select(rows, c, "non-adaptive", zeta, "mixed")
            if a is None or n is None:
                continue
            text = (
                f"At {zeta_label(zeta)}, uniform: adaptive {fmt(a['rmse_position_m'])} m "
                f"({fmt(a['rmse_position_m'] / o, 2)} x oracle), non-adaptive "
                f"{fmt(n['rmse_position_m'])} m ({fmt(n['rmse_position_m'] / o, 2)} x)."
            )
            if am and nm:
                ar = np.array([r["rmse_position_m"] for r in am])
                nr = np.array([r["rmse_position_m"] for r in nm])
                better = int(np.sum(ar < nr))
                text += (
                    f" Mixed signs ({len(am)} patterns): adaptive median {fmt(np.median(ar))} m"
                    f" (worst {fmt(ar.max())}), non-adaptive median {fmt(np.median(nr))} m "
                    f"(worst {fmt(nr.max())}); adaptive better in {better} of {len(am)}."
                )
            lines.append(text)
        adaptive = [r for r in rows if r["controller"] == c and r["variant"] == "adaptive"
                    and r["pattern"] != "unknown"]
        late_all = [r["rmse_position_after_100s_m"] for r in adaptive]
        if late is not None and late_all and None not in late_all:
            lines.append(
                f"After the first dive (t > 100 s) every one of the {len(adaptive)} adaptive "
                f"runs is within {fmt(max(late_all) / late, 2)} x the oracle's RMSE "
                "(the whole-run ratios above include the estimator's first seconds)."
            )
        if adaptive:
            lines.append(parameter_paragraph(adaptive))
        lines.append(actuator_paragraph(oracle, config))
    lines.append(
        "Why uniform errors hurt less than the paper suggests: scaling *all* 18 lumped "
        "parameters by the same factor scales every acceleration of (27)-(29) by it, so the "
        "model's steady glides (where forces balance) are exactly the true ones; only its "
        "transients are too fast or too slow. Mixed-sign errors change the trim itself "
        "(buoyancy against drag, lift against moment), which is where estimation matters. "
        "The paper shows plots, not numbers, so these ratios are ours."
    )
    return "\n\n".join(lines)


def actuator_paragraph(oracle: dict, config: StudyConfig) -> str:
    """How much the result leans on the actuators' speed."""
    stats = (
        f"the oracle's m0 reverses {oracle['m0_reversals_per_100s']:.0f} times per 100 s, "
        f"travels {fmt(oracle['m0_total_variation_per_100s'])} kg per 100 s and spends "
        f"{100 * oracle['m0_time_at_bounds']:.0f} % of the time at a bound; its rp1 "
        f"reverses {oracle['rp1_reversals_per_100s']:.0f} times per 100 s"
    )
    if config.plant.rate_limits is None:
        return (
            f"Actuators: these runs assume instant actuators, and SAC uses them: {stats}. "
            "SAC's single actions are short bursts on top of the held control. Slow "
            "actuators are flown with `rate_limits` "
            f"(e.g. `--rate-limits {EXAMPLE_RATE_LIMITS[0]} {EXAMPLE_RATE_LIMITS[1]}`: "
            "5 mm/s for the mass, 20 g/s for the pump), by the actuator-aware configuration "
            "that has them in its model."
        )
    aware = config.controller.configuration == "actuator-aware"
    head = (
        f"Actuators: rate-limited ({config.plant.rate_limits[0]:g} m/s for rp1, "
        f"{config.plant.rate_limits[1]:g} kg/s for m0); {stats} (the actuators' positions). "
        f"The oracle's RMSE is {fmt(oracle['rmse_position_m'])} m here"
    )
    if not aware:
        return head + (
            ": the paper's SAC predicts with actuators that follow its commands and plans "
            "bursts that a slow actuator cannot deliver. The actuator-aware configuration "
            "(`--configuration actuator-aware`, the default with rate limits) carries rp1 and "
            "m0 as states of its model, with their rates as inputs."
        )
    return head + (
        f", with the actuator-aware configuration: rp1 and m0 are states of SAC's model and "
        f"its inputs their rates, bounded by the limits, so that every plan and every "
        f"applied rate keeps the actuators in their bounds; T = "
        f"{config.controller.horizon:g} s, the time the pump needs to cross its range, and "
        f"R weighs each rate by its limit." + instant_comparison(oracle, config)
    )


def instant_comparison(oracle: dict, config: StudyConfig) -> str:
    """The oracle against the committed instant-actuator study and the NMPC, where their
    result files are at hand (``benchmarks/results/``)."""
    root = Path(__file__).resolve().parents[3] / "benchmarks" / "results"
    parts = []
    try:
        rows = json.loads((root / "glider" / "metrics.json").read_text())
        instant = next(r for r in rows if r["variant"] == "oracle"
                       and r["controller"] == oracle["controller"])
        parts.append(
            f" With instant actuators (the committed study, {instant['duration_s']:g} s) the "
            f"paper's oracle tracks at {fmt(instant['rmse_position_m'])} m and reverses m0 "
            f"{instant['m0_reversals_per_100s']:.0f} times per 100 s."
        )
    except (OSError, ValueError, KeyError, TypeError, StopIteration):
        pass
    for name in ("nmpc-400s.json", "nmpc-60s.json"):
        try:
            data = json.loads((root / name).read_text())["baseline"]
            r = next(r for r in data["scenarios"] if r["scenario"] == "rate-limited")
        except (OSError, ValueError, KeyError, TypeError, StopIteration):
            continue
        parts.append(
            f" The NMPC with rate constraints (T = {r['nmpc']['horizon_s']:g} s, "
            f"{r['duration_s']:g} s run, `{name}`) tracks at {fmt(r['nmpc']['rmse_m'])} m with "
            f"{r['nmpc']['m0_reversals_per_100s']:.0f} m0 reversals per 100 s; the "
            f"actuator-aware SAC there at {fmt(r['best_sac']['rmse_m'])} m with "
            f"{r['best_sac']['m0_reversals_per_100s']:.0f}."
        )
        break
    return "".join(parts)


def parameter_paragraph(adaptive: list[dict], tolerance: float = 0.1) -> str:
    """Which lumped parameters the adaptive runs identify (Fig. 4), in numbers."""
    names = [k[len("final_rel_error_"):] for k in adaptive[0] if k.startswith("final_rel_error_")]
    med = {n: float(np.median([abs(r[f"final_rel_error_{n}"]) for r in adaptive])) for n in names}
    good = [n for n in names if med[n] <= tolerance]
    bad = sorted((n for n in names if med[n] > tolerance), key=lambda n: -med[n])
    rms = np.array([r["final_param_rel_error"] for r in adaptive])
    start = np.array([r["initial_param_rel_error"] for r in adaptive])
    norm = np.array([r["final_param_norm_rel_error"] for r in adaptive])
    start_norm = np.median([abs(r["zeta"]) for r in adaptive])
    worst = ", ".join(f"{n} ({fmt(med[n], 2)})" for n in bad[:6])
    return (
        f"Parameter estimates (Fig. 4): partial convergence, as the paper reports. Over the "
        f"{len(adaptive)} adaptive runs, {len(good)} of the {len(names)} lumped parameters "
        f"end within {tolerance:.0%} of theta* in the median run ({', '.join(good) or 'none'}); "
        f"the others stay off or drift, the worst (median final |relative error|) being "
        f"{worst}. Those multiply terms that these glides hardly excite (the heave velocity v3 "
        f"and the angle of attack stay small), and their relative errors dominate the RMS "
        f"over all 18: it goes from {fmt(np.median(start))} "
        f"to {fmt(np.median(rms))} (median; range {fmt(rms.min())} to {fmt(rms.max())}), "
        f"while ||theta - theta*|| / ||theta*|| goes from {fmt(start_norm)} to "
        f"{fmt(np.median(norm))}. The tracking needs the predicted motion right along the "
        "flown trajectory, not every parameter."
    )


def run_glider_study(
    out_dir: str | Path,
    *,
    quick: bool = False,
    seeds: int | None = None,
    orders: Sequence[int] = (2,),
    progress: bool = True,
    rate_limits: Sequence[float] | None = None,
    duration: float | None = None,
    zetas: Sequence[float] = ZETAS,
    configuration: str | None = None,
    save_runs: bool = True,
    cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
    estimator: str = "paper",
    **overrides: Any,
) -> dict[str, Any]:
    """Run the glider study and write its results into ``out_dir``.

    Parameters
    ----------
    out_dir:
        Output folder (created): ``metrics.json``, ``metrics.csv``, ``summary.md``,
        ``config.json``, ``timing.json``, figures ``fig3_paths_sac*``,
        ``fig4_parameter_errors_sac*``, ``controls_sac*``, ``position_errors_sac*`` (PNG
        and SVG) and ``runs/*.npz`` (the uniform-error and oracle runs).
    quick:
        A short version for CI: 60 s runs, one mixed pattern per zeta.
    seeds:
        Mixed-sign patterns per zeta (default 10, or 1 with ``quick``).
    orders:
        SAC orders (2 is the paper's controller; ``(1, 2)`` runs both).
    progress:
        Show a progress bar.
    rate_limits:
        ``(rp1 rate in m/s, m0 rate in kg/s)`` of slow actuators, or ``None`` for
        instant ones; e.g. [`EXAMPLE_RATE_LIMITS`][asap.studies.glider.EXAMPLE_RATE_LIMITS].
    duration:
        Run length in s (default 400, or 60 with ``quick``).
    zetas:
        Initial relative parameter errors.
    configuration:
        SAC's configuration, ``"paper"`` or ``"actuator-aware"`` (see
        [`glider_config`][asap.studies.glider.glider_config]); by default the paper's with
        instant actuators and the actuator-aware one with ``rate_limits``.
    save_runs:
        Also save the uniform-error and oracle runs as ``.npz``.
    estimator:
        The named estimator configuration
        ([`ESTIMATORS`][asap.studies.settings.ESTIMATORS]): ``"paper"`` or ``"scaled"``.
    cache_dir:
        Folder of JAX's persistent compilation cache (a second run then compiles in
        seconds); ``None`` compiles afresh. Ignored when a cache is already configured.
    **overrides:
        Any other [`asap.studies.settings`][asap.studies.settings] field, by name (e.g. ``R_diag``).

    Returns
    -------
    dict
        ``runs`` (the rows of ``metrics.json``), ``facts``, ``verdicts``, ``timing``,
        ``config``, ``files`` and ``markdown`` (the summary).
    """
    overrides = {**estimator_settings(estimator), **overrides}
    config = glider_config(
        quick=quick, seeds=seeds, orders=orders, rate_limits=rate_limits, duration=duration,
        zetas=zetas, configuration=configuration, **overrides,
    )
    command = ["asap", "reproduce", "glider", "--out", str(out_dir)]
    if quick:
        command.append("--quick")
    if seeds is not None:
        command += ["--seeds", str(seeds)]
    if tuple(orders) != (2,):
        command += ["--orders", *map(str, orders)]
    if rate_limits is not None:
        command += ["--rate-limits", *map(str, rate_limits)]
    if configuration is not None:
        command += ["--configuration", configuration]
    if estimator != "paper":
        command += ["--estimator", estimator]
    return run_study(
        glider_spec(), config, out_dir, progress=progress, command=shlex.join(command),
        save_runs=save_runs, cache_dir=cache_dir,
    )


__all__ = [
    "CHOICES",
    "EXAMPLE_RATE_LIMITS",
    "glider_config",
    "glider_cost",
    "glider_reference",
    "glider_spec",
    "run_glider_study",
]
