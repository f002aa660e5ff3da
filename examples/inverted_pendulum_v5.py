"""MuJoCo's InvertedPendulum-v5 controlled by asap: the true model, and adaptive from a
wrong actuator gain.

    python examples/inverted_pendulum_v5.py              # 10 episodes, both orders
    python examples/inverted_pendulum_v5.py --quick      # 2 short episodes (ASAP_EXAMPLES_QUICK=1)
    python examples/inverted_pendulum_v5.py --estimators # also: which hold and p0 for the gain

InvertedPendulum-v5 (gymnasium/envs/mujoco/inverted_pendulum_v5.py and
assets/inverted_pendulum.xml) is a cart on a slider (joint range +-1 m) carrying a pole on a
hinge, both joints damped (1 N s/m, 1 N m s), a motor of gear 100 on the slider with its
control clipped to [-3, 3], MuJoCo's RK4 at 0.02 s, two steps per environment step
(dt = 0.04 s). The episode ends when the pole leaves +-0.2 rad, or after 1000 steps; the
reward is 1 a step. The model below is the Lagrangian of that cart-pole,

    (m_c + m_p) xdd + m_p (o_z cos a - o_x sin a) add - m_p (o_x cos a + o_z sin a) ad^2
        = k u - b xd
    m_p (o_z cos a - o_x sin a) xdd + (I + m_p (o_x^2 + o_z^2)) add
        = m_p g (o_x cos a + o_z sin a) - b ad

with the masses, the pole's centre of mass (o_x, o_z) and inertia I that MuJoCo computes from
the XML's capsules (read from the compiled model), and the actuator gain k the parameter.
The adaptive controller starts from k = 400, four times the true 100, and estimates it
through the filters of OnlineEstimator: MuJoCo integrates the continuous dynamics (RK4 at
0.02 s), which is what the filters' default first-order hold assumes between samples.
"""

from __future__ import annotations

import argparse
import os

import gymnasium
import jax.numpy as jnp
import numpy as np

import asap
import asap.gym
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.provenance import machine_info

ENV = gymnasium.make("InvertedPendulum-v5")
_mj = ENV.unwrapped.model
CART_MASS, POLE_MASS = float(_mj.body_mass[1]), float(_mj.body_mass[2])
OX, OZ = float(_mj.body_ipos[2][0]), float(_mj.body_ipos[2][2])  # pole's centre of mass, m
POLE_INERTIA = float(_mj.body_inertia[2][0])  # about the hinge's axis, at the centre of mass
DAMPING = float(_mj.dof_damping[0])
GRAVITY = 9.81
GAIN = float(_mj.actuator_gear[0, 0])
DT = float(ENV.unwrapped.dt)
SETTINGS = {1: {"max_duration": 4 * DT}, 2: {"max_duration": 2 * DT}}
GAIN_GUESS = 4.0 * GAIN


def cart_pole(x, u, theta):
    """Cart position (m), pole angle (rad), their rates; u the motor's control in [-3, 3]."""
    (gain,) = theta
    _, angle, velocity, rate = x
    c, s = jnp.cos(angle), jnp.sin(angle)
    m12 = POLE_MASS * (OZ * c - OX * s)
    m22 = POLE_INERTIA + POLE_MASS * (OX**2 + OZ**2)
    f1 = gain * u[0] - DAMPING * velocity + POLE_MASS * (OX * c + OZ * s) * rate**2
    f2 = POLE_MASS * GRAVITY * (OX * c + OZ * s) - DAMPING * rate
    total = CART_MASS + POLE_MASS
    det = total * m22 - m12**2
    return jnp.array([velocity, rate, (m22 * f1 - m12 * f2) / det, (total * f2 - m12 * f1) / det])


MODEL = asap.System(
    cart_pole, 4, 1, {"gain": GAIN}, state_names=("cart_x", "angle", "cart_v", "rate"),
    input_names=("control",), input_bounds=(-3.0, 3.0), state_scale=(0.5, 0.2, 1.0, 1.0),
    name="inverted_pendulum",
)
COST = asap.QuadraticTrackingCost(Q=[3.0, 100.0, 1.0, 10.0], P=[0.0] * 4, reference=[0.0] * 4)


def controller(order: int) -> asap.SAC:
    return asap.SAC(MODEL, COST, horizon=1.0, ts=DT, order=order, R=1.0, **SETTINGS[order])


def estimator(hold: str = "foh", pole: float = 1.0, p0: float | None = None) -> OnlineEstimator:
    """The gain through the filters; ``p0`` by default 1e6 times the guess squared (p0 is
    the prior variance of the estimate, in the parameter's units squared)."""
    p0 = 1e6 * GAIN_GUESS**2 if p0 is None else p0
    lp = LinearParameterisation(MODEL, unknown=("gain",))
    return OnlineEstimator(lp, DiscreteRLS(1, p0=p0), ts=DT, pole=pole, hold=hold)


def summary(label: str, runs: list) -> dict:
    returns = np.array([r.meta["return"] for r in runs])
    step_ms = 1e3 * np.median(np.concatenate([r.cycle_time for r in runs]))
    cart = max(float(np.abs(r.state[:, 0]).max()) for r in runs)
    print(f"{label:40s} mean return {returns.mean():7.1f} (min {returns.min():5.0f}) over "
          f"{len(runs)} episodes, largest |cart x| {cart:.2f} m, median step {step_ms:.3f} ms")
    return {"mean_return": float(returns.mean()), "min_return": float(returns.min()),
            "step_ms": float(step_ms)}


def gains(runs: list, times=(0.2, 0.4, 1.0)) -> dict:
    """The median gain estimate over the episodes at ``times`` (s) and at the end."""
    def at(r, k):
        theta = r.info["theta"][:, 0]
        return theta[min(k, len(theta) - 1)]

    out = {f"{t:g} s": float(np.median([at(r, round(t / DT)) for r in runs])) for t in times}
    out["the end"] = float(np.median([at(r, -1) for r in runs]))
    print(" " * 40, "median gain estimate",
          ", ".join(f"{g:.1f} at {t}" for t, g in out.items()), f"(true {GAIN:g})")
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 episodes of 100 steps")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (seeds 0..N-1)")
    parser.add_argument("--orders", type=int, nargs="+", default=[1, 2], choices=[1, 2])
    parser.add_argument("--estimators", action="store_true",
                        help="compare holds, poles and p0 on the gain (second order)")
    args = parser.parse_args(argv)
    quick = args.quick or os.environ.get("ASAP_EXAMPLES_QUICK") == "1"
    episodes = args.episodes or (2 if quick else 10)
    max_steps = 100 if quick else None
    figures = {}
    for order in args.orders:
        sac = controller(order)
        runs = asap.gym.run_episodes(ENV, sac, episodes, seed=0, max_steps=max_steps)
        figures[f"true model, order {order}"] = summary(f"true model, order {order}", runs)
        adaptive = asap.AdaptiveSAC(sac, estimator())
        runs = asap.gym.run_episodes(ENV, adaptive, episodes, seed=0, theta=[GAIN_GUESS],
                                     max_steps=max_steps)
        label = f"adaptive from gain {GAIN_GUESS:g}, order {order}"
        figures[label] = summary(label, runs) | {"gain": gains(runs)}
    if args.estimators:
        guess = GAIN_GUESS**2
        cases = [("foh", 1.0, 5e4), ("foh", 1.0, 1e2 * guess), ("foh", 1.0, 1e4 * guess),
                 ("foh", 1.0, 1e6 * guess), ("zoh", 1.0, 1e6 * guess), ("zoh", 0.1, 1e6 * guess)]
        for hold, pole, p0 in cases:
            adaptive = asap.AdaptiveSAC(controller(2), estimator(hold, pole, p0))
            runs = asap.gym.run_episodes(ENV, adaptive, min(episodes, 3), seed=0,
                                         theta=[GAIN_GUESS], max_steps=max_steps)
            label = f"{hold}, pole {pole:g}, p0 {p0:.2g}, order 2"
            figures[label] = summary(label, runs) | {"gain": gains(runs)}
    machine = machine_info()
    print(f"measured {machine['date']} at commit {machine['commit']}, {machine['cpus']} x "
          f"{machine['cpu_model']}, load average {machine['load_average_1_5_15'][0]}")
    return figures


if __name__ == "__main__":
    main()
