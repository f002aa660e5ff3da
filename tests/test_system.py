import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.models import cart_pendulum


def test_drift_and_input_matrix_are_derived(coupled_system):
    x = jnp.array([0.3, -0.2, 0.5])
    theta = jnp.asarray(coupled_system.params)
    u = jnp.array([0.7, -1.1])
    g = coupled_system.drift(x, theta)
    h = coupled_system.input_matrix(x, theta)
    assert h.shape == (3, 2)
    np.testing.assert_allclose(g + h @ u, coupled_system.f(x, u, theta), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(h[1, 0], 1 + 0.5 * np.cos(0.3))
    np.testing.assert_allclose(h[2, 1], 0.3)


def test_not_control_affine_is_refused_naming_the_input():
    def dyn(x, u, theta):
        return jnp.array([x[1] + u[0], jnp.sin(u[1])])

    with pytest.raises(asap.NotControlAffineError, match="'torque'.*virtual inputs"):
        asap.System(dyn, 2, 2, [], input_names=("force", "torque"))


def test_coupled_inputs_are_refused():
    def dyn(x, u, theta):
        return jnp.array([u[0] * u[1], x[0]])

    with pytest.raises(asap.NotControlAffineError, match="coupled"):
        asap.System(dyn, 2, 2, [])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_states=0), "n_states"),
        (dict(params=[1.0, np.nan]), "params must be finite"),
        (dict(input_bounds=(1.0, -1.0)), "lower bound"),
        (dict(state_names=("a",)), "state_names"),
        (dict(n_states=3), "shape"),
    ],
)
def test_bad_construction_is_refused(kwargs, match):
    def dyn(x, u, theta):
        return jnp.array([x[1], u[0]])

    args = dict(dynamics=dyn, n_states=2, n_inputs=1, params=[1.0, 2.0])
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=match):
        asap.System(**args)


def test_with_params_keeps_the_model_and_checks_length():
    s = cart_pendulum()
    t = s.with_params([9.0, 1.0, 0.2])
    np.testing.assert_array_equal(t.params, [9.0, 1.0, 0.2])
    assert t.state_names == s.state_names
    with pytest.raises(ValueError, match="params must have length 3"):
        s.with_params([1.0])
    with pytest.raises(ValueError, match="finite"):
        s.with_params([1.0, np.inf, 0.0])


def test_cart_pendulum_matches_the_benchmark_equations():
    s = cart_pendulum(length=2.0, cart_damping=0.3)
    x = jnp.array([0.4, 0.1, 0.2, -0.5])
    u = jnp.array([3.0])
    xdot = s.f(x, u, jnp.asarray(s.params))
    np.testing.assert_allclose(xdot[1], (9.81 * np.sin(0.4) + 3.0 * np.cos(0.4)) / 2.0)
    np.testing.assert_allclose(xdot[3], 3.0 - 0.3 * -0.5)
    with pytest.raises(ValueError, match="length"):
        cart_pendulum(length=-1.0)
