"""The adjoints of the nominal trajectory: rho of eq. (7) and Omega of eq. (9).

    rhodot   = -dl/dx^T - A^T rho,                               rho(t_f)   = dm/dx^T
    Omegadot = -A^T Omega - Omega A - d2l/dx2 - sum_i rho_i d2f_i/dx2,  Omega(t_f) = d2m/dx2

with ``A = df/dx`` along the nominal trajectory. rho is the gradient of the cost-to-go
with respect to the state, Omega its Hessian (checked against automatic
differentiation of the rollout in the tests). All state derivatives are evaluated once,
in parallel, at the grid points and at the cubic Hermite midpoints; the backward RK4 sweep
then only does linear algebra.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asap.cost import Cost
from asap.integrators import hermite_midpoints
from asap.system import System


class Linearisation(NamedTuple):
    """State derivatives of the nominal dynamics and running cost at a set of points."""

    A: jax.Array  # (k, n, n) df/dx
    dl: jax.Array  # (k, n) dl/dx
    d2l: jax.Array | None  # (k, n, n)
    d2f: jax.Array | None  # (k, n, n, n) d2f_i/dx2


def linearise(system: System, cost: Cost, theta, xs, ts, us, second_order: bool):
    """Derivatives along ``xs`` at times ``ts`` under the controls ``us`` (one per point)."""

    def at(x, t, u1):
        A = system.state_jacobian(x, u1, theta)
        dl = jax.grad(cost.running_cost)(x, t)
        if not second_order:
            return A, dl, None, None
        d2l = jax.hessian(cost.running_cost)(x, t)
        d2f = jax.hessian(lambda xx: system.f(xx, u1, theta))(x)
        return A, dl, d2l, d2f

    return Linearisation(*jax.vmap(at)(xs, ts, us))


def adjoints(
    system: System,
    cost: Cost,
    theta,
    times: jax.Array,
    xs: jax.Array,
    controls: jax.Array,
    second_order: bool,
):
    """Integrate (7) and, if ``second_order``, (9) backwards with RK4 on the grid.

    ``xs`` are the nominal states on the uniform grid ``times`` (``N + 1`` points) and
    ``controls[k]`` the nominal control held over step ``k``. Each step is linearised
    at its start, middle and end under its own control, so a control that switches
    at a grid point is integrated exactly as the forward rollout saw it. Returns
    ``(rho, omega)``, ``(N + 1, n)`` and ``(N + 1, n, n)`` (``omega`` is ``None`` for
    first order).
    """
    dt = times[1] - times[0]
    f = jax.vmap(lambda x, u: system.f(x, u, theta))
    f_start, f_end = f(xs[:-1], controls), f(xs[1:], controls)
    mids = hermite_midpoints(xs[:-1], xs[1:], f_start, f_end, dt)
    t_mid = 0.5 * (times[:-1] + times[1:])
    start = linearise(system, cost, theta, xs[:-1], times[:-1], controls, second_order)
    half = linearise(system, cost, theta, mids, t_mid, controls, second_order)
    end = linearise(system, cost, theta, xs[1:], times[1:], controls, second_order)

    x_f, t_f = xs[-1], times[-1]
    rho_f = jax.grad(cost.terminal_cost)(x_f, t_f)
    omega_f = jax.hessian(cost.terminal_cost)(x_f, t_f) if second_order else None

    def field(y, lin: Linearisation):
        rho, omega = y
        rho_dot = -lin.dl - lin.A.T @ rho
        if not second_order:
            return rho_dot, None
        omega_dot = (
            -lin.A.T @ omega
            - omega @ lin.A
            - lin.d2l
            - jnp.einsum("i,ijk->jk", rho, lin.d2f)
        )
        return rho_dot, omega_dot

    def axpy(y, a, k):
        return jax.tree_util.tree_map(lambda yy, kk: yy + a * kk, y, k)

    def take(lin: Linearisation, i):
        return jax.tree_util.tree_map(lambda a: a[i], lin)

    def body(y, k):
        # one RK4 step backwards from t_{k+1} to t_k
        k1 = field(y, take(end, k))
        k2 = field(axpy(y, -0.5 * dt, k1), take(half, k))
        k3 = field(axpy(y, -0.5 * dt, k2), take(half, k))
        k4 = field(axpy(y, -dt, k3), take(start, k))
        incr = jax.tree_util.tree_map(lambda a, b, c, d: a + 2 * b + 2 * c + d, k1, k2, k3, k4)
        y_new = axpy(y, -dt / 6.0, incr)
        return y_new, y_new

    steps = xs.shape[0] - 1
    y_f = (rho_f, omega_f)
    _, ys = jax.lax.scan(body, y_f, jnp.arange(steps - 1, -1, -1))
    rho = jnp.concatenate([ys[0][::-1], rho_f[None]], axis=0)
    if not second_order:
        return rho, None
    omega = jnp.concatenate([ys[1][::-1], omega_f[None]], axis=0)
    omega = 0.5 * (omega + jnp.swapaxes(omega, 1, 2))
    return rho, omega
