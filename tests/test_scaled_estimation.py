"""Estimation in scaled parameters (``OnlineEstimator(scale=...)``) and the unit-free
excitation measures."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap  # noqa: F401 - enables float64
from asap import System
from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.integrators import rk4_step
from online_runs import run_online

TS = 0.02
N = 1000  # 20 s
THETA = np.array([2.0, 0.4, 1.5])  # stiffness, damping, input gain
# the same model in other units: theta' = UNITS * theta (regressors phi / UNITS)
UNITS = np.array([1e-3, 1e4, 1e2])


def _oscillator(units):
    """``x1dot = x2``, ``x2dot = -k x1 - c x2 + g u`` with ``(k, c, g) = theta' / units``."""
    units = jnp.asarray(units)

    def dyn(x, u, th):
        k, c, g = th / units
        return jnp.array([x[1], -k * x[0] - c * x[1] + g * u[0]])

    # check=False: control-affinity is not under test, and its eager check is slow
    return System(dyn, 2, 1, params=THETA * np.asarray(units), param_names=("k", "c", "g"),
                  check=False)


def _simulate(system, inputs, x0=(0.5, 0.0), substeps=5):
    theta = jnp.asarray(system.params)

    def step(x, uk):
        def sub(x, _):
            return rk4_step(lambda y, t: system.f(y, uk, theta), x, 0.0, TS / substeps), None

        x1, _ = jax.lax.scan(sub, x, None, length=substeps)
        return x1, x1

    _, xs = jax.jit(lambda x0, u: jax.lax.scan(step, x0, u))(jnp.asarray(x0), jnp.asarray(inputs))
    return np.concatenate([np.asarray(x0)[None], np.asarray(xs)])


def _multisine(n=N):
    t = np.arange(n) * TS
    return (np.sin(1.3 * t) + 0.7 * np.sin(3.1 * t + 1.0) + 0.5 * np.sin(7.7 * t))[:, None]


def _estimator(units, scale="initial", p0=1e4):
    lp = LinearParameterisation(_oscillator(units), rows=("x1",))
    return OnlineEstimator(lp, DiscreteRLS(3, p0=p0), ts=TS, hold="foh", scale=scale)


@pytest.fixture(scope="module")
def data():
    inputs = _multisine()
    return inputs, _simulate(_oscillator(np.ones(3)), inputs)


@pytest.fixture(scope="module")
def runs(data):
    """The same data estimated in both units, scaled and unscaled, from 50 % of the truth."""
    inputs, xs = data
    out = {}
    for name, units in (("unit", np.ones(3)), ("other", UNITS)):
        for scale in ("initial", "none"):
            est = _estimator(units, scale)
            out[name, scale] = (est, *run_online(est, 0.5 * THETA * units, xs, inputs))
    return out


def test_scaled_estimates_do_not_depend_on_the_units(runs):
    est, states, unit = runs["unit", "initial"]
    est2, states2, other = runs["other", "initial"]
    # the whole trajectory of estimates, and of P, up to the factors
    np.testing.assert_allclose(other / UNITS, unit, rtol=1e-9, atol=0.0)
    P, P2 = est.covariances(states)[0], est2.covariances(states2)[0]
    np.testing.assert_allclose(np.asarray(P2) / np.outer(UNITS, UNITS), np.asarray(P), rtol=1e-7,
                               atol=1e-12 * float(np.abs(P).max()))
    # the unit-free measures agree too
    np.testing.assert_allclose(np.asarray(est2.parameter_excitation(states2)),
                               np.asarray(est.parameter_excitation(states)), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(np.asarray(est2.excitation_ratio(states2)),
                               np.asarray(est.excitation_ratio(states)), rtol=1e-8, atol=1e-12)
    # unscaled, the same p0 in other units is another estimator (the paper's behaviour)
    _, _, plain_other = runs["other", "none"]
    assert np.abs(plain_other[200] / UNITS / THETA - 1.0).max() > 1e-2


def test_scaled_converges_as_fast_as_plain_rls(data):
    # both with a prior too weak to matter (p0 = 1e8), the scaled one in badly chosen units
    inputs, xs = data
    scaled = run_online(_estimator(UNITS, "initial", 1e8), 0.5 * THETA * UNITS, xs, inputs)[1]
    plain = run_online(_estimator(np.ones(3), "none", 1e8), 0.5 * THETA, xs, inputs)[1]
    err_scaled = np.abs(scaled / UNITS / THETA - 1.0).max(axis=1)
    err_plain = np.abs(plain / THETA - 1.0).max(axis=1)
    first = [int(np.argmax(e < 1e-2)) for e in (err_scaled, err_plain)]
    assert err_scaled[first[0]] < 1e-2 and err_plain[first[1]] < 1e-2
    assert first[0] <= first[1] + 10  # samples to 1 %: within 0.2 s of plain RLS
    # and both settle on the same value, the foh filter residual's bias
    np.testing.assert_allclose(scaled[-1] / UNITS, plain[-1], rtol=1e-6)
    assert err_scaled[-1] < 1e-3


def test_excitation_ratio_is_near_one_when_every_direction_is_excited(runs):
    est, states, _ = runs["other", "initial"]
    r = np.asarray(est.parameter_excitation(states))[-1, 0]
    assert np.all(r > 0.99) and np.all(r < 1.0)
    assert 0.9 < float(est.excitation_ratio(states)[-1, 0]) < 1.0


def test_a_direction_without_excitation_is_left_alone(data):
    # no input: the regressor of the input gain g is zero, its direction blind
    _, xs0 = data
    n = len(xs0) - 1
    xs = _simulate(_oscillator(np.ones(3)), np.zeros((n, 1)), x0=(0.5, 0.3))
    est = _estimator(UNITS)
    theta0 = 0.5 * THETA * UNITS
    states, estimates = run_online(est, theta0, xs, np.zeros((n, 1)))
    # the blind parameter and its row and column of P keep their initial values exactly:
    # P(0) is diagonal in eta, and the updates only couple excited parameters
    np.testing.assert_array_equal(estimates[:, 2], theta0[2])
    P = np.asarray(est.covariances(states)[0])
    np.testing.assert_array_equal(P[:, 2, :2], 0.0)
    np.testing.assert_array_equal(P[:, 2, 2], 1e4 * theta0[2] ** 2)
    # the excited ones are learnt, and the measures separate the two
    np.testing.assert_allclose(estimates[-1, :2], (THETA * UNITS)[:2], rtol=1e-2)
    r = np.asarray(est.parameter_excitation(states))[-1, 0]
    assert r[2] == 0.0 and np.all(r[:2] > 0.9)
    assert float(est.excitation_ratio(states)[-1, 0]) == 0.0


def test_scale_argument_is_checked():
    lp = LinearParameterisation(_oscillator(np.ones(3)), rows=("x1",))
    with pytest.raises(ValueError, match="scale must be one of"):
        OnlineEstimator(lp, DiscreteRLS(3, p0=1.0), ts=TS, scale="true")
    with pytest.raises(ValueError, match="positive"):
        OnlineEstimator(lp, DiscreteRLS(3, p0=1.0), ts=TS, scale=[1.0, 0.0, 1.0])
    fixed = OnlineEstimator(lp, DiscreteRLS(3, p0=1.0), ts=TS, scale=[1.0, 2.0, 4.0])
    np.testing.assert_array_equal(np.asarray(fixed.scales(lp.system.params)), [1.0, 2.0, 4.0])
    assert not OnlineEstimator(lp, DiscreteRLS(3, p0=1.0), ts=TS).scaled


def test_projection_never_leaves_the_physical_set(data):
    # the physical set of the model as the box (k, c, g >= 0, and k within a factor of 4 of
    # the truth), in other units. A plant with a little negative damping (an energy source
    # the model has not got) pushes the unconstrained damping estimate below zero: the
    # projected one never leaves the set and rests on its bound. On the true plant the
    # unconstrained estimates stay inside, and the projection then changes nothing.
    inputs, xs_true = data
    theta0 = 0.5 * THETA * UNITS
    lower = np.array([0.25 * THETA[0], 0.0, 0.0]) * UNITS
    upper = np.array([4.0 * THETA[0], np.inf, np.inf]) * UNITS
    lp = LinearParameterisation(_oscillator(UNITS), rows=("x1",))
    boxed, free = (
        OnlineEstimator(lp, DiscreteRLS(3, p0=1e4, bounds=bounds), ts=TS, hold="foh",
                        scale="initial")
        for bounds in ((lower, upper), None)
    )
    source = _simulate(_oscillator(np.ones(3)).with_params(THETA * [1.0, -0.1, 1.0]), inputs)
    estimates = run_online(boxed, theta0, source, inputs)[1]
    assert run_online(free, theta0, source, inputs)[1][-1, 1] < -0.01 * THETA[1] * UNITS[1]
    assert np.all((estimates >= lower) & (estimates <= upper))
    assert estimates[-1, 1] == 0.0

    inside, unconstrained = (run_online(e, theta0, xs_true, inputs)[1] for e in (boxed, free))
    assert np.all((unconstrained >= lower) & (unconstrained <= upper))
    np.testing.assert_array_equal(inside, unconstrained)
