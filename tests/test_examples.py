"""The examples run, in their short versions, and do what they print."""

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pendulum_v1_with_the_true_model_and_adaptive(capsys):
    figures = load("pendulum_v1").main(["--quick"])
    out = capsys.readouterr().out
    assert "mean return" in out and "measured" in out
    for order in (1, 2):
        true = figures[f"true model, order {order}"]
        adaptive = figures[f"adaptive from 2 theta*, order {order}"]
        assert true["step_ms"] > 0
        # three episodes of 60 steps; a pendulum left hanging costs about 10 a step
        assert true["mean_return"] > -150
        assert adaptive["mean_return"] > -200
        assert adaptive["error"]["the end"] < 0.05  # from 100 % off


def test_inverted_pendulum_v5_with_the_true_model_and_adaptive(capsys):
    module = load("inverted_pendulum_v5")
    figures = module.main(["--quick"])
    assert "largest |cart x|" in capsys.readouterr().out
    for order in (1, 2):
        assert figures[f"true model, order {order}"]["min_return"] == 100  # every step upright
        adaptive = figures[f"adaptive from gain 400, order {order}"]
        assert adaptive["min_return"] == 100
        assert adaptive["gain"]["the end"] == pytest.approx(module.GAIN, rel=0.01)
