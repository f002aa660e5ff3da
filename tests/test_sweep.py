"""Batched sweeps (``asap sweep``): batching, resuming, failures, configs, Dask.

The runs use a small study defined here (the ``toy`` system: three states, two inputs,
1 s runs) so that each compiled program costs seconds, not the glider's half minute;
the sweep reaches it through the same ``module:name`` path as ``glider`` and ``fish``.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import dask
import jax.numpy as jnp
import numpy as np
import pytest
from dask.distributed import LocalCluster

import asap
import asap.sweep.batch as batch_module
import asap.sweep.execute as execute_module
from asap.cli import main
from asap.studies.registry import parameter_error_studies
from asap.studies.settings import (
    CaseSettings,
    ControllerSettings,
    EstimatorSettings,
    PlantSettings,
    StudyConfig,
)
from asap.studies.spec import StudySpec
from asap.sweep import (
    SchedulerError,
    SweepConfig,
    SweepConfigError,
    load_sweep_config,
    parse_sweep_config,
    plan_sweep,
    run_sweep,
    summary_text,
)
from folders import read_only_folder

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sweep.toml"
TOY = f"{__name__}:toy"
UNSTABLE = f"{__name__}:unstable"
DOOMED = f"{__name__}:doomed"
KILLER = "ASAP_TEST_SWEEP_KILLER"
"""Set to a process id: any other process that builds the doomed spec exits at once."""
IMPORT_ROOT = Path(__file__).resolve().parents[__name__.count(".")]
"""The folder from which this module imports as ``__name__`` (for a subprocess)."""
GRID = {"orders": [1], "zetas": [0.5, -0.5], "seeds": 1, "duration": 1.0, "batch_size": 5}
"""9 runs per system (oracle; +-50 %, uniform and seed 0, adaptive and not): two
batches of 5, the second padded with one copy."""
TIMING_KEYS = {"cycle_ms_median"}


# ---------------------------------------------------------------------- the toy study
def _dynamics(x, u, theta):
    a, b = theta
    return jnp.array([
        x[1] + 0.3 * x[2] * u[1],
        -a * jnp.sin(x[0]) - 0.1 * x[1] + (1.0 + 0.5 * jnp.cos(x[0])) * u[0],
        -b * x[2] + x[0] * u[1] + 0.2 * x[1] ** 2,
    ])


def _reference(t):
    return jnp.array([0.5 * jnp.sin(t), 0.0, 0.2])


def toy_config(*, seeds=0, orders=(1,), duration=1.0, zetas=(0.5,), **overrides):
    config = StudyConfig(
        study="toy",
        controller=ControllerSettings(horizon=0.5, ts=0.05, Q_diag=(3.0, 1.0, 2.0),
                                      P_diag=(2.0, 0.5, 1.0), R_diag=(1.0, 1.0),
                                      nominal="last"),
        estimator=EstimatorSettings(p0=1e3),
        plant=PlantSettings(x0=(0.4, -0.3, 0.6)),
        cases=CaseSettings(duration=float(duration), zetas=tuple(zetas), seeds=int(seeds),
                           settle_time=0.5 * float(duration), orders=tuple(orders)),
    )
    return config.replace(**overrides) if overrides else config


def _spec(name, params):
    plant = asap.System(
        _dynamics, 3, 2, params, state_names=("p", "q", "r"), input_names=("u_a", "u_b"),
        input_bounds=(-5.0, 5.0), name=name,
    )
    cost = asap.QuadraticTrackingCost(np.diag([3.0, 1.0, 2.0]), np.diag([2.0, 0.5, 1.0]),
                                      _reference)
    return StudySpec(name=name, plant=plant, cost=cost, position=(0, 1),
                     position_labels=("p", "q"), invert_vertical=False,
                     param_groups=(("a, b", (0, 1)),))


def toy_spec():
    return _spec("toy", {"a": 2.0, "b": 0.5})


unstable_config = toy_config


def unstable_spec():
    """The toy with ``r' = 1000 r``: every run overflows within its first second."""
    return _spec("unstable", {"a": 2.0, "b": -1000.0})


doomed_config = toy_config


def doomed_spec():
    """The toy, but a worker process that builds it (to run a batch) dies on the spot
    when :data:`KILLER` names another process: a worker killed while it runs a batch."""
    killer = os.environ.get(KILLER)
    if killer is not None and killer != str(os.getpid()):
        os._exit(70)
    return _spec("doomed", {"a": 2.0, "b": 0.5})


# ---------------------------------------------------------------------- building blocks
def toy_sweep(**changes) -> SweepConfig:
    return parse_sweep_config({"system": TOY, **GRID, **changes})


def assert_rows_match(a: dict, b: dict, tol: float = 1e-9) -> None:
    """Same keys, and every number equal to ``tol`` (timings aside)."""
    assert set(a) == set(b)
    for key in a:
        if key in TIMING_KEYS:
            continue
        x, y = a[key], b[key]
        if isinstance(x, float) or isinstance(y, float):
            assert x is not None and y is not None, key
            assert math.isclose(x, y, rel_tol=tol, abs_tol=tol), (key, x, y)
        else:
            assert x == y, (key, x, y)


def by_id(rows):
    ids = [r["run_id"] for r in rows]
    assert len(ids) == len(set(ids)), "a run appears twice"
    return {r["run_id"]: r for r in rows}


def count_batches(monkeypatch) -> list[list[str]]:
    """Record the run ids of every batch that is simulated."""
    seen: list[list[str]] = []
    original = execute_module.run_batch

    def counting(task):
        seen.append([r.run_id for r in task.runs])
        return original(task)

    monkeypatch.setattr(execute_module, "run_batch", counting)
    return seen


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The toy grid, uninterrupted, in this process."""
    out = tmp_path_factory.mktemp("sweep_reference")
    summary = run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
    return out, summary


# ---------------------------------------------------------------------- the results
def test_sweep_writes_the_studies_format(reference):
    out, summary = reference
    rows = json.loads((out / "metrics.json").read_text())
    assert summary["total"] == summary["done"] == summary["ok"] == len(rows) == 9
    assert summary["complete"] and summary["computed"] == 9 and summary["skipped"] == 0
    required = {"run_id", "system", "controller", "variant", "zeta", "seed",
                "rmse_position_m", "rmse_position_after_100s_m", "max_position_error_m",
                "final_param_rel_error", "diverged", "cycle_ms_median", "status", "error"}
    for r in rows:
        assert required <= set(r)
        assert r["status"] == "ok" and r["error"] is None and r["diverged"] is False
        assert r["system"] == "toy" and r["controller"] == "sac1"
        assert math.isfinite(r["rmse_position_m"]) and r["rmse_position_after_100s_m"] is None
    assert [r["variant"] for r in rows].count("oracle") == 1
    assert {(r["zeta"], r["seed"]) for r in rows if r["variant"] != "oracle"} == {
        (0.5, None), (0.5, 0), (-0.5, None), (-0.5, 0)}
    # the non-adaptive runs keep their parameters; the adaptive ones move theirs
    for r in rows:
        if r["variant"] == "non-adaptive" and r["seed"] is None:
            assert r["final_param_rel_error"] == pytest.approx(0.5, rel=1e-12)
    assert (out / "metrics.csv").read_text().count("\n") == 10
    config = json.loads((out / "config.json").read_text())
    assert len(config["runs"]) == 9 and config["systems"]["toy"]["cases"]["duration"] == 1.0
    assert len(list((out / "runs").glob("*.json"))) == 9
    assert not list(out.rglob(".*"))  # no temporary files left behind
    status = json.loads((out / "sweep.json").read_text())
    assert status["complete"] and [b["size"] for b in status["batches"]] == [5, 5]


def test_batched_and_unbatched_runs_agree(tmp_path, reference):
    """One run per batch against the reference's five (its second batch padded with a
    copy): the same metrics to 1e-9. (SAC's order does not enter the batching; the
    first order compiles faster.)"""
    one = run_sweep(toy_sweep(batch_size=1), tmp_path / "b1", workers=0, progress=False,
                    cache_dir=None)
    five = reference[1]
    assert [b["size"] for b in one["batches"]] == [1] * 9
    assert [b["size"] for b in five["batches"]] == [5, 5]
    a, b = by_id(one["runs"]), by_id(five["runs"])
    assert list(a) == list(b) and len(a) == 9
    for rid in a:
        assert_rows_match(a[rid], b[rid])
    # the runs differ from each other: agreement is not trivially true
    assert len({round(r["rmse_position_m"], 12) for r in one["runs"]}) > 5


# ---------------------------------------------------------------------- resuming
def test_a_stopped_sweep_resumes_without_redoing_or_losing_runs(tmp_path, monkeypatch,
                                                                reference):
    out = tmp_path / "resume"
    original_write = execute_module.write_run
    written = []

    def crash_after_seven(out_dir, row, sid):
        if len(written) == 7:  # mid-way through the second batch's results
            raise KeyboardInterrupt
        original_write(out_dir, row, sid)
        written.append(row["run_id"])

    monkeypatch.setattr(execute_module, "write_run", crash_after_seven)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
    monkeypatch.setattr(execute_module, "write_run", original_write)
    # what was done is on disk, and the aggregate says the sweep is incomplete
    status = json.loads((out / "sweep.json").read_text())
    assert status["done"] == 7 and status["pending"] == 2 and not status["complete"]
    assert len(json.loads((out / "metrics.json").read_text())) == 7
    files = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "runs").iterdir()}
    assert len(files) == 7

    seen = count_batches(monkeypatch)
    summary = run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
    missing = [r for r in by_id(reference[1]["runs"]) if r not in written]
    assert seen == [missing]  # only the two runs that had no result, in one batch
    assert summary["computed"] == 2 and summary["skipped"] == 7 and summary["complete"]
    for name, (mtime, data) in files.items():  # the done runs were not rewritten
        path = out / "runs" / name
        assert path.stat().st_mtime_ns == mtime and path.read_bytes() == data
    rows = by_id(json.loads((out / "metrics.json").read_text()))
    ref = by_id(reference[1]["runs"])
    assert list(rows) == list(ref)  # complete, in the grid's order
    for rid in ref:
        assert_rows_match(rows[rid], ref[rid])

    # a third start finds everything done and touches no run
    seen.clear()
    again = run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
    assert seen == [] and again["computed"] == 0 and again["skipped"] == 9
    assert len(list((out / "runs").iterdir())) == 9


def test_a_grown_grid_runs_only_the_new_runs(tmp_path, monkeypatch, reference):
    out = tmp_path / "grow"
    shutil.copytree(reference[0], out)
    seen = count_batches(monkeypatch)
    summary = run_sweep(toy_sweep(seeds=[0, 1], variants=["adaptive"]), out, workers=0,
                        progress=False, cache_dir=None)
    new = [rid for batch in seen for rid in batch]
    assert sorted(new) == ["toy-sac1-adaptive-z+0.5-seed1", "toy-sac1-adaptive-z-0.5-seed1"]
    assert summary["total"] == 6 and summary["skipped"] == 4 and summary["complete"]


def test_a_smaller_grid_keeps_the_runs_of_a_larger_one(tmp_path, monkeypatch, reference):
    """The aggregate holds every run file made with the folder's settings, the grid's
    runs first; a file made with other settings is left out and named."""
    out = tmp_path / "shrink"
    shutil.copytree(reference[0], out)
    stray = json.loads((out / "runs" / "toy-sac1-oracle.json").read_text())
    stray["run_id"] = stray["row"]["run_id"] = "toy-sac1-stray"
    stray["settings_id"] = "0" * 16
    (out / "runs" / "toy-sac1-stray.json").write_text(json.dumps(stray))
    seen = count_batches(monkeypatch)
    small = run_sweep(toy_sweep(seeds=[0], variants=["adaptive"]), out, workers=0,
                      progress=False, cache_dir=None)
    assert seen == [] and small["total"] == small["skipped"] == 4 and small["complete"]
    ref = by_id(reference[1]["runs"])
    rows = json.loads((out / "metrics.json").read_text())
    assert set(by_id(rows)) == set(ref) and len(rows) == 9
    assert [r["run_id"] for r in rows[:4]] == [
        f"toy-sac1-adaptive-z{z}-{t}" for z in ("+0.5", "-0.5") for t in ("uniform", "seed0")]
    for rid, row in by_id(rows).items():
        assert_rows_match(row, ref[rid])
    assert (out / "metrics.csv").read_text().count("\n") == 10
    status = json.loads((out / "sweep.json").read_text())
    assert status["earlier_runs"] == small["earlier_runs"] == 5
    assert [Path(r["file"]).name for r in status["left_out"]] == ["toy-sac1-stray.json"]
    assert "other settings" in status["left_out"][0]["why"]
    assert "toy-sac1-stray.json" in summary_text(small, out)
    # the larger grid again: nothing to run, and the grid's own order
    again = run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
    assert seen == [] and again["earlier_runs"] == 0
    assert [r["run_id"] for r in again["runs"]] == list(ref)


def test_a_folder_with_other_settings_is_refused(tmp_path, reference):
    out = tmp_path / "other"
    shutil.copytree(reference[0], out)
    with pytest.raises(SweepConfigError, match=r"other settings.*duration: 1\.0 -> 2\.0"):
        run_sweep(toy_sweep(duration=2.0), out, workers=0, progress=False, cache_dir=None)
    with pytest.raises(SweepConfigError, match="p0"):
        run_sweep(toy_sweep(study={"p0": 10.0}), out, workers=0, progress=False,
                  cache_dir=None)
    # nothing was overwritten
    assert len(json.loads((out / "metrics.json").read_text())) == 9


# ---------------------------------------------------------------------- failures
def test_failing_runs_are_recorded_and_the_others_complete(tmp_path, monkeypatch, reference):
    out = tmp_path / "failures"
    original = batch_module.run_order

    def failing(spec, config, order, cases, **kwargs):
        if spec.name == "toy" and any(c.zeta == 0.5 for c in cases):
            raise RuntimeError("injected failure")
        return original(spec, config, order, cases, **kwargs)

    monkeypatch.setattr(batch_module, "run_order", failing)
    config = parse_sweep_config({"system": [TOY, UNSTABLE], **GRID})
    summary = run_sweep(config, out, workers=0, progress=False, cache_dir=None)
    rows = by_id(json.loads((out / "metrics.json").read_text()))
    assert len(rows) == 18 and summary["complete"]
    toy = {k: r for k, r in rows.items() if r["system"] == "toy"}
    unstable = {k: r for k, r in rows.items() if r["system"] == "unstable"}
    # the first toy batch (oracle and +50 %) raised: its five runs failed with the error
    raised = {k for k, r in toy.items() if r["status"] == "failed"}
    assert raised == {k for k, r in toy.items() if r["zeta"] in (0.0, 0.5)} and len(raised) == 5
    for k in raised:
        assert toy[k]["error"] == "RuntimeError: injected failure"
        assert toy[k]["rmse_position_m"] is None and toy[k]["diverged"] is None
    # the other toy batch completed, with the reference's results
    for k in set(toy) - raised:
        assert toy[k]["status"] == "ok"
        assert_rows_match(toy[k], by_id(reference[1]["runs"])[k])
    # every unstable run stopped on a non-finite state, recorded with the time
    for r in unstable.values():
        assert r["status"] == "failed" and r["stopped_non_finite"] and r["diverged"]
        assert r["error"].startswith("non-finite state or control at t = ")
    assert summary["failed"] == 14 and summary["ok"] == 4
    assert json.loads((out / "sweep.json").read_text())["failed"] == 14

    # failed runs are done: a plain rerun skips them; retry_failed runs only them
    monkeypatch.setattr(batch_module, "run_order", original)
    seen = count_batches(monkeypatch)
    assert run_sweep(config, out, workers=0, progress=False, cache_dir=None)["computed"] == 0
    assert seen == []
    retried = run_sweep(config, out, workers=0, progress=False, cache_dir=None,
                        retry_failed=True)
    assert sorted(rid for batch in seen for rid in batch) == sorted(raised | set(unstable))
    rows = by_id(retried["runs"])
    for k in raised:
        assert_rows_match(rows[k], by_id(reference[1]["runs"])[k])
    assert retried["failed"] == 9 and retried["ok"] == 9


def test_a_sweep_whose_runs_failed_exits_non_zero(tmp_path, capsys):
    cfg = tmp_path / "failing.toml"
    cfg.write_text(
        f'system = "{TOY}"\norders = [1]\nvariants = ["adaptive"]\nzetas = [0.5]\n'
        "duration = 1.0\n[study]\np0 = -5\n"
    )
    out = tmp_path / "failing"
    assert main(["sweep", str(cfg), "--out", str(out), "--workers", "0", "--no-progress",
                 "--no-cache"]) == 1
    text = capsys.readouterr().out
    assert "1 of 1 runs done: 0 ok, 1 failed" in text
    assert "1 of 1 runs failed" in text and "p0" in text
    assert json.loads((out / "sweep.json").read_text())["failed"] == 1


# ---------------------------------------------------------------------- Dask
def test_the_dask_paths_give_the_same_results(tmp_path, reference):
    ref = by_id(reference[1]["runs"])
    local = run_sweep(toy_sweep(), tmp_path / "local", workers=1, processes=False,
                      progress=False, cache_dir=None)
    assert local["where"] == "local cluster of 1 worker threads" and local["computed"] == 9
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster:
        remote = run_sweep(toy_sweep(), tmp_path / "remote", scheduler=cluster.scheduler_address,
                           progress=False, cache_dir=None)
        address = cluster.scheduler_address
    assert remote["where"] == f"scheduler {address}" and remote["complete"]
    for summary in (local, remote):
        rows = by_id(summary["runs"])
        assert list(rows) == list(ref)
        for rid in ref:
            assert_rows_match(rows[rid], ref[rid])


# ---------------------------------------------------------------------- configs
@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({}, "'system' is required"),
        ({"system": 3}, "'system' must be a system name"),
        ({"system": "nosuch"}, "'system': 'nosuch' is no study; the built-in systems are"),
        ({"system": "cart-pendulum"}, "'system': 'cart-pendulum' has no parameter-error"),
        ({"system": "asap.nosuch:toy"}, "'system': 'asap.nosuch:toy': no module 'asap.nosuch'"),
        ({"system": f"{__name__}:nosuch"}, "has no nosuch_config"),
        ({"system": TOY, "zeta": [0.5]}, r"unknown key\(s\) \['zeta'\]"),
        ({"system": TOY, "orders": [3], "zetas": [0.5]}, "'orders' must be a list of SAC"),
        ({"system": TOY, "variants": ["adaptive", "clever"], "zetas": [0.5]}, "'variants'"),
        ({"system": TOY, "zetas": [-1.5]}, "'zetas' must be a list of numbers greater than -1"),
        ({"system": TOY, "zetas": "0.5"}, "'zetas' must be"),
        ({"system": TOY}, "'zetas' is required for the variants"),
        ({"system": TOY, "zetas": [0.5], "seeds": -1}, "'seeds' must be"),
        ({"system": TOY, "zetas": [0.5], "seeds": [1, 1]}, "'seeds' must be"),
        ({"system": TOY, "zetas": [0.5], "uniform": False}, "nothing to run"),
        ({"system": TOY, "zetas": [0.5], "uniform": "yes"}, "'uniform' must be true or false"),
        ({"system": TOY, "zetas": [0.5], "duration": 0}, "'duration' must be a positive"),
        ({"system": TOY, "zetas": [0.5], "batch_size": 2.5}, "'batch_size' must be a positive"),
        ({"system": TOY, "zetas": [0.5], "rate_limits": [0.0, 1.0]}, "'rate_limits'"),
        ({"system": TOY, "zetas": [0.5], "study": {"p0": "big"}}, "'study.p0' must be a number"),
        ({"system": TOY, "zetas": [0.5], "study": {"Q_diag": 3}}, "'study.Q_diag' must be a list"),
        ({"system": TOY, "zetas": [0.5], "study": {"colour": 1}}, "unknown study setting"),
        ({"system": TOY, "zetas": [0.5], "study": {"duration": 3.0}},
         "'study.duration' is a key of the sweep itself"),
        ({"system": TOY, "zetas": [0.5], "study": {"workers": 3}}, "'study.workers' is set by"),
    ],
)
def test_bad_configs_are_refused_naming_the_key(data, match):
    with pytest.raises(SweepConfigError, match=match):
        parse_sweep_config(data)


def test_bad_configs_found_when_planning_and_reading(tmp_path):
    with pytest.raises(SweepConfigError, match=r"system .*toy.*rate_limits"):
        plan_sweep(toy_sweep(rate_limits=[1.0, 2.0, 3.0]))
    with pytest.raises(SweepConfigError, match="unknown inputs"):
        plan_sweep(toy_sweep(rate_limits={"thrust": 1.0}))
    with pytest.raises(SweepConfigError, match=r"system .*toy.*must exceed ts"):
        plan_sweep(toy_sweep(duration=0.01))  # StudyConfig's own check, named
    bad = tmp_path / "bad.toml"
    bad.write_text("system = 'glider'\nzetas = [0.5,\n")
    with pytest.raises(SweepConfigError, match="not valid TOML"):
        load_sweep_config(bad)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_sweep_config(tmp_path / "missing.toml")
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    both = plan_sweep(toy_sweep(rate_limits={"u_b": 1.0}))
    assert both.configs[TOY].plant.rate_limits == (math.inf, 1.0)


def test_an_output_that_is_a_file_and_a_config_that_is_a_folder_are_refused(
        tmp_path, monkeypatch, capsys):
    """Refused before any run, with the path named (no traceback on the command line)."""
    seen = count_batches(monkeypatch)
    taken = tmp_path / "results.txt"
    taken.write_text("not a sweep")
    for out in (taken, taken / "sweep"):
        with pytest.raises(SweepConfigError, match=re.escape(repr(str(out)))):
            run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
        assert main(["sweep", str(EXAMPLE), "--out", str(out), "--no-progress"]) == 2
        assert str(out) in capsys.readouterr().err
    assert taken.read_text() == "not a sweep"
    folder = tmp_path / "configs"
    folder.mkdir()
    with pytest.raises(SweepConfigError, match=re.escape(repr(str(folder))) + " is a folder"):
        load_sweep_config(folder)
    out = tmp_path / "never"
    assert main(["sweep", str(folder), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(folder) in err and "is a folder" in err and not out.exists()
    assert seen == []


def test_the_example_and_the_built_in_systems_plan():
    config = load_sweep_config(EXAMPLE)
    plan = plan_sweep(config)
    ids = [r.run_id for r in plan.runs]
    assert len(ids) == len(set(ids))
    per_order = 1 + len(config.zetas) * (int(config.uniform) + len(config.seeds)) * 2
    assert len(ids) == per_order * len(config.orders)
    assert ids[0] == "glider-sac2-oracle" and "glider-sac2-adaptive-z+0.5-seed3" in ids
    assert "glider" in parameter_error_studies()
    for name in {"fish"} & set(parameter_error_studies()):  # the fish study, once it exists
        fish = plan_sweep(parse_sweep_config({"system": name, "zetas": [0.9], "seeds": 2,
                                              "variants": ["adaptive"]}))
        assert [r.run_id for r in fish.runs] == [
            f"{name}-sac2-adaptive-z+0.9-{t}" for t in ("uniform", "seed0", "seed1")]


def test_the_command_line_runs_a_sweep(tmp_path, capsys, reference):
    cfg = tmp_path / "toy.toml"
    cfg.write_text(
        f'system = "{TOY}"\norders = [1]\nzetas = [0.5, -0.5]\nseeds = 1\n'
        "duration = 1.0\nbatch_size = 5\n"
    )
    out = tmp_path / "cli"
    assert main(["sweep", str(cfg), "--out", str(out), "--workers", "0", "--no-progress",
                 "--no-cache"]) == 0
    text = capsys.readouterr().out
    assert "9 of 9 runs done: 9 ok, 0 failed" in text
    assert (out / "sweep.toml").read_text() == cfg.read_text()
    rows = by_id(json.loads((out / "metrics.json").read_text()))
    for rid, row in by_id(reference[1]["runs"]).items():
        assert_rows_match(rows[rid], row)


# ---------------------------------------------------------------------- damaged folders
def run_files(out: Path) -> list[Path]:
    """The run files of ``out`` (not the atomic writer's temporary dot-files)."""
    return sorted(p for p in (out / "runs").glob("*.json") if not p.name.startswith("."))


def folder_state(out: Path) -> dict[str, bytes]:
    """Every file of ``out`` with its content (to show that nothing was written)."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file()}


def write_toy_toml(path: Path, **changes) -> Path:
    grid = {**GRID, **changes}
    path.write_text(
        f'system = "{TOY}"\norders = {grid["orders"]}\nzetas = {grid["zetas"]}\n'
        f'seeds = {grid["seeds"]}\nduration = {grid["duration"]}\n'
        f'batch_size = {grid["batch_size"]}\n'
    )
    return path


DAMAGE = {
    "toy-sac1-oracle.json": ("cut short", lambda text: text[: len(text) // 2], "not JSON"),
    "toy-sac1-adaptive-z+0.5-uniform.json": (
        "random bytes", lambda text: bytes(range(256)) * 4, "not JSON"),
    "toy-sac1-non-adaptive-z-0.5-seed0.json": (
        "a JSON list", lambda text: json.dumps([json.loads(text)]), "a JSON list"),
    "toy-sac1-adaptive-z-0.5-seed0.json": (
        "no row", lambda text: json.dumps({"settings_id": "x", "rows": []}), "no row"),
    "toy-sac1-adaptive-z-0.5-uniform.json": (
        "another run's", lambda text: text.replace("z-0.5-uniform", "z-0.5-seed0"),
        "it holds the run 'toy-sac1-adaptive-z-0.5-seed0'"),
}
"""Run files of the reference damaged in five ways: (what, damage, the reason given);
five, the reference's batch size, so that their runs reuse its compiled program."""


def test_unreadable_run_files_are_run_again_and_named(tmp_path, monkeypatch, capsys,
                                                      reference):
    """A run file that is not its run's record (cut short, garbled, a list, another
    layout) is not counted done: its run is computed again, the file replaced, and the
    summary warns, naming the file; the command exits 0."""
    out = tmp_path / "damaged"
    shutil.copytree(reference[0], out)
    for name, (_, damage, _) in DAMAGE.items():
        path = out / "runs" / name
        data = damage(path.read_text())
        (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    seen = count_batches(monkeypatch)
    cfg = write_toy_toml(tmp_path / "toy.toml")
    assert main(["sweep", str(cfg), "--out", str(out), "--workers", "0", "--no-progress",
                 "--no-cache"]) == 0
    text = capsys.readouterr().out
    assert sorted(rid for batch in seen for rid in batch) == sorted(
        name.removesuffix(".json") for name in DAMAGE)
    assert "warning: 5 run files could not be read" in text
    status = json.loads((out / "sweep.json").read_text())
    assert status["computed"] == 5 and status["skipped"] == 4 and status["complete"]
    why = {Path(r["file"]).name: r["why"] for r in status["unreadable"]}
    assert set(why) == set(DAMAGE)
    for name, (_, _, reason) in DAMAGE.items():
        assert reason in why[name], (name, why[name])
        assert f"{out / 'runs' / name}: {why[name]}" in text
    ref = by_id(reference[1]["runs"])
    rows = by_id(json.loads((out / "metrics.json").read_text()))
    assert list(rows) == list(ref)
    for rid in ref:
        assert_rows_match(rows[rid], ref[rid])
        assert json.loads((out / "runs" / f"{rid}.json").read_text())["row"]["run_id"] == rid


def test_a_run_file_made_with_other_settings_is_refused_before_anything_is_written(
        tmp_path, monkeypatch, capsys, reference):
    """A run file of the grid whose settings differ from the folder's would lose a
    result if replaced and mix settings if kept: refused, naming it, and the folder is
    left as it was (even by a larger grid, which would rewrite config.json)."""
    out = tmp_path / "mixed"
    shutil.copytree(reference[0], out)
    path = out / "runs" / "toy-sac1-adaptive-z+0.5-seed0.json"
    record = json.loads(path.read_text())
    record["settings_id"] = "0" * 16
    path.write_text(json.dumps(record))
    before = folder_state(out)
    seen = count_batches(monkeypatch)
    with pytest.raises(SweepConfigError, match=re.escape(str(path)) + ".*other settings"):
        run_sweep(toy_sweep(seeds=[0, 1]), out, workers=0, progress=False, cache_dir=None)
    cfg = write_toy_toml(tmp_path / "toy.toml", seeds=2)
    assert main(["sweep", str(cfg), "--out", str(out), "--workers", "0", "--no-progress",
                 "--no-cache"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "Traceback" not in err
    assert seen == [] and folder_state(out) == before


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b'{"toy": {"settings_id": "ab', "cannot be read as JSON"),
        (bytes(range(256)), "cannot be read as JSON"),
        (b"[1, 2]", "a JSON list, not a table of systems"),
        (b'{"toy": "abc"}', "its entry 'toy' has no settings_id"),
    ],
    ids=["cut short", "random bytes", "a list", "a bad entry"],
)
def test_a_corrupted_settings_file_is_refused_naming_it(tmp_path, monkeypatch, reference,
                                                        content, match):
    out = tmp_path / "settings"
    shutil.copytree(reference[0], out)
    (out / "settings.json").write_bytes(content)
    before = folder_state(out)
    seen = count_batches(monkeypatch)
    with pytest.raises(SweepConfigError, match=re.escape(str(out / "settings.json"))) as info:
        run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
    assert match in str(info.value) and "delete it" in str(info.value)
    assert seen == [] and folder_state(out) == before


@pytest.mark.parametrize("where", ["read-only folder", "under /proc"])
def test_an_output_folder_that_cannot_be_written_is_refused(tmp_path, monkeypatch, capsys,
                                                            where):
    if where == "under /proc":
        if not Path("/proc/self").is_dir():
            pytest.skip("no /proc")
        out = Path("/proc/asap-sweep-out")  # no folder can be made there, not even by root
    else:
        out = read_only_folder(tmp_path) / "sweep"
    seen = count_batches(monkeypatch)
    try:
        with pytest.raises(SweepConfigError, match=re.escape(repr(str(out)))):
            run_sweep(toy_sweep(), out, workers=0, progress=False, cache_dir=None)
        assert main(["sweep", str(EXAMPLE), "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert str(out) in err and "writable" in err and "Traceback" not in err
        assert seen == [] and not out.exists()
    finally:
        if where != "under /proc":
            out.parent.chmod(0o755)


# ---------------------------------------------------------------------- dying and killing
def test_an_unreachable_scheduler_is_refused_before_anything_is_written(tmp_path,
                                                                        monkeypatch, capsys):
    with socket.socket() as probe:  # a port on which nothing listens
        probe.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{probe.getsockname()[1]}"
    out = tmp_path / "never"
    started = time.monotonic()
    with pytest.raises(SchedulerError, match=re.escape(repr(address))) as info:
        run_sweep(toy_sweep(), out, scheduler=address, connect_timeout=0.5, progress=False,
                  cache_dir=None)
    assert isinstance(info.value, ConnectionError) and not out.exists()
    monkeypatch.setattr(execute_module, "SCHEDULER_TIMEOUT_S", 0.5)
    cfg = write_toy_toml(tmp_path / "toy.toml")
    for bad in (address, "no-port-here"):
        assert main(["sweep", str(cfg), "--out", str(out), "--scheduler", bad,
                     "--no-progress", "--no-cache"]) == 2
        err = capsys.readouterr().err
        assert repr(bad) in err and "--scheduler" in err and "Traceback" not in err
        assert not out.exists()
    assert time.monotonic() - started < 10  # not Dask's default 30 s per try


@pytest.mark.slow
def test_a_dead_worker_fails_its_batch_and_the_others_complete(tmp_path, monkeypatch,
                                                                reference):
    """Two worker processes, one batch per system; the doomed batch kills the worker that
    runs it, and Dask is told not to retry it on another: its runs are recorded as
    failed, saying that the worker died, and the toy's batch completes."""
    monkeypatch.setenv(KILLER, str(os.getpid()))
    config = parse_sweep_config({"system": [TOY, DOOMED], **GRID, "batch_size": 9})
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        summary = run_sweep(config, tmp_path / "dead", workers=2, progress=False,
                            cache_dir=None)
    assert summary["where"] == "local cluster of 2 worker processes" and summary["complete"]
    rows = by_id(summary["runs"])
    doomed = {k: r for k, r in rows.items() if r["system"] == "doomed"}
    assert len(doomed) == 9 and summary["failed"] == 9 and summary["ok"] == 9
    for r in doomed.values():
        assert r["status"] == "failed" and r["rmse_position_m"] is None
        assert "the worker process running batch doomed-sac1-00000 died" in r["error"]
    ref = by_id(reference[1]["runs"])
    for rid in ref:
        assert rows[rid]["status"] == "ok"
        assert_rows_match(rows[rid], ref[rid])
    assert len(run_files(tmp_path / "dead")) == 18


@pytest.mark.slow
def test_a_sweep_killed_mid_way_resumes_with_every_run_once(tmp_path, reference):
    """SIGKILL (no clean-up at all) once the first run file is written, then the same
    command again: every run of the grid is there once, none lost, the killed sweep's
    runs kept."""
    cfg = write_toy_toml(tmp_path / "toy.toml", batch_size=1)
    out = tmp_path / "killed"
    command = ["sweep", str(cfg), "--out", str(out), "--workers", "0", "--no-progress",
               "--no-cache"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(IMPORT_ROOT), os.environ.get("PYTHONPATH")) if p)}
    proc = subprocess.Popen([sys.executable, "-m", "asap", *command], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while not ((out / "runs").is_dir() and run_files(out)):
            assert proc.poll() is None, proc.communicate()[1].decode()
            assert time.monotonic() < deadline, "no run file after 120 s"
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    kept = {p.name: p.read_bytes() for p in run_files(out)}
    assert 1 <= len(kept) <= 9 and not (out / "sweep.json").exists()

    assert main(command) == 0
    ref = by_id(reference[1]["runs"])
    assert [p.stem for p in run_files(out)] == sorted(ref)
    for name, data in kept.items():
        assert (out / "runs" / name).read_bytes() == data  # not recomputed
    status = json.loads((out / "sweep.json").read_text())
    assert status["skipped"] == len(kept) and status["computed"] == 9 - len(kept)
    assert status["complete"] and status["unreadable"] == []
    rows = by_id(json.loads((out / "metrics.json").read_text()))
    assert list(rows) == list(ref)
    for rid in ref:
        assert_rows_match(rows[rid], ref[rid])


def test_an_interrupted_sweep_exits_130_and_keeps_its_runs(tmp_path, monkeypatch, capsys):
    """Exit status 130 on Ctrl-C, the runs done so far saved; 0, 1 and 2 are tested
    above (a complete sweep, failed runs, a bad sweep file or folder)."""
    original = execute_module.write_run
    written = []

    def interrupt_after_five(out_dir, row, sid):
        if len(written) == 5:
            raise KeyboardInterrupt
        original(out_dir, row, sid)
        written.append(row["run_id"])

    monkeypatch.setattr(execute_module, "write_run", interrupt_after_five)
    cfg = write_toy_toml(tmp_path / "toy.toml")
    out = tmp_path / "interrupted"
    assert main(["sweep", str(cfg), "--out", str(out), "--workers", "0", "--no-progress",
                 "--no-cache"]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and str(out) in err and "resumes" in err
    assert [p.stem for p in run_files(out)] == sorted(written)
    assert json.loads((out / "sweep.json").read_text())["done"] == 5
