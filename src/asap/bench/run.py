"""``asap bench``: every measurement of the package, one after the other, into one JSON."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from asap._io import check_output_dir, write_json
from asap.bench.accuracy import FINE_FACTOR
from asap.bench.configurations import SYSTEMS, load_system, measure_configurations
from asap.bench.nmpc import BASELINE_DURATION, run_baseline
from asap.bench.scaling import QUICK_SCALING_HORIZONS, SCALING_HORIZONS, measure_scaling
from asap.bench.studies import run_studies
from asap.bench.targets import evaluate_targets
from asap.bench.timing import CYCLES, QUICK_COMPILER_OPTIONS, QUICK_CYCLES, WARMUP_CYCLES
from asap.compilation import cpu_configuration
from asap.provenance import machine_info
from asap.studies.registry import UnknownStudyError
from asap.version import __version__


def run_bench(
    json_path: str | os.PathLike | None = None,
    *,
    systems: Sequence[str] = SYSTEMS,
    orders: Sequence[int] = (1, 2),
    quick: bool = False,
    cycles: int | None = None,
    studies: bool = False,
    baseline: str | None = None,
    duration: float | None = None,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """Everything ``asap bench`` measures; prints as it goes and writes ``json_path``.

    Parameters
    ----------
    json_path:
        Where to write the results (atomically), or ``None``.
    systems:
        Which of [`SYSTEMS`][asap.bench.configurations.SYSTEMS]; one the study registry does
        not have is skipped and named in ``systems_skipped``.
    orders:
        SAC orders (each timed adaptive and not).
    quick:
        For tests and CI, not for reporting: [`QUICK_CYCLES`][asap.bench.timing.QUICK_CYCLES]
        cycles, compiled with [`QUICK_COMPILER_OPTIONS`][asap.bench.timing.QUICK_COMPILER_OPTIONS],
        the growth measured on three short horizons of the cheapest configuration (lowest
        order, non-adaptive) and studies (if asked for) in their quick versions.
    cycles:
        Timed cycles per configuration (default [`CYCLES`][asap.bench.timing.CYCLES], or
        [`QUICK_CYCLES`][asap.bench.timing.QUICK_CYCLES]).
    studies:
        Also run each system's whole study (minutes) and record its wall time.
    baseline:
        ``"nmpc"``: also run [`run_baseline`][asap.bench.nmpc.run_baseline].
    duration:
        Length (s) of each baseline scenario (default
        [`BASELINE_DURATION`][asap.bench.nmpc.BASELINE_DURATION]).
    progress:
        Print what is being measured.
    command:
        The command line, recorded in the results.

    Returns
    -------
    dict
        What is written to ``json_path``: the machine (at start and end), the method,
        ``cycles``, ``horizon_scaling``, ``studies``, ``baseline`` (if run), the
        targets and whether each is met. The keys are listed on the benchmarks page of
        the documentation.
    """
    if baseline not in (None, "nmpc"):
        raise ValueError(f"baseline must be 'nmpc' or None, got {baseline!r}")
    if duration is not None and baseline is None:
        raise ValueError("duration is the length of the baseline's scenarios: give baseline='nmpc'")
    systems = list(dict.fromkeys(systems))
    for name in systems:
        if name not in SYSTEMS:
            raise ValueError(f"systems must be among {SYSTEMS}, got {name!r}")
    if not systems:
        raise ValueError("systems must not be empty")
    orders = list(dict.fromkeys(int(o) for o in orders))
    if not orders or any(o not in (1, 2) for o in orders):
        raise ValueError(f"orders must be a non-empty subset of (1, 2), got {orders}")
    if cycles is None:
        cycles = QUICK_CYCLES if quick else CYCLES
    if not isinstance(cycles, int) or cycles < 1:
        raise ValueError(f"cycles must be a positive integer, got {cycles!r}")
    if json_path is not None:
        # minutes of timing must not end in a file that cannot be written
        target = Path(json_path)
        if target.is_dir():
            raise ValueError(f"--json {str(target)!r} is a folder, not a file")
        check_output_dir(target.parent, "the folder of --json")

    def say(text: str) -> None:
        if progress:
            print(f"[bench] {text}", file=sys.stderr, flush=True)

    started = time.time()
    machine_start = _machine()
    loaded, skipped = [], {}
    for name in systems:
        try:
            loaded.append(load_system(name))
        except UnknownStudyError as exc:
            skipped[name] = f"not measured: {exc}"
            say(f"{name} skipped ({exc})")
    if not loaded:
        raise ValueError(f"none of the systems {systems} is available: {skipped}")

    extra = QUICK_COMPILER_OPTIONS if quick else None
    cycles_rows: list[dict] = []
    for bench in loaded:
        cycles_rows += measure_configurations(bench, orders, cycles=cycles, progress=say,
                                              extra_compiler_options=extra)

    # growth with the horizon, on the first system: the hardest configuration measured
    # (the target's, second-order adaptive); --quick takes the cheapest to compile
    scale_sys = loaded[0]
    scale_order, scale_adaptive = (min(orders), False) if quick else (max(orders), True)
    horizons = (QUICK_SCALING_HORIZONS if quick else SCALING_HORIZONS)[scale_sys.name]
    scaling = measure_scaling(scale_sys, scale_order, scale_adaptive, horizons,
                              measured=cycles_rows, cycles=cycles,
                              extra_compiler_options=extra, progress=say)

    studies_out: dict[str, Any] = {"run": False, "note": "not run: give --studies (minutes)"}
    if studies:
        say("whole studies (this takes minutes)")
        studies_out = run_studies(loaded, quick=quick)

    baseline_out = None
    if baseline == "nmpc":
        baseline_out = run_baseline(
            BASELINE_DURATION if duration is None else duration, progress=say
        )

    targets = evaluate_targets(cycles_rows, scaling, baseline_out)
    results: dict[str, Any] = {
        "asap_version": __version__,
        "command": command,
        "created_unix": started,
        "wall_s": time.time() - started,
        "quick": bool(quick),
        "machine": machine_start,
        "cpu_runtime": cpu_configuration(),
        "compilation_cache": "off while compiling the timed cycles",
        "machine_at_end": _machine(),
        "method": {
            "cycles_timed": cycles,
            "warmup_cycles": WARMUP_CYCLES,
            "timing": "each call of the compiled cycle from Python, to block_until_ready, "
                      "in closed loop on the study's plant from the study's initial state "
                      "with the true parameters (plant integration not timed); dispatch_ms: "
                      "the same call of a program that computes nothing",
            "compile": "trace + lower + XLA compile of the cycle, with the study's XLA options"
                       + (f" and {QUICK_COMPILER_OPTIONS} (--quick: the numbers check the "
                          "machinery, they are not the benchmark)" if quick else ""),
            "prediction": f"controller's RK4 rollout vs. the same at dt/{FINE_FACTOR}, under "
                          "the committed controls, at the middle timed sample",
        },
        "cycles": cycles_rows,
        "horizon_scaling": scaling,
        "studies": studies_out,
        "systems_skipped": skipped,
        "targets": targets,
        "targets_met": {t["name"]: t["met"] for t in targets},
    }
    if baseline_out is not None:
        results["baseline"] = baseline_out
    if json_path is not None:
        write_json(json_path, results)
    return results


def _machine() -> dict[str, Any]:
    """[`asap.provenance.machine_info`][asap.provenance.machine_info] and whether JAX computes in
    float64: the precision of every timed cycle."""
    return {**machine_info(), "x64": bool(jax.config.jax_enable_x64)}
