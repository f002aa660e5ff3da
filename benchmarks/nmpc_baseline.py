"""The NMPC baseline against the paper's SAC and the best SAC configuration, on the glider.

Four scenarios (true parameters, slow actuators, adaptive from +50 %, both), each flown by
the NMPC at the paper's horizon, the paper's SAC, the best SAC configuration for its
actuators and, where that configuration's horizon is longer, the NMPC at that horizon too
(:func:`asap.bench.nmpc.run_baseline`). Writes one JSON file with the machine it ran on.
Run: ``python benchmarks/nmpc_baseline.py --duration 60 --json FILE
[--scenarios NAME ...] [--no-equal-horizon]``.
"""

from __future__ import annotations

import argparse

from asap._io import write_json
from asap.bench.nmpc import BASELINE_SCENARIOS, run_baseline
from asap.compilation import configure_cpu
from asap.provenance import machine_info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per scenario")
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--scenarios", nargs="+", default=list(BASELINE_SCENARIOS),
                        choices=BASELINE_SCENARIOS)
    parser.add_argument("--no-equal-horizon", action="store_true",
                        help="skip the NMPC at the best SAC's horizon (its longest runs)")
    args = parser.parse_args()
    configure_cpu(1)  # one XLA thread and synchronous dispatch, as a real-time loop runs
    machine = machine_info()
    out = run_baseline(args.duration, args.scenarios, equal_horizon=not args.no_equal_horizon,
                       progress=print)
    write_json(args.json, {"machine": machine, "machine_at_end": machine_info(),
                           "command": "python benchmarks/nmpc_baseline.py --duration "
                           f"{args.duration:g} --scenarios {' '.join(args.scenarios)}"
                           + (" --no-equal-horizon" if args.no_equal_horizon else ""),
                           "baseline": out})
    for r in out["scenarios"]:
        print(r["scenario"], {k: round(v["rmse_m"], 4) for k, v in r.items()
                              if isinstance(v, dict) and "rmse_m" in v})


if __name__ == "__main__":
    main()
