"""Tests of asap.estimation: derived linear parametric models, filters, RLS, faults."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import padasip
import pytest

import asap  # noqa: F401 - enables float64
from asap import System
from asap.estimation import (
    ContinuousRLS,
    DiscreteRLS,
    LinearParameterisation,
    NotLinearInParametersError,
    OnlineEstimator,
    RegressionFilter,
    lowpass_coefficients,
)
from asap.integrators import rk4_step
from asap.models import cart_pendulum
from online_runs import run_online

# ---------------------------------------------------------------------------- helpers


def random_regression(p=4, n=400, noise=0.0, seed=0):
    """``z = theta*^T phi + v`` with Gaussian ``phi``: persistently exciting."""
    rng = np.random.default_rng(seed)
    theta_star = rng.uniform(-2.0, 2.0, p)
    phi = rng.standard_normal((n, p))
    z = phi @ theta_star + noise * rng.standard_normal(n)
    return theta_star, phi, z


@functools.cache
def _rls_runner(rls):
    def body(s, zp):
        s = rls.update(s, zp[0], zp[1])
        return s, s

    return jax.jit(lambda s, z, p: jax.lax.scan(body, s, (z, p))[1])


def run_rls(rls, theta0, z, phi):
    """All intermediate states of ``rls`` over the data, in one ``lax.scan``."""
    return _rls_runner(rls)(rls.init(theta0), jnp.asarray(z), jnp.asarray(phi))


# one estimator object per configuration, so that tests share its compiled runner
DISCRETE = DiscreteRLS(4, p0=1e4)
CONTINUOUS = ContinuousRLS(4, 0.1, p0=1e4)


def exciting_input(ts, n):
    t = np.arange(n) * ts
    u = 4 * np.sin(1.1 * t) + 3 * np.sin(2.9 * t + 1.0) + 2 * np.sin(5.3 * t)
    return np.clip(u, -10, 10)[:, None]


def simulate(system, theta, x0, inputs, ts, substeps=10):
    """Plant with the input held over each period; fine RK4. Returns ``(n + 1, n_x)``."""
    theta = jnp.asarray(theta)

    def step(x, uk):
        def sub(x, _):
            return rk4_step(lambda y, t: system.f(y, uk, theta), x, 0.0, ts / substeps), x

        x1, fine = jax.lax.scan(sub, x, None, length=substeps)
        return x1, (x1, fine)

    _, (xs, fine) = jax.jit(lambda x0, u: jax.lax.scan(step, x0, u))(
        jnp.asarray(x0), jnp.asarray(inputs)
    )
    return np.concatenate([np.asarray(x0)[None], np.asarray(xs)]), np.asarray(fine)


@pytest.fixture(scope="module")
def pendulum():
    """Cart-pendulum (l = 0.8 m, b = 0.3 1/s)."""
    return cart_pendulum(length=0.8, cart_damping=0.3)


@pytest.fixture(scope="module")
def pendulum_lp(pendulum):
    return LinearParameterisation(pendulum)


@pytest.fixture(scope="module")
def pendulum_fine(pendulum):
    """20 s swinging under a multi-sine input held over 0.05 s, sampled every 0.025 s."""
    inputs = np.repeat(exciting_input(0.05, 400), 2, axis=0)
    # nonzero initial rates: the filters must start without a transient
    xs, fine = simulate(pendulum, pendulum.params, [0.5, 1.0, 0.0, 0.5], inputs, 0.025)
    return 0.025, inputs, xs, fine


@pytest.fixture(scope="module")
def pendulum_run(pendulum_fine):
    """The same run sampled every ts = 0.05 s."""
    _, inputs, xs, _ = pendulum_fine
    return 0.05, inputs[::2], xs[::2], None


# ---------------------------------------------------------------------------- RLS


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_rls_converges_on_noise_free_exciting_data(kind):
    theta_star, phi, z = random_regression(n=2000)
    p0 = 1e4
    rls = DISCRETE if kind == "discrete" else CONTINUOUS
    states = run_rls(rls, np.zeros(4), z, phi)
    theta, P = np.asarray(states.theta[-1]), np.asarray(states.P[-1])
    # RLS minimises the data misfit plus the prior (theta - theta0)^T P0^-1 (theta - theta0),
    # so with exact data its whole error is the prior's pull: P_N P0^-1 (theta0 - theta*).
    np.testing.assert_allclose(theta - theta_star, P @ (-theta_star) / p0, atol=1e-10)
    # and that pull vanishes as information accumulates: relative error 1e-5 (discrete,
    # about N/m = 400 units of information per direction against 1/P0 = 1e-4) and 1e-3
    # (continuous, where each sample weighs only ts/m^2)
    tol = 1e-5 if kind == "discrete" else 1e-3
    assert np.linalg.norm(theta - theta_star) <= tol * np.linalg.norm(theta_star)
    early = np.linalg.norm(np.asarray(states.theta[20]) - theta_star)
    assert np.linalg.norm(theta - theta_star) < early


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_rls_with_noise_stays_within_its_predicted_spread(kind):
    sigma, ts, p0 = 0.1, 0.1, 1e4
    theta_star, phi, z = random_regression(n=2000, noise=sigma, seed=3)
    rls = DISCRETE if kind == "discrete" else CONTINUOUS
    states = run_rls(rls, np.zeros(4), z, phi)
    theta = np.asarray(states.theta[-1])
    # the estimate is linear in the noise v: theta - theta* = P_N (P0^-1 (theta0 - theta*)
    # + sum_k c_k phi_k v_k), with c = 1/m (discrete) or ts/m^2 (continuous); so its noise
    # part has covariance sigma^2 P_N (sum c^2 phi phi^T) P_N. Allow 5 standard deviations.
    m = 1.0 + np.sum(phi**2, axis=1)
    c = 1.0 / m if kind == "discrete" else ts / m**2
    info = np.eye(4) / p0 + (phi.T * c) @ phi
    P = np.linalg.inv(info)
    cov = sigma**2 * P @ ((phi.T * c**2) @ phi) @ P
    bias = P @ (-theta_star) / p0
    assert np.all(np.abs(theta - theta_star - bias) <= 5.0 * np.sqrt(np.diag(cov)))
    assert np.linalg.norm(theta - theta_star) < 0.05 * np.linalg.norm(theta_star)


def test_plain_rls_with_forgetting_matches_textbook_and_padasip():
    lam, p0, p = 0.98, 100.0, 3
    theta_star, phi, z = random_regression(p=p, n=300, noise=0.05, seed=7)
    # the textbook recursion has no anti-windup
    rls = DiscreteRLS(p, p0=p0, forgetting=lam, normaliser=1.0, anti_windup=False)
    states = run_rls(rls, np.zeros(p), z, phi)
    assert int(states.resets[-1]) == 0
    ours = np.asarray(states.theta)

    # textbook exponentially weighted RLS (e.g. Ljung, Astrom & Wittenmark)
    theta, P = np.zeros(p), p0 * np.eye(p)
    book, book_P = [], []
    for zk, fk in zip(z, phi, strict=True):
        k = P @ fk / (lam + fk @ P @ fk)
        theta = theta + k * (zk - theta @ fk)
        P = (P - np.outer(k, fk @ P)) / lam
        book.append(theta)
        book_P.append(P)
    np.testing.assert_allclose(ours, np.array(book), atol=1e-10, rtol=0)
    np.testing.assert_allclose(np.asarray(states.P), np.array(book_P), atol=1e-10, rtol=1e-10)

    flt = padasip.filters.FilterRLS(p, mu=lam, eps=1.0 / p0, w="zeros")
    _, _, w_hist = flt.run(z, phi)
    # padasip records the weights *before* each update: row k + 1 is ours after update k
    np.testing.assert_allclose(ours[:-1], w_hist[1:], atol=1e-10, rtol=0)
    np.testing.assert_allclose(ours[-1], flt.w, atol=1e-10, rtol=0)


def test_stable_form_is_the_posterior_covariance_form_of_16():
    # (16) with P(k+1) in place of P(k) is the same update as the implemented gain form
    theta_star, phi, z = random_regression(p=3, n=50, seed=2)
    states = run_rls(DiscreteRLS(3, p0=5e4), np.zeros(3), z, phi)
    thetas = np.concatenate([np.zeros((1, 3)), np.asarray(states.theta)])
    Ps = np.asarray(states.P)
    for k in range(len(z)):
        m = 1.0 + phi[k] @ phi[k]
        eps = z[k] - thetas[k] @ phi[k]
        np.testing.assert_allclose(
            thetas[k + 1], thetas[k] + Ps[k] @ phi[k] * eps / m, rtol=1e-7, atol=1e-9
        )


@pytest.mark.parametrize("beta", [0.0, 0.7])
def test_continuous_rls_integrates_12_13_exactly(beta):
    # one update against a fine RK4 integration of Pdot = beta P - P phi phi^T P / m^2,
    # thetadot = P eps phi / m^2 with z and phi held over ts
    ts, p = 0.2, 3
    rng = np.random.default_rng(5)
    phi, z = rng.standard_normal(p), 1.7
    theta0, a = rng.standard_normal(p), rng.standard_normal((p, p))
    p0 = a @ a.T + 0.5 * np.eye(p)
    # the formula alone: P may grow past p0 in the unexcited directions here
    rls = ContinuousRLS(p, ts, p0=p0, forgetting_rate=beta, anti_windup=False)
    new = jax.jit(rls.update)(rls.init(theta0), z, phi)
    m2 = (1.0 + phi @ phi) ** 2

    def field(y):
        P, th = y[: p * p].reshape(p, p), y[p * p :]
        Pd = beta * P - P @ np.outer(phi, phi) @ P / m2
        return np.concatenate([Pd.ravel(), P @ phi * (z - th @ phi) / m2])

    y, h = np.concatenate([p0.ravel(), theta0]), ts / 400
    for _ in range(400):
        k1 = field(y)
        k2 = field(y + h / 2 * k1)
        k3 = field(y + h / 2 * k2)
        k4 = field(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(np.asarray(new.P), y[: p * p].reshape(p, p), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(new.theta), y[p * p :], rtol=1e-9, atol=1e-12)


def test_covariance_windup_is_bounded_by_caps_and_resets():
    p, n, lam = 2, 200, 0.9
    theta_star, phi, z = random_regression(p=p, n=n, seed=4)
    phi[50:, 1] = 0.0  # second direction unexcited after 50 samples: P winds up with lam < 1
    z = phi @ theta_star

    def max_eig(states):
        return np.linalg.eigvalsh(np.asarray(states.P)).max(axis=1)

    free = run_rls(DiscreteRLS(p, p0=10.0, forgetting=lam, anti_windup=False), np.zeros(p), z,
                   phi)
    default = run_rls(DiscreteRLS(p, p0=10.0, forgetting=lam), np.zeros(p), z, phi)
    capped = run_rls(
        DiscreteRLS(p, p0=10.0, forgetting=lam, max_eigenvalue=50.0), np.zeros(p), z, phi
    )
    reset = run_rls(DiscreteRLS(p, p0=10.0, forgetting=lam, reset_trace=100.0), np.zeros(p), z, phi)
    assert max_eig(free)[-1] > 1e6  # the windup being guarded against
    assert max_eig(default).max() <= 10.0 * (1 + 1e-12)  # never less certain than at start
    assert max_eig(capped).max() <= 50.0 * (1 + 1e-12)
    assert np.trace(np.asarray(reset.P), axis1=1, axis2=2).max() <= 100.0
    for states in (free, default, capped, reset):
        assert np.all(np.linalg.eigvalsh(np.asarray(states.P)) > 0)
        np.testing.assert_allclose(np.asarray(states.theta[-1]), theta_star, atol=1e-4)


@pytest.mark.parametrize("anti_windup", [True, False])
def test_forgetting_under_one_direction_of_excitation_keeps_p_definite(anti_windup):
    """Forgetting with the regressor always along (1, 1): P grows by 1 / lam per update
    in the other direction. It stays symmetric positive definite and bounded by default;
    with the anti-windup off it is reset to p0 when it loses definiteness, and says so."""
    rls = DiscreteRLS(2, p0=1e8, forgetting=0.99, anti_windup=anti_windup)
    n = 4000
    phi = np.ones((n, 2))
    z = 3.0 + 0.01 * np.random.default_rng(0).standard_normal(n)
    states = run_rls(rls, np.zeros(2), z, phi)
    eig = np.linalg.eigvalsh(np.asarray(states.P))
    assert np.all(np.isfinite(eig)) and np.all(eig > 0)
    assert not np.any(np.asarray(states.skipped)), "no update may be frozen out"
    assert int(states.count[-1]) == n
    theta = np.asarray(states.theta)
    assert np.all(np.isfinite(theta)) and np.all(np.abs(theta) < 10.0)
    np.testing.assert_allclose(theta[-1].sum(), 3.0, atol=0.05)  # what the data inform
    if anti_windup:
        assert eig.max() <= 1e8 * (1 + 1e-12) and int(states.resets[-1]) == 0
    else:
        assert int(states.resets[-1]) > 0  # reported, not silent


def test_projection_and_dead_zone():
    theta_star, phi, z = random_regression(p=3, n=200, seed=8)
    lo, hi = theta_star - 0.1, theta_star + 0.1
    box = run_rls(DiscreteRLS(3, p0=1e4, bounds=(lo, hi)), (lo + hi) / 2 - 0.05, z, phi)
    thetas = np.asarray(box.theta)
    assert np.all((thetas >= lo) & (thetas <= hi))
    np.testing.assert_allclose(thetas[-1], theta_star, atol=1e-5)

    rls = DiscreteRLS(3, p0=1e4, dead_zone=0.5)
    s0 = rls.init(theta_star + 0.01)
    # five samples whose prediction errors stay below 0.5, then one well outside
    phis = np.concatenate([phi[:5] * 0.1, phi[5:6]])
    zs = phis @ theta_star + np.array([0, 0, 0, 0, 0, 5.0])
    states = run_rls(rls, theta_star + 0.01, zs, phis)
    assert np.all(np.abs(np.asarray(states.eps[:5])) < 0.5)
    np.testing.assert_array_equal(np.asarray(states.theta[4]), np.asarray(s0.theta))
    np.testing.assert_array_equal(np.asarray(states.P[4]), np.asarray(s0.P))
    assert not np.allclose(np.asarray(states.theta[5]), np.asarray(s0.theta))


# ---------------------------------------------------------------------------- the model


def test_parameterisation_reproduces_cart_pendulum_dynamics(pendulum, pendulum_lp):
    lp = pendulum_lp
    assert lp.rows == (1, 3)  # the kinematic rows hold no parameter
    assert lp.unknown_names == ("gravity_over_length", "inverse_length", "cart_damping")
    assert [g.params for g in lp.groups] == [(0, 1), (2,)]
    rng = np.random.default_rng(0)
    x = rng.standard_normal((20, 4)) * [3, 3, 1, 1]
    u = rng.uniform(-10, 10, (20, 1))
    theta_u = rng.uniform(-5, 20, (20, 3))

    @jax.jit
    @jax.vmap
    def check(x, u, theta_u):
        phi, kappa = lp.signals(x, u)
        return phi @ theta_u + kappa, pendulum.f(x, u, lp.full_params(theta_u)), phi

    lhs, f, phi = (np.asarray(a) for a in check(x, u, theta_u))
    np.testing.assert_allclose(lhs, f[:, [1, 3]], rtol=1e-13, atol=1e-12)
    zero = np.zeros(20)
    expected = [[np.sin(x[:, 0]), np.cos(x[:, 0]) * u[:, 0], zero], [zero, zero, -x[:, 3]]]
    np.testing.assert_allclose(phi, np.moveaxis(np.array(expected), -1, 0), atol=1e-15)


def test_parameterisation_with_known_parameters(pendulum):
    lp = LinearParameterisation(pendulum, unknown=["cart_damping"])
    assert lp.rows == (3,) and lp.unknown == (2,)
    np.testing.assert_array_equal(lp.unknown_indices, [2])
    x, u = jnp.array([0.4, 1.0, 0.2, -0.7]), jnp.array([3.0])
    base = jnp.asarray(pendulum.params)
    np.testing.assert_allclose(np.asarray(jax.jit(lp.offset)(x, u)), [u[0]])
    full = lp.full_params(jnp.array([1.5]), base)
    np.testing.assert_allclose(np.asarray(full), [*pendulum.params[:2], 1.5])
    both = LinearParameterisation(pendulum, rows=["theta_dot"], unknown=[1])
    np.testing.assert_allclose(
        np.asarray(jax.jit(both.offset)(x, u)), [pendulum.params[0] * np.sin(0.4)], rtol=1e-14
    )


def _toy(dynamics, n_params=2, names=None):
    # check=False: control-affinity is not under test, and its eager check is slow
    return System(dynamics, 2, 1, params=np.full(n_params, 0.7), param_names=names, check=False)


def test_nonlinear_parameter_is_refused():
    def squared(x, u, th):
        return jnp.array([x[1], th[0] * x[0] + th[1] ** 2 * jnp.sin(x[0]) + u[0]])

    with pytest.raises(NotLinearInParametersError, match="state 'x1'.*parameter 'damp'"):
        LinearParameterisation(_toy(squared, names=("stiff", "damp")))
    # known, it may enter in any way
    LinearParameterisation(_toy(squared, names=("stiff", "damp")), unknown=["stiff"])

    def bilinear(x, u, th):
        return jnp.array([x[1], th[0] * th[1] * x[0] + u[0]])

    with pytest.raises(NotLinearInParametersError, match="product of parameters 'a' and 'b'"):
        LinearParameterisation(_toy(bilinear, names=("a", "b")))

    def cubic_at_zero(x, u, th):  # d2f/dth2 vanishes at th = 0, not elsewhere
        return jnp.array([x[1], th[0] ** 3 * x[0] + th[1] * x[1] + u[0]])

    system = System(cubic_at_zero, 2, 1, params=[0.0, 1.0], check=False)
    with pytest.raises(NotLinearInParametersError, match="theta0"):
        LinearParameterisation(system)


def test_parameterisation_argument_errors(pendulum, pendulum_lp):
    with pytest.raises(ValueError, match="unknown: unknown name 'length'"):
        LinearParameterisation(pendulum, unknown=["length"])
    with pytest.raises(ValueError, match="rows: .*'theta'.*no unknown parameter"):
        LinearParameterisation(pendulum, rows=["theta"])
    with pytest.raises(ValueError, match="enter none of the selected"):
        LinearParameterisation(pendulum, rows=["cart_v"], unknown=["cart_damping", 0])
    with pytest.raises(ValueError, match="duplicates"):
        LinearParameterisation(pendulum, unknown=[0, "gravity_over_length"])
    with pytest.raises(ValueError, match="combine"):
        LinearParameterisation(pendulum, combine="median")
    with pytest.raises(ValueError, match="theta_u must have shape"):
        pendulum_lp.full_params(jnp.zeros(2))


# ---------------------------------------------------------------------------- filters


def _filter_residuals(lp, ts, hold, xs, inputs):
    """max over the run of |z - theta*^T phi_f| per row (the true parameters)."""
    system = lp.system
    filt = RegressionFilter(lp, ts, pole=1.0, hold=hold)
    u_prev = np.concatenate([inputs[:1], inputs])[: len(xs)]

    def body(s, xu):
        s, z, phi, ok = filt.step(s, xu[0], xu[1])
        return s, (z, phi, ok)

    _, (z, phi, ok) = jax.jit(lambda x, u: jax.lax.scan(body, filt.init(), (x, u)))(
        jnp.asarray(xs), jnp.asarray(u_prev)
    )
    assert not bool(ok[0]) and bool(np.all(ok[1:]))  # the first sample primes the filters
    z, phi = np.asarray(z), np.asarray(phi)
    res = (z - phi @ system.params)[1:]
    return np.abs(res).max(axis=0), np.abs(z[1:]).max(axis=0), lp, z, phi


@pytest.fixture(scope="module")
def filter_residuals(pendulum_lp, pendulum_fine, pendulum_run):
    out = {}
    for ts, inputs, xs, _ in (pendulum_fine, pendulum_run):
        for hold in ("zoh", "foh"):
            out[hold, ts] = _filter_residuals(pendulum_lp, ts, hold, xs, inputs)
    return out


def _flow_derivatives(system, fine, inputs, rows):
    """max |xdot|, |xddot|, |xdddot| of the rows along the fine trajectory (input held)."""
    theta = jnp.asarray(system.params)
    x = jnp.asarray(fine.reshape(-1, fine.shape[-1]))
    u = jnp.asarray(np.repeat(inputs, fine.shape[1], axis=0))

    def derivs(x, u):
        f = lambda y: system.f(y, u, theta)  # noqa: E731
        f1 = f(x)
        f2 = jax.jvp(f, (x,), (f1,))[1]
        f3 = jax.jvp(lambda y: jax.jvp(f, (y,), (f(y),))[1], (x,), (f1,))[1]
        return jnp.stack([f1, f2, f3])

    d = np.asarray(jax.jit(jax.vmap(derivs))(x, u))[:, :, list(rows)]
    return np.abs(d).max(axis=0)  # (3, rows)


@pytest.fixture(scope="module")
def flow_derivatives(pendulum, pendulum_lp, pendulum_fine):
    _, inputs, _, fine = pendulum_fine
    return _flow_derivatives(pendulum, fine, inputs, pendulum_lp.rows)


@pytest.mark.parametrize("hold", ["zoh", "foh"])
def test_filtered_regression_holds_on_a_simulated_trajectory(
    pendulum_fine, filter_residuals, flow_derivatives, hold
):
    a = 1.0  # the pole used by _filter_residuals
    ts, inputs, _, fine = pendulum_fine
    res, z_max, lp, _, _ = filter_residuals[hold, ts]
    d1, d2, d3 = flow_derivatives
    # w = z - theta^T phi_f obeys w' = -a w + d with w(t0) = 0 (steady-state priming) and
    # the forcing d = [xdot_i - held xdot_i] + a [x_i - held x_i], so |w| <= max|d| / a:
    # zoh: |d| <= ts (max|xddot| + a max|xdot|); foh (linear interpolation):
    # |d| <= ts^2 / 8 (max|xdddot| + a max|xddot|).
    bound = ts * (d2 + a * d1) / a if hold == "zoh" else ts**2 / 8 * (d3 + a * d2) / a
    assert np.all(res <= bound), (res, bound)
    # against the signal itself: a few % (zoh) and well under 1 % (foh) at ts = 0.025 s
    assert np.all(res < (0.05 if hold == "zoh" else 2e-3) * z_max), res / z_max


def test_filter_discretisation_orders(pendulum_fine, pendulum_run, filter_residuals):
    coarse, fine = pendulum_run[0], pendulum_fine[0]
    for hold, order in (("zoh", 1.0), ("foh", 2.0)):
        observed = np.log2(filter_residuals[hold, coarse][0] / filter_residuals[hold, fine][0])
        np.testing.assert_allclose(observed, order, atol=0.35, err_msg=hold)


def test_lowpass_coefficients_are_exact():
    # exact for s = 1 (zoh and foh) and for s linear in t (foh): compare with the
    # closed-form solution of eta' = -a eta + s
    a, ts, eta0 = 1.3, 0.4, 0.2
    e = np.exp(-a * ts)
    decay, w0, w1 = lowpass_coefficients(a, ts, "zoh")
    assert np.isclose(decay * eta0 + w0, e * eta0 + (1 - e) / a) and w1 == 0.0
    decay, w0, w1 = lowpass_coefficients(a, ts, "foh")
    exact = e * eta0 + (ts / a - (1 - e) / a**2)  # s(t) = t from 0 to ts
    assert np.isclose(decay * eta0 + w1 * ts, exact, rtol=1e-13)
    assert np.isclose(w0 + w1, (1 - e) / a, rtol=1e-13)


# ---------------------------------------------------------------------------- online


@pytest.fixture(scope="module")
def paper_estimators(pendulum_lp, pendulum_run):
    """The paper's P0 values (glider 5e4 I, fish 1e8 I) on the pendulum at ts = 0.05 s."""
    lp = pendulum_lp
    ts = pendulum_run[0]
    return {p0: OnlineEstimator(lp, DiscreteRLS(3, p0=p0), ts=ts, hold="foh") for p0 in (5e4, 1e8)}


@pytest.mark.parametrize("p0", [5e4, 1e8])
def test_paper_p0_values_stay_bounded_and_converge(pendulum, pendulum_run, paper_estimators, p0):
    ts, inputs, xs, _ = pendulum_run
    theta_star = pendulum.params
    est = paper_estimators[p0]
    states, estimates = run_online(est, 0.5 * theta_star, xs, inputs)
    assert np.all(np.isfinite(estimates))
    assert np.abs(estimates).max() < 2.0 * np.abs(theta_star).max()
    # within 1 % after 20 s: the foh filter residual biases the regression by ~0.3 % here
    np.testing.assert_allclose(estimates[-1], theta_star, rtol=1e-2)
    assert not np.any(np.asarray(states.skipped))
    for P in (np.asarray(P) for P in est.covariances(states)):  # (time, p, p) per group
        np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
        assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.all(np.asarray(est.excitation(states)[-1]) > 1e-3)  # the multi-sine excites


@pytest.mark.parametrize("p0", [5e4, 1e8])
def test_printed_eq_16_with_old_covariance_diverges(pendulum, pendulum_run, filter_residuals, p0):
    # documents the erratum: (16) as printed, theta += P(k) eps phi / m with P(k), on the
    # filtered regressors of the theta_dot row of the same run
    _, _, _, zs, phis = filter_residuals["foh", pendulum_run[0]]
    zs, phis = zs[1:, 0], phis[1:, 0, :2]
    theta_star = pendulum.params[:2]
    theta, P, worst = 0.5 * theta_star, p0 * np.eye(2), 0.0
    for z, f in zip(zs, phis, strict=True):
        m = 1.0 + f @ f
        theta = theta + P @ f * (z - theta @ f) / m
        P = P - np.outer(P @ f, f @ P) / (m + f @ P @ f)
        worst = max(worst, np.abs(theta).max())
    assert worst > 1e3 * np.abs(theta_star).max()
    stable = run_rls(DiscreteRLS(2, p0=p0), 0.5 * theta_star, zs, phis)
    assert np.abs(np.asarray(stable.theta)).max() < 2.0 * np.abs(theta_star).max()
    np.testing.assert_allclose(np.asarray(stable.theta[-1]), theta_star, rtol=1e-2)


@pytest.mark.parametrize("kind", ["continuous", "zoh"])
def test_online_estimator_variants_converge(pendulum, pendulum_lp, pendulum_run, kind):
    ts, inputs, xs, _ = pendulum_run
    theta_star = pendulum.params
    lp = pendulum_lp
    if kind == "continuous":
        est = OnlineEstimator(lp, ContinuousRLS(3, ts, p0=1e4), ts=ts, hold="foh")
        tol = 1e-2
    else:
        # zoh: the O(ts) filter residual (about 4 % of z here) biases the estimates
        est = OnlineEstimator(lp, DiscreteRLS(3, p0=1e4), ts=ts, hold="zoh")
        tol = 6e-2
    _, estimates = run_online(est, 1.5 * theta_star, xs, inputs)
    np.testing.assert_allclose(estimates[-1], theta_star, rtol=tol)


def test_excitation_vanishes_at_rest(pendulum, pendulum_run, paper_estimators):
    est = paper_estimators[5e4]
    n = len(pendulum_run[2])
    xs = np.zeros((n, 4))  # at rest upright, no input: phi = 0, nothing to learn from
    states, estimates = run_online(est, 0.5 * pendulum.params, xs, np.zeros((n, 1)))
    np.testing.assert_array_equal(np.asarray(est.excitation(states)[-1]), [0.0, 0.0])
    np.testing.assert_allclose(estimates[-1], 0.5 * pendulum.params)


@pytest.fixture(scope="module")
def shared():
    """A model whose parameter 'k' enters both rows ('c' only the second), and a run."""

    def dyn(x, u, th):
        k, c = th
        return jnp.array([k * jnp.sin(x[1]) + u[0], -k * x[0] - c * x[1] + 2.0 * u[0]])

    system = System(dyn, 2, 1, params={"k": 1.5, "c": 0.4}, check=False)
    ts, n = 0.02, 600
    inputs = exciting_input(ts, n) * 0.3
    xs, _ = simulate(system, system.params, [0.2, -0.1], inputs, ts)
    return system, ts, inputs, xs


def test_shared_parameter_per_row_combination(shared):
    system, ts, inputs, xs = shared
    rls = DiscreteRLS(2, p0=1e4)
    first = OnlineEstimator(LinearParameterisation(system), rls, ts=ts, hold="foh")
    mean = OnlineEstimator(LinearParameterisation(system, combine="mean"), rls, ts=ts, hold="foh")
    assert [g.params for g in first.parameterisation.groups] == [(0,), (0, 1)]
    states, estimates = run_online(first, [0.5, 1.0], xs, inputs)
    last = jax.tree_util.tree_map(lambda a: a[-1], states)
    row0, row1 = first.group_estimates(last)
    assert row0.shape == (1,) and row1.shape == (2,)  # unpadded
    k_rows = np.array([float(row0[0]), float(row1[0])])
    c = float(row1[1])
    # "first": row 0 owns k; "mean": the rows' estimates of k are averaged
    np.testing.assert_array_equal(estimates[-1], [k_rows[0], c])
    np.testing.assert_allclose(np.asarray(mean.estimate(last)), [k_rows.mean(), c], rtol=1e-15)
    np.testing.assert_allclose(k_rows, system.params[0], rtol=1e-2)  # both rows identify k
    np.testing.assert_allclose(estimates[-1], system.params, rtol=1e-2)


def test_shared_parameter_joint(shared):
    system, ts, inputs, xs = shared
    lp = LinearParameterisation(system, joint=True)
    assert lp.groups == (((0, 1), (0, 1)),)
    est = OnlineEstimator(lp, DiscreteRLS(2, p0=1e4), ts=ts, hold="foh")
    states, estimates = run_online(est, [0.5, 1.0], xs, inputs)
    np.testing.assert_array_equal(estimates[-1], np.asarray(est.group_estimates(states)[0][-1]))
    assert np.asarray(states.eps).shape == (len(xs), 2)
    np.testing.assert_allclose(estimates[-1], system.params, rtol=1e-2)


# ---------------------------------------------------------------------------- faults


def test_construction_faults_name_the_argument(pendulum_lp):
    with pytest.raises(ValueError, match="p0 must be symmetric"):
        DiscreteRLS(2, p0=[[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match="p0 must be positive definite"):
        DiscreteRLS(2, p0=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="p0 must be positive definite"):
        ContinuousRLS(2, 0.1, p0=-1.0)
    with pytest.raises(ValueError, match=r"p0 must be a \(3, 3\) matrix"):
        DiscreteRLS(3, p0=np.eye(2))
    with pytest.raises(ValueError, match="bounds: lower bound 2.0 exceeds upper bound 1.0"):
        DiscreteRLS(2, bounds=([0.0, 2.0], [1.0, 1.0]))
    for lam in (0.0, 1.5, -0.2):
        with pytest.raises(ValueError, match="forgetting must be in"):
            DiscreteRLS(2, forgetting=lam)
    with pytest.raises(ValueError, match="forgetting_rate"):
        ContinuousRLS(2, 0.1, forgetting_rate=-1.0)
    with pytest.raises(ValueError, match="ts must be"):
        ContinuousRLS(2, 0.0)
    with pytest.raises(ValueError, match="reset_trace"):
        DiscreteRLS(2, p0=10.0, reset_trace=15.0)
    with pytest.raises(ValueError, match="min_eigenvalue"):
        DiscreteRLS(2, min_eigenvalue=2.0, max_eigenvalue=1.0)
    with pytest.raises(ValueError, match="normaliser"):
        DiscreteRLS(2, normaliser=0.0)
    with pytest.raises(ValueError, match="n_params"):
        DiscreteRLS(0)
    lp = pendulum_lp
    for pole in (0.0, -1.0):
        with pytest.raises(ValueError, match="pole must be"):
            OnlineEstimator(lp, DiscreteRLS(3), ts=0.1, pole=pole)
    with pytest.raises(ValueError, match="ts must be"):
        RegressionFilter(lp, ts=0.0)
    with pytest.raises(ValueError, match="hold"):
        RegressionFilter(lp, ts=0.1, hold="linear")
    with pytest.raises(ValueError, match=r"rls.n_params \(2\)"):
        OnlineEstimator(lp, DiscreteRLS(2), ts=0.1)
    with pytest.raises(ValueError, match=r"rls.ts \(0.2\) must equal ts \(0.1\)"):
        OnlineEstimator(lp, ContinuousRLS(3, 0.2), ts=0.1)
    with pytest.raises(ValueError, match="excitation_window"):
        OnlineEstimator(lp, DiscreteRLS(3), ts=0.1, excitation_window=0.0)


def test_dimension_faults_at_use(pendulum_lp):
    rls = DiscreteRLS(3)
    with pytest.raises(ValueError, match=r"theta0 must have shape \(3,\)"):
        rls.init(np.zeros(2))
    with pytest.raises(ValueError, match="outside bounds"):
        DiscreteRLS(1, bounds=(0.0, 1.0)).init([2.0])
    s = rls.init(np.zeros(3))
    with pytest.raises(ValueError, match=r"phi of shape \(1, 3\)"):
        rls.update(s, 1.0, np.zeros(2))
    with pytest.raises(ValueError, match=r"z of shape \(2,\)"):
        rls.update(rls.init(np.zeros(3), n_obs=2), 1.0, np.zeros(3))
    est = OnlineEstimator(pendulum_lp, rls, ts=0.1)
    with pytest.raises(ValueError, match="theta0 must have length 3"):
        est.init(np.zeros(4))
    with pytest.raises(ValueError, match=r"x must have shape \(4,\)"):
        est.update(est.init(), np.zeros(3), np.zeros(1))


_SMALL = DiscreteRLS(2, p0=100.0)
_SMALL_UPDATE = jax.jit(_SMALL.update)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_data_are_skipped_by_rls(bad):
    rls, update = _SMALL, _SMALL_UPDATE
    s = update(rls.init([0.1, 0.2]), 1.0, jnp.array([1.0, 0.5]))
    for z, phi in ((bad, [1.0, 2.0]), (1.0, [bad, 2.0])):
        new = update(s, z, jnp.asarray(phi))
        assert bool(new.skipped) and int(new.count) == int(s.count)
        np.testing.assert_array_equal(np.asarray(new.theta), np.asarray(s.theta))
        np.testing.assert_array_equal(np.asarray(new.P), np.asarray(s.P))
    assert not bool(update(new, 1.0, jnp.array([1.0, 2.0])).skipped)


def test_non_finite_measurement_is_skipped_and_filters_restart(
    pendulum, pendulum_run, paper_estimators
):
    _, inputs, xs, _ = pendulum_run
    est = paper_estimators[5e4]
    xs = xs.copy()
    bad = [100, 101, 250]
    xs[100, 1] = np.nan
    xs[101, 2] = np.inf
    xs[250, 0] = np.nan
    states, estimates = run_online(est, 0.5 * pendulum.params, xs, inputs)
    skipped, updated = np.asarray(states.skipped), np.asarray(states.updated)
    np.testing.assert_array_equal(np.nonzero(skipped)[0], bad)
    assert np.all(np.isfinite(estimates))
    for k in bad:
        np.testing.assert_array_equal(estimates[k], estimates[k - 1])  # kept
        assert np.all(np.isnan(np.asarray(states.eps[k])))
    # the next finite sample primes the filters again and carries no update
    assert not updated[102] and not updated[251] and updated[103] and updated[252]
    np.testing.assert_array_equal(estimates[102], estimates[99])
    np.testing.assert_allclose(estimates[-1], pendulum.params, rtol=1e-2)


@pytest.mark.parametrize(
    "options",
    [{}, {"bounds": ([0.0, 0.0, 0.0], [50.0, 5.0, 5.0]), "max_eigenvalue": 4e4,
          "forgetting": 0.99}],
)
def test_stacked_groups_equal_separate_estimators(pendulum, pendulum_run, options):
    # the groups (sizes 2 and 1) are padded and updated in one vmap; each must get
    # exactly what its own estimator, fed the same filtered samples, computes
    ts, inputs, xs, _ = pendulum_run
    lp = LinearParameterisation(pendulum)
    assert [len(g.params) for g in lp.groups] == [2, 1]
    est = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=5e4, **options), ts=ts)
    theta0 = 0.5 * pendulum.params
    states, _ = run_online(est, theta0, xs, inputs)
    u_prev = np.concatenate([inputs[:1], inputs])[: len(xs)]
    filters = est.filter.init()
    singles = [
        e.init(jnp.asarray(theta0)[jnp.asarray(g.params)])
        for e, g in zip(est.estimators, lp.groups, strict=True)
    ]
    filter_step = jax.jit(est.filter.step)
    updates = [jax.jit(e.update) for e in est.estimators]
    for k in range(len(xs)):
        filters, z, phi_f, valid = filter_step(filters, xs[k], u_prev[k], jnp.asarray(theta0))
        if bool(valid):
            singles = [
                update(s, z[np.asarray(g.rows)], phi_f[np.ix_(g.rows, g.params)])
                for update, s, g in zip(updates, singles, lp.groups, strict=True)
            ]
    for k, (theta, P) in enumerate(
        zip(est.group_estimates(states), est.covariances(states), strict=True)
    ):
        np.testing.assert_allclose(theta[-1], singles[k].theta, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(P[-1], singles[k].P, rtol=1e-9, atol=1e-9)
