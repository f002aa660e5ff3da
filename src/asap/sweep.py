"""Batched parameter-error sweeps: ``asap sweep CONFIG --out DIR``.

A sweep is a grid of closed-loop runs of a parameter-error study (the glider's, the
fish's, or any module with the studies' ``<name>_config()`` / ``<name>_spec()``):
systems x SAC orders x variants (adaptive, non-adaptive, oracle) x initial errors
(``zeta``, uniform and mixed-sign patterns per seed), described by a TOML file.

How it runs:

* The grid is the studies' own: :func:`~asap.studies.common.make_cases` builds the
  cases, :func:`~asap.studies.common.run_order` simulates a batch of them with
  :func:`~asap.simulate_batch` (``jax.vmap``: one compiled program for every run of a
  batch), :func:`~asap.studies.common.run_metrics` measures each run.
* Runs are cut into batches of ``batch_size`` runs of one system and SAC order. The
  last batch is padded with copies of its last run (dropped afterwards) so that every
  batch has the same shapes: a worker process traces and compiles the closed loop once
  per system and order and reuses it for all its later batches (``programs`` of
  :func:`~asap.simulate_batch`); JAX's persistent compilation cache also spares the
  other processes most of the compile time.
* Batches are tasks of a Dask cluster (``dask.distributed``): a
  :class:`~distributed.LocalCluster` of worker processes by default, an existing
  scheduler with ``scheduler=``, or this process alone with ``workers=0``.
* Results are written as each batch comes back, one file per run,
  ``DIR/runs/<run_id>.json``, atomically. A sweep started again in the same DIR skips
  every run that has its file; the aggregate files (``metrics.json``, ``metrics.csv``,
  in the studies' format) are rebuilt from the run files at the end, and also when the
  sweep is interrupted.
* A batch that raises (or whose worker dies) records each of its runs as failed with
  the error; a run that stopped on a non-finite state or control is recorded as failed
  with the time it stopped (its metrics still describe the frozen run). The other
  batches go on. Failed runs count as done; ``retry_failed=True`` runs them again.

The run id (``glider-sac2-adaptive-z+0.5-seed3``) names what varies in the grid; what
does not (duration, horizon, weights, rate limits, ...) is fingerprinted per system in
``DIR/settings.json``, and a sweep with other settings is refused in that DIR rather
than mixing or overwriting results.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import json
import math
import os
import pkgutil
import socket
import threading
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asap._io import write_json, write_text
from asap.simulation import as_rate_limits
from asap.studies.common import (
    DEFAULT_CACHE_DIR,
    VARIANTS,
    Case,
    StudyConfig,
    StudySpec,
    clean_rows,
    enable_compilation_cache,
    machine_info,
    make_cases,
    run_metrics,
    run_order,
    write_csv,
)

DEFAULT_BATCH_SIZE = 16
"""Runs per batch: enough to amortise a batch's fixed costs on a CPU (see the README's
measured runs per second) while keeping the loss small when a batch fails."""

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
    "study": "a table of study settings (fields of StudyConfig), optionally per system",
}
"""The keys of a sweep file and what each must be."""

SWEEP_OWNED = ("study", "zetas", "seeds", "orders", "duration", "rate_limits", "workers",
               "chunks", "quick")
"""StudyConfig fields the sweep sets itself (not allowed in the ``[study]`` table)."""

GRID_FIELDS = ("zetas", "seeds", "orders", "chunks", "workers", "quick")
"""StudyConfig fields that do not change a run's result given its run id (left out of
the settings fingerprint, so that a grid can be extended in the same DIR)."""

METRIC_KEYS = ("rmse_position_m", "rmse_position_after_100s_m", "max_position_error_m",
               "final_param_rel_error", "diverged", "cycle_ms_median")
"""The study metrics a failed run carries as ``null`` (it has none)."""

ERROR_LIMIT = 2000
"""Characters of an error message kept in a run's record."""


class SweepConfigError(ValueError):
    """A sweep file (or the DIR it is run in) is not usable; the message names the key."""


# ---------------------------------------------------------------------- the sweep file
@dataclass(frozen=True)
class SweepConfig:
    """A parsed and validated sweep file (see :data:`SWEEP_KEYS`).

    Attributes
    ----------
    systems:
        System references: ``"glider"`` is ``asap.studies.glider`` with
        ``glider_config()`` and ``glider_spec()``; ``"pkg.mod:name"`` is ``pkg.mod``
        with ``name_config()`` and ``name_spec()``.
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
        StudyConfig overrides for every system.
    per_system:
        StudyConfig overrides per system reference.
    name:
        A description.
    source:
        The TOML text (copied into DIR).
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
        """JSON-ready (tuples as lists, infinities as ``None``)."""
        out = dataclasses.asdict(self)
        out.pop("source")
        return _jsonable(out)


def _jsonable(value):
    """Tuples as lists and non-finite floats as ``None``, recursively."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def load_sweep_config(path: str | os.PathLike) -> SweepConfig:
    """Read and validate a sweep file (TOML)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sweep file {str(path)!r} does not exist")
    text = path.read_text()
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
    """Validate a sweep description (the parsed TOML) into a :class:`SweepConfig`.

    Raises :class:`SweepConfigError` naming the key and what it must be.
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
        resolve_system(ref, where=where)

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


_STUDY_FIELDS = {f.name: f for f in dataclasses.fields(StudyConfig)}
_TYPE_WORDS = {
    "float": "a number",
    "int": "an integer",
    "str": "a string",
    "bool": "true or false",
    "tuple[float, ...]": "a list of numbers",
    "tuple[int, ...]": "a list of integers",
    "tuple[tuple[str, Any], ...]": "a table",
}


def _study_override(label: str, key: str, value, where: str):
    """One ``[study]`` entry, checked against the StudyConfig field's type."""
    if key in SWEEP_OWNED:
        if key in SWEEP_KEYS and key != "study":
            raise SweepConfigError(
                f"{where}: '{label}' is a key of the sweep itself: set '{key}' at the top "
                "of the file"
            )
        raise SweepConfigError(f"{where}: '{label}' is set by the sweep and cannot be set")
    if key not in _STUDY_FIELDS:
        allowed = sorted(k for k in _STUDY_FIELDS if k not in SWEEP_OWNED)
        raise SweepConfigError(
            f"{where}: unknown study setting '{label}'; the settings are {allowed} "
            "(or a table named after one of the systems)"
        )
    annotation = str(_STUDY_FIELDS[key].type)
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
    return True, value  # a type this check does not know: StudyConfig and SAC check it


# ---------------------------------------------------------------------- systems
def _split_ref(ref: str) -> tuple[str, str]:
    if ":" in ref:
        module, name = ref.split(":", 1)
        return module, name
    name = ref.replace("-", "_")
    return f"asap.studies.{name}", name


def available_systems() -> list[str]:
    """The built-in studies a sweep can run (``asap.studies.<name>`` with
    ``<name>_config`` and ``<name>_spec``)."""
    import asap.studies as studies

    names = []
    for info in pkgutil.iter_modules(studies.__path__):
        if info.name == "common":
            continue
        try:
            module = importlib.import_module(f"asap.studies.{info.name}")
        except Exception:  # noqa: BLE001 - a study being written may not import yet
            continue
        if hasattr(module, f"{info.name}_config") and hasattr(module, f"{info.name}_spec"):
            names.append(info.name)
    return sorted(names)


def resolve_system(
    ref: str, *, where: str = "sweep"
) -> tuple[Callable[..., StudyConfig], Callable[[], StudySpec]]:
    """The ``(config factory, spec factory)`` of a system reference."""
    module_name, name = _split_ref(ref)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and not module_name.startswith(exc.name):
            raise  # the module exists but needs something missing: say that
        raise SweepConfigError(
            f"{where}: 'system' {ref!r}: no module {module_name!r}; the built-in systems "
            f"are {available_systems()}, or give \"module:name\""
        ) from exc
    config_fn = getattr(module, f"{name}_config", None)
    spec_fn = getattr(module, f"{name}_spec", None)
    if not callable(config_fn) or not callable(spec_fn):
        raise SweepConfigError(
            f"{where}: 'system' {ref!r}: {module_name} has no {name}_config() and "
            f"{name}_spec() (a sweep runs parameter-error studies); the built-in systems "
            f"are {available_systems()}"
        )
    return config_fn, spec_fn


@functools.cache
def _spec(ref: str) -> StudySpec:
    """One StudySpec per system and process (building one traces nothing)."""
    return resolve_system(ref)[1]()


def study_config(sweep: SweepConfig, ref: str, spec: StudySpec | None = None) -> StudyConfig:
    """The StudyConfig of one system of the sweep (the study's settings, the sweep's
    grid, its duration and rate limits, and the ``[study]`` overrides)."""
    config_fn, _ = resolve_system(ref)
    spec = _spec(ref) if spec is None else spec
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
        return dataclasses.replace(config, rate_limits=rates, workers=1, chunks=1, **overrides)
    except (ValueError, TypeError) as exc:
        raise SweepConfigError(f"sweep: system {ref!r}: {exc}") from exc


def settings_of(spec: StudySpec, config: StudyConfig) -> dict[str, Any]:
    """What a run's result depends on beyond its run id (the fingerprint's content)."""
    settings = {k: v for k, v in config.to_dict().items() if k not in GRID_FIELDS}
    settings["system"] = spec.name
    settings["theta_star"] = [float(v) for v in spec.theta_star]
    return settings


def settings_id(settings: Mapping[str, Any]) -> str:
    text = json.dumps(settings, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Run:
    """One run of the grid."""

    run_id: str
    system: str  # the system reference of the sweep file
    order: int
    case: Case


def run_id(system: str, order: int, case: Case) -> str:
    """Stable id of a run: what varies in the grid, nothing else (file-name safe)."""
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
        keep.append(case)
    return [Run(run_id(spec.name, order, c), ref, order, c)
            for order in config.orders for c in keep]


@dataclass(frozen=True)
class Plan:
    """Everything the client knows about a sweep before running it."""

    sweep: SweepConfig
    specs: dict[str, StudySpec]
    configs: dict[str, StudyConfig]
    settings: dict[str, dict[str, Any]]
    settings_ids: dict[str, str]
    runs: list[Run]


def plan_sweep(sweep: SweepConfig) -> Plan:
    """Build the configuration of every system and the runs of the grid."""
    specs, configs, settings, ids, runs = {}, {}, {}, {}, []
    names: dict[str, str] = {}
    for ref in sweep.systems:
        spec = _spec(ref)
        if spec.name in names:
            raise SweepConfigError(
                f"sweep: systems {names[spec.name]!r} and {ref!r} are both named "
                f"{spec.name!r}; their run ids would collide"
            )
        names[spec.name] = ref
        config = study_config(sweep, ref, spec)
        specs[ref], configs[ref] = spec, config
        settings[ref] = settings_of(spec, config)
        ids[ref] = settings_id(settings[ref])
        runs += grid_runs(sweep, ref, spec, config)
    return Plan(sweep, specs, configs, settings, ids, runs)


# ---------------------------------------------------------------------- one batch
@dataclass(frozen=True)
class BatchTask:
    """One task: runs of one system and order, simulated as one batch of ``size`` runs
    (the last padded with copies of its last run)."""

    batch_id: str
    system: str
    settings_id: str
    config: StudyConfig
    order: int
    runs: tuple[Run, ...]
    size: int
    cache_dir: str | None = None


_PROGRAMS: dict[tuple, dict] = {}
"""Compiled closed loops of this process, per (system, settings, order): a worker
compiles once and reuses the program for every later batch of that kind."""
_PROGRAMS_LOCK = threading.Lock()


def run_batch(task: BatchTask) -> dict[str, Any]:
    """Simulate one batch and measure its runs (what a worker does).

    Returns ``rows`` (one per run of the task, with ``status`` and ``error``) and
    ``timing``. Exceptions propagate: the caller records the batch's runs as failed.
    """
    enable_compilation_cache(task.cache_dir)
    spec = _spec(task.system)
    mine = settings_id(settings_of(spec, task.config))
    if mine != task.settings_id:
        # another asap (or another model) on this worker would give other results
        raise RuntimeError(
            f"this worker's {task.system!r} has other settings ({mine}) than the sweep's "
            f"({task.settings_id}): is the same asap installed on every machine?"
        )
    with _PROGRAMS_LOCK:
        programs = _PROGRAMS.setdefault((task.system, task.settings_id, task.order), {})
    cases = [r.case for r in task.runs]
    cases += [cases[-1]] * (task.size - len(cases))
    start = time.perf_counter()
    record = run_order(spec, task.config, task.order, cases, cache=programs)
    simulated = time.perf_counter() - start
    rows = []
    for run, result in zip(task.runs, record.results, strict=False):
        row = {"run_id": run.run_id,
               **run_metrics(spec, task.config, run.case, result, task.order)}
        row["status"], row["error"] = "ok", None
        if result.diverged:
            row["status"] = "failed"
            row["error"] = (
                f"non-finite state or control at t = {result.meta.get('diverged_at')} s "
                "(the run was frozen there; its metrics cover the frozen run)"
            )
        rows.append(row)
    meta = record.results[0].meta
    timing = {
        "batch_id": task.batch_id,
        "system": task.system,
        "controller": f"sac{task.order}",
        "runs": len(task.runs),
        "size": task.size,
        "cycles_per_run": int(record.results[0].control.shape[0]),
        "wall_s": time.perf_counter() - start,
        "simulate_batch_s": simulated,
        "compile_s": meta.get("batch_compile_s"),
        "program_reused": meta.get("batch_program_reused"),
        "simulate_s": record.run_s,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    }
    return {"rows": clean_rows(rows), "timing": timing}


def failed_rows(task: BatchTask, spec: StudySpec, exc: BaseException) -> list[dict]:
    """The rows of a batch that raised: every run failed, with the error."""
    message = f"{type(exc).__name__}: {exc}"
    if len(message) > ERROR_LIMIT:
        message = message[:ERROR_LIMIT] + " ..."
    rows = []
    for run in task.runs:
        c = run.case
        rows.append({
            "run_id": run.run_id, "system": spec.name, "controller": f"sac{task.order}",
            "variant": c.variant, "zeta": c.zeta, "seed": c.seed, "pattern": c.pattern,
            **dict.fromkeys(METRIC_KEYS),
            "status": "failed", "error": message,
        })
    return rows


def make_batches(plan: Plan, pending: Sequence[Run], batch_size: int,
                 cache_dir: str | None) -> list[BatchTask]:
    """Cut the pending runs into tasks of one system and order each.

    The ``N`` runs of a system and order go into ``n = ceil(N / batch_size)`` batches of
    one size, ``ceil(N / n)`` (at most ``batch_size``), the last padded with copies of
    its last run: one compiled program for all of them, and fewer than ``n`` padded
    runs (a second program for a smaller last batch would cost a compilation).
    """
    tasks = []
    for ref in plan.sweep.systems:
        for order in plan.sweep.orders:
            runs = [r for r in pending if r.system == ref and r.order == order]
            if not runs:
                continue
            n = -(-len(runs) // batch_size)
            size = -(-len(runs) // n)
            for b in range(n):
                tasks.append(BatchTask(
                    batch_id=f"{plan.specs[ref].name}-sac{order}-{b:05d}",
                    system=ref, settings_id=plan.settings_ids[ref], config=plan.configs[ref],
                    order=order, runs=tuple(runs[b * size : (b + 1) * size]), size=size,
                    cache_dir=cache_dir,
                ))
    return tasks


# ---------------------------------------------------------------------- the folder
def _run_path(out: Path, rid: str) -> Path:
    return out / "runs" / f"{rid}.json"


def check_settings(out: Path, plan: Plan) -> None:
    """Refuse a DIR whose runs were made with other settings; record new systems."""
    path = out / "settings.json"
    stored: dict[str, Any] = {}
    if path.is_file():
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise SweepConfigError(f"{path} is not valid JSON ({exc}); it records the "
                                   "settings of the runs in this folder") from exc
    changed = False
    for ref, settings in plan.settings.items():
        name = plan.specs[ref].name
        old = stored.get(name)
        if old is None:
            stored[name] = {"settings_id": plan.settings_ids[ref], "settings": settings}
            changed = True
            continue
        if old.get("settings_id") != plan.settings_ids[ref]:
            before = old.get("settings", {})
            diff = [
                f"{k}: {before.get(k)!r} -> {settings.get(k)!r}"
                for k in sorted(set(before) | set(settings))
                if before.get(k) != settings.get(k)
            ]
            raise SweepConfigError(
                f"{out} holds {name} runs made with other settings "
                f"({'; '.join(diff) or 'a different fingerprint'}); a resumed sweep must "
                "have the same settings (only the grid may grow): use another --out"
            )
    if changed:
        write_json(path, stored)


def load_done(out: Path, plan: Plan, *, retry_failed: bool = False) -> dict[str, dict]:
    """The rows of the runs of the grid that already have a result file."""
    done = {}
    for run in plan.runs:
        path = _run_path(out, run.run_id)
        if not path.is_file():
            continue
        try:
            record = json.loads(path.read_text())
            row = record["row"]
            sid = record["settings_id"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            # written atomically, so only a hand edit gets here: do not guess
            raise SweepConfigError(
                f"{path} is not a run record ({exc}); delete it to run {run.run_id} again"
            ) from exc
        if sid != plan.settings_ids[run.system]:
            raise SweepConfigError(
                f"{path} was made with other settings ({sid}) than this sweep's "
                f"({plan.settings_ids[run.system]}); use another --out"
            )
        if retry_failed and row.get("status") == "failed":
            continue
        done[run.run_id] = row
    return done


def write_run(out: Path, row: dict, sid: str) -> None:
    write_json(_run_path(out, row["run_id"]), {"run_id": row["run_id"], "settings_id": sid,
                                               "row": row})


def write_config(out: Path, plan: Plan) -> None:
    """The sweep file, and the settings of every system and run (``config.json``)."""
    if plan.sweep.source:
        write_text(out / "sweep.toml", plan.sweep.source)
    systems = {}
    for ref, config in plan.configs.items():
        spec = plan.specs[ref]
        d = config.to_dict()
        d["theta_star"] = dict(zip(spec.plant.param_names, map(float, spec.theta_star),
                                   strict=True))
        d["input_bounds"] = {
            n: [float(lo), float(hi)]
            for n, lo, hi in zip(spec.plant.input_names, spec.plant.lower, spec.plant.upper,
                                 strict=True)
        }
        d["settings_id"] = plan.settings_ids[ref]
        systems[spec.name] = d
    write_json(out / "config.json", {
        "sweep": plan.sweep.to_dict(),
        "systems": systems,
        "runs": [
            {"run_id": r.run_id, "system": plan.specs[r.system].name,
             "controller": f"sac{r.order}", "variant": r.case.variant, "zeta": r.case.zeta,
             "seed": r.case.seed, "pattern": r.case.pattern,
             "theta0": [float(v) for v in r.case.theta0]}
            for r in plan.runs
        ],
    })


# ---------------------------------------------------------------------- running
def default_workers(batches: int) -> int:
    """Worker processes of the local cluster: one per core (each XLA program runs on
    about one core), at most 4 (each process traces and compiles its own programs) and
    no more than there are batches."""
    return max(1, min(os.cpu_count() or 1, 4, batches))


def _in_process(tasks: Sequence[BatchTask]) -> Iterator[tuple[BatchTask, Any]]:
    for task in tasks:
        try:
            yield task, run_batch(task)
        except Exception as exc:  # noqa: BLE001 - recorded as the batch's failure
            yield task, exc


def _on_cluster(client, tasks: Sequence[BatchTask]) -> Iterator[tuple[BatchTask, Any]]:
    from dask.distributed import as_completed

    token = uuid.uuid4().hex[:8]  # a rerun must not pick up an old sweep's results
    futures = {
        client.submit(run_batch, task, key=f"asap-sweep-{task.batch_id}-{token}", pure=False):
        task
        for task in tasks
    }
    try:
        for future in as_completed(futures):
            task = futures[future]
            try:
                yield task, future.result()
            except Exception as exc:  # noqa: BLE001 - incl. KilledWorker: the batch failed
                yield task, exc
    finally:
        # interrupted: do not leave batches running on a cluster that outlives us
        running = [f for f in futures if not f.done()]
        if running:
            client.cancel(running)


def run_sweep(
    sweep: SweepConfig | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    client=None,
    processes: bool = True,
    progress: bool = True,
    retry_failed: bool = False,
    cache_dir: str | os.PathLike | None = DEFAULT_CACHE_DIR,
    command: str | None = None,
) -> dict[str, Any]:
    """Run the sweep ``sweep`` (a :class:`SweepConfig` or a TOML path) into ``out_dir``.

    Parameters
    ----------
    workers:
        Worker processes of the local Dask cluster (default :func:`default_workers`);
        ``0`` runs every batch in this process, without Dask.
    scheduler:
        Address of a running Dask scheduler (``tcp://host:8786``) to use instead.
    client:
        A ``dask.distributed.Client`` to use instead (the caller closes it).
    processes:
        Whether the local cluster's workers are processes (``False``: threads of this
        process, light, for tests).
    progress:
        A progress bar over the runs.
    retry_failed:
        Run again the runs recorded as failed.
    cache_dir:
        JAX's persistent compilation cache on every worker (``None``: none).
    command:
        The command line, recorded in ``sweep.json``.

    Returns
    -------
    dict
        ``runs`` (the rows of ``metrics.json``), ``total``, ``ok``, ``failed``,
        ``computed`` (runs simulated by this call), ``skipped`` (found done),
        ``complete``, ``wall_s``, ``runs_per_s`` and ``batches`` (timing per batch).
    """
    start = time.perf_counter()
    if not isinstance(sweep, SweepConfig):
        sweep = load_sweep_config(sweep)
    if workers is not None and (not _is_int(workers) or workers < 0):
        raise ValueError(f"workers must be a non-negative integer, got {workers!r}")
    if scheduler is not None and client is not None:
        raise ValueError("give scheduler or client, not both")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a folder")
    plan = plan_sweep(sweep)
    out.mkdir(parents=True, exist_ok=True)
    check_settings(out, plan)
    write_config(out, plan)
    done = load_done(out, plan, retry_failed=retry_failed)
    skipped = len(done)
    pending = [r for r in plan.runs if r.run_id not in done]
    cache = None if cache_dir is None else str(cache_dir)
    tasks = make_batches(plan, pending, sweep.batch_size, cache)
    n_workers = default_workers(len(tasks)) if workers is None else workers

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(plan.runs), initial=skipped, desc="sweep", unit="run",
                   dynamic_ncols=True)
    timings: list[dict] = []
    computed = 0
    own: list = []  # cluster objects this call started and must close
    where = "this process" if tasks else "nothing to run"
    try:
        if tasks:
            if client is None and (scheduler is not None or n_workers > 0):
                from dask.distributed import Client, LocalCluster

                if scheduler is not None:
                    client = Client(scheduler)
                    where = f"scheduler {scheduler}"
                else:
                    cluster = LocalCluster(
                        n_workers=n_workers, threads_per_worker=1, processes=processes,
                        dashboard_address=None, silence_logs=40,  # logging.ERROR
                    )
                    own.append(cluster)
                    client = Client(cluster)
                    where = f"local cluster of {n_workers} worker " + (
                        "processes" if processes else "threads")
                own.insert(0, client)
            elif client is not None:
                address = getattr(getattr(client, "scheduler", None), "address", None)
                where = f"the client's cluster {address}"
            stream = _in_process(tasks) if client is None else _on_cluster(client, tasks)
            try:
                for task, outcome in stream:
                    if isinstance(outcome, BaseException):
                        rows = failed_rows(task, plan.specs[task.system], outcome)
                        timings.append({"batch_id": task.batch_id, "runs": len(task.runs),
                                        "failed": rows[0]["error"]})
                    else:
                        rows, timing = outcome["rows"], outcome["timing"]
                        timings.append(timing)
                    for row in rows:
                        write_run(out, row, task.settings_id)
                        done[row["run_id"]] = row
                    computed += len(rows)
                    if bar is not None:
                        bar.update(len(rows))
                        failed = sum(1 for r in done.values() if r.get("status") == "failed")
                        if failed:
                            bar.set_postfix_str(f"{failed} failed")
            finally:
                stream.close()  # cancels what is still running on a cluster
    finally:
        if bar is not None:
            bar.close()
        for thing in own:
            try:
                thing.close()
            except Exception:  # noqa: BLE001 - closing must not hide the real error
                pass
        # also when interrupted: the aggregate holds every run done so far
        summary = _aggregate(out, plan, done, skipped, computed, timings, start, where,
                             command)
    return summary


def _aggregate(out: Path, plan: Plan, done: dict[str, dict], skipped: int, computed: int,
               timings: list[dict], start: float, where: str, command: str | None) -> dict:
    """Write ``metrics.json``, ``metrics.csv`` and ``sweep.json`` from the done runs."""
    rows = [done[r.run_id] for r in plan.runs if r.run_id in done]
    failed = [r for r in rows if r.get("status") == "failed"]
    wall = time.perf_counter() - start
    compute_s = sum(t.get("wall_s", 0.0) for t in timings)
    status = {
        "name": plan.sweep.name,
        "command": command,
        "total": len(plan.runs),
        "done": len(rows),
        "ok": len(rows) - len(failed),
        "failed": len(failed),
        "pending": len(plan.runs) - len(rows),
        "complete": len(rows) == len(plan.runs),
        "computed": computed,
        "skipped": skipped,
        "batch_size": plan.sweep.batch_size,
        "where": where,
        "wall_s": wall,
        "runs_per_s": computed / wall if computed and wall > 0 else None,
        "failed_runs": [{"run_id": r["run_id"], "error": r.get("error")} for r in failed],
        "batches": timings,
        "batch_wall_s_total": compute_s,
        "machine": machine_info(),
    }
    write_json(out / "metrics.json", rows)
    write_csv(out / "metrics.csv", rows)
    write_json(out / "sweep.json", status)
    return {**status, "runs": rows}


def summary_text(summary: Mapping[str, Any], out: str | os.PathLike) -> str:
    """A few lines for the terminal."""
    lines = [
        f"{summary['done']} of {summary['total']} runs done: {summary['ok']} ok, "
        f"{summary['failed']} failed ({summary['computed']} computed now, "
        f"{summary['skipped']} found done) in {summary['wall_s']:.1f} s on {summary['where']}"
        + (f", {summary['runs_per_s']:.2f} runs/s" if summary["runs_per_s"] else ""),
    ]
    for r in summary["failed_runs"][:10]:
        lines.append(f"  failed {r['run_id']}: {r['error']}")
    if len(summary["failed_runs"]) > 10:
        lines.append(f"  ... and {len(summary['failed_runs']) - 10} more (metrics.json)")
    lines.append(f"results written to {out}")
    return "\n".join(lines)


__all__ = [
    "BatchTask",
    "Run",
    "SweepConfig",
    "SweepConfigError",
    "load_sweep_config",
    "parse_sweep_config",
    "run_batch",
    "run_sweep",
]
