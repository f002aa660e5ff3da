"""Online estimation of a [`System`][asap.system.System]'s unknown parameters, Fig. 2.

[`OnlineEstimator`][asap.estimation._online.OnlineEstimator] chains the derived linear parametric
model, the regression filters and one RLS estimator per group of rows, sample by sample, as pure
functions of a pytree state, so that a closed loop can run it inside ``jax.lax.scan``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._linalg import all_finite, matvec, put, take
from asap._validation import as_positive, as_vector
from asap.estimation._filters import FilterState, RegressionFilter
from asap.estimation._parameterisation import LinearParameterisation
from asap.estimation._rls import ContinuousRLS, DiscreteRLS, RLSState

SCALES = ("none", "initial")
"""The named choices of ``OnlineEstimator.scale`` (a vector of scales is the third)."""


def _smallest_eigenvalue(s: jax.Array) -> jax.Array:
    """Smallest eigenvalue of a symmetric matrix; closed form for the common 1x1 and 2x2."""
    if s.shape[0] == 1:
        return s[0, 0]
    if s.shape[0] == 2:
        half_trace = 0.5 * (s[0, 0] + s[1, 1])
        return half_trace - jnp.hypot(0.5 * (s[0, 0] - s[1, 1]), s[0, 1])
    return jnp.linalg.eigvalsh(s)[0]


def _sqrtm(p: np.ndarray) -> np.ndarray:
    """Symmetric square root of a symmetric positive semidefinite matrix."""
    w, v = np.linalg.eigh(p)
    return (v * np.sqrt(np.maximum(w, 0.0))) @ v.T


class OnlineState(NamedTuple):
    """State of an [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] (a pytree).

    Attributes
    ----------
    rls:
        The estimator groups (one per row, or one when ``joint``) stacked into one
        [`RLSState`][asap.estimation._rls.RLSState] with a leading group axis: ``theta`` ``(G, p)``,
        ``P`` ``(G, p, p)``, ``eps`` ``(G, q)``, ``skipped``, ``count`` and ``resets``
        ``(G,)``, where ``p`` is the largest group's size; smaller groups are padded (see
        [`OnlineEstimator.group_estimates`][asap.estimation._online.OnlineEstimator.group_estimates]
        and [`OnlineEstimator.covariances`][asap.estimation._online.OnlineEstimator.covariances]
        for the unpadded values). One ``vmap`` then updates every group.
    filters:
        The regression filters.
    information:
        ``(G, p, p)``: per group, the exponentially weighted mean of
        ``phi_f phi_f^T / m`` (zero in the padding), in the estimator's coordinates: with a
        ``scale``, of the scaled regressors ``s * phi_f`` and their normalising signal.
    base:
        The full parameter vector given to ``init``: the known parameters' values (used
        in ``kappa``) and the initial guesses of the unknown ones.
    z, eps:
        The filtered measurement and the a priori prediction error of each row at the
        last sample, ``(n_rows,)``; NaN where no regression update was made.
    updated:
        Whether the last sample updated the estimates.
    skipped:
        Whether the last sample was rejected as non-finite (measurement, input,
        regressor or update); the estimates kept their values.
    count:
        Samples processed.
    """

    rls: RLSState
    filters: FilterState
    information: jax.Array
    base: jax.Array
    z: jax.Array
    eps: jax.Array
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
        A [`DiscreteRLS`][asap.estimation._rls.DiscreteRLS] or
        [`ContinuousRLS`][asap.estimation._rls.ContinuousRLS] over all ``n_unknown``
        parameters (``p0`` and ``bounds`` in the order of ``theta_U``); each group gets
        its restriction to the group's parameters.
    ts:
        Sample period (s). Must equal ``rls.ts`` for a
        [`ContinuousRLS`][asap.estimation._rls.ContinuousRLS].
    pole:
        Filter pole ``a`` (rad/s) of ``s/(s+a)`` and ``1/(s+a)``; 1 as in the paper.
    hold:
        ``"foh"`` (default) or ``"zoh"``, see
        [`RegressionFilter`][asap.estimation._filters.RegressionFilter]. The closed
        loop's states vary within a sample although its input is held, so the
        first-order hold's ``O(ts^2)`` filter error (against ``O(ts)``) is the default:
        on the cart-pendulum at ts = 0.05 s it cut the estimate bias from 2-5 % to 0.2 %.
    excitation_window:
        Time constant ``T`` (s) of the exponential window of the excitation measure:
        ``S_k = w S_{k-1} + (1 - w) sum_rows phi_f phi_f^T / m`` with ``w = exp(-ts/T)``,
        a weighted mean over about the last ``T`` seconds. Its smallest eigenvalue,
        ``excitation``, is the persistent-excitation level of each group: near 0, some
        parameter combination is not being identified.
    scale:
        The units the RLS runs in. ``"none"`` (default): the parameters' own units, the
        paper's estimator. ``"initial"``: the scaled parameters ``eta_i = theta_i / s_i``
        with ``s_i = |theta0_i|`` from the initial estimate given to ``init`` (1 where it
        is 0); or a vector of ``n_unknown`` positive scales ``s`` in the order of
        ``theta_U``. The RLS then sees the regressors ``s_i phi_i`` (the normaliser
        too), ``P(0)`` is ``rls.p0`` in ``eta`` units (``p0 = 100`` is a prior standard
        deviation of 10 times the initial guess), and the bounds, eigenvalue bounds
        and ``reset_trace`` act on ``eta``. The estimate and ``P`` in the state stay in
        the parameters' units. With ``"initial"`` the estimates do not depend on the
        units the parameters are expressed in (see the theory notes).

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
    scale: str | np.ndarray = "none"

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
        scale = self.scale
        if isinstance(scale, str):
            if scale not in SCALES:
                raise ValueError(f"scale must be one of {SCALES} or a vector, got {scale!r}")
        else:
            scale = as_vector("scale", scale, lp.n_unknown)
            if not np.all(np.isfinite(scale) & (scale > 0)):
                raise ValueError(f"scale must be finite and positive, got {scale}")
            object.__setattr__(self, "scale", scale)
        # validates pole and hold
        object.__setattr__(self, "_filter", RegressionFilter(lp, self.ts, self.pole, self.hold))
        object.__setattr__(
            self, "_estimators", tuple(self.rls.restrict(g.params) for g in lp.groups)
        )
        object.__setattr__(self, "_combination", lp.combination())
        # the groups stacked and padded to the largest, for one vmapped update
        sizes = [len(g.params) for g in lp.groups]
        width = max(sizes)
        n_groups = len(lp.groups)
        active = np.zeros((n_groups, width), dtype=bool)
        params = np.zeros((n_groups, width), dtype=int)
        p0 = np.tile(np.eye(width), (n_groups, 1, 1))
        lower = np.full((n_groups, width), -np.inf)
        upper = np.full((n_groups, width), np.inf)
        for k, (est, g) in enumerate(zip(self._estimators, lp.groups, strict=True)):
            n = len(g.params)
            active[k, :n] = True
            params[k, :n] = g.params
            p0[k, :n, :n] = est.p0
            lower[k, :n], upper[k, :n] = est.bounds
        flat = np.concatenate([k * width + np.arange(n) for k, n in enumerate(sizes)])
        object.__setattr__(self, "_active", active)
        object.__setattr__(self, "_group_params", params)
        object.__setattr__(self, "_group_rows", np.asarray([g.rows for g in lp.groups]))
        object.__setattr__(self, "_group_p0", p0)
        # P0^(1/2) of each group (zero in the padding), for the unit-free excitation
        root = np.stack([_sqrtm(p) for p in p0])
        object.__setattr__(
            self, "_group_p0_root", np.where(active[:, :, None] & active[:, None, :], root, 0.0)
        )
        object.__setattr__(self, "_group_bounds", (lower, upper))
        object.__setattr__(self, "_flat_estimates", flat)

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
        active = jnp.asarray(self._active)
        theta_groups = jnp.where(active, theta_u[jnp.asarray(self._group_params)], 0.0)
        lower, upper = self._group_bounds
        if not isinstance(theta0, jax.core.Tracer):
            t = np.asarray(theta_groups)
            if np.any(t < lower) or np.any(t > upper):
                raise ValueError(f"theta0 {np.asarray(theta_u)} lies outside the bounds")
        n_groups, width = self._active.shape
        q = self._group_rows.shape[1]
        p_init = jnp.asarray(self._group_p0)
        if self.scaled:
            sg = self._group_scales(base)
            p_init = p_init * sg[:, :, None] * sg[:, None, :]
        rls = RLSState(
            theta=theta_groups,
            P=p_init,
            eps=jnp.zeros((n_groups, q)),
            skipped=jnp.zeros(n_groups, dtype=bool),
            count=jnp.zeros(n_groups, dtype=jnp.int64),
            resets=jnp.zeros(n_groups, dtype=jnp.int64),
        )
        info = jnp.zeros((n_groups, width, width))
        nan = jnp.full(lp.n_rows, jnp.nan, dtype=jnp.float64)
        return OnlineState(
            rls=rls,
            filters=self._filter.init(),
            information=info,
            base=base,
            z=nan,
            eps=nan,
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
        active = jnp.asarray(self._active)  # (G, p)
        zg, phig = self._group_samples(z, phi_f)  # (G, q), (G, q, p)
        zg = jnp.where(valid, zg, 0.0)
        phig = jnp.where(valid, phig, 0.0)
        lower, upper = self._group_bounds
        lower, upper = jnp.asarray(lower), jnp.asarray(upper)
        old = state.rls
        theta_old, P_old = old.theta, old.P
        if self.scaled:
            # the RLS runs on eta = theta / s, whose regressor is s * phi
            sg = self._group_scales(state.base)  # (G, p)
            outer_s = sg[:, :, None] * sg[:, None, :]
            phig = phig * sg[:, None, :]
            theta_old, P_old = theta_old / sg, P_old / outer_s
            lower, upper = lower / sg, upper / sg
        m = self._normalising_signals(phig)  # (G, q)
        theta, P, eps_g, ok, reset = jax.vmap(self.rls.update_arrays)(
            theta_old, P_old, zg, phig, m, jnp.asarray(self._group_p0), lower, upper, active,
        )
        if self.scaled:
            theta, P = theta * sg, P * outer_s
        # the priming sample and rejected ones leave the estimator untouched
        bad = valid & ~ok
        ok = valid & ok
        rls = RLSState(
            theta=jnp.where(ok[:, None], theta, old.theta),
            P=jnp.where(ok[:, None, None], P, old.P),
            eps=jnp.where(ok[:, None], eps_g, jnp.where(valid, jnp.nan, old.eps)),
            skipped=jnp.where(valid, bad, old.skipped),
            count=old.count + ok.astype(old.count.dtype),
            resets=old.resets + (ok & reset).astype(old.resets.dtype),
        )
        w = float(np.exp(-self.ts / self.excitation_window))
        outer = jnp.sum((phig / m[:, :, None])[:, :, :, None] * phig[:, :, None, :], axis=1)
        info = jnp.where(ok[:, None, None], w * state.information + (1.0 - w) * outer,
                         state.information)
        eps_rows = jnp.where(ok[:, None], eps_g, jnp.nan).reshape(-1)
        eps = put(jnp.full(lp.n_rows, jnp.nan, dtype=jnp.float64), self._group_rows.reshape(-1),
                  eps_rows)
        finite_x = all_finite(x)
        # rejected: a non-finite measurement, or a propagation or update that failed
        skipped = ~finite_x | (state.filters.primed & ~valid) | jnp.any(bad)
        return OnlineState(
            rls=rls,
            filters=filters,
            information=info,
            base=state.base,
            z=jnp.where(valid, z, jnp.nan),
            eps=eps,
            updated=valid & ~jnp.any(bad),
            skipped=skipped,
            count=state.count + 1,
        )

    def _group_samples(self, z: jax.Array, phi_f: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Each group's ``z`` ``(G, q)`` and regressors ``(G, q, p)``, zero-padded.

        Built from static slices (the groups are known when tracing), which fuse,
        rather than an index-array gather, which is a kernel of its own.
        """
        width = self._active.shape[1]
        zs, phis = [], []
        for g in self.parameterisation.groups:
            zs.append(take(z, g.rows))
            block = take(take(phi_f, g.rows).T, g.params).T  # (q, p_g)
            phis.append(jnp.pad(block, ((0, 0), (0, width - len(g.params)))))
        return jnp.stack(zs), jnp.stack(phis)

    @property
    def scaled(self) -> bool:
        """Whether the RLS runs in scaled parameters (``scale`` other than ``"none"``)."""
        return not (isinstance(self.scale, str) and self.scale == "none")

    def scales(self, base: jax.Array) -> jax.Array:
        """The scales ``s`` of ``theta_U`` ``(n_unknown,)`` for the full vector ``base``
        given to ``init`` (``state.base``): ones when unscaled."""
        lp = self.parameterisation
        if not self.scaled:
            return jnp.ones(lp.n_unknown)
        if isinstance(self.scale, str):  # "initial"
            a = jnp.abs(lp.unknown_params(base))
            return jnp.where(a > 0.0, a, 1.0)
        return jnp.asarray(self.scale, dtype=jnp.float64)

    def _group_scales(self, base: jax.Array) -> jax.Array:
        """Each group's scales ``(G, p)``, 1 in the padding."""
        s = self.scales(base)
        return jnp.where(jnp.asarray(self._active), s[jnp.asarray(self._group_params)], 1.0)

    def _normalising_signals(self, phig: jax.Array) -> jax.Array:
        """``m`` of each group's observations ``(G, q)``, on the unpadded regressors."""
        norm = self.rls.normaliser
        if norm is None or not callable(norm):
            # 1 + phi^T phi and a constant do not see the zero padding
            return jnp.stack([self.rls.normalising_signal(p) for p in phig])
        return jnp.stack(
            [
                est.normalising_signal(phig[k][:, : est.n_params])
                for k, est in enumerate(self._estimators)
            ]
        )

    def excitation(self, state: OnlineState) -> jax.Array:
        """Smallest eigenvalue of each group's information matrix, ``(n_groups,)``.

        ``information`` is the exponentially weighted mean of ``phi_f phi_f^T / m`` over
        ``excitation_window`` seconds; an excitation near zero means some combination
        of the group's parameters is not being learned. It is computed from the state
        rather than kept in it, so that a real-time cycle that does not report it
        (``step()``) does not compute it (an eigendecomposition per group: 2 % of the
        adaptive glider cycle). ``state`` may carry leading axes, e.g. a time series.
        """
        info = state.information
        lead = info.shape[:-3]
        flat = info.reshape((-1,) + info.shape[-3:])
        return jax.vmap(self._smallest_eigenvalues)(flat).reshape(lead + (info.shape[-3],))

    def _smallest_eigenvalues(self, info: jax.Array) -> jax.Array:
        """Smallest eigenvalue of each group's information matrix, ``(G,)``."""
        active = jnp.asarray(self._active)
        if self._active.shape[1] <= 2:
            return jnp.stack(
                [_smallest_eigenvalue(s[: est.n_params, : est.n_params])
                 for s, est in zip(info, self._estimators, strict=True)]
            )
        # a padded diagonal above every real eigenvalue (the trace bounds them) keeps
        # the padding out of the minimum; one batched eigvalsh for all groups
        lift = jnp.trace(info, axis1=1, axis2=2) + 1.0
        padded = info + jax.vmap(jnp.diag)(jnp.where(active, 0.0, lift[:, None]))
        return jnp.linalg.eigvalsh(padded)[:, 0]

    def _window_information(self, state: OnlineState) -> jax.Array:
        """``p0``-weighted information of the window, ``(..., G, p, p)``:
        ``p0^(1/2) N S p0^(1/2)`` with ``N = 1 / (1 - w)`` the window's effective number of
        samples, in the estimator's coordinates (zero in the padding)."""
        w = float(np.exp(-self.ts / self.excitation_window))
        root = self._group_p0_root
        info = state.information / (1.0 - w)
        return jnp.einsum("gij,...gjk,gkl->...gil", root, info, root)

    def excitation_ratio(self, state: OnlineState) -> jax.Array:
        """How well the window's data pin down each group's worst direction, ``(..., G)``.

        With ``F`` the information of the last ``excitation_window`` seconds (the
        weighted mean ``information`` times the window's effective number of samples
        ``1 / (1 - w)``) and ``P0`` the group's ``P(0)``, the smallest eigenvalue ``mu``
        of ``P0^(1/2) F P0^(1/2)`` gives ``mu / (1 + mu)`` in ``[0, 1)``: the fraction of
        the prior variance that these data alone would remove in the direction they
        inform least. 0: a direction the data do not see; near 1: every direction is
        informed far beyond the prior. With ``scale="initial"`` it does not depend on the
        parameters' units (``excitation`` only does through ``scale`` too, but has no
        natural level). Weights are the discrete RLS's ``1 / m``.
        """
        a = self._window_information(state)
        lead = a.shape[:-3]
        flat = a.reshape((-1,) + a.shape[-3:])
        mu = jax.vmap(self._smallest_eigenvalues)(flat).reshape(lead + (a.shape[-3],))
        mu = jnp.maximum(mu, 0.0)
        return mu / (1.0 + mu)

    def parameter_excitation(self, state: OnlineState) -> jax.Array:
        """Per group and parameter, the fraction of the prior variance that the window's
        data remove, ``(..., G, p)`` (NaN in the padding):
        ``1 - [(I + P0^(1/2) F P0^(1/2))^-1]_ii`` in ``[0, 1)``, with ``F`` and ``P0`` as in
        [`excitation_ratio`][asap.estimation._online.OnlineEstimator.excitation_ratio].

        0 for a parameter whose regressor the window never saw (whatever the others do);
        near 1 for one the data determine. Invariant to the parameters' units with
        ``scale="initial"``.
        """
        a = self._window_information(state)
        width = self._active.shape[1]
        eye = jnp.eye(width)
        posterior = jnp.linalg.inv(eye + a)
        r = 1.0 - jnp.diagonal(posterior, axis1=-2, axis2=-1)
        return jnp.where(jnp.asarray(self._active), jnp.clip(r, 0.0, 1.0), jnp.nan)

    def estimate(self, state: OnlineState) -> jax.Array:
        """The full parameter vector: ``state.base`` with the combined estimates."""
        theta_groups = take(state.rls.theta.reshape(-1), self._flat_estimates)
        theta_u = matvec(jnp.asarray(self._combination), theta_groups)
        return self.parameterisation.full_params(theta_u, state.base)

    def group_estimates(self, state: OnlineState) -> tuple[jax.Array, ...]:
        """Each group's estimate (over that group's parameters), unpadded."""
        return tuple(
            state.rls.theta[..., k, : est.n_params] for k, est in enumerate(self._estimators)
        )

    def covariances(self, state: OnlineState) -> tuple[jax.Array, ...]:
        """Each group's covariance ``P`` (over that group's parameters), unpadded."""
        return tuple(
            state.rls.P[..., k, : est.n_params, : est.n_params]
            for k, est in enumerate(self._estimators)
        )
