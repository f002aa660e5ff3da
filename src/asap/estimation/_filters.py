"""Filtered regression signals that need no accelerations, eqs. (27)-(29).

Applying ``1/(s + a)`` to ``xdot_i = phi_i^T theta_U + kappa_i`` gives

    z_i = s/(s + a) x_i - 1/(s + a) kappa_i = theta_U^T (1/(s + a) phi_i) = theta_U^T phi_f,i,

with ``s/(s + a) x = x - a eta`` and ``eta' = -a eta + x``: only measured states enter.
The paper uses ``a = 1`` rad/s; the pole is exposed.

Sampling. Measurements arrive every ``ts``; the input is held over each period. The
filters are propagated with the exact discretisation of ``eta' = -a eta + s(t)``:

* ``hold="zoh"`` (this filter's default;
  [`OnlineEstimator`][asap.estimation._online.OnlineEstimator]
  uses ``"foh"``): the signals are held at the start of each period,
  ``eta(t_k) = e^{-a ts} eta(t_{k-1}) + (1 - e^{-a ts}) / a * s(x_{k-1}, u_{k-1})``.
  The state-dependent signals are not really piecewise constant, so the identity
  ``z = theta^T phi_f`` holds to ``O(ts)``: ``|z - theta^T phi_f| <= ts
  (max|xddot_i| + a max|xdot_i|) / a``.
* ``hold="foh"``: the signals are interpolated linearly between ``s(x_{k-1}, u_{k-1})``
  and ``s(x_k, u_{k-1})`` (the input held over the period at both ends), exact for
  that interpolant; the identity then holds to ``O(ts^2)`` at no extra delay.

Timing: a step at ``t_k`` takes the new measurement ``x_k`` and the input ``u_{k-1}``
that was held over ``[t_{k-1}, t_k]`` (its mean over the period if it varied, e.g. a
needle action inside the period: ``phi`` and ``kappa`` are affine in ``u``). It returns
the regression sample at ``t_k``, so the estimate can be used for the control at ``t_k``
without a period of delay.

Initialisation. The first measurement primes the filters at their steady state,
``eta = x_0 / a`` and ``1/(s+a) kappa = 1/(s+a) phi = 0``: then ``s/(s+a) x`` starts at 0 and
the identity holds from ``t_0`` with no transient (zero initial filter states would leave
an error ``x_0 e^{-a t}``, several seconds long at ``a = 1``). The first sample itself
carries no information (``z = 0``, ``phi_f = 0``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._linalg import all_finite, take
from asap._validation import as_positive
from asap.estimation._parameterisation import LinearParameterisation

_HOLDS = ("zoh", "foh")


class FilterState(NamedTuple):
    """Filter states at the last accepted measurement (a pytree).

    Attributes
    ----------
    eta:
        ``1/(s+a) x_i`` for each row, ``(n_rows,)``.
    zeta:
        ``1/(s+a) kappa_i``, ``(n_rows,)``.
    psi:
        ``1/(s+a) phi_i`` = ``phi_f``, ``(n_rows, n_unknown)``.
    x_prev:
        The last accepted measurement, ``(n_states,)``.
    primed:
        Whether the filters hold a measurement; ``False`` before the first one and after
        a non-finite one (the next finite measurement primes them again).
    """

    eta: jax.Array
    zeta: jax.Array
    psi: jax.Array
    x_prev: jax.Array
    primed: jax.Array


def lowpass_coefficients(pole: float, ts: float, hold: str = "zoh") -> tuple[float, float, float]:
    """``(decay, w0, w1)`` with ``eta(t+ts) = decay eta(t) + w0 s(t) + w1 s(t+ts)``.

    The exact solution of ``eta' = -a eta + s`` over ``ts`` for ``s`` held at ``s(t)``
    (``"zoh"``, ``w1 = 0``) or linear between the two samples (``"foh"``).
    """
    a = as_positive("pole", pole)
    ts = as_positive("ts", ts)
    if hold not in _HOLDS:
        raise ValueError(f"hold must be one of {_HOLDS}, got {hold!r}")
    decay = float(np.exp(-a * ts))
    total = float(-np.expm1(-a * ts) / a)  # integral of e^{-a(ts - t)} over the period
    if hold == "zoh":
        return decay, total, 0.0
    # integral of e^{-a(ts - t)} t / ts; expm1 keeps it accurate for small a ts
    w1 = float((a * ts + np.expm1(-a * ts)) / (a * a * ts))
    return decay, total - w1, w1


@dataclass(frozen=True, eq=False)
class RegressionFilter:
    """The filters ``s/(s+a)``, ``1/(s+a)`` producing ``(z, phi_f)`` for every row.

    Parameters
    ----------
    parameterisation:
        The linear parametric model whose rows are filtered.
    ts:
        Sample period (s).
    pole:
        The filter pole ``a`` > 0 (rad/s); the paper uses 1.
    hold:
        ``"zoh"`` or ``"foh"``, how the signals are held between samples (see the module
        docstring).
    """

    parameterisation: LinearParameterisation
    ts: float
    pole: float = 1.0
    hold: str = "zoh"

    def __post_init__(self) -> None:
        if not isinstance(self.parameterisation, LinearParameterisation):
            raise TypeError("parameterisation must be a LinearParameterisation")
        object.__setattr__(self, "ts", as_positive("ts", self.ts))
        object.__setattr__(self, "pole", as_positive("pole", self.pole))
        lowpass_coefficients(self.pole, self.ts, self.hold)  # validates hold

    def init(self) -> FilterState:
        lp = self.parameterisation
        return FilterState(
            eta=jnp.zeros(lp.n_rows),
            zeta=jnp.zeros(lp.n_rows),
            psi=jnp.zeros((lp.n_rows, lp.n_unknown)),
            x_prev=jnp.zeros(lp.system.n_states),
            primed=jnp.asarray(False),
        )

    def step(
        self, state: FilterState, x: jax.Array, u_prev: jax.Array, base: jax.Array | None = None
    ) -> tuple[FilterState, jax.Array, jax.Array, jax.Array]:
        """Take the measurement ``x`` at ``t_k``; ``u_prev`` was held over ``[t_{k-1}, t_k]``.

        Returns
        -------
        state:
            The filters at ``t_k``.
        z, phi_f:
            The regression sample at ``t_k``, ``(n_rows,)`` and ``(n_rows, n_unknown)``.
        valid:
            Whether ``(z, phi_f)`` is a usable sample: the filters were primed and every
            signal is finite. A non-finite ``x``, ``u_prev``, ``phi`` or ``kappa`` leaves the
            filters as they were but unprimed, so that the next finite measurement
            restarts them exactly rather than carrying a gap into the identity.
        """
        lp = self.parameterisation
        x = jnp.asarray(x, dtype=jnp.float64)
        u_prev = jnp.asarray(u_prev, dtype=jnp.float64)
        if x.shape != (lp.system.n_states,) or u_prev.shape != (lp.system.n_inputs,):
            raise ValueError(
                f"x must have shape ({lp.system.n_states},) and u_prev "
                f"({lp.system.n_inputs},), got {x.shape} and {u_prev.shape}"
            )
        a = self.pole
        decay, w0, w1 = lowpass_coefficients(a, self.ts, self.hold)
        x0, x1 = take(state.x_prev, lp.rows), take(x, lp.rows)
        if self.hold == "foh":
            # both ends in one batched pass: half the kernels of two calls
            phis, kappas = jax.vmap(lambda xx: lp.signals(xx, u_prev, base))(
                jnp.stack([state.x_prev, x])
            )
            eta = decay * state.eta + w0 * x0 + w1 * x1
            zeta = decay * state.zeta + w0 * kappas[0] + w1 * kappas[1]
            psi = decay * state.psi + w0 * phis[0] + w1 * phis[1]
        else:
            phi0, kappa0 = lp.signals(state.x_prev, u_prev, base)
            eta = decay * state.eta + w0 * x0
            zeta = decay * state.zeta + w0 * kappa0
            psi = decay * state.psi + w0 * phi0
        z = x1 - a * eta - zeta

        finite_x = all_finite(x)
        propagated_ok = finite_x & all_finite(u_prev, eta, zeta, psi)
        primed = state.primed
        valid = primed & propagated_ok
        prime_now = ~primed & finite_x
        accept = valid | prime_now
        new = FilterState(
            eta=jnp.where(prime_now, x1 / a, eta),
            zeta=jnp.where(prime_now, 0.0, zeta),
            psi=jnp.where(prime_now, 0.0, psi),
            x_prev=x,
            primed=jnp.asarray(True),
        )
        out = jax.tree_util.tree_map(lambda n, o: jnp.where(accept, n, o), new, state)
        out = out._replace(primed=accept)
        return out, jnp.where(valid, z, jnp.nan), jnp.where(valid, psi, jnp.nan), valid
