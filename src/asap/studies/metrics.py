"""The figures of merit of one closed-loop run (a row of ``metrics.json``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from asap.simulation import SimulationResult
from asap.studies.cases import Case
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec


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


def physical_inputs(result: SimulationResult, names: Sequence[str]) -> np.ndarray:
    """The inputs ``names`` the plant received over each sample, ``(K, m)``.

    A run whose model carries the actuators as states
    ([`asap.actuators.with_actuators`][asap.actuators.with_actuators]) commands their
    rates: its inputs are the actuators' positions, averaged over each sample (a held
    rate ramps them, so the mean is the midpoint). Any other run's are its controls.
    """
    if all(n in result.state_names for n in names) and not all(
        n in result.input_names for n in names
    ):
        idx = [result.state_names.index(n) for n in names]
        return 0.5 * (result.state[:-1, idx] + result.state[1:, idx])
    return np.asarray(result.control)


def position_error(result: SimulationResult, position: tuple[int, int]) -> np.ndarray:
    """Distance from the reference position at every sample, ``(K + 1,)``."""
    idx = list(position)
    e = result.state[:, idx] - result.reference[:, idx]
    return np.sqrt(np.sum(e**2, axis=1))


def relative_error(theta: np.ndarray, theta_star: np.ndarray) -> np.ndarray:
    """``(theta - theta*) / |theta*|`` per parameter (over the last axis)."""
    return (theta - theta_star) / np.abs(theta_star)


def rms(rel: np.ndarray) -> np.ndarray:
    """The RMS over the parameters (the last axis) of relative errors."""
    return np.sqrt(np.mean(rel**2, axis=-1))


def run_metrics(
    spec: StudySpec, config: StudyConfig, case: Case, result: SimulationResult, order: int
) -> dict[str, Any]:
    """The metrics of one run (one row of ``metrics.json``)."""
    err = position_error(result, spec.position)
    after = result.time >= config.cases.settle_time
    theta_star = spec.theta_star
    theta_final = np.asarray(result.info["theta"][-1])
    rel = relative_error(theta_final, theta_star)
    diverged = bool(result.diverged or np.max(err) > config.cases.divergence_bound)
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
        "settle_time_s": config.cases.settle_time,
        "max_position_error_m": float(np.max(err)),
        "final_position_error_m": float(err[-1]),
        "final_param_rel_error": float(rms(rel)),
        "final_param_max_rel_error": float(np.max(np.abs(rel))),
        "final_param_norm_rel_error": float(
            np.linalg.norm(theta_final - theta_star) / np.linalg.norm(theta_star)
        ),
        "initial_param_rel_error": float(rms(relative_error(case.theta0, theta_star))),
        "diverged": diverged,
        "stopped_non_finite": bool(result.diverged),
        "cycle_ms_median": float(np.median(result.cycle_time) * 1e3),
        "tracking_cost": float(result.total_cost),
        "actions_accepted_fraction": float(np.mean(result.info["accepted"])),
        "regularised_fraction": float(np.mean(result.info["regularised"])),
        "duration_s": float(result.time[-1]),
        "rate_limited": config.plant.rate_limits is not None,
    }
    row.update(
        input_switching(
            physical_inputs(result, spec.plant.input_names), config.controller.ts,
            spec.plant.lower, spec.plant.upper,
            spec.plant.input_names,
        )
    )
    row.update({
        f"final_rel_error_{name}": float(e)
        for name, e in zip(spec.plant.param_names, rel, strict=True)
    })
    row.update(estimation_course(result, theta_star))
    if spec.extra_metrics is not None:
        row.update(spec.extra_metrics(result))
    return row


ERROR_CHECKPOINTS = (10.0, 30.0, 100.0)
"""The times (s) at which a run's parameter error is recorded, where the run lasts."""


def estimation_course(result: SimulationResult, theta_star: np.ndarray) -> dict[str, Any]:
    """How the estimate went: the RMS relative parameter error at
    [`ERROR_CHECKPOINTS`][asap.studies.metrics.ERROR_CHECKPOINTS] (``param_rel_error_at_10s``,
    ...), and per estimator group the median over the run of the unit-free excitation
    (``excitation_ratio_group0``, ...: the fraction of its prior variance that the last
    window's data remove from its least informed direction, in ``[0, 1)``)."""
    error = rms(relative_error(np.asarray(result.info["theta"]), theta_star))
    times = np.asarray(result.time[:-1])
    out: dict[str, Any] = {}
    for at in ERROR_CHECKPOINTS:
        if times[-1] >= at:
            out[f"param_rel_error_at_{at:g}s"] = float(error[int(np.searchsorted(times, at))])
    ratio = result.info.get("excitation_ratio")
    if ratio is not None:
        ratio = np.asarray(ratio)
        for g in range(ratio.shape[1]):
            out[f"excitation_ratio_group{g}"] = float(np.nanmedian(ratio[:, g]))
    return out
