"""Figures of closed-loop results (matplotlib, the non-interactive Agg backend).

[`plot_result`][asap.plotting.plot_result] is what
[`asap.SimulationResult.plot`][asap.simulation.result.SimulationResult.plot] draws: every state
against its reference and every control over time. [`save_figure`][asap.plotting.save_figure] writes
a figure as PNG and SVG atomically (a figure file is complete or absent), which the studies use.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from asap._io import write_atomic

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from asap.simulation.result import SimulationResult


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed, safe in threads)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(
    fig: Figure, path: str | os.PathLike, formats: Sequence[str] = ("png", "svg"), dpi: int = 120
) -> list[Path]:
    """Save ``fig`` as ``path`` with each suffix in ``formats``, atomically.

    ``path`` may end in an image suffix (``.png``, ``.svg``, ``.pdf``), which is replaced
    by each format's; any other name has the suffix appended, so that a name with dots
    of its own (``R0.05``) is kept whole. Returns the files.
    """
    base = Path(path)
    if base.suffix.lstrip(".").lower() in ("png", "svg", "pdf"):
        base = base.with_suffix("")
    written = []
    for fmt in formats:
        target = base.with_name(f"{base.name}.{fmt}")
        written.append(
            write_atomic(target, lambda p, fmt=fmt: fig.savefig(p, format=fmt, dpi=dpi))
        )
    return written


def plot_result(result: SimulationResult, path: str | os.PathLike | None = None) -> Figure:
    """States against the reference and controls over time, one panel each.

    Parameters
    ----------
    result:
        A [`SimulationResult`][asap.simulation.result.SimulationResult].
    path:
        If given, the figure is also saved there as PNG (atomically).

    Returns
    -------
    matplotlib.figure.Figure
        The figure (close it with ``matplotlib.pyplot.close(fig)`` when done).
    """
    plt = pyplot()
    n, m = len(result.state_names), len(result.input_names)
    fig, axes = plt.subplots(n + m, 1, figsize=(8, 1.6 * (n + m) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    t = result.time
    for i, name in enumerate(result.state_names):
        ax = axes[i]
        ax.plot(t, result.state[:, i], lw=1.2, label="state")
        ref = result.reference[:, i]
        if np.any(np.isfinite(ref)):
            ax.plot(t, ref, "k--", lw=0.9, label="reference")
        ax.set_ylabel(name)
    if result.control.shape[0]:
        commanded = result.info.get("commanded_control")
        for j, name in enumerate(result.input_names):
            ax = axes[n + j]
            if commanded is not None:
                ax.step(t[:-1], commanded[:, j], where="post", lw=0.6, color="0.6",
                        label="commanded")
            ax.step(t[:-1], result.control[:, j], where="post", lw=1.0, color="C1",
                    label="applied")
            ax.set_ylabel(name)
        if commanded is not None:
            axes[n].legend(loc="upper right", fontsize="small")
    axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    title = result.meta.get("plant", "")
    if result.diverged:
        title += f" (diverged at {result.meta.get('diverged_at')} s)"
    fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path, formats=("png",))
    return fig
