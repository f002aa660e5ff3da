"""The study's tables and ``summary.md``, from the rows of ``metrics.json``."""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from asap._io import write_text
from asap.studies.cases import zeta_label
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec


def find_run(rows: list[dict], controller: str, variant: str, zeta: float | None = None,
             seed: int | None = None, pattern: str | None = None) -> dict | None:
    for r in rows:
        if r["controller"] != controller or r["variant"] != variant:
            continue
        if variant == "oracle":
            return r
        if zeta is not None and not math.isclose(r["zeta"], zeta):
            continue
        if pattern is not None and r["pattern"] != pattern:
            continue
        if seed is not None and r["seed"] != seed:
            continue
        return r
    return None


def select(rows: list[dict], controller: str, variant: str, zeta: float, pattern: str):
    return [
        r for r in rows
        if r["controller"] == controller and r["variant"] == variant
        and r["pattern"] == pattern and math.isclose(r["zeta"], zeta)
    ]


def ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return a / b


def fmt(value, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if abs(value) >= 1e3:
        return f"{value:.0f}"
    if abs(value) < 1e-2:
        return f"{value:.{digits}g}"
    return f"{value:.{digits}f}"


def rmse_table(rows: list[dict], config: StudyConfig, controller: str) -> tuple[str, list[dict]]:
    """The RMSE table of one controller and the ratios it shows, per zeta."""
    oracle = find_run(rows, controller, "oracle")
    o = oracle["rmse_position_m"] if oracle else None
    lines = [
        "| zeta | oracle | adaptive | non-adaptive | adaptive / oracle | non-adaptive / oracle"
        " | mixed adaptive, median [max] | mixed non-adaptive, median [max]"
        " | mixed adaptive / oracle, max | mixed non-adaptive / oracle, median |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    facts = []
    for zeta in config.cases.zetas:
        a = find_run(rows, controller, "adaptive", zeta, pattern="uniform")
        n = find_run(rows, controller, "non-adaptive", zeta, pattern="uniform")
        am = [r["rmse_position_m"] for r in select(rows, controller, "adaptive", zeta, "mixed")]
        nm = [r["rmse_position_m"] for r in select(rows, controller, "non-adaptive", zeta, "mixed")]
        ar = a["rmse_position_m"] if a else None
        nr = n["rmse_position_m"] if n else None
        fact = {
            "zeta": zeta, "oracle": o, "adaptive": ar, "non_adaptive": nr,
            "adaptive_over_oracle": ratio(ar, o), "non_adaptive_over_oracle": ratio(nr, o),
            "mixed_adaptive_median": float(np.median(am)) if am else None,
            "mixed_adaptive_max": float(np.max(am)) if am else None,
            "mixed_non_adaptive_median": float(np.median(nm)) if nm else None,
            "mixed_non_adaptive_max": float(np.max(nm)) if nm else None,
        }
        fact["mixed_adaptive_max_over_oracle"] = ratio(fact["mixed_adaptive_max"], o)
        fact["mixed_non_adaptive_median_over_oracle"] = ratio(
            fact["mixed_non_adaptive_median"], o
        )
        facts.append(fact)
        mixed_a = f"{fmt(fact['mixed_adaptive_median'])} [{fmt(fact['mixed_adaptive_max'])}]" \
            if am else "n/a"
        mixed_n = f"{fmt(fact['mixed_non_adaptive_median'])} " \
            f"[{fmt(fact['mixed_non_adaptive_max'])}]" if nm else "n/a"
        lines.append(
            f"| {zeta_label(zeta)} | {fmt(o)} | {fmt(ar)} | {fmt(nr)} | "
            f"{fmt(fact['adaptive_over_oracle'], 2)} | "
            f"{fmt(fact['non_adaptive_over_oracle'], 2)} | "
            f"{mixed_a} | {mixed_n} | {fmt(fact['mixed_adaptive_max_over_oracle'], 2)} | "
            f"{fmt(fact['mixed_non_adaptive_median_over_oracle'], 2)} |"
        )
    return "\n".join(lines), facts


def starts_table(start_rows: list[dict], controller: str, config: StudyConfig) -> str:
    """The oracle's RMSE from each extra initial state (``oracle_starts``)."""
    lines = [
        f"| start | x0 | RMSE (m) | RMSE after {config.cases.settle_time:g} s (m) |"
        " max error (m) |",
        "|---|---|---|---|---|",
    ]
    for r in start_rows:
        if r["controller"] != controller:
            continue
        x0 = ", ".join(f"{v:.4g}" for v in r["x0"])
        lines.append(
            f"| {r['start']} | ({x0}) | {fmt(r['rmse_position_m'])} | "
            f"{fmt(r['rmse_position_after_settle_m'])} | {fmt(r['max_position_error_m'])} |"
        )
    return "\n".join(lines)


def switching_table(rows: list[dict], spec: StudySpec, config: StudyConfig, controller: str,
                    zetas: Sequence[float]) -> str:
    """Input switching of the oracle and of the uniform-error runs at ``zetas``."""
    names = spec.plant.input_names
    head = "| run |" + "".join(
        f" {n} reversals / 100 s | {n} travel / 100 s | {n} time at bounds | {n} sign changes |"
        for n in names
    )
    lines = [head, "|---|" + "---|" * (4 * len(names))]
    picks = [("oracle", find_run(rows, controller, "oracle"))]
    for zeta in zetas:
        for variant in ("adaptive", "non-adaptive"):
            picks.append(
                (f"{variant} {zeta_label(zeta)}",
                 find_run(rows, controller, variant, zeta, pattern="uniform"))
            )
    for label, r in picks:
        if r is None:
            continue
        cells = "".join(
            f" {r[f'{n}_reversals_per_100s']:.1f} | {fmt(r[f'{n}_total_variation_per_100s'])} |"
            f" {100 * r[f'{n}_time_at_bounds']:.0f} % | {r[f'{n}_sign_changes']} |"
            for n in names
        )
        lines.append(f"| {label} |{cells}")
    return "\n".join(lines)


def expectation_check(facts: list[dict], controller: str, rows: list[dict],
                      ratio_bound: float = 1.5, worse_factor: float = 2.0) -> tuple[str, dict]:
    """The issue's expectation at +-50 %, measured: adaptive within ``ratio_bound`` of
    the oracle, non-adaptive "clearly worse" (taken as at least ``worse_factor`` times
    the oracle's RMSE)."""
    lines = []
    verdicts = {}
    for f in facts:
        if not math.isclose(abs(f["zeta"]), 0.5):
            continue
        z = zeta_label(f["zeta"])
        checks = {
            "uniform_adaptive_within_bound": (
                f["adaptive_over_oracle"] is not None and f["adaptive_over_oracle"] <= ratio_bound
            ),
            "uniform_non_adaptive_clearly_worse": (
                f["non_adaptive_over_oracle"] is not None
                and f["non_adaptive_over_oracle"] >= worse_factor
            ),
            "mixed_adaptive_all_within_bound": (
                f["mixed_adaptive_max_over_oracle"] is not None
                and f["mixed_adaptive_max_over_oracle"] <= ratio_bound
            ),
            "mixed_non_adaptive_median_clearly_worse": (
                f["mixed_non_adaptive_median_over_oracle"] is not None
                and f["mixed_non_adaptive_median_over_oracle"] >= worse_factor
            ),
        }
        verdicts[z] = checks
        mixed = [
            r for r in rows
            if r["controller"] == controller and r["pattern"] == "mixed"
            and r["variant"] == "adaptive" and math.isclose(r["zeta"], f["zeta"])
        ]
        n_ok = sum(
            1 for r in mixed
            if f["oracle"] and r["rmse_position_m"] <= ratio_bound * f["oracle"]
        )
        meets = "meets" if checks["uniform_adaptive_within_bound"] else "MISSES"
        worse = (
            "clearly worse" if checks["uniform_non_adaptive_clearly_worse"]
            else "NOT clearly worse"
        )
        lines.append(
            f"- {controller}, {z}, uniform: adaptive / oracle = "
            f"{fmt(f['adaptive_over_oracle'], 2)} "
            f"({meets} <= {ratio_bound}); "
            f"non-adaptive / oracle = {fmt(f['non_adaptive_over_oracle'], 2)} "
            f"({worse}, threshold {worse_factor})."
        )
        if mixed:
            lines.append(
                f"- {controller}, {z}, mixed signs: {n_ok} of {len(mixed)} adaptive runs within "
                f"{ratio_bound} x oracle (worst {fmt(f['mixed_adaptive_max_over_oracle'], 2)}); "
                f"non-adaptive median / oracle = "
                f"{fmt(f['mixed_non_adaptive_median_over_oracle'], 2)}."
            )
    return "\n".join(lines), verdicts


def lost(row: dict) -> bool:
    """Whether a run lost the track: diverged, or the study's own criterion (the fish's
    ``lost_circle``)."""
    return bool(row["diverged"] or row.get("lost_circle", False))


def unknown_table(rows: list[dict], controller: str) -> str:
    """The completely unknown starts: per draw, adaptive and non-adaptive against the
    oracle, and the counts the paper's claim is judged by."""
    oracle = find_run(rows, controller, "oracle")
    runs = [r for r in rows if r["controller"] == controller and r["pattern"] == "unknown"]
    if oracle is None or not runs:
        return ""
    o = oracle["rmse_position_m"]
    seeds = sorted({r["seed"] for r in runs})
    lines = ["| draw | initial parameter error (RMS, relative) | adaptive | / oracle | "
             "non-adaptive | / oracle | final parameter error, adaptive |",
             "|---|---|---|---|---|---|---|"]
    a_all, n_all, within, better = [], [], 0, 0
    for seed in seeds:
        a = find_run(rows, controller, "adaptive", seed=seed, pattern="unknown")
        n = find_run(rows, controller, "non-adaptive", seed=seed, pattern="unknown")
        if a is None or n is None:
            continue
        ar, nr = a["rmse_position_m"], n["rmse_position_m"]
        a_all.append(ar)
        n_all.append(nr)
        within += ar <= 2.0 * o
        better += ar < nr
        lines.append(
            f"| {seed} | {fmt(a['initial_param_rel_error'])} | {fmt(ar)}"
            f"{' (lost)' if lost(a) else ''} | {fmt(ratio(ar, o), 2)} | {fmt(nr)}"
            f"{' (lost)' if lost(n) else ''} | {fmt(ratio(nr, o), 2)} | "
            f"{fmt(a['final_param_rel_error'])} |"
        )
    factor = runs[0]["zeta"]
    head = (
        f"Each parameter drawn log-uniformly within a factor of {factor:g} of the truth "
        f"(sign kept), {len(a_all)} draw{'s' if len(a_all) != 1 else ''}; the oracle's "
        f"RMSE is {fmt(o)} m. Adaptive within "
        f"2 x the oracle in {within} of {len(a_all)}, better than non-adaptive in {better} of "
        f"{len(a_all)}; median RMSE adaptive {fmt(float(np.median(a_all)))} m, non-adaptive "
        f"{fmt(float(np.median(n_all)))} m."
    )
    return head + "\n\n" + "\n".join(lines)


def estimation_table(rows: list[dict], controller: str) -> str:
    """The adaptive runs' estimates over time: the RMS relative parameter error at the
    start, at the checkpoints and at the end, and each group's median excitation ratio,
    for the uniform errors and, in medians, the mixed and unknown starts."""
    mine = [r for r in rows if r["controller"] == controller and r["variant"] == "adaptive"]
    if not mine:
        return ""
    at = [k for k in mine[0] if k.startswith("param_rel_error_at_")]
    groups = sorted(k for k in mine[0] if k.startswith("excitation_ratio_group"))
    head = (["runs", "start"] + [k[len("param_rel_error_at_"):] for k in at] + ["end"]
            + [f"excitation, group {k[len('excitation_ratio_group'):]}" for k in groups])
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---|" * (len(head) - 1)]

    def line(label, runs):
        def med(key):
            values = [r[key] for r in runs if r.get(key) is not None]
            return fmt(float(np.median(values))) if values else "n/a"

        cells = [med("initial_param_rel_error")] + [med(k) for k in at]
        cells += [med("final_param_rel_error")] + [med(k) for k in groups]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    for r in mine:
        if r["pattern"] == "uniform":
            line(f"uniform {zeta_label(r['zeta'])}", [r])
    for kind in ("mixed", "unknown"):
        runs = [r for r in mine if r["pattern"] == kind]
        if runs:
            line(f"{kind}, median of {len(runs)}", runs)
    return (
        "RMS relative parameter error of the adaptive runs over time, and the median over "
        "each run of each estimator group's excitation (the fraction of the prior variance "
        "that the last window's data remove from the group's least informed direction: "
        "near 0, some combination of its parameters is not being learnt):\n\n"
        + "\n".join(lines)
    )


def start_label(row: dict) -> str:
    """Where a run started from, in words: ``mixed +50%, seed 3``, ``unknown, seed 0``."""
    if row["pattern"] == "unknown":
        return f"unknown (factor {row['zeta']:g}), seed {row['seed']}"
    seed = "" if row["seed"] is None else f", seed {row['seed']}"
    return f"{row['pattern']} {zeta_label(row['zeta'])}{seed}"


def lost_table(rows: list[dict], controller: str) -> str:
    """How many runs of each variant and kind of error lose the track
    ([`lost`][asap.studies.report.lost]), and the runs where adaptive ends worse than its
    non-adaptive twin (same start)."""
    mine = [r for r in rows if r["controller"] == controller]
    kinds = [k for k in ("uniform", "mixed", "unknown") if any(r["pattern"] == k for r in mine)]
    lines = ["| variant | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
    for variant in ("adaptive", "non-adaptive"):
        cells = []
        for kind in kinds:
            runs = [r for r in mine if r["variant"] == variant and r["pattern"] == kind]
            cells.append(f"{sum(lost(r) for r in runs)} of {len(runs)}")
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    oracle = find_run(rows, controller, "oracle")
    if oracle is not None:
        lines.append(f"| oracle | {'lost' if lost(oracle) else 'tracks'} |"
                     + " |" * (len(kinds) - 1))
    worse = []
    for a in mine:
        if a["variant"] != "adaptive":
            continue
        n = next((r for r in mine if r["variant"] == "non-adaptive"
                  and r["pattern"] == a["pattern"] and r["seed"] == a["seed"]
                  and math.isclose(r["zeta"], a["zeta"])), None)
        if n is not None and a["rmse_position_m"] > n["rmse_position_m"]:
            worse.append((a, n))
    text = "\n".join(lines)
    if worse:
        text += (
            f"\n\nAdaptive worse than non-adaptive from the same start in {len(worse)} runs "
            "(the final parameter error is the RMS relative error over all parameters; an "
            "estimate that ends further from the truth than it started is the usual reason):"
            "\n\n| start | adaptive | non-adaptive | parameter error, start -> end |\n"
            "|---|---|---|---|\n"
            + "\n".join(
                f"| {start_label(a)} | {fmt(a['rmse_position_m'])} | "
                f"{fmt(n['rmse_position_m'])} | {fmt(a['initial_param_rel_error'])} -> "
                f"{fmt(a['final_param_rel_error'])} |"
                for a, n in worse
            )
        )
    return text


def write_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """The runs as a CSV table (columns: the union of the keys, in first-seen order)."""
    columns: list[str] = []
    for r in rows:
        for k in r:
            if k not in columns:
                columns.append(k)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    return write_text(path, buffer.getvalue())




def summary_markdown(
    spec: StudySpec,
    config: StudyConfig,
    rows: list[dict],
    sections: list[str],
    discussion: str,
    timing: dict[str, Any],
    command: str | None,
) -> str:
    """The study's ``summary.md``: timing, results, the comparison with the paper and
    the choices made."""
    start_load = timing["machine_at_start"]["load_average_1_5_15"]
    end_load = timing["machine_at_end"]["load_average_1_5_15"]
    batches = "\n".join(
        f"- {b['controller']}: {b['runs']} runs x {b['cycles_per_run']} cycles in one batch "
        f"({b['workers']} threads): {b['wall_s']:.1f} s ({b['compile_s']:.1f} s tracing and "
        f"compiling, {b['simulate_s']:.1f} s simulating, {b['cycle_ms_amortised']:.3f} ms per "
        "cycle amortised over the batch)"
        for b in timing["batches"]
    )
    n_div = sum(1 for r in rows if r["diverged"])
    settle = f"{config.cases.settle_time:g} s"
    rate = (
        "instant actuators (no rate limits)" if config.plant.rate_limits is None else
        "rate-limited actuators: " + ", ".join(
            f"{n} <= {r:g}/s" for n, r in zip(spec.plant.input_names, config.plant.rate_limits,
                                              strict=True)
        )
    )
    rmse_note = (
        f"RMSE after {settle} and after 100 s" if config.cases.settle_time != 100.0
        else "RMSE after 100 s"
    ) + ", and the other metrics, are in metrics.csv."
    parts = [
        f"# {spec.name.capitalize()} study{' (quick)' if config.runner.quick else ''}",
        "",
        f"Command: `{command}`" if command else "",
        "",
        f"Wall time **{timing['wall_s']:.1f} s** on {timing['machine_at_start']['cpus']} CPUs "
        f"(load average {start_load[0]} at the start, {end_load[0]} at the end; 1-min).",
        "",
        batches,
        "",
        f"{len(rows)} runs of {config.cases.duration:g} s, ts = {config.controller.ts:g} s, T = "
        f"{config.controller.horizon:g} s; {rate}. Diverged runs: {n_div}. {rmse_note}",
        "",
        "## Results",
        "",
        *sections,
        "",
    ]
    if discussion:
        parts += ["## Against the paper", "", discussion, ""]
    if spec.choices:
        parts += ["## Choices (where the paper is silent)", "", spec.choices, ""]
    return "\n".join(p for p in parts if p is not None) + "\n"
