"""Gymnasium's Pendulum-v1 controlled by asap: the true model, and adaptive from a 2-fold error.

    python examples/pendulum_v1.py                 # 100 episodes (seeds 0-99), both orders
    python examples/pendulum_v1.py --quick         # 3 short episodes (ASAP_EXAMPLES_QUICK=1 too)
    python examples/pendulum_v1.py --estimators    # also: which estimator on this plant

Pendulum-v1 (gymnasium/envs/classic_control/pendulum.py) advances its pendulum by a
semi-implicit Euler step of 0.05 s, with the angle theta from upright:

    rate[k+1]  = clip(rate[k] + (3 g / (2 l) sin(theta[k]) + 3 / (m l^2) u[k]) dt, -8, 8)
    theta[k+1] = theta[k] + rate[k+1] dt

with g = 10, m = l = 1 and the torque u clipped to [-2, 2]. The controller's model is the
continuous pendulum in the lumps theta = (3 g / (2 l), 3 / (m l^2)) = (15, 3), with the
torque's clip as its input bounds; the reward -(theta^2 + 0.1 rate^2 + 0.001 u^2) is its
cost (Q = diag(2, 0.2): the cost carries a factor 1/2). The adaptive controller estimates
both lumps from 2 theta* with a DiscreteEstimator on the environment's own update, which
it regresses on exactly.
"""

from __future__ import annotations

import argparse
import os

import gymnasium
import jax.numpy as jnp
import numpy as np

import asap
import asap.gym
from asap.estimation import (
    DiscreteEstimator,
    DiscreteParameterisation,
    DiscreteRLS,
    LinearParameterisation,
    OnlineEstimator,
)
from asap.provenance import machine_info
from asap.simulation import DiscretePlant

DT = 0.05
THETA = {"gravity_term": 15.0, "torque_gain": 3.0}  # 3 g / (2 l), 3 / (m l^2)
SETTINGS = {1: {"R": 0.002, "max_duration": 4 * DT}, 2: {"R": 0.002, "max_duration": 4 * DT}}
HORIZON = 1.0


def pendulum(x, u, theta):
    """The continuous pendulum: angle from upright (rad) and rate (rad/s), torque u (N m)."""
    return jnp.array([x[1], theta[0] * jnp.sin(x[0]) + theta[1] * u[0]])


def pendulum_step(x, u, theta):
    """Pendulum-v1's own update over one step, in the same parameters."""
    rate = jnp.clip(x[1] + (theta[0] * jnp.sin(x[0]) + theta[1] * u[0]) * DT, -8.0, 8.0)
    return jnp.array([x[0] + rate * DT, rate])


def obs_to_state(obs):
    """(cos theta, sin theta, rate) -> (theta, rate)."""
    return np.array([np.arctan2(obs[1], obs[0]), obs[2]])


MODEL = asap.System(
    pendulum, 2, 1, THETA, state_names=("theta", "rate"), input_names=("torque",),
    input_bounds=(-2.0, 2.0), state_scale=(3.0, 8.0), name="pendulum",
)
STEP = DiscretePlant(
    pendulum_step, 2, 1, DT, params=THETA, state_names=("theta", "rate"),
    input_names=("torque",), input_bounds=(-2.0, 2.0), state_scale=(3.0, 4.0),
    name="pendulum_v1_step",
)
COST = asap.QuadraticTrackingCost(Q=[2.0, 0.2], P=[0.0, 0.0], reference=[0.0, 0.0],
                                  angle_states=(0,))


def controller(order: int) -> asap.SAC:
    return asap.SAC(MODEL, COST, horizon=HORIZON, ts=DT, order=order, **SETTINGS[order])


def estimator(kind: str = "discrete", p0: float = 1e4):
    """``"discrete"``: the environment's update regressed on exactly; ``"foh"``, ``"zoh"``,
    ``"zoh-0.1"``: the continuous model through the filters (hold, pole 1 or 0.1)."""
    if kind == "discrete":
        return DiscreteEstimator(DiscreteParameterisation(STEP, rows=("rate",)),
                                 DiscreteRLS(2, p0=p0))
    hold, _, pole = kind.partition("-")
    return OnlineEstimator(LinearParameterisation(MODEL), DiscreteRLS(2, p0=p0), ts=DT,
                           hold=hold, pole=float(pole or 1.0))


def summary(label: str, runs: list) -> dict:
    returns = np.array([r.meta["return"] for r in runs])
    step_ms = 1e3 * np.median(np.concatenate([r.cycle_time for r in runs]))
    print(f"{label:34s} mean return {returns.mean():8.1f} (min {returns.min():7.1f}) over "
          f"{len(runs)} episodes, median step {step_ms:.3f} ms")
    return {"mean_return": float(returns.mean()), "step_ms": float(step_ms)}


def parameter_errors(runs: list, times=(0.4, 1.0)) -> dict:
    """Median over the episodes of the largest relative parameter error at ``times`` (s)
    and at the end of the episode."""
    def at(theta, k):
        return np.abs(theta[min(k, len(theta) - 1)] / MODEL.params - 1).max()

    out = {f"{t:g} s": float(np.median([at(r.info["theta"], round(t / DT)) for r in runs]))
           for t in times}
    out["the end"] = float(np.median([at(r.info["theta"], -1) for r in runs]))
    return out


def errors(runs: list) -> dict:
    error = parameter_errors(runs)
    print(" " * 34, "median largest parameter error",
          ", ".join(f"{e:.3f} at {t}" for t, e in error.items()))
    return error


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 episodes of 60 steps")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (seeds 0..N-1)")
    parser.add_argument("--orders", type=int, nargs="+", default=[1, 2], choices=[1, 2])
    parser.add_argument("--estimators", action="store_true",
                        help="compare the estimators on this plant (first order)")
    args = parser.parse_args(argv)
    quick = args.quick or os.environ.get("ASAP_EXAMPLES_QUICK") == "1"
    episodes = args.episodes or (3 if quick else 100)
    max_steps = 60 if quick else None
    env = gymnasium.make("Pendulum-v1")
    figures = {}
    for order in args.orders:
        sac = controller(order)
        runs = asap.gym.run_episodes(env, sac, episodes, seed=0, obs_to_state=obs_to_state,
                                     max_steps=max_steps)
        figures[f"true model, order {order}"] = summary(f"true model, order {order}", runs)
        adaptive = asap.AdaptiveSAC(sac, estimator())
        runs = asap.gym.run_episodes(env, adaptive, episodes, seed=0, obs_to_state=obs_to_state,
                                     theta=2.0 * MODEL.params, max_steps=max_steps)
        label = f"adaptive from 2 theta*, order {order}"
        figures[label] = summary(label, runs) | {"error": errors(runs)}
    if args.estimators:
        for kind in ("discrete", "foh", "zoh", "zoh-0.1"):
            adaptive = asap.AdaptiveSAC(controller(1), estimator(kind))
            runs = asap.gym.run_episodes(env, adaptive, min(episodes, 20), seed=0,
                                         obs_to_state=obs_to_state, theta=2.0 * MODEL.params,
                                         max_steps=max_steps)
            label = f"estimator {kind}, order 1"
            figures[label] = summary(label, runs) | {"error": errors(runs)}
    machine = machine_info()
    print(f"measured {machine['date']} at commit {machine['commit']}, {machine['cpus']} x "
          f"{machine['cpu_model']}, load average {machine['load_average_1_5_15'][0]}")
    return figures


if __name__ == "__main__":
    main()
