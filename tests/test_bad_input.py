"""Bad input gets a clear error naming what is wrong, before any long work; names and
values are never changed silently; a run that goes wrong says so."""

from __future__ import annotations

import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

import asap
from asap.simulation import Divergence, ResultFileError


def pendulum(x, u, theta):
    return jnp.array([x[1], -theta[0] * jnp.sin(x[0]) + theta[1] * u[0]])


@pytest.fixture(scope="module")
def system():
    return asap.System(pendulum, 2, 1, {"g": 9.81, "b": 1.0}, input_bounds=(-5.0, 5.0),
                       name="pendulum")


@pytest.fixture(scope="module")
def cost():
    return asap.QuadraticTrackingCost([10.0, 1.0], [0.0, 0.0], [0.0, 0.0])


@pytest.fixture(scope="module")
def short_run(system, cost):
    sac = asap.SAC(system, cost, 0.3, 0.05, order=1)
    return asap.simulate(system, sac, [0.5, 0.0], 0.5, engine="scan")


# ---------------------------------------------------------------------- names kept whole
def test_save_keeps_every_dot_of_the_name(short_run, tmp_path):
    a = short_run.save(tmp_path / "run_zeta0.25")
    b = short_run.save(tmp_path / "run_zeta0.5")
    c = short_run.save(tmp_path / "run.dat")
    d = short_run.save(tmp_path / "run.npz")
    assert [p.name for p in (a, b, c, d)] == [
        "run_zeta0.25.npz", "run_zeta0.5.npz", "run.dat.npz", "run.npz"]
    assert all(p.is_file() for p in (a, b, c, d))


def test_plot_keeps_every_dot_of_the_name(short_run, tmp_path):
    import matplotlib.pyplot as plt

    for name in ("R0.05.png", "R0.5.png", "run.xyz", "plain"):
        plt.close(short_run.plot(tmp_path / name))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "R0.05.png", "R0.5.png", "plain.png", "run.xyz.png"]


# ---------------------------------------------------------------------- damaged files
@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", b"\x00\x01random bytes" * 9])
def test_loading_a_damaged_result_names_the_file(tmp_path, content):
    path = tmp_path / "damaged.npz"
    path.write_bytes(content)
    with pytest.raises(ResultFileError, match="damaged.npz"):
        asap.SimulationResult.load(path)


def test_loading_a_truncated_or_foreign_archive_names_the_file(short_run, tmp_path):
    good = short_run.save(tmp_path / "good.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ResultFileError, match="cut.npz"):
        asap.SimulationResult.load(cut)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.arange(3))
    with pytest.raises(ResultFileError, match="foreign.npz.*no time"):
        asap.SimulationResult.load(foreign)
    single = tmp_path / "single.npy"
    np.save(single, np.arange(3))
    with pytest.raises(ResultFileError, match="single.npy"):
        asap.SimulationResult.load(single)
    pickled = tmp_path / "pickled.npz"
    with zipfile.ZipFile(pickled, "w") as z:
        z.writestr("header.npy", b"not an array")
    with pytest.raises(ResultFileError, match="pickled.npz"):
        asap.SimulationResult.load(pickled)
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        asap.SimulationResult.load(tmp_path / "missing.npz")


# ---------------------------------------------------------------------- models and costs
def test_a_model_that_reads_more_parameters_than_given_is_refused():
    with pytest.raises(ValueError, match="reads more parameters than the 1 given"):
        asap.System(pendulum, 2, 1, [9.81])


def test_an_integer_valued_model_is_refused_with_advice():
    def integer(x, u, theta):
        return jnp.array([1, 2]) + 0 * x.astype(int) + 0 * u.astype(int)

    with pytest.raises(TypeError, match="floating-point.*1.0 rather than 1"):
        asap.System(integer, 2, 1, [1.0])


def test_a_clip_inside_the_model_is_not_control_affine():
    def clipped(x, u, theta):
        return jnp.array([x[1], -theta[0] * jnp.sin(x[0]) + jnp.clip(u[0], -2.0, 2.0)])

    with pytest.raises(asap.NotControlAffineError, match="input 'u0' at its lower bound"):
        asap.System(clipped, 2, 1, [9.81], input_bounds=(-10.0, 10.0))
    # within the clip's range the same model is affine, and accepted
    asap.System(clipped, 2, 1, [9.81], input_bounds=(-2.0, 2.0))


def test_bounds_of_the_wrong_length_name_the_argument():
    with pytest.raises(ValueError, match="input_bounds: the lower bound must be a scalar or "
                                         "hold 1 values"):
        asap.System(pendulum, 2, 1, [9.81, 1.0], input_bounds=([-1.0, -2.0], 1.0))
    with pytest.raises(TypeError, match="input_bounds: the upper bound must be numbers"):
        asap.System(pendulum, 2, 1, [9.81, 1.0], input_bounds=(-1.0, "big"))


def test_a_weight_that_is_not_numbers_names_the_argument():
    with pytest.raises(TypeError, match="Q must be"):
        asap.QuadraticTrackingCost("abc", [0.0], [0.0])
    with pytest.raises(TypeError, match="P must be"):
        asap.QuadraticTrackingCost([1.0, 1.0], ["a", "b"], [0.0, 0.0])
    with pytest.raises(TypeError, match="reference must be"):
        asap.QuadraticTrackingCost([1.0, 1.0], [0.0, 0.0], ["up", "down"])


def test_a_reference_that_is_not_finite_is_refused():
    with pytest.raises(ValueError, match="finite"):
        asap.QuadraticTrackingCost([1.0, 1.0], [0.0, 0.0], [np.nan, 0.0])
    with pytest.raises(ValueError, match=r"reference\(0\) must be finite"):
        asap.QuadraticTrackingCost([1.0, 1.0], [0.0, 0.0],
                                   lambda t: jnp.array([jnp.log(t), 0.0]))


# ---------------------------------------------------------------------- the controller
@pytest.mark.parametrize("kwargs, match", [
    ({"tau_exponent": float("nan")}, "tau_exponent"),
    ({"tau_exponent": -1.0}, "tau_exponent"),
    ({"desired_sensitivity": 5.0}, "desired_sensitivity must be a finite negative"),
    ({"desired_sensitivity": float("nan")}, "desired_sensitivity"),
    ({"desired_sensitivity": "steep"}, "desired_sensitivity must be a number"),
    ({"nominal": [7.0]}, r"nominal \[7.0\] lies outside the input bounds.*'u0' = 7.0"),
    ({"horizon": 0.33}, r"horizon \(0.33 s\) must be a whole number of prediction steps"),
    ({"horizon": 9e306}, r"horizon \(9e\+306 s\) is inf prediction steps"),
])
def test_sac_refuses_settings_that_would_act_wrongly(system, cost, kwargs, match):
    args = {"horizon": 0.3, "ts": 0.05, **kwargs}
    with pytest.raises((ValueError, TypeError), match=match):
        asap.SAC(system, cost, args.pop("horizon"), args.pop("ts"), **args)


# ---------------------------------------------------------------------- simulation
def test_rate_limits_of_the_wrong_length_are_refused(system, cost):
    sac = asap.SAC(system, cost, 0.3, 0.05, order=1)
    two = asap.System(lambda x, u, th: jnp.array([u[0], u[1]]), 2, 2, [], name="two")
    sac2 = asap.SAC(two, asap.QuadraticTrackingCost([1.0, 1.0], [0.0, 0.0], [0.0, 0.0]),
                    0.3, 0.05, order=1)
    with pytest.raises(ValueError, match="one rate per input"):
        asap.simulate(two, sac2, [0.0, 0.0], 0.2, rate_limits=[0.005])
    with pytest.raises(ValueError, match="one rate per input"):
        asap.simulate(system, sac, [0.0, 0.0], 0.2, rate_limits=[1.0, 2.0])


def test_a_run_too_large_for_memory_is_refused_before_it_starts(system, cost):
    sac = asap.SAC(system, cost, 0.3, 0.05, order=1)
    with pytest.raises(ValueError, match=r"t_final \(1e\+09 s\).*GB"):
        asap.simulate(system, sac, [0.0, 0.0], 1e9)


def test_a_cost_that_is_not_finite_at_the_start_is_refused(system):
    cost = asap.Cost(lambda x, t: jnp.log(x[0]))
    sac = asap.SAC(system, asap.Cost(lambda x, t: x[0] ** 2), 0.3, 0.05, order=1)
    with pytest.raises(ValueError, match="running cost is not finite at the initial state"):
        asap.simulate(system, sac, [-1.0, 0.0], 0.2, cost=cost)


def test_a_cost_that_turns_non_finite_stops_the_run(system):
    # finite at the start, NaN once the angle passes 1 rad
    cost = asap.Cost(lambda x, t: x[0] ** 2 + jnp.sqrt(1.0 - x[0]))
    sac = asap.SAC(system, asap.Cost(lambda x, t: -x[0]), 0.3, 0.05, order=1)
    result = asap.simulate(system, sac, [0.9, 2.0], 1.0, cost=cost, engine="scan")
    assert result.diverged and result.meta["stopped_non_finite"]
    assert result.meta["diverged_reason"] == "non-finite state or control"
    assert np.isfinite(result.total_cost)


def test_a_divergence_bound_the_user_sets_is_recorded_with_its_time(system, cost):
    sac = asap.SAC(system, cost, 0.3, 0.05, order=1)
    free = asap.simulate(system, sac, [3.0, 6.0], 1.0, engine="scan")
    assert not free.diverged
    bounded = asap.simulate(system, sac, [3.0, 6.0], 1.0, engine="scan",
                            divergence=Divergence(state_norm=6.5))
    assert bounded.diverged and not bounded.meta["stopped_non_finite"]
    assert bounded.meta["diverged_reason"] == "state norm above 6.5"
    k = int(np.argmax(np.linalg.norm(bounded.state, axis=1) > 6.5))
    assert bounded.meta["diverged_at"] == pytest.approx(bounded.time[k])
    np.testing.assert_array_equal(bounded.state, free.state)  # recorded, not stopped
    boxed = asap.simulate(system, sac, [3.0, 6.0], 1.0, engine="scan",
                          divergence=Divergence(state_box=([-np.inf, -1.0], [np.inf, 1.0])))
    assert boxed.meta["diverged_reason"] == "state outside its box"
    assert boxed.meta["diverged_at"] == 0.0
    tracked = asap.simulate(system, sac, [0.1, 0.0], 1.0, engine="scan",
                            divergence=Divergence(tracking_error=0.05, states=(0,)))
    assert tracked.meta["diverged_reason"] == "tracking error above 0.05"
    with pytest.raises(ValueError, match="divergence.states"):
        asap.simulate(system, sac, [0.1, 0.0], 1.0, divergence=Divergence(states=(5,)))
    with pytest.raises(ValueError, match="state_norm"):
        Divergence(state_norm=-1.0)
