"""Sequential action control (SAC): one short action per cycle, eqs. (2)-(10).

Each cycle, from the measured state ``x0`` at ``t0``:

1. **predict** the motion over the horizon ``[t0, t0 + T]`` under the nominal control
   ``u1``, eqs. (2)-(3). ``u1`` is what earlier cycles committed (accepted actions that
   have not run out) and the default control (zero, the last control, or a constant)
   elsewhere;
2. integrate the adjoint ``rho`` (7) and, for second order, ``Omega`` (9) backwards;
3. compute the **schedule** ``u2*(t)``, the best action value at every time of the
   horizon: eq. (10) for second order, Ansari & Murphey's closed form for first order;
4. choose the **application time** ``tau`` by the search of the SAC literature
   (Ansari & Murphey 2016): ``argmin ||u2*_sat(t)|| + dJ/dlambda(t) + (t - t0)^beta``
   over the search window (default the whole horizon), on sample boundaries;
5. choose the **duration** ``lambda`` by backtracking: the longest of
   ``lambda_max, lambda_max / 2, ...`` (never below one sample) whose simulated cost
   change is negative; if none improves the cost, nothing is added ("apply nothing");
6. saturate to the input bounds and **commit** the action: it is written into the
   planned control, which recedes by one sample per cycle; the control over
   ``[t0, t0 + ts]`` is the planned control's first sample.

The needle is applied on ``[tau, tau + lambda]`` (it starts at ``tau``) because that is
the placement for which (8) is the second derivative of the cost (paper notes).
Durations are whole numbers of samples and actions start on sample boundaries, so the
control over a sampling interval is one value: what [`SAC.step`][asap.controller.SAC.step] returns
is exactly what the prediction assumed for that interval. Committing actions, rather than
discarding those that start later than the current sample, is what lets a short
horizon place a push at the right phase of a swing (without it neither order swings
the cart-pendulum up).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_positive, as_symmetric, as_vector
from asap.adjoint import adjoints, closed_loop_adjoints
from asap.compilation import jit
from asap.cost import Cost, QuadraticTrackingCost, as_signal
from asap.insertion import (
    QuadraticModel,
    control_cost_model,
    feedback_gains,
    first_order_action,
    local_model,
    second_order_action,
    with_control_cost,
    with_feedback_nominal,
)
from asap.prediction import rollout_costs
from asap.realtime import RealtimeMixin
from asap.search import (
    application_time,
    application_time_criterion,
    duration_search,
    needle,
    needle_cost_change,
)
from asap.system import System

NominalMode = Literal["zero", "last", "hold"]

MAX_HORIZON_STEPS = 1_000_000
"""The most prediction steps a horizon may hold (a cycle's time grows with them)."""


class Plan(NamedTuple):
    """Everything one SAC cycle computed, as arrays over the horizon grid.

    Attributes
    ----------
    times : jax.Array
        ``(N + 1,)`` the horizon grid ``t0 .. t0 + T``.
    nominal_controls : jax.Array
        ``(N, m)`` the nominal control ``u1`` of (2) on each prediction step: actions
        committed earlier, the default control elsewhere (a feedback nominal as it was
        evaluated along the prediction).
    nominal_states : jax.Array
        ``(N + 1, n)`` the predicted trajectory under ``u1``.
    nominal_cost : jax.Array
        the predicted cost (3) under ``u1``.
    adjoint : jax.Array
        ``(N + 1, n)`` rho of (7).
    second_adjoint : jax.Array
        ``(N + 1, n, n)`` Omega of (9) (zeros for first order).
    schedule : jax.Array
        ``(N + 1, m)`` ``u2*(t)`` before saturation, for ``lambda = lambda_max``.
    saturated_schedule : jax.Array
        ``(N + 1, m)`` the schedule clipped to the input bounds.
    insertion_gradient : jax.Array
        ``(N + 1,)`` dJ/dlambda (6) of the saturated schedule.
    insertion_hessian : jax.Array
        ``(N + 1,)`` d2J/dlambda2 (8) of the saturated schedule (zeros for first order).
    regularised : jax.Array
        ``(N + 1,)`` where ``lambda^2/2 Gamma + R`` was not positive definite and was
        regularised (see
        [`asap.insertion.second_order_action`][asap.insertion.second_order_action]).
    application_time : jax.Array
        the chosen tau.
    durations : jax.Array
        ``(K,)`` the durations of the backtracking search, longest first; all are simulated
        (in one batched pass) and the longest that improves is chosen.
    candidate_values : jax.Array
        ``(K, m)`` the saturated action value for each duration.
    predicted_cost_changes : jax.Array
        ``(K,)`` the local model's cost change for each.
    simulated_cost_changes : jax.Array
        ``(K,)`` the simulated cost change for each.
    accepted : jax.Array
        whether some duration improved the simulated cost.
    duration : jax.Array
        the chosen lambda (0 when nothing was accepted).
    value : jax.Array
        the chosen action value (``u1(tau)`` when nothing was accepted).
    controls : jax.Array
        ``(N, m)`` the committed control after this cycle (the nominal with the accepted
        action written in).
    applied_control : jax.Array
        the control held over ``[t0, t0 + ts]``.
    committed : jax.Array
        ``(N,)`` which steps of ``controls`` hold a committed action; the others hold
        the nominal control (a feedback nominal is evaluated there along the
        prediction, and ``controls`` holds a placeholder).
    predicted_cost_change, simulated_cost_change : jax.Array
        of the chosen action (0 if none).
    """

    times: jax.Array
    nominal_controls: jax.Array
    nominal_states: jax.Array
    nominal_cost: jax.Array
    adjoint: jax.Array
    second_adjoint: jax.Array
    schedule: jax.Array
    saturated_schedule: jax.Array
    insertion_gradient: jax.Array
    insertion_hessian: jax.Array
    regularised: jax.Array
    application_time: jax.Array
    durations: jax.Array
    candidate_values: jax.Array
    predicted_cost_changes: jax.Array
    simulated_cost_changes: jax.Array
    accepted: jax.Array
    duration: jax.Array
    value: jax.Array
    controls: jax.Array
    applied_control: jax.Array
    predicted_cost_change: jax.Array
    simulated_cost_change: jax.Array
    committed: jax.Array


class SACWeights(NamedTuple):
    """The weights a SAC controller synthesises with, carried in its state so that
    changing them ([`SAC.set_weights`][asap.controller.SAC.set_weights]) compiles
    nothing."""

    R: jax.Array  # (m, m) the control weight of (10)
    cost: object  # the cost's weights (asap.cost.Cost.weights), a pytree


class ControllerState(NamedTuple):
    """What a controller carries from one cycle to the next.

    ``planned[k]`` is the control committed for prediction step ``k`` of the next
    horizon: actions accepted in earlier cycles that have not run out yet, the
    default control elsewhere.
    """

    theta: jax.Array  # the model parameters the controller predicts with
    last_control: jax.Array  # the control applied over the previous sample
    planned: jax.Array  # (N, m) the committed control over the next horizon
    weights: SACWeights  # R and the cost's weights
    committed: jax.Array  # (N,) which steps of planned hold a committed action


class CycleInfo(NamedTuple):
    """Per-cycle scalars recorded by closed-loop simulation."""

    accepted: jax.Array
    application_time: jax.Array
    duration: jax.Array
    predicted_cost_change: jax.Array
    simulated_cost_change: jax.Array
    nominal_cost: jax.Array
    regularised: jax.Array
    requested_control: jax.Array  # SAC's command before the input map (the control without one)


class Controller(Protocol):
    """What a closed loop needs of a controller ([`SAC`][asap.controller.SAC] and
    [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] are controllers).

    A controller is a pure cycle over an explicit state, so that a run compiles into
    one program and batches with ``jax.vmap``;
    [`asap.simulate`][asap.simulation.closed_loop.simulate],
    [`asap.simulate_batch`][asap.simulation.batch.simulate_batch] and the benchmarks use only what
    is listed here.
    """

    system: System  # the model it plans with
    cost: Cost
    ts: float

    def init_state(self, theta=None) -> Any:
        """The state at the start of a run, planning with ``theta``."""

    def cycle(self, state, t, x) -> tuple[Any, jax.Array, Any]:
        """``(state, t, x) -> (state, u, info)``: one sampling period, pure."""

    def last_control(self, state) -> jax.Array:
        """The control applied over the previous sample (where an actuator starts)."""

    def with_applied_control(self, state, u) -> Any:
        """The state told that the plant received ``u``, not the command."""


@dataclass(frozen=True, eq=False)
class SACSettings:
    """The static configuration of a SAC controller (see [`SAC`][asap.controller.SAC])."""

    horizon_steps: int
    dt: float
    samples_per_step: int
    duration_steps: tuple[int, ...]
    tau_window_steps: int
    order: int
    tau_exponent: float
    desired_sensitivity: float


class SAC(RealtimeMixin):
    """First- or second-order sequential action control of a [`System`][asap.system.System].

    Parameters
    ----------
    system:
        The model the controller predicts with (its ``params`` are the controller's
        parameter values unless ``theta`` is given to `plan`).
    cost:
        A [`Cost`][asap.cost.Cost] (e.g.
        [`QuadraticTrackingCost`][asap.cost.QuadraticTrackingCost]), eq. (3).
    horizon:
        Prediction horizon ``T`` in seconds (at least ``ts``).
    ts:
        Sampling period: the controller runs once per ``ts`` and holds its control.
    order:
        2 for second-order SAC (eq. (10), the paper's controller); 1 for first-order
        SAC (Ansari & Murphey, IEEE T-RO 2016).
    R:
        Control weight, symmetric positive definite ``(m, m)`` (a scalar is ``R I``).
        It weighs the action in (10); first-order SAC's action is set mostly by
        ``desired_sensitivity``.
    nominal:
        The default control, where no action is committed: ``"zero"``; ``"hold"``, the
        control in force before each such step (the last committed action before it, or
        the control applied over the previous sample: an actuator that keeps its
        setting); ``"last"``, the control applied when the step entered the horizon, so
        that the controls of the last horizon repeat where no action replaced them; a
        constant vector; or a feedback ``kappa(x, t) -> u`` (a JAX function, such as an
        LQR's ``u_r - K (x - x_r)``; see [`asap.lqr`][asap.lqr]), held over each sample
        from the state at its start and clipped to the bounds. With a feedback the
        adjoints are the closed loop's and (8) gains its terms
        ([`with_feedback_nominal`][asap.insertion.with_feedback_nominal]).

    Other Parameters
    ----------------
    steps_per_sample:
        Prediction steps per sampling period (RK4 step ``dt = ts / steps_per_sample``).
    max_duration:
        The longest action duration ``lambda_max`` tried; default ``8 ts``.
    backtracks:
        How many times the duration is halved (never below ``ts``); default 3.
    tau_window:
        Length of the window after ``t0`` searched for the application time; default
        the whole horizon. 0 applies every action at once.
    tau_exponent:
        beta of the application-time criterion ``||u|| + dJ/dlambda + (t - t0)^beta``.
    desired_sensitivity:
        First order only: ``alpha_d = desired_sensitivity * J(u1)`` (gamma < 0).
    reference_input:
        ``u_r``: the input ``R`` pulls the action toward, ``1/2 (u - u_r)^T R (u - u_r)``
        in (10) and in first order's action (a constant vector or a function of ``t``;
        default zero, the paper's). A hover thrust, say: without it ``R`` pulls a
        quadrotor's action toward zero thrust.
    input_map:
        An actuator map ``u -> u`` (jittable, idempotent): what the plant can realise of
        a command, such as the robotic fish's projection onto its reachable inputs. The
        mapped command is what a cycle returns, what the committed plan holds from then
        on (so the next predictions assume the inputs that really act) and what an
        estimator regresses on; the command itself is ``info.requested_control``.
    """

    def __init__(
        self,
        system: System,
        cost: Cost,
        horizon: float,
        ts: float,
        order: int = 2,
        *,
        R=1.0,
        steps_per_sample: int = 1,
        max_duration: float | None = None,
        backtracks: int = 3,
        tau_window: float | None = None,
        tau_exponent: float = 1.6,
        nominal: NominalMode | np.ndarray = "zero",
        desired_sensitivity: float = -5.0,
        input_map: Callable[[jax.Array], jax.Array] | None = None,
        reference_input=None,
    ) -> None:
        if not isinstance(system, System):
            raise TypeError(f"system must be an asap.System, got {type(system).__name__}")
        if not isinstance(cost, Cost):
            raise TypeError(f"cost must be an asap.Cost, got {type(cost).__name__}")
        if isinstance(cost, QuadraticTrackingCost) and cost.n_states != system.n_states:
            raise ValueError(
                f"cost has {cost.n_states} states but system has {system.n_states}"
            )
        cost.check(system.n_states, system.n_inputs)
        if isinstance(cost, QuadraticTrackingCost) and cost.n_inputs not in (None, system.n_inputs):
            raise ValueError(
                f"cost's control_weight is for {cost.n_inputs} inputs but system has "
                f"{system.n_inputs}"
            )
        if input_map is not None and not callable(input_map):
            raise TypeError(f"input_map must be callable, got {input_map!r}")
        if order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {order!r}")
        ts = as_positive("ts", ts)
        horizon = as_positive("horizon", horizon)
        if horizon < ts * (1 - 1e-9):
            raise ValueError(f"horizon ({horizon} s) must be at least ts ({ts} s)")
        if not isinstance(steps_per_sample, int | np.integer) or steps_per_sample < 1:
            raise ValueError(f"steps_per_sample must be a positive integer, got {steps_per_sample}")
        if not isinstance(backtracks, int | np.integer) or backtracks < 0:
            raise ValueError(f"backtracks must be a non-negative integer, got {backtracks}")
        dt = ts / steps_per_sample
        if not horizon / dt <= MAX_HORIZON_STEPS:
            raise ValueError(
                f"horizon ({horizon} s) is {horizon / dt:.3g} prediction steps of {dt:g} s; "
                f"at most {MAX_HORIZON_STEPS} are allowed"
            )
        horizon_steps = int(math.ceil(horizon / dt - 1e-9))
        if abs(horizon_steps * dt - horizon) > 1e-9 * horizon:
            raise ValueError(
                f"horizon ({horizon} s) must be a whole number of prediction steps of "
                f"{dt:g} s (ts / steps_per_sample); {horizon / dt:.4g} steps: use "
                f"{(horizon_steps - 1) * dt:g} or {horizon_steps * dt:g} s"
            )
        tau_exponent = as_positive("tau_exponent", tau_exponent)
        try:
            desired_sensitivity = float(desired_sensitivity)
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"desired_sensitivity must be a number, got {desired_sensitivity!r}"
            ) from exc
        if not (math.isfinite(desired_sensitivity) and desired_sensitivity < 0):
            raise ValueError(
                "desired_sensitivity must be a finite negative number (the cost should "
                f"fall), got {desired_sensitivity!r}"
            )
        max_duration = 8 * ts if max_duration is None else as_positive("max_duration", max_duration)
        if max_duration < ts * (1 - 1e-9):
            raise ValueError(f"max_duration ({max_duration} s) must be at least ts ({ts} s)")
        if tau_window is None:
            tau_window = horizon
        tau_window = as_positive("tau_window", tau_window, allow_zero=True)
        if tau_window > horizon * (1 + 1e-9):
            raise ValueError(f"tau_window ({tau_window} s) must not exceed the horizon")
        durations = []
        for k in range(int(backtracks) + 1):
            # clipped to the horizon before rounding, so that a huge max_duration stays finite
            steps = max(int(round(min(max_duration / 2**k / dt, horizon_steps))), steps_per_sample)
            steps = min(steps, horizon_steps)
            if steps not in durations:
                durations.append(steps)
        self.system = system
        self.cost = cost
        self.input_map = input_map
        self.reference_input = None if reference_input is None else as_signal(
            "reference_input", reference_input, system.n_inputs
        )
        self.horizon = horizon_steps * dt
        self.ts = ts
        self.order = int(order)
        self.R = as_symmetric("R", R, system.n_inputs, definite=True)
        self.feedback = None
        if callable(nominal):
            if steps_per_sample != 1:
                raise ValueError(
                    "a feedback nominal is evaluated once per sample, as the plant holds "
                    "it: use steps_per_sample=1 with it"
                )
            probe = jnp.asarray(nominal(jnp.zeros(system.n_states), jnp.asarray(0.0)))
            if probe.shape != (system.n_inputs,):
                raise ValueError(
                    f"a feedback nominal must map (x, t) to ({system.n_inputs},), got shape "
                    f"{probe.shape}"
                )
            self.feedback = nominal
            self.nominal = "feedback"
        elif isinstance(nominal, str):
            if nominal not in ("zero", "last", "hold"):
                raise ValueError(
                    f"nominal must be 'zero', 'last', 'hold', a vector or a function "
                    f"(x, t) -> u, got {nominal!r}"
                )
            self.nominal: str | np.ndarray = nominal
        else:
            vector = as_vector("nominal", nominal, system.n_inputs)
            outside = np.nonzero((vector < system.lower) | (vector > system.upper))[0]
            if outside.size:
                j = int(outside[0])
                raise ValueError(
                    f"nominal {vector.tolist()} lies outside the input bounds: input "
                    f"'{system.input_names[j]}' = {vector[j]} is not in "
                    f"[{system.lower[j]}, {system.upper[j]}]"
                )
            self.nominal = vector
        self.settings = SACSettings(
            horizon_steps=horizon_steps,
            dt=dt,
            samples_per_step=int(steps_per_sample),
            duration_steps=tuple(durations),
            tau_window_steps=int(math.floor(tau_window / dt + 1e-9)),
            order=self.order,
            tau_exponent=float(tau_exponent),
            desired_sensitivity=float(desired_sensitivity),
        )
        self._plan = jit(self._plan_impl)

    # ------------------------------------------------------------------ pure core
    def default_nominal(self) -> jax.Array:
        """The default control before any action (``zero`` clipped to the bounds)."""
        if isinstance(self.nominal, np.ndarray):
            return jnp.asarray(self.nominal)
        zero = np.clip(np.zeros(self.system.n_inputs), self.system.lower, self.system.upper)
        return jnp.asarray(zero)

    def init_state(self, theta=None) -> ControllerState:
        """The controller state at the start of a run (its parameters, no action yet)."""
        theta = self.system.params if theta is None else theta
        theta = jnp.asarray(as_vector("theta", theta, self.system.n_params))
        u_def = self.default_nominal()
        planned = jnp.broadcast_to(u_def, (self.settings.horizon_steps, self.system.n_inputs))
        weights = SACWeights(jnp.asarray(self.R), self.cost.weights())
        if self.feedback is not None:
            x_guess = jnp.zeros(self.system.n_states)  # the first cycle evaluates it anew
            u_def = self.saturate_feedback(x_guess, jnp.asarray(0.0))
        committed = jnp.zeros(self.settings.horizon_steps, dtype=bool)
        return ControllerState(theta=theta, last_control=u_def, planned=planned, weights=weights,
                               committed=committed)

    def saturate_feedback(self, x, t) -> jax.Array:
        """The feedback nominal at ``(x, t)``, clipped to the input bounds."""
        u = jnp.asarray(self.feedback(x, t), dtype=jnp.float64)
        return jnp.clip(u, jnp.asarray(self.system.lower), jnp.asarray(self.system.upper))

    def _plan_impl(
        self, theta, t0, x0, nominal_controls, weights: SACWeights, committed=None
    ) -> Plan:
        s = self.settings
        system = self.system
        cost = self.cost.with_weights(weights.cost)  # the same cost, its weights traced
        second = s.order == 2
        N = s.horizon_steps
        dt = s.dt
        R = weights.R
        times = t0 + dt * jnp.arange(N + 1)
        if committed is None:
            committed = jnp.zeros(N, dtype=bool)
        feedback = self.feedback is not None
        # a model with actuator states admits only the rates that keep their positions
        # in bounds from x0 (unchanged for a model without: its plan is already boxed)
        nominal_controls = system.project_controls(x0, nominal_controls, dt, s.samples_per_step)

        def law_for(controls, held):
            """The control law of a plan: its committed steps, the feedback elsewhere."""
            def law(k, x):
                return jnp.where(held[k], controls[k], self.saturate_feedback(x, times[k]))
            return law

        if feedback:
            law = law_for(nominal_controls, committed)
            xs, running, terminal, stages, used = rollout_costs(
                system, cost, theta, t0, x0, nominal_controls, dt, with_stages=True,
                control_law=law,
            )
        else:
            xs, running, terminal, stages = rollout_costs(
                system, cost, theta, t0, x0, nominal_controls, dt, with_stages=True
            )
            used = nominal_controls
        # the nominal control u1 at each grid point (the last point keeps the last step's)
        u1 = jnp.concatenate([used, used[-1:]], axis=0)
        J0 = jnp.sum(running) + terminal
        # the nominal cost from step k on: what a needle starting at k can change
        tail0 = jnp.concatenate([jnp.cumsum(running[::-1])[::-1], jnp.zeros(1)]) + terminal
        if feedback:
            rho, omega = closed_loop_adjoints(system, cost, theta, times, xs, law, second)
        else:
            rho, omega = adjoints(system, cost, theta, times, xs, nominal_controls, second, stages)
        h = jax.vmap(lambda x: system.input_matrix(x, theta))(xs)  # (N+1, n, m)
        h_rho = jnp.einsum("knm,kn->km", h, rho)
        lam_max = s.duration_steps[0] * dt
        # a running cost that reads the control, and a reference input for R, add terms
        # to (6), (8) and (10) (asap.insertion); without them the programs are the paper's
        control_cost = cost.depends_on_control
        if control_cost:
            extra = jax.vmap(
                lambda t, x, u: control_cost_model(system, cost, theta, t, x, u)
            )(times, xs, u1)
            h_grad = h_rho + extra.gradient  # the Hamiltonian's gradient in u at u1
        else:
            extra, h_grad = None, h_rho
        pull = None
        if self.reference_input is not None:
            pull = jax.vmap(lambda t: R @ self.reference_input(t))(times)  # R u_r(t)

        def cost_change(k, u):  # (6'): the first-order change of a needle of value u at k
            change = jnp.sum(h_rho[k] * (u - u1[k]))
            if control_cost:
                change = change + cost.running_cost(xs[k], times[k], u) - cost.running_cost(
                    xs[k], times[k], u1[k]
                )
            return change

        if second:
            model = jax.vmap(
                lambda t, x, u, r, o, hh: local_model(system, cost, theta, t, x, u, r, o, hh)
            )(times, xs, u1, rho, omega, h)
            if control_cost:
                model = jax.vmap(with_control_cost)(model, extra, u1)
            if feedback:
                gains, rates = feedback_gains(self.saturate_feedback, committed, times, xs)
                model = jax.vmap(with_feedback_nominal)(
                    model, gains, rates, h, h_grad,
                    jax.vmap(lambda x, u: system.f(x, u, theta))(xs, u1), u1,
                )
            gamma, delta = model.gamma, model.delta

            def action(k, lam):
                return second_order_action(
                    gamma[k], delta[k], h_grad[k], R, lam,
                    control_hessian=None if extra is None else extra.hessian[k],
                    u1=u1[k], reference_pull=None if pull is None else pull[k],
                )

            schedule, regularised = jax.vmap(lambda k: action(k, lam_max))(jnp.arange(N + 1))
        else:
            omega = jnp.zeros((N + 1, system.n_states, system.n_states))
            alpha_d = s.desired_sensitivity * J0

            def action(k, lam):
                return first_order_action(
                    h_grad[k], u1[k], R, alpha_d, None if pull is None else pull[k]
                ), jnp.asarray(False)

            if pull is None:
                schedule = jax.vmap(
                    lambda hr, u: first_order_action(hr, u, R, alpha_d)
                )(h_grad, u1)
            else:
                schedule = jax.vmap(
                    lambda hr, u, p: first_order_action(hr, u, R, alpha_d, p)
                )(h_grad, u1, pull)
            regularised = jnp.zeros(N + 1, dtype=bool)

        saturated = jax.vmap(lambda x, u: system.saturate_at(x, u, lam_max))(xs, schedule)
        # (6) is rho^T h (u - u1) for a control-affine model (plus the control cost's
        # change), and (8) the exact quadratic above: neither needs another pass through
        # the dynamics
        if control_cost:
            grad = jax.vmap(cost_change)(jnp.arange(N + 1), saturated)
        else:
            grad = jnp.sum(h_rho * (saturated - u1), axis=1)
        if second:
            hess = jax.vmap(QuadraticModel.__call__)(model, saturated)
        else:
            hess = jnp.zeros(N + 1)

        # application time: the SAC literature's criterion over the search window;
        # actions start on sample boundaries so that each sample holds one value
        criterion = application_time_criterion(times, t0, saturated, grad, s.tau_exponent)
        k_tau = application_time(criterion, s.tau_window_steps, s.samples_per_step)
        tau = times[k_tau]

        # duration: backtracking on the simulated cost
        steps = jnp.asarray(s.duration_steps)
        lams = steps * dt

        def candidate(n_steps, lam):
            u_raw, _ = action(k_tau, lam)
            u = system.saturate_at(xs[k_tau], u_raw, lam)
            change = needle_cost_change(
                system, cost, theta, t0, k_tau, xs[k_tau], nominal_controls, n_steps, u, dt,
                tail0[k_tau], law_for=law_for if feedback else None, committed=committed,
            )
            predicted = lam * cost_change(k_tau, u)
            if second:
                at_tau = jax.tree_util.tree_map(lambda a: a[k_tau], model)
                predicted = predicted + 0.5 * lam**2 * at_tau(u)
            return u, predicted, change

        found = duration_search(candidate, steps, lams, J0)
        values, predicted, simulated = found.values, found.predicted, found.simulated
        accepted, j = found.accepted, found.index
        controls = jnp.where(
            accepted, needle(nominal_controls, k_tau, steps[j], values[j]), nominal_controls
        )
        # the action moves the actuators' later positions: what follows it is cut anew
        controls = system.project_controls(x0, controls, dt, s.samples_per_step)
        k_step = jnp.arange(N)
        on = (k_step >= k_tau) & (k_step < k_tau + steps[j])
        held = committed | (accepted & on)
        if feedback:
            applied = jnp.where(held[0], controls[0], self.saturate_feedback(x0, t0))
        else:
            applied = controls[0]
        return Plan(
            times=times,
            nominal_controls=used,
            nominal_states=xs,
            nominal_cost=J0,
            adjoint=rho,
            second_adjoint=omega,
            schedule=schedule,
            saturated_schedule=saturated,
            insertion_gradient=grad,
            insertion_hessian=hess,
            regularised=regularised,
            application_time=tau,
            durations=lams,
            candidate_values=values,
            predicted_cost_changes=predicted,
            simulated_cost_changes=simulated,
            accepted=accepted,
            duration=jnp.where(accepted, lams[j], 0.0),
            value=jnp.where(accepted, values[j], u1[k_tau]),
            controls=controls,
            applied_control=applied,
            predicted_cost_change=jnp.where(accepted, predicted[j], 0.0),
            simulated_cost_change=jnp.where(accepted, simulated[j], 0.0),
            committed=held,
        )

    def advance(self, state: ControllerState, plan: Plan) -> ControllerState:
        """Recede by one sample: keep what is committed beyond it, default after."""
        sps = self.settings.samples_per_step
        applied = plan.applied_control
        mode = self.nominal if isinstance(self.nominal, str) else None
        fill = applied if mode in ("last", "hold") else self.default_nominal()
        planned = jnp.concatenate(
            [plan.controls[sps:], jnp.broadcast_to(fill, (sps, self.system.n_inputs))], axis=0
        )
        committed = jnp.concatenate([plan.committed[sps:], jnp.zeros(sps, dtype=bool)])
        if mode == "hold":
            # a step no action holds gets the control in force before it: what will act
            # there if no later cycle commits anything, so the prediction stays what the
            # plant will get; "last" instead keeps the control applied as the step
            # entered, a horizon old by the time it acts (a wrong model's first actions
            # then come back every horizon)
            steps = jnp.arange(committed.shape[0])
            before = jax.lax.cummax(jnp.where(committed, steps, -1))
            planned = jnp.where((before >= 0)[:, None], planned[jnp.maximum(before, 0)],
                                applied)
        return state._replace(last_control=applied, planned=planned, committed=committed)

    def observed(self, state: ControllerState, t, x) -> ControllerState:
        """The state with the cost's weights after the measurement ``(t, x)``
        ([`Cost.observe`][asap.cost.Cost.observe]; unchanged for most costs)."""
        weights = state.weights
        return state._replace(
            weights=weights._replace(cost=self.cost.observe(weights.cost, t, x))
        )

    def cycle(self, state: ControllerState, t, x) -> tuple[ControllerState, jax.Array, CycleInfo]:
        """One pure, jittable controller cycle: ``(state, t, x) -> (state, u, info)``."""
        state = self.observed(state, t, x)
        plan = self._plan_impl(state.theta, t, x, state.planned, state.weights, state.committed)
        state = self.advance(state, plan)
        u = plan.applied_control
        if self.input_map is not None:
            # the map is idempotent, so mapping the receded plan also maps its fill
            u = self.input_map(plan.applied_control)
            state = state._replace(last_control=u, planned=jax.vmap(self.input_map)(state.planned))
        info = CycleInfo(
            accepted=plan.accepted,
            application_time=plan.application_time,
            duration=plan.duration,
            predicted_cost_change=plan.predicted_cost_change,
            simulated_cost_change=plan.simulated_cost_change,
            nominal_cost=plan.nominal_cost,
            regularised=jnp.any(plan.regularised),
            requested_control=plan.applied_control,
        )
        return state, u, info

    # ------------------------------------------------------------------ protocol
    @property
    def sac(self) -> SAC:
        """The single-action controller that plans: this one."""
        return self

    def sac_state(self, state: ControllerState) -> ControllerState:
        """The planning part of a state: all of it."""
        return state

    def last_control(self, state: ControllerState) -> jax.Array:
        """The control applied over the previous sample."""
        return state.last_control

    def with_applied_control(self, state: ControllerState, u) -> ControllerState:
        """Record that the plant received ``u`` over the last sample (a slow actuator
        did not follow the command); the committed plan keeps the commands."""
        return state._replace(last_control=u)

    # ------------------------------------------------------------------ user API
    def check_point(self, t, x) -> tuple[jax.Array, jax.Array]:
        """``(t, x)`` as arrays, refused with a clear error if not finite or of the wrong
        length."""
        x = as_vector("x", x, self.system.n_states)
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        return jnp.asarray(t), jnp.asarray(x)

    def plan(self, t0: float, x0, theta=None, nominal=None) -> Plan:
        """Run one cycle from ``(t0, x0)`` and return all its diagnostics.

        ``theta`` overrides the model parameters; ``nominal`` sets a constant nominal
        control (default: what this controller has committed so far, the default
        control elsewhere).
        """
        state = self._state  # unpacked once: the property rebuilds the pytree
        if state is None:
            state = self.init_state()
        return self.plan_state(state, t0, x0, theta, nominal)

    def plan_state(self, state: ControllerState, t0: float, x0, theta=None, nominal=None) -> Plan:
        """[`plan`][asap.controller.SAC.plan] from a given controller state (its committed
        controls and parameters) rather than this controller's own."""
        t, x = self.check_point(t0, x0)
        theta = state.theta if theta is None else jnp.asarray(
            as_vector("theta", theta, self.system.n_params)
        )
        if nominal is None:
            controls = state.planned
        else:
            u1 = jnp.asarray(as_vector("nominal", nominal, self.system.n_inputs))
            controls = jnp.broadcast_to(u1, state.planned.shape)
        # a constant nominal given here holds everywhere (a feedback nominal included)
        held = state.committed if nominal is None else jnp.ones_like(state.committed)
        weights = self.observed(state, t, x).weights
        return self._plan(theta, t, x, controls, weights, held)

    def step(self, t: float, x) -> np.ndarray:
        """The control to hold over ``[t, t + ts]`` from the measured state ``x``.

        For a user's own real-time loop: call once per sampling period.
        """
        t, x = self.check_point(t, x)
        return self._realtime_step(t, x)

    def reset(self, theta=None) -> None:
        """Forget the last control; optionally set the model parameters."""
        self._state = self.init_state(theta)

    def set_weights(self, R=None, Q=None, P=None, control_weight=None) -> None:
        """Change the control weight ``R`` and, for a
        [`QuadraticTrackingCost`][asap.cost.QuadraticTrackingCost], its weights, from the
        next cycle on, without compiling anything (the weights are part of the state).

        The cost's structure stays: a diagonal weight stays diagonal (a full one needs a
        new cost, and a new controller).
        """
        R_new = self.R if R is None else as_symmetric("R", R, self.system.n_inputs,
                                                    definite=True)
        cost = self.cost
        if Q is not None or P is not None or control_weight is not None:
            if not isinstance(cost, QuadraticTrackingCost):
                raise TypeError("only a QuadraticTrackingCost has weights to set; the "
                                f"cost is a {type(cost).__name__}")
            cost = cost.replace_weights(Q=Q, P=P, control_weight=control_weight)
        changed = cost is not self.cost
        self.R, self.cost = R_new, cost
        state = self._state
        if state is not None:
            # a cost left as it was keeps what it has observed (Cost.observe)
            kept = cost.weights() if changed else state.weights.cost
            self._state = state._replace(weights=SACWeights(jnp.asarray(R_new), kept))

    def set_params(self, theta) -> None:
        """Set the model parameters used from the next cycle on (e.g. new estimates)."""
        state = self._state
        if state is None:
            state = self.init_state()
        theta = jnp.asarray(as_vector("theta", theta, self.system.n_params))
        self._state = state._replace(theta=theta)
