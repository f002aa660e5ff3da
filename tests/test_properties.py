"""Fault injection with Hypothesis: whatever they are given, the constructors and the
estimators either refuse it with a clear error (``ValueError``/``TypeError`` naming
the argument) or work and give finite results; a loader refuses any damaged file with
an error naming it.

Random shapes, non-finite values and extreme magnitudes; each property runs a bounded
number of examples so that the suite stays within its time budget.
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import asap
from asap.actuators import as_rate_limits
from asap.estimation import ContinuousRLS, DiscreteRLS, LinearParameterisation, OnlineEstimator
from asap.simulation import Divergence, ResultFileError
from asap.sweep import SweepConfigError, load_sweep_config

QUIET = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
# the same examples on every run, so that the suite passes or fails reproducibly; a
# search for new failures runs with HYPOTHESIS_RANDOM=1
RANDOM = bool(os.environ.get("HYPOTHESIS_RANDOM"))
PROFILE = settings(max_examples=60, deadline=None, suppress_health_check=QUIET,
                   derandomize=not RANDOM)
FAST = settings(max_examples=30, deadline=None, suppress_health_check=QUIET,
                derandomize=not RANDOM)

any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 1e300, -1e300, 1e308, math.nan, math.inf]),
)
positive = st.floats(min_value=1e-3, max_value=1e3)
junk = st.one_of(any_float, st.text(max_size=3), st.none(), st.lists(any_float, max_size=3))


def mostly(valid, bad=any_float):
    """Valid values half of the time, so that both the refusal and the acceptance are
    exercised."""
    return st.one_of(valid, bad)


def refused_clearly(exc: BaseException, *words: str) -> bool:
    """A ValueError or TypeError whose message names one of ``words``."""
    return isinstance(exc, ValueError | TypeError) and any(w in str(exc) for w in words)


def pendulum(x, u, theta):
    return jnp.array([x[1], -theta[0] * jnp.sin(x[0]) + theta[1] * u[0]])


# ---------------------------------------------------------------------- constructors
@PROFILE
@given(params=st.lists(mostly(positive), min_size=0, max_size=4),
       lower=mostly(st.floats(-10.0, 0.0), st.lists(any_float, min_size=0, max_size=3)),
       upper=mostly(st.floats(0.0, 10.0), st.lists(any_float, min_size=0, max_size=3)))
def test_system_refuses_or_accepts_its_parameters_and_bounds(params, lower, upper):
    try:
        system = asap.System(pendulum, 2, 1, params, input_bounds=(lower, upper))
    except Exception as exc:  # noqa: BLE001 - the property is about which exception
        assert refused_clearly(exc, "params", "input_bounds", "parameters", "dynamics"), exc
        return
    # the model reads two parameters: more are unused, fewer are refused
    assert system.n_params >= 2 and np.all(np.isfinite(system.params))
    assert np.all(system.lower <= system.upper)


@PROFILE
@given(Q=st.one_of(junk, st.lists(st.lists(any_float, min_size=2, max_size=2),
                                  min_size=1, max_size=3)),
       P=junk, reference=junk)
def test_tracking_cost_refuses_or_accepts_its_weights(Q, P, reference):
    try:
        cost = asap.QuadraticTrackingCost(Q, P, reference)
    except Exception as exc:  # noqa: BLE001
        assert refused_clearly(exc, "Q", "P", "reference"), exc
        return
    assert np.all(np.isfinite(cost.Q)) and np.all(np.isfinite(cost.P))
    scale = max(1.0, float(np.abs(cost.Q).max()))
    assert np.all(np.linalg.eigvalsh(cost.Q) >= -1e-9 * scale)
    at_reference = cost.running_cost(cost.reference(jnp.asarray(0.0)), jnp.asarray(0.0))
    assert float(at_reference) == 0.0


@pytest.fixture(scope="module")
def plant():
    return asap.System(pendulum, 2, 1, [9.81, 1.0], input_bounds=(-5.0, 5.0))


@pytest.fixture(scope="module")
def tracking():
    return asap.QuadraticTrackingCost([10.0, 1.0], [0.0, 0.0], [0.0, 0.0])


@PROFILE
@given(horizon=mostly(st.sampled_from([0.3, 0.6, 1.0])), ts=mostly(st.sampled_from([0.05, 0.1])),
       order=st.sampled_from([0, 1, 2, 3, 1.5]),
       R=mostly(positive, st.one_of(any_float, st.lists(any_float, min_size=1, max_size=2))),
       tau_exponent=mostly(positive), desired_sensitivity=mostly(st.floats(-1e3, -1e-3)),
       max_duration=st.one_of(st.none(), st.sampled_from([0.1, 0.2]), any_float),
       nominal=st.one_of(st.sampled_from(["zero", "last", "other"]),
                         st.lists(any_float, min_size=1, max_size=2)))
def test_sac_refuses_or_accepts_its_settings(plant, tracking, horizon, ts, order, R,
                                             tau_exponent, desired_sensitivity,
                                             max_duration, nominal):
    try:
        sac = asap.SAC(plant, tracking, horizon, ts, order=order, R=R,
                       tau_exponent=tau_exponent, desired_sensitivity=desired_sensitivity,
                       max_duration=max_duration, nominal=nominal)
    except Exception as exc:  # noqa: BLE001
        names = ("horizon", "ts", "order", "R", "tau_exponent", "desired_sensitivity",
                 "max_duration", "nominal", "tau_window")
        assert refused_clearly(exc, *names), exc
        return
    s = sac.settings
    assert s.horizon_steps >= 1 and s.dt > 0 and math.isfinite(s.tau_exponent)
    assert s.desired_sensitivity < 0 and sac.order in (1, 2)
    assert np.all(np.linalg.eigvalsh(sac.R) > 0)


@FAST
@given(rates=st.one_of(junk, st.dictionaries(st.sampled_from(["u0", "thrust"]), any_float,
                                             max_size=2)))
def test_rate_limits_are_refused_or_positive(plant, rates):
    try:
        out = as_rate_limits(rates, plant)
    except Exception as exc:  # noqa: BLE001
        assert refused_clearly(exc, "rate_limits"), exc
        return
    assert out is None or (out.shape == (1,) and np.all(out > 0))


@FAST
@given(norm=st.one_of(st.none(), any_float), error=st.one_of(st.none(), any_float))
def test_divergence_bounds_are_refused_or_positive(norm, error):
    try:
        bound = Divergence(state_norm=norm, tracking_error=error)
    except Exception as exc:  # noqa: BLE001
        assert refused_clearly(exc, "state_norm", "tracking_error"), exc
        return
    for value in (bound.state_norm, bound.tracking_error):
        assert value is None or (math.isfinite(value) and value > 0)


@PROFILE
@given(n=st.one_of(st.integers(-2, 6), any_float), p0=mostly(positive, junk),
       forgetting=mostly(st.floats(0.5, 1.0)), dead_zone=mostly(st.floats(0.0, 1.0)),
       max_eigenvalue=st.one_of(st.none(), positive, any_float),
       min_eigenvalue=st.one_of(st.none(), positive, any_float))
def test_rls_refuses_or_accepts_its_settings(n, p0, forgetting, dead_zone, max_eigenvalue,
                                             min_eigenvalue):
    try:
        rls = DiscreteRLS(n, p0=p0, forgetting=forgetting, dead_zone=dead_zone,
                          max_eigenvalue=max_eigenvalue, min_eigenvalue=min_eigenvalue)
    except Exception as exc:  # noqa: BLE001
        names = ("n_params", "p0", "forgetting", "dead_zone", "eigenvalue")
        assert refused_clearly(exc, *names), exc
        return
    assert np.all(np.linalg.eigvalsh(rls.p0) > 0) and 0 < rls.forgetting <= 1
    if rls.forgetting < 1:
        assert rls.max_eigenvalue is not None  # the anti-windup is on by default


# ---------------------------------------------------------------------- estimators
@pytest.fixture(scope="module")
def rls_updates():
    rls = {
        "discrete": DiscreteRLS(3, p0=1e6),
        "forgetting": DiscreteRLS(3, p0=1e6, forgetting=0.95),
        "continuous": ContinuousRLS(3, 0.1, p0=1e6, forgetting_rate=0.2),
        "plain": DiscreteRLS(3, p0=1e6, normaliser=1.0, bounds=(-10.0, 10.0)),
    }
    return {name: (r, jax.jit(r.update)) for name, r in rls.items()}


@settings(max_examples=80, deadline=None, suppress_health_check=QUIET, derandomize=not RANDOM)
@given(kind=st.sampled_from(["discrete", "forgetting", "continuous", "plain"]),
       data=st.lists(st.tuples(any_float, st.lists(any_float, min_size=3, max_size=3)),
                     min_size=1, max_size=12))
def test_rls_updates_stay_finite_and_definite_whatever_the_data(rls_updates, kind, data):
    rls, update = rls_updates[kind]
    state = rls.init(np.zeros(3))
    for z, phi in data:
        new = update(state, z, np.asarray(phi))
        finite = np.isfinite(z) and np.all(np.isfinite(phi))
        assert np.all(np.isfinite(np.asarray(new.theta))), (z, phi)
        P = np.asarray(new.P)
        assert np.all(np.isfinite(P)) and np.allclose(P, P.T, rtol=1e-12, atol=0)
        # positive semidefinite to round-off: a large regressor against p0 = 1e6 can
        # inform one direction beyond what float64 resolves next to the others (a
        # condition number past 1/eps); the Joseph form's errors are then those of the
        # largest covariance it held, eps ||p0||, which later updates do not shrink
        w = np.linalg.eigvalsh(P)
        assert w.min() >= -8 * np.finfo(float).eps * max(w.max(), 1e6), w
        if not finite:
            assert bool(new.skipped)  # a non-finite sample is flagged, not used
            np.testing.assert_array_equal(np.asarray(new.theta), np.asarray(state.theta))
        state = new
    if kind == "plain":
        assert np.all(np.abs(np.asarray(state.theta)) <= 10.0)


@pytest.fixture(scope="module")
def online(plant):
    lp = LinearParameterisation(plant)
    est = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=1e4), ts=0.05)
    return est, jax.jit(est.update)


@FAST
@given(samples=st.lists(st.tuples(st.lists(any_float, min_size=2, max_size=2), any_float),
                        min_size=1, max_size=10))
def test_online_estimates_stay_finite_whatever_is_measured(online, samples):
    est, update = online
    state = est.init()
    for x, u in samples:
        state = update(state, np.asarray(x), np.asarray([u]))
        theta = np.asarray(est.estimate(state))
        assert np.all(np.isfinite(theta))
        if not np.all(np.isfinite(x)):
            assert bool(state.skipped)


# ---------------------------------------------------------------------- loaders
@FAST
@given(content=st.binary(max_size=300))
def test_any_damaged_result_file_is_refused_naming_it(tmp_path_factory, content):
    path = tmp_path_factory.mktemp("damaged") / "run.npz"
    path.write_bytes(content)
    with pytest.raises(ResultFileError, match="run.npz"):
        asap.SimulationResult.load(path)


@FAST
@given(cut=st.floats(min_value=0.0, max_value=0.99))
def test_a_result_file_cut_anywhere_is_refused_naming_it(tmp_path_factory, plant, tracking, cut):
    folder = tmp_path_factory.mktemp("cut")
    good = _saved_run(plant, tracking, folder)
    data = good.read_bytes()
    path = folder / "cut.npz"
    path.write_bytes(data[: int(cut * len(data))])
    with pytest.raises(ResultFileError, match="cut.npz"):
        asap.SimulationResult.load(path)


@FAST
@given(content=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode),
                         st.sampled_from([b'system = "glider"\nzetas = "big"\n',
                                          b'system = 3\n', b'orders = [7]\nsystem = "fish"\n',
                                          b'system = "glider"\n[study]\np0 = "x"\n'])))
def test_any_damaged_sweep_file_is_refused_naming_it(tmp_path_factory, content):
    path = tmp_path_factory.mktemp("sweep") / "grid.toml"
    path.write_bytes(content)
    try:
        load_sweep_config(path)
    except SweepConfigError as exc:
        assert str(path) in str(exc), exc
    except Exception as exc:  # noqa: BLE001
        raise AssertionError(f"{type(exc).__name__}: {exc}") from exc


_RUNS: dict = {}


def _saved_run(plant, tracking, folder):
    if "run" not in _RUNS:
        sac = asap.SAC(plant, tracking, 0.2, 0.05, order=1)
        _RUNS["run"] = asap.simulate(plant, sac, [0.3, 0.0], 0.3, engine="scan")
    return _RUNS["run"].save(folder / "good.npz")
