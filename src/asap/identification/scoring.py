"""Figures of merit of simulated runs: NRMSE, raw and against the low-passed measurement.

NRMSE = RMSE(simulated - measured) / std(measured), pooled over all samples of a set,
per channel ``(v1, v2, omega)``; the ``lp`` figures compare with the measurement
low-passed at 0.7 Hz (zero phase) instead and divide by the low-passed signal's std.
[`constant_baseline`][asap.identification.scoring.constant_baseline] is the bar a model must clear.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from asap.identification.fish_data import CHANNELS, RunBatch


def nrmse(sim: np.ndarray, ref: np.ndarray, mask: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """RMSE over the masked samples of each channel, divided by ``scale``.

    Parameters
    ----------
    sim, ref:
        Simulated and reference values, ``(..., 3)``.
    mask:
        Positive where a sample counts, shaped as ``sim`` without its last axis.
    scale:
        ``(3,)`` normalisers.

    Returns
    -------
    numpy.ndarray
        ``(3,)``; NaN where no sample counts.
    """
    keep = mask > 0
    if not keep.any():
        return np.full(3, np.nan)
    err = (sim - ref)[keep]
    return np.sqrt(np.mean(err * err, axis=0)) / scale


@dataclass
class SetScores:
    """Pooled and per-run scores of a simulated set.

    Attributes
    ----------
    pooled:
        ``nrmse_<c>`` and ``nrmse_lp_<c>`` for ``c`` in ``v1, v2, omega``, and
        ``n_runs``, ``n_samples``.
    per_run:
        The same NRMSE keys for each selected run, in the batch's order.
    """

    pooled: dict[str, float] = field(default_factory=dict)
    per_run: list[dict[str, float]] = field(default_factory=list)


def score(batch: RunBatch, sim: np.ndarray, select: np.ndarray | None = None) -> SetScores:
    """NRMSE of ``sim`` against the raw and the low-passed measurement of ``batch``.

    Normalisers are the pooled standard deviations of the raw, resp. low-passed,
    measurement over the selected runs; per-run figures use the same normalisers (so
    they are comparable across runs and pool as a sample-weighted RMS).

    Parameters
    ----------
    batch:
        The measured runs.
    sim:
        Simulated velocities, ``(R, N, 3)`` as ``batch.measured``.
    select:
        ``(R,)`` booleans: the runs to score (default all).

    Returns
    -------
    SetScores
    """
    sel = np.ones(len(batch.runs), bool) if select is None else np.asarray(select, bool)
    keep = (batch.mask > 0) & sel[:, None]
    std_raw = batch.measured[keep].std(axis=0)
    std_lp = batch.lowpassed[keep].std(axis=0)
    out = SetScores()
    raw = nrmse(sim, batch.measured, keep, std_raw)
    lp = nrmse(sim, batch.lowpassed, keep, std_lp)
    out.pooled = {f"nrmse_{c}": float(raw[j]) for j, c in enumerate(CHANNELS)}
    out.pooled.update({f"nrmse_lp_{c}": float(lp[j]) for j, c in enumerate(CHANNELS)})
    out.pooled["n_runs"] = int(sel.sum())
    out.pooled["n_samples"] = int(keep.sum())
    for i in np.nonzero(sel)[0]:
        m = batch.mask[i]
        raw_i = nrmse(sim[i], batch.measured[i], m, std_raw)
        lp_i = nrmse(sim[i], batch.lowpassed[i], m, std_lp)
        row = {f"nrmse_{c}": float(raw_i[j]) for j, c in enumerate(CHANNELS)}
        row.update({f"nrmse_lp_{c}": float(lp_i[j]) for j, c in enumerate(CHANNELS)})
        out.per_run.append(row)
    return out


def constant_baseline(batch: RunBatch) -> np.ndarray:
    """Each run's own mean measurement, held constant: the bar a model must clear.

    It knows each run's mean, which no prediction does: an oracle bar, hard to beat on
    the channels whose variation is mostly tail-beat wobble.

    Parameters
    ----------
    batch:
        The measured runs.

    Returns
    -------
    numpy.ndarray
        ``(R, N, 3)`` as ``batch.measured``.
    """
    sim = np.zeros_like(batch.measured)
    for i in range(len(batch.runs)):
        keep = batch.mask[i] > 0
        sim[i] = batch.measured[i][keep].mean(axis=0)
    return sim


def format_figures(figures: dict[str, float | int]) -> str:
    """One line of named figures, floats to 4 significant digits (for progress logs)."""
    return ", ".join(
        f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items()
    )
