"""Identification of the robotic fish: recovery on simulated runs, bad data, real data."""

import importlib
import json
import os
import xml.etree.ElementTree as ET
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asap  # noqa: F401  (enables float64)
from asap import identification as ident
from asap.integrators import integrate

# the module, not the factory function that asap.models re-exports under its name
rf = importlib.import_module("asap.models.robotic_fish")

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


def write_runs(root: Path, theta, conditions, seconds=6.0, seed=0, runs_per_folder=1, noise=1.0):
    """Runs in the data's layout (Amp<A>Bias<B>/STATES<k>.txt and control files) with
    ``noise`` times the real runs' noise: a 2 Hz wobble (64 % of the variance) plus white
    noise (36 %). Returns the noise-free velocities of each run."""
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
        vel = x[:, 3:6].copy()
        phase = rng.uniform(0, 2 * np.pi, 3)
        freq = rng.uniform(1.85, 2.35)
        std = noise * NOISE_STD
        vel += 0.8 * std * np.sqrt(2) * np.sin(2 * np.pi * freq * t[:, None] + phase)
        vel += 0.6 * std * rng.standard_normal(vel.shape)
        folder = root / f"Amp{a}Bias{b}"
        folder.mkdir(parents=True, exist_ok=True)
        table = np.column_stack([t, vel, x[:, 2], x[:, 0], x[:, 1]])
        np.savetxt(folder / f"STATES{k}.txt", table, fmt="%.6f")
        ctrl = np.column_stack([t[::3], np.full(t[::3].size, a), np.full(t[::3].size, b)])
        np.savetxt(folder / f"control{a}{b}{k}.txt", ctrl, fmt="%g")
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
    assert not list(out.glob(".*.tmp")), "temporary files left behind"


def test_write_json_atomic_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "r.json"
    ident.write_json_atomic(path, {"a": 1})
    with pytest.raises(TypeError):
        ident.write_json_atomic(path, {"a": object()})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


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


# ---------------------------------------------------------------------------- real data
@pytest.mark.slow
@pytest.mark.skipif(REAL_DATA is None, reason="robotic-fish data not found (ASAP_FISH_DATA)")
def test_identification_reproduces_the_committed_defaults():
    """Re-running the fit on the shared data gives FISH_LUMPED_PARAMS to 1e-4 (relative).

    Both starts (batch LS and fallback) reach the same optimum to about 3e-5 with the
    tight tolerances of the full fit; 1e-4 leaves room for BLAS and platform round-off.
    """
    result = ident.identify_fish(
        REAL_DATA, out_dir=None, structures=("paper",), folds=False, plots=False,
        progress=False,
    )  # fmt: skip
    got = np.array([result["params"][k] for k in rf.LUMPED_NAMES])
    np.testing.assert_allclose(got, TRUE_THETA, rtol=1e-4)
    s = result["summary"]["fit"]
    assert s["nrmse_lp_v1"] == pytest.approx(0.2134, abs=5e-4)
    assert s["nrmse_lp_omega"] == pytest.approx(0.2896, abs=5e-4)
