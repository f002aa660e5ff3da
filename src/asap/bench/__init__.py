"""Speed of the controllers, measured: ``asap bench`` and ``benchmarks/cycle_time.py``.

What is measured, and how:

* **One controller cycle**, after compilation, the way a real-time loop sees it: the
  compiled cycle is called once per sample from Python on the measurements of a closed
  loop (the study's controller on the study's plant, from the study's initial state,
  with the true parameters), and each call is timed to ``block_until_ready``. A closed
  loop rather than one state repeated, because the action search stops at the first
  duration that lowers the cost, so a cycle's work depends on the state. The plant's
  integration between calls is not timed. The time therefore includes JAX's dispatch of
  the call; ``dispatch_ms`` is the same dispatch for a compiled program with the same
  inputs and outputs that computes nothing, i.e. the floor no faster cycle gets under
  (`asap.bench.timing`).
* **Compile time**: tracing, lowering and XLA compilation of that cycle, with the
  study's XLA options
  ([`asap.studies.settings.RunnerSettings.compiler_options`][asap.studies.settings.RunnerSettings.compiler_options]),
  in a process where other programs may already have been compiled (as in a study).
* **Prediction accuracy** each cycle runs at: the controller's predicted trajectory (its
  RK4 [`asap.prediction.rollout`][asap.prediction.rollout] with its own ``dt``) against the same
  rollout on a 64 times finer grid, under the controls it has committed, at a state of the timed
  closed loop (its middle sample) (`asap.bench.accuracy`).
* **Growth with the horizon**: the same configuration at several horizons, with a
  least-squares line ``median_ms = a + b N`` over the horizon steps ``N``
  (`asap.bench.scaling`).
* Optionally **whole studies** (the glider's and the fish's, from
  [`asap.studies.registry`][asap.studies.registry]), each in a fresh process (`asap.bench.studies`),
  and the **NMPC baseline** (`asap.baselines.nmpc`) against second-order SAC on
  the same glider scenarios (`asap.bench.nmpc`).

Which systems and configurations are timed is in `asap.bench.configurations`, the
targets in `asap.bench.targets`, the printed tables in `asap.bench.report`
and the command in `asap.bench.run`.

Every figure is taken on whatever machine runs it, loaded or not: the machine, its load
averages before and after and at each row are recorded with it. No test asserts a time.
"""

from asap.bench.accuracy import FINE_FACTOR, prediction_accuracy
from asap.bench.configurations import (
    SYSTEMS,
    BenchSystem,
    cycle_row,
    load_system,
    measure_configurations,
)
from asap.bench.nmpc import BASELINE_DURATION, BASELINE_SCENARIOS, BASELINE_ZETA, run_baseline
from asap.bench.report import format_baseline, format_cycles, format_report
from asap.bench.run import run_bench
from asap.bench.scaling import (
    QUICK_SCALING_HORIZONS,
    SCALING_HORIZONS,
    horizon_scaling,
    linear_fit,
    measure_scaling,
)
from asap.bench.studies import run_studies, study_wall_time
from asap.bench.targets import TARGETS, evaluate_targets
from asap.bench.timing import (
    CYCLES,
    QUICK_COMPILER_OPTIONS,
    QUICK_CYCLES,
    WARMUP_CYCLES,
    compile_cycle,
    dispatch_floor,
    packed,
    paired_overhead,
    time_closed_loop,
)

__all__ = [
    "BASELINE_DURATION",
    "BASELINE_SCENARIOS",
    "BASELINE_ZETA",
    "CYCLES",
    "FINE_FACTOR",
    "QUICK_COMPILER_OPTIONS",
    "QUICK_CYCLES",
    "QUICK_SCALING_HORIZONS",
    "SCALING_HORIZONS",
    "SYSTEMS",
    "TARGETS",
    "WARMUP_CYCLES",
    "BenchSystem",
    "compile_cycle",
    "cycle_row",
    "dispatch_floor",
    "evaluate_targets",
    "format_baseline",
    "format_cycles",
    "format_report",
    "horizon_scaling",
    "linear_fit",
    "load_system",
    "measure_configurations",
    "measure_scaling",
    "packed",
    "paired_overhead",
    "prediction_accuracy",
    "run_baseline",
    "run_bench",
    "run_studies",
    "study_wall_time",
    "time_closed_loop",
]
