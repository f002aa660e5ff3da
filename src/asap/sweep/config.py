"""The sweep file: its keys, what each must be, and the ``[study]`` settings.

[`load_sweep_config`][asap.sweep.config.load_sweep_config] reads a TOML file and
[`parse_sweep_config`][asap.sweep.config.parse_sweep_config] checks a
parsed one into a [`SweepConfig`][asap.sweep.config.SweepConfig]; every refusal is a
[`SweepConfigError`][asap.sweep.config.SweepConfigError] that names the file and the key. The
``[study]`` table takes any setting of [`asap.studies.settings`][asap.studies.settings] by its field
name alone (``p0 = 5e4``), checked against the field's type, except those the sweep sets itself
([`SWEEP_OWNED`][asap.sweep.config.SWEEP_OWNED]).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asap._io import json_ready
from asap.adaptive import VARIANTS
from asap.studies.registry import UnknownStudyError, resolve_system
from asap.studies.settings import FIELDS, StudyConfig
from asap.studies.spec import StudySpec

DEFAULT_BATCH_SIZE = 16
"""Runs per batch: enough to amortise a batch's fixed costs on a CPU (the runs per second
measured at each batch size are in the documentation's design notes on sweeps) while
keeping the loss small when a batch fails."""

SWEEP_KEYS = {
    "name": "a string (a description)",
    "system": "a system name (e.g. \"glider\", \"fish\") or \"module:name\", or a list of them",
    "orders": "a list of SAC orders, 1 and/or 2",
    "variants": f"a list of variants among {list(VARIANTS)}",
    "zetas": "a list of numbers greater than -1 (relative initial parameter errors)",
    "uniform": "true or false (run the uniform errors, every parameter scaled by 1 + zeta)",
    "seeds": "a number N of mixed-sign patterns (seeds 0 .. N-1) or a list of seeds >= 0",
    "duration": "a positive number of seconds",
    "batch_size": "a positive integer",
    "rate_limits": "a list of positive input rates (units/s, input order) or a table by input",
    "study": "a table of study settings (asap.studies.settings fields), optionally per system",
}
"""The keys of a sweep file and what each must be."""

SWEEP_OWNED = ("study", "zetas", "seeds", "orders", "duration", "rate_limits", "workers",
               "chunks", "quick")
"""Study settings the sweep sets itself (not allowed in the ``[study]`` table)."""


class SweepConfigError(ValueError):
    """A sweep file (or the folder it is run in) is not usable; the message names the key."""


@dataclass(frozen=True)
class SweepConfig:
    """A parsed and validated sweep file (see [`SWEEP_KEYS`][asap.sweep.config.SWEEP_KEYS]).

    Attributes
    ----------
    systems:
        System references: a built-in parameter-error study's name (``"glider"``), or
        ``"pkg.mod:name"``, the module ``pkg.mod`` with ``name_config()`` and
        ``name_spec()``
        ([`asap.studies.registry.resolve_system`][asap.studies.registry.resolve_system]).
    orders, variants, zetas:
        The grid's SAC orders, variants and initial errors.
    uniform:
        Whether the uniform errors are run.
    seeds:
        The mixed-sign patterns that are run.
    duration:
        Length of every run (s); ``None``: the study's default.
    batch_size:
        Runs per batch (one task, one compiled program).
    rate_limits:
        Input rates (a sequence, or a mapping by input name), or ``None``.
    study:
        Study settings for every system, by field name.
    per_system:
        Study settings per system reference, by field name.
    name:
        A description.
    source:
        The TOML text (copied into the output folder).
    """

    systems: tuple[str, ...]
    orders: tuple[int, ...] = (2,)
    variants: tuple[str, ...] = VARIANTS
    zetas: tuple[float, ...] = ()
    uniform: bool = True
    seeds: tuple[int, ...] = ()
    duration: float | None = None
    batch_size: int = DEFAULT_BATCH_SIZE
    rate_limits: tuple[float, ...] | dict[str, float] | None = None
    study: dict[str, Any] = field(default_factory=dict)
    per_system: dict[str, dict[str, Any]] = field(default_factory=dict)
    name: str = ""
    source: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The configuration in JSON types (tuples as lists, infinities as ``None``),
        without the TOML text."""
        out = dataclasses.asdict(self)
        out.pop("source")
        return json_ready(out)


def system_factories(
    ref: str, *, where: str = "sweep"
) -> tuple[Callable[..., StudyConfig], Callable[[], StudySpec]]:
    """The ``(config factory, spec factory)`` of the system reference ``ref``.

    Parameters
    ----------
    ref:
        A built-in parameter-error study's name or ``"package.module:name"``.
    where:
        The sweep file, for the message.

    Raises
    ------
    SweepConfigError
        If ``ref`` names no parameter-error system (the message names ``where`` and the
        ``system`` key, and lists the built-in systems).
    """
    try:
        return resolve_system(ref)
    except UnknownStudyError as exc:
        raise SweepConfigError(f"{where}: 'system': {exc}") from exc


def load_sweep_config(path: str | os.PathLike) -> SweepConfig:
    """Read and validate a sweep file (TOML).

    Raises
    ------
    FileNotFoundError
        If there is no ``path``.
    SweepConfigError
        If ``path`` is a folder, not valid TOML, or not a valid sweep
        ([`parse_sweep_config`][asap.sweep.config.parse_sweep_config]).
    """
    path = Path(path)
    if path.is_dir():
        raise SweepConfigError(
            f"sweep file {str(path)!r} is a folder; give the sweep's TOML file (e.g. "
            "examples/sweep.toml)"
        )
    if not path.is_file():
        raise FileNotFoundError(f"sweep file {str(path)!r} does not exist")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SweepConfigError(f"{path}: not a text file (TOML is UTF-8): {exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepConfigError(f"{path}: not valid TOML: {exc}") from exc
    return parse_sweep_config(data, source=text, where=str(path))


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def parse_sweep_config(data: Mapping[str, Any], *, source: str = "",
                       where: str = "sweep file") -> SweepConfig:
    """Validate a sweep description (the parsed TOML) into a
    [`SweepConfig`][asap.sweep.config.SweepConfig].

    Parameters
    ----------
    data:
        The keys of [`SWEEP_KEYS`][asap.sweep.config.SWEEP_KEYS]; ``system`` is required.
    source:
        The TOML text, kept in the result (written into the output folder).
    where:
        The file's name, for the messages.

    Raises
    ------
    SweepConfigError
        Naming the key and what it must be.
    """
    if not isinstance(data, Mapping):
        raise SweepConfigError(f"{where}: expected a table of keys, got {type(data).__name__}")

    def bad(key: str, value) -> SweepConfigError:
        return SweepConfigError(f"{where}: '{key}' must be {SWEEP_KEYS[key]}, got {value!r}")

    unknown = sorted(set(data) - set(SWEEP_KEYS))
    if unknown:
        raise SweepConfigError(
            f"{where}: unknown key(s) {unknown}; the keys of a sweep file are "
            f"{sorted(SWEEP_KEYS)}"
        )
    if "system" not in data:
        raise SweepConfigError(f"{where}: 'system' is required: {SWEEP_KEYS['system']}")

    systems = data["system"]
    if isinstance(systems, str):
        systems = [systems]
    if (not isinstance(systems, list) or not systems
            or not all(isinstance(s, str) and s.strip() for s in systems)):
        raise bad("system", data["system"])
    if len(set(systems)) != len(systems):
        raise SweepConfigError(f"{where}: 'system' lists a system twice: {systems}")
    for ref in systems:
        system_factories(ref, where=where)

    orders = data.get("orders", [2])
    if _is_int(orders):
        orders = [orders]
    if (not isinstance(orders, list) or not orders or not all(_is_int(o) for o in orders)
            or any(o not in (1, 2) for o in orders) or len(set(orders)) != len(orders)):
        raise bad("orders", data.get("orders"))

    variants = data.get("variants", list(VARIANTS))
    if (not isinstance(variants, list) or not variants
            or any(v not in VARIANTS for v in variants) or len(set(variants)) != len(variants)):
        raise bad("variants", data.get("variants"))
    with_error = [v for v in variants if v != "oracle"]

    zetas = data.get("zetas", [])
    if (not isinstance(zetas, list) or not all(_is_number(z) for z in zetas)
            or any(not math.isfinite(z) or z <= -1.0 for z in zetas)
            or len(set(zetas)) != len(zetas)):
        raise bad("zetas", zetas)
    if with_error and not zetas:
        raise SweepConfigError(
            f"{where}: 'zetas' is required for the variants {with_error}: "
            f"{SWEEP_KEYS['zetas']}"
        )

    uniform = data.get("uniform", True)
    if not isinstance(uniform, bool):
        raise bad("uniform", uniform)

    seeds = data.get("seeds", 0)
    if _is_int(seeds) and seeds >= 0:
        seeds = list(range(seeds))
    elif not (isinstance(seeds, list) and all(_is_int(s) and s >= 0 for s in seeds)
              and len(set(seeds)) == len(seeds)):
        raise bad("seeds", seeds)
    if with_error and not uniform and not seeds:
        raise SweepConfigError(
            f"{where}: nothing to run for the variants {with_error}: 'uniform' is false "
            "and 'seeds' is empty (set uniform = true or give seeds)"
        )

    duration = data.get("duration")
    if duration is not None and (not _is_number(duration) or not math.isfinite(duration)
                                 or duration <= 0):
        raise bad("duration", duration)

    batch_size = data.get("batch_size", DEFAULT_BATCH_SIZE)
    if not _is_int(batch_size) or batch_size < 1:
        raise bad("batch_size", batch_size)

    rate_limits = data.get("rate_limits")
    if rate_limits is not None:
        values = list(rate_limits.values()) if isinstance(rate_limits, dict) else rate_limits
        if (not isinstance(values, list) or not values
                or not all(_is_number(r) and r > 0 for r in values)):
            raise bad("rate_limits", rate_limits)
        rate_limits = (
            {str(k): float(v) for k, v in rate_limits.items()} if isinstance(rate_limits, dict)
            else tuple(float(r) for r in rate_limits)
        )

    study = data.get("study", {})
    if not isinstance(study, dict):
        raise bad("study", study)
    common, per_system = {}, {}
    for key, value in study.items():
        if key in systems and isinstance(value, dict):
            per_system[key] = {k: _study_override(f"study.{key}.{k}", k, v, where)
                               for k, v in value.items()}
        else:
            common[key] = _study_override(f"study.{key}", key, value, where)

    name = data.get("name", "")
    if not isinstance(name, str):
        raise bad("name", name)

    return SweepConfig(
        systems=tuple(systems),
        orders=tuple(int(o) for o in orders),
        variants=tuple(variants),
        zetas=tuple(float(z) for z in zetas),
        uniform=uniform,
        seeds=tuple(int(s) for s in seeds),
        duration=None if duration is None else float(duration),
        batch_size=int(batch_size),
        rate_limits=rate_limits,
        study=common,
        per_system=per_system,
        name=name,
        source=source,
    )


_TYPE_WORDS = {
    "float": "a number",
    "int": "an integer",
    "str": "a string",
    "bool": "true or false",
    "tuple[float, ...]": "a list of numbers",
    "tuple[int, ...]": "a list of integers",
    "tuple[tuple[str, Any], ...]": "a table",
}
"""How a message names the type of a setting (the annotations of its field)."""


def _study_override(label: str, key: str, value, where: str):
    """One ``[study]`` entry, checked against the type of its settings field."""
    if key in SWEEP_OWNED:
        if key in SWEEP_KEYS and key != "study":
            raise SweepConfigError(
                f"{where}: '{label}' is a key of the sweep itself: set '{key}' at the top "
                "of the file"
            )
        raise SweepConfigError(f"{where}: '{label}' is set by the sweep and cannot be set")
    if key not in FIELDS:
        allowed = sorted(k for k in FIELDS if k not in SWEEP_OWNED)
        raise SweepConfigError(
            f"{where}: unknown study setting '{label}'; the settings are {allowed} "
            "(or a table named after one of the systems)"
        )
    # the settings module postpones its annotations, so each type is its source text
    annotation = str(FIELDS[key][1].type)
    options = [a.strip() for a in annotation.split("|")]
    for option in options:
        ok, converted = _convert(option, value)
        if ok:
            return converted
    expected = " or ".join(_TYPE_WORDS.get(o, o) for o in options if o != "None")
    raise SweepConfigError(f"{where}: '{label}' must be {expected}, got {value!r}")


def _convert(option: str, value) -> tuple[bool, Any]:
    """``(True, value as the field wants it)`` if ``value`` fits the type ``option``."""
    if option == "float":
        return (True, float(value)) if _is_number(value) else (False, None)
    if option == "int":
        return (True, value) if _is_int(value) else (False, None)
    if option == "str":
        return (True, value) if isinstance(value, str) else (False, None)
    if option == "bool":
        return (True, value) if isinstance(value, bool) else (False, None)
    if option == "tuple[float, ...]":
        if isinstance(value, list) and all(_is_number(v) for v in value):
            return True, tuple(float(v) for v in value)
        return False, None
    if option == "tuple[int, ...]":
        if isinstance(value, list) and all(_is_int(v) for v in value):
            return True, tuple(value)
        return False, None
    if option == "tuple[tuple[str, Any], ...]":
        return (True, tuple(value.items())) if isinstance(value, dict) else (False, None)
    if option == "None":
        return False, None
    return True, value  # a type this check does not know: the settings and SAC check it
