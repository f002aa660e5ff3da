"""Mode insertion gradient and Hessian, eqs. (6) and (8), and the local action model.

For a nominal trajectory under a constant control ``u1`` and a needle of value ``u``
applied on ``[tau, tau + lambda]`` (the needle *starts* at tau: (8) is the second
derivative for that placement, see the paper notes),

    J(lambda) - J(0) = lambda dJ/dlambda + lambda^2 / 2 d2J/dlambda2 + O(lambda^3).

Because ``f = g + h u`` is affine in ``u``, (8) is a quadratic function of ``u``. Its
Hessian is ``Gamma`` and minus its gradient at ``u = 0`` is ``Delta`` of eq. (10).

**A running cost that reads the control**, ``l(x, u, t)``. With the Hamiltonian
``H(x, u, rho) = l(x, u) + rho^T f(x, u)`` and ``V`` the cost-to-go under ``u1``,
``dJ/dlambda`` is ``H(u) - H(u1)`` at the end of the needle, on ``grad V``; its derivative
along the needle's flow ``xdot = f(u)``, with the HJB equation's
``d/dt grad V = -dl1/dx^T - A1^T rho - Omega f1`` (``u1`` fixed), is (8) plus the terms in
the control cost:

    (6') = rho^T (f(u) - f(u1)) + l(x, u, t) - l(x, u1, t)
    (8') = (8) + (dl/dx(x, u, t) - dl/dx(x, u1, t)) f(u) + d/dt (l(x, u, t) - l(x, u1, t))

(for ``l`` free of ``u`` both reduce to the paper's). The action (10) then minimises
``lambda (6') + lambda^2 / 2 (8') + 1/2 (u - u_r)^T R (u - u_r)``: with the second-order
expansions of ``l(x, u)`` (gradient ``g_l``, Hessian ``H_l`` at ``u1``) and of the terms
added to (8), exact when ``l`` is quadratic in ``u``,

    (lambda^2/2 Gamma' + lambda H_l + R) u
        = lambda^2/2 Delta' - lambda (h^T rho + g_l - H_l u1) + R u_r.

[`control_cost_model`][asap.insertion.control_cost_model] computes ``g_l``, ``H_l`` and the
expansion of (8')'s added term; a cost that does not read ``u`` skips it all.
[`insertion_hessian`][asap.insertion.insertion_hessian] evaluates (8) as printed;
[`local_model`][asap.insertion.local_model] writes it as that quadratic, from the derivation in its
docstring, and the tests check the two against each other (and the printed closed form of (10)
against both).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asap._linalg import congruence, matmul, matvec, transpose_times
from asap.cost import Cost
from asap.system import System


def insertion_gradient(
    system: System, theta, x, u1, u, rho, cost: Cost | None = None, t=None
) -> jax.Array:
    """Eq. (6): ``rho^T (f(x, u) - f(x, u1))``, plus ``l(x, u, t) - l(x, u1, t)`` for a
    ``cost`` that reads the control (6')."""
    value = rho @ (system.f(x, u, theta) - system.f(x, u1, theta))
    if cost is not None and cost.depends_on_control:
        value = value + cost.running_cost(x, t, u) - cost.running_cost(x, t, u1)
    return value


def insertion_hessian(
    system: System, cost: Cost, theta, t, x, u1, u, rho, omega
) -> jax.Array:
    """Eq. (8) for a needle of value ``u`` starting at ``t`` on the nominal trajectory.

    ``(f2 - f1)^T Omega (f2 - f1) + rho^T (A2 f2 + A1 f1 - 2 A1 f2) + dl2/dx f2 + dl1/dx
    f1 - 2 dl1/dx f2`` with ``A = df/dx`` and ``dl_i/dx`` at ``u_i``: (8') of the module
    notes, which is the paper's ``... - dl/dx (f2 - f1)`` when ``l`` does not read ``u``.
    The products ``A f`` are Jacobian-vector products.
    """
    f = system.f

    def f_of_x(uu):
        return lambda xx: f(xx, uu, theta)

    f1 = f(x, u1, theta)
    f2 = f(x, u, theta)
    a2f2 = jax.jvp(f_of_x(u), (x,), (f2,))[1]
    a1f1 = jax.jvp(f_of_x(u1), (x,), (f1,))[1]
    a1f2 = jax.jvp(f_of_x(u1), (x,), (f2,))[1]
    dl1 = jax.grad(cost.running_cost)(x, t, u1)
    dl2 = jax.grad(cost.running_cost)(x, t, u)
    df = f2 - f1
    value = df @ omega @ df + rho @ (a2f2 + a1f1 - 2.0 * a1f2) + dl2 @ f2 + dl1 @ f1 - 2.0 * (
        dl1 @ f2
    )
    if cost.depends_on_control:  # the control cost's own change in time along the needle
        dt_l = jax.grad(cost.running_cost, argnums=1)
        value = value + dt_l(x, t, u) - dt_l(x, t, u1)
    return value


class QuadraticModel(NamedTuple):
    """(8) as a function of the action value: ``1/2 u^T gamma u - delta^T u + offset``."""

    gamma: jax.Array
    delta: jax.Array
    offset: jax.Array

    def __call__(self, u: jax.Array) -> jax.Array:
        """d2J/dlambda2 (8) of a needle of value ``u``."""
        return 0.5 * jnp.sum(u * matvec(self.gamma, u)) - jnp.sum(self.delta * u) + self.offset


def local_model(
    system: System, cost: Cost, theta, t, x, u1, rho, omega, h: jax.Array | None = None
) -> QuadraticModel:
    """(8) at one time as an exact quadratic in ``u``; ``gamma`` and ``delta`` are
    those of eq. (10). ``h`` is the input matrix at ``x`` if the caller has it.

    With ``f = g + h u``, ``e = u - u1`` and ``f(u) = f1 + h e``, the state Jacobian is
    ``A(u) = A1 + sum_j e_j dh_j/dx``, so the bracket of (8) is
    ``A(u) f(u) + A1 f1 - 2 A1 f(u) = sum_j e_j dh_j/dx (f1 + h e) - A1 h e`` and

        (8) = e^T M e + b^T e,   M = h^T Omega h + W^T h,   b = W^T f1 - h^T (A1^T rho + dl/dx^T)

    where column ``j`` of ``W`` is ``grad_x (rho^T h_j)``: the derivative in ``u_j`` of
    ``grad_x rho^T f(x, u) = A(u)^T rho``. One reverse pass through the model with
    ``m`` forward tangents over it gives ``W`` and, as its value, ``A1^T rho``, where
    differentiating (8) itself twice in ``u`` nests three derivatives. In ``u``:
    ``gamma = M + M^T``, ``delta = gamma u1 - b`` and the value at ``u = 0`` is
    ``u1^T M u1 - b^T u1``.
    """
    h = system.input_matrix(x, theta) if h is None else h

    def adjoint_rate(u):  # A(u)^T rho
        value = jax.grad(lambda xx: jnp.sum(rho * system.f(xx, u, theta)))(x)
        return value, value

    W, a1_rho = jax.jacfwd(adjoint_rate, has_aux=True)(u1)  # (n, m), (n,)
    f1 = system.f(x, u1, theta)
    M = congruence(h, omega) + matmul(W.T, h)
    dl1 = jax.grad(cost.running_cost)(x, t, u1)
    b = transpose_times(W, f1) - transpose_times(h, a1_rho + dl1)
    gamma = M + M.T
    offset = jnp.sum(u1 * matvec(M, u1)) - jnp.sum(b * u1)
    return QuadraticModel(gamma, matvec(gamma, u1) - b, offset)


class ControlCostModel(NamedTuple):
    """What a running cost that reads the control adds at one time: the second-order
    expansions about ``u1`` of ``l(x, u)`` (in (6')) and of (8')'s added term."""

    gradient: jax.Array  # g_l = dl/du at u1, (m,)
    hessian: jax.Array  # H_l = d2l/du2 at u1, (m, m)
    hessian_gradient: jax.Array  # d/du at u1 of what (8') adds to (8), (m,)
    hessian_hessian: jax.Array  # d2/du2 of it at u1, (m, m)


def control_cost_model(system: System, cost: Cost, theta, t, x, u1) -> ControlCostModel:
    """The expansions of [`ControlCostModel`][asap.insertion.ControlCostModel] at one time
    (the module notes); exact when ``l`` is quadratic in ``u``."""

    def cost_of(u):
        return cost.running_cost(x, t, u)

    dl1 = jax.grad(cost.running_cost)(x, t, u1)
    dt_l = jax.grad(cost.running_cost, argnums=1)
    dt_l1 = dt_l(x, t, u1)

    def added(u):  # (dl/dx(x, u) - dl/dx(x, u1)) f(x, u) + d/dt (l(x, u) - l(x, u1))
        dx = (jax.grad(cost.running_cost)(x, t, u) - dl1) @ system.f(x, u, theta)
        return dx + dt_l(x, t, u) - dt_l1

    return ControlCostModel(
        gradient=jax.grad(cost_of)(u1),
        hessian=jax.hessian(cost_of)(u1),
        hessian_gradient=jax.grad(added)(u1),
        hessian_hessian=jax.hessian(added)(u1),
    )


def with_control_cost(model: QuadraticModel, extra: ControlCostModel, u1) -> QuadraticModel:
    """(8) as a quadratic in ``u`` with (8')'s added term in it: ``Gamma' = Gamma + H_E``,
    ``Delta' = Delta - g_E + H_E u1`` (``g_E``, ``H_E`` its expansion, zero at ``u1``)."""
    g, H = extra.hessian_gradient, extra.hessian_hessian
    gamma = model.gamma + 0.5 * (H + H.T)
    delta = model.delta - g + matvec(H, u1)
    offset = model.offset - jnp.sum(g * u1) + 0.5 * jnp.sum(u1 * matvec(H, u1))
    return QuadraticModel(gamma, delta, offset)


def feedback_gains(feedback, held, times: jax.Array, xs: jax.Array):
    """``(K, kappa_t)``: the gain ``dkappa/dx`` ``(N + 1, m, n)`` and the rate
    ``dkappa/dt`` ``(N + 1, m)`` of a feedback nominal ``kappa(x, t)`` along the prediction,
    zero where an action is committed (``held``, ``(N,)``); the last point, which starts
    no step, keeps the last step's."""

    def one(k, x):
        t = times[k]
        K = jax.jacfwd(feedback, argnums=0)(x, t)
        rate = jax.jacfwd(feedback, argnums=1)(x, t)
        return jnp.where(held[k], 0.0, K), jnp.where(held[k], 0.0, rate)

    K, rate = jax.vmap(one)(jnp.arange(held.shape[0]), xs[:-1])
    return jnp.concatenate([K, K[-1:]], axis=0), jnp.concatenate([rate, rate[-1:]], axis=0)


def with_feedback_nominal(
    model: QuadraticModel, K, kappa_t, h, h_grad, f1, u1
) -> QuadraticModel:
    """(8) for a feedback nominal ``u1 = kappa(x, t)`` with gain ``K = dkappa/dx`` and rate
    ``kappa_t = dkappa/dt``.

    After the needle the nominal flow is the closed loop's, so ``A1`` in (8) is its
    Jacobian ``A1 + h K`` and ``dl1/dx`` its gradient ``dl1/dx + dl1/du K``; with
    ``f(u) = f1 + h e`` the bracket gains ``-(h^T rho + g_l)^T (K (f1 + 2 h e) + kappa_t)``
    (the last from the nominal's own change in time along the needle), a term constant
    and linear in ``e = u - u1``: ``Delta' = Delta + 2 h^T K^T g_H`` and the offset
    ``- g_H^T (K f1 + kappa_t) - 2 g_H^T K h u1`` (``g_H = h^T rho + g_l``, the
    Hamiltonian's gradient in ``u``)."""
    KtG = transpose_times(K, h_grad)  # K^T g_H, (n,)
    c1 = -2.0 * transpose_times(h, KtG)  # (m,)
    c0 = -jnp.sum(KtG * f1) - jnp.sum(h_grad * kappa_t)
    return QuadraticModel(model.gamma, model.delta - c1, model.offset + c0 - jnp.sum(c1 * u1))


def quadratic_model(system: System, cost: Cost, theta, t, x, u1, rho, omega):
    """``(Gamma, Delta)`` of eq. (10): (8) is ``1/2 u^T Gamma u - Delta^T u + const``."""
    model = local_model(system, cost, theta, t, x, u1, rho, omega)
    return model.gamma, model.delta


def symmetric_eigen(M: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eigenvalues (ascending) and eigenvectors (columns) of a symmetric matrix.

    Closed forms for one and two inputs, the common cases: a LAPACK call per grid
    point costs more than the rest of the schedule there.
    """
    m = M.shape[0]
    if m == 1:
        return M[0], jnp.ones((1, 1), M.dtype)
    if m == 2:
        a, b, c = M[0, 0], M[0, 1], M[1, 1]
        mean, radius = 0.5 * (a + c), jnp.hypot(0.5 * (a - c), b)
        angle = 0.5 * jnp.arctan2(2.0 * b, a - c)  # of the larger eigenvalue's vector
        cos, sin = jnp.cos(angle), jnp.sin(angle)
        vec = jnp.stack([jnp.stack([-sin, cos]), jnp.stack([cos, sin])], axis=1)
        return jnp.stack([mean - radius, mean + radius]), vec
    return jnp.linalg.eigh(M)


def second_order_action(
    gamma, delta, h_rho, R, duration, control_hessian=None, u1=None, reference_pull=None
):
    """Eq. (10): ``(l^2/2 Gamma + R)^-1 (l^2/2 Delta - l h^T rho)`` with ``l = duration``.

    For a running cost that reads the control, ``h_rho`` is the Hamiltonian's gradient in
    ``u`` at ``u1`` (``h^T rho + g_l``) and ``control_hessian`` is ``H_l``: the action is
    then ``(l^2/2 Gamma + l H_l + R)^-1 (l^2/2 Delta - l (h^T rho + g_l - H_l u1) + R u_r)``
    (the module notes), with ``reference_pull = R u_r`` for a reference input ``u_r``.

    Where the matrix is not positive definite the local model has no minimiser; its
    eigenvalues below the smallest eigenvalue of ``R`` are then raised to it (the model
    is convexified along its directions of negative curvature, which keeps the
    first-order descent direction there). Returns ``(u, regularised)``.
    """
    half_l2 = 0.5 * duration**2
    M = half_l2 * gamma + R
    if control_hessian is not None:
        M = M + duration * control_hessian
    M = 0.5 * (M + M.T)
    eig, vec = symmetric_eigen(M)
    floor = jnp.min(symmetric_eigen(R)[0])
    regularised = eig[0] <= 1e-9 * floor
    eig = jnp.where(eig <= 1e-9 * floor, jnp.maximum(eig, floor), eig)
    rhs = half_l2 * delta - duration * h_rho
    if control_hessian is not None:
        rhs = rhs + duration * matvec(control_hessian, u1)
    if reference_pull is not None:
        rhs = rhs + reference_pull
    u = matvec(vec, transpose_times(vec, rhs) / eig)
    return u, regularised


def first_order_action(h_rho, u1, R, desired_sensitivity, reference_pull=None):
    """First-order SAC (Ansari & Murphey 2016):

    ``u2* = (Lambda + R)^-1 (Lambda u1 + h^T rho alpha_d)``, ``Lambda = h^T rho rho^T h``,
    the minimiser of ``1/2 (dJ/dlambda(u) - alpha_d)^2 + 1/2 u^T R u``. With a reference
    input ``u_r`` the penalty is ``1/2 (u - u_r)^T R (u - u_r)`` and ``reference_pull =
    R u_r`` joins the right-hand side; for a running cost that reads the control,
    ``h_rho`` is the Hamiltonian's gradient in ``u`` at ``u1`` (``dJ/dlambda`` linearised
    about ``u1``).
    """
    lam = jnp.outer(h_rho, h_rho)
    rhs = matvec(lam, u1) + h_rho * desired_sensitivity
    if reference_pull is not None:
        rhs = rhs + reference_pull
    return symmetric_solve(lam + R, rhs)


def symmetric_solve(M: jax.Array, b: jax.Array) -> jax.Array:
    """``M^-1 b`` for a symmetric positive definite ``M``.

    Closed forms for one and two inputs, as in [`symmetric_eigen`][asap.insertion.symmetric_eigen]:
    a LAPACK factorisation is a library call per use, which costs more than the arithmetic.
    """
    m = M.shape[0]
    if m == 1:
        return b / M[0, 0]
    if m == 2:
        a, c, d = M[0, 0], M[0, 1], M[1, 1]
        det = a * d - c * c
        return jnp.stack([d * b[0] - c * b[1], a * b[1] - c * b[0]]) / det
    return jnp.linalg.solve(M, b)
