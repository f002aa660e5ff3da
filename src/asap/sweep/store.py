"""A sweep's output folder: the run files, the settings they were made with, the aggregate.

Each run is a file, ``DIR/runs/<run_id>.json`` ([`write_run`][asap.sweep.store.write_run]), written
atomically as its batch comes back: a sweep started again in the same folder skips every run that
has its file ([`load_done`][asap.sweep.store.load_done]). A run file that cannot be read as a run
record (cut short, garbled, hand edited) is not counted done: its run is computed again, replacing
it, and the summary names it. ``DIR/settings.json`` records, per system, the
fingerprint of the settings its runs were made with
([`check_settings`][asap.sweep.store.check_settings]): a sweep
with other settings is refused in that folder rather than mixing or overwriting
results, and so is a run file of the grid made with other settings than the folder's.
All of this is read and checked before the sweep writes anything. ``DIR/config.json``
and ``DIR/sweep.toml`` say what the last sweep ran
([`write_config`][asap.sweep.store.write_config]);
``metrics.json``, ``metrics.csv`` (in the studies' format) and ``sweep.json`` (the last
sweep's status) are rebuilt from the run files
([`write_aggregate`][asap.sweep.store.write_aggregate]): the runs of
the sweep's grid, then those of earlier grids made with the same settings
([`earlier_runs`][asap.sweep.store.earlier_runs]), so that a smaller grid run in the folder does not
hide the runs of a larger one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from asap._io import check_output_dir, write_json, write_text
from asap.studies.report import write_csv
from asap.sweep.config import SweepConfigError
from asap.sweep.grid import SweepPlan


def run_path(out: str | os.PathLike, rid: str) -> Path:
    """The file of the run ``rid`` in the output folder ``out``."""
    return Path(out) / "runs" / f"{rid}.json"


def check_output_folder(out: str | os.PathLike) -> Path:
    """``out`` as a path, if it is a writable folder or can be made one; makes nothing.

    Raises
    ------
    SweepConfigError
        If ``out`` or the nearest of its parents that exists is not a folder, or no file
        can be made in it (the message names it; `asap._io.check_output_dir`).
    """
    try:
        return check_output_dir(out, "output folder")
    except ValueError as exc:
        raise SweepConfigError(f"{exc} (give a new folder or the folder of a sweep to "
                               "resume)") from exc


SETTINGS_HELP = (
    "it records, per system, the fingerprint of the settings the runs in this folder were "
    "made with; restore it, or delete it to have it written again from this sweep's "
    "settings (run files made with other settings are then refused one by one)"
)
"""What ``settings.json`` is for, and what to do when it cannot be read."""


def _read_settings(out: Path) -> dict[str, Any]:
    """The content of ``out/settings.json`` (``{}`` if there is none), checked.

    Raises
    ------
    SweepConfigError
        If the file cannot be read, is not JSON, or is not a table of systems each with
        a ``settings_id`` string (the message names the file).
    """
    path = out / "settings.json"
    if not path.is_file():
        return {}
    try:
        stored = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:  # ValueError: also bytes that are not UTF-8
        message = f"{path} cannot be read as JSON ({exc}); {SETTINGS_HELP}"
        raise SweepConfigError(message) from exc
    bad = None
    if not isinstance(stored, dict):
        bad = f"a JSON {type(stored).__name__}, not a table of systems"
    else:
        for name, entry in stored.items():
            if not (isinstance(entry, dict) and isinstance(entry.get("settings_id"), str)):
                bad = f"its entry {name!r} has no settings_id"
                break
    if bad:
        raise SweepConfigError(f"{path} is not a sweep's settings record ({bad}); "
                               f"{SETTINGS_HELP}")
    return stored


def check_settings(out: Path, plan: SweepPlan) -> dict[str, Any] | None:
    """Refuse a folder whose runs were made with other settings; writes nothing.

    Returns
    -------
    dict or None
        The content ``settings.json`` must have for this sweep (the folder's, with the
        plan's new systems added: [`write_settings`][asap.sweep.store.write_settings]), or ``None``
        if it has it.

    Raises
    ------
    SweepConfigError
        If ``out`` holds runs of one of the plan's systems made with other settings
        (the message lists the settings that differ), or ``settings.json`` cannot be
        read.
    """
    stored = _read_settings(out)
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
            before = before if isinstance(before, dict) else {}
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
    return stored if changed else None


def write_settings(out: Path, stored: dict[str, Any]) -> None:
    """Write ``settings.json`` (what [`check_settings`][asap.sweep.store.check_settings]
    returned)."""
    write_json(out / "settings.json", stored)


def read_run_record(path: Path) -> tuple[dict[str, Any], str]:
    """The row and the settings fingerprint of the run file ``path``.

    Raises
    ------
    ValueError
        If the file cannot be read, is not JSON, or is not a run record: a table with a
        ``settings_id`` string and a ``row`` table whose ``run_id``, ``system`` and
        ``status`` are strings (the message says what is wrong, not which file).
    """
    try:
        record = json.loads(path.read_bytes())
    except OSError as exc:
        raise ValueError(f"cannot be read: {exc.strerror or exc}") from exc
    except ValueError as exc:  # also bytes that are not UTF-8
        raise ValueError(f"not JSON: {exc}") from exc
    if not isinstance(record, dict):
        raise ValueError(f"a JSON {type(record).__name__}, not a run record")
    row, sid = record.get("row"), record.get("settings_id")
    if not isinstance(sid, str):
        raise ValueError("no settings_id")
    if not isinstance(row, dict):
        raise ValueError("no row")
    missing = [k for k in ("run_id", "system", "status") if not isinstance(row.get(k), str)]
    if missing:
        raise ValueError(f"its row has no {', '.join(missing)}")
    return row, sid


def load_done(out: Path, plan: SweepPlan, *, retry_failed: bool = False
              ) -> tuple[dict[str, dict], list[dict[str, str]]]:
    """The rows of the runs of the grid that already have a result file, by run id.

    Parameters
    ----------
    out:
        The output folder.
    plan:
        The sweep's plan.
    retry_failed:
        Leave out the runs recorded as failed (so that they run again).

    Returns
    -------
    done: dict
        The rows of the runs done, by run id.
    unreadable: list of dict
        ``file`` and ``why`` of each run file of the grid that is not a run record of its
        run (cut short, not JSON, another layout, another run's): not done, so its run
        is computed again and its file replaced.

    Raises
    ------
    SweepConfigError
        If a run file of the grid was made with other settings than the sweep's (the
        folder's): replacing it would lose a result, keeping it would mix settings.
    """
    done, unreadable = {}, []
    for run in plan.runs:
        path = run_path(out, run.run_id)
        if not path.is_file():
            continue
        try:
            row, sid = read_run_record(path)
            if row["run_id"] != run.run_id:
                raise ValueError(f"it holds the run {row['run_id']!r}")
        except ValueError as exc:
            unreadable.append({"file": str(path), "why": str(exc)})
            continue
        if sid != plan.settings_ids[run.system]:
            raise SweepConfigError(
                f"{path} was made with other settings ({sid}) than this sweep's and the "
                f"folder's ({plan.settings_ids[run.system]}); move it away (or delete it to "
                "run it again), or use another --out"
            )
        if retry_failed and row.get("status") == "failed":
            continue
        done[run.run_id] = row
    return done, unreadable


def write_run(out: Path, row: dict, sid: str) -> None:
    """Write the result of one run (``row``, made with the settings ``sid``)."""
    write_json(run_path(out, row["run_id"]), {"run_id": row["run_id"], "settings_id": sid,
                                              "row": row})


def earlier_runs(out: Path, plan: SweepPlan) -> tuple[list[dict], list[dict]]:
    """The run files of ``out`` outside the plan's grid: those of earlier, larger grids.

    A run file is kept if its settings are those ``settings.json`` records for its
    system, the settings every later sweep in the folder was checked against; the
    others are left out of the aggregate, with the reason.

    Returns
    -------
    kept: list of dict
        The rows of the runs kept, by run id.
    left_out: list of dict
        ``file`` and ``why`` of each run file left out.
    """
    folder = out / "runs"
    if not folder.is_dir():
        return [], []
    try:
        stored = _read_settings(out)
    except SweepConfigError:
        stored = {}
    in_grid = {r.run_id for r in plan.runs}
    kept, left_out = [], []
    # dot-files are the atomic writer's temporary files, not runs
    for path in sorted(p for p in folder.glob("*.json") if not p.name.startswith(".")):
        if path.stem in in_grid:
            continue
        try:
            row, sid = read_run_record(path)
        except ValueError as exc:
            left_out.append({"file": str(path), "why": f"not a run record ({exc})"})
            continue
        system, rid = row["system"], row["run_id"]
        if rid != path.stem:
            left_out.append({"file": str(path), "why": f"it holds the run {rid!r}"})
        elif sid != stored.get(system, {}).get("settings_id"):
            left_out.append({"file": str(path), "why": (
                f"made with other settings ({sid}) than settings.json records for "
                f"{system!r}")})
        else:
            kept.append(row)
    return kept, left_out


def write_config(out: Path, plan: SweepPlan) -> None:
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


def write_aggregate(out: Path, rows: list[dict], status: dict[str, Any]) -> None:
    """Write ``metrics.json`` and ``metrics.csv`` (the rows) and ``sweep.json`` (the
    status)."""
    write_json(out / "metrics.json", rows)
    write_csv(out / "metrics.csv", rows)
    write_json(out / "sweep.json", status)
