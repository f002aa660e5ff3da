"""Where the fish's lost adaptive runs are lost: the oracle restarted from their states.

Runs every adaptive case of the fish study with a named estimator, takes the ones that
lose the circle, and restarts the oracle (true parameters, the same controller) from
the state each reached at a few times early in the run. The reference circle turns at
a constant rate, and the fish's dynamics do not change under a rotation of the plane
about the circle's centre, so the state at time ``t`` is rotated back by the angle the
reference has turned to become an initial state at ``t = 0`` with the same relation to
the reference. If the oracle loses the circle from the state at ``t``, the run was lost
by ``t``, whatever the estimator learns afterwards. The oracle's own states are
restarted too, as the check of the mapping. Writes one JSON file with the machine.

Run: ``python benchmarks/fish_basin.py --json FILE [--estimator scaled] [--times 2 4 6]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from asap._io import write_json
from asap.provenance import machine_info
from asap.studies import fish
from asap.studies.cases import Case, make_cases
from asap.studies.metrics import position_error
from asap.studies.runner import run_order
from asap.studies.settings import ESTIMATORS, estimator_settings


def to_start(x: np.ndarray, t: float) -> np.ndarray:
    """The fish's state ``x`` at time ``t`` as the equivalent state at ``t = 0``: rotated
    about the circle's centre ``(0, RADIUS)`` by the angle the reference has turned."""
    a = 2.0 * np.pi * t / fish.LAP
    c, s = np.cos(a), np.sin(a)
    px, py = x[0], x[1] - fish.RADIUS
    return np.array([c * px + s * py, -s * px + c * py + fish.RADIUS, x[2] - a, *x[3:]])


def second_lap_rmse(result) -> float:
    """Position RMSE over the second lap: the study's test of a lost circle."""
    err = position_error(result, (0, 1))
    return float(np.sqrt(np.mean(err[result.time >= fish.SETTLE_TIME] ** 2)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--estimator", default="scaled", choices=sorted(ESTIMATORS))
    parser.add_argument("--times", type=float, nargs="+", default=[2.0, 4.0, 6.0, 8.0, 12.0],
                        help="the times (s) whose states the oracle restarts from")
    args = parser.parse_args()
    if any(not 0.0 < t < fish.SETTLE_TIME for t in args.times):
        parser.error(f"--times must lie in (0, {fish.SETTLE_TIME:g}) s")
    machine = machine_info()
    spec = fish.fish_spec(oracle_starts=False)
    config = fish.fish_config(unknown_seeds=10, **estimator_settings(args.estimator))
    cases = [c for c in make_cases(spec.theta_star, config) if c.variant != "non-adaptive"]
    runs = run_order(spec, config, 2, cases)
    lost = [(c, r) for c, r in zip(runs.cases, runs.results, strict=True)
            if c.variant == "oracle" or second_lap_rmse(r) > fish.TRACKING_BOUND]
    restarts, origins = [], []
    for case, result in lost:
        for t in args.times:
            k = int(round(t / config.controller.ts))
            x0 = to_start(np.asarray(result.state[k]), float(result.time[k]))
            restarts.append(Case("oracle", 0.0, None, spec.theta_star.copy(),
                                 start=f"{case.label} at {t:g} s", x0=x0))
            origins.append((case, t, result, k))
    again = run_order(spec, config, 2, restarts)
    rows = []
    for (case, t, result, k), res in zip(origins, again.results, strict=True):
        rmse = second_lap_rmse(res)
        rows.append({
            "run": case.label,
            "run_second_lap_rmse_m": second_lap_rmse(result),
            "time_s": t,
            "position_error_at_time_m": float(position_error(result, (0, 1))[k]),
            "oracle_second_lap_rmse_m": rmse,
            "oracle_lost_circle": bool(rmse > fish.TRACKING_BOUND),
        })
    write_json(args.json, {
        "machine": machine, "machine_at_end": machine_info(),
        "command": f"python benchmarks/fish_basin.py --estimator {args.estimator} --times "
                   + " ".join(f"{t:g}" for t in args.times),
        "tracking_bound_m": fish.TRACKING_BOUND, "restarts": rows,
    })
    for r in rows:
        print(f"{r['run']:28s} t={r['time_s']:5g} s  error {r['position_error_at_time_m']:.3f} m"
              f"  oracle from there: {r['oracle_second_lap_rmse_m']:.4f} m"
              + ("  lost" if r["oracle_lost_circle"] else ""))


if __name__ == "__main__":
    main()
