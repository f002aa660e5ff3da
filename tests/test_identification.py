"""Identification of the robotic fish: recovery on simulated runs, bad data, real data."""

import importlib
import json
import os
import re
import shutil
import xml.etree.ElementTree as ET
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap  # noqa: F401  (enables float64)
from asap import identification as ident
from asap._io import write_json
from asap.cli import main
from asap.integrators import integrate
from folders import read_only_folder

# the module, not the factory function that asap.models re-exports under its name
rf = importlib.import_module("asap.models.robotic_fish")
# the driver's module, whose fit a test replaces (the package exports identify_fish)
identify_module = importlib.import_module("asap.identification.identify")

DT = 1.0 / 30.0
# tail-beat wobble of the real runs (std), see the data's README
NOISE_STD = np.array([0.014, 0.016, 0.58])


def _real_data_dir() -> Path | None:
    candidates = [os.environ.get("ASAP_FISH_DATA")]
    here = Path(__file__).resolve()
    candidates += [str(p / "shared" / "data" / "robotic-fish") for p in here.parents]
    for c in candidates:
        if c and (Path(c) / "README.md").exists():
            return Path(c)
    return None


REAL_DATA = _real_data_dir()


@partial(jax.jit, static_argnums=3)
def _simulate_full(theta, x0, w, steps):
    """Noise-free runs of (30)-(35), one per row of ``x0`` and ``w`` (one compilation)."""

    def one(x, wi):
        def field(y, _t):
            return rf.fish_dynamics(y, wi, theta, rf.OMEGA_A_DATA)

        return integrate(field, x, 0.0, DT, steps)

    return jax.vmap(one)(x0, w)


def _write_run(folder: Path, k: int, t, x, amplitude, bias, rng, noise=1.0):
    """Write the full states ``x (n, 6)`` at times ``t`` as ``folder/STATES<k>.txt`` (with
    a control file) with ``noise`` times the real runs' noise: a 2 Hz wobble (64 % of the
    variance) plus white noise (36 %)."""
    vel = x[:, 3:6].copy()
    phase = rng.uniform(0, 2 * np.pi, 3)
    freq = rng.uniform(1.85, 2.35)
    std = noise * NOISE_STD
    vel += 0.8 * std * np.sqrt(2) * np.sin(2 * np.pi * freq * t[:, None] + phase)
    vel += 0.6 * std * rng.standard_normal(vel.shape)
    folder.mkdir(parents=True, exist_ok=True)
    table = np.column_stack([t, vel, x[:, 2], x[:, 0], x[:, 1]])
    np.savetxt(folder / f"STATES{k}.txt", table, fmt="%.6f")
    ctrl = np.column_stack([t[::3], np.full(t[::3].size, amplitude), np.full(t[::3].size, bias)])
    np.savetxt(folder / f"control{amplitude}{bias}{k}.txt", ctrl, fmt="%g")


def write_runs(root: Path, theta, conditions, seconds=6.0, seed=0, runs_per_folder=1, noise=1.0):
    """Runs in the data's layout (Amp<A>Bias<B>/STATES<k>.txt and control files) from
    random initial states, with ``noise`` times the real runs' noise (:func:`_write_run`).
    Returns the noise-free velocities of each run."""
    rng = np.random.default_rng(seed)
    items = [(a, b, k) for a, b in conditions for k in range(1, runs_per_folder + 1)]
    count = len(items)
    x0 = np.column_stack(
        [rng.uniform(0.3, 0.7, count), rng.uniform(0.1, 0.4, count),
         rng.uniform(-np.pi, np.pi, count), rng.uniform(0.02, 0.1, count),
         rng.normal(0, 0.005, count), rng.normal(0, 0.1, count)]
    )  # fmt: skip
    amp = np.array([i[0] for i in items], dtype=float)
    bias = np.array([i[1] for i in items], dtype=float)
    w = rf.virtual_inputs(np.deg2rad(amp), np.deg2rad(bias))
    steps = int(round(seconds / DT))
    xs = np.asarray(_simulate_full(jnp.asarray(theta), jnp.asarray(x0), w, steps))
    t = 0.066667 + DT * np.arange(steps + 1)
    truth = {}
    for (a, b, k), x in zip(items, xs, strict=True):
        folder = root / f"Amp{a}Bias{b}"
        _write_run(folder, k, t, x, a, b, rng, noise)
        truth[f"{folder.name}/STATES{k}.txt"] = x[:, 3:6]
    return truth


TRUE_THETA = np.array([rf.FISH_LUMPED_PARAMS[k] for k in rf.LUMPED_NAMES])
CONDITIONS = [(a, b) for a in (15, 20, 30) for b in (-40, -20, 0, 20, 40)]
SURGE_SWAY = slice(0, 8)


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    """30 runs of 6 s with the real runs' noise, identified with the default settings
    (folds, plots and a validation folder included)."""
    root = tmp_path_factory.mktemp("fish_realistic")
    fit_dir, val_dir, out_dir = root / "fit", root / "validate", root / "out"
    truth = write_runs(fit_dir, TRUE_THETA, CONDITIONS, seed=1, runs_per_folder=2)
    write_runs(val_dir, TRUE_THETA, [(20, -30), (30, 50)], seed=5)
    result = ident.identify_fish(
        fit_dir, val_dir, out_dir, structures=("paper",), fold_iter=3, progress=False
    )
    got = np.array([result["params"][k] for k in rf.LUMPED_NAMES])
    return {"dir": fit_dir, "truth": truth, "result": result, "theta": got, "out": out_dir}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """9 runs with 2 % of the real noise, initial states estimated with the lumps."""
    root = tmp_path_factory.mktemp("fish_small")
    conditions = [(a, b) for a in (15, 20, 30) for b in (-40, 0, 40)]
    write_runs(root, TRUE_THETA, conditions, seed=4, noise=0.02)
    result = ident.identify_fish(
        root, out_dir=None, structures=("paper",), fit_initial_states=(True,) * 3,
        folds=False, plots=False, progress=False,
    )  # fmt: skip
    return {"result": result, "fit_dir": root}


@jax.jit
def _steady_states(theta):
    """Velocities after 60 s at each turning condition (a stable turn)."""
    turning = np.array([(a, b) for a, b in CONDITIONS if b != 0], dtype=float)
    w = rf.virtual_inputs(jnp.deg2rad(turning[:, 0]), jnp.deg2rad(turning[:, 1]))

    def one(wi):
        return ident.simulate_velocities(theta, jnp.asarray([0.1, 0.0, 0.0]), wi, 0.05, 1200)[-1]

    return jax.vmap(one)(w)


# ---------------------------------------------------------------------------- recovery
def test_recovers_surge_and_sway_lumps_under_real_noise(realistic):
    """With the real runs' noise the surge and sway lumps come back within 25 %.

    The smoothed initial state biases drag and thrust low by about 15 % (the low-noise
    test below removes that by estimating initial states); the yaw lumps' common scale
    (1/J3) is not identified by such short, noisy runs, see the next test.
    """
    rel = np.abs(realistic["theta"] - TRUE_THETA) / np.abs(TRUE_THETA)
    assert np.all(rel[SURGE_SWAY] < 0.25), dict(zip(rf.LUMPED_NAMES, rel.round(3), strict=True))
    assert np.all(rel[[0, 2, 4, 6]] < 0.08)  # mass ratios and lift terms


def test_recovered_model_predicts_the_noise_free_runs_and_steady_turns(realistic):
    runs = ident.load_fish_runs(realistic["dir"])
    batch = ident.make_batch(runs)
    x0 = jnp.asarray(np.stack([realistic["truth"][r.name][0] for r in runs]))

    @jax.jit
    def simulate(theta):
        def one(v0, w):
            return ident.simulate_velocities(theta, v0, w, DT, batch.steps)

        return jax.vmap(one)(x0, jnp.asarray(batch.w))

    sim = np.asarray(simulate(jnp.asarray(realistic["theta"])))
    for i, run in enumerate(runs):
        n = len(run.t)
        err = np.sqrt(np.mean((sim[i, :n] - realistic["truth"][run.name]) ** 2, axis=0))
        assert np.all(err < [0.008, 0.004, 0.08]), (run.name, err)
    # steady turns (speed, sideslip, turning rate) within 25 %: what 30 short runs
    # with this noise determine; the yaw lumps themselves are not identified
    steady = _steady_states(jnp.asarray(realistic["theta"]))
    np.testing.assert_allclose(steady, _steady_states(jnp.asarray(TRUE_THETA)), rtol=0.25)


def test_a_wrong_model_is_not_recovered(realistic):
    """The checks above can fail: a flipped turning moment or a quarter of the thrust
    break them."""
    truth = _steady_states(jnp.asarray(TRUE_THETA))
    for index, factor in ((10, -1.0), (3, 0.25)):
        wrong = TRUE_THETA.copy()
        wrong[index] *= factor
        assert not np.allclose(_steady_states(jnp.asarray(wrong)), truth, rtol=0.25)


def test_output_error_beats_the_constant_baseline(realistic):
    s = realistic["result"]["summary"]
    for c in ("v1", "v2", "omega"):
        assert s["fit"][f"nrmse_lp_{c}"] < s["constant_per_run"][f"nrmse_lp_{c}"]
        # held-out folders and the validation folder are predicted about as well
        assert s["heldout"][f"nrmse_lp_{c}"] < 1.5 * s["fit"][f"nrmse_lp_{c}"] + 0.05
        assert s["validate"][f"nrmse_lp_{c}"] < 1.5 * s["fit"][f"nrmse_lp_{c}"] + 0.05


@pytest.mark.slow
def test_recovers_every_lump_with_little_noise_and_estimated_initial_states(small):
    got = np.array([small["result"]["params"][k] for k in rf.LUMPED_NAMES])
    np.testing.assert_allclose(got, TRUE_THETA, rtol=0.02)


def test_identification_json_and_plots(realistic):
    out = realistic["out"]
    data = json.loads((out / "identification.json").read_text())
    assert data == json.loads(json.dumps(realistic["result"]))
    assert set(data["params"]) == set(rf.LUMPED_NAMES)
    assert len(data["fit_runs"]) == 2 * len(CONDITIONS) and len(data["validation_runs"]) == 2
    for row in data["fit_runs"] + data["validation_runs"]:
        for key in ("run", "nrmse_v1", "nrmse_v2", "nrmse_omega", "nrmse_lp_omega"):
            assert key in row
    assert "heldout_nrmse_v1" in data["fit_runs"][0]
    for part in ("fit", "heldout", "validate"):
        for key in ("nrmse_v1", "nrmse_v2", "nrmse_omega", "nrmse_lp_v1", "nrmse_lp_v2",
                    "nrmse_lp_omega"):  # fmt: skip
            assert np.isfinite(data["summary"][part][key]), (part, key)
    assert len(data["structures"]["paper"]["fold_free_params"]) == len(CONDITIONS)
    for png in data["plots"]:
        assert (out / png).stat().st_size > 10_000
    # write_atomic names its temporary files .<name>.<random><suffix>
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")], "temporary files left"


def test_write_json_keeps_the_old_file_on_failure(tmp_path):
    """The reports go through asap._io.write_json: a payload that cannot be written leaves
    the previous file whole, and a diverging prediction's figure is written as null."""
    path = tmp_path / "r.json"
    write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        write_json(path, {"a": object()})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
    write_json(path, {"nrmse_v1": float("nan"), "n": np.int64(3)})
    assert json.loads(path.read_text()) == {"nrmse_v1": None, "n": 3}


def test_rls_reaches_its_batch_least_squares(realistic):
    r = ident.fish_rls_convergence(realistic["dir"], dict(rf.FISH_LUMPED_PARAMS))
    final = np.array([r["final"][k] for k in r["names"]])
    batch = np.array([r["batch_ls"][k] for k in r["names"]])
    np.testing.assert_allclose(final, batch, rtol=1e-7, atol=1e-10)
    assert r["estimates"].shape == (len(r["time"]), 11)
    assert np.all(np.diff(r["time"]) > 0)
    err = r["error_to_batch_ls"]
    assert np.all(err[-1] < 1e-6) and np.all(err[0] > 0.1)


def test_identify_writes_the_online_rls(realistic):
    """identify_fish also runs the discrete RLS over the fit runs (from half the batch
    fit, P(0) = 1e8 I) and writes rls.json and its plot next to identification.json."""
    out = realistic["out"]
    report = json.loads((out / "rls.json").read_text())
    assert report["settings"]["p0"] == 1e8
    assert report["batch_fit"] == realistic["result"]["params"]
    for name in rf.LUMPED_NAMES:
        assert report["theta0"][name] == pytest.approx(0.5 * report["batch_fit"][name])
    # the RLS reaches its own least squares, and that target is where it ends
    assert max(report["final_error_to_batch_ls"]) < 1e-6
    assert len(report["final_error_to_batch_fit"]) == 3
    assert len(report["after_each_run"]) == len(realistic["result"]["fit_runs"])
    final = [report["final"][k] for k in report["names"]]
    assert report["trajectory"]["estimates"][-1] == pytest.approx(final)
    for which in ("batch_fit", "rls_final", "theta0"):
        assert set(report["prediction"][which]) >= {"nrmse_v1", "nrmse_v2", "nrmse_omega"}
    # the batch fit's prediction is the one identification.json reports
    assert report["prediction"]["batch_fit"]["nrmse_v1"] == pytest.approx(
        realistic["result"]["summary"]["fit"]["nrmse_v1"]
    )
    summary = realistic["result"]["rls"]
    assert summary["final_error_to_batch_fit"] == report["final_error_to_batch_fit"]
    assert set(summary["files"]) == {"rls.json", "rls_convergence.png", "rls_convergence.svg"}
    assert (out / "rls_convergence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "rls_convergence.png").stat().st_size > 10_000
    assert ET.parse(out / "rls_convergence.svg").getroot().tag.endswith("svg")


def test_bounded_coordinates_round_trip():
    lo = np.array([0.05, 0.0, -np.inf, -np.inf, -1.0])
    hi = np.array([20.0, np.inf, np.inf, 3.0, 1.0])
    q = np.array([1.7, 0.3, -4.0, 2.5, -0.2])
    u = ident.to_unbounded(q, lo, hi)
    np.testing.assert_allclose(ident.to_bounded(jnp.asarray(u), lo, hi), q, rtol=1e-12)


# ---------------------------------------------------------------------------- bad data
def test_missing_data_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        ident.identify_fish(tmp_path / "nope", out_dir=None, progress=False)


def test_folder_without_runs(tmp_path):
    (tmp_path / "unrelated").mkdir()
    with pytest.raises(ident.FishDataError, match="no run folders"):
        ident.load_fish_runs(tmp_path)
    (tmp_path / "Amp15Bias0").mkdir()
    with pytest.raises(ident.FishDataError, match="no STATES"):
        ident.load_fish_runs(tmp_path)


def _one_run(tmp_path, text, control=None):
    folder = tmp_path / "Amp15Bias20"
    folder.mkdir()
    (folder / "STATES1.txt").write_text(text)
    if control is not None:
        (folder / "control15201.txt").write_text(control)
    return tmp_path


def _good_rows(n=20, dt=DT):
    return "".join(f"{0.1 + k * dt:.6f} 0.05 0.01 -0.1 0.2 0.5 0.3\n" for k in range(n))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0.1 0.05 0.01 -0.1 0.2 0.5\n" * 20, "expected 7 columns"),
        (_good_rows().replace("0.05", "abc", 1), "not a number"),
        (_good_rows().replace("0.05", "nan", 1), "non-finite"),
        (_good_rows(5), "at least"),
        (_good_rows(10) + "".join(f"{5 + k * DT:.6f} 0 0 0 0 0 0\n" for k in range(10)),
         "uniformly"),
        ("", "no data"),
    ],
)  # fmt: skip
def test_malformed_states_file(tmp_path, text, message):
    root = _one_run(tmp_path, text)
    with pytest.raises(ident.FishDataError, match=message) as info:
        ident.load_fish_runs(root)
    assert "STATES1.txt" in str(info.value)


def test_control_file_contradicting_the_folder(tmp_path):
    root = _one_run(tmp_path, _good_rows(), control="0.1 15 20\n0.2 15 30\n")
    with pytest.raises(ident.FishDataError, match="control15201.txt: row 2"):
        ident.load_fish_runs(root)


def test_unknown_structure(tmp_path):
    with pytest.raises(ValueError, match="structures"):
        ident.identify_fish(tmp_path, structures=("bogus",), out_dir=None, progress=False)


@pytest.fixture
def no_fit(monkeypatch):
    """A fit that fails loudly: the refusals below must come before it starts."""

    def started(*args, **kwargs):
        raise AssertionError("the fit started")

    monkeypatch.setattr(identify_module, "fit_structure", started)


def _with_value(line, column, value, n=20):
    """Good rows with ``value`` in ``column`` of ``line`` (both counted from 1)."""
    rows = _good_rows(n).splitlines(keepends=True)
    fields = rows[line - 1].split()
    fields[column - 1] = value
    rows[line - 1] = " ".join(fields) + "\n"
    return "".join(rows)


@pytest.mark.parametrize(
    ("line", "column", "value", "message"),
    [
        (7, 2, "1e308", "beyond the plausible magnitude 10 m/s"),
        (3, 3, "-2e12", "beyond the plausible magnitude 10 m/s"),
        (9, 4, "160", "beyond the plausible magnitude 100 rad/s"),  # degrees per second
        (12, 4, "inf", "non-finite value 'inf'"),
        (20, 6, "nan", "non-finite value 'nan'"),
        (5, 2, "1e400", "non-finite value '1e400'"),  # read as inf
    ],
)
def test_an_absurd_value_is_refused_naming_file_line_and_column(tmp_path, no_fit, line, column,
                                                                value, message):
    """Refused when the data are read, before the fit (which met such a value as LAPACK's
    'SVD did not converge', naming no file)."""
    root = _one_run(tmp_path, _with_value(line, column, value))
    name = ("t", "v1", "v2", "omega", "psi", "x", "y")[column - 1]  # the data's README
    with pytest.raises(ident.FishDataError, match=message) as info:
        ident.identify_fish(root, out_dir=None, progress=False)
    path = root / "Amp15Bias20" / "STATES1.txt"
    assert f"{path}:{line}: column {column} ({name})" in str(info.value)


def test_an_absurd_value_on_the_command_line(tmp_path, no_fit, capfd):
    (tmp_path / "data").mkdir()
    root = _one_run(tmp_path / "data", _with_value(4, 2, "1e308"))
    out = tmp_path / "out"
    assert main(["identify", "fish", "--data", str(root), "--out", str(out),
                 "--no-progress"]) == 2
    captured = capfd.readouterr()
    assert f"{root / 'Amp15Bias20' / 'STATES1.txt'}:4: column 2 (v1)" in captured.err
    assert "Traceback" not in captured.err and "SVD" not in captured.err + captured.out
    assert not out.exists()  # nothing made for data that are refused


@pytest.mark.parametrize("where", ["a file", "under a file", "under /proc", "read-only"])
def test_an_unusable_output_folder_is_refused_before_the_fit(tmp_path, no_fit, capsys, where):
    (tmp_path / "data").mkdir()
    data = _one_run(tmp_path / "data", _good_rows())
    taken = tmp_path / "results.txt"
    taken.write_text("keep me")
    if where == "under /proc" and not Path("/proc/self").is_dir():
        pytest.skip("no /proc")
    out = {
        "a file": taken,
        "under a file": taken / "fish",
        "under /proc": Path("/proc/asap-identify-out"),  # not even root makes a folder there
    }.get(where) or read_only_folder(tmp_path) / "fish"
    try:
        with pytest.raises(ValueError, match=re.escape(repr(str(out)))):
            ident.identify_fish(data, out_dir=out, progress=False)
        assert main(["identify", "fish", "--data", str(data), "--out", str(out),
                     "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert str(out) in err and "Traceback" not in err
        assert taken.read_text() == "keep me"
    finally:
        if where == "read-only":
            out.parent.chmod(0o755)


def test_validation_runs_at_another_sample_step_are_refused_before_the_fit(tmp_path, no_fit):
    """Neither resampled nor simulated at their own step (either would change what the
    validation figures mean): refused, with both steps, before the fit."""
    fit, val = tmp_path / "fit", tmp_path / "validate"
    fit.mkdir()
    val.mkdir()
    _one_run(fit, _good_rows())
    _one_run(val, _good_rows(dt=0.05))
    with pytest.raises(ident.FishDataError, match="must be sampled at the fit runs' step") as info:
        ident.identify_fish(fit, val, out_dir=tmp_path / "out", progress=False)
    message = str(info.value)
    assert str(val / "Amp15Bias20" / "STATES1.txt") in message and str(fit) in message
    assert "every 0.05 s (20 Hz)" in message and "(30 Hz)" in message
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------- real data
needs_real_data = pytest.mark.skipif(
    REAL_DATA is None, reason="robotic-fish data not found (ASAP_FISH_DATA)"
)


@pytest.fixture(scope="module")
def real_design(tmp_path_factory):
    """The real runs' design with known lumps: each of the 54 real runs (its condition, its
    sample times, its pose and low-passed velocities at t0) simulated with TRUE_THETA,
    with the real runs' noise, and identified with the default structure (no folds)."""
    real = ident.load_fish_runs(REAL_DATA)
    batch = ident.make_batch(real)
    x0 = np.concatenate([np.stack([r.pose[0] for r in real]), batch.x0], axis=1)
    xs = np.asarray(
        _simulate_full(jnp.asarray(TRUE_THETA), jnp.asarray(x0), jnp.asarray(batch.w), batch.steps)
    )
    root = tmp_path_factory.mktemp("fish_real_design")
    rng = np.random.default_rng(11)
    truth = {}
    for run, x in zip(real, xs, strict=True):
        n = len(run.t)
        k = int(ident.fish_data.STATES_PATTERN.fullmatch(run.name.split("/")[1])[1])
        _write_run(root / run.folder, k, run.t, x[:n], run.amplitude_deg, run.bias_deg, rng)
        truth[run.name] = x[:n, 3:6]
    result = ident.identify_fish(
        root, out_dir=None, structures=("paper",), folds=False, plots=False, progress=False
    )
    return {"dir": root, "truth": truth, "result": result}


def _prediction_error(runs_dir, truth, theta):
    """Pooled NRMSE of ``theta``'s simulations against the noise-free runs, from their
    true initial states (normalised by the noise-free signal's std)."""
    batch = ident.make_batch(ident.load_fish_runs(runs_dir))
    x0 = jnp.asarray(np.stack([truth[r.name][0] for r in batch.runs]))

    @jax.jit
    def simulate(th):
        def one(v0, w):
            return ident.simulate_velocities(th, v0, w, batch.dt, batch.steps)

        return jax.vmap(one)(x0, jnp.asarray(batch.w))

    sim = np.asarray(simulate(jnp.asarray(theta)))
    err = np.concatenate([sim[i, : len(r.t)] - truth[r.name] for i, r in enumerate(batch.runs)])
    ref = np.concatenate([truth[r.name] for r in batch.runs])
    return np.sqrt(np.mean(err * err, axis=0)) / ref.std(axis=0)


@pytest.mark.slow
@needs_real_data
def test_recovers_known_lumps_under_the_real_runs_design(real_design):
    """Guards the whole fit on data shaped as the real ones (the 54 runs' conditions,
    lengths and initial states, the real noise): the surge and sway lumps come back
    within 20 %, and the simulations from the true initial states follow the noise-free
    runs within 10 % (pooled NRMSE) and the steady turns within 15 %. The yaw lumps are
    not checked: short runs with this yaw-rate noise fix their products, not each one.
    Over five noise seeds (1, 2, 3, 7 and this 11) the yaw lumps came back 1 % to 50 %
    off, the others within 13.5 %, the predictions within 6.3 % and the steady turns
    within 8.2 %."""
    got = np.array([real_design["result"]["params"][k] for k in rf.LUMPED_NAMES])
    rel = np.abs(got - TRUE_THETA) / np.abs(TRUE_THETA)
    assert np.all(rel[SURGE_SWAY] < 0.2), dict(zip(rf.LUMPED_NAMES, rel.round(3), strict=True))
    err = _prediction_error(real_design["dir"], real_design["truth"], got)
    assert np.all(err < 0.1), err
    steady = _steady_states(jnp.asarray(got))
    np.testing.assert_allclose(steady, _steady_states(jnp.asarray(TRUE_THETA)), rtol=0.15)

    # the start alone does not meet the bar: stage 1 (filtered-regressor least squares)
    # predicts the same runs at 0.30, 0.53, 0.83 (the fit: 0.057, 0.020, 0.049)
    st = ident.STRUCTURES["paper"]
    batch = ident.make_batch(ident.load_fish_runs(real_design["dir"]))
    start = np.asarray(st.to_raw(jnp.asarray(ident.batch_least_squares(batch, st))))[:11]
    assert np.any(_prediction_error(real_design["dir"], real_design["truth"], start) > 0.1)


@pytest.mark.slow
@needs_real_data
def test_predicts_held_out_real_folders_better_than_simple_references(tmp_path):
    """On the real runs, fitted without every third folder (9 of 27, all three
    amplitudes), the output-error fit predicts the held-out runs (from their low-passed
    initial states) against the 0.7 Hz low-passed measurement:

    * in every channel at under half the NRMSE of the fit runs' mean held constant (a
      model-free prediction, about 1); measured 0.18, 0.39, 0.33 against 1.06, 1.01, 1.00;
    * in sway and yaw rate at least 25 % better than stage 1 alone (0.39, 0.33 against
      0.59, 0.61), and in surge no more than 20 % worse (0.18 against 0.17);
    * in surge at under half the NRMSE of each held-out run's own mean (an oracle bar:
      0.18 against 0.54). Sway and yaw rate do not clear that bar (0.39, 0.33 against
      0.35, 0.30): their held-out variation is mostly each run's own mean.

    Guards the output-error stage, the simulation and the scoring on the data the
    defaults come from; stage 1's parameters fail the first bar, so a fit that stopped
    at its start would too.
    """
    folders = sorted({r.folder for r in ident.load_fish_runs(REAL_DATA)})
    held_out = set(folders[1::3])
    fit_dir, val_dir = tmp_path / "fit", tmp_path / "held_out"
    for name in folders:
        target = (val_dir if name in held_out else fit_dir) / name
        target.parent.mkdir(exist_ok=True)
        target.symlink_to(REAL_DATA / name, target_is_directory=True)
    result = ident.identify_fish(
        fit_dir, val_dir, out_dir=None, structures=("paper",), folds=False, plots=False,
        progress=False,
    )  # fmt: skip
    fit_batch = ident.make_batch(ident.load_fish_runs(fit_dir))
    val_batch = ident.make_batch(ident.load_fish_runs(val_dir), dt=fit_batch.dt)

    def lowpassed_nrmse(pooled):
        return np.array([pooled[f"nrmse_lp_{c}"] for c in ("v1", "v2", "omega")])

    model = lowpassed_nrmse(result["summary"]["validate"])
    mean_of_fit_runs = fit_batch.measured[fit_batch.mask > 0].mean(axis=0)
    constant = lowpassed_nrmse(
        ident.score(val_batch, np.broadcast_to(mean_of_fit_runs, val_batch.measured.shape)).pooled
    )
    st = ident.STRUCTURES["paper"]
    p_stage1 = st.to_raw(jnp.asarray(ident.batch_least_squares(fit_batch, st)))
    problem = ident.OutputErrorProblem(val_batch, rf.OMEGA_A_DATA, np.ones(3))
    sim_stage1 = np.asarray(problem.simulate(p_stage1, jnp.asarray(val_batch.x0)))
    stage1 = lowpassed_nrmse(ident.score(val_batch, sim_stage1).pooled)
    oracle = lowpassed_nrmse(ident.score(val_batch, ident.constant_baseline(val_batch)).pooled)

    assert np.all(model < 0.5 * constant), (model, constant)
    assert np.all(model[1:] < 0.75 * stage1[1:]), (model, stage1)
    assert model[0] < 1.2 * stage1[0], (model, stage1)
    assert model[0] < 0.5 * oracle[0], (model, oracle)
    assert not np.all(stage1 < 0.5 * constant), (stage1, constant)


@pytest.mark.slow
@needs_real_data
def test_the_command_line_identifies_the_fish(tmp_path, capsys):
    """``asap identify fish`` on two real folders (four short runs, at opposite biases,
    whose held-out predictions stay finite) into a folder it makes: exit 0, the summary
    printed, every file written."""
    data = tmp_path / "data"
    for name in ("Amp15Bias-40", "Amp30Bias20"):
        shutil.copytree(REAL_DATA / name, data / name)
    out = tmp_path / "results" / "fish"
    assert main(["identify", "fish", "--data", str(data), "--out", str(out),
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert text.endswith(f"results written to {out}\n")
    summary = json.loads(text[: text.rindex("results written")])
    report = json.loads((out / "identification.json").read_text())
    assert set(summary) == set(report["summary"]) and "fit" in summary
    assert report["data"]["n_runs"] == 4 and report["data"]["n_folders"] == 2
    assert report["data"]["fit_dir"] == str(data)
    assert set(report["params"]) == set(rf.LUMPED_NAMES)
    assert all(np.isfinite(v) for v in report["params"].values())
    files = {p.name for p in out.iterdir()}
    assert {"identification.json", "rls.json", "fit_runs.png", "steady_state.png",
            "rls_convergence.png", "rls_convergence.svg"} <= files
    assert not [f for f in files if f.startswith(".")]  # no temporary file left
