"""The glider study (Figs. 3 and 4) end to end in its --quick form, and its machinery.

The quick study runs once per session (about a minute: most of it compiles the batched
closed loop); the other tests use a small model that compiles in seconds.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from study_outputs import assert_complete_outputs

import asap
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.studies.cases import make_cases, sign_pattern, unknown_start
from asap.studies.glider import ZETAS, glider_config, glider_spec, run_glider_study
from asap.studies.metrics import input_switching
from asap.studies.settings import StudyConfig

ORACLE_RMSE_BOUND = 0.1
"""m. The oracle tracks the quick run's 60 s with about 0.03 m RMSE; 0.1 m is a third of
the depth change over those 60 s and three times what was measured."""

REQUIRED_KEYS = {
    "system", "controller", "variant", "zeta", "seed", "rmse_position_m",
    "rmse_position_after_100s_m", "max_position_error_m", "final_param_rel_error",
    "diverged", "cycle_ms_median",
}
INPUTS = ("rp1", "m0")
SWITCHING_KEYS = {
    f"{n}_{k}" for n in INPUTS
    for k in ("reversals", "reversals_per_100s", "sign_changes", "total_variation",
              "total_variation_per_100s", "time_at_bounds", "max_rate")
}
FIGURES = ("fig3_paths_sac2", "fig3_paths_mixed_seed0_sac2", "fig4_parameter_errors_sac2",
           "controls_sac2", "position_errors_sac2")


@pytest.fixture(scope="module")
def quick_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("glider_quick")
    summary = run_glider_study(out, quick=True, progress=False, cache_dir=None)
    return out, summary


def test_quick_study_writes_complete_files(quick_study):
    out, summary = quick_study
    # the oracle, and adaptive and non-adaptive for the uniform and the first mixed errors
    assert_complete_outputs(
        out, summary, files=(), figures=FIGURES, n_runs=1 + 2 * 2 * len(ZETAS),
        oracle_samples=601,
    )


def test_quick_metrics_are_well_formed(quick_study):
    out, summary = quick_study
    rows = json.loads((out / "metrics.json").read_text())
    assert isinstance(rows, list)
    # oracle once, then per zeta: uniform + one mixed pattern, adaptive and non-adaptive,
    # then one completely unknown start, adaptive and non-adaptive
    assert len(rows) == 1 + len(ZETAS) * 2 * 2 + 2
    for r in rows:
        assert REQUIRED_KEYS | SWITCHING_KEYS <= set(r), sorted(REQUIRED_KEYS - set(r))
        assert r["system"] == "glider" and r["controller"] == "sac2"
        assert r["variant"] in ("adaptive", "non-adaptive", "oracle")
        assert isinstance(r["diverged"], bool)
        assert r["rmse_position_after_100s_m"] is None  # the quick runs last 60 s
        for key in ("rmse_position_m", "max_position_error_m", "final_param_rel_error",
                    "cycle_ms_median"):
            assert isinstance(r[key], float) and math.isfinite(r[key]) and r[key] >= 0, key
        assert r["max_position_error_m"] >= r["rmse_position_m"]
        assert 0 <= r["m0_time_at_bounds"] <= 1 and r["m0_reversals"] >= 0
    variants = [r["variant"] for r in rows]
    assert variants.count("oracle") == 1
    assert variants.count("adaptive") == variants.count("non-adaptive") == 2 * len(ZETAS) + 1
    assert {r["zeta"] for r in rows if r["pattern"] not in ("none", "unknown")} == set(ZETAS)
    assert [r["zeta"] for r in rows if r["pattern"] == "unknown"] == [10.0, 10.0]
    assert "completely unknown parameters" in summary["markdown"]
    assert "runs that lose the track" in summary["markdown"]
    assert "the estimates over time" in summary["markdown"]
    for r in rows:
        assert r["param_rel_error_at_10s"] >= 0 and "param_rel_error_at_100s" not in r
        ratios = [r[f"excitation_ratio_group{g}"] for g in range(3)]
        assert all(0.0 <= v < 1.0 for v in ratios), ratios
    assert {r["seed"] for r in rows if r["variant"] != "oracle"} == {None, 0}
    # the non-adaptive controller never moves its parameters
    for r in rows:
        if r["variant"] == "non-adaptive" and r["seed"] is None:
            assert r["final_param_rel_error"] == pytest.approx(abs(r["zeta"]), rel=1e-12)

    with open(out / "metrics.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows)
    assert REQUIRED_KEYS <= set(table[0])
    assert float(table[0]["rmse_position_m"]) == pytest.approx(rows[0]["rmse_position_m"])

    config = json.loads((out / "config.json").read_text())
    controller = config["controller"]
    assert controller["horizon"] == 3.0 and controller["ts"] == 0.1
    assert config["estimator"]["p0"] == 5e4
    assert controller["Q_diag"] == [1e4, 1e4, 0, 0, 0, 0]
    assert controller["P_diag"] == [1e3, 1e3, 0, 0, 0, 0]
    assert config["runner"]["quick"] is True and len(config["runs"]) == len(rows)
    assert len(config["theta_star"]) == 18

    text = (out / "summary.md").read_text()
    assert "Wall time" in text and "| zeta | oracle | adaptive |" in text
    assert "input switching" in text and "Choices" in text
    assert summary["markdown"] == text


def test_quick_oracle_tracks_the_reference(quick_study):
    _, summary = quick_study
    oracle = [r for r in summary["runs"] if r["variant"] == "oracle"]
    assert len(oracle) == 1
    assert not oracle[0]["diverged"]
    assert oracle[0]["rmse_position_m"] < ORACLE_RMSE_BOUND
    assert oracle[0]["final_param_rel_error"] == 0.0


# ---------------------------------------------------------------------- machinery
def test_cases_cover_uniform_and_fixed_mixed_patterns():
    theta = np.arange(1.0, 19.0)
    config = glider_config(seeds=3)
    cases = make_cases(theta, config)
    assert config.cases.unknown_seeds == 10
    assert len(cases) == 1 + len(ZETAS) * (1 + 3) * 2 + 10 * 2
    assert cases[0].variant == "oracle" and np.array_equal(cases[0].theta0, theta)
    uniform = [c for c in cases if c.pattern == "uniform"]
    for c in uniform:
        np.testing.assert_allclose(c.theta0, (1 + c.zeta) * theta)
    mixed = [c for c in cases if c.pattern == "mixed" and c.variant == "adaptive"]
    for c in mixed:
        rel = c.theta0 / theta - 1
        np.testing.assert_allclose(np.abs(rel), abs(c.zeta))
        assert np.any(rel > 0) and np.any(rel < 0)
    # completely unknown: within a factor of 10 of the truth, signs kept, spread over it
    unknown = [c for c in cases if c.pattern == "unknown" and c.variant == "adaptive"]
    assert len(unknown) == 10 and all(c.zeta == 10.0 for c in unknown)
    exponents = np.log10(np.stack([c.theta0 for c in unknown]) / theta)
    assert np.all(np.abs(exponents) <= 1.0)
    assert exponents.min() < -0.8 and exponents.max() > 0.8
    np.testing.assert_array_equal(unknown_start(theta, 10.0, 3, 7),
                                  unknown_start(theta, 10.0, 3, 7))
    signed = np.array([-2.0, 3.0, -0.5])
    assert np.all(np.sign(unknown_start(signed, 10.0, 0, 7)) == np.sign(signed))
    # fixed: the same seed gives the same pattern, different seeds differ
    np.testing.assert_array_equal(sign_pattern(18, 1, 7), sign_pattern(18, 1, 7))
    assert not np.array_equal(sign_pattern(18, 1, 7), sign_pattern(18, 2, 7))


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match="zetas"):
        glider_config(zetas=(-1.5,))
    with pytest.raises(ValueError, match="orders"):
        glider_config(orders=(3,))
    assert isinstance(glider_config(), StudyConfig)
    full = glider_config()
    assert full.cases.duration >= 400 and full.cases.seeds == 10
    json.dumps(full.to_dict())
    changed = full.replace(p0=1e6, workers=1)
    assert changed.estimator.p0 == 1e6 and changed.runner.workers == 1
    assert changed.controller == full.controller
    with pytest.raises(ValueError, match="unknown study settings"):
        full.replace(P0=1e6)


def test_input_switching_counts_reversals_travel_and_bounds():
    # up, up, down, down, up: two reversals; the sign flips once (+ to -)
    u = np.array([[0.0], [0.5], [1.0], [0.5], [-1.0], [-0.5]])
    stats = input_switching(u, 0.1, np.array([-1.0]), np.array([1.0]), ["a"])
    assert stats["a_reversals"] == 2
    assert stats["a_sign_changes"] == 1
    assert stats["a_total_variation"] == pytest.approx(0.5 + 0.5 + 0.5 + 1.5 + 0.5)
    assert stats["a_time_at_bounds"] == pytest.approx(2 / 6)
    assert stats["a_max_rate"] == pytest.approx(15.0)
    assert stats["a_reversals_per_100s"] == pytest.approx(2 * 100 / 0.6)


@pytest.fixture(scope="module")
def small_loop(coupled_system, coupled_cost):
    # first order: these tests are about the loop around the controller, and it compiles
    # faster than second order
    sac = asap.SAC(coupled_system, coupled_cost, 0.5, 0.05, order=1, nominal="last")
    lp = LinearParameterisation(coupled_system)
    estimator = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e3), ts=0.05)
    return coupled_system, sac, asap.AdaptiveSAC(sac, estimator)


def test_adapt_switch_matches_adaptive_and_plain_sac(small_loop):
    """One program for the variants: AdaptiveSAC with adapt off is plain SAC."""
    system, sac, adaptive = small_loop
    plant = system.with_params([2.2, 0.4])
    theta0 = np.array([3.0, 0.2])
    x0 = [0.4, -0.3, 0.6]
    batch = asap.simulate_batch(
        plant, adaptive, x0, 1.0, np.stack([theta0, theta0]),
        states=[adaptive.init_state(theta0, adapt=True),
                adaptive.init_state(theta0, adapt=False)],
    )
    ref_adaptive = asap.simulate(plant, adaptive, x0, 1.0, engine="scan", theta=theta0)
    ref_fixed = asap.simulate(plant, sac, x0, 1.0, engine="scan", theta=theta0)
    np.testing.assert_allclose(batch[0].state, ref_adaptive.state, rtol=0, atol=1e-9)
    np.testing.assert_allclose(batch[0].info["theta"], ref_adaptive.info["theta"], atol=1e-9)
    np.testing.assert_allclose(batch[1].state, ref_fixed.state, rtol=0, atol=1e-9)
    np.testing.assert_allclose(batch[1].control, ref_fixed.control, rtol=0, atol=1e-9)
    assert np.all(batch[1].info["theta"] == theta0)
    assert not np.allclose(batch[0].info["theta"][-1], theta0)  # it did adapt


def test_batch_workers_and_chunks_do_not_change_results(small_loop):
    system, sac, _ = small_loop
    thetas = np.array([[2.0, 0.5], [3.0, 0.25], [1.0, 0.75]])
    x0s = np.array([[0.4, -0.3, 0.6], [0.1, 0.2, -0.3], [-0.5, 0.0, 0.1]])
    seen = []
    one = asap.simulate_batch(system, sac, x0s, 1.0, thetas)
    split = asap.simulate_batch(system, sac, x0s, 1.0, thetas, workers=2, chunks=3,
                                progress=seen.append)
    assert sum(seen) == 20 * 3  # run-cycles reported to the callback
    for a, b in zip(one, split, strict=True):
        np.testing.assert_allclose(a.state, b.state, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.control, b.control, rtol=0, atol=1e-12)
        assert b.meta["batch_workers"] == 2


def test_rate_limits_slow_the_applied_control(small_loop):
    system, sac, adaptive = small_loop
    plant = system.with_params([2.2, 0.4])
    x0 = [0.4, -0.3, 0.6]
    free = asap.simulate(plant, sac, x0, 1.0, engine="scan")
    unlimited = asap.simulate(plant, sac, x0, 1.0, engine="scan", rate_limits=[np.inf, np.inf])
    np.testing.assert_array_equal(free.state, unlimited.state)
    assert "commanded_control" not in free.info
    rates = np.array([2.0, 1.0])
    runs = {}
    for controller in (sac, adaptive):
        for engine in ("scan", "loop"):
            r = asap.simulate(plant, controller, x0, 1.0, engine=engine, rate_limits=rates)
            steps = np.abs(np.diff(np.vstack([np.zeros((1, 2)), r.control]), axis=0))
            assert np.all(steps <= rates * 0.05 + 1e-12)
            assert r.info["commanded_control"].shape == r.control.shape
            assert not np.allclose(r.info["commanded_control"], r.control)
            assert r.meta["rate_limits"] == {"u_a": 2.0, "u_b": 1.0}
            runs[controller is adaptive, engine] = r
    for is_adaptive in (False, True):
        np.testing.assert_allclose(
            runs[is_adaptive, "loop"].state, runs[is_adaptive, "scan"].state,
            rtol=1e-10, atol=1e-12,
        )
    by_name = asap.simulate(plant, sac, x0, 0.5, engine="scan", rate_limits={"u_b": 1.0})
    assert by_name.meta["rate_limits"] == {"u_a": None, "u_b": 1.0}
    with pytest.raises(ValueError, match="unknown inputs"):
        asap.simulate(plant, sac, x0, 1.0, rate_limits={"thrust": 1.0})
    with pytest.raises(ValueError, match="positive"):
        asap.simulate(plant, sac, x0, 1.0, rate_limits=[0.0, 1.0])


def test_the_estimator_regresses_on_the_applied_control(small_loop):
    """With a slow actuator, last_control (what the estimator and "last" use) is the
    actuator's position, not the command."""
    _, sac, adaptive = small_loop
    u = np.array([0.3, -0.2])
    s = sac.with_applied_control(sac.init_state(), u)
    np.testing.assert_array_equal(s.last_control, u)
    np.testing.assert_array_equal(sac.last_control(s), u)
    for adapt in (True, False):
        a = adaptive.with_applied_control(adaptive.init_state(adapt=adapt), u)
        np.testing.assert_array_equal(a.controller.last_control, u)
        np.testing.assert_array_equal(adaptive.last_control(a), u)
        assert bool(a.adapt) is adapt


def test_the_named_estimators_are_the_studies_settings():
    from asap.studies.controllers import study_estimator
    from asap.studies.settings import estimator_settings

    assert estimator_settings("paper") == {}
    scaled = glider_config(**estimator_settings("scaled"))
    assert scaled.estimator.scaling == "initial" and scaled.estimator.p0 == 1e10
    assert scaled.estimator.filter_hold == "foh"
    est = study_estimator(glider_spec(), scaled)
    assert est.scaled and est.scale == "initial" and est.hold == "foh"
    assert not study_estimator(glider_spec(), glider_config()).scaled
    with pytest.raises(ValueError, match="estimator must be one of"):
        estimator_settings("magic")
