"""What a parameter-error study runs with: a few small settings objects, one per part.

A [`StudyConfig`][asap.studies.settings.StudyConfig] is the study's name and five groups: the
controller ([`ControllerSettings`][asap.studies.settings.ControllerSettings]), the estimator
([`EstimatorSettings`][asap.studies.settings.EstimatorSettings]), the plant
([`PlantSettings`][asap.studies.settings.PlantSettings]), the grid of cases
([`CaseSettings`][asap.studies.settings.CaseSettings]) and how the batches
run ([`RunnerSettings`][asap.studies.settings.RunnerSettings]). Every field name is unique across
the groups, so a setting can be named by its field alone (``config.replace(p0=1e6)``, or ``p0 =
1e6`` under ``[study]`` in a sweep file). ``config.json`` holds the groups as written here.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import Any

from asap.compilation import COMPILER_OPTIONS


@dataclass(frozen=True)
class ControllerSettings:
    """The SAC controller and its cost ([`asap.SAC`][asap.controller.SAC])."""

    horizon: float
    """Prediction horizon ``T`` (s)."""
    ts: float
    """Sampling period (s): one controller cycle per sample."""
    Q_diag: tuple[float, ...]
    """Diagonal of the running weight of the cost ``J_1``."""
    P_diag: tuple[float, ...]
    """Diagonal of the terminal weight of ``J_1``."""
    R_diag: tuple[float, ...]
    """Diagonal of the control weight ``R`` of eq. (10)."""
    nominal: str | tuple[float, ...]
    """SAC's default control between actions: ``"last"``, ``"zero"`` or a vector."""
    steps_per_sample: int = 1
    """Prediction steps per sample (SAC's RK4 step is ``ts / steps_per_sample``)."""
    max_duration: float | None = None
    """The longest action tried (s); ``None``: SAC's default, ``8 ts``."""
    backtracks: int = 3
    """How many times the duration is halved in the search."""
    tau_window: float | None = None
    """The application-time search window (s); ``None``: the whole horizon."""
    tau_exponent: float = 1.6
    """``beta`` of the application-time criterion."""
    configuration: str = "paper"
    """``"paper"``: SAC plans with the plant's model, its actuators instant (the paper's
    controller). ``"actuator-aware"``: with the plant's ``rate_limits`` in its model
    ([`asap.actuators.with_actuators`][asap.actuators.with_actuators]), commanding the
    actuators' rates (``R_diag`` then weighs rates)."""


@dataclass(frozen=True)
class EstimatorSettings:
    """The online estimator
    ([`asap.estimation.OnlineEstimator`][asap.estimation._online.OnlineEstimator])."""

    p0: float
    """``P(0) = p0 I`` of the discrete RLS (15)-(17)."""
    filter_pole: float = 1.0
    """The pole ``a`` of the regression filters ``s/(s+a)`` and ``1/(s+a)`` (rad/s)."""
    filter_hold: str = "zoh"
    """How the sampled signals are held between samples in the filters."""
    scaling: str = "none"
    """The units the RLS runs in (``OnlineEstimator.scale``): ``"none"``, the parameters'
    own (the paper's estimator); ``"initial"``, each parameter over the magnitude of its
    initial estimate, so that ``p0`` is a relative prior variance and the result does not
    depend on the parameters' units."""


@dataclass(frozen=True)
class PlantSettings:
    """The true system's side of the loop."""

    x0: tuple[float, ...]
    """Initial state of every run."""
    rate_limits: tuple[float, ...] | None = None
    """Largest input rates (units/s, input order), or ``None`` for instant actuators."""
    substeps: int = 10
    """RK4 steps per sample for the plant."""


@dataclass(frozen=True)
class CaseSettings:
    """The grid of runs and how a run is judged."""

    duration: float
    """Length of every run (s)."""
    zetas: tuple[float, ...]
    """Relative initial parameter errors (``+0.5`` is +50 %)."""
    seeds: int
    """Mixed-sign patterns per zeta (seeds ``0 .. seeds - 1``)."""
    settle_time: float
    """``rmse_position_after_settle_m`` is taken over ``t >= settle_time`` (s)."""
    seed_base: int = 20240601
    """Entropy mixed with each seed, so that the patterns are fixed and repeatable."""
    orders: tuple[int, ...] = (2,)
    """SAC orders to run (2: the paper's second-order SAC; 1: first order)."""
    divergence_bound: float = 5.0
    """A run counts as diverged if its position error ever exceeds this (m), or it
    stopped on a non-finite value."""
    unknown_seeds: int = 0
    """Runs from completely unknown parameters: each ``theta_j(0) = theta*_j 10^u_j``,
    ``u_j`` uniform in ``[-1, 1]`` (log-uniform within ``unknown_factor`` of the truth,
    its sign kept), one draw per seed, adaptive and non-adaptive."""
    unknown_factor: float = 10.0
    """How far (a factor) the completely unknown parameters may start from the truth."""


def _default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


@dataclass(frozen=True)
class RunnerSettings:
    """How the batches are computed (the results do not depend on it beyond round-off)."""

    chunks: int = 20
    """Pieces each batch is simulated in (the progress bar's granularity)."""
    workers: int = field(default_factory=_default_workers)
    """Threads that simulate equal parts of each batch (default: the CPUs, at most 4)."""
    compiler_options: tuple[tuple[str, Any], ...] = tuple(COMPILER_OPTIONS.items())
    """XLA options for the closed loop
    ([`asap.compilation.COMPILER_OPTIONS`][asap.compilation.COMPILER_OPTIONS])."""
    quick: bool = False
    """Whether this is the short (CI) version of the study."""


GROUPS = {
    "controller": ControllerSettings,
    "estimator": EstimatorSettings,
    "plant": PlantSettings,
    "cases": CaseSettings,
    "runner": RunnerSettings,
}
"""The groups of a [`StudyConfig`][asap.studies.settings.StudyConfig], by attribute name."""

FIELDS: dict[str, tuple[str, dataclasses.Field]] = {
    f.name: (group, f) for group, cls in GROUPS.items() for f in dataclasses.fields(cls)
}
"""Every setting's name -> ``(group, field)``: the names a sweep file's ``[study]`` takes."""


@dataclass(frozen=True)
class StudyConfig:
    """Everything a parameter-error study runs with (written to ``config.json``)."""

    study: str
    """The study's name (``"glider"``, ``"fish"``)."""
    controller: ControllerSettings
    estimator: EstimatorSettings
    plant: PlantSettings
    cases: CaseSettings
    runner: RunnerSettings = field(default_factory=RunnerSettings)

    def __post_init__(self) -> None:
        c = self.cases
        if c.duration <= self.controller.ts:
            raise ValueError(
                f"duration ({c.duration} s) must exceed ts ({self.controller.ts} s)"
            )
        if not c.zetas:
            raise ValueError("zetas must not be empty")
        if any(z <= -1.0 for z in c.zetas):
            raise ValueError(f"zetas must exceed -1 (a parameter cannot flip sign): {c.zetas}")
        if not isinstance(c.seeds, int) or c.seeds < 0:
            raise ValueError(f"seeds must be a non-negative integer, got {c.seeds!r}")
        if (not isinstance(c.unknown_seeds, int) or isinstance(c.unknown_seeds, bool)
                or c.unknown_seeds < 0):
            raise ValueError(
                f"unknown_seeds must be a non-negative integer, got {c.unknown_seeds!r}"
            )
        if not (isinstance(c.unknown_factor, int | float) and math.isfinite(c.unknown_factor)
                and c.unknown_factor > 1.0):
            raise ValueError(
                f"unknown_factor must be a number above 1, got {c.unknown_factor!r}"
            )
        if not c.orders or any(o not in (1, 2) for o in c.orders):
            raise ValueError(f"orders must be a non-empty subset of (1, 2), got {c.orders}")

    def replace(self, **settings: Any) -> StudyConfig:
        """A copy with the named settings changed, each named by its field alone.

        Raises
        ------
        ValueError
            For a name that is no setting (the message lists them).
        """
        unknown = sorted(set(settings) - set(FIELDS) - {"study"})
        if unknown:
            raise ValueError(
                f"unknown study settings {unknown}; the settings are {sorted(FIELDS)}"
            )
        groups: dict[str, dict[str, Any]] = {}
        for name, value in settings.items():
            if name != "study":
                groups.setdefault(FIELDS[name][0], {})[name] = value
        changed = {
            group: dataclasses.replace(getattr(self, group), **values)
            for group, values in groups.items()
        }
        if "study" in settings:
            changed["study"] = settings["study"]
        return dataclasses.replace(self, **changed)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings by group (tuples as lists, infinite rates as ``None``)."""
        out: dict[str, Any] = {"study": self.study}
        for group in GROUPS:
            values = dataclasses.asdict(getattr(self, group))
            for key, value in values.items():
                if isinstance(value, tuple):
                    values[key] = list(value)
            out[group] = values
        if self.plant.rate_limits is not None:
            out["plant"]["rate_limits"] = [
                r if math.isfinite(r) else None for r in self.plant.rate_limits
            ]
        out["runner"]["compiler_options"] = dict(self.runner.compiler_options)
        return out


ESTIMATORS: dict[str, dict[str, Any]] = {
    "paper": {},
    "scaled": {"scaling": "initial", "p0": 1e10, "filter_hold": "foh"},
}
"""The studies' named estimator configurations, as settings: ``"paper"``, the paper's RLS
in the parameters' own units (each study's ``p0``, zero-order hold); ``"scaled"``, the RLS
in the parameters relative to their initial estimates (unit-free, ``p0 = 1e10`` a
relative prior variance), with first-order-hold filters."""


def estimator_settings(name: str) -> dict[str, Any]:
    """The settings of the named estimator configuration ``name`` (see
    [`ESTIMATORS`][asap.studies.settings.ESTIMATORS])."""
    if name not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {sorted(ESTIMATORS)}, got {name!r}")
    return dict(ESTIMATORS[name])


def study_config(
    study: str,
    *,
    quick: bool,
    seeds: int | None,
    duration: float | None,
    full_duration: float,
    quick_duration: float,
    quick_seeds: int,
    settle_time: float,
    zetas,
    orders,
    controller: ControllerSettings,
    estimator: EstimatorSettings,
    plant: PlantSettings,
    overrides: dict[str, Any] | None = None,
) -> StudyConfig:
    """What every study's configuration shares: full or quick length and seeds (10 mixed
    patterns and 10 completely unknown starts by default, one of each when quick), a
    settling time of at most half a run, the chunks of the progress bar, then
    ``overrides`` (any setting, by field name)."""
    if seeds is None:
        seeds = quick_seeds if quick else 10
    if duration is None:
        duration = quick_duration if quick else full_duration
    config = StudyConfig(
        study=study,
        controller=controller,
        estimator=estimator,
        plant=plant,
        cases=CaseSettings(
            duration=float(duration),
            zetas=tuple(float(z) for z in zetas),
            seeds=int(seeds),
            settle_time=min(settle_time, 0.5 * float(duration)),
            orders=tuple(int(o) for o in orders),
            unknown_seeds=1 if quick else 10,
        ),
        runner=RunnerSettings(chunks=8 if quick else 20, quick=bool(quick)),
    )
    return config.replace(**overrides) if overrides else config
