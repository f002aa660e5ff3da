"""Running a sweep: its batches in this process or on a Dask cluster, then the summary.

[`run_sweep`][asap.sweep.execute.run_sweep] plans the sweep, checks the output folder and finds the
runs already done there, connects to the scheduler if one is given (within
[`SCHEDULER_TIMEOUT_S`][asap.sweep.execute.SCHEDULER_TIMEOUT_S]), and only then writes into the
folder and hands the batches to a `LocalCluster` of worker processes (the default), to that
scheduler or to this process alone (``workers=0``). Each batch's runs are written as it
comes back; the aggregate files are rebuilt at the end, also when the sweep is
interrupted.
"""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from dask.distributed import Client, KilledWorker, LocalCluster, as_completed
from tqdm.auto import tqdm

from asap.compilation import DEFAULT_CACHE_DIR
from asap.provenance import machine_info
from asap.sweep.batch import BatchTask, failed_rows, make_batches, run_batch
from asap.sweep.config import SweepConfig, SweepConfigError, load_sweep_config
from asap.sweep.grid import SweepPlan, plan_sweep
from asap.sweep.store import (
    check_output_folder,
    check_settings,
    earlier_runs,
    load_done,
    write_aggregate,
    write_config,
    write_run,
    write_settings,
)

SCHEDULER_TIMEOUT_S = 10.0
"""Seconds allowed to connect to the scheduler given by ``scheduler=`` (``--scheduler``).

A scheduler that is up answers within a second, even across a network; ten seconds
leave room for a slow link or one still starting, and tell of a wrong address in
seconds rather than after Dask's default half minute."""


class SchedulerError(SweepConfigError, ConnectionError):
    """The Dask scheduler given by ``scheduler=`` cannot be used (no answer in time, a bad
    address, or not a Dask scheduler); the message names its address.

    A `ConnectionError`, and a [`SweepConfigError`][asap.sweep.config.SweepConfigError] (so a
    ``ValueError``) like every refusal of [`run_sweep`][asap.sweep.execute.run_sweep] before
    anything is written:
    the command line exits with status 2."""


def connect_scheduler(address: str, timeout: float = SCHEDULER_TIMEOUT_S) -> Client:
    """A client of the Dask scheduler at ``address``, connected within ``timeout`` s.

    Raises
    ------
    SchedulerError
        If the scheduler does not answer in time, the address is not one, or what answers
        is not a Dask scheduler (the message names the address and the cause).
    """
    try:
        return Client(address, timeout=timeout)
    except Exception as exc:  # noqa: BLE001 - OSError, ValueError, garbage from a non-Dask port
        raise SchedulerError(
            f"cannot use the Dask scheduler {address!r} (--scheduler): "
            f"{type(exc).__name__}: {exc}; is it running, and is the address that of a Dask "
            "scheduler (tcp://host:8786)?"
        ) from exc


def default_workers(batches: int) -> int:
    """Worker processes of the local cluster: one per core (each XLA program runs on
    about one core), at most 4 (each process traces and compiles its own programs) and
    no more than there are batches."""
    return max(1, min(os.cpu_count() or 1, 4, batches))


def _in_process(tasks: Sequence[BatchTask]) -> Iterator[tuple[BatchTask, Any]]:
    for task in tasks:
        try:
            yield task, run_batch(task)
        except Exception as exc:  # noqa: BLE001 - recorded as the batch's failure
            yield task, exc


def _on_cluster(client: Client, tasks: Sequence[BatchTask]) -> Iterator[tuple[BatchTask, Any]]:
    token = uuid.uuid4().hex[:8]  # a rerun must not pick up an old sweep's results
    futures = {
        client.submit(run_batch, task, key=f"asap-sweep-{task.batch_id}-{token}", pure=False):
        task
        for task in tasks
    }
    try:
        for future in as_completed(futures):
            task = futures[future]
            try:
                yield task, future.result()
            except KilledWorker as exc:
                yield task, RuntimeError(
                    f"the worker process running batch {task.batch_id} died (killed, out of "
                    f"memory or crashed): {exc}"
                )
            except Exception as exc:  # noqa: BLE001 - the batch failed
                yield task, exc
    finally:
        # interrupted: do not leave batches running on a cluster that outlives us
        running = [f for f in futures if not f.done()]
        if running:
            client.cancel(running)


def run_sweep(
    sweep: SweepConfig | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    retry_failed: bool = False,
    cache_dir: str | os.PathLike | None = DEFAULT_CACHE_DIR,
    client: Client | None = None,
    processes: bool = True,
    command: str | None = None,
    connect_timeout: float | None = None,
) -> dict[str, Any]:
    """Run the sweep ``sweep`` into the folder ``out_dir``, skipping the runs done there.

    Everything that can refuse the sweep is checked before anything is written into
    ``out_dir``: the sweep file, the arguments, the folder (a writable folder, or one
    that can be made), its ``settings.json`` and run files, and the scheduler (connected
    to within ``connect_timeout``).

    Parameters
    ----------
    sweep:
        A [`SweepConfig`][asap.sweep.config.SweepConfig], or the path of a sweep file (TOML).
    out_dir:
        The output folder, made if need be; a folder of the same sweep (or of a smaller
        grid with the same settings) resumes it. A run file there that cannot be read as
        its run's record is not counted done: the run is computed again, its file
        replaced, and the summary's ``unreadable`` names it.
    workers:
        Worker processes of the local Dask cluster (default
        [`default_workers`][asap.sweep.execute.default_workers]);
        ``0`` runs every batch in this process, without Dask.
    scheduler:
        Address of a running Dask scheduler (``tcp://host:8786``) to use instead. It is
        connected to only if there is something to run.
    progress:
        A progress bar over the runs.
    retry_failed:
        Run again the runs recorded as failed.
    cache_dir:
        JAX's persistent compilation cache on every worker (``None``: none).
    client:
        A ``dask.distributed.Client`` to use instead (the caller closes it).
    processes:
        Whether the local cluster's workers are processes (``False``: threads of this
        process, light, for tests).
    command:
        The command line, recorded in ``sweep.json``.
    connect_timeout:
        Seconds allowed to connect to ``scheduler`` (default
        [`SCHEDULER_TIMEOUT_S`][asap.sweep.execute.SCHEDULER_TIMEOUT_S]).

    Returns
    -------
    dict
        ``runs`` (the rows of ``metrics.json``), and what ``sweep.json`` holds: of the
        grid's runs, ``total``, ``done``, ``ok``, ``failed`` (with ``failed_runs``, their
        ids and errors), ``computed`` (simulated by this call), ``skipped`` (found
        done) and ``complete``; ``unreadable`` (run files of the grid that could not be
        read, whose runs were computed again: ``file`` and ``why``); ``earlier_runs``
        (runs of earlier grids in the folder, kept in ``metrics.json``) and
        ``left_out`` (run files that are not, and why); ``wall_s``, ``runs_per_s`` and
        ``batches`` (timing per batch).

    Raises
    ------
    SweepConfigError
        If the sweep file, the output folder, its ``settings.json`` or one of its run
        files (made with other settings) is not usable;
        [`SchedulerError`][asap.sweep.execute.SchedulerError] if the
        scheduler cannot be reached. Nothing has been written then.
    """
    start = time.perf_counter()
    out = check_output_folder(out_dir)
    if not isinstance(sweep, SweepConfig):
        sweep = load_sweep_config(sweep)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 0):
        raise ValueError(f"workers must be a non-negative integer, got {workers!r}")
    if scheduler is not None and client is not None:
        raise ValueError("give scheduler or client, not both")
    plan = plan_sweep(sweep)
    new_settings = check_settings(out, plan)
    done, unreadable = load_done(out, plan, retry_failed=retry_failed)
    skipped = len(done)
    pending = [r for r in plan.runs if r.run_id not in done]
    cache = None if cache_dir is None else str(cache_dir)
    tasks = make_batches(plan, pending, sweep.batch_size, cache)
    n_workers = default_workers(len(tasks)) if workers is None else workers

    own: list = []  # cluster objects this call started and must close
    where = "this process" if tasks else "nothing to run"
    if tasks and client is None and scheduler is not None:
        # before anything is written: a wrong address leaves the folder as it was
        client = connect_scheduler(
            scheduler, SCHEDULER_TIMEOUT_S if connect_timeout is None else connect_timeout)
        own.append(client)
        where = f"scheduler {scheduler}"

    bar = None
    timings: list[dict] = []
    computed = 0
    prepared = False  # the aggregate is written only into a folder this call prepared
    try:
        out.mkdir(parents=True, exist_ok=True)
        if new_settings is not None:
            write_settings(out, new_settings)
        write_config(out, plan)
        prepared = True
        if progress:
            bar = tqdm(total=len(plan.runs), initial=skipped, desc="sweep", unit="run",
                       dynamic_ncols=True)
        if tasks:
            if client is None and n_workers > 0:
                cluster = LocalCluster(
                    n_workers=n_workers, threads_per_worker=1, processes=processes,
                    dashboard_address=None, silence_logs=40,  # logging.ERROR
                )
                own.append(cluster)
                client = Client(cluster)
                own.insert(0, client)
                where = f"local cluster of {n_workers} worker " + (
                    "processes" if processes else "threads")
            elif client is not None and not own:
                address = getattr(getattr(client, "scheduler", None), "address", None)
                where = f"the client's cluster {address}"
            stream = _in_process(tasks) if client is None else _on_cluster(client, tasks)
            try:
                for task, outcome in stream:
                    if isinstance(outcome, BaseException):
                        rows = failed_rows(task, plan.specs[task.system], outcome)
                        timings.append({"batch_id": task.batch_id, "runs": len(task.runs),
                                        "failed": rows[0]["error"]})
                    else:
                        rows, timing = outcome["rows"], outcome["timing"]
                        timings.append(timing)
                    for row in rows:
                        write_run(out, row, task.settings_id)
                        done[row["run_id"]] = row
                    computed += len(rows)
                    if bar is not None:
                        bar.update(len(rows))
                        failed = sum(1 for r in done.values() if r.get("status") == "failed")
                        if failed:
                            bar.set_postfix_str(f"{failed} failed")
            finally:
                stream.close()  # cancels what is still running on a cluster
    finally:
        if bar is not None:
            bar.close()
        for thing in own:
            try:
                thing.close()
            except Exception:  # noqa: BLE001 - closing must not hide the real error
                pass
        # also when interrupted: the aggregate holds every run done so far
        if prepared:
            summary = _aggregate(out, plan, done, skipped, computed, timings, start, where,
                                 command, unreadable)
    return summary


def _aggregate(out: Path, plan: SweepPlan, done: dict[str, dict], skipped: int, computed: int,
               timings: list[dict], start: float, where: str, command: str | None,
               unreadable: list[dict]) -> dict:
    """Write ``metrics.json``, ``metrics.csv`` and ``sweep.json`` from the done runs
    and the runs of earlier grids in ``out``."""
    rows = [done[r.run_id] for r in plan.runs if r.run_id in done]
    kept, left_out = earlier_runs(out, plan)
    failed = [r for r in rows if r.get("status") == "failed"]
    wall = time.perf_counter() - start
    compute_s = sum(t.get("wall_s", 0.0) for t in timings)
    status = {
        "name": plan.sweep.name,
        "command": command,
        "total": len(plan.runs),
        "done": len(rows),
        "ok": len(rows) - len(failed),
        "failed": len(failed),
        "pending": len(plan.runs) - len(rows),
        "complete": len(rows) == len(plan.runs),
        "computed": computed,
        "skipped": skipped,
        "batch_size": plan.sweep.batch_size,
        "where": where,
        "wall_s": wall,
        "runs_per_s": computed / wall if computed and wall > 0 else None,
        "failed_runs": [{"run_id": r["run_id"], "error": r.get("error")} for r in failed],
        "unreadable": unreadable,
        "earlier_runs": len(kept),
        "left_out": left_out,
        "batches": timings,
        "batch_wall_s_total": compute_s,
        "machine": machine_info(),
    }
    write_aggregate(out, rows + kept, status)
    return {**status, "runs": rows + kept}


def summary_text(summary: Mapping[str, Any], out: str | os.PathLike) -> str:
    """A few lines for the terminal.

    Parameters
    ----------
    summary:
        What [`run_sweep`][asap.sweep.execute.run_sweep] returned.
    out:
        The output folder, for the last line.
    """
    lines = [
        f"{summary['done']} of {summary['total']} runs done: {summary['ok']} ok, "
        f"{summary['failed']} failed ({summary['computed']} computed now, "
        f"{summary['skipped']} found done) in {summary['wall_s']:.1f} s on {summary['where']}"
        + (f", {summary['runs_per_s']:.2f} runs/s" if summary["runs_per_s"] else ""),
    ]
    for r in summary["failed_runs"][:10]:
        lines.append(f"  failed {r['run_id']}: {r['error']}")
    if len(summary["failed_runs"]) > 10:
        lines.append(f"  ... and {len(summary['failed_runs']) - 10} more (metrics.json)")
    if summary["failed"]:
        lines.append(f"{summary['failed']} of {summary['total']} runs failed (sweep.json "
                     "lists them; --retry-failed runs them again)")
    unreadable = summary.get("unreadable", [])
    if unreadable:
        lines.append(f"warning: {len(unreadable)} run files could not be read as run records; "
                     "their runs were computed again and the files replaced:")
        lines += [f"  {r['file']}: {r['why']}" for r in unreadable[:10]]
        if len(unreadable) > 10:
            lines.append(f"  ... and {len(unreadable) - 10} more (sweep.json)")
    if summary["earlier_runs"]:
        lines.append(f"metrics.json also holds {summary['earlier_runs']} runs of earlier "
                     "grids in this folder, made with the same settings")
    if summary["left_out"]:
        lines.append(f"{len(summary['left_out'])} run files left out of metrics.json:")
        lines += [f"  {r['file']}: {r['why']}" for r in summary["left_out"][:10]]
        if len(summary["left_out"]) > 10:
            lines.append(f"  ... and {len(summary['left_out']) - 10} more (sweep.json)")
    lines.append(f"results written to {out}")
    return "\n".join(lines)
