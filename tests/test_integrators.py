"""asap.integrators: the RK4 step against its tableau, written out and as a loop over stages."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap.integrators import RK4_NODES, RK4_WEIGHTS, integrate, rk4_stages, rk4_step


def pendulum(y, t):
    """A nonlinear, time-varying field: a forced, damped pendulum."""
    return jnp.stack([y[1], -jnp.sin(y[0]) - 0.3 * y[1] + 0.5 * jnp.cos(1.7 * t)])


Y0 = jnp.array([1.2, -0.4])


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
def test_step_and_stages_follow_the_tableau(loop):
    # stage i is evaluated at y + c_i dt k_{i-1}, t + c_i dt; the step is y + dt sum b_i k_i
    t, dt = jnp.asarray(0.3), jnp.asarray(0.1)
    y_next, stages = jax.jit(lambda y: rk4_stages(pendulum, y, t, dt, loop=loop))(Y0)
    assert stages.shape == (4, 2)
    np.testing.assert_array_equal(stages[0], Y0)
    rates = [pendulum(stages[i], t + RK4_NODES[i] * dt) for i in range(4)]
    for i in range(1, 4):
        np.testing.assert_allclose(
            stages[i], Y0 + RK4_NODES[i] * dt * rates[i - 1], rtol=0, atol=1e-15
        )
    expected = Y0 + dt * sum(b * k for b, k in zip(RK4_WEIGHTS, rates, strict=True))
    np.testing.assert_allclose(y_next, expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rk4_step(pendulum, Y0, t, dt), y_next, rtol=0, atol=1e-15)


def test_stage_loop_is_the_written_out_step():
    t, dt = jnp.asarray(0.3), jnp.asarray(0.1)
    written_out = rk4_stages(pendulum, Y0, t, dt)
    looped = jax.jit(lambda y: rk4_stages(pendulum, y, t, dt, loop=True))(Y0)
    for a, b in zip(looped, written_out, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)


def test_stage_loop_differentiates_like_the_written_out_step():
    t, dt = 0.3, 0.1

    def after_three(y0, loop):
        y = y0
        for k in range(3):
            y = rk4_stages(pendulum, y, t + k * dt, dt, loop=loop)[0]
        return jnp.sum(y**2)

    for derivative in (jax.grad, jax.hessian):
        written_out = derivative(lambda y: after_three(y, False))(Y0)
        looped = derivative(lambda y: after_three(y, True))(Y0)
        np.testing.assert_allclose(looped, written_out, rtol=1e-13, atol=1e-14)


def test_integrate_returns_the_initial_point_and_every_step():
    ys = integrate(pendulum, Y0, 0.0, 0.05, 10)
    assert ys.shape == (11, 2)
    np.testing.assert_array_equal(ys[0], Y0)
    np.testing.assert_allclose(ys[1], rk4_step(pendulum, Y0, 0.0, 0.05), rtol=0, atol=1e-15)
