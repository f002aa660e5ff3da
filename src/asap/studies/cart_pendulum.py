"""The cart-pendulum swing-up of the SAC literature, both orders: ``asap reproduce cart-pendulum``.

Settings of the SAC literature (Ansari & Murphey 2016): T = 1.2 s, ts = 1/60 s, |u| <= 10 m/s^2,
Q = diag(200, 0, 100, 50), P = 0, R = 0.3, from hanging at rest, 10 s. Reported per
order: the tracking cost ``1/2 int (x - x_d)^T Q (x - x_d) dt`` over the run and the
time from which the pendulum stays within 0.1 rad of upright.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from asap._io import ensure_output_dir, write_json, write_text
from asap.controller import SAC
from asap.cost import QuadraticTrackingCost, wrap_angle
from asap.models import cart_pendulum
from asap.plotting import pyplot, save_figure
from asap.provenance import machine_info
from asap.simulation import SimulationResult, simulate

HORIZON = 1.2
TS = 1.0 / 60.0
Q = np.diag([200.0, 0.0, 100.0, 50.0])
R = 0.3
DURATION = 10.0
UPRIGHT_TOLERANCE = 0.1  # rad
START = np.array([np.pi, 0.0, 0.0, 0.0])
# saclib, the SAC authors' first-order C++ library, run on exactly these settings on a
# 2-core machine like this project's (its own plant integrated with dopri5 at 1e-10)
SACLIB = {"tracking_cost": 3.81e3, "upright_from_s": 7.85}


def swing_up_cost() -> QuadraticTrackingCost:
    return QuadraticTrackingCost(Q, np.zeros((4, 4)), np.zeros(4), angle_states=(0,))


def upright_from(result: SimulationResult, tolerance: float = UPRIGHT_TOLERANCE) -> float | None:
    """The first time from which the angle stays within ``tolerance`` of upright."""
    angle = np.abs(np.asarray(wrap_angle(result.state[:, 0])))
    down = np.nonzero(angle >= tolerance)[0]
    if down.size == 0:
        return float(result.time[0])
    if down[-1] == angle.size - 1:
        return None
    return float(result.time[down[-1] + 1])


def swing_up_metrics(result: SimulationResult, order: int) -> dict:
    """Tracking cost, time upright for good, and whether the last 2 s are upright."""
    angle = np.abs(np.asarray(wrap_angle(result.state[:, 0])))
    last = result.time >= result.time[-1] - 2.0
    return {
        "order": order,
        "tracking_cost": result.total_cost,
        "upright_from_s": upright_from(result),
        "upright_last_2s": bool(np.all(angle[last] < UPRIGHT_TOLERANCE)),
        "max_cart_position_m": float(np.max(np.abs(result.state[:, 2]))),
        "actions_accepted_fraction": float(np.mean(result.info["accepted"])),
        "cycle_ms_median": float(np.median(result.cycle_time) * 1e3),
        "diverged": result.diverged,
    }


def run_swing_up(order: int, engine: str = "loop", progress: bool = False) -> SimulationResult:
    """One closed-loop swing-up with the benchmark's settings."""
    system = cart_pendulum()
    controller = SAC(system, swing_up_cost(), HORIZON, TS, order=order, R=R)
    return simulate(
        system, controller, START, DURATION, engine=engine, progress=progress,
        meta={"study": "cart_pendulum", "order": order},
    )


def run_cart_pendulum_study(
    out_dir: str | Path, *, orders=(1, 2), progress: bool = True, engine: str = "loop"
) -> dict:
    """Swing up with each order; write metrics, runs and a figure into ``out_dir``."""
    out = ensure_output_dir(out_dir, "the output folder")
    machine = machine_info()
    start = time.perf_counter()
    runs, results = [], {}
    for order in orders:
        result = run_swing_up(order, engine=engine, progress=progress)
        results[order] = result
        runs.append(swing_up_metrics(result, order))
        result.save(out / f"sac{order}.npz")
        result.to_csv(out / f"sac{order}.csv")
    summary = {
        "settings": {
            "horizon_s": HORIZON, "ts_s": TS, "Q_diag": np.diag(Q).tolist(), "R": R,
            "input_bound": 10.0, "duration_s": DURATION, "start": START.tolist(),
            "upright_tolerance_rad": UPRIGHT_TOLERANCE,
        },
        "saclib_reference": SACLIB,
        "runs": runs,
        "wall_time_s": time.perf_counter() - start,
        "machine": machine,
    }
    write_json(out / "metrics.json", summary)
    write_text(out / "summary.md", markdown_summary(summary))
    plot_swing_up(results, out / "swing_up.png")
    return summary


def markdown_summary(summary: dict) -> str:
    """The study's ``summary.md``: each order against saclib."""
    lines = [
        "# Cart-pendulum swing-up",
        "",
        "| controller | tracking cost | upright from (s) | upright last 2 s | max |cart x| (m) |"
        " cycle median (ms) |",
        "|---|---|---|---|---|---|",
    ]
    for r in summary["runs"]:
        up = "never" if r["upright_from_s"] is None else f"{r['upright_from_s']:.2f}"
        lines.append(
            f"| sac{r['order']} | {r['tracking_cost']:.4g} | {up} | {r['upright_last_2s']} | "
            f"{r['max_cart_position_m']:.2f} | {r['cycle_ms_median']:.3f} |"
        )
    ref = summary["saclib_reference"]
    lines += [
        f"| saclib (C++, first order) | {ref['tracking_cost']:.4g} | {ref['upright_from_s']} |"
        " | | |",
        "",
        f"Wall time {summary['wall_time_s']:.1f} s.",
        "",
    ]
    return "\n".join(lines)


def plot_swing_up(results: dict[int, SimulationResult], path: Path) -> None:
    """The angle from upright, the cart's position and its acceleration of each run."""
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for order, result in results.items():
        angle = np.asarray(wrap_angle(result.state[:, 0]))
        axes[0].plot(result.time, angle, label=f"sac{order}")
        axes[1].plot(result.time, result.state[:, 2], label=f"sac{order}")
        axes[2].step(result.time[:-1], result.control[:, 0], where="post", label=f"sac{order}")
    axes[0].axhspan(-UPRIGHT_TOLERANCE, UPRIGHT_TOLERANCE, color="0.85")
    axes[0].set_ylabel("angle from upright (rad)")
    axes[1].set_ylabel("cart position (m)")
    axes[2].set_ylabel("cart acceleration (m/s$^2$)")
    axes[2].set_xlabel("time (s)")
    axes[0].legend()
    fig.tight_layout()
    save_figure(fig, path, formats=("png",))
    plt.close(fig)
