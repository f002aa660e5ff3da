"""The robotic fish (30)-(35): lumped form, smoothness at rest, the virtual input maps."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap  # noqa: F401  (enables float64)
from asap.system import System

# the module, not the factory function that asap.models re-exports under its name
rf = importlib.import_module("asap.models.robotic_fish")

PHYSICAL = {
    "m1": 0.8, "m2": 1.7, "J3": 0.004, "c1": 0.45, "c2": 12.0, "c4": 0.03,
    "Kf": 0.9, "Km": 1.2, "m": 0.25, "L": 0.07, "c": 0.05,
}  # fmt: skip


def physical_form(x, alpha_a, alpha_0, p, omega_a):
    """(30)-(35) written directly in the physical parameters, J3 dividing all of (35)."""
    _, _, psi, v1, v2, om = x
    speed = np.hypot(v1, v2)
    beta = np.arctan(v2 / v1)
    m1, m2, j3 = p["m1"], p["m2"], p["J3"]
    wa2 = omega_a**2
    thrust = p["Kf"] * p["m"] * p["L"] ** 2
    return np.array(
        [
            v1 * np.cos(psi) - v2 * np.sin(psi),
            v1 * np.sin(psi) + v2 * np.cos(psi),
            om,
            (
                m2 * v2 * om
                - p["c1"] * v1 * speed
                + p["c2"] * v2 * speed * beta
                + thrust / 12 * wa2 * alpha_a**2 * (3 - 1.5 * alpha_0**2 - 0.375 * alpha_a**2)
            )
            / m1,
            (
                -m1 * v1 * om
                - p["c1"] * v2 * speed
                - p["c2"] * v1 * speed * beta
                + thrust / 4 * wa2 * alpha_a**2 * alpha_0
            )
            / m2,
            (
                (m1 - m2) * v1 * v2
                - p["c4"] * om**2 * np.sign(om)
                - p["Km"] * p["m"] * p["L"] ** 2 * p["c"] / 4 * wa2 * alpha_a**2 * alpha_0
            )
            / j3,
        ]
    )


def theta_of(mapping):
    return jnp.asarray([mapping[k] for k in rf.LUMPED_NAMES])


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(3)
    n = 25
    x = np.column_stack(
        [
            rng.normal(0, 1, n), rng.normal(0, 1, n), rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0.02, 0.3, n), rng.normal(0, 0.05, n), rng.normal(0, 0.6, n),
        ]
    )  # fmt: skip
    aa = rng.uniform(0, rf.MAX_AMPLITUDE, n)
    a0 = rng.uniform(-rf.MAX_BIAS, rf.MAX_BIAS, n)
    return x, aa, a0


@pytest.mark.parametrize("omega_a", [rf.OMEGA_A_STUDY, rf.OMEGA_A_DATA])
def test_lumped_form_equals_physical_form(samples, omega_a):
    theta = theta_of(rf.lumped_from_physical(PHYSICAL))
    for x, aa, a0 in zip(*samples, strict=True):
        w = rf.virtual_inputs(aa, a0)
        got = np.asarray(rf.fish_dynamics(jnp.asarray(x), w, theta, omega_a))
        np.testing.assert_allclose(
            got, physical_form(x, aa, a0, PHYSICAL, omega_a), rtol=1e-12, atol=1e-12
        )


def test_model_is_linear_in_the_lumps(samples):
    """f = Phi(x, w) theta exactly in the velocity rows: (36)-(38) need no offset."""
    theta = theta_of(rf.FISH_LUMPED_PARAMS)
    x, aa, a0 = (jnp.asarray(a) for a in samples)
    w = rf.virtual_inputs(aa, a0)

    def f(th, xi, wi):
        return rf.fish_dynamics(xi, wi, th, 2.0)[3:]

    hess = jax.jit(jax.vmap(jax.hessian(f), in_axes=(None, 0, 0)))(theta, x, w)
    assert float(jnp.max(jnp.abs(hess))) == 0.0
    phi = jax.jit(jax.vmap(jax.jacfwd(f), in_axes=(None, 0, 0)))(theta, x, w)
    np.testing.assert_allclose(
        jnp.einsum("kij,j->ki", phi, theta),
        jax.vmap(f, in_axes=(None, 0, 0))(theta, x, w),
        rtol=1e-13,
        atol=1e-15,
    )


def test_reduced_parameters_are_one_physical_set():
    """lumped_from_reduced(q) is lumped_from_physical of one physical set."""
    p = dict(PHYSICAL)
    m1, j3 = p["m1"], p["J3"]
    q = jnp.asarray([
        p["m2"] / m1, p["c1"] / m1, p["c2"] / m1, p["Kf"] * p["m"] * p["L"] ** 2 / m1,
        m1 / j3, p["c4"] / j3, p["Km"] * p["m"] * p["L"] ** 2 * p["c"] / j3,
    ])  # fmt: skip
    lumps = np.asarray(rf.lumped_from_reduced(q))
    np.testing.assert_allclose(lumps, theta_of(rf.lumped_from_physical(p)), rtol=1e-13)
    np.testing.assert_allclose(rf.reduced_from_lumped(lumps), q, rtol=1e-12)
    # the committed defaults are such a set, with J3 > 0
    q_def = jnp.asarray([rf.FISH_REDUCED_PARAMS[k] for k in rf.REDUCED_NAMES])
    np.testing.assert_allclose(
        rf.lumped_from_reduced(q_def), theta_of(rf.FISH_LUMPED_PARAMS), rtol=1e-12
    )
    assert rf.FISH_REDUCED_PARAMS["m1/J3"] > 0


def test_missing_physical_parameter_is_named():
    p = dict(PHYSICAL)
    del p["J3"]
    with pytest.raises(KeyError, match="J3"):
        rf.lumped_from_physical(p)


def test_atan2_is_the_papers_arctan_when_swimming_forward(samples):
    """With v1 > 0 the sideslip terms of (33)-(34) are the printed arctan(v2 / v1) ones."""
    only_sideslip = jnp.zeros(11).at[2].set(3.0).at[6].set(5.0)
    for x, _, _ in zip(*samples, strict=True):
        v1, v2 = x[3], x[4]
        term = np.hypot(v1, v2) * np.arctan(v2 / v1)
        got = rf.fish_velocity_field(jnp.asarray(x[3:]), jnp.zeros(2), only_sideslip, 1.0)
        np.testing.assert_allclose(got[:2], [3.0 * v2 * term, -5.0 * v1 * term], rtol=1e-12)


SINGULAR_STATES = {
    "rest": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "v1 = 0, sway only": [0.0, 0.0, 0.3, 0.0, 0.05, 0.4],
    "v1 = 0, backwards sway": [0.0, 0.0, 0.3, 0.0, -0.05, -0.4],
    "omega = 0": [0.0, 0.0, 0.3, 0.1, 0.02, 0.0],
    "rest, turning": [0.0, 0.0, 0.0, 0.0, 0.0, 0.7],
}


def _field(x):
    theta = theta_of(rf.FISH_LUMPED_PARAMS)
    return rf.fish_dynamics(x, jnp.asarray([0.3, 0.05]), theta, rf.OMEGA_A_STUDY)


_DERIVATIVES = jax.jit(
    lambda x: (_field(x), jax.jacfwd(_field)(x), jax.jacrev(_field)(x), jax.hessian(_field)(x))
)


@pytest.mark.parametrize("name", list(SINGULAR_STATES))
def test_value_and_two_derivatives_are_finite(name):
    for value in _DERIVATIVES(jnp.asarray(SINGULAR_STATES[name])):
        assert bool(jnp.all(jnp.isfinite(value)))


@pytest.mark.parametrize("name", ["v1 = 0, sway only", "omega = 0", "rest"])
def test_jacobian_matches_central_differences(name):
    """The vector field is C1 there: AD agrees with finite differences."""
    x = np.asarray(SINGULAR_STATES[name])
    f = jax.jit(jax.vmap(_field))
    jac = np.asarray(_DERIVATIVES(jnp.asarray(x))[1])
    h = 1e-8  # the one-sided kinks are O(h) for the central difference
    fd = (
        (
            np.asarray(f(jnp.asarray(x + h * np.eye(6))))
            - np.asarray(f(jnp.asarray(x - h * np.eye(6))))
        )
        / (2 * h)
    ).T
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6)


def test_yaw_damping_is_c1_at_zero_rate():
    theta = theta_of(rf.FISH_LUMPED_PARAMS)

    def omega_dot(om):
        return rf.fish_velocity_field(jnp.asarray([0.0, 0.0, om]), jnp.zeros(2), theta, 1.0)[2]

    d = jax.grad(omega_dot)
    assert float(d(0.0)) == 0.0
    assert abs(float(d(1e-6))) < 1e-4 and abs(float(d(-1e-6))) < 1e-4
    # omega |omega| is omega^2 sgn(omega)
    assert float(omega_dot(-0.5)) == pytest.approx(theta[9] * 0.25)


def test_sideslip_terms_vanish_smoothly_at_rest():
    theta = theta_of(rf.FISH_LUMPED_PARAMS)

    def f(v):
        return rf.fish_velocity_field(v, jnp.zeros(2), theta, 1.0)

    for direction in ([1.0, 0.0], [0.0, 1.0], [-1.0, 0.3], [0.6, -0.8]):
        d = np.asarray(direction + [0.0])
        for r in (1e-3, 1e-5):
            assert np.max(np.abs(np.asarray(f(jnp.asarray(r * d))))) < 100 * r**2
    np.testing.assert_array_equal(np.asarray(jax.jacfwd(f)(jnp.zeros(3))), 0.0)


# ---------------------------------------------------------------------------- inputs
def test_physical_inputs_invert_virtual_inputs_within_limits():
    aa, a0 = np.meshgrid(
        np.linspace(0, rf.MAX_AMPLITUDE, 13), np.linspace(-rf.MAX_BIAS, rf.MAX_BIAS, 17)
    )
    w = rf.virtual_inputs(aa, a0)
    back_a, back_0 = (np.asarray(v) for v in rf.physical_inputs(w))
    np.testing.assert_allclose(back_a, aa, atol=1e-9)
    moving = aa > 0  # with no amplitude the bias is undefined (and set to 0)
    np.testing.assert_allclose(back_0[moving], a0[moving], atol=1e-9)
    np.testing.assert_array_equal(back_0[~moving], 0.0)
    np.testing.assert_allclose(rf.project_virtual_inputs(w), w, atol=1e-15)


def test_physical_inputs_of_zero_are_zero():
    a, b = rf.physical_inputs(jnp.zeros(2))
    assert float(a) == 0.0 and float(b) == 0.0


def _reachable_w1_interval(w2, n=20001):
    """Brute force: the w1 values reached at fixed w2 over a fine amplitude grid."""
    a_max = rf.MAX_AMPLITUDE**2
    a = np.linspace(abs(w2) / rf.MAX_BIAS, a_max, n)
    a = a[a > 0]
    b = w2 / a
    w1 = a * (3 - 1.5 * b**2 - 0.375 * a)
    return w1.min(), w1.max()


def test_projection_is_the_closest_reachable_point_at_fixed_w2():
    rng = np.random.default_rng(0)
    lo, hi = rf.virtual_input_bounds()
    w = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), size=(60, 2))
    proj = np.asarray(rf.project_virtual_inputs(w))
    for wi, pi in zip(w, proj, strict=True):
        w2 = np.clip(wi[1], lo[1], hi[1])
        assert pi[1] == pytest.approx(w2, abs=1e-15)
        if abs(w2) < 1e-12:
            continue
        w1_lo, w1_hi = _reachable_w1_interval(w2)
        assert pi[0] == pytest.approx(np.clip(wi[0], w1_lo, w1_hi), abs=2e-6)
    # the physical inputs of any w realise its projection, within the limits
    aa, a0 = (np.asarray(v) for v in rf.physical_inputs(w))
    assert np.all((aa >= 0) & (aa <= rf.MAX_AMPLITUDE + 1e-15))
    assert np.all(np.abs(a0) <= rf.MAX_BIAS + 1e-15)
    np.testing.assert_allclose(rf.virtual_inputs(aa, a0), proj, atol=1e-12)


def _max_turn_at_thrust(w1: float, grid: int = 200001) -> float:
    """Largest ``|w2|`` reachable at thrust ``w1``, by brute force over the amplitude:
    at ``a = alpha_a^2`` the bias that gives ``w1`` is ``sqrt((3 - 3/8 a - w1/a) / 1.5)``
    (capped at the bias limit, infeasible where the root is imaginary)."""
    a = np.linspace(1e-12, rf.MAX_AMPLITUDE**2, grid)
    b2 = (3.0 - 0.375 * a - w1 / a) / 1.5
    ok = b2 >= 0.0
    if not np.any(ok):
        return 0.0
    bias = np.minimum(np.sqrt(b2[ok]), rf.MAX_BIAS)
    # with the bias capped, w1 is only met if the cap is not binding or a is the root
    exact = np.abs(a[ok] * (3.0 - 1.5 * bias**2 - 0.375 * a[ok]) - w1) < 1e-5
    return float(np.max(a[ok][exact] * bias[exact])) if np.any(exact) else 0.0


def test_projection_with_thrust_priority_keeps_w1_and_turns_as_much_as_it_allows():
    rng = np.random.default_rng(3)
    lo, hi = rf.virtual_input_bounds()
    w = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), size=(40, 2))
    proj = np.asarray(rf.project_virtual_inputs(w, priority="w1"))
    for wi, pi in zip(w, proj, strict=True):
        assert pi[0] == pytest.approx(np.clip(wi[0], lo[0], hi[0]), abs=1e-15)
        limit = _max_turn_at_thrust(pi[0])
        assert abs(pi[1]) <= limit + 2e-5
        # w2 is kept where reachable, else moved onto the edge
        if abs(wi[1]) <= limit - 2e-5:
            assert pi[1] == wi[1]
        else:
            assert abs(pi[1]) == pytest.approx(limit, abs=2e-5)
            # (at no thrust and at full thrust no turn is reachable at all)
            assert limit < 1e-4 or np.sign(pi[1]) == np.sign(wi[1])
    # reachable: the physical inputs realise it within the limits, and it is a fixed point
    aa, a0 = (np.asarray(v) for v in rf.physical_inputs(w, priority="w1"))
    assert np.all((aa >= 0) & (aa <= rf.MAX_AMPLITUDE + 1e-15))
    assert np.all(np.abs(a0) <= rf.MAX_BIAS + 1e-15)
    np.testing.assert_allclose(rf.virtual_inputs(aa, a0), proj, atol=1e-12)
    np.testing.assert_array_equal(rf.project_virtual_inputs(proj, priority="w1"), proj)
    np.testing.assert_allclose(rf.project_virtual_inputs(proj), proj, atol=1e-15)
    # a turn asked for without thrust is dropped (the default keeps it and adds thrust)
    np.testing.assert_array_equal(
        rf.project_virtual_inputs(jnp.array([0.0, -0.1]), priority="w1"), [0.0, 0.0]
    )
    assert float(rf.project_virtual_inputs(jnp.array([0.0, -0.1]))[0]) > 0.2
    with pytest.raises(ValueError, match="priority"):
        rf.project_virtual_inputs(w, priority="w3")


def test_bounds_are_the_tightest_box_of_the_reachable_set():
    aa, a0 = np.meshgrid(
        np.linspace(0, rf.MAX_AMPLITUDE, 61), np.linspace(-rf.MAX_BIAS, rf.MAX_BIAS, 61)
    )
    w = np.asarray(rf.virtual_inputs(aa, a0)).reshape(-1, 2)
    lo, hi = rf.virtual_input_bounds()
    assert np.all(w >= lo - 1e-15) and np.all(w <= hi + 1e-15)
    np.testing.assert_allclose(w.min(axis=0), lo, atol=1e-15)
    np.testing.assert_allclose(w.max(axis=0), hi, atol=1e-15)
    with pytest.raises(ValueError, match="max_bias"):
        rf.virtual_input_bounds(max_bias=-1.0)


def test_physical_inputs_jit_and_vmap():
    w = jnp.asarray([[0.4, 0.1], [0.8, -0.2], [0.0, 0.0]])
    a1, b1 = jax.jit(rf.physical_inputs)(w)
    a2, b2 = jax.vmap(rf.physical_inputs)(w)
    np.testing.assert_allclose(a1, a2)
    np.testing.assert_allclose(b1, b2)


# ---------------------------------------------------------------------------- factory
def test_factory_builds_a_control_affine_system():
    sys_ = rf.robotic_fish()
    assert isinstance(sys_, System)
    assert sys_.state_names == rf.STATE_NAMES
    assert sys_.input_names == ("w1", "w2")
    assert sys_.param_names == rf.LUMPED_NAMES
    np.testing.assert_array_equal(sys_.params, theta_of(rf.FISH_LUMPED_PARAMS))
    lo, hi = rf.virtual_input_bounds()
    np.testing.assert_array_equal(sys_.lower, lo)
    np.testing.assert_array_equal(sys_.upper, hi)


def test_input_gain_scales_with_omega_a_squared():
    x = jnp.asarray([0.0, 0.0, 0.1, 0.1, 0.01, 0.2])
    h_study = rf.robotic_fish().input_matrix(x, rf.robotic_fish().params)
    data = rf.robotic_fish(omega_a=rf.OMEGA_A_DATA)
    h_data = data.input_matrix(x, data.params)
    ratio = (rf.OMEGA_A_STUDY / rf.OMEGA_A_DATA) ** 2
    np.testing.assert_allclose(h_study, ratio * h_data, rtol=1e-14)


def test_factory_rejects_bad_params():
    with pytest.raises(KeyError, match="theta33"):
        rf.robotic_fish({k: 1.0 for k in rf.LUMPED_NAMES[:-1]})
    with pytest.raises(ValueError, match="length 11"):
        rf.robotic_fish([1.0, 2.0])
    with pytest.raises(ValueError, match="omega_a"):
        rf.robotic_fish(omega_a=0.0)
    sys_ = rf.robotic_fish(list(range(1, 12)))
    np.testing.assert_array_equal(sys_.params, np.arange(1, 12))
