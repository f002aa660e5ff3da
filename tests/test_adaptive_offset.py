"""The adaptive loop settles where SAC with its converged estimate settles.

A planar quadrotor hovers to a set point from a mass 50 % wrong. The mass estimate
converges within a second; from then on the adaptive loop and SAC given the converged
estimate must hold the set point alike. With ``nominal="last"`` they did not: a step
that enters the horizon keeps the control applied in that cycle, so the uncommitted
controls of one horizon repeat in the next, and the loop's first actions, made with the
wrong mass (full thrust from the ground), kept coming back every horizon. A heavy start
circled 2-9 cm above the set point on the hover thrust's mean while SAC with the same
estimate came within 0.4 mm. ``nominal="hold"`` keeps the actuator's setting instead.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.controller import Plan
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.lqr import lqr

GRAVITY = 9.81
MASS, INERTIA = 1.0, 0.02
TS, HORIZON = 0.02, 0.5
SET_POINT = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
HOVER = np.array([MASS * GRAVITY, 0.0])
Q = np.array([10.0, 10.0, 1.0, 1.0, 1.0, 0.1])
R = np.array([0.01, 1.0])


def quadrotor(x, u, theta):
    """Planar quadrotor: position (x, z), roll phi and their rates; total thrust and
    torque as inputs; theta = (1/m, 1/J, g), linear in the first two."""
    inv_mass, inv_inertia, gravity = theta
    _, _, phi, vx, vz, rate = x
    thrust, torque = u
    return jnp.array([
        vx,
        vz,
        rate,
        -inv_mass * thrust * jnp.sin(phi),
        inv_mass * thrust * jnp.cos(phi) - gravity,
        inv_inertia * torque,
    ])


@pytest.fixture(scope="module")
def hover_loop():
    # check=False: control-affinity is not under test, and its eager check is slow
    plant = asap.System(
        quadrotor, 6, 2, {"inv_m": 1 / MASS, "inv_J": 1 / INERTIA, "g": GRAVITY},
        state_names=("x", "z", "phi", "vx", "vz", "rate"), input_names=("thrust", "torque"),
        input_bounds=([0.0, -1.0], [30.0, 1.0]), name="planar quadrotor", check=False,
    )
    cost = asap.QuadraticTrackingCost(Q, lqr(plant, Q, R, SET_POINT, HOVER).P, SET_POINT)

    def sac(nominal):
        return asap.SAC(plant, cost, HORIZON, TS, R=np.diag(R), nominal=nominal,
                        reference_input=HOVER)

    return plant, sac


def idle_cycles(sac, n_cycles):
    """The controls of cycles that insert nothing, after an 8-sample climb committed at
    the start: each applies its plan's first step (``advance`` reads only these fields)."""
    n = sac.settings.horizon_steps
    start = sac.init_state()  # zero thrust planned, the default before any action
    on = jnp.arange(n) < 8
    state = start._replace(planned=jnp.where(on[:, None], jnp.array([27.0, 0.0]),
                                             start.planned), committed=on)
    idle = Plan(**dict.fromkeys(Plan._fields))
    applied = []
    for _ in range(n_cycles):
        state = sac.advance(state, idle._replace(
            controls=state.planned, committed=state.committed, applied_control=state.planned[0]))
        applied.append(np.asarray(state.last_control[0]))
    return np.array(applied)


def test_hold_keeps_the_setting_where_last_repeats_the_horizon(hover_loop):
    _, sac = hover_loop
    n = int(HORIZON / TS)
    # "hold": the climb's thrust stays on after it runs out, as a thrust setting would
    np.testing.assert_array_equal(idle_cycles(sac("hold"), 2 * n), 27.0)
    # "last" (the studies' nominal, unchanged): the first horizon's controls come back
    last = idle_cycles(sac("last"), 2 * n)
    np.testing.assert_array_equal(last[:8], 27.0)
    np.testing.assert_array_equal(last[8:n], 0.0)
    np.testing.assert_array_equal(last[n:], last[:n])


def test_the_adaptive_loop_settles_where_sac_with_its_estimate_does(hover_loop):
    plant, sac = hover_loop
    # the mass enters the x and z rows; stacked, the z row identifies it at hover
    lp = LinearParameterisation(plant, unknown=["inv_m"], joint=True)
    adaptive = asap.AdaptiveSAC(sac("hold"), OnlineEstimator(lp, DiscreteRLS(1, p0=1e2), TS))
    scales = (1.5, 1.4, 0.5)  # heavy and light starts: the model's mass over the truth
    theta0s = np.array([[1 / (s * MASS), 1 / INERTIA, GRAVITY] for s in scales])
    x0 = np.zeros(6)
    programs = {}  # the plain runs below reuse the adaptive runs' compiled program
    adapted = asap.simulate_batch(plant, adaptive, x0, 8.0, theta0s, programs=programs,
                                  states=[adaptive.init_state(t) for t in theta0s])
    finals = np.stack([run.info["theta"][-1] for run in adapted])
    # init_state(theta, adapt=False) is SAC planning with theta throughout
    plain = asap.simulate_batch(plant, adaptive, x0, 8.0, finals, programs=programs,
                                states=[adaptive.init_state(t, adapt=False) for t in finals])
    last_second = int(round(1.0 / TS))

    def offset(run):
        return np.linalg.norm(run.state[-last_second:, :2] - SET_POINT[:2], axis=1).max()

    for scale, run_a, run_p in zip(scales, adapted, plain, strict=True):
        # the estimate converged within the first second and stayed
        mass_hat = 1 / run_a.info["theta"][[last_second, -1], 0]
        np.testing.assert_allclose(mass_hat, MASS, rtol=1e-3, err_msg=f"start {scale}")
        assert not run_a.diverged and not run_p.diverged
        assert offset(run_p) < 1e-3, scale
        # the adaptive loop holds the set point as SAC with its estimate does
        assert offset(run_a) < 3 * offset(run_p) + 1e-4, (scale, offset(run_a), offset(run_p))
