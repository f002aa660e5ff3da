"""Batched parameter-error sweeps: ``asap sweep CONFIG --out DIR``.

A sweep is a grid of closed-loop runs of a parameter-error study (the glider's, the
fish's, or any module with the studies' ``<name>_config()`` / ``<name>_spec()``):
systems x SAC orders x variants (adaptive, non-adaptive, oracle) x initial errors
(``zeta``, uniform and mixed-sign patterns per seed), described by a TOML file
(`config`).

How it runs:

* The grid is the studies' own (`grid`):
  [`make_cases`][asap.studies.cases.make_cases] builds the cases,
  [`run_order`][asap.studies.runner.run_order] simulates a batch of them with
  [`simulate_batch`][asap.simulation.batch.simulate_batch] (``jax.vmap``: one compiled program for
  every run of a batch), [`run_metrics`][asap.studies.metrics.run_metrics] measures each run.
* Runs are cut into batches of ``batch_size`` runs of one system and SAC order
  (`batch`). The last batch is padded with copies of its last run
  (dropped afterwards) so that every batch has the same shapes: a worker process
  traces and compiles the closed loop once per system and order and reuses it for all
  its later batches (``programs`` of [`simulate_batch`][asap.simulation.batch.simulate_batch]);
  JAX's persistent compilation cache also spares the other processes most of the compile time.
* Batches are tasks of a Dask cluster (``dask.distributed``, `execute`):
  a `LocalCluster` of worker processes by default, an existing
  scheduler with ``scheduler=``, or this process alone with ``workers=0``. A scheduler
  that does not answer within [`SCHEDULER_TIMEOUT_S`][asap.sweep.execute.SCHEDULER_TIMEOUT_S]
  seconds is refused ([`SchedulerError`][asap.sweep.execute.SchedulerError]) before anything is
  written.
* Results are written as each batch comes back, one file per run,
  ``DIR/runs/<run_id>.json``, atomically (`store`). A sweep started
  again in the same DIR skips every run that has its file; the aggregate files
  (``metrics.json``, ``metrics.csv``, in the studies' format) are rebuilt from the run
  files at the end, and also when the sweep is interrupted. A run file that cannot be
  read as its run's record (cut short, garbled) is not counted done: the run is
  computed again and the summary names the file.
* A batch that raises (or whose worker process dies, once Dask has given up retrying it
  on other workers) records each of its runs as failed with the error; a run that
  stopped on a non-finite state or control is recorded as failed with the time it
  stopped (its metrics still describe the frozen run). The other batches go on. Failed
  runs count as done; ``retry_failed=True`` runs them again.

The run id (``glider-sac2-adaptive-z+0.5-seed3``) names what varies in the grid; what
does not (duration, horizon, weights, rate limits, ...) is fingerprinted per system in
``DIR/settings.json``, and a sweep with other settings is refused in that DIR rather
than mixing or overwriting results; so is a run file of the grid made with other
settings, and a ``settings.json`` that cannot be read.

Every refusal (a bad sweep file, output folder or scheduler, or a bad argument) is a
``ValueError`` (a [`SweepConfigError`][asap.sweep.config.SweepConfigError] but for the arguments of
[`run_sweep`][asap.sweep.execute.run_sweep]), raised before anything is written into DIR; ``asap
sweep`` exits with 0 when every run is done and ok, 1 when some failed, 2 on a refusal and 130 when
interrupted (the same command then resumes).
"""

from asap.sweep.batch import BatchTask, make_batches, run_batch
from asap.sweep.config import (
    DEFAULT_BATCH_SIZE,
    SWEEP_KEYS,
    SweepConfig,
    SweepConfigError,
    load_sweep_config,
    parse_sweep_config,
)
from asap.sweep.execute import (
    SCHEDULER_TIMEOUT_S,
    SchedulerError,
    connect_scheduler,
    default_workers,
    run_sweep,
    summary_text,
)
from asap.sweep.grid import Run, SweepPlan, plan_sweep, run_id

__all__ = [
    "DEFAULT_BATCH_SIZE",
    "SCHEDULER_TIMEOUT_S",
    "SWEEP_KEYS",
    "BatchTask",
    "Run",
    "SchedulerError",
    "SweepConfig",
    "SweepConfigError",
    "SweepPlan",
    "connect_scheduler",
    "default_workers",
    "load_sweep_config",
    "make_batches",
    "parse_sweep_config",
    "plan_sweep",
    "run_batch",
    "run_id",
    "run_sweep",
    "summary_text",
]
