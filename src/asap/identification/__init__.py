"""Identification of the robotic fish's lumped parameters (36)-(38) from real runs.

The data are open-loop swimming runs of the MSU tail-actuated robotic fish (one folder
``Amp<A>Bias<B>`` per constant amplitude ``A`` and bias ``B`` in degrees, flapping at
1 Hz; files ``STATES<k>.txt`` with columns ``t v1 v2 omega psi x y`` at 30 Hz, see the
data's README). The velocity equations (33)-(35) do not involve position or yaw, so only
``(v1, v2, omega)`` are fitted.

Two stages, both on the averaged model of [`asap.models.robotic_fish`][asap.models.robotic_fish]:

1. **Filtered-regressor least squares** (the linear parameterisation (36)-(38)): the
   states are low-passed (zero phase), ``z = s/(s+a) v`` and ``phi_f = 1/(s+a) phi``
   are formed, and ``z = theta^T phi_f`` is solved in batch. It only gives a start.
2. **Output-error refinement**: every run is simulated under its constant virtual
   inputs from a smoothed initial state (the measurement low-passed at 0.7 Hz, zero
   phase, at ``t0``; fixed-step RK4 at the sample step, ``lax.scan``, vmapped over
   runs, compiled once), and the parameters minimise the squared simulation error of
   ``(v1, v2, omega)``, each channel scaled by its pooled standard deviation. The
   solver is a small Levenberg-Marquardt on normal equations built in JAX by
   forward-mode differentiation through the simulation: it can also estimate each
   run's initial state as nuisance parameters, eliminated run by run (Schur
   complement). Bounds come from a change of variables
   ([`to_bounded`][asap.identification.output_error.to_bounded]).

The model structures (`STRUCTURES`) are the paper's (all eleven lumps from one
physical set: seven free values, the source of the fish's defaults), the eleven free
lumps, and candidate extensions (a linear yaw damping, a tail bias offset) reported next
to the paper's, never used silently.

Figures of merit: NRMSE = RMSE(simulated - measured) / std(measured), pooled over all
samples of a set, raw and against the measurement low-passed at 0.7 Hz (zero phase;
then normalised by the low-passed signal's std). Held-out figures come from
leave-one-folder-out refits, each warm-started from the full fit.

Modules: `fish_data` (the run files), `structures`, `regression`
(stage 1), `output_error` (stage 2), `structure_fit` (one structure with its folds),
`scoring`, `report`, `identify` (the driver) and `online_rls` (the paper's RLS over the same runs).
"""

from asap.identification.fish_data import (
    FishDataError,
    FishRun,
    RunBatch,
    load_fish_runs,
    lowpass,
    make_batch,
)
from asap.identification.identify import IdentifySettings, identify_fish
from asap.identification.online_rls import fish_rls_convergence, plot_rls, rls_report
from asap.identification.output_error import (
    FitResult,
    OutputErrorProblem,
    levenberg_marquardt,
    simulate_velocities,
    to_bounded,
    to_unbounded,
    velocity_field,
)
from asap.identification.regression import batch_least_squares, filtered_regression
from asap.identification.report import plot_identification, run_rows
from asap.identification.scoring import SetScores, constant_baseline, nrmse, score
from asap.identification.structure_fit import StructureFit, fit_structure
from asap.identification.structures import N_RAW, STRUCTURES, Structure

__all__ = [
    "N_RAW",
    "STRUCTURES",
    "FishDataError",
    "FishRun",
    "FitResult",
    "IdentifySettings",
    "OutputErrorProblem",
    "RunBatch",
    "SetScores",
    "Structure",
    "StructureFit",
    "batch_least_squares",
    "constant_baseline",
    "filtered_regression",
    "fish_rls_convergence",
    "fit_structure",
    "identify_fish",
    "levenberg_marquardt",
    "load_fish_runs",
    "lowpass",
    "make_batch",
    "nrmse",
    "plot_identification",
    "plot_rls",
    "rls_report",
    "run_rows",
    "score",
    "simulate_velocities",
    "to_bounded",
    "to_unbounded",
    "velocity_field",
]
