"""The NMPC baseline ([`asap.baselines`][asap.baselines]) side by side with second-order SAC.

The same glider scenarios, plant, horizon, sample, tracking cost, input bounds and
initial state for both; what differs is the controller, and each is timed per step as
its own closed loop runs it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from asap.adaptive import AdaptiveSAC
from asap.baselines import NMPC, run_nmpc
from asap.bench.targets import TARGETS
from asap.provenance import load_average
from asap.simulation import SimulationResult, simulate
from asap.studies.controllers import default_estimator, make_sac
from asap.studies.glider import EXAMPLE_RATE_LIMITS, glider_config, glider_spec
from asap.studies.metrics import input_switching, position_error
from asap.studies.spec import StudySpec

BASELINE_DURATION = 60.0
"""Default length (s) of each NMPC scenario: the first dive of the glider's reference
down to 3 m (at 50 s) and the start of the climb; the NMPC takes tens of ms per step."""
BASELINE_ZETA = 0.5
"""Initial relative error of every lumped parameter in the adaptive scenario (+50 %)."""
BASELINE_SCENARIOS = ("true-params", "rate-limited", "adaptive")
"""``true-params``: both with theta*, instant actuators. ``rate-limited``: the glider
study's slow actuators on the plant for both (5 mm/s, 20 g/s), which the NMPC also has
as constraints (SAC's prediction cannot hold them). ``adaptive``: both certainty-
equivalent from ``(1 + zeta) theta*`` with the study's RLS (same estimator)."""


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
    switching = input_switching(result.control, ts, plant.lower, plant.upper, plant.input_names)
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


def run_baseline(
    duration: float = BASELINE_DURATION,
    scenarios: Sequence[str] = BASELINE_SCENARIOS,
    *,
    zeta: float = BASELINE_ZETA,
    order: int = 2,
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
    progress:
        Called with a line per scenario.

    Returns
    -------
    dict
        The scenarios, and at the top level those of ``true-params`` (or the first
        run): ``nmpc_step_ms_median``, ``sac_step_ms_median``, ``nmpc_rmse_m``,
        ``sac_rmse_m``, their p95s, ``speedup`` and ``goal_met``.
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
        rates = EXAMPLE_RATE_LIMITS if name == "rate-limited" else None
        adaptive = name == "adaptive"
        theta0 = (1.0 + zeta) * theta_star if adaptive else theta_star
        load_before = load_average()
        nmpc = NMPC(plant, spec.cost, c.horizon, c.ts, rate_limits=rates)
        n_res = run_nmpc(
            plant, nmpc, x0, t_final, theta0=theta0, rate_limits=rates,
            estimator=default_estimator(plant, config) if adaptive else None,
            substeps=substeps,
        )
        controller = AdaptiveSAC(sac, default_estimator(plant, config)) if adaptive else sac
        s_res = simulate(
            plant, controller, x0, t_final, substeps=substeps, theta=theta0, rate_limits=rates,
        )
        n_sum = _controller_summary(n_res, spec, c.ts)
        n_sum["solve_success_fraction"] = float(np.mean(n_res.info["success"]))
        n_sum["iterations_median"] = float(np.median(n_res.info["iterations"]))
        s_sum = _controller_summary(s_res, spec, c.ts)
        speedup = n_sum["step_ms_median"] / s_sum["step_ms_median"]
        ratio = s_sum["rmse_m"] / n_sum["rmse_m"] if n_sum["rmse_m"] > 0 else math.inf
        rows.append({
            "scenario": name,
            "duration_s": float(t_final),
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
