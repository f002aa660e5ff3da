"""What ``asap bench`` times: the studies' systems, each configuration a row of cycles.

A configuration is a system (its study's spec and settings, from
[`asap.studies.registry`][asap.studies.registry]), a SAC order, adaptive or not, and a horizon. Each
is timed with [`time_closed_loop`][asap.bench.timing.time_closed_loop] on the study's plant, from
the study's initial state, with the true parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from asap.bench.timing import CYCLES, time_closed_loop
from asap.controller import Controller
from asap.studies.controllers import study_controller
from asap.studies.registry import Study, get_study, resolve_system
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec

SYSTEMS = ("glider", "fish")
"""The systems ``asap bench`` knows, with their study settings (T = 3 s, 10 s)."""


class BenchSystem(NamedTuple):
    """A study's system and settings, as the benchmark uses them."""

    name: str
    """The study's name (one of [`SYSTEMS`][asap.bench.configurations.SYSTEMS])."""
    spec: StudySpec
    """The system: plant, cost, model, estimator, input map."""
    config: StudyConfig
    """The study's settings."""
    study: Study
    """The study itself (its ``run``, for the whole study's wall time)."""


def load_system(name: str) -> BenchSystem:
    """The study spec and configuration of one of [`SYSTEMS`][asap.bench.configurations.SYSTEMS].

    Raises
    ------
    ValueError
        For a ``name`` not in [`SYSTEMS`][asap.bench.configurations.SYSTEMS].
    asap.studies.registry.UnknownStudyError
        If the registry has no parameter-error study of that name.
    """
    if name not in SYSTEMS:
        raise ValueError(f"system must be one of {SYSTEMS}, got {name!r}")
    config_fn, spec_fn = resolve_system(name)
    return BenchSystem(name, spec_fn(), config_fn(), get_study(name))


def cycle_row(
    system: str, order: int, adaptive: bool, controller: Controller, stats: dict
) -> dict[str, Any]:
    """One entry of ``cycles``: which configuration, then its measurements.

    Parameters
    ----------
    system:
        The system's name.
    order:
        SAC's order.
    adaptive:
        Whether the controller estimates its parameters.
    controller:
        The controller timed (its SAC gives the horizon, sample and step).
    stats:
        What [`time_closed_loop`][asap.bench.timing.time_closed_loop] measured.
    """
    sac = controller.sac
    return {
        "system": system,
        "order": int(order),
        "adaptive": bool(adaptive),
        "horizon_s": float(sac.horizon),
        "horizon_steps": int(sac.settings.horizon_steps),
        "ts": float(sac.ts),
        "dt": float(sac.settings.dt),
        **stats,
    }


def measure_configurations(
    bench: BenchSystem,
    orders: Sequence[int] = (1, 2),
    adaptive: Sequence[bool] = (False, True),
    *,
    cycles: int = CYCLES,
    horizon: float | None = None,
    extra_compiler_options: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Time every ``(order, adaptive)`` configuration of ``bench``.

    Each is timed from the study's initial state with the true parameters, compiled
    with the study's XLA options and ``extra_compiler_options``. The plain cycle of an
    order replays the adaptive run of that order when both are timed.

    Parameters
    ----------
    bench:
        The system ([`load_system`][asap.bench.configurations.load_system]).
    orders:
        SAC orders.
    adaptive:
        Which of adaptive (``True``) and plain (``False``) to time.
    cycles:
        Timed cycles per configuration.
    horizon:
        The prediction horizon (s); default the study's.
    extra_compiler_options:
        XLA options added to the study's.
    progress:
        Called with a line saying what is being timed.

    Returns
    -------
    list of dict
        One [`cycle_row`][asap.bench.configurations.cycle_row] per configuration, with
        ``measurements`` (``"closed loop"`` or ``"replayed from the adaptive run"``) and
        ``compiler_options``.
    """
    config = bench.config if horizon is None else bench.config.replace(horizon=float(horizon))
    options = {**dict(config.runner.compiler_options), **dict(extra_compiler_options or {})}
    rows = []
    adaptive_runs: dict[int, list] = {}
    for order in orders:
        # adaptive first: the plain cycle replays it
        for adapt in sorted(adaptive, reverse=True):
            if progress is not None:
                progress(f"{bench.name}: order {order}, "
                         f"{'adaptive' if adapt else 'non-adaptive'}, "
                         f"T = {config.controller.horizon:g} s")
            controller = study_controller(bench.spec, config, order, adapt)
            # a plain cycle replays the adaptive run (its states and estimates), so
            # that the overhead compares the same work: different trajectories or
            # parameters would change which actions are searched and accepted
            visited: list = []
            replay = adaptive_runs.get(order) if not adapt else None
            stats = time_closed_loop(
                controller, bench.spec.plant, config.plant.x0, cycles,
                theta=bench.spec.theta_star, substeps=config.plant.substeps,
                compiler_options=options, position=bench.spec.position,
                record=visited if adapt else None, replay=replay,
            )
            if adapt:
                adaptive_runs[order] = visited
            stats["measurements"] = (
                "replayed from the adaptive run" if replay is not None else "closed loop"
            )
            stats["compiler_options"] = options
            rows.append(cycle_row(bench.name, order, adapt, controller, stats))
    return rows
