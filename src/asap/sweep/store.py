"""A sweep's output folder: the run files, the settings they were made with, the aggregate.

Each run is a file, ``DIR/runs/<run_id>.json`` (:func:`write_run`), written atomically
as its batch comes back: a sweep started again in the same folder skips every run that
has its file (:func:`load_done`). ``DIR/settings.json`` records, per system, the
fingerprint of the settings its runs were made with (:func:`check_settings`): a sweep
with other settings is refused in that folder rather than mixing or overwriting
results. ``DIR/config.json`` and ``DIR/sweep.toml`` say what the last sweep ran
(:func:`write_config`); ``metrics.json``, ``metrics.csv`` (in the studies' format) and
``sweep.json`` (the last sweep's status) are rebuilt from the run files
(:func:`write_aggregate`): the runs of the sweep's grid, then those of earlier grids
made with the same settings (:func:`earlier_runs`), so that a smaller grid run in the
folder does not hide the runs of a larger one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from asap._io import write_json, write_text
from asap.studies.report import write_csv
from asap.sweep.config import SweepConfigError
from asap.sweep.grid import SweepPlan


def run_path(out: str | os.PathLike, rid: str) -> Path:
    """The file of the run ``rid`` in the output folder ``out``."""
    return Path(out) / "runs" / f"{rid}.json"


def check_output_folder(out: str | os.PathLike) -> Path:
    """``out`` as a path, if it is a folder or can be made one.

    Raises
    ------
    SweepConfigError
        If ``out`` or the nearest of its parents that exists is not a folder (the message
        names it).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepConfigError(
            f"output folder {str(out)!r} exists and is not a folder (give a new folder "
            "or the folder of a sweep to resume)"
        )
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise SweepConfigError(
                    f"output folder {str(out)!r} cannot be made: {str(parent)!r} is not a "
                    "folder"
                )
            break
    return out


def _read_settings(out: Path) -> dict[str, Any]:
    path = out / "settings.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SweepConfigError(f"{path} is not valid JSON ({exc}); it records the "
                               "settings of the runs in this folder") from exc


def check_settings(out: Path, plan: SweepPlan) -> None:
    """Refuse a folder whose runs were made with other settings; record new systems.

    Raises
    ------
    SweepConfigError
        If ``out`` holds runs of one of the plan's systems made with other settings
        (the message lists the settings that differ).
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
        write_json(out / "settings.json", stored)


def load_done(out: Path, plan: SweepPlan, *, retry_failed: bool = False) -> dict[str, dict]:
    """The rows of the runs of the grid that already have a result file, by run id.

    Parameters
    ----------
    out:
        The output folder.
    plan:
        The sweep's plan.
    retry_failed:
        Leave out the runs recorded as failed (so that they run again).

    Raises
    ------
    SweepConfigError
        If a run's file is not a run record, or was made with other settings.
    """
    done = {}
    for run in plan.runs:
        path = run_path(out, run.run_id)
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
            record = json.loads(path.read_text())
            row, sid = record["row"], record["settings_id"]
            system, rid = row["system"], row["run_id"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            left_out.append({"file": str(path), "why": f"not a run record ({exc})"})
            continue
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
