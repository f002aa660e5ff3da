"""The grid of a sweep: each system's settings, its runs and their ids.

[`plan_sweep`][asap.sweep.grid.plan_sweep] turns a [`SweepConfig`][asap.sweep.config.SweepConfig]
into a [`SweepPlan`][asap.sweep.grid.SweepPlan]: per system, the study's
[`StudyConfig`][asap.studies.settings.StudyConfig] with the sweep's grid, duration, rate limits and
``[study]`` settings (`system_config`), the fingerprint of what a run's result depends on beyond its
run id (`settings_of`, [`settings_id`][asap.sweep.grid.settings_id]), and the runs, in the studies'
order ([`grid_runs`][asap.sweep.grid.grid_runs]). A run id (``glider-sac2-adaptive-z+0.5-seed3``,
[`run_id`][asap.sweep.grid.run_id]) names what varies in the grid and nothing else.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from asap.actuators import as_rate_limits
from asap.studies.cases import Case, make_cases
from asap.studies.settings import GROUPS, StudyConfig
from asap.studies.spec import StudySpec
from asap.sweep.config import SweepConfig, SweepConfigError, system_factories

GRID_FIELDS = ("zetas", "seeds", "orders", "chunks", "workers", "quick")
"""Settings that do not change a run's result given its run id (left out of the settings
fingerprint, so that a grid can be extended in the same folder)."""


@functools.cache
def spec_of(ref: str) -> StudySpec:
    """The [`StudySpec`][asap.studies.spec.StudySpec] of the system ``ref``, built once per
    process (building one traces nothing, but a worker asks for it for every batch)."""
    return system_factories(ref)[1]()


def system_config(sweep: SweepConfig, ref: str, spec: StudySpec | None = None) -> StudyConfig:
    """The study configuration of one system of the sweep.

    The study's own settings, then the sweep's grid, duration and rate limits, then the
    ``[study]`` settings (for every system, then for ``ref``).

    Parameters
    ----------
    sweep:
        The sweep.
    ref:
        One of ``sweep.systems``.
    spec:
        The system's spec (default [`spec_of`][asap.sweep.grid.spec_of]).

    Raises
    ------
    SweepConfigError
        If the study refuses the settings (the message names the system).
    """
    config_fn, _ = system_factories(ref)
    spec = spec_of(ref) if spec is None else spec
    kwargs: dict[str, Any] = {
        "zetas": sweep.zetas or (0.0,),  # an oracle-only sweep: StudyConfig wants a zeta
        "seeds": max(sweep.seeds) + 1 if sweep.seeds else 0,
        "orders": sweep.orders,
    }
    if sweep.duration is not None:
        kwargs["duration"] = sweep.duration
    try:
        config = config_fn(**kwargs)
        rates = None
        if isinstance(sweep.rate_limits, tuple) and len(sweep.rate_limits) != spec.plant.n_inputs:
            raise ValueError(
                f"'rate_limits' must hold one rate per input {list(spec.plant.input_names)}, "
                f"got {len(sweep.rate_limits)}: {list(sweep.rate_limits)}"
            )
        if sweep.rate_limits is not None:
            rates = tuple(float(r) for r in as_rate_limits(sweep.rate_limits, spec.plant))
        overrides = {**sweep.study, **sweep.per_system.get(ref, {})}
        # one thread per batch: the parallelism is the cluster's; one chunk per batch:
        # progress is counted in batches
        return config.replace(rate_limits=rates, workers=1, chunks=1, **overrides)
    except (ValueError, TypeError) as exc:
        raise SweepConfigError(f"sweep: system {ref!r}: {exc}") from exc


def settings_of(spec: StudySpec, config: StudyConfig) -> dict[str, Any]:
    """What a run's result depends on beyond its run id (the fingerprint's content).

    The settings by field name, as a sweep file's ``[study]`` names them (every name is
    unique across the groups), without [`GRID_FIELDS`][asap.sweep.grid.GRID_FIELDS], with the
    system's name and true parameters.
    """
    nested = config.to_dict()
    settings: dict[str, Any] = {"study": nested["study"]}
    for group in GROUPS:
        settings.update(
            (k, v) for k, v in nested[group].items() if k not in GRID_FIELDS
        )
    settings["system"] = spec.name
    settings["theta_star"] = [float(v) for v in spec.theta_star]
    return settings


def settings_id(settings: Mapping[str, Any]) -> str:
    """A short fingerprint of ``settings`` (the same for equal settings in any order)."""
    text = json.dumps(settings, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Run:
    """One run of the grid."""

    run_id: str
    """Its id ([`run_id`][asap.sweep.grid.run_id]), also the name of its file."""
    system: str
    """The system reference of the sweep file."""
    order: int
    """SAC's order."""
    case: Case
    """Which controller starts from which parameters."""


def run_id(system: str, order: int, case: Case) -> str:
    """Stable id of a run: what varies in the grid, nothing else (file-name safe).

    Parameters
    ----------
    system:
        The system's name (``spec.name``).
    order:
        SAC's order.
    case:
        The run's variant, error and seed.
    """
    head = f"{system}-sac{order}-{case.variant}"
    if case.variant == "oracle":
        return head
    tail = "uniform" if case.seed is None else f"seed{case.seed}"
    return f"{head}-z{case.zeta:+.10g}-{tail}"


def grid_runs(sweep: SweepConfig, ref: str, spec: StudySpec, config: StudyConfig) -> list[Run]:
    """The runs of one system, in the studies' order (per order: oracle, then per zeta
    the uniform and mixed errors, adaptive and non-adaptive)."""
    seeds = set(sweep.seeds)
    keep = []
    for case in make_cases(spec.theta_star, config):
        if case.variant not in sweep.variants:
            continue
        if case.pattern == "uniform" and not sweep.uniform:
            continue
        if case.pattern == "mixed" and case.seed not in seeds:
            continue
        if case.pattern == "unknown":  # a sweep's grid is zetas and seeds
            continue
        keep.append(case)
    return [Run(run_id(spec.name, order, c), ref, order, c)
            for order in config.cases.orders for c in keep]


@dataclass(frozen=True)
class SweepPlan:
    """Everything the client knows about a sweep before running it."""

    sweep: SweepConfig
    """The sweep."""
    specs: dict[str, StudySpec]
    """Per system reference, its spec."""
    configs: dict[str, StudyConfig]
    """Per system reference, its study configuration (`system_config`)."""
    settings: dict[str, dict[str, Any]]
    """Per system reference, what its runs depend on (`settings_of`)."""
    settings_ids: dict[str, str]
    """Per system reference, the fingerprint of its settings."""
    runs: list[Run]
    """Every run of the grid, system after system."""


def plan_sweep(sweep: SweepConfig) -> SweepPlan:
    """Build the configuration of every system and the runs of the grid.

    Raises
    ------
    SweepConfigError
        If a system refuses its settings, or two systems have the same name (their run
        ids would collide).
    """
    specs, configs, settings, ids, runs = {}, {}, {}, {}, []
    names: dict[str, str] = {}
    for ref in sweep.systems:
        spec = spec_of(ref)
        if spec.name in names:
            raise SweepConfigError(
                f"sweep: systems {names[spec.name]!r} and {ref!r} are both named "
                f"{spec.name!r}; their run ids would collide"
            )
        names[spec.name] = ref
        config = system_config(sweep, ref, spec)
        specs[ref], configs[ref] = spec, config
        settings[ref] = settings_of(spec, config)
        ids[ref] = settings_id(settings[ref])
        runs += grid_runs(sweep, ref, spec, config)
    return SweepPlan(sweep, specs, configs, settings, ids, runs)
