"""``asap.compilation``: the XLA CPU runtime settings fixed when JAX starts.

The settings only take effect in a process whose backend has not started, so the tests
that need one run a fresh Python process; the others check, in this process, what
``import asap`` did (conftest imports asap before any computation).
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from asap import compilation

# a second-order plan of the coupled test model: its numbers, and the runtime, printed
PLAN_SCRIPT = """
import json, sys
import asap
from asap.compilation import configure_cpu, cpu_configuration
threads = int(sys.argv[1])
if threads:
    configure_cpu(threads)
sys.path.insert(0, sys.argv[2])
from conftest import coupled_dynamics
system = asap.System(coupled_dynamics, 3, 2, {"a": 2.0, "b": 0.5}, input_bounds=([-2, -1], [2, 1]))
cost = asap.QuadraticTrackingCost([1.0, 0.2, 0.5], [2.0, 0.5, 1.0], [0.5, 0.0, 0.0])
sac = asap.SAC(system, cost, horizon=1.0, ts=0.05, order=2)
plan = sac.plan(0.0, [0.3, -0.2, 0.1])
print(json.dumps({"cpu": cpu_configuration(), "rho": plan.adjoint.tolist(),
                  "omega": plan.second_adjoint.tolist(), "cost": float(plan.nominal_cost),
                  "changes": plan.simulated_cost_changes.tolist()}))
"""


def run_plan(threads: int, **env) -> dict:
    tests = os.path.dirname(__file__)
    full_env = {k: v for k, v in os.environ.items() if k not in ("NPROC", "XLA_FLAGS")}
    full_env.update(env)
    done = subprocess.run([sys.executable, "-c", PLAN_SCRIPT, str(threads), tests],
                          capture_output=True, text=True, env=full_env, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA CPU runtime settings")
def test_import_asap_turned_single_kernel_loops_on():
    if os.environ.get("ASAP_KEEP_XLA_FLAGS", "0") not in ("", "0"):
        pytest.skip("ASAP_KEEP_XLA_FLAGS is set")
    cpu = compilation.cpu_configuration()
    assert cpu["single_kernel_loops"] is True
    assert cpu["small_loop_bytes"] == compilation.SMALL_LOOP_BYTES
    assert cpu["threads"] >= 1


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA CPU runtime settings")
def test_runtime_settings_take_effect_and_leave_the_numbers():
    """One pool thread, synchronous dispatch and single-kernel loops, against none of
    them, in fresh processes:
    the settings are in effect where asked for, and the plan is the same to round-off."""
    tuned = run_plan(1)
    default = run_plan(0, ASAP_KEEP_XLA_FLAGS="1")
    assert tuned["cpu"]["threads"] == 1 and tuned["cpu"]["threads_from"] == "NPROC"
    assert tuned["cpu"]["single_kernel_loops"] is True
    assert tuned["cpu"]["synchronous_dispatch"] is True
    assert default["cpu"]["single_kernel_loops"] is False
    assert default["cpu"]["synchronous_dispatch"] is False
    assert default["cpu"]["small_loop_bytes"] is None
    for key in ("rho", "omega", "changes"):
        a, b = np.asarray(tuned[key]), np.asarray(default[key])
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14 * np.max(np.abs(b)))
    assert tuned["cost"] == pytest.approx(default["cost"], rel=1e-13)


def test_enable_single_kernel_loops_leaves_other_choices_alone(monkeypatch):
    monkeypatch.setattr(compilation, "backend_started", lambda: False)
    flag = f"xla_cpu_small_while_loop_byte_threshold={compilation.SMALL_LOOP_BYTES}"

    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    monkeypatch.delenv("ASAP_KEEP_XLA_FLAGS", raising=False)
    assert compilation.enable_single_kernel_loops() is True
    assert os.environ["XLA_FLAGS"].startswith("--xla_force_host_platform_device_count=2 ")
    assert flag in os.environ["XLA_FLAGS"]
    assert compilation.enable_single_kernel_loops() is True  # once only
    assert os.environ["XLA_FLAGS"].count(flag) == 1

    mine = "--xla_backend_extra_options=xla_llvm_dot_tiling_factor=4"
    monkeypatch.setenv("XLA_FLAGS", mine)
    assert compilation.enable_single_kernel_loops() is False
    assert os.environ["XLA_FLAGS"] == mine

    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("ASAP_KEEP_XLA_FLAGS", "1")
    assert compilation.enable_single_kernel_loops() is False
    assert os.environ["XLA_FLAGS"] == ""

    monkeypatch.delenv("ASAP_KEEP_XLA_FLAGS")
    monkeypatch.setattr(compilation, "backend_started", lambda: True)
    assert compilation.enable_single_kernel_loops() is False
    assert os.environ["XLA_FLAGS"] == ""


def test_configure_cpu_errors(monkeypatch):
    for bad in (0, -1, 1.5, True, "1"):
        with pytest.raises(ValueError, match="threads must be a positive integer"):
            compilation.configure_cpu(bad)
    for bad in (1, None, "yes"):
        with pytest.raises(ValueError, match="synchronous must be True or False"):
            compilation.configure_cpu(1, synchronous=bad)
    jax.numpy.zeros(1).block_until_ready()  # the backend has started in this process
    monkeypatch.setenv("NPROC", "3")
    with pytest.raises(RuntimeError, match="before the process's first JAX computation"):
        compilation.configure_cpu(2, restart=False)
    mode = compilation.cpu_configuration()["synchronous_dispatch"]
    with pytest.raises(RuntimeError, match="dispatch are fixed"):
        compilation.configure_cpu(3, synchronous=not mode, restart=False)
    compilation.configure_cpu(3, synchronous=mode)  # what is in effect: nothing to do


RESTART_SCRIPT = """
import json, sys
import numpy as np
import asap
from asap.compilation import backend_started, configure_cpu, cpu_configuration
sys.path.insert(0, sys.argv[1])
from conftest import coupled_dynamics
# the natural order: the model, a controller and a first plan, then the runtime
system = asap.System(coupled_dynamics, 3, 2, {"a": 2.0, "b": 0.5}, input_bounds=(-2, 2))
cost = asap.QuadraticTrackingCost([1.0, 0.2, 0.5], [2.0, 0.5, 1.0], [0.5, 0.0, 0.0])
sac = asap.SAC(system, cost, horizon=1.0, ts=0.05, order=2)
before = sac.plan(0.0, [0.3, -0.2, 0.1])
assert backend_started()
configure_cpu(1)
after = sac.plan(0.0, [0.3, -0.2, 0.1])
u = sac.step(0.0, [0.3, -0.2, 0.1])
print(json.dumps({"cpu": cpu_configuration(),
                  "same": bool(np.allclose(before.adjoint, after.adjoint, rtol=1e-12)),
                  "u": [float(v) for v in u]}))
"""


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA CPU runtime settings")
def test_configure_cpu_after_the_first_computation_restarts_the_backend():
    """The natural order (model first) used to raise: now the backend restarts with the
    settings, and the controller built before goes on working with the same numbers."""
    env = {k: v for k, v in os.environ.items() if k != "NPROC"}
    done = subprocess.run([sys.executable, "-c", RESTART_SCRIPT, os.path.dirname(__file__)],
                          capture_output=True, text=True, env=env, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["cpu"]["threads"] == 1 and out["cpu"]["threads_from"] == "NPROC"
    assert out["cpu"]["synchronous_dispatch"] is True
    assert out["same"] and all(np.isfinite(out["u"]))
