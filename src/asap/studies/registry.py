"""The studies, by name: what ``asap reproduce``, ``asap sweep`` and ``asap bench`` find.

A [`Study`][asap.studies.registry.Study] is a name, a ``run`` function that writes the study's
files, the command-line options it takes, and, for a parameter-error study, its ``config`` and
``spec`` factories (what a sweep varies and the benchmarks time).
[`get_study`][asap.studies.registry.get_study] finds a built-in study;
[`resolve_system`][asap.studies.registry.resolve_system] also finds a user's
own parameter-error system given as ``"package.module:name"`` (a module with ``<name>_config()`` and
``<name>_spec()``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from asap.studies import cart_pendulum, fish, glider
from asap.studies.settings import StudyConfig
from asap.studies.spec import StudySpec


class UnknownStudyError(ValueError):
    """A study or system reference that names nothing runnable."""


@dataclass(frozen=True)
class Study:
    """One reproducible study."""

    name: str
    """The name on the command line (``asap reproduce NAME``)."""
    summary: str
    """One line: what it reproduces."""
    run: Callable[..., Any]
    """``run(out_dir, *, progress, **options)``: runs the study, writes its files, and
    returns its summary (with ``markdown``, the text of ``summary.md``)."""
    options: tuple[str, ...]
    """The options ``run`` takes beyond ``progress``: a subset of ``quick``, ``seeds``,
    ``orders``, ``rate_limits``, ``configuration``, ``estimator`` and ``cost``."""
    config: Callable[..., StudyConfig] | None = None
    """The configuration factory of a parameter-error study (``None`` otherwise)."""
    spec: Callable[[], StudySpec] | None = None
    """The spec factory of a parameter-error study (``None`` otherwise)."""

    @property
    def parameter_error(self) -> bool:
        """Whether this is a parameter-error study (adaptive, non-adaptive, oracle)."""
        return self.config is not None and self.spec is not None


def _run_cart_pendulum(out_dir, *, progress: bool = True, orders=(1, 2)) -> dict[str, Any]:
    summary = cart_pendulum.run_cart_pendulum_study(out_dir, orders=orders, progress=progress)
    return {**summary, "markdown": cart_pendulum.markdown_summary(summary)}


STUDIES: dict[str, Study] = {
    study.name: study
    for study in (
        Study(
            "cart-pendulum",
            "the cart-pendulum swing-up of the SAC literature, first and second order",
            _run_cart_pendulum,
            options=("orders",),
        ),
        Study(
            "glider",
            "the gliding robotic fish, the paper's Figs. 3 and 4",
            glider.run_glider_study,
            options=("quick", "seeds", "orders", "rate_limits", "configuration", "estimator"),
            config=glider.glider_config,
            spec=glider.glider_spec,
        ),
        Study(
            "fish",
            "the tail-actuated robotic fish, the paper's Figs. 5 and 6",
            fish.run_fish_study,
            options=("quick", "seeds", "orders", "estimator", "cost"),
            config=fish.fish_config,
            spec=fish.fish_spec,
        ),
    )
}
"""The built-in studies, by name."""


def get_study(name: str) -> Study:
    """The built-in study called ``name`` (``-`` and ``_`` are the same).

    Raises
    ------
    UnknownStudyError
        If there is none (the message lists them).
    """
    key = name.replace("_", "-")
    if key not in STUDIES:
        raise UnknownStudyError(f"no study {name!r}; the studies are {sorted(STUDIES)}")
    return STUDIES[key]


def parameter_error_studies() -> list[str]:
    """The names of the built-in parameter-error studies (what a sweep can run)."""
    return sorted(name for name, study in STUDIES.items() if study.parameter_error)


def resolve_system(
    ref: str,
) -> tuple[Callable[..., StudyConfig], Callable[[], StudySpec]]:
    """The ``(config factory, spec factory)`` of a parameter-error system.

    ``ref`` is a built-in study's name or ``"package.module:name"``, a module with
    ``<name>_config()`` and ``<name>_spec()``.

    Raises
    ------
    UnknownStudyError
        If ``ref`` names no parameter-error system (the message says what exists).
    """
    if ":" not in ref:
        study = STUDIES.get(ref.replace("_", "-"))
        if study is None or not study.parameter_error:
            why = "has no parameter-error study" if study is not None else "is no study"
            raise UnknownStudyError(
                f"{ref!r} {why}; the built-in systems are {parameter_error_studies()}, or "
                "give \"module:name\""
            )
        return study.config, study.spec
    module_name, name = ref.split(":", 1)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and not module_name.startswith(exc.name):
            raise  # the module exists but needs something missing: say that
        raise UnknownStudyError(
            f"{ref!r}: no module {module_name!r}; the built-in systems are "
            f"{parameter_error_studies()}, or give \"module:name\""
        ) from exc
    config_fn = getattr(module, f"{name}_config", None)
    spec_fn = getattr(module, f"{name}_spec", None)
    if not callable(config_fn) or not callable(spec_fn):
        raise UnknownStudyError(
            f"{ref!r}: {module_name} has no {name}_config() and {name}_spec() (a "
            f"parameter-error system needs both); the built-in systems are "
            f"{parameter_error_studies()}"
        )
    return config_fn, spec_fn
