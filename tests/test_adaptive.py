"""The adaptive loop of Fig. 2 on the cart-pendulum with an unknown length and cart damping."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.models import cart_pendulum
from asap.studies.cart_pendulum import HORIZON, START, TS, R, swing_up_cost, swing_up_metrics


@pytest.mark.parametrize("length_error, damping_error", [(-0.5, 0.5), (0.5, -0.5)])
def test_adaptive_swing_up_succeeds_where_non_adaptive_is_worse(length_error, damping_error):
    # g/l and 1/l both scale with 1/l; the model is 50 % off in each lumped parameter
    plant = cart_pendulum(length=1.0, cart_damping=0.5)
    truth = plant.params
    theta0 = truth * np.array([1 + length_error, 1 + length_error, 1 + damping_error])
    model = plant.with_params(theta0)
    sac = asap.SAC(model, swing_up_cost(), HORIZON, TS, order=2, R=R)
    lp = LinearParameterisation(model)
    adaptive = asap.AdaptiveSAC(sac, OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e4), TS))

    run_a = asap.simulate(plant, adaptive, START, 10.0, engine="scan", theta=theta0)
    run_n = asap.simulate(plant, sac, START, 10.0, engine="scan", theta=theta0)
    m_a, m_n = swing_up_metrics(run_a, 2), swing_up_metrics(run_n, 2)

    assert m_a["upright_last_2s"] and not m_a["diverged"]
    np.testing.assert_allclose(run_a.info["theta"][-1], truth, rtol=1e-2, atol=1e-2)
    # the estimates were used: the first cycles predict with theta0, the last with ~truth
    np.testing.assert_allclose(run_a.info["theta"][0], theta0, rtol=0.3)
    assert m_n["tracking_cost"] > 1.5 * m_a["tracking_cost"]
    assert np.all(np.isfinite(run_a.info["excitation"]))


def test_three_variants_side_by_side(coupled_system, coupled_cost):
    """simulate_variants: adaptive, non-adaptive and oracle on one plant, with errors."""
    plant = coupled_system
    truth = plant.params
    theta0 = truth * 1.5
    sac = asap.SAC(plant.with_params(theta0), coupled_cost, 0.5, 0.05)
    lp = LinearParameterisation(plant)
    adaptive = asap.AdaptiveSAC(sac, OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e4), 0.05))
    runs = asap.simulate_variants(plant, adaptive, [0.4, -0.3, 0.6], 4.0, theta0, engine="scan")
    assert set(runs) == {"adaptive", "non-adaptive", "oracle"}
    np.testing.assert_allclose(runs["non-adaptive"].info["param_error"], 0.5)
    np.testing.assert_allclose(runs["oracle"].info["param_error"], 0.0)
    err = np.abs(runs["adaptive"].info["param_error"])
    assert err[0].max() == pytest.approx(0.5) and err[-1].max() < 0.05
    a = runs["adaptive"].info
    assert a["prediction_error"].shape[0] == a["excitation"].shape[0] == 80
    assert runs["adaptive"].meta["variant"] == "adaptive"


def test_cycle_state_keeps_its_types(coupled_system, coupled_cost):
    """A cycle fed its own output state must hit the same compiled program."""
    import jax
    import jax.numpy as jnp

    sac = asap.SAC(coupled_system, coupled_cost, 0.5, 0.05)
    lp = LinearParameterisation(coupled_system)
    adaptive = asap.AdaptiveSAC(sac, OnlineEstimator(lp, DiscreteRLS(lp.n_unknown), 0.05))
    for controller in (sac, adaptive):
        state = controller.init_state()
        out = jax.eval_shape(controller.cycle, state, 0.0, jnp.zeros(3))[0]
        leaves = jax.tree_util.tree_leaves
        for a, b in zip(leaves(state), leaves(out), strict=True):
            assert (a.dtype, a.shape, a.weak_type) == (b.dtype, b.shape, b.weak_type)


def test_the_realtime_cycle_leaves_out_the_excitation_it_does_not_report():
    # the excitation is an eigendecomposition per group: step() returns only the
    # control, so its compiled cycle must not contain one; the cycle with its info does
    system = cart_pendulum()
    sac = asap.SAC(system, swing_up_cost(), 0.3, TS, order=1, R=R)
    lp = LinearParameterisation(system, joint=True)  # one group of 3: no closed form
    adaptive = asap.AdaptiveSAC(sac, OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=5e4), TS))
    state, t, x = adaptive.init_state(), jnp.asarray(0.0), jnp.asarray(START, dtype=float)

    def calls(compiled, *args):
        text = compiled.lower(*args).compile().as_text()
        return set(re.findall(r'custom_call_target="([^"]+)"', text))

    assert any("syevd" in c for c in calls(jax.jit(adaptive.cycle), state, t, x))
    packer, packed = adaptive._realtime()  # what step() runs, already a jit
    assert not any("syevd" in c for c in calls(packed, packer.pack(state), t, x))
    info = jax.jit(adaptive.cycle)(state, t, x)[2]
    est = adaptive.estimator
    updated = est.update(state.estimator, x, state.controller.last_control)
    np.testing.assert_array_equal(info.excitation, est.excitation(updated))


def test_adaptive_sac_offers_what_sac_offers(coupled_system, coupled_cost):
    """plan() and set_params() as SAC has them: a plan with the current estimate and the
    committed controls, and an estimation restarted from given parameters."""
    from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator

    sac = asap.SAC(coupled_system, coupled_cost, 0.5, 0.05, order=1)
    lp = LinearParameterisation(coupled_system)
    adaptive = asap.AdaptiveSAC(sac, OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e3),
                                                     ts=0.05))
    x = [0.4, -0.3, 0.6]
    plan = adaptive.plan(0.0, x)
    np.testing.assert_allclose(plan.nominal_states[0], x)
    # before any sample the estimate is the model's parameters: SAC's own plan
    np.testing.assert_allclose(plan.adjoint, sac.plan(0.0, x).adjoint, rtol=1e-12)
    for k in range(5):
        adaptive.step(k * 0.05, np.asarray(x) + 0.01 * k)
    moved = adaptive.estimate
    plan = adaptive.plan(0.25, x)
    np.testing.assert_allclose(plan.nominal_states[0], x)
    # the committed controls of the loop, and its current estimate
    np.testing.assert_array_equal(plan.nominal_controls, adaptive._state.controller.planned)
    assert not np.allclose(moved, coupled_system.params)
    np.testing.assert_array_equal(plan.adjoint, adaptive.plan(0.25, x, theta=moved).adjoint)
    assert not np.allclose(plan.adjoint, adaptive.plan(0.25, x, theta=coupled_system.params)
                           .adjoint)
    adaptive.set_params([1.0, 0.1])
    np.testing.assert_allclose(adaptive.estimate, [1.0, 0.1])
    state = adaptive._state
    np.testing.assert_allclose(state.controller.theta, [1.0, 0.1])
    np.testing.assert_allclose(np.asarray(state.estimator.rls.P[0]), np.asarray(
        adaptive.estimator.init([1.0, 0.1]).rls.P[0]))
    with pytest.raises(ValueError, match="theta must have length 2"):
        adaptive.set_params([1.0])
