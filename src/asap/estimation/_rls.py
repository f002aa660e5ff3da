"""Recursive least squares for ``z = theta*^T phi``, eqs. (11)-(17).

Two estimators share one numerically careful update:

* [`DiscreteRLS`][asap.estimation._rls.DiscreteRLS], eqs. (15)-(17) in the stable form. As printed,
  (16) uses the *old* covariance, ``theta(k+1) = theta(k) + P(k) eps phi / m``; with the paper's
  ``P0 = 5e4 I`` or ``1e8 I`` that gain is enormous and the estimate diverges (see the
  reading notes, and the test that shows it). The minimiser of the recursive
  least-squares cost uses ``P(k+1)``, i.e.
  ``theta(k+1) = theta(k) + P(k) phi eps / (m + phi^T P(k) phi)``, which is what is
  implemented.
* [`ContinuousRLS`][asap.estimation._rls.ContinuousRLS], eqs. (12)-(14) normalised, ``Pdot = -P phi
  phi^T P / m^2``, ``thetadot = P eps phi / m^2`` ((13) as printed drops ``phi``), integrated
  **exactly** over one sample period with ``z`` and ``phi`` held: with ``phi`` constant,
  ``d(P^-1)/dt = phi phi^T / m^2`` and ``d(P^-1 theta)/dt = phi z / m^2`` are linear,
  so no Runge-Kutta error enters.

Both are the information-form recursion

    P(k+1)^-1 = lam P(k)^-1 + Phi^T C Phi,
    theta(k+1) = theta(k) + P(k) Phi^T (lam C^-1 + Phi P(k) Phi^T)^-1 eps,

with one weight ``c_j`` per observation (``1/m`` for (15)-(17), ``ts/m^2`` for the
integrated (12)-(13)) and a forgetting factor ``lam``. ``P`` is updated in Joseph form,
a sum of positive semidefinite terms, so it stays symmetric positive definite even with
``P0 = 1e8 I``, where the textbook subtraction loses definiteness to round-off.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._linalg import all_finite, congruence, matmul, matvec
from asap._validation import as_bounds, as_positive, as_symmetric

Normaliser = Callable[[jax.Array], jax.Array]


class RLSState(NamedTuple):
    """State of a recursive least-squares estimator (a pytree).

    Attributes
    ----------
    theta:
        The estimate, ``(p,)``.
    P:
        The covariance, ``(p, p)``, symmetric positive definite.
    eps:
        A priori prediction errors ``z - theta^T phi`` of the last update, eq. (14)/(17),
        ``(q,)`` (one per observation); NaN where the update was skipped.
    skipped:
        Whether the last update was skipped because its data (or its result) were not
        finite; ``theta`` and ``P`` then kept their values.
    count:
        Number of updates applied so far.
    resets:
        Number of times ``P`` was reset to ``p0``: its trace passed ``reset_trace``, or
        (with the anti-windup turned off) it stopped being positive definite.
    """

    theta: jax.Array
    P: jax.Array
    eps: jax.Array
    skipped: jax.Array
    count: jax.Array
    resets: jax.Array


def default_normaliser(phi: jax.Array) -> jax.Array:
    """``m = 1 + phi^T phi``: keeps ``phi / m`` bounded whatever ``phi`` does."""
    return 1.0 + jnp.sum(phi * phi)


def _optional_positive(name: str, value) -> float | None:
    return None if value is None else as_positive(name, value)


@dataclass(frozen=True, eq=False)
class _RLSBase:
    """Configuration shared by the RLS estimators (see
    [`DiscreteRLS`][asap.estimation._rls.DiscreteRLS])."""

    n_params: int
    _: KW_ONLY
    p0: float | np.ndarray = 1e4
    normaliser: Normaliser | float | None = None
    bounds: tuple | None = None
    dead_zone: float = 0.0
    max_eigenvalue: float | None = None
    min_eigenvalue: float | None = None
    reset_trace: float | None = None
    anti_windup: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        n = self.n_params
        if not isinstance(n, int | np.integer) or isinstance(n, bool) or n < 1:
            raise ValueError(f"n_params must be a positive integer, got {n!r}")
        set_(self, "n_params", int(n))
        set_(self, "p0", as_symmetric("p0", self.p0, int(n), definite=True))
        set_(self, "bounds", as_bounds("bounds", self.bounds, int(n)))
        set_(self, "dead_zone", as_positive("dead_zone", self.dead_zone, allow_zero=True))
        norm = self.normaliser
        if norm is not None and not callable(norm):
            set_(self, "normaliser", as_positive("normaliser", norm))
        hi = _optional_positive("max_eigenvalue", self.max_eigenvalue)
        lo = _optional_positive("min_eigenvalue", self.min_eigenvalue)
        if hi is not None and lo is not None and lo > hi:
            raise ValueError(f"min_eigenvalue ({lo}) must not exceed max_eigenvalue ({hi})")
        set_(self, "max_eigenvalue", hi)
        set_(self, "min_eigenvalue", lo)
        reset = _optional_positive("reset_trace", self.reset_trace)
        if reset is not None and reset <= np.trace(self.p0):
            raise ValueError(
                f"reset_trace ({reset}) must exceed trace(p0) = {np.trace(self.p0):.6g}, "
                "else every update resets the covariance"
            )
        set_(self, "reset_trace", reset)
        if not isinstance(self.anti_windup, bool | np.bool_):
            raise TypeError(f"anti_windup must be True or False, got {self.anti_windup!r}")

    def forgets(self) -> bool:
        """Whether old data are forgotten (a forgetting factor below 1, or a rate)."""
        return False

    def _default_anti_windup(self) -> None:
        """With forgetting, ``P`` grows without bound in every direction the data do not
        excite (by ``1 / lam`` per update), until it is no longer positive definite in
        floating point. Unless turned off, its eigenvalues are then kept at most
        ``p0``'s largest: the estimator is never less certain than at the start."""
        if self.forgets() and self.anti_windup and self.max_eigenvalue is None:
            top = float(np.linalg.eigvalsh(self.p0)[-1])
            if self.min_eigenvalue is not None:
                top = max(top, self.min_eigenvalue)
            object.__setattr__(self, "max_eigenvalue", top)

    def may_lose_definiteness(self) -> bool:
        """Whether ``P`` can wind up past what floating point holds (forgetting with
        no eigenvalue bound): then each update checks it and resets it to ``p0``."""
        return self.forgets() and self.max_eigenvalue is None

    # ------------------------------------------------------------------ public
    def init(self, theta0, n_obs: int = 1) -> RLSState:
        """Initial state: ``theta(0) = theta0``, ``P(0) = p0``, for ``n_obs`` observations
        per update (the number of stacked rows; 1 for a scalar ``z``)."""
        if not isinstance(n_obs, int | np.integer) or n_obs < 1:
            raise ValueError(f"n_obs must be a positive integer, got {n_obs!r}")
        theta0 = jnp.asarray(theta0, dtype=jnp.float64)
        if theta0.ndim == 0:
            theta0 = theta0.reshape(1)
        if theta0.shape != (self.n_params,):
            raise ValueError(f"theta0 must have shape ({self.n_params},), got {theta0.shape}")
        if not isinstance(theta0, jax.core.Tracer):  # checks need concrete values
            t = np.asarray(theta0)
            if not np.all(np.isfinite(t)):
                raise ValueError(f"theta0 must be finite, got {t}")
            lo, hi = self.bounds
            if np.any(t < lo) or np.any(t > hi):
                raise ValueError(f"theta0 {t} lies outside bounds ({lo}, {hi})")
        return RLSState(
            theta=theta0,
            P=jnp.asarray(self.p0),
            eps=jnp.zeros(int(n_obs)),
            skipped=jnp.asarray(False),
            count=jnp.asarray(0, dtype=jnp.int64),
            resets=jnp.asarray(0, dtype=jnp.int64),
        )

    def normalising_signal(self, phi: jax.Array) -> jax.Array:
        """``m`` for each observation, ``(q,)`` from ``phi`` ``(q, p)``."""
        if self.normaliser is None:
            return jax.vmap(default_normaliser)(phi)
        if callable(self.normaliser):
            return jax.vmap(lambda p: jnp.asarray(self.normaliser(p), dtype=jnp.float64))(phi)
        return jnp.full(phi.shape[0], self.normaliser)

    def update(self, state: RLSState, z: jax.Array, phi: jax.Array) -> RLSState:
        """One update with ``z`` ``()`` or ``(q,)`` and ``phi`` ``(p,)`` or ``(q, p)``.

        Pure and jittable. Non-finite data (or a non-finite result) leave ``theta`` and
        ``P`` unchanged and set ``skipped``.
        """
        q = state.eps.shape[0]
        z = jnp.asarray(z, dtype=jnp.float64).reshape(-1)
        phi = jnp.asarray(phi, dtype=jnp.float64)
        if phi.ndim == 1:
            phi = phi[None, :]
        if phi.shape != (q, self.n_params) or z.shape != (q,):
            raise ValueError(
                f"expected z of shape ({q},) and phi of shape ({q}, {self.n_params}) "
                f"(the state was made with n_obs={q}), got {z.shape} and {phi.shape}"
            )
        m = self.normalising_signal(phi)
        lo, hi = self.bounds
        theta, P, eps, ok, reset = self.update_arrays(
            state.theta, state.P, z, phi, m, jnp.asarray(self.p0), jnp.asarray(lo),
            jnp.asarray(hi), jnp.ones(self.n_params, dtype=bool),
        )
        return RLSState(
            theta=jnp.where(ok, theta, state.theta),
            P=jnp.where(ok, P, state.P),
            eps=jnp.where(ok, eps, jnp.nan),
            skipped=~ok,
            count=state.count + ok.astype(state.count.dtype),
            resets=state.resets + (ok & reset).astype(state.resets.dtype),
        )

    def update_arrays(self, theta, P, z, phi, m, p0, lower, upper, active):
        """The update on plain arrays: ``(theta, P, eps, ok, reset)``, not yet guarded by
        ``ok``; ``reset`` says that ``P`` was set back to ``p0``.

        ``p0``, ``lower`` and ``upper`` are this estimator's (or one group's restriction
        of them); ``active`` ``(p,)`` marks real parameters. Padded entries (``active``
        False, zero regressor, ``P`` block decoupled from the rest) stay untouched by
        the update and are left out of the trace that ``reset_trace`` tests, so that
        groups of different sizes can be stacked and updated in one ``vmap``.
        """
        weight, lam = self._information(m)
        eps = z - matvec(phi, theta)
        theta, P = _information_update(theta, P, eps, phi, weight, lam, self.dead_zone)
        P, reset = self._condition(P, p0, active)
        lo, hi = self.bounds
        if np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)):
            # Euclidean projection onto the box: the estimate never leaves it
            theta = jnp.clip(theta, lower, upper)
        ok = all_finite(z, phi, m, theta, P) & jnp.all(m > 0)
        return theta, P, eps, ok, reset

    def restrict(self, indices) -> _RLSBase:
        """The same configuration on a subset of the parameters (sub-block of ``p0``)."""
        idx = np.asarray(indices, dtype=int)
        lo, hi = self.bounds
        return replace(
            self, n_params=int(idx.size), p0=self.p0[np.ix_(idx, idx)], bounds=(lo[idx], hi[idx])
        )

    # ------------------------------------------------------------------ internals
    def _information(self, m: jax.Array) -> tuple[jax.Array, float]:
        raise NotImplementedError

    def _condition(
        self, P: jax.Array, p0: jax.Array, active: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Anti-windup: eigenvalue bounds, then a reset to ``p0`` above ``reset_trace``
        or, where ``P`` can wind up unbounded, once it is no longer positive definite.
        Returns ``(P, reset)``.

        The eigenvalue clip is a spectral function, so a decoupled padded block cannot
        affect the real one; the trace is taken over the ``active`` entries only.
        """
        reset = jnp.asarray(False)
        P = 0.5 * (P + P.T)
        if self.max_eigenvalue is not None or self.min_eigenvalue is not None:
            w, v = jnp.linalg.eigh(P)
            w = jnp.clip(
                w,
                self.min_eigenvalue if self.min_eigenvalue is not None else None,
                self.max_eigenvalue if self.max_eigenvalue is not None else None,
            )
            P = (v * w) @ v.T
            P = 0.5 * (P + P.T)
        if self.reset_trace is not None:
            trace = jnp.sum(jnp.where(active, jnp.diagonal(P), 0.0))
            reset = trace > self.reset_trace
        if self.may_lose_definiteness():
            w = jnp.linalg.eigvalsh(P)
            scale = jnp.max(jnp.abs(w))
            lost = ~(jnp.all(jnp.isfinite(w)) & (w[0] > 1e-12 * scale) & (scale < 1e150))
            reset = reset | lost
        return jnp.where(reset, p0, P), reset


def _information_update(theta, P, eps, phi, weight, lam, dead_zone):
    """The shared Joseph-form update (see the module docstring)."""
    if dead_zone > 0.0:
        # observations inside the dead zone carry no information; if all are inside,
        # nothing changes (no forgetting either, so P cannot wind up while idle)
        active = jnp.abs(eps) > dead_zone
        phi = jnp.where(active[:, None], phi, 0.0)
        eps = jnp.where(active, eps, 0.0)
    noise = 1.0 / weight  # the observation "noise variance" m (discrete) or m^2/ts
    phi_P = matmul(phi, P)  # (q, p)
    s = lam * jnp.diag(noise) + matmul(phi_P, phi.T)
    if phi.shape[0] == 1:
        gain = phi_P.T / s[0, 0]  # the scalar case of (15): no solve to compile
    else:
        gain = jnp.linalg.solve(s, phi_P).T  # P phi^T s^-1, (p, q)
    theta_new = theta + matvec(gain, eps)
    a = jnp.eye(P.shape[0]) - matmul(gain, phi)
    P_new = (congruence(a.T, P) + lam * matmul(gain * noise, gain.T)) / lam
    if dead_zone > 0.0:
        idle = ~jnp.any(active)
        theta_new = jnp.where(idle, theta, theta_new)
        P_new = jnp.where(idle, P, P_new)
    return theta_new, P_new


@dataclass(frozen=True, eq=False)
class DiscreteRLS(_RLSBase):
    """Discrete recursive least squares, eqs. (15)-(17) in the stable form.

    ``theta(k+1) = theta(k) + P(k) phi eps / (lam m + phi^T P(k) phi)``,
    ``P(k+1) = (P(k) - P(k) phi phi^T P(k) / (lam m + phi^T P(k) phi)) / lam``,
    the exact minimiser of ``sum_j lam^(k-j) eps_j^2 / m_j + lam^k |theta - theta0|^2_{P0^-1}``.
    With ``lam = 1`` this is (15) and (16) with ``P(k+1)`` in place of ``P(k)``; with
    ``normaliser=1.0`` it is plain (textbook) RLS, which padasip's ``FilterRLS`` also
    implements.

    Parameters
    ----------
    n_params:
        Dimension ``p`` of ``theta``.
    forgetting:
        Forgetting factor ``lam`` in (0, 1]; 1 (default) is the paper's (15)-(16).
    p0:
        ``P(0)``: a scalar (times I), a diagonal vector or a symmetric positive definite
        matrix. The paper uses 5e4 I (glider) and 1e8 I (fish).
    normaliser:
        The normalising signal ``m``: ``None`` for ``1 + phi^T phi``, a positive
        constant (``1.0``: plain RLS), or a function ``phi -> m``.
    bounds:
        ``(lower, upper)`` box for ``theta``; the estimate is projected (clipped) onto it
        after each update. ``None``: unbounded.
    dead_zone:
        No adaptation from observations with ``|eps| <= dead_zone`` (in units of ``z``).
    max_eigenvalue, min_eigenvalue:
        Clip the eigenvalues of ``P`` after each update: an upper bound against
        covariance windup under forgetting and poor excitation, a lower bound to keep
        the estimator alert.
    reset_trace:
        Reset ``P`` to ``p0`` whenever its trace exceeds this (must exceed trace(p0)).
    anti_windup:
        With forgetting (``forgetting < 1``) and no ``max_eigenvalue``, keep the
        eigenvalues of ``P`` at most ``p0``'s largest (default ``True``): without it,
        ``P`` grows by ``1 / lam`` per update in every direction the data do not excite,
        until it is no longer positive definite in floating point. Turned off, ``P`` is
        checked every update and reset to ``p0`` when it has lost definiteness, which
        ``RLSState.resets`` counts.
    """

    _: KW_ONLY
    forgetting: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        lam = self.forgetting
        try:
            lam = float(lam)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"forgetting must be a number, got {self.forgetting!r}") from exc
        if not (0.0 < lam <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {self.forgetting!r}")
        object.__setattr__(self, "forgetting", lam)
        self._default_anti_windup()

    def forgets(self) -> bool:
        return self.forgetting < 1.0

    def _information(self, m):
        return 1.0 / m, self.forgetting


@dataclass(frozen=True, eq=False)
class ContinuousRLS(_RLSBase):
    """Continuous normalised RLS, eqs. (12)-(14), integrated exactly over each sample.

    ``Pdot = beta P - P phi phi^T P / m^2``, ``thetadot = P eps phi / m^2``, with ``z`` and
    ``phi`` held over one sample period ``ts`` (``beta = 0`` is the paper's (12)-(13)).
    The closed form over one period is the discrete recursion with
    ``lam = exp(-beta ts)`` and weight ``(1 - lam) / (beta m^2)`` (``ts / m^2`` at
    ``beta = 0``), so there is no integration error.

    Parameters
    ----------
    n_params:
        Dimension ``p`` of ``theta``.
    ts:
        The sample period (s) over which each sample is held.
    forgetting_rate:
        ``beta >= 0`` (1/s), exponential forgetting of old data.
    p0, normaliser, bounds, dead_zone, max_eigenvalue, min_eigenvalue, reset_trace, anti_windup:
        As for [`DiscreteRLS`][asap.estimation._rls.DiscreteRLS] (``m`` enters squared here; the
        anti-windup applies with a positive ``forgetting_rate``).
    """

    ts: float
    _: KW_ONLY
    forgetting_rate: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "ts", as_positive("ts", self.ts))
        object.__setattr__(
            self,
            "forgetting_rate",
            as_positive("forgetting_rate", self.forgetting_rate, allow_zero=True),
        )
        self._default_anti_windup()

    def forgets(self) -> bool:
        return self.forgetting_rate > 0.0

    def _information(self, m):
        beta, ts = self.forgetting_rate, self.ts
        held = ts if beta == 0.0 else float(-np.expm1(-beta * ts) / beta)
        return held / m**2, float(np.exp(-beta * ts))
