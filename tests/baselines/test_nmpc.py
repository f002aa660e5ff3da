"""The CasADi/IPOPT NMPC baseline: its model, its closed loop and its argument checks."""

import importlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap.baselines import (
    NMPC,
    casadi_dynamics,
    fish_dynamics_casadi,
    fish_tail_dynamics_casadi,
    glider_dynamics_casadi,
    run_nmpc,
)
from asap.cost import Cost, QuadraticTrackingCost
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.models import cart_pendulum, glider, lumped_parameters
from asap.models.glider import M0_BOUND, glider_dynamics
from asap.simulation import SimulationResult
from asap.studies.fish import TS as FISH_TS
from asap.studies.fish import X0 as FISH_X0
from asap.studies.fish import fish_cost, fish_model
from asap.studies.glider import X0, glider_cost

# asap.baselines imports CasADi only when an NMPC is built
ca = pytest.importorskip("casadi")

TS = 0.1
FISH_THETA = np.asarray(fish_model().params)
# the module, not the factory function that asap.models re-exports under its name
rf = importlib.import_module("asap.models.robotic_fish")


@pytest.fixture(scope="module")
def plant():
    return glider()


@pytest.fixture(scope="module")
def nmpc(plant):
    return NMPC(plant, glider_cost(), horizon=3.0, ts=TS)


def position_rmse(result: SimulationResult) -> float:
    e = result.state[:, :2] - result.reference[:, :2]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def replayed_estimates(est: OnlineEstimator, theta0, result: SimulationResult) -> np.ndarray:
    """The estimate at each sample of ``result``: the estimator from ``theta0`` updated
    with each measured state and the control the plant held over the sample before (none
    before the first)."""

    def replay(state, sample):
        x, u_prev = sample
        state = est.update(state, x, u_prev)
        return state, est.estimate(state)

    u_prev = np.concatenate([np.zeros((1, result.control.shape[1])), result.control[:-1]])
    _, expected = jax.jit(lambda s, xs, us: jax.lax.scan(replay, s, (xs, us)))(
        est.init(theta0), jnp.asarray(result.state[:-1]), jnp.asarray(u_prev)
    )
    return np.asarray(expected)


# ---------------------------------------------------------------------- the model
def _random_points(count: int, seed: int = 0):
    """Gliding states, backward motion (the other atan2 branch) and rest; inputs in
    and beyond the bounds; parameters scattered +-60 % about Grace's."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.0, 0.6, count)
    alpha = rng.uniform(-np.pi, np.pi, count)
    x = np.column_stack(
        [
            rng.uniform(-5.0, 5.0, count),
            rng.uniform(-1.0, 4.0, count),
            rng.uniform(-1.5, 1.5, count),
            speed * np.cos(alpha),
            speed * np.sin(alpha),
            rng.uniform(-0.5, 0.5, count),
        ]
    )
    x[:3, 3:5] = 0.0  # at rest: the smoothing's singular point
    x[3, 4] = 0.0  # exact backward motion, v1 < 0
    x[3, 3] = -0.3
    u = np.column_stack([rng.uniform(-0.08, 0.08, count), rng.uniform(-0.15, 0.15, count)])
    theta = lumped_parameters() * rng.uniform(0.4, 1.6, (count, 18))
    return x, u, theta


@pytest.mark.parametrize("speed_epsilon", [None, 1e-3])
def test_casadi_glider_equals_jax_glider(speed_epsilon):
    x, u, theta = _random_points(64)
    kw = {} if speed_epsilon is None else {"speed_epsilon": speed_epsilon}
    system = glider(**kw)
    fn = casadi_dynamics(system)  # resolves the partial that carries speed_epsilon
    xs, us, th = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("t", 18)
    f = ca.Function("f", [xs, us, th], [fn(xs, us, th)])
    jac = ca.Function("j", [xs, us, th], [ca.jacobian(fn(xs, us, th), ca.vertcat(xs, us))])
    jax_f = jax.jit(jax.vmap(system.dynamics))
    jax_jac = jax.jit(
        jax.vmap(lambda a, b, c: jnp.concatenate(jax.jacfwd(system.dynamics, (0, 1))(a, b, c), 1))
    )
    expected = np.asarray(jax_f(x, u, theta))
    expected_jac = np.asarray(jax_jac(x, u, theta))
    for i in range(x.shape[0]):
        got = np.asarray(f(x[i], u[i], theta[i])).ravel()
        scale = 1.0 + np.abs(expected[i]).max()
        np.testing.assert_allclose(got, expected[i], rtol=0, atol=1e-12 * scale)
        got_jac = np.asarray(jac(x[i], u[i], theta[i]))
        jscale = 1.0 + np.abs(expected_jac[i]).max()
        np.testing.assert_allclose(got_jac, expected_jac[i], rtol=0, atol=1e-10 * jscale)


def test_casadi_dynamics_of_the_glider_is_the_transcription(plant):
    assert casadi_dynamics(plant) is glider_dynamics_casadi
    assert plant.dynamics is glider_dynamics


def test_prediction_is_rk4_of_the_model(nmpc, plant):
    """The shooting map is one RK4 step of the JAX model per interval."""
    from asap.integrators import rk4_step

    rng = np.random.default_rng(3)
    controls = rng.uniform(plant.lower, plant.upper, (nmpc.N, 2))
    x = np.asarray(X0)
    theta = jnp.asarray(plant.params)

    @jax.jit
    def rollout(x, us):
        def body(y, u):
            y = rk4_step(lambda z, t: plant.f(z, u, theta), y, 0.0, TS)
            return y, y

        return jax.lax.scan(body, x, us)[1]

    expected = np.concatenate([x[None], np.asarray(rollout(jnp.asarray(x), controls))])
    np.testing.assert_allclose(nmpc.predict(x, controls), expected, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------- closed loop
def test_tracks_the_glider_reference(nmpc, plant):
    """40 s with the true model, from the glider study's initial state.

    Bound 0.05 m RMSE: measured 0.015 m here over 40 s (0.017 m over 60 s; the
    CasADi/IPOPT anchor: 0.014 m over 400 s), so the bound leaves 3x for platform
    differences in IPOPT's path while failing on anything that tracks poorly: the
    reference moves 8 m forward and dives 2.7 m in 40 s, and SAC's oracle in the
    glider study reaches 0.03 m.
    """
    result = run_nmpc(plant, nmpc, X0, 40.0)
    K = 400
    assert result.state.shape == (K + 1, 6)
    assert result.control.shape == (K, 2)
    assert result.reference.shape == (K + 1, 6)
    assert result.cycle_time.shape == (K,) and np.all(result.cycle_time > 0.0)
    np.testing.assert_allclose(result.time, np.arange(K + 1) * TS)
    np.testing.assert_allclose(result.reference[:, 0], 0.2 * result.time)
    assert not result.diverged
    assert np.all(result.control >= plant.lower) and np.all(result.control <= plant.upper)
    assert result.info["success"].mean() > 0.95
    assert result.info["theta"].shape == (K, 18)
    assert result.meta["controller"] == "nmpc" and result.meta["adaptive"] is False
    rmse = position_rmse(result)
    assert rmse < 0.05, rmse
    # the running cost is the study's: 1/2 e^T Q e along the true motion
    e = result.state[:, :2] - result.reference[:, :2]
    np.testing.assert_allclose(result.running_cost, 0.5e4 * np.sum(e**2, axis=1), rtol=1e-9)
    assert result.total_cost > 0.0


def test_result_saves_and_loads(nmpc, plant, tmp_path):
    result = run_nmpc(plant, nmpc, X0, 1.0)
    loaded = SimulationResult.load(result.save(tmp_path / "nmpc"))
    np.testing.assert_array_equal(loaded.state, result.state)
    assert list(loaded.info["status"]) == list(result.info["status"])
    assert loaded.meta["controller"] == "nmpc"


def test_rate_limits_are_constraints(plant):
    """With m0 limited to 0.02 kg/s, no step of the plan or of the applied control
    exceeds 0.002 kg, starting from the actuator's position."""
    rate = 0.02
    nmpc = NMPC(plant, glider_cost(), 3.0, TS, rate_limits={"m0": rate})
    u0 = np.array([0.0, 0.05])
    result = run_nmpc(plant, nmpc, X0, 2.0, u0=u0)
    m0 = np.concatenate([[u0[1]], result.control[:, 1]])
    assert np.max(np.abs(np.diff(m0))) <= rate * TS * (1 + 1e-9)
    # the NMPC does not need the full range, it needs the track; but it moved
    assert np.ptp(m0) > 0.0
    nmpc.reset()
    solution = nmpc.solve(0.0, X0, u_prev=[0.0, 0.0])
    assert solution.success, solution.status
    plan = np.concatenate([[0.0], solution.controls[:, 1]])
    assert np.max(np.abs(np.diff(plan))) <= rate * TS + 1e-7
    assert result.meta["nmpc_rate_limits"] == {"rp1": None, "m0": rate}


def test_plant_side_rate_limits(nmpc, plant):
    """Without the constraint, a slow actuator receives less than was commanded."""
    result = run_nmpc(plant, nmpc, X0, 2.0, rate_limits={"m0": 0.02})
    commanded = result.info["commanded_control"]
    m0 = np.concatenate([[0.0], result.control[:, 1]])
    assert np.max(np.abs(np.diff(m0))) <= 0.002 * (1 + 1e-9)
    assert np.max(np.abs(commanded[:, 1] - result.control[:, 1])) > 0.0
    assert result.meta["rate_limits"] == {"rp1": None, "m0": 0.02}


def test_adaptive_variant_passes_each_estimate(nmpc, plant):
    """The certainty-equivalent variant: the NMPC at sample k uses the estimate after
    the update with x_k and the control held over the sample before."""
    lp = LinearParameterisation(plant)
    est = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=5e4), ts=TS)
    theta0 = 1.25 * plant.params
    result = run_nmpc(plant, nmpc, X0, 2.0, theta0=theta0, estimator=est)
    used = result.info["theta"]
    assert result.meta["adaptive"] is True
    assert not np.allclose(used[-1], theta0)
    assert np.any(np.isfinite(result.info["prediction_error"]))

    np.testing.assert_allclose(used, replayed_estimates(est, theta0, result), rtol=1e-9)


def test_callable_model_matches_the_system(nmpc, plant):
    """A model passed as a CasADi callable builds the same problem."""
    other = NMPC(
        glider_dynamics_casadi,
        glider_cost(),
        3.0,
        TS,
        n_states=6,
        n_inputs=2,
        n_params=18,
        theta=plant.params,
        input_bounds=plant.input_bounds,
        input_names=plant.input_names,
    )
    nmpc.reset()
    a = nmpc.solve(5.0, X0)
    b = other.solve(5.0, X0)
    np.testing.assert_allclose(a.controls, b.controls, atol=1e-8)
    assert a.success and b.success
    assert abs(a.control[1]) <= M0_BOUND


def test_parameters_change_without_rebuilding(nmpc, plant):
    nmpc.reset()
    a = nmpc.solve(20.0, X0)
    nmpc.reset()
    b = nmpc.solve(20.0, X0, theta=0.5 * plant.params)
    assert not np.allclose(a.states, b.states)


# ---------------------------------------------------------------------- bad arguments
def test_bad_arguments(plant, nmpc):
    cost = glider_cost()
    with pytest.raises(TypeError, match="no CasADi transcription"):
        NMPC(cart_pendulum(), QuadraticTrackingCost(np.ones(4), np.ones(4), np.zeros(4)))
    with pytest.raises(TypeError, match="model must be"):
        NMPC("glider", cost)
    with pytest.raises(ValueError, match="n_states must be a positive integer"):
        NMPC(glider_dynamics_casadi, cost, n_inputs=2, n_params=18, theta=plant.params)
    with pytest.raises(ValueError, match="theta is required"):
        NMPC(glider_dynamics_casadi, cost, n_states=6, n_inputs=2, n_params=18)
    with pytest.raises(ValueError, match="must return 6 values"):
        NMPC(lambda x, u, th: x[:3], cost, n_states=6, n_inputs=2, n_params=0)
    with pytest.raises(TypeError, match="dynamics failed"):
        NMPC(lambda x, u, th: x[9], cost, n_states=6, n_inputs=2, n_params=0)
    with pytest.raises(TypeError, match="QuadraticTrackingCost"):
        NMPC(plant, Cost(lambda x, t: jnp.sum(x**2)))
    with pytest.raises(ValueError, match="cost has 4 states"):
        NMPC(plant, QuadraticTrackingCost(np.ones(4), np.ones(4), np.zeros(4)))
    with pytest.raises(ValueError, match="multiple of ts"):
        NMPC(plant, cost, horizon=3.05, ts=0.1)
    with pytest.raises(ValueError, match="ts must be"):
        NMPC(plant, cost, ts=-0.1)
    with pytest.raises(ValueError, match="warm_start"):
        NMPC(plant, cost, warm_start="yes")
    with pytest.raises(ValueError, match="R must be positive semidefinite"):
        NMPC(plant, cost, R=-1.0)
    with pytest.raises(ValueError, match="rate_limits must be positive"):
        NMPC(plant, cost, rate_limits=[0.01, -1.0])
    with pytest.raises(ValueError, match="unknown inputs"):
        NMPC(plant, cost, rate_limits={"pump": 0.01})
    with pytest.raises(ValueError, match="max_iter"):
        NMPC(plant, cost, max_iter=0)
    with pytest.raises(ValueError, match="theta must have length 18"):
        nmpc.solve(0.0, X0, theta=np.ones(3))
    with pytest.raises(ValueError, match="x must have length 6"):
        nmpc.solve(0.0, X0[:4])
    with pytest.raises(TypeError, match="plant must be an asap.System"):
        run_nmpc("glider", nmpc, X0, 1.0)
    with pytest.raises(TypeError, match="nmpc must be"):
        run_nmpc(plant, object(), X0, 1.0)
    with pytest.raises(ValueError, match="plant has 4 states"):
        run_nmpc(cart_pendulum(), nmpc, np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="at least one sample"):
        run_nmpc(plant, nmpc, X0, 0.05)
    with pytest.raises(TypeError, match="estimator must be"):
        run_nmpc(plant, nmpc, X0, 1.0, estimator=object())
    lp = LinearParameterisation(plant)
    slow = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown), ts=0.2)
    with pytest.raises(ValueError, match="estimator.ts"):
        run_nmpc(plant, nmpc, X0, 1.0, estimator=slow)
    with pytest.raises(ValueError, match="substeps"):
        run_nmpc(plant, nmpc, X0, 1.0, substeps=0)
    assert math.isfinite(nmpc.horizon)


# ---------------------------------------------------------------------- the fish
def test_casadi_fish_equals_jax_fish():
    """Both transcriptions against the JAX model, values and Jacobians, on swimming,
    turning and sway-only states, at rest, and with inputs in and beyond the tail's
    range."""
    rng = np.random.default_rng(5)
    count = 48
    speed = rng.uniform(0.0, 0.2, count)
    slip = rng.uniform(-0.6, 0.6, count)
    x = np.column_stack([rng.uniform(-1, 1, count), rng.uniform(-1, 1, count),
                         rng.uniform(-3, 3, count), speed * np.cos(slip),
                         speed * np.sin(slip), rng.uniform(-0.3, 0.3, count)])
    x[:2, 3:5] = 0.0  # at rest: the frozen speed and sideslip
    x[2, 3] = 0.0  # sway only
    tail = np.column_stack([rng.uniform(0.0, 0.6, count), rng.uniform(-0.9, 0.9, count)])
    theta = np.asarray(FISH_THETA) * rng.uniform(0.4, 1.6, (count, 11))
    xs, us, th = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("t", 11)
    for casadi_fn, jax_fn in (
        (fish_dynamics_casadi, lambda a, w, t: rf.fish_dynamics(a, w, t, rf.OMEGA_A_STUDY)),
        (fish_tail_dynamics_casadi, lambda a, u, t: rf.fish_dynamics(
            a, rf.virtual_inputs(u[0], u[1]), t, rf.OMEGA_A_STUDY)),
    ):
        inputs = tail if casadi_fn is fish_tail_dynamics_casadi else np.asarray(
            rf.virtual_inputs(tail[:, 0], tail[:, 1]))
        expr = casadi_fn(xs, us, th)
        f = ca.Function("f", [xs, us, th], [expr])
        jac = ca.Function("j", [xs, us, th], [ca.jacobian(expr, ca.vertcat(xs, us))])
        expected = np.asarray(jax.vmap(jax_fn)(x, inputs, theta))
        expected_jac = np.asarray(jax.vmap(
            lambda a, b, c, fn=jax_fn: jnp.concatenate(jax.jacfwd(fn, (0, 1))(a, b, c), 1)
        )(x, inputs, theta))
        for i in range(count):
            got = np.asarray(f(x[i], inputs[i], theta[i])).ravel()
            scale = 1.0 + np.abs(expected[i]).max()
            np.testing.assert_allclose(got, expected[i], rtol=0, atol=1e-12 * scale)
            got_jac = np.asarray(jac(x[i], inputs[i], theta[i]))
            assert np.all(np.isfinite(got_jac))
            jscale = 1.0 + np.abs(expected_jac[i]).max()
            np.testing.assert_allclose(got_jac, expected_jac[i], rtol=0, atol=1e-10 * jscale)


def fish_tail_nmpc(horizon: float = 2.0) -> NMPC:
    return NMPC(fish_tail_dynamics_casadi, fish_cost(), horizon, FISH_TS, R=1e-2,
                input_bounds=([0.0, -rf.MAX_BIAS], [rf.MAX_AMPLITUDE, rf.MAX_BIAS]),
                theta=FISH_THETA, n_states=6, n_inputs=2, n_params=11)


def tail_to_w(u):
    return rf.virtual_inputs(u[0], u[1])


def test_an_nmpc_in_the_tails_inputs_drives_the_fish_through_its_virtual_inputs():
    """The plant and the estimator get the virtual inputs of the NMPC's amplitude and
    bias, which stay inside the tail's range; the certainty-equivalent estimate at each
    sample is the estimator's replay on the mapped inputs."""
    plant = rf.robotic_fish(FISH_THETA, rf.OMEGA_A_STUDY)
    lp = LinearParameterisation(plant)
    est = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e8), ts=FISH_TS)
    theta0 = 1.5 * np.asarray(FISH_THETA)
    result = run_nmpc(plant, fish_tail_nmpc(), FISH_X0, 4.0, theta0=theta0, estimator=est,
                      plant_input=tail_to_w)
    tail = result.info["nmpc_control"]
    assert tail.shape == (20, 2)
    assert np.all(tail[:, 0] >= -1e-9) and np.all(tail[:, 0] <= rf.MAX_AMPLITUDE + 1e-9)
    assert np.all(np.abs(tail[:, 1]) <= rf.MAX_BIAS + 1e-9)
    np.testing.assert_allclose(result.control, np.asarray(jax.vmap(tail_to_w)(tail)),
                               rtol=0, atol=1e-15)
    assert np.any(tail[:, 0] > 0.01)  # the tail flaps

    np.testing.assert_allclose(result.info["theta"], replayed_estimates(est, theta0, result),
                               rtol=1e-9)


def test_bad_plant_inputs_are_refused():
    plant = rf.robotic_fish(FISH_THETA, rf.OMEGA_A_STUDY)
    nmpc = fish_tail_nmpc(0.4)
    with pytest.raises(ValueError, match="cannot be combined with plant_input"):
        run_nmpc(plant, nmpc, FISH_X0, 1.0, plant_input=tail_to_w, rate_limits=[1.0, 1.0])
    with pytest.raises(ValueError, match="plant_input must map the NMPC's 2 inputs"):
        run_nmpc(plant, nmpc, FISH_X0, 1.0, plant_input=lambda u: u[:1])
    with pytest.raises(TypeError, match="plant_input must be callable"):
        run_nmpc(plant, nmpc, FISH_X0, 1.0, plant_input="virtual")
