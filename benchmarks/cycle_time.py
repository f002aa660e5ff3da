"""Median and 95th-percentile time of one controller cycle, after compilation.

Cart-pendulum swing-up settings (T = 1.2 s, ts = 1/60 s, 72 prediction steps), first
and second order, plain and adaptive (unknown g/l, 1/l and cart damping, discrete RLS).
Run: ``python benchmarks/cycle_time.py [--json FILE] [--repeats N]``.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

import asap
from asap.benchmark import time_cycle
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.models import cart_pendulum
from asap.studies.cart_pendulum import HORIZON, TS, R, swing_up_cost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None)
    parser.add_argument("--repeats", type=int, default=500)
    args = parser.parse_args()
    system = cart_pendulum()
    cost = swing_up_cost()
    x = np.array([2.5, 0.3, 0.1, -0.2])  # mid swing-up, actions being found
    rows = []
    for order in (1, 2):
        sac = asap.SAC(system, cost, HORIZON, TS, order=order, R=R)
        lp = LinearParameterisation(system)
        estimator = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=5e4), TS)
        for adaptive, controller in ((False, sac), (True, asap.AdaptiveSAC(sac, estimator))):
            stats = time_cycle(controller, 0.0, x, repeats=args.repeats)
            rows.append(
                {
                    "system": "cart_pendulum",
                    "order": order,
                    "adaptive": adaptive,
                    "horizon_s": HORIZON,
                    "horizon_steps": sac.settings.horizon_steps,
                    **stats,
                }
            )
    print(f"{'system':14} {'order':>5} {'adaptive':>8} {'steps':>5} {'median ms':>10} "
          f"{'p95 ms':>8} {'compile s':>9}")
    for r in rows:
        print(f"{r['system']:14} {r['order']:>5} {str(r['adaptive']):>8} {r['horizon_steps']:>5} "
              f"{r['median_ms']:>10.3f} {r['p95_ms']:>8.3f} {r['compile_s']:>9.2f}")
    for order in (1, 2):
        plain, adap = (r["median_ms"] for r in rows if r["order"] == order)
        print(f"adaptive overhead, order {order}: {100 * (adap / plain - 1):+.1f} %")
    print(f"(cores visible: {os.cpu_count()}; timings after compilation, median of "
          f"{args.repeats} cycles)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"cycles": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
