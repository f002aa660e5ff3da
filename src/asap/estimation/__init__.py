"""Online parameter estimation for linearly parameterised systems, eqs. (11)-(17), (27)-(29).

* [`LinearParameterisation`][asap.estimation._parameterisation.LinearParameterisation] derives
  ``xdot_i = phi_i(x, u)^T theta_U + kappa_i(x, u)`` from a [`System`][asap.system.System] by
  automatic differentiation and refuses models that are not linear in the unknown parameters.
* [`RegressionFilter`][asap.estimation._filters.RegressionFilter] turns sampled states into ``z =
  theta_U^T phi_f`` with the filters ``s/(s+a)`` and ``1/(s+a)`` (no accelerations needed).
* [`DiscreteRLS`][asap.estimation._rls.DiscreteRLS] ((15)-(17), stable form) and
  [`ContinuousRLS`][asap.estimation._rls.ContinuousRLS] ((12)-(14),
  normalised, integrated exactly per sample) estimate ``theta_U``, with optional
  forgetting, covariance bounds and resetting, projection onto a box and a dead zone.
* [`OnlineEstimator`][asap.estimation._online.OnlineEstimator] chains the three for a closed loop,
  as pure functions of a pytree state (jittable, usable inside ``jax.lax.scan``).
"""

from asap.estimation._discrete import (
    DiscreteEstimator,
    DiscreteParameterisation,
    OneStepRegression,
    PreviousSample,
)
from asap.estimation._filters import FilterState, RegressionFilter, lowpass_coefficients
from asap.estimation._implicit import (
    ImplicitEstimator,
    ImplicitFilterState,
    ImplicitParameterisation,
    ImplicitRegressionFilter,
)
from asap.estimation._online import OnlineEstimator, OnlineState
from asap.estimation._parameterisation import (
    EstimatorGroup,
    LinearParameterisation,
    NotLinearInParametersError,
)
from asap.estimation._rls import ContinuousRLS, DiscreteRLS, RLSState, default_normaliser

__all__ = [
    "ContinuousRLS",
    "DiscreteEstimator",
    "DiscreteParameterisation",
    "DiscreteRLS",
    "EstimatorGroup",
    "FilterState",
    "ImplicitEstimator",
    "ImplicitFilterState",
    "ImplicitParameterisation",
    "ImplicitRegressionFilter",
    "LinearParameterisation",
    "NotLinearInParametersError",
    "OnlineEstimator",
    "OnlineState",
    "OneStepRegression",
    "PreviousSample",
    "RLSState",
    "RegressionFilter",
    "default_normaliser",
    "lowpass_coefficients",
]
