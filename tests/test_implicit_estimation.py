"""Estimation for models ``M(x, theta) xdot = F(x, u, theta)``: a cart-pole's masses and length.

The cart-pole (state ``(x, phi, v, omega)``, ``phi`` from upright, input the force on the
cart), by Lagrange's equations with a point mass ``m_p`` at distance ``l``:

    (m_c + m_p) vdot + m_p l cos(phi) omegadot = u + m_p l sin(phi) omega^2
    m_p l cos(phi) vdot + m_p l^2 omegadot     = m_p l g sin(phi)

is linear in the lumps ``(m_c + m_p, m_p l, m_p l^2)``, from which ``l = (m_p l^2)/(m_p l)``,
``m_p = (m_p l)^2/(m_p l^2)`` and ``m_c = (m_c + m_p) - m_p``; gravity is a known parameter.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.cost import QuadraticTrackingCost, wrap_angle
from asap.estimation import (
    DiscreteRLS,
    ImplicitEstimator,
    ImplicitParameterisation,
    LinearParameterisation,
    NotLinearInParametersError,
    OnlineEstimator,
    RegressionFilter,
)
from asap.integrators import rk4_step
from asap.models import cart_pendulum
from asap.models.cart_pendulum import cart_pendulum_dynamics

LUMPS = ("total_mass", "pole_moment", "pole_inertia")  # m_c + m_p, m_p l, m_p l^2
STATES = ("cart_x", "angle", "cart_v", "rate")


def lumps(cart_mass, pole_mass, length):
    return np.array([cart_mass + pole_mass, pole_mass * length, pole_mass * length**2])


def physical(theta):
    """``(m_c, m_p, l)`` from the lumps."""
    total, moment, inertia = np.moveaxis(np.asarray(theta)[..., :3], -1, 0)
    pole_mass = moment**2 / inertia
    return np.stack([total - pole_mass, pole_mass, inertia / moment], axis=-1)


def mass_matrix(x, theta):
    total, moment, inertia, _ = theta
    c = jnp.cos(x[1])
    return jnp.array([[total, moment * c], [moment * c, inertia]])


def forces(x, u, theta):
    _, moment, _, gravity = theta
    s = jnp.sin(x[1])
    return jnp.array([x[2], x[3], u[0] + moment * s * x[3] ** 2, moment * gravity * s])


TRUE = (1.0, 0.3, 0.6)  # m_c (kg), m_p (kg), l (m)
WRONG = (0.6, 0.5, 0.9)
TS = 0.02


def start_of(params):
    """The full parameter vector: the lumps of ``(m_c, m_p, l)`` and gravity."""
    return np.concatenate([lumps(*params), [9.81]])


TRUTH = start_of(TRUE)


def model(unknown=LUMPS, **kwargs):
    params = dict(zip(LUMPS, lumps(*TRUE), strict=True)) | {"gravity": 9.81}
    return ImplicitParameterisation(
        mass_matrix, forces, 4, 1, params, unknown=unknown, state_names=STATES,
        input_names=("force",), input_bounds=(-20.0, 20.0), name="cart_pole", **kwargs,
    )


@pytest.fixture(scope="module")
def cart_pole():
    return model()


def simulate(system, x0, inputs, ts, substeps=10):
    """The plant with each input held over ``ts`` (RK4): samples ``(K + 1, n)`` and the
    substep states ``(K, substeps, n)``."""
    theta = jnp.asarray(system.params)

    def step(x, uk):
        def sub(x, _):
            return rk4_step(lambda y, t: system.f(y, uk, theta), x, 0.0, ts / substeps), x

        x1, fine = jax.lax.scan(sub, x, None, length=substeps)
        return x1, (x1, fine)

    _, (xs, fine) = jax.jit(lambda x, u: jax.lax.scan(step, x, u))(jnp.asarray(x0), inputs)
    return np.concatenate([np.asarray(x0)[None], np.asarray(xs)]), np.asarray(fine)


def exciting_force(ts, n):
    t = np.arange(n) * ts
    return (8 * np.sin(1.3 * t) + 6 * np.sin(3.7 * t + 1.0) + 4 * np.sin(7.1 * t))[:, None]


def run_filter(flt, xs, inputs, base):
    """``(z, phi_f)`` at every sample; ``u_prev`` is the input held before the sample."""
    u_prev = np.concatenate([inputs[:1], inputs])[: len(xs)]

    def body(s, xu):
        s, z, phi, ok = flt.step(s, xu[0], xu[1], base)
        return s, (z, phi, ok)

    _, (z, phi, ok) = jax.jit(lambda x, u: jax.lax.scan(body, flt.init(), (x, u)))(
        jnp.asarray(xs), jnp.asarray(u_prev))
    assert not bool(ok[0]) and bool(np.all(ok[1:]))  # the first sample primes the filters
    return np.asarray(z)[1:], np.asarray(phi)[1:]


# ---------------------------------------------------------------------------- the model


def test_the_explicit_system_is_the_textbook_cart_pole(cart_pole):
    m_c, m_p, l = TRUE
    g = 9.81
    rng = np.random.default_rng(3)
    for x, u in zip(rng.normal(size=(5, 4)) * 2, rng.normal(size=(5, 1)) * 5, strict=True):
        s, c = np.sin(x[1]), np.cos(x[1])
        d = m_c + m_p * s**2
        vdot = (u[0] + m_p * s * (l * x[3] ** 2 - g * c)) / d
        omegadot = (-u[0] * c - m_p * l * x[3] ** 2 * s * c + (m_c + m_p) * g * s) / (l * d)
        xdot = cart_pole.system.f(jnp.asarray(x), jnp.asarray(u), jnp.asarray(TRUTH))
        np.testing.assert_allclose(xdot, [x[2], x[3], vdot, omegadot], rtol=1e-12)
    assert cart_pole.row_names == ("cart_v", "rate")
    assert cart_pole.unknown_names == LUMPS
    assert cart_pole.explicit_states == (0, 1)  # the states whose rates are known: x, phi
    np.testing.assert_allclose(physical(lumps(*TRUE)), TRUE, rtol=1e-14)


def test_momentum_rate_is_the_derivative_of_the_momentum(cart_pole):
    """``g = dp/dt`` along the model: the identity the filters rest on, by forward mode."""
    theta = jnp.asarray(TRUTH)
    rng = np.random.default_rng(4)

    @jax.jit
    @jax.vmap
    def check(x, u):
        p, g = cart_pole.momentum(x, u, theta)
        xdot = cart_pole.system.f(x, u, theta)
        dp = jax.jvp(lambda y: cart_pole.momentum(y, u, theta)[0], (x,), (xdot,))[1]
        P, G = cart_pole.regression_signals(x, u)
        bar = jnp.append(theta[:3], 1.0)
        return g, dp, P @ bar, p, G @ bar

    g, dp, pp, p, gg = check(jnp.asarray(rng.normal(size=(8, 4))),
                             jnp.asarray(rng.normal(size=(8, 1))))
    np.testing.assert_allclose(g, dp, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pp, p, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(gg, g, rtol=1e-13, atol=1e-14)


def test_explicit_rows_reduce_to_the_regression_filter():
    """``M = I``: the filters of an explicit, linear model are those of RegressionFilter."""
    system = cart_pendulum(length=0.8, cart_damping=0.3)
    implicit = ImplicitParameterisation(
        lambda x, theta: jnp.eye(4), cart_pendulum_dynamics, 4, 1,
        dict(zip(system.param_names, system.params, strict=True)),
        state_names=system.state_names, state_scale=system.state_scale, joint=False,
    )
    linear = LinearParameterisation(system)
    assert (implicit.rows, implicit.unknown, implicit.groups) == (
        linear.rows, linear.unknown, linear.groups)
    assert implicit.explicit_states == (0, 2)  # the rows without parameters
    inputs = exciting_force(0.05, 100) / 2
    xs, _ = simulate(system, [0.5, 1.0, 0.0, 0.5], inputs, 0.05)
    base = jnp.asarray(system.params)
    for hold in ("zoh", "foh"):
        za, pa = run_filter(ImplicitEstimator(implicit, DiscreteRLS(3), 0.05, hold=hold).filter,
                            xs, inputs, base)
        zb, pb = run_filter(RegressionFilter(linear, 0.05, hold=hold), xs, inputs, base)
        np.testing.assert_allclose(za, zb, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(pa, pb, rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------------------- (a) the identity


@pytest.fixture(scope="module")
def trajectory(cart_pole):
    """12 s under a multi-sine force held over 0.04 s, sampled every 0.02 s."""
    inputs = np.repeat(exciting_force(0.04, 300), 2, axis=0)
    xs, fine = simulate(cart_pole.system, [0.0, 0.5, 0.0, 1.0], inputs, 0.02)
    return inputs, xs, fine


@pytest.fixture(scope="module")
def residuals(cart_pole, trajectory):
    """``max |z - theta*^T phi_f|`` per row and ``max |z|``, per hold and period."""
    inputs, xs, _ = trajectory
    truth = jnp.asarray(cart_pole.system.params)
    out = {}
    for hold in ("zoh", "foh"):
        for step in (1, 2):
            est = ImplicitEstimator(cart_pole, DiscreteRLS(3), 0.02 * step, hold=hold)
            z, phi = run_filter(est.filter, xs[::step], inputs[::step], truth)
            # the size of the terms: the pole's row is homogeneous in the lumps, its z is 0
            terms = np.abs(phi * truth[:3]).max(axis=(0, 2))
            out[hold, step] = (np.abs(z - phi @ truth[:3]).max(axis=0), terms)
    return out


def _sigma_derivatives(cart_pole, fine, inputs, a=1.0):
    """max |sigma'|, |sigma''| per row along the substeps, ``sigma = g + a p = p' + a p``."""
    theta = jnp.asarray(cart_pole.system.params)
    x = jnp.asarray(fine.reshape(-1, 4))
    u = jnp.asarray(np.repeat(inputs, fine.shape[1], axis=0))

    def derivs(x, u):
        f = lambda y: cart_pole.system.f(y, u, theta)  # noqa: E731
        sigma = lambda y: (lambda pg: pg[1] + a * pg[0])(cart_pole.momentum(y, u, theta))  # noqa: E731
        d1 = lambda y: jax.jvp(sigma, (y,), (f(y),))[1]  # noqa: E731
        return jnp.stack([d1(x), jax.jvp(d1, (x,), (f(x),))[1]])

    return np.abs(np.asarray(jax.jit(jax.vmap(derivs))(x, u))).max(axis=0)


@pytest.mark.parametrize("hold", ["zoh", "foh"])
def test_filtered_identity_holds_within_its_derived_bound(cart_pole, trajectory, residuals, hold):
    inputs, _, fine = trajectory
    d1, d2 = _sigma_derivatives(cart_pole, fine, inputs)
    res, terms = residuals[hold, 1]
    ts, a = 0.02, 1.0
    # |e| <= max|sigma - sigma_held| / a (module notes of asap.estimation._implicit), above
    # the floor of the simulated trajectory's own RK4 error
    bound = (ts * d1 / a if hold == "zoh" else ts**2 / 8 * d2 / a) + 1e-8 * terms
    assert np.all(res <= bound), (res, bound)
    # against the terms themselves, with the pole spinning at up to 10 rad/s (0.2 rad a
    # sample): about 10 % (zoh), a few tenths of a % (foh)
    assert np.all(res < (0.15 if hold == "zoh" else 5e-3) * terms), res / terms


def test_filter_discretisation_orders(residuals):
    # the pole's row: halving ts divides the error by 2 (zoh) and by 4 (foh)
    for hold, order in (("zoh", 1.0), ("foh", 2.0)):
        observed = np.log2(residuals[hold, 2][0] / residuals[hold, 1][0])
        np.testing.assert_allclose(observed[1], order, atol=0.35, err_msg=hold)
    # the cart's row: its momentum rate is the force alone, so sigma = u + a p is linear
    # over a period (p' = u held) and the first-order hold is exact, to the RK4 floor
    np.testing.assert_allclose(np.log2(residuals["zoh", 2][0][0] / residuals["zoh", 1][0][0]),
                               1.0, atol=0.35)
    res, terms = residuals["foh", 2]
    assert res[0] < 1e-8 * terms[0] and res[1] > 1e3 * res[0]


# ---------------------------------------------------------------------------- (b) estimation


def convergence_time(time, estimates, truth, tolerance=0.01):
    """The first time from which every relative error stays below ``tolerance``."""
    err = np.abs(estimates / truth - 1.0).max(axis=1)
    late = np.nonzero(err >= tolerance)[0]
    return float(time[0] if late.size == 0 else time[min(late[-1] + 1, len(time) - 1)])


def test_the_estimator_finds_masses_and_length_without_accelerations(cart_pole, trajectory):
    inputs, xs, _ = trajectory
    u_prev = np.concatenate([inputs[:1], inputs])[: len(xs)]
    t = np.arange(len(xs)) * TS
    errors = {}
    for hold, tolerance, settle in (("zoh", 0.04, 0.05), ("foh", 2e-3, 0.01)):
        est = ImplicitEstimator(cart_pole, DiscreteRLS(3, p0=1e4), TS, hold=hold)

        def body(s, xu, est=est):  # the estimator sees x_k and u_{k-1} only
            s = est.update(s, xu[0], xu[1])
            return s, est.estimate(s)

        _, estimates = jax.jit(lambda s, x, u, body=body: jax.lax.scan(body, s, (x, u)))(
            est.init(start_of(WRONG)), jnp.asarray(xs), jnp.asarray(u_prev))
        estimates = np.asarray(estimates)
        np.testing.assert_allclose(estimates[0], start_of(WRONG))  # the first sample primes
        np.testing.assert_array_equal(estimates[:, 3], 9.81)  # the known parameter is kept
        np.testing.assert_allclose(estimates[-1, :3], TRUTH[:3], rtol=tolerance, err_msg=hold)
        np.testing.assert_allclose(physical(estimates[-1]), TRUE, rtol=tolerance, err_msg=hold)
        # from 40-67 % off to within `settle` in under 3 s of a 12 s run
        assert convergence_time(t, estimates[:, :3], TRUTH[:3], settle) < 3.0, hold
        errors[hold] = np.abs(estimates[-1, :3] / TRUTH[:3] - 1).max()
    assert errors["foh"] < errors["zoh"] / 10  # the bias of the O(ts) filter error


# ---------------------------------------------------------------------------- (c) closed loop


def test_adaptive_sac_swings_up_from_wrong_masses_and_length(cart_pole):
    plant = cart_pole.system
    theta0 = start_of(WRONG)
    cost = QuadraticTrackingCost(np.diag([50.0, 200.0, 25.0, 1.0]), np.zeros((4, 4)),
                                 np.zeros(4), angle_states=(1,))
    sac = asap.SAC(plant.with_params(theta0), cost, 1.2, TS, order=1, R=0.1)
    adaptive = asap.AdaptiveSAC(sac, ImplicitEstimator(cart_pole, DiscreteRLS(3, p0=1e3), TS))
    hanging = [0.0, np.pi, 0.0, 0.0]
    run = asap.simulate(plant, adaptive, hanging, 5.0, engine="scan", theta=theta0)
    theta = run.info["theta"]
    np.testing.assert_allclose(theta[0], theta0)
    np.testing.assert_allclose(theta[-1], plant.params, rtol=1e-3)
    np.testing.assert_allclose(physical(theta[-1]), TRUE, rtol=2e-3)
    assert convergence_time(run.time[:-1], theta[:, :3], plant.params[:3]) < 1.0
    angle = np.abs(np.asarray(wrap_angle(run.state[:, 1])))
    assert np.all(angle[run.time >= 2.5] < 0.1), angle[run.time >= 2.5].max()  # upright
    assert np.abs(run.state[:, 0]).max() < 3.0 and not run.diverged
    # the same SAC with the wrong model throughout is up later and pays more
    fixed = asap.simulate(plant, sac, hanging, 5.0, engine="scan", theta=theta0)
    assert fixed.total_cost > 1.5 * run.total_cost


# ---------------------------------------------------------------------------- (d) errors


def physical_mass_matrix(x, theta):
    cart_mass, pole_mass, length = theta
    c = jnp.cos(x[1])
    return jnp.array([[cart_mass + pole_mass, pole_mass * length * c],
                      [pole_mass * length * c, pole_mass * length**2]])


def physical_forces(x, u, theta):
    _, pole_mass, length = theta
    s = jnp.sin(x[1])
    return jnp.array([x[2], x[3], u[0] + pole_mass * length * s * x[3] ** 2,
                      pole_mass * length * 9.81 * s])


def test_a_model_in_physical_parameters_is_refused_naming_row_and_parameter():
    with pytest.raises(NotLinearInParametersError) as info:
        ImplicitParameterisation(physical_mass_matrix, physical_forces, 4, 1,
                                 {"cart_mass": 1.0, "pole_mass": 0.3, "length": 0.6},
                                 state_names=STATES)
    message = str(info.value)
    assert "mass matrix entry of row 'cart_v' multiplying the rate of 'rate'" in message
    assert "'pole_mass' and 'length'" in message and "lumped parameters" in message
    # linear in the masses with the length known: accepted
    known_length = ImplicitParameterisation(
        physical_mass_matrix, physical_forces, 4, 1,
        {"cart_mass": 1.0, "pole_mass": 0.3, "length": 0.6}, unknown=("cart_mass", "pole_mass"),
        state_names=STATES)
    assert known_length.unknown_names == ("cart_mass", "pole_mass")


def test_a_mass_matrix_reading_a_rate_is_refused():
    def reads_rate(x, theta):
        return mass_matrix(x, theta) * (1.0 + 0.1 * x[3] ** 2)

    with pytest.raises(ValueError, match="row of 'cart_v' depends on the state 'rate'.*accel"):
        ImplicitParameterisation(reads_rate, forces, 4, 1, start_of(TRUE), unknown=(0, 1, 2),
                                 state_names=STATES)


def test_a_mass_matrix_reading_a_state_with_an_unknown_rate_is_refused():
    def geared(x, u, theta):  # phidot = gear omega, the gear unknown
        return forces(x, u, theta[:4]).at[1].multiply(theta[4])

    with pytest.raises(ValueError, match="depends on the state 'angle'.*here \\('cart_x',\\)"):
        ImplicitParameterisation(lambda x, t: mass_matrix(x, t[:4]), geared, 4, 1,
                                 np.append(start_of(TRUE), 1.0),
                                 unknown=(0, 1, 2, 4), state_names=STATES)


@pytest.mark.parametrize("bad_mass, bad_forces, match", [
    (lambda x, t: jnp.zeros((2, 3)), forces, r"mass_matrix must return a \(4, 4\) matrix"),
    (lambda x, t: jnp.eye(5), forces, r"got shape \(5, 5\)"),
    (lambda x, t: jnp.ones(4), forces, r"got shape \(4,\)"),
    (mass_matrix, lambda x, u, t: forces(x, u, t)[1:], r"forces must return shape \(4,\)"),
    (lambda x, t: x[:2], forces, "mass_matrix must return"),
])
def test_wrong_shapes_are_refused(bad_mass, bad_forces, match):
    with pytest.raises(ValueError, match=match):
        ImplicitParameterisation(bad_mass, bad_forces, 4, 1, start_of(TRUE), unknown=(0, 1, 2))


def test_other_construction_faults():
    params = start_of(TRUE)
    with pytest.raises(ValueError, match="singular"):  # no pole inertia: M has rank one
        ImplicitParameterisation(mass_matrix, forces, 4, 1, [1.3, 0.0, 0.0, 9.81],
                                 unknown=(0, 1, 2))
    with pytest.raises(ValueError, match="'rate' is homogeneous.*joint=True"):
        model(joint=False)
    with pytest.raises(ValueError, match="up to a scale"):
        model(unknown=LUMPS[1:], rows=("rate",))
    with pytest.raises(ValueError, match="unknown must be distinct names"):
        ImplicitParameterisation(mass_matrix, forces, 4, 1, params, unknown=("mass",))
    with pytest.raises(TypeError, match="callable"):
        ImplicitParameterisation(np.eye(2), forces, 4, 1, params)
    with pytest.raises(TypeError, match="failed on x of shape"):
        ImplicitParameterisation(mass_matrix, forces, 4, 1, params[:2])


def test_the_explicit_estimator_refuses_an_implicit_model(cart_pole):
    with pytest.raises(TypeError, match="ImplicitParameterisation"):
        ImplicitEstimator(LinearParameterisation(cart_pendulum()), DiscreteRLS(3), TS)
    plain = OnlineEstimator(cart_pole, DiscreteRLS(3), TS)
    with pytest.raises(TypeError, match="ImplicitEstimator filters"):
        plain.update(plain.init(), jnp.zeros(4), jnp.zeros(1))
