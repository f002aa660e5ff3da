"""Bad input to the controller gets a clear error naming the argument."""

import numpy as np
import pytest

import asap
from asap.models import cart_pendulum
from asap.studies.cart_pendulum import swing_up_cost


@pytest.fixture(scope="module")
def system():
    return cart_pendulum()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(R=-1.0), "R must be positive definite"),
        (dict(R=np.zeros((1, 1))), "R must be positive definite"),
        (dict(horizon=0.01), "horizon .* must be at least ts"),
        (dict(ts=0.0), "ts must be"),
        (dict(order=3), "order must be 1 or 2"),
        (dict(max_duration=0.001), "max_duration"),
        (dict(nominal="coast"), "nominal"),
        (dict(nominal=[1.0, 2.0]), "nominal must have length 1"),
        (dict(tau_window=5.0), "tau_window"),
        (dict(steps_per_sample=0), "steps_per_sample"),
    ],
)
def test_bad_settings_are_refused(system, kwargs, match):
    args = dict(horizon=1.2, ts=1 / 60)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        asap.SAC(system, swing_up_cost(), **args)


def test_wrong_cost_dimension_is_refused(system):
    cost = asap.QuadraticTrackingCost(np.eye(3), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="cost has 3 states"):
        asap.SAC(system, cost, 1.2, 1 / 60)


def test_non_finite_and_misshapen_states_are_refused(system):
    controller = asap.SAC(system, swing_up_cost(), 0.2, 0.05)
    with pytest.raises(ValueError, match="x must be finite"):
        controller.step(0.0, [np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="x must have length 4"):
        controller.plan(0.0, [0.0, 0.0])
    with pytest.raises(ValueError, match="theta must be finite"):
        controller.plan(0.0, [0.1, 0, 0, 0], theta=[np.inf, 1.0, 0.0])
    with pytest.raises(ValueError, match="t must be finite"):
        controller.step(np.inf, [0.1, 0, 0, 0])
