import csv

import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.simulation import SimulationResult


@pytest.fixture(scope="module")
def short_run(coupled_system, coupled_cost):
    controller = asap.SAC(coupled_system, coupled_cost, 0.5, 0.05)
    return coupled_system, controller


def test_loop_and_scan_engines_agree(short_run):
    system, controller = short_run
    plant = system.with_params([2.2, 0.4])
    a = asap.simulate(plant, controller, [0.4, -0.3, 0.6], 1.0, engine="loop")
    b = asap.simulate(plant, controller, [0.4, -0.3, 0.6], 1.0, engine="scan")
    np.testing.assert_allclose(a.state, b.state, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a.control, b.control, rtol=1e-10, atol=1e-12)
    assert a.state.shape == (21, 3) and a.control.shape == (20, 2)
    assert a.cycle_time.shape == (20,) and np.all(a.cycle_time > 0)
    assert a.meta["timing"] == "per-cycle"
    # the reported cost is the integral of the running cost along the plant's motion
    trapezoid = np.sum(0.5 * (a.running_cost[1:] + a.running_cost[:-1]) * 0.05)
    assert a.total_cost == pytest.approx(trapezoid, rel=2e-2)


def test_batch_equals_run_by_run(short_run):
    system, controller = short_run
    thetas = np.array([[2.0, 0.5], [3.0, 0.25], [1.0, 0.75]])
    x0s = np.array([[0.4, -0.3, 0.6], [0.1, 0.2, -0.3], [-0.5, 0.0, 0.1]])
    batch = asap.simulate_batch(system, controller, x0s, 1.0, thetas)
    for i in range(3):
        single = asap.simulate(system, controller, x0s[i], 1.0, engine="scan", theta=thetas[i])
        np.testing.assert_allclose(batch[i].state, single.state, rtol=0, atol=1e-9)
        np.testing.assert_allclose(batch[i].control, single.control, rtol=0, atol=1e-9)


def test_save_load_and_csv_round_trip(short_run, tmp_path):
    system, controller = short_run
    r = asap.simulate(system, controller, [0.4, -0.3, 0.6], 0.5, engine="scan")
    path = r.save(tmp_path / "run.npz")
    loaded = SimulationResult.load(path)
    np.testing.assert_array_equal(loaded.state, r.state)
    np.testing.assert_array_equal(loaded.info["accepted"], r.info["accepted"])
    assert loaded.state_names == ("p", "q", "r")
    assert loaded.meta["ts"] == 0.05
    csv_path = r.to_csv(tmp_path / "run.csv")
    with open(csv_path) as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:4] == ["time", "p", "q", "r"]
    assert len(rows) == 1 + r.time.size
    assert float(rows[3][1]) == pytest.approx(r.state[2, 0])
    assert rows[-1][7:9] == ["", ""]  # no control after the final time
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_divergence_is_flagged_and_frozen():
    def dyn(x, u, theta):
        return jnp.array([theta[0] * x[0] ** 3 + u[0]])

    system = asap.System(dyn, 1, 1, [1.0], input_bounds=(-0.01, 0.01), sample_states=[[0.1]])
    cost = asap.QuadraticTrackingCost([1.0], [0.0], [0.0])
    controller = asap.SAC(system, cost, 0.1, 0.05)
    plant = system.with_params([50.0])
    r = asap.simulate(plant, controller, [3.0], 2.0, engine="scan")
    assert r.diverged and r.meta["diverged_at"] is not None
    assert np.all(np.isfinite(r.state)) and np.all(np.isfinite(r.control))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x0=[0.0, 0.0]), "x0 must have length 3"),
        (dict(x0=[np.nan, 0.0, 0.0]), "x0 must be finite"),
        (dict(t_final=-1.0), "t_final"),
        (dict(ts=0.1), "must equal the controller's ts"),
        (dict(substeps=0), "substeps"),
        (dict(engine="fast"), "engine"),
    ],
)
def test_bad_simulation_arguments(short_run, kwargs, match):
    system, controller = short_run
    args = dict(x0=[0.4, -0.3, 0.6], t_final=1.0)
    args.update(kwargs)
    x0 = args.pop("x0")
    t_final = args.pop("t_final")
    with pytest.raises(ValueError, match=match):
        asap.simulate(system, controller, x0, t_final, **args)
