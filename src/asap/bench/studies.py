"""The wall time of whole studies, each run in a fresh process into a temporary folder."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any

from asap.bench.configurations import BenchSystem, load_system
from asap.provenance import load_average


def study_wall_time(name: str, quick: bool = False) -> dict[str, Any]:
    """Run one system's whole study into a temporary folder, in this process.

    The study compiles afresh (no persistent compilation cache), so that the time is
    what a first run costs.

    Parameters
    ----------
    name:
        One of [`SYSTEMS`][asap.bench.configurations.SYSTEMS].
    quick:
        Run the study's quick version.

    Returns
    -------
    dict
        ``run``, ``wall_s`` (measured here), ``study_wall_s`` and ``batches`` (the
        study's own timing), ``runs``, ``duration_s`` (of each run), and the load
        averages before and after.
    """
    bench = load_system(name)
    runner = bench.study.run
    load_before = load_average()
    with tempfile.TemporaryDirectory(prefix=f"asap-bench-{bench.name}-") as tmp:
        start = time.perf_counter()
        summary = runner(tmp, **_accepted(runner, quick=quick, progress=False,
                                          cache_dir=None, save_runs=False))
        wall = time.perf_counter() - start
    timing = summary.get("timing", {})
    return {
        "run": True,
        "wall_s": float(wall),
        "study_wall_s": timing.get("wall_s"),
        "batches": timing.get("batches"),
        "runs": len(summary.get("runs", [])),
        "duration_s": summary.get("config", {}).get("cases", {}).get("duration"),
        "load_average_before": load_before,
        "load_average_after": load_average(),
    }


def run_studies(systems: Sequence[BenchSystem], quick: bool = False) -> dict[str, Any]:
    """Each system's whole study, each in a fresh process:
    [`study_wall_time`][asap.bench.studies.study_wall_time].

    A fresh process starts with XLA's default CPU thread pool (``NPROC`` removed from
    its environment), which the studies' threads of batched runs need, whatever this
    process's pool is ([`asap.compilation.configure_cpu`][asap.compilation.configure_cpu]); and its
    time is what ``asap reproduce`` costs. ``wall_s`` is measured inside that process.

    Parameters
    ----------
    systems:
        The systems whose studies to run.
    quick:
        Run the studies' quick versions.

    Raises
    ------
    RuntimeError
        If a study's process fails (the message names the study and ends with the
        process's last lines of error output).
    """
    out: dict[str, Any] = {"run": True, "quick": bool(quick), "process": "one fresh per study"}
    env = {k: v for k, v in os.environ.items() if k != "NPROC"}
    code = ("import json, sys; from asap.bench.studies import study_wall_time; "
            "print(json.dumps(study_wall_time(sys.argv[1], sys.argv[2] == '1')))")
    for bench in systems:
        done = subprocess.run(
            [sys.executable, "-c", code, bench.name, "1" if quick else "0"],
            capture_output=True, text=True, env=env, check=False,
        )
        if done.returncode != 0:
            tail = done.stderr.strip().splitlines()[-5:]
            raise RuntimeError(f"the {bench.name} study failed (exit {done.returncode}): "
                               + " | ".join(tail))
        out[bench.name] = json.loads(done.stdout.strip().splitlines()[-1])
    return out


def _accepted(fn: Callable, **kwargs: Any) -> dict[str, Any]:
    """The ``kwargs`` that ``fn`` takes: a study's ``run`` need take only the options its
    registry entry names."""
    params = inspect.signature(fn).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return kwargs
    return {k: v for k, v in kwargs.items() if k in params}
