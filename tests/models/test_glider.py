"""The gliding robotic fish, eqs. (18)-(29), with the corrections of glider-parameters.md."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import asap  # noqa: F401 - enables float64
from asap.integrators import integrate
from asap.models.glider import (
    INPUT_NAMES,
    LUMPED_FORMULAS,
    LUMPED_NAMES,
    REGRESSOR_FORMULAS,
    SPEED_EPSILON,
    STATE_NAMES,
    GliderParameters,
    glider,
    glider_dynamics,
    glider_physical,
    glider_physical_dynamics,
    glider_regressor,
    lumped_parameters,
)

DEFAULT = GliderParameters()
THETA = jnp.asarray(lumped_parameters())


def exact_reference(x, u, p: GliderParameters, printed_signs: bool = False):
    """The corrected (18)-(26) of glider-parameters.md, written out with sqrt and atan2.

    Independent of the module: no smoothing, L and D as printed in (24)-(25) and
    resolved with sin(alpha), cos(alpha). Undefined at rest. ``printed_signs`` gives
    the paper's (21)-(22) as printed instead.
    """
    _, _, th, v1, v3, w2 = x
    rp1, m0 = u
    speed = jnp.sqrt(v1**2 + v3**2)
    alpha = jnp.arctan2(v3, v1)
    q = 0.5 * p.rho * speed**2 * p.S
    lift = q * (p.CL0 + p.CLa * alpha)
    drag = q * (p.CD0 + p.CDa * alpha**2)
    moment = q * (p.CM0 + p.CMa * alpha + p.Kq2 * w2)
    m1b, m3b = p.m1 + p.mbar, p.m3 + p.mbar
    sa, ca = jnp.sin(alpha), jnp.cos(alpha)
    if printed_signs:
        v1dot = (m3b * v3 * w2 - m0 * p.g * jnp.sin(th) + lift * sa - drag * ca) / m1b
        v3dot = (m1b * v1 * w2 - m0 * p.g * jnp.cos(th) - lift * sa - drag * ca) / m3b
    else:
        v1dot = (-m3b * v3 * w2 - m0 * p.g * jnp.sin(th) + lift * sa - drag * ca) / m1b
        v3dot = (m1b * v1 * w2 + m0 * p.g * jnp.cos(th) - lift * ca - drag * sa) / m3b
    w2dot = (
        moment
        + (p.m3 - p.m1) * v1 * v3
        - p.mw * p.g * p.rw3 * jnp.sin(th)
        - p.mbar * p.g * rp1 * jnp.cos(th)
    ) / p.J2
    return jnp.stack(
        [
            v1 * jnp.cos(th) + v3 * jnp.sin(th),
            -v1 * jnp.sin(th) + v3 * jnp.cos(th),
            w2,
            v1dot,
            v3dot,
            w2dot,
        ]
    )


def random_states(rng, count, speed_range=(1e-3, 1.0), max_alpha=np.pi - 1e-3):
    """States in every direction of motion (backward included), speeds log-uniform."""
    speed = np.exp(rng.uniform(*np.log(speed_range), count))
    alpha = rng.uniform(-max_alpha, max_alpha, count)
    return np.column_stack(
        [
            rng.uniform(-5, 5, count),
            rng.uniform(-5, 5, count),
            rng.uniform(-np.pi, np.pi, count),
            speed * np.cos(alpha),
            speed * np.sin(alpha),
            rng.uniform(-1, 1, count),
        ]
    )


def random_inputs(rng, count):
    return np.column_stack([rng.uniform(-0.05, 0.05, count), rng.uniform(-0.1, 0.1, count)])


def random_parameters(rng) -> GliderParameters:
    """Every physical parameter scaled by a factor in [0.5, 1.5] (signs kept)."""
    values = {
        name: value * rng.uniform(0.5, 1.5) for name, value in dataclasses.asdict(DEFAULT).items()
    }
    return GliderParameters(**values)


def kinetic_energy(y, p: GliderParameters):
    return (
        0.5 * (p.m1 + p.mbar) * y[..., 3] ** 2
        + 0.5 * (p.m3 + p.mbar) * y[..., 4] ** 2
        + 0.5 * p.J2 * y[..., 5] ** 2
    )


def potential_energy(y, u, p: GliderParameters):
    """Potential of the conservative forces of (21)-(23) at constant inputs.

    Net weight m0 g acts along +z (down): -m0 g z. The hull's point mass at rw3 gives
    the moment -mw g rw3 sin(theta): -mw g rw3 cos(theta). The movable mass gives
    -mbar g rp1 cos(theta): +mbar g rp1 sin(theta).
    """
    th = y[..., 2]
    return (
        -u[1] * p.g * y[..., 1]
        - p.mw * p.g * p.rw3 * jnp.cos(th)
        + p.mbar * p.g * u[0] * jnp.sin(th)
    )


def simulate(dynamics, y0, u, dt, steps):
    return integrate(lambda y, t: dynamics(y, u), jnp.asarray(y0), 0.0, dt, steps)


# ------------------------------------------------------------------ parameters
def test_default_lumped_parameters():
    theta = lumped_parameters()
    assert theta.shape == (18,) and len(LUMPED_NAMES) == 18
    assert tuple(LUMPED_FORMULAS) == LUMPED_NAMES == tuple(REGRESSOR_FORMULAS)
    assert np.all(theta > 0), "each lumped parameter is a positive physical ratio"
    named = dict(zip(LUMPED_NAMES, theta, strict=True))
    # By hand from the grace_dynam values: m1 + mbar = 4.68, m3 + mbar = 6.12,
    # rho S / 2 = 6 kg/m, J2 = 0.05.
    expected = {
        "theta11": 6.12 / 4.68,
        "theta12": 9.8 / 4.68,
        "theta13": 6 * 0.075 / 4.68,
        "theta16": 6 * 17.59 / 4.68,
        "theta21": 4.68 / 6.12,
        "theta24": 6 * 19.58 / 6.12,
        "theta31": 1.44 / 0.05,
        "theta32": 3.7 * 9.8 * 0.0015 / 0.05,
        "theta33": 0.8 * 9.8 / 0.05,
        "theta35": 6 * 0.57 / 0.05,
        "theta36": 6 * 0.5 / 0.05,
    }
    for name, value in expected.items():
        assert named[name] == pytest.approx(value, rel=1e-14), name
    assert np.array_equal(lumped_parameters(DEFAULT), theta)


def test_parameters_validate():
    with pytest.raises(ValueError, match="m1"):
        GliderParameters(m1=-1.0)
    with pytest.raises(ValueError, match="rho"):
        GliderParameters(rho=float("nan"))
    with pytest.raises(TypeError):
        lumped_parameters(np.ones(16))
    with pytest.raises(ValueError, match="length 18"):
        glider(np.ones(17))
    with pytest.raises(ValueError, match="keys"):
        glider({"theta11": 1.0})
    assert GliderParameters(rho=0.0).rho == 0.0  # hydrodynamics off is allowed


# ------------------------------------------------------------------ the two forms
def test_lumped_equals_physical_on_random_states_inputs_and_parameters():
    rng = np.random.default_rng(0)
    lumped = jax.jit(jax.vmap(glider_dynamics, in_axes=(0, 0, None)))
    physical = jax.jit(jax.vmap(glider_physical_dynamics, in_axes=(0, 0, None)))
    for _ in range(4):
        p = random_parameters(rng)
        xs = random_states(rng, 200, speed_range=(1e-9, 2.0))
        us = random_inputs(rng, 200)
        a = lumped(xs, us, jnp.asarray(lumped_parameters(p)))
        b = physical(xs, us, jnp.asarray(p.as_array()))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(b))))


def test_smoothing_is_negligible_away_from_rest():
    # Claim of the module: the smoothing changes the hydrodynamic terms by a relative
    # O((eps / (V cos(alpha / 2)))^2), below 1e-10 for V >= 1 mm/s, |alpha| <= 90 deg.
    # Measured against the unsmoothed corrected equations in every direction of motion.
    rng = np.random.default_rng(1)
    xs = random_states(rng, 2000)
    us = random_inputs(rng, 2000)
    smooth = jax.vmap(glider_physical_dynamics, in_axes=(0, 0, None))(xs, us, DEFAULT)
    exact = jax.vmap(exact_reference, in_axes=(0, 0, None))(xs, us, DEFAULT)
    # Scale of the hydrodynamic terms: (rho S / 2) V^2 (1 + alpha^2) / mass, per state.
    speed = np.hypot(xs[:, 3], xs[:, 4])
    alpha = np.arctan2(xs[:, 4], xs[:, 3])
    scale = 100.0 * speed**2 * (1.0 + alpha**2)
    error = np.max(np.abs(np.asarray(smooth - exact)), axis=1)
    forward = np.abs(alpha) <= np.pi / 2
    assert forward.sum() > 500
    assert np.all(error[forward] <= 1e-10 * scale[forward])
    # Towards exact backward motion the half-angle denominator 2 V cos^2(alpha / 2)
    # shrinks and the relative change grows as (eps / (V cos(alpha / 2)))^2.
    round_off = 1e-15 * (1.0 + np.max(np.abs(np.asarray(exact)), axis=1))
    relative = (SPEED_EPSILON / (speed * np.cos(alpha / 2))) ** 2
    assert np.all(error <= relative * scale + round_off)
    assert SPEED_EPSILON == 1e-8


def test_finite_value_jacobian_and_hessian_at_rest():
    x_rest = jnp.array(
        [[0.0, 0.0, th, 0.0, 0.0, w2] for th in (0.0, 0.4, -2.0) for w2 in (0.0, 0.3)]
    )
    u = jnp.array([0.01, -0.05])
    no_hydrodynamics = jnp.asarray(lumped_parameters(GliderParameters(rho=0.0)))
    # Derivatives in the state and the input (and the regressor, the Jacobian in theta).
    for f, params in (
        (glider_dynamics, THETA),
        (glider_physical_dynamics, jnp.asarray(DEFAULT.as_array())),
    ):
        value, jac, hess = jax.jit(
            jax.vmap(
                lambda x, f=f, p=params: (
                    f(x, u, p),
                    jax.jacfwd(f, argnums=(0, 1, 2))(x, u, p),
                    jax.hessian(f, argnums=(0, 1))(x, u, p),
                )
            )
        )(x_rest)
        for a in jax.tree_util.tree_leaves((value, jac, hess)):
            assert bool(jnp.all(jnp.isfinite(a)))
        # At rest the lift, drag and hydrodynamic moment vanish: only buoyancy, the
        # restoring moments and the inertial coupling remain.
        expected = jax.vmap(lambda x: glider_dynamics(x, u, no_hydrodynamics))(x_rest)
        np.testing.assert_allclose(value, expected, atol=1e-14)


def test_hessian_stays_bounded_near_rest():
    # The hydrodynamic terms are O(V^2), so their Hessian is O(1) right down to rest:
    # no 1/eps blows up in what the controller differentiates (eq. (9)).
    hess = jax.jit(jax.hessian(glider_dynamics))
    u = jnp.array([0.01, 0.05])
    for speed in (0.0, 1e-10, 1e-8, 1e-6, 1e-3, 0.3):
        for alpha in (0.0, 0.7, 2.0, -3.0):
            x = jnp.array([0.0, 0.0, 0.2, speed * np.cos(alpha), speed * np.sin(alpha), 0.1])
            assert float(jnp.max(jnp.abs(hess(x, u, THETA)))) < 2e3


# ------------------------------------------------------------------ linear parameterisation
def test_regressor_is_the_parameter_jacobian():
    rng = np.random.default_rng(2)
    xs = jnp.asarray(random_states(rng, 50, speed_range=(1e-9, 1.0)))
    us = jnp.asarray(random_inputs(rng, 50))
    jac = jax.vmap(jax.jacfwd(glider_dynamics, argnums=2), in_axes=(0, 0, None))(xs, us, THETA)
    phi = np.asarray(jax.vmap(glider_regressor)(xs, us))  # (k, 3, 6)
    jac = np.asarray(jac)  # (k, 6, 18)
    assert np.all(jac[:, :3] == 0.0), "the kinematics (18)-(20) carry no parameters"
    blocks = jac[:, 3:].reshape(-1, 3, 3, 6)  # (k, equation, parameter row, 6)
    for i in range(3):
        np.testing.assert_allclose(blocks[:, i, i], phi[:, i], rtol=1e-14, atol=0)
        assert np.all(np.delete(blocks[:, i], i, axis=1) == 0.0)
    # Linear in theta: f(theta) = f(0) + (df/dtheta) theta, exactly.
    f = jax.vmap(glider_dynamics, in_axes=(0, 0, None))
    np.testing.assert_allclose(
        f(xs, us, THETA),
        f(xs, us, jnp.zeros(18)) + jac @ np.asarray(THETA),
        rtol=1e-12,
        atol=1e-13,
    )


def test_v1_regressor_matches_printed_eq_27():
    # (27) is printed with V^2 sin(alpha) and V^2 cos(alpha) and matches the corrected
    # (21): check it entry by entry, away from rest, with atan2.
    rng = np.random.default_rng(3)
    xs = random_states(rng, 100, speed_range=(0.05, 1.0), max_alpha=1.0)
    us = random_inputs(rng, 100)
    for x, u in zip(xs, us, strict=True):
        _, _, th, v1, v3, w2 = x
        speed, alpha = np.hypot(v1, v3), np.arctan2(v3, v1)
        v_sq = speed**2
        printed = np.array(
            [
                -v3 * w2,
                -u[1] * np.sin(th),
                v_sq * np.sin(alpha),
                alpha * v_sq * np.sin(alpha),
                -v_sq * np.cos(alpha),
                -(alpha**2) * v_sq * np.cos(alpha),
            ]
        )
        np.testing.assert_allclose(
            glider_regressor(jnp.asarray(x), jnp.asarray(u))[0], printed, rtol=1e-12, atol=1e-14
        )


def test_systems():
    lumped = glider()
    assert lumped.n_states == 6 and lumped.n_inputs == 2 and lumped.n_params == 18
    assert lumped.param_names == LUMPED_NAMES
    assert lumped.state_names == STATE_NAMES and lumped.input_names == INPUT_NAMES
    np.testing.assert_array_equal(lumped.params, lumped_parameters())
    np.testing.assert_array_equal(lumped.lower, [-0.05, -0.1])
    np.testing.assert_array_equal(lumped.upper, [0.05, 0.1])
    mapping = dict(zip(LUMPED_NAMES, lumped_parameters(), strict=True))
    np.testing.assert_array_equal(glider(mapping).params, lumped.params)
    # Sample states: a moving glider, well away from rest.
    speed = np.hypot(lumped.sample_states[:, 3], lumped.sample_states[:, 4])
    assert np.all(speed >= 0.1)

    physical = glider_physical()
    assert physical.param_names == GliderParameters.names()
    x = jnp.asarray(lumped.sample_states[0])
    u = jnp.array([0.004, 0.05])
    np.testing.assert_allclose(
        lumped.f(x, u, jnp.asarray(lumped.params)),
        physical.f(x, u, jnp.asarray(physical.params)),
        rtol=1e-12,
    )
    # The input map h: rp1 drives only the pitch rate, m0 only the velocities.
    h = np.asarray(lumped.input_matrix(x, jnp.asarray(lumped.params)))
    assert np.all(h[:3] == 0.0) and h[3, 0] == 0.0 and h[4, 0] == 0.0 and h[5, 1] == 0.0
    # Another smoothing speed is honoured and changes nothing while gliding.
    other = glider(speed_epsilon=1e-6)
    np.testing.assert_allclose(
        other.f(x, u, jnp.asarray(other.params)),
        lumped.f(x, u, jnp.asarray(lumped.params)),
        rtol=1e-9,
    )


# ------------------------------------------------------------------ energy
X0 = jnp.array([0.0, 0.0, 0.3, 0.3, 0.1, 0.5])


def test_kinetic_energy_conserved_without_hydrodynamics_and_gravity():
    # Switched off: lift, drag and M2 (rho = 0), the hull's restoring moment (rw3 = 0),
    # buoyancy (m0 = 0) and the movable-mass moment (rp1 = 0). What is left is
    # Kirchhoff's inertial coupling, which conserves 1/2 (m1 + mbar) v1^2 +
    # 1/2 (m3 + mbar) v3^2 + 1/2 J2 w2^2 exactly.
    p = GliderParameters(rho=0.0, rw3=0.0)
    theta = jnp.asarray(lumped_parameters(p))
    ys = simulate(lambda y, u: glider_dynamics(y, u, theta), X0, jnp.zeros(2), 0.005, 4000)
    energy = kinetic_energy(ys, p)
    assert float(jnp.max(jnp.abs(energy - energy[0]))) < 1e-11  # J, over 20 s
    # ... while the motion is far from trivial: the energy moves between the states.
    assert float(jnp.ptp(0.5 * p.J2 * ys[:, 5] ** 2)) > 0.1 * float(energy[0])


def test_total_energy_conserved_with_buoyancy_and_restoring_moments():
    # Hydrodynamics off (rho = 0), constant inputs: the kinetic energy plus the
    # potential of buoyancy, hull mass and movable mass is conserved.
    p = GliderParameters(rho=0.0)
    u = jnp.array([0.01, 0.02])
    theta = jnp.asarray(lumped_parameters(p))
    ys = simulate(lambda y, u: glider_dynamics(y, u, theta), X0, u, 0.005, 2000)
    kinetic = kinetic_energy(ys, p)
    total = kinetic + potential_energy(ys, u, p)
    assert float(jnp.max(jnp.abs(total - total[0]))) < 1e-9 * float(jnp.max(kinetic))
    # The potential terms matter: without them the balance is off by far more.
    assert float(jnp.ptp(kinetic)) > 1e-2 * float(jnp.max(kinetic))


def test_printed_signs_do_not_conserve_energy_and_blow_up():
    # Documents the erratum: (21)-(22) as printed, same conditions as the kinetic
    # energy test above.
    p = GliderParameters(rho=0.0, rw3=0.0)
    ys = simulate(
        lambda y, u: exact_reference(y, u, p, printed_signs=True), X0, jnp.zeros(2), 0.005, 300
    )
    energy = kinetic_energy(ys, p)
    blown = ~np.isfinite(np.asarray(energy))
    assert blown.any() or float(jnp.max(energy)) > 10 * float(energy[0])
    # With the hydrodynamics on, from the steady glide of the first table row.
    p, u = DEFAULT, jnp.array([0.004, 0.05])
    y0 = steady_glide(u)
    ys = simulate(lambda y, u: exact_reference(y, u, p, printed_signs=True), y0, u, 0.01, 150)
    assert not np.all(np.abs(np.asarray(ys[:, 3:])) < 1.0), "printed signs stay bounded?"
    ys = simulate(lambda y, u: exact_reference(y, u, p), y0, u, 0.01, 150)
    np.testing.assert_allclose(ys[-1, 2:], y0[2:], atol=1e-6)


# ------------------------------------------------------------------ steady glides
# (rp1 [mm], m0 [kg], V [m/s], glide-path angle [deg], alpha [deg], theta [deg]):
# glider-parameters.md, these equations, the default parameters.
TABLE = [
    (4.0, 0.05, 0.19, -16.9, 5.9, -11.0),
    (6.5, 0.10, 0.26, -16.5, 6.4, -10.1),
    (10.0, 0.10, 0.44, -32.9, 1.9, -31.0),
    (-4.0, -0.05, 0.21, 18.8, -5.5, 13.3),
    (-10.0, -0.10, 0.49, 42.8, -1.7, 41.1),
]


def _pitch_velocity_field(y, u):
    """(20)-(23): the subsystem (theta, v1, v3, w2); x and z do not feed back."""
    return glider_dynamics(jnp.concatenate([jnp.zeros(2), y]), u, THETA)[2:]


_field = jax.jit(_pitch_velocity_field)
_jacobian = jax.jit(jax.jacfwd(_pitch_velocity_field))


def steady_glide(u) -> jnp.ndarray:
    """The steady glide for constant inputs u: f = 0 in (theta, v1, v3, w2).

    The guess knows only the direction of the glide (nose down for m0 > 0, up for
    m0 < 0), none of the table's numbers.
    """
    sign = float(np.sign(u[1]))
    guess = np.array([-0.3 * sign, 0.3, 0.015 * sign, 0.0])
    result = scipy.optimize.root(
        lambda y: np.asarray(_field(jnp.asarray(y), u)),
        guess,
        jac=lambda y: np.asarray(_jacobian(jnp.asarray(y), u)),
        tol=1e-13,
    )
    assert np.max(np.abs(result.fun)) < 1e-12
    return jnp.concatenate([jnp.zeros(2), jnp.asarray(result.x)])


@pytest.mark.parametrize("rp1_mm, m0, speed, gamma, alpha, pitch", TABLE)
def test_steady_glides_match_table_and_are_stable(rp1_mm, m0, speed, gamma, alpha, pitch):
    u = jnp.array([rp1_mm * 1e-3, m0])
    y = steady_glide(u)
    _, _, th, v1, v3, w2 = np.asarray(y)
    got_speed = np.hypot(v1, v3)
    got_alpha = np.degrees(np.arctan2(v3, v1))
    got_pitch = np.degrees(th)
    # The table is rounded to 0.01 m/s and 0.1 degree: allow half a unit and a little.
    assert got_speed == pytest.approx(speed, abs=0.006)
    assert got_alpha == pytest.approx(alpha, abs=0.06)
    assert got_pitch == pytest.approx(pitch, abs=0.06)
    assert got_pitch - got_alpha == pytest.approx(gamma, abs=0.06)  # path angle, up positive
    assert w2 == pytest.approx(0.0, abs=1e-12)
    # Down glides with m0 > 0 (zdot > 0, z positive down), up glides with m0 < 0.
    xdot = glider_dynamics(y, u, THETA)
    assert float(xdot[0]) > 0 and np.sign(float(xdot[1])) == np.sign(m0)
    eigenvalues = np.linalg.eigvals(np.asarray(_jacobian(y[2:], u)))
    assert np.all(eigenvalues.real < -0.05), eigenvalues


def test_steady_glides_attract_nearby_states():
    # Nonlinear check of the stability: from 20 % faster, 3 degrees more pitch and
    # alpha, and a pitch rate, each glide settles back.
    inputs = jnp.array([[r * 1e-3, m0] for r, m0, *_ in TABLE])
    targets = jnp.stack([steady_glide(u) for u in inputs])
    th, v1, v3 = targets[:, 2], targets[:, 3], targets[:, 4]
    speed, alpha = 1.2 * jnp.hypot(v1, v3), jnp.arctan2(v3, v1) + np.radians(3)
    starts = jnp.stack(
        [
            0 * th,
            0 * th,
            th + np.radians(3),
            speed * jnp.cos(alpha),
            speed * jnp.sin(alpha),
            0 * th + 0.05,
        ],
        axis=1,
    )
    # 150 s: the slowest mode (row 5) decays at about 0.09 1/s.
    final = jax.jit(
        jax.vmap(
            lambda y0, u: simulate(lambda y, u: glider_dynamics(y, u, THETA), y0, u, 0.05, 3000)[-1]
        )
    )(starts, inputs)
    np.testing.assert_allclose(final[:, 2:], targets[:, 2:], atol=1e-5)
