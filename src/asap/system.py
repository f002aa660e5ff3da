"""Control-affine models, eq. (1): ``xdot = f(x, u, theta) = g(x, theta) + h(x, theta) u``.

A user writes ``dynamics(x, u, theta) -> xdot`` as a plain JAX function;
[`System`][asap.system.System] derives the drift ``g``, the input matrix ``h`` and every derivative
the controllers need by automatic differentiation, and checks on sample points that the model really
is affine in ``u`` (second-order SAC, eq. (10), is derived for that class only).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_bounds, as_names, as_vector
from asap.dependence import read_states

Dynamics = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class NotControlAffineError(ValueError):
    """The dynamics are not affine in (some of) the inputs."""


@dataclass(frozen=True, eq=False)
class System:
    """A control-affine model ``xdot = dynamics(x, u, theta)``, eq. (1).

    Parameters
    ----------
    dynamics:
        ``dynamics(x, u, theta) -> xdot``, a pure JAX function of a state ``(n,)``,
        an input ``(m,)`` and a parameter vector ``(p,)``. It must be affine in ``u``.
    n_states, n_inputs:
        Dimensions ``n`` and ``m``.
    params:
        The parameter values ``theta`` (a sequence, or a mapping name -> value, in
        which case its keys become ``param_names``).
    state_names, input_names, param_names:
        Names used in results and error messages.
    input_bounds:
        ``(lower, upper)`` box bounds on ``u`` (scalars or ``(m,)``); ``None`` is unbounded.
    sample_states:
        ``(k, n)`` states at which the control-affine check runs. By default, states
        drawn from ``N(0, state_scale^2)`` with a fixed seed.
    state_scale:
        Scale of the default sample states (a scalar or ``(n,)``).
    name:
        A label for results and plots.
    """

    dynamics: Dynamics
    n_states: int
    n_inputs: int
    params: np.ndarray
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    param_names: tuple[str, ...] = ()
    input_bounds: tuple[np.ndarray, np.ndarray] | None = None
    name: str = "system"
    sample_states: np.ndarray | None = field(default=None, repr=False)
    state_scale: float | np.ndarray = 1.0

    def __init__(
        self,
        dynamics: Dynamics,
        n_states: int,
        n_inputs: int,
        params: Sequence[float] | Mapping[str, float] | np.ndarray = (),
        *,
        state_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        param_names: Sequence[str] | None = None,
        input_bounds=None,
        name: str = "system",
        sample_states=None,
        state_scale: float | Sequence[float] = 1.0,
        check: bool = True,
    ) -> None:
        if not callable(dynamics):
            raise TypeError(f"dynamics must be callable f(x, u, theta), got {dynamics!r}")
        for arg, value in (("n_states", n_states), ("n_inputs", n_inputs)):
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{arg} must be a positive integer, got {value!r}")
        if isinstance(params, Mapping):
            if param_names is not None and tuple(param_names) != tuple(params):
                raise ValueError("param_names must match the keys of params when both are given")
            param_names = tuple(params)
            params = list(params.values())
        theta = as_vector("params", params) if len(np.atleast_1d(params)) else np.zeros(0)
        set_ = object.__setattr__
        set_(self, "dynamics", dynamics)
        set_(self, "n_states", int(n_states))
        set_(self, "n_inputs", int(n_inputs))
        set_(self, "params", theta)
        set_(self, "state_names", as_names("state_names", state_names, n_states, "x"))
        set_(self, "input_names", as_names("input_names", input_names, n_inputs, "u"))
        set_(self, "param_names", as_names("param_names", param_names, theta.size, "theta"))
        set_(self, "input_bounds", as_bounds("input_bounds", input_bounds, n_inputs))
        set_(self, "name", str(name))
        scale = np.broadcast_to(np.asarray(state_scale, dtype=np.float64), (n_states,)).copy()
        set_(self, "state_scale", scale)
        if sample_states is not None:
            sample_states = np.atleast_2d(np.asarray(sample_states, dtype=np.float64))
            if sample_states.shape[1] != n_states:
                raise ValueError(
                    f"sample_states must have shape (k, {n_states}), got {sample_states.shape}"
                )
        set_(self, "sample_states", sample_states)
        if check:
            self._check()

    # ------------------------------------------------------------------ derived maps
    @property
    def n_params(self) -> int:
        return int(self.params.size)

    @functools.cached_property
    def states_read(self) -> tuple[int, ...]:
        """The indices of the states ``f`` can depend on, ascending.

        Read from the structure of ``dynamics``
        ([`asap.dependence.read_states`][asap.dependence.read_states]),
        not from sample values: a state left out is one ``f`` never reads, such as a
        mobile robot's position. Derivatives with respect to the other states are zero
        everywhere, so [`asap.adjoint`][asap.adjoint] does not take them.
        """
        return read_states(self.dynamics, self.n_states, self.n_inputs, self.n_params)

    @property
    def lower(self) -> np.ndarray:
        return self.input_bounds[0]

    @property
    def upper(self) -> np.ndarray:
        return self.input_bounds[1]

    def f(self, x: jax.Array, u: jax.Array, theta: jax.Array) -> jax.Array:
        """The vector field ``f(x, u, theta)`` of eq. (1)."""
        return self.dynamics(x, u, theta)

    def drift(self, x: jax.Array, theta: jax.Array) -> jax.Array:
        """``g(x, theta)`` of eq. (1): the vector field at ``u = 0``."""
        return self.dynamics(x, jnp.zeros(self.n_inputs), theta)

    def input_matrix(self, x: jax.Array, theta: jax.Array) -> jax.Array:
        """``h(x, theta)`` of eq. (1), ``(n, m)``: the Jacobian of ``f`` in ``u``."""
        return jax.jacfwd(self.dynamics, argnums=1)(x, jnp.zeros(self.n_inputs), theta)

    def state_jacobian(self, x: jax.Array, u: jax.Array, theta: jax.Array) -> jax.Array:
        """``df/dx`` at ``(x, u)``, ``(n, n)``."""
        return jax.jacfwd(self.dynamics, argnums=0)(x, u, theta)

    def with_params(self, params) -> System:
        """The same model with other parameter values (e.g. the true plant)."""
        theta = as_vector("params", params, self.n_params)
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        object.__setattr__(new, "params", theta)
        return new

    def saturate(self, u: jax.Array) -> jax.Array:
        """Clip ``u`` to the input bounds."""
        return jnp.clip(u, jnp.asarray(self.lower), jnp.asarray(self.upper))

    def saturate_at(self, x: jax.Array, u: jax.Array, hold) -> jax.Array:
        """``u`` cut to what the model admits when held for ``hold`` seconds from ``x``:
        the input box here; a model with actuator states
        ([`asap.actuators.ActuatedSystem`][asap.actuators.ActuatedSystem]) also keeps
        their positions in bounds."""
        return self.saturate(u)

    def project_controls(
        self, x0: jax.Array, controls: jax.Array, dt: float, samples_per_step: int = 1
    ) -> jax.Array:
        """A plan of held inputs ``(N, m)`` from ``x0`` made admissible: unchanged here
        (SAC saturates each action as it writes it); see
        [`asap.actuators.ActuatedSystem.project_controls`][asap.actuators.ActuatedSystem.project_controls]."""
        return controls

    # ------------------------------------------------------------------ checks
    def default_sample_states(self, count: int = 8, seed: int = 0) -> np.ndarray:
        """``sample_states``, or ``count`` states drawn from ``N(0, state_scale^2)``."""
        return draw_states(self.sample_states, self.state_scale, count, seed)

    def sample_inputs(self, count: int, seed: int = 1) -> np.ndarray:
        """``count`` inputs drawn uniformly in the input box (``[-1, 1]`` where unbounded)."""
        return draw_inputs(self.lower, self.upper, count, seed)

    def _check(self) -> None:
        states = self.default_sample_states()
        inputs = self.sample_inputs(states.shape[0])
        theta = jnp.asarray(self.params)
        try:
            xdot = jax.vmap(lambda x, u: self.dynamics(x, u, theta))(
                jnp.asarray(states), jnp.asarray(inputs)
            )
        except Exception as exc:  # noqa: BLE001 - re-raised with context
            raise TypeError(
                f"dynamics(x, u, theta) failed on x of shape ({self.n_states},), u of shape "
                f"({self.n_inputs},), theta of shape ({self.n_params},): {exc}"
            ) from exc
        if xdot.shape != (states.shape[0], self.n_states):
            raise ValueError(
                f"dynamics must return an array of shape ({self.n_states},), "
                f"got {xdot.shape[1:]}"
            )
        if not jnp.issubdtype(xdot.dtype, jnp.floating):
            raise TypeError(
                f"dynamics must return floating-point values, got {xdot.dtype}: write "
                "1.0 rather than 1, or return jnp.asarray(..., dtype=float)"
            )
        if not bool(jnp.all(jnp.isfinite(xdot))):
            raise ValueError(
                "dynamics returned non-finite values at the sample states; pass "
                "sample_states (or state_scale) where the model is defined"
            )
        check_reads_only_its_params(self, states, inputs, xdot)
        check_control_affine(self, states, inputs)


def draw_states(given, scale: np.ndarray, count: int, seed: int) -> np.ndarray:
    """The states a model's checks run at: ``given`` if any, else ``count`` draws from
    ``N(0, scale^2)`` with a fixed ``seed``."""
    if given is not None:
        return given
    rng = np.random.default_rng(seed)
    return rng.standard_normal((count, np.size(scale))) * scale


def draw_inputs(lower: np.ndarray, upper: np.ndarray, count: int, seed: int) -> np.ndarray:
    """``count`` inputs drawn uniformly in the box (``[-1, 1]`` where it is unbounded)."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(lower), lower, -1.0)
    hi = np.where(np.isfinite(upper), upper, 1.0)
    return lo + (hi - lo) * rng.random((count, np.size(lower)))


def check_reads_only_its_params(system: System, states, inputs, xdot) -> None:
    """Raise ``ValueError`` if ``dynamics`` reads parameters beyond the ``p`` given.

    JAX clamps an index past the end of an array, so a model that reads ``theta[1]``
    given one parameter silently sees ``theta[0]`` twice. The model is evaluated with
    ``theta`` extended by NaN: if a NaN reaches the output, the model read past the end.
    A model that cannot take a longer ``theta`` (it unpacks it, say) cannot read past
    its end either, and passes.
    """
    extended = jnp.concatenate([jnp.asarray(system.params), jnp.full(2, jnp.nan)])
    try:
        wide = jax.vmap(lambda x, u: system.dynamics(x, u, extended))(
            jnp.asarray(states), jnp.asarray(inputs)
        )
    except Exception:  # noqa: BLE001 - a model that refuses a longer theta is fine
        return
    if wide.shape == xdot.shape and not bool(jnp.all(jnp.isfinite(wide))):
        raise ValueError(
            f"the model '{system.name}' reads more parameters than the {system.n_params} "
            f"given (params {list(system.param_names)}): JAX would clamp theta[{system.n_params}] "
            "and later to the last one. Pass every parameter the model reads (and index "
            "theta from the start, not with theta[-1])."
        )


def input_extremes(system: System) -> tuple[np.ndarray, np.ndarray]:
    """Inputs at the ends of the input box, where a clip or a saturation inside a model
    shows (an unbounded side is taken at 10): ``(single, corners)``, each input alone at
    its lower and its upper end ``(2 m, m)``, and the box's corners ``(2^m, m)`` (for
    ``m <= 6``; the single ones otherwise)."""
    lo = np.where(np.isfinite(system.lower), system.lower, -10.0)
    hi = np.where(np.isfinite(system.upper), system.upper, 10.0)
    m = system.n_inputs
    single = np.zeros((2 * m, m))
    for j in range(m):
        single[2 * j, j], single[2 * j + 1, j] = lo[j], hi[j]
    if m > 6:
        return single, single
    grid = np.array(np.meshgrid(*([[0.0, 1.0]] * m), indexing="ij")).reshape(m, -1).T
    return single, lo + (hi - lo) * grid


def check_control_affine(system: System, states: np.ndarray, inputs: np.ndarray) -> None:
    """Raise [`NotControlAffineError`][asap.system.NotControlAffineError] unless ``f`` is affine in
    ``u`` at the samples.

    Two tests, both exact for an affine map: the second derivative of ``f`` in ``u``
    vanishes at the sample inputs, and ``f(x, u) = f(x, 0) + h(x) u`` holds at the ends
    and corners of the input box (a model that clips or saturates its input has a zero
    second derivative almost everywhere, but is not affine over the box).
    """
    theta = jnp.asarray(system.params)
    d2f = jax.vmap(lambda x, u: jax.hessian(system.dynamics, argnums=1)(x, u, theta))(
        jnp.asarray(states), jnp.asarray(inputs)
    )  # (k, n, m, m)
    xdot = jax.vmap(lambda x, u: system.dynamics(x, u, theta))(
        jnp.asarray(states), jnp.asarray(inputs)
    )
    scale = 1.0 + float(jnp.max(jnp.abs(xdot)))
    curvature = np.asarray(jnp.max(jnp.abs(d2f), axis=(0, 1)))  # (m, m)
    bad = np.argwhere(curvature > 1e-8 * scale)
    if bad.size:
        j, k = (int(i) for i in bad[0])
        which = system.input_names[j]
        other = "" if j == k else f" (coupled with input '{system.input_names[k]}')"
        raise NotControlAffineError(
            f"the model '{system.name}' is not control-affine in input '{which}' "
            f"(input {j}){other}: |d2f/du2| reaches {curvature[j, k]:.3g}. Single-action "
            "control needs f(x, u) = g(x) + h(x) u. Introduce virtual inputs that enter "
            "affinely (for example w = u^2, or the nonlinear input map as a whole) and map "
            "them back to the physical inputs, or linearise the input map about the "
            "nominal control."
        )
    single, corners = input_extremes(system)

    def affine_gap(x, points):
        zero = jnp.zeros(system.n_inputs)
        g = system.dynamics(x, zero, theta)
        h = jax.jacfwd(system.dynamics, argnums=1)(x, zero, theta)
        f = jax.vmap(lambda u: system.dynamics(x, u, theta))(points)
        return jnp.max(jnp.abs(f - g - points @ h.T), axis=1), jnp.max(jnp.abs(f))

    for points, alone in ((single, True), (corners, False)):
        gaps, sizes = jax.vmap(affine_gap, in_axes=(0, None))(
            jnp.asarray(states), jnp.asarray(points)
        )
        gap = np.asarray(jnp.max(gaps, axis=0))  # per input point
        size = 1.0 + float(jnp.max(sizes))
        bad = np.nonzero(gap > 1e-8 * max(scale, size))[0]
        if bad.size:
            i = int(bad[0])
            where = (
                f"input '{system.input_names[i // 2]}' at its "
                f"{'lower' if i % 2 == 0 else 'upper'} bound" if alone
                else "a corner of the input box"
            )
            raise NotControlAffineError(
                f"the model '{system.name}' is not control-affine over its input bounds: "
                f"f(x, u) departs from f(x, 0) + h(x) u by {gap[i]:.3g} with {where}. A "
                "clip, saturation or other nonlinearity of u inside the model breaks "
                "single-action control: give the bounds as input_bounds instead, or "
                "introduce virtual inputs that enter affinely."
            )
