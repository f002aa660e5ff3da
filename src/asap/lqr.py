"""The linear-quadratic regulator of a model's linearisation at a set point.

A short horizon sees little of what happens after it; the terminal cost ``m`` of (3) is
where the rest goes. Near a set point ``(x_r, u_r)`` the cost-to-go of the infinite
horizon is, to second order, ``1/2 e^T P e`` with ``P`` the solution of the continuous
algebraic Riccati equation of the linearisation ``A = df/dx``, ``B = df/du``:

    A^T P + P A - P B R^-1 B^T P + Q = 0,     K = R^-1 B^T P,

so ``P`` is the terminal weight that makes a short-horizon controller act as if it saw
the whole future near the set point, and ``u = u_r - K (x - x_r)`` the feedback that
stabilises it there (the LQR). [`lqr`][asap.lqr.lqr] computes both;
``QuadraticTrackingCost(Q, lqr(...).P, reference)`` uses ``P`` as the terminal weight.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from asap._validation import as_symmetric, as_vector
from asap.system import System


class Linearisation(NamedTuple):
    """``xdot ~ f(x_r, u_r) + A (x - x_r) + B (u - u_r)`` at a point."""

    A: np.ndarray  # (n, n) df/dx
    B: np.ndarray  # (n, m) df/du
    rate: np.ndarray  # (n,) f(x_r, u_r): zero at an equilibrium


class LQR(NamedTuple):
    """The regulator of a linearisation: the Riccati solution ``P`` (a terminal weight)
    and the gain ``K`` of ``u = u_r - K (x - x_r)``."""

    P: np.ndarray  # (n, n) symmetric positive semidefinite
    K: np.ndarray  # (m, n)
    A: np.ndarray
    B: np.ndarray


def linearise(system: System, x, u, theta=None) -> Linearisation:
    """``A = df/dx`` and ``B = df/du = h(x)`` at ``(x, u)``, by automatic differentiation.

    Parameters
    ----------
    system:
        The model.
    x, u:
        The point, ``(n,)`` and ``(m,)``.
    theta:
        The model's parameters (default its own).
    """
    x = jnp.asarray(as_vector("x", x, system.n_states))
    u = jnp.asarray(as_vector("u", u, system.n_inputs))
    theta = jnp.asarray(system.params if theta is None else as_vector(
        "theta", theta, system.n_params))
    A, B = jax.jacfwd(system.f, argnums=(0, 1))(x, u, theta)
    return Linearisation(np.asarray(A), np.asarray(B), np.asarray(system.f(x, u, theta)))


def lqr(
    system: System,
    Q,
    R,
    x_ref,
    u_ref,
    theta=None,
    *,
    equilibrium_tolerance: float = 1e-8,
) -> LQR:
    """The LQR of ``system`` linearised at the set point ``(x_ref, u_ref)``.

    Parameters
    ----------
    system:
        The model.
    Q, R:
        The state and input weights of the regulator, ``(n, n)`` positive semidefinite
        and ``(m, m)`` positive definite (vectors are diagonals). Use the running cost's
        ``Q`` for a terminal weight consistent with it; note the factor 1/2 of asap's
        costs multiplies both sides of the Riccati equation alike.
    x_ref, u_ref:
        The set point: an equilibrium, ``f(x_ref, u_ref) = 0``.
    theta:
        The model's parameters (default its own).

    Other Parameters
    ----------------
    equilibrium_tolerance:
        How far from zero ``f(x_ref, u_ref)`` may be, relative to the largest of
        ``|x_ref|`` and 1 (a set point that is not an equilibrium has no regulator).

    Raises
    ------
    ValueError
        If the set point is not an equilibrium, the weights are not what they must be,
        or the linearisation cannot be stabilised (no stabilising Riccati solution).
    """
    lin = linearise(system, x_ref, u_ref, theta)
    n, m = system.n_states, system.n_inputs
    Qm = as_symmetric("Q", Q, n, definite=False)
    Rm = as_symmetric("R", R, m, definite=True)
    scale = max(1.0, float(np.max(np.abs(np.asarray(x_ref, dtype=float)))))
    if float(np.max(np.abs(lin.rate))) > equilibrium_tolerance * scale:
        raise ValueError(
            f"(x_ref, u_ref) is not an equilibrium of '{system.name}': f(x_ref, u_ref) = "
            f"{lin.rate.tolist()}; the regulator needs a point where the model rests"
        )
    try:
        P = scipy.linalg.solve_continuous_are(lin.A, lin.B, Qm, Rm)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(
            f"no stabilising LQR for '{system.name}' at this set point (is (A, B) "
            f"stabilisable and (A, Q) detectable?): {exc}"
        ) from exc
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(Rm, lin.B.T @ P)
    closed = np.linalg.eigvals(lin.A - lin.B @ K)
    if not np.all(closed.real < 0):
        raise ValueError(
            f"the Riccati solution for '{system.name}' does not stabilise the "
            f"linearisation (closed-loop eigenvalues {closed.tolist()})"
        )
    return LQR(P=P, K=K, A=lin.A, B=lin.B)
