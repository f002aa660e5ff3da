"""Properties 1-4 of the paper notes: (6), (8), (10), (7) and (9) against the simulated cost."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.controller import SAC
from asap.insertion import (
    insertion_gradient,
    insertion_hessian,
    quadratic_model,
    second_order_action,
    symmetric_eigen,
    symmetric_solve,
)
from asap.models import cart_pendulum
from asap.prediction import rollout_cost
from needles import fit_local_model, needle_costs

HORIZON = 1.0
TS = 0.01


def cart_cost():
    return asap.QuadraticTrackingCost(
        np.diag([200.0, 0.0, 100.0, 50.0]),
        np.diag([20.0, 1.0, 10.0, 5.0]),
        np.zeros(4),
        angle_states=(0,),
    )


CASES = {
    "coupled": dict(x0=[0.4, -0.3, 0.6], nominal=[0.5, -0.4], value=[1.5, 1.0]),
    # near upright, so the wrapped angle error never crosses its kink at +-pi (where the
    # cost is not differentiable and no adjoint can be accurate)
    "cart_pendulum": dict(x0=[0.3, 0.0, 0.1, -0.2], nominal=[-2.9], value=[-6.0]),
}


@pytest.fixture(params=sorted(CASES), scope="module")
def case(request, coupled_system, coupled_cost):
    name = request.param
    if name == "coupled":
        system, cost = coupled_system, coupled_cost
    else:
        system, cost = cart_pendulum(), cart_cost()
    spec = CASES[name]
    controller = SAC(system, cost, HORIZON, TS, order=2, nominal=np.asarray(spec["nominal"]))
    plan = controller.plan(0.0, spec["x0"])
    return system, cost, controller, plan, spec


@pytest.mark.parametrize("k_tau", [10, 45])
def test_mode_insertion_gradient_and_hessian_match_simulated_needles(case, k_tau):
    system, cost, controller, plan, spec = case
    theta = jnp.asarray(system.params)
    tau = float(plan.times[k_tau])
    u1 = jnp.asarray(spec["nominal"], dtype=float)
    v = jnp.asarray(spec["value"], dtype=float)
    x, rho, omega = plan.nominal_states[k_tau], plan.adjoint[k_tau], plan.second_adjoint[k_tau]
    predicted_d1 = float(insertion_gradient(system, theta, x, u1, v, rho))
    predicted_d2 = float(
        insertion_hessian(system, cost, theta, plan.times[k_tau], x, u1, v, rho, omega)
    )
    d1, d2 = fit_local_model(system, cost, spec, tau, HORIZON)
    assert abs(predicted_d1) > 1e-2  # the needle matters, so the comparison means something
    np.testing.assert_allclose(predicted_d1, d1, rtol=2e-3)
    np.testing.assert_allclose(predicted_d2, d2, rtol=2e-2, atol=1e-2 * abs(predicted_d1))


def test_symmetric_needle_is_not_what_8_predicts(coupled_system, coupled_cost):
    """The note on (4) vs (8): a needle centred on tau has another second derivative."""
    spec = CASES["coupled"]
    controller = SAC(coupled_system, coupled_cost, HORIZON, TS, nominal=np.asarray(spec["nominal"]))
    plan = controller.plan(0.0, spec["x0"])
    k_tau = 45
    tau = float(plan.times[k_tau])
    theta = jnp.asarray(coupled_system.params)
    u1 = jnp.asarray(spec["nominal"], dtype=float)
    v = jnp.asarray(spec["value"], dtype=float)
    d2_pred = float(
        insertion_hessian(
            coupled_system, coupled_cost, theta, plan.times[k_tau], plan.nominal_states[k_tau],
            u1, v, plan.adjoint[k_tau], plan.second_adjoint[k_tau],
        )
    )
    # centred needle: starts lambda/2 earlier; fit its local model as well
    lambdas = np.arange(1, 13) * 8e-4
    fine = 1e-4
    Js = []
    for lam in lambdas:
        J0, (J,), _ = needle_costs(
            coupled_system, coupled_cost, spec, tau - lam / 2, [lam], HORIZON, fine
        )
        Js.append(J - J0)
    design = np.stack([lambdas, 0.5 * lambdas**2, lambdas**3], axis=1)
    coef, *_ = np.linalg.lstsq(design, np.array(Js), rcond=None)
    d1, _ = fit_local_model(coupled_system, coupled_cost, spec, tau, HORIZON)
    assert abs(coef[1] - d2_pred) > 10 * 2e-2 * abs(d2_pred) + 1e-2 * abs(d1)


def test_adjoints_are_gradient_and_hessian_of_cost_to_go(case):
    system, cost, controller, plan, spec = case
    theta = jnp.asarray(system.params)
    u1 = jnp.asarray(spec["nominal"], dtype=float)
    fine = 5e-3
    for k in (0, 30, 80):
        t_k = float(plan.times[k])
        steps = int(round((HORIZON - t_k) / fine))
        controls = jnp.broadcast_to(u1, (steps, system.n_inputs))

        def V(x, t_k=t_k, controls=controls):
            return rollout_cost(system, cost, theta, t_k, x, controls, fine)

        x_k = plan.nominal_states[k]
        grad, hess = jax.jit(lambda x, V=V: (jax.grad(V)(x), jax.hessian(V)(x)))(x_k)
        np.testing.assert_allclose(plan.adjoint[k], grad, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(plan.second_adjoint[k], hess, rtol=1e-4, atol=1e-5)


def local_model(system, cost, theta, t, x, u1, rho, omega, R, lam):
    def q(u):
        return (
            lam * insertion_gradient(system, theta, x, u1, u, rho)
            + 0.5 * lam**2 * insertion_hessian(system, cost, theta, t, x, u1, u, rho, omega)
            + 0.5 * u @ R @ u
        )

    return q


def test_closed_form_10_minimises_the_local_model(case):
    system, cost, controller, plan, spec = case
    theta = jnp.asarray(system.params)
    u1 = jnp.asarray(spec["nominal"], dtype=float)
    R = jnp.asarray(controller.R)
    rng = np.random.default_rng(0)
    model = jax.jit(
        lambda t, x, rho, omega: quadratic_model(system, cost, theta, t, x, u1, rho, omega)
    )

    def q_raw(u, t, x, rho, omega, lam):
        return local_model(system, cost, theta, t, x, u1, rho, omega, R, lam)(u)

    q, q_grad = jax.jit(q_raw), jax.jit(jax.grad(q_raw))
    for k in (0, 20, 60):
        t, x = plan.times[k], plan.nominal_states[k]
        rho, omega = plan.adjoint[k], plan.second_adjoint[k]
        gamma, delta = model(t, x, rho, omega)
        h = system.input_matrix(x, theta)
        for lam in (0.01, 0.08):
            u, regularised = second_order_action(gamma, delta, h.T @ rho, R, lam)
            M = 0.5 * lam**2 * gamma + R
            assert not bool(regularised)
            assert np.linalg.eigvalsh(np.asarray(M)).min() > 0
            args = (t, x, rho, omega, lam)
            grad = q_grad(u, *args)
            assert np.linalg.norm(grad) <= 1e-9 * (1 + np.linalg.norm(q_grad(u1 * 0, *args)))
            for _ in range(5):
                d = rng.standard_normal(system.n_inputs) * 0.1
                assert float(q(u + d, *args)) > float(q(u, *args))


def test_closed_form_gamma_delta_agree_with_the_papers_expression(case):
    """Gamma and Delta as printed under (10), with S = sum_k rho_k grad(h_k) (rows of h)."""
    system, cost, controller, plan, spec = case
    theta = jnp.asarray(system.params)
    u1 = jnp.asarray(spec["nominal"], dtype=float)
    for k in (0, 40):
        t, x = plan.times[k], plan.nominal_states[k]
        rho, omega = plan.adjoint[k], plan.second_adjoint[k]
        h = system.input_matrix(x, theta)
        g = system.drift(x, theta)
        dh = jax.jacfwd(lambda xx: system.input_matrix(xx, theta))(x)  # (n, m, n)
        S = jnp.einsum("k,kjn->jn", rho, dh)  # (m, n)
        dg = jax.jacfwd(lambda xx: system.drift(xx, theta))(x)
        dl = jax.grad(cost.running_cost)(x, t)
        sym = omega.T + omega
        gamma_paper = h.T @ sym @ h + h.T @ S.T + S @ h
        delta_paper = (h.T @ sym @ h + 2 * h.T @ S.T) @ u1 + (dg @ h).T @ rho - S @ g + h.T @ dl
        gamma, delta = quadratic_model(system, cost, theta, t, x, u1, rho, omega)
        gamma_sym = 0.5 * (gamma_paper + gamma_paper.T)
        np.testing.assert_allclose(gamma, gamma_sym, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(delta, delta_paper, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize(
    "M",
    [
        [[3.0]],
        [[2.0, 0.7], [0.7, -1.0]],
        [[1.0, 0.0], [0.0, 4.0]],
        [[4.0, 0.0], [0.0, 1.0]],
        [[2.0, 0.0], [0.0, 2.0]],
        [[1e-3, -5.0], [-5.0, 1e4]],
        [[1.0, 0.2, 0.0], [0.2, 2.0, 0.1], [0.0, 0.1, -3.0]],
    ],
)
def test_symmetric_eigen_closed_forms_agree_with_lapack(M):
    M = jnp.asarray(M)
    eig, vec = symmetric_eigen(M)
    np.testing.assert_allclose(eig, np.linalg.eigvalsh(np.asarray(M)), rtol=1e-12, atol=1e-12)
    assert np.all(np.diff(np.asarray(eig)) >= 0)
    # orthonormal eigenvectors that reassemble M
    np.testing.assert_allclose(vec.T @ vec, np.eye(M.shape[0]), atol=1e-12)
    np.testing.assert_allclose(vec @ jnp.diag(eig) @ vec.T, M, atol=1e-11 * (1 + abs(M).max()))


@pytest.mark.parametrize(
    "M",
    [
        [[3.0]],
        [[2.0, 0.7], [0.7, 1.0]],
        [[1e-3, -0.05], [-0.05, 1e4]],
        [[1e4, 9.99e3], [9.99e3, 1e4]],  # nearly singular
        [[2.0, 0.2, 0.0], [0.2, 2.0, 0.1], [0.0, 0.1, 3.0]],
    ],
)
def test_symmetric_solve_closed_forms_agree_with_lapack(M):
    M = np.asarray(M)
    b = np.linspace(-1.0, 2.0, M.shape[0])
    x = np.asarray(symmetric_solve(jnp.asarray(M), jnp.asarray(b)))
    expected = np.linalg.solve(M, b)
    np.testing.assert_allclose(x, expected, rtol=1e-12 * np.linalg.cond(M), atol=1e-14)
    np.testing.assert_allclose(M @ x, b, atol=1e-12 * np.abs(M).max() * np.abs(x).max())


def test_indefinite_model_is_regularised_and_flagged():
    gamma = jnp.array([[-50.0, 0.0], [0.0, 2.0]])
    delta = jnp.array([1.0, -1.0])
    R = jnp.eye(2) * 0.1
    u, regularised = second_order_action(gamma, delta, jnp.array([0.3, 0.2]), R, 0.2)
    assert bool(regularised)
    assert np.all(np.isfinite(np.asarray(u)))
    # along the positive-curvature direction it is still the model's minimiser
    M = 0.5 * 0.04 * gamma + R
    rhs = 0.5 * 0.04 * delta - 0.2 * jnp.array([0.3, 0.2])
    assert abs(float((M @ u - rhs)[1])) < 1e-12


def test_plan_diagnostics_have_documented_shapes(coupled_system, coupled_cost):
    controller = SAC(coupled_system, coupled_cost, 0.5, 0.05, order=2)
    plan = controller.plan(0.0, [0.4, -0.3, 0.6])
    N = 10
    assert plan.times.shape == (N + 1,)
    assert plan.nominal_states.shape == (N + 1, 3)
    assert plan.adjoint.shape == (N + 1, 3)
    assert plan.second_adjoint.shape == (N + 1, 3, 3)
    assert plan.schedule.shape == (N + 1, 2)
    assert plan.insertion_gradient.shape == (N + 1,)
    assert plan.insertion_hessian.shape == (N + 1,)
    assert plan.controls.shape == (N, 2)
    lower, upper = coupled_system.input_bounds
    assert np.all(np.asarray(plan.saturated_schedule) <= upper)
    assert np.all(np.asarray(plan.saturated_schedule) >= lower)
    if bool(plan.accepted):
        assert float(plan.simulated_cost_change) < 0
        # what is committed from tau on is the action value
        k = int(round(float(plan.application_time - plan.times[0]) / 0.05))
        np.testing.assert_allclose(plan.controls[k], plan.value)


def test_plan_evaluates_6_and_8_as_their_definitions(coupled_system, coupled_cost):
    # the plan takes (6) from h^T rho and (8) from the exact quadratic model; both must
    # equal the definitions evaluated directly at every grid point
    controller = SAC(coupled_system, coupled_cost, 0.5, 0.05, order=2)
    plan = controller.plan(0.0, [0.4, -0.3, 0.6])
    theta = jnp.asarray(coupled_system.params)
    u1 = jnp.concatenate([plan.nominal_controls, plan.nominal_controls[-1:]])
    args = (plan.times, plan.nominal_states, u1, plan.saturated_schedule, plan.adjoint,
            plan.second_adjoint)
    d1 = jax.vmap(lambda t, x, ua, u, r, o: insertion_gradient(coupled_system, theta, x, ua, u, r))(
        *args)
    d2 = jax.vmap(lambda t, x, ua, u, r, o: insertion_hessian(
        coupled_system, coupled_cost, theta, t, x, ua, u, r, o))(*args)
    np.testing.assert_allclose(plan.insertion_gradient, d1, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(plan.insertion_hessian, d2, rtol=1e-9, atol=1e-9)


def test_apply_nothing_when_no_action_improves(coupled_system):
    """At the reference with zero error and a zero-cost trajectory, nothing is applied."""
    def dyn(x, u, theta):
        return jnp.array([x[1], u[0]])

    system = asap.System(dyn, 2, 1, [], input_bounds=(-1, 1))
    cost = asap.QuadraticTrackingCost(np.eye(2), np.eye(2), np.zeros(2))
    controller = SAC(system, cost, 0.5, 0.05)
    plan = controller.plan(0.0, [0.0, 0.0])
    assert not bool(plan.accepted)
    np.testing.assert_array_equal(plan.applied_control, [0.0])
    assert float(plan.duration) == 0.0


def test_first_order_schedule_is_ansari_murphey_closed_form(coupled_system, coupled_cost):
    controller = SAC(coupled_system, coupled_cost, 0.5, 0.05, order=1, R=np.diag([0.5, 2.0]))
    plan = controller.plan(0.0, [0.4, -0.3, 0.6])
    theta = jnp.asarray(coupled_system.params)
    k = 3
    x, rho = plan.nominal_states[k], plan.adjoint[k]
    c = coupled_system.input_matrix(x, theta).T @ rho
    alpha = -5.0 * plan.nominal_cost
    u1 = plan.nominal_controls[k]
    # minimiser of 1/2 (c.(u - u1) - alpha)^2 + 1/2 u^T R u, solved by hand
    R = np.diag([0.5, 2.0])
    expected = np.linalg.solve(np.outer(c, c) + R, np.outer(c, c) @ u1 + c * alpha)
    np.testing.assert_allclose(plan.schedule[k], expected, rtol=1e-10)


def test_step_returns_the_first_committed_control(coupled_system, coupled_cost):
    controller = SAC(coupled_system, coupled_cost, 0.5, 0.05)
    x = np.array([0.4, -0.3, 0.6])
    plan = controller.plan(0.0, x)
    u = controller.step(0.0, x)
    np.testing.assert_allclose(u, plan.applied_control)
    assert u.shape == (2,)


def test_local_model_is_8_as_printed_for_the_glider():
    """The quadratic of local_model (derived from f = g + h u) equals (8) evaluated as
    printed, at arbitrary actions, on a model whose h depends on the state."""
    from asap.insertion import local_model
    from asap.models import glider

    system = glider()
    cost = asap.QuadraticTrackingCost(
        np.diag([3.0, 2.0, 0.5, 0.1, 0.1, 0.1]), np.diag([1.0] * 6),
        lambda t: jnp.array([0.3 * t, 0.1 * t, 0.0, 0.0, 0.0, 0.0]),
    )
    theta = jnp.asarray(system.params)
    rng = np.random.default_rng(7)
    x = jnp.array([0.1, 0.2, -0.4, 0.3, 0.02, 0.01])
    u1 = jnp.array([0.004, -0.03])
    rho = jnp.asarray(rng.standard_normal(6))
    a = rng.standard_normal((6, 6))
    omega = jnp.asarray(a + a.T)
    model = jax.jit(lambda: local_model(system, cost, theta, 0.7, x, u1, rho, omega))()
    for u in rng.uniform(-1.0, 1.0, (5, 2)) * np.array([0.05, 0.1]):
        u = jnp.asarray(u)
        printed = insertion_hessian(system, cost, theta, 0.7, x, u1, u, rho, omega)
        np.testing.assert_allclose(model(u), printed, rtol=1e-10, atol=1e-12 * abs(printed))
