"""The adjoints of the nominal trajectory: rho of eq. (7) and Omega of eq. (9).

    rhodot   = -dl/dx^T - A^T rho,                                     rho(t_f)   = dm/dx^T
    Omegadot = -A^T Omega - Omega A - d2l/dx2 - sum_i rho_i d2f_i/dx2, Omega(t_f) = d2m/dx2

rho(t) is the gradient of the cost-to-go with respect to the state at t and Omega(t)
its Hessian. They are integrated here as the *discrete adjoint* of the RK4 prediction:
with ``F_k = d x_{k+1} / d x_k`` the Jacobian of one RK4 step and ``j_k`` the running
cost it accumulates,

    rho_k   = dj_k/dx + F_k^T rho_{k+1}
    Omega_k = d2/dx2 (j_k + rho_{k+1}^T x_{k+1}(x)) + F_k^T Omega_{k+1} F_k

which is a fourth-order integration of (7) and (9) (the adjoint of a Runge-Kutta method
is a Runge-Kutta method of the same order) and at the same time the exact gradient and
Hessian of the predicted cost, so prediction and synthesis never disagree. All step
derivatives are evaluated in parallel; the sequential sweeps are one matrix-vector,
respectively two matrix-matrix products per step, which is what makes a cycle fast.
Those products are broadcasts and sums (:mod:`asap._linalg`), which fuse, rather than
``dot`` library calls, which on the CPU cost more than the arithmetic.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asap._linalg import congruence, transpose_times
from asap.cost import Cost
from asap.integrators import rk4_step
from asap.system import System


def step_map(system: System, cost: Cost, theta, dt):
    """One RK4 prediction step ``(x, t, u) -> (x_next, running cost accrued)``."""

    def step(x, t, u):
        def field(y, tt):
            xx = y[:-1]
            return jnp.concatenate([system.f(xx, u, theta), cost.running_cost(xx, tt)[None]])

        y = rk4_step(field, jnp.concatenate([x, jnp.zeros(1, x.dtype)]), t, dt)
        return y[:-1], y[-1]

    return step


def adjoints(
    system: System,
    cost: Cost,
    theta,
    times: jax.Array,
    xs: jax.Array,
    controls: jax.Array,
    second_order: bool,
):
    """rho (7) and, if ``second_order``, Omega (9) on the prediction grid.

    ``xs`` are the nominal states on the uniform grid ``times`` (``N + 1`` points) and
    ``controls[k]`` the nominal control held over step ``k``. Returns ``(rho, omega)``,
    ``(N + 1, n)`` and ``(N + 1, n, n)`` (``omega`` is ``None`` for first order).
    """
    dt = times[1] - times[0]
    step = step_map(system, cost, theta, dt)
    x_f, t_f = xs[-1], times[-1]
    F, dj = jax.vmap(jax.jacfwd(step))(xs[:-1], times[:-1], controls)  # (N,n,n), (N,n)

    rho_f = jax.grad(cost.terminal_cost)(x_f, t_f)

    def rho_body(rho_next, k):
        rho = dj[k] + transpose_times(F[k], rho_next)
        return rho, rho

    _, rho = jax.lax.scan(rho_body, rho_f, jnp.arange(F.shape[0]), reverse=True)
    rho = jnp.concatenate([rho, rho_f[None]], axis=0)
    if not second_order:
        return rho, None

    def curvature(x, t, u, rho_next):
        def scalar(xx):
            x_next, j = step(xx, t, u)
            return j + rho_next @ x_next

        return jax.hessian(scalar)(x)

    T = jax.vmap(curvature)(xs[:-1], times[:-1], controls, rho[1:])
    omega_f = jax.hessian(cost.terminal_cost)(x_f, t_f)

    def omega_body(omega_next, k):
        omega = T[k] + congruence(F[k], omega_next)
        return omega, omega

    _, omega = jax.lax.scan(omega_body, omega_f, jnp.arange(F.shape[0]), reverse=True)
    omega = jnp.concatenate([omega, omega_f[None]], axis=0)
    return rho, 0.5 * (omega + jnp.swapaxes(omega, 1, 2))
