"""The speed targets, and whether a run of ``asap bench`` meets them."""

from __future__ import annotations

import math
from typing import Any

TARGETS = {
    "glider_sac2_adaptive_median_ms": 0.5,
    "fish_cycle_median_ms": 1.0,
    "compile_s": 5.0,
    "horizon_linearity_max_relative_residual": 0.10,
    "nmpc_speedup": 100.0,
    "rmse_ratio_sac_over_nmpc": 1.5,
    "best_sac_rmse_ratio_over_nmpc": 1.2,
    "best_sac_speedup": 20.0,
    "best_sac_m0_reversals_ratio": 1.0,
    "best_sac_adaptive_median_ms": 1.0,
}
"""The speed targets (2-core machine, one process); see
[`evaluate_targets`][asap.bench.targets.evaluate_targets]."""


def evaluate_targets(
    cycles: list[dict], scaling: dict | None, baseline: dict | None = None
) -> list[dict[str, Any]]:
    """Each target with what was measured and whether it is met.

    Parameters
    ----------
    cycles:
        The rows of timed cycles (``asap bench``'s ``cycles``).
    scaling:
        The growth with the horizon (``horizon_scaling``), or ``None`` if not measured.
    baseline:
        The NMPC side by side (``baseline``), or ``None``: its targets are then left out.

    Returns
    -------
    list of dict
        Per target: ``name``, ``description``, ``limit``, ``comparison`` (``"<="``: at
        most the limit; ``">="``: at least), ``unit``, ``measured`` and ``met`` (``None``
        where the measurement was not made).
    """

    def target(name, description, limit, measured, unit, higher_is_better=False):
        met = None if measured is None else bool(
            measured >= limit if higher_is_better else measured <= limit
        )
        return {"name": name, "description": description, "limit": limit,
                "comparison": ">=" if higher_is_better else "<=", "unit": unit,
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
        rows = baseline.get("scenarios", [])
        if rows and "best_sac" in rows[0]:
            ratios = [r["best_rmse_ratio_over_nmpc"] for r in rows]
            adaptive = [r["best_sac"]["step_ms_median"] for r in rows
                        if r["scenario"].startswith("adaptive")]
            out += [
                target("best_sac_rmse_ratio_over_nmpc",
                       "best SAC position RMSE / NMPC position RMSE, worst scenario",
                       TARGETS["best_sac_rmse_ratio_over_nmpc"],
                       None if None in ratios else max(ratios), "x"),
                target("best_sac_speedup",
                       "NMPC median step / best SAC median step, worst scenario",
                       TARGETS["best_sac_speedup"], min(r["best_speedup"] for r in rows), "x",
                       higher_is_better=True),
                target("best_sac_m0_reversals_ratio",
                       "best SAC m0 reversals per 100 s / the NMPC's, worst scenario",
                       TARGETS["best_sac_m0_reversals_ratio"],
                       max(r["best_m0_reversals_ratio_over_nmpc"] or 0.0 for r in rows),
                       "x"),
                target("best_sac_adaptive_median_ms",
                       "best SAC's second-order adaptive step, median, worst scenario",
                       TARGETS["best_sac_adaptive_median_ms"], max(adaptive, default=None),
                       "ms"),
            ]
    return out
