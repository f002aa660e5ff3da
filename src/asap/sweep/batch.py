"""A sweep's batches: what one task holds, and what a worker does with it.

The pending runs of each system and SAC order are cut into batches of one size
([`make_batches`][asap.sweep.batch.make_batches]), the last padded with copies of its last run
(dropped afterwards), so that a worker process traces and compiles the closed loop once per
system and order and reuses it for all its later batches (``programs`` of
[`simulate_batch`][asap.simulation.batch.simulate_batch]). [`run_batch`][asap.sweep.batch.run_batch]
simulates one batch with [`run_order`][asap.studies.runner.run_order] and measures its runs with
[`run_metrics`][asap.studies.metrics.run_metrics]; `failed_rows` records a batch that
raised.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from asap._io import json_ready
from asap.compilation import enable_compilation_cache
from asap.studies.metrics import run_metrics
from asap.studies.runner import run_order
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec
from asap.sweep.grid import Run, SweepPlan, settings_id, settings_of, spec_of

METRIC_KEYS = ("rmse_position_m", "rmse_position_after_100s_m", "max_position_error_m",
               "final_param_rel_error", "diverged", "cycle_ms_median")
"""The study metrics a failed run carries as ``null`` (it has none)."""

ERROR_LIMIT = 2000
"""Characters of an error message kept in a run's record."""


@dataclass(frozen=True)
class BatchTask:
    """One task: runs of one system and order, simulated as one batch of ``size`` runs
    (the last padded with copies of its last run)."""

    batch_id: str
    """Its name (``glider-sac2-00003``), also the key of its Dask task."""
    system: str
    """The system reference of the sweep file."""
    settings_id: str
    """The fingerprint of the system's settings, checked on the worker."""
    config: StudyConfig
    """The system's study configuration."""
    order: int
    """SAC's order."""
    runs: tuple[Run, ...]
    """The runs, at most ``size``."""
    size: int
    """The batch's size, the same for every batch of a system and order."""
    cache_dir: str | None = None
    """JAX's persistent compilation cache on the worker (``None``: none)."""


_PROGRAMS: dict[tuple, dict] = {}
"""Compiled closed loops of this process, per (system, settings, order): a worker
compiles once and reuses the program for every later batch of that kind."""
_PROGRAMS_LOCK = threading.Lock()


def run_batch(task: BatchTask) -> dict[str, Any]:
    """Simulate one batch and measure its runs (what a worker does).

    Returns
    -------
    dict
        ``rows`` (one per run of the task, with ``status`` and ``error``) and
        ``timing``.

    Raises
    ------
    Exception
        Whatever the simulation raises: the caller records the batch's runs as failed
        (`failed_rows`).
    """
    enable_compilation_cache(task.cache_dir)
    spec = spec_of(task.system)
    mine = settings_id(settings_of(spec, task.config))
    if mine != task.settings_id:
        # another asap (or another model) on this worker would give other results
        raise RuntimeError(
            f"this worker's {task.system!r} has other settings ({mine}) than the sweep's "
            f"({task.settings_id}): is the same asap installed on every machine?"
        )
    with _PROGRAMS_LOCK:
        programs = _PROGRAMS.setdefault((task.system, task.settings_id, task.order), {})
    cases = [r.case for r in task.runs]
    cases += [cases[-1]] * (task.size - len(cases))
    start = time.perf_counter()
    record = run_order(spec, task.config, task.order, cases, cache=programs)
    simulated = time.perf_counter() - start
    rows = []
    for run, result in zip(task.runs, record.results, strict=False):
        row = {"run_id": run.run_id,
               **run_metrics(spec, task.config, run.case, result, task.order)}
        row["status"], row["error"] = "ok", None
        if result.diverged:
            row["status"] = "failed"
            row["error"] = (
                f"non-finite state or control at t = {result.meta.get('diverged_at')} s "
                "(the run was frozen there; its metrics cover the frozen run)"
            )
        rows.append(row)
    meta = record.results[0].meta
    timing = {
        "batch_id": task.batch_id,
        "system": task.system,
        "controller": f"sac{task.order}",
        "runs": len(task.runs),
        "size": task.size,
        "cycles_per_run": int(record.results[0].control.shape[0]),
        "wall_s": time.perf_counter() - start,
        "simulate_batch_s": simulated,
        "compile_s": meta.get("batch_compile_s"),
        "program_reused": meta.get("batch_program_reused"),
        "simulate_s": record.run_s,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    }
    return {"rows": json_ready(rows), "timing": timing}


def failed_rows(task: BatchTask, spec: StudySpec, exc: BaseException) -> list[dict]:
    """The rows of a batch that raised: every run failed, with the error."""
    message = f"{type(exc).__name__}: {exc}"
    if len(message) > ERROR_LIMIT:
        message = message[:ERROR_LIMIT] + " ..."
    rows = []
    for run in task.runs:
        c = run.case
        rows.append({
            "run_id": run.run_id, "system": spec.name, "controller": f"sac{task.order}",
            "variant": c.variant, "zeta": c.zeta, "seed": c.seed, "pattern": c.pattern,
            **dict.fromkeys(METRIC_KEYS),
            "status": "failed", "error": message,
        })
    return rows


def make_batches(plan: SweepPlan, pending: Sequence[Run], batch_size: int,
                 cache_dir: str | None = None) -> list[BatchTask]:
    """Cut the pending runs into tasks of one system and order each.

    The ``N`` runs of a system and order go into ``n = ceil(N / batch_size)`` batches of
    one size, ``ceil(N / n)`` (at most ``batch_size``), the last padded with copies of
    its last run: one compiled program for all of them, and fewer than ``n`` padded
    runs (a second program for a smaller last batch would cost a compilation).

    Parameters
    ----------
    plan:
        The sweep's plan.
    pending:
        The runs to simulate, of ``plan.runs``.
    batch_size:
        The most runs of a batch.
    cache_dir:
        JAX's persistent compilation cache on the workers (``None``: none).
    """
    tasks = []
    for ref in plan.sweep.systems:
        for order in plan.sweep.orders:
            runs = [r for r in pending if r.system == ref and r.order == order]
            if not runs:
                continue
            n = -(-len(runs) // batch_size)
            size = -(-len(runs) // n)
            for b in range(n):
                tasks.append(BatchTask(
                    batch_id=f"{plan.specs[ref].name}-sac{order}-{b:05d}",
                    system=ref, settings_id=plan.settings_ids[ref], config=plan.configs[ref],
                    order=order, runs=tuple(runs[b * size : (b + 1) * size]), size=size,
                    cache_dir=cache_dir,
                ))
    return tasks
