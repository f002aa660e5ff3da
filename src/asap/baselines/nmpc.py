"""Nonlinear MPC with CasADi and IPOPT: the baseline a user would pick instead of SAC.

The optimal control problem over ``N = horizon / ts`` intervals, at the sample ``t``
with the measured state ``x``::

    min   sum_{k=0}^{N-1} ts (1/2 e_k^T Q e_k + 1/2 u_k^T R u_k) + 1/2 e_N^T P e_N
    s.t.  x_0 = x,  x_{k+1} = RK4(f(., u_k, theta), x_k, ts)       (multiple shooting)
          lower <= u_k <= upper
          |u_0 - u_prev| <= rate ts,  |u_{k+1} - u_k| <= rate ts     (if rate limits)

with ``e_k = x_k - x_d(t + k ts)`` (angle states wrapped), i.e. the tracking cost of the
SAC studies ([`QuadraticTrackingCost`][asap.cost.QuadraticTrackingCost], whose ``1/2`` is kept) as a
left Riemann sum on the shooting grid, plus a control weight ``R``. The first control
is applied for one sample, then the problem is solved again from the next state,
warm-started from the previous solution shifted by one interval.

The measured state, the model parameters ``theta``, the reference on the grid and the
previous control are parameters of one NLP built once, so that the certainty-equivalent
adaptive variant ([`run_nmpc`][asap.baselines.nmpc.run_nmpc] with an ``estimator``) passes new
estimates each sample without rebuilding anything.

The model must be available as CasADi expressions.
[`glider_dynamics_casadi`][asap.baselines.nmpc.glider_dynamics_casadi] is
the CasADi transcription of
[`asap.models.glider.glider_dynamics`][asap.models.glider.glider_dynamics] (the 18 lumped
parameters), term for term (the regressor of (27)-(29) times ``theta``, the same
smoothing at rest), and [`fish_dynamics_casadi`][asap.baselines.nmpc.fish_dynamics_casadi]
that of the robotic fish's
[`fish_dynamics`][asap.models.robotic_fish.fish_dynamics]; the tests check each agrees
with its JAX model to 1e-12 on random states, inputs and parameters.
[`fish_tail_dynamics_casadi`][asap.baselines.nmpc.fish_tail_dynamics_casadi] drives the
fish by its tail's amplitude and bias, whose box is exactly what the tail can do; its
closed loop maps them to the plant's virtual inputs (``run_nmpc(..., plant_input=...)``).
A [`System`][asap.system.System] built by [`asap.models.glider`][asap.models.glider]
is recognised ([`casadi_dynamics`][asap.baselines.nmpc.casadi_dynamics]); any other model is passed
as a callable ``f(x, u, theta)`` on CasADi symbols with its dimensions.
"""

from __future__ import annotations

import functools
import math
import time
import types
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from asap._validation import as_bounds, as_names, as_positive, as_symmetric, as_vector
from asap.actuators import as_rate_limits
from asap.compilation import strongly_typed
from asap.cost import Cost, QuadraticTrackingCost
from asap.estimation import OnlineEstimator
from asap.models.glider import SPEED_EPSILON, glider_dynamics
from asap.models.robotic_fish import OMEGA_A_STUDY
from asap.simulation import SimulationResult, build_result, plant_step
from asap.simulation.closed_loop import slow_actuators
from asap.system import System

CasadiDynamics = Callable[[Any, Any, Any], Any]
"""``f(x, u, theta) -> xdot`` on CasADi column vectors (``SX``, ``MX`` or ``DM``)."""

DEFAULT_IPOPT_OPTIONS: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",  # no banner
    # The objective is O(1e4 m^-2) (Q = 1e4): tolerances are on IPOPT's scaled problem,
    # and 1e-6 is well below what the first control's accuracy needs.
    "tol": 1e-6,
    "acceptable_tol": 1e-4,
    "acceptable_iter": 5,
    # IPOPT's default (1e-2) would accept plans that break the dynamics by centimetres
    "acceptable_constr_viol_tol": 1e-6,
    "max_iter": 100,
}
"""IPOPT options used unless overridden (``max_iter`` and ``tol`` also as arguments)."""

_PRIMAL_DUAL_OPTIONS: dict[str, Any] = {
    "warm_start_init_point": "yes",
    # start near the previous solution's barrier level instead of IPOPT's 0.1, and
    # do not push the shifted point (with its active bounds) back into the interior
    "mu_init": 1e-5,
    "warm_start_bound_push": 1e-9,
    "warm_start_slack_bound_push": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
}

WarmStart = Literal["primal-dual", "primal", "none"]


def _casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "asap.baselines.NMPC needs CasADi: pip install 'asap[baselines]' "
            "(or pip install casadi)"
        ) from exc
    return casadi


# ---------------------------------------------------------------------- dynamics
def glider_dynamics_casadi(x, u, theta, speed_epsilon: float = SPEED_EPSILON):
    """The glider in the lumped parameters as CasADi expressions, ``(6, 1)``.

    A transcription of [`asap.models.glider.glider_dynamics`][asap.models.glider.glider_dynamics]
    and [`glider_regressor`][asap.models.glider.glider_regressor], line for line: the same
    kinematics (18)-(20), the same regressor rows of (27)-(29) (``V v3 = V^2 sin(alpha)``...) and
    the same smoothing ``V_eps``, ``alpha_eps`` at rest (both branches of the
    half-angle denominator are finite, as in the JAX model, so IPOPT's derivatives
    through ``if_else`` stay finite).

    Parameters
    ----------
    x, u, theta:
        ``(6,)`` state, ``(2,)`` input ``(rp1, m0)`` and ``(18,)`` lumped parameters,
        as CasADi ``SX``/``MX``/``DM`` column vectors (or anything ``casadi`` indexes).
    speed_epsilon:
        The smoothing speed at rest (m/s).
    """
    ca = _casadi()
    pitch, v1, v3, w2 = x[2], x[3], x[4], x[5]
    rp1, m0 = u[0], u[1]
    eps_sq = speed_epsilon**2
    speed = ca.sqrt(v1**2 + v3**2 + eps_sq)
    denominator = ca.if_else(v1 >= 0.0, v1 + speed, (v3**2 + eps_sq) / (speed + ca.fabs(v1)))
    alpha = 2.0 * ca.atan(v3 / denominator)
    c, s = ca.cos(pitch), ca.sin(pitch)
    vv1 = speed * v1
    vv3 = speed * v3
    v_sq = v1**2 + v3**2
    rows = (
        (-v3 * w2, -m0 * s, vv3, alpha * vv3, -vv1, -(alpha**2) * vv1),
        (v1 * w2, m0 * c, -vv1, -alpha * vv1, -vv3, -(alpha**2) * vv3),
        (v1 * v3, -s, -rp1 * c, v_sq, alpha * v_sq, -v_sq * w2),
    )
    accelerations = [
        sum(theta[6 * i + j] * phi for j, phi in enumerate(row)) for i, row in enumerate(rows)
    ]
    return ca.vertcat(v1 * c + v3 * s, -v1 * s + v3 * c, w2, *accelerations)


def fish_dynamics_casadi(x, w, theta, omega_a: float = OMEGA_A_STUDY):
    """The robotic fish in the lumped parameters as CasADi expressions, ``(6, 1)``.

    A transcription of
    [`asap.models.robotic_fish.fish_dynamics`][asap.models.robotic_fish.fish_dynamics],
    term for term: the kinematics (30)-(32) and the velocity field (33)-(35) in the
    virtual inputs ``w``, with the speed and sideslip frozen at 0 at rest through the
    same double ``if_else`` as the JAX model's double ``where``, so that IPOPT's
    derivatives stay finite there.

    Parameters
    ----------
    x, w, theta:
        ``(6,)`` state, ``(2,)`` virtual inputs ``(w1, w2)`` and ``(11,)`` lumps, as CasADi
        column vectors (or anything ``casadi`` indexes).
    omega_a:
        Flapping frequency (rad/s); default the paper's study's ``3 pi / 2``.

    See Also
    --------
    fish_tail_dynamics_casadi : the same fish in the tail's amplitude and bias, the inputs
        an NMPC can bound exactly.
    """
    ca = _casadi()
    psi, v1, v2, omega = x[2], x[3], x[4], x[5]
    sq = v1 * v1 + v2 * v2
    rest = sq == 0.0
    speed = ca.if_else(rest, 0.0, ca.sqrt(ca.if_else(rest, 1.0, sq)))
    beta = ca.if_else(
        rest, 0.0, ca.atan2(ca.if_else(rest, 0.0, v2), ca.if_else(rest, 1.0, v1))
    )
    t11, t12, t13, t14, t21, t22, t23, t24, t31, t32, t33 = (theta[i] for i in range(11))
    wa2 = omega_a * omega_a
    c, s = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        v1 * c - v2 * s,
        v1 * s + v2 * c,
        omega,
        t11 * v2 * omega - t12 * v1 * speed + t13 * v2 * speed * beta + t14 * wa2 * w[0],
        -t21 * v1 * omega - t22 * v2 * speed - t23 * v1 * speed * beta + t24 * wa2 * w[1],
        t31 * v1 * v2 - t32 * omega * ca.fabs(omega) - t33 * wa2 * w[1],
    )


def fish_tail_dynamics_casadi(x, u, theta, omega_a: float = OMEGA_A_STUDY):
    """The robotic fish driven by its tail's flapping amplitude and bias, ``(6, 1)``.

    [`fish_dynamics_casadi`][asap.baselines.nmpc.fish_dynamics_casadi] at the virtual inputs
    of [`virtual_inputs`][asap.models.robotic_fish.virtual_inputs], ``w1 = a^2 (3 - 3/2 b^2 -
    3/8 a^2)``, ``w2 = a^2 b``. Not control-affine, which an NMPC does not need: its box
    ``0 <= a <= MAX_AMPLITUDE``, ``|b| <= MAX_BIAS`` is exactly what the tail can do,
    where the box on ``w`` that SAC's affine model needs also holds turns without
    thrust. Run it on the fish [`System`][asap.system.System] with
    ``run_nmpc(..., plant_input=...)`` mapping ``(a, b)`` to ``w``.

    Parameters
    ----------
    x, u, theta:
        ``(6,)`` state, ``(2,)`` amplitude and bias (rad) and ``(11,)`` lumps.
    omega_a:
        Flapping frequency (rad/s).
    """
    ca = _casadi()
    a_sq, bias = u[0] * u[0], u[1]
    w = ca.vertcat(a_sq * (3.0 - 1.5 * bias * bias - 0.375 * a_sq), a_sq * bias)
    return fish_dynamics_casadi(x, w, theta, omega_a)


_TRANSCRIPTIONS: dict[Callable, Callable] = {glider_dynamics: glider_dynamics_casadi}
"""JAX dynamics of asap's models -> their CasADi transcriptions (tested equal)."""


def casadi_dynamics(system: System) -> CasadiDynamics:
    """The CasADi form of a [`System`][asap.system.System]'s dynamics, where asap has one.

    Recognises [`asap.models.glider`][asap.models.glider] (also with a non-default
    ``speed_epsilon``, which it carries as a ``functools.partial``).

    Raises
    ------
    TypeError
        For any other model: pass its dynamics to [`NMPC`][asap.baselines.nmpc.NMPC] as a CasADi
        callable.
    """
    fn, keywords = system.dynamics, {}
    if isinstance(fn, functools.partial) and not fn.args:
        fn, keywords = fn.func, dict(fn.keywords)
    try:
        transcription = _TRANSCRIPTIONS.get(fn)
    except TypeError:  # an unhashable callable is no model of ours
        transcription = None
    if transcription is None:
        raise TypeError(
            f"no CasADi transcription of the dynamics of '{system.name}' is known; pass "
            "the dynamics as a callable f(x, u, theta) on CasADi symbols, with n_states, "
            "n_inputs and n_params, and check it against the JAX model"
        )
    return functools.partial(transcription, **keywords) if keywords else transcription


# ---------------------------------------------------------------------- the controller
class NMPCSolution(NamedTuple):
    """One NMPC solve.

    Attributes
    ----------
    control:
        ``(m,)`` the first control of the plan (clipped to the bounds and rate limits),
        to hold over the next sample.
    controls, states:
        The plan, ``(N, m)`` and ``(N + 1, n)`` on the grid ``t + k ts``.
    cost:
        The optimal value of the NLP's objective.
    success:
        IPOPT reported success (``Solve_Succeeded`` or ``Solved_To_Acceptable_Level``).
    status:
        IPOPT's return status.
    iterations:
        IPOPT iterations.
    solve_time:
        Wall time of the IPOPT call (s).
    fallback:
        The solver returned a non-finite point, and the previous plan shifted by one
        interval (or the previous control) was used instead.
    """

    control: np.ndarray
    controls: np.ndarray
    states: np.ndarray
    cost: float
    success: bool
    status: str
    iterations: int
    solve_time: float
    fallback: bool


class NMPC:
    """Nonlinear MPC by RK4 multiple shooting, solved by IPOPT through CasADi.

    Stateful: it keeps the last solution to warm-start the next `solve`
    (`reset` forgets it).

    Parameters
    ----------
    model:
        A [`System`][asap.system.System] with a known CasADi transcription (see
        [`casadi_dynamics`][asap.baselines.nmpc.casadi_dynamics]; its bounds, names and parameters
        are the defaults), or a callable ``f(x, u, theta) -> xdot`` on CasADi column vectors, with
        ``n_states``, ``n_inputs`` and ``n_params``.
    cost:
        A [`QuadraticTrackingCost`][asap.cost.QuadraticTrackingCost]: its ``Q``, ``P``, reference
        and angle states define the tracking part of the objective (the module notes).
    horizon, ts:
        Prediction horizon and sample period (s); ``N = round(horizon / ts)`` shooting
        intervals, ``horizon`` must be a multiple of ``ts``.
    R:
        Control weight (scalar, diagonal or ``(m, m)``, positive semidefinite); default
        the identity, as the CasADi/IPOPT anchor on the glider task. It weights ``u``
        itself (in the model's units), not its change.
    input_bounds:
        ``(lower, upper)``; default the System's bounds (unbounded for a callable).
    theta:
        Default model parameters for `solve` (default the System's).
    rate_limits:
        Optional largest rate of each input (units/s; a sequence in input order or a
        mapping by input name, ``inf`` for unlimited): the constraints
        ``|u_0 - u_prev| <= rate ts`` and ``|u_{k+1} - u_k| <= rate ts``.
    n_states, n_inputs, n_params, input_names:
        Dimensions and names for a callable ``model`` (ignored for a System).
    integrator_steps:
        RK4 steps per shooting interval (1: one step of ``ts``).
    max_iter, tol:
        IPOPT's iteration cap and tolerance.
    ipopt_options:
        More IPOPT options (without the ``ipopt.`` prefix), over
        `DEFAULT_IPOPT_OPTIONS` and the warm start's.
    warm_start:
        ``"primal-dual"`` (default): start each solve from the previous solution
        shifted by one interval, its multipliers too, with IPOPT's
        ``warm_start_init_point`` and a small initial barrier ``mu_init = 1e-5``
        (on the glider it halves IPOPT's iterations against ``"primal"``); a second
        IPOPT instance with IPOPT's defaults solves cold (the first solve, after
        `reset` or a failure). ``"primal"``: the shifted states and controls only, IPOPT's default
        barrier. ``"none"``: every solve starts from the previous control held over the horizon
        and the trajectory it produces.
    """

    def __init__(
        self,
        model: System | CasadiDynamics,
        cost: QuadraticTrackingCost,
        horizon: float = 3.0,
        ts: float = 0.1,
        *,
        R=None,
        input_bounds=None,
        theta=None,
        rate_limits=None,
        n_states: int | None = None,
        n_inputs: int | None = None,
        n_params: int | None = None,
        input_names: Sequence[str] | None = None,
        integrator_steps: int = 1,
        max_iter: int = 100,
        tol: float = 1e-6,
        ipopt_options: Mapping[str, Any] | None = None,
        warm_start: WarmStart = "primal-dual",
    ) -> None:
        ca = _casadi()
        if isinstance(model, System):
            dynamics = casadi_dynamics(model)
            n, m, p = model.n_states, model.n_inputs, model.n_params
            names = model.input_names
            bounds = model.input_bounds if input_bounds is None else input_bounds
            default_theta = model.params if theta is None else theta
            self.system: System | None = model
        elif callable(model):
            for arg, value in (("n_states", n_states), ("n_inputs", n_inputs)):
                if not isinstance(value, int | np.integer) or value < 1:
                    raise ValueError(
                        f"{arg} must be a positive integer when model is a callable, got {value!r}"
                    )
            if not isinstance(n_params, int | np.integer) or n_params < 0:
                raise ValueError(
                    "n_params must be a non-negative integer when model is a callable, "
                    f"got {n_params!r}"
                )
            dynamics, n, m, p = model, int(n_states), int(n_inputs), int(n_params)
            names = as_names("input_names", input_names, m, "u")
            bounds = input_bounds
            if theta is None and p > 0:
                raise ValueError("theta is required when model is a callable with parameters")
            default_theta = np.zeros(0) if theta is None else theta
            self.system = None
        else:
            raise TypeError(
                "model must be an asap.System or a callable f(x, u, theta) on CasADi "
                f"symbols, got {type(model).__name__}"
            )
        if not isinstance(cost, QuadraticTrackingCost):
            raise TypeError(
                f"cost must be an asap.QuadraticTrackingCost, got {type(cost).__name__}"
            )
        if cost.n_states != n:
            raise ValueError(f"cost has {cost.n_states} states but the model has {n}")
        ts = as_positive("ts", ts)
        horizon = as_positive("horizon", horizon)
        N = int(round(horizon / ts))
        if N < 1 or abs(N * ts - horizon) > 1e-9 * horizon:
            raise ValueError(f"horizon ({horizon} s) must be a positive multiple of ts ({ts} s)")
        if not isinstance(integrator_steps, int | np.integer) or integrator_steps < 1:
            raise ValueError(
                f"integrator_steps must be a positive integer, got {integrator_steps!r}"
            )
        if not isinstance(max_iter, int | np.integer) or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        tol = as_positive("tol", tol)
        R = as_symmetric("R", np.eye(m) if R is None else R, m, definite=False)
        lower, upper = as_bounds("input_bounds", bounds, m)
        names_holder = types.SimpleNamespace(input_names=tuple(names), n_inputs=m)
        rates = as_rate_limits(rate_limits, names_holder)  # duck-typed: names only

        self.n_states, self.n_inputs, self.n_params = n, m, p
        self.input_names = tuple(names)
        self.cost = cost
        self.horizon, self.ts, self.N = N * ts, ts, N
        self.R = R
        self.lower, self.upper = lower, upper
        self.rate_limits = rates
        self.theta = as_vector("theta", default_theta, p) if p else np.zeros(0)
        self.integrator_steps = int(integrator_steps)
        if warm_start not in ("primal-dual", "primal", "none"):
            raise ValueError(
                f"warm_start must be 'primal-dual', 'primal' or 'none', got {warm_start!r}"
            )
        self.warm_start = warm_start
        options = dict(DEFAULT_IPOPT_OPTIONS, max_iter=int(max_iter), tol=tol)
        options.update(dict(ipopt_options or {}))
        self.ipopt_options = options

        # ---- the model and its discretisation
        xs, us, th = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("theta", p)
        try:
            xdot = ca.vertcat(dynamics(xs, us, th))
        except Exception as exc:  # noqa: BLE001 - re-raised with context
            raise TypeError(
                f"the dynamics failed on CasADi symbols x ({n}), u ({m}), theta ({p}): {exc}"
            ) from exc
        if xdot.shape != (n, 1):
            raise ValueError(f"the dynamics must return {n} values, got shape {xdot.shape}")
        f = ca.Function("f", [xs, us, th], [xdot])
        dt = ts / self.integrator_steps
        y = xs
        for _ in range(self.integrator_steps):
            k1 = f(y, us, th)
            k2 = f(y + 0.5 * dt * k1, us, th)
            k3 = f(y + 0.5 * dt * k2, us, th)
            k4 = f(y + dt * k3, us, th)
            y = y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        F = ca.Function("F", [xs, us, th], [y])
        self._f, self._F = f, F
        self._rollout = F.mapaccum("rollout", N)

        # ---- the NLP: w = (vec X, vec U), time-major; p = (x0, theta, vec ref, u_prev)
        X, U = ca.SX.sym("X", n, N + 1), ca.SX.sym("U", m, N)
        x0p, thp = ca.SX.sym("x0", n), ca.SX.sym("th", p)
        ref, u_prev = ca.SX.sym("ref", n, N + 1), ca.SX.sym("u_prev", m)
        E = X - ref
        for i in cost.angle_states:
            E[i, :] = ca.atan2(ca.sin(E[i, :]), ca.cos(E[i, :]))
        Q, P = ca.DM(cost.Q), ca.DM(cost.P)
        Rc = ca.DM(R)
        J = 0
        for k in range(N):
            J += ts * 0.5 * (ca.bilin(Q, E[:, k], E[:, k]) + ca.bilin(Rc, U[:, k], U[:, k]))
        J += 0.5 * ca.bilin(P, E[:, N], E[:, N])
        X_next = F.map(N)(X[:, :N], U, ca.repmat(thp, 1, N))
        g = [X[:, 0] - x0p, ca.vec(X_next - X[:, 1:])]
        lbg = [np.zeros(n * (N + 1))]
        ubg = [np.zeros(n * (N + 1))]
        if rates is not None:
            limited = np.flatnonzero(np.isfinite(rates))
            dU = ca.horzcat(U[:, 0] - u_prev, U[:, 1:] - U[:, :-1])[limited.tolist(), :]
            g.append(ca.vec(dU))
            step = np.tile(rates[limited] * ts, N)
            lbg.append(-step)
            ubg.append(step)
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        pvec = ca.vertcat(x0p, thp, ca.vec(ref), u_prev)
        nlp = {"x": w, "p": pvec, "f": J, "g": ca.vertcat(*g)}

        def ipopt(name: str, extra: Mapping[str, Any]):
            merged = {**DEFAULT_IPOPT_OPTIONS, **extra, **options}
            opts = {f"ipopt.{k}": v for k, v in merged.items()}
            return ca.nlpsol(name, "ipopt", nlp, {**opts, "print_time": False})

        # IPOPT's options are fixed per solver: a cold start needs its default barrier
        # (mu_init = 0.1; 1e-5 from a poor guess ran into max_iter), a warm one not
        self._solver = ipopt("nmpc", {})
        self._warm_solver = (
            ipopt("nmpc_warm", _PRIMAL_DUAL_OPTIONS) if warm_start == "primal-dual" else None
        )
        self._lbg, self._ubg = np.concatenate(lbg), np.concatenate(ubg)
        big = np.full(n * (N + 1), np.inf)
        self._lbw = np.concatenate([-big, np.tile(lower, N)])
        self._ubw = np.concatenate([big, np.tile(upper, N)])
        self._n_w_states = n * (N + 1)
        # (count, width) of the time-major blocks of w and g, to shift multipliers
        self._w_blocks = ((N + 1, n), (N, m))
        self._g_blocks = ((1, n), (N, n)) + (
            () if rates is None else ((N, int(np.isfinite(rates).sum())),)
        )
        self._reference_grid = jax.jit(
            lambda t: jax.vmap(cost.reference)(t + jnp.arange(N + 1) * ts)
        )
        self._previous: NMPCSolution | None = None
        self._multipliers: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ solving
    def reset(self) -> None:
        """Forget the last solution (the next solve starts cold)."""
        self._previous = None
        self._multipliers = None

    def predict(self, x, controls, theta=None) -> np.ndarray:
        """The model's RK4 prediction from ``x`` under ``controls`` ``(N, m)``: ``(N + 1, n)``."""
        theta = self._theta(theta)
        x = as_vector("x", x, self.n_states)
        controls = np.asarray(controls, dtype=np.float64).reshape(self.N, self.n_inputs)
        xs = np.asarray(self._rollout(x, controls.T, np.tile(theta[:, None], (1, self.N))))
        return np.concatenate([x[None], xs.T], axis=0)

    def _theta(self, theta) -> np.ndarray:
        if theta is None:
            return self.theta
        return as_vector("theta", theta, self.n_params) if self.n_params else np.zeros(0)

    def _initial_guess(self, x: np.ndarray, theta: np.ndarray, u_prev: np.ndarray):
        prev = self._previous
        if self.warm_start != "none" and prev is not None and not prev.fallback:
            U = np.concatenate([prev.controls[1:], prev.controls[-1:]], axis=0)
            last = np.asarray(self._F(prev.states[-1], prev.controls[-1], theta)).ravel()
            X = np.concatenate([prev.states[1:], last[None]], axis=0)
            X[0] = x
            if not np.all(np.isfinite(X)):
                X = self.predict(x, U, theta)
        else:
            U = np.tile(np.clip(u_prev, self.lower, self.upper), (self.N, 1))
            X = self.predict(x, U, theta)
            X = np.where(np.isfinite(X), X, x)  # a model that blows up: a flat guess
        return X, U

    def solve(self, t: float, x, theta=None, u_prev=None) -> NMPCSolution:
        """Solve the problem at time ``t`` from the measured state ``x``.

        Parameters
        ----------
        t:
            The current time (s); the reference is taken at ``t + k ts``.
        x:
            ``(n,)`` measured state.
        theta:
            ``(p,)`` model parameters (default `theta`): an estimate in the
            adaptive variant; nothing is rebuilt when it changes.
        u_prev:
            ``(m,)`` the control held over the last sample (where the actuator is):
            the start of the rate constraints and of a cold initial guess. Default
            the previous solution's first control, or zero clipped into the bounds.

        Returns
        -------
        NMPCSolution
            Also kept to warm-start the next call.
        """
        x = as_vector("x", x, self.n_states)
        theta = self._theta(theta)
        if u_prev is None:
            u_prev = (
                np.clip(np.zeros(self.n_inputs), self.lower, self.upper)
                if self._previous is None
                else self._previous.control
            )
        u_prev = as_vector("u_prev", u_prev, self.n_inputs)
        X0, U0 = self._initial_guess(x, theta, u_prev)
        ref = np.asarray(self._reference_grid(jnp.asarray(float(t))))
        p = np.concatenate([x, theta, ref.ravel(), u_prev])
        w0 = np.concatenate([X0.ravel(), U0.ravel()])
        solver, duals = self._solver, {}
        if self._warm_solver is not None and self._multipliers is not None:
            lam_x, lam_g = self._multipliers
            solver = self._warm_solver
            duals = {
                "lam_x0": _shift(lam_x, self._w_blocks),
                "lam_g0": _shift(lam_g, self._g_blocks),
            }
        start = time.perf_counter()
        out = solver(
            x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg, **duals
        )
        solve_time = time.perf_counter() - start
        stats = solver.stats()
        w = np.asarray(out["x"]).ravel()
        cost = float(out["f"])
        states = w[: self._n_w_states].reshape(self.N + 1, self.n_states)
        controls = w[self._n_w_states :].reshape(self.N, self.n_inputs)
        fallback = not (np.all(np.isfinite(w)) and math.isfinite(cost))
        if fallback:
            # keep actuating sensibly: what the last good plan meant for this sample
            controls, states, cost = U0, X0, math.nan
        if fallback or not stats.get("success", False):
            self._multipliers = None  # a failed solve's multipliers mislead the next
        else:
            self._multipliers = (
                np.asarray(out["lam_x"]).ravel(),
                np.asarray(out["lam_g"]).ravel(),
            )
        u = np.clip(controls[0], self.lower, self.upper)
        if self.rate_limits is not None:  # IPOPT may overshoot a constraint by ~tol
            step = self.rate_limits * self.ts
            u = np.clip(u, u_prev - step, u_prev + step)
        solution = NMPCSolution(
            control=u,
            controls=controls,
            states=states,
            cost=cost,
            success=bool(stats.get("success", False)) and not fallback,
            status=str(stats.get("return_status", "unknown")),
            iterations=int(stats.get("iter_count", -1)),
            solve_time=solve_time,
            fallback=fallback,
        )
        self._previous = solution
        return solution


def _shift(values: np.ndarray, blocks: Sequence[tuple[int, int]]) -> np.ndarray:
    """Shift each time-major block ``(count, width)`` of ``values`` one step earlier,
    repeating its last row (the warm start of a receding horizon)."""
    out, i = [], 0
    for count, width in blocks:
        block = values[i : i + count * width].reshape(count, width)
        out.append(np.concatenate([block[1:], block[-1:]], axis=0).ravel())
        i += count * width
    return np.concatenate(out)


# ---------------------------------------------------------------------- closed loop

class NMPCInfo(NamedTuple):
    """Per-sample record of [`run_nmpc`][asap.baselines.nmpc.run_nmpc] (stacked into
    ``result.info``)."""

    theta: np.ndarray  # (p,) the parameters the NMPC used at this sample
    solve_time: np.ndarray  # IPOPT call (s); cycle_time adds estimation and set-up
    iterations: np.ndarray
    success: np.ndarray
    status: np.ndarray  # IPOPT's return status (str)
    fallback: np.ndarray
    predicted_cost: np.ndarray  # the NLP's optimal value
    prediction_error: np.ndarray  # (rows,) the estimator's a priori error; NaN without


def run_nmpc(
    plant: System,
    nmpc: NMPC,
    x0,
    t_final: float,
    *,
    theta0=None,
    estimator: OnlineEstimator | None = None,
    rate_limits=None,
    substeps: int = 10,
    u0=None,
    cost: Cost | None = None,
    plant_input: Callable[[jax.Array], jax.Array] | None = None,
    progress: bool = False,
    meta: Mapping[str, Any] | None = None,
) -> SimulationResult:
    """Run ``nmpc`` in closed loop on ``plant`` from ``x0`` for ``t_final`` seconds.

    The plant is integrated as in [`asap.simulate`][asap.simulation.closed_loop.simulate]
    ([`asap.simulation.plant_step`][asap.simulation.plant.plant_step],
    RK4 with ``substeps`` per sample under a zero-order hold, the running cost along).

    Parameters
    ----------
    plant:
        The true system (its ``params`` are the true parameters).
    nmpc:
        The controller; it is [`reset`][asap.baselines.nmpc.NMPC.reset] first.
    x0, t_final:
        Initial state and duration (s).
    theta0:
        The NMPC's model parameters (default ``nmpc.theta``); with an estimator, its
        initial estimate.
    estimator:
        An [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] of the NMPC's model
        parameters:
        the certainty-equivalent adaptive variant. At each sample it is updated with
        the measured state and the control held over the last sample, and its
        estimate is the NMPC's ``theta``.
    rate_limits:
        A slow actuator on the plant side, as in
        [`asap.simulate`][asap.simulation.closed_loop.simulate] (each actuator ramps
        toward the command at up to its rate, arriving within the sample if it can; the
        recorded control is its mean over the sample). To make
        the NMPC respect the rates, give them to [`NMPC`][asap.baselines.nmpc.NMPC] too.
    substeps:
        RK4 steps per sample for the plant.
    u0:
        The actuator's position before the first sample (default zero, clipped into
        the bounds): the start of the rate limits.
    cost:
        Cost integrated along the run (default ``nmpc.cost``).
    plant_input:
        For an NMPC whose inputs are not the plant's: a jittable map from the NMPC's
        input to the plant's, ``(m,) -> (plant.n_inputs,)`` (the fish's tail amplitude and
        bias to its virtual inputs, [`virtual_inputs`][asap.models.robotic_fish.virtual_inputs]).
        The plant, the recorded control and the estimator get the mapped input; ``u0``
        and the NMPC's own rate limits stay in the NMPC's inputs. Not with
        ``rate_limits``, which act on the plant's inputs.
    progress:
        Show a progress bar.
    meta:
        More entries for ``result.meta``.

    Returns
    -------
    SimulationResult
        As [`asap.simulate`][asap.simulation.closed_loop.simulate]'s "loop" engine:
        ``cycle_time[k]`` is the wall time of sample ``k``'s estimator update and NMPC solve;
        ``info`` holds the fields of [`NMPCInfo`][asap.baselines.nmpc.NMPCInfo],
        ``commanded_control`` with ``rate_limits``, and ``nmpc_control`` (the NMPC's own
        inputs, ``(K, m)``) with ``plant_input``.
    """
    if not isinstance(plant, System):
        raise TypeError(f"plant must be an asap.System, got {type(plant).__name__}")
    if not isinstance(nmpc, NMPC):
        raise TypeError(f"nmpc must be an asap.baselines.NMPC, got {type(nmpc).__name__}")
    if plant_input is None:
        if plant.n_states != nmpc.n_states or plant.n_inputs != nmpc.n_inputs:
            raise ValueError(
                f"plant has {plant.n_states} states and {plant.n_inputs} inputs but the "
                f"NMPC's model has {nmpc.n_states} and {nmpc.n_inputs}"
            )
        to_plant = None
    else:
        if plant.n_states != nmpc.n_states:
            raise ValueError(
                f"plant has {plant.n_states} states but the NMPC's model has {nmpc.n_states}"
            )
        if rate_limits is not None:
            raise ValueError(
                "rate_limits act on the plant's inputs and cannot be combined with "
                "plant_input; give the NMPC its own rate_limits instead"
            )
        if not callable(plant_input):
            raise TypeError(f"plant_input must be callable, got {type(plant_input).__name__}")
        to_plant = jax.jit(plant_input)
        probe = np.asarray(to_plant(jnp.asarray(np.clip(np.zeros(nmpc.n_inputs), nmpc.lower,
                                                        nmpc.upper))))
        if probe.shape != (plant.n_inputs,):
            raise ValueError(
                f"plant_input must map the NMPC's {nmpc.n_inputs} inputs to the plant's "
                f"{plant.n_inputs}, got shape {probe.shape}"
            )
    x0 = as_vector("x0", x0, plant.n_states)
    t_final = as_positive("t_final", t_final)
    if not isinstance(substeps, int | np.integer) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    theta = nmpc.theta if theta0 is None else nmpc._theta(theta0)
    if estimator is not None:
        if not isinstance(estimator, OnlineEstimator):
            raise TypeError(
                f"estimator must be an asap OnlineEstimator, got {type(estimator).__name__}"
            )
        if estimator.parameterisation.system.n_params != nmpc.n_params:
            raise ValueError(
                f"the estimator's model has {estimator.parameterisation.system.n_params} "
                f"parameters but the NMPC's has {nmpc.n_params}"
            )
        if not math.isclose(estimator.ts, nmpc.ts, rel_tol=1e-12):
            raise ValueError(f"estimator.ts ({estimator.ts}) must equal nmpc.ts ({nmpc.ts})")
    rates = as_rate_limits(rate_limits, plant)
    cost = nmpc.cost if cost is None else cost
    ts = nmpc.ts
    K = int(math.floor(t_final / ts + 1e-9))
    if K < 1:
        raise ValueError(f"t_final ({t_final}) must be at least one sample ts ({ts})")
    actuator = np.clip(
        np.zeros(nmpc.n_inputs) if u0 is None else as_vector("u0", u0, nmpc.n_inputs),
        nmpc.lower,
        nmpc.upper,
    )
    # the plant's input over the last sample (its mean, for a ramp)
    applied = actuator if to_plant is None else np.asarray(to_plant(jnp.asarray(actuator)))
    plant_theta = jnp.asarray(plant.params)
    step = jax.jit(lambda t, x, u: plant_step(plant, cost, plant_theta, t, x, u, ts, substeps))
    n_rows = 0
    if estimator is not None:
        n_rows = estimator.parameterisation.n_rows

        @jax.jit
        def update(state, x, u):
            state = strongly_typed(estimator.update(state, x, u))
            return state, estimator.estimate(state), state.eps

        # the estimator's state has weakly typed leaves in some places (``init``'s
        # counters, ``update``'s ``eps``): a jitted function fed its own output would
        # compile again inside the timed loop
        est_state = strongly_typed(estimator.init(theta))
        jax.block_until_ready(update(est_state, jnp.asarray(x0), jnp.asarray(applied)))
    # compile outside the timed loop
    jax.block_until_ready(step(0.0, jnp.asarray(x0), jnp.asarray(applied)))
    nmpc.reset()
    # slow actuators ramp toward the command, as for every controller of asap.simulate
    follow = None if rates is None else jax.jit(
        slow_actuators(plant, cost, plant_theta, rates, ts, substeps)
    )

    iterator = range(K)
    if progress:
        iterator = tqdm(iterator, desc="run_nmpc", unit="step", leave=False)
    x = x0
    xs, us, commands, dcosts, bads, cycle_times, records = [], [], [], [], [], [], []
    bad = False
    nan_rows = np.full(n_rows, np.nan)
    for k in iterator:
        t = k * ts
        if bad:
            xs.append(x)
            us.append(np.zeros(plant.n_inputs))
            commands.append(np.zeros(nmpc.n_inputs))
            dcosts.append(0.0)
            bads.append(True)
            cycle_times.append(0.0)
            records.append(records[-1])
            continue
        start = time.perf_counter()
        eps = nan_rows
        if estimator is not None:
            est_state, theta_j, eps_j = update(est_state, jnp.asarray(x), jnp.asarray(applied))
            theta, eps = np.asarray(theta_j), np.asarray(eps_j)
        solution = nmpc.solve(t, x, theta, u_prev=actuator)
        cycle_times.append(time.perf_counter() - start)
        command = solution.control
        if follow is None:
            reached = command
            u = command if to_plant is None else np.asarray(to_plant(jnp.asarray(command)))
            x_next, dcost = step(t, jnp.asarray(x), jnp.asarray(u))
        else:
            x_next, dcost, u, reached = follow(
                t, jnp.asarray(x), jnp.asarray(actuator), jnp.asarray(command)
            )
            u, reached = np.asarray(u), np.asarray(reached)
        x_next, dcost = np.asarray(x_next), float(dcost)
        if not (np.all(np.isfinite(x_next)) and np.all(np.isfinite(u))):
            bad = True
            x_next, u, command, dcost = x, np.zeros_like(u), np.zeros_like(u), 0.0
        else:
            actuator, applied = reached, u
        xs.append(x_next)
        us.append(u)
        commands.append(command)
        dcosts.append(dcost)
        bads.append(bad)
        records.append(
            (
                np.asarray(theta, dtype=np.float64),
                solution.solve_time,
                solution.iterations,
                solution.success,
                solution.status,
                solution.fallback,
                solution.cost,
                eps,
            )
        )
        x = x_next
    infos = NMPCInfo(*(np.asarray(column) for column in zip(*records, strict=True)))
    meta_all: dict[str, Any] = {
        "controller": "nmpc",
        "adaptive": estimator is not None,
        "horizon": nmpc.horizon,
        "intervals": nmpc.N,
        "R": nmpc.R.tolist(),
        "solver": "ipopt",
        "ipopt_options": {k: v for k, v in nmpc.ipopt_options.items() if k != "sb"},
        "warm_start": nmpc.warm_start,
        "nmpc_rate_limits": None
        if nmpc.rate_limits is None
        else {
            name: (float(r) if np.isfinite(r) else None)
            for name, r in zip(nmpc.input_names, nmpc.rate_limits, strict=True)
        },
        "solve_success_fraction": float(np.mean(infos.success)),
    }
    if meta:
        meta_all.update(dict(meta))
    result = build_result(
        plant, cost, ts, x0, np.stack(xs), np.stack(us), np.asarray(dcosts), infos,
        np.asarray(bads), np.asarray(cycle_times), substeps=substeps, engine="loop",
        timing="per-cycle", meta=meta_all,
        commands=None if rates is None else np.stack(commands), rate_limits=rates,
    )
    if to_plant is not None:
        result.info["nmpc_control"] = np.stack(commands)
    return result
