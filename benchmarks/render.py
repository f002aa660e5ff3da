"""Render the result tables of the README and the docs from the committed result files.

Every table of measured results in ``README.md`` and ``docs/**/*.md`` sits between

    <!-- render: NAME -->
    <!-- end render -->

and is generated here from the JSON under ``benchmarks/results/`` (written by the
commands in ``benchmarks/README.md``), so that a table cannot drift from its file:

    python benchmarks/render.py            # rewrite the tables in place
    python benchmarks/render.py --check    # exit 1 if a table differs from its files

``tests/test_render.py`` runs the check.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path

from asap.studies.fish import COASTING

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
MARKER = re.compile(
    r"(<!-- render: (?P<name>[a-z0-9-]+) -->\n)(?P<body>.*?)(<!-- end render -->)", re.S
)


def load(relative: str) -> object:
    """A results file, by its path under ``benchmarks/results/``."""
    path = RESULTS / relative
    if not path.is_file():
        raise FileNotFoundError(f"results file {path} is missing: see benchmarks/README.md")
    return json.loads(path.read_text())


# ---------------------------------------------------------------------- formatting
def num(value, digits: int = 3) -> str:
    """A figure for a table: ``n/a`` for none, 3 significant places by default."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if abs(value) >= 100:
        return f"{value:.0f}"
    if abs(value) >= 10:
        return f"{value:.1f}"
    return f"{value:.{digits}g}" if abs(value) < 0.01 else f"{value:.{digits}f}"


def ms(value) -> str:
    return "n/a" if value is None else f"{value:.2f} ms"


def pct(value: float) -> str:
    return f"{value * 100:+.0f} %"


def measured_where(machine: dict) -> str:
    """When, at which commit and on which machine a results file was measured."""
    date = (machine.get("date") or "undated")[:10]
    commit = machine.get("commit") or "an installed copy"
    cpus = machine.get("cpus_usable") or machine.get("cpus")
    model = machine.get("cpu_model") or "CPU"
    return f"{date}, commit `{commit}`, {cpus} × {model}"


def provenance(machine: dict, what: str) -> str:
    """The line under a table: when, at which commit, on which machine, at what load."""
    load = machine.get("load_average_1_5_15") or machine.get("load_average")
    load_text = f", load average {load[0]:.2f}" if load else ""
    return f"*{what}: {measured_where(machine)}{load_text}.*"


def upright(run: dict) -> str:
    """When a swing-up stays upright for good from, or ``never``."""
    return "never" if run["upright_from_s"] is None else f"{run['upright_from_s']:.2f} s"


def table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------- the studies
def study_rows(name: str) -> list[dict]:
    return load(f"{name}/metrics.json")


def find(rows, variant, zeta=None, pattern=None):
    for r in rows:
        if r["variant"] != variant or r["controller"] != "sac2":
            continue
        if variant == "oracle":
            return r
        if math.isclose(r["zeta"], zeta) and r["pattern"] == pattern:
            return r
    return None


def mixed(rows, variant, zeta) -> list[float]:
    return sorted(
        r["rmse_position_m"] for r in rows
        if r["controller"] == "sac2" and r["variant"] == variant and r["pattern"] == "mixed"
        and math.isclose(r["zeta"], zeta)
    )


def median(values: list[float]) -> float | None:
    if not values:
        return None
    n = len(values)
    return values[n // 2] if n % 2 else 0.5 * (values[n // 2 - 1] + values[n // 2])


def lost(run: dict) -> bool:
    """Whether a run lost the track: diverged, or the fish's ``lost_circle`` (as the
    studies' ``asap.studies.report.lost`` counts it)."""
    return bool(run["diverged"] or run.get("lost_circle", False))


def zetas_of(rows) -> list[float]:
    seen: list[float] = []
    for r in rows:
        if (r["variant"] != "oracle" and r["pattern"] != "unknown"
                and not any(math.isclose(r["zeta"], z) for z in seen)):
            seen.append(r["zeta"])
    return seen


def study_table(name: str, command: str | None = None) -> str:
    """RMSE of the position over the whole run, per initial error (the studies' table)."""
    rows = study_rows(name)
    command = command or f"asap reproduce {name}"
    oracle = find(rows, "oracle")["rmse_position_m"]
    body = []
    for zeta in zetas_of(rows):
        a = find(rows, "adaptive", zeta, "uniform")["rmse_position_m"]
        n = find(rows, "non-adaptive", zeta, "uniform")["rmse_position_m"]
        am, nm = mixed(rows, "adaptive", zeta), mixed(rows, "non-adaptive", zeta)
        diverged = sum(1 for r in rows if r["controller"] == "sac2"
                       and r["variant"] == "adaptive" and math.isclose(r["zeta"], zeta)
                       and r["diverged"])
        body.append([
            pct(zeta), num(a), f"{a / oracle:.2f}", num(n), f"{n / oracle:.2f}",
            f"{num(median(am))} [{num(am[-1]) if am else 'n/a'}]",
            f"{num(median(nm))} [{num(nm[-1]) if nm else 'n/a'}]",
            f"{sum(1 for v in am if v <= 1.5 * oracle)} of {len(am)}",
            str(diverged),
        ])
    timing = load(f"{name}/timing.json")
    head = ["zeta", "adaptive, uniform", "/ oracle", "non-adaptive, uniform", "/ oracle",
            "adaptive, mixed: median [max]", "non-adaptive, mixed: median [max]",
            "mixed adaptive within 1.5 × oracle", "adaptive runs diverged"]
    runs = len(rows)
    duration = rows[0]["duration_s"]
    return "\n".join([
        f"Position RMSE over the whole run, m (second-order SAC; the oracle's is "
        f"{num(oracle)} m; {runs} runs of {duration:g} s):",
        "",
        table(head, body),
        "",
        provenance(timing["machine_at_start"],
                   f"`{command}`, {timing['wall_s']:.0f} s wall time"),
    ])


def unknown_verdicts(runs: list[dict], oracle: float) -> tuple[int, int, int]:
    """Of the completely unknown ``runs`` (adaptive and non-adaptive from each draw): how many
    adaptive runs end within twice the ``oracle``'s RMSE, how many beat the non-adaptive run
    from the same draw, and the number of draws."""
    pairs: dict = {}
    for r in runs:
        pairs.setdefault(r["seed"], {})[r["variant"]] = r["rmse_position_m"]
    within = sum(p["adaptive"] <= 2.0 * oracle for p in pairs.values())
    better = sum(p["adaptive"] < p["non-adaptive"] for p in pairs.values())
    return within, better, len(pairs)


def unknown_starts() -> str:
    """The completely unknown starts of both studies (theta(0) within a factor of the
    truth), against the targets: adaptive within 2 x the oracle, better than non-adaptive."""
    body, machines = [], []
    for name in ("glider", "fish"):
        rows = [r for r in study_rows(name) if r["controller"] == "sac2"]
        runs = [r for r in rows if r["pattern"] == "unknown"]
        if not runs:
            continue
        oracle = find(rows, "oracle")["rmse_position_m"]
        a = sorted(r["rmse_position_m"] for r in runs if r["variant"] == "adaptive")
        n = sorted(r["rmse_position_m"] for r in runs if r["variant"] == "non-adaptive")
        within, better, draws = unknown_verdicts(runs, oracle)
        lost_runs = [sum(lost(r) for r in runs if r["variant"] == v)
                     for v in ("adaptive", "non-adaptive")]
        start = median(sorted(r["initial_param_rel_error"] for r in runs
                              if r["variant"] == "adaptive"))
        end = median(sorted(r["final_param_rel_error"] for r in runs
                            if r["variant"] == "adaptive"))
        body.append([name, str(len(a)), num(oracle), f"{num(median(a))} [{num(a[-1])}]",
                     f"{within} of {draws}",
                     f"{num(median(n))} [{num(n[-1])}]", f"{better} of {draws}",
                     f"{lost_runs[0]} / {lost_runs[1]}", f"{num(start)} -> {num(end)}"])
        machines.append((load(f"{name}/timing.json")["machine_at_start"], name))
    if not body:
        raise FileNotFoundError("no completely unknown runs in the studies' metrics.json")
    head = ["study", "draws", "oracle", "adaptive: median [max]", "adaptive within 2 × oracle",
            "non-adaptive: median [max]", "adaptive better than non-adaptive",
            "lost: adaptive / non-adaptive", "parameter error, median: start -> end"]
    lines = ["Position RMSE in m over the whole run, second-order SAC, each parameter drawn "
             "log-uniformly within a factor of 10 of the truth (sign kept):", "",
             table(head, body), ""]
    lines += [provenance(m, f"`asap reproduce {n}`") for m, n in machines]
    return "\n".join(lines)


ESTIMATOR_STUDIES = {
    "glider": ("glider", "asap reproduce glider"),
    "fish": ("fish", "asap reproduce fish"),
    "glider-rate-limited": ("glider, slow actuators",
                            "asap reproduce glider --rate-limits 0.005 0.02"),
}
"""The results folders that have a scaled twin (``FOLDER-scaled``): their label in the
tables and the command that writes them."""

VARIANTS = (("paper", "paper", ""), ("scaled", "paper", "-scaled"),
            ("paper", "heading", "-heading"), ("scaled", "heading", "-heading-scaled"))
"""Each row of a study in the estimator comparison: the estimator, SAC's cost, and the
suffix of its results folder (rows whose folder is missing are left out)."""


def estimator_comparison(studies: tuple[str, ...] = tuple(ESTIMATOR_STUDIES)) -> str:
    """The paper's estimator against the scaled one, in ``studies`` (keys of
    ``ESTIMATOR_STUDIES``), each with the paper's cost and, where measured, the heading cost
    (`VARIANTS`), by the targets of adaptation that never makes tracking worse."""
    body, machines = [], []
    for study in studies:
        name, command = ESTIMATOR_STUDIES[study]
        for label, cost, suffix in VARIANTS:
            folder = study + suffix
            if not (RESULTS / folder / "metrics.json").is_file():
                continue
            rows = [r for r in study_rows(folder) if r["controller"] == "sac2"]
            oracle = find(rows, "oracle")["rmse_position_m"]
            known = [r for r in rows if r["pattern"] in ("uniform", "mixed")]
            adaptive = [r for r in known if r["variant"] == "adaptive"]
            lost_runs = sum(lost(r) for r in adaptive)
            cells = worse = 0
            for zeta in zetas_of(rows):
                a = find(rows, "adaptive", zeta, "uniform")["rmse_position_m"]
                n = find(rows, "non-adaptive", zeta, "uniform")["rmse_position_m"]
                am, nm = median(mixed(rows, "adaptive", zeta)), median(
                    mixed(rows, "non-adaptive", zeta))
                cells += 2
                worse += (a > n) + (am is not None and nm is not None and am > nm)
            half = [v for z in (0.5, -0.5) for v in mixed(rows, "adaptive", z)]
            start = median(sorted(r["initial_param_rel_error"] for r in adaptive))
            end = median(sorted(r["final_param_rel_error"] for r in adaptive))
            within, better, draws = unknown_verdicts(
                [r for r in rows if r["pattern"] == "unknown"], oracle)
            body.append([
                name, label, cost, f"{lost_runs} of {len(adaptive)}",
                f"{cells - worse} of {cells}",
                f"{sum(v <= 1.5 * oracle for v in half)} of {len(half)}",
                f"{num(start)} -> {num(end)}",
                f"{within} of {draws}", f"{better} of {draws}",
            ])
            machines.append((load(f"{folder}/timing.json")["machine_at_start"],
                             command + ("" if label == "paper" else " --estimator scaled")
                             + ("" if cost == "paper" else f" --cost {cost}")))
    head = ["study", "estimator", "SAC's cost", "adaptive runs lost", "adaptive ≤ non-adaptive "
            "(uniform and mixed median, per zeta)", "mixed ±50 % within 1.5 × oracle",
            "parameter error, median: start -> end", "unknown: within 2 × oracle",
            "unknown: better than non-adaptive"]
    lines = [table(head, body), ""]
    lines += [provenance(m, f"`{c}`") for m, c in machines]
    return "\n".join(lines)


def run_label(run: dict) -> str:
    """A study run's name in a table: its variant, error and pattern (``seed`` of mixed and
    unknown starts)."""
    if run["pattern"] == "unknown":
        return f"{run['variant']}, unknown, seed {run['seed']}"
    where = "uniform" if run["pattern"] == "uniform" else f"mixed, seed {run['seed']}"
    return f"{run['variant']}, {pct(run['zeta'])} {where}"


def fish_lost() -> str:
    """Every adaptive fish run that loses the circle, with both estimators, and the oracle's
    lost starts: how long the tail gets no input, and how fast the fish swims."""
    # the oracle does not depend on the estimator: the paper's study's, as its starts are
    speed = find(study_rows("fish"), "oracle")["speed_mean_m_s"]

    def row(estimator: str, name: str, run: dict) -> list[str]:
        return [estimator, name, num(run["rmse_position_after_settle_m"]),
                f"{100 * run['no_input_fraction']:.0f} %",
                f"{run['speed_max_m_s'] / speed:.1f}"]

    body, machines = [], []
    for label, folder in (("paper", "fish"), ("scaled", "fish-scaled")):
        body += [row(label, run_label(r), r) for r in study_rows(folder)
                 if r["controller"] == "sac2" and r["variant"] == "adaptive" and lost(r)]
        machines.append((load(f"{folder}/timing.json")["machine_at_start"],
                         "asap reproduce fish" + ("" if label == "paper" else
                                                  " --estimator scaled")))
    body += [row("(none)", f"oracle, {r['start']}", r)
             for r in load("fish/oracle_starts.json") if lost(r)]
    # the non-adaptive runs do not depend on the estimator either
    other = [r for r in study_rows("fish") if r["variant"] == "non-adaptive" and lost(r)]
    coasting = sum(r["no_input_fraction"] >= COASTING for r in other)
    head = ["estimator", "adaptive run", "second-lap RMSE, m", "samples with no input",
            "top speed / oracle's mean speed"]
    return "\n".join([
        table(head, body), "",
        f"Of the {len(other)} non-adaptive runs that lose the circle, {coasting} get no input "
        f"in at least {100 * COASTING:.0f} % of their samples.", "",
        *(provenance(m, f"`{c}`") for m, c in machines),
    ])


def fish_basin() -> str:
    """For each lost fish run, the oracle restarted from the states the run passed through:
    from when on the run was lost, whatever the estimator learns after."""
    data = load("fish-basin.json")
    runs: dict[str, list[dict]] = {}
    for r in data["restarts"]:
        runs.setdefault(r["run"], []).append(r)
    times = sorted({r["time_s"] for r in data["restarts"]})
    body = []
    for name, rows in runs.items():
        by_time = {r["time_s"]: r for r in rows}
        cells = [f"{num(by_time[t]['oracle_second_lap_rmse_m'])}"
                 + (" (lost)" if by_time[t]["oracle_lost_circle"] else "") for t in times]
        error = by_time[times[-1]]["position_error_at_time_m"]
        body.append([name.replace("_", " "), num(rows[0]["run_second_lap_rmse_m"]),
                     *cells, num(error)])
    head = ["run", "its second-lap RMSE", *(f"oracle from its state at {t:g} s" for t in times),
            f"its position error at {times[-1]:g} s"]
    return "\n".join([
        "Second-lap position RMSE in m of the oracle restarted from each run's state at a "
        f"time, rotated back to the start of the circle (lost: above {data['tracking_bound_m']:g} "
        "m); the first row restarts the oracle from its own states, the check of the mapping:",
        "", table(head, body), "",
        provenance(data["machine"], f"`{data['command']}`"),
    ])


def fish_heading_weights() -> str:
    """The fish's oracle from its eight starts against the weight of the heading cost:
    how many starts it tracks from, its RMSE from the reference's start, the starts lost."""
    data = load("fish-heading/weights.json")
    by_weight: dict[float, list[dict]] = {}
    for r in data["runs"]:
        by_weight.setdefault(r["weight"], []).append(r)
    body = []
    for weight, rows in by_weight.items():
        home = rows[0]  # the reference's own start comes first
        lost_starts = [r["start"] for r in rows if r["lost_circle"]]
        body.append([
            "0 (the paper's cost)" if weight == 0.0 else f"{weight:g}",
            f"{len(rows) - len(lost_starts)} of {len(rows)}", num(home["rmse_position_m"], 4),
            num(home["second_lap_rmse_m"]), ", ".join(lost_starts) or "none",
        ])
    head = ["heading weight w", "starts tracked", "on the reference: RMSE over the run",
            "over the second lap", "starts lost"]
    return "\n".join([
        "The oracle (true parameters) of the fish study from its eight starts, 360 s, position "
        f"RMSE in m (lost: above {data['tracking_bound_m']:g} m over the second lap):", "",
        table(head, body), "",
        provenance(data["machine"], f"`{data['command']}`"),
    ])


def fish_nmpc_starts() -> str:
    """The oracle from its eight starts under SAC (both costs) and under NMPC at each
    horizon measured (every file of ``fish-nmpc/``): second-lap RMSE per start, the starts
    tracked, the time per sample."""
    main = load("fish-nmpc/starts.json")  # every start, and SAC timed beside the NMPC
    nmpc = [main] + [load(f"fish-nmpc/{f.name}") for f in
                     sorted((RESULTS / "fish-nmpc").glob("*.json")) if f.name != "starts.json"]
    sac = load("fish-heading/weights.json")
    columns: list[tuple[str, dict[str, dict]]] = []
    for weight, label in ((0.0, "SAC, the paper's cost"), (300.0, "SAC, heading cost")):
        runs = {r["start"]: r for r in sac["runs"] if r["weight"] == weight}
        if runs:
            columns.append((label, runs))
    horizons = sorted({r["horizon_s"] for data in nmpc for r in data["runs"]})
    for horizon in horizons:
        runs = {r["start"]: r for data in nmpc for r in data["runs"]
                if r["horizon_s"] == horizon}
        columns.append((f"NMPC, T = {horizon:g} s", runs))
    starts = [r["start"] for r in main["runs"] if r["horizon_s"] == horizons[0]]

    def cell(run: dict | None) -> str:
        if run is None:
            return "not run"
        lap = num(run["second_lap_rmse_m"])
        return f"{lap} (lost)" if run["lost_circle"] else lap

    body = [[start] + [cell(runs.get(start)) for _, runs in columns] for start in starts]
    body.append(["starts tracked"] + [
        f"{sum(not runs[s]['lost_circle'] for s in starts if s in runs)} of "
        f"{sum(s in runs for s in starts)}" for _, runs in columns])
    home = starts[0]
    body.append(["on the reference: RMSE over the run"] + [
        num(runs[home]["rmse_position_m"], 4) if home in runs else "not run"
        for _, runs in columns])
    body.append(["time per sample from the reference's start, median"] + [
        ms(main["sac_cycle_median_ms"]) if label == "SAC, the paper's cost"
        else f"{runs[home]['solve_median_ms']:.0f} ms" if label.startswith("NMPC") and home in runs
        else "" for label, runs in columns])
    return "\n".join([
        "Second-lap position RMSE in m of the fish's oracle (true parameters) from its eight "
        f"starts, 360 s (lost: above {main['tracking_bound_m']:g} m). SAC at the study's "
        "10 s horizon; NMPC on the tail's amplitude and bias with the paper's cost and "
        f"R = {main['R_tail']:g}. SAC's time is a cycle of `asap.simulate`'s loop, the "
        "NMPC's IPOPT's solve:", "",
        table(["start", *[label for label, _ in columns]], body), "",
        *[provenance(data["machine"], f"`{data['command']}`") for data in nmpc],
        provenance(sac["machine"], f"`{sac['command']}`"),
    ])


def cart_pendulum_table() -> str:
    data = load("cart-pendulum/metrics.json")
    body = []
    for r in data["runs"]:
        body.append([f"asap SAC, order {r['order']}", f"{r['tracking_cost']:.0f}", upright(r),
                     num(r["upright_last_2s"]), f"{r['max_cart_position_m']:.2f} m",
                     ms(r["cycle_ms_median"])])
    ref = data["saclib_reference"]
    body.append(["saclib (the SAC authors' C++ library, first order)",
                 f"{ref['tracking_cost']:.0f}", f"{ref['upright_from_s']:.2f} s", "", "", ""])
    return "\n".join([
        table(["controller", "tracking cost ½∫eᵀQe", "upright for good from",
               "upright over the last 2 s", "largest cart excursion", "cycle, median"], body),
        "",
        provenance(data["machine"], f"`asap reproduce cart-pendulum`, "
                   f"{data['wall_time_s']:.0f} s wall time"),
    ])


# ---------------------------------------------------------------------- the benchmark
def bench() -> dict:
    return load("bench.json")


def bench_cycles() -> str:
    data = bench()
    body = []
    for r in data["cycles"]:
        p = r.get("prediction") or {}
        body.append([
            r["system"], str(r["order"]), num(bool(r["adaptive"])), ms(r["median_ms"]),
            ms(r["p95_ms"]), ms(r.get("dispatch_ms")),
            f"{r['compile_s']:.1f} s", num(p.get("max_position_error_m"), 2),
        ])
    return "\n".join([
        table(["system", "order", "adaptive", "median", "p95", "of it dispatch",
               "compile", "prediction error, m"], body),
        "",
        provenance(data["machine"], "`asap bench`"),
    ])


def bench_horizon() -> str:
    scaling = bench().get("horizon_scaling")
    if not scaling:
        return "*Not measured in the committed run.*"
    body = [[f"{p['horizon_s']:g} s", str(p["horizon_steps"]), ms(p["median_ms"])]
            for p in scaling["points"]]
    fit = scaling["fit"]
    return "\n".join([
        table(["horizon", "steps", "median cycle"], body),
        "",
        f"Fit: {fit['intercept_ms']:.3f} ms {'+' if fit['slope_us_per_step'] >= 0 else '−'} "
        f"{abs(fit['slope_us_per_step']):.1f} µs per step, "
        f"largest residual {fit['max_relative_residual'] * 100:.1f} % "
        f"({scaling['system']}, order {scaling['order']}, "
        f"{'adaptive' if scaling['adaptive'] else 'plain'}).",
    ])


def bench_nmpc() -> str:
    baseline = bench().get("baseline")
    if not baseline or "scenarios" not in baseline:
        return "*Not measured in the committed run.*"
    body = []
    for r in baseline["scenarios"]:
        n, s = r["nmpc"], r["sac"]
        body.append([
            r["scenario"], f"{n['step_ms_median']:.1f} / {n['step_ms_p95']:.0f} ms",
            f"{s['step_ms_median']:.2f} / {s['step_ms_p95']:.2f} ms", f"{r['speedup']:.0f} ×",
            num(n["rmse_m"]), num(s["rmse_m"]), num(r["rmse_ratio_sac_over_nmpc"], 2),
            f"{n['m0_reversals_per_100s']:.0f} / {s['m0_reversals_per_100s']:.0f}",
        ])
    return "\n".join([
        f"The glider, {baseline['duration_s']:g} s per scenario, NMPC (CasADi, IPOPT) and "
        "second-order SAC in one process, same plant, horizon, tracking cost and bounds:",
        "",
        table(["scenario", "NMPC step, median / p95", "SAC step, median / p95", "speed-up",
               "NMPC RMSE, m", "SAC RMSE, m", "SAC / NMPC", "m0 reversals per 100 s, NMPC / SAC"],
              body),
    ])


def bench_targets() -> str:
    """Each target of ``asap bench``, its limit, what the committed run measured, met or not."""
    data = bench()
    verdicts = {True: "met", False: "**not met**", None: "not measured"}
    signs = {"<=": "≤", ">=": "≥"}
    body = [[t["description"], f"{signs[t['comparison']]} {t['limit']:g} {t['unit']}",
             "n/a" if t["measured"] is None else f"{t['measured']:.3g} {t['unit']}",
             verdicts[t["met"]]] for t in data["targets"]]
    return "\n".join([table(["target", "limit", "measured", "verdict"], body), "",
                      provenance(data["machine"], "`asap bench`")])


def bench_studies() -> str:
    studies = bench().get("studies") or {}
    body = []
    for name in ("glider", "fish"):
        s = studies.get(name)
        if isinstance(s, dict) and s.get("run"):
            body.append([name, str(s["runs"]), f"{s['wall_s']:.0f} s"])
    if not body:
        return "*Not measured in the committed run.*"
    return table(["study", "runs", "wall time, fresh process, compiled afresh"], body)


def cycle_time() -> str:
    data = load("cycle_time.json")
    body = [[f"order {r['order']}", num(bool(r["adaptive"])), ms(r["median_ms"]),
             ms(r["p95_ms"]), f"{r['compile_s']:.1f} s"] for r in data["cycles"]]
    overhead = data["overhead"]
    lines = [
        table(["cart-pendulum cycle", "adaptive", "median", "p95", "compile"], body),
        "",
        "The adaptive loop's overhead, in interleaved pairs on the same samples: "
        + "; ".join(f"order {k}: {o['overhead'] * 100:+.1f} % (the plain cycle against its "
                    f"own copy {o['a_a'] * 100:+.1f} %)" for k, o in sorted(overhead.items()))
        + ".",
        "",
        provenance(data["machine"], "`python benchmarks/cycle_time.py`"),
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------- the README
def headline() -> str:
    cart = load("cart-pendulum/metrics.json")
    cart_rows = []
    for r in cart["runs"]:
        cart_rows.append([f"asap, order {r['order']}", f"{r['tracking_cost']:.0f}", upright(r),
                          ms(r["cycle_ms_median"])])
    ref = cart["saclib_reference"]
    cart_rows.append(["saclib (C++, first order)", f"{ref['tracking_cost']:.0f}",
                      f"{ref['upright_from_s']:.2f} s", ""])

    study_rows_, study_machines = [], []
    for name, focus in (("glider", 0.5), ("fish", 0.9)):
        rows = study_rows(name)
        scaled = study_rows(f"{name}-scaled")
        oracle = find(rows, "oracle")["rmse_position_m"]
        for zeta in (focus, -focus):
            a = find(rows, "adaptive", zeta, "uniform")["rmse_position_m"]
            n = find(rows, "non-adaptive", zeta, "uniform")["rmse_position_m"]
            am, nm = mixed(rows, "adaptive", zeta), mixed(rows, "non-adaptive", zeta)
            sa = find(scaled, "adaptive", zeta, "uniform")["rmse_position_m"]
            sm = mixed(scaled, "adaptive", zeta)
            study_rows_.append([name, pct(zeta), num(oracle), num(a), num(sa), num(n),
                                num(median(am)), num(median(sm)), num(median(nm))])
        study_machines += [measured_where(load(f"{folder}/timing.json")["machine_at_start"])
                           for folder in (name, f"{name}-scaled")]
    studies_line = ("*The studies: `asap reproduce glider|fish [--estimator scaled]`, "
                    + "; ".join(sorted(set(study_machines))) + ".*")

    parts = [
        "**Cart-pendulum swing-up** (T = 1.2 s, ts = 1/60 s, |u| ≤ 10 m/s², from hanging):",
        "",
        table(["controller", "tracking cost", "upright for good from", "cycle"], cart_rows),
        "",
        provenance(cart["machine"], "`asap reproduce cart-pendulum`"),
        "",
        "**The paper's studies**, position RMSE in m over the whole run, second-order SAC "
        "(uniform: every parameter off by zeta; mixed: each off by zeta in a random "
        "direction, 10 patterns):",
        "",
        table(["study", "zeta", "oracle", "adaptive", "adaptive, scaled estimator",
               "non-adaptive", "adaptive, mixed median", "adaptive scaled, mixed median",
               "non-adaptive, mixed median"], study_rows_),
        "",
        studies_line,
    ]
    data = bench()
    baseline = data.get("baseline")
    extra = []
    if (RESULTS / "nmpc-60s.json").is_file():
        nmpc = load("nmpc-60s.json")
        rows = []
        for r in nmpc["baseline"]["scenarios"]:
            b = r["best_sac"]
            rows.append([r["scenario"], num(r["nmpc"]["rmse_m"]), num(r["sac"]["rmse_m"]),
                         f"{num(b['rmse_m'])} ({b['configuration']}, T = {b['horizon_s']:g} s)",
                         f"{r['nmpc']['step_ms_median']:.1f} ms",
                         f"{b['step_ms_median']:.2f} ms", f"{r['best_speedup']:.0f} ×"])
        parts += [
            "",
            f"**Against nonlinear MPC** (CasADi and IPOPT, the glider, "
            f"{nmpc['baseline']['duration_s']:g} s per scenario, the same plant, cost and "
            "bounds; slow actuators: 5 mm/s and 20 g/s):",
            "",
            table(["scenario", "NMPC RMSE, m", "paper SAC RMSE, m", "best SAC RMSE, m",
                   "NMPC step", "best SAC step", "speed-up"], rows),
        ]
        extra = [provenance(nmpc["machine"], "NMPC against SAC")]
    elif baseline and "scenarios" in baseline:
        extra = [provenance(data["machine"], "NMPC against SAC")]
        rows = []
        for r in baseline["scenarios"]:
            rows.append([r["scenario"], f"{r['nmpc']['step_ms_median']:.1f} ms",
                         f"{r['sac']['step_ms_median']:.2f} ms", f"{r['speedup']:.0f} ×",
                         num(r["nmpc"]["rmse_m"]), num(r["sac"]["rmse_m"])])
        parts += [
            "",
            f"**Against nonlinear MPC** (CasADi and IPOPT, the glider, "
            f"{baseline['duration_s']:g} s, same plant, horizon, cost and bounds):",
            "",
            table(["scenario", "NMPC step", "SAC step", "speed-up", "NMPC RMSE, m",
                   "SAC RMSE, m"], rows),
        ]
    parts += ["", *extra]
    return "\n".join(parts)


def nmpc_baseline() -> str:
    """The NMPC, the paper's SAC and the best SAC in the four scenarios, at 60 and 400 s."""
    body, machines = [], []
    for name in ("nmpc-60s.json", "nmpc-400s.json"):
        path = RESULTS / name
        if not path.is_file():
            continue
        data = load(name)
        machines.append((data["machine"], data["command"], data.get("machine_at_end", {})))
        for r in data["baseline"]["scenarios"]:
            n, s, b, lng = r["nmpc"], r["sac"], r["best_sac"], r.get("nmpc_equal_horizon")
            body.append([
                r["scenario"], f"{r['duration_s']:g} s",
                f"{num(n['rmse_m'])} / {num(s['rmse_m'])} / {num(b['rmse_m'])}",
                num(r["best_rmse_ratio_over_nmpc"], 2),
                f"{n['m0_reversals_per_100s']:.0f} / {s['m0_reversals_per_100s']:.0f} / "
                f"{b['m0_reversals_per_100s']:.0f}",
                f"{b['configuration']}, T = {b['horizon_s']:g} s",
                f"{n['step_ms_median']:.1f} (p95 {n['step_ms_p95']:.0f}) / "
                f"{b['step_ms_median']:.2f} (p95 {b['step_ms_p95']:.2f})",
                f"{r['best_speedup']:.0f} ×",
                "" if lng is None else
                f"{num(lng['rmse_m'])}, {lng['step_ms_median']:.0f} ms",
            ])
    if not body:
        raise FileNotFoundError("no NMPC baseline results (nmpc-60s.json, nmpc-400s.json)")
    head = ["scenario", "run", "RMSE m: NMPC / paper SAC / best SAC", "best / NMPC",
            "m0 reversals per 100 s: NMPC / paper / best", "best SAC", "step ms: NMPC / best",
            "speed-up", "NMPC at the best SAC's horizon: RMSE, step"]
    lines = [table(head, body), ""]
    for m, c, end in machines:
        line = provenance(m, f"`{c}`")
        at_end = end.get("load_average_1_5_15")
        if at_end:  # a long run: the load it ended at says what it ran under
            line = line[:-2] + f", {at_end[0]:.2f} at the end (5-min {at_end[1]:.2f}).*"
        lines.append(line)
    return "\n".join(lines)


RENDERERS: dict[str, Callable[[], str]] = {
    "headline": headline,
    "cart-pendulum": cart_pendulum_table,
    "glider-study": lambda: study_table("glider"),
    "fish-study": lambda: study_table("fish"),
    "glider-slow-study": lambda: study_table(
        "glider-rate-limited", "asap reproduce glider --rate-limits 0.005 0.02"),
    "nmpc-baseline": nmpc_baseline,
    "unknown-starts": unknown_starts,
    "estimators": estimator_comparison,
    "glider-estimators": lambda: estimator_comparison(("glider", "glider-rate-limited")),
    "fish-estimators": lambda: estimator_comparison(("fish",)),
    "fish-basin": fish_basin,
    "fish-lost": fish_lost,
    "fish-heading-weights": fish_heading_weights,
    "fish-nmpc-starts": fish_nmpc_starts,
    "bench-cycles": bench_cycles,
    "bench-horizon": bench_horizon,
    "bench-nmpc": bench_nmpc,
    "bench-studies": bench_studies,
    "bench-targets": bench_targets,
    "cycle-time": cycle_time,
}
"""What each marker name renders."""


# ---------------------------------------------------------------------- the files
def rendered(text: str, where: str = "") -> str:
    """``text`` with every marked table rendered afresh."""

    def fill(match: re.Match) -> str:
        name = match.group("name")
        if name not in RENDERERS:
            raise KeyError(f"{where}: unknown table {name!r}; the tables are {sorted(RENDERERS)}")
        return f"{match.group(1)}\n{RENDERERS[name]().strip()}\n\n{match.group(4)}"

    return MARKER.sub(fill, text)


def marked_files() -> list[Path]:
    """The README and every docs page (those without markers are left as they are)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="change nothing; exit 1 if a table differs from its files")
    args = parser.parse_args(argv)
    stale = []
    for path in marked_files():
        text = path.read_text()
        new = rendered(text, str(path.relative_to(ROOT)))
        if new != text:
            stale.append(path.relative_to(ROOT))
            if not args.check:
                path.write_text(new)
    if args.check and stale:
        print("tables out of date (run python benchmarks/render.py): "
              + ", ".join(map(str, stale)), file=sys.stderr)
        return 1
    if not args.check:
        print("rendered: " + (", ".join(map(str, stale)) if stale else "nothing changed"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
