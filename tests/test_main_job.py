"""The main job, ``asap reproduce cart-pendulum``, as the README's first command runs it.

It must write its files and figure, swing the pendulum up with both orders and keep it
up, beat saclib (the SAC authors' first-order C++ library on exactly these settings),
and reproduce the committed result file (``benchmarks/results/cart-pendulum``): the
swing-up is deterministic, so a change that moves its figures is a change of behaviour.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from asap import SimulationResult
from asap.cli import main
from asap.studies.cart_pendulum import SACLIB

COMMITTED = Path(__file__).resolve().parents[1] / "benchmarks/results/cart-pendulum/metrics.json"


@pytest.fixture(scope="module")
def main_job(tmp_path_factory):
    out = tmp_path_factory.mktemp("cart-pendulum")
    assert main(["reproduce", "cart-pendulum", "--out", str(out), "--no-progress"]) == 0
    return out, json.loads((out / "metrics.json").read_text())


def test_writes_its_files_and_figure(main_job):
    out, metrics = main_job
    for name in ("metrics.json", "summary.md", "sac1.npz", "sac2.npz", "sac1.csv", "sac2.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    image = matplotlib.image.imread(out / "swing_up.png")
    assert image.ndim == 3 and image.shape[0] > 400 and image.shape[1] > 400
    assert np.ptp(image[..., :3]) > 0.5, "the figure is blank"
    summary = (out / "summary.md").read_text()
    assert "| sac1 |" in summary and "| sac2 |" in summary and "saclib" in summary
    run = SimulationResult.load(out / "sac2.npz")
    assert run.state.shape == (601, 4) and run.meta["order"] == 2
    assert metrics["machine"]["cpus"] >= 1 and "date" in metrics["machine"]


@pytest.mark.parametrize("order", [1, 2])
def test_swings_up_stays_up_and_beats_saclib(main_job, order):
    _, metrics = main_job
    (run,) = [r for r in metrics["runs"] if r["order"] == order]
    assert not run["diverged"] and run["upright_last_2s"]
    assert run["upright_from_s"] is not None
    assert run["tracking_cost"] < SACLIB["tracking_cost"]
    assert run["upright_from_s"] < SACLIB["upright_from_s"]


def test_reproduces_the_committed_results(main_job):
    _, metrics = main_job
    committed = json.loads(COMMITTED.read_text())
    for new, old in zip(metrics["runs"], committed["runs"], strict=True):
        assert new["order"] == old["order"]
        assert new["tracking_cost"] == pytest.approx(old["tracking_cost"], rel=1e-9)
        assert new["upright_from_s"] == pytest.approx(old["upright_from_s"], abs=1e-9)
        assert new["upright_last_2s"] == old["upright_last_2s"]
        assert new["max_cart_position_m"] == pytest.approx(old["max_cart_position_m"], rel=1e-9)
