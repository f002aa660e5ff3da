"""asap.gym: the Gymnasium loop, the robots as environments, and the optional import."""

import subprocess
import sys
import warnings

import gymnasium
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import asap
import asap.gym
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.gym import CartPendulumEnv, GliderEnv, ModelEnv, RoboticFishEnv, run_episodes
from asap.models import cart_pendulum
from asap.studies.cart_pendulum import START, TS, swing_up_cost


def pendulum(x, u, theta):
    return jnp.array([x[1], theta[0] * jnp.sin(x[0]) + theta[1] * u[0]])


def obs_to_state(obs):
    return np.array([np.arctan2(obs[1], obs[0]), obs[2]])


@pytest.fixture(scope="module")
def pendulum_v1():
    model = asap.System(pendulum, 2, 1, {"a": 15.0, "b": 3.0}, input_bounds=(-2.0, 2.0),
                        state_names=("theta", "rate"), input_names=("torque",),
                        state_scale=(3.0, 8.0))
    cost = asap.QuadraticTrackingCost(Q=[2.0, 0.2], P=[0.0, 0.0], reference=[0.0, 0.0],
                                      angle_states=(0,))
    sac = asap.SAC(model, cost, horizon=1.0, ts=0.05, order=1, R=0.002, max_duration=0.2)
    return gymnasium.make("Pendulum-v1"), model, cost, sac


def test_importing_asap_does_not_import_gymnasium():
    code = "import sys, asap; print('gymnasium' in sys.modules, 'asap.gym' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"]


@pytest.mark.parametrize("env_id, cls", [
    ("asap/CartPendulum-v0", CartPendulumEnv),
    ("asap/Glider-v0", GliderEnv),
    ("asap/RoboticFish-v0", RoboticFishEnv),
])
def test_the_robots_are_registered_gymnasium_environments(env_id, cls):
    env = gymnasium.make(env_id)
    assert isinstance(env.unwrapped, cls)
    assert env.spec.max_episode_steps == env.unwrapped.max_steps
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its advice on normalised and bounded boxes
        check_env(env.unwrapped)
    inner = env.unwrapped
    obs, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, again)
    assert obs.shape == (inner.system.n_states + int(inner.time_in_observation),)
    np.testing.assert_array_equal(inner.obs_to_state(obs), inner.state)
    # the action box is the model's input box; an action outside it is clipped
    np.testing.assert_array_equal(env.action_space.low, inner.system.lower)
    _, reward, terminated, truncated, info = env.step(env.action_space.high * 10)
    assert reward <= 0.0 and not terminated and not truncated
    assert info["t"] == pytest.approx(inner.ts)
    env.close()


def test_an_environment_of_a_model_reproduces_simulate():
    """CartPendulumEnv, started exactly at the study's start, under SAC: the states and the
    return are those of asap.simulate (the same RK4 plant and cost over each step)."""
    env = CartPendulumEnv(reset_noise=0.0, max_steps=45)
    sac = asap.SAC(cart_pendulum(), swing_up_cost(), horizon=1.2, ts=TS, order=1, R=0.3)
    (episode,) = run_episodes(env, sac)
    reference = asap.simulate(cart_pendulum(), sac, START, 45 * TS)
    np.testing.assert_allclose(episode.state, reference.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(episode.control, reference.control, rtol=0, atol=1e-12)
    assert episode.meta["return"] == pytest.approx(-reference.total_cost, rel=1e-10)
    assert episode.meta["truncated"] and not episode.meta["terminated"]
    assert episode.meta["plant"] == "CartPendulumEnv" and episode.meta["ts_source"] == (
        "env.unwrapped.dt"
    )


def test_the_loop_returns_one_result_per_episode(pendulum_v1):
    env, model, cost, sac = pendulum_v1
    runs = run_episodes(env, sac, 3, seed=10, obs_to_state=obs_to_state, max_steps=20,
                        meta={"label": "test"})
    assert len(runs) == 3 and [r.meta["seed"] for r in runs] == [10, 11, 12]
    for r in runs:
        assert r.state.shape == (21, 2) and r.control.shape == (20, 1)
        assert r.info["reward"].shape == (20,) and r.cycle_time.shape == (20,)
        assert np.all(r.cycle_time > 0) and np.all(r.info["env_step_time"] > 0)
        assert r.meta["return"] == pytest.approx(r.info["reward"].sum())
        assert r.meta["steps"] == 20 and r.meta["label"] == "test"
        assert r.meta["engine"] == "gymnasium" and r.meta["ts"] == 0.05
        assert np.all(np.abs(r.control) <= 2.0)
        # Pendulum-v1's reward is minus the cost the controller was given, per step
        rewards = -(np.asarray(asap.cost.wrap_angle(r.state[:-1, 0])) ** 2
                    + 0.1 * r.state[:-1, 1] ** 2 + 0.001 * r.control[:, 0] ** 2)
        np.testing.assert_allclose(r.info["reward"], rewards, rtol=1e-5, atol=1e-5)
    assert runs[0].meta["return"] != runs[1].meta["return"]  # different starts
    again = run_episodes(env, sac, 1, seed=10, obs_to_state=obs_to_state, max_steps=20)[0]
    np.testing.assert_array_equal(again.state, runs[0].state)


def test_the_loop_drives_the_adaptive_controller(pendulum_v1):
    env, model, _, sac = pendulum_v1
    estimator = OnlineEstimator(LinearParameterisation(model), DiscreteRLS(2, p0=1e4), ts=0.05,
                                hold="zoh", pole=0.1)
    adaptive = asap.AdaptiveSAC(sac, estimator)
    (run,) = run_episodes(env, adaptive, seed=0, obs_to_state=obs_to_state, max_steps=40,
                          theta=2.0 * model.params)
    np.testing.assert_array_equal(run.info["theta"][0], 2.0 * model.params)
    assert np.abs(run.info["theta"][-1] / model.params - 1).max() < 0.2


def test_a_controller_at_another_period_is_refused(pendulum_v1):
    env, model, cost, _ = pendulum_v1
    fast = asap.SAC(model, cost, horizon=1.0, ts=0.025, order=1)
    with pytest.raises(ValueError, match="must equal the environment's step .0.05 s, from "
                                         "env.unwrapped.dt"):
        run_episodes(env, fast, obs_to_state=obs_to_state)
    with pytest.raises(ValueError, match="contradicts the environment's step"):
        run_episodes(env, fast, obs_to_state=obs_to_state, ts=0.025)


def test_the_step_comes_from_ts_or_the_frame_rate_when_dt_is_missing():
    class Stepless(gymnasium.Env):
        metadata = {"render_fps": 20}
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float64)

    env = Stepless()
    assert asap.gym.environment_step(env) == (0.05, "1/render_fps")
    assert asap.gym.environment_step(env, ts=0.1) == (0.1, "ts")
    env.metadata = {}
    with pytest.raises(ValueError, match="give it as ts="):
        asap.gym.environment_step(env)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"obs_to_state": None}, ValueError, "obs_to_state must give the controller's state, "
                                        "shape \\(2,\\)"),
    ({"obs_to_state": "angle"}, TypeError, "obs_to_state must be callable"),
    ({"episodes": 0}, ValueError, "episodes must be a positive integer"),
    ({"max_steps": 0}, ValueError, "max_steps"),
    ({"seed": 1.5}, TypeError, "seed must be an integer"),
    ({"theta": [1.0]}, ValueError, "theta must have length 2"),
])
def test_bad_loop_arguments_are_refused_naming_them(pendulum_v1, kwargs, error, match):
    env, _, _, sac = pendulum_v1
    args = {"obs_to_state": obs_to_state} | kwargs
    with pytest.raises(error, match=match):
        run_episodes(env, sac, **args)


def test_a_model_whose_inputs_leave_the_action_box_is_refused(pendulum_v1):
    env, model, cost, _ = pendulum_v1
    wide = asap.System(pendulum, 2, 1, model.params, input_bounds=(-5.0, 5.0))
    sac = asap.SAC(wide, cost, horizon=1.0, ts=0.05, order=1)
    with pytest.raises(ValueError, match="reach outside the environment's action box"):
        run_episodes(env, sac, obs_to_state=obs_to_state)
    # an action map is the caller's statement of how one box maps onto the other
    (run,) = run_episodes(env, sac, obs_to_state=obs_to_state, max_steps=2,
                          action_map=lambda u: np.clip(u, -2, 2).astype(np.float32))
    assert run.meta["steps"] == 2
    with pytest.raises(TypeError, match="gymnasium.Env"):
        run_episodes(object(), sac)


def test_bad_model_environments_are_refused():
    system, cost = cart_pendulum(), swing_up_cost()
    unbounded = asap.System(pendulum, 2, 1, [15.0, 3.0])
    with pytest.raises(ValueError, match="finite input_bounds"):
        ModelEnv(unbounded, cost, 0.05, [0.0, 0.0])
    with pytest.raises(ValueError, match="x0 must have length 4"):
        ModelEnv(system, cost, 0.05, [0.0, 0.0])
    with pytest.raises(ValueError, match="reset_noise"):
        ModelEnv(system, cost, 0.05, START, reset_noise=-1.0)
    env = ModelEnv(system, cost, 0.05, START)
    with pytest.raises(ValueError, match="unknown \\['start'\\]"):
        env.reset(options={"start": START})
