"""The NMPC baseline ([`asap.baselines`][asap.baselines]) side by side with second-order SAC.

The same glider scenarios, plant, horizon, sample, tracking cost, input bounds and
initial state for both; what differs is the controller, and each is timed per step as
its own closed loop runs it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from asap.adaptive import AdaptiveSAC
from asap.baselines import NMPC, run_nmpc
from asap.bench.targets import TARGETS
from asap.controller import SAC
from asap.provenance import load_average
from asap.simulation import SimulationResult, simulate
from asap.studies.controllers import default_estimator, make_sac, study_estimator
from asap.studies.glider import EXAMPLE_RATE_LIMITS, glider_config, glider_spec
from asap.studies.metrics import input_switching, physical_inputs, position_error
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec

BASELINE_DURATION = 60.0
"""Default length (s) of each NMPC scenario: the first dive of the glider's reference
down to 3 m (at 50 s) and the start of the climb; the NMPC takes tens of ms per step."""
BASELINE_ZETA = 0.5
"""Initial relative error of every lumped parameter in the adaptive scenario (+50 %)."""
BASELINE_SCENARIOS = ("true-params", "rate-limited", "adaptive", "adaptive-rate-limited")
"""``true-params``: every controller with theta*, instant actuators. ``rate-limited``: the
glider study's slow actuators on the plant (5 mm/s, 20 g/s), which the NMPC has as
constraints and the actuator-aware SAC in its model (the paper's SAC cannot hold them).
``adaptive``: certainty-equivalent from ``(1 + zeta) theta*`` with the study's RLS (same
estimator for all). ``adaptive-rate-limited``: both at once."""
BEST_SAC = {"instant": "paper", "rate-limited": "actuator-aware"}
"""The best SAC configuration by actuators: the paper's with instant ones, the
actuator-aware one (the actuators in the model, T = 10 s) with slow ones."""


def _controller_summary(result: SimulationResult, spec: StudySpec, ts: float) -> dict[str, Any]:
    """One controller's closed loop in figures: its step times, position RMSE, whether
    it diverged, and how often each input reverses and sits at a bound.

    Parameters
    ----------
    result:
        The closed loop (its ``cycle_time`` is the controller's time per step).
    spec:
        The study's system (plant bounds, input names, position states).
    ts:
        The sample (s), for the reversals per 100 s.
    """
    ms = np.asarray(result.cycle_time) * 1e3
    plant = spec.plant
    switching = input_switching(physical_inputs(result, plant.input_names), ts, plant.lower,
                                plant.upper, plant.input_names)
    out = {
        "step_ms_median": float(np.median(ms)),
        "step_ms_p95": float(np.percentile(ms, 95)),
        "step_ms_max": float(np.max(ms)),
        "rmse_m": float(np.sqrt(np.mean(position_error(result, spec.position) ** 2))),
        "diverged": bool(result.diverged),
    }
    for name in plant.input_names:
        for key in ("reversals_per_100s", "time_at_bounds"):
            out[f"{name}_{key}"] = float(switching[f"{name}_{key}"])
    return out


class Scenario(NamedTuple):
    """One scenario of the baseline: the system, the start and the actuators."""

    spec: StudySpec
    config: StudyConfig
    x0: np.ndarray
    t_final: float
    theta0: np.ndarray
    rates: tuple[float, ...] | None
    adaptive: bool


def fly_nmpc(scenario: Scenario, horizon: float) -> dict[str, Any]:
    """The NMPC of ``horizon`` (s) through a scenario, in figures."""
    spec, config = scenario.spec, scenario.config
    nmpc = NMPC(spec.plant, spec.cost, horizon, config.controller.ts,
                rate_limits=scenario.rates)
    res = run_nmpc(
        spec.plant, nmpc, scenario.x0, scenario.t_final, theta0=scenario.theta0,
        rate_limits=scenario.rates,
        estimator=default_estimator(spec.plant, config) if scenario.adaptive else None,
        substeps=config.plant.substeps,
    )
    out = _controller_summary(res, spec, config.controller.ts)
    out["horizon_s"] = float(horizon)
    out["solve_success_fraction"] = float(np.mean(res.info["success"]))
    out["iterations_median"] = float(np.median(res.info["iterations"]))
    return out


def fly_sac(scenario: Scenario, config: StudyConfig, sac: SAC) -> dict[str, Any]:
    """SAC of ``config`` (adaptive with the study's estimator in an adaptive scenario)
    through a scenario, in figures."""
    spec = scenario.spec
    controller = (AdaptiveSAC(sac, study_estimator(spec, config)) if scenario.adaptive
                  else sac)
    res = simulate(
        spec.plant, controller, scenario.x0, scenario.t_final,
        substeps=config.plant.substeps, theta=scenario.theta0, rate_limits=scenario.rates,
    )
    out = _controller_summary(res, spec, config.controller.ts)
    out["horizon_s"] = float(sac.horizon)
    out["configuration"] = config.controller.configuration
    return out


def run_baseline(
    duration: float = BASELINE_DURATION,
    scenarios: Sequence[str] = BASELINE_SCENARIOS,
    *,
    zeta: float = BASELINE_ZETA,
    order: int = 2,
    equal_horizon: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """NMPC (CasADi/IPOPT) and second-order SAC side by side on the glider.

    Same plant ([`asap.models.glider`][asap.models.glider], RK4 with 10 substeps per sample),
    horizon (3 s), sample (0.1 s), tracking cost (the study's ``Q``, ``P`` and reference), input
    bounds and initial state, in this process, one scenario after the other (see
    [`BASELINE_SCENARIOS`][asap.bench.nmpc.BASELINE_SCENARIOS]). The control weights differ, each
    the one its controller was tuned with (SAC's ``R`` weighs an action in eq. (10), the NMPC's
    the control in its objective). Per-step times: SAC's compiled cycle called from
    Python ([`asap.simulate`][asap.simulation.closed_loop.simulate]'s loop), the NMPC's estimator
    update and IPOPT solve ([`asap.baselines.run_nmpc`][asap.baselines.nmpc.run_nmpc]). CasADi must
    be installed.

    Parameters
    ----------
    duration:
        Length (s) of each scenario.
    scenarios:
        Which of [`BASELINE_SCENARIOS`][asap.bench.nmpc.BASELINE_SCENARIOS].
    zeta:
        Initial relative parameter error of the adaptive scenario.
    order:
        SAC's order (2, the paper's controller; 1 only to test this quickly).
    equal_horizon:
        Also run the NMPC at the best SAC's horizon where it differs from the paper's
        (``nmpc_equal_horizon``: like with like at the horizon single-action control
        makes cheap).
    progress:
        Called with a line per scenario.

    Returns
    -------
    dict
        ``scenarios``: per scenario the figures of ``nmpc`` (the paper's horizon),
        ``sac`` (the paper's configuration), ``best_sac`` (the configuration of
        ``asap.bench.nmpc.BEST_SAC`` for its actuators) and, with
        ``equal_horizon``, ``nmpc_equal_horizon``; each with RMSE, reversals and time at
        bounds of each input, and step time median, p95 and max. At the top level those
        of ``true-params`` (or the first run): ``nmpc_step_ms_median``,
        ``sac_step_ms_median``, ``nmpc_rmse_m``, ``sac_rmse_m``, their p95s, ``speedup``
        and ``goal_met``; and ``best_goal_met_all_scenarios``.
    """
    unknown = set(scenarios) - set(BASELINE_SCENARIOS)
    if unknown or not scenarios:
        raise ValueError(f"scenarios must be a non-empty subset of {BASELINE_SCENARIOS}, "
                         f"got {list(scenarios)}")
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    spec = glider_spec()
    config = glider_config(duration=float(duration))
    c = config.controller
    plant = spec.plant
    theta_star = spec.theta_star
    x0 = np.asarray(config.plant.x0)
    t_final = config.cases.duration
    substeps = config.plant.substeps
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    sac = make_sac(spec, config, order)
    rows = []
    for name in scenarios:
        if progress is not None:
            progress(f"baseline: {name}, {duration:g} s")
        slow = name in ("rate-limited", "adaptive-rate-limited")
        rates = EXAMPLE_RATE_LIMITS if slow else None
        adaptive = name.startswith("adaptive")
        theta0 = (1.0 + zeta) * theta_star if adaptive else theta_star
        best_name = BEST_SAC["rate-limited" if slow else "instant"]
        best_config = glider_config(duration=float(duration), rate_limits=rates,
                                    configuration=best_name)
        load_before = load_average()

        scenario = Scenario(spec, config, x0, t_final, theta0, rates, adaptive)
        n_sum = fly_nmpc(scenario, c.horizon)
        s_sum = fly_sac(scenario, config, sac)
        if best_name == "paper":
            b_sum = dict(s_sum)
        else:
            b_sum = fly_sac(scenario, best_config, make_sac(spec, best_config, order))
        long_sum = None
        best_horizon = best_config.controller.horizon
        if equal_horizon and not math.isclose(best_horizon, c.horizon):
            long_sum = fly_nmpc(scenario, best_horizon)
        speedup = n_sum["step_ms_median"] / s_sum["step_ms_median"]
        ratio = s_sum["rmse_m"] / n_sum["rmse_m"] if n_sum["rmse_m"] > 0 else math.inf
        b_speedup = n_sum["step_ms_median"] / b_sum["step_ms_median"]
        b_ratio = b_sum["rmse_m"] / n_sum["rmse_m"] if n_sum["rmse_m"] > 0 else math.inf
        row = {
            "scenario": name,
            "duration_s": float(t_final),
            "steps": int(round(t_final / c.ts)),
            "rate_limits": None if rates is None else dict(zip(plant.input_names,
                                                                map(float, rates), strict=True)),
            "nmpc_rate_constraints": rates is not None,
            "initial_parameter_error": float(zeta) if adaptive else 0.0,
            "nmpc": n_sum,
            "sac": s_sum,
            "best_sac": b_sum,
            "nmpc_equal_horizon": long_sum,
            "speedup": float(speedup),
            "rmse_ratio_sac_over_nmpc": float(ratio) if math.isfinite(ratio) else None,
            "best_speedup": float(b_speedup),
            "best_rmse_ratio_over_nmpc": float(b_ratio) if math.isfinite(b_ratio) else None,
            "best_m0_reversals_ratio_over_nmpc": (
                b_sum["m0_reversals_per_100s"] / n_sum["m0_reversals_per_100s"]
                if n_sum["m0_reversals_per_100s"] > 0 else None
            ),
            "goal_met": bool(speedup >= TARGETS["nmpc_speedup"]
                             and ratio <= TARGETS["rmse_ratio_sac_over_nmpc"]),
            "best_goal_met": bool(
                b_speedup >= TARGETS["best_sac_speedup"]
                and b_ratio <= TARGETS["best_sac_rmse_ratio_over_nmpc"]
                and b_sum["m0_reversals_per_100s"] <= n_sum["m0_reversals_per_100s"]
            ),
            "load_average_before": load_before,
            "load_average_after": load_average(),
        }
        if long_sum is not None:
            row["best_rmse_ratio_over_nmpc_equal_horizon"] = (
                b_sum["rmse_m"] / long_sum["rmse_m"] if long_sum["rmse_m"] > 0 else None
            )
            row["best_speedup_equal_horizon"] = long_sum["step_ms_median"] / b_sum[
                "step_ms_median"]
        rows.append(row)
    head = next((r for r in rows if r["scenario"] == "true-params"), rows[0])
    return {
        "scenario": head["scenario"],
        "duration_s": float(t_final),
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
        "best_goal": (f"best SAC at least {TARGETS['best_sac_speedup']:g} x faster per step, "
                      f"at most {TARGETS['best_sac_rmse_ratio_over_nmpc']:g} x the NMPC's "
                      "position RMSE and no more m0 reversals, in every scenario"),
        "best_goal_met_all_scenarios": all(r["best_goal_met"] for r in rows),
        "best_configurations": dict(BEST_SAC),
        "settings": {
            "horizon_s": float(c.horizon),
            "ts": float(c.ts),
            "plant_substeps": int(substeps),
            "x0": [float(v) for v in x0],
            "sac": {"order": int(order), "R_diag": list(c.R_diag), "nominal": c.nominal,
                    "timing": "compiled cycle called from Python per sample"},
            "nmpc": {"R": "identity", "transcription": "RK4 multiple shooting, one step per "
                     "interval", "solver": "IPOPT (CasADi), primal-dual warm start",
                     "timing": "estimator update + NLP set-up + IPOPT solve per sample"},
        },
        "scenarios": rows,
    }
