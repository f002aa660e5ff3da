"""The fish-basin benchmark's mapping of a state at time t to a start at t = 0."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from asap.studies import fish

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("fish_basin", ROOT / "benchmarks" / "fish_basin.py")
fish_basin = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fish_basin)


@pytest.mark.parametrize("t", [0.0, 7.3, 45.0, 100.0, 180.0])
def test_a_state_on_the_reference_maps_to_the_reference_start(t):
    ref = np.asarray(fish.fish_reference(np.asarray(t)))[:2]
    heading = 2.0 * np.pi * t / fish.LAP
    x = np.array([*ref, heading, fish.SPEED, 0.0, fish.YAW_RATE])
    np.testing.assert_allclose(fish_basin.to_start(x, t), fish.X0, atol=1e-12)


def test_the_mapping_keeps_the_distance_and_bearing_to_the_reference():
    # a state off the reference keeps its offset in the reference's own frame
    rng = np.random.default_rng(0)
    for t in rng.uniform(0.0, 360.0, size=5):
        ref = np.asarray(fish.fish_reference(np.asarray(t)))[:2]
        x = np.array([*(ref + rng.normal(scale=0.05, size=2)), rng.normal(), 0.02, 1e-3, 0.03])
        x0 = fish_basin.to_start(x, t)
        start = np.asarray(fish.fish_reference(np.asarray(0.0)))[:2]
        assert np.isclose(np.linalg.norm(x0[:2] - start), np.linalg.norm(x[:2] - ref))
        centre = np.array([0.0, fish.RADIUS])
        assert np.isclose(np.linalg.norm(x0[:2] - centre), np.linalg.norm(x[:2] - centre))
        np.testing.assert_array_equal(x0[3:], x[3:])  # body-frame velocities unchanged
