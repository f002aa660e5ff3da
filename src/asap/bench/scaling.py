"""How a cycle's time grows with the horizon: one configuration at several horizons,
and a least-squares line ``median_ms = a + b N`` over the horizon steps ``N``."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from asap.bench.configurations import BenchSystem, measure_configurations
from asap.bench.targets import TARGETS
from asap.bench.timing import CYCLES

SCALING_HORIZONS = {"glider": (1.5, 3.0, 6.0, 12.0), "fish": (5.0, 10.0, 20.0, 40.0)}
"""Horizons (s) of the growth measurement; ``--quick`` uses
[`QUICK_SCALING_HORIZONS`][asap.bench.scaling.QUICK_SCALING_HORIZONS]."""
QUICK_SCALING_HORIZONS = {"glider": (1.0, 2.0, 3.0), "fish": (2.0, 5.0, 10.0)}
"""Horizons (s) of the growth measurement of ``asap bench --quick``."""


def linear_fit(steps: Sequence[int], median_ms: Sequence[float]) -> dict[str, float]:
    """Least-squares ``median_ms = a + b N``, its R^2 and largest relative residual.

    Returns
    -------
    dict
        ``intercept_ms`` (``a``), ``slope_us_per_step`` (``b`` in microseconds), ``r2``
        and ``max_relative_residual`` (``max |y - fit| / fit``).

    Raises
    ------
    ValueError
        With fewer than two different ``steps``.
    """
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


def horizon_scaling(
    rows: list[dict],
    limit: float = TARGETS["horizon_linearity_max_relative_residual"],
) -> dict[str, Any]:
    """The growth of the cycle with the horizon steps, from rows of one configuration.

    Parameters
    ----------
    rows:
        Rows of cycles ([`cycle_row`][asap.bench.configurations.cycle_row]) of one system,
        order and adaptivity, at different horizons.
    limit:
        The largest relative residual of the line for the growth to count as linear.

    Returns
    -------
    dict
        ``system``, ``order``, ``adaptive``, ``points`` (per horizon), ``fit`` (of the
        medians, [`linear_fit`][asap.bench.scaling.linear_fit]), ``fit_of_min`` (of the fastest
        cycles), ``linear`` and ``criterion``.
    """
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


def measure_scaling(
    bench: BenchSystem,
    order: int,
    adaptive: bool,
    horizons: Sequence[float],
    *,
    measured: Sequence[dict] = (),
    cycles: int = CYCLES,
    extra_compiler_options: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Time one configuration of ``bench`` at each of ``horizons``:
    [`horizon_scaling`][asap.bench.scaling.horizon_scaling].

    Parameters
    ----------
    bench:
        The system.
    order:
        SAC's order.
    adaptive:
        Whether the controller is adaptive.
    horizons:
        The horizons (s).
    measured:
        Rows already timed (of any configuration): a horizon that one of them has for
        this configuration is not timed again.
    cycles:
        Timed cycles per horizon.
    extra_compiler_options:
        XLA options added to the study's.
    progress:
        Called with a line saying what is being timed.
    """
    rows = []
    for h in horizons:
        row = next((r for r in measured if r["system"] == bench.name
                    and r["order"] == order and r["adaptive"] == adaptive
                    and math.isclose(r["horizon_s"], h)), None)
        if row is None:
            row = measure_configurations(bench, [order], [adaptive], cycles=cycles, horizon=h,
                                         progress=progress,
                                         extra_compiler_options=extra_compiler_options)[0]
        rows.append(row)
    return horizon_scaling(rows)
