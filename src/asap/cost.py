"""Costs of eq. (3): ``J = int l(x, u, t) dt + m(x(t_f))``.

A cost is a pair of plain JAX functions. The running cost may depend on the control
(``running(x, u, t)``, a reward's ``u^2`` term) or not (``running(x, t)``, the paper's
form). [`QuadraticTrackingCost`][asap.cost.QuadraticTrackingCost] is the tracking cost of
the paper's studies, ``l = 1/2 e^T Q e``, ``m = 1/2 e^T P e`` with ``e = x - x_d(t)``
(angles optionally wrapped to (-pi, pi]), plus an optional control term
``1/2 (u - u_d)^T W (u - u_d)``.

The control term changes the mode insertion gradient and Hessian, (6) and (8), and the
action (10); [`asap.insertion`][asap.insertion] derives the terms it adds. A cost that
does not read the control adds none of them (its programs are the paper's).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_symmetric

RunningCost = Callable[..., jax.Array]  # (x, t) -> l, or (x, u, t) -> l
TerminalCost = Callable[[jax.Array, jax.Array], jax.Array]


def reads_control(running: Callable) -> bool:
    """Whether a running cost is written ``running(x, u, t)`` (three positional
    parameters) rather than ``running(x, t)``.

    Raises
    ------
    TypeError
        For a signature with neither two nor three positional parameters.
    """
    try:
        params = inspect.signature(running).parameters.values()
    except (TypeError, ValueError):  # a builtin or C function: take the paper's form
        return False
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required = [p for p in positional if p.default is p.empty]
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        return False
    if len(required) == 3 or (len(required) < 3 <= len(positional)):
        return True
    if len(required) == 2 or len(positional) == 2:
        return False
    raise TypeError(
        "running must be running(x, t) or running(x, u, t), got a function of "
        f"{len(positional)} positional argument(s)"
    )


def as_signal(name: str, value, size: int) -> Callable[[jax.Array], jax.Array]:
    """``value`` as a function of time returning ``(size,)``: a constant vector, a
    function, or ``None`` for zero."""
    if value is None:
        value = np.zeros(size)
    if callable(value):
        fn = value
    else:
        try:
            const = jnp.asarray(np.broadcast_to(np.asarray(value, dtype=np.float64), (size,)))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a function of t or hold {size} numbers, "
                             f"got {value!r}") from exc

        def fn(t, _c=const):
            return _c

    v = fn(jnp.asarray(0.0))
    if jnp.shape(v) != (size,):
        raise ValueError(f"{name}(t) must return shape ({size},), got {jnp.shape(v)}")
    if not bool(jnp.all(jnp.isfinite(v))):
        raise ValueError(f"{name}(0) must be finite, got {np.asarray(v)}")
    return fn


def _is_diagonal(W: np.ndarray) -> bool:
    return bool(np.array_equal(W, np.diag(np.diag(W))))


class CostWeights(NamedTuple):
    """A quadratic cost's weights as its forms use them: the running and terminal state
    weights (their diagonals where diagonal) and the control weight (or ``None``)."""

    Q: jax.Array
    P: jax.Array
    W: jax.Array | None


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap an angle to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


@dataclass(frozen=True, eq=False)
class Cost:
    """A general cost: ``running(x, t) -> l`` (or ``running(x, u, t) -> l``) and
    ``terminal(x, t) -> m``, eq. (3).

    ``terminal`` defaults to zero. Both must be scalar, twice differentiable JAX
    functions (second-order SAC uses their Hessians, eq. (9)). A running cost that reads
    the control must be twice differentiable in it too; second-order SAC's action (10)
    is then exact where it is quadratic in ``u`` (a Newton step on it elsewhere).
    """

    running: RunningCost
    terminal: TerminalCost | None = None

    def __post_init__(self) -> None:
        if not callable(self.running):
            raise TypeError("running must be callable l(x, t) or l(x, u, t)")
        if self.terminal is not None and not callable(self.terminal):
            raise TypeError("terminal must be callable m(x, t) or None")
        object.__setattr__(self, "_reads_control", reads_control(self.running))

    @property
    def depends_on_control(self) -> bool:
        """Whether the running cost reads the control (``running(x, u, t)``)."""
        return bool(self._reads_control)

    def running_cost(self, x: jax.Array, t: jax.Array, u: jax.Array | None = None) -> jax.Array:
        """``l(x, u, t)``: the running cost at a state, a time and a control.

        ``u`` may be left out for a cost that does not read it.
        """
        if self._reads_control:
            if u is None:
                raise TypeError(
                    "this running cost reads the control: call running_cost(x, t, u)"
                )
            return self.running(x, u, t)
        return self.running(x, t)

    def terminal_cost(self, x: jax.Array, t: jax.Array) -> jax.Array:
        if self.terminal is None:
            return jnp.zeros((), dtype=x.dtype)
        return self.terminal(x, t)

    def reference(self, t: jax.Array) -> jax.Array | None:  # pragma: no cover - overridden
        return None

    def weights(self):
        """The cost's numeric weights as a pytree of arrays, which a controller carries in
        its state so that changing them compiles nothing (none for a general cost)."""
        return None

    def with_weights(self, weights) -> Cost:
        """The same cost with ``weights`` (as [`weights`][asap.cost.Cost.weights] gives
        them; traced values allowed, nothing is checked)."""
        return self

    def observe(self, weights, t: jax.Array, x: jax.Array):
        """The weights after the state ``x`` measured at time ``t`` (pure, jittable).

        A controller calls it once per cycle, before it plans. A cost whose reference
        follows a measured signal, such as a vehicle's filtered sideslip, keeps that
        signal in its weights and updates it here, so that it travels with the
        controller's state and a new measurement compiles nothing. By default the
        weights are left as they are.
        """
        return weights

    def check(self, n_states: int, n_inputs: int | None = None) -> None:
        """Check that the cost maps an ``(n,)`` state, a time (and an ``(m,)`` control, if
        it reads one) to a floating-point scalar."""
        x = jnp.zeros(n_states)
        u = None if n_inputs is None else jnp.zeros(n_inputs)
        if self._reads_control and u is None:
            raise TypeError("this running cost reads the control: give n_inputs to check it")

        def running(xx, tt):
            return self.running_cost(xx, tt, u)

        signature = "(x, u, t)" if self._reads_control else "(x, t)"
        for label, fn, args in (("running", running, signature),
                                ("terminal", self.terminal_cost, "(x, t)")):
            try:
                val = fn(x, jnp.asarray(0.0))
            except Exception as exc:  # noqa: BLE001 - re-raised with context
                shapes = f"x of shape ({n_states},)" + (
                    f", u of shape ({n_inputs},)" if label == "running" and u is not None else ""
                )
                raise TypeError(f"cost.{label}{args} failed on {shapes}: {exc}") from exc
            if jnp.shape(val) != ():
                raise ValueError(f"cost.{label}{args} must return a scalar, got {jnp.shape(val)}")
            if not jnp.issubdtype(jnp.asarray(val).dtype, jnp.floating):
                raise TypeError(
                    f"cost.{label}{args} must return a floating-point scalar, got "
                    f"{jnp.asarray(val).dtype}"
                )



class QuadraticTrackingCost(Cost):
    """``l = 1/2 e^T Q e [+ 1/2 (u - u_d)^T W (u - u_d)]``, ``m = 1/2 e^T P e``,
    ``e = x - reference(t)``.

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

    Other Parameters
    ----------------
    control_weight:
        ``W``, symmetric positive semidefinite ``(m, m)`` (a vector is a diagonal): a
        running cost on the control, such as a reward's ``u^2`` term. ``None`` (default):
        the paper's cost, which does not read the control (SAC's ``R`` then weighs the
        action alone).
    control_reference:
        ``u_d``: the control the weight pulls toward, a vector or a function of ``t``
        (e.g. a hover thrust); default zero.
    """

    def __init__(
        self,
        Q,
        P,
        reference: Callable[[jax.Array], jax.Array] | Sequence[float] | np.ndarray,
        *,
        angle_states: Sequence[int] = (),
        control_weight=None,
        control_reference: Callable[[jax.Array], jax.Array] | Sequence[float] | None = None,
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
        self.control_weight = None
        self.n_inputs = None
        self._control_reference = None
        W = None
        if control_weight is None:
            if control_reference is not None:
                raise ValueError("control_reference needs a control_weight")
        else:
            try:
                Wv = np.asarray(control_weight, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise TypeError(
                    f"control_weight must be numbers, got {control_weight!r}"
                ) from exc
            m = Wv.shape[0] if Wv.ndim >= 1 else 1
            W = as_symmetric("control_weight", Wv, m, definite=False)
            self.control_weight = W
            self.n_inputs = m
            self._control_reference = as_signal("control_reference", control_reference, m)
        # a diagonal weight is applied elementwise: on the CPU a matrix product inside
        # the prediction loop is a separate kernel that breaks fusion of the RK4 stages,
        # and that alone made up much of a cycle's time
        self._diagonal = (_is_diagonal(Qm), _is_diagonal(Pm))
        self._install(self._compact(Qm, Pm, W))

    def _compact(self, Q: np.ndarray, P: np.ndarray, W: np.ndarray | None) -> CostWeights:
        """The weights as the forms use them: diagonals where the weight is diagonal."""
        q = np.diag(Q) if self._diagonal[0] else Q
        p = np.diag(P) if self._diagonal[1] else P
        return CostWeights(jnp.asarray(q), jnp.asarray(p), None if W is None else jnp.asarray(W))

    def _install(self, weights: CostWeights) -> None:
        """Set the running and terminal functions of ``weights``."""
        state_part = self._quadratic_form(weights.Q, self._diagonal[0])
        terminal = self._quadratic_form(weights.P, self._diagonal[1])
        if weights.W is None:
            running = state_part
        else:
            u_d, weight = self._control_reference, weights.W

            def running(x, u, t):
                du = u - u_d(t)
                return state_part(x, t) + 0.5 * du @ weight @ du

        object.__setattr__(self, "running", running)
        object.__setattr__(self, "terminal", terminal)
        object.__setattr__(self, "_reads_control", weights.W is not None)
        object.__setattr__(self, "_weights", weights)

    def _quadratic_form(self, w: jax.Array, diagonal: bool):
        """``(x, t) -> 1/2 e^T W e`` for ``W = diag(w)`` or ``W = w``."""
        if diagonal:

            def form(x, t):
                e = self.error(x, t)
                return 0.5 * jnp.sum(w * e * e)

        else:

            def form(x, t):
                e = self.error(x, t)
                return 0.5 * e @ w @ e

        return form

    def weights(self) -> CostWeights:
        """``(Q, P, W)`` as the cost uses them (diagonals where diagonal)."""
        return self._weights

    def with_weights(self, weights: CostWeights) -> QuadraticTrackingCost:
        copy = object.__new__(type(self))
        copy.__dict__.update(self.__dict__)
        copy._install(weights)
        return copy

    def replace_weights(self, Q=None, P=None, control_weight=None) -> QuadraticTrackingCost:
        """A copy with other weights and the same structure (a diagonal stays diagonal,
        a control weight stays one), so that a controller takes it without compiling.

        Raises
        ------
        ValueError
            For a weight that is not symmetric positive semidefinite, or that would
            change the structure (a full matrix for a diagonal one, a control weight
            where there was none): that needs a new cost.
        """
        n = self.n_states
        Qm = self.Q if Q is None else as_symmetric("Q", Q, n, definite=False)
        Pm = self.P if P is None else as_symmetric("P", P, n, definite=False)
        for name, new, diagonal in (("Q", Qm, self._diagonal[0]), ("P", Pm, self._diagonal[1])):
            if diagonal and not _is_diagonal(new):
                raise ValueError(f"{name} was diagonal: a full {name} needs a new cost")
        W = self.control_weight
        if control_weight is not None:
            if W is None:
                raise ValueError("the cost has no control weight: give one to a new cost")
            W = as_symmetric("control_weight", control_weight, self.n_inputs, definite=False)
        copy = object.__new__(type(self))
        copy.__dict__.update(self.__dict__)
        copy.Q, copy.P, copy.control_weight = Qm, Pm, W
        copy._install(copy._compact(Qm, Pm, W))
        return copy

    def reference(self, t: jax.Array) -> jax.Array:
        """The desired state ``x_d(t)``."""
        return self._reference(t)

    def error(self, x: jax.Array, t: jax.Array) -> jax.Array:
        """The tracking error ``x - x_d(t)``, angles wrapped."""
        e = x - self._reference(t)
        if self.angle_states:
            e = jnp.where(self._angle_mask, wrap_angle(e), e)
        return e
