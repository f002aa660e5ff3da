"""The controllers of a study: SAC with the study's settings, and its adaptive loop."""

from __future__ import annotations

from typing import Any

import numpy as np

from asap.actuators import ActuatedSystem, with_actuators
from asap.adaptive import AdaptiveSAC
from asap.controller import SAC
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec
from asap.system import System

CONFIGURATIONS = ("paper", "actuator-aware")
"""The named SAC configurations of a study (``ControllerSettings.configuration``)."""


def controller_model(spec: StudySpec, config: StudyConfig) -> System:
    """What SAC predicts with: the study's model, and in the ``"actuator-aware"``
    configuration that model behind the plant's rate-limited actuators."""
    name = config.controller.configuration
    if name not in CONFIGURATIONS:
        raise ValueError(f"configuration must be one of {CONFIGURATIONS}, got {name!r}")
    if name == "paper":
        return spec.controller_model
    if config.plant.rate_limits is None:
        raise ValueError(
            "the actuator-aware configuration needs the plant's rate_limits (its actuators "
            "are then states of the model)"
        )
    return with_actuators(spec.controller_model, rate_limits=config.plant.rate_limits)


def default_estimator(model: System, config: StudyConfig, rows=None) -> OnlineEstimator:
    """Every parameter unknown, one discrete RLS (15)-(17) per state equation (of
    ``rows``, default every equation that holds an unknown parameter), with the settings of
    ``config.estimator``."""
    lp = LinearParameterisation(model, rows=rows)
    rls = DiscreteRLS(lp.n_unknown, p0=config.estimator.p0)
    return OnlineEstimator(
        lp, rls, ts=config.controller.ts, pole=config.estimator.filter_pole,
        hold=config.estimator.filter_hold, scale=config.estimator.scaling,
    )


def study_estimator(spec: StudySpec, config: StudyConfig) -> OnlineEstimator:
    """The study's estimator: its own, or
    [`default_estimator`][asap.studies.controllers.default_estimator] of its model."""
    if spec.estimator is not None:
        return spec.estimator(config)
    return default_estimator(controller_model(spec, config), config)


def make_sac(spec: StudySpec, config: StudyConfig, order: int) -> SAC:
    """The study's SAC controller: its model
    ([`controller_model`][asap.studies.controllers.controller_model]), cost, settings and
    input map."""
    c = config.controller
    nominal = c.nominal if isinstance(c.nominal, str) else np.asarray(c.nominal)
    kwargs: dict[str, Any] = {}
    if c.max_duration is not None:
        kwargs["max_duration"] = c.max_duration
    if c.tau_window is not None:
        kwargs["tau_window"] = c.tau_window
    model = controller_model(spec, config)
    cost = model.lift_cost(spec.cost) if isinstance(model, ActuatedSystem) else spec.cost
    return SAC(
        model,
        cost,
        c.horizon,
        c.ts,
        order=order,
        R=np.diag(c.R_diag),
        nominal=nominal,
        steps_per_sample=c.steps_per_sample,
        backtracks=c.backtracks,
        tau_exponent=c.tau_exponent,
        input_map=spec.input_map,
        **kwargs,
    )


def study_controller(
    spec: StudySpec, config: StudyConfig, order: int, adaptive: bool = True
) -> SAC | AdaptiveSAC:
    """The study's controller of one SAC order: the adaptive loop (Fig. 2) with the
    study's estimator, or with ``adaptive=False`` SAC alone."""
    sac = make_sac(spec, config, order)
    if not adaptive:
        return sac
    return AdaptiveSAC(sac, study_estimator(spec, config))
