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
Hessian of the predicted cost, so prediction and synthesis never disagree.

The step derivatives are taken stage by stage. A step evaluates the extended field
``E(x) = (f(x, u, theta), l(x, t))`` at the four stage points ``X_i = x + c_i dt
K_{i-1}[:n]``, ``K_i = E(X_i)``, and returns ``x + dt sum_i b_i K_i[:n]`` and
``j = dt sum_i b_i K_i[n]`` ([`RK4_NODES`][asap.integrators.RK4_NODES] ``c``,
[`RK4_WEIGHTS`][asap.integrators.RK4_WEIGHTS] ``b``). Everything but the ``K_i`` is linear, so
with ``J_i = dE/dx (X_i)``, ``(n + 1, n)``, and ``S_i = dX_i/dx``:

    S_1 = I,   S_i = I + c_i dt (J_{i-1} S_{i-1})[:n],
    (F_k; dj_k/dx) = (I; 0) + dt sum_i b_i J_i S_i

and for ``s = j_k + rho_{k+1}^T x_{k+1}``, with ``w = (rho_{k+1}, 1)`` and the stage
adjoints ``lambda_i = ds/dK_i``, ``lambda_4 = dt b_4 w``, ``lambda_i = dt b_i w + c_{i+1}
dt (J_{i+1}^T lambda_{i+1}; 0)``,

    d2s/dx2 = sum_i S_i^T (d2/dX2 lambda_i^T E)(X_i) S_i

(the Hessian of a composition whose only nonlinear operations are the ``K_i``). So every
derivative is one of a single field evaluation, taken at all ``4 N`` stage points in
one batch: the same numbers as differentiating the whole step (the tests check them
against it), in a fraction of the compile time, because a derivative of the field
compiles far faster than the same derivative nested through four stages.

The two parts of ``E`` are differentiated apart: ``dl/dx`` by one reverse pass and
``d2l/dx2`` (weighted by ``lambda_i[n] = dt b_i``) by a Hessian of ``l``, and ``f`` only
along the states it reads ([`asap.System.states_read`][asap.system.System.states_read], from the
structure of the model's code): a column of ``df/dx``, and a row and column of ``d2/dX2 lambda^T
f``, of a state ``f`` never reads are zero everywhere. The studies' glider and fish read 4 of
their 6 states (not their position), which takes a third of the tangents out of both
derivative passes, with the same numbers. The sequential sweeps are one
matrix-vector, respectively two matrix-matrix products per step. All small products
are broadcasts and sums (`asap._linalg`), which fuse, rather than ``dot`` library
calls, which on the CPU cost more than the arithmetic.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asap._linalg import congruence, matmul, put, take, transpose_times
from asap.cost import Cost
from asap.integrators import RK4_NODES, RK4_WEIGHTS
from asap.prediction import step_map
from asap.system import System


def _widen(a: jax.Array, indices, size: int, axis: int) -> jax.Array:
    """``a`` with its ``axis`` placed at ``indices`` of an axis of ``size``, zeros elsewhere."""
    moved = jnp.moveaxis(a, axis, 0)
    zeros = jnp.zeros((size,) + moved.shape[1:], a.dtype)
    return jnp.moveaxis(put(zeros, indices, moved), 0, axis)


def adjoints(
    system: System,
    cost: Cost,
    theta,
    times: jax.Array,
    xs: jax.Array,
    controls: jax.Array,
    second_order: bool,
    stages: jax.Array | None = None,
):
    """rho (7) and, if ``second_order``, Omega (9) on the prediction grid.

    ``xs`` are the nominal states on the uniform grid ``times`` (``N + 1`` points) and
    ``controls[k]`` the nominal control held over step ``k``; ``stages`` are the RK4
    stage points of each step, ``(N, 4, n)``, as the prediction computed them
    ([`asap.prediction.rollout_costs`][asap.prediction.rollout_costs]), recomputed from ``xs`` if
    not given. Returns ``(rho, omega)``, ``(N + 1, n)`` and ``(N + 1, n, n)`` (``omega`` is ``None``
    for first order).
    """
    dt = times[1] - times[0]
    steps, n = xs.shape[0] - 1, xs.shape[1]
    if stages is None:
        step = step_map(system, cost, theta, dt, with_stages=True)
        stages = jax.vmap(step)(xs[:-1], times[:-1], controls)[2]
    offsets = tuple(c * dt for c in RK4_NODES)
    stage_times = times[:-1, None] + jnp.stack(offsets)[None, :]  # (N, 4)
    stage_controls = jnp.broadcast_to(controls[:, None, :], (steps, 4, controls.shape[1]))

    def flat(a):
        return a.reshape((steps * 4,) + a.shape[2:])

    def per_stage(a):
        return a.reshape((steps, 4) + a.shape[1:])

    X, stage_t, stage_u = flat(stages), flat(stage_times), flat(stage_controls)
    read = system.states_read

    def f_of_read(x_read, x, u):
        return system.f(put(x, read, x_read), u, theta)

    Jf = jax.vmap(lambda x, u: jax.jacfwd(f_of_read)(take(x, read), x, u))(X, stage_u)
    dl = jax.vmap(jax.grad(cost.running_cost))(X, stage_t, stage_u)
    J = per_stage(jnp.concatenate([_widen(Jf, read, n, 2), dl[:, None, :]], axis=1))
    eye = jnp.eye(n, dtype=xs.dtype)
    S = [jnp.broadcast_to(eye, (steps, n, n))]
    JS = [J[:, 0]]
    for i in range(1, 4):
        S.append(eye + offsets[i] * JS[-1][:, :-1, :])
        JS.append(jax.vmap(matmul)(J[:, i], S[-1]))
    G = dt * sum(b * js for b, js in zip(RK4_WEIGHTS, JS, strict=True))  # (N, n + 1, n)
    F, dj = eye + G[:, :-1], G[:, -1]

    x_f, t_f = xs[-1], times[-1]
    rho_f = jax.grad(cost.terminal_cost)(x_f, t_f)

    def rho_body(rho_next, k):
        rho = dj[k] + transpose_times(F[k], rho_next)
        return rho, rho

    _, rho = jax.lax.scan(rho_body, rho_f, jnp.arange(steps), reverse=True)
    rho = jnp.concatenate([rho, rho_f[None]], axis=0)
    if not second_order:
        return rho, None

    w = jnp.concatenate([rho[1:], jnp.ones((steps, 1), xs.dtype)], axis=1)  # (N, n + 1)
    lam = [None] * 4
    lam[3] = dt * RK4_WEIGHTS[3] * w
    for i in (2, 1, 0):
        mu = jax.vmap(transpose_times)(J[:, i + 1], lam[i + 1])  # ds/dX_{i+1}
        lam[i] = dt * RK4_WEIGHTS[i] * w + offsets[i + 1] * jnp.concatenate(
            [mu, jnp.zeros((steps, 1), xs.dtype)], axis=1
        )

    weights = flat(jnp.stack(lam, axis=1))  # (4 N, n + 1)

    def weighted_hessian_of_f(x, u, weight):
        return jax.hessian(lambda xr: jnp.sum(weight * f_of_read(xr, x, u)))(take(x, read))

    Hf = jax.vmap(weighted_hessian_of_f)(X, stage_u, weights[:, :n])  # (4 N, r, r)
    Hl = jax.vmap(jax.hessian(cost.running_cost))(X, stage_t, stage_u)
    H = per_stage(_widen(_widen(Hf, read, n, 1), read, n, 2) + weights[:, n, None, None] * Hl)
    T = H[:, 0] + sum(jax.vmap(congruence)(S[i], H[:, i]) for i in range(1, 4))
    omega_f = jax.hessian(cost.terminal_cost)(x_f, t_f)

    def omega_body(omega_next, k):
        omega = T[k] + congruence(F[k], omega_next)
        return omega, omega

    _, omega = jax.lax.scan(omega_body, omega_f, jnp.arange(steps), reverse=True)
    omega = jnp.concatenate([omega, omega_f[None]], axis=0)
    return rho, 0.5 * (omega + jnp.swapaxes(omega, 1, 2))


def closed_loop_adjoints(
    system: System,
    cost: Cost,
    theta,
    times: jax.Array,
    xs: jax.Array,
    control_law,
    second_order: bool,
):
    """rho (7) and Omega (9) of a prediction whose control is a feedback: step ``k`` holds
    ``control_law(k, x_k)`` ([`asap.prediction.ControlLaw`][asap.prediction.ControlLaw]).

    The control then depends on the state, so the step's Jacobian is the closed loop's,
    ``F_k = dx_{k+1}/dx_k = Phi_x + Phi_u du_k/dx``, and likewise its Hessian. They are
    taken here by differentiating the whole RK4 step with its control law, batched over
    the steps (the stage-wise assembly of [`adjoints`][asap.adjoint.adjoints] assumes a
    control fixed over the step): the exact gradient and Hessian of the discrete
    predicted cost, as there. Returns ``(rho, omega)`` (``omega`` ``None`` for first
    order).
    """
    dt = times[1] - times[0]
    steps = xs.shape[0] - 1
    step = step_map(system, cost, theta, dt)

    def closed_step(k, x):
        return step(x, times[k], control_law(k, x))

    ks = jnp.arange(steps)
    F = jax.vmap(lambda k, x: jax.jacfwd(lambda xx: closed_step(k, xx)[0])(x))(ks, xs[:-1])
    dj = jax.vmap(lambda k, x: jax.grad(lambda xx: closed_step(k, xx)[1])(x))(ks, xs[:-1])
    x_f, t_f = xs[-1], times[-1]
    rho_f = jax.grad(cost.terminal_cost)(x_f, t_f)

    def rho_body(rho_next, k):
        rho = dj[k] + transpose_times(F[k], rho_next)
        return rho, rho

    _, rho = jax.lax.scan(rho_body, rho_f, ks, reverse=True)
    rho = jnp.concatenate([rho, rho_f[None]], axis=0)
    if not second_order:
        return rho, None

    def weighted_hessian(k, x, rho_next):
        def s(xx):
            x_next, j = closed_step(k, xx)
            return j + jnp.sum(rho_next * x_next)

        return jax.hessian(s)(x)

    T = jax.vmap(weighted_hessian)(ks, xs[:-1], rho[1:])
    omega_f = jax.hessian(cost.terminal_cost)(x_f, t_f)

    def omega_body(omega_next, k):
        omega = T[k] + congruence(F[k], omega_next)
        return omega, omega

    _, omega = jax.lax.scan(omega_body, omega_f, ks, reverse=True)
    omega = jnp.concatenate([omega, omega_f[None]], axis=0)
    return rho, 0.5 * (omega + jnp.swapaxes(omega, 1, 2))
