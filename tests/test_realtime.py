import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.compilation import jit
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.models import cart_pendulum
from asap.realtime import StatePacker
from asap.studies.cart_pendulum import HORIZON, TS, R, swing_up_cost


def test_state_packer_round_trips_every_dtype():
    tree = {
        "a": jnp.arange(6.0).reshape(2, 3),
        "count": jnp.asarray(2**40 + 3, dtype=jnp.int64),
        "flags": jnp.array([True, False, True]),
        "nested": (jnp.asarray(-1.5), jnp.zeros((0,))),
    }
    packer = StatePacker(tree)
    vector = packer.pack(tree)
    assert vector.shape == (packer.size,) and vector.dtype == jnp.float64
    back = packer.unpack(vector)
    for a, b in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="structure"):
        packer.pack({"a": tree["a"]})


@pytest.mark.parametrize("adaptive", [False, True])
def test_step_through_the_packed_state_equals_the_pure_cycle(adaptive):
    system = cart_pendulum()
    sac = asap.SAC(system, swing_up_cost(), HORIZON, TS, order=2, R=R)
    controller = sac
    if adaptive:
        lp = LinearParameterisation(system)
        controller = asap.AdaptiveSAC(sac, OnlineEstimator(lp, DiscreteRLS(3, p0=5e4), TS))
    theta0 = 0.7 * np.asarray(system.params)
    controller.reset(theta0)
    state = controller.init_state(theta0)
    cycle = jit(controller.cycle)  # the same XLA options as step(), so bit for bit
    x = np.array([0.0, np.pi - 0.3, 0.0, 0.0])
    for k in range(5):
        t = k * TS
        u = controller.step(t, x)
        state, u_pure, _ = cycle(state, jnp.asarray(t), jnp.asarray(x))
        np.testing.assert_array_equal(u, np.asarray(u_pure))
        x = x + TS * np.array([0.1, -0.2, 0.3, 0.1])  # a made-up measurement sequence
    for a, b in zip(
        jax.tree_util.tree_leaves(controller._state), jax.tree_util.tree_leaves(state), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_changing_weights_or_parameters_compiles_nothing():
    """R, the cost's weights and the model's parameters are part of the state: tuning
    them between calls traces the model no more (a trace counter in the model) and
    changes what the controller does."""
    import jax.numpy as jnp

    import asap

    traces = []

    def pendulum(x, u, theta):
        traces.append(1)  # runs when JAX traces the model, not when it computes
        return jnp.array([x[1], -theta[0] * jnp.sin(x[0]) + theta[1] * u[0]])

    system = asap.System(pendulum, 2, 1, [9.81, 1.0], input_bounds=(-50.0, 50.0))
    cost = asap.QuadraticTrackingCost([10.0, 1.0], [1.0, 0.0], [0.0, 0.0], angle_states=(0,))
    for order in (1, 2):
        sac = asap.SAC(system, cost, 0.5, 0.05, order=order, R=1.0)
        x = [0.3, 0.1]  # near upright: unsaturated actions, which each weight moves
        sac.step(0.0, x)
        plan_first = sac.plan(0.05, x)
        traced = len(traces)
        controls = {}
        for weight, Q, theta in ((0.1, None, None), (0.1, [50.0, 1.0], None),
                            (0.1, [50.0, 1.0], [5.0, 2.0])):
            sac.reset()
            sac.set_weights(R=weight, Q=Q)
            if theta is not None:
                sac.set_params(theta)
            sac.step(0.0, x)
            key = (weight, None if Q is None else tuple(Q), theta is not None)
            controls[key] = np.asarray(sac.plan(0.05, x).schedule)
        assert len(traces) == traced, "a weight or parameter change compiled the cycle again"
        schedules = [np.asarray(plan_first.schedule), *controls.values()]
        for i in range(len(schedules)):  # each change acts on what SAC would do
            for j in range(i):
                assert not np.allclose(schedules[i], schedules[j]), (i, j)
        assert not np.allclose(sac.plan(0.05, x).adjoint, plan_first.adjoint)
        # the cost the controller integrates is the one it now plans with
        assert np.allclose(sac.cost.Q, np.diag([50.0, 1.0]))
