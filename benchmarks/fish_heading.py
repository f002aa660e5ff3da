"""The fish's oracle from its eight starts, for several weights of the heading cost.

Runs the oracle (true parameters) of the fish study from the reference's start and from
the seven starts of `ORACLE_STARTS`, with SAC's cost the paper's (weight 0) or the
`"heading"` cost at each weight given, for the study's full 360 s. Reports per weight and
start the position RMSE over the run and over the second lap, whether the fish lost the
circle (second lap above `TRACKING_BOUND`) and the share of samples with no input. The
study's `HEADING_WEIGHT` was chosen from this table. Writes one JSON file with the machine.

Run: ``python benchmarks/fish_heading.py --json FILE [--weights 0 30 100 300 1000 3000]``.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from fish_basin import second_lap_rmse

from asap._io import write_json
from asap.provenance import machine_info
from asap.studies import fish
from asap.studies.cases import Case
from asap.studies.metrics import position_error
from asap.studies.runner import run_order

ON_THE_REFERENCE = "on the reference"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--weights", type=float, nargs="+",
                        default=[0.0, 30.0, 100.0, 300.0, 1000.0, 3000.0],
                        help="weights of the terminal heading term (0: the paper's cost)")
    args = parser.parse_args()
    if any(not np.isfinite(w) or w < 0.0 for w in args.weights):
        parser.error("--weights must be finite and non-negative")
    machine = machine_info()
    config = fish.fish_config()
    starts = [(ON_THE_REFERENCE, fish.X0), *fish.ORACLE_STARTS]
    rows = []
    for weight in args.weights:
        cost = fish.fish_cost() if weight == 0.0 else fish.fish_heading_cost(weight=weight)
        spec = dataclasses.replace(fish.fish_spec(oracle_starts=False), cost=cost)
        cases = [Case("oracle", 0.0, None, spec.theta_star.copy(), start=name,
                      x0=np.asarray(x0)) for name, x0 in starts]
        runs = run_order(spec, config, 2, cases)
        for case, result in zip(runs.cases, runs.results, strict=True):
            lap = second_lap_rmse(result)
            rows.append({
                "weight": weight,
                "start": case.start,
                "rmse_position_m": float(np.sqrt(np.mean(position_error(result, (0, 1)) ** 2))),
                "second_lap_rmse_m": lap,
                "lost_circle": bool(lap > fish.TRACKING_BOUND),
                "no_input_fraction": fish.fish_metrics(result)["no_input_fraction"],
            })
            print(f"w={weight:6g}  {case.start:18s} second lap {lap:.4f} m"
                  + ("  lost" if lap > fish.TRACKING_BOUND else ""))
    write_json(args.json, {
        "machine": machine, "machine_at_end": machine_info(),
        "command": "python benchmarks/fish_heading.py --weights "
                   + " ".join(f"{w:g}" for w in args.weights),
        "tracking_bound_m": fish.TRACKING_BOUND, "sideslip_window_s": fish.SIDESLIP_WINDOW,
        "runs": rows,
    })


if __name__ == "__main__":
    main()
