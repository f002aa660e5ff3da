"""The cart-pendulum swing-up: both orders swing up and stay up, and beat saclib."""

import pytest

from asap.studies.cart_pendulum import SACLIB, run_swing_up, swing_up_metrics


@pytest.mark.parametrize("order", [1, 2])
def test_swing_up_and_stay_upright(order):
    result = run_swing_up(order, engine="scan")
    metrics = swing_up_metrics(result, order)
    assert not metrics["diverged"]
    assert metrics["upright_last_2s"]
    assert metrics["upright_from_s"] is not None
    # the SAC authors' first-order C++ library on exactly these settings
    assert metrics["tracking_cost"] < SACLIB["tracking_cost"]
    assert metrics["upright_from_s"] < SACLIB["upright_from_s"]
