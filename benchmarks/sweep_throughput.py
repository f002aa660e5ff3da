"""Runs per second of a sweep's batches at several batch sizes, after compilation.

What one Dask task of ``asap sweep`` does (:func:`asap.sweep.run_batch`: simulate a
batch of glider runs, second-order adaptive / non-adaptive / oracle, and measure
them), in this process: the first call of each batch size traces and compiles the
closed loop (reported as ``first_call_s``), the following ``--repeats`` calls reuse it;
the table shows their median. ``simulate`` counts only the compiled closed loop;
``batch`` adds building the initial states and the results and metrics of every run,
i.e. the throughput a sweep worker reaches. A local cluster of N workers on N idle
cores multiplies it by up to N.

Run: ``python benchmarks/sweep_throughput.py [--batch-sizes 1 16 256] [--duration 5]
[--repeats 3] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import jax
import numpy as np

from asap._io import write_json
from asap.provenance import machine_info
from asap.sweep import BatchTask, parse_sweep_config, plan_sweep, run_batch

ZETAS = [0.25, -0.25, 0.5, -0.5]


def make_task(batch_size: int, duration: float, order: int, cache_dir: str | None) -> BatchTask:
    """A batch of the first ``batch_size`` runs of a glider grid big enough for it."""
    per_seed = 2 * len(ZETAS)  # adaptive and non-adaptive per zeta
    seeds = max(0, math.ceil((batch_size - 1 - per_seed) / per_seed))
    sweep = parse_sweep_config({
        "system": "glider", "orders": [order], "zetas": ZETAS, "seeds": seeds,
        "duration": duration, "batch_size": batch_size,
    })
    plan = plan_sweep(sweep)
    runs = tuple(plan.runs[:batch_size])
    assert len(runs) == batch_size, (len(runs), batch_size)
    return BatchTask(
        batch_id=f"bench-{batch_size}", system="glider", settings_id=plan.settings_ids["glider"],
        config=plan.configs["glider"], order=order, runs=runs, size=batch_size,
        cache_dir=cache_dir,
    )


def measure(batch_size: int, duration: float, order: int, repeats: int,
            cache_dir: str | None) -> dict:
    task = make_task(batch_size, duration, order, cache_dir)
    start = time.perf_counter()
    first = run_batch(task)  # traces and compiles (or loads the persistent cache)
    first_s = time.perf_counter() - start
    walls, sims = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        out = run_batch(task)
        walls.append(time.perf_counter() - start)
        assert out["timing"]["program_reused"], "the compiled program was not reused"
        sims.append(out["timing"]["simulate_s"])
    cycles = first["timing"]["cycles_per_run"]
    wall, sim = float(np.median(walls)), float(np.median(sims))
    failed = sum(1 for r in out["rows"] if r["status"] != "ok")
    return {
        "batch_size": batch_size,
        "cycles_per_run": cycles,
        "first_call_s": first_s,
        "compile_s": first["timing"]["compile_s"],
        "batch_wall_s_median": wall,
        "batch_wall_s_all": walls,
        "runs_per_s": batch_size / wall,
        "run_cycles_per_s": batch_size * cycles / wall,
        "simulate_s_median": sim,
        "simulate_runs_per_s": batch_size / sim,
        "failed_runs": failed,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16, 256])
    parser.add_argument("--duration", type=float, default=5.0, help="s per run (ts = 0.1 s)")
    parser.add_argument("--order", type=int, default=2, choices=[1, 2])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cache-dir", default=None,
                        help="JAX's persistent compilation cache (default: none)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    devices = [f"{d.platform}:{d.device_kind}" for d in jax.devices()]
    accelerator = any(d.platform != "cpu" for d in jax.devices())
    machine_start = machine_info()
    rows = []
    for b in args.batch_sizes:
        rows.append(measure(b, args.duration, args.order, args.repeats, args.cache_dir))
        r = rows[-1]
        print(f"batch {b:>4}: first call {r['first_call_s']:.1f} s, then "
              f"{r['runs_per_s']:.2f} runs/s", flush=True)
    machine_end = machine_info()
    cycles = rows[0]["cycles_per_run"]
    print()
    print(f"glider, second-order SAC (T = 3 s), {args.duration:g} s runs ({cycles} cycles), "
          f"one process, median of {args.repeats} batches after compilation")
    print(f"{'batch':>5} {'runs/s':>8} {'run-cycles/s':>13} {'batch s':>8} "
          f"{'simulate runs/s':>16} {'first call s':>13}")
    for r in rows:
        print(f"{r['batch_size']:>5} {r['runs_per_s']:>8.2f} {r['run_cycles_per_s']:>13.0f} "
              f"{r['batch_wall_s_median']:>8.2f} {r['simulate_runs_per_s']:>16.2f} "
              f"{r['first_call_s']:>13.1f}")
    print(f"devices: {', '.join(devices)} (accelerator: {'yes' if accelerator else 'no'}); "
          f"{os.cpu_count()} CPUs, load average {machine_start['load_average_1_5_15'][0]} at "
          f"the start, {machine_end['load_average_1_5_15'][0]} at the end (1-min)")
    if args.json:
        write_json(args.json, {
            "system": "glider", "order": args.order, "duration_s": args.duration,
            "repeats": args.repeats, "devices": devices, "accelerator": accelerator,
            "rows": rows, "machine_at_start": machine_start, "machine_at_end": machine_end,
        })


if __name__ == "__main__":
    main()
