"""Nonlinear MPC on the fish study's task, from the oracle's eight starts.

Runs [`NMPC`](asap.baselines.NMPC) with the true parameters on the fish study's plant, cost
and sample period, from the reference's start and the seven starts of `ORACLE_STARTS`,
for the study's full 360 s, at each horizon given. The NMPC optimises the tail's
amplitude and bias (`fish_tail_dynamics_casadi`), whose box is exactly what the tail can
do, and the plant gets their virtual inputs: unlike SAC, it needs neither an affine model
nor an input map. Reports per horizon and start the position RMSE over the run and over
the second lap, whether the fish lost the circle (second lap above `TRACKING_BOUND`), and
the median and 95th percentile of IPOPT's time per sample. In the same process it times
the study's second-order SAC (the oracle, the paper's cost) from the reference's start,
cycle by cycle in `asap.simulate`'s loop, for the ratio. Writes one JSON file with the
machine. SAC's oracle from the same starts is in `fish-heading/weights.json`.

Run: ``python benchmarks/fish_nmpc.py --json FILE [--horizons 10 20] [--starts NAME ...]``.
"""

from __future__ import annotations

import argparse
import importlib

import casadi
import numpy as np
from fish_basin import second_lap_rmse

from asap._io import write_json
from asap.baselines import NMPC, fish_tail_dynamics_casadi, run_nmpc
from asap.provenance import machine_info
from asap.simulation import simulate
from asap.studies import fish
from asap.studies.controllers import study_controller
from asap.studies.metrics import position_error

# the module, not the factory function that asap.models re-exports under its name
rf = importlib.import_module("asap.models.robotic_fish")

ON_THE_REFERENCE = "on the reference"
R_TAIL = 1e-2
"""rad^-2 s^-1: the NMPC's weight on amplitude and bias, light against the position
weight (the paper's cost has no control term; IPOPT needs none), the same on both."""


def tail_to_w(u):
    """The virtual inputs of an amplitude and bias: what the fish's plant takes."""
    return rf.virtual_inputs(u[0], u[1])


def main() -> None:
    starts = [(ON_THE_REFERENCE, fish.X0), *fish.ORACLE_STARTS]
    names = [name for name, _ in starts]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--horizons", type=float, nargs="+", default=[fish.HORIZON, 20.0],
                        help="prediction horizons (s), multiples of the sample period")
    parser.add_argument("--starts", nargs="+", default=names, choices=names, metavar="NAME",
                        help="which starts (default all eight)")
    args = parser.parse_args()
    for horizon in args.horizons:
        steps = horizon / fish.TS
        if not np.isfinite(horizon) or horizon <= 0 or abs(steps - round(steps)) > 1e-9:
            parser.error(f"--horizons: {horizon:g} s is not a positive multiple of "
                         f"the sample period {fish.TS:g} s")
    machine = machine_info()
    spec = fish.fish_spec(oracle_starts=False)
    theta, plant, cost = np.asarray(spec.theta_star), spec.plant, fish.fish_cost()
    bounds = ([0.0, -rf.MAX_BIAS], [rf.MAX_AMPLITUDE, rf.MAX_BIAS])
    sac = study_controller(spec, fish.fish_config(), order=2, adaptive=False)
    timed = simulate(plant, sac, np.asarray(fish.X0), fish.DURATION, theta=theta)
    sac_cycle_ms = float(np.median(timed.cycle_time) * 1e3)
    sac_rmse = float(np.sqrt(np.mean(position_error(timed, (0, 1)) ** 2)))
    print(f"SAC (second order), on the reference: {sac_cycle_ms:.2f} ms per cycle", flush=True)
    rows = []
    for horizon in args.horizons:
        nmpc = NMPC(fish_tail_dynamics_casadi, cost, horizon, fish.TS, R=R_TAIL,
                    input_bounds=bounds, theta=theta, n_states=6, n_inputs=2, n_params=11)
        for name, x0 in starts:
            if name not in args.starts:
                continue
            result = run_nmpc(plant, nmpc, np.asarray(x0), fish.DURATION, cost=cost,
                              plant_input=tail_to_w, progress=True)
            lap = second_lap_rmse(result)
            solve = np.asarray(result.info["solve_time"])
            rows.append({
                "horizon_s": horizon,
                "start": name,
                "rmse_position_m": float(np.sqrt(np.mean(position_error(result, (0, 1)) ** 2))),
                "second_lap_rmse_m": lap,
                "lost_circle": bool(lap > fish.TRACKING_BOUND),
                "solve_median_ms": float(np.median(solve) * 1e3),
                "solve_p95_ms": float(np.percentile(solve, 95) * 1e3),
                "solve_success_fraction": float(result.meta["solve_success_fraction"]),
            })
            print(f"T={horizon:4g} s  {name:18s} second lap {lap:.4f} m"
                  + ("  lost" if lap > fish.TRACKING_BOUND else "")
                  + f"  {rows[-1]['solve_median_ms']:.0f} ms", flush=True)
    write_json(args.json, {
        "machine": machine, "machine_at_end": machine_info(),
        "command": "python benchmarks/fish_nmpc.py --horizons "
                   + " ".join(f"{h:g}" for h in args.horizons)
                   + ("" if args.starts == names else
                      " --starts " + " ".join(f"'{s}'" for s in args.starts)),
        "tracking_bound_m": fish.TRACKING_BOUND, "R_tail": R_TAIL,
        "sac_cycle_median_ms": sac_cycle_ms, "sac_rmse_position_m": sac_rmse,
        "casadi": casadi.__version__,
        "runs": rows,
    })


if __name__ == "__main__":
    main()
