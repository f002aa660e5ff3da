"""Median and 95th-percentile time of one controller cycle, after compilation.

Cart-pendulum swing-up settings (T = 1.2 s, ts = 1/60 s, 72 prediction steps), first
and second order, plain and adaptive (unknown g/l, 1/l and cart damping, discrete RLS),
timed in closed loop from hanging at rest with :func:`asap.bench.time_closed_loop`,
the same measurement as ``asap bench`` (which times the glider and the fish). The
adaptive loop's overhead is then timed on the same samples in interleaved pairs
(:func:`asap.bench.paired_overhead`), which takes the machine's drift between
separately timed runs out of the difference.
Run: ``python benchmarks/cycle_time.py [--json FILE] [--repeats N]``.
"""

from __future__ import annotations

import argparse

import asap
from asap._io import write_json
from asap.bench import cycle_row, format_cycles, paired_overhead, time_closed_loop
from asap.compilation import configure_cpu, cpu_configuration
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.models import cart_pendulum
from asap.provenance import machine_info
from asap.studies.cart_pendulum import HORIZON, START, TS, R, swing_up_cost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="write the rows here")
    parser.add_argument("--repeats", type=int, default=500, help="timed cycles per row")
    parser.add_argument("--threads", type=int, default=1,
                        help="XLA CPU threads, with synchronous dispatch (default 1, as a "
                             "real-time loop runs; 0: XLA's and JAX's defaults)")
    args = parser.parse_args()
    if args.threads:
        configure_cpu(args.threads)  # before the first computation
    system = cart_pendulum()
    cost = swing_up_cost()
    machine = machine_info()
    rows = []
    overheads = {}
    for order in (1, 2):
        sac = asap.SAC(system, cost, HORIZON, TS, order=order, R=R)
        lp = LinearParameterisation(system)
        estimator = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=5e4), TS)
        visited: list = []
        pair = []
        for adaptive, controller in ((True, asap.AdaptiveSAC(sac, estimator)), (False, sac)):
            # 500 cycles at 60 Hz are the whole 8.3 s swing-up: every phase is timed;
            # the plain cycle replays the adaptive run's states and estimates, so the
            # difference is the estimation alone
            stats = time_closed_loop(
                controller, system, START, args.repeats, position=(2,),
                record=visited if adaptive else None, replay=None if adaptive else visited,
            )
            pair.append(cycle_row("cart_pendulum", order, adaptive, controller, stats))
        rows.extend(reversed(pair))
        # the same samples again, both cycles called back to back in alternating order
        overheads[order] = paired_overhead(asap.AdaptiveSAC(sac, estimator), sac, visited)
    print(format_cycles(rows))
    for order in (1, 2):
        plain, adap = (r["median_ms"] for r in rows if r["order"] == order)
        o = overheads[order]
        print(
            f"adaptive overhead, order {order}: interleaved pairs {100 * o['overhead']:+.1f} % "
            f"(medians {o['adaptive_median_ms']:.3f} / {o['plain_median_ms']:.3f} ms; per-sample "
            f"ratios {100 * o['paired_overhead']:+.1f} %; plain against its copy "
            f"{100 * o['a_a']:+.1f} %); separate runs {100 * (adap / plain - 1):+.1f} %"
        )
    cpu = cpu_configuration()
    print(f"(XLA CPU pool: {cpu['threads']} thread(s), single-kernel loops "
          f"{cpu['single_kernel_loops']}, synchronous dispatch {cpu['synchronous_dispatch']})")
    print(f"(cores: {machine['cpus']}, load average {machine['load_average_1_5_15']} at "
          f"start; median of {args.repeats} closed-loop cycles after compilation, the plain "
          "ones replaying the adaptive runs' states and estimates; "
          "'pos err m' is the cart position's prediction error)")
    if args.json:
        write_json(args.json, {
            "machine": machine, "cpu_runtime": cpu, "cycles": rows,
            "overhead": {str(k): v for k, v in overheads.items()},
        })


if __name__ == "__main__":
    main()
