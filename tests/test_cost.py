import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.cost import wrap_angle


def test_quadratic_tracking_cost_and_wrapping():
    cost = asap.QuadraticTrackingCost(
        [2.0, 1.0], np.eye(2), lambda t: jnp.array([t, 0.0]), angle_states=(0,)
    )
    x = jnp.array([0.5 + 2 * np.pi, 1.0])
    # error in the angle 0.5 - 0.2 after wrapping, and 1.0 in the second state
    np.testing.assert_allclose(cost.running_cost(x, 0.2), 0.5 * (2 * 0.3**2 + 1.0))
    np.testing.assert_allclose(cost.terminal_cost(x, 0.2), 0.5 * (0.3**2 + 1.0))
    assert float(wrap_angle(jnp.pi)) == pytest.approx(np.pi)
    assert float(wrap_angle(-jnp.pi)) == pytest.approx(np.pi)


def test_diagonal_and_full_weights_give_the_quadratic_form():
    # a diagonal weight takes an elementwise path, a full one a matrix product
    rng = np.random.default_rng(0)
    x, ref = rng.normal(size=3), rng.normal(size=3)
    full = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 3.0]])
    for W in (np.diag([2.0, 0.0, 3.0]), full):
        cost = asap.QuadraticTrackingCost(W, W, ref)
        e = x - ref
        np.testing.assert_allclose(cost.running_cost(jnp.asarray(x), 0.0), 0.5 * e @ W @ e)
        np.testing.assert_allclose(cost.terminal_cost(jnp.asarray(x), 0.0), 0.5 * e @ W @ e)


@pytest.mark.parametrize(
    "Q, P, ref, match",
    [
        (np.diag([1.0, -1.0]), np.eye(2), np.zeros(2), "Q must be positive semidefinite"),
        (np.eye(2), np.array([[1.0, 2.0], [0.0, 1.0]]), np.zeros(2), "P must be symmetric"),
        (np.eye(2), np.eye(3), np.zeros(2), "P must be a"),
        (np.eye(2), np.eye(2), np.zeros(3), "reference must have shape"),
        (np.eye(2), np.eye(2), lambda t: jnp.zeros(3), r"reference\(t\) must return"),
        (np.eye(2) * np.nan, np.eye(2), np.zeros(2), "Q must be finite"),
    ],
)
def test_bad_costs_are_refused(Q, P, ref, match):
    with pytest.raises(ValueError, match=match):
        asap.QuadraticTrackingCost(Q, P, ref)


def test_general_cost_must_be_scalar():
    cost = asap.Cost(running=lambda x, t: x)
    with pytest.raises(ValueError, match="scalar"):
        cost.check(2)
