"""The structural Jacobian pattern read from a jaxpr.

Its one claim is safety: an entry it marks ``False`` is a derivative that is zero for
every input. So it is checked against exact patterns of functions written here, against
the nonzeros of ``jax.jacfwd`` of every shipped model at random points, and for the
operations it does not follow, which must make it conservative rather than wrong.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.dependence import jacobian_pattern, read_states
from asap.models import cart_pendulum, glider, glider_physical, robotic_fish


def test_indexing_stacking_elementwise_and_reductions_are_followed_element_by_element():
    def fn(x):
        a, b, c, d = x
        pair = jnp.stack([a * b, jnp.sin(c)])
        strided = x[::2] + jnp.sum(x[2:])
        picked = jax.jit(lambda v: 2.0 * v)(jnp.broadcast_to(x[1], (2,)))
        gated = jnp.where(x > 0.0, x, 0.0)
        turned = x.reshape(2, 2).T[0]
        total = jnp.sum(x.reshape(2, 2)[:, 1:], axis=(0, 1))[None]  # two axes at once
        return jnp.concatenate([pair, strided, picked, gated, jnp.flip(x[:2]), turned, total])

    expected = np.array(
        [
            [1, 1, 0, 0],  # a b
            [0, 0, 1, 0],  # sin c
            [1, 0, 1, 1],  # a + c + d
            [0, 0, 1, 1],  # c + c + d
            [0, 1, 0, 0],  # broadcast b, through a nested jit
            [0, 1, 0, 0],
            [1, 0, 0, 0],  # where, elementwise
            [0, 1, 0, 0],
            [0, 0, 1, 0],
            [0, 0, 0, 1],
            [0, 1, 0, 0],  # flip
            [1, 0, 0, 0],
            [1, 0, 0, 0],  # reshape and transpose: column 0 of [[a, b], [c, d]]
            [0, 0, 1, 0],
            [0, 1, 0, 1],  # b + d
        ],
        dtype=bool,
    )
    np.testing.assert_array_equal(jacobian_pattern(fn, jnp.zeros(4)), expected)


@pytest.mark.parametrize(
    "fn",
    [
        lambda x: jnp.cumsum(x)[:2],  # a library op
        lambda x: x[jnp.array([0, 2])],  # a gather
        lambda x: (jnp.ones((2, 3)) @ x),  # a dot
        # control flow: after two turns the carry is back in place, after one it is not
        lambda x: jax.lax.fori_loop(0, 2, lambda i, v: v[::-1] * 2.0, x[:2]),
    ],
    ids=["cumsum", "gather", "dot", "loop"],
)
def test_operations_not_followed_make_every_output_depend_on_their_operands(fn):
    pattern = jacobian_pattern(fn, jnp.zeros(3))
    assert pattern.shape == (2, 3)
    dense = jax.jacfwd(fn)(jnp.array([0.3, -1.2, 0.7])) != 0.0
    assert not np.any(dense & ~pattern)
    assert pattern[0].any() and np.array_equal(pattern[0], pattern[1])


def test_other_arguments_do_not_enter_the_pattern():
    pattern = jacobian_pattern(lambda x, y: jnp.stack([x[0] * y[0], y[1]]), jnp.zeros(2),
                               jnp.zeros(2), argnum=0)
    np.testing.assert_array_equal(pattern, [[True, False], [False, False]])
    pattern_y = jacobian_pattern(lambda x, y: jnp.stack([x[0] * y[0], y[1]]), jnp.zeros(2),
                                 jnp.zeros(2), argnum=1)
    np.testing.assert_array_equal(pattern_y, [[True, False], [False, True]])


def test_shapes_alone_are_enough():
    like = jax.ShapeDtypeStruct((3,), jnp.float64)
    np.testing.assert_array_equal(
        jacobian_pattern(lambda x: x[1:] ** 2, like), [[0, 1, 0], [0, 0, 1]]
    )


def test_bad_argnum_and_pytree_arguments_are_refused():
    with pytest.raises(ValueError, match="argnum"):
        jacobian_pattern(lambda x: x, jnp.zeros(2), argnum=1)
    with pytest.raises(ValueError, match="single array"):
        jacobian_pattern(lambda p: p[0], (jnp.zeros(2), jnp.zeros(2)))


MODELS = {
    "glider": glider,
    "glider_physical": glider_physical,
    "fish": robotic_fish,
    "cart_pendulum": cart_pendulum,
}


@pytest.mark.parametrize("name", list(MODELS))
def test_no_nonzero_of_a_model_jacobian_falls_outside_the_pattern(name):
    system = MODELS[name]()
    theta = jnp.asarray(system.params)
    pattern = jacobian_pattern(
        system.f, jnp.zeros(system.n_states), jnp.zeros(system.n_inputs), theta
    )
    rng = np.random.default_rng(5)
    for _ in range(5):
        x = jnp.asarray(rng.normal(size=system.n_states))
        u = jnp.asarray(rng.normal(size=system.n_inputs) * 0.02)
        dense = np.asarray(jax.jacfwd(system.f)(x, u, theta)) != 0.0
        assert not np.any(dense & ~pattern)
    read = system.states_read
    assert read == read_states(system.dynamics, system.n_states, system.n_inputs, theta.size)
    assert set(read) == set(np.flatnonzero(pattern.any(axis=0)))


def test_the_mobile_robots_do_not_read_their_position():
    # the reason the pattern exists: the studies' models never read where the body is
    assert glider().states_read == (2, 3, 4, 5)
    assert robotic_fish().states_read == (2, 3, 4, 5)
    assert cart_pendulum().states_read == (0, 1, 3)


def test_a_model_that_reads_no_state():
    system = asap.System(lambda x, u, theta: theta[0] * u, 2, 2, [1.5])
    assert system.states_read == ()
