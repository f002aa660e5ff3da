"""``asap bench``: the JSON it writes is well formed and self-consistent.

No test here asserts a time: the benchmark measures. The expensive part is compiling
cycles, so the tests compile as few as they can (one quick CLI run of the first-order
glider, one short baseline scenario with a first-order SAC).
"""

import json
import math

import numpy as np
import pytest

from asap import bench
from asap._io import json_ready
from asap.cli import build_parser, main

REQUIRED_CYCLE_KEYS = {
    "system", "order", "adaptive", "horizon_s", "horizon_steps", "median_ms", "p95_ms",
    "compile_s",
}
TARGET_NAMES = {
    "glider_sac2_adaptive_median_ms", "fish_cycle_median_ms", "compile_s",
    "horizon_linearity_max_relative_residual",
}


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    code = main(["bench", "--quick", "--systems", "glider", "--orders", "1", "--json",
                 str(path), "--no-progress"])
    assert code == 0
    return json.loads(path.read_text())


def check_cycle(row):
    assert REQUIRED_CYCLE_KEYS <= set(row)
    assert row["horizon_steps"] == math.ceil(row["horizon_s"] / row["dt"] - 1e-9)
    assert 0.0 < row["min_ms"] <= row["median_ms"] <= row["p95_ms"] <= row["max_ms"]
    assert row["compile_s"] > 0.0
    assert math.isclose(row["compile_s"], row["trace_s"] + row["xla_compile_s"])
    assert 0.0 < row["dispatch_ms"]
    assert row["cycles_timed"] > 0 and not row["diverged"]
    assert len(row["load_average"]) == 3
    p = row["prediction"]
    assert p["horizon_steps"] == row["horizon_steps"]
    assert math.isclose(p["reference_dt"] * bench.FINE_FACTOR, row["dt"])
    # RK4 at the glider's 0.1 s over its slow motion: far below a millimetre
    for key in ("max_position_error_m", "relative_state_error", "relative_cost_error"):
        assert p[key] is not None and 0.0 <= p[key] < 1e-4, (key, p[key])


def test_quick_bench_writes_consistent_json(quick_results):
    r = quick_results
    assert r["quick"] is True and r["command"].startswith("asap bench")
    assert all(c["compiler_options"]["xla_backend_optimization_level"] == 0 for c in r["cycles"])
    cycles = r["cycles"]
    assert {(c["order"], c["adaptive"]) for c in cycles} == {(1, False), (1, True)}
    for row in cycles:
        assert row["system"] == "glider" and row["order"] == 1
        assert math.isclose(row["horizon_s"], 3.0) and row["horizon_steps"] == 30
        check_cycle(row)
    assert r["machine"]["cpus"] >= 1 and len(r["machine"]["load_average_1_5_15"]) == 3
    # the runtime the cycles ran under; in this test process the pool is pytest's
    cpu = r["cpu_runtime"]
    assert set(cpu) == {"single_kernel_loops", "small_loop_bytes", "threads", "threads_from",
                        "synchronous_dispatch"}
    assert cpu["threads"] >= 1 and isinstance(cpu["synchronous_dispatch"], bool)
    assert r["studies"]["run"] is False and "not run" in r["studies"]["note"]
    assert "baseline" not in r


def test_quick_bench_horizon_scaling(quick_results):
    s = quick_results["horizon_scaling"]
    assert (s["system"], s["order"], s["adaptive"]) == ("glider", 1, False)
    steps = [p["horizon_steps"] for p in s["points"]]
    assert steps == sorted(steps) and len(set(steps)) == len(steps) >= 3
    assert [p["horizon_s"] for p in s["points"]] == list(bench.QUICK_SCALING_HORIZONS["glider"])
    for p in s["points"]:
        assert p["p95_ms"] >= p["median_ms"] > 0.0
    fit = s["fit"]
    assert all(math.isfinite(fit[k]) for k in ("intercept_ms", "slope_us_per_step", "r2"))
    assert s["linear"] == (fit["max_relative_residual"] <= 0.1)


def test_quick_bench_targets(quick_results):
    targets = {t["name"]: t for t in quick_results["targets"]}
    assert set(targets) == TARGET_NAMES
    assert quick_results["targets_met"] == {k: t["met"] for k, t in targets.items()}
    # what was not measured (no second order, no fish) is said so, not guessed
    assert targets["glider_sac2_adaptive_median_ms"]["measured"] is None
    assert targets["glider_sac2_adaptive_median_ms"]["met"] is None
    assert targets["fish_cycle_median_ms"]["met"] is None
    compile_t = targets["compile_s"]
    assert compile_t["measured"] == max(c["compile_s"] for c in quick_results["cycles"])
    assert compile_t["met"] == (compile_t["measured"] <= 5.0)
    lin = targets["horizon_linearity_max_relative_residual"]
    assert lin["met"] == quick_results["horizon_scaling"]["linear"]


def test_baseline_side_by_side():
    """One short scenario (first-order SAC only to compile quickly; the command uses 2)."""
    pytest.importorskip("casadi")
    b = bench.run_baseline(duration=1.0, scenarios=("true-params",), order=1)
    for key in ("nmpc_step_ms_median", "sac_step_ms_median", "nmpc_rmse_m", "sac_rmse_m",
                "nmpc_step_ms_p95", "sac_step_ms_p95", "speedup", "goal_met"):
        assert key in b
    assert b["nmpc_step_ms_p95"] >= b["nmpc_step_ms_median"] > 0.0
    assert b["sac_step_ms_p95"] >= b["sac_step_ms_median"] > 0.0
    assert math.isclose(b["speedup"], b["nmpc_step_ms_median"] / b["sac_step_ms_median"])
    (row,) = b["scenarios"]
    assert row["steps"] == 10 and row["duration_s"] == 1.0
    # one second from on the reference: both are still on it
    assert 0.0 <= b["sac_rmse_m"] < 0.05 and 0.0 <= b["nmpc_rmse_m"] < 0.05
    assert b["settings"]["sac"]["order"] == 1
    targets = {t["name"]: t for t in bench.evaluate_targets([], None, b)}
    assert targets["nmpc_speedup"]["met"] == (b["speedup"] >= 100.0)
    json.dumps(json_ready(b), allow_nan=False)


def test_baseline_flies_the_actuator_aware_sac_on_slow_actuators():
    pytest.importorskip("casadi")
    b = bench.run_baseline(duration=1.0, scenarios=("rate-limited",), order=1,
                           equal_horizon=False)
    (row,) = b["scenarios"]
    assert row["sac"]["configuration"] == "paper" and row["sac"]["horizon_s"] == 3.0
    assert row["best_sac"]["configuration"] == "actuator-aware"
    assert row["best_sac"]["horizon_s"] == 10.0
    assert row["nmpc_equal_horizon"] is None
    assert math.isclose(row["best_speedup"],
                        row["nmpc"]["step_ms_median"] / row["best_sac"]["step_ms_median"])
    assert math.isclose(row["best_rmse_ratio_over_nmpc"],
                        row["best_sac"]["rmse_m"] / row["nmpc"]["rmse_m"])
    targets = {t["name"]: t for t in bench.evaluate_targets([], None, b)}
    ratio = targets["best_sac_rmse_ratio_over_nmpc"]
    assert ratio["measured"] == row["best_rmse_ratio_over_nmpc"]
    assert ratio["met"] == (ratio["measured"] <= 1.2)
    assert targets["best_sac_adaptive_median_ms"]["measured"] is None  # no adaptive scenario


# ---------------------------------------------------------------------- cheap pieces
def test_paired_overhead_replays_the_recorded_run():
    import asap
    from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
    from asap.models import cart_pendulum
    from asap.studies.cart_pendulum import START, TS, swing_up_cost

    system = cart_pendulum()
    sac = asap.SAC(system, swing_up_cost(), 0.2, TS, order=1, R=0.1)
    lp = LinearParameterisation(system)
    estimator = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=5e4), TS)
    theta0 = 1.3 * np.asarray(system.params)  # wrong start: the estimates move
    record: list = []
    bench.time_closed_loop(asap.AdaptiveSAC(sac, estimator), system, START, 10,
                               theta=theta0, warmup=2, record=record)
    assert len(record) == 12
    assert np.ptp(np.stack([theta for _, theta in record]), axis=0).max() > 1e-3
    out = bench.paired_overhead(asap.AdaptiveSAC(sac, estimator), sac, record,
                                    theta=theta0, warmup=2)
    assert out["cycles_timed"] == 10
    # the adaptive cycle fed the recorded states estimated what was recorded
    assert out["estimate_mismatch"] < 1e-9
    for key in ("adaptive_median_ms", "plain_median_ms"):
        assert out[key] > 0.0
    for key in ("overhead", "paired_overhead", "a_a"):
        assert math.isfinite(out[key])
    with pytest.raises(ValueError, match="more than warmup"):
        bench.paired_overhead(asap.AdaptiveSAC(sac, estimator), sac, record[:2], warmup=2)


def test_linear_fit():
    fit = bench.linear_fit([10, 20, 40, 80], [0.3 + 0.01 * n for n in (10, 20, 40, 80)])
    assert math.isclose(fit["intercept_ms"], 0.3) and math.isclose(fit["slope_us_per_step"], 10.0)
    assert math.isclose(fit["r2"], 1.0) and fit["max_relative_residual"] < 1e-12
    bent = bench.linear_fit([10, 20, 40, 80], [0.1 * (n / 10) ** 2 for n in (10, 20, 40, 80)])
    assert bent["max_relative_residual"] > 0.1
    with pytest.raises(ValueError, match="two different horizon lengths"):
        bench.linear_fit([10, 10], [1.0, 1.0])


def test_targets_with_synthetic_rows():
    row = {"system": "glider", "order": 2, "adaptive": True, "horizon_s": 3.0,
           "median_ms": 0.4, "compile_s": 6.0}
    fish = [dict(row, system="fish", horizon_s=10.0, median_ms=m) for m in (0.5, 1.2)]
    scaling = {"fit": {"max_relative_residual": 0.02}}
    t = {x["name"]: x for x in bench.evaluate_targets([row, *fish], scaling)}
    assert t["glider_sac2_adaptive_median_ms"]["met"] is True
    assert t["fish_cycle_median_ms"]["measured"] == 1.2
    assert t["fish_cycle_median_ms"]["met"] is False
    assert t["compile_s"]["met"] is False
    assert t["horizon_linearity_max_relative_residual"]["met"] is True


def test_each_target_states_its_direction_and_is_judged_by_it():
    # a speed-up is a target to reach, a ratio of errors or a time one to stay under
    rows = [{"scenario": name, "best_sac": {"step_ms_median": 0.5},
             "best_rmse_ratio_over_nmpc": 1.1, "best_speedup": speedup,
             "best_m0_reversals_ratio_over_nmpc": 0.5}
            for name, speedup in (("true-params", 25.0), ("adaptive", 21.0))]
    baseline = {"speedup": 30.0, "rmse_ratio_sac_over_nmpc": 1.7, "scenarios": rows}
    t = {x["name"]: x for x in bench.evaluate_targets([], None, baseline)}
    assert {n for n, x in t.items() if x["comparison"] == ">="} == {
        "nmpc_speedup", "best_sac_speedup"}
    for x in t.values():
        if x["measured"] is not None:
            at_least = x["measured"] >= x["limit"]
            at_most = x["measured"] <= x["limit"]
            assert x["met"] == (at_least if x["comparison"] == ">=" else at_most)
    assert t["best_sac_speedup"]["measured"] == 21.0 and t["best_sac_speedup"]["met"]
    assert not t["nmpc_speedup"]["met"] and not t["rmse_ratio_sac_over_nmpc"]["met"]


def test_json_ready_refuses_nothing_json_cannot_hold():
    out = json_ready({"a": np.float64("nan"), "b": (np.int64(3), np.bool_(True)),
                      "c": np.arange(2.0)})
    assert out == {"a": None, "b": [3, True], "c": [0.0, 1.0]}


def test_bad_arguments():
    with pytest.raises(ValueError, match="systems must be among"):
        bench.run_bench(systems=["moon"])
    with pytest.raises(ValueError, match="orders must be"):
        bench.run_bench(orders=[3])
    with pytest.raises(ValueError, match="baseline must be"):
        bench.run_bench(baseline="mpc")
    with pytest.raises(ValueError, match="give baseline='nmpc'"):
        bench.run_bench(duration=10.0)
    with pytest.raises(ValueError, match="cycles must be"):
        bench.run_bench(cycles=0)
    with pytest.raises(ValueError, match="system must be one of"):
        bench.load_system("moon")
    with pytest.raises(ValueError, match="scenarios must be"):
        bench.run_baseline(scenarios=("storm",))
    with pytest.raises(ValueError, match="duration must be"):
        bench.run_baseline(duration=-1.0)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "--baseline", "mpc"])


def test_bench_options_parse():
    args = build_parser().parse_args(
        ["bench", "--json", "f.json", "--baseline", "nmpc", "--duration", "30", "--studies"]
    )
    assert args.json == "f.json" and args.baseline == "nmpc" and args.duration == 30.0
    assert args.studies and not args.quick
    assert args.systems == ["glider", "fish"] and args.orders == [1, 2]
    assert args.threads == 1  # cycles are timed as a real-time loop runs them


def test_run_studies_reports_a_failed_study_process():
    """Studies run in fresh processes; one that fails says which and why."""
    ghost = bench.BenchSystem("moon", None, None, None)
    with pytest.raises(RuntimeError, match="the moon study failed .*system must be one of"):
        bench.run_studies([ghost], quick=True)
