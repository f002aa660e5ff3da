"""Online estimation of a :class:`~asap.System`'s unknown parameters, Fig. 2.

:class:`OnlineEstimator` chains the derived linear parametric model, the regression
filters and one RLS estimator per group of rows, sample by sample, as pure functions of
a pytree state, so that a closed loop can run it inside ``jax.lax.scan``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_positive, as_vector
from asap.estimation._filters import FilterState, RegressionFilter
from asap.estimation._parameterisation import LinearParameterisation
from asap.estimation._rls import ContinuousRLS, DiscreteRLS, RLSState


def _smallest_eigenvalue(s: jax.Array) -> jax.Array:
    """Smallest eigenvalue of a symmetric matrix; closed form for the common 1x1 and 2x2."""
    if s.shape[0] == 1:
        return s[0, 0]
    if s.shape[0] == 2:
        half_trace = 0.5 * (s[0, 0] + s[1, 1])
        return half_trace - jnp.hypot(0.5 * (s[0, 0] - s[1, 1]), s[0, 1])
    return jnp.linalg.eigvalsh(s)[0]


class OnlineState(NamedTuple):
    """State of an :class:`OnlineEstimator` (a pytree).

    Attributes
    ----------
    rls:
        One :class:`RLSState` per estimator group (per row, or one when ``joint``).
    filters:
        The regression filters.
    information:
        Per group, the exponentially weighted mean of ``phi_f phi_f^T / m``.
    base:
        The full parameter vector given to ``init``: the known parameters' values (used
        in ``kappa``) and the initial guesses of the unknown ones.
    z, eps:
        The filtered measurement and the a priori prediction error of each row at the
        last sample, ``(n_rows,)``; NaN where no regression update was made.
    excitation:
        Smallest eigenvalue of each group's ``information``, ``(n_groups,)``.
    updated:
        Whether the last sample updated the estimates.
    skipped:
        Whether the last sample was rejected as non-finite (measurement, input,
        regressor or update); the estimates kept their values.
    count:
        Samples processed.
    """

    rls: tuple[RLSState, ...]
    filters: FilterState
    information: tuple[jax.Array, ...]
    base: jax.Array
    z: jax.Array
    eps: jax.Array
    excitation: jax.Array
    updated: jax.Array
    skipped: jax.Array
    count: jax.Array


@dataclass(frozen=True, eq=False)
class OnlineEstimator:
    """Estimate a system's unknown parameters from sampled states and inputs.

    Parameters
    ----------
    parameterisation:
        Which rows and parameters, and whether rows are estimated jointly.
    rls:
        A :class:`DiscreteRLS` or :class:`ContinuousRLS` over all ``n_unknown``
        parameters (``p0`` and ``bounds`` in the order of ``theta_U``); each group gets
        its restriction to the group's parameters.
    ts:
        Sample period (s). Must equal ``rls.ts`` for a :class:`ContinuousRLS`.
    pole:
        Filter pole ``a`` (rad/s) of ``s/(s+a)`` and ``1/(s+a)``; 1 as in the paper.
    hold:
        ``"foh"`` (default) or ``"zoh"``, see :class:`RegressionFilter`. The closed
        loop's states vary within a sample although its input is held, so the
        first-order hold's ``O(ts^2)`` filter error (against ``O(ts)``) is the default:
        on the cart-pendulum at ts = 0.05 s it cut the estimate bias from 2-5 % to 0.2 %.
    excitation_window:
        Time constant ``T`` (s) of the exponential window of the excitation measure:
        ``S_k = w S_{k-1} + (1 - w) sum_rows phi_f phi_f^T / m`` with ``w = exp(-ts/T)``,
        a weighted mean over about the last ``T`` seconds. Its smallest eigenvalue,
        ``excitation``, is the persistent-excitation level of each group: near 0, some
        parameter combination is not being identified.

    Notes
    -----
    Call ``update(state, x_k, u_prev)`` at each sample ``t_k`` with the measured state
    and the input held over the period that just ended (ignored at the first sample);
    ``estimate(state)`` is then the estimate to use for the control at ``t_k``.

    Examples
    --------
    A closed loop with certainty equivalence (Fig. 2), one cycle per sample::

        est = OnlineEstimator(LinearParameterisation(model), DiscreteRLS(3, p0=5e4), ts)

        def cycle(carry, _):
            x, u_prev, s = carry
            s = est.update(s, x, u_prev)             # regression at t_k
            u = controller(x, est.estimate(s))       # control with the latest estimate
            x_next = plant(x, u)                     # u held over [t_k, t_k + ts]
            return (x_next, u, s), (x, u, est.estimate(s), s.eps)

        jax.lax.scan(cycle, (x0, u0, est.init(theta0)), None, length=n)
    """

    parameterisation: LinearParameterisation
    rls: DiscreteRLS | ContinuousRLS
    ts: float
    pole: float = 1.0
    hold: str = "foh"
    excitation_window: float = 10.0

    def __post_init__(self) -> None:
        lp = self.parameterisation
        if not isinstance(lp, LinearParameterisation):
            raise TypeError("parameterisation must be a LinearParameterisation")
        if not isinstance(self.rls, DiscreteRLS | ContinuousRLS):
            raise TypeError("rls must be a DiscreteRLS or a ContinuousRLS")
        if self.rls.n_params != lp.n_unknown:
            raise ValueError(
                f"rls.n_params ({self.rls.n_params}) must equal the number of unknown "
                f"parameters {lp.unknown_names} ({lp.n_unknown})"
            )
        object.__setattr__(self, "ts", as_positive("ts", self.ts))
        if isinstance(self.rls, ContinuousRLS) and not np.isclose(self.rls.ts, self.ts):
            raise ValueError(f"rls.ts ({self.rls.ts}) must equal ts ({self.ts})")
        object.__setattr__(
            self, "excitation_window", as_positive("excitation_window", self.excitation_window)
        )
        # validates pole and hold
        object.__setattr__(self, "_filter", RegressionFilter(lp, self.ts, self.pole, self.hold))
        object.__setattr__(
            self, "_estimators", tuple(self.rls.restrict(g.params) for g in lp.groups)
        )
        object.__setattr__(self, "_combination", lp.combination())

    @property
    def filter(self) -> RegressionFilter:
        return self._filter

    @property
    def estimators(self) -> tuple[DiscreteRLS | ContinuousRLS, ...]:
        """The per-group estimators (restrictions of ``rls``)."""
        return self._estimators

    def init(self, theta0=None) -> OnlineState:
        """The state before the first sample, from the full parameter vector ``theta0``.

        Its unknown entries are the initial estimates ``theta(0)``; its known entries
        are the values the model uses for the known parameters. Default: the system's
        parameters.
        """
        lp = self.parameterisation
        if theta0 is None:
            theta0 = lp.system.params
        if not isinstance(theta0, jax.core.Tracer):  # checks need concrete values
            theta0 = as_vector("theta0", theta0, lp.system.n_params)
        base = jnp.asarray(theta0, dtype=jnp.float64)
        if base.shape != (lp.system.n_params,):
            raise ValueError(f"theta0 must have shape ({lp.system.n_params},), got {base.shape}")
        theta_u = lp.unknown_params(base)
        rls = tuple(
            est.init(theta_u[jnp.asarray(g.params)], n_obs=len(g.rows))
            for est, g in zip(self._estimators, lp.groups, strict=True)
        )
        info = tuple(jnp.zeros((len(g.params),) * 2) for g in lp.groups)
        nan = jnp.full(lp.n_rows, jnp.nan, dtype=jnp.float64)
        return OnlineState(
            rls=rls,
            filters=self._filter.init(),
            information=info,
            base=base,
            z=nan,
            eps=nan,
            excitation=jnp.zeros(len(lp.groups)),
            updated=jnp.asarray(False),
            skipped=jnp.asarray(False),
            count=jnp.asarray(0, dtype=jnp.int64),
        )

    def update(self, state: OnlineState, x: jax.Array, u_prev: jax.Array) -> OnlineState:
        """Process the sample at ``t_k``: filters, regression update, diagnostics.

        ``x`` is the state measured at ``t_k``; ``u_prev`` the input held over
        ``[t_{k-1}, t_k]`` (its mean if it varied). Pure and jittable.
        """
        lp = self.parameterisation
        filters, z, phi_f, valid = self._filter.step(state.filters, x, u_prev, state.base)
        new_rls, new_info, eps = [], [], jnp.full(lp.n_rows, jnp.nan, dtype=jnp.float64)
        bad_update = jnp.asarray(False)
        w = float(np.exp(-self.ts / self.excitation_window))
        for est, g, old, info in zip(
            self._estimators, lp.groups, state.rls, state.information, strict=True
        ):
            rows, params = jnp.asarray(g.rows), jnp.asarray(g.params)
            zg = jnp.where(valid, z[rows], 0.0)
            phig = jnp.where(valid, phi_f[rows][:, params], 0.0)
            upd = est.update(old, zg, phig)
            # the priming sample and rejected ones leave the estimator untouched
            upd = jax.tree_util.tree_map(lambda n, o: jnp.where(valid, n, o), upd, old)
            bad_update = bad_update | (valid & upd.skipped)
            ok = valid & ~upd.skipped
            new_rls.append(upd)
            m = est.normalising_signal(phig)
            s = w * info + (1.0 - w) * (phig.T / m) @ phig
            new_info.append(jnp.where(ok, s, info))
            eps = eps.at[rows].set(jnp.where(ok, upd.eps, jnp.nan))
        excitation = jnp.stack([_smallest_eigenvalue(s) for s in new_info])
        finite_x = jnp.all(jnp.isfinite(jnp.asarray(x, dtype=jnp.float64)))
        # rejected: a non-finite measurement, or a propagation or update that failed
        skipped = ~finite_x | (state.filters.primed & ~valid) | bad_update
        return OnlineState(
            rls=tuple(new_rls),
            filters=filters,
            information=tuple(new_info),
            base=state.base,
            z=jnp.where(valid, z, jnp.nan),
            eps=eps,
            excitation=excitation,
            updated=valid & ~bad_update,
            skipped=skipped,
            count=state.count + 1,
        )

    def estimate(self, state: OnlineState) -> jax.Array:
        """The full parameter vector: ``state.base`` with the combined estimates."""
        theta_groups = jnp.concatenate([r.theta for r in state.rls])
        theta_u = jnp.asarray(self._combination) @ theta_groups
        return self.parameterisation.full_params(theta_u, state.base)

    def covariances(self, state: OnlineState) -> tuple[jax.Array, ...]:
        """Each group's covariance ``P`` (over that group's parameters)."""
        return tuple(r.P for r in state.rls)
