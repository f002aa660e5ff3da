"""The driver: fit the structures to the runs, score them, write the report.

[`identify_fish`][asap.identification.identify.identify_fish] runs the two stages of the package on
every requested structure (`structure_fit`), predicts held-out folders and a validation
folder, scores everything against the constant-per-run bar, and writes
``identification.json``, the figures and the online RLS's ``rls.json``.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from asap._io import check_output_dir, ensure_output_dir, write_json
from asap.identification.fish_data import (
    FishDataError,
    FishRun,
    RunBatch,
    load_fish_runs,
    make_batch,
)
from asap.identification.online_rls import fish_rls_convergence, plot_rls, rls_report
from asap.identification.output_error import OutputErrorProblem
from asap.identification.report import plot_identification, run_rows
from asap.identification.scoring import SetScores, constant_baseline, format_figures, score
from asap.identification.structure_fit import StructureFit, fit_structure
from asap.identification.structures import STRUCTURES
from asap.models.robotic_fish import OMEGA_A_DATA


@dataclass(frozen=True)
class IdentifySettings:
    """How [`identify_fish`][asap.identification.identify.identify_fish] fits, scores and reports
    (its keyword arguments).

    Raises ``ValueError`` on construction when ``structures`` is empty or names a
    structure that `STRUCTURES` lacks.
    """

    structures: tuple[str, ...] = ("paper", "free", "paper+linear_yaw")
    """Which structures to fit; the first one's parameters are the result's ``params``."""

    folds: bool = True
    """Also run leave-one-folder-out refits (warm-started from the full fit, at most
    ``fold_iter`` Levenberg-Marquardt steps each) and report held-out figures."""

    omega_a: float = OMEGA_A_DATA
    """Flapping frequency of the runs (rad/s); the data's 1 Hz is ``2 pi``."""

    cutoff_hz: float = 0.7
    """Low-pass cutoff (Hz) of the initial states, the batch-LS states and the
    low-passed figures of merit."""

    filter_pole: float = 1.0
    """Pole ``a`` (rad/s) of the regressor filters ``s/(s+a)``, ``1/(s+a)`` of the batch
    least squares and of the online RLS."""

    fit_initial_states: tuple[bool, ...] = (False, False, False)
    """Which of ``(v1, v2, omega)`` to estimate, per run, as nuisance parameters of the
    fits instead of starting from the low-passed measurement at ``t0``. None by default:
    on the real runs that predicts held-out folders best, while estimated initial states
    let the fit explain each run's mean yaw rate by its initial state, with almost no
    yaw dynamics; on simulated runs with little noise they remove the bias of the
    low-passed start."""

    x0_window: float = 1.0
    """With estimated initial states, predictions (held-out and validation runs)
    estimate them on each run's first ``x0_window`` seconds, the parameters held."""

    max_iter: int = 100
    """Step budget of each full output-error fit."""

    fold_iter: int = 8
    """Step budget of each leave-one-folder-out refit."""

    plots: bool = True
    """Write PNG figures of simulated against measured runs (and the RLS figure)."""

    rls: bool = True
    """With an output folder, also run the paper's discrete RLS (15)-(17) over the fit
    runs (from half the batch fit) and write ``rls.json`` and ``rls_convergence``."""

    rls_p0: float = 1e8
    """``P(0) = rls_p0 I`` of that RLS (the paper's fish study uses ``1e8``)."""

    def __post_init__(self) -> None:
        unknown = [s for s in self.structures if s not in STRUCTURES]
        if unknown or not self.structures:
            raise ValueError(f"structures must be a non-empty subset of {list(STRUCTURES)}")

    @property
    def estimates_initial_states(self) -> bool:
        """Whether any initial-state channel is estimated."""
        return any(self.fit_initial_states)


class _Progress:
    """Progress lines on stderr, timed from the start of the identification."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.started = time.perf_counter()

    def __call__(self, message: str) -> None:
        if self.enabled:
            elapsed = time.perf_counter() - self.started
            print(f"[identify fish {elapsed:6.1f} s] {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class _Validation:
    """The validation runs predicted by every structure's fit."""

    batch: RunBatch
    sims: dict[str, np.ndarray]
    scores: dict[str, SetScores]
    scores_x0_lowpass: dict[str, SetScores]


def _fit_structures(
    problem: OutputErrorProblem, settings: IdentifySettings, log: _Progress
) -> dict[str, StructureFit]:
    return {
        name: fit_structure(
            problem,
            STRUCTURES[name],
            omega_a=settings.omega_a,
            pole=settings.filter_pole,
            max_iter=settings.max_iter,
            folds=settings.folds,
            fold_iter=settings.fold_iter,
            fit_initial_states=settings.fit_initial_states,
            x0_window=settings.x0_window,
            log=log,
        )
        for name in settings.structures
    }


def _predict_validation(
    fits: dict[str, StructureFit],
    val_batch: RunBatch,
    scale: np.ndarray,
    settings: IdentifySettings,
) -> _Validation:
    """Every fit simulated on the validation runs, from the predictions' initial states
    (estimated on the first ``x0_window`` seconds where the fits estimate them)."""
    problem = OutputErrorProblem(val_batch, settings.omega_a, scale)
    x0_lp = jnp.asarray(val_batch.x0)
    channels = jnp.asarray(np.asarray(settings.fit_initial_states, dtype=bool), jnp.float64)
    sims, scores, scores_lp = {}, {}, {}
    for name, f in fits.items():
        p = jnp.asarray(f.raw)
        x0 = x0_lp
        if bool(channels.any()):
            x0 = problem.estimate_x0(p, x0_lp, problem.window(settings.x0_window), channels)
        sims[name] = np.asarray(problem.simulate(p, x0))
        scores[name] = score(val_batch, sims[name])
        scores_lp[name] = score(val_batch, np.asarray(problem.simulate(p, x0_lp)))
    return _Validation(val_batch, sims, scores, scores_lp)


def validation_batch(
    val_runs: Sequence[FishRun],
    batch: RunBatch,
    validate_dir: str | os.PathLike,
    data_dir: str | os.PathLike,
    cutoff_hz: float,
) -> RunBatch:
    """The validation runs batched at the fit runs' sample step ``batch.dt``.

    Runs sampled at another step are refused rather than resampled or simulated at
    their own step: either would change what the validation figures mean (interpolated
    values scored instead of measurements, or the model integrated with another step
    than the one it was fitted with), so that they would no longer compare with the
    fit's figures. Resampling the runs, if wanted, is the user's explicit choice.

    Raises
    ------
    asap.identification.fish_data.FishDataError
        A validation run whose median step differs from ``batch.dt`` by more than 1 %
        (the message names the file and both steps).
    """
    for run in val_runs:
        step = float(np.median(np.diff(run.t)))
        if abs(step - batch.dt) > 0.01 * batch.dt:
            raise FishDataError(
                f"{Path(validate_dir) / run.name}: sampled every {step:.6g} s "
                f"({1.0 / step:.4g} Hz), the fit runs in {data_dir} every {batch.dt:.6g} s "
                f"({1.0 / batch.dt:.4g} Hz); validation runs must be sampled at the fit "
                "runs' step (the model is simulated at the sample step): resample them"
            )
    return make_batch(val_runs, dt=batch.dt, cutoff_hz=cutoff_hz)


def _pooled(scores: SetScores | None) -> dict | None:
    return None if scores is None else scores.pooled


def _figures(fit: StructureFit, val: _Validation | None, settings: IdentifySettings) -> dict:
    """A structure's pooled figures: fit, held-out, validation (and from low-passed x0)."""
    name = fit.structure.name
    out = {
        "fit": fit.fit.pooled,
        "heldout": _pooled(fit.heldout),
        "validate": val.scores[name].pooled if val else None,
    }
    if settings.estimates_initial_states:
        out["fit_x0_lowpass"] = _pooled(fit.fit_x0_lowpass)
        out["heldout_x0_lowpass"] = _pooled(fit.heldout_x0_lowpass)
        out["validate_x0_lowpass"] = val.scores_x0_lowpass[name].pooled if val else None
    return out


def _definition(settings: IdentifySettings) -> str:
    """The summary's definition of its figures, in words."""
    text = (
        "NRMSE = RMSE(simulated - measured) / std(measured), pooled over all samples "
        f"of the set; *_lp_* against the measurement low-passed at {settings.cutoff_hz} Hz "
        "(zero phase) and normalised by its std; per-run figures use the set's pooled "
        "normalisers. Runs start from the low-passed measurement at t0"
    )
    if settings.estimates_initial_states:
        text += (
            f" except the channels {list(settings.fit_initial_states)} (v1, v2, omega), "
            "estimated with the parameters in fits and on the run's first "
            f"{settings.x0_window} s in predictions; *_x0_lowpass: all from the low-passed "
            "measurement"
        )
    return text + (
        ". heldout: leave-one-folder-out predictions; constant_per_run: each "
        "run's own mean (an oracle bar)"
    )


def _payload(
    fits: dict[str, StructureFit],
    batch: RunBatch,
    val: _Validation | None,
    settings: IdentifySettings,
    data_dir: str | os.PathLike,
    validate_dir: str | os.PathLike | None,
) -> dict:
    """The content of ``identification.json``, less the figures, RLS and wall time."""
    main = fits[settings.structures[0]]
    summary = {
        **_figures(main, val, settings),
        "constant_per_run": score(batch, constant_baseline(batch)).pooled,
        "definition": _definition(settings),
    }
    return {
        "model": "robotic_fish (30)-(35), lumped parameters (36)-(38)",
        "structure": main.structure.name,
        "omega_a": settings.omega_a,
        "params": main.params(),
        "free_params": main.free(),
        "fit_runs": run_rows(batch, main.fit, main.heldout),
        "validation_runs": (run_rows(val.batch, val.scores[main.structure.name]) if val else []),
        "summary": summary,
        "structures": {
            name: {
                "description": f.structure.description,
                "params": f.params(),
                "d_yaw": f.d_yaw,
                "bias_offset_deg": float(np.rad2deg(f.bias_offset)),
                "free_params": f.free(),
                "start": f.start,
                "steps": f.steps,
                **_figures(f, val, settings),
                "fold_free_params": f.fold_q,
            }
            for name, f in fits.items()
        },
        "data": {
            "fit_dir": str(data_dir),
            "validate_dir": None if validate_dir is None else str(validate_dir),
            "n_runs": len(batch.runs),
            "n_folders": len(batch.folders),
            "dt": batch.dt,
        },
        "settings": {
            "structures": list(settings.structures),
            "folds": settings.folds,
            "cutoff_hz": settings.cutoff_hz,
            "filter_pole": settings.filter_pole,
            "fit_initial_states": list(settings.fit_initial_states),
            "x0_window": settings.x0_window,
            "max_iter": settings.max_iter,
            "fold_iter": settings.fold_iter,
            "integrator": f"RK4, dt = {batch.dt:.6g} s (the sample step)",
        },
    }


def _write_rls(
    out: Path,
    data_dir: str | os.PathLike,
    main: StructureFit,
    problem: OutputErrorProblem,
    settings: IdentifySettings,
    log: _Progress,
) -> dict:
    """Run the online RLS over the fit runs, write ``rls.json`` (and its figure) and
    return the part of its report that ``identification.json`` repeats."""
    conv = fish_rls_convergence(
        data_dir, main.params(), p0=settings.rls_p0, pole=settings.filter_pole,
        omega_a=settings.omega_a, cutoff_hz=settings.cutoff_hz,
    )  # fmt: skip
    report = rls_report(conv, problem.batch, problem)
    report["files"] = ["rls.json"]
    if settings.plots:
        report["files"] += plot_rls(out / "rls_convergence", conv)
    write_json(out / "rls.json", report)
    log("online RLS: error to the batch fit per equation "
        + ", ".join(f"{e:.3g}" for e in report["final_error_to_batch_fit"]))  # fmt: skip
    keys = ("files", "final_error_to_batch_fit", "final_error_to_batch_ls", "prediction")
    return {k: report[k] for k in keys}


def _write_report(
    out: Path,
    payload: dict,
    data_dir: str | os.PathLike,
    main: StructureFit,
    problem: OutputErrorProblem,
    val: _Validation | None,
    settings: IdentifySettings,
    log: _Progress,
) -> None:
    """The figures and the online RLS into ``out``, then ``identification.json``, last so
    that its wall time covers them; ``payload`` gains their entries."""
    out.mkdir(parents=True, exist_ok=True)
    if settings.plots:
        payload["plots"] = plot_identification(
            out, problem.batch, main, val.batch if val else None,
            val.sims[main.structure.name] if val else None,
        )  # fmt: skip
    if settings.rls:
        payload["rls"] = _write_rls(out, data_dir, main, problem, settings, log)
    payload["wall_time_s"] = time.perf_counter() - log.started
    write_json(out / "identification.json", payload)


def identify_fish(
    data_dir: str | os.PathLike,
    validate_dir: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = "results/identify-fish",
    *,
    structures: Sequence[str] = IdentifySettings.structures,
    folds: bool = IdentifySettings.folds,
    omega_a: float = IdentifySettings.omega_a,
    cutoff_hz: float = IdentifySettings.cutoff_hz,
    filter_pole: float = IdentifySettings.filter_pole,
    fit_initial_states: Sequence[bool] = IdentifySettings.fit_initial_states,
    x0_window: float = IdentifySettings.x0_window,
    max_iter: int = IdentifySettings.max_iter,
    fold_iter: int = IdentifySettings.fold_iter,
    plots: bool = IdentifySettings.plots,
    rls: bool = IdentifySettings.rls,
    rls_p0: float = IdentifySettings.rls_p0,
    progress: bool = True,
) -> dict:
    """Identify the robotic fish's lumped parameters (36)-(38) from real runs, and score them.

    Stage 1, least squares on filtered regressors, starts stage 2, the output-error fit
    of simulated runs, for each structure; leave-one-folder-out refits give held-out
    figures. The main arguments, used day to day, are under Parameters; the other
    arguments, rarely needed (their defaults are the study's, see
    [`IdentifySettings`][asap.identification.identify.IdentifySettings] for each in full), under
    Other Parameters.

    Parameters
    ----------
    data_dir:
        Folder of ``Amp<A>Bias<B>/STATES<k>.txt`` runs to fit (see
        [`load_fish_runs`][asap.identification.fish_data.load_fish_runs]).
    validate_dir:
        Optional second folder of runs, only predicted with the fitted parameters; its
        runs must be sampled at the fit runs' step (`validation_batch`).
    out_dir:
        Where ``identification.json``, ``rls.json`` and the figures go (``None``: write
        nothing, and run no RLS); made if need be. It is checked, and made, before the
        fit starts: a path that is a file, or a folder in which no file can be made, is
        refused at once.
    structures:
        Which of `STRUCTURES` to fit; the first one's parameters are the result's ``params``
        (``"paper"``, the study's structure, by default).
    folds:
        Also run leave-one-folder-out refits and report held-out figures.
    progress:
        Report progress on stderr.

    Other Parameters
    ----------------
    omega_a:
        Flapping frequency of the runs (rad/s).
    cutoff_hz:
        Low-pass cutoff (Hz) of the initial states, the batch-LS states and the
        low-passed figures of merit.
    filter_pole:
        Pole of the regressor filters of the batch least squares and the RLS (rad/s).
    fit_initial_states:
        Which of ``(v1, v2, omega)`` to estimate per run as nuisance parameters.
    x0_window:
        Seconds at each run's start on which predictions estimate those initial states.
    max_iter:
        Step budget of each full output-error fit.
    fold_iter:
        Step budget of each leave-one-folder-out refit.
    plots:
        Write the figures.
    rls:
        Run the online RLS over the fit runs and write ``rls.json``
        ([`fish_rls_convergence`][asap.identification.online_rls.fish_rls_convergence],
        [`rls_report`][asap.identification.online_rls.rls_report]).
    rls_p0:
        ``P(0) = rls_p0 I`` of that RLS.

    Returns
    -------
    dict
        The content of ``identification.json``: ``params`` (lump name -> value),
        ``fit_runs`` and ``validation_runs`` (per-run ``nrmse_v1/v2/omega`` raw and
        ``nrmse_lp_*`` low-passed; fit runs also ``heldout_*``), ``summary`` (pooled
        figures of the fit set, the held-out folds, the validation set, the same three
        from the low-passed initial state where initial states are estimated, and the
        constant-per-run baseline), ``structures`` (every fitted structure's parameters
        and figures), ``data``, ``settings``, ``plots`` and ``rls`` (with ``out_dir``)
        and ``wall_time_s``.

    Raises
    ------
    ValueError
        ``structures`` is empty or names an unknown structure, or ``out_dir`` is not
        and cannot be made a writable folder (`asap._io.check_output_dir`).
    FileNotFoundError
        A data folder does not exist.
    asap.identification.fish_data.FishDataError
        A data folder does not have the documented layout, holds a value that is not
        finite or not plausible (the message names the file, line and column), or the
        validation runs are sampled at another step than the fit runs. All of these
        are raised before the fit starts.
    """
    settings = IdentifySettings(
        structures=tuple(structures), folds=folds, omega_a=omega_a, cutoff_hz=cutoff_hz,
        filter_pole=filter_pole, fit_initial_states=tuple(fit_initial_states),
        x0_window=x0_window, max_iter=max_iter, fold_iter=fold_iter, plots=plots, rls=rls,
        rls_p0=rls_p0,
    )  # fmt: skip
    log = _Progress(progress)
    # everything the fit needs is checked before it starts: it takes minutes, and its
    # results must not be lost to a bad --out or validation folder
    out = None if out_dir is None else check_output_dir(out_dir, "output folder")
    runs = load_fish_runs(data_dir)
    val_runs = load_fish_runs(validate_dir) if validate_dir is not None else None
    batch = make_batch(runs, cutoff_hz=cutoff_hz)
    val_batch = (None if val_runs is None
                 else validation_batch(val_runs, batch, validate_dir, data_dir, cutoff_hz))
    if out is not None:
        ensure_output_dir(out, "output folder")
    log(f"{len(runs)} runs in {len(batch.folders)} folders from {data_dir}")
    # the channels' scales of the fit set, for the validation runs too
    scale = batch.measured[batch.mask > 0].std(axis=0)
    problem = OutputErrorProblem(batch, omega_a, scale)
    fits = _fit_structures(problem, settings, log)
    main = fits[settings.structures[0]]
    val = None
    if val_batch is not None:
        val = _predict_validation(fits, val_batch, scale, settings)
        log(f"validation: {format_figures(val.scores[main.structure.name].pooled)}")
    payload = _payload(fits, batch, val, settings, data_dir, validate_dir)
    if out is not None:
        _write_report(out, payload, data_dir, main, problem, val, settings, log)
    else:
        payload["wall_time_s"] = time.perf_counter() - log.started
    log(f"done in {payload['wall_time_s']:.1f} s")
    return payload
