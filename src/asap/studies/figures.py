"""The figures of a parameter-error study (the paper's Figs. 3-6 and more)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from asap.plotting import pyplot, save_figure
from asap.simulation import SimulationResult
from asap.studies.cases import zeta_label
from asap.studies.metrics import position_error
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec


def find_record(records: dict[tuple, SimulationResult], controller: str, variant: str,
                zeta: float, seed: int | None = None) -> SimulationResult | None:
    """The saved run of ``controller``, ``variant`` and ``zeta`` (uniform, or the mixed
    pattern ``seed``), if it was kept."""
    return records.get((controller, variant, round(zeta, 6), seed))


def focus(spec: StudySpec, config: StudyConfig) -> list[float]:
    """The zetas of ``config`` whose magnitude is one of ``spec.focus_zetas``."""
    return [
        z for z in config.cases.zetas if any(math.isclose(abs(z), f) for f in spec.focus_zetas)
    ]


def figure_paths(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path,
                 seed: int | None = None):
    """Fig. 3 (Fig. 5 for the fish): paths against the reference, adaptive and
    non-adaptive, one panel per zeta.

    ``seed=None``: the uniform errors (the paper's figure); otherwise that mixed-sign
    pattern. The axes show the reference's range (a run that loses the track leaves
    the frame, which its legend entry says).
    """
    plt = pyplot()
    zetas = list(config.cases.zetas)
    cols = min(2, len(zetas))
    rows_ = -(-len(zetas) // cols)
    size = (5.0, 5.0) if spec.equal_axes else (6.5, 3.4)
    fig, axes = plt.subplots(rows_, cols, figsize=(size[0] * cols, size[1] * rows_),
                             squeeze=False)
    oracle = records.get((controller, "oracle", 0.0, None))
    i0, i1 = spec.position
    for ax, zeta in zip(axes.flat, zetas, strict=False):
        ref = oracle.reference if oracle is not None else None
        if ref is not None:
            ax.plot(ref[:, i0], ref[:, i1], "k--", lw=1.0, label="reference")
            span0, span1 = np.ptp(ref[:, i0]), np.ptp(ref[:, i1])
            margin0, margin1 = (0.15, 0.15) if spec.equal_axes else (0.05, 0.15)
            lim0 = (ref[:, i0].min() - margin0 * span0, ref[:, i0].max() + margin0 * span0)
            lim1 = (ref[:, i1].min() - margin1 * span1, ref[:, i1].max() + margin1 * span1)
        if oracle is not None:
            ax.plot(oracle.state[:, i0], oracle.state[:, i1], color="0.55", lw=0.9,
                    label="oracle")
        for variant, color in (("non-adaptive", "C3"), ("adaptive", "C0")):
            r = find_record(records, controller, variant, zeta, seed)
            if r is None:
                continue
            short = "adap" if variant == "adaptive" else "n-adap"
            label = f"{short} {zeta_label(zeta)}"
            if ref is not None:
                inside = (
                    (r.state[:, i0] >= lim0[0]) & (r.state[:, i0] <= lim0[1])
                    & (r.state[:, i1] >= lim1[0]) & (r.state[:, i1] <= lim1[1])
                )
                if not np.all(inside):
                    label += " (leaves the frame)"
            ax.plot(r.state[:, i0], r.state[:, i1], color=color, lw=1.1, label=label)
        if ref is not None:
            ax.set_xlim(*lim0)
            ax.set_ylim(*lim1)
        if spec.equal_axes:
            ax.set_aspect("equal")
        ax.set_xlabel(spec.position_labels[0])
        ax.set_ylabel(spec.position_labels[1])
        if spec.invert_vertical:
            ax.invert_yaxis()
        if seed is None:
            title = f"theta(0) = (1 {zeta_label(zeta)[0]} {abs(zeta) * 100:.0f} %) theta*"
        else:
            title = f"each parameter off by {abs(zeta) * 100:.0f} %, signs of pattern {seed}"
            if zeta < 0:
                title += " (mirrored)"
        ax.set_title(f"{controller}, {title}", fontsize="medium")
        ax.legend(fontsize="small", loc="best")
    for ax in list(axes.flat)[len(zetas):]:
        ax.set_visible(False)
    fig.tight_layout()
    number = spec.figure_numbers[0]
    name = f"fig{number}_paths_{controller}"
    if seed is not None:
        name = f"fig{number}_paths_mixed_seed{seed}_{controller}"
    save_figure(fig, out / name)
    plt.close(fig)


def figure_parameters(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path):
    """Fig. 4 (Fig. 6 for the fish): parameter errors ``theta* - theta(t)`` of the adaptive
    runs at ``+-spec.focus_zetas``."""
    plt = pyplot()
    zetas = focus(spec, config) or list(config.cases.zetas)[:2]
    groups = spec.param_groups
    fig, axes = plt.subplots(len(groups), len(zetas), figsize=(6.0 * len(zetas),
                             2.6 * len(groups)), squeeze=False, sharex=True)
    theta_star = spec.theta_star
    names = spec.plant.param_names
    for c, zeta in enumerate(zetas):
        r = find_record(records, controller, "adaptive", zeta)
        if r is None:
            continue
        theta = np.asarray(r.info["theta"])
        t = r.time[:-1]
        for g, (title, idx) in enumerate(groups):
            ax = axes[g, c]
            for j in idx:
                ax.plot(t, theta_star[j] - theta[:, j], lw=1.0, label=names[j])
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_ylabel(f"{title}: theta* - theta")
            if g == 0:
                ax.set_title(f"adaptive {controller}, theta(0) = (1 {zeta_label(zeta)[0]} "
                             f"{abs(zeta) * 100:.0f} %) theta*")
            ax.legend(fontsize="x-small", ncol=3, loc="best")
        axes[-1, c].set_xlabel("time (s)")
    fig.tight_layout()
    save_figure(fig, out / f"fig{spec.figure_numbers[1]}_parameter_errors_{controller}")
    plt.close(fig)


def figure_controls(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path):
    """Inputs over time: oracle, and adaptive and non-adaptive at ``+-spec.focus_zetas``
    (uniform). Grey: the command before the input map or the rate limits, if any."""
    plt = pyplot()
    zetas = focus(spec, config) or list(config.cases.zetas)[:1]
    picks = [("oracle", records.get((controller, "oracle", 0.0, None)))]
    for zeta in zetas:
        for variant in ("adaptive", "non-adaptive"):
            picks.append((f"{variant} {zeta_label(zeta)}",
                          find_record(records, controller, variant, zeta)))
    picks = [(label, r) for label, r in picks if r is not None]
    names = spec.plant.input_names
    fig, axes = plt.subplots(len(picks), len(names), figsize=(6.0 * len(names),
                             1.7 * len(picks) + 0.6), squeeze=False, sharex=True)
    for i, (label, r) in enumerate(picks):
        commanded = r.info.get("commanded_control", r.info.get("requested_control"))
        if commanded is not None and np.array_equal(commanded, r.control):
            commanded = None  # nothing between the command and the plant
        for j, name in enumerate(names):
            ax = axes[i, j]
            if commanded is not None:
                ax.step(r.time[:-1], commanded[:, j], where="post", color="0.7", lw=0.5)
            ax.step(r.time[:-1], r.control[:, j], where="post", lw=0.7)
            ax.set_ylim(spec.plant.lower[j] * 1.1, spec.plant.upper[j] * 1.1)
            ax.set_ylabel(name)
            ax.set_title(label, fontsize="small", loc="left")
    for j in range(len(names)):
        axes[-1, j].set_xlabel("time (s)")
    fig.tight_layout()
    save_figure(fig, out / f"controls_{controller}")
    plt.close(fig)


def figure_errors(spec: StudySpec, config: StudyConfig, records, controller: str, out: Path):
    """Position error over time for every uniform case and the oracle."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 3.6), sharey=True)
    oracle = records.get((controller, "oracle", 0.0, None))
    for ax, variant in zip(axes, ("adaptive", "non-adaptive"), strict=True):
        if oracle is not None:
            ax.plot(oracle.time, position_error(oracle, spec.position), color="k", lw=0.9,
                    label="oracle")
        for k, zeta in enumerate(config.cases.zetas):
            r = find_record(records, controller, variant, zeta)
            if r is not None:
                ax.plot(r.time, position_error(r, spec.position), lw=0.8, color=f"C{k}",
                        label=zeta_label(zeta))
        ax.set_yscale("log")
        ax.set_title(f"{variant} {controller}: position error", loc="left")
        ax.set_xlabel("time (s)")
        ax.legend(fontsize="small")
    axes[0].set_ylabel("|position - reference| (m)")
    fig.tight_layout()
    save_figure(fig, out / f"position_errors_{controller}")
    plt.close(fig)
