"""asap.integrators: the RK4 step as a loop over its stages, against the written-out step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap.integrators import RK4_NODES, integrate, rk4_stages, rk4_step


def pendulum(y, t):
    """A nonlinear, time-varying field: a forced, damped pendulum."""
    return jnp.stack([y[1], -jnp.sin(y[0]) - 0.3 * y[1] + 0.5 * jnp.cos(1.7 * t)])


Y0 = jnp.array([1.2, -0.4])


def classical_step(field, y, t, dt):
    """The textbook RK4 step, written out: what the stage loop must reproduce."""
    k1 = field(y, t)
    y2 = y + 0.5 * dt * k1
    k2 = field(y2, t + 0.5 * dt)
    y3 = y + 0.5 * dt * k2
    k3 = field(y3, t + 0.5 * dt)
    y4 = y + dt * k3
    k4 = field(y4, t + dt)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), jnp.stack([y, y2, y3, y4])


@pytest.mark.parametrize("loop", [False, True])
def test_rk4_is_fourth_order(loop):
    # the global error over a fixed interval falls by about 2^4 when dt halves
    def solve(steps):
        dt = 2.0 / steps

        def body(y, k):
            return rk4_stages(pendulum, y, k * dt, dt, loop=loop)[0], None

        return jax.lax.scan(body, Y0, jnp.arange(steps))[0]

    reference = solve(4096)
    errors = [float(jnp.max(jnp.abs(solve(n) - reference))) for n in (16, 32, 64)]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 14.0) & (ratios < 18.0)), ratios


@pytest.mark.parametrize("loop", [False, True])
def test_step_and_stages_are_the_written_out_step(loop):
    t, dt = jnp.asarray(0.3), jnp.asarray(0.1)
    y_next, stages = classical_step(pendulum, Y0, t, dt)
    y_rk4, stages_rk4 = jax.jit(lambda y: rk4_stages(pendulum, y, t, dt, loop=loop))(Y0)
    np.testing.assert_allclose(y_rk4, y_next, rtol=0, atol=1e-15)
    np.testing.assert_allclose(stages_rk4, stages, rtol=0, atol=1e-15)
    assert stages_rk4.shape == (4, 2)
    np.testing.assert_array_equal(stages_rk4[0], Y0)  # the first node is 0
    assert RK4_NODES[0] == 0.0
    np.testing.assert_allclose(rk4_step(pendulum, Y0, t, dt), y_next, rtol=0, atol=1e-15)


def test_stage_loop_differentiates_like_the_written_out_step():
    t, dt = 0.3, 0.1

    def after_three(y0, step):
        y = y0
        for k in range(3):
            y = step(pendulum, y, t + k * dt, dt)
        return jnp.sum(y**2)

    def written_out(*args):
        return classical_step(*args)[0]

    for derivative in (jax.grad, jax.hessian):
        expected = derivative(lambda y: after_three(y, written_out))(Y0)
        def looped_step(*args):
            return rk4_stages(*args, loop=True)[0]

        looped = derivative(lambda y: after_three(y, looped_step))(Y0)
        np.testing.assert_allclose(looped, expected, rtol=1e-13, atol=1e-14)


def test_integrate_returns_the_initial_point_and_every_step():
    ys = integrate(pendulum, Y0, 0.0, 0.05, 10)
    assert ys.shape == (11, 2)
    np.testing.assert_array_equal(ys[0], Y0)
    np.testing.assert_allclose(ys[1], classical_step(pendulum, Y0, 0.0, 0.05)[0], atol=1e-15)
