"""Linear parametric models derived from a [`System`][asap.system.System], eq. (11) and (27)-(29).

For dynamics linear in the unknown parameters ``theta_U``, each state equation is

    xdot_i = f_i(x, u, theta) = phi_i(x, u)^T theta_U + kappa_i(x, u),

with the regressor ``phi_i = d f_i / d theta_U`` (exact, by automatic differentiation,
because ``f_i`` is linear in ``theta_U``) and the ``theta_U``-free part ``kappa_i``
(which holds the known parameters). The paper writes the regressors of (27)-(29) by
hand and some of their signs disagree with (21) (see the reading notes); deriving
them from the model itself removes that class of error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._linalg import matvec, put, take
from asap.system import System


class NotLinearInParametersError(ValueError):
    """The dynamics are not linear in (some of) the unknown parameters."""


class EstimatorGroup(NamedTuple):
    """The state equations and unknown parameters one estimator works on.

    ``rows`` index the parameterisation's rows (not the states), ``params`` index the
    unknown parameter vector ``theta_U``.
    """

    rows: tuple[int, ...]
    params: tuple[int, ...]


_COMBINE = ("first", "mean")


def _as_indices(arg: str, value, names: tuple[str, ...]) -> tuple[int, ...]:
    """Indices from names or integers, in the order given, without duplicates."""
    if isinstance(value, str | int | np.integer):
        value = (value,)
    out = []
    for item in value:
        if isinstance(item, str):
            if item not in names:
                raise ValueError(f"{arg}: unknown name {item!r}; the names are {names}")
            out.append(names.index(item))
        elif isinstance(item, int | np.integer) and not isinstance(item, bool):
            if not 0 <= int(item) < len(names):
                raise ValueError(f"{arg}: index {item} out of range 0..{len(names) - 1}")
            out.append(int(item))
        else:
            raise TypeError(f"{arg} must hold names or integer indices, got {item!r}")
    if not out:
        raise ValueError(f"{arg} must not be empty")
    if len(set(out)) != len(out):
        raise ValueError(f"{arg} holds duplicates: {tuple(value)}")
    return tuple(out)


@dataclass(frozen=True, eq=False)
class LinearParameterisation:
    """Per-row linear parametric models ``xdot_i = phi_i^T theta_U + kappa_i``, eq. (11).

    Parameters
    ----------
    system:
        The model. Its dynamics must be linear in the unknown parameters; the known
        parameters may enter in any way.
    rows:
        State equations to regress on (names or indices). By default every state
        equation that depends on some unknown parameter, in state order.
    unknown:
        Parameters to estimate (names or indices), in the order of ``theta_U``. By
        default every parameter that enters some selected state equation, in the
        system's order.
    joint:
        ``False`` (default): one estimator per row, over the unknown parameters that
        enter that row (the paper's (27)-(29)). ``True``: one estimator over all unknown
        parameters that stacks all rows, so a parameter shared by several rows gets
        one estimate.
    combine:
        How per-row estimates of a parameter that enters several rows are combined
        into one value (per-row mode only): ``"first"`` (default) takes the estimate
        of the first row in ``rows`` that it enters, the row that owns it;
        ``"mean"`` averages the rows' estimates. Rows that are disjoint in their
        parameters, as in the paper's models, are unaffected.

    Raises
    ------
    NotLinearInParametersError
        If the Hessian of a selected state equation with respect to ``theta_U`` does not
        vanish at the system's sample states and inputs (checked at the system's
        parameter values and at two perturbations of the unknown ones).

    Notes
    -----
    ``phi`` is evaluated at the known parameters of ``base`` (default the system's
    values) and ``kappa_i = f_i(x, u, theta) - phi_i^T theta_U`` with ``theta`` built
    from ``base``: both are exact, whatever ``theta_U`` is, for a linear model.
    """

    system: System
    rows: tuple[int, ...]
    unknown: tuple[int, ...]
    joint: bool
    combine: str
    groups: tuple[EstimatorGroup, ...]
    structure: np.ndarray  # (n_rows, n_unknown) bool: parameter j enters row i

    def __init__(
        self,
        system: System,
        rows: Sequence[int | str] | int | str | None = None,
        unknown: Sequence[int | str] | int | str | None = None,
        joint: bool = False,
        combine: str = "first",
    ) -> None:
        if not isinstance(system, System):
            raise TypeError(f"system must be an asap.System, got {type(system).__name__}")
        if system.n_params == 0:
            raise ValueError(f"the model '{system.name}' has no parameters to estimate")
        if combine not in _COMBINE:
            raise ValueError(f"combine must be one of {_COMBINE}, got {combine!r}")
        states = system.default_sample_states()
        inputs = system.sample_inputs(states.shape[0])
        candidates = (
            _as_indices("unknown", unknown, system.param_names)
            if unknown is not None
            else tuple(range(system.n_params))
        )
        thetas = _parameter_samples(system.params, candidates)
        jac, hess, f = _analyse(system, states, inputs, thetas, candidates)
        # a non-finite derivative is not independence: the linearity check reports it
        depends = np.any((jac != 0) | ~np.isfinite(jac), axis=(0, 1))  # (n, candidates)
        if rows is None:
            rows_ = tuple(int(i) for i in np.nonzero(depends.any(axis=1))[0])
            if not rows_:
                raise ValueError(
                    f"no state equation of '{system.name}' depends on the unknown "
                    f"parameters {tuple(system.param_names[j] for j in candidates)}"
                )
        else:
            rows_ = _as_indices("rows", rows, system.state_names)
            for i in rows_:
                if not depends[i].any():
                    raise ValueError(
                        f"rows: the equation of state '{system.state_names[i]}' (row {i}) "
                        "depends on no unknown parameter; there is nothing to estimate there"
                    )
        entering = depends[list(rows_)].any(axis=0)
        if unknown is None:
            unknown_ = tuple(c for c, e in zip(candidates, entering, strict=True) if e)
        else:
            missing = [
                system.param_names[c] for c, e in zip(candidates, entering, strict=True) if not e
            ]
            if missing:
                raise ValueError(
                    f"unknown: parameter(s) {missing} enter none of the selected state "
                    f"equations {tuple(system.state_names[i] for i in rows_)}, so no "
                    "regression can identify them"
                )
            unknown_ = candidates
        keep = [candidates.index(j) for j in unknown_]
        structure = depends[np.ix_(list(rows_), keep)]
        _check_linear(system, hess, f, rows_, unknown_, keep)
        if joint:
            groups = (EstimatorGroup(tuple(range(len(rows_))), tuple(range(len(unknown_)))),)
        else:
            groups = tuple(
                EstimatorGroup((r,), tuple(int(j) for j in np.nonzero(structure[r])[0]))
                for r in range(len(rows_))
            )
        set_ = object.__setattr__
        set_(self, "system", system)
        set_(self, "rows", rows_)
        set_(self, "unknown", unknown_)
        set_(self, "joint", bool(joint))
        set_(self, "combine", combine)
        set_(self, "groups", groups)
        set_(self, "structure", structure)

    # ------------------------------------------------------------------ names and maps
    @property
    def n_rows(self) -> int:
        return len(self.rows)

    @property
    def n_unknown(self) -> int:
        return len(self.unknown)

    @property
    def unknown_indices(self) -> np.ndarray:
        """Positions of ``theta_U`` in the full parameter vector."""
        return np.asarray(self.unknown, dtype=int)

    @property
    def unknown_names(self) -> tuple[str, ...]:
        return tuple(self.system.param_names[j] for j in self.unknown)

    @property
    def row_names(self) -> tuple[str, ...]:
        """The states whose equations are regressed on, one per row."""
        return tuple(self.system.state_names[i] for i in self.rows)

    def _base(self, base) -> jax.Array:
        if base is None:
            return jnp.asarray(self.system.params)
        base = jnp.asarray(base, dtype=jnp.float64)
        if base.shape != (self.system.n_params,):
            raise ValueError(f"base must have shape ({self.system.n_params},), got {base.shape}")
        return base

    def full_params(self, theta_u: jax.Array, base: jax.Array | None = None) -> jax.Array:
        """The full parameter vector: ``base`` with the unknown entries set to ``theta_u``."""
        theta_u = jnp.asarray(theta_u, dtype=jnp.float64)
        if theta_u.shape != (self.n_unknown,):
            raise ValueError(f"theta_u must have shape ({self.n_unknown},), got {theta_u.shape}")
        return put(self._base(base), self.unknown, theta_u)

    def unknown_params(self, theta: jax.Array) -> jax.Array:
        """``theta_U``: the unknown entries of a full parameter vector."""
        return take(jnp.asarray(theta, dtype=jnp.float64), self.unknown)

    # ------------------------------------------------------------------ the model
    def regressor(self, x: jax.Array, u: jax.Array, base: jax.Array | None = None) -> jax.Array:
        """``phi_i(x, u)`` for every row, ``(n_rows, n_unknown)``: ``d f_rows / d theta_U``.

        Entries of parameters that do not enter a row are zero.
        """
        base = self._base(base)
        jac = jax.jacfwd(
            lambda tu: self.system.dynamics(x, u, put(base, self.unknown, tu))
        )(take(base, self.unknown))
        return take(jac, self.rows)

    def offset(self, x: jax.Array, u: jax.Array, base: jax.Array | None = None) -> jax.Array:
        """``kappa_i(x, u) = f_i - phi_i^T theta_U`` for every row, ``(n_rows,)``."""
        return self.signals(x, u, base)[1]

    def signals(
        self, x: jax.Array, u: jax.Array, base: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """``(phi, kappa)`` at ``(x, u)``: the regressor and the offset of every row."""
        base = self._base(base)
        theta_u = take(base, self.unknown)

        def rows_of_f(tu):
            f = take(self.system.dynamics(x, u, put(base, self.unknown, tu)), self.rows)
            return f, f

        # one forward pass gives the regressor and f; kappa = f - phi theta_U exactly
        # because f is linear in theta_U
        phi, f = jax.jacfwd(rows_of_f, has_aux=True)(theta_u)
        return phi, f - matvec(phi, theta_u)

    # ------------------------------------------------------------------ estimators
    def combination(self) -> np.ndarray:
        """Matrix ``A`` with ``theta_U = A @ concat(theta_g for g in groups)``.

        Encodes ``combine``: for ``"first"`` each parameter is read from the first group
        (row) that holds it, for ``"mean"`` it is the mean over the groups that hold it.
        """
        sizes = [len(g.params) for g in self.groups]
        a = np.zeros((self.n_unknown, sum(sizes)))
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        for j in range(self.n_unknown):
            owners = [
                offsets[k] + g.params.index(j) for k, g in enumerate(self.groups) if j in g.params
            ]
            if self.combine == "first":
                a[j, owners[0]] = 1.0
            else:
                a[j, owners] = 1.0 / len(owners)
        return a


def _parameter_samples(params: np.ndarray, candidates: tuple[int, ...]) -> list[np.ndarray]:
    """The system's parameters and two perturbations of the candidate unknown ones.

    A Hessian can vanish at one point by accident (``theta^3`` at 0), not at three.
    """
    rng = np.random.default_rng(12345)
    out = [np.asarray(params, dtype=np.float64)]
    for _ in range(2):
        theta = out[0].copy()
        idx = list(candidates)
        theta[idx] = theta[idx] * (1.0 + 0.5 * rng.uniform(-1, 1, len(idx))) + 0.3 * rng.uniform(
            -1, 1, len(idx)
        )
        out.append(theta)
    return out


def _analyse(system, states, inputs, thetas, candidates):
    """Jacobian, Hessian and value of ``f`` in the candidate parameters at every sample.

    Returns arrays of shapes ``(T, K, n, c)``, ``(T, K, n, c, c)`` and ``(T, K, n)`` for
    ``T`` parameter samples, ``K`` state/input samples and ``c`` candidates. One compiled
    call: op-by-op dispatch of the nested derivatives is far slower to set up.
    """
    idx = jnp.asarray(candidates)

    def at(x, u, theta):
        def f_c(t):
            return system.dynamics(x, u, theta.at[idx].set(t))

        t = theta[idx]
        return jax.jacfwd(f_c)(t), jax.hessian(f_c)(t), f_c(t)

    out = jax.jit(jax.vmap(jax.vmap(at, in_axes=(0, 0, None)), in_axes=(None, None, 0)))(
        jnp.asarray(states), jnp.asarray(inputs), jnp.asarray(np.stack(thetas))
    )
    return tuple(np.asarray(a) for a in out)


def _check_linear(system, hess, f, rows, unknown, cols) -> None:
    """Raise
    [`NotLinearInParametersError`][asap.estimation._parameterisation.NotLinearInParametersError]
    unless ``d2 f_rows / d theta_U2 = 0``.

    ``hess`` and ``f`` come from [`_analyse`][asap.estimation._parameterisation._analyse]; ``cols``
    locate ``unknown`` among its candidates. The test is exact for a linear map, whose Hessian
    vanishes identically.
    """
    hess = hess[:, :, list(rows)][..., cols, :][..., cols]
    f = f[:, :, list(rows)]
    worst = np.where(np.isfinite(hess), np.abs(hess), np.inf).max(axis=(0, 1))
    scale = 1.0 + float(np.max(np.abs(f[np.isfinite(f)]), initial=0.0))
    bad = np.argwhere(worst > 1e-8 * scale)
    if bad.size:
        r, j, k = (int(i) for i in bad[0])
        names = system.param_names
        state = system.state_names[rows[r]]
        which = (
            f"parameter '{names[unknown[j]]}'"
            if j == k
            else f"the product of parameters '{names[unknown[j]]}' and '{names[unknown[k]]}'"
        )
        raise NotLinearInParametersError(
            f"the model '{system.name}' is not linear in its unknown parameters: the equation "
            f"of state '{state}' depends nonlinearly on {which} (|d2f/dtheta2| reaches "
            f"{worst[r, j, k]:.3g}). A linear parametric model (eq. 11) needs "
            "f = phi(x, u)^T theta + kappa(x, u): reparameterise (lump products and ratios "
            "into new parameters, overparameterising if needed, as the paper does for "
            "(27)-(29)), or treat the parameter as known (leave it out of unknown=...)."
        )
