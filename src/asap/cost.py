"""Costs of eq. (3): ``J = int l(x, t) dt + m(x(t_f))``.

A cost is a pair of plain JAX functions. [`QuadraticTrackingCost`][asap.cost.QuadraticTrackingCost]
is the tracking cost of the paper's studies, ``l = 1/2 e^T Q e``, ``m = 1/2 e^T P e`` with
``e = x - x_d(t)`` (angles optionally wrapped to (-pi, pi]).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_symmetric

RunningCost = Callable[[jax.Array, jax.Array], jax.Array]
TerminalCost = Callable[[jax.Array, jax.Array], jax.Array]


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap an angle to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


@dataclass(frozen=True, eq=False)
class Cost:
    """A general cost: ``running(x, t) -> l`` and ``terminal(x, t) -> m``, eq. (3).

    ``terminal`` defaults to zero. Both must be scalar, twice differentiable JAX
    functions (second-order SAC uses their Hessians, eq. (9)).
    """

    running: RunningCost
    terminal: TerminalCost | None = None

    def __post_init__(self) -> None:
        if not callable(self.running):
            raise TypeError("running must be callable l(x, t)")
        if self.terminal is not None and not callable(self.terminal):
            raise TypeError("terminal must be callable m(x, t) or None")

    def running_cost(self, x: jax.Array, t: jax.Array) -> jax.Array:
        return self.running(x, t)

    def terminal_cost(self, x: jax.Array, t: jax.Array) -> jax.Array:
        if self.terminal is None:
            return jnp.zeros((), dtype=x.dtype)
        return self.terminal(x, t)

    def reference(self, t: jax.Array) -> jax.Array | None:  # pragma: no cover - overridden
        return None

    def check(self, n_states: int) -> None:
        """Check that the cost maps an ``(n,)`` state and a time to a floating-point scalar."""
        x = jnp.zeros(n_states)
        for label, fn in (("running", self.running_cost), ("terminal", self.terminal_cost)):
            try:
                val = fn(x, jnp.asarray(0.0))
            except Exception as exc:  # noqa: BLE001 - re-raised with context
                raise TypeError(
                    f"cost.{label}(x, t) failed on x of shape ({n_states},): {exc}"
                ) from exc
            if jnp.shape(val) != ():
                raise ValueError(f"cost.{label}(x, t) must return a scalar, got {jnp.shape(val)}")
            if not jnp.issubdtype(jnp.asarray(val).dtype, jnp.floating):
                raise TypeError(
                    f"cost.{label}(x, t) must return a floating-point scalar, got "
                    f"{jnp.asarray(val).dtype}"
                )



class QuadraticTrackingCost(Cost):
    """``l = 1/2 e^T Q e``, ``m = 1/2 e^T P e``, ``e = x - reference(t)``.

    Parameters
    ----------
    Q, P:
        Running and terminal weights, symmetric positive semidefinite ``(n, n)``
        (a vector is a diagonal). The paper writes the cost without the 1/2; the
        factor only rescales the weights against the control weight R of eq. (10).
    reference:
        ``reference(t) -> x_d`` ``(n,)``, a JAX function of the scalar time; a constant
        vector is accepted too.
    angle_states:
        Indices of states whose error is wrapped to (-pi, pi] (e.g. a pendulum angle).
    """

    def __init__(
        self,
        Q,
        P,
        reference: Callable[[jax.Array], jax.Array] | Sequence[float] | np.ndarray,
        *,
        angle_states: Sequence[int] = (),
    ) -> None:
        try:
            Qm = np.asarray(Q, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"Q must be a vector or matrix of numbers, got {Q!r}") from exc
        n = Qm.shape[0] if Qm.ndim >= 1 else None
        if not n:
            raise ValueError(f"Q must be a vector (diagonal) or an (n, n) matrix, got {Q!r}")
        Qm = as_symmetric("Q", Qm, n, definite=False)
        Pm = as_symmetric("P", P, n, definite=False)
        if not callable(reference):
            try:
                ref_const = jnp.asarray(np.asarray(reference, dtype=np.float64))
            except (TypeError, ValueError) as exc:
                raise TypeError(
                    f"reference must be a function of t or a vector of numbers, got "
                    f"{reference!r}"
                ) from exc
            if ref_const.shape != (n,):
                raise ValueError(f"reference must have shape ({n},), got {ref_const.shape}")

            def reference(t, _r=ref_const):
                return _r

        xd = reference(jnp.asarray(0.0))
        if jnp.shape(xd) != (n,):
            raise ValueError(f"reference(t) must return shape ({n},), got {jnp.shape(xd)}")
        if not bool(jnp.all(jnp.isfinite(xd))):
            raise ValueError(f"reference(0) must be finite, got {np.asarray(xd)}")
        angles = tuple(int(i) for i in angle_states)
        if any(i < 0 or i >= n for i in angles):
            raise ValueError(f"angle_states must be state indices in [0, {n}), got {angles}")
        self.Q = Qm
        self.P = Pm
        self.n_states = n
        self.angle_states = angles
        self._reference = reference
        mask = np.zeros(n, dtype=bool)
        mask[list(angles)] = True
        self._angle_mask = mask
        running = self._quadratic_form(Qm)
        terminal = self._quadratic_form(Pm)

        object.__setattr__(self, "running", running)
        object.__setattr__(self, "terminal", terminal)

    def _quadratic_form(self, W: np.ndarray):
        """``(x, t) -> 1/2 e^T W e``.

        A diagonal weight is applied elementwise: on the CPU a matrix product inside
        the prediction loop is a separate kernel that breaks fusion of the RK4 stages,
        and that alone made up much of a cycle's time.
        """
        if np.array_equal(W, np.diag(np.diag(W))):
            w = jnp.asarray(np.diag(W))

            def form(x, t):
                e = self.error(x, t)
                return 0.5 * jnp.sum(w * e * e)

        else:
            Wj = jnp.asarray(W)

            def form(x, t):
                e = self.error(x, t)
                return 0.5 * e @ Wj @ e

        return form

    def reference(self, t: jax.Array) -> jax.Array:
        """The desired state ``x_d(t)``."""
        return self._reference(t)

    def error(self, x: jax.Array, t: jax.Array) -> jax.Array:
        """The tracking error ``x - x_d(t)``, angles wrapped."""
        e = x - self._reference(t)
        if self.angle_states:
            e = jnp.where(self._angle_mask, wrap_angle(e), e)
        return e
