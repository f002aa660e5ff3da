"""Running a parameter-error study: its batches, then its files.

[`run_order`][asap.studies.runner.run_order] runs all cases of one SAC order as one compiled,
batched closed loop; [`run_study`][asap.studies.runner.run_study] runs every order of a
configuration and writes the study's outputs, all atomically (a file is complete or absent):
``metrics.json`` (a list of runs), ``metrics.csv``, ``summary.md``, ``config.json``,
``timing.json``, figures in PNG and SVG, and the uniform-error runs as ``runs/*.npz``
([`load`][asap.simulation.result.SimulationResult.load]).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from asap._io import ensure_output_dir, json_ready, write_json, write_text
from asap.actuators import as_rate_limits
from asap.compilation import enable_compilation_cache
from asap.provenance import machine_info
from asap.simulation import SimulationResult, simulate_batch
from asap.studies.cases import Case, file_label, make_cases, start_cases
from asap.studies.controllers import study_controller
from asap.studies.figures import (
    figure_controls,
    figure_errors,
    figure_parameters,
    figure_paths,
    focus,
)
from asap.studies.metrics import run_metrics
from asap.studies.report import (
    estimation_table,
    expectation_check,
    lost_table,
    rmse_table,
    starts_table,
    summary_markdown,
    switching_table,
    unknown_table,
    write_csv,
)
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec


@dataclass
class BatchRecord:
    """One compiled batch: its results and what it cost."""

    order: int
    cases: list[Case]
    results: list[SimulationResult]
    wall_s: float
    run_s: float

    @property
    def compile_s(self) -> float:
        return self.wall_s - self.run_s


def run_order(
    spec: StudySpec,
    config: StudyConfig,
    order: int,
    cases: Sequence[Case],
    progress: Callable[[int], None] | None = None,
    cache: dict | None = None,
) -> BatchRecord:
    """All cases of one SAC order in one compiled, batched closed loop.

    ``cache``: a dict kept between calls with the same ``spec``, ``config`` and
    ``order``, where the controller and the compiled closed loops are kept
    (``programs`` of [`simulate_batch`][asap.simulation.batch.simulate_batch]): later batches of the
    same size skip building, tracing and compiling ([`asap.sweep`][asap.sweep]).

    The adaptive, non-adaptive and oracle runs share one program: each starts
    [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] with ``adapt`` on or off
    ([`init_state`][asap.adaptive.AdaptiveSAC.init_state]). Compiling the closed loop costs more
    than simulating a quick study, so one program per order, not one per variant, is what keeps a
    study inside its time budget.
    """
    controller = None if cache is None else cache.get("controller")
    if controller is None:
        controller = study_controller(spec, config, order)
        if cache is not None:
            cache["controller"] = controller
    states = [controller.init_state(c.theta0, adapt=c.variant == "adaptive") for c in cases]
    thetas = np.stack([c.theta0 for c in cases])
    x0s = np.stack([
        np.asarray(config.plant.x0 if c.x0 is None else c.x0, dtype=np.float64) for c in cases
    ])
    metas = [
        {"study": config.study, "order": order, "variant": c.variant, "zeta": c.zeta,
         "seed": c.seed, "pattern": c.pattern, "label": c.label, "start": c.start}
        for c in cases
    ]
    start = time.perf_counter()
    results = simulate_batch(
        spec.plant,
        controller,
        x0s,
        config.cases.duration,
        thetas,
        substeps=config.plant.substeps,
        metas=metas,
        rate_limits=(
            None if config.plant.rate_limits is None else np.asarray(config.plant.rate_limits)
        ),
        progress=progress if progress is not None else False,
        chunks=config.runner.chunks,
        states=states,
        workers=config.runner.workers,
        compiler_options=dict(config.runner.compiler_options),
        programs=None if cache is None else cache.setdefault("programs", {}),
    )
    wall = time.perf_counter() - start
    K = results[0].control.shape[0]
    run_s = float(results[0].cycle_time[0]) * K * len(cases)
    return BatchRecord(order, list(cases), results, wall, run_s)


def run_study(
    spec: StudySpec,
    config: StudyConfig,
    out_dir: str | os.PathLike,
    *,
    progress: bool = True,
    command: str | None = None,
    save_runs: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Run every case of ``config`` for ``spec``, write the outputs into ``out_dir``.

    ``cache_dir``: see
    [`asap.compilation.enable_compilation_cache`][asap.compilation.enable_compilation_cache].

    Returns a dict with ``runs`` (the rows of ``metrics.json``), ``facts`` (the ratios
    of the summary, per controller), ``verdicts``, ``timing``, ``config``, ``files`` and
    ``markdown`` (the summary text).
    """
    out = ensure_output_dir(out_dir, "the output folder")
    machine_start = machine_info()
    cache = enable_compilation_cache(cache_dir)
    start = time.perf_counter()
    as_rate_limits(config.plant.rate_limits, spec.plant)  # validate before compiling anything
    cases = make_cases(spec.theta_star, config) + start_cases(spec)
    K = int(math.floor(config.cases.duration / config.controller.ts + 1e-9))
    total = K * len(cases) * len(config.cases.orders)
    bar = None
    if progress:
        bar = tqdm(total=total, desc=f"{config.study} study", unit="cycle", unit_scale=True,
                   dynamic_ncols=True)
    rows: list[dict] = []
    start_rows: list[dict] = []
    records: dict[tuple, SimulationResult] = {}
    timing: dict[str, Any] = {"batches": []}
    try:
        for order in config.cases.orders:
            if bar is not None:
                bar.set_postfix_str(f"sac{order}: compiling")

            def step(n: int, order=order) -> None:
                if bar is not None:
                    bar.set_postfix_str(f"sac{order}: simulating {len(cases)} runs")
                    bar.update(n)

            record = run_order(spec, config, order, cases, progress=step)
            for case, result in zip(record.cases, record.results, strict=True):
                if case.start is not None:
                    start_rows.append(
                        {"start": case.start, "x0": [float(v) for v in case.x0],
                         **run_metrics(spec, config, case, result, order)}
                    )
                    continue
                rows.append(run_metrics(spec, config, case, result, order))
                if case.pattern != "unknown" and (case.seed is None or case.seed == 0):
                    key = (f"sac{order}", case.variant, round(case.zeta, 6), case.seed)
                    records[key] = result
            meta = record.results[0].meta
            timing["batches"].append({
                "controller": f"sac{order}",
                "runs": len(cases),
                "cycles_per_run": K,
                "workers": meta.get("batch_workers"),
                "wall_s": record.wall_s,
                "trace_and_lower_s": meta.get("batch_trace_and_lower_s"),
                "compile_s": meta.get("batch_compile_s"),
                "setup_s": record.wall_s - record.run_s - meta.get("batch_compile_s", 0.0),
                "simulate_s": record.run_s,
                "cycle_ms_amortised": 1e3 * record.run_s / (K * len(cases)),
            })
    finally:
        if bar is not None:
            bar.close()
    rows = json_ready(rows)
    start_rows = json_ready(start_rows)
    simulate_wall = time.perf_counter() - start
    # the expensive part is done: keep its numbers even if a figure fails later
    config_dict = config.to_dict()
    config_dict["theta_star"] = dict(
        zip(spec.plant.param_names, map(float, spec.theta_star), strict=True)
    )
    config_dict["input_bounds"] = {
        n: [float(lo), float(hi)]
        for n, lo, hi in zip(spec.plant.input_names, spec.plant.lower, spec.plant.upper,
                             strict=True)
    }
    config_dict["runs"] = [
        {"variant": c.variant, "zeta": c.zeta, "seed": c.seed, "pattern": c.pattern,
         "theta0": [float(v) for v in c.theta0]}
        for c in cases if c.start is None
    ]
    if spec.oracle_starts:
        config_dict["oracle_starts"] = {n: list(map(float, x0)) for n, x0 in spec.oracle_starts}
    write_json(out / "config.json", config_dict)
    write_json(out / "metrics.json", rows)
    write_csv(out / "metrics.csv", rows)
    if start_rows:
        write_json(out / "oracle_starts.json", start_rows)

    files = []
    paths, params = spec.figure_numbers
    for order in config.cases.orders:
        c = f"sac{order}"
        figure_paths(spec, config, records, c, out)
        if config.cases.seeds:
            figure_paths(spec, config, records, c, out, seed=0)
            files.append(f"fig{paths}_paths_mixed_seed0_{c}")
        figure_parameters(spec, config, records, c, out)
        figure_controls(spec, config, records, c, out)
        figure_errors(spec, config, records, c, out)
        if spec.extra_figures is not None:
            files += spec.extra_figures(spec, config, records, c, out)
        files += [f"fig{paths}_paths_{c}", f"fig{params}_parameter_errors_{c}", f"controls_{c}",
                  f"position_errors_{c}"]
    if save_runs:
        for (c, variant, zeta, seed), result in records.items():
            name = "oracle" if variant == "oracle" else f"{variant}_{file_label(zeta)}"
            if seed is not None:
                name += f"_seed{seed}"
            result.save(out / "runs" / f"{c}_{name}.npz")

    facts_all, verdicts_all, sections = {}, {}, []
    for order in config.cases.orders:
        c = f"sac{order}"
        table, facts = rmse_table(rows, config, c)
        check_fn = spec.expectation if spec.expectation is not None else expectation_check
        check, verdicts = check_fn(facts, c, rows)
        facts_all[c], verdicts_all[c] = facts, verdicts
        half = focus(spec, config) or list(config.cases.zetas)
        sections.append(
            f"### {c}: position RMSE over the whole run (m)\n\n{table}\n\n"
            f"{spec.expectation_title}:\n\n{check or '- (no such case in this run)'}\n\n"
            f"### {c}: input switching (uniform errors)\n\n"
            f"{switching_table(rows, spec, config, c, half)}\n"
        )
        unknown = unknown_table(rows, c)
        if unknown:
            sections.append(f"### {c}: completely unknown parameters\n\n{unknown}\n")
        sections.append(f"### {c}: runs that lose the track\n\n{lost_table(rows, c)}\n")
        course = estimation_table(rows, c)
        if course:
            sections.append(f"### {c}: the estimates over time\n\n{course}\n")
        if start_rows:
            sections.append(
                f"### {c}: the oracle from other initial states\n\n"
                f"{starts_table(start_rows, c, config)}\n"
            )
    wall = time.perf_counter() - start
    timing.update({
        "compilation_cache": cache,
        "simulate_and_metrics_s": simulate_wall,
        "wall_s": wall,
        "machine_at_start": machine_start,
        "machine_at_end": machine_info(),
    })
    discussion = spec.discussion(rows, config) if spec.discussion is not None else ""
    markdown = summary_markdown(spec, config, rows, sections, discussion, timing, command)
    write_text(out / "summary.md", markdown)
    write_json(out / "timing.json", timing)
    return {
        "runs": rows,
        "oracle_starts": start_rows,
        "facts": facts_all,
        "verdicts": verdicts_all,
        "timing": timing,
        "config": config_dict,
        "files": sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()),
        "markdown": markdown,
    }
