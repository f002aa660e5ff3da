"""The fish study (Fig. 5 and 6) end to end in its --quick form, and its input map.

The quick study runs once per module (well under a minute on an idle 2-core machine,
most of it compiling the batched closed loop); the machinery tests use a small model.
"""

from __future__ import annotations

import csv
import importlib
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from study_outputs import assert_complete_outputs

import asap
from asap.cli import build_parser, main
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.simulation import SimulationResult
from asap.studies.cases import Case
from asap.studies.controllers import make_sac
from asap.studies.fish import (
    LAP,
    ORACLE_STARTS,
    SETTLE_TIME,
    SPEED,
    TRACKING_BOUND,
    ZETAS,
    fish_config,
    fish_input_map,
    fish_metrics,
    fish_model,
    fish_plant,
    fish_reference,
    fish_spec,
    run_fish_study,
)
from asap.studies.metrics import position_error
from asap.studies.runner import run_order
from asap.studies.spec import StudySpec

rf = importlib.import_module("asap.models.robotic_fish")

ORACLE_RMSE_BOUND = 0.06
"""m. Measured: the oracle tracks the quick run's 60 s with 0.026 m RMSE (the first
seconds are a start-up transient: SAC starts from w = 0); 0.06 m is about 2.3 x that and
an eighth of the circle's radius. A controller that loses the circle, as the first pilot
did (0.5-0.7 m), fails it by an order of magnitude."""
ORACLE_MAX_ERROR_BOUND = 0.1
"""m. Measured: 0.041 m at most over the quick run."""

REQUIRED_KEYS = {
    "system", "controller", "variant", "zeta", "seed", "rmse_position_m",
    "rmse_position_after_100s_m", "rmse_position_after_settle_m", "max_position_error_m",
    "final_param_rel_error", "diverged", "cycle_ms_median",
    "speed_max_m_s", "amplitude_mean_deg", "bias_abs_mean_deg", "input_mapped_fraction",
    "no_input_fraction", "lost_circle",
}
FIGURES = ("fig5_paths_sac2", "fig5_paths_mixed_seed0_sac2", "fig6_parameter_errors_sac2",
           "controls_sac2", "position_errors_sac2", "tail_inputs_sac2")


@pytest.fixture(scope="module")
def quick_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("fish_quick")
    summary = run_fish_study(out, quick=True, progress=False, cache_dir=None)
    return out, summary


def test_quick_study_writes_complete_files(quick_study):
    out, summary = quick_study
    # the oracle, and adaptive and non-adaptive for the uniform and the first mixed errors
    assert_complete_outputs(
        out, summary, files=("oracle_starts.json",), figures=FIGURES, n_runs=1 + 2 * 2 * len(ZETAS),
        oracle_samples=301,
    )
    # the lost runs are told apart by whether SAC stopped acting
    assert "coast: the tail gets no input in at least 90%" in (out / "summary.md").read_text()


def test_quick_metrics_are_well_formed(quick_study):
    out, summary = quick_study
    rows = json.loads((out / "metrics.json").read_text())
    assert len(rows) == 1 + len(ZETAS) * 2 * 2 + 2  # and one completely unknown start
    for r in rows:
        assert REQUIRED_KEYS <= set(r), sorted(REQUIRED_KEYS - set(r))
        assert r["system"] == "fish" and r["controller"] == "sac2"
        assert r["variant"] in ("adaptive", "non-adaptive", "oracle")
        assert isinstance(r["diverged"], bool) and isinstance(r["lost_circle"], bool)
        assert r["rmse_position_after_100s_m"] is None  # the quick runs last 60 s
        for key in ("rmse_position_m", "max_position_error_m", "final_param_rel_error",
                    "cycle_ms_median", "speed_max_m_s", "amplitude_mean_deg"):
            assert isinstance(r[key], float) and math.isfinite(r[key]) and r[key] >= 0, key
        assert r["max_position_error_m"] >= r["rmse_position_m"]
        # the tail's physical limits hold on every applied input
        assert 0.0 <= r["amplitude_mean_deg"] <= 30.0 + 1e-9
        assert 0.0 <= r["bias_abs_mean_deg"] <= 47.0 + 1e-9
        assert 0.0 <= r["input_mapped_fraction"] <= 1.0
        assert 0.0 <= r["no_input_fraction"] <= 1.0
    assert {r["seed"] for r in rows if r["variant"] != "oracle"} == {None, 0}
    for r in rows:
        if r["variant"] == "non-adaptive" and r["seed"] is None:
            assert r["final_param_rel_error"] == pytest.approx(abs(r["zeta"]), rel=1e-12)

    with open(out / "metrics.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows) and REQUIRED_KEYS <= set(table[0])

    config = json.loads((out / "config.json").read_text())
    controller = config["controller"]
    assert config["study"] == "fish" and config["runner"]["quick"] is True
    assert controller["horizon"] == 10.0 and controller["ts"] == 0.2
    assert config["estimator"]["p0"] == 1e8
    assert controller["Q_diag"] == [1e4, 1e4, 0, 0, 0, 0]
    assert controller["P_diag"] == [1e3, 1e3, 0, 0, 0, 0]
    assert config["theta_star"] == rf.FISH_LUMPED_PARAMS
    assert len(config["runs"]) == len(rows) and len(config["oracle_starts"]) == 7

    starts = json.loads((out / "oracle_starts.json").read_text())
    assert [s["start"] for s in starts] == [name for name, _ in ORACLE_STARTS]
    assert all(s["variant"] == "oracle" for s in starts)

    text = (out / "summary.md").read_text()
    for part in ("Wall time", "| zeta | oracle | adaptive |", "+-90 %", "non-adaptive / adaptive",
                 "the oracle from other initial states", "Choices", "thrust first"):
        assert part in text, part
    assert summary["markdown"] == text
    for z in ("+90%", "-90%", "+50%", "-50%"):
        assert set(summary["verdicts"]["sac2"][z]) >= {"uniform_factor", "uniform_much_better"}


def test_quick_oracle_tracks_the_circle(quick_study):
    _, summary = quick_study
    (oracle,) = [r for r in summary["runs"] if r["variant"] == "oracle"]
    assert not oracle["diverged"] and not oracle["lost_circle"]
    assert oracle["rmse_position_m"] < ORACLE_RMSE_BOUND
    assert oracle["max_position_error_m"] < ORACLE_MAX_ERROR_BOUND
    assert oracle["final_param_rel_error"] == 0.0
    # at the reference's pace, not by swimming circles around it
    assert oracle["speed_max_m_s"] < 1.5 * SPEED


def test_quick_runs_apply_only_reachable_inputs(quick_study):
    out, _ = quick_study
    for name in ("sac2_oracle", "sac2_adaptive_m90", "sac2_non-adaptive_p90"):
        r = SimulationResult.load(out / "runs" / f"{name}.npz")
        requested = r.info["requested_control"]
        # (to round-off: eager here, fused into the closed loop there)
        np.testing.assert_allclose(fish_input_map(jnp.asarray(r.control)), r.control,
                                   rtol=0, atol=1e-15)
        np.testing.assert_allclose(fish_input_map(jnp.asarray(requested)), r.control,
                                   rtol=0, atol=1e-15)
        assert np.any(np.abs(requested - r.control) > 1e-6)  # the map did act
        a, b = (np.asarray(v) for v in rf.physical_inputs(r.control, priority="w1"))
        np.testing.assert_allclose(rf.virtual_inputs(a, b), r.control, atol=1e-12)


# ---------------------------------------------------------------------- machinery
def test_fish_metrics_tell_a_coasting_fish_from_one_that_tracks():
    """A fish that sits on the reference tracks; one whose tail gets no input in 19 of
    20 samples while it drifts off has lost the circle and is counted as coasting."""
    t = np.linspace(0.0, 400.0, 21)
    on = np.asarray(jax.vmap(fish_reference)(jnp.asarray(t)))
    control = np.zeros((t.size - 1, 2))
    control[0] = (0.01, -0.004)

    def result(state):
        return SimulationResult(
            time=t, state=state, control=control, reference=on,
            running_cost=np.zeros(t.size), cost_to_date=np.zeros(t.size),
            cycle_time=np.full(t.size - 1, 1e-3), state_names=tuple("xyzuvw"),
            input_names=("w1", "w2"),
        )

    tracking = fish_metrics(result(on))
    assert tracking["no_input_fraction"] == pytest.approx(19 / 20)
    assert tracking["lost_circle"] is False
    drifted = on.copy()
    drifted[:, 0] += 0.5 * t / t[-1]
    coasting = fish_metrics(result(drifted))
    assert coasting["lost_circle"] is True
    assert coasting["no_input_fraction"] == pytest.approx(19 / 20)


def test_fish_plant_feeds_the_fish_only_reachable_inputs():
    plant, model = fish_plant(), fish_model()
    theta = jnp.asarray(plant.params)
    np.testing.assert_array_equal(plant.params, model.params)
    x = jnp.array([0.1, 0.2, 0.3, 0.05, 0.01, 0.1])
    unreachable = jnp.array([0.0, -0.1])  # a turn without thrust
    np.testing.assert_array_equal(plant.f(x, unreachable, theta), model.f(x, jnp.zeros(2), theta))
    reachable = rf.virtual_inputs(0.3, -0.4)
    np.testing.assert_allclose(plant.f(x, reachable, theta), model.f(x, reachable, theta),
                               rtol=1e-13, atol=1e-15)
    # SAC predicts with the control-affine model, not the projected plant
    spec, config = fish_spec(oracle_starts=False), fish_config()
    sac = make_sac(spec, config, 2)
    assert sac.system is spec.model and spec.controller_model is spec.model
    assert spec.estimator(config).parameterisation.n_unknown == 11


def test_fish_config_is_the_papers_and_long_enough():
    config = fish_config()
    assert config.controller.horizon == 10.0 and config.controller.ts == 0.2
    assert config.estimator.p0 == 1e8
    assert config.cases.duration >= 2 * LAP and config.cases.seeds == 10
    assert set(config.cases.zetas) == {0.5, -0.5, 0.9, -0.9}
    assert config.plant.x0[3] == pytest.approx(SPEED)
    quick = fish_config(quick=True)
    assert quick.cases.duration < config.cases.duration and quick.cases.seeds == 1
    json.dumps(config.to_dict())
    with pytest.raises(ValueError, match="zetas"):
        fish_config(zetas=(-1.5,))


def _halve_first(u):
    """A toy actuator: the first input only reaches half its command, within +-0.5."""
    return jnp.stack([jnp.clip(u[..., 0], -0.5, 0.5), u[..., 1]], axis=-1)


@pytest.fixture(scope="module")
def small_adaptive(coupled_system, coupled_cost):
    lp = LinearParameterisation(coupled_system)
    estimator = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e3), ts=0.05)

    def adaptive(input_map=None):
        sac = asap.SAC(coupled_system, coupled_cost, 0.5, 0.05, order=1, nominal="last",
                       input_map=input_map)
        return asap.AdaptiveSAC(sac, estimator)

    return coupled_system, adaptive(_halve_first), adaptive()


def test_input_map_is_what_the_plant_gets_the_estimator_sees_and_sac_plans(small_adaptive):
    system, mapped, plain = small_adaptive
    theta0 = np.array([3.0, 0.2])
    x0 = jnp.array([0.4, -0.3, 0.6])
    s_map, s_plain = mapped.init_state(theta0), plain.init_state(theta0)
    st_m, u_m, info_m = jax.jit(mapped.cycle)(s_map, 0.0, x0)
    st_p, u_p, info_p = jax.jit(plain.cycle)(s_plain, 0.0, x0)
    # same state in, so the command is the plain loop's; the map acts after SAC
    np.testing.assert_array_equal(info_m.requested_control, u_p)
    np.testing.assert_array_equal(u_m, _halve_first(u_p))
    assert not np.allclose(u_m, u_p), "the toy map should act in this test"
    # the estimator's next regressor and SAC's committed plan hold the mapped input
    np.testing.assert_array_equal(st_m.controller.last_control, u_m)
    planned = st_m.controller.planned
    np.testing.assert_array_equal(_halve_first(planned), planned)
    # without a map nothing changes (the glider's loop): the command is what is applied
    np.testing.assert_array_equal(info_p.requested_control, u_p)
    np.testing.assert_array_equal(st_p.controller.last_control, u_p)

    plant = system.with_params([2.2, 0.4])
    runs = asap.simulate_batch(plant, mapped, x0, 1.0, np.stack([theta0]),
                               states=[mapped.init_state(theta0)])
    r = runs[0]
    np.testing.assert_array_equal(r.control, _halve_first(r.info["requested_control"]))
    assert np.max(np.abs(r.control[:, 0])) <= 0.5


def test_study_spec_checks_its_model_map_and_starts():
    spec = fish_spec(oracle_starts=False)
    kwargs = dict(name="x", plant=spec.plant, cost=spec.cost, position=(0, 1),
                  position_labels=("x", "y"), invert_vertical=False, param_groups=())
    with pytest.raises(ValueError, match="model"):
        StudySpec(**kwargs, model=asap.models.cart_pendulum())
    with pytest.raises(TypeError, match="input_map"):
        StudySpec(**kwargs, input_map=3)
    with pytest.raises(ValueError, match="oracle_starts"):
        StudySpec(**kwargs, oracle_starts=(("short", (0.0, 0.0)),))
    with pytest.raises(TypeError, match="input_map"):
        asap.SAC(spec.model, spec.cost, 1.0, 0.2, input_map=3)


def test_cli_offers_the_fish_study(tmp_path, capsys):
    args = build_parser().parse_args(["reproduce", "fish", "--out", str(tmp_path), "--quick"])
    assert args.study == "fish" and args.quick
    assert main(["reproduce", "fish", "--out", str(tmp_path), "--rate-limits", "1", "1"]) == 2
    assert "--rate-limits does not apply to the fish study" in capsys.readouterr().err


def test_the_heading_cost_brings_the_oracle_back_from_inside_the_circle():
    """From 5 cm inside the circle the oracle with the paper's cost coasts off (its
    second lap is 2.3 m off the reference); with the terminal heading term it rejoins."""
    spec = fish_spec(oracle_starts=False, cost="heading")
    x0 = np.asarray(dict(ORACLE_STARTS)["5 cm inside"])
    case = Case("oracle", 0.0, None, spec.theta_star.copy(), start="5 cm inside", x0=x0)
    result = run_order(spec, fish_config(), 2, [case]).results[0]
    error = np.asarray(position_error(result, spec.position))
    second_lap = np.asarray(result.time) >= SETTLE_TIME
    assert np.sqrt(np.mean(error[second_lap] ** 2)) < TRACKING_BOUND


def test_an_unknown_fish_cost_is_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match="cost must be one of"):
        fish_spec(cost="speed")
    assert main(["reproduce", "glider", "--out", str(tmp_path), "--cost", "heading"]) == 2
    assert "--cost does not apply to the glider study" in capsys.readouterr().err
