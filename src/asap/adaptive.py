"""The indirect adaptive loop of Fig. 2: estimates feed the controller every cycle.

At each sample an [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] processes the
measured state and the input held over the last period; its estimate becomes the parameter
vector the SAC controller predicts with, eqs. (2)-(3), and synthesises with, eq. (10),
in the same cycle (certainty equivalence).

A run can also keep its initial parameters (``init_state(theta, adapt=False)``): the
estimator still runs but SAC does not take its estimate. That is the paper's
non-adaptive controller, or the oracle when ``theta`` is the truth, in the same compiled
program as the adaptive one, so that the three variants of a study batch together.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asap._validation import as_vector
from asap.controller import SAC, ControllerState, Plan
from asap.estimation import OnlineEstimator, OnlineState
from asap.realtime import RealtimeMixin
from asap.simulation import simulate


class AdaptiveState(NamedTuple):
    """The controller's and the estimator's state, and whether the estimate is used."""

    controller: ControllerState
    estimator: OnlineState
    adapt: jax.Array  # () bool: SAC plans with the estimate (else with its initial theta)


class AdaptiveCycleInfo(NamedTuple):
    """Per-cycle record of the adaptive loop (the controller's, plus estimation)."""

    accepted: jax.Array
    application_time: jax.Array
    duration: jax.Array
    predicted_cost_change: jax.Array
    simulated_cost_change: jax.Array
    nominal_cost: jax.Array
    regularised: jax.Array
    requested_control: jax.Array  # SAC's command before its input map
    theta: jax.Array  # (p,) the estimate used in this cycle
    prediction_error: jax.Array  # (rows,) a priori regression error eps, NaN if no update
    excitation: jax.Array  # (groups,) smallest eigenvalue of the windowed information
    excitation_ratio: jax.Array  # (groups,) unit-free: prior variance the window removes
    estimation_skipped: jax.Array  # the sample was rejected as non-finite
    covariance_resets: jax.Array  # (groups,) times P was reset to P0 so far (RLSState.resets)


class AdaptiveSAC(RealtimeMixin):
    """Adaptive single-action control: ``controller`` with online ``estimator``.

    Parameters
    ----------
    controller:
        A [`SAC`][asap.controller.SAC] whose model is linear in the estimated parameters.
    estimator:
        An [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] for the same system and
        sampling period.
    """

    def __init__(self, controller: SAC, estimator: OnlineEstimator) -> None:
        if not isinstance(controller, SAC):
            raise TypeError(f"controller must be an asap.SAC, got {type(controller).__name__}")
        if not isinstance(estimator, OnlineEstimator):
            raise TypeError(
                f"estimator must be an asap.estimation.OnlineEstimator, got "
                f"{type(estimator).__name__}"
            )
        est_system = estimator.parameterisation.system
        if (
            est_system.n_states != controller.system.n_states
            or est_system.n_inputs != controller.system.n_inputs
            or est_system.n_params != controller.system.n_params
        ):
            raise ValueError("estimator and controller must be for the same system dimensions")
        if not np.isclose(estimator.ts, controller.ts):
            raise ValueError(
                f"estimator.ts ({estimator.ts}) must equal controller.ts ({controller.ts})"
            )
        self.controller = controller
        self.estimator = estimator

    @property
    def system(self):
        return self.controller.system

    @property
    def cost(self):
        return self.controller.cost

    @property
    def ts(self) -> float:
        return self.controller.ts

    @property
    def sac(self) -> SAC:
        """The single-action controller that plans."""
        return self.controller

    def init_state(self, theta=None, adapt: bool = True) -> AdaptiveState:
        """Start from the initial estimate ``theta`` (default: the model's parameters).

        With ``adapt=False`` SAC keeps ``theta`` throughout (the estimator still runs).
        """
        theta = self.system.params if theta is None else as_vector(
            "theta", theta, self.system.n_params
        )
        return AdaptiveState(
            controller=self.controller.init_state(theta),
            estimator=self.estimator.init(jnp.asarray(theta)),
            adapt=jnp.asarray(bool(adapt)),
        )

    def cycle(self, state: AdaptiveState, t, x):
        """Estimate from ``x``, then run one SAC cycle with the new estimate (pure)."""
        est = self.estimator.update(state.estimator, x, state.controller.last_control)
        theta = jnp.where(state.adapt, self.estimator.estimate(est), state.controller.theta)
        cstate = state.controller._replace(theta=theta)
        cstate, u, info = self.controller.cycle(cstate, t, x)
        full = AdaptiveCycleInfo(
            **info._asdict(),
            theta=theta,
            prediction_error=est.eps,
            excitation=self.estimator.excitation(est),
            excitation_ratio=self.estimator.excitation_ratio(est),
            estimation_skipped=est.skipped,
            covariance_resets=est.rls.resets,
        )
        return AdaptiveState(cstate, est, state.adapt), u, full

    def sac_state(self, state: AdaptiveState) -> ControllerState:
        """The planning part of a state (its ``theta`` is the estimate last used)."""
        return state.controller

    def last_control(self, state: AdaptiveState) -> jax.Array:
        """The control applied over the previous sample: what the estimator regresses on."""
        return state.controller.last_control

    def with_applied_control(self, state: AdaptiveState, u) -> AdaptiveState:
        """Record that the plant received ``u`` (a slow actuator): the estimator then
        regresses on the input that acted, not on the command."""
        return state._replace(controller=state.controller._replace(last_control=u))

    def step(self, t: float, x) -> np.ndarray:
        """The control to hold over ``[t, t + ts]``, after updating the estimates."""
        t, x = self.controller.check_point(t, x)
        return self._realtime_step(t, x)

    def plan(self, t0: float, x0, theta=None, nominal=None) -> Plan:
        """The next cycle's diagnostics from ``(t0, x0)``, as [`SAC.plan`][asap.controller.SAC.plan]
        gives them, with the current estimate (or ``theta``) and the committed controls.

        The estimator is not updated: this is what SAC would plan with what the loop
        knows now, not a cycle of the loop.
        """
        state = self._state
        if state is None:
            state = self.init_state()
        if theta is None:
            theta = self.estimator.estimate(state.estimator)
        return self.controller.plan_state(self.sac_state(state), t0, x0, theta, nominal)

    def set_weights(self, R=None, Q=None, P=None, control_weight=None) -> None:
        """Change SAC's weights from the next cycle on without compiling
        ([`SAC.set_weights`][asap.controller.SAC.set_weights]); the estimation goes on."""
        cost = self.controller.cost
        self.controller.set_weights(R=R, Q=Q, P=P, control_weight=control_weight)
        state = self._state
        if state is not None:
            weights = self.controller.init_state().weights
            if self.controller.cost is cost:  # as SAC: it keeps what it has observed
                weights = weights._replace(cost=state.controller.weights.cost)
            self._state = state._replace(controller=state.controller._replace(weights=weights))

    def set_params(self, theta) -> None:
        """Restart the estimation from ``theta``: the estimate and SAC's model parameters
        become ``theta`` and the covariance ``p0`` again; the committed controls stay."""
        state = self._state
        if state is None:
            state = self.init_state()
        theta = as_vector("theta", theta, self.system.n_params)
        fresh = self.init_state(theta, adapt=bool(state.adapt))
        self._state = fresh._replace(
            controller=state.controller._replace(theta=jnp.asarray(theta))
        )

    @property
    def estimate(self) -> np.ndarray:
        """The current full parameter estimate."""
        state = self._state
        if state is None:
            return np.asarray(self.system.params)
        return np.asarray(self.estimator.estimate(state.estimator))

    def reset(self, theta=None) -> None:
        """Forget the last control and the committed actions, and restart the estimation
        from ``theta`` (default the model's parameters)."""
        self._state = self.init_state(theta)


VARIANTS = ("adaptive", "non-adaptive", "oracle")


def simulate_variants(
    plant,
    adaptive: AdaptiveSAC,
    x0,
    t_final: float,
    theta0,
    **simulate_kwargs,
) -> dict:
    """Run the paper's three variants side by side on the same plant.

    * ``"adaptive"``: estimates updated online from ``theta0`` (Fig. 2);
    * ``"non-adaptive"``: ``theta0`` kept throughout (the paper's "n-adap");
    * ``"oracle"``: the plant's true parameters.

    Returns ``{variant: SimulationResult}``. Each result's ``info`` holds ``theta``
    (the parameters used each cycle, ``(K, p)``) and ``param_error``, the relative
    error ``(theta - theta*) / |theta*|`` against the plant's parameters (absolute where
    a true value is 0); the adaptive run also holds ``prediction_error`` and
    ``excitation`` (see [`AdaptiveCycleInfo`][asap.adaptive.AdaptiveCycleInfo]).
    """
    theta0 = as_vector("theta0", theta0, adaptive.system.n_params)
    truth = np.asarray(plant.params)
    runs = {
        "adaptive": simulate(plant, adaptive, x0, t_final, theta=theta0, **simulate_kwargs),
        "non-adaptive": simulate(
            plant, adaptive.controller, x0, t_final, theta=theta0, **simulate_kwargs
        ),
        "oracle": simulate(
            plant, adaptive.controller, x0, t_final, theta=truth, **simulate_kwargs
        ),
    }
    scale = np.where(truth != 0, np.abs(truth), 1.0)
    for variant, result in runs.items():
        K = result.control.shape[0]
        if "theta" not in result.info:
            fixed = theta0 if variant == "non-adaptive" else truth
            result.info["theta"] = np.broadcast_to(fixed, (K, truth.size)).copy()
        result.info["param_error"] = (result.info["theta"] - truth) / scale
        result.meta["variant"] = variant
    return runs


__all__ = ["VARIANTS", "AdaptiveCycleInfo", "AdaptiveSAC", "AdaptiveState", "simulate_variants"]
