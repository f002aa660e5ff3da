"""Estimation for models ``M(x, theta) xdot = F(x, u, theta)``, both sides linear in theta.

The inertial parameters of a rigid body enter ``xdot = M^-1 F`` nonlinearly, but both sides
of ``M xdot = F`` linearly (the regressor form of adaptive robot control, Slotine & Li);
that form is filtered here so that no acceleration is measured.

Derivation. Row ``i``, ``sum_k M_ik(x, theta) xdot_k = F_i(x, u, theta)``, holds ``xdot``
in the products ``M_ik xdot_k = d/dt (M_ik x_k) - (dM_ik/dt) x_k``. If ``M`` depends only
on states ``x_l`` whose equations are explicit and free of the unknown parameters (a unit
row ``l`` of ``M`` and ``F_l`` without ``theta_U``: the configuration, with ``qdot = v``),
``dM_ik/dt = sum_l (dM_ik/dx_l) F_l(x, u)`` is known from the measured state, and the row
reads

    d/dt p_i = g_i,    p_i = sum_k M_ik x_k,    g_i = F_i + sum_k (dM_ik/dt) x_k,

both linear in ``theta_U``: with ``theta_bar = (theta_U, 1)``, ``p_i = theta_bar^T P_i(x)``
and ``g_i = theta_bar^T G_i(x, u)`` (a regressor and a ``theta_U``-free offset each, by
automatic differentiation: exact for a linear model). ``1/(s + a)`` applied to the row
gives ``s/(s+a) p_i = 1/(s+a) g_i``, that is ``theta_bar^T W_i = 0`` with

    W_i = s/(s+a) P_i - 1/(s+a) G_i = P_i - eta_i,    eta_i' = -a eta_i + G_i + a P_i.

Split ``P_i = (Pi_i, pi0_i)``, ``G_i = (Gamma_i, gamma0_i)``, ``W_i = (-phi_f,i, z_i)``:

    z_i = s/(s+a) pi0_i - 1/(s+a) gamma0_i = theta_U^T phi_f,i,
    phi_f,i = 1/(s+a) Gamma_i - s/(s+a) Pi_i,

from measured states and inputs only. An explicit row (``M_i = e_i^T``) has
``P_i = (0, x_i)``, ``G_i = (phi_i, kappa_i)``: the filter of
[`RegressionFilter`][asap.estimation._filters.RegressionFilter].

Sampling. ``eta`` is propagated with the exact discretisation of
[`lowpass_coefficients`][asap.estimation._filters.lowpass_coefficients] (``s = G + a P`` held
at the period's start, ``"zoh"``, or linear between its ends, ``"foh"``, with the input
held over the period). The residual ``e = theta_bar^T (P - eta)`` obeys
``e' = -a e + sigma - sigma_held``, ``sigma = theta_bar^T s = p_i' + a p_i``, so
``|e| <= ts max|sigma'| / a`` (``O(ts)``, zero-order hold) or ``ts^2 max|sigma''| / (8 a)``
(``O(ts^2)``, first-order hold). The first measurement primes ``eta = P(x_0)``:
``W(t_0) = 0``, and the identity holds from ``t_0`` with no transient.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._linalg import all_finite, matvec, put, take
from asap.estimation._filters import RegressionFilter, lowpass_coefficients
from asap.estimation._online import OnlineEstimator
from asap.estimation._parameterisation import (
    EstimatorGroup,
    LinearParameterisation,
    NotLinearInParametersError,
)
from asap.system import System

MassMatrix = Callable[[jax.Array, jax.Array], jax.Array]
Forces = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def _full_mass(mass_matrix: MassMatrix, n: int, x: jax.Array, theta: jax.Array) -> jax.Array:
    """``M`` over all ``n`` equations: a block of the last rows gets unit rows above it."""
    m = jnp.asarray(mass_matrix(x, theta))
    k = n - m.shape[0]
    return m if k == 0 else jnp.block([[jnp.eye(k), jnp.zeros((k, n - k))],
                                       [jnp.zeros((n - k, k)), m]])


def _explicit_dynamics(mass_matrix: MassMatrix, forces: Forces, n: int, x, u, theta):
    """``xdot = M^-1 F``: the model as a [`System`][asap.system.System] sees it."""
    m, f = jnp.asarray(mass_matrix(x, theta)), forces(x, u, theta)
    r = m.shape[0]
    # a block of the last rows: the explicit equations above it need no solve
    return jnp.concatenate([f[: n - r], jnp.linalg.solve(m, f[n - r :])])


def _indices(arg: str, value, names: tuple[str, ...]) -> tuple[int, ...]:
    """Indices from names or integers, in the order given, without duplicates."""
    items = (value,) if isinstance(value, str | int | np.integer) else tuple(value)
    lookup = {**{k: k for k in range(len(names))}, **{name: k for k, name in enumerate(names)}}
    bad = [i for i in items if isinstance(i, bool) or i not in lookup]
    if bad or not items or len(set(items)) != len(items):
        raise ValueError(f"{arg} must be distinct names of {names} or indices "
                         f"0..{len(names) - 1}, got {items}")
    return tuple(lookup[i] for i in items)


def _parameter_samples(params: np.ndarray, candidates: tuple[int, ...]) -> np.ndarray:
    """The parameter values and two perturbations of the candidates, ``(3, p)``: a second
    derivative can vanish at one point by accident (``theta^3`` at 0), not at three."""
    rng, idx, k = np.random.default_rng(12345), list(candidates), len(candidates)
    out = np.tile(np.asarray(params, dtype=np.float64), (3, 1))
    for t in out[1:]:
        t[idx] = t[idx] * (1 + 0.5 * rng.uniform(-1, 1, k)) + 0.3 * rng.uniform(-1, 1, k)
    return out


def _analyse(mass, forces, states, inputs, thetas, candidates):
    """``M``, ``F``, their first and second derivatives in the candidate parameters and
    ``dM/dx``, at every parameter sample ``T`` and state/input sample ``K``, in one
    compiled call: shapes ``(T, K, ...)``."""
    idx = jnp.asarray(candidates)

    def at(x, u, theta):
        def both(t):
            full = theta.at[idx].set(t)
            return mass(x, full), forces(x, u, full)

        t = theta[idx]
        return (both(t), jax.jacfwd(both)(t), jax.jacfwd(jax.jacfwd(both))(t),
                jax.jacfwd(lambda y: mass(y, theta))(x))

    run = jax.jit(jax.vmap(jax.vmap(at, in_axes=(0, 0, None)), in_axes=(None, None, 0)))
    out = run(jnp.asarray(states), jnp.asarray(inputs), jnp.asarray(thetas))
    return jax.tree_util.tree_map(np.asarray, out)


@dataclass(frozen=True, eq=False)
class ImplicitParameterisation(LinearParameterisation):
    """A model ``M(x, theta) xdot = F(x, u, theta)`` with ``M`` and ``F`` linear in ``theta_U``.

    It has the rows, unknown parameters and estimator groups of a
    [`LinearParameterisation`][asap.estimation._parameterisation.LinearParameterisation], so
    that [`ImplicitEstimator`][asap.estimation._implicit.ImplicitEstimator] runs the same RLS;
    its regression signals, ``regression_signals``, need no acceleration (module notes).
    ``system`` is the explicit model ``xdot = M^-1 F`` for a controller (its parameters enter
    it nonlinearly, which SAC does not mind).

    Parameters
    ----------
    mass_matrix:
        ``mass_matrix(x, theta)``: ``(n, n)``, or the ``(r, r)`` block of the last ``r``
        equations and rates (``x = (q, v)`` with ``M(q) vdot = F``), the first ``n - r``
        equations then being explicit, ``xdot_l = F_l``.
    forces:
        ``forces(x, u, theta) -> (n,)``, affine in ``u``.
    n_states, n_inputs:
        Dimensions ``n`` and ``m``.
    params:
        Parameter values (a sequence, or a mapping name -> value).
    rows:
        Equations to regress on (state names or indices). By default every equation
        that depends on an unknown parameter.
    unknown:
        Parameters to estimate, in the order of ``theta_U``. By default every parameter
        that enters a selected equation.
    joint:
        ``True`` (default): one estimator over all rows. Rigid-body lumps are shared by
        rows, and a row can be homogeneous in ``theta_U`` (a pendulum's holds only the
        ratio of its lumps), so rows are rarely identifiable alone. ``False``: one
        estimator per row, refused if a row is homogeneous.
    combine:
        As for [`LinearParameterisation`][asap.estimation._parameterisation.LinearParameterisation].
    **options:
        Keywords of [`System`][asap.system.System] (``state_names``, ``input_names``,
        ``param_names``, ``input_bounds``, ``name``, ``sample_states``, ``state_scale``).

    Raises
    ------
    NotLinearInParametersError
        If ``M`` or ``F`` of a selected row is not linear in ``theta_U`` (second derivatives
        at the sample states and inputs, at the parameters and two perturbations of them).
    ValueError
        For wrong shapes, a singular ``M`` at a sample state, a selected row whose ``M``
        depends on a state whose rate is not an explicit equation free of ``theta_U``, or
        rows that fix ``theta_U`` only up to a scale.
    """

    mass_matrix: MassMatrix
    forces: Forces
    explicit_states: tuple[int, ...]  # the states M may depend on: xdot_l = F_l, no theta_U

    def __init__(
        self,
        mass_matrix: MassMatrix,
        forces: Forces,
        n_states: int,
        n_inputs: int,
        params: Sequence[float] | Mapping[str, float] | np.ndarray = (),
        *,
        rows: Sequence[int | str] | int | str | None = None,
        unknown: Sequence[int | str] | int | str | None = None,
        joint: bool = True,
        combine: str = "first",
        **options: Any,
    ) -> None:
        if not callable(mass_matrix) or not callable(forces):
            raise TypeError("mass_matrix(x, theta) and forces(x, u, theta) must be callable")
        if combine not in ("first", "mean"):
            raise ValueError(f"combine must be 'first' or 'mean', got {combine!r}")
        # names, parameters and sample states as the System will hold them
        draft = System(lambda x, u, t: x, n_states, n_inputs, params, check=False, **options)
        if draft.n_params == 0:
            raise ValueError(f"the model '{draft.name}' has no parameters to estimate")
        _check_shapes(mass_matrix, forces, draft)
        n = draft.n_states
        states = draft.default_sample_states()
        candidates = (_indices("unknown", unknown, draft.param_names) if unknown is not None
                      else tuple(range(draft.n_params)))
        thetas = _parameter_samples(draft.params, candidates)
        (m, f), (dm, df), (d2m, d2f), dmdx = _analyse(
            functools.partial(_full_mass, mass_matrix, n), forces, states,
            draft.sample_inputs(states.shape[0]), thetas, candidates,
        )
        _check_invertible(draft, m[0], states)  # at the given parameter values
        # (n, candidates): the parameter enters the equation through M or F
        enters = np.any((dm != 0) | ~np.isfinite(dm), axis=(0, 1, 3)) | np.any(
            (df != 0) | ~np.isfinite(df), axis=(0, 1))
        rows_, keep = _select(draft, enters, rows, unknown is not None, candidates)
        unknown_ = tuple(candidates[k] for k in keep)
        _check_linear(draft, d2m, d2f, m, f, rows_, unknown_, keep)
        explicit = tuple(
            int(i) for i in range(n)
            if np.allclose(m[:, :, i], np.eye(n)[i], rtol=0, atol=1e-12)
            and not enters[i, keep].any()
        )
        _check_mass_reads_explicit_states(draft, dmdx, rows_, explicit)
        structure = enters[np.ix_(list(rows_), keep)]
        homogeneous = _homogeneous(m, f, dm[..., keep], df[..., keep], thetas[:, list(unknown_)])
        groups = _groups(draft, rows_, structure, [homogeneous[i] for i in rows_], joint)
        # compiled once: the System's checks run it op by op otherwise, and a linear
        # solve is many small operations to compile
        system = System(jax.jit(functools.partial(_explicit_dynamics, mass_matrix, forces, n)),
                        n_states, n_inputs, params, **options)
        for key, value in (("system", system), ("rows", rows_), ("unknown", unknown_),
                           ("joint", bool(joint)), ("combine", combine), ("groups", groups),
                           ("structure", structure), ("mass_matrix", mass_matrix),
                           ("forces", forces), ("explicit_states", explicit)):
            object.__setattr__(self, key, value)

    def momentum(self, x: jax.Array, u: jax.Array, theta: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(p, g)`` of every row at the full parameter vector ``theta``, ``(n_rows,)`` each.

        ``p_i = sum_k M_ik(x) x_k`` and its rate along the model,
        ``g_i = F_i + sum_k (dM_ik/dt) x_k``, with ``dM/dt`` from the explicit equations
        ``xdot_l = F_l`` of the states ``M`` depends on.
        """
        f = self.forces(x, u, theta)
        rates = put(jnp.zeros_like(x), self.explicit_states, take(f, self.explicit_states))
        # x is held in the product, so the tangent is (dM/dx . xdot) x and not d/dt (M x)
        n = self.system.n_states
        p, dmx = jax.jvp(lambda y: matvec(take(_full_mass(self.mass_matrix, n, y, theta),
                                               self.rows), x), (x,), (rates,))
        return p, take(f, self.rows) + dmx

    def regression_signals(
        self, x: jax.Array, u: jax.Array, base: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """``(P, G)``, ``(n_rows, n_unknown + 1)``: ``p = P (theta_U, 1)``, ``g = G (theta_U, 1)``.

        The last column is the ``theta_U``-free offset, at the known parameters of
        ``base`` (default the system's values); exact whatever ``theta_U`` is.
        """
        base = self._base(base)
        theta_u = take(base, self.unknown)

        def both(tu):
            pg = self.momentum(x, u, put(base, self.unknown, tu))
            return pg, pg

        (jp, jg), (p, g) = jax.jacfwd(both, has_aux=True)(theta_u)
        return (jnp.concatenate([jp, (p - matvec(jp, theta_u))[:, None]], axis=1),
                jnp.concatenate([jg, (g - matvec(jg, theta_u))[:, None]], axis=1))

    def regressor(self, x: jax.Array, u: jax.Array, base: jax.Array | None = None) -> jax.Array:
        """Refused: ``xdot = M^-1 F`` is not linear in ``theta_U`` (see ``regression_signals``)."""
        raise TypeError("an ImplicitParameterisation has no regressor of xdot, which is not "
                        "linear in theta_U: ImplicitEstimator filters its regression_signals "
                        "(OnlineEstimator cannot)")

    def signals(
        self, x: jax.Array, u: jax.Array, base: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """Refused, as ``regressor``."""
        return self.regressor(x, u, base)


def _check_shapes(mass_matrix: MassMatrix, forces: Forces, draft: System) -> None:
    n, m, p = draft.n_states, draft.n_inputs, draft.n_params
    like = [jax.ShapeDtypeStruct((k,), jnp.float64) for k in (n, m, p)]
    try:
        mass = jax.eval_shape(mass_matrix, like[0], like[2])
        force = jax.eval_shape(forces, *like)
    except Exception as exc:  # noqa: BLE001 - re-raised with the shapes that were given
        raise TypeError(
            f"mass_matrix(x, theta) or forces(x, u, theta) failed on x of shape ({n},), u of "
            f"shape ({m},), theta of shape ({p},): {exc}"
        ) from exc
    shape = tuple(getattr(mass, "shape", ()))
    if len(shape) != 2 or shape[0] != shape[1] or not 1 <= shape[0] <= n:
        raise ValueError(f"mass_matrix must return a ({n}, {n}) matrix, or the (r, r) block "
                         f"of the last r < {n} equations, got shape {shape}")
    if tuple(getattr(force, "shape", ())) != (n,):
        raise ValueError(f"forces must return shape ({n},), got {getattr(force, 'shape', ())}")
    if not all(jnp.issubdtype(out.dtype, jnp.floating) for out in (mass, force)):
        raise TypeError(f"mass_matrix and forces must return floating-point values, got "
                        f"{mass.dtype} and {force.dtype}: write 1.0 rather than 1")


def _select(draft: System, enters: np.ndarray, rows, unknown_given: bool, candidates):
    """The rows to regress on and the positions of ``theta_U`` among the candidates."""
    names = draft.state_names
    if rows is None:
        rows_ = tuple(int(i) for i in np.nonzero(enters.any(axis=1))[0])
        if not rows_:
            raise ValueError(f"no equation of '{draft.name}' depends on the parameters "
                             f"{tuple(draft.param_names[j] for j in candidates)}")
    else:
        rows_ = _indices("rows", rows, names)
        for i in rows_:
            if not enters[i].any():
                raise ValueError(f"rows: the equation of '{names[i]}' (row {i}) depends on no "
                                 "unknown parameter; there is nothing to estimate there")
    entering = enters[list(rows_)].any(axis=0)
    if unknown_given and not entering.all():
        missing = [draft.param_names[c] for c, e in zip(candidates, entering, strict=True) if not e]
        raise ValueError(f"unknown: parameter(s) {missing} enter none of the selected "
                         f"equations {tuple(names[i] for i in rows_)}")
    return rows_, [k for k, e in enumerate(entering) if e]


def _homogeneous(m, f, dm, df, theta_u) -> np.ndarray:
    """Per equation: no term of ``M`` or ``F`` is free of ``theta_U`` (then ``z = 0``)."""
    m0 = m - np.einsum("tkijc,tc->tkij", dm, theta_u)
    f0 = f - np.einsum("tkic,tc->tki", df, theta_u)
    tol = 1e-12 * (1.0 + np.abs(m).max() + np.abs(f).max())
    return (np.abs(m0) <= tol).all(axis=(0, 1, 3)) & (np.abs(f0) <= tol).all(axis=(0, 1))


def _groups(draft, rows, structure, homogeneous, joint) -> tuple[EstimatorGroup, ...]:
    names = tuple(draft.state_names[i] for i in rows)
    if joint:
        if all(homogeneous):
            raise ValueError(
                f"every selected equation {names} is homogeneous in the unknown parameters "
                "(no term free of them, such as the input): the data fix theta_U only up to "
                "a scale. Make one parameter known, or select an equation the input drives."
            )
        return (EstimatorGroup(tuple(range(len(rows))), tuple(range(structure.shape[1]))),)
    for name, h in zip(names, homogeneous, strict=True):
        if h:
            raise ValueError(
                f"joint=False: the equation of '{name}' is homogeneous in the unknown "
                "parameters, so alone it fixes only their ratios and its estimate would "
                "drift to zero; estimate the rows jointly (joint=True)"
            )
    return tuple(EstimatorGroup((r,), tuple(int(j) for j in np.nonzero(s)[0]))
                 for r, s in enumerate(structure))


def _check_invertible(draft: System, m: np.ndarray, states: np.ndarray) -> None:
    cond = np.linalg.cond(np.where(np.isfinite(m), m, 0.0)) * np.isfinite(m).all(axis=(1, 2))
    bad = np.nonzero(~(np.isfinite(cond) & (cond > 0) & (cond < 1e12)))[0]
    if bad.size:
        raise ValueError(
            f"the mass matrix of '{draft.name}' is singular or not finite (condition number "
            f"{cond[bad[0]]:.3g}) at the sample state {states[bad[0]].tolist()}: xdot = M^-1 F "
            "needs it invertible; pass sample_states (or state_scale) where it is"
        )


def _check_linear(draft, d2m, d2f, m, f, rows, unknown, keep) -> None:
    """Raise ``NotLinearInParametersError`` unless the selected rows of ``M`` and ``F``
    have vanishing second derivatives in ``theta_U``."""
    scale = 1e-8 * (1.0 + np.abs(m).max() + np.abs(f).max())
    names, states = draft.param_names, draft.state_names
    sel = np.ix_(keep, keep)
    for what, d2 in (("mass matrix", d2m), ("forces", d2f)):
        worst = np.abs(d2[:, :, list(rows)]).max(axis=(0, 1))[..., sel[0], sel[1]]
        bad = np.argwhere(worst > scale)
        if not bad.size:
            continue
        r, *entry, j, k = (int(i) for i in bad[0])
        where = (f"the mass matrix entry of row '{states[rows[r]]}' multiplying the rate of "
                 f"'{states[entry[0]]}'" if entry else f"the force of row '{states[rows[r]]}'")
        which = (f"parameter '{names[unknown[j]]}'" if j == k else "the product of parameters "
                 f"'{names[unknown[j]]}' and '{names[unknown[k]]}'")
        raise NotLinearInParametersError(
            f"the model '{draft.name}' is not linear in its unknown parameters: {where} "
            f"depends nonlinearly on {which} (|d2/dtheta2| reaches "
            f"{worst[(r, *entry, j, k)]:.3g}). M(x, theta) xdot = F(x, u, theta) needs M "
            f"and F linear in theta_U ({what} here): write them in lumped parameters (for "
            "a cart-pole m_c + m_p, m_p l and m_p l^2) and recover the physical ones from "
            "the estimates, or treat the parameter as known (leave it out of unknown=...)."
        )


def _check_mass_reads_explicit_states(draft, dmdx, rows, explicit) -> None:
    """``dM/dt`` of a selected row is computable only through the explicit states' rates."""
    names = draft.state_names
    reads = np.any((dmdx != 0) | ~np.isfinite(dmdx), axis=(0, 1, 3))  # (n rows, n states)
    for i in rows:
        for s in np.nonzero(reads[i])[0]:
            if int(s) not in explicit:
                raise ValueError(
                    f"the mass matrix row of '{names[i]}' depends on the state '{names[s]}', "
                    "whose rate is not given by an explicit equation free of the unknown "
                    "parameters, so its d/dt would need a measured derivative (an "
                    "acceleration). M may depend only on states with a unit row of M and a "
                    "force free of theta_U (the configuration q, with qdot = v): here "
                    f"{tuple(names[j] for j in explicit)}")


class ImplicitFilterState(NamedTuple):
    """The filters' state at the last accepted measurement (a pytree).

    Attributes
    ----------
    eta:
        ``1/(s+a) (G + a P)`` for each row, ``(n_rows, n_unknown + 1)``.
    x_prev, primed:
        As for [`FilterState`][asap.estimation._filters.FilterState].
    """

    eta: jax.Array
    x_prev: jax.Array
    primed: jax.Array


@dataclass(frozen=True, eq=False)
class ImplicitRegressionFilter(RegressionFilter):
    """The filters of the module notes, ``(z, phi_f)`` for every row without accelerations.

    Parameters
    ----------
    parameterisation:
        The implicit model whose rows are filtered.
    ts, pole, hold:
        As for [`RegressionFilter`][asap.estimation._filters.RegressionFilter].
    """

    parameterisation: ImplicitParameterisation

    def __post_init__(self) -> None:
        if not isinstance(self.parameterisation, ImplicitParameterisation):
            raise TypeError("parameterisation must be an ImplicitParameterisation")
        super().__post_init__()

    def init(self) -> ImplicitFilterState:
        lp = self.parameterisation
        return ImplicitFilterState(eta=jnp.zeros((lp.n_rows, lp.n_unknown + 1)),
                                   x_prev=jnp.zeros(lp.system.n_states), primed=jnp.asarray(False))

    def step(
        self, state: ImplicitFilterState, x: jax.Array, u_prev: jax.Array,
        base: jax.Array | None = None,
    ) -> tuple[ImplicitFilterState, jax.Array, jax.Array, jax.Array]:
        """As [`RegressionFilter.step`][asap.estimation._filters.RegressionFilter.step]: the
        filters at ``t_k``, ``z`` ``(n_rows,)``, ``phi_f`` ``(n_rows, n_unknown)`` and ``valid``."""
        lp = self.parameterisation
        x = jnp.asarray(x, dtype=jnp.float64)
        u_prev = jnp.asarray(u_prev, dtype=jnp.float64)
        if x.shape != (lp.system.n_states,) or u_prev.shape != (lp.system.n_inputs,):
            raise ValueError(f"x must have shape ({lp.system.n_states},) and u_prev "
                             f"({lp.system.n_inputs},), got {x.shape} and {u_prev.shape}")
        a = self.pole
        decay, w0, w1 = lowpass_coefficients(a, self.ts, self.hold)
        # both ends in one batched pass: P at t_k is needed by either hold
        ps, gs = jax.vmap(lambda y: lp.regression_signals(y, u_prev, base))(
            jnp.stack([state.x_prev, x]))
        drive = gs + a * ps
        eta = decay * state.eta + w0 * drive[0]
        if self.hold == "foh":
            eta = eta + w1 * drive[1]
        w = ps[1] - eta  # theta_bar^T w = 0: w = (-phi_f, z)
        z, phi_f = w[:, -1], -w[:, :-1]

        finite_x = all_finite(x)
        valid = state.primed & finite_x & all_finite(u_prev, eta, ps[1])
        prime_now = ~state.primed & finite_x
        accept = valid | prime_now
        new = ImplicitFilterState(eta=jnp.where(prime_now, ps[1], eta), x_prev=x,
                                  primed=jnp.asarray(True))
        out = jax.tree_util.tree_map(lambda n, o: jnp.where(accept, n, o), new, state)
        out = out._replace(primed=accept)  # a bad measurement unprimes: the next restarts
        return out, jnp.where(valid, z, jnp.nan), jnp.where(valid, phi_f, jnp.nan), valid


@dataclass(frozen=True, eq=False)
class ImplicitEstimator(OnlineEstimator):
    """An [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] for an
    [`ImplicitParameterisation`][asap.estimation._implicit.ImplicitParameterisation].

    The same RLS groups, diagnostics and interface (``init``, ``update(state, x, u_prev)``,
    ``estimate``), so that [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] takes it; its filters
    are an [`ImplicitRegressionFilter`][asap.estimation._implicit.ImplicitRegressionFilter]
    and ``state.filters`` an [`ImplicitFilterState`][asap.estimation._implicit.ImplicitFilterState].

    Parameters
    ----------
    parameterisation:
        The implicit model.
    rls, ts, pole, hold, excitation_window:
        As for [`OnlineEstimator`][asap.estimation._online.OnlineEstimator].
    """

    parameterisation: ImplicitParameterisation

    def __post_init__(self) -> None:
        if not isinstance(self.parameterisation, ImplicitParameterisation):
            raise TypeError("parameterisation must be an ImplicitParameterisation (an "
                            "explicit LinearParameterisation goes to OnlineEstimator)")
        super().__post_init__()
        object.__setattr__(self, "_filter", ImplicitRegressionFilter(
            self.parameterisation, self.ts, self.pole, self.hold))
