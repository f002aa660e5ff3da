"""The text tables ``asap bench`` prints: cycles, the NMPC baseline, the whole report."""

from __future__ import annotations

import math
from typing import Any


def format_cycles(rows: list[dict]) -> str:
    """The cycles (``asap bench``'s ``cycles``) as a text table."""
    head = (f"{'system':14} {'order':>5} {'adaptive':>8} {'T s':>5} {'steps':>5} "
            f"{'median ms':>9} {'p95 ms':>7} {'disp ms':>7} {'compile s':>9} "
            f"{'pos err m':>9} {'rel err':>8} {'load':>5}")
    lines = [head]
    for r in rows:
        p = r.get("prediction", {})
        lines.append(
            f"{r['system']:14} {r['order']:>5} {str(r['adaptive']):>8} {r['horizon_s']:>5g} "
            f"{r['horizon_steps']:>5} {r['median_ms']:>9.3f} {r['p95_ms']:>7.3f} "
            f"{r.get('dispatch_ms', math.nan):>7.3f} {r['compile_s']:>9.2f} "
            f"{p.get('max_position_error_m', math.nan):>9.1e} "
            f"{p.get('relative_state_error', math.nan):>8.1e} "
            f"{r.get('load_average', [math.nan])[0]:>5.2f}"
        )
    return "\n".join(lines)


def format_baseline(baseline: dict) -> str:
    """The baseline's scenarios ([`run_baseline`][asap.bench.nmpc.run_baseline]) as a text table."""
    lines = [f"NMPC baseline on the glider, {baseline['duration_s']:g} s per scenario",
             f"{'scenario':13} {'ctrl':5} {'median ms':>9} {'p95 ms':>8} {'RMSE m':>7} "
             f"{'m0 rev/100s':>11} {'speed-up':>8} {'RMSE x':>6} {'goal':>5}"]
    for r in baseline["scenarios"]:
        for c in ("nmpc", "sac"):
            s = r[c]
            ratio = r["rmse_ratio_sac_over_nmpc"]
            tail = (f" {r['speedup']:>8.0f} {math.nan if ratio is None else ratio:>6.2f} "
                    f"{str(r['goal_met']):>5}") if c == "sac" else ""
            lines.append(
                f"{r['scenario']:13} {c:5} {s['step_ms_median']:>9.3f} {s['step_ms_p95']:>8.3f} "
                f"{s['rmse_m']:>7.3f} {s['m0_reversals_per_100s']:>11.0f}{tail}"
            )
    return "\n".join(lines)


def _format_cpu_runtime(cpu: dict[str, Any] | None) -> str:
    """One line on the XLA CPU runtime the cycles ran under
    ([`asap.compilation.cpu_configuration`][asap.compilation.cpu_configuration])."""
    if not cpu:
        return "XLA CPU runtime: not recorded"
    loops = {True: f"on (loops under {cpu.get('small_loop_bytes')} bytes)", False: "off",
             None: "n/a (not the CPU)"}[cpu.get("single_kernel_loops")]
    dispatch = {True: "synchronous", False: "asynchronous", None: "not recorded"}[
        cpu.get("synchronous_dispatch")]
    return (f"XLA CPU runtime: {cpu.get('threads')} thread(s) in its pool "
            f"({cpu.get('threads_from')}), single-kernel loops {loops}, {dispatch} dispatch")


def format_report(results: dict) -> str:
    """The printed report of [`run_bench`][asap.bench.run.run_bench], from its results."""
    m = results["machine"]
    lines = [
        f"asap bench: {m.get('cpus')} CPUs ({m.get('cpu_model') or 'unknown CPU'}), load "
        f"average {m['load_average_1_5_15']} at start, "
        f"{results['machine_at_end']['load_average_1_5_15']} at end; "
        f"{results['method']['cycles_timed']} timed cycles per configuration",
        _format_cpu_runtime(results.get("cpu_runtime")),
        *(["--quick: compiled without XLA's backend optimisation; these numbers check the "
           "machinery, they are not the benchmark"] if results["quick"] else []),
        "",
        format_cycles(results["cycles"]),
        "",
    ]
    for name, why in results["systems_skipped"].items():
        lines.append(f"{name}: {why}")
    s = results["horizon_scaling"]
    f = s["fit"]
    lines += [
        f"growth with the horizon ({s['system']}, order {s['order']}, "
        f"{'adaptive' if s['adaptive'] else 'non-adaptive'}): "
        + ", ".join(f"{p['horizon_steps']} steps {p['median_ms']:.3f} ms" for p in s["points"]),
        f"  line: {f['intercept_ms']:.3f} ms + {f['slope_us_per_step']:.2f} us/step, "
        f"R^2 {f['r2']:.3f}, largest relative residual {f['max_relative_residual']:.1%} "
        f"({'linear' if s['linear'] else 'not linear'} by {s['criterion']})",
        f"  line of the fastest cycles: {s['fit_of_min']['intercept_ms']:.3f} ms + "
        f"{s['fit_of_min']['slope_us_per_step']:.2f} us/step, largest relative residual "
        f"{s['fit_of_min']['max_relative_residual']:.1%}",
    ]
    st = results["studies"]
    if not st.get("run"):
        lines.append(f"whole studies: {st.get('note')}")
    else:
        for name, v in st.items():
            if isinstance(v, dict):
                lines.append(f"whole study {name}: "
                             + (f"{v['wall_s']:.1f} s wall ({v['runs']} runs of "
                                f"{v['duration_s']} s)" if v.get("run") else v.get("note", "")))
    if "baseline" in results:
        lines += ["", format_baseline(results["baseline"])]
    lines += ["", "targets:"]
    for t in results["targets"]:
        verdict = {True: "met", False: "NOT met", None: "not measured"}[t["met"]]
        measured = "-" if t["measured"] is None else f"{t['measured']:.4g}"
        lines.append(f"  {t['description']}: {measured} {t['unit']} "
                     f"({t['comparison']} {t['limit']:g}): "
                     f"{verdict}")
    return "\n".join(lines)
