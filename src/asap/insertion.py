"""Mode insertion gradient and Hessian, eqs. (6) and (8), and the local action model.

For a nominal trajectory under a constant control ``u1`` and a needle of value ``u``
applied on ``[tau, tau + lambda]`` (the needle *starts* at tau: (8) is the second
derivative for that placement, see the paper notes),

    J(lambda) - J(0) = lambda dJ/dlambda + lambda^2 / 2 d2J/dlambda2 + O(lambda^3).

Because ``f = g + h u`` is affine in ``u``, (8) is a quadratic function of ``u``. Its
Hessian is ``Gamma`` and minus its gradient at ``u = 0`` is ``Delta`` of eq. (10).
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


def insertion_gradient(system: System, theta, x, u1, u, rho) -> jax.Array:
    """Eq. (6): ``rho^T (f(x, u) - f(x, u1))``."""
    return rho @ (system.f(x, u, theta) - system.f(x, u1, theta))


def insertion_hessian(
    system: System, cost: Cost, theta, t, x, u1, u, rho, omega
) -> jax.Array:
    """Eq. (8) for a needle of value ``u`` starting at ``t`` on the nominal trajectory.

    ``(f2 - f1)^T Omega (f2 - f1) + rho^T (A2 f2 + A1 f1 - 2 A1 f2) - dl/dx (f2 - f1)``
    with ``A = df/dx``; the products ``A f`` are Jacobian-vector products.
    """
    f = system.f

    def f_of_x(uu):
        return lambda xx: f(xx, uu, theta)

    f1 = f(x, u1, theta)
    f2 = f(x, u, theta)
    a2f2 = jax.jvp(f_of_x(u), (x,), (f2,))[1]
    a1f1 = jax.jvp(f_of_x(u1), (x,), (f1,))[1]
    a1f2 = jax.jvp(f_of_x(u1), (x,), (f2,))[1]
    dl = jax.grad(cost.running_cost)(x, t)
    df = f2 - f1
    return df @ omega @ df + rho @ (a2f2 + a1f1 - 2.0 * a1f2) - dl @ df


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
    b = transpose_times(W, f1) - transpose_times(h, a1_rho + jax.grad(cost.running_cost)(x, t))
    gamma = M + M.T
    offset = jnp.sum(u1 * matvec(M, u1)) - jnp.sum(b * u1)
    return QuadraticModel(gamma, matvec(gamma, u1) - b, offset)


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


def second_order_action(gamma, delta, h_rho, R, duration):
    """Eq. (10): ``(l^2/2 Gamma + R)^-1 (l^2/2 Delta - l h^T rho)`` with ``l = duration``.

    Where ``l^2/2 Gamma + R`` is not positive definite the local model has no
    minimiser; its eigenvalues below the smallest eigenvalue of ``R`` are then raised
    to it (the model is convexified along its directions of negative curvature, which
    keeps the first-order descent direction there). Returns ``(u, regularised)``.
    """
    half_l2 = 0.5 * duration**2
    M = half_l2 * gamma + R
    M = 0.5 * (M + M.T)
    eig, vec = symmetric_eigen(M)
    floor = jnp.min(symmetric_eigen(R)[0])
    regularised = eig[0] <= 1e-9 * floor
    eig = jnp.where(eig <= 1e-9 * floor, jnp.maximum(eig, floor), eig)
    rhs = half_l2 * delta - duration * h_rho
    u = matvec(vec, transpose_times(vec, rhs) / eig)
    return u, regularised


def first_order_action(h_rho, u1, R, desired_sensitivity):
    """First-order SAC (Ansari & Murphey 2016):

    ``u2* = (Lambda + R)^-1 (Lambda u1 + h^T rho alpha_d)``, ``Lambda = h^T rho rho^T h``,
    the minimiser of ``1/2 (dJ/dlambda(u) - alpha_d)^2 + 1/2 u^T R u``.
    """
    lam = jnp.outer(h_rho, h_rho)
    return symmetric_solve(lam + R, matvec(lam, u1) + h_rho * desired_sensitivity)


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
