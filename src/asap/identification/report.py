"""What the identification reports: figures of simulated against measured runs, per-run rows.

``fit_runs.png`` (and ``validation_runs.png``) show measured, low-passed and simulated
``(v1, v2, omega)`` of up to nine runs spread over amplitude and bias;
``steady_state.png`` the mean of each run's last second against the bias, what the
averaged model must get right.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from asap.identification.fish_data import RunBatch
from asap.identification.scoring import SetScores
from asap.identification.structure_fit import StructureFit
from asap.plotting import pyplot, save_figure

_UNITS = ("v1 [m/s]", "v2 [m/s]", "omega [rad/s]")
# small, PNG only: these figures are for a look at the fit, not for print
_DPI = 72


def representative_runs(batch: RunBatch, count: int = 9) -> list[int]:
    """Indices of runs spread over amplitude and bias.

    For each amplitude, the first run of the folders of the lowest, the smallest
    absolute and the highest bias; at most ``count`` in all.
    """
    chosen: list[int] = []
    amps = sorted({r.amplitude_deg for r in batch.runs})
    for amp in amps:
        idx = [i for i, r in enumerate(batch.runs) if r.amplitude_deg == amp]
        biases = sorted({batch.runs[i].bias_deg for i in idx})
        for b in dict.fromkeys([biases[0], min(biases, key=abs), biases[-1]]):
            chosen.append(next(i for i in idx if batch.runs[i].bias_deg == b))
    return chosen[:count] if len(chosen) > count else chosen


def plot_runs(path: Path, batch: RunBatch, sims: dict[str, np.ndarray], title: str) -> None:
    """Measured, low-passed and simulated velocities over time, one row per run.

    Parameters
    ----------
    path:
        The PNG file to write.
    batch:
        The runs (all of them up to nine, else
        [`representative_runs`][asap.identification.report.representative_runs]).
    sims:
        Simulations by label (``"simulated"``, ``"held-out"``), ``(R, N, 3)`` each.
    title:
        The figure's title.
    """
    plt = pyplot()
    rows = representative_runs(batch) if len(batch.runs) > 9 else list(range(len(batch.runs)))
    fig, axes = plt.subplots(len(rows), 3, figsize=(11, 1.7 * len(rows) + 0.6), squeeze=False)
    styles = {"simulated": "C3", "held-out": "C0"}
    for k, i in enumerate(rows):
        n = int(batch.mask[i].sum())
        t = batch.runs[i].t
        for j in range(3):
            ax = axes[k, j]
            ax.plot(t, batch.measured[i, :n, j], color="0.75", lw=0.8, label="measured")
            ax.plot(t, batch.lowpassed[i, :n, j], color="k", lw=1.0, label="low-passed")
            for label, sim in sims.items():
                ax.plot(t, sim[i, :n, j], color=styles.get(label, "C2"), lw=1.2, label=label)
            ax.tick_params(labelsize=7)
            if k == 0:
                ax.set_title(_UNITS[j], fontsize=9)
        axes[k, 0].set_ylabel(batch.runs[i].name.replace("/", "\n"), fontsize=7)
    axes[0, 2].legend(fontsize=6, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]", fontsize=8)
    fig.suptitle(title, fontsize=10)
    # fixed margins: tight_layout redraws the figure, seconds on a loaded machine
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.05, top=0.95, wspace=0.25, hspace=0.35)
    save_figure(fig, path, formats=("png",), dpi=_DPI)
    plt.close(fig)


def plot_steady(path: Path, batch: RunBatch, sims: dict[str, np.ndarray]) -> None:
    """Last-second means of every run against bias, measured (low-passed) and simulated.

    Parameters
    ----------
    path:
        The PNG file to write.
    batch:
        The runs.
    sims:
        Simulations by label, ``(R, N, 3)`` each.
    """
    plt = pyplot()
    fs = 1.0 / batch.dt
    tail = max(1, int(round(fs)))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    amps = sorted({r.amplitude_deg for r in batch.runs})
    markers = {"simulated": "x", "held-out": "+"}
    for j, name in enumerate(_UNITS):
        ax = axes[j]
        for c, amp in enumerate(amps):
            idx = [i for i, r in enumerate(batch.runs) if r.amplitude_deg == amp]
            bias = [batch.runs[i].bias_deg for i in idx]

            def last(arr, i, j=j):
                n = int(batch.mask[i].sum())
                return arr[i, max(0, n - tail) : n, j].mean()

            ax.plot(
                bias,
                [last(batch.lowpassed, i) for i in idx],
                "o",
                color=f"C{c}",
                ms=4,
                label=f"A = {amp:g} deg measured",
            )
            for label, sim in sims.items():
                ax.plot(
                    bias,
                    [last(sim, i) for i in idx],
                    markers.get(label, "."),
                    color=f"C{c}",
                    ms=6,
                    label=f"A = {amp:g} deg {label}",
                )
        ax.set_xlabel("bias [deg]")
        ax.set_title(f"{name}, mean of the last second", fontsize=9)
    axes[0].legend(fontsize=6, loc="upper left")
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.15, top=0.9, wspace=0.25)
    save_figure(fig, path, formats=("png",), dpi=_DPI)
    plt.close(fig)


def plot_identification(
    out_dir: Path,
    batch: RunBatch,
    fit: StructureFit,
    val_batch: RunBatch | None = None,
    val_sim: np.ndarray | None = None,
) -> list[str]:
    """PNG figures of simulated against measured runs.

    Parameters
    ----------
    out_dir:
        Where the files go.
    batch:
        The fit runs.
    fit:
        The structure's fit (and held-out predictions, where folds ran).
    val_batch, val_sim:
        Validation runs and their simulation, for ``validation_runs.png``.

    Returns
    -------
    list of str
        The file names written.
    """
    sims = {"simulated": fit.sim}
    if fit.heldout_sim is not None:
        sims["held-out"] = fit.heldout_sim
    name = fit.structure.name
    files = ["fit_runs.png", "steady_state.png"]
    plot_runs(out_dir / files[0], batch, sims, f"fish identification ({name}): fit runs")
    plot_steady(out_dir / files[1], batch, sims)
    if val_batch is not None and val_sim is not None:
        files.append("validation_runs.png")
        plot_runs(
            out_dir / files[-1],
            val_batch,
            {"simulated": val_sim},
            f"fish identification ({name}): validation runs",
        )
    return files


def run_rows(batch: RunBatch, scores: SetScores, extra: SetScores | None = None) -> list[dict]:
    """One row per run: its name, folder, inputs, sample count and NRMSE figures.

    Parameters
    ----------
    batch:
        The runs.
    scores:
        Their scores ([`score`][asap.identification.scoring.score] of all runs).
    extra:
        Held-out scores of the same runs, added as ``heldout_<key>``.

    Returns
    -------
    list of dict
    """
    rows = []
    for i, run in enumerate(batch.runs):
        row = {
            "run": run.name,
            "folder": run.folder,
            "amplitude_deg": run.amplitude_deg,
            "bias_deg": run.bias_deg,
            "n_samples": int(batch.mask[i].sum()),
            **scores.per_run[i],
        }
        if extra is not None:
            row.update({f"heldout_{k}": v for k, v in extra.per_run[i].items()})
        rows.append(row)
    return rows
