"""One structure fitted to a batch of runs: start, output-error fit, held-out folds.

The start is the better, by simulation error, of the stage-1 least squares
([`batch_least_squares`][asap.identification.regression.batch_least_squares]) and the structure's
fallback; the output-error fit
([`levenberg_marquardt`][asap.identification.output_error.levenberg_marquardt])
runs from there. Held-out figures come from leave-one-folder-out refits, each
warm-started from the full fit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from asap.identification.output_error import (
    OutputErrorProblem,
    levenberg_marquardt,
    to_unbounded,
)
from asap.identification.regression import batch_least_squares
from asap.identification.scoring import SetScores, format_figures, score
from asap.identification.structures import Structure
from asap.models.robotic_fish import LUMPED_NAMES, OMEGA_A_DATA


@dataclass
class StructureFit:
    """One structure's full fit, optional held-out folds and scores.

    Attributes
    ----------
    structure:
        The fitted structure.
    q, raw:
        The fitted free values and the raw model vector ``p`` they give.
    x0:
        The runs' initial states of the fit, ``(R, 3)``.
    start:
        Which start the fit ran from: ``"batch_ls"`` or ``"fallback"``.
    cost, steps:
        The fit's final cost and Levenberg-Marquardt steps.
    fit, sim:
        Scores and simulation of the fit runs.
    fit_x0_lowpass:
        With estimated initial states, the fit runs' scores from the low-passed ones.
    heldout, heldout_sim:
        Scores and simulation of each run predicted by the refit without its folder.
    heldout_x0_lowpass:
        With estimated initial states, the held-out scores from the low-passed ones.
    fold_q:
        Each folder's refit free values, by folder name.
    """

    structure: Structure
    q: np.ndarray
    raw: np.ndarray
    x0: np.ndarray
    start: str
    cost: float
    steps: int
    fit: SetScores
    sim: np.ndarray
    fit_x0_lowpass: SetScores | None = None
    heldout: SetScores | None = None
    heldout_sim: np.ndarray | None = None
    heldout_x0_lowpass: SetScores | None = None
    fold_q: dict[str, list[float]] = field(default_factory=dict)

    @property
    def theta(self) -> np.ndarray:
        """The eleven lumps (36)-(38)."""
        return self.raw[:11]

    @property
    def d_yaw(self) -> float:
        """The linear yaw damping (0 unless the structure fits it)."""
        return float(self.raw[11])

    @property
    def bias_offset(self) -> float:
        """The tail bias offset (rad; 0 unless the structure fits it)."""
        return float(self.raw[12])

    def params(self) -> dict[str, float]:
        """The eleven lumps by name."""
        return dict(zip(LUMPED_NAMES, (float(v) for v in self.theta), strict=True))

    def free(self) -> dict[str, float]:
        """The free values by name."""
        return dict(zip(self.structure.free_names, (float(v) for v in self.q), strict=True))


def _ignore(_message: str) -> None:
    pass


def fit_structure(
    problem: OutputErrorProblem,
    structure: Structure,
    *,
    omega_a: float = OMEGA_A_DATA,
    pole: float = 1.0,
    max_iter: int = 100,
    folds: bool = True,
    fold_iter: int = 8,
    fit_initial_states: Sequence[bool] = (False, False, False),
    x0_window: float = 1.0,
    log: Callable[[str], None] | None = None,
) -> StructureFit:
    """Batch-LS start, output-error fit, and (optionally) leave-one-folder-out refits.

    Every run starts from the low-passed measurement at ``t0``. The channels of
    ``(v1, v2, omega)`` flagged in ``fit_initial_states`` are instead estimated with the
    parameters (nuisance parameters) in fits, and on the run's first ``x0_window``
    seconds, the parameters held, in predictions (held-out folds); every set is then
    also scored from the low-passed start (``*_x0_lowpass``).

    Parameters
    ----------
    problem:
        The compiled output-error problem of the runs.
    structure:
        The structure to fit.
    omega_a:
        Flapping frequency (rad/s), for the batch least squares.
    pole:
        Pole of the batch least squares' regressor filters (rad/s).
    max_iter:
        Step budget of the full fit.
    folds:
        Also refit without each folder in turn and predict it.
    fold_iter:
        Step budget of each refit (warm-started from the full fit).
    fit_initial_states:
        Which of ``(v1, v2, omega)`` to estimate per run.
    x0_window:
        Seconds at each run's start on which predictions estimate the initial states.
    log:
        Receives one line per stage (default: nothing).

    Returns
    -------
    StructureFit
    """
    log = _ignore if log is None else log
    batch = problem.batch
    ones = np.ones(len(batch.runs))
    to_p, _ = problem.maps(structure)
    x0_lp = jnp.asarray(batch.x0)
    channels = np.asarray(fit_initial_states, dtype=bool)
    estimated = bool(channels.any())
    window = problem.window(x0_window)

    def predict(p):
        """Simulations of every run from the predictions' initial states (and low-passed)."""
        x0 = x0_lp
        if estimated:
            x0 = problem.estimate_x0(p, x0_lp, window, jnp.asarray(channels, jnp.float64))
        sim = np.asarray(problem.simulate(p, x0))
        return sim, (np.asarray(problem.simulate(p, x0_lp)) if estimated else sim)

    def cost_of(q):
        u = to_unbounded(q, structure.lower, structure.upper)
        return float(problem.cost(to_p(jnp.asarray(u)), x0_lp, jnp.asarray(ones)))

    # the batch LS start is kept when its simulation error beats the fallback start
    candidates = {"batch_ls": batch_least_squares(batch, structure, omega_a, pole)}
    candidates["fallback"] = np.clip(structure.start, structure.lower, structure.upper)
    costs = {k: cost_of(v) for k, v in candidates.items()}
    start = min(costs, key=costs.get)
    log(f"{structure.name}: start from {start} (costs {format_figures(costs)})")
    u0 = to_unbounded(candidates[start], structure.lower, structure.upper)
    # a tight tolerance, so that either start reaches the same optimum
    result = levenberg_marquardt(
        problem, structure, u0, batch.x0, ones, max_iter=max_iter, tol=1e-12, fit_x0=channels
    )
    raw = to_p(jnp.asarray(result.u))
    sim = np.asarray(problem.simulate(raw, jnp.asarray(result.x0)))
    fit = StructureFit(
        structure=structure,
        q=result.q,
        raw=np.asarray(raw),
        x0=result.x0,
        start=start,
        cost=result.cost,
        steps=result.steps,
        fit=score(batch, sim),
        sim=sim,
        fit_x0_lowpass=score(batch, predict(raw)[1]) if estimated else None,
    )
    log(f"{structure.name}: fit {format_figures(fit.fit.pooled)} ({result.steps} steps)")
    if not folds:
        return fit
    heldout_sim = np.zeros_like(sim)
    heldout_lp = np.zeros_like(sim)
    folder_of = np.array([r.folder for r in batch.runs])
    for k, folder in enumerate(batch.folders):
        out = folder_of == folder
        # warm start at the full fit, a few steps: removing one folder moves it little
        res = levenberg_marquardt(
            problem, structure, result.u, result.x0, (~out).astype(float), max_iter=fold_iter,
            tol=1e-8, fit_x0=channels,
        )  # fmt: skip
        pred, pred_lp = predict(to_p(jnp.asarray(res.u)))
        heldout_sim[out] = pred[out]
        heldout_lp[out] = pred_lp[out]
        fit.fold_q[folder] = [float(v) for v in res.q]
        if (k + 1) % 9 == 0:
            log(f"{structure.name}: {k + 1}/{len(batch.folders)} folds")
    fit.heldout = score(batch, heldout_sim)
    fit.heldout_sim = heldout_sim
    log(f"{structure.name}: held-out {format_figures(fit.heldout.pooled)}")
    if estimated:
        fit.heldout_x0_lowpass = score(batch, heldout_lp)
        log(f"{structure.name}: held-out, x0 low-passed "
            f"{format_figures(fit.heldout_x0_lowpass.pooled)}")  # fmt: skip
    return fit
