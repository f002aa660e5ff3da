"""The system-specific half of a parameter-error study: model, cost, labels, reporting."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from asap.cost import Cost
from asap.estimation import OnlineEstimator
from asap.simulation import SimulationResult
from asap.studies.settings import StudyConfig
from asap.system import System


@dataclass(frozen=True, eq=False)
class StudySpec:
    """The system-specific half of a study: model, cost, labels and discussion.

    Attributes
    ----------
    name:
        ``"glider"`` or ``"fish"`` (the ``system`` key of the metrics).
    plant:
        The true system; its ``params`` are ``theta*``. It need not be control-affine
        when ``model`` is given (a plant built with ``check=False``).
    cost:
        The cost ``J_1`` of the study (its reference defines the tracking error).
    position:
        Indices of the two position states (the tracking error is their distance).
    position_labels:
        Axis labels of the two positions.
    invert_vertical:
        Draw the second position downwards (depth).
    equal_axes:
        Draw the paths with equal scales on both axes (the fish's circle).
    param_groups:
        ``(title, indices)`` of the parameter panels of the estimation figure.
    choices:
        Markdown: what the study chose where the paper is silent, and why.
    discussion:
        Optional ``discussion(runs, config) -> markdown`` for the summary.
    estimator:
        Optional ``estimator(config) -> OnlineEstimator``; default: every parameter
        unknown, one RLS per state equation (the paper's (27)-(29)).
    model:
        The system SAC predicts with and the estimator parameterises (control-affine,
        linear in the parameters, same states, inputs and parameters as ``plant``);
        default ``plant``. The fish's model is affine in its virtual inputs, while its
        plant can only realise the reachable ones.
    input_map:
        Optional jittable ``input_map(u) -> u``: the actuator, what the plant can
        realise of a command (the fish's projection onto its reachable inputs). The
        closed loop applies it to every command (SAC's ``input_map``), so the plant
        receives, the estimator regresses on and SAC's committed plan holds the
        realised input; ``info["requested_control"]`` keeps the command. It should be
        idempotent (a realisable input passes unchanged).
    focus_zetas:
        The error magnitudes the parameter and control figures show (the paper's Fig. 4
        is at 50 %, its Fig. 6 at 90 %).
    figure_numbers:
        The paper's numbers of the path and parameter figures, used in the file names
        (``fig3_paths_*``, ``fig4_parameter_errors_*`` for the glider).
    oracle_starts:
        ``(name, x0)`` pairs: extra oracle runs from other initial states, in the same
        compiled batch, reported apart (``oracle_starts.json`` and a summary table, not
        in ``metrics.json``): how much the oracle's tracking depends on its start.
    extra_metrics:
        Optional ``extra_metrics(result) -> dict``: system-specific columns of a run's
        metrics row.
    extra_figures:
        Optional ``extra_figures(spec, config, records, controller, out)``: more
        figures, written next to the common ones; returns their file stems.
    expectation:
        Optional ``expectation(facts, controller, rows) -> (markdown, verdicts)``, the
        paper's claim measured; default
        [`asap.studies.report.expectation_check`][asap.studies.report.expectation_check]
        (the glider's, at +-50 %), titled by ``expectation_title``.
    """

    name: str
    plant: System
    cost: Cost
    position: tuple[int, int]
    position_labels: tuple[str, str]
    invert_vertical: bool
    param_groups: tuple[tuple[str, tuple[int, ...]], ...]
    equal_axes: bool = False
    choices: str = ""
    discussion: Callable[[list[dict], StudyConfig], str] | None = None
    estimator: Callable[[StudyConfig], OnlineEstimator] | None = None
    model: System | None = None
    input_map: Callable[[jax.Array], jax.Array] | None = None
    focus_zetas: tuple[float, ...] = (0.5,)
    figure_numbers: tuple[int, int] = (3, 4)
    oracle_starts: tuple[tuple[str, tuple[float, ...]], ...] = ()
    extra_metrics: Callable[[SimulationResult], dict[str, Any]] | None = None
    extra_figures: Callable[..., list[str]] | None = None
    expectation: Callable[[list[dict], str, list[dict]], tuple[str, dict]] | None = None
    expectation_title: str = (
        "Expectation at +-50 % (adaptive within 1.5 x oracle, non-adaptive at least 2 x oracle)"
    )

    def __post_init__(self) -> None:
        m = self.model
        if m is not None and (
            m.n_states != self.plant.n_states or m.n_inputs != self.plant.n_inputs
            or m.n_params != self.plant.n_params
        ):
            raise ValueError(
                f"model ({m.n_states} states, {m.n_inputs} inputs, {m.n_params} params) must "
                f"match plant ({self.plant.n_states}, {self.plant.n_inputs}, "
                f"{self.plant.n_params})"
            )
        if self.input_map is not None and not callable(self.input_map):
            raise TypeError(f"input_map must be callable, got {self.input_map!r}")
        for name, x0 in self.oracle_starts:
            if len(x0) != self.plant.n_states:
                raise ValueError(
                    f"oracle_starts: start {name!r} has {len(x0)} states, the plant "
                    f"{self.plant.n_states}"
                )

    @property
    def theta_star(self) -> np.ndarray:
        return np.asarray(self.plant.params, dtype=np.float64)

    @property
    def controller_model(self) -> System:
        """What SAC predicts with: ``model``, or the plant itself."""
        return self.plant if self.model is None else self.model
