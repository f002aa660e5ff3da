"""Output-error fit of the fish's velocity equations (33)-(35) to whole runs.

Every run of a [`RunBatch`][asap.identification.fish_data.RunBatch] is simulated under its
constant virtual inputs (fixed-step RK4 at the sample step, ``lax.scan``, vmapped over
runs, compiled once: [`OutputErrorProblem`][asap.identification.output_error.OutputErrorProblem]),
and the parameters minimise the squared simulation error of ``(v1, v2, omega)``, each channel scaled
by its pooled standard deviation.
[`levenberg_marquardt`][asap.identification.output_error.levenberg_marquardt]
solves that problem on normal equations built in JAX by forward-mode differentiation through the
simulation. It can also estimate each run's initial state as nuisance parameters, eliminated run by
run (Schur complement), which a dense `scipy.optimize.least_squares` Jacobian (27000 x 170)
could not afford. Bounds come from a change of variables
([`to_bounded`][asap.identification.output_error.to_bounded]).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from asap.identification.fish_data import RunBatch
from asap.identification.structures import Structure
from asap.integrators import integrate
from asap.models.robotic_fish import OMEGA_A_DATA, fish_velocity_field, virtual_inputs


def velocity_field(
    v: jax.Array, w: jax.Array, theta: jax.Array, d_yaw: jax.Array, omega_a: float
) -> jax.Array:
    """``(v1, v2, omega)dot`` of (33)-(35), plus ``-d_yaw omega`` in (35).

    Parameters
    ----------
    v:
        Velocities ``(v1, v2, omega)``.
    w:
        Virtual inputs ``(w1, w2)``.
    theta:
        The eleven lumps (36)-(38).
    d_yaw:
        Linear yaw damping (0 in the paper's model).
    omega_a:
        Flapping frequency (rad/s).

    Returns
    -------
    jax.Array
        ``(3,)`` time derivatives.
    """
    vdot = fish_velocity_field(v, w, theta, omega_a)
    return vdot.at[2].add(-d_yaw * v[2])


def simulate_velocities(
    theta: jax.Array,
    v0: jax.Array,
    w: jax.Array,
    dt: float,
    steps: int,
    omega_a: float = OMEGA_A_DATA,
    d_yaw: float | jax.Array = 0.0,
) -> jax.Array:
    """RK4 simulation of (33)-(35) under constant virtual inputs.

    Parameters
    ----------
    theta:
        The eleven lumps (36)-(38).
    v0:
        Initial velocities ``(v1, v2, omega)``.
    w:
        Constant virtual inputs ``(w1, w2)``.
    dt:
        Step (s).
    steps:
        Number of steps.
    omega_a:
        Flapping frequency (rad/s).
    d_yaw:
        Linear yaw damping ([`velocity_field`][asap.identification.output_error.velocity_field]).

    Returns
    -------
    jax.Array
        ``(steps + 1, 3)`` velocities from ``v0``.
    """
    d_yaw = jnp.asarray(d_yaw, dtype=jnp.float64)

    def field_(v, _t):
        return velocity_field(v, w, theta, d_yaw, omega_a)

    return integrate(field_, jnp.asarray(v0), 0.0, dt, steps)


def to_bounded(u: jax.Array, lower: np.ndarray, upper: np.ndarray) -> jax.Array:
    """Map unbounded ``u`` into the box ``[lower, upper]``.

    ``lo + exp(u)`` where only the lower bound is finite, ``hi - exp(-u)`` where only the
    upper, ``lo + (hi - lo) sigmoid(u)`` where both, ``u`` where neither: which form
    applies is fixed by the bounds, so the map is smooth in ``u``.

    Parameters
    ----------
    u:
        Unbounded coordinates.
    lower, upper:
        The bounds, ``-inf``/``inf`` where absent.

    Returns
    -------
    jax.Array
        The bounded values ``q``.
    """
    u = jnp.asarray(u)
    lo_f, hi_f = np.isfinite(lower), np.isfinite(upper)
    lo = jnp.asarray(np.where(lo_f, lower, 0.0))
    hi = jnp.asarray(np.where(hi_f, upper, 0.0))
    both = jnp.asarray(lo_f & hi_f)
    only_lo = jnp.asarray(lo_f & ~hi_f)
    only_hi = jnp.asarray(~lo_f & hi_f)
    return jnp.where(
        both,
        lo + (hi - lo) * jax.nn.sigmoid(u),
        jnp.where(only_lo, lo + jnp.exp(u), jnp.where(only_hi, hi - jnp.exp(-u), u)),
    )


def to_unbounded(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Inverse of [`to_bounded`][asap.identification.output_error.to_bounded]; ``q`` is first moved
    strictly inside the box.

    Parameters
    ----------
    q:
        Values within (or on) the bounds.
    lower, upper:
        The bounds, ``-inf``/``inf`` where absent.

    Returns
    -------
    numpy.ndarray
        ``u`` with ``to_bounded(u) = q`` (``q`` moved inside by ``1e-6`` of the box
        width where it lies on a bound).
    """
    q = np.asarray(q, dtype=np.float64)
    lo_f, hi_f = np.isfinite(lower), np.isfinite(upper)
    width = np.where(lo_f & hi_f, upper - lower, 1.0)
    margin = 1e-6 * np.where(np.isfinite(width), width, 1.0)
    q = np.where(lo_f, np.maximum(q, np.where(lo_f, lower, 0.0) + margin), q)
    q = np.where(hi_f, np.minimum(q, np.where(hi_f, upper, 0.0) - margin), q)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = (q - lower) / width
        u_both = np.log(frac) - np.log1p(-frac)
        u_lo = np.log(q - lower)
        u_hi = -np.log(upper - q)
    return np.where(lo_f & hi_f, u_both, np.where(lo_f, u_lo, np.where(hi_f, u_hi, q)))


@dataclass(frozen=True)
class FitResult:
    """Outcome of one output-error fit.

    Attributes
    ----------
    q:
        The structure's free values (bounded).
    u:
        Their unbounded coordinates ([`to_bounded`][asap.identification.output_error.to_bounded]).
    x0:
        The runs' initial states, ``(R, 3)`` (estimated or as given).
    cost:
        Sum of the squared scaled residuals.
    steps:
        Levenberg-Marquardt steps taken.
    """

    q: np.ndarray
    u: np.ndarray
    x0: np.ndarray
    cost: float
    steps: int


class OutputErrorProblem:
    """The output-error problem of one batch of runs, compiled once.

    One instance serves every structure and fold: the functions work on the raw
    parameter vector ``p`` (`N_RAW`), structures compose their map ``u -> p`` by the chain rule on
    the small normal-equation matrices (`maps`), per-run weights select the runs of a fold without
    recompiling, and the initial states ``x0 (R, 3)`` are arguments, estimated or given.
    Residuals are against the raw measurement, each channel divided by ``scale``.

    Parameters
    ----------
    batch:
        The runs.
    omega_a:
        Flapping frequency of the runs (rad/s).
    scale:
        ``(3,)`` channel scales (the pooled standard deviations of the fit set).

    Attributes
    ----------
    batch:
        The runs.
    simulate:
        ``(p, x0) -> (R, N, 3)``: every run simulated from ``x0``.
    cost:
        ``(p, x0, weights) -> scalar``: the weighted sum of squared scaled residuals
        (``inf`` where a weighted run's simulation is not finite).
    normal_equations:
        ``(p, x0, weights, with_x0) -> (A, B, D, g_p, g_x, c)``: the Gauss-Newton
        blocks of the parameters (``A (13, 13)``, ``g_p``), of each run's initial
        state (``D (R, 3, 3)``, ``g_x (R, 3)``) and their coupling (``B (R, 13, 3)``),
        and the cost ``c``; ``with_x0`` (static) false leaves the state blocks zero.
    estimate_x0:
        ``(p, x0, window, channels) -> x0``: each run's initial state by a damped
        Gauss-Newton of 12 steps with step acceptance, the parameters held, on the
        samples where ``window`` is true, only the ``channels`` set to 1 moving.
    """

    def __init__(self, batch: RunBatch, omega_a: float, scale: np.ndarray) -> None:
        self.batch = batch
        self._maps: dict[str, tuple] = {}
        steps = batch.steps
        dt = batch.dt
        amplitude = jnp.deg2rad(jnp.asarray([r.amplitude_deg for r in batch.runs]))
        bias = jnp.deg2rad(jnp.asarray([r.bias_deg for r in batch.runs]))
        # fitted against the raw measurement: against the low-passed one the figures
        # moved by less than 0.003
        measured = jnp.asarray(batch.measured)
        inv_scale = jnp.asarray(1.0 / scale)
        mask = jnp.asarray(batch.mask > 0)

        def sim_one(p, v0, amp, b):
            w = virtual_inputs(amp, b + p[12])
            return simulate_velocities(p[:11], v0, w, dt, steps, omega_a, p[11])

        def sim_all(p, x0):
            return jax.vmap(sim_one, in_axes=(None, 0, 0, 0))(p, x0, amplitude, bias)

        def run_residual(p, v0, amp, b, y, keep):
            # where, not a product: a diverging simulation of a held-out run must not
            # turn its zero-weighted residuals into NaN
            err = (sim_one(p, v0, amp, b) - y) * inv_scale
            return jnp.where(keep[:, None], err, 0.0).reshape(-1)

        def cost(p, x0, weights):
            r = jax.vmap(run_residual, in_axes=(None, 0, 0, 0, 0, 0))(
                p, x0, amplitude, bias, measured, mask & (weights[:, None] > 0)
            )
            total = jnp.sum(weights * jnp.sum(r * r, axis=1))
            return jnp.where(jnp.isfinite(total), total, jnp.inf)

        def normal_equations(p, x0, weights, with_x0):
            def one(v0, amp, b, y, keep, wt):
                def res(pp, vv):
                    return run_residual(pp, vv, amp, b, y, keep) * jnp.sqrt(wt)

                r = res(p, v0)
                if with_x0:
                    jp, jx = jax.jacfwd(res, argnums=(0, 1))(p, v0)
                else:  # 13 tangents instead of 16 when the initial states are held
                    jp, jx = jax.jacfwd(res)(p, v0), jnp.zeros((r.size, 3))
                return jp.T @ jp, jp.T @ jx, jx.T @ jx, jp.T @ r, jx.T @ r, r @ r

            a, b_, d, gp, gx, c = jax.vmap(one)(
                x0, amplitude, bias, measured, mask & (weights[:, None] > 0), weights
            )
            return a.sum(0), b_, d, gp.sum(0), gx, c.sum()

        def estimate_x0(p, x0, window, channels):
            hold = jnp.diag(1.0 - channels)

            def one(v0, amp, b, y, keep):
                def res(v):
                    return run_residual(p, v, amp, b, y, keep)

                def c(v):
                    r = res(v)
                    return jnp.where(jnp.all(jnp.isfinite(r)), r @ r, jnp.inf)

                def body(_, carry):
                    v, cv, mu = carry
                    jac = jax.jacfwd(res)(v) * channels
                    g = jac.T @ jac + hold
                    damp = mu * (jnp.diag(jnp.diag(g)) + 1e-12 * jnp.eye(3))
                    trial = v + jnp.linalg.solve(g + damp, -jac.T @ res(v))
                    ct = c(trial)
                    ok = ct < cv
                    return (jnp.where(ok, trial, v), jnp.where(ok, ct, cv),
                            jnp.where(ok, mu * 0.3, mu * 10.0))  # fmt: skip

                return jax.lax.fori_loop(0, 12, body, (v0, c(v0), 1e-3))[0]

            return jax.vmap(one)(x0, amplitude, bias, measured, mask & window)

        self.simulate = jax.jit(sim_all)
        self.cost = jax.jit(cost)
        self.normal_equations = jax.jit(normal_equations, static_argnums=3)
        self.estimate_x0 = jax.jit(estimate_x0)

    def window(self, seconds: float) -> jax.Array:
        """``(R, N)`` mask of each run's first ``seconds`` (at least 5 samples)."""
        n = max(5, int(round(seconds / self.batch.dt)) + 1)
        return jnp.asarray(np.arange(self.batch.measured.shape[1])[None, :] < n).repeat(
            len(self.batch.runs), axis=0
        )

    def maps(
        self, structure: Structure
    ) -> tuple[Callable[[jax.Array], jax.Array], Callable[[jax.Array], jax.Array]]:
        """Compiled ``u -> p`` and its Jacobian, once per structure (folds reuse them).

        ``u`` is the unbounded coordinate of
        [`to_bounded`][asap.identification.output_error.to_bounded]: the fits run in it.
        """
        if structure.name not in self._maps:
            lo, hi = structure.lower, structure.upper

            def to_p(u):
                return structure.to_raw(to_bounded(u, lo, hi))

            self._maps[structure.name] = (jax.jit(to_p), jax.jit(jax.jacfwd(to_p)))
        return self._maps[structure.name]


def levenberg_marquardt(
    problem: OutputErrorProblem,
    structure: Structure,
    u0: np.ndarray,
    x0: np.ndarray,
    weights: np.ndarray,
    *,
    max_iter: int = 100,
    tol: float = 1e-10,
    fit_x0: Sequence[bool] | bool = False,
) -> FitResult:
    """Fit ``structure`` to the weighted runs of ``problem`` by Levenberg-Marquardt.

    The unknowns are the structure's unbounded ``u`` and, with ``fit_x0``, the chosen
    channels of every weighted run's initial state. The initial states are nuisance
    parameters (3 per run): the normal equations are block-arrow shaped, and the
    initial-state blocks are eliminated run by run (Schur complement), so a step costs
    one forward-mode Jacobian pass through the vmapped simulation and a ``k x k``
    solve, not a factorisation of the dense ``27000 x (k + 3 R)`` Jacobian. Marquardt's
    diagonal scaling; a step is kept when it lowers the cost (the damping then shrinks
    by 3, else grows by 4).

    Parameters
    ----------
    problem:
        The compiled simulations and normal equations of the runs.
    structure:
        The model structure whose free values are fitted.
    u0:
        Start, in the unbounded coordinates
        ([`to_unbounded`][asap.identification.output_error.to_unbounded]).
    x0:
        Initial states of the runs, ``(R, 3)``: the start where estimated, else held.
    weights:
        ``(R,)`` run weights; 0 leaves a run out (a held-out fold).
    max_iter:
        Most steps, accepted or not.
    tol:
        Stop when an accepted step lowers the cost by less than ``tol`` (relative).
    fit_x0:
        Which of ``(v1, v2, omega)`` in the initial states to estimate (one flag for
        all three, or three).

    Returns
    -------
    FitResult

    Raises
    ------
    FloatingPointError
        The start simulates to non-finite values.
    """
    to_p, dp_du = problem.maps(structure)
    w = jnp.asarray(weights, dtype=jnp.float64)
    active = np.asarray(weights) > 0
    u = np.asarray(u0, dtype=np.float64)
    x = np.asarray(x0, dtype=np.float64)
    lam = 1e-3
    iters = 0

    free = np.broadcast_to(np.asarray(fit_x0, dtype=bool), (3,))
    fixed = np.nonzero(~free)[0]

    def blocks(u, x):
        a, b, d, gp, gx, c = problem.normal_equations(
            to_p(jnp.asarray(u)), jnp.asarray(x), w, bool(free.any())
        )
        jac = np.asarray(dp_du(jnp.asarray(u)))  # (13, k)
        return (jac.T @ np.asarray(a) @ jac, np.einsum("pk,rpj->rkj", jac, np.asarray(b)),
                np.asarray(d), jac.T @ np.asarray(gp), np.asarray(gx), float(c))  # fmt: skip

    def blocks_fixed(u, x):
        # a held initial-state channel: no coupling, no gradient, unit curvature
        a, b, d, gu, gx, c = (np.array(v) for v in blocks(u, x))
        c = float(c)
        b[..., fixed] = 0.0
        d[:, fixed, :] = 0.0
        d[:, :, fixed] = 0.0
        d[:, fixed, fixed] = 1.0
        gx[:, fixed] = 0.0
        return a, b, d, gu, gx, c

    a, b, d, gu, gx, cost = blocks_fixed(u, x)
    if not np.isfinite(cost):
        raise FloatingPointError(f"{structure.name}: the start simulates to non-finite values")
    while iters < max_iter:
        iters += 1
        a_d = a + lam * np.diag(np.diag(a) + 1e-12)
        if free.any():
            eye = np.eye(3)[None]
            d_d = d + lam * (np.eye(3) * np.diagonal(d, axis1=1, axis2=2)[:, None, :]
                             + 1e-12 * eye)  # fmt: skip
            d_d = np.where(active[:, None, None], d_d, eye)  # held-out runs: no step
            d_inv_bt = np.linalg.solve(d_d, np.transpose(b, (0, 2, 1)))  # (R, 3, k)
            d_inv_gx = np.linalg.solve(d_d, gx[..., None])[..., 0]  # (R, 3)
            schur = a_d - np.einsum("rkj,rjl->kl", b, d_inv_bt)
            rhs = gu - np.einsum("rkj,rj->k", b, d_inv_gx)
            du = np.linalg.solve(schur, -rhs)
            dx = -(d_inv_gx + np.einsum("rjk,k->rj", d_inv_bt, du))
            dx = np.where(active[:, None], dx, 0.0)
        else:
            du = np.linalg.solve(a_d, -gu)
            dx = np.zeros_like(x)
        u_t, x_t = u + du, x + dx
        c_t = float(problem.cost(to_p(jnp.asarray(u_t)), jnp.asarray(x_t), w))
        if c_t < cost:
            gain = (cost - c_t) / max(cost, 1e-300)
            u, x = u_t, x_t
            a, b, d, gu, gx, cost = blocks_fixed(u, x)
            lam = max(lam / 3.0, 1e-12)
            if gain < tol:
                break
        else:
            lam *= 4.0
            if lam > 1e12:
                break
    lo, hi = structure.lower, structure.upper
    return FitResult(
        q=np.asarray(to_bounded(jnp.asarray(u), lo, hi)),
        u=u,
        x0=x,
        cost=cost,
        steps=iters,
    )
